"""``lead worker`` over real Zenoh sessions on loopback: it serves and
announces itself, answers busy beyond its concurrency, vanishes from
liveliness when killed, and refuses queries while it shuts down."""

from __future__ import annotations

import json
import os
import signal
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest

from schemas.llm import Decision, DecisionReply
from schemas.topics import LLM_ALIVE, LLM_WORKER
from services.common.bus import Bus, PendingReply
from services.common.errors import NoReply, QueryRejected, QueryTimeout
from services.common.procs import ProcessGroup
from services.slow_llm.backend import RuleBackend
from services.slow_llm.prompt import exemplar_query
from services.slow_llm.service import WorkerService
from services.slow_llm.worker import Worker
from tests.conftest import zenoh_peer
from tests.unit.slow_llm.openai_server import Reply, ScriptedServer, chat

pytestmark = pytest.mark.zenoh

KEY = "sk-integration-" + "K3Y" * 8
ANSWER = json.dumps(
    {
        "perception": "P1 blocks my lane.",
        "feasibility": [],
        "decision": "OVERTAKE_LEFT",
        "rationale": "the oncoming lane is clear",
    }
)


@pytest.fixture
def caller(router_endpoint: str) -> Iterator[Bus]:
    bus = zenoh_peer(router_endpoint)
    try:
        yield bus
    finally:
        bus.close()


@pytest.fixture
def procs(tmp_path: Path) -> Iterator[ProcessGroup]:
    with ProcessGroup(tmp_path / "logs") as group:
        yield group


def _log_records(path: Path) -> list[dict]:
    records = []
    for line in path.read_text(errors="replace").splitlines():
        try:
            records.append(json.loads(line))
        except ValueError:
            continue
    return records


def test_worker_serves_announces_and_vanishes_when_killed(
    router_endpoint: str, caller: Bus, procs: ProcessGroup
) -> None:
    watch = caller.watch(LLM_ALIVE)
    child = procs.start_lead(
        "worker", "worker", "--id", "wz1", "--connect", router_endpoint
    )
    procs.wait_ready(child, "worker ready", 60.0)
    assert watch.wait_for(lambda alive: "wz1" in alive, 10.0)
    reply = caller.get(LLM_WORKER, exemplar_query(), timeout_s=10.0, id="wz1")
    assert reply.decision is Decision.OVERTAKE_LEFT and reply.valid
    assert reply.worker_id == "wz1" and reply.backend == "rule"

    os.killpg(child.proc.pid, signal.SIGKILL)
    child.proc.wait(10.0)
    assert watch.wait_for(lambda alive: "wz1" not in alive, 5.0)
    with pytest.raises((NoReply, QueryTimeout)):
        caller.get(LLM_WORKER, exemplar_query(), timeout_s=2.0, id="wz1")


def test_a_client_mode_worker_answers_busy_beyond_its_concurrency(
    router_endpoint: str, caller: Bus, procs: ProcessGroup
) -> None:
    # a slow model server: each answer takes 1.5 s
    with ScriptedServer([Reply(delay_s=1.5, body=chat(ANSWER).body)]) as server:
        watch = caller.watch(LLM_ALIVE)
        child = procs.start_lead(
            "worker",
            "worker", "--id", "wz2", "--backend", "openai",
            "--base-url", server.base_url, "--model", "scripted",
            "--concurrency", "1", "--no-cache",
            "--mode", "client", "--connect", router_endpoint,
            "--log-json", "--log-level", "debug",
            "--set", "summary_interval_s=0.3", "--set", "openai.trust_env=false",
            env={"OPENAI_API_KEY": KEY},
        )  # fmt: skip
        procs.wait_ready(child, "worker ready", 60.0)
        assert watch.wait_for(lambda alive: "wz2" in alive, 10.0)
        first: PendingReply[DecisionReply] = caller.request(
            LLM_WORKER, exemplar_query(), timeout_s=10.0, id="wz2"
        )
        assert server.wait_for_requests(1, 10.0)
        with pytest.raises(QueryRejected) as busy:
            caller.get(LLM_WORKER, exemplar_query(), timeout_s=10.0, id="wz2")
        assert busy.value.kind == "overloaded"
        reply = first.result()
        assert reply.valid and reply.decision is Decision.OVERTAKE_LEFT
        assert reply.backend == "openai" and reply.model == "scripted"
        assert len(server.requests) == 1  # the busy query never reached the model
        assert server.requests[0][0]["Authorization"] == f"Bearer {KEY}"

        os.killpg(child.proc.pid, signal.SIGTERM)
        assert child.proc.wait(15.0) == 0
        assert watch.wait_for(lambda alive: "wz2" not in alive, 5.0)

    log = child.log_path.read_text(errors="replace")
    assert KEY not in log
    records = _log_records(child.log_path)
    answered = [r for r in records if r.get("event") == "answered"]
    assert answered and answered[0]["decision"] == "OVERTAKE_LEFT"
    assert answered[0]["format"] == "json_schema"
    final = next(r for r in records if r.get("event") == "worker stopped")
    assert final["requests"] == 1 and final["busy_replies"] == 1
    assert final["fallbacks"] == 0 and final["cache_hits"] == 0
    assert "p50" in final["latency_ms"]
    assert any(r.get("event") == "worker summary" for r in records)


def test_queries_during_shutdown_get_shutting_down(router_endpoint: str) -> None:
    worker_bus, caller = zenoh_peer(router_endpoint), zenoh_peer(router_endpoint)
    try:
        service = WorkerService(worker_bus, Worker("wz3", RuleBackend()))
        assert caller.wait_for_server(LLM_WORKER, 10.0, id="wz3")
        assert caller.get(LLM_WORKER, exemplar_query(), timeout_s=10.0, id="wz3").valid
        service.close()
        with pytest.raises(QueryRejected) as refused:
            caller.get(LLM_WORKER, exemplar_query(), timeout_s=10.0, id="wz3")
        assert refused.value.kind == "shutting_down"
    finally:
        worker_bus.close()
        caller.close()


def test_concurrent_queries_within_capacity_all_answer(router_endpoint: str) -> None:
    worker_bus, caller = zenoh_peer(router_endpoint), zenoh_peer(router_endpoint)
    try:
        service = WorkerService(worker_bus, Worker("wz4", RuleBackend()), concurrency=4)
        assert caller.wait_for_server(LLM_WORKER, 10.0, id="wz4")
        results: list[DecisionReply] = []
        lock = threading.Lock()

        def ask(i: int) -> None:
            q = exemplar_query().model_copy(update={"request_id": f"r{i}"})
            reply = caller.get(LLM_WORKER, q, timeout_s=10.0, id="wz4")
            with lock:
                results.append(reply)

        threads = [threading.Thread(target=ask, args=(i,)) for i in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(20.0)
        service.close()
    finally:
        worker_bus.close()
        caller.close()
    assert sorted(r.request_id for r in results) == ["r0", "r1", "r2", "r3"]
