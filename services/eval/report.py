"""Results of an evaluation: ``results.json`` in the Leaderboard 1.0
``_checkpoint`` shape (plus our fields), per-route traces, PNG plots, and
the table printed at the end."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from services.sim.scoring import checkpoint

__all__ = ["format_table", "plot_route", "plot_scores", "write_results"]

_TRACE_KEYS = ("trace", "route_xy")


def split_trace(record: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """(record without bulky traces, the traces) of one route record."""
    lead = dict(record.get("lead", {}))
    traces = {k: lead.pop(k) for k in _TRACE_KEYS if k in lead}
    slim = dict(record)
    slim["lead"] = lead
    return slim, traces


def write_results(
    out_dir: Path, records: list[dict[str, Any]], total: int, meta: dict[str, Any]
) -> Path:
    """Write ``results.json`` and ``traces/<route>.json``; returns the results path."""
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "traces").mkdir(exist_ok=True)
    slim_records = []
    for record in records:
        slim, traces = split_trace(record)
        slim_records.append(slim)
        if traces:
            path = out_dir / "traces" / f"{record['route_id']}.json"
            path.write_text(json.dumps({"route_id": record["route_id"], **traces}))
    result = checkpoint(sorted(slim_records, key=lambda r: r["index"]), total)
    result["lead"] = meta
    path = out_dir / "results.json"
    path.write_text(json.dumps(result, indent=2))
    return path


def format_table(records: list[dict[str, Any]], total: int) -> str:
    """A fixed-width table of every route plus the global scores."""
    from services.sim.scoring import global_record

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
                r["route_id"],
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


def plot_route(
    record: dict[str, Any], traces: dict[str, Any], out: Path
) -> Path | None:
    """The town with the route and the driven path coloured by arbiter mode."""
    from services.sim.world.graphics import render_town
    from services.sim.world.towns import load_town

    town_name = record.get("lead", {}).get("town")
    trace = traces.get("trace") or []
    if not town_name or not trace:
        return None
    try:
        town = (
            load_town(town_name)
            if not town_name.startswith("procedural-")
            else load_town("procedural", int(town_name.split("-", 1)[1]))
        )
    except ValueError:
        return None
    route = np.array(traces.get("route_xy") or [], float).reshape(-1, 2)
    driven = np.array([[t[1], t[2]] for t in trace], float)
    modes = [str(t[4]) for t in trace]
    pts = np.vstack([p for p in (route, driven) if len(p)])
    lo, hi = pts.min(axis=0) - 60.0, pts.max(axis=0) + 60.0
    s = record["scores"]
    title = (
        f"{record['route_id']}  {record['status']}  "
        f"DS {s['score_composed']:.1f}  RC {s['score_route']:.1f}"
    )
    return render_town(
        town,
        out,
        route=route if len(route) >= 2 else None,
        driven=driven,
        driven_modes=modes,
        bounds=(float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])),
        title=title,
        px_per_m=2.0,
        max_px=1600,
    )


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
        d.text((10, y + 4), r["route_id"][:28], fill=(0, 0, 0), font=font)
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
