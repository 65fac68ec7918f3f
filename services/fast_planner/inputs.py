"""What the planner sees, computed from a SensorFrame alone.

:func:`planner_inputs` is the one place that turns a
:class:`~schemas.sim.SensorFrame` into network inputs: collection saves
its output and the planner service feeds its output to the network, so
both sides see exactly the same numbers. :func:`route_target` picks the
target point and navigation command from the sparse route plan and the
noisy GNSS/compass pose, as the Leaderboard agents' route planners do
(the next plan point ahead of the car, TransFuser's ``RoutePlanner``), but
without state: the car is placed on the plan segment nearest to it that
runs its way.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from schemas.common import NavCommand
from schemas.sim import SensorFrame

__all__ = [
    "CAMERA_MAX_DEPTH_M",
    "TARGET_MIN_AHEAD_M",
    "PlannerInput",
    "planner_inputs",
    "route_target",
    "to_ego",
]

TARGET_MIN_AHEAD_M = 4.0
"""A plan point closer than this is taken as reached; the next one is the target."""
WRONG_WAY_COST_M = 50.0
"""Added to the distance of a plan segment running against the car's heading."""
CAMERA_MAX_DEPTH_M = 60.0
"""Camera depth is divided by this (the cameras' range)."""


def to_ego(xy: np.ndarray, x: float, y: float, yaw: float) -> np.ndarray:
    """World points (N, 2) in the frame of a pose: x forward, y left."""
    c, s = math.cos(yaw), math.sin(yaw)
    d = np.asarray(xy, np.float64) - (x, y)
    return np.column_stack((d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c))


def route_target(
    route_xy: np.ndarray,
    route_commands: np.ndarray,
    x: float,
    y: float,
    yaw: float,
) -> tuple[np.ndarray, NavCommand]:
    """The target point (ego frame) and the command in force.

    The car is put on the plan segment nearest to it (segments heading
    more than 90 degrees away from the car cost ``WRONG_WAY_COST_M`` more,
    so a route that comes back along the same road is not confused); the
    target is the segment's end point, or the one after it when that is
    within ``TARGET_MIN_AHEAD_M``; the command is the target point's.
    """
    pts = np.asarray(route_xy, np.float64)
    cmds = np.asarray(route_commands)
    if len(pts) == 0:
        return np.zeros(2, np.float32), NavCommand.LANE_FOLLOW
    if len(pts) == 1:
        return to_ego(pts, x, y, yaw)[0].astype(np.float32), NavCommand(int(cmds[0]))
    a, b = pts[:-1], pts[1:]
    seg = b - a
    length2 = np.maximum((seg**2).sum(axis=1), 1e-9)
    t = np.clip(((x - a[:, 0]) * seg[:, 0] + (y - a[:, 1]) * seg[:, 1]) / length2, 0, 1)
    near = a + seg * t[:, None]
    dist = np.hypot(near[:, 0] - x, near[:, 1] - y)
    heading = np.arctan2(seg[:, 1], seg[:, 0])
    off = np.abs((heading - yaw + math.pi) % (2 * math.pi) - math.pi)
    cost = dist + np.where(off > math.pi / 2, WRONG_WAY_COST_M, 0.0)
    k = int(np.argmin(cost)) + 1
    if k + 1 < len(pts) and math.hypot(pts[k, 0] - x, pts[k, 1] - y) < (
        TARGET_MIN_AHEAD_M
    ):
        k += 1
    target = to_ego(pts[k : k + 1], x, y, yaw)[0].astype(np.float32)
    return target, NavCommand(int(cmds[k]))


@dataclass(frozen=True)
class PlannerInput:
    """Network inputs of one frame (numpy, unbatched)."""

    bev: np.ndarray
    """(3, H, W) uint8 LiDAR BEV histogram, as the sensor gives it."""
    cameras: np.ndarray
    """(3, 4, W) float32 front, left, right strips: R, G, B in [0, 1] and
    depth / ``CAMERA_MAX_DEPTH_M`` in [0, 1], channels first."""
    speed_mps: float
    target_xy_m: np.ndarray
    """(2,) float32 route target point, ego frame."""
    command: NavCommand


def planner_inputs(frame: SensorFrame) -> PlannerInput:
    """Network inputs of a SensorFrame (collection and inference both use this)."""
    strips = np.stack((frame.camera_front, frame.camera_left, frame.camera_right))
    cams = np.ascontiguousarray(np.transpose(strips, (0, 2, 1)), dtype=np.float32)
    cams[:, 3] = np.clip(cams[:, 3] / CAMERA_MAX_DEPTH_M, 0.0, 1.0)
    target, command = route_target(
        frame.route_xy_m,
        frame.route_commands,
        frame.gnss_x_m,
        frame.gnss_y_m,
        frame.compass_rad,
    )
    return PlannerInput(
        bev=np.array(frame.lidar_bev, dtype=np.uint8, order="C", copy=True),
        cameras=cams,
        speed_mps=float(max(frame.speed_mps, 0.0)),
        target_xy_m=target,
        command=command,
    )
