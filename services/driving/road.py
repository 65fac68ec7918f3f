"""The road model: lanes, junctions, signals, stop signs, crosswalks, a town.

Lanes follow the highway-env idea of directed centre lines with width and
neighbours (``research/sim.md`` §1), but right of way is explicit: each
junction lists where its connector lanes overlap (conflict zones), signal
groups carry phase cycles, and stop signs carry their stop lines. A
:class:`Town` owns everything plus a grid index for nearest-lane lookups.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from schemas.sim import JunctionControl, LaneMarking, SignalState, TurnKind
from services.driving.geometry import Polyline, segment_distance, wrap_angle

__all__ = [
    "Conflict",
    "Crosswalk",
    "Junction",
    "Lane",
    "LaneIndex",
    "Road",
    "SignalGroup",
    "SignalTiming",
    "StopSign",
    "Town",
    "signal_phases",
    "signal_timing",
]


@dataclass
class Lane:
    """A directed lane: centre line, width, links and markings."""

    id: int
    road_id: int
    centre: Polyline
    width_m: float
    speed_limit_mps: float
    junction_id: int = -1
    turn: TurnKind | None = None
    from_node: str = ""
    to_node: str = ""
    index: int = 0
    """Position among same-direction lanes, 0 = rightmost (outer)."""
    successors: list[int] = field(default_factory=list)
    predecessors: list[int] = field(default_factory=list)
    left_id: int = -1
    left_same_direction: bool = False
    right_id: int = -1
    right_same_direction: bool = False
    left_marking: LaneMarking = LaneMarking.NONE
    right_marking: LaneMarking = LaneMarking.NONE
    stop_s_m: float | None = None
    """Where a vehicle stops before the junction at this lane's end."""
    curve_speed_mps: float = 99.0
    """Comfortable speed through this lane's tightest curve."""

    @property
    def length(self) -> float:
        return self.centre.length

    @property
    def is_connector(self) -> bool:
        return self.junction_id >= 0

    def position(self, s: float) -> np.ndarray:
        return self.centre.position(s)

    def heading_at(self, s: float) -> float:
        return float(self.centre.heading_at(s))


@dataclass
class Road:
    """A road between two graph nodes: its lanes in each direction."""

    id: int
    a: str
    b: str
    centre: Polyline
    forward: list[int]
    """Lane ids from a to b, rightmost first."""
    backward: list[int]
    """Lane ids from b to a, rightmost first."""
    kind: str
    half_width_m: float
    sidewalk: bool
    parking: bool

    def lanes_towards(self, node: str) -> list[int]:
        """Lanes whose travel direction ends at ``node``."""
        if node == self.b:
            return self.forward
        if node == self.a:
            return self.backward
        raise KeyError(f"road {self.id} does not touch {node}")


@dataclass(frozen=True)
class Conflict:
    """Two connectors of one junction whose paths overlap."""

    lane_a: int
    lane_b: int
    a_start_m: float
    a_end_m: float
    b_start_m: float
    b_end_m: float

    def interval(self, lane: int) -> tuple[float, float]:
        """This conflict's [start, end] along ``lane``."""
        if lane == self.lane_a:
            return self.a_start_m, self.a_end_m
        return self.b_start_m, self.b_end_m

    def other(self, lane: int) -> int:
        return self.lane_b if lane == self.lane_a else self.lane_a


@dataclass
class Junction:
    """A junction: where its connectors run and how right of way is given."""

    id: int
    node: str
    control: JunctionControl
    centre: np.ndarray
    polygon: np.ndarray
    connectors: list[int]
    conflicts: list[Conflict] = field(default_factory=list)
    major_roads: tuple[int, ...] = ()
    """Roads with priority (minor-stop and priority junctions)."""

    def conflicts_of(self, lane: int) -> list[Conflict]:
        return [c for c in self.conflicts if lane in (c.lane_a, c.lane_b)]


@dataclass
class SignalGroup:
    """Lamps sharing one colour, with their place in the junction's cycle."""

    id: int
    junction_id: int
    lane_ids: list[int]
    stop_lines: np.ndarray
    lamps: np.ndarray
    """(K, 3): x, y and facing yaw of each lamp post."""
    cycle_s: float
    green_start_s: float
    green_s: float
    yellow_s: float

    def state_at(self, t_s: float) -> SignalState:
        phase = (t_s - self.green_start_s) % self.cycle_s
        if phase < self.green_s:
            return SignalState.GREEN
        if phase < self.green_s + self.yellow_s:
            return SignalState.YELLOW
        return SignalState.RED

    def time_to_change_s(self, t_s: float) -> float:
        phase = (t_s - self.green_start_s) % self.cycle_s
        for edge in (self.green_s, self.green_s + self.yellow_s, self.cycle_s):
            if phase < edge:
                return edge - phase
        return self.cycle_s - phase


SignalTiming = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
"""Green start, cycle, green and yellow times of signal groups [s]."""


def signal_timing(groups: list[SignalGroup]) -> SignalTiming:
    """The timings :func:`signal_phases` reads, one entry per group."""
    start, cycle, green, yellow = (
        np.array([getattr(g, name) for g in groups], dtype=np.float64)
        for name in ("green_start_s", "cycle_s", "green_s", "yellow_s")
    )
    return start, cycle, green, yellow


def signal_phases(t_s: float, timing: SignalTiming) -> tuple[np.ndarray, np.ndarray]:
    """:meth:`SignalGroup.state_at` (as uint8 codes) and
    :meth:`SignalGroup.time_to_change_s` of every group of ``timing`` at
    once, with the same arithmetic: the world asks for all of them every
    tick, the junction rules for one at a time (where plain floats are
    quicker)."""
    start, cycle, green, yellow = timing
    phase = (t_s - start) % cycle
    amber_end = green + yellow
    is_green, is_amber = phase < green, phase < amber_end
    states = np.where(
        is_green,
        int(SignalState.GREEN),
        np.where(is_amber, int(SignalState.YELLOW), int(SignalState.RED)),
    ).astype(np.uint8)
    left = np.where(
        is_green, green - phase, np.where(is_amber, amber_end - phase, cycle - phase)
    )
    return states, left


@dataclass
class StopSign:
    """A stop sign: the lane it governs, its stop line and trigger area."""

    id: int
    lane_id: int
    junction_id: int
    stop_line: np.ndarray
    sign: np.ndarray
    """x, y and facing yaw of the sign post."""
    trigger: np.ndarray
    """Polygon in which a vehicle counts as at the stop."""


@dataclass
class Crosswalk:
    """A zebra crossing over the lanes of one road."""

    id: int
    road_id: int
    polygon: np.ndarray
    ends: np.ndarray
    """(2, 2): the two kerb points pedestrians walk between."""
    lane_ids: list[int]


class LaneIndex:
    """Grid index of lane centre segments for nearest-lane queries."""

    CELL_M = 6.0
    """Cell edge of the grid [m]."""

    def __init__(self, lanes: list[Lane]) -> None:
        a, b, lane_of, s0, seg_len = [], [], [], [], []
        for lane in lanes:
            pts = lane.centre.points
            a.append(pts[:-1])
            b.append(pts[1:])
            lane_of.append(np.full(len(pts) - 1, lane.id))
            s0.append(lane.centre.s[:-1])
            seg_len.append(np.diff(lane.centre.s))
        self.a = np.concatenate(a)
        self.b = np.concatenate(b)
        self.lane = np.concatenate(lane_of)
        self.s0 = np.concatenate(s0)
        self.seg_len = np.concatenate(seg_len)
        d = self.b - self.a
        self.heading = np.arctan2(d[:, 1], d[:, 0])
        # per segment as plain values: nearby's few picks read them in Python
        self._lane_list: list[int] = self.lane.tolist()
        self._a_list: list[list[float]] = self.a.tolist()
        self._d_list: list[list[float]] = d.tolist()
        self._s0_list: list[float] = self.s0.tolist()
        self._seg_len_list: list[float] = self.seg_len.tolist()
        self._cells: dict[tuple[int, int], np.ndarray] = {}
        lo = np.floor(np.minimum(self.a, self.b) / self.CELL_M).astype(int)
        hi = np.floor(np.maximum(self.a, self.b) / self.CELL_M).astype(int)
        buckets: dict[tuple[int, int], list[int]] = {}
        for i in range(len(self.a)):
            for cx in range(lo[i, 0], hi[i, 0] + 1):
                for cy in range(lo[i, 1], hi[i, 1] + 1):
                    buckets.setdefault((cx, cy), []).append(i)
        self._cells = {k: np.array(v) for k, v in buckets.items()}
        self._block_cache: dict[tuple[int, int, int], np.ndarray] = {}

    def candidates(self, x: float, y: float, radius_m: float) -> np.ndarray:
        """Segment indices whose cells lie within ``radius_m`` of (x, y)."""
        r = math.ceil(radius_m / self.CELL_M)
        cx, cy = math.floor(x / self.CELL_M), math.floor(y / self.CELL_M)
        cached = self._block_cache.get((cx, cy, r))
        if cached is not None:
            return cached
        found = [
            self._cells[key]
            for dx in range(-r, r + 1)
            for dy in range(-r, r + 1)
            if (key := (cx + dx, cy + dy)) in self._cells
        ]
        block = np.unique(np.concatenate(found)) if found else np.empty(0, int)
        if len(self._block_cache) > 4096:
            self._block_cache.clear()
        self._block_cache[(cx, cy, r)] = block
        return block

    def nearby(
        self, x: float, y: float, radius_m: float = 6.0
    ) -> list[tuple[int, float, float, float]]:
        """Lanes near (x, y): (lane id, s, signed offset, distance), nearest first.

        One entry per lane (its closest segment).
        """
        idx = self.candidates(x, y, radius_m)
        if len(idx) == 0:
            return []
        dist, t = segment_distance(
            np.array([[x, y]]), self.a.take(idx, axis=0), self.b.take(idx, axis=0)
        )
        dist, t = dist[0], t[0]
        keep = np.flatnonzero(dist <= radius_m)
        dist_kept, t_kept = dist[keep].tolist(), t[keep].tolist()
        segments = idx[keep].tolist()
        out: list[tuple[int, float, float, float]] = []
        seen: set[int] = set()
        # the closest segment of each lane: its first in order of distance
        for k in np.argsort(dist[keep], kind="stable").tolist():
            i = segments[k]
            lane = self._lane_list[i]
            if lane in seen:
                continue
            seen.add(lane)
            (ax, ay), (dx, dy) = self._a_list[i], self._d_list[i]
            d = dist_kept[k]
            cross = dx * (y - ay) - dy * (x - ax)
            along = self._s0_list[i] + t_kept[k] * self._seg_len_list[i]
            out.append((lane, along, d if cross >= 0 else -d, d))
        return out


class Town:
    """A whole town: lanes, roads, junctions, control devices, surroundings."""

    def __init__(
        self,
        *,
        name: str,
        seed: int,
        nodes: dict[str, np.ndarray],
        lanes: list[Lane],
        roads: list[Road],
        junctions: list[Junction],
        signal_groups: list[SignalGroup],
        stop_signs: list[StopSign],
        crosswalks: list[Crosswalk],
        sidewalks: list[np.ndarray],
        buildings: list[np.ndarray],
        walk_paths: list[np.ndarray],
        parking_spots: list[tuple[float, float, float]],
    ) -> None:
        self.name = name
        self.seed = seed
        self.nodes = nodes
        self.lanes = lanes
        self.roads = roads
        self.junctions = junctions
        self.signal_groups = signal_groups
        self.stop_signs = stop_signs
        self.crosswalks = crosswalks
        self.sidewalks = sidewalks
        self.buildings = buildings
        self.walk_paths = walk_paths
        self.parking_spots = parking_spots
        self.index = LaneIndex(lanes)
        self.signal_of_lane = {
            lane: group.id for group in signal_groups for lane in group.lane_ids
        }
        self.stop_of_lane = {stop.lane_id: stop.id for stop in stop_signs}
        self._road_between: dict[tuple[str, str], Road] = {}
        for road in roads:
            self._road_between[(road.a, road.b)] = road
            self._road_between[(road.b, road.a)] = road
        pts = np.concatenate([lane.centre.points for lane in lanes])
        margin = 40.0
        self.bounds = (
            float(pts[:, 0].min() - margin),
            float(pts[:, 1].min() - margin),
            float(pts[:, 0].max() + margin),
            float(pts[:, 1].max() + margin),
        )

    def road_between(self, a: str, b: str) -> Road:
        """The road joining two nodes (either order)."""
        try:
            return self._road_between[(a, b)]
        except KeyError:
            raise KeyError(f"no road between {a} and {b} in {self.name}") from None

    def lane(self, lane_id: int) -> Lane:
        return self.lanes[lane_id]

    def driving_lanes(self) -> Iterable[Lane]:
        return (lane for lane in self.lanes if not lane.is_connector)

    def locate(
        self,
        x: float,
        y: float,
        yaw: float | None = None,
        radius_m: float = 6.0,
        near: list[tuple[int, float, float, float]] | None = None,
    ) -> tuple[int, float, float] | None:
        """Best lane for a pose: (lane id, s, offset), preferring aligned lanes.

        With ``yaw`` given, lanes heading more than 90 degrees away are only
        used when nothing better is within reach.
        """
        best: tuple[float, tuple[int, float, float]] | None = None
        candidates = self.index.nearby(x, y, radius_m) if near is None else near
        for lane_id, s, offset, dist in candidates:
            if dist > radius_m:
                continue
            lane = self.lanes[lane_id]
            if dist > lane.width_m / 2 + 1.0 and best is not None:
                continue
            cost = dist
            if yaw is not None:
                diff = abs(float(wrap_angle(lane.heading_at(s) - yaw)))
                cost += 4.0 * diff if diff < math.pi / 2 else 20.0 + diff
            if best is None or cost < best[0]:
                best = (cost, (lane_id, s, offset))
        return None if best is None else best[1]
