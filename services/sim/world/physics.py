"""pymunk as the collision index of the world.

Vehicles and pedestrians are kinematic bodies whose poses are set from
the numpy kinematics every tick; buildings and props are static shapes.
``space.step`` then reports which footprints began to touch (pymunk 7
fires ``begin`` for kinematic-kinematic and kinematic-static contacts,
``research/sim.md`` §3). Contacts of the ego are infractions; contacts
between NPCs are counted to show traffic stays collision-free.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pymunk

from schemas.sim import ActorKind

__all__ = ["Contact", "Physics"]

EGO, VEHICLE, PEDESTRIAN, STATIC = 1, 2, 3, 4
_TYPE_OF_KIND = {
    int(ActorKind.VEHICLE): VEHICLE,
    int(ActorKind.BICYCLE): VEHICLE,
    int(ActorKind.PEDESTRIAN): PEDESTRIAN,
    int(ActorKind.STATIC): STATIC,
}


@dataclass(frozen=True)
class Contact:
    """The ego began touching something."""

    other_id: int | None
    """Actor id, or None for map geometry (buildings)."""
    other_kind: str
    """``vehicle``, ``pedestrian`` or ``static`` (Leaderboard categories)."""
    label: str


class Physics:
    """One pymunk space holding every footprint."""

    def __init__(self, buildings: list[np.ndarray]) -> None:
        self.space = pymunk.Space()
        self.contacts: list[Contact] = []
        self.npc_contacts = 0
        self.npc_pairs: list[tuple[int, int]] = []
        """Actor ids of NPC vehicle pairs that touched (diagnostics)."""
        self._bodies: dict[int, tuple[pymunk.Body, pymunk.Shape]] = {}
        self._last_ids: np.ndarray | None = None
        self._last_pose = np.zeros((0, 3))
        for poly in buildings:
            shape = pymunk.Poly(self.space.static_body, [tuple(p) for p in poly])
            shape.collision_type = STATIC
            shape.actor_id = None
            shape.label = "static.building"
            self.space.add(shape)
        self.space.on_collision(EGO, None, begin=self._ego_begin)
        self.space.on_collision(VEHICLE, VEHICLE, begin=self._npc_begin)

    def _ego_begin(
        self, arbiter: pymunk.Arbiter, space: pymunk.Space, data: object
    ) -> None:
        a, b = arbiter.shapes
        other = b if a.collision_type == EGO else a
        kind = {VEHICLE: "vehicle", PEDESTRIAN: "pedestrian"}.get(
            other.collision_type, "static"
        )
        # like the Leaderboard, static hits carry no id (deduplicated by place only)
        other_id = None if kind == "static" else other.actor_id
        self.contacts.append(Contact(other_id, kind, other.label))

    def _npc_begin(
        self, arbiter: pymunk.Arbiter, space: pymunk.Space, data: object
    ) -> None:
        self.npc_contacts += 1
        a, b = arbiter.shapes
        self.npc_pairs.append((a.actor_id, b.actor_id))

    def sync(
        self,
        ids: np.ndarray,
        kinds: np.ndarray,
        x: np.ndarray,
        y: np.ndarray,
        yaw: np.ndarray,
        length: np.ndarray,
        width: np.ndarray,
        ego_id: int,
    ) -> None:
        """Create, move and drop bodies so the space matches these actors.

        Only bodies whose pose changed since the last call are touched
        (parked cars and props cost nothing per tick).
        """
        pose = np.column_stack((x, y, yaw))
        same_ids = self._last_ids is not None and np.array_equal(ids, self._last_ids)
        if same_ids:
            moved = np.flatnonzero(np.any(pose != self._last_pose, axis=1))
            for k in moved:
                body = self._bodies[int(ids[k])][0]
                body.position = (float(x[k]), float(y[k]))
                body.angle = float(yaw[k])
            self._last_pose = pose
            return
        self._last_ids = ids.copy()
        self._last_pose = pose
        seen = set()
        for k in range(len(ids)):
            aid = int(ids[k])
            seen.add(aid)
            entry = self._bodies.get(aid)
            if entry is None:
                body = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
                kind = int(kinds[k])
                if kind == int(ActorKind.PEDESTRIAN):
                    shape: pymunk.Shape = pymunk.Circle(body, float(width[k]) / 2)
                else:
                    shape = pymunk.Poly.create_box(
                        body, (float(length[k]), float(width[k]))
                    )
                shape.collision_type = (
                    EGO if aid == ego_id else _TYPE_OF_KIND.get(kind, STATIC)
                )
                shape.actor_id = aid
                shape.label = {
                    VEHICLE: "vehicle",
                    PEDESTRIAN: "walker",
                    STATIC: "static.prop",
                    EGO: "ego",
                }[shape.collision_type]
                self.space.add(body, shape)
                entry = (body, shape)
                self._bodies[aid] = entry
            body = entry[0]
            body.position = (float(x[k]), float(y[k]))
            body.angle = float(yaw[k])
        for aid in [a for a in self._bodies if a not in seen]:
            body, shape = self._bodies.pop(aid)
            self.space.remove(body, shape)

    def step(self, dt: float) -> list[Contact]:
        """Run collision detection; returns the ego's new contacts."""
        self.contacts = []
        self.space.step(dt)
        return self.contacts
