"""The `lead` commands as a user runs them."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.contract.lb1_results import ResultsFile

ROOT = Path(__file__).resolve().parents[2]


def lead(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "services.lead", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
    )


def test_malformed_route_file_exits_2_naming_file_route_and_field(
    tmp_path: Path,
) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text(
        "routes:\n  - id: r7\n    town: town02\n    path: [a1, b1]\n    scenarios:\n"
        "      - {type: lead_vehicle_brake, trigger_m: -4}\n"
    )
    result = lead(
        "eval",
        "--routes",
        str(bad),
        "--agent",
        "expert",
        "--out",
        str(tmp_path / "out"),
    )
    assert result.returncode == 2
    assert (
        str(bad) in result.stderr
        and "route r7" in result.stderr
        and "scenarios.0.trigger_m" in result.stderr
    )


def test_render_draws_towns_and_routes(tmp_path: Path) -> None:
    out = tmp_path / "t3.png"
    assert lead("sim", "render", "--town", "town03", "--out", str(out)).returncode == 0
    assert out.stat().st_size > 10_000
    out = tmp_path / "route.png"
    result = lead(
        "sim",
        "render",
        "--route",
        "routes/dev.yaml:dev-town01-broken-down",
        "--out",
        str(out),
    )
    assert result.returncode == 0 and out.exists()
    assert lead("sim", "render", "--town", "town99", "--out", str(out)).returncode == 2


def test_python_m_services_eval_is_lead_eval() -> None:
    result = subprocess.run(
        [sys.executable, "-m", "services.eval", "--help"],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
    )
    assert result.returncode == 0, result.stderr
    assert "usage: lead eval" in result.stdout and "--routes" in result.stdout


def test_a_python_without_venv_gets_a_clear_message(tmp_path: Path) -> None:
    """Debian's python3 without python3-venv cannot make the environment."""
    fake = tmp_path / "python3"
    fake.write_text(
        "#!/bin/sh\n"
        'case "$*" in *ensurepip*) echo "No module named ensurepip" >&2; exit 1;;'
        " esac\n"
        f'exec {sys.executable} "$@"\n'
    )
    fake.chmod(0o755)
    venv = tmp_path / "venv"
    result = subprocess.run(
        ["bash", "-c", "source deploy/_venv.sh && lead_ensure_venv"],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
        env={"PATH": "/usr/bin:/bin", "PYTHON": str(fake), "LEAD_VENV": str(venv)},
    )
    assert result.returncode == 1
    version = f"{sys.version_info[0]}.{sys.version_info[1]}"
    assert f"apt-get install python{version}-venv" in result.stderr
    assert not venv.exists()


def test_help_lists_the_working_commands() -> None:
    out = lead("--help").stdout
    for name in ("router", "sim", "expert", "eval"):
        assert f"  {name}" in out


@pytest.mark.slow
@pytest.mark.zenoh
def test_eval_with_the_expert_writes_leaderboard_results(tmp_path: Path) -> None:
    out = tmp_path / "run"
    result = lead(
        "eval",
        "--routes",
        "routes/dev.yaml",
        "--only",
        "dev-town02-grid",
        "dev-town01-broken-down",
        "--agent",
        "expert",
        "--out",
        str(out),
        "--parallel",
        "2",
        timeout=400,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    data = json.loads((out / "results.json").read_text())
    ResultsFile.model_validate(data)  # what the Leaderboard 1.0 tools read
    checkpoint = data["_checkpoint"]
    assert checkpoint["progress"] == [2, 2]
    assert [
        (r["index"], r["route_id"], r["lead"]["route_file_id"])
        for r in checkpoint["records"]
    ] == [
        (0, "RouteScenario_0", "dev-town02-grid"),
        (1, "RouteScenario_1", "dev-town01-broken-down"),
    ]
    assert data["sensors"] == [
        "carla_opendrive_map",
        "carla_gnss",
        "carla_imu",
        "carla_speedometer",
    ]
    for record in checkpoint["records"]:
        assert record["status"] == "Completed"
        assert set(record["scores"]) == {
            "score_route",
            "score_penalty",
            "score_composed",
        }
    assert checkpoint["global_record"]["scores"]["score_composed"] > 90.0
    assert data["labels"][0] == "Avg. driving score"
    assert (out / "plots" / "scores.png").exists()
    assert (out / "traces" / "dev-town02-grid.json").exists()
    # drawn from the map the world service sent
    assert (out / "plots" / "dev-town01-broken-down.png").stat().st_size > 10_000
    assert "GLOBAL" in result.stdout
