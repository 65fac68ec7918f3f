"""Shared fixtures: free loopback ports, a Zenoh router, pairs of buses."""

from __future__ import annotations

import os
import socket
from collections.abc import Iterator

import pytest
from hypothesis import settings

from services.common.bus import Bus
from services.common.fake_bus import FakeBus, FakeNetwork

# property tests explore the same examples on every run: a red CI is reproducible
settings.register_profile("lead", derandomize=True, deadline=None)
settings.load_profile("lead")


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@pytest.fixture(autouse=True)
def _clean_environ(monkeypatch: pytest.MonkeyPatch) -> None:
    """Tests never see a developer's API keys or zenoh settings."""
    for name in list(os.environ):
        if name.startswith(("OPENAI_", "LEAD_", "ZENOH_")):
            monkeypatch.delenv(name, raising=False)


@pytest.fixture
def router_endpoint() -> Iterator[str]:
    """An in-process Zenoh router on a free loopback port."""
    from services.common.zenoh_bus import open_session
    from services.common.zenoh_settings import ZenohSettings

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = open_session(ZenohSettings(mode="router", listen=[endpoint]))
    try:
        yield endpoint
    finally:
        session.close()


def zenoh_peer(endpoint: str, run: str = "test") -> Bus:
    from services.common.zenoh_bus import ZenohBus
    from services.common.zenoh_settings import ZenohSettings

    return ZenohBus(ZenohSettings(mode="peer", connect=[endpoint]), run=run)


@pytest.fixture(params=["fake", pytest.param("zenoh", marks=pytest.mark.zenoh)])
def bus_pair(request: pytest.FixtureRequest) -> Iterator[tuple[Bus, Bus]]:
    """Two sessions that see each other: in memory, or real Zenoh peers."""
    if request.param == "fake":
        network = FakeNetwork()
        a: Bus = FakeBus(network, run="test")
        b: Bus = FakeBus(network, run="test")
    else:
        endpoint = request.getfixturevalue("router_endpoint")
        a, b = zenoh_peer(endpoint), zenoh_peer(endpoint)
    try:
        yield a, b
    finally:
        a.close()
        b.close()
