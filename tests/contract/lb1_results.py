"""What the Leaderboard 1.0 tools read from a results file, as pydantic models.

Written from the tools' source on the ``leaderboard-1.0`` branch of
carla-simulator/leaderboard; each field names the reader that needs it:

* ``leaderboard/utils/statistics_manager.py``: ``resume`` turns every
  ``_checkpoint.records`` entry into a record; ``compute_global_statistics``
  reads its ``scores`` (three keys), ``meta.route_length``,
  ``meta.duration_game``, ``meta.duration_system``, ``len()`` of each of the
  nine ``infractions`` lists, ``status``, ``route_id`` and ``index``;
  ``save_record`` puts a record at position ``index`` of the list, so a
  record's index is its position; ``save_global_record`` formats ``values``
  from the global record and checks ``progress[1]``.
* ``leaderboard/utils/route_indexer.py``: ``resume`` reads ``progress`` as
  ``[done, total]``.
* ``scripts/generate_evalai_stdout.py``: looks every ``sensors`` name up in a
  fixed table (any other name is a KeyError), reads ``progress`` and each
  record's ``route_id``, ``index``, ``status``, ``scores`` and
  ``meta.duration_game`` / ``meta.duration_system``.
* ``scripts/generate_evalai_results.py``: the global record's three scores and
  nine infraction rates.
* ``scripts/merge_statistics.py``: ``sensors`` (equal across files), the
  records, ``progress[1]``, and sorts records by
  ``int(route_id.split('_')[1])``.
* ``entry_status`` values: those ``leaderboard_evaluator.py`` and
  ``save_global_record`` write.

Extra keys are allowed everywhere: the tools ignore them (our ``lead``).
The names and labels are spelled out here from that source on purpose, not
imported from ``services.sim.scoring``: the model is the other side of the
contract.
"""

from __future__ import annotations

from typing import Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    StrictBool,
    StrictInt,
    model_validator,
)

InfractionKey = Literal[
    "collisions_pedestrian",
    "collisions_vehicle",
    "collisions_layout",
    "red_light",
    "stop_infraction",
    "outside_route_lanes",
    "route_dev",
    "route_timeout",
    "vehicle_blocked",
]
INFRACTION_KEYS: frozenset[str] = frozenset(InfractionKey.__args__)  # type: ignore[attr-defined]

SensorIcon = Literal[
    "carla_camera",
    "carla_lidar",
    "carla_radar",
    "carla_gnss",
    "carla_imu",
    "carla_opendrive_map",
    "carla_speedometer",
]
"""generate_evalai_stdout.PRETTY_SENSORS keys."""

EntryStatus = Literal[
    "Started",
    "Finished",
    "Finished with missing data",
    "Finished with agent errors",
    "Rejected",
    "Crashed",
]

LABELS = [
    "Avg. driving score",
    "Avg. route completion",
    "Avg. infraction penalty",
    "Collisions with pedestrians",
    "Collisions with vehicles",
    "Collisions with layout",
    "Red lights infractions",
    "Stop sign infractions",
    "Off-road infractions",
    "Route deviations",
    "Route timeouts",
    "Agent blocked",
]
"""save_global_record's labels."""


def _require_every_key(infractions: dict[str, object]) -> None:
    """compute_global_statistics and generate_evalai_results index all nine."""
    missing = INFRACTION_KEYS - set(infractions)
    if missing:
        raise ValueError(f"infractions lack {sorted(missing)}")


class _Open(BaseModel):
    model_config = ConfigDict(extra="allow")


class Scores(_Open):
    score_route: float
    score_penalty: float
    score_composed: float


class RouteMeta(_Open):
    route_length: float
    duration_game: float
    duration_system: float


class RouteRecord(_Open):
    route_id: str = Field(pattern=r"^RouteScenario_\d+(_|$)")
    index: StrictInt = Field(ge=0)
    status: str = Field(pattern=r"^(Completed|Failed( - .+)?)$")
    infractions: dict[InfractionKey, list[str]]
    scores: Scores
    meta: RouteMeta

    @model_validator(mode="after")
    def _all_infraction_keys(self) -> RouteRecord:
        _require_every_key(self.infractions)
        return self


class StdDev(_Open):
    score_route: float | Literal["NaN"]
    score_penalty: float | Literal["NaN"]
    score_composed: float | Literal["NaN"]


class GlobalMeta(_Open):
    total_length: float
    duration_game: float
    duration_system: float
    exceptions: list[tuple[str, StrictInt, str]] | None = None


class GlobalRecord(_Open):
    route_id: Literal[-1]
    index: Literal[-1]
    status: Literal["Completed", "Failed"]
    infractions: dict[InfractionKey, float]
    scores: Scores
    scores_std_dev: StdDev
    meta: GlobalMeta

    @model_validator(mode="after")
    def _all_infraction_keys(self) -> GlobalRecord:
        _require_every_key(self.infractions)
        return self


class Checkpoint(_Open):
    progress: tuple[StrictInt, StrictInt]
    records: list[RouteRecord]
    global_record: GlobalRecord

    @model_validator(mode="after")
    def _index_is_position(self) -> Checkpoint:
        for position, record in enumerate(self.records):
            if record.index != position:
                raise ValueError(
                    f"record {record.route_id} has index {record.index} at "
                    f"position {position}: resume would overwrite the wrong record"
                )
        ids = [r.route_id for r in self.records]
        if len(set(ids)) != len(ids):
            raise ValueError("a route id appears twice")
        return self


class ResultsFile(_Open):
    sensors: list[SensorIcon]
    values: list[str] = Field(min_length=12, max_length=12)
    labels: list[str]
    entry_status: EntryStatus
    eligible: StrictBool
    checkpoint: Checkpoint = Field(alias="_checkpoint")

    @model_validator(mode="after")
    def _values_follow_the_global_record(self) -> ResultsFile:
        if self.labels != LABELS:
            raise ValueError("labels differ from the Leaderboard's")
        glob = self.checkpoint.global_record
        rates = glob.infractions
        expected = [
            glob.scores.score_composed,
            glob.scores.score_route,
            glob.scores.score_penalty,
            rates["collisions_pedestrian"],
            rates["collisions_vehicle"],
            rates["collisions_layout"],
            rates["red_light"],
            rates["stop_infraction"],
            rates["outside_route_lanes"],
            rates["route_dev"],
            rates["route_timeout"],
            rates["vehicle_blocked"],
        ]
        if self.values != [f"{v:.3f}" for v in expected]:
            raise ValueError("values are not the global record's, to 3 decimals")
        return self
