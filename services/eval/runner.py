"""Drive routes on a running stack, one at a time per run id.

The runner only talks to the world service through its queryables: it
loads a route on ``sim/admin`` (the reply carries the route's length and
Leaderboard time budget, from which the wall-clock limit follows), asks
``sim/map`` for the town when the caller wants to draw it, starts the
route, polls its status until it ends, then fetches the Leaderboard record
and names it as Leaderboard 1.0 does (``RouteScenario_<n>``). With a
:class:`~services.eval.watch.RunWatch` it also keeps the run's arbiter
states for the route's timeline and feeds the live display.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from schemas.route import RouteSpec
from schemas.sim import (
    AdminOp,
    AdminReply,
    AdminRequest,
    MapData,
    MapRequest,
    SimState,
    SimStatus,
    TimeMode,
)
from schemas.topics import ADMIN, MAP
from services.common.bus import Bus
from services.common.errors import QueryError
from services.common.log import get_logger
from services.eval.watch import Live, RunWatch
from services.sim.scoring import InfractionKind

__all__ = [
    "Interrupted",
    "RouteOutcome",
    "drive_route",
    "leaderboard_route_id",
    "wall_limit_s",
]

_log = get_logger(__name__)

ADMIN_TIMEOUT_S = 30.0
POLL_S = 0.25
WALL_PER_SIM_S = 2.0
"""Wall-clock seconds allowed per second of the route's sim-time budget."""
WALL_EXTRA_S = 120.0
"""Wall-clock seconds allowed on top, for start-up and a slow machine."""


class Interrupted(Exception):
    """The evaluation was interrupted while this route ran (it was stopped)."""


@dataclass
class RouteOutcome:
    """A finished route: its record, how long it took, and its map if asked for."""

    route: RouteSpec
    record: dict
    wall_s: float
    map: MapData | None = None


def leaderboard_route_id(route_number: int) -> str:
    """The route id Leaderboard 1.0 writes (route_parser: ``RouteScenario_<id>``);
    ``merge_statistics.py`` sorts records by the number after the underscore."""
    return f"RouteScenario_{route_number}"


def wall_limit_s(route_timeout_s: float) -> float:
    """Wall-clock limit of a route whose Leaderboard sim-time budget is given."""
    return WALL_PER_SIM_S * route_timeout_s + WALL_EXTRA_S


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


def _named(
    record: dict,
    route: RouteSpec,
    index: int,
    route_number: int,
    repetition: int,
    seed: int,
) -> dict:
    """The record under its Leaderboard name and evaluation index, with the route
    file's id, the repetition and the seed kept beside it in ``lead``."""
    record["index"] = index
    record["route_id"] = leaderboard_route_id(route_number)
    lead = record.setdefault("lead", {})
    lead["route_file_id"] = route.id
    lead["repetition"] = repetition
    lead["seed"] = seed
    return record


def _fetch_map(bus: Bus, route: RouteSpec) -> MapData | None:
    try:
        return bus.get(MAP, MapRequest(), timeout_s=ADMIN_TIMEOUT_S)
    except QueryError as exc:  # only the plot needs it
        _log.warning("no map for the plot", route=route.id, error=str(exc))
        return None


def drive_route(
    bus: Bus,
    route: RouteSpec,
    index: int,
    *,
    route_number: int | None = None,
    repetition: int = 0,
    seed: int,
    time_mode: TimeMode = TimeMode.LOCKSTEP,
    want_map: bool = False,
    watch: RunWatch | None = None,
    on_status: Callable[[SimStatus, Live | None], None] | None = None,
    cancel: threading.Event | None = None,
) -> RouteOutcome:
    """Run one route to its end and return its record (never hangs).

    Args:
        index: position of the route in this evaluation (the record's ``index``).
        route_number: position of the route in its file, the ``<n>`` of its
            ``RouteScenario_<n>`` id (default: ``index``).
        repetition: which repetition of the route this is (kept in ``lead``).
        want_map: also fetch the town's map from ``sim/map`` (for the plots).
        watch: follows the run's arbiter and events; its samples go into the
            record's ``lead.arbiter`` (a trace, written beside the results).
        on_status: called at every poll with the world's status and the
            watch's live figures.
        cancel: once set, the route is stopped and :class:`Interrupted` raised.

    Raises:
        Interrupted: ``cancel`` was set before the route ended.
    """
    started = time.monotonic()
    number = index if route_number is None else route_number
    town_map: MapData | None = None

    def named(record: dict) -> dict:
        return _named(record, route, index, number, repetition, seed)

    def failed(status: str, wall_s: float = 0.0) -> RouteOutcome:
        record = named(_failed_record(route, index, status))
        return RouteOutcome(route, record, wall_s, town_map)

    arbiter: dict[str, Any] | None = None
    try:
        if not bus.wait_for_server(ADMIN, 30.0):
            raise QueryError("no world service answers sim/admin")
        reply = _admin(
            bus, AdminOp.LOAD_ROUTE, route=route, seed=seed, time_mode=time_mode
        )
        if not reply.ok:
            return failed(f"Failed - {reply.message}")
        limit_s = wall_limit_s(reply.status.route_timeout_s)
        if want_map:
            town_map = _fetch_map(bus, route)
        if watch is not None:
            watch.begin(route.id)
        reply = _admin(bus, AdminOp.START)
        if not reply.ok:
            return failed(f"Failed - {reply.message}")
        deadline = started + limit_s
        while True:
            status = _admin(bus, AdminOp.STATUS).status
            live = None
            if watch is not None:
                watch.poll()
                live = watch.live()
            if on_status is not None:
                on_status(status, live)
            if status.state is SimState.ENDED:
                break
            if cancel is not None and cancel.is_set():
                _admin(bus, AdminOp.STOP)
                raise Interrupted(route.id)
            if time.monotonic() > deadline:
                _log.warning(
                    "route exceeded its wall-clock limit",
                    route=route.id,
                    limit_s=limit_s,
                )
                _admin(bus, AdminOp.STOP)
                break
            time.sleep(POLL_S)
        result = _admin(bus, AdminOp.RESULTS)
        if watch is not None:
            arbiter = watch.finish()
        record = (
            result.record.model_dump(mode="python")
            if result.ok and result.record is not None
            else _failed_record(route, index, "Failed - Simulation crashed")
        )
    except QueryError as exc:
        if cancel is not None and cancel.is_set():
            raise Interrupted(route.id) from exc
        _log.error("route failed on the bus", route=route.id, error=str(exc))
        return failed("Failed - Simulation crashed", time.monotonic() - started)
    if arbiter is not None and arbiter["rows"]:
        record.setdefault("lead", {})["arbiter"] = arbiter
    return RouteOutcome(route, named(record), time.monotonic() - started, town_map)
