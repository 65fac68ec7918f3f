"""A constructed scene for the controllers: a straight road along +x with
the ego's lane centred on y = 0, boxes moving at constant velocity, and an
ideal planner that lays waypoints along the lane at a chosen speed.

The ego moves with the world's own actuation model (first-order steering
lag, throttle fading towards top speed, linear brake, drag; the kinematic
bicycle of ``services.driving.kinematics``), so closed-loop behaviour in
these tests is the behaviour the sim would show.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from schemas.common import ActorKind, NavCommand
from schemas.planner import Plan
from schemas.sim import LaneMarking, SensorFrame
from services.arbiter.tracking import Actuation
from services.driving.geometry import Polyline, to_local
from services.driving.kinematics import (
    EGO_LENGTH_M,
    EGO_WHEELBASE_M,
    EGO_WIDTH_M,
    EgoParams,
    bicycle_step,
)
from services.driving.road import Lane, Town

DT_S = 0.05


@dataclass
class Body:
    """A participant moving at constant velocity."""

    x: float
    y: float
    yaw: float
    v: float
    length: float = 4.5
    width: float = 1.9
    kind: ActorKind = ActorKind.VEHICLE

    def step(self, dt: float) -> None:
        self.x += self.v * math.cos(self.yaw) * dt
        self.y += self.v * math.sin(self.yaw) * dt


@dataclass
class Ego:
    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0
    v: float = 0.0
    delta: float = 0.0

    @property
    def front_x(self) -> float:
        return self.x + EGO_LENGTH_M / 2


@dataclass
class StraightRoad:
    """The scene; ``plan()`` is what a perfect planner would publish."""

    ego: Ego = field(default_factory=Ego)
    bodies: list[Body] = field(default_factory=list)
    plan_speed_mps: float = 8.0
    t: float = 0.0
    tick: int = 0

    def plan(
        self,
        *,
        red_light_prob: float = 0.0,
        stop_sign_prob: float = 0.0,
        stop_line_x: float | None = None,
        plan_speed_mps: float | None = None,
    ) -> Plan:
        e = self.ego
        v = self.plan_speed_mps if plan_speed_mps is None else plan_speed_mps
        ahead = e.x + v * 0.5 * np.arange(1, 9)
        world = np.column_stack((ahead, np.zeros(8)))
        wp = to_local(world, e.x, e.y, e.yaw).astype(np.float32)
        rows = []
        for b in self.bodies:
            local = to_local(np.array([[b.x, b.y]]), e.x, e.y, e.yaw)[0]
            if np.hypot(*local) > 40.0:
                continue
            rows.append(
                [
                    local[0],
                    local[1],
                    b.yaw - e.yaw,
                    b.v,
                    b.length,
                    b.width,
                    0.9,
                    int(b.kind),
                ]
            )
        objects = np.array(rows, np.float32).reshape(-1, 8)
        line = None
        if stop_line_x is not None and 0.0 <= stop_line_x - e.front_x <= 40.0:
            line = float(stop_line_x - e.front_x)
        return Plan(
            tick=self.tick,
            sim_time_s=self.t,
            waypoints_m=wp,
            objects=objects,
            red_light_prob=red_light_prob,
            stop_sign_prob=stop_sign_prob,
            junction_prob=0.0,
            stop_line_m=line,
            speed_mps=e.v,
            target_xy_m=[40.0, 0.0],
            command=NavCommand.LANE_FOLLOW,
            inference_ms=0.0,
        )

    def step(self, act: Actuation) -> None:
        e, p, dt = self.ego, EgoParams, DT_S
        e.delta += (act.steer * p.max_steer_rad - e.delta) * min(dt / p.steer_tau_s, 1)
        accel = (
            act.throttle * p.max_accel_mps2 * max(0.0, 1.0 - e.v / p.top_speed_mps)
            - act.brake * p.max_brake_mps2
            - p.drag_per_mps * e.v
        )
        if e.v <= 0.0 and accel < 0.0:
            accel = 0.0
        x, y, yaw, v = bicycle_step(
            np.array([e.x]),
            np.array([e.y]),
            np.array([e.yaw]),
            np.array([e.v]),
            np.array([e.delta]),
            np.array([accel]),
            EGO_WHEELBASE_M,
            dt,
        )
        e.x, e.y, e.yaw, e.v = float(x[0]), float(y[0]), float(yaw[0]), float(v[0])
        for b in self.bodies:
            b.step(dt)
        self.t = round(self.t + dt, 6)
        self.tick += 1

    def clearance_m(self, body: Body) -> float:
        """Gap between the ego's box (taken as aligned with x) and a body's box."""
        e = self.ego
        c, s = abs(math.cos(body.yaw)), abs(math.sin(body.yaw))
        hx = c * body.length / 2 + s * body.width / 2
        hy = s * body.length / 2 + c * body.width / 2
        dx = abs(body.x - e.x) - (EGO_LENGTH_M / 2 + hx)
        dy = abs(body.y - e.y) - (EGO_WIDTH_M / 2 + hy)
        if dx > 0 and dy > 0:
            return math.hypot(dx, dy)
        return max(dx, dy)


def straight_town(
    *, same_direction_right: bool = False, centre: LaneMarking = LaneMarking.DASHED
) -> Town:
    """A straight two-way road along +x (lane 0 along y = 0, lane 1 the other
    way along y = 3.5), optionally with a second lane of lane 0's direction
    on its right (lane 2 along y = -3.5)."""
    x = np.linspace(-60.0, 460.0, 53)
    width = 3.5

    def line(y: float, reverse: bool = False) -> Polyline:
        pts = np.column_stack((x, np.full_like(x, y)))
        return Polyline(pts[::-1] if reverse else pts)

    lanes = [
        Lane(
            0,
            0,
            line(0.0),
            width,
            13.9,
            left_id=1,
            left_same_direction=False,
            left_marking=centre,
            right_marking=LaneMarking.KERB,
        ),
        Lane(
            1,
            0,
            line(width, reverse=True),
            width,
            13.9,
            left_id=0,
            left_same_direction=False,
            left_marking=centre,
            right_marking=LaneMarking.KERB,
        ),
    ]
    if same_direction_right:
        lanes[0].right_id, lanes[0].right_same_direction = 2, True
        lanes[0].right_marking = LaneMarking.DASHED
        lanes[0].index = 1
        lanes.append(
            Lane(
                2,
                0,
                line(-width),
                width,
                13.9,
                left_id=0,
                left_same_direction=True,
                left_marking=LaneMarking.DASHED,
                right_marking=LaneMarking.KERB,
            )
        )
    return town_of_lanes("straight", lanes)


def town_of_lanes(name: str, lanes: list[Lane]) -> Town:
    """A town of these lanes alone along x in [-60, 460] (no roads, junction
    records, signals or surroundings)."""
    return Town(
        name=name,
        seed=0,
        nodes={"a": np.array([-60.0, 0.0]), "b": np.array([460.0, 0.0])},
        lanes=lanes,
        roads=[],
        junctions=[],
        signal_groups=[],
        stop_signs=[],
        crosswalks=[],
        sidewalks=[],
        buildings=[],
        walk_paths=[],
        parking_spots=[],
    )


def sensor_frame(road: StraightRoad, route_id: str = "straight") -> SensorFrame:
    """The SensorFrame of the scene's tick (exact GNSS, a straight route)."""
    e = road.ego
    return SensorFrame(
        tick=road.tick,
        sim_time_s=road.t,
        route_id=route_id,
        lidar_bev=np.zeros((3, 4, 4), np.uint8),
        bev_m_per_px=0.375,
        bev_ego_row_px=2,
        bev_ego_col_px=2,
        camera_front=np.zeros((4, 4), np.float32),
        camera_left=np.zeros((4, 4), np.float32),
        camera_right=np.zeros((4, 4), np.float32),
        camera_fov_deg=90.0,
        camera_yaws_deg=[0.0, 45.0, -45.0],
        speed_mps=e.v,
        gnss_x_m=e.x,
        gnss_y_m=e.y,
        compass_rad=e.yaw,
        route_xy_m=np.array([[-50.0, 0.0], [0.0, 0.0], [400.0, 0.0]], np.float32),
        route_commands=np.array([4, 4, 4], np.uint8),
    )
