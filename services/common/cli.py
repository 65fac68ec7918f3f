"""Command-line plumbing shared by every service.

Every service takes the same session flags (``--mode``, ``--connect``,
``--listen``, ``--config`` for a zenoh json5 file), ``--run`` for the run
id, logging flags, and its own settings (``--settings FILE.yaml`` plus
repeatable ``--set key=value``). :func:`run_main` turns a service's main
into a process: it sets up logging, maps :class:`ConfigError` to exit
status 2, and stops cleanly on SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from types import FrameType

from schemas.topics import KeyTemplateError, check_id
from services.common.errors import BusError, ConfigError
from services.common.log import configure_logging, get_logger
from services.common.zenoh_settings import ZenohSettings

__all__ = [
    "Shutdown",
    "add_bus_arguments",
    "add_settings_arguments",
    "run_main",
    "zenoh_settings_from_args",
]

EXIT_CONFIG = 2
"""Exit status for invalid configuration or input files."""


def add_bus_arguments(
    parser: argparse.ArgumentParser, *, mode: str | None = None
) -> None:
    """The session, run id and logging flags."""
    group = parser.add_argument_group("zenoh session")
    group.add_argument(
        "--mode",
        choices=["peer", "client", "router"],
        default=mode,
        help="session mode (default: peer; remote workers use client)",
    )
    group.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="endpoint to connect to, repeatable (default tcp/127.0.0.1:7447)",
    )
    group.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help="endpoint to listen on, repeatable",
    )
    group.add_argument(
        "--config", type=Path, metavar="JSON5", help="zenoh config file (json5)"
    )
    parser.add_argument(
        "--run", default="default", help="run id: keys live under lead/v1/<run>/"
    )
    add_logging_arguments(parser)


def add_logging_arguments(parser: argparse.ArgumentParser) -> None:
    """``--log-json`` and ``--log-level``."""
    parser.add_argument(
        "--log-json", action="store_true", help="log one JSON object per line"
    )
    parser.add_argument(
        "--log-level",
        default="info",
        choices=["debug", "info", "warning", "error"],
        help="lowest level logged",
    )


def add_settings_arguments(parser: argparse.ArgumentParser) -> None:
    """The service's own settings: a YAML file plus overrides."""
    parser.add_argument(
        "--settings", type=Path, metavar="YAML", help="service settings file"
    )
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one setting, e.g. --set wait_threshold_s=6 (repeatable)",
    )


def zenoh_settings_from_args(args: argparse.Namespace) -> ZenohSettings:
    """Session settings from the parsed flags (validates the run id too)."""
    try:
        check_id(args.run, "run id")
    except KeyTemplateError as exc:
        raise ConfigError(str(exc)) from exc
    return ZenohSettings(
        mode=args.mode,
        connect=args.connect,
        listen=args.listen,
        config_file=args.config,
    )


SERVE_POLL_S = 0.2
"""How long one service step waits for input before the shutdown flag is polled."""


class Shutdown:
    """Set by SIGINT/SIGTERM; service loops poll or wait on it."""

    def __init__(self) -> None:
        self.event = threading.Event()
        self.signal: int | None = None

    def install(self) -> None:
        """Install handlers (main thread only)."""
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._handle)

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        self.signal = signum
        self.event.set()

    def is_set(self) -> bool:
        return self.event.is_set()

    def wait(self, timeout_s: float | None = None) -> bool:
        return self.event.wait(timeout_s)

    def set(self) -> None:
        self.event.set()

    def serve(self, ready: str, step: Callable[[float], object]) -> None:
        """Announce ``ready`` on stdout (launchers wait for that line), then
        call ``step(poll_s)`` until a signal asks the service to stop."""
        print(ready, flush=True)
        while not self.is_set():
            step(SERVE_POLL_S)


def run_main(
    service: str,
    args: argparse.Namespace,
    body: Callable[[argparse.Namespace, Shutdown], int | None],
) -> int:
    """Run a service body with logging, signal handling and exit codes."""
    configure_logging(service, json=args.log_json, level=args.log_level)
    log = get_logger(service)
    shutdown = Shutdown()
    if threading.current_thread() is threading.main_thread():
        shutdown.install()
    try:
        code = body(args, shutdown)
    except ConfigError as exc:
        log.error("invalid configuration", error=str(exc))
        print(f"{service}: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    except BusError as exc:
        log.error("transport failure", error=str(exc))
        return 1
    except KeyboardInterrupt:
        return 130
    return int(code or 0)
