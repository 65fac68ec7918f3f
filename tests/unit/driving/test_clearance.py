"""Borrowed-lane clearance, the driven track and the swept box."""

from __future__ import annotations

import math

import numpy as np
import pytest

from schemas.sim import SignalState
from services.driving.clearance import (
    ClearanceConfig,
    Relation,
    Stretch,
    arrival_window,
    stretch_conflict,
)
from services.driving.corridor import box_path_hits, footprints, path_hits
from services.driving.kinematics import predict_track
from services.driving.right_of_way import Occupant, RightOfWayConfig, add_occupant
from services.sim.world.towns import load_town

RULES = RightOfWayConfig()
CFG = ClearanceConfig()


@pytest.fixture(scope="module")
def town02():
    # lane 4 runs a2 -> b2; lane 5 is its oncoming lane, fed at b2 by the
    # connectors 73 (left from 16), 76 (straight from 19), 79 (right from 21)
    return load_town("town02")


def _signals(town, red_for: int, red_left_s: float):
    states = np.full(len(town.signal_groups), int(SignalState.GREEN), np.uint8)
    left = np.full(len(town.signal_groups), 10.0)
    group = town.signal_of_lane[red_for]
    states[group], left[group] = int(SignalState.RED), red_left_s
    return states, left


def test_arrivals_come_from_actual_motion_and_signals(town02) -> None:
    opp = town02.lanes[5]
    states, left = _signals(town02, 19, 12.0)
    args = (states, left, RULES, CFG)
    s0, s1 = 40.0, 70.0
    # on the lane, standing 20 m before the stretch: it must pull away first
    standing = Occupant(300, 5, 20.0, 0.0, 4.6)
    t_in, _ = arrival_window(town02, standing, 5, s0, s1, *args)
    assert t_in == pytest.approx(math.sqrt(2 * (s0 - 22.3) / CFG.others_accel_mps2))
    moving = Occupant(301, 5, 20.0, 10.0, 4.6)
    assert arrival_window(town02, moving, 5, s0, s1, *args)[0] < 2.0
    # past the stretch already: never again
    assert (
        arrival_window(town02, Occupant(302, 5, 80.0, 10.0, 4.6), 5, s0, s1, *args)
        is None
    )
    # before a red light on the approach feeding it straight on: held first
    approach = town02.lanes[19]
    held = Occupant(303, 19, approach.stop_s_m - 3.0, 0.0, 4.6, next_lane=76)
    t_held, _ = arrival_window(town02, held, 5, s0, s1, *args)
    assert t_held > 12.0
    # turning elsewhere: not coming
    other = next(c for c in approach.successors if c != 76)
    assert (
        arrival_window(
            town02, Occupant(304, 19, 50.0, 8.0, 4.6, next_lane=other), 5, s0, s1, *args
        )
        is None
    )
    assert opp.length > s1


def test_a_pass_waits_for_an_oncoming_car_and_not_for_one_held_at_red(town02) -> None:
    states, left = _signals(town02, 19, 30.0)
    stretch = Stretch(5, 40.0, 70.0, 0.5, 6.0, Relation.ONCOMING)
    approach = town02.lanes[19]
    occupancy: dict = {}
    # a queue at the red light that feeds the oncoming lane
    for k in range(3):
        add_occupant(
            occupancy,
            town02,
            Occupant(
                400 + k, 19, approach.stop_s_m - 3.0 - 8.0 * k, 0.0, 4.6, next_lane=76
            ),
        )
    assert (
        stretch_conflict(town02, stretch, occupancy, states, left, RULES, CFG) is None
    )
    # the light turns green in 2 s: the first of them pulls away and comes
    # before a slow pass (out of the lane in 10 s) is done
    states2, left2 = _signals(town02, 19, 2.0)
    slow = Stretch(5, 40.0, 70.0, 0.5, 10.0, Relation.ONCOMING)
    assert (
        stretch_conflict(town02, stretch, occupancy, states2, left2, RULES, CFG) is None
    )
    hit = stretch_conflict(town02, slow, occupancy, states2, left2, RULES, CFG)
    assert hit is not None and hit.key == 400
    # a car on the oncoming lane itself, coming fast
    occupancy = {}
    add_occupant(occupancy, town02, Occupant(500, 5, 5.0, 11.0, 4.6))
    hit = stretch_conflict(town02, stretch, occupancy, states, left, RULES, CFG)
    assert hit is not None and hit.key == 500
    # ... but far enough back for the pass and its margin
    occupancy = {}
    add_occupant(occupancy, town02, Occupant(501, 5, 0.0, 2.0, 4.6))
    far = Stretch(5, 80.0, 100.0, 0.5, 3.0, Relation.ONCOMING)
    assert stretch_conflict(town02, far, occupancy, states, left, RULES, CFG) is None


def _arc(radius: float, turn_rad: float, lead_m: float = 10.0) -> np.ndarray:
    """A straight lead-in then a left arc, points 1 m apart."""
    straight = np.column_stack((np.arange(-lead_m, 0.0, 1.0), np.zeros(int(lead_m))))
    a = np.arange(0.0, turn_rad, 1.0 / radius)
    arc = np.column_stack((radius * np.sin(a), radius * (1 - np.cos(a))))
    return np.vstack((straight, arc))


def test_the_predicted_track_cuts_a_tight_turn_and_less_with_a_short_look_ahead() -> (
    None
):
    path = _arc(8.0, math.pi / 2)

    def cut(look: float) -> float:
        track = predict_track(
            path, -10.0, 0.0, 0.0, 5.0, 0.0, lambda v, j: look, 2.8, 0.55, 0.1, 20.0
        )
        centre = np.array([0.0, 8.0])
        r = np.hypot(track[:, 0] - centre[0], track[:, 1] - centre[1])
        on_arc = track[:, 0] > 0.5
        return float(8.0 - r[on_arc].min())

    long_cut, short_cut = cut(8.0), cut(3.0)
    assert long_cut > 0.4  # pure pursuit with a long look-ahead cuts inside
    assert short_cut < long_cut / 2


def test_the_swept_box_sees_a_prop_the_point_corridor_misses() -> None:
    # a cone beside the path just outside the corridor of points but within
    # reach of the box's corner as it turns
    path = _arc(8.0, math.pi / 2, 5.0)
    track = predict_track(
        path, -5.0, 0.0, 0.0, 3.0, 0.0, lambda v, j: 3.0, 2.8, 0.55, 0.1, 12.0, 1.0
    )
    # the outside of the left turn, level with the front corner mid-turn
    k = 8
    x, y, yaw = track[k]
    out = np.array([math.sin(yaw), -math.cos(yaw)])
    fwd = np.array([math.cos(yaw), math.sin(yaw)])
    cone = np.array([x, y]) + fwd * 2.3 + out * (0.95 + 0.35)
    feet = footprints(
        np.array([9]),
        np.array([cone[0]]),
        np.array([cone[1]]),
        np.zeros(1),
        np.zeros(1),
        np.array([0.45]),
        np.array([0.45]),
        cover_excess_m=0.1,
    )
    q = np.arange(len(track), dtype=np.float64)
    box = box_path_hits(track, q, 2.3, 0.95, feet, 1, 3.0, margin_m=0.1)
    assert box.owner == 9 and box.gap_m < k + 1
    points = path_hits(
        track[:1, :2],
        track[:1, 2],
        np.array([1]),
        track[None, :, :2],
        track[None, :, 2],
        np.array([0.95 + 0.1]),
        feet,
        q,
        speed=np.array([3.0]),
    )
    assert points.owner[0] == -1  # the centre line stays far enough from it


def test_a_box_already_inside_its_margin_may_squeeze_on_but_never_touch() -> None:
    track = np.column_stack((np.arange(0.0, 10.0), np.zeros(10), np.zeros(10)))
    q = track[:, 0].copy()

    def at(side_m: float):
        feet = footprints(
            np.array([9]),
            np.array([2.0]),
            np.array([side_m]),
            np.zeros(1),
            np.zeros(1),
            np.array([4.6]),
            np.array([1.9]),
        )
        return box_path_hits(track, q, 2.3, 0.95, feet, 1, 2.0, margin_m=0.3)

    # parked 0.2 m off the box's side all along: already that close, go on
    assert at(0.95 + 0.95 + 0.2).owner == -1
    # overlapping the box's side: a touch, stop now
    assert at(0.95 + 0.95 - 0.1).gap_m == 0.0
