"""A SemanticKITTI sequence folder and the temporal windows built from it.

A window ``X_{-past:future}`` around frame ``i`` holds the points of frames
``i-past .. i+future`` (clipped at the sequence ends), each moved into frame ``i``'s LiDAR
coordinates: ``p_ref = inv(pose_i) @ pose_t @ p_t``. Scans are memory-mapped, so building
a window reads only the frames it needs.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import numpy.typing as npt

from models.errors import LayoutError, PoseCountError
from models.formats.semantickitti import (
    camera_to_lidar_poses,
    read_bin,
    read_label,
    read_poses,
    read_times,
    read_tr,
)

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]


@dataclass(frozen=True)
class Window:
    """Points of a temporal window in the reference frame's LiDAR coordinates.

    ``points``: (M, 4) float32 x, y, z (m, reference frame), intensity;
    ``t``: (M,) int16 time offset of each point's frame relative to the reference (frames);
    ``frame``: (M,) int32 absolute frame index; ``labels``: (M,) uint32 raw ids (0 for points
    of unlabeled frames), or ``None`` when no frame of the window has labels; ``labeled``:
    (M,) bool, True where the point's frame has a label file. The reference scan's points
    come first, then the past frames, then the future ones.
    """

    reference: int
    points: F32
    t: npt.NDArray[np.int16]
    frame: npt.NDArray[np.int32]
    labels: npt.NDArray[np.uint32] | None
    labeled: npt.NDArray[np.bool_]

    @property
    def reference_mask(self) -> npt.NDArray[np.bool_]:
        """(M,) bool: points that belong to the reference scan ``X_0``."""
        return self.t == 0


class Sequence:
    """One sequence folder: ``velodyne/``, optional ``labels/``, ``poses.txt``, ``calib.txt``, ``times.txt``."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        vel = self.root / "velodyne"
        if not vel.is_dir():
            raise LayoutError(self.root, "not a sequence folder (no velodyne/ directory)")
        self.frame_names: list[str] = sorted(p.stem for p in vel.glob("*.bin"))
        if not self.frame_names:
            raise LayoutError(vel, "no .bin scans")

    @property
    def name(self) -> str:
        return self.root.name

    def __len__(self) -> int:
        return len(self.frame_names)

    def scan_path(self, i: int) -> Path:
        return self.root / "velodyne" / f"{self.frame_names[i]}.bin"

    def label_path(self, i: int) -> Path:
        return self.root / "labels" / f"{self.frame_names[i]}.label"

    def scan(self, i: int) -> F32:
        """(N, 4) float32, memory-mapped."""
        return read_bin(self.scan_path(i))

    def has_labels(self, i: int) -> bool:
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
        p = self.root / "times.txt"
        return read_times(p) if p.is_file() else None

    def window_frames(self, i: int, past: int, future: int) -> list[int]:
        """Frame indices of the window around ``i``, reference first, clipped at the ends."""
        if not 0 <= i < len(self):
            raise IndexError(f"frame {i} outside 0..{len(self) - 1}")
        lo, hi = max(0, i - past), min(len(self) - 1, i + future)
        return [i, *range(lo, i), *range(i + 1, hi + 1)]

    def window(self, i: int, past: int = 0, future: int = 0) -> Window:
        """Build the window ``X_{-past:future}`` around frame ``i`` (see :class:`Window`)."""
        frames = self.window_frames(i, past, future)
        poses = self.poses
        if poses is None and len(frames) > 1:
            raise LayoutError(self.root / "poses.txt", "needed for multi-frame windows but missing")
        ref_inv = np.linalg.inv(poses[i]) if poses is not None else np.eye(4)
        pts, ts, fr, labs, labeled = [], [], [], [], []
        any_labels = False
        for f in frames:
            scan = self.scan(f)
            xyz = np.asarray(scan[:, :3], dtype=np.float64)
            if f != i and poses is not None:
                rel = ref_inv @ poses[f]
                xyz = xyz @ rel[:3, :3].T + rel[:3, 3]
            block = np.empty((len(scan), 4), dtype=np.float32)
            block[:, :3] = xyz
            block[:, 3] = scan[:, 3]
            pts.append(block)
            ts.append(np.full(len(scan), f - i, dtype=np.int16))
            fr.append(np.full(len(scan), f, dtype=np.int32))
            lab = self.labels(f)
            labeled.append(np.full(len(scan), lab is not None, dtype=bool))
            any_labels |= lab is not None
            if lab is None:
                lab = np.zeros(len(scan), dtype=np.uint32)
            labs.append(lab)
        return Window(
            reference=i,
            points=np.concatenate(pts),
            t=np.concatenate(ts),
            frame=np.concatenate(fr),
            labels=np.concatenate(labs) if any_labels else None,
            labeled=np.concatenate(labeled),
        )


def find_sequences(path: str | Path) -> list[Sequence]:
    """Sequences under a dataset root (``sequences/SS``), a ``sequences`` folder, or one sequence."""
    p = Path(path)
    if (p / "velodyne").is_dir():
        return [Sequence(p)]
    base = p / "sequences" if (p / "sequences").is_dir() else p
    seqs = [Sequence(d) for d in sorted(base.iterdir()) if (d / "velodyne").is_dir()]
    if not seqs:
        raise LayoutError(p, "no sequences found (expected sequences/SS/velodyne/*.bin)")
    return seqs
