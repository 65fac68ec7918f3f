"""Route and scenario specifications (the contents of ``routes/*.yaml``).

A route names a town and the sequence of road-graph nodes it drives
through; the world turns that into lanes and a dense 1 m route. Scenarios
are placed by distance along the route and fire once when the ego gets
there (Leaderboard 1.0 scenario triggers, ``research/leaderboard.md`` §2).
The same models travel inside ``sim/admin`` requests, so a remote world
needs no copy of the file.
"""

from __future__ import annotations

from typing import Annotated

from pydantic import Field, StringConstraints, field_validator, model_validator

from schemas.base import Message, WireEnum

__all__ = [
    "RouteFile",
    "RouteSpec",
    "ScenarioSpec",
    "ScenarioType",
    "TrafficSpec",
]

Identifier = Annotated[
    str, StringConstraints(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}$")
]
"""Ids usable inside Zenoh keys and file names."""


class ScenarioType(WireEnum):
    """Scenario kinds: Leaderboard 1.0 scenarios 1-10 and the edge cases."""

    CONTROL_LOSS = "control_loss"  # LB 1
    LEAD_VEHICLE_BRAKE = "lead_vehicle_brake"  # LB 2
    OCCLUDED_PEDESTRIAN = "occluded_pedestrian"  # LB 3
    CYCLIST_AFTER_TURN = "cyclist_after_turn"  # LB 4
    SLOW_LEAD_VEHICLE = "slow_lead_vehicle"  # LB 5
    OVERTAKE_ONCOMING = "overtake_oncoming"  # LB 6
    RED_LIGHT_RUNNER = "red_light_runner"  # LB 7
    UNPROTECTED_LEFT = "unprotected_left"  # LB 8
    RIGHT_TURN_CROSSING = "right_turn_crossing"  # LB 9
    UNSIGNALISED_JUNCTION = "unsignalised_junction"  # LB 10
    BROKEN_DOWN_VEHICLE = "broken_down_vehicle"
    CONSTRUCTION_ZONE = "construction_zone"
    DOUBLE_PARKED = "double_parked"
    JUNCTION_DEADLOCK = "junction_deadlock"
    KERB_PEDESTRIAN = "kerb_pedestrian"


LEADERBOARD_NUMBER: dict[ScenarioType, int] = {
    ScenarioType.CONTROL_LOSS: 1,
    ScenarioType.LEAD_VEHICLE_BRAKE: 2,
    ScenarioType.OCCLUDED_PEDESTRIAN: 3,
    ScenarioType.CYCLIST_AFTER_TURN: 4,
    ScenarioType.SLOW_LEAD_VEHICLE: 5,
    ScenarioType.OVERTAKE_ONCOMING: 6,
    ScenarioType.RED_LIGHT_RUNNER: 7,
    ScenarioType.UNPROTECTED_LEFT: 8,
    ScenarioType.RIGHT_TURN_CROSSING: 9,
    ScenarioType.UNSIGNALISED_JUNCTION: 10,
}
"""Leaderboard 1.0 scenario number of each standard scenario."""


class ScenarioSpec(Message):
    """One scenario instance on a route."""

    SCHEMA = "ScenarioSpec"

    id: Identifier | None = Field(
        default=None, description="unique within the route; defaulted to type+index"
    )
    type: ScenarioType
    trigger_m: float = Field(
        ge=0.0, description="distance along the dense route where it fires [m]"
    )
    params: dict[str, float | int | str | bool] = Field(
        default_factory=dict, description="type-specific parameters"
    )


class TrafficSpec(Message):
    """Background traffic of a route."""

    SCHEMA = "TrafficSpec"

    vehicles: int = Field(default=30, ge=0, le=200, description="NPC vehicles")
    pedestrians: int = Field(default=10, ge=0, le=100, description="pedestrians")
    parked: int = Field(default=0, ge=0, le=200, description="parked cars at kerbs")
    props: int = Field(
        default=0,
        ge=0,
        le=200,
        description="props beside the route (warning triangles, cones, "
        "barriers): on the kerbs, and on lanes the route never takes",
    )


class RouteSpec(Message):
    """A route: town, the road-graph nodes it passes, traffic and scenarios."""

    SCHEMA = "RouteSpec"

    id: Identifier
    town: Identifier = Field(description="town01..town07, or 'procedural'")
    town_seed: int | None = Field(
        default=None, description="seed of a procedural town (town='procedural')"
    )
    path: list[Identifier] = Field(
        min_length=2, description="road-graph node ids visited in order"
    )
    start_frac: float = Field(
        default=0.1, ge=0.0, le=1.0, description="start, as a fraction of road 1"
    )
    end_frac: float = Field(
        default=0.9, ge=0.0, le=1.0, description="end, as a fraction of the last road"
    )
    traffic: TrafficSpec = Field(default_factory=TrafficSpec)
    scenarios: list[ScenarioSpec] = Field(default_factory=list)

    @model_validator(mode="after")
    def _check(self) -> RouteSpec:
        if self.town == "procedural" and self.town_seed is None:
            raise ValueError("a procedural town needs town_seed")
        ids = [s.id for s in self.scenarios if s.id is not None]
        if len(ids) != len(set(ids)):
            raise ValueError("scenario ids must be unique within a route")
        return self


class RouteFile(Message):
    """A whole route file."""

    SCHEMA = "RouteFile"

    version: int = Field(default=1, ge=1, le=1)
    description: str = ""
    routes: list[RouteSpec] = Field(min_length=1)

    @field_validator("routes")
    @classmethod
    def _unique(cls, routes: list[RouteSpec]) -> list[RouteSpec]:
        ids = [r.id for r in routes]
        dup = sorted({i for i in ids if ids.count(i) > 1})
        if dup:
            raise ValueError(f"duplicate route ids: {', '.join(dup)}")
        return routes
