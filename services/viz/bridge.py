"""Follow one run on a bus and log it to a Foxglove context.

A :class:`Bridge` subscribes to the run's world truth, sensors, plans,
arbiter states, decisions and events, fetches the HD map once per route,
converts each message with :mod:`services.viz.scene` and logs the result
on the Foxglove channels of :data:`CHANNELS`. Whatever sink is attached
to the context (an MCAP writer, a WebSocket server) receives them.

Transport callbacks only append to a bounded queue; conversion happens on
the bridge's own thread, so a slow sink never stalls a Zenoh callback,
and the stack never waits for the bridge: when it falls behind, the
oldest queued messages are dropped and counted.
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Self

import foxglove
import numpy as np
from foxglove.channels import (
    FrameTransformChannel,
    LogChannel,
    PoseInFrameChannel,
    RawImageChannel,
    SceneUpdateChannel,
)

from schemas.arbiter import ArbiterState, DecisionRecord
from schemas.planner import Plan
from schemas.sim import (
    EventKind,
    MapData,
    MapRequest,
    SensorFrame,
    SimEvent,
    WorldTruth,
)
from schemas.topics import (
    ARBITER_STATE,
    DECISIONS,
    EVENTS,
    MAP,
    PLAN,
    SENSORS,
    TRUTH,
    Delivery,
)
from services.common.bus import Bus, PendingReply, Subscription
from services.common.errors import QueryError
from services.common.log import RateLimiter, get_logger
from services.common.ticks import TickGate, TickKind
from services.viz import scene
from services.viz.clock import Timeline

__all__ = ["CHANNELS", "Bridge", "BridgeSink", "BridgeStats"]

_log = get_logger(__name__)


def _object(title: str, **properties: str) -> dict[str, Any]:
    return {
        "title": title,
        "type": "object",
        "properties": {
            name: {"type": kind.split("|")} if "|" in kind else {"type": kind}
            for name, kind in properties.items()
        },
    }


EGO_STATE_SCHEMA = _object(
    "lead.EgoState",
    tick="integer",
    sim_time_s="number",
    route_id="string",
    speed_mps="number",
    steer="number",
    lane_id="integer",
    route_progress_m="number",
    route_length_m="number",
    route_progress_pct="number",
    actors="integer",
    scenarios_active="array",
)
PLAN_FLAGS_SCHEMA = _object(
    "lead.PlanFlags",
    tick="integer",
    sim_time_s="number",
    red_light_prob="number",
    stop_sign_prob="number",
    junction_prob="number",
    stop_line_m="number|null",
    speed_mps="number",
    target_xy_m="array",
    command="string",
    objects="integer",
    waypoints="integer",
    inference_ms="number",
    model_id="string",
)
SENSOR_STATE_SCHEMA = _object(
    "lead.SensorState",
    tick="integer",
    sim_time_s="number",
    speed_mps="number",
    gnss_x_m="number",
    gnss_y_m="number",
    compass_rad="number",
)

CHANNELS: dict[str, str] = {
    "/tf": "foxglove.FrameTransform",
    "/ego/pose": "foxglove.PoseInFrame",
    "/ego/state": "lead.EgoState",
    "/world/actors": "foxglove.SceneUpdate",
    "/world/signals": "foxglove.SceneUpdate",
    "/world/infractions": "foxglove.SceneUpdate",
    "/map": "foxglove.SceneUpdate",
    "/map/route": "foxglove.SceneUpdate",
    "/planner/plan": "foxglove.SceneUpdate",
    "/planner/flags": "lead.PlanFlags",
    "/sensors/lidar_bev": "foxglove.RawImage",
    "/sensors/cameras": "foxglove.RawImage",
    "/sensors/ego": "lead.SensorState",
    "/arbiter/state": "lead.ArbiterState",
    "/arbiter/decisions": "lead.DecisionRecord",
    "/log": "foxglove.Log",
}
"""Foxglove topic -> schema name of every channel a bridge logs to."""

SENSOR_CHANNELS = ("/sensors/lidar_bev", "/sensors/cameras", "/sensors/ego")
"""Channels fed by ``sim/sensors`` (absent when sensors are not followed)."""

TICK_STREAMS = frozenset({TRUTH.name, SENSORS.name, PLAN.name, ARBITER_STATE.name})
"""Bus topics sent every tick: when the bridge falls behind, these are dropped."""
MAP_REPLY = "map_reply"
"""Queue entry name of an answered map query."""
MAP_TIMEOUT_S = 10.0
MAP_RETRY_S = 2.0


class _Channels:
    """The Foxglove channels of one context, by topic."""

    def __init__(self, context: foxglove.Context, sensors: bool) -> None:
        typed = {
            "foxglove.FrameTransform": FrameTransformChannel,
            "foxglove.PoseInFrame": PoseInFrameChannel,
            "foxglove.SceneUpdate": SceneUpdateChannel,
            "foxglove.RawImage": RawImageChannel,
            "foxglove.Log": LogChannel,
        }
        json_schemas = {
            "lead.EgoState": EGO_STATE_SCHEMA,
            "lead.PlanFlags": PLAN_FLAGS_SCHEMA,
            "lead.SensorState": SENSOR_STATE_SCHEMA,
            "lead.ArbiterState": scene.json_schema(ArbiterState, "lead.ArbiterState"),
            "lead.DecisionRecord": scene.json_schema(
                DecisionRecord, "lead.DecisionRecord"
            ),
        }
        self.by_topic: dict[str, Any] = {}
        for topic, schema in CHANNELS.items():
            if not sensors and topic in SENSOR_CHANNELS:
                continue
            if schema in typed:
                self.by_topic[topic] = typed[schema](topic, context=context)
            else:
                self.by_topic[topic] = foxglove.Channel(
                    topic, schema=json_schemas[schema], context=context
                )

    def close(self) -> None:
        for channel in self.by_topic.values():
            channel.close()


@dataclass
class BridgeStats:
    """What a bridge saw and did (read it after :meth:`Bridge.close`)."""

    received: collections.Counter[str]
    """Messages taken from the bus, by bus topic name."""
    logged: collections.Counter[str]
    """Messages logged, by Foxglove topic."""
    dropped: int = 0
    """Messages dropped because the bridge fell behind."""
    failed: int = 0
    """Messages that could not be converted (logged and skipped)."""
    resent: collections.Counter[str] = field(default_factory=collections.Counter)
    """Ticks the world sent again in lockstep (logged once), by stream."""
    routes_ended: int = 0
    maps: int = 0
    """HD maps fetched."""
    cpu_s: float = 0.0
    """CPU time of the bridge's thread (converting and logging), set on close."""


class Bridge:
    """Logs one run of a bus to a Foxglove context until closed.

    ``sensors=False`` leaves ``sim/sensors`` alone: the world service
    renders sensors only for subscribers, so a recording of an expert run
    without them costs the world nothing extra. ``origin_ns`` is the log
    time of sim time 0 of the first route (default: now, whole seconds).
    ``on_time`` receives the log time of each world tick (a live server
    broadcasts it as its clock).
    """

    def __init__(
        self,
        bus: Bus,
        context: foxglove.Context,
        *,
        sensors: bool = True,
        origin_ns: int | None = None,
        queue_depth: int = 512,
        on_time: Callable[[int], None] | None = None,
    ) -> None:
        self.bus = bus
        self.sensors = sensors
        self.stats = BridgeStats(collections.Counter(), collections.Counter())
        if origin_ns is None:
            origin_ns = int(time.time()) * 1_000_000_000
        self.timeline = Timeline(origin_ns)
        self._on_time = on_time
        self._channels = _Channels(context, sensors)
        self._queue: collections.deque[tuple[str, Any]] = collections.deque()
        self._depth = queue_depth
        self._cond = threading.Condition()
        self._closing = False
        self._limiter = RateLimiter(1.0)
        self._route_key: tuple[str, int] | None = None
        self._map: MapData | None = None
        self._lamps: scene.SignalLamps | None = None
        self._map_due = 0.0
        self._map_query: PendingReply[MapData] | None = None
        self._route_ns = 0
        self._map_lanes: list[int] = []
        self._signals: bytes | None = None
        self._static: dict[str, Any] = {}
        self._republish = False
        self._infractions = 0
        self._last_ended: tuple[str, int] | None = None
        self._ticks: dict[str, TickGate] = collections.defaultdict(TickGate)
        topics: list[Any] = [TRUTH, PLAN, ARBITER_STATE, DECISIONS, EVENTS]
        if sensors:
            topics.insert(1, SENSORS)
        self._subs: list[Subscription[Any]] = [
            bus.subscribe(topic, on_message=self._enqueuer(topic.name))
            for topic in topics
        ]
        self._thread = threading.Thread(
            target=self._loop, name="viz-bridge", daemon=True
        )
        self._thread.start()

    # -- transport side: enqueue only -----------------------------------------
    def _enqueuer(self, name: str) -> Callable[[Any], None]:
        def enqueue(message: Any) -> None:
            with self._cond:
                if self._closing:
                    return
                if len(self._queue) >= self._depth and self._drop_oldest_tick():
                    self.stats.dropped += 1
                    dropped = True
                else:
                    dropped = False
                self._queue.append((name, message))
                self._cond.notify()
            if dropped and self._limiter.allow("dropped")[0]:
                _log.warning(
                    "falling behind: oldest ticks dropped", total=self.stats.dropped
                )

        return enqueue

    def _drop_oldest_tick(self) -> bool:
        """Drop the oldest per-tick message (never an event, decision or map)."""
        for i, (name, _) in enumerate(self._queue):
            if name in TICK_STREAMS:
                del self._queue[i]
                return True
        return False

    def republish_static(self) -> None:
        """Log the map, route and signal scenes again (a viewer joined).

        Safe from any thread: the bridge's loop does the work.
        """
        with self._cond:
            self._republish = True
            self._cond.notify()

    # -- the loop ---------------------------------------------------------------
    def _loop(self) -> None:
        while True:
            with self._cond:
                while not self._queue and not self._closing and not self._republish:
                    self._cond.wait(0.1)
                if self._republish:
                    self._republish = False
                    static = dict(self._static)
                else:
                    static = {}
                item = self._queue.popleft() if self._queue else None
                if item is None and self._closing and not static:
                    self.stats.cpu_s = time.thread_time()
                    return
            for sub in self._subs:
                if sub.topic.qos.delivery is Delivery.FIFO:
                    sub.drain()  # everything arrived through enqueue already
            for topic, (value, ns) in static.items():
                self._emit(topic, lambda v=value: v, ns)
            if item is not None:
                self._handle(*item)

    def _handle(self, name: str, message: Any) -> None:
        if name != MAP_REPLY:
            self.stats.received[name] += 1
        try:
            if isinstance(message, WorldTruth):
                self._truth(message)
            elif isinstance(message, SensorFrame):
                self._sensors(message)
            elif isinstance(message, Plan):
                self._plan(message)
            elif isinstance(message, ArbiterState):
                self._arbiter(message)
            elif isinstance(message, DecisionRecord):
                self._decision(message)
            elif isinstance(message, SimEvent):
                self._event(message)
            elif name == MAP_REPLY:
                self._map_reply(message)
        except Exception as exc:
            self._failed(name, exc)

    def watched(self, topic: str) -> bool:
        """Whether some sink (a file, a connected viewer) takes ``topic`` now."""
        channel = self._channels.by_topic.get(topic)
        return channel is not None and channel.has_sinks()

    def _emit(self, topic: str, make: Callable[[], Any], ns: int) -> Any | None:
        """Build and log one value, only if some sink listens on ``topic``."""
        if not self.watched(topic):
            return None
        channel = self._channels.by_topic[topic]
        try:
            value = make()
        except Exception as exc:  # one bad conversion loses only its own channel
            self._failed(topic, exc)
            return None
        if value is None:
            return None
        channel.log(value, log_time=ns)
        self.stats.logged[topic] += 1
        return value

    def _failed(self, where: str, exc: Exception) -> None:
        self.stats.failed += 1
        allowed, held = self._limiter.allow(where)
        if allowed:
            _log.warning(
                "message not converted",
                channel=where,
                error=f"{type(exc).__name__}: {exc}",
                suppressed=held,
            )

    def _emit_static(self, topic: str, make: Callable[[], Any], ns: int) -> None:
        """Like :meth:`_emit`, and keep the value for :meth:`republish_static`."""
        value = make()
        self._static[topic] = (value, ns)
        self._emit(topic, lambda: value, ns)

    def _resent(self, stream: str, route_id: str, tick: int) -> bool:
        """Whether this tick of ``stream`` was logged already: in lockstep the
        world sends a tick's frames again while the agent has not answered,
        and a recording holds each tick once."""
        if self._ticks[stream].admit(route_id, tick) is TickKind.REPEAT:
            self.stats.resent[stream] += 1
            return True
        return False

    def _truth(self, truth: WorldTruth) -> None:
        if self._resent("truth", truth.route_id, truth.tick):
            return
        ns = self.timeline.log_time_ns(truth.sim_time_s, truth.route_id, "truth")
        key = (truth.route_id, self.timeline.segment_of("truth"))
        if key != self._route_key:
            self._route_key, self._route_ns = key, ns
            self._map, self._lamps, self._signals = None, None, None
            self._map_query, self._map_due = None, 0.0
        if self._map is None:
            self._follow_map(truth)
        if self._on_time is not None:
            self._on_time(ns)
        self._emit("/tf", lambda: scene.ego_transform(truth, ns), ns)
        self._emit("/ego/pose", lambda: scene.ego_pose(truth, ns), ns)
        self._emit("/world/actors", lambda: scene.actor_scene(truth, ns), ns)
        self._emit("/ego/state", lambda: scene.ego_state(truth), ns)
        signals = np.asarray(truth.signal_states).tobytes()
        lamps = self._lamps
        if lamps is not None and signals != self._signals:
            self._signals = signals
            self._emit_static(
                "/world/signals",
                lambda: scene.signal_scene(truth.signal_states, lamps, ns),
                ns,
            )

    def _follow_map(self, truth: WorldTruth) -> None:
        """Ask for the route's HD map without waiting for it.

        The reply is handled in the loop, when it arrives or at the next
        world tick, whichever comes first; the map scenes are stamped at
        the route's first tick, so a replay shows the map from the start.
        """
        query = self._map_query
        if query is None:
            if time.monotonic() >= self._map_due:
                self._map_lanes = truth.route_lane_ids.tolist()
                query = self.bus.request(MAP, MapRequest(), timeout_s=MAP_TIMEOUT_S)
                self._map_query = query
                query.add_done_callback(self._enqueuer(MAP_REPLY))
        elif query.done():
            self._map_reply(query)

    def _map_reply(self, query: PendingReply[MapData]) -> None:
        if query is not self._map_query:
            return  # answered already, or asked for an earlier route
        self._map_query = None
        try:
            data = query.result(0.0)
        except QueryError as exc:
            self._map_due = time.monotonic() + MAP_RETRY_S
            _log.warning("map unavailable", route=self._route_key, error=str(exc))
            return
        self._map = data
        self._lamps = scene.SignalLamps.of(data)
        self.stats.maps += 1
        ns, lanes = self._route_ns, self._map_lanes
        self._emit_static("/map", lambda: scene.map_scene(data, ns), ns)
        self._emit_static("/map/route", lambda: scene.route_scene(lanes, data, ns), ns)

    def _sensors(self, frame: SensorFrame) -> None:
        if self._resent("sensors", frame.route_id, frame.tick):
            return
        ns = self.timeline.log_time_ns(
            frame.sim_time_s, frame.route_id or None, "sensors"
        )
        self._emit("/sensors/lidar_bev", lambda: scene.bev_image(frame, ns), ns)
        self._emit("/sensors/cameras", lambda: scene.camera_image(frame, ns), ns)
        self._emit("/sensors/ego", lambda: scene.sensor_state(frame), ns)

    def _plan(self, plan: Plan) -> None:
        ns = self.timeline.log_time_ns(plan.sim_time_s)
        self._emit("/planner/plan", lambda: scene.plan_scene(plan, ns), ns)
        self._emit("/planner/flags", lambda: scene.plan_flags(plan), ns)

    def _arbiter(self, state: ArbiterState) -> None:
        ns = self.timeline.log_time_ns(state.sim_time_s)
        self._emit("/arbiter/state", lambda: scene.jsonable(state), ns)

    def _decision(self, record: DecisionRecord) -> None:
        ns = self.timeline.log_time_ns(record.sim_time_s)
        self._emit("/arbiter/decisions", lambda: scene.jsonable(record), ns)
        self._emit("/log", lambda: scene.decision_log(record, ns), ns)

    def _event(self, event: SimEvent) -> None:
        ns = self.timeline.log_time_ns(event.sim_time_s, event.route_id, "events")
        self._emit("/log", lambda: scene.event_log(event, ns), ns)
        index = self._infractions
        if self._emit(
            "/world/infractions", lambda: scene.infraction_scene(event, ns, index), ns
        ):
            self._infractions += 1
        if event.kind is EventKind.ROUTE_ENDED:
            ended = (event.route_id, self.timeline.segment_of("events"))
            if ended != self._last_ended:  # the world may report an end twice
                self._last_ended = ended
                self.stats.routes_ended += 1

    # -- lifecycle ----------------------------------------------------------------
    def close(self, timeout_s: float = 10.0) -> BridgeStats:
        """Stop following the bus, log what is queued, and return the stats."""
        for sub in self._subs:
            sub.close()
        with self._cond:
            self._closing = True
            self._cond.notify_all()
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            _log.warning("bridge did not finish its queue", queued=len(self._queue))
        self._channels.close()
        return self.stats


class BridgeSink:
    """A bridge and the Foxglove sink it feeds, closed together (once).

    Subclasses set ``self.bridge`` and implement :meth:`_close_sink`.
    """

    bridge: Bridge
    _final: BridgeStats | None = None

    @property
    def stats(self) -> BridgeStats:
        return self._final or self.bridge.stats

    def _close_sink(self) -> None:
        raise NotImplementedError

    def close(self) -> BridgeStats:
        """Stop following the bus, log what is queued, then close the sink."""
        if self._final is None:
            self._final = self.bridge.close()
            self._close_sink()
        return self._final

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
