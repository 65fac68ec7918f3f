"""Low-level control: PID controllers, pedals from an acceleration, and the
"can it still stop" check.

The PID form is the one of the CARLA end-to-end agents
(``research/leaderboard.md`` §3): ``u = Kp e + Ki mean(last n errors) +
Kd (e - e_prev)``, evaluated once per control tick. The lateral controller
steers on the angle to an aim point in the ego frame, normalised so that
90 degrees is full lock, as InterFuser and TransFuser do.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass

import numpy as np

from services.driving.kinematics import EgoParams

__all__ = [
    "PID",
    "STOP_DECEL_MPS2",
    "PIDGains",
    "Pedals",
    "aim_angle_error",
    "can_stop",
    "pedals_for_accel",
    "stopping_distance_m",
    "waypoint_speed_mps",
]

STOP_DECEL_MPS2 = 4.0
"""Firm but ordinary deceleration used to judge whether a car can still
stop before a line (yellow lights, rescinded grants, queue ends) [m/s^2]."""


def stopping_distance_m(speed_mps: float, decel_mps2: float = STOP_DECEL_MPS2) -> float:
    """Distance needed to stop from ``speed_mps`` at ``decel_mps2``."""
    return speed_mps * speed_mps / (2.0 * decel_mps2)


def waypoint_speed_mps(waypoints_m: np.ndarray, dt_s: float, steps: int) -> np.ndarray:
    """Speed each plan of ``waypoints_m`` (..., K, 2) asks for: the mean
    length of its first ``steps`` waypoint steps, from the car's own
    position, over their time (how the fast controller reads a plan)."""
    first = np.asarray(waypoints_m, dtype=np.float64)[..., :steps, :]
    pts = np.concatenate((np.zeros_like(first[..., :1, :]), first), axis=-2)
    return np.linalg.norm(np.diff(pts, axis=-2), axis=-1).mean(axis=-1) / dt_s


def can_stop(
    distance_m: float,
    speed_mps: float,
    decel_mps2: float = STOP_DECEL_MPS2,
    margin_m: float = 1.0,
) -> bool:
    """Whether a car ``distance_m`` before a line can stop before it."""
    return distance_m > stopping_distance_m(speed_mps, decel_mps2) + margin_m


@dataclass(frozen=True)
class PIDGains:
    """Gains and integral window of a :class:`PID`."""

    kp: float
    ki: float
    kd: float
    window: int = 20
    """Number of past errors averaged for the integral term."""


class PID:
    """A discrete PID with a windowed-mean integral (stateful)."""

    def __init__(self, gains: PIDGains) -> None:
        self.gains = gains
        self._errors: collections.deque[float] = collections.deque(
            maxlen=max(gains.window, 1)
        )

    def step(self, error: float) -> float:
        """Feed this tick's error and return the control output."""
        g = self.gains
        previous = self._errors[-1] if self._errors else error
        self._errors.append(error)
        integral = sum(self._errors) / len(self._errors)
        return g.kp * error + g.ki * integral + g.kd * (error - previous)

    def reset(self) -> None:
        """Forget the history (after a handoff or a stop)."""
        self._errors.clear()


def aim_angle_error(aim_x_m: float, aim_y_m: float) -> float:
    """Steering error of an aim point in the ego frame (x forward, y left):
    its bearing divided by 90 degrees, so +1 is a point straight to the left."""
    return math.atan2(aim_y_m, max(aim_x_m, 1e-3)) / (math.pi / 2.0)


@dataclass(frozen=True)
class Pedals:
    """Throttle and brake in [0, 1]."""

    throttle: float
    brake: float


def pedals_for_accel(
    accel_mps2: float, speed_mps: float, params: type[EgoParams] = EgoParams
) -> Pedals:
    """Throttle or brake that gives ``accel_mps2`` at ``speed_mps`` on the ego.

    Inverts the ego's actuation model (throttle force fading towards top
    speed, linear brake, speed-proportional drag); at a standstill a
    braking request holds the car with at least 0.6 brake.
    """
    p = params
    if accel_mps2 >= 0.0:
        need = accel_mps2 + p.drag_per_mps * speed_mps
        power = p.max_accel_mps2 * max(1e-3, 1.0 - speed_mps / p.top_speed_mps)
        return Pedals(throttle=min(max(need / power, 0.0), 1.0), brake=0.0)
    brake = (-accel_mps2 - p.drag_per_mps * speed_mps) / p.max_brake_mps2
    brake = min(max(brake, 0.0), 1.0)
    if speed_mps < 0.3:
        brake = max(brake, 0.6)
    return Pedals(throttle=0.0, brake=brake)
