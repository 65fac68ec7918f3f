"""Configurations of the fast planner: the network (saved beside its
weights), training and the planner service."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from services.common.config import ServiceConfig

__all__ = [
    "DEFAULT_CHECKPOINT",
    "ModelConfig",
    "PlannerConfig",
    "TrainConfig",
]

DEFAULT_CHECKPOINT = Path(__file__).resolve().parent / "checkpoints" / "planner.pt"
"""The shipped checkpoint (its config is ``planner.json`` beside it)."""


class ModelConfig(BaseModel):
    """Shape of the network. Saved as JSON beside the weights; loading a
    checkpoint whose config differs from its weights' is refused."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    # inputs (the sensor layout of services/sim/world/sensors.py)
    bev_px: int = Field(default=128, ge=32)
    bev_m_per_px: float = Field(default=0.375, gt=0.0)
    bev_ego_row_px: int = Field(default=96, ge=0)
    bev_ego_col_px: int = Field(default=64, ge=0)
    camera_px: int = Field(default=128, ge=16)
    # encoders
    bev_channels: tuple[int, int, int] = Field(
        default=(24, 48, 96), description="BEV features at stride 4, 8 and 16"
    )
    camera_channels: tuple[int, int, int] = Field(
        default=(16, 32, 48), description="camera features at stride 2, 4 and 8"
    )
    camera_tokens: int = Field(default=8, ge=1, description="tokens per camera strip")
    # transformer
    d_model: int = Field(default=96, ge=16)
    heads: int = Field(default=4, ge=1)
    encoder_layers: int = Field(default=2, ge=1)
    decoder_layers: int = Field(default=1, ge=1)
    ffn: int = Field(default=192, ge=16)
    dropout: float = Field(default=0.1, ge=0.0, lt=1.0)
    # outputs
    waypoints: int = Field(default=6, ge=4, le=12)
    waypoint_dt_s: float = Field(default=0.5, gt=0.0)
    object_stride: int = Field(default=4, description="BEV pixels per object-map cell")
    object_head_channels: int = Field(default=32, ge=8)
    object_classes: int = Field(default=4, ge=1, description="ActorKind 1..N")
    stop_line_range_m: float = Field(default=40.0, gt=0.0)
    red_light_head: int = Field(
        default=0,
        ge=0,
        description="hidden width of a dedicated red-light head on the state "
        "token (its logit replaces the state head's); 0: none",
    )

    @model_validator(mode="after")
    def _check(self) -> ModelConfig:
        if self.d_model % self.heads:
            raise ValueError("d_model must be a multiple of heads")
        if self.bev_px % 16:
            raise ValueError("bev_px must be a multiple of 16")
        if self.object_stride != 4:
            raise ValueError("object_stride must be 4 (the stride-4 BEV features)")
        if self.camera_px % 8 or (self.camera_px // 8) % self.camera_tokens:
            raise ValueError("camera_px / 8 must be a multiple of camera_tokens")
        return self

    @property
    def object_cells(self) -> int:
        """Object-map cells along each side."""
        return self.bev_px // self.object_stride

    @property
    def cell_m(self) -> float:
        return self.object_stride * self.bev_m_per_px


class TrainConfig(ServiceConfig):
    """Settings of ``lead train``."""

    seed: int = 0
    epochs: int = Field(default=6, ge=1)
    batch_size: int = Field(default=32, ge=1)
    lr: float = Field(default=1.5e-3, gt=0.0)
    weight_decay: float = Field(default=1e-4, ge=0.0)
    warmup_steps: int = Field(default=200, ge=0)
    threads: int = Field(
        default=1,
        ge=1,
        description="torch threads; more only on an otherwise idle machine "
        "(OpenMP threads stall when other processes share the cores)",
    )
    max_minutes: float | None = Field(
        default=None, gt=0.0, description="stop after the epoch that passes this"
    )
    waypoint_weight: float = 1.0
    object_weight: float = 1.0
    flag_weight: float = 1.0
    stop_line_weight: float = 1.0
    signal_weight: float = Field(
        default=0.5, ge=0.0, description="auxiliary signal-colour loss"
    )
    red_light_pos_weight: float = Field(
        default=2.0, gt=0.0, description="BCE weight of positive red-light frames"
    )
    drop_recovery: bool = Field(
        default=False,
        description="leave the recovery frames out of training (for the ablation)",
    )
    init_checkpoint: Path | None = Field(
        default=None,
        description="start from these weights (a fine-tune); their config must "
        "be this model's",
    )
    signal_focus: bool = Field(
        default=False,
        description="train on the frames approaching a signalised stop line "
        "(within the label range) and as many other frames drawn at random",
    )
    start_focus_mps: float | None = Field(
        default=None,
        gt=0.0,
        description="train on the frames slower than this (standing, setting off) "
        "and as many other frames drawn at random",
    )
    recovery_focus: bool = Field(
        default=False,
        description="train on the frames after a spell (the expert recovering "
        "from where noise or a planner took the car) and as many others; "
        "focus options combine: the frames any of them picks",
    )
    train_only: Literal["", "red_light_head"] = Field(
        default="",
        description="fine-tune only this part of the network, the rest frozen "
        "(red_light_head: the state token is computed once per frame and the "
        "head trained on it for `epochs` passes; needs model.red_light_head)",
    )
    head_lr: float = Field(default=3e-3, gt=0.0, description="lr of train_only")
    head_batch_size: int = Field(default=256, ge=1)
    model: ModelConfig = Field(default_factory=ModelConfig)


class PlannerConfig(ServiceConfig):
    """Settings of ``lead planner``."""

    checkpoint: Path = DEFAULT_CHECKPOINT
    threads: int | None = Field(
        default=None, ge=1, description="torch threads (default: half the cores)"
    )
    freeze: bool = Field(
        default=True,
        description="trace and freeze the network at start (a frozen graph "
        "runs a third faster on CPU than the eager modules); off runs it eagerly",
    )
    object_threshold: float = Field(default=0.35, ge=0.0, le=1.0)
    max_objects: int = Field(default=48, ge=1)
    stop_line_threshold: float = Field(
        default=0.5, ge=0.0, le=1.0, description="probability a stop line is near"
    )
