"""The ``openai`` backend: any OpenAI-compatible ``/chat/completions`` server.

OpenAI, vLLM, Ollama (``/v1``) and llama.cpp's server all speak the same
protocol but differ in what they accept and in how they refuse it
(``research/llm_driving.md`` §2, §3). This client:

- asks in the most constrained format first and steps down the ladder
  :class:`~services.slow_llm.backend.RequestFormat` (json_schema strict,
  json_object with the schema, json_object, plain text) whenever a server
  refuses a format, whatever the shape of the refusal: a 4xx, a 5xx that
  names the format or repeats, a 200 carrying an error object, or a 200
  whose content ignores the format; it remembers per server the format
  that worked and starts there next time;
- retries 408, 429, 5xx and transport errors with exponential backoff
  (0.5 s doubling to 8 s, jittered, as openai-python does), honouring
  ``retry-after-ms`` / ``Retry-After`` when they fit the deadline; never
  retries 401 or 403, nor a 429 for exhausted quota;
- enforces a hard deadline per query with ``asyncio.timeout`` around the
  whole exchange, because httpx's read timeout only bounds the silence
  between two chunks, not the total time;
- reads the API key from the environment, sends it only in the
  ``Authorization`` header, and redacts it from every error text it keeps
  or logs;
- reports ``finish_reason`` so a truncated answer is recognised;
- answers from, and stores into, the sqlite response cache.

The HTTP work runs on one asyncio loop in a thread of its own; worker
threads call :meth:`OpenAIBackend.answer`, which blocks until the answer
or the deadline.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import email.utils
import enum
import json
import random
import threading
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any

import httpx

from services.common.log import get_logger
from services.slow_llm.answer import find_json_object, strip_thinking
from services.slow_llm.backend import BackendAnswer, RequestFormat
from services.slow_llm.cache import CachedAnswer, ResponseCache, cache_key
from services.slow_llm.config import OpenAISettings
from services.slow_llm.encoder import Scene
from services.slow_llm.prompt import SCHEMA_NAME, Prompt

__all__ = ["LADDER", "OpenAIBackend", "redact"]

_log = get_logger(__name__)

LADDER: tuple[RequestFormat, ...] = (
    RequestFormat.JSON_SCHEMA,
    RequestFormat.JSON_OBJECT_SCHEMA,
    RequestFormat.JSON_OBJECT,
    RequestFormat.TEXT,
)
"""Request formats, most constrained first."""

_FORMAT_WORDS = (
    "response_format",
    "json_schema",
    "json_object",
    "schema",
    "grammar",
    "structured",
    "format",
)
"""Words by which an error text shows that the request format was refused."""

_QUOTA_WORDS = ("insufficient_quota", "quota", "billing")
_BODY_SNIPPET = 300
"""Characters of an error body kept in a reason."""


def redact(text: str, secret: str | None) -> str:
    """``text`` with every occurrence of ``secret`` replaced."""
    if secret:
        text = text.replace(secret, "[redacted]")
    return text


class _Kind(enum.Enum):
    ANSWER = "answer"
    REFUSED = "refused"  # this format is refused: try the next one
    FAILED = "failed"  # no answer this time: stop


@dataclass
class _Outcome:
    kind: _Kind
    reason: str = ""
    answer: BackendAnswer | None = None


@dataclass
class _Exchange:
    """What happened so far for one query (read when the deadline hits)."""

    attempts: int = 0
    last: str = ""
    refused: list[str] = field(default_factory=list)


def _retry_after_s(response: httpx.Response) -> float | None:
    """The server's requested wait, from ``retry-after-ms`` or ``Retry-After``."""
    ms = response.headers.get("retry-after-ms")
    if ms is not None:
        try:
            return max(0.0, float(ms) / 1000.0)
        except ValueError:
            pass
    value = response.headers.get("retry-after")
    if value is None:
        return None
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    if when.tzinfo is None:
        when = when.replace(tzinfo=UTC)
    return max(0.0, (when - datetime.now(UTC)).total_seconds())


def _mentions(text: str, words: tuple[str, ...]) -> bool:
    lower = text.lower()
    return any(w in lower for w in words)


class OpenAIBackend:
    """A chat-completions client for one server and model."""

    name = "openai"
    sends_prompt = True

    def __init__(
        self,
        settings: OpenAISettings,
        *,
        api_key: str | None,
        cache: ResponseCache | None = None,
        seed: int = 0,
    ) -> None:
        self.settings = settings
        self.model = settings.model
        self.server = settings.base_url.rstrip("/")
        self._key = api_key or None
        self._cache = cache
        self._rng = random.Random(seed)
        self._start: dict[str, int] = {}
        """Per server: the ladder rung that last worked."""
        self._start_lock = threading.Lock()
        self._last_format = RequestFormat(settings.formats[-1])
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(
            target=self._loop.run_forever, name="openai-backend", daemon=True
        )
        self._thread.start()
        headers = {"Content-Type": "application/json"}
        if self._key:
            headers["Authorization"] = f"Bearer {self._key}"

        async def make_client() -> httpx.AsyncClient:
            return httpx.AsyncClient(
                base_url=self.server,
                headers=headers,
                timeout=httpx.Timeout(
                    settings.read_timeout_s, connect=settings.connect_timeout_s
                ),
                trust_env=settings.trust_env,
            )

        self._client = self._run(make_client(), 10.0)
        self._closed = False

    def _run(self, coro: Any, timeout_s: float) -> Any:
        return asyncio.run_coroutine_threadsafe(coro, self._loop).result(timeout_s)

    # -- public ----------------------------------------------------------------
    def start_format(self) -> RequestFormat:
        """The format the next query tries first for this server."""
        with self._start_lock:
            return LADDER[self._start.get(self.server, 0)]

    def answer(self, prompt: Prompt, scene: Scene, deadline_s: float) -> BackendAnswer:
        """Ask the server; returns by ``deadline_s`` (monotonic) at the latest."""
        if self._closed:
            return BackendAnswer(None, error="the backend is closed")
        exchange = _Exchange()
        budget_s = deadline_s - time.monotonic()
        if budget_s <= 0:
            return BackendAnswer(None, error="no time left before the deadline")
        future = asyncio.run_coroutine_threadsafe(
            self._bounded(prompt, deadline_s, exchange), self._loop
        )
        try:
            return future.result(timeout=budget_s + 0.5)
        except concurrent.futures.TimeoutError:
            future.cancel()
            return self._late(budget_s, exchange)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self._run(self._client.aclose(), 5.0)
        except Exception:
            _log.debug("closing the http client failed")
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(5.0)
        if not self._thread.is_alive():
            self._loop.close()

    # -- the exchange ------------------------------------------------------------
    def _late(self, budget_s: float, exchange: _Exchange) -> BackendAnswer:
        last = f"; last: {exchange.last}" if exchange.last else ""
        return BackendAnswer(
            None,
            error=f"no answer within the {budget_s:.1f} s deadline "
            f"({exchange.attempts} request(s){last})",
            attempts=exchange.attempts,
        )

    async def _bounded(
        self, prompt: Prompt, deadline_s: float, exchange: _Exchange
    ) -> BackendAnswer:
        budget_s = deadline_s - time.monotonic()
        try:
            async with asyncio.timeout(budget_s):
                return await self._ladder(prompt, deadline_s, exchange)
        except TimeoutError:
            return self._late(budget_s, exchange)

    def _settings_for_key(self) -> dict[str, Any]:
        s = self.settings
        return {
            "temperature": s.temperature,
            "seed": s.seed,
            "max_tokens": s.max_tokens,
            "extra_body": s.extra_body,
        }

    def _key_for(self, prompt: Prompt, fmt: RequestFormat) -> str:
        return cache_key(
            model=self.model,
            messages=prompt.messages(),
            request_format=f"{fmt.value}:{json.dumps(prompt.schema, sort_keys=True)}"
            if fmt is not RequestFormat.TEXT
            else fmt.value,
            settings=self._settings_for_key(),
        )

    async def _ladder(
        self, prompt: Prompt, deadline_s: float, exchange: _Exchange
    ) -> BackendAnswer:
        allowed = [f for f in LADDER if f.value in self.settings.formats]
        with self._start_lock:
            start = LADDER[self._start.get(self.server, 0)]
        rungs = [f for f in allowed if LADDER.index(f) >= LADDER.index(start)]
        if not rungs:
            rungs = allowed[-1:]
        if self._cache is not None:
            for fmt in rungs:
                hit = self._cache.get(self._key_for(prompt, fmt))
                if hit is not None:
                    return BackendAnswer(
                        hit.content,
                        request_format=fmt,
                        finish_reason=hit.finish_reason,
                        cache_hit=True,
                        prompt_tokens=hit.prompt_tokens,
                        completion_tokens=hit.completion_tokens,
                    )
        for fmt in rungs:
            outcome = await self._one_format(prompt, fmt, deadline_s, exchange)
            if outcome.kind is _Kind.ANSWER:
                assert outcome.answer is not None
                with self._start_lock:
                    self._start[self.server] = LADDER.index(fmt)
                if self._cache is not None and outcome.answer.text is not None:
                    self._cache.put(
                        self._key_for(prompt, fmt),
                        self.model,
                        fmt.value,
                        CachedAnswer(
                            outcome.answer.text,
                            outcome.answer.finish_reason,
                            outcome.answer.prompt_tokens,
                            outcome.answer.completion_tokens,
                        ),
                    )
                return outcome.answer
            if outcome.kind is _Kind.FAILED:
                return BackendAnswer(
                    None,
                    error=outcome.reason,
                    request_format=fmt,
                    attempts=exchange.attempts,
                )
            exchange.refused.append(f"{fmt.value}: {outcome.reason}")
            _log.info(
                "request format refused; trying the next",
                server=self.server,
                format=fmt.value,
                reason=outcome.reason,
            )
        return BackendAnswer(
            None,
            error="the server refused every request format ("
            + "; ".join(exchange.refused)
            + ")",
            attempts=exchange.attempts,
        )

    def _body(self, prompt: Prompt, fmt: RequestFormat) -> dict[str, Any]:
        s = self.settings
        body: dict[str, Any] = {
            "model": self.model,
            "messages": prompt.messages(),
            "temperature": s.temperature,
            "stream": False,
            s.max_tokens_field: s.max_tokens,
        }
        if s.seed is not None:
            body["seed"] = s.seed
        if fmt is RequestFormat.JSON_SCHEMA:
            body["response_format"] = {
                "type": "json_schema",
                "json_schema": {
                    "name": SCHEMA_NAME,
                    "strict": True,
                    "schema": prompt.schema,
                },
            }
        elif fmt is RequestFormat.JSON_OBJECT_SCHEMA:
            body["response_format"] = {"type": "json_object", "schema": prompt.schema}
        elif fmt is RequestFormat.JSON_OBJECT:
            body["response_format"] = {"type": "json_object"}
        for key, value in s.extra_body.items():
            body.setdefault(key, value)
        return body

    def _backoff_s(self, retry: int) -> float:
        s = self.settings
        base = min(s.backoff_base_s * 2.0**retry, s.backoff_max_s)
        return base * self._rng.uniform(0.75, 1.0)

    async def _one_format(
        self,
        prompt: Prompt,
        fmt: RequestFormat,
        deadline_s: float,
        exchange: _Exchange,
    ) -> _Outcome:
        """Ask in one format until an answer, a refusal or a failure."""
        s = self.settings
        body = self._body(prompt, fmt)
        last_fmt = fmt is RequestFormat.TEXT or fmt is self._last_format
        server_errors = 0
        for retry in range(s.max_retries + 1):
            if exchange.attempts >= s.max_attempts:
                return _Outcome(
                    _Kind.FAILED,
                    f"gave up after {exchange.attempts} requests; "
                    f"last: {exchange.last}",
                )
            exchange.attempts += 1
            wait_s: float | None = None
            try:
                response = await self._client.post("/chat/completions", json=body)
            except httpx.TimeoutException as exc:
                exchange.last = f"{type(exc).__name__} (no data in time)"
            except httpx.HTTPError as exc:
                exchange.last = redact(f"{type(exc).__name__}: {exc}", self._key)
            else:
                status = response.status_code
                text = redact(response.text[:_BODY_SNIPPET], self._key)
                exchange.last = (
                    f"HTTP {status}: {text}" if status != 200 else "HTTP 200"
                )
                _log.debug(
                    "chat completion",
                    server=self.server,
                    format=fmt.value,
                    status=status,
                    attempt=exchange.attempts,
                )
                if status == 200:
                    return self._read_ok(response, fmt, exchange)
                if status in (401, 403):
                    return _Outcome(
                        _Kind.FAILED,
                        f"the server refused the credentials (HTTP {status}): {text}",
                    )
                if status == 429 and _mentions(text, _QUOTA_WORDS):
                    return _Outcome(
                        _Kind.FAILED,
                        f"the account's quota is exhausted (HTTP 429): {text}",
                    )
                if status in (408, 429):
                    wait_s = _retry_after_s(response)
                elif status >= 500:
                    server_errors += 1
                    if not last_fmt and (
                        _mentions(text, _FORMAT_WORDS) or server_errors >= 2
                    ):
                        return _Outcome(_Kind.REFUSED, f"HTTP {status}: {text}")
                    wait_s = _retry_after_s(response)
                else:  # other 4xx: the request itself is unacceptable
                    if not last_fmt:
                        return _Outcome(_Kind.REFUSED, f"HTTP {status}: {text}")
                    return _Outcome(_Kind.FAILED, f"HTTP {status}: {text}")
            if retry == s.max_retries:
                break
            delay = self._backoff_s(retry) if wait_s is None else wait_s
            remaining = deadline_s - time.monotonic()
            if wait_s is not None and (
                wait_s > s.retry_after_max_s or wait_s >= remaining
            ):
                return _Outcome(
                    _Kind.FAILED,
                    f"{exchange.last}; the server asks to wait {wait_s:.1f} s, "
                    f"past the deadline",
                )
            if delay >= remaining:
                break
            await asyncio.sleep(delay)
        return _Outcome(_Kind.FAILED, f"no answer after retries; last: {exchange.last}")

    def _read_ok(
        self, response: httpx.Response, fmt: RequestFormat, exchange: _Exchange
    ) -> _Outcome:
        """A 200 reply: an answer, a disguised refusal, or garbage."""
        last_fmt = fmt is RequestFormat.TEXT or fmt is self._last_format
        try:
            data = response.json()
        except ValueError:
            reason = "HTTP 200 with a body that is not JSON"
            return _Outcome(_Kind.FAILED if last_fmt else _Kind.REFUSED, reason)
        if not isinstance(data, dict):
            return _Outcome(
                _Kind.FAILED if last_fmt else _Kind.REFUSED,
                "HTTP 200 with a body that is not a JSON object",
            )
        choices = data.get("choices")
        if not isinstance(choices, list) or not choices:
            error = data.get("error")
            detail = (
                redact(json.dumps(error)[:_BODY_SNIPPET], self._key) if error else ""
            )
            reason = f"HTTP 200 with an error instead of choices: {detail}".rstrip(": ")
            exchange.last = reason
            return _Outcome(_Kind.FAILED if last_fmt else _Kind.REFUSED, reason)
        choice = choices[0] if isinstance(choices[0], dict) else {}
        message = (
            choice.get("message") if isinstance(choice.get("message"), dict) else {}
        )
        finish = str(choice.get("finish_reason") or "")
        refusal = message.get("refusal")
        if isinstance(refusal, str) and refusal:
            return _Outcome(
                _Kind.FAILED, redact(f"the model refused: {refusal[:200]}", self._key)
            )
        content = message.get("content")
        if not isinstance(content, str):
            content = ""
        usage = data.get("usage") if isinstance(data.get("usage"), dict) else {}
        answer = BackendAnswer(
            content,
            request_format=fmt,
            finish_reason=finish,
            prompt_tokens=_count(usage.get("prompt_tokens")),
            completion_tokens=_count(usage.get("completion_tokens")),
            attempts=exchange.attempts,
        )
        # a JSON format the server honoured yields a JSON answer; anything
        # else means the format was ignored (llama.cpp's silent no-op)
        if (
            fmt is not RequestFormat.TEXT
            and finish != "length"
            and not last_fmt
            and find_json_object(strip_thinking(content)) is None
        ):
            return _Outcome(
                _Kind.REFUSED,
                "HTTP 200 but the content ignores the format (no JSON answer)",
            )
        return _Outcome(_Kind.ANSWER, answer=answer)


def _count(value: Any) -> int:
    return value if isinstance(value, int) and value >= 0 else 0
