"""KITTI-style per-frame box files: round trip, documented field order, errors, geometry."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from models.errors import DataError, UnreadableFileError
from models.formats.boxes import (
    Box3D,
    boxes_to_arrays,
    parse_line,
    points_in_box,
    read_boxes,
    write_boxes,
)

BOXES = [
    Box3D("Car", (12.5, -3.25, -0.9), (4.2, 1.8, 1.5), 0.3, track_id=7),
    Box3D("Pedestrian", (-4.0, 6.0, -0.8), (0.5, 0.5, 1.75), -2.9, track_id=12, score=0.625),
    Box3D("Truck", (30.0, 3.5, 0.0), (8.0, 2.5, 3.2), math.pi - 1e-3, track_id=3, occluded=1),
]


def test_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "boxes" / "000000.txt"
    write_boxes(path, BOXES)
    back = read_boxes(path)
    assert len(back) == len(BOXES)
    for a, b in zip(BOXES, back, strict=True):
        assert (a.type, a.track_id, a.occluded) == (b.type, b.track_id, b.occluded)
        np.testing.assert_allclose(a.center, b.center, atol=1e-6)
        np.testing.assert_allclose(a.size, b.size, atol=1e-6)
        assert a.yaw == pytest.approx(b.yaw, abs=1e-6)
        assert a.score == pytest.approx(b.score, abs=1e-6)


def test_field_order_is_kitti_plus_score_and_track(tmp_path: Path) -> None:
    path = tmp_path / "b.txt"
    write_boxes(path, BOXES[:1])
    fields = path.read_text().split()
    assert len(fields) == 17
    assert fields[0] == "Car"
    assert [float(v) for v in fields[4:8]] == [-1.0] * 4  # no camera: no 2D box
    assert [float(v) for v in fields[8:11]] == pytest.approx([1.5, 1.8, 4.2])  # h w l
    assert [float(v) for v in fields[11:14]] == pytest.approx([12.5, -3.25, -0.9])  # x y z
    assert float(fields[14]) == pytest.approx(0.3)
    assert float(fields[3]) == pytest.approx(0.3 - math.atan2(-3.25, 12.5), abs=1e-6)  # alpha
    assert int(fields[16]) == 7


def test_empty_file_is_no_boxes(tmp_path: Path) -> None:
    path = tmp_path / "e.txt"
    write_boxes(path, [])
    assert path.read_text() == ""
    assert read_boxes(path) == []


@pytest.mark.parametrize(
    ("line", "reason"),
    [
        ("Car 0 3 0 -1 -1 -1 -1 1.5 1.8 4.2 1 2 3 0.1 1.0", "expected 17 or 20 fields"),
        ("Car 0 3 0 -1 -1 -1 -1 1.5 1.8 x 1 2 3 0.1 1.0 4", "not a number"),
        ("Car 0 3.5 0 -1 -1 -1 -1 1.5 1.8 4 1 2 3 0.1 1.0 4", "not a number"),
        ("Car 0 3 0 -1 -1 -1 -1 1.5 1.8 nan 1 2 3 0.1 1.0 4", "NaN"),
        ("Car 0 3 0 -1 -1 -1 -1 -1.5 1.8 4 1 2 3 0.1 1.0 4", "negative"),
    ],
)
def test_bad_lines_name_file_and_line(tmp_path: Path, line: str, reason: str) -> None:
    path = tmp_path / "bad.txt"
    path.write_text(BOXES[0].to_line() + "\n\n" + line + "\n")
    with pytest.raises(DataError) as err:
        read_boxes(path)
    assert str(err.value).startswith(str(path))
    assert "line 3" in str(err.value) and reason in str(err.value)


def test_missing_file_is_unreadable(tmp_path: Path) -> None:
    with pytest.raises(UnreadableFileError, match=r"nope\.txt"):
        read_boxes(tmp_path / "nope.txt")


def test_type_must_be_one_word() -> None:
    with pytest.raises(ValueError, match="one word"):
        Box3D("Big car", (0, 0, 0), (1, 1, 1), 0.0).to_line()
    assert parse_line(BOXES[1].to_line()).type == "Pedestrian"


def test_points_in_rotated_box() -> None:
    box = Box3D("Car", (10.0, 5.0, 1.0), (4.0, 2.0, 2.0), math.pi / 2)  # long axis along +y
    pts = np.array(
        [
            [10.0, 6.9, 1.0],  # inside, near the front face
            [11.5, 5.0, 1.0],  # beyond the half width (1.0) across the heading
            [10.0, 5.0, 2.05],  # above the roof
            [10.9, 3.1, 0.1],  # inside corner
        ]
    )
    assert points_in_box(pts, box).tolist() == [True, False, False, True]
    assert points_in_box(pts, box, margin=0.2).tolist() == [False, False, False, False]
    assert points_in_box(pts, box, margin=-0.6).tolist() == [True, True, True, True]


def test_boxes_to_arrays() -> None:
    arr = boxes_to_arrays(BOXES)
    assert arr.center.shape == (3, 3) and arr.size.shape == (3, 3)
    assert arr.track_id.tolist() == [7, 12, 3]
    assert arr.type == ["Car", "Pedestrian", "Truck"]
    empty = boxes_to_arrays([])
    assert empty.center.shape == (0, 3) and empty.yaw.shape == (0,)


def test_support_fields_round_trip_and_stay_optional(tmp_path: Path) -> None:
    from models.formats.boxes import BoxSupport

    pl = Box3D(
        "Car", (5.0, 1.0, -0.8), (4.0, 1.8, 1.5), 0.2, score=0.8, support=BoxSupport(3, 0.25, 0.05)
    )
    path = tmp_path / "b.txt"
    write_boxes(path, [pl, BOXES[0]])
    lines = path.read_text().splitlines()
    assert [len(ln.split()) for ln in lines] == [20, 17]
    assert lines[0].split()[17:] == ["3", "0.250000", "0.050000"]
    back = read_boxes(path)
    assert back[0].support == BoxSupport(3, 0.25, 0.05)
    assert back[1].support is None
    for bad, why in (("-1 0.1 0.1", "negative"), ("2 nan 0.1", "NaN"), ("2 0.1", "fields")):
        path.write_text(" ".join(BOXES[0].to_line().split() + bad.split()) + "\n")
        with pytest.raises(DataError, match=f"line 1: .*{why}"):
            read_boxes(path)
