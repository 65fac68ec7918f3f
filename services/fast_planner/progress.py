"""A progress bar for long jobs (collection, training) on stderr.

On a terminal it redraws one line in place; elsewhere (logs, CI) it
prints a plain line now and then, so a log file stays readable.
"""

from __future__ import annotations

import time
from typing import TextIO

__all__ = ["Progress"]


class Progress:
    """Counts units of work towards a total and shows rate and ETA."""

    def __init__(
        self,
        label: str,
        stream: TextIO,
        *,
        unit: str = "frames",
        redraw_s: float = 0.25,
        line_every_s: float = 30.0,
    ) -> None:
        self.label = label
        self.stream = stream
        self.unit = unit
        self.tty = bool(getattr(stream, "isatty", lambda: False)())
        self.redraw_s = redraw_s
        self.line_every_s = line_every_s
        self.done = 0
        self.total = 0
        self.routes = 0
        self._start_done = 0
        self._t0 = time.monotonic()
        self._last = 0.0

    def start(self, done: int, total: int, routes: int = 0) -> None:
        self.done, self.total, self.routes = done, total, routes
        self._start_done = done
        self._t0 = time.monotonic()
        self._show(force=True)

    def frame(self, n: int = 1) -> None:
        self.done += n
        self._show()

    def route(self, done: int, routes: int) -> None:
        self.done, self.routes = done, routes
        self._show(force=not self.tty)

    def finish(self) -> None:
        self._show(force=True)
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()

    def text(self) -> str:
        """The status line (without bar characters when not on a terminal)."""
        elapsed = max(time.monotonic() - self._t0, 1e-6)
        rate = (self.done - self._start_done) / elapsed
        left = max(self.total - self.done, 0)
        eta = f"{left / rate / 60:.1f} min" if rate > 0 else "?"
        share = min(self.done / self.total, 1.0) if self.total else 1.0
        head = f"{self.label}: {self.done}/{self.total} {self.unit}"
        if self.tty:
            filled = round(share * 30)
            head = (
                f"{self.label} [{'#' * filled}{'.' * (30 - filled)}] "
                + head.split(": ", 1)[1]
            )
        routes = f", {self.routes} routes" if self.routes else ""
        speed = f"{rate:.1f}/s" if rate >= 1 else f"{rate * 60:.1f}/min"
        return f"{head} ({share:.0%}{routes}, {speed}, eta {eta})"

    def _show(self, force: bool = False) -> None:
        now = time.monotonic()
        every = self.redraw_s if self.tty else self.line_every_s
        if not force and now - self._last < every:
            return
        self._last = now
        if self.tty:
            self.stream.write("\r" + self.text() + "\x1b[K")
        else:
            self.stream.write(self.text() + "\n")
        self.stream.flush()
