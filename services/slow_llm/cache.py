"""A sqlite response cache, so a run with a real model repeats exactly.

Keyed by a SHA-256 of (model, the full messages, the request format and
the sampling settings): the same prompt sent the same way gets the same
answer back without asking a server again. The server's address is not
part of the key, so workers on several hosts serving the same model share
answers, and a repeated run hits the cache whichever worker a query
reaches. Only answers are
stored (a 200 reply with content), never errors or timeouts, so a flaky
server cannot poison a later run. Safe for several worker threads (one
connection behind a lock) and for several processes (sqlite WAL).
"""

from __future__ import annotations

import hashlib
import json
import sqlite3
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = ["CachedAnswer", "ResponseCache", "cache_key"]

_SCHEMA = """
CREATE TABLE IF NOT EXISTS answers (
    key TEXT PRIMARY KEY,
    model TEXT NOT NULL,
    format TEXT NOT NULL,
    content TEXT NOT NULL,
    finish_reason TEXT NOT NULL,
    prompt_tokens INTEGER NOT NULL,
    completion_tokens INTEGER NOT NULL,
    created_s REAL NOT NULL
)
"""


@dataclass(frozen=True)
class CachedAnswer:
    """One stored answer."""

    content: str
    finish_reason: str
    prompt_tokens: int
    completion_tokens: int


def cache_key(
    *,
    model: str,
    messages: list[dict[str, str]],
    request_format: str,
    settings: dict[str, Any],
) -> str:
    """The hash that identifies one request."""
    blob = json.dumps(
        {
            "model": model,
            "messages": messages,
            "format": request_format,
            "settings": settings,
        },
        sort_keys=True,
        ensure_ascii=False,
    )
    return hashlib.sha256(blob.encode("utf-8")).hexdigest()


class ResponseCache:
    """The cache file; ``get``/``put`` never raise on a broken database."""

    def __init__(self, path: Path | str) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._db = sqlite3.connect(
            str(self.path), check_same_thread=False, timeout=5.0, isolation_level=None
        )
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute(_SCHEMA)
        self.errors = 0
        """Reads or writes that failed (logged by the caller's counters)."""

    def get(self, key: str) -> CachedAnswer | None:
        try:
            with self._lock:
                row = self._db.execute(
                    "SELECT content, finish_reason, prompt_tokens, completion_tokens"
                    " FROM answers WHERE key = ?",
                    (key,),
                ).fetchone()
        except sqlite3.Error:
            self.errors += 1
            return None
        return None if row is None else CachedAnswer(*row)

    def put(
        self, key: str, model: str, request_format: str, answer: CachedAnswer
    ) -> None:
        try:
            with self._lock:
                self._db.execute(
                    "INSERT OR REPLACE INTO answers VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                    (
                        key,
                        model,
                        request_format,
                        answer.content,
                        answer.finish_reason,
                        answer.prompt_tokens,
                        answer.completion_tokens,
                        time.time(),
                    ),
                )
        except sqlite3.Error:
            self.errors += 1

    def __len__(self) -> int:
        with self._lock:
            return int(self._db.execute("SELECT COUNT(*) FROM answers").fetchone()[0])

    def close(self) -> None:
        with self._lock:
            self._db.close()
