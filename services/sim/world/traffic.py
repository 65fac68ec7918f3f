"""NPC vehicles: lane following, IDM, MOBIL lane changes, right of way.

State lives in flat numpy arrays (one slot per vehicle) and every tick is
computed for all vehicles at once, except two small per-vehicle decisions
that only a handful of cars face at any moment: whether a car about to
enter a junction may go, and whether a car on a multi-lane road changes
lane (once per second each).

Right of way (instead of highway-env's pairwise prediction, which crashes
at its intersections, ``research/sim.md`` §0) is the rule of
:mod:`services.driving.right_of_way`, the same one the expert follows: a
car may enter a junction only if its signal allows, it has stopped at its
stop sign, its exit has room, and no car (or the ego) that is inside,
granted, or has priority will be in one of its connector's conflict zones
while it passes.

One tick reads one :class:`TrafficInputs`; scenarios steer single cars
through the world's host methods, which call :meth:`Traffic.override_speed`,
:meth:`Traffic.override_accel`, :meth:`Traffic.release` and
:meth:`Traffic.set_route`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from schemas.common import EGO_ID, ActorFlag, VehicleMode
from schemas.sim import ActorKind
from services.driving.corridor import (
    PREDICTION_HORIZONS_S,
    SAMPLE_Q_M,
    Footprints,
    footprints,
    path_hits,
)
from services.driving.geometry import wrap_angle
from services.driving.kinematics import (
    IDMParams,
    bicycle_step,
    curve_look_ahead,
    idm_accel,
    look_ahead_speed,
    pure_pursuit_steer,
)
from services.driving.lane_table import LaneTable, shift_left
from services.driving.right_of_way import (
    Occupancy,
    Occupant,
    RightOfWayConfig,
    may_enter,
    must_stop_for_signal,
    stop_sign_pending,
    stopped_at_line,
)
from services.driving.road import Town

__all__ = [
    "ActorBoxes",
    "EgoPose",
    "Traffic",
    "TrafficConfig",
    "TrafficDecision",
    "TrafficInputs",
]

PATH_DEPTH = 5
"""Upcoming lanes kept per vehicle."""

# plain ints for array arithmetic: numpy takes an IntEnum member several
# times slower than an int
_FREE = int(VehicleMode.FREE)
_DRIVE = int(VehicleMode.DRIVE)
_GRANTED = int(ActorFlag.GRANTED)
_RUNS_RED = int(ActorFlag.RUNS_RED)
_STATIC = int(ActorFlag.STATIC)
_KEEPS_LANE = int(ActorFlag.NO_LANE_CHANGE | ActorFlag.GRANTED)
_HORIZONS_S = np.asarray(PREDICTION_HORIZONS_S, dtype=np.float64)


@dataclass(frozen=True)
class TrafficConfig:
    """Driving style and housekeeping of NPC traffic (defaults in one place)."""

    right_of_way: RightOfWayConfig = field(default_factory=RightOfWayConfig)
    """The junction rule, shared with the expert."""
    approach_margin_m: float = 12.0
    """Distance before the stop line (beyond braking) at which a car asks to enter."""
    approach_decel_mps2: float = 2.5
    """Braking assumed when working out how early a car must ask."""
    ask_near_m: float = 6.0
    """Closer than this to the line a car asks every tick (else every third)."""
    stop_line_jam_m: float = 0.3
    """Gap kept to a stop line when held there [m]."""
    corridor_margin_m: float = 0.25
    """Added to a car's half width when sweeping its path [m]."""
    max_steer_rad: float = 0.6
    look_ahead_m: tuple[float, float, float, float] = (3.0, 0.5, 4.0, 12.0)
    """Pure pursuit look-ahead: base, per m/s of speed, lower and upper bound [m]."""
    speed_factor: tuple[float, float] = (0.85, 1.05)
    """Range of the share of the limit each car aims for."""
    headway_s: tuple[float, float] = (1.2, 1.8)
    jam_m: tuple[float, float] = (1.8, 2.6)
    accel_mps2: tuple[float, float] = (2.0, 3.0)
    comfort_decel_mps2: float = 3.0
    lane_change_period_s: float = 1.0
    """How often a car considers a lane change."""
    lane_change_hold_s: float = 4.0
    """No further lane change this long after one."""
    lane_change_after_junction_m: float = 25.0
    """No lane change this close to the start of a lane (cars leave the junction)."""
    lane_change_before_junction_m: float = 30.0
    mobil_threshold_mps2: float = 0.3
    """Acceleration gain a lane change must bring (MOBIL)."""
    mobil_politeness: float = 0.2
    mobil_right_bias_mps2: float = 0.15
    """Keep-right bias of MOBIL."""
    mobil_safe_decel_mps2: float = 3.0
    """Hardest braking a lane change may impose on the new follower."""
    min_follower_gap_m: float = 2.0
    min_ego_follower_gap_m: float = 8.0
    """Gap a lane change must leave in front of the ego [m]."""
    stuck_respawn_s: float = 40.0
    """A background car standing still this long (not at a signal) is respawned."""
    junction_stuck_respawn_s: float = 20.0
    """Same, for a car standing in a junction (and the ego-deadlock breaker)."""
    red_wait_max_s: float = 90.0
    """A car waits at a red light at most this long before it is respawned."""
    static_wait_respawn_s: float = 6.0
    """A background car standing this long behind a static obstacle leaves."""
    respawn_far_m: float = 25.0
    """Stuck cars this far from the ego are respawned without further ado."""
    respawn_min_ego_m: float = 60.0
    """Respawned cars appear at least this far from the ego."""
    spawn_clearance_m: float = 12.0
    head_on_m: float = 30.0
    head_on_rad: float = math.radians(120.0)
    """A car facing the ego within ``head_on_m`` this far off its heading faces it."""
    head_on_gap_m: float = 18.0
    """Bumper gap a car keeps at a standstill to a vehicle facing it in its
    lane (the ego passing an obstacle through it): it stops well before, so
    the other can finish its pass or pull back [m]."""
    head_on_respawn_s: float = 8.0
    """A car and the ego standing face to face in its lane this long (it
    came too close to stop early): the car leaves, as a driver would back
    off to let the other through [s]."""
    head_on_look_m: float = 66.0
    """How far ahead along its path a car looks for the ego facing it [m]
    (further than for leaders: the gap closes at both speeds)."""


@dataclass(frozen=True)
class EgoPose:
    """Where the ego is and how fast it goes."""

    x_m: float
    y_m: float
    yaw_rad: float
    speed_mps: float


@dataclass(frozen=True)
class ActorBoxes:
    """Oriented boxes of actors, one entry per actor in each array."""

    ids: np.ndarray
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    v: np.ndarray
    length: np.ndarray
    width: np.ndarray


@dataclass(frozen=True)
class TrafficInputs:
    """Everything one traffic tick reads from the rest of the world."""

    dt_s: float
    t_s: float
    ego_feet: Footprints
    """Footprints of the ego now, covering its whole box."""
    boxes: ActorBoxes
    """Every other actor now (vehicles, walkers, props): traffic covers
    them with circles together with its own predicted boxes, in one go."""
    occupancy: Occupancy
    """Drivers by lane, the ego included, for the junction rule."""
    signal_states: np.ndarray
    """SignalState code per group."""
    signal_left_s: np.ndarray
    """How long each group keeps its state (0 when unknown)."""
    ego: EgoPose
    avoid_xy: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    """Other occupied points (walkers, props) that respawns keep away from."""


@dataclass(frozen=True)
class TrafficDecision:
    """What :meth:`Traffic.decide` chose for one tick: the driving vehicles'
    slots with their acceleration and steering, and the inputs it saw."""

    drive: np.ndarray
    accel_mps2: np.ndarray
    steer_rad: np.ndarray
    inputs: TrafficInputs


FOLLOWER_IDM = IDMParams(
    accel_mps2=2.5, comfort_decel_mps2=3.0, headway_s=1.5, jam_m=2.0
)
"""A typical driver, as a car changing lanes expects its new follower to be."""


def _clear(flags: np.ndarray, idx: np.ndarray | int, flag: int) -> None:
    flags[idx] &= ~np.int64(flag)


def _member(values: np.ndarray, ids: set[int]) -> np.ndarray:
    """Whether each of ``values`` is one of ``ids`` (np.isin, for the few
    dozen values of a tick a set lookup is several times quicker)."""
    return np.fromiter((v in ids for v in values.tolist()), bool, len(values))


class Traffic:
    """Every NPC vehicle of a world."""

    def __init__(
        self,
        town: Town,
        table: LaneTable,
        rng: np.random.Generator,
        next_id: Callable[[], int],
        capacity: int = 256,
        config: TrafficConfig | None = None,
    ) -> None:
        self.town = town
        self.cfg = config or TrafficConfig()
        self.next_id = next_id
        self.table = table
        self.rng = rng
        self._ego = EgoPose(0.0, 0.0, 0.0, 0.0)
        self._avoid_xy = np.zeros((0, 2))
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
        self.b_comf = np.full(n, self.cfg.comfort_decel_mps2)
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

    def idm(self, idx: np.ndarray | int) -> IDMParams:
        """The IDM parameters of the cars in slots ``idx``."""
        return IDMParams(
            self.a_max[idx], self.b_comf[idx], self.headway[idx], self.jam[idx]
        )

    def slot_of(self, aid: int) -> int | None:
        """The slot of actor ``aid`` (None once it has left)."""
        found = np.flatnonzero((self.aid == aid) & (self.mode != _FREE))
        return int(found[0]) if len(found) else None

    def occupant(self, i: int) -> Occupant:
        """Vehicle ``i`` as the right-of-way rule sees it."""
        return self.occupants(np.array([i]))[0]

    def occupants(self, idx: np.ndarray) -> list[Occupant]:
        """Vehicles in slots ``idx`` as the right-of-way rule sees them."""
        flags = self.flags[idx]
        columns = zip(
            self.aid[idx].tolist(),
            self.lane[idx].tolist(),
            self.s[idx].tolist(),
            self.v[idx].tolist(),
            self.length[idx].tolist(),
            self.path[idx, 0].tolist(),
            ((flags & _GRANTED) != 0).tolist(),
            ((flags & _RUNS_RED) != 0).tolist(),
            self.stopped_at[idx].tolist(),
            ((flags & _STATIC) != 0).tolist(),
            self.still_s[idx].tolist(),
            strict=True,
        )
        return [Occupant(*c) for c in columns]

    # -- slots ---------------------------------------------------------------
    @property
    def active(self) -> np.ndarray:
        return self.mode != _FREE

    def _free_slot(self) -> int:
        free = np.flatnonzero(self.mode == _FREE)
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
        mode: VehicleMode = VehicleMode.DRIVE,
        flags: ActorFlag | None = None,
        lateral_m: float = 0.0,
        background: bool = False,
        pose: tuple[float, float, float] | None = None,
    ) -> int:
        """Place a vehicle on ``lane`` at ``s`` (or at an explicit pose)."""
        i = self._free_slot()
        self.mode[i] = int(mode)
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
        self.flags[i] = int(flags or 0)
        self.lane_offset[i] = lateral_m
        self.lateral[i] = lateral_m
        self.speed_override[i] = np.nan
        self.accel_override[i] = np.nan
        self.stopped_at[i] = np.nan
        self.still_s[i] = 0.0
        self.lc_timer[i] = float(self.rng.uniform(0.0, 1.0))
        self.background[i] = background
        cfg = self.cfg
        self.v_factor[i] = float(self.rng.uniform(*cfg.speed_factor))
        self.headway[i] = float(self.rng.uniform(*cfg.headway_s))
        self.jam[i] = float(self.rng.uniform(*cfg.jam_m))
        self.a_max[i] = float(self.rng.uniform(*cfg.accel_mps2))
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

    def override_speed(self, i: int, speed_mps: float | None) -> None:
        """Cap vehicle ``i``'s desired speed (None: back to its lane's limit)."""
        self.speed_override[i] = np.nan if speed_mps is None else speed_mps

    def override_accel(self, i: int, accel_mps2: float | None) -> None:
        """Impose vehicle ``i``'s acceleration (None: back to IDM)."""
        self.accel_override[i] = np.nan if accel_mps2 is None else accel_mps2

    def release(self, i: int) -> None:
        """Let a parked or stalled vehicle drive on (hazards off)."""
        self.mode[i] = int(VehicleMode.DRIVE)
        _clear(self.flags, i, ActorFlag.HAZARD | ActorFlag.STATIC)
        self.speed_override[i] = np.nan
        self.accel_override[i] = np.nan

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
        return self.table.along(self.lane[idx], self.s[idx], self.path[idx], dist)

    def _feet(
        self,
        drive: np.ndarray,
        junction: np.ndarray,
        poses: np.ndarray,
        headings: np.ndarray,
        inputs: TrafficInputs,
    ) -> Footprints:
        """Footprints of the ego, of every other actor now and of where
        moving cars in or near a junction will be shortly.

        ``poses`` (n, H, 2) and ``headings`` (n, H) are where each driving
        car ``drive`` (n,) stands along its path after the
        ``PREDICTION_HORIZONS_S`` at its speed. Elsewhere cars follow each
        other in lanes, which the present footprints already cover;
        predictions matter where paths cross: ``junction`` (n,) marks the
        cars in or near a junction.
        """
        rows = np.flatnonzero((self.v[drive] > 1.0) & junction)
        m = drive[rows]
        h = len(_HORIZONS_S)
        p = poses[rows].reshape(-1, 2)
        b = inputs.boxes

        def now_then(now: np.ndarray, ahead: np.ndarray) -> np.ndarray:
            return np.concatenate((now, ahead))

        return Footprints.join(
            inputs.ego_feet,
            footprints(
                now_then(b.ids, self.aid[m].repeat(h)),
                now_then(b.x, p[:, 0]),
                now_then(b.y, p[:, 1]),
                now_then(b.yaw, headings[rows].reshape(-1)),
                now_then(b.v, self.v[m].repeat(h)),
                now_then(b.length, self.length[m].repeat(h)),
                now_then(b.width, self.width[m].repeat(h)),
                time_s=now_then(np.zeros(len(b.x)), np.tile(_HORIZONS_S, len(m))),
            ),
        )

    # -- junction permission -------------------------------------------------
    def _may_enter(self, i: int, stop_dist: float, inputs: TrafficInputs) -> bool:
        """The shared junction rule for vehicle ``i`` (a refusal is noted)."""
        if self.flags[i] & _RUNS_RED:
            return True
        decision = may_enter(
            self.town,
            self.occupant(i),
            int(self.path[i, 0]),
            stop_dist,
            inputs.signal_states,
            inputs.occupancy,
            self.cfg.right_of_way,
        )
        if not decision.go:
            self.denial[i] = decision.reason
        return decision.go

    # -- the tick ------------------------------------------------------------
    def step(self, inputs: TrafficInputs) -> None:
        """Advance every driving vehicle by one tick: :meth:`decide`, then
        :meth:`advance`."""
        self.advance(self.decide(inputs))

    def decide(self, inputs: TrafficInputs) -> TrafficDecision:
        """Every driving vehicle's acceleration and steering for this tick,
        from the world as ``inputs`` show it (nothing moves yet)."""
        self._tick += 1
        self._ego = inputs.ego
        self._avoid_xy = inputs.avoid_xy
        cfg = self.cfg
        drive = np.flatnonzero(self.mode == _DRIVE)
        if len(drive) == 0:
            return TrafficDecision(drive, np.zeros(0), np.zeros(0), inputs)
        n = len(drive)
        q = SAMPLE_Q_M
        k = len(q)
        v = self.v[drive]
        lane, s, length = self.lane[drive], self.s[drive], self.length[drive]
        nxt = self.path[drive, 0]
        has_next = nxt >= 0
        next_or_0 = np.maximum(nxt, 0)
        in_junction = self.table.is_connector[lane]
        to_junction = self.table.is_connector[next_or_0] & has_next
        # every place looked up along the paths at once: the path samples,
        # the pure-pursuit target, the predicted positions
        dist = np.empty((n, k + 1 + len(_HORIZONS_S)))
        dist[:, :k] = q
        dist[:, k] = self._look_ahead(lane, next_or_0, has_next, v)
        dist[:, k + 1 :] = v[:, None] * _HORIZONS_S
        lanes_a, s_a = self.along(drive, dist)
        poses, headings = self.table.pose(lanes_a, s_a)
        lanes_k, pts, heads = lanes_a[:, :k], poses[:, :k], headings[:, :k]
        half_w = self.width[drive] / 2 + cfg.corridor_margin_m
        near_junction = in_junction | (
            to_junction & (self.table.length[lane] - s < 35.0)
        )
        feet = self._feet(
            drive, near_junction, poses[:, k + 1 :], headings[:, k + 1 :], inputs
        )
        hits = path_hits(
            np.column_stack((self.x[drive], self.y[drive])),
            self.yaw[drive],
            self.aid[drive],
            pts,
            heads,
            half_w,
            feet,
            q,
            speed=v,
        )
        gap = hits.q_m - length / 2
        lead_v = np.maximum(hits.speed_along_mps, 0.0)
        self.blocker[drive] = hits.owner
        head_gap, head_v = self._head_on_ahead(drive, pts, heads, half_w, inputs)
        # speed target: lane limit, curves ahead, overrides
        factor = self.v_factor[drive]
        v0 = look_ahead_speed(
            self.table.speed_cap[lanes_k] * factor[:, None],
            q,
            self.table.speed_cap[lane] * factor,
        )
        override = ~np.isnan(self.speed_override[drive])
        v0 = np.where(override, np.minimum(v0, self.speed_override[drive]), v0)
        # junction entries: only cars on a lane that ends at a junction they
        # are about to enter
        approaching = ~in_junction & to_junction
        remaining = self.table.stop_s[lane] - s - length / 2
        approaching &= (
            remaining
            < v * v / (2 * cfg.approach_decel_mps2) + cfg.approach_margin_m + 1.0
        )
        # a car queued behind another that stops before the line has nothing to ask yet
        approaching &= gap > remaining - 1.0
        _clear(self.flags, drive[~approaching], _GRANTED)
        stop_gap = self._junction_gates(
            drive, lane, next_or_0, approaching, remaining, v, inputs
        )
        use_stop = stop_gap < gap
        gap = np.where(use_stop, stop_gap, gap)
        lead_v = np.where(use_stop, 0.0, lead_v)
        idm = self.idm(drive)
        acc = idm_accel(
            v,
            v0,
            gap,
            v - lead_v,
            idm.with_jam(np.where(use_stop, cfg.stop_line_jam_m, idm.jam_m)),
        )
        facing = np.isfinite(head_gap)
        if facing.any():
            # a vehicle coming at it (or standing) in its lane: brake for the
            # closing speed and stop a generous gap before it
            f = np.flatnonzero(facing)
            acc_f = idm_accel(
                v[f],
                v0[f],
                head_gap[f],
                v[f] - head_v[f],
                self.idm(drive[f]).with_jam(cfg.head_on_gap_m),
            )
            binding = acc_f < acc[f]
            acc[f] = np.minimum(acc[f], acc_f)
            self.blocker[drive[f[binding & (head_gap[f] < gap[f] + 1.0)]]] = EGO_ID
        forced = ~np.isnan(self.accel_override[drive])
        acc = np.where(forced, self.accel_override[drive], acc)
        self.accel[drive] = acc
        # steering: pure pursuit on the path (plus a lateral offset)
        target = shift_left(poses[:, k], headings[:, k], self.lane_offset[drive])
        steer = pure_pursuit_steer(
            self.x[drive],
            self.y[drive],
            self.yaw[drive],
            target,
            self.wheelbase[drive],
            cfg.max_steer_rad,
        )
        return TrafficDecision(drive, acc, steer, inputs)

    def _look_ahead(
        self,
        lane: np.ndarray,
        next_or_0: np.ndarray,
        has_next: np.ndarray,
        v: np.ndarray,
    ) -> np.ndarray:
        """Pure-pursuit look-ahead of cars on ``lane`` at speed ``v`` (shorter
        for the tightest curve of the lane and the next, ``next_or_0``
        where ``has_next``)."""
        base, per_mps, lo, hi = self.cfg.look_ahead_m
        kappa = np.maximum(
            self.table.max_curvature[lane],
            np.where(has_next, self.table.max_curvature[next_or_0], 0.0),
        )
        return curve_look_ahead(np.clip(base + per_mps * v, lo, hi), kappa)

    def advance(self, decision: TrafficDecision) -> None:
        """Move the vehicles of ``decision`` by one tick with its controls."""
        drive, acc, steer = decision.drive, decision.accel_mps2, decision.steer_rad
        if len(drive) == 0:
            return
        dt = decision.inputs.dt_s
        v = self.v[drive]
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
        self._lane_changes(drive, dt, decision.inputs.occupancy)
        self._bookkeeping(drive, dt)

    def _head_on_ahead(
        self,
        drive: np.ndarray,
        pts: np.ndarray,
        heads: np.ndarray,
        half_w: np.ndarray,
        inputs: TrafficInputs,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Bumper gap from each car to the ego where the ego stands or
        drives against it in its path, and the ego's speed along that path
        (negative: coming closer); inf where it does not.

        The ego is looked for further than leaders are (the gap closes at
        both speeds), and standing too: only the ego's heading tells a car
        borrowing this lane from one waiting across it.
        """
        cfg = self.cfg
        gap = np.full(len(drive), np.inf)
        speed = np.zeros(len(drive))
        ego = inputs.ego
        centres, radii = inputs.ego_feet.centres, inputs.ego_feet.radii
        dx, dy = ego.x_m - self.x[drive], ego.y_m - self.y[drive]
        fwd = dx * np.cos(self.yaw[drive]) + dy * np.sin(self.yaw[drive])
        facing = np.cos(ego.yaw_rad - self.yaw[drive]) < 0.0
        near = np.flatnonzero(
            (np.hypot(dx, dy) < cfg.head_on_look_m + 5.0) & (fwd > 0.0) & facing
        )
        if len(near) == 0:
            return gap, speed
        look = cfg.head_on_look_m >= SAMPLE_Q_M
        p = pts[near][:, look]  # (m, K, 2)
        d2 = ((p[:, :, None, :] - centres[None, None, :, :]) ** 2).sum(axis=-1)
        reach = half_w[near][:, None, None] + radii[None, None, :]
        inside = (d2 < reach * reach).any(axis=2)  # (m, K)
        k = np.argmax(inside, axis=1)
        h = heads[near][:, look][np.arange(len(near)), k]
        against = inside.any(axis=1) & (
            np.cos(ego.yaw_rad - h) < math.cos(cfg.head_on_rad)
        )
        rows, k, h = near[against], k[against], h[against]
        q_ego = SAMPLE_Q_M[look][k] - float(radii.max())
        gap[rows] = np.maximum(q_ego - self.length[drive[rows]] / 2, 0.0)
        speed[rows] = ego.speed_mps * np.cos(ego.yaw_rad - h)
        return gap, speed

    def _junction_gates(
        self,
        drive: np.ndarray,
        lane: np.ndarray,
        next_or_0: np.ndarray,
        approaching: np.ndarray,
        remaining: np.ndarray,
        v: np.ndarray,
        inputs: TrafficInputs,
    ) -> np.ndarray:
        """Gap to a virtual stop at each car's junction entry (inf: free to go).

        Signals, unserved stop signs and held grants are decided for all
        cars at once; only cars that may go are checked one by one.
        ``lane`` and ``next_or_0`` are the cars' lanes and next lanes (0
        where none).
        """
        rules = self.cfg.right_of_way
        t = inputs.t_s
        gap = np.full(len(drive), np.inf)
        runs_red = (self.flags[drive] & _RUNS_RED) != 0
        group = self.table.signal_group[lane]
        states, left_s = inputs.signal_states, inputs.signal_left_s
        has_group = (group >= 0) & (len(states) > 0)
        g = np.maximum(group, 0)
        state = np.where(has_group, states[g] if len(states) else 0, -1)
        time_left = np.where(has_group, left_s[g] if len(left_s) else 0.0, 0.0)
        stop_lane = self.table.has_stop_sign[lane]
        arrived = stop_lane & np.isnan(self.stopped_at[drive])
        arrived &= stopped_at_line(v, remaining)
        self.stopped_at[drive[arrived]] = t
        granted = (self.flags[drive] & _GRANTED) != 0
        left_turn = self.table.turn_left[next_or_0]
        held = ~runs_red & must_stop_for_signal(
            state,
            remaining,
            v,
            committed=granted,
            left_turn=left_turn,
            time_left_s=time_left,
            cfg=rules,
        )
        rescind = granted & held
        _clear(self.flags, drive[rescind], _GRANTED)
        granted &= ~rescind
        unserved = ~runs_red & stop_sign_pending(
            stop_lane, self.stopped_at[drive], t, rules
        )
        hold = approaching & ~granted & (held | unserved)
        gap[hold] = np.maximum(remaining[hold], 0.0)
        # far from the line a refusal stands for a few ticks before it is asked again
        due = (remaining < self.cfg.ask_near_m) | ((self._tick + drive) % 3 == 0)
        ask = approaching & ~granted & ~hold & (remaining > -2.0)
        # past the line without right of way: wait where it is
        late = approaching & ~granted & ~hold & ~ask
        gap[late] = 0.0
        asking = np.flatnonzero(ask)
        if len(asking):
            self._sync_grants(inputs.occupancy)
        for k in asking:
            i = int(drive[k])
            if due[k] and self._may_enter(i, max(float(remaining[k]), 0.0), inputs):
                self.flags[i] |= _GRANTED
                for occ in inputs.occupancy.get(int(self.lane[i]), ()):
                    if occ.key == self.aid[i]:
                        occ.granted = True  # the next car asking sees it
            else:
                gap[k] = max(float(remaining[k]), 0.0)
        return gap

    def _sync_grants(self, occupancy: Occupancy) -> None:
        """Bring the occupants' grants up to this tick's (some were just
        rescinded or dropped)."""
        active = np.flatnonzero(self.mode != _FREE)
        granted = dict(
            zip(
                self.aid[active].tolist(),
                ((self.flags[active] & _GRANTED) != 0).tolist(),
                strict=True,
            )
        )
        for lane in occupancy.values():
            for occ in lane:
                if occ.key in granted:
                    occ.granted = granted[occ.key]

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
                    _clear(self.flags, i, _GRANTED)

    def _lane_changes(self, drive: np.ndarray, dt: float, occupancy: Occupancy) -> None:
        cfg = self.cfg
        self.lc_timer[drive] -= dt
        due = drive[(self.lc_timer[drive] <= 0.0)]
        for i in due:
            i = int(i)
            self.lc_timer[i] = cfg.lane_change_period_s
            if self.flags[i] & _KEEPS_LANE or self.v[i] < 1.0:
                continue
            lane = self.town.lanes[int(self.lane[i])]
            # not just after a junction (cars still leave it) nor just before one
            if (
                lane.is_connector
                or self.s[i] > lane.length - cfg.lane_change_before_junction_m
                or self.s[i] < cfg.lane_change_after_junction_m
            ):
                continue
            current = self._lane_accel(i, int(lane.id), occupancy)
            best, best_gain = -1, cfg.mobil_threshold_mps2
            for target, same, bias in (
                (lane.left_id, lane.left_same_direction, 0.0),
                (lane.right_id, lane.right_same_direction, cfg.mobil_right_bias_mps2),
            ):
                if target < 0 or not same:
                    continue
                new_acc, follower_change, safe = self._lane_accel_after(
                    i, target, occupancy
                )
                if not safe:
                    continue
                gain = new_acc - current + cfg.mobil_politeness * follower_change + bias
                if gain > best_gain:
                    best, best_gain = target, gain
            if best >= 0:
                self.lane[i] = best
                self.path[i] = -1
                self._extend_path(i)
                self.lc_timer[i] = cfg.lane_change_hold_s

    def _lane_leader(
        self, i: int, lane: int, occupancy: Occupancy
    ) -> tuple[float, float]:
        gap, lead_v = math.inf, 0.0
        me = int(self.aid[i])
        for occ in occupancy.get(lane, ()):
            if occ.key == me:
                continue
            d = occ.s - self.s[i] - (occ.length + self.length[i]) / 2
            if occ.s > self.s[i] and d < gap:
                gap, lead_v = d, occ.v
        return gap, lead_v

    def _lane_accel(self, i: int, lane: int, occupancy: Occupancy) -> float:
        gap, lead_v = self._lane_leader(i, lane, occupancy)
        v = self.v[i]
        v0 = self.table.speed_cap[lane] * self.v_factor[i]
        return float(
            idm_accel(
                np.array([v]),
                np.array([v0]),
                np.array([gap]),
                np.array([v - lead_v]),
                self.idm(i),
            )[0]
        )

    def _lane_accel_after(
        self, i: int, lane: int, occupancy: Occupancy
    ) -> tuple[float, float, bool]:
        cfg = self.cfg
        new_acc = self._lane_accel(i, lane, occupancy)
        follower, f_gap = None, math.inf
        me = int(self.aid[i])
        # followers on the target lane and on the connectors feeding it
        behind = [(occ, occ.s) for occ in occupancy.get(lane, ())]
        for pred in self.town.lanes[lane].predecessors:
            length = self.table.length[pred]
            behind += [(occ, occ.s - length) for occ in occupancy.get(pred, ())]
        for occ, s_occ in behind:
            if occ.key == me or s_occ > self.s[i]:
                continue
            d = self.s[i] - s_occ - (occ.length + self.length[i]) / 2
            if d < f_gap:
                follower, f_gap = occ, d
        if follower is None:
            return new_acc, 0.0, True
        if f_gap < cfg.min_follower_gap_m or (
            follower.key == EGO_ID and f_gap < cfg.min_ego_follower_gap_m
        ):
            return new_acc, 0.0, False
        fv = follower.v
        after = float(
            idm_accel(
                np.array([fv]),
                np.array([max(fv, 8.0)]),
                np.array([f_gap]),
                np.array([fv - self.v[i]]),
                FOLLOWER_IDM,
            )[0]
        )
        return new_acc, after, after > -cfg.mobil_safe_decel_mps2

    def _bookkeeping(self, drive: np.ndarray, dt: float) -> None:
        cfg = self.cfg
        ego = self._ego
        still = self.v[drive] < 0.1
        self.still_s[drive] = np.where(still, self.still_s[drive] + dt, 0.0)
        # standing behind a static obstacle, directly or at the end of a queue
        # that ends at one (a few links are enough in practice)
        blocker = self.blocker[drive]
        behind_static = still & _member(blocker, self.static_ids)
        for _ in range(4 if behind_static.any() else 0):
            waiting_ids = set(self.aid[drive[behind_static]].tolist())
            grown = behind_static | (still & _member(blocker, waiting_ids))
            if (grown == behind_static).all():
                break
            behind_static = grown
        self.static_wait_s[drive] = np.where(
            behind_static, self.static_wait_s[drive] + dt, 0.0
        )
        # such a car leaves the road (a background one comes back elsewhere)
        for i in drive[self.static_wait_s[drive] > cfg.static_wait_respawn_s]:
            self._respawn(int(i))
        for i in drive[self.still_s[drive] > cfg.head_on_respawn_s]:
            i = int(i)
            if self.mode[i] == _FREE:
                continue
            if (
                self.blocker[i] == EGO_ID
                and self._head_on(i)
                and (
                    ego.speed_mps < 0.1
                    or self.still_s[i] > cfg.junction_stuck_respawn_s
                )
            ):
                # deadlock breaker: it faced the ego in its lane too long
                self._respawn(i)
                continue
            if not self.background[i]:
                continue
            lane = self.town.lanes[int(self.lane[i])]
            at_red = lane.id in self.town.signal_of_lane
            limit = (
                cfg.junction_stuck_respawn_s
                if lane.is_connector
                else cfg.stuck_respawn_s
            )
            if self.still_s[i] > limit and not (
                at_red and self.still_s[i] < cfg.red_wait_max_s
            ):
                far = (
                    math.hypot(self.x[i] - ego.x_m, self.y[i] - ego.y_m)
                    > cfg.respawn_far_m
                )
                # facing the ego head-on (it borrowed our lane) too long: leave
                if far or lane.is_connector or self.blocker[i] == EGO_ID:
                    self._respawn(i)

    def _head_on(self, i: int) -> bool:
        """Whether the ego faces vehicle ``i`` (heading roughly opposite)."""
        ego = self._ego
        dx, dy = ego.x_m - self.x[i], ego.y_m - self.y[i]
        return (
            math.hypot(dx, dy) < self.cfg.head_on_m
            and abs(float(wrap_angle(ego.yaw_rad - self.yaw[i]))) > self.cfg.head_on_rad
        )

    # -- spawning --------------------------------------------------------------
    def spawn_point(
        self,
        others: np.ndarray,
        ego_xy: np.ndarray,
        min_ego_m: float,
        clearance_m: float | None = None,
        tries: int = 60,
    ) -> tuple[int, float] | None:
        """A random free spot on a driving lane, away from ``others`` and the ego."""
        clearance_m = self.cfg.spawn_clearance_m if clearance_m is None else clearance_m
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
            np.vstack((self.positions(), self._avoid_xy)),
            np.array([self._ego.x_m, self._ego.y_m]),
            self.cfg.respawn_min_ego_m,
        )
        if spot is None:
            return
        self.respawns += 1
        self.add(self.next_id(), spot[0], spot[1], v=0.0, background=True)
