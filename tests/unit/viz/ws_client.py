"""A minimal Foxglove WebSocket protocol client, as a viewer such as
Foxglove speaks it: read the advertised channels, subscribe, and collect
message data and time frames.

The protocol was published as ``foxglove.websocket.v1``; the Foxglove SDK
serves it under the subprotocol name ``foxglove.sdk.v1``. The client offers
both, as Foxglove does, and the server picks the one it speaks."""

from __future__ import annotations

import json
import struct
import time
from dataclasses import dataclass, field
from typing import Any

from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect

SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")
OP_MESSAGE_DATA = 0x01
OP_TIME = 0x02


@dataclass
class FoxgloveClient:
    """One connection; every call is bounded in time."""

    url: str
    ws: ClientConnection = field(init=False)
    server_info: dict[str, Any] = field(default_factory=dict)
    channels: dict[str, dict[str, Any]] = field(default_factory=dict)
    """topic -> advertised channel"""
    messages: list[tuple[str, int, bytes]] = field(default_factory=list)
    """(topic, log time ns, payload) of each message received."""
    times: list[int] = field(default_factory=list)
    _by_sub: dict[int, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self._connection = connect(
            self.url, subprotocols=list(SUBPROTOCOLS), open_timeout=10, max_size=None
        )
        self.ws = self._connection.__enter__()

    def close(self) -> None:
        self._connection.__exit__(None, None, None)

    def _read(self, timeout_s: float) -> bool:
        try:
            frame = self.ws.recv(timeout=timeout_s)
        except TimeoutError:
            return False
        except ConnectionClosed:
            raise
        if isinstance(frame, str):
            op = json.loads(frame)
            if op["op"] == "serverInfo":
                self.server_info = op
            elif op["op"] == "advertise":
                for channel in op["channels"]:
                    self.channels[channel["topic"]] = channel
            elif op["op"] == "unadvertise":
                gone = set(op["channelIds"])
                self.channels = {
                    t: c for t, c in self.channels.items() if c["id"] not in gone
                }
        elif frame[0] == OP_MESSAGE_DATA:
            sub, ts = struct.unpack_from("<IQ", frame, 1)
            self.messages.append((self._by_sub[sub], ts, bytes(frame[13:])))
        elif frame[0] == OP_TIME:
            self.times.append(struct.unpack_from("<Q", frame, 1)[0])
        return True

    def wait(self, predicate: Any, timeout_s: float = 20.0) -> bool:
        """Read frames until ``predicate(self)`` holds; False on timeout."""
        deadline = time.monotonic() + timeout_s
        while not predicate(self):
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return False
            self._read(min(remaining, 0.5))
        return True

    def subscribe(self, *topics: str) -> None:
        subs = []
        for topic in topics:
            sub = len(self._by_sub) + 1
            self._by_sub[sub] = topic
            subs.append({"id": sub, "channelId": self.channels[topic]["id"]})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def received(self, topic: str) -> list[tuple[int, bytes]]:
        return [(ts, data) for t, ts, data in self.messages if t == topic]
