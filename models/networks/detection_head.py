"""CenterPoint-style detector on the segmentation family's encoder and BEV backbone.

``ConcordDetNet`` = :class:`TimeAwareEncoder` + :class:`BevUNetBackbone` (the same window
config: a teacher sees ``-past..future``, a student ``-past..0``) + :class:`CenterHead` on
the U-Net's bird's-eye-view feature map ``(B, C0, G, G)``.

The network reads that map through :meth:`BevUNetBackbone.bev_features`, the path the
backbone's own forward takes, and stops there: the backbone's per-point segmentation head
(one small MLP per point, no gradient from the detection loss) is never run. Its weights stay
in the module, so a detector's state dict is the same as before.

``num_classes`` of the config counts the ignore id, as for segmentation: the head has
``num_classes - 1`` heatmap channels, class ``k`` of the heatmap = training id ``k + 1``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import torch
from torch import nn

from models.detection_targets import REG_CHANNELS
from models.networks.backbone import BevUNetBackbone
from models.networks.config import BackboneConfig, NetworkConfig
from models.networks.encoder import TimeAwareEncoder
from models.networks.inputs import NetInput

# Heatmap bias so that sigmoid = 0.1 at the start (CenterNet): the focal loss starts stable.
HEAT_BIAS = -math.log((1 - 0.1) / 0.1)


class CenterHead(nn.Module):
    """BEV map (B, C, G, G) -> ``heatmap`` (B, K, G, G) logits and ``reg`` (B, 8, G, G):
    sub-cell offset dx, dy (cells), z (m), log l, w, h (log m), sin and cos of yaw."""

    def __init__(self, cin: int, num_classes: int, hidden: int = 32) -> None:
        super().__init__()

        def branch(cout: int) -> nn.Sequential:
            return nn.Sequential(
                nn.Conv2d(cin, hidden, 3, padding=1), nn.ReLU(inplace=True),
                nn.Conv2d(hidden, cout, 1),
            )  # fmt: skip

        self.heatmap = branch(num_classes)
        self.reg = branch(REG_CHANNELS)
        last = self.heatmap[-1]
        assert isinstance(last, nn.Conv2d) and last.bias is not None
        nn.init.constant_(last.bias, HEAT_BIAS)

    def forward(self, bev: torch.Tensor) -> dict[str, torch.Tensor]:
        return {"heatmap": self.heatmap(bev), "reg": self.reg(bev)}


class ConcordDetNet(nn.Module):
    """Time-aware encoder + BEV U-Net + centre head; ``forward(inp)`` -> head outputs."""

    def __init__(self, cfg: NetworkConfig) -> None:
        super().__init__()
        if cfg.backbone.name != "bev_unet":
            raise ValueError(f"the detector needs the bev_unet backbone, got {cfg.backbone.name!r}")
        self.cfg = cfg
        self.encoder = TimeAwareEncoder(cfg.encoder)
        self.backbone = BevUNetBackbone(cfg.backbone, self.encoder.out_channels, cfg.num_classes)
        self.head = CenterHead(self.backbone.unet.out_channels, cfg.num_classes - 1)

    def bev(self, inp: NetInput) -> torch.Tensor:
        """The U-Net's output ``(B, C0, G, G)`` for the batch (rows iy, columns ix)."""
        grid: torch.Tensor = self.backbone.bev_features(inp, self.encoder(inp)).grid
        return grid

    def forward(self, inp: NetInput) -> dict[str, torch.Tensor]:
        out: dict[str, torch.Tensor] = self.head(self.bev(inp))
        return out


@dataclass(frozen=True)
class Detections:
    """``D`` boxes of one scan, LiDAR frame: ``center`` (D, 3) m, ``size`` (D, 3) l, w, h m,
    ``yaw`` (D,) rad, ``score`` (D,) float32, ``label`` (D,) int64 heatmap class,
    ``probs`` (D, K) float32 every class's heatmap value at the box's cell."""

    center: npt.NDArray[np.float64]
    size: npt.NDArray[np.float64]
    yaw: npt.NDArray[np.float64]
    score: npt.NDArray[np.float32]
    label: npt.NDArray[np.int64]
    probs: npt.NDArray[np.float32]

    def __len__(self) -> int:
        return int(self.label.shape[0])


# The heatmap score below which a peak is no detection: low enough to keep a teacher's
# uncertain boxes for the concordance to weigh, high enough to skip the flat background.
DECODE_SCORE = 0.1


@torch.no_grad()
def decode(
    out: dict[str, torch.Tensor],
    cfg: BackboneConfig,
    max_boxes: int = 100,
    score_threshold: float = DECODE_SCORE,
) -> list[Detections]:
    """Peaks of the heatmap (3x3 local maxima, best ``max_boxes`` per scan above
    ``score_threshold``) -> boxes, one :class:`Detections` per scan of the batch."""
    heat = torch.sigmoid(out["heatmap"].float())
    reg = out["reg"].float()
    B, K, G, _ = heat.shape
    peaks = heat * (heat == nn.functional.max_pool2d(heat, 3, stride=1, padding=1))
    scores, flat = peaks.reshape(B, -1).topk(min(max_boxes, K * G * G), dim=1)
    result = []
    for b in range(B):  # loop over the scans of a batch
        ok = scores[b] >= score_threshold
        f = flat[b][ok]
        label, cell = f // (G * G), f % (G * G)
        iy, ix = cell // G, cell % G
        r = reg[b, :, iy, ix].T  # (D, 8)
        x = (ix.float() + r[:, 0]) * cfg.cell_size - cfg.extent
        y = (iy.float() + r[:, 1]) * cfg.cell_size - cfg.extent
        size = torch.exp(r[:, 3:6].clamp(-5.0, 5.0))
        yaw = torch.atan2(r[:, 6], r[:, 7])
        result.append(
            Detections(
                center=torch.stack([x, y, r[:, 2]], 1).double().cpu().numpy(),
                size=size.double().cpu().numpy(),
                yaw=yaw.double().cpu().numpy(),
                score=scores[b][ok].cpu().numpy().astype(np.float32),
                label=label.cpu().numpy().astype(np.int64),
                probs=heat[b][:, iy, ix].T.cpu().numpy().astype(np.float32),
            )
        )
    return result


def build_detector(cfg: NetworkConfig) -> nn.Module:
    """Registry builder for ``concord_det``."""
    return ConcordDetNet(cfg)


def rotated_nms(dets: Detections, iou_threshold: float = 0.2) -> Detections:
    """Greedy rotated-BEV NMS, class-agnostic: strongest first, drop every box whose BEV IoU
    with a kept one is above ``iou_threshold``. It is box concordance's clustering with a
    single teacher (same order, same IoU), whose cluster seeds are exactly the kept boxes."""
    from models.box_concordance import Boxes, box_concordance

    if not len(dets):
        return dets
    # strength = max over classes of probs; the decoded score is that class's peak
    probs = dets.probs.copy()
    probs[np.arange(len(dets)), dets.label] = dets.score
    one = Boxes(dets.center, dets.size, dets.yaw, probs)
    keep = box_concordance([one], lam=0.0, iou_threshold=iou_threshold).source
    return Detections(
        dets.center[keep], dets.size[keep], dets.yaw[keep], dets.score[keep],
        dets.label[keep], dets.probs[keep],
    )  # fmt: skip
