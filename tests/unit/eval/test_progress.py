"""The progress an evaluation shows: live lines on a terminal, plain lines
in a log."""

from __future__ import annotations

import io
import re

from services.eval import progress as progress_mod
from services.eval.progress import Progress, SlotView, slot_line, summary_line

VIEW = SlotView(
    name="town01-long",
    progress_pct=42.0,
    route_length_m=1500.0,
    sim_time_s=131.0,
    timeout_s=1205.0,
    mode="await_llm",
    llm_calls=2,
    last_decision="OVERTAKE_LEFT",
    infractions=1,
)


def record(ds: float, rc: float, length_m: float, calls: int = 0) -> dict:
    return {
        "status": "Completed",
        "scores": {"score_composed": ds, "score_route": rc, "score_penalty": ds / rc},
        "meta": {"route_length": length_m, "duration_game": 60.0},
        "lead": {"decisions": [{}] * calls},
    }


def test_a_live_line_says_route_progress_km_time_mode_and_llm_calls() -> None:
    line = slot_line(1, VIEW)
    for part in (
        "sim 1",
        "town01-long",
        "42.0 %",
        "0.63/1.50 km",
        "t  131/1205 s",
        "mode await_llm",
        "LLM 2 (OVERTAKE_LEFT)",
        "infractions 1",
    ):
        assert part in line, (part, line)
    assert slot_line(0, None) == "sim 0  idle"


def test_the_summary_counts_finished_and_running_routes() -> None:
    done = [record(80.0, 100.0, 1000.0, calls=1), record(40.0, 50.0, 2000.0)]
    line = summary_line(done, 5, [VIEW, None], elapsed_s=151.0)
    assert line.startswith("2/5 routes done")
    assert "2.63 km driven" in line  # 1.0 + 1.0 finished, 0.63 in progress
    assert "DS so far 60.0" in line
    assert "LLM calls 3" in line and "wall 2:31" in line


def test_without_a_terminal_only_plain_lines_are_written(monkeypatch) -> None:
    monkeypatch.setattr(progress_mod, "PLAIN_EVERY_S", 0.0)
    out = io.StringIO()
    p = Progress(2, 1, out, tty=False)
    p.started(0, SlotView(name="a"))
    p.update(0, VIEW, ["t=  3.0 s  LLM decision HOLD (worker w0, 0.01 s)"])
    p.finished(0, record(90.0, 100.0, 500.0), "a", 12.0)
    p.close()
    text = out.getvalue()
    assert "\x1b" not in text
    lines = text.splitlines()
    assert lines[0] == "sim 0: driving a"
    assert lines[1] == "  town01-long: t=  3.0 s  LLM decision HOLD (worker w0, 0.01 s)"
    assert lines[2].startswith("sim 0  town01-long")  # the periodic status line
    assert re.match(r"\[1/2\] a +Completed +DS  90.00", lines[3])


def test_on_a_terminal_the_live_block_is_redrawn_under_the_lines() -> None:
    out = io.StringIO()
    p = Progress(3, 2, out, tty=True)
    p._stop.set()  # no redraw thread output to wait for: draw on reports only
    p.update(0, VIEW)
    p.finished(1, record(70.0, 100.0, 400.0), "b", 3.0)
    p.close()
    text = out.getvalue()
    # each report clears the block it drew (cursor up N lines, clear below)
    assert "\x1b[3F\x1b[J" in text
    kept = text.split("\x1b[3F\x1b[J")[-2]  # what the last report left
    assert kept.startswith("[1/3] b")
    assert "1/3 routes done" in text and "sim 1  idle" in text
    assert text.endswith("\x1b[J")  # closing removes the block
