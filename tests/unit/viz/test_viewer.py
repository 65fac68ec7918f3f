"""The live view over the Foxglove WebSocket protocol, fed by an in-memory bus."""

from __future__ import annotations

import base64

import pytest
from mcap.records import Schema
from mcap_protobuf.decoder import DecoderFactory

from schemas.topics import SENSORS, TRUTH
from services.common.bus import poll_until
from services.common.fake_bus import FakeBus, FakeNetwork
from services.viz.bridge import CHANNELS
from services.viz.clock import NS_PER_S
from services.viz.viewer import Viewer
from tests.unit.viz.test_recorder import MAP, RUN, play
from tests.unit.viz.ws_client import SUBPROTOCOLS, FoxgloveClient

ORIGIN = 1_700_000_000 * NS_PER_S


def decoder_for(channel: dict):
    schema = Schema(
        id=channel["id"],
        name=channel["schemaName"],
        encoding=channel["schemaEncoding"],
        data=base64.b64decode(channel["schema"]),
    )
    return DecoderFactory().decoder_for(channel["encoding"], schema)


@pytest.fixture
def stack(drive):
    net = FakeNetwork()
    sim = FakeBus(net, run=RUN)
    sim.serve(MAP, lambda request: drive.map)
    viewer = Viewer(FakeBus(net, run=RUN), port=0, origin_ns=ORIGIN)
    client = FoxgloveClient(viewer.url)
    try:
        yield net, sim, viewer, client
    finally:
        client.close()
        viewer.close()
        sim.close()


def test_a_client_sees_every_channel_advertised_then_live_messages(stack, drive):
    _, sim, viewer, client = stack
    assert client.ws.subprotocol in SUBPROTOCOLS
    assert client.wait(lambda c: set(c.channels) == set(CHANNELS))
    assert "time" in client.server_info["capabilities"]
    assert client.channels["/world/actors"]["schemaName"] == "foxglove.SceneUpdate"
    assert client.channels["/arbiter/state"]["encoding"] == "json"
    client.subscribe("/world/actors", "/tf", "/arbiter/state")
    assert poll_until(lambda: viewer.bridge.watched("/tf"), 5.0)
    play(sim, drive)
    ticks = len(drive.truths)
    assert client.wait(
        lambda c: (
            len(c.received("/world/actors")) == ticks
            and len(c.received("/arbiter/state")) == ticks
        )
    )
    ts, payload = client.received("/world/actors")[-1]
    assert ts == ORIGIN + round(drive.truths[-1].sim_time_s * NS_PER_S)
    update = decoder_for(client.channels["/world/actors"])(payload)
    assert len(update.entities) == len(drive.truths[-1].actor_ids) + 1
    assert client.times and client.times[-1] == ts  # the server clock is sim time
    assert not client.received("/sensors/lidar_bev")  # not subscribed: not sent


def test_nothing_is_converted_for_channels_nobody_watches(stack, drive):
    net, sim, viewer, _ = stack
    play(sim, drive)
    assert poll_until(lambda: viewer.bridge.stats.routes_ended == 1, 10.0)
    assert poll_until(lambda: viewer.bridge.stats.maps == 1, 10.0)
    assert sum(viewer.bridge.stats.logged.values()) == 0
    assert net.has_subscribers(SENSORS.key(RUN)) and net.has_subscribers(TRUTH.key(RUN))


def test_a_late_subscriber_gets_the_map_at_once(stack, drive):
    _, sim, viewer, client = stack
    play(sim, drive)
    assert poll_until(lambda: viewer.bridge.stats.maps == 1, 10.0)
    assert client.wait(lambda c: "/map" in c.channels)
    client.subscribe("/map", "/map/route")
    assert client.wait(
        lambda c: c.received("/map") and c.received("/map/route"), timeout_s=10.0
    )
    update = decoder_for(client.channels["/map"])(client.received("/map")[0][1])
    assert "map/lanes" in {e.id for e in update.entities}
