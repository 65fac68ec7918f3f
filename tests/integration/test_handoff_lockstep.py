"""Lockstep timing of the slow system (DESIGN §4) over real Zenoh sessions.

- The world service honours a declared wait (``ControlCommand.defer_s``):
  it keeps waiting for the real command of that tick, counts neither a late
  control nor ends the route, and reports the wait apart; a declared wait
  that runs out is an ordinary late control.
- Two runs of the same route, whose slow system answers at very different
  wall-clock speeds, give identical records: a decision takes effect
  exactly ``llm_latency_s`` of sim time after its query either way.

The planner and the worker are the stand-ins of
``tests/integration/arbiter_stack.py`` (plans derived from truth, a
scripted backend with a set delay); world service and arbiter are real.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from schemas import AdminOp
from schemas.route import RouteSpec, TrafficSpec
from schemas.sim import ControlCommand
from schemas.topics import CONTROL, SENSORS
from services.arbiter.config import ArbiterConfig
from services.arbiter.service import ArbiterService
from services.common.bus import Bus, poll_until
from services.sim.config import SimConfig
from services.sim.routes_file import load_routes
from services.sim.service import SimService
from tests.conftest import zenoh_peer
from tests.integration.arbiter_stack import ScriptedWorker, TruthPlanner, admin, drive

pytestmark = pytest.mark.zenoh

ROUTES = Path(__file__).resolve().parents[2] / "routes" / "dev.yaml"
TINY = RouteSpec(
    id="it-defer",
    town="town02",
    path=["a1", "b1"],
    start_frac=0.2,
    end_frac=0.7,
    traffic=TrafficSpec(vehicles=0, pedestrians=0),
)


class Loop:
    """Runs ``step(timeout)`` in a thread until stopped."""

    def __init__(self, step: Callable[[float], Any]) -> None:
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(step,), daemon=True)
        self._thread.start()

    def _run(self, step: Callable[[float], Any]) -> None:
        while not self._stop.is_set():
            step(0.1)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(10.0)


@pytest.fixture
def buses(router_endpoint: str) -> Iterator[Callable[[str], Bus]]:
    made: list[Bus] = []

    def make(run: str) -> Bus:
        bus = zenoh_peer(router_endpoint, run)
        made.append(bus)
        return bus

    try:
        yield make
    finally:
        for bus in made:
            bus.close()


class DeferringAgent:
    """Brakes every tick; at ``defer_tick`` declares a wait of ``defer_s`` and
    answers for real only after ``answer_after_s`` (never, if None)."""

    def __init__(
        self, bus: Bus, defer_tick: int, defer_s: float, answer_after_s: float | None
    ) -> None:
        self.sensors = bus.subscribe(SENSORS)
        self.control = bus.publisher(CONTROL)
        self.defer_tick, self.defer_s, self.after = defer_tick, defer_s, answer_after_s

    def step(self, timeout_s: float) -> None:
        frame = self.sensors.recv(timeout_s)
        if frame is None:
            return
        command = dict(
            tick=frame.tick, sim_time_s=frame.sim_time_s, steer=0.0, throttle=0.0
        )
        if frame.tick == self.defer_tick:
            self.control.put(
                ControlCommand(**command, brake=0.5, source="t", defer_s=self.defer_s)
            )
            if self.after is None:
                return
            time.sleep(self.after)
        self.control.put(ControlCommand(**command, brake=1.0, source="t"))


def run_for_ticks(eval_bus: Bus, service: SimService, ticks: int) -> dict:
    assert admin(eval_bus, AdminOp.LOAD_ROUTE, route=TINY).ok
    assert admin(eval_bus, AdminOp.START).ok
    assert poll_until(lambda: service.status().tick >= ticks, 60.0)
    admin(eval_bus, AdminOp.STOP)
    return admin(eval_bus, AdminOp.RESULTS).record.lead


def test_the_sim_waits_for_a_declared_slow_system_wait(buses) -> None:
    cfg = SimConfig(
        control_timeout_s=0.3,
        first_control_timeout_s=0.3,
        max_late_in_a_row=3,
        agent_wait_s=10.0,
    )
    service = SimService(buses("d1"), cfg)
    agent = DeferringAgent(buses("d1"), defer_tick=10, defer_s=5.0, answer_after_s=1.0)
    loop = Loop(agent.step)
    try:
        lead = run_for_ticks(buses("d1"), service, 30)
    finally:
        loop.stop()
        service.close()
    # a 1 s wait against a 0.3 s timeout: neither late nor the end of the route
    assert lead["late_controls"] == 0
    assert lead["slow_waits"] == 1
    assert lead["slow_wait_s"] >= 0.9
    assert lead["ticks"] >= 30


def test_a_declared_wait_that_runs_out_is_a_late_control(buses) -> None:
    cfg = SimConfig(
        control_timeout_s=0.3,
        first_control_timeout_s=0.3,
        max_late_in_a_row=3,
        agent_wait_s=10.0,
    )
    service = SimService(buses("d2"), cfg)
    agent = DeferringAgent(buses("d2"), defer_tick=10, defer_s=0.5, answer_after_s=None)
    loop = Loop(agent.step)
    try:
        lead = run_for_ticks(buses("d2"), service, 30)
    finally:
        loop.stop()
        service.close()
    assert lead["slow_waits"] == 1
    assert lead["late_controls"] == 1


def essence(record) -> dict:
    """A record without what depends on wall-clock time."""
    r = record.model_dump(mode="json")
    r["meta"].pop("duration_system")
    for key in ("slow_waits", "slow_wait_s", "resent_ticks"):
        r["lead"].pop(key)
    for decision in r["lead"]["decisions"]:
        decision.pop("latency_s")
    return r


@pytest.mark.slow
def test_lockstep_runs_repeat_whatever_the_slow_system_takes(buses) -> None:
    route = next(
        r for r in load_routes(ROUTES).routes if r.id == "dev-town01-broken-down"
    )
    run = "det"
    service = SimService(buses(run), SimConfig(control_timeout_s=10.0))
    planner = TruthPlanner(buses(run))
    worker = ScriptedWorker(buses(run), "w0", delay_s=0.0)
    arbiter = ArbiterService(buses(run), ArbiterConfig(plan_wait_s=5.0))
    loops = [Loop(planner.step), Loop(arbiter.step)]
    eval_bus = buses(run)
    records = []
    try:
        assert poll_until(lambda: arbiter.client.live() == {"w0"}, 10.0)
        # 3 s of wall time is far longer than the 1.5 s of sim time (30 ticks)
        # after which a decision is due, even on a loaded machine, and within
        # one attempt's 5 s
        for delay in (0.0, 3.0):
            worker.delay_s = delay
            records.append(drive(eval_bus, route, 300.0, seed=3))
    finally:
        for loop in loops:
            loop.stop()
        arbiter.close()
        service.close()
    fast, slow = records
    assert fast.status == "Completed"
    assert fast.lead["decisions"], "the slow system was never asked"
    assert fast.lead["slow_waits"] == 0  # answered before it was due
    assert slow.lead["slow_waits"] >= 1  # the sim waited for the answer
    assert essence(fast) == essence(slow)
