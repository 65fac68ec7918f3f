"""The fast safety controller: the E2E plan to steering, throttle and brake.

Named rules in the InterFuser manner (``research/leaderboard.md`` §3.1),
each a small pure function of one tick's :class:`Scene` that may return a
:class:`Constraint` (an acceleration it allows at most). They are
evaluated in this order, and the lowest acceleration wins; on a tie the
earlier rule is the one reported:

1. ``emergency_gap`` — something is (now) within the minimum safe distance
   ahead on the path, max(``min_gap_m``, speed x ``reaction_s``): full brake.
2. ``predicted_collision`` — a moving object's footprint, predicted at
   constant velocity 0.5-2 s ahead, lies on the path where the car could
   be by then: brake so as to stop before it (full brake when too close).
3. ``red_light`` / ``red_light_brake`` — the planner's red-light
   probability is above ``red_light_threshold``: stop ``red_light_jam_m``
   before the stop line, or brake when no line is known. The line is the
   HD map's where the map has a light at the junction ahead (a
   :class:`MapStopLine`), else the planner's estimate. A line nearer than
   the stopping distance at ``too_late_decel_mps2`` is crossed.
   When a red the car has stood at for ``signal_go_after_s`` clears (stays
   below the threshold for ``signal_clear_s``), the controller sets the
   car off as after a stop sign (below), until the bumper is over the line
   or ``signal_commit_s`` have passed, except where the route turns left
   there while a vehicle is seen coming the other way (oncoming traffic
   has the way, and its light turns green too): a planner that sees the
   green from a standstill often keeps standing (the inertia of behaviour
   cloning). For ``signal_commit_s`` after that the light is not obeyed
   again: pulling up to the line the car loses its lamp from view, and a
   green lasts longer than that. Where the map has a light at the junction
   ahead, a stop-sign reading counts as a red (both are red and stand at
   the line), and where it has a stop sign, a red reading counts as the
   sign.
4. ``stop_sign`` / ``stop_sign_wait`` — the stop-sign probability is above
   its threshold, or the map has a stop sign at the junction ahead on the
   car's lane (``map_stop_signs``: a sign is fixed map content, and a
   planner that misses one would run it): stop fully at the line (the
   map's, as for a light), stand ``stop_hold_s``, then go, and ignore the
   sign for the next ``stop_release_m``. Going is the controller's part:
   the network sees one frame and cannot know that the car has already
   stood its time at the line (its plan keeps standing there), so until
   the car has gone ``stop_go_m`` from where it stood (and for
   ``stop_go_s`` at least) the plan's speed is at least
   ``stop_go_speed_mps`` unless an object is close ahead (every rule above
   still brakes for what the car would meet). The go is counted in metres,
   not seconds: crossing traffic that keeps the car at the line longer
   than a time window would leave it standing behind a plan that never
   sets off. Where the planner stands short of the line
   (within ``stop_approach_m`` but not at it) with nothing close ahead, as
   when the queue in front has moved on while the network takes the car
   to be at the stop already, the controller moves it up to the line at
   ``stop_go_speed_mps`` (the rule itself stops it there): the stop is the
   controller's procedure, and a car that never reaches the line neither
   makes its stop nor goes.
5. ``idm_follow`` — IDM on the bumper gap to the first object on the path
   (services.driving.kinematics.idm_accel), keeping ``idm_jam_m`` to a
   leader and ``static_jam_m`` (room to steer round) to a standing object.
6. ``plan_speed`` / ``plan_stop`` — a PID on the plan's own speed (from the
   spacing of its first waypoints): the IDM desired speed. A plan that
   stands with no light or sign to obey holds the car like an obstacle, so a
   stalled planner reaches the slow system too. A standing car
   with an object close ahead starts only for a plan of at least
   ``plan_start_speed_mps`` (no creeping up to it).

The path is a corridor of the car's width plus ``clearance_m`` to
either side (``pedestrian_clearance_m`` for people). A standing vehicle or
prop that only this margin touches, and that a corridor of
``squeeze_clearance_m`` misses, is passed at ``squeeze_speed_mps`` at most
instead of stopping the car: a narrow street lined with parked cars
leaves less than the full margin to a car a little off its lane's centre,
and every rule above would hold it there for good. Above that speed (with
a little slack) the full margin holds and IDM slows the car towards the
object first. Where such an object holds the car within ``hold_gap_m``
and the centre line of the car's lane (from the map, along the route)
passes it, the car steers along that line at the same speed cap instead
of the waypoints (``lane_keep``): out of a turn a car can stand a little
off its lane's centre beside a car parked at the kerb, behind waypoints
that run straight on from where it stands.

Lateral control is a PID on the bearing of a look-ahead point of the
waypoints. Through a junction on the route, where the arbiter hands in
the route's lanes there (``services/arbiter/route_guard.py``), the
controller steers along those lanes instead while the waypoints'
look-ahead point is more than ``route_guard_m`` from theirs (until it is
back within half of that), and the rules above then look along the lanes
too: the car goes where it steers. There is no creeping when the car is
stuck: getting unstuck is the slow system's job (DESIGN §6). The result
says which rule acted, which object holds the car, and whether a light
or a sign holds it, so the handoff knows when the stop timer may run.
"""

from __future__ import annotations

import contextlib
import dataclasses
import enum
import math
from dataclasses import dataclass, field

import numpy as np

from schemas.common import ActorKind
from schemas.llm import JunctionRule
from schemas.planner import Plan
from services.arbiter.config import FastSafetyConfig
from services.arbiter.occupancy import VULNERABLE, Detections, EgoPath, Hit, occupancy
from services.arbiter.tracking import (
    MIN_AIM_M,
    Actuation,
    LateralTracker,
    SpeedTracker,
    actuate,
)
from services.driving.control import stopping_distance_m, waypoint_speed_mps
from services.driving.geometry import wrap_angle
from services.driving.kinematics import (
    EGO_LENGTH_M,
    EGO_WIDTH_M,
    IDMParams,
    idm_accel,
)

__all__ = [
    "Constraint",
    "FastController",
    "FastResult",
    "Rule",
    "Scene",
    "StopSignMemory",
    "plan_speed_mps",
]

HOLD_ACCEL_MPS2 = -1.0
"""Requested at a standstill to keep the brake on (pedals give >= 0.6)."""

HALF_LENGTH_M = EGO_LENGTH_M / 2

STANDSTILL_SLACK_M = 2.0
"""Standing within this of the jam gap, the car stays put instead of creeping."""

STANDING_MPS = 0.3
"""Below this speed the car counts as standing (for starting and holding)."""

LINE_GAIN_PER_S = 2.0
"""Gain of the speed law that stops the car at a line [1/s]."""

SQUEEZE_SLACK_MPS = 0.5
"""Squeezing past is judged up to this much above ``squeeze_speed_mps``
(faster, the full clearance holds and IDM slows the car towards it)."""

LANE_GAIN_M = 1.0
"""Along the lane's centre the first object must be this much farther for
the car to steer there instead of along the waypoints."""

MAX_SQUEEZED = 4
"""Standing objects passed at the narrow clearance in one tick, at most."""


class Rule(enum.StrEnum):
    """Why the fast controller set this tick's control (in priority order)."""

    EMERGENCY_GAP = "emergency_gap"
    PREDICTED_COLLISION = "predicted_collision"
    RED_LIGHT = "red_light"
    RED_LIGHT_BRAKE = "red_light_brake"
    STOP_SIGN = "stop_sign"
    STOP_SIGN_WAIT = "stop_sign_wait"
    IDM_FOLLOW = "idm_follow"
    PLAN_SPEED = "plan_speed"
    PLAN_STOP = "plan_stop"


_ORDER = {rule: k for k, rule in enumerate(Rule)}
TRAFFIC_RULES = frozenset(
    {Rule.RED_LIGHT, Rule.RED_LIGHT_BRAKE, Rule.STOP_SIGN, Rule.STOP_SIGN_WAIT}
)
"""Rules that hold the car for a light or a sign (no stop timer there)."""
OBSTACLE_RULES = frozenset(
    {Rule.EMERGENCY_GAP, Rule.PREDICTED_COLLISION, Rule.IDM_FOLLOW, Rule.PLAN_STOP}
)
"""Rules that can hold the car for an object."""


@dataclass(frozen=True)
class Constraint:
    """The most acceleration one rule allows this tick."""

    rule: Rule
    accel_mps2: float
    detection: int = -1
    """Detection index the rule reacted to (-1: none)."""
    full_brake: bool = False


@dataclass(frozen=True)
class MapStopLine:
    """The HD map's stop line at the next junction, where a light or a stop
    sign governs the car's lane there."""

    rule: JunctionRule
    """JunctionRule.SIGNAL or JunctionRule.STOP."""
    gap_m: float
    """Distance from the front bumper to the line, along the lane."""
    turns_left: bool = False
    """The route turns left at this junction."""


@dataclass(frozen=True)
class Scene:
    """Everything the rules look at in one tick."""

    speed_mps: float
    plan_speed_mps: float
    det: Detections
    now: Hit | None
    """First object on the path where it is now."""
    predicted: tuple[Hit, ...]
    """First object on the path at each later horizon (where there is one)."""
    red_light_prob: float
    stop_sign_prob: float
    stop_line_m: float | None
    """The planner's estimate of the distance to the next stop line."""
    sim_time_s: float
    cfg: FastSafetyConfig
    map_line: MapStopLine | None = None
    squeezed: tuple[int, ...] = ()
    """Detections passed at ``squeeze_clearance_m``: standing vehicles or
    props that only the margin of the full clearance touches."""

    def line_m(self, rule: JunctionRule) -> float | None:
        """The stop line to stop at for a light (``SIGNAL``) or a stop sign
        (``STOP``): the map's where it has one for that control ahead,
        else the planner's estimate."""
        if self.map_line is not None and self.map_line.rule is rule:
            return self.map_line.gap_m
        return self.stop_line_m


@dataclass
class StopSignMemory:
    """What the stop-sign rule remembers between ticks."""

    odometer_m: float = 0.0
    served_at_m: float | None = None
    """Odometer reading when the last full stop was completed."""
    served_t_s: float | None = None
    """Sim time when the last full stop was completed."""
    go_from_m: float | None = None
    """Odometer reading at the last completed full stop (kept after the
    sign's release, unlike ``served_at_m``)."""
    standing_since_s: float | None = None
    approaching: bool = False
    """Moving a car that stood short of the line up to it."""

    def going(self, sim_time_s: float, go_s: float, go_m: float) -> bool:
        """Within ``go_s`` after a completed full stop, or less than ``go_m``
        driven since it."""
        if _within(self.served_t_s, sim_time_s, go_s):
            return True
        start = self.go_from_m
        return start is not None and self.odometer_m - start < go_m


@dataclass
class LightMemory:
    """What the controller remembers of a red light the car stands at."""

    stood_s: float = 0.0
    """How long the car has stood with the planner seeing red."""
    clear_since_s: float | None = None
    """Since when the planner has not seen red (None: it sees red)."""
    cleared_t_s: float | None = None
    """Sim time when a red it stood at long enough cleared."""

    def update(
        self,
        scene: Scene,
        dt_s: float,
        cfg: FastSafetyConfig,
    ) -> None:
        """Count standing time at a red; note the moment it has stayed clear
        for ``signal_clear_s`` (a red misread for a frame or two is no
        green), before a light on the map, unless the route turns left
        there across oncoming traffic."""
        t = scene.sim_time_s
        if scene.red_light_prob >= cfg.red_light_threshold:
            standing = scene.speed_mps < cfg.standing_speed_mps
            self.stood_s = self.stood_s + dt_s if standing else 0.0
            self.clear_since_s = None
            return
        if self.clear_since_s is None:
            self.clear_since_s = t
        if t - self.clear_since_s < cfg.signal_clear_s:
            return
        line = scene.map_line
        if (
            self.stood_s >= cfg.signal_go_after_s
            and line is not None
            and line.rule is JunctionRule.SIGNAL
            and not (line.turns_left and oncoming_vehicle(scene.det))
        ):
            self.cleared_t_s = t
        self.stood_s = 0.0

    def going(self, sim_time_s: float, go_s: float) -> bool:
        """Within ``go_s`` after the red cleared."""
        return _within(self.cleared_t_s, sim_time_s, go_s)


ONCOMING_RANGE_M = 50.0
ONCOMING_LATERAL_M = 12.0
ONCOMING_YAW_RAD = math.radians(45.0)


def oncoming_vehicle(det: Detections) -> bool:
    """A vehicle ahead (standing or moving) that faces the car: traffic a
    left turn must yield to."""
    if len(det) == 0:
        return False
    x, y = det.xy[:, 0], det.xy[:, 1]
    facing = np.abs(wrap_angle(det.yaw - math.pi))
    return bool(
        np.any(
            np.isin(det.kind, (int(ActorKind.VEHICLE), int(ActorKind.BICYCLE)))
            & (x > 0.0)
            & (x < ONCOMING_RANGE_M)
            & (np.abs(y) < ONCOMING_LATERAL_M)
            & (facing < ONCOMING_YAW_RAD)
        )
    )


def _within(start_s: float | None, sim_time_s: float, span_s: float) -> bool:
    return start_s is not None and 0.0 <= sim_time_s - start_s <= span_s


@dataclass(frozen=True)
class FastResult:
    """One tick of the fast controller."""

    actuation: Actuation
    rule: Rule
    accel_mps2: float
    target_speed_mps: float
    plan_speed_mps: float
    holder_row: int
    """Row of ``Plan.objects`` of the object ahead on the path (-1: none)."""
    holder_gap_m: float | None
    holder_speed_mps: float
    obstacle_hold: bool
    """An object (not a light or sign) is what limits the car; when the car
    stands, that object holds it (the handoff adds the standstill test).
    Also true when the plan itself stands with no light or sign to obey (an
    E2E planner that has stalled): then the first object on the path, at
    any range, is the holder, or none (``holder_row`` -1)."""
    traffic_stop: bool
    """A red light or a stop sign is being obeyed."""
    constraints: tuple[Constraint, ...] = field(default=())
    route_guard: bool = False
    """The car steered along the route's lanes, not the waypoints."""
    lane_keep: bool = False
    """The car steered along its lane's centre past a standing object that
    the waypoints' corridor runs into (``lane_path``)."""


def plan_speed_mps(plan: Plan, points: int) -> float:
    """Speed the plan asks for: mean spacing of its first waypoint steps."""
    wp = np.asarray(plan.waypoints_m, dtype=np.float64).reshape(-1, 2)
    wp = wp[np.isfinite(wp).all(axis=1)]
    if len(wp) == 0:
        return 0.0
    return float(waypoint_speed_mps(wp, plan.waypoint_dt_s, points))


# -- the rules ---------------------------------------------------------------------
def emergency_gap(scene: Scene) -> Constraint | None:
    """Full brake when an object is within the minimum safe distance."""
    hit, cfg, v = scene.now, scene.cfg, scene.speed_mps
    if hit is None:
        return None
    gap = hit.distance_m - HALF_LENGTH_M
    if gap >= max(cfg.min_gap_m, v * cfg.reaction_s):
        return None
    if hit.speed_along_mps > v + 1.0 and gap > 0.5:
        return None  # pulling away faster than the car closes in
    return Constraint(
        Rule.EMERGENCY_GAP, -cfg.max_decel_mps2, hit.detection, full_brake=v > 0.3
    )


def predicted_collision(scene: Scene) -> Constraint | None:
    """Stop before a moving object's predicted footprint the car could reach."""
    cfg, v = scene.cfg, scene.speed_mps
    worst: Constraint | None = None
    for hit in scene.predicted:
        if scene.det.speed[hit.detection] < cfg.standing_speed_mps:
            continue  # a standing object is where it is now: idm_follow
        gap = hit.distance_m - HALF_LENGTH_M
        t = hit.horizon_s
        reach = v * t + 0.5 * cfg.comfort_accel_mps2 * t * t
        if gap > reach + cfg.predicted_buffer_m:
            continue  # the car cannot be there by then
        room = gap - cfg.predicted_buffer_m
        if v < 0.3:
            c = Constraint(Rule.PREDICTED_COLLISION, HOLD_ACCEL_MPS2, hit.detection)
        elif room < 0.5:
            c = Constraint(
                Rule.PREDICTED_COLLISION,
                -cfg.max_decel_mps2,
                hit.detection,
                full_brake=True,
            )
        else:
            need = -v * v / (2.0 * room)
            c = Constraint(
                Rule.PREDICTED_COLLISION,
                max(need, -cfg.max_decel_mps2),
                hit.detection,
            )
        if worst is None or c.accel_mps2 < worst.accel_mps2:
            worst = c
    return worst


def _line_accel(v: float, gap_m: float, jam_m: float, cfg: FastSafetyConfig) -> float:
    """Decelerate so as to stand ``jam_m`` before a line ``gap_m`` ahead of the
    front bumper: drive no faster than the speed from which a stop at
    ``line_decel_mps2`` ends there, brake exactly as needed once that speed
    is reached, and hold the brake at the line."""
    room = gap_m - jam_m
    if room <= 0.3:
        return HOLD_ACCEL_MPS2 if v < 0.3 else -cfg.max_decel_mps2
    allowed = math.sqrt(2.0 * cfg.line_decel_mps2 * room)
    if v >= allowed:
        return max(-v * v / (2.0 * room), -cfg.max_decel_mps2)
    return LINE_GAIN_PER_S * (allowed - v)


def red_light(scene: Scene, memory: LightMemory) -> Constraint | None:
    """Stop at the line of a red (or stoppable yellow) light, unless the car
    set off at that light's green within ``signal_commit_s``."""
    cfg, v = scene.cfg, scene.speed_mps
    if scene.red_light_prob < cfg.red_light_threshold:
        return None
    if memory.going(scene.sim_time_s, cfg.signal_commit_s):
        return None
    line = scene.line_m(JunctionRule.SIGNAL)
    if line is None:
        return Constraint(
            Rule.RED_LIGHT_BRAKE,
            -cfg.max_decel_mps2 if v > 0.3 else HOLD_ACCEL_MPS2,
            full_brake=v > 0.3,
        )
    if v > 1.0 and line < stopping_distance_m(v, cfg.too_late_decel_mps2):
        return None  # too late to stop before the line: cross it
    return Constraint(Rule.RED_LIGHT, _line_accel(v, line, cfg.red_light_jam_m, cfg))


def stop_sign(scene: Scene, memory: StopSignMemory) -> Constraint | None:
    """A full stop at the line, ``stop_hold_s`` standing, then go.

    Updates ``memory`` (the only rule with state).
    """
    cfg, v, t = scene.cfg, scene.speed_mps, scene.sim_time_s
    if memory.served_at_m is not None:
        if memory.odometer_m - memory.served_at_m < cfg.stop_release_m:
            return None
        memory.served_at_m = None
    if scene.stop_sign_prob < cfg.stop_sign_threshold:
        memory.standing_since_s = None
        return None
    line = scene.line_m(JunctionRule.STOP)
    near = line is None or line < cfg.stop_near_line_m
    if v < cfg.stop_speed_mps and near:
        if memory.standing_since_s is None:
            memory.standing_since_s = t
        if t - memory.standing_since_s >= cfg.stop_hold_s:
            memory.served_at_m = memory.odometer_m
            memory.go_from_m = memory.odometer_m
            memory.served_t_s = t
            memory.standing_since_s = None
            return None
        return Constraint(Rule.STOP_SIGN_WAIT, HOLD_ACCEL_MPS2)
    memory.standing_since_s = None
    if line is None:
        return Constraint(
            Rule.STOP_SIGN,
            -cfg.max_decel_mps2 if v > 0.3 else HOLD_ACCEL_MPS2,
            full_brake=v > 0.3,
        )
    return Constraint(Rule.STOP_SIGN, _line_accel(v, line, cfg.stop_line_jam_m, cfg))


def idm_follow(scene: Scene) -> Constraint | None:
    """IDM on the gap to the first object on the path."""
    hit, cfg, v = scene.now, scene.cfg, scene.speed_mps
    if hit is None:
        return None
    gap = hit.distance_m - HALF_LENGTH_M
    standing = scene.det.speed[hit.detection] < cfg.standing_speed_mps
    jam = cfg.static_jam_m if standing else cfg.idm_jam_m
    lead_v = max(hit.speed_along_mps, 0.0)
    a = float(
        idm_accel(
            np.array([v]),
            np.array([max(scene.plan_speed_mps, v, 1.0)]),
            np.array([max(gap, 0.0)]),
            np.array([v - lead_v]),
            IDMParams(
                cfg.comfort_accel_mps2, cfg.comfort_decel_mps2, cfg.idm_headway_s, jam
            ),
        )[0]
    )
    if v < 0.3 and gap < jam + STANDSTILL_SLACK_M:
        a = min(a, HOLD_ACCEL_MPS2)  # stood still: no creeping up
    return Constraint(Rule.IDM_FOLLOW, a, hit.detection)


def plan_speed(
    scene: Scene, speed_accel: float, obstacle_ahead: bool = False
) -> Constraint:
    """Track the plan's speed (``speed_accel`` is the speed PID's output).

    A plan slower than ``plan_stop_speed_mps`` stops the car. A standing car
    with an object close ahead (``obstacle_ahead``) stays put until the plan
    asks for at least ``plan_start_speed_mps``, so a hesitant plan behind an
    obstacle does not inch the car up to it.
    """
    cfg = scene.cfg
    standing = scene.speed_mps < STANDING_MPS
    creep = standing and obstacle_ahead
    start = cfg.plan_start_speed_mps if creep else cfg.plan_stop_speed_mps
    if scene.plan_speed_mps < max(start, cfg.plan_stop_speed_mps):
        return Constraint(Rule.PLAN_STOP, min(speed_accel, HOLD_ACCEL_MPS2 / 2))
    return Constraint(Rule.PLAN_SPEED, speed_accel)


def binding(constraints: list[Constraint]) -> Constraint:
    """The constraint that sets the control: lowest acceleration, then order."""
    return min(constraints, key=lambda c: (c.accel_mps2, _ORDER[c.rule]))


# -- the controller ------------------------------------------------------------------
class FastController:
    """Applies the rules every tick and tracks the waypoints (stateful: PIDs,
    the stop-sign memory and an odometer)."""

    def __init__(self, cfg: FastSafetyConfig | None = None) -> None:
        self.cfg = cfg or FastSafetyConfig()
        c = self.cfg
        self.lateral = LateralTracker(
            c.lateral_pid, c.lookahead_s, c.lookahead_min_m, c.lookahead_max_m
        )
        self.speed = SpeedTracker(c.longitudinal_pid)
        self.stop_memory = StopSignMemory()
        self.light_memory = LightMemory()
        self._last_t: float | None = None
        self._obstacle_seen_s: float | None = None
        self._guarding = False

    def reset(self) -> None:
        """Forget everything (a new route)."""
        self.lateral.reset()
        self.speed.reset()
        self.stop_memory = StopSignMemory()
        self.light_memory = LightMemory()
        self._last_t = None
        self._obstacle_seen_s = None
        self._guarding = False

    def _obstacle_ahead(self, scene: Scene) -> bool:
        """An object within ``hold_gap_m`` on the path now, or within the
        last ``obstacle_memory_s``."""
        hit, cfg = scene.now, self.cfg
        if hit is not None and hit.distance_m - HALF_LENGTH_M < cfg.hold_gap_m:
            self._obstacle_seen_s = scene.sim_time_s
        seen = self._obstacle_seen_s
        return seen is not None and scene.sim_time_s - seen <= cfg.obstacle_memory_s

    def _approach_the_line(self, scene: Scene, obstacle_ahead: bool) -> bool:
        """Whether to move the car up to a stop sign's line it stands short of
        (see rule 4): it starts from a standstill with nothing close ahead
        and lasts until the car is at the line, the sign is served or gone,
        or something comes close ahead."""
        cfg, memory = self.cfg, self.stop_memory
        line = scene.line_m(JunctionRule.STOP)
        short = (
            memory.served_at_m is None
            and scene.stop_sign_prob >= cfg.stop_sign_threshold
            and line is not None
            and cfg.stop_near_line_m <= line <= cfg.stop_approach_m
            and not obstacle_ahead
        )
        if not short:
            memory.approaching = False
        elif scene.speed_mps < STANDING_MPS and (
            scene.plan_speed_mps < cfg.plan_stop_speed_mps
        ):
            memory.approaching = True
        return memory.approaching

    def guide(
        self, plan: Plan, speed_mps: float, route_path: np.ndarray | None
    ) -> EgoPath | None:
        """The route's path (ego frame, from the car's centre) where the car
        is to steer along it instead of the waypoints, else None."""
        cfg = self.cfg
        route = None
        if route_path is not None and cfg.route_guard_m > 0.0:
            with contextlib.suppress(ValueError):  # fewer than two distinct points
                route = EgoPath(np.asarray(route_path, dtype=np.float64))
        waypoints = EgoPath.from_waypoints(plan.waypoints_m, 0.0)
        if route is None or waypoints.length < MIN_AIM_M:
            self._guarding = False
            return None
        d = min(self.lateral.lookahead_m(speed_mps), waypoints.length, route.length)
        (aim, _), (lane_aim, _) = waypoints.at(d), route.at(d)
        apart = float(np.hypot(*(aim - lane_aim)))
        limit = cfg.route_guard_m / 2 if self._guarding else cfg.route_guard_m
        self._guarding = apart > limit
        return route if self._guarding else None

    def scene(
        self,
        plan: Plan,
        speed_mps: float,
        sim_time_s: float,
        map_line: MapStopLine | None = None,
        guide: EgoPath | None = None,
    ) -> Scene:
        """The rules' view of one plan (along ``guide`` where the car steers
        along the route's lanes)."""
        cfg = self.cfg
        det = Detections.from_rows(plan.objects, cfg.min_object_score)
        path = EgoPath.from_waypoints(
            plan.waypoints_m if guide is None else guide.points, cfg.look_m
        )
        horizons = (0.0, *cfg.horizons_s)
        half = EGO_WIDTH_M / 2 + cfg.clearance_m
        extra = cfg.pedestrian_clearance_m - cfg.clearance_m
        hits = occupancy(path, det, horizons, half, extra)
        squeezed: list[int] = []
        if speed_mps <= cfg.squeeze_speed_mps + SQUEEZE_SLACK_MPS:
            while (
                hits[0] is not None
                and len(squeezed) < MAX_SQUEEZED
                and self._grazes(path, det, hits[0].detection)
            ):
                squeezed.append(hits[0].detection)
                hits = occupancy(path, det, horizons, half, extra, frozenset(squeezed))
        red, sign = plan.red_light_prob, plan.stop_sign_prob
        if map_line is not None:
            both = max(red, sign)
            if map_line.rule is JunctionRule.SIGNAL:
                red, sign = both, 0.0
            else:
                red, sign = 0.0, 1.0 if cfg.map_stop_signs else both
        return Scene(
            speed_mps=max(speed_mps, 0.0),
            plan_speed_mps=min(
                plan_speed_mps(plan, cfg.plan_speed_points), cfg.max_speed_mps
            ),
            det=det,
            now=hits[0],
            predicted=tuple(h for h in hits[1:] if h is not None),
            red_light_prob=red,
            stop_sign_prob=sign,
            stop_line_m=plan.stop_line_m,
            sim_time_s=sim_time_s,
            cfg=cfg,
            map_line=map_line,
            squeezed=tuple(squeezed),
        )

    def _grazes(self, path: EgoPath, det: Detections, k: int) -> bool:
        """Whether detection ``k`` stands and only the margin of the full
        clearance touches it: the corridor at ``squeeze_clearance_m`` misses
        it. People are never squeezed past (they may step in)."""
        cfg = self.cfg
        if int(det.kind[k]) in VULNERABLE or det.speed[k] >= cfg.standing_speed_mps:
            return False
        others = frozenset(range(len(det))) - {k}
        narrow = EGO_WIDTH_M / 2 + cfg.squeeze_clearance_m
        return occupancy(path, det, (0.0,), narrow, 0.0, others)[0] is None

    def _held_at_the_side(self, scene: Scene) -> bool:
        """Whether a standing vehicle or prop close ahead on the waypoints'
        corridor holds the car at walking pace: after a turn the car can
        stand a little off its lane's centre, beside a car parked at the
        kerb, behind waypoints that run straight on from where it stands."""
        hit, cfg = scene.now, self.cfg
        if hit is None or scene.speed_mps > cfg.squeeze_speed_mps + SQUEEZE_SLACK_MPS:
            return False
        k = hit.detection
        return (
            int(scene.det.kind[k]) not in VULNERABLE
            and scene.det.speed[k] < cfg.standing_speed_mps
            and hit.distance_m - HALF_LENGTH_M < cfg.hold_gap_m
        )

    @staticmethod
    def _held_before_the_sign(
        scene: Scene, chosen: Constraint, constraints: list[Constraint]
    ) -> bool:
        """An object standing well short of a stop sign's line holds the car,
        not the sign: its stop is a protective stop (a parked car the car
        cannot pass 15 m before a stop sign would otherwise hold it for good
        with no stop timer running). A light keeps its own rule (a queue at
        a red is waiting for the light)."""
        if chosen.rule not in OBSTACLE_RULES or scene.now is None:
            return False
        if {c.rule for c in constraints if c.rule in TRAFFIC_RULES} - {
            Rule.STOP_SIGN,
            Rule.STOP_SIGN_WAIT,
        }:
            return False
        line = scene.line_m(JunctionRule.STOP)
        gap = scene.now.distance_m - HALF_LENGTH_M
        return line is not None and gap + scene.cfg.stop_near_line_m < line

    def step(
        self,
        plan: Plan,
        speed_mps: float,
        sim_time_s: float,
        map_line: MapStopLine | None = None,
        route_path: np.ndarray | None = None,
        lane_path: np.ndarray | None = None,
    ) -> FastResult:
        """The control for this tick's plan at the measured speed, with the
        map's stop line ahead, the route's path through the junction (ego
        frame, ``route_guard.JunctionGuard``) and the centre of the car's
        lane ahead along the route (ego frame) where the arbiter has a map."""
        cfg = self.cfg
        v = max(speed_mps, 0.0)
        dt = 0.0
        if self._last_t is not None and sim_time_s > self._last_t:
            dt = sim_time_s - self._last_t
            self.stop_memory.odometer_m += v * dt
        self._last_t = sim_time_s
        guide = self.guide(plan, v, route_path)
        scene = self.scene(plan, v, sim_time_s, map_line, guide)
        lane_keep = False
        if guide is None and lane_path is not None and self._held_at_the_side(scene):
            with contextlib.suppress(ValueError):  # fewer than two distinct points
                lane = EgoPath(np.asarray(lane_path, dtype=np.float64))
                along = self.scene(plan, v, sim_time_s, map_line, lane)
                assert scene.now is not None
                if (
                    along.now is None
                    or along.now.distance_m > scene.now.distance_m + LANE_GAIN_M
                ):
                    guide, scene, lane_keep = lane, along, True
        self.light_memory.update(scene, dt, cfg)
        obstacle_ahead = self._obstacle_ahead(scene)
        # off at a green: until the bumper is over the line, as standing at
        # the line itself the car no longer sees its light
        going = self.stop_memory.going(sim_time_s, cfg.stop_go_s, cfg.stop_go_m) or (
            self.light_memory.going(sim_time_s, cfg.signal_commit_s)
            and map_line is not None
        )
        approach = self._approach_the_line(scene, obstacle_ahead)
        if (going or approach) and not obstacle_ahead:
            scene = dataclasses.replace(
                scene, plan_speed_mps=max(scene.plan_speed_mps, cfg.stop_go_speed_mps)
            )
        if scene.squeezed or lane_keep:
            scene = dataclasses.replace(
                scene, plan_speed_mps=min(scene.plan_speed_mps, cfg.squeeze_speed_mps)
            )
        constraints = [
            c
            for c in (
                emergency_gap(scene),
                predicted_collision(scene),
                red_light(scene, self.light_memory),
                stop_sign(scene, self.stop_memory),
                idm_follow(scene),
                plan_speed(
                    scene, self.speed.accel(scene.plan_speed_mps, v), obstacle_ahead
                ),
            )
            if c is not None
        ]
        chosen = binding(constraints)
        accel = float(
            np.clip(chosen.accel_mps2, -cfg.max_decel_mps2, cfg.comfort_accel_mps2)
        )
        raw_path = guide
        if raw_path is None:
            raw_path = EgoPath.from_waypoints(plan.waypoints_m, 0.0)
        steer = self.lateral.steer(
            raw_path if scene.plan_speed_mps >= cfg.plan_stop_speed_mps else None, v
        )
        traffic = any(c.rule in TRAFFIC_RULES for c in constraints)
        if traffic and self._held_before_the_sign(scene, chosen, constraints):
            traffic = False
        holder_row, holder_gap, holder_speed = -1, None, 0.0
        stalled = chosen.rule is Rule.PLAN_STOP and not traffic
        if scene.now is not None:
            gap = scene.now.distance_m - HALF_LENGTH_M
            # a plan that stands for no reason it gives is held by whatever
            # stands first on its path, however far
            if gap < cfg.hold_gap_m or stalled:
                holder_row = int(scene.det.row[scene.now.detection])
                holder_gap = max(gap, 0.0)
                holder_speed = float(scene.det.speed[scene.now.detection])
        if chosen.rule is Rule.PREDICTED_COLLISION and holder_row < 0:
            holder_row = int(scene.det.row[chosen.detection])
            holder_speed = float(scene.det.speed[chosen.detection])
        obstacle = not traffic and chosen.rule in OBSTACLE_RULES
        target = max(0.0, min(scene.plan_speed_mps, v + accel))
        return FastResult(
            actuation=actuate(accel, v, steer, full_brake=chosen.full_brake),
            rule=chosen.rule,
            accel_mps2=accel,
            target_speed_mps=target,
            plan_speed_mps=scene.plan_speed_mps,
            holder_row=holder_row,
            holder_gap_m=holder_gap,
            holder_speed_mps=holder_speed,
            obstacle_hold=obstacle and (holder_row >= 0 or stalled),
            traffic_stop=traffic,
            constraints=tuple(constraints),
            route_guard=guide is not None and not lane_keep,
            lane_keep=lane_keep,
        )
