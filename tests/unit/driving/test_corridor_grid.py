"""The swept-corridor query finds the same blockers whichever way it looks
for nearby footprints (every pair, or the grid used for heavy traffic)."""

from __future__ import annotations

import numpy as np
import pytest

from services.driving import corridor
from services.driving.corridor import (
    SAMPLE_Q_M,
    Footprints,
    footprints,
    near_pairs,
    path_hits,
)


def _scene(rng: np.random.Generator, n: int, size_m: float):
    """``n`` cars on straight paths in a square town of ``size_m``."""
    x, y = rng.uniform(0, size_m, n), rng.uniform(0, size_m, n)
    yaw = rng.uniform(-np.pi, np.pi, n)
    speed = rng.uniform(0, 12, n)
    ids = np.arange(10, 10 + n)
    feet = footprints(ids, x, y, yaw, speed, np.full(n, 4.6), np.full(n, 1.9))
    ahead = SAMPLE_Q_M[None, :]
    px = x[:, None] + ahead * np.cos(yaw)[:, None]
    py = y[:, None] + ahead * np.sin(yaw)[:, None]
    pts = np.stack((px, py), axis=-1)
    heads = np.repeat(yaw[:, None], len(SAMPLE_Q_M), axis=1)
    return np.column_stack((x, y)), yaw, ids, pts, heads, np.full(n, 1.2), feet, speed


def _all_pairs_within(origin, centres, reach):
    rel = centres[None, :, :] - origin[:, None, :]
    d2 = rel[..., 0] ** 2 + rel[..., 1] ** 2
    return set(zip(*np.nonzero(d2 < (reach**2)[:, None]), strict=True))


@pytest.mark.parametrize("n", [3, 40, 150, 260])
def test_near_pairs_holds_every_pair_within_reach_in_order(n: int) -> None:
    rng = np.random.default_rng(n)
    origin = rng.uniform(-300, 300, (n, 2))
    centres = rng.uniform(-300, 300, (4 * n, 2))
    reach = rng.uniform(5, 60, n)
    pi, ci = near_pairs(origin, centres, reach)
    assert _all_pairs_within(origin, centres, reach) <= set(zip(pi, ci, strict=True))
    assert np.all(np.diff(pi * len(centres) + ci) > 0)  # by driver, then circle


def test_positions_that_are_not_finite_are_near_nothing() -> None:
    origin = np.array([[0.0, 0.0], [np.nan, 1.0]] + [[5.0 * k, 0.0] for k in range(80)])
    centres = np.array(
        [[1.0, 0.0], [np.inf, 0.0]] + [[5.0 * k, 1.0] for k in range(200)]
    )
    pi, ci = near_pairs(origin, centres, np.full(len(origin), 10.0))
    assert 1 not in set(pi) and 1 not in set(ci)
    assert (0, 0) in set(zip(pi, ci, strict=True))


@pytest.mark.parametrize(("n", "size_m"), [(8, 120.0), (60, 300.0), (220, 500.0)])
def test_path_hits_is_the_same_with_the_grid_and_with_every_pair(
    n: int, size_m: float, monkeypatch: pytest.MonkeyPatch
) -> None:
    rng = np.random.default_rng(7 + n)
    origin, yaw, ids, pts, heads, half_w, feet, speed = _scene(rng, n, size_m)
    predicted = Footprints(
        feet.centres + feet.velocity * 1.0,
        feet.radii,
        feet.owner,
        feet.velocity,
        np.full(len(feet.radii), 1.0),
    )
    feet = Footprints.join(feet, predicted)
    ignore = rng.random((n, len(feet.radii))) < 0.05
    args = (origin, yaw, ids, pts, heads, half_w, feet, SAMPLE_Q_M)
    monkeypatch.setattr(corridor, "DENSE_PAIRS", 0)
    grid = path_hits(*args, ignore=ignore, speed=speed)
    monkeypatch.setattr(corridor, "DENSE_PAIRS", 10**12)
    dense = path_hits(*args, ignore=ignore, speed=speed)
    assert np.isfinite(grid.q_m).sum() > 0  # the scene has blockers
    np.testing.assert_array_equal(grid.q_m, dense.q_m)
    np.testing.assert_array_equal(grid.owner, dense.owner)
    np.testing.assert_array_equal(grid.speed_along_mps, dense.speed_along_mps)
