"""Messages of the slow system (``services/slow_llm``).

The arbiter sends a :class:`SceneQuery` built from the fast system's
perception and the HD map (never from truth); a worker answers with a
:class:`DecisionReply` naming one of the offered decisions.
"""

from __future__ import annotations

import math

from pydantic import Field

from schemas.base import Message, Stamped, WireEnum
from schemas.common import NavCommand
from schemas.ndarray import NDArray
from schemas.planner import OBJECT_COLUMNS

__all__ = [
    "AdjacentLane",
    "Decision",
    "DecisionReply",
    "JunctionRule",
    "LaneSide",
    "ReasoningTrace",
    "RoadContext",
    "SceneQuery",
]


class Decision(WireEnum):
    """High-level manoeuvres the slow system may choose (DESIGN §7)."""

    HOLD = "HOLD"
    PROCEED = "PROCEED"
    CREEP = "CREEP"
    NUDGE_LEFT = "NUDGE_LEFT"
    NUDGE_RIGHT = "NUDGE_RIGHT"
    LANE_CHANGE_LEFT = "LANE_CHANGE_LEFT"
    LANE_CHANGE_RIGHT = "LANE_CHANGE_RIGHT"
    OVERTAKE_LEFT = "OVERTAKE_LEFT"
    STOP = "STOP"


class LaneSide(WireEnum):
    """Side of the ego's lane."""

    LEFT = "left"
    RIGHT = "right"


class JunctionRule(WireEnum):
    """How right of way is given at the junction the ego is in or approaches."""

    SIGNAL = "signal"  # traffic lights
    STOP = "stop"  # the ego has a stop sign
    PRIORITY = "priority"  # priority rules: yield to the major road, or have it
    NONE = "none"  # no junction ahead


class AdjacentLane(Message):
    """A lane beside the ego's, from the HD map."""

    SCHEMA = "AdjacentLane"

    side: LaneSide
    offset: int = Field(ge=1, description="1 = next lane, 2 = the one after")
    same_direction: bool
    crossable: bool = Field(description="marking allows crossing (not solid)")


class RoadContext(Message):
    """Road topology around the ego, from the HD map."""

    SCHEMA = "RoadContext"

    in_junction: bool
    distance_to_junction_m: float | None = None
    adjacent: list[AdjacentLane] = Field(default_factory=list)
    signal_ahead: bool = False
    stop_sign_ahead: bool = False
    speed_limit_mps: float = Field(default=0.0, ge=0.0)


class SceneQuery(Stamped):
    """Ask a worker for a decision."""

    SCHEMA = "SceneQuery"

    request_id: str = Field(min_length=1, max_length=128)
    run: str = ""
    offered: list[Decision] = Field(min_length=1)
    ego_speed_mps: float = Field(ge=0.0)
    stopped_for_s: float = Field(ge=0.0)
    objects: NDArray("float32", (None, len(OBJECT_COLUMNS))) = Field(
        description="perceived objects in the ego frame, columns OBJECT_COLUMNS"
    )
    red_light_prob: float = Field(ge=0.0, le=1.0)
    stop_sign_prob: float = Field(ge=0.0, le=1.0)
    junction_prob: float = Field(ge=0.0, le=1.0)
    road: RoadContext
    lane_index: int = Field(default=0, ge=0, description="0 = rightmost lane")
    lane_count: int = Field(default=1, ge=1, description="lanes of the ego's direction")
    lane_width_m: float = Field(default=3.5, gt=0.0)
    lateral_offset_m: float = Field(
        default=0.0, description="ego centre from its lane centre, left positive [m]"
    )
    heading_error_rad: float = Field(
        default=0.0,
        ge=-math.pi,
        le=math.pi,
        description="ego heading minus its lane's heading, left positive [rad]: "
        "objects are placed in lanes along the lane, not along the car",
    )
    next_command: NavCommand = Field(
        default=NavCommand.LANE_FOLLOW, description="next navigation command"
    )
    next_command_distance_m: float = Field(
        default=0.0, ge=0.0, description="distance to where it applies [m]"
    )
    junction_rule: JunctionRule = JunctionRule.NONE
    holder_index: int = Field(
        default=-1,
        ge=-1,
        description="row of objects that holds the ego in its stop, -1 if none",
    )
    deadline_s: float = Field(gt=0.0, description="wall-clock budget for the answer")


class ReasoningTrace(Message):
    """The three chain-of-thought phases of the LeAD prompt."""

    SCHEMA = "ReasoningTrace"

    perception: str = ""
    feasibility: str = ""
    decision: str = ""


class DecisionReply(Message):
    """A worker's answer."""

    SCHEMA = "DecisionReply"

    request_id: str
    worker_id: str
    decision: Decision
    reasoning: ReasoningTrace
    valid: bool = Field(description="False when the answer was replaced by HOLD")
    fallback_reason: str | None = None
    backend: str
    model: str = ""
    latency_s: float = Field(ge=0.0)
    prompt_tokens: int = Field(default=0, ge=0)
    completion_tokens: int = Field(default=0, ge=0)
    cache_hit: bool = False
    scene_text: str = ""
    prompt: str = Field(default="", description="the full prompt sent, if any")
