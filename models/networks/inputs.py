"""The tensors one forward pass consumes (a batch of windows, concatenated)."""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

import torch


@dataclass(frozen=True)
class NetInput:
    """A batch of ``B`` windows, flattened.

    ``window_xyz``: (M + 1, 3) float32 window points in each reference frame (m), with one
    trailing zero row that the sentinel neighbour index ``M`` points at;
    ``window_feat``: (M + 1, 2) float32 (time offset in frames, intensity);
    ``ref_xyz``: (R, 3) float32 voxel reference points; ``nbr_idx``: (R, S) int64 neighbour
    rows into ``window_xyz`` (``S`` = frames x k, sentinel ``M`` = none);
    ``points``: (N, 4) float32 reference-scan points x, y, z (m), intensity;
    ``point_to_ref``: (N,) int64 row of ``ref_xyz``; ``point_batch``: (N,) int64 sample id;
    ``window_batch``: (M + 1,) int64 sample id of every window point (-1 for the sentinel).
    """

    window_xyz: torch.Tensor
    window_feat: torch.Tensor
    ref_xyz: torch.Tensor
    nbr_idx: torch.Tensor
    points: torch.Tensor
    point_to_ref: torch.Tensor
    point_batch: torch.Tensor
    window_batch: torch.Tensor
    batch_size: int

    def to(self, device: torch.device | str) -> NetInput:
        """Copy every tensor to ``device`` (non-blocking where possible)."""
        moved: dict[str, Any] = {
            f.name: (v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v)
            for f in fields(self)
            for v in [getattr(self, f.name)]
        }
        return NetInput(**moved)
