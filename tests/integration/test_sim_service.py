"""The world service over real Zenoh sessions: lockstep with the expert,
garbage on sim/control, late controls, the realtime watchdog, admin errors."""

from __future__ import annotations

import itertools
import threading
import time
from collections.abc import Iterator

import pytest

from schemas import AdminOp, AdminRequest, MapRequest, SimState
from schemas.route import RouteSpec, TrafficSpec
from schemas.sim import TimeMode
from schemas.topics import ADMIN, CONTROL, MAP
from services.common.bus import Bus
from services.sim.config import SimConfig
from services.sim.expert_main import ExpertAgent
from services.sim.service import SimService
from tests.conftest import zenoh_peer

pytestmark = pytest.mark.zenoh

_runs = itertools.count()
SHORT = RouteSpec(
    id="it-short",
    town="town02",
    path=["a1", "b1"],
    start_frac=0.15,
    end_frac=0.75,
    traffic=TrafficSpec(vehicles=6, pedestrians=2),
)


@pytest.fixture
def stack(router_endpoint: str) -> Iterator[tuple[Bus, Bus, Bus]]:
    """(world service bus, agent bus, evaluator bus) on one run id."""
    run = f"it{next(_runs)}"
    buses = [zenoh_peer(router_endpoint, run) for _ in range(3)]
    try:
        yield tuple(buses)  # type: ignore[misc]
    finally:
        for bus in buses:
            bus.close()


def admin(bus: Bus, op: AdminOp, **kwargs):
    assert bus.wait_for_server(ADMIN, 10.0)
    return bus.get(ADMIN, AdminRequest(op=op, **kwargs), timeout_s=30.0)


def wait_end(bus: Bus, limit_s: float) -> None:
    deadline = time.monotonic() + limit_s
    while admin(bus, AdminOp.STATUS).status.state is not SimState.ENDED:
        assert time.monotonic() < deadline, "route did not end in time"
        time.sleep(0.1)


def test_expert_drives_a_route_in_lockstep_despite_garbage_controls(stack) -> None:
    sim_bus, agent_bus, eval_bus = stack
    service = SimService(sim_bus, SimConfig(agent_wait_s=10.0))
    agent = ExpertAgent(agent_bus)
    stop = threading.Event()

    def drive() -> None:
        while not stop.is_set():
            agent.step(0.1)

    def spam() -> None:
        key = CONTROL.key(agent_bus.run)
        while not stop.is_set():
            agent_bus.session.put(key, b"\x92\x01\x02not a control")
            time.sleep(0.05)

    threads = [
        threading.Thread(target=drive, daemon=True),
        threading.Thread(target=spam, daemon=True),
    ]
    try:
        assert admin(eval_bus, AdminOp.LOAD_ROUTE, route=SHORT, seed=1).ok
        for thread in threads:
            thread.start()
        assert admin(eval_bus, AdminOp.START).ok
        wait_end(eval_bus, 90.0)
        record = admin(eval_bus, AdminOp.RESULTS).record
    finally:
        stop.set()
        for thread in threads:
            thread.join(5.0)
        service.close()
    assert record.status == "Completed"
    assert record.scores.score_route == 100.0
    assert record.lead["malformed_controls"] > 0
    assert record.lead["late_controls"] == 0
    assert record.lead["mode_time_s"]["expert"] > 5.0


def test_silent_agent_gets_late_controls_and_the_route_ends(stack) -> None:
    sim_bus, agent_bus, eval_bus = stack
    # an agent that listens (so the sim starts) but never answers
    agent_bus.subscribe(__import__("schemas.topics", fromlist=["TRUTH"]).TRUTH)
    service = SimService(
        sim_bus,
        SimConfig(
            control_timeout_s=0.05,
            first_control_timeout_s=0.05,
            max_late_in_a_row=20,
            agent_wait_s=5.0,
        ),
    )
    try:
        assert admin(eval_bus, AdminOp.LOAD_ROUTE, route=SHORT).ok
        assert admin(eval_bus, AdminOp.START).ok
        wait_end(eval_bus, 30.0)
        record = admin(eval_bus, AdminOp.RESULTS).record
    finally:
        service.close()
    assert record.status == "Failed - Agent stopped answering"
    assert record.lead["late_controls"] == 20


def test_realtime_watchdog_brakes_without_commands(stack) -> None:
    sim_bus, _, eval_bus = stack
    service = SimService(sim_bus, SimConfig(agent_wait_s=0.0))
    try:
        assert admin(
            eval_bus, AdminOp.LOAD_ROUTE, route=SHORT, time_mode=TimeMode.REALTIME
        ).ok
        assert admin(eval_bus, AdminOp.START).ok
        time.sleep(1.0)
        status = admin(eval_bus, AdminOp.STATUS).status
        assert (
            status.state is SimState.RUNNING and status.time_mode is TimeMode.REALTIME
        )
        assert 0.5 < status.sim_time_s < 2.0  # wall-clock pace
        admin(eval_bus, AdminOp.STOP)
        record = admin(eval_bus, AdminOp.RESULTS).record
    finally:
        service.close()
    assert record.lead["watchdog_brakes"] >= 10
    assert record.status.startswith("Failed")


def test_map_and_admin_errors(stack) -> None:
    sim_bus, _, eval_bus = stack
    service = SimService(sim_bus, SimConfig())
    try:
        from services.common.errors import QueryRejected

        assert eval_bus.wait_for_server(MAP, 10.0)
        with pytest.raises(QueryRejected, match="no route loaded"):
            eval_bus.get(MAP, MapRequest(), timeout_s=10.0)
        bad = SHORT.model_copy(update={"path": ["a1", "nowhere"]})
        reply = admin(eval_bus, AdminOp.LOAD_ROUTE, route=bad)
        assert not reply.ok and "unknown node 'nowhere'" in reply.message
        assert not admin(eval_bus, AdminOp.START).ok  # nothing loaded
        assert not admin(eval_bus, AdminOp.RESULTS).ok
        assert admin(eval_bus, AdminOp.LOAD_ROUTE, route=SHORT).ok
        data = eval_bus.get(MAP, MapRequest(), timeout_s=10.0)
        assert data.town == "town02" and len(data.lanes) > 100
    finally:
        service.close()
