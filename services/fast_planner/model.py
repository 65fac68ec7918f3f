"""The end-to-end planner network (DESIGN §6), after InterFuser and TransFuser
(``research/leaderboard.md`` §3.1, §4), sized for two CPU cores.

- **BEV encoder**: a ResNet-style CNN over the LiDAR BEV histogram: a 4x4
  patch stem (stride 4), then basic residual blocks at strides 4, 8 and 16.
  The stride-16 map becomes 8 x 8 tokens.
- **Camera encoder**: a 1D ResNet over each RGB-D strip (weights shared by
  the three, a learned embedding says which), pooled to a few tokens each.
- **Measurement token**: speed, route target point and command.
- **Transformer encoder** over all tokens, with learned positions.
- **Transformer decoder**: one query per waypoint and one state query.
  Waypoint queries give position steps (summed, so the path is a chain);
  the state query gives the red-light, stop-sign and junction logits and
  the stop-line presence and distance.
- **Dense object map** (InterFuser style, on a CenterNet-like decoding):
  the encoded BEV tokens go back up an FPN to the stride-4 map (1.5 m
  cells), where each cell predicts objectness, sub-cell offset, log box
  size, heading (sin, cos), velocity (ego frame) and class.

Objects are decoded by :func:`decode_objects` into rows of
``schemas.planner.OBJECT_COLUMNS``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812
from torch import nn

from schemas.common import NavCommand
from services.fast_planner.config import ModelConfig

__all__ = [
    "OBJECT_MAP_CHANNELS",
    "SIGNAL_CLASSES",
    "PlannerNet",
    "PlannerOutput",
    "decode_objects",
]

COMMANDS = len(NavCommand)
SPEED_SCALE_MPS = 10.0
TARGET_SCALE_M = 40.0
VELOCITY_SCALE_MPS = 5.0
SIGNAL_CLASSES = 4
"""No signal near, green, yellow, red (SignalState codes 0-3)."""
OBJECT_MAP_CHANNELS = 9
"""Before the class logits: heat, offset row/col, log length/width,
sin/cos heading, velocity x/y (scaled by VELOCITY_SCALE_MPS)."""


class _Block(nn.Module):
    """ResNet basic block: two 3-wide convolutions and a shortcut."""

    conv: type[nn.Module]
    norm: type[nn.Module]

    def __init__(self, cin: int, cout: int, stride: int = 1) -> None:
        super().__init__()
        conv, norm = self.conv, self.norm
        self.conv1 = conv(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = norm(cout)
        self.conv2 = conv(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = norm(cout)
        self.short = (
            nn.Sequential(conv(cin, cout, 1, stride, bias=False), norm(cout))
            if stride != 1 or cin != cout
            else nn.Identity()
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return F.relu(y + self.short(x))


class Block2d(_Block):
    """The basic block on BEV maps."""

    conv, norm = nn.Conv2d, nn.BatchNorm2d


class Block1d(_Block):
    """The basic block on camera strips."""

    conv, norm = nn.Conv1d, nn.BatchNorm1d


class BevEncoder(nn.Module):
    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        c4, c8, c16 = cfg.bev_channels
        self.stem = nn.Sequential(
            nn.Conv2d(3, c4, 4, 4, bias=False), nn.BatchNorm2d(c4), nn.ReLU()
        )
        self.s4 = Block2d(c4, c4)
        self.s8 = Block2d(c4, c8, 2)
        self.s16 = Block2d(c8, c16, 2)

    def forward(
        self, bev: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        f4 = self.s4(self.stem(bev))
        f8 = self.s8(f4)
        return f4, f8, self.s16(f8)


class CameraEncoder(nn.Module):
    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        c2, c4, c8 = cfg.camera_channels
        self.stem = nn.Sequential(
            nn.Conv1d(4, c2, 5, 2, 2, bias=False), nn.BatchNorm1d(c2), nn.ReLU()
        )
        self.b2 = Block1d(c2, c2)
        self.b4 = Block1d(c2, c4, 2)
        self.b8 = Block1d(c4, c8, 2)
        self.pool = nn.AdaptiveMaxPool1d(cfg.camera_tokens)

    def forward(self, strips: torch.Tensor) -> torch.Tensor:
        """(B, 3, 4, W) -> (B, 3, C, T)."""
        b, n, c, w = strips.shape
        x = self.b8(self.b4(self.b2(self.stem(strips.reshape(b * n, c, w)))))
        x = self.pool(x)
        return x.reshape(b, n, x.shape[1], x.shape[2])


@dataclass
class PlannerOutput:
    """Raw network outputs of a batch."""

    waypoints: torch.Tensor
    """(B, N, 2) metres, ego frame."""
    state: torch.Tensor
    """(B, 5 + SIGNAL_CLASSES): logits of red light, stop sign, junction and
    "a stop line is near"; the stop-line distance as a fraction of
    stop_line_range_m (pre-sigmoid); then logits of the colour of the signal
    governing the next entry when its line is near (none, green, yellow,
    red), an auxiliary task that makes the network read the lamps."""
    object_map: torch.Tensor
    """(B, OBJECT_MAP_CHANNELS + classes, S, S)."""


class PlannerNet(nn.Module):
    """BEV + cameras + measurements -> waypoints, flags, object map."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        c4, c8, c16 = cfg.bev_channels
        self.bev = BevEncoder(cfg)
        self.cams = CameraEncoder(cfg)
        side = cfg.bev_px // 16
        self.bev_tokens = side * side
        self.bev_proj = nn.Linear(c16, d)
        self.cam_proj = nn.Linear(cfg.camera_channels[2], d)
        self.bev_pos = nn.Parameter(torch.zeros(1, self.bev_tokens, d))
        self.cam_pos = nn.Parameter(torch.zeros(1, 3 * cfg.camera_tokens, d))
        self.meas = nn.Sequential(
            nn.Linear(3 + COMMANDS, d), nn.ReLU(), nn.Linear(d, d)
        )
        self.meas_pos = nn.Parameter(torch.zeros(1, 1, d))
        layer = nn.TransformerEncoderLayer(
            d, cfg.heads, cfg.ffn, cfg.dropout, batch_first=True, norm_first=True
        )
        self.encoder = nn.TransformerEncoder(
            layer, cfg.encoder_layers, enable_nested_tensor=False
        )
        dec = nn.TransformerDecoderLayer(
            d, cfg.heads, cfg.ffn, cfg.dropout, batch_first=True, norm_first=True
        )
        self.decoder = nn.TransformerDecoder(dec, cfg.decoder_layers)
        self.queries = nn.Parameter(torch.zeros(1, cfg.waypoints + 1, d))
        self.wp_head = nn.Linear(d, 2)
        self.state_head = nn.Sequential(
            nn.Linear(d, d), nn.ReLU(), nn.Linear(d, 5 + SIGNAL_CLASSES)
        )
        self.red_head: nn.Module | None = None
        if cfg.red_light_head:
            self.red_head = nn.Sequential(
                nn.Linear(d, cfg.red_light_head),
                nn.ReLU(),
                nn.Linear(cfg.red_light_head, 1),
            )
        # FPN back to stride 4 for the dense object map
        self.up16 = nn.Conv2d(d, c8, 1)
        self.lat8 = nn.Conv2d(c8, c8, 1)
        self.mix8 = nn.Sequential(nn.Conv2d(c8, c8, 3, 1, 1), nn.ReLU())
        self.up8 = nn.Conv2d(c8, cfg.object_head_channels, 1)
        self.lat4 = nn.Conv2d(c4, cfg.object_head_channels, 1)
        h = cfg.object_head_channels
        self.mix4 = nn.Sequential(
            nn.Conv2d(h, h, 3, 1, 1, groups=h),
            nn.Conv2d(h, h, 1),
            nn.ReLU(),
        )
        self.obj_out = nn.Conv2d(h, OBJECT_MAP_CHANNELS + cfg.object_classes, 1)
        self._init()
        # channels-last convolutions run about a quarter faster on CPU
        self.to(memory_format=torch.channels_last)

    def _init(self) -> None:
        for p in (self.bev_pos, self.cam_pos, self.meas_pos, self.queries):
            nn.init.normal_(p, std=0.02)
        nn.init.constant_(self.obj_out.bias, 0.0)
        # CenterNet's prior: heat logits start at p = 0.01
        with torch.no_grad():
            self.obj_out.bias[0] = -math.log((1 - 0.01) / 0.01)
        nn.init.normal_(self.wp_head.weight, std=0.01)
        nn.init.constant_(self.wp_head.bias, 0.0)

    def forward(
        self,
        bev: torch.Tensor,
        cameras: torch.Tensor,
        speed_mps: torch.Tensor,
        target_xy_m: torch.Tensor,
        command: torch.Tensor,
    ) -> PlannerOutput:
        """``bev`` (B, 3, H, W) uint8 or float in [0, 255]; ``cameras``
        (B, 3, 4, W); ``speed_mps`` (B,); ``target_xy_m`` (B, 2); ``command``
        (B,) NavCommand codes."""
        cfg = self.cfg
        x = (bev.float() * (1.0 / 255.0)).contiguous(memory_format=torch.channels_last)
        f4, f8, f16 = self.bev(x)
        b = x.shape[0]
        bev_tok = self.bev_proj(f16.flatten(2).transpose(1, 2)) + self.bev_pos
        cam = self.cams(cameras.float())  # (B, 3, C, T)
        cam_tok = self.cam_proj(cam.permute(0, 1, 3, 2).reshape(b, -1, cam.shape[2]))
        cam_tok = cam_tok + self.cam_pos
        onehot = F.one_hot((command.long() - 1).clamp(0, COMMANDS - 1), COMMANDS)
        meas_in = torch.cat(
            (
                (speed_mps.float() / SPEED_SCALE_MPS)[:, None],
                target_xy_m.float() / TARGET_SCALE_M,
                onehot.float(),
            ),
            dim=1,
        )
        meas = self.meas(meas_in)[:, None, :]
        tokens = torch.cat((bev_tok, cam_tok, meas + self.meas_pos), dim=1)
        memory = self.encoder(tokens)
        queries = self.queries.expand(b, -1, -1) + meas
        out = self.decoder(queries, memory)
        steps = self.wp_head(out[:, : cfg.waypoints])
        waypoints = torch.cumsum(steps, dim=1)
        token = out[:, cfg.waypoints]
        state = self.state_head(token)
        if self.red_head is not None:
            state = torch.cat((self.red_head(token), state[:, 1:]), dim=1)
        side = cfg.bev_px // 16
        p16 = memory[:, : self.bev_tokens].transpose(1, 2).reshape(b, -1, side, side)
        p8 = self.mix8(
            F.interpolate(self.up16(p16), scale_factor=2.0, mode="nearest")
            + self.lat8(f8)
        )
        p4 = self.mix4(
            F.interpolate(self.up8(p8), scale_factor=2.0, mode="nearest")
            + self.lat4(f4)
        )
        return PlannerOutput(waypoints, state, self.obj_out(p4))


def decode_objects(
    object_map: torch.Tensor,
    cfg: ModelConfig,
    threshold: float,
    max_objects: int,
) -> list[np.ndarray]:
    """Peaks of the object map as rows of ``OBJECT_COLUMNS`` per batch item.

    A cell is a peak when its objectness is the largest of its 3x3
    neighbourhood and above ``threshold``; position = cell + predicted
    offset, heading from (sin, cos), flipped to the direction of travel
    when the object moves faster than 1 m/s against it.
    """
    heat = torch.sigmoid(object_map[:, 0])
    peaks = heat == F.max_pool2d(heat[:, None], 3, 1, 1)[:, 0]
    keep = peaks & (heat > threshold)
    out: list[np.ndarray] = []
    stride = cfg.object_stride
    res = cfg.bev_m_per_px
    for i in range(object_map.shape[0]):
        rows, cols = torch.nonzero(keep[i], as_tuple=True)
        scores = heat[i, rows, cols]
        if len(scores) > max_objects:
            top = torch.topk(scores, max_objects).indices
            rows, cols, scores = rows[top], cols[top], scores[top]
        m = object_map[i, :, rows, cols]  # (C, K)
        off = torch.sigmoid(m[1:3])
        pix_r = (rows.float() + off[0]) * stride
        pix_c = (cols.float() + off[1]) * stride
        x = (cfg.bev_ego_row_px - pix_r) * res
        y = (cfg.bev_ego_col_px - pix_c) * res
        length = torch.exp(m[3]).clamp(0.2, 20.0)
        width = torch.exp(m[4]).clamp(0.2, 5.0)
        yaw = torch.atan2(m[5], m[6])
        vx, vy = m[7] * VELOCITY_SCALE_MPS, m[8] * VELOCITY_SCALE_MPS
        speed = torch.hypot(vx, vy)
        against = (torch.cos(yaw) * vx + torch.sin(yaw) * vy) < 0
        yaw = torch.where(against & (speed > 1.0), yaw + math.pi, yaw)
        yaw = torch.remainder(yaw + math.pi, 2 * math.pi) - math.pi
        kind = torch.argmax(m[OBJECT_MAP_CHANNELS:], dim=0).float() + 1.0
        rows_out = torch.stack((x, y, yaw, speed, length, width, scores, kind), dim=1)
        out.append(rows_out.detach().cpu().numpy().astype(np.float32))
    return out
