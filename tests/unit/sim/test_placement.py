"""Scenario placement: every spot satisfies its type's rule, on the named
towns and procedural ones, and the world builds a possible situation there."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from schemas.route import RouteSpec, ScenarioSpec, ScenarioType, TrafficSpec
from schemas.sim import JunctionControl, TurnKind
from services.driving.geometry import cumulative_length
from services.driving.road import Town
from services.driving.route import PlannedRoute, RouteError, plan_route
from services.sim.world.placement import RULES, NoSpot, Spot, place_scenarios
from services.sim.world.towns import load_town
from services.sim.world.world import World

T = ScenarioType
TOWNS = [
    ("town01", None),
    ("town02", None),
    ("town03", None),
    ("town04", None),
    ("town05", None),
    ("town06", None),
    ("town07", None),
    ("procedural", 101),
    ("procedural", 4242),
    ("procedural", 777),
]
JUNCTION_TYPES = {k for k, rule in RULES.items() if rule.junction}


def random_routes(town: Town, name: str, seed: int | None, count: int) -> list:
    """Random walks over the road graph, planned (those that plan)."""
    rng = np.random.default_rng(0 if seed is None else seed)
    nodes = sorted(town.nodes)
    out: list[tuple[RouteSpec, PlannedRoute]] = []
    tries = 0
    while len(out) < count and tries < 200:
        tries += 1
        path = [nodes[int(rng.integers(0, len(nodes)))]]
        for _ in range(int(rng.integers(3, 9))):
            options = []
            for road in town.roads:
                if road.a == path[-1] and road.forward:
                    options.append(road.b)
                elif road.b == path[-1] and road.backward:
                    options.append(road.a)
            options = [n for n in options if len(path) < 2 or n != path[-2]]
            if not options:
                break
            path.append(options[int(rng.integers(0, len(options)))])
        if len(path) < 3:
            continue
        spec = RouteSpec(
            id=f"r{len(out)}",
            town=name,
            town_seed=seed,
            path=path,
            traffic=TrafficSpec(vehicles=0, pedestrians=0, parked=0),
        )
        try:
            out.append((spec, plan_route(town, spec)))
        except RouteError:
            continue
    return out


def runs(town: Town, route: PlannedRoute) -> list[tuple[float, float, int]]:
    s = cumulative_length(route.dense)
    out, i, lanes = [], 0, route.dense_lane
    while i < len(lanes):
        j = i
        while j + 1 < len(lanes) and lanes[j + 1] == lanes[i]:
            j += 1
        out.append((float(s[i]), float(s[min(j + 1, len(s) - 1)]), int(lanes[i])))
        i = j + 1
    return out


def check_road_spot(town: Town, route: PlannedRoute, kind: ScenarioType, spot: Spot):
    rule = RULES[kind]
    length = rule.length_default if rule.length_param else 0.0
    here = [r for r in runs(town, route) if r[0] <= spot.anchor_m <= r[1]]
    assert here, "anchor off the route"
    start, end, lane_id = here[0]
    lane = town.lanes[lane_id]
    assert not lane.is_connector, f"{kind.value} anchored in a junction"
    if rule.one_lane:
        assert spot.anchor_m - rule.before_m >= start - 1e-6, (
            "too close after a junction"
        )
        assert spot.anchor_m + rule.after_m + length <= end + 1e-6, (
            "too close before a junction"
        )
    else:
        for s0, s1, other in runs(town, route):
            if town.lanes[other].is_connector:
                assert s1 < spot.anchor_m or s0 > spot.anchor_m + rule.after_m
    if rule.neighbour == "oncoming":
        assert lane.left_id >= 0 and not lane.left_same_direction
    if rule.neighbour == "any":
        assert lane.left_id >= 0 or (lane.right_id >= 0 and lane.right_same_direction)


def check_junction_spot(town: Town, kind: ScenarioType, spot: Spot) -> None:
    conn = town.lanes[spot.connector]
    junction = town.junctions[conn.junction_id]
    crossing = [
        town.lanes[c.other(conn.id)]
        for c in junction.conflicts_of(conn.id)
        if town.lanes[c.other(conn.id)].turn is TurnKind.STRAIGHT
        and town.lanes[town.lanes[c.other(conn.id)].predecessors[0]].road_id
        != town.lanes[conn.predecessors[0]].road_id
    ]
    if kind is T.UNPROTECTED_LEFT:
        assert conn.turn is TurnKind.LEFT and crossing
    elif kind is T.RIGHT_TURN_CROSSING:
        assert conn.turn is TurnKind.RIGHT and crossing
    elif kind is T.RED_LIGHT_RUNNER:
        assert junction.control is JunctionControl.SIGNAL and crossing
        assert conn.predecessors[0] in town.signal_of_lane
    elif kind is T.UNSIGNALISED_JUNCTION:
        assert junction.control is not JunctionControl.SIGNAL and crossing
    elif kind is T.CYCLIST_AFTER_TURN:
        assert conn.turn in (TurnKind.LEFT, TurnKind.RIGHT)
    elif kind is T.JUNCTION_DEADLOCK:
        assert town.lanes[conn.successors[0]].length >= 20.0
    assert spot.exit_m > spot.anchor_m


@pytest.mark.parametrize(("name", "seed"), TOWNS)
def test_every_spot_satisfies_its_rule(name: str, seed: int | None) -> None:
    town = load_town(name, seed)
    rng = np.random.default_rng(1)
    placed = skipped = 0
    for _, route in random_routes(town, name, seed, 6):
        kinds = [list(T)[int(k)] for k in rng.permutation(len(T))[:3]]
        wishes = [(kind, {}, float(rng.uniform(0.0, route.length_m))) for kind in kinds]
        spots = place_scenarios(town, route, wishes)
        spans = []
        for (kind, _, requested), spot in zip(wishes, spots, strict=True):
            if isinstance(spot, NoSpot):
                skipped += 1
                assert spot.requested_m == requested and spot.reason
                continue
            placed += 1
            assert spot.requested_m == requested
            assert spot.trigger_m >= 5.0 and spot.anchor_m < route.length_m
            if kind in JUNCTION_TYPES:
                check_junction_spot(town, kind, spot)
            else:
                check_road_spot(town, route, kind, spot)
            spans.append(spot.span_m)
        spans.sort()
        for (_, b), (a, _) in itertools.pairwise(spans):
            assert b < a, "two scenarios share a stretch"
    assert placed > skipped


MANY_TOWNS = [
    *TOWNS,
    ("procedural", 2024),
    ("procedural", 31337),
    ("procedural", 55555),
]
"""The named towns and six procedural ones."""


@pytest.fixture(scope="module")
def many_routes() -> list[tuple[Town, list]]:
    out = []
    for name, seed in MANY_TOWNS:
        town = load_town(name, seed)
        out.append((town, [r for _, r in random_routes(town, name, seed, 6)]))
    return out


@pytest.mark.parametrize("kind", list(T), ids=[k.value for k in T])
def test_each_type_alone_gets_a_valid_spot_in_every_kind_of_town(
    kind: ScenarioType, many_routes: list[tuple[Town, list]]
) -> None:
    """Asked for anywhere on many routes of many towns, each type lands on
    a spot its rule allows or is skipped with a reason; road types always
    find one, junction types wherever the route has their junction."""
    rng = np.random.default_rng(7)
    placed = asked = 0
    for town, routes in many_routes:
        for route in routes:
            asked += 1
            requested = float(rng.uniform(0.0, route.length_m))
            (spot,) = place_scenarios(town, route, [(kind, {}, requested)])
            if isinstance(spot, NoSpot):
                assert kind in JUNCTION_TYPES
                assert spot.reason
                continue
            placed += 1
            assert spot.trigger_m >= 5.0 and spot.anchor_m < route.length_m
            assert spot.requested_m == requested
            if kind in JUNCTION_TYPES:
                check_junction_spot(town, kind, spot)
            else:
                check_road_spot(town, route, kind, spot)
    assert asked >= 60
    assert placed >= (asked // 4 if kind in JUNCTION_TYPES else asked - 2)


def test_a_valid_request_stays_where_it_is_and_an_invalid_one_moves_least() -> None:
    town = load_town("town01")
    route = plan_route(
        town, RouteSpec(id="r", town="town01", path=["w", "s"], start_frac=0.05)
    )
    (spot,) = place_scenarios(town, route, [(T.BROKEN_DOWN_VEHICLE, {}, 100.0)])
    assert isinstance(spot, Spot) and spot.shift_m == 0.0
    assert spot.anchor_m == pytest.approx(160.0)
    # so close to the route's end that the car would stand in the junction
    late = route.length_m - 65.0
    (spot,) = place_scenarios(town, route, [(T.BROKEN_DOWN_VEHICLE, {}, late)])
    assert isinstance(spot, Spot) and spot.shift_m < 0.0
    assert spot.anchor_m + RULES[T.BROKEN_DOWN_VEHICLE].after_m <= route.length_m
    # and a second obstacle keeps off the first one's stretch
    first, second = place_scenarios(
        town,
        route,
        [(T.BROKEN_DOWN_VEHICLE, {}, 100.0), (T.DOUBLE_PARKED, {}, 100.0)],
    )
    assert isinstance(second, Spot)
    assert second.span_m[0] > first.span_m[1] or second.span_m[1] < first.span_m[0]


def test_a_junction_scenario_goes_to_a_junction_where_its_situation_arises() -> None:
    town = load_town("town02")
    # straight, then left at b2: an unprotected left asked for on the
    # straight junction goes to the left turn
    route = plan_route(
        town,
        RouteSpec(id="r", town="town02", path=["a1", "a2", "b2", "b3"], start_frac=0.1),
    )
    (spot,) = place_scenarios(town, route, [(T.UNPROTECTED_LEFT, {}, 40.0)])
    assert isinstance(spot, Spot)
    assert town.lanes[spot.connector].turn is TurnKind.LEFT
    assert spot.shift_m > 50.0
    # no right turn anywhere on this route: skipped, with the reason
    (none,) = place_scenarios(town, route, [(T.RIGHT_TURN_CROSSING, {}, 40.0)])
    assert isinstance(none, NoSpot) and "right_turn_crossing" in none.reason


@pytest.mark.parametrize(
    ("name", "seed"), [("town07", None), ("procedural", 101), ("town03", None)]
)
def test_the_world_builds_each_road_situation_where_it_can_be_resolved(
    name: str, seed: int | None
) -> None:
    town = load_town(name, seed)
    kinds = [
        T.CONSTRUCTION_ZONE,
        T.OVERTAKE_ONCOMING,
        T.DOUBLE_PARKED,
        T.BROKEN_DOWN_VEHICLE,
    ]
    built = 0
    for k, (spec, _) in enumerate(random_routes(town, name, seed, 8)):
        kind = kinds[k % len(kinds)]
        spec = spec.model_copy(
            update={"scenarios": [ScenarioSpec(type=kind, trigger_m=50.0)]}
        )
        world = World(spec, seed=0)
        (scenario,) = world.scenarios
        if scenario.spot is None:
            continue
        built += 1
        if kind is T.CONSTRUCTION_ZONE:
            cones = np.array(
                [[p["x"], p["y"]] for p in world.props if p["label"] == "static.cone"]
            )
            gaps = np.hypot(*np.diff(cones, axis=0).T)
            assert len(cones) >= 7 and gaps.min() > 3.0  # never stacked
            for x, y in cones:
                found = world.town.locate(float(x), float(y))
                assert found is not None
                assert not world.town.lanes[found[0]].is_connector
            continue
        if kind is T.OVERTAKE_ONCOMING:
            scenario.trigger(world)
        # the blocker stands on a two-way lane, and oncoming cars are coming
        lane = world.town.lanes[scenario.lane_id]
        assert lane.left_id >= 0 and not lane.left_same_direction
        assert not lane.is_connector
        scenario_cars = getattr(scenario, "oncoming", None)
        if kind is T.OVERTAKE_ONCOMING:
            assert scenario_cars, "overtake_oncoming without oncoming traffic"
            for car in scenario_cars:
                slot = world.traffic.slot_of(car)
                lanes = [int(world.traffic.lane[slot])] + [
                    int(x) for x in world.traffic.path[slot] if x >= 0
                ]
                assert lane.left_id in lanes  # it is heading past the blocker
    assert built >= 4
