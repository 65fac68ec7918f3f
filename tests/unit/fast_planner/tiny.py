"""A tiny network configuration, so tests that build networks take milliseconds."""

from __future__ import annotations

from services.fast_planner.config import ModelConfig

TINY = ModelConfig(
    bev_channels=(8, 8, 16),
    camera_channels=(4, 8, 8),
    camera_tokens=2,
    d_model=16,
    heads=2,
    encoder_layers=1,
    decoder_layers=1,
    ffn=32,
    object_head_channels=8,
    dropout=0.0,
)
