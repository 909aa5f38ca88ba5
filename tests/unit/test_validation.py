"""Validation: every problem type is found, typed, and names its file; valid data has none."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from models.classmap import ClassMap
from models.errors import (
    CalibrationError,
    DataError,
    LabelCountError,
    LayoutError,
    NonFiniteError,
    NonRigidPoseError,
    PoseCountError,
    ScanSizeError,
    TimesCountError,
    UnknownLabelError,
    UnreadableFileError,
)
from models.formats.pointfile import write_pcd, write_ply
from models.formats.semantickitti import (
    read_poses,
    write_bin,
    write_label,
    write_poses,
    write_times,
)
from models.validation import (
    examine_sequence,
    validate_dataset,
    validate_path,
    validate_scan,
    validate_sequence,
)
from tests.support.lidar import REAL_CALIB, REAL_POSES, make_sequence


def _seq(tmp_path: Path) -> Path:
    return make_sequence(tmp_path / "sequences" / "00", frames=4, points=32).root


def _bin_size(root: Path) -> str:
    with (root / "velodyne" / "000001.bin").open("ab") as fh:
        fh.write(b"\x00" * 6)
    return "velodyne/000001.bin"


def _label_count(root: Path) -> str:
    write_label(root / "labels" / "000002.label", np.full(31, 40, np.uint32))
    return "labels/000002.label"


def _label_size(root: Path) -> str:
    (root / "labels" / "000003.label").write_bytes(b"\x28\x00\x00\x00\x28\x00")
    return "labels/000003.label"


def _nan(root: Path) -> str:
    pts = np.fromfile(root / "velodyne" / "000002.bin", np.float32).reshape(-1, 4)
    pts[5, 0] = np.nan
    write_bin(root / "velodyne" / "000002.bin", pts)
    return "velodyne/000002.bin"


def _pose_count(root: Path) -> str:
    write_poses(root / "poses.txt", read_poses(root / "poses.txt")[:3])
    return "poses.txt"


def _nonrigid(root: Path) -> str:
    poses = read_poses(root / "poses.txt")
    poses[2, :3, :3] *= 1.05  # a scale is not a rigid transform
    write_poses(root / "poses.txt", poses)
    return "poses.txt"


def _reflection(root: Path) -> str:
    poses = read_poses(root / "poses.txt")
    poses[1, :3, 0] *= -1  # orthonormal but det = -1
    write_poses(root / "poses.txt", poses)
    return "poses.txt"


def _tr_nonrigid(root: Path) -> str:
    text = (root / "calib.txt").read_text().splitlines()
    text[-1] = "Tr: 2 0 0 0 0 1 0 0 0 0 1 0"
    (root / "calib.txt").write_text("\n".join(text) + "\n")
    return "calib.txt"


def _unknown(root: Path) -> str:
    write_label(root / "labels" / "000001.label", np.full(32, 7 | (3 << 16), np.uint32))
    return "labels/000001.label"


def _no_tr(root: Path) -> str:
    lines = (root / "calib.txt").read_text().splitlines()
    (root / "calib.txt").write_text("\n".join(line for line in lines if not line.startswith("Tr")))
    return "calib.txt"


def _times(root: Path) -> str:
    (root / "times.txt").write_text("0.0\n0.1\n")
    return "times.txt"


def _orphan(root: Path) -> str:
    write_label(root / "labels" / "000009.label", np.zeros(32, np.uint32))
    return "labels/000009.label"


def _bad_pose_text(root: Path) -> str:
    (root / "poses.txt").write_text("1 0 0 0 0 1 0 0 0 0 1\n" * 4)
    return "poses.txt"


CASES: list[tuple[Callable[[Path], str], type[DataError], str]] = [
    (_bin_size, ScanSizeError, "size 518 bytes is not a multiple of 16"),
    (_label_count, LabelCountError, "31 labels for 32 points"),
    (_label_size, LabelCountError, "not a multiple of 4"),
    (_nan, NonFiniteError, "point 5 has a NaN"),
    (_pose_count, PoseCountError, "3 poses for 4 scans"),
    (_nonrigid, NonRigidPoseError, "pose 2 (line 3) is not a rigid transform"),
    (_reflection, NonRigidPoseError, "pose 1 (line 2)"),
    (_tr_nonrigid, NonRigidPoseError, "Tr 0"),
    (_unknown, UnknownLabelError, "label ids [7] are not in class map 'semantic-kitti'"),
    (_no_tr, CalibrationError, "no 'Tr:' line"),
    (_times, TimesCountError, "2 times for 4 scans"),
    (_orphan, LayoutError, "label file has no scan velodyne/000009.bin"),
    (_bad_pose_text, UnreadableFileError, "line 1: expected 12 numbers"),
]


def test_valid_sequence_has_no_problems(tmp_path: Path) -> None:
    root = _seq(tmp_path)
    assert validate_sequence(root) == []
    assert validate_dataset(tmp_path) == []
    assert validate_path(root) == []
    report = examine_sequence(root)
    assert report.point_counts.tolist() == [32] * 4
    assert report.labeled_frames == 4
    assert report.semantic_hist[40] == 4 * 16 and report.semantic_hist[50] == 4 * 16
    assert report.notes == []


@pytest.mark.parametrize(("breaker", "error", "reason"), CASES, ids=[c[0].__name__ for c in CASES])
def test_each_problem_is_typed_and_names_its_file(
    tmp_path: Path, breaker: Callable[[Path], str], error: type[DataError], reason: str
) -> None:
    root = _seq(tmp_path)
    rel = breaker(root)
    problems = validate_sequence(root)
    assert len(problems) == 1, [str(p) for p in problems]
    (p,) = problems
    assert type(p) is error
    assert p.path == str(root / rel)
    assert str(p).startswith(f"{root / rel}: ")
    assert reason in p.reason
    # raise_first raises the same problem; the dataset view finds it too
    with pytest.raises(error, match=str(root / rel)):
        validate_sequence(root, raise_first=True)
    assert [str(q) for q in validate_dataset(tmp_path)] == [str(p)]


def test_several_problems_are_all_reported(tmp_path: Path) -> None:
    root = _seq(tmp_path)
    _bin_size(root)
    _unknown(root)
    _times(root)
    codes = sorted(p.code for p in validate_sequence(root))
    assert codes == ["scan-size", "times-count", "unknown-label"]


def test_check_points_off_skips_nan_scan_only(tmp_path: Path) -> None:
    root = _seq(tmp_path)
    _nan(root)
    assert validate_sequence(root, check_points=False) == []
    assert [p.code for p in validate_sequence(root)] == ["non-finite"]


def test_custom_class_map_decides_unknown_ids(tmp_path: Path) -> None:
    root = _seq(tmp_path)
    _unknown(root)
    sk = ClassMap.builtin()
    doc = sk.to_yaml().replace("learning_map:\n", "learning_map:\n  7: 0\n", 1)
    (tmp_path / "mine.yaml").write_text(doc)
    assert validate_sequence(root, ClassMap.load(tmp_path / "mine.yaml")) == []


def test_missing_optional_files_are_notes_not_problems(tmp_path: Path) -> None:
    root = _seq(tmp_path)
    for name in ("poses.txt", "times.txt", "calib.txt"):
        (root / name).unlink()
    for f in (root / "labels").iterdir():
        f.unlink()
    (root / "labels").rmdir()
    report = examine_sequence(root)
    assert report.problems == []
    assert report.labeled_frames == 0
    assert len(report.notes) == 4 and any("poses.txt" in n for n in report.notes)


def test_layout_problems(tmp_path: Path) -> None:
    (tmp_path / "empty" / "velodyne").mkdir(parents=True)
    (p,) = validate_sequence(tmp_path / "empty")
    assert isinstance(p, LayoutError) and "no .bin scans" in str(p)
    (p,) = validate_dataset(tmp_path / "nothing-here")
    assert isinstance(p, LayoutError) and "no sequences found" in str(p)
    (p,) = validate_path(tmp_path / "missing.bin")
    assert isinstance(p, LayoutError) and str(p).startswith(str(tmp_path / "missing.bin"))


# ---------------------------------------------------------------------------- single scans
def test_scan_files(tmp_path: Path) -> None:
    pts = np.random.default_rng(0).normal(size=(20, 4)).astype(np.float32)
    good = np.full(20, 40, np.uint32)
    write_pcd(tmp_path / "ok.pcd", pts, good)
    write_ply(tmp_path / "ok.ply", pts)
    assert validate_scan(tmp_path / "ok.pcd") == []
    assert validate_path(tmp_path / "ok.ply") == []

    bad = pts.copy()
    bad[3, 2] = np.inf
    write_ply(tmp_path / "inf.ply", bad, np.full(20, 1234, np.uint32))
    codes = {type(p): str(p) for p in validate_scan(tmp_path / "inf.ply")}
    assert set(codes) == {NonFiniteError, UnknownLabelError}
    assert all(s.startswith(str(tmp_path / "inf.ply")) for s in codes.values())

    (tmp_path / "broken.pcd").write_bytes(b"VERSION 0.7\nFIELDS x y\n")
    (tmp_path / "broken.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\n")
    for name in ("broken.pcd", "broken.ply"):
        (p,) = validate_scan(tmp_path / name)
        assert isinstance(p, UnreadableFileError) and p.path == str(tmp_path / name)
        with pytest.raises(UnreadableFileError):
            validate_path(tmp_path / name, raise_first=True)


def test_bin_scan_checks_sibling_labels(tmp_path: Path) -> None:
    root = _seq(tmp_path)
    _label_count(root)
    (p,) = validate_scan(root / "velodyne" / "000002.bin")
    assert isinstance(p, LabelCountError) and p.path == str(root / "labels" / "000002.label")
    (root / "odd.bin").write_bytes(b"\x00" * 20)
    (p,) = validate_path(root / "odd.bin")
    assert isinstance(p, ScanSizeError) and p.path == str(root / "odd.bin")


def test_real_layout_metadata_and_no_labels_is_valid(tmp_path: Path) -> None:
    # Like a SemanticKITTI test sequence: real calib/poses text, no labels/ folder.
    root = make_sequence(tmp_path / "sequences" / "11", frames=2, points=16, labeled=False).root
    (root / "calib.txt").write_text(REAL_CALIB)
    (root / "poses.txt").write_text(REAL_POSES)
    report = examine_sequence(root)
    assert report.problems == []
    assert report.labeled_frames == 0
    assert report.poses_lidar is not None and report.poses_lidar.shape == (2, 4, 4)


def test_dropped_scans_and_backward_times_are_noted(tmp_path: Path) -> None:
    """The encoder's radius follows times.txt: a user should hear when it is irregular."""
    root = make_sequence(tmp_path / "s", frames=6, points=32).root
    write_times(root / "times.txt", [0.0, 0.1, 0.2, 0.5, 0.6, 0.55])
    report = examine_sequence(root)
    assert report.problems == []
    timing = [n for n in report.notes if "times.txt" in n]
    assert len(timing) == 2
    assert "1 times not after the previous one, first at frame 5" in timing[0]
    assert "1 gaps longer than 1.5x the median scan period (0.1 s" in timing[1]
    assert "first before frame 3" in timing[1]
    write_times(root / "times.txt", np.arange(6) * 0.1)
    assert examine_sequence(root).notes == []
