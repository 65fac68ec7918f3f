"""The evaluation's progress while it runs.

On a terminal, one live line per simulation (route, progress, km driven,
sim time, arbiter mode, LLM calls) under a summary line (routes done, km
driven, DS so far), redrawn a few times a second; finished routes,
LLM decisions and infractions scroll above it as plain lines. When
stdout is not a terminal (a log file, CI, a pipe) only the plain lines
are written, plus every :data:`PLAIN_EVERY_S` a status line per route
in progress, so a log shows where a long run is without being flooded.

The line formats are pure functions of plain values.
"""

from __future__ import annotations

import shutil
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, TextIO

__all__ = [
    "PLAIN_EVERY_S",
    "Progress",
    "SlotView",
    "done_line",
    "slot_line",
    "summary_line",
]

PLAIN_EVERY_S = 30.0
"""Status lines of routes in progress without a terminal, this often."""

REDRAW_S = 0.25


@dataclass(frozen=True)
class SlotView:
    """One simulation's route in progress."""

    name: str
    progress_pct: float = 0.0
    route_length_m: float = 0.0
    sim_time_s: float = 0.0
    timeout_s: float = 0.0
    mode: str = ""
    llm_calls: int = 0
    last_decision: str = ""
    infractions: int = 0

    @property
    def driven_km(self) -> float:
        return self.progress_pct / 100.0 * self.route_length_m / 1000.0


def slot_line(slot: int, view: SlotView | None) -> str:
    """One simulation's live line, e.g. ``sim 1  town01-long  42.1 %
    0.64/1.52 km  t 131/1221 s  mode e2e  LLM 2 (OVERTAKE_LEFT)``."""
    if view is None:
        return f"sim {slot}  idle"
    parts = [
        f"sim {slot}",
        f"{view.name:<24}",
        f"{view.progress_pct:5.1f} %",
        f"{view.driven_km:.2f}/{view.route_length_m / 1000.0:.2f} km",
        f"t {view.sim_time_s:4.0f}/{view.timeout_s:.0f} s",
    ]
    if view.mode:
        parts.append(f"mode {view.mode}")
    calls = f"LLM {view.llm_calls}"
    if view.last_decision:
        calls += f" ({view.last_decision})"
    parts.append(calls)
    if view.infractions:
        parts.append(f"infractions {view.infractions}")
    return "  ".join(parts)


def _figures(records: Sequence[dict[str, Any]]) -> tuple[float, float, int]:
    """(mean DS, km driven, LLM calls) of finished route records."""
    if not records:
        return 0.0, 0.0, 0
    ds = sum(float(r["scores"]["score_composed"]) for r in records) / len(records)
    km = sum(
        float(r["scores"]["score_route"]) / 100.0 * float(r["meta"]["route_length"])
        for r in records
    )
    calls = sum(len(r.get("lead", {}).get("decisions") or []) for r in records)
    return ds, km / 1000.0, calls


def summary_line(
    records: Sequence[dict[str, Any]],
    total: int,
    running: Sequence[SlotView | None] = (),
    elapsed_s: float = 0.0,
) -> str:
    """The live summary, e.g. ``3/10 routes done  4.21 km driven  DS so far 85.2
    (mean of the finished)  LLM calls 4  wall 2:31``."""
    ds, km, calls = _figures(records)
    live = [v for v in running if v is not None]
    km += sum(v.driven_km for v in live)
    calls += sum(v.llm_calls for v in live)
    minutes, seconds = divmod(int(elapsed_s), 60)
    text = f"{len(records)}/{total} routes done  {km:.2f} km driven"
    if records:
        text += f"  DS so far {ds:.1f} (mean of the finished)"
    return text + f"  LLM calls {calls}  wall {minutes}:{seconds:02d}"


def done_line(
    done: int, total: int, name: str, record: dict[str, Any], wall_s: float
) -> str:
    """The line a finished route leaves."""
    s = record["scores"]
    calls = len(record.get("lead", {}).get("decisions") or [])
    return (
        f"[{done}/{total}] {name:<24} {str(record['status'])[:40]:<40} "
        f"DS {s['score_composed']:6.2f}  RC {s['score_route']:6.2f}  "
        f"IP {s['score_penalty']:.2f}  LLM {calls}  "
        f"sim {float(record['meta'].get('duration_game', 0.0)):6.1f} s  "
        f"wall {wall_s:6.1f} s"
    )


class Progress:
    """Writes the progress of an evaluation to ``stream`` (see the module doc).

    Thread-safe: runner threads report, a daemon thread redraws the
    terminal block. ``tty`` defaults to whether ``stream`` is a terminal.
    """

    def __init__(
        self,
        total: int,
        slots: int,
        stream: TextIO | None = None,
        *,
        tty: bool | None = None,
        done: Sequence[dict[str, Any]] = (),
    ) -> None:
        self.stream = stream or sys.stdout
        self.tty = self.stream.isatty() if tty is None else tty
        self.total = total
        self.records: list[dict[str, Any]] = list(done)
        self.views: list[SlotView | None] = [None] * slots
        self._lock = threading.Lock()
        self._drawn = 0
        self._started = time.monotonic()
        self._plain_due = [0.0] * slots
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        if self.tty:
            self._thread = threading.Thread(
                target=self._redraw_loop, name="eval-progress", daemon=True
            )
            self._thread.start()

    # -- reports --------------------------------------------------------------------
    def started(self, slot: int, view: SlotView) -> None:
        with self._lock:
            self.views[slot] = view
            self._plain_due[slot] = time.monotonic() + PLAIN_EVERY_S
            if not self.tty:
                self._write_lines([f"sim {slot}: driving {view.name}"])

    def update(self, slot: int, view: SlotView, lines: Sequence[str] = ()) -> None:
        """The route's newest figures, and lines worth keeping (decisions...)."""
        with self._lock:
            self.views[slot] = view
            keep = [f"  {view.name}: {line}" for line in lines]
            now = time.monotonic()
            if not self.tty and now >= self._plain_due[slot]:
                self._plain_due[slot] = now + PLAIN_EVERY_S
                keep.append(slot_line(slot, view))
            if keep:
                self._write_lines(keep)

    def finished(
        self, slot: int, record: dict[str, Any], name: str, wall_s: float
    ) -> None:
        with self._lock:
            self.views[slot] = None
            self.records.append(record)
            self._write_lines(
                [done_line(len(self.records), self.total, name, record, wall_s)]
            )

    def note(self, line: str) -> None:
        """A plain line above the live block."""
        with self._lock:
            self._write_lines([line])

    def close(self) -> None:
        """Stop redrawing and leave the terminal with the block removed."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        with self._lock:
            if self.tty:
                self._clear()
                self.stream.flush()

    # -- drawing (under the lock) ---------------------------------------------------
    def block(self) -> list[str]:
        """The live lines: the summary, then one per simulation."""
        elapsed = time.monotonic() - self._started
        return [
            summary_line(self.records, self.total, self.views, elapsed),
            *(slot_line(k, view) for k, view in enumerate(self.views)),
        ]

    def _clear(self) -> None:
        if self._drawn:
            self.stream.write(f"\x1b[{self._drawn}F\x1b[J")
            self._drawn = 0

    def _draw(self) -> None:
        width = max(shutil.get_terminal_size((120, 24)).columns - 1, 20)
        lines = [line[:width] for line in self.block()]
        self.stream.write("".join(f"{line}\n" for line in lines))
        self._drawn = len(lines)

    def _write_lines(self, lines: Sequence[str]) -> None:
        if self.tty:
            self._clear()
        for line in lines:
            self.stream.write(line + "\n")
        if self.tty:
            self._draw()
        self.stream.flush()

    def _redraw_loop(self) -> None:
        while not self._stop.wait(REDRAW_S):
            with self._lock:
                self._clear()
                self._draw()
                self.stream.flush()
