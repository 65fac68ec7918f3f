"""An NPC meeting the ego in its own lane (the ego passing an obstacle
through the oncoming lane) stops early with a generous gap and lets the
ego finish; neither drives up nose to nose."""

from __future__ import annotations

import math
from dataclasses import dataclass

import pytest

from schemas.common import ActorFlag, VehicleMode
from services.sim import adapters
from services.sim.world.traffic import TrafficConfig
from services.sim.world.world import World
from tests.unit.sim.test_expert import infractions, scene

BLOCKER_AHEAD_M = 40.0


@dataclass
class Meeting:
    world: World
    min_gap_m: float
    """Smallest bumper gap along the road while the ego was in the NPC's lane."""
    gap_when_npc_stopped_m: float
    """Bumper gap when the NPC first stood still (inf: it never had to)."""
    npc_crept_m: float
    """How far the NPC moved on, after it had stopped, while the ego was
    still in its lane."""
    npc_went_on: bool
    """The NPC drove on (or left the road) once the ego was back."""


def meet(npc_ahead_m: float, npc_speed_mps: float, seconds: float = 45.0) -> Meeting:
    """A broken-down car ahead on a rural two-way road; as the ego moves out
    to pass it, an NPC appears ``npc_ahead_m`` ahead on the oncoming lane."""
    world, expert = scene("town01", ["w", "s"], 0.05, 0.5)
    lane = world.town.lanes[world.route.lane_ids[0]]
    s = lane.centre.project(world.ego.x, world.ego.y)[0]
    world.spawn_vehicle(
        lane.id,
        s + BLOCKER_AHEAD_M,
        flags=ActorFlag.STATIC | ActorFlag.HAZARD,
        mode=VehicleMode.PARKED,
    )
    oncoming = world.town.lanes[lane.left_id]
    npc = None
    min_gap = stopped_gap = math.inf
    stopped_at_s, crept = None, 0.0
    back_after_meeting = went_on = False
    for _ in range(int(seconds / world.dt)):
        world.step(expert.act(adapters.world_truth(world, world.truth())))
        ego_s, offset = lane.centre.project(world.ego.x, world.ego.y)
        if npc is None and offset > 1.0:
            p = lane.position(ego_s + npc_ahead_m)
            npc = world.spawn_vehicle(
                oncoming.id,
                oncoming.centre.project(float(p[0]), float(p[1]))[0],
                v=npc_speed_mps,
            )
        if npc is None:
            continue
        slot = world.traffic.slot_of(npc)
        if slot is None:
            went_on = True  # it left the road to let the ego through
            break
        tr = world.traffic
        npc_s = lane.centre.project(float(tr.x[slot]), float(tr.y[slot]))[0]
        gap = npc_s - ego_s - (tr.length[slot] + world.ego.length) / 2
        # the ego's box overlaps the NPC's lane sideways
        in_its_lane = offset > lane.width_m - (world.ego.width + tr.width[slot]) / 2
        if in_its_lane and npc_s > ego_s:
            min_gap = min(min_gap, gap)
            if tr.v[slot] < 0.1 and stopped_at_s is None:
                stopped_gap, stopped_at_s = gap, npc_s
            if stopped_at_s is not None:
                crept = max(crept, stopped_at_s - npc_s)
        if offset < 0.3 and npc_s > ego_s:
            back_after_meeting = True
        if back_after_meeting and tr.v[slot] > 2.0:
            went_on = True
    return Meeting(world, min_gap, stopped_gap, crept, went_on)


def collisions(world: World) -> list[str]:
    return [k for k in infractions(world) if k.startswith("collisions")]


@pytest.mark.parametrize(
    ("ahead_m", "speed_mps"), [(55.0, 10.0), (70.0, 6.0), (90.0, 14.0)]
)
def test_an_oncoming_car_stops_well_before_the_passing_ego_and_lets_it_finish(
    ahead_m: float, speed_mps: float
) -> None:
    m = meet(ahead_m, speed_mps)
    # it stood still a generous gap before the ego and stayed there: the ego
    # came no closer than finishing its pass took, never nose to nose
    assert m.gap_when_npc_stopped_m > 12.0
    assert m.npc_crept_m < 0.5
    assert m.min_gap_m > 5.0
    # the ego finished its pass past the blocker, and the car drove on
    assert m.world.progress_m > BLOCKER_AHEAD_M + 40.0
    assert m.npc_went_on
    assert not collisions(m.world)


def test_a_car_appearing_close_ahead_still_keeps_its_distance_and_clears_the_way() -> (
    None
):
    # too close to stop early: both stop short of each other; the car then
    # leaves (a driver backing off) so the ego can finish
    m = meet(30.0, 8.0, seconds=TrafficConfig().head_on_respawn_s + 25.0)
    assert m.min_gap_m > 6.0
    assert m.npc_went_on
    assert not collisions(m.world)
