"""``lead planner`` as a process over real Zenoh on loopback: it answers
SensorFrames with Plans, and refuses a broken checkpoint at start."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from schemas.topics import PLAN, SENSORS
from services.common.procs import ProcessGroup
from services.eval.bench import sample_sensor_frame
from services.fast_planner.checkpoint import save_checkpoint
from services.fast_planner.model import PlannerNet
from tests.conftest import zenoh_peer
from tests.unit.fast_planner.tiny import TINY

pytestmark = pytest.mark.zenoh


def wait_for_line(path: Path, text: str, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists() and text in path.read_text(errors="replace"):
            return True
        time.sleep(0.1)
    return False


def test_planner_answers_sensor_frames_with_plans(
    router_endpoint: str, tmp_path: Path
) -> None:
    torch.manual_seed(0)
    ckpt = tmp_path / "tiny.pt"
    save_checkpoint(ckpt, PlannerNet(TINY))
    procs = ProcessGroup(tmp_path / "logs")
    bus = zenoh_peer(router_endpoint, run="plan1")
    try:
        child = procs.start_lead(
            "planner",
            "planner",
            "--connect",
            router_endpoint,
            "--run",
            "plan1",
            "--checkpoint",
            str(ckpt),
            "--set",
            "threads=1",
        )
        assert wait_for_line(child.log_path, "planner ready", 60.0), (
            child.log_path.read_text()
        )
        plans = bus.subscribe(PLAN)
        sensors = bus.publisher(SENSORS)
        assert sensors.wait_for_subscribers(10.0)
        got = []
        for tick in range(1, 6):
            frame = sample_sensor_frame(tick=tick, sim_time_s=tick * 0.05)
            sensors.put(frame)
            deadline = time.monotonic() + 10.0
            while time.monotonic() < deadline:
                plan = plans.recv(0.5)
                if plan is not None and plan.tick == tick:
                    got.append(plan)
                    break
        assert [p.tick for p in got] == [1, 2, 3, 4, 5]
        plan = got[-1]
        assert plan.waypoints_m.shape == (6, 2) and np.isfinite(plan.waypoints_m).all()
        assert plan.model_id.startswith("tiny-") and plan.inference_ms > 0
        assert child.proc.poll() is None
    finally:
        bus.close()
        procs.stop_all()


@pytest.mark.parametrize("problem", ["missing", "corrupt", "mismatch"])
def test_a_broken_checkpoint_stops_the_start_naming_the_file(
    tmp_path: Path, problem: str
) -> None:
    ckpt = tmp_path / "planner.pt"
    save_checkpoint(ckpt, PlannerNet(TINY))
    expected = {
        "missing": "checkpoint missing",
        "corrupt": "not a readable checkpoint",
        "mismatch": "another config",
    }[problem]
    if problem == "missing":
        ckpt.unlink()
    elif problem == "corrupt":
        ckpt.write_bytes(b"\x00" * 64)
    else:
        cfg = ckpt.with_suffix(".json")
        cfg.write_text(cfg.read_text().replace('"d_model": 16', '"d_model": 32'))
    result = subprocess.run(
        [sys.executable, "-m", "services.lead", "planner", "--checkpoint", str(ckpt)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 2
    assert str(ckpt) in result.stderr and expected in result.stderr
