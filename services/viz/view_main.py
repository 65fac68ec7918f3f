"""``lead view``: a live Foxglove view of a running stack.

``lead view [--host 127.0.0.1] [--port 8765] [--run ID] [--connect EP]``
serves the run's channels (the same as ``lead record`` writes) on the
Foxglove WebSocket protocol. In Foxglove: Open connection -> Foxglove
WebSocket -> ``ws://127.0.0.1:8765``. Stops on Ctrl-C / SIGTERM.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from services.common.cli import (
    Shutdown,
    add_bus_arguments,
    run_main,
    zenoh_settings_from_args,
)
from services.common.errors import ConfigError
from services.common.log import get_logger
from services.viz.layout import write_layout
from services.viz.viewer import Viewer

__all__ = ["main"]

_log = get_logger("view")


def _view(args: argparse.Namespace, shutdown: Shutdown) -> int:
    from services.common.zenoh_bus import ZenohBus

    bus = ZenohBus(zenoh_settings_from_args(args), run=args.run)
    try:
        try:
            viewer = Viewer(
                bus, host=args.host, port=args.port, sensors=not args.no_sensors
            )
        except RuntimeError as exc:  # the SDK reports a busy port this way
            raise ConfigError(
                f"cannot serve on {args.host}:{args.port}: {exc}"
            ) from exc
        if args.layout is not None:
            write_layout(args.layout)
        print(f"view ready {viewer.url}", flush=True)
        try:
            shutdown.wait()
        finally:
            stats = viewer.close()
    finally:
        bus.close()
    _log.info(
        "view stopped",
        messages=sum(stats.logged.values()),
        dropped=stats.dropped,
        failed=stats.failed,
        resent=dict(stats.resent),
    )
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="lead view",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--host", default="127.0.0.1", help="address to serve on")
    p.add_argument("--port", type=int, default=8765, help="port (0: any free one)")
    p.add_argument(
        "--no-sensors",
        action="store_true",
        help="leave sim/sensors out (the world renders sensors only for listeners)",
    )
    p.add_argument(
        "--layout",
        type=Path,
        default=None,
        metavar="JSON",
        help="also write a Foxglove layout for these channels to this file",
    )
    add_bus_arguments(p)
    return p


def main(argv: list[str] | None = None) -> int:
    return run_main("view", build_parser().parse_args(argv), _view)


if __name__ == "__main__":
    raise SystemExit(main())
