"""The worker client on the in-memory bus: balancing, retries, duplicates."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest

from schemas.llm import Decision, DecisionReply, ReasoningTrace, RoadContext, SceneQuery
from schemas.topics import LLM_ALIVE, LLM_WORKER
from services.arbiter.config import WorkerClientConfig
from services.arbiter.workers import WorkerClient, pick_worker
from services.common.fake_bus import FakeBus, FakeNetwork

CFG = WorkerClientConfig(attempt_timeout_s=0.4, query_deadline_s=2.0)


def query(n: int = 0) -> SceneQuery:
    return SceneQuery(
        tick=n,
        sim_time_s=n * 0.05,
        request_id=f"q{n}",
        offered=[Decision.HOLD, Decision.NUDGE_LEFT],
        ego_speed_mps=0.0,
        stopped_for_s=8.0,
        objects=np.zeros((0, 8), np.float32),
        red_light_prob=0.0,
        stop_sign_prob=0.0,
        junction_prob=0.0,
        road=RoadContext(in_junction=False),
        deadline_s=0.4,
    )


def reply(q: SceneQuery, worker: str, decision=Decision.NUDGE_LEFT) -> DecisionReply:
    return DecisionReply(
        request_id=q.request_id,
        worker_id=worker,
        decision=decision,
        reasoning=ReasoningTrace(decision="test"),
        valid=True,
        backend="scripted",
        latency_s=0.0,
    )


class Net:
    """A fake network with worker sessions and the arbiter's client."""

    def __init__(self) -> None:
        self.network = FakeNetwork()
        self.buses: list[FakeBus] = []
        self.arbiter = self.bus()
        self.client = WorkerClient(self.arbiter, CFG)

    def bus(self) -> FakeBus:
        b = FakeBus(self.network, run="t")
        self.buses.append(b)
        return b

    def worker(
        self,
        worker_id: str,
        handler: Callable[[SceneQuery], DecisionReply] | None = None,
        capacity: int = 4,
    ):
        b = self.bus()
        server = b.serve(
            LLM_WORKER,
            handler or (lambda q: reply(q, worker_id)),
            id=worker_id,
            workers=capacity,
            backlog=0,
        )
        token = b.declare_token(LLM_ALIVE, id=worker_id)
        return b, server, token

    def close(self) -> None:
        for b in self.buses:
            b.close()


@pytest.fixture
def net() -> Iterator[Net]:
    n = Net()
    try:
        yield n
    finally:
        n.close()


def finish(c, limit_s: float = 5.0) -> None:
    assert c.wait(time.monotonic() + limit_s), "consultation never finished"


def test_pick_worker_prefers_the_least_loaded_then_the_smallest_id() -> None:
    assert pick_worker({"b", "a"}, {}) == "a"
    assert pick_worker({"b", "a"}, {"a": 2, "b": 1}) == "b"
    assert pick_worker({"a", "b"}, {}, exclude={"a"}) == "b"
    assert pick_worker(set(), {}) is None


def test_queries_spread_over_workers_by_outstanding_count(net: Net) -> None:
    gate = threading.Event()
    seen: list[str] = []

    def slow(worker: str):
        def handle(q: SceneQuery) -> DecisionReply:
            seen.append(worker)
            gate.wait(5.0)
            return reply(q, worker)

        return handle

    net.worker("w0", slow("w0"))
    net.worker("w1", slow("w1"))
    first = net.client.submit(query(1))  # returns at once: the handler waits
    second = net.client.submit(query(2))
    assert (first.worker_id, second.worker_id) == ("w0", "w1")
    assert net.client.outstanding() == {"w0": 1, "w1": 1}
    gate.set()
    finish(first)
    finish(second)
    assert first.reply.worker_id == "w0" and second.reply.worker_id == "w1"
    assert net.client.outstanding() == {"w0": 0, "w1": 0}


def test_busy_worker_moves_the_query_to_another(net: Net) -> None:
    gate = threading.Event()
    net.worker("w0", lambda q: (gate.wait(5.0), reply(q, "w0"))[1], capacity=1)
    net.worker("w1")
    # someone else's query keeps w0's only slot busy
    other = net.bus().request(LLM_WORKER, query(9), timeout_s=5.0, id="w0")
    c = net.client.submit(query(1))
    assert c.attempts[0].worker_id == "w0"
    finish(c)
    gate.set()
    other.result()
    assert c.reply is not None and c.reply.worker_id == "w1"
    assert [a.outcome for a in c.attempts] == ["busy", "ok"]
    assert net.client.counters["busy"] == 1 and net.client.counters["retries"] == 1


def test_worker_gone_mid_query_gives_an_empty_reply_and_a_retry(net: Net) -> None:
    b0, server0, _ = net.worker("w0")
    net.worker("w1")
    b0.network.remove_server(server0)  # the process died; its token lingers
    c = net.client.submit(query(1))
    finish(c)
    assert [a.outcome for a in c.attempts] == ["empty reply", "ok"]
    assert c.reply.worker_id == "w1"


def test_error_reply_and_timeout_each_retry_once(net: Net) -> None:
    def broken(q: SceneQuery) -> DecisionReply:
        raise RuntimeError("backend exploded")

    net.worker("w0", broken)
    net.worker("w1", lambda q: (time.sleep(1.0), reply(q, "w1"))[1])
    c = net.client.submit(query(1))
    finish(c)
    assert c.reply is None
    assert [a.worker_id for a in c.attempts] == ["w0", "w1"]
    assert c.attempts[0].outcome.startswith("error: RuntimeError")
    assert c.attempts[1].outcome == "timeout"
    assert c.failure is not None and "w1: timeout" in c.failure


def test_a_reply_for_another_request_is_ignored(net: Net) -> None:
    net.worker("w0", lambda q: reply(query(77), "w0"))  # answers a stale query
    net.worker("w1")
    c = net.client.submit(query(1))
    finish(c)
    assert c.attempts[0].outcome == "reply for 'q77' ignored"
    assert c.reply.request_id == "q1" and c.reply.worker_id == "w1"
    assert net.client.counters["mismatched"] == 1


def test_no_live_worker_fails_at_once(net: Net) -> None:
    c = net.client.submit(query(1))
    assert c.done and c.failure == "no live worker" and not c.attempts


def test_workers_come_and_go_with_their_tokens(net: Net) -> None:
    _, _, token = net.worker("w0")
    net.worker("w1")
    assert net.client.live() == {"w0", "w1"}
    token.close()
    assert net.client.live() == {"w1"}
    c = net.client.submit(query(1))
    finish(c)
    assert c.reply.worker_id == "w1"


def test_deadline_bounds_the_whole_consultation(net: Net) -> None:
    cfg = WorkerClientConfig(attempt_timeout_s=0.3, query_deadline_s=0.5, retries=3)
    client = WorkerClient(net.arbiter, cfg)
    for k in range(4):
        net.worker(f"w{k}", lambda q: (time.sleep(2.0), reply(q, "late"))[1])
    c = client.submit(query(1))
    finish(c)
    assert c.reply is None and len(c.attempts) == 2  # 0.3 s + what was left
