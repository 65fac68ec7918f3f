"""``lead view`` on a real stack: a Foxglove WebSocket client connects, sees
the channels advertised, subscribes, and live messages of the run arrive."""

from __future__ import annotations

import base64
import itertools
import signal
from collections.abc import Iterator
from pathlib import Path

import pytest
from mcap.records import Schema
from mcap_protobuf.decoder import DecoderFactory

from schemas import AdminOp
from services.common.bus import Bus
from services.common.procs import ProcessGroup
from services.viz.bridge import CHANNELS
from tests.conftest import free_port
from tests.integration.test_record import expert_world, start_route
from tests.integration.test_sim_service import admin
from tests.unit.viz.ws_client import FoxgloveClient

pytestmark = pytest.mark.zenoh

_runs = itertools.count()


@pytest.fixture
def world(router_endpoint: str) -> Iterator[tuple[str, Bus]]:
    run = f"view{next(_runs)}"
    with expert_world(router_endpoint, run) as eval_bus:
        yield run, eval_bus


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
            start_route(eval_bus)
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
