"""LiDAR, BEV raster and camera strips see what is there."""

from __future__ import annotations

import math

import numpy as np
import pytest

from schemas.sim import SignalState
from services.sim.world.sensors import Scene, SensorRig, SensorSpec, cast
from services.sim.world.towns import load_town

EXACT = SensorSpec(
    lidar_noise_m=0.0, lidar_dropout=0.0, gnss_noise_m=0.0, compass_noise_rad=0.0
)


def wall(x0: float, y0: float, x1: float, y1: float) -> Scene:
    return Scene(
        np.array([[x0, y0, x1, y1]], np.float32),
        np.array([[0.5, 0.5, 0.5]], np.float32),
        np.array([True]),
    )


@pytest.mark.parametrize("distance", [5.0, 12.5, 25.0])
def test_ray_hits_a_wall_at_its_range(distance: float) -> None:
    dist, idx, _ = cast(
        np.array([0.0, 0.0]),
        np.array([0.0, math.pi / 4, math.pi]),
        wall(distance, -50, distance, 50).segments,
        40.0,
    )
    assert dist[0] == pytest.approx(distance, abs=1e-4)
    assert dist[1] == pytest.approx(distance * math.sqrt(2), abs=1e-3)
    assert idx[2] == -1 and dist[2] == pytest.approx(40.0)


def test_lidar_hits_lie_on_the_wall_and_show_in_the_bev_ahead() -> None:
    town = load_town("town02")
    rig = SensorRig(town, EXACT, np.random.default_rng(0))
    x, y, yaw = 500.0, 500.0, math.pi / 2  # far outside the town, facing north
    scene = wall(x - 20, y + 10, x + 20, y + 10)
    hits = rig.lidar(x, y, yaw, scene)
    assert len(hits) > 0
    np.testing.assert_allclose(hits[:, 1], y + 10, atol=1e-3)
    bev = rig.bev(x, y, yaw, scene)
    rows = np.flatnonzero(bev[0].max(axis=1) > 0)
    # 10 m ahead at 0.375 m/px above the ego row
    expected_row = EXACT.bev_ego_row_px - 10.0 / EXACT.bev_m_per_px
    assert rows.min() == pytest.approx(expected_row, abs=1.5)
    assert (
        bev[0][:, : EXACT.bev_ego_col_px].any()
        and bev[0][:, EXACT.bev_ego_col_px :].any()
    )


def test_earlier_sweep_channel_shows_where_things_were() -> None:
    town = load_town("town02")
    spec = SensorSpec(lidar_noise_m=0.0, lidar_dropout=0.0, history_ticks=2)
    rig = SensorRig(town, spec, np.random.default_rng(0))
    x, y, yaw = 500.0, 500.0, 0.0
    for k in range(3):  # an obstacle approaching the ego by 1 m per tick
        scene = wall(x + 15 - k, y - 3, x + 15 - k, y + 3)
        bev = rig.bev(x, y, yaw, scene)
    now_rows = np.flatnonzero(bev[0].max(axis=1) > 0)
    then_rows = np.flatnonzero(bev[1].max(axis=1) > 0)
    # the earlier sweep saw it 2 m farther ahead (smaller row index)
    assert then_rows.min() < now_rows.min()
    assert (now_rows.min() - then_rows.min()) * spec.bev_m_per_px == pytest.approx(
        2.0, abs=0.6
    )


def test_ground_channel_shows_lane_paint_brightest() -> None:
    town = load_town("town02")
    rig = SensorRig(town, EXACT, np.random.default_rng(0))
    lane = next(lane for lane in town.driving_lanes() if lane.length > 80)
    p = lane.position(40.0)
    bev = rig.bev(float(p[0]), float(p[1]), lane.heading_at(40.0), Scene.join())
    ground = bev[2]
    assert ground.max() == 255  # paint
    assert 0 < np.median(ground[ground > 0]) < 255  # asphalt and kerbs in between


def test_red_lamp_appears_red_in_the_front_strip() -> None:
    town = load_town("town02")
    rig = SensorRig(town, EXACT, np.random.default_rng(0))
    group = town.signal_groups[0]
    lane = town.lanes[group.lane_ids[0]]
    s = (lane.stop_s_m or lane.length) - 25.0
    p = lane.position(s)
    states = np.full(len(town.signal_groups), int(SignalState.GREEN), np.uint8)
    states[group.id] = int(SignalState.RED)
    front, _, _ = rig.cameras(
        float(p[0]), float(p[1]), lane.heading_at(s), Scene.join(), states
    )
    red = (front[:, 0] > 0.9) & (front[:, 1] < 0.2) & (front[:, 2] < 0.2)
    assert red.any()
    # the same lamp shows green when its group is green
    states[group.id] = int(SignalState.GREEN)
    front_green, _, _ = rig.cameras(
        float(p[0]), float(p[1]), lane.heading_at(s), Scene.join(), states
    )
    assert not ((front_green[:, 0] > 0.9) & (front_green[:, 1] < 0.2)).any()
    assert ((front_green[:, 1] > 0.9) & (front_green[:, 0] < 0.2)).any()


def test_stop_sign_shows_red_white_red() -> None:
    town = load_town("town06")
    rig = SensorRig(town, EXACT, np.random.default_rng(0))
    stop = town.stop_signs[0]
    lane = town.lanes[stop.lane_id]
    s = (lane.stop_s_m or lane.length) - 20.0
    p = lane.position(s)
    front, _, right = rig.cameras(
        float(p[0]),
        float(p[1]),
        lane.heading_at(s),
        Scene.join(),
        np.zeros(0, np.uint8),
    )
    strip = np.vstack((front, right))
    white = (strip[:, :3] > 0.95).all(axis=1)
    red = (strip[:, 0] > 0.8) & (strip[:, 1] < 0.1)
    assert white.any() and red.any()


def test_vehicles_hide_things_behind_them_but_not_lamps() -> None:
    town = load_town("town02")
    rig = SensorRig(town, EXACT, np.random.default_rng(0))
    group = town.signal_groups[0]
    lane = town.lanes[group.lane_ids[0]]
    s = (lane.stop_s_m or lane.length) - 25.0
    p, h = lane.position(s), lane.heading_at(s)
    ahead = lane.position(s + 6.0)
    d = np.array([math.cos(h), math.sin(h)])
    n = np.array([-d[1], d[0]])
    a, b = ahead + n * 5.0, ahead - n * 5.0
    truck = Scene(
        np.array([[a[0], a[1], b[0], b[1]]], np.float32),
        np.array([[0.2, 0.2, 0.8]], np.float32),
        np.array([False]),
    )
    states = np.full(len(town.signal_groups), int(SignalState.RED), np.uint8)
    front, _, _ = rig.cameras(float(p[0]), float(p[1]), h, truck, states)
    centre = front[len(front) // 2]
    assert centre[3] == pytest.approx(
        5.0, abs=0.2
    )  # the truck is 6 m ahead of the centre, 5 m of the camera
    assert (
        (front[:, 0] > 0.9) & (front[:, 1] < 0.2)
    ).any()  # the lamp on its pole is still seen


def test_gnss_and_compass_are_noisy_but_close() -> None:
    town = load_town("town02")
    rig = SensorRig(town, SensorSpec(), np.random.default_rng(0))
    fixes = np.array([rig.gnss(10.0, 20.0, 0.5) for _ in range(500)])
    assert fixes[:, 0].std() == pytest.approx(0.3, rel=0.2)
    assert fixes[:, 0].mean() == pytest.approx(10.0, abs=0.1)
    assert fixes[:, 2].mean() == pytest.approx(0.5, abs=0.01)


def test_rays_see_the_same_with_back_faces_dropped() -> None:
    from services.driving.geometry import box_corners

    rng = np.random.default_rng(4)
    n = 60
    r, a = rng.uniform(6.0, 35.0, n), rng.uniform(-math.pi, math.pi, n)
    corners = box_corners(
        r * np.cos(a),
        r * np.sin(a),
        rng.uniform(-math.pi, math.pi, n),
        rng.uniform(0.5, 5.0, n),
        rng.uniform(0.5, 2.5, n),
    )
    scene = Scene.boxes(corners, rng.random((n, 3)), False)
    angles = np.linspace(-math.pi, math.pi, 720, endpoint=False)
    for x, y in ((0.0, 0.0), (3.0, -2.0)):
        front = scene.facing(x, y)
        assert len(front.segments) < 0.6 * len(scene.segments)
        d_all, i_all, _ = cast(np.array([x, y]), angles, scene.segments, 40.0)
        d_front, i_front, _ = cast(np.array([x, y]), angles, front.segments, 40.0)
        assert (i_all >= 0).sum() > 100
        np.testing.assert_allclose(d_front, d_all, atol=1e-4)
        assert ((i_front >= 0) == (i_all >= 0)).all()
        np.testing.assert_allclose(
            front.colours[i_front[i_front >= 0]], scene.colours[i_all[i_all >= 0]]
        )
    # standing inside a box, its walls all around are still seen
    cx, cy = float(corners[0, :, 0].mean()), float(corners[0, :, 1].mean())
    inside = scene.facing(cx, cy)
    d_in, _, _ = cast(np.array([cx, cy]), angles, inside.segments, 40.0)
    assert (d_in < 3.0).all()
