"""The stack's messages as Foxglove well-known schemas (pure conversions).

Each function takes one of our messages (and a log time in nanoseconds)
and returns Foxglove message values, so a recording opens in Foxglove with
nothing to set up: the world and the HD map as ``SceneUpdate`` entities in
a ``world`` frame, the ego as a ``FrameTransform`` world -> ``ego`` and a
``PoseInFrame``, the planner's waypoints and detections as entities in the
``ego`` frame, the LiDAR BEV and the camera strips as ``RawImage``, sim
events and LLM decisions as ``Log``. Records with no well-known schema
(arbiter state, decision records, scalar readings) become JSON objects
with a JSON Schema (:func:`json_schema`).

Conventions: our world frame (x east, y north, yaw counter-clockwise) is
Foxglove's ``world`` frame with z up; the ego frame (x forward, y left) is
``ego``. Nothing here opens a session or touches the bus.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from foxglove.messages import (
    Color,
    CubePrimitive,
    FrameTransform,
    LinePrimitive,
    LinePrimitiveLineType,
    Log,
    LogLevel,
    Point3,
    Pose,
    PoseInFrame,
    Quaternion,
    RawImage,
    SceneEntity,
    SceneEntityDeletion,
    SceneEntityDeletionType,
    SceneUpdate,
    SpherePrimitive,
    Timestamp,
    Vector3,
)
from pydantic import BaseModel

from schemas.arbiter import DecisionRecord
from schemas.common import ActorFlag, ActorKind, SignalState
from schemas.planner import OBJECT_COLUMNS, Plan
from schemas.sim import (
    ACTOR_COLUMNS,
    EventKind,
    LaneMarking,
    MapData,
    SensorFrame,
    SimEvent,
    WorldTruth,
)

__all__ = [
    "EGO_FRAME",
    "WORLD_FRAME",
    "SignalLamps",
    "actor_scene",
    "bev_image",
    "camera_image",
    "decision_log",
    "ego_pose",
    "ego_state",
    "ego_transform",
    "event_log",
    "infraction_scene",
    "json_schema",
    "jsonable",
    "map_scene",
    "plan_flags",
    "plan_scene",
    "route_scene",
    "sensor_state",
    "signal_scene",
    "simplify",
    "stamp",
]

WORLD_FRAME = "world"
EGO_FRAME = "ego"

if ACTOR_COLUMNS != ("x_m", "y_m", "yaw_rad", "speed_mps", "length_m", "width_m"):
    raise ImportError("services.viz.scene reads actor rows by the old column order")
_OX, _OY, _OYAW, _OLEN, _OWID, _OSCORE, _OKIND = (
    OBJECT_COLUMNS.index(c)
    for c in ("x_m", "y_m", "yaw_rad", "length_m", "width_m", "score", "kind")
)

HEIGHT_M = {
    ActorKind.VEHICLE: 1.5,
    ActorKind.PEDESTRIAN: 1.8,
    ActorKind.BICYCLE: 1.7,
    ActorKind.STATIC: 1.0,
}
"""Box height of each participant class (the world is 2D)."""

EGO_HEIGHT_M = 1.5
LAMP_HEIGHT_M = 4.0
LAMP_SIZE_M = 0.8


def _rgba(r: float, g: float, b: float, a: float = 1.0) -> Color:
    return Color(r=r, g=g, b=b, a=a)


KIND_RGBA = {
    ActorKind.VEHICLE: (0.25, 0.45, 0.95, 0.9),
    ActorKind.PEDESTRIAN: (1.0, 0.85, 0.1, 0.95),
    ActorKind.BICYCLE: (0.85, 0.3, 0.9, 0.95),
    ActorKind.STATIC: (1.0, 0.5, 0.1, 0.9),
}
UNKNOWN_RGBA = (0.6, 0.6, 0.6, 0.9)
HAZARD_RGBA = (0.95, 0.15, 0.15, 0.9)
"""A broken-down or double-parked vehicle (hazard lights on)."""
EGO_RGBA = (0.1, 0.85, 0.35, 1.0)
SIGNAL_RGBA = {
    SignalState.GREEN: (0.1, 1.0, 0.2, 1.0),
    SignalState.YELLOW: (1.0, 0.85, 0.0, 1.0),
    SignalState.RED: (1.0, 0.05, 0.05, 1.0),
    SignalState.OFF: (0.25, 0.25, 0.25, 1.0),
}
MARKING_RGBA = {
    LaneMarking.DASHED: (0.75, 0.75, 0.75, 0.8),
    LaneMarking.SOLID: (1.0, 1.0, 1.0, 0.95),
    LaneMarking.DOUBLE_SOLID: (1.0, 0.85, 0.2, 0.95),
    LaneMarking.KERB: (0.55, 0.55, 0.6, 1.0),
}
LANE_CENTRE_RGBA = (0.35, 0.35, 0.4, 0.6)
CONNECTOR_RGBA = (0.3, 0.3, 0.45, 0.35)
JUNCTION_RGBA = (0.5, 0.5, 0.7, 0.6)
CROSSWALK_RGBA = (0.9, 0.9, 0.9, 0.7)
STOP_LINE_RGBA = (0.95, 0.1, 0.1, 0.9)
BUILDING_RGBA = (0.55, 0.45, 0.35, 0.9)
SIDEWALK_RGBA = (0.45, 0.45, 0.45, 0.5)
ROUTE_RGBA = (0.1, 0.9, 0.4, 0.35)
WAYPOINT_RGBA = (0.1, 0.95, 1.0, 1.0)
TARGET_RGBA = (1.0, 0.2, 0.8, 1.0)
INFRACTION_RGBA = (1.0, 0.0, 0.0, 0.8)


# -- small values --------------------------------------------------------------
def stamp(ns: int) -> Timestamp:
    """A Foxglove timestamp from nanoseconds."""
    sec, nsec = divmod(int(ns), 1_000_000_000)
    return Timestamp(sec, nsec)


def _yaw(yaw_rad: float) -> Quaternion:
    half = 0.5 * float(yaw_rad)
    return Quaternion(x=0.0, y=0.0, z=math.sin(half), w=math.cos(half))


def _pose(x: float, y: float, z: float = 0.0, yaw_rad: float = 0.0) -> Pose:
    return Pose(
        position=Vector3(x=float(x), y=float(y), z=float(z)), orientation=_yaw(yaw_rad)
    )


def _points(xy: np.ndarray, z_m: float = 0.0) -> list[Point3]:
    z = float(z_m)
    return [Point3(x=x, y=y, z=z) for x, y in np.asarray(xy, np.float64).tolist()]


def _delete_all(ts: Timestamp) -> list[SceneEntityDeletion]:
    return [SceneEntityDeletion(timestamp=ts, type=SceneEntityDeletionType.All)]


def _box(
    x: float,
    y: float,
    yaw: float,
    length: float,
    width: float,
    height: float,
    rgba: tuple[float, float, float, float],
) -> CubePrimitive:
    return CubePrimitive(
        pose=_pose(x, y, 0.5 * height, yaw),
        size=Vector3(x=float(length), y=float(width), z=float(height)),
        color=_rgba(*rgba),
    )


def _kind(code: int) -> ActorKind | None:
    try:
        return ActorKind(int(code))
    except ValueError:
        return None


# -- the ego -------------------------------------------------------------------
def ego_transform(truth: WorldTruth, ns: int) -> FrameTransform:
    """world -> ego: where the ego is (the parent of everything the ego sees)."""
    e = truth.ego
    return FrameTransform(
        timestamp=stamp(ns),
        parent_frame_id=WORLD_FRAME,
        child_frame_id=EGO_FRAME,
        translation=Vector3(x=e.x_m, y=e.y_m, z=0.0),
        rotation=_yaw(e.yaw_rad),
    )


def ego_pose(truth: WorldTruth, ns: int) -> PoseInFrame:
    """The ego's true pose in the world frame."""
    e = truth.ego
    return PoseInFrame(
        timestamp=stamp(ns),
        frame_id=WORLD_FRAME,
        pose=_pose(e.x_m, e.y_m, 0.0, e.yaw_rad),
    )


def ego_state(truth: WorldTruth) -> dict[str, Any]:
    """Scalar ego and route figures of one tick, for plots."""
    e = truth.ego
    length = truth.route_length_m
    return {
        "tick": truth.tick,
        "sim_time_s": truth.sim_time_s,
        "route_id": truth.route_id,
        "speed_mps": e.speed_mps,
        "steer": e.steer,
        "lane_id": e.lane_id,
        "route_progress_m": truth.route_progress_m,
        "route_length_m": length,
        "route_progress_pct": 100.0 * truth.route_progress_m / length
        if length > 0
        else 0.0,
        "actors": len(truth.actor_ids),
        "scenarios_active": list(truth.scenarios_active),
    }


# -- the world -----------------------------------------------------------------
def _actor_style(code: int, flags: int) -> tuple[str, Color, float]:
    """Entity name prefix, colour and box height of an actor."""
    kind = _kind(code)
    rgba = KIND_RGBA.get(kind, UNKNOWN_RGBA) if kind else UNKNOWN_RGBA
    if flags & ActorFlag.HAZARD:
        rgba = HAZARD_RGBA
    name = kind.name.lower() if kind else "actor"
    return name, _rgba(*rgba), HEIGHT_M.get(kind, 1.5) if kind else 1.5


def actor_scene(truth: WorldTruth, ns: int) -> SceneUpdate:
    """Every participant (and the ego) as a box named by its class and id.

    The update first deletes the previous tick's entities, so actors that
    left the world vanish from the scene too. This runs every tick, so
    colours and sizes are built once per distinct value.
    """
    ts = stamp(ns)
    e = truth.ego
    entities = [
        SceneEntity(
            timestamp=ts,
            frame_id=WORLD_FRAME,
            id="ego",
            cubes=[
                _box(
                    e.x_m,
                    e.y_m,
                    e.yaw_rad,
                    e.length_m,
                    e.width_m,
                    EGO_HEIGHT_M,
                    EGO_RGBA,
                )
            ],
        )
    ]
    styles: dict[tuple[int, int], tuple[str, Color, float]] = {}
    sizes: dict[tuple[float, float, float], Vector3] = {}
    for ident, code, flags, (x, y, yaw, _, length, width) in zip(
        truth.actor_ids.tolist(),
        truth.actor_kinds.tolist(),
        truth.actor_flags.tolist(),
        truth.actor_states.tolist(),
        strict=True,
    ):
        style = styles.get((code, flags))
        if style is None:
            style = styles[(code, flags)] = _actor_style(code, flags)
        name, color, height = style
        size = sizes.get((length, width, height))
        if size is None:
            size = sizes[(length, width, height)] = Vector3(x=length, y=width, z=height)
        half = 0.5 * yaw
        cube = CubePrimitive(
            pose=Pose(
                position=Vector3(x=x, y=y, z=0.5 * height),
                orientation=Quaternion(z=math.sin(half), w=math.cos(half)),
            ),
            size=size,
            color=color,
        )
        entities.append(
            SceneEntity(
                timestamp=ts, frame_id=WORLD_FRAME, id=f"{name}/{ident}", cubes=[cube]
            )
        )
    return SceneUpdate(deletions=_delete_all(ts), entities=entities)


@dataclass(frozen=True)
class SignalLamps:
    """Where each signal group's lamps and stop lines are (from the map).

    ``lamps[g]`` is an (N, 3) array of x, y, facing yaw; ``stop_lines[g]``
    an (M, 2, 2) array of segments; both indexed by signal group id.
    """

    lamps: dict[int, np.ndarray]
    stop_lines: dict[int, np.ndarray]

    @classmethod
    def of(cls, data: MapData) -> SignalLamps:
        return cls(
            lamps={g.id: np.asarray(g.lamps_m) for g in data.signal_groups},
            stop_lines={g.id: np.asarray(g.stop_lines_m) for g in data.signal_groups},
        )


def signal_scene(states: np.ndarray, lamps: SignalLamps, ns: int) -> SceneUpdate:
    """Signal lamps and their stop lines, coloured by each group's state.

    Sent when a colour changes (and when a route starts), not every tick.
    """
    ts = stamp(ns)
    codes = np.asarray(states).tolist()
    entities = []
    for group, posts in lamps.lamps.items():
        code = codes[group] if group < len(codes) else int(SignalState.OFF)
        try:
            state = SignalState(code)
        except ValueError:
            state = SignalState.OFF
        color = _rgba(*SIGNAL_RGBA[state])
        cubes = [
            CubePrimitive(
                pose=_pose(x, y, LAMP_HEIGHT_M, yaw),
                size=Vector3(x=LAMP_SIZE_M, y=LAMP_SIZE_M, z=2 * LAMP_SIZE_M),
                color=color,
            )
            for x, y, yaw in np.asarray(posts, np.float64).tolist()
        ]
        segments = lamps.stop_lines.get(group)
        lines = []
        if segments is not None and len(segments):
            lines.append(
                LinePrimitive(
                    type=LinePrimitiveLineType.LineList,
                    thickness=0.4,
                    points=_points(np.asarray(segments).reshape(-1, 2), 0.05),
                    color=color,
                )
            )
        entities.append(
            SceneEntity(
                timestamp=ts,
                frame_id=WORLD_FRAME,
                id=f"signal/{group}",
                cubes=cubes,
                lines=lines,
            )
        )
    return SceneUpdate(deletions=_delete_all(ts), entities=entities)


# -- the HD map ----------------------------------------------------------------
def _edges(centre: np.ndarray, half_width_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Left and right boundaries of a centre line offset by ``half_width_m``."""
    c = np.asarray(centre, np.float64)
    if len(c) < 2:
        return c, c
    tangent = np.gradient(c, axis=0)
    norm = np.linalg.norm(tangent, axis=1, keepdims=True)
    normal = np.column_stack((-tangent[:, 1], tangent[:, 0])) / np.maximum(norm, 1e-9)
    return c + half_width_m * normal, c - half_width_m * normal


MAP_TOLERANCE_M = 0.05
"""Largest distance a simplified map line strays from the map's polyline."""


def simplify(polyline: np.ndarray, tolerance_m: float = MAP_TOLERANCE_M) -> np.ndarray:
    """The polyline with the points dropped that lie within ``tolerance_m``
    of the chord between the kept ones (Ramer-Douglas-Peucker).

    The map's lines are sampled about every metre; most of them are
    straight, so this shrinks the map scene several times over.
    """
    p = np.asarray(polyline, np.float64)
    if len(p) < 3:
        return p
    keep = np.zeros(len(p), bool)
    keep[[0, -1]] = True
    stack = [(0, len(p) - 1)]
    while stack:
        a, b = stack.pop()
        if b - a < 2:
            continue
        chord = p[b] - p[a]
        length = math.hypot(*chord)
        rel = p[a + 1 : b] - p[a]
        if length < 1e-9:
            dist = np.hypot(rel[:, 0], rel[:, 1])
        else:
            dist = np.abs(chord[0] * rel[:, 1] - chord[1] * rel[:, 0]) / length
        i = int(np.argmax(dist))
        if dist[i] > tolerance_m:
            mid = a + 1 + i
            keep[mid] = True
            stack += [(a, mid), (mid, b)]
    return p[keep]


def _strips(
    polylines: Sequence[np.ndarray],
    rgba: tuple[float, float, float, float],
    thickness_m: float,
    *,
    closed: bool = False,
) -> list[LinePrimitive]:
    """One simplified line strip (or loop) per polyline, all of one colour."""
    color = _rgba(*rgba)
    kind = LinePrimitiveLineType.LineLoop if closed else LinePrimitiveLineType.LineStrip
    return [
        LinePrimitive(
            type=kind,
            thickness=thickness_m,
            points=_points(simplify(line), 0.02),
            color=color,
        )
        for line in polylines
        if len(line) >= 2
    ]


def map_scene(data: MapData, ns: int) -> SceneUpdate:
    """The HD map: lane centres and painted edges, junction areas,
    crosswalks, stop lines and signs, sidewalks and buildings (sent once per
    route). Each lane, edge and outline is one line strip or loop."""
    ts = stamp(ns)
    roads = [lane for lane in data.lanes if lane.junction_id < 0]
    connectors = [lane for lane in data.lanes if lane.junction_id >= 0]
    edges: list[LinePrimitive] = []
    for lane in roads:
        left, right = _edges(lane.centre_m, 0.5 * lane.width_m)
        for marking, line in ((lane.left_marking, left), (lane.right_marking, right)):
            if marking is not LaneMarking.NONE:
                edges += _strips([line], MARKING_RGBA[marking], 0.15)
    groups: dict[str, list[LinePrimitive]] = {
        "lanes": _strips([ln.centre_m for ln in roads], LANE_CENTRE_RGBA, 0.1)
        + _strips([ln.centre_m for ln in connectors], CONNECTOR_RGBA, 0.08),
        "markings": edges,
        "junctions": _strips(
            [j.polygon_m for j in data.junctions], JUNCTION_RGBA, 0.1, closed=True
        ),
        "crosswalks": _strips(
            [c.polygon_m for c in data.crosswalks], CROSSWALK_RGBA, 0.2, closed=True
        ),
        "stop_signs": _strips(
            [s.stop_line_m for s in data.stop_signs], STOP_LINE_RGBA, 0.4
        ),
        "sidewalks": _strips(
            [p.polygon_m for p in data.sidewalks], SIDEWALK_RGBA, 0.1, closed=True
        ),
        "buildings": _strips(
            [p.polygon_m for p in data.buildings], BUILDING_RGBA, 0.3, closed=True
        ),
    }
    signs = [
        _box(x, y, yaw, 0.2, 0.9, 2.5, STOP_LINE_RGBA)
        for x, y, yaw in (
            np.asarray(s.sign_m, np.float64).tolist() for s in data.stop_signs
        )
    ]
    entities = [
        SceneEntity(
            timestamp=ts,
            frame_id=WORLD_FRAME,
            id=f"map/{name}",
            lines=lines,
            cubes=signs if name == "stop_signs" else [],
        )
        for name, lines in groups.items()
    ]
    return SceneUpdate(deletions=_delete_all(ts), entities=entities)


def route_scene(route_lane_ids: Sequence[int], data: MapData, ns: int) -> SceneUpdate:
    """The lanes the route drives through, as one wide translucent band."""
    ts = stamp(ns)
    centres = {lane.id: lane.centre_m for lane in data.lanes}
    path = [centres[i] for i in route_lane_ids if i in centres]
    points = simplify(np.concatenate(path)) if path else np.zeros((0, 2))
    return SceneUpdate(
        deletions=_delete_all(ts),
        entities=[
            SceneEntity(
                timestamp=ts,
                frame_id=WORLD_FRAME,
                id="route",
                lines=[
                    LinePrimitive(
                        type=LinePrimitiveLineType.LineStrip,
                        thickness=1.2,
                        points=_points(points, 0.01),
                        color=_rgba(*ROUTE_RGBA),
                    )
                ],
            )
        ],
    )


# -- the fast system -----------------------------------------------------------
def plan_scene(plan: Plan, ns: int) -> SceneUpdate:
    """The plan in the ego frame: waypoints, the route target, detected objects
    (boxes coloured by class, opacity by detection score)."""
    ts = stamp(ns)
    waypoints = np.asarray(plan.waypoints_m, np.float64)
    path = np.vstack((np.zeros((1, 2)), waypoints)) if len(waypoints) else waypoints
    entities = [
        SceneEntity(
            timestamp=ts,
            frame_id=EGO_FRAME,
            id="plan/waypoints",
            lines=[
                LinePrimitive(
                    type=LinePrimitiveLineType.LineStrip,
                    thickness=0.25,
                    points=_points(path, 0.3),
                    color=_rgba(*WAYPOINT_RGBA),
                )
            ],
            spheres=[
                SpherePrimitive(
                    pose=_pose(x, y, 0.3),
                    size=Vector3(x=0.5, y=0.5, z=0.5),
                    color=_rgba(*WAYPOINT_RGBA),
                )
                for x, y in waypoints.tolist()
            ]
            + [
                SpherePrimitive(
                    pose=_pose(plan.target_xy_m[0], plan.target_xy_m[1], 0.3),
                    size=Vector3(x=0.9, y=0.9, z=0.9),
                    color=_rgba(*TARGET_RGBA),
                )
            ],
        )
    ]
    for i, row in enumerate(np.asarray(plan.objects, np.float64).tolist()):
        kind = _kind(round(row[_OKIND]))
        r, g, b, _ = KIND_RGBA.get(kind, UNKNOWN_RGBA) if kind else UNKNOWN_RGBA
        alpha = 0.2 + 0.6 * min(max(row[_OSCORE], 0.0), 1.0)
        entities.append(
            SceneEntity(
                timestamp=ts,
                frame_id=EGO_FRAME,
                id=f"plan/object/{i}",
                cubes=[
                    _box(
                        row[_OX],
                        row[_OY],
                        row[_OYAW],
                        max(row[_OLEN], 0.1),
                        max(row[_OWID], 0.1),
                        0.6 * (HEIGHT_M.get(kind, 1.5) if kind else 1.5),
                        (r, g, b, alpha),
                    )
                ],
            )
        )
    return SceneUpdate(deletions=_delete_all(ts), entities=entities)


def plan_flags(plan: Plan) -> dict[str, Any]:
    """The plan's scalar outputs, for plots."""
    return {
        "tick": plan.tick,
        "sim_time_s": plan.sim_time_s,
        "red_light_prob": plan.red_light_prob,
        "stop_sign_prob": plan.stop_sign_prob,
        "junction_prob": plan.junction_prob,
        "stop_line_m": plan.stop_line_m,
        "speed_mps": plan.speed_mps,
        "target_xy_m": list(plan.target_xy_m),
        "command": plan.command.name,
        "objects": len(plan.objects),
        "waypoints": len(plan.waypoints_m),
        "inference_ms": plan.inference_ms,
        "model_id": plan.model_id,
    }


# -- sensors -------------------------------------------------------------------
def bev_image(frame: SensorFrame, ns: int) -> RawImage:
    """The LiDAR BEV as an RGB picture, forward up.

    Ground returns (lane paint bright) are the grey background; hits of
    this sweep are yellow and those of the earlier sweep blue, so a moving
    obstacle shows a yellow front and a blue tail (white where both).
    """
    bev = np.asarray(frame.lidar_bev)
    if bev.ndim != 3 or bev.shape[0] < 1:
        raise ValueError(f"lidar_bev has shape {bev.shape}, not (channels, rows, cols)")
    now = bev[0]
    earlier = bev[1] if bev.shape[0] > 1 else np.zeros_like(now)
    ground = bev[2] // 2 if bev.shape[0] > 2 else np.zeros_like(now)
    rows, cols = now.shape
    rgb = np.empty((rows, cols, 3), np.uint8)
    np.maximum(ground, now, out=rgb[..., 0])
    rgb[..., 1] = rgb[..., 0]
    np.maximum(ground, earlier, out=rgb[..., 2])
    return RawImage(
        timestamp=stamp(ns),
        frame_id="lidar_bev",
        width=cols,
        height=rows,
        encoding="rgb8",
        step=3 * cols,
        data=rgb.tobytes(),
    )


CAMERA_COLOUR_ROWS = 48
CAMERA_DEPTH_ROWS = 16
CAMERA_DEPTH_RANGE_M = 60.0


def camera_image(frame: SensorFrame, ns: int) -> RawImage:
    """The three camera strips side by side as one panorama, left to right.

    The upper band is colour, the lower band depth (near is bright). The
    strips are ordered by mount yaw, left-most first.
    """
    strips = (frame.camera_front, frame.camera_left, frame.camera_right)
    order = sorted(range(3), key=lambda i: -frame.camera_yaws_deg[i])
    row = np.concatenate([np.asarray(strips[i], np.float32) for i in order])
    colour = (np.clip(row[:, :3], 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    near = 1.0 - np.clip(row[:, 3], 0.0, CAMERA_DEPTH_RANGE_M) / CAMERA_DEPTH_RANGE_M
    depth = np.repeat((near * 255.0 + 0.5).astype(np.uint8)[:, None], 3, axis=1)
    width = len(row)
    image = np.concatenate(
        (
            np.broadcast_to(colour, (CAMERA_COLOUR_ROWS, width, 3)),
            np.broadcast_to(depth, (CAMERA_DEPTH_ROWS, width, 3)),
        )
    )
    return RawImage(
        timestamp=stamp(ns),
        frame_id="cameras",
        width=width,
        height=CAMERA_COLOUR_ROWS + CAMERA_DEPTH_ROWS,
        encoding="rgb8",
        step=3 * width,
        data=image.tobytes(),
    )


def sensor_state(frame: SensorFrame) -> dict[str, Any]:
    """The scalar sensors (speedometer, GNSS, compass), for plots."""
    return {
        "tick": frame.tick,
        "sim_time_s": frame.sim_time_s,
        "speed_mps": frame.speed_mps,
        "gnss_x_m": frame.gnss_x_m,
        "gnss_y_m": frame.gnss_y_m,
        "compass_rad": frame.compass_rad,
    }


# -- events and decisions ------------------------------------------------------
EVENT_LEVEL = {
    EventKind.ROUTE_STARTED: LogLevel.Info,
    EventKind.ROUTE_ENDED: LogLevel.Info,
    EventKind.SCENARIO_TRIGGERED: LogLevel.Info,
    EventKind.INFRACTION: LogLevel.Error,
    EventKind.LATE_CONTROL: LogLevel.Warning,
    EventKind.WATCHDOG_BRAKE: LogLevel.Warning,
}


def event_log(event: SimEvent, ns: int) -> Log:
    """A sim event as a log line named ``sim``."""
    text = f"[{event.route_id}] {event.kind.value}: {event.message}"
    if event.infraction:
        text += f" ({event.infraction})"
    if event.detail:
        text += " " + " ".join(f"{k}={v}" for k, v in sorted(event.detail.items()))
    return Log(
        timestamp=stamp(ns),
        level=EVENT_LEVEL.get(event.kind, LogLevel.Info),
        message=text,
        name="sim",
    )


def infraction_scene(event: SimEvent, ns: int, index: int) -> SceneUpdate | None:
    """A lasting red marker where an infraction happened (None if unplaced)."""
    if event.kind is not EventKind.INFRACTION or event.x_m is None or event.y_m is None:
        return None
    ts = stamp(ns)
    return SceneUpdate(
        entities=[
            SceneEntity(
                timestamp=ts,
                frame_id=WORLD_FRAME,
                id=f"infraction/{index}",
                spheres=[
                    SpherePrimitive(
                        pose=_pose(event.x_m, event.y_m, 1.0),
                        size=Vector3(x=2.0, y=2.0, z=2.0),
                        color=_rgba(*INFRACTION_RGBA),
                    )
                ],
            )
        ]
    )


def decision_log(record: DecisionRecord, ns: int) -> Log:
    """An LLM decision with its three reasoning phases, named ``arbiter``."""
    r = record.reasoning
    parts = [
        f"decision {record.decision.value} (request {record.request_id}"
        + (f", worker {record.worker_id}" if record.worker_id else "")
        + f", {record.latency_s:.2f} s"
        + (", cached" if record.cache_hit else "")
        + ")",
        "offered: " + ", ".join(d.value for d in record.offered),
    ]
    if record.fallback_reason:
        parts.append(f"fallback: {record.fallback_reason}")
    if record.outcome:
        parts.append(f"outcome: {record.outcome}")
    parts += [
        f"perception: {r.perception}",
        f"feasibility: {r.feasibility}",
        f"decision: {r.decision}",
    ]
    return Log(
        timestamp=stamp(ns),
        level=LogLevel.Warning if record.fallback_reason else LogLevel.Info,
        message="\n".join(parts),
        name="arbiter",
    )


# -- JSON records --------------------------------------------------------------
def jsonable(value: Any) -> Any:
    """A message (or any value inside one) as plain JSON values.

    Arrays become nested lists (an object table becomes a list of rows) and
    enums their wire values.
    """
    if isinstance(value, BaseModel):
        return {k: jsonable(v) for k, v in value.__dict__.items()}
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def _inline(node: Any, defs: dict[str, Any]) -> Any:
    if isinstance(node, dict):
        ref = node.get("$ref")
        if isinstance(ref, str) and ref.startswith("#/$defs/"):
            target = defs[ref.removeprefix("#/$defs/")]
            return _inline(
                {**target, **{k: v for k, v in node.items() if k != "$ref"}}, defs
            )
        if set(node.get("properties", {})) == {"dtype", "shape", "data"}:
            return {"type": "array", "description": node.get("description", "")}
        return {k: _inline(v, defs) for k, v in node.items() if k != "$defs"}
    if isinstance(node, list):
        return [_inline(v, defs) for v in node]
    return node


def json_schema(model: type[BaseModel], title: str) -> dict[str, Any]:
    """A self-contained JSON Schema of a message (references inlined, arrays
    as JSON arrays), titled ``title``: Foxglove names the schema by it."""
    raw = model.model_json_schema()
    schema = _inline(raw, raw.get("$defs", {}))
    schema["title"] = title
    return schema
