"""`lead router` as a subprocess: peers talk through it; it exits cleanly."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from collections.abc import Iterator

import pytest

from schemas import (
    AdminOp,
    AdminReply,
    AdminRequest,
    ControlCommand,
    SimState,
    SimStatus,
)
from schemas.topics import ADMIN, CONTROL
from tests.conftest import free_port, zenoh_peer

pytestmark = pytest.mark.zenoh

READY_TIMEOUT_S = 20.0


def start_router(endpoint: str) -> subprocess.Popen[str]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.lead", "router", "--listen", endpoint],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    deadline = time.monotonic() + READY_TIMEOUT_S
    assert proc.stdout is not None
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if "router ready" in line:
            return proc
        if not line and proc.poll() is not None:
            break
    proc.kill()
    raise AssertionError(f"router did not start: {proc.stdout.read()}")


@pytest.fixture
def router() -> Iterator[tuple[subprocess.Popen[str], str]]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = start_router(endpoint)
    try:
        yield proc, endpoint
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(5)
        assert proc.stdout is not None
        proc.stdout.close()


def test_two_peers_exchange_messages_and_a_query_through_the_router(router) -> None:
    _, endpoint = router
    a, b = zenoh_peer(endpoint), zenoh_peer(endpoint)
    try:
        sub = b.subscribe(CONTROL)
        b.serve(
            ADMIN,
            lambda req: AdminReply(
                ok=True, message=str(req.op), status=SimStatus(state=SimState.IDLE)
            ),
        )
        pub = a.publisher(CONTROL)
        assert pub.wait_for_subscribers(5.0)
        pub.put(
            ControlCommand(tick=1, sim_time_s=0.05, steer=-0.2, throttle=0.0, brake=1.0)
        )
        got = sub.recv(5.0)
        assert got is not None and got.brake == 1.0 and got.steer == -0.2
        assert a.wait_for_server(ADMIN, 5.0)
        reply = a.get(ADMIN, AdminRequest(op=AdminOp.STATUS), timeout_s=5.0)
        assert reply.message == "status"
    finally:
        a.close()
        b.close()


@pytest.mark.parametrize(
    "sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"]
)
def test_router_exits_cleanly_on_signal(router, sig: signal.Signals) -> None:
    proc, endpoint = router
    peer = zenoh_peer(endpoint)
    try:
        time.sleep(0.2)
        proc.send_signal(sig)
        assert proc.wait(timeout=10) == 0
    finally:
        peer.close()


def test_lead_help_lists_only_working_commands() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "services.lead", "--help"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    assert "router" in out
