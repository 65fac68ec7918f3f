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
place another one stood).

:class:`StandingPoses` keeps, for the same controller, the pose of each
standing vehicle as it was read while it lay ahead of the car. Once a
parked car is beside the ego, half of it out of the front camera's view,
one frame's box can sit a metre and a half too far into the lane and turn
by 40 degrees; its corner then pokes into the ego's path and holds it for
good beside an ordinary parked car. Pure: plain arrays in and out.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from schemas.common import ActorKind
from schemas.planner import OBJECT_COLUMNS
from services.driving.geometry import to_local, to_world, wrap_angle

__all__ = ["DetectionMemory", "MemoryConfig", "StandingPoses", "VehicleSpeeds"]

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


@dataclass
class _Standing:
    """One standing vehicle: its world pose and whether it was seen ahead."""

    xy: np.ndarray
    yaw: float
    seen_ahead: bool
    last_s: float


class StandingPoses:
    """Standing vehicles keep the pose read while they lay ahead of the car.

    A vehicle detection slower than ``standing_mps`` is matched (nearest
    first, within ``gate_m``, world frame) to the standing vehicles of the
    last ``forget_s``; a view from beside or behind goes first to a vehicle
    seen ahead, within ``beside_gate_m`` (those views are the poor ones: the
    box drifts towards the ego by up to two metres). A detection whose
    centre lies at least ``ahead_m`` in front of the ego's centre is a good
    view: it updates the match (smoothed by ``smoothing``, the weight of
    the new view). Any other view of a vehicle that has had a good one is
    replaced by that pose (position and heading; size, speed, class and
    score stay the frame's own).

    Nothing else changes: moving vehicles, people and props, and a vehicle
    that moves beyond ``gate_m`` or speeds past ``standing_mps`` (it is
    unmatched or left out, and keeps its own reading at once).
    """

    def __init__(
        self,
        ahead_m: float = 3.0,
        gate_m: float = 2.0,
        beside_gate_m: float = 2.5,
        standing_mps: float = 1.0,
        forget_s: float = 1.0,
        smoothing: float = 0.3,
    ) -> None:
        self.ahead_m, self.gate_m, self.beside_gate_m = ahead_m, gate_m, beside_gate_m
        self.standing_mps, self.forget_s = standing_mps, forget_s
        self.smoothing = smoothing
        self._seen: list[_Standing] = []
        self._last_s = -math.inf

    def reset(self) -> None:
        self._seen.clear()
        self._last_s = -math.inf

    def update(
        self, sim_time_s: float, objects: np.ndarray, pose: tuple[float, float, float]
    ) -> np.ndarray:
        """``objects`` (ego-frame rows) with the poses of standing vehicles
        seen ahead earlier, float32; this frame's views are kept."""
        rows = _rows(objects).copy()
        if sim_time_s < self._last_s:
            self._seen.clear()  # time went back: a restarted route
        self._last_s = sim_time_s
        self._seen = [v for v in self._seen if sim_time_s - v.last_s <= self.forget_s]
        standing = np.flatnonzero(
            (np.round(rows[:, _COL["kind"]]) == int(ActorKind.VEHICLE))
            & (rows[:, _COL["speed_mps"]] < self.standing_mps)
        )
        if len(standing) == 0:
            return rows.astype(np.float32)
        xy = _world_xy(rows[standing], pose)
        yaw = pose[2] + rows[standing, _COL["yaw_rad"]]
        ahead = rows[standing, _COL["x_m"]] >= self.ahead_m
        # a view from beside goes to a vehicle seen ahead first, the nearest
        # otherwise; it may lie further off (its reading is the poorer one)
        pairs: list[tuple[bool, float, int, int]] = []
        for j, v in enumerate(self._seen):
            d = np.hypot(xy[:, 0] - v.xy[0], xy[:, 1] - v.xy[1])
            beside = ~ahead & v.seen_ahead
            ok = (d <= self.gate_m) | (beside & (d <= self.beside_gate_m))
            pairs += [(not beside[i], float(d[i]), i, j) for i in np.flatnonzero(ok)]
        matched: dict[int, int] = {}
        used: set[int] = set()
        for _, _, i, j in sorted(pairs):
            if i not in matched and j not in used:
                matched[i] = j
                used.add(j)
        born: list[_Standing] = []
        for i, k in enumerate(standing.tolist()):
            j = matched.get(i)
            if j is None and not ahead[i]:
                # a second box for a vehicle already seen well: the same vehicle
                j = self._nearest_seen_ahead(xy[i])
            if j is None:
                born.append(_Standing(xy[i], float(yaw[i]), bool(ahead[i]), sim_time_s))
                continue
            v = self._seen[j]
            v.last_s = sim_time_s
            if ahead[i]:
                w = self.smoothing if v.seen_ahead else 1.0
                v.xy = (1.0 - w) * v.xy + w * xy[i]
                v.yaw = float(v.yaw + w * wrap_angle(float(yaw[i]) - v.yaw))
                v.seen_ahead = True
            elif v.seen_ahead:
                local = to_local(v.xy[None, :], *pose)[0]
                rows[k, _COL["x_m"]], rows[k, _COL["y_m"]] = local
                rows[k, _COL["yaw_rad"]] = float(wrap_angle(v.yaw - pose[2]))
            else:
                v.xy, v.yaw = xy[i], float(yaw[i])
        self._seen += born
        return rows.astype(np.float32)

    def _nearest_seen_ahead(self, xy: np.ndarray) -> int | None:
        best, best_d = None, self.beside_gate_m
        for j, v in enumerate(self._seen):
            d = float(np.hypot(*(xy - v.xy)))
            if v.seen_ahead and d <= best_d:
                best, best_d = j, d
        return best


def _rows(objects: np.ndarray) -> np.ndarray:
    return np.asarray(objects, dtype=np.float64).reshape(-1, len(OBJECT_COLUMNS))


def _world_xy(rows: np.ndarray, pose: tuple[float, float, float]) -> np.ndarray:
    if len(rows) == 0:
        return np.zeros((0, 2))
    return to_world(rows[:, [_COL["x_m"], _COL["y_m"]]], *pose)
