"""The bench's model server: real HTTP on loopback, answers a worker's
``openai`` backend validly on the first request format, and lets many
requests wait out their delay at once."""

from __future__ import annotations

import threading
from collections.abc import Iterator

import httpx
import pytest

from services.eval.bench_llm import ModelServer, answer_for
from services.slow_llm.backend import RequestFormat
from services.slow_llm.config import OpenAISettings
from services.slow_llm.openai_backend import OpenAIBackend
from services.slow_llm.prompt import exemplar_query
from services.slow_llm.worker import Worker


@pytest.fixture
def server() -> Iterator[ModelServer]:
    s = ModelServer(0, delay_s=0.2)
    try:
        yield s
    finally:
        s.close()


def test_a_worker_takes_the_answer_as_a_valid_decision(server: ModelServer) -> None:
    backend = OpenAIBackend(
        OpenAISettings(base_url=server.base_url, model="bench", trust_env=False),
        api_key=None,
    )
    try:
        query = exemplar_query().model_copy(update={"request_id": "q1"})
        reply = Worker("w1", backend).handle(query)
    finally:
        backend.close()
    assert reply.valid, reply.fallback_reason
    assert reply.decision is query.offered[0]
    assert reply.reasoning.perception and reply.reasoning.feasibility
    assert backend.start_format() is RequestFormat.JSON_SCHEMA  # nothing refused
    assert server.requests == 1


def test_requests_wait_out_their_delay_side_by_side() -> None:
    server = ModelServer(0, delay_s=1.0)  # ample for four threads to connect
    body = {"model": "bench", "messages": [{"role": "user", "content": "x"}]}
    codes: list[int] = []

    def ask() -> None:
        with httpx.Client(base_url=server.base_url, trust_env=False) as client:
            codes.append(client.post("/chat/completions", json=body).status_code)

    threads = [threading.Thread(target=ask) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(10.0)
    server.close()
    assert codes == [200] * 4
    assert server.peak_concurrent == 4


def test_an_answer_names_the_first_offered_decision_in_any_format() -> None:
    schema = {"properties": {"decision": {"enum": ["CREEP", "HOLD"]}}}
    strict = {"type": "json_schema", "json_schema": {"schema": schema}}
    for fmt, decision in (
        (strict, "CREEP"),
        ({"type": "json_object", "schema": schema}, "CREEP"),
        (None, "HOLD"),
    ):
        answer = answer_for({"model": "m", "response_format": fmt})
        assert answer["choices"][0]["finish_reason"] == "stop"
        assert f'"decision": "{decision}"' in answer["choices"][0]["message"]["content"]


def test_a_broken_request_gets_a_400_not_a_dead_server(server: ModelServer) -> None:
    with httpx.Client(base_url=server.base_url, trust_env=False) as client:
        bad = client.post("/chat/completions", content=b"{not json")
        wrong = client.post("/completions", json={})
        good = client.post("/chat/completions", json={"model": "m"})
    assert (bad.status_code, wrong.status_code, good.status_code) == (400, 404, 200)
