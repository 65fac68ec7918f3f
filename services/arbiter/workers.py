"""The arbiter's side of the LLM workers: who is alive, whom to ask, retries.

Zenoh balances nothing (``research/zenoh.md`` §2), so the caller does:

- the live set comes from the workers' liveliness tokens
  (``Bus.watch(LLM_ALIVE)``; a killed worker vanishes within milliseconds,
  a hung one only times out);
- each query goes to the live worker with the fewest queries in flight
  (ties: the smallest id, so a given live set always picks the same one);
- an empty reply (the worker died mid-query), an error reply, a busy reply
  (``overloaded``) or a timeout moves the query to another live worker,
  ``retries`` times at most, within the query's wall-clock deadline;
- a reply whose ``request_id`` is not the query's is ignored and counted
  (a late duplicate), and the first reply to a query wins.

Nothing here blocks the caller: :meth:`WorkerClient.submit` sends and
returns a :class:`Consultation`, :meth:`Consultation.poll` looks at it
(and sends the retry from the caller's own thread, never from a transport
callback). Only :meth:`Consultation.wait` blocks, for the declared
lockstep wait of DESIGN §4.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from schemas.llm import DecisionReply, SceneQuery
from schemas.topics import LLM_ALIVE, LLM_WORKER
from services.arbiter.config import WorkerClientConfig
from services.common.bus import Bus, PendingReply
from services.common.errors import (
    BadReply,
    NoReply,
    QueryError,
    QueryRejected,
    QueryTimeout,
)
from services.common.log import get_logger

__all__ = ["Attempt", "Consultation", "WorkerClient", "pick_worker"]

_log = get_logger(__name__)


def pick_worker(
    live: frozenset[str] | set[str],
    outstanding: dict[str, int],
    exclude: set[str] | frozenset[str] = frozenset(),
) -> str | None:
    """The live worker with the fewest queries in flight (ties: smallest id)."""
    candidates = sorted(w for w in live if w not in exclude)
    if not candidates:
        return None
    return min(candidates, key=lambda w: (outstanding.get(w, 0), w))


@dataclass
class Attempt:
    """One worker asked once."""

    worker_id: str
    pending: PendingReply[DecisionReply] | None
    """None when the transport refused to send it."""
    sent_at: float
    outcome: str = ""
    """``ok`` or why it failed (empty while in flight)."""


@dataclass
class Consultation:
    """One query and its attempts; finished once it has a reply or gave up."""

    query: SceneQuery
    started_at: float
    deadline_at: float
    client: WorkerClient
    attempts: list[Attempt] = field(default_factory=list)
    reply: DecisionReply | None = None
    failure: str | None = None
    finished_at: float | None = None
    _wake: threading.Event = field(default_factory=threading.Event)

    @property
    def request_id(self) -> str:
        return self.query.request_id

    @property
    def worker_id(self) -> str:
        return self.attempts[-1].worker_id if self.attempts else ""

    @property
    def done(self) -> bool:
        return self.finished_at is not None

    @property
    def latency_s(self) -> float:
        end = self.finished_at if self.finished_at is not None else time.monotonic()
        return end - self.started_at

    def poll(self) -> bool:
        """Advance without blocking (retry, give up); True once finished."""
        return self.client.advance(self)

    def wait(self, until: float) -> bool:
        """Block until finished or the monotonic time ``until``; True if finished."""
        while not self.poll():
            remaining = min(until, self.deadline_at) - time.monotonic()
            if remaining <= 0:
                return self.poll()
            self._wake.wait(min(remaining, 0.05))
            self._wake.clear()
        return True


class WorkerClient:
    """Asks LLM workers over a :class:`Bus`, balanced and with one retry."""

    def __init__(
        self,
        bus: Bus,
        cfg: WorkerClientConfig | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.bus = bus
        self.cfg = cfg or WorkerClientConfig()
        self._clock = clock
        self._lock = threading.Lock()
        self._outstanding: dict[str, int] = {}
        self.counters = {
            "queries": 0,
            "attempts": 0,
            "retries": 0,
            "answered": 0,
            "failed": 0,
            "busy": 0,
            "empty": 0,
            "errors": 0,
            "timeouts": 0,
            "mismatched": 0,
        }
        self.watch = bus.watch(LLM_ALIVE, on_change=self._on_change)

    def _on_change(self, worker_id: str, alive: bool) -> None:
        _log.info("worker " + ("up" if alive else "gone"), worker=worker_id)

    def live(self) -> frozenset[str]:
        """Ids of the workers whose liveliness token is present."""
        return self.watch.alive()

    def outstanding(self) -> dict[str, int]:
        with self._lock:
            return dict(self._outstanding)

    # -- sending -------------------------------------------------------------------
    def submit(self, query: SceneQuery) -> Consultation:
        """Send ``query`` to the best live worker; never blocks."""
        now = self._clock()
        c = Consultation(
            query=query,
            started_at=now,
            deadline_at=now + self.cfg.query_deadline_s,
            client=self,
        )
        self.counters["queries"] += 1
        if not self._send(c):
            self._finish(c, failure="no live worker")
        return c

    def _send(self, c: Consultation) -> bool:
        tried = {a.worker_id for a in c.attempts}
        worker = pick_worker(self.live(), self.outstanding(), tried)
        if worker is None:
            return False
        timeout = min(self.cfg.attempt_timeout_s, c.deadline_at - self._clock())
        if timeout <= 0.01:
            return False
        with self._lock:
            self._outstanding[worker] = self._outstanding.get(worker, 0) + 1
        try:
            pending = self.bus.request(
                LLM_WORKER, c.query, timeout_s=timeout, id=worker
            )
        except Exception as exc:  # a transport that refuses the request
            with self._lock:
                self._outstanding[worker] -= 1
            _log.warning("query not sent", worker=worker, error=str(exc))
            self.counters["errors"] += 1
            c.attempts.append(Attempt(worker, None, self._clock(), f"not sent: {exc}"))
            return True
        attempt = Attempt(worker, pending, self._clock())
        c.attempts.append(attempt)
        self.counters["attempts"] += 1

        def finished(_: PendingReply[DecisionReply], w: str = worker) -> None:
            with self._lock:
                self._outstanding[w] = max(self._outstanding.get(w, 1) - 1, 0)
            c._wake.set()

        pending.add_done_callback(finished)
        return True

    # -- receiving -------------------------------------------------------------------
    def advance(self, c: Consultation) -> bool:
        """Look at the newest attempt; retry or give up when it failed."""
        if c.done:
            return True
        attempt = c.attempts[-1]
        now = self._clock()
        if attempt.pending is not None and not attempt.pending.done():
            if now < c.deadline_at:
                return False
            attempt.outcome = "deadline"
            self.counters["timeouts"] += 1
            self._finish(c, failure=f"no answer within {self.cfg.query_deadline_s:g} s")
            return True
        reason = self._outcome(c, attempt)
        if reason is None:
            return True
        retries = len(c.attempts) - 1
        if retries < self.cfg.retries and now < c.deadline_at and self._send(c):
            self.counters["retries"] += 1
            _log.info(
                "query moved to another worker",
                request=c.request_id,
                failed=attempt.worker_id,
                reason=reason,
                to=c.worker_id,
            )
            return False
        self._finish(c, failure=f"{attempt.worker_id}: {reason}")
        return True

    def _outcome(self, c: Consultation, attempt: Attempt) -> str | None:
        """Finish ``c`` on a good reply (None), else the attempt's failure."""
        if attempt.pending is None:
            return attempt.outcome
        try:
            reply = attempt.pending.result(timeout_s=0.0)
        except QueryRejected as exc:
            busy = exc.kind == "overloaded"
            self.counters["busy" if busy else "errors"] += 1
            attempt.outcome = "busy" if busy else f"error: {exc.reason}"
            return attempt.outcome
        except NoReply:
            self.counters["empty"] += 1
            attempt.outcome = "empty reply"
            return attempt.outcome
        except QueryTimeout:
            self.counters["timeouts"] += 1
            attempt.outcome = "timeout"
            return attempt.outcome
        except (BadReply, QueryError) as exc:
            self.counters["errors"] += 1
            attempt.outcome = f"bad reply: {exc}"
            return attempt.outcome
        if reply.request_id != c.request_id:
            self.counters["mismatched"] += 1
            attempt.outcome = f"reply for {reply.request_id!r} ignored"
            return attempt.outcome
        attempt.outcome = "ok"
        c.reply = reply
        self.counters["answered"] += 1
        c.finished_at = self._clock()
        c._wake.set()
        return None

    def _finish(self, c: Consultation, *, failure: str) -> None:
        c.failure = failure
        c.finished_at = self._clock()
        self.counters["failed"] += 1
        _log.warning("query unanswered", request=c.request_id, reason=failure)
        c._wake.set()

    def close(self) -> None:
        self.watch.close()
