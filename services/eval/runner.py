"""Drive routes on a running stack, one at a time per run id.

The runner only talks to ``sim/admin``: load a route, start it, poll its
status until it ends (bounded by a wall-clock limit derived from the
route timeout), then fetch the Leaderboard record.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

from schemas.route import RouteSpec
from schemas.sim import AdminOp, AdminReply, AdminRequest, SimState, TimeMode
from schemas.topics import ADMIN
from services.common.bus import Bus
from services.common.errors import QueryError
from services.common.log import get_logger
from services.sim.scoring import InfractionKind

__all__ = ["RouteOutcome", "drive_route"]

_log = get_logger(__name__)

ADMIN_TIMEOUT_S = 30.0
POLL_S = 0.25


@dataclass
class RouteOutcome:
    """A finished route: its record and how long it took."""

    route: RouteSpec
    record: dict
    wall_s: float


def _admin(bus: Bus, op: AdminOp, **kwargs: object) -> AdminReply:
    return bus.get(ADMIN, AdminRequest(op=op, **kwargs), timeout_s=ADMIN_TIMEOUT_S)  # type: ignore[arg-type]


def _failed_record(route: RouteSpec, index: int, status: str) -> dict:
    return {
        "index": index,
        "route_id": route.id,
        "status": status,
        "infractions": {kind.value: [] for kind in InfractionKind},
        "scores": {"score_route": 0.0, "score_penalty": 1.0, "score_composed": 0.0},
        "meta": {"route_length": 0.0, "duration_game": 0.0, "duration_system": 0.0},
        "lead": {},
    }


def drive_route(
    bus: Bus,
    route: RouteSpec,
    index: int,
    *,
    seed: int,
    wall_limit_s: float,
    time_mode: TimeMode = TimeMode.LOCKSTEP,
    on_progress: Callable[[float, float], None] | None = None,
) -> RouteOutcome:
    """Run one route to its end and return its record (never hangs)."""
    started = time.monotonic()
    try:
        if not bus.wait_for_server(ADMIN, 30.0):
            raise QueryError("no world service answers sim/admin")
        reply = _admin(
            bus, AdminOp.LOAD_ROUTE, route=route, seed=seed, time_mode=time_mode
        )
        if not reply.ok:
            return RouteOutcome(
                route, _failed_record(route, index, f"Failed - {reply.message}"), 0.0
            )
        reply = _admin(bus, AdminOp.START)
        if not reply.ok:
            return RouteOutcome(
                route, _failed_record(route, index, f"Failed - {reply.message}"), 0.0
            )
        deadline = started + wall_limit_s
        while True:
            status = _admin(bus, AdminOp.STATUS).status
            if on_progress is not None:
                on_progress(status.route_progress_pct, status.sim_time_s)
            if status.state is SimState.ENDED:
                break
            if time.monotonic() > deadline:
                _log.warning(
                    "route exceeded its wall-clock limit",
                    route=route.id,
                    limit_s=wall_limit_s,
                )
                _admin(bus, AdminOp.STOP)
                break
            time.sleep(POLL_S)
        result = _admin(bus, AdminOp.RESULTS)
        record = (
            result.record.model_dump(mode="python")
            if result.ok and result.record is not None
            else _failed_record(route, index, "Failed - Simulation crashed")
        )
    except QueryError as exc:
        _log.error("route failed on the bus", route=route.id, error=str(exc))
        record = _failed_record(route, index, "Failed - Simulation crashed")
    record["index"] = index
    return RouteOutcome(route, record, time.monotonic() - started)
