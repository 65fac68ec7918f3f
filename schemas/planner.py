"""Messages of the fast planner (``services/fast_planner``)."""

from __future__ import annotations

from pydantic import Field

from schemas.base import Stamped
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
)
"""Columns of a detected-object row, ego frame (x forward, y left)."""


class Plan(Stamped):
    """The fast system's output for one SensorFrame."""

    SCHEMA = "Plan"

    waypoints_m: NDArray("float32", (None, 2)) = Field(
        description="future ego positions at 0.5 s spacing, ego frame"
    )
    objects: NDArray("float32", (None, len(OBJECT_COLUMNS))) = Field(
        description="detected participants, columns OBJECT_COLUMNS"
    )
    red_light_prob: float = Field(ge=0.0, le=1.0)
    stop_sign_prob: float = Field(ge=0.0, le=1.0)
    junction_prob: float = Field(ge=0.0, le=1.0)
    speed_mps: float = Field(ge=0.0, description="ego speed the plan was made at")
    target_xy_m: list[float] = Field(
        min_length=2, max_length=2, description="route target point, ego frame"
    )
    command: int = Field(description="NavCommand code in force")
    inference_ms: float = Field(ge=0.0)
    model_id: str = ""
