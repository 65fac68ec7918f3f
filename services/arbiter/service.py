"""The arbiter service: one ControlCommand per SensorFrame, from the fast
system, or from the slow system when the handoff hands over.

Per tick (SensorFrame k):

1. take Plan(k) (in lockstep wait up to ``plan_wait_s`` of wall time for it;
   otherwise the newest plan, whose age in sim time is what the handoff
   judges staleness by);
2. run the fast safety controller on it (always: its PIDs stay warm and its
   view of what holds the car feeds the handoff);
3. let the slow system's answer take effect when it is due: in lockstep at
   the first tick ``llm_latency_s`` of sim time after the query — if the
   answer is not in by then, publish ControlCommand(k) with ``defer_s``
   (the declared wait of DESIGN §4), wait for the answer or its deadline,
   then publish the real ControlCommand(k); in realtime when it arrives;
4. step the handoff (``modes.next_mode``) and carry out its effect: send a
   query (``scene.build_query``, ``workers.WorkerClient``), start, end or
   drop a decision;
5. command: SAFE_STOP brakes, SLOW_EXEC runs the slow safety controller,
   every other mode the fast one; publish CONTROL and ARBITER_STATE, and a
   DecisionRecord on DECISIONS when an answer takes effect and again when
   its decision ends (the world service keeps the last record of each
   query in the route's results).

The map is fetched once per route (``sim/map``), and the sim's time mode
from ``sim/admin`` status; both without blocking the loop.
"""

from __future__ import annotations

import contextlib
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from schemas.arbiter import ArbiterState, DecisionRecord, Mode
from schemas.common import NavCommand
from schemas.llm import (
    Decision,
    DecisionReply,
    JunctionRule,
    ReasoningTrace,
    SceneQuery,
)
from schemas.planner import OBJECT_COLUMNS, Plan
from schemas.sim import (
    AdminOp,
    AdminReply,
    AdminRequest,
    ControlCommand,
    MapData,
    MapRequest,
    SensorFrame,
    TimeMode,
)
from schemas.topics import (
    ADMIN,
    ARBITER_STATE,
    CONTROL,
    DECISIONS,
    MAP,
    PLAN,
    SENSORS,
)
from services.arbiter.config import ArbiterConfig
from services.arbiter.memory import DetectionMemory, StandingPoses, VehicleSpeeds
from services.arbiter.modes import (
    Answer,
    Effect,
    HandoffInputs,
    HandoffState,
    SignalWait,
    SlowStatus,
    next_mode,
)
from services.arbiter.route_guard import JunctionGuard
from services.arbiter.safety import (
    HALF_LENGTH_M,
    TRAFFIC_RULES,
    Constraint,
    FastController,
    FastResult,
    MapStopLine,
    Rule,
)
from services.arbiter.scene import (
    Placement,
    PoseFilter,
    RouteProgress,
    build_query,
    control_line_ahead,
    junction_ahead,
    locate,
    next_command,
    upcoming_plan,
)
from services.arbiter.slow_safety import SlowController, SlowResult, reference_line
from services.arbiter.tracking import Actuation
from services.arbiter.workers import Consultation, WorkerClient
from services.common.bus import Bus, PendingReply
from services.common.errors import QueryError
from services.common.log import get_logger
from services.common.ticks import TickGate, TickKind
from services.driving.geometry import to_local, to_world
from services.driving.map_codec import town_from_map
from services.driving.road import Town

__all__ = ["ArbiterService"]

_log = get_logger("arbiter")

SOURCE = "arbiter"
MAX_AGE_S = 999.0
"""Plan age reported when there is no plan at all (messages carry no inf)."""
TURN_WITHIN_M = 25.0
"""A route command this far past a stop line is the turn at its junction."""
LANE_JOIN_M = 3.0
"""The lane path handed to the fast controller joins the lane's centre this
far ahead of the car's centre."""
DEFER_GRACE_S = 1.0
"""Declared wait beyond the query deadline, for the real command to arrive."""
REALTIME_PLAN_WAIT_S = 0.03
FUTURE_PLAN_S = 0.5
"""A plan this far ahead of the newest frame belongs to another run."""

_COL = {name: i for i, name in enumerate(OBJECT_COLUMNS)}
STANDING_MPS = 0.5
"""Below this steady speed the obstacle that holds the car counts as standing
(an overtake across a solid line is offered only then)."""
BRAKE = Actuation(steer=0.0, throttle=0.0, brake=1.0)


@dataclass
class _Query:
    """A consultation in flight, with what the arbiter knew when it asked."""

    consultation: Consultation
    query: SceneQuery
    sent_tick: int
    sent_sim_s: float
    holder_xy: tuple[float, float] | None
    holder_length_m: float


@dataclass
class _Record:
    """The consultation whose decision is running or just answered."""

    fields: dict[str, Any]
    published: bool = False


@dataclass
class _Route:
    """What the arbiter keeps per route."""

    route_id: str
    town: Town | None = None
    map_pending: PendingReply[MapData] | None = None
    status_pending: PendingReply[AdminReply] | None = None
    time_mode: TimeMode = TimeMode.LOCKSTEP
    memory: DetectionMemory = field(default_factory=DetectionMemory)
    """Detections while held, for steadier questions to the slow system."""


class ArbiterService:
    """The arbiter on a :class:`Bus` (one route at a time, any number in turn)."""

    def __init__(self, bus: Bus, cfg: ArbiterConfig | None = None) -> None:
        self.bus = bus
        self.cfg = cfg or ArbiterConfig()
        self.sensors = bus.subscribe(SENSORS)
        self.plans = bus.subscribe(PLAN)
        self.control_pub = bus.publisher(CONTROL)
        self.state_pub = bus.publisher(ARBITER_STATE)
        self.decisions_pub = bus.publisher(DECISIONS)
        self.client = (
            WorkerClient(bus, self.cfg.client) if self.cfg.llm_enabled else None
        )
        self.fast = FastController(self.cfg.fast)
        self.vehicle_speeds = VehicleSpeeds()
        self.standing_poses = StandingPoses()
        self._tracked_plan: tuple[Plan, Plan] | None = None
        self.slow = SlowController(self.cfg.slow, self.cfg.fast)
        self.pose = PoseFilter(self.cfg.gnss_gain)
        fast_cfg = self.cfg.fast
        self.junction_guard = JunctionGuard(
            fast_cfg.route_guard_before_m,
            fast_cfg.route_guard_after_m,
            fast_cfg.route_guard_lost_m,
        )
        self.signal_wait = SignalWait()
        self.progress = RouteProgress()
        self.handoff = HandoffState()
        self.route: _Route | None = None
        self.plan: Plan | None = None
        self.query: _Query | None = None
        self.record: _Record | None = None
        self.slow_status: SlowStatus | None = None
        self.slow_reason = ""
        self.ticks = TickGate()
        self._last_t = 0.0
        self._route_at: tuple[int, float] = (0, 0.0)
        self._line: MapStopLine | None = None
        self._route_guarded = False
        self._asked_holder: tuple[tuple[float, float] | None, float] = (None, 0.0)
        self._towns: dict[tuple[str, int], Town] = {}
        self.counters = {
            "ticks": 0,
            "plans_missing": 0,
            "slow_waits": 0,
            "slow_wait_s": 0.0,
            "queries": 0,
            "decisions": 0,
            "errors": 0,
            "route_guard_ticks": 0,
            "lane_keep_ticks": 0,
        }

    # -- the loop --------------------------------------------------------------------
    def step(self, timeout_s: float = 0.5) -> bool:
        """Handle the next SensorFrame; False when none arrived in time."""
        frame = self.sensors.recv(timeout_s)
        if frame is None:
            return False
        kind = self.ticks.admit(frame.route_id, frame.tick)
        if kind is TickKind.REPEAT:
            return True  # already answered
        if kind is TickKind.NEW_ROUTE:
            self._new_route(frame)
        try:
            self.tick(frame)
        except Exception:
            # a bug must not leave the sim without a command: brake this tick
            self.counters["errors"] += 1
            _log.exception("tick failed; braking", tick=frame.tick)
            self.control_pub.put(
                ControlCommand(
                    tick=frame.tick,
                    sim_time_s=frame.sim_time_s,
                    steer=0.0,
                    throttle=0.0,
                    brake=1.0,
                    source=SOURCE,
                    mode=Mode.SAFE_STOP,
                )
            )
        return True

    def tick(self, frame: SensorFrame) -> None:
        """One control cycle for ``frame``."""
        cfg = self.cfg
        route = self.route
        assert route is not None
        self._poll_route_queries(route)
        plan = self._plan_for(frame, route)
        t = frame.sim_time_s
        dt = 0.05 if self.counters["ticks"] == 0 else max(t - self._last_t, 0.0)
        self._last_t = t
        self.counters["ticks"] += 1
        pose = self.pose.update(frame)
        route_xy = np.asarray(frame.route_xy_m)
        self._route_at = self.progress.update(route_xy, pose[0], pose[1])
        age = MAX_AGE_S if plan is None else max(t - plan.sim_time_s, 0.0)
        place = locate(route.town, *pose) if route.town is not None else None
        # the light or sign ahead, looked up once for the controller and the handoff
        ahead = (
            control_line_ahead(
                route.town,
                place,
                max(
                    cfg.fast.map_line_range_m + HALF_LENGTH_M,
                    cfg.handoff.signal_stall_m,
                ),
            )
            if route.town is not None and place is not None
            else None
        )
        self._line = self._map_line(ahead, route_xy, frame)
        route_path = self._junction_path(
            route.town, place, pose, upcoming_plan(route_xy, self._route_at[0])
        )
        if plan is not None:
            plan = self._tracked(plan, pose)
        fast = (
            self.fast.step(
                plan,
                frame.speed_mps,
                t,
                self._line,
                route_path,
                self._lane_path(route.town, place, pose, route_xy)
                if route_path is None
                else None,
            )
            if plan is not None
            else None
        )
        held = self.handoff.mode is Mode.PROTECTIVE_STOP
        if held and plan is not None:
            route.memory.observe(t, np.asarray(plan.objects), pose)
        answer = self._answer_due(frame, fast)
        # standing before a light: waiting for it for as long as a red phase
        # lasts, whatever holds the car meanwhile (the light, or a plan that
        # stands at its green); standing longer before a light or a stop
        # sign, the car is stuck (a misread light, a plan that never finds
        # its gap) and the stop is a protective stop
        at_signal = self.signal_wait.update(
            frame.speed_mps < cfg.handoff.held_speed_mps
            and ahead is not None
            and ahead[1] <= cfg.handoff.signal_stall_m,
            fast is not None
            and fast.rule is Rule.PLAN_STOP
            and ahead is not None
            and ahead[0] is JunctionRule.SIGNAL,
            dt,
            cfg.handoff.signal_stall_s,
        )
        stalled = self.signal_wait.stalled(cfg.handoff.signal_stall_s)
        inputs = HandoffInputs(
            sim_time_s=t,
            dt_s=dt,
            plan_age_s=age,
            speed_mps=frame.speed_mps,
            obstacle_hold=(bool(fast and fast.obstacle_hold) and not at_signal)
            or stalled,
            traffic_stop=(bool(fast and fast.traffic_stop) or at_signal)
            and not stalled,
            llm_enabled=self.client is not None,
            live_workers=len(self.client.live()) if self.client else 0,
            answer=answer,
            slow_status=self.slow_status,
            slow_reason=self.slow_reason,
        )
        before = self.handoff.mode
        transition = next_mode(self.handoff, inputs, cfg.handoff)
        self.handoff = transition.state
        if transition.mode is not before:
            _log.info(
                "mode",
                tick=frame.tick,
                frm=before.value,
                to=transition.mode.value,
                reason=transition.reason,
            )
            if transition.mode in (Mode.E2E, Mode.SAFE_STOP):
                route.memory.clear()
        self.slow_status, self.slow_reason = None, ""
        self._carry_out(transition.effect, frame, plan, fast, pose, answer)
        actuation, rule, target = self._command(frame, plan, fast, pose)
        self._publish(frame, actuation, age, rule, target)

    # -- per route ---------------------------------------------------------------------
    def _new_route(self, frame: SensorFrame) -> None:
        self._drop_query("a new route began")
        self._end_record("the route ended")
        self.route = _Route(route_id=frame.route_id)
        self.fast.reset()
        self.vehicle_speeds.reset()
        self.standing_poses.reset()
        self._tracked_plan = None
        self.slow.stop()
        self.pose.reset()
        self.progress.reset()
        self.junction_guard.reset()
        self.signal_wait = SignalWait()
        self.handoff = HandoffState()
        self.plan = None
        self.slow_status, self.slow_reason = None, ""
        self.counters["ticks"] = 0
        try:
            self.route.map_pending = self.bus.request(
                MAP, MapRequest(), timeout_s=self.cfg.map_timeout_s
            )
            self.route.status_pending = self.bus.request(
                ADMIN, AdminRequest(op=AdminOp.STATUS), timeout_s=self.cfg.map_timeout_s
            )
        except Exception as exc:
            _log.warning("map or status not requested", error=str(exc))
        _log.info("route", route=frame.route_id)

    def settle(self, timeout_s: float) -> None:
        """Wait (at most ``timeout_s`` each) until this route's map and status
        queries are answered, so that an in-process driver's next tick sees
        the map whatever the threads' timing."""
        route = self.route
        if route is None:
            return
        for pending in (route.map_pending, route.status_pending):
            if pending is not None:
                with contextlib.suppress(QueryError):  # the poll logs why
                    pending.result(timeout_s)

    def _poll_route_queries(self, route: _Route) -> None:
        if route.map_pending is not None and route.map_pending.done():
            pending, route.map_pending = route.map_pending, None
            try:
                data = pending.result(0.0)
                key = (data.town, data.seed)
                if key not in self._towns:
                    self._towns[key] = town_from_map(data)
                route.town = self._towns[key]
                _log.info("map", town=data.town, lanes=len(data.lanes))
            except QueryError as exc:
                _log.warning(
                    "no map: the slow system works without lanes", error=str(exc)
                )
        if route.status_pending is not None and route.status_pending.done():
            pending, route.status_pending = route.status_pending, None
            try:
                route.time_mode = pending.result(0.0).status.time_mode
            except QueryError as exc:
                _log.warning("sim status unknown; assuming lockstep", error=str(exc))

    def _tracked(self, plan: Plan, pose: tuple[float, float, float]) -> Plan:
        """``plan`` with vehicle speeds checked against their displacement
        (:class:`VehicleSpeeds`) and standing vehicles at the pose they were
        read at ahead of the car (:class:`StandingPoses`), once per plan.
        Both controllers and the slow system's questions see these."""
        if self._tracked_plan is None or self._tracked_plan[0] is not plan:
            objects = self.vehicle_speeds.update(
                plan.sim_time_s, np.asarray(plan.objects), pose
            )
            objects = self.standing_poses.update(plan.sim_time_s, objects, pose)
            self._tracked_plan = (plan, plan.model_copy(update={"objects": objects}))
        return self._tracked_plan[1]

    def _plan_for(self, frame: SensorFrame, route: _Route) -> Plan | None:
        """Plan(k) for frame k, waiting a bounded wall time; else the newest."""
        lockstep = route.time_mode is TimeMode.LOCKSTEP
        wait = self.cfg.plan_wait_s if lockstep else REALTIME_PLAN_WAIT_S
        deadline = time.monotonic() + wait
        self._accept(self.plans.latest(), frame, lockstep)
        while self.plan is None or self.plan.tick != frame.tick:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                self.counters["plans_missing"] += 1
                break
            self._accept(self.plans.recv(remaining), frame, lockstep)
        return self.plan

    def _accept(self, plan: Plan | None, frame: SensorFrame, lockstep: bool) -> None:
        """Keep ``plan`` if it is newer than the one held (and, in lockstep, not
        from a later tick: that is a leftover of an earlier run)."""
        if plan is None or (lockstep and plan.tick > frame.tick):
            return
        if plan.sim_time_s > frame.sim_time_s + FUTURE_PLAN_S:
            return  # ahead of the world's clock: left over from another run
        if self.plan is None or plan.tick >= self.plan.tick:
            self.plan = plan

    # -- the slow system -------------------------------------------------------------
    def _answer_due(self, frame: SensorFrame, fast: FastResult | None) -> Answer | None:
        """The slow system's answer, if it takes effect at this frame."""
        q = self.query
        if q is None or self.handoff.mode is not Mode.AWAIT_LLM:
            return None
        c = q.consultation
        assert self.route is not None
        if self.route.time_mode is TimeMode.REALTIME:
            return self._take_answer(frame) if c.poll() else None
        due = frame.sim_time_s + 1e-6 >= q.sent_sim_s + self.cfg.llm_latency_s
        if not due:
            c.poll()
            return None
        if not c.poll():
            # declared wait: sim time stands still until the answer is in
            waiting = fast.actuation if fast is not None else BRAKE
            defer = min(
                max(c.deadline_at - time.monotonic(), 0.0) + DEFER_GRACE_S, 120.0
            )
            self.control_pub.put(
                ControlCommand(
                    tick=frame.tick,
                    sim_time_s=frame.sim_time_s,
                    steer=waiting.steer,
                    throttle=waiting.throttle,
                    brake=waiting.brake,
                    source=SOURCE,
                    mode=Mode.AWAIT_LLM,
                    defer_s=round(defer, 3),
                )
            )
            started = time.monotonic()
            c.wait(c.deadline_at)
            self.counters["slow_waits"] += 1
            self.counters["slow_wait_s"] += time.monotonic() - started
            _log.info(
                "waited for the slow system",
                tick=frame.tick,
                wall_s=round(time.monotonic() - started, 3),
                answered=c.reply is not None,
            )
        return self._take_answer(frame)

    def _take_answer(self, frame: SensorFrame) -> Answer:
        q = self.query
        assert q is not None
        c = q.consultation
        reply = c.reply
        sim_latency = max(frame.sim_time_s - q.sent_sim_s, 0.0)
        if reply is None:
            answer = Answer(Decision.HOLD, f"no answer: {c.failure}")
        elif reply.decision not in q.query.offered:
            answer = Answer(Decision.HOLD, f"{reply.decision.value} was not offered")
        else:
            answer = Answer(reply.decision, reply.fallback_reason or "")
        outcome = "hold" if answer.decision is Decision.HOLD else "applied"
        self._asked_holder = (q.holder_xy, q.holder_length_m)
        self.record = _Record(
            self._record_fields(q, reply, answer, sim_latency, outcome)
        )
        self.query = None
        self.counters["decisions"] += 1
        self._publish_record()
        if answer.decision is Decision.HOLD:
            self.record = None
        return answer

    def _record_fields(
        self,
        q: _Query,
        reply: DecisionReply | None,
        answer: Answer,
        sim_latency_s: float,
        outcome: str,
    ) -> dict[str, Any]:
        c = q.consultation
        fields: dict[str, Any] = {
            "tick": q.sent_tick,
            "sim_time_s": q.sent_sim_s,
            "request_id": q.query.request_id,
            "worker_id": c.worker_id,
            "offered": list(q.query.offered),
            "decision": answer.decision,
            "reasoning": reply.reasoning if reply else ReasoningTrace(),
            "query": q.query,
            "scene_text": reply.scene_text if reply else "",
            "prompt": reply.prompt if reply else "",
            "latency_s": round(c.latency_s, 4),
            "sim_latency_s": round(sim_latency_s, 3),
            "prompt_tokens": reply.prompt_tokens if reply else 0,
            "completion_tokens": reply.completion_tokens if reply else 0,
            "backend": reply.backend if reply else "",
            "model": reply.model if reply else "",
            "cache_hit": reply.cache_hit if reply else False,
            "fallback_reason": answer.reason
            or (reply.fallback_reason if reply else None),
            "outcome": outcome,
        }
        if fields["fallback_reason"] == "":
            fields["fallback_reason"] = None
        return fields

    def _publish_record(self) -> None:
        if self.record is None:
            return
        try:
            self.decisions_pub.put(DecisionRecord(**self.record.fields))
            self.record.published = True
        except Exception:
            _log.exception("decision record not published")

    def _end_record(self, outcome: str) -> None:
        if self.record is None:
            return
        self.record.fields["outcome"] = outcome
        self._publish_record()
        self.record = None

    def _drop_query(self, why: str) -> None:
        q = self.query
        if q is None:
            return
        self.query = None
        c = q.consultation
        c.poll()
        reply = c.reply
        answer = Answer(
            reply.decision if reply else Decision.HOLD,
            "" if reply else "dropped before it was answered",
        )
        self.record = _Record(
            self._record_fields(q, reply, answer, 0.0, f"dropped: {why}")
        )
        self._publish_record()
        self.record = None

    def _carry_out(
        self,
        effect: Effect,
        frame: SensorFrame,
        plan: Plan | None,
        fast: FastResult | None,
        pose: tuple[float, float, float],
        answer: Answer | None,
    ) -> None:
        route = self.route
        assert route is not None
        if effect is Effect.SEND_QUERY:
            self._send_query(frame, plan, fast, pose, route)
        elif effect is Effect.START_DECISION:
            assert answer is not None and plan is not None
            holder_xy, holder_len = self._holder_now(plan, pose)
            error = self.slow.start(
                answer.decision,
                town=route.town,
                pose=pose,
                route_xy=upcoming_plan(np.asarray(frame.route_xy_m), self._route_at[0]),
                plan=plan,
                holder_xy=holder_xy,
                holder_length_m=holder_len,
                sim_time_s=frame.sim_time_s,
            )
            if error:
                _log.warning("decision not executable", error=error)
                self.slow_status, self.slow_reason = SlowStatus.ABORTED, error
        elif effect is Effect.END_DECISION:
            self.slow.stop()
            self._end_record(self.handoff.reason)
        elif effect is Effect.CANCEL:
            self.slow.stop()
            self._drop_query(self.handoff.reason)
            self._end_record(f"cancelled: {self.handoff.reason}")

    def _traffic(self, fast: FastResult) -> Constraint | None:
        """The fast controller's light or stop-sign constraint, where the map
        has that light or sign ahead (a manoeuvre in the oncoming lane is not
        stopped by a light the map does not have)."""
        if self._line is None:
            return None
        held = [c for c in fast.constraints if c.rule in TRAFFIC_RULES]
        return min(held, key=lambda c: c.accel_mps2) if held else None

    def _junction_path(
        self,
        town: Town | None,
        place: Placement | None,
        pose: tuple[float, float, float],
        route_xy: np.ndarray,
    ) -> np.ndarray | None:
        """The route's lanes through the junction the car is at (ego frame),
        for the fast controller's route guard; None elsewhere."""
        cfg = self.cfg.fast
        if cfg.route_guard_m <= 0.0:
            return None
        entry = None
        if town is not None and place is not None and not place.lane.is_connector:
            ahead = junction_ahead(town, place, cfg.route_guard_before_m)
            entry = ahead[2] if ahead is not None else None
        return self.junction_guard.update(
            town,
            place.lane if place is not None else None,
            place.s_m if place is not None else 0.0,
            entry,
            pose,
            route_xy,
            cfg.look_m,
        )

    def _lane_path(
        self,
        town: Town | None,
        place: Placement | None,
        pose: tuple[float, float, float],
        route_xy: np.ndarray,
    ) -> np.ndarray | None:
        """The centre of the car's lane from the car on along the route (ego
        frame, ``look_m`` long), for the fast controller's lane keeping past
        a standing object; None off the map and in junctions."""
        if town is None or place is None or place.lane.is_connector:
            return None
        line = reference_line(
            town, place.lane, place.s_m, route_xy, 0.0, self.cfg.fast.look_m
        )
        local = to_local(line.points, *pose)
        # from the car's centre, joining the lane a few metres ahead
        return np.vstack(([0.0, 0.0], local[local[:, 0] >= LANE_JOIN_M]))

    def _map_line(
        self,
        ahead: tuple[JunctionRule, float] | None,
        route_xy: np.ndarray,
        frame: SensorFrame,
    ) -> MapStopLine | None:
        """The map's stop line ahead of the bumper, for the fast controller,
        from the light or sign ``ahead`` (``control_line_ahead``; none once
        the bumper is past the line: the planner's estimate rules there),
        and whether the route turns left at that junction."""
        limit = self.cfg.fast.map_line_range_m
        if ahead is None or limit <= 0.0:
            return None
        if not HALF_LENGTH_M <= ahead[1] <= limit + HALF_LENGTH_M:
            return None
        gap = ahead[1] - HALF_LENGTH_M
        command, distance = next_command(
            route_xy, np.asarray(frame.route_commands), *self._route_at
        )
        turns_left = command is NavCommand.LEFT and distance <= gap + TURN_WITHIN_M
        return MapStopLine(ahead[0], gap, turns_left)

    def _send_query(
        self,
        frame: SensorFrame,
        plan: Plan | None,
        fast: FastResult | None,
        pose: tuple[float, float, float],
        route: _Route,
    ) -> None:
        assert self.client is not None and plan is not None
        holder_row = fast.holder_row if fast is not None else -1
        objects = route.memory.steady(frame.sim_time_s, np.asarray(plan.objects), pose)
        holder_static = (
            route.memory.span_s >= route.memory.cfg.min_span_s
            and 0 <= holder_row < len(objects)
            and float(objects[holder_row, _COL["speed_mps"]]) < STANDING_MPS
        )
        segment, fraction = self._route_at
        query = build_query(
            request_id=f"{self.bus.run}-{frame.route_id}-{frame.tick}",
            run=self.bus.run,
            plan=plan.model_copy(update={"objects": objects}),
            frame=frame,
            town=route.town,
            pose=pose,
            route=next_command(
                np.asarray(frame.route_xy_m),
                np.asarray(frame.route_commands),
                segment,
                fraction,
            ),
            stopped_for_s=self.handoff.stop_timer_s,
            holder_row=holder_row,
            holder_static=holder_static,
            deadline_s=self.cfg.client.attempt_timeout_s,
        )
        holder_xy, holder_len = None, 0.0
        if 0 <= holder_row < len(plan.objects):
            row = np.asarray(plan.objects[holder_row], dtype=np.float64)
            world = to_world(row[None, [_COL["x_m"], _COL["y_m"]]], *pose)[0]
            holder_xy = (float(world[0]), float(world[1]))
            holder_len = float(max(row[_COL["length_m"]], row[_COL["width_m"]]))
        consultation = self.client.submit(query)
        self.counters["queries"] += 1
        self.query = _Query(
            consultation, query, frame.tick, frame.sim_time_s, holder_xy, holder_len
        )
        _log.info(
            "query",
            request=query.request_id,
            worker=consultation.worker_id or None,
            offered=[d.value for d in query.offered],
        )

    def _holder_now(
        self, plan: Plan, pose: tuple[float, float, float]
    ) -> tuple[tuple[float, float] | None, float]:
        """Where the obstacle that held the car is now: the detection of this
        plan nearest to where it was seen when the query went out."""
        seen, length = self._asked_holder
        if seen is None:
            return None, 0.0
        objs = np.asarray(plan.objects, dtype=np.float64).reshape(
            -1, len(OBJECT_COLUMNS)
        )
        if len(objs):
            world = to_world(objs[:, [_COL["x_m"], _COL["y_m"]]], *pose)
            d = np.hypot(world[:, 0] - seen[0], world[:, 1] - seen[1])
            k = int(np.argmin(d))
            if d[k] < 3.0:
                size = float(max(objs[k, _COL["length_m"]], objs[k, _COL["width_m"]]))
                return (float(world[k, 0]), float(world[k, 1])), size
        return seen, length

    # -- commanding --------------------------------------------------------------------
    def _command(
        self,
        frame: SensorFrame,
        plan: Plan | None,
        fast: FastResult | None,
        pose: tuple[float, float, float],
    ) -> tuple[Actuation, str, float]:
        mode = self.handoff.mode
        self._route_guarded = False
        if mode is Mode.SAFE_STOP or fast is None or plan is None:
            return BRAKE, "safe_stop", 0.0
        if mode is Mode.SLOW_EXEC and self.slow.run is not None:
            result: SlowResult = self.slow.step(
                plan, pose, frame.speed_mps, frame.sim_time_s, self._traffic(fast)
            )
            if result.status is not SlowStatus.RUNNING:
                self.slow_status, self.slow_reason = result.status, result.reason
            return result.actuation, result.rule, result.target_speed_mps
        self._route_guarded = fast.route_guard
        self.counters["route_guard_ticks"] += fast.route_guard
        self.counters["lane_keep_ticks"] += fast.lane_keep
        return fast.actuation, fast.rule.value, fast.target_speed_mps

    def _publish(
        self,
        frame: SensorFrame,
        act: Actuation,
        age_s: float,
        rule: str,
        target_mps: float,
    ) -> None:
        h = self.handoff
        self.control_pub.put(
            ControlCommand(
                tick=frame.tick,
                sim_time_s=frame.sim_time_s,
                steer=float(np.clip(act.steer, -1.0, 1.0)),
                throttle=float(np.clip(act.throttle, 0.0, 1.0)),
                brake=float(np.clip(act.brake, 0.0, 1.0)),
                source=SOURCE,
                mode=h.mode,
            )
        )
        q = self.query
        request_id = q.query.request_id if q else ""
        worker_id = q.consultation.worker_id if q else ""
        if not request_id and self.record is not None:
            request_id = self.record.fields["request_id"]
            worker_id = self.record.fields["worker_id"]
        elapsed = (
            frame.sim_time_s - h.decision_started_s
            if h.decision_started_s is not None
            else 0.0
        )
        self.state_pub.put(
            ArbiterState(
                tick=frame.tick,
                sim_time_s=frame.sim_time_s,
                mode=h.mode,
                reason=h.reason[:500],
                stop_timer_s=round(h.stop_timer_s, 3),
                plan_age_s=round(min(age_s, MAX_AGE_S), 3)
                if math.isfinite(age_s)
                else MAX_AGE_S,
                query_outstanding=q is not None,
                active_decision=h.decision,
                decision_elapsed_s=round(max(elapsed, 0.0), 3),
                target_speed_mps=round(float(target_mps), 3),
                live_workers=len(self.client.live()) if self.client else 0,
                active_rule=rule,
                route_guard=self._route_guarded,
                request_id=request_id,
                worker_id=worker_id,
            )
        )

    def close(self) -> None:
        """Stop following the workers (the bus is closed by its owner)."""
        if self.client is not None:
            self.client.close()
