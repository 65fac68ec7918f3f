"""A town rebuilt from the map message answers as the world's own does."""

from __future__ import annotations

import numpy as np
import pytest

from schemas import MapData, decode, encode
from services.driving.map_codec import map_data, town_from_map
from services.sim.world.towns import NAMED_TOWNS, load_town

TOWNS = [(name, None) for name in NAMED_TOWNS] + [("procedural", 123)]


@pytest.mark.parametrize(("name", "seed"), TOWNS)
def test_town_from_map_answers_like_the_world(name: str, seed: int | None) -> None:
    town = load_town(name, seed)
    again = town_from_map(decode(encode(map_data(town)), MapData))
    assert again.name == town.name
    # roads between every pair of nodes they join, in either order
    for road in town.roads:
        for a, b in ((road.a, road.b), (road.b, road.a)):
            other = again.road_between(a, b)
            assert (other.id, other.kind) == (road.id, road.kind)
            assert other.lanes_towards(b) == road.lanes_towards(b)
    with pytest.raises(KeyError):
        again.road_between("no-such-node", town.roads[0].a)
    # lane links and neighbours
    for lane, copy in zip(town.lanes, again.lanes, strict=True):
        assert (copy.successors, copy.predecessors) == (
            lane.successors,
            lane.predecessors,
        )
        assert (copy.left_id, copy.left_same_direction) == (
            lane.left_id,
            lane.left_same_direction,
        )
        assert (copy.right_id, copy.right_same_direction) == (
            lane.right_id,
            lane.right_same_direction,
        )
        assert (copy.junction_id, copy.turn, copy.index) == (
            lane.junction_id,
            lane.turn,
            lane.index,
        )
    assert again.signal_of_lane == town.signal_of_lane
    assert again.stop_of_lane == town.stop_of_lane
    # locate: the same lane for poses all over the town (float32 on the wire
    # moves points by micrometres, so s and offsets agree to a millimetre)
    rng = np.random.default_rng(0)
    for _ in range(300):
        lane = town.lanes[int(rng.integers(0, len(town.lanes)))]
        s = float(rng.uniform(0.0, lane.length))
        p = lane.position(s) + rng.normal(0.0, 1.0, 2)
        yaw = lane.heading_at(s) + float(rng.normal(0.0, 0.3))
        here = town.locate(float(p[0]), float(p[1]), yaw)
        there = again.locate(float(p[0]), float(p[1]), yaw)
        assert (here is None) == (there is None)
        if here is not None and there is not None:
            assert there[0] == here[0]
            assert there[1] == pytest.approx(here[1], abs=1e-3)
            assert there[2] == pytest.approx(here[2], abs=1e-3)
