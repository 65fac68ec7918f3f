"""Queue policies and counters of the bus machinery (in memory)."""

from __future__ import annotations

import threading
import time
from types import SimpleNamespace

import pytest

from schemas import (
    AdminOp,
    AdminReply,
    AdminRequest,
    ControlCommand,
    SimEvent,
    SimState,
    SimStatus,
    encode,
)
from schemas.sim import EventKind
from schemas.topics import ADMIN, CONTROL, EVENTS
from services.common import log
from services.common.bus import Counters, Server
from services.common.fake_bus import FakeBus, FakeNetwork
from services.common.log import RateLimiter


def event(tick: int) -> SimEvent:
    return SimEvent(tick=tick, sim_time_s=0.0, kind=EventKind.INFRACTION, route_id="r")


def test_fifo_overflow_drops_the_oldest_and_counts() -> None:
    bus = FakeBus(FakeNetwork())
    sub = bus.subscribe(EVENTS)
    depth = EVENTS.qos.depth
    for tick in range(depth + 5):
        bus.publish(EVENTS, event(tick))
    got = sub.drain()
    assert len(got) == depth
    assert got[0].tick == 5 and got[-1].tick == depth + 4
    assert sub.overflowed == 5
    assert bus.counters.total("overflow/") == 5


def test_on_message_callback_errors_are_counted_not_raised() -> None:
    bus = FakeBus(FakeNetwork())

    def boom(message: ControlCommand) -> None:
        raise RuntimeError("bad callback")

    sub = bus.subscribe(CONTROL, on_message=boom)
    bus.publish(
        CONTROL, ControlCommand(tick=0, sim_time_s=0, steer=0, throttle=0, brake=0)
    )
    assert sub.recv(0.1) is not None
    assert bus.counters.total("callback_error/") == 1


def test_closed_subscription_wakes_waiters() -> None:
    bus = FakeBus(FakeNetwork())
    sub = bus.subscribe(CONTROL)
    bus.close()
    assert sub.recv(5.0) is None


def test_rate_limiter_allows_one_per_interval_and_counts_the_rest(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    now = [100.0]
    monkeypatch.setattr(log, "time", SimpleNamespace(monotonic=lambda: now[0]))
    limiter = RateLimiter(interval_s=1.0)
    assert limiter.allow("k") == (True, 0)
    now[0] += 0.5
    assert limiter.allow("k") == (False, 0)
    assert limiter.allow("k") == (False, 0)
    assert limiter.allow("other") == (True, 0)  # keys are limited apart
    now[0] += 0.6  # 1.1 s after the first: allowed, and the two held back are told
    assert limiter.allow("k") == (True, 2)
    assert limiter.allow("k") == (False, 0)
    now[0] += 1.0
    assert limiter.allow("k") == (True, 1)  # the count restarts after each report
    assert limiter.allow("other") == (True, 0)


def test_bad_worker_count_is_refused() -> None:
    from schemas.topics import ADMIN

    with pytest.raises(ValueError):
        FakeBus().serve(ADMIN, lambda r: r, workers=0)


class _Query:
    """A raw query that runs ``on_finish`` as its final message leaves."""

    def __init__(self, on_finish=None) -> None:
        self.payload = encode(AdminRequest(op=AdminOp.STATUS))
        self.replies: list[bytes] = []
        self.errors: list[bytes] = []
        self.finished = threading.Event()
        self._on_finish = on_finish

    def reply(self, payload: bytes) -> None:
        self.replies.append(payload)

    def reply_err(self, payload: bytes) -> None:
        self.errors.append(payload)

    def finish(self) -> None:
        if self._on_finish is not None:
            self._on_finish()
        self.finished.set()


def test_a_query_sent_as_the_answer_leaves_is_admitted() -> None:
    """A caller keeping one query in flight per worker asks again the moment
    its answer arrives: the single slot must be free by then, not refused."""
    counters = Counters()
    server = Server(
        ADMIN,
        ADMIN.key(),
        lambda r: AdminReply(ok=True, status=SimStatus(state=SimState.IDLE)),
        counters,
        workers=1,
        backlog=0,
    )
    second = _Query()

    def ask_again() -> None:
        server.feed(second)
        time.sleep(0.2)  # a refusal would be sent within this

    first = _Query(on_finish=ask_again)
    server.feed(first)
    try:
        assert first.finished.wait(5.0) and second.finished.wait(5.0)
        assert second.errors == [] and len(second.replies) == 1
        assert counters.get(f"overloaded/{ADMIN.key()}") == 0
    finally:
        server.close()
