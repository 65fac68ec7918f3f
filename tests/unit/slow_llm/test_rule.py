"""The rule-based stand-in on the paper's case and the stack's edge cases."""

from __future__ import annotations

import json
import math

import pytest

from schemas.common import ActorKind
from schemas.llm import Decision
from services.slow_llm.answer import parse_answer, validate
from services.slow_llm.encoder import describe, encode_scene
from services.slow_llm.rule import reason
from tests.unit.slow_llm.scenes import (
    BROKEN_DOWN,
    MIDDLE_OF_THREE,
    ONCOMING_FAR,
    ONCOMING_NEAR,
    ONCOMING_PASSED,
    SAME_LEFT,
    cone,
    construction_zone,
    obj,
    pedestrian,
    query,
)


def decide(q) -> tuple[Decision, dict]:
    answer = reason(describe(q), q.offered)
    verdict = validate(parse_answer(json.dumps(answer)), q.offered)
    assert verdict.valid, verdict.fallback_reason
    return verdict.decision, answer


def feasible(answer: dict, option: Decision) -> bool:
    entry = next(e for e in answer["feasibility"] if e["option"] == option.value)
    return entry["feasible"]


# -- the paper's study case ---------------------------------------------------


def test_broken_down_car_with_the_oncoming_lane_clear_is_overtaken() -> None:
    q = query([BROKEN_DOWN])
    assert Decision.OVERTAKE_LEFT in q.offered
    decision, answer = decide(q)
    assert decision is Decision.OVERTAKE_LEFT
    assert feasible(answer, Decision.OVERTAKE_LEFT)
    assert not feasible(answer, Decision.PROCEED)
    # one feasibility entry per offered option, in the offered order
    assert [e["option"] for e in answer["feasibility"]] == [d.value for d in q.offered]
    assert "P1" in answer["perception"]


@pytest.mark.parametrize("oncoming", [ONCOMING_NEAR, ONCOMING_FAR], ids=["near", "far"])
def test_broken_down_car_with_oncoming_traffic_waits(oncoming) -> None:
    decision, answer = decide(query([BROKEN_DOWN, oncoming]))
    assert decision is Decision.HOLD
    reason_text = next(
        e["reason"] for e in answer["feasibility"] if e["option"] == "OVERTAKE_LEFT"
    )
    assert "P2" in reason_text and "not clear" in reason_text


def test_an_oncoming_car_that_has_gone_by_does_not_block_the_pass() -> None:
    assert decide(query([BROKEN_DOWN, ONCOMING_PASSED]))[0] is Decision.OVERTAKE_LEFT


def test_a_stationary_car_in_the_oncoming_lane_where_the_pass_goes_blocks_it() -> None:
    parked_opposite = obj(14.0, 3.5, yaw=math.pi)
    assert decide(query([BROKEN_DOWN, parked_opposite]))[0] is Decision.HOLD


def test_without_an_oncoming_lane_the_car_waits() -> None:
    q = query([BROKEN_DOWN], adjacent=[])
    assert Decision.OVERTAKE_LEFT not in q.offered
    assert decide(q)[0] is Decision.HOLD


# -- construction zone ----------------------------------------------------------


def test_construction_zone_with_a_free_same_direction_lane_changes_lane() -> None:
    q = query(construction_zone(), adjacent=SAME_LEFT, lane_count=2)
    decision, answer = decide(q)
    assert decision is Decision.LANE_CHANGE_LEFT
    assert "30 m" in answer["perception"] or "35 m" in answer["perception"]


def test_construction_zone_changes_right_when_the_left_lane_is_taken() -> None:
    beside = obj(0.5, 3.5, speed=0.0)
    q = query(
        [*construction_zone(), beside],
        adjacent=MIDDLE_OF_THREE,
        lane_index=1,
        lane_count=3,
    )
    decision, answer = decide(q)
    assert decision is Decision.LANE_CHANGE_RIGHT
    assert not feasible(answer, Decision.LANE_CHANGE_LEFT)


def test_construction_zone_with_a_car_coming_up_fast_from_behind_waits() -> None:
    coming = obj(-20.0, 3.5, speed=12.0)
    q = query([*construction_zone(), coming], adjacent=SAME_LEFT, lane_count=2)
    assert decide(q)[0] is Decision.HOLD


def test_long_construction_zone_on_a_two_way_road_needs_more_clear_time() -> None:
    # an oncoming car 10-20 s away is fine for a car-length pass, not for 50 m
    slow_far = obj(50.0, 3.5, yaw=math.pi, speed=3.0)
    short = decide(query([BROKEN_DOWN, slow_far]))[0]
    long = decide(query([*construction_zone(length_m=40.0), slow_far]))[0]
    assert short is Decision.OVERTAKE_LEFT
    assert long is Decision.HOLD


# -- double parked ----------------------------------------------------------------


def test_car_half_in_the_lane_is_passed_with_a_nudge() -> None:
    half_in = obj(10.0, -1.6)  # its centre near the kerb line
    decision, answer = decide(query([half_in]))
    assert decision is Decision.NUDGE_LEFT
    assert feasible(answer, Decision.OVERTAKE_LEFT)  # also possible, more intrusive


def test_car_half_in_the_lane_from_the_left_is_nudged_to_the_right() -> None:
    half_in = obj(10.0, 1.6)
    q = query([half_in], adjacent=[])
    assert decide(q)[0] is Decision.NUDGE_RIGHT


def test_double_parked_car_without_room_to_nudge_is_overtaken() -> None:
    mostly_in = obj(10.0, -0.5)  # leaves too little of the lane for a nudge
    decision, answer = decide(query([mostly_in]))
    assert not feasible(answer, Decision.NUDGE_LEFT)
    assert decision is Decision.OVERTAKE_LEFT


def test_cars_parked_in_a_row_at_the_kerb_are_nudged_past_not_queued_behind() -> None:
    """Two cars parked one after the other at the kerb, each leaving room on
    its left, 25 m before a stop junction: a row of parked cars, passed with
    one nudge. Cars standing in the middle of the lane there are a queue."""
    parked = [obj(5.0, -1.6), obj(11.5, -1.5)]
    decision, answer = decide(query(parked, junction_m=25.0, stop_sign=True))
    assert decision is Decision.NUDGE_LEFT, answer["decision"]
    assert "queue" not in answer["decision"]
    queued = [obj(7.0, 0.0), obj(14.5, 0.0)]
    assert decide(query(queued, junction_m=25.0, stop_sign=True))[0] is Decision.HOLD
    # one of them in the middle of the lane: no nudge passes the row
    mixed = [obj(5.0, -1.6), obj(11.5, 0.0)]
    _, answer = decide(query(mixed, junction_m=25.0, stop_sign=True))
    assert not feasible(answer, Decision.NUDGE_LEFT)


def test_no_nudge_towards_a_car_in_the_neighbouring_lane() -> None:
    half_in = obj(10.0, -1.6)
    beside_pass = obj(12.0, 3.5, yaw=math.pi, speed=0.0)
    decision, _ = decide(query([half_in, beside_pass]))
    assert decision is Decision.HOLD


# -- false positive ----------------------------------------------------------------


def test_pedestrian_standing_still_at_the_kerb_is_a_false_alarm() -> None:
    at_kerb = pedestrian(10.0, -2.2)
    decision, answer = decide(query([at_kerb]))
    assert decision is Decision.PROCEED
    assert "not in my way" in answer["rationale"]


def test_pedestrian_stepping_towards_the_lane_is_waited_for() -> None:
    stepping = pedestrian(10.0, -2.6, yaw=math.pi / 2, speed=1.2)
    assert decide(query([stepping]))[0] is Decision.HOLD


def test_pedestrian_in_the_lane_is_never_driven_round() -> None:
    crossing = pedestrian(8.0, 0.3)
    assert decide(query([crossing]))[0] is Decision.HOLD


# -- deadlock, queues, lights, moving lead ------------------------------------


def test_stalled_car_past_the_junction_is_waited_for() -> None:
    stalled = obj(24.0, 0.0)
    q = query([stalled], junction_m=6.0)
    assert Decision.OVERTAKE_LEFT in q.offered
    decision, answer = decide(q)
    assert decision is Decision.HOLD
    assert not feasible(answer, Decision.OVERTAKE_LEFT)


def test_blocked_inside_a_junction_waits() -> None:
    q = query([obj(7.0, 0.0)], in_junction=True, adjacent=[])
    assert set(q.offered) == {
        Decision.HOLD,
        Decision.STOP,
        Decision.PROCEED,
        Decision.CREEP,
    }
    assert decide(q)[0] is Decision.HOLD


def test_a_queue_is_not_overtaken() -> None:
    queue = [obj(7.0, 0.0), obj(14.5, 0.0), obj(22.0, 0.1)]
    decision, answer = decide(query(queue))
    assert decision is Decision.HOLD
    assert "queue" in answer["perception"]


def test_a_broken_down_car_behind_its_warning_triangle_is_overtaken() -> None:
    """The triangle holds the car; the standing car just beyond it is part of
    the same obstruction, not the head of a queue."""
    q = query([cone(9.0, 0.0), obj(18.0, 0.0)])
    decision, answer = decide(q)
    assert decision is Decision.OVERTAKE_LEFT
    assert "queue" not in answer["perception"]
    assert "1 standing vehicle(s) just beyond it" in answer["perception"]


def test_a_line_that_stood_long_on_an_open_road_is_passed_as_an_obstruction() -> None:
    """A broken-down car and its warning triangle read as two standing cars:
    after 40 s with nothing ahead to wait for, it is no longer a queue."""
    line = [obj(7.0, -0.6), obj(14.5, -0.6)]
    assert decide(query(line, stopped_for_s=30.0))[0] is Decision.HOLD
    decision, answer = decide(query(line, stopped_for_s=45.0))
    assert decision is Decision.OVERTAKE_LEFT
    assert "not moved for over 40 s" in answer["perception"]
    # still waited for with oncoming traffic, or a junction or light ahead
    assert decide(query([*line, ONCOMING_NEAR], stopped_for_s=45.0))[0] in (
        Decision.HOLD,
        Decision.STOP,
    )
    assert decide(query(line, stopped_for_s=45.0, junction_m=35.0))[0] is Decision.HOLD
    assert decide(query(line, stopped_for_s=45.0, signal=True))[0] is Decision.HOLD
    # a stop junction 150 m on: no queue for it stands that long this far back
    far = query(line, stopped_for_s=45.0, junction_m=150.0, stop_sign=True)
    assert decide(far)[0] is Decision.OVERTAKE_LEFT
    far_light = query(line, stopped_for_s=45.0, junction_m=150.0, signal=True)
    assert decide(far_light)[0] is Decision.HOLD


def test_a_person_at_a_long_stationary_car_is_passed_through_the_other_lane() -> None:
    """A warning triangle read as a person, or the driver, standing 9 m behind
    a broken-down car: after 40 s with nothing ahead to wait for, the two are
    one stationary obstruction, passed only through the oncoming lane (a
    lane's width from the person), never with a nudge within the lane."""
    scene = [pedestrian(9.0, 0.0), obj(18.0, 0.0)]
    assert decide(query(scene, stopped_for_s=30.0))[0] is Decision.HOLD
    decision, answer = decide(query(scene, stopped_for_s=45.0))
    assert decision is Decision.OVERTAKE_LEFT
    assert not feasible(answer, Decision.NUDGE_LEFT)
    assert decide(query([*scene, ONCOMING_NEAR], stopped_for_s=45.0))[0] in (
        Decision.HOLD,
        Decision.STOP,
    )
    # a person in the lane with no obstruction beyond is still never passed
    assert decide(query([pedestrian(9.0, 0.0)], stopped_for_s=45.0))[0] is Decision.HOLD


def test_a_queue_behind_a_car_is_still_a_queue_with_a_cone_in_front() -> None:
    queue = [obj(7.0, 0.0), obj(14.5, 0.0), cone(19.5, 0.0)]
    assert decide(query(queue))[0] is Decision.HOLD


def test_a_junction_far_beyond_the_pass_does_not_veto_it() -> None:
    assert decide(query([BROKEN_DOWN], junction_m=90.0))[0] is Decision.OVERTAKE_LEFT
    # the pass (the car, its length and the return margin) ends beyond 15 m
    assert decide(query([BROKEN_DOWN], junction_m=15.0))[0] is Decision.HOLD


def test_a_car_coming_head_on_at_a_car_standing_off_its_lane_is_not_driven_into() -> (
    None
):
    """The ego stands 2.7 m left of its lane centre (half in the oncoming
    lane); a car comes towards it there. The lane view leaves room on the
    right, but driving on from where the car stands meets the other car."""
    head_on = obj(9.4, 0.32, yaw=math.pi - 0.27, speed=2.6)
    q = query([head_on], lateral_offset_m=2.67)
    assert not describe(q).participants[0].in_path  # the lane view: room on the right
    decision, answer = decide(q)
    assert decision not in (Decision.PROCEED, Decision.CREEP)
    assert not feasible(answer, Decision.PROCEED)
    assert not feasible(answer, Decision.CREEP)
    assert "straight in front of your car as it stands" in encode_scene(q)


def test_an_uncertain_standing_obstruction_is_still_passed() -> None:
    """Passing round a box that may not be there is as safe as round one that
    is; only driving on through it would need it to be a false alarm."""
    q = query([obj(9.0, 0.0, score=0.5)])
    decision, answer = decide(q)
    assert decision is Decision.OVERTAKE_LEFT
    assert not feasible(answer, Decision.PROCEED)


def test_a_stalled_planner_at_a_junction_does_not_proceed_into_crossing_traffic() -> (
    None
):
    crossing = obj(15.0, -20.0, yaw=math.pi / 2, speed=8.0)  # from the right
    assert decide(query([crossing], holder=-1, junction_m=3.0))[0] is not (
        Decision.PROCEED
    )
    assert decide(query([], holder=-1, junction_m=3.0))[0] is Decision.PROCEED


def test_a_red_light_is_waited_for() -> None:
    assert decide(query([BROKEN_DOWN], red=0.9, signal=True))[0] is Decision.HOLD


def test_a_moving_lead_vehicle_is_followed_not_passed() -> None:
    slow_lead = obj(8.0, 0.0, speed=1.5)
    decision, answer = decide(query([slow_lead]))
    assert decision is Decision.HOLD
    assert "moving" in answer["rationale"]


def test_nothing_holding_the_car_and_a_free_lane_proceeds() -> None:
    q = query([pedestrian(20.0, 6.0)], holder=-1)
    assert decide(q)[0] is Decision.PROCEED


def test_the_decision_is_always_one_of_the_offered() -> None:
    q = query([BROKEN_DOWN], offered=[Decision.HOLD, Decision.STOP])
    assert decide(q)[0] is Decision.HOLD


def test_reasoning_is_deterministic() -> None:
    q = query([BROKEN_DOWN, ONCOMING_PASSED, pedestrian(20.0, -3.0)])
    assert reason(describe(q), q.offered) == reason(describe(q), q.offered)


@pytest.mark.parametrize("kind", list(ActorKind))
def test_every_participant_class_gets_an_answer(kind: ActorKind) -> None:
    decision, answer = decide(query([obj(9.0, 0.0, kind=kind, length=1.0, width=1.0)]))
    assert decision in (Decision.HOLD, Decision.NUDGE_LEFT, Decision.OVERTAKE_LEFT)
    assert answer["perception"] and answer["rationale"]
