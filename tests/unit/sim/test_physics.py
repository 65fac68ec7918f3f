"""What the collision index reports to the scorer (services.sim.world.physics)."""

from __future__ import annotations

import numpy as np

from schemas.common import EGO_ID
from schemas.sim import ActorKind
from services.sim.world.physics import Contact, Physics

WALL = np.array([[20.0, -5.0], [22.0, -5.0], [22.0, 5.0], [20.0, 5.0]])
CAR, PROP, WALKER, OTHER_CAR = 101, 102, 103, 104


def place(physics: Physics, poses: dict[int, tuple[float, float]]) -> None:
    """Ego (id EGO_ID) and a car, a prop, a walker and a second car at these spots."""
    kinds = {
        EGO_ID: ActorKind.VEHICLE,
        CAR: ActorKind.VEHICLE,
        PROP: ActorKind.STATIC,
        WALKER: ActorKind.PEDESTRIAN,
        OTHER_CAR: ActorKind.VEHICLE,
    }
    ids = np.array(list(kinds), dtype=np.int64)
    physics.sync(
        ids,
        np.array([int(k) for k in kinds.values()], dtype=np.int64),
        np.array([poses[i][0] for i in ids], float),
        np.array([poses[i][1] for i in ids], float),
        np.zeros(len(ids)),
        np.full(len(ids), 4.0),
        np.full(len(ids), 2.0),
        EGO_ID,
    )


FAR = {CAR: (0.0, 100.0), PROP: (0.0, 200.0), WALKER: (0.0, 300.0)}


def test_the_ego_touching_a_car_is_reported_on_every_step_of_the_contact() -> None:
    physics = Physics([WALL])
    poses = {EGO_ID: (0.0, 0.0), **FAR, CAR: (3.0, 0.0), OTHER_CAR: (50.0, 50.0)}
    place(physics, poses)
    steps = [physics.step(0.05) for _ in range(5)]
    assert steps == [[Contact(CAR, "vehicle", "vehicle.car")]] * 5
    place(physics, {**poses, CAR: (0.0, 100.0)})
    assert physics.step(0.05) == []


def test_props_and_walkers_carry_their_ids_only_map_geometry_has_none() -> None:
    physics = Physics([WALL])
    place(
        physics,
        {EGO_ID: (0.0, 0.0), **FAR, PROP: (3.0, 0.0), OTHER_CAR: (50.0, 50.0)},
    )
    assert physics.step(0.05) == [Contact(PROP, "static", "static.prop")]
    place(
        physics,
        {EGO_ID: (0.0, 0.0), **FAR, WALKER: (2.0, 0.0), OTHER_CAR: (50.0, 50.0)},
    )
    assert physics.step(0.05) == [Contact(WALKER, "pedestrian", "walker.pedestrian")]
    place(physics, {EGO_ID: (19.0, 0.0), **FAR, OTHER_CAR: (50.0, 50.0)})
    assert (
        physics.step(0.05)
        == physics.step(0.05)
        == [Contact(None, "static", "static.building")]
    )


def test_npc_contacts_are_counted_once_per_touch() -> None:
    physics = Physics([])
    poses = {EGO_ID: (-50.0, 0.0), **FAR, OTHER_CAR: (3.0, 100.0)}
    place(physics, poses)
    for _ in range(4):
        assert physics.step(0.05) == []  # the ego touches nothing
    assert physics.npc_contacts == 1
    assert physics.npc_pairs in ([(CAR, OTHER_CAR)], [(OTHER_CAR, CAR)])
