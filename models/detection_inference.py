"""Detector inference and box pseudo-labels from temporal detection teachers.

Teachers (``concord_det`` checkpoints of any windows) detect on one shared widest window per
frame; their boxes are fused by :func:`models.box_concordance.box_concordance`
(``concordance``) or taken from the best teacher alone with its score as confidence (``ct``).
Every cluster is written, kept or not, to ``PL/sequences/SS/boxes/NNNNNN.txt`` in the
LiDAR-frame format with its confidence as ``score`` and its support (teachers, centre and
yaw spread); a student reads the ones below ``theta`` as don't-care regions. The kept ones
also go to ``PL/sequences/SS/label_2/NNNNNN.txt`` in KITTI's camera frame through the
sequence's ``calib.txt`` (``Tr``, image boxes through ``P2``) when it has one.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from models.atomic import atomic_write_text
from models.box_concordance import Boxes, BoxPseudoLabels, box_concordance, member_spread
from models.checkpoint import Checkpoint, load_checkpoint
from models.concordance import below_threshold
from models.dataset import Prepared, prepare_window, select_offsets
from models.detection_training import detect, detections_to_boxes
from models.errors import DataError
from models.formats.boxes import Box3D, BoxSupport, write_boxes
from models.formats.kitti_labels import write_kitti_labels
from models.formats.semantickitti import read_calib
from models.inference import Windowed
from models.networks.config import NetworkConfig
from models.networks.detection_head import DECODE_SCORE, Detections
from models.networks.device import resolve_device
from models.networks.registry import build_network
from models.sequence import Sequence as LidarSequence
from models.sequence import Window

BoxMethod = Literal["concordance", "ct", "ensemble"]
BOX_METHODS: tuple[str, ...] = ("concordance", "ct", "ensemble")


class DetectionPredictor(Windowed):
    """A loaded detector checkpoint: ``predict_window`` / ``predict_scan`` -> Detections.

    ``score_threshold``: the decoded heatmap peaks below it are dropped. As a teacher of box
    concordance it sets the faintest detection that becomes a cluster (kept or don't care);
    an object fainter than it is background in a pseudo-labeled frame."""

    def __init__(
        self, ckpt: Checkpoint, device: str = "auto", score_threshold: float = DECODE_SCORE
    ) -> None:
        if ckpt.network.name != "concord_det":
            raise DataError("checkpoint", f"not a detector (network {ckpt.network.name!r})")
        if not 0 <= score_threshold < 1:
            raise DataError("score_threshold", f"must lie in [0, 1), got {score_threshold}")
        self.score_threshold = score_threshold
        self.checkpoint = ckpt
        self.config: NetworkConfig = ckpt.network
        self.device = resolve_device(device)
        self.net = build_network(self.config).to(self.device)
        self.net.load_state_dict(ckpt.state_dict)
        self.net.eval()
        self.classes: list[str] = ckpt.classmap().class_names[1:]

    @classmethod
    def load(
        cls, path: str | Path, device: str = "auto", score_threshold: float = DECODE_SCORE
    ) -> DetectionPredictor:
        return cls(load_checkpoint(path), device, score_threshold)

    def predict_prepared(self, prep: Prepared) -> Detections:
        return detect(self.net, prep, self.device, self.score_threshold)

    def predict_window(self, window: Window) -> Detections:
        return self.predict_prepared(prepare_window(window, self.config))

    def predict_scan(self, points: npt.NDArray[np.float32]) -> Detections:
        """Boxes of a lone scan ``points`` (N, 4) with no temporal context."""
        return self.predict_window(Window.of_scan(points))

    def boxes(self, dets: Detections) -> list[Box3D]:
        return detections_to_boxes(dets, self.classes)


def teacher_detections(teachers: list[DetectionPredictor], window: Window) -> list[Detections]:
    """Each teacher's boxes on ``window``; one voxelisation of the widest window, sliced to
    each teacher's offsets (the teachers share an encoder config, as trained by one run)."""
    cfgs = [t.config for t in teachers]
    wide = cfgs[0].model_copy(
        update={"past": max(c.past for c in cfgs), "future": max(c.future for c in cfgs)}
    )
    same = all(c.encoder == wide.encoder for c in cfgs)
    prep = prepare_window(window, wide) if same else None
    return [
        t.predict_prepared(select_offsets(prep, wide, t.config))
        if prep is not None
        else t.predict_window(window)
        for t in teachers
    ]


def _as_boxes(d: Detections) -> Boxes:
    return Boxes(d.center, d.size, d.yaw, d.probs)


def fuse(
    dets: Sequence[Detections],
    method: BoxMethod = "concordance",
    lam: float = 0.1,
    theta: float | npt.NDArray[np.float32] | None = None,
    iou_threshold: float = 0.5,
    ct_teacher: int = 0,
) -> tuple[BoxPseudoLabels, list[Boxes]]:
    """Box pseudo-labels of one frame and the teachers' boxes they were made from.

    ``concordance``: all teachers through box concordance; ``ct``: teacher ``ct_teacher``
    alone (each of its boxes its own cluster after NMS, confidence = its score);
    ``ensemble``: the same clusters, but class = argmax and confidence = max of the class
    probabilities averaged over *all* teachers (one without a box there adds zeros), as the
    segmentation ensemble averages per point; geometry of the strongest box either way."""
    if method == "ct":
        boxes = [_as_boxes(dets[ct_teacher])]
    elif method in ("concordance", "ensemble"):
        boxes = [_as_boxes(d) for d in dets]
    else:
        raise ValueError(f"unknown box pseudo-label method {method!r}; choose from {BOX_METHODS}")
    pl = box_concordance(boxes, lam=lam, theta=theta, iou_threshold=iou_threshold)
    if method != "ensemble" or not len(pl):
        return pl, boxes
    K = next(b.probs.shape[1] for b in boxes if len(b))
    probs = np.zeros((len(boxes), len(pl), K), np.float32)  # (T, M, K), zeros where no box
    for t, b in enumerate(boxes):  # loop over teachers, vectorised over clusters
        idx = pl.members[:, t]
        if len(b):
            probs[t] = np.where((idx >= 0)[:, None], b.probs[np.maximum(idx, 0)], 0.0)
    mean = probs.mean(axis=0)
    label = mean.argmax(axis=1).astype(np.int64)
    conf = mean.max(axis=1).astype(np.float32)
    has = (pl.members >= 0).T  # (T, M)
    votes = (has & (probs.argmax(axis=2) == label[None])).sum(axis=0).astype(np.uint8)
    below = np.zeros(len(pl), bool) if theta is None else below_threshold(conf, label, theta, K)
    return replace(pl, label=label, confidence=conf, votes=votes, kept=~below), boxes


def pseudo_boxes(
    pl: BoxPseudoLabels, teachers: Sequence[Boxes], classes: Sequence[str]
) -> list[Box3D]:
    """Every cluster as a :class:`Box3D`: score = confidence ``c``, support = voting
    teachers and the spread of their centres and yaws."""
    dist, turn = member_spread(teachers, pl)
    return [
        Box3D(
            type=classes[int(pl.label[m])],
            center=(float(pl.center[m, 0]), float(pl.center[m, 1]), float(pl.center[m, 2])),
            size=(float(pl.size[m, 0]), float(pl.size[m, 1]), float(pl.size[m, 2])),
            yaw=float(np.arctan2(np.sin(pl.yaw[m]), np.cos(pl.yaw[m]))),
            score=float(pl.confidence[m]),
            support=BoxSupport(int(pl.votes[m]), float(dist[m]), float(turn[m])),
        )
        for m in range(len(pl))
    ]


def best_detector(teachers: list[DetectionPredictor]) -> int:
    """The teacher with the highest validation Argoverse mAP, else the first (ties: the
    first). Not KITTI's 3D mAP: at IoU 0.7 it is near 0 for every teacher trained on a few
    frames, so its argmax would be noise."""
    scores = [t.checkpoint.metrics.get("val_map_av2") for t in teachers]
    if all(s is None for s in scores):
        return 0
    return int(np.argmax([-1.0 if s is None else float(s) for s in scores]))


def calibration(seq: LidarSequence) -> tuple[Any, Any] | None:
    """``(Tr, P2 or None)`` of the sequence's ``calib.txt``; ``None`` without one."""
    path = seq.root / "calib.txt"
    if not path.is_file():
        return None
    calib = read_calib(path)
    if "Tr" not in calib:
        return None
    return calib["Tr"], calib.get("P2")


def pseudo_label_boxes_dataset(
    teachers: list[DetectionPredictor],
    frames: dict[Path, list[int]],
    out_root: str | Path,
    lam: float = 0.1,
    theta: float | Sequence[float] | None = 0.5,
    method: BoxMethod = "concordance",
    iou_threshold: float = 0.5,
    progress: Callable[[int, int], None] | None = None,
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Pseudo-label the ``frames`` (sequence root -> frame indices) and write the box files
    and ``manifest.json`` under ``out_root``; returns the manifest. ``theta``: one threshold,
    or one per class in the teachers' class order (the manifest keeps either)."""
    if not teachers:
        raise ValueError("at least one teacher is needed")
    out = Path(out_root)
    classes = teachers[0].classes
    if any(t.classes != classes for t in teachers):
        raise ValueError("the teachers were trained on different box classes")
    past, future = max(t.past for t in teachers), max(t.future for t in teachers)
    ct = best_detector(teachers)
    th = None if theta is None else np.asarray(theta, np.float32)
    if th is not None and th.ndim == 1 and th.shape != (len(classes),):
        raise ValueError(f"theta has {th.size} entries for {len(classes)} classes")
    total = sum(len(v) for v in frames.values())
    done = boxes_total = kept_total = 0
    written: dict[str, list[int]] = {}
    per_class = dict.fromkeys(classes, 0)
    for root, indices in frames.items():
        seq = LidarSequence(root)
        cal = calibration(seq)
        for i in indices:
            dets = teacher_detections(teachers, seq.window(i, past, future))
            pl, used = fuse(dets, method, lam, th, iou_threshold, ct)
            boxes = pseudo_boxes(pl, used, classes)
            name = seq.frame_names[i]
            base = out / "sequences" / seq.name
            write_boxes(base / "boxes" / f"{name}.txt", boxes)
            kept = [b for b, k in zip(boxes, pl.kept.tolist(), strict=True) if k]
            if cal is not None:
                write_kitti_labels(base / "label_2" / f"{name}.txt", kept, cal[0], cal[1])
            for b in kept:
                per_class[b.type] += 1
            boxes_total += len(boxes)
            kept_total += len(kept)
            written.setdefault(seq.name, []).append(i)
            done += 1
            if progress is not None:
                progress(done, total)
    manifest = {
        "task": "detection",
        "method": method,
        "lambda": lam,
        "theta": None if theta is None else np.asarray(theta, np.float64).tolist(),
        "iou_threshold": iou_threshold,
        "classes": list(classes),
        "teachers": [t.config.window_name for t in teachers],
        "decode_scores": [t.score_threshold for t in teachers],
        "ct_teacher": ct if method == "ct" else None,
        "frames": written,
        "counts": {"frames": done, "boxes": boxes_total, "kept": kept_total},
        "class_boxes": per_class,
        **(extra or {}),
    }
    atomic_write_text(out / "manifest.json", json.dumps(manifest, indent=2))
    return manifest
