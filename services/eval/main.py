"""``lead eval``: drive every route of a file in lockstep and score it.

``lead eval --routes routes/leaderboard_v1.yaml --agent expert --out runs/x``
starts a router, ``--parallel`` world services and as many agent stacks on
free loopback ports (or joins a running stack with ``--join``), drives
each route (``--repetitions`` times), shows its progress, prints a table
in the shape of the paper's Table I, and writes ``results.json``
(Leaderboard 1.0 ``_checkpoint`` shape plus our fields; rewritten after
every route, so an interrupted run leaves a valid checkpoint),
``traces/``, ``plots/`` and, with ``--record``, one Foxglove MCAP file per
route in ``recordings/``. ``--resume`` drives only what the checkpoint in
``--out`` lacks and merges the records.

The evaluator knows the world only through its messages: route length and
time budget come with the load reply, the town to draw from ``sim/map``,
the arbiter's mode, stop timer and safety rule from its run's
``arbiter/state``. Records are named ``RouteScenario_<n>`` (``n``: the
route's position in its file) like Leaderboard 1.0's, so its tools read
and merge the results of partial runs (``--only``); the file's route id
stays in ``lead``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import queue
import signal
import socket
import sys
import threading
import time
from pathlib import Path
from typing import Any

from schemas.sim import MapData, SimStatus, TimeMode
from services.common.bus import Bus
from services.common.cli import EXIT_CONFIG, add_logging_arguments
from services.common.log import configure_logging, get_logger
from services.common.procs import ProcessGroup
from services.common.zenoh_settings import ZenohSettings
from services.eval.progress import Progress, SlotView
from services.eval.report import (
    format_table,
    plot_route,
    plot_scores,
    split_trace,
    write_results,
    write_trace,
)
from services.eval.runner import Interrupted, RouteOutcome, drive_route
from services.eval.schedule import (
    RouteRun,
    merge_records,
    plan_runs,
    resumable,
    resume_conflicts,
)
from services.eval.timeline import plot_timeline
from services.eval.watch import Live, RunWatch
from services.sim.routes_file import RouteFileError, check_routes, load_routes

__all__ = ["main"]

_log = get_logger("eval")

EXIT_INTERRUPTED = 130

AGENTS = ("expert", "ad", "lead")
"""Agents ``lead eval`` can start: the privileged expert; ``ad``, the E2E
planner and the arbiter's fast path alone (``lead arbiter --no-llm``);
``lead``, the full stack with ``--workers`` rule-based LLM workers."""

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

STOP_WAIT_S = 30.0
"""How long an interrupted evaluation waits for its routes to stop."""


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
        "--repetitions",
        type=int,
        default=1,
        metavar="N",
        help="drive each route N times in a row, as Leaderboard 1.0 does "
        "(repetition r uses seed + r: this world repeats exactly for one seed)",
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="keep the finished routes of the results.json in --out, drive the "
        "rest and merge",
    )
    p.add_argument(
        "--record",
        action="store_true",
        help="write each route as a Foxglove MCAP file to --out/recordings/",
    )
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
        "--config",
        type=Path,
        default=None,
        metavar="JSON5",
        help="zenoh config of every session this evaluation opens and starts "
        "(e.g. a user and password for a router with accounts)",
    )
    p.add_argument(
        "--time-mode",
        choices=[m.value for m in TimeMode],
        default=TimeMode.LOCKSTEP.value,
    )
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument(
        "--progress",
        choices=["auto", "live", "plain"],
        default="auto",
        help="live lines on a terminal, plain lines otherwise (auto)",
    )
    add_logging_arguments(p)
    return p


def _start_stack(
    group: ProcessGroup,
    endpoint: str,
    run: str,
    agent: str,
    workers: int = 2,
    config: Path | None = None,
) -> None:
    """Start one world service and the stack of ``agent`` on run id ``run``
    (separate processes)."""
    common = ["--connect", endpoint, "--run", run, "--log-json"]
    if config is not None:
        common += ["--config", str(config)]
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


class _Evaluation:
    """The shared state of one ``lead eval``: what is done, the checkpoint
    file, the plots. Runner threads call :meth:`finished`; everything that
    touches the shared state holds the lock."""

    def __init__(
        self,
        args: argparse.Namespace,
        out: Path,
        runs: list[RouteRun],
        done: list[dict[str, Any]],
        meta: dict[str, Any],
        progress: Progress,
    ) -> None:
        self.args = args
        self.out = out
        self.total = len(runs)
        self.records = list(done)
        self.meta = meta
        self.progress = progress
        self.lock = threading.Lock()
        self.maps: dict[TownKey, MapData] = {}
        self.towns: dict[TownKey, Any] = {}
        self.sensors = AGENT_SENSORS.get(args.agent, ())

    def want_map(self, run: RouteRun) -> bool:
        with self.lock:
            return not self.args.no_plots and self._key(run) not in self.maps

    @staticmethod
    def _key(run: RouteRun) -> TownKey:
        return (run.route.town, run.route.town_seed)

    def checkpoint(self) -> Path:
        """Rewrite ``results.json`` with every record so far (under the lock)."""
        return write_results(
            self.out, self.records, self.total, self.meta, self.sensors
        )

    def finished(
        self, slot: int, run: RouteRun, outcome: RouteOutcome, started: float
    ) -> None:
        slim, traces = split_trace(outcome.record)
        if traces:
            write_trace(self.out, run.name, traces)
        with self.lock:
            if outcome.map is not None:
                self.maps.setdefault(self._key(run), outcome.map)
            self.records = merge_records(self.records, [slim])
            self.meta["wall_s"] = round(
                self.meta.get("wall_before_s", 0.0) + time.monotonic() - started, 1
            )
            self.checkpoint()
            self.progress.finished(slot, slim, run.name, outcome.wall_s)
        if not self.args.no_plots:
            self._plot(run, slim, traces)

    def _town(self, run: RouteRun) -> Any | None:
        from services.driving.map_codec import town_from_map

        key = self._key(run)
        with self.lock:
            if key not in self.towns and key in self.maps:
                self.towns[key] = town_from_map(self.maps[key])
            return self.towns.get(key)

    def _plot(self, run: RouteRun, record: dict, traces: dict) -> None:
        """The route's map and timeline (a plot never loses the results)."""
        plots = self.out / "plots"
        try:
            plot_timeline(record, traces, plots / f"{run.name}.timeline.png")
            town = self._town(run)
            if town is None:
                _log.warning("no map to draw the route on", route=run.name)
            else:
                plot_route(record, traces, plots / f"{run.name}.png", town)
        except Exception as exc:
            _log.warning("plot failed", route=run.name, error=str(exc))


def _view(run: RouteRun, status: SimStatus, live: Live | None) -> SlotView:
    return SlotView(
        name=run.name,
        progress_pct=status.route_progress_pct,
        route_length_m=status.route_length_m,
        sim_time_s=status.sim_time_s,
        timeout_s=status.route_timeout_s,
        mode=live.mode if live else "",
        llm_calls=live.llm_calls if live else 0,
        last_decision=live.last_decision if live else "",
        infractions=live.infractions if live else 0,
    )


def _load_earlier(
    out: Path, runs: list[RouteRun], meta: dict[str, Any]
) -> tuple[list[dict[str, Any]], float] | str:
    """(the records a resumed run keeps, the wall time they took), or the reason
    it cannot resume."""
    path = out / "results.json"
    if not path.exists():
        return [], 0.0
    try:
        data = json.loads(path.read_text())
        records = data["_checkpoint"]["records"]
        before = data.get("lead", {})
    except (OSError, ValueError, KeyError, TypeError) as exc:
        return f"{path} is not a results file ({exc})"
    conflicts = resume_conflicts(before, meta)
    if conflicts:
        return f"{path} is of another evaluation: " + "; ".join(conflicts)
    return resumable(runs, records), float(before.get("wall_s", 0.0))


def _session(endpoint: str, config: Path | None) -> ZenohSettings:
    return ZenohSettings(mode="peer", connect=[endpoint], config_file=config)


def _recorder(
    endpoint: str, config: Path | None, run_id: str, path: Path, sensors: bool
) -> Any:
    """A recording of one route on its own session (closed with the recorder,
    so the world stops rendering for it when the route is done)."""
    from services.common.zenoh_bus import ZenohBus
    from services.viz.recorder import Recorder

    bus = ZenohBus(_session(endpoint, config), run=run_id)
    try:
        recorder = Recorder(bus, path, sensors=sensors, overwrite=True)
    except Exception:
        bus.close()
        raise
    return recorder, bus


def _drive_all(
    ev: _Evaluation,
    todo: list[RouteRun],
    buses: list[Bus],
    watches: list[RunWatch],
    endpoint: str,
    cancel: threading.Event,
    started: float,
) -> None:
    """Drive ``todo`` over the runs' buses, one runner thread per run."""
    args = ev.args
    work: queue.Queue[RouteRun] = queue.Queue()
    for item in todo:
        work.put(item)

    ended = [0]
    ended_lock = threading.Lock()

    def runner(slot: int) -> None:
        try:
            drive(slot)
        finally:
            with ended_lock:
                ended[0] += 1

    def drive(slot: int) -> None:
        bus, watch = buses[slot], watches[slot]
        while not cancel.is_set():
            try:
                run = work.get_nowait()
            except queue.Empty:
                return
            ev.progress.started(slot, SlotView(name=run.name))
            recording = None
            if args.record:
                try:
                    recording = _recorder(
                        endpoint,
                        args.config,
                        bus.run,
                        ev.out / "recordings" / f"{run.name}.mcap",
                        sensors=args.agent != "expert",
                    )
                except Exception as exc:
                    _log.warning("no recording", route=run.name, error=str(exc))
            try:
                outcome = drive_route(
                    bus,
                    run.route,
                    run.index,
                    route_number=run.number,
                    repetition=run.repetition,
                    seed=run.seed,
                    time_mode=TimeMode(args.time_mode),
                    want_map=ev.want_map(run),
                    watch=watch,
                    on_status=lambda status, live, run=run: ev.progress.update(
                        slot, _view(run, status, live), live.events if live else ()
                    ),
                    cancel=cancel,
                )
            except Interrupted:
                return
            finally:
                if recording is not None:
                    recorder, rec_bus = recording
                    try:
                        recorder.close()
                    finally:
                        rec_bus.close()
            ev.finished(slot, run, outcome, started)

    threads = [
        threading.Thread(target=runner, args=(k,), name=f"eval-{k}", daemon=True)
        for k in range(len(buses))
    ]
    for thread in threads:
        thread.start()

    def all_ended() -> bool:
        with ended_lock:
            return ended[0] == len(threads)

    # polled with sleep, not Thread.join: a KeyboardInterrupt inside join()
    # can leave a running thread marked as stopped (CPython bpo-45274)
    try:
        while not all_ended():
            time.sleep(0.2)
    except KeyboardInterrupt:
        cancel.set()
        ev.progress.note("lead eval: interrupted; stopping the routes in progress")
        deadline = time.monotonic() + STOP_WAIT_S
        while not all_ended() and time.monotonic() < deadline:
            time.sleep(0.1)
        raise


class _Interrupts:
    """SIGINT and SIGTERM stop the evaluation the same way, once: the first
    raises KeyboardInterrupt in the main thread (the routes in progress are
    stopped, what finished is written); later ones are ignored, so that a
    second Ctrl-C or the TERM of a wrapper script does not cut the shutdown
    short. Installed explicitly: a process started in the background by a
    shell inherits SIGINT ignored."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.count = 0
        self._previous = {sig: signal.signal(sig, self._handle) for sig in self.SIGNALS}

    def _handle(self, signum: int, frame: object) -> None:
        self.count += 1
        if self.count == 1:
            raise KeyboardInterrupt

    def restore(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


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
        runs = plan_runs(
            routes.routes,
            only=args.only,
            repetitions=args.repetitions,
            seed=args.seed,
        )
    except (RouteFileError, ValueError) as exc:
        print(f"lead eval: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    if not runs:
        print("lead eval: no route selected", file=sys.stderr)
        return EXIT_CONFIG
    out = args.out or Path("runs") / time.strftime("eval-%Y%m%d-%H%M%S")
    out.mkdir(parents=True, exist_ok=True)
    meta: dict[str, Any] = {
        "agent": args.agent,
        "routes_file": str(args.routes),
        "seed": args.seed,
        "repetitions": args.repetitions,
        "only": args.only,
        "time_mode": args.time_mode,
        "machine": f"{platform.machine()} {os.cpu_count()} cpu, "
        f"{platform.python_implementation()} {platform.python_version()}",
    }
    done: list[dict[str, Any]] = []
    if args.resume:
        earlier = _load_earlier(out, runs, meta)
        if isinstance(earlier, str):
            print(f"lead eval: cannot resume: {earlier}", file=sys.stderr)
            return EXIT_CONFIG
        done, meta["wall_before_s"] = earlier
        meta["resumed_records"] = len(done)
    finished = {int(r["index"]) for r in done}
    todo = [run for run in runs if run.index not in finished]
    parallel = max(1, min(args.parallel, len(todo) or 1))
    meta["parallel"] = parallel
    tty = {"auto": None, "live": True, "plain": False}[args.progress]
    progress = Progress(len(runs), parallel, tty=tty, done=done)
    if done:
        progress.note(
            f"lead eval: resuming {out}: {len(done)} of {len(runs)} routes done, "
            f"{len(todo)} to drive"
        )
    ev = _Evaluation(args, out, runs, done, meta, progress)
    if args.record:
        from services.viz.layout import write_layout

        layout = write_layout(out / "recordings" / "foxglove-layout.json")
        progress.note(f"lead eval: recording every route; Foxglove layout {layout}")
    group = ProcessGroup(out / "logs")
    from services.common.zenoh_bus import ZenohBus

    buses: list[Bus] = []
    watches: list[RunWatch] = []
    started = time.monotonic()
    cancel = threading.Event()
    interrupted = False
    interrupts = _Interrupts()
    try:
        if todo:
            if args.join:
                endpoint = args.connect or "tcp/127.0.0.1:7447"
                run_ids = [args.run]
            else:
                endpoint = f"tcp/127.0.0.1:{_free_port()}"
                router = group.start_lead("router", "router", "--listen", endpoint)
                group.wait_ready(router, "router ready")
                run_ids = [f"eval{os.getpid()}-{k}" for k in range(parallel)]
                for run_id in run_ids:
                    _start_stack(
                        group, endpoint, run_id, args.agent, args.workers, args.config
                    )
            for run_id in run_ids:
                bus = ZenohBus(_session(endpoint, args.config), run=run_id)
                buses.append(bus)
                watches.append(RunWatch(bus))
            _drive_all(ev, todo, buses, watches, endpoint, cancel, started)
    except KeyboardInterrupt:
        interrupted = True
        print(
            "lead eval: interrupted; results.json holds the finished routes "
            "(--resume drives the rest)",
            file=sys.stderr,
        )
    except RuntimeError as exc:
        progress.close()
        interrupts.restore()
        print(f"lead eval: {exc}", file=sys.stderr)
        return 1
    finally:
        progress.close()
        for bus in buses:
            bus.close()
        group.stop_all()
    with ev.lock:
        meta["wall_s"] = round(
            meta.get("wall_before_s", 0.0) + time.monotonic() - started, 1
        )
        path = ev.checkpoint()
        records = list(ev.records)
    if not args.no_plots and records:
        plot_scores(
            records,
            out / "plots" / "scores.png",
            total=len(runs),
            title=f"{args.agent} on {args.routes.name}: scores per route "
            f"(seed {args.seed})",
            repetitions=args.repetitions,
        )
    print()
    print(format_table(records, len(runs), args.repetitions))
    print(f"\nresults: {path}")
    summary = json.loads(path.read_text())["_checkpoint"]["global_record"]["scores"]
    _log.info("evaluation done", **summary)
    interrupts.restore()
    if interrupted:
        return EXIT_INTERRUPTED
    return 0 if len(records) == len(runs) else 1


if __name__ == "__main__":
    raise SystemExit(main())
