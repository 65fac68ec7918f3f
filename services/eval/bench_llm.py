"""LLM worker throughput for ``lead bench``: a model server that answers
after a fixed delay, and the arbiter's client driving workers at saturation.

``python -m services.eval.bench_llm --port P [--delay-s 0.3]`` serves the
OpenAI ``/v1/chat/completions`` protocol on 127.0.0.1 from a thread per
connection, so any number of requests wait out their delay at once, as at
a hosted model. Each answer is a valid structured decision (the JSON
object of the request's schema, naming its first offered decision), so
workers take it on the first request format and nothing falls back.

:func:`saturate` keeps exactly one query in flight per worker (each runs
at concurrency 1) through :class:`~services.arbiter.workers.WorkerClient`,
replacing every answered query at once, and counts answers per second.
"""

from __future__ import annotations

import argparse
import http.server
import itertools
import json
import threading
import time
from typing import Any

from services.eval.bench_report import LlmSample

__all__ = ["DELAY_S", "ModelServer", "answer_for", "saturate", "serve_main"]

DELAY_S = 0.3
"""Answer time of the model server (a remote model's order of magnitude)."""


def answer_for(body: dict[str, Any]) -> dict[str, Any]:
    """The chat.completion answering one request body (any request format)."""
    schema: dict[str, Any] = {}
    fmt = body.get("response_format") or {}
    if fmt.get("type") == "json_schema":
        schema = (fmt.get("json_schema") or {}).get("schema") or {}
    elif fmt.get("type") == "json_object":
        schema = fmt.get("schema") or {}
    ids = (((schema.get("properties") or {}).get("decision") or {}).get("enum")) or [
        "HOLD"
    ]
    decision = str(ids[0])
    content = {
        "perception": "The obstacle ahead stands still in the ego lane.",
        "feasibility": [
            {"option": str(i), "feasible": i == decision, "reason": "benchmark"}
            for i in ids
        ],
        "decision": decision,
        "rationale": "The first offered decision, as the benchmark server answers.",
    }
    return {
        "id": "chatcmpl-bench",
        "object": "chat.completion",
        "created": int(time.time()),
        "model": str(body.get("model", "bench")),
        "choices": [
            {
                "index": 0,
                "message": {"role": "assistant", "content": json.dumps(content)},
                "finish_reason": "stop",
            }
        ],
        "usage": {"prompt_tokens": 900, "completion_tokens": 120, "total_tokens": 1020},
    }


class ModelServer:
    """The OpenAI-protocol server on 127.0.0.1 (a thread per connection).

    ``requests`` counts the chat completions answered; ``peak_concurrent``
    is the most that were waiting out their delay at the same time.
    """

    def __init__(self, port: int = 0, delay_s: float = DELAY_S) -> None:
        self.delay_s = delay_s
        self.requests = 0
        self.peak_concurrent = 0
        self._waiting = 0
        self._lock = threading.Lock()
        self._httpd = http.server.ThreadingHTTPServer(
            ("127.0.0.1", port), self._handler()
        )
        self._httpd.daemon_threads = True
        self._thread = threading.Thread(
            target=self._httpd.serve_forever,
            kwargs={"poll_interval": 0.05},
            daemon=True,
        )
        self._thread.start()

    @property
    def base_url(self) -> str:
        host, port = self._httpd.server_address[:2]
        return f"http://{host}:{port}/v1"

    def _enter(self) -> None:
        with self._lock:
            self._waiting += 1
            self.peak_concurrent = max(self.peak_concurrent, self._waiting)

    def _leave(self) -> None:
        with self._lock:
            self._waiting -= 1
            self.requests += 1

    def _handler(self) -> type[http.server.BaseHTTPRequestHandler]:
        server = self

        class Handler(http.server.BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, format: str, *args: Any) -> None:
                pass

            def do_POST(self) -> None:
                arrived = time.monotonic()
                length = int(self.headers.get("Content-Length") or 0)
                raw = self.rfile.read(length)
                status, reply = 200, None
                if self.path.rstrip("/") != "/v1/chat/completions":
                    status = 404
                    reply = {"error": {"message": f"no route {self.path}"}}
                else:
                    try:
                        reply = answer_for(json.loads(raw))
                    except (ValueError, AttributeError, TypeError) as exc:
                        status = 400
                        reply = {"error": {"message": f"bad request: {exc}"}}
                server._enter()
                try:
                    time.sleep(max(0.0, server.delay_s - (time.monotonic() - arrived)))
                finally:
                    server._leave()
                data = json.dumps(reply).encode()
                try:
                    self.send_response(status)
                    self.send_header("Content-Type", "application/json")
                    self.send_header("Content-Length", str(len(data)))
                    self.end_headers()
                    self.wfile.write(data)
                except (BrokenPipeError, ConnectionResetError):
                    pass

        return Handler

    def close(self) -> None:
        self._httpd.shutdown()
        self._httpd.server_close()
        self._thread.join(5.0)


def serve_main(argv: list[str] | None = None) -> int:
    """Serve until SIGTERM/SIGINT."""
    from services.common.cli import Shutdown

    parser = argparse.ArgumentParser(prog="python -m services.eval.bench_llm")
    parser.add_argument("--port", type=int, required=True)
    parser.add_argument("--delay-s", type=float, default=DELAY_S)
    args = parser.parse_args(argv)
    shutdown = Shutdown()
    shutdown.install()
    server = ModelServer(args.port, args.delay_s)
    print(f"llm server ready on 127.0.0.1:{args.port}", flush=True)
    shutdown.wait()
    server.close()
    return 0


def _subset_client(bus: Any, workers: frozenset[str]) -> Any:
    """The arbiter's :class:`~services.arbiter.workers.WorkerClient`, asking
    only ``workers`` (other live workers are left alone)."""
    from services.arbiter.workers import WorkerClient

    class SubsetClient(WorkerClient):
        def live(self) -> frozenset[str]:
            return super().live() & workers

    return SubsetClient(bus)


def saturate(
    bus: Any, workers: frozenset[str], duration_s: float, tag: str
) -> LlmSample:
    """Keep one query in flight per worker of ``workers`` for ``duration_s``.

    Queries go through the arbiter's client on ``bus``; each answered one
    is replaced at once. Answers count when they arrive within the window,
    and the rate is taken up to the last of them; the queries still in
    flight when it closes are waited for, not counted.
    """
    from services.slow_llm.prompt import exemplar_query

    client = _subset_client(bus, workers)
    try:
        deadline = time.monotonic() + 10.0
        while client.live() != workers:
            if time.monotonic() > deadline:
                raise RuntimeError(
                    f"workers {sorted(workers - client.live())} are not alive"
                )
            time.sleep(0.01)
        base = exemplar_query()
        counter = itertools.count()

        def submit() -> Any:
            query = base.model_copy(update={"request_id": f"{tag}-{next(counter)}"})
            return client.submit(query)

        started = time.monotonic()
        end = started + duration_s
        last = started
        inflight = [submit() for _ in workers]
        answered = failed = 0
        latency: list[float] = []
        while True:
            now = time.monotonic()
            for k, c in enumerate(inflight):
                if c is None or not c.poll():
                    continue
                if c.finished_at is not None and c.finished_at <= end:
                    if c.reply is not None and c.reply.valid:
                        answered += 1
                        latency.append(c.latency_s)
                        last = max(last, c.finished_at)
                    else:
                        failed += 1
                inflight[k] = submit() if now < end else None
            if now >= end and all(c is None for c in inflight):
                break
            if now > end + 15.0:
                failed += sum(c is not None for c in inflight)
                break
            time.sleep(0.002)
    finally:
        client.close()
    # up to the last answer counted: a window cut mid-answer does not bias the rate
    return LlmSample(
        workers=len(workers),
        answered=answered,
        failed=failed,
        elapsed_s=last - started,
        latency_s=latency,
    )


if __name__ == "__main__":
    raise SystemExit(serve_main())
