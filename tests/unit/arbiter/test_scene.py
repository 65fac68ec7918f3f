"""The SceneQuery builder: map context, placement, route commands, offers."""

from __future__ import annotations

import numpy as np
import pytest

from schemas.common import ActorKind, NavCommand
from schemas.llm import Decision, JunctionRule, LaneSide
from schemas.sim import LaneMarking, SensorFrame
from services.arbiter.scene import (
    Placement,
    PoseFilter,
    RouteProgress,
    adjacent_lanes,
    build_query,
    control_line_ahead,
    junction_ahead,
    lane_count,
    next_command,
    road_context,
    signal_ahead_within,
)
from services.driving.map_codec import map_data, town_from_map
from services.driving.road import Town
from services.sim.world.towns import load_town
from tests.unit.arbiter.roadworld import Body, Ego, StraightRoad, straight_town


@pytest.fixture(scope="module")
def town01() -> Town:
    """town01 as the arbiter sees it: rebuilt from its map message."""
    return town_from_map(map_data(load_town("town01")))


def frame(x: float, y: float, yaw: float, route: np.ndarray, cmds: list[int]):
    return SensorFrame(
        tick=100,
        sim_time_s=5.0,
        route_id="r",
        lidar_bev=np.zeros((3, 4, 4), np.uint8),
        bev_m_per_px=0.375,
        bev_ego_row_px=2,
        bev_ego_col_px=2,
        camera_front=np.zeros((4, 4), np.float32),
        camera_left=np.zeros((4, 4), np.float32),
        camera_right=np.zeros((4, 4), np.float32),
        camera_fov_deg=90.0,
        camera_yaws_deg=[0.0, 45.0, -45.0],
        speed_mps=0.0,
        gnss_x_m=x,
        gnss_y_m=y,
        compass_rad=yaw,
        route_xy_m=route.astype(np.float32),
        route_commands=np.array(cmds, np.uint8),
    )


def test_two_way_road_has_the_oncoming_lane_on_the_left() -> None:
    town = straight_town()
    lanes = adjacent_lanes(town, town.lanes[0])
    assert len(lanes) == 1
    left = lanes[0]
    assert left.side is LaneSide.LEFT and left.offset == 1
    assert not left.same_direction and left.crossable
    solid = straight_town(centre=LaneMarking.DOUBLE_SOLID)
    assert not adjacent_lanes(solid, solid.lanes[0])[0].crossable


def test_lanes_beyond_the_oncoming_lane_are_seen_from_the_car() -> None:
    town = straight_town(same_direction_right=True)
    seen = {(a.side, a.offset): a for a in adjacent_lanes(town, town.lanes[2])}
    assert set(seen) == {(LaneSide.LEFT, 1), (LaneSide.LEFT, 2)}
    assert seen[(LaneSide.LEFT, 1)].same_direction
    assert not seen[(LaneSide.LEFT, 2)].same_direction
    assert lane_count(town, town.lanes[2]) == 2
    # from the oncoming lane both others run the other way, on its left
    far = {(a.side, a.offset): a for a in adjacent_lanes(town, town.lanes[1])}
    assert set(far) == {(LaneSide.LEFT, 1), (LaneSide.LEFT, 2)}
    assert not far[(LaneSide.LEFT, 2)].same_direction


def test_junction_ahead_and_its_rule_from_the_map(town01: Town) -> None:
    stop_lane = town01.lanes[min(town01.stop_of_lane)]
    place = Placement(stop_lane, stop_lane.length - 30.0, 0.0)
    _, approach, distance = junction_ahead(town01, place)
    assert approach is stop_lane
    assert distance == pytest.approx(stop_lane.stop_s_m - place.s_m)
    road, rule = road_context(town01, place)
    assert rule is JunctionRule.STOP and road.stop_sign_ahead
    assert not road.in_junction and not road.signal_ahead
    assert road.speed_limit_mps == stop_lane.speed_limit_mps
    connector = next(lane for lane in town01.lanes if lane.is_connector)
    road, _ = road_context(town01, Placement(connector, 1.0, 0.0))
    assert road.in_junction and road.distance_to_junction_m == 0.0
    assert road.adjacent == []


def test_a_signalised_entry_close_ahead_is_told_from_a_far_or_unsignalised_one(
    town01: Town,
) -> None:
    town02 = town_from_map(map_data(load_town("town02")))
    lane = town02.lanes[min(town02.signal_of_lane)]
    end = lane.stop_s_m if lane.stop_s_m is not None else lane.length
    assert signal_ahead_within(town02, Placement(lane, end - 10.0, 0.0), 15.0)
    assert not signal_ahead_within(town02, Placement(lane, end - 25.0, 0.0), 15.0)
    stop_lane = town01.lanes[min(town01.stop_of_lane)]
    stop_end = stop_lane.stop_s_m or stop_lane.length
    near_stop = Placement(stop_lane, stop_end - 5.0, 0.0)
    assert not signal_ahead_within(town01, near_stop, 15.0)
    connector = next(ln for ln in town01.lanes if ln.is_connector)
    assert not signal_ahead_within(town01, Placement(connector, 1.0, 0.0), 15.0)


def test_the_stop_line_of_a_light_or_a_stop_sign_ahead_from_the_map(
    town01: Town,
) -> None:
    town02 = town_from_map(map_data(load_town("town02")))
    lane = town02.lanes[min(town02.signal_of_lane)]
    end = lane.stop_s_m if lane.stop_s_m is not None else lane.length
    rule, gap = control_line_ahead(town02, Placement(lane, end - 12.5, 0.0), 40.0)
    assert rule is JunctionRule.SIGNAL and gap == pytest.approx(12.5)
    assert control_line_ahead(town02, Placement(lane, end - 12.5, 0.0), 10.0) is None
    stop_lane = town01.lanes[min(town01.stop_of_lane)]
    stop_end = stop_lane.stop_s_m or stop_lane.length
    rule, gap = control_line_ahead(
        town01, Placement(stop_lane, stop_end - 7.0, 0.0), 40.0
    )
    assert rule is JunctionRule.STOP and gap == pytest.approx(7.0)
    connector = next(ln for ln in town01.lanes if ln.is_connector)
    assert control_line_ahead(town01, Placement(connector, 1.0, 0.0), 40.0) is None


def test_far_junctions_are_not_ahead(town01: Town) -> None:
    lane = max(
        (ln for ln in town01.lanes if not ln.is_connector), key=lambda ln: ln.length
    )
    assert lane.length > 250
    assert junction_ahead(town01, Placement(lane, 5.0, 0.0), limit_m=200.0) is None


def test_route_progress_and_the_next_command() -> None:
    route = np.array([[0, 0], [40, 0], [80, 0], [90, 5], [90, 40]], float)
    cmds = [4, 4, 4, 1, 4]
    progress = RouteProgress()
    seg, frac = progress.update(route, 50.0, 0.5)
    assert seg == 1 and frac == pytest.approx(0.25)
    command, distance = next_command(route, np.array(cmds), seg, frac)
    assert command is NavCommand.LEFT
    assert distance == pytest.approx(30.0 + np.hypot(10, 5))
    seg, frac = progress.update(route, 90.0, 30.0)
    command, distance = next_command(route, np.array(cmds), seg, frac)
    assert command is NavCommand.LANE_FOLLOW and distance == pytest.approx(10.0)


def test_pose_filter_smooths_gnss_noise() -> None:
    rng = np.random.default_rng(3)
    filt = PoseFilter(gain=0.15)
    route = np.array([[0, 0], [100, 0]], float)
    errors_raw, errors = [], []
    for k in range(200):
        x = 5.0 * 0.05 * k
        noisy = frame(x + rng.normal(0, 0.3), rng.normal(0, 0.3), 0.0, route, [4, 4])
        noisy = noisy.model_copy(update={"sim_time_s": 0.05 * k, "speed_mps": 5.0})
        fx, fy, _ = filt.update(noisy)
        if k > 40:
            errors_raw.append(np.hypot(noisy.gnss_x_m - x, noisy.gnss_y_m))
            errors.append(np.hypot(fx - x, fy))
    assert np.mean(errors) < 0.4 * np.mean(errors_raw)


def test_query_for_a_car_held_behind_a_broken_down_car() -> None:
    town = straight_town()
    car = Body(40.0, 0.0, 0.0, 0.0)
    walker = Body(30.0, -4.0, 1.57, 0.0, 0.5, 0.5, ActorKind.PEDESTRIAN)
    road = StraightRoad(ego=Ego(x=25.0, y=0.2), bodies=[car, walker])
    plan = road.plan(plan_speed_mps=0.0)
    f = frame(25.0, 0.2, 0.0, np.array([[0, 0], [200, 0]], float), [4, 4])
    common = dict(
        request_id="run-r-100",
        run="run",
        plan=plan,
        frame=f,
        town=town,
        pose=(25.0, 0.2, 0.0),
        route=(NavCommand.LANE_FOLLOW, 175.0),
        stopped_for_s=8.04,
        holder_row=0,
        deadline_s=5.0,
    )
    query = build_query(holder_static=True, **common)
    assert query.holder_index == 0
    assert np.array_equal(query.objects, plan.objects)  # perception, as it is
    assert query.lateral_offset_m == pytest.approx(0.2)
    assert query.lane_count == 1 and query.lane_width_m == 3.5
    assert query.stopped_for_s == 8.04
    assert query.junction_rule is JunctionRule.NONE
    assert Decision.OVERTAKE_LEFT in query.offered
    assert Decision.LANE_CHANGE_LEFT not in query.offered  # oncoming, not same way
    solid = straight_town(centre=LaneMarking.DOUBLE_SOLID)
    moving = build_query(holder_static=False, **{**common, "town": solid})
    assert Decision.OVERTAKE_LEFT not in moving.offered  # solid line, not standing
    off_map = build_query(holder_static=True, **{**common, "town": None})
    assert set(off_map.offered) == {
        Decision.HOLD,
        Decision.STOP,
        Decision.PROCEED,
        Decision.CREEP,
    }


def test_route_progress_finds_the_car_after_a_long_gap() -> None:
    route = np.column_stack((np.arange(0.0, 400.0, 40.0), np.zeros(10)))
    progress = RouteProgress()
    seg, frac = progress.update(route, 330.0, 1.0)  # first look, far along
    assert seg == 8 and frac == pytest.approx(0.25)
    _, distance = next_command(route, np.full(10, 4), seg, frac)
    assert distance == pytest.approx(30.0)
