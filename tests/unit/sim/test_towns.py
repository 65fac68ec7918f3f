"""The seven towns, the procedural generator and the map message."""

from __future__ import annotations

import math
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from schemas import MapData, decode, encode
from schemas.sim import JunctionControl, TurnKind
from services.driving.geometry import Polyline
from services.driving.kinematics import (
    EGO_WHEELBASE_M,
    EgoParams,
)
from services.driving.map_codec import map_data, town_from_map
from services.sim.world.graphics import render_town
from services.sim.world.towns import NAMED_TOWNS, load_town

CONTROLS = {
    "town01": {JunctionControl.MINOR_STOP, JunctionControl.ALL_WAY_STOP},
    "town02": {JunctionControl.SIGNAL},
    "town03": {JunctionControl.SIGNAL},
    "town04": {
        JunctionControl.MERGE,
        JunctionControl.SIGNAL,
        JunctionControl.ALL_WAY_STOP,
    },
    "town05": {JunctionControl.SIGNAL, JunctionControl.MINOR_STOP},
    "town06": {JunctionControl.ALL_WAY_STOP, JunctionControl.MINOR_STOP},
    "town07": {JunctionControl.MINOR_STOP},
}


@pytest.mark.parametrize("name", NAMED_TOWNS)
def test_town_lane_graph_is_connected_and_consistent(name: str) -> None:
    town = load_town(name)
    assert len(town.junctions) >= 6
    for lane in town.lanes:
        for nxt in lane.successors:
            assert lane.id in town.lanes[nxt].predecessors
            gap = np.linalg.norm(
                lane.centre.points[-1] - town.lanes[nxt].centre.points[0]
            )
            assert gap < 0.05, (
                f"{name}: lane {lane.id} -> {nxt} leaves a {gap:.2f} m gap"
            )
        if lane.left_id >= 0 and lane.left_same_direction:
            assert town.lanes[lane.left_id].right_id == lane.id
    # every driving lane can be left again (no dead ends on the named towns)
    assert all(lane.successors for lane in town.lanes)
    for junction in town.junctions:
        assert junction.connectors
        assert {town.lanes[c].junction_id for c in junction.connectors} == {junction.id}
    assert CONTROLS[name] <= {j.control for j in town.junctions}


@pytest.mark.parametrize("name", NAMED_TOWNS)
def test_towns_are_deterministic(name: str) -> None:
    from services.sim.world.town_builder import build_town
    from services.sim.world.towns import town_spec

    again = build_town(town_spec(name))
    town = load_town(name)
    assert len(again.lanes) == len(town.lanes)
    assert all(
        np.array_equal(a.centre.points, b.centre.points)
        for a, b in zip(again.lanes, town.lanes, strict=True)
    )
    assert [b.tolist() for b in again.buildings] == [b.tolist() for b in town.buildings]


def test_typologies() -> None:
    """Each named town has what its name promises."""
    t1, t2, t3, t4, t5, t6, t7 = (load_town(n) for n in NAMED_TOWNS)
    assert all(
        road.kind == "rural" and len(road.forward) == len(road.backward) == 1
        for road in t1.roads
    )
    assert (
        sum(len(j.connectors) >= 12 for j in t2.junctions) >= 4
    )  # signalised 4-way crossroads
    assert any(
        len(road.forward) == 2 and len(road.backward) == 2 for road in t3.roads
    )  # boulevards
    highway = [r for r in t4.roads if r.kind == "highway"]
    assert highway and all(
        not r.backward for r in highway
    )  # one-way carriageway and ramps
    assert sum(j.control is JunctionControl.MERGE for j in t4.junctions) == 4
    degrees = Counter(
        len({t5.lanes[c].predecessors[0] for c in j.connectors}) for j in t5.junctions
    )
    assert degrees[5] >= 1 and degrees[3] >= 2  # a five-way and T-junctions
    assert len(t6.stop_signs) > 0 and not t6.signal_groups
    assert len(t7.parking_spots) > 100 and all(
        lane.width_m == 3.0 for lane in t7.driving_lanes()
    )


def test_four_way_junction_has_turns_and_conflicts() -> None:
    town = load_town("town02")
    junction = next(j for j in town.junctions if j.node == "b2")
    turns = Counter(town.lanes[c].turn for c in junction.connectors)
    assert turns == {TurnKind.STRAIGHT: 4, TurnKind.LEFT: 4, TurnKind.RIGHT: 4}
    assert len(junction.conflicts) >= 16
    group_ids = {
        town.signal_of_lane[town.lanes[c].predecessors[0]] for c in junction.connectors
    }
    assert len(group_ids) == 4
    # opposite approaches share a phase, crossing ones do not
    starts = sorted({town.signal_groups[g].green_start_s for g in group_ids})
    assert len(starts) == 2


def test_procedural_towns_follow_their_seed() -> None:
    from services.sim.world.town_builder import build_town
    from services.sim.world.towns import procedural_spec

    a, b, c = (build_town(procedural_spec(seed)) for seed in (7, 7, 8))
    assert len(a.lanes) == len(b.lanes)
    assert np.array_equal(a.lanes[0].centre.points, b.lanes[0].centre.points)
    assert [n.tolist() for n in a.nodes.values()] != [
        n.tolist() for n in c.nodes.values()
    ]


def test_map_message_round_trips_into_the_same_lane_model() -> None:
    town = load_town("town05")
    data = decode(encode(map_data(town)), MapData)
    again = town_from_map(data)
    assert len(again.lanes) == len(town.lanes)
    assert [lane.successors for lane in again.lanes] == [
        lane.successors for lane in town.lanes
    ]
    assert [len(j.conflicts) for j in again.junctions] == [
        len(j.conflicts) for j in town.junctions
    ]
    assert again.signal_of_lane == town.signal_of_lane
    assert again.stop_of_lane == town.stop_of_lane
    lane = town.lanes[10]
    np.testing.assert_allclose(
        again.lanes[10].centre.points, lane.centre.points, atol=1e-3
    )


@pytest.mark.parametrize("name", NAMED_TOWNS)
def test_every_town_renders(name: str, tmp_path: Path) -> None:
    from PIL import Image

    out = render_town(load_town(name), tmp_path / f"{name}.png", title=name, max_px=800)
    image = Image.open(out)
    assert min(image.size) > 200
    colours = image.convert("RGB").getcolors(maxcolors=1 << 20)
    assert (
        colours is not None and len(colours) > 6
    )  # asphalt, paint, buildings, lamps...


def _tightest_radius_m(line: Polyline, span_m: float = 1.5) -> float:
    """Smallest radius of a centre line: the least circumradius of three of
    its points ``span_m`` apart along it."""
    s = np.arange(span_m, line.length - span_m, 0.25)
    if len(s) == 0:
        return math.inf
    a, b, c = line.position(s - span_m), line.position(s), line.position(s + span_m)
    ab, bc, ca = (np.linalg.norm(u - v, axis=1) for u, v in ((a, b), (b, c), (c, a)))
    cross = (b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0]
    area2 = np.abs(cross)
    radius = np.where(
        area2 > 1e-9, ab * bc * ca / np.maximum(2 * area2, 1e-12), math.inf
    )
    return float(radius.min())


def _ego_turning_radius_m() -> float:
    """Body-centre radius of the ego at full steering lock."""
    half = EGO_WHEELBASE_M / 2
    beta = math.atan(0.5 * math.tan(EgoParams.max_steer_rad))
    return half / math.sin(beta)


@pytest.mark.parametrize(
    "name,seed",
    [(n, None) for n in NAMED_TOWNS] + [("procedural", s) for s in range(6)],
)
def test_every_turn_is_wider_than_the_egos_turning_circle(
    name: str, seed: int | None
) -> None:
    town = load_town(name, seed)
    least = _ego_turning_radius_m() * 1.1
    tight = {
        lane.id: round(r, 2)
        for lane in town.lanes
        if lane.is_connector and (r := _tightest_radius_m(lane.centre)) < least
    }
    assert not tight, f"connectors tighter than {least:.2f} m: {tight}"
