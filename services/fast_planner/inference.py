"""The planner's inference: one SensorFrame in, one Plan out.

Pure of transport: ``main.py`` moves frames and plans over the bus. The
network runs under ``torch.inference_mode`` with batch norms folded into
their convolutions, on a thread count set for the machine (half its
cores by default: the world, the arbiter and the workers need the rest).
"""

from __future__ import annotations

import os
import time
import warnings

import numpy as np
import torch
from torch import nn

from schemas.planner import OBJECT_COLUMNS, Plan
from schemas.sim import SensorFrame
from services.fast_planner.checkpoint import load_checkpoint
from services.fast_planner.config import PlannerConfig
from services.fast_planner.inputs import planner_inputs
from services.fast_planner.model import PlannerNet, decode_objects

__all__ = ["Planner", "default_threads", "fold_batch_norms", "freeze_network"]


def default_threads() -> int:
    """Half the machine's cores, at least one."""
    return max(1, (os.cpu_count() or 2) // 2)


def _fold(conv: nn.Module, bn: nn.Module) -> None:
    w = conv.weight
    scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    shape = (-1,) + (1,) * (w.dim() - 1)
    conv.weight = nn.Parameter(w * scale.reshape(shape))
    bias = conv.bias if conv.bias is not None else torch.zeros_like(bn.running_mean)
    conv.bias = nn.Parameter((bias - bn.running_mean) * scale + bn.bias)


def fold_batch_norms(module: nn.Module) -> nn.Module:
    """Fold every BatchNorm that follows a convolution into it (eval only).

    Sequences (conv, bn, ...) and the blocks' ``convN``/``bnN`` pairs are
    folded in place; each folded norm becomes an identity. Outputs are
    unchanged up to float rounding.
    """
    for child in module.modules():
        if isinstance(child, nn.Sequential):
            items = list(child)
            for i in range(len(items) - 1):
                if isinstance(items[i], nn.Conv1d | nn.Conv2d) and isinstance(
                    items[i + 1], nn.BatchNorm1d | nn.BatchNorm2d
                ):
                    _fold(items[i], items[i + 1])
                    child[i + 1] = nn.Identity()
        for k in (1, 2):
            conv, bn = getattr(child, f"conv{k}", None), getattr(child, f"bn{k}", None)
            if isinstance(conv, nn.Conv1d | nn.Conv2d) and isinstance(
                bn, nn.BatchNorm1d | nn.BatchNorm2d
            ):
                _fold(conv, bn)
                setattr(child, f"bn{k}", nn.Identity())
    return module


class _Outputs(nn.Module):
    """The network with its outputs as a tuple, which a trace can record."""

    def __init__(self, net: PlannerNet) -> None:
        super().__init__()
        self.net = net

    def forward(
        self,
        bev: torch.Tensor,
        cameras: torch.Tensor,
        speed_mps: torch.Tensor,
        target_xy_m: torch.Tensor,
        command: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        out = self.net(bev, cameras, speed_mps, target_xy_m, command)
        return out.waypoints, out.state, out.object_map


def freeze_network(
    net: PlannerNet, example: tuple[torch.Tensor, ...]
) -> torch.jit.ScriptModule:
    """``net`` (eval, norms folded) traced on one batch of ``example``
    inputs and frozen: weights become constants of one graph with no
    Python in between. Its outputs are (waypoints, state, object_map), the
    same as the eager network's up to float rounding, for inputs of the
    example's shapes (the planner's are fixed by the checkpoint's config).

    The weights are kept in the default memory layout: on the CPUs
    measured, the frozen graph ran faster that way than channels-last.
    TorchScript is deprecated in favour of ``torch.compile`` and
    ``torch.export``, but neither serves here: ``torch.compile`` needs a C++
    toolchain and compiled for 41 s at its first call on two cores, then
    ran no faster than this graph, and the module of ``torch.export`` ran
    no faster than the eager network. Its
    deprecation warning is silenced for these two calls only, as are the
    tracer's notes on shape checks it records as constants (the shapes are
    fixed).
    """
    net = net.to(memory_format=torch.contiguous_format)
    with torch.inference_mode(), warnings.catch_warnings():
        warnings.filterwarnings(
            "ignore",
            message=r"`torch\.jit\.\w+` is deprecated",
            category=DeprecationWarning,
        )
        warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)
        traced = torch.jit.trace(_Outputs(net), example, check_trace=False)
        return torch.jit.freeze(traced.eval())


class Planner:
    """A loaded network that answers SensorFrames with Plans."""

    def __init__(self, config: PlannerConfig, net: PlannerNet | None = None) -> None:
        """Load ``config.checkpoint`` (raises
        :class:`~services.fast_planner.checkpoint.CheckpointError`), or use ``net``."""
        self.config = config
        threads = config.threads or default_threads()
        torch.set_num_threads(threads)
        self.threads = threads
        if net is None:
            net, self.model_id = load_checkpoint(config.checkpoint)
        else:
            self.model_id = "in-memory"
        net = fold_batch_norms(net.eval()).to(memory_format=torch.channels_last)
        self.cfg = net.cfg
        self.net: nn.Module = net
        if config.freeze:
            self.net = freeze_network(net, self._example())
        self.frames = 0

    def _example(self) -> tuple[torch.Tensor, ...]:
        """Inputs of the shapes and types :meth:`plan` feeds the network."""
        cfg = self.cfg
        return (
            torch.zeros((1, 3, cfg.bev_px, cfg.bev_px), dtype=torch.uint8),
            torch.zeros((1, 3, 4, cfg.camera_px), dtype=torch.float32),
            torch.tensor([0.0]),
            torch.zeros((1, 2), dtype=torch.float32),
            torch.tensor([4]),
        )

    def plan(self, frame: SensorFrame) -> Plan:
        """The Plan for one frame."""
        started = time.perf_counter()
        inputs = planner_inputs(frame)
        with torch.inference_mode():
            out = self.net(
                torch.from_numpy(inputs.bev[None]),
                torch.from_numpy(inputs.cameras[None]),
                torch.tensor([inputs.speed_mps]),
                torch.from_numpy(inputs.target_xy_m[None]),
                torch.tensor([int(inputs.command)]),
            )
            if not isinstance(out, tuple):
                out = (out.waypoints, out.state, out.object_map)
            waypoints_t, state_t, object_map = out
            state = torch.sigmoid(state_t[0]).tolist()
            objects = decode_objects(
                object_map,
                self.cfg,
                self.config.object_threshold,
                self.config.max_objects,
            )[0]
            waypoints = waypoints_t[0].numpy().astype(np.float32)
        stop_line = None
        if state[3] > self.config.stop_line_threshold:
            stop_line = float(state[4] * self.cfg.stop_line_range_m)
        self.frames += 1
        return Plan(
            tick=frame.tick,
            sim_time_s=frame.sim_time_s,
            waypoints_m=waypoints,
            waypoint_dt_s=self.cfg.waypoint_dt_s,
            objects=objects.reshape(-1, len(OBJECT_COLUMNS)),
            red_light_prob=float(state[0]),
            stop_sign_prob=float(state[1]),
            junction_prob=float(state[2]),
            stop_line_m=stop_line,
            speed_mps=inputs.speed_mps,
            target_xy_m=[float(v) for v in inputs.target_xy_m],
            command=inputs.command,
            inference_ms=(time.perf_counter() - started) * 1e3,
            model_id=self.model_id,
        )
