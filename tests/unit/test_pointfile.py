"""PCD and PLY single scans: round trips with and without labels, foreign field names, errors."""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from plyfile import PlyData, PlyElement

from models.errors import LabelCountError, ScanSizeError, UnreadableFileError
from models.formats.pointfile import read_pcd, read_ply, read_scan, write_pcd, write_ply
from models.formats.semantickitti import write_bin, write_label


def _scan(n: int = 300) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(3)
    pts = (rng.normal(size=(n, 4)) * [30, 30, 2, 0.3]).astype(np.float32)
    labels = (rng.choice([10, 40, 50, 252], n) | (rng.integers(0, 9, n) << 16)).astype(np.uint32)
    return pts, labels


@pytest.mark.parametrize("encoding", ["binary", "ascii", "binary_compressed"])
@pytest.mark.parametrize("with_labels", [True, False])
def test_pcd_round_trip(tmp_path: Path, encoding: str, with_labels: bool) -> None:
    pts, labels = _scan()
    path = tmp_path / "scan.pcd"
    write_pcd(path, pts, labels if with_labels else None, encoding=encoding)  # type: ignore[arg-type]
    header = path.read_bytes()[:200].decode("ascii", "replace")
    assert "FIELDS x y z intensity" + (" label" if with_labels else "") in header
    back, back_labels = read_pcd(path)
    assert back.dtype == np.float32 and back.shape == pts.shape
    np.testing.assert_array_equal(back, pts)
    if with_labels:
        assert back_labels is not None and back_labels.dtype == np.uint32
        np.testing.assert_array_equal(back_labels, labels)
    else:
        assert back_labels is None


@pytest.mark.parametrize("binary", [True, False])
@pytest.mark.parametrize("with_labels", [True, False])
def test_ply_round_trip(tmp_path: Path, binary: bool, with_labels: bool) -> None:
    pts, labels = _scan()
    path = tmp_path / "scan.ply"
    write_ply(path, pts, labels if with_labels else None, binary=binary)
    ply = PlyData.read(str(path))
    assert ply.text is (not binary)
    back, back_labels = read_ply(path)
    np.testing.assert_allclose(back, pts, rtol=1e-6 if not binary else 0)
    if with_labels:
        assert back_labels is not None
        np.testing.assert_array_equal(back_labels, labels)
    else:
        assert back_labels is None


def test_ply_from_other_tools_field_names(tmp_path: Path) -> None:
    # e.g. CloudCompare: double coordinates, scalar_Intensity, float scalar_label
    rec = np.zeros(
        4,
        dtype=[
            ("x", "<f8"),
            ("y", "<f8"),
            ("z", "<f8"),
            ("scalar_Intensity", "<f4"),
            ("scalar_label", "<f4"),
        ],
    )
    rec["x"] = [1, 2, 3, 4]
    rec["scalar_Intensity"] = [0.5, 0.25, 0, 1]
    rec["scalar_label"] = [40, 40, 10, 0]
    PlyData([PlyElement.describe(rec, "vertex")]).write(str(tmp_path / "cc.ply"))
    pts, labels = read_ply(tmp_path / "cc.ply")
    np.testing.assert_array_equal(pts[:, 0], [1, 2, 3, 4])
    np.testing.assert_array_equal(pts[:, 3], [0.5, 0.25, 0, 1])
    assert labels is not None and labels.tolist() == [40, 40, 10, 0]


def test_ply_without_intensity_reads_zero(tmp_path: Path) -> None:
    rec = np.zeros(2, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4")])
    rec["z"] = [1, 2]
    PlyData([PlyElement.describe(rec, "vertex")], text=True).write(str(tmp_path / "xyz.ply"))
    pts, labels = read_ply(tmp_path / "xyz.ply")
    assert pts.shape == (2, 4) and labels is None
    np.testing.assert_array_equal(pts[:, 3], [0, 0])


@pytest.mark.parametrize(
    ("name", "content", "reason"),
    [
        ("garbage.pcd", b"\x00\x01 not a pcd\n", "not a valid PCD file"),
        ("truncated.pcd", None, "header declares 50 points, data holds 45"),
        ("garbage.ply", b"hello\n", "not a valid PLY file"),
        (
            "short.ply",
            b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\n"
            b"property float y\nproperty float z\nend_header\n1 2 3\n",
            "not a valid PLY file",
        ),
        (
            "noxyz.ply",
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float a\nend_header\n1\n",
            "no x, y, z fields",
        ),
        (
            "floatlab.ply",
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n"
            b"property float y\nproperty float z\nproperty float label\n"
            b"end_header\n1 2 3 4.5\n",
            "non-integer",
        ),
    ],
)
def test_malformed_point_files_raise_unreadable(
    tmp_path: Path, name: str, content: bytes | None, reason: str
) -> None:
    path = tmp_path / name
    if content is None:  # a real header whose binary payload was cut off
        pts, labels = _scan(50)
        write_pcd(path, pts, labels)
        path.write_bytes(path.read_bytes()[:-100])
    else:
        path.write_bytes(content)
    with pytest.raises(UnreadableFileError) as err:
        read_scan(path)
    assert str(err.value).startswith(f"{path}: ")
    assert reason in str(err.value)
    assert "\n" not in str(err.value)


def test_missing_file_and_unknown_suffix(tmp_path: Path) -> None:
    with pytest.raises(UnreadableFileError, match=r"nope\.pcd: cannot read PCD"):
        read_pcd(tmp_path / "nope.pcd")
    (tmp_path / "x.xyz").write_text("1 2 3\n")
    with pytest.raises(UnreadableFileError, match=r"x\.xyz: unknown scan format"):
        read_scan(tmp_path / "x.xyz")


def test_writers_reject_bad_shapes_and_leave_nothing(tmp_path: Path) -> None:
    pts, labels = _scan(10)
    with pytest.raises(ScanSizeError, match=r"a\.pcd: points must have shape"):
        write_pcd(tmp_path / "a.pcd", pts[:, :3])
    with pytest.raises(LabelCountError, match=r"b\.ply: 9 labels for 10 points"):
        write_ply(tmp_path / "b.ply", pts, labels[:9])
    assert list(tmp_path.iterdir()) == []


def test_read_scan_bin_uses_sibling_label(tmp_path: Path) -> None:
    pts, labels = _scan(20)
    write_bin(tmp_path / "velodyne" / "000003.bin", pts)
    got, got_labels = read_scan(tmp_path / "velodyne" / "000003.bin")
    assert got_labels is None
    write_label(tmp_path / "labels" / "000003.label", labels)
    got, got_labels = read_scan(tmp_path / "velodyne" / "000003.bin")
    np.testing.assert_array_equal(got, pts)
    assert got_labels is not None
    np.testing.assert_array_equal(got_labels, labels)


@settings(max_examples=25, deadline=None)
@given(
    n=st.integers(0, 40),
    seed=st.integers(0, 2**31 - 1),
    fmt=st.sampled_from(["pcd-binary", "pcd-ascii", "pcd-binary_compressed", "ply-bin", "ply-txt"]),
    with_labels=st.booleans(),
)
def test_any_scan_round_trips(n: int, seed: int, fmt: str, with_labels: bool) -> None:
    rng = np.random.default_rng(seed)
    pts = (rng.normal(size=(n, 4)) * rng.choice([1e-3, 1.0, 150.0])).astype(np.float32)
    labels = rng.integers(0, 2**32, n, dtype=np.uint64).astype(np.uint32) if with_labels else None
    with tempfile.TemporaryDirectory() as d:
        kind, _, variant = fmt.partition("-")
        path = Path(d) / f"scan.{kind}"
        if kind == "pcd":
            write_pcd(path, pts, labels, encoding=variant)  # type: ignore[arg-type]
        else:
            write_ply(path, pts, labels, binary=variant == "bin")
        back, back_labels = read_scan(path)
    # ascii writers print shortest round-trip reprs, so every variant is exact
    np.testing.assert_array_equal(back, pts)
    if labels is None:
        assert back_labels is None
    else:
        assert back_labels is not None
        np.testing.assert_array_equal(back_labels, labels)
