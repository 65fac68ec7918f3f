"""``lead view`` on a real stack: a Foxglove WebSocket client connects, sees
the channels advertised, subscribes, and live messages of the run arrive."""

from __future__ import annotations

import base64
import itertools
import signal
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest
from mcap.records import Schema
from mcap_protobuf.decoder import DecoderFactory

from schemas import AdminOp
from services.common.procs import ProcessGroup
from services.sim.config import SimConfig
from services.sim.expert_main import ExpertAgent
from services.sim.service import SimService
from services.viz.bridge import CHANNELS
from tests.conftest import free_port, zenoh_peer
from tests.integration.test_record import ROUTE
from tests.integration.test_sim_service import admin
from tests.unit.viz.ws_client import FoxgloveClient

pytestmark = pytest.mark.zenoh

_runs = itertools.count()


@pytest.fixture
def world(router_endpoint: str) -> Iterator[tuple[str, object]]:
    run = f"view{next(_runs)}"
    sim_bus, agent_bus, eval_bus = (zenoh_peer(router_endpoint, run) for _ in range(3))
    service = SimService(sim_bus, SimConfig(agent_wait_s=10.0))
    agent = ExpertAgent(agent_bus)
    stop = threading.Event()
    thread = threading.Thread(
        target=lambda: [agent.step(0.1) for _ in iter(stop.is_set, True)], daemon=True
    )
    thread.start()
    try:
        yield run, eval_bus
    finally:
        stop.set()
        thread.join(5.0)
        service.close()
        for bus in (sim_bus, agent_bus, eval_bus):
            bus.close()


def test_a_foxglove_client_sees_the_channels_then_live_messages(
    world, router_endpoint: str, tmp_path: Path
) -> None:
    run, eval_bus = world
    port = free_port()
    with ProcessGroup(tmp_path / "logs") as group:
        view = group.start_lead(
            "view", "view", "--port", str(port), "--run", run,
            "--connect", router_endpoint,
        )  # fmt: skip
        group.wait_ready(view, f"view ready ws://127.0.0.1:{port}")
        client = FoxgloveClient(f"ws://127.0.0.1:{port}")
        try:
            assert client.wait(lambda c: set(c.channels) == set(CHANNELS))
            for topic, schema in CHANNELS.items():
                assert client.channels[topic]["schemaName"] == schema
            client.subscribe("/world/actors", "/tf", "/log", "/map", "/sensors/cameras")
            assert admin(eval_bus, AdminOp.LOAD_ROUTE, route=ROUTE, seed=2).ok
            assert admin(eval_bus, AdminOp.START).ok
            assert client.wait(
                lambda c: (
                    len(c.received("/world/actors")) >= 20
                    and c.received("/map")
                    and c.received("/log")
                    and c.received("/sensors/cameras")
                ),
                timeout_s=60.0,
            )
            admin(eval_bus, AdminOp.STOP)
        finally:
            client.close()
        channel = client.channels["/world/actors"]
        decode = DecoderFactory().decoder_for(
            "protobuf",
            Schema(
                id=1,
                name=channel["schemaName"],
                encoding=channel["schemaEncoding"],
                data=base64.b64decode(channel["schema"]),
            ),
        )
        scene = decode(client.received("/world/actors")[-1][1])
        assert "ego" in {e.id for e in scene.entities}
        assert len(scene.entities) > 5  # the ego and its traffic
        stamps = [ts for ts, _ in client.received("/tf")]
        assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)
        assert client.times, "the server clock follows the simulation"
        view.proc.send_signal(signal.SIGTERM)
        assert view.proc.wait(timeout=30.0) == 0


def test_a_busy_port_is_a_clear_error(router_endpoint: str, tmp_path: Path) -> None:
    import socket

    with socket.socket() as sock, ProcessGroup(tmp_path / "logs") as group:
        sock.bind(("127.0.0.1", 0))
        sock.listen()
        port = sock.getsockname()[1]
        view = group.start_lead(
            "view", "view", "--port", str(port), "--connect", router_endpoint
        )
        assert view.proc.wait(timeout=60.0) == 2
        assert f"127.0.0.1:{port}" in view.log_path.read_text()
