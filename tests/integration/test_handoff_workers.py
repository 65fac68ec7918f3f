"""The full LeAD stack as processes over real Zenoh.

- A broken-down car holds the car, the arbiter asks one of two LLM workers,
  that worker is killed mid-query, and the decision still comes, from the
  other, within the deadline; the car passes and the route finishes. The
  workers here are the scripted ones of ``tests/integration/arbiter_stack.py``,
  which take a set time to answer, so that one can be killed while it holds
  the query.
- With ``lead worker --backend rule`` processes, a pedestrian standing at
  the kerb is passed.

The planner is the stand-in of ``tests/integration/arbiter_stack.py`` (plans
derived from truth) until ``lead planner`` is in this tree; the arbiter, the
world service and ``lead worker`` are the real ones.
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
from tests.integration.arbiter_stack import admin, drive, start_stack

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


def test_lead_stack_with_rule_workers_passes_a_pedestrian_at_the_kerb(
    router_endpoint: str, group: ProcessGroup
) -> None:
    """The fast system stops for a pedestrian standing at the kerb; the
    rule-based workers (``lead worker --backend rule``) see that it is not
    in the way, and the slow controller drives on."""
    board = ROUTES.parent / "leaderboard_v1.yaml"
    route = next(r for r in load_routes(board).routes if r.id == "town07-r1")
    run = "itrule"
    start_stack(group, router_endpoint, run, arbiter=[], rule_workers=("r0", "r1"))
    bus = zenoh_peer(router_endpoint, run)
    try:
        record = drive(bus, route, 400.0)
    finally:
        bus.close()
    assert record.status == "Completed", record.status
    decisions = record.lead["decisions"]
    assert decisions, "the slow system was never asked"
    acted = [d for d in decisions if d["decision"] != Decision.HOLD.value]
    assert acted and all(d["backend"] == "rule" for d in decisions)
    assert "completed" in acted[0]["outcome"]
    assert acted[0]["worker_id"] in ("r0", "r1")
    assert acted[0]["reasoning"]["perception"]
    assert acted[0]["prompt"] or acted[0]["scene_text"]
