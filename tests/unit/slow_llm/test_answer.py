"""Reading model answers: JSON, JSON in prose, thinking blocks, final lines,
and HOLD with a reason for everything else."""

from __future__ import annotations

import json

import pytest

from schemas.llm import Decision
from services.slow_llm.answer import parse_answer, strip_thinking, validate

OFFERED = (Decision.HOLD, Decision.PROCEED, Decision.OVERTAKE_LEFT)
GOOD = {
    "perception": "P1 blocks my lane.",
    "feasibility": [
        {"option": "HOLD", "feasible": True, "reason": "safe"},
        {"option": "OVERTAKE_LEFT", "feasible": True, "reason": "clear"},
    ],
    "decision": "OVERTAKE_LEFT",
    "rationale": "pass it",
}


def verdict(text: str):
    return validate(parse_answer(text), OFFERED)


def test_clean_json_answer() -> None:
    v = verdict(json.dumps(GOOD))
    assert (
        v.valid and v.decision is Decision.OVERTAKE_LEFT and v.fallback_reason is None
    )
    assert v.reasoning.perception == "P1 blocks my lane."
    assert "OVERTAKE_LEFT: feasible — clear" in v.reasoning.feasibility
    assert v.reasoning.decision == "OVERTAKE_LEFT: pass it"


_GOOD_TEXT = json.dumps(GOOD)


@pytest.mark.parametrize(
    "text",
    [
        f"Here is my answer:\n```json\n{_GOOD_TEXT}\n```",
        '<think>It is broken down. {"decision": "HOLD"}</think>\n' + _GOOD_TEXT,
        f"{_GOOD_TEXT}\n\nFINAL: HOLD",
    ],
    ids=["code-fence", "think-block", "trailing-final"],
)
def test_json_inside_other_text(text: str) -> None:
    v = verdict(text)
    assert v.valid and v.decision is Decision.OVERTAKE_LEFT


@pytest.mark.parametrize(
    ("text", "decision"),
    [
        ("The lane is blocked, so I wait.\nFINAL: HOLD", Decision.HOLD),
        ("reasoning...\n#### PROCEED", Decision.PROCEED),
        (
            'broken json {"perception": "x", "decision": "PROCEED", "rat',
            Decision.PROCEED,
        ),
        ("Decision: overtake_left", Decision.OVERTAKE_LEFT),
    ],
)
def test_text_fallback_reads_a_final_line(text: str, decision: Decision) -> None:
    v = verdict(text)
    assert v.valid and v.decision is decision


def test_unclosed_think_block_hides_everything_after_it() -> None:
    assert strip_thinking("<think> FINAL: PROCEED and more") == ""
    v = verdict("<think> FINAL: PROCEED and more")
    assert not v.valid and v.decision is Decision.HOLD
    assert v.fallback_reason == "the answer is empty"


@pytest.mark.parametrize(
    ("text", "reason"),
    [
        ("", "the answer is empty"),
        ("I am not sure what to do here.", "no JSON answer and no final decision line"),
        (
            json.dumps({**GOOD, "decision": "LANE_CHANGE_LEFT"}),
            "LANE_CHANGE_LEFT, which was not offered",
        ),
        (json.dumps({**GOOD, "decision": "FLY"}), "'FLY', which is no decision id"),
        (json.dumps({**GOOD, "decision": 3}), "the decision is not a string"),
        ("FINAL: ACCELERATE", "'ACCELERATE', which is no decision id"),
    ],
)
def test_invalid_answers_become_hold_with_the_reason(text: str, reason: str) -> None:
    v = verdict(text)
    assert v.decision is Decision.HOLD
    assert not v.valid
    assert reason in v.fallback_reason


def test_odd_field_types_do_not_break_the_trace() -> None:
    odd = {
        "perception": ["a", 1],
        "feasibility": "everything",
        "decision": "HOLD",
        "rationale": None,
    }
    v = verdict(json.dumps(odd))
    assert v.valid and v.decision is Decision.HOLD
    assert v.reasoning.feasibility == ""
    assert v.reasoning.perception == '["a", 1]'


def test_runaway_text_is_capped() -> None:
    v = verdict(json.dumps({**GOOD, "perception": "x" * 50_000}))
    assert len(v.reasoning.perception) == 2000
