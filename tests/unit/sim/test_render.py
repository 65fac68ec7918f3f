"""``lead sim render --route FILE:ID --at T``: the dynamic scene at a sim time."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml
from PIL import Image

from schemas.route import RouteSpec, ScenarioSpec, ScenarioType, TrafficSpec
from services.sim.main import main
from services.sim.render import snapshot_at

SPEC = RouteSpec(
    id="render-me",
    town="town01",
    path=["w", "s"],
    start_frac=0.05,
    end_frac=0.6,
    traffic=TrafficSpec(vehicles=4, pedestrians=0, parked=0),
    scenarios=[ScenarioSpec(type=ScenarioType.BROKEN_DOWN_VEHICLE, trigger_m=20.0)],
)


def test_the_scene_at_a_time_is_the_world_driven_there_by_the_expert() -> None:
    snap = snapshot_at(SPEC, 6.0, seed=1)
    assert abs(snap.world.t - 6.0) < 0.06
    assert snap.world.progress_m > 20.0
    assert any("triggered" in e for e in snap.events)
    assert snap.expert.debug.reason  # its reason on that tick
    assert len(snap.expert.planned_path()) > 10


def test_render_at_draws_actors_path_and_reason(tmp_path: Path) -> None:
    routes = tmp_path / "routes.yaml"
    routes.write_text(
        yaml.safe_dump(
            {"version": 1, "routes": [SPEC.model_dump(mode="json", exclude_none=True)]}
        )
    )
    out = tmp_path / "scene.png"
    rc = main(
        ["render", "--route", f"{routes}:render-me", "--at", "8", "--out", str(out)]
    )
    assert rc == 0
    image = np.asarray(Image.open(out).convert("RGB"))
    assert image.shape[0] > 500 and image.shape[1] > 500
    ego = np.all(image == (20, 220, 120), axis=-1)
    static = np.all(image == (70, 130, 230), axis=-1)  # the broken-down car
    assert ego.sum() > 50 and static.sum() > 50
    # a time without a route is refused with a clear message
    assert main(["render", "--town", "town01", "--at", "3", "--out", str(out)]) != 0
