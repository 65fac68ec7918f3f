"""Messages of the fast planner (``services/fast_planner``)."""

from __future__ import annotations

from pydantic import Field

from schemas.base import Stamped
from schemas.common import NavCommand
from schemas.ndarray import NDArray

__all__ = ["OBJECT_COLUMNS", "Plan"]

OBJECT_COLUMNS: tuple[str, ...] = (
    "x_m",
    "y_m",
    "yaw_rad",
    "speed_mps",
    "length_m",
    "width_m",
    "score",
    "kind",
)
"""Columns of a detected-object row, ego frame (x forward, y left); ``kind``
is the participant class as an :class:`~schemas.common.ActorKind` code and
``score`` the detection confidence in [0, 1]."""


class Plan(Stamped):
    """The fast system's output for one SensorFrame."""

    SCHEMA = "Plan"

    waypoints_m: NDArray("float32", (None, 2)) = Field(
        description="future ego positions every waypoint_dt_s, ego frame"
    )
    waypoint_dt_s: float = Field(
        default=0.5, gt=0.0, description="time between two waypoints [s]"
    )
    objects: NDArray("float32", (None, len(OBJECT_COLUMNS))) = Field(
        description="detected participants, columns OBJECT_COLUMNS"
    )
    red_light_prob: float = Field(ge=0.0, le=1.0)
    stop_sign_prob: float = Field(ge=0.0, le=1.0)
    junction_prob: float = Field(ge=0.0, le=1.0)
    stop_line_m: float | None = Field(
        default=None,
        ge=0.0,
        description="predicted distance from the ego's front bumper, along its "
        "route, to the stop line of the next junction entry, when one is within "
        "40 m (where to stop for a red light or a stop sign)",
    )
    speed_mps: float = Field(ge=0.0, description="ego speed the plan was made at")
    target_xy_m: list[float] = Field(
        min_length=2, max_length=2, description="route target point, ego frame"
    )
    command: NavCommand = Field(description="navigation command in force")
    inference_ms: float = Field(ge=0.0)
    model_id: str = ""
