"""The AD stack as separate processes over real Zenoh, in lockstep: the world
service (``lead sim``), ``lead planner`` with the shipped checkpoint (sensor
frames only) and the arbiter (``lead arbiter --no-llm``).
"""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from schemas.route import RouteSpec, TrafficSpec
from schemas.topics import ARBITER_STATE
from services.common.procs import ProcessGroup
from tests.conftest import zenoh_peer
from tests.integration.arbiter_stack import drive, start_stack

SHORT = RouteSpec(
    id="it-arbiter-short",
    town="town02",
    path=["a1", "b1"],
    start_frac=0.15,
    end_frac=0.75,
    traffic=TrafficSpec(vehicles=6, pedestrians=2),
)


@pytest.fixture
def group(tmp_path: Path) -> Iterator[ProcessGroup]:
    g = ProcessGroup(tmp_path / "logs")
    try:
        yield g
    finally:
        g.stop_all()


@pytest.mark.slow
@pytest.mark.zenoh
def test_sim_planner_and_arbiter_processes_complete_a_route_in_lockstep(
    router_endpoint: str, group: ProcessGroup
) -> None:
    run = "itad"
    start_stack(group, router_endpoint, run, arbiter=["--no-llm"], planner="lead")
    bus = zenoh_peer(router_endpoint, run)
    try:
        states = bus.subscribe(ARBITER_STATE)
        record = drive(bus, SHORT, 240.0)
        state = states.last
    finally:
        bus.close()
    assert record.status == "Completed", record.status
    assert record.scores.score_route == 100.0
    assert not any(record.infractions.values()), record.infractions
    lead = record.lead
    assert lead["late_controls"] == 0
    assert lead["slow_waits"] == 0 and lead["decisions"] == []
    driven = record.meta.duration_game
    assert lead["mode_time_s"]["e2e"] > 0.9 * driven, lead["mode_time_s"]
    assert state is not None and state.active_rule and state.live_workers == 0


def run_lead(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "services.lead", *args],
        capture_output=True,
        text=True,
        timeout=60,
    )


@pytest.mark.parametrize(
    ("override", "problem"),
    [
        ("handoff.wait_threshold_s=-1", "wait_threshold_s"),
        ("no_such_setting=1", "no_such_setting"),
    ],
)
def test_lead_arbiter_refuses_bad_settings(override: str, problem: str) -> None:
    result = run_lead("arbiter", "--no-llm", "--set", override)
    assert result.returncode == 2
    assert problem in result.stderr


def test_lead_arbiter_is_a_command() -> None:
    assert "  arbiter" in run_lead("--help").stdout
    assert "--no-llm" in run_lead("arbiter", "--help").stdout
