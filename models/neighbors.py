"""Spatio-temporal neighbour gathering for the time-aware encoder (NumPy + SciPy, vectorised).

Reference points are voxel-grid centroids of the reference scan ``X_0`` (cheap on CPU,
unlike farthest-point sampling). For every reference point and every frame offset ``t`` of
the window we keep the ``k`` nearest points of frame ``t`` within ``r(|t|)``; missing
neighbours are padded with a sentinel index. The only Python loop is over frames.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

F32 = npt.NDArray[np.float32]
I64 = npt.NDArray[np.int64]


def voxel_subsample(xyz: npt.NDArray[np.floating], voxel: float) -> tuple[F32, I64]:
    """Voxel-grid subsampling.

    ``xyz``: (N, 3) float, metres; ``voxel``: cell edge (m).
    Returns ``ref_xyz`` (R, 3) float32 = centroid of each occupied voxel, and
    ``point_to_ref`` (N,) int64 = the voxel (row of ``ref_xyz``) of every point.
    Voxel order is deterministic (sorted by voxel key).
    """
    pts = np.asarray(xyz, dtype=np.float64)
    if len(pts) == 0:
        return np.zeros((0, 3), np.float32), np.zeros(0, np.int64)
    cells = np.floor(pts / voxel).astype(np.int64)
    cells -= cells.min(axis=0)
    dims = cells.max(axis=0) + 1
    key = (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]
    _, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1).astype(np.int64)
    sums = np.stack(
        [np.bincount(inverse, weights=pts[:, d], minlength=len(counts)) for d in range(3)], 1
    )
    return (sums / counts[:, None]).astype(np.float32), inverse


def gather_neighbors(
    ref_xyz: F32,
    points: npt.NDArray[np.floating],
    t: npt.NDArray[np.integer],
    offsets: Sequence[int],
    radii: Sequence[float],
    k: int,
    workers: int = 1,
) -> I64:
    """Capped radius search per frame.

    ``ref_xyz``: (R, 3) reference points (m); ``points``: (M, >=3) window points in the
    reference frame (m); ``t``: (M,) frame offset of each point; ``offsets``/``radii``: one
    radius (m) per window offset. Returns (R, len(offsets), k) int64 indices into
    ``points``, nearest first, padded with the sentinel ``M`` (no neighbour).
    """
    if len(offsets) != len(radii):
        raise ValueError("offsets and radii must have the same length")
    m = len(points)
    out = np.full((len(ref_xyz), len(offsets), k), m, dtype=np.int64)
    if len(ref_xyz) == 0:
        return out
    xyz = np.asarray(points[:, :3], dtype=np.float32)
    for slot, (dt, r) in enumerate(zip(offsets, radii, strict=True)):
        rows = np.flatnonzero(t == dt)
        if len(rows) == 0:
            continue  # frame clipped at a sequence end: the slot stays empty
        # Unbalanced, non-compact trees build ~2.5x faster; queries stay as fast (measured).
        tree = cKDTree(xyz[rows], balanced_tree=False, compact_nodes=False)
        _, j = tree.query(ref_xyz, k=k, distance_upper_bound=r, workers=workers)
        j = np.asarray(j, dtype=np.int64).reshape(len(ref_xyz), k)
        found = j < len(rows)
        out[:, slot, :] = np.where(found, rows[np.minimum(j, len(rows) - 1)], m)
    return out
