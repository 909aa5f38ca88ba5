"""KITTI label_2 files in the camera frame: KITTI's conventions, round trips, image boxes."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from models.errors import DataError
from models.formats.boxes import Box3D
from models.formats.kitti_labels import (
    parse_kitti_line,
    read_kitti_labels,
    to_kitti_line,
    write_kitti_labels,
)
from models.sequence import default_calib
from models.synth.generate import TR_LIDAR_TO_CAMERA as TR

CAR = Box3D("Car", (12.0, -3.0, -0.9), (4.2, 1.8, 1.5), 0.4, score=0.75, occluded=1)


def test_camera_frame_follows_kitti_conventions() -> None:
    f = to_kitti_line(CAR, TR).split()
    assert len(f) == 16
    h, w, length = (float(v) for v in f[8:11])
    assert (h, w, length) == pytest.approx((1.5, 1.8, 4.2))
    x, y, z = (float(v) for v in f[11:14])
    # camera x = -lidar y, y = -lidar z (down) of the *bottom* centre, z = lidar x (+ offsets)
    assert (x, y, z) == pytest.approx((3.0, 0.9 + 0.75 - 0.08, 12.0 - 0.27))
    ry = float(f[14])
    assert ry == pytest.approx(-0.4 - math.pi / 2)  # the usual -yaw - pi/2 for this rig
    assert float(f[3]) == pytest.approx(ry - math.atan2(x, z), abs=1e-6)  # alpha
    assert float(f[15]) == pytest.approx(0.75)
    assert [float(v) for v in f[4:8]] == [-1.0] * 4  # no projection given: no image box


@pytest.mark.parametrize("seed", [0, 1])
def test_round_trip_through_any_rigid_tr(seed: int, tmp_path: Path) -> None:
    rng = np.random.default_rng(seed)
    tr = np.eye(4)
    # any turn of the LiDAR about its up axis, and any offset, keeps the ground level
    tr[:3, :3] = TR[:3, :3] @ Rotation.from_euler("z", rng.uniform(-3, 3)).as_matrix()
    tr[:3, 3] = rng.normal(0, 0.5, 3)
    boxes = [
        Box3D(
            "Pedestrian",
            tuple(rng.uniform(-20, 20, 3)),
            (0.6, 0.5, 1.7),  # type: ignore[arg-type]
            float(rng.uniform(-math.pi, math.pi)),
            score=float(rng.uniform()),
        )
        for _ in range(20)
    ]
    path = tmp_path / "label_2" / "000000.txt"
    write_kitti_labels(path, boxes, tr)
    back = read_kitti_labels(path, tr)
    for a, b in zip(boxes, back, strict=True):
        np.testing.assert_allclose(a.center, b.center, atol=1e-5)
        np.testing.assert_allclose(a.size, b.size, atol=1e-6)
        assert math.cos(a.yaw - b.yaw) == pytest.approx(1.0, abs=1e-9)
        assert b.score == pytest.approx(a.score, abs=1e-6)


def test_image_box_from_the_projection() -> None:
    p2 = default_calib(TR)["P2"]
    f = [float(v) for v in to_kitti_line(CAR, TR, p2).split()[4:8]]
    assert 0 <= f[0] < f[2] <= 1241 and 0 <= f[1] < f[3] <= 374
    # about focal * h / depth tall, the height KITTI's difficulty uses
    assert f[3] - f[1] == pytest.approx(p2[1, 1] * 1.5 / 11, rel=0.25)
    behind = Box3D("Car", (-12.0, 0.0, -0.9), (4.2, 1.8, 1.5), 0.0)
    assert to_kitti_line(behind, TR, p2).split()[4:8] == ["-1.00"] * 4


def test_fifteen_fields_read_with_score_one_and_errors_name_the_line(tmp_path: Path) -> None:
    line = " ".join(to_kitti_line(CAR, TR).split()[:15])
    assert parse_kitti_line(line, TR).score == 1.0
    path = tmp_path / "000001.txt"
    path.write_text(line + "\n\n" + line.replace("1.500000", "x") + "\n")
    with pytest.raises(DataError, match=r"000001.txt: line 3: not a number"):
        read_kitti_labels(path, TR)
    path.write_text("Car 0 0\n")
    with pytest.raises(DataError, match="line 1: expected 15 or 16 fields, got 3"):
        read_kitti_labels(path, TR)
