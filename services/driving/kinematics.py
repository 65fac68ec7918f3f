"""Vehicle kinematics and car-following rules, vectorised over vehicles.

- Kinematic bicycle (``research/sim.md`` §1, §4): rear-axle reference,
  ``x' = v cos(yaw)``, ``y' = v sin(yaw)``, ``yaw' = v tan(delta) / L``.
- IDM (Treiber et al.) with named parameters (:class:`IDMParams`; the
  highway-env values are acceleration 3 m/s^2, comfortable braking 5 m/s^2,
  delta 4, time headway 1.5 s), jam distance measured bumper to bumper.
- Pure pursuit steering on a look-ahead point.
- The look-ahead speed cap: the fastest speed from which every slower
  stretch ahead (a curve, a lower limit) can still be reached braking gently.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from services.driving.geometry import wrap_angle

__all__ = [
    "EGO_LENGTH_M",
    "EGO_WHEELBASE_M",
    "EGO_WIDTH_M",
    "EgoParams",
    "IDMParams",
    "bicycle_step",
    "curve_look_ahead",
    "idm_accel",
    "look_ahead_speed",
    "predict_track",
    "pure_pursuit_steer",
    "time_to_cover",
]

FloatOrArray = float | np.ndarray

EGO_LENGTH_M = 4.6
"""Ego footprint length [m] (a mid-size sedan)."""
EGO_WIDTH_M = 1.9
"""Ego footprint width [m]."""
EGO_WHEELBASE_M = 2.8
"""Ego wheelbase [m]."""

IDM_DELTA = 4.0
"""Free-road acceleration exponent of IDM."""
IDM_MAX_DECEL_MPS2 = 8.0
"""Hardest braking IDM may ask for (about mu * g)."""
LOOK_AHEAD_DECEL_MPS2 = 2.0
"""Gentle deceleration assumed by :func:`look_ahead_speed`."""
LOOK_AHEAD_CUT_M = 0.25
"""How far inside a turn a pure-pursuit chord may cut [m]."""
LOOK_AHEAD_LAG_M = 3.0
"""Distance a cap ahead is treated as already reached (the car's half length)."""


class EgoParams:
    """Actuation of the ego car (engineering values, see research/sim.md §4)."""

    max_steer_rad = 0.55
    """Road-wheel angle at steer = ±1."""
    steer_tau_s = 0.1
    """First-order lag of the steering actuator."""
    max_accel_mps2 = 3.5
    """Full-throttle acceleration at standstill."""
    top_speed_mps = 30.0
    max_brake_mps2 = 8.0
    """Full-brake deceleration (about mu * g)."""
    drag_per_mps = 0.02
    """Rolling and air drag as deceleration per m/s of speed."""


def bicycle_step(
    x: np.ndarray,
    y: np.ndarray,
    yaw: np.ndarray,
    v: np.ndarray,
    steer_rad: np.ndarray,
    accel: np.ndarray,
    wheelbase: np.ndarray | float,
    dt: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One explicit step of the kinematic bicycle about the body centre.

    Speeds never go negative (no reversing).
    """
    v_new = np.maximum(v + accel * dt, 0.0)
    v_mid = 0.5 * (v + v_new)
    beta = np.arctan(0.5 * np.tan(steer_rad))
    yaw_rate = v_mid * np.sin(beta) / (np.asarray(wheelbase) / 2.0)
    heading = yaw + beta
    x_new = x + v_mid * np.cos(heading) * dt
    y_new = y + v_mid * np.sin(heading) * dt
    return x_new, y_new, np.asarray(wrap_angle(yaw + yaw_rate * dt)), v_new


def pure_pursuit_steer(
    x: np.ndarray,
    y: np.ndarray,
    yaw: np.ndarray,
    target: np.ndarray,
    wheelbase: np.ndarray | float,
    max_steer: float,
) -> np.ndarray:
    """Road-wheel angle that arcs the body centre onto ``target`` (N, 2)."""
    dx = target[..., 0] - x
    dy = target[..., 1] - y
    alpha = np.asarray(wrap_angle(np.arctan2(dy, dx) - yaw))
    ld = np.maximum(np.hypot(dx, dy), 1.0)
    # geometry about the centre: curvature 2 sin(alpha) / ld, beta-corrected
    kappa = 2.0 * np.sin(alpha) / ld
    steer = np.arctan(kappa * np.asarray(wheelbase))
    return np.clip(steer, -max_steer, max_steer)


@dataclass(frozen=True)
class IDMParams:
    """Car-following parameters of IDM; each a scalar or one value per driver."""

    accel_mps2: FloatOrArray
    """Maximum acceleration ``a``."""
    comfort_decel_mps2: FloatOrArray
    """Comfortable deceleration ``b``."""
    headway_s: FloatOrArray
    """Desired time headway ``T``."""
    jam_m: FloatOrArray
    """Bumper gap kept at a standstill ``s0``."""

    def with_jam(self, jam_m: FloatOrArray) -> IDMParams:
        """The same driver keeping another standstill gap (a stop line, say)."""
        return IDMParams(
            self.accel_mps2, self.comfort_decel_mps2, self.headway_s, jam_m
        )


def idm_accel(
    v: np.ndarray,
    v0: np.ndarray,
    gap: np.ndarray,
    dv: np.ndarray,
    params: IDMParams,
) -> np.ndarray:
    """IDM acceleration; ``gap`` bumper to bumper (inf: free), ``dv = v - v_leader``.

    Clipped to ``[-IDM_MAX_DECEL_MPS2, a]``: no driver brakes harder than
    its tyres allow.
    """
    a_max, b_comf = params.accel_mps2, params.comfort_decel_mps2
    v0 = np.maximum(v0, 0.01)
    free = 1.0 - np.power(np.clip(v / v0, 0.0, 10.0), IDM_DELTA)
    s_star = params.jam_m + np.maximum(
        0.0, v * params.headway_s + v * dv / (2.0 * np.sqrt(a_max * b_comf))
    )
    with np.errstate(divide="ignore", invalid="ignore"):
        interaction = np.where(
            np.isfinite(gap), (s_star / np.maximum(gap, 0.05)) ** 2, 0.0
        )
    acc = a_max * (free - interaction)
    return np.clip(acc, -IDM_MAX_DECEL_MPS2, a_max)


def curve_look_ahead(
    look_ahead_m: np.ndarray | float,
    curvature_per_m: np.ndarray | float,
    cut_m: float = LOOK_AHEAD_CUT_M,
    shortest_m: float = 2.5,
) -> np.ndarray:
    """A pure-pursuit look-ahead shortened for a turn of ``curvature_per_m``
    so the chord it flies sags at most ``cut_m`` inside the path (a chord of
    length ``l`` on radius ``R`` sags ``l^2 / (8 R)``)."""
    kappa = np.maximum(np.asarray(curvature_per_m, dtype=np.float64), 1e-6)
    limit = np.maximum(np.sqrt(8.0 * cut_m / kappa), shortest_m)
    return np.minimum(np.asarray(look_ahead_m, dtype=np.float64), limit)


def look_ahead_speed(
    caps_mps: np.ndarray,
    q_m: np.ndarray,
    cap_now_mps: np.ndarray | float,
    decel_mps2: float = LOOK_AHEAD_DECEL_MPS2,
    lag_m: float = LOOK_AHEAD_LAG_M,
) -> np.ndarray:
    """Desired speed under the speed caps ahead.

    ``caps_mps`` (..., K) are the caps at distances ``q_m`` (K,) ahead; a
    cap ``q`` metres ahead allows ``sqrt(cap^2 + 2 decel (q - lag))`` now,
    so a driver slows gently into a curve rather than in it.
    """
    reach = np.sqrt(caps_mps**2 + 2.0 * decel_mps2 * np.maximum(q_m - lag_m, 0.0))
    return np.minimum(reach.min(axis=-1), cap_now_mps)


def time_to_cover(
    distance_m: float, v: float, v_max: float, accel: float = 2.0
) -> float:
    """Time to cover ``distance_m`` from speed ``v``, accelerating up to ``v_max``."""
    if distance_m <= 0:
        return 0.0
    v_max = max(v_max, 0.5)
    v = min(max(v, 0.0), v_max)
    d_acc = (v_max * v_max - v * v) / (2 * accel)
    if distance_m <= d_acc:
        return (-v + math.sqrt(v * v + 2 * accel * distance_m)) / accel
    return (v_max - v) / accel + (distance_m - d_acc) / v_max


def predict_track(
    path_xy: np.ndarray,
    x: float,
    y: float,
    yaw: float,
    speed_mps: float,
    steer_rad: float,
    look_ahead_m: Callable[[float, int], float],
    wheelbase_m: float,
    max_steer_rad: float,
    steer_tau_s: float,
    length_m: float,
    step_m: float = 0.5,
) -> np.ndarray:
    """Where a car following ``path_xy`` (points about 1 m apart, starting
    near the car) by pure pursuit will actually drive: (K, 3) x, y, yaw
    every ``step_m`` for ``length_m``, starting at the car.

    The car keeps ``speed_mps`` (at least 1 m/s) and its steering follows
    the pure-pursuit command with the actuator's lag, so the track shows
    the corner it cuts. ``look_ahead_m(speed, index)`` gives the look-ahead
    for a projection on path point ``index``.
    """
    v = max(speed_mps, 1.0)
    n_path = len(path_xy)
    px = path_xy[:, 0].tolist()
    py = path_xy[:, 1].tolist()
    seg = np.hypot(*np.diff(path_xy, axis=0).T) if n_path > 1 else np.zeros(0)
    cum = np.concatenate(([0.0], np.cumsum(seg))).tolist()
    steps = max(int(length_m / step_m), 1)
    out = np.empty((steps + 1, 3))
    out[0] = (x, y, yaw)
    delta = steer_rad
    lag = min((step_m / v) / max(steer_tau_s, 1e-3), 1.0)
    half_wb = wheelbase_m / 2.0
    j = 0
    for k in range(1, steps + 1):
        # projection: the nearest path point, searching forwards
        best = (x - px[j]) ** 2 + (y - py[j]) ** 2
        while j + 1 < n_path:
            d = (x - px[j + 1]) ** 2 + (y - py[j + 1]) ** 2
            if d > best:
                break
            best, j = d, j + 1
        ld = look_ahead_m(v, j)
        target_s = cum[j] + ld
        t = j
        while t + 1 < n_path and cum[t + 1] < target_s:
            t += 1
        if t + 1 < n_path:
            f = (target_s - cum[t]) / max(cum[t + 1] - cum[t], 1e-9)
            tx = px[t] + f * (px[t + 1] - px[t])
            ty = py[t] + f * (py[t + 1] - py[t])
        else:
            tx, ty = px[-1], py[-1]
        dx, dy = tx - x, ty - y
        alpha = math.atan2(dy, dx) - yaw
        alpha = (alpha + math.pi) % (2.0 * math.pi) - math.pi
        dist = max(math.hypot(dx, dy), 1.0)
        want = math.atan(2.0 * math.sin(alpha) / dist * wheelbase_m)
        want = min(max(want, -max_steer_rad), max_steer_rad)
        delta += (want - delta) * lag
        beta = math.atan(0.5 * math.tan(delta))
        heading = yaw + beta
        x += step_m * math.cos(heading)
        y += step_m * math.sin(heading)
        yaw += step_m * math.sin(beta) / half_wb
        out[k] = (x, y, yaw)
    return out
