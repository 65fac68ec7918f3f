"""``deploy/run_all.sh``, the main job, as a user runs it: the stack as
processes, an evaluation with results, plots and recordings on disk, and
nothing left running afterwards, also after Ctrl-C."""

from __future__ import annotations

import importlib.util
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

pytestmark = [pytest.mark.slow, pytest.mark.zenoh]

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "deploy" / "run_all.sh"
HAS_PLANNER = importlib.util.find_spec("services.fast_planner.main") is not None


def run_all(*args: str, out: Path) -> subprocess.Popen[str]:
    """The script in its own session (as a terminal's job), on this Python."""
    return subprocess.Popen(
        ["bash", str(SCRIPT), "--out", str(out), *args],
        cwd=ROOT,
        env={**os.environ, "LEAD_PYTHON": sys.executable},
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )


def started_pids(output: str) -> list[int]:
    return [
        int(pid) for pid in re.findall(r"run_all: started \S+ \(pid (\d+)\)", output)
    ]


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie is gone for every purpose but its table entry
    stat = Path(f"/proc/{pid}/stat")
    return not (stat.exists() and stat.read_text().split()[2] == "Z")


def assert_nothing_left(output: str, expected: int) -> None:
    pids = started_pids(output)
    assert len(pids) == expected, output
    deadline = time.monotonic() + 10.0
    while any(alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not [p for p in pids if alive(p)], output


def case_study(tmp_path: Path) -> Path:
    """The paper's case study alone, from the default route file."""
    data = yaml.safe_load((ROOT / "routes" / "demo.yaml").read_text())
    data["routes"] = [r for r in data["routes"] if r["id"].startswith("case-study")]
    path = tmp_path / "case-study.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.mark.skipif(not HAS_PLANNER, reason="lead planner is not in this tree yet")
def test_the_lead_stack_drives_the_case_study_and_leaves_nothing_running(
    tmp_path: Path,
) -> None:
    out = tmp_path / "run"
    proc = run_all("--routes", str(case_study(tmp_path)), "--workers", "2", out=out)
    output, _ = proc.communicate(timeout=900)
    assert proc.returncode == 0, output
    assert "GLOBAL (1/1 routes)" in output
    # router, sim, two workers, planner, arbiter: separate processes
    assert_nothing_left(output, expected=6)
    data = json.loads((out / "results.json").read_text())
    (record,) = data["_checkpoint"]["records"]
    assert data["lead"]["agent"] == "lead"
    decisions = record["lead"]["decisions"]
    assert decisions, "the slow system was never asked"
    assert all(d["backend"] == "rule" for d in decisions)
    assert (out / "plots" / "case-study-broken-down-car.png").stat().st_size > 10_000
    assert (out / "plots" / "case-study-broken-down-car.timeline.png").exists()
    assert (out / "plots" / "scores.png").exists()
    assert (out / "recordings" / "case-study-broken-down-car.mcap").stat().st_size > 0
    trace = json.loads((out / "traces" / "case-study-broken-down-car.json").read_text())
    assert trace["arbiter"]["rows"], "no arbiter state was sampled"


def test_ctrl_c_stops_the_evaluation_and_every_process(tmp_path: Path) -> None:
    out = tmp_path / "run"
    proc = run_all("--agent", "expert", out=out)
    results = out / "results.json"
    deadline = time.monotonic() + 300
    while not results.exists():
        assert proc.poll() is None and time.monotonic() < deadline
        time.sleep(0.1)
    os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C in a terminal sends
    output, _ = proc.communicate(timeout=120)
    assert proc.returncode == 130, output
    assert "results.json holds the finished routes" in output
    assert_nothing_left(output, expected=3)  # router, sim, expert
    data = json.loads(results.read_text())
    done, total = data["_checkpoint"]["progress"]
    assert 1 <= done < total == 3
    assert all(r["status"] == "Completed" for r in data["_checkpoint"]["records"])
