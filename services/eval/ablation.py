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
                    records = [r for r in records if r["route_id"] in select]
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


def plot_ablation(summary: Mapping[str, Any], out: Path) -> Path:
    """Grouped bars per route (DS and RC, AD vs LeAD) and time per arbiter mode."""
    from PIL import Image, ImageDraw, ImageFont

    routes = list(summary["routes"].items())
    font = ImageFont.load_default()
    colours = {"ad": (150, 150, 150), "lead": (40, 110, 230)}
    group_w, bar_w, left, top, height = 150, 28, 60, 50, 220
    width = left + max(len(routes), 1) * group_w + 40
    mode_rows = 2 * len(routes) + 2
    img = Image.new(
        "RGB", (max(width, 720), top + height + 90 + mode_rows * 18 + 40), "white"
    )
    d = ImageDraw.Draw(img)
    d.text(
        (10, 10),
        "Ablation: driving score (solid) and route completion (outline) per route; "
        "grey = AD, blue = LeAD",
        fill="black",
        font=font,
    )
    base = top + height
    for y_pct in (0, 25, 50, 75, 100):
        y = base - height * y_pct / 100
        d.line((left - 4, y, width - 20, y), fill=(225, 225, 225))
        d.text((18, y - 6), f"{y_pct:>3}", fill="black", font=font)
    for i, (route_id, block) in enumerate(routes):
        x0 = left + i * group_w + 10
        for k, agent in enumerate(AGENTS):
            f: AgentFigures = block[agent]
            x = x0 + k * (2 * bar_w + 6)
            rc = f.rc.mean or 0.0
            ds = f.ds.mean or 0.0
            d.rectangle(
                (x, base - height * rc / 100, x + bar_w, base),
                outline=colours[agent],
                width=2,
            )
            d.rectangle(
                (x + bar_w + 2, base - height * ds / 100, x + 2 * bar_w + 2, base),
                fill=colours[agent],
            )
            d.text(
                (x, base - height * max(rc, ds) / 100 - 14),
                f"{ds:.0f}",
                fill="black",
                font=font,
            )
        d.text((x0, base + 6), route_id[:22], fill="black", font=font)
    y = base + 34
    d.text(
        (10, y),
        "sim time per arbiter mode [s] (mean over seeds)",
        fill="black",
        font=font,
    )
    y += 18
    palette = [
        (60, 160, 90),
        (230, 160, 40),
        (200, 60, 60),
        (120, 80, 200),
        (90, 90, 90),
        (40, 110, 230),
    ]
    modes = sorted({m for _, b in routes for a in AGENTS for m in b[a].mode_time_s})
    scale_total = max(
        [
            sum((s.mean or 0.0) for s in b[a].mode_time_s.values())
            for _, b in routes
            for a in AGENTS
        ]
        or [1.0]
    )
    for route_id, block in routes:
        for agent in AGENTS:
            f = block[agent]
            d.text((10, y), f"{route_id[:14]} {LABELS[agent]}", fill="black", font=font)
            x = 150
            for j, mode in enumerate(modes):
                seconds = (f.mode_time_s.get(mode) or Stat(None, None, 0)).mean or 0.0
                w = (width - 190) * seconds / max(scale_total, 1e-6)
                d.rectangle((x, y + 2, x + w, y + 14), fill=palette[j % len(palette)])
                x += w
            y += 18
    x = 10
    for j, mode in enumerate(modes):
        d.rectangle((x, y + 6, x + 12, y + 18), fill=palette[j % len(palette)])
        d.text((x + 16, y + 6), mode, fill="black", font=font)
        x += 20 + 7 * len(mode) + 20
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
    p.add_argument("--out", type=Path, default=None, help="output folder")
    p.add_argument("--resume", action="store_true", help="keep finished runs in --out")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from services.eval.main import main as eval_main
    from services.sim.routes_file import RouteFileError, load_routes

    try:
        route_ids = [r.id for r in load_routes(args.routes).routes]
    except RouteFileError as exc:
        print(f"lead ablation: {exc}", file=sys.stderr)
        return 2
    out = args.out or Path("runs") / time.strftime("ablation-%Y%m%d-%H%M%S")
    runs: dict[str, dict[int, list[dict[str, Any]]]] = {a: {} for a in AGENTS}
    for seed in args.seeds:
        for agent in AGENTS:
            run_dir = out / f"{agent}-seed{seed}"
            results = run_dir / "results.json"
            if not (args.resume and results.exists()):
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
                print(
                    f"lead ablation: {LABELS[agent]} seed {seed} -> {run_dir}",
                    flush=True,
                )
                eval_main(argv_eval)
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
    plot_ablation(summary, out / "ablation.png")
    print(f"\nablation: {out / 'ablation.json'}, {out / 'ablation.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
