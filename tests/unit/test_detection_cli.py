"""``--task detection`` through the real commands: teachers, box pseudo-labels (LiDAR and
KITTI files), a past-only student, prediction and evaluate-boxes on a tiny boxed street."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from app.cli import cli
from models.formats.boxes import Box3D, read_boxes, write_boxes
from models.formats.kitti_labels import read_kitti_labels
from models.formats.semantickitti import read_tr
from models.sequence import write_sequence
from models.synth.generate import TR_LIDAR_TO_CAMERA

RUNNER = CliRunner()
FRAMES = 6
# static objects in the world: x, y, z, length, width, height, yaw, type
OBJECTS = [
    (8.0, 3.0, -0.95, 4.2, 1.8, 1.5, 0.3, "Car"),
    (4.0, -4.0, -0.85, 0.6, 0.6, 1.7, 0.0, "Pedestrian"),
    (-6.0, 2.0, -0.95, 4.0, 1.8, 1.5, -1.2, "Car"),
]
CONFIG = """
batch_size: 1
lr: 0.003
network:
  encoder: {channels: [16], k: 4, voxel_size: 0.4}
  backbone: {extent: 16.0, cell_size: 0.5, channels: [16, 16], point_channels: 16,
             head_channels: 8}
"""


def _scan(rng: np.random.Generator, ego_x: float) -> tuple[np.ndarray, list[Box3D]]:
    """Points filling each object plus a ground plane, and the boxes, in the LiDAR frame of
    an ego at (ego_x, 0) heading +x."""
    pts, boxes = [], []
    for x, y, z, ln, w, h, yaw, kind in OBJECTS:
        u = rng.uniform(-0.5, 0.5, (250, 3)) * (ln, w, h)
        c, s = math.cos(yaw), math.sin(yaw)
        pts.append(
            np.c_[c * u[:, 0] - s * u[:, 1] + x - ego_x, s * u[:, 0] + c * u[:, 1] + y, u[:, 2] + z]
        )
        boxes.append(Box3D(kind, (x - ego_x, y, z), (ln, w, h), yaw, occluded=0))
    ground = np.c_[rng.uniform(-15, 15, (1500, 2)), np.full(1500, -1.7)]
    xyz = np.concatenate([*pts, ground])
    return np.c_[xyz, np.full(len(xyz), 0.4)].astype(np.float32), boxes


def _dataset(root: Path) -> Path:
    rng = np.random.default_rng(0)
    seq = root / "sequences" / "00"
    scans, all_boxes, poses = [], [], []
    for i in range(FRAMES):
        pts, boxes = _scan(rng, 0.5 * i)
        scans.append(pts)
        all_boxes.append(boxes)
        pose = np.eye(4)
        pose[0, 3] = 0.5 * i
        poses.append(pose)
    write_sequence(seq, scans, None, np.stack(poses), TR_LIDAR_TO_CAMERA, np.arange(FRAMES) * 0.1)
    for i, boxes in enumerate(all_boxes):
        write_boxes(seq / "boxes" / f"{i:06d}.txt", boxes)
    return root


def _ok(args: list[str]) -> str:
    res = RUNNER.invoke(cli, args)
    assert res.exit_code == 0, res.output
    return res.stdout


def test_detection_chain(tmp_path: Path) -> None:
    data = _dataset(tmp_path / "data")
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(CONFIG)
    run, pl, st, pr = (tmp_path / n for n in ("run", "pl", "student", "pred"))
    _ok(
        [
            "train-teachers",
            str(data),
            "--task",
            "detection",
            "--out",
            str(run),
            "--ranges",
            "0,1",
            "--labeled-fraction",
            "0.5",
            "--epochs",
            "15",
            "--config",
            str(cfg),
            "--device",
            "cpu",
            "--val",
            str(data),
        ]
    )
    meta = json.loads((run / "run.json").read_text())
    assert meta["task"] == "detection" and [t["window"] for t in meta["teachers"]] == [
        "-0:0",
        "-1:1",
    ]
    assert meta["split"]["labeled"] == {str(data / "sequences" / "00"): [0, 1, 2]}
    assert all(t["val_map_3d_moderate"] is not None for t in meta["teachers"])

    _ok(
        [
            "pseudo-label",
            str(data),
            "--task",
            "detection",
            "--teachers",
            str(run),
            "--out",
            str(pl),
            "--theta",
            "0.1",
            "--device",
            "cpu",
        ]
    )
    manifest = json.loads((pl / "manifest.json").read_text())
    assert manifest["task"] == "detection" and manifest["frames"] == {"00": [3, 4, 5]}
    seq_pl = pl / "sequences" / "00"
    boxes = read_boxes(seq_pl / "boxes" / "000004.txt")
    assert all(b.support is not None and 1 <= b.support.teachers <= 2 for b in boxes)
    kept = [b for b in boxes if b.score >= 0.1]
    kitti = read_kitti_labels(
        seq_pl / "label_2" / "000004.txt", read_tr(data / "sequences" / "00" / "calib.txt")
    )
    assert len(kitti) == len(kept) > 0
    for a, b in zip(kept, kitti, strict=True):
        np.testing.assert_allclose(a.center, b.center, atol=1e-4)

    _ok(
        [
            "train-student",
            str(data),
            "--task",
            "detection",
            "--pseudo-labels",
            str(pl),
            "--out",
            str(st),
            "--window",
            "-1:0",
            "--epochs",
            "5",
            "--config",
            str(cfg),
            "--device",
            "cpu",
        ]
    )
    _ok(
        [
            "predict",
            str(data),
            "--task",
            "detection",
            "--model",
            str(st / "student.pt"),
            "--out",
            str(pr),
            "--device",
            "cpu",
        ]
    )
    assert len(list((pr / "sequences" / "00" / "boxes").glob("*.txt"))) == FRAMES
    assert len(list((pr / "sequences" / "00" / "label_2").glob("*.txt"))) == FRAMES
    out = json.loads(_ok(["evaluate-boxes", str(data), str(pr), "--json"]))
    assert out["frames"] == FRAMES and out["argoverse"]["num_gt"]["Car"] == 2 * FRAMES


def test_detection_errors_are_one_line(tmp_path: Path) -> None:
    data = _dataset(tmp_path / "data")
    (data / "sequences" / "00" / "boxes" / "000001.txt").unlink()
    cases = [
        (
            ["train-teachers", str(data), "--task", "boxes", "--out", str(tmp_path / "r")],
            "--task 'boxes': choose from segmentation, detection",
        ),
        (
            ["train-teachers", str(data), "--task", "detection", "--out", str(tmp_path / "r")],
            "000001.txt: frame is in the labeled set but has no box file",
        ),
        (
            [
                "train-teachers",
                str(data),
                "--task",
                "detection",
                "--class-map",
                "semantic-kitti",
                "--out",
                str(tmp_path / "r"),
            ],
            "--class-map: detection uses the box classes",
        ),
    ]
    for args, message in cases:
        res = RUNNER.invoke(cli, args)
        assert res.exit_code == 2, res.output
        lines = res.stderr.strip().splitlines()
        assert len(lines) == 1 and message in lines[0], lines


@pytest.mark.parametrize("command", ["pseudo-label", "predict"])
def test_segmentation_commands_refuse_a_detector(tmp_path: Path, command: str) -> None:
    from models.checkpoint import save_checkpoint
    from models.detection_training import detection_classmap, detection_network
    from models.networks import NetworkConfig, build_network

    net = detection_network(NetworkConfig())
    ckpt_path = tmp_path / "run" / "teacher-p0-f0.pt"
    from models.checkpoint import Checkpoint

    save_checkpoint(
        ckpt_path, Checkpoint(net, detection_classmap().to_yaml(), build_network(net).state_dict())
    )
    (tmp_path / "run" / "run.json").write_text(
        json.dumps({"teachers": [{"file": ckpt_path.name, "window": "-0:0"}], "split": {}})
    )
    data = _dataset(tmp_path / "data")
    args = (
        [
            "pseudo-label",
            str(data),
            "--teachers",
            str(tmp_path / "run"),
            "--out",
            str(tmp_path / "pl"),
        ]
        if command == "pseudo-label"
        else ["predict", str(data), "--model", str(ckpt_path), "--out", str(tmp_path / "o")]
    )
    res = RUNNER.invoke(cli, [*args, "--device", "cpu"])
    assert res.exit_code == 2, res.output
    assert "is a detector: use it with --task detection" in res.stderr


@pytest.mark.parametrize(("extent", "counted"), [(16.0, True), (3.0, False)])
def test_validation_map_counts_only_boxes_within_the_grid(
    tmp_path: Path, extent: float, counted: bool
) -> None:
    import torch

    from models.box_metrics import CLASSES
    from models.detection_training import DetectionRef, detection_network, validation_metrics
    from models.networks import NetworkConfig, build_network
    from models.networks.config import BackboneConfig

    data = _dataset(tmp_path / "data")  # every object lies 4 to 8.5 m from the sensor
    bb = BackboneConfig(cell_size=0.5, extent=extent, channels=(8,), point_channels=8,
                        head_channels=8)  # fmt: skip
    net = build_network(detection_network(NetworkConfig(backbone=bb)))
    val = [DetectionRef(data / "sequences" / "00", i) for i in range(2)]
    got = validation_metrics(net, val, CLASSES, torch.device("cpu"))
    # an untrained net finds nothing; with the boxes in range that is a mAP of 0, and with
    # every box beyond a 3 m grid there is nothing to measure
    assert (got["val_map_av2"] is not None) is counted
    assert (got["val_map_3d_moderate"] is not None) is counted


def test_a_per_class_theta_keeps_each_class_at_its_own_threshold(tmp_path: Path) -> None:
    from app.cli.detection import student_theta
    from models.detection_inference import DetectionPredictor, pseudo_label_boxes_dataset
    from models.detection_training import DetectionRef, per_box_theta
    from models.errors import DataError
    from tests.unit.test_detection import untrained_checkpoint

    data = _dataset(tmp_path / "data")
    teacher = DetectionPredictor(untrained_checkpoint(), "cpu", 0.0)  # many faint boxes
    frames = {data / "sequences" / "00": [2, 3]}
    keep = {"Car": 0.0, "Truck": 1.01, "Pedestrian": 1.01, "Cyclist": 1.01}  # only cars
    theta = [keep[c] for c in teacher.classes]
    man = pseudo_label_boxes_dataset([teacher], frames, tmp_path / "pl", lam=0.0, theta=theta)
    assert man["theta"] == theta
    written = [b for i in (2, 3) for b in read_boxes(
        tmp_path / "pl" / "sequences" / "00" / "boxes" / f"{i:06d}.txt")]  # fmt: skip
    cars = sum(b.type == "Car" for b in written)
    assert 0 < cars < len(written)  # the untrained head gives boxes of several classes
    assert man["counts"]["kept"] == man["class_boxes"]["Car"] == cars
    assert sum(man["class_boxes"].values()) == cars
    with pytest.raises(ValueError, match="2 entries for 4 classes"):
        pseudo_label_boxes_dataset([teacher], frames, tmp_path / "bad", theta=[0.1, 0.2])
    # the student reads the manifest's theta back, per class or not
    assert student_theta(theta) == tuple(theta)
    assert student_theta(0.4) == 0.4 and student_theta(None) == 0.0
    # a student's frames are recorded in its checkpoint as JSON: the same list comes back
    ref = DetectionRef(data, 2, tmp_path / "pl.txt", student_theta(theta))
    assert json.loads(json.dumps(ref.to_json())) == ref.to_json()
    label = np.array([0, 2, 2, 1])
    np.testing.assert_allclose(per_box_theta((0.2, 0.9, 0.5, 0.7), label, teacher.classes, "f"),
                               [0.2, 0.5, 0.5, 0.9])  # fmt: skip
    np.testing.assert_allclose(per_box_theta(0.3, label, teacher.classes, "f"), [0.3] * 4)
    with pytest.raises(DataError, match=r"pl\.txt.*3 entries for 4 classes"):
        per_box_theta((0.1, 0.2, 0.3), label, teacher.classes, "pl.txt")
