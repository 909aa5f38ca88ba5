"""The time-aware encoder: ``h(x_0) = max_{x_t in N(x_0)} phi(x_t - x_0, t, intensity)``."""

from __future__ import annotations

import itertools

import torch
from torch import nn

from models.networks.config import EncoderConfig
from models.networks.inputs import NetInput

# Neighbour features: dx, dy, dz, distance (m), t, |t| (frames), intensity.
NEIGHBOR_FEATURES = 7
# Inference chunk of reference points, so memory stays bounded at 120k-point scans.
_EVAL_CHUNK = 16384


def mlp(widths: list[int], last_relu: bool = True) -> nn.Sequential:
    """Point-wise MLP ``Linear -> ReLU`` per consecutive pair of ``widths``."""
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(itertools.pairwise(widths)):
        layers.append(nn.Linear(a, b))
        if last_relu or i < len(widths) - 2:
            layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


class TimeAwareEncoder(nn.Module):
    """Shared MLP over relative position and time, max-pooled over the hourglass neighbourhood."""

    def __init__(self, cfg: EncoderConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.phi = mlp([NEIGHBOR_FEATURES, *cfg.channels])
        self.out_channels = cfg.channels[-1]

    def _pool(self, inp: NetInput, rows: slice) -> torch.Tensor:
        idx = inp.nbr_idx[rows]  # (r, S); padding repeats a real neighbour (see dataset)
        rel = inp.window_xyz[idx] - inp.ref_xyz[rows, None, :]  # (r, S, 3)
        tf = inp.window_feat[idx]  # (r, S, 2)
        feat = torch.cat(
            [rel, rel.norm(dim=-1, keepdim=True), tf[..., :1], tf[..., :1].abs(), tf[..., 1:]],
            dim=-1,
        )
        r, n, c = feat.shape
        # 2-D matmuls (a 3-D Linear backward copies), and max (not amax): cheap backward.
        h: torch.Tensor = self.phi(feat.reshape(r * n, c))
        return h.view(r, n, -1).max(dim=1).values

    def forward(self, inp: NetInput) -> torch.Tensor:
        """Returns (R, C) float features, one per reference point."""
        r = inp.ref_xyz.shape[0]
        if self.training or r <= _EVAL_CHUNK:
            return self._pool(inp, slice(0, r))
        parts = [
            self._pool(inp, slice(s, min(r, s + _EVAL_CHUNK))) for s in range(0, r, _EVAL_CHUNK)
        ]
        return torch.cat(parts, dim=0)
