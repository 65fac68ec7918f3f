"""Label rules: red light, stop sign, junction and stop-line distance from
the map and truth; objects the LiDAR sees; the ego's future waypoints."""

from __future__ import annotations

import math

import numpy as np
import pytest

from schemas.common import ActorKind, SignalState
from schemas.route import RouteSpec
from schemas.sim import EgoTruth, WorldTruth
from services.driving.route import plan_route
from services.fast_planner.labels import (
    RouteTrack,
    bev_hit_points,
    future_waypoints,
    visible_objects,
)
from services.sim.world.towns import load_town

EGO_LENGTH = 4.5


def track(town: str, path: list[str]) -> RouteTrack:
    t = load_town(town)
    route = plan_route(t, RouteSpec(id="r", town=town, path=path))
    return RouteTrack(t, route.dense, route.dense_lane)


@pytest.fixture(scope="module")
def signalised() -> RouteTrack:
    return track("town02", ["a1", "b1", "b2"])


def states(tr: RouteTrack, state: SignalState) -> np.ndarray:
    out = np.full(len(tr.town.signal_groups), int(SignalState.GREEN), np.uint8)
    out[tr.entries[0].signal_group] = int(state)
    return out


def at_line_gap(tr: RouteTrack, gap_m: float) -> float:
    """Ego centre distance with its front ``gap_m`` before the first stop line."""
    line = tr.entries[0].stop_line_m
    assert line is not None
    return line - gap_m - EGO_LENGTH / 2


def test_the_signalised_entry_has_its_stop_line_before_the_junction(
    signalised: RouteTrack,
) -> None:
    (entry,) = signalised.entries
    assert entry.signal_group >= 0 and not entry.stop_sign
    assert entry.stop_line_m is not None and 0 < entry.start_m - entry.stop_line_m < 6


def test_red_light_within_40_m_of_the_line_until_it_is_passed(
    signalised: RouteTrack,
) -> None:
    red = states(signalised, SignalState.RED)
    f = signalised.flags(at_line_gap(signalised, 30.0), EGO_LENGTH, 8.0, red)
    assert f.red_light and f.stop_line_m == pytest.approx(30.0)
    assert f.signal_state is SignalState.RED and not f.stop_sign
    far = signalised.flags(at_line_gap(signalised, 45.0), EGO_LENGTH, 8.0, red)
    assert not far.red_light and far.stop_line_m is None
    passed = signalised.flags(at_line_gap(signalised, -0.5), EGO_LENGTH, 2.0, red)
    assert not passed.red_light and passed.stop_line_m is None
    green = states(signalised, SignalState.GREEN)
    go = signalised.flags(at_line_gap(signalised, 30.0), EGO_LENGTH, 8.0, green)
    assert not go.red_light and go.stop_line_m == pytest.approx(30.0)


def test_yellow_counts_as_red_only_while_the_car_can_still_stop(
    signalised: RouteTrack,
) -> None:
    yellow = states(signalised, SignalState.YELLOW)
    assert signalised.flags(
        at_line_gap(signalised, 30.0), EGO_LENGTH, 10.0, yellow
    ).red_light
    late = signalised.flags(at_line_gap(signalised, 6.0), EGO_LENGTH, 10.0, yellow)
    assert not late.red_light and late.stop_line_m == pytest.approx(6.0)


def test_junction_from_10_m_before_the_entry_until_the_rear_leaves(
    signalised: RouteTrack,
) -> None:
    entry = signalised.entries[0]
    green = states(signalised, SignalState.GREEN)

    def junction(front_m: float) -> bool:
        centre = front_m - EGO_LENGTH / 2
        return signalised.flags(centre, EGO_LENGTH, 5.0, green).junction

    assert not junction(entry.start_m - 11.0)
    assert junction(entry.start_m - 9.0)
    assert junction((entry.start_m + entry.end_m) / 2)
    assert junction(entry.end_m + EGO_LENGTH - 0.5)  # the rear is still inside
    assert not junction(entry.end_m + EGO_LENGTH + 0.5)


def test_stop_sign_entries_and_major_roads_without_one() -> None:
    stop = track("town06", ["a2", "b2", "c2"])
    (entry,) = stop.entries
    assert entry.stop_sign and entry.signal_group == -1
    off = np.zeros(0, np.uint8)
    f = stop.flags(entry.stop_line_m - 20.0 - EGO_LENGTH / 2, EGO_LENGTH, 6.0, off)
    assert f.stop_sign and not f.red_light and f.stop_line_m == pytest.approx(20.0)
    major = track("town06", ["a1", "b1", "c1"])  # through the priority road at b1
    assert [e.stop_line_m for e in major.entries] == [None]
    f = major.flags(major.entries[0].start_m - 20.0, EGO_LENGTH, 6.0, off)
    assert not f.stop_sign and f.stop_line_m is None


def test_locate_follows_the_car_along_the_route(signalised: RouteTrack) -> None:
    dense = signalised.dense
    for d in (3.0, 10.5, 40.2, 80.0, 120.7):
        i = int(d)
        p = dense[i] + (dense[i + 1] - dense[i]) * (d - i)
        seg = dense[i + 1] - dense[i]
        normal = np.array([-seg[1], seg[0]]) / np.linalg.norm(seg)
        assert signalised.locate(*(p + 0.8 * normal)) == pytest.approx(
            signalised.s[i] + (d - i) * (signalised.s[i + 1] - signalised.s[i]),
            abs=0.05,
        )


def truth_with(actors: list[tuple[float, float, float, float, float, float, int]]):
    rows = np.array([a[:6] for a in actors], np.float32).reshape(-1, 6)
    n = len(rows)
    return WorldTruth(
        tick=0,
        sim_time_s=0.0,
        route_id="r",
        ego=EgoTruth(
            x_m=10.0,
            y_m=5.0,
            yaw_rad=math.pi / 2,
            speed_mps=0.0,
            steer=0.0,
            length_m=4.5,
            width_m=1.9,
            lane_id=0,
        ),
        actor_ids=np.arange(101, 101 + n, dtype=np.int32),
        actor_kinds=np.array([a[6] for a in actors], np.uint8),
        actor_states=rows,
        actor_lanes=np.full(n, -1, np.int32),
        actor_lane_s=np.zeros(n, np.float32),
        actor_next_lanes=np.full(n, -1, np.int32),
        actor_flags=np.zeros(n, np.uint8),
        signal_states=np.zeros(0, np.uint8),
        route_lane_ids=np.zeros(1, np.int32),
        route_progress_m=0.0,
        route_length_m=1.0,
    )


def test_only_actors_with_lidar_hits_are_labelled_in_the_ego_frame() -> None:
    # ego at (10, 5) facing north: world (10, 25) is 20 m ahead,
    # (6, 15) is 10 m ahead and 4 m to the left
    truth = truth_with(
        [
            (10.0, 25.0, math.pi / 2, 5.0, 4.5, 1.9, int(ActorKind.VEHICLE)),
            (6.0, 15.0, 0.0, 1.2, 0.5, 0.5, int(ActorKind.PEDESTRIAN)),
            (30.0, 30.0, 0.0, 0.0, 4.5, 1.9, int(ActorKind.VEHICLE)),  # no hits
        ]
    )
    hits = np.array([[17.8, 0.4], [17.9, -0.5], [10.3, 4.1], [50.0, 50.0]])
    rows = visible_objects(truth, hits)
    assert len(rows) == 2
    car, walker = rows[np.argsort(rows[:, 0])[::-1]]
    np.testing.assert_allclose(car[:7], [20.0, 0.0, 0.0, 5.0, 4.5, 1.9, 1], atol=1e-5)
    assert car[7] == 2  # two hits
    np.testing.assert_allclose(walker[:2], [10.0, 4.0], atol=1e-5)
    assert walker[2] == pytest.approx(-math.pi / 2) and walker[6] == 2
    assert len(visible_objects(truth, np.zeros((0, 2)))) == 0


def test_bev_pixels_map_to_the_ego_frame() -> None:
    bev = np.zeros((3, 128, 128), np.uint8)
    bev[0, 95, 64] = 128  # just ahead of the ego, right of its axis
    bev[0, 0, 0] = 255  # far ahead, far left
    bev[1, 50, 50] = 255  # an old sweep does not count
    pts = bev_hit_points(bev, 0.375, 96, 64)
    assert len(pts) == 2
    np.testing.assert_allclose(
        sorted(pts.tolist()), [[0.1875, -0.1875], [35.8125, 23.8125]]
    )


def test_future_waypoints_in_the_frame_of_the_tick() -> None:
    t = np.arange(100.0)
    poses = np.column_stack((np.zeros(100), t * 0.5, np.full(100, math.pi / 2)))
    wps = future_waypoints(poses, 10, 10, 6)
    np.testing.assert_allclose(wps, [[5.0 * k, 0.0] for k in range(1, 7)], atol=1e-5)
    assert future_waypoints(poses, 45, 10, 6) is None  # the future is not known yet
