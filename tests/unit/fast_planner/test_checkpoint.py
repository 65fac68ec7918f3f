"""Checkpoints: saved weights load into the same outputs; every kind of
broken checkpoint is refused with the file and the problem named."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from services.fast_planner.checkpoint import (
    CheckpointError,
    config_path,
    load_checkpoint,
    save_checkpoint,
)
from services.fast_planner.config import ModelConfig
from services.fast_planner.model import PlannerNet
from tests.unit.fast_planner.conftest import random_inputs


@pytest.fixture
def saved(tmp_path: Path, tiny: ModelConfig) -> tuple[Path, PlannerNet]:
    torch.manual_seed(0)
    net = PlannerNet(tiny).eval()
    path = tmp_path / "ck" / "planner.pt"
    save_checkpoint(path, net)
    return path, net


def test_a_saved_checkpoint_loads_and_answers_the_same_twice(saved) -> None:
    path, net = saved
    assert config_path(path).exists()
    loaded, model_id = load_checkpoint(path)
    assert model_id.startswith("planner-") and not loaded.training
    x = random_inputs(2)
    with torch.inference_mode():
        a, b, ref = loaded(*x), loaded(*x), net(*x)
    torch.testing.assert_close(a.waypoints, b.waypoints, rtol=0, atol=0)
    torch.testing.assert_close(a.object_map, ref.object_map)
    assert load_checkpoint(path)[1] == model_id


def test_missing_files_are_named(saved) -> None:
    path, _ = saved
    with pytest.raises(CheckpointError, match=r"nope\.pt: checkpoint missing"):
        load_checkpoint(path.with_name("nope.pt"))
    config_path(path).unlink()
    with pytest.raises(CheckpointError, match=r"planner\.json: config missing"):
        load_checkpoint(path)


def test_a_corrupt_weights_file_is_named(saved) -> None:
    path, _ = saved
    path.write_bytes(path.read_bytes()[:200])
    with pytest.raises(
        CheckpointError, match=r"planner\.pt: not a readable checkpoint"
    ):
        load_checkpoint(path)
    torch.save({"hello": 1}, path)
    with pytest.raises(CheckpointError, match="not a lead-planner checkpoint"):
        load_checkpoint(path)


def test_a_config_that_does_not_match_the_weights_is_refused(saved) -> None:
    path, _ = saved
    cfg = json.loads(config_path(path).read_text())
    cfg["d_model"] = 32
    config_path(path).write_text(json.dumps(cfg))
    with pytest.raises(
        CheckpointError, match=r"another config than planner\.json \(d_model\)"
    ):
        load_checkpoint(path)
    cfg["d_model"] = "wide"
    config_path(path).write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match=r"planner\.json: d_model"):
        load_checkpoint(path)
    config_path(path).write_text("{")
    with pytest.raises(CheckpointError, match=r"planner\.json: not valid JSON"):
        load_checkpoint(path)


def test_weights_that_do_not_fit_the_network_are_refused(saved) -> None:
    path, _ = saved
    blob = torch.load(path, weights_only=True)
    blob["state_dict"]["wp_head.weight"] = torch.zeros(3, 3)
    torch.save(blob, path)
    with pytest.raises(CheckpointError, match="weights do not fit the network"):
        load_checkpoint(path)
