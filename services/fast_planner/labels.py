"""Training labels from truth and the map (collection only; the planner
service never sees truth).

The rules, in the words of the Plan contract (``schemas/planner.py``):

- **junction entries** of a route are the runs of its dense route over
  connector lanes of junctions with more than two connectors (corners
  where only two roads meet are not junctions: the route plan gives no
  turn command there), or of any junction whose entry has a signal or a
  stop sign. An entry's **stop line** is the stop position of its
  incoming lane (``Lane.stop_s_m``), kept only where a signal or a stop
  sign governs that lane.
- the ego's **next entry** is the first entry its front has not reached.
- ``stop_line_m``: route distance from the ego's front bumper to the next
  entry's stop line, when that line exists, is not yet passed and is at
  most ``STOP_LINE_RANGE_M`` ahead; otherwise none.
- ``red_light``: ``stop_line_m`` is set and the signal governing the next
  entry is red, or yellow while the ego can still stop before the line
  (:func:`services.driving.control.can_stop`).
- ``stop_sign``: ``stop_line_m`` is set and a stop sign governs the entry.
- ``junction``: the ego is on an entry (front past its start, rear not
  past its end) or its front is within ``JUNCTION_NEAR_M`` of one.
- **objects**: every actor (vehicles, pedestrians, cyclists, props) with
  at least one LiDAR hit of this sweep in the BEV (channel 0) within its
  footprint grown by ``VISIBLE_MARGIN_M`` (a pixel centre is up to 0.27 m
  from its hit). What the LiDAR does not see is not labelled, so the
  network is never asked to guess occluded or out-of-range actors.
- **waypoints**: the ego's actual positions every ``dt`` seconds after the
  frame, in the frame's ego frame (x forward, y left).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from schemas.common import SignalState
from schemas.sim import ACTOR_COLUMNS, WorldTruth
from services.driving.control import can_stop
from services.driving.geometry import cumulative_length
from services.driving.road import Town
from services.fast_planner.inputs import to_ego

__all__ = [
    "JUNCTION_NEAR_M",
    "OBJECT_LABEL_COLUMNS",
    "STOP_LINE_RANGE_M",
    "Entry",
    "FlagLabels",
    "RouteTrack",
    "future_waypoints",
    "visible_objects",
]

STOP_LINE_RANGE_M = 40.0
JUNCTION_NEAR_M = 10.0
VISIBLE_MARGIN_M = 0.5
OBJECT_LABEL_COLUMNS: tuple[str, ...] = (*ACTOR_COLUMNS, "kind", "lidar_hits")
"""Columns of a labelled object row: the truth columns in the ego frame,
the ActorKind code and the number of LiDAR hits on it."""


@dataclass(frozen=True)
class Entry:
    """One junction entry along a route (route distances in metres)."""

    start_m: float
    end_m: float
    stop_line_m: float | None
    """Route distance of the governing stop line, None where nothing governs it."""
    signal_group: int
    """-1: no signal."""
    stop_sign: bool


@dataclass(frozen=True)
class FlagLabels:
    """Signal, stop-sign and junction labels of one tick."""

    red_light: bool
    stop_sign: bool
    junction: bool
    stop_line_m: float | None
    signal_state: SignalState
    """State of the signal governing the next entry (OFF where none)."""


class RouteTrack:
    """The route's junction entries, and the ego's distance along it."""

    WINDOW_BACK = 10
    WINDOW_AHEAD = 80

    def __init__(self, town: Town, dense: np.ndarray, dense_lane: np.ndarray) -> None:
        self.town = town
        self.dense = np.asarray(dense, np.float64)
        self.s = cumulative_length(self.dense)
        self.entries = self._entries(np.asarray(dense_lane))
        self._idx = 0

    def _entries(self, lanes: np.ndarray) -> list[Entry]:
        town = self.town
        out: list[Entry] = []
        i = 0
        while i < len(lanes):
            j = i
            while j + 1 < len(lanes) and lanes[j + 1] == lanes[i]:
                j += 1
            lane = town.lanes[int(lanes[i])]
            if lane.is_connector and lane.predecessors:
                incoming = town.lanes[lane.predecessors[0]]
                group = town.signal_of_lane.get(incoming.id, -1)
                stop = incoming.id in town.stop_of_lane
                big = len(town.junctions[lane.junction_id].connectors) > 2
                if big or group >= 0 or stop:
                    line = None
                    if (group >= 0 or stop) and incoming.stop_s_m is not None:
                        line = float(self.s[i]) - (incoming.length - incoming.stop_s_m)
                    out.append(
                        Entry(float(self.s[i]), float(self.s[j]), line, group, stop)
                    )
            i = j + 1
        return out

    def locate(self, x: float, y: float) -> float:
        """Route distance of the point nearest (x, y), searched near the last one."""
        lo = max(self._idx - self.WINDOW_BACK, 0)
        hi = min(self._idx + self.WINDOW_AHEAD, len(self.dense))
        d = np.hypot(self.dense[lo:hi, 0] - x, self.dense[lo:hi, 1] - y)
        self._idx = lo + int(np.argmin(d))
        i = self._idx
        # refine on the segment after (or before) the nearest point
        best = float(self.s[i])
        for a in (i - 1, i):
            if 0 <= a < len(self.dense) - 1:
                p, q = self.dense[a], self.dense[a + 1]
                seg = q - p
                t = float(np.dot((x, y) - p, seg) / max(np.dot(seg, seg), 1e-9))
                if 0.0 <= t <= 1.0:
                    best = float(self.s[a] + t * (self.s[a + 1] - self.s[a]))
        return best

    def flags(
        self,
        distance_m: float,
        length_m: float,
        speed_mps: float,
        signal_states: np.ndarray,
    ) -> FlagLabels:
        """Labels for the ego centred ``distance_m`` along the route."""
        front = distance_m + length_m / 2
        rear = distance_m - length_m / 2
        junction = any(
            front >= e.start_m - JUNCTION_NEAR_M and rear <= e.end_m
            for e in self.entries
        )
        nxt = next((e for e in self.entries if front < e.start_m), None)
        if nxt is None:
            return FlagLabels(False, False, junction, None, SignalState.OFF)
        state = (
            SignalState(int(signal_states[nxt.signal_group]))
            if nxt.signal_group >= 0
            else SignalState.OFF
        )
        line = None
        if nxt.stop_line_m is not None:
            ahead = nxt.stop_line_m - front
            if 0.0 <= ahead <= STOP_LINE_RANGE_M:
                line = ahead
        red = line is not None and (
            state is SignalState.RED
            or (state is SignalState.YELLOW and can_stop(line, speed_mps))
        )
        return FlagLabels(
            red_light=red,
            stop_sign=line is not None and nxt.stop_sign,
            junction=junction,
            stop_line_m=line,
            signal_state=state,
        )


def bev_hit_points(
    bev: np.ndarray, m_per_px: float, ego_row_px: int, ego_col_px: int
) -> np.ndarray:
    """Ego-frame centres (K, 2) of the pixels with a hit in this sweep (channel 0)."""
    rows, cols = np.nonzero(bev[0])
    x = (ego_row_px - rows - 0.5) * m_per_px
    y = (ego_col_px - cols - 0.5) * m_per_px
    return np.column_stack((x, y))


def visible_objects(
    truth: WorldTruth, hits_xy: np.ndarray, margin_m: float = VISIBLE_MARGIN_M
) -> np.ndarray:
    """Labelled objects (N, len(OBJECT_LABEL_COLUMNS)) float32, ego frame.

    An actor is labelled when at least one hit point lies within its
    footprint grown by ``margin_m``.
    """
    states = np.asarray(truth.actor_states, np.float64)
    if len(states) == 0 or len(hits_xy) == 0:
        return np.zeros((0, len(OBJECT_LABEL_COLUMNS)), np.float32)
    ego = truth.ego
    xy = to_ego(states[:, :2], ego.x_m, ego.y_m, ego.yaw_rad)
    yaw = (states[:, 2] - ego.yaw_rad + math.pi) % (2 * math.pi) - math.pi
    half_l = states[:, 4] / 2 + margin_m
    half_w = states[:, 5] / 2 + margin_m
    reach = np.hypot(half_l, half_w)
    lo, hi = hits_xy.min(axis=0), hits_xy.max(axis=0)
    cand = np.flatnonzero(
        (xy[:, 0] + reach >= lo[0])
        & (xy[:, 0] - reach <= hi[0])
        & (xy[:, 1] + reach >= lo[1])
        & (xy[:, 1] - reach <= hi[1])
    )
    if len(cand) == 0:
        return np.zeros((0, len(OBJECT_LABEL_COLUMNS)), np.float32)
    d = hits_xy[None, :, :] - xy[cand, None, :]
    c, s = np.cos(yaw[cand])[:, None], np.sin(yaw[cand])[:, None]
    along = d[..., 0] * c + d[..., 1] * s
    across = -d[..., 0] * s + d[..., 1] * c
    inside = (np.abs(along) <= half_l[cand, None]) & (
        np.abs(across) <= half_w[cand, None]
    )
    count = inside.sum(axis=1)
    keep = cand[count > 0]
    rows = np.column_stack(
        (
            xy[keep],
            yaw[keep],
            states[keep, 3],
            states[keep, 4],
            states[keep, 5],
            np.asarray(truth.actor_kinds, np.float64)[keep],
            count[count > 0],
        )
    )
    return rows.astype(np.float32)


def future_waypoints(
    poses: np.ndarray, tick: int, step_ticks: int, count: int
) -> np.ndarray | None:
    """Ego positions every ``step_ticks`` after ``tick`` in its ego frame, (count, 2).

    ``poses`` holds (x, y, yaw) per tick from tick 0; None while the
    future is not yet known.
    """
    last = tick + step_ticks * count
    if last >= len(poses):
        return None
    x, y, yaw = poses[tick]
    future = poses[tick + step_ticks : last + 1 : step_ticks, :2]
    return to_ego(future, float(x), float(y), float(yaw)).astype(np.float32)
