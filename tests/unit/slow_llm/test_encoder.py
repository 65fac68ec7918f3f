"""The scene encoder on constructed scenes: road topology from the map,
participants from perception, attenuated on purpose."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from schemas.common import ActorKind, NavCommand
from schemas.llm import AdjacentLane, JunctionRule, LaneSide
from services.slow_llm.encoder import (
    MAX_PARTICIPANTS,
    Closing,
    Distance,
    Heading,
    Motion,
    Occupancy,
    Room,
    Speed,
    describe,
    encode_scene,
)
from tests.unit.slow_llm.scenes import (
    BROKEN_DOWN,
    MIDDLE_OF_THREE,
    ONCOMING_NEAR,
    SAME_LEFT,
    cone,
    obj,
    pedestrian,
    query,
)


def test_lane_versus_junction() -> None:
    on_road = encode_scene(query([BROKEN_DOWN], junction_m=30.0))
    inside = encode_scene(query([BROKEN_DOWN], in_junction=True))
    assert "You are on a road; the next junction is about 30 m ahead." in on_road
    assert "inside a junction" not in on_road
    assert "- You are inside a junction." in inside
    far = encode_scene(query([BROKEN_DOWN]))
    assert "no junction ahead within sight" in far


def test_adjacent_lanes_and_their_direction() -> None:
    two_way = encode_scene(query([BROKEN_DOWN]))
    assert "On your left: a lane of oncoming traffic, behind a dashed line" in two_way
    assert "On your right: no lane (road edge)." in two_way
    one_way = encode_scene(query([BROKEN_DOWN], adjacent=SAME_LEFT, lane_count=2))
    assert "On your left: a lane of your direction" in one_way
    assert "lane 1 of 2 of your direction, counted from the right" in one_way
    solid = [
        AdjacentLane(
            side=LaneSide.LEFT, offset=1, same_direction=False, crossable=False
        )
    ]
    text = encode_scene(query([BROKEN_DOWN], adjacent=solid))
    assert "solid line (cross it only to pass a stationary obstruction)" in text
    three = encode_scene(
        query([BROKEN_DOWN], adjacent=MIDDLE_OF_THREE, lane_index=1, lane_count=3)
    )
    assert "On your right: a lane of your direction" in three


def test_opposite_direction_neighbour_is_named_as_oncoming() -> None:
    text = encode_scene(query([BROKEN_DOWN, ONCOMING_NEAR]))
    line = next(line for line in text.splitlines() if line.startswith("- P2"))
    assert "in the oncoming lane on your left" in line
    assert "heading opposite to yours (towards you)" in line
    assert "coming closer, reaches you in" in line


def test_light_stop_sign_junction_rule_and_route() -> None:
    text = encode_scene(
        query(
            [BROKEN_DOWN],
            red=0.9,
            signal=True,
            stop_sign=True,
            junction_m=15.0,
            rule=JunctionRule.SIGNAL,
            command=NavCommand.LEFT,
            command_m=15.0,
        )
    )
    assert "- A traffic light ahead: it looks red." in text
    assert "- A stop sign ahead." in text
    assert "At that junction traffic lights control it." in text
    assert "Your route: turn left at the next junction, near (10-20 m) ahead." in text
    calm = encode_scene(query([BROKEN_DOWN]))
    assert "- No traffic light ahead." in calm and "- No stop sign ahead." in calm


@pytest.mark.parametrize("k", range(8))
def test_headings_are_discretised_into_eight_directions(k: int) -> None:
    yaw = k * math.pi / 4 + 0.2  # off the sector centre, inside the sector
    p = describe(query([obj(15.0, 7.0, yaw=yaw, speed=3.0)], holder=-1)).participants[0]
    assert p.heading is list(Heading)[k]
    assert f"heading {p.heading.value}" in encode_scene(
        query([obj(15.0, 7.0, yaw=yaw, speed=3.0)], holder=-1)
    )


def test_eight_headings_are_distinct_and_wrap() -> None:
    assert len({Heading.of(k * math.pi / 4) for k in range(8)}) == 8
    assert Heading.of(math.pi) is Heading.of(-math.pi) is Heading.TOWARDS
    assert Heading.of(-math.pi / 2) is Heading.RIGHT


@pytest.mark.parametrize(
    ("row", "name"),
    [
        (obj(12.0, 0.0), "car"),
        (obj(12.0, 0.0, length=12.0, width=2.5), "truck or bus"),
        (pedestrian(12.0, 0.0), "pedestrian"),
        (obj(12.0, 0.0, length=1.8, width=0.6, kind=ActorKind.BICYCLE), "cyclist"),
        (cone(12.0, 0.0), "static obstacle (cone, barrier or debris)"),
        (
            obj(
                12.0, 0.0, yaw=math.pi / 2, length=2.8, width=0.4, kind=ActorKind.STATIC
            ),
            "long static barrier",
        ),
    ],
)
def test_participant_classes(row, name) -> None:
    text = encode_scene(query([row]))
    assert f"- P1: {name};" in text


def test_class_stands_for_passability_of_the_holder() -> None:
    assert "an object that never moves" in encode_scene(query([cone(8.0, 0.0)]))
    assert "may step into the road" in encode_scene(query([pedestrian(8.0, 0.0)]))


def test_position_relative_to_ego_and_lanes() -> None:
    q = query(
        [
            obj(9.0, 0.0),  # ahead in lane
            obj(-12.0, 0.2, speed=2.0),  # behind in lane
            obj(1.0, 3.5, yaw=math.pi, speed=5.0),  # beside, left lane
            pedestrian(10.0, -2.6),  # off the road, right
        ],
        adjacent=[*MIDDLE_OF_THREE[:1]],
    )
    ps = {p.label: p for p in describe(q).participants}
    assert ps["P1"].lane == 0 and ps["P1"].ahead
    behind = next(p for p in ps.values() if p.behind)
    assert behind.lane == 0
    beside = next(p for p in ps.values() if p.lane == 1)
    assert not beside.ahead and not beside.behind
    kerb = next(p for p in ps.values() if p.kind is ActorKind.PEDESTRIAN)
    assert kerb.lane is None and kerb.side is LaneSide.RIGHT
    text = encode_scene(q)
    assert "behind in your lane" in text
    assert "beside you in the lane on your left (your direction)" in text
    assert "off the road on your right (kerb, sidewalk or verge)" in text


def test_lane_assignment_uses_the_ego_lateral_offset() -> None:
    # the ego sits 1.5 m left of its lane centre: a car at y = -1.5 is centred in it
    q = query([obj(10.0, -1.5)], lateral_offset_m=1.5)
    p = describe(q).participants[0]
    assert p.lane == 0 and p.occupancy is Occupancy.FULL
    q = query([obj(10.0, -1.5)], lateral_offset_m=0.0)
    p = describe(q).participants[0]
    assert p.occupancy is Occupancy.RIGHT_PART


def test_lane_assignment_follows_the_lane_when_the_car_stands_at_an_angle() -> None:
    """Turned 15 degrees to the left of its lane (stopped halfway into a
    swerve), the car has an oncoming car straight ahead of its bonnet: that
    car is in the oncoming lane, not in the ego's."""
    ahead = obj(14.0, 0.0, yaw=math.pi - math.radians(15.0))  # along its lane
    turned = describe(query([ahead], heading_error_rad=math.radians(15.0)))
    p = turned.participants[0]
    assert p.lane == 1 and p.side is LaneSide.LEFT
    assert p.occupancy is Occupancy.NONE
    straight = describe(query([ahead])).participants[0]
    assert straight.lane == 0  # read along the car, it would block the lane


def test_half_in_lane_room_to_pass() -> None:
    half = describe(query([obj(10.0, -1.6)])).participants[0]
    assert half.occupancy is Occupancy.RIGHT_PART
    assert half.room_left is Room.NUDGE and half.room_right is Room.NONE
    assert half.free_left_m == 2.5
    mostly = describe(query([obj(10.0, -0.5)])).participants[0]
    assert mostly.room_left is Room.NONE
    kerb = describe(query([pedestrian(10.0, -2.2)])).participants[0]
    assert kerb.occupancy is Occupancy.NONE and not kerb.in_path


def test_distance_speed_and_closing_bands() -> None:
    assert [Distance.of(g) for g in (0, 4.9, 5, 15, 30, 80)] == [
        Distance.VERY_CLOSE,
        Distance.VERY_CLOSE,
        Distance.CLOSE,
        Distance.NEAR,
        Distance.MID,
        Distance.FAR,
    ]
    assert [Speed.of(v) for v in (0.0, 1.0, 3.0, 7.0, 15.0)] == list(Speed)
    p = describe(query([BROKEN_DOWN, ONCOMING_NEAR])).participants[1]
    assert p.motion is Motion.APPROACHING
    assert p.speed is Speed.MODERATE
    assert p.closing is Closing.UNDER_5  # about 25 m at 8 m/s


def test_numbers_are_attenuated() -> None:
    q = query(
        [
            obj(9.37, 0.123, yaw=0.0123, speed=0.0),
            obj(33.21, 3.61, yaw=3.1, speed=7.77),
            pedestrian(14.44, -2.71, yaw=1.4, speed=1.13),
        ],
        lane_width_m=3.37,
        lateral_offset_m=0.31,
        stopped_for_s=13.7,
    )
    text = encode_scene(q)
    # no raw measurement leaks: no decimals but half metres, no odd integers
    assert not re.search(r"\d\.\d\d", text)
    assert not re.search(r"\b(9\.37|33|14\.4|7\.77|13\.7|3\.37)\b", text)
    assert "about 3.5 m wide" in text
    assert "stopped for 10-20 s" in text


def test_holder_is_marked_and_listed_first() -> None:
    q = query([pedestrian(30.0, -3.0), obj(9.0, 0.0)], holder=1)
    scene = describe(q)
    assert scene.participants[0].holder and scene.participants[0].label == "P1"
    assert scene.holder is scene.participants[0]
    text = encode_scene(q)
    assert (
        "This is what holds you."
        in text.splitlines()[
            next(
                i for i, line in enumerate(text.splitlines()) if line.startswith("- P1")
            )
        ]
    )
    assert "What holds you: P1," in text
    assert "nothing perceived holds you" in encode_scene(
        query([obj(9.0, 0.0)], holder=-1)
    )


def test_weak_far_and_broken_detections_are_left_out() -> None:
    rows = [
        obj(9.0, 0.0),
        obj(20.0, 0.0, score=0.1),  # weak
        obj(90.0, 0.0),  # beyond range
        [np.nan, 0, 0, 0, 4.6, 1.9, 0.9, 1.0],  # broken row
        obj(15.0, 3.5, score=0.5),  # uncertain but kept
    ]
    scene = describe(query(rows))
    assert [p.row for p in scene.participants] == [0, 4]
    assert scene.participants[1].uncertain
    assert "uncertain detection" in encode_scene(query(rows))
    # the holder is kept even if weak
    assert describe(query([obj(9.0, 0.0, score=0.1)])).holder is not None


def test_movers_are_never_crowded_out_by_cones() -> None:
    cones = [cone(10.0 + 2 * k, 0.0) for k in range(20)]
    car = obj(50.0, 3.5, yaw=math.pi, speed=9.0)
    scene = describe(query([*cones, car]))
    assert len(scene.participants) == MAX_PARTICIPANTS
    assert any(p.kind is ActorKind.VEHICLE for p in scene.participants)


def test_a_row_of_cones_is_one_line() -> None:
    q = query(
        [obj(10.0, 0.0, yaw=math.pi / 2, length=2.8, width=0.4, kind=ActorKind.STATIC)]
        + [cone(14.0 + 4 * k, 0.0) for k in range(6)]
    )
    text = encode_scene(q)
    assert "- P2-P7: 6 x static obstacle" in text
    assert "The obstruction is about 25 m long." in text  # 10 m to 34.5 m


def test_queue_in_front_of_the_holder_is_counted() -> None:
    scene = describe(query([obj(7.0, 0.0), obj(14.5, 0.0), obj(22.0, 0.0)]))
    assert scene.queue_ahead == 2
    assert "2 more vehicle(s) stand in your lane in front of it." in encode_scene(
        query([obj(7.0, 0.0), obj(14.5, 0.0), obj(22.0, 0.0)])
    )


def test_encoding_is_pure() -> None:
    q = query([BROKEN_DOWN, ONCOMING_NEAR, pedestrian(12.0, -3.0)])
    before = q.model_copy(deep=True)
    assert encode_scene(q) == encode_scene(q)
    assert q == before


def test_empty_perception() -> None:
    text = encode_scene(query([], holder=-1))
    assert "- None perceived." in text
