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


_X0, _Y0, _X1, _Y1, _EX, _EY, _EX_AGAIN, _HIX, _HIY, _NLOX, _NLOY, _INNER = range(12)
"""Rows of an edge table: end points, direction (end - start; ex once more
after ey, so that both orders are slices), bounding box (the maxima and the
negated minima, so that all its tests are ``>``) and, for polygon edges,
the cross product that is positive on the side the polygon lies on when it
winds counter-clockwise (see :meth:`Scene.facing`)."""
_ROWS = _INNER + 1
_BOX_X = np.array([1.0, -1.0, -1.0, 1.0])
_BOX_Y = np.array([1.0, 1.0, -1.0, -1.0])
"""Signs of a box's half length and half width at its corners, counter-
clockwise from front-left (the order of ``box_corners``)."""
_NEXT_CORNER = np.array([1, 2, 3, 0])
_STOP_PATTERN = np.array([STOP_RED, STOP_WHITE, STOP_RED])
_LAMP_PATTERN = {state: np.array([rgb, rgb]) for state, rgb in LAMP_RGB.items()}
"""Colours across a device's width in a camera strip."""
_MARGIN_M = 10.0
"""The static scene and the devices near the ego are chosen this much wider
than asked, and chosen again once the ego is more than this less a metre
from where they were chosen."""


def _box_corners(
    x: np.ndarray, y: np.ndarray, yaw: np.ndarray, length: np.ndarray, width: np.ndarray
) -> np.ndarray:
    """(2, N, 4) corner x and y of oriented boxes, counter-clockwise from
    front-left: ``box_corners`` with the same arithmetic per corner."""
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    along = (length / 2.0)[:, None] * _BOX_X
    across = (width / 2.0)[:, None] * _BOX_Y
    corners = np.empty((2, len(x), 4))
    np.subtract(x[:, None] + along * c, across * s, out=corners[0])
    np.add(y[:, None] + along * s, across * c, out=corners[1])
    return corners


def _limits(x: float, y: float, radius: float, dtype: np.dtype) -> np.ndarray:
    """(4,): what an edge's (max x, max y, -min x, -min y) must exceed for
    it to come within ``radius`` of (x, y) as :meth:`SensorRig.near_scene`
    tests it (max x > x - radius, ...): numpy compares an array of
    ``dtype`` with a Python number rounded to ``dtype``, with a numpy float64
    exactly."""
    values = (x - radius, y - radius, -(x + radius), -(y + radius))
    if all(type(v) in (int, float) for v in values):
        return np.array(values, dtype)
    if all(type(v) is np.float64 for v in values):
        return np.array(values)
    return np.array([_above(v, dtype) for v in values], dtype)


def _above(value: float, dtype: np.dtype) -> np.generic:
    """The number ``t`` of ``dtype`` with ``a > t`` just where ``a > value``
    for arrays ``a`` of ``dtype``: numpy rounds a Python number to the
    array's dtype first, but compares with a numpy number exactly."""
    t = dtype.type(value)
    if type(value) not in (int, float) and t > value:
        t = np.nextafter(t, dtype.type(-np.inf))
    return t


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
    def oriented_boxes(
        x: np.ndarray,
        y: np.ndarray,
        yaw: np.ndarray,
        length: np.ndarray,
        width: np.ndarray,
        colours: np.ndarray,
        static: bool,
    ) -> Scene:
        """Edges of (N,) boxes centred at (x, y) and turned by ``yaw``.

        The same scene as ``Scene.boxes(box_corners(x, y, yaw, length,
        width), colours, static)`` in a few array operations: this runs for
        the actors near the ego every tick.
        """
        corners = _box_corners(x, y, yaw, length, width)
        seg = np.empty((len(x), 4, 4), np.float32)
        seg[:, :, 0], seg[:, :, 1] = corners
        seg[:, :, 2:] = seg[:, _NEXT_CORNER, :2]
        col = np.repeat(np.asarray(colours, np.float32), 4, axis=0)
        return Scene(seg.reshape(-1, 4), col, np.full(4 * len(x), static), 4)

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
        if self.sides == 0 or len(self.segments) == 0:
            return self
        edges = _Edges.of(self)
        keep = edges.front(np.array([[x, y]], np.float32))[0].reshape(-1)
        return Scene(self.segments[keep], self.colours[keep], self.static[keep])


class _Edges:
    """A scene's edges as the columns of one table (rows ``_X0`` ...
    ``_INNER``), so that each test on them is one array operation.

    Polygons are ``k`` consecutive edges; a scene without polygons
    (``sides`` 0) counts each edge as a polygon of its own (``k`` 1).
    """

    __slots__ = ("colours", "k", "rows", "sides", "static")

    def __init__(
        self, rows: np.ndarray, colours: np.ndarray, static: np.ndarray, sides: int
    ) -> None:
        self.rows = rows
        self.colours = colours
        self.static = static
        self.sides = sides
        self.k = sides or 1

    @staticmethod
    def of(scene: Scene) -> _Edges:
        rows = np.empty((_ROWS, len(scene.segments)), scene.segments.dtype)
        rows[:4] = scene.segments.T
        _Edges._derive(rows, scene.sides)
        return _Edges(rows, scene.colours, scene.static, scene.sides)

    @staticmethod
    def boxes(
        x: np.ndarray,
        y: np.ndarray,
        yaw: np.ndarray,
        length: np.ndarray,
        width: np.ndarray,
        colours: np.ndarray,
    ) -> _Edges:
        """The table of ``Scene.oriented_boxes(x, ..., colours, False)``."""
        n = len(x)
        rows = np.empty((_ROWS, 4 * n), np.float32)
        start = rows[_X0 : _Y0 + 1].reshape(2, n, 4)
        start[:] = _box_corners(x, y, yaw, length, width)
        rows[_X1 : _Y1 + 1].reshape(2, n, 4)[:] = start[:, :, _NEXT_CORNER]
        _Edges._derive(rows, 4)
        colours = np.repeat(np.asarray(colours, np.float32), 4, axis=0)
        return _Edges(rows, colours, np.zeros(4 * n, bool), 4)

    @staticmethod
    def _derive(rows: np.ndarray, sides: int) -> None:
        """Fills in the rows after the end points."""
        np.subtract(rows[_X1 : _Y1 + 1], rows[_X0 : _Y0 + 1], out=rows[_EX : _EY + 1])
        rows[_EX_AGAIN] = rows[_EX]
        np.maximum(rows[_X0 : _Y0 + 1], rows[_X1 : _Y1 + 1], out=rows[_HIX : _HIY + 1])
        np.minimum(
            rows[_X0 : _Y0 + 1], rows[_X1 : _Y1 + 1], out=rows[_NLOX : _NLOY + 1]
        )
        np.negative(rows[_NLOX : _NLOY + 1], out=rows[_NLOX : _NLOY + 1])
        if sides:
            # each polygon's centre at its edges, summed corner after corner
            # as the x.mean(axis=1) of Scene.facing always did
            start = rows[_X0 : _Y0 + 1].reshape(2, -1, sides)
            centre = np.add.reduce(start, axis=2, keepdims=True) / sides
            # ex * (cy - y0) - ey * (cx - x0)
            terms = rows[_EY : _EX_AGAIN + 1].reshape(2, -1, sides) * (centre - start)
            np.subtract(terms[1], terms[0], out=rows[_INNER].reshape(-1, sides))
        else:
            rows[_INNER] = 0.0

    @property
    def polygons(self) -> int:
        return self.rows.shape[1] // self.k

    def subset(self, polygons: np.ndarray) -> _Edges:
        """The polygons where the (P,) mask ``polygons`` holds."""
        keep = np.repeat(polygons, self.k)
        return _Edges(
            self.rows[:, keep], self.colours[keep], self.static[keep], self.sides
        )

    @staticmethod
    def join(first: _Edges, then: _Edges) -> _Edges:
        """Both tables, ``first``'s edges first (the two have equal sides)."""
        return _Edges(
            np.concatenate((first.rows, then.rows), axis=1),
            np.concatenate((first.colours, then.colours)),
            np.concatenate((first.static, then.static)),
            first.sides,
        )

    def near(self, *squares: tuple[float, float, float]) -> np.ndarray:
        """(len(squares), P): for each (x, y, radius) the polygons that
        :meth:`SensorRig.near_scene` keeps (hi_x > x - radius, lo_x < x +
        radius, ... compared as it does)."""
        box = self.rows[_HIX : _NLOY + 1]
        limits = np.stack([_limits(x, y, r, box.dtype) for x, y, r in squares])
        edge = np.logical_and.reduce(box > limits[:, :, None], axis=1)
        return np.logical_or.reduce(edge.reshape(len(squares), -1, self.k), axis=2)

    def front(self, views: np.ndarray) -> np.ndarray:
        """(V, P, k): the edges :meth:`Scene.facing` keeps for each of the
        (V, 2) float32 viewpoints."""
        if not self.sides:
            return np.ones((len(views), self.rows.shape[1], 1), bool)
        r = self.rows
        # ex * (y - y0) - ey * (x - x0)
        terms = r[_EY : _EX_AGAIN + 1] * (views[:, :, None] - r[_X0 : _Y0 + 1])
        view = terms[:, 1] - terms[:, 0]
        front = (view * r[_INNER] < 0.0).reshape(len(views), -1, self.k)
        front |= ~np.logical_or.reduce(front, axis=2, keepdims=True)
        return front

    @staticmethod
    def visible(near: np.ndarray, front: np.ndarray) -> np.ndarray:
        """Indices of the edges in ``front`` (P, k) of the ``near`` polygons."""
        return np.flatnonzero(front & near[:, None])


@dataclass
class _StaticCache:
    """The static scene's edge table and the part of it near a centre."""

    scene: Scene
    segments: np.ndarray
    edges: _Edges
    radius: float
    x: float = math.nan
    y: float = math.nan
    near: _Edges | None = None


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
    rows = np.empty((_ROWS, len(seg)), seg.dtype)
    rows[:4] = seg.T
    _Edges._derive(rows, 0)
    _, directions = _directions(angles)
    with np.errstate(divide="ignore", invalid="ignore"):
        dist, _hit, idx, static_dist = _first_hits(
            float(origin[0]), float(origin[1]), directions, rows, max_range, static
        )
    assert idx is not None
    return dist, idx, static_dist


def _directions(angles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(2, n) cosines and sines of ``angles``, and the (3, n) float32 cosines,
    sines and cosines again (the rays' directions in :func:`_first_hits`)."""
    trig = np.empty((3, len(angles)))
    np.cos(angles, out=trig[0])
    np.sin(angles, out=trig[1])
    trig[2] = trig[0]
    return trig[:2], trig.astype(np.float32)


_COUNTDOWN = [np.arange(s, 0, -1, dtype=np.uint8)[:, None] for s in range(256)]
"""s, s - 1, ..., 1 down a column, for each s < 256."""


def _first_hits(
    ox: float,
    oy: float,
    directions: np.ndarray,
    rows: np.ndarray,
    max_range: float,
    static: np.ndarray | None = None,
    with_index: bool = True,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Rays from (ox, oy) along the float32 ``directions`` (dx, dy, dx) against the
    edges of table ``rows``: distance to the first hit (``max_range``:
    none), whether there is one, the edge's index (-1: none; None unless
    ``with_index``) and, given ``static`` flags, the distance to the first
    static edge. Call it under ``np.errstate(divide="ignore",
    invalid="ignore")`` (edges parallel to a ray divide by zero).

    Per edge and ray, with a = start - origin, e = end - start and d the
    direction: t = (ax ey - ay ex) / (dx ey - dy ex) along the ray and
    u = (ax dy - ay dx) / (dx ey - dy ex) along the edge, each product
    rounded to float32 in this order. The arrays are (edges, rays), so that
    the long axis is the inner one, and the x and y terms of each cross
    product are computed together."""
    n, s = directions.shape[1], rows.shape[1]
    if s == 0:
        full = np.full(n, max_range, np.float32)
        return (
            full,
            np.zeros(n, bool),
            np.full(n, -1),
            full.copy() if static is not None else None,
        )
    a = rows[_X0 : _Y0 + 1] - np.array([[ox], [oy]], np.float32)
    e = rows[_EY : _EX_AGAIN + 1]  # ey, ex
    terms = e[:, :, None] * directions[:2, None, :]  # ey dx, ex dy
    inv = np.subtract(terms[0], terms[1], out=terms[0])
    np.divide(1.0, inv, out=inv)
    terms = a * e  # ax ey, ay ex
    t = (terms[0] - terms[1])[:, None] * inv
    terms = a[:, :, None] * directions[1:, None, :]  # ax dy, ay dx
    u = np.subtract(terms[0], terms[1], out=terms[0])
    u *= inv
    # hits beyond max_range are left in: a nearest one there means no hit
    ok = (u >= 0.0) & (u <= 1.0) & (t > 0.05)
    best = np.minimum.reduce(t, axis=0, where=ok, initial=np.inf)
    hit = best < max_range
    dist = np.where(hit, best, max_range).astype(np.float32, copy=False)
    idx = None
    if with_index and s < len(_COUNTDOWN):
        # the first edge at the nearest distance (what argmin finds), as
        # the largest of the countdown s, s - 1, ... over those edges
        nearest = (t == best) & ok
        last = np.maximum.reduce(nearest.view(np.uint8) * _COUNTDOWN[s], axis=0)
        idx = np.where(hit, np.subtract(s, last, dtype=np.intp), -1)
    elif with_index:
        idx = np.where(hit, np.where(ok, t, np.inf).argmin(axis=0), -1)
    static_dist = None
    if static is not None:
        m = np.count_nonzero(static)
        if static[:m].all():  # static edges first (as in a world's scene)
            t, ok = t[:m], ok[:m]
        else:
            t, ok = t[static], ok[static]
        first = np.minimum.reduce(t, axis=0, where=ok, initial=np.inf)
        static_dist = np.where(first < max_range, first, max_range)
        static_dist = static_dist.astype(np.float32, copy=False)
    return dist, hit, idx, static_dist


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
        # the rows and columns of the BEV where the ground channel can be lit
        in_rows = np.flatnonzero(self.ground_mask.any(axis=1))
        in_cols = np.flatnonzero(self.ground_mask.any(axis=0))
        self._ground_box = (
            (slice(in_rows[0], in_rows[-1] + 1), slice(in_cols[0], in_cols[-1] + 1))
            if len(in_rows)
            else (slice(0, 0), slice(0, 0))
        )
        self._ground_box_x = self.bev_x[self._ground_box].copy()
        self._ground_box_y = self.bev_y[self._ground_box].copy()
        self._ground_box_mask = self.ground_mask[self._ground_box]
        self.history: deque[np.ndarray] = deque(maxlen=spec.history_ticks + 1)
        """The hit points (2, H) of the latest sweeps."""
        self.ray_angles = np.linspace(
            -math.pi, math.pi, spec.lidar_rays, endpoint=False
        )
        half = math.radians(spec.camera_fov_deg) / 2
        self.cam_angles = np.linspace(half, -half, spec.camera_px)
        self._mounts = np.radians(np.array(spec.camera_yaws_deg))
        self._ego_px = np.array([[spec.bev_ego_row_px], [spec.bev_ego_col_px]], float)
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
        self._device_yaws: list[float] = self._device_pose[:, 2].tolist()
        self._device_groups: list[int] = self._device_group.tolist()
        self._devices_at = (math.nan, math.nan)
        self._devices_near = np.zeros(0, np.intp)
        self._pattern_at: dict[tuple[int, int], np.ndarray] = {}
        self._static: _StaticCache | None = None

    def reset(self) -> None:
        self.history.clear()

    def sense(
        self,
        x: float,
        y: float,
        yaw: float,
        static: Scene,
        static_radius: float,
        boxes: dict[str, np.ndarray],
        signal_states: np.ndarray,
    ) -> tuple[np.ndarray, list[np.ndarray]]:
        """The BEV (:meth:`bev`) and camera strips (:meth:`cameras`) in the
        scene ``Scene.join(near_scene(static, x, y, static_radius),
        Scene.oriented_boxes(**boxes, static=False))``: ``boxes`` holds the
        x, y, yaw, length, width and colours of the moving actors.

        The same readings as building that scene and calling both, but the
        static scene's edge table is kept from call to call (``static`` is
        taken as unchanging while it is the same object) and is narrowed
        down to the ego's surroundings only every few metres.
        """
        if static.sides != 4 or static.segments.dtype != np.float32:
            scene = Scene.join(
                self.near_scene(static, x, y, static_radius),
                Scene.oriented_boxes(**boxes, static=False),
            )
            return (
                self.bev(x, y, yaw, scene),
                self.cameras(x, y, yaw, scene, signal_states),
            )
        spec = self.spec
        near_static = self._static_near(static, x, y, static_radius)
        edges = _Edges.join(near_static, _Edges.boxes(**boxes))
        origin = self._camera_origin(x, y, yaw)
        in_scene, lidar_near, camera_near = edges.near(
            (x, y, static_radius),
            (x, y, spec.lidar_range_m),
            (origin[0], origin[1], spec.camera_range_m),
        )
        in_scene[near_static.polygons :] = True
        front = edges.front(np.array([[x, y], origin], np.float32))
        # take keeps the table row-major (rows[:, idx] comes out column-major,
        # so that each row of it strides through memory in _first_hits)
        lidar = edges.rows.take(edges.visible(in_scene & lidar_near, front[0]), axis=1)
        seen = edges.visible(in_scene & camera_near, front[1])
        camera = edges.rows.take(seen, axis=1)
        camera_angles = self._camera_angles(yaw)
        n = len(self.ray_angles)
        trig, directions = _directions(
            np.concatenate((self.ray_angles + yaw, camera_angles))
        )
        with np.errstate(divide="ignore", invalid="ignore"):
            sweep = _first_hits(
                x, y, directions[:, :n], lidar, spec.lidar_range_m, with_index=False
            )
            view = _first_hits(
                origin[0],
                origin[1],
                directions[:, n:],
                camera,
                spec.camera_range_m,
                edges.static[seen],
            )
        hits = self._hit_points(x, y, trig[:, :n], sweep[0], sweep[1])
        bev = self._bev_image(x, y, yaw, hits)
        strips = self._strips(
            yaw, origin, camera_angles, camera, edges.colours[seen], view, signal_states
        )
        return bev, strips

    def _static_near(self, static: Scene, x: float, y: float, radius: float) -> _Edges:
        """The polygons of ``static`` within ``radius`` + _MARGIN_M of a
        centre less than _MARGIN_M - 1 m from (x, y) in each axis, which
        hold all that come within ``radius`` of (x, y): what the box test
        keeps around (x, y) is a subset (the metre absorbs rounding)."""
        cache = self._static
        if (
            cache is None
            or cache.scene is not static
            or cache.segments is not static.segments
            or cache.radius != radius
        ):
            cache = _StaticCache(static, static.segments, _Edges.of(static), radius)
            self._static = cache
        reach = _MARGIN_M - 1.0
        if cache.near is None or abs(x - cache.x) > reach or abs(y - cache.y) > reach:
            cache.x, cache.y = float(x), float(y)
            (near,) = cache.edges.near((cache.x, cache.y, radius + _MARGIN_M))
            cache.near = cache.edges.subset(near)
        return cache.near

    # -- LiDAR -----------------------------------------------------------------
    def lidar(self, x: float, y: float, yaw: float, scene: Scene) -> np.ndarray:
        """Hit points of one sweep, world frame (H, 2)."""
        return np.ascontiguousarray(self._sweep(x, y, yaw, scene).T)

    def _sweep(self, x: float, y: float, yaw: float, scene: Scene) -> np.ndarray:
        """Hit points of one sweep, (2, H) world x and y."""
        spec = self.spec
        edges = _Edges.of(scene)
        (near,) = edges.near((x, y, spec.lidar_range_m))
        front = edges.front(np.array([[x, y]], np.float32))[0]
        rows = edges.rows.take(edges.visible(near, front), axis=1)
        trig, directions = _directions(self.ray_angles + yaw)
        with np.errstate(divide="ignore", invalid="ignore"):
            dist, hit, _, _ = _first_hits(
                x, y, directions, rows, spec.lidar_range_m, with_index=False
            )
        return self._hit_points(x, y, trig, dist, hit)

    def _hit_points(
        self, x: float, y: float, trig: np.ndarray, dist: np.ndarray, hit: np.ndarray
    ) -> np.ndarray:
        """(2, H) world x and y of the returns of the rays (cosines and sines
        ``trig``) that hit at ``dist``, less drop-outs and with range noise
        (the rig's rng)."""
        spec = self.spec
        keep = hit & (self.rng.random(len(hit)) > spec.lidar_dropout)
        d = dist[keep] + self.rng.normal(
            0.0, spec.lidar_noise_m, int(np.count_nonzero(keep))
        )
        # cos(angle) of the rays kept is their entry of cos(angles); compress
        # keeps the points row-major, as the arithmetic below wants them
        pts = trig.compress(keep, axis=1)
        pts *= d
        pts += np.array([[x], [y]])
        return pts

    def _splat(
        self,
        channels: np.ndarray,
        sweeps: tuple[np.ndarray, ...],
        x: float,
        y: float,
        yaw: float,
    ) -> None:
        """Each sweep's (2, H) hit points per pixel into its channel (one of
        ``channels``): 128 for one hit, 255 for more."""
        spec = self.spec
        px = spec.bev_px
        c, s = math.cos(yaw), math.sin(yaw)
        d = np.concatenate(sweeps, axis=1) - np.array([[x], [y]])
        # ego frame: forward dx * c + dy * s, left -dx * s + dy * c
        terms = d * np.array([[[c], [s]], [[-s], [c]]])
        ego = terms[:, 0] + terms[:, 1]
        pixel = np.floor(self._ego_px - ego / spec.bev_m_per_px).astype(np.int64)
        inside = pixel.view(np.uint64) < px  # negative ones wrap round too
        flat = pixel[0] * px + pixel[1]
        start = 0
        for k, sweep in enumerate(sweeps):
            flat[start : start + sweep.shape[1]] += k * px * px
            start += sweep.shape[1]
        flat = flat[np.logical_and.reduce(inside, axis=0)]
        counts = channels.reshape(-1)
        counts[:] = 0
        counts[flat] = 128
        # TransFuser clips at 5 hits per pixel; a 2D sweep rarely exceeds 2
        flat.sort()
        counts[flat[1:][flat[1:] == flat[:-1]]] = 255

    def bev(self, x: float, y: float, yaw: float, scene: Scene) -> np.ndarray:
        """The (3, 128, 128) uint8 BEV histogram for the ego at (x, y, yaw)."""
        return self._bev_image(x, y, yaw, self._sweep(x, y, yaw, scene))

    def _bev_image(
        self, x: float, y: float, yaw: float, hits: np.ndarray
    ) -> np.ndarray:
        """The BEV histogram of this sweep's ``hits`` (kept in the history)."""
        self.history.append(hits)
        out = self._bev
        self._splat(out[:2], (hits, self.history[0]), x, y, yaw)
        self._ground(out[2], x, y, yaw)
        return out.copy()

    def _ground(self, out: np.ndarray, x: float, y: float, yaw: float) -> None:
        """The ground channel: the town raster under the BEV within range."""
        spec = self.spec
        c, s = math.cos(yaw), math.sin(yaw)
        res = spec.bev_m_per_px
        h, w = self.ground.shape
        reach = spec.ground_range_m + 1.0
        gx0 = x - self.ground_origin[0]
        gy0 = y - self.ground_origin[1]
        if reach <= gx0 <= w * res - reach and reach <= gy0 <= h * res - reach:
            # every pixel within ground range lies inside the raster: no
            # bounds to test (the metre is far more than rounding can move)
            bx, by = self._ground_box_x, self._ground_box_y
            ix = (((bx * c - by * s) + gx0) / res).astype(np.int32)
            iy = (((bx * s + by * c) + gy0) / res).astype(np.int32)
            ground = self._ground_flat.take(iy * w + ix, mode="wrap")
            out[:] = 0
            np.multiply(ground, self._ground_box_mask, out=out[self._ground_box])
            return
        gx = ((self.bev_x * c - self.bev_y * s) + gx0) / res
        gy = ((self.bev_x * s + self.bev_y * c) + gy0) / res
        ix = gx.astype(np.int32)
        iy = gy.astype(np.int32)
        ok = (gx >= 0) & (ix < w) & (gy >= 0) & (iy < h) & self.ground_mask
        flat = np.where(ok, iy * w + ix, 0)
        ground = self._ground_flat.take(flat)
        ground[~ok] = 0
        out[:] = ground

    # -- cameras -------------------------------------------------------------------
    def cameras(
        self, x: float, y: float, yaw: float, scene: Scene, signal_states: np.ndarray
    ) -> list[np.ndarray]:
        """Front, left and right strips, each (W, 4) float32."""
        spec = self.spec
        origin = self._camera_origin(x, y, yaw)
        edges = _Edges.of(scene)
        (near,) = edges.near((origin[0], origin[1], spec.camera_range_m))
        seen = edges.visible(near, edges.front(np.array([origin], np.float32))[0])
        rows = edges.rows.take(seen, axis=1)
        angles = self._camera_angles(yaw)
        _, directions = _directions(angles)
        with np.errstate(divide="ignore", invalid="ignore"):
            view = _first_hits(
                origin[0],
                origin[1],
                directions,
                rows,
                spec.camera_range_m,
                edges.static[seen],
            )
        return self._strips(
            yaw, origin, angles, rows, edges.colours[seen], view, signal_states
        )

    def _camera_origin(self, x: float, y: float, yaw: float) -> np.ndarray:
        forward = self.spec.camera_forward_m
        return np.array([x + forward * math.cos(yaw), y + forward * math.sin(yaw)])

    def _camera_angles(self, yaw: float) -> np.ndarray:
        """The rays of the strips, one strip after another."""
        return (self.cam_angles[None, :] + (yaw + self._mounts)[:, None]).reshape(-1)

    def _strips(
        self,
        yaw: float,
        origin: np.ndarray,
        angles: np.ndarray,
        rows: np.ndarray,
        colours: np.ndarray,
        view: tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None],
        signal_states: np.ndarray,
    ) -> list[np.ndarray]:
        """The camera strips from what the rays at ``angles`` hit (``view``
        from :func:`_first_hits`) of the edges of table ``rows``."""
        dist, hit, idx, static_depth = view
        assert idx is not None and static_depth is not None
        pixels = np.empty((len(angles), 4), np.float32)
        if hit.any():
            edge = rows[_EX : _EY + 1].take(np.maximum(idx, 0), axis=1)
            normal = np.arctan2(edge[1], edge[0]) + math.pi / 2
            shade = (0.55 + 0.45 * np.abs(np.cos(normal - angles))).astype(np.float32)
            shade[~hit] = 1.0
            # misses (index -1) take the sky appended after the edges' colours
            rgb = np.concatenate((colours.T, SKY[:, None]), axis=1).take(idx, axis=1)
            pixels[:, :3] = (rgb * shade).T
        else:
            pixels[:, :3] = SKY
        pixels[:, 3] = dist
        axes = [yaw + float(mount) for mount in self._mounts]
        self._overlay_devices(pixels, origin, axes, static_depth, signal_states)
        w = self.spec.camera_px
        return [pixels[k * w : (k + 1) * w] for k in range(len(axes))]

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

    def _near_devices(self, x: float, y: float) -> np.ndarray:
        """Indices of the devices within LAMP_RANGE_M + _MARGIN_M of a centre
        less than _MARGIN_M - 1 m from (x, y), which hold all the devices
        within LAMP_RANGE_M of (x, y)."""
        cx, cy = self._devices_at
        if not math.hypot(x - cx, y - cy) <= _MARGIN_M - 1.0:
            self._devices_at = (float(x), float(y))
            pose = self._device_pose
            dist = np.hypot(pose[:, 0] - x, pose[:, 1] - y)
            self._devices_near = np.flatnonzero(dist < LAMP_RANGE_M + _MARGIN_M)
        return self._devices_near

    def _overlay_devices(
        self,
        pixels: np.ndarray,
        origin: np.ndarray,
        axes: list[float],
        static_depth: np.ndarray,
        signal_states: np.ndarray,
    ) -> None:
        """Paints the lamps and stop signs into the strips (one after another
        in ``pixels`` and ``static_depth``) of the cameras looking along
        ``axes``; only buildings and props (``static_depth``) hide them."""
        near = self._near_devices(origin[0], origin[1])
        if len(near) == 0:
            return
        half = math.radians(self.spec.camera_fov_deg) / 2
        w = self.spec.camera_px
        rel = self._device_pose[near, :2] - origin
        dists = np.hypot(rel[:, 0], rel[:, 1]).tolist()
        bearings = np.arctan2(rel[:, 1], rel[:, 0]).tolist()
        for k, d, bearing in zip(near.tolist(), dists, bearings, strict=True):
            facing = (self._device_yaws[k] - bearing + 2 * math.pi) % (
                2 * math.pi
            ) - math.pi
            if not (1.0 < d < LAMP_RANGE_M and abs(facing) <= LAMP_VIEW_RAD):
                continue
            group = self._device_groups[k]
            if group >= 0:
                pattern = _LAMP_PATTERN[SignalState(int(signal_states[group]))]
            else:
                pattern = _STOP_PATTERN
            width = max(len(pattern), round(math.atan2(0.8, d) / (2 * half) * w))
            for cam, axis in enumerate(axes):
                off_axis = (bearing - axis + math.pi) % (2 * math.pi) - math.pi
                if abs(off_axis) <= half:
                    col = round((half - off_axis) / (2 * half) * (w - 1))
                    self._paint(
                        pixels,
                        static_depth,
                        cam * w,
                        col - width // 2,
                        pattern,
                        width,
                        d,
                    )

    def _paint(
        self,
        pixels: np.ndarray,
        static_depth: np.ndarray,
        strip: int,
        start: int,
        pattern: np.ndarray,
        width: int,
        d: float,
    ) -> None:
        """A device ``width`` columns wide from column ``start`` of the strip
        that begins at row ``strip`` of ``pixels``, where it is in the strip
        and nearer than the static scene."""
        w = self.spec.camera_px
        j0, j1 = max(0, -start), min(width, w - start)
        if j0 >= j1:
            return
        key = (len(pattern), width)
        if key not in self._pattern_at:
            at = np.arange(width) * len(pattern) // width
            self._pattern_at[key] = np.minimum(at, len(pattern) - 1)
        colour = pattern[self._pattern_at[key][j0:j1]]
        cols = slice(strip + start + j0, strip + start + j1)
        shown = static_depth[cols] > np.float32(d)
        if shown.all():
            pixels[cols, :3] = colour
            pixels[cols, 3] = d
        else:
            at = np.flatnonzero(shown) + cols.start
            pixels[at, :3] = colour[shown]
            pixels[at, 3] = d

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
