"""The worker service on the in-memory bus: liveliness, bounded concurrency
with busy replies, shutdown, counters; and the command line's settings."""

from __future__ import annotations

import threading

import pytest

from schemas.llm import Decision, DecisionReply
from schemas.topics import LLM_ALIVE, LLM_WORKER
from services.common.bus import Bus, PendingReply
from services.common.errors import ConfigError, QueryRejected
from services.common.fake_bus import FakeBus, FakeNetwork
from services.slow_llm.backend import BackendAnswer, RuleBackend
from services.slow_llm.main import _backend, build_parser, worker_config
from services.slow_llm.prompt import exemplar_query
from services.slow_llm.service import WorkerService
from services.slow_llm.worker import Worker


class GatedBackend(RuleBackend):
    """The rule backend, held at a gate until the test opens it."""

    def __init__(self) -> None:
        self.gate = threading.Event()
        self.entered = threading.Semaphore(0)

    def answer(self, prompt, scene, deadline_s) -> BackendAnswer:
        self.entered.release()
        self.gate.wait(10.0)
        return super().answer(prompt, scene, deadline_s)


class BrokenBackend(RuleBackend):
    def answer(self, prompt, scene, deadline_s) -> BackendAnswer:
        raise RuntimeError("bug")


@pytest.fixture
def buses():
    network = FakeNetwork()
    a, b = FakeBus(network, run="t"), FakeBus(network, run="t")
    yield a, b
    a.close()
    b.close()


def test_serves_decisions_and_announces_itself(buses: tuple[Bus, Bus]) -> None:
    worker_bus, caller = buses
    watch = caller.watch(LLM_ALIVE)
    service = WorkerService(worker_bus, Worker("w1", RuleBackend()))
    assert watch.alive() == {"w1"}
    reply = caller.get(LLM_WORKER, exemplar_query(), timeout_s=5.0, id="w1")
    assert reply.decision is Decision.OVERTAKE_LEFT and reply.valid
    assert reply.worker_id == "w1" and reply.request_id == "exemplar"
    assert reply.backend == "rule" and "not a language model" in reply.model
    assert reply.prompt == ""  # nothing was sent to a model
    assert "What holds you: P1" in reply.scene_text
    service.close()
    assert watch.alive() == frozenset()
    summary = service.summary()
    assert summary["requests"] == 1 and summary["decisions"] == {"OVERTAKE_LEFT": 1}


def test_beyond_its_concurrency_a_worker_answers_busy(buses: tuple[Bus, Bus]) -> None:
    worker_bus, caller = buses
    backend = GatedBackend()
    service = WorkerService(worker_bus, Worker("w1", backend), concurrency=2)
    try:
        pending = [
            caller.request(LLM_WORKER, exemplar_query(), timeout_s=10.0, id="w1")
            for _ in range(2)
        ]
        assert backend.entered.acquire(timeout=5.0)
        assert backend.entered.acquire(timeout=5.0)
        third = caller.request(LLM_WORKER, exemplar_query(), timeout_s=10.0, id="w1")
        with pytest.raises(QueryRejected) as busy:
            third.result()
        assert busy.value.kind == "overloaded"
        backend.gate.set()
        assert all(p.result().valid for p in pending)
        assert service.busy_replies == 1
        assert service.summary()["busy_replies"] == 1
    finally:
        backend.gate.set()
        service.close()


def test_after_shutdown_a_query_gets_shutting_down(buses: tuple[Bus, Bus]) -> None:
    worker_bus, caller = buses
    service = WorkerService(worker_bus, Worker("w1", RuleBackend()))
    service.close()
    with pytest.raises(QueryRejected) as refused:
        caller.get(LLM_WORKER, exemplar_query(), timeout_s=5.0, id="w1")
    assert refused.value.kind == "shutting_down"


def test_shutdown_finishes_admitted_queries(buses: tuple[Bus, Bus]) -> None:
    worker_bus, caller = buses
    backend = GatedBackend()
    service = WorkerService(worker_bus, Worker("w1", backend))
    pending = caller.request(LLM_WORKER, exemplar_query(), timeout_s=10.0, id="w1")
    assert backend.entered.acquire(timeout=5.0)
    closer = threading.Thread(target=service.close)
    closer.start()
    backend.gate.set()
    closer.join(10.0)
    assert pending.result().valid


def test_a_backend_that_raises_still_gets_a_hold_reply(buses: tuple[Bus, Bus]) -> None:
    worker_bus, caller = buses
    service = WorkerService(worker_bus, Worker("w1", BrokenBackend()))
    try:
        reply = caller.get(LLM_WORKER, exemplar_query(), timeout_s=5.0, id="w1")
    finally:
        service.close()
    assert reply.decision is Decision.HOLD and not reply.valid
    assert reply.fallback_reason == "backend error: RuntimeError"
    assert service.summary()["fallbacks"] == 1


def test_a_garbage_request_is_refused_and_counted(buses: tuple[Bus, Bus]) -> None:
    worker_bus, caller = buses
    service = WorkerService(worker_bus, Worker("w1", RuleBackend()))
    key = LLM_WORKER.key(id="w1")
    pending: PendingReply[DecisionReply] = PendingReply(DecisionReply, key, 5.0)
    try:
        # what a confused peer might send: bytes that are no SceneQuery
        caller._send_query(LLM_WORKER, key, b"\x93garbage", pending)  # type: ignore[attr-defined]
        with pytest.raises(QueryRejected) as bad:
            pending.result()
    finally:
        service.close()
    assert bad.value.kind == "bad_request"
    assert service.summary()["bad_requests"] == 1


def test_deadline_is_passed_to_the_backend_with_the_margin() -> None:
    seen = []

    class Recording(RuleBackend):
        def answer(self, prompt, scene, deadline_s):
            seen.append(deadline_s)
            return super().answer(prompt, scene, deadline_s)

    clock = iter([100.0, 100.5]).__next__
    worker = Worker("w1", Recording(), reply_margin_s=0.25, clock=clock)
    q = exemplar_query().model_copy(update={"deadline_s": 3.0})
    reply = worker.handle(q)
    assert seen == [pytest.approx(102.75)]
    assert reply.latency_s == pytest.approx(0.5)


# -- command line -------------------------------------------------------------


def test_flags_override_settings(tmp_path) -> None:
    settings = tmp_path / "worker.yaml"
    settings.write_text(
        "concurrency: 3\nopenai:\n  model: from-file\n  max_tokens: 256\n"
    )
    args = build_parser().parse_args(
        [
            "--id", "w1",
            "--backend", "openai",
            "--base-url", "http://127.0.0.1:9/v1",
            "--model", "qwen2.5:7b",
            "--concurrency", "4",
            "--cache", str(tmp_path / "c.sqlite"),
            "--settings", str(settings),
            "--set", "openai.temperature=0.2",
        ]
    )  # fmt: skip
    config = worker_config(args)
    assert config.backend == "openai" and config.concurrency == 4
    assert config.openai.model == "qwen2.5:7b" and config.openai.max_tokens == 256
    assert config.openai.temperature == 0.2
    assert config.cache and config.cache_path == tmp_path / "c.sqlite"
    assert not worker_config(
        build_parser().parse_args(["--id", "w", "--no-cache"])
    ).cache


@pytest.mark.parametrize(
    "argv",
    [
        ["--id", "w", "--concurrency", "0"],
        ["--id", "w", "--set", "openai.formats=[xml]"],
        ["--id", "w", "--set", "nonsense=1"],
    ],
)
def test_bad_settings_are_a_config_error(argv: list[str]) -> None:
    with pytest.raises(ConfigError):
        worker_config(build_parser().parse_args(argv))


def test_openai_backend_takes_its_key_from_the_named_variable(
    tmp_path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from tests.unit.slow_llm.openai_server import ScriptedServer, chat

    monkeypatch.setenv("LEAD_TEST_LLM_KEY", "sk-from-env")
    with ScriptedServer([chat('{"decision": "HOLD"}')]) as server:
        args = build_parser().parse_args(
            [
                "--id", "w", "--backend", "openai", "--base-url", server.base_url,
                "--api-key-env", "LEAD_TEST_LLM_KEY", "--cache", str(tmp_path / "c"),
                "--set", "openai.trust_env=false",
            ]
        )  # fmt: skip
        backend = _backend(worker_config(args))
        try:
            reply = Worker("w", backend).handle(exemplar_query())
        finally:
            backend.close()
        assert reply.valid and reply.decision is Decision.HOLD
        [(headers, _)] = server.requests
        assert headers["Authorization"] == "Bearer sk-from-env"
    assert (tmp_path / "c").exists()  # the cache is on by default for openai
