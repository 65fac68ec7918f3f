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

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from services.driving.lane_table import LaneTable

__all__ = [
    "PREDICTION_HORIZONS_S",
    "SAMPLE_Q_M",
    "BoxHit",
    "Footprints",
    "PathHits",
    "box_path_hits",
    "footprints",
    "near_pairs",
    "path_hits",
    "predict_along_lanes",
    "predict_straight",
    "predicted_footprints",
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

DENSE_PAIRS = 32768
"""Up to this many driver x circle pairs, testing them all is the quicker way
(50 cars meet about 15 000 pairs, where the grid took 1.6 times as long)."""
_NEIGHBOUR_DX = np.array([[-1, -1, -1, 0, 0, 0, 1, 1, 1]])
_NEIGHBOUR_DY = np.array([[-1, 0, 1, -1, 0, 1, -1, 0, 1]])

PREDICTION_TOLERANCE_S = 0.8
"""How close in time a predicted footprint and a driver's arrival must be."""
CLOSING_M = 0.05
"""Within the margin already, a box may go on as long as it comes no
closer than this (and never touches)."""
PREDICTION_HORIZONS_S = (1.0, 2.0)
"""How far ahead moving actors' footprints are predicted [s]."""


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
    def empty() -> Footprints:
        z = np.zeros((0, 2))
        return Footprints(z, np.zeros(0), np.zeros(0, dtype=np.int64), z, np.zeros(0))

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
    time_s: np.ndarray | None = None,
    cover_excess_m: float | None = None,
) -> Footprints:
    """Cover each oriented box with circles.

    By default the circles have radius ``width / 2`` with the ends flush
    (cheap; the box corners stick out by 0.2 widths). With
    ``cover_excess_m`` the circles cover the whole box, corners included,
    and stick out sideways by at most that much. ``time_s`` (one per box)
    marks predicted boxes: how far ahead they are.
    """
    n = len(x)
    if n == 0:
        return Footprints.empty()
    half_w = np.maximum(width, 0.3) / 2
    if cover_excess_m is None:
        per = np.maximum(1, np.ceil(length / np.maximum(width, 0.1)).astype(int))
    else:
        # a circle of radius hw + e covers a box slice 2 sqrt((hw+e)^2 - hw^2) long
        piece = 2.0 * np.sqrt((half_w + cover_excess_m) ** 2 - half_w**2)
        per = np.maximum(1, np.ceil(length / piece).astype(int))
    total = int(per.sum())
    owner_idx = np.arange(n).repeat(per)
    k = np.arange(total) - (per.cumsum() - per).repeat(per)
    if cover_excess_m is None:
        span = np.maximum(length - width, 0.0)[owner_idx]
        frac = np.where(per[owner_idx] > 1, k / np.maximum(per[owner_idx] - 1, 1), 0.5)
        along = -span / 2 + frac * span
        radii = half_w[owner_idx]
    else:
        slice_m = (length / per)[owner_idx]
        along = -length[owner_idx] / 2 + slice_m * (k + 0.5)
        radii = np.hypot(half_w[owner_idx], slice_m / 2)
    cos_yaw, sin_yaw = np.cos(yaw), np.sin(yaw)
    centres = np.empty((total, 2))
    centres[:, 0] = x[owner_idx] + along * cos_yaw[owner_idx]
    centres[:, 1] = y[owner_idx] + along * sin_yaw[owner_idx]
    vel = np.empty((total, 2))
    vel[:, 0] = (speed * cos_yaw)[owner_idx]
    vel[:, 1] = (speed * sin_yaw)[owner_idx]
    times = None if time_s is None else np.asarray(time_s, dtype=np.float64)[owner_idx]
    return Footprints(centres, radii, ids[owner_idx], vel, times)


@dataclass(frozen=True)
class BoxHit:
    """The first footprint a driver's swept box meets along its track."""

    gap_m: float
    """Distance it can still drive before touching it (inf: clear)."""
    owner: int
    """Actor id of what it meets (-1: clear)."""
    speed_along_mps: float
    """That actor's speed along the track there."""


def box_path_hits(
    track: np.ndarray,
    q: np.ndarray,
    half_length_m: float,
    half_width_m: float,
    feet: Footprints,
    self_id: int,
    speed_mps: float,
    margin_m: float = 0.0,
    ignore: np.ndarray | None = None,
    standing_margin_m: float | None = None,
) -> BoxHit:
    """Sweep a driver's box (centre poses ``track`` (K, 3) x, y, yaw at
    distances ``q`` (K,) ahead, ``q[0] = 0`` being where it is) against
    footprint circles, with ``margin_m`` to spare on every side
    (``standing_margin_m`` for circles of actors that stand still).

    The box follows the track's headings, so its corners swing out in a
    turn as the real car's do. Predicted circles count only where the
    driver arrives about when the other is predicted there; circles behind
    the driver and ``ignore`` ones (C,) are left out.
    """
    clear = BoxHit(math.inf, -1, 0.0)
    if len(feet.radii) == 0 or len(track) == 0:
        return clear
    cand = feet.owner != self_id
    if ignore is not None:
        cand &= ~ignore
    x0, y0, yaw0 = track[0]
    rel0 = feet.centres - (x0, y0)
    ahead0 = rel0[:, 0] * math.cos(yaw0) + rel0[:, 1] * math.sin(yaw0)
    cand &= ahead0 > -half_length_m
    reach = float(q[-1]) + half_length_m + 3.0
    cand &= rel0[:, 0] ** 2 + rel0[:, 1] ** 2 < reach * reach
    idx = np.flatnonzero(cand)
    if len(idx) == 0:
        return clear
    c = feet.centres[idx]
    r = feet.radii[idx]
    margin = np.full(len(idx), margin_m)
    if standing_margin_m is not None:
        still = np.hypot(*feet.velocity[idx].T) < 0.3
        margin[still] = standing_margin_m
    cos_t, sin_t = np.cos(track[:, 2])[:, None], np.sin(track[:, 2])[:, None]
    dx0 = c[None, :, 0] - track[:, 0:1]
    dy0 = c[None, :, 1] - track[:, 1:2]
    along = dx0 * cos_t + dy0 * sin_t  # (K, C)
    side = -dx0 * sin_t + dy0 * cos_t
    ex = np.maximum(np.abs(along) - half_length_m, 0.0)
    ey = np.maximum(np.abs(side) - half_width_m, 0.0)
    room = np.hypot(ex, ey) - r[None, :]  # box to circle, per pose
    # closer than the margin counts; an actor already inside the margin (the
    # box squeezes past it) counts only where the box would come closer to
    # it than it is now, and touching always does
    owners = feet.owner[idx]
    _, group = np.unique(owners, return_inverse=True)
    now = np.full(group.max() + 1, np.inf)
    np.minimum.at(now, group, room[0])
    ref = now[group][None, :]
    inside = (room < margin[None, :]) & ((room < ref - CLOSING_M) | (room < CLOSING_M))
    if feet.time_s is not None:
        t_c = feet.time_s[idx]
        arrive = q[:, None] / max(speed_mps, 1.5)
        inside &= (t_c[None, :] == 0.0) | (
            np.abs(arrive - t_c[None, :]) < PREDICTION_TOLERANCE_S
        )
    hit_any = inside.any(axis=0)
    if not hit_any.any():
        return clear
    first = np.argmax(inside, axis=0)  # first sample touching each circle
    cols = np.flatnonzero(hit_any)
    k = first[cols]
    prev = np.maximum(k - 1, 0)
    # from the last free pose, how far the box front is from the circle
    ahead = np.maximum(along[prev, cols] - half_length_m - r[cols] - margin[cols], 0.0)
    gap = np.where(k == 0, 0.0, np.minimum(q[prev] + ahead, q[k]))
    best = int(np.argmin(gap))
    col = cols[best]
    h = track[k[best], 2]
    vel = feet.velocity[idx[col]]
    return BoxHit(
        float(gap[best]),
        int(feet.owner[idx[col]]),
        float(vel[0] * math.cos(h) + vel[1] * math.sin(h)),
    )


def predict_along_lanes(
    table: LaneTable,
    ids: np.ndarray,
    lane: np.ndarray,
    s: np.ndarray,
    path: np.ndarray,
    speed: np.ndarray,
    length: np.ndarray,
    width: np.ndarray,
    horizons_s: Sequence[float] = PREDICTION_HORIZONS_S,
    cover_excess_m: float | None = None,
) -> Footprints:
    """Footprints of vehicles driving on at their speed along their lanes.

    ``path`` (n, D) holds each vehicle's upcoming lanes (-1 pads); a vehicle
    ``horizon`` seconds ahead stands ``speed * horizon`` further along them,
    heading along its lane there.
    """
    n = len(ids)
    if n == 0:
        return Footprints.empty()
    h = np.asarray(horizons_s, dtype=np.float64)
    on, s_on = table.along(lane, s, path, speed[:, None] * h[None, :])  # (n, H)
    p, yaw = table.pose(on.reshape(-1), s_on.reshape(-1))
    return predicted_footprints(
        ids, p[:, 0], p[:, 1], yaw, speed, length, width, h, cover_excess_m
    )


def predict_straight(
    ids: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    yaw: np.ndarray,
    speed: np.ndarray,
    length: np.ndarray,
    width: np.ndarray,
    horizons_s: Sequence[float] = PREDICTION_HORIZONS_S,
    cover_excess_m: float | None = None,
) -> Footprints:
    """Footprints of actors off the lane graph (walkers, cyclists) moving on
    in a straight line at their speed."""
    n = len(ids)
    if n == 0:
        return Footprints.empty()
    h = np.asarray(horizons_s, dtype=np.float64)
    dist = speed[:, None] * h[None, :]
    px = (x[:, None] + np.cos(yaw)[:, None] * dist).reshape(-1)
    py = (y[:, None] + np.sin(yaw)[:, None] * dist).reshape(-1)
    return predicted_footprints(
        ids, px, py, np.repeat(yaw, len(h)), speed, length, width, h, cover_excess_m
    )


def predicted_footprints(
    ids: np.ndarray,
    px: np.ndarray,
    py: np.ndarray,
    pyaw: np.ndarray,
    speed: np.ndarray,
    length: np.ndarray,
    width: np.ndarray,
    h: np.ndarray,
    cover_excess_m: float | None = None,
) -> Footprints:
    """Footprints of ``n`` actors at ``len(h)`` horizons each: poses ``px``,
    ``py``, ``pyaw`` row-major (actor, horizon); the per-actor values are
    repeated alongside.

    For callers that found the predicted poses themselves (NPC traffic
    looks up its own path poses and these in one go)."""

    def rep(a: np.ndarray) -> np.ndarray:
        return a.repeat(len(h))

    return footprints(
        rep(ids),
        px,
        py,
        pyaw,
        rep(speed),
        rep(length),
        rep(width),
        time_s=np.broadcast_to(h, (len(ids), len(h))).reshape(-1),
        cover_excess_m=cover_excess_m,
    )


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
        # contiguous columns: numpy buffers a strided operand of a broadcast
        dx = np.ascontiguousarray(centres[:, 0]) - origin[:, 0:1]
        dy = np.ascontiguousarray(centres[:, 1]) - origin[:, 1:2]
        # dx * dx + dy * dy, squared and summed in place (no more temporaries)
        dx *= dx
        dy *= dy
        dx += dy
        near = (dx < (reach * reach)[:, None]).ravel().nonzero()[0]
        # divmod of the flat indices: what np.nonzero gives, at a fraction of its cost
        return np.divmod(near, len(centres))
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
    # x and y apart, gathered with take (fancy indexing of rows costs far more)
    cx, cy = feet.centres[:, 0], feet.centres[:, 1]
    rx = cx.take(ci) - origin[:, 0].take(pi)
    ry = cy.take(ci) - origin[:, 1].take(pi)
    dist2 = rx * rx + ry * ry
    fwd = rx * np.cos(heading).take(pi) + ry * np.sin(heading).take(pi)
    keep = (
        (dist2 < (reach * reach)[pi]) & (fwd > -3.0) & (feet.owner[ci] != self_ids[pi])
    )
    if ignore is not None:
        keep &= ~ignore[pi, ci]
    pi, ci = pi[keep], ci[keep]
    if len(pi) == 0:
        return PathHits(q_hit, owner, speed_along)
    dx = samples[..., 0].take(pi, axis=0) - cx.take(ci)[:, None]  # (P, K)
    dy = samples[..., 1].take(pi, axis=0) - cy.take(ci)[:, None]
    d2 = dx * dx + dy * dy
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
