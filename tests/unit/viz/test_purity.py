"""The conversions and the bridge load without a transport or the world."""

from __future__ import annotations

import pytest

from tests.unit.driving.test_purity import (
    test_module_imports_no_world_no_transport as check_imports,
)


@pytest.mark.parametrize(
    "module",
    [
        "services.viz.scene",
        "services.viz.clock",
        "services.viz.bridge",
        "services.viz.recorder",
        "services.viz.viewer",
        "services.viz.layout",
    ],
)
def test_viz_module_imports_no_transport_and_no_world(module: str) -> None:
    check_imports(module)
