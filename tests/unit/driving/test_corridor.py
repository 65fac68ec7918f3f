"""Positions along lanes, predicted footprints and the look-ahead speed."""

from __future__ import annotations

import numpy as np
import pytest

from services.driving.corridor import (
    footprints,
    path_hits,
    predict_along_lanes,
    predict_straight,
)
from services.driving.kinematics import look_ahead_speed
from services.driving.lane_table import LaneTable
from services.sim.world.towns import load_town


def test_along_carries_on_into_the_next_lanes_and_stops_at_the_last() -> None:
    town = load_town("town02")
    table = LaneTable(town)
    lane = town.lanes[4]
    conn = lane.successors[0]
    after = town.lanes[conn].successors[0]
    path = np.array([[conn, after, -1]])
    on, s = table.along(
        np.array([4]), np.array([lane.length - 5.0]), path, np.array([[2.0, 10.0, 1e4]])
    )
    assert on[0].tolist() == [4, conn, after]
    assert s[0, 0] == pytest.approx(lane.length - 3.0)
    assert s[0, 1] == pytest.approx(5.0)
    assert s[0, 2] == pytest.approx(town.lanes[after].length)


def test_predicted_footprints_follow_the_lane_into_the_junction() -> None:
    town = load_town("town02")
    table = LaneTable(town)
    lane = town.lanes[4]
    conn = lane.successors[0]
    feet = predict_along_lanes(
        table,
        np.array([7]),
        np.array([4]),
        np.array([lane.length - 5.0]),
        np.array([[conn]]),
        np.array([10.0]),
        np.array([4.6]),
        np.array([1.9]),
    )
    assert set(feet.time_s.tolist()) == {1.0, 2.0}
    later = feet.centres[feet.time_s == 2.0].mean(axis=0)
    expected, _ = table.pose(np.array([conn]), np.array([15.0]))
    assert np.hypot(*(later - expected[0])) < 0.5
    walker = predict_straight(
        np.array([9]),
        np.zeros(1),
        np.zeros(1),
        np.zeros(1),
        np.array([1.5]),
        np.array([0.6]),
        np.array([0.6]),
    )
    assert walker.centres[walker.time_s == 2.0][0, 0] == pytest.approx(3.0)


def test_a_predicted_crossing_blocks_only_when_the_driver_arrives_then() -> None:
    # a car 20 m ahead of the driver's path in 2 s: it blocks a driver at
    # 10 m/s (there in 2 s) but not one at 2 m/s (there in 10 s)
    crossing = footprints(
        np.array([5]),
        np.array([20.0]),
        np.array([0.0]),
        np.array([np.pi / 2]),
        np.array([8.0]),
        np.array([4.6]),
        np.array([1.9]),
        time_s=np.array([2.0]),
    )
    q = np.array([5.0, 10.0, 15.0, 20.0, 25.0])
    samples = np.stack([np.column_stack((q, np.zeros(5)))] * 2)
    hits = path_hits(
        np.zeros((2, 2)),
        np.zeros(2),
        np.array([1, 2]),
        samples,
        np.zeros((2, 5)),
        np.full(2, 1.2),
        crossing,
        q,
        speed=np.array([10.0, 2.0]),
    )
    assert np.isfinite(hits.q_m[0]) and hits.owner[0] == 5
    assert not np.isfinite(hits.q_m[1])


def test_look_ahead_speed_slows_gently_into_a_curve() -> None:
    q = np.array([5.0, 20.0, 40.0])
    caps = np.array([[14.0, 14.0, 5.0]])
    v = look_ahead_speed(caps, q, 14.0, decel_mps2=2.0, lag_m=3.0)
    assert v[0] == pytest.approx(np.sqrt(25.0 + 4.0 * 37.0))
    assert look_ahead_speed(np.full((1, 3), 14.0), q, 9.0)[0] == pytest.approx(9.0)
