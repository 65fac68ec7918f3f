"""``lead eval``: drive every route of a file in lockstep and score it.

``lead eval --routes routes/leaderboard_v1.yaml --agent expert --out runs/x``
starts a router, ``--parallel`` world services and as many agent stacks on
free loopback ports (or joins a running stack with ``--join``), drives
each route, prints a table, and writes ``results.json`` (Leaderboard 1.0
``_checkpoint`` shape plus our fields), ``traces/`` and ``plots/``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import queue
import socket
import sys
import threading
import time
from pathlib import Path

from schemas.route import RouteSpec
from schemas.sim import TimeMode
from services.common.cli import EXIT_CONFIG, add_logging_arguments
from services.common.log import configure_logging, get_logger
from services.common.procs import ProcessGroup
from services.common.zenoh_settings import ZenohSettings
from services.eval.report import (
    format_table,
    plot_route,
    plot_scores,
    split_trace,
    write_results,
)
from services.eval.runner import RouteOutcome, drive_route
from services.sim.routes_file import RouteFileError, check_routes, load_routes
from services.sim.scoring import route_timeout_s

__all__ = ["main"]

_log = get_logger("eval")

AGENTS = ("expert", "ad", "lead")
"""Agents ``lead eval`` can start: the privileged expert; ``ad``, the E2E
planner and the arbiter's fast path alone (``lead arbiter --no-llm``);
``lead``, the full stack with ``--workers`` rule-based LLM workers."""


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="lead eval",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--routes", type=Path, required=True, help="route file (routes/*.yaml)"
    )
    p.add_argument("--agent", choices=AGENTS, default="expert", help="who drives")
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help="output folder (default runs/eval-<time>)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of traffic and scenarios")
    p.add_argument(
        "--workers", type=int, default=2, help="LLM workers started for --agent lead"
    )
    p.add_argument(
        "--parallel", type=int, default=1, help="simulations run side by side"
    )
    p.add_argument(
        "--only",
        nargs="*",
        default=None,
        metavar="ROUTE_ID",
        help="drive only these routes",
    )
    p.add_argument(
        "--join",
        action="store_true",
        help="use a running stack instead of starting one",
    )
    p.add_argument(
        "--connect",
        default=None,
        metavar="ENDPOINT",
        help="router to use (with --join)",
    )
    p.add_argument("--run", default="default", help="run id of the joined stack")
    p.add_argument(
        "--time-mode",
        choices=[m.value for m in TimeMode],
        default=TimeMode.LOCKSTEP.value,
    )
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    add_logging_arguments(p)
    return p


def _start_stack(
    group: ProcessGroup, endpoint: str, run: str, agent: str, workers: int = 2
) -> None:
    """Start one world and one agent stack on ``run`` (separate processes)."""
    common = ["--connect", endpoint, "--run", run, "--log-json"]
    sim = group.start_lead(f"sim-{run}", "sim", *common)
    # (log name, ready marker, command line)
    if agent == "expert":
        drivers = [(f"expert-{run}", "expert ready", ["expert", *common])]
    else:
        no_llm = ["--no-llm"] if agent == "ad" else []
        drivers = [
            (f"planner-{run}", "planner ready", ["planner", *common]),
            (f"arbiter-{run}", "arbiter ready", ["arbiter", *no_llm, *common]),
        ]
        if agent == "lead":
            ids = [f"{run}-w{k}" for k in range(max(workers, 1))]
            drivers += [
                (
                    f"worker-{i}",
                    "worker ready",
                    ["worker", "--id", i, "--backend", "rule", *common],
                )
                for i in ids
            ]
    children = [
        (group.start_lead(name, *argv), marker) for name, marker, argv in drivers
    ]
    group.wait_ready(sim, "sim ready")
    for child, marker in children:
        group.wait_ready(child, marker)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    configure_logging(
        "eval",
        json=args.log_json,
        level=args.log_level if args.log_level != "info" else "warning",
    )
    try:
        routes = load_routes(args.routes)
        check_routes(routes, args.routes)
    except RouteFileError as exc:
        print(f"lead eval: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    todo: list[tuple[int, RouteSpec]] = [
        (i, r)
        for i, r in enumerate(routes.routes)
        if args.only is None or r.id in args.only
    ]
    if not todo:
        print("lead eval: no route selected", file=sys.stderr)
        return EXIT_CONFIG
    out = args.out or Path("runs") / time.strftime("eval-%Y%m%d-%H%M%S")
    out.mkdir(parents=True, exist_ok=True)
    parallel = max(1, min(args.parallel, len(todo)))
    group = ProcessGroup(out / "logs")
    from services.common.zenoh_bus import ZenohBus

    buses = []
    started = time.monotonic()
    outcomes: list[RouteOutcome] = []
    try:
        if args.join:
            endpoint = args.connect or "tcp/127.0.0.1:7447"
            runs = [args.run]
        else:
            endpoint = f"tcp/127.0.0.1:{_free_port()}"
            router = group.start_lead("router", "router", "--listen", endpoint)
            group.wait_ready(router, "router ready")
            runs = [f"eval{os.getpid()}-{k}" for k in range(parallel)]
            for run in runs:
                _start_stack(group, endpoint, run, args.agent, args.workers)
        for run in runs:
            buses.append(
                ZenohBus(ZenohSettings(mode="peer", connect=[endpoint]), run=run)
            )
        work: queue.Queue[tuple[int, RouteSpec]] = queue.Queue()
        for item in todo:
            work.put(item)
        lock = threading.Lock()
        done = [0]

        def worker(bus: object) -> None:
            while True:
                try:
                    index, route = work.get_nowait()
                except queue.Empty:
                    return
                from services.driving.route import plan_route
                from services.sim.world.towns import load_town

                length = plan_route(
                    load_town(route.town, route.town_seed), route
                ).length_m
                limit = 2.0 * route_timeout_s(length) + 120.0
                outcome = drive_route(
                    bus,
                    route,
                    index,
                    seed=args.seed,
                    wall_limit_s=limit,  # type: ignore[arg-type]
                    time_mode=TimeMode(args.time_mode),
                )
                with lock:
                    outcomes.append(outcome)
                    done[0] += 1
                    s = outcome.record["scores"]
                    status = outcome.record["status"][:40]
                    sim_s = outcome.record["meta"].get("duration_game", 0.0)
                    print(
                        f"[{done[0]}/{len(todo)}] {route.id:<24} {status:<40} "
                        f"DS {s['score_composed']:6.2f}  RC {s['score_route']:6.2f}  "
                        f"IP {s['score_penalty']:.2f}  sim {sim_s:6.1f} s  "
                        f"wall {outcome.wall_s:6.1f} s",
                        flush=True,
                    )

        threads = [
            threading.Thread(target=worker, args=(bus,), daemon=True) for bus in buses
        ]
        for thread in threads:
            thread.start()
        for thread in threads:
            while thread.is_alive():
                thread.join(0.5)
    except KeyboardInterrupt:
        print("lead eval: interrupted; writing what finished", file=sys.stderr)
    except RuntimeError as exc:
        print(f"lead eval: {exc}", file=sys.stderr)
        return 1
    finally:
        for bus in buses:
            bus.close()
        group.stop_all()
    records = [o.record for o in outcomes]
    meta = {
        "agent": args.agent,
        "routes_file": str(args.routes),
        "seed": args.seed,
        "parallel": parallel,
        "wall_s": round(time.monotonic() - started, 1),
        "machine": f"{platform.machine()} {os.cpu_count()} cpu, "
        f"{platform.python_implementation()} {platform.python_version()}",
    }
    path = write_results(out, records, len(todo), meta)
    if not args.no_plots:
        for record in records:
            _, traces = split_trace(record)
            try:
                plot_route(record, traces, out / "plots" / f"{record['route_id']}.png")
            except Exception as exc:  # a plot must never lose the results
                _log.warning("plot failed", route=record["route_id"], error=str(exc))
        if records:
            plot_scores(records, out / "plots" / "scores.png")
    print()
    print(format_table(records, len(todo)))
    print(f"\nresults: {path}")
    summary = json.loads(path.read_text())["_checkpoint"]["global_record"]["scores"]
    _log.info("evaluation done", **summary)
    return 0 if len(records) == len(todo) else 1


if __name__ == "__main__":
    raise SystemExit(main())
