"""Route files, route planning on the lane graph, and the sparse plan."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from schemas.route import RouteSpec, ScenarioType
from schemas.sim import NavCommand
from services.driving.route import RouteError, plan_route
from services.sim.routes_file import RouteFileError, check_routes, load_routes
from services.sim.world.towns import load_town

ROUTES = Path(__file__).resolve().parents[3] / "routes"


@pytest.mark.parametrize(
    "name", ["leaderboard_v1.yaml", "ablation_long.yaml", "dev.yaml"]
)
def test_shipped_route_files_validate_and_plan(name: str) -> None:
    routes = load_routes(ROUTES / name)
    check_routes(routes, ROUTES / name)


def test_leaderboard_file_covers_the_seven_towns_and_every_scenario() -> None:
    routes = load_routes(ROUTES / "leaderboard_v1.yaml").routes
    assert len(routes) == 26
    assert {r.town for r in routes} == {f"town0{i}" for i in range(1, 8)}
    assert {s.type for r in routes for s in r.scenarios} == set(ScenarioType)
    for r in routes:
        length = plan_route(load_town(r.town), r).length_m
        assert 400.0 <= length <= 2500.0, (r.id, length)


def test_ablation_routes_rise_in_difficulty() -> None:
    routes = load_routes(ROUTES / "ablation_long.yaml").routes
    assert [r.id for r in routes] == ["town01-long", "town02-long", "town04-long"]
    counts = [len(r.scenarios) for r in routes]
    assert counts == sorted(counts) and counts[0] < counts[-1]


@pytest.mark.parametrize(
    ("text", "needles"),
    [
        ("routes:\n  - {id: r1, town: town02, path: [a1]}\n", ["r1", "path"]),
        (
            "routes:\n  - {id: r1, town: town02, path: [a1, b1], start_frac: 2}\n",
            ["r1", "start_frac"],
        ),
        (
            "routes:\n  - {id: r1, town: town02, path: [a1, b1],\n"
            "     scenarios: [{type: alien, trigger_m: 5}]}\n",
            ["r1", "scenarios.0.type"],
        ),
        (
            "routes:\n  - {id: 'bad id', town: town02, path: [a1, b1]}\n",
            ["route bad id", "id"],
        ),
        ("routes: []\n", ["routes"]),
        ("routes: [\n", ["not valid YAML"]),
        ("- just a list\n", ["mapping"]),
    ],
)
def test_malformed_route_files_name_file_route_and_field(
    tmp_path: Path, text: str, needles: list[str]
) -> None:
    path = tmp_path / "broken.yaml"
    path.write_text(text)
    with pytest.raises(RouteFileError) as info:
        load_routes(path)
    message = str(info.value)
    assert str(path) in message
    for needle in needles:
        assert needle in message


@pytest.mark.parametrize(
    ("path", "needle"),
    [(["a1", "zz"], "unknown node 'zz'"), (["a1", "c3"], "no road between a1 and c3")],
)
def test_routes_that_do_not_fit_the_town_are_refused(
    path: list[str], needle: str, tmp_path: Path
) -> None:
    spec = RouteSpec(id="r9", town="town02", path=path)
    with pytest.raises(RouteError, match=needle):
        plan_route(load_town("town02"), spec)
    f = tmp_path / "r.yaml"
    f.write_text(f"routes:\n  - {{id: r9, town: town02, path: [{', '.join(path)}]}}\n")
    with pytest.raises(RouteFileError, match="route r9"):
        check_routes(load_routes(f), f)


def test_dense_route_is_at_most_one_metre_apart_and_follows_lanes() -> None:
    town = load_town("town02")
    route = plan_route(
        town, RouteSpec(id="r", town="town02", path=["a1", "b1", "b2", "a2"])
    )
    steps = np.linalg.norm(np.diff(route.dense, axis=0), axis=1)
    assert steps.max() <= 1.0 + 1e-6
    for point, lane_id in zip(route.dense[::7], route.dense_lane[::7], strict=True):
        _, offset = town.lanes[int(lane_id)].centre.project(
            float(point[0]), float(point[1])
        )
        assert abs(offset) < 0.6
    commands = list(route.plan_commands)
    assert int(NavCommand.LEFT) in commands  # b1 -> b2 -> a2 turns left at b2
    assert commands[0] == int(NavCommand.LANE_FOLLOW)


def test_multi_lane_route_changes_lane_between_a_left_and_a_right_turn() -> None:
    town = load_town("town03")
    # left at b1 (from and into the left lane), then right at b2 (from the right lane)
    route = plan_route(
        town,
        RouteSpec(
            id="r", town="town03", path=["a1", "b1", "b2", "c2"], start_frac=0.05
        ),
    )
    commands = route.plan_commands.tolist()
    assert int(NavCommand.LEFT) in commands and int(NavCommand.RIGHT) in commands
    assert int(NavCommand.CHANGE_LANE_RIGHT) in commands
    assert (
        commands.index(int(NavCommand.LEFT))
        < commands.index(int(NavCommand.CHANGE_LANE_RIGHT))
        < commands.index(int(NavCommand.RIGHT))
    )
    right_turn = next(
        i
        for i in route.lane_ids
        if town.lanes[i].is_connector and town.lanes[i].turn.value == "right"
    )
    assert (
        town.lanes[town.lanes[right_turn].predecessors[0]].index == 0
    )  # from the rightmost lane
