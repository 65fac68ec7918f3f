"""Turn a road-graph description (:class:`TownSpec`) into a :class:`Town`.

A spec lists nodes (junctions or road ends) and roads between them with
lane counts and shapes. The builder trims roads at junctions, lays out
lanes, connects them through each junction with Bezier connector lanes
(right turns from the rightmost lane, left turns from the leftmost),
finds where connectors overlap, and adds signals, stop signs, crosswalks,
sidewalks, walking paths, buildings and parking spots. Everything is
deterministic for a given spec.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np

from schemas.sim import JunctionControl, LaneMarking, TurnKind
from services.driving.geometry import (
    Polyline,
    bezier,
    catmull_rom,
    cumulative_length,
    offset_polyline,
    point_in_polygon,
    wrap_angle,
)
from services.driving.road import (
    Conflict,
    Crosswalk,
    Junction,
    Lane,
    Road,
    SignalGroup,
    StopSign,
    Town,
)

__all__ = ["NodeSpec", "RoadSpec", "TownSpec", "build_town"]

SIDEWALK_M = 3.0
"""Sidewalk width [m]."""
PARKING_M = 2.4
"""Width of a parking strip beside the outer lane [m]."""
KERB_RADIUS_M = 6.5
"""Extra junction radius beyond where road edges meet [m]."""
MIN_TURN_RADIUS_M = 6.5
"""Least radius of the circle a turn's connector follows [m]. The ego's
smallest turning circle (body centre, 2.8 m wheelbase at the 0.55 rad
steering lock of ``services.driving.kinematics``) is 4.8 m; a car that
tracks a lane needs room beyond it. At an acute corner the junction grows
until its tightest right turn fits this circle."""
LATERAL_ACCEL_MPS2 = 2.0
"""Lateral acceleration used for comfortable curve speeds [m/s^2]."""
CONFLICT_DISTANCE_M = 2.2
"""Connector centre lines closer than this overlap (two car widths)."""
YELLOW_S = 3.0
ALL_RED_S = 1.5


@dataclass(frozen=True)
class NodeSpec:
    """A road-graph node: a junction (two or more roads) or a road end."""

    id: str
    x: float
    y: float
    control: JunctionControl = JunctionControl.PRIORITY
    major: tuple[str, ...] = ()
    """Neighbour nodes whose roads have priority here."""
    radius_m: float | None = None
    lane_maps: dict[tuple[str, str], tuple[tuple[int, int], ...]] = field(
        default_factory=dict
    )
    """Explicit lane pairs (incoming index, outgoing index) for the movement
    from the road coming from node ``[0]`` into the road towards ``[1]``;
    an empty tuple forbids that movement."""


@dataclass(frozen=True)
class RoadSpec:
    """A road between nodes ``a`` and ``b`` (through ``shape`` points)."""

    a: str
    b: str
    lanes_fwd: int = 1
    lanes_bwd: int = 1
    lane_width_m: float = 3.5
    speed_limit_mps: float = 11.0
    shape: tuple[tuple[float, float], ...] = ()
    median_m: float = 0.0
    kind: str = "urban"
    sidewalk: bool = True
    parking: bool = False
    buildings: bool = True
    centre_marking: LaneMarking = LaneMarking.DOUBLE_SOLID


@dataclass(frozen=True)
class TownSpec:
    """Everything needed to build a town."""

    name: str
    seed: int
    nodes: tuple[NodeSpec, ...]
    roads: tuple[RoadSpec, ...]
    green_s: tuple[float, float] = (14.0, 20.0)
    building_depth_m: tuple[float, float] = (10.0, 22.0)
    building_density: float = 0.8


@dataclass
class _RoadGeom:
    spec: RoadSpec
    id: int
    full: np.ndarray
    centre: np.ndarray | None = None
    s_trim: tuple[float, float] = (0.0, 0.0)
    hw_right: float = 0.0
    hw_left: float = 0.0


def _outer_lane_offset(rs: RoadSpec) -> float:
    """Distance of a road's outermost lane centre from the road's centre line."""
    count = max(rs.lanes_fwd, rs.lanes_bwd)
    if rs.lanes_fwd == 0 or rs.lanes_bwd == 0:
        return (count - 1) / 2 * rs.lane_width_m
    return rs.median_m / 2 + (count - 0.5) * rs.lane_width_m


def _direction_from(points: np.ndarray, at_start: bool, reach_m: float = 8.0) -> float:
    """Heading of a polyline leaving its start (or its end, backwards)."""
    s = cumulative_length(points)
    if at_start:
        target = points[min(np.searchsorted(s, reach_m), len(points) - 1)]
        d = target - points[0]
    else:
        target = points[max(np.searchsorted(s, s[-1] - reach_m) - 1, 0)]
        d = target - points[-1]
    return math.atan2(d[1], d[0])


def _trim(points: np.ndarray, start_m: float, end_m: float) -> np.ndarray:
    s = cumulative_length(points)
    lo, hi = start_m, s[-1] - end_m
    if hi - lo < 8.0:
        raise ValueError(f"road too short after trimming junctions ({hi - lo:.1f} m)")
    inner = (s > lo) & (s < hi)
    xs = np.interp([lo, hi], s, points[:, 0])
    ys = np.interp([lo, hi], s, points[:, 1])
    return np.vstack(([xs[0], ys[0]], points[inner], [xs[1], ys[1]]))


def _convex_hull(points: np.ndarray) -> np.ndarray:
    pts = sorted(set(map(tuple, np.round(points, 3))))
    if len(pts) < 3:
        return np.array(pts)

    def cross(o: tuple, a: tuple, b: tuple) -> float:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list[tuple] = []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    upper: list[tuple] = []
    for p in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    return np.array(lower[:-1] + upper[:-1])


def _curve_speed(points: np.ndarray) -> float:
    if len(points) < 3:
        return 99.0
    h = np.unwrap(np.arctan2(*np.diff(points, axis=0).T[::-1]))
    s = cumulative_length(points)
    mid = (s[1:] + s[:-1]) / 2
    if len(mid) < 2:
        return 99.0
    window = 3.0
    kappa = 0.0
    for i in range(len(mid)):
        j = np.searchsorted(mid, mid[i] + window)
        if j >= len(mid):
            break
        kappa = max(kappa, abs(h[j] - h[i]) / max(mid[j] - mid[i], 1e-6))
    return 99.0 if kappa < 1e-4 else math.sqrt(LATERAL_ACCEL_MPS2 / kappa)


class _Builder:
    def __init__(self, spec: TownSpec) -> None:
        self.spec = spec
        self.rng = np.random.default_rng(spec.seed)
        self.nodes = {n.id: n for n in spec.nodes}
        if len(self.nodes) != len(spec.nodes):
            raise ValueError(f"{spec.name}: duplicate node ids")
        self.pos = {n.id: np.array([n.x, n.y], float) for n in spec.nodes}
        self.lanes: list[Lane] = []
        self.roads: list[Road] = []
        self.geoms: list[_RoadGeom] = []
        self.junctions: list[Junction] = []
        self.signals: list[SignalGroup] = []
        self.stops: list[StopSign] = []
        self.crosswalks: list[Crosswalk] = []
        self.sidewalks: list[np.ndarray] = []
        self.walk: list[np.ndarray] = []
        self.buildings: list[np.ndarray] = []
        self.parking: list[tuple[float, float, float]] = []
        self.incident: dict[str, list[_RoadGeom]] = {n: [] for n in self.nodes}
        self.radius: dict[str, float] = {}
        self.junction_of_node: dict[str, int] = {}

    # -- roads ---------------------------------------------------------------
    def layout_roads(self) -> None:
        for i, rs in enumerate(self.spec.roads):
            for node in (rs.a, rs.b):
                if node not in self.nodes:
                    raise ValueError(
                        f"{self.spec.name}: road {rs.a}-{rs.b} "
                        f"names unknown node {node}"
                    )
            control = np.vstack(
                (
                    self.pos[rs.a],
                    *[np.array(p, float) for p in rs.shape],
                    self.pos[rs.b],
                )
            )
            full = catmull_rom(control, 1.0)
            park = PARKING_M if rs.parking else 0.0
            g = _RoadGeom(
                rs,
                i,
                full,
                hw_right=rs.median_m / 2
                + rs.lanes_fwd * rs.lane_width_m
                + (park if rs.lanes_fwd else 0),
                hw_left=rs.median_m / 2
                + rs.lanes_bwd * rs.lane_width_m
                + (park if rs.lanes_bwd else 0),
            )
            if rs.lanes_fwd == 0 or rs.lanes_bwd == 0:  # one-way lanes sit centred
                g.hw_right = g.hw_left = (
                    rs.lanes_fwd + rs.lanes_bwd
                ) * rs.lane_width_m / 2 + park
            self.geoms.append(g)
            self.incident[rs.a].append(g)
            self.incident[rs.b].append(g)

    def _leave_angle(self, g: _RoadGeom, node: str) -> float:
        return _direction_from(g.full, at_start=(g.spec.a == node))

    def junction_radii(self) -> None:
        for node, roads in self.incident.items():
            spec = self.nodes[node]
            if len(roads) < 2:
                self.radius[node] = 0.0
                continue
            if spec.radius_m is not None:
                self.radius[node] = spec.radius_m
                continue
            angles = [self._leave_angle(g, node) for g in roads]
            hw = [max(g.hw_left, g.hw_right) for g in roads]
            outer = [_outer_lane_offset(g.spec) for g in roads]
            r = 4.0
            for i in range(len(roads)):
                for j in range(len(roads)):
                    if i == j:
                        continue
                    alpha = abs(float(wrap_angle(angles[i] - angles[j])))
                    if alpha > math.radians(150):
                        continue
                    d = (hw[j] + hw[i] * math.cos(alpha)) / max(math.sin(alpha), 0.2)
                    r = max(r, d + KERB_RADIUS_M)
                    # the right turn round this corner joins two outer lanes
                    # offset towards it; a circle tangent to both has radius
                    # r tan(alpha / 2) - offset
                    offset = max(outer[i], outer[j])
                    r = max(r, (MIN_TURN_RADIUS_M + offset) / math.tan(alpha / 2))
            self.radius[node] = min(r, 45.0)

    def make_lanes(self) -> None:
        for g in self.geoms:
            rs = g.spec
            ra = self.radius[rs.a]
            rb = self.radius[rs.b]
            g.s_trim = (ra, rb)
            g.centre = _trim(g.full, ra, rb)
            fwd, bwd = [], []
            park = PARKING_M if rs.parking else 0.0
            one_way = rs.lanes_fwd == 0 or rs.lanes_bwd == 0
            for direction, count, out in (
                (1, rs.lanes_fwd, fwd),
                (-1, rs.lanes_bwd, bwd),
            ):
                base = g.centre if direction == 1 else g.centre[::-1]
                for k in range(count):
                    if one_way:
                        offset = -((count - 1) / 2 - k) * rs.lane_width_m
                    else:
                        offset = -(
                            rs.median_m / 2 + (count - k - 0.5) * rs.lane_width_m
                        )
                    pts = (
                        offset_polyline(base, offset)
                        if abs(offset) > 1e-9
                        else base.copy()
                    )
                    lane = Lane(
                        id=len(self.lanes),
                        road_id=g.id,
                        centre=Polyline(pts),
                        width_m=rs.lane_width_m,
                        speed_limit_mps=rs.speed_limit_mps,
                        from_node=rs.a if direction == 1 else rs.b,
                        to_node=rs.b if direction == 1 else rs.a,
                        index=k,
                    )
                    self.lanes.append(lane)
                    out.append(lane.id)
            self._link_neighbours(
                fwd, bwd, rs.centre_marking, rs.parking or rs.kind != "urban"
            )
            half = max(g.hw_left, g.hw_right)
            self.roads.append(
                Road(
                    g.id,
                    rs.a,
                    rs.b,
                    Polyline(g.centre),
                    fwd,
                    bwd,
                    rs.kind,
                    half,
                    rs.sidewalk,
                    rs.parking,
                )
            )
            if rs.parking:
                self._parking_spots(g, park)

    def _link_neighbours(
        self, fwd: list[int], bwd: list[int], centre: LaneMarking, soft_edge: bool
    ) -> None:
        edge = LaneMarking.SOLID if soft_edge else LaneMarking.KERB
        for group, other in ((fwd, bwd), (bwd, fwd)):
            for k, lid in enumerate(group):
                lane = self.lanes[lid]
                if k > 0:
                    lane.right_id, lane.right_same_direction = group[k - 1], True
                    lane.right_marking = LaneMarking.DASHED
                else:
                    lane.right_marking = edge
                if k < len(group) - 1:
                    lane.left_id, lane.left_same_direction = group[k + 1], True
                    lane.left_marking = LaneMarking.DASHED
                elif other:
                    lane.left_id, lane.left_same_direction = other[-1], False
                    lane.left_marking = centre
                else:
                    lane.left_marking = edge

    def _parking_spots(self, g: _RoadGeom, park: float) -> None:
        rs = g.spec
        assert g.centre is not None
        for direction, count in ((1, rs.lanes_fwd), (-1, rs.lanes_bwd)):
            if count == 0:
                continue
            base = g.centre if direction == 1 else g.centre[::-1]
            if rs.lanes_fwd == 0 or rs.lanes_bwd == 0:
                offset = -(count * rs.lane_width_m / 2 + park / 2)
            else:
                offset = -(rs.median_m / 2 + count * rs.lane_width_m + park / 2)
            line = Polyline(offset_polyline(base, offset))
            for s in np.arange(8.0, line.length - 8.0, 6.5):
                x, y = line.position(s)
                self.parking.append((float(x), float(y), float(line.heading_at(s))))

    # -- junctions -------------------------------------------------------------
    def make_junctions(self) -> None:
        for node, roads in self.incident.items():
            if len(roads) < 2:
                continue
            self._junction(node, roads)

    def _junction(self, node: str, roads: list[_RoadGeom]) -> None:
        spec = self.nodes[node]
        jid = len(self.junctions)
        incoming: list[tuple[Road, list[int], str]] = []
        outgoing: list[tuple[Road, list[int], str]] = []
        for g in roads:
            road = self.roads[g.id]
            other = road.b if road.a == node else road.a
            inc = road.forward if road.b == node else road.backward
            out = road.backward if road.b == node else road.forward
            if inc:
                incoming.append((road, inc, other))
            if out:
                outgoing.append((road, out, other))
        connectors: list[int] = []
        for in_road, in_lanes, in_from in incoming:
            end = self.lanes[in_lanes[0]]
            h_in = end.heading_at(end.length)
            options = []
            for out_road, out_lanes, out_to in outgoing:
                if out_road.id == in_road.id:
                    continue
                start = self.lanes[out_lanes[0]]
                angle = float(wrap_angle(start.heading_at(0.0) - h_in))
                if abs(angle) > math.radians(165):
                    continue
                options.append((angle, out_road, out_lanes, out_to))
            if not options:
                continue
            straight = min(options, key=lambda o: abs(o[0]))
            for angle, out_road, out_lanes, out_to in options:
                if (in_from, out_to) in spec.lane_maps:
                    pairs = list(spec.lane_maps[(in_from, out_to)])  # () forbids it
                    turn = (
                        TurnKind.STRAIGHT
                        if abs(angle) < math.radians(40)
                        else (TurnKind.LEFT if angle > 0 else TurnKind.RIGHT)
                    )
                else:
                    n, m = len(in_lanes), len(out_lanes)
                    if (angle, out_road) == (straight[0], straight[1]) and abs(
                        angle
                    ) < math.radians(40):
                        turn = TurnKind.STRAIGHT
                        pairs = [(k, min(k, m - 1)) for k in range(n)]
                    elif angle < 0:
                        turn = TurnKind.RIGHT
                        pairs = [(0, 0)]
                    else:
                        turn = TurnKind.LEFT
                        pairs = [(n - 1, m - 1)]
                    if len(options) == 1:
                        pairs = [(k, min(k, m - 1)) for k in range(n)]
                for i_in, i_out in pairs:
                    connectors.append(
                        self._connector(
                            jid, in_lanes[i_in], out_lanes[i_out], turn, node
                        )
                    )
        pts = [self.lanes[c].centre.points for c in connectors]
        corners = []
        for g in roads:
            assert g.centre is not None
            at_start = g.spec.a == node
            p = g.centre[0] if at_start else g.centre[-1]
            h = _direction_from(g.centre, at_start)
            n = np.array([-math.sin(h), math.cos(h)])
            half = max(g.hw_left, g.hw_right)
            corners += [p + n * half, p - n * half]
        hull = (
            _convex_hull(np.vstack([*pts, np.array(corners)]))
            if pts
            else np.array(corners)
        )
        major = tuple(
            g.id
            for g in roads
            if (g.spec.b if g.spec.a == node else g.spec.a) in spec.major
        )
        junction = Junction(
            jid,
            node,
            spec.control,
            self.pos[node].copy(),
            hull,
            connectors,
            major_roads=major,
        )
        junction.conflicts = self._conflicts(connectors)
        self.junctions.append(junction)
        self.junction_of_node[node] = jid

    def _connector(self, jid: int, a: int, b: int, turn: TurnKind, node: str) -> int:
        la, lb = self.lanes[a], self.lanes[b]
        p0 = la.centre.points[-1]
        p3 = lb.centre.points[0]
        h0 = la.heading_at(la.length)
        h3 = lb.heading_at(0.0)
        dist = float(np.linalg.norm(p3 - p0))
        if turn is TurnKind.STRAIGHT:
            k = 0.35 * dist
        else:
            # handles of a circular arc's cubic fit where the turn is sharper
            # than about 110 degrees (shorter ones cut its apex)
            theta = abs(float(wrap_angle(h3 - h0)))
            arc = 2.0 / 3.0 * math.tan(theta / 4.0) / max(math.sin(theta / 2.0), 0.2)
            k = max(0.42, arc) * dist
        p1 = p0 + k * np.array([math.cos(h0), math.sin(h0)])
        p2 = p3 - k * np.array([math.cos(h3), math.sin(h3)])
        pts = bezier(p0, p1, p2, p3, 0.5)
        lane = Lane(
            id=len(self.lanes),
            road_id=-1,
            centre=Polyline(pts),
            width_m=min(la.width_m, lb.width_m),
            speed_limit_mps=min(la.speed_limit_mps, lb.speed_limit_mps),
            junction_id=jid,
            turn=turn,
            from_node=node,
            to_node=node,
            predecessors=[a],
            successors=[b],
        )
        lane.curve_speed_mps = _curve_speed(pts)
        self.lanes.append(lane)
        la.successors.append(lane.id)
        lb.predecessors.append(lane.id)
        return lane.id

    def _conflicts(self, connectors: list[int]) -> list[Conflict]:
        out: list[Conflict] = []
        samples = {}
        for c in connectors:
            lane = self.lanes[c]
            s = np.arange(0.0, lane.length + 1e-6, 0.5)
            samples[c] = (s, lane.centre.position(s))
        for i, a in enumerate(connectors):
            sa, pa = samples[a]
            for b in connectors[i + 1 :]:
                sb, pb = samples[b]
                d = np.linalg.norm(pa[:, None, :] - pb[None, :, :], axis=-1)
                close = d < CONFLICT_DISTANCE_M
                if not close.any():
                    continue
                ia, ib = np.nonzero(close)
                out.append(
                    Conflict(
                        a,
                        b,
                        float(sa[ia.min()]),
                        float(sa[ia.max()]),
                        float(sb[ib.min()]),
                        float(sb[ib.max()]),
                    )
                )
        return out

    # -- control devices -------------------------------------------------------
    def make_controls(self) -> None:
        green_lo, green_hi = self.spec.green_s
        for junction in self.junctions:
            node = junction.node
            approaches: list[tuple[Road, list[int], float]] = []
            for g in self.incident[node]:
                road = self.roads[g.id]
                inc = road.forward if road.b == node else road.backward
                if inc:
                    end = self.lanes[inc[0]]
                    approaches.append((road, inc, end.heading_at(end.length)))
            has_crosswalk = junction.control in (
                JunctionControl.SIGNAL,
                JunctionControl.ALL_WAY_STOP,
                JunctionControl.MINOR_STOP,
            )
            for road, inc, _ in approaches:
                for lid in inc:
                    lane = self.lanes[lid]
                    back = 5.0 if (has_crosswalk and road.sidewalk) else 1.0
                    lane.stop_s_m = max(lane.length - back, 0.0)
            if junction.control is JunctionControl.SIGNAL:
                self._signals(junction, approaches, green_lo, green_hi)
            elif junction.control in (
                JunctionControl.ALL_WAY_STOP,
                JunctionControl.MINOR_STOP,
            ):
                for road, inc, _ in approaches:
                    if (
                        junction.control is JunctionControl.MINOR_STOP
                        and road.id in junction.major_roads
                    ):
                        continue
                    for lid in inc:
                        self._stop_sign(junction, lid)
            if has_crosswalk:
                for road, _, _ in approaches:
                    if road.sidewalk:
                        self._crosswalk(road, node)

    def _signals(
        self, junction: Junction, approaches: list, green_lo: float, green_hi: float
    ) -> None:
        phases: list[list[int]] = []
        used: set[int] = set()
        for i, (_, _, hi) in enumerate(approaches):
            if i in used:
                continue
            phase = [i]
            used.add(i)
            for j, (_, _, hj) in enumerate(approaches):
                if j not in used and abs(
                    float(wrap_angle(hi - hj - math.pi))
                ) < math.radians(35):
                    phase.append(j)
                    used.add(j)
            phases.append(phase)
        greens = [float(self.rng.uniform(green_lo, green_hi)) for _ in phases]
        cycle = sum(g + YELLOW_S + ALL_RED_S for g in greens)
        offset = float(self.rng.uniform(0.0, cycle))
        start = offset
        for phase, green in zip(phases, greens, strict=True):
            for i in phase:
                _, inc, heading = approaches[i]
                lines, lamps = [], []
                for lid in inc:
                    lines.append(self._stop_line(lid))
                right = self.lanes[inc[0]]
                s = right.stop_s_m or right.length
                p = right.position(s)
                n_right = np.array([math.sin(heading), -math.cos(heading)])
                lamp = p + n_right * (right.width_m / 2 + 1.2)
                lamps.append([lamp[0], lamp[1], heading + math.pi])
                left = self.lanes[inc[-1]]
                if len(inc) > 1 or left.left_id < 0:
                    lp = left.position(s) - n_right * (left.width_m / 2 + 0.6)
                    lamps.append([lp[0], lp[1], heading + math.pi])
                self.signals.append(
                    SignalGroup(
                        id=len(self.signals),
                        junction_id=junction.id,
                        lane_ids=list(inc),
                        stop_lines=np.array(lines),
                        lamps=np.array(lamps),
                        cycle_s=cycle,
                        green_start_s=start % cycle,
                        green_s=green,
                        yellow_s=YELLOW_S,
                    )
                )
            start += green + YELLOW_S + ALL_RED_S

    def _stop_line(self, lid: int) -> np.ndarray:
        lane = self.lanes[lid]
        s = lane.stop_s_m if lane.stop_s_m is not None else lane.length
        p = lane.position(s)
        h = lane.heading_at(s)
        n = np.array([-math.sin(h), math.cos(h)]) * lane.width_m / 2
        return np.array([p + n, p - n])

    def _stop_sign(self, junction: Junction, lid: int) -> None:
        lane = self.lanes[lid]
        line = self._stop_line(lid)
        s = lane.stop_s_m or lane.length
        h = lane.heading_at(s)
        p = lane.position(s)
        n_right = np.array([math.sin(h), -math.cos(h)])
        sign = p + n_right * (lane.width_m / 2 + 1.2)
        fwd = np.array([math.cos(h), math.sin(h)])
        back = p - fwd * 4.0
        half = n_right * lane.width_m / 2
        trigger = np.array([back - half, p - half, p + half, back + half])
        self.stops.append(
            StopSign(
                len(self.stops),
                lid,
                junction.id,
                line,
                np.array([*sign, h + math.pi]),
                trigger,
            )
        )

    def _crosswalk(self, road: Road, node: str) -> None:
        pts = road.centre.points
        at_end = road.b == node
        line = Polyline(pts if at_end else pts[::-1])
        s_mid = line.length - 2.5
        c = line.position(s_mid)
        h = float(line.heading_at(s_mid))
        fwd = np.array([math.cos(h), math.sin(h)])
        n = np.array([-math.sin(h), math.cos(h)])
        half = road.half_width_m
        poly = np.array(
            [
                c - fwd * 1.5 + n * half,
                c - fwd * 1.5 - n * half,
                c + fwd * 1.5 - n * half,
                c + fwd * 1.5 + n * half,
            ]
        )
        ends = np.array(
            [c + n * (half + SIDEWALK_M / 2), c - n * (half + SIDEWALK_M / 2)]
        )
        self.crosswalks.append(
            Crosswalk(
                len(self.crosswalks), road.id, poly, ends, road.forward + road.backward
            )
        )

    # -- surroundings ------------------------------------------------------------
    def make_sidewalks(self) -> None:
        for g in self.geoms:
            road = self.roads[g.id]
            if not road.sidewalk:
                continue
            assert g.centre is not None
            for side in (1, -1):
                hw = g.hw_left if side == 1 else g.hw_right
                inner = offset_polyline(g.centre, side * hw)
                outer = offset_polyline(g.centre, side * (hw + SIDEWALK_M))
                self.sidewalks.append(np.vstack((inner, outer[::-1])))
                self.walk.append(
                    offset_polyline(g.centre, side * (hw + SIDEWALK_M / 2))
                )
        for junction in self.junctions:
            self._corner_paths(junction)
        for cw in self.crosswalks:
            self.walk.append(np.vstack((cw.ends[0], cw.ends[1])))

    def _corner_paths(self, junction: Junction) -> None:
        node = junction.node
        ends = []
        for g in self.incident[node]:
            if not g.spec.sidewalk:
                continue
            assert g.centre is not None
            at_start = g.spec.a == node
            angle = _direction_from(g.centre, at_start)
            for side in (1, -1):
                hw = g.hw_left if side == 1 else g.hw_right
                path = offset_polyline(g.centre, side * (hw + SIDEWALK_M / 2))
                p = path[0] if at_start else path[-1]
                # the side as seen looking out of the junction along this road
                out_side = side if at_start else -side
                ends.append((angle, out_side, p))
        ends.sort(key=lambda e: e[0])
        for angle, side, p in ends:
            if side != -1:
                continue
            # looking out along this road, its right kerb meets the left kerb
            # of the next road clockwise
            others = [e for e in ends if abs(float(wrap_angle(e[0] - angle))) > 0.1]
            if not others:
                continue
            nearest = min(others, key=lambda e: (angle - e[0]) % (2 * math.pi))
            for a2, s2, q in others:
                if s2 == 1 and abs(float(wrap_angle(a2 - nearest[0]))) < 0.1:
                    self._corner(p, angle, q, a2, junction.centre)

    def _corner(
        self, p: np.ndarray, a_p: float, q: np.ndarray, a_q: float, centre: np.ndarray
    ) -> None:
        """Join two kerbs of neighbouring roads with a walking path.

        Round the outside of a bend (the corner spans more than half a turn)
        the straight chord would cut across the carriageway, so the path
        follows both kerb lines to where they meet instead.
        """
        sweep = (a_p - a_q) % (2 * math.pi)
        points = [p, q]
        if sweep > math.pi + 0.2:
            d_p = -np.array([math.cos(a_p), math.sin(a_p)])
            d_q = -np.array([math.cos(a_q), math.sin(a_q)])
            m = np.column_stack((d_p, -d_q))
            if abs(np.linalg.det(m)) > 1e-6:
                t, _ = np.linalg.solve(m, q - p)
                points = [p, p + t * d_p, q]
        for a, b in itertools.pairwise(points):
            self.sidewalks.append(self._corner_patch(a, b, centre))
        self.walk.append(np.vstack(points))

    @staticmethod
    def _corner_patch(p: np.ndarray, q: np.ndarray, centre: np.ndarray) -> np.ndarray:
        d = q - p
        n = np.array([-d[1], d[0]]) / max(np.linalg.norm(d), 1e-6)
        if np.dot(n, centre - p) > 0:
            n = -n
        h = SIDEWALK_M / 2
        return np.array([p + n * h, q + n * h, q - n * h, p - n * h])

    def make_buildings(self) -> None:
        lo, hi = self.spec.building_depth_m
        placed: list[np.ndarray] = []
        for g in self.geoms:
            rs = g.spec
            if not rs.buildings:
                continue
            assert g.centre is not None
            line = Polyline(g.centre)
            for side in (1, -1):
                hw = (g.hw_left if side == 1 else g.hw_right) + (
                    SIDEWALK_M if rs.sidewalk else 1.5
                )
                s = float(self.rng.uniform(2.0, 10.0))
                while s < line.length - 6.0:
                    width = float(self.rng.uniform(12.0, 30.0))
                    depth = float(self.rng.uniform(lo, hi))
                    setback = float(self.rng.uniform(1.5, 5.0))
                    if self.rng.random() < self.spec.building_density:
                        mid = min(s + width / 2, line.length - 3.0)
                        c = line.position(mid)
                        h = float(line.heading_at(mid))
                        fwd = np.array([math.cos(h), math.sin(h)])
                        n = np.array([-math.sin(h), math.cos(h)]) * side
                        near = c + n * (hw + setback)
                        far = near + n * depth
                        w = min(width, 2 * (line.length - mid)) / 2
                        poly = np.array(
                            [
                                near - fwd * w,
                                near + fwd * w,
                                far + fwd * w,
                                far - fwd * w,
                            ]
                        )
                        if self._building_fits(poly, placed):
                            e1, e2 = poly[1] - poly[0], poly[2] - poly[1]
                            if e1[0] * e2[1] - e1[1] * e2[0] < 0:
                                poly = poly[::-1]
                            placed.append(poly)
                    s += width + float(self.rng.uniform(3.0, 9.0))
        self.buildings = placed

    def _building_fits(self, poly: np.ndarray, placed: list[np.ndarray]) -> bool:
        samples = [
            poly[i] * (1 - t) + poly[(i + 1) % 4] * t
            for i in range(4)
            for t in (0.0, 0.25, 0.5, 0.75)
        ]
        samples.append(poly.mean(axis=0))
        pts = np.array(samples)
        for p in pts:
            for lane_id, _s, _off, dist in self._index.nearby(p[0], p[1], 12.0):
                lane = self.lanes[lane_id]
                road_id = lane.road_id
                clearance = lane.width_m / 2 + 1.0
                if road_id >= 0:
                    g = self.geoms[road_id]
                    clearance += (PARKING_M if g.spec.parking else 0.0) + (
                        SIDEWALK_M if g.spec.sidewalk else 0.5
                    )
                if dist < clearance:
                    return False
        for junction in self.junctions:
            if (
                np.linalg.norm(poly.mean(axis=0) - junction.centre) < 60
                and point_in_polygon(pts, junction.polygon).any()
            ):
                return False
        centre = poly.mean(axis=0)
        for other in placed:
            if np.linalg.norm(other.mean(axis=0) - centre) > 45:
                continue
            if (
                point_in_polygon(pts, other).any()
                or point_in_polygon(other, poly).any()
            ):
                return False
        return True

    def build(self) -> Town:
        from services.driving.road import LaneIndex

        self.layout_roads()
        self.junction_radii()
        self.make_lanes()
        self.make_junctions()
        self.make_controls()
        for lane in self.lanes:
            if not lane.is_connector:
                lane.curve_speed_mps = _curve_speed(lane.centre.points)
        self.make_sidewalks()
        self._index = LaneIndex(self.lanes)
        self.make_buildings()
        return Town(
            name=self.spec.name,
            seed=self.spec.seed,
            nodes=self.pos,
            lanes=self.lanes,
            roads=self.roads,
            junctions=self.junctions,
            signal_groups=self.signals,
            stop_signs=self.stops,
            crosswalks=self.crosswalks,
            sidewalks=self.sidewalks,
            buildings=self.buildings,
            walk_paths=self.walk,
            parking_spots=self.parking,
        )


def build_town(spec: TownSpec) -> Town:
    """Build a town from its spec (deterministic)."""
    return _Builder(spec).build()
