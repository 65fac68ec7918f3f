"""``lead train`` on a tiny dataset: checkpoint, config and metrics written,
resumable by epoch, seeded, open-loop metrics that measure what they say."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from services.common.errors import ConfigError
from services.fast_planner.checkpoint import load_checkpoint
from services.fast_planner.config import ModelConfig, TrainConfig
from services.fast_planner.train import (
    focus_frames,
    main,
    train,
)
from services.fast_planner.training import open_loop_metrics, recall_at_precision
from tests.unit.fast_planner.conftest import write_dataset


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("ds")
    write_dataset(root, {0: ("train", 12), 1: ("val", 6), 2: ("train", 4)})
    return root


def cfg(tiny: ModelConfig, **kw) -> TrainConfig:
    return TrainConfig(model=tiny, batch_size=4, warmup_steps=2, threads=1, **kw)


def test_training_writes_a_loadable_checkpoint_and_resumes(
    data: Path, tmp_path: Path, tiny: ModelConfig
) -> None:
    out = tmp_path / "ck" / "planner.pt"
    # a run cut short by its time limit after epoch 1 ...
    report = train(data, out, cfg(tiny, epochs=2, max_minutes=1e-6))
    assert report["epochs"] == 1 and report["stopped_early"]
    assert report["data"]["frames_train"] == 16
    _, model_id = load_checkpoint(out)
    assert model_id == report["model_id"]
    metrics = json.loads((out.parent / "metrics.json").read_text())
    for key in ("ade_m", "fde_2s_m", "object_recall_20m", "red_light_recall"):
        assert key in metrics["metrics"]
    first = metrics["history"][0]
    # ... resumes after epoch 1 when run again
    report2 = train(data, out, cfg(tiny, epochs=2))
    assert not report2["stopped_early"]
    assert [h["epoch"] for h in report2["history"]] == [1, 2]
    assert report2["history"][0] == first
    # a different run refuses the old state
    with pytest.raises(ConfigError, match="other settings"):
        train(data, out, cfg(tiny, epochs=2, lr=0.01))


def test_the_same_seed_gives_the_same_weights(
    data: Path, tmp_path: Path, tiny: ModelConfig
) -> None:
    a = train(data, tmp_path / "a" / "p.pt", cfg(tiny, epochs=1))
    b = train(data, tmp_path / "b" / "p.pt", cfg(tiny, epochs=1))
    assert a["model_id"].split("-")[1] == b["model_id"].split("-")[1]


def test_the_recovery_ablation_leaves_recovery_frames_out(
    data: Path, tmp_path: Path, tiny: ModelConfig
) -> None:
    report = train(data, tmp_path / "p.pt", cfg(tiny, epochs=1, drop_recovery=True))
    # routes of 12 and 4 training frames, every 4th a recovery frame
    assert report["frames_used"] == {"train": 12, "val": 6}


def test_signal_focus_keeps_signal_approaches_and_as_many_others() -> None:
    line = np.array([np.nan, 5.0, 12.0, np.nan, 30.0, np.nan, np.nan, np.nan, 8.0])
    state = np.array([3, 3, 0, 1, 2, 0, 0, 0, 1], np.uint8)
    arrays = {"stop_line_m": line, "signal_state": state}
    idx = focus_frames(arrays, TrainConfig(signal_focus=True))
    assert idx is not None
    near = {1, 4, 8}  # a stop line within range and a signal governing it
    assert near <= set(idx.tolist()) and len(idx) == 6
    assert np.all(np.diff(idx) > 0)
    again = focus_frames(arrays, TrainConfig(signal_focus=True))
    assert np.array_equal(idx, again)
    assert focus_frames(arrays, TrainConfig()) is None


def test_start_focus_keeps_the_slow_frames_and_as_many_others() -> None:
    speed = np.array([0.0, 9.0, 8.0, 0.2, 7.0, 6.0, 1.0, 12.0], np.float32)
    idx = focus_frames({"speed_mps": speed}, TrainConfig(start_focus_mps=1.5))
    assert idx is not None
    assert {0, 3, 6} <= set(idx.tolist()) and len(idx) == 6


def test_focus_options_combine_into_one_pick() -> None:
    speed = np.array([0.0, 9.0, 8.0, 7.0, 7.0, 6.0, 5.0, 12.0, 9.0, 8.0], np.float32)
    recovery = np.array([0, 1, 1, 0, 0, 0, 0, 0, 0, 0], np.uint8)
    arrays = {"speed_mps": speed, "recovery": recovery}
    only = focus_frames(arrays, TrainConfig(recovery_focus=True))
    assert only is not None and {1, 2} <= set(only.tolist()) and len(only) == 4
    both = TrainConfig(recovery_focus=True, start_focus_mps=1.0)
    idx = focus_frames(arrays, both)
    # the slow frame and the two recovery frames, and three others
    assert idx is not None and {0, 1, 2} <= set(idx.tolist()) and len(idx) == 6


def test_a_fine_tune_starts_from_the_given_weights(
    data: Path, tmp_path: Path, tiny: ModelConfig
) -> None:
    base = tmp_path / "base" / "p.pt"
    train(data, base, cfg(tiny, epochs=1))
    # a step too small to move the weights: they are the base run's
    train(
        data,
        tmp_path / "ft" / "p.pt",
        cfg(tiny, epochs=1, lr=1e-12, init_checkpoint=base),
    )
    base_net, _ = load_checkpoint(base)
    tuned = dict(load_checkpoint(tmp_path / "ft" / "p.pt")[0].named_parameters())
    for name, value in base_net.named_parameters():
        assert torch.allclose(value, tuned[name], atol=1e-6), name
    # routes of 12 and 4 training frames; every 3rd frame nears a signal
    focus = train(data, tmp_path / "f" / "p.pt", cfg(tiny, epochs=1, signal_focus=True))
    assert focus["frames_used"]["train"] == 12
    other = tiny.model_copy(update={"d_model": tiny.d_model * 2})
    with pytest.raises(ConfigError, match="init_checkpoint"):
        train(data, tmp_path / "x" / "p.pt", cfg(other, epochs=1, init_checkpoint=base))
    with pytest.raises(ConfigError, match="checkpoint missing"):
        train(
            data,
            tmp_path / "y" / "p.pt",
            cfg(tiny, epochs=1, init_checkpoint=tmp_path / "none.pt"),
        )


def test_cli_reads_settings_and_names_bad_data(
    data: Path, tmp_path: Path, tiny: ModelConfig, capsys
) -> None:
    settings = tmp_path / "train.yaml"
    settings.write_text(
        yaml.safe_dump(cfg(tiny, epochs=1).model_dump(mode="json", exclude={"threads"}))
    )
    out = tmp_path / "cli" / "planner.pt"
    assert (
        main(
            [
                "--data",
                str(data),
                "--out",
                str(out),
                "--settings",
                str(settings),
                "--threads",
                "1",
            ]
        )
        == 0
    )
    printed = capsys.readouterr().out
    assert "waypoint FDE at 2 s [m]" in printed and "red-light recall" in printed
    assert out.exists() and out.with_suffix(".json").exists()
    assert main(["--data", str(tmp_path / "none"), "--out", str(out)]) == 2
    assert "manifest.json: cannot read" in capsys.readouterr().err


def test_open_loop_metrics_count_what_they_claim() -> None:
    truth_wp = np.zeros((2, 6, 2), np.float32)
    pred_wp = truth_wp.copy()
    pred_wp[:, :, 0] = 1.0  # 1 m off everywhere
    pred_wp[0, 3, 0] = 3.0  # 3 m off at 2 s in one frame
    objects_true = [
        np.array(
            [
                [5.0, 0, 0, 0, 4, 2, 1, 9],
                [15.0, 2, 0, 0, 4, 2, 1, 9],
                [30.0, 0, 0, 0, 4, 2, 1, 9],
            ],
            np.float32,
        ),
        np.zeros((0, 8), np.float32),
    ]
    objects_pred = [
        np.array(
            [[5.5, 0.5, 0, 0, 4, 2, 0.9, 1], [40.0, 0, 0, 0, 4, 2, 0.9, 1]], np.float32
        ),
        np.array([[3.0, 3.0, 0, 0, 4, 2, 0.9, 1]], np.float32),
    ]
    probs = np.array([[0.9, 0.1, 0.6], [0.2, 0.7, 0.4]])
    flags = np.array([[1, 0, 1], [1, 1, 0]], np.float32)
    m = open_loop_metrics(
        pred_wp,
        truth_wp,
        0.5,
        objects_pred,
        objects_true,
        probs,
        flags,
        np.array([10.0, np.nan]),
        np.array([12.0, 5.0]),
    )
    assert m["ade_m"] == pytest.approx((11 * 1.0 + 3.0) / 12)
    assert m["fde_m"] == pytest.approx(1.0)
    assert m["fde_2s_m"] == pytest.approx(2.0)
    # in range: 2 labelled (5 m, 15 m), 1 recalled; 2 detections in range, 1 right
    assert m["object_recall_20m"] == pytest.approx(0.5)
    assert m["object_precision_20m"] == pytest.approx(0.5)
    assert m["red_light_recall"] == pytest.approx(0.5)
    assert m["red_light_precision"] == pytest.approx(1.0)
    assert m["stop_sign_recall"] == pytest.approx(1.0)
    assert m["stop_line_mae_m"] == pytest.approx(2.0)
    assert m["stop_line_presence_acc"] == pytest.approx(0.5)
    assert torch.get_num_threads() == 1


def test_class_metrics_count_props_taken_for_walkers() -> None:
    wp = np.zeros((1, 6, 2), np.float32)
    # truth: a car, a prop, another prop (x, y, yaw, v, l, w, kind, hits)
    truth = np.array(
        [
            [6.0, 0, 0, 0, 4, 2, 1, 9],
            [10.0, 1, 0, 0, 0.5, 0.5, 4, 3],
            [12.0, -3, 0, 0, 0.5, 0.5, 4, 3],
        ],
        np.float32,
    )
    # detections: the car as a car, one prop as a pedestrian, one as static
    pred = np.array(
        [
            [6.2, 0, 0, 0, 4, 2, 0.9, 1],
            [10.1, 1, 0, 0, 0.6, 0.6, 0.8, 2],
            [12.0, -3.2, 0, 0, 0.5, 0.5, 0.7, 4],
        ],
        np.float32,
    )
    m = open_loop_metrics(
        wp,
        wp,
        0.5,
        [pred],
        [truth],
        np.zeros((1, 3)),
        np.zeros((1, 3), np.float32),
        np.array([np.nan]),
        np.array([np.nan]),
    )
    assert m["object_recall_20m"] == pytest.approx(1.0)
    assert m["object_class_accuracy_20m"] == pytest.approx(2 / 3)
    assert m["static_class_accuracy_20m"] == pytest.approx(0.5)
    assert m["static_as_walker_20m"] == 1.0
    assert m["static_recalled_20m"] == 2.0


def test_setoff_metrics_count_plans_that_stand_where_the_expert_goes() -> None:
    # three standing frames: the expert sets off in two, stays in one
    truth = np.zeros((4, 6, 2), np.float32)
    truth[0, :, 0] = truth[1, :, 0] = np.arange(1, 7) * 0.6  # 1.2 m/s
    pred = np.zeros_like(truth)
    pred[0, :, 0] = np.arange(1, 7) * 0.3  # goes at 0.6 m/s: moves
    pred[2, :, 0] = np.arange(1, 7) * 0.25  # the expert stays: a false start
    pred[3, :, 0] = np.arange(1, 7) * 2.0  # not standing: not counted
    truth[3] = pred[3]
    none = [np.zeros((0, 8), np.float32)] * 4
    m = open_loop_metrics(
        pred,
        truth,
        0.5,
        none,
        none,
        np.zeros((4, 3)),
        np.zeros((4, 3), np.float32),
        np.full(4, np.nan),
        np.full(4, np.nan),
        np.array([0.0, 0.1, 0.0, 4.0]),
    )
    assert m["setoff_frames"] == 2.0
    assert m["setoff_recall"] == pytest.approx(0.5)
    assert m["false_start_rate"] == pytest.approx(1.0)


def test_recall_at_precision_walks_the_whole_curve() -> None:
    """The best threshold can lie anywhere, below any fixed grid: here every
    red light is found at precision 20/21 only when the threshold drops to
    0.02; ties are kept or dropped together."""
    scores = np.array([0.9] * 18 + [0.02] * 2 + [0.9] + [0.01] * 50)
    truth = np.array([True] * 20 + [False] * 51)
    assert recall_at_precision(scores, truth, 0.9) == pytest.approx(1.0)
    assert recall_at_precision(scores, truth, 0.96) == pytest.approx(0.0)
    tied = np.array([0.5] * 11)
    assert recall_at_precision(tied, np.array([True] * 9 + [False] * 2), 0.9) == 0.0
    assert recall_at_precision(tied, np.zeros(11, bool), 0.9) == 1.0


def test_a_red_light_head_is_trained_alone_on_a_frozen_network(
    data: Path, tmp_path: Path, tiny: ModelConfig
) -> None:
    """``train_only=red_light_head`` adds a head to a trained network and
    trains only it: every other weight, and so every other output, stays the
    base checkpoint's; the red-light logit is the new head's."""
    base = tmp_path / "base" / "p.pt"
    train(data, base, cfg(tiny, epochs=1))
    headed = tiny.model_copy(update={"red_light_head": 8})
    out = tmp_path / "head" / "p.pt"
    report = train(
        data,
        out,
        cfg(headed, epochs=5, init_checkpoint=base, train_only="red_light_head"),
    )
    assert [h["epoch"] for h in report["history"]] == [1, 2, 3, 4, 5]
    losses = [h["loss_red_light"] for h in report["history"]]
    assert losses[-1] < losses[0]
    assert "val_red_light_recall_at_p90" in report["history"][-1]
    assert "red_light_recall_at_p90" in report["metrics"]
    base_net, _ = load_checkpoint(base)
    net, _ = load_checkpoint(out)
    assert net.cfg.red_light_head == 8
    tuned = dict(net.named_parameters())
    for name, value in base_net.named_parameters():
        assert torch.equal(value, tuned[name]), name
    assert any(name.startswith("red_head.") for name in tuned)
    # the same outputs but the red-light logit, which is the head's
    g = torch.Generator().manual_seed(3)
    bev = torch.randint(0, 255, (2, 3, tiny.bev_px, tiny.bev_px), generator=g)
    cams = torch.rand(2, 3, 4, tiny.camera_px, generator=g) * 255
    args = (
        bev,
        cams,
        torch.tensor([3.0, 0.0]),
        torch.zeros(2, 2),
        torch.tensor([4, 4]),
    )
    base_net.eval()
    net.eval()
    with torch.no_grad():
        a, b = base_net(*args), net(*args)
    assert torch.allclose(a.waypoints, b.waypoints)
    assert torch.allclose(a.state[:, 1:], b.state[:, 1:])
    assert torch.allclose(a.object_map, b.object_map)
    assert not torch.allclose(a.state[:, 0], b.state[:, 0])
    # the tokens are kept: a second run skips computing them, same result
    again = train(
        data,
        tmp_path / "head" / "p.pt",
        cfg(headed, epochs=5, init_checkpoint=base, train_only="red_light_head"),
    )

    def untimed(history: list[dict]) -> list[dict]:
        return [{k: v for k, v in h.items() if k != "seconds"} for h in history]

    assert untimed(again["history"]) == untimed(report["history"])
    with pytest.raises(ConfigError, match="red_light_head"):
        train(
            data,
            tmp_path / "nohead" / "p.pt",
            cfg(tiny, epochs=1, init_checkpoint=base, train_only="red_light_head"),
        )
