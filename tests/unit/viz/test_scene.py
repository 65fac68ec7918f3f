"""Our messages as Foxglove well-known schemas, read back as Foxglove reads them."""

from __future__ import annotations

import itertools
import json
import math

import numpy as np
import pytest

from schemas.arbiter import DecisionRecord
from schemas.common import ActorFlag, ActorKind, SignalState
from schemas.sim import EventKind
from services.viz import scene
from tests.unit.viz.conftest import (
    decode,
    make_decision,
    make_event,
    make_plan,
)

NS = 5_250_000_000


def yaw_of(q) -> float:
    return 2.0 * math.atan2(q.z, q.w)


def test_actor_scene_has_one_box_per_participant_named_by_class_and_id(drive):
    truth = drive.truths[-1]
    update = decode(scene.actor_scene(truth, NS))
    assert [d.type for d in update.deletions] == [1]  # delete all, then redraw
    by_id = {e.id: e for e in update.entities}
    assert len(by_id) == len(truth.actor_ids) + 1
    ego = by_id["ego"]
    assert ego.frame_id == "world"
    assert ego.cubes[0].pose.position.x == pytest.approx(truth.ego.x_m)
    assert yaw_of(ego.cubes[0].pose.orientation) == pytest.approx(
        truth.ego.yaw_rad, abs=1e-6
    )
    for ident, code, row in zip(
        truth.actor_ids, truth.actor_kinds, truth.actor_states, strict=True
    ):
        entity = by_id[f"{ActorKind(int(code)).name.lower()}/{ident}"]
        cube = entity.cubes[0]
        assert cube.pose.position.x == pytest.approx(row[0], abs=1e-4)
        assert cube.pose.position.y == pytest.approx(row[1], abs=1e-4)
        assert cube.size.x == pytest.approx(row[4]) and cube.size.y == pytest.approx(
            row[5]
        )
        assert math.cos(yaw_of(cube.pose.orientation) - row[2]) == pytest.approx(1.0)
        assert (entity.timestamp.seconds, entity.timestamp.nanos) == (5, 250_000_000)
    kinds = {e.id.split("/")[0] for e in update.entities}
    assert {"ego", "vehicle", "pedestrian"} <= kinds


def test_broken_down_vehicle_is_red_and_unknown_class_is_grey(drive):
    truth = drive.truths[0]
    flags = truth.actor_flags.copy()
    kinds = truth.actor_kinds.copy()
    flags[0] = ActorFlag.STATIC | ActorFlag.HAZARD
    kinds[1] = 77
    odd = truth.model_copy(update={"actor_flags": flags, "actor_kinds": kinds})
    by_id = {e.id: e for e in decode(scene.actor_scene(odd, NS)).entities}
    first = next(i for i in by_id if i.endswith(f"/{truth.actor_ids[0]}"))
    assert by_id[first].cubes[0].color.r > 0.9 and by_id[first].cubes[0].color.g < 0.2
    grey = by_id[f"actor/{truth.actor_ids[1]}"].cubes[0].color
    assert grey.r == grey.g == grey.b


def test_ego_transform_places_the_ego_frame_in_the_world(drive):
    truth = drive.truths[-1]
    tf = decode(scene.ego_transform(truth, NS))
    assert (tf.parent_frame_id, tf.child_frame_id) == ("world", "ego")
    assert tf.translation.x == pytest.approx(truth.ego.x_m)
    assert tf.translation.y == pytest.approx(truth.ego.y_m)
    assert yaw_of(tf.rotation) == pytest.approx(truth.ego.yaw_rad, abs=1e-6)
    pose = decode(scene.ego_pose(truth, NS))
    assert pose.frame_id == "world" and pose.pose.position.x == pytest.approx(
        truth.ego.x_m
    )


def test_signal_lamps_take_their_group_colour(drive):
    lamps = scene.SignalLamps.of(drive.map)
    assert lamps.lamps, "town02 has signals"
    groups = sorted(lamps.lamps)
    states = np.full(max(groups) + 1, SignalState.GREEN, np.uint8)
    states[groups[0]] = SignalState.RED
    by_id = {e.id: e for e in decode(scene.signal_scene(states, lamps, NS)).entities}
    red = by_id[f"signal/{groups[0]}"]
    green = by_id[f"signal/{groups[1]}"]
    assert len(red.cubes) == len(lamps.lamps[groups[0]])
    assert red.cubes[0].color.r == 1.0 and red.cubes[0].color.g < 0.1
    assert green.cubes[0].color.g == 1.0 and green.cubes[0].color.r < 0.2
    assert red.lines[0].color.r == 1.0  # its stop lines too
    x, y, _ = lamps.lamps[groups[0]][0]
    assert red.cubes[0].pose.position.x == pytest.approx(x, abs=1e-4)
    assert red.cubes[0].pose.position.y == pytest.approx(y, abs=1e-4)


def deviation_m(line: np.ndarray, simplified: np.ndarray) -> float:
    """Largest distance of the original points from the simplified strip."""
    worst = 0.0
    for p in line:
        best = np.inf
        for a, b in itertools.pairwise(simplified):
            ab, ap = b - a, p - a
            t = np.clip(ap @ ab / max(ab @ ab, 1e-12), 0.0, 1.0)
            best = min(best, float(np.linalg.norm(ap - t * ab)))
        worst = max(worst, best)
    return worst


def test_simplified_lines_keep_ends_and_stay_within_tolerance(drive):
    curved = max(drive.map.lanes, key=lambda lane: len(lane.centre_m)).centre_m
    arc = np.column_stack(
        (np.cos(np.linspace(0, 2, 200)), np.sin(np.linspace(0, 2, 200)))
    )
    for line in (np.asarray(curved, np.float64), 30.0 * arc):
        short = scene.simplify(line)
        assert len(short) < len(line)
        assert (short[0] == line[0]).all() and (short[-1] == line[-1]).all()
        assert deviation_m(line, short) <= scene.MAP_TOLERANCE_M + 1e-9
    straight = np.column_stack((np.linspace(0, 50, 51), np.zeros(51)))
    assert len(scene.simplify(straight)) == 2


def test_map_scene_draws_every_lane_and_the_route_follows_its_lanes(drive):
    update = decode(scene.map_scene(drive.map, NS))
    by_id = {e.id: e for e in update.entities}
    assert {
        "map/lanes",
        "map/markings",
        "map/junctions",
        "map/crosswalks",
        "map/buildings",
    } <= set(by_id)
    strips = by_id["map/lanes"].lines
    assert len(strips) == len(drive.map.lanes)
    ends = {
        (round(float(x), 3), round(float(y), 3))
        for lane in drive.map.lanes
        for x, y in (lane.centre_m[0], lane.centre_m[-1])
    }
    drawn = {
        (round(p.x, 3), round(p.y, 3))
        for line in strips
        for p in (line.points[0], line.points[-1])
    }
    assert drawn == ends
    assert all(line.type == 0 for line in strips)  # line strips
    assert all(line.type == 1 for line in by_id["map/buildings"].lines)  # loops
    assert len(by_id["map/buildings"].lines) == len(drive.map.buildings)
    route = decode(
        scene.route_scene(drive.truths[0].route_lane_ids.tolist(), drive.map, NS)
    )
    points = route.entities[0].lines[0].points
    lanes = {lane.id: lane for lane in drive.map.lanes}
    ids = [int(i) for i in drive.truths[0].route_lane_ids]
    first, last = lanes[ids[0]].centre_m[0], lanes[ids[-1]].centre_m[-1]
    assert (points[0].x, points[0].y) == pytest.approx(tuple(first), abs=1e-4)
    assert (points[-1].x, points[-1].y) == pytest.approx(tuple(last), abs=1e-4)


def test_plan_scene_is_in_the_ego_frame_with_waypoints_and_objects():
    plan = make_plan(40, 2.0)
    update = decode(scene.plan_scene(plan, NS))
    by_id = {e.id: e for e in update.entities}
    assert all(e.frame_id == "ego" for e in update.entities)
    line = by_id["plan/waypoints"].lines[0]
    assert (line.points[0].x, line.points[0].y) == (0.0, 0.0)  # from the ego
    assert [round(p.x, 1) for p in line.points[1:]] == [1.0, 2.1, 3.3]
    target = by_id["plan/waypoints"].spheres[-1].pose.position
    assert (target.x, target.y) == (20.0, 1.5)
    car, walker = by_id["plan/object/0"].cubes[0], by_id["plan/object/1"].cubes[0]
    assert car.pose.position.x == pytest.approx(12.0)
    assert car.size.x == pytest.approx(4.5)
    assert car.color.a > walker.color.a  # more confident detection, more opaque
    flags = scene.plan_flags(plan)
    assert flags["command"] == "LANE_FOLLOW" and flags["stop_line_m"] == 18.5
    json.dumps(flags)


def test_bev_image_shows_ground_grey_hits_yellow_and_old_hits_blue(drive):
    frame = drive.sensors[-1]
    bev = np.zeros_like(frame.lidar_bev)
    bev[2, 10, 10] = 200  # lane paint
    bev[0, 20, 30] = 255  # hit of this sweep
    bev[1, 40, 50] = 255  # hit of the earlier sweep
    image = decode(scene.bev_image(frame.model_copy(update={"lidar_bev": bev}), NS))
    assert (image.width, image.height, image.encoding) == (128, 128, "rgb8")
    assert image.step == 3 * 128
    pixels = np.frombuffer(image.data, np.uint8).reshape(128, 128, 3)
    assert tuple(pixels[10, 10]) == (100, 100, 100)
    assert tuple(pixels[20, 30]) == (255, 255, 0)
    assert tuple(pixels[40, 50]) == (0, 0, 255)
    assert tuple(pixels[0, 0]) == (0, 0, 0)


def test_bev_of_the_wrong_shape_is_refused(drive):
    frame = drive.sensors[0]
    flat = frame.model_copy(update={"lidar_bev": np.zeros((0, 4, 4), np.uint8)})
    with pytest.raises(ValueError, match="lidar_bev"):
        scene.bev_image(flat, NS)


def test_camera_panorama_puts_the_left_camera_on_the_left(drive):
    frame = drive.sensors[0]
    n = len(frame.camera_front)
    left = np.zeros((n, 4), np.float32)
    left[:, 0] = 1.0  # red
    left[:, 3] = 0.0  # touching
    right = np.zeros((n, 4), np.float32)
    right[:, 2] = 1.0  # blue
    right[:, 3] = 60.0  # far
    painted = frame.model_copy(update={"camera_left": left, "camera_right": right})
    image = decode(scene.camera_image(painted, NS))
    assert image.width == 3 * n
    pixels = np.frombuffer(image.data, np.uint8).reshape(image.height, image.width, 3)
    assert tuple(pixels[0, 0]) == (255, 0, 0)
    assert tuple(pixels[0, -1]) == (0, 0, 255)
    bottom = pixels[-1]
    assert tuple(bottom[0]) == (255, 255, 255)  # near is bright
    assert tuple(bottom[-1]) == (0, 0, 0)


def test_infraction_is_an_error_log_line_and_a_marker():
    event = make_event(
        EventKind.INFRACTION,
        12.5,
        message="collision with vehicle 104",
        infraction="collisions_vehicle",
        x_m=30.0,
        y_m=-4.0,
    )
    log = decode(scene.event_log(event, NS))
    assert log.level == 4 and log.name == "sim"
    assert "collision with vehicle 104" in log.message
    assert "collisions_vehicle" in log.message
    marker = decode(scene.infraction_scene(event, NS, 3)).entities[0]
    assert marker.id == "infraction/3"
    assert marker.spheres[0].pose.position.x == 30.0
    started = make_event(EventKind.ROUTE_STARTED, 0.0)
    assert scene.infraction_scene(started, NS, 0) is None
    assert decode(scene.event_log(started, NS)).level == 2


def test_decision_log_carries_the_three_reasoning_phases():
    record = make_decision(300, 15.0)
    log = decode(scene.decision_log(record, NS))
    assert log.name == "arbiter"
    for text in (
        "decision OVERTAKE_LEFT",
        "worker w1",
        "offered: HOLD, OVERTAKE_LEFT",
        "a stopped car blocks the ego lane",
        "the oncoming lane is clear",
    ):
        assert text in log.message


def test_decision_record_json_keeps_reasoning_and_object_rows():
    record = make_decision(300, 15.0)
    value = json.loads(json.dumps(scene.jsonable(record)))
    assert value["decision"] == "OVERTAKE_LEFT"
    assert value["reasoning"]["feasibility"] == "the oncoming lane is clear for 12 s"
    assert value["query"]["objects"] == [
        pytest.approx([9.0, 0.0, 0.0, 0.0, 4.5, 1.9, 0.95, 1.0])
    ]


def test_json_schema_is_self_contained_and_names_the_fields():
    schema = scene.json_schema(DecisionRecord, "lead.DecisionRecord")
    text = json.dumps(schema)
    assert "$ref" not in text and "$defs" not in text
    assert schema["title"] == "lead.DecisionRecord" and schema["type"] == "object"
    assert schema["properties"]["decision"]["enum"][0] == "HOLD"
    assert schema["properties"]["reasoning"]["properties"]["perception"]["type"] == (
        "string"
    )
    objects = schema["properties"]["query"]["anyOf"][0]["properties"]["objects"]
    assert objects["type"] == "array"
