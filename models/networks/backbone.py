"""Default backbone (pure PyTorch): point MLP -> bird's-eye-view 2D U-Net -> point head.

Per-point features of ``X_0`` (raw point + its voxel's time-aware feature) are max-scattered
into a BEV grid, a small U-Net adds context, and the grid features are gathered back and
concatenated with the point features, so every point of ``X_0`` gets logits.
"""

from __future__ import annotations

import torch
from torch import nn

from models.networks.config import BackboneConfig
from models.networks.encoder import mlp
from models.networks.inputs import NetInput

# Raw point features: x, y, z, intensity, planar range.
POINT_FEATURES = 5
# Logit given to the ignore class 0 so it is never predicted (finite: safe in bf16 softmax).
IGNORE_LOGIT = -1.0e4


def _norm(kind: str, c: int) -> nn.Module:
    # GroupNorm has no running statistics: identical in train and eval even after the few
    # hundred steps of a short run (BatchNorm's running means lag behind there).
    if kind == "group":
        return nn.GroupNorm(min(8, c), c)
    if kind == "batch":
        return nn.BatchNorm2d(c)
    return nn.Identity()


def _block(cin: int, cout: int, norm: str, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=norm == "none"),
        _norm(norm, cout),
        nn.ReLU(inplace=True),
        nn.Conv2d(cout, cout, 3, padding=1, bias=norm == "none"),
        _norm(norm, cout),
        nn.ReLU(inplace=True),
    )


def _split_linear(
    lin: nn.Module, dense: torch.Tensor, coarse: torch.Tensor, index: torch.Tensor
) -> torch.Tensor:
    """``lin(cat([dense, coarse[index]], 1))`` without building the (N, C) concatenation:
    the ``coarse`` part is multiplied once per voxel / BEV cell, then gathered (same
    weights and result; 2-3x less work on 120k-point scans)."""
    assert isinstance(lin, nn.Linear)
    c = dense.shape[1]
    w = lin.weight
    return torch.addmm(lin.bias, dense, w[:, :c].t()) + (coarse @ w[:, c:].t())[index]


class UNet2d(nn.Module):
    """U-Net with ``len(channels)`` levels (stride 2 between levels, nearest upsampling)."""

    def __init__(self, cin: int, channels: tuple[int, ...], norm: str = "group") -> None:
        super().__init__()
        self.down = nn.ModuleList()
        prev = cin
        for i, c in enumerate(channels):
            self.down.append(_block(prev, c, norm, stride=1 if i == 0 else 2))
            prev = c
        self.up = nn.ModuleList(
            _block(channels[i + 1] + channels[i], channels[i], norm)
            for i in reversed(range(len(channels) - 1))
        )
        self.out_channels = channels[0]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skips = []
        for block in self.down:
            x = block(x)
            skips.append(x)
        for block, skip in zip(self.up, reversed(skips[:-1]), strict=True):
            x = nn.functional.interpolate(x, size=skip.shape[-2:], mode="nearest")
            x = block(torch.cat([x, skip], dim=1))
        return x


class BevUNetBackbone(nn.Module):
    """Logits (N, K) for every reference-scan point from its encoder feature."""

    def __init__(self, cfg: BackboneConfig, encoder_channels: int, num_classes: int) -> None:
        super().__init__()
        self.cfg = cfg
        pc = cfg.point_channels
        self.point_mlp = mlp([POINT_FEATURES + encoder_channels, pc, pc])
        self.unet = UNet2d(pc, cfg.channels, cfg.norm)
        self.head = mlp(
            [pc + self.unet.out_channels, cfg.head_channels, num_classes - 1], last_relu=False
        )

    def bev_cells(self, inp: NetInput) -> torch.Tensor:
        """(N,) int64 flat cell ``b * G * G + iy * G + ix``; outside points clamp to the border."""
        g = self.cfg.grid
        ij = (
            torch.floor((inp.points[:, :2] + self.cfg.extent) / self.cfg.cell_size)
            .long()
            .clamp_(0, g - 1)
        )
        return (inp.point_batch * g + ij[:, 1]) * g + ij[:, 0]

    def forward(self, inp: NetInput, enc: torch.Tensor) -> torch.Tensor:
        pts = inp.points
        # Metres -> tens of metres, so the MLP's inputs are O(1) like the intensity.
        xyz = pts[:, :3] / self.cfg.position_scale
        raw = torch.cat([xyz, pts[:, 3:4], xyz[:, :2].norm(dim=1, keepdim=True)], dim=1)
        f = self.point_mlp[1:](_split_linear(self.point_mlp[0], raw, enc, inp.point_to_ref))
        g, b = self.cfg.grid, inp.batch_size
        cells = self.bev_cells(inp)
        bev = f.new_zeros(b * g * g, f.shape[1])
        bev = bev.scatter_reduce(
            0, cells[:, None].expand_as(f), f, reduce="amax", include_self=False
        )
        grid = bev.view(b, g, g, -1).permute(0, 3, 1, 2).contiguous()
        out = self.unet(grid).permute(0, 2, 3, 1).reshape(b * g * g, -1)
        logits = self.head[1:](_split_linear(self.head[0], f, out, cells))
        return torch.cat([logits.new_full((logits.shape[0], 1), IGNORE_LOGIT), logits], dim=1)
