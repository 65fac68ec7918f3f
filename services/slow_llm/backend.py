"""What a worker asks a backend, and the offline ``rule`` backend.

A backend turns one prompt (and the scene behind it) into the raw text of
an answer, or says why it has none; the worker reads and validates that
text the same way whatever produced it (:mod:`services.slow_llm.answer`).
"""

from __future__ import annotations

import enum
import json
from dataclasses import dataclass
from typing import Protocol

from services.slow_llm.encoder import Scene
from services.slow_llm.prompt import Prompt
from services.slow_llm.rule import BACKEND_NAME, MODEL_NAME, reason

__all__ = ["Backend", "BackendAnswer", "RequestFormat", "RuleBackend"]


class RequestFormat(enum.StrEnum):
    """How an answer was asked for, most constrained first
    (``research/llm_driving.md`` §3, §5.1)."""

    JSON_SCHEMA = "json_schema"
    """``response_format`` json_schema, strict, in OpenAI's nested form."""
    JSON_OBJECT_SCHEMA = "json_object_schema"
    """``response_format`` json_object carrying the schema (llama.cpp takes it)."""
    JSON_OBJECT = "json_object"
    """``response_format`` json_object alone."""
    TEXT = "text"
    """No ``response_format``: free text, parsed for the decision."""
    RULE = "rule"
    """Not a request: the rule-based stand-in answered."""


@dataclass(frozen=True)
class BackendAnswer:
    """A backend's raw result for one query."""

    text: str | None
    """The answer's text, or None when there is none."""
    error: str | None = None
    """Why there is no answer (deadline, HTTP error, ...)."""
    request_format: RequestFormat = RequestFormat.TEXT
    finish_reason: str = ""
    cache_hit: bool = False
    prompt_tokens: int = 0
    completion_tokens: int = 0
    attempts: int = 0
    """HTTP requests made for it (0 for a cache hit or the rule backend)."""


class Backend(Protocol):
    """Anything that answers prompts; used from several threads at once."""

    name: str
    """``rule`` or ``openai`` (DecisionReply.backend)."""
    model: str
    """What produced the answer (DecisionReply.model)."""
    sends_prompt: bool
    """Whether the prompt goes to a model (it is then kept in the reply)."""

    def answer(self, prompt: Prompt, scene: Scene, deadline_s: float) -> BackendAnswer:
        """Answer by ``deadline_s`` (``time.monotonic()`` clock), never later."""
        ...

    def close(self) -> None: ...


class RuleBackend:
    """The deterministic rule-based stand-in (not a language model)."""

    name = BACKEND_NAME
    model = MODEL_NAME
    sends_prompt = False

    def answer(self, prompt: Prompt, scene: Scene, deadline_s: float) -> BackendAnswer:
        answer = reason(scene, prompt.offered)
        return BackendAnswer(
            text=json.dumps(answer, ensure_ascii=False),
            request_format=RequestFormat.RULE,
            finish_reason="stop",
        )

    def close(self) -> None:
        pass
