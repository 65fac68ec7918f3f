"""Results of an evaluation: ``results.json`` in the Leaderboard 1.0
``_checkpoint`` shape (plus our fields), per-route traces, PNG plots, and
the table printed at the end.

A route's plot is the town drawn from the map the world service sent, the
planned route, the driven path coloured by who was driving, and marks a
reader needs without knowing the code: where the ego stood still and for
how long, where each infraction happened, where the route ended and why.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from services.driving.road import Town
from services.sim.scoring import (
    BLOCKED_SPEED_MPS,
    BLOCKED_TIME_S,
    DEVIATION_MAX_DISTANCE_M,
    STATUS_BLOCKED,
    STATUS_COMPLETED,
    STATUS_DEVIATED,
    STATUS_TIMED_OUT,
    checkpoint,
    global_record,
    route_timeout_s,
)

__all__ = [
    "Standstill",
    "end_reason",
    "format_table",
    "plot_route",
    "plot_scores",
    "route_file_id",
    "split_trace",
    "standstills",
    "write_results",
]

_TRACE_KEYS = ("trace", "route_xy")

MIN_STANDSTILL_S = 2.0
"""Stand-stills shorter than this are not marked on the route plot."""

PLOT_PX_PER_M = 2.0
PLOT_MAX_PX = 1600
PLOT_MARGIN_M = 60.0


def route_file_id(record: dict[str, Any]) -> str:
    """The route's id in its route file (the record's own id is the Leaderboard's
    ``RouteScenario_<n>``)."""
    return str(record.get("lead", {}).get("route_file_id") or record["route_id"])


def split_trace(record: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """(record without bulky traces, the traces) of one route record."""
    lead = dict(record.get("lead", {}))
    traces = {k: lead.pop(k) for k in _TRACE_KEYS if k in lead}
    slim = dict(record)
    slim["lead"] = lead
    return slim, traces


def write_results(
    out_dir: Path,
    records: list[dict[str, Any]],
    total: int,
    meta: dict[str, Any],
    sensors: Sequence[str] = (),
) -> Path:
    """Write ``results.json`` and ``traces/<route>.json``; returns the results path.

    ``sensors`` are the agent's sensors under the Leaderboard 1.0 names.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "traces").mkdir(exist_ok=True)
    slim_records = []
    for record in records:
        slim, traces = split_trace(record)
        slim_records.append(slim)
        if traces:
            name = route_file_id(record)
            path = out_dir / "traces" / f"{name}.json"
            path.write_text(json.dumps({"route_id": name, **traces}))
    result = checkpoint(sorted(slim_records, key=lambda r: r["index"]), total, sensors)
    result["lead"] = meta
    path = out_dir / "results.json"
    path.write_text(json.dumps(result, indent=2))
    return path


def format_table(records: list[dict[str, Any]], total: int) -> str:
    """A fixed-width table of every route plus the global scores."""

    def row(
        route: str, status: str, ds: str, rc: str, ip: str, infr: str, secs: str
    ) -> str:
        return f"{route:<24} {status:<34} {ds:>6} {rc:>6} {ip:>5} {infr:>4} {secs:>7}"

    rows = [row("route", "status", "DS", "RC", "IP", "infr", "time s")]
    for r in sorted(records, key=lambda r: r["index"]):
        s = r["scores"]
        count = sum(len(v) for v in r["infractions"].values())
        rows.append(
            row(
                route_file_id(r),
                r["status"][:34],
                f"{s['score_composed']:.1f}",
                f"{s['score_route']:.1f}",
                f"{s['score_penalty']:.2f}",
                str(count),
                f"{r['meta'].get('duration_game', 0.0):.1f}",
            )
        )
    g = global_record(records, total)["scores"]
    rows.append("-" * len(rows[0]))
    label = f"GLOBAL ({len(records)}/{total} routes)"
    rows.append(
        row(
            label,
            "",
            f"{g['score_composed']:.2f}",
            f"{g['score_route']:.2f}",
            f"{g['score_penalty']:.2f}",
            "",
            "",
        )
    )
    return "\n".join(rows)


# --------------------------------------------------------------------------------------
# What the route plot marks
# --------------------------------------------------------------------------------------


MERGE_STANDS_M = 15.0
"""Stand-stills this close to the previous one (creeping in a queue) are one mark."""


@dataclass(frozen=True)
class Standstill:
    """Where the ego stood still: one stand, or a few in a row at one place."""

    x_m: float
    y_m: float
    start_s: float
    """Sim time the ego first came to a stand here."""
    duration_s: float
    """How long it stood in all, measured on the trace's samples."""
    stops: int = 1
    """How many stands (with creeping in between) this mark joins."""


def standstills(
    trace: Sequence[Sequence[Any]],
    min_s: float = MIN_STANDSTILL_S,
    speed_mps: float = BLOCKED_SPEED_MPS,
    merge_m: float = MERGE_STANDS_M,
) -> list[Standstill]:
    """Where the ego stood still (speed below ``speed_mps``, the Leaderboard's
    blocked threshold) for at least ``min_s``.

    ``trace`` rows are ``[sim_time_s, x_m, y_m, speed_mps, mode]`` at a fixed
    sampling; a stand lasts from its first still sample to the next moving one
    (or the last sample). A stand within ``merge_m`` of the previous one joins it.
    """
    out: list[Standstill] = []
    start: int | None = None
    for i, row in enumerate(trace):
        still = float(row[3]) < speed_mps
        if still and start is None:
            start = i
        last = i == len(trace) - 1
        if start is None or (still and not last):
            continue
        first = trace[start]
        start = None
        duration = float(row[0]) - float(first[0])
        if duration < min_s:
            continue
        x, y = float(first[1]), float(first[2])
        prev = out[-1] if out else None
        if prev is not None and math.hypot(x - prev.x_m, y - prev.y_m) < merge_m:
            out[-1] = Standstill(
                prev.x_m,
                prev.y_m,
                prev.start_s,
                prev.duration_s + duration,
                prev.stops + 1,
            )
        else:
            out.append(Standstill(x, y, float(first[0]), duration))
    return out


_PLAIN_KIND = {
    "collisions_pedestrian": "hit a pedestrian",
    "collisions_vehicle": "hit a vehicle",
    "collisions_layout": "hit a static object",
    "red_light": "ran a red light",
    "stop_infraction": "ran a stop sign",
    "outside_route_lanes": "drove outside its lanes",
    "route_dev": "left the route",
    "route_timeout": "out of time",
    "vehicle_blocked": "blocked",
}
"""Each Leaderboard infraction key in a few plain words."""


def end_reason(record: dict[str, Any]) -> str:
    """Why the route ended, in words for someone who has not read the scorer."""
    status = str(record["status"])
    length_m = float(record.get("meta", {}).get("route_length", 0.0))
    if status == STATUS_COMPLETED:
        return "reached the end of the route"
    if status == STATUS_BLOCKED:
        return (
            f"the ego stood still for more than {BLOCKED_TIME_S:.0f} s "
            "(Leaderboard: agent blocked)"
        )
    if status == STATUS_TIMED_OUT:
        return (
            f"it ran out of the route's {route_timeout_s(length_m):.0f} s of sim time "
            "(Leaderboard: route timeout)"
        )
    if status == STATUS_DEVIATED:
        return (
            f"the ego went {DEVIATION_MAX_DISTANCE_M:.0f} m or more off the route "
            "(Leaderboard: route deviation)"
        )
    reason = status.removeprefix("Failed").lstrip(" -") or "stopped before the end"
    words = {
        "Agent stopped answering": "the agent stopped sending controls",
        "Stopped by the evaluator": "the evaluator stopped it (wall-clock limit)",
    }
    return words.get(reason, reason[:1].lower() + reason[1:])


# --------------------------------------------------------------------------------------
# Plots
# --------------------------------------------------------------------------------------

_STAND_COLOUR = (255, 170, 0)
_INFRACTION_COLOUR = (255, 40, 40)
_ROUTE_COLOUR = (40, 120, 255)
_HEADER_BG = (250, 250, 250)
_INK = (20, 20, 20)


def _font(size: int) -> ImageFont.ImageFont | ImageFont.FreeTypeFont:
    try:
        return ImageFont.load_default(size=size)
    except (TypeError, OSError):  # a Pillow without FreeType: fixed small font
        return ImageFont.load_default()


class _MapFrame:
    """World metres to pixels of the picture ``render_town`` drew for ``bounds``."""

    def __init__(
        self, bounds: tuple[float, float, float, float], px_per_m: float, max_px: int
    ) -> None:
        x0, y0, x1, y1 = bounds
        self.x0, self.y0 = x0, y0
        self.k = min(px_per_m, max_px / max(x1 - x0, y1 - y0))
        self.h = math.ceil((y1 - y0) * self.k)

    def px(self, x_m: float, y_m: float) -> tuple[float, float]:
        return (x_m - self.x0) * self.k, self.h - (y_m - self.y0) * self.k


@dataclass(frozen=True)
class _Tag:
    """A label to place next to a mark at ``(u, v)`` whose radius is ``r_px``."""

    u: float
    v: float
    r_px: float
    text: str
    colour: tuple[int, int, int]


class _Labels:
    """Places labels beside their marks without overlapping each other."""

    STROKE = 3

    def __init__(self, draw: ImageDraw.ImageDraw, font: Any) -> None:
        self.draw = draw
        self.font = font
        self.taken: list[tuple[float, float, float, float]] = []

    def _size(self, text: str) -> tuple[float, float]:
        left, top, right, bottom = self.draw.textbbox(
            (0, 0), text, font=self.font, stroke_width=self.STROKE
        )
        return right - left, bottom - top

    def place(self, tag: _Tag) -> None:
        w, h = self._size(tag.text)
        width, height = self.draw.im.size
        gap = tag.r_px + 4
        spots = [
            (tag.u + gap, tag.v - h / 2),
            (tag.u - gap - w, tag.v - h / 2),
            (tag.u - w / 2, tag.v - gap - h),
            (tag.u - w / 2, tag.v + gap),
        ]
        for step in (1, 2, 3, 4):
            for side in (-1, 1):
                dv = side * step * (h + 2)
                spots += [
                    (tag.u + gap, tag.v - h / 2 + dv),
                    (tag.u - gap - w, tag.v - h / 2 + dv),
                ]
        inside = [
            (x, y) for x, y in spots if 0 <= x <= width - w and 0 <= y <= height - h
        ] or [
            (
                min(max(0.0, spots[0][0]), width - w),
                min(max(0.0, spots[0][1]), height - h),
            )
        ]
        for x, y in inside:
            box = (x, y, x + w, y + h)
            if not any(self._overlap(box, other) for other in self.taken):
                break
        else:
            x, y = inside[0]
        self.taken.append((x, y, x + w, y + h))
        self.draw.text(
            (x, y),
            tag.text,
            fill=tag.colour,
            font=self.font,
            stroke_width=self.STROKE,
            stroke_fill=(0, 0, 0),
        )

    @staticmethod
    def _overlap(a: tuple, b: tuple) -> bool:
        return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def _ring(
    draw: ImageDraw.ImageDraw, u: float, v: float, r: float, colour: tuple
) -> None:
    draw.ellipse((u - r, v - r, u + r, v + r), outline=colour, width=3)


def _cross(
    draw: ImageDraw.ImageDraw, u: float, v: float, r: float, colour: tuple
) -> None:
    for du in (-r, r):
        draw.line((u - du, v - r, u + du, v + r), fill=(0, 0, 0), width=6)
        draw.line((u - du, v - r, u + du, v + r), fill=colour, width=3)


def _mark_map(
    image: Image.Image,
    frame: _MapFrame,
    record: dict[str, Any],
    driven: np.ndarray,
    route: np.ndarray,
    stands: list[Standstill],
) -> None:
    """Stand-stills, infractions, start and end, drawn on the town picture; the
    labels go on last, the most telling first, so none covers another."""
    draw = ImageDraw.Draw(image)
    tags: list[_Tag] = []
    done = record["status"] == STATUS_COMPLETED
    end = driven[-1] if len(driven) else (route[0] if len(route) else None)
    if end is not None:
        u, v = frame.px(float(end[0]), float(end[1]))
        draw.rectangle(
            (u - 7, v - 7, u + 7, v + 7), fill=(255, 255, 255), outline=_INK, width=2
        )
        status = str(record["status"]).removeprefix("Failed - ")
        text = "END (completed)" if done else f"END: {status}"
        tags.append(_Tag(u, v, 8.0, text, (255, 255, 255)))
    for event in record.get("lead", {}).get("events", []):
        if event["kind"] in ("outside_route_lanes", "route_timeout"):
            continue  # not a place: the share is in the header, the end is marked
        u, v = frame.px(float(event["x_m"]), float(event["y_m"]))
        _cross(draw, u, v, 9.0, _INFRACTION_COLOUR)
        what = _PLAIN_KIND.get(event["kind"], event["kind"])
        tags.append(
            _Tag(
                u,
                v,
                10.0,
                f"{what} at t={event['sim_time_s']:.0f} s",
                _INFRACTION_COLOUR,
            )
        )
    if len(route):
        u, v = frame.px(float(route[0, 0]), float(route[0, 1]))
        tags.append(_Tag(u, v, 4.0, "START", (120, 220, 255)))
        if not done:
            u, v = frame.px(float(route[-1, 0]), float(route[-1, 1]))
            tags.append(_Tag(u, v, 4.0, "GOAL", (255, 255, 255)))
    for stand in sorted(stands, key=lambda st: -st.duration_s):
        u, v = frame.px(stand.x_m, stand.y_m)
        r = min(8.0 + 2.0 * math.sqrt(stand.duration_s), 30.0)
        _ring(draw, u, v, r, _STAND_COLOUR)
        text = f"stood {stand.duration_s:.0f} s from t={stand.start_s:.0f} s"
        if stand.stops > 1:
            text += f" ({stand.stops} stops)"
        tags.append(_Tag(u, v, r, text, _STAND_COLOUR))
    labels = _Labels(draw, _font(15))
    labels.taken += [
        (t.u - t.r_px, t.v - t.r_px, t.u + t.r_px, t.v + t.r_px) for t in tags
    ]
    for tag in tags:
        labels.place(tag)


def _header(record: dict[str, Any], stands: list[Standstill]) -> list[str]:
    s = record["scores"]
    lead = record.get("lead", {})
    meta = record.get("meta", {})
    length_m = float(meta.get("route_length", 0.0))
    lines = [
        f"{route_file_id(record)}  ({record['route_id']}, {lead.get('town', '?')})",
        f"driving score {s['score_composed']:.1f}  =  route completion "
        f"{s['score_route']:.1f} %  x  infraction penalty {s['score_penalty']:.2f}"
        f"     sim time {float(meta.get('duration_game', 0.0)):.0f} s of "
        f"{route_timeout_s(length_m):.0f} s allowed, route {length_m:.0f} m",
        f"{'Completed' if record['status'] == STATUS_COMPLETED else 'Ended'}: "
        f"{end_reason(record)}",
    ]
    counts = {k: len(v) for k, v in record.get("infractions", {}).items() if v}
    counts.pop("route_timeout", None)
    counts.pop("route_dev", None)
    counts.pop("vehicle_blocked", None)
    if counts:
        parts = [f"{n} x {_PLAIN_KIND.get(k, k)}" for k, n in counts.items()]
        share = lead.get("outside_route_lanes_pct")
        if "outside_route_lanes" in counts and share is not None:
            parts[list(counts).index("outside_route_lanes")] += (
                f" ({share:.1f} % of the distance driven)"
            )
        lines.append("infractions: " + ", ".join(parts))
    else:
        lines.append("infractions: none")
    if stands:
        longest = max(stands, key=lambda st: st.duration_s)
        times = "once" if len(stands) == 1 else f"{len(stands)} times"
        lines.append(
            f"stood still {times} for {MIN_STANDSTILL_S:.0f} s or more, "
            f"{sum(st.duration_s for st in stands):.0f} s in all "
            f"(longest {longest.duration_s:.0f} s, from t = {longest.start_s:.0f} s)"
        )
    else:
        lines.append(f"never stood still for {MIN_STANDSTILL_S:.0f} s or more")
    return lines


def _legend(modes: list[str]) -> list[tuple[str, str, tuple[int, int, int]]]:
    """(symbol, text, colour) of every mark in the picture."""
    from services.sim.world.graphics import MODE_COLOURS

    items = [("line", "planned route", _ROUTE_COLOUR)]
    for mode in modes:
        name = mode or "driver"
        items.append(
            ("line", f"driven path: {name}", MODE_COLOURS.get(mode, (255, 255, 255)))
        )
    items += [
        ("ring", "ego stood still (label: how long, from when)", _STAND_COLOUR),
        ("cross", "infraction (label: what, sim time)", _INFRACTION_COLOUR),
        ("square", "where the route ended (GOAL: where it should)", (255, 255, 255)),
        ("dot", "junction dots: signal lamps (at t = 0), stop signs", (200, 0, 0)),
    ]
    return items


def plot_route(
    record: dict[str, Any], traces: dict[str, Any], out: Path, town: Town
) -> Path | None:
    """The route's picture: the town, the planned and driven path (coloured by who
    drove), and marks for stand-stills, infractions, start and end, under a header
    with the scores and why the route ended. Returns None without a trace."""
    from services.sim.world.graphics import render_town

    trace = traces.get("trace") or []
    if not trace:
        return None
    route = np.array(traces.get("route_xy") or [], float).reshape(-1, 2)
    driven = np.array([[t[1], t[2]] for t in trace], float)
    modes = [str(t[4]) for t in trace]
    pts = np.vstack([p for p in (route, driven) if len(p)])
    lo, hi = pts.min(axis=0) - PLOT_MARGIN_M, pts.max(axis=0) + PLOT_MARGIN_M
    bounds = (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))
    render_town(
        town,
        out,
        route=route if len(route) >= 2 else None,
        driven=driven,
        driven_modes=modes,
        bounds=bounds,
        px_per_m=PLOT_PX_PER_M,
        max_px=PLOT_MAX_PX,
    )
    picture = Image.open(out).convert("RGB")
    stands = standstills(trace)
    _mark_map(
        picture,
        _MapFrame(bounds, PLOT_PX_PER_M, PLOT_MAX_PX),
        record,
        driven,
        route,
        stands,
    )

    lines = _header(record, stands)
    legend = _legend(list(dict.fromkeys(modes)))
    _sheet(picture, lines, legend, record["status"] == STATUS_COMPLETED).save(out)
    return out


def _legend_symbol(
    draw: ImageDraw.ImageDraw, x: float, y: float, symbol: str, colour: tuple
) -> None:
    if symbol == "line":
        draw.line((x, y, x + 28, y), fill=colour, width=5)
    elif symbol == "ring":
        draw.ellipse((x + 6, y - 8, x + 22, y + 8), outline=colour, width=3)
    elif symbol == "cross":
        draw.line((x + 7, y - 7, x + 21, y + 7), fill=colour, width=3)
        draw.line((x + 7, y + 7, x + 21, y - 7), fill=colour, width=3)
    elif symbol == "square":
        draw.rectangle(
            (x + 7, y - 7, x + 21, y + 7), fill=colour, outline=_INK, width=2
        )
    else:
        draw.ellipse((x + 9, y - 5, x + 19, y + 5), fill=colour, outline=_INK)


def _sheet(
    picture: Image.Image,
    lines: list[str],
    legend: list[tuple[str, str, tuple[int, int, int]]],
    ended_ok: bool,
) -> Image.Image:
    """The map picture between a header (``lines``; the first is the title, the
    third says how the route ended) and a legend that wraps to the width."""
    head_font, body_font = _font(20), _font(15)
    probe = ImageDraw.Draw(picture)
    line_h, pad, symbol_w, gap = 22, 10, 36, 28
    text_w = [probe.textlength(text, font=body_font) for _, text, _ in legend]
    head_w = [probe.textlength(lines[0], font=head_font)] + [
        probe.textlength(text, font=body_font) for text in lines[1:]
    ]
    width = int(max(picture.width, 900, max(head_w) + 2 * pad))
    spots, x, row = [], float(pad), 0
    for w in text_w:
        if x > pad and x + symbol_w + w > width - pad:
            x, row = float(pad), row + 1
        spots.append((x, row))
        x += symbol_w + w + gap
    head_h = pad * 2 + 28 + line_h * (len(lines) - 1)
    legend_h = pad * 2 + line_h * (row + 1)
    sheet = Image.new("RGB", (width, head_h + picture.height + legend_h), _HEADER_BG)
    sheet.paste(picture, (0, head_h))
    draw = ImageDraw.Draw(sheet)
    draw.text((pad, pad), lines[0], fill=_INK, font=head_font)
    for i, text in enumerate(lines[1:]):
        colour = _INK if i != 1 else ((0, 120, 40) if ended_ok else (190, 0, 0))
        draw.text((pad, pad + 28 + i * line_h), text, fill=colour, font=body_font)
    top = head_h + picture.height + pad
    for (symbol, text, colour), (x, row) in zip(legend, spots, strict=True):
        y = top + row * line_h + 8
        _legend_symbol(draw, x, y, symbol, colour)
        draw.text((x + symbol_w, y - 9), text, fill=_INK, font=body_font)
    return sheet


def plot_scores(records: list[dict[str, Any]], out: Path) -> Path:
    """Bars of DS and RC per route."""
    records = sorted(records, key=lambda r: r["index"])
    n = max(len(records), 1)
    row_h, left, width = 22, 190, 520
    img = Image.new("RGB", (left + width + 80, 40 + n * row_h), (255, 255, 255))
    d = ImageDraw.Draw(img)
    font = ImageFont.load_default()
    d.text(
        (10, 10),
        "driving score (blue) and route completion (grey) per route",
        fill=(0, 0, 0),
        font=font,
    )
    for i, r in enumerate(records):
        y = 34 + i * row_h
        ds, rc = r["scores"]["score_composed"], r["scores"]["score_route"]
        d.text((10, y + 4), route_file_id(r)[:28], fill=(0, 0, 0), font=font)
        d.rectangle(
            (left, y + 2, left + width * rc / 100, y + row_h - 4), fill=(200, 200, 200)
        )
        d.rectangle(
            (left, y + 6, left + width * ds / 100, y + row_h - 8), fill=(40, 110, 230)
        )
        d.text((left + width + 8, y + 4), f"{ds:5.1f}", fill=(0, 0, 0), font=font)
    out.parent.mkdir(parents=True, exist_ok=True)
    img.save(out)
    return out
