"""A scripted OpenAI-protocol server on loopback for backend tests.

Real HTTP (``http.server`` in a thread on 127.0.0.1, a free port): each
request to ``/v1/chat/completions`` is answered by the next step of a
script (the last step repeats), and every request is recorded with its
headers and JSON body, so tests can check what the client sent.
"""

from __future__ import annotations

import http.server
import json
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

__all__ = ["Reply", "ScriptedServer", "chat", "error"]


@dataclass(frozen=True)
class Reply:
    """One scripted response."""

    status: int = 200
    body: Any = None
    """A JSON value, or bytes sent as they are."""
    headers: dict[str, str] = field(default_factory=dict)
    delay_s: float = 0.0
    """Wait this long before answering."""
    drip_s: float = 0.0
    """Send the body one byte at a time, this long apart."""


def chat(
    content: str | None,
    *,
    finish: str = "stop",
    prompt_tokens: int = 900,
    completion_tokens: int = 120,
    refusal: str | None = None,
) -> Reply:
    """A 200 chat.completion carrying ``content``."""
    message: dict[str, Any] = {"role": "assistant", "content": content}
    if refusal is not None:
        message["refusal"] = refusal
    return Reply(
        body={
            "id": "chatcmpl-1",
            "object": "chat.completion",
            "model": "scripted",
            "choices": [{"index": 0, "message": message, "finish_reason": finish}],
            "usage": {
                "prompt_tokens": prompt_tokens,
                "completion_tokens": completion_tokens,
                "total_tokens": prompt_tokens + completion_tokens,
            },
        }
    )


def error(status: int, message: str, **headers: str) -> Reply:
    """An OpenAI-style error response."""
    return Reply(
        status=status,
        body={"error": {"message": message, "type": "invalid_request_error"}},
        headers={k.replace("_", "-"): v for k, v in headers.items()},
    )


Script = Sequence[Reply] | Callable[[int, dict[str, Any]], Reply]


class ScriptedServer:
    """Serves ``script`` until closed; ``requests`` holds what arrived."""

    def __init__(self, script: Script) -> None:
        self.script = script
        self.requests: list[tuple[dict[str, str], dict[str, Any]]] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        owner = self

        class Handler(http.server.BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, format: str, *args: Any) -> None:
                pass

            def do_POST(self) -> None:
                length = int(self.headers.get("Content-Length") or 0)
                raw = self.rfile.read(length)
                try:
                    body = json.loads(raw)
                except ValueError:
                    body = {"_raw": raw.decode("utf-8", "replace")}
                with owner._lock:
                    n = len(owner.requests)
                    owner.requests.append((dict(self.headers.items()), body))
                reply = owner._step(n, body)
                if self.path != "/v1/chat/completions":
                    reply = error(404, f"no route {self.path}")
                owner._stop.wait(reply.delay_s)
                data = (
                    reply.body
                    if isinstance(reply.body, bytes)
                    else json.dumps(reply.body).encode()
                )
                try:
                    self.send_response(reply.status)
                    self.send_header("Content-Type", "application/json")
                    self.send_header("Content-Length", str(len(data)))
                    for key, value in reply.headers.items():
                        self.send_header(key, value)
                    self.end_headers()
                    if reply.drip_s > 0:
                        for i in range(len(data)):
                            if owner._stop.wait(reply.drip_s):
                                return
                            self.wfile.write(data[i : i + 1])
                            self.wfile.flush()
                    else:
                        self.wfile.write(data)
                except (BrokenPipeError, ConnectionResetError):
                    pass

        self._httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self._httpd.daemon_threads = True
        self._thread = threading.Thread(
            target=self._httpd.serve_forever,
            kwargs={"poll_interval": 0.02},
            daemon=True,
        )
        self._thread.start()

    def _step(self, n: int, body: dict[str, Any]) -> Reply:
        if callable(self.script):
            return self.script(n, body)
        return self.script[min(n, len(self.script) - 1)]

    @property
    def base_url(self) -> str:
        host, port = self._httpd.server_address[:2]
        return f"http://{host}:{port}/v1"

    def formats(self) -> list[str]:
        """The request format of each request so far."""
        out = []
        for _, body in self.requests:
            fmt = body.get("response_format")
            if fmt is None:
                out.append("text")
            elif fmt["type"] == "json_object":
                out.append("json_object_schema" if "schema" in fmt else "json_object")
            else:
                out.append(fmt["type"])
        return out

    def wait_for_requests(self, n: int, timeout_s: float = 5.0) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                if len(self.requests) >= n:
                    return True
            time.sleep(0.01)
        return False

    def close(self) -> None:
        self._stop.set()
        self._httpd.shutdown()
        self._httpd.server_close()
        self._thread.join(5.0)

    def __enter__(self) -> ScriptedServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
