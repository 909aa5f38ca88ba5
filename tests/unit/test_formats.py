"""SemanticKITTI formats and class maps: round trips, exact text layout, hand-made Tr case."""

from __future__ import annotations

import os
import re
import stat
from pathlib import Path

import numpy as np
import pytest

from models.atomic import atomic_open
from models.classmap import ClassMap
from models.errors import (
    CalibrationError,
    DataError,
    LabelCountError,
    NonFiniteError,
    ScanSizeError,
    UnknownLabelError,
    UnreadableFileError,
)
from models.formats.semantickitti import (
    camera_to_lidar_poses,
    join_label,
    lidar_to_camera_poses,
    read_bin,
    read_calib,
    read_label,
    read_poses,
    read_times,
    read_tr,
    split_label,
    write_bin,
    write_calib,
    write_label,
    write_poses,
    write_times,
)
from tests.support.lidar import REAL_CALIB, REAL_POSES, example_tr, rigid, rot_z

E_FLOAT = re.compile(r"^-?\d\.\d+e[+-]\d\d$")


# ---------------------------------------------------------------------------- scans / labels
def test_bin_round_trip_is_memory_mapped(tmp_path: Path) -> None:
    pts = np.random.default_rng(0).normal(size=(257, 4)).astype(np.float32)
    write_bin(tmp_path / "000000.bin", pts)
    assert (tmp_path / "000000.bin").stat().st_size == 257 * 16
    back = read_bin(tmp_path / "000000.bin")
    assert isinstance(back, np.memmap)
    assert back.dtype == np.float32 and back.shape == (257, 4)
    np.testing.assert_array_equal(back, pts)
    # byte layout is plain little-endian float32 x,y,z,i like np.fromfile in the official API
    np.testing.assert_array_equal(np.fromfile(tmp_path / "000000.bin", "<f4").reshape(-1, 4), pts)


def test_bin_empty_and_finite_check(tmp_path: Path) -> None:
    write_bin(tmp_path / "e.bin", np.zeros((0, 4)))
    assert read_bin(tmp_path / "e.bin").shape == (0, 4)
    pts = np.zeros((3, 4), np.float32)
    pts[2, 1] = np.inf
    write_bin(tmp_path / "inf.bin", pts)
    with pytest.raises(NonFiniteError, match=r"inf\.bin: point 2"):
        read_bin(tmp_path / "inf.bin", check_finite=True)


def test_label_round_trip_keeps_instance_bits(tmp_path: Path) -> None:
    sem = np.array([0, 10, 40, 252, 259, 65535], np.uint32)
    inst = np.array([0, 1, 0, 42, 65535, 3], np.uint32)
    raw = join_label(sem, inst)
    assert raw[3] == 252 | (42 << 16)
    write_label(tmp_path / "000000.label", raw)
    assert (tmp_path / "000000.label").stat().st_size == 4 * len(raw)
    back = read_label(tmp_path / "000000.label")
    assert back.dtype == np.uint32
    np.testing.assert_array_equal(back, raw)
    s, i = split_label(back)
    np.testing.assert_array_equal(s, sem)
    np.testing.assert_array_equal(i, inst)


# ---------------------------------------------------------------------------- poses / calib / times
def test_poses_round_trip_and_text_layout(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    poses = np.stack([rigid(rot_z(a), rng.normal(size=3) * 50) for a in rng.uniform(-3, 3, 6)])
    write_poses(tmp_path / "poses.txt", poses)
    lines = (tmp_path / "poses.txt").read_text().splitlines()
    assert len(lines) == 6
    for line in lines:
        fields = line.split(" ")
        assert len(fields) == 12 and all(E_FLOAT.match(f) for f in fields), line
    np.testing.assert_allclose(read_poses(tmp_path / "poses.txt"), poses, atol=1e-7)


def test_read_real_layout_poses_and_calib(tmp_path: Path) -> None:
    (tmp_path / "poses.txt").write_text(REAL_POSES)
    (tmp_path / "calib.txt").write_text(REAL_CALIB)
    poses = read_poses(tmp_path / "poses.txt")
    assert poses.shape == (2, 4, 4)
    assert poses[1, 2, 3] == pytest.approx(0.8586941)
    np.testing.assert_array_equal(poses[:, 3], [[0, 0, 0, 1]] * 2)
    calib = read_calib(tmp_path / "calib.txt")
    assert list(calib) == ["P0", "P1", "P2", "P3", "Tr"]
    tr = read_tr(tmp_path / "calib.txt")
    assert tr[0, 1] == pytest.approx(-0.9999672484946)
    assert tr[2, 3] == pytest.approx(-0.2921968648686)
    np.testing.assert_array_equal(tr[3], [0, 0, 0, 1])


def test_calib_round_trip_and_missing_tr(tmp_path: Path) -> None:
    tr = example_tr()
    p0 = np.eye(4)
    p0[:3, :3] = [[718.856, 0, 607.1928], [0, 718.856, 185.2157], [0, 0, 1]]
    write_calib(tmp_path / "calib.txt", {"P0": p0, "Tr": tr})
    text = (tmp_path / "calib.txt").read_text().splitlines()
    assert [t.split(":")[0] for t in text] == ["P0", "Tr"]
    assert all(len(t.split(":")[1].split()) == 12 for t in text)
    np.testing.assert_allclose(read_tr(tmp_path / "calib.txt"), tr, atol=1e-12)
    write_calib(tmp_path / "no_tr.txt", {"P0": p0})
    with pytest.raises(CalibrationError, match=r"no_tr\.txt: no 'Tr:' line"):
        read_tr(tmp_path / "no_tr.txt")


def test_times_round_trip_and_layout(tmp_path: Path) -> None:
    times = np.arange(12) * 0.1036 + 1e-3
    write_times(tmp_path / "times.txt", times)
    lines = (tmp_path / "times.txt").read_text().splitlines()
    assert len(lines) == 12 and all(E_FLOAT.match(x) for x in lines)
    np.testing.assert_allclose(read_times(tmp_path / "times.txt"), times, rtol=1e-6)
    # epoch timestamps keep their 0.1 s steps to the microsecond (7 digits: all one value)
    epoch = 1.7e9 + np.arange(4) * 0.1
    write_times(tmp_path / "epoch.txt", epoch)
    np.testing.assert_allclose(np.diff(read_times(tmp_path / "epoch.txt")), 0.1, atol=1e-6)
    (tmp_path / "bad.txt").write_text("0.0\n0.1 0.2\n")
    with pytest.raises(DataError, match=r"bad\.txt: line 2"):
        read_times(tmp_path / "bad.txt")


def test_poses_through_tr_hand_made_case() -> None:
    # Tr = the KITTI axis swap: LiDAR x (forward) -> camera z, LiDAR y (left) -> camera -x,
    # LiDAR z (up) -> camera -y; plus an offset that must cancel out of relative poses.
    tr = rigid(np.array([[0.0, -1, 0], [0, 0, -1], [1, 0, 0]]), [0.1, -0.2, 0.3])
    # LiDAR pose: 2 m forward and a +90 deg yaw (left turn).
    p_lidar = rigid(rot_z(np.pi / 2), [2.0, 0.0, 0.0])
    p_cam = lidar_to_camera_poses(p_lidar[None], tr)[0]
    # By hand: forward 2 m is camera +z; yaw about LiDAR up is rotation about camera -y,
    # which maps camera x -> z, y -> y, z -> -x. The translation picks up (I - R_cam) t_tr.
    r_cam = np.array([[0.0, 0, -1], [0, 1, 0], [1, 0, 0]])
    t_tr = np.array([0.1, -0.2, 0.3])
    expected = rigid(r_cam, np.array([0.0, 0.0, 2.0]) + t_tr - r_cam @ t_tr)
    np.testing.assert_allclose(p_cam, expected, atol=1e-12)
    np.testing.assert_allclose(camera_to_lidar_poses(p_cam[None], tr)[0], p_lidar, atol=1e-12)


# ---------------------------------------------------------------------------- class maps
@pytest.mark.parametrize("name", ["semantic-kitti", "semantic-kitti-all"])
def test_classmap_yaml_round_trip(name: str, tmp_path: Path) -> None:
    cmap = ClassMap.builtin(name)
    (tmp_path / "mine.yaml").write_text(cmap.to_yaml())
    back = ClassMap.load(tmp_path / "mine.yaml")
    assert back.labels == cmap.labels
    assert back.learning_map == cmap.learning_map
    assert back.learning_map_inv == cmap.learning_map_inv
    assert back.ignore == cmap.ignore
    assert back.color_map == cmap.color_map
    assert ClassMap.resolve(str(tmp_path / "mine.yaml")).learning_map == cmap.learning_map


def test_builtin_maps_have_official_shape() -> None:
    sk = ClassMap.builtin("semantic-kitti")
    assert sk.num_classes == 20 and sk.class_names[1] == "car" and 0 in sk.ignore
    assert sk.labels[252] == "moving-car"
    assert ClassMap.builtin("semantic-kitti-all").num_classes == 26


def test_raw_to_train_and_back() -> None:
    sk = ClassMap.builtin("semantic-kitti")
    raw = join_label(np.array([10, 252, 40, 48, 0, 1]), np.array([5, 9, 0, 0, 0, 0]))
    train = sk.to_train(raw)
    # moving-car folds into car (1) in the single-scan map; instance bits are ignored
    np.testing.assert_array_equal(train, [1, 1, 9, 11, 0, 0])
    np.testing.assert_array_equal(sk.to_raw(train), [10, 10, 40, 48, 0, 0])
    every = np.arange(sk.num_classes)
    np.testing.assert_array_equal(sk.to_train(sk.to_raw(every)), every)
    multi = ClassMap.builtin("semantic-kitti-all")
    moving = multi.to_train(np.array([252, 259], np.uint32))
    np.testing.assert_array_equal(multi.to_raw(moving), [252, 259])


def test_unknown_raw_id_names_file() -> None:
    with pytest.raises(UnknownLabelError, match=r"frame7\.label: label ids \[7\]"):
        ClassMap.builtin().to_train(np.array([10, 7], np.uint32), path="frame7.label")


def test_bad_class_map_yaml_names_file(tmp_path: Path) -> None:
    (tmp_path / "bad.yaml").write_text("labels: {0: unlabeled}\n")
    with pytest.raises(DataError, match=r"bad\.yaml: class map lacks required keys"):
        ClassMap.load(tmp_path / "bad.yaml")


def test_bad_sizes_and_paths_name_the_file(tmp_path: Path) -> None:
    (tmp_path / "a.label").write_bytes(b"\x00" * 7)
    with pytest.raises(LabelCountError, match=r"a\.label: size 7 bytes is not a multiple of 4"):
        read_label(tmp_path / "a.label")
    (tmp_path / "a.bin").write_bytes(b"\x00" * 20)
    with pytest.raises(ScanSizeError, match=r"a\.bin: size 20 bytes is not a multiple of 16"):
        read_bin(tmp_path / "a.bin")
    (tmp_path / "dir.bin").mkdir()
    with pytest.raises(UnreadableFileError, match=r"dir\.bin: cannot read scan"):
        read_bin(tmp_path / "dir.bin")
    with pytest.raises(UnreadableFileError, match=r"gone\.bin: cannot read scan"):
        read_bin(tmp_path / "gone.bin")
    (tmp_path / "poses.txt").write_bytes(b"\xff\xfe\x00binary")
    with pytest.raises(UnreadableFileError, match=r"poses\.txt: poses is not a text file"):
        read_poses(tmp_path / "poses.txt")


def test_atomic_writes_leave_nothing_on_failure(tmp_path: Path) -> None:
    target = tmp_path / "out" / "000000.bin"
    with pytest.raises(RuntimeError), atomic_open(target) as fh:
        fh.write(b"\x00" * 16)
        raise RuntimeError("crash mid-write")
    assert list((tmp_path / "out").iterdir()) == []
    write_bin(target, np.zeros((1, 4)))
    mode = stat.S_IMODE(target.stat().st_mode)
    umask = os.umask(0o022)
    os.umask(umask)
    assert mode == 0o666 & ~umask  # like open(), not mkstemp's 0600
    with pytest.raises(ValueError), atomic_open(target) as fh:
        fh.write(b"partial")
        raise ValueError("second write fails")
    assert target.read_bytes() == b"\x00" * 16  # old content intact
