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

__all__ = ["LaneTable", "shift_left"]

KEY_SPAN = 1.0e5
"""Spacing of lanes in the packed sort key (longer than any lane) [m]."""


def _max_curvature(lane) -> float:
    h = np.unwrap(lane.centre.heading)
    ds = np.maximum(np.gradient(lane.centre.s), 1e-3)
    return float(np.abs(np.gradient(h) / ds).max()) if len(h) > 2 else 0.0


def shift_left(
    p: np.ndarray, heading: np.ndarray, offset: np.ndarray | float
) -> np.ndarray:
    """Points ``p`` (..., 2) moved ``offset`` to the left of ``heading``."""
    normal = np.stack((-np.sin(heading), np.cos(heading)), axis=-1)
    return p + np.asarray(offset)[..., None] * normal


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
        # per point: the segment it starts, for the lookups of _segment and
        # pose (the last point of the table starts none)
        self._last = self.start + self.count - 2
        self._seg_len = np.append(np.maximum(np.diff(self.s), 1e-9), 1e-9)
        self._seg_vec = np.vstack((d, np.zeros((1, 2))))
        self.max_curvature = np.array([_max_curvature(lane) for lane in town.lanes])
        """Tightest curvature of each lane's centre line [1/m]."""

    def _segment(
        self, lane: np.ndarray, s: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        # minimum(maximum()) is np.clip without its dispatch cost
        s = np.minimum(np.maximum(s, 0.0), self.length[lane])
        i = self.key.searchsorted(lane * KEY_SPAN + s, side="right") - 1
        i = np.minimum(np.maximum(i, self.start[lane]), self._last[lane])
        frac = np.minimum(np.maximum((s - self.s[i]) / self._seg_len[i], 0.0), 1.0)
        return i, frac

    def pose(self, lane: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions (N, 2) and headings (N,) at arc length ``s`` of ``lane``."""
        lane = np.asarray(lane, dtype=np.int64)
        s = np.asarray(s, dtype=np.float64)
        i, frac = self._segment(lane, s)
        # take: row gathers at a tenth of the cost of fancy indexing
        start, vec = self.points.take(i, axis=0), self._seg_vec.take(i, axis=0)
        return start + frac[..., None] * vec, self.seg_heading[i]

    def along(
        self, lane: np.ndarray, s: np.ndarray, path: np.ndarray, dist: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Lane and arc length ``dist`` (n, K) ahead of (``lane``, ``s``) (n,)
        along each driver's upcoming lanes ``path`` (n, D; -1 pads the end).

        Beyond the last known lane the position stays at its end.
        """
        lane = np.asarray(lane, dtype=np.int64)
        s = np.asarray(s, dtype=np.float64)
        n, depth = path.shape
        seq = np.concatenate((lane[:, None], path), axis=1)  # (n, 1+D)
        # the entries of pads (-1) read the last lane's length: unused, as
        # the end of a lane counts below only where a known lane follows
        lens = self.length[seq]
        lens[:, 0] -= s
        cum = np.maximum(lens, 0.0, out=lens).cumsum(axis=1)  # ends, from now
        width = -(-(depth + 1) // 8) * 8
        ends = np.full((n, width), np.inf)
        ends[:, :depth] = np.where(path >= 0, cum[:, :depth], np.inf)
        # lanes passed: the ends at or before each distance, counted as the
        # set bytes of the comparisons read eight at a time as 64-bit words
        passed = dist[:, :, None] >= ends[:, None, :]
        words = np.bitwise_count(passed.view(np.uint64))
        seg = words[..., 0] if width == 8 else words.sum(axis=-1)
        # s on the lane reached: dist + s on the first, dist - its start after
        offset = np.empty((n, depth + 1))
        offset[:, 0] = s
        np.negative(cum[:, :depth], out=offset[:, 1:])
        rows = np.arange(n)[:, None]
        on = seq[rows, seg]
        return on, np.minimum(dist + offset[rows, seg], self.length[on])

    def pose_offset(
        self, lane: np.ndarray, s: np.ndarray, offset: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Like :meth:`pose`, shifted ``offset`` to the left of the centre line."""
        p, h = self.pose(lane, s)
        return shift_left(p, h, offset), h
