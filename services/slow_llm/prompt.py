"""The prompt: readable templates in ``prompts/`` filled for one query.

Messages (LeAD §III-C; ``research/llm_driving.md`` §5.1):

- system: ``prompts/system.md`` (role and driving rules) followed by
  ``prompts/answer_format.md`` (the JSON answer, its schema stated in
  words too, since some servers do not enforce a schema);
- user: ``prompts/query.md``, which holds the worked exemplar
  (``prompts/exemplar.md``, a scene with its three-phase reasoning), this
  query's scene text and its offered decisions.

The JSON schema for structured output is built per query so that its
enums hold only the offered ids (LimSim++-style pruning). Templates use
``string.Template`` placeholders (``$scene``), so the JSON braces in them
need no escaping.
"""

from __future__ import annotations

import json
import string
from dataclasses import dataclass
from functools import cache
from importlib import resources
from typing import Any

import numpy as np

from schemas.common import ActorKind, NavCommand
from schemas.llm import (
    AdjacentLane,
    Decision,
    JunctionRule,
    LaneSide,
    RoadContext,
    SceneQuery,
)
from schemas.planner import OBJECT_COLUMNS
from services.slow_llm.decisions import describe_decisions, offered_decisions

__all__ = [
    "PROMPT_FILES",
    "Prompt",
    "answer_schema",
    "build_prompt",
    "exemplar_query",
    "template",
]

PROMPT_FILES = ("system.md", "answer_format.md", "exemplar.md", "query.md")
"""The template files shipped in ``services/slow_llm/prompts``."""

SCHEMA_NAME = "lead_decision"


@dataclass(frozen=True)
class Prompt:
    """Everything a chat backend sends for one query."""

    system: str
    user: str
    schema: dict[str, Any]
    offered: tuple[Decision, ...]

    def messages(self) -> list[dict[str, str]]:
        return [
            {"role": "system", "content": self.system},
            {"role": "user", "content": self.user},
        ]

    @property
    def text(self) -> str:
        """Both messages as one text (for records and the cache key)."""
        return f"[system]\n{self.system}\n\n[user]\n{self.user}"


@cache
def template(name: str) -> string.Template:
    """One of :data:`PROMPT_FILES`, read once from the package."""
    if name not in PROMPT_FILES:
        raise ValueError(f"no prompt template {name!r}")
    text = (resources.files("services.slow_llm") / "prompts" / name).read_text(
        encoding="utf-8"
    )
    return string.Template(text)


def answer_schema(offered: list[Decision] | tuple[Decision, ...]) -> dict[str, Any]:
    """The strict JSON schema of an answer (keys in generation order)."""
    ids = [d.value for d in offered]
    return {
        "type": "object",
        "additionalProperties": False,
        "required": ["perception", "feasibility", "decision", "rationale"],
        "properties": {
            "perception": {"type": "string"},
            "feasibility": {
                "type": "array",
                "items": {
                    "type": "object",
                    "additionalProperties": False,
                    "required": ["option", "feasible", "reason"],
                    "properties": {
                        "option": {"type": "string", "enum": ids},
                        "feasible": {"type": "boolean"},
                        "reason": {"type": "string"},
                    },
                },
            },
            "decision": {"type": "string", "enum": ids},
            "rationale": {"type": "string"},
        },
    }


def build_prompt(query: SceneQuery, scene_text: str) -> Prompt:
    """The messages for ``query`` whose scene reads ``scene_text``."""
    offered = tuple(query.offered)
    ids = ", ".join(d.value for d in offered)
    schema = answer_schema(offered)
    system = (
        template("system.md").substitute().strip()
        + "\n\n"
        + template("answer_format.md")
        .substitute(ids=ids, schema=json.dumps(schema, indent=1))
        .strip()
    )
    user = template("query.md").substitute(
        exemplar=template("exemplar.md").substitute().strip(),
        scene=scene_text.strip(),
        decisions=describe_decisions(list(offered)),
        ids=ids,
    )
    return Prompt(system=system, user=user.strip(), schema=schema, offered=offered)


def exemplar_query() -> SceneQuery:
    """The worked exemplar's scene as a query (the paper's study case).

    A broken-down car stands close ahead in the ego lane of a two-way road;
    the only oncoming car has already gone by. ``prompts/exemplar.md``
    holds this query's scene text exactly (a test keeps them equal).
    """
    objects = np.array(
        [
            # x, y, yaw, speed, length, width, score, kind
            [11.0, 0.1, 0.0, 0.0, 4.6, 1.9, 0.93, ActorKind.VEHICLE],
            [-14.0, 3.6, np.pi, 7.5, 4.6, 1.9, 0.88, ActorKind.VEHICLE],
            [18.0, -3.4, 1.4, 0.0, 0.6, 0.6, 0.71, ActorKind.PEDESTRIAN],
        ],
        dtype=np.float32,
    )
    assert objects.shape[1] == len(OBJECT_COLUMNS)
    road = RoadContext(
        in_junction=False,
        distance_to_junction_m=85.0,
        adjacent=[
            AdjacentLane(
                side=LaneSide.LEFT, offset=1, same_direction=False, crossable=True
            )
        ],
        speed_limit_mps=8.33,
    )
    return SceneQuery(
        tick=1200,
        sim_time_s=60.0,
        request_id="exemplar",
        offered=offered_decisions(road, lane_width_m=3.5, holder_static=True),
        ego_speed_mps=0.0,
        stopped_for_s=12.0,
        objects=objects,
        red_light_prob=0.02,
        stop_sign_prob=0.01,
        junction_prob=0.05,
        road=road,
        lane_index=0,
        lane_count=1,
        lane_width_m=3.5,
        lateral_offset_m=0.0,
        next_command=NavCommand.LANE_FOLLOW,
        junction_rule=JunctionRule.NONE,
        holder_index=0,
        deadline_s=10.0,
    )
