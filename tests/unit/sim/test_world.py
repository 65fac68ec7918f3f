"""The world: infractions as the Leaderboard counts them, determinism, traffic."""

from __future__ import annotations

import numpy as np
import pytest

from schemas.route import RouteSpec, ScenarioSpec, ScenarioType, TrafficSpec
from schemas.sim import ActorKind
from services.driving.kinematics import EGO_WHEELBASE_M, EgoParams, pure_pursuit_steer
from services.sim.world.world import Control, World

NO_TRAFFIC = TrafficSpec(vehicles=0, pedestrians=0, parked=0)


def blind(world: World, speed_mps: float = 6.0, lateral_m: float = 0.0) -> Control:
    """Follows the route at a fixed speed and ignores everything else."""
    e = world.ego
    route = world.route.dense
    i = int(np.argmin(np.hypot(route[:, 0] - e.x, route[:, 1] - e.y)))
    j = min(i + 6, len(route) - 1)
    target = route[j : j + 1].copy()
    if lateral_m:
        d = route[min(j + 1, len(route) - 1)] - route[j - 1]
        n = np.array([-d[1], d[0]]) / max(np.linalg.norm(d), 1e-6)
        target = target + lateral_m * n
    delta = pure_pursuit_steer(
        np.array([e.x]),
        np.array([e.y]),
        np.array([e.yaw]),
        target,
        EGO_WHEELBASE_M,
        EgoParams.max_steer_rad,
    )[0]
    steer = float(delta / EgoParams.max_steer_rad)
    if e.v < speed_mps:
        return Control(steer=steer, throttle=0.6)
    return Control(steer=steer, brake=0.1 if e.v > speed_mps + 0.5 else 0.0)


def assert_traffic_flows(world: World, seconds: float) -> None:
    """Background traffic keeps moving without NPC collisions for
    ``seconds``, the ego parked at its start."""
    speeds = []
    for _ in range(round(seconds / world.dt)):
        world.step(Control(brake=1.0))
        speeds.append(world.traffic.v[world.traffic.mode == 1].mean())
    assert world.physics.npc_contacts == 0
    assert np.mean(speeds) > 2.5


def run(world: World, controller, seconds: float) -> list:
    events = []
    for _ in range(int(seconds / world.dt)):
        events += world.step(controller(world))
        if world.ended:
            break
    return events


def kinds(world: World) -> list[str]:
    return [str(i.kind) for i in world.scorer.infractions]


def _force_red_ahead(world: World) -> None:
    town = world.town
    approach = next(
        lane for lane in world.route.lane_ids if lane in town.signal_of_lane
    )
    ours = town.signal_groups[town.signal_of_lane[approach]]
    cross = next(
        g
        for g in town.signal_groups
        if g.junction_id == ours.junction_id and g.green_start_s != ours.green_start_s
    )
    world.force_green(cross.id, 120.0)


def test_running_a_red_light_is_an_infraction_and_green_is_not() -> None:
    spec = RouteSpec(
        id="red",
        town="town02",
        path=["a1", "b1", "c1"],
        start_frac=0.7,
        end_frac=0.4,
        traffic=NO_TRAFFIC,
    )
    world = World(spec, seed=0)
    _force_red_ahead(world)
    run(world, blind, 25.0)
    assert kinds(world).count("red_light") == 1
    assert world.scorer.penalty == pytest.approx(0.7)

    green = World(spec, seed=0)
    town = green.town
    approach = next(
        lane for lane in green.route.lane_ids if lane in town.signal_of_lane
    )
    green.force_green(town.signal_of_lane[approach], 120.0)
    run(green, blind, 25.0)
    assert "red_light" not in kinds(green)


def test_stop_sign_must_be_stopped_at() -> None:
    spec = RouteSpec(
        id="stop",
        town="town06",
        path=["b1", "b2", "b3"],
        start_frac=0.6,
        end_frac=0.5,
        traffic=NO_TRAFFIC,
    )
    world = World(spec, seed=0)
    run(world, blind, 30.0)
    assert kinds(world) == ["stop_infraction"]

    careful = World(spec, seed=0)
    stop = next(
        s for s in careful.town.stop_signs if s.lane_id in careful.route.lane_ids
    )
    line = stop.stop_line.mean(axis=0)
    state = {"stopped_for": 0.0}

    def stopper(w: World) -> Control:
        c = blind(w)
        ahead = np.hypot(line[0] - w.ego.x, line[1] - w.ego.y)
        if state["stopped_for"] < 1.0 and ahead < 6.0:
            if w.ego.v < 0.05:
                state["stopped_for"] += w.dt
            return Control(steer=c.steer, brake=1.0)
        return c

    run(careful, stopper, 40.0)
    assert "stop_infraction" not in kinds(careful)
    assert careful.scorer.completion_pct > 90.0


def test_hitting_a_construction_barrier_is_a_layout_collision() -> None:
    spec = RouteSpec(
        id="cz",
        town="town02",
        path=["a1", "b1", "c1"],
        start_frac=0.2,
        traffic=NO_TRAFFIC,
        scenarios=[ScenarioSpec(type=ScenarioType.CONSTRUCTION_ZONE, trigger_m=10.0)],
    )
    world = World(spec, seed=0)
    run(world, blind, 15.0)
    found = kinds(world)
    assert found and set(found) == {"collisions_layout"}
    assert world.scorer.penalty == pytest.approx(0.65 ** len(found))


def test_rear_ending_a_braking_lead_car_is_a_vehicle_collision() -> None:
    spec = RouteSpec(
        id="lead",
        town="town01",
        path=["w", "s"],
        start_frac=0.05,
        traffic=NO_TRAFFIC,
        scenarios=[ScenarioSpec(type=ScenarioType.LEAD_VEHICLE_BRAKE, trigger_m=20.0)],
    )
    world = World(spec, seed=0)
    events = run(world, lambda w: blind(w, speed_mps=12.0), 20.0)
    assert "collisions_vehicle" in kinds(world)
    triggered = [e for e in events if e.kind == "scenario_triggered"]
    assert len(triggered) == 1 and triggered[0].detail["type"] == "lead_vehicle_brake"


def test_driving_off_the_road_counts_outside_lanes_then_deviation() -> None:
    spec = RouteSpec(
        id="off", town="town01", path=["w", "s"], start_frac=0.05, traffic=NO_TRAFFIC
    )
    world = World(spec, seed=0)
    run(world, lambda w: blind(w, lateral_m=12.0 if w.t > 3.0 else 0.0), 40.0)
    record = world.scorer.finish(duration_system_s=0.0)
    assert record["infractions"]["outside_route_lanes"]
    assert record["scores"]["score_penalty"] < 1.0


def test_same_seed_same_world_and_another_seed_other_traffic() -> None:
    spec = RouteSpec(
        id="det",
        town="town02",
        path=["a1", "b1", "b2"],
        traffic=TrafficSpec(vehicles=25, pedestrians=6),
    )

    def trajectory(seed: int) -> tuple[np.ndarray, np.ndarray]:
        world = World(spec, seed=seed)
        run(world, blind, 10.0)
        truth = world.truth()
        return np.array([world.ego.x, world.ego.y, world.ego.v]), truth.states

    ego_a, npcs_a = trajectory(5)
    ego_b, npcs_b = trajectory(5)
    _, npcs_c = trajectory(6)
    np.testing.assert_array_equal(ego_a, ego_b)
    np.testing.assert_array_equal(npcs_a, npcs_b)
    assert npcs_a.shape != npcs_c.shape or not np.array_equal(npcs_a, npcs_c)


@pytest.mark.parametrize(
    "town,path", [("town02", ["a1", "b1", "b2"]), ("town06", ["a1", "b1", "b2"])]
)
def test_background_traffic_flows_without_collisions(
    town: str, path: list[str]
) -> None:
    spec = RouteSpec(
        id="traffic",
        town=town,
        path=path,
        traffic=TrafficSpec(vehicles=40, pedestrians=10),
    )
    assert_traffic_flows(World(spec, seed=11), 60.0)


def test_control_loss_scenario_perturbs_the_applied_steering() -> None:
    spec = RouteSpec(
        id="cl",
        town="town01",
        path=["w", "s"],
        start_frac=0.05,
        traffic=NO_TRAFFIC,
        scenarios=[ScenarioSpec(type=ScenarioType.CONTROL_LOSS, trigger_m=5.0)],
    )
    world = World(spec, seed=0)
    applied = []
    for _ in range(200):
        world.step(Control(steer=0.0, throttle=0.4))
        applied.append(world.ego.applied.steer)
    assert np.abs(applied).max() > 0.02


def test_sensor_frame_and_truth_have_the_documented_shapes() -> None:
    from services.sim import adapters

    spec = RouteSpec(
        id="shape",
        town="town02",
        path=["a1", "b1"],
        traffic=TrafficSpec(vehicles=5, pedestrians=2),
    )
    world = World(spec, seed=0)
    world.step(Control())
    frame = adapters.sensor_frame(world, world.read_sensors())
    assert frame.lidar_bev.shape == (3, 128, 128) and frame.lidar_bev.dtype == np.uint8
    assert frame.camera_front.shape == (128, 4)
    assert len(frame.route_xy_m) == len(frame.route_commands) >= 2
    truth = adapters.world_truth(world, world.truth())
    assert len(truth.actor_ids) == len(truth.actor_states) == len(truth.actor_flags)
    assert 1 not in truth.actor_ids.tolist()  # the ego is reported apart


@pytest.mark.slow
def test_expert_route_records_repeat_exactly_for_a_seed() -> None:
    """Lockstep runs are bit-for-bit repeatable: same seed, same record."""
    from services.driving import map_codec
    from services.sim import adapters
    from services.sim.expert import Expert

    spec = RouteSpec(
        id="repeat",
        town="town02",
        path=["a1", "b1", "b2"],
        start_frac=0.3,
        end_frac=0.5,
        traffic=TrafficSpec(vehicles=20, pedestrians=6),
    )

    def record(seed: int) -> dict:
        world = World(spec, seed=seed)
        expert = Expert(map_codec.town_from_map(map_codec.map_data(world.town)))
        while world.ended is None and world.t < 120.0:
            world.step(expert.act(adapters.world_truth(world, world.truth())))
        result = world.scorer.finish(duration_system_s=0.0)
        result["meta"].pop("duration_system")
        return result

    first, again = record(3), record(3)
    assert first == again
    assert first["status"] == "Completed"


def test_npcs_decide_a_tick_on_the_world_before_the_egos_control() -> None:
    """A car right behind the ego drives the same next tick whatever the ego
    does in it (NPCs plan on the tick's snapshot, as CARLA's traffic manager
    does), so a service can let them decide while it waits for the control;
    on the tick after, the follower reacts."""
    spec = RouteSpec(
        id="follow", town="town02", path=["a1", "b1", "b2"], traffic=NO_TRAFFIC
    )

    def world_with_a_follower() -> tuple[World, int]:
        world = World(spec, seed=1)
        run(world, blind, 4.0)
        follower = world.spawn_vehicle(world.ego_lane, world.ego_s - 9.0, v=world.ego.v)
        run(world, blind, 1.0)
        return world, follower

    def follower_state(world: World, aid: int) -> np.ndarray:
        slot = world.traffic.slot_of(aid)
        assert slot is not None
        tr = world.traffic
        return np.array([tr.x[slot], tr.y[slot], tr.v[slot], tr.accel[slot]])

    brake, throttle = Control(brake=1.0), Control(throttle=1.0)
    a, aid_a = world_with_a_follower()
    b, aid_b = world_with_a_follower()
    a.prepare()
    a.prepare()  # a second call before the step changes nothing
    a.step(brake)
    b.step(throttle)  # prepares by itself
    assert a.ego.v < b.ego.v
    np.testing.assert_array_equal(follower_state(a, aid_a), follower_state(b, aid_b))
    a.step(brake)
    b.step(throttle)
    assert follower_state(a, aid_a)[3] < follower_state(b, aid_b)[3]


@pytest.mark.parametrize("town", ["town02", "town06"])
def test_roadside_props_stand_off_the_route_and_traffic_goes_round(town: str) -> None:
    spec = RouteSpec(
        id="props",
        town=town,
        path=["a1", "b1", "b2"],
        traffic=TrafficSpec(vehicles=30, pedestrians=6, props=15),
    )
    world = World(spec, seed=4)
    assert len(world.props) == 15
    assert {p["label"] for p in world.props} <= {
        "static.triangle",
        "static.cone",
        "static.barrier",
    }
    truth = world.truth()
    assert int(np.sum(truth.kinds == int(ActorKind.STATIC))) == 15
    route_lanes = set(world.route.lane_ids)
    on_kerb = on_road = 0
    for p in world.props:
        reach = max(p["length"], p["width"]) / 2
        touched = [
            world.town.lanes[lane_id]
            for lane_id, _s, _off, dist in world.town.index.nearby(p["x"], p["y"], 6.0)
            if dist < world.town.lanes[lane_id].width_m / 2 + reach
        ]
        on_road += bool(touched)
        on_kerb += not touched
        # never on the route, nor in a junction
        assert all(t.id not in route_lanes and not t.is_connector for t in touched)
    assert on_kerb >= 5 and on_road >= 1
    assert world.traffic.blocked_lanes and not (
        world.traffic.blocked_lanes & route_lanes
    )
    assert_traffic_flows(world, 30.0)
    # without props asked for, none
    assert World(spec.model_copy(update={"traffic": NO_TRAFFIC}), seed=4).props == []
