"""World values <-> schema messages: the only module that knows both.

Also turns a received :class:`~schemas.sim.MapData` back into a
:class:`~services.driving.road.Town`, so the expert, the arbiter and the
scene encoder work on the same lane model as the world, in any process.
"""

from __future__ import annotations

import numpy as np

from schemas.sim import (
    ControlCommand,
    EgoTruth,
    EventKind,
    SensorFrame,
    SimEvent,
    WorldTruth,
)
from services.sim.world.world import (
    Control,
    SensorReading,
    TruthState,
    World,
    WorldEvent,
)

__all__ = [
    "control_of",
    "sensor_frame",
    "sim_event",
    "world_truth",
]


def _f32(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float32)


def sensor_frame(world: World, reading: SensorReading) -> SensorFrame:
    """The SensorFrame of the world's current tick."""
    spec = world.config.sensors
    front, left, right = reading.cameras
    x, y, yaw = reading.gnss
    return SensorFrame(
        tick=world.tick,
        sim_time_s=world.t,
        route_id=world.spec.id,
        lidar_bev=reading.bev,
        bev_m_per_px=spec.bev_m_per_px,
        bev_ego_row_px=spec.bev_ego_row_px,
        bev_ego_col_px=spec.bev_ego_col_px,
        camera_front=front,
        camera_left=left,
        camera_right=right,
        camera_fov_deg=spec.camera_fov_deg,
        camera_yaws_deg=list(spec.camera_yaws_deg),
        speed_mps=reading.speed_mps,
        gnss_x_m=x,
        gnss_y_m=y,
        compass_rad=yaw,
        route_xy_m=_f32(world.route.plan_xy),
        route_commands=np.ascontiguousarray(world.route.plan_commands, dtype=np.uint8),
    )


def world_truth(world: World, truth: TruthState) -> WorldTruth:
    """The WorldTruth of the world's current tick."""
    e = world.ego
    return WorldTruth(
        tick=world.tick,
        sim_time_s=world.t,
        route_id=world.spec.id,
        ego=EgoTruth(
            x_m=e.x,
            y_m=e.y,
            yaw_rad=e.yaw,
            speed_mps=e.v,
            steer=e.applied.steer,
            length_m=e.length,
            width_m=e.width,
            lane_id=truth.ego_lane,
        ),
        actor_ids=truth.ids,
        actor_kinds=truth.kinds,
        actor_states=truth.states,
        actor_lanes=truth.lanes,
        actor_lane_s=truth.lane_s,
        actor_next_lanes=truth.next_lanes,
        actor_flags=truth.flags,
        signal_states=truth.signal_states,
        route_lane_ids=np.array(world.route.lane_ids, np.int32),
        ego_lane_s=truth.ego_lane_s,
        route_progress_m=world.progress_m,
        route_length_m=world.route.length_m,
        scenarios_active=[s.id for s in world.scenarios if s.fired and not s.done],
    )


_EVENT_KIND = {
    "route_started": EventKind.ROUTE_STARTED,
    "route_ended": EventKind.ROUTE_ENDED,
    "infraction": EventKind.INFRACTION,
    "scenario_triggered": EventKind.SCENARIO_TRIGGERED,
    "late_control": EventKind.LATE_CONTROL,
    "watchdog_brake": EventKind.WATCHDOG_BRAKE,
}


def sim_event(world: World, event: WorldEvent) -> SimEvent:
    return SimEvent(
        tick=world.tick,
        sim_time_s=world.t,
        kind=_EVENT_KIND[event.kind],
        route_id=world.spec.id,
        message=event.message,
        infraction=event.infraction,
        x_m=event.x_m,
        y_m=event.y_m,
        detail=dict(event.detail),
    )


def control_of(command: ControlCommand) -> Control:
    return Control(steer=command.steer, throttle=command.throttle, brake=command.brake)
