"""Routes on the lane graph: lanes to drive, the dense route and the plan.

A :class:`~schemas.route.RouteSpec` names the road-graph nodes a route
passes; :func:`plan_route` picks lanes through each junction so that as
few lane changes as possible are needed, then produces

- the dense route (points at most 1 m apart, as the Leaderboard densifies
  its routes) with the lane under each point,
- the sparse plan with navigation commands (what the agent is given, like
  CARLA's global plan: a point about every 40 m and at each manoeuvre).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from schemas.route import RouteSpec
from schemas.sim import NavCommand, TurnKind
from services.driving.geometry import cumulative_length, resample
from services.driving.road import Town

__all__ = ["DENSE_SPACING_M", "PlannedRoute", "RouteError", "plan_route"]

LANE_CHANGE_M = 30.0
"""Length of one lane change along the road [m]."""
PLAN_SPACING_M = 40.0
"""Spacing of lane-follow points in the sparse plan [m]."""
DENSE_SPACING_M = 1.0
"""Spacing of the dense route's points (route completion moves in these steps) [m]."""

_TURN_COMMAND = {
    TurnKind.LEFT: NavCommand.LEFT,
    TurnKind.RIGHT: NavCommand.RIGHT,
    TurnKind.STRAIGHT: NavCommand.STRAIGHT,
}


class RouteError(ValueError):
    """A route that cannot be driven on its town (names route and field)."""


@dataclass(frozen=True)
class Piece:
    """A stretch of the route on one lane (or blending between two lanes)."""

    lane_id: int
    s_start_m: float
    s_end_m: float
    to_lane_id: int = -1
    """Set on a lane change: the lane blended into."""


@dataclass
class PlannedRoute:
    """Everything the world needs about one route."""

    spec: RouteSpec | None
    pieces: list[Piece]
    dense: np.ndarray
    """(M, 2) points at most 1 m apart."""
    dense_lane: np.ndarray
    """(M,) lane id under each dense point."""
    plan_xy: np.ndarray
    plan_commands: np.ndarray
    lane_ids: list[int]
    """Lanes driven, in order, without repeats."""

    @property
    def length_m(self) -> float:
        return float(cumulative_length(self.dense)[-1])

    def position_at(self, distance_m: float) -> np.ndarray:
        """A point on the dense route ``distance_m`` from its start."""
        s = cumulative_length(self.dense)
        d = float(np.clip(distance_m, 0.0, s[-1]))
        return np.array(
            [np.interp(d, s, self.dense[:, 0]), np.interp(d, s, self.dense[:, 1])]
        )

    def heading_at(self, distance_m: float) -> float:
        s = cumulative_length(self.dense)
        i = int(np.clip(np.searchsorted(s, distance_m), 1, len(s) - 1))
        d = self.dense[i] - self.dense[i - 1]
        return math.atan2(d[1], d[0])

    def lane_at(self, distance_m: float) -> int:
        s = cumulative_length(self.dense)
        i = int(np.clip(np.searchsorted(s, distance_m), 0, len(s) - 1))
        return int(self.dense_lane[i])


def _err(spec: RouteSpec, field: str, message: str) -> RouteError:
    return RouteError(f"route {spec.id}: {field}: {message}")


def plan_route(town: Town, spec: RouteSpec) -> PlannedRoute:
    """Lay a route spec onto a town (raises :class:`RouteError`)."""
    for node in spec.path:
        if node not in town.nodes:
            raise _err(spec, "path", f"unknown node {node!r} in {town.name}")
    roads = []
    for a, b in zip(spec.path[:-1], spec.path[1:], strict=True):
        try:
            road = town.road_between(a, b)
        except KeyError:
            raise _err(spec, "path", f"no road between {a} and {b}") from None
        lanes = road.lanes_towards(b)
        if not lanes:
            raise _err(spec, "path", f"road {a}-{b} is one-way towards {a}")
        roads.append(lanes)
    # connectors between consecutive roads: (in lane index, out lane index, connector)
    links: list[list[tuple[int, int, int]]] = []
    for i in range(len(roads) - 1):
        options = []
        for k, lane_id in enumerate(roads[i]):
            for conn in town.lanes[lane_id].successors:
                out = town.lanes[conn].successors[0]
                if out in roads[i + 1]:
                    options.append((k, roads[i + 1].index(out), conn))
        if not options:
            raise _err(
                spec,
                "path",
                f"no movement from {spec.path[i]}-{spec.path[i + 1]} "
                f"towards {spec.path[i + 2]} at {spec.path[i + 1]}",
            )
        links.append(options)
    # dynamic programme over entry lane indices: cost = lane changes still needed
    cost: list[dict[int, float]] = [dict() for _ in roads]
    choice: list[dict[int, tuple[int, int, int]]] = [dict() for _ in roads]
    cost[-1] = {k: 0.0 for k in range(len(roads[-1]))}
    for i in range(len(roads) - 2, -1, -1):
        for entry in range(len(roads[i])):
            best = None
            for k_in, k_out, conn in links[i]:
                c = abs(entry - k_in) + cost[i + 1][k_out] + 0.01 * k_in
                if best is None or c < best[0]:
                    best = (c, (k_in, k_out, conn))
            assert best is not None
            cost[i][entry] = best[0]
            choice[i][entry] = best[1]
    entry = min(range(len(roads[0])), key=lambda k: (cost[0][k], k))
    pieces: list[Piece] = []
    for i, lanes in enumerate(roads):
        exit_k = choice[i][entry][0] if i < len(roads) - 1 else entry
        first = town.lanes[lanes[entry]]
        s0 = spec.start_frac * first.length if i == 0 else 0.0
        last_len = town.lanes[lanes[exit_k]].length
        s1 = spec.end_frac * last_len if i == len(roads) - 1 else last_len
        if s1 - s0 < 1.0:
            raise _err(
                spec, "start_frac/end_frac", "the route has no length on its first road"
            )
        pieces.extend(_road_pieces(town, lanes, entry, exit_k, s0, s1, spec))
        if i < len(roads) - 1:
            _, k_out, conn = choice[i][entry]
            pieces.append(Piece(conn, 0.0, town.lanes[conn].length))
            entry = k_out
    return _assemble(town, spec, pieces)


def _road_pieces(
    town: Town,
    lanes: list[int],
    entry: int,
    exit_k: int,
    s0: float,
    s1: float,
    spec: RouteSpec,
) -> list[Piece]:
    changes = abs(exit_k - entry)
    if changes == 0:
        return [Piece(lanes[entry], s0, s1)]
    need = changes * LANE_CHANGE_M
    end = s1 - 15.0
    start = end - need
    if start < s0 + 5.0:
        start = s0 + 5.0
        if start + need > s1:
            raise _err(
                spec,
                "path",
                f"road too short for {changes} lane change(s) on "
                f"{town.lanes[lanes[entry]].from_node}-{town.lanes[lanes[entry]].to_node}",
            )
    step = 1 if exit_k > entry else -1
    out = [Piece(lanes[entry], s0, start)]
    k = entry
    s = start
    while k != exit_k:
        out.append(Piece(lanes[k], s, s + LANE_CHANGE_M, to_lane_id=lanes[k + step]))
        k += step
        s += LANE_CHANGE_M
    out.append(Piece(lanes[exit_k], s, s1))
    return out


def pieces_from_lanes(
    town: Town, lane_ids: list[int], start_s_m: float = 0.0
) -> list[Piece]:
    """Pieces that drive a lane sequence (as in ``PlannedRoute.lane_ids``):
    successive lanes follow each other, or are same-direction neighbours,
    which becomes a lane change placed as :func:`plan_route` places them."""
    pieces: list[Piece] = []
    i, s0 = 0, start_s_m
    while i < len(lane_ids):
        j = i
        while j + 1 < len(lane_ids):
            here = town.lanes[lane_ids[j]]
            nxt = lane_ids[j + 1]
            side = (here.left_id == nxt and here.left_same_direction) or (
                here.right_id == nxt and here.right_same_direction
            )
            if not side:
                break
            j += 1
        first = town.lanes[lane_ids[i]]
        if j == i:
            pieces.append(Piece(first.id, s0, first.length))
        else:
            last = town.lanes[lane_ids[j]]
            end = last.length - 15.0
            start = max(end - (j - i) * LANE_CHANGE_M, s0 + 1.0)
            pieces.append(Piece(first.id, s0, start))
            s = start
            for k in range(i, j):
                pieces.append(
                    Piece(lane_ids[k], s, s + LANE_CHANGE_M, to_lane_id=lane_ids[k + 1])
                )
                s += LANE_CHANGE_M
            pieces.append(Piece(last.id, min(s, last.length), last.length))
        i, s0 = j + 1, 0.0
    return [p for p in pieces if p.s_end_m - p.s_start_m > 0.05]


def dense_path(town: Town, pieces: list[Piece]) -> tuple[np.ndarray, np.ndarray]:
    """Points at most 1 m apart along ``pieces``, and the lane under each."""
    route = _assemble(town, None, pieces)
    return route.dense, route.dense_lane


def _assemble(town: Town, spec: RouteSpec | None, pieces: list[Piece]) -> PlannedRoute:
    chunks, chunk_lanes = [], []
    plan: list[tuple[np.ndarray, NavCommand]] = []
    for piece in pieces:
        lane = town.lanes[piece.lane_id]
        n = max(2, math.ceil((piece.s_end_m - piece.s_start_m) / 0.5) + 1)
        s = np.linspace(piece.s_start_m, piece.s_end_m, n)
        pts = lane.centre.position(s)
        lane_of = np.full(n, piece.lane_id)
        if piece.to_lane_id >= 0:
            target = town.lanes[piece.to_lane_id]
            # lanes of one road are parallel offsets: the same s lines up across them
            t = (s - s[0]) / max(s[-1] - s[0], 1e-6)
            blend = 0.5 - 0.5 * np.cos(np.pi * t)
            pts = (
                pts * (1 - blend[:, None]) + target.centre.position(s) * blend[:, None]
            )
            lane_of = np.where(blend < 0.5, piece.lane_id, piece.to_lane_id)
            side = (
                NavCommand.CHANGE_LANE_LEFT
                if target.id == lane.left_id
                else NavCommand.CHANGE_LANE_RIGHT
            )
            plan.append((pts[0], side))
            plan.append((pts[-1], NavCommand.LANE_FOLLOW))
        elif lane.is_connector:
            junction = town.junctions[lane.junction_id]
            command = (
                _TURN_COMMAND[lane.turn]
                if len(junction.connectors) > 2 and lane.turn
                else NavCommand.LANE_FOLLOW
            )
            plan.append((pts[0], command))
            plan.append((pts[-1], command))
        else:
            for d in np.arange(0.0, piece.s_end_m - piece.s_start_m, PLAN_SPACING_M):
                plan.append(
                    (lane.centre.position(piece.s_start_m + d), NavCommand.LANE_FOLLOW)
                )
        chunks.append(pts)
        chunk_lanes.append(lane_of)
    raw = np.vstack(chunks)
    raw_lanes = np.concatenate(chunk_lanes)
    keep = np.concatenate(([True], np.linalg.norm(np.diff(raw, axis=0), axis=1) > 1e-6))
    raw, raw_lanes = raw[keep], raw_lanes[keep]
    dense = resample(raw, DENSE_SPACING_M)
    # lane under each dense point: nearest raw point
    s_raw = cumulative_length(raw)
    s_dense = cumulative_length(dense)
    idx = np.clip(np.searchsorted(s_raw, s_dense), 0, len(raw) - 1)
    dense_lane = raw_lanes[idx]
    plan.append((dense[-1], NavCommand.LANE_FOLLOW))
    plan_xy = np.array([p for p, _ in plan], dtype=np.float64)
    plan_cmd = np.array([int(c) for _, c in plan], dtype=np.uint8)
    # drop plan points closer than 2 m to the previous one
    keep_plan = np.concatenate(
        ([True], np.linalg.norm(np.diff(plan_xy, axis=0), axis=1) > 2.0)
    )
    lane_ids: list[int] = []
    for lane_id in dense_lane.tolist():
        if not lane_ids or lane_ids[-1] != lane_id:
            lane_ids.append(int(lane_id))
    return PlannedRoute(
        spec=spec,
        pieces=pieces,
        dense=dense,
        dense_lane=dense_lane,
        plan_xy=plan_xy[keep_plan],
        plan_commands=plan_cmd[keep_plan],
        lane_ids=lane_ids,
    )
