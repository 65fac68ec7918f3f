"""The world service: owns the clock, serves the map and admin queries,
and runs routes in lockstep or realtime (DESIGN §4, §5).

Lockstep: publish SensorFrame(k) and WorldTruth(k), let the NPCs decide
their controls (``World.prepare``, which needs no ego control), wait for
ControlCommand(k) (up to ``control_timeout_s``, sending tick k's frames
again every ``resend_s`` meanwhile; on timeout the previous command is
applied and a late control counted), then step. Realtime: tick
at wall-clock 20 Hz with the newest command; the drive-by-wire watchdog
brakes when no command newer than ``watchdog_s`` has arrived.
"""

from __future__ import annotations

import threading
import time
from typing import Any

from schemas.route import RouteSpec
from schemas.sim import (
    AdminOp,
    AdminReply,
    AdminRequest,
    ControlCommand,
    EventKind,
    MapData,
    MapRequest,
    RouteRecord,
    SimEvent,
    SimState,
    SimStatus,
    TimeMode,
)
from schemas.topics import ADMIN, CONTROL, DECISIONS, EVENTS, MAP, SENSORS, TRUTH
from services.common.bus import Bus, Publisher
from services.common.log import get_logger
from services.driving import map_codec
from services.driving.route import RouteError
from services.sim import adapters
from services.sim.config import SimConfig
from services.sim.scoring import route_timeout_s
from services.sim.world.world import Control, World

__all__ = ["SimService"]

_log = get_logger(__name__)

FULL_BRAKE = Control(steer=0.0, throttle=0.0, brake=1.0)


class SimService:
    """One world at a time, driven over a bus."""

    def __init__(self, bus: Bus, config: SimConfig | None = None) -> None:
        self.bus = bus
        self.config = config or SimConfig()
        self._lock = threading.RLock()
        self.world: World | None = None
        self.state = SimState.IDLE
        self.time_mode = TimeMode.LOCKSTEP
        self.record: dict[str, Any] | None = None
        self._maps: dict[str, MapData] = {}
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._latest: tuple[ControlCommand, float] | None = None
        self._sent: list[tuple[Publisher[Any], Any]] = []
        """The frames of the tick in progress, as sent (lockstep resends them)."""
        self.sensors_pub = bus.publisher(SENSORS)
        self.truth_pub = bus.publisher(TRUTH)
        self.events_pub = bus.publisher(EVENTS)
        self.control_sub = bus.subscribe(CONTROL, on_message=self._on_control)
        self.decisions_sub = bus.subscribe(DECISIONS)
        bus.serve(ADMIN, self.handle_admin, workers=2)
        bus.serve(MAP, self.handle_map, workers=1)

    def _on_control(self, command: ControlCommand) -> None:
        self._latest = (command, time.monotonic())

    # -- queries ---------------------------------------------------------------
    def status(self) -> SimStatus:
        with self._lock:
            w = self.world
            return SimStatus(
                state=self.state,
                route_id=w.spec.id if w else "",
                tick=w.tick if w else 0,
                sim_time_s=w.t if w else 0.0,
                route_progress_pct=float(w.scorer.completion_pct) if w else 0.0,
                time_mode=self.time_mode,
                end_status=(self.record or {}).get("status", "")
                if self.state is SimState.ENDED
                else "",
                route_length_m=w.route.length_m if w else 0.0,
                route_timeout_s=route_timeout_s(w.route.length_m) if w else 0.0,
            )

    def _reply(
        self, ok: bool, message: str = "", record: dict[str, Any] | None = None
    ) -> AdminReply:
        return AdminReply(
            ok=ok,
            message=message,
            status=self.status(),
            record=None if record is None else RouteRecord.model_validate(record),
        )

    def handle_admin(self, request: AdminRequest) -> AdminReply:
        op = request.op
        if op is AdminOp.LOAD_ROUTE:
            if request.route is None:
                return self._reply(False, "load_route needs a route")
            return self.load(request.route, request.seed, request.time_mode)
        if op is AdminOp.START:
            return self.start()
        if op is AdminOp.STOP:
            self.stop("Failed - Stopped by the evaluator")
            return self._reply(True, "stopped")
        if op is AdminOp.STATUS:
            return self._reply(True)
        if op is AdminOp.RESULTS:
            with self._lock:
                if self.state is not SimState.ENDED or self.record is None:
                    return self._reply(False, f"no results while {self.state.value}")
                return self._reply(True, "results", self.record)
        return self._reply(False, f"unknown op {op}")

    def handle_map(self, request: MapRequest) -> MapData:
        with self._lock:
            if self.world is None:
                raise LookupError("no route loaded, so no map yet")
            town = self.world.town
            cached = self._maps.get(town.name)
            if cached is None:
                cached = map_codec.map_data(town)
                self._maps[town.name] = cached
            return cached

    # -- lifecycle ---------------------------------------------------------------
    def load(self, route: RouteSpec, seed: int, time_mode: TimeMode) -> AdminReply:
        self.stop("Failed - Replaced by another route")
        try:
            world = World(route, seed=seed, config=self.config.world())
        except RouteError as exc:
            return self._reply(False, str(exc))
        with self._lock:
            self.world = world
            self.state = SimState.LOADED
            self.time_mode = time_mode
            self.record = None
            self._counters: dict[str, float] = {
                "late_controls": 0,
                "resent_ticks": 0,
                "watchdog_brakes": 0,
                "slow_waits": 0,
                "slow_wait_s": 0.0,
            }
            self._mode_time: dict[str, float] = {}
            self._trace: list[list[float | str]] = []
            self._started = time.monotonic()
            self._malformed_at_start = self.control_sub.malformed
        _log.info(
            "route loaded",
            route=route.id,
            town=route.town,
            length_m=round(world.route.length_m, 1),
            seed=seed,
            mode=time_mode.value,
        )
        return self._reply(True, f"loaded {route.id}")

    def start(self) -> AdminReply:
        with self._lock:
            if self.state is not SimState.LOADED:
                return self._reply(False, f"cannot start while {self.state.value}")
            self.state = SimState.RUNNING
            self._stop.clear()
            self._thread = threading.Thread(
                target=self._run, name="sim-loop", daemon=True
            )
            self._thread.start()
        return self._reply(True, "started")

    def stop(self, failure: str) -> None:
        thread = self._thread
        if thread is not None and thread.is_alive():
            self._stop.set()
            thread.join(timeout=10.0)
        with self._lock:
            if (
                self.state is SimState.RUNNING
                and self.world is not None
                and self.record is None
            ):
                self._finish(failure)

    def close(self) -> None:
        self.stop("Failed - Simulation shut down")

    # -- the loop ----------------------------------------------------------------
    def _publish_tick(self, world: World) -> None:
        sent: list[tuple[Publisher[Any], Any]] = []
        if self.sensors_pub.has_subscribers():
            sent.append(
                (self.sensors_pub, adapters.sensor_frame(world, world.read_sensors()))
            )
        if self.truth_pub.has_subscribers():
            sent.append((self.truth_pub, adapters.world_truth(world, world.truth())))
        for pub, message in sent:
            pub.put(message)
        self._sent = sent

    def _resend_tick(self) -> None:
        """Send the current tick's frames again (lockstep, no answer yet)."""
        self._counters["resent_ticks"] += 1
        for pub, message in self._sent:
            pub.put(message)

    def _event(
        self, world: World, kind: EventKind, message: str, **detail: Any
    ) -> None:
        self.events_pub.put(
            SimEvent(
                tick=world.tick,
                sim_time_s=world.t,
                kind=kind,
                route_id=world.spec.id,
                message=message,
                detail=detail,
            )
        )

    def _wait_control(self, tick: int, timeout_s: float) -> ControlCommand | None:
        """ControlCommand(tick) within ``timeout_s`` of wall time, or None.

        A command of this tick with ``defer_s > 0`` declares that the agent
        waits for its slow system (DESIGN §4): the wait is extended to
        ``defer_s`` from then (at most ``max_defer_s``), counted apart as a
        slow wait, and the command of the same tick with ``defer_s = 0``
        that follows is the one applied.
        """
        start = time.monotonic()
        deadline = start + timeout_s
        resend_at = start + self.config.resend_s
        declared_at: float | None = None
        try:
            while True:
                now = time.monotonic()
                if now >= deadline:
                    return None
                if declared_at is None and now >= resend_at:
                    self._resend_tick()
                    resend_at = now + self.config.resend_s
                wait = deadline - now
                if declared_at is None:
                    wait = min(wait, max(resend_at - now, 0.0))
                command = self.control_sub.recv(wait)
                if command is None:
                    continue
                if command.tick != tick:
                    continue  # older ticks are stale answers; ignore them
                if command.defer_s <= 0.0:
                    return command
                now = time.monotonic()
                if declared_at is None:
                    declared_at = now
                    self._counters["slow_waits"] += 1
                bound = min(command.defer_s, self.config.max_defer_s)
                deadline = max(deadline, now + bound)
        finally:
            if declared_at is not None:
                self._counters["slow_wait_s"] += time.monotonic() - declared_at

    def _run(self) -> None:
        world = self.world
        assert world is not None
        cfg = self.config
        self._started = time.monotonic()
        waited = time.monotonic() + cfg.agent_wait_s
        while not (
            self.sensors_pub.has_subscribers() or self.truth_pub.has_subscribers()
        ):
            if time.monotonic() > waited or self._stop.is_set():
                break
            time.sleep(0.05)
        self.control_sub.drain()
        self.decisions_sub.drain()
        self._event(world, EventKind.ROUTE_STARTED, f"{world.spec.id} started")
        try:
            if self.time_mode is TimeMode.LOCKSTEP:
                self._lockstep(world)
            else:
                self._realtime(world)
        except Exception as exc:  # a world bug must not hang the evaluation
            _log.exception("simulation crashed", route=world.spec.id)
            with self._lock:
                self._finish(f"Failed - Simulation crashed ({type(exc).__name__})")
            return
        with self._lock:
            if self.record is None:
                self._finish(
                    None if world.ended else "Failed - Stopped by the evaluator"
                )

    def _lockstep(self, world: World) -> None:
        cfg = self.config
        last = FULL_BRAKE
        late_run = 0
        timeout_s = cfg.first_control_timeout_s
        while not self._stop.is_set() and world.ended is None:
            tick = world.tick
            self._publish_tick(world)
            # the NPCs' half of the tick runs while the agent computes its control
            world.prepare()
            command = self._wait_control(tick, timeout_s)
            timeout_s = cfg.control_timeout_s
            if command is None:
                self._counters["late_controls"] += 1
                late_run += 1
                if late_run >= cfg.max_late_in_a_row:
                    with self._lock:
                        self._finish("Failed - Agent stopped answering")
                    return
                control, mode = last, "late"
            else:
                late_run = 0
                control, mode = (
                    adapters.control_of(command),
                    (command.mode.value if command.mode else command.source),
                )
                last = control
            self._advance(world, control, mode)

    def _realtime(self, world: World) -> None:
        cfg = self.config
        next_t = time.monotonic()
        while not self._stop.is_set() and world.ended is None:
            self._publish_tick(world)
            latest = self._latest
            now = time.monotonic()
            if latest is None or now - latest[1] > cfg.watchdog_s:
                self._counters["watchdog_brakes"] += 1
                control, mode = FULL_BRAKE, "watchdog"
            else:
                command = latest[0]
                control, mode = (
                    adapters.control_of(command),
                    (command.mode.value if command.mode else command.source),
                )
            self._advance(world, control, mode)
            next_t += world.dt
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                next_t = time.monotonic()

    def _advance(self, world: World, control: Control, mode: str) -> None:
        self._mode_time[mode] = self._mode_time.get(mode, 0.0) + world.dt
        if world.tick % self.config.trace_every_ticks == 0:
            self._trace.append(
                [
                    round(world.t, 2),
                    round(world.ego.x, 2),
                    round(world.ego.y, 2),
                    round(world.ego.v, 2),
                    mode,
                ]
            )
        for event in world.step(control):
            if event.kind == "route_ended":
                continue  # _finish announces it once, when the record is final
            self.events_pub.put(adapters.sim_event(world, event))

    def _decisions(self) -> list[dict[str, Any]]:
        """The slow-system consultations of this route, last record of each."""
        latest: dict[str, dict[str, Any]] = {}
        for record in self.decisions_sub.drain():
            latest[record.request_id] = record.model_dump(mode="json")
        return list(latest.values())

    def _finish(self, failure: str | None) -> None:
        world = self.world
        assert world is not None
        extra = {
            "late_controls": self._counters["late_controls"],
            "resent_ticks": int(self._counters["resent_ticks"]),
            "watchdog_brakes": self._counters["watchdog_brakes"],
            "slow_waits": int(self._counters["slow_waits"]),
            "slow_wait_s": round(self._counters["slow_wait_s"], 3),
            "decisions": self._decisions(),
            "malformed_controls": self.control_sub.malformed - self._malformed_at_start,
            "mode_time_s": {k: round(v, 2) for k, v in self._mode_time.items()},
            "ticks": world.tick,
            "town": world.town.name,
            "npc_collisions": world.physics.npc_contacts,
            "npc_respawns": world.traffic.respawns,
            "trace": self._trace,
            "route_xy": [
                [round(float(x), 1), round(float(y), 1)]
                for x, y in world.route.dense[::5]
            ],
            "scenarios": [
                {
                    "id": s.id,
                    "type": s.kind.value,
                    "trigger_m": s.trigger_m,
                    "fired": s.fired,
                }
                for s in world.scenarios
            ],
        }
        self.record = world.scorer.finish(
            duration_system_s=time.monotonic() - self._started,
            failure=failure,
            extra=extra,
        )
        self.state = SimState.ENDED
        status = self.record["status"]
        _log.info(
            "route ended",
            route=world.spec.id,
            status=status,
            ds=round(self.record["scores"]["score_composed"], 2),
            rc=round(self.record["scores"]["score_route"], 2),
            ticks=world.tick,
        )
        try:
            self._event(world, EventKind.ROUTE_ENDED, status)
        except Exception:
            _log.warning("could not publish route end", route=world.spec.id)
