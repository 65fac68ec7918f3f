"""The slow safety controller on a straight two-way road built by hand."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pytest

from schemas.common import ActorKind
from schemas.llm import Decision, JunctionRule
from schemas.sim import LaneMarking
from services.arbiter.config import FastSafetyConfig, SlowSafetyConfig
from services.arbiter.modes import SlowStatus
from services.arbiter.safety import FastController, MapStopLine, Rule
from services.arbiter.slow_safety import SlowController, offset_profile
from services.driving.geometry import Polyline
from services.driving.road import Lane, Town
from tests.unit.arbiter.roadworld import (
    Body,
    Ego,
    StraightRoad,
    straight_town,
    town_of_lanes,
)

CFG = SlowSafetyConfig()


@dataclass
class Log:
    status: SlowStatus = SlowStatus.RUNNING
    reason: str = ""
    ticks: int = 0
    max_speed: float = 0.0
    min_clearance: dict[int, float] = field(default_factory=dict)
    ys: list[float] = field(default_factory=list)
    rules: set[str] = field(default_factory=set)
    moved_before_s: float | None = None


def execute(
    road: StraightRoad,
    decision: Decision,
    *,
    holder: Body | None,
    seconds: float = 30.0,
    town=None,
    traffic=None,
) -> Log:
    town = town or straight_town()
    e = road.ego
    ctl = SlowController(CFG)
    error = ctl.start(
        decision,
        town=town,
        pose=(e.x, e.y, e.yaw),
        route_xy=np.array([[e.x, 0.0], [400.0, 0.0]]),
        plan=road.plan(),
        holder_xy=None if holder is None else (holder.x, holder.y),
        holder_length_m=0.0 if holder is None else holder.length,
        sim_time_s=road.t,
    )
    assert error == ""
    log = Log()
    for _ in range(round(seconds / 0.05)):
        held = traffic(road) if traffic else None
        result = ctl.step(road.plan(), (e.x, e.y, e.yaw), e.v, road.t, held)
        road.step(result.actuation)
        log.ticks += 1
        log.max_speed = max(log.max_speed, e.v)
        log.ys.append(e.y)
        log.rules.add(result.rule)
        if log.moved_before_s is None and e.v > 0.5:
            log.moved_before_s = road.t
        for k, b in enumerate(road.bodies):
            c = road.clearance_m(b)
            log.min_clearance[k] = min(log.min_clearance.get(k, math.inf), c)
        if result.status is not SlowStatus.RUNNING:
            log.status, log.reason = result.status, result.reason
            break
    return log


def blocked_road(*others: Body) -> tuple[StraightRoad, Body]:
    """The ego standing 6 m behind a broken-down car in its lane."""
    car = Body(40.0, 0.0, 0.0, 0.0)
    ego = Ego(x=car.x - car.length / 2 - 6.0 - 2.3)
    return StraightRoad(ego=ego, bodies=[car, *others], plan_speed_mps=0.0), car


def test_offset_profile_blends_between_knots() -> None:
    knots = [(0.0, 0.0), (10.0, 3.5), (30.0, 3.5), (40.0, 0.0)]
    s = np.array([-5.0, 0.0, 5.0, 10.0, 20.0, 35.0, 40.0, 60.0])
    got = offset_profile(knots, s)
    assert got.tolist() == pytest.approx([0, 0, 1.75, 3.5, 3.5, 1.75, 0, 0])


def test_overtakes_a_broken_down_car_through_a_clear_oncoming_lane() -> None:
    road, car = blocked_road()
    log = execute(road, Decision.OVERTAKE_LEFT, holder=car)
    assert log.status is SlowStatus.COMPLETED, log.reason
    assert log.min_clearance[0] > 0.3  # passed it with room
    assert max(log.ys) > 2.8  # in the oncoming lane while passing
    assert abs(road.ego.y) < CFG.done_offset_m + 0.1  # back in its own lane
    assert road.ego.x - 2.3 > car.x + car.length / 2  # beyond the car
    assert log.max_speed <= CFG.max_speed_mps + 0.05


def test_overtake_waits_until_the_oncoming_car_has_passed() -> None:
    oncoming = Body(60.0, 3.5, math.pi, 8.0)  # in view from the start
    road, car = blocked_road(oncoming)
    passes_s = (oncoming.x - road.ego.x) / oncoming.v
    log = execute(road, Decision.OVERTAKE_LEFT, holder=car)
    assert log.status is SlowStatus.COMPLETED, log.reason
    assert "slow_wait_clear" in log.rules
    assert log.moved_before_s is not None and log.moved_before_s > passes_s - 1.0
    assert log.min_clearance[1] > 1.0  # never near the oncoming car


def test_overtake_aborts_when_the_oncoming_lane_stays_closed() -> None:
    parked_opposite = Body(45.0, 3.5, math.pi, 0.0)
    road, car = blocked_road(parked_opposite)
    log = execute(road, Decision.OVERTAKE_LEFT, holder=car, seconds=20.0)
    assert log.status is SlowStatus.ABORTED
    assert "oncoming lane" in log.reason
    assert max(abs(y) for y in log.ys) < 0.3  # it never pulled out
    assert road.ego.v < 0.1


def test_lane_change_waits_for_a_car_beside_then_completes() -> None:
    town = straight_town(same_direction_right=True)
    beside = Body(20.0, -3.5, 0.0, 4.0)
    road, car = blocked_road(beside)
    log = execute(road, Decision.LANE_CHANGE_RIGHT, holder=car, town=town)
    assert log.status is SlowStatus.COMPLETED, log.reason
    assert "slow_wait_clear" in log.rules
    assert road.ego.y == pytest.approx(-3.5, abs=CFG.done_offset_m + 0.1)
    assert min(log.min_clearance.values()) > 0.3


def test_overtake_is_refused_where_no_oncoming_lane_exists() -> None:
    town = straight_town(same_direction_right=True)
    road, car = blocked_road()
    road.ego.y, road.bodies[0].y = -3.5, -3.5  # now on the rightmost lane
    ctl = SlowController(CFG)
    e = road.ego
    error = ctl.start(
        Decision.OVERTAKE_LEFT,
        town=town,
        pose=(e.x, e.y, e.yaw),
        route_xy=np.array([[0.0, -3.5], [400.0, -3.5]]),
        plan=road.plan(),
        holder_xy=(car.x, car.y),
        holder_length_m=car.length,
        sim_time_s=0.0,
    )
    assert "wrong way" in error


def test_nudge_passes_a_double_parked_car_within_its_lane() -> None:
    car = Body(40.0, -1.6, 0.0, 0.0)  # half on the kerb
    ego = Ego(x=car.x - car.length / 2 - 6.0 - 2.3)
    road = StraightRoad(ego=ego, bodies=[car], plan_speed_mps=0.0)
    log = execute(road, Decision.NUDGE_LEFT, holder=car)
    assert log.status is SlowStatus.COMPLETED, log.reason
    assert max(log.ys) < 1.3  # within about a metre of its lane centre
    assert log.min_clearance[0] > 0.15


def test_proceed_still_brakes_for_a_pedestrian_stepping_in() -> None:
    walker = Body(25.0, -4.0, math.pi / 2, 1.2, 0.5, 0.5, ActorKind.PEDESTRIAN)
    road = StraightRoad(ego=Ego(x=0.0), bodies=[walker], plan_speed_mps=0.0)
    log = execute(road, Decision.PROCEED, holder=None, seconds=20.0)
    assert log.min_clearance[0] > 0.3
    assert {
        "slow_predicted_collision",
        "slow_emergency_gap",
        "slow_idm_follow",
    } & log.rules
    assert log.max_speed <= 4.0 + 0.05  # PROCEED's own cap


def test_proceed_stops_at_a_red_light_the_map_has() -> None:
    """The fast controller's red-light constraint binds a manoeuvre too."""
    line = 20.0
    fast = FastController(FastSafetyConfig())

    def red_ahead(road: StraightRoad):
        gap = line - road.ego.front_x
        at = MapStopLine(JunctionRule.SIGNAL, gap) if gap >= 0 else None
        plan = road.plan(red_light_prob=0.95)
        result = fast.step(plan, road.ego.v, road.t, at)
        held = [c for c in result.constraints if c.rule is Rule.RED_LIGHT]
        return held[0] if held else None

    road = StraightRoad(ego=Ego(x=0.0), plan_speed_mps=0.0)
    log = execute(road, Decision.PROCEED, holder=None, seconds=20.0, traffic=red_ahead)
    assert "slow_red_light" in log.rules
    assert road.ego.v < 0.05 and 1.5 < line - road.ego.front_x < 3.5


def test_creep_is_slow_and_completes_after_a_few_metres() -> None:
    road = StraightRoad(ego=Ego(x=0.0), plan_speed_mps=0.0)
    log = execute(road, Decision.CREEP, holder=None)
    assert log.status is SlowStatus.COMPLETED
    assert log.max_speed <= 2.05
    assert 3.5 < road.ego.x < 8.0


def test_stop_holds_the_car() -> None:
    road = StraightRoad(ego=Ego(x=0.0, v=3.0), plan_speed_mps=8.0)
    log = execute(road, Decision.STOP, holder=None, seconds=4.0)
    assert log.status is SlowStatus.RUNNING  # the handoff ends it by duration
    assert road.ego.v < 0.05


def test_solid_centre_line_keeps_the_offsets_but_the_map_decides() -> None:
    town = straight_town(centre=LaneMarking.DOUBLE_SOLID)
    road, car = blocked_road()
    log = execute(road, Decision.OVERTAKE_LEFT, holder=car, town=town)
    assert log.status is SlowStatus.COMPLETED  # offered only for a standing car


def test_a_warning_triangle_and_its_car_are_passed_as_one() -> None:
    car = Body(49.0, 0.0, 0.0, 0.0)
    triangle = Body(40.0, 0.0, 0.0, 0.0, 0.5, 0.5, ActorKind.STATIC)
    oncoming = Body(70.0, 3.5, math.pi, 8.0)  # in view: it must pass first
    ego = Ego(x=triangle.x - 0.25 - 6.0 - 2.3)
    road = StraightRoad(ego=ego, bodies=[triangle, car, oncoming])
    log = execute(road, Decision.OVERTAKE_LEFT, holder=triangle)
    assert log.status is SlowStatus.COMPLETED, log.reason
    assert road.ego.x - 2.3 > car.x + car.length / 2  # beyond the car itself
    assert log.moved_before_s is not None and log.moved_before_s > 3.0
    assert log.min_clearance[1] > 1.0  # kept out beside the car, not the triangle
    assert min(log.min_clearance.values()) > 0.3


def test_a_person_standing_behind_a_broken_down_car_is_passed_with_it() -> None:
    """A person (or a triangle read as one) 9 m behind a standing car: the
    overtake passes both as one, beyond the car, a lane's width from the
    person."""
    car = Body(49.0, 0.0, 0.0, 0.0)
    person = Body(40.0, 0.0, 0.0, 0.0, 0.6, 0.6, ActorKind.PEDESTRIAN)
    road = StraightRoad(ego=Ego(x=person.x - 0.3 - 6.0 - 2.3), bodies=[person, car])
    log = execute(road, Decision.OVERTAKE_LEFT, holder=person)
    assert log.status is SlowStatus.COMPLETED, log.reason
    assert road.ego.x - 2.3 > car.x + car.length / 2
    assert log.min_clearance[0] > 1.0  # the person kept clear
    assert log.min_clearance[1] > 0.3


def test_no_sideways_move_when_the_obstacle_is_too_close_to_steer_round() -> None:
    car = Body(40.0, 0.0, 0.0, 0.0)
    road = StraightRoad(ego=Ego(x=car.x - car.length / 2 - 1.0 - 2.3), bodies=[car])
    e = road.ego
    error = SlowController(CFG).start(
        Decision.OVERTAKE_LEFT,
        town=straight_town(),
        pose=(e.x, e.y, e.yaw),
        route_xy=np.array([[0.0, 0.0], [400.0, 0.0]]),
        plan=road.plan(),
        holder_xy=(car.x, car.y),
        holder_length_m=car.length,
        sim_time_s=0.0,
    )
    assert "too close to steer round" in error


def test_a_car_over_the_kerb_steers_back_past_a_person_beside_its_corner() -> None:
    """Stopped 2 m right of its lane's centre, a person standing on the kerb
    just right of its line 1.3 m before the bumper: moving back to the lane
    is moving away from them, so PROCEED needs no room before them."""
    person = Body(30.0, -3.4, math.pi, 0.0, 0.6, 0.6, ActorKind.PEDESTRIAN)
    ego = Ego(x=person.x - 0.3 - 1.3 - 2.3, y=-2.0)
    road = StraightRoad(ego=ego, bodies=[person], plan_speed_mps=0.0)
    log = execute(road, Decision.PROCEED, holder=person, seconds=20.0)
    assert log.status is SlowStatus.COMPLETED, log.reason
    assert road.ego.x > person.x + 5.0 and abs(road.ego.y) < 0.5  # back in lane
    assert log.min_clearance[0] > 0.0  # never touched them
    # the same person straight ahead of the car is too close to steer round
    ahead = Body(30.0, -2.0, math.pi, 0.0, 0.6, 0.6, ActorKind.PEDESTRIAN)
    e = Ego(x=ahead.x - 0.3 - 1.3 - 2.3, y=-2.0)
    error = SlowController(CFG).start(
        Decision.PROCEED,
        town=straight_town(),
        pose=(e.x, e.y, e.yaw),
        route_xy=np.array([[0.0, 0.0], [400.0, 0.0]]),
        plan=StraightRoad(ego=e, bodies=[ahead]).plan(),
        holder_xy=(ahead.x, ahead.y),
        holder_length_m=ahead.length,
        sim_time_s=0.0,
    )
    assert "too close to steer round" in error


def _town_with_junction(junction_from_m: float, junction_to_m: float) -> Town:
    """One lane along +x, cut by a junction connector between two x values."""

    def line(x0: float, x1: float) -> Polyline:
        x = np.linspace(x0, x1, max(int(x1 - x0), 2))
        return Polyline(np.column_stack((x, np.zeros_like(x))))

    spans = [
        (-60.0, junction_from_m),
        (junction_from_m, junction_to_m),
        (junction_to_m, 460.0),
    ]
    lanes = [
        Lane(
            k,
            k,
            line(*span),
            3.5,
            13.9,
            junction_id=0 if k == 1 else -1,
            successors=[k + 1] if k < 2 else [],
            predecessors=[k - 1] if k > 0 else [],
        )
        for k, span in enumerate(spans)
    ]
    return town_of_lanes("junction", lanes)


def test_proceed_does_not_hand_back_inside_a_junction() -> None:
    """Its distance reached halfway through a junction, PROCEED drives on to
    the junction's exit: the planner takes over badly mid-turn."""
    town = _town_with_junction(20.0, 45.0)
    road = StraightRoad(ego=Ego(x=12.0), plan_speed_mps=0.0)
    log = execute(road, Decision.PROCEED, holder=None, seconds=20.0, town=town)
    assert log.status is SlowStatus.COMPLETED
    assert road.ego.x > 45.0  # out of the junction, not at 12 + 15 m
    before = StraightRoad(ego=Ego(x=-30.0), plan_speed_mps=0.0)
    log = execute(before, Decision.PROCEED, holder=None, seconds=20.0, town=town)
    assert log.status is SlowStatus.COMPLETED
    assert before.ego.x < -10.0  # the distance ends it where no junction is
