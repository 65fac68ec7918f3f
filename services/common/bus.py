"""The transport seam: typed publish/subscribe, queries and liveliness.

Services receive a :class:`Bus` and never touch Zenoh or msgpack. Two
implementations exist: :class:`services.common.zenoh_bus.ZenohBus` (a real
session) and :class:`services.common.fake_bus.FakeBus` (in memory, for unit
tests); both run the machinery in this module, so they behave alike:

- a :class:`Subscription` decodes each payload on the transport's thread
  and queues only valid messages (latest-only or bounded FIFO, as the
  topic's QoS says); a malformed payload is logged at most once per second
  per key, counted, and dropped, never raised;
- a :class:`Server` answers queries from a bounded thread pool; every
  query gets a reply or an error reply, and is always released;
- a :class:`PendingReply` is an outstanding request; its ``result()``
  raises a :class:`~services.common.errors.QueryError` subclass instead of
  hanging.

Transport callbacks only decode and enqueue; work happens in the caller's
loop or the server pool (DESIGN §3).
"""

from __future__ import annotations

import abc
import collections
import concurrent.futures
import itertools
import queue
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any, Generic, Protocol, TypeVar

from schemas.base import Message
from schemas.codec import DecodeError, decode, encode
from schemas.errors import FailureKind, QueryFailure
from schemas.topics import Delivery, Pattern, Topic
from services.common.errors import (
    BadReply,
    BusError,
    NoReply,
    QueryRejected,
    QueryTimeout,
)
from services.common.log import RateLimiter, get_logger

__all__ = [
    "Bus",
    "Counters",
    "LivenessWatch",
    "PendingReply",
    "Publisher",
    "RawQuery",
    "Server",
    "Subscription",
    "Token",
    "poll_until",
]

M = TypeVar("M", bound=Message)
R = TypeVar("R", bound=Message)

_log = get_logger(__name__)

TRANSPORT_TIMEOUT = b"Timeout"
"""Error payload Zenoh itself sends when a query's timeout expires."""

RESULT_GRACE_S = 1.0
"""Extra wall time ``PendingReply.result`` waits past the query timeout
before declaring a timeout itself, in case the transport never finishes."""


def poll_until(
    predicate: Callable[[], bool], timeout_s: float, interval_s: float = 0.01
) -> bool:
    """Poll ``predicate`` until it holds (True) or ``timeout_s`` passes (False)."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() >= deadline:
            return False
        time.sleep(interval_s)
    return True


class Counters:
    """Thread-safe named counters (``malformed/<key>``, ``overflow/<key>`` ...)."""

    def __init__(self) -> None:
        self._values: collections.Counter[str] = collections.Counter()
        self._lock = threading.Lock()

    def inc(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._values[name] += n

    def get(self, name: str) -> int:
        with self._lock:
            return self._values[name]

    def total(self, prefix: str) -> int:
        """Sum of every counter whose name starts with ``prefix``."""
        with self._lock:
            return sum(v for k, v in self._values.items() if k.startswith(prefix))

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self._values)


def _expect(topic: Topic[Any, Any], pattern: Pattern) -> None:
    if topic.pattern is not pattern:
        raise BusError(f"topic {topic.name} is {topic.pattern}, not {pattern}")


class Publisher(abc.ABC, Generic[M]):
    """Puts messages of one topic on one key."""

    def __init__(self, topic: Topic[M, Any], key: str) -> None:
        _expect(topic, Pattern.PUBSUB)
        self.topic = topic
        self.key = key

    def put(self, message: M) -> None:
        """Encode and send ``message`` (must be the topic's model)."""
        if type(message) is not self.topic.model:
            raise TypeError(
                f"{self.topic.name} carries {self.topic.model.__name__}, "
                f"not {type(message).__name__}"
            )
        self._send(encode(message))

    @abc.abstractmethod
    def _send(self, payload: bytes) -> None: ...

    @abc.abstractmethod
    def has_subscribers(self) -> bool:
        """Whether any subscriber currently matches this key."""

    def wait_for_subscribers(self, timeout_s: float) -> bool:
        """Wait (bounded) until a subscriber matches; False on timeout."""
        return poll_until(self.has_subscribers, timeout_s)

    def close(self) -> None:
        """Undeclare; further puts are an error of the caller."""


class Subscription(Generic[M]):
    """Decoded messages of one key, queued by the topic's delivery policy.

    ``on_message`` (optional) runs on the transport thread right after a
    message is queued; it must be quick and must not block or call the bus.
    """

    def __init__(
        self,
        topic: Topic[M, Any],
        key: str,
        counters: Counters,
        on_message: Callable[[M], None] | None = None,
    ) -> None:
        _expect(topic, Pattern.PUBSUB)
        assert topic.model is not None
        self.topic = topic
        self.key = key
        self._model: type[M] = topic.model
        depth = 1 if topic.qos.delivery is Delivery.LATEST else topic.qos.depth
        self._queue: collections.deque[M] = collections.deque(maxlen=depth)
        self._cond = threading.Condition()
        self._counters = counters
        self._on_message = on_message
        self._limiter = RateLimiter(1.0)
        self.received = 0
        self.malformed = 0
        self.overflowed = 0
        self.last: M | None = None
        """The newest valid message ever received (not consumed by reads)."""
        self._closed = False

    def feed(self, payload: bytes, source: str) -> None:
        """Transport entry point: decode, then queue or count and drop."""
        try:
            message = decode(payload, self._model)
        except DecodeError as exc:
            self.malformed += 1
            self._counters.inc(f"malformed/{self.key}")
            allowed, held = self._limiter.allow(source)
            if allowed:
                _log.warning(
                    "malformed payload dropped",
                    key=self.key,
                    source=source,
                    reason=exc.reason,
                    suppressed=held,
                    total=self.malformed,
                )
            return
        with self._cond:
            if self._closed:
                return
            if len(self._queue) == self._queue.maxlen and (
                self.topic.qos.delivery is Delivery.FIFO
            ):
                self.overflowed += 1
                self._counters.inc(f"overflow/{self.key}")
            self._queue.append(message)
            self.received += 1
            self.last = message
            self._cond.notify_all()
        if self._on_message is not None:
            try:
                self._on_message(message)
            except Exception:
                self._counters.inc(f"callback_error/{self.key}")
                _log.exception("subscription callback raised", key=self.key)

    def recv(self, timeout_s: float | None = None) -> M | None:
        """The next queued message, waiting up to ``timeout_s`` (None: forever)."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        with self._cond:
            while not self._queue:
                if self._closed:
                    return None
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    return None
                self._cond.wait(remaining)
            return self._queue.popleft()

    def try_recv(self) -> M | None:
        """The next queued message, or None at once."""
        with self._cond:
            return self._queue.popleft() if self._queue else None

    def drain(self) -> list[M]:
        """Every queued message, oldest first."""
        with self._cond:
            items = list(self._queue)
            self._queue.clear()
            return items

    def latest(self) -> M | None:
        """The newest queued message (older queued ones are discarded)."""
        with self._cond:
            item = self._queue[-1] if self._queue else None
            self._queue.clear()
            return item

    def __iter__(self) -> Iterator[M]:
        while (item := self.recv()) is not None:
            yield item

    def close(self) -> None:
        """Stop queuing; wakes any waiting ``recv``."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()


class RawQuery(Protocol):
    """What a transport hands a :class:`Server` for one incoming query."""

    @property
    def payload(self) -> bytes | None: ...

    def reply(self, payload: bytes) -> None: ...

    def reply_err(self, payload: bytes) -> None: ...

    def finish(self) -> None:
        """Release the query (sends the final message to the caller)."""


def failure_payload(kind: FailureKind, reason: str) -> bytes:
    """Encoded :class:`QueryFailure` for ``reply_err``."""
    return encode(QueryFailure(kind=kind, reason=reason[:2000]))


class Server(Generic[M, R]):
    """Answers one queryable key from a bounded thread pool.

    The transport callback only enqueues (:meth:`feed`); a dispatcher thread
    admits up to ``workers + backlog`` queries at once and answers the rest
    with an ``overloaded`` error. A handler that raises, returns the wrong
    type, or gets a request that does not decode produces an error reply.
    Every query is released exactly once.
    """

    def __init__(
        self,
        topic: Topic[M, R],
        key: str,
        handler: Callable[[M], R],
        counters: Counters,
        *,
        workers: int = 1,
        backlog: int | None = None,
    ) -> None:
        _expect(topic, Pattern.QUERYABLE)
        assert topic.model is not None and topic.reply is not None
        if workers < 1:
            raise ValueError("a server needs at least one worker")
        self.topic = topic
        self.key = key
        self._handler = handler
        self._request_model: type[M] = topic.model
        self._reply_model: type[R] = topic.reply
        self._counters = counters
        self._capacity = workers + (topic.qos.depth if backlog is None else backlog)
        self._intake: queue.SimpleQueue[RawQuery | None] = queue.SimpleQueue()
        self._pool = concurrent.futures.ThreadPoolExecutor(
            max_workers=workers, thread_name_prefix=f"serve-{topic.name}"
        )
        self._inflight = 0
        self._sending = 0
        """Queries answered whose answer is still on its way out."""
        self._lock = threading.Lock()
        self._closed = False
        self.answered = 0
        self.failed = 0
        self._dispatcher = threading.Thread(
            target=self._dispatch, name=f"dispatch-{topic.name}", daemon=True
        )
        self._dispatcher.start()

    def feed(self, query: RawQuery) -> None:
        """Transport entry point; never blocks.

        Once closed, the dispatcher is gone: a late query is refused with
        ``shutting_down`` from a short-lived thread (not from the
        transport's own thread, which must not call the transport).
        """
        with self._lock:
            if not self._closed:
                self._intake.put(query)
                return
        threading.Thread(
            target=self._fail,
            args=(query, FailureKind.SHUTTING_DOWN, "server is shutting down"),
            name=f"refuse-{self.topic.name}",
            daemon=True,
        ).start()

    def _dispatch(self) -> None:
        while (query := self._intake.get()) is not None:
            with self._lock:
                closed = self._closed
                admitted = not closed and self._inflight < self._capacity
                if admitted:
                    self._inflight += 1
            if closed:
                self._fail(query, FailureKind.SHUTTING_DOWN, "server is shutting down")
            elif not admitted:
                self._counters.inc(f"overloaded/{self.key}")
                self._fail(query, FailureKind.OVERLOADED, "server backlog is full")
            else:
                self._pool.submit(self._handle, query)
        # drain what arrived after close
        while True:
            try:
                query = self._intake.get_nowait()
            except queue.Empty:
                break
            if query is not None:
                self._fail(query, FailureKind.SHUTTING_DOWN, "server is shutting down")

    def _fail(self, query: RawQuery, kind: FailureKind, reason: str) -> None:
        self.failed += 1
        try:
            query.reply_err(failure_payload(kind, reason))
        except Exception:
            _log.exception("reply_err failed", key=self.key)
        finally:
            query.finish()

    def _handle(self, query: RawQuery) -> None:
        """Answer one admitted query.

        Its slot is given back before the answer leaves, so a caller that
        asks again the moment it has its answer (one query in flight per
        worker, as the arbiter's client keeps them) finds the slot free
        instead of an ``overloaded`` refusal; :meth:`close` still waits
        until the answer is out.
        """
        released = False

        def release() -> None:
            nonlocal released
            if not released:
                released = True
                with self._lock:
                    self._inflight -= 1
                    self._sending += 1

        try:
            try:
                request = decode(query.payload or b"", self._request_model)
            except DecodeError as exc:
                self._counters.inc(f"bad_request/{self.key}")
                _log.warning("bad request", key=self.key, reason=exc.reason)
                release()
                self._fail(query, FailureKind.BAD_REQUEST, exc.reason)
                return
            try:
                reply = self._handler(request)
                if type(reply) is not self._reply_model:
                    raise TypeError(
                        f"handler returned {type(reply).__name__}, "
                        f"not {self._reply_model.__name__}"
                    )
                payload = encode(reply)
            except Exception as exc:
                self._counters.inc(f"handler_error/{self.key}")
                _log.exception("query handler raised", key=self.key)
                release()
                self._fail(
                    query, FailureKind.HANDLER_ERROR, f"{type(exc).__name__}: {exc}"
                )
                return
            release()
            try:
                query.reply(payload)
                self.answered += 1
            finally:
                query.finish()
        finally:
            release()
            with self._lock:
                self._sending -= 1

    def close(self, timeout_s: float = 5.0) -> None:
        """Refuse new queries and wait (bounded) for the admitted ones."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            # under the lock: every query fed before this is queued before
            # the sentinel, every later one takes feed's refusal path
            self._intake.put(None)
        self._dispatcher.join(timeout=timeout_s)
        self._pool.shutdown(wait=False)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                if self._inflight == 0 and self._sending == 0:
                    return
            time.sleep(0.01)
        _log.warning("server closed with handlers still running", key=self.key)


class PendingReply(Generic[R]):
    """An outstanding request. The transport calls ``on_ok``/``on_err``/``on_done``.

    The first reply wins; later replies (a duplicate answer) are ignored.
    Decoding happens in the caller's thread, in :meth:`result`.
    """

    _ids = itertools.count(1)

    def __init__(self, reply_model: type[R], key: str, timeout_s: float) -> None:
        self.key = key
        self.timeout_s = timeout_s
        self.started = time.monotonic()
        self.finished_at: float | None = None
        self._reply_model = reply_model
        self._ok: bytes | None = None
        self._err: bytes | None = None
        self._done = threading.Event()
        self._callbacks: list[Callable[[PendingReply[R]], None]] = []
        self._lock = threading.Lock()
        self._value: R | None = None

    def on_ok(self, payload: bytes) -> None:
        with self._lock:
            if self._ok is None and self._err is None:
                self._ok = payload

    def on_err(self, payload: bytes) -> None:
        with self._lock:
            if self._ok is None and self._err is None:
                self._err = payload

    def on_done(self) -> None:
        with self._lock:
            if self._done.is_set():
                return
            self.finished_at = time.monotonic()
            self._done.set()
            callbacks = list(self._callbacks)
        for callback in callbacks:
            try:
                callback(self)
            except Exception:
                _log.exception("reply callback raised", key=self.key)

    def add_done_callback(self, callback: Callable[[PendingReply[R]], None]) -> None:
        """Call ``callback(self)`` once finished (now, if already finished).

        It may run on a transport thread: keep it quick and non-blocking.
        """
        with self._lock:
            if not self._done.is_set():
                self._callbacks.append(callback)
                return
        callback(self)

    def done(self) -> bool:
        """True once the transport finished the query (any outcome)."""
        return self._done.is_set()

    @property
    def elapsed_s(self) -> float:
        end = self.finished_at if self.finished_at is not None else time.monotonic()
        return end - self.started

    def result(self, timeout_s: float | None = None) -> R:
        """The decoded reply; raises a QueryError subclass otherwise.

        Waits at most ``timeout_s`` (default: the query timeout plus a grace).
        """
        wait = self.timeout_s + RESULT_GRACE_S if timeout_s is None else timeout_s
        if not self._done.wait(max(0.0, wait)):
            raise QueryTimeout(
                f"no answer from {self.key} within {wait:.2f} s", key=self.key
            )
        if self._value is not None:
            return self._value
        if self._ok is not None:
            try:
                self._value = decode(self._ok, self._reply_model)
            except DecodeError as exc:
                raise BadReply(
                    f"reply from {self.key} did not decode: {exc.reason}", key=self.key
                ) from exc
            return self._value
        if self._err is not None:
            raise self._error_from(self._err)
        raise NoReply(f"query to {self.key} finished without a reply", key=self.key)

    def _error_from(self, payload: bytes) -> Exception:
        if payload == TRANSPORT_TIMEOUT:
            return QueryTimeout(
                f"{self.key} did not answer within {self.timeout_s:.2f} s", key=self.key
            )
        try:
            failure = decode(payload, QueryFailure)
        except DecodeError:
            text = payload[:200].decode("utf-8", "replace")
            return QueryRejected(
                f"{self.key} replied with an error: {text}",
                key=self.key,
                kind="unknown",
                reason=text,
            )
        return QueryRejected(
            f"{self.key} rejected the query ({failure.kind}): {failure.reason}",
            key=self.key,
            kind=str(failure.kind),
            reason=failure.reason,
        )


class Token(abc.ABC):
    """A liveliness token: the id is alive while the token is declared."""

    @abc.abstractmethod
    def close(self) -> None: ...


class LivenessWatch:
    """The set of live ids of a liveliness topic, kept current by the transport.

    ``on_change(id, alive)`` (optional) runs on the transport thread; keep it
    quick and non-blocking.
    """

    def __init__(
        self,
        topic: Topic[Any, Any],
        run: str,
        on_change: Callable[[str, bool], None] | None = None,
    ) -> None:
        _expect(topic, Pattern.LIVELINESS)
        self.topic = topic
        self._run = run
        self._alive: set[str] = set()
        self._cond = threading.Condition()
        self._on_change = on_change

    def feed(self, key: str, alive: bool) -> None:
        """Transport entry point: a token appeared or vanished."""
        try:
            ident = self.topic.id_of(key, self._run)
        except ValueError:
            _log.warning("liveliness key ignored", key=key)
            return
        with self._cond:
            changed = (ident in self._alive) != alive
            if alive:
                self._alive.add(ident)
            else:
                self._alive.discard(ident)
            self._cond.notify_all()
        if changed and self._on_change is not None:
            try:
                self._on_change(ident, alive)
            except Exception:
                _log.exception("liveliness callback raised", key=key)

    def alive(self) -> frozenset[str]:
        """Ids alive now."""
        with self._cond:
            return frozenset(self._alive)

    def wait_for(
        self, predicate: Callable[[frozenset[str]], bool], timeout_s: float
    ) -> bool:
        """Wait until ``predicate(alive ids)`` holds; False on timeout."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not predicate(frozenset(self._alive)):
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._cond.wait(remaining)
            return True

    def close(self) -> None:
        """Stop following (the transport undeclares its subscriber)."""


class Bus(abc.ABC):
    """One session on the stack's network, bound to a run id.

    Keys are resolved from the registry (:mod:`schemas.topics`) with this
    bus's ``run`` and, for per-worker keys, an ``id``.
    """

    def __init__(self, run: str = "default") -> None:
        self.run = run
        self.counters = Counters()
        self._publishers: dict[str, Publisher[Any]] = {}
        self._entities: list[Any] = []
        self._lock = threading.Lock()
        self._closed = False

    # -- pub/sub -----------------------------------------------------------
    def publisher(self, topic: Topic[M, Any], *, id: str | None = None) -> Publisher[M]:
        """A publisher for ``topic`` (declared once per key and cached)."""
        key = topic.key(self.run, id)
        with self._lock:
            pub = self._publishers.get(key)
            if pub is None:
                pub = self._declare_publisher(topic, key)
                self._publishers[key] = pub
            return pub

    def publish(
        self, topic: Topic[M, Any], message: M, *, id: str | None = None
    ) -> None:
        """Encode and send one message."""
        self.publisher(topic, id=id).put(message)

    def subscribe(
        self,
        topic: Topic[M, Any],
        *,
        id: str | None = None,
        on_message: Callable[[M], None] | None = None,
    ) -> Subscription[M]:
        """Follow ``topic``; messages queue as its QoS says."""
        key = topic.key(self.run, id)
        sub = Subscription(topic, key, self.counters, on_message)
        self._track(self._declare_subscriber(sub), sub)
        return sub

    # -- queries -----------------------------------------------------------
    def serve(
        self,
        topic: Topic[M, R],
        handler: Callable[[M], R],
        *,
        id: str | None = None,
        workers: int = 1,
        backlog: int | None = None,
    ) -> Server[M, R]:
        """Answer ``topic`` queries with ``handler`` in a pool of ``workers``."""
        key = topic.key(self.run, id)
        server = Server(
            topic, key, handler, self.counters, workers=workers, backlog=backlog
        )
        self._track(self._declare_queryable(server), server)
        return server

    def request(
        self,
        topic: Topic[M, R],
        request: M,
        *,
        timeout_s: float,
        id: str | None = None,
    ) -> PendingReply[R]:
        """Send a query without waiting; see :class:`PendingReply`."""
        _expect(topic, Pattern.QUERYABLE)
        assert topic.reply is not None
        if type(request) is not topic.model:
            raise TypeError(f"{topic.name} takes {topic.model}, not {type(request)}")
        if timeout_s <= 0:
            raise ValueError("timeout_s must be positive")
        key = topic.key(self.run, id)
        pending: PendingReply[R] = PendingReply(topic.reply, key, timeout_s)
        self._send_query(topic, key, encode(request), pending)
        return pending

    def get(
        self,
        topic: Topic[M, R],
        request: M,
        *,
        timeout_s: float,
        id: str | None = None,
    ) -> R:
        """Send a query and wait for its decoded reply (raises QueryError)."""
        return self.request(topic, request, timeout_s=timeout_s, id=id).result()

    def wait_for_server(
        self,
        topic: Topic[Any, Any],
        timeout_s: float,
        *,
        id: str | None = None,
    ) -> bool:
        """Wait (bounded) until a queryable answers ``topic``; False on timeout."""
        _expect(topic, Pattern.QUERYABLE)
        key = topic.key(self.run, id)
        return poll_until(lambda: self._has_server(key), timeout_s)

    # -- liveliness --------------------------------------------------------
    def declare_token(self, topic: Topic[Any, Any], *, id: str) -> Token:
        """Announce ``id`` alive on a liveliness topic until the token closes."""
        _expect(topic, Pattern.LIVELINESS)
        token = self._declare_token(topic.key(self.run, id))
        self._track(token, None)
        return token

    def watch(
        self,
        topic: Topic[Any, Any],
        on_change: Callable[[str, bool], None] | None = None,
    ) -> LivenessWatch:
        """Follow which ids of a liveliness topic are alive (with history)."""
        watch = LivenessWatch(topic, self.run, on_change)
        self._track(self._declare_watch(watch, topic.wildcard(self.run)), watch)
        return watch

    # -- lifecycle ---------------------------------------------------------
    def _track(self, entity: Any, wrapper: Any) -> None:
        with self._lock:
            self._entities.append((entity, wrapper))

    def close(self) -> None:
        """Undeclare everything and close the session (idempotent)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            entities = list(reversed(self._entities))
            publishers = list(self._publishers.values())
            self._entities.clear()
            self._publishers.clear()
        for entity, wrapper in entities:
            for thing in (entity, wrapper):
                close = getattr(thing, "close", None) or getattr(
                    thing, "undeclare", None
                )
                if close is None or thing is None:
                    continue
                try:
                    close()
                except Exception:
                    _log.debug("close failed", entity=repr(thing))
        for pub in publishers:
            try:
                pub.close()
            except Exception:
                _log.debug("publisher close failed", key=pub.key)
        self._close_session()

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- what a transport provides ----------------------------------------
    @abc.abstractmethod
    def _declare_publisher(self, topic: Topic[M, Any], key: str) -> Publisher[M]: ...

    @abc.abstractmethod
    def _declare_subscriber(self, sub: Subscription[Any]) -> Any: ...

    @abc.abstractmethod
    def _declare_queryable(self, server: Server[Any, Any]) -> Any: ...

    @abc.abstractmethod
    def _send_query(
        self,
        topic: Topic[Any, Any],
        key: str,
        payload: bytes,
        pending: PendingReply[Any],
    ) -> None: ...

    @abc.abstractmethod
    def _has_server(self, key: str) -> bool: ...

    @abc.abstractmethod
    def _declare_token(self, key: str) -> Token: ...

    @abc.abstractmethod
    def _declare_watch(self, watch: LivenessWatch, key_expr: str) -> Any: ...

    @abc.abstractmethod
    def _close_session(self) -> None: ...
