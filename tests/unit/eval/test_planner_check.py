"""Whether a planner can start, said before anything starts: the reason
names what is missing (the code, the shipped weights, a given file)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from services.eval import planner_check
from services.eval.planner_check import (
    PLANNER_FIGURES,
    PlannerUnavailable,
    planner_missing,
)

ROOT = Path(__file__).resolve().parents[3]


@pytest.fixture
def with_code(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> Path:
    """The planner's code is here; the shipped weights would be at the path."""
    shipped = tmp_path / "checkpoints" / "planner.pt"
    monkeypatch.setattr(planner_check, "_code_present", lambda: True)
    monkeypatch.setattr(planner_check, "shipped", lambda: shipped)
    return shipped


def test_without_the_planners_code_the_reason_says_so(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.setattr(planner_check, "_code_present", lambda: False)
    weights = tmp_path / "w.pt"
    weights.write_bytes(b"weights")
    for checkpoint in (None, weights):
        reason = planner_missing(checkpoint)
        assert reason is not None and "services/fast_planner" in reason


def test_missing_shipped_weights_are_named_with_the_ways_out(with_code: Path) -> None:
    reason = planner_missing()
    assert reason is not None
    assert str(with_code) in reason
    assert "lead train" in reason and "--checkpoint" in reason
    with_code.parent.mkdir()
    with_code.write_bytes(b"weights")
    assert planner_missing() is None


def test_a_checkpoint_given_is_the_one_checked(with_code: Path, tmp_path: Path) -> None:
    mine = tmp_path / "mine.pt"
    reason = planner_missing(mine)
    assert reason is not None and str(mine) in reason
    mine.write_bytes(b"weights")
    assert planner_missing(mine) is None  # the shipped one is not needed then


def test_the_error_says_which_bench_figures_wait_for_it() -> None:
    text = str(PlannerUnavailable("no planner checkpoint at x.pt"))
    assert text.startswith("no planner checkpoint at x.pt")
    assert all(figure in text for figure in PLANNER_FIGURES)


def test_the_shell_form_prints_the_reason_and_fails_only_then(tmp_path: Path) -> None:
    missing = tmp_path / "none.pt"
    run = subprocess.run(
        [sys.executable, "-m", "services.eval.planner_check", "--checkpoint", missing],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert run.returncode == 1
    assert run.stdout.strip() == planner_missing(missing)
