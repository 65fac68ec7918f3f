"""Results of an evaluation: ``results.json`` in the Leaderboard 1.0
``_checkpoint`` shape (plus our fields), per-route traces, PNG plots, and
the table printed at the end.

A route's map is the town drawn from the map the world service sent, the
planned route, the driven path coloured by who was driving (the arbiter's
mode), and marks a reader needs without knowing the code: where the ego
stood still and for how long, where each infraction happened, where the
LLM was consulted and what it chose, where scenarios fired, where the
route ended and why. Its timeline is :mod:`services.eval.timeline`.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image, ImageDraw

from services.driving.road import Town
from services.eval.draw import (
    DECISION_COLOUR,
    INFRACTION_COLOUR,
    INK,
    Labels,
    font,
    mode_colour,
    mode_words,
    modes_in_order,
)
from services.eval.timeline import choice_counts, decision_times
from services.sim.scoring import (
    BLOCKED_SPEED_MPS,
    BLOCKED_TIME_S,
    DEVIATION_MAX_DISTANCE_M,
    STATUS_BLOCKED,
    STATUS_COMPLETED,
    STATUS_DEVIATED,
    STATUS_TIMED_OUT,
    InfractionKind,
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
    "record_name",
    "route_file_id",
    "split_trace",
    "standstills",
    "table_one",
    "write_results",
    "write_trace",
]

_TRACE_KEYS = ("trace", "route_xy", "arbiter")
"""Bulky per-route series that go to ``traces/<route>.json``, not the results."""

MIN_STANDSTILL_S = 2.0
"""Stand-stills shorter than this are not marked on the route plot."""

PLOT_PX_PER_M = 2.0
PLOT_MAX_PX = 1600
PLOT_MARGIN_M = 60.0


def route_file_id(record: dict[str, Any]) -> str:
    """The route's id in its route file (the record's own id is the Leaderboard's
    ``RouteScenario_<n>``)."""
    return str(record.get("lead", {}).get("route_file_id") or record["route_id"])


def record_name(record: dict[str, Any], repetitions: int = 1) -> str:
    """File name stem of a record's trace and plots: the route file's id, with
    ``.<repetition>`` when the evaluation repeats routes."""
    name = route_file_id(record)
    if repetitions > 1:
        name += f".{int(record.get('lead', {}).get('repetition', 0))}"
    return name


def split_trace(record: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """(record without bulky traces, the traces) of one route record."""
    lead = dict(record.get("lead", {}))
    traces = {k: lead.pop(k) for k in _TRACE_KEYS if k in lead}
    slim = dict(record)
    slim["lead"] = lead
    return slim, traces


def write_trace(out_dir: Path, name: str, traces: dict[str, Any]) -> Path:
    """``traces/<name>.json``: the world's trace (``[t, x, y, v, mode]`` every 10
    ticks), the route's polyline and the arbiter's state samples."""
    path = out_dir / "traces" / f"{name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"route_id": name, **traces}))
    return path


def write_results(
    out_dir: Path,
    records: list[dict[str, Any]],
    total: int,
    meta: dict[str, Any],
    sensors: Sequence[str] = (),
) -> Path:
    """Write ``results.json`` (and ``traces/<route>.json`` of the records that
    still carry their traces); returns the results path.

    ``sensors`` are the agent's sensors under the Leaderboard 1.0 names; the
    file is replaced atomically, so an interrupted run always leaves a
    readable checkpoint.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "traces").mkdir(exist_ok=True)
    repetitions = int(meta.get("repetitions", 1))
    slim_records = []
    for record in records:
        slim, traces = split_trace(record)
        slim_records.append(slim)
        if traces:
            write_trace(out_dir, record_name(record, repetitions), traces)
    result = checkpoint(sorted(slim_records, key=lambda r: r["index"]), total, sensors)
    result["lead"] = meta
    path = out_dir / "results.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(result, indent=2))
    tmp.replace(path)
    return path


# --------------------------------------------------------------------------------------
# The tables
# --------------------------------------------------------------------------------------


def _driven_km(record: dict[str, Any]) -> float:
    return (
        float(record["scores"]["score_route"])
        / 100.0
        * float(record["meta"].get("route_length", 0.0))
        / 1000.0
    )


def format_table(
    records: list[dict[str, Any]], total: int, repetitions: int = 1
) -> str:
    """Every route (status, DS, RC, IP, km driven, infractions, LLM decisions,
    sim time), then :func:`table_one`."""
    cols = (
        f"{'route':<26} {'status':<32} {'DS':>6} {'RC':>6} {'IP':>5} {'km':>5} "
        f"{'infr':>4} {'LLM':>3} {'time s':>7}"
    )
    rows = [cols, "-" * len(cols)]
    for r in sorted(records, key=lambda r: r["index"]):
        s = r["scores"]
        count = sum(len(v) for v in r["infractions"].values())
        calls = len(r.get("lead", {}).get("decisions") or [])
        rows.append(
            f"{record_name(r, repetitions)[:26]:<26} {str(r['status'])[:32]:<32} "
            f"{s['score_composed']:6.1f} {s['score_route']:6.1f} "
            f"{s['score_penalty']:5.2f} {_driven_km(r):5.2f} {count:4d} {calls:3d} "
            f"{float(r['meta'].get('duration_game', 0.0)):7.1f}"
        )
    return "\n".join([*rows, "", table_one(records, total)])


def table_one(records: list[dict[str, Any]], total: int) -> str:
    """The global figures in the shape of the paper's Table I: DS, RC, IP (the
    Leaderboard's means over all ``total`` routes, a missing one counting as 0),
    route timeouts and agent blocked (count and per km), then the infractions of
    each kind per driven km (count / km, the corrected Leaderboard rate)."""
    g = global_record(records, total)
    km = float(g["lead"]["driven_km"])
    counts = {
        str(kind): sum(len(r["infractions"].get(str(kind), [])) for r in records)
        for kind in InfractionKind
    }

    def per_km(n: int) -> str:
        return f"{n / km:.2f}/km" if km > 0 else "-"

    s = g["scores"]
    head = (
        f"{'':<26} {'DS':>7} {'RC':>7} {'IP':>6} {'route timeouts':>16} "
        f"{'agent blocked':>15} {'infractions':>13}"
    )
    timeouts, blocked = counts["route_timeout"], counts["vehicle_blocked"]
    total_rate = g["lead"]["infractions_per_km_total"]
    row = (
        f"{f'GLOBAL ({len(records)}/{total} routes)':<26} "
        f"{s['score_composed']:7.2f} {s['score_route']:7.2f} "
        f"{s['score_penalty']:6.3f} {f'{timeouts} ({per_km(timeouts)})':>16} "
        f"{f'{blocked} ({per_km(blocked)})':>15} "
        f"{(f'{total_rate:.2f}/km' if total_rate is not None else '-'):>13}"
    )

    def rate(kind: str) -> str:
        return f"{counts[kind] / km if km > 0 else 0.0:.2f}"

    return "\n".join(
        [
            head,
            row,
            f"infractions per km over {km:.2f} km driven:",
            f"  collisions with pedestrians {rate('collisions_pedestrian')}, "
            f"vehicles {rate('collisions_vehicle')}, "
            f"static objects {rate('collisions_layout')} | "
            f"red lights {rate('red_light')} | stop signs {rate('stop_infraction')}",
            f"  off-lane {rate('outside_route_lanes')} | "
            f"route deviations {rate('route_dev')} | "
            f"route timeouts {rate('route_timeout')} | "
            f"agent blocked {rate('vehicle_blocked')}",
            "DS driving score, RC route completion [%], IP infraction penalty: "
            "Leaderboard 1.0 means over the routes;",
            "infractions: penalised events (collisions, lights, signs, off-lane) "
            "per driven km",
        ]
    )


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
# The route's map
# --------------------------------------------------------------------------------------

_STAND_COLOUR = (255, 255, 255)
_ROUTE_COLOUR = (70, 130, 255)
_SCENARIO_COLOUR = (255, 225, 120)
_HEADER_BG = (250, 250, 250)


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

    def pts(self, xy: np.ndarray) -> list[tuple[float, float]]:
        return [self.px(float(x), float(y)) for x, y in xy]


@dataclass(frozen=True)
class _Tag:
    """A label to place next to a mark at ``(u, v)`` whose radius is ``r_px``."""

    u: float
    v: float
    r_px: float
    text: str
    colour: tuple[int, int, int]


def _ring(draw: ImageDraw.ImageDraw, u: float, v: float, r: float, colour) -> None:
    draw.ellipse((u - r - 1, v - r - 1, u + r + 1, v + r + 1), outline=INK, width=5)
    draw.ellipse((u - r, v - r, u + r, v + r), outline=colour, width=3)


def _cross(draw: ImageDraw.ImageDraw, u: float, v: float, r: float, colour) -> None:
    for du in (-r, r):
        draw.line((u - du, v - r, u + du, v + r), fill=(0, 0, 0), width=6)
        draw.line((u - du, v - r, u + du, v + r), fill=colour, width=3)


def _diamond(draw: ImageDraw.ImageDraw, u: float, v: float, r: float, colour) -> None:
    draw.polygon(
        [(u, v - r), (u + r, v), (u, v + r), (u - r, v)], fill=colour, outline=INK
    )


def _triangle(draw: ImageDraw.ImageDraw, u: float, v: float, r: float, colour) -> None:
    draw.polygon(
        [(u, v - r), (u + r, v + 0.8 * r), (u - r, v + 0.8 * r)],
        fill=colour,
        outline=INK,
    )


def _at_time(trace: Sequence[Sequence[Any]], t_s: float) -> tuple[float, float]:
    """The ego's position at sim time ``t_s``, interpolated on the trace."""
    ts = np.array([float(r[0]) for r in trace])
    xs = np.array([float(r[1]) for r in trace])
    ys = np.array([float(r[2]) for r in trace])
    return float(np.interp(t_s, ts, xs)), float(np.interp(t_s, ts, ys))


def _along(route: np.ndarray, s_m: float) -> tuple[float, float] | None:
    """The point ``s_m`` metres along the route polyline."""
    if len(route) < 2:
        return None
    s = np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(route, axis=0).T))))
    return float(np.interp(s_m, s, route[:, 0])), float(np.interp(s_m, s, route[:, 1]))


DECISION_MERGE_M = 8.0
"""LLM decisions taking effect this close to the previous one share one mark."""


def _decision_places(
    trace: Sequence[Sequence[Any]], lead: dict[str, Any]
) -> list[tuple[list[float], list[str], tuple[float, float]]]:
    """(times, choices, where) of the LLM decisions, those in a row at one place
    (a car waiting through several HOLDs) joined, placed where the ego was
    when each took effect."""
    out: list[tuple[list[float], list[str], tuple[float, float]]] = []
    for _, effect_s, decision, _ in decision_times(lead.get("decisions") or []):
        x, y = _at_time(trace, effect_s)
        if out and math.dist(out[-1][2], (x, y)) < DECISION_MERGE_M:
            out[-1][0].append(effect_s)
            out[-1][1].append(decision)
        else:
            out.append(([effect_s], [decision], (x, y)))
    return out


def _draw_path(
    draw: ImageDraw.ImageDraw,
    frame: _MapFrame,
    route: np.ndarray,
    driven: np.ndarray,
    modes: list[str],
) -> None:
    """The planned route, thin, under the driven path, thick and coloured by
    mode, with a dark edge so that it reads on asphalt and grass alike."""
    if len(route) >= 2:
        draw.line(frame.pts(route), fill=_ROUTE_COLOUR, width=3, joint="curve")
    if len(driven) < 2:
        return
    width = 5
    draw.line(frame.pts(driven), fill=(0, 0, 0), width=width + 4, joint="curve")
    start = 0
    for i in range(1, len(driven) + 1):
        if i == len(driven) or modes[i] != modes[start]:
            seg = driven[max(start - 1, 0) : i]
            if len(seg) >= 2:
                draw.line(frame.pts(seg), fill=mode_colour(modes[start]), width=width)
            start = i


def _mark_map(
    image: Image.Image,
    frame: _MapFrame,
    record: dict[str, Any],
    trace: Sequence[Sequence[Any]],
    route: np.ndarray,
    stands: list[Standstill],
) -> None:
    """Scenarios, stand-stills, LLM decisions, infractions, start and end, drawn on
    the town picture; the labels go on last, the most telling first, so that
    none covers another."""
    driven = np.array([[t[1], t[2]] for t in trace], float).reshape(-1, 2)
    draw = ImageDraw.Draw(image)
    _draw_path(draw, frame, route, driven, [str(t[4]) for t in trace])
    lead = record.get("lead", {})
    tags: list[_Tag] = []
    done = record["status"] == STATUS_COMPLETED
    end = driven[-1] if len(driven) else (route[0] if len(route) else None)
    if end is not None:
        u, v = frame.px(float(end[0]), float(end[1]))
        draw.rectangle(
            (u - 7, v - 7, u + 7, v + 7), fill=(255, 255, 255), outline=INK, width=2
        )
        status = str(record["status"]).removeprefix("Failed - ")
        text = "END (completed)" if done else f"END: {status}"
        tags.append(_Tag(u, v, 8.0, text, (255, 255, 255)))
    for event in lead.get("events", []):
        if event["kind"] in ("outside_route_lanes", "route_timeout"):
            continue  # not a place: the share is in the header, the end is marked
        u, v = frame.px(float(event["x_m"]), float(event["y_m"]))
        _cross(draw, u, v, 9.0, INFRACTION_COLOUR)
        what = _PLAIN_KIND.get(event["kind"], event["kind"])
        tags.append(
            _Tag(u, v, 10.0, f"{what} at t={event['sim_time_s']:.0f} s", (255, 90, 90))
        )
    for times, choices, (x, y) in _decision_places(trace, lead):
        u, v = frame.px(x, y)
        _diamond(draw, u, v, 8.0, DECISION_COLOUR)
        if len(choices) == 1:
            text = f"LLM: {choices[0]} (t={times[0]:.0f} s)"
        else:
            text = (
                f"LLM x{len(choices)} (t={times[0]:.0f}-{times[-1]:.0f} s): "
                f"{choice_counts(choices)}"
            )
        tags.append(_Tag(u, v, 9.0, text, DECISION_COLOUR))
    if len(route):
        u, v = frame.px(float(route[0, 0]), float(route[0, 1]))
        draw.ellipse((u - 6, v - 6, u + 6, v + 6), fill=(120, 220, 255), outline=INK)
        tags.append(_Tag(u, v, 6.0, "START", (120, 220, 255)))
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
    for scenario in lead.get("scenarios", []):
        at = _along(route, float(scenario["trigger_m"]))
        if at is None:
            continue
        u, v = frame.px(*at)
        _triangle(draw, u, v, 8.0, _SCENARIO_COLOUR)
        words = str(scenario["type"]).replace("_", " ")
        if not scenario.get("fired", True):
            words += " (not reached)"
        tags.append(_Tag(u, v, 9.0, f"scenario: {words}", _SCENARIO_COLOUR))
    _scale_bar(draw, frame, image.height)
    labels = Labels(draw, font(15))
    labels.taken += [
        (t.u - t.r_px, t.v - t.r_px, t.u + t.r_px, t.v + t.r_px) for t in tags
    ]
    for tag in tags:
        labels.place(tag.u, tag.v, tag.r_px, tag.text, tag.colour)


def _scale_bar(draw: ImageDraw.ImageDraw, frame: _MapFrame, height: int) -> None:
    """A bar of a round length in metres at the bottom left of the map."""
    metres = next(m for m in (10, 20, 50, 100, 200, 500, 1000) if m * frame.k >= 60)
    x0, y = 14.0, height - 18.0
    x1 = x0 + metres * frame.k
    draw.rectangle((x0 - 6, y - 22, x1 + 8, y + 8), fill=(255, 255, 255))
    draw.line((x0, y, x1, y), fill=INK, width=3)
    for x in (x0, x1):
        draw.line((x, y - 5, x, y + 5), fill=INK, width=2)
    draw.text(
        ((x0 + x1) / 2, y - 4), f"{metres} m", fill=INK, font=font(13), anchor="mb"
    )


def _header(record: dict[str, Any], stands: list[Standstill]) -> list[str]:
    s = record["scores"]
    lead = record.get("lead", {})
    meta = record.get("meta", {})
    length_m = float(meta.get("route_length", 0.0))
    rep = lead.get("repetition")
    title = f"{route_file_id(record)}  ({record['route_id']}, {lead.get('town', '?')}"
    title += f", repetition {rep}, seed {lead.get('seed')})" if rep else ")"
    lines = [
        title,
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
    decisions = decision_times(lead.get("decisions") or [])
    if decisions:
        first, last = decisions[0][1], decisions[-1][1]
        when = (
            f"at t={first:.0f} s"
            if len(decisions) == 1
            else (f"from t={first:.0f} s to {last:.0f} s")
        )
        lines.append(
            f"LLM consulted {len(decisions)} time(s) {when}: "
            f"{choice_counts([d for _, _, d, _ in decisions])}"
        )
    modes = lead.get("mode_time_s") or {}
    if len(modes) > 1:
        lines.append(
            "sim time per mode: "
            + ", ".join(f"{m} {sec:.0f} s" for m, sec in modes.items() if sec)
        )
    return lines


def _legend(
    modes: list[str], record: dict[str, Any]
) -> list[tuple[str, str, tuple[int, int, int]]]:
    """(symbol, text, colour) of every kind of mark in the picture."""
    lead = record.get("lead", {})
    items = [("line", "planned route", _ROUTE_COLOUR)]
    items += [
        ("line", f"driven: {mode_words(mode)}", mode_colour(mode))
        for mode in modes_in_order(modes)
    ]
    items.append(
        ("ring", "ego stood still (label: how long, from when)", _STAND_COLOUR)
    )
    items.append(("cross", "infraction (label: what, sim time)", INFRACTION_COLOUR))
    if lead.get("decisions"):
        items.append(
            (
                "diamond",
                "LLM decision takes effect (label: its choice)",
                DECISION_COLOUR,
            )
        )
    if lead.get("scenarios"):
        items.append(("triangle", "scenario trigger point", _SCENARIO_COLOUR))
    items += [
        ("square", "where the route ended (GOAL: where it should)", (255, 255, 255)),
        ("dot", "junction dots: signal lamps (at t = 0), stop signs", (200, 0, 0)),
    ]
    return items


def plot_route(
    record: dict[str, Any], traces: dict[str, Any], out: Path, town: Town
) -> Path | None:
    """The route's picture: the town, the planned and driven path (coloured by who
    drove), and marks for stand-stills, infractions, LLM decisions, scenarios,
    start and end, under a header with the scores and why the route ended.
    Returns None without a trace."""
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
    render_town(town, out, bounds=bounds, px_per_m=PLOT_PX_PER_M, max_px=PLOT_MAX_PX)
    picture = Image.open(out).convert("RGB")
    stands = standstills(trace)
    _mark_map(
        picture,
        _MapFrame(bounds, PLOT_PX_PER_M, PLOT_MAX_PX),
        record,
        trace,
        route,
        stands,
    )
    lines = _header(record, stands)
    legend = _legend(modes, record)
    _sheet(picture, lines, legend, record["status"] == STATUS_COMPLETED).save(out)
    return out


def _legend_symbol(
    draw: ImageDraw.ImageDraw, x: float, y: float, symbol: str, colour: tuple
) -> None:
    if symbol == "line":
        draw.line((x, y, x + 28, y), fill=(0, 0, 0), width=8)
        draw.line((x + 1, y, x + 27, y), fill=colour, width=5)
    elif symbol == "ring":
        _ring(draw, x + 14, y, 7, colour)
    elif symbol == "cross":
        _cross(draw, x + 14, y, 7, colour)
    elif symbol == "diamond":
        _diamond(draw, x + 14, y, 8, colour)
    elif symbol == "triangle":
        _triangle(draw, x + 14, y, 8, colour)
    elif symbol == "square":
        draw.rectangle((x + 7, y - 7, x + 21, y + 7), fill=colour, outline=INK, width=2)
    else:
        draw.ellipse((x + 9, y - 5, x + 19, y + 5), fill=colour, outline=INK)


def _sheet(
    picture: Image.Image,
    lines: list[str],
    legend: list[tuple[str, str, tuple[int, int, int]]],
    ended_ok: bool,
) -> Image.Image:
    """The map picture between a header (``lines``; the first is the title, the
    third says how the route ended) and a legend that wraps to the width. The
    legend sits on the map's dark grass colour, so that its symbols look as they
    do on the map."""
    head_font, body_font = font(20), font(15)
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
    top = head_h + picture.height
    draw.rectangle((0, top, width, top + legend_h), fill=(70, 84, 64))
    draw.text((pad, pad), lines[0], fill=INK, font=head_font)
    for i, text in enumerate(lines[1:]):
        colour = INK if i != 1 else ((0, 120, 40) if ended_ok else (190, 0, 0))
        draw.text((pad, pad + 28 + i * line_h), text, fill=colour, font=body_font)
    for (symbol, text, colour), (x, row) in zip(legend, spots, strict=True):
        y = top + pad + row * line_h + 8
        _legend_symbol(draw, x, y, symbol, colour)
        draw.text((x + symbol_w, y - 9), text, fill=(255, 255, 255), font=body_font)
    return sheet


# --------------------------------------------------------------------------------------
# The run's score bars
# --------------------------------------------------------------------------------------

_RC_COLOUR = (200, 200, 200)
_DS_COLOUR = (40, 110, 230)


def plot_scores(
    records: list[dict[str, Any]],
    out: Path,
    total: int | None = None,
    title: str = "",
    repetitions: int = 1,
) -> Path:
    """Bars per route: route completion (grey, behind) and driving score (blue,
    in front) on a 0-100 scale, the IP and the status beside them, and the
    global means (the Leaderboard's, over ``total`` routes) as the last row."""
    records = sorted(records, key=lambda r: r["index"])
    total = total or max(len(records), 1)
    rows = [
        (record_name(r, repetitions), r["scores"], str(r["status"])) for r in records
    ]
    if records:
        g = global_record(records, total)["scores"]
        rows.append((f"GLOBAL ({len(records)}/{total})", g, ""))
    body, small, head = font(15), font(13), font(20)
    probe = ImageDraw.Draw(Image.new("RGB", (1, 1)))
    left = int(max([probe.textlength(n, font=body) for n, _, _ in rows] + [120]) + 24)
    bar_w, row_h, top = 600, 30, 84
    width = left + bar_w + 380
    img = Image.new("RGB", (width, top + len(rows) * row_h + 70), (255, 255, 255))
    d = ImageDraw.Draw(img)
    d.text((10, 10), title or "Scores per route", fill=INK, font=head)
    d.rectangle((10, 44, 34, 58), fill=_RC_COLOUR)
    d.text((40, 51), "route completion RC [%]", fill=INK, font=body, anchor="lm")
    d.rectangle((250, 46, 274, 56), fill=_DS_COLOUR)
    d.text(
        (280, 51),
        "driving score DS = RC x infraction penalty IP",
        fill=INK,
        font=body,
        anchor="lm",
    )
    bottom = top + len(rows) * row_h
    for pct in range(0, 101, 10):
        x = left + bar_w * pct / 100
        d.line((x, top - 4, x, bottom), fill=(225, 225, 225))
        d.text((x, bottom + 6), str(pct), fill=INK, font=small, anchor="mt")
    d.text(
        (left + bar_w / 2, bottom + 26),
        "score (0-100)",
        fill=INK,
        font=body,
        anchor="mt",
    )
    for i, (name, s, status) in enumerate(rows):
        y = top + i * row_h
        if not status:
            d.line((10, y, width - 10, y), fill=(120, 120, 120))
        ds, rc = float(s["score_composed"]), float(s["score_route"])
        d.text((10, y + row_h / 2), name, fill=INK, font=body, anchor="lm")
        d.rectangle(
            (left, y + 4, left + bar_w * rc / 100, y + row_h - 4), fill=_RC_COLOUR
        )
        d.rectangle(
            (left, y + 9, left + bar_w * ds / 100, y + row_h - 9), fill=_DS_COLOUR
        )
        text = f"DS {ds:5.1f}  RC {rc:5.1f}  IP {float(s['score_penalty']):.2f}"
        d.text(
            (left + bar_w + 10, y + row_h / 2), text, fill=INK, font=body, anchor="lm"
        )
        if status and status != STATUS_COMPLETED:
            d.text(
                (left + bar_w + 230, y + row_h / 2),
                status.removeprefix("Failed - ")[:22],
                fill=(190, 0, 0),
                font=small,
                anchor="lm",
            )
    out.parent.mkdir(parents=True, exist_ok=True)
    img.save(out)
    return out
