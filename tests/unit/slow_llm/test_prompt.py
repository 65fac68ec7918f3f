"""The prompt templates: readable files shipped with the package, a worked
exemplar that matches the encoder, and a per-query schema."""

from __future__ import annotations

import json
import re
import tomllib
from importlib import resources
from pathlib import Path

from schemas.llm import Decision
from services.slow_llm.answer import parse_answer, validate
from services.slow_llm.decisions import describe_decisions
from services.slow_llm.encoder import describe, encode_scene
from services.slow_llm.prompt import (
    PROMPT_FILES,
    answer_schema,
    build_prompt,
    exemplar_query,
)
from services.slow_llm.rule import reason
from tests.unit.slow_llm.scenes import BROKEN_DOWN, query

ROOT = Path(__file__).resolve().parents[3]


def _exemplar() -> str:
    return (
        resources.files("services.slow_llm") / "prompts" / "exemplar.md"
    ).read_text()


def test_templates_are_package_data() -> None:
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())
    globs = config["tool"]["setuptools"]["package-data"]["services.slow_llm"]
    folder = ROOT / "services" / "slow_llm"
    shipped = {p.relative_to(folder).as_posix() for g in globs for p in folder.glob(g)}
    assert {f"prompts/{name}" for name in PROMPT_FILES} <= shipped


def test_exemplar_scene_is_what_the_encoder_writes() -> None:
    q = exemplar_query()
    text = _exemplar()
    assert encode_scene(q) in text
    assert describe_decisions(q.offered) in text


def test_exemplar_reasons_in_three_phases_and_agrees_with_the_rule_backend() -> None:
    q = exemplar_query()
    answer = json.loads(_exemplar().split("Answer:", 1)[1])
    assert list(answer) == ["perception", "feasibility", "decision", "rationale"]
    assert [e["option"] for e in answer["feasibility"]] == [d.value for d in q.offered]
    assert validate(parse_answer(json.dumps(answer)), q.offered).valid
    assert answer["decision"] == reason(describe(q), q.offered)["decision"]
    rule = {
        e["option"]: e["feasible"]
        for e in reason(describe(q), q.offered)["feasibility"]
    }
    assert {e["option"]: e["feasible"] for e in answer["feasibility"]} == rule


def test_prompt_holds_rules_exemplar_scene_decisions_and_format() -> None:
    q = query([BROKEN_DOWN])
    scene = encode_scene(q)
    prompt = build_prompt(q, scene)
    assert "Safety comes first" in prompt.system
    assert "perception target analysis" in prompt.system
    assert '"perception"' in prompt.system and "FINAL: <ID>" in prompt.system
    assert "A worked example." in prompt.user
    assert prompt.user.index("A worked example.") < prompt.user.index(scene)
    assert describe_decisions(q.offered) in prompt.user
    assert prompt.user.rstrip().endswith(", ".join(d.value for d in q.offered))
    assert [m["role"] for m in prompt.messages()] == ["system", "user"]
    assert "$" not in prompt.system + prompt.user  # every placeholder filled


def test_schema_is_strict_and_offers_only_the_offered() -> None:
    offered = (Decision.HOLD, Decision.NUDGE_LEFT)
    schema = answer_schema(offered)

    def objects(node):
        if isinstance(node, dict):
            if node.get("type") == "object":
                yield node
            for value in node.values():
                yield from objects(value)

    for node in objects(schema):
        assert node["additionalProperties"] is False
        assert node["required"] == list(node["properties"])
    assert schema["properties"]["decision"]["enum"] == ["HOLD", "NUDGE_LEFT"]
    assert list(schema["properties"]) == [
        "perception",
        "feasibility",
        "decision",
        "rationale",
    ]
    # only the portable subset (research/llm_driving.md §3)
    text = json.dumps(schema)
    assert not re.search(r'"(\\$ref|anyOf|oneOf|pattern|minimum|format)"', text)
    prompt = build_prompt(query([BROKEN_DOWN], offered=list(offered)), "scene")
    assert json.dumps(schema, indent=1) in prompt.system
