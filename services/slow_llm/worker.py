"""The worker's core: one SceneQuery in, one DecisionReply out.

For each query it encodes the scene (:mod:`~services.slow_llm.encoder`),
builds the prompt (:mod:`~services.slow_llm.prompt`), asks its backend
within the query's deadline, reads and validates the answer
(:mod:`~services.slow_llm.answer`) and counts what happened. It never
raises for a bad answer: a late, malformed or unoffered one becomes HOLD
with the reason in ``fallback_reason``. Transport-free: the service
(:mod:`~services.slow_llm.service`) puts it behind the bus.
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable
from typing import Any

from schemas.llm import Decision, DecisionReply, ReasoningTrace, SceneQuery
from services.common.log import RateLimiter, get_logger
from services.slow_llm.answer import Verdict, parse_answer, validate
from services.slow_llm.backend import Backend, BackendAnswer
from services.slow_llm.encoder import describe, render
from services.slow_llm.prompt import build_prompt

__all__ = ["Worker", "WorkerStats"]

_log = get_logger(__name__)

MIN_BUDGET_S = 0.05
"""Least time a backend is given, even for a query that is nearly due."""


class WorkerStats:
    """Counters of one worker (thread-safe): what its log summary reports."""

    def __init__(self, window: int = 2048) -> None:
        self._lock = threading.Lock()
        self.requests = 0
        self.fallbacks = 0
        self.cache_hits = 0
        self.backend_errors = 0
        self.prompt_tokens = 0
        self.completion_tokens = 0
        self.decisions: collections.Counter[str] = collections.Counter()
        self.reasons: collections.Counter[str] = collections.Counter()
        self._latencies: collections.deque[float] = collections.deque(maxlen=window)

    def record(self, reply: DecisionReply, answer: BackendAnswer) -> None:
        with self._lock:
            self.requests += 1
            self.decisions[reply.decision.value] += 1
            if not reply.valid:
                self.fallbacks += 1
                self.reasons[(reply.fallback_reason or "")[:60]] += 1
            if reply.cache_hit:
                self.cache_hits += 1
            if answer.error is not None:
                self.backend_errors += 1
            self.prompt_tokens += reply.prompt_tokens
            self.completion_tokens += reply.completion_tokens
            self._latencies.append(reply.latency_s)

    def summary(self) -> dict[str, Any]:
        """Counts so far and latency over the recent window (milliseconds)."""
        with self._lock:
            lat = sorted(self._latencies)
            out: dict[str, Any] = {
                "requests": self.requests,
                "fallbacks": self.fallbacks,
                "cache_hits": self.cache_hits,
                "backend_errors": self.backend_errors,
                "prompt_tokens": self.prompt_tokens,
                "completion_tokens": self.completion_tokens,
                "decisions": dict(self.decisions),
                "fallback_reasons": dict(self.reasons.most_common(5)),
            }
        if lat:
            out["latency_ms"] = {
                "mean": round(1000 * sum(lat) / len(lat), 1),
                "p50": round(1000 * lat[len(lat) // 2], 1),
                "p95": round(1000 * lat[min(len(lat) - 1, int(0.95 * len(lat)))], 1),
                "max": round(1000 * lat[-1], 1),
            }
        return out


class Worker:
    """Answers queries with one backend; safe to call from several threads."""

    def __init__(
        self,
        worker_id: str,
        backend: Backend,
        *,
        reply_margin_s: float = 0.25,
        max_deadline_s: float = 60.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.worker_id = worker_id
        self.backend = backend
        self.reply_margin_s = reply_margin_s
        self.max_deadline_s = max_deadline_s
        self.stats = WorkerStats()
        self._clock = clock
        self._warn = RateLimiter(1.0)

    def handle(self, query: SceneQuery) -> DecisionReply:
        """The reply to ``query``, due before its deadline."""
        start = self._clock()
        budget_s = min(query.deadline_s, self.max_deadline_s) - self.reply_margin_s
        deadline = start + max(budget_s, MIN_BUDGET_S)
        scene = describe(query)
        scene_text = render(scene)
        prompt = build_prompt(query, scene_text)
        try:
            answer = self.backend.answer(prompt, scene, deadline)
        except Exception as exc:  # a backend bug must not cost the reply
            _log.exception("backend raised", request_id=query.request_id)
            answer = BackendAnswer(None, error=f"backend error: {type(exc).__name__}")
        verdict = self._verdict(answer, query)
        reply = DecisionReply(
            request_id=query.request_id,
            worker_id=self.worker_id,
            decision=verdict.decision,
            reasoning=verdict.reasoning,
            valid=verdict.valid,
            fallback_reason=verdict.fallback_reason,
            backend=self.backend.name,
            model=self.backend.model,
            latency_s=max(0.0, self._clock() - start),
            prompt_tokens=answer.prompt_tokens,
            completion_tokens=answer.completion_tokens,
            cache_hit=answer.cache_hit,
            scene_text=scene_text,
            prompt=prompt.text if self.backend.sends_prompt else "",
        )
        self.stats.record(reply, answer)
        _log.debug(
            "answered",
            request_id=query.request_id,
            decision=reply.decision.value,
            valid=reply.valid,
            fallback_reason=reply.fallback_reason,
            latency_ms=round(1000 * reply.latency_s, 1),
            cache_hit=reply.cache_hit,
            format=answer.request_format.value,
            attempts=answer.attempts,
            tokens=reply.prompt_tokens + reply.completion_tokens,
        )
        if not reply.valid:
            allowed, held = self._warn.allow("fallback")
            if allowed:
                _log.warning(
                    "answer replaced by HOLD",
                    request_id=query.request_id,
                    reason=reply.fallback_reason,
                    suppressed=held,
                )
        return reply

    @staticmethod
    def _verdict(answer: BackendAnswer, query: SceneQuery) -> Verdict:
        if answer.text is None:
            return Verdict(
                Decision.HOLD,
                False,
                answer.error or "the backend gave no answer",
                ReasoningTrace(),
            )
        verdict = validate(parse_answer(answer.text), query.offered)
        if not verdict.valid and answer.finish_reason == "length":
            reason = (
                f"the answer was cut off at the token limit ({verdict.fallback_reason})"
            )
            return Verdict(verdict.decision, False, reason, verdict.reasoning)
        return verdict

    def close(self) -> None:
        self.backend.close()
