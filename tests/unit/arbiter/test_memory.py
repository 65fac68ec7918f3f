"""Steadier detections for the slow system from what the car saw while held."""

from __future__ import annotations

import math

import numpy as np
import pytest

from schemas.common import ActorKind
from services.arbiter.memory import (
    DetectionMemory,
    MemoryConfig,
    StandingPoses,
    VehicleSpeeds,
)
from services.driving.geometry import to_local

DT_S = 0.05


def row(x: float, y: float, speed: float, score: float, kind: ActorKind) -> list[float]:
    return [x, y, 0.0, speed, 4.5, 1.9, score, float(kind)]


def test_what_stayed_in_place_is_standing_whatever_one_frame_says() -> None:
    rng = np.random.default_rng(0)
    memory = DetectionMemory()
    t = 0.0
    for _ in range(60):  # 3 s of a car 10 m ahead, jittering, "crawling"
        noisy = row(10.0 + rng.normal(0, 0.15), rng.normal(0, 0.15), 1.6, 0.9, 1)
        memory.observe(t, np.array([noisy]), (0.0, 0.0, 0.0))
        t += DT_S
    now = np.array([row(10.1, 0.05, 1.7, 0.9, ActorKind.VEHICLE)])
    steady = memory.steady(t, now, (0.0, 0.0, 0.0))
    assert steady[0, 3] < 0.3
    assert steady[0, :3] == pytest.approx(now[0, :3].astype(np.float32))


def test_moving_traffic_keeps_its_own_speed() -> None:
    memory = DetectionMemory()
    t = 0.0
    for k in range(60):  # an oncoming car at 8 m/s
        memory.observe(
            t,
            np.array([row(40.0 - 8.0 * t, 3.5, 8.0, 0.95, ActorKind.VEHICLE)]),
            (0.0, 0.0, 0.0),
        )
        t = (k + 1) * DT_S
    now = np.array([row(40.0 - 8.0 * t, 3.5, 8.1, 0.95, ActorKind.VEHICLE)])
    assert memory.steady(t, now, (0.0, 0.0, 0.0))[0, 3] == pytest.approx(8.1)


def test_a_flickering_class_is_voted_and_its_confidence_averaged() -> None:
    memory = DetectionMemory()
    t = 0.0
    for k in range(40):  # a warning triangle read as a car 3 times in 4
        kind = ActorKind.PEDESTRIAN if k % 4 == 0 else ActorKind.VEHICLE
        score = 0.4 if k % 2 else 0.6
        memory.observe(t, np.array([row(9.0, 0.0, 1.0, score, kind)]), (0.0, 0.0, 0.0))
        t += DT_S
    now = np.array([row(9.0, 0.0, 1.0, 0.45, ActorKind.PEDESTRIAN)])
    steady = memory.steady(t, now, (0.0, 0.0, 0.0))
    assert ActorKind(int(steady[0, 7])) is ActorKind.VEHICLE
    assert 0.48 < steady[0, 6] < 0.52


def test_matching_is_in_the_world_frame_while_the_car_inches_and_turns() -> None:
    memory = DetectionMemory()
    world_obj = np.array([[30.0, 12.0]])
    t = 0.0
    for k in range(50):
        pose = (20.0 + 0.02 * k, 10.0, 0.3 + 0.002 * k)  # creeping, turning
        local = to_local(world_obj, *pose)[0]
        memory.observe(
            t,
            np.array([row(local[0], local[1], 2.0, 0.9, ActorKind.VEHICLE)]),
            pose,
        )
        t += DT_S
    pose = (21.0, 10.0, 0.4)
    local = to_local(world_obj, *pose)[0]
    now = np.array([row(local[0], local[1], 2.0, 0.9, ActorKind.VEHICLE)])
    assert memory.steady(t, now, pose)[0, 3] < 0.1


def test_old_frames_are_forgotten_and_clear_forgets_all() -> None:
    memory = DetectionMemory(MemoryConfig(window_s=1.0))
    memory.observe(0.0, np.array([row(9.0, 0.0, 2.0, 0.9, 1)]), (0.0, 0.0, 0.0))
    memory.observe(5.0, np.zeros((0, 8)), (0.0, 0.0, 0.0))
    assert memory.span_s == 0.0
    now = np.array([row(9.0, 0.0, 2.0, 0.9, ActorKind.VEHICLE)])
    assert memory.steady(5.1, now, (0.0, 0.0, 0.0))[0, 3] == pytest.approx(2.0)
    memory.clear()
    assert memory.steady(5.1, now, (0.0, 0.0, 0.0)).shape == (1, 8)
    assert memory.steady(5.1, np.zeros((0, 8)), (0.0, 0.0, 0.0)).shape == (0, 8)
    assert math.isclose(memory.span_s, 0.0)


def test_vehicle_speeds_a_parked_car_passed_at_speed_reads_as_standing() -> None:
    speeds = VehicleSpeeds()
    rng = np.random.default_rng(1)
    parked = np.array([[60.0, 3.5]])  # world frame, beside the lane
    walker = np.array([[50.0, -4.0]])
    out = None
    for k in range(40):  # 2 s at 10 m/s
        t = k * DT_S
        pose = (10.0 * t, 0.0, 0.0)
        car = to_local(parked, *pose)[0] + rng.normal(0, 0.15, 2)
        ped = to_local(walker + np.array([0.0, 1.4 * t]), *pose)[0]
        oncoming = to_local(np.array([[120.0 - 8.0 * t, 3.5]]), *pose)[0]
        objects = np.array(
            [
                row(car[0], car[1], 2.5, 0.9, ActorKind.VEHICLE),  # false speed
                row(ped[0], ped[1], 1.4, 0.9, ActorKind.PEDESTRIAN),
                row(oncoming[0], oncoming[1], 8.0, 0.9, ActorKind.VEHICLE),
            ]
        )
        out = speeds.update(t, objects, pose)
        if k < 20:  # under min_span_s: nothing to go by yet
            assert out[0, 3] == pytest.approx(2.5)
    assert out is not None
    assert out[0, 3] < 0.5  # the parked car stands
    assert out[1, 3] == pytest.approx(1.4)  # walkers keep their own speed
    assert out[2, 3] == pytest.approx(8.0)  # moving traffic keeps its speed
    speeds.reset()
    assert speeds.update(0.0, objects, (0.0, 0.0, 0.0))[0, 3] == pytest.approx(2.5)


def test_vehicle_speeds_a_car_setting_off_keeps_its_own_speed() -> None:
    speeds = VehicleSpeeds()
    out = None
    for k in range(70):  # 2 s standing (head: a false 2 m/s), then 2 m/s^2 off
        t = k * DT_S
        go = max(t - 2.0, 0.0)
        x = 15.0 + go * go
        out = speeds.update(
            t,
            np.array([row(x, 0.0, max(2.0, 2.0 * go), 0.9, ActorKind.VEHICLE)]),
            (0.0, 0.0, 0.0),
        )
        if k == 39:
            assert out[0, 3] < 0.1  # stood 2 s: standing, whatever the head said
    assert out is not None and out[0, 3] == pytest.approx(2.0 * 1.45)


def _beside_misread(x: float, y: float, k: int) -> tuple[float, float, float]:
    """The planner's reading of a parked car: good ahead, drifting beside.

    Once the car's centre is behind 1 m ahead, every other frame puts the box
    1.5 m towards the ego and turns it by 40 degrees (as the planner does)."""
    if x > 1.0 or k % 2:
        return x, y, 0.0
    return x, y + 1.5, math.radians(40.0)


def test_standing_poses_a_parked_car_beside_keeps_the_pose_seen_ahead() -> None:
    poses = StandingPoses()
    parked = np.array([[20.0, -3.6]])  # world frame, at the kerb
    out = None
    k = 0
    for k in range(200):  # 4 m/s up to beside the car, then 20 s standing there
        t = k * DT_S
        pose = (min(4.0 * t, 20.5), 0.0, 0.0)
        here = to_local(parked, *pose)[0]
        x, y, yaw = _beside_misread(float(here[0]), float(here[1]), k)
        objects = np.array([row(x, y, 0.1, 0.8, ActorKind.VEHICLE)])
        objects[0, 2] = yaw
        out = poses.update(t, objects, pose)
        if x < 1.0:
            assert out[0, 1] == pytest.approx(-3.6, abs=0.05)
            assert out[0, 2] == pytest.approx(0.0, abs=1e-3)
            assert out[0, 3] == pytest.approx(0.1)  # speed, size, score: its own
    for j in range(400):
        t = (k + 1 + j) * DT_S
        x, y, yaw = _beside_misread(-0.5, -3.6, j)
        objects = np.array([row(x, y, 0.1, 0.8, ActorKind.VEHICLE)])
        objects[0, 2] = yaw
        out = poses.update(t, objects, (20.5, 0.0, 0.0))
        assert out[0, 1] == pytest.approx(-3.6, abs=0.05)
    assert out is not None


def test_standing_poses_a_second_box_beside_is_the_car_seen_ahead() -> None:
    poses = StandingPoses()
    seen = np.array([row(6.0, -3.6, 0.0, 0.9, ActorKind.VEHICLE)])
    poses.update(0.0, seen, (0.0, 0.0, 0.0))
    both = np.array(
        [
            row(0.5, -3.5, 0.0, 0.9, ActorKind.VEHICLE),
            row(0.5, -1.6, 0.0, 0.7, ActorKind.VEHICLE),  # the same car, read twice
        ]
    )
    out = poses.update(0.05, both, (5.5, 0.0, 0.0))
    assert out[:, 1] == pytest.approx([-3.6, -3.6], abs=1e-4)


def test_standing_poses_leave_moving_traffic_people_and_a_car_pulling_out() -> None:
    poses = StandingPoses()
    t = 0.0
    for k in range(40):  # a parked car seen ahead, the ego drives up beside it
        t = k * DT_S
        pose = (min(4.0 * t, 10.0), 0.0, 0.0)
        here = to_local(np.array([[10.0, -3.6]]), *pose)[0]
        poses.update(t, np.array([row(*here, 0.0, 0.9, ActorKind.VEHICLE)]), pose)
    pose = (10.0, 0.0, 0.0)
    pulling_out = row(0.5, -2.5, 1.5, 0.9, ActorKind.VEHICLE)  # moves: 1.5 m/s
    oncoming = row(0.0, 3.5, 8.0, 0.9, ActorKind.VEHICLE)
    walker = row(0.5, -2.4, 0.0, 0.9, ActorKind.PEDESTRIAN)
    objects = np.array([pulling_out, oncoming, walker])
    out = poses.update(t + DT_S, objects, pose)
    assert out == pytest.approx(objects.astype(np.float32))
    poses.reset()
    standing = np.array([row(0.5, -2.5, 0.0, 0.9, ActorKind.VEHICLE)])
    # never seen ahead: its own reading is all there is
    assert poses.update(0.0, standing, pose) == pytest.approx(standing)
