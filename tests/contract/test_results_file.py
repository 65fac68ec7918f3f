"""``results.json`` as the Leaderboard 1.0 tools read it.

The evaluator's own code path (runner over a bus, then ``write_results``) is
fed by a world service stand-in on the in-memory bus that answers with
records the real scorer made. The file is checked against a model of what
the Leaderboard 1.0 tools read (``tests/contract/lb1_results.py``, written
from their source). When ``LB1_TOOLS_ROOT`` names a folder holding checkouts
of carla-simulator/leaderboard and scenario_runner on their
``leaderboard-1.0`` branches (as ``leaderboard/`` and ``scenario_runner/``)
and ``dictor`` and ``requests`` import there (a ``deps/`` folder beside them
is added to the path), the real tools also run on the files: their statistics
manager's resume path, ``generate_evalai_stdout.py``,
``generate_evalai_results.py`` and ``merge_statistics.py`` over two partial
runs. They need those two packages and the Leaderboard's source, which this
project does not ship, so without that folder those tests are skipped.
"""

from __future__ import annotations

import copy
import json
import os
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pydantic
import pytest

from schemas.route import RouteSpec
from schemas.sim import (
    AdminOp,
    AdminReply,
    AdminRequest,
    RouteRecord,
    SimState,
    SimStatus,
)
from schemas.topics import ADMIN
from services.common.fake_bus import FakeBus, FakeNetwork
from services.eval import runner
from services.eval.report import write_results
from services.sim.scoring import DenseRoute, RouteScorer, TickSample, route_timeout_s
from tests.contract.lb1_results import ResultsFile

SENSORS = ["carla_opendrive_map", "carla_gnss", "carla_imu", "carla_speedometer"]
SCORE_KEYS = ("score_route", "score_penalty", "score_composed")


def scored(route_id: str, how: str) -> dict[str, Any]:
    """A 300 m route scored by the real scorer: completed, collision or blocked."""
    scorer = RouteScorer(route_id, 0, DenseRoute.from_polyline([[0, 0], [300, 0]]))
    for i in range(1, 5000):
        t = i * 0.05
        x = 0.0 if how == "blocked" else min(0.5 * i, 300.0)
        hits = [(7, "vehicle", "vehicle.car")] if how == "collision" and i == 40 else []
        sample = TickSample(t, x, 0.0, 0.0, 0.0 if how == "blocked" else 10.0)
        sample.collisions = hits
        if scorer.update(sample) is not None:
            break
    return scorer.finish(duration_system_s=1.5, extra={"town": "town02"})


class FakeWorld:
    """Answers ``sim/admin`` like the world service, with prepared records."""

    def __init__(self, bus: FakeBus, records: dict[str, dict[str, Any]]) -> None:
        self.records = records
        self.loaded: RouteSpec | None = None
        self.ops: list[AdminOp] = []
        self.never_end = False
        self.timeout_s = 85.0
        bus.serve(ADMIN, self.handle, workers=1)

    def status(self, state: SimState) -> SimStatus:
        return SimStatus(
            state=state, route_length_m=100.0, route_timeout_s=self.timeout_s
        )

    def handle(self, request: AdminRequest) -> AdminReply:
        self.ops.append(request.op)
        if request.op is AdminOp.LOAD_ROUTE:
            self.loaded = request.route
            return AdminReply(ok=True, status=self.status(SimState.LOADED))
        if request.op is AdminOp.STATUS and self.never_end:
            return AdminReply(ok=True, status=self.status(SimState.RUNNING))
        if request.op is AdminOp.RESULTS:
            assert self.loaded is not None
            record = RouteRecord.model_validate(self.records[self.loaded.id])
            return AdminReply(
                ok=True, status=self.status(SimState.ENDED), record=record
            )
        return AdminReply(ok=True, status=self.status(SimState.ENDED))


def route(route_id: str) -> RouteSpec:
    # a path no town has: a runner that planned the route itself would fail
    return RouteSpec(id=route_id, town="town02", path=["zz1", "zz2"])


FILE = ["town02-a", "town02-b", "town02-c", "town02-d"]
HOW = {"town02-a": "completed", "town02-b": "collision", "town02-c": "blocked"}
HOW["town02-d"] = "completed"


def evaluate(tmp: Path, chosen: list[str], name: str) -> Path:
    """What ``lead eval --only <chosen>`` writes, through the real runner."""
    bus = FakeBus(FakeNetwork())
    FakeWorld(bus, {rid: scored(rid, HOW[rid]) for rid in FILE})
    todo = [(i, rid) for i, rid in enumerate(FILE) if rid in chosen]
    outcomes = [
        runner.drive_route(bus, route(rid), k, route_number=i, seed=0)
        for k, (i, rid) in enumerate(todo)
    ]
    bus.close()
    return write_results(
        tmp / name, [o.record for o in outcomes], len(todo), {"agent": "x"}, SENSORS
    )


def load(path: Path) -> dict[str, Any]:
    return json.loads(path.read_text())


def test_results_file_has_the_shape_the_leaderboard_tools_read(tmp_path: Path) -> None:
    data = load(evaluate(tmp_path, FILE, "all"))
    results = ResultsFile.model_validate(data)
    records = data["_checkpoint"]["records"]
    assert [r["route_id"] for r in records] == [f"RouteScenario_{i}" for i in range(4)]
    assert [r["lead"]["route_file_id"] for r in records] == FILE
    assert results.sensors == SENSORS
    # a blocked route is an agent error: the entry is finished, with agent errors
    assert data["entry_status"] == "Finished with agent errors"
    assert data["eligible"] is True
    glob = data["_checkpoint"]["global_record"]
    assert glob["meta"]["total_length"] == pytest.approx(1200.0)
    assert glob["meta"]["duration_system"] == pytest.approx(6.0)
    assert glob["meta"]["exceptions"] == [
        ["RouteScenario_2", 2, "Failed - Agent got blocked"]
    ]


def test_a_partial_run_keeps_file_numbers_and_counts_its_own_routes(
    tmp_path: Path,
) -> None:
    data = load(evaluate(tmp_path, ["town02-b", "town02-d"], "part"))
    ResultsFile.model_validate(data)
    records = data["_checkpoint"]["records"]
    assert [(r["index"], r["route_id"]) for r in records] == [
        (0, "RouteScenario_1"),
        (1, "RouteScenario_3"),
    ]
    assert data["_checkpoint"]["progress"] == [2, 2]
    assert data["entry_status"] == "Finished"
    assert data["_checkpoint"]["global_record"]["scores_std_dev"]["score_route"] == 0.0


def test_a_single_route_writes_nan_as_the_leaderboard_does(tmp_path: Path) -> None:
    data = load(evaluate(tmp_path, ["town02-a"], "one"))
    ResultsFile.model_validate(data)
    std = data["_checkpoint"]["global_record"]["scores_std_dev"]
    assert std == {
        "score_route": "NaN",
        "score_penalty": "NaN",
        "score_composed": "NaN",
    }


def _break(data: dict[str, Any], how: str) -> dict[str, Any]:
    bad = copy.deepcopy(data)
    check = bad["_checkpoint"]
    if how == "file route id":
        check["records"][0]["route_id"] = "town02-a"
    elif how == "sensor name":
        bad["sensors"] = ["lidar_bev"]
    elif how == "std as null":
        check["global_record"]["scores_std_dev"]["score_route"] = None
    elif how == "entry status":
        bad["entry_status"] = "Done"
    elif how == "global meta":
        del check["global_record"]["meta"]["total_length"]
    elif how == "index":
        check["records"][1]["index"] = 3
    elif how == "infraction key":
        del check["records"][0]["infractions"]["vehicle_blocked"]
    elif how == "values":
        bad["values"][0] = "99.000"
    return bad


@pytest.mark.parametrize(
    "how",
    [
        "file route id",
        "sensor name",
        "std as null",
        "entry status",
        "global meta",
        "index",
        "infraction key",
        "values",
    ],
)
def test_the_model_refuses_what_a_tool_would_choke_on(tmp_path: Path, how: str) -> None:
    data = load(evaluate(tmp_path, FILE, "all"))
    ResultsFile.model_validate(data)
    with pytest.raises(pydantic.ValidationError):
        ResultsFile.model_validate(_break(data, how))


def test_the_wall_clock_limit_comes_from_the_load_reply(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(runner, "WALL_EXTRA_S", 0.2)
    monkeypatch.setattr(runner, "POLL_S", 0.02)
    bus = FakeBus(FakeNetwork())
    world = FakeWorld(bus, {"town02-a": scored("town02-a", "completed")})
    world.never_end, world.timeout_s = True, 0.1
    done = threading.Event()
    outcome: list[runner.RouteOutcome] = []

    def drive() -> None:
        outcome.append(runner.drive_route(bus, route("town02-a"), 0, seed=0))
        done.set()

    threading.Thread(target=drive, daemon=True).start()
    assert done.wait(20.0), "the runner ignored the route's time budget"
    bus.close()
    assert AdminOp.STOP in world.ops
    assert runner.wall_limit_s(route_timeout_s(100.0)) == pytest.approx(2 * 85 + 0.2)
    assert outcome[0].record["route_id"] == "RouteScenario_0"


# --------------------------------------------------------------------------------------
# The real Leaderboard 1.0 tools, when their source is at hand
# --------------------------------------------------------------------------------------

LB1_ROOT = os.environ.get("LB1_TOOLS_ROOT")
needs_lb1 = pytest.mark.skipif(
    not LB1_ROOT,
    reason="LB1_TOOLS_ROOT is not set: the Leaderboard 1.0 tools need its source "
    "and the dictor and requests packages, which this project does not ship",
)


def lb1(*args: str, code: str | None = None) -> subprocess.CompletedProcess[str]:
    assert LB1_ROOT is not None
    root = Path(LB1_ROOT)
    paths = [root / "leaderboard", root / "scenario_runner", root / "deps"]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(str(p) for p in paths)}
    command = [sys.executable, "-c", code] if code else [sys.executable, *args]
    return subprocess.run(
        command, capture_output=True, text=True, env=env, timeout=60, check=True
    )


@needs_lb1
def test_the_leaderboard_statistics_manager_resumes_our_file(tmp_path: Path) -> None:
    path = evaluate(tmp_path, FILE, "all")
    code = (
        "import json, sys\n"
        "from leaderboard.utils.statistics_manager import StatisticsManager\n"
        "m = StatisticsManager()\n"
        f"m.resume({str(path)!r})\n"
        "g = m.compute_global_statistics(4)\n"
        "print(json.dumps({'scores': g.scores, 'std': g.scores_std_dev,\n"
        "  'infractions': g.infractions, 'meta': g.meta, 'status': g.status}))\n"
    )
    theirs = json.loads(lb1(code=code).stdout)
    ours = load(path)["_checkpoint"]["global_record"]
    for key in SCORE_KEYS:
        assert theirs["scores"][key] == pytest.approx(ours["scores"][key])
        assert theirs["std"][key] == pytest.approx(ours["scores_std_dev"][key])
    for key, rate in ours["infractions"].items():
        assert theirs["infractions"][key] == pytest.approx(rate)
    for key in ("total_length", "duration_game", "duration_system"):
        assert theirs["meta"][key] == pytest.approx(ours["meta"][key])
    # LB1.0 compares statuses with `is not`, so resumed 'Completed' routes count
    # as exceptions too; the routes that really failed are among them
    assert ["RouteScenario_2", 2, "Failed - Agent got blocked"] in theirs["meta"][
        "exceptions"
    ]


@needs_lb1
def test_the_evalai_scripts_read_our_file(tmp_path: Path) -> None:
    path = evaluate(tmp_path, FILE, "all")
    root = Path(LB1_ROOT or "") / "leaderboard" / "scripts"
    stdout_file, results_file = tmp_path / "stdout.txt", tmp_path / "evalai.json"
    lb1(
        str(root / "generate_evalai_stdout.py"), "-f", str(path), "-e", str(stdout_file)
    )
    text = stdout_file.read_text()
    assert "- Completed 4 out of the 4 routes" in text
    assert "1 OpenDrive Map" in text and "1 Speedometer" in text
    assert "Route ID: RouteScenario_3" in text
    lb1(
        str(root / "generate_evalai_results.py"),
        "-f",
        str(path),
        "-e",
        str(results_file),
    )
    accuracies = load(results_file)[0]["accuracies"]
    ours = load(path)["_checkpoint"]["global_record"]
    assert accuracies["Driving score"] == pytest.approx(
        ours["scores"]["score_composed"]
    )
    assert accuracies["Agent blocked"] == pytest.approx(
        ours["infractions"]["vehicle_blocked"]
    )


@needs_lb1
def test_merge_statistics_joins_two_partial_runs(tmp_path: Path) -> None:
    first = evaluate(tmp_path, ["town02-c", "town02-d"], "second-half")
    second = evaluate(tmp_path, ["town02-a", "town02-b"], "first-half")
    whole = load(evaluate(tmp_path, FILE, "all"))
    merged_path = tmp_path / "merged.json"
    script = Path(LB1_ROOT or "") / "leaderboard" / "scripts" / "merge_statistics.py"
    lb1(str(script), "-f", str(first), str(second), "-e", str(merged_path))
    merged = load(merged_path)
    ResultsFile.model_validate(merged)
    records = merged["_checkpoint"]["records"]
    assert [r["route_id"] for r in records] == [f"RouteScenario_{i}" for i in range(4)]
    assert [r["index"] for r in records] == [0, 1, 2, 3]
    assert merged["_checkpoint"]["progress"] == [4, 4]
    assert merged["entry_status"] == whole["entry_status"]
    assert merged["values"] == whole["values"]
    np.testing.assert_allclose(
        [merged["_checkpoint"]["global_record"]["scores"][k] for k in SCORE_KEYS],
        [whole["_checkpoint"]["global_record"]["scores"][k] for k in SCORE_KEYS],
    )
