"""The network: output shapes, learning on a tiny batch, the object map's
targets and decoding, batch-norm folding."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from pydantic import ValidationError

from schemas.planner import OBJECT_COLUMNS
from services.fast_planner.config import ModelConfig, TrainConfig
from services.fast_planner.inference import fold_batch_norms
from services.fast_planner.model import (
    OBJECT_MAP_CHANNELS,
    SIGNAL_CLASSES,
    PlannerNet,
    decode_objects,
)
from services.fast_planner.training import Batch, losses, object_targets
from tests.unit.fast_planner.conftest import object_rows, random_inputs


def test_output_shapes(tiny: ModelConfig) -> None:
    net = PlannerNet(tiny)
    out = net(*random_inputs(3))
    assert out.waypoints.shape == (3, tiny.waypoints, 2)
    assert out.state.shape == (3, 5 + SIGNAL_CLASSES)
    s = tiny.object_cells
    assert out.object_map.shape == (3, OBJECT_MAP_CHANNELS + tiny.object_classes, s, s)


def test_default_network_is_small() -> None:
    net = PlannerNet(ModelConfig())
    params = sum(p.numel() for p in net.parameters())
    assert params < 2_000_000  # a few MB on disk


def test_config_is_frozen_and_checked() -> None:
    cfg = ModelConfig()
    with pytest.raises(ValidationError):
        cfg.d_model = 8  # type: ignore[misc]
    with pytest.raises(ValidationError, match="multiple of heads"):
        ModelConfig(d_model=30, heads=4)
    with pytest.raises(ValidationError, match="extra"):
        ModelConfig(colour="red")  # type: ignore[call-arg]


def synthetic_batch(cfg: ModelConfig, n: int = 4) -> Batch:
    rng = np.random.default_rng(0)
    objects = [object_rows(rng, 3) for _ in range(n)]
    t = object_targets(objects, cfg)
    bev, cams, speed, target, command = random_inputs(n)
    sel = np.arange(t.pos_index[-1])
    return Batch(
        bev=bev,
        cameras=cams,
        speed_mps=speed,
        target_xy_m=target,
        command=command,
        waypoints=torch.cumsum(torch.rand(n, cfg.waypoints, 2) * 3, dim=1),
        flags=torch.tensor(rng.integers(0, 2, (n, 3)), dtype=torch.float32),
        stop_line_m=torch.tensor([12.0, math.nan] * (n // 2), dtype=torch.float32),
        signal=torch.tensor([3, 0] * (n // 2)),
        heat=torch.from_numpy(t.heat).float(),
        pos_batch=torch.from_numpy(np.repeat(np.arange(n), np.diff(t.pos_index))),
        pos_cell=torch.from_numpy(t.pos_cell[sel]),
        pos_reg=torch.from_numpy(t.pos_reg[sel]),
        pos_class=torch.from_numpy(t.pos_class[sel]),
    )


def test_every_loss_falls_on_a_tiny_batch(tiny: ModelConfig) -> None:
    torch.manual_seed(0)
    cfg = TrainConfig(model=tiny)
    net = PlannerNet(tiny)
    batch = synthetic_batch(tiny)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    first = None
    for _ in range(80):
        parts = losses(net(*batch.inputs()), batch, cfg)
        if first is None:
            first = {k: v.item() for k, v in parts.items()}
        opt.zero_grad()
        parts["total"].backward()
        opt.step()
    with torch.no_grad():
        last = {
            k: v.item() for k, v in losses(net(*batch.inputs()), batch, cfg).items()
        }
    assert last["total"] < 0.5 * first["total"]
    for name in ("waypoints", "flags", "heat", "box", "class", "signal"):
        assert last[name] < first[name], name


def perfect_map(objects: np.ndarray, cfg: ModelConfig) -> torch.Tensor:
    """The object map a perfect network would output for ``objects``."""
    t = object_targets([objects], cfg)
    s = cfg.object_cells
    omap = torch.full((1, OBJECT_MAP_CHANNELS + cfg.object_classes, s * s), -9.0)
    heat = torch.from_numpy(t.heat[0].astype(np.float32)).reshape(-1)
    omap[0, 0] = torch.logit(heat.clamp(1e-4, 1 - 1e-4) * 0.999)
    reg = torch.from_numpy(t.pos_reg)
    cells = torch.from_numpy(t.pos_cell)
    omap[0, 1:3, cells] = torch.logit(reg[:, :2].clamp(1e-4, 1 - 1e-4)).T
    omap[0, 3:OBJECT_MAP_CHANNELS, cells] = reg[:, 2:].T
    omap[0, OBJECT_MAP_CHANNELS + torch.from_numpy(t.pos_class), cells] = 9.0
    return omap.reshape(1, -1, s, s)


def test_targets_decode_back_into_the_objects(tiny: ModelConfig) -> None:
    objects = object_rows(np.random.default_rng(3), 6)
    (rows,) = decode_objects(perfect_map(objects, tiny), tiny, 0.5, 48)
    assert rows.shape == (6, len(OBJECT_COLUMNS))
    order = [
        int(np.argmin(np.hypot(rows[:, 0] - o[0], rows[:, 1] - o[1]))) for o in objects
    ]
    got = rows[order]
    np.testing.assert_allclose(got[:, :2], objects[:, :2], atol=1e-3)
    np.testing.assert_allclose(got[:, 3], objects[:, 3], atol=1e-3)  # speed
    np.testing.assert_allclose(got[:, 4:6], objects[:, 4:6], atol=1e-3)
    moving = objects[:, 3] > 1.0
    dyaw = np.angle(np.exp(1j * (got[moving, 2] - objects[moving, 2])))
    np.testing.assert_allclose(dyaw, 0.0, atol=1e-3)
    np.testing.assert_array_equal(got[:, 7], objects[:, 6])  # ActorKind code
    assert ((got[:, 6] > 0.5) & (got[:, 6] <= 1.0)).all()  # scores
    (none,) = decode_objects(perfect_map(objects[:0], tiny), tiny, 0.5, 48)
    assert none.shape == (0, len(OBJECT_COLUMNS))


def test_objects_outside_the_map_get_no_target(tiny: ModelConfig) -> None:
    objects = np.array(
        [[60.0, 0.0, 0, 0, 4, 2, 1, 3], [-30.0, 0, 0, 0, 4, 2, 1, 3]], np.float32
    )
    t = object_targets([objects], tiny)
    assert t.pos_index.tolist() == [0, 0] and t.heat.max() == 0


def test_folding_batch_norms_keeps_the_outputs(tiny: ModelConfig) -> None:
    torch.manual_seed(1)
    net = PlannerNet(tiny)
    net.train()
    for _ in range(3):  # give the running statistics something to hold
        net(*random_inputs(4, seed=2))
    net.eval()
    x = random_inputs(2, seed=5)
    with torch.inference_mode():
        before = net(*x)
        folded = fold_batch_norms(net)
        after = folded(*x)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in folded.modules())
    torch.testing.assert_close(after.waypoints, before.waypoints, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(
        after.object_map, before.object_map, atol=1e-4, rtol=1e-4
    )
