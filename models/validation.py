"""Validate a dataset root, a sequence folder or a single scan file.

Every problem is one :mod:`models.errors` type naming the file and the reason:
``.bin`` size not a multiple of 16 (:class:`ScanSizeError`), label count != point count
(:class:`LabelCountError`), NaN/inf values (:class:`NonFiniteError`), pose count != scan count
(:class:`PoseCountError`), a pose or ``Tr`` that is not rigid (:class:`NonRigidPoseError`),
label ids missing from the class map (:class:`UnknownLabelError`), a bad or ``Tr``-less
``calib.txt`` (:class:`CalibrationError`), an unreadable file (:class:`UnreadableFileError`),
times count != scan count (:class:`TimesCountError`), orphan label files
(:class:`LayoutError`). Nothing is truncated to make counts agree.

Missing optional files (``poses.txt``, ``calib.txt``, ``times.txt``, ``labels/``) are
*notes*, not problems: SemanticKITTI test sequences ship without labels, and a sequence
without poses still serves single-frame windows.

:func:`examine_sequence` reads each file once (scan sizes via ``stat``, label files with
``np.fromfile``, point contents only with ``check_points``) and returns the facts
:mod:`models.inspection` summarises, so ``concord inspect`` never reads a file twice.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt

from models.checks import RIGID_TOL, check_rigid, first_nonfinite_point
from models.classmap import ClassMap
from models.errors import (
    DataError,
    LabelCountError,
    LayoutError,
    NonFiniteError,
    NonRigidPoseError,
    PoseCountError,
    ScanSizeError,
    TimesCountError,
    UnknownLabelError,
)
from models.formats.pointfile import POINT_SUFFIXES, read_scan, sibling_label_path
from models.formats.semantickitti import (
    POINT_BYTES,
    camera_to_lidar_poses,
    read_bin,
    read_poses,
    read_times,
    read_tr,
)
from models.sequence import frame_order_key

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
U32 = npt.NDArray[np.uint32]

N_SEMANTIC = 0x10000  # semantic ids are the low 16 bits of a raw label
_LIST_IDS = 10  # unknown ids named in one message


@dataclass
class SequenceReport:
    """What one pass over a sequence folder found.

    ``frame_names``: F stems of ``velodyne/*.bin``; ``point_counts``: (F,) int64 from file
    sizes, -1 where the size is invalid; ``label_counts``: (F,) int64 labels per frame, -1
    where the frame has no (readable) label file; ``semantic_hist``: (65536,) int64 points per
    raw semantic id over all label files; ``poses_lidar``: (F, 4, 4) float64 LiDAR-frame
    poses or ``None`` when missing/invalid; ``times``: (F,) float64 s or ``None``.
    """

    root: Path
    frame_names: list[str]
    point_counts: I64
    label_counts: I64
    semantic_hist: I64
    poses_lidar: F64 | None = None
    times: F64 | None = None
    problems: list[DataError] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    @property
    def labeled_frames(self) -> int:
        """Frames that carry a readable label file."""
        return int((self.label_counts >= 0).sum())


def semantic_histogram(raw: npt.ArrayLike) -> I64:
    """``(N,) uint32`` raw labels -> ``(65536,) int64`` points per semantic id (low 16 bits)."""
    sem = (np.asarray(raw, dtype=np.uint32) & np.uint32(0xFFFF)).astype(np.intp)
    # bincount converts uint32 input itself about 4x slower than this explicit cast
    return np.bincount(sem, minlength=N_SEMANTIC).astype(np.int64, copy=False)


def _unknown_ids(hist: I64, known: npt.NDArray[np.bool_]) -> list[int]:
    """Semantic ids with points in ``hist`` (65536,) that ``known`` (65536,) lacks."""
    return np.flatnonzero((hist > 0) & ~known).tolist()


def _unknown_error(path: Path, ids: list[int], class_map: ClassMap) -> UnknownLabelError:
    shown = ", ".join(str(i) for i in ids[:_LIST_IDS]) + (" ..." if len(ids) > _LIST_IDS else "")
    return UnknownLabelError(path, f"label ids [{shown}] are not in class map {class_map.name!r}")


def _frame_points(path: Path, check_points: bool, problems: list[DataError]) -> int:
    """Point count of one ``.bin`` from its size (-1 when invalid); optionally check values."""
    try:
        size = path.stat().st_size
    except OSError as exc:
        problems.append(DataError(path, f"cannot read scan: {exc.strerror or exc}"))
        return -1
    if size % POINT_BYTES:
        problems.append(
            ScanSizeError(
                path, f"size {size} bytes is not a multiple of {POINT_BYTES} (x,y,z,i float32)"
            )
        )
        return -1
    if check_points and size:
        try:
            bad = first_nonfinite_point(read_bin(path))
        except DataError as exc:
            problems.append(exc)
            return -1
        if bad is not None:
            problems.append(NonFiniteError(path, f"point {bad} has a NaN or infinite value"))
    return size // POINT_BYTES


def _frame_labels(
    path: Path,
    n_points: int,
    known: npt.NDArray[np.bool_],
    class_map: ClassMap,
    hist: I64,
    problems: list[DataError],
) -> int:
    """Label count of one ``.label`` (-1 when unreadable); adds its ids to ``hist`` in place."""
    try:
        size = path.stat().st_size
    except OSError as exc:
        problems.append(DataError(path, f"cannot read labels: {exc.strerror or exc}"))
        return -1
    if size % 4:
        problems.append(
            LabelCountError(path, f"size {size} bytes is not a multiple of 4 (uint32 labels)")
        )
        return -1
    raw = np.fromfile(path, dtype=np.uint32)
    if n_points >= 0 and len(raw) != n_points:
        problems.append(LabelCountError(path, f"{len(raw)} labels for {n_points} points"))
    frame_hist = semantic_histogram(raw)
    hist += frame_hist
    unknown = _unknown_ids(frame_hist, known)
    if unknown:
        problems.append(_unknown_error(path, unknown, class_map))
    return len(raw)


def _check_metadata(report: SequenceReport, rigid_tol: float) -> None:
    """``calib.txt``, ``poses.txt`` and ``times.txt`` of ``report.root``; fills poses/times."""
    root, n = report.root, len(report.frame_names)
    problems = report.problems
    calib_path, poses_path, times_path = root / "calib.txt", root / "poses.txt", root / "times.txt"
    tr: F64 | None = None
    if calib_path.is_file():
        try:
            tr = read_tr(calib_path)
            check_rigid(tr[None], calib_path, what="Tr", tol=rigid_tol)
        except DataError as exc:
            problems.append(exc)
            tr = None
    else:
        report.notes.append(f"{calib_path}: missing; poses are read with Tr = identity")
        tr = np.eye(4)
    if poses_path.is_file():
        try:
            cam = read_poses(poses_path)
        except DataError as exc:
            problems.append(exc)
        else:
            if len(cam) != n:
                problems.append(PoseCountError(poses_path, f"{len(cam)} poses for {n} scans"))
            try:
                check_rigid(cam, poses_path, tol=rigid_tol)
            except NonRigidPoseError as exc:
                problems.append(exc)
            else:
                if tr is not None and len(cam) == n:
                    report.poses_lidar = camera_to_lidar_poses(cam, tr)
    else:
        report.notes.append(f"{poses_path}: missing; only single-frame windows are possible")
    if times_path.is_file():
        try:
            times = read_times(times_path)
        except DataError as exc:
            problems.append(exc)
        else:
            if len(times) != n:
                problems.append(TimesCountError(times_path, f"{len(times)} times for {n} scans"))
            else:
                report.times = times
                report.notes.extend(f"{times_path}: {note}" for note in _timing_notes(times))
    else:
        report.notes.append(f"{times_path}: missing; the encoder's radius counts frames")


# A gap this many times the median scan period reads as dropped scans.
GAP_FACTOR = 1.5


def _timing_notes(times: F64) -> list[str]:
    """What the encoder should know about ``times`` (F,) s: its neighbour radius follows the
    time between scans, so times going backwards or long gaps change it."""
    dt = np.diff(times)
    if len(dt) == 0:
        return []
    notes = []
    back = np.flatnonzero(dt <= 0)
    if len(back):
        notes.append(
            f"{len(back)} times not after the previous one, first at frame {back[0] + 1}; "
            "the encoder uses the absolute time gap"
        )
    period = float(np.median(dt))
    gaps = np.flatnonzero(dt > GAP_FACTOR * period) if period > 0 else np.array([], int)
    if len(gaps):
        notes.append(
            f"{len(gaps)} gaps longer than {GAP_FACTOR}x the median scan period "
            f"({period:.3g} s; dropped scans?), first before frame {gaps[0] + 1}; the "
            "encoder widens its radius across them"
        )
    return notes


def examine_sequence(
    root: str | Path,
    class_map: ClassMap | None = None,
    check_points: bool = True,
    rigid_tol: float = RIGID_TOL,
) -> SequenceReport:
    """One pass over a sequence folder: per-frame counts, label histogram, poses, problems.

    ``check_points`` also reads every scan (memory-mapped) to find NaN/inf values; without it
    only file sizes of scans are read.
    """
    cmap = class_map or ClassMap.builtin()
    seq_root = Path(root)
    vel, lab_dir = seq_root / "velodyne", seq_root / "labels"
    found = [p for p in vel.glob("*.bin") if p.is_file()] if vel.is_dir() else []
    bins = sorted(found, key=lambda p: frame_order_key(p.stem))
    names = [p.stem for p in bins]
    report = SequenceReport(
        root=seq_root,
        frame_names=names,
        point_counts=np.full(len(names), -1, dtype=np.int64),
        label_counts=np.full(len(names), -1, dtype=np.int64),
        semantic_hist=np.zeros(N_SEMANTIC, dtype=np.int64),
    )
    if not vel.is_dir():
        report.problems.append(LayoutError(seq_root, "not a sequence folder (no velodyne/)"))
        return report
    if not names:
        report.problems.append(LayoutError(vel, "no .bin scans"))
        return report
    known = cmap.known_mask()
    for i, path in enumerate(bins):
        report.point_counts[i] = _frame_points(path, check_points, report.problems)
        label_path = lab_dir / f"{path.stem}.label"
        if label_path.is_file():
            report.label_counts[i] = _frame_labels(
                label_path,
                int(report.point_counts[i]),
                known,
                cmap,
                report.semantic_hist,
                report.problems,
            )
    if lab_dir.is_dir():
        stems = set(names)
        for orphan in sorted(p for p in lab_dir.glob("*.label") if p.stem not in stems):
            report.problems.append(
                LayoutError(orphan, f"label file has no scan velodyne/{orphan.stem}.bin")
            )
    else:
        report.notes.append(f"{lab_dir}: missing; no labeled frames")
    _check_metadata(report, rigid_tol)
    return report


def find_sequence_dirs(path: str | Path) -> list[Path]:
    """Folders with ``velodyne/``: ``path`` itself, else ``path/sequences/*``, else ``path/*``."""
    p = Path(path)
    if (p / "velodyne").is_dir():
        return [p]
    if p.name == "velodyne" and p.is_dir():  # pointed at the scans folder itself
        return [p.parent]
    base = p / "sequences" if (p / "sequences").is_dir() else p
    if not base.is_dir():
        return []
    return sorted(d for d in base.iterdir() if (d / "velodyne").is_dir())


def check_scan(
    points: npt.NDArray[np.float32],
    labels: U32 | None,
    path: str | Path,
    class_map: ClassMap | None = None,
    label_path: str | Path | None = None,
) -> list[DataError]:
    """Problems of one in-memory scan: ``points`` (N, 4) float32, ``labels`` (N,) uint32.

    Errors name ``path`` (or ``label_path`` for label problems when the labels came from a
    separate file).
    """
    cmap = class_map or ClassMap.builtin()
    problems: list[DataError] = []
    bad = first_nonfinite_point(np.asarray(points))
    if bad is not None:
        problems.append(NonFiniteError(path, f"point {bad} has a NaN or infinite value"))
    if labels is not None:
        lpath = Path(label_path) if label_path is not None else Path(path)
        if len(labels) != len(points):
            problems.append(
                LabelCountError(lpath, f"{len(labels)} labels for {len(points)} points")
            )
        hist = semantic_histogram(labels)
        unknown = _unknown_ids(hist, cmap.known_mask())
        if unknown:
            problems.append(_unknown_error(lpath, unknown, cmap))
    return problems


def validate_scan(
    path: str | Path, class_map: ClassMap | None = None, raise_first: bool = False
) -> list[DataError]:
    """Problems of one ``.bin`` (with its sibling ``.label``), ``.pcd`` or ``.ply`` file."""
    p = Path(path)
    try:
        points, labels = read_scan(p)
    except DataError as exc:
        problems: list[DataError] = [exc]
    else:
        label_path = sibling_label_path(p) if p.suffix.lower() == ".bin" else None
        problems = check_scan(points, labels, p, class_map, label_path)
    return _finish(problems, raise_first)


def validate_sequence(
    root: str | Path,
    class_map: ClassMap | None = None,
    check_points: bool = True,
    raise_first: bool = False,
    rigid_tol: float = RIGID_TOL,
) -> list[DataError]:
    """Problems of one sequence folder (see the module docstring); ``[]`` when valid."""
    report = examine_sequence(root, class_map, check_points, rigid_tol)
    return _finish(report.problems, raise_first)


def validate_dataset(
    root: str | Path,
    class_map: ClassMap | None = None,
    check_points: bool = True,
    raise_first: bool = False,
    rigid_tol: float = RIGID_TOL,
) -> list[DataError]:
    """Problems of every sequence under a dataset root (``sequences/SS``)."""
    dirs = find_sequence_dirs(root)
    if not dirs:
        return _finish(
            [LayoutError(root, "no sequences found (expected sequences/SS/velodyne/*.bin)")],
            raise_first,
        )
    problems: list[DataError] = []
    for d in dirs:
        problems += examine_sequence(d, class_map, check_points, rigid_tol).problems
        if raise_first and problems:
            break
    return _finish(problems, raise_first)


def validate_path(
    path: str | Path,
    class_map: ClassMap | None = None,
    check_points: bool = True,
    raise_first: bool = False,
    rigid_tol: float = RIGID_TOL,
) -> list[DataError]:
    """Dispatch on ``path``: a scan file (``.bin``/``.pcd``/``.ply``), a sequence or a dataset."""
    p = Path(path)
    if p.is_file():
        if p.suffix.lower() not in POINT_SUFFIXES:
            return _finish(
                [LayoutError(p, f"not a scan file (expected {POINT_SUFFIXES})")], raise_first
            )
        return validate_scan(p, class_map, raise_first)
    if not p.exists():
        return _finish([LayoutError(p, "no such file or directory")], raise_first)
    return validate_dataset(p, class_map, check_points, raise_first, rigid_tol)


def _finish(problems: list[DataError], raise_first: bool) -> list[DataError]:
    if raise_first and problems:
        raise problems[0]
    return problems
