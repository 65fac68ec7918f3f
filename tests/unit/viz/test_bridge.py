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
