"""Plane geometry on numpy arrays: polylines, curves, polygons, frames.

Everything works on float64 (N, 2) arrays in metres; angles are radians
counter-clockwise from +x.
"""

from __future__ import annotations

import bisect
import math

import numpy as np

__all__ = [
    "Polyline",
    "bezier",
    "box_corners",
    "catmull_rom",
    "offset_polyline",
    "point_in_polygon",
    "polygon_area",
    "resample",
    "segment_distance",
    "to_local",
    "to_world",
    "wrap_angle",
]

Array = np.ndarray


def wrap_angle(angle: float | Array) -> float | Array:
    """Angle(s) wrapped into [-pi, pi)."""
    if isinstance(angle, float):
        # one angle: float arithmetic, the same IEEE operations as numpy's
        # (bit for bit) without the cost of an array
        return np.float64((angle + math.pi) % (2.0 * math.pi) - math.pi)
    return (np.asarray(angle) + math.pi) % (2.0 * math.pi) - math.pi


def cumulative_length(points: Array) -> Array:
    """Arc length at each vertex of a polyline (starts at 0)."""
    steps = np.linalg.norm(np.diff(points, axis=0), axis=1)
    return np.concatenate(([0.0], np.cumsum(steps)))


def resample(points: Array, step_m: float) -> Array:
    """The polyline resampled at (at most) ``step_m`` spacing, ends kept."""
    points = np.asarray(points, dtype=np.float64)
    keep = np.concatenate(
        ([True], np.linalg.norm(np.diff(points, axis=0), axis=1) > 1e-9)
    )
    points = points[keep]
    if len(points) < 2:
        raise ValueError("a polyline needs two distinct points")
    s = cumulative_length(points)
    count = max(2, math.ceil(s[-1] / step_m) + 1)
    samples = np.linspace(0.0, s[-1], count)
    return np.column_stack(
        (np.interp(samples, s, points[:, 0]), np.interp(samples, s, points[:, 1]))
    )


def catmull_rom(control: Array, step_m: float = 1.0) -> Array:
    """A smooth curve through ``control`` points (centripetal Catmull-Rom).

    The centripetal parametrisation never overshoots into loops or cusps,
    even when control points are unevenly spaced.
    """
    control = np.asarray(control, dtype=np.float64)
    if len(control) < 3:
        return resample(control, step_m)
    padded = np.vstack(
        (2 * control[0] - control[1], control, 2 * control[-1] - control[-2])
    )
    out = [control[:1]]
    for i in range(1, len(padded) - 2):
        p0, p1, p2, p3 = padded[i - 1 : i + 3]
        t0 = 0.0
        t1 = t0 + max(float(np.linalg.norm(p1 - p0)), 1e-6) ** 0.5
        t2 = t1 + max(float(np.linalg.norm(p2 - p1)), 1e-6) ** 0.5
        t3 = t2 + max(float(np.linalg.norm(p3 - p2)), 1e-6) ** 0.5
        n = max(2, math.ceil(float(np.linalg.norm(p2 - p1)) / (step_m / 2)) + 1)
        t = np.linspace(t1, t2, n)[1:, None]
        a1 = (t1 - t) / (t1 - t0) * p0 + (t - t0) / (t1 - t0) * p1
        a2 = (t2 - t) / (t2 - t1) * p1 + (t - t1) / (t2 - t1) * p2
        a3 = (t3 - t) / (t3 - t2) * p2 + (t - t2) / (t3 - t2) * p3
        b1 = (t2 - t) / (t2 - t0) * a1 + (t - t0) / (t2 - t0) * a2
        b2 = (t3 - t) / (t3 - t1) * a2 + (t - t1) / (t3 - t1) * a3
        out.append((t2 - t) / (t2 - t1) * b1 + (t - t1) / (t2 - t1) * b2)
    return resample(np.vstack(out), step_m)


def bezier(p0: Array, p1: Array, p2: Array, p3: Array, step_m: float = 0.5) -> Array:
    """A cubic Bezier curve sampled at about ``step_m``."""
    chord = float(np.linalg.norm(p3 - p0)) + float(np.linalg.norm(p2 - p1))
    n = max(4, math.ceil(chord / step_m) + 1)
    t = np.linspace(0.0, 1.0, n)[:, None]
    u = 1.0 - t
    curve = u**3 * p0 + 3 * u * u * t * p1 + 3 * u * t * t * p2 + t**3 * p3
    return resample(curve, step_m)


def headings(points: Array) -> Array:
    """Heading of a polyline at each vertex (central differences)."""
    d = np.gradient(points, axis=0)
    return np.arctan2(d[:, 1], d[:, 0])


def offset_polyline(points: Array, offset_m: float) -> Array:
    """The polyline shifted ``offset_m`` to its left (negative: right)."""
    h = headings(points)
    normal = np.column_stack((-np.sin(h), np.cos(h)))
    return points + offset_m * normal


def to_local(points: Array, x: float, y: float, yaw: float) -> Array:
    """World points into the frame at (x, y, yaw): x forward, y left."""
    c, s = math.cos(yaw), math.sin(yaw)
    d = np.asarray(points, dtype=np.float64) - (x, y)
    return np.column_stack(
        (d[..., 0] * c + d[..., 1] * s, -d[..., 0] * s + d[..., 1] * c)
    )


def to_world(points: Array, x: float, y: float, yaw: float) -> Array:
    """Points of the frame at (x, y, yaw) into the world."""
    c, s = math.cos(yaw), math.sin(yaw)
    p = np.asarray(points, dtype=np.float64)
    return np.column_stack(
        (x + p[..., 0] * c - p[..., 1] * s, y + p[..., 0] * s + p[..., 1] * c)
    )


def box_corners(x: Array, y: Array, yaw: Array, length: Array, width: Array) -> Array:
    """Corners (N, 4, 2) of oriented boxes, counter-clockwise from front-left."""
    x, y, yaw = np.atleast_1d(x), np.atleast_1d(y), np.atleast_1d(yaw)
    hl = np.atleast_1d(length) / 2.0
    hw = np.atleast_1d(width) / 2.0
    c, s = np.cos(yaw), np.sin(yaw)
    local = np.stack(
        (
            np.stack((hl, hw), -1),
            np.stack((-hl, hw), -1),
            np.stack((-hl, -hw), -1),
            np.stack((hl, -hw), -1),
        ),
        axis=1,
    )
    wx = x[:, None] + local[..., 0] * c[:, None] - local[..., 1] * s[:, None]
    wy = y[:, None] + local[..., 0] * s[:, None] + local[..., 1] * c[:, None]
    return np.stack((wx, wy), axis=-1)


def polygon_area(polygon: Array) -> float:
    """Signed area (positive when counter-clockwise)."""
    x, y = polygon[:, 0], polygon[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def point_in_polygon(points: Array, polygon: Array) -> Array:
    """Boolean mask of which points lie inside a simple polygon (even-odd)."""
    pts = np.atleast_2d(points)
    px, py = pts[:, 0:1], pts[:, 1:2]
    x0, y0 = polygon[:, 0], polygon[:, 1]
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    crosses = (y0 > py) != (y1 > py)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_at = x0 + (py - y0) * (x1 - x0) / (y1 - y0)
    inside = crosses & (px < x_at)
    return np.count_nonzero(inside, axis=1) % 2 == 1


def segment_distance(points: Array, a: Array, b: Array) -> tuple[Array, Array]:
    """Distance from each point to each segment, and the segment parameter.

    ``points`` (P, 2); ``a``, ``b`` (S, 2). Returns (P, S) distances and
    (P, S) parameters in [0, 1] of the closest point along each segment.
    """
    ab = b - a
    denom = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12)
    ap = points[:, None, :] - a[None, :, :]
    t = np.clip(np.einsum("psk,sk->ps", ap, ab) / denom, 0.0, 1.0)
    closest = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(points[:, None, :] - closest, axis=-1), t


class Polyline:
    """A polyline with arc length, for position/heading lookups and projection."""

    def __init__(self, points: Array) -> None:
        self.points = np.asarray(points, dtype=np.float64)
        if self.points.ndim != 2 or len(self.points) < 2:
            raise ValueError("a polyline needs at least two points")
        self.s = cumulative_length(self.points)
        seg = np.diff(self.points, axis=0)
        self._seg_heading = np.arctan2(seg[:, 1], seg[:, 0])
        self._s_list = self.s.tolist()
        self.heading = headings(self.points)

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def position(self, s: float | Array) -> Array:
        """Point(s) at arc length ``s`` (clamped to the ends)."""
        s = np.clip(s, 0.0, self.length)
        return np.stack(
            (
                np.interp(s, self.s, self.points[:, 0]),
                np.interp(s, self.s, self.points[:, 1]),
            ),
            axis=-1,
        )

    def heading_at(self, s: float | Array) -> float | Array:
        """Heading of the segment containing ``s``."""
        if isinstance(s, float):
            # one place (most calls): bisect finds what searchsorted would
            i = bisect.bisect_right(self._s_list, s) - 1
            return self._seg_heading[min(max(i, 0), len(self._seg_heading) - 1)]
        idx = np.clip(
            np.searchsorted(self.s, s, side="right") - 1, 0, len(self._seg_heading) - 1
        )
        return self._seg_heading[idx]

    def project(self, x: float, y: float) -> tuple[float, float]:
        """(arc length, signed lateral offset; left positive) of a point."""
        a, b = self.points[:-1], self.points[1:]
        dist, t = segment_distance(np.array([[x, y]]), a, b)
        i = int(np.argmin(dist[0]))
        seg = b[i] - a[i]
        s = float(self.s[i] + t[0, i] * np.linalg.norm(seg))
        cross = seg[0] * (y - a[i][1]) - seg[1] * (x - a[i][0])
        d = float(dist[0, i]) * (1.0 if cross >= 0 else -1.0)
        return s, d
