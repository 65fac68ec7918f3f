"""The checkpoint that ships in the repository: small, complete (config and
metrics beside it) and what ``lead planner`` loads by default."""

from __future__ import annotations

import json

import numpy as np

from services.eval.bench import sample_sensor_frame
from services.fast_planner.checkpoint import config_path, load_checkpoint
from services.fast_planner.config import DEFAULT_CHECKPOINT, ModelConfig, PlannerConfig
from services.fast_planner.inference import Planner

MAX_BYTES = 20 * 1024 * 1024


def test_the_shipped_checkpoint_is_small_and_its_metrics_are_its_own() -> None:
    assert DEFAULT_CHECKPOINT.stat().st_size <= MAX_BYTES
    assert config_path(DEFAULT_CHECKPOINT).is_file()
    net, model_id = load_checkpoint(DEFAULT_CHECKPOINT)
    report = json.loads((DEFAULT_CHECKPOINT.parent / "metrics.json").read_text())
    assert report["model_id"] == model_id
    assert ModelConfig.model_validate(report["settings"]["model"]) == net.cfg


def test_the_default_planner_drives_from_the_shipped_checkpoint() -> None:
    planner = Planner(PlannerConfig(threads=1))
    frame = sample_sensor_frame(tick=3, sim_time_s=0.15)
    a, b = planner.plan(frame), planner.plan(frame)
    assert a.model_id == load_checkpoint(DEFAULT_CHECKPOINT)[1]
    assert np.isfinite(a.waypoints_m).all() and a.waypoints_m.shape == (6, 2)
    np.testing.assert_array_equal(a.waypoints_m, b.waypoints_m)
    assert a.red_light_prob == b.red_light_prob


def test_the_frozen_network_plans_as_the_eager_one() -> None:
    frozen = Planner(PlannerConfig(threads=1))
    eager = Planner(PlannerConfig(threads=1, freeze=False))
    assert frozen.net is not eager.net and not isinstance(eager.net, type(frozen.net))
    for tick, speed in ((3, 0.0), (4, 6.5)):
        frame = sample_sensor_frame(tick=tick, speed_mps=speed)
        a, b = frozen.plan(frame), eager.plan(frame)
        np.testing.assert_allclose(a.waypoints_m, b.waypoints_m, atol=1e-4)
        assert abs(a.red_light_prob - b.red_light_prob) < 1e-4
        assert abs(a.stop_sign_prob - b.stop_sign_prob) < 1e-4
        assert a.objects.shape == b.objects.shape
        np.testing.assert_allclose(a.objects, b.objects, atol=1e-3)
