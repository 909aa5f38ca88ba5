"""Build a network by name from its saved :class:`NetworkConfig`."""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn

from models.networks.backbone import BevUNetBackbone
from models.networks.config import NetworkConfig
from models.networks.encoder import TimeAwareEncoder
from models.networks.inputs import NetInput


class ConcordSegNet(nn.Module):
    """Time-aware encoder + backbone; ``forward(inp) -> (N, K)`` logits for every ``X_0`` point."""

    def __init__(self, cfg: NetworkConfig) -> None:
        super().__init__()
        if cfg.backbone.name not in BACKBONES:
            raise ValueError(f"unknown backbone {cfg.backbone.name!r}; known: {sorted(BACKBONES)}")
        self.cfg = cfg
        self.encoder = TimeAwareEncoder(cfg.encoder)
        self.backbone = BACKBONES[cfg.backbone.name](cfg, self.encoder.out_channels)

    def forward(self, inp: NetInput) -> torch.Tensor:
        out: torch.Tensor = self.backbone(inp, self.encoder(inp))
        return out

    def bev(self, inp: NetInput) -> torch.Tensor:
        """(B, C, G, G) BEV feature map of the backbone's U-Net (for other heads, e.g.
        detection); see :meth:`BevUNetBackbone.bev_features` for the cell geometry."""
        assert isinstance(self.backbone, BevUNetBackbone)
        grid: torch.Tensor = self.backbone.bev_features(inp, self.encoder(inp)).grid
        return grid


def _bev_unet(cfg: NetworkConfig, enc_channels: int) -> nn.Module:
    return BevUNetBackbone(cfg.backbone, enc_channels, cfg.num_classes)


def _detector(cfg: NetworkConfig) -> nn.Module:
    # lazy: detection_head imports this package (models.networks), which imports this module
    from models.networks.detection_head import build_detector

    return build_detector(cfg)


BACKBONES: dict[str, Callable[[NetworkConfig, int], nn.Module]] = {"bev_unet": _bev_unet}
NETWORKS: dict[str, Callable[[NetworkConfig], nn.Module]] = {
    "concord_seg": ConcordSegNet,
    "concord_det": _detector,
}


def register_network(name: str, builder: Callable[[NetworkConfig], nn.Module]) -> None:
    """Add a network family under ``name`` (a config's ``name`` field selects it)."""
    NETWORKS[name] = builder


def build_network(cfg: NetworkConfig) -> nn.Module:
    """Instantiate the network ``cfg.name`` (untrained weights; load a state dict after)."""
    try:
        builder = NETWORKS[cfg.name]
    except KeyError:
        raise ValueError(f"unknown network {cfg.name!r}; known: {sorted(NETWORKS)}") from None
    return builder(cfg)


def count_parameters(net: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in net.parameters() if p.requires_grad)
