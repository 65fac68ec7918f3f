"""Whether the fast planner can run here, and if not, why, in words.

The planner service needs its code (``services/fast_planner``) and trained
weights: by default the checkpoint shipped in the repository. Commands that
start a planner (``lead eval`` and ``deploy/run_all.sh`` with ``--agent ad``
or ``lead``, the planner's figures of ``lead bench``) ask here first, so a
missing checkpoint is one clear sentence instead of a process that dies at
start. ``python -m services.eval.planner_check [--checkpoint FILE]`` prints
the reason and exits 1, or exits 0 silently (for the shell).
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
from pathlib import Path

__all__ = [
    "PLANNER_FIGURES",
    "SHIPPED_CHECKPOINT",
    "PlannerUnavailable",
    "planner_missing",
    "shipped",
]

SHIPPED_CHECKPOINT = (
    Path(__file__).resolve().parents[1] / "fast_planner" / "checkpoints" / "planner.pt"
)
"""Where the shipped weights live (``planner.json``, their config, beside
them); the planner's own config names the same file once it is here."""

PLANNER_FIGURES = ("planner_infer_ms", "fast_loop_ms", "closed_loop_rtf")
"""``lead bench`` figures that need the planner and its weights."""


class PlannerUnavailable(RuntimeError):
    """A planner figure cannot be measured: the reason, and what waits on it."""

    def __init__(self, reason: str) -> None:
        self.reason = reason
        super().__init__(
            f"{reason}; {', '.join(PLANNER_FIGURES)} are measured once it is there"
        )


def shipped() -> Path:
    """The planner's default checkpoint (its config's, when its code is here)."""
    try:
        from services.fast_planner.config import DEFAULT_CHECKPOINT
    except ImportError:
        return SHIPPED_CHECKPOINT
    return Path(DEFAULT_CHECKPOINT)


def _code_present() -> bool:
    return importlib.util.find_spec("services.fast_planner.inference") is not None


def _relative(path: Path) -> str:
    try:
        return str(path.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


def planner_missing(checkpoint: Path | None = None) -> str | None:
    """None when a planner can start with ``checkpoint`` (default: the
    shipped one); otherwise the reason, naming what is missing."""
    if not _code_present():
        return (
            "the fast planner's code (services/fast_planner: lead planner, "
            "lead train) is not in this tree"
        )
    if checkpoint is not None:
        if not Path(checkpoint).is_file():
            return f"no planner checkpoint at {_relative(Path(checkpoint))}"
        return None
    path = shipped()
    if not path.is_file():
        return (
            f"no planner checkpoint at {_relative(path)} (the shipped weights are "
            "not in this tree; lead train makes a checkpoint, --checkpoint FILE "
            "names one)"
        )
    return None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m services.eval.planner_check", description=__doc__
    )
    parser.add_argument("--checkpoint", type=Path, help="weights to check instead")
    args = parser.parse_args(argv)
    reason = planner_missing(args.checkpoint)
    if reason is None:
        return 0
    print(reason)
    return 1


if __name__ == "__main__":
    sys.exit(main())
