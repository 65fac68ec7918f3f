"""The arbiter's logic loads no transport and no world: only its service
talks to the bus (through the Bus seam), and nothing reads the world."""

from __future__ import annotations

import subprocess
import sys

import pytest

FORBIDDEN = ("zenoh", "pymunk", "PIL", "services.sim.world.world")


@pytest.mark.parametrize(
    "module",
    [
        "services.arbiter.config",
        "services.arbiter.occupancy",
        "services.arbiter.tracking",
        "services.arbiter.safety",
        "services.arbiter.modes",
        "services.arbiter.scene",
        "services.arbiter.slow_safety",
        "services.arbiter.workers",
        "services.arbiter.service",
    ],
)
def test_module_imports_no_transport_and_no_world(module: str) -> None:
    code = (
        f"import sys, {module}\n"
        f"bad = [m for m in {FORBIDDEN!r} if m in sys.modules]\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    )
    assert out.stdout.strip() == "", f"{module} loads {out.stdout.strip()}"
