"""The one right-of-way rule: signals, stop signs, priority and entry."""

from __future__ import annotations

import math

import numpy as np
import pytest

from schemas.common import EGO_ID
from schemas.sim import JunctionControl, SignalState, TurnKind
from services.driving.right_of_way import (
    Occupant,
    RightOfWayConfig,
    add_occupant,
    has_priority,
    may_enter,
    must_stop_for_signal,
    stop_sign_pending,
    stopped_at_line,
)
from services.driving.road import Town
from services.sim.world.towns import load_town

RULES = RightOfWayConfig()
GREEN, YELLOW, RED = (
    int(s) for s in (SignalState.GREEN, SignalState.YELLOW, SignalState.RED)
)


def stop(state: int, distance: float, speed: float, **kw) -> bool:
    args = {"committed": False, "left_turn": False, "time_left_s": 0.0, "cfg": RULES}
    args.update(kw)
    return bool(must_stop_for_signal(state, distance, speed, **args))


def test_red_holds_all_before_the_line_but_not_a_committed_car_unable_to_stop() -> None:
    assert stop(RED, 30.0, 10.0)
    assert stop(RED, 0.2, 0.0)
    assert not stop(RED, -1.0, 5.0)  # already across the line
    assert not stop(RED, 3.0, 10.0, committed=True)  # too late to stop
    assert stop(RED, 40.0, 10.0, committed=True)  # rescinded: it still can
    assert not stop(GREEN, 5.0, 10.0)


def test_yellow_stops_those_who_can_and_lets_a_left_turner_clear() -> None:
    assert stop(YELLOW, 40.0, 10.0)
    # 10 m/s needs 12.5 m at 4 m/s^2 (+1 m margin): 8 m before the line goes on
    assert not stop(YELLOW, 8.0, 10.0)
    assert stop(YELLOW, 0.5, 0.0)  # standing at the line: wait for the next green
    assert not stop(YELLOW, 0.5, 0.0, left_turn=True, time_left_s=3.0)
    assert stop(YELLOW, 0.5, 0.0, left_turn=True, time_left_s=1.0)
    assert not stop(YELLOW, 30.0, 10.0, committed=True)
    # vectorised over drivers
    out = must_stop_for_signal(
        np.array([RED, YELLOW, GREEN]),
        np.array([10.0, 8.0, 10.0]),
        np.array([5.0, 10.0, 5.0]),
        committed=np.zeros(3, bool),
        left_turn=np.zeros(3, bool),
        time_left_s=np.zeros(3),
        cfg=RULES,
    )
    assert out.tolist() == [True, False, False]


def test_a_stop_sign_holds_until_the_driver_has_stood_for_the_wait() -> None:
    assert stop_sign_pending(True, math.nan, 10.0, RULES)
    assert stop_sign_pending(True, 9.5, 10.0, RULES)
    assert not stop_sign_pending(True, 8.0, 10.0, RULES)
    assert not stop_sign_pending(False, math.nan, 10.0, RULES)
    assert stopped_at_line(0.0, 1.0)
    assert not stopped_at_line(0.5, 1.0)  # still rolling
    assert not stopped_at_line(0.0, 8.0)  # stopped too far back (in a queue)


def _approach(town: Town, conn: int) -> int:
    return town.lanes[conn].predecessors[0]


def _at(town: Town, key: int, conn: int, distance_m: float, v: float, **kw) -> Occupant:
    """A car ``distance_m`` (front) before the stop line of ``conn``'s approach."""
    lane = town.lanes[_approach(town, conn)]
    stop_s = lane.stop_s_m if lane.stop_s_m is not None else lane.length
    return Occupant(
        key, lane.id, stop_s - distance_m - 2.3, v, 4.6, next_lane=conn, **kw
    )


def _green_for(town: Town, lanes: list[int]) -> np.ndarray:
    states = np.full(len(town.signal_groups), RED, dtype=np.uint8)
    for lane in lanes:
        states[town.signal_of_lane[lane]] = GREEN
    return states


def test_a_left_turner_yields_to_oncoming_straight_traffic_on_green() -> None:
    town = load_town("town02")
    junction = next(j for j in town.junctions if j.node == "b2")
    conns = {c: town.lanes[c] for c in junction.connectors}
    left = next(c for c, lane in conns.items() if lane.turn is TurnKind.LEFT)
    my_group = town.signal_groups[town.signal_of_lane[_approach(town, left)]]
    straight = next(
        other
        for conflict in junction.conflicts_of(left)
        if conns[(other := conflict.other(left))].turn is TurnKind.STRAIGHT
        and _approach(town, other) != _approach(town, left)
        and math.isclose(
            town.signal_groups[
                town.signal_of_lane[_approach(town, other)]
            ].green_start_s,
            my_group.green_start_s,
        )
    )
    states = _green_for(town, [_approach(town, left), _approach(town, straight)])
    turner = _at(town, 200, left, 0.5, 0.0)
    oncoming = _at(town, 201, straight, 20.0, 10.0)
    assert has_priority(town, oncoming, straight, turner, left, states, RULES)
    assert not has_priority(town, turner, left, oncoming, straight, states, RULES)
    occupancy: dict = {}
    add_occupant(occupancy, town, oncoming)
    decision = may_enter(town, turner, left, 0.5, states, occupancy, RULES)
    assert not decision.go and decision.blocker == 201
    occupancy = {}
    add_occupant(occupancy, town, turner)
    assert may_enter(town, oncoming, straight, 20.0, states, occupancy, RULES).go
    # once the oncoming car has to stop for its yellow, the turner clears
    states[town.signal_of_lane[_approach(town, straight)]] = YELLOW
    far = _at(town, 201, straight, 40.0, 10.0)
    occupancy = {}
    add_occupant(occupancy, town, far)
    assert may_enter(town, turner, left, 0.5, states, occupancy, RULES).go


def _conflicting_pairs(town: Town) -> list[tuple[int, int]]:
    pairs = []
    for junction in town.junctions:
        for conflict in junction.conflicts:
            a, b = conflict.lane_a, conflict.lane_b
            if _approach(town, a) != _approach(town, b):
                pairs.append((a, b))
    return pairs


@pytest.mark.parametrize("name", ["town01", "town02", "town04", "town05", "town06"])
def test_two_drivers_never_both_have_priority_over_each_other(name: str) -> None:
    """The expert and an NPC evaluate the same rule from either side: at most
    one of them is ever told it goes first."""
    town = load_town(name)
    rng = np.random.default_rng(0)
    checked = 0
    for a, b in _conflicting_pairs(town):
        for _ in range(3):
            states = rng.choice([GREEN, YELLOW, RED], size=len(town.signal_groups))
            states = states.astype(np.uint8)
            stops = rng.choice([math.nan, 1.0, 2.0], size=2)
            one = _at(town, EGO_ID, a, rng.uniform(0, 30), rng.uniform(0, 12))
            two = _at(town, 300, b, rng.uniform(0, 30), rng.uniform(0, 12))
            one.stopped_at_s, two.stopped_at_s = float(stops[0]), float(stops[1])
            first = has_priority(town, one, a, two, b, states, RULES)
            second = has_priority(town, two, b, one, a, states, RULES)
            assert not (first and second), (name, a, b)
            checked += 1
    assert checked > 20


@pytest.mark.parametrize(
    ("name", "control"),
    [
        ("town06", JunctionControl.MINOR_STOP),
        ("town06", JunctionControl.ALL_WAY_STOP),
        ("town05", JunctionControl.PRIORITY),
        ("town02", JunctionControl.SIGNAL),
    ],
)
def test_nobody_enters_across_a_driver_holding_a_grant(
    name: str, control: JunctionControl
) -> None:
    """Whoever got the junction first keeps it: the other waits while their
    passages through a conflict zone would overlap."""
    town = load_town(name)
    states = np.full(len(town.signal_groups), GREEN, dtype=np.uint8)
    found = 0
    for junction in town.junctions:
        if junction.control is not control:
            continue
        for a, b in _conflicting_pairs(town):
            if town.lanes[a].junction_id != junction.id:
                continue
            holder = _at(town, 400, a, 3.0, 6.0, granted=True)
            asker = _at(town, EGO_ID, b, 1.0, 3.0, stopped_at_s=0.0)
            occupancy: dict = {}
            add_occupant(occupancy, town, holder)
            assert not may_enter(town, asker, b, 1.0, states, occupancy, RULES).go
            found += 1
    assert found > 0


def test_a_major_road_car_held_long_by_its_exit_claims_nothing() -> None:
    """Gridlock breaker: the car on the major road stands at the junction
    because its own exit is full; the minor-road car may use the gap."""
    town = load_town("town06")
    junction = next(
        j
        for j in town.junctions
        if j.control is JunctionControl.MINOR_STOP and len(j.connectors) > 2
    )
    states = np.zeros(0, dtype=np.uint8)
    for a, b in _conflicting_pairs(town):
        if town.lanes[a].junction_id != junction.id:
            continue
        major_a = town.lanes[_approach(town, a)].road_id in junction.major_roads
        major_b = town.lanes[_approach(town, b)].road_id in junction.major_roads
        if not major_a or major_b:
            continue
        waiting = _at(town, 500, a, 0.5, 0.0, standing_s=1.0)
        minor = _at(town, EGO_ID, b, 0.5, 0.0, stopped_at_s=0.0)
        assert has_priority(town, waiting, a, minor, b, states, RULES)
        stuck = _at(town, 500, a, 0.5, 0.0, standing_s=RULES.stale_claim_s + 1.0)
        assert not has_priority(town, stuck, a, minor, b, states, RULES)
        granted = _at(town, 500, a, 0.5, 0.0, standing_s=9.0, granted=True)
        occupancy: dict = {}
        add_occupant(occupancy, town, granted)
        assert not may_enter(town, minor, b, 0.5, states, occupancy, RULES).go
        return
    pytest.fail("no major/minor conflict found")


@pytest.mark.parametrize("ego_listed", [True, False])
def test_a_car_queued_behind_me_in_my_lane_never_holds_me(ego_listed: bool) -> None:
    """Two connectors leave my approach and cross: the car behind me heading
    for the other one cannot get there before me, granted or not (the
    expert does not list itself in the occupancy it asks about)."""
    town = load_town("town02")
    pair = next(
        (c.lane_a, c.lane_b)
        for j in town.junctions
        for c in j.conflicts
        if _approach(town, c.lane_a) == _approach(town, c.lane_b)
    )
    mine, theirs = pair
    states = _green_for(town, [_approach(town, mine)])
    me = _at(town, EGO_ID, mine, 0.5, 0.0)
    behind = _at(town, 600, theirs, 8.0, 0.0, granted=True)
    occupancy: dict = {}
    if ego_listed:
        add_occupant(occupancy, town, me)
    add_occupant(occupancy, town, behind)
    assert may_enter(town, me, mine, 0.5, states, occupancy, RULES).go
    # the same car ahead of me does hold me
    ahead = _at(town, 600, theirs, 0.2, 0.0, granted=True)
    me_back = _at(town, EGO_ID, mine, 8.0, 0.0)
    occupancy = {}
    add_occupant(occupancy, town, ahead)
    assert not may_enter(town, me_back, mine, 8.0, states, occupancy, RULES).go


def test_a_long_wait_on_the_minor_road_is_ended_by_a_major_car_that_can_stop() -> None:
    """Courtesy: after a long wait at a minor-stop junction the minor-road
    driver goes before the next major road car that can still stop; one too
    close to stop keeps its priority, and a short wait changes nothing."""
    town = load_town("town06")
    junction = next(
        j for j in town.junctions if j.control is JunctionControl.MINOR_STOP
    )
    states = np.zeros(0, dtype=np.uint8)
    pair = next(
        (a, b)
        for a, b in _conflicting_pairs(town)
        if town.lanes[a].junction_id == junction.id
        and town.lanes[_approach(town, a)].road_id in junction.major_roads
        and town.lanes[_approach(town, b)].road_id not in junction.major_roads
    )
    major_conn, minor_conn = pair
    far = _at(town, 700, major_conn, 40.0, 10.0)
    near = _at(town, 700, major_conn, 8.0, 10.0)
    waited = RULES.courtesy_after_s + 1.0

    def minor(standing_s: float) -> Occupant:
        return _at(
            town, EGO_ID, minor_conn, 0.5, 0.0, stopped_at_s=0.0, standing_s=standing_s
        )

    assert has_priority(town, far, major_conn, minor(3.0), minor_conn, states, RULES)
    assert not has_priority(
        town, far, major_conn, minor(waited), minor_conn, states, RULES
    )
    assert has_priority(
        town, near, major_conn, minor(waited), minor_conn, states, RULES
    )
    # the long-waiting driver now goes first over the far car, and only it
    assert has_priority(town, minor(waited), minor_conn, far, major_conn, states, RULES)
    assert not has_priority(
        town, minor(waited), minor_conn, near, major_conn, states, RULES
    )
    assert not has_priority(
        town, minor(3.0), minor_conn, far, major_conn, states, RULES
    )
    # the far car asking to enter sees it claim the junction and waits
    occupancy = {}
    add_occupant(occupancy, town, minor(waited))
    assert not may_enter(town, far, major_conn, 40.0, states, occupancy, RULES).go
    for car, go in ((far, True), (near, False)):
        occupancy: dict = {}
        add_occupant(occupancy, town, car)
        decision = may_enter(
            town, minor(waited), minor_conn, 0.5, states, occupancy, RULES
        )
        assert decision.go is go
    occupancy = {}
    add_occupant(occupancy, town, far)
    assert not may_enter(town, minor(3.0), minor_conn, 0.5, states, occupancy, RULES).go
