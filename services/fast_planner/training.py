"""Training pieces: tensors of a dataset, object-map targets, losses and the
open-loop metrics. Pure functions over arrays and tensors; ``train.py`` is
the command around them.

Object-map targets follow CenterNet: each labelled object marks the cell
that holds its centre with 1 and its neighbours with a Gaussian
(``HEAT_SIGMA_CELLS``); where two objects fall into one cell the nearer to
the cell centre keeps it. Regression targets live only at those cells.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812

from schemas.common import ActorKind
from schemas.planner import OBJECT_COLUMNS
from services.driving.control import waypoint_speed_mps
from services.fast_planner.config import ModelConfig, TrainConfig
from services.fast_planner.dataset import Frames
from services.fast_planner.labels import OBJECT_LABEL_COLUMNS
from services.fast_planner.model import (
    OBJECT_MAP_CHANNELS,
    SIGNAL_CLASSES,
    VELOCITY_SCALE_MPS,
    PlannerNet,
    PlannerOutput,
    decode_objects,
)

__all__ = [
    "MATCH_RADIUS_M",
    "METRIC_RANGE_M",
    "Batch",
    "Tensors",
    "evaluate",
    "losses",
    "object_targets",
    "open_loop_metrics",
    "recall_at_precision",
]

HEAT_SIGMA_CELLS = 0.7
MATCH_RADIUS_M = 1.5
METRIC_RANGE_M = 20.0
STANDING_MPS = 0.3
"""Below this the car stands; a plan slower than this holds it (the fast
controller's ``plan_stop_speed_mps``)."""
PLAN_SPEED_STEPS = 2
"""Waypoint steps a plan's speed is read from (the fast controller's
``plan_speed_points``)."""
SET_OFF_MPS = 0.8
"""A standing expert whose plan is this fast sets off."""
_TRUTH_KIND = OBJECT_LABEL_COLUMNS.index("kind")
_DETECTED_KIND = OBJECT_COLUMNS.index("kind")
REG_COLUMNS = 8
"""Regression targets: offset row/col, log length/width, sin/cos yaw, vx/vy."""


@dataclass
class ObjectTargets:
    heat: np.ndarray
    """(F, S, S) float16."""
    pos_index: np.ndarray
    """(F + 1,) frame f owns positives pos_*[index[f]:index[f+1]]."""
    pos_cell: np.ndarray
    """(P,) flat cell index r * S + c."""
    pos_reg: np.ndarray
    """(P, REG_COLUMNS) float32."""
    pos_class: np.ndarray
    """(P,) int64 class index (ActorKind - 1)."""


def object_targets(objects: list[np.ndarray], cfg: ModelConfig) -> ObjectTargets:
    """CenterNet-style targets of every frame's labelled objects."""
    s = cfg.object_cells
    stride, res = cfg.object_stride, cfg.bev_m_per_px
    centres = np.arange(s) + 0.5
    heat = np.zeros((len(objects), s, s), np.float16)
    index = [0]
    cells, regs, classes = [], [], []
    for f, rows in enumerate(objects):
        if len(rows):
            r = (cfg.bev_ego_row_px - rows[:, 0] / res) / stride
            c = (cfg.bev_ego_col_px - rows[:, 1] / res) / stride
            ok = (r >= 0) & (r < s) & (c >= 0) & (c < s)
            rows, r, c = rows[ok], r[ok], c[ok]
        if len(rows) == 0:
            index.append(index[-1])
            continue
        g = np.exp(
            -(
                (centres[None, :, None] - r[:, None, None]) ** 2
                + (centres[None, None, :] - c[:, None, None]) ** 2
            )
            / (2 * HEAT_SIGMA_CELLS**2)
        ).max(axis=0)
        ri, ci = np.floor(r).astype(int), np.floor(c).astype(int)
        flat = ri * s + ci
        # nearer to the cell centre first, so it wins a shared cell
        order = np.argsort(np.hypot(r - ri - 0.5, c - ci - 0.5), kind="stable")
        _, first = np.unique(flat[order], return_index=True)
        keep = order[first]
        g.reshape(-1)[flat[keep]] = 1.0
        heat[f] = g
        yaw, speed = rows[keep, 2], rows[keep, 3]
        reg = np.column_stack(
            (
                r[keep] - ri[keep],
                c[keep] - ci[keep],
                np.log(np.maximum(rows[keep, 4], 0.2)),
                np.log(np.maximum(rows[keep, 5], 0.2)),
                np.sin(yaw),
                np.cos(yaw),
                speed * np.cos(yaw) / VELOCITY_SCALE_MPS,
                speed * np.sin(yaw) / VELOCITY_SCALE_MPS,
            )
        )
        cells.append(flat[keep])
        regs.append(reg.astype(np.float32))
        classes.append(np.clip(rows[keep, 6].astype(np.int64) - 1, 0, None))
        index.append(index[-1] + len(keep))
    if cells:
        pos_cell = np.concatenate(cells)
        pos_reg = np.concatenate(regs)
        pos_class = np.concatenate(classes)
    else:
        pos_cell = np.zeros(0, np.int64)
        pos_reg = np.zeros((0, REG_COLUMNS), np.float32)
        pos_class = np.zeros(0, np.int64)
    pos_class = np.minimum(pos_class, cfg.object_classes - 1)
    return ObjectTargets(heat, np.array(index, np.int64), pos_cell, pos_reg, pos_class)


@dataclass
class Batch:
    """One batch, as tensors."""

    bev: torch.Tensor
    cameras: torch.Tensor
    speed_mps: torch.Tensor
    target_xy_m: torch.Tensor
    command: torch.Tensor
    waypoints: torch.Tensor
    flags: torch.Tensor
    """(B, 3) red light, stop sign, junction."""
    stop_line_m: torch.Tensor
    """(B,) NaN where none."""
    signal: torch.Tensor
    """(B,) int64 colour of the governing signal when its line is near (0: none)."""
    heat: torch.Tensor
    pos_batch: torch.Tensor
    pos_cell: torch.Tensor
    pos_reg: torch.Tensor
    pos_class: torch.Tensor

    def inputs(self) -> tuple[torch.Tensor, ...]:
        return (self.bev, self.cameras, self.speed_mps, self.target_xy_m, self.command)


class Tensors:
    """A dataset split held in memory as tensors, batched by index."""

    def __init__(self, frames: Frames, cfg: ModelConfig) -> None:
        a = frames.arrays
        self.n = len(frames)
        self.bev = torch.from_numpy(np.ascontiguousarray(a["bev"]))
        self.cameras = torch.from_numpy(np.ascontiguousarray(a["cameras"]))
        self.speed = torch.from_numpy(a["speed_mps"].astype(np.float32))
        self.target = torch.from_numpy(a["target_xy_m"].astype(np.float32))
        self.command = torch.from_numpy(a["command"].astype(np.int64))
        self.waypoints = torch.from_numpy(
            a["waypoints_m"][:, : cfg.waypoints].astype(np.float32)
        )
        self.flags = torch.from_numpy(
            np.column_stack((a["red_light"], a["stop_sign"], a["junction"])).astype(
                np.float32
            )
        )
        self.stop_line = torch.from_numpy(a["stop_line_m"].astype(np.float32))
        near = np.isfinite(a["stop_line_m"])
        self.signal = torch.from_numpy(
            np.where(near, a["signal_state"], 0).astype(np.int64)
        )
        self.recovery = a["recovery"].astype(bool)
        self.objects = frames.objects
        t = object_targets(frames.objects, cfg)
        self.heat = torch.from_numpy(t.heat)
        self.pos_index = t.pos_index
        self.pos_cell = t.pos_cell
        self.pos_reg = t.pos_reg
        self.pos_class = t.pos_class

    def __len__(self) -> int:
        return self.n

    def batch(self, idx: np.ndarray) -> Batch:
        ti = torch.from_numpy(np.asarray(idx, np.int64))
        lo, hi = self.pos_index[idx], self.pos_index[np.asarray(idx) + 1]
        sel = (
            np.concatenate([np.arange(a, b) for a, b in zip(lo, hi, strict=True)])
            if len(idx)
            else np.zeros(0, np.int64)
        ).astype(np.int64)
        pos_batch = np.repeat(np.arange(len(idx)), hi - lo)
        return Batch(
            bev=self.bev[ti],
            cameras=self.cameras[ti].float(),
            speed_mps=self.speed[ti],
            target_xy_m=self.target[ti],
            command=self.command[ti],
            waypoints=self.waypoints[ti],
            flags=self.flags[ti],
            stop_line_m=self.stop_line[ti],
            signal=self.signal[ti],
            heat=self.heat[ti].float(),
            pos_batch=torch.from_numpy(pos_batch.astype(np.int64)),
            pos_cell=torch.from_numpy(self.pos_cell[sel]),
            pos_reg=torch.from_numpy(self.pos_reg[sel]),
            pos_class=torch.from_numpy(self.pos_class[sel]),
        )


def _focal(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """CenterNet's penalty-reduced focal loss (alpha 2, beta 4)."""
    p = torch.sigmoid(logits).clamp(1e-4, 1 - 1e-4)
    pos = target >= 0.999
    pos_loss = -(torch.log(p) * (1 - p) ** 2)[pos].sum()
    neg_loss = -(torch.log(1 - p) * p**2 * (1 - target) ** 4)[~pos].sum()
    return (pos_loss + neg_loss) / pos.sum().clamp(min=1)


def losses(
    out: PlannerOutput, batch: Batch, cfg: TrainConfig
) -> dict[str, torch.Tensor]:
    """Every loss term (and their weighted sum under ``total``)."""
    m = cfg.model
    wp = F.l1_loss(out.waypoints, batch.waypoints)
    pos_weight = torch.tensor([cfg.red_light_pos_weight, 1.0, 1.0])
    flags = F.binary_cross_entropy_with_logits(
        out.state[:, :3], batch.flags, pos_weight=pos_weight
    )
    has_line = torch.isfinite(batch.stop_line_m)
    line_near = F.binary_cross_entropy_with_logits(out.state[:, 3], has_line.float())
    if has_line.any():
        pred = torch.sigmoid(out.state[has_line, 4])
        line_dist = F.l1_loss(pred, batch.stop_line_m[has_line] / m.stop_line_range_m)
    else:
        line_dist = out.state[:, 4].sum() * 0.0
    signal = F.cross_entropy(out.state[:, 5 : 5 + SIGNAL_CLASSES], batch.signal)
    omap = out.object_map
    heat = _focal(omap[:, 0], batch.heat)
    if len(batch.pos_cell):
        flat = omap.flatten(2)  # (B, C, S*S)
        at = flat[batch.pos_batch, :, batch.pos_cell]  # (P, C)
        reg_pred = torch.cat(
            (torch.sigmoid(at[:, 1:3]), at[:, 3:OBJECT_MAP_CHANNELS]), 1
        )
        reg = F.l1_loss(reg_pred, batch.pos_reg)
        cls = F.cross_entropy(at[:, OBJECT_MAP_CHANNELS:], batch.pos_class)
    else:
        reg = omap.sum() * 0.0
        cls = omap.sum() * 0.0
    objects = heat + reg + 0.5 * cls
    total = (
        cfg.waypoint_weight * wp
        + cfg.flag_weight * flags
        + cfg.stop_line_weight * (line_near + 5.0 * line_dist)
        + cfg.object_weight * objects
        + cfg.signal_weight * signal
    )
    return {
        "total": total,
        "waypoints": wp,
        "flags": flags,
        "stop_line": line_near + line_dist,
        "signal": signal,
        "heat": heat,
        "box": reg,
        "class": cls,
    }


def _match(
    pred: np.ndarray, truth: np.ndarray, radius: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Greedy one-to-one matching by distance: matched flags of each side,
    and each truth's detection (-1: none)."""
    mp = np.zeros(len(pred), bool)
    mt = np.zeros(len(truth), bool)
    partner = np.full(len(truth), -1)
    if len(pred) == 0 or len(truth) == 0:
        return mp, mt, partner
    d = np.hypot(
        pred[:, None, 0] - truth[None, :, 0], pred[:, None, 1] - truth[None, :, 1]
    )
    pairs = np.argwhere(d <= radius)
    order = np.argsort(d[pairs[:, 0], pairs[:, 1]], kind="stable")
    for i, j in pairs[order]:
        if not mp[i] and not mt[j]:
            mp[i] = mt[j] = True
            partner[j] = i
    return mp, mt, partner


def _pr(pred: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    tp = float((pred & truth).sum())
    precision = tp / max(float(pred.sum()), 1.0) if pred.any() else 1.0
    recall = tp / max(float(truth.sum()), 1.0) if truth.any() else 1.0
    return precision, recall


def recall_at_precision(
    scores: np.ndarray, truth: np.ndarray, min_precision: float
) -> float:
    """The best recall of any threshold whose precision is at least
    ``min_precision``: every distinct score is a threshold (the whole
    precision-recall curve, not a grid of them). 1.0 without positives."""
    if not truth.any():
        return 1.0
    order = np.argsort(-scores, kind="stable")
    ranked, hits = scores[order], truth[order]
    tp = np.cumsum(hits)
    # a threshold keeps every frame scored at or above it: cut after ties
    last = np.flatnonzero(np.r_[ranked[1:] != ranked[:-1], True])
    precision = tp[last] / (last + 1)
    ok = precision >= min_precision
    return float(tp[last][ok].max() / truth.sum()) if ok.any() else 0.0


def open_loop_metrics(
    waypoints: np.ndarray,
    waypoints_true: np.ndarray,
    dt_s: float,
    objects: list[np.ndarray],
    objects_true: list[np.ndarray],
    probs: np.ndarray,
    flags_true: np.ndarray,
    stop_line: np.ndarray,
    stop_line_true: np.ndarray,
    speed_mps: np.ndarray | None = None,
) -> dict[str, float]:
    """ADE/FDE, object recall/precision within 20 m, flag precision/recall.

    Objects: a labelled object within ``METRIC_RANGE_M`` is recalled when a
    detection is matched to it (one-to-one, nearest first, within
    ``MATCH_RADIUS_M``); a detection within range is precise when matched.
    Of the matched pairs, ``object_class_accuracy_20m`` is the share whose
    class agrees, ``static_class_accuracy_20m`` that share among static
    objects (props, which a network without them in its data takes for
    walkers: ``static_as_walker_20m`` counts those).
    Flags use a 0.5 probability threshold; ``red_light_recall_at_p90`` is
    the best recall of any threshold with precision >= 0.9
    (:func:`recall_at_precision`).

    With the frames' ``speed_mps``, the standing frames (below
    ``STANDING_MPS``) count too: of those where the expert sets off (its
    first two waypoint steps at ``SET_OFF_MPS`` or more), ``setoff_recall``
    is the share where the plan moves as fast as the fast controller's
    ``plan_stop_speed_mps`` (0.3 m/s; slower, it holds the car), and of
    those where the expert keeps standing ``false_start_rate`` the share
    where the plan moves that fast.
    """
    err = np.linalg.norm(waypoints - waypoints_true, axis=-1)
    k2 = round(2.0 / dt_s) - 1
    out: dict[str, float] = {
        "frames": float(len(err)),
        "ade_m": float(err.mean()),
        "fde_m": float(err[:, -1].mean()),
        "fde_2s_m": float(err[:, k2].mean()),
    }
    tp_t = n_t = tp_p = n_p = 0
    kinds = len(ActorKind) + 1
    confusion = np.zeros((kinds, kinds), np.int64)  # [truth kind, detected kind]
    for pred, truth in zip(objects, objects_true, strict=True):
        mp, mt, partner = _match(pred[:, :2], truth[:, :2], MATCH_RADIUS_M)
        in_t = np.hypot(truth[:, 0], truth[:, 1]) <= METRIC_RANGE_M
        in_p = np.hypot(pred[:, 0], pred[:, 1]) <= METRIC_RANGE_M
        tp_t += int((mt & in_t).sum())
        n_t += int(in_t.sum())
        tp_p += int((mp & in_p).sum())
        n_p += int(in_p.sum())
        both = np.flatnonzero(mt & in_t)
        np.add.at(
            confusion,
            (
                truth[both, _TRUTH_KIND].astype(int),
                pred[partner[both], _DETECTED_KIND].astype(int),
            ),
            1,
        )
    out["object_recall_20m"] = tp_t / max(n_t, 1)
    out["object_precision_20m"] = tp_p / max(n_p, 1)
    out["objects_labelled_20m"] = float(n_t)
    matched = int(confusion.sum())
    out["object_class_accuracy_20m"] = (
        float(np.trace(confusion)) / matched if matched else 1.0
    )
    static = int(ActorKind.STATIC)
    out["static_recalled_20m"] = float(confusion[static].sum())
    out["static_class_accuracy_20m"] = (
        float(confusion[static, static]) / max(float(confusion[static].sum()), 1.0)
        if confusion[static].any()
        else 1.0
    )
    out["static_as_walker_20m"] = float(
        confusion[static, int(ActorKind.PEDESTRIAN)]
        + confusion[static, int(ActorKind.BICYCLE)]
    )
    for k, name in enumerate(("red_light", "stop_sign", "junction")):
        truth = flags_true[:, k] > 0.5
        p, r = _pr(probs[:, k] > 0.5, truth)
        out[f"{name}_precision"] = p
        out[f"{name}_recall"] = r
        out[f"{name}_positives"] = float(truth.sum())
    out["red_light_recall_at_p90"] = recall_at_precision(
        probs[:, 0], flags_true[:, 0] > 0.5, 0.9
    )
    if speed_mps is not None:
        standing = speed_mps < STANDING_MPS
        want = waypoint_speed_mps(waypoints_true, dt_s, PLAN_SPEED_STEPS)
        got = waypoint_speed_mps(waypoints, dt_s, PLAN_SPEED_STEPS)
        sets_off = standing & (want >= SET_OFF_MPS)
        stays = standing & (want < STANDING_MPS)
        out["setoff_frames"] = float(sets_off.sum())
        out["setoff_recall"] = (
            float((got[sets_off] >= STANDING_MPS).mean()) if sets_off.any() else 1.0
        )
        out["false_start_rate"] = (
            float((got[stays] >= STANDING_MPS).mean()) if stays.any() else 0.0
        )
    has = np.isfinite(stop_line_true)
    near = np.isfinite(stop_line)
    out["stop_line_presence_acc"] = float((has == near).mean()) if len(has) else 1.0
    both = has & near
    if both.any():  # left out when no frame has both
        err = np.abs(stop_line[both] - stop_line_true[both])
        out["stop_line_mae_m"] = float(err.mean())
    return out


def predict(
    net: PlannerNet,
    data: Tensors,
    idx: np.ndarray,
    *,
    object_threshold: float,
    max_objects: int,
    stop_line_threshold: float = 0.5,
    batch_size: int = 64,
) -> dict[str, object]:
    """Network predictions for frames ``idx`` (eval mode, no grad)."""
    net.eval()
    wps, probs, lines, objs = [], [], [], []
    cfg = net.cfg
    with torch.inference_mode():
        for start in range(0, len(idx), batch_size):
            b = data.batch(idx[start : start + batch_size])
            out = net(*b.inputs())
            wps.append(out.waypoints.numpy())
            st = torch.sigmoid(out.state)
            probs.append(st[:, :3].numpy())
            dist = (st[:, 4] * cfg.stop_line_range_m).numpy()
            lines.append(np.where(st[:, 3].numpy() > stop_line_threshold, dist, np.nan))
            objs.extend(
                decode_objects(out.object_map, cfg, object_threshold, max_objects)
            )
    return {
        "waypoints": np.concatenate(wps) if wps else np.zeros((0, cfg.waypoints, 2)),
        "probs": np.concatenate(probs) if probs else np.zeros((0, 3)),
        "stop_line": np.concatenate(lines) if lines else np.zeros(0),
        "objects": objs,
    }


def evaluate(
    net: PlannerNet,
    data: Tensors,
    idx: np.ndarray | None = None,
    *,
    object_threshold: float = 0.35,
    max_objects: int = 48,
) -> dict[str, float]:
    """Open-loop metrics of ``net`` on frames ``idx`` of ``data`` (all by default)."""
    if idx is None:
        idx = np.arange(len(data))
    p = predict(
        net, data, idx, object_threshold=object_threshold, max_objects=max_objects
    )
    return open_loop_metrics(
        p["waypoints"],
        data.waypoints[torch.from_numpy(idx)].numpy(),
        net.cfg.waypoint_dt_s,
        p["objects"],
        [data.objects[i] for i in idx],
        p["probs"],
        data.flags[torch.from_numpy(idx)].numpy(),
        p["stop_line"],
        data.stop_line[torch.from_numpy(idx)].numpy(),
        data.speed[torch.from_numpy(idx)].numpy(),
    )
