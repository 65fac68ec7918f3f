"""What the fast system perceives, laid over the path the car will drive.

Everything here is in the ego frame of one tick (x forward, y left, origin
at the ego's centre), which stays fixed while objects are predicted ahead
in time: an object's footprint at time t is its box moved by t times its
velocity (constant velocity, as InterFuser renders its object map at
future times; ``research/leaderboard.md`` §3.1). Footprints become circles
and are swept along the sampled path with ``services.driving.corridor``,
the same query the NPCs and the expert use, so "how far can the car go
along its path before it meets what is (or will be) there" is one call
for all horizons at once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from schemas.common import ActorKind
from schemas.planner import OBJECT_COLUMNS
from services.driving.corridor import SAMPLE_Q_M, Footprints, footprints, path_hits

__all__ = ["VULNERABLE", "Detections", "EgoPath", "Hit", "occupancy"]

_COL = {name: i for i, name in enumerate(OBJECT_COLUMNS)}

VULNERABLE = (int(ActorKind.PEDESTRIAN), int(ActorKind.BICYCLE))
"""Participant classes that may step or swerve into the path."""


@dataclass(frozen=True)
class Detections:
    """Perceived objects above a score, with their row in ``Plan.objects``."""

    xy: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray
    length: np.ndarray
    width: np.ndarray
    score: np.ndarray
    kind: np.ndarray
    row: np.ndarray
    """Index of each detection in the plan's object array."""

    @staticmethod
    def from_rows(rows: np.ndarray, min_score: float = 0.0) -> Detections:
        """Detections from ``Plan.objects`` rows (OBJECT_COLUMNS).

        Rows with non-finite values or a score below ``min_score`` are left
        out; sizes are floored so that a degenerate box still occupies space.
        """
        a = np.asarray(rows, dtype=np.float64).reshape(-1, len(OBJECT_COLUMNS))
        keep = np.isfinite(a).all(axis=1) & (a[:, _COL["score"]] >= min_score)
        idx = np.flatnonzero(keep)
        a = a[idx]
        return Detections(
            xy=a[:, [_COL["x_m"], _COL["y_m"]]],
            yaw=a[:, _COL["yaw_rad"]],
            speed=np.maximum(a[:, _COL["speed_mps"]], 0.0),
            length=np.maximum(a[:, _COL["length_m"]], 0.3),
            width=np.maximum(a[:, _COL["width_m"]], 0.3),
            score=a[:, _COL["score"]],
            kind=np.rint(a[:, _COL["kind"]]).astype(np.int64),
            row=idx,
        )

    def __len__(self) -> int:
        return len(self.row)

    @property
    def velocity(self) -> np.ndarray:
        """(N, 2) velocity in the ego frame [m/s]."""
        return self.speed[:, None] * np.column_stack(
            (np.cos(self.yaw), np.sin(self.yaw))
        )

    def at(self, t_s: float) -> np.ndarray:
        """(N, 2) centres predicted ``t_s`` ahead at constant velocity."""
        return self.xy + t_s * self.velocity


def _distinct(points: np.ndarray) -> np.ndarray:
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if len(pts) < 2:
        return pts
    step = np.diff(pts, axis=0)
    keep = np.empty(len(pts), dtype=bool)
    keep[0] = True
    keep[1:] = (step * step).sum(axis=1) > 0.0025
    return pts[keep]


class EgoPath:
    """A path in the ego frame, starting at the ego's centre."""

    def __init__(self, points: np.ndarray) -> None:
        pts = _distinct(points)
        if len(pts) < 2:
            raise ValueError("a path needs two distinct points")
        self.points = pts
        seg = np.diff(pts, axis=0)
        self.s = np.concatenate(([0.0], np.cumsum(np.hypot(seg[:, 0], seg[:, 1]))))
        self._seg_heading = np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))

    @property
    def length(self) -> float:
        return float(self.s[-1])

    @property
    def end_heading(self) -> float:
        return float(self._seg_heading[-1])

    @staticmethod
    def from_waypoints(waypoints: np.ndarray, min_length_m: float = 1.0) -> EgoPath:
        """The ego's centre followed by the waypoints, extended straight along
        its last heading (straight ahead if it goes nowhere) to at least
        ``min_length_m``."""
        wp = np.asarray(waypoints, dtype=np.float64).reshape(-1, 2)
        wp = wp[np.isfinite(wp).all(axis=1)]
        pts = _distinct(np.vstack(([0.0, 0.0], wp)))
        seg = np.diff(pts, axis=0)
        length = float(np.hypot(seg[:, 0], seg[:, 1]).sum()) if len(seg) else 0.0
        want = max(min_length_m, 1.0)
        if length >= want:
            return EgoPath(pts)
        if length < 0.5:
            pts, length, heading = pts[:1], 0.0, 0.0
        else:
            heading = math.atan2(seg[-1, 1], seg[-1, 0])
        tail = pts[-1] + (want - length) * np.array(
            [math.cos(heading), math.sin(heading)]
        )
        return EgoPath(np.vstack((pts, tail)))

    def at(self, d: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """Points (.., 2) and headings at arc lengths ``d`` (clamped)."""
        d = np.clip(np.asarray(d, dtype=np.float64), 0.0, self.length)
        x = np.interp(d, self.s, self.points[:, 0])
        y = np.interp(d, self.s, self.points[:, 1])
        i = np.clip(np.searchsorted(self.s, d, side="right") - 1, 0, len(self.s) - 2)
        return np.stack((x, y), axis=-1), self._seg_heading[i]


@dataclass(frozen=True)
class Hit:
    """The first detection met along the path at one prediction time."""

    horizon_s: float
    distance_m: float
    """From the ego's centre along the path to the object's near edge."""
    detection: int
    """Index into the :class:`Detections` (not the plan row)."""
    speed_along_mps: float
    """The object's velocity along the path where it is met."""


def occupancy(
    path: EgoPath,
    det: Detections,
    horizons_s: tuple[float, ...],
    half_width_m: float,
    vulnerable_extra_m: float = 0.0,
    exclude: frozenset[int] = frozenset(),
) -> list[Hit | None]:
    """The first hit along ``path`` at each time of ``horizons_s``.

    The car sweeps a corridor of ``half_width_m``; pedestrians and cyclists
    count ``vulnerable_extra_m`` wider. ``exclude`` holds detection indices
    to disregard (an obstacle a manoeuvre is passing on purpose).
    """
    n_h = len(horizons_s)
    if len(det) == 0 or n_h == 0:
        return [None] * n_h
    q = SAMPLE_Q_M[path.length >= SAMPLE_Q_M]
    if len(q) == 0:
        q = np.array([min(path.length, SAMPLE_Q_M[0])])
    pts, hdg = path.at(q)
    now = footprints(
        np.arange(len(det)),
        det.xy[:, 0],
        det.xy[:, 1],
        det.yaw,
        det.speed,
        det.length,
        det.width,
    )
    if vulnerable_extra_m > 0.0:
        soft = np.isin(det.kind[now.owner], VULNERABLE)
        now.radii = now.radii + np.where(soft, vulnerable_extra_m, 0.0)
    # the same circles, moved along each owner's velocity to every horizon
    times = np.repeat(np.asarray(horizons_s, dtype=np.float64), len(now.radii))
    tiled = np.tile(np.arange(len(now.radii)), n_h)
    feet = Footprints(
        centres=now.centres[tiled] + times[:, None] * now.velocity[tiled],
        radii=now.radii[tiled],
        owner=now.owner[tiled],
        velocity=now.velocity[tiled],
        time_s=times,
    )
    assert feet.time_s is not None
    ignore = feet.time_s[None, :] != np.asarray(horizons_s, dtype=np.float64)[:, None]
    if exclude:
        ignore |= np.isin(feet.owner, list(exclude))[None, :]
    hits = path_hits(
        np.zeros((n_h, 2)),
        np.zeros(n_h),
        np.full(n_h, -1),
        np.broadcast_to(pts, (n_h, *pts.shape)).copy(),
        np.broadcast_to(hdg, (n_h, len(hdg))).copy(),
        np.full(n_h, half_width_m),
        feet,
        q,
        ignore=ignore,
    )
    out: list[Hit | None] = []
    for k, t in enumerate(horizons_s):
        if not math.isfinite(float(hits.q_m[k])):
            out.append(None)
            continue
        out.append(
            Hit(
                float(t),
                float(hits.q_m[k]),
                int(hits.owner[k]),
                float(hits.speed_along_mps[k]),
            )
        )
    return out
