"""Detection loss: CenterNet's penalty-reduced focal loss on the heatmap plus L1 on the box
regression at the centre cells, both weighted by each box's confidence ``c``.

- heatmap: at a peak (target 1) ``-c (1 - p)^2 log p``; elsewhere
  ``-(1 - y)^4 p^2 log(1 - p)`` masked by the don't-care map; summed, divided by the number
  of peaks (at least 1);
- regression: ``sum_boxes c * |pred - target|_1 / sum_boxes c`` over the 8 channels;
- total = heatmap + ``reg_weight`` x regression (CenterPoint uses 0.25).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from models.detection_targets import Targets

EPS = 1e-4


def stack_targets(
    targets: Sequence[Targets], device: torch.device | str = "cpu"
) -> dict[str, torch.Tensor]:
    """Batch the targets of ``B`` scans: dense maps stacked, boxes concatenated with their
    sample id (``batch``) so the regression can be gathered in one go."""

    def t(a: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(a)).to(device)

    return {
        "heatmap": t(np.stack([x.heatmap for x in targets])),
        "care": t(np.stack([x.care for x in targets]))[:, None],
        "peak_weight": t(np.stack([x.peak_weight for x in targets])),
        "index": t(np.concatenate([x.index for x in targets])),
        "batch": t(
            np.concatenate([np.full(len(x.index), b, np.int64) for b, x in enumerate(targets)])
        ),
        "reg": t(np.concatenate([x.reg for x in targets])),
        "weight": t(np.concatenate([x.weight for x in targets])),
        "label": t(np.concatenate([x.label for x in targets])),
    }


def detection_loss(
    out: dict[str, torch.Tensor], target: dict[str, torch.Tensor], reg_weight: float = 0.25
) -> tuple[torch.Tensor, dict[str, float]]:
    """``out``: the head's ``heatmap`` (B, K, G, G) logits and ``reg`` (B, 8, G, G);
    ``target``: :func:`stack_targets`. Returns the total and its parts as floats."""
    logits = out["heatmap"].float()
    y = target["heatmap"]
    p = torch.sigmoid(logits).clamp(EPS, 1 - EPS)
    peak = y >= 1.0
    log_p = nn_logsigmoid(logits)
    log_1p = nn_logsigmoid(-logits)
    pos = -(target["peak_weight"] * (1 - p) ** 2 * log_p)[peak].sum()
    neg = -((1 - y) ** 4 * p**2 * log_1p * target["care"])[~peak].sum()
    heat = (pos + neg) / peak.sum().clamp(min=1)
    reg_out = out["reg"].float()
    B, C, G, _ = reg_out.shape
    flat = reg_out.permute(0, 2, 3, 1).reshape(B * G * G, C)
    pred = flat[target["batch"] * G * G + target["index"]]
    w = target["weight"]
    l1 = (pred - target["reg"]).abs().sum(dim=1)
    reg = (w * l1).sum() / w.sum().clamp(min=EPS)
    total = heat + reg_weight * reg
    return total, {"heatmap": float(heat.detach()), "reg": float(reg.detach())}


def nn_logsigmoid(x: torch.Tensor) -> torch.Tensor:
    """``log(sigmoid(x))`` computed stably, clamped like ``p`` to [log EPS, log(1 - EPS)]."""
    return torch.nn.functional.logsigmoid(x).clamp(
        min=float(np.log(EPS)), max=float(np.log1p(-EPS))
    )
