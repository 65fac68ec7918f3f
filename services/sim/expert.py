"""The privileged expert driver: the score upper bound and the teacher.

It reads ``sim/truth`` (every actor's pose, lane, intention, signal states)
and the HD map, and drives the route the way a careful human would:

1. follow the route's lanes (pure pursuit on a look-ahead point that
   shortens in tight turns),
2. keep its distance to anything its box would touch along the track it
   will actually drive (the pure-pursuit track predicted ahead, corners
   included), including cars about to cross it (IDM on the swept box with
   predicted footprints),
3. stop for red and yellow lights it can stop for, stop fully at stop
   signs (Leaderboard 1.0 needs speed < 0.1 m/s),
4. enter a junction only as the right-of-way rule NPCs follow allows
   (:mod:`services.driving.right_of_way`),
5. pass a static blocker (broken-down or double-parked car, construction
   zone, a blocker in a junction) through a free same-direction lane, the
   oncoming lane or the room beside a connector, when every lane stretch
   the pass borrows stays clear by a margin (:mod:`services.driving.clearance`,
   arrivals timed from actual motion and signal state); standing behind a
   blocker long, it creeps closer to shorten the pass and accepts a
   smaller margin, both bounded,
6. slow down near pedestrians at the kerb.

Everything is a pure function of the truth message; ``lead expert``
(``expert_main.py``) is the process around it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from schemas.common import EGO_ID, ActorFlag
from schemas.sim import ActorKind, SignalState, TurnKind, WorldTruth
from services.driving.clearance import (
    ClearanceConfig,
    Relation,
    Stretch,
    stretch_conflict,
)
from services.driving.control import pedals_for_accel
from services.driving.corridor import (
    SAMPLE_Q_M,
    Footprints,
    box_path_hits,
    footprints,
    predict_along_lanes,
    predict_straight,
)
from services.driving.geometry import cumulative_length, wrap_angle
from services.driving.kinematics import (
    EGO_WHEELBASE_M,
    EgoParams,
    IDMParams,
    curve_look_ahead,
    idm_accel,
    look_ahead_speed,
    predict_track,
    pure_pursuit_steer,
    time_to_cover,
)
from services.driving.lane_table import LaneTable
from services.driving.right_of_way import (
    Occupancy,
    Occupant,
    RightOfWayConfig,
    add_occupant,
    may_enter,
    must_stop_for_signal,
    signal_time_left_s,
    stop_sign_pending,
    stopped_at_line,
)
from services.driving.road import Town
from services.driving.route import dense_path, pieces_from_lanes
from services.sim.world.world import Control

__all__ = ["Expert", "ExpertConfig", "ExpertDebug"]

Q_M = np.concatenate(([0.0], SAMPLE_Q_M))
"""Distances ahead of the ego's centre where its box is swept (0: now)."""
COVER_EXCESS_M = 0.1
"""Footprint circles cover whole boxes, corners too, sticking out this much."""


SIGNAL_STOPS = ("yellow light", "red light")
"""Reasons of a stop for a light (indexed by: is it red)."""


@dataclass(frozen=True)
class ExpertConfig:
    """Driving style of the expert; every margin it keeps is named here."""

    speed_factor: float = 0.95
    """Share of the speed limit it aims for."""
    headway_s: float = 1.3
    jam_m: float = 3.0
    """Bumper gap kept when stopped behind something [m]."""
    line_jam_m: float = 0.5
    """Bumper gap to a stop line it stops at (a stop sign, a yield) [m]."""
    signal_jam_m: float = 2.5
    """Bumper gap to the line of a red light: lamps stand beside the line and
    show their colour within 60 degrees of the way they face, so a car
    further forward no longer sees its own light change (the planner it
    teaches must see that to set off) [m]."""
    static_jam_m: float = 8.0
    """Bumper gap kept behind a static blocker, room to steer around it [m]."""
    head_on_jam_m: float = 10.0
    """Bumper gap kept to a vehicle facing it in its path (an oncoming car
    met while passing); it brakes for the closing speed of both [m]."""
    comfort_accel_mps2: float = 2.5
    comfort_decel_mps2: float = 3.5
    corridor_margin_m: float = 0.3
    """Room kept around its box along the predicted track [m]."""
    standing_margin_m: float = 0.2
    """... from things that stand still (parked cars, props, a car waiting
    at its stop line beside the junction path) [m]."""
    right_of_way: RightOfWayConfig = field(
        default_factory=lambda: RightOfWayConfig(stop_wait_s=1.2)
    )
    """The junction rule NPCs follow too; the expert stands a little longer
    at stop signs."""
    clearance: ClearanceConfig = field(default_factory=ClearanceConfig)
    """Timing of the lanes a pass borrows (margin and others' acceleration)."""
    pass_speed_mps: float = 5.0
    """Speed while passing a blocker."""
    pass_plan_within_m: float = 30.0
    """A pass is planned once a static blocker is this close ahead [m]."""
    pass_plan_below_mps: float = 6.0
    """... and the ego has slowed below this."""
    pass_cluster_gap_m: float = 8.0
    """Statics closer than this along the path are passed in one go [m]."""
    pass_clearance_m: float = 0.7
    """Side room kept from a blocker while passing it [m]."""
    pass_ramp_m: float = 10.0
    """Length over which it moves out (and back in) for a pass [m]."""
    pass_min_ramp_m: float = 6.0
    """Shortest move-out, when it already stands close to the blocker [m]."""
    pass_keep_margin_share: float = 0.5
    """A planned pass not yet begun is dropped when a stretch it borrows
    gets closer than this share of the margin."""
    pass_retry_s: float = 0.5
    """Time before a pass that was not clear is looked at again."""
    pass_cancel_wait_s: float = 2.0
    """Time before a dropped pass is planned again."""
    creep_after_s: float = 8.0
    """Standing this long behind a blocker it cannot pass yet, it creeps
    closer (a shorter pass needs a shorter gap in oncoming traffic)."""
    creep_jam_m: float = 6.0
    """How close it creeps to the blocker [m]."""
    relax_after_s: float = 20.0
    """Standing this long, it accepts the smaller pass margin below."""
    relaxed_margin_s: float = 1.2
    """Smallest margin a pass ever keeps to oncoming traffic [s]."""
    kerb_speed_mps: float = 6.0
    """Speed cap with a pedestrian within 3.5 m of the track."""
    max_speed_mps: float = 20.0
    look_ahead_m: tuple[float, float, float, float] = (3.0, 0.45, 4.0, 11.0)
    """Pure pursuit look-ahead: base, per m/s, lower and upper bound [m]."""
    look_ahead_cut_m: float = 0.25
    """In a turn the look-ahead shrinks so pure pursuit cuts at most this [m]."""
    track_m: float = 40.0
    """How far ahead the actually driven track is predicted [m]."""

    def idm(self, jam_m: float) -> IDMParams:
        """Its car following, keeping ``jam_m`` at a standstill."""
        return IDMParams(
            self.comfort_accel_mps2, self.comfort_decel_mps2, self.headway_s, jam_m
        )


@dataclass
class ExpertDebug:
    """Why the expert did what it did (for logs, pictures and tests)."""

    target_speed_mps: float = 0.0
    accel_mps2: float = 0.0
    reason: str = ""
    blocker: int = -1
    passing: bool = False
    detail: str = ""
    """What the junction rule or the pass check said when it held back."""
    track: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    """(K, 3) x, y, yaw of the track it expects to drive."""


@dataclass(frozen=True)
class _Borrow:
    """A stretch of another lane a planned pass covers."""

    lane: int
    s0_m: float
    s1_m: float
    d0_m: float
    """Path distance where the ego first covers it."""
    d1_m: float
    """Path distance where it last covers it."""
    relation: Relation


@dataclass
class _Pass:
    start_s: float
    """Path distance where the offset is complete."""
    end_s: float
    """Path distance where the offset starts to fall again."""
    ramp_in_m: float
    ramp_out_m: float
    offset_m: float
    obstacle_ids: set[int] = field(default_factory=set)
    stretches: list[_Borrow] = field(default_factory=list)

    @property
    def begin_s(self) -> float:
        return self.start_s - self.ramp_in_m

    @property
    def finish_s(self) -> float:
        return self.end_s + self.ramp_out_m

    def profile(self, s: np.ndarray) -> np.ndarray:
        """Lateral offset along the path (smooth cosine ramps)."""
        rise = np.clip((s - self.begin_s) / max(self.ramp_in_m, 1e-6), 0.0, 1.0)
        fall = np.clip((self.finish_s - s) / max(self.ramp_out_m, 1e-6), 0.0, 1.0)
        return self.offset_m * (0.5 - 0.5 * np.cos(np.pi * np.minimum(rise, fall)))


class Expert:
    """Rule-based privileged driver for one town."""

    def __init__(self, town: Town, config: ExpertConfig | None = None) -> None:
        self.town = town
        self.cfg = config or ExpertConfig()
        self.table = LaneTable(town)
        self.route_key: tuple[str, tuple[int, ...]] | None = None
        self.debug = ExpertDebug()
        self._gate_detail = ""

    # -- route ---------------------------------------------------------------
    def _reset(self, truth: WorldTruth) -> None:
        lanes = [int(x) for x in truth.route_lane_ids]
        first = self.town.lanes[lanes[0]]
        start_s, _ = first.centre.project(truth.ego.x_m, truth.ego.y_m)
        pieces = pieces_from_lanes(self.town, lanes, max(start_s - 5.0, 0.0))
        pts, lane_of = dense_path(self.town, pieces)
        self.path = pts
        self.path_lane = lane_of
        self.path_s = cumulative_length(pts)
        d = np.gradient(pts, axis=0)
        self.path_heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
        ds = np.maximum(np.gradient(self.path_s), 1e-3)
        self.path_curvature = np.abs(np.gradient(self.path_heading)) / ds
        self.offset = np.zeros(len(pts))
        self.idx = 0
        self.pass_plan: _Pass | None = None
        self.stopped_at: dict[int, float] = {}
        """When the ego stopped at the stop line of the approach it is on."""
        self._approach = -1
        self.arrivals: dict[int, tuple[int, float]] = {}
        """Actor id -> (lane, time) it stopped at that lane's stop sign."""
        self._pass_retry_at = -math.inf
        self._waited_s = 0.0
        """How long it has stood behind a static blocker without a pass."""
        self._last_t: float | None = None
        self.standing: dict[int, float] = {}
        """Actor id -> how long it has stood still (the ego: waited on its lane)."""
        self._wait_lane = -1
        self.route_key = (truth.route_id, tuple(lanes))

    def _locate(self, x: float, y: float) -> None:
        lo = max(self.idx - 5, 0)
        hi = min(self.idx + 80, len(self.path))
        d = np.hypot(self.path[lo:hi, 0] - x, self.path[lo:hi, 1] - y)
        self.idx = lo + int(np.argmin(d))

    def _offset_points(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points of the (offset) path at path distances ``s``, and headings."""
        s = np.clip(s, 0.0, self.path_s[-1])
        x = np.interp(s, self.path_s, self.path[:, 0])
        y = np.interp(s, self.path_s, self.path[:, 1])
        h = np.interp(s, self.path_s, self.path_heading)
        off = np.interp(s, self.path_s, self.offset)
        return np.column_stack((x - np.sin(h) * off, y + np.cos(h) * off)), h

    def _look_ahead(self, speed_mps: float, index: int) -> float:
        """Pure-pursuit look-ahead at path point ``index``: longer when fast,
        shorter in a tight turn (the arc it flies cuts at most a set amount)."""
        base, per, lo, hi = self.cfg.look_ahead_m
        ld = min(max(base + per * speed_mps, lo), hi)
        i = min(index, len(self.path_curvature) - 1)
        kappa = float(self.path_curvature[i : i + int(ld) + 2].max())
        return float(curve_look_ahead(ld, kappa, self.cfg.look_ahead_cut_m))

    def _track(
        self,
        x: float,
        y: float,
        yaw: float,
        v: float,
        steer: float,
        length_m: float,
        step_m: float = 0.5,
    ) -> np.ndarray:
        """The track the ego will actually drive along the (offset) path."""
        here = self.path_s[self.idx]
        s = np.arange(here, min(here + length_m + 15.0, self.path_s[-1]) + 1.0, 1.0)
        pts, _ = self._offset_points(s)
        base = self.idx

        def look(speed: float, j: int) -> float:
            return self._look_ahead(speed, base + j)

        return predict_track(
            pts,
            x,
            y,
            yaw,
            v,
            steer * EgoParams.max_steer_rad,
            look,
            EGO_WHEELBASE_M,
            EgoParams.max_steer_rad,
            EgoParams.steer_tau_s,
            length_m,
            step_m,
        )

    def _sweep_poses(self, truth: WorldTruth) -> np.ndarray:
        """Ego poses at ``Q_M`` ahead: the predicted track near, the path beyond."""
        ego = truth.ego
        track = self._track(
            ego.x_m, ego.y_m, ego.yaw_rad, ego.speed_mps, ego.steer, self.cfg.track_m
        )
        step = self.cfg.track_m / (len(track) - 1)
        near = self.cfg.track_m >= Q_M
        k = Q_M[near] / step
        lo = np.floor(k).astype(int)
        hi = np.minimum(lo + 1, len(track) - 1)
        f = (k - lo)[:, None]
        poses = np.empty((len(Q_M), 3))
        poses[near] = track[lo] * (1 - f) + track[hi] * f
        far_s = self.path_s[self.idx] + Q_M[~near]
        pts, h = self._offset_points(far_s)
        poses[~near] = np.column_stack((pts, h))
        self.debug.track = track
        return poses

    # -- the tick ------------------------------------------------------------
    def act(self, truth: WorldTruth) -> Control:
        """The control for this truth message."""
        key = (truth.route_id, tuple(int(x) for x in truth.route_lane_ids))
        if self.route_key != key:
            self._reset(truth)
        ego = truth.ego
        self._locate(ego.x_m, ego.y_m)
        v = ego.speed_mps
        t = truth.sim_time_s
        dt = 0.0 if self._last_t is None else max(t - self._last_t, 0.0)
        self._last_t = t
        self.debug = ExpertDebug()
        self._occupancy_now: Occupancy | None = None
        cfg = self.cfg
        feet = self._footprints(truth)
        ids = np.asarray(truth.actor_ids)
        flags = np.asarray(truth.actor_flags)
        static_ids = set(ids[(flags & ActorFlag.STATIC) != 0].tolist())
        self._track_stop_arrivals(truth)
        self._track_standing(truth, dt)
        poses = self._sweep_poses(truth)
        hit = box_path_hits(
            poses,
            Q_M,
            ego.length_m / 2,
            ego.width_m / 2,
            feet,
            EGO_ID,
            v,
            cfg.corridor_margin_m,
            standing_margin_m=cfg.standing_margin_m,
        )
        gap, blocker = hit.gap_m, hit.owner
        lead_v = max(hit.speed_along_mps, 0.0)
        reason = "free"
        if math.isfinite(gap):
            reason = f"following {blocker}"
        self._update_pass(truth, feet, blocker, gap, static_ids, t, dt)
        if self.pass_plan is not None:
            reason = f"passing {sorted(self.pass_plan.obstacle_ids)[0]}"
            if math.isfinite(gap) and blocker not in self.pass_plan.obstacle_ids:
                reason = f"following {blocker}"
        elif blocker in static_ids and math.isfinite(gap):
            reason = f"waiting to pass {blocker}"
        # speed target from limits and curves ahead
        path_s = self.path_s[self.idx] + Q_M
        lanes_k = self.path_lane[
            np.clip(np.searchsorted(self.path_s, path_s), 0, len(self.path_s) - 1)
        ]
        caps = np.minimum(
            self.table.speed_cap[lanes_k] * cfg.speed_factor, cfg.max_speed_mps
        )
        if self.pass_plan is not None:
            caps = np.minimum(caps, cfg.pass_speed_mps)
        v0 = float(look_ahead_speed(caps, Q_M, caps[0]))
        if self._pedestrian_near(truth, poses[:, :2]):
            v0 = min(v0, cfg.kerb_speed_mps)
        # junction gate and signals
        stop_gap, why = self._gate(truth, t)
        # wait far enough behind a static blocker to steer around it later;
        # after a long wait creep closer to look past it
        jam = cfg.jam_m
        if blocker in static_ids and self.pass_plan is None:
            jam = (
                cfg.creep_jam_m
                if self._waited_s > cfg.creep_after_s
                else cfg.static_jam_m
            )
        elif math.isfinite(gap) and self._faces_ego(truth, blocker, static_ids):
            jam = cfg.head_on_jam_m
            lead_v = min(hit.speed_along_mps, 0.0)
            reason = f"facing {blocker}"
        if stop_gap < gap:
            gap, lead_v, reason = stop_gap, 0.0, why
            jam = cfg.signal_jam_m if why in SIGNAL_STOPS else cfg.line_jam_m
        acc = float(
            idm_accel(
                np.array([v]),
                np.array([v0]),
                np.array([gap]),
                np.array([v - lead_v]),
                cfg.idm(jam),
            )[0]
        )
        if (gap < 0.5 and v < 0.5) or reason == "stop sign wait":
            acc = min(acc, -2.0)  # stand still (at a stop sign: for the whole wait)
        # lateral: pure pursuit on the (offset) path
        ld = self._look_ahead(v, self.idx)
        target, _ = self._offset_points(np.array([self.path_s[self.idx] + ld]))
        delta = float(
            pure_pursuit_steer(
                np.array([ego.x_m]),
                np.array([ego.y_m]),
                np.array([ego.yaw_rad]),
                target,
                EGO_WHEELBASE_M,
                EgoParams.max_steer_rad,
            )[0]
        )
        steer = float(np.clip(delta / EgoParams.max_steer_rad, -1.0, 1.0))
        self.debug.target_speed_mps = v0
        self.debug.accel_mps2 = acc
        self.debug.reason = reason
        self.debug.blocker = blocker
        self.debug.passing = self.pass_plan is not None
        self.debug.detail = self._gate_detail or self.debug.detail
        return self._actuate(acc, v, steer)

    @staticmethod
    def _actuate(acc: float, v: float, steer: float) -> Control:
        pedals = pedals_for_accel(acc, v)
        return Control(steer=steer, throttle=pedals.throttle, brake=pedals.brake)

    def planned_path(self, length_m: float = 60.0) -> np.ndarray:
        """(N, 2) points of the (offset) path it means to drive from here."""
        here = self.path_s[self.idx]
        s = np.arange(here, min(here + length_m, self.path_s[-1]), 1.0)
        return self._offset_points(s)[0]

    # -- perception from truth -------------------------------------------------
    def _footprints(self, truth: WorldTruth) -> Footprints:
        """Every actor now, and moving ones where they will shortly be: along
        their lanes, or straight on off the lane graph. The circles cover
        whole boxes, corners too."""
        st = np.asarray(truth.actor_states, dtype=np.float64)
        ids = np.asarray(truth.actor_ids, dtype=np.int64)
        cover = COVER_EXCESS_M
        now = footprints(
            ids,
            st[:, 0],
            st[:, 1],
            st[:, 2],
            st[:, 3],
            st[:, 4],
            st[:, 5],
            cover_excess_m=cover,
        )
        lanes = np.asarray(truth.actor_lanes, dtype=np.int64)
        moving = (st[:, 3] > 0.5) if len(st) else np.zeros(0, bool)
        on = moving & (lanes >= 0)
        off = moving & (lanes < 0)
        nxt = np.asarray(truth.actor_next_lanes, dtype=np.int64)
        along = predict_along_lanes(
            self.table,
            ids[on],
            lanes[on],
            np.asarray(truth.actor_lane_s, dtype=np.float64)[on],
            nxt[on][:, None],
            st[on, 3],
            st[on, 4],
            st[on, 5],
            cover_excess_m=cover,
        )
        straight = predict_straight(
            ids[off],
            st[off, 0],
            st[off, 1],
            st[off, 2],
            st[off, 3],
            st[off, 4],
            st[off, 5],
            cover_excess_m=cover,
        )
        return Footprints.join(now, along, straight)

    @staticmethod
    def _faces_ego(truth: WorldTruth, actor: int, static_ids: set[int]) -> bool:
        """Whether vehicle ``actor`` (not a static one) heads against the ego."""
        if actor in static_ids or actor < 0:
            return False
        ids = np.asarray(truth.actor_ids)
        found = np.flatnonzero(ids == actor)
        if len(found) == 0:
            return False
        k = int(found[0])
        if truth.actor_kinds[k] != int(ActorKind.VEHICLE):
            return False
        yaw = float(truth.actor_states[k][2])
        return math.cos(yaw - truth.ego.yaw_rad) < -0.5

    def _pedestrian_near(self, truth: WorldTruth, samples: np.ndarray) -> bool:
        kinds = np.asarray(truth.actor_kinds)
        peds = np.asarray(truth.actor_states)[kinds == int(ActorKind.PEDESTRIAN)]
        if len(peds) == 0:
            return False
        near = samples[:12]
        d = np.hypot(
            near[:, None, 0] - peds[None, :, 0], near[:, None, 1] - peds[None, :, 1]
        )
        return bool((d < 3.5).any())

    # -- junctions ---------------------------------------------------------------
    def _next_junction(self) -> tuple[int, int, float] | None:
        """(approach lane, connector, distance to its stop line) ahead on the path."""
        i = self.idx
        here = int(self.path_lane[i])
        lane = self.town.lanes[here]
        if lane.is_connector:
            return None
        j = i
        n = len(self.path_lane)
        while j < n and not self.town.lanes[int(self.path_lane[j])].is_connector:
            j += 1
            if self.path_s[min(j, n - 1)] - self.path_s[i] > 80.0:
                return None
        if j >= n:
            return None
        conn = int(self.path_lane[j])
        approach = self.town.lanes[conn].predecessors[0]
        a = self.town.lanes[approach]
        stop_s = a.stop_s_m if a.stop_s_m is not None else a.length
        entry = self.path_s[j] - (a.length - stop_s)
        return approach, conn, float(entry - self.path_s[i])

    def _track_standing(self, truth: WorldTruth, dt: float) -> None:
        """How long each vehicle, and the ego, has stood still (stale
        priority claims, a long wait on a minor road)."""
        still = np.asarray(truth.actor_states)[:, 3] < 0.1
        ids = np.asarray(truth.actor_ids)[still].tolist()
        ego_wait = self.standing.get(EGO_ID, 0.0)
        self.standing = {aid: self.standing.get(aid, 0.0) + dt for aid in ids}
        # its own wait counts as the world counts it: on its lane, edging
        # up to the line included, kept while it pulls away there
        lane = int(self.path_lane[self.idx])
        if lane != self._wait_lane:
            self._wait_lane, ego_wait = lane, 0.0
        if truth.ego.speed_mps < self.cfg.right_of_way.standing_mps:
            ego_wait += dt
        self.standing[EGO_ID] = ego_wait

    def _track_stop_arrivals(self, truth: WorldTruth) -> None:
        """Note when each vehicle stops at a stop sign (all-way stop order),
        by the same test the world applies to NPCs."""
        lanes = np.asarray(truth.actor_lanes, dtype=np.int64)
        ids = np.asarray(truth.actor_ids)
        on_stop = np.flatnonzero(
            (lanes >= 0) & self.table.has_stop_sign[np.maximum(lanes, 0)]
        )
        kept: dict[int, tuple[int, float]] = {}
        if len(on_stop):
            st = np.asarray(truth.actor_states)[on_stop]
            lane = lanes[on_stop]
            dist = (
                self.table.stop_s[lane]
                - np.asarray(truth.actor_lane_s)[on_stop]
                - st[:, 4] / 2
            )
            stopped = stopped_at_line(st[:, 3], dist)
            for k, aid in enumerate(ids[on_stop].tolist()):
                before = self.arrivals.get(aid)
                if before is not None and before[0] == lane[k]:
                    kept[aid] = before
                elif stopped[k]:
                    kept[aid] = (int(lane[k]), truth.sim_time_s)
        self.arrivals = kept

    def _occupancy(self, truth: WorldTruth) -> Occupancy:
        """Vehicles on lanes, as the right-of-way rule sees them (built once
        a tick)."""
        if self._occupancy_now is not None:
            return self._occupancy_now
        lanes = np.asarray(truth.actor_lanes)
        st = np.asarray(truth.actor_states)
        s_all = np.asarray(truth.actor_lane_s)
        nxt = np.asarray(truth.actor_next_lanes)
        flags = np.asarray(truth.actor_flags)
        ids = np.asarray(truth.actor_ids)
        occ: Occupancy = {}
        k = np.flatnonzero(lanes >= 0)
        f = flags[k]
        arrival = [self.arrivals.get(aid) for aid in ids[k].tolist()]
        columns = zip(
            ids[k].tolist(),
            lanes[k].tolist(),
            s_all[k].tolist(),
            st[k, 3].tolist(),
            st[k, 4].tolist(),
            nxt[k].tolist(),
            ((f & ActorFlag.GRANTED) != 0).tolist(),
            ((f & ActorFlag.RUNS_RED) != 0).tolist(),
            [math.nan if a is None else a[1] for a in arrival],
            ((f & ActorFlag.STATIC) != 0).tolist(),
            [self.standing.get(aid, 0.0) for aid in ids[k].tolist()],
            strict=True,
        )
        for c in columns:
            add_occupant(occ, self.town, Occupant(*c))
        self._occupancy_now = occ
        return occ

    def _gate(self, truth: WorldTruth, t: float) -> tuple[float, str]:
        """Gap to a stop at the next junction entry (inf: go) and why."""
        self._gate_detail = ""
        nxt = self._next_junction()
        if nxt is None:
            return math.inf, ""
        approach, conn, dist = nxt
        if self._approach != approach:
            self._approach, self.stopped_at = approach, {}
        ego = truth.ego
        front = dist - ego.length_m / 2
        v = ego.speed_mps
        if front > v * v / (2 * 2.0) + 15.0:
            return math.inf, ""
        town = self.town
        rules = self.cfg.right_of_way
        group = town.signal_of_lane.get(approach)
        if group is not None:
            state = int(truth.signal_states[group])
            if must_stop_for_signal(
                state,
                front,
                v,
                committed=False,
                left_turn=town.lanes[conn].turn is TurnKind.LEFT,
                time_left_s=signal_time_left_s(town.signal_groups[group], t, state),
                cfg=rules,
            ):
                return max(front, 0.0), SIGNAL_STOPS[state == int(SignalState.RED)]
        if approach in town.stop_of_lane:
            if approach not in self.stopped_at and stopped_at_line(v, front):
                self.stopped_at[approach] = t
            stopped = self.stopped_at.get(approach, math.nan)
            if stop_sign_pending(True, stopped, t, rules):
                if math.isnan(stopped) and front > -1.0:
                    return max(front, 0.0), "stop sign"
                if not math.isnan(stopped):
                    return max(front, 0.0), "stop sign wait"
        if front < -1.0:
            return math.inf, ""  # already committed into the junction
        lane = town.lanes[approach]
        stop_s = lane.stop_s_m if lane.stop_s_m is not None else lane.length
        me = Occupant(
            EGO_ID,
            approach,
            stop_s - front - ego.length_m / 2,
            v,
            ego.length_m,
            next_lane=conn,
            stopped_at_s=self.stopped_at.get(approach, math.nan),
            standing_s=self.standing.get(EGO_ID, 0.0),
        )
        decision = may_enter(
            town,
            me,
            conn,
            max(front, 0.0),
            np.asarray(truth.signal_states),
            self._occupancy(truth),
            rules,
            ignore=frozenset(self.pass_plan.obstacle_ids)
            if self.pass_plan is not None
            else frozenset(),
        )
        if not decision.go:
            self._gate_detail = decision.reason
            return max(front, 0.0), "yield"
        return math.inf, ""

    # -- passing a blocker -------------------------------------------------------
    def _update_pass(
        self,
        truth: WorldTruth,
        feet: Footprints,
        blocker: int,
        gap: float,
        static_ids: set[int],
        t: float,
        dt: float,
    ) -> None:
        """Keep, drop or make the plan to pass a static blocker."""
        cfg = self.cfg
        here = self.path_s[self.idx]
        plan = self.pass_plan
        if plan is not None:
            if here > plan.finish_s + 2.0:
                self._drop_pass()
            elif here < plan.begin_s + 1.0:
                # not yet moving out: the lanes it borrows must stay clear
                keep = self._margin_s() * cfg.pass_keep_margin_share
                conflict = self._stretch_conflict(truth, plan, keep)
                if conflict:
                    self._drop_pass()
                    self.debug.detail = f"pass dropped: {conflict}"
                    self._pass_retry_at = t + cfg.pass_cancel_wait_s
        standing = truth.ego.speed_mps < 0.2 and blocker in static_ids
        if self.pass_plan is None and standing and gap < cfg.static_jam_m + 3.0:
            self._waited_s += dt
        elif self.pass_plan is not None or truth.ego.speed_mps > 1.0:
            self._waited_s = 0.0
        if (
            self.pass_plan is None
            and blocker in static_ids
            and gap < cfg.pass_plan_within_m
            and truth.ego.speed_mps < cfg.pass_plan_below_mps
            and t >= self._pass_retry_at
        ):
            why = self._plan_pass(truth, feet, blocker, static_ids)
            if why:
                self.debug.detail = why
                self._pass_retry_at = t + cfg.pass_retry_s

    def _drop_pass(self) -> None:
        self.pass_plan = None
        self.offset[:] = 0.0

    def _margin_s(self) -> float:
        """The pass margin, smaller after a long wait (never below its floor)."""
        if self._waited_s > self.cfg.relax_after_s:
            return self.cfg.relaxed_margin_s
        return self.cfg.clearance.margin_s

    def _cluster(
        self, feet: Footprints, blocker: int, static_ids: set[int]
    ) -> tuple[set[int], float, float, float, float] | None:
        """The static blocker and the statics next to it along the path:
        (ids, rear and front path distance, left and right edge offsets)."""
        current = feet.time_s == 0 if feet.time_s is not None else True
        statics = current & np.isin(feet.owner, list(static_ids))
        centres, radii = feet.centres[statics], feet.radii[statics]
        owners = feet.owner[statics]
        if len(centres) == 0:
            return None
        lo_i = self.idx
        hi_i = min(self.idx + 90, len(self.path))
        seg = self.path[lo_i:hi_i]
        d = np.hypot(
            seg[None, :, 0] - centres[:, None, 0], seg[None, :, 1] - centres[:, None, 1]
        )
        nearest = np.argmin(d, axis=1)
        s_c = self.path_s[lo_i + nearest]
        h = self.path_heading[lo_i + nearest]
        rel = centres - seg[nearest]
        o_c = -rel[:, 0] * np.sin(h) + rel[:, 1] * np.cos(h)
        lane_w = self.town.lanes[int(self.path_lane[self.idx])].width_m
        close = np.abs(o_c) - radii < lane_w / 2 + 1.0
        member = close & (owners == blocker)
        if not member.any():
            return None
        changed = True
        while changed:
            lo = float((s_c - radii)[member].min())
            hi = float((s_c + radii)[member].max())
            near = self.cfg.pass_cluster_gap_m
            grown = member | (
                close & (s_c + radii > lo - near) & (s_c - radii < hi + near)
            )
            changed = bool((grown != member).any())
            member = grown
        left = float((o_c + radii)[member].max())
        right = float((o_c - radii)[member].min())
        return set(owners[member].tolist()), lo, hi, left, right

    def _plan_pass(
        self,
        truth: WorldTruth,
        feet: Footprints,
        blocker: int,
        static_ids: set[int],
    ) -> str:
        """Plan a detour round a static cluster; "" when planned, else why not."""
        cfg = self.cfg
        found = self._cluster(feet, blocker, static_ids)
        if found is None:
            return "blocker off the path"
        cluster, lo, hi, left_edge, right_edge = found
        ego = truth.ego
        hl, hw = ego.length_m / 2, ego.width_m / 2
        here = self.path_s[self.idx]
        # out in full as its front reaches the blocker; standing close, as
        # soon as it can (the track check says whether its corner clears)
        start = max(lo - hl - 0.3, here + 0.5 + cfg.pass_min_ramp_m)
        ramp_in = min(cfg.pass_ramp_m, start - here - 0.5)
        at_blocker = min(int(np.searchsorted(self.path_s, lo)), len(self.path_lane) - 1)
        lane = self.town.lanes[int(self.path_lane[at_blocker])]
        options: list[tuple[float, int, bool]] = []  # (side, lane beside, same way)
        if not lane.is_connector:
            for side, beside, same in (
                (1.0, lane.left_id, lane.left_same_direction),
                (-1.0, lane.right_id, lane.right_same_direction),
            ):
                if beside >= 0 and (same or side > 0):
                    options.append((side, beside, same))
            # a free lane of its own direction first, the oncoming lane last
            options.sort(key=lambda o: not o[2])
        else:
            options = [(1.0, -1, False), (-1.0, -1, False)]
        reasons = []
        for side, beside, _same in options:
            need = (
                (left_edge + hw + cfg.pass_clearance_m)
                if side > 0
                else -(right_edge - hw - cfg.pass_clearance_m)
            )
            if beside >= 0:
                room = lane.width_m / 2 + self.town.lanes[beside].width_m - hw - 0.15
            else:
                room = need + 0.3
            if need > room:
                reasons.append("no room beside the blocker")
                continue
            offset = side * min(need + 0.3, room)
            for extra_m in (0.0, 2.5, 5.0):
                plan = _Pass(
                    start,
                    hi + hl + 0.5 + extra_m,
                    ramp_in,
                    cfg.pass_ramp_m,
                    offset,
                    cluster,
                )
                why = self._try_plan(truth, feet, plan, static_ids)
                if not why:
                    self.pass_plan = plan
                    self.offset = plan.profile(self.path_s)
                    return ""
                if not why.startswith("track"):
                    break
            reasons.append(why)
        return "; ".join(reasons) or "no lane to pass in"

    def _try_plan(
        self, truth: WorldTruth, feet: Footprints, plan: _Pass, static_ids: set[int]
    ) -> str:
        """Check a candidate pass: drivable, clear of traffic, and the track
        the ego will drive keeps its side room ("" when fine)."""
        saved = self.offset
        self.offset = plan.profile(self.path_s)
        try:
            here = self.path_s[self.idx]
            s = np.arange(max(plan.begin_s, here), plan.finish_s, 1.0)
            pts, h = self._offset_points(s)
            off = np.interp(s, self.path_s, self.offset)
            stretches = self._borrowed(pts, h, s, off, truth.ego)
            if stretches is None:
                return "the detour leaves the road"
            plan.stretches = stretches
            conflict = self._stretch_conflict(truth, plan, self._margin_s())
            if conflict:
                return conflict
            # the track it will really drive keeps clear of every static thing
            ego = truth.ego
            length = plan.finish_s - here + 5.0
            track = self._track(
                ego.x_m,
                ego.y_m,
                ego.yaw_rad,
                self.cfg.pass_speed_mps,
                ego.steer,
                length,
                1.0,
            )
            statics = np.isin(feet.owner, list(static_ids))
            if feet.time_s is not None:
                statics &= feet.time_s == 0
            hit = box_path_hits(
                track,
                np.arange(len(track), dtype=np.float64),
                ego.length_m / 2,
                ego.width_m / 2,
                feet,
                EGO_ID,
                self.cfg.pass_speed_mps,
                self.cfg.pass_clearance_m * 0.5,
                ignore=~statics,
            )
            if math.isfinite(hit.gap_m):
                return f"track touches {hit.owner}"
            return ""
        finally:
            self.offset = saved

    def _borrowed(
        self,
        pts: np.ndarray,
        h: np.ndarray,
        s: np.ndarray,
        off: np.ndarray,
        ego,
    ) -> list[_Borrow] | None:
        """The stretches of other lanes the detour covers (None where it
        would leave the lanes altogether)."""
        town = self.town
        hw = ego.width_m / 2
        own = set(self.path_lane[self.idx : self.idx + 200].tolist())
        pieces: dict[int, list[tuple[float, float, float]]] = {}
        for p, heading, d, o in zip(pts, h, s, off, strict=True):
            if abs(o) < 0.3:
                continue
            near = town.index.nearby(float(p[0]), float(p[1]), 6.0)
            # the ego's centre and both its sides stand on some lane
            for side in (0.0, hw, -hw):
                q = p + side * np.array([-math.sin(heading), math.cos(heading)])
                if not any(
                    dist < town.lanes[lane].width_m / 2 + 0.3
                    for lane, _, _, dist in town.index.nearby(
                        float(q[0]), float(q[1]), 6.0
                    )
                ):
                    return None
            for lane_id, lane_s, _, dist in near:
                if lane_id in own or dist > town.lanes[lane_id].width_m / 2 + hw - 0.2:
                    continue
                diff = abs(
                    float(wrap_angle(town.lanes[lane_id].heading_at(lane_s) - heading))
                )
                pieces.setdefault(lane_id, []).append((lane_s, d, diff))
        out = []
        for lane_id, items in pieces.items():
            diff = float(np.median([i[2] for i in items]))
            relation = (
                Relation.SAME
                if diff < math.radians(60)
                else Relation.ONCOMING
                if diff > math.radians(120)
                else Relation.CROSSING
            )
            out.append(
                _Borrow(
                    lane_id,
                    min(i[0] for i in items),
                    max(i[0] for i in items),
                    min(i[1] for i in items),
                    max(i[1] for i in items),
                    relation,
                )
            )
        return out

    def _stretch_conflict(self, truth: WorldTruth, plan: _Pass, margin_s: float) -> str:
        """Who would meet the pass on a stretch it borrows ("" when none)."""
        here = self.path_s[self.idx]
        v = truth.ego.speed_mps
        states = np.asarray(truth.signal_states)
        left = self._signal_left(truth)
        occupancy = self._occupancy(truth)
        ignore = frozenset(plan.obstacle_ids)
        for b in plan.stretches:
            # timed from where the ego is now, pulling up to its pass speed
            stretch = Stretch(
                b.lane,
                b.s0_m,
                b.s1_m,
                self._ego_time(b.d0_m - here, v),
                self._ego_time(b.d1_m - here + truth.ego.length_m, v),
                b.relation,
            )
            occ = stretch_conflict(
                self.town,
                stretch,
                occupancy,
                states,
                left,
                self.cfg.right_of_way,
                self.cfg.clearance,
                ignore=ignore,
                margin_s=margin_s,
            )
            if occ is not None:
                return f"{occ.key} on lane {b.lane} meets the pass"
        return ""

    def _ego_time(self, distance_m: float, v: float) -> float:
        """When the ego, pulling up to its pass speed, has covered ``distance_m``."""
        cfg = self.cfg
        return time_to_cover(
            max(distance_m, 0.0),
            min(v, cfg.pass_speed_mps),
            cfg.pass_speed_mps,
            cfg.comfort_accel_mps2,
        )

    def _signal_left(self, truth: WorldTruth) -> np.ndarray:
        """How long each signal group keeps its state, by its cycle (0 where
        a scenario holds it off its cycle)."""
        t = truth.sim_time_s
        return np.array(
            [
                signal_time_left_s(g, t, int(truth.signal_states[g.id]))
                for g in self.town.signal_groups
            ]
        )
