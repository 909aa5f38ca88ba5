"""Summaries of a dataset, a sequence or a single scan, as shown by ``concord inspect``.

Per sequence: frame count, points per frame (min/median/max, from file sizes), labeled frame
count, class histogram (raw ids named by the class map), pose step length in m per frame,
duration from ``times.txt``, validation problems and notes. Built on
:func:`models.validation.examine_sequence`, so every file is read at most once and no window
is built.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from models.checks import RIGID_TOL
from models.classmap import ClassMap
from models.errors import DataError, LayoutError
from models.formats.pointfile import POINT_SUFFIXES, read_scan, sibling_label_path
from models.validation import (
    N_SEMANTIC,
    SequenceReport,
    check_scan,
    examine_sequence,
    find_sequence_dirs,
    semantic_histogram,
)


@dataclass(frozen=True)
class Stats:
    """min / median / max / mean of a set of numbers (units given by the field holding it)."""

    min: float
    median: float
    max: float
    mean: float

    @classmethod
    def of(cls, values: npt.ArrayLike) -> Stats | None:
        """Stats of a 1-D array, or ``None`` when it is empty."""
        v = np.asarray(values, dtype=np.float64).reshape(-1)
        if v.size == 0:
            return None
        return cls(float(v.min()), float(np.median(v)), float(v.max()), float(v.mean()))


@dataclass(frozen=True)
class ClassCount:
    """Points of one raw semantic id; ``train_id`` is ``None`` when the map lacks the id."""

    raw_id: int
    name: str
    train_id: int | None
    points: int
    share: float


@dataclass(frozen=True)
class Problem:
    """A validation problem in plain data: error ``code``, offending ``path``, ``reason``."""

    code: str
    path: str
    reason: str

    @classmethod
    def of(cls, err: DataError) -> Problem:
        return cls(code=err.code, path=err.path, reason=err.reason)

    def __str__(self) -> str:
        return f"{self.path}: {self.reason}"


@dataclass(frozen=True)
class SequenceSummary:
    """One sequence folder. ``points_per_frame`` over frames with a valid size;
    ``pose_step_m``: distance between consecutive LiDAR positions (m per frame)."""

    name: str
    path: str
    frames: int
    labeled_frames: int
    total_points: int
    points_per_frame: Stats | None
    pose_step_m: Stats | None
    duration_s: float | None
    classes: list[ClassCount]
    problems: list[Problem] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class ScanSummary:
    """One scan file: point count, xyz bounds (m), intensity range, labels, problems."""

    path: str
    format: str
    points: int
    labeled: bool
    bounds_min: list[float] | None
    bounds_max: list[float] | None
    intensity_range: list[float] | None
    classes: list[ClassCount]
    problems: list[Problem] = field(default_factory=list)


@dataclass(frozen=True)
class Inspection:
    """Result of :func:`inspect_path`: ``sequences`` for a dataset/sequence, ``scan`` for a file."""

    path: str
    kind: Literal["dataset", "sequence", "scan"]
    class_map: str
    sequences: list[SequenceSummary] = field(default_factory=list)
    scan: ScanSummary | None = None

    @property
    def problems(self) -> list[Problem]:
        """All problems of all sequences (or of the scan)."""
        if self.scan is not None:
            return list(self.scan.problems)
        return [p for s in self.sequences for p in s.problems]

    @property
    def ok(self) -> bool:
        return not self.problems

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (plain lists, numbers and strings)."""
        out = asdict(self)
        out["ok"] = self.ok
        out["problem_count"] = len(self.problems)
        return out


def class_histogram(semantic_hist: npt.NDArray[np.int64], class_map: ClassMap) -> list[ClassCount]:
    """Non-empty raw ids of a ``(65536,) int64`` per-id point count, named by ``class_map``."""
    hist = np.asarray(semantic_hist, dtype=np.int64).reshape(-1)
    ids = np.flatnonzero(hist)
    total = int(hist.sum())
    return [
        ClassCount(
            raw_id=int(i),
            name=class_map.name_of(int(i)),
            train_id=class_map.learning_map.get(int(i)),
            points=int(hist[i]),
            share=float(hist[i]) / total if total else 0.0,
        )
        for i in ids
    ]


def pose_steps(poses_lidar: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """``(F, 4, 4)`` poses -> ``(F-1,)`` float64 distances (m) between consecutive positions."""
    pos = np.asarray(poses_lidar, dtype=np.float64)[:, :3, 3]
    return np.asarray(np.linalg.norm(np.diff(pos, axis=0), axis=1))


def summarize_report(report: SequenceReport, class_map: ClassMap) -> SequenceSummary:
    """Turn the facts of :func:`examine_sequence` into a :class:`SequenceSummary`."""
    counts = report.point_counts[report.point_counts >= 0]
    times = report.times
    return SequenceSummary(
        name=report.root.name,
        path=str(report.root),
        frames=len(report.frame_names),
        labeled_frames=report.labeled_frames,
        total_points=int(counts.sum()),
        points_per_frame=Stats.of(counts),
        pose_step_m=None
        if report.poses_lidar is None
        else Stats.of(pose_steps(report.poses_lidar)),
        duration_s=float(times[-1] - times[0]) if times is not None and len(times) else None,
        classes=class_histogram(report.semantic_hist, class_map),
        problems=[Problem.of(e) for e in report.problems],
        notes=list(report.notes),
    )


def summarize_sequence(
    root: str | Path,
    class_map: ClassMap | None = None,
    check_points: bool = True,
    rigid_tol: float = RIGID_TOL,
) -> SequenceSummary:
    """Summary of one sequence folder (see :class:`SequenceSummary`)."""
    cmap = class_map or ClassMap.builtin()
    return summarize_report(examine_sequence(root, cmap, check_points, rigid_tol), cmap)


def summarize_scan(path: str | Path, class_map: ClassMap | None = None) -> ScanSummary:
    """Summary of one ``.bin`` (with its sibling ``.label``), ``.pcd`` or ``.ply`` scan."""
    cmap = class_map or ClassMap.builtin()
    p = Path(path)
    fmt = p.suffix.lower().lstrip(".")
    try:
        points, labels = read_scan(p)
    except DataError as exc:
        return ScanSummary(str(p), fmt, 0, False, None, None, None, [], [Problem.of(exc)])
    label_path = sibling_label_path(p) if fmt == "bin" else None
    problems = check_scan(points, labels, p, cmap, label_path)
    pts = np.asarray(points, dtype=np.float32)
    finite = pts[np.isfinite(pts).all(axis=1)]
    has_pts = len(finite) > 0
    hist = (
        semantic_histogram(labels) if labels is not None else np.zeros(N_SEMANTIC, dtype=np.int64)
    )
    return ScanSummary(
        path=str(p),
        format=fmt,
        points=len(pts),
        labeled=labels is not None,
        bounds_min=finite[:, :3].min(axis=0).tolist() if has_pts else None,
        bounds_max=finite[:, :3].max(axis=0).tolist() if has_pts else None,
        intensity_range=[float(finite[:, 3].min()), float(finite[:, 3].max())] if has_pts else None,
        classes=class_histogram(hist, cmap),
        problems=[Problem.of(e) for e in problems],
    )


def inspect_path(
    path: str | Path,
    class_map: ClassMap | None = None,
    check_points: bool = True,
    rigid_tol: float = RIGID_TOL,
) -> Inspection:
    """Inspect a dataset root, a sequence folder or a single scan file.

    Raises :class:`LayoutError` when ``path`` does not exist, is a file of an unknown type, or
    holds no sequence; problems inside the data are reported, not raised.
    """
    cmap = class_map or ClassMap.builtin()
    p = Path(path)
    if not p.exists():
        raise LayoutError(p, "no such file or directory")
    if p.is_file():
        if p.suffix.lower() not in POINT_SUFFIXES:
            raise LayoutError(p, f"not a scan file (expected one of {', '.join(POINT_SUFFIXES)})")
        return Inspection(str(p), "scan", cmap.name, scan=summarize_scan(p, cmap))
    dirs = find_sequence_dirs(p)
    if not dirs:
        raise LayoutError(p, "no sequences found (expected sequences/SS/velodyne/*.bin)")
    one = dirs in ([p], [p.parent])  # a sequence folder, or its velodyne/ folder
    kind: Literal["dataset", "sequence"] = "sequence" if one else "dataset"
    seqs = [summarize_sequence(d, cmap, check_points, rigid_tol) for d in dirs]
    return Inspection(str(p), kind, cmap.name, sequences=seqs)
