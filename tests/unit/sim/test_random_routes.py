"""Random route sets (``route_tool random``): towns, traffic and scenarios
within the promised ranges, placed where they fit, the same for a seed."""

from __future__ import annotations

import itertools
from pathlib import Path

import pytest

from schemas.route import ScenarioType
from services.driving.route import plan_route
from services.sim.route_tool import (
    RandomRouteSettings,
    main,
    random_route,
    random_routes,
)
from services.sim.routes_file import check_routes, load_routes
from services.sim.world.towns import NAMED_TOWNS, load_town

EDGE = (
    ScenarioType.BROKEN_DOWN_VEHICLE,
    ScenarioType.CONSTRUCTION_ZONE,
    ScenarioType.DOUBLE_PARKED,
    ScenarioType.JUNCTION_DEADLOCK,
)


@pytest.fixture(scope="module")
def routes():
    return random_routes(6, 7)


def test_same_seed_same_routes_other_seed_other_routes(routes) -> None:
    assert random_routes(6, 7) == routes
    assert random_routes(2, 8) != routes[:2]


def test_routes_mix_towns_traffic_and_scenarios_within_ranges(routes) -> None:
    towns = {r.town for r in routes}
    assert "procedural" in towns and towns & set(NAMED_TOWNS)
    for r in routes:
        assert 20 <= r.traffic.vehicles <= 70
        assert 0 <= r.traffic.pedestrians <= 30
        assert r.traffic.parked > 0
        types = [s.type for s in r.scenarios]
        assert 1 <= len(types) <= 3
        assert len(set(types)) == len(types)
        if r.town == "procedural":
            assert r.town_seed is not None and r.town_seed >= 100
    assert len({s.type for r in routes for s in r.scenarios}) >= 4


def test_routes_plan_and_triggers_sit_on_the_route_apart(routes) -> None:
    for r in routes:
        planned = plan_route(load_town(r.town, r.town_seed), r)
        assert 400.0 <= planned.length_m <= 1500.0
        triggers = [s.trigger_m for s in r.scenarios]
        assert triggers == sorted(triggers)
        assert all(40.0 <= t < planned.length_m - 60.0 for t in triggers)
        assert all(b - a >= 130.0 for a, b in itertools.pairwise(triggers))


def test_excluded_types_and_town_subsets_are_honoured() -> None:
    routes = random_routes(6, 3, towns=("town02", "procedural"), exclude_types=EDGE)
    assert {r.town for r in routes} <= {"town02", "procedural"}
    assert not {s.type for r in routes for s in r.scenarios} & set(EDGE)
    with pytest.raises(ValueError, match="unknown towns: town99"):
        random_routes(1, 0, towns=("town99",))


def test_cli_writes_a_route_file_that_validates(tmp_path: Path, capsys) -> None:
    out = tmp_path / "set" / "random.yaml"
    assert main(["random", "--count", "3", "--seed", "11", "--out", str(out)]) == 0
    loaded = load_routes(out)
    check_routes(loaded, out)
    assert loaded.routes == random_routes(3, 11)
    assert "3 routes" in capsys.readouterr().out


def test_any_route_of_a_set_is_made_alone(routes) -> None:
    assert random_route(7, 4) == routes[4]


def test_cli_narrows_traffic_and_scenario_counts(tmp_path: Path) -> None:
    out = tmp_path / "heavy.yaml"
    args = ["random", "--count", "4", "--seed", "12", "--out", str(out)]
    assert main([*args, "--vehicles", "30,70", "--scenarios", "2,3"]) == 0
    loaded = load_routes(out).routes
    assert all(30 <= r.traffic.vehicles <= 70 for r in loaded)
    assert all(2 <= len(r.scenarios) <= 3 for r in loaded)
    with pytest.raises(SystemExit):
        main([*args, "--vehicles", "70,30"])
    with pytest.raises(SystemExit):
        main([*args, "--scenarios", "two"])


def test_props_come_on_top_of_the_same_routes() -> None:
    plain = random_routes(4, 7)
    with_props = random_routes(4, 7, settings=RandomRouteSettings(props=(5, 25)))
    for a, b in zip(plain, with_props, strict=True):
        assert a.traffic.props == 0 and 5 <= b.traffic.props <= 25
        assert b.model_copy(update={"traffic": a.traffic}) == a
