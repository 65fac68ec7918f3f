"""The full LeAD stack as processes over real Zenoh: a broken-down car holds
the car, the arbiter asks one of two LLM workers, that worker is killed
mid-query, and the decision still comes, from the other, within the
deadline; the car passes and the route finishes.

The planner and the workers are the stand-ins of
``tests/integration/arbiter_stack.py`` (plans derived from truth, a
scripted backend that answers after a set delay), because ``lead planner``
and ``lead worker`` are not in this tree yet; the arbiter and the world
service are the real ones.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from schemas import AdminOp, SimState
from schemas.llm import Decision
from schemas.topics import ARBITER_STATE
from services.arbiter.config import WorkerClientConfig
from services.common.procs import ProcessGroup
from services.sim.routes_file import load_routes
from tests.conftest import zenoh_peer
from tests.integration.arbiter_stack import admin, start_stack

pytestmark = [pytest.mark.zenoh, pytest.mark.slow]

ROUTES = Path(__file__).resolve().parents[2] / "routes" / "dev.yaml"
WORKER_DELAY_S = 3.0
"""Wall time each scripted worker takes: long enough to kill one mid-query."""


@pytest.fixture
def group(tmp_path: Path) -> Iterator[ProcessGroup]:
    g = ProcessGroup(tmp_path / "logs")
    try:
        yield g
    finally:
        g.stop_all()


def test_worker_killed_mid_query_the_other_answers_and_the_run_finishes(
    router_endpoint: str, group: ProcessGroup
) -> None:
    route = next(
        r for r in load_routes(ROUTES).routes if r.id == "dev-town01-broken-down"
    )
    run = "itlead"
    procs = start_stack(
        group,
        router_endpoint,
        run,
        arbiter=[],
        workers={"w0": WORKER_DELAY_S, "w1": WORKER_DELAY_S},
    )
    bus = zenoh_peer(router_endpoint, run)
    killed = ""
    try:
        states = bus.subscribe(ARBITER_STATE)
        assert admin(bus, AdminOp.LOAD_ROUTE, route=route, seed=0).ok
        assert admin(bus, AdminOp.START).ok
        deadline = time.monotonic() + 400.0
        while True:
            state = states.recv(0.2)
            asked = state is not None and state.query_outstanding and state.worker_id
            if asked and not killed:
                killed = state.worker_id
                time.sleep(0.5)  # it has the query and is working on it
                procs[killed].proc.kill()
            if admin(bus, AdminOp.STATUS).status.state is SimState.ENDED:
                break
            assert time.monotonic() < deadline, "route did not end in time"
        record = admin(bus, AdminOp.RESULTS).record
    finally:
        bus.close()
    assert killed, "the arbiter never asked a worker"
    other = {"w0": "w1", "w1": "w0"}[killed]
    assert record.status == "Completed", record.status
    lead = record.lead
    assert lead["late_controls"] == 0
    decisions = lead["decisions"]
    assert decisions, "no decision reached the results"
    first = decisions[0]
    assert first["worker_id"] == other
    assert first["decision"] == Decision.OVERTAKE_LEFT.value
    assert first["latency_s"] < WorkerClientConfig().query_deadline_s
    assert first["sim_latency_s"] == pytest.approx(1.5)  # lockstep: exactly
    assert "completed" in first["outcome"]
    assert first["query"]["holder_index"] >= 0
    assert lead["slow_waits"] >= 1  # the sim waited for it, declared
    assert lead["mode_time_s"].get("slow_exec", 0.0) > 0.0
