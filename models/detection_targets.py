"""CenterPoint-style training targets on the backbone's bird's-eye-view grid (NumPy).

The grid is the backbone's: cell ``(iy, ix)`` covers ``x in [-extent + ix * cell, ...)``,
``y`` likewise, ``G = BackboneConfig.grid`` cells per side. For one reference scan:

- **which boxes**: the boxes of the reference frame only, given in its LiDAR frame, whose
  centre lies on the grid and that hold at least one point of the reference scan (a box
  no point of ``X_0`` falls into cannot be seen by the network; leaving it out keeps the
  target from asking for boxes the scan does not support);
- **heatmap** ``(K, G, G)``: per class a Gaussian around each box's centre cell, peak 1,
  radius CenterNet's ``gaussian_radius`` of the footprint in cells (minimum overlap 0.1),
  at least ``min_radius``; overlapping Gaussians take the maximum;
- **regression** per box at its centre cell: sub-cell offset (2, in cells), z (m),
  log length, width, height (log m), sin and cos of yaw. One box per cell: where two
  centres share a cell the heavier (then the first) is kept;
- **weights**: each box has a confidence ``c`` (1 = a human box, else the pseudo-label's);
  its heatmap peak and regression are weighted by it;
- **don't care** ``(G, G)``: cells whose centre lies in the footprint (grown by half a
  cell) of a box the concordance did not keep (``c < theta``), or that hold such a box's
  centre; their heatmap loss is masked, except at the peaks of kept boxes. Every other cell
  has care ``background`` (1 for human boxes; less in a pseudo-labeled frame, where an
  object no teacher found is background in the target, so that its negative loss weighs
  less).

Class ids are ``0 .. K-1`` here (the network's classes without the ignore id).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from models.errors import DataError
from models.networks.config import BackboneConfig

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]

REG_CHANNELS = 8  # dx, dy (cells), z (m), log l, log w, log h, sin yaw, cos yaw
MIN_RADIUS = 1
MIN_OVERLAP = 0.1


@dataclass(frozen=True)
class BoxSet:
    """``M`` boxes in one scan's LiDAR frame: ``center`` (M, 3) m, ``size`` (M, 3) length,
    width, height m, ``yaw`` (M,) rad, ``label`` (M,) int64 class id in ``[0, K)``,
    ``weight`` (M,) float32 confidence ``c`` (1 = human)."""

    center: F64
    size: F64
    yaw: F64
    label: I64
    weight: F32

    @classmethod
    def empty(cls) -> BoxSet:
        z = np.zeros((0, 3))
        return cls(z, z.copy(), np.zeros(0), np.zeros(0, np.int64), np.zeros(0, np.float32))

    def __len__(self) -> int:
        return int(self.label.shape[0])

    def take(self, idx: npt.NDArray[np.integer] | npt.NDArray[np.bool_]) -> BoxSet:
        return BoxSet(
            self.center[idx], self.size[idx], self.yaw[idx], self.label[idx], self.weight[idx]
        )


@dataclass(frozen=True)
class Targets:
    """One scan's targets: ``heatmap`` (K, G, G) float32, ``care`` (G, G) float32 (0 = don't
    care), ``peak_weight`` (K, G, G) float32 (``c`` at each kept peak, else 0), ``index``
    (M,) int64 flat cell ``iy * G + ix``, ``reg`` (M, 8) float32, ``weight`` (M,) float32,
    ``label`` (M,) int64."""

    heatmap: F32
    care: F32
    peak_weight: F32
    index: I64
    reg: F32
    weight: F32
    label: I64


def points_in_boxes(points: F32 | F64, boxes: BoxSet) -> I64:
    """Number of ``points`` (N, >=3) inside each box -> ``(M,)`` int64.

    A loop over the boxes (tens), each vectorised over the points (memory stays O(N))."""
    xyz = np.asarray(points[:, :3], dtype=np.float64)
    counts = np.zeros(len(boxes), dtype=np.int64)
    for m in range(len(boxes)):
        d = xyz - boxes.center[m]
        c, s = np.cos(boxes.yaw[m]), np.sin(boxes.yaw[m])
        half = boxes.size[m] / 2
        inside = (np.abs(c * d[:, 0] + s * d[:, 1]) <= half[0]) & (np.abs(d[:, 2]) <= half[2])
        inside &= np.abs(-s * d[:, 0] + c * d[:, 1]) <= half[1]
        counts[m] = int(inside.sum())
    return counts


def gaussian_radius(length: F64, width: F64, min_overlap: float = MIN_OVERLAP) -> F64:
    """CenterNet's radius (cells) within which a shifted box keeps IoU >= ``min_overlap``
    with the true one (``length``, ``width`` in cells); the smallest of its three cases."""
    h, w = length, width
    b1 = h + w
    c1 = w * h * (1 - min_overlap) / (1 + min_overlap)
    r1 = (b1 + np.sqrt(b1**2 - 4 * c1)) / 2
    b2 = 2 * (h + w)
    c2 = (1 - min_overlap) * w * h
    r2 = (b2 + np.sqrt(b2**2 - 16 * c2)) / 2
    a3 = 4 * min_overlap
    b3 = -2 * min_overlap * (h + w)
    c3 = (min_overlap - 1) * w * h
    r3 = (b3 + np.sqrt(b3**2 - 4 * a3 * c3)) / 2
    return np.asarray(np.minimum(np.minimum(r1, r2), r3), dtype=np.float64)


def _cells(xy: F64, cfg: BackboneConfig) -> tuple[I64, I64, F64]:
    """Cell (ix, iy) of each xy and the position within the grid in cells (float)."""
    pos = (xy + cfg.extent) / cfg.cell_size
    ij = np.floor(pos).astype(np.int64)
    return ij[:, 0], ij[:, 1], pos


def box_targets(
    boxes: BoxSet,
    points: F32,
    cfg: BackboneConfig,
    num_classes: int,
    dont_care: BoxSet | None = None,
    min_radius: int = MIN_RADIUS,
    background: float = 1.0,
) -> Targets:
    """Targets of one reference scan (module docstring). ``points``: (N, >=3) of ``X_0``;
    ``num_classes``: K heatmap channels; ``dont_care``: the clusters not kept, or None;
    ``background``: the care of every cell outside them, in [0, 1]."""
    if not 0.0 <= background <= 1.0:
        raise DataError("background", f"must lie in [0, 1], got {background}")
    G = cfg.grid
    if len(boxes) and (boxes.label.min() < 0 or boxes.label.max() >= num_classes):
        raise DataError("boxes.label", f"class ids must lie in [0, {num_classes - 1}]")
    ix, iy, pos = _cells(boxes.center[:, :2], cfg)
    on_grid = (ix >= 0) & (ix < G) & (iy >= 0) & (iy < G)
    seen = points_in_boxes(points, boxes) > 0
    b = boxes.take(on_grid & seen)
    ix, iy, pos = ix[on_grid & seen], iy[on_grid & seen], pos[on_grid & seen]
    # one box per cell: the heaviest, then the first
    flat = iy * G + ix
    order = np.lexsort((np.arange(len(b)), -b.weight))
    _, first = np.unique(flat[order], return_index=True)
    keep = np.sort(order[first])
    b, ix, iy, pos, flat = b.take(keep), ix[keep], iy[keep], pos[keep], flat[keep]

    heat = np.zeros((num_classes, G, G), dtype=np.float32)
    peak_w = np.zeros((num_classes, G, G), dtype=np.float32)
    if len(b):
        cells_l, cells_w = b.size[:, 0] / cfg.cell_size, b.size[:, 1] / cfg.cell_size
        radius = np.maximum(gaussian_radius(cells_l, cells_w).astype(np.int64), min_radius)
        R = int(radius.max())
        dy, dx = np.mgrid[-R : R + 1, -R : R + 1]
        sigma = (2 * radius + 1) / 6.0
        g = np.exp(-(dx[None] ** 2 + dy[None] ** 2) / (2 * sigma[:, None, None] ** 2))
        inside = (np.abs(dx[None]) <= radius[:, None, None]) & (
            np.abs(dy[None]) <= radius[:, None, None]
        )
        yy, xx = iy[:, None, None] + dy[None], ix[:, None, None] + dx[None]
        ok = inside & (yy >= 0) & (yy < G) & (xx >= 0) & (xx < G)
        m = np.broadcast_to(np.arange(len(b))[:, None, None], ok.shape)
        np.maximum.at(heat, (b.label[m[ok]], yy[ok], xx[ok]), g[ok].astype(np.float32))
        heat[b.label, iy, ix] = 1.0
        peak_w[b.label, iy, ix] = b.weight

    care = np.full((G, G), background, dtype=np.float32)
    if dont_care is not None and len(dont_care):
        care[_footprint_cells(dont_care, cfg)] = 0.0
        care[iy, ix] = background  # a kept box's peak is never don't care
    reg = np.zeros((len(b), REG_CHANNELS), dtype=np.float32)
    if len(b):
        reg[:, 0] = pos[:, 0] - ix
        reg[:, 1] = pos[:, 1] - iy
        reg[:, 2] = b.center[:, 2]
        reg[:, 3:6] = np.log(b.size)
        reg[:, 6] = np.sin(b.yaw)
        reg[:, 7] = np.cos(b.yaw)
    return Targets(heat, care, peak_w, flat.astype(np.int64), reg, b.weight, b.label)


def _footprint_cells(boxes: BoxSet, cfg: BackboneConfig) -> tuple[I64, I64]:
    """(iy, ix) of the cells whose centre is in a box footprint grown by half a cell, plus
    the cells of the centres (a small box may cover no cell centre)."""
    G, s = cfg.grid, cfg.cell_size
    centres = (np.arange(G) + 0.5) * s - cfg.extent
    cy, cx = np.meshgrid(centres, centres, indexing="ij")
    d = np.stack([cx.reshape(-1), cy.reshape(-1)], axis=1)[None] - boxes.center[:, None, :2]
    c, sn = np.cos(boxes.yaw)[:, None], np.sin(boxes.yaw)[:, None]
    u = c * d[..., 0] + sn * d[..., 1]
    v = -sn * d[..., 0] + c * d[..., 1]
    hit = (np.abs(u) <= boxes.size[:, None, 0] / 2 + s / 2) & (
        np.abs(v) <= boxes.size[:, None, 1] / 2 + s / 2
    )
    cells = np.flatnonzero(hit.any(axis=0))
    ix, iy, _ = _cells(boxes.center[:, :2], cfg)
    on = (ix >= 0) & (ix < G) & (iy >= 0) & (iy < G)
    flat = np.unique(np.concatenate([cells, iy[on] * G + ix[on]]))
    return flat // G, flat % G
