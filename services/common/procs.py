"""Child processes of a run (router, services, agents) that never outlive it.

Each child gets its own process group and a log file; :meth:`stop_all`
sends SIGTERM, waits, then SIGKILLs stragglers, so an evaluation or a test
leaves no process behind, even when interrupted.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO

__all__ = ["Child", "ProcessGroup"]


@dataclass
class Child:
    name: str
    proc: subprocess.Popen[bytes]
    log_path: Path
    log: IO[bytes]


class ProcessGroup:
    """Starts ``lead`` commands as children and stops them all on exit."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.children: list[Child] = []

    def start_lead(
        self, name: str, *args: str, env: dict[str, str] | None = None
    ) -> Child:
        """Run ``python -m services.lead ARGS``, output in ``<log_dir>/<name>.log``."""
        return self.start(name, [sys.executable, "-m", "services.lead", *args], env=env)

    def start(
        self, name: str, argv: list[str], env: dict[str, str] | None = None
    ) -> Child:
        log_path = self.log_dir / f"{name}.log"
        log = open(log_path, "wb")  # noqa: SIM115 - closed in stop_all
        proc = subprocess.Popen(
            argv,
            stdout=log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=True,
            env={**os.environ, **(env or {})},
        )
        child = Child(name, proc, log_path, log)
        self.children.append(child)
        return child

    def wait_ready(self, child: Child, marker: str, timeout_s: float = 60.0) -> None:
        """Wait for ``marker`` in the child's log; raise if it dies or times out."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                text = child.log_path.read_text(errors="replace")
            except OSError:
                text = ""
            if marker in text:
                return
            if child.proc.poll() is not None:
                raise RuntimeError(
                    f"{child.name} exited ({child.proc.returncode}); "
                    f"see {child.log_path}:\n{text[-2000:]}"
                )
            time.sleep(0.05)
        raise RuntimeError(
            f"{child.name} not ready after {timeout_s:.0f} s; see {child.log_path}"
        )

    def alive(self) -> list[str]:
        return [c.name for c in self.children if c.proc.poll() is None]

    def stop_all(self, grace_s: float = 5.0) -> None:
        """SIGTERM every child, wait up to ``grace_s``, SIGKILL the rest."""
        for child in reversed(self.children):
            if child.proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(child.proc.pid, signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        for child in self.children:
            remaining = max(0.0, deadline - time.monotonic())
            try:
                child.proc.wait(timeout=remaining)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(child.proc.pid, signal.SIGKILL)
                child.proc.wait(timeout=5.0)
            child.log.close()
        self.children.clear()

    def __enter__(self) -> ProcessGroup:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop_all()
