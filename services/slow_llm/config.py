"""Settings of an LLM worker (defaults here only; YAML, --set and flags override)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, field_validator

from services.common.config import ServiceConfig

__all__ = ["OpenAISettings", "WorkerConfig", "default_cache_path"]

_FORMATS = ("json_schema", "json_object_schema", "json_object", "text")


def default_cache_path() -> Path:
    """``$XDG_CACHE_HOME/lead/llm-responses.sqlite`` (``~/.cache`` by default)."""
    root = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(root) / "lead" / "llm-responses.sqlite"


class OpenAISettings(ServiceConfig):
    """An OpenAI-compatible chat-completions server."""

    base_url: str = Field(
        default="http://127.0.0.1:8080/v1",
        description="API root; requests go to <base_url>/chat/completions",
    )
    model: str = Field(default="default", min_length=1)
    api_key_env: str = Field(
        default="OPENAI_API_KEY",
        description="environment variable holding the API key (unset: no key)",
    )
    max_tokens: int = Field(default=512, ge=16, le=32768)
    max_tokens_field: Literal["max_tokens", "max_completion_tokens"] = "max_tokens"
    temperature: float = Field(default=0.0, ge=0.0, le=2.0)
    seed: int | None = 0
    formats: list[str] = Field(
        default_factory=lambda: list(_FORMATS),
        min_length=1,
        description="request formats to try, in ladder order",
    )
    max_attempts: int = Field(
        default=8, ge=1, description="HTTP requests per query, all formats together"
    )
    max_retries: int = Field(
        default=3, ge=0, description="retries of one format on 408/429/5xx"
    )
    connect_timeout_s: float = Field(default=5.0, gt=0.0)
    read_timeout_s: float = Field(
        default=60.0, gt=0.0, description="silence allowed between two chunks"
    )
    backoff_base_s: float = Field(default=0.5, gt=0.0)
    backoff_max_s: float = Field(default=8.0, gt=0.0)
    retry_after_max_s: float = Field(
        default=120.0, gt=0.0, description="longer Retry-After waits are not honoured"
    )
    trust_env: bool = Field(
        default=True, description="honour HTTP(S)_PROXY / NO_PROXY and .netrc"
    )
    extra_body: dict[str, Any] = Field(
        default_factory=dict, description="extra request fields (server-specific)"
    )

    @field_validator("formats")
    @classmethod
    def _known_formats(cls, value: list[str]) -> list[str]:
        unknown = [f for f in value if f not in _FORMATS]
        if unknown:
            raise ValueError(f"unknown formats {unknown}; choose from {list(_FORMATS)}")
        return [f for f in _FORMATS if f in value]


class WorkerConfig(ServiceConfig):
    """One LLM worker."""

    backend: Literal["rule", "openai"] = "rule"
    concurrency: int = Field(
        default=1, ge=1, le=256, description="queries answered at once; more get busy"
    )
    reply_margin_s: float = Field(
        default=0.25,
        ge=0.0,
        description="answer this long before the query's deadline",
    )
    max_deadline_s: float = Field(
        default=60.0, gt=0.0, description="cap on a query's own deadline"
    )
    summary_interval_s: float = Field(
        default=30.0, gt=0.0, description="how often the counters are logged"
    )
    cache: bool = Field(default=True, description="use the response cache (openai)")
    cache_path: Path | None = Field(
        default=None, description="response cache file (default: the user cache)"
    )
    openai: OpenAISettings = Field(default_factory=OpenAISettings)
