"""The HD map on the wire: a :class:`~services.driving.road.Town` to a
:class:`~schemas.sim.MapData` message and back.

The arbiter, the scene encoder, the expert and the evaluator's plots all
rebuild the world's lane model from ``sim/map`` with :func:`town_from_map`;
nothing here needs the world, pymunk or an image library.
"""

from __future__ import annotations

import numpy as np

from schemas.sim import (
    CrosswalkData,
    JunctionData,
    LaneData,
    MapData,
    PolygonData,
    RoadData,
    SignalGroupData,
    StopSignData,
)
from services.driving.geometry import Polyline
from services.driving.road import (
    Conflict,
    Crosswalk,
    Junction,
    Lane,
    Road,
    SignalGroup,
    StopSign,
    Town,
)

__all__ = ["map_data", "town_from_map"]


def _f32(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float32)


def map_data(town: Town) -> MapData:
    """The HD map message of a town."""
    lanes = [
        LaneData(
            id=lane.id,
            road_id=lane.road_id,
            centre_m=_f32(lane.centre.points),
            width_m=lane.width_m,
            speed_limit_mps=lane.speed_limit_mps,
            junction_id=lane.junction_id,
            turn=lane.turn,
            successors=list(lane.successors),
            predecessors=list(lane.predecessors),
            left_id=lane.left_id,
            left_same_direction=lane.left_same_direction,
            right_id=lane.right_id,
            right_same_direction=lane.right_same_direction,
            left_marking=lane.left_marking,
            right_marking=lane.right_marking,
            index=lane.index,
            from_node=lane.from_node,
            to_node=lane.to_node,
            stop_s_m=lane.stop_s_m,
            curve_speed_mps=min(lane.curve_speed_mps, 99.0),
        )
        for lane in town.lanes
    ]
    roads = [
        RoadData(
            id=r.id,
            a=r.a,
            b=r.b,
            centre_m=_f32(r.centre.points),
            forward=list(r.forward),
            backward=list(r.backward),
            kind=r.kind,
            half_width_m=r.half_width_m,
            sidewalk=r.sidewalk,
            parking=r.parking,
        )
        for r in town.roads
    ]
    junctions = [
        JunctionData(
            id=j.id,
            node=j.node,
            control=j.control,
            polygon_m=_f32(j.polygon),
            connector_ids=list(j.connectors),
            conflict_lanes=np.array(
                [[c.lane_a, c.lane_b] for c in j.conflicts], np.int32
            ).reshape(-1, 2),
            conflict_s_m=_f32(
                np.array(
                    [
                        [c.a_start_m, c.a_end_m, c.b_start_m, c.b_end_m]
                        for c in j.conflicts
                    ]
                ).reshape(-1, 4)
            ),
            major_road_ids=list(j.major_roads),
        )
        for j in town.junctions
    ]
    groups = [
        SignalGroupData(
            id=g.id,
            junction_id=g.junction_id,
            lane_ids=list(g.lane_ids),
            stop_lines_m=_f32(g.stop_lines),
            lamps_m=_f32(g.lamps),
            cycle_s=g.cycle_s,
            green_start_s=g.green_start_s,
            green_s=g.green_s,
            yellow_s=g.yellow_s,
        )
        for g in town.signal_groups
    ]
    stops = [
        StopSignData(
            id=s.id,
            lane_id=s.lane_id,
            junction_id=s.junction_id,
            stop_line_m=_f32(s.stop_line),
            sign_m=_f32(s.sign),
            trigger_m=_f32(s.trigger),
        )
        for s in town.stop_signs
    ]
    crosswalks = [
        CrosswalkData(
            id=c.id,
            road_id=c.road_id,
            polygon_m=_f32(c.polygon),
            ends_m=_f32(c.ends),
            lane_ids=list(c.lane_ids),
        )
        for c in town.crosswalks
    ]
    return MapData(
        town=town.name,
        seed=town.seed,
        bounds_m=list(town.bounds),
        lanes=lanes,
        roads=roads,
        junctions=junctions,
        signal_groups=groups,
        stop_signs=stops,
        crosswalks=crosswalks,
        sidewalks=[
            PolygonData(kind="sidewalk", polygon_m=_f32(p)) for p in town.sidewalks
        ],
        buildings=[
            PolygonData(kind="building", polygon_m=_f32(p)) for p in town.buildings
        ],
        nodes={k: [float(v[0]), float(v[1])] for k, v in town.nodes.items()},
    )


def town_from_map(data: MapData) -> Town:
    """Rebuild the lane model from a map message.

    The town answers ``locate``, ``road_between`` and lane neighbours as the
    world's own does; walk paths and parking spots stay with the world.
    """
    lanes = [
        Lane(
            id=d.id,
            road_id=d.road_id,
            centre=Polyline(np.asarray(d.centre_m, np.float64)),
            width_m=d.width_m,
            speed_limit_mps=d.speed_limit_mps,
            junction_id=d.junction_id,
            turn=d.turn,
            from_node=d.from_node,
            to_node=d.to_node,
            index=d.index,
            successors=list(d.successors),
            predecessors=list(d.predecessors),
            left_id=d.left_id,
            left_same_direction=d.left_same_direction,
            right_id=d.right_id,
            right_same_direction=d.right_same_direction,
            left_marking=d.left_marking,
            right_marking=d.right_marking,
            stop_s_m=d.stop_s_m,
            curve_speed_mps=d.curve_speed_mps,
        )
        for d in data.lanes
    ]
    junctions = []
    for j in data.junctions:
        conflicts = [
            Conflict(int(a), int(b), float(s[0]), float(s[1]), float(s[2]), float(s[3]))
            for (a, b), s in zip(j.conflict_lanes, j.conflict_s_m, strict=True)
        ]
        junctions.append(
            Junction(
                j.id,
                j.node,
                j.control,
                np.asarray(j.polygon_m, float).mean(axis=0),
                np.asarray(j.polygon_m, float),
                list(j.connector_ids),
                conflicts,
                tuple(j.major_road_ids),
            )
        )
    groups = [
        SignalGroup(
            g.id,
            g.junction_id,
            list(g.lane_ids),
            np.asarray(g.stop_lines_m, float),
            np.asarray(g.lamps_m, float),
            g.cycle_s,
            g.green_start_s,
            g.green_s,
            g.yellow_s,
        )
        for g in data.signal_groups
    ]
    stops = [
        StopSign(
            s.id,
            s.lane_id,
            s.junction_id,
            np.asarray(s.stop_line_m, float),
            np.asarray(s.sign_m, float),
            np.asarray(s.trigger_m, float),
        )
        for s in data.stop_signs
    ]
    crosswalks = [
        Crosswalk(
            c.id,
            c.road_id,
            np.asarray(c.polygon_m, float),
            np.asarray(c.ends_m, float),
            list(c.lane_ids),
        )
        for c in data.crosswalks
    ]
    return Town(
        name=data.town,
        seed=data.seed,
        nodes={k: np.array(v, float) for k, v in data.nodes.items()},
        lanes=lanes,
        roads=[
            Road(
                id=r.id,
                a=r.a,
                b=r.b,
                centre=Polyline(np.asarray(r.centre_m, np.float64)),
                forward=list(r.forward),
                backward=list(r.backward),
                kind=r.kind,
                half_width_m=r.half_width_m,
                sidewalk=r.sidewalk,
                parking=r.parking,
            )
            for r in data.roads
        ],
        junctions=junctions,
        signal_groups=groups,
        stop_signs=stops,
        crosswalks=crosswalks,
        sidewalks=[np.asarray(p.polygon_m, float) for p in data.sidewalks],
        buildings=[np.asarray(p.polygon_m, float) for p in data.buildings],
        walk_paths=[],
        parking_spots=[],
    )
