"""The openai backend against a scripted OpenAI-protocol server on loopback.

Every case ends in a valid decision or in HOLD with the reason recorded,
within the query's deadline, and the API key appears in no log line, no
captured output and no reply.
"""

from __future__ import annotations

import email.utils
import json
import logging
import time
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import pytest
import structlog

from schemas.codec import encode
from schemas.llm import Decision, DecisionReply, SceneQuery
from services.slow_llm.backend import RequestFormat
from services.slow_llm.cache import ResponseCache
from services.slow_llm.config import OpenAISettings
from services.slow_llm.openai_backend import OpenAIBackend
from services.slow_llm.worker import Worker
from tests.unit.slow_llm.openai_server import Reply, ScriptedServer, chat, error
from tests.unit.slow_llm.scenes import BROKEN_DOWN, query

KEY = "sk-test-" + "S3CRETKEY" * 4
"""The API key; it must never leak."""

GOOD = {
    "perception": "P1 blocks my lane; the oncoming lane is empty.",
    "feasibility": [{"option": "OVERTAKE_LEFT", "feasible": True, "reason": "clear"}],
    "decision": "OVERTAKE_LEFT",
    "rationale": "P1 will not move; the oncoming lane is clear.",
}
GOOD_TEXT = json.dumps(GOOD)


class Harness:
    """Runs queries through a Worker with an OpenAIBackend per server."""

    def __init__(self, tmp_path: Path) -> None:
        self.tmp_path = tmp_path
        self.replies: list[DecisionReply] = []
        self.backends: list[OpenAIBackend] = []
        self.servers: list[ScriptedServer] = []

    def server(self, script: Any) -> ScriptedServer:
        server = ScriptedServer(script)
        self.servers.append(server)
        return server

    def backend(
        self, base_url: str, cache: ResponseCache | None = None, **settings: Any
    ) -> OpenAIBackend:
        values = {
            "backoff_base_s": 0.05,
            "backoff_max_s": 0.2,
            "trust_env": False,  # loopback only, whatever proxy the machine has
            **settings,
        }
        backend = OpenAIBackend(
            OpenAISettings(base_url=base_url, model="scripted-model", **values),
            api_key=KEY,
            cache=cache,
        )
        self.backends.append(backend)
        return backend

    def ask(
        self,
        backend: OpenAIBackend,
        q: SceneQuery | None = None,
        *,
        deadline_s: float = 5.0,
    ) -> DecisionReply:
        q = q or query([BROKEN_DOWN])
        q = q.model_copy(update={"deadline_s": deadline_s})
        worker = Worker("w-test", backend, reply_margin_s=0.1)
        reply = worker.handle(q)
        self.replies.append(reply)
        return reply

    def close(self) -> None:
        for backend in self.backends:
            backend.close()
        for server in self.servers:
            server.close()


@pytest.fixture
def harness(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, capfd: pytest.CaptureFixture[str]
) -> Iterator[Harness]:
    capture = structlog.testing.LogCapture()
    saved = structlog.get_config()
    structlog.configure(
        processors=[capture],
        wrapper_class=structlog.make_filtering_bound_logger(logging.DEBUG),
        cache_logger_on_first_use=False,
    )
    caplog.set_level(logging.DEBUG)
    h = Harness(tmp_path)
    try:
        yield h
    finally:
        h.close()
        structlog.configure(**saved)
    out, err = capfd.readouterr()
    assert capture.entries or h.replies  # something was logged or answered
    for entry in capture.entries:
        assert KEY not in repr(entry)
    assert KEY not in caplog.text
    assert KEY not in out + err
    for reply in h.replies:
        assert KEY not in reply.model_dump_json()
        assert KEY.encode() not in encode(reply)
    # the key did go to the server, in the header and nowhere else
    for server in h.servers:
        for headers, body in server.requests:
            assert headers.get("Authorization") == f"Bearer {KEY}"
            assert KEY not in json.dumps(body)


def test_valid_answer(harness: Harness) -> None:
    server = harness.server([chat(GOOD_TEXT)])
    reply = harness.ask(harness.backend(server.base_url))
    assert reply.valid and reply.decision is Decision.OVERTAKE_LEFT
    assert reply.fallback_reason is None
    assert reply.backend == "openai" and reply.model == "scripted-model"
    assert (reply.prompt_tokens, reply.completion_tokens) == (900, 120)
    assert "P1 blocks my lane" in reply.reasoning.perception
    assert "[system]" in reply.prompt and reply.scene_text in reply.prompt
    [(_, body)] = server.requests
    assert body["response_format"]["type"] == "json_schema"
    assert body["response_format"]["json_schema"]["strict"] is True
    schema = body["response_format"]["json_schema"]["schema"]
    assert schema["properties"]["decision"]["enum"] == [
        d.value for d in query([BROKEN_DOWN]).offered
    ]
    assert body["temperature"] == 0 and body["stream"] is False
    assert body["max_tokens"] == 512 and body["seed"] == 0


def test_429_then_valid_honours_retry_after(harness: Harness) -> None:
    server = harness.server(
        [error(429, "slow down", retry_after="0.3"), chat(GOOD_TEXT)]
    )
    start = time.monotonic()
    reply = harness.ask(harness.backend(server.base_url))
    assert reply.valid and reply.decision is Decision.OVERTAKE_LEFT
    assert len(server.requests) == 2
    assert time.monotonic() - start >= 0.3  # it waited as asked before retrying
    assert server.formats() == ["json_schema", "json_schema"]


def test_retry_after_ms_and_503_then_valid(harness: Harness) -> None:
    server = harness.server(
        [Reply(503, {"error": "busy"}, {"retry-after-ms": "50"}), chat(GOOD_TEXT)]
    )
    reply = harness.ask(harness.backend(server.base_url))
    assert reply.valid and len(server.requests) == 2


def test_a_500_then_valid_is_retried(harness: Harness) -> None:
    server = harness.server([error(500, "internal error"), chat(GOOD_TEXT)])
    reply = harness.ask(harness.backend(server.base_url))
    assert reply.valid and server.formats() == ["json_schema", "json_schema"]


def test_persistent_500_ends_in_hold_with_the_reason(harness: Harness) -> None:
    server = harness.server([error(500, "internal error")])
    backend = harness.backend(server.base_url)
    reply = harness.ask(backend)
    assert reply.decision is Decision.HOLD and not reply.valid
    assert "HTTP 500" in reply.fallback_reason
    assert len(server.requests) <= backend.settings.max_attempts


def test_retry_after_past_the_deadline_gives_up_at_once(harness: Harness) -> None:
    server = harness.server([error(429, "rate limited", retry_after="30")])
    start = time.monotonic()
    reply = harness.ask(harness.backend(server.base_url), deadline_s=5.0)
    assert reply.decision is Decision.HOLD and not reply.valid
    assert "asks to wait 30.0 s" in reply.fallback_reason
    assert len(server.requests) == 1
    assert time.monotonic() - start < 4.0


def test_quota_429_is_not_retried(harness: Harness) -> None:
    server = harness.server(
        [
            Reply(
                429,
                {
                    "error": {
                        "message": "You exceeded your quota",
                        "code": "insufficient_quota",
                    }
                },
            )
        ]
    )
    reply = harness.ask(harness.backend(server.base_url))
    assert reply.decision is Decision.HOLD and "quota" in reply.fallback_reason
    assert len(server.requests) == 1


@pytest.mark.parametrize("status", [401, 403])
def test_auth_refusal_is_not_retried_and_the_echoed_key_is_redacted(
    harness: Harness, status: int
) -> None:
    server = harness.server([error(status, f"Incorrect API key provided: {KEY}")])
    reply = harness.ask(harness.backend(server.base_url))
    assert reply.decision is Decision.HOLD and not reply.valid
    assert f"HTTP {status}" in reply.fallback_reason
    assert "[redacted]" in reply.fallback_reason
    assert len(server.requests) == 1


def test_slower_than_the_deadline(harness: Harness) -> None:
    server = harness.server([Reply(delay_s=3.0, body=chat(GOOD_TEXT).body)])
    start = time.monotonic()
    reply = harness.ask(harness.backend(server.base_url), deadline_s=0.8)
    elapsed = time.monotonic() - start
    assert reply.decision is Decision.HOLD and not reply.valid
    assert "deadline" in reply.fallback_reason
    assert elapsed < 2.5  # it did not wait for the server's 3 s


def test_a_dripping_server_cannot_stretch_the_deadline(harness: Harness) -> None:
    # each byte arrives well within the read timeout; only the total is late
    server = harness.server([Reply(body=chat(GOOD_TEXT).body, drip_s=0.05)])
    start = time.monotonic()
    reply = harness.ask(
        harness.backend(server.base_url, read_timeout_s=1.0), deadline_s=1.0
    )
    assert reply.decision is Decision.HOLD and "deadline" in reply.fallback_reason
    assert time.monotonic() - start < 2.5


def test_no_server_listening(harness: Harness) -> None:
    server = harness.server([chat(GOOD_TEXT)])
    url = server.base_url
    server.close()
    reply = harness.ask(harness.backend(url), deadline_s=1.5)
    assert reply.decision is Decision.HOLD and not reply.valid
    assert (
        "ConnectError" in reply.fallback_reason or "deadline" in reply.fallback_reason
    )


def test_malformed_json_everywhere_ends_in_hold(harness: Harness) -> None:
    server = harness.server([chat('{"perception": "P1 blocks", "decision": "OVERT')])
    reply = harness.ask(harness.backend(server.base_url))
    assert reply.decision is Decision.HOLD and not reply.valid
    assert "no JSON answer and no final decision line" in reply.fallback_reason
    # each JSON format was judged ignored, then the text answer was parsed
    assert server.formats() == [
        "json_schema",
        "json_object_schema",
        "json_object",
        "text",
    ]


def test_a_body_that_is_not_json(harness: Harness) -> None:
    server = harness.server([Reply(body=b"<html>502 Bad Gateway</html>")])
    reply = harness.ask(harness.backend(server.base_url))
    assert reply.decision is Decision.HOLD and "not JSON" in reply.fallback_reason


def test_valid_json_naming_a_decision_not_offered(harness: Harness) -> None:
    q = query([BROKEN_DOWN])
    assert Decision.LANE_CHANGE_LEFT not in q.offered
    server = harness.server(
        [chat(json.dumps({**GOOD, "decision": "LANE_CHANGE_LEFT"}))]
    )
    reply = harness.ask(harness.backend(server.base_url), q)
    assert reply.decision is Decision.HOLD and not reply.valid
    assert (
        reply.fallback_reason
        == "the answer names LANE_CHANGE_LEFT, which was not offered"
    )
    assert "P1 blocks my lane" in reply.reasoning.perception  # its reasoning is kept
    assert len(server.requests) == 1


def test_truncated_answer(harness: Harness) -> None:
    server = harness.server([chat('{"perception": "P1 blocks my la', finish="length")])
    reply = harness.ask(harness.backend(server.base_url))
    assert reply.decision is Decision.HOLD and not reply.valid
    assert "cut off at the token limit" in reply.fallback_reason
    assert len(server.requests) == 1


def test_thinking_is_stripped(harness: Harness) -> None:
    text = '<think>Maybe {"decision": "PROCEED"}? No.</think>\n' + GOOD_TEXT
    server = harness.server([chat(text)])
    reply = harness.ask(harness.backend(server.base_url))
    assert reply.valid and reply.decision is Decision.OVERTAKE_LEFT


def test_model_refusal_is_recorded(harness: Harness) -> None:
    server = harness.server([chat(None, refusal="I cannot help with driving.")])
    reply = harness.ask(harness.backend(server.base_url))
    assert reply.decision is Decision.HOLD
    assert "the model refused" in reply.fallback_reason


# -- the ways servers refuse a request format -------------------------------------


def _refuses(formats: set[str], refusal: Reply, answer: Reply):
    def script(n: int, body: dict[str, Any]) -> Reply:
        fmt = body.get("response_format")
        name = (
            "text"
            if fmt is None
            else ("json_object_schema" if "schema" in fmt else "json_object")
            if fmt["type"] == "json_object"
            else fmt["type"]
        )
        return refusal if name in formats else answer

    return script


REFUSALS = {
    "400": error(400, "response_format json_schema is not supported"),
    "422": error(422, "unprocessable entity"),
    "404": error(404, "unknown field"),
    "500-naming-the-format": error(500, "failed to compile json_schema grammar"),
    "500-twice": error(500, "internal server error"),
    "200-with-error-body": Reply(body={"error": {"message": "bad response_format"}}),
    "200-ignoring-the-format": chat("Sure! The car should overtake."),
}


@pytest.mark.parametrize("how", list(REFUSALS))
def test_each_way_of_refusing_a_format_moves_on_and_is_remembered(
    harness: Harness, how: str
) -> None:
    server = harness.server(_refuses({"json_schema"}, REFUSALS[how], chat(GOOD_TEXT)))
    backend = harness.backend(server.base_url)
    reply = harness.ask(backend)
    assert reply.valid and reply.decision is Decision.OVERTAKE_LEFT
    assert server.formats()[-1] == "json_object_schema"
    assert set(server.formats()[:-1]) == {"json_schema"}
    assert backend.start_format() is RequestFormat.JSON_OBJECT_SCHEMA
    # the next query starts with what worked
    n = len(server.requests)
    assert harness.ask(backend).valid
    assert server.formats()[n:] == ["json_object_schema"]


def test_a_server_that_only_takes_text(harness: Harness) -> None:
    json_formats = {"json_schema", "json_object_schema", "json_object"}
    server = harness.server(
        _refuses(
            json_formats,
            chat("I will not write JSON."),
            chat("The oncoming lane is clear, so I pass.\nFINAL: OVERTAKE_LEFT"),
        )
    )
    backend = harness.backend(server.base_url)
    reply = harness.ask(backend)
    assert reply.valid and reply.decision is Decision.OVERTAKE_LEFT
    assert server.formats() == [
        "json_schema",
        "json_object_schema",
        "json_object",
        "text",
    ]
    assert backend.start_format() is RequestFormat.TEXT


def test_every_format_refused(harness: Harness) -> None:
    server = harness.server([error(400, "bad request")])
    reply = harness.ask(harness.backend(server.base_url))
    assert reply.decision is Decision.HOLD and not reply.valid
    assert "HTTP 400" in reply.fallback_reason
    assert len(server.requests) == 4


def test_max_completion_tokens_and_extra_body(harness: Harness) -> None:
    server = harness.server([chat(GOOD_TEXT)])
    backend = harness.backend(
        server.base_url,
        max_tokens_field="max_completion_tokens",
        extra_body={"top_k": 1},
        formats=["json_object", "text"],
    )
    assert harness.ask(backend).valid
    [(_, body)] = server.requests
    assert body["max_completion_tokens"] == 512 and "max_tokens" not in body
    assert body["top_k"] == 1
    assert body["response_format"] == {"type": "json_object"}


# -- the response cache -----------------------------------------------------------


def test_cache_repeats_an_answer_exactly_without_asking(harness: Harness) -> None:
    path = harness.tmp_path / "cache.sqlite"
    server = harness.server([chat(GOOD_TEXT)])
    first = harness.ask(harness.backend(server.base_url, cache=ResponseCache(path)))
    assert first.valid and not first.cache_hit
    # a new process (new backend, same file) gets the same answer from the cache
    again = harness.ask(harness.backend(server.base_url, cache=ResponseCache(path)))
    assert again.cache_hit and again.decision is first.decision
    assert again.reasoning == first.reasoning
    assert (again.prompt_tokens, again.completion_tokens) == (900, 120)
    assert len(server.requests) == 1
    # a different scene is a different key
    other = query([BROKEN_DOWN], red=0.9, signal=True)
    assert not harness.ask(
        harness.backend(server.base_url, cache=ResponseCache(path)), other
    ).cache_hit
    assert len(server.requests) == 2


def test_cache_keeps_no_failures(harness: Harness) -> None:
    cache = ResponseCache(harness.tmp_path / "cache.sqlite")
    server = harness.server([error(500, "down"), error(500, "down"), chat(GOOD_TEXT)])
    backend = harness.backend(server.base_url, cache=cache, max_attempts=2)
    assert not harness.ask(backend).valid
    assert len(cache) == 0
    reply = harness.ask(backend)
    assert reply.valid and not reply.cache_hit and len(cache) == 1


def test_a_broken_cache_file_is_survived(harness: Harness) -> None:
    path = harness.tmp_path / "cache.sqlite"
    cache = ResponseCache(path)
    cache.close()  # every later read and write fails
    server = harness.server([chat(GOOD_TEXT)])
    reply = harness.ask(harness.backend(server.base_url, cache=cache))
    assert reply.valid and not reply.cache_hit
    assert cache.errors >= 2


def test_workers_serving_the_same_model_share_the_cache(harness: Harness) -> None:
    path = harness.tmp_path / "cache.sqlite"
    a = harness.server([chat(GOOD_TEXT)])
    b = harness.server([chat(json.dumps({**GOOD, "decision": "HOLD"}))])
    first = harness.ask(harness.backend(a.base_url, cache=ResponseCache(path)))
    second = harness.ask(harness.backend(b.base_url, cache=ResponseCache(path)))
    assert second.cache_hit and second.decision is first.decision
    assert not b.requests


def test_retry_after_as_an_http_date(harness: Harness) -> None:
    when = email.utils.format_datetime(
        datetime.now(UTC) + timedelta(seconds=1), usegmt=True
    )
    server = harness.server([error(429, "later", retry_after=when), chat(GOOD_TEXT)])
    reply = harness.ask(harness.backend(server.base_url))
    assert reply.valid and len(server.requests) == 2
