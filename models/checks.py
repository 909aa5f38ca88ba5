"""Array-level checks shared by readers, writers and validation.

Each check raises the one :mod:`models.errors` type for its problem, naming the file the
array came from (or will be written to) and the reason.
"""

from __future__ import annotations

from collections.abc import Sequence as SequenceOf
from pathlib import Path

import numpy as np
import numpy.typing as npt

from models.errors import (
    LabelCountError,
    NonFiniteError,
    NonRigidPoseError,
    PoseCountError,
    ScanSizeError,
    TimesCountError,
)

F64 = npt.NDArray[np.float64]

# Poses on disk carry ~7 significant digits, so R^T R deviates from I by ~1e-6; a real
# non-rigid pose (scale, shear) is off by far more than this.
RIGID_TOL = 1e-3


def nonrigid_indices(mats: npt.ArrayLike, tol: float = RIGID_TOL) -> npt.NDArray[np.intp]:
    """Indices of the ``(F, 4, 4)`` matrices that are not rigid transforms.

    Rigid: rotation block orthonormal (``|R^T R - I| <= tol``), ``|det R - 1| <= tol`` and a
    bottom row of ``0 0 0 1`` (within ``tol``); non-finite matrices count as non-rigid.
    """
    m = np.asarray(mats, dtype=np.float64).reshape(-1, 4, 4)
    rot = m[:, :3, :3]
    gram = np.swapaxes(rot, 1, 2) @ rot
    ortho = np.abs(gram - np.eye(3)).max(axis=(1, 2)) <= tol
    with np.errstate(invalid="ignore"):
        det = np.abs(np.linalg.det(np.nan_to_num(rot)) - 1.0) <= tol
    bottom = np.abs(m[:, 3, :] - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=1) <= tol
    finite = np.isfinite(m).all(axis=(1, 2))
    return np.flatnonzero(~(ortho & det & bottom & finite))


def check_rigid(
    mats: npt.ArrayLike, path: str | Path, what: str = "pose", tol: float = RIGID_TOL
) -> None:
    """Raise :class:`NonRigidPoseError` naming ``path`` if any ``(F, 4, 4)`` matrix is not rigid."""
    bad = nonrigid_indices(mats, tol)
    if bad.size:
        first = int(bad[0])
        raise NonRigidPoseError(
            path,
            f"{what} {first} (line {first + 1}) is not a rigid transform "
            f"(rotation not orthonormal with det 1, or bottom row not 0 0 0 1; "
            f"{bad.size} such {what}s)",
        )


def first_nonfinite_point(points: npt.NDArray[np.float32]) -> int | None:
    """Index of the first ``(N, C)`` row holding a NaN or inf, or ``None``."""
    if np.isfinite(points).all():  # fast path; the row search below is ~25x slower
        return None
    ok = np.isfinite(points).all(axis=1)
    return int(np.flatnonzero(~ok)[0])


def check_scan_array(points: npt.ArrayLike, path: str | Path) -> npt.NDArray[np.float32]:
    """``points`` as ``(N, 4) float32`` x, y, z (m), intensity; finite everywhere."""
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] != 4:
        raise ScanSizeError(path, f"points must have shape (N, 4) x,y,z,intensity, got {arr.shape}")
    pts = np.asarray(arr, dtype=np.float32)
    bad = first_nonfinite_point(pts)
    if bad is not None:
        raise NonFiniteError(path, f"point {bad} has a NaN or infinite value")
    return pts


def check_label_array(
    labels: npt.ArrayLike, n_points: int, path: str | Path
) -> npt.NDArray[np.uint32]:
    """``labels`` as ``(N,) uint32``; raises :class:`LabelCountError` unless N == ``n_points``."""
    arr = np.asarray(labels)
    if arr.ndim != 1:
        raise LabelCountError(path, f"labels must be one-dimensional (N,), got shape {arr.shape}")
    if len(arr) != n_points:
        raise LabelCountError(path, f"{len(arr)} labels for {n_points} points")
    if arr.dtype.kind not in "ui" or (arr.dtype.kind == "i" and arr.size and int(arr.min()) < 0):
        raise LabelCountError(path, f"labels must be non-negative integers, got dtype {arr.dtype}")
    return np.asarray(arr, dtype=np.uint32)


def check_sequence_arrays(
    root: Path,
    scans: SequenceOf[npt.ArrayLike],
    labels: SequenceOf[npt.ArrayLike] | None,
    poses_lidar: F64,
    tr: F64,
    times: F64,
) -> None:
    """Check the inputs of ``write_sequence`` (shapes in its docstring) before any write."""
    n = len(scans)
    if n == 0:
        raise ScanSizeError(root / "velodyne", "a sequence needs at least one scan")
    sizes = [
        len(check_scan_array(s, root / "velodyne" / f"{i:06d}.bin")) for i, s in enumerate(scans)
    ]
    if labels is not None:
        if len(labels) != n:
            raise LabelCountError(root / "labels", f"{len(labels)} label arrays for {n} scans")
        for i, (lab, size) in enumerate(zip(labels, sizes, strict=True)):
            check_label_array(lab, size, root / "labels" / f"{i:06d}.label")
    if poses_lidar.shape != (n, 4, 4):
        raise PoseCountError(
            root / "poses.txt", f"poses must be ({n}, 4, 4) for {n} scans, got {poses_lidar.shape}"
        )
    check_rigid(poses_lidar, root / "poses.txt")
    if tr.shape != (4, 4):
        raise NonRigidPoseError(root / "calib.txt", f"Tr must be (4, 4), got {tr.shape}")
    check_rigid(tr[None], root / "calib.txt", what="Tr")
    if times.shape != (n,):
        raise TimesCountError(root / "times.txt", f"{times.size} times for {n} scans")
    if not np.isfinite(times).all():
        raise NonFiniteError(root / "times.txt", "times contain NaN or infinite values")
