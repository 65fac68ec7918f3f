"""A bridge that falls behind drops old ticks, never events or decisions."""

from __future__ import annotations

import time

import foxglove

from schemas.sim import EventKind
from schemas.topics import DECISIONS, EVENTS, MAP, TRUTH
from services.common.bus import poll_until
from services.common.fake_bus import FakeBus, FakeNetwork
from services.viz import scene
from services.viz.bridge import Bridge
from tests.unit.viz.conftest import make_decision, make_event
from tests.unit.viz.mcap_read import read_recording


def test_a_slow_bridge_drops_ticks_but_keeps_events_and_decisions(
    drive, tmp_path, monkeypatch
):
    slow = scene.actor_scene

    def actor_scene(truth, ns):
        time.sleep(0.02)
        return slow(truth, ns)

    monkeypatch.setattr(scene, "actor_scene", actor_scene)
    net = FakeNetwork()
    sim = FakeBus(net, run="slow")
    sim.serve(MAP, lambda request: drive.map)
    context = foxglove.Context()
    writer = foxglove.open_mcap(tmp_path / "slow.mcap", context=context)
    bridge = Bridge(FakeBus(net, run="slow"), context, sensors=False, queue_depth=4)
    sim.publish(EVENTS, make_event(EventKind.ROUTE_STARTED, 0.0))
    for k in range(40):
        truth = drive.truths[k % len(drive.truths)]
        sim.publish(TRUTH, truth.model_copy(update={"tick": k, "sim_time_s": k * 0.05}))
        if k == 20:
            sim.publish(DECISIONS, make_decision(k, k * 0.05))
    sim.publish(EVENTS, make_event(EventKind.ROUTE_ENDED, 2.0))
    assert poll_until(lambda: bridge.stats.routes_ended == 1, 20.0)
    stats = bridge.close()
    writer.close()
    rec = read_recording(tmp_path / "slow.mcap")
    assert stats.dropped > 10
    assert stats.received["truth"] + stats.dropped == 40
    assert rec.counts["/world/actors"] == stats.received["truth"]
    assert rec.counts["/arbiter/decisions"] == 1
    assert rec.counts["/log"] == 3  # started, the decision, ended


def test_a_tick_the_world_sends_again_is_recorded_once(drive, tmp_path):
    """In lockstep the world sends a tick's frames again while the agent has
    not answered: the recording holds every tick once, in order."""
    net = FakeNetwork()
    sim = FakeBus(net, run="again")
    sim.serve(MAP, lambda request: drive.map)
    context = foxglove.Context()
    writer = foxglove.open_mcap(tmp_path / "again.mcap", context=context)
    bridge = Bridge(FakeBus(net, run="again"), context, sensors=False)
    sim.publish(EVENTS, make_event(EventKind.ROUTE_STARTED, 0.0))
    for k in (0, 1, 1, 1, 2, 3, 3, 4):
        truth = drive.truths[k % len(drive.truths)]
        sim.publish(TRUTH, truth.model_copy(update={"tick": k, "sim_time_s": k * 0.05}))
    sim.publish(EVENTS, make_event(EventKind.ROUTE_ENDED, 0.25))
    assert poll_until(lambda: bridge.stats.routes_ended == 1, 20.0)
    stats = bridge.close()
    writer.close()
    rec = read_recording(tmp_path / "again.mcap")
    assert stats.resent["truth"] == 3
    assert rec.counts["/tf"] == rec.counts["/world/actors"] == 5
    stamps = [ns for topic, ns, _ in rec.messages if topic == "/world/actors"]
    assert stamps == sorted(set(stamps))
