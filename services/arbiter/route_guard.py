"""The route's lanes through the next junction, for the fast controller's
lateral guard.

A behaviour-cloned planner is weakest inside junctions: the lane markings
end, the target point swings round the car in a turn, and a frame of a
situation it saw little of can turn its waypoints the wrong way halfway
through a turn. Leaderboard 1.0 ends a route that leaves the route's
lanes (route deviation), so a turn left halfway loses the rest of it.
Map-based stacks steer on the route's lanes there; this stack keeps the
planner's waypoints while they stay with those lanes and falls back on
the lanes only when the waypoints leave them (the fast controller's
``route_guard_m``).

:class:`JunctionGuard` latches, on the approach to a junction, the lane
centre from the car through the connector the route takes to
``after_m`` into the exit lane. The connector must start and end at
points of the sparse route plan (the plan has a point at each end of
every connector it takes), so a car that is not on the route's approach
lane (a lane change not yet made) is never guarded onto another turn.
The latch holds until the car is past the end of that path or has lost
it (more than ``lost_m`` beside it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.driving.geometry import Polyline, to_local
from services.driving.road import Lane, Town

__all__ = [
    "JunctionGuard",
    "JunctionPath",
    "junction_path",
    "route_distance",
    "route_successor",
]

ON_PLAN_M = 1.0
"""A connector end this close to a plan point is on the route."""
STEP_M = 1.0


def route_distance(lane: Lane, route: np.ndarray) -> float:
    """Mean distance of five points along ``lane`` to the nearest route point."""
    probe = lane.position(np.linspace(0.0, lane.length, 5))
    d = np.hypot(
        probe[:, None, 0] - route[None, :, 0], probe[:, None, 1] - route[None, :, 1]
    )
    return float(d.min(axis=1).mean())


def route_successor(town: Town, lane: Lane, route: np.ndarray) -> Lane | None:
    """The successor of ``lane`` nearest the route plan (None at a dead end)."""
    options = [town.lanes[k] for k in lane.successors]
    if not options:
        return None
    if len(options) > 1 and len(route):
        return min(options, key=lambda ln: route_distance(ln, route))
    return options[0]


@dataclass(frozen=True)
class JunctionPath:
    """The route's lane centre through one junction."""

    line: Polyline
    connector_id: int
    end_s: float
    """Arc length where the guard lets go (``after_m`` into the exit lane)."""


def _on_plan(point: np.ndarray, route: np.ndarray) -> bool:
    d = np.hypot(route[:, 0] - point[0], route[:, 1] - point[1])
    return bool(d.min() <= ON_PLAN_M)


def junction_path(
    town: Town,
    lane: Lane,
    s_m: float,
    route_xy: np.ndarray,
    after_m: float,
) -> JunctionPath | None:
    """The lane centre from arc length ``s_m`` of the approach ``lane``
    through the route's connector at its end and ``after_m`` along the exit
    lane; None when the connector there is not one the route takes."""
    route = np.asarray(route_xy, dtype=np.float64).reshape(-1, 2)
    if lane.is_connector or not len(route):
        return None
    connector = route_successor(town, lane, route)
    if connector is None or not connector.is_connector:
        return None
    if not (
        _on_plan(connector.position(0.0), route)
        and _on_plan(connector.position(connector.length), route)
    ):
        return None
    chunks = [lane.position(np.arange(min(s_m, lane.length), lane.length, STEP_M))]
    chunks.append(connector.position(np.arange(0.0, connector.length, STEP_M)))
    chunks.append(connector.position(np.array([connector.length])))
    end_s = (lane.length - min(s_m, lane.length)) + connector.length + after_m
    covered, cur = connector.length, connector
    while covered < connector.length + after_m:
        nxt = route_successor(town, cur, route)
        if nxt is None:
            break
        take = min(nxt.length, connector.length + after_m - covered)
        chunks.append(nxt.position(np.arange(0.0, take, STEP_M)))
        chunks.append(nxt.position(np.array([take])))
        covered += nxt.length
        cur = nxt
    pts = np.vstack([c for c in chunks if len(c)])
    keep = np.concatenate(([True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > 0.2))
    pts = pts[keep]
    if len(pts) < 2:
        return None
    line = Polyline(pts)
    return JunctionPath(line, connector.id, min(end_s, line.length))


class JunctionGuard:
    """Latches the route's path through the next junction and hands the
    fast controller its part ahead of the car, in the car's frame."""

    def __init__(self, before_m: float, after_m: float, lost_m: float) -> None:
        self.before_m = before_m
        self.after_m = after_m
        self.lost_m = lost_m
        self.path: JunctionPath | None = None

    def reset(self) -> None:
        self.path = None

    def update(
        self,
        town: Town | None,
        lane: Lane | None,
        s_m: float,
        gap_to_entry_m: float | None,
        pose: tuple[float, float, float],
        route_xy: np.ndarray,
        ahead_m: float,
    ) -> np.ndarray | None:
        """The route's path from the car to ``ahead_m`` beyond it (ego frame,
        starting at the car's centre), or None where no junction is guarded.

        ``lane`` and ``s_m`` place the car on the map (None: off it);
        ``gap_to_entry_m`` is the distance along the lanes to the entry of
        the junction ahead (None: none near)."""
        if (
            self.path is None
            and town is not None
            and lane is not None
            and not lane.is_connector
            and gap_to_entry_m is not None
            and gap_to_entry_m <= self.before_m
        ):
            self.path = junction_path(town, lane, s_m, route_xy, self.after_m)
        if self.path is None:
            return None
        line = self.path.line
        s, offset = line.project(pose[0], pose[1])
        if s >= self.path.end_s or abs(offset) > self.lost_m:
            self.path = None
            return None
        ahead = line.position(np.arange(s + STEP_M, s + ahead_m + STEP_M, STEP_M))
        local = to_local(ahead, *pose)
        return np.vstack(([0.0, 0.0], local))
