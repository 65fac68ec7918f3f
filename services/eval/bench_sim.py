"""The world service with a stopwatch: ``lead sim`` for ``lead bench``.

``python -m services.eval.bench_sim --timings FILE [lead sim flags]`` runs
the unchanged :class:`~services.sim.service.SimService` and times, in its
own loop, every lockstep tick: when it starts, when the tick's first
message (SensorFrame, else WorldTruth) is handed to the transport, when
the ControlCommand of that tick arrives, and when the world has stepped;
it also listens to ``planner/plan`` to split the loop at the Plan's
arrival. At each route's end it writes them to ``FILE`` (JSON, written whole, then
renamed into place). No message contract changes: the fast loop is timed
where it starts and ends, in the one process that owns the clock.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path
from typing import Any

from schemas.planner import Plan
from schemas.sim import ControlCommand
from schemas.topics import PLAN
from services.common.bus import Bus
from services.common.cli import (
    Shutdown,
    add_bus_arguments,
    add_settings_arguments,
    run_main,
    zenoh_settings_from_args,
)
from services.common.config import load_config
from services.sim.config import SimConfig
from services.sim.service import SimService
from services.sim.world.world import Control, World

__all__ = ["TIMING_FIELDS", "TimedSimService", "main"]

NAN = float("nan")

TIMING_FIELDS = ("start", "sent", "control", "end", "plan", "inference_ms")
"""Per tick (monotonic seconds): tick start, first message handed to the
transport (sensors read and the message built), its ControlCommand
received (NaN when none came in time), world stepped; then when the
planner's Plan of the tick was seen here and the inference time it states
(NaN without a planner)."""


class _StampedPublisher:
    """A publisher that notes when each message is handed to it."""

    def __init__(self, inner: Any, stamp: Any) -> None:
        self._inner = inner
        self._stamp = stamp

    def put(self, message: Any) -> None:
        self._stamp()
        self._inner.put(message)

    def has_subscribers(self) -> bool:
        return bool(self._inner.has_subscribers())

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)


class TimedSimService(SimService):
    """:class:`SimService` recording the wall time of each lockstep tick."""

    def __init__(self, bus: Bus, config: SimConfig | None, timings_path: Path) -> None:
        super().__init__(bus, config)
        self.timings_path = timings_path
        self.sensors_pub = _StampedPublisher(self.sensors_pub, self._note_sent)
        self.truth_pub = _StampedPublisher(self.truth_pub, self._note_sent)
        self._rows: list[list[float]] = []
        self._row: list[float] = []
        self._plans: dict[int, tuple[float, float]] = {}
        self.plan_sub = bus.subscribe(PLAN, on_message=self._on_plan)

    def _on_plan(self, plan: Plan) -> None:
        if len(self._plans) > 1000:  # a planner of another run; never consumed
            self._plans.clear()
        self._plans[plan.tick] = (time.monotonic(), plan.inference_ms)

    def _note_sent(self) -> None:
        row = self._row
        if len(row) == 1:
            row.append(time.monotonic())

    def _publish_tick(self, world: World) -> None:
        self._row = [time.monotonic()]
        super()._publish_tick(world)
        if len(self._row) == 1:
            self._row.append(time.monotonic())

    def _wait_control(self, tick: int, timeout_s: float) -> ControlCommand | None:
        command = super()._wait_control(tick, timeout_s)
        self._row.append(time.monotonic() if command is not None else NAN)
        return command

    def _advance(self, world: World, control: Control, mode: str) -> None:
        super()._advance(world, control, mode)
        row = self._row
        if len(row) == 3:
            row.append(time.monotonic())
            row.extend(self._plans.pop(world.tick - 1, (NAN, NAN)))
            self._rows.append(row)
        self._row = []

    def _finish(self, failure: str | None) -> None:
        super()._finish(failure)
        self._write()

    def _write(self) -> None:
        rows = self._rows
        self._rows = []
        self._plans.clear()
        record = self.record or {}
        data = {
            "fields": list(TIMING_FIELDS),
            "rows": rows,
            "dt_s": self.config.dt_s,
            "status": record.get("status", ""),
            "late_controls": record.get("lead", {}).get("late_controls", 0),
        }
        tmp = self.timings_path.with_suffix(".tmp")
        tmp.write_text(json.dumps(data))
        os.replace(tmp, self.timings_path)


def _serve(args: argparse.Namespace, shutdown: Shutdown) -> int:
    from services.common.zenoh_bus import ZenohBus

    config = load_config(SimConfig, args.settings, args.overrides)
    bus = ZenohBus(zenoh_settings_from_args(args), run=args.run)
    try:
        service = TimedSimService(bus, config, args.timings)
        print("sim ready", flush=True)
        shutdown.wait()
        service.close()
    finally:
        bus.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m services.eval.bench_sim", description=__doc__
    )
    parser.add_argument("--timings", type=Path, required=True, metavar="FILE")
    add_bus_arguments(parser)
    add_settings_arguments(parser)
    return run_main("sim", parser.parse_args(argv), _serve)


if __name__ == "__main__":
    raise SystemExit(main())
