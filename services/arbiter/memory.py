"""What the car saw while it stood: steadier detections for the slow system.

One frame of the planner's detections is noisy: a car that has not moved for
a minute may read as crawling at 1.5 m/s, a warning triangle may flicker
between "car" and "pedestrian", and its confidence may sit near 0.5. The fast
safety controller is right to act on single frames; a question to the slow
system should not. While the car is held, :class:`DetectionMemory` keeps the
recent detections in the world frame (the pose filter's frame). For a
question it matches each current detection to earlier ones (nearest within a
radius, same place) and replaces

- the speed by the displacement over the matched span, when that is smaller:
  what stayed where it was is standing, whatever one frame's velocity says;
- the class by the confidence-weighted vote over the matched frames;
- the confidence by its mean over the matched frames.

Detections that moved more than the match radius are not matched and keep
their own values, so moving traffic is described as the planner saw it.
Pure: plain arrays in and out.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from schemas.planner import OBJECT_COLUMNS
from services.driving.geometry import to_world

__all__ = ["DetectionMemory", "MemoryConfig"]

_COL = {name: k for k, name in enumerate(OBJECT_COLUMNS)}


@dataclass(frozen=True)
class MemoryConfig:
    """How much the memory keeps and how it matches."""

    window_s: float = 4.0
    """Detections older than this are forgotten."""
    match_m: float = 1.5
    """A detection matches an earlier one of the same place within this."""
    min_span_s: float = 1.5
    """A displacement speed needs matches at least this far apart in time."""


class DetectionMemory:
    """Recent detections (world frame) while the car is held."""

    def __init__(self, cfg: MemoryConfig | None = None) -> None:
        self.cfg = cfg or MemoryConfig()
        self._frames: deque[tuple[float, np.ndarray, np.ndarray]] = deque()

    def clear(self) -> None:
        self._frames.clear()

    @property
    def span_s(self) -> float:
        """Time between the oldest and the newest frame kept."""
        if len(self._frames) < 2:
            return 0.0
        return self._frames[-1][0] - self._frames[0][0]

    def observe(
        self, sim_time_s: float, objects: np.ndarray, pose: tuple[float, float, float]
    ) -> None:
        """Keep one frame's detections (ego-frame rows of ``OBJECT_COLUMNS``)."""
        rows = _rows(objects)
        xy = _world_xy(rows, pose)
        self._frames.append((sim_time_s, xy, rows))
        while self._frames and sim_time_s - self._frames[0][0] > self.cfg.window_s:
            self._frames.popleft()

    def steady(
        self, sim_time_s: float, objects: np.ndarray, pose: tuple[float, float, float]
    ) -> np.ndarray:
        """``objects`` (ego frame) with speed, class and confidence taken over
        the frames kept; same rows in the same order, float32."""
        rows = _rows(objects).copy()
        if len(rows) == 0 or not self._frames:
            return rows.astype(np.float32)
        xy = _world_xy(rows, pose)
        r = self.cfg.match_m
        for k in range(len(rows)):
            times, places, scores, kinds = (
                [sim_time_s],
                [xy[k]],
                [float(rows[k, _COL["score"]])],
                [round(float(rows[k, _COL["kind"]]))],
            )
            for t, seen_xy, seen in self._frames:
                if t >= sim_time_s or len(seen_xy) == 0:
                    continue
                d = np.hypot(seen_xy[:, 0] - xy[k, 0], seen_xy[:, 1] - xy[k, 1])
                j = int(np.argmin(d))
                if d[j] <= r:
                    times.append(t)
                    places.append(seen_xy[j])
                    scores.append(float(seen[j, _COL["score"]]))
                    kinds.append(round(float(seen[j, _COL["kind"]])))
            if len(times) < 2:
                continue
            oldest = int(np.argmin(times))
            span = sim_time_s - times[oldest]
            if span >= self.cfg.min_span_s:
                moved = float(np.hypot(*(xy[k] - places[oldest])))
                rows[k, _COL["speed_mps"]] = min(
                    float(rows[k, _COL["speed_mps"]]), moved / span
                )
            votes: dict[int, float] = {}
            for kind, score in zip(kinds, scores, strict=True):
                votes[kind] = votes.get(kind, 0.0) + max(score, 1e-3)
            rows[k, _COL["kind"]] = max(votes, key=lambda c: (votes[c], -c))
            rows[k, _COL["score"]] = float(np.mean(scores))
        return rows.astype(np.float32)


def _rows(objects: np.ndarray) -> np.ndarray:
    return np.asarray(objects, dtype=np.float64).reshape(-1, len(OBJECT_COLUMNS))


def _world_xy(rows: np.ndarray, pose: tuple[float, float, float]) -> np.ndarray:
    if len(rows) == 0:
        return np.zeros((0, 2))
    return to_world(rows[:, [_COL["x_m"], _COL["y_m"]]], *pose)
