"""The expert's decisions in constructed scenes: signals, stop signs, right
of way, car following and passing a blocker."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from schemas.common import ActorFlag, VehicleMode
from schemas.route import RouteSpec, TrafficSpec
from schemas.sim import SignalState, TurnKind
from services.driving import map_codec
from services.driving.right_of_way import RightOfWayConfig
from services.sim import adapters
from services.sim.expert import Expert, ExpertConfig
from services.sim.world.traffic import TrafficConfig
from services.sim.world.world import World, WorldConfig

NO_TRAFFIC = TrafficSpec(vehicles=0, pedestrians=0, parked=0)


def scene(town: str, path: list[str], start_frac: float, end_frac: float = 0.6):
    spec = RouteSpec(
        id=f"{town}-scene",
        town=town,
        path=path,
        start_frac=start_frac,
        end_frac=end_frac,
        traffic=NO_TRAFFIC,
    )
    world = World(spec, seed=0)
    expert = Expert(map_codec.town_from_map(map_codec.map_data(world.town)))
    return world, expert


def drive(world: World, expert: Expert, seconds: float, log: list | None = None):
    """Run the closed loop; ``log`` collects (t, reason, speed, progress)."""
    for _ in range(int(seconds / world.dt)):
        if world.ended:
            break
        world.step(expert.act(adapters.world_truth(world, world.truth())))
        if log is not None:
            log.append((world.t, expert.debug.reason, world.ego.v, world.progress_m))


def infractions(world: World) -> list[str]:
    return [str(i.kind) for i in world.scorer.infractions]


def _our_group(world: World) -> int:
    town = world.town
    lane = next(lane for lane in world.route.lane_ids if lane in town.signal_of_lane)
    return town.signal_of_lane[lane]


def _leads_to(town, connector: int, node: str) -> bool:
    return town.lanes[town.lanes[connector].successors[0]].to_node == node


def test_waits_at_a_red_light_and_crosses_on_green() -> None:
    world, expert = scene("town02", ["a2", "b2", "c2"], 0.5)
    town = world.town
    ours = town.signal_groups[_our_group(world)]
    cross = next(
        g
        for g in town.signal_groups
        if g.junction_id == ours.junction_id and g.green_start_s != ours.green_start_s
    )
    world.force_green(cross.id, 20.0)
    log: list = []
    drive(world, expert, 18.0, log)
    assert log[-1][1] == "red light" and world.ego.v < 0.05
    stop_line = world.route.lane_ids[0]
    assert world.ego_lane == stop_line  # it stands before the junction
    world.force_green(ours.id, 30.0)
    drive(world, expert, 15.0)
    assert world.town.lanes[world.ego_lane].road_id != town.lanes[stop_line].road_id
    assert "red_light" not in infractions(world)


def test_stops_for_a_yellow_it_can_stop_for_but_not_for_one_it_cannot() -> None:
    world, expert = scene("town02", ["a2", "b2", "c2"], 0.5)
    group = _our_group(world)
    world.force_green(group, 60.0)
    drive(world, expert, 1.0)
    truth = adapters.world_truth(world, world.truth())
    states = truth.signal_states.copy()
    states[group] = int(SignalState.YELLOW)
    lane = world.town.lanes[world.route.lane_ids[0]]

    def ego_at(front_m: float, speed_mps: float):
        x, y = lane.position(lane.stop_s_m - front_m - truth.ego.length_m / 2)
        ego = truth.ego.model_copy(
            update={"x_m": float(x), "y_m": float(y), "speed_mps": speed_mps}
        )
        return truth.model_copy(update={"signal_states": states, "ego": ego})

    expert.act(ego_at(16.0, 8.0))  # 8 m/s stops in 8 m at 4 m/s^2
    assert expert.debug.reason == "yellow light"
    # 10 m/s and 6 m before the line: too late to stop, go on
    control = expert.act(ego_at(6.0, 10.0))
    assert expert.debug.reason != "yellow light" and control.brake == 0.0


def test_stops_fully_at_a_stop_sign_then_goes() -> None:
    world, expert = scene("town06", ["b2", "a2", "a3"], 0.6)
    log: list = []
    drive(world, expert, 25.0, log)
    reasons = [r for _, r, _, _ in log]
    assert "stop sign" in reasons and "stop sign wait" in reasons
    waited = [v for _, r, v, _ in log if r == "stop sign wait"]
    assert min(waited) < 0.05
    assert "stop_infraction" not in infractions(world)
    assert world.progress_m > world.route.length_m * 0.5


def test_yields_to_a_car_on_the_major_road_then_turns() -> None:
    world, expert = scene("town06", ["b2", "a2", "a1"], 0.75)
    town = world.town
    # a car on the major road from a3, going straight on towards a1
    major = town.road_between("a3", "a2").lanes_towards("a2")[0]
    straight = next(c for c in town.lanes[major].successors if _leads_to(town, c, "a1"))
    lane = town.lanes[major]
    car = world.spawn_vehicle(major, lane.length - 60.0, v=8.0)
    world.set_route(car, [straight])
    log: list = []
    drive(world, expert, 30.0, log)
    reasons = [r for _, r, _, _ in log]
    assert "yield" in reasons
    # it went only once the car had gone by, and without touching it
    assert not [k for k in infractions(world) if k.startswith("collisions")]
    assert world.progress_m > world.route.length_m * 0.5


def test_a_left_turner_waits_for_oncoming_traffic_on_green() -> None:
    world, expert = scene("town02", ["a2", "b2", "b3"], 0.55)
    town = world.town
    world.force_green(_our_group(world), 60.0)
    oncoming = town.road_between("c2", "b2").lanes_towards("b2")[0]
    straight = next(
        c for c in town.lanes[oncoming].successors if _leads_to(town, c, "a2")
    )
    lane = town.lanes[oncoming]
    for k in range(2):
        car = world.spawn_vehicle(oncoming, lane.length - 50.0 - 25.0 * k, v=9.0)
        world.set_route(car, [straight])
    log: list = []
    drive(world, expert, 30.0, log)
    assert "yield" in [r for _, r, _, _ in log]
    assert not [k for k in infractions(world) if k.startswith("collisions")]
    assert world.progress_m > world.route.length_m * 0.5


def test_follows_a_slow_car_at_a_distance() -> None:
    world, expert = scene("town01", ["w", "s"], 0.05, 0.9)
    lane_id = world.route.lane_ids[0]
    s = world.town.lanes[lane_id].centre.project(world.ego.x, world.ego.y)[0]
    car = world.spawn_vehicle(lane_id, s + 40.0, v=5.0)
    world.override_speed(car, 5.0)
    log: list = []
    drive(world, expert, 40.0, log)
    assert log[-1][1] == f"following {car}"
    assert abs(world.ego.v - 5.0) < 0.8
    truth = world.truth()
    gap = np.hypot(*(truth.states[0, :2] - np.array([world.ego.x, world.ego.y])))
    assert 8.0 < gap < 25.0
    assert not infractions(world)


def test_passes_a_broken_down_car_through_the_free_oncoming_lane() -> None:
    world, expert = scene("town01", ["w", "s"], 0.05, 0.5)
    lane_id = world.route.lane_ids[0]
    s = world.town.lanes[lane_id].centre.project(world.ego.x, world.ego.y)[0]
    world.spawn_vehicle(
        lane_id,
        s + 60.0,
        flags=ActorFlag.STATIC | ActorFlag.HAZARD,
        mode=VehicleMode.PARKED,
    )
    passing = []
    for _ in range(int(40.0 / world.dt)):
        world.step(expert.act(adapters.world_truth(world, world.truth())))
        passing.append(expert.debug.passing)
    assert any(passing)
    assert world.progress_m > 80.0
    assert not [k for k in infractions(world) if k.startswith("collisions")]


def _lane_s(world: World) -> tuple[int, float]:
    lane_id = world.route.lane_ids[0]
    s = world.town.lanes[lane_id].centre.project(world.ego.x, world.ego.y)[0]
    return lane_id, s


def _collisions(world: World) -> list[str]:
    return [k for k in infractions(world) if k.startswith("collisions")]


def test_passes_a_double_parked_car_on_a_narrow_street_when_the_way_is_clear() -> None:
    # town07: 3 m residential lanes with cars parked along the kerbs
    world, expert = scene("town07", ["a1", "b1", "c1"], 0.1, 0.5)
    lane_id, s = _lane_s(world)
    world.spawn_vehicle(
        lane_id,
        s + 45.0,
        flags=ActorFlag.STATIC | ActorFlag.HAZARD,
        mode=VehicleMode.PARKED,
        lateral_m=-0.5,
    )
    passing = []
    for _ in range(int(35.0 / world.dt)):
        world.step(expert.act(adapters.world_truth(world, world.truth())))
        passing.append(expert.debug.passing)
    assert any(passing)
    assert world.progress_m > 70.0
    assert not _collisions(world)


def test_waits_behind_a_double_parked_car_while_oncoming_cars_come() -> None:
    world, expert = scene("town07", ["a1", "b1", "c1"], 0.1, 0.5)
    lane_id, s = _lane_s(world)
    lane = world.town.lanes[lane_id]
    blocker_s = s + 35.0
    world.spawn_vehicle(
        lane_id,
        blocker_s,
        flags=ActorFlag.STATIC | ActorFlag.HAZARD,
        mode=VehicleMode.PARKED,
        lateral_m=-0.5,
    )
    oncoming = lane.left_id
    spawn_at = {2.0, 6.0, 10.0}
    cars: list[int] = []
    out_while_oncoming = []
    started = None
    for _ in range(int(50.0 / world.dt)):
        if any(abs(world.t - t0) < world.dt / 2 for t0 in spawn_at):
            cars.append(world.spawn_vehicle(oncoming, 3.0, v=7.0))
        world.step(expert.act(adapters.world_truth(world, world.truth())))
        _, offset = lane.centre.project(world.ego.x, world.ego.y)
        # an oncoming car still ahead of the ego, heading for it
        ahead = [
            c
            for c in cars
            if (slot := world.traffic.slot_of(c)) is not None
            and world.traffic.lane[slot] == oncoming
            and lane.centre.project(world.traffic.x[slot], world.traffic.y[slot])[0]
            > lane.centre.project(world.ego.x, world.ego.y)[0]
        ]
        if offset > 1.0:
            started = world.t if started is None else started
            out_while_oncoming.append(len(ahead))
    assert len(cars) == 3
    assert started is not None and started > 10.0  # it waited for the stream
    assert max(out_while_oncoming) == 0  # never in their lane while they came
    assert world.progress_m > 60.0
    assert not _collisions(world)


def _junction_scene(path: list[str], start_frac: float):
    """A town02 route through a junction whose light stays green; its connector."""
    world, expert = scene("town02", path, start_frac)
    world.force_green(_our_group(world), 120.0)
    conn = next(
        lane for lane in world.route.lane_ids if world.town.lanes[lane].is_connector
    )
    return world, expert, conn


def test_gets_round_a_broken_down_car_inside_a_junction() -> None:
    world, expert, conn = _junction_scene(["a2", "b2", "c2"], 0.5)
    world.spawn_vehicle(
        conn,
        world.town.lanes[conn].length / 2,
        flags=ActorFlag.STATIC | ActorFlag.HAZARD,
        mode=VehicleMode.PARKED,
    )
    drive(world, expert, 45.0)
    exit_lane = world.route.lane_ids[-1]
    assert world.ego_lane == exit_lane
    assert not _collisions(world)


def test_clears_a_cone_on_the_inside_of_a_tight_turn() -> None:
    world, expert, conn = _junction_scene(["a2", "b2", "b1"], 0.6)
    lane = world.town.lanes[conn]
    s = lane.length / 2
    h = lane.heading_at(s)
    inside = lane.position(s) + np.array([np.sin(h), -np.cos(h)]) * (
        lane.width_m / 2 - 0.3
    )  # a right turn: the inside is on the right
    world.add_prop(
        float(inside[0]), float(inside[1]), h, 0.45, 0.45, (1, 0.4, 0), "static.cone"
    )
    drive(world, expert, 30.0)
    assert world.ego_lane == world.route.lane_ids[-1]
    assert not _collisions(world)


def _minor_road_left_into_a_stream(courtesy_after_s: float | None, seconds: float):
    """town06: the ego turns left from the minor road at b1's minor-stop
    junction while cars come along the major road from both sides every
    2.5 s, too close for a left turn ever to fit between them."""
    rules = RightOfWayConfig()
    if courtesy_after_s is not None:
        rules = replace(rules, courtesy_after_s=courtesy_after_s)
    spec = RouteSpec(
        id="town06-minor-left",
        town="town06",
        path=["b2", "b1", "c1"],
        start_frac=0.6,
        end_frac=0.4,
        traffic=NO_TRAFFIC,
    )
    world = World(
        spec, seed=0, config=WorldConfig(traffic=TrafficConfig(right_of_way=rules))
    )
    expert_rules = replace(rules, stop_wait_s=ExpertConfig().right_of_way.stop_wait_s)
    expert = Expert(
        map_codec.town_from_map(map_codec.map_data(world.town)),
        ExpertConfig(right_of_way=expert_rules),
    )
    town = world.town
    junction = next(j for j in town.junctions if j.node == "b1")
    streams = []
    for conn in junction.connectors:
        lane = town.lanes[conn]
        approach = town.lanes[lane.predecessors[0]]
        if lane.turn is TurnKind.STRAIGHT and approach.road_id in junction.major_roads:
            streams.append((approach.id, conn, lane.successors[0]))
    assert len(streams) == 2
    exit_lane = world.route.lane_ids[-1]
    through_at = None
    for k in range(int(seconds / world.dt)):
        if k % int(2.5 / world.dt) == 0:
            for approach, conn, out in streams:
                car = world.spawn_vehicle(approach, 5.0, v=9.0)
                world.traffic.set_route(world.traffic.slot_of(car), [conn, out])
        world.step(expert.act(adapters.world_truth(world, world.truth())))
        if through_at is None and world.ego_lane == exit_lane:
            through_at = world.t
    return world, through_at


def test_gets_out_of_a_minor_road_into_a_busy_major_road_after_a_bounded_wait() -> None:
    world, through_at = _minor_road_left_into_a_stream(None, 60.0)
    assert through_at is not None and through_at < 55.0
    assert not _collisions(world)
    assert not infractions(world)
    # without the courtesy of the major road it would still stand there
    world, through_at = _minor_road_left_into_a_stream(1e9, 60.0)
    assert through_at is None
