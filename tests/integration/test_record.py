"""``lead record`` on a real stack: the world service and the expert over
Zenoh on loopback, the recorder as its own process; the file is read back
with the ``mcap`` reader."""

from __future__ import annotations

import contextlib
import itertools
import json
import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from schemas import AdminOp
from schemas.route import RouteSpec, TrafficSpec
from services.common.bus import Bus
from services.common.procs import ProcessGroup
from services.sim.config import SimConfig
from services.sim.expert_main import ExpertAgent
from services.sim.service import SimService
from services.viz.bridge import CHANNELS
from services.viz.clock import NS_PER_S
from tests.conftest import zenoh_peer
from tests.integration.test_sim_service import admin, wait_end
from tests.unit.viz.mcap_read import read_recording

pytestmark = pytest.mark.zenoh

_runs = itertools.count()
ROUTE = RouteSpec(
    id="rec-short",
    town="town02",
    path=["a1", "b1"],
    start_frac=0.15,
    end_frac=0.45,
    traffic=TrafficSpec(vehicles=6, pedestrians=2),
)


@contextlib.contextmanager
def expert_world(endpoint: str, run: str) -> Iterator[Bus]:
    """The world service and the expert driving it on ``run``, in this
    process over real Zenoh; yields the evaluator's bus."""
    sim_bus, agent_bus, eval_bus = (zenoh_peer(endpoint, run) for _ in range(3))
    service = SimService(sim_bus, SimConfig(agent_wait_s=10.0))
    agent = ExpertAgent(agent_bus)
    stop = threading.Event()
    thread = threading.Thread(
        target=lambda: [agent.step(0.1) for _ in iter(stop.is_set, True)], daemon=True
    )
    thread.start()
    try:
        yield eval_bus
    finally:
        stop.set()
        thread.join(5.0)
        service.close()
        for bus in (sim_bus, agent_bus, eval_bus):
            bus.close()


@pytest.fixture
def world(router_endpoint: str) -> Iterator[tuple[str, Bus]]:
    run = f"rec{next(_runs)}"
    with expert_world(router_endpoint, run) as eval_bus:
        yield run, eval_bus


def start_record(group: ProcessGroup, run: str, endpoint: str, out: Path, *args: str):
    recorder = group.start_lead(
        "record", "record", "--out", str(out), "--run", run, "--connect", endpoint,
        *args,
    )  # fmt: skip
    group.wait_ready(recorder, "record ready")
    return recorder


def start_route(eval_bus: Bus) -> None:
    assert admin(eval_bus, AdminOp.LOAD_ROUTE, route=ROUTE, seed=2).ok
    assert admin(eval_bus, AdminOp.START).ok


def test_lead_record_writes_a_route_that_reads_back(
    world, router_endpoint: str, tmp_path: Path
) -> None:
    run, eval_bus = world
    out = tmp_path / "run.mcap"
    with ProcessGroup(tmp_path / "logs") as group:
        recorder = start_record(group, run, router_endpoint, out, "--log-json")
        start_route(eval_bus)
        wait_end(eval_bus, 120.0)
        record = admin(eval_bus, AdminOp.RESULTS).record
        assert recorder.proc.wait(timeout=60.0) == 0  # it stopped at the route end
        summary = recorder.log_path.read_text()
    assert record.status == "Completed"
    ticks = record.lead["ticks"]
    rec = read_recording(out)
    silent = {  # no planner, arbiter or infraction in an expert run
        "/planner/plan",
        "/planner/flags",
        "/arbiter/state",
        "/arbiter/decisions",
        "/world/infractions",
    }
    assert {topic: c[0] for topic, c in rec.channels.items()} == {
        t: s for t, s in CHANNELS.items() if t not in silent
    }
    world_channels = ("/tf", "/ego/pose", "/ego/state", "/world/actors")
    counts = {t: rec.counts[t] for t in world_channels}
    assert len(set(counts.values())) == 1, counts  # one of each per world tick
    assert 0.95 * ticks <= counts["/tf"] <= ticks
    assert 0.95 * ticks <= rec.counts["/sensors/lidar_bev"] <= ticks
    assert rec.counts["/sensors/cameras"] == rec.counts["/sensors/lidar_bev"]
    assert rec.counts["/map"] == rec.counts["/map/route"] == 1
    assert rec.counts["/world/signals"] >= 1
    logs = [log.message for log in rec.of("/log")]
    assert "route_started" in logs[0] and "route_ended: Completed" in logs[-1]
    assert "1 route(s) ended" in summary
    times = [t for topic, t, _ in rec.messages if topic == "/tf"]
    assert times == sorted(times)
    span_s = (times[-1] - times[0]) / NS_PER_S
    assert span_s == pytest.approx((counts["/tf"] - 1) * 0.05, abs=0.5)
    last = rec.of("/ego/state")[-1]
    assert last["route_id"] == ROUTE.id and last["route_progress_pct"] > 95.0
    assert rec.metadata["lead"]["run"] == run
    assert f"over {counts['/tf']} world ticks" in summary
    layout = json.loads((tmp_path / "run.layout.json").read_text())
    assert layout["content"]["type"] == "split"


def test_lead_record_stops_cleanly_on_sigterm(
    world, router_endpoint: str, tmp_path: Path
) -> None:
    run, eval_bus = world
    out = tmp_path / "part.mcap"
    with ProcessGroup(tmp_path / "logs") as group:
        recorder = start_record(group, run, router_endpoint, out, "--routes", "0")
        start_route(eval_bus)
        deadline = time.monotonic() + 60.0
        while admin(eval_bus, AdminOp.STATUS).status.sim_time_s < 3.0:
            assert time.monotonic() < deadline
            time.sleep(0.1)
        recorder.proc.send_signal(signal.SIGTERM)
        assert recorder.proc.wait(timeout=30.0) == 0
        admin(eval_bus, AdminOp.STOP)
    rec = read_recording(out)  # a finished file, with summary and statistics
    ticks = rec.counts["/tf"]
    assert ticks > 0 and rec.counts["/world/actors"] == ticks
    assert rec.counts["/log"] == 1  # started, and no end: it was interrupted
    summary = recorder.log_path.read_text()
    assert f"over {ticks} world ticks" in summary and "stopped by stop" in summary
