"""An in-memory :class:`Bus` for unit tests.

Several :class:`FakeBus` objects attached to one :class:`FakeNetwork`
behave like peers on one router: payloads are really encoded and decoded
(so malformed data is handled exactly as on Zenoh), queries go through
the same :class:`~services.common.bus.Server` pool, and liveliness tokens
appear and vanish. Publishing delivers synchronously on the publisher's
thread, which keeps unit tests deterministic.
"""

from __future__ import annotations

import threading
from typing import Any

from schemas.topics import Topic
from services.common.bus import (
    TRANSPORT_TIMEOUT,
    Bus,
    LivenessWatch,
    PendingReply,
    Publisher,
    Server,
    Subscription,
    Token,
)

__all__ = ["FakeBus", "FakeNetwork"]


def _matches(pattern: str, key: str) -> bool:
    """Key-expression match supporting single-chunk ``*`` (all the stack uses)."""
    want = pattern.split("/")
    got = key.split("/")
    return len(want) == len(got) and all(
        w == "*" or w == g for w, g in zip(want, got, strict=True)
    )


class FakeNetwork:
    """The shared medium of a set of :class:`FakeBus` sessions."""

    def __init__(self) -> None:
        self._lock = threading.RLock()
        self._subs: list[Subscription[Any]] = []
        self._servers: dict[str, Server[Any, Any]] = {}
        self._tokens: dict[str, int] = {}
        self._watches: list[tuple[str, LivenessWatch]] = []
        self.published: list[tuple[str, bytes]] = []
        """Every payload put on the network, in order (for assertions)."""

    def put(self, key: str, payload: bytes, source: str = "fake") -> None:
        """Deliver ``payload`` to every subscription on ``key``; raw bytes allowed."""
        with self._lock:
            self.published.append((key, payload))
            subs = [s for s in self._subs if _matches(s.key, key)]
        for sub in subs:
            sub.feed(payload, source or key)

    def add_sub(self, sub: Subscription[Any]) -> None:
        with self._lock:
            self._subs.append(sub)

    def remove_sub(self, sub: Subscription[Any]) -> None:
        with self._lock:
            if sub in self._subs:
                self._subs.remove(sub)

    def has_subscribers(self, key: str) -> bool:
        with self._lock:
            return any(_matches(s.key, key) for s in self._subs)

    def add_server(self, server: Server[Any, Any]) -> None:
        with self._lock:
            self._servers[server.key] = server

    def remove_server(self, server: Server[Any, Any]) -> None:
        with self._lock:
            if self._servers.get(server.key) is server:
                del self._servers[server.key]

    def server(self, key: str) -> Server[Any, Any] | None:
        with self._lock:
            return self._servers.get(key)

    def token(self, key: str, alive: bool) -> None:
        with self._lock:
            count = self._tokens.get(key, 0) + (1 if alive else -1)
            changed = (count > 0) != (self._tokens.get(key, 0) > 0)
            if count > 0:
                self._tokens[key] = count
            else:
                self._tokens.pop(key, None)
            watches = [w for p, w in self._watches if _matches(p, key)]
        if changed:
            for watch in watches:
                watch.feed(key, alive)

    def add_watch(self, key_expr: str, watch: LivenessWatch) -> None:
        with self._lock:
            self._watches.append((key_expr, watch))
            present = [k for k in self._tokens if _matches(key_expr, k)]
        for key in present:
            watch.feed(key, True)

    def remove_watch(self, watch: LivenessWatch) -> None:
        with self._lock:
            self._watches = [(p, w) for p, w in self._watches if w is not watch]


class _FakeQuery:
    """A query in flight: finishes the caller's PendingReply exactly once."""

    def __init__(self, payload: bytes, pending: PendingReply[Any]) -> None:
        self._payload = payload
        self._pending = pending
        self._lock = threading.Lock()
        self._finished = False
        self._timer = threading.Timer(pending.timeout_s, self._expire)
        self._timer.daemon = True
        self._timer.start()

    @property
    def payload(self) -> bytes | None:
        return self._payload

    def _expire(self) -> None:
        with self._lock:
            if self._finished:
                return
            self._finished = True
        self._pending.on_err(TRANSPORT_TIMEOUT)
        self._pending.on_done()

    def reply(self, payload: bytes) -> None:
        with self._lock:
            if not self._finished:
                self._pending.on_ok(payload)

    def reply_err(self, payload: bytes) -> None:
        with self._lock:
            if not self._finished:
                self._pending.on_err(payload)

    def finish(self) -> None:
        with self._lock:
            if self._finished:
                return
            self._finished = True
        self._timer.cancel()
        self._pending.on_done()


class _FakePublisher(Publisher[Any]):
    def __init__(self, network: FakeNetwork, topic: Topic[Any, Any], key: str) -> None:
        super().__init__(topic, key)
        self._network = network

    def _send(self, payload: bytes) -> None:
        self._network.put(self.key, payload, source=self.key)

    def has_subscribers(self) -> bool:
        return self._network.has_subscribers(self.key)


class _Handle:
    """Undeclares one fake entity."""

    def __init__(self, undo: Any) -> None:
        self._undo = undo
        self._done = False

    def undeclare(self) -> None:
        if not self._done:
            self._done = True
            self._undo()


class _FakeToken(Token):
    def __init__(self, network: FakeNetwork, key: str) -> None:
        self._network = network
        self._key = key
        self._closed = False
        network.token(key, True)

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._network.token(self._key, False)


class FakeBus(Bus):
    """A :class:`Bus` whose network is a :class:`FakeNetwork` in this process."""

    def __init__(
        self, network: FakeNetwork | None = None, *, run: str = "default"
    ) -> None:
        super().__init__(run)
        self.network = network if network is not None else FakeNetwork()

    def _declare_publisher(self, topic: Topic[Any, Any], key: str) -> Publisher[Any]:
        return _FakePublisher(self.network, topic, key)

    def _declare_subscriber(self, sub: Subscription[Any]) -> Any:
        self.network.add_sub(sub)
        return _Handle(lambda: self.network.remove_sub(sub))

    def _declare_queryable(self, server: Server[Any, Any]) -> Any:
        self.network.add_server(server)
        return _Handle(lambda: self.network.remove_server(server))

    def _send_query(
        self,
        topic: Topic[Any, Any],
        key: str,
        payload: bytes,
        pending: PendingReply[Any],
    ) -> None:
        server = self.network.server(key)
        if server is None:
            pending.on_done()  # nobody matched: zero replies, like Zenoh
            return
        server.feed(_FakeQuery(payload, pending))

    def _has_server(self, key: str) -> bool:
        return self.network.server(key) is not None

    def _declare_token(self, key: str) -> Token:
        return _FakeToken(self.network, key)

    def _declare_watch(self, watch: LivenessWatch, key_expr: str) -> Any:
        self.network.add_watch(key_expr, watch)
        return _Handle(lambda: self.network.remove_watch(watch))

    def _close_session(self) -> None:
        pass
