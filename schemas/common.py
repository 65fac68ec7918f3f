"""Codes shared by several producers: actor kinds and flags, navigation
commands, signal states, vehicle modes and the ego's actor id.

They travel inside arrays (``uint8`` columns of :class:`~schemas.sim.WorldTruth`
and :class:`~schemas.planner.Plan`), so each is an integer enum whose values
are part of the wire contract.
"""

from __future__ import annotations

import enum

from schemas.base import WireIntEnum

__all__ = [
    "EGO_ID",
    "ActorFlag",
    "ActorKind",
    "NavCommand",
    "SignalState",
    "VehicleMode",
]

EGO_ID = 1
"""Actor id of the ego in every world (other actors get ids above 100)."""


class NavCommand(WireIntEnum):
    """Navigation command of a route point (CARLA ``RoadOption`` codes)."""

    LEFT = 1
    RIGHT = 2
    STRAIGHT = 3
    LANE_FOLLOW = 4
    CHANGE_LANE_LEFT = 5
    CHANGE_LANE_RIGHT = 6


class ActorKind(WireIntEnum):
    """Participant class of an actor (truth) or a detected object (plans).

    The class stands for size and passability: a vehicle moves on lanes, a
    pedestrian and a cyclist cross them, a static object never moves.
    """

    VEHICLE = 1
    PEDESTRIAN = 2
    BICYCLE = 3
    """A cyclist: the rider and the bicycle."""
    STATIC = 4
    """A prop or obstacle that does not move (cones, barriers, debris)."""


class ActorFlag(enum.IntFlag):
    """Bits of ``WorldTruth.actor_flags``."""

    STATIC = 1
    """Parked, broken down or a prop: it is not going to move."""
    HAZARD = 2
    """Hazard lights on (broken down, double parked, stalled)."""
    RUNS_RED = 4
    """Ignores signals and right of way (the red-light runner of LB scenario 7)."""
    GRANTED = 8
    """Holds permission to enter the junction ahead of it."""
    NO_LANE_CHANGE = 16
    """Scripted by a scenario: keeps its lane."""


class VehicleMode(WireIntEnum):
    """What drives a vehicle slot of the world."""

    FREE = 0
    """An empty slot."""
    DRIVE = 1
    """Follows its lanes under IDM, signals and right of way."""
    PARKED = 2
    """Stands where it was placed."""


class SignalState(WireIntEnum):
    """Lamp state code of a signal group."""

    OFF = 0
    GREEN = 1
    YELLOW = 2
    RED = 3
