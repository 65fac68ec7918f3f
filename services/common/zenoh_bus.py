"""The :class:`Bus` over a real Zenoh session (eclipse-zenoh 1.x).

Open it in ``main`` after any fork and close it in ``main``'s ``finally``
(``research/zenoh.md`` §1.10). Every subscriber and queryable uses an
indirect callback that only decodes and enqueues; replies are sent from
the server's pool threads and every query is dropped explicitly, because
a query's final message leaves only when the Query object is released.
"""

from __future__ import annotations

import json
import threading
from typing import Any

import zenoh

from schemas.topics import Congestion, Priority, Topic
from services.common.bus import (
    Bus,
    LivenessWatch,
    PendingReply,
    Publisher,
    Server,
    Subscription,
    Token,
)
from services.common.errors import BusError
from services.common.log import get_logger
from services.common.zenoh_settings import ZenohSettings

__all__ = ["ZenohBus", "open_session", "zenoh_config"]

_log = get_logger(__name__)

ENCODING = zenoh.Encoding("application/msgpack")
"""Encoding stamped on every payload."""

_CONGESTION = {
    Congestion.DROP: zenoh.CongestionControl.DROP,
    Congestion.BLOCK: zenoh.CongestionControl.BLOCK,
}
_PRIORITY = {
    Priority.REAL_TIME: zenoh.Priority.REAL_TIME,
    Priority.INTERACTIVE_HIGH: zenoh.Priority.INTERACTIVE_HIGH,
    Priority.INTERACTIVE_LOW: zenoh.Priority.INTERACTIVE_LOW,
    Priority.DATA_HIGH: zenoh.Priority.DATA_HIGH,
    Priority.DATA: zenoh.Priority.DATA,
    Priority.DATA_LOW: zenoh.Priority.DATA_LOW,
    Priority.BACKGROUND: zenoh.Priority.BACKGROUND,
}

_log_init = threading.Lock()
_log_ready = False


def _init_zenoh_logging() -> None:
    global _log_ready
    with _log_init:
        if not _log_ready:
            zenoh.init_log_from_env_or("error")
            _log_ready = True


def zenoh_config(settings: ZenohSettings) -> zenoh.Config:
    """Build a ``zenoh.Config``: the json5 file, then our overrides."""
    try:
        config = (
            zenoh.Config.from_file(str(settings.config_file))
            if settings.config_file is not None
            else zenoh.Config()
        )
    except Exception as exc:  # zenoh raises ZError for unreadable files
        raise BusError(f"zenoh config {settings.config_file}: {exc}") from exc
    file_values: dict[str, object] = {}
    for path in ("mode", "connect/endpoints", "listen/endpoints"):
        try:
            file_values[path] = json.loads(config.get_json(path))
        except Exception:
            file_values[path] = None
    for path, value in settings.overrides(file_values).items():
        config.insert_json5(path, value)
    return config


def open_session(settings: ZenohSettings) -> zenoh.Session:
    """Open a session, translating zenoh errors into :class:`BusError`."""
    _init_zenoh_logging()
    config = zenoh_config(settings)
    try:
        return zenoh.open(config)
    except Exception as exc:
        endpoints = config.get_json("connect/endpoints")
        raise BusError(
            f"cannot open zenoh session (connect {endpoints}): {exc}"
        ) from exc


class _ZenohPublisher(Publisher[Any]):
    def __init__(
        self, session: zenoh.Session, topic: Topic[Any, Any], key: str
    ) -> None:
        super().__init__(topic, key)
        self._pub = session.declare_publisher(
            key,
            encoding=ENCODING,
            congestion_control=_CONGESTION[topic.qos.congestion],
            priority=_PRIORITY[topic.qos.priority],
            express=topic.qos.express,
        )

    def _send(self, payload: bytes) -> None:
        self._pub.put(payload)

    def has_subscribers(self) -> bool:
        return bool(self._pub.matching_status.matching)

    def close(self) -> None:
        self._pub.undeclare()


class _ZenohQuery:
    """Adapts a ``zenoh.Query`` to the :class:`RawQuery` protocol."""

    __slots__ = ("_finished", "_query")

    def __init__(self, query: zenoh.Query) -> None:
        self._query = query
        self._finished = False

    @property
    def payload(self) -> bytes | None:
        payload = self._query.payload
        return None if payload is None else payload.to_bytes()

    def reply(self, payload: bytes) -> None:
        self._query.reply(self._query.key_expr, payload, encoding=ENCODING)

    def reply_err(self, payload: bytes) -> None:
        self._query.reply_err(payload, encoding=ENCODING)

    def finish(self) -> None:
        if not self._finished:
            self._finished = True
            self._query.drop()


class _ZenohToken(Token):
    def __init__(self, token: Any) -> None:
        self._token = token
        self._closed = False

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._token.undeclare()


class ZenohBus(Bus):
    """A :class:`Bus` on one Zenoh session."""

    def __init__(
        self,
        settings: ZenohSettings | None = None,
        *,
        run: str = "default",
        session: zenoh.Session | None = None,
    ) -> None:
        super().__init__(run)
        self.settings = settings or ZenohSettings()
        self._session = session if session is not None else open_session(self.settings)
        self._queriers: dict[str, Any] = {}

    @property
    def session(self) -> zenoh.Session:
        """The underlying session (for tools and tests; services use the Bus)."""
        return self._session

    def _declare_publisher(self, topic: Topic[Any, Any], key: str) -> Publisher[Any]:
        return _ZenohPublisher(self._session, topic, key)

    def _declare_subscriber(self, sub: Subscription[Any]) -> Any:
        def on_sample(sample: zenoh.Sample) -> None:
            sub.feed(sample.payload.to_bytes(), str(sample.key_expr))

        return self._session.declare_subscriber(
            sub.key, zenoh.handlers.Callback(on_sample)
        )

    def _declare_queryable(self, server: Server[Any, Any]) -> Any:
        def on_query(query: zenoh.Query) -> None:
            server.feed(_ZenohQuery(query))

        return self._session.declare_queryable(
            server.key, zenoh.handlers.Callback(on_query), complete=True
        )

    def _send_query(
        self,
        topic: Topic[Any, Any],
        key: str,
        payload: bytes,
        pending: PendingReply[Any],
    ) -> None:
        def on_reply(reply: zenoh.Reply) -> None:
            ok = reply.ok
            if ok is not None:
                pending.on_ok(ok.payload.to_bytes())
            else:
                pending.on_err(reply.err.payload.to_bytes())

        try:
            self._session.get(
                key,
                zenoh.handlers.Callback(on_reply, pending.on_done),
                target=zenoh.QueryTarget.BEST_MATCHING,
                consolidation=zenoh.ConsolidationMode.NONE,
                timeout=pending.timeout_s,
                congestion_control=_CONGESTION[topic.qos.congestion],
                priority=_PRIORITY[topic.qos.priority],
                payload=payload,
                encoding=ENCODING,
            )
        except Exception as exc:
            pending.on_done()
            raise BusError(f"query to {key} could not be sent: {exc}") from exc

    def _has_server(self, key: str) -> bool:
        querier = self._queriers.get(key)
        if querier is None:
            querier = self._session.declare_querier(key)
            if self._queriers.setdefault(key, querier) is querier:
                self._track(querier, None)
            else:
                querier.undeclare()
                querier = self._queriers[key]
        return bool(querier.matching_status.matching)

    def _declare_token(self, key: str) -> Token:
        return _ZenohToken(self._session.liveliness().declare_token(key))

    def _declare_watch(self, watch: LivenessWatch, key_expr: str) -> Any:
        def on_sample(sample: zenoh.Sample) -> None:
            watch.feed(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

        return self._session.liveliness().declare_subscriber(
            key_expr, zenoh.handlers.Callback(on_sample), history=True
        )

    def _close_session(self) -> None:
        try:
            self._session.close()
        except Exception as exc:
            _log.warning("session close failed", error=str(exc))

    def connected_peers(self) -> int:
        """Number of routers and peers this session is linked to."""
        info = self._session.info
        return len(list(info.routers_zid())) + len(list(info.peers_zid()))


def describe(settings: ZenohSettings) -> str:
    """One line naming the session's mode and endpoints, for logs."""
    config = zenoh_config(settings)
    return json.dumps(
        {
            "mode": config.get_json("mode"),
            "connect": config.get_json("connect/endpoints"),
            "listen": config.get_json("listen/endpoints"),
        }
    )
