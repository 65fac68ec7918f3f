"""``lead arbiter [--no-llm]``: the fast and slow safety controllers and the
handoff between them, as a process.

Subscribes to ``sim/sensors`` and ``planner/plan``; publishes
``sim/control`` and ``arbiter/state`` every tick and ``arbiter/decisions``
per consultation of the LLM workers (``lead/v1/llm/worker/<id>``, found
through their liveliness tokens). ``--no-llm`` runs the fast path alone
(the AD agent). Settings: ``--settings`` YAML of
:class:`services.arbiter.config.ArbiterConfig`, plus ``--set key=value``
(e.g. ``--set handoff.wait_threshold_s=6``).
"""

from __future__ import annotations

import argparse

from services.arbiter.config import ArbiterConfig
from services.common.cli import (
    Shutdown,
    add_bus_arguments,
    add_settings_arguments,
    run_main,
    zenoh_settings_from_args,
)
from services.common.config import load_config
from services.common.log import get_logger

__all__ = ["build_parser", "main"]

_log = get_logger("arbiter")


def _serve(args: argparse.Namespace, shutdown: Shutdown) -> int:
    from services.arbiter.service import ArbiterService
    from services.common.zenoh_bus import ZenohBus

    overrides = [*args.overrides, *(["llm_enabled=false"] if args.no_llm else [])]
    config = load_config(ArbiterConfig, args.settings, overrides)
    bus = ZenohBus(zenoh_settings_from_args(args), run=args.run)
    service = None
    try:
        service = ArbiterService(bus, config)
        _log.info("arbiter ready", run=args.run, llm=config.llm_enabled)
        shutdown.serve("arbiter ready", service.step)
    finally:
        if service is not None:
            _log.info("arbiter stopped", **service.counters)
            service.close()
        bus.close()
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="lead arbiter", description=__doc__)
    parser.add_argument(
        "--no-llm",
        action="store_true",
        help="the fast path alone: never ask the slow system",
    )
    add_bus_arguments(parser)
    add_settings_arguments(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    return run_main("arbiter", build_parser().parse_args(argv), _serve)


if __name__ == "__main__":
    raise SystemExit(main())
