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

:class:`VehicleSpeeds` does the same for the fast safety controller, every
tick and for vehicles only: a standing car whose velocity head reads a few
m/s would otherwise be predicted to roll into the path and hold the car
for good. Pedestrians keep their own speeds (a walker can step into the
place another one stood). Pure: plain arrays in and out.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from schemas.common import ActorKind
from schemas.planner import OBJECT_COLUMNS
from services.driving.geometry import to_world

__all__ = ["DetectionMemory", "MemoryConfig", "VehicleSpeeds"]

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


class VehicleSpeeds:
    """Vehicles that stayed put read as standing (the fast controller's view,
    every tick).

    Frames are kept every ``every_s`` (world frame). A vehicle matched to a
    detection within ``match_m`` at least ``min_span_s`` ago, whose
    displacement since then is slower than ``still_mps``, stands: its speed
    becomes that displacement speed. Every other vehicle keeps the speed
    its detection gives, so a car setting off is not slowed down in the
    controller's predictions beyond its first metre.
    """

    def __init__(
        self,
        window_s: float = 2.0,
        every_s: float = 0.2,
        match_m: float = 1.5,
        min_span_s: float = 1.0,
        still_mps: float = 0.5,
    ) -> None:
        self.window_s, self.every_s = window_s, every_s
        self.match_m, self.min_span_s = match_m, min_span_s
        self.still_mps = still_mps
        self._frames: deque[tuple[float, np.ndarray]] = deque()

    def reset(self) -> None:
        self._frames.clear()

    def update(
        self, sim_time_s: float, objects: np.ndarray, pose: tuple[float, float, float]
    ) -> np.ndarray:
        """``objects`` (ego-frame rows) with steadier vehicle speeds, float32;
        this frame is kept for later ticks."""
        rows = _rows(objects).copy()
        while self._frames and sim_time_s - self._frames[0][0] > self.window_s:
            self._frames.popleft()
        if self._frames and sim_time_s < self._frames[-1][0]:
            self._frames.clear()  # time went back: a restarted route
        vehicle = np.flatnonzero(
            np.round(rows[:, _COL["kind"]]) == int(ActorKind.VEHICLE)
        )
        xy = _world_xy(rows, pose)
        if len(vehicle) and self._frames:
            here = xy[vehicle]
            since = np.full(len(vehicle), np.nan)
            start = np.zeros_like(here)
            for t, seen in self._frames:  # oldest first: the first match is the oldest
                if sim_time_s - t < self.min_span_s or len(seen) == 0:
                    break
                d = np.hypot(
                    here[:, None, 0] - seen[None, :, 0],
                    here[:, None, 1] - seen[None, :, 1],
                )
                j = np.argmin(d, axis=1)
                new = np.isnan(since) & (d[np.arange(len(here)), j] <= self.match_m)
                since[new] = t
                start[new] = seen[j[new]]
            matched = np.flatnonzero(np.isfinite(since))
            if len(matched):
                moved = np.hypot(*(here[matched] - start[matched]).T)
                speed = moved / (sim_time_s - since[matched])
                still = speed < self.still_mps
                k = vehicle[matched[still]]
                rows[k, _COL["speed_mps"]] = np.minimum(
                    rows[k, _COL["speed_mps"]], speed[still]
                )
        if not self._frames or sim_time_s - self._frames[-1][0] >= self.every_s - 1e-6:
            self._frames.append((sim_time_s, xy[vehicle]))
        return rows.astype(np.float32)


def _rows(objects: np.ndarray) -> np.ndarray:
    return np.asarray(objects, dtype=np.float64).reshape(-1, len(OBJECT_COLUMNS))


def _world_xy(rows: np.ndarray, pose: tuple[float, float, float]) -> np.ndarray:
    if len(rows) == 0:
        return np.zeros((0, 2))
    return to_world(rows[:, [_COL["x_m"], _COL["y_m"]]], *pose)
