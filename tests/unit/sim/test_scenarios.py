"""Every scenario type triggers where its spec says and creates its situation.

The ego drives blind (fixed speed along the route, ignoring everything),
so what is checked is the world's doing, not the expert's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from schemas.common import ActorFlag
from schemas.route import RouteSpec, ScenarioSpec, ScenarioType, TrafficSpec
from schemas.sim import ActorKind, SignalState
from services.driving.control import STOP_DECEL_MPS2
from services.driving.geometry import wrap_angle
from services.sim.world.world import TruthState, World
from tests.unit.sim.test_world import blind

T = ScenarioType
NO_TRAFFIC = TrafficSpec(vehicles=0, pedestrians=0, parked=0)
RURAL = ("town01", ["w", "s"], 0.05, 0.6)
"""A long two-way rural road."""
STRAIGHT_ON = ("town02", ["a2", "b2", "c2"], 0.1, 0.5)
"""Straight through a signalised 4-way junction."""
LEFT_TURN = ("town02", ["a2", "b2", "b3"], 0.1, 0.5)
RIGHT_TURN = ("town02", ["a2", "b2", "b1"], 0.1, 0.5)
STOP_JUNCTION = ("town06", ["b1", "b2", "b3"], 0.1, 0.5)
"""Straight through an all-way stop."""


@dataclass
class Run:
    world: World
    before: TruthState
    """Actors when the route was loaded."""
    at_trigger: TruthState
    """Actors on the tick the scenario fired."""
    after: TruthState
    """Actors some seconds later."""
    progress_after_m: float
    progress_before_m: float
    progress_at_m: float
    applied_steer: list[tuple[float, float]]
    """(sim time, applied steer) of every tick."""
    trigger_t: float
    detail: dict


def run(
    kind: ScenarioType,
    where: tuple[str, list[str], float, float],
    trigger_m: float,
    after_s: float,
    speed_mps: float = 7.0,
) -> Run:
    town, path, start, end = where
    spec = RouteSpec(
        id=f"{kind.value}-test",
        town=town,
        path=path,
        start_frac=start,
        end_frac=end,
        traffic=NO_TRAFFIC,
        scenarios=[ScenarioSpec(type=kind, trigger_m=trigger_m)],
    )
    world = World(spec, seed=0)
    before = world.truth()
    history = [world.progress_m]
    steer: list[tuple[float, float]] = []
    fired: tuple[float, float, float, TruthState, dict] | None = None
    while world.ended is None and world.t < 120.0:
        events = world.step(blind(world, speed_mps=speed_mps))
        steer.append((world.t, world.ego.applied.steer))
        triggered = [e for e in events if e.kind == "scenario_triggered"]
        if fired is None and triggered:
            fired = (
                history[-2],
                history[-1],
                world.t,
                world.truth(),
                dict(triggered[0].detail),
            )
        history.append(world.progress_m)
        if fired is not None and world.t > fired[2] + after_s:
            break
    assert fired is not None, f"{kind.value} never fired"
    return Run(
        world,
        before,
        fired[3],
        world.truth(),
        world.progress_m,
        fired[0],
        fired[1],
        steer,
        fired[2],
        fired[4],
    )


def assert_fired_at_its_trigger(r: Run, requested_m: float) -> None:
    """It fired where its spot says, and the event says how far the spot is
    from the requested trigger."""
    (scenario,) = r.world.scenarios
    trigger_m = scenario.trigger_m
    # the world checks the trigger at the start of a tick with the progress
    # the scorer reached on the one before
    assert r.progress_before_m < trigger_m <= r.progress_at_m + 1e-6
    assert r.detail["requested_trigger_m"] == pytest.approx(requested_m)
    assert r.detail["shift_m"] == pytest.approx(trigger_m - requested_m, abs=0.01)


def vehicles(truth: TruthState) -> np.ndarray:
    return np.flatnonzero(truth.kinds == int(ActorKind.VEHICLE))


def ahead_on_route(world: World, truth: TruthState, k: int, progress_m: float) -> float:
    """Distance along the route from ``progress_m`` to actor ``k`` (inf if off it)."""
    route = world.route.dense
    x, y = truth.states[k, :2]
    d = np.hypot(route[:, 0] - x, route[:, 1] - y)
    i = int(np.argmin(d))
    if d[i] > 2.5:
        return math.inf
    s = np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(route, axis=0).T))))
    return float(s[i] - progress_m)


def oncoming(world: World, truth: TruthState) -> list[int]:
    """Moving vehicles heading against the ego on a lane beside its route."""
    out = []
    for k in vehicles(truth):
        lane = int(truth.lanes[k])
        if lane < 0 or truth.states[k, 3] < 1.0:
            continue
        left = world.town.lanes[lane].left_id
        if (
            left in world.route.lane_ids
            and not world.town.lanes[lane].left_same_direction
        ):
            out.append(int(k))
    return out


def test_control_loss_perturbs_the_steering_only_after_its_trigger() -> None:
    r = run(T.CONTROL_LOSS, RURAL, 30.0, 4.0)
    assert_fired_at_its_trigger(r, 30.0)
    before = [abs(s) for t, s in r.applied_steer if t < r.trigger_t]
    after = [abs(s) for t, s in r.applied_steer if r.trigger_t <= t < r.trigger_t + 2]
    assert max(before) < 0.02 < max(after)


def test_lead_vehicle_appears_ahead_then_brakes_to_a_stop() -> None:
    r = run(T.LEAD_VEHICLE_BRAKE, RURAL, 30.0, 9.0, speed_mps=5.0)
    assert_fired_at_its_trigger(r, 30.0)
    assert len(vehicles(r.before)) == 0
    (k,) = vehicles(r.at_trigger)
    assert 15.0 < ahead_on_route(r.world, r.at_trigger, k, r.progress_at_m) < 35.0
    assert r.at_trigger.states[k, 3] > 4.0
    (k,) = vehicles(r.after)
    assert r.after.states[k, 3] < 0.1  # it braked hard and stands


def test_occluded_pedestrian_steps_out_from_behind_a_van() -> None:
    r = run(T.OCCLUDED_PEDESTRIAN, RURAL, 30.0, 3.0)
    assert_fired_at_its_trigger(r, 30.0)
    vans = [p for p in r.world.props if p["label"] == "static.van"]
    assert len(vans) == 1
    peds = np.flatnonzero(r.before.kinds == int(ActorKind.PEDESTRIAN))
    assert len(peds) == 1 and r.before.states[peds[0], 3] == 0.0
    van = np.array([vans[0]["x"], vans[0]["y"]])
    # hidden beside the van until the trigger, then walking into the road
    assert np.hypot(*(r.at_trigger.states[peds[0], :2] - van)) < 6.0
    assert r.after.states[peds[0], 3] > 1.0
    lane = r.world.town.lanes[r.world.route.lane_ids[0]]
    _, offset = lane.centre.project(*r.after.states[peds[0], :2])
    assert abs(offset) < lane.width_m  # in or next to the ego lane by now


def test_cyclist_crosses_the_exit_road_after_a_turn() -> None:
    r = run(T.CYCLIST_AFTER_TURN, RIGHT_TURN, 40.0, 12.0)
    assert_fired_at_its_trigger(r, 40.0)
    bikes = np.flatnonzero(r.after.kinds == int(ActorKind.BICYCLE))
    assert len(bikes) == 1
    exit_lane = r.world.town.lanes[r.world.route.lane_ids[-1]]
    s, offset = exit_lane.centre.project(*r.after.states[bikes[0], :2])
    assert s < 30.0  # just past the junction
    assert r.after.states[bikes[0], 3] > 0.0 or abs(offset) > exit_lane.width_m / 2


@pytest.mark.parametrize("speed_mps", [4.0, 7.0, 13.0])
def test_the_cyclist_sets_off_only_while_the_ego_can_stop_before_it(
    speed_mps: float,
) -> None:
    """Judged from the ego's actual progress and speed: ahead of an ego that
    can still stop, behind one that no longer could (never into its side)."""
    town, path, start, end = RIGHT_TURN
    spec = RouteSpec(
        id="cyclist-timing",
        town=town,
        path=path,
        start_frac=start,
        end_frac=end,
        traffic=NO_TRAFFIC,
        scenarios=[ScenarioSpec(type=T.CYCLIST_AFTER_TURN, trigger_m=40.0)],
    )
    world = World(spec, seed=0)
    (scenario,) = world.scenarios
    set_off = None
    while world.ended is None and world.t < 60.0 and set_off is None:
        world.step(blind(world, speed_mps=speed_mps))
        bikes = [w for w in world.peds.walkers if w.kind is ActorKind.BICYCLE]
        if bikes and bikes[0].v > 0.0:
            set_off = (scenario.crossing_m - world.progress_m, world.ego.v)
    assert set_off is not None
    ahead_m, v = set_off
    stop_m = v * v / (2 * STOP_DECEL_MPS2) + world.ego.length / 2
    if speed_mps < 10.0:
        assert stop_m < ahead_m < 4.0 * speed_mps  # ahead of it, in good time
    else:
        assert ahead_m < -world.ego.length  # behind it
    assert not [
        i for i in world.scorer.infractions if str(i.kind).startswith("collisions")
    ]


def test_slow_lead_vehicle_drives_at_a_third_of_the_limit() -> None:
    r = run(T.SLOW_LEAD_VEHICLE, RURAL, 30.0, 8.0, speed_mps=3.0)
    assert_fired_at_its_trigger(r, 30.0)
    (k,) = vehicles(r.after)
    limit = r.world.town.lanes[r.world.route.lane_ids[0]].speed_limit_mps
    assert r.after.states[k, 3] == pytest.approx(limit / 3.2, rel=0.1)
    assert ahead_on_route(r.world, r.after, k, r.progress_after_m) > 0.0


@pytest.mark.parametrize(
    "kind", [T.OVERTAKE_ONCOMING, T.BROKEN_DOWN_VEHICLE, T.DOUBLE_PARKED]
)
def test_an_obstacle_blocks_the_ego_lane_with_oncoming_traffic_beside_it(
    kind: ScenarioType,
) -> None:
    r = run(kind, RURAL, 30.0, 2.0)
    assert_fired_at_its_trigger(r, 30.0)
    statics = [
        k
        for k in vehicles(r.after)
        if r.after.flags[k] & ActorFlag.STATIC and r.after.flags[k] & ActorFlag.HAZARD
    ]
    assert len(statics) == 1
    k = statics[0]
    assert 20.0 < ahead_on_route(r.world, r.after, k, r.progress_after_m) < 90.0
    assert oncoming(r.world, r.after)
    lane = r.world.town.lanes[int(r.after.lanes[k])]
    _, offset = lane.centre.project(*r.after.states[k, :2])
    if kind is T.DOUBLE_PARKED:
        assert -0.8 < offset < -0.2  # half on the kerb side
    else:
        assert abs(offset) < 0.2
    if kind is T.OVERTAKE_ONCOMING:
        assert not [
            k for k in vehicles(r.before) if r.before.flags[k] & ActorFlag.STATIC
        ]
    else:
        assert len(vehicles(r.before)) == 1  # visible from the start
    if kind is T.BROKEN_DOWN_VEHICLE:
        assert [p for p in r.world.props if p["label"] == "static.triangle"]


def test_construction_zone_closes_the_ego_lane_with_a_barrier_and_cones() -> None:
    r = run(T.CONSTRUCTION_ZONE, RURAL, 30.0, 1.0)
    assert_fired_at_its_trigger(r, 30.0)
    labels = [p["label"] for p in r.world.props]
    assert labels.count("static.barrier") == 1 and labels.count("static.cone") >= 5
    lane = r.world.town.lanes[r.world.route.lane_ids[0]]
    along = []
    for p in r.world.props:
        s, offset = lane.centre.project(p["x"], p["y"])
        assert abs(offset) < lane.width_m / 2
        along.append(s)
    assert len(set(np.round(along, 1))) == len(along)  # no two at one spot
    assert max(along) - min(along) > 20.0


def test_junction_deadlock_stalls_a_car_past_the_junction_then_releases_it() -> None:
    r = run(T.JUNCTION_DEADLOCK, STRAIGHT_ON, 40.0, 2.0)
    assert_fired_at_its_trigger(r, 40.0)
    (k,) = vehicles(r.after)
    assert r.after.flags[k] & ActorFlag.HAZARD
    exit_lane = r.world.route.lane_ids[-1]
    assert r.after.lanes[k] == exit_lane and r.after.lane_s[k] < 15.0
    assert r.after.states[k, 3] == 0.0
    world = r.world
    while world.t < r.trigger_t + 33.0:
        world.step(blind(world, speed_mps=0.0))
    truth = world.truth()
    (k,) = vehicles(truth)
    assert not truth.flags[k] & ActorFlag.HAZARD and truth.states[k, 3] > 1.0


def test_kerb_pedestrian_stands_right_beside_the_lane() -> None:
    r = run(T.KERB_PEDESTRIAN, RURAL, 30.0, 3.0)
    assert_fired_at_its_trigger(r, 30.0)
    peds = np.flatnonzero(r.before.kinds == int(ActorKind.PEDESTRIAN))
    assert len(peds) == 1
    lane = r.world.town.lanes[r.world.route.lane_ids[0]]
    _, offset = lane.centre.project(*r.after.states[peds[0], :2])
    assert lane.width_m / 2 < -offset < lane.width_m / 2 + 1.0
    assert r.after.states[peds[0], 3] == 0.0


def _conflicting_arrivals(r: Run, truth: TruthState) -> list[int]:
    """Vehicles whose next connector crosses the route's connector."""
    town = r.world.town
    conn = next(
        lane for lane in r.world.route.lane_ids if town.lanes[lane].is_connector
    )
    junction = town.junctions[town.lanes[conn].junction_id]
    crossing = {c.other(conn) for c in junction.conflicts_of(conn)}
    return [
        int(k)
        for k in vehicles(truth)
        if int(truth.next_lanes[k]) in crossing or int(truth.lanes[k]) in crossing
    ]


def test_red_light_runner_crosses_against_its_red_while_the_ego_has_green() -> None:
    r = run(T.RED_LIGHT_RUNNER, STRAIGHT_ON, 40.0, 0.5)
    assert_fired_at_its_trigger(r, 40.0)
    town = r.world.town
    ours = town.signal_of_lane[r.world.route.lane_ids[0]]
    assert r.after.signal_states[ours] == int(SignalState.GREEN)
    runners = [
        k
        for k in _conflicting_arrivals(r, r.after)
        if r.after.flags[k] & ActorFlag.RUNS_RED
    ]
    assert len(runners) == 1
    k = runners[0]
    theirs = town.signal_of_lane[int(r.after.lanes[k])]
    assert r.after.signal_states[theirs] == int(SignalState.RED)
    assert r.after.states[k, 3] > 5.0


@pytest.mark.parametrize(
    ("kind", "where"),
    [
        (T.UNPROTECTED_LEFT, LEFT_TURN),
        (T.RIGHT_TURN_CROSSING, RIGHT_TURN),
        (T.UNSIGNALISED_JUNCTION, STOP_JUNCTION),
    ],
)
def test_junction_scenarios_send_traffic_across_the_ego_path(
    kind: ScenarioType, where: tuple
) -> None:
    r = run(kind, where, 40.0, 0.5)
    assert_fired_at_its_trigger(r, 40.0)
    assert len(vehicles(r.before)) == 0
    crossing = _conflicting_arrivals(r, r.after)
    assert crossing
    if kind is T.UNPROTECTED_LEFT:
        # the stream comes from the opposite approach
        ego_h = r.world.route.heading_at(r.progress_at_m)
        for k in crossing:
            diff = abs(float(wrap_angle(r.after.states[k, 2] - ego_h)))
            assert diff > math.radians(150)
