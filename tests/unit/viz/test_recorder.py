"""A recording of scripted messages on an in-memory bus, read back with the
``mcap`` reader: channels, schemas, message counts, times and contents."""

from __future__ import annotations

import json
import threading
from pathlib import Path

import numpy as np
import pytest

from schemas.arbiter import Mode
from schemas.sim import EventKind
from schemas.topics import (
    ARBITER_STATE,
    DECISIONS,
    EVENTS,
    MAP,
    PLAN,
    SENSORS,
    TRUTH,
)
from services.common.bus import poll_until
from services.common.fake_bus import FakeBus, FakeNetwork
from services.viz.bridge import CHANNELS, SENSOR_CHANNELS, Bridge
from services.viz.clock import NS_PER_S
from services.viz.recorder import Recorder, record_until
from tests.unit.viz.conftest import (
    TICKS,
    make_decision,
    make_event,
    make_plan,
    make_state,
)
from tests.unit.viz.mcap_read import read_recording

ORIGIN = 1_700_000_000 * NS_PER_S
RUN = "viz"
WAIT_S = 120.0
"""Bound on a wait for the bridge's thread (a map reply, the end of a route
it works through: a dozen sensor frames rendered and compressed). Only a
broken bridge comes near it; a loaded machine takes seconds, not minutes."""


@pytest.fixture
def net() -> FakeNetwork:
    return FakeNetwork()


@pytest.fixture
def sim(net: FakeNetwork, drive):
    bus = FakeBus(net, run=RUN)
    bus.serve(MAP, lambda request: drive.map)
    yield bus
    bus.close()


def play(
    sim: FakeBus, drive, *, plans: bool = True, bridge: Bridge | None = None
) -> None:
    """One short route as the stack would publish it.

    With ``bridge``, the ticks after the first wait until that bridge has
    the HD map it asked for at the first tick, as in a real route, whose
    map reply (milliseconds) comes long before its end. Published without
    a pause, a dozen ticks outrun the reply on a loaded machine: the route
    would end, and the recording close, before the map is known.
    """
    sim.publish(EVENTS, make_event(EventKind.ROUTE_STARTED, 0.0))
    for k, (truth, frame) in enumerate(zip(drive.truths, drive.sensors, strict=True)):
        if k == 1 and bridge is not None:
            assert poll_until(lambda: bridge.stats.maps == 1, WAIT_S)
        sim.publish(TRUTH, truth)
        sim.publish(SENSORS, frame)
        if plans:
            sim.publish(PLAN, make_plan(truth.tick, truth.sim_time_s))
            sim.publish(ARBITER_STATE, make_state(truth.tick, truth.sim_time_s))
    t = drive.truths[-1].sim_time_s
    sim.publish(DECISIONS, make_decision(drive.truths[-1].tick, t))
    sim.publish(
        EVENTS,
        make_event(
            EventKind.INFRACTION,
            t,
            message="collision with vehicle 104",
            infraction="collisions_vehicle",
            x_m=1.0,
            y_m=2.0,
        ),
    )
    sim.publish(EVENTS, make_event(EventKind.ROUTE_ENDED, t, message="Completed"))


def record(net, sim, drive, path: Path, **kwargs) -> Recorder:
    recorder = Recorder(FakeBus(net, run=RUN), path, origin_ns=ORIGIN, **kwargs)
    play(sim, drive, plans=kwargs.get("sensors", True), bridge=recorder.bridge)
    assert poll_until(lambda: recorder.bridge.stats.routes_ended == 1, WAIT_S)
    recorder.close()
    return recorder


def test_recording_has_every_channel_with_foxglove_schemas_and_counts(
    net, sim, drive, tmp_path
):
    path = tmp_path / "run.mcap"
    recorder = record(net, sim, drive, path)
    rec = read_recording(path)
    channels, counts = rec.channels, rec.counts
    assert {t: c[0] for t, c in channels.items()} == CHANNELS
    for topic, (schema, schema_encoding, encoding) in channels.items():
        if schema.startswith("foxglove."):
            assert (schema_encoding, encoding) == ("protobuf", "protobuf"), topic
        else:
            assert (schema_encoding, encoding) == ("jsonschema", "json"), topic
    per_tick = [
        "/tf",
        "/ego/pose",
        "/ego/state",
        "/world/actors",
        "/planner/plan",
        "/planner/flags",
        "/sensors/lidar_bev",
        "/sensors/cameras",
        "/sensors/ego",
        "/arbiter/state",
    ]
    assert {t: counts[t] for t in per_tick} == dict.fromkeys(per_tick, TICKS)
    assert counts["/map"] == counts["/map/route"] == 1
    assert counts["/arbiter/decisions"] == counts["/world/infractions"] == 1
    assert counts["/log"] == 4  # started, decision, infraction, ended
    assert counts["/world/signals"] >= 1
    stats = recorder.stats
    assert stats.dropped == stats.failed == 0 and stats.maps == 1
    assert sum(stats.logged.values()) == sum(counts.values())


def test_log_times_are_sim_times_and_contents_read_back(net, sim, drive, tmp_path):
    path = tmp_path / "run.mcap"
    record(net, sim, drive, path)
    rec = read_recording(path)
    messages = rec.messages
    tf = [(t, m) for topic, t, m in messages if topic == "/tf"]
    assert [t for t, _ in tf] == [
        ORIGIN + round(truth.sim_time_s * NS_PER_S) for truth in drive.truths
    ]
    last_tf = tf[-1][1]
    assert last_tf.translation.x == pytest.approx(drive.truths[-1].ego.x_m)
    assert (last_tf.timestamp.seconds * NS_PER_S + last_tf.timestamp.nanos) == tf[-1][0]
    first = next(m for topic, _, m in messages if topic == "/map")
    assert {"map/lanes", "map/buildings"} <= {e.id for e in first.entities}
    state = next(m for topic, _, m in messages if topic == "/arbiter/state")
    assert state["mode"] == Mode.E2E.value and state["active_rule"] == "idm"
    decision = next(m for topic, _, m in messages if topic == "/arbiter/decisions")
    assert decision["reasoning"]["perception"].startswith("a stopped car")
    logs = [m for topic, _, m in messages if topic == "/log"]
    assert [log.name for log in logs] == ["sim", "arbiter", "sim", "sim"]
    assert "Completed" in logs[-1].message
    actors = [m for topic, _, m in messages if topic == "/world/actors"][-1]
    assert len(actors.entities) == len(drive.truths[-1].actor_ids) + 1
    bev = next(m for topic, _, m in messages if topic == "/sensors/lidar_bev")
    assert bev.width == bev.height == 128 and len(bev.data) == 128 * 128 * 3


def test_bad_input_is_counted_and_the_recording_goes_on(net, sim, drive, tmp_path):
    path = tmp_path / "run.mcap"
    bus = FakeBus(net, run=RUN)
    recorder = Recorder(bus, path, origin_ns=ORIGIN)
    net.put(TRUTH.key(RUN), b"\x93not a world truth")
    broken = drive.sensors[0].model_copy(  # a tick of its own, not a resend
        update={"lidar_bev": np.zeros((0, 2, 2), np.uint8), "tick": 10_000}
    )
    sim.publish(SENSORS, broken)
    play(sim, drive, bridge=recorder.bridge)
    assert poll_until(lambda: recorder.bridge.stats.routes_ended == 1, WAIT_S)
    stats = recorder.close()
    counts = read_recording(path).counts
    assert bus.counters.get(f"malformed/{TRUTH.key(RUN)}") == 1
    assert stats.failed == 1  # the broken BEV; its other channels still came
    assert counts["/sensors/lidar_bev"] == TICKS
    assert counts["/sensors/cameras"] == TICKS + 1
    assert counts["/tf"] == TICKS


def test_without_a_map_the_world_is_still_recorded(net, drive, tmp_path):
    sim = FakeBus(net, run=RUN)  # serves no map
    path = tmp_path / "run.mcap"
    recorder = Recorder(FakeBus(net, run=RUN), path, origin_ns=ORIGIN)
    play(sim, drive)
    assert poll_until(lambda: recorder.bridge.stats.routes_ended == 1, WAIT_S)
    stats = recorder.close()
    counts = read_recording(path).counts
    assert stats.maps == 0 and counts["/map"] == 0 and counts["/world/signals"] == 0
    assert counts["/world/actors"] == TICKS


def test_no_sensors_leaves_the_sensor_topic_unsubscribed(net, sim, drive, tmp_path):
    path = tmp_path / "run.mcap"
    recorder = Recorder(FakeBus(net, run=RUN), path, origin_ns=ORIGIN, sensors=False)
    assert not net.has_subscribers(SENSORS.key(RUN))
    assert net.has_subscribers(TRUTH.key(RUN))
    play(sim, drive, bridge=recorder.bridge)
    assert poll_until(lambda: recorder.bridge.stats.routes_ended == 1, WAIT_S)
    recorder.close()
    rec = read_recording(path)
    channels, counts = rec.channels, rec.counts
    assert not set(SENSOR_CHANNELS) & set(channels)
    assert counts["/tf"] == TICKS


def test_an_existing_file_is_not_replaced(net, tmp_path):
    path = tmp_path / "run.mcap"
    path.write_bytes(b"precious")
    with pytest.raises(Exception, match="exist"):
        Recorder(FakeBus(net, run=RUN), path)
    assert path.read_bytes() == b"precious"


def test_record_until_stops_on_route_end_duration_or_signal(net, sim, drive, tmp_path):
    recorder = Recorder(FakeBus(net, run=RUN), tmp_path / "a.mcap", origin_ns=ORIGIN)
    stop = threading.Event()
    try:
        assert record_until(recorder, stop, duration_s=0.05) == "duration"
        threading.Timer(0.05, lambda: play(sim, drive)).start()
        assert record_until(recorder, stop, duration_s=WAIT_S, routes=1) == "routes"
        stop.set()
        assert record_until(recorder, stop, routes=0) == "stop"
    finally:
        recorder.close()
    json.dumps(recorder.stats.logged)


def test_a_route_end_reported_twice_counts_once(net, sim, drive, tmp_path):
    recorder = Recorder(FakeBus(net, run=RUN), tmp_path / "a.mcap", origin_ns=ORIGIN)
    play(sim, drive)
    sim.publish(EVENTS, make_event(EventKind.ROUTE_ENDED, 0.6, message="Completed"))
    sim.publish(EVENTS, make_event(EventKind.ROUTE_STARTED, 0.0, route_id="next"))
    # an event is counted as received before it is handled: the fifth one
    # (the next route's start) is taken once the repeated end is handled
    assert poll_until(lambda: recorder.bridge.stats.received["events"] == 5, WAIT_S)
    assert recorder.bridge.stats.routes_ended == 1
    sim.publish(EVENTS, make_event(EventKind.ROUTE_ENDED, 9.0, route_id="next"))
    assert poll_until(lambda: recorder.bridge.stats.routes_ended == 2, WAIT_S)
    stats = recorder.close()  # everything queued is handled by now
    assert (stats.received["events"], stats.routes_ended) == (6, 2)


def test_sensor_frames_arriving_late_keep_their_times(net, sim, drive, tmp_path):
    path = tmp_path / "run.mcap"
    recorder = Recorder(FakeBus(net, run=RUN), path, origin_ns=ORIGIN)
    truths = drive.truths * 3  # 36 ticks of truth (ticks repeat: time is what counts)
    for k, truth in enumerate(truths):
        if k == 1:  # the map reply comes before the route ends (see play)
            assert poll_until(lambda: recorder.bridge.stats.maps == 1, WAIT_S)
        sim.publish(TRUTH, truth.model_copy(update={"tick": k, "sim_time_s": k * 0.05}))
    for k, frame in enumerate(drive.sensors):  # 1.8 s of sim time behind
        sim.publish(
            SENSORS, frame.model_copy(update={"tick": k, "sim_time_s": k * 0.05})
        )
    sim.publish(EVENTS, make_event(EventKind.ROUTE_ENDED, 1.75))
    assert poll_until(lambda: recorder.bridge.stats.routes_ended == 1, WAIT_S)
    recorder.close()
    rec = read_recording(path)
    assert rec.counts["/map"] == 1 and recorder.bridge.timeline.segments == 1
    expected = [ORIGIN + round(k * 0.05 * NS_PER_S) for k in range(TICKS)]
    assert [t for topic, t, _ in rec.messages if topic == "/sensors/ego"] == expected
