"""The handoff between the fast and the slow system (DESIGN §7).

::

    E2E ── held by an obstacle ──► PROTECTIVE_STOP ── timer ≥ threshold ──► AWAIT_LLM
     ▲                               ▲   │ moving again, released           │
     │                               │   ▼                                  │
     │                               └─── HOLD or no answer (cooldown) ◄────┤
     │                               ▲                                      │ decision
     │                               └── aborted (cooldown) ── SLOW_EXEC ◄──┘
     └──────────── completed, or its duration over ────────────┘

    SAFE_STOP: from any mode when no fresh plan came for stale_plan_s;
    back to E2E when plans return.

- The stop timer runs only while the car stands (below ``held_speed_mps``)
  because the fast system holds it for an obstacle although the route goes
  on; a red light or a stop sign stops it (``traffic_stop``).
- Past ``wait_threshold_s`` one query goes out (when the slow system is on
  and a worker lives); the fast system keeps commanding meanwhile.
- HOLD (or no usable answer) returns to PROTECTIVE_STOP, and the next query
  waits ``hold_cooldown_s``; the timer keeps running.
- A decision runs until the slow safety controller reports it completed or
  aborted, or until its ``max_duration_s`` (``DECISION_TABLE``) is over.

:func:`next_mode` is pure: state and inputs in, the next state, the reason
and the one effect the service must carry out, out.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, replace
from typing import Any

from schemas.arbiter import Mode
from schemas.llm import Decision
from services.arbiter.config import HandoffConfig
from services.slow_llm.decisions import DECISION_TABLE

__all__ = [
    "Answer",
    "Effect",
    "HandoffInputs",
    "HandoffState",
    "SignalWait",
    "SlowStatus",
    "Transition",
    "next_mode",
]


@dataclass
class SignalWait:
    """How long the car has stood before a signalised or stop-controlled
    junction, whatever held it meanwhile (the red, crossing traffic, or a
    plan that stands at the green). Up to a limit longer than any red phase
    that is waiting for the light; beyond it the car is stuck (a light
    misread, a plan that does not dare), and the stop counts as a
    protective stop."""

    waited_s: float = 0.0

    def update(
        self, standing_at_signal: bool, plan_stands: bool, dt_s: float, limit_s: float
    ) -> bool:
        """True while a plan that stands (``plan_stands``: the rule that holds
        the car is the plan's own stop) still counts as waiting for the light."""
        self.waited_s = self.waited_s + dt_s if standing_at_signal else 0.0
        return standing_at_signal and plan_stands and self.waited_s <= limit_s

    def stalled(self, limit_s: float) -> bool:
        """The car has stood before the light or the sign for longer than
        any red phase: whatever holds it (a light misread, crossing traffic
        the plan never finds its gap in), it is stuck, and the stop is a
        protective stop."""
        return self.waited_s > limit_s


class SlowStatus(enum.StrEnum):
    """Where the slow safety controller stands with its decision."""

    RUNNING = "running"
    COMPLETED = "completed"
    ABORTED = "aborted"


class Effect(enum.StrEnum):
    """What the service must do because of a transition."""

    NONE = "none"
    SEND_QUERY = "send_query"
    START_DECISION = "start_decision"
    END_DECISION = "end_decision"
    CANCEL = "cancel"
    """Drop the outstanding query or the running decision."""


@dataclass(frozen=True)
class Answer:
    """The slow system's answer as it takes effect this tick."""

    decision: Decision
    reason: str = ""
    """Why it is what it is (a fallback reason, or empty)."""


@dataclass(frozen=True)
class HandoffInputs:
    """What the handoff looks at in one tick."""

    sim_time_s: float
    dt_s: float
    plan_age_s: float
    speed_mps: float
    obstacle_hold: bool
    """The fast system holds the car for an object although the route goes on."""
    traffic_stop: bool = False
    """A red light or a stop sign is being obeyed."""
    llm_enabled: bool = True
    live_workers: int = 0
    answer: Answer | None = None
    """The answer to the outstanding query, when it takes effect now."""
    slow_status: SlowStatus | None = None
    slow_reason: str = ""


@dataclass(frozen=True)
class HandoffState:
    """The handoff's memory between ticks."""

    mode: Mode = Mode.E2E
    stop_timer_s: float = 0.0
    released_s: float = 0.0
    """Time not held since the protective stop began (resets when held)."""
    cooldown_until_s: float = 0.0
    query_sent_s: float | None = None
    decision: Decision | None = None
    decision_started_s: float | None = None
    reason: str = ""


@dataclass(frozen=True)
class Transition:
    state: HandoffState
    reason: str
    effect: Effect = Effect.NONE

    @property
    def mode(self) -> Mode:
        return self.state.mode


def _go(
    state: HandoffState, reason: str, effect: Effect = Effect.NONE, **changes: Any
) -> Transition:
    new = replace(state, reason=reason, **changes)
    return Transition(new, reason, effect)


def _back_to_e2e(state: HandoffState, reason: str, effect: Effect) -> Transition:
    return _go(
        state,
        reason,
        effect,
        mode=Mode.E2E,
        stop_timer_s=0.0,
        released_s=0.0,
        query_sent_s=None,
        decision=None,
        decision_started_s=None,
    )


def next_mode(
    state: HandoffState, inputs: HandoffInputs, cfg: HandoffConfig
) -> Transition:
    """The next handoff state for one tick."""
    i, t = inputs, inputs.sim_time_s
    mode = state.mode
    held = i.obstacle_hold and not i.traffic_stop and i.speed_mps < cfg.held_speed_mps

    if i.plan_age_s > cfg.stale_plan_s:
        if mode is Mode.SAFE_STOP:
            return Transition(state, state.reason)
        effect = (
            Effect.CANCEL if mode in (Mode.AWAIT_LLM, Mode.SLOW_EXEC) else Effect.NONE
        )
        return _go(
            _back_to_e2e(state, "", Effect.NONE).state,
            f"no fresh plan for {i.plan_age_s:.2f} s: braking",
            effect,
            mode=Mode.SAFE_STOP,
        )
    if mode is Mode.SAFE_STOP:
        return _back_to_e2e(state, "plans are fresh again", Effect.NONE)

    if mode is Mode.E2E:
        if held:
            return _go(
                state,
                "held at a standstill by an obstacle",
                mode=Mode.PROTECTIVE_STOP,
                stop_timer_s=i.dt_s,
                released_s=0.0,
            )
        return Transition(state, state.reason)

    if mode in (Mode.PROTECTIVE_STOP, Mode.AWAIT_LLM):
        timer = state.stop_timer_s + (i.dt_s if held else 0.0)
        released = 0.0 if held else state.released_s + i.dt_s
        state = replace(state, stop_timer_s=timer, released_s=released)
        if mode is Mode.AWAIT_LLM and i.answer is not None:
            answer = i.answer
            if answer.decision is Decision.HOLD:
                why = f"HOLD ({answer.reason})" if answer.reason else "HOLD"
                return _go(
                    state,
                    f"{why}: waiting, next query after {cfg.hold_cooldown_s:g} s",
                    mode=Mode.PROTECTIVE_STOP,
                    cooldown_until_s=t + cfg.hold_cooldown_s,
                    query_sent_s=None,
                )
            return _go(
                state,
                f"executing {answer.decision.value}",
                Effect.START_DECISION,
                mode=Mode.SLOW_EXEC,
                decision=answer.decision,
                decision_started_s=t,
                query_sent_s=None,
            )
        if i.speed_mps > cfg.moving_speed_mps:
            effect = Effect.CANCEL if mode is Mode.AWAIT_LLM else Effect.NONE
            return _back_to_e2e(state, "moving again", effect)
        if released > cfg.release_s:
            effect = Effect.CANCEL if mode is Mode.AWAIT_LLM else Effect.NONE
            return _back_to_e2e(state, "no longer held", effect)
        if mode is Mode.AWAIT_LLM:
            return Transition(state, state.reason)
        if timer < cfg.wait_threshold_s:
            return Transition(state, state.reason)
        if t < state.cooldown_until_s:
            return _go(state, "cooling down after the last answer")
        if not i.llm_enabled:
            return _go(state, "held; the slow system is off")
        if i.live_workers <= 0:
            return _go(state, "held; no live LLM worker")
        return _go(
            state,
            f"held {timer:.1f} s: asking the slow system",
            Effect.SEND_QUERY,
            mode=Mode.AWAIT_LLM,
            query_sent_s=t,
        )

    # SLOW_EXEC
    decision = state.decision
    assert decision is not None and state.decision_started_s is not None
    if i.slow_status is SlowStatus.COMPLETED:
        return _back_to_e2e(state, f"{decision.value} completed", Effect.END_DECISION)
    if i.slow_status is SlowStatus.ABORTED:
        why = f": {i.slow_reason}" if i.slow_reason else ""
        return _go(
            state,
            f"{decision.value} aborted{why}",
            Effect.END_DECISION,
            mode=Mode.PROTECTIVE_STOP,
            decision=None,
            decision_started_s=None,
            released_s=0.0,
            cooldown_until_s=t + cfg.abort_cooldown_s,
        )
    elapsed = t - state.decision_started_s
    if elapsed >= DECISION_TABLE[decision].max_duration_s:
        return _back_to_e2e(
            state, f"{decision.value} ran its {elapsed:.1f} s", Effect.END_DECISION
        )
    return Transition(state, state.reason)
