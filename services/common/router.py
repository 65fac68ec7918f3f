"""``lead router``: a Zenoh router in a Python session (one per host).

Services on the host connect to it as peers; workers on other hosts as
clients (DESIGN §3). It serves until SIGINT/SIGTERM, then closes its
session and exits 0. ``zenohd`` with ``deploy/zenoh/router.json5`` works
the same way.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from services.common.cli import (
    Shutdown,
    add_logging_arguments,
    run_main,
)
from services.common.log import get_logger
from services.common.zenoh_bus import describe, open_session
from services.common.zenoh_settings import ZenohSettings

__all__ = ["main"]

_log = get_logger(__name__)

PEER_LOG_INTERVAL_S = 5.0
"""How often a change in the number of connected sessions is logged."""


def build_parser(
    parser: argparse.ArgumentParser | None = None,
) -> argparse.ArgumentParser:
    parser = parser or argparse.ArgumentParser(prog="lead router", description=__doc__)
    parser.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help="endpoint to listen on, repeatable (default tcp/127.0.0.1:7447)",
    )
    parser.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="another router to link to, repeatable",
    )
    parser.add_argument(
        "--config", type=Path, metavar="JSON5", help="zenoh config file (json5)"
    )
    add_logging_arguments(parser)
    return parser


def _serve(args: argparse.Namespace, shutdown: Shutdown) -> int:
    settings = ZenohSettings(
        mode="router",
        listen=args.listen,
        connect=args.connect,
        config_file=args.config,
    )
    session = open_session(settings)
    try:
        _log.info("router up", session=describe(settings), zid=str(session.info.zid()))
        print("router ready", flush=True)
        seen = -1
        while not shutdown.wait(PEER_LOG_INTERVAL_S):
            info = session.info
            count = len(list(info.peers_zid())) + len(list(info.routers_zid()))
            if count != seen:
                _log.info("sessions connected", count=count)
                seen = count
        _log.info("router stopping", signal=shutdown.signal)
    finally:
        session.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_main("router", args, _serve)


if __name__ == "__main__":
    raise SystemExit(main())
