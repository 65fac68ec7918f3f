"""``lead planner``: the fast planner as a process.

Subscribes to ``sim/sensors`` only (never truth), answers every frame with
a Plan on ``planner/plan``. Settings: ``--settings`` YAML of
:class:`~services.fast_planner.config.PlannerConfig`, ``--set key=value``,
or ``--checkpoint FILE``. A missing, corrupt or mismatched checkpoint
stops the start with a message naming the file and the problem (exit 2).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from schemas.topics import PLAN, SENSORS
from services.common.bus import Bus
from services.common.cli import (
    Shutdown,
    add_bus_arguments,
    add_settings_arguments,
    run_main,
    zenoh_settings_from_args,
)
from services.common.config import load_config
from services.common.errors import ConfigError
from services.common.log import RateLimiter, get_logger
from services.common.ticks import TickGate, TickKind
from services.fast_planner.config import PlannerConfig

__all__ = ["PlannerAgent", "main"]

_log = get_logger("planner")


class PlannerAgent:
    """Answers each new SensorFrame with the planner's Plan."""

    def __init__(self, bus: Bus, planner) -> None:
        self.planner = planner
        self.sensors = bus.subscribe(SENSORS)
        self.plans = bus.publisher(PLAN)
        self.ticks = TickGate()
        self.failures = 0
        self._limit = RateLimiter(1.0)

    def step(self, timeout_s: float = 0.2) -> bool:
        """Plan for the newest frame; False when none arrived in time."""
        frame = self.sensors.recv(timeout_s)
        if frame is None:
            return False
        newer = self.sensors.latest()
        frame = newer or frame
        if self.ticks.admit(frame.route_id, frame.tick) is TickKind.REPEAT:
            return True
        try:
            plan = self.planner.plan(frame)
        except Exception as exc:  # a bad frame costs one plan, not the service
            self.failures += 1
            allowed, held = self._limit.allow("plan")
            if allowed:
                _log.warning(
                    "no plan for frame",
                    tick=frame.tick,
                    error=repr(exc)[:200],
                    suppressed=held,
                )
            return True
        self.plans.put(plan)
        return True


def _serve(args: argparse.Namespace, shutdown: Shutdown) -> int:
    from services.common.zenoh_bus import ZenohBus
    from services.fast_planner.checkpoint import CheckpointError
    from services.fast_planner.inference import Planner

    overrides = list(args.overrides)
    if args.checkpoint is not None:
        overrides.append(f"checkpoint={args.checkpoint}")
    config = load_config(PlannerConfig, args.settings, overrides)
    try:
        planner = Planner(config)
    except CheckpointError as exc:
        raise ConfigError(str(exc)) from exc
    bus = ZenohBus(zenoh_settings_from_args(args), run=args.run)
    try:
        agent = PlannerAgent(bus, planner)
        _log.info(
            "planner ready",
            model=planner.model_id,
            threads=planner.threads,
            run=args.run,
        )
        shutdown.serve("planner ready", agent.step)
    finally:
        bus.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="lead planner", description=__doc__)
    parser.add_argument(
        "--checkpoint", type=Path, help="weights (.pt) with their .json beside them"
    )
    add_bus_arguments(parser)
    add_settings_arguments(parser)
    return run_main("planner", parser.parse_args(argv), _serve)


if __name__ == "__main__":
    raise SystemExit(main())
