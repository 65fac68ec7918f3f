"""The fast safety controller on constructed scenes, in closed loop with the
world's actuation model (tests/unit/arbiter/roadworld.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from schemas.common import ActorKind
from schemas.llm import JunctionRule
from services.arbiter.config import FastSafetyConfig
from services.arbiter.safety import FastController, FastResult, MapStopLine, Rule
from services.driving.geometry import to_local
from services.driving.kinematics import EGO_LENGTH_M, EGO_WIDTH_M
from tests.unit.arbiter.roadworld import Body, Ego, StraightRoad

CFG = FastSafetyConfig()


def drive(
    road: StraightRoad, seconds: float, flags=None, map_line=None, cfg=None
) -> list[FastResult]:
    ctl = FastController(cfg or CFG)
    out = []
    for _ in range(round(seconds / 0.05)):
        plan = road.plan(**(flags(road) if flags else {}))
        line = map_line(road) if map_line else None
        result = ctl.step(plan, road.ego.v, road.t, line)
        road.step(result.actuation)
        out.append(result)
    return out


def rules(results: list[FastResult]) -> set[str]:
    return {r.rule.value for r in results}


def test_free_road_tracks_the_plan_speed_and_lane() -> None:
    road = StraightRoad(ego=Ego(y=0.8, v=4.0), plan_speed_mps=9.0)
    results = drive(road, 20.0)
    assert road.ego.v == pytest.approx(9.0, abs=0.2)
    assert abs(road.ego.y) < 0.15  # steered back onto the lane centre
    assert rules(results[-100:]) == {Rule.PLAN_SPEED.value}


def test_brakes_for_a_pedestrian_crossing_the_path() -> None:
    ped = Body(32.0, -5.0, math.pi / 2, 1.4, 0.6, 0.6, ActorKind.PEDESTRIAN)
    road = StraightRoad(ego=Ego(v=8.0), bodies=[ped], plan_speed_mps=8.0)
    log = []
    ctl = FastController(CFG)
    for _ in range(240):
        result = ctl.step(road.plan(), road.ego.v, road.t)
        road.step(result.actuation)
        log.append((road.clearance_m(ped), road.ego.v, result.rule))
    assert min(c for c, _, _ in log) > 1.0  # never came close
    assert min(v for _, v, _ in log) < 3.0  # it did slow down for it
    first_reaction = next(r for _, _, r in log if r is not Rule.PLAN_SPEED)
    assert first_reaction is Rule.PREDICTED_COLLISION  # before it was in the path
    assert road.ego.v > 6.0  # and went on once it had crossed


def test_brakes_hard_for_a_car_cutting_across_close_ahead() -> None:
    car = Body(16.0, -8.0, math.pi / 2, 6.0)
    road = StraightRoad(ego=Ego(v=10.0), bodies=[car], plan_speed_mps=10.0)
    ctl = FastController(CFG)
    closest = math.inf
    seen = set()
    for _ in range(100):
        result = ctl.step(road.plan(), road.ego.v, road.t)
        road.step(result.actuation)
        closest = min(closest, road.clearance_m(car))
        seen.add(result.rule)
    assert closest > 0.5
    assert Rule.PREDICTED_COLLISION in seen


def test_follows_a_lead_car_at_the_idm_gap() -> None:
    lead = Body(30.0, 0.0, 0.0, 6.0)
    road = StraightRoad(ego=Ego(v=9.0), bodies=[lead], plan_speed_mps=11.0)
    results = drive(road, 45.0)
    gap = lead.x - lead.length / 2 - road.ego.front_x
    equilibrium = CFG.idm_jam_m + 6.0 * CFG.idm_headway_s  # IDM s* at dv = 0
    assert road.ego.v == pytest.approx(6.0, abs=0.3)
    assert gap == pytest.approx(equilibrium, abs=2.0)
    assert results[-1].rule is Rule.IDM_FOLLOW
    assert results[-1].holder_row == 0  # the car it follows limits it


def test_stops_behind_a_standing_car_with_room_to_steer_round_and_is_held() -> None:
    parked = Body(40.0, 0.0, 0.0, 0.0)
    road = StraightRoad(ego=Ego(v=8.0), bodies=[parked], plan_speed_mps=8.0)
    results = drive(road, 20.0)
    gap = parked.x - parked.length / 2 - road.ego.front_x
    assert road.ego.v < 0.05
    assert CFG.static_jam_m - 1.0 < gap < CFG.static_jam_m + 2.0
    last = results[-1]
    assert last.obstacle_hold and not last.traffic_stop
    assert last.rule is Rule.IDM_FOLLOW
    assert last.actuation.brake >= 0.6  # held, no creeping forward
    assert all(r.actuation.throttle == 0.0 for r in results[-100:])


def red_until(t_green: float, line_x: float):
    def flags(road: StraightRoad) -> dict:
        ahead = line_x - road.ego.front_x
        red = road.t < t_green and 0.0 <= ahead <= 40.0
        return {"red_light_prob": 0.95 if red else 0.02, "stop_line_x": line_x}

    return flags


def test_stops_at_a_red_light_at_its_stop_line_then_goes_on_green() -> None:
    line = 90.0
    road = StraightRoad(ego=Ego(v=10.0), plan_speed_mps=10.0)
    results = drive(road, 25.0, red_until(20.0, line))
    stopped = [r for r in results[:400] if r.rule is Rule.RED_LIGHT]
    assert stopped, "the red light never acted"
    at_line = results[399]
    assert at_line.traffic_stop and not at_line.obstacle_hold
    road2 = StraightRoad(ego=Ego(v=10.0), plan_speed_mps=10.0)
    drive(road2, 19.0, red_until(20.0, line))
    assert road2.ego.v < 0.05
    # before the line, far enough back that the lamp beside it stays in view
    assert 1.5 < line - road2.ego.front_x < 3.5
    assert road.ego.front_x > line + 5.0  # went on when it turned green


def drifting_line(road: StraightRoad) -> dict:
    """A planner that sees red and always puts the line 3 m ahead of the
    bumper (its estimate once the painted line is under the bonnet)."""
    return {"red_light_prob": 0.95, "stop_line_x": road.ego.front_x + 3.0}


def test_a_red_light_stops_at_the_maps_line_not_at_a_drifting_estimate() -> None:
    line = 60.0

    def at_map_line(road: StraightRoad) -> MapStopLine | None:
        gap = line - road.ego.front_x
        return MapStopLine(JunctionRule.SIGNAL, gap) if gap >= 0.0 else None

    drifting = StraightRoad(ego=Ego(v=8.0), plan_speed_mps=8.0)
    drive(drifting, 25.0, drifting_line)
    assert drifting.ego.front_x > line  # the estimate alone creeps over the line
    mapped = StraightRoad(ego=Ego(v=8.0), plan_speed_mps=8.0)
    results = drive(mapped, 25.0, drifting_line, at_map_line)
    assert mapped.ego.v < 0.05
    assert 1.5 < line - mapped.ego.front_x < 3.5
    assert results[-1].rule is Rule.RED_LIGHT and results[-1].traffic_stop


def map_line_at(line: float, rule: JunctionRule):
    def at(road: StraightRoad) -> MapStopLine | None:
        gap = line - road.ego.front_x
        return MapStopLine(rule, gap) if 0.0 <= gap <= 40.0 else None

    return at


def test_the_map_says_which_red_device_governs_the_junction() -> None:
    """A stop-sign reading before a light on the map holds the car like a red;
    a red reading before a stop sign on the map is a full stop, then go."""
    line = 60.0

    def sign_seen(road: StraightRoad) -> dict:
        return {"stop_sign_prob": 0.9 if line - road.ego.front_x >= 0 else 0.0}

    at_light = StraightRoad(ego=Ego(v=8.0), plan_speed_mps=8.0)
    results = drive(at_light, 25.0, sign_seen, map_line_at(line, JunctionRule.SIGNAL))
    assert at_light.ego.v < 0.05 and 1.5 < line - at_light.ego.front_x < 3.5
    assert results[-1].rule is Rule.RED_LIGHT

    at_sign = StraightRoad(ego=Ego(v=8.0), plan_speed_mps=8.0)
    results = drive(
        at_sign, 25.0, red_until(99.0, line), map_line_at(line, JunctionRule.STOP)
    )
    assert Rule.STOP_SIGN_WAIT in {r.rule for r in results}
    assert at_sign.ego.front_x > line + 20.0


def hesitant_at_green(t_green: float, line: float):
    """Red until ``t_green``; a planner that, standing, keeps its plan standing
    when the light turns green, and that reads red again within 1 m of the
    line, where the lamp beside it is out of view."""

    def flags(road: StraightRoad) -> dict:
        ahead = line - road.ego.front_x
        red = ((road.t < t_green and ahead <= 40.0) or ahead < 1.0) and ahead >= 0.0
        standing = road.ego.v < 0.5 and 0.0 <= ahead <= 6.0
        return {
            "red_light_prob": 0.95 if red else 0.02,
            "stop_line_x": line,
            "plan_speed_mps": 0.0 if standing else None,
        }

    return flags


@pytest.mark.parametrize(
    ("turns_left", "oncoming", "map_known", "sets_off"),
    [
        (False, False, True, True),
        (False, True, True, True),
        (True, False, True, True),
        (True, True, True, False),
        (False, False, False, False),
    ],
)
def test_when_a_red_it_stood_at_clears_the_controller_sets_the_car_off(
    turns_left: bool, oncoming: bool, map_known: bool, sets_off: bool
) -> None:
    line = 60.0

    def at_map_line(road: StraightRoad) -> MapStopLine | None:
        gap = line - road.ego.front_x
        if not map_known or gap < 0.0:
            return None
        return MapStopLine(JunctionRule.SIGNAL, gap, turns_left=turns_left)

    road = StraightRoad(ego=Ego(v=8.0), plan_speed_mps=8.0)
    if oncoming:  # a car waiting at its own red across the junction
        road.bodies.append(Body(line + 25.0, 3.5, math.pi, 0.0))
    results = drive(road, 40.0, hesitant_at_green(25.0, line), at_map_line)
    assert Rule.RED_LIGHT in {r.rule for r in results[:500]}
    if sets_off:
        # off the standstill, the planner's own plan takes over again
        assert road.ego.front_x > line + 20.0
    else:
        # no map, or a left turn with oncoming traffic (it has the way): the planner's
        # standing plan holds it, as a stall for the handoff to see
        assert road.ego.v < 0.05 and road.ego.front_x < line
        assert results[-1].rule is Rule.PLAN_STOP and results[-1].obstacle_hold


def test_a_red_misread_for_a_moment_does_not_set_the_car_off() -> None:
    line = 60.0
    steady = hesitant_at_green(99.0, line)

    def flicker(road: StraightRoad) -> dict:
        flags = steady(road)
        if 20.0 <= road.t < 20.2:  # four frames without red
            flags["red_light_prob"] = 0.02
        return flags

    road = StraightRoad(ego=Ego(v=8.0), plan_speed_mps=8.0)
    results = drive(road, 30.0, flicker, map_line_at(line, JunctionRule.SIGNAL))
    assert road.ego.v < 0.05 and 1.5 < line - road.ego.front_x < 3.5
    assert results[-1].rule is Rule.RED_LIGHT


def test_red_light_without_a_predicted_line_brakes_at_once() -> None:
    road = StraightRoad(ego=Ego(v=8.0), plan_speed_mps=8.0)
    ctl = FastController(CFG)
    result = ctl.step(road.plan(red_light_prob=0.9), road.ego.v, road.t)
    assert result.rule is Rule.RED_LIGHT_BRAKE
    assert result.actuation.brake == 1.0 and result.actuation.throttle == 0.0


def test_a_red_light_too_close_to_stop_for_is_crossed() -> None:
    road = StraightRoad(ego=Ego(v=12.0), plan_speed_mps=12.0)
    ctl = FastController(CFG)
    plan = road.plan(red_light_prob=0.9, stop_line_x=road.ego.front_x + 6.0)
    result = ctl.step(plan, road.ego.v, road.t)
    assert result.rule is Rule.PLAN_SPEED
    assert result.actuation.brake == 0.0


def test_stop_sign_full_stop_then_go() -> None:
    line = 70.0

    def flags(road: StraightRoad) -> dict:
        ahead = line - road.ego.front_x
        sign = -1.0 <= ahead <= 40.0  # the planner sees it until the line
        return {"stop_sign_prob": 0.9 if sign else 0.0, "stop_line_x": line}

    road = StraightRoad(ego=Ego(v=10.0), plan_speed_mps=10.0)
    ctl = FastController(CFG)
    trace = []
    for _ in range(500):
        result = ctl.step(road.plan(**flags(road)), road.ego.v, road.t)
        road.step(result.actuation)
        trace.append((road.t, road.ego.v, line - road.ego.front_x, result.rule))
    standing = [t for t, v, ahead, _ in trace if v < CFG.stop_speed_mps and ahead < 4]
    assert standing, "it never stopped fully at the line"
    assert max(standing) - min(standing) >= CFG.stop_hold_s - 0.1
    assert min(a for _, v, a, _ in trace if v < 0.1) > 0.0  # stopped before it
    assert {Rule.STOP_SIGN, Rule.STOP_SIGN_WAIT} <= {r for *_, r in trace}
    assert road.ego.front_x > line + 20.0  # then went on, sign still in view
    assert road.ego.v > 7.0


def test_a_stop_sign_on_the_map_is_obeyed_though_the_planner_misses_it() -> None:
    """The map has a stop sign at the junction ahead; the planner never reads
    it. The car still stops fully at the map's line, stands, then goes; with
    ``map_stop_signs`` off it runs the sign."""
    line = 70.0
    road = StraightRoad(ego=Ego(v=10.0), plan_speed_mps=10.0)
    ctl = FastController(CFG)
    trace = []
    at_map = map_line_at(line, JunctionRule.STOP)
    for _ in range(500):
        result = ctl.step(road.plan(), road.ego.v, road.t, at_map(road))
        road.step(result.actuation)
        trace.append((road.ego.v, line - road.ego.front_x, result.rule))
    standing = [a for v, a, _ in trace if v < CFG.stop_speed_mps]
    assert standing and min(standing) > 0.0 and max(standing) < CFG.stop_near_line_m
    assert Rule.STOP_SIGN_WAIT in {r for *_, r in trace}
    assert road.ego.front_x > line + 20.0  # then went on

    blind = StraightRoad(ego=Ego(v=10.0), plan_speed_mps=10.0)
    results = drive(
        blind,
        12.0,
        map_line=at_map,
        cfg=CFG.model_copy(update={"map_stop_signs": False}),
    )
    assert blind.ego.front_x > line and min(r.target_speed_mps for r in results) > 5.0


def stop_sign_at(line: float):
    def flags(road: StraightRoad) -> dict:
        ahead = line - road.ego.front_x
        at_sign = -1.0 <= ahead <= 40.0
        # a planner that cannot tell it has stood its time: it stands at the line
        standing = road.ego.v < 0.5 and -1.0 <= ahead <= 6.0
        return {
            "stop_sign_prob": 0.9 if at_sign else 0.0,
            "stop_line_x": line,
            "plan_speed_mps": 0.1 if standing else None,
        }

    return flags


def test_after_a_full_stop_at_a_sign_the_controller_sets_off() -> None:
    road = StraightRoad(ego=Ego(v=10.0), plan_speed_mps=10.0)
    results = drive(road, 25.0, stop_sign_at(70.0))
    assert Rule.STOP_SIGN_WAIT in rules(results)
    assert road.ego.front_x > 70.0 + 10.0  # the stand at the line was broken
    # without the go the car stands at the line for good
    held = StraightRoad(ego=Ego(v=10.0), plan_speed_mps=10.0)
    drive_cfg = FastSafetyConfig(stop_go_s=0.0, stop_go_m=0.0)
    ctl = FastController(drive_cfg)
    flags = stop_sign_at(70.0)
    for _ in range(500):
        result = ctl.step(held.plan(**flags(held)), held.ego.v, held.t)
        held.step(result.actuation)
    assert held.ego.front_x < 70.0 and held.ego.v < 0.05


def test_crossing_traffic_that_outlasts_the_stop_go_window_is_waited_out() -> None:
    """A car crossing slowly just beyond the line holds the car there for
    longer than ``stop_go_s`` after its stop; once it has gone, the car still
    sets off (the go lasts until the car has left the line), and it never
    comes close to the crossing car."""

    def run(cfg: FastSafetyConfig) -> tuple[StraightRoad, float, set[str]]:
        line = 70.0
        car = Body(line + 6.0, -8.0, math.pi / 2, 0.5)
        road = StraightRoad(ego=Ego(v=10.0), bodies=[car], plan_speed_mps=10.0)
        ctl, flags = FastController(cfg), stop_sign_at(line)
        closest, seen = math.inf, set()
        for _ in range(900):
            result = ctl.step(road.plan(**flags(road)), road.ego.v, road.t)
            road.step(result.actuation)
            closest = min(closest, road.clearance_m(car))
            seen |= {c.rule.value for c in result.constraints}
        return road, closest, seen

    road, closest, seen = run(CFG)
    assert {Rule.STOP_SIGN_WAIT.value, Rule.PREDICTED_COLLISION.value} <= seen
    assert road.ego.front_x > 70.0 + 50.0 and closest > 1.0
    # counted in seconds alone, the go is spent while the car waits
    stuck, _, _ = run(CFG.model_copy(update={"stop_go_m": 0.0}))
    assert stuck.ego.front_x < 70.0 and stuck.ego.v < 0.05


def test_a_plan_that_stands_short_of_a_stop_line_is_moved_up_to_it() -> None:
    """The network stands 8 m before the line (it takes the car to be at the
    stop): the controller moves the car up to the line, where it makes its
    full stop, and then goes; without that the car stands short for good."""
    line = 70.0

    def short_of_the_line(road: StraightRoad) -> dict:
        ahead = line - road.ego.front_x
        return {
            "stop_sign_prob": 0.9 if -1.0 <= ahead <= 40.0 else 0.0,
            "stop_line_x": line,
            "plan_speed_mps": 0.0 if -1.0 <= ahead <= 8.0 else None,
        }

    def run(cfg: FastSafetyConfig) -> tuple[StraightRoad, list[tuple[float, float]]]:
        road = StraightRoad(ego=Ego(v=8.0), plan_speed_mps=8.0)
        ctl, stands = FastController(cfg), []
        for _ in range(700):
            result = ctl.step(road.plan(**short_of_the_line(road)), road.ego.v, road.t)
            road.step(result.actuation)
            if road.ego.v < CFG.stop_speed_mps:
                stands.append((road.t, line - road.ego.front_x))
        return road, stands

    road, stands = run(CFG)
    assert any(0.0 < ahead < CFG.stop_near_line_m for _, ahead in stands)
    assert road.ego.front_x > line + 20.0
    held, stands = run(CFG.model_copy(update={"stop_approach_m": 0.0}))
    assert held.ego.front_x < line - CFG.stop_near_line_m and held.ego.v < 0.05
    assert min(ahead for _, ahead in stands) > CFG.stop_near_line_m


def test_a_car_standing_short_of_a_stop_line_behind_a_car_is_not_moved_up() -> None:
    """The approach is only for a plan that stands with nothing close ahead:
    behind a car standing at the line the ego keeps its gap."""
    line = 70.0
    queued = Body(line - 3.0, 0.0, 0.0, 0.0)
    road = StraightRoad(ego=Ego(v=8.0), bodies=[queued], plan_speed_mps=8.0)
    drive(road, 25.0, stop_sign_at(line))
    assert road.ego.v < 0.05
    assert queued.x - road.ego.x - EGO_LENGTH_M > 1.5


def test_after_a_full_stop_at_a_sign_a_close_object_keeps_the_car_standing() -> None:
    line = 70.0
    parked = Body(line + 9.0, 0.0, 0.0, 0.0)  # just across the line, in the way
    road = StraightRoad(ego=Ego(v=10.0), bodies=[parked], plan_speed_mps=10.0)
    results = drive(road, 25.0, stop_sign_at(line))
    assert Rule.STOP_SIGN_WAIT in rules(results)
    assert road.ego.front_x < line + 1.0 and road.ego.v < 0.05


def test_a_car_standing_well_short_of_a_stop_sign_holds_the_car_not_the_sign() -> None:
    """15 m before a stop sign's line, a parked car the ego cannot pass holds
    it: an obstacle hold (the stop timer runs), not a stop for the sign."""
    line = 70.0
    parked = Body(line - 15.0, 0.0, 0.0, 0.0)
    road = StraightRoad(ego=Ego(v=8.0), bodies=[parked], plan_speed_mps=8.0)
    results = drive(road, 20.0, stop_sign_at(line))
    assert road.ego.v < 0.05 and road.ego.front_x < parked.x
    assert results[-1].obstacle_hold and not results[-1].traffic_stop
    # at the line with a car just across it: while it stops, the sign holds it
    beyond = Body(line + 9.0, 0.0, 0.0, 0.0)
    at_sign = StraightRoad(ego=Ego(v=8.0), bodies=[beyond], plan_speed_mps=8.0)
    results = drive(at_sign, 20.0, stop_sign_at(line))
    waits = [r for r in results if r.rule is Rule.STOP_SIGN_WAIT]
    assert waits and all(r.traffic_stop and not r.obstacle_hold for r in waits)


def test_ignores_a_slower_car_in_the_next_lane_and_an_oncoming_car() -> None:
    beside = Body(15.0, 3.5, 0.0, 3.0)
    oncoming = Body(60.0, 3.5, math.pi, 10.0)
    road = StraightRoad(ego=Ego(v=9.0), bodies=[beside, oncoming], plan_speed_mps=9.0)
    results = drive(road, 8.0)
    assert rules(results) == {Rule.PLAN_SPEED.value}
    assert road.ego.v == pytest.approx(9.0, abs=0.2)
    assert all(r.holder_row == -1 for r in results)


def test_pedestrians_get_a_wider_berth_than_props() -> None:
    cone = Body(30.0, -2.0, 0.0, 0.0, 0.4, 0.4, ActorKind.STATIC)
    road = StraightRoad(ego=Ego(v=6.0), bodies=[cone], plan_speed_mps=6.0)
    assert rules(drive(road, 8.0)) == {Rule.PLAN_SPEED.value}
    assert road.ego.x > 40.0
    walker = Body(30.0, -2.0, math.pi / 2, 0.0, 0.5, 0.5, ActorKind.PEDESTRIAN)
    road = StraightRoad(ego=Ego(v=6.0), bodies=[walker], plan_speed_mps=6.0)
    results = drive(road, 12.0)
    assert road.ego.v < 0.05 and road.ego.front_x < walker.x
    assert results[-1].obstacle_hold


def test_a_plan_that_stands_for_no_reason_it_gives_is_a_stalled_planner() -> None:
    """No light, no sign, nothing on the path: the car brakes and holds, and
    the stop counts as a protective stop (so the slow system is asked),
    with no holder."""
    road = StraightRoad(ego=Ego(v=6.0), plan_speed_mps=0.0)
    results = drive(road, 6.0)
    assert road.ego.v < 0.05
    assert results[-1].rule is Rule.PLAN_STOP
    assert results[-1].obstacle_hold and not results[-1].traffic_stop
    assert results[-1].holder_row == -1
    assert results[-1].actuation.brake >= 0.6


def test_a_stalled_plan_is_held_by_the_first_thing_on_its_path_however_far() -> None:
    far = Body(32.0, 0.0, 0.0, 0.0)  # beyond the hold gap of a standing car
    road = StraightRoad(ego=Ego(v=0.0), bodies=[far], plan_speed_mps=0.0)
    results = drive(road, 1.0)
    assert results[-1].obstacle_hold and results[-1].holder_row == 0


def test_a_plan_standing_at_a_red_light_is_a_traffic_stop() -> None:
    road = StraightRoad(ego=Ego(v=0.0), plan_speed_mps=0.0)
    results = drive(road, 1.0, red_until(60.0, road.ego.front_x + 3.0))
    assert results[-1].traffic_stop and not results[-1].obstacle_hold


def test_a_standing_car_does_not_creep_up_to_an_obstacle_for_a_hesitant_plan() -> None:
    # stopped 12 m behind a standing car; the plan inches forward (0.5 m/s) and
    # the detection flickers (seen every third tick): the car stays put
    parked = Body(14.0 + EGO_LENGTH_M, 0.0, 0.0, 0.0)
    road = StraightRoad(ego=Ego(v=0.0), bodies=[parked], plan_speed_mps=0.5)
    ctl = FastController(CFG)
    for k in range(200):
        plan = road.plan()
        if k % 3:
            plan = plan.model_copy(update={"objects": plan.objects[:0]})
        road.step(ctl.step(plan, road.ego.v, road.t).actuation)
    assert road.ego.x == pytest.approx(0.0, abs=0.05)
    # a plan that really drives off starts it (up to the IDM gap)
    road.plan_speed_mps = 4.0
    drive(road, 3.0)
    assert road.ego.x > 1.0


def test_without_an_obstacle_ahead_a_slow_plan_moves_the_car() -> None:
    # e.g. after a stop sign, where the plan may start off slowly
    road = StraightRoad(ego=Ego(v=0.0), plan_speed_mps=0.5)
    results = drive(road, 8.0)
    assert road.ego.v == pytest.approx(0.5, abs=0.15)
    assert results[-1].rule is Rule.PLAN_SPEED


def test_garbage_rows_and_empty_waypoints_are_safe() -> None:
    road = StraightRoad(ego=Ego(v=5.0), plan_speed_mps=5.0)
    plan = road.plan()
    rows = np.array(
        [[np.nan, 0, 0, 0, 4, 2, 0.9, 1], [10, 0, 0, 0, 4, 2, 0.1, 1]], np.float32
    )
    junk = plan.model_copy(
        update={"objects": rows, "waypoints_m": np.zeros((0, 2), np.float32)}
    )
    result = FastController(CFG).step(junk, road.ego.v, road.t)
    assert result.rule is Rule.PLAN_STOP  # no waypoints: stop, no crash
    assert result.holder_row == -1  # NaN row and low-score row ignored


def test_squeezes_past_a_parked_car_that_leaves_less_than_the_full_margin() -> None:
    """A narrow street: the parked car's side is 0.35 m from the car's
    (inside the 0.5 m clearance, outside the 0.25 m squeeze clearance). The
    car slows to the squeeze speed beside it and drives on; with the full
    margin only it stands behind it for good."""
    parked = Body(25.0, -(EGO_WIDTH_M / 2 + 0.35 + 0.95), 0.0, 0.0)
    road = StraightRoad(ego=Ego(v=8.0), bodies=[parked], plan_speed_mps=8.0)
    log = []
    ctl = FastController(CFG)
    for _ in range(round(20.0 / 0.05)):
        result = ctl.step(road.plan(), road.ego.v, road.t)
        road.step(result.actuation)
        log.append((road.ego.x, road.ego.v, road.clearance_m(parked)))
    assert road.ego.x > parked.x + 20.0
    beside = [v for x, v, _ in log if parked.x - 5.0 < x < parked.x]
    assert beside and max(beside) <= CFG.squeeze_speed_mps + 0.2
    assert min(c for _, _, c in log) > 0.3
    assert road.ego.v > 6.0  # back to the plan's speed beyond it

    strict = FastSafetyConfig(squeeze_clearance_m=CFG.clearance_m)
    parked = Body(25.0, -(EGO_WIDTH_M / 2 + 0.35 + 0.95), 0.0, 0.0)
    road = StraightRoad(ego=Ego(v=8.0), bodies=[parked], plan_speed_mps=8.0)
    results = drive(road, 20.0, cfg=strict)
    assert road.ego.v < 0.05 and road.ego.front_x < parked.x
    assert results[-1].obstacle_hold


def test_never_squeezes_past_a_person_or_a_car_in_the_path() -> None:
    walker = Body(25.0, -(EGO_WIDTH_M / 2 + 0.35 + 0.3), 0.0, 0.0, 0.5, 0.6)
    walker.kind = ActorKind.PEDESTRIAN
    road = StraightRoad(ego=Ego(v=6.0), bodies=[walker], plan_speed_mps=6.0)
    drive(road, 15.0)
    assert road.ego.v < 0.05 and road.ego.front_x < walker.x
    # a car 0.1 m from the car's side is too close even to squeeze past
    tight = Body(25.0, -(EGO_WIDTH_M / 2 + 0.1 + 0.95), 0.0, 0.0)
    road = StraightRoad(ego=Ego(v=6.0), bodies=[tight], plan_speed_mps=6.0)
    drive(road, 15.0)
    assert road.ego.v < 0.05 and road.ego.front_x < tight.x


def _straight_on(plan, v: float):
    """The plan with waypoints straight ahead of the car, wherever it stands."""
    wp = np.column_stack((v * 0.5 * np.arange(1, 9), np.zeros(8))).astype(np.float32)
    return plan.model_copy(update={"waypoints_m": wp.tolist()})


def test_steers_along_its_lanes_centre_past_a_car_parked_into_its_corridor() -> None:
    """Out of a turn the car stands 0.6 m right of its lane's centre, a car
    parked at the kerb 8 m ahead overlapping its body, its waypoints
    straight on. Along the lane's centre (from the map) there is room: the
    car steers there and passes at the squeeze speed. With the waypoints
    alone it stands for good."""
    for lane_kept in (True, False):
        parked = Body(12.0, -2.35, 0.0, 0.0)
        road = StraightRoad(ego=Ego(y=-0.6), bodies=[parked], plan_speed_mps=5.0)
        ctl = FastController(CFG)
        closest, kept = math.inf, 0
        for _ in range(round(20.0 / 0.05)):
            e = road.ego
            lane = np.array([[e.x + d, 0.0] for d in np.arange(3.0, 30.0, 1.0)])
            local = np.vstack(([0.0, 0.0], to_local(lane, e.x, e.y, e.yaw)))
            plan = _straight_on(road.plan(), 5.0)
            result = ctl.step(plan, e.v, road.t, lane_path=local if lane_kept else None)
            road.step(result.actuation)
            closest = min(closest, road.clearance_m(parked))
            kept += result.lane_keep
        if lane_kept:
            assert road.ego.x > parked.x + 10.0 and kept > 0
            assert closest > 0.15  # the squeeze clearance, less the car's yaw
        else:
            assert road.ego.front_x < parked.x and road.ego.v < 0.05
