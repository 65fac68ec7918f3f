"""Fixtures of the fast-planner tests: the tiny network, random inputs,
synthetic objects and datasets."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from services.fast_planner.config import ModelConfig
from services.fast_planner.dataset import (
    Manifest,
    RouteEntry,
    ShardWriter,
    write_manifest,
)
from tests.unit.fast_planner.tiny import TINY


@pytest.fixture
def tiny() -> ModelConfig:
    return TINY


def random_inputs(batch: int, seed: int = 0) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    return (
        torch.randint(0, 255, (batch, 3, 128, 128), dtype=torch.uint8, generator=g),
        torch.rand(batch, 3, 4, 128, generator=g),
        torch.rand(batch, generator=g) * 10,
        torch.rand(batch, 2, generator=g) * 30,
        torch.randint(1, 7, (batch,), generator=g),
    )


def object_rows(rng: np.random.Generator, n: int) -> np.ndarray:
    """Labelled objects (OBJECT_LABEL_COLUMNS) spread over the BEV, apart."""
    rows = []
    while len(rows) < n:
        x, y = rng.uniform(-10, 34), rng.uniform(-22, 22)
        if all(np.hypot(x - r[0], y - r[1]) > 4.0 for r in rows):
            kind = int(rng.integers(1, 5))
            rows.append(
                [x, y, rng.uniform(-3, 3), rng.uniform(0, 8), 4.5, 1.9, kind, 3]
            )
    return np.array(rows, np.float32).reshape(-1, 8)


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    """One torch thread: tests share the machine with other work."""
    torch.set_num_threads(1)


def fake_frame(rng: np.random.Generator, tick: int) -> dict[str, np.ndarray]:
    return {
        "bev": rng.integers(0, 255, (3, 128, 128), dtype=np.uint8),
        "cameras": rng.random((3, 4, 128)).astype(np.float32),
        "speed_mps": np.float32(rng.uniform(0, 10)),
        "target_xy_m": rng.normal(size=2).astype(np.float32),
        "command": np.uint8(4),
        "waypoints_m": rng.normal(size=(6, 2)).astype(np.float32),
        "red_light": np.uint8(tick % 2),
        "stop_sign": np.uint8(0),
        "junction": np.uint8(1),
        "stop_line_m": np.float32(math.nan if tick % 3 else 12.5),
        "signal_state": np.uint8(3),
        "recovery": np.uint8(tick % 4 == 3),
        "tick": np.int32(tick),
        "ego_pose": np.zeros(3, np.float32),
        "expert_control": np.array([0.1, 0.4, 0.0], np.float32),
    }


def write_dataset(
    root: Path, routes: dict[int, tuple[str, int]], objects_per_frame: int = 3
) -> dict:
    """Routes {index: (split, frames)}; returns what was written per route."""
    rng = np.random.default_rng(0)
    entries, written = [], {}
    for index, (split, count) in routes.items():
        writer = ShardWriter(root / "shards", f"route{index}", shard_frames=4)
        frames = []
        for tick in range(count):
            frame = fake_frame(rng, tick)
            objects = (
                object_rows(rng, tick % objects_per_frame)
                if objects_per_frame
                else np.zeros((0, 8), np.float32)
            )
            writer.add(frame, objects)
            frames.append((frame, objects))
        writer.flush()
        written[index] = frames
        entries.append(
            RouteEntry(
                index=index,
                id=f"route{index}",
                town="town02",
                world_seed=index,
                split=split,
                status="Completed",
                frames=writer.frames,
                shards=writer.files,
            )
        )
    write_manifest(root, Manifest(waypoints=6, waypoint_dt_s=0.5, routes=entries))
    return written
