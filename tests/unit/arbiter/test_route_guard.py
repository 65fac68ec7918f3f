"""The fast controller's route guard through junctions: it keeps a planner
that loses a turn on the route's lanes, and leaves a planner that drives
the turn alone."""

from __future__ import annotations

import math

import numpy as np

from schemas.planner import Plan
from services.arbiter.config import FastSafetyConfig
from services.arbiter.route_guard import JunctionGuard, junction_path
from services.arbiter.safety import FastController
from services.arbiter.scene import junction_ahead, locate
from services.driving.geometry import Polyline, to_local
from services.driving.road import Lane, Town
from tests.unit.arbiter.roadworld import Ego, StraightRoad, town_of_lanes

RADIUS_M = 12.0
PLAN = np.array([[-40.0, 0.0], [0.0, 0.0], [RADIUS_M, RADIUS_M], [RADIUS_M, 52.0]])
"""A route that turns left at the junction (the plan has a point at each
end of the connector it takes)."""


def _line(points: np.ndarray) -> Polyline:
    return Polyline(np.asarray(points, dtype=np.float64))


def t_junction() -> Town:
    """An approach lane along +x to x = 0, a straight connector to x = 20 and
    a left-turn connector (a quarter circle) to (12, 12) heading +y, and an
    exit lane after each."""
    x = np.linspace(-60.0, 0.0, 61)
    arc = np.linspace(-math.pi / 2, 0.0, 30)
    left = np.column_stack((RADIUS_M * np.cos(arc), RADIUS_M + RADIUS_M * np.sin(arc)))
    lanes = [
        Lane(0, 0, _line(np.column_stack((x, 0 * x))), 3.5, 13.9, successors=[1, 2]),
        Lane(
            1,
            1,
            _line([[0.0, 0.0], [20.0, 0.0]]),
            3.5,
            13.9,
            junction_id=0,
            successors=[3],
            predecessors=[0],
        ),
        Lane(
            2,
            2,
            _line(left),
            3.5,
            13.9,
            junction_id=0,
            successors=[4],
            predecessors=[0],
        ),
        Lane(3, 3, _line([[20.0, 0.0], [200.0, 0.0]]), 3.5, 13.9, predecessors=[1]),
        Lane(
            4,
            4,
            _line([[RADIUS_M, RADIUS_M], [RADIUS_M, 200.0]]),
            3.5,
            13.9,
            predecessors=[2],
        ),
    ]
    return town_of_lanes("t-junction", lanes)


def straight_planner(road: StraightRoad) -> Plan:
    """A planner that has lost the turn: its waypoints run straight ahead of
    the car, whichever way it faces."""
    wp = np.column_stack((2.5 * np.arange(1, 9), np.zeros(8))).astype(np.float32)
    return road.plan(plan_speed_mps=5.0).model_copy(update={"waypoints_m": wp})


def turning_planner(town: Town) -> object:
    """A planner that drives the turn: waypoints along the left connector."""
    path = _line(
        np.vstack(
            (
                town.lanes[0].centre.points,
                town.lanes[2].centre.points[1:],
                town.lanes[4].centre.points[1:],
            )
        )
    )

    def plan(road: StraightRoad) -> Plan:
        e = road.ego
        s, _ = path.project(e.x, e.y)
        world = path.position(s + 2.5 * np.arange(1, 9))
        wp = to_local(world, e.x, e.y, e.yaw).astype(np.float32)
        return road.plan(plan_speed_mps=5.0).model_copy(update={"waypoints_m": wp})

    return plan


def drive(town: Town, planner: object, cfg: FastSafetyConfig, seconds: float):
    """Closed loop through the junction: returns the road and the ticks the
    guard steered."""
    road = StraightRoad(ego=Ego(x=-30.0, v=5.0), plan_speed_mps=5.0)
    fast = FastController(cfg)
    guard = JunctionGuard(
        cfg.route_guard_before_m, cfg.route_guard_after_m, cfg.route_guard_lost_m
    )
    guarded = 0
    for _ in range(int(seconds / 0.05)):
        e = road.ego
        pose = (e.x, e.y, e.yaw)
        place = locate(town, *pose)
        entry = None
        if place is not None and not place.lane.is_connector:
            ahead = junction_ahead(town, place, cfg.route_guard_before_m)
            entry = ahead[2] if ahead is not None else None
        route_path = guard.update(
            town,
            place.lane if place else None,
            place.s_m if place else 0.0,
            entry,
            pose,
            PLAN,
            cfg.look_m,
        )
        result = fast.step(planner(road), e.v, road.t, None, route_path)
        guarded += result.route_guard
        road.step(result.actuation)
    return road, guarded


def test_the_path_follows_the_connector_the_route_takes() -> None:
    town = t_junction()
    found = junction_path(town, town.lanes[0], 52.0, PLAN, after_m=10.0)
    assert found is not None and found.connector_id == 2
    end = found.line.position(found.line.length)
    assert abs(end[0] - RADIUS_M) < 0.1 and RADIUS_M + 9.0 < end[1] < RADIUS_M + 10.5
    # a plan whose points are not at the connector's ends (the car is not
    # on the route's approach) gets no path
    assert junction_path(town, town.lanes[0], 52.0, PLAN + 3.0, after_m=10.0) is None


def test_a_planner_that_loses_the_turn_is_kept_on_the_route() -> None:
    town = t_junction()
    road, guarded = drive(town, straight_planner, FastSafetyConfig(), 14.0)
    assert guarded > 0
    e = road.ego
    # in the exit lane (3.5 m wide), where the planner's straight line takes over
    assert abs(e.x - RADIUS_M) < 1.75 and e.y > RADIUS_M + 8.0
    # without the guard the same planner drives straight on through the turn
    off, never = drive(
        town, straight_planner, FastSafetyConfig(route_guard_m=0.0), 14.0
    )
    assert never == 0 and abs(off.ego.y) < 1.0 and off.ego.x > 20.0


def test_a_planner_that_drives_the_turn_is_left_alone() -> None:
    town = t_junction()
    road, guarded = drive(town, turning_planner(town), FastSafetyConfig(), 14.0)
    assert guarded == 0
    assert abs(road.ego.x - RADIUS_M) < 1.0 and road.ego.y > RADIUS_M + 8.0
