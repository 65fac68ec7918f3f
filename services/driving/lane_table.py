"""Vectorised lane geometry: positions and headings at (lane, s) for many agents.

All lane centre lines are packed into one array with a sort key
``lane * KEY_SPAN + s``, so a single ``searchsorted`` answers the lookups
of every vehicle in one call (per-vehicle Python costs more than the
physics: ``research/sim.md`` §0).
"""

from __future__ import annotations

import numpy as np

from schemas.sim import TurnKind
from services.driving.road import Town

__all__ = ["LaneTable"]

KEY_SPAN = 1.0e5
"""Spacing of lanes in the packed sort key (longer than any lane) [m]."""


def _max_curvature(lane) -> float:
    h = np.unwrap(lane.centre.heading)
    ds = np.maximum(np.gradient(lane.centre.s), 1e-3)
    return float(np.abs(np.gradient(h) / ds).max()) if len(h) > 2 else 0.0


class LaneTable:
    """Packed lane centre lines of a town."""

    def __init__(self, town: Town) -> None:
        pts, s, key, start, count = [], [], [], [], []
        total = 0
        for lane in town.lanes:
            p = lane.centre.points
            pts.append(p)
            s.append(lane.centre.s)
            key.append(lane.id * KEY_SPAN + lane.centre.s)
            start.append(total)
            count.append(len(p))
            total += len(p)
        self.points = np.vstack(pts)
        self.s = np.concatenate(s)
        self.key = np.concatenate(key)
        self.start = np.array(start)
        self.count = np.array(count)
        self.length = np.array([lane.length for lane in town.lanes])
        self.width = np.array([lane.width_m for lane in town.lanes])
        self.speed_cap = np.array(
            [min(lane.speed_limit_mps, lane.curve_speed_mps) for lane in town.lanes]
        )
        self.is_connector = np.array([lane.is_connector for lane in town.lanes])
        self.turn_left = np.array([lane.turn is TurnKind.LEFT for lane in town.lanes])
        """Whether each lane is a left-turn connector."""
        self.stop_s = np.array(
            [
                lane.stop_s_m if lane.stop_s_m is not None else lane.length
                for lane in town.lanes
            ]
        )
        """Where cars stop before the junction at each lane's end [m]."""
        self.signal_group = np.full(len(town.lanes), -1, dtype=np.int64)
        """Signal group controlling each lane's end (-1: none)."""
        for lane_id, group in town.signal_of_lane.items():
            self.signal_group[lane_id] = group
        self.has_stop_sign = np.zeros(len(town.lanes), dtype=bool)
        """Whether a stop sign governs each lane's end."""
        for lane_id in town.stop_of_lane:
            self.has_stop_sign[lane_id] = True
        d = np.diff(self.points, axis=0)
        seg_heading = np.arctan2(d[:, 1], d[:, 0])
        self.seg_heading = np.append(seg_heading, seg_heading[-1])
        self.max_curvature = np.array([_max_curvature(lane) for lane in town.lanes])
        """Tightest curvature of each lane's centre line [1/m]."""

    def _segment(
        self, lane: np.ndarray, s: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        # minimum(maximum()) is np.clip without its dispatch cost
        s = np.minimum(np.maximum(s, 0.0), self.length[lane])
        i = self.key.searchsorted(lane * KEY_SPAN + s, side="right") - 1
        first = self.start[lane]
        i = np.minimum(np.maximum(i, first), first + self.count[lane] - 2)
        s_i = self.s[i]
        seg = np.maximum(self.s[i + 1] - s_i, 1e-9)
        frac = np.minimum(np.maximum((s - s_i) / seg, 0.0), 1.0)
        return i, frac

    def pose(self, lane: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions (N, 2) and headings (N,) at arc length ``s`` of ``lane``."""
        lane = np.asarray(lane, dtype=np.int64)
        s = np.asarray(s, dtype=np.float64)
        i, frac = self._segment(lane, s)
        a = self.points[i]
        p = a + frac[..., None] * (self.points[i + 1] - a)
        return p, self.seg_heading[i]

    def along(
        self, lane: np.ndarray, s: np.ndarray, path: np.ndarray, dist: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Lane and arc length ``dist`` (n, K) ahead of (``lane``, ``s``) (n,)
        along each driver's upcoming lanes ``path`` (n, D; -1 pads the end).

        Beyond the last known lane the position stays at its end.
        """
        lane = np.asarray(lane, dtype=np.int64)
        s = np.asarray(s, dtype=np.float64)
        seq = np.concatenate((lane[:, None], path), axis=1)  # (n, 1+D)
        valid = seq >= 0
        lens = np.where(valid, self.length[np.maximum(seq, 0)], 0.0)
        lens[:, 0] -= s
        lens = np.maximum(lens, 0.0)
        cum = lens.cumsum(axis=1)  # end of each lane, relative to now
        last_valid = valid.sum(axis=1) - 1
        seg = (dist[:, :, None] >= cum[:, None, :]).sum(axis=2)
        seg = np.minimum(seg, last_valid[:, None])
        rows = np.arange(len(lane))[:, None]
        start = np.where(seg > 0, cum[rows, np.maximum(seg - 1, 0)], 0.0)
        s_on = dist - start + np.where(seg == 0, s[:, None], 0.0)
        on = seq[rows, seg]
        return on, np.minimum(s_on, self.length[on])

    def pose_offset(
        self, lane: np.ndarray, s: np.ndarray, offset: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Like :meth:`pose`, shifted ``offset`` to the left of the centre line."""
        p, h = self.pose(lane, s)
        normal = np.stack((-np.sin(h), np.cos(h)), axis=-1)
        return p + np.asarray(offset)[..., None] * normal, h
