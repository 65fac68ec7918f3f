"""The question put to the slow system: a :class:`~schemas.llm.SceneQuery`.

Built from perception and the HD map only, never from truth (DESIGN §7):

- the participants are the planner's detections (``Plan.objects``) as they
  are, in the ego frame;
- where the car is comes from its GNSS, compass and speed (smoothed by
  :class:`PoseFilter`), located on the map's lanes (``Town.locate``);
- the road around it (lane or junction, the lanes beside it with their
  direction and whether their marking may be crossed, a light or a stop
  sign at the next junction, the speed limit, the distance to that
  junction, how right of way is given there) comes from the map;
- the next navigation command and its distance come from the sparse route
  plan in the SensorFrame;
- the decisions offered are those the map allows
  (``services.slow_llm.decisions.offered_decisions``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from schemas.common import NavCommand
from schemas.llm import (
    AdjacentLane,
    Decision,
    JunctionRule,
    LaneSide,
    RoadContext,
    SceneQuery,
)
from schemas.planner import Plan
from schemas.sim import JunctionControl, LaneMarking, SensorFrame
from services.driving.geometry import wrap_angle
from services.driving.kinematics import EGO_WIDTH_M
from services.driving.road import Lane, Town
from services.slow_llm.decisions import offered_decisions

__all__ = [
    "Placement",
    "PoseFilter",
    "RouteProgress",
    "adjacent_lanes",
    "build_query",
    "junction_ahead",
    "locate",
    "next_command",
    "road_context",
    "signal_ahead_within",
    "upcoming_plan",
]

LOOK_AHEAD_M = 200.0
"""How far along the lanes a junction is looked for [m]."""

_CROSSABLE = (LaneMarking.NONE, LaneMarking.DASHED)


class PoseFilter:
    """GNSS fixes blended with dead reckoning (speed and compass).

    The GNSS is noisy fix to fix; the map lookups and the slow controller's
    lateral offsets need better than that. Each tick the pose is predicted
    from the last one with the measured speed along the compass heading,
    then pulled towards the fix by ``gain``. A jump beyond ``reset_m``
    (a new route) restarts from the fix.
    """

    def __init__(self, gain: float = 0.15, reset_m: float = 8.0) -> None:
        self.gain = gain
        self.reset_m = reset_m
        self._pose: tuple[float, float] | None = None
        self._t: float | None = None
        self.yaw = 0.0

    def reset(self) -> None:
        self._pose, self._t = None, None

    def update(self, frame: SensorFrame) -> tuple[float, float, float]:
        """The smoothed (x, y, yaw) at this frame."""
        gx, gy, yaw = frame.gnss_x_m, frame.gnss_y_m, frame.compass_rad
        t = frame.sim_time_s
        if self._pose is None or self._t is None or t <= self._t:
            self._pose = (gx, gy)
        else:
            dt = t - self._t
            h = 0.5 * (self.yaw + yaw) if abs(wrap_angle(yaw - self.yaw)) < 1 else yaw
            px = self._pose[0] + frame.speed_mps * math.cos(h) * dt
            py = self._pose[1] + frame.speed_mps * math.sin(h) * dt
            if math.hypot(gx - px, gy - py) > self.reset_m:
                px, py = gx, gy
            self._pose = (px + self.gain * (gx - px), py + self.gain * (gy - py))
        self._t, self.yaw = t, yaw
        return self._pose[0], self._pose[1], yaw


@dataclass(frozen=True)
class Placement:
    """Where the car is on the map."""

    lane: Lane
    s_m: float
    offset_m: float
    """From the lane centre, left positive."""


def locate(town: Town, x: float, y: float, yaw: float) -> Placement | None:
    """The car's lane, arc length and offset (None when off the lanes)."""
    found = town.locate(x, y, yaw)
    if found is None:
        return None
    lane_id, s, offset = found
    return Placement(town.lanes[lane_id], s, offset)


def adjacent_lanes(town: Town, lane: Lane) -> list[AdjacentLane]:
    """The lanes beside ``lane`` (two on each side at most), as the car sees them."""
    out: list[AdjacentLane] = []
    for side in (LaneSide.LEFT, LaneSide.RIGHT):
        cur, facing = lane, True  # facing: cur runs the ego's way
        marking = lane.left_marking if side is LaneSide.LEFT else lane.right_marking
        for offset in (1, 2):
            towards_left = (side is LaneSide.LEFT) == facing
            nid = cur.left_id if towards_left else cur.right_id
            same_as_cur = (
                cur.left_same_direction if towards_left else cur.right_same_direction
            )
            if nid < 0:
                break
            nb = town.lanes[nid]
            same = same_as_cur == facing
            out.append(
                AdjacentLane(
                    side=side,
                    offset=offset,
                    same_direction=same,
                    crossable=marking in _CROSSABLE,
                )
            )
            away_left = (side is LaneSide.LEFT) == same
            marking = nb.left_marking if away_left else nb.right_marking
            cur, facing = nb, same
    return out


def junction_ahead(
    town: Town, place: Placement, limit_m: float = LOOK_AHEAD_M
) -> tuple[int, Lane | None, float] | None:
    """(junction id, approach lane, distance to its entry) of the junction the
    car is in (distance 0, approach None) or drives towards along its lanes."""
    lane = place.lane
    if lane.is_connector:
        return lane.junction_id, None, 0.0
    dist = -place.s_m
    for _ in range(32):
        if not lane.successors:
            return None
        nxt = town.lanes[lane.successors[0]]
        end = lane.stop_s_m if lane.stop_s_m is not None else lane.length
        if nxt.is_connector:
            distance = max(dist + end, 0.0)
            return (nxt.junction_id, lane, distance) if distance <= limit_m else None
        dist += lane.length
        if dist > limit_m:
            return None
        lane = nxt
    return None


def signal_ahead_within(town: Town, place: Placement, limit_m: float) -> bool:
    """Whether the car drives towards a signalised junction whose entry is at
    most ``limit_m`` ahead (not when it is already inside one)."""
    ahead = control_line_ahead(town, place, limit_m)
    return ahead is not None and ahead[0] is JunctionRule.SIGNAL


def control_line_ahead(
    town: Town, place: Placement, limit_m: float
) -> tuple[JunctionRule, float] | None:
    """The light or stop sign at the next junction and the distance (m, along
    the lanes from the placed point) to its stop line, where that line is at
    most ``limit_m`` ahead; None at a priority junction or inside one.

    The fast controller stops at this line (HD-map stop lines, as map-based
    stacks do) rather than at the planner's estimate of it, which drifts
    forward once the line is under the bonnet."""
    ahead = junction_ahead(town, place, limit_m=limit_m)
    if ahead is None or ahead[1] is None:
        return None
    junction_id, approach, distance = ahead
    rule = junction_rule(town, junction_id, approach)
    if rule in (JunctionRule.SIGNAL, JunctionRule.STOP):
        return rule, distance
    return None


def junction_rule(town: Town, junction_id: int, approach: Lane | None) -> JunctionRule:
    """How right of way is given to the car at a junction."""
    control = town.junctions[junction_id].control
    if control is JunctionControl.SIGNAL:
        return JunctionRule.SIGNAL
    if control is JunctionControl.ALL_WAY_STOP:
        return JunctionRule.STOP
    if control is JunctionControl.MINOR_STOP and (
        approach is not None and approach.id in town.stop_of_lane
    ):
        return JunctionRule.STOP
    return JunctionRule.PRIORITY


def road_context(town: Town, place: Placement) -> tuple[RoadContext, JunctionRule]:
    """The road around the car and the rule of the junction ahead."""
    lane = place.lane
    ahead = junction_ahead(town, place)
    rule = JunctionRule.NONE
    distance = None
    signal = stop = False
    if ahead is not None:
        junction_id, approach, distance = ahead
        rule = junction_rule(town, junction_id, approach)
        if approach is not None:
            signal = approach.id in town.signal_of_lane
            stop = approach.id in town.stop_of_lane
        else:
            signal = rule is JunctionRule.SIGNAL
            stop = rule is JunctionRule.STOP
    context = RoadContext(
        in_junction=lane.is_connector,
        distance_to_junction_m=None if distance is None else round(distance, 1),
        adjacent=[] if lane.is_connector else adjacent_lanes(town, lane),
        signal_ahead=signal,
        stop_sign_ahead=stop,
        speed_limit_mps=lane.speed_limit_mps,
    )
    return context, rule


def lane_count(town: Town, lane: Lane) -> int:
    """Lanes running the car's way on its road (1 on a connector)."""
    if lane.is_connector:
        return 1
    count, seen = 1, {lane.id}
    for go_left in (True, False):
        cur = lane
        while True:
            nid = cur.left_id if go_left else cur.right_id
            same = cur.left_same_direction if go_left else cur.right_same_direction
            if nid < 0 or not same or nid in seen:
                break
            seen.add(nid)
            count += 1
            cur = town.lanes[nid]
    return count


class RouteProgress:
    """Where the car is along the sparse route plan (monotonic between ticks)."""

    def __init__(self) -> None:
        self.segment = 0

    def reset(self) -> None:
        self.segment = 0

    def update(self, route_xy: np.ndarray, x: float, y: float) -> tuple[int, float]:
        """(segment index, fraction along it) of the car's projection.

        The search looks a few segments around the last one (a route may
        pass the same place twice) and falls back to the whole plan when
        the car is far from all of those or beyond them.
        """
        pts = np.asarray(route_xy, dtype=np.float64).reshape(-1, 2)
        if len(pts) < 2:
            return 0, 0.0
        lo = max(min(self.segment, len(pts) - 2) - 1, 0)
        hi = min(lo + 8, len(pts) - 1)
        k, t, d = _nearest_segment(pts, lo, hi, x, y)
        beyond = k == hi - 1 and t >= 1.0 and hi < len(pts) - 1
        if d > LOST_M or beyond:
            k, t, _ = _nearest_segment(pts, 0, len(pts) - 1, x, y)
        self.segment = k
        return k, t


LOST_M = 25.0
"""Farther than this from the segments near the last one, the whole route
plan is searched."""

UPCOMING_POINTS = 8
"""Plan points ahead that choose the lanes to follow (a plan point every
40 m on a lane and one at each end of a junction connector: 140 m or more)."""


def upcoming_plan(route_xy: np.ndarray, segment: int) -> np.ndarray:
    """The plan points from the start of the car's segment on, ``UPCOMING_POINTS``
    of them: where a route passes the same junction twice, only the pass the
    car is on now chooses the connector to take."""
    pts = np.asarray(route_xy, dtype=np.float64).reshape(-1, 2)
    lo = max(segment, 0)
    return pts[lo : lo + UPCOMING_POINTS]


def _nearest_segment(
    pts: np.ndarray, lo: int, hi: int, x: float, y: float
) -> tuple[int, float, float]:
    a, b = pts[lo:hi], pts[lo + 1 : hi + 1]
    ab = b - a
    denom = np.maximum((ab * ab).sum(axis=1), 1e-9)
    t = np.clip(((np.array([x, y]) - a) * ab).sum(axis=1) / denom, 0.0, 1.0)
    d = np.hypot(*(a + t[:, None] * ab - (x, y)).T)
    k = int(np.argmin(d))
    return lo + k, float(t[k]), float(d[k])


def next_command(
    route_xy: np.ndarray, commands: np.ndarray, segment: int, fraction: float
) -> tuple[NavCommand, float]:
    """The next command other than lane-follow ahead, and its distance along
    the plan (lane-follow and the distance to the end when there is none)."""
    pts = np.asarray(route_xy, dtype=np.float64).reshape(-1, 2)
    cmds = np.asarray(commands).reshape(-1)
    if len(pts) < 2:
        return NavCommand.LANE_FOLLOW, 0.0
    seg = np.hypot(*np.diff(pts, axis=0).T)
    dist = seg[segment] * (1.0 - fraction)
    for k in range(segment + 1, len(pts)):
        code = int(cmds[k]) if k < len(cmds) else int(NavCommand.LANE_FOLLOW)
        if code != int(NavCommand.LANE_FOLLOW):
            try:
                return NavCommand(code), float(dist)
            except ValueError:
                pass
        if k < len(seg):
            dist += seg[k]
    return NavCommand.LANE_FOLLOW, float(dist)


def build_query(
    *,
    request_id: str,
    run: str,
    plan: Plan,
    frame: SensorFrame,
    town: Town | None,
    pose: tuple[float, float, float],
    route: tuple[NavCommand, float],
    stopped_for_s: float,
    holder_row: int,
    holder_static: bool,
    deadline_s: float,
) -> SceneQuery:
    """The SceneQuery of this tick (perception, map and route plan)."""
    place = None if town is None else locate(town, *pose)
    if place is None or town is None:
        road = RoadContext(in_junction=plan.junction_prob > 0.5)
        rule = JunctionRule.NONE
        lane_index, count, width, offset, heading_error = 0, 1, 3.5, 0.0, 0.0
    else:
        road, rule = road_context(town, place)
        lane_index = place.lane.index
        count = lane_count(town, place.lane)
        width, offset = place.lane.width_m, place.offset_m
        heading_error = float(wrap_angle(pose[2] - place.lane.heading_at(place.s_m)))
    offered = offered_decisions(
        road, lane_width_m=width, ego_width_m=EGO_WIDTH_M, holder_static=holder_static
    )
    if place is None:
        offered = [d for d in offered if d in _MAPLESS]
    rows = len(plan.objects)
    return SceneQuery(
        tick=frame.tick,
        sim_time_s=frame.sim_time_s,
        request_id=request_id,
        run=run,
        offered=offered,
        ego_speed_mps=max(float(frame.speed_mps), 0.0),
        stopped_for_s=round(max(stopped_for_s, 0.0), 2),
        objects=np.ascontiguousarray(plan.objects, dtype=np.float32),
        red_light_prob=plan.red_light_prob,
        stop_sign_prob=plan.stop_sign_prob,
        junction_prob=plan.junction_prob,
        road=road,
        lane_index=lane_index,
        lane_count=max(count, lane_index + 1),
        lane_width_m=width,
        lateral_offset_m=round(offset, 2),
        heading_error_rad=round(heading_error, 3),
        next_command=route[0],
        next_command_distance_m=round(max(route[1], 0.0), 1),
        junction_rule=rule,
        holder_index=holder_row if 0 <= holder_row < rows else -1,
        deadline_s=deadline_s,
    )


_MAPLESS = (Decision.HOLD, Decision.STOP, Decision.PROCEED, Decision.CREEP)
"""Off the map nothing lateral can be offered."""
