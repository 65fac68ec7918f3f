"""The planner's inputs from a SensorFrame: target point and command from
the sparse plan and a noisy pose, network arrays."""

from __future__ import annotations

import math

import numpy as np

from schemas.common import NavCommand
from services.eval.bench import sample_sensor_frame
from services.fast_planner.inputs import (
    CAMERA_MAX_DEPTH_M,
    planner_inputs,
    route_target,
    to_ego,
)

F, L = int(NavCommand.LANE_FOLLOW), int(NavCommand.LEFT)
# east 100 m, a left turn at (100, 0) -> (110, 10), then north
PLAN = np.array([[0, 0], [40, 0], [80, 0], [100, 0], [110, 10], [110, 50]], float)
CMDS = np.array([F, F, F, L, L, F], np.uint8)


def test_ego_frame_is_x_forward_y_left() -> None:
    p = to_ego(np.array([[1.0, 1.0]]), 1.0, 0.0, math.pi / 2)
    np.testing.assert_allclose(p, [[1.0, 0.0]], atol=1e-12)


def test_target_is_the_next_plan_point_ahead_with_its_command() -> None:
    target, command = route_target(PLAN, CMDS, 50.0, 0.3, 0.0)
    np.testing.assert_allclose(target, [30.0, -0.3], atol=1e-5)
    assert command is NavCommand.LANE_FOLLOW
    target, command = route_target(PLAN, CMDS, 90.0, 0.0, 0.0)
    assert command is NavCommand.LEFT  # the junction entry, 10 m ahead
    np.testing.assert_allclose(target, [10.0, 0.0], atol=1e-5)


def test_a_point_nearly_reached_hands_over_to_the_next() -> None:
    target, command = route_target(PLAN, CMDS, 97.0, 0.0, 0.0)
    assert command is NavCommand.LEFT
    np.testing.assert_allclose(target, [13.0, 10.0], atol=1e-5)  # the turn's exit


def test_inside_the_turn_the_target_lies_to_the_left() -> None:
    target, command = route_target(PLAN, CMDS, 104.0, 2.0, math.radians(30))
    assert command is NavCommand.LEFT and target[1] > 2.0


def test_a_road_driven_back_the_other_way_is_not_confused() -> None:
    # out along y = 0 and back along y = 3 (the other lane)
    plan = np.array([[0, 0], [50, 0], [100, 0], [100, 3], [50, 3], [0, 3]], float)
    cmds = np.full(6, F, np.uint8)
    # heading west near x = 70: the nearest segment by distance runs east
    target, _ = route_target(plan, cmds, 70.0, 1.2, math.pi)
    np.testing.assert_allclose(target, [20.0, -1.8], atol=1e-5)


def test_degenerate_plans_do_not_fail() -> None:
    t, c = route_target(np.zeros((0, 2)), np.zeros(0, np.uint8), 0.0, 0.0, 0.0)
    assert c is NavCommand.LANE_FOLLOW and t.tolist() == [0.0, 0.0]
    t, c = route_target(np.array([[5.0, 0.0]]), np.array([L], np.uint8), 0, 0, 0)
    assert c is NavCommand.LEFT and t.tolist() == [5.0, 0.0]


def test_planner_inputs_of_a_frame() -> None:
    frame = sample_sensor_frame()
    inputs = planner_inputs(frame)
    assert inputs.bev.shape == frame.lidar_bev.shape and inputs.bev.dtype == np.uint8
    assert inputs.cameras.shape == (3, 4, len(frame.camera_front))
    np.testing.assert_allclose(inputs.cameras[1, :3], frame.camera_left[:, :3].T)
    depth = np.clip(frame.camera_right[:, 3] / CAMERA_MAX_DEPTH_M, 0, 1)
    np.testing.assert_allclose(inputs.cameras[2, 3], depth, rtol=1e-6)
    assert inputs.cameras[:, 3].min() >= 0.0 and inputs.cameras[:, 3].max() <= 1.0
    expected = route_target(
        frame.route_xy_m,
        frame.route_commands,
        frame.gnss_x_m,
        frame.gnss_y_m,
        frame.compass_rad,
    )
    np.testing.assert_array_equal(inputs.target_xy_m, expected[0])
    assert inputs.command is expected[1]
