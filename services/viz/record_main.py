"""``lead record``: write a running stack's run to an MCAP file.

``lead record --out run.mcap [--run ID] [--connect EP] [--duration S]
[--routes N]`` follows the run's world, sensors, plans, arbiter states,
decisions and events, and writes them with Foxglove's well-known schemas
(open the file in Foxglove; nothing to set up). It stops at the end of the
``--routes``-th route (default 1; 0 records until stopped), after
``--duration`` seconds, or on Ctrl-C / SIGTERM, and always finishes the file.
A Foxglove layout for it is written beside it (``run.layout.json``).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from services.common.cli import (
    EXIT_CONFIG,
    Shutdown,
    add_bus_arguments,
    run_main,
    zenoh_settings_from_args,
)
from services.common.log import get_logger
from services.viz.layout import write_layout
from services.viz.recorder import Recorder, record_until

__all__ = ["main"]

_log = get_logger("record")


def _record(args: argparse.Namespace, shutdown: Shutdown) -> int:
    from services.common.zenoh_bus import ZenohBus

    if args.out.exists() and not args.overwrite:
        print(f"lead record: {args.out} exists (give --overwrite)", file=sys.stderr)
        return EXIT_CONFIG
    cpu_start_s = time.process_time()
    bus = ZenohBus(zenoh_settings_from_args(args), run=args.run)
    try:
        recorder = Recorder(
            bus,
            args.out,
            sensors=not args.no_sensors,
            overwrite=args.overwrite,
            metadata={"routes": str(args.routes), "duration_s": str(args.duration)},
        )
        layout = write_layout(args.out.with_suffix(".layout.json"))
        print(f"record ready {args.out} (Foxglove layout: {layout})", flush=True)
        try:
            why = record_until(
                recorder, shutdown.event, duration_s=args.duration, routes=args.routes
            )
        finally:
            stats = recorder.close()
    finally:
        bus.close()
    total = sum(stats.logged.values())
    ticks = stats.received["truth"] - stats.resent["truth"]
    cpu_ms = 1e3 * (time.process_time() - cpu_start_s) / max(ticks, 1)
    _log.info(
        "recording finished",
        path=str(args.out),
        reason=why,
        messages=total,
        routes=stats.routes_ended,
        dropped=stats.dropped,
        failed=stats.failed,
        resent=dict(stats.resent),
        ticks=ticks,
        cpu_ms_per_tick=round(cpu_ms, 2),
    )
    print(
        f"{args.out}: {total} messages over {ticks} world ticks "
        f"({cpu_ms:.2f} ms CPU per tick), {stats.routes_ended} route(s) ended, "
        f"{stats.dropped} dropped, {stats.failed} failed (stopped by {why})",
        flush=True,
    )
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="lead record",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", type=Path, required=True, help="MCAP file to write")
    p.add_argument(
        "--duration", type=float, default=None, metavar="S", help="stop after S s"
    )
    p.add_argument(
        "--routes",
        type=int,
        default=1,
        metavar="N",
        help="stop when N routes have ended (0: only on --duration or a signal)",
    )
    p.add_argument(
        "--no-sensors",
        action="store_true",
        help="leave sim/sensors out (the world renders sensors only for listeners)",
    )
    p.add_argument("--overwrite", action="store_true", help="replace --out")
    add_bus_arguments(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.duration is not None and args.duration <= 0:
        print("lead record: --duration must be positive", file=sys.stderr)
        return EXIT_CONFIG
    if args.routes < 0:
        print("lead record: --routes must be >= 0", file=sys.stderr)
        return EXIT_CONFIG
    return run_main("record", args, _record)


if __name__ == "__main__":
    raise SystemExit(main())
