"""Serve one run of the stack live on the Foxglove WebSocket protocol.

:class:`Viewer` starts a Foxglove SDK WebSocket server (protocol
``foxglove.websocket.v1``) and a :class:`~services.viz.bridge.Bridge` on
its own context: every channel of a recording, live. A client that
subscribes to the map, route or signal channels gets their latest scene at
once (a live protocol has no latched messages), and the server broadcasts
the sim clock, so Foxglove's time follows the simulation.
"""

from __future__ import annotations

from typing import Any

import foxglove
from foxglove.websocket import Capability

from services.common.bus import Bus
from services.viz.bridge import Bridge, BridgeSink

__all__ = ["STATIC_TOPICS", "Viewer"]

STATIC_TOPICS = frozenset({"/map", "/map/route", "/world/signals"})
"""Channels sent only when they change; sent again to a new subscriber."""


class _Listener:
    """Foxglove server callbacks (SDK thread: only flag work for the bridge)."""

    def __init__(self) -> None:
        self.bridge: Bridge | None = None
        self.subscriptions = 0

    def on_subscribe(self, client: Any, channel: Any) -> None:
        self.subscriptions += 1
        if self.bridge is not None and channel.topic in STATIC_TOPICS:
            self.bridge.republish_static()

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        return None


class Viewer(BridgeSink):
    """A live Foxglove view of ``bus``'s run on ``ws://host:port``.

    ``port=0`` picks a free port (read it from :attr:`port`).
    """

    def __init__(
        self,
        bus: Bus,
        *,
        host: str = "127.0.0.1",
        port: int = 8765,
        sensors: bool = True,
        origin_ns: int | None = None,
    ) -> None:
        self.context = foxglove.Context()
        self._listener = _Listener()
        self.server = foxglove.start_server(
            name=f"lead {bus.run}",
            host=host,
            port=port,
            capabilities=[Capability.Time],
            server_listener=self._listener,
            context=self.context,
        )
        self.host = host
        try:
            self.bridge = Bridge(
                bus,
                self.context,
                sensors=sensors,
                origin_ns=origin_ns,
                on_time=self.server.broadcast_time,
            )
        except Exception:
            self.server.stop()
            raise
        self._listener.bridge = self.bridge

    @property
    def port(self) -> int:
        return self.server.port

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def _close_sink(self) -> None:
        self.server.stop()
