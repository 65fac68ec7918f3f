"""A route's timeline: what the car and the arbiter did, second by second.

Stacked panels on one sim-time axis:

1. speed [m/s]: the ego's speed (from the world's trace) and the
   arbiter's target speed;
2. driving mode: who drove, as coloured bands (the arbiter's handoff:
   E2E, protective stop, waiting for the LLM, slow execution, safe stop);
3. stop timer [s]: how long the fast system has held the car although its
   plan wants to move; each LLM query is marked where it was sent;
4. active safety rule: one row per rule of the fast (or slow) safety
   controller, a bar while that rule set the control.

LLM decisions (with their choice) and infractions are vertical lines
through every panel. Without arbiter samples (the expert drives) only
the first two panels are drawn, and the picture says why.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from PIL import Image, ImageDraw

from services.eval.draw import (
    DECISION_COLOUR,
    INFRACTION_COLOUR,
    INK,
    font,
    mode_colour,
    mode_words,
    modes_in_order,
)

__all__ = [
    "choice_counts",
    "decision_times",
    "nice_ticks",
    "nice_top",
    "plot_timeline",
    "steps",
]

WIDTH_PX = 1400
LEFT_PX = 190
RIGHT_PX = 30
GRID = (225, 225, 225)
SPEED_COLOUR = (20, 20, 20)
TARGET_COLOUR = (40, 110, 230)
TIMER_COLOUR = (255, 150, 0)
RULE_PALETTE = [
    (40, 110, 230),
    (230, 120, 30),
    (60, 160, 80),
    (200, 50, 60),
    (130, 80, 200),
    (120, 120, 120),
    (0, 170, 180),
    (190, 150, 0),
    (220, 80, 170),
    (90, 60, 40),
]


def nice_ticks(lo: float, hi: float, count: int = 8) -> list[float]:
    """About ``count`` round tick values covering ``[lo, hi]`` (1, 2, 5 steps)."""
    span = max(hi - lo, 1e-9)
    raw = span / max(count, 1)
    mag = 10 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1, 2, 5, 10) if m * mag >= raw)
    first = math.ceil(lo / step) * step
    out, k = [], 0
    while first + k * step <= hi + 1e-9:
        out.append(round(first + k * step, 9))
        k += 1
    return out


def nice_top(value: float, count: int = 5) -> float:
    """The first round tick (as :func:`nice_ticks` makes them) at or above ``value``."""
    ticks = nice_ticks(0.0, max(value, 1e-9), count)
    step = ticks[1] - ticks[0] if len(ticks) > 1 else max(value, 1.0)
    top = ticks[-1]
    while top < value - 1e-9:
        top += step
    return round(top, 9)


def steps(
    times: Sequence[float], values: Sequence[Any], end_s: float
) -> list[tuple[float, float, Any]]:
    """Runs of equal values as ``(start_s, end_s, value)``; the last one ends
    at ``end_s``."""
    out: list[tuple[float, float, Any]] = []
    for t, v in zip(times, values, strict=True):
        if out and out[-1][2] == v:
            continue
        if out:
            out[-1] = (out[-1][0], t, out[-1][2])
        out.append((t, end_s, v))
    return out


def decision_times(
    decisions: Sequence[dict[str, Any]],
) -> list[tuple[float, float, str, float | None]]:
    """``(query sent, decision in effect, decision, stop timer at the query)`` of
    each LLM consultation (sim times in s), in time order."""
    out = []
    for d in decisions:
        query = d.get("query") or {}
        latency = float(d.get("sim_latency_s", 0.0))
        asked = query.get("sim_time_s")
        asked = float(d.get("sim_time_s", 0.0)) - latency if asked is None else asked
        stopped = query.get("stopped_for_s")
        out.append(
            (
                float(asked),
                float(asked) + latency,
                str(d.get("decision", "?")),
                None if stopped is None else float(stopped),
            )
        )
    return sorted(out)


def choice_counts(choices: Sequence[str]) -> str:
    """``HOLD x26, OVERTAKE_LEFT`` (counts in order of first appearance)."""
    counts: dict[str, int] = {}
    for c in choices:
        counts[c] = counts.get(c, 0) + 1
    return ", ".join(f"{c} x{n}" if n > 1 else c for c, n in counts.items())


@dataclass
class _Panel:
    """One panel's place on the sheet and its value range."""

    title: str
    top: int
    height: int
    lo: float = 0.0
    hi: float = 1.0

    def y(self, value: float) -> float:
        frac = (value - self.lo) / max(self.hi - self.lo, 1e-9)
        return self.top + self.height - frac * self.height


class _Sheet:
    def __init__(self, t_end_s: float, panels: list[_Panel], height: int) -> None:
        self.t_end = max(t_end_s, 1.0)
        self.panels = panels
        self.image = Image.new("RGB", (WIDTH_PX, height), (255, 255, 255))
        self.draw = ImageDraw.Draw(self.image)
        self.small, self.body, self.head = font(13), font(15), font(20)

    def x(self, t: float) -> float:
        return LEFT_PX + (WIDTH_PX - LEFT_PX - RIGHT_PX) * t / self.t_end

    def frame(
        self, panel: _Panel, y_ticks: Sequence[float] = (), unit: str = ""
    ) -> None:
        d = self.draw
        x0, x1 = self.x(0.0), self.x(self.t_end)
        for t in nice_ticks(0.0, self.t_end, 12):
            d.line(
                (self.x(t), panel.top, self.x(t), panel.top + panel.height), fill=GRID
            )
        for v in y_ticks:
            y = panel.y(v)
            d.line((x0, y, x1, y), fill=GRID)
            d.text((x0 - 6, y), f"{v:g}{unit}", fill=INK, font=self.small, anchor="rm")
        d.rectangle(
            (x0, panel.top, x1, panel.top + panel.height), outline=(150, 150, 150)
        )
        d.text((x0, panel.top - 3), panel.title, fill=INK, font=self.body, anchor="lb")


def _time_axis(sheet: _Sheet, y: int) -> None:
    d = sheet.draw
    for t in nice_ticks(0.0, sheet.t_end, 12):
        x = sheet.x(t)
        d.line((x, y, x, y + 5), fill=INK)
        d.text((x, y + 7), f"{t:g}", fill=INK, font=sheet.small, anchor="mt")
    d.text(
        ((sheet.x(0) + sheet.x(sheet.t_end)) / 2, y + 24),
        "sim time [s]",
        fill=INK,
        font=sheet.body,
        anchor="mt",
    )


def _polyline(
    sheet: _Sheet,
    panel: _Panel,
    ts: Sequence[float],
    vs: Sequence[float],
    colour,
    width: int = 2,
) -> None:
    pts = [
        (sheet.x(t), panel.y(min(max(v, panel.lo), panel.hi)))
        for t, v in zip(ts, vs, strict=True)
    ]
    if len(pts) >= 2:
        sheet.draw.line(pts, fill=colour, width=width, joint="curve")


def _step_line(
    sheet: _Sheet,
    panel: _Panel,
    ts: Sequence[float],
    vs: Sequence[float],
    colour,
    end_s: float,
) -> None:
    pts: list[tuple[float, float]] = []
    for i, (t, v) in enumerate(zip(ts, vs, strict=True)):
        y = panel.y(min(max(v, panel.lo), panel.hi))
        if i:
            pts.append((sheet.x(t), pts[-1][1]))
        pts.append((sheet.x(t), y))
    if pts:
        pts.append((sheet.x(end_s), pts[-1][1]))
        sheet.draw.line(pts, fill=colour, width=2)


def _dashed_v(
    draw: ImageDraw.ImageDraw, x: float, y0: float, y1: float, colour, dash: int = 6
) -> None:
    y = y0
    while y < y1:
        draw.line((x, y, x, min(y + dash, y1)), fill=colour, width=2)
        y += 2 * dash


def plot_timeline(
    record: dict[str, Any], traces: dict[str, Any], out: Path
) -> Path | None:
    """Draw the route's timeline (see the module doc); None without a trace."""
    trace = traces.get("trace") or []
    if not trace:
        return None
    arbiter = traces.get("arbiter") or {}
    columns = arbiter.get("columns") or []
    rows = arbiter.get("rows") or []
    col = {name: k for k, name in enumerate(columns)}
    have_arbiter = bool(rows) and {
        "sim_time_s",
        "mode",
        "stop_timer_s",
        "active_rule",
    } <= set(col)
    lead = record.get("lead", {})
    t_end = max(
        float(record.get("meta", {}).get("duration_game", 0.0)),
        float(trace[-1][0]),
        1.0,
    )
    decisions = decision_times(lead.get("decisions") or [])
    infractions = [
        (float(e["sim_time_s"]), str(e["kind"]))
        for e in lead.get("events", [])
        if e.get("kind") not in ("outside_route_lanes",)
    ]

    # mode runs: exact transitions from the arbiter samples, else the world's trace
    if have_arbiter:
        mode_runs = steps(
            [r[col["sim_time_s"]] for r in rows], [r[col["mode"]] for r in rows], t_end
        )
    else:
        mode_runs = steps(
            [float(r[0]) for r in trace], [str(r[4]) for r in trace], t_end
        )
    rules = (
        [r for r in dict.fromkeys(str(row[col["active_rule"]]) for row in rows) if r]
        if have_arbiter
        else []
    )

    top = 112
    panels = [_Panel("speed [m/s]", top, 190)]
    panels.append(_Panel("driving mode", panels[-1].top + panels[-1].height + 34, 34))
    if have_arbiter:
        panels.append(
            _Panel("stop timer [s]", panels[-1].top + panels[-1].height + 34, 130)
        )
        rule_h = max(22 * len(rules), 22)
        panels.append(
            _Panel(
                "active safety rule", panels[-1].top + panels[-1].height + 34, rule_h
            )
        )
    axis_y = panels[-1].top + panels[-1].height
    legend_top = axis_y + 60
    sheet = _Sheet(t_end, panels, legend_top + 240)
    d = sheet.draw

    # header
    name = lead.get("route_file_id") or record.get("route_id", "?")
    rep = lead.get("repetition")
    title = f"{name}: timeline" + (f" (repetition {rep})" if rep else "")
    d.text((10, 10), title, fill=INK, font=sheet.head)
    s = record["scores"]
    d.text(
        (10, 38),
        f"{record['status']}  -  driving score {s['score_composed']:.1f}, "
        f"route completion {s['score_route']:.1f} %, "
        f"infraction penalty {s['score_penalty']:.2f}, "
        f"{t_end:.0f} s of sim time",
        fill=INK,
        font=sheet.body,
    )
    if decisions:
        d.text(
            (10, 60),
            f"{len(decisions)} LLM decision(s): "
            f"{choice_counts([c for _, _, c, _ in decisions])}",
            fill=(170, 0, 140),
            font=sheet.body,
        )
    if not have_arbiter:
        d.text(
            (10, 60),
            "no arbiter in this run (the driver is not the LeAD stack): "
            "no stop timer, no safety rules",
            fill=(120, 120, 120),
            font=sheet.body,
        )

    # 1. speed
    speed = panels[0]
    v_max = max([float(r[3]) for r in trace] + [1.0])
    if have_arbiter and "target_speed_mps" in col:
        v_max = max([v_max] + [float(r[col["target_speed_mps"]]) for r in rows])
    speed.hi = max(nice_ticks(0.0, v_max * 1.1, 5)[-1], v_max * 1.05)
    sheet.frame(speed, nice_ticks(0.0, speed.hi, 5))
    if have_arbiter and "target_speed_mps" in col:
        _step_line(
            sheet,
            speed,
            [r[col["sim_time_s"]] for r in rows],
            [float(r[col["target_speed_mps"]]) for r in rows],
            TARGET_COLOUR,
            t_end,
        )
    _polyline(
        sheet,
        speed,
        [float(r[0]) for r in trace],
        [float(r[3]) for r in trace],
        SPEED_COLOUR,
    )

    # 2. mode bands
    band = panels[1]
    sheet.frame(band)
    for start, end, mode in mode_runs:
        d.rectangle(
            (sheet.x(start), band.top + 1, sheet.x(end), band.top + band.height - 1),
            fill=mode_colour(str(mode)),
        )

    # 3. stop timer
    if have_arbiter:
        timer = panels[2]
        t_max = max(
            [float(r[col["stop_timer_s"]]) for r in rows]
            + [stopped or 0.0 for *_, stopped in decisions]
            + [1.0]
        )
        timer.hi = max(nice_ticks(0.0, t_max * 1.15, 4)[-1], t_max * 1.1)
        sheet.frame(timer, nice_ticks(0.0, timer.hi, 4))
        _step_line(
            sheet,
            timer,
            [r[col["sim_time_s"]] for r in rows],
            [float(r[col["stop_timer_s"]]) for r in rows],
            TIMER_COLOUR,
            t_end,
        )
        query_free = 0.0  # a label only where it does not cover the last one
        for t, _, _, stopped in decisions:
            if stopped is None:
                continue
            x, y = sheet.x(t), timer.y(min(stopped, timer.hi))
            d.polygon(
                [(x, y - 7), (x + 7, y), (x, y + 7), (x - 7, y)],
                fill=DECISION_COLOUR,
                outline=INK,
            )
            text = f"query at {stopped:.1f} s"
            if x - 9 >= query_free:
                d.text((x + 9, y - 8), text, fill=INK, font=sheet.small)
                query_free = x + 9 + d.textlength(text, font=sheet.small) + 6

        # 4. rules
        rule_panel = panels[3]
        rule_panel.lo, rule_panel.hi = 0.0, float(max(len(rules), 1))
        sheet.frame(rule_panel)
        colours = {
            rule: RULE_PALETTE[k % len(RULE_PALETTE)] for k, rule in enumerate(rules)
        }
        for k, rule in enumerate(rules):
            y0 = rule_panel.top + 22 * k
            d.text(
                (sheet.x(0) - 6, y0 + 11), rule, fill=INK, font=sheet.small, anchor="rm"
            )
            if k:
                d.line((sheet.x(0), y0, sheet.x(t_end), y0), fill=GRID)
        rule_runs = steps(
            [r[col["sim_time_s"]] for r in rows],
            [str(r[col["active_rule"]]) for r in rows],
            t_end,
        )
        for start, end, rule in rule_runs:
            if rule not in colours:
                continue
            y0 = rule_panel.top + 22 * rules.index(rule)
            d.rectangle(
                (
                    sheet.x(start),
                    y0 + 4,
                    max(sheet.x(end), sheet.x(start) + 1),
                    y0 + 18,
                ),
                fill=colours[rule],
            )

    # marks through every panel
    y_top, y_bottom = panels[0].top, axis_y
    right = sheet.x(t_end)
    for t, what in infractions:
        x = sheet.x(t)
        d.line((x, y_top, x, y_bottom), fill=INFRACTION_COLOUR, width=2)
        text = what.replace("_", " ")
        near_end = x + d.textlength(text, font=sheet.small) > right
        d.text(
            (x - 3 if near_end else x + 3, y_top - 16),
            text,
            fill=INFRACTION_COLOUR,
            font=sheet.small,
            anchor="ra" if near_end else "la",
        )
    free = [0.0, 0.0]  # where each of two label rows is free again
    for _, t, decision, _ in decisions:
        x = sheet.x(t)
        _dashed_v(d, x, y_top, y_bottom, DECISION_COLOUR)
        text = f"LLM: {decision}"
        row = next((k for k in (0, 1) if x + 4 >= free[k]), None)
        if row is None:
            continue  # no room: the header counts every decision
        d.text(
            (x + 4, y_top + 4 + 16 * row), text, fill=(170, 0, 140), font=sheet.small
        )
        free[row] = x + 4 + d.textlength(text, font=sheet.small) + 8
    _time_axis(sheet, axis_y)

    # legend
    items: list[tuple[str, str, tuple[int, int, int]]] = [
        ("line", "ego speed", SPEED_COLOUR)
    ]
    if have_arbiter:
        items.append(("line", "arbiter target speed", TARGET_COLOUR))
    items += [
        ("box", mode_words(str(m)), mode_colour(str(m)))
        for m in modes_in_order(m for _, _, m in mode_runs)
    ]
    if have_arbiter:
        items.append(
            ("line", "stop timer (runs while an obstacle holds the car)", TIMER_COLOUR)
        )
        if decisions:
            items.append(
                ("diamond", "LLM query sent (at this stop time)", DECISION_COLOUR)
            )
    if decisions:
        items.append(
            ("dash", "LLM decision takes effect (label: the choice)", DECISION_COLOUR)
        )
    if infractions:
        items.append(("vline", "infraction", INFRACTION_COLOUR))
    _legend(sheet, items, legend_top)
    out.parent.mkdir(parents=True, exist_ok=True)
    sheet.image.save(out)
    return out


def _legend(
    sheet: _Sheet, items: list[tuple[str, str, tuple[int, int, int]]], top: int
) -> None:
    d = sheet.draw
    x, y, row_h = 10.0, float(top), 22
    for symbol, text, colour in items:
        w = d.textlength(text, font=sheet.body) + 44
        if x + w > WIDTH_PX - 10:
            x, y = 10.0, y + row_h
        cy = y + 9
        if symbol == "line":
            d.line((x, cy, x + 28, cy), fill=colour, width=3)
        elif symbol == "box":
            d.rectangle((x + 2, cy - 7, x + 26, cy + 7), fill=colour, outline=INK)
        elif symbol == "diamond":
            d.polygon(
                [(x + 14, cy - 7), (x + 21, cy), (x + 14, cy + 7), (x + 7, cy)],
                fill=colour,
                outline=INK,
            )
        elif symbol == "dash":
            _dashed_v(d, x + 14, cy - 9, cy + 9, colour, dash=4)
        else:
            d.line((x + 14, cy - 9, x + 14, cy + 9), fill=colour, width=2)
        d.text((x + 34, cy), text, fill=INK, font=sheet.body, anchor="lm")
        x += w
    height = int(y + row_h + 12)
    if height < sheet.image.height:
        sheet.image = sheet.image.crop((0, 0, WIDTH_PX, height))
        sheet.draw = ImageDraw.Draw(sheet.image)
