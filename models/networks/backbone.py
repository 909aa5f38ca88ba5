"""Default backbone (pure PyTorch): point MLP -> bird's-eye-view 2D U-Net -> point head.

Per-point features of ``X_0`` (raw point + its voxel's time-aware feature) are max-scattered
into a BEV grid; beside them (``window_channels`` > 0) the features of every point of the
window (all its frames, moved into the reference frame, with their time offset) are
max-scattered into the same cells, so a teacher's grid holds what its whole window saw. A
small U-Net adds context, and the grid features are gathered back and concatenated with
the point features, so every point of ``X_0`` gets logits.

:meth:`BevUNetBackbone.bev_features` returns the U-Net's output grid (B, C, G, G) for
heads other than the segmentation one (cell ``(iy, ix)`` covers
``[-extent + ix * cell_size, ...)`` in x and likewise in y, reference LiDAR frame).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from models.networks.config import BackboneConfig
from models.networks.encoder import mlp
from models.networks.inputs import NetInput

# Raw point features: x, y, z, intensity, planar range.
POINT_FEATURES = 5
# Window point features: the raw ones plus the time offset t and |t| (frames).
WINDOW_FEATURES = 7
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


@dataclass(frozen=True)
class BevFeatures:
    """The backbone's intermediate tensors: ``grid`` (B, C, G, G) U-Net output (C =
    ``unet.out_channels``, rows y, columns x); ``cells`` (N,) int64 flat cell of every
    reference-scan point (``b * G * G + iy * G + ix``); ``point`` (N, point_channels)
    per-point features."""

    grid: torch.Tensor
    cells: torch.Tensor
    point: torch.Tensor


class BevUNetBackbone(nn.Module):
    """Logits (N, K) for every reference-scan point from its encoder feature."""

    def __init__(self, cfg: BackboneConfig, encoder_channels: int, num_classes: int) -> None:
        super().__init__()
        self.cfg = cfg
        pc, wc = cfg.point_channels, cfg.window_channels
        self.point_mlp = mlp([POINT_FEATURES + encoder_channels, pc, pc])
        self.window_mlp = mlp([WINDOW_FEATURES, wc, wc]) if wc > 0 else None
        self.unet = UNet2d(pc + wc * cfg.window_time_bins, cfg.channels, cfg.norm)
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

    def _window_grid(self, inp: NetInput) -> torch.Tensor:
        """(B * G * G, window_time_bins * window_channels) max-pooled features of the window
        points in each cell (zeros where none), per time bin (past, reference, future) with
        3 bins; points outside the grid (and the sentinel) are left out."""
        assert self.window_mlp is not None
        cfg, g = self.cfg, self.cfg.grid
        xyz = inp.window_xyz
        ij = torch.floor((xyz[:, :2] + cfg.extent) / cfg.cell_size).long()
        inside = (inp.window_batch >= 0) & (ij >= 0).all(dim=1) & (ij < g).all(dim=1)
        xyz, ij, feat = xyz[inside], ij[inside], inp.window_feat[inside]
        cells = (inp.window_batch[inside] * g + ij[:, 1]) * g + ij[:, 0]
        s = xyz / cfg.position_scale
        t = feat[:, :1]
        raw = torch.cat([s, feat[:, 1:2], s[:, :2].norm(dim=1, keepdim=True), t, t.abs()], dim=1)
        f = self.window_mlp(raw)
        bins = cfg.window_time_bins
        if bins == 3:  # sub-cell 0 / 1 / 2: past / reference / future
            cells = cells * 3 + (torch.sign(t[:, 0]) + 1).long()
        out: torch.Tensor = f.new_zeros(inp.batch_size * g * g * bins, f.shape[1])
        out = out.scatter_reduce(0, cells[:, None].expand_as(f), f, "amax", include_self=False)
        return out.view(inp.batch_size * g * g, bins * f.shape[1])

    def bev_features(self, inp: NetInput, enc: torch.Tensor) -> BevFeatures:
        """The U-Net's output grid, every reference point's cell and point feature (see
        :class:`BevFeatures`); ``enc``: (R, C) encoder features of the reference voxels."""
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
        if self.window_mlp is not None:
            bev = torch.cat([bev, self._window_grid(inp)], dim=1)
        grid = bev.view(b, g, g, -1).permute(0, 3, 1, 2).contiguous()
        return BevFeatures(grid=self.unet(grid), cells=cells, point=f)

    def forward(self, inp: NetInput, enc: torch.Tensor) -> torch.Tensor:
        feats = self.bev_features(inp, enc)
        b, g = inp.batch_size, self.cfg.grid
        out = feats.grid.permute(0, 2, 3, 1).reshape(b * g * g, -1)
        logits = self.head[1:](_split_linear(self.head[0], feats.point, out, feats.cells))
        return torch.cat([logits.new_full((logits.shape[0], 1), IGNORE_LOGIT), logits], dim=1)
