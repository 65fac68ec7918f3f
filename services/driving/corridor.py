"""What blocks a path: footprints as circles, swept along sampled paths.

Every footprint (vehicle box, pedestrian, prop) becomes a few circles;
each driver samples the path it will drive at fixed distances ahead and
asks which circle first comes within its half width. This one query
handles leaders in the lane, cars merging from a sibling connector, a
stalled car in the junction, the ego borrowing the opposite lane, and
pedestrians on a crosswalk, for all drivers at once. NPC traffic and the
expert driver both use it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "SAMPLE_Q_M",
    "Footprints",
    "PathHits",
    "footprints",
    "near_pairs",
    "path_hits",
]

SAMPLE_Q_M = np.array(
    [
        1.0,
        2.5,
        4.0,
        5.5,
        7.0,
        8.5,
        10.0,
        12.0,
        14.0,
        16.5,
        19.0,
        22.0,
        25.0,
        29.0,
        33.0,
        38.0,
        44.0,
        50.0,
        58.0,
        66.0,
    ]
)
"""Distances ahead of a vehicle's centre where its path is sampled [m]."""

DENSE_PAIRS = 8192
"""Up to this many driver x circle pairs, testing them all is the quicker way."""
_NEIGHBOUR_DX = np.array([[-1, -1, -1, 0, 0, 0, 1, 1, 1]])
_NEIGHBOUR_DY = np.array([[-1, 0, 1, -1, 0, 1, -1, 0, 1]])

PREDICTION_TOLERANCE_S = 0.8
"""How close in time a predicted footprint and a driver's arrival must be."""


@dataclass
class Footprints:
    """Circles covering every footprint: centre, radius, owning actor."""

    centres: np.ndarray
    radii: np.ndarray
    owner: np.ndarray
    velocity: np.ndarray
    """(C, 2) velocity of the owner, per circle."""
    time_s: np.ndarray | None = None
    """(C,) how far ahead a circle is predicted (0: where the owner is now)."""

    @staticmethod
    def join(*parts: Footprints) -> Footprints:
        def times(f: Footprints) -> np.ndarray:
            return f.time_s if f.time_s is not None else np.zeros(len(f.radii))

        return Footprints(
            np.concatenate([p.centres for p in parts]),
            np.concatenate([p.radii for p in parts]),
            np.concatenate([p.owner for p in parts]),
            np.concatenate([p.velocity for p in parts]),
            np.concatenate([times(p) for p in parts]),
        )


def footprints(
    ids: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    yaw: np.ndarray,
    speed: np.ndarray,
    length: np.ndarray,
    width: np.ndarray,
) -> Footprints:
    """Cover each oriented box with circles of radius ``width / 2`` (ends flush)."""
    n = len(x)
    if n == 0:
        z = np.zeros((0, 2))
        return Footprints(z, np.zeros(0), np.zeros(0, dtype=np.int64), z)
    per = np.maximum(1, np.ceil(length / np.maximum(width, 0.1)).astype(int))
    total = int(per.sum())
    owner_idx = np.repeat(np.arange(n), per)
    k = np.arange(total) - np.repeat(np.cumsum(per) - per, per)
    span = np.maximum(length - width, 0.0)[owner_idx]
    frac = np.where(per[owner_idx] > 1, k / np.maximum(per[owner_idx] - 1, 1), 0.5)
    along = -span / 2 + frac * span
    c, s = np.cos(yaw)[owner_idx], np.sin(yaw)[owner_idx]
    centres = np.column_stack((x[owner_idx] + along * c, y[owner_idx] + along * s))
    radii = np.maximum(width, 0.3)[owner_idx] / 2
    vel = np.column_stack((speed * np.cos(yaw), speed * np.sin(yaw)))[owner_idx]
    return Footprints(centres, radii, ids[owner_idx], vel)


@dataclass
class PathHits:
    """First blocking footprint along each path (or none)."""

    q_m: np.ndarray
    """Distance from the driver's centre to its first blocked sample (inf: clear)."""
    owner: np.ndarray
    """Actor id of the blocker (-1: clear)."""
    speed_along_mps: np.ndarray
    """Blocker's speed along the path at the hit (0 when clear)."""


def near_pairs(
    origin: np.ndarray, centres: np.ndarray, reach: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Every (driver, circle) index pair whose circle centre may lie within
    the driver's ``reach``, ordered by driver, then circle.

    Few pairs are all tested; otherwise circles are binned into square
    cells as wide as the longest reach, so a driver only meets the circles
    of its own and the eight neighbouring cells: the cost grows with the
    pairs found, not with drivers x circles (which made the world tick grow
    with the square of the traffic). The pairs may include some beyond
    reach; callers test the distance.
    """
    empty = np.zeros(0, dtype=np.int64)
    if len(origin) * len(centres) <= DENSE_PAIRS:
        dx = centres[None, :, 0] - origin[:, None, 0]
        dy = centres[None, :, 1] - origin[:, None, 1]
        pi, ci = np.nonzero(dx * dx + dy * dy < (reach * reach)[:, None])
        return pi, ci
    # a position that is not finite is near nothing
    drivers = np.flatnonzero(np.isfinite(origin).all(axis=1))
    circles = np.flatnonzero(np.isfinite(centres).all(axis=1))
    if len(drivers) == 0 or len(circles) == 0:
        return empty, empty
    at_d, at_c = origin[drivers], centres[circles]
    cell = max(float(np.max(reach[np.isfinite(reach)], initial=1.0)), 1.0)
    low = np.minimum(at_d.min(axis=0), at_c.min(axis=0)) - cell
    circle_cell = ((at_c - low) // cell).astype(np.int64)
    driver_cell = ((at_d - low) // cell).astype(np.int64)
    rows = int(max(circle_cell[:, 1].max(), driver_cell[:, 1].max())) + 2
    circle_key = circle_cell[:, 0] * rows + circle_cell[:, 1]
    by_key = circles[np.argsort(circle_key, kind="stable")]
    sorted_key = np.sort(circle_key, kind="stable")
    # the 3 x 3 cells around each driver, as ranges of the sorted circles
    key = (driver_cell[:, 0:1] + _NEIGHBOUR_DX) * rows + (
        driver_cell[:, 1:2] + _NEIGHBOUR_DY
    )
    lo = np.searchsorted(sorted_key, key.ravel(), side="left")
    count = np.searchsorted(sorted_key, key.ravel(), side="right") - lo
    total = int(count.sum())
    if total == 0:
        return empty, empty
    start = np.cumsum(count) - count
    pi = np.repeat(np.repeat(drivers, 9), count)
    ci = by_key[np.arange(total) - np.repeat(start - lo, count)]
    order = np.lexsort((ci, pi))
    return pi[order], ci[order]


def path_hits(
    origin: np.ndarray,
    heading: np.ndarray,
    self_ids: np.ndarray,
    samples: np.ndarray,
    sample_heading: np.ndarray,
    half_width: np.ndarray,
    feet: Footprints,
    q: np.ndarray = SAMPLE_Q_M,
    ignore: np.ndarray | None = None,
    speed: np.ndarray | None = None,
) -> PathHits:
    """For N drivers with paths sampled at ``q`` ((N, K, 2) points), find the
    nearest footprint circle within ``half_width`` of any sample.

    Predicted circles (``feet.time_s > 0``) only count at samples the driver
    reaches about when the other is predicted there (driving at ``speed``),
    so a car about to cross the path ahead is seen before it is in it.
    ``ignore`` (N, C) bool, optional, masks circles a driver must not react to.
    """
    n = len(origin)
    q_hit = np.full(n, np.inf)
    owner = np.full(n, -1, dtype=np.int64)
    speed_along = np.zeros(n)
    if n == 0 or len(feet.radii) == 0:
        return PathHits(q_hit, owner, speed_along)
    # a driver only needs to look as far as it could need to stop from its speed
    look = float(q[-1]) + 6.0
    if speed is not None:
        reach = np.minimum(12.0 + 3.2 * speed, look)
    else:
        reach = np.full(n, look)
    pi, ci = near_pairs(origin, feet.centres, reach)
    rel = feet.centres[ci] - origin[pi]
    dist2 = rel[:, 0] * rel[:, 0] + rel[:, 1] * rel[:, 1]
    fwd = rel[:, 0] * np.cos(heading)[pi] + rel[:, 1] * np.sin(heading)[pi]
    keep = (
        (dist2 < (reach * reach)[pi]) & (fwd > -3.0) & (feet.owner[ci] != self_ids[pi])
    )
    if ignore is not None:
        keep &= ~ignore[pi, ci]
    pi, ci = pi[keep], ci[keep]
    if len(pi) == 0:
        return PathHits(q_hit, owner, speed_along)
    diff = samples[pi] - feet.centres[ci][:, None, :]  # (P, K, 2)
    d2 = diff[..., 0] * diff[..., 0] + diff[..., 1] * diff[..., 1]
    reach_c = half_width[pi] + feet.radii[ci]
    inside = d2 < (reach_c * reach_c)[:, None]
    if feet.time_s is not None and speed is not None:
        t_circle = feet.time_s[ci]
        arrive = q[None, :] / np.maximum(speed[pi], 1.5)[:, None]
        timely = (t_circle[:, None] == 0.0) | (
            np.abs(arrive - t_circle[:, None]) < PREDICTION_TOLERANCE_S
        )
        inside &= timely
    any_hit = inside.any(axis=1)
    first_k = np.argmax(inside, axis=1)
    pi, ci, first_k = pi[any_hit], ci[any_hit], first_k[any_hit]
    if len(pi) == 0:
        return PathHits(q_hit, owner, speed_along)
    hit_q = q[first_k] - feet.radii[ci]
    order = np.lexsort((hit_q, pi))
    pi, ci, first_k, hit_q = pi[order], ci[order], first_k[order], hit_q[order]
    first = np.concatenate(([True], pi[1:] != pi[:-1]))
    pi, ci, first_k, hit_q = pi[first], ci[first], first_k[first], hit_q[first]
    q_hit[pi] = np.maximum(hit_q, 0.0)
    owner[pi] = feet.owner[ci]
    h = sample_heading[pi, first_k]
    speed_along[pi] = feet.velocity[ci, 0] * np.cos(h) + feet.velocity[ci, 1] * np.sin(
        h
    )
    return PathHits(q_hit, owner, speed_along)
