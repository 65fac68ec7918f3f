"""The AD stack in one process, for collection's **planner spells**.

During a planner spell ``lead collect`` lets a trained planner drive the
car through the arbiter's fast path, then hands the car back to the
expert. The frames right after the spell show the expert recovering from
where the *planner* took the car (after a turn it cut, beside a kerb it
drifted to), which control noise alone never reaches: the state
distribution of dataset aggregation (Ross, Gordon and Bagnell, "A
Reduction of Imitation Learning and Structured Prediction to No-Regret
Online Learning", AISTATS 2011), with labels that stay the expert's own
driving.

The stack is the code ``lead eval --agent ad`` runs: :class:`Planner`
and :class:`~services.arbiter.service.ArbiterService` (slow system off)
on the in-memory bus, with the map served from the world's town. It sees
every frame, also while the expert drives, so its trackers and memories
are warm when a spell begins.
"""

from __future__ import annotations

from pathlib import Path

from schemas.sim import ControlCommand, MapData, MapRequest, SensorFrame
from schemas.topics import CONTROL, MAP, PLAN, SENSORS
from services.common.errors import ConfigError
from services.common.fake_bus import FakeBus, FakeNetwork

__all__ = ["StackDriver"]

STEP_TIMEOUT_S = 5.0
"""Wall bound on one in-process tick (it takes milliseconds)."""


class StackDriver:
    """A planner checkpoint and the arbiter's fast path answering frames
    with ControlCommands, in this process."""

    def __init__(self, checkpoint: Path, threads: int = 1) -> None:
        """Load ``checkpoint`` (a clear :class:`ConfigError` if it is unusable)."""
        from services.arbiter.config import ArbiterConfig
        from services.arbiter.service import ArbiterService
        from services.fast_planner.checkpoint import CheckpointError
        from services.fast_planner.config import PlannerConfig
        from services.fast_planner.inference import Planner

        try:
            config = PlannerConfig(checkpoint=checkpoint, threads=threads)
            self.planner = Planner(config)
        except CheckpointError as exc:
            raise ConfigError(f"planner spells: {exc}") from exc
        self.network = FakeNetwork()
        self._sim_bus = FakeBus(self.network)
        self._map: MapData | None = None
        self._sim_bus.serve(MAP, self._handle_map)
        self._sensors = self._sim_bus.publisher(SENSORS)
        self._plans = self._sim_bus.publisher(PLAN)
        self._controls = self._sim_bus.subscribe(CONTROL)
        self.arbiter = ArbiterService(
            FakeBus(self.network), ArbiterConfig(llm_enabled=False)
        )
        self._route_id: str | None = None

    def _handle_map(self, request: MapRequest) -> MapData:
        if self._map is None:
            raise LookupError("no route yet")
        return self._map

    def start_route(self, map_data: MapData) -> None:
        """A new route on the map ``map_data`` (the arbiter resets on its
        first frame)."""
        self._map = map_data
        self._route_id = None

    def control(self, frame: SensorFrame) -> ControlCommand:
        """The stack's ControlCommand for ``frame`` (one planner and one
        arbiter tick)."""
        self._plans.put(self.planner.plan(frame))
        self._sensors.put(frame)
        if not self.arbiter.step(STEP_TIMEOUT_S):
            raise RuntimeError("the in-process arbiter got no frame")
        if self._route_id != frame.route_id:
            # the map query of a new route: answered before the next tick,
            # so the stack's view does not depend on thread timing
            self._route_id = frame.route_id
            self.arbiter.settle(STEP_TIMEOUT_S)
        command = self._controls.recv(STEP_TIMEOUT_S)
        if command is None or command.tick != frame.tick:
            raise RuntimeError(f"the in-process arbiter missed tick {frame.tick}")
        return command

    def close(self) -> None:
        """Release the buses' servers and subscriptions."""
        self.arbiter.close()
        self._sim_bus.close()
