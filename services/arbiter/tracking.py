"""Path and speed tracking shared by the fast and the slow safety controller.

Lateral: a PID on the bearing of a look-ahead point of the path, as the
CARLA end-to-end agents steer (``research/leaderboard.md`` §3: error =
angle / 90 degrees). Longitudinal: a PID on the speed error gives an
acceleration, which ``pedals_for_accel`` turns into throttle or brake by
inverting the ego's actuation model. The PID, the bearing error and the
pedal model are those of ``services.driving.control``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.arbiter.config import PIDSettings
from services.arbiter.occupancy import EgoPath
from services.driving.control import PID, aim_angle_error, pedals_for_accel

__all__ = ["Actuation", "LateralTracker", "SpeedTracker", "actuate"]

MIN_AIM_M = 1.0
"""A path shorter than this gives no bearing: the wheel is held straight."""


@dataclass(frozen=True)
class Actuation:
    """Steering, throttle and brake for one tick."""

    steer: float
    throttle: float
    brake: float


class LateralTracker:
    """Steers onto a look-ahead point of a path in the ego frame."""

    def __init__(
        self, gains: PIDSettings, lookahead_s: float, min_m: float, max_m: float
    ) -> None:
        self._pid = PID(gains.gains())
        self._lookahead_s = lookahead_s
        self._min_m = min_m
        self._max_m = max_m

    def lookahead_m(self, speed_mps: float) -> float:
        return float(np.clip(self._lookahead_s * speed_mps, self._min_m, self._max_m))

    def steer(self, path: EgoPath | None, speed_mps: float) -> float:
        """Steering in [-1, 1] (+1 full left) that follows ``path``."""
        if path is None or path.length < MIN_AIM_M:
            self._pid.reset()
            return 0.0
        aim, _ = path.at(min(self.lookahead_m(speed_mps), path.length))
        error = aim_angle_error(float(aim[0]), float(aim[1]))
        return float(np.clip(self._pid.step(error), -1.0, 1.0))

    def reset(self) -> None:
        self._pid.reset()


class SpeedTracker:
    """Acceleration that brings the speed to a target (PID on the error)."""

    def __init__(self, gains: PIDSettings) -> None:
        self._pid = PID(gains.gains())

    def accel(self, target_mps: float, speed_mps: float) -> float:
        return float(self._pid.step(target_mps - speed_mps))

    def reset(self) -> None:
        self._pid.reset()


def actuate(
    accel_mps2: float, speed_mps: float, steer: float, *, full_brake: bool = False
) -> Actuation:
    """Pedals for an acceleration (or a full brake) with the given steering."""
    if full_brake:
        return Actuation(steer=steer, throttle=0.0, brake=1.0)
    pedals = pedals_for_accel(accel_mps2, speed_mps)
    return Actuation(steer=steer, throttle=pedals.throttle, brake=pedals.brake)
