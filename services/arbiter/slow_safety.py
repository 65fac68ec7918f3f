"""The slow safety controller: carries out one slow-system decision.

A decision names a manoeuvre of ``services.slow_llm.decisions.DECISION_TABLE``
(lateral target, speed cap, how it ends). The controller

- lays a reference line along the car's lane centre from the HD map
  (following the route plan through junctions), or along the plan's
  waypoints when the car is off the map, and shifts it sideways by a
  smooth offset profile: within the lane for a nudge, to the centre of
  the neighbouring lane for a lane change, into the oncoming lane and back
  for an overtake;
- drives it at no more than ``max_speed_mps`` (5 m/s) and the manoeuvre's
  own cap, with the relaxed clearances of :class:`SlowSafetyConfig`, but
  with the fast controller's collision rules (``emergency_gap``,
  ``predicted_collision``, ``idm_follow``) on that path, so it always
  brakes for a predicted collision within its horizon, and the fast
  controller's light and stop-sign rules where the map has a light or a
  sign at the junction ahead (a PROCEED through a junction stops at its
  red);
- moves into another lane only while that lane is perceived clear: for an
  overtake, no oncoming object may reach the point where the car is back
  in its lane before the pass is over plus ``pass_gap_s``; until the car
  is committed (its front beside the obstacle) it re-checks every tick;
- aborts (and stops) when the way closes: the target lane closes before
  it is committed, or it has stood ``blocked_abort_s`` unable to go on;
- reports the decision completed when its condition holds: the obstacle
  passed by ``pass_margin_m`` and the car on its target line, or the
  progress of ``min_progress_m`` driven and the car out of any junction
  (the planner takes over badly halfway through a turn). Its duration is
  the handoff's.
"""

from __future__ import annotations

import enum
import itertools
import math
from dataclasses import dataclass, field

import numpy as np

from schemas.llm import Decision
from schemas.planner import Plan
from services.arbiter.config import FastSafetyConfig, SlowSafetyConfig
from services.arbiter.modes import SlowStatus
from services.arbiter.occupancy import Detections, EgoPath, occupancy
from services.arbiter.route_guard import route_successor
from services.arbiter.safety import (
    Constraint,
    Rule,
    Scene,
    binding,
    emergency_gap,
    idm_follow,
    predicted_collision,
)
from services.arbiter.tracking import Actuation, LateralTracker, SpeedTracker, actuate
from services.driving.geometry import Polyline, to_local, to_world
from services.driving.kinematics import EGO_LENGTH_M, EGO_WIDTH_M
from services.driving.road import Lane, Town
from services.slow_llm.decisions import DECISION_TABLE, Lateral, Manoeuvre

__all__ = [
    "Holder",
    "Phase",
    "SlowController",
    "SlowResult",
    "lane_clear",
    "offset_profile",
    "reference_line",
]

HALF_LENGTH_M = EGO_LENGTH_M / 2
PATH_AHEAD_M = 40.0
"""Length of the offset path handed to the tracker and the collision rules."""
COLLISION_RULES = frozenset(
    {Rule.EMERGENCY_GAP, Rule.PREDICTED_COLLISION, Rule.IDM_FOLLOW}
)


class Phase(enum.StrEnum):
    """Progress of a manoeuvre."""

    WAIT_CLEAR = "wait_clear"
    """Standing until the lane to move into is clear."""
    MOVE = "move"
    """Following the offset line."""


@dataclass
class Holder:
    """The obstacle being passed: its span along the reference line."""

    s_lo: float
    s_hi: float


@dataclass(frozen=True)
class SlowResult:
    """One tick of the slow controller."""

    actuation: Actuation
    status: SlowStatus
    rule: str
    reason: str
    target_speed_mps: float
    offset_m: float
    """Lateral target at the car's position, left of the reference line."""


def offset_profile(knots: list[tuple[float, float]], s: np.ndarray) -> np.ndarray:
    """Lateral offset at ``s`` through ``knots`` (s, offset), with cosine
    blends between them and constant values outside."""
    s = np.asarray(s, dtype=np.float64)
    out = np.full(s.shape, knots[0][1])
    for (s0, o0), (s1, o1) in itertools.pairwise(knots):
        if s1 <= s0:
            out = np.where(s >= s1, o1, out)
            continue
        u = np.clip((s - s0) / (s1 - s0), 0.0, 1.0)
        blend = o0 + (o1 - o0) * (0.5 - 0.5 * np.cos(np.pi * u))
        out = np.where(s >= s0, blend, out)
    return out


def reference_line(
    town: Town,
    lane: Lane,
    s_m: float,
    route_xy: np.ndarray,
    back_m: float = 10.0,
    ahead_m: float = 140.0,
) -> Polyline:
    """The lane centre from ``back_m`` behind to ``ahead_m`` ahead, taking
    at each lane end the successor nearest the route plan."""
    route = np.asarray(route_xy, dtype=np.float64).reshape(-1, 2)
    chunks = [lane.position(np.arange(max(s_m - back_m, 0.0), lane.length, 1.0))]
    covered = lane.length - s_m
    cur = lane
    for _ in range(16):
        if covered >= ahead_m or not cur.successors:
            break
        nxt = route_successor(town, cur, route)
        assert nxt is not None
        cur = nxt
        chunks.append(cur.position(np.arange(0.0, cur.length, 1.0)))
        covered += cur.length
    chunks.append(cur.position(np.array([cur.length])))
    pts = np.vstack(chunks)
    keep = np.concatenate(([True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > 0.2))
    return Polyline(pts[keep])


def _in_junction(town: Town | None, pose: tuple[float, float, float]) -> bool:
    """Whether the car stands on a junction connector (False off the map)."""
    if town is None:
        return False
    place = town.locate(*pose)
    return place is not None and town.lanes[place[0]].is_connector


def _waypoint_line(plan: Plan, pose: tuple[float, float, float]) -> Polyline:
    path = EgoPath.from_waypoints(plan.waypoints_m, 60.0)
    pts = np.vstack(([-10.0, 0.0], path.points))
    return Polyline(to_world(pts, *pose))


def lane_clear(
    det: Detections,
    pose: tuple[float, float, float],
    ref: Polyline,
    *,
    s_ego: float,
    speed_mps: float,
    target_offset_m: float,
    lane_width_m: float,
    oncoming: bool,
    s_return: float,
    pass_speed_mps: float,
    cfg: SlowSafetyConfig,
) -> tuple[bool, str]:
    """Whether the lane at ``target_offset_m`` beside the reference line is
    perceived clear for the manoeuvre, and why not."""
    if len(det) == 0:
        return True, ""
    world = to_world(det.xy, *pose)
    need_s = max(s_return - s_ego, 0.0) / max(pass_speed_mps, 0.5) + cfg.pass_gap_s
    for k in range(len(det)):
        s, lat = ref.project(float(world[k, 0]), float(world[k, 1]))
        if abs(lat - target_offset_m) > lane_width_m / 2 + det.width[k] / 2:
            continue
        heading = float(det.yaw[k]) + pose[2] - float(ref.heading_at(s))
        along = det.speed[k] * math.cos(heading)
        standing = det.speed[k] < 0.5
        if oncoming:
            if s < s_ego - HALF_LENGTH_M - 2.0:
                continue  # already behind the car
            if standing or along > 0.0:
                if s < s_return + 5.0:
                    return False, "something stands or drives in the oncoming lane"
                continue
            closing = max(-along, cfg.oncoming_min_speed_mps)
            if s < s_return or (s - s_return) / closing < need_s:
                return False, "oncoming traffic"
        else:
            gap = s - s_ego
            if -cfg.lane_check_back_m < gap < EGO_LENGTH_M + 8.0:
                return False, "the target lane is occupied beside the car"
            closing_s = -gap / max(along - speed_mps, 0.1)
            behind = gap <= -cfg.lane_check_back_m and along > speed_mps
            if behind and closing_s < cfg.pass_gap_s + 2.0:
                return False, "a car comes up fast in the target lane"
    return True, ""


@dataclass
class _Run:
    """The decision being carried out."""

    decision: Decision
    m: Manoeuvre
    ref: Polyline
    lane_width_m: float
    target_offset_m: float
    start_s: float
    start_offset_m: float
    started_s: float
    holder: Holder | None
    phase: Phase
    oncoming: bool = False
    shift_s: float = 0.0
    shift_offset_m: float = 0.0
    blocked_since_s: float | None = None
    committed: bool = False
    notes: list[str] = field(default_factory=list)
    town: Town | None = None
    """The lane model, to tell when the car is inside a junction."""


class SlowController:
    """Executes one decision at a time (stateful: the run and its PIDs)."""

    def __init__(
        self, cfg: SlowSafetyConfig | None = None, fast: FastSafetyConfig | None = None
    ) -> None:
        self.cfg = cfg or SlowSafetyConfig()
        c = self.cfg
        base = fast or FastSafetyConfig()
        # the fast collision rules with the relaxed margins of the slow system
        self.rules_cfg = base.model_copy(
            update={
                "clearance_m": c.clearance_m,
                "pedestrian_clearance_m": c.pedestrian_clearance_m,
                "min_gap_m": c.min_gap_m,
                "idm_jam_m": c.jam_m,
                "static_jam_m": c.jam_m,
                "max_speed_mps": c.max_speed_mps,
            }
        )
        self.horizons = (0.0, *(h for h in base.horizons_s if h <= c.horizon_s))
        self.lateral = LateralTracker(c.lateral_pid, 0.0, c.lookahead_m, c.lookahead_m)
        self.speed = SpeedTracker(c.longitudinal_pid)
        self.run: _Run | None = None

    # -- starting ----------------------------------------------------------------------
    def start(
        self,
        decision: Decision,
        *,
        town: Town | None,
        pose: tuple[float, float, float],
        route_xy: np.ndarray,
        plan: Plan,
        holder_xy: tuple[float, float] | None,
        holder_length_m: float,
        sim_time_s: float,
    ) -> str:
        """Begin ``decision``; returns an error text when it cannot be done."""
        m = DECISION_TABLE[decision]
        self.lateral.reset()
        self.speed.reset()
        self.run = None
        place = town.locate(pose[0], pose[1], pose[2]) if town is not None else None
        width, target, oncoming = 3.5, 0.0, False
        if place is not None and town is not None:
            lane = town.lanes[place[0]]
            ref = reference_line(town, lane, place[1], route_xy)
            width = lane.width_m
            if m.lateral in (
                Lateral.LANE_LEFT,
                Lateral.LANE_RIGHT,
                Lateral.OPPOSITE_PASS,
            ):
                left = m.lateral is not Lateral.LANE_RIGHT
                nid = lane.left_id if left else lane.right_id
                same = lane.left_same_direction if left else lane.right_same_direction
                if nid < 0:
                    return f"no lane on the {'left' if left else 'right'}"
                if (m.lateral is Lateral.OPPOSITE_PASS) == same:
                    return "the lane beside runs the wrong way for this decision"
                spacing = (width + town.lanes[nid].width_m) / 2
                target = spacing if left else -spacing
                oncoming = m.lateral is Lateral.OPPOSITE_PASS
        else:
            if m.lateral not in (Lateral.KEEP, Lateral.OFFSET):
                return "the car is off the map: no lane to move into"
            ref = _waypoint_line(plan, pose)
        if m.lateral is Lateral.OFFSET:
            room = max((width - EGO_WIDTH_M) / 2 + 0.5, 0.0)
            target = float(np.clip(m.offset_m, -room, room))
        s0, o0 = ref.project(pose[0], pose[1])
        holder = None
        away = False
        if holder_xy is not None:
            sh, oh = ref.project(*holder_xy)
            if sh > s0:
                holder = Holder(sh - holder_length_m / 2, sh + holder_length_m / 2)
            # beside the car's line, on the side it moves away from: the move
            # needs no room before it (the path's collision rules still judge it)
            away = (oh - o0) * (target - o0) < 0.0 and abs(oh - o0) > EGO_WIDTH_M / 2
        room = (holder.s_lo - s0 - HALF_LENGTH_M) if holder is not None else np.inf
        if abs(target - o0) > 1.0 and room < self.cfg.min_room_m and not away:
            return (
                f"the obstacle is {max(room, 0.0):.1f} m ahead: too close to "
                "steer round"
            )
        needs_clear = m.lateral in (
            Lateral.LANE_LEFT,
            Lateral.LANE_RIGHT,
            Lateral.OPPOSITE_PASS,
        )
        self.run = _Run(
            decision=decision,
            m=m,
            ref=ref,
            lane_width_m=width,
            target_offset_m=target,
            start_s=s0,
            start_offset_m=o0,
            started_s=sim_time_s,
            holder=holder,
            phase=Phase.WAIT_CLEAR if needs_clear else Phase.MOVE,
            oncoming=oncoming,
            shift_s=s0,
            shift_offset_m=o0,
            town=town,
        )
        return ""

    def stop(self) -> None:
        """Forget the running decision."""
        self.run = None

    # -- the tick ----------------------------------------------------------------------
    def knots(self, run: _Run) -> list[tuple[float, float]]:
        """The offset profile of the run as it stands now."""
        c, m = self.cfg, run.m
        s0, o0, target = run.shift_s, run.shift_offset_m, run.target_offset_m
        if m.lateral is Lateral.KEEP:
            return [(s0, o0), (s0 + c.nudge_ramp_m, 0.0)]
        ramp = c.nudge_ramp_m if m.lateral is Lateral.OFFSET else c.ramp_m
        if run.holder is not None:
            # shifted before the car's front reaches the obstacle
            ramp = min(ramp, max(run.holder.s_lo - HALF_LENGTH_M - s0, 4.0))
        knots = [(s0, o0), (s0 + ramp, target)]
        if m.lateral in (Lateral.OFFSET, Lateral.OPPOSITE_PASS) and run.holder:
            back = self.return_start(run)
            back = max(back, s0 + ramp)
            back_ramp = (
                c.nudge_ramp_m if m.lateral is Lateral.OFFSET else c.return_ramp_m
            )
            knots += [(back, target), (back + back_ramp, 0.0)]
        return knots

    def return_start(self, run: _Run) -> float:
        """Where the car begins to move back: its rear clear of the obstacle
        by ``return_margin_m`` (the decision completes later, at
        ``pass_margin_m``)."""
        assert run.holder is not None
        return run.holder.s_hi + HALF_LENGTH_M + self.cfg.return_margin_m

    def _extend_holder(
        self, run: _Run, det: Detections, pose: tuple[float, float, float]
    ) -> None:
        if run.holder is None or len(det) == 0:
            return
        world = to_world(det.xy, *pose)
        c, h = self.cfg, run.holder
        spans = []
        for k in np.flatnonzero(det.speed < 0.5):
            s, lat = run.ref.project(float(world[k, 0]), float(world[k, 1]))
            if abs(lat) <= run.lane_width_m / 2 + det.width[k] / 2:
                half = max(det.length[k], det.width[k]) / 2
                spans.append((s - half, s + half))
        grown = True
        while grown:  # standing things that follow closely pass as one
            grown = False
            for lo, hi in spans:
                touches = (
                    lo <= h.s_hi + c.cluster_gap_m and hi >= h.s_lo - c.cluster_gap_m
                )
                if touches and (lo < h.s_lo or hi > h.s_hi):
                    h.s_lo, h.s_hi = min(h.s_lo, lo), max(h.s_hi, hi)
                    grown = True

    def step(
        self,
        plan: Plan,
        pose: tuple[float, float, float],
        speed_mps: float,
        sim_time_s: float,
        traffic: Constraint | None = None,
    ) -> SlowResult:
        """The control for this tick, and whether the decision is over.

        ``traffic`` is the fast controller's light or stop-sign constraint
        at a junction the map has one at: a manoeuvre obeys it too."""
        run = self.run
        v = max(speed_mps, 0.0)
        if run is None:
            return SlowResult(
                actuate(-3.0, v, 0.0),
                SlowStatus.ABORTED,
                "slow_none",
                "no decision",
                0.0,
                0.0,
            )
        c, m = self.cfg, run.m
        det = Detections.from_rows(plan.objects, self.rules_cfg.min_object_score)
        s_ego, lat = run.ref.project(pose[0], pose[1])
        self._extend_holder(run, det, pose)
        passed = run.holder is None or (
            s_ego - HALF_LENGTH_M >= run.holder.s_hi + m.pass_margin_m
        )
        v_cap = min(m.target_speed_mps, c.max_speed_mps)
        rule = "slow_follow"
        reason = ""
        # the lane to move into must be clear until the car is committed
        if run.phase is Phase.WAIT_CLEAR or (
            run.target_offset_m != 0.0
            and not run.committed
            and m.lateral is not Lateral.OFFSET
        ):
            s_return = (
                self.return_start(run) + c.return_ramp_m
                if run.holder is not None
                else s_ego + c.ramp_m
            )
            clear, why = lane_clear(
                det,
                pose,
                run.ref,
                s_ego=s_ego,
                speed_mps=v,
                target_offset_m=run.target_offset_m,
                lane_width_m=run.lane_width_m,
                oncoming=run.oncoming,
                s_return=s_return,
                pass_speed_mps=v_cap,
                cfg=c,
            )
            if run.phase is Phase.WAIT_CLEAR:
                if clear:
                    run.phase = Phase.MOVE
                    if abs(lat - run.start_offset_m) < 0.3:
                        run.shift_s, run.shift_offset_m = s_ego, lat
                    run.blocked_since_s = None
                else:
                    if run.blocked_since_s is None:
                        run.blocked_since_s = sim_time_s
                    if sim_time_s - run.blocked_since_s >= c.blocked_abort_s:
                        return self._abort(f"{why} for {c.blocked_abort_s:g} s", v)
                    v_cap, rule, reason = 0.0, "slow_wait_clear", why
            elif not clear:
                # closed before the car is committed: stand where it is and
                # wait for the lane again (the wait counts towards the abort)
                run.phase = Phase.WAIT_CLEAR
                run.blocked_since_s = sim_time_s
                v_cap, rule, reason = 0.0, "slow_wait_clear", why
        if not run.committed and run.phase is Phase.MOVE:
            front = s_ego + HALF_LENGTH_M
            beside = run.holder is not None and front >= run.holder.s_lo
            shifted = abs(lat - run.target_offset_m) < 1.0
            run.committed = beside or (run.holder is None and shifted)
        # completion
        progress = s_ego - run.start_s
        on_line = (
            abs(
                lat
                - (
                    run.target_offset_m
                    if m.lateral in (Lateral.LANE_LEFT, Lateral.LANE_RIGHT)
                    else 0.0
                )
            )
            < c.done_offset_m
        )
        if m.decision is not Decision.STOP and run.phase is Phase.MOVE:
            done = False
            if m.lateral is Lateral.KEEP:
                # the distance driven ends it out of a junction, never in one:
                # the planner takes over badly halfway through a turn
                done = (
                    m.min_progress_m > 0
                    and progress >= m.min_progress_m
                    and not _in_junction(run.town, pose)
                ) or (run.holder is not None and passed)
            elif run.holder is not None:
                done = passed and on_line
            elif m.lateral in (Lateral.LANE_LEFT, Lateral.LANE_RIGHT):
                done = on_line
            if done:
                return SlowResult(
                    actuate(0.0, v, 0.0),
                    SlowStatus.COMPLETED,
                    "slow_done",
                    f"{m.decision.value} done after {progress:.1f} m",
                    v_cap,
                    0.0,
                )
        if m.decision is Decision.STOP:
            v_cap, rule = 0.0, "slow_stop"
        # the offset path in the ego frame
        knots = self.knots(run)
        s_path = s_ego + np.arange(1.0, PATH_AHEAD_M, 1.0)
        offsets = offset_profile(knots, s_path)
        centre = run.ref.position(s_path)
        heading = np.asarray(run.ref.heading_at(s_path), dtype=np.float64)
        normal = np.column_stack((-np.sin(heading), np.cos(heading)))
        world = centre + offsets[:, None] * normal
        local = to_local(world, *pose)
        local = local[local[:, 0] > 0.3]
        path = EgoPath(np.vstack(([0.0, 0.0], local))) if len(local) else None
        # collision rules on that path (relaxed margins, hard braking)
        constraints: list[Constraint] = []
        if path is not None:
            hits = occupancy(
                path,
                det,
                self.horizons,
                EGO_WIDTH_M / 2 + c.clearance_m,
                c.pedestrian_clearance_m - c.clearance_m,
            )
            scene = Scene(
                speed_mps=v,
                plan_speed_mps=v_cap,
                det=det,
                now=hits[0],
                predicted=tuple(h for h in hits[1:] if h is not None),
                red_light_prob=0.0,
                stop_sign_prob=0.0,
                stop_line_m=None,
                sim_time_s=sim_time_s,
                cfg=self.rules_cfg,
            )
            constraints = [
                x
                for x in (
                    self._nose_check(det, v),
                    emergency_gap(scene),
                    predicted_collision(scene),
                    idm_follow(scene),
                )
                if x is not None
            ]
        tracked = self.speed.accel(v_cap, v)
        if v_cap <= 0.0:
            tracked = min(tracked, -1.0)
        constraints.append(Constraint(Rule.PLAN_SPEED, tracked))
        if traffic is not None:
            constraints.append(traffic)
        chosen = binding(constraints)
        if chosen.rule in COLLISION_RULES or chosen is traffic:
            rule = f"slow_{chosen.rule.value}"
        if run.phase is Phase.MOVE:
            stuck = chosen.rule in COLLISION_RULES and v < 0.1 and v_cap > 0.0
            if not stuck:
                run.blocked_since_s = None
            else:
                if run.blocked_since_s is None:
                    run.blocked_since_s = sim_time_s
                if sim_time_s - run.blocked_since_s >= c.blocked_abort_s:
                    return self._abort(
                        f"the way is closed for {c.blocked_abort_s:g} s", v
                    )
        accel = float(np.clip(chosen.accel_mps2, -self.rules_cfg.max_decel_mps2, 2.0))
        steer = self.lateral.steer(path, max(v, 1.0))
        here = float(offset_profile(knots, np.array([s_ego]))[0])
        return SlowResult(
            actuate(accel, v, steer, full_brake=chosen.full_brake),
            SlowStatus.RUNNING,
            rule,
            reason,
            v_cap,
            here,
        )

    def _nose_check(self, det: Detections, v: float) -> Constraint | None:
        """Full brake for anything just ahead of the bumper, straight on: a
        sharp turn sweeps the nose outside the path's corridor."""
        c = self.cfg
        nose = EgoPath(np.array([[0.0, 0.0], [HALF_LENGTH_M + c.nose_m, 0.0]]))
        hit = occupancy(nose, det, (0.0,), EGO_WIDTH_M / 2 + c.clearance_m)[0]
        if hit is None or hit.distance_m - HALF_LENGTH_M >= c.nose_m:
            return None
        if hit.speed_along_mps > v + 1.0:
            return None
        return Constraint(
            Rule.EMERGENCY_GAP,
            -self.rules_cfg.max_decel_mps2,
            hit.detection,
            full_brake=v > 0.3,
        )

    def _abort(self, reason: str, v: float) -> SlowResult:
        self.run = None
        return SlowResult(
            actuate(-self.rules_cfg.comfort_decel_mps2, v, 0.0),
            SlowStatus.ABORTED,
            "slow_abort",
            reason,
            0.0,
            0.0,
        )
