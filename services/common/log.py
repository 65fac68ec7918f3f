"""Structured logging, set up once per process in ``main``.

People get a console renderer; machines get one JSON object per line
(``--log-json``). Every record carries the service name. Libraries only
call :func:`get_logger`; they never configure logging or print.
"""

from __future__ import annotations

import logging
import sys
import threading
import time
from typing import Any

import structlog

__all__ = ["RateLimiter", "configure_logging", "get_logger"]


def configure_logging(service: str, *, json: bool = False, level: str = "info") -> None:
    """Configure structlog (and stdlib logging of libraries) for this process."""
    numeric = logging.getLevelNamesMapping().get(level.upper())
    if numeric is None:
        raise ValueError(f"unknown log level {level!r}")
    renderer: Any = (
        structlog.processors.JSONRenderer()
        if json
        else structlog.dev.ConsoleRenderer(colors=sys.stderr.isatty())
    )
    structlog.configure(
        processors=[
            structlog.contextvars.merge_contextvars,
            structlog.processors.add_log_level,
            structlog.processors.TimeStamper(fmt="iso", utc=True),
            structlog.processors.format_exc_info,
            renderer,
        ],
        wrapper_class=structlog.make_filtering_bound_logger(numeric),
        logger_factory=_StderrLogger,
        cache_logger_on_first_use=False,
    )
    structlog.contextvars.bind_contextvars(service=service)
    logging.basicConfig(level=max(numeric, logging.WARNING), stream=sys.stderr)


class _StderrLogger:
    """Writes each line to ``sys.stderr`` as it is *now* (not the stream
    current when logging was configured, which a test harness or a caller
    may since have closed or swapped)."""

    def __init__(self, *args: Any) -> None:
        self._lock = threading.Lock()

    def msg(self, message: str) -> None:
        with self._lock:
            print(message, file=sys.stderr, flush=True)

    log = debug = info = warning = warn = error = critical = exception = fatal = msg


def get_logger(name: str) -> Any:
    """A structlog logger named after the calling module."""
    return structlog.get_logger(name)


class RateLimiter:
    """Allows one event per key per interval and counts the ones it held back.

    Used so a flood of bad payloads costs one log line per source per second.
    """

    def __init__(self, interval_s: float = 1.0) -> None:
        self._interval_s = interval_s
        self._last: dict[str, float] = {}
        self._held: dict[str, int] = {}
        self._lock = threading.Lock()

    def allow(self, key: str) -> tuple[bool, int]:
        """(may log now, how many were suppressed since the last allowed one)."""
        now = time.monotonic()
        with self._lock:
            last = self._last.get(key)
            if last is not None and now - last < self._interval_s:
                self._held[key] = self._held.get(key, 0) + 1
                return False, 0
            self._last[key] = now
            return True, self._held.pop(key, 0)
