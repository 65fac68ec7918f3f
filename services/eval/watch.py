"""What the evaluator follows of its own run while a route is driven.

A :class:`RunWatch` subscribes to the run's ``arbiter/state``,
``arbiter/decisions`` and ``sim/events`` (keys under its bus's run id,
so parallel runs on one router never mix) and keeps, for the route being
driven:

- samples of the arbiter's state for the route's timeline: every
  :data:`SAMPLE_EVERY_TICKS` ticks (the sim's trace rate) and at every
  tick where the mode, the active safety rule, the decision or the query
  changes, so each transition is in the file at its exact tick;
- the LLM consultations (one per request id, the newest record of each)
  and the infractions, for the live display.

State arrives through a callback (its topic keeps only the newest
message, and every tick is wanted); the callback only appends under a
lock. Decisions and events queue in their subscriptions and are read by
:meth:`RunWatch.poll`, which the runner calls from its own loop.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Any

from schemas.arbiter import ArbiterState, DecisionRecord
from schemas.sim import EventKind, SimEvent
from schemas.topics import ARBITER_STATE, DECISIONS, EVENTS
from services.common.bus import Bus

__all__ = ["ARBITER_COLUMNS", "SAMPLE_EVERY_TICKS", "Live", "RunWatch"]

SAMPLE_EVERY_TICKS = 10
"""Arbiter state sampling between changes (the sim's trace: every 10 ticks)."""

ARBITER_COLUMNS: tuple[str, ...] = (
    "sim_time_s",
    "tick",
    "mode",
    "stop_timer_s",
    "active_rule",
    "target_speed_mps",
    "query_outstanding",
    "active_decision",
    "route_guard",
)
"""Columns of the arbiter samples in a route's trace file."""


@dataclass
class Live:
    """The route being driven, as far as the evaluator knows it now."""

    route_id: str = ""
    mode: str = ""
    """The arbiter's mode at its newest state ("" without an arbiter)."""
    stop_timer_s: float = 0.0
    llm_calls: int = 0
    last_decision: str = ""
    """Decision of the newest consultation, e.g. ``OVERTAKE_LEFT``."""
    infractions: int = 0
    events: list[str] = field(default_factory=list)
    """Lines worth printing on their own (decisions, infractions), not yet taken."""


def _row(state: ArbiterState) -> list[Any]:
    return [
        round(state.sim_time_s, 2),
        state.tick,
        state.mode.value,
        round(state.stop_timer_s, 2),
        state.active_rule,
        round(state.target_speed_mps, 2),
        state.query_outstanding,
        state.active_decision.value if state.active_decision else "",
        state.route_guard,
    ]


def _change_key(state: ArbiterState) -> tuple[Any, ...]:
    return (
        state.mode,
        state.active_rule,
        state.active_decision,
        state.query_outstanding,
        state.route_guard,
    )


class RunWatch:
    """Follows one run's arbiter and events (see the module doc)."""

    def __init__(self, bus: Bus) -> None:
        self.bus = bus
        self._lock = threading.Lock()
        self._rows: list[list[Any]] = []
        self._last_key: tuple[Any, ...] | None = None
        self._last_tick = -1
        self._following = False
        self._live = Live()
        self._decisions: dict[str, DecisionRecord] = {}
        self._states = bus.subscribe(ARBITER_STATE, on_message=self._on_state)
        self._decision_sub = bus.subscribe(DECISIONS)
        self._event_sub = bus.subscribe(EVENTS)

    # -- transport thread -------------------------------------------------------
    def _on_state(self, state: ArbiterState) -> None:
        with self._lock:
            if not self._following:
                return
            if state.tick < self._last_tick:
                return  # an older tick overtaken on the way; or the last route
            key = _change_key(state)
            if key != self._last_key or state.tick % SAMPLE_EVERY_TICKS == 0:
                self._rows.append(_row(state))
            self._last_key, self._last_tick = key, state.tick
            self._live.mode = state.mode.value
            self._live.stop_timer_s = state.stop_timer_s

    # -- the runner's thread ------------------------------------------------------
    def begin(self, route_id: str) -> None:
        """Forget the last route and follow ``route_id`` from now on."""
        self._decision_sub.drain()
        self._event_sub.drain()
        with self._lock:
            self._rows, self._last_key, self._last_tick = [], None, -1
            self._decisions = {}
            self._live = Live(route_id=route_id)
            self._following = True

    def poll(self) -> None:
        """Take the decisions and events that arrived since the last call."""
        records = self._decision_sub.drain()
        events = self._event_sub.drain()
        with self._lock:
            live = self._live
            for record in records:
                new = record.request_id not in self._decisions
                self._decisions[record.request_id] = record
                if new:
                    live.llm_calls += 1
                    live.last_decision = record.decision.value
                    live.events.append(
                        f"t={record.sim_time_s:6.1f} s  LLM decision "
                        f"{record.decision.value} (worker {record.worker_id or '?'}, "
                        f"{record.latency_s:.2f} s)"
                    )
            for event in events:
                self._event(live, event)

    @staticmethod
    def _event(live: Live, event: SimEvent) -> None:
        if event.route_id != live.route_id:
            return
        if event.kind is EventKind.INFRACTION:
            live.infractions += 1
            live.events.append(
                f"t={event.sim_time_s:6.1f} s  infraction: {event.message}"
            )

    def live(self) -> Live:
        """A copy of the live figures; the pending lines move to the copy."""
        with self._lock:
            live = self._live
            copy = Live(**{**live.__dict__, "events": list(live.events)})
            live.events.clear()
            return copy

    def finish(self) -> dict[str, Any]:
        """Stop following; the route's arbiter samples as a trace entry
        (``{"columns": [...], "rows": [...]}``, no rows without an arbiter)."""
        self.poll()
        with self._lock:
            self._following = False
            rows, self._rows = self._rows, []
        return {"columns": list(ARBITER_COLUMNS), "rows": rows}

    def close(self) -> None:
        for sub in (self._states, self._decision_sub, self._event_sub):
            sub.close()
