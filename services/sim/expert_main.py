"""``lead expert``: the privileged expert as a process.

Subscribes to ``sim/truth`` (latest only), fetches ``sim/map`` when a new
town appears, and publishes one ``sim/control`` per truth tick. It is the
score upper bound of ``lead eval --agent expert`` and the driver of
``lead collect``.
"""

from __future__ import annotations

import argparse

from schemas.sim import ControlCommand, MapRequest
from schemas.topics import CONTROL, MAP, TRUTH
from services.common.bus import Bus
from services.common.cli import (
    Shutdown,
    add_bus_arguments,
    run_main,
    zenoh_settings_from_args,
)
from services.common.errors import QueryError
from services.common.log import get_logger
from services.common.ticks import TickGate, TickKind
from services.driving.map_codec import town_from_map
from services.sim.expert import Expert

__all__ = ["ExpertAgent", "main"]

_log = get_logger("expert")

MAP_TIMEOUT_S = 10.0


class ExpertAgent:
    """Answers each WorldTruth with the expert's ControlCommand."""

    def __init__(self, bus: Bus) -> None:
        self.bus = bus
        self.truth = bus.subscribe(TRUTH)
        self.control = bus.publisher(CONTROL)
        self._experts: dict[tuple[str, int], Expert] = {}
        self.expert: Expert | None = None
        self.ticks = TickGate()

    def _load_expert(self) -> Expert | None:
        """The expert for the loaded town (the map is fetched once per route)."""
        try:
            data = self.bus.get(MAP, MapRequest(), timeout_s=MAP_TIMEOUT_S)
        except QueryError as exc:
            _log.warning("map unavailable", error=str(exc))
            return None
        key = (data.town, data.seed)
        if key not in self._experts:
            self._experts[key] = Expert(town_from_map(data))
        return self._experts[key]

    def step(self, timeout_s: float = 0.5) -> bool:
        """Handle one truth message; False when none arrived in time."""
        truth = self.truth.recv(timeout_s)
        if truth is None:
            return False
        kind = self.ticks.admit(truth.route_id, truth.tick)
        if kind is TickKind.NEW_ROUTE or self.expert is None:
            self.expert = self._load_expert()
            if self.expert is None:
                return True
            self.expert.route_key = None
        elif kind is TickKind.REPEAT:
            return True
        c = self.expert.act(truth)
        self.control.put(
            ControlCommand(
                tick=truth.tick,
                sim_time_s=truth.sim_time_s,
                steer=c.steer,
                throttle=c.throttle,
                brake=c.brake,
                source="expert",
            )
        )
        return True


def _serve(args: argparse.Namespace, shutdown: Shutdown) -> int:
    from services.common.zenoh_bus import ZenohBus

    bus = ZenohBus(zenoh_settings_from_args(args), run=args.run)
    try:
        shutdown.serve("expert ready", ExpertAgent(bus).step)
    finally:
        bus.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="lead expert", description=__doc__)
    add_bus_arguments(parser)
    return run_main("expert", parser.parse_args(argv), _serve)


if __name__ == "__main__":
    raise SystemExit(main())
