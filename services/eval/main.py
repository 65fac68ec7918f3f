"""``lead eval``: drive every route of a file in lockstep and score it.

``lead eval --routes routes/leaderboard_v1.yaml --agent expert --out runs/x``
starts a router, ``--parallel`` world services and as many agent stacks on
free loopback ports (or joins a running stack with ``--join``), drives
each route, prints a table, and writes ``results.json`` (Leaderboard 1.0
``_checkpoint`` shape plus our fields), ``traces/`` and ``plots/``.

The evaluator knows the world only through its messages: route length and
time budget come with the load reply, the town to draw from ``sim/map``.
Records are named ``RouteScenario_<n>`` (``n``: the route's position in
its file) like Leaderboard 1.0's, so its tools read and merge the results
of partial runs (``--only``); the file's route id stays in ``lead``.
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
from schemas.sim import MapData, TimeMode
from services.common.cli import EXIT_CONFIG, add_logging_arguments
from services.common.log import configure_logging, get_logger
from services.common.procs import ProcessGroup
from services.common.zenoh_settings import ZenohSettings
from services.eval.report import (
    format_table,
    plot_route,
    plot_scores,
    route_file_id,
    split_trace,
    write_results,
)
from services.eval.runner import RouteOutcome, drive_route
from services.sim.routes_file import RouteFileError, check_routes, load_routes

__all__ = ["main"]

_log = get_logger("eval")

AGENTS = ("expert",)
"""Agents ``lead eval`` can start."""

_STACK_SENSORS = (
    "carla_lidar",
    "carla_camera",
    "carla_camera",
    "carla_camera",
    "carla_gnss",
    "carla_imu",
    "carla_speedometer",
)
"""The ego sensors of the driving stack (LiDAR BEV, three camera strips, GNSS,
compass, speed) under the Leaderboard's sensor names."""

AGENT_SENSORS: dict[str, tuple[str, ...]] = {
    # privileged: the HD map and the true state of every actor, its own pose and speed
    "expert": ("carla_opendrive_map", "carla_gnss", "carla_imu", "carla_speedometer"),
    "ad": _STACK_SENSORS,
    "lead": _STACK_SENSORS,
}
"""``sensors`` entry of ``results.json`` per agent (Leaderboard 1.0 names)."""

TownKey = tuple[str, int | None]
"""A town as a route file names it: name and procedural seed."""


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


def _start_stack(group: ProcessGroup, endpoint: str, run: str, agent: str) -> None:
    """Start one world service and the stack of ``agent`` on run id ``run``."""
    common = ["--connect", endpoint, "--run", run, "--log-json"]
    sim = group.start_lead(f"sim-{run}", "sim", *common)
    driver = group.start_lead(f"{agent}-{run}", agent, *common)
    group.wait_ready(sim, "sim ready")
    group.wait_ready(driver, f"{agent} ready")


def _plot_routes(
    outcomes: list[RouteOutcome], maps: dict[TownKey, MapData], out: Path
) -> None:
    """One PNG per route, drawn from the map the world service sent."""
    from services.driving.map_codec import town_from_map

    towns = {}
    for outcome in outcomes:
        record = outcome.record
        name = route_file_id(record)
        key = (outcome.route.town, outcome.route.town_seed)
        try:
            if key not in maps:
                _log.warning("no map to draw the route on", route=name)
                continue
            if key not in towns:
                towns[key] = town_from_map(maps[key])
            _, traces = split_trace(record)
            plot_route(record, traces, out / f"{name}.png", towns[key])
        except Exception as exc:  # a plot must never lose the results
            _log.warning("plot failed", route=name, error=str(exc))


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
    # (position in this evaluation, position in the file, route)
    todo: list[tuple[int, int, RouteSpec]] = [
        (k, i, r)
        for k, (i, r) in enumerate(
            (i, r)
            for i, r in enumerate(routes.routes)
            if args.only is None or r.id in args.only
        )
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
    maps: dict[TownKey, MapData] = {}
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
                _start_stack(group, endpoint, run, args.agent)
        for run in runs:
            buses.append(
                ZenohBus(ZenohSettings(mode="peer", connect=[endpoint]), run=run)
            )
        work: queue.Queue[tuple[int, int, RouteSpec]] = queue.Queue()
        for item in todo:
            work.put(item)
        lock = threading.Lock()
        done = [0]

        def worker(bus: object) -> None:
            while True:
                try:
                    index, number, route = work.get_nowait()
                except queue.Empty:
                    return
                key = (route.town, route.town_seed)
                with lock:
                    want_map = not args.no_plots and key not in maps
                outcome = drive_route(
                    bus,  # type: ignore[arg-type]
                    route,
                    index,
                    route_number=number,
                    seed=args.seed,
                    time_mode=TimeMode(args.time_mode),
                    want_map=want_map,
                )
                with lock:
                    if outcome.map is not None:
                        maps.setdefault(key, outcome.map)
                        outcome.map = None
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
    path = write_results(
        out, records, len(todo), meta, AGENT_SENSORS.get(args.agent, ())
    )
    if not args.no_plots:
        _plot_routes(outcomes, maps, out / "plots")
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
