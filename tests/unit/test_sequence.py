"""Sequence folders: write_sequence layout, poses through Tr, windows in reference coordinates."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import numpy as np
import pytest

from models.errors import (
    LabelCountError,
    LayoutError,
    NonFiniteError,
    NonRigidPoseError,
    PoseCountError,
    TimesCountError,
)
from models.formats.semantickitti import read_calib, read_poses, read_times, write_label
from models.sequence import Sequence, find_sequences, write_sequence
from tests.support.lidar import example_tr, make_sequence


def test_write_sequence_layout(tmp_path: Path) -> None:
    hm = make_sequence(tmp_path / "sequences" / "04", frames=3, points=50)
    root = hm.root
    assert sorted(os.listdir(root)) == ["calib.txt", "labels", "poses.txt", "times.txt", "velodyne"]
    assert sorted(os.listdir(root / "velodyne")) == ["000000.bin", "000001.bin", "000002.bin"]
    assert sorted(os.listdir(root / "labels")) == ["000000.label", "000001.label", "000002.label"]
    assert (root / "velodyne" / "000001.bin").stat().st_size == 50 * 16
    assert (root / "labels" / "000001.label").stat().st_size == 50 * 4
    calib = read_calib(root / "calib.txt")
    assert list(calib) == ["P0", "P1", "P2", "P3", "Tr"]
    np.testing.assert_allclose(calib["Tr"], hm.tr, atol=1e-12)
    # poses.txt is in the camera frame: Tr @ P_lidar @ inv(Tr)
    cam = read_poses(root / "poses.txt")
    np.testing.assert_allclose(cam, hm.tr @ hm.poses_lidar @ np.linalg.inv(hm.tr), atol=1e-8)
    np.testing.assert_allclose(read_times(root / "times.txt"), [0.0, 0.1, 0.2])
    # no temp folders left beside the sequence, and it has a plain mkdir's mode (not 0700)
    assert os.listdir(root.parent) == ["04"]
    umask = os.umask(0o022)
    os.umask(umask)
    assert stat.S_IMODE(root.stat().st_mode) == 0o777 & ~umask


def test_sequence_reads_back_what_was_written(tmp_path: Path) -> None:
    hm = make_sequence(tmp_path / "00", frames=4, points=60)
    seq = Sequence(hm.root)
    assert len(seq) == 4 and seq.name == "00"
    assert seq.poses is not None
    np.testing.assert_allclose(seq.poses, hm.poses_lidar, atol=1e-7)
    np.testing.assert_allclose(seq.tr, hm.tr, atol=1e-12)
    assert seq.point_count(2) == 60
    np.testing.assert_array_equal(seq.scan(2), hm.scans[2])
    assert hm.labels is not None
    labels = seq.labels(1)
    assert labels is not None
    np.testing.assert_array_equal(labels, hm.labels[1])


def test_write_sequence_without_labels(tmp_path: Path) -> None:
    hm = make_sequence(tmp_path / "00", frames=2, points=20, labeled=False)
    assert not (hm.root / "labels").exists()
    seq = Sequence(hm.root)
    assert seq.labels(0) is None
    w = seq.window(1, 1, 0)
    assert w.labels is None and not w.labeled.any()


@pytest.mark.parametrize(("past", "future"), [(0, 0), (1, 1), (2, 2), (3, 0), (2, 3)])
def test_static_world_point_lands_on_same_reference_coordinates(
    tmp_path: Path, past: int, future: int
) -> None:
    hm = make_sequence(tmp_path / "00", frames=6, points=200)
    seq = Sequence(hm.root)
    n_pts = len(hm.world)
    for ref in range(len(seq)):
        w = seq.window(ref, past, future)
        inv_ref = np.linalg.inv(hm.poses_lidar[ref])
        expected = hm.world @ inv_ref[:3, :3].T + inv_ref[:3, 3]
        frames = seq.window_frames(ref, past, future)
        assert len(w.points) == n_pts * len(frames)
        for f in frames:
            sel = w.frame == f
            assert sel.sum() == n_pts
            np.testing.assert_array_equal(w.t[sel], f - ref)
            # scan point k is world point k, so each frame must land on the same coordinates
            err = np.abs(w.points[sel, :3].astype(np.float64) - expected).max()
            assert err < 1e-4, (ref, f, err)
            np.testing.assert_array_equal(w.points[sel, 3], hm.scans[f][:, 3])


def test_window_layout_clipping_and_labels(tmp_path: Path) -> None:
    hm = make_sequence(tmp_path / "00", frames=5, points=30)
    seq = Sequence(hm.root)
    # clipped at both ends, never dropped; reference frame first, then past, then future
    assert seq.window_frames(0, 2, 2) == [0, 1, 2]
    assert seq.window_frames(4, 2, 2) == [4, 2, 3]
    assert seq.window_frames(2, 1, 1) == [2, 1, 3]
    w = seq.window(0, 2, 2)
    assert w.reference == 0
    assert w.points.dtype == np.float32 and w.t.dtype == np.int16 and w.frame.dtype == np.int32
    assert w.t.tolist() == [0] * 30 + [1] * 30 + [2] * 30
    assert w.reference_mask.sum() == 30
    np.testing.assert_array_equal(w.points[:30], hm.scans[0])
    assert w.labels is not None and w.labeled.all()
    assert hm.labels is not None
    np.testing.assert_array_equal(w.labels[30:60], hm.labels[1])
    with pytest.raises(IndexError):
        seq.window(5)
    with pytest.raises(ValueError, match="past and future must be >= 0"):
        seq.window(2, -1, 0)


def test_window_with_some_unlabeled_frames(tmp_path: Path) -> None:
    hm = make_sequence(tmp_path / "00", frames=3, points=10)
    (hm.root / "labels" / "000002.label").unlink()
    w = Sequence(hm.root).window(1, 1, 1)
    assert w.labels is not None
    assert w.labeled[w.frame == 2].sum() == 0 and w.labeled[w.frame != 2].all()
    assert (w.labels[w.frame == 2] == 0).all()


def test_window_refuses_mismatched_labels(tmp_path: Path) -> None:
    hm = make_sequence(tmp_path / "00", frames=3, points=10)
    write_label(hm.root / "labels" / "000001.label", np.zeros(9, np.uint32))
    seq = Sequence(hm.root)
    with pytest.raises(LabelCountError, match=r"000001\.label: 9 labels for 10 points"):
        seq.window(0, 0, 1)
    seq.window(2, 0, 0)  # frames that are fine still work


def test_window_needs_poses_for_several_frames(tmp_path: Path) -> None:
    hm = make_sequence(tmp_path / "00", frames=3, points=10)
    (hm.root / "poses.txt").unlink()
    seq = Sequence(hm.root)
    assert seq.poses is None
    assert len(seq.window(1).points) == 10
    with pytest.raises(LayoutError, match=r"poses\.txt: needed for multi-frame windows"):
        seq.window(1, 1, 0)


def test_pose_count_mismatch_is_not_truncated(tmp_path: Path) -> None:
    hm = make_sequence(tmp_path / "00", frames=3, points=10)
    lines = (hm.root / "poses.txt").read_text().splitlines()
    (hm.root / "poses.txt").write_text("\n".join(lines[:2]) + "\n")
    with pytest.raises(PoseCountError, match=r"poses\.txt: 2 poses for 3 scans"):
        _ = Sequence(hm.root).poses


def test_frames_in_numeric_order(tmp_path: Path) -> None:
    hm = make_sequence(tmp_path / "00", frames=2, points=4)
    vel = hm.root / "velodyne"
    (vel / "000000.bin").rename(vel / "9.bin")
    (vel / "000001.bin").rename(vel / "10.bin")
    assert Sequence(hm.root).frame_names == ["9", "10"]


def test_find_sequences(tmp_path: Path) -> None:
    for name in ("00", "01"):
        make_sequence(tmp_path / "sequences" / name, frames=2, points=4)
    (tmp_path / "sequences" / "README").write_text("not a sequence")
    assert [s.name for s in find_sequences(tmp_path)] == ["00", "01"]
    assert [s.name for s in find_sequences(tmp_path / "sequences" / "01")] == ["01"]
    with pytest.raises(LayoutError, match="no sequences found"):
        find_sequences(tmp_path / "sequences" / "00" / "velodyne")


def _arrays(n: int = 3, pts: int = 5) -> dict[str, object]:
    rng = np.random.default_rng(0)
    return {
        "scans": [rng.normal(size=(pts, 4)).astype(np.float32) for _ in range(n)],
        "labels": [np.full(pts, 40, np.uint32) for _ in range(n)],
        "poses_lidar": np.tile(np.eye(4), (n, 1, 1)),
        "tr": example_tr(),
        "times": np.arange(n) * 0.1,
    }


@pytest.mark.parametrize(
    ("change", "error", "match"),
    [
        (
            {"labels": [np.zeros(5, np.uint32)] * 2 + [np.zeros(4, np.uint32)]},
            LabelCountError,
            r"labels/000002\.label: 4 labels for 5 points",
        ),
        ({"poses_lidar": np.tile(np.eye(4), (2, 1, 1))}, PoseCountError, r"poses\.txt"),
        (
            {"poses_lidar": np.tile(np.diag([2.0, 1, 1, 1]), (3, 1, 1))},
            NonRigidPoseError,
            r"poses\.txt: pose 0",
        ),
        ({"tr": np.diag([1.0, 1, 1, 2])}, NonRigidPoseError, r"calib\.txt: Tr 0"),
        ({"times": np.zeros(4)}, TimesCountError, r"times\.txt: 4 times for 3 scans"),
        (
            {"scans": [np.full((5, 4), np.nan, np.float32)] * 3},
            NonFiniteError,
            r"velodyne/000000\.bin: point 0",
        ),
    ],
)
def test_write_sequence_checks_everything_first(
    tmp_path: Path, change: dict[str, object], error: type[Exception], match: str
) -> None:
    args = _arrays() | change
    with pytest.raises(error, match=match):
        write_sequence(tmp_path / "seq", **args)  # type: ignore[arg-type]
    assert list(tmp_path.iterdir()) == []  # nothing half-written


def test_write_sequence_into_existing_folder(tmp_path: Path) -> None:
    (tmp_path / "seq").mkdir()
    (tmp_path / "seq" / "README").write_text("kept")
    write_sequence(tmp_path / "seq", **_arrays())  # type: ignore[arg-type]
    assert len(Sequence(tmp_path / "seq")) == 3
    assert (tmp_path / "seq" / "README").read_text() == "kept"
    with pytest.raises(LayoutError, match=r"seq/velodyne: already holds frames"):
        write_sequence(tmp_path / "seq", **_arrays(n=2))  # type: ignore[arg-type]
    assert len(Sequence(tmp_path / "seq")) == 3
