"""Constructed scenes of the stack's edge cases, as SceneQuery values.

Objects are written in the ego frame (x forward, y left, metres) the way
the fast system perceives them; the road comes from the HD map.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from schemas.common import ActorKind, NavCommand
from schemas.llm import (
    AdjacentLane,
    Decision,
    JunctionRule,
    LaneSide,
    RoadContext,
    SceneQuery,
)
from services.slow_llm.decisions import offered_decisions

ONCOMING_LEFT = [
    AdjacentLane(side=LaneSide.LEFT, offset=1, same_direction=False, crossable=True)
]
"""A two-way road with one lane each way and a dashed centre line."""
SAME_LEFT = [
    AdjacentLane(side=LaneSide.LEFT, offset=1, same_direction=True, crossable=True)
]
"""The right lane of a two-lane one-way road (or carriageway)."""
MIDDLE_OF_THREE = [
    AdjacentLane(side=LaneSide.LEFT, offset=1, same_direction=True, crossable=True),
    AdjacentLane(side=LaneSide.RIGHT, offset=1, same_direction=True, crossable=True),
]


def obj(
    x: float,
    y: float,
    *,
    yaw: float = 0.0,
    speed: float = 0.0,
    length: float = 4.6,
    width: float = 1.9,
    score: float = 0.9,
    kind: ActorKind = ActorKind.VEHICLE,
) -> list[float]:
    """One perceived object row (OBJECT_COLUMNS order)."""
    return [x, y, yaw, speed, length, width, score, float(kind)]


def pedestrian(x: float, y: float, **kw: float) -> list[float]:
    kw.setdefault("length", 0.6)
    kw.setdefault("width", 0.6)
    return obj(x, y, kind=ActorKind.PEDESTRIAN, **kw)  # type: ignore[arg-type]


def cone(x: float, y: float) -> list[float]:
    return obj(x, y, length=0.45, width=0.45, kind=ActorKind.STATIC)


def query(
    objects: Sequence[Sequence[float]],
    *,
    holder: int = 0,
    adjacent: list[AdjacentLane] | None = None,
    in_junction: bool = False,
    junction_m: float | None = None,
    red: float = 0.0,
    stop_sign: bool = False,
    signal: bool = False,
    lane_width_m: float = 3.5,
    lateral_offset_m: float = 0.0,
    heading_error_rad: float = 0.0,
    lane_index: int = 0,
    lane_count: int = 1,
    offered: list[Decision] | None = None,
    ego_speed: float = 0.0,
    stopped_for_s: float = 12.0,
    command: NavCommand = NavCommand.LANE_FOLLOW,
    command_m: float = 0.0,
    rule: JunctionRule = JunctionRule.NONE,
) -> SceneQuery:
    road = RoadContext(
        in_junction=in_junction,
        distance_to_junction_m=junction_m,
        adjacent=list(ONCOMING_LEFT if adjacent is None else adjacent),
        signal_ahead=signal,
        stop_sign_ahead=stop_sign,
        speed_limit_mps=13.9,
    )
    rows = np.array(objects, dtype=np.float32).reshape(-1, 8)
    holder_static = 0 <= holder < len(rows) and float(rows[holder, 3]) < 0.3
    if offered is None:
        offered = offered_decisions(
            road, lane_width_m=lane_width_m, holder_static=holder_static
        )
    return SceneQuery(
        tick=100,
        sim_time_s=5.0,
        request_id="q-1",
        offered=offered,
        ego_speed_mps=ego_speed,
        stopped_for_s=stopped_for_s,
        objects=rows,
        red_light_prob=red,
        stop_sign_prob=0.9 if stop_sign else 0.0,
        junction_prob=0.9 if in_junction else 0.0,
        road=road,
        lane_index=lane_index,
        lane_count=lane_count,
        lane_width_m=lane_width_m,
        lateral_offset_m=lateral_offset_m,
        heading_error_rad=heading_error_rad,
        next_command=command,
        next_command_distance_m=command_m,
        junction_rule=rule,
        holder_index=holder,
        deadline_s=10.0,
    )


BROKEN_DOWN = obj(9.0, 0.0)
"""A broken-down car standing in the ego lane, close ahead."""
ONCOMING_NEAR = obj(30.0, 3.5, yaw=math.pi, speed=8.0)
"""An oncoming car in the left lane, coming towards the ego."""
ONCOMING_FAR = obj(55.0, 3.5, yaw=math.pi, speed=9.0)
ONCOMING_PASSED = obj(-15.0, 3.5, yaw=math.pi, speed=8.0)
"""An oncoming car that has already gone by."""


def construction_zone(
    start_m: float = 10.0, length_m: float = 30.0
) -> list[list[float]]:
    """A barrier across the ego lane and a row of cones behind it."""
    rows = [
        obj(start_m, 0.0, yaw=math.pi / 2, length=2.8, width=0.4, kind=ActorKind.STATIC)
    ]
    rows += [cone(start_m + k, 0.0) for k in np.arange(4.0, length_m + 0.1, 4.0)]
    return rows
