"""``lead ablation``: the paper's ablation (Table II) as one command.

``lead ablation --routes routes/ablation_long.yaml --seeds 0 1`` drives the
same routes with the same seeds twice, once with the end-to-end stack alone
(``ad``: planner + fast safety controller) and once with the slow system on
(``lead``), then prints per route and overall, for each agent: driving score,
route completion, infraction penalty, route timeouts, agent blocked and the
traversal time, with the relative change of LeAD against AD in route
completion and traversal time; every figure is the mean ± sample standard
deviation over the seeds. It writes ``ablation.json`` and ``ablation.png``
(grouped bars per route, and the time spent in each arbiter mode).

Traversal time is reported two ways: the sim time a route took, and the sim
time per driven kilometre. A route that ends blocked stops early, so its
raw time says little about how fast the route was traversed; the per-km
figure compares like with like and is the one the relative change uses.

The aggregation below is pure: it takes the records of finished runs
(``results.json`` of ``lead eval``) and returns plain values.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from services.eval.report import route_file_id
from services.sim.scoring import STATUS_BLOCKED, STATUS_TIMED_OUT

__all__ = [
    "AGENTS",
    "AgentFigures",
    "Stat",
    "ablation_table",
    "build_parser",
    "main",
    "plot_ablation",
    "relative_change_pct",
    "summarise",
]

AGENTS: tuple[str, ...] = ("ad", "lead")
"""The two arms of the ablation: without and with the slow system."""

LABELS = {"ad": "AD", "lead": "LeAD"}


@dataclass(frozen=True)
class Stat:
    """Mean and sample standard deviation over seeds (std None for one seed)."""

    mean: float | None
    std: float | None
    n: int

    @staticmethod
    def of(values: Sequence[float | None]) -> Stat:
        kept = [float(v) for v in values if v is not None and math.isfinite(v)]
        if not kept:
            return Stat(None, None, 0)
        mean = math.fsum(kept) / len(kept)
        std = statistics.stdev(kept) if len(kept) > 1 else None
        return Stat(mean, std, len(kept))

    def text(self, digits: int = 1) -> str:
        if self.mean is None:
            return "-"
        if self.std is None:
            return f"{self.mean:.{digits}f}"
        return f"{self.mean:.{digits}f}±{self.std:.{digits}f}"


@dataclass(frozen=True)
class AgentFigures:
    """One agent's figures over a set of routes (one route, or all)."""

    ds: Stat
    rc: Stat
    ip: Stat
    timeouts: Stat
    blocked: Stat
    time_s: Stat
    time_per_km_s: Stat
    collisions: Stat
    mode_time_s: dict[str, Stat] = field(default_factory=dict)


def _route_time_per_km(record: Mapping[str, Any]) -> float | None:
    driven_km = (
        float(record["scores"]["score_route"])
        / 100.0
        * float(record["meta"]["route_length"])
        / 1000.0
    )
    if driven_km <= 0.0:
        return None
    return float(record["meta"]["duration_game"]) / driven_km


def _collisions(record: Mapping[str, Any]) -> int:
    inf = record["infractions"]
    return sum(
        len(inf.get(key, []))
        for key in ("collisions_pedestrian", "collisions_vehicle", "collisions_layout")
    )


def _per_seed(records: Sequence[Mapping[str, Any]]) -> dict[str, float | None]:
    """Means over the routes of one seed's run (routes counted as in LB1)."""
    n = len(records)
    if n == 0:
        return {}
    time_per_km = [_route_time_per_km(r) for r in records]
    kept = [t for t in time_per_km if t is not None]
    return {
        "ds": math.fsum(float(r["scores"]["score_composed"]) for r in records) / n,
        "rc": math.fsum(float(r["scores"]["score_route"]) for r in records) / n,
        "ip": math.fsum(float(r["scores"]["score_penalty"]) for r in records) / n,
        "timeouts": float(sum(r["status"] == STATUS_TIMED_OUT for r in records)),
        "blocked": float(sum(r["status"] == STATUS_BLOCKED for r in records)),
        "time_s": math.fsum(float(r["meta"]["duration_game"]) for r in records) / n,
        "time_per_km_s": (math.fsum(kept) / len(kept)) if kept else None,
        "collisions": float(sum(_collisions(r) for r in records)),
    }


def _mode_times(records: Sequence[Mapping[str, Any]]) -> dict[str, float]:
    out: dict[str, float] = {}
    for record in records:
        for mode, seconds in (record.get("lead", {}).get("mode_time_s") or {}).items():
            out[mode] = out.get(mode, 0.0) + float(seconds)
    n = max(len(records), 1)
    return {mode: total / n for mode, total in out.items()}


def _figures(runs: Sequence[Sequence[Mapping[str, Any]]]) -> AgentFigures:
    """Figures over seeds; ``runs`` holds one list of route records per seed."""
    per = [_per_seed(run) for run in runs if run]
    modes: dict[str, list[float]] = {}
    for run in runs:
        for mode, seconds in _mode_times(run).items():
            modes.setdefault(mode, []).append(seconds)

    def stat(key: str) -> Stat:
        return Stat.of([p.get(key) for p in per])

    return AgentFigures(
        ds=stat("ds"),
        rc=stat("rc"),
        ip=stat("ip"),
        timeouts=stat("timeouts"),
        blocked=stat("blocked"),
        time_s=stat("time_s"),
        time_per_km_s=stat("time_per_km_s"),
        collisions=stat("collisions"),
        mode_time_s={mode: Stat.of(values) for mode, values in sorted(modes.items())},
    )


def relative_change_pct(base: float | None, new: float | None) -> float | None:
    """``(new - base) / base`` in percent; None when undefined."""
    if base is None or new is None or base == 0.0:
        return None
    return (new - base) / abs(base) * 100.0


def summarise(
    runs: Mapping[str, Mapping[int, Sequence[Mapping[str, Any]]]],
    route_ids: Sequence[str],
) -> dict[str, Any]:
    """The ablation's figures from finished runs.

    ``runs[agent][seed]`` is the list of route records of that run. Returns
    ``{"routes": {route_id: {agent: AgentFigures, "change": ...}},
    "overall": {...}, "seeds": [...]}`` as plain values.
    """
    seeds = sorted({seed for by_seed in runs.values() for seed in by_seed})

    def block(select: Sequence[str] | None) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for agent in AGENTS:
            per_seed = []
            for seed in seeds:
                records = runs.get(agent, {}).get(seed, [])
                if select is not None:
                    records = [r for r in records if route_file_id(r) in select]
                per_seed.append(list(records))
            out[agent] = _figures(per_seed)
        ad, le = out["ad"], out["lead"]
        out["change"] = {
            "rc_pct": relative_change_pct(ad.rc.mean, le.rc.mean),
            "time_per_km_pct": relative_change_pct(
                ad.time_per_km_s.mean, le.time_per_km_s.mean
            ),
            "time_pct": relative_change_pct(ad.time_s.mean, le.time_s.mean),
            "ds_pct": relative_change_pct(ad.ds.mean, le.ds.mean),
        }
        return out

    return {
        "seeds": seeds,
        "routes": {route_id: block([route_id]) for route_id in route_ids},
        "overall": block(None),
    }


def _plain(value: Any) -> Any:
    if isinstance(value, AgentFigures):
        return {k: _plain(v) for k, v in asdict(value).items()}
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    return value


def _pct(value: float | None) -> str:
    return "-" if value is None else f"{value:+.1f}%"


def ablation_table(summary: Mapping[str, Any]) -> str:
    """The paper's Table II shape, per route and overall."""
    head = (
        f"{'route':<16} {'agent':<5} {'DS':>11} {'RC':>11} {'IP':>10} "
        f"{'timeouts':>8} {'blocked':>8} {'time s':>11} {'s/km':>11} "
        f"{'coll.':>6}"
    )
    lines = [head, "-" * len(head)]
    blocks = [*summary["routes"].items(), ("OVERALL", summary["overall"])]
    for name, block in blocks:
        for agent in AGENTS:
            f: AgentFigures = block[agent]
            lines.append(
                f"{name:<16} {LABELS[agent]:<5} {f.ds.text():>11} {f.rc.text():>11} "
                f"{f.ip.text(2):>10} {f.timeouts.text():>8} {f.blocked.text():>8} "
                f"{f.time_s.text():>11} {f.time_per_km_s.text():>11} "
                f"{f.collisions.text():>6}"
            )
        change = block["change"]
        lines.append(
            f"{'':<16} {'Δ':<5} RC {_pct(change['rc_pct'])}, traversal time per km "
            f"{_pct(change['time_per_km_pct'])} (route time {_pct(change['time_pct'])})"
        )
        lines.append("")
    seeds = summary["seeds"]
    lines.append(
        f"mean ± sample std over seeds {', '.join(str(s) for s in seeds)}; "
        "Δ = LeAD relative to AD"
    )
    return "\n".join(lines)


def plot_ablation(summary: Mapping[str, Any], out: Path, title: str = "") -> Path:
    """Three panels, per route and overall, AD beside LeAD (mean over seeds,
    whiskers one sample std): route completion and driving score; traversal
    time per driven km with LeAD's relative change; sim time per arbiter mode
    as stacked bars in the colours of the route maps."""
    from PIL import Image, ImageDraw

    from services.eval.draw import INK, font, mode_colour, mode_words, modes_in_order
    from services.eval.timeline import nice_ticks, nice_top

    groups = [*summary["routes"].items(), ("overall", summary["overall"])]
    head, body, small = font(20), font(15), font(13)
    colours = {
        ("ad", "rc"): (205, 205, 205),
        ("ad", "ds"): (120, 120, 120),
        ("lead", "rc"): (160, 195, 245),
        ("lead", "ds"): (40, 110, 230),
    }
    bar_w, left, group_gap = 26, 80, 40
    group_w = 4 * bar_w + 3 * 4 + group_gap
    width = max(left + len(groups) * group_w + 40, 1000)
    score_top, score_h = 140, 240
    time_top, time_h = score_top + score_h + 110, 160
    modes = modes_in_order(
        m for _, b in groups for a in AGENTS for m in b[a].mode_time_s
    )
    mode_top = time_top + time_h + 110
    mode_rows = 2 * len(groups)
    height = mode_top + mode_rows * 22 + 120
    img = Image.new("RGB", (width, height), (255, 255, 255))
    d = ImageDraw.Draw(img)
    seeds = ", ".join(str(x) for x in summary["seeds"])
    d.text((10, 10), title or "Ablation: AD against LeAD", fill=INK, font=head)
    d.text(
        (10, 38),
        "AD = end-to-end planner and fast safety controller only; LeAD = the same "
        "with the LLM slow system. Mean over seeds "
        f"{seeds}; whiskers: ± one sample std.",
        fill=INK,
        font=body,
    )
    x = 10
    for (agent, key), colour in colours.items():
        what = "route completion RC" if key == "rc" else "driving score DS"
        text = f"{LABELS[agent]} {what}"
        d.rectangle((x, 66, x + 22, 80), fill=colour, outline=INK)
        d.text((x + 28, 73), text, fill=INK, font=body, anchor="lm")
        x += 60 + int(d.textlength(text, font=body))

    def whisker(xc: float, y_of, stat: Stat) -> None:
        if stat.mean is None or stat.std is None:
            return
        y0, y1 = y_of(stat.mean - stat.std), y_of(stat.mean + stat.std)
        d.line((xc, y0, xc, y1), fill=INK, width=1)
        for y in (y0, y1):
            d.line((xc - 4, y, xc + 4, y), fill=INK, width=1)

    def frame(top: int, h: int, ticks: list[float], hi: float, label: str):
        def y_of(v: float) -> float:
            return top + h - h * min(max(v, 0.0), hi) / hi

        for v in ticks:
            y = y_of(v)
            d.line((left - 4, y, width - 20, y), fill=(225, 225, 225))
            d.text((left - 8, y), f"{v:g}", fill=INK, font=small, anchor="rm")
        d.text((10, top - 22), label, fill=INK, font=body, anchor="lb")
        return y_of

    # 1. RC and DS
    y_of = frame(score_top, score_h, [0, 25, 50, 75, 100], 100.0, "score (0-100)")
    for i, (name, block) in enumerate(groups):
        x0 = left + 10 + i * group_w
        k = 0
        for agent in AGENTS:
            f: AgentFigures = block[agent]
            for key, stat in (("rc", f.rc), ("ds", f.ds)):
                xb = x0 + k * (bar_w + 4)
                value = stat.mean or 0.0
                d.rectangle(
                    (xb, y_of(value), xb + bar_w, y_of(0.0)),
                    fill=colours[(agent, key)],
                    outline=INK,
                )
                whisker(xb + bar_w / 2, y_of, stat)
                d.text(
                    (xb + bar_w / 2, y_of(value + (stat.std or 0.0)) - 3),
                    f"{value:.0f}",
                    fill=INK,
                    font=small,
                    anchor="mb",
                )
                k += 1
        change = block["change"]["rc_pct"]
        d.text((x0, score_top + score_h + 8), name[:24], fill=INK, font=body)
        d.text(
            (x0, score_top + score_h + 28),
            f"LeAD RC {_pct(change)}",
            fill=INK,
            font=small,
        )

    # 2. traversal time per km
    per_km = [
        (b[a].time_per_km_s.mean or 0.0) + (b[a].time_per_km_s.std or 0.0)
        for _, b in groups
        for a in AGENTS
    ]
    hi = nice_top(max([*per_km, 1.0]) * 1.1, 4)
    y_of = frame(
        time_top,
        time_h,
        nice_ticks(0.0, hi, 4),
        hi,
        "traversal time per driven km [s/km] of sim time (grey AD, blue LeAD)",
    )
    for i, (name, block) in enumerate(groups):
        x0 = left + 10 + i * group_w + bar_w + 4
        for k, agent in enumerate(AGENTS):
            stat = block[agent].time_per_km_s
            xb = x0 + k * (bar_w + 4)
            value = stat.mean or 0.0
            d.rectangle(
                (xb, y_of(value), xb + bar_w, y_of(0.0)),
                fill=colours[(agent, "ds")],
                outline=INK,
            )
            whisker(xb + bar_w / 2, y_of, stat)
            d.text(
                (xb + bar_w / 2, y_of(value + (stat.std or 0.0)) - 3),
                "-" if stat.mean is None else f"{value:.0f}",
                fill=INK,
                font=small,
                anchor="mb",
            )
        d.text((x0 - bar_w - 4, time_top + time_h + 8), name[:24], fill=INK, font=small)
        d.text(
            (x0 - bar_w - 4, time_top + time_h + 24),
            f"LeAD {_pct(block['change']['time_per_km_pct'])} s/km",
            fill=INK,
            font=small,
        )

    # 3. sim time per arbiter mode
    totals = [
        sum((s.mean or 0.0) for s in b[a].mode_time_s.values())
        for _, b in groups
        for a in AGENTS
    ]
    hi = nice_top(max([*totals, 1.0]), 5)
    label_w = 200
    x_left, x_right = left + label_w, width - 30
    d.text(
        (10, mode_top - 30),
        "sim time per arbiter mode [s] (mean over seeds, per route)",
        fill=INK,
        font=body,
    )
    for v in nice_ticks(0.0, hi, 5):
        x = x_left + (x_right - x_left) * v / hi
        d.line((x, mode_top - 4, x, mode_top + mode_rows * 22), fill=(225, 225, 225))
        d.text(
            (x, mode_top + mode_rows * 22 + 4),
            f"{v:g}",
            fill=INK,
            font=small,
            anchor="mt",
        )
    y = mode_top
    for name, block in groups:
        for agent in AGENTS:
            f = block[agent]
            d.text(
                (10, y + 9),
                f"{name[:20]} {LABELS[agent]}",
                fill=INK,
                font=small,
                anchor="lm",
            )
            x = float(x_left)
            for mode in modes:
                seconds = (f.mode_time_s.get(mode) or Stat(None, None, 0)).mean or 0.0
                w = (x_right - x_left) * seconds / hi
                if w > 0:
                    d.rectangle((x, y + 3, x + w, y + 17), fill=mode_colour(mode))
                x += w
            y += 22
    y += 30
    x = 10
    for mode in modes:
        text = mode_words(mode)
        if x + 40 + d.textlength(text, font=small) > width - 10:
            x, y = 10, y + 20
        d.rectangle((x, y, x + 18, y + 12), fill=mode_colour(mode), outline=INK)
        d.text((x + 24, y + 6), text, fill=INK, font=small, anchor="lm")
        x += 50 + int(d.textlength(text, font=small))
    img = img.crop((0, 0, width, min(height, y + 30)))
    out.parent.mkdir(parents=True, exist_ok=True)
    img.save(out)
    return out


def _load_records(path: Path) -> list[dict[str, Any]]:
    data = json.loads(path.read_text())
    return list(data["_checkpoint"]["records"])


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="lead ablation",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--routes", type=Path, required=True, help="route file")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--parallel", type=int, default=1, help="simulations side by side")
    p.add_argument("--workers", type=int, default=2, help="LLM workers for LeAD")
    p.add_argument(
        "--checkpoint",
        type=Path,
        default=None,
        metavar="PT",
        help="planner weights of both agents (default: the shipped ones)",
    )
    p.add_argument("--out", type=Path, default=None, help="output folder")
    p.add_argument("--resume", action="store_true", help="keep finished runs in --out")
    return p


def _finished(results: Path, route_ids: Sequence[str]) -> bool:
    """Whether an agent's run in ``results`` holds every route of the file."""
    try:
        records = json.loads(results.read_text())["_checkpoint"]["records"]
        done = {route_file_id(r) for r in records}
    except (OSError, ValueError, KeyError, TypeError):
        return False
    return set(route_ids) <= done


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from services.eval.main import EXIT_INTERRUPTED
    from services.eval.main import main as eval_main
    from services.eval.planner_check import planner_missing
    from services.sim.routes_file import RouteFileError, load_routes

    try:
        route_ids = [r.id for r in load_routes(args.routes).routes]
    except RouteFileError as exc:
        print(f"lead ablation: {exc}", file=sys.stderr)
        return 2
    out = args.out or Path("runs") / time.strftime("ablation-%Y%m%d-%H%M%S")
    to_drive = [
        (agent, seed)
        for seed in args.seeds
        for agent in AGENTS
        if not (
            args.resume
            and _finished(out / f"{agent}-seed{seed}" / "results.json", route_ids)
        )
    ]
    missing = planner_missing(args.checkpoint) if to_drive else None
    if missing is not None:
        print(
            f"lead ablation: AD and LeAD need the planner: {missing}", file=sys.stderr
        )
        return 2
    runs: dict[str, dict[int, list[dict[str, Any]]]] = {a: {} for a in AGENTS}
    for seed in args.seeds:
        for agent in AGENTS:
            run_dir = out / f"{agent}-seed{seed}"
            results = run_dir / "results.json"
            if (agent, seed) in to_drive:
                argv_eval = [
                    "--routes",
                    str(args.routes),
                    "--agent",
                    agent,
                    "--seed",
                    str(seed),
                    "--parallel",
                    str(args.parallel),
                    "--out",
                    str(run_dir),
                ]
                if agent == "lead":
                    argv_eval += ["--workers", str(args.workers)]
                if args.resume and results.exists():
                    argv_eval.append("--resume")  # drive the routes it lacks
                if args.checkpoint is not None:
                    argv_eval += ["--checkpoint", str(args.checkpoint)]
                print(
                    f"lead ablation: {LABELS[agent]} seed {seed} -> {run_dir}",
                    flush=True,
                )
                if eval_main(argv_eval) == EXIT_INTERRUPTED:
                    print(
                        "lead ablation: interrupted (--resume goes on)", file=sys.stderr
                    )
                    return EXIT_INTERRUPTED
            if not results.exists():
                print(f"lead ablation: {results} missing", file=sys.stderr)
                return 1
            runs[agent][seed] = _load_records(results)
    summary = summarise(runs, route_ids)
    table = ablation_table(summary)
    print()
    print(table)
    (out / "ablation.json").write_text(
        json.dumps(
            {
                "routes_file": str(args.routes),
                "seeds": summary["seeds"],
                "routes": _plain(summary["routes"]),
                "overall": _plain(summary["overall"]),
                "runs": {
                    a: {str(s): str(out / f"{a}-seed{s}") for s in args.seeds}
                    for a in AGENTS
                },
            },
            indent=2,
        )
    )
    plot_ablation(
        summary,
        out / "ablation.png",
        title=f"Ablation on {args.routes.name}: AD against LeAD",
    )
    print(f"\nablation: {out / 'ablation.json'}, {out / 'ablation.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
