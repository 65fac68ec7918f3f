"""The privileged expert driver: the score upper bound and the teacher.

It reads ``sim/truth`` (every actor's pose, lane, intention, signal states)
and the HD map, and drives the route the way a careful human would:

1. follow the route's lanes (pure pursuit on a look-ahead point),
2. keep its distance to anything in its path, including cars about to
   cross it (IDM on a swept corridor with predicted footprints),
3. stop for red and yellow lights it can stop for, stop fully at stop
   signs (Leaderboard 1.0 needs speed < 0.1 m/s),
4. enter a junction only when no car that is inside it, holds right of
   way, or is about to arrive will be in a conflict zone while it passes,
   and its exit has room,
5. pass a static blocker (broken-down or double-parked car, construction
   zone) through a free same-direction lane, or through the opposite lane
   when the oncoming lane is clear for the time the pass needs,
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
from services.driving.control import pedals_for_accel
from services.driving.corridor import (
    SAMPLE_Q_M,
    Footprints,
    footprints,
    path_hits,
    predict_along_lanes,
    predict_straight,
)
from services.driving.geometry import cumulative_length
from services.driving.kinematics import (
    EGO_WHEELBASE_M,
    EgoParams,
    IDMParams,
    idm_accel,
    look_ahead_speed,
    pure_pursuit_steer,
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


@dataclass(frozen=True)
class ExpertConfig:
    """Driving style of the expert."""

    speed_factor: float = 0.95
    """Share of the speed limit it aims for."""
    headway_s: float = 1.3
    jam_m: float = 3.0
    """Bumper gap kept when stopped behind something [m]."""
    static_jam_m: float = 8.0
    """Bumper gap kept behind a static blocker, room to steer around it [m]."""
    comfort_accel_mps2: float = 2.5
    comfort_decel_mps2: float = 3.5
    corridor_margin_m: float = 0.35
    """Added to its half width when sweeping its path [m]."""
    right_of_way: RightOfWayConfig = field(
        default_factory=lambda: RightOfWayConfig(stop_wait_s=1.2)
    )
    """The junction rule NPCs follow too; the expert stands a little longer
    at stop signs."""
    pass_speed_mps: float = 5.0
    """Speed while passing a blocker."""
    pass_gap_s: float = 4.0
    """Extra time the oncoming lane must stay clear beyond the pass itself."""
    kerb_speed_mps: float = 6.0
    """Speed cap with a pedestrian within 3.5 m of the path."""
    max_speed_mps: float = 20.0

    def idm(self, jam_m: float) -> IDMParams:
        """Its car following, keeping ``jam_m`` at a standstill."""
        return IDMParams(
            self.comfort_accel_mps2, self.comfort_decel_mps2, self.headway_s, jam_m
        )


@dataclass
class ExpertDebug:
    """Why the expert did what it did (for logs and tests)."""

    target_speed_mps: float = 0.0
    accel_mps2: float = 0.0
    reason: str = ""
    blocker: int = -1
    passing: bool = False
    detail: str = ""
    """What the junction rule said when it held the expert back."""


@dataclass
class _Pass:
    start_s: float
    end_s: float
    offset_m: float
    obstacle_ids: set[int] = field(default_factory=set)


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
        self.path_heading = np.arctan2(d[:, 1], d[:, 0])
        self.offset = np.zeros(len(pts))
        self.idx = 0
        self.pass_plan: _Pass | None = None
        self.stopped_at: dict[int, float] = {}
        """When the ego stopped at the stop line of the approach it is on."""
        self._approach = -1
        self.arrivals: dict[int, tuple[int, float]] = {}
        """Actor id -> (lane, time) it stopped at that lane's stop sign."""
        self.route_key = (truth.route_id, tuple(lanes))

    def _locate(self, x: float, y: float) -> None:
        lo = max(self.idx - 5, 0)
        hi = min(self.idx + 80, len(self.path))
        d = np.hypot(self.path[lo:hi, 0] - x, self.path[lo:hi, 1] - y)
        self.idx = lo + int(np.argmin(d))

    def _path_points(self, ds: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Points (with the pass offset) ``ds`` ahead of the ego's path position."""
        s = np.clip(self.path_s[self.idx] + ds, 0.0, self.path_s[-1])
        x = np.interp(s, self.path_s, self.path[:, 0])
        y = np.interp(s, self.path_s, self.path[:, 1])
        h = np.interp(s, self.path_s, np.unwrap(self.path_heading))
        off = np.interp(s, self.path_s, self.offset)
        x = x - np.sin(h) * off
        y = y + np.cos(h) * off
        return np.column_stack((x, y)), h, s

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
        q = SAMPLE_Q_M
        samples, sample_h, sample_s = self._path_points(q)
        feet = self._footprints(truth)
        ids = np.asarray(truth.actor_ids)
        flags = np.asarray(truth.actor_flags)
        static_ids = set(ids[(flags & ActorFlag.STATIC) != 0].tolist())
        self._track_stop_arrivals(truth)
        ignore = None
        if self.pass_plan is not None and self.pass_plan.obstacle_ids:
            ignore = np.isin(feet.owner, list(self.pass_plan.obstacle_ids))[None, :]
        hits = path_hits(
            np.array([[ego.x_m, ego.y_m]]),
            np.array([ego.yaw_rad]),
            np.array([EGO_ID]),
            samples[None],
            sample_h[None],
            np.array([ego.width_m / 2 + self.cfg.corridor_margin_m]),
            feet,
            q,
            ignore=ignore,
            speed=np.array([v]),
        )
        gap = float(hits.q_m[0] - ego.length_m / 2)
        lead_v = max(float(hits.speed_along_mps[0]), 0.0)
        blocker = int(hits.owner[0])
        reason = "free"
        if math.isfinite(gap):
            reason = f"following {blocker}"
        # pass a static blocker
        if self.pass_plan is None and blocker in static_ids and gap < 30.0 and v < 6.0:
            self._plan_pass(truth, feet, blocker, static_ids)
        if (
            self.pass_plan is not None
            and self.path_s[self.idx] > self.pass_plan.end_s + 5.0
        ):
            self.pass_plan = None
            self.offset[:] = 0.0
        elif (
            self.pass_plan is not None
            and blocker >= 0
            and blocker not in static_ids
            and gap < 25.0
            and self.path_s[self.idx] < self.pass_plan.start_s + 4.0
        ):
            # something came into the lane we meant to borrow: stay in our lane
            self.pass_plan = None
            self.offset[:] = 0.0
        # speed target from limits and curves ahead
        lanes_k = self.path_lane[
            np.clip(np.searchsorted(self.path_s, sample_s), 0, len(self.path_s) - 1)
        ]
        caps = np.minimum(
            self.table.speed_cap[lanes_k] * self.cfg.speed_factor,
            self.cfg.max_speed_mps,
        )
        if self.pass_plan is not None:
            caps = np.minimum(caps, self.cfg.pass_speed_mps)
        v0 = float(look_ahead_speed(caps, q, caps[0]))
        if self._pedestrian_near(truth, samples):
            v0 = min(v0, self.cfg.kerb_speed_mps)
        # junction gate and signals
        stop_gap, why = self._gate(truth, t)
        # wait far enough behind a static blocker to steer around it later
        jam = self.cfg.static_jam_m if blocker in static_ids else self.cfg.jam_m
        if stop_gap < gap:
            gap, lead_v, jam, reason = stop_gap, 0.0, 0.5, why
        acc = float(
            idm_accel(
                np.array([v]),
                np.array([v0]),
                np.array([gap]),
                np.array([v - lead_v]),
                self.cfg.idm(jam),
            )[0]
        )
        if (gap < 0.5 and v < 0.5) or reason == "stop sign wait":
            acc = min(acc, -2.0)  # stand still (at a stop sign: for the whole wait)
        # lateral: pure pursuit on the (offset) path
        ld = float(np.clip(3.0 + 0.45 * v, 4.0, 11.0))
        target, _, _ = self._path_points(np.array([ld]))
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
        self.debug = ExpertDebug(
            v0, acc, reason, blocker, self.pass_plan is not None, self._gate_detail
        )
        return self._actuate(acc, v, steer)

    @staticmethod
    def _actuate(acc: float, v: float, steer: float) -> Control:
        pedals = pedals_for_accel(acc, v)
        return Control(steer=steer, throttle=pedals.throttle, brake=pedals.brake)

    # -- perception from truth -------------------------------------------------
    def _footprints(self, truth: WorldTruth) -> Footprints:
        """Every actor now, and moving ones where they will shortly be: along
        their lanes, or straight on off the lane graph."""
        st = np.asarray(truth.actor_states, dtype=np.float64)
        ids = np.asarray(truth.actor_ids, dtype=np.int64)
        now = footprints(
            ids, st[:, 0], st[:, 1], st[:, 2], st[:, 3], st[:, 4], st[:, 5]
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
        )
        straight = predict_straight(
            ids[off],
            st[off, 0],
            st[off, 1],
            st[off, 2],
            st[off, 3],
            st[off, 4],
            st[off, 5],
        )
        return Footprints.join(now, along, straight)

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
        """Vehicles on lanes, as the right-of-way rule sees them."""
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
            strict=True,
        )
        for c in columns:
            add_occupant(occ, self.town, Occupant(*c))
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
                return max(front, 0.0), (
                    "red light" if state == int(SignalState.RED) else "yellow light"
                )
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
        )
        decision = may_enter(
            town,
            me,
            conn,
            max(front, 0.0),
            np.asarray(truth.signal_states),
            self._occupancy(truth),
            rules,
        )
        if not decision.go:
            self._gate_detail = decision.reason
            return max(front, 0.0), "yield"
        return math.inf, ""

    # -- passing a blocker -------------------------------------------------------
    def _plan_pass(
        self, truth: WorldTruth, feet: Footprints, blocker: int, static_ids: set[int]
    ) -> None:
        """Plan a lateral detour around a static cluster if a lane is free for it."""
        lane_id = int(self.path_lane[self.idx])
        lane = self.town.lanes[lane_id]
        if lane.is_connector:
            return
        current = (
            feet.time_s == 0
            if feet.time_s is not None
            else np.ones(len(feet.radii), bool)
        )
        statics = current & np.isin(feet.owner, list(static_ids))
        centres = feet.centres[statics]
        owners = feet.owner[statics]
        if len(centres) == 0:
            return
        # path s of each static circle near the path
        d = np.hypot(
            self.path[None, :, 0] - centres[:, None, 0],
            self.path[None, :, 1] - centres[:, None, 1],
        )
        nearest = np.argmin(d, axis=1)
        close = d[np.arange(len(centres)), nearest] < lane.width_m / 2 + 1.2
        s_obs = self.path_s[nearest]
        here = self.path_s[self.idx]
        block_s = s_obs[(owners == blocker) & close]
        if len(block_s) == 0:
            return
        lo, hi = float(block_s.min()), float(block_s.max())
        cluster = set(owners[(owners == blocker)].tolist())
        # grow the cluster with statics following closely along the path
        changed = True
        while changed:
            changed = False
            for k in np.flatnonzero(close & (s_obs > lo - 8.0) & (s_obs < hi + 8.0)):
                if int(owners[k]) not in cluster or s_obs[k] < lo or s_obs[k] > hi:
                    cluster.add(int(owners[k]))
                    lo, hi = min(lo, float(s_obs[k])), max(hi, float(s_obs[k]))
                    changed = True
        start = max(here + 2.0, lo - 14.0)
        end = hi + 12.0
        options = [
            (1.0, lane.left_id, lane.left_same_direction),
            (-1.0, lane.right_id, lane.right_same_direction),
        ]
        # a free lane of our own direction first; the oncoming lane last
        options.sort(key=lambda o: not o[2])
        for side, target, same in options:
            if target < 0:
                continue
            if not same and side < 0:
                continue
            offset = side * (lane.width_m if same else lane.width_m * 0.95)
            if not self._pass_clear(truth, target, same, start, end):
                continue
            ramp = 10.0
            s = self.path_s
            rise = np.clip((s - (start - ramp)) / ramp, 0.0, 1.0)
            fall = np.clip(((end + ramp) - s) / ramp, 0.0, 1.0)
            profile = np.minimum(rise, fall)
            self.offset = offset * (0.5 - 0.5 * np.cos(np.pi * profile))
            self.pass_plan = _Pass(start, end, offset, cluster)
            return

    def _pass_clear(
        self,
        truth: WorldTruth,
        target_lane: int,
        same_direction: bool,
        start: float,
        end: float,
    ) -> bool:
        """Whether the lane to borrow stays free for the whole pass.

        Oncoming cars are timed at the speed they will reach (the limit), not
        the speed they have now, and cars still in the junction feeding the
        oncoming lane count too.
        """
        lanes = np.asarray(truth.actor_lanes)
        st = np.asarray(truth.actor_states)
        s_all = np.asarray(truth.actor_lane_s)
        flags = np.asarray(truth.actor_flags)
        nxt = np.asarray(truth.actor_next_lanes)
        ego = truth.ego
        here = self.path_s[self.idx]
        pass_time = (end - here) / self.cfg.pass_speed_mps + 2.0
        need = pass_time + self.cfg.pass_gap_s
        target = self.town.lanes[target_lane]
        limit = target.speed_limit_mps
        p_end = self.path[min(np.searchsorted(self.path_s, end), len(self.path) - 1)]
        s_end_on_target, _ = target.centre.project(float(p_end[0]), float(p_end[1]))
        s_ego_on_target, _ = target.centre.project(ego.x_m, ego.y_m)
        for k in np.flatnonzero(lanes == target_lane):
            if flags[k] & ActorFlag.STATIC:
                if (
                    math.hypot(st[k, 0] - ego.x_m, st[k, 1] - ego.y_m)
                    < (end - here) + 5.0
                ):
                    return False
                continue
            if same_direction:
                if -25.0 < s_all[k] - s_ego_on_target < (end - here) + 10.0:
                    return False
                continue
            if s_all[k] > s_ego_on_target + 5.0:
                continue  # already behind us
            dist = s_end_on_target - s_all[k]
            if dist < 40.0 or dist / max(st[k, 3], 0.8 * limit, 0.1) < need:
                return False
        if not same_direction:
            # cars in (or about to enter) the junction that feeds the oncoming lane
            for pred in target.predecessors:
                feeders = [pred, *list(self.town.lanes[pred].predecessors)]
                for lane_id in feeders:
                    lane = self.town.lanes[lane_id]
                    for k in np.flatnonzero(lanes == lane_id):
                        if lane_id != pred and nxt[k] != pred:
                            continue
                        dist = (lane.length - s_all[k]) + (
                            self.town.lanes[pred].length if lane_id != pred else 0.0
                        )
                        dist += s_end_on_target
                        if dist / max(st[k, 3], 0.8 * limit, 0.1) < need:
                            return False
        return True
