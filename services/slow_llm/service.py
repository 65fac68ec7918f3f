"""The worker behind the bus: its queryable, its liveliness token, its counters.

``lead/v1/llm/worker/<id>`` is served by a pool of ``concurrency`` threads
with no backlog: a query beyond that gets an ``overloaded`` error reply at
once, so the caller retries elsewhere instead of waiting in a queue that
grows (DESIGN §3.1). The liveliness token ``lead/v1/llm/alive/<id>`` is
declared after the queryable, so a worker is announced only once it can
answer, and withdrawn first on shutdown, so callers stop picking it before
it stops answering; queries that still arrive get ``shutting_down``.
"""

from __future__ import annotations

from typing import Any

from schemas.topics import LLM_ALIVE, LLM_WORKER
from services.common.bus import Bus
from services.common.log import get_logger
from services.slow_llm.worker import Worker

__all__ = ["WorkerService"]

_log = get_logger(__name__)


class WorkerService:
    """Serves one :class:`Worker` on a bus until :meth:`close`."""

    def __init__(self, bus: Bus, worker: Worker, *, concurrency: int = 1) -> None:
        self.bus = bus
        self.worker = worker
        self.concurrency = concurrency
        self.server = bus.serve(
            LLM_WORKER,
            worker.handle,
            id=worker.worker_id,
            workers=concurrency,
            backlog=0,
        )
        self.token = bus.declare_token(LLM_ALIVE, id=worker.worker_id)
        self._closed = False

    @property
    def busy_replies(self) -> int:
        """Queries refused because every slot was taken."""
        return self.bus.counters.get(f"overloaded/{self.server.key}")

    def summary(self) -> dict[str, Any]:
        """The worker's counters plus the transport's view of its queries."""
        return {
            "worker_id": self.worker.worker_id,
            "backend": self.worker.backend.name,
            "model": self.worker.backend.model,
            **self.worker.stats.summary(),
            "busy_replies": self.busy_replies,
            "bad_requests": self.bus.counters.get(f"bad_request/{self.server.key}"),
        }

    def close(self) -> None:
        """Withdraw the token, refuse new queries, finish admitted ones."""
        if self._closed:
            return
        self._closed = True
        self.token.close()
        self.server.close()
        self.worker.close()
        _log.info("worker stopped", **self.summary())
