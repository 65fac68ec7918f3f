"""Vehicle kinematics and car following against closed-form answers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.driving.kinematics import (
    IDMParams,
    bicycle_step,
    idm_accel,
    pure_pursuit_steer,
    time_to_cover,
)


def test_straight_line_at_constant_speed_covers_v_times_t() -> None:
    x, y, yaw, v = (np.zeros(1), np.zeros(1), np.zeros(1), np.full(1, 10.0))
    for _ in range(40):  # 2 s at 20 Hz
        x, y, yaw, v = bicycle_step(x, y, yaw, v, np.zeros(1), np.zeros(1), 2.8, 0.05)
    assert x[0] == pytest.approx(20.0, abs=1e-9)
    assert y[0] == pytest.approx(0.0, abs=1e-9)


def test_constant_acceleration_distance() -> None:
    x, y, yaw, v = (np.zeros(1), np.zeros(1), np.zeros(1), np.zeros(1))
    for _ in range(60):  # 3 s at 2 m/s^2: 9 m, 6 m/s
        x, y, yaw, v = bicycle_step(
            x, y, yaw, v, np.zeros(1), np.full(1, 2.0), 2.8, 0.05
        )
    assert v[0] == pytest.approx(6.0)
    assert x[0] == pytest.approx(9.0, rel=1e-6)


def test_speed_never_goes_negative() -> None:
    _, _, _, v = bicycle_step(
        np.zeros(1),
        np.zeros(1),
        np.zeros(1),
        np.full(1, 0.1),
        np.zeros(1),
        np.full(1, -8.0),
        2.8,
        0.05,
    )
    assert v[0] == 0.0


def test_constant_steer_drives_a_circle_of_the_bicycle_radius() -> None:
    wheelbase, steer, speed, dt = 2.8, 0.3, 5.0, 0.01
    beta = math.atan(0.5 * math.tan(steer))
    radius = (wheelbase / 2) / math.sin(beta)  # centre-referenced bicycle
    x, y, yaw, v = (np.zeros(1), np.zeros(1), np.zeros(1), np.full(1, speed))
    pts = []
    for _ in range(int(2 * math.pi * radius / speed / dt)):
        x, y, yaw, v = bicycle_step(
            x, y, yaw, v, np.full(1, steer), np.zeros(1), wheelbase, dt
        )
        pts.append((x[0], y[0]))
    pts = np.array(pts)
    centre = pts.mean(axis=0)
    assert np.hypot(
        pts[:, 0] - centre[0], pts[:, 1] - centre[1]
    ).mean() == pytest.approx(radius, rel=0.01)


def test_idm_free_road_and_standstill() -> None:
    acc = idm_accel(
        np.array([0.0]),
        np.array([10.0]),
        np.array([np.inf]),
        np.array([0.0]),
        IDMParams(2.0, 3.0, 1.5, 2.0),
    )
    assert acc[0] == pytest.approx(2.0)  # a_max from standstill on a free road
    acc = idm_accel(
        np.array([10.0]),
        np.array([10.0]),
        np.array([np.inf]),
        np.array([0.0]),
        IDMParams(2.0, 3.0, 1.5, 2.0),
    )
    assert acc[0] == pytest.approx(0.0, abs=1e-9)  # at desired speed


def test_idm_equilibrium_gap_gives_zero_acceleration() -> None:
    v, v0, a, b, headway, s0 = 5.0, 10.0, 2.0, 3.0, 1.5, 2.0
    # IDM equilibrium: s = s* / sqrt(1 - (v/v0)^4) with dv = 0
    s_eq = (s0 + v * headway) / math.sqrt(1 - (v / v0) ** 4)
    acc = idm_accel(
        np.array([v]),
        np.array([v0]),
        np.array([s_eq]),
        np.array([0.0]),
        IDMParams(a, b, headway, s0),
    )
    assert acc[0] == pytest.approx(0.0, abs=1e-9)


def test_idm_brakes_hard_when_closing_on_a_stopped_car() -> None:
    acc = idm_accel(
        np.array([10.0]),
        np.array([10.0]),
        np.array([8.0]),
        np.array([10.0]),
        IDMParams(2.0, 3.0, 1.5, 2.0),
    )
    assert acc[0] == pytest.approx(-8.0)  # clipped at the emergency limit


def test_pure_pursuit_steers_towards_the_target_side() -> None:
    left = pure_pursuit_steer(
        np.zeros(1), np.zeros(1), np.zeros(1), np.array([[10.0, 2.0]]), 2.8, 0.6
    )
    right = pure_pursuit_steer(
        np.zeros(1), np.zeros(1), np.zeros(1), np.array([[10.0, -2.0]]), 2.8, 0.6
    )
    ahead = pure_pursuit_steer(
        np.zeros(1), np.zeros(1), np.zeros(1), np.array([[10.0, 0.0]]), 2.8, 0.6
    )
    assert left[0] > 0 > right[0]
    assert ahead[0] == pytest.approx(0.0)


@pytest.mark.parametrize(
    ("distance", "v", "v_max", "expected"),
    [
        (0.0, 5.0, 10.0, 0.0),
        (10.0, 10.0, 10.0, 1.0),
        (4.0, 0.0, 10.0, 2.0),
        (25.0 + 20.0, 0.0, 10.0, 7.0),
    ],
)
def test_time_to_cover(
    distance: float, v: float, v_max: float, expected: float
) -> None:
    # 0 -> 10 m/s at 2 m/s^2 takes 5 s and 25 m; then 20 m more at 10 m/s is 2 s
    assert time_to_cover(distance, v, v_max, accel=2.0) == pytest.approx(expected)
