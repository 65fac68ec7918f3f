"""NPC vehicles: lane following, IDM, MOBIL lane changes, right of way.

State lives in flat numpy arrays (one slot per vehicle) and every tick is
computed for all vehicles at once, except two small per-vehicle decisions
that only a handful of cars face at any moment: whether a car about to
enter a junction may go, and whether a car on a multi-lane road changes
lane (once per second each).

Right of way (instead of highway-env's pairwise prediction, which crashes
at its intersections, ``research/sim.md`` §0): a car may enter a junction
only if its signal allows, it has stopped at its stop sign, its exit has
room, and no car (or the ego) that is inside, granted, or has priority
will be in one of its connector's conflict zones while it passes.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from schemas.sim import ActorKind, JunctionControl, SignalState, TurnKind
from services.driving.corridor import SAMPLE_Q_M, Footprints, footprints, path_hits
from services.driving.geometry import wrap_angle
from services.driving.kinematics import (
    bicycle_step,
    idm_accel,
    pure_pursuit_steer,
    time_to_cover,
)
from services.driving.lane_table import LaneTable
from services.driving.road import Town

__all__ = [
    "FLAG_GRANTED",
    "FLAG_HAZARD",
    "FLAG_RUNS_RED",
    "FLAG_STATIC",
    "Occupant",
    "Traffic",
    "VehicleMode",
]

FLAG_STATIC = 1
"""Parked, broken down or otherwise not going to move."""
FLAG_HAZARD = 2
"""Hazard lights on (broken down, double parked)."""
FLAG_RUNS_RED = 4
"""Ignores signals and right of way (scenario 7)."""
FLAG_GRANTED = 8
"""Holds permission to enter the next junction."""
FLAG_NO_LANE_CHANGE = 16

PATH_DEPTH = 5
"""Upcoming lanes kept per vehicle."""
APPROACH_MARGIN_M = 12.0
"""Distance before the stop line (beyond braking) at which a car asks to enter."""
WINDOW_MARGIN_S = 1.5
"""Separation kept between two cars' passages through one conflict zone."""
PRIORITY_HORIZON_S = 6.0
"""A car with priority arriving within this time makes others wait."""
STOP_SIGN_WAIT_S = 1.0
"""How long a car stands at a stop line before it may go."""
STUCK_RESPAWN_S = 40.0
"""A background car standing still this long (not at a signal) is respawned."""
JUNCTION_STUCK_RESPAWN_S = 20.0
LANE_CHANGE_AFTER_JUNCTION_M = 25.0
"""No lane change this close to the start of a lane (cars leave the junction)."""
STATIC_WAIT_RESPAWN_S = 6.0
"""A background car standing this long behind a static obstacle leaves."""


class VehicleMode:
    """What drives a slot."""

    FREE = 0
    DRIVE = 1
    PARKED = 2


@dataclass(slots=True)
class Occupant:
    """An actor on a lane, as right-of-way checks see it."""

    key: int
    """Traffic slot, or -1 for the ego."""
    s: float
    v: float
    length: float
    priority: bool = False
    """For the ego: whether it claims right of way (it is moving)."""
    next_lane: int = -1
    """The connector the actor will take next, -1 when unknown."""


class Traffic:
    """Every NPC vehicle of a world."""

    def __init__(
        self,
        town: Town,
        table: LaneTable,
        rng: np.random.Generator,
        next_id: Callable[[], int],
        capacity: int = 256,
    ) -> None:
        self.town = town
        self.next_id = next_id
        self.ego_xy = np.zeros(2)
        """Where the ego is (respawns keep away from it)."""
        self.ego_id = 1
        """Actor id of the ego."""
        self.ego_yaw = 0.0
        self.extra_xy = np.zeros((0, 2))
        """Other occupied points (pedestrians, props) respawns avoid."""
        self.table = table
        self.rng = rng
        n = capacity
        self.mode = np.zeros(n, dtype=np.int8)
        self.aid = np.full(n, -1, dtype=np.int64)
        self.kind = np.full(n, int(ActorKind.VEHICLE), dtype=np.uint8)
        self.x = np.zeros(n)
        self.y = np.zeros(n)
        self.yaw = np.zeros(n)
        self.v = np.zeros(n)
        self.length = np.full(n, 4.6)
        self.width = np.full(n, 1.9)
        self.wheelbase = np.full(n, 2.8)
        self.lane = np.zeros(n, dtype=np.int64)
        self.s = np.zeros(n)
        self.path = np.full((n, PATH_DEPTH), -1, dtype=np.int64)
        self.v_factor = np.ones(n)
        self.headway = np.full(n, 1.5)
        self.jam = np.full(n, 2.0)
        self.a_max = np.full(n, 2.5)
        self.b_comf = np.full(n, 3.0)
        self.flags = np.zeros(n, dtype=np.int64)
        self.speed_override = np.full(n, np.nan)
        self.accel_override = np.full(n, np.nan)
        self.lane_offset = np.zeros(n)
        self.stopped_at = np.full(n, np.nan)
        self.still_s = np.zeros(n)
        self.lc_timer = np.zeros(n)
        self.colour = np.zeros((n, 3), dtype=np.float32)
        self.background = np.zeros(n, dtype=bool)
        self.accel = np.zeros(n)
        self.blocked_lanes: set[int] = set()
        """Lanes with a static obstacle in them (routes avoid them)."""
        self.static_ids: set[int] = set()
        """Actor ids of static obstacles (parked, broken down, props)."""
        self.blocker = np.full(n, -1, dtype=np.int64)
        self.denial: dict[int, str] = {}
        """Why each car was last refused entry to a junction (diagnostics)."""
        self.lateral = np.zeros(n)
        """Offset of each car from its lane centre, left positive [m]."""
        self.static_wait_s = np.zeros(n)
        self.respawns = 0
        self._tick = 0

    # -- slots ---------------------------------------------------------------
    @property
    def active(self) -> np.ndarray:
        return self.mode != VehicleMode.FREE

    def _free_slot(self) -> int:
        free = np.flatnonzero(self.mode == VehicleMode.FREE)
        if len(free) == 0:
            raise RuntimeError("traffic capacity exhausted")
        return int(free[0])

    def add(
        self,
        aid: int,
        lane: int,
        s: float,
        *,
        v: float = 0.0,
        length: float = 4.6,
        width: float = 1.9,
        kind: ActorKind = ActorKind.VEHICLE,
        mode: int = VehicleMode.DRIVE,
        flags: int = 0,
        lateral_m: float = 0.0,
        background: bool = False,
        pose: tuple[float, float, float] | None = None,
    ) -> int:
        """Place a vehicle on ``lane`` at ``s`` (or at an explicit pose)."""
        i = self._free_slot()
        self.mode[i] = mode
        self.aid[i] = aid
        self.kind[i] = int(kind)
        self.lane[i] = lane
        self.s[i] = s
        if pose is None:
            p, h = self.table.pose_offset(
                np.array([lane]), np.array([s]), np.array([lateral_m])
            )
            self.x[i], self.y[i], self.yaw[i] = p[0, 0], p[0, 1], h[0]
        else:
            self.x[i], self.y[i], self.yaw[i] = pose
        self.v[i] = v
        self.length[i] = length
        self.width[i] = width
        self.wheelbase[i] = max(length * 0.6, 1.0)
        self.flags[i] = flags
        self.lane_offset[i] = lateral_m
        self.lateral[i] = lateral_m
        self.speed_override[i] = np.nan
        self.accel_override[i] = np.nan
        self.stopped_at[i] = np.nan
        self.still_s[i] = 0.0
        self.lc_timer[i] = float(self.rng.uniform(0.0, 1.0))
        self.background[i] = background
        self.v_factor[i] = float(self.rng.uniform(0.85, 1.05))
        self.headway[i] = float(self.rng.uniform(1.2, 1.8))
        self.jam[i] = float(self.rng.uniform(1.8, 2.6))
        self.a_max[i] = float(self.rng.uniform(2.0, 3.0))
        self.colour[i] = self._random_colour()
        self.path[i] = -1
        self._extend_path(i)
        return i

    def _random_colour(self) -> np.ndarray:
        # muted body colours, never the saturated lamp colours
        base = self.rng.choice(
            np.array(
                [
                    [0.15, 0.15, 0.17],
                    [0.8, 0.8, 0.82],
                    [0.45, 0.47, 0.5],
                    [0.2, 0.25, 0.45],
                    [0.5, 0.35, 0.25],
                    [0.25, 0.4, 0.35],
                    [0.6, 0.6, 0.4],
                    [0.35, 0.2, 0.4],
                ]
            )
        )
        return np.clip(base + self.rng.normal(0, 0.03, 3), 0, 1).astype(np.float32)

    def remove(self, i: int) -> None:
        self.mode[i] = VehicleMode.FREE
        self.aid[i] = -1
        self.path[i] = -1

    def set_route(self, i: int, lanes: list[int]) -> None:
        """Make vehicle ``i`` take ``lanes`` next (the first must follow its lane)."""
        self.path[i] = -1
        self.path[i, : len(lanes)] = lanes
        self._extend_path(i)

    def _open(self, lane: int) -> bool:
        """Not blocked by a static obstacle (for a connector: nor its exit)."""
        if lane in self.blocked_lanes:
            return False
        succ = self.town.lanes[lane].successors
        return not (
            self.town.lanes[lane].is_connector
            and succ
            and succ[0] in self.blocked_lanes
        )

    def _extend_path(self, i: int) -> None:
        path = [int(p) for p in self.path[i] if p >= 0]
        last = path[-1] if path else int(self.lane[i])
        while len(path) < PATH_DEPTH:
            succ = self.town.lanes[last].successors
            if not succ:
                break
            open_succ = [x for x in succ if self._open(x)] or succ
            last = int(open_succ[int(self.rng.integers(0, len(open_succ)))])
            path.append(last)
        self.path[i] = -1
        self.path[i, : len(path)] = path

    # -- geometry along paths ------------------------------------------------
    def along(self, idx: np.ndarray, dist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Lane and s at distance ``dist`` (n, K) ahead along each vehicle's path."""
        seq = np.column_stack((self.lane[idx], self.path[idx]))  # (n, 1+D)
        valid = seq >= 0
        lens = np.where(valid, self.table.length[np.maximum(seq, 0)], 0.0)
        lens[:, 0] -= self.s[idx]
        lens = np.maximum(lens, 0.0)
        cum = np.cumsum(lens, axis=1)  # end of each lane, relative to now
        last_valid = valid.sum(axis=1) - 1
        seg = (dist[:, :, None] >= cum[:, None, :]).sum(axis=2)
        seg = np.minimum(seg, last_valid[:, None])
        rows = np.arange(len(idx))[:, None]
        start = np.where(seg > 0, cum[rows, np.maximum(seg - 1, 0)], 0.0)
        s_on = dist - start + np.where(seg == 0, self.s[idx][:, None], 0.0)
        lane = seq[rows, seg]
        s_on = np.minimum(s_on, self.table.length[lane])
        return lane, s_on

    def predicted(
        self, drive: np.ndarray, horizons_s: tuple[float, ...] = (1.0, 2.0)
    ) -> Footprints:
        """Where moving cars in or near a junction will be after ``horizons_s``.

        Elsewhere cars follow each other in lanes, which the present
        footprints already cover; predictions matter where paths cross.
        """
        lane = self.lane[drive]
        nxt = self.path[drive, 0]
        near_junction = self.table.is_connector[lane] | (
            self.table.is_connector[np.maximum(nxt, 0)]
            & (nxt >= 0)
            & (self.table.length[lane] - self.s[drive] < 35.0)
        )
        moving = drive[(self.v[drive] > 1.0) & near_junction]
        if len(moving) == 0:
            return footprints(np.zeros(0, np.int64), *(np.zeros(0),) * 6)
        h = np.array(horizons_s)
        lane, s = self.along(moving, self.v[moving][:, None] * h[None, :])  # (m, H)
        p, yaw = self.table.pose(lane.reshape(-1), s.reshape(-1))
        rep = lambda a: np.repeat(a, len(h))  # noqa: E731 - row-major (vehicle, horizon)
        f = footprints(
            rep(self.aid[moving]),
            p[:, 0],
            p[:, 1],
            yaw,
            rep(self.v[moving]),
            rep(self.length[moving]),
            rep(self.width[moving]),
        )
        per = np.maximum(
            1,
            np.ceil(
                rep(self.length[moving]) / np.maximum(rep(self.width[moving]), 0.1)
            ),
        ).astype(int)
        f.time_s = np.repeat(np.tile(h, len(moving)), per)
        return f

    # -- junction permission -------------------------------------------------
    def _deny(self, i: int, reason: str) -> bool:
        self.denial[i] = reason
        return False

    def _may_enter(
        self,
        i: int,
        conn_id: int,
        stop_dist: float,
        t: float,
        occupancy: dict[int, list[Occupant]],
        signal_states: np.ndarray,
    ) -> bool:
        town = self.town
        conn = town.lanes[conn_id]
        junction = town.junctions[conn.junction_id]
        lane_id = int(self.lane[i])
        runs_red = bool(self.flags[i] & FLAG_RUNS_RED)
        v = float(self.v[i])
        if runs_red:
            return True
        # red lights and unserved stop signs were settled by _junction_gates
        group = town.signal_of_lane.get(lane_id)
        if (
            group is not None
            and signal_states[group] == SignalState.YELLOW
            and stop_dist > max(2.0, v * 1.0)
        ):
            return self._deny(i, "yellow light")
        # room at the exit and no queue inside
        exit_lane = conn.successors[0]
        for occ in occupancy.get(exit_lane, ()):
            if occ.s - occ.length / 2 < self.length[i] + 4.0 and occ.v < 2.0:
                return self._deny(i, f"exit blocked by {occ.key}")
        for occ in occupancy.get(conn_id, ()):
            if occ.v < 1.0:
                return self._deny(i, f"queue in the junction ({occ.key})")
        my_road = town.lanes[lane_id].road_id
        minor = junction.control in (
            JunctionControl.MINOR_STOP,
            JunctionControl.PRIORITY,
            JunctionControl.MERGE,
        ) and (bool(junction.major_roads) and my_road not in junction.major_roads)
        to_conn = stop_dist + (
            town.lanes[lane_id].length
            - (town.lanes[lane_id].stop_s_m or town.lanes[lane_id].length)
        )
        v_conn = min(conn.curve_speed_mps, conn.speed_limit_mps) * 0.9
        half = float(self.length[i]) / 2
        for conflict in junction.conflicts_of(conn_id):
            other = conflict.other(conn_id)
            a0, a1 = conflict.interval(conn_id)
            b0, b1 = conflict.interval(other)
            t_in = time_to_cover(to_conn + a0 - half - 1.0, v, v_conn)
            t_out = time_to_cover(to_conn + a1 + half + 1.0, v, v_conn)
            for occ in occupancy.get(other, ()):
                if occ.key == i:
                    continue
                if occ.s - occ.length / 2 > b1 + 0.5:
                    continue  # already past the zone
                if occ.s + occ.length / 2 > b0 - 1.0:
                    return self._deny(i, f"{occ.key} inside conflict zone on {other}")
                v_other = min(
                    town.lanes[other].curve_speed_mps, town.lanes[other].speed_limit_mps
                )
                t_other = time_to_cover(b0 - occ.s - occ.length / 2, occ.v, v_other)
                if t_other < t_out + WINDOW_MARGIN_S:
                    return self._deny(i, f"{occ.key} about to cross on {other}")
            for pred in town.lanes[other].predecessors:
                for occ in occupancy.get(pred, ()):
                    if occ.key == i:
                        continue
                    if occ.next_lane != other:
                        continue
                    if occ.key >= 0:
                        granted = bool(self.flags[occ.key] & FLAG_GRANTED)
                        priority = granted or self._has_priority(
                            occ.key, i, junction, other, conn, signal_states, minor
                        )
                    else:
                        priority = occ.priority
                    if not priority:
                        continue
                    # cars pull away from a standstill: time them accelerating
                    remaining = town.lanes[pred].length - occ.s - occ.length / 2
                    v_other = min(
                        town.lanes[other].curve_speed_mps,
                        town.lanes[other].speed_limit_mps,
                    )
                    t_other_in = time_to_cover(remaining + b0, occ.v, v_other)
                    t_other_out = time_to_cover(
                        remaining + b1 + occ.length, occ.v, v_other
                    )
                    if t_other_in > PRIORITY_HORIZON_S and not (
                        occ.key >= 0 and self.flags[occ.key] & FLAG_GRANTED
                    ):
                        continue
                    if (
                        t_other_in < t_out + WINDOW_MARGIN_S
                        and t_in < t_other_out + WINDOW_MARGIN_S
                    ):
                        return self._deny(i, f"{occ.key} has right of way on {other}")
        return True

    def _has_priority(
        self,
        j: int,
        i: int,
        junction,
        other_conn: int,
        my_conn,
        signal_states: np.ndarray,
        i_minor: bool,
    ) -> bool:
        """Whether car j (approaching ``other_conn``) goes before car i."""
        town = self.town
        j_lane = int(self.lane[j])
        control = junction.control
        if control is JunctionControl.SIGNAL:
            group = town.signal_of_lane.get(j_lane)
            if group is None or signal_states[group] == SignalState.RED:
                return False
            if signal_states[group] == SignalState.YELLOW:
                # on yellow only a car too close to stop still comes (left turns clear)
                remaining = self.table.stop_s[j_lane] - self.s[j] - self.length[j] / 2
                if remaining > self.v[j] ** 2 / (2 * 4.0) + 1.0:
                    return False
            return (
                my_conn.turn is TurnKind.LEFT
                and town.lanes[other_conn].turn is not TurnKind.LEFT
            )
        if control is JunctionControl.ALL_WAY_STOP:
            tj, ti = self.stopped_at[j], self.stopped_at[i]
            return not math.isnan(tj) and (math.isnan(ti) or tj < ti)
        j_major = town.lanes[j_lane].road_id in junction.major_roads
        return j_major and i_minor

    # -- the tick ------------------------------------------------------------
    def step(
        self,
        dt: float,
        t: float,
        feet: Footprints,
        occupancy: dict[int, list[Occupant]],
        signal_states: np.ndarray,
        ego_xy: np.ndarray,
    ) -> None:
        """Advance every driving vehicle by ``dt``."""
        self._tick += 1
        drive = np.flatnonzero(self.mode == VehicleMode.DRIVE)
        if len(drive) == 0:
            return
        n = len(drive)
        q = SAMPLE_Q_M
        lanes_k, s_k = self.along(drive, np.broadcast_to(q, (n, len(q))))
        pts, heads = self.table.pose(lanes_k, s_k)
        half_w = self.width[drive] / 2 + 0.25
        feet = Footprints.join(feet, self.predicted(drive))
        hits = path_hits(
            np.column_stack((self.x[drive], self.y[drive])),
            self.yaw[drive],
            self.aid[drive],
            pts,
            heads,
            half_w,
            feet,
            q,
            speed=self.v[drive],
        )
        gap = hits.q_m - self.length[drive] / 2
        lead_v = np.maximum(hits.speed_along_mps, 0.0)
        self.blocker[drive] = hits.owner
        # speed target: lane limit, curves ahead, overrides
        caps = self.table.speed_cap[lanes_k] * self.v_factor[drive][:, None]
        reach = np.sqrt(caps**2 + 2.0 * 2.0 * np.maximum(q[None, :] - 4.0, 0.0))
        v0 = np.minimum(
            reach.min(axis=1),
            self.table.speed_cap[self.lane[drive]] * self.v_factor[drive],
        )
        override = ~np.isnan(self.speed_override[drive])
        v0 = np.where(override, np.minimum(v0, self.speed_override[drive]), v0)
        # junction entries
        v = self.v[drive]
        # only cars on a lane that ends at a junction they are about to enter
        nxt = self.path[drive, 0]
        approaching = ~self.table.is_connector[self.lane[drive]] & (nxt >= 0)
        approaching &= self.table.is_connector[np.maximum(nxt, 0)]
        remaining = (
            self.table.stop_s[self.lane[drive]] - self.s[drive] - self.length[drive] / 2
        )
        approaching &= remaining < v * v / (2 * 2.5) + APPROACH_MARGIN_M + 1.0
        # a car queued behind another that stops before the line has nothing to ask yet
        approaching &= gap > remaining - 1.0
        self.flags[drive[~approaching]] &= ~FLAG_GRANTED
        stop_gap = self._junction_gates(
            drive, approaching, remaining, v, t, occupancy, signal_states
        )
        use_stop = stop_gap < gap
        gap = np.where(use_stop, stop_gap, gap)
        lead_v = np.where(use_stop, 0.0, lead_v)
        acc = idm_accel(
            v,
            v0,
            gap,
            v - lead_v,
            self.a_max[drive],
            self.b_comf[drive],
            self.headway[drive],
            np.where(use_stop, 0.3, self.jam[drive]),
        )
        forced = ~np.isnan(self.accel_override[drive])
        acc = np.where(forced, self.accel_override[drive], acc)
        self.accel[drive] = acc
        # steering: pure pursuit on the path (plus a lateral offset)
        ld = np.clip(3.0 + 0.5 * v, 4.0, 12.0)
        la_lane, la_s = self.along(drive, ld[:, None])
        target, _ = self.table.pose_offset(
            la_lane[:, 0], la_s[:, 0], self.lane_offset[drive]
        )
        steer = pure_pursuit_steer(
            self.x[drive],
            self.y[drive],
            self.yaw[drive],
            target,
            self.wheelbase[drive],
            0.6,
        )
        x, y, yaw, v_new = bicycle_step(
            self.x[drive],
            self.y[drive],
            self.yaw[drive],
            v,
            steer,
            acc,
            self.wheelbase[drive],
            dt,
        )
        self.x[drive], self.y[drive], self.yaw[drive], self.v[drive] = x, y, yaw, v_new
        # s follows the body: advance by the distance travelled, then correct
        # it with one projection step onto the lane tangent (no drift)
        self.s[drive] += 0.5 * (v + v_new) * dt
        self._advance_lanes(drive)
        c, h = self.table.pose(self.lane[drive], self.s[drive])
        dx, dy = self.x[drive] - c[:, 0], self.y[drive] - c[:, 1]
        correction = dx * np.cos(h) + dy * np.sin(h)
        self.s[drive] = np.maximum(self.s[drive] + correction, 0.0)
        self.lateral[drive] = -dx * np.sin(h) + dy * np.cos(h)
        self._advance_lanes(drive)
        self._lane_changes(drive, dt, occupancy)
        self._bookkeeping(drive, dt, t, ego_xy)

    def _junction_gates(
        self,
        drive: np.ndarray,
        approaching: np.ndarray,
        remaining: np.ndarray,
        v: np.ndarray,
        t: float,
        occupancy: dict[int, list[Occupant]],
        signal_states: np.ndarray,
    ) -> np.ndarray:
        """Gap to a virtual stop at each car's junction entry (inf: free to go).

        Red lights, unserved stop signs and held grants are decided for all
        cars at once; only cars that may go are checked one by one.
        """
        gap = np.full(len(drive), np.inf)
        lane = self.lane[drive]
        runs_red = (self.flags[drive] & FLAG_RUNS_RED) != 0
        group = self.table.signal_group[lane]
        state = np.where(
            group >= 0,
            signal_states[np.maximum(group, 0)] if len(signal_states) else 0,
            -1,
        )
        red = (state == int(SignalState.RED)) & ~runs_red
        stop_lane = self.table.has_stop_sign[lane]
        arrived = (
            stop_lane
            & np.isnan(self.stopped_at[drive])
            & (v < 0.3)
            & (remaining > -1.5)
            & (remaining < 3.0)
        )
        self.stopped_at[drive[arrived]] = t
        granted = (self.flags[drive] & FLAG_GRANTED) != 0
        rescind = granted & red & (remaining > v * v / (2 * 4.0) + 1.0)
        self.flags[drive[rescind]] &= ~FLAG_GRANTED
        granted &= ~rescind
        unserved = (
            stop_lane
            & ~runs_red
            & (
                np.isnan(self.stopped_at[drive])
                | (t - self.stopped_at[drive] < STOP_SIGN_WAIT_S)
            )
        )
        hold = approaching & ~granted & (red | unserved)
        gap[hold] = np.maximum(remaining[hold], 0.0)
        # far from the line a refusal stands for a few ticks before it is asked again
        due = (remaining < 6.0) | ((self._tick + drive) % 3 == 0)
        ask = approaching & ~granted & ~hold & (remaining > -2.0)
        # past the line without right of way: wait where it is
        late = approaching & ~granted & ~hold & ~ask
        gap[late] = 0.0
        for k in np.flatnonzero(ask):
            i = int(drive[k])
            if due[k] and self._may_enter(
                i,
                int(self.path[i, 0]),
                max(float(remaining[k]), 0.0),
                t,
                occupancy,
                signal_states,
            ):
                self.flags[i] |= FLAG_GRANTED
            else:
                gap[k] = max(float(remaining[k]), 0.0)
        return gap

    def _advance_lanes(self, drive: np.ndarray) -> None:
        over = drive[self.s[drive] > self.table.length[self.lane[drive]]]
        for i in over:
            i = int(i)
            while self.s[i] > self.table.length[self.lane[i]]:
                nxt = int(self.path[i, 0])
                if nxt < 0:
                    self.s[i] = self.table.length[self.lane[i]]
                    self._respawn(i)
                    break
                self.s[i] -= self.table.length[self.lane[i]]
                was_connector = self.town.lanes[int(self.lane[i])].is_connector
                self.lane[i] = nxt
                self.path[i, :-1] = self.path[i, 1:]
                self.path[i, -1] = -1
                self._extend_path(i)
                self.stopped_at[i] = np.nan
                if was_connector:
                    self.flags[i] &= ~FLAG_GRANTED

    def _lane_changes(
        self, drive: np.ndarray, dt: float, occupancy: dict[int, list[Occupant]]
    ) -> None:
        self.lc_timer[drive] -= dt
        due = drive[(self.lc_timer[drive] <= 0.0)]
        for i in due:
            i = int(i)
            self.lc_timer[i] = 1.0
            if self.flags[i] & (FLAG_NO_LANE_CHANGE | FLAG_GRANTED) or self.v[i] < 1.0:
                continue
            lane = self.town.lanes[int(self.lane[i])]
            # not just after a junction (cars still leave it) nor just before one
            if (
                lane.is_connector
                or self.s[i] > lane.length - 30.0
                or self.s[i] < LANE_CHANGE_AFTER_JUNCTION_M
            ):
                continue
            current = self._lane_accel(i, int(lane.id), occupancy)
            best, best_gain = -1, 0.3
            for target, same, bias in (
                (lane.left_id, lane.left_same_direction, 0.0),
                (lane.right_id, lane.right_same_direction, 0.15),
            ):
                if target < 0 or not same:
                    continue
                new_acc, follower_change, safe = self._lane_accel_after(
                    i, target, occupancy
                )
                if not safe:
                    continue
                gain = new_acc - current + 0.2 * follower_change + bias
                if gain > best_gain:
                    best, best_gain = target, gain
            if best >= 0:
                self.lane[i] = best
                self.path[i] = -1
                self._extend_path(i)
                self.lc_timer[i] = 4.0

    def _lane_leader(
        self, i: int, lane: int, occupancy: dict[int, list[Occupant]]
    ) -> tuple[float, float]:
        gap, lead_v = math.inf, 0.0
        for occ in occupancy.get(lane, ()):
            if occ.key == i:
                continue
            d = occ.s - self.s[i] - (occ.length + self.length[i]) / 2
            if occ.s > self.s[i] and d < gap:
                gap, lead_v = d, occ.v
        return gap, lead_v

    def _lane_accel(
        self, i: int, lane: int, occupancy: dict[int, list[Occupant]]
    ) -> float:
        gap, lead_v = self._lane_leader(i, lane, occupancy)
        v = self.v[i]
        v0 = self.table.speed_cap[lane] * self.v_factor[i]
        return float(
            idm_accel(
                np.array([v]),
                np.array([v0]),
                np.array([gap]),
                np.array([v - lead_v]),
                self.a_max[i],
                self.b_comf[i],
                self.headway[i],
                self.jam[i],
            )[0]
        )

    def _lane_accel_after(
        self, i: int, lane: int, occupancy: dict[int, list[Occupant]]
    ) -> tuple[float, float, bool]:
        new_acc = self._lane_accel(i, lane, occupancy)
        follower, f_gap = None, math.inf
        # followers on the target lane and on the connectors feeding it
        behind = [(occ, occ.s) for occ in occupancy.get(lane, ())]
        for pred in self.town.lanes[lane].predecessors:
            length = self.table.length[pred]
            behind += [(occ, occ.s - length) for occ in occupancy.get(pred, ())]
        for occ, s_occ in behind:
            if occ.key == i or s_occ > self.s[i]:
                continue
            d = self.s[i] - s_occ - (occ.length + self.length[i]) / 2
            if d < f_gap:
                follower, f_gap = occ, d
        if follower is None:
            return new_acc, 0.0, True
        if f_gap < 2.0 or (follower.key < 0 and f_gap < 8.0):
            return new_acc, 0.0, False
        fv = follower.v
        after = float(
            idm_accel(
                np.array([fv]),
                np.array([max(fv, 8.0)]),
                np.array([f_gap]),
                np.array([fv - self.v[i]]),
                2.5,
                3.0,
                1.5,
                2.0,
            )[0]
        )
        return new_acc, after, after > -3.0

    def _bookkeeping(
        self, drive: np.ndarray, dt: float, t: float, ego_xy: np.ndarray
    ) -> None:
        self.ego_xy = ego_xy
        still = self.v[drive] < 0.1
        self.still_s[drive] = np.where(still, self.still_s[drive] + dt, 0.0)
        # standing behind a static obstacle, directly or at the end of a queue
        # that ends at one (a few links are enough in practice)
        behind_static = still & np.isin(self.blocker[drive], list(self.static_ids))
        for _ in range(4 if behind_static.any() else 0):
            waiting_ids = self.aid[drive[behind_static]]
            grown = behind_static | (still & np.isin(self.blocker[drive], waiting_ids))
            if (grown == behind_static).all():
                break
            behind_static = grown
        self.static_wait_s[drive] = np.where(
            behind_static, self.static_wait_s[drive] + dt, 0.0
        )
        # such a car leaves the road (a background one comes back elsewhere)
        for i in drive[self.static_wait_s[drive] > STATIC_WAIT_RESPAWN_S]:
            self._respawn(int(i))
        for i in drive[self.still_s[drive] > JUNCTION_STUCK_RESPAWN_S]:
            i = int(i)
            if self.blocker[i] == self.ego_id and self._head_on(i):
                self._respawn(
                    i
                )  # deadlock breaker: it faced the ego in its lane too long
                continue
            if not self.background[i]:
                continue
            lane = self.town.lanes[int(self.lane[i])]
            at_red = lane.id in self.town.signal_of_lane
            limit = JUNCTION_STUCK_RESPAWN_S if lane.is_connector else STUCK_RESPAWN_S
            if self.still_s[i] > limit and not (at_red and self.still_s[i] < 90.0):
                far = np.hypot(self.x[i] - ego_xy[0], self.y[i] - ego_xy[1]) > 25.0
                # facing the ego head-on (it borrowed our lane) too long: leave
                if far or lane.is_connector or self.blocker[i] == self.ego_id:
                    self._respawn(i)

    def _head_on(self, i: int) -> bool:
        """Whether the ego faces vehicle ``i`` (heading roughly opposite)."""
        dx, dy = self.ego_xy[0] - self.x[i], self.ego_xy[1] - self.y[i]
        return math.hypot(dx, dy) < 30.0 and abs(
            float(wrap_angle(self.ego_yaw - self.yaw[i]))
        ) > math.radians(120)

    # -- spawning --------------------------------------------------------------
    def spawn_point(
        self,
        others: np.ndarray,
        ego_xy: np.ndarray,
        min_ego_m: float,
        clearance_m: float = 12.0,
        tries: int = 60,
    ) -> tuple[int, float] | None:
        """A random free spot on a driving lane, away from ``others`` and the ego."""
        lanes = [
            lane
            for lane in self.town.lanes
            if not lane.is_connector
            and lane.length > 20.0
            and lane.id not in self.blocked_lanes
        ]
        weights = np.array([lane.length for lane in lanes])
        weights /= weights.sum()
        for _ in range(tries):
            lane = lanes[int(self.rng.choice(len(lanes), p=weights))]
            s = float(self.rng.uniform(5.0, lane.length - 12.0))
            p = lane.position(s)
            if np.hypot(*(p - ego_xy)) < min_ego_m:
                continue
            if (
                len(others)
                and np.min(np.hypot(others[:, 0] - p[0], others[:, 1] - p[1]))
                < clearance_m
            ):
                continue
            return lane.id, s
        return None

    def positions(self) -> np.ndarray:
        idx = np.flatnonzero(self.active)
        return np.column_stack((self.x[idx], self.y[idx]))

    def _respawn(self, i: int) -> None:
        """Move a background car to a fresh spot (a scripted one just leaves)."""
        background = bool(self.background[i])
        self.remove(i)
        if not background:
            return
        spot = self.spawn_point(
            np.vstack((self.positions(), self.extra_xy)), self.ego_xy, 60.0
        )
        if spot is None:
            return
        self.respawns += 1
        self.add(self.next_id(), spot[0], spot[1], v=0.0, background=True)
