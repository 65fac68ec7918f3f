"""Steadier detections for the slow system from what the car saw while held."""

from __future__ import annotations

import math

import numpy as np
import pytest

from schemas.common import ActorKind
from services.arbiter.memory import DetectionMemory, MemoryConfig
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
