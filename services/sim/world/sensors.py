"""The ego's sensors: 2D LiDAR rasterised to a BEV histogram, three RGB-D
camera strips, speedometer, GNSS and compass.

LiDAR and cameras cast rays against the edges of every footprint
(buildings, props, lamp posts, vehicles, pedestrians) in one vectorised
numpy computation, which is faster than pymunk's per-ray queries
(``research/sim.md`` §3). The BEV histogram follows TransFuser's layout
(``research/leaderboard.md`` §4) at 128 x 128 px and 0.375 m/px: 36 m
ahead, 12 m behind, 24 m to each side. Its channels:

0. obstacle hits of this sweep,
1. obstacle hits of the sweep ``history_ticks`` ago, re-projected into the
   current ego frame (so motion shows as the difference of 0 and 1),
2. ground intensity: a town raster of LiDAR ground returns in which lane
   paint is bright, asphalt medium and sidewalks dark, within 30 m.

Camera strips are 128 px wide with a 60-degree field of view, mounted at
0 and +/-60 degrees (together 180 degrees in front). Each pixel holds R, G,
B in [0, 1] and depth in metres. Signal lamps and stop signs sit on poles
above the traffic, so other vehicles do not hide them (buildings do); a
lamp is only seen from the direction it faces, and shows its colour; a
stop sign shows as red-white-red.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from schemas.sim import SignalState
from services.driving.road import Town
from services.sim.world.graphics import ground_raster

__all__ = ["CameraImage", "Scene", "SensorRig", "SensorSpec"]


@dataclass(frozen=True)
class SensorSpec:
    """Sensor layout and noise."""

    bev_px: int = 128
    bev_m_per_px: float = 0.375
    bev_ego_row_px: int = 96
    bev_ego_col_px: int = 64
    lidar_rays: int = 360
    lidar_range_m: float = 40.0
    lidar_noise_m: float = 0.03
    lidar_dropout: float = 0.02
    ground_range_m: float = 30.0
    history_ticks: int = 10
    camera_px: int = 128
    camera_fov_deg: float = 60.0
    camera_yaws_deg: tuple[float, float, float] = (0.0, 60.0, -60.0)
    camera_range_m: float = 60.0
    camera_forward_m: float = 1.0
    gnss_noise_m: float = 0.3
    compass_noise_rad: float = 0.01


SKY = np.array([0.55, 0.65, 0.80], np.float32)
LAMP_RGB = {
    SignalState.GREEN: np.array([0.1, 1.0, 0.2], np.float32),
    SignalState.YELLOW: np.array([1.0, 0.85, 0.0], np.float32),
    SignalState.RED: np.array([1.0, 0.05, 0.05], np.float32),
    SignalState.OFF: np.array([0.2, 0.2, 0.2], np.float32),
}
STOP_RED = np.array([0.85, 0.0, 0.1], np.float32)
STOP_WHITE = np.array([1.0, 1.0, 1.0], np.float32)
LAMP_VIEW_RAD = math.radians(60.0)
"""A lamp or sign is visible within this angle of the direction it faces."""
LAMP_RANGE_M = 60.0


@dataclass
class Scene:
    """Edges the rays can hit: (S, 4) segments with colour and a static flag.

    ``sides`` > 0 says the segments come as closed convex polygons of that
    many edges each, in order (footprints are boxes); then edges that face
    away from a viewpoint can be dropped before casting (:meth:`facing`).
    """

    segments: np.ndarray
    colours: np.ndarray
    static: np.ndarray
    sides: int = 0

    @staticmethod
    def boxes(corners: np.ndarray, colours: np.ndarray, static: bool) -> Scene:
        """Edges of (N, K, 2) convex polygons (each with one colour)."""
        if len(corners) == 0:
            return Scene(
                np.zeros((0, 4), np.float32),
                np.zeros((0, 3), np.float32),
                np.zeros(0, bool),
                int(corners.shape[1]) if corners.ndim == 3 else 0,
            )
        a = corners
        b = np.roll(corners, -1, axis=1)
        seg = np.concatenate((a, b), axis=-1).reshape(-1, 4).astype(np.float32)
        col = np.repeat(np.asarray(colours, np.float32), corners.shape[1], axis=0)
        return Scene(seg, col, np.full(len(seg), static), int(corners.shape[1]))

    @staticmethod
    def join(*parts: Scene) -> Scene:
        if not parts:
            return Scene(
                np.zeros((0, 4), np.float32),
                np.zeros((0, 3), np.float32),
                np.zeros(0, bool),
            )
        sides = {p.sides for p in parts}
        return Scene(
            np.concatenate([p.segments for p in parts]),
            np.concatenate([p.colours for p in parts]),
            np.concatenate([p.static for p in parts]),
            sides.pop() if len(sides) == 1 else 0,
        )

    def select(self, keep: np.ndarray) -> Scene:
        """The segments where ``keep`` holds (polygons stay whole if ``keep``
        is constant over each)."""
        return Scene(
            self.segments[keep], self.colours[keep], self.static[keep], self.sides
        )

    def facing(self, x: float, y: float) -> Scene:
        """Without the polygon edges that face away from (x, y).

        A ray from outside a convex polygon enters it through an edge that
        faces the ray's origin, so the first hit along every ray is the same
        with the other edges gone (about half of them). A polygon that holds
        the viewpoint keeps all its edges.
        """
        k = self.sides
        if k == 0 or len(self.segments) == 0:
            return self
        seg = self.segments.reshape(-1, k, 4)
        ax, ay = seg[:, :, 0], seg[:, :, 1]
        ex, ey = seg[:, :, 2] - ax, seg[:, :, 3] - ay
        cx = ax.mean(axis=1, keepdims=True)
        cy = ay.mean(axis=1, keepdims=True)
        view = ex * (np.float32(y) - ay) - ey * (np.float32(x) - ax)
        inner = ex * (cy - ay) - ey * (cx - ax)
        front = view * inner < 0.0
        front |= ~front.any(axis=1, keepdims=True)
        keep = front.reshape(-1)
        return Scene(self.segments[keep], self.colours[keep], self.static[keep])


@dataclass
class CameraImage:
    """One RGB-D strip: (W, 4) float32."""

    pixels: np.ndarray


def cast(
    origin: np.ndarray,
    angles: np.ndarray,
    seg: np.ndarray,
    max_range: float,
    static: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """First segment along each ray: distance, index (-1: none) and, when
    ``static`` flags are given, the distance to the first static segment."""
    n = len(angles)
    if len(seg) == 0:
        full = np.full(n, max_range, np.float32)
        return full, np.full(n, -1), (full.copy() if static is not None else None)
    ox, oy = float(origin[0]), float(origin[1])
    dx = np.cos(angles).astype(np.float32)[:, None]
    dy = np.sin(angles).astype(np.float32)[:, None]
    ax = seg[None, :, 0] - np.float32(ox)
    ay = seg[None, :, 1] - np.float32(oy)
    ex = (seg[:, 2] - seg[:, 0])[None, :]
    ey = (seg[:, 3] - seg[:, 1])[None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / (dx * ey - dy * ex)
        t = (ax * ey - ay * ex) * inv
        u = (ax * dy - ay * dx) * inv
    t[~((u >= 0.0) & (u <= 1.0) & (t > 0.05) & (t < max_range))] = np.inf
    idx = np.argmin(t, axis=1)
    best = t[np.arange(n), idx]
    hit = np.isfinite(best)
    dist = np.where(hit, best, max_range).astype(np.float32)
    static_dist = None
    if static is not None:
        if static.any():
            ts = t[:, static].min(axis=1)
            static_dist = np.where(np.isfinite(ts), ts, max_range).astype(np.float32)
        else:
            static_dist = np.full(n, max_range, np.float32)
    return dist, np.where(hit, idx, -1), static_dist


class SensorRig:
    """Produces the ego's sensor readings from the world's geometry."""

    def __init__(self, town: Town, spec: SensorSpec, rng: np.random.Generator) -> None:
        self.town = town
        self.spec = spec
        self.rng = rng
        self.ground, self.ground_origin = ground_raster(town, spec.bev_m_per_px)
        self._ground_flat = self.ground.reshape(-1)
        rows = np.arange(spec.bev_px)
        cols = np.arange(spec.bev_px)
        rr, cc = np.meshgrid(rows, cols, indexing="ij")
        # ego frame of each BEV pixel centre: x forward (up), y left
        self.bev_x = ((spec.bev_ego_row_px - rr - 0.5) * spec.bev_m_per_px).astype(
            np.float32
        )
        self.bev_y = ((spec.bev_ego_col_px - cc - 0.5) * spec.bev_m_per_px).astype(
            np.float32
        )
        self.ground_mask = np.hypot(self.bev_x, self.bev_y) <= spec.ground_range_m
        self.history: deque[np.ndarray] = deque(maxlen=spec.history_ticks + 1)
        self.ray_angles = np.linspace(
            -math.pi, math.pi, spec.lidar_rays, endpoint=False
        )
        half = math.radians(spec.camera_fov_deg) / 2
        self.cam_angles = np.linspace(half, -half, spec.camera_px)
        self._bev = np.zeros((3, spec.bev_px, spec.bev_px), np.uint8)
        poses = [lamp for g in town.signal_groups for lamp in g.lamps] + [
            s.sign for s in town.stop_signs
        ]
        self._device_pose = np.array(poses, float).reshape(-1, 3)
        """Lamps and stop signs: x, y, facing yaw."""
        self._device_group = np.array(
            [g.id for g in town.signal_groups for _ in g.lamps]
            + [-1] * len(town.stop_signs),
            dtype=np.int64,
        )
        """Signal group of each device (-1: a stop sign)."""

    def reset(self) -> None:
        self.history.clear()

    # -- LiDAR -----------------------------------------------------------------
    def lidar(self, x: float, y: float, yaw: float, scene: Scene) -> np.ndarray:
        """Hit points of one sweep, world frame (H, 2)."""
        spec = self.spec
        angles = self.ray_angles + yaw
        near = self.near_scene(scene, x, y, spec.lidar_range_m).facing(x, y)
        dist, idx, _ = cast(np.array([x, y]), angles, near.segments, spec.lidar_range_m)
        hit = idx >= 0
        keep = hit & (self.rng.random(len(angles)) > spec.lidar_dropout)
        d = dist[keep] + self.rng.normal(0.0, spec.lidar_noise_m, int(keep.sum()))
        a = angles[keep]
        return np.column_stack((x + d * np.cos(a), y + d * np.sin(a)))

    def _splat(
        self, channel: np.ndarray, pts: np.ndarray, x: float, y: float, yaw: float
    ) -> None:
        spec = self.spec
        channel[:] = 0
        if len(pts) == 0:
            return
        c, s = math.cos(yaw), math.sin(yaw)
        dx, dy = pts[:, 0] - x, pts[:, 1] - y
        ex = dx * c + dy * s
        ey = -dx * s + dy * c
        row = np.floor(spec.bev_ego_row_px - ex / spec.bev_m_per_px).astype(np.int64)
        col = np.floor(spec.bev_ego_col_px - ey / spec.bev_m_per_px).astype(np.int64)
        ok = (row >= 0) & (row < spec.bev_px) & (col >= 0) & (col < spec.bev_px)
        flat = row[ok] * spec.bev_px + col[ok]
        counts = np.bincount(flat, minlength=spec.bev_px * spec.bev_px)
        # TransFuser clips at 5 hits per pixel; a 2D sweep rarely exceeds 2
        channel.reshape(-1)[:] = np.minimum(counts * 128, 255).astype(np.uint8)

    def bev(self, x: float, y: float, yaw: float, scene: Scene) -> np.ndarray:
        """The (3, 128, 128) uint8 BEV histogram for the ego at (x, y, yaw)."""
        spec = self.spec
        hits = self.lidar(x, y, yaw, scene)
        self.history.append(hits)
        out = self._bev
        self._splat(out[0], hits, x, y, yaw)
        self._splat(out[1], self.history[0], x, y, yaw)
        c, s = math.cos(yaw), math.sin(yaw)
        res = spec.bev_m_per_px
        gx = ((self.bev_x * c - self.bev_y * s) + (x - self.ground_origin[0])) / res
        gy = ((self.bev_x * s + self.bev_y * c) + (y - self.ground_origin[1])) / res
        ix = gx.astype(np.int32)
        iy = gy.astype(np.int32)
        h, w = self.ground.shape
        ok = (gx >= 0) & (ix < w) & (gy >= 0) & (iy < h) & self.ground_mask
        flat = np.where(ok, iy * w + ix, 0)
        ground = self._ground_flat.take(flat)
        ground[~ok] = 0
        out[2] = ground
        return out.copy()

    # -- cameras -------------------------------------------------------------------
    def cameras(
        self, x: float, y: float, yaw: float, scene: Scene, signal_states: np.ndarray
    ) -> list[np.ndarray]:
        """Front, left and right strips, each (W, 4) float32."""
        spec = self.spec
        origin = np.array(
            [
                x + spec.camera_forward_m * math.cos(yaw),
                y + spec.camera_forward_m * math.sin(yaw),
            ]
        )
        near = self.near_scene(scene, origin[0], origin[1], spec.camera_range_m)
        near = near.facing(float(origin[0]), float(origin[1]))
        mounts = np.radians(np.array(spec.camera_yaws_deg))
        angles = (self.cam_angles[None, :] + (yaw + mounts)[:, None]).reshape(-1)
        dist, idx, static_depth = cast(
            origin, angles, near.segments, spec.camera_range_m, near.static
        )
        assert static_depth is not None
        hit = idx >= 0
        rgb = np.broadcast_to(SKY, (len(angles), 3)).copy()
        if hit.any():
            rgb = np.where(hit[:, None], near.colours[np.maximum(idx, 0)], SKY)
            seg = near.segments[np.maximum(idx, 0)]
            normal = (
                np.arctan2(seg[:, 3] - seg[:, 1], seg[:, 2] - seg[:, 0]) + math.pi / 2
            )
            shade = (0.55 + 0.45 * np.abs(np.cos(normal - angles))).astype(np.float32)
            rgb = np.where(hit[:, None], rgb * shade[:, None], rgb)
        w = spec.camera_px
        strips = []
        for k, mount in enumerate(mounts):
            pixels = np.empty((w, 4), np.float32)
            pixels[:, :3] = rgb[k * w : (k + 1) * w]
            pixels[:, 3] = dist[k * w : (k + 1) * w]
            self._overlay_devices(
                pixels,
                origin,
                yaw + float(mount),
                static_depth[k * w : (k + 1) * w],
                signal_states,
            )
            strips.append(pixels)
        return strips

    @staticmethod
    def near_scene(scene: Scene, x: float, y: float, radius: float) -> Scene:
        """The part of ``scene`` whose segments come within ``radius`` (box
        test; a polygon with one edge within is kept whole)."""
        seg = scene.segments
        if len(seg) == 0:
            return scene
        lo_x = np.minimum(seg[:, 0], seg[:, 2])
        hi_x = np.maximum(seg[:, 0], seg[:, 2])
        lo_y = np.minimum(seg[:, 1], seg[:, 3])
        hi_y = np.maximum(seg[:, 1], seg[:, 3])
        near = (
            (hi_x > x - radius)
            & (lo_x < x + radius)
            & (hi_y > y - radius)
            & (lo_y < y + radius)
        )
        if scene.sides:
            k = scene.sides
            near = np.repeat(near.reshape(-1, k).any(axis=1), k)
        return scene.select(near)

    def _overlay_devices(
        self,
        pixels: np.ndarray,
        origin: np.ndarray,
        axis: float,
        static_depth: np.ndarray,
        signal_states: np.ndarray,
    ) -> None:
        if len(self._device_pose) == 0:
            return
        half = math.radians(self.spec.camera_fov_deg) / 2
        w = self.spec.camera_px
        rel = self._device_pose[:, :2] - origin
        dist = np.hypot(rel[:, 0], rel[:, 1])
        bearing = np.arctan2(rel[:, 1], rel[:, 0])
        off_axis = (bearing - axis + math.pi) % (2 * math.pi) - math.pi
        facing = (self._device_pose[:, 2] - bearing + 2 * math.pi) % (
            2 * math.pi
        ) - math.pi
        seen = (
            (dist < LAMP_RANGE_M)
            & (dist > 1.0)
            & (np.abs(off_axis) <= half)
            & (np.abs(facing) <= LAMP_VIEW_RAD)
        )
        for k in np.flatnonzero(seen):
            group = self._device_group[k]
            if group >= 0:
                colour = LAMP_RGB[SignalState(int(signal_states[group]))]
                pattern = [colour, colour]
            else:
                pattern = [STOP_RED, STOP_WHITE, STOP_RED]
            d = float(dist[k])
            col = round((half - float(off_axis[k])) / (2 * half) * (w - 1))
            width = max(len(pattern), round(math.atan2(0.8, d) / (2 * half) * w))
            start = col - width // 2
            for j in range(width):
                c = start + j
                if 0 <= c < w and d < static_depth[c]:
                    pixels[c, :3] = pattern[
                        min(j * len(pattern) // width, len(pattern) - 1)
                    ]
                    pixels[c, 3] = d

    # -- proprioception ------------------------------------------------------------
    def gnss(self, x: float, y: float, yaw: float) -> tuple[float, float, float]:
        spec = self.spec
        return (
            float(x + self.rng.normal(0.0, spec.gnss_noise_m)),
            float(y + self.rng.normal(0.0, spec.gnss_noise_m)),
            float(
                (yaw + self.rng.normal(0.0, spec.compass_noise_rad) + math.pi)
                % (2 * math.pi)
                - math.pi
            ),
        )
