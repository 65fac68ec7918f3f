"""``lead bench [--quick] [--out FILE]``: every speed figure of the stack,
measured in one run, as one JSON object.

In process, with no transport:

- ``world_tick_ms_p50`` / ``_p99`` / ``_best_block_p50`` (and ``_mean``,
  ``_p95``, ``world_step_ms_p50``, ``sensors_ms_p50``, ``expert_ms_p50``,
  ``real_time_factor`` = 50 ms over the tick): one world tick with 50 NPC
  vehicles and 10 pedestrians on town02 (traffic, pedestrians, collisions,
  scoring) plus every ego sensor (LiDAR BEV, three camera strips, GNSS),
  the expert driving (its own time apart). On a shared VM that steals CPU
  in bursts, the best-block figure (the median of the quietest fifth of
  the ticks) is the code's own cost;
- ``world_tick_ms_by_npcs``: the tick's p50 with 10, 50, 100 and 200 NPC
  vehicles (town03, whose roads hold 200), with ``world_tick_ms_per_npc``
  (fitted slope), ``world_tick_ratio_to_linear`` (cost at 200 over the line
  through the smaller counts) and ``world_tick_growth`` (the verdict);
- ``codec_sensorframe_us_p50`` (and the mean, ``codec_sensorframe_us``):
  encode + decode of a SensorFrame;
- ``planner_infer_ms_p50`` / ``_p99``: the shipped checkpoint on one real
  frame at a time, at the planner service's thread count.

Over Zenoh, every part its own process on loopback (``bench_stack``):

- ``zenoh_pubsub_us_p50`` / ``_p99``: one-way latency of a SensorFrame-sized
  message between two processes through ``lead router``;
- ``fast_loop_ms_p50`` / ``_p99``: from the world service handing a
  SensorFrame to the transport to its receiving the ControlCommand of the
  same tick, through ``lead planner`` and ``lead arbiter --no-llm``;
  ``closed_loop_rtf``: sim time over wall time of that lockstep run;
  ``sim_expert_rtf``: the same world driven by ``lead expert``;
- ``llm_decisions_per_s`` for 1, 2 and 4 ``lead worker --backend openai
  --concurrency 1`` against a local model server answering after 300 ms,
  kept saturated through the arbiter's WorkerClient; ``llm_scaling_4v1``.

``machine`` records the CPU, cores, torch threads, versions and the load
average at the start and the end: figures from a shared machine are noisy.
``--quick`` takes under a minute, the full run under ten. A figure that
could not be measured is missing and its reason is in ``errors``; the
exit status is then 1.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import platform
import shutil
import signal
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from schemas import SensorFrame, encode
from services.eval import bench_report as rep
from services.eval.bench_world import (
    NPC_ROUTE,
    codec_round_trips_us,
    sample_sensor_frame,
)

__all__ = [
    "FULL",
    "QUICK",
    "BenchSizes",
    "LocalProbes",
    "Probes",
    "build_report",
    "machine_info",
    "main",
    "measure",
    "sample_sensor_frame",
]


@dataclass(frozen=True)
class BenchSizes:
    """How much of everything one run measures."""

    world_ticks: int
    world_warmup: int
    npc_counts: tuple[int, ...]
    npc_ticks: int
    npc_warmup: int
    codec_repeats: int
    planner_repeats: int
    pubsub_messages: int
    loop_sim_s: float
    expert_sim_s: float
    warmup_ticks: int
    llm_counts: tuple[int, ...]
    llm_window_s: float


QUICK = BenchSizes(
    world_ticks=200,
    world_warmup=60,
    npc_counts=(10, 50, 100, 200),
    npc_ticks=50,
    npc_warmup=30,
    codec_repeats=300,
    planner_repeats=60,
    pubsub_messages=300,
    loop_sim_s=10.0,
    expert_sim_s=6.0,
    warmup_ticks=20,
    llm_counts=(1, 2, 4),
    llm_window_s=2.5,
)
FULL = BenchSizes(
    world_ticks=1000,
    world_warmup=100,
    npc_counts=(10, 50, 100, 200),
    npc_ticks=300,
    npc_warmup=100,
    codec_repeats=3000,
    planner_repeats=500,
    pubsub_messages=2000,
    loop_sim_s=120.0,
    expert_sim_s=60.0,
    warmup_ticks=40,
    llm_counts=(1, 2, 4),
    llm_window_s=20.0,
)


class StackProbes(Protocol):
    """Measurements that need the processes of the stack."""

    def pubsub(self, payload_bytes: int, messages: int) -> rep.PubSubSample: ...
    def fast_loop(self, sim_s: float, warmup_ticks: int) -> rep.FastLoopSample: ...
    def expert_run(self, sim_s: float, warmup_ticks: int) -> rep.RunSample: ...
    def llm(
        self, counts: tuple[int, ...], duration_s: float
    ) -> list[rep.LlmSample]: ...


class Probes(Protocol):
    """The seams of :func:`build_report`: where the samples come from."""

    def world(
        self,
        vehicles: int,
        pedestrians: int,
        ticks: int,
        warmup: int,
        route: tuple[str, tuple[str, ...]] | None,
        frames: list[SensorFrame] | None,
    ) -> rep.WorldSample: ...
    def codec(self, repeats: int) -> list[float]: ...
    def planner(self, frames: list[SensorFrame], repeats: int) -> rep.PlannerSample: ...
    def stack(self) -> contextlib.AbstractContextManager[StackProbes]: ...


class LocalProbes:
    """The real measurements: worlds in this process, the stack as processes."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = log_dir

    def world(
        self,
        vehicles: int,
        pedestrians: int,
        ticks: int,
        warmup: int,
        route: tuple[str, tuple[str, ...]] | None,
        frames: list[SensorFrame] | None,
    ) -> rep.WorldSample:
        from services.eval.bench_world import BENCH_ROUTE, world_ticks

        return world_ticks(
            vehicles,
            pedestrians,
            ticks,
            warmup=warmup,
            route=route or BENCH_ROUTE,
            frames=frames,
        )

    def codec(self, repeats: int) -> list[float]:
        return codec_round_trips_us(repeats)

    def planner(self, frames: list[SensorFrame], repeats: int) -> rep.PlannerSample:
        from services.eval.bench_world import planner_infer

        return planner_infer(frames, repeats)

    def stack(self) -> contextlib.AbstractContextManager[StackProbes]:
        from services.eval.bench_stack import BenchStack

        return BenchStack(self.log_dir, planner=_planner_available())


def _planner_available() -> bool:
    try:
        from services.fast_planner.config import DEFAULT_CHECKPOINT
    except ImportError:
        return False
    return DEFAULT_CHECKPOINT.exists()


def _version(package: str) -> str:
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return "not installed"


def _cpu_name() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown cpu"


def machine_info() -> dict[str, Any]:
    """The machine, its load and the versions that shape the figures."""
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count() or 1
    return {
        "cpu": _cpu_name(),
        "arch": platform.machine(),
        "cores": os.cpu_count(),
        "cores_usable": usable,
        "os": platform.platform(),
        "python": platform.python_version(),
        "torch": _version("torch"),
        "zenoh": _version("eclipse-zenoh"),
        "numpy": _version("numpy"),
        "pymunk": _version("pymunk"),
        "msgpack": _version("msgpack"),
        "load_avg_start": [round(v, 2) for v in os.getloadavg()],
    }


Step = Callable[[], dict[str, Any]]


def build_report(
    sizes: BenchSizes,
    probes: Probes,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Measure everything ``sizes`` asks for with ``probes``; the JSON object.

    Each part runs on its own: one that fails leaves its keys out and its
    reason under ``errors``, and the others are still measured.
    """
    started = time.monotonic()
    report: dict[str, Any] = {"machine": machine_info()}
    errors: dict[str, str] = {}
    say = progress or (lambda _: None)

    phases: dict[str, float] = {}

    def part(name: str, step: Step) -> None:
        say(name)
        t0 = time.monotonic()
        try:
            report.update(step())
        except Exception as exc:  # one broken part must not cost the others
            errors[name] = f"{type(exc).__name__}: {exc}"
        phases[name] = round(time.monotonic() - t0, 1)

    frames: list[SensorFrame] = []

    part("codec", lambda: rep.codec_figures(probes.codec(sizes.codec_repeats)))
    part(
        "world",
        lambda: rep.world_figures(
            probes.world(50, 10, sizes.world_ticks, sizes.world_warmup, None, frames)
        ),
    )

    def npcs() -> dict[str, Any]:
        samples = {
            n: probes.world(n, 10, sizes.npc_ticks, sizes.npc_warmup, NPC_ROUTE, None)
            for n in sizes.npc_counts
        }
        return rep.npc_figures(samples)

    part("world_by_npcs", npcs)
    part(
        "planner",
        lambda: rep.planner_figures(probes.planner(frames, sizes.planner_repeats)),
    )
    say("stack (starting processes)")
    t0 = time.monotonic()
    try:
        with probes.stack() as stack:
            phases["stack_start"] = round(time.monotonic() - t0, 1)
            payload = len(encode(frames[-1] if frames else sample_sensor_frame()))
            part(
                "pubsub",
                lambda: rep.pubsub_figures(
                    stack.pubsub(payload, sizes.pubsub_messages)
                ),
            )
            part(
                "fast_loop",
                lambda: rep.fast_loop_figures(
                    stack.fast_loop(sizes.loop_sim_s, sizes.warmup_ticks)
                ),
            )
            part(
                "expert_run",
                lambda: rep.expert_figures(
                    stack.expert_run(sizes.expert_sim_s, sizes.warmup_ticks)
                ),
            )
            part(
                "llm",
                lambda: rep.llm_figures(
                    stack.llm(sizes.llm_counts, sizes.llm_window_s)
                ),
            )
    except Exception as exc:  # the stack did not start (or stop) cleanly
        errors["stack"] = f"{type(exc).__name__}: {exc}"
    if "planner_threads" in report:
        report["machine"]["torch_threads"] = report["planner_threads"]
    report["machine"]["load_avg_end"] = [round(v, 2) for v in os.getloadavg()]
    report["bench_wall_s"] = round(time.monotonic() - started, 1)
    report["bench_phase_s"] = phases
    bad = rep.missing_or_bad(report)
    if bad:
        errors.setdefault("missing", ", ".join(bad))
    if errors:
        report["errors"] = errors
    return report


def _jsonable(value: Any) -> Any:
    """NaN and infinity are not JSON: they become null."""
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, float | np.floating) and not math.isfinite(value):
        return None
    if isinstance(value, np.generic):
        return value.item()
    return value


def measure(
    quick: bool = False, log_dir: Path | None = None, verbose: bool = False
) -> dict[str, Any]:
    """Every figure, as a JSON-ready dict (processes' logs in ``log_dir``,
    else in a temporary folder kept only when something failed)."""
    keep = log_dir is not None
    logs = Path(log_dir) if keep else Path(tempfile.mkdtemp(prefix="lead-bench-"))

    def progress(name: str) -> None:
        if verbose:
            print(f"lead bench: {name}", file=sys.stderr, flush=True)

    report = build_report(QUICK if quick else FULL, LocalProbes(logs), progress)
    report["quick"] = quick
    if "errors" in report:
        report["logs"] = str(logs)
    elif not keep:
        shutil.rmtree(logs, ignore_errors=True)
    return _jsonable(report)


def _codec_us(repeats: int) -> float:
    """Mean encode + decode time of a SensorFrame [µs]."""
    return float(np.mean(codec_round_trips_us(repeats)))


def _terminate(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="lead bench",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--quick", action="store_true", help="fewer repetitions (under a minute)"
    )
    parser.add_argument("--out", type=Path, help="also write the JSON object here")
    parser.add_argument(
        "--logs", type=Path, help="keep the processes' logs in this folder"
    )
    parser.add_argument(
        "-q", "--silent", action="store_true", help="no progress lines on stderr"
    )
    args = parser.parse_args(argv)
    from services.common.log import configure_logging

    configure_logging("bench", level="warning")
    # SIGTERM unwinds like Ctrl-C, so the processes started are stopped too
    signal.signal(signal.SIGTERM, _terminate)
    try:
        report = measure(args.quick, args.logs, verbose=not args.silent)
    except KeyboardInterrupt:
        print(
            "lead bench: interrupted; every process it started is stopped",
            file=sys.stderr,
        )
        return 130
    text = json.dumps(report)
    print(text, flush=True)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    return 1 if "errors" in report else 0


if __name__ == "__main__":
    raise SystemExit(main())
