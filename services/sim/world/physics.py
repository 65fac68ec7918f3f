"""pymunk as the collision, trigger and query index of the world.

Vehicles, pedestrians and props are kinematic bodies whose poses are set
from the numpy kinematics every tick; buildings are static shapes.
``space.step`` then reports which footprints touch (pymunk 7 fires
``begin`` once and ``pre_solve`` on every step of a kinematic-kinematic or
kinematic-static contact, ``research/sim.md`` §3). The ego's contacts are
reported on every step they last, as CARLA's collision sensor reports them,
and the scorer deduplicates them (LB1.0 CollisionTest). Contacts between
NPCs are counted once each to show traffic stays collision-free. Sensor
shapes mark trigger areas (stop-sign boxes), and point queries tell
scenarios where there is room to place an actor.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pymunk
import pymunk.batch

from schemas.sim import ActorKind

__all__ = ["Contact", "Physics"]

EGO, VEHICLE, PEDESTRIAN, STATIC, TRIGGER = 1, 2, 3, 4, 5
TRIGGER_CATEGORY = 0b10
"""Shape-filter category of trigger areas (left out of space queries)."""
SOLID = pymunk.ShapeFilter(mask=pymunk.ShapeFilter.ALL_MASKS() ^ TRIGGER_CATEGORY)
_TYPE_OF_KIND = {
    int(ActorKind.VEHICLE): VEHICLE,
    int(ActorKind.BICYCLE): VEHICLE,
    int(ActorKind.PEDESTRIAN): PEDESTRIAN,
    int(ActorKind.STATIC): STATIC,
}
_LABEL_OF_KIND = {
    int(ActorKind.VEHICLE): "vehicle.car",
    int(ActorKind.BICYCLE): "vehicle.bicycle",
    int(ActorKind.PEDESTRIAN): "walker.pedestrian",
    int(ActorKind.STATIC): "static.prop",
}
"""CARLA-like type ids, which the Leaderboard's collision messages quote."""
MAP_LABEL = "static.building"
"""Type id of map geometry, the only thing hit without an actor id."""


@dataclass(frozen=True)
class Contact:
    """The ego touches something on this step."""

    other_id: int | None
    """Actor id (vehicles, walkers, props), or None for map geometry (buildings)."""
    other_kind: str
    """``vehicle``, ``pedestrian`` or ``static`` (Leaderboard categories)."""
    label: str
    """CARLA-like type id: ``vehicle.car``, ``static.prop``, ``static.building`` ..."""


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
        self._slots = 0
        """Bodies in the space, in its native order."""
        self._at = np.zeros(0, dtype=np.int64)
        """The native slots that hold an actor ..."""
        self._actor_of = np.zeros(0, dtype=np.int64)
        """... and the index of that actor in :meth:`sync`'s arrays."""
        for poly in buildings:
            shape = pymunk.Poly(self.space.static_body, [tuple(p) for p in poly])
            shape.collision_type = STATIC
            shape.actor_id = None
            shape.label = MAP_LABEL
            self.space.add(shape)
        self.space.on_collision(EGO, None, pre_solve=self._ego_touch)
        self.space.on_collision(VEHICLE, VEHICLE, begin=self._npc_begin)

    def add_trigger(self, tag: str, polygon: np.ndarray) -> None:
        """A sensor area (a stop sign trigger box, say) for :meth:`triggers_at`."""
        shape = pymunk.Poly(self.space.static_body, [tuple(p) for p in polygon])
        shape.sensor = True
        shape.collision_type = TRIGGER
        shape.filter = pymunk.ShapeFilter(categories=TRIGGER_CATEGORY)
        shape.tag = tag
        self.space.add(shape)

    def triggers_at(self, x: float, y: float) -> set[str]:
        """Tags of the trigger areas containing the point (the Leaderboard tests
        a vehicle's location, not its whole box)."""
        hits = self.space.point_query(
            (x, y), 0.0, pymunk.ShapeFilter(mask=TRIGGER_CATEGORY)
        )
        return {
            hit.shape.tag for hit in hits if hit.shape.sensor and hit.distance <= 0.0
        }

    def free(self, x: float, y: float, clearance_m: float) -> bool:
        """Whether no footprint (vehicle, walker, prop, building) is within reach."""
        return self.space.point_query_nearest((x, y), clearance_m, SOLID) is None

    def _ego_touch(
        self, arbiter: pymunk.Arbiter, space: pymunk.Space, data: object
    ) -> None:
        a, b = arbiter.shapes
        other = b if a.collision_type == EGO else a
        if other.sensor:
            return  # a trigger area, not a collision
        kind = {VEHICLE: "vehicle", PEDESTRIAN: "pedestrian"}.get(
            other.collision_type, "static"
        )
        self.contacts.append(Contact(other.actor_id, kind, other.label))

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

        Poses go in through pymunk's batch API (one call for every body,
        ~16x faster than setting them one by one, ``research/sim.md`` §3).
        """
        same_ids = self._last_ids is not None and np.array_equal(ids, self._last_ids)
        if same_ids:
            self._set_poses(x, y, yaw)
            return
        self._last_ids = ids.copy()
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
                shape.label = (
                    "ego" if aid == ego_id else _LABEL_OF_KIND.get(kind, "static.prop")
                )
                self.space.add(body, shape)
                entry = (body, shape)
                self._bodies[aid] = entry
        for aid in [a for a in self._bodies if a not in seen]:
            body, shape = self._bodies.pop(aid)
            self.space.remove(body, shape)
        # the space keeps its bodies in its own order (removals reorder it):
        # remember which actor each native slot holds, for batched pose updates
        buf = pymunk.batch.Buffer()
        pymunk.batch.get_space_bodies(self.space, pymunk.batch.BodyFields.BODY_ID, buf)
        native = np.frombuffer(buf.int_buf(), dtype=np.int64)
        index_of_body = {self._bodies[int(a)][0].id: k for k, a in enumerate(ids)}
        # -1: a body that is not an actor (the static body keeps its origin pose)
        order = np.array(
            [index_of_body.get(int(b), -1) for b in native], dtype=np.int64
        )
        self._slots = len(order)
        self._at = np.flatnonzero(order >= 0)
        self._actor_of = order[self._at]
        self._set_poses(x, y, yaw)

    def _set_poses(self, x: np.ndarray, y: np.ndarray, yaw: np.ndarray) -> None:
        """Write every kinematic body's pose in one batched call."""
        # angle, x, y per body: rows here, columns in the buffer
        poses = np.zeros((3, self._slots))
        for row, values in zip(poses, (yaw, x, y), strict=True):
            row[self._at] = values.take(self._actor_of)
        buf = pymunk.batch.Buffer()
        buf.set_float_buf(poses.T.tobytes())
        pymunk.batch.set_space_bodies(
            self.space,
            pymunk.batch.BodyFields.ANGLE | pymunk.batch.BodyFields.POSITION,
            buf,
        )

    def step(self, dt: float) -> list[Contact]:
        """Run collision detection; returns everything the ego touches now."""
        self.contacts = []
        self.space.step(dt)
        return self.contacts
