"""``lead train --data DIR --out CKPT``: train the planner network on CPU.

Reads only the dataset files (``lead collect``). Trains on the ``train``
split and validates on the held-out ``val`` split (procedural towns and
named-town routes never seen in training, other world seeds). Seeded:
the same data, settings and thread count give the same weights. After
every epoch the whole training state goes to ``CKPT`` with suffix
``.state.pt``, so running the same command again resumes where it
stopped. At the end it writes ``CKPT`` (weights), its ``.json`` config
and ``metrics.json`` beside it, and prints the open-loop metrics.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

from services.common.cli import add_logging_arguments, add_settings_arguments
from services.common.config import load_config
from services.common.errors import ConfigError
from services.common.log import configure_logging, get_logger
from services.fast_planner.checkpoint import (
    CheckpointError,
    load_checkpoint,
    save_checkpoint,
)
from services.fast_planner.config import TrainConfig
from services.fast_planner.dataset import (
    DatasetError,
    concat_frames,
    load_frames,
    read_manifest,
)
from services.fast_planner.model import PlannerNet
from services.fast_planner.progress import Progress
from services.fast_planner.training import (
    Tensors,
    evaluate,
    losses,
    recall_at_precision,
)

__all__ = ["main", "train"]

_log = get_logger("train")

METRIC_LINES = (
    ("ade_m", "waypoint ADE [m]"),
    ("fde_m", "waypoint FDE [m]"),
    ("fde_2s_m", "waypoint FDE at 2 s [m]"),
    ("object_recall_20m", "object recall within 20 m"),
    ("object_precision_20m", "object precision within 20 m"),
    ("object_class_accuracy_20m", "class accuracy of matched objects"),
    ("static_class_accuracy_20m", "props (static objects) classed static"),
    ("red_light_recall", "red-light recall"),
    ("red_light_precision", "red-light precision"),
    ("red_light_recall_at_p90", "red-light recall at precision >= 0.9"),
    ("stop_sign_recall", "stop-sign recall"),
    ("stop_sign_precision", "stop-sign precision"),
    ("junction_recall", "junction recall"),
    ("junction_precision", "junction precision"),
    ("stop_line_mae_m", "stop-line distance MAE [m]"),
    ("setoff_recall", "standing, the expert sets off: the plan too"),
    ("false_start_rate", "standing, the expert stays: the plan moves"),
)


def _settings(cfg: TrainConfig) -> dict:
    """The settings that define a run (what it is resumed and reported by):
    all but the time limit and the thread count."""
    return cfg.model_dump(mode="json", exclude={"max_minutes", "threads"})


def _state_path(out: Path) -> Path:
    return out.with_suffix(".state.pt")


def _lr(step: int, total: int, cfg: TrainConfig) -> float:
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    t = (step - cfg.warmup_steps) / max(total - cfg.warmup_steps, 1)
    return cfg.lr * 0.5 * (1.0 + math.cos(math.pi * min(t, 1.0)))


def _check_data(directory: Path, cfg: TrainConfig) -> dict:
    manifest = read_manifest(directory)
    m = cfg.model
    if manifest.waypoints < m.waypoints:
        raise ConfigError(
            f"{directory}: frames hold {manifest.waypoints} waypoints, the model wants "
            f"{m.waypoints}"
        )
    if not math.isclose(manifest.waypoint_dt_s, m.waypoint_dt_s):
        raise ConfigError(
            f"{directory}: waypoints every {manifest.waypoint_dt_s} s, the model "
            f"wants {m.waypoint_dt_s} s"
        )
    sensor = manifest.sensor
    for key in (
        "bev_px",
        "bev_m_per_px",
        "bev_ego_row_px",
        "bev_ego_col_px",
        "camera_px",
    ):
        if key in sensor and sensor[key] != getattr(m, key):
            raise ConfigError(
                f"{directory}: sensor {key} is {sensor[key]}, the model has "
                f"{getattr(m, key)}"
            )

    def towns(split: str) -> list[str]:
        return sorted(
            {
                r.town if r.town_seed is None else f"{r.town}-{r.town_seed}"
                for r in manifest.routes
                if r.split == split and r.frames
            }
        )

    return {
        "frames_train": manifest.frames_of("train"),
        "frames_val": manifest.frames_of("val"),
        "routes": len(manifest.routes),
        "towns_train": towns("train"),
        "towns_val": towns("val"),
    }


def _load(dirs: list[Path], split: str, cfg: TrainConfig) -> Tensors:
    frames = concat_frames([load_frames(d, split) for d in dirs])
    if split == "train" and cfg.drop_recovery:
        frames = frames.subset(np.flatnonzero(frames.arrays["recovery"] == 0))
    if split == "train":
        picked = focus_frames(frames.arrays, cfg)
        if picked is not None:
            frames = frames.subset(picked)
    return Tensors(frames, cfg.model)


def focus_frames(arrays: dict[str, np.ndarray], cfg: TrainConfig) -> np.ndarray | None:
    """Indices of the frames a fine-tune trains on, sorted: those any focus
    option of ``cfg`` picks and as many others drawn with ``cfg.seed`` (all
    of them when there are fewer); None without a focus option.

    The options pick the approaches to a signalised stop line
    (``signal_focus``: red, yellow and green about half the time), the
    frames slower than ``start_focus_mps`` (the one hard choice at a
    standstill, wait or set off) and the frames after a spell
    (``recovery_focus``: the expert bringing the car back), each weighed as
    much as all the rest of the driving, which is not forgotten.
    """
    masks = []
    if cfg.signal_focus:
        masks.append(np.isfinite(arrays["stop_line_m"]) & (arrays["signal_state"] > 0))
    if cfg.start_focus_mps is not None:
        masks.append(arrays["speed_mps"] < cfg.start_focus_mps)
    if cfg.recovery_focus:
        masks.append(arrays["recovery"] > 0)
    if not masks:
        return None
    focus_mask = np.logical_or.reduce(masks)
    focus, other = np.flatnonzero(focus_mask), np.flatnonzero(~focus_mask)
    rng = np.random.default_rng([cfg.seed, 7])
    picked = rng.choice(other, size=min(len(other), len(focus)), replace=False)
    return np.sort(np.concatenate([focus, picked]))


def _initial_weights(net: PlannerNet, path: Path) -> None:
    """Start from a checkpoint of the same shape, or of the same shape but
    for a red-light head this run adds (that head starts afresh)."""
    try:
        init, _ = load_checkpoint(path)
    except CheckpointError as exc:
        raise ConfigError(f"init_checkpoint: {exc}") from exc
    adds_head = (
        init.cfg.red_light_head == 0
        and init.cfg.model_copy(update={"red_light_head": net.cfg.red_light_head})
        == net.cfg
    )
    if init.cfg != net.cfg and not adds_head:
        raise ConfigError(
            f"init_checkpoint: {path}: its model config differs from this run's"
        )
    missing, unexpected = net.load_state_dict(init.state_dict(), strict=False)
    if unexpected or any(not k.startswith("red_head.") for k in missing):
        raise ConfigError(f"init_checkpoint: {path}: its weights do not fit")


def _state_tokens(net: PlannerNet, data: Tensors) -> tuple[torch.Tensor, torch.Tensor]:
    """The decoder's state token of every frame (the input of the state
    heads, eval mode) and the red-light labels."""
    tokens: list[torch.Tensor] = []
    hook = net.state_head.register_forward_hook(
        lambda _m, inputs, _o: tokens.append(inputs[0].detach().clone())
    )
    net.eval()
    try:
        with torch.inference_mode():
            for start in range(0, len(data), 64):
                idx = np.arange(start, min(start + 64, len(data)))
                net(*data.batch(idx).inputs())
    finally:
        hook.remove()
    return torch.cat(tokens), (data.flags[:, 0] > 0.5).float()


def _train_red_light_head(
    net: PlannerNet, train_set: Tensors, val_set: Tensors, out: Path, cfg: TrainConfig
) -> list[dict]:
    """``train_only=red_light_head``: the network frozen, its state token
    computed once per frame (kept beside ``out``, so a rerun skips that), the
    red-light head trained on the tokens for ``cfg.epochs`` passes."""
    head = net.red_head
    if head is None:
        raise ConfigError("train_only=red_light_head needs model.red_light_head > 0")
    cache = out.with_suffix(".tokens.pt")
    if cache.exists():
        x_tr, y_tr, x_va, y_va = torch.load(cache, weights_only=True)
        if len(x_tr) != len(train_set) or len(x_va) != len(val_set):
            raise ConfigError(f"{cache}: made from other data; delete it")
    else:
        x_tr, y_tr = _state_tokens(net, train_set)
        x_va, y_va = _state_tokens(net, val_set)
        torch.save((x_tr, y_tr, x_va, y_va), cache)
    _log.info("state tokens", train=len(x_tr), val=len(x_va), cache=str(cache))
    gen = torch.Generator().manual_seed(cfg.seed)
    with torch.no_grad():  # a seeded start, whatever came before
        for layer in head.modules():
            if isinstance(layer, torch.nn.Linear):
                bound = 1.0 / math.sqrt(layer.in_features)
                layer.weight.uniform_(-bound, bound, generator=gen)
                layer.bias.uniform_(-bound, bound, generator=gen)
    opt = torch.optim.AdamW(
        head.parameters(), lr=cfg.head_lr, weight_decay=cfg.weight_decay
    )
    loss_fn = torch.nn.BCEWithLogitsLoss(
        pos_weight=torch.tensor(cfg.red_light_pos_weight)
    )
    history: list[dict] = []
    for epoch in range(cfg.epochs):
        t_epoch = time.monotonic()
        order = torch.randperm(len(x_tr), generator=gen)
        total = 0.0
        for start in range(0, len(order), cfg.head_batch_size):
            i = order[start : start + cfg.head_batch_size]
            loss = loss_fn(head(x_tr[i])[:, 0], y_tr[i])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(i)
        with torch.no_grad():
            p_val = torch.sigmoid(head(x_va)[:, 0]).numpy()
        record = {
            "epoch": epoch + 1,
            "seconds": round(time.monotonic() - t_epoch, 2),
            "loss_red_light": round(total / len(order), 4),
            "val_red_light_recall_at_p90": round(
                recall_at_precision(p_val, y_va.numpy() > 0.5, 0.9), 4
            ),
        }
        history.append(record)
        _log.info("epoch done", **record)
    return history


def train(
    data: Path | list[Path],
    out: Path,
    cfg: TrainConfig,
    progress: Progress | None = None,
) -> dict:
    """Train (or resume), write the checkpoint and metrics; returns the metrics."""
    threads = cfg.threads
    torch.set_num_threads(threads)
    dirs = [Path(data)] if isinstance(data, str | Path) else [Path(d) for d in data]
    parts = [_check_data(d, cfg) for d in dirs]
    info = {
        "dirs": [str(d) for d in dirs],
        **{
            k: sum(p[k] for p in parts)
            for k in ("frames_train", "frames_val", "routes")
        },
        **{
            k: sorted({t for p in parts for t in p[k]})
            for k in ("towns_train", "towns_val")
        },
    }
    if info["frames_train"] == 0 or info["frames_val"] == 0:
        raise ConfigError(
            f"{', '.join(info['dirs'])}: needs frames in both splits (train "
            f"{info['frames_train']}, val {info['frames_val']})"
        )
    started = time.monotonic()
    train_set = _load(dirs, "train", cfg)
    val_set = _load(dirs, "val", cfg)
    _log.info(
        "data loaded",
        train=len(train_set),
        val=len(val_set),
        seconds=round(time.monotonic() - started, 1),
    )
    torch.manual_seed(cfg.seed)
    net = PlannerNet(cfg.model)
    if cfg.init_checkpoint is not None:
        _initial_weights(net, cfg.init_checkpoint)
    out.parent.mkdir(parents=True, exist_ok=True)
    if cfg.train_only:
        started = time.monotonic()
        history = _train_red_light_head(net, train_set, val_set, out, cfg)
        spent = time.monotonic() - started
        return _finish(
            net, val_set, out, info, history, spent, False, cfg, len(train_set)
        )
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    steps_per_epoch = len(train_set) // cfg.batch_size
    if steps_per_epoch == 0:
        raise ConfigError("fewer training frames than one batch")
    total_steps = steps_per_epoch * cfg.epochs
    history: list[dict] = []
    epoch0 = 0
    spent_s = 0.0
    state_file = _state_path(out)
    config_json = _settings(cfg)
    if state_file.exists():
        state = torch.load(state_file, map_location="cpu", weights_only=False)
        if state.get("config") != config_json or state.get("data") != info:
            raise ConfigError(
                f"{state_file}: a run with other settings or data; delete it to "
                "start afresh"
            )
        net.load_state_dict(state["net"])
        opt.load_state_dict(state["opt"])
        torch.set_rng_state(state["torch_rng"])
        epoch0, history, spent_s = state["epoch"], state["history"], state["spent_s"]
        _log.info("resumed", state=str(state_file), epoch=epoch0)
    val_rng = np.random.default_rng(cfg.seed + 1)
    quick_val = np.sort(
        val_rng.choice(len(val_set), size=min(len(val_set), 2000), replace=False)
    )
    run_start = time.monotonic()
    if progress is not None:
        progress.start(epoch0 * steps_per_epoch, total_steps)
    stopped_early = False
    for epoch in range(epoch0, cfg.epochs):
        net.train()
        order = np.random.default_rng([cfg.seed, epoch]).permutation(len(train_set))
        sums: dict[str, float] = {}
        t_epoch = time.monotonic()
        for k in range(steps_per_epoch):
            step = epoch * steps_per_epoch + k
            for group in opt.param_groups:
                group["lr"] = _lr(step, total_steps, cfg)
            batch = train_set.batch(
                order[k * cfg.batch_size : (k + 1) * cfg.batch_size]
            )
            parts = losses(net(*batch.inputs()), batch, cfg)
            opt.zero_grad(set_to_none=True)
            parts["total"].backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), 5.0)
            opt.step()
            for name, value in parts.items():
                sums[name] = sums.get(name, 0.0) + float(value.detach())
            if progress is not None:
                progress.frame()
        epoch_s = time.monotonic() - t_epoch
        val = evaluate(net, val_set, quick_val)
        record = {
            "epoch": epoch + 1,
            "seconds": round(epoch_s, 1),
            **{f"loss_{k}": round(v / steps_per_epoch, 4) for k, v in sums.items()},
            **{
                f"val_{k}": round(v, 4)
                for k, v in val.items()
                if k in dict(METRIC_LINES)
            },
        }
        history.append(record)
        _log.info("epoch done", **record)
        spent_s += time.monotonic() - t_epoch
        torch.save(
            {
                "config": config_json,
                "data": info,
                "epoch": epoch + 1,
                "net": net.state_dict(),
                "opt": opt.state_dict(),
                "torch_rng": torch.get_rng_state(),
                "history": history,
                "spent_s": spent_s,
            },
            state_file.with_suffix(".tmp"),
        )
        os.replace(state_file.with_suffix(".tmp"), state_file)
        if (
            cfg.max_minutes is not None
            and (time.monotonic() - run_start) / 60 > cfg.max_minutes
        ):
            stopped_early = epoch + 1 < cfg.epochs
            break
    if progress is not None:
        progress.finish()
    return _finish(
        net, val_set, out, info, history, spent_s, stopped_early, cfg, len(train_set)
    )


def _finish(
    net: PlannerNet,
    val_set: Tensors,
    out: Path,
    info: dict,
    history: list[dict],
    spent_s: float,
    stopped_early: bool,
    cfg: TrainConfig,
    frames_train: int,
) -> dict:
    """Validate on the whole held-out split, write the checkpoint and
    ``metrics.json``; returns the report."""
    metrics = evaluate(net, val_set)
    rec = np.flatnonzero(val_set.recovery)
    if len(rec):
        on_rec = evaluate(net, val_set, rec)
        metrics.update(
            {f"recovery_{k}": on_rec[k] for k in ("ade_m", "fde_m", "fde_2s_m")}
        )
        metrics["recovery_frames"] = float(len(rec))
    report = {
        "metrics": {k: round(float(v), 4) for k, v in metrics.items()},
        "data": {k: v for k, v in info.items() if not k.startswith("towns")}
        | {"towns_val": info["towns_val"]},
        "frames_used": {"train": frames_train, "val": len(val_set)},
        "train_seconds": round(spent_s, 1),
        "epochs": len(history),
        "stopped_early": stopped_early,
        "threads": cfg.threads,
        "machine": f"{platform.machine()}, {os.cpu_count()} cpu",
        "load_average": [round(x, 2) for x in os.getloadavg()],
        "history": history,
        "settings": _settings(cfg),
    }
    model_id = save_checkpoint(out, net, extra={"metrics": report["metrics"]})
    report["model_id"] = model_id
    (out.parent / "metrics.json").write_text(json.dumps(report, indent=1) + "\n")
    return report


def format_metrics(metrics: dict[str, float]) -> str:
    """The open-loop metrics as an aligned table."""
    width = max(len(label) for _, label in METRIC_LINES)
    lines = [
        f"{label:<{width}}  {metrics[key]:.3f}"
        for key, label in METRIC_LINES
        if key in metrics
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="lead train", description=__doc__)
    parser.add_argument(
        "--data",
        type=Path,
        nargs="+",
        required=True,
        help="dataset directories (lead collect --out)",
    )
    parser.add_argument(
        "--out", type=Path, required=True, help="checkpoint (.pt) to write"
    )
    parser.add_argument("--epochs", type=int)
    parser.add_argument("--seed", type=int)
    parser.add_argument("--threads", type=int)
    parser.add_argument("--max-minutes", type=float)
    add_settings_arguments(parser)
    add_logging_arguments(parser)
    args = parser.parse_args(argv)
    configure_logging("train", json=args.log_json, level=args.log_level)
    overrides = list(args.overrides)
    for name in ("epochs", "seed", "threads", "max_minutes"):
        value = getattr(args, name)
        if value is not None:
            overrides.append(f"{name}={value}")
    if args.out.suffix != ".pt":
        print("lead train: --out must name a .pt file", file=sys.stderr)
        return 2
    try:
        cfg = load_config(TrainConfig, args.settings, overrides)
        report = train(
            args.data, args.out, cfg, Progress("train", sys.stderr, unit="steps")
        )
    except (ConfigError, DatasetError) as exc:
        print(f"lead train: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("lead train: interrupted; run again to resume", file=sys.stderr)
        return 130
    print(
        f"{args.out} ({report['model_id']}): {report['epochs']} epochs in "
        f"{report['train_seconds'] / 60:.1f} min on {report['threads']} threads"
    )
    print(format_metrics(report["metrics"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
