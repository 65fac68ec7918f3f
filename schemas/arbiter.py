"""Messages of the arbiter (``services/arbiter``): handoff mode and records."""

from __future__ import annotations

from pydantic import Field

from schemas.base import Stamped, WireEnum
from schemas.llm import Decision, ReasoningTrace, SceneQuery

__all__ = ["ArbiterState", "DecisionRecord", "Mode"]


class Mode(WireEnum):
    """Handoff state machine of DESIGN §7."""

    E2E = "e2e"  # the fast system drives
    PROTECTIVE_STOP = "protective_stop"  # held stopped by the fast system
    AWAIT_LLM = "await_llm"  # a query is out; the fast system keeps commanding
    SLOW_EXEC = "slow_exec"  # the slow safety controller runs a decision
    SAFE_STOP = "safe_stop"  # fault: no fresh plan, braking


class ArbiterState(Stamped):
    """The arbiter's state at one tick."""

    SCHEMA = "ArbiterState"

    mode: Mode
    reason: str = Field(default="", description="why the last transition happened")
    stop_timer_s: float = Field(ge=0.0)
    plan_age_s: float = Field(ge=0.0)
    query_outstanding: bool = False
    active_decision: Decision | None = None
    decision_elapsed_s: float = Field(default=0.0, ge=0.0)
    target_speed_mps: float = 0.0
    live_workers: int = Field(default=0, ge=0)
    active_rule: str = Field(
        default="", description="safety rule that set this tick's control"
    )
    route_guard: bool = Field(
        default=False,
        description="the fast controller steered along the route's lanes through "
        "a junction (the plan's waypoints had left them)",
    )
    request_id: str = Field(default="", description="outstanding or last query")
    worker_id: str = Field(default="", description="worker that query went to")


class DecisionRecord(Stamped):
    """One slow-system consultation, from query to outcome."""

    SCHEMA = "DecisionRecord"

    request_id: str
    worker_id: str = ""
    offered: list[Decision]
    decision: Decision
    reasoning: ReasoningTrace
    query: SceneQuery | None = Field(default=None, description="what was asked")
    scene_text: str = ""
    prompt: str = ""
    latency_s: float = Field(ge=0.0, description="wall-clock answer time")
    sim_latency_s: float = Field(ge=0.0, description="sim time until it took effect")
    prompt_tokens: int = Field(default=0, ge=0)
    completion_tokens: int = Field(default=0, ge=0)
    backend: str = ""
    model: str = ""
    cache_hit: bool = False
    fallback_reason: str | None = None
    outcome: str = Field(default="", description="applied, completed, aborted, ...")
