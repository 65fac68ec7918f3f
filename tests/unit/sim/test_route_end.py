"""The world service announces each route's end once on ``sim/events``,
when its record is final, whether the route ran to its end or was stopped."""

from __future__ import annotations

import threading
import time

from schemas import AdminOp, AdminRequest, SimState
from schemas.route import RouteSpec, TrafficSpec
from schemas.sim import EventKind
from schemas.topics import ADMIN, EVENTS, TRUTH
from services.common.bus import Bus
from services.common.fake_bus import FakeBus, FakeNetwork
from services.sim.config import SimConfig
from services.sim.expert_main import ExpertAgent
from services.sim.service import SimService

SHORT = RouteSpec(
    id="end-short",
    town="town02",
    path=["a1", "b1"],
    start_frac=0.15,
    end_frac=0.75,
    traffic=TrafficSpec(vehicles=4, pedestrians=0),
)


def admin(bus: Bus, op: AdminOp, **kwargs):
    return bus.get(ADMIN, AdminRequest(op=op, **kwargs), timeout_s=30.0)


def wait_end(bus: Bus, limit_s: float) -> None:
    deadline = time.monotonic() + limit_s
    while admin(bus, AdminOp.STATUS).status.state is not SimState.ENDED:
        assert time.monotonic() < deadline, "route did not end in time"
        time.sleep(0.05)


def route_ends(events) -> list[str]:
    return [e.message for e in events.drain() if e.kind is EventKind.ROUTE_ENDED]


def drive_with_expert(cfg: SimConfig, make_agent=ExpertAgent, make_service=SimService):
    """(record, route-end messages) of SHORT driven by an expert agent, in
    the world service ``make_service(bus, cfg)``."""
    net = FakeNetwork()
    sim_bus, agent_bus, eval_bus = (FakeBus(net, run="end") for _ in range(3))
    events = eval_bus.subscribe(EVENTS)
    service = make_service(sim_bus, cfg)
    agent = make_agent(agent_bus)
    stop = threading.Event()

    def drive() -> None:
        while not stop.is_set():
            agent.step(0.05)

    thread = threading.Thread(target=drive, daemon=True)
    try:
        assert admin(eval_bus, AdminOp.LOAD_ROUTE, route=SHORT, seed=1).ok
        thread.start()
        assert admin(eval_bus, AdminOp.START).ok
        wait_end(eval_bus, 120.0)
        record = admin(eval_bus, AdminOp.RESULTS).record
    finally:
        stop.set()
        thread.join(5.0)
        service.close()
    return record, route_ends(events)


def test_a_completed_route_is_announced_once_after_its_record() -> None:
    record, ends = drive_with_expert(SimConfig(agent_wait_s=10.0))
    assert record.status == "Completed"
    assert ends == ["Completed"]


def test_a_stopped_route_is_announced_once() -> None:
    net = FakeNetwork()
    sim_bus, eval_bus = FakeBus(net, run="end"), FakeBus(net, run="end")
    eval_bus.subscribe(TRUTH)  # a listener, so the world starts at once
    events = eval_bus.subscribe(EVENTS)
    service = SimService(
        sim_bus, SimConfig(control_timeout_s=0.02, first_control_timeout_s=0.02)
    )
    try:
        assert admin(eval_bus, AdminOp.LOAD_ROUTE, route=SHORT).ok
        assert admin(eval_bus, AdminOp.START).ok
        assert admin(eval_bus, AdminOp.STOP).ok
        wait_end(eval_bus, 30.0)
    finally:
        service.close()
    assert route_ends(events) == ["Failed - Stopped by the evaluator"]


class _SlowStart(ExpertAgent):
    """An expert that takes longer than the per-tick timeout to get ready for
    a route (as an agent fetching the map and building its lanes on a busy
    machine)."""

    def __init__(self, bus: Bus, delay_s: float) -> None:
        super().__init__(bus)
        self.delay_s = delay_s

    def _load_expert(self):
        time.sleep(self.delay_s)
        return super()._load_expert()


def test_a_slow_first_command_of_a_route_is_waited_for() -> None:
    def late_controls(first_timeout_s: float) -> int:
        cfg = SimConfig(
            agent_wait_s=10.0,
            control_timeout_s=0.1,
            first_control_timeout_s=first_timeout_s,
        )
        record, _ = drive_with_expert(cfg, lambda bus: _SlowStart(bus, delay_s=0.5))
        assert record.status == "Completed"
        return int(record.lead["late_controls"])

    assert late_controls(first_timeout_s=10.0) == 0
    assert late_controls(first_timeout_s=0.1) > 0  # without the longer first wait


class _LossyTruth:
    """A truth subscription that loses the first copy of every 20th frame
    (the world stream is best-effort: it drops under congestion)."""

    def __init__(self, inner) -> None:
        self.inner = inner
        self.lost: set[int] = set()

    def recv(self, timeout_s: float):
        truth = self.inner.recv(timeout_s)
        if truth is None or truth.tick % 20 != 7 or truth.tick in self.lost:
            return truth
        self.lost.add(truth.tick)
        return None


class _Lossy(ExpertAgent):
    """An expert whose truth frames are sometimes lost."""

    def __init__(self, bus: Bus) -> None:
        super().__init__(bus)
        self.truth = _LossyTruth(self.truth)


def test_a_lost_frame_is_sent_again_and_the_run_stays_exact() -> None:
    def drive(resend_s: float, make_agent=ExpertAgent):
        cfg = SimConfig(agent_wait_s=10.0, control_timeout_s=0.5, resend_s=resend_s)
        record, _ = drive_with_expert(cfg, make_agent)
        assert record.status == "Completed"
        return record.lead

    exact = drive(resend_s=0.05)
    lossy = drive(resend_s=0.05, make_agent=_Lossy)
    assert lossy["late_controls"] == 0 and lossy["resent_ticks"] >= 5
    assert lossy["trace"] == exact["trace"] and lossy["ticks"] == exact["ticks"]
    # without the resend, each lost frame costs a tick of the previous command
    unsent = drive(resend_s=10.0, make_agent=_Lossy)
    assert unsent["late_controls"] >= 5
