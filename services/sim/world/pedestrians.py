"""Pedestrians: walkers on the sidewalk network, and scripted ones.

Background walkers follow sidewalk paths and cross roads at crosswalks,
either on their signal (when the crossed road's traffic has red long
enough) or by gap acceptance (no vehicle reaching the crossing within a
few seconds), as ``research/sim.md`` §5 suggests instead of a social
force model. Scenario walkers follow a fixed polyline from a start time,
or stand still (a pedestrian waiting at the kerb).
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field

import numpy as np

from schemas.sim import ActorKind, SignalState
from services.driving.geometry import cumulative_length
from services.driving.road import Town

__all__ = ["Pedestrians", "Walker"]

CROSS_GAP_S = 5.0
"""A crossing starts only if no vehicle reaches it within this time."""
PED_RADIUS_M = 0.35
"""Footprint radius of a pedestrian [m]."""


@dataclass
class _Edge:
    points: np.ndarray
    s: np.ndarray
    a: int
    b: int
    crosswalk: int = -1

    def __post_init__(self) -> None:
        # plain lists: scalar lookups in Python beat numpy calls per walker
        self._s = [float(v) for v in self.s]
        self._xy = [(float(p[0]), float(p[1])) for p in self.points]

    @property
    def length(self) -> float:
        return self._s[-1]

    def at(self, s: float) -> tuple[float, float]:
        i = min(max(bisect.bisect_right(self._s, s) - 1, 0), len(self._s) - 2)
        s0, s1 = self._s[i], self._s[i + 1]
        f = 0.0 if s1 <= s0 else min(max((s - s0) / (s1 - s0), 0.0), 1.0)
        (x0, y0), (x1, y1) = self._xy[i], self._xy[i + 1]
        return x0 + f * (x1 - x0), y0 + f * (y1 - y0)


@dataclass
class Walker:
    """One pedestrian."""

    aid: int
    x: float
    y: float
    yaw: float = 0.0
    speed_mps: float = 1.3
    v: float = 0.0
    edge: int = -1
    s: float = 0.0
    forward: bool = True
    waiting_s: float = 0.0
    pending: tuple[int, bool] | None = None
    """The edge chosen next (kept while waiting to cross)."""
    background: bool = True
    kind: ActorKind = ActorKind.PEDESTRIAN
    length_m: float = 0.6
    width_m: float = 0.6
    script: np.ndarray | None = None
    """Scripted path (K, 2); walked once from ``start_s``."""
    script_s: np.ndarray | None = None
    start_s: float = math.inf
    colour: np.ndarray = field(
        default_factory=lambda: np.array([0.8, 0.5, 0.3], np.float32)
    )


class Pedestrians:
    """Every pedestrian of a world."""

    def __init__(self, town: Town, rng: np.random.Generator) -> None:
        self.town = town
        self.rng = rng
        self.walkers: list[Walker] = []
        self.edges: list[_Edge] = []
        self.at_node: dict[int, list[int]] = {}
        self._build_graph()

    def _build_graph(self) -> None:
        keys: dict[tuple[int, int], int] = {}

        def node(p: np.ndarray) -> int:
            key = (round(p[0] / 1.5), round(p[1] / 1.5))
            return keys.setdefault(key, len(keys))

        crossings = {
            tuple(np.round(cw.ends[0], 3)): cw.id for cw in self.town.crosswalks
        }
        for path in self.town.walk_paths:
            if len(path) < 2 or cumulative_length(path)[-1] < 0.5:
                continue
            edge = _Edge(path, cumulative_length(path), node(path[0]), node(path[-1]))
            if len(path) == 2:
                edge.crosswalk = crossings.get(tuple(np.round(path[0], 3)), -1)
            self.at_node.setdefault(edge.a, []).append(len(self.edges))
            self.at_node.setdefault(edge.b, []).append(len(self.edges))
            self.edges.append(edge)

    def add_background(self, aid: int) -> Walker | None:
        """A walker somewhere on the sidewalks (None if the town has none)."""
        sidewalks = [
            i for i, e in enumerate(self.edges) if e.crosswalk < 0 and e.length > 10
        ]
        if not sidewalks:
            return None
        e = sidewalks[int(self.rng.integers(0, len(sidewalks)))]
        edge = self.edges[e]
        s = float(self.rng.uniform(0, edge.length))
        p = self._pos(edge, s)
        w = Walker(
            aid,
            float(p[0]),
            float(p[1]),
            speed_mps=float(self.rng.uniform(1.0, 1.6)),
            edge=e,
            s=s,
            forward=bool(self.rng.random() < 0.5),
        )
        w.colour = np.clip(
            np.array([0.6, 0.4, 0.3]) + self.rng.normal(0, 0.15, 3), 0, 1
        ).astype(np.float32)
        self.walkers.append(w)
        return w

    def add_scripted(
        self,
        aid: int,
        path: np.ndarray,
        speed_mps: float,
        start_s: float = math.inf,
        kind: ActorKind = ActorKind.PEDESTRIAN,
    ) -> Walker:
        """A walker (or cyclist) following ``path`` once from sim time ``start_s``."""
        w = Walker(
            aid,
            float(path[0, 0]),
            float(path[0, 1]),
            speed_mps=speed_mps,
            background=False,
            script=np.asarray(path, float),
            script_s=cumulative_length(path),
            start_s=start_s,
            kind=kind,
        )
        if kind is ActorKind.BICYCLE:
            w.length_m, w.width_m = 1.8, 0.7
            w.colour = np.array([0.1, 0.5, 0.9], np.float32)
        d = path[1] - path[0]
        w.yaw = math.atan2(d[1], d[0])
        self.walkers.append(w)
        return w

    @staticmethod
    def _pos(edge: _Edge, s: float) -> tuple[float, float]:
        return edge.at(s)

    def _crossing_clear(
        self,
        cw_id: int,
        t: float,
        signal_states: np.ndarray,
        vehicles: np.ndarray,
        crossing_time_s: float,
    ) -> bool:
        cw = self.town.crosswalks[cw_id]
        for lane_id in cw.lane_ids:
            group = self.town.signal_of_lane.get(lane_id)
            if group is not None:
                g = self.town.signal_groups[group]
                if (
                    signal_states[group] != SignalState.RED
                    or g.time_to_change_s(t) < crossing_time_s + 2.0
                ):
                    return False
        centre = cw.polygon.mean(axis=0)
        if len(vehicles) == 0:
            return True
        rel = vehicles[:, :2] - centre
        dist = np.hypot(rel[:, 0], rel[:, 1])
        speed = vehicles[:, 3]
        heading = np.column_stack((np.cos(vehicles[:, 2]), np.sin(vehicles[:, 2])))
        approaching = np.einsum("ij,ij->i", -rel, heading) > 0
        eta = np.where(approaching, (dist - 4.0) / np.maximum(speed, 0.1), np.inf)
        near = dist < 8.0
        return not bool(((eta < CROSS_GAP_S) | near).any())

    def step(
        self, dt: float, t: float, signal_states: np.ndarray, vehicles: np.ndarray
    ) -> None:
        """Advance every walker. ``vehicles`` rows: x, y, yaw, speed."""
        if len(vehicles) and self.walkers:
            xy = np.array([[w.x, w.y] for w in self.walkers])
            d = np.hypot(
                xy[:, None, 0] - vehicles[None, :, 0],
                xy[:, None, 1] - vehicles[None, :, 1],
            )
            close = d.min(axis=1) < 6.0
        else:
            close = np.zeros(len(self.walkers), bool)
        for w, near in zip(self.walkers, close, strict=True):
            if w.script is not None:
                self._step_scripted(w, dt, t)
            else:
                self._step_walker(w, dt, t, signal_states, vehicles, bool(near))

    def _step_scripted(self, w: Walker, dt: float, t: float) -> None:
        assert w.script is not None and w.script_s is not None
        if t < w.start_s or w.s >= w.script_s[-1]:
            w.v = 0.0
            return
        w.v = w.speed_mps
        w.s = min(w.s + w.v * dt, float(w.script_s[-1]))
        w.x = float(np.interp(w.s, w.script_s, w.script[:, 0]))
        w.y = float(np.interp(w.s, w.script_s, w.script[:, 1]))
        i = int(np.clip(np.searchsorted(w.script_s, w.s), 1, len(w.script) - 1))
        d = w.script[i] - w.script[i - 1]
        w.yaw = math.atan2(d[1], d[0])

    def _step_walker(
        self,
        w: Walker,
        dt: float,
        t: float,
        signal_states: np.ndarray,
        vehicles: np.ndarray,
        near_vehicle: bool = True,
    ) -> None:
        edge = self.edges[w.edge]
        end = edge.length if w.forward else 0.0
        remaining = abs(end - w.s)
        if remaining < 1e-6:
            if w.pending is None:
                w.pending = self._choose_next(w)
            if w.pending is None:
                w.forward = not w.forward
                return
            e, forward = w.pending
            cw = self.edges[e].crosswalk
            if cw >= 0:
                w.waiting_s += dt
                w.v = 0.0
                # a waiting walker looks again four times a second
                if w.waiting_s % 0.25 >= dt * 1.01 and w.waiting_s > dt * 1.01:
                    return
                crossing_time = self.edges[e].length / max(w.speed_mps, 0.1)
                if not self._crossing_clear(
                    cw, t, signal_states, vehicles, crossing_time
                ):
                    if w.waiting_s > 60.0:
                        w.waiting_s, w.pending = 0.0, None
                        w.forward = not w.forward
                    return
            w.waiting_s = 0.0
            w.pending = None
            w.edge, w.forward = e, forward
            w.s = 0.0 if forward else self.edges[e].length
            edge = self.edges[e]
        if near_vehicle and self._vehicle_in_the_way(w, edge, vehicles):
            w.v = 0.0  # people do not walk into cars
            return
        step = w.speed_mps * dt
        w.s = min(max(w.s + (step if w.forward else -step), 0.0), edge.length)
        x, y = edge.at(w.s)
        if abs(x - w.x) + abs(y - w.y) > 1e-6:
            w.yaw = math.atan2(y - w.y, x - w.x)
        w.x, w.y = x, y
        w.v = w.speed_mps

    @staticmethod
    def _vehicle_in_the_way(w: Walker, edge: _Edge, vehicles: np.ndarray) -> bool:
        """A vehicle's centre within 3 m ahead of the walker and within its body."""
        if len(vehicles) == 0:
            return False
        ahead = min(max(w.s + (1.5 if w.forward else -1.5), 0.0), edge.length)
        x, y = edge.at(ahead)
        d = np.hypot(vehicles[:, 0] - x, vehicles[:, 1] - y)
        return bool((d < 2.6).any())

    def _choose_next(self, w: Walker) -> tuple[int, bool] | None:
        edge = self.edges[w.edge]
        at = edge.b if w.forward else edge.a
        options = [e for e in self.at_node.get(at, []) if e != w.edge]
        if not options:
            return None
        e = options[int(self.rng.integers(0, len(options)))]
        return e, self.edges[e].a == at

    def states(self) -> np.ndarray:
        """(P, 4): x, y, yaw, speed of every walker."""
        if not self.walkers:
            return np.zeros((0, 4))
        return np.array([[w.x, w.y, w.yaw, w.v] for w in self.walkers])

    def ids(self) -> np.ndarray:
        return np.array([w.aid for w in self.walkers], dtype=np.int64)
