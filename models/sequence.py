"""A SemanticKITTI sequence folder and the temporal windows built from it.

A window ``X_{-past:future}`` around frame ``i`` holds the points of frames
``i-past .. i+future`` (clipped at the sequence ends), each moved into frame ``i``'s LiDAR
coordinates: ``p_ref = inv(pose_i) @ pose_t @ p_t``. Scans are memory-mapped, so building
a window reads only the frames it needs.
"""

from __future__ import annotations

from collections.abc import Sequence as SequenceOf
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import numpy.typing as npt

from models.atomic import atomic_directory
from models.checks import check_sequence_arrays
from models.errors import LabelCountError, LayoutError, PoseCountError, TimesCountError
from models.formats.semantickitti import (
    POINT_BYTES,
    camera_to_lidar_poses,
    lidar_to_camera_poses,
    read_bin,
    read_label,
    read_poses,
    read_times,
    read_tr,
    write_bin,
    write_calib,
    write_label,
    write_poses,
    write_times,
)

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]

# Calibration written by write_sequence: KITTI-odometry-like pinhole intrinsics (px) and the
# x offsets (m) of the four cameras, so the P0..P3 lines look like a real calib.txt.
_FOCAL_PX = 718.856
_CX_PX = 607.1928
_CY_PX = 185.2157
_CAMERA_OFFSETS_M = (0.0, -0.54, 0.06, -0.48)


def frame_order_key(stem: str) -> tuple[int, int, str]:
    """Sort key for frame file stems: numeric order (``9`` < ``10``), then other names."""
    return (0, int(stem), stem) if stem.isdigit() else (1, 0, stem)


@dataclass(frozen=True)
class Window:
    """Points of a temporal window in the reference frame's LiDAR coordinates.

    ``points``: (M, 4) float32 x, y, z (m, reference frame), intensity;
    ``t``: (M,) int16 time offset of each point's frame relative to the reference (frames);
    ``frame``: (M,) int32 absolute frame index; ``labels``: (M,) uint32 raw ids (0 for points
    of unlabeled frames), or ``None`` when no frame of the window has labels; ``labeled``:
    (M,) bool, True where the point's frame has a label file. The reference scan's points
    come first, then the past frames, then the future ones. ``seconds``: frame offset ->
    that frame's time minus the reference's (s) from ``times.txt``, or ``None``.
    """

    reference: int
    points: F32
    t: npt.NDArray[np.int16]
    frame: npt.NDArray[np.int32]
    labels: npt.NDArray[np.uint32] | None
    labeled: npt.NDArray[np.bool_]
    # without times the encoder measures the radius gap in frames
    seconds: dict[int, float] | None = None

    @property
    def reference_mask(self) -> npt.NDArray[np.bool_]:
        """(M,) bool: points that belong to the reference scan ``X_0``."""
        return np.asarray(self.t == 0)

    @classmethod
    def of_scan(cls, points: npt.ArrayLike) -> Window:
        """The window of a lone scan ``points`` (N, 4): no temporal context, no labels."""
        pts = np.ascontiguousarray(points, dtype=np.float32)
        n = len(pts)
        return cls(0, pts, np.zeros(n, np.int16), np.zeros(n, np.int32), None, np.zeros(n, bool))


class Sequence:
    """One sequence folder: ``velodyne/``, optional ``labels/``, ``poses.txt``, ``calib.txt``..."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        vel = self.root / "velodyne"
        if not vel.is_dir():
            raise LayoutError(self.root, "not a sequence folder (no velodyne/ directory)")
        self.frame_names: list[str] = sorted(
            (p.stem for p in vel.glob("*.bin") if p.is_file()), key=frame_order_key
        )
        if not self.frame_names:
            raise LayoutError(vel, "no .bin scans")

    @property
    def name(self) -> str:
        """Folder name, e.g. ``00``."""
        return self.root.name

    def __len__(self) -> int:
        return len(self.frame_names)

    def scan_path(self, i: int) -> Path:
        """``velodyne/<name>.bin`` of frame ``i``."""
        return self.root / "velodyne" / f"{self.frame_names[i]}.bin"

    def label_path(self, i: int) -> Path:
        """``labels/<name>.label`` of frame ``i`` (may not exist)."""
        return self.root / "labels" / f"{self.frame_names[i]}.label"

    def scan(self, i: int) -> F32:
        """(N, 4) float32, memory-mapped."""
        return read_bin(self.scan_path(i))

    def point_count(self, i: int) -> int:
        """Points in frame ``i`` from the file size alone (no data read)."""
        return self.scan_path(i).stat().st_size // POINT_BYTES

    def has_labels(self, i: int) -> bool:
        """True when frame ``i`` has a label file."""
        return self.label_path(i).is_file()

    def labels(self, i: int) -> npt.NDArray[np.uint32] | None:
        """(N,) uint32 raw labels or ``None`` when the frame is unlabeled."""
        p = self.label_path(i)
        return read_label(p) if p.is_file() else None

    @cached_property
    def tr(self) -> F64:
        """(4, 4) LiDAR -> camera from ``calib.txt``; identity when no calib file exists."""
        calib = self.root / "calib.txt"
        return read_tr(calib) if calib.is_file() else np.eye(4)

    @cached_property
    def poses(self) -> F64 | None:
        """(F, 4, 4) LiDAR-frame poses (sensor -> world), or ``None`` without ``poses.txt``."""
        p = self.root / "poses.txt"
        if not p.is_file():
            return None
        cam = read_poses(p)
        if len(cam) != len(self):
            raise PoseCountError(p, f"{len(cam)} poses for {len(self)} scans")
        return camera_to_lidar_poses(cam, self.tr)

    @cached_property
    def times(self) -> F64 | None:
        """(F,) float64 seconds from ``times.txt``, or ``None`` without it."""
        p = self.root / "times.txt"
        if not p.is_file():
            return None
        times = read_times(p)
        if len(times) != len(self):
            raise TimesCountError(p, f"{len(times)} times for {len(self)} scans")
        return times

    def window_frames(self, i: int, past: int, future: int) -> list[int]:
        """Frame indices of the window around ``i``, reference first, clipped at the ends."""
        if not 0 <= i < len(self):
            raise IndexError(f"frame {i} outside 0..{len(self) - 1}")
        if past < 0 or future < 0:
            raise ValueError(f"past and future must be >= 0, got ({past}, {future})")
        lo, hi = max(0, i - past), min(len(self) - 1, i + future)
        return [i, *range(lo, i), *range(i + 1, hi + 1)]

    def window(self, i: int, past: int = 0, future: int = 0) -> Window:
        """Build the window ``X_{-past:future}`` around frame ``i`` (see :class:`Window`).

        Reads only the window's frames (memory-mapped scans, their label files); each frame is
        moved by one ``(4, 4)`` relative transform ``inv(pose_i) @ pose_f`` applied to all its
        points at once. Raises :class:`LabelCountError` when a label file does not match its
        scan, and :class:`LayoutError` when a multi-frame window lacks ``poses.txt``.
        """
        frames = self.window_frames(i, past, future)
        poses = self.poses
        if poses is None and len(frames) > 1:
            raise LayoutError(self.root / "poses.txt", "needed for multi-frame windows but missing")
        scans = [self.scan(f) for f in frames]
        sizes = np.array([len(sc) for sc in scans], dtype=np.int64)
        bounds = np.concatenate([[0], np.cumsum(sizes)])
        total = int(bounds[-1])
        points = np.empty((total, 4), dtype=np.float32)
        labels = np.zeros(total, dtype=np.uint32)
        labeled_frames = np.zeros(len(frames), dtype=bool)
        ref_inv = np.linalg.inv(poses[i]) if poses is not None else np.eye(4)
        for k, (f, scan) in enumerate(zip(frames, scans, strict=True)):
            lo, hi = int(bounds[k]), int(bounds[k + 1])
            if f == i or poses is None:
                points[lo:hi] = scan
            else:
                _transform_into(scan, ref_inv @ poses[f], points[lo:hi])
            lab = self.labels(f)
            if lab is not None:
                if len(lab) != len(scan):
                    raise LabelCountError(
                        self.label_path(f), f"{len(lab)} labels for {len(scan)} points"
                    )
                labels[lo:hi] = lab
                labeled_frames[k] = True
        frame_ids = np.asarray(frames, dtype=np.int32)
        times = self.times if len(frames) > 1 else None  # a single scan needs no times
        return Window(
            reference=i,
            points=points,
            t=np.repeat((frame_ids - i).astype(np.int16), sizes),
            frame=np.repeat(frame_ids, sizes),
            labels=labels if labeled_frames.any() else None,
            labeled=np.repeat(labeled_frames, sizes),
            seconds=None if times is None else {f - i: float(times[f] - times[i]) for f in frames},
        )


def _transform_into(scan: F32, rel: F64, out: F32) -> None:
    """``out[:, :3] = R @ xyz + t`` and ``out[:, 3] = intensity`` for ``(N, 4)`` float32 arrays.

    Written as 9 vectorised multiply-adds rather than ``matmul``: an (N, 4) x (4, 4) BLAS call
    is fast single-threaded but ~100x slower when BLAS threads compete for busy cores, and
    these column passes need no BLAS at all. The relative transform is computed in float64 and
    applied in float32 (< 1e-5 m error at 100 m).
    """
    rot = rel[:3, :3].astype(np.float32)
    trans = rel[:3, 3].astype(np.float32)
    tmp = np.empty(len(scan), dtype=np.float32)
    for r in range(3):
        dst = out[:, r]
        np.multiply(scan[:, 0], rot[r, 0], out=dst)
        for c in (1, 2):
            np.multiply(scan[:, c], rot[r, c], out=tmp)
            dst += tmp
        dst += trans[r]
    out[:, 3] = scan[:, 3]


def find_sequences(path: str | Path) -> list[Sequence]:
    """Sequences under a dataset root (``sequences/SS``), a ``sequences`` folder or one sequence."""
    p = Path(path)
    if (p / "velodyne").is_dir():
        return [Sequence(p)]
    base = p / "sequences" if (p / "sequences").is_dir() else p
    seqs = [Sequence(d) for d in sorted(base.iterdir()) if (d / "velodyne").is_dir()]
    if not seqs:
        raise LayoutError(p, "no sequences found (expected sequences/SS/velodyne/*.bin)")
    return seqs


# ---------------------------------------------------------------------------- writing
def default_calib(tr: F64) -> dict[str, F64]:
    """KITTI-like ``P0..P3`` camera projections (3x4 padded to 4x4) plus the given ``Tr``.

    The projections use KITTI-odometry-like intrinsics with a stereo baseline so any tool that
    expects the five lines of a SemanticKITTI ``calib.txt`` finds plausible values.
    """
    K = np.array([[_FOCAL_PX, 0.0, _CX_PX], [0.0, _FOCAL_PX, _CY_PX], [0.0, 0.0, 1.0]])
    out: dict[str, F64] = {}
    for n, offset_m in enumerate(_CAMERA_OFFSETS_M):
        p = np.eye(4)
        p[:3, :3] = K
        p[:3, 3] = K @ np.array([offset_m, 0.0, 0.0])
        out[f"P{n}"] = p
    out["Tr"] = np.asarray(tr, dtype=np.float64)
    return out


def write_sequence(
    root: str | Path,
    scans: SequenceOf[npt.NDArray[np.float32]],
    labels: SequenceOf[npt.NDArray[np.uint32]] | None,
    poses_lidar: npt.NDArray[np.float64],
    tr: npt.NDArray[np.float64],
    times: npt.NDArray[np.float64],
) -> None:
    """Write a SemanticKITTI sequence folder from arrays.

    ``scans``: F arrays ``(N_i, 4) float32`` x, y, z (m, LiDAR frame), intensity;
    ``labels``: F arrays ``(N_i,) uint32`` raw ids (instance in the high 16 bits) or ``None``;
    ``poses_lidar``: ``(F, 4, 4) float64`` LiDAR -> world; ``tr``: ``(4, 4)`` LiDAR -> camera;
    ``times``: ``(F,) float64`` seconds. Writes ``velodyne/NNNNNN.bin``,
    ``labels/NNNNNN.label``, ``poses.txt`` (camera frame ``Tr @ P @ inv(Tr)``), ``calib.txt``
    (``P0..P3`` and ``Tr``) and ``times.txt``.

    Every input is checked before anything is written; a new ``root`` is built in a temporary
    sibling folder and renamed into place, so a failure leaves no half-written sequence. An
    existing ``root`` is written into (each file atomically) only while it holds no scans or
    labels yet: mixing in frames of an older sequence raises :class:`LayoutError`.
    """
    out = Path(root)
    poses = np.asarray(poses_lidar, dtype=np.float64)
    trm = np.asarray(tr, dtype=np.float64)
    tms = np.asarray(times, dtype=np.float64).reshape(-1)
    check_sequence_arrays(out, scans, labels, poses, trm, tms)
    if out.exists():
        for sub in ("velodyne", "labels"):
            if (out / sub).is_dir() and any((out / sub).iterdir()):
                raise LayoutError(out / sub, "already holds frames; write to a new folder")
        _write_sequence_files(out, scans, labels, poses, trm, tms)
        return
    with atomic_directory(out) as tmp:
        _write_sequence_files(tmp, scans, labels, poses, trm, tms)


def _write_sequence_files(
    out: Path,
    scans: SequenceOf[npt.NDArray[np.float32]],
    labels: SequenceOf[npt.NDArray[np.uint32]] | None,
    poses: F64,
    tr: F64,
    times: F64,
) -> None:
    for i, scan in enumerate(scans):
        write_bin(out / "velodyne" / f"{i:06d}.bin", scan)
    if labels is not None:
        for i, lab in enumerate(labels):
            write_label(out / "labels" / f"{i:06d}.label", lab)
    write_poses(out / "poses.txt", lidar_to_camera_poses(poses, tr))
    write_calib(out / "calib.txt", dict(default_calib(tr)))
    write_times(out / "times.txt", times)
