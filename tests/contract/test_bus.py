"""The Bus contract, run against the in-memory fake and real Zenoh peers."""

from __future__ import annotations

import threading
import time

import pytest

from schemas import (
    AdminOp,
    AdminReply,
    AdminRequest,
    ControlCommand,
    MapData,
    MapRequest,
    SimState,
    SimStatus,
)
from schemas.topics import ADMIN, CONTROL, LLM_ALIVE, MAP, SENSORS
from services.common.bus import Bus
from services.common.errors import NoReply, QueryRejected, QueryTimeout

WAIT_S = 5.0


def cmd(tick: int) -> ControlCommand:
    return ControlCommand(
        tick=tick, sim_time_s=tick * 0.05, steer=0.0, throttle=0.3, brake=0.0
    )


def status_reply(request: AdminRequest) -> AdminReply:
    return AdminReply(
        ok=True, message=str(request.op), status=SimStatus(state=SimState.IDLE)
    )


def raw_put(bus: Bus, key: str, payload: bytes) -> None:
    """Put bytes that did not come from the codec (a broken or hostile peer)."""
    if hasattr(bus, "network"):
        bus.network.put(key, payload)
    else:
        bus.session.put(key, payload)


def connected_publisher(a: Bus, b: Bus, topic=CONTROL):
    sub = b.subscribe(topic)
    pub = a.publisher(topic)
    assert pub.wait_for_subscribers(WAIT_S)
    return pub, sub


def test_typed_messages_arrive_in_order(bus_pair) -> None:
    a, b = bus_pair
    pub, sub = connected_publisher(a, b)
    for tick in range(5):
        pub.put(cmd(tick))
    got = [sub.recv(WAIT_S) for _ in range(5)]
    assert [m.tick for m in got] == [0, 1, 2, 3, 4]
    assert all(isinstance(m, ControlCommand) for m in got)
    assert sub.recv(0.05) is None


def test_publisher_refuses_a_foreign_model(bus_pair) -> None:
    a, _ = bus_pair
    with pytest.raises(TypeError, match="ControlCommand"):
        a.publish(CONTROL, MapRequest())


def test_garbage_is_dropped_and_valid_messages_keep_flowing(bus_pair) -> None:
    a, b = bus_pair
    pub, sub = connected_publisher(a, b)
    key = CONTROL.key(a.run)
    raw_put(a, key, b"\x00\xffnot msgpack")
    raw_put(a, key, b"\x81\xa6schema\xa4Plan")  # msgpack, wrong schema
    pub.put(cmd(1))
    raw_put(a, key, b"")
    pub.put(cmd(2))
    assert [sub.recv(WAIT_S).tick, sub.recv(WAIT_S).tick] == [1, 2]
    deadline = time.monotonic() + WAIT_S
    while sub.malformed < 3 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert sub.malformed == 3
    assert b.counters.get(f"malformed/{key}") == 3


def test_latest_only_topic_keeps_the_newest(bus_pair) -> None:
    """Sensors are latest-only: a slow reader gets the newest frame, not a backlog.

    Several frames arrive before the reader looks; its next plain read must be
    the newest of them with nothing older queued behind it (a FIFO queue would
    hand out the oldest first). The topic may drop frames under congestion
    (DROP), so "newest" is the newest that arrived.
    """
    from tests.contract.test_codec import sensor_frame

    a, b = bus_pair
    sub = b.subscribe(SENSORS)
    pub = a.publisher(SENSORS)
    assert pub.wait_for_subscribers(WAIT_S)
    for tick in range(4):
        pub.put(sensor_frame(tick=tick))
        time.sleep(0.02)
    deadline = time.monotonic() + WAIT_S
    while (sub.last is None or sub.last.tick != 3) and time.monotonic() < deadline:
        time.sleep(0.01)
    assert sub.received >= 2  # a backlog could have formed
    first = sub.recv(0.0)
    assert first is not None and first.tick == sub.last.tick
    assert sub.try_recv() is None
    assert sub.overflowed == 0  # latest-only replaces, it never counts overflow


def test_query_is_answered(bus_pair) -> None:
    a, b = bus_pair
    b.serve(ADMIN, status_reply, workers=2)
    assert a.wait_for_server(ADMIN, WAIT_S)
    reply = a.get(ADMIN, AdminRequest(op=AdminOp.STATUS), timeout_s=WAIT_S)
    assert reply.ok and reply.message == "status"
    pending = a.request(ADMIN, AdminRequest(op=AdminOp.START), timeout_s=WAIT_S)
    assert pending.result().message == "start"
    assert pending.done()


def test_handler_that_raises_gives_a_clear_error(bus_pair) -> None:
    a, b = bus_pair

    def broken(request: MapRequest) -> MapData:
        raise RuntimeError("map not loaded")

    b.serve(MAP, broken)
    assert a.wait_for_server(MAP, WAIT_S)
    started = time.monotonic()
    with pytest.raises(QueryRejected, match="map not loaded") as info:
        a.get(MAP, MapRequest(), timeout_s=WAIT_S)
    assert info.value.kind == "handler_error"
    assert time.monotonic() - started < WAIT_S / 2


def test_handler_returning_the_wrong_type_is_an_error(bus_pair) -> None:
    a, b = bus_pair
    b.serve(ADMIN, lambda request: SimStatus(state=SimState.IDLE))
    assert a.wait_for_server(ADMIN, WAIT_S)
    with pytest.raises(QueryRejected, match="SimStatus"):
        a.get(ADMIN, AdminRequest(op=AdminOp.STATUS), timeout_s=WAIT_S)


def test_query_without_server_finishes_with_no_reply(bus_pair) -> None:
    a, _ = bus_pair
    with pytest.raises(NoReply):
        a.get(ADMIN, AdminRequest(op=AdminOp.STATUS), timeout_s=1.0)


def test_slow_handler_times_out_without_hanging(bus_pair) -> None:
    a, b = bus_pair
    release = threading.Event()

    def slow(request: AdminRequest) -> AdminReply:
        release.wait(5.0)
        return status_reply(request)

    b.serve(ADMIN, slow)
    assert a.wait_for_server(ADMIN, WAIT_S)
    started = time.monotonic()
    with pytest.raises(QueryTimeout):
        a.get(ADMIN, AdminRequest(op=AdminOp.STATUS), timeout_s=0.3)
    assert time.monotonic() - started < 2.0
    release.set()


def test_overloaded_server_rejects_instead_of_queueing_forever(bus_pair) -> None:
    a, b = bus_pair
    release = threading.Event()

    def slow(request: AdminRequest) -> AdminReply:
        release.wait(5.0)
        return status_reply(request)

    b.serve(ADMIN, slow, workers=1, backlog=1)
    assert a.wait_for_server(ADMIN, WAIT_S)
    pending = [
        a.request(ADMIN, AdminRequest(op=AdminOp.STATUS), timeout_s=WAIT_S)
        for _ in range(4)
    ]
    deadline = time.monotonic() + WAIT_S
    while sum(p.done() for p in pending) < 2 and time.monotonic() < deadline:
        time.sleep(0.01)
    release.set()
    outcomes = []
    for p in pending:
        try:
            p.result()
            outcomes.append("ok")
        except QueryRejected as exc:
            outcomes.append(exc.kind)
    assert outcomes.count("ok") == 2
    assert outcomes.count("overloaded") == 2


def test_liveliness_tokens_appear_and_vanish(bus_pair) -> None:
    a, b = bus_pair
    changes: list[tuple[str, bool]] = []
    watch = a.watch(LLM_ALIVE, on_change=lambda i, alive: changes.append((i, alive)))
    token = b.declare_token(LLM_ALIVE, id="w1")
    assert watch.wait_for(lambda ids: ids == {"w1"}, WAIT_S)
    token.close()
    assert watch.wait_for(lambda ids: not ids, WAIT_S)
    assert changes == [("w1", True), ("w1", False)]


def test_watch_sees_tokens_declared_before_it(bus_pair) -> None:
    a, b = bus_pair
    b.declare_token(LLM_ALIVE, id="early")
    time.sleep(0.1)
    watch = a.watch(LLM_ALIVE)
    assert watch.wait_for(lambda ids: "early" in ids, WAIT_S)


def test_closing_a_session_removes_its_tokens(bus_pair) -> None:
    a, b = bus_pair
    watch = a.watch(LLM_ALIVE)
    b.declare_token(LLM_ALIVE, id="w2")
    assert watch.wait_for(lambda ids: "w2" in ids, WAIT_S)
    b.close()
    assert watch.wait_for(lambda ids: "w2" not in ids, WAIT_S)


def test_runs_are_isolated(bus_pair) -> None:
    """The same key under another run id is another channel: two sessions of run
    "other" hear each other (the positive control), a session of run "test" on
    the same network hears nothing of it."""
    a, b = bus_pair
    if hasattr(a, "network"):
        other = type(a)(a.network, run="other")
        other_reader = type(a)(a.network, run="other")
    else:
        from tests.conftest import zenoh_peer

        other = zenoh_peer(a.settings.connect[0], run="other")
        other_reader = zenoh_peer(a.settings.connect[0], run="other")
    try:
        sub = b.subscribe(CONTROL)
        own = a.publisher(CONTROL)
        assert own.wait_for_subscribers(WAIT_S)  # b's subscription is in place
        control = other_reader.subscribe(CONTROL)
        pub = other.publisher(CONTROL)
        assert pub.wait_for_subscribers(WAIT_S)
        pub.put(cmd(9))
        got = control.recv(WAIT_S)
        assert got is not None and got.tick == 9
        assert sub.recv(0.3) is None
        # while the same run id reaches b
        own.put(cmd(10))
        mine = sub.recv(WAIT_S)
        assert mine is not None and mine.tick == 10
    finally:
        other.close()
        other_reader.close()
