"""Top-down pictures of a town (and optionally a route) as PNG.

Lanes are drawn as asphalt with their paint (dashed, solid, double solid),
junctions, sidewalks, crosswalks, stop lines, buildings, signal lamps
(coloured by their state at ``t_s``), stop signs, and a route with its
scenario triggers. Used by ``lead sim render`` and the evaluation plots.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from schemas.sim import ActorKind, LaneMarking, SignalState
from services.driving.geometry import box_corners, offset_polyline
from services.driving.road import Town

__all__ = ["MODE_COLOURS", "SceneActor", "ground_raster", "render_scene", "render_town"]

_BG = (92, 118, 80)
_ASPHALT = (62, 62, 66)
_JUNCTION = (70, 70, 74)
_SIDEWALK = (168, 164, 156)
_BUILDING = (120, 96, 84)
_PAINT = (235, 235, 225)
_YELLOW = (230, 200, 60)
_LAMP = {
    SignalState.GREEN: (40, 220, 60),
    SignalState.YELLOW: (240, 200, 30),
    SignalState.RED: (235, 40, 40),
    SignalState.OFF: (90, 90, 90),
}
MODE_COLOURS = {
    "e2e": (40, 140, 255),
    "protective_stop": (255, 160, 0),
    "await_llm": (255, 90, 200),
    "slow_exec": (170, 60, 255),
    "safe_stop": (255, 30, 30),
    "expert": (0, 200, 220),
    "": (0, 200, 220),
}
"""Colour of the driven path by arbiter mode."""


class _Canvas:
    def __init__(
        self, bounds: tuple[float, float, float, float], px_per_m: float
    ) -> None:
        self.x0, self.y0, x1, y1 = bounds
        self.k = px_per_m
        self.w = math.ceil((x1 - self.x0) * px_per_m)
        self.h = math.ceil((y1 - self.y0) * px_per_m)
        self.image = Image.new("RGB", (self.w, self.h), _BG)
        self.draw = ImageDraw.Draw(self.image)

    def px(self, pts: np.ndarray) -> list[tuple[float, float]]:
        pts = np.atleast_2d(pts)
        u = (pts[:, 0] - self.x0) * self.k
        v = self.h - (pts[:, 1] - self.y0) * self.k
        return list(zip(u.tolist(), v.tolist(), strict=True))

    def polygon(
        self, pts: np.ndarray, fill: tuple, outline: tuple | None = None
    ) -> None:
        if len(pts) >= 3:
            self.draw.polygon(self.px(pts), fill=fill, outline=outline)

    def line(self, pts: np.ndarray, fill: tuple, width_m: float) -> None:
        if len(pts) >= 2:
            self.draw.line(
                self.px(pts),
                fill=fill,
                width=max(1, round(width_m * self.k)),
                joint="curve",
            )

    def dashed(
        self,
        pts: np.ndarray,
        fill: tuple,
        width_m: float,
        on_m: float = 3.0,
        off_m: float = 6.0,
    ) -> None:
        d = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        s = np.concatenate(([0.0], np.cumsum(d)))
        on = (s % (on_m + off_m)) < on_m
        start = None
        for i, flag in enumerate(on):
            if flag and start is None:
                start = i
            if (not flag or i == len(on) - 1) and start is not None:
                if i - start >= 1:
                    self.line(pts[start : i + 1], fill, width_m)
                start = None

    def text(
        self,
        uv: tuple[float, float],
        text: str,
        fill: tuple = (255, 255, 255),
        stroke_width: int = 2,
    ) -> None:
        """Outlined text at pixel position ``uv``."""
        self.draw.text(
            uv,
            text,
            fill=fill,
            font=ImageFont.load_default(),
            stroke_width=stroke_width,
            stroke_fill=(0, 0, 0),
        )

    def save(self, out: Path | str) -> Path:
        out = Path(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        self.image.save(out)
        return out

    def dot(
        self, p: np.ndarray, radius_m: float, fill: tuple, outline: tuple | None = None
    ) -> None:
        ((u, v),) = self.px(p)
        r = max(2.0, radius_m * self.k)
        self.draw.ellipse((u - r, v - r, u + r, v + r), fill=fill, outline=outline)


def render_town(
    town: Town,
    out: Path | str,
    *,
    route: np.ndarray | None = None,
    triggers: Sequence[tuple[np.ndarray, str]] = (),
    driven: np.ndarray | None = None,
    driven_modes: Sequence[str] | None = None,
    t_s: float = 0.0,
    px_per_m: float = 1.6,
    title: str | None = None,
    max_px: int = 2400,
    bounds: tuple[float, float, float, float] | None = None,
    connectors: bool = False,
) -> Path:
    """Draw ``town`` (plus a route, triggers, a driven path) into a PNG file."""
    bounds = bounds or town.bounds
    x0, y0, x1, y1 = bounds
    px_per_m = min(px_per_m, max_px / max(x1 - x0, y1 - y0))
    canvas = _Canvas(bounds, px_per_m)
    _draw_town(canvas, town)
    for group in town.signal_groups:
        colour = _LAMP[group.state_at(t_s)]
        for lamp in group.lamps:
            canvas.dot(lamp[:2], 1.3, colour, outline=(10, 10, 10))
    for stop in town.stop_signs:
        canvas.dot(stop.sign[:2], 1.3, (200, 0, 0), outline=(255, 255, 255))
    if route is not None:
        canvas.line(route, (40, 120, 255), 1.2)
        canvas.dot(route[0], 3.0, (40, 200, 255), outline=(0, 0, 0))
        canvas.dot(route[-1], 3.0, (255, 255, 255), outline=(0, 0, 0))
    if driven is not None and len(driven) >= 2:
        modes = list(driven_modes) if driven_modes is not None else [""] * len(driven)
        start = 0
        for i in range(1, len(driven) + 1):
            if i == len(driven) or modes[i] != modes[start]:
                canvas.line(
                    driven[max(start - 1, 0) : i],
                    MODE_COLOURS.get(modes[start], (255, 255, 255)),
                    0.8,
                )
                start = i
    for point, label in triggers:
        canvas.dot(point, 3.5, (255, 60, 180), outline=(0, 0, 0))
        ((u, v),) = canvas.px(point)
        canvas.text((u + 6, v - 6), label, (255, 255, 255), 2)
    for junction in town.junctions:
        ((u, v),) = canvas.px(junction.centre)
        canvas.text((u - 6, v - 5), junction.node, (255, 255, 0), 1)
    if title:
        canvas.text((10, 10), title, (255, 255, 255), 2)
    return canvas.save(out)


@dataclass(frozen=True)
class SceneActor:
    """One actor of a dynamic scene picture."""

    aid: int
    kind: ActorKind
    x: float
    y: float
    yaw: float
    speed_mps: float
    length: float
    width: float
    label: str = ""
    """Extra text (a flag, a prop's name)."""
    ego: bool = False


_KIND_FILL = {
    ActorKind.VEHICLE: (70, 130, 230),
    ActorKind.PEDESTRIAN: (240, 150, 60),
    ActorKind.BICYCLE: (60, 200, 230),
    ActorKind.STATIC: (255, 120, 0),
}


def render_scene(
    town: Town,
    out: Path | str,
    *,
    centre: tuple[float, float],
    actors: Sequence[SceneActor],
    signal_states: Sequence[int],
    route: np.ndarray | None = None,
    planned: np.ndarray | None = None,
    track: np.ndarray | None = None,
    lines: Sequence[str] = (),
    window_m: float = 120.0,
    px_per_m: float = 8.0,
) -> Path:
    """The dynamic scene around ``centre``: the town, every actor as a box
    with its id and speed, props, the signals as they stand, the route, the
    path the ego means to drive and the track it expects to drive, and a
    few lines of text (time, the driver's reason)."""
    half = window_m / 2
    bounds = (centre[0] - half, centre[1] - half, centre[0] + half, centre[1] + half)
    canvas = _Canvas(bounds, px_per_m)
    _draw_town(canvas, town)
    for group in town.signal_groups:
        state = (
            SignalState(int(signal_states[group.id]))
            if group.id < len(signal_states)
            else SignalState.OFF
        )
        for lamp in group.lamps:
            canvas.dot(lamp[:2], 0.8, _LAMP[state], outline=(10, 10, 10))
    for stop in town.stop_signs:
        canvas.dot(stop.sign[:2], 0.8, (200, 0, 0), outline=(255, 255, 255))
    if route is not None:
        canvas.line(route, (40, 120, 255), 0.5)
    if planned is not None and len(planned) >= 2:
        canvas.line(planned, (255, 255, 255), 0.25)
    if track is not None and len(track) >= 2:
        canvas.line(track[:, :2], (255, 60, 200), 0.2)
    for a in actors:
        corners = box_corners(a.x, a.y, a.yaw, a.length, a.width)[0]
        fill = (20, 220, 120) if a.ego else _KIND_FILL.get(a.kind, (200, 200, 200))
        canvas.polygon(corners, fill, outline=(0, 0, 0))
        nose = np.array([a.x, a.y]) + 0.5 * a.length * np.array(
            [math.cos(a.yaw), math.sin(a.yaw)]
        )
        if a.kind is not ActorKind.STATIC:
            canvas.line(np.array([[a.x, a.y], nose]), (0, 0, 0), 0.12)
        text = "ego" if a.ego else str(a.aid)
        if a.kind is not ActorKind.STATIC or a.ego:
            text += f" {a.speed_mps:.1f}"
        if a.label:
            text += f" {a.label}"
        ((u, v),) = canvas.px(np.array([a.x, a.y]))
        canvas.text((u + 6, v - 12), text, (255, 255, 255), 2)
    for k, line in enumerate(lines):
        canvas.text((10, 10 + 14 * k), line, (255, 255, 255), 2)
    return canvas.save(out)


def _draw_town(canvas: _Canvas, town: Town) -> None:
    """The static town: surfaces, parking bays, paint, crossings, buildings."""
    _draw_surfaces(canvas, town, _SIDEWALK, _JUNCTION, _ASPHALT)
    for x, y, yaw in town.parking_spots:
        c, s = math.cos(yaw), math.sin(yaw)
        d = np.array([c, s]) * 2.9
        p = np.array([x, y])
        canvas.line(np.array([p - d, p + d]), (80, 80, 86), 2.2)
    _draw_markings(canvas, town, _PAINT, _YELLOW, 0.15)
    _draw_crossings(canvas, town, _PAINT)
    for poly in town.buildings:
        canvas.polygon(poly, _BUILDING, outline=(70, 56, 50))


def _draw_surfaces(
    canvas: _Canvas, town: Town, sidewalk: Any, junction: Any, asphalt: Any
) -> None:
    """Sidewalks, junction areas and lane surfaces, in that order."""
    for poly in town.sidewalks:
        canvas.polygon(poly, sidewalk)
    for j in town.junctions:
        canvas.polygon(j.polygon, junction)
    for lane in town.lanes:
        pts = lane.centre.points
        left = offset_polyline(pts, lane.width_m / 2)
        right = offset_polyline(pts, -lane.width_m / 2)
        canvas.polygon(
            np.vstack((left, right[::-1])), junction if lane.is_connector else asphalt
        )


def _draw_markings(
    canvas: _Canvas, town: Town, paint: tuple, yellow: tuple, width_m: float
) -> None:
    """Lane paint: dashed, solid and double solid lines along driving lanes."""
    for lane in town.driving_lanes():
        pts = lane.centre.points
        for side, marking in ((1, lane.left_marking), (-1, lane.right_marking)):
            if (
                side == 1
                and lane.left_id >= 0
                and not lane.left_same_direction
                and lane.left_id < lane.id
            ):
                continue  # the shared centre line is drawn once
            edge = offset_polyline(pts, side * lane.width_m / 2)
            if marking is LaneMarking.DASHED:
                colour = paint if lane.left_same_direction or side == -1 else yellow
                canvas.dashed(edge, colour, width_m)
            elif marking in (LaneMarking.SOLID, LaneMarking.KERB):
                canvas.line(edge, paint, width_m)
            elif marking is LaneMarking.DOUBLE_SOLID:
                canvas.line(
                    offset_polyline(pts, side * (lane.width_m / 2 - 0.12)),
                    yellow,
                    width_m * 0.8,
                )
                canvas.line(
                    offset_polyline(pts, side * (lane.width_m / 2 + 0.12)),
                    yellow,
                    width_m * 0.8,
                )


def _draw_crossings(canvas: _Canvas, town: Town, paint: tuple) -> None:
    """Zebra stripes and stop lines."""
    for cw in town.crosswalks:
        a, b, c, d = cw.polygon
        across = b - a
        n = max(2, int(np.linalg.norm(across) / 1.0))
        for i in range(0, n, 2):
            t0, t1 = i / n, (i + 1) / n
            canvas.polygon(
                np.array(
                    [
                        a + across * t0,
                        a + across * t1,
                        d + (c - d) * t1,
                        d + (c - d) * t0,
                    ]
                ),
                paint,
            )
    for group in town.signal_groups:
        for line in group.stop_lines:
            canvas.line(line, paint, 0.5)
    for stop in town.stop_signs:
        canvas.line(stop.stop_line, paint, 0.5)


GROUND_OFFROAD = 14
GROUND_SIDEWALK = 40
GROUND_ASPHALT = 70
GROUND_PAINT = 255


def ground_raster(
    town: Town, m_per_px: float
) -> tuple[np.ndarray, tuple[float, float]]:
    """LiDAR ground intensity of the whole town: uint8 (rows, cols) and its
    world origin (x at column 0, y at the bottom row). Paint returns
    strongest, asphalt medium, sidewalks and kerbs weakly, grass least."""
    canvas = _Canvas(town.bounds, 1.0 / m_per_px)
    canvas.image = Image.new("L", (canvas.w, canvas.h), GROUND_OFFROAD)
    canvas.draw = ImageDraw.Draw(canvas.image)
    _draw_surfaces(canvas, town, GROUND_SIDEWALK, GROUND_ASPHALT, GROUND_ASPHALT)
    _draw_markings(canvas, town, GROUND_PAINT, GROUND_PAINT, max(0.15, m_per_px))
    _draw_crossings(canvas, town, GROUND_PAINT)
    return np.asarray(canvas.image, dtype=np.uint8)[::-1].copy(), (canvas.x0, canvas.y0)
