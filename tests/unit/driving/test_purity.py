"""The driving package and the map codec load without the world."""

from __future__ import annotations

import subprocess
import sys

import pytest

# msgpack comes with schemas (its codec); the rules themselves never use it
FORBIDDEN = ("pymunk", "PIL", "services.sim.world.world", "zenoh")


@pytest.mark.parametrize(
    "module",
    [
        "services.driving.road",
        "services.driving.map_codec",
        "services.driving.kinematics",
        "services.driving.corridor",
        "services.driving.control",
        "services.driving.route",
        "services.driving.lane_table",
        "services.driving.right_of_way",
        "services.driving.geometry",
    ],
)
def test_module_imports_no_world_no_transport(module: str) -> None:
    code = (
        f"import sys, {module}\n"
        f"bad = [m for m in {FORBIDDEN!r} if m in sys.modules]\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    )
    assert out.stdout.strip() == "", f"{module} loads {out.stdout.strip()}"
