"""SemanticKITTI files: ``.bin`` scans, ``.label`` labels, ``poses``/``calib``/``times.txt``.

Scans are float32 ``(N, 4)`` = x, y, z, intensity in the LiDAR frame (m). Labels are uint32:
semantic id in the low 16 bits, instance id in the high 16. Poses are stored in the camera
frame as 12 floats per line (row-major 3x4); the LiDAR pose is ``inv(Tr) @ P @ Tr``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import numpy.typing as npt

from models.atomic import atomic_open, atomic_write_text
from models.errors import (
    CalibrationError,
    LabelCountError,
    NonFiniteError,
    ScanSizeError,
    UnreadableFileError,
)

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]
U32 = npt.NDArray[np.uint32]

POINT_BYTES = 16  # 4 x float32
# The files are little-endian whatever the host (native on every machine KITTI tools run on).
_F32_LE = np.dtype("<f4")
_U32_LE = np.dtype("<u4")


# ---------------------------------------------------------------------------- scans
def read_bin(path: str | Path, mmap: bool = True, check_finite: bool = False) -> F32:
    """Read a ``.bin`` scan as ``(N, 4) float32``; memory-mapped by default (read-only).

    Raises :class:`ScanSizeError` when the size is not a multiple of 16 bytes.
    """
    p = Path(path)
    try:
        size = p.stat().st_size
    except OSError as exc:
        raise UnreadableFileError(p, f"cannot read scan: {exc.strerror}") from exc
    if not p.is_file():
        raise UnreadableFileError(p, "cannot read scan: not a regular file")
    if size % POINT_BYTES:
        raise ScanSizeError(
            p, f"size {size} bytes is not a multiple of {POINT_BYTES} (x,y,z,i float32)"
        )
    if size == 0:
        pts: F32 = np.zeros((0, 4), dtype=np.float32)
    elif mmap:
        pts = np.memmap(p, dtype=_F32_LE, mode="r", shape=(size // POINT_BYTES, 4))
    else:
        pts = np.fromfile(p, dtype=_F32_LE).reshape(-1, 4)
    if check_finite and not np.isfinite(pts).all():
        bad = int(np.flatnonzero(~np.isfinite(pts).all(axis=1))[0])
        raise NonFiniteError(p, f"point {bad} has a NaN or infinite value")
    return pts


def write_bin(path: str | Path, points: npt.ArrayLike) -> None:
    """Write ``(N, 4)`` points (cast to float32) atomically."""
    arr = np.ascontiguousarray(points, dtype=_F32_LE)
    if arr.ndim != 2 or arr.shape[1] != 4:
        raise ValueError(f"points must be (N, 4), got {arr.shape}")
    with atomic_open(path) as fh:
        fh.write(arr.reshape(-1).view(np.uint8).data)  # no copy of the array


# ---------------------------------------------------------------------------- labels
def read_label(path: str | Path) -> U32:
    """Read a ``.label`` file as ``(N,) uint32`` (raw ids, instance bits included)."""
    p = Path(path)
    try:
        size = p.stat().st_size
    except OSError as exc:
        raise UnreadableFileError(p, f"cannot read labels: {exc.strerror}") from exc
    if size % 4:
        raise LabelCountError(p, f"size {size} bytes is not a multiple of 4 (uint32 labels)")
    return np.fromfile(p, dtype=_U32_LE)


def write_label(path: str | Path, labels: npt.ArrayLike) -> None:
    """Write ``(N,)`` labels as uint32 atomically."""
    arr = np.ascontiguousarray(labels, dtype=_U32_LE).reshape(-1)
    with atomic_open(path) as fh:
        fh.write(arr.reshape(-1).view(np.uint8).data)  # no copy of the array


def split_label(raw: U32) -> tuple[U32, U32]:
    """``raw`` uint32 -> (semantic id, instance id), both uint32."""
    raw = np.asarray(raw, dtype=np.uint32)
    return raw & np.uint32(0xFFFF), raw >> np.uint32(16)


def join_label(semantic: npt.ArrayLike, instance: npt.ArrayLike | None = None) -> U32:
    """(semantic, instance) -> raw uint32 label."""
    sem = np.asarray(semantic, dtype=np.uint32) & np.uint32(0xFFFF)
    if instance is None:
        return sem
    return sem | (np.asarray(instance, dtype=np.uint32) << np.uint32(16))


# ---------------------------------------------------------------------------- poses / calib / times
def _read_text(path: Path, what: str) -> str:
    """UTF-8 text of a small metadata file; :class:`UnreadableFileError` naming it otherwise."""
    try:
        return path.read_text("utf-8")
    except OSError as exc:
        raise UnreadableFileError(path, f"cannot read {what}: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise UnreadableFileError(path, f"{what} is not a text file ({exc.reason})") from exc


def _read_matrices(path: Path, what: str) -> F64:
    text = _read_text(path, what)
    rows = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        try:
            vals = [float(v) for v in line.split()]
        except ValueError as exc:
            raise UnreadableFileError(path, f"line {lineno}: not a number ({exc})") from exc
        if len(vals) != 12:
            raise UnreadableFileError(
                path, f"line {lineno}: expected 12 numbers (3x4 matrix), got {len(vals)}"
            )
        rows.append(vals)
    mats = np.tile(np.eye(4), (len(rows), 1, 1))
    if rows:
        mats[:, :3, :4] = np.asarray(rows, dtype=np.float64).reshape(-1, 3, 4)
    if not np.isfinite(mats).all():
        raise NonFiniteError(path, f"{what} contain NaN or infinite values")
    return mats


def read_poses(path: str | Path) -> F64:
    """Read ``poses.txt`` as ``(F, 4, 4) float64`` (camera frame, as stored)."""
    return _read_matrices(Path(path), "poses")


def write_poses(path: str | Path, poses: npt.ArrayLike) -> None:
    """Write ``(F, 4, 4)`` poses as 12 floats per line (row-major top 3x4)."""
    arr = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    lines = [" ".join(f"{v:.9e}" for v in m[:3, :4].reshape(-1)) for m in arr]
    atomic_write_text(path, "\n".join(lines) + ("\n" if lines else ""))


def read_calib(path: str | Path) -> dict[str, F64]:
    """Read ``calib.txt`` into ``{name: (4, 4) float64}`` (each 3x4 entry padded to 4x4)."""
    p = Path(path)
    text = _read_text(p, "calibration")
    out: dict[str, F64] = {}
    for lineno, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        key, sep, rest = line.partition(":")
        if not sep:
            raise CalibrationError(p, f"line {lineno}: expected 'NAME: 12 numbers'")
        try:
            vals = [float(v) for v in rest.split()]
        except ValueError as exc:
            raise CalibrationError(p, f"line {lineno}: not a number ({exc})") from exc
        if len(vals) != 12:
            raise CalibrationError(
                p, f"line {lineno}: {key.strip()} needs 12 numbers, got {len(vals)}"
            )
        m = np.eye(4)
        m[:3, :4] = np.asarray(vals).reshape(3, 4)
        out[key.strip()] = m
    return out


def read_tr(path: str | Path) -> F64:
    """The ``Tr`` (LiDAR -> camera) matrix of ``calib.txt`` as ``(4, 4)``."""
    calib = read_calib(path)
    if "Tr" not in calib:
        raise CalibrationError(path, "no 'Tr:' line (LiDAR -> camera transform)")
    return calib["Tr"]


def write_calib(path: str | Path, calib: dict[str, npt.ArrayLike]) -> None:
    """Write ``{name: 3x4 or 4x4}`` as ``NAME: 12 numbers`` lines."""
    lines = []
    for key, mat in calib.items():
        m = np.asarray(mat, dtype=np.float64)
        lines.append(f"{key}: " + " ".join(f"{v:.12e}" for v in m[:3, :4].reshape(-1)))
    atomic_write_text(path, "\n".join(lines) + "\n")


def read_times(path: str | Path) -> F64:
    """Read ``times.txt`` as ``(F,) float64`` seconds."""
    p = Path(path)
    text = _read_text(p, "times")
    vals: list[float] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        fields = line.split()
        if not fields:
            continue
        if len(fields) != 1:
            raise UnreadableFileError(
                p, f"line {lineno}: expected one time in seconds, got {len(fields)}"
            )
        try:
            vals.append(float(fields[0]))
        except ValueError as exc:
            raise UnreadableFileError(p, f"line {lineno}: not a number ({fields[0]!r})") from exc
    out = np.asarray(vals, dtype=np.float64)
    if not np.isfinite(out).all():
        raise NonFiniteError(
            p, f"time on line {int(np.flatnonzero(~np.isfinite(out))[0]) + 1} is NaN or inf"
        )
    return out


def write_times(path: str | Path, times: npt.ArrayLike) -> None:
    """Write ``(F,)`` times in seconds, one per line, in SemanticKITTI's ``%e`` style.

    16 significant digits (about float64's precision) rather than ``%e``'s 7: epoch
    timestamps (~1.7e9 s) keep microseconds instead of rounding to whole kiloseconds."""
    arr = np.asarray(times, dtype=np.float64).reshape(-1)
    atomic_write_text(path, "".join(f"{t:.15e}\n" for t in arr))


def camera_to_lidar_poses(poses_cam: F64, tr: F64) -> F64:
    """LiDAR-frame poses from camera-frame ones: ``inv(Tr) @ P @ Tr``; ``(F, 4, 4)``."""
    return np.linalg.inv(tr)[None] @ poses_cam @ tr[None]


def lidar_to_camera_poses(poses_lidar: F64, tr: F64) -> F64:
    """Inverse of :func:`camera_to_lidar_poses`: ``Tr @ P_lidar @ inv(Tr)``."""
    return tr[None] @ poses_lidar @ np.linalg.inv(tr)[None]
