"""Pydantic configs of the segmentation network; saved verbatim inside every checkpoint.

The temporal window (``past``, ``future``) is part of the config: the same family is a
teacher ``T_{-n:n}`` (past = future = n), a past-only teacher ``T_{-n:0}`` or a student
``S_{-m:0}`` by its window alone.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator


class EncoderConfig(BaseModel):
    """Time-aware encoder: voxel reference points, hourglass neighbourhoods, MLP + max-pool."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    voxel_size: float = Field(0.6, gt=0, description="Reference-point voxel grid (m).")
    radius0: float = Field(
        0.9, gt=0, description="Neighbour radius r(0) for the reference frame (m)."
    )
    radius_growth: float = Field(
        0.5,
        ge=0,
        description="r(|t|) = radius0 * (1 + radius_growth * |t|): motion grows with the gap.",
    )
    scan_period: float | None = Field(
        0.1,
        gt=0,
        description="Seconds per scan that radius_growth is calibrated for (0.1: 10 Hz). "
        "The gap |t| is then measured in these units from the sequence's times.txt, so a "
        "dataset recorded at another rate, or with dropped scans, keeps the radius matched "
        "to how far things move; without times.txt, or None, |t| counts frames.",
    )
    k: int = Field(8, ge=1, le=64, description="Neighbours kept per frame (nearest first).")
    channels: tuple[int, ...] = Field(
        (32, 48), min_length=1, description="Widths of the shared MLP phi."
    )

    def radius(self, dt: int, seconds: float | None = None) -> float:
        """Radius (m) for a frame at offset ``dt`` (frames) from the reference.

        ``seconds``: that frame's time minus the reference's (s), when the sequence has
        times; with ``scan_period`` set the gap is ``|seconds| / scan_period`` scans."""
        if seconds is None or self.scan_period is None:
            gap = float(abs(dt))
        else:  # rounded, so that 0.3 s at 0.1 s per scan is exactly the 3 frames it was
            gap = round(abs(seconds) / self.scan_period, 6)
        return self.radius0 * (1.0 + self.radius_growth * gap)


class BackboneConfig(BaseModel):
    """Default backbone: point MLP + bird's-eye-view 2D U-Net, gathered back to every point."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str = Field("bev_unet", description="Backbone registry key.")
    cell_size: float = Field(1.25, gt=0, description="BEV cell edge (m).")
    extent: float = Field(
        40.0, gt=0, description="BEV grid covers [-extent, extent)^2 around the sensor (m)."
    )
    point_channels: int = Field(32, ge=4, description="Width of the per-point MLP.")
    channels: tuple[int, ...] = Field(
        (24, 32, 48), min_length=1, description="U-Net widths per level."
    )
    head_channels: int = Field(32, ge=4, description="Hidden width of the point head.")
    window_channels: int = Field(
        16,
        ge=0,
        description="Width of the window-point MLP whose features of every window point "
        "(moved into the reference frame, time offset as a feature) are max-pooled into the "
        "BEV grid beside the reference scan's; 0: the grid sees the reference scan only.",
    )
    window_time_bins: Literal[1, 3] = Field(
        1,
        description="1: one max-pool over the whole window; 3: the past, reference and "
        "future frames pooled apart (window_channels each), so that where a moving object "
        "was and will be is not merged with where it is now.",
    )
    norm: Literal["group", "batch", "none"] = Field("group", description="U-Net normalisation.")
    position_scale: float = Field(10.0, gt=0, description="Point xyz are divided by this (m).")

    @property
    def grid(self) -> int:
        """Cells per BEV side, rounded up to a multiple of the U-Net's total stride."""
        stride = 2 ** (len(self.channels) - 1)
        n = round(2 * self.extent / self.cell_size)
        return int(-(-n // stride) * stride)


class NetworkConfig(BaseModel):
    """Everything needed to rebuild a network: registry name, classes, window, parts."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str = Field("concord_seg", description="Network registry key.")
    num_classes: int = Field(
        20, ge=2, description="K logits; training id 0 (ignore) is never predicted."
    )
    past: int = Field(0, ge=0, le=16, description="Past frames in the window.")
    future: int = Field(
        0, ge=0, le=16, description="Future frames in the window (0 for online students)."
    )
    encoder: EncoderConfig = Field(default_factory=EncoderConfig)
    backbone: BackboneConfig = Field(default_factory=BackboneConfig)

    @model_validator(mode="after")
    def _check(self) -> NetworkConfig:
        if self.num_classes < 2:
            raise ValueError("num_classes must be >= 2 (id 0 is the ignore class)")
        return self

    @property
    def offsets(self) -> list[int]:
        """Frame offsets of the window, ``-past .. future`` (one neighbour slot each)."""
        return list(range(-self.past, self.future + 1))

    @property
    def window_name(self) -> str:
        """E.g. ``-3:3`` for a teacher, ``-1:0`` for a student."""
        return f"-{self.past}:{self.future}"


def saved_network_doc(doc: dict[str, Any]) -> dict[str, Any]:
    """A network config as saved in a checkpoint, brought to the current fields.

    ``doc``: the saved ``NetworkConfig`` as a dict. Networks saved before
    ``EncoderConfig.scan_period`` existed measured the radius gap in frames; they get
    ``scan_period=None`` so that they see the neighbourhoods they were trained on. Networks
    saved before ``BackboneConfig.window_channels`` had no window branch: they get 0."""
    encoder = dict(doc.get("encoder") or {})
    encoder.setdefault("scan_period", None)
    backbone = dict(doc.get("backbone") or {})
    backbone.setdefault("window_channels", 0)
    return {**doc, "encoder": encoder, "backbone": backbone}
