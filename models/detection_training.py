"""Training loop of the detector (``concord_det``), teachers and students alike.

Frames are :class:`DetectionRef`: a scan of a sequence and the box file that supervises it,
either the sequence's own ``boxes/NNNNNN.txt`` (human boxes, ``c = 1``) or a pseudo-label
box file whose ``score`` is the concordance confidence ``c``; there, boxes with
``c < theta`` are the clusters the concordance did not keep, and become don't-care regions
(:mod:`models.detection_targets`), and the rest of the frame's background weighs
``TrainConfig.pseudo_background_weight``. Only the reference frame's boxes are targets.

The loop is the segmentation loop's shape (Adam, cosine decay, seeds, a checkpoint whose
class map lists the box classes) with its augmentation (``TrainConfig.augment``: rotation
about z, mirror, scale, jitter), the boxes moved with the points before the targets are
drawn. Validation reports KITTI's moderate 3D mAP and Argoverse's mAP
(``models.box_metrics``) on human boxes.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from models.box_metrics import CLASSES, evaluate_boxes
from models.checkpoint import Checkpoint, save_checkpoint
from models.classmap import ClassMap
from models.dataset import AugmentConfig, Prepared, augment_with_transform, collate, prepare_window
from models.detection_loss import detection_loss, stack_targets
from models.detection_targets import BoxSet, Targets, box_targets
from models.errors import DataError
from models.formats.boxes import Box3D, BoxArrays, boxes_to_arrays, read_boxes
from models.networks.config import NetworkConfig
from models.networks.detection_head import (
    DECODE_SCORE,
    ConcordDetNet,
    Detections,
    decode,
    rotated_nms,
)
from models.networks.device import resolve_device
from models.networks.registry import build_network
from models.sequence import Sequence as LidarSequence
from models.training import (
    Progress,
    TrainConfig,
    optimizer_and_schedule,
    planned_steps,
    run_epochs,
)

DETECTION_NETWORK = "concord_det"
BOXES_DIR = "boxes"


def detection_classmap(classes: Sequence[str] = CLASSES) -> ClassMap:
    """A class map whose training ids ``1..K`` are the box classes (0 = ignore), so that a
    detector checkpoint names its classes as a segmentation one does."""
    names = {0: "unlabeled", **{i + 1: c for i, c in enumerate(classes)}}
    doc = "\n".join(
        ["labels:", *(f"  {k}: {v}" for k, v in names.items()),
         "learning_map:", *(f"  {k}: {k}" for k in names),
         "learning_map_inv:", *(f"  {k}: {k}" for k in names),
         "learning_ignore:", "  0: true", *(f"  {k}: false" for k in names if k)]
    )  # fmt: skip
    return ClassMap.from_yaml_text(doc, name="boxes", path="<detection classes>")


def detection_network(base: NetworkConfig, classes: Sequence[str] = CLASSES) -> NetworkConfig:
    """``base`` as the detector: registry name ``concord_det``, ``K + 1`` classes."""
    return base.model_copy(update={"name": DETECTION_NETWORK, "num_classes": len(classes) + 1})


@dataclass(frozen=True)
class DetectionRef:
    """Frame ``index`` of the sequence at ``sequence``, supervised by the box file ``boxes``
    (``None``: the sequence's own ``boxes/NNNNNN.txt``); ``theta``: for a pseudo-label file,
    the threshold below which a box is don't care, one for every class or one per class in
    the order of the dataset's classes (``None``: every box is a human box)."""

    sequence: Path
    index: int
    boxes: Path | None = None
    theta: float | tuple[float, ...] | None = None

    @property
    def confidence(self) -> Path | None:
        """The pseudo-label file, ``None`` for human boxes: what the segmentation loop's batch
        mixing (``labeled_fraction_per_batch``) reads to tell the two kinds apart."""
        return self.boxes if self.theta is not None else None

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"sequence": str(self.sequence), "index": self.index}
        if self.boxes is not None:
            theta = list(self.theta) if isinstance(self.theta, tuple) else self.theta
            out.update(boxes=str(self.boxes), theta=theta)
        return out


def box_file(seq: LidarSequence, index: int) -> Path:
    """The sequence's own box file of frame ``index``."""
    return seq.root / BOXES_DIR / f"{seq.frame_names[index]}.txt"


def box_split(
    sequences: list[LidarSequence],
    fraction: float | None = 0.2,
    frames: dict[str, list[int]] | None = None,
    classes: Sequence[str] = CLASSES,
) -> tuple[list[DetectionRef], dict[str, Any], list[str]]:
    """Labeled frames (``D^l``: the first ``ceil(fraction * F)`` of each sequence, or the
    explicit ``frames`` per sequence name) as :class:`DetectionRef` with their own box
    files, the split as JSON (``labeled`` / ``unlabeled``: sequence path -> indices, as the
    segmentation split) and the ``classes`` with no box in ``D^l`` (a class absent there
    can never be pseudo-labeled). Every labeled frame needs a box file."""
    from models.splits import labeled_count

    labeled: list[DetectionRef] = []
    split: dict[str, Any] = {"labeled": {}, "unlabeled": {}}
    seen: set[str] = set()
    for seq in sequences:
        if frames is not None:
            chosen = set(frames.get(seq.name, []))
        else:
            chosen = set(range(labeled_count(len(seq), 0.2 if fraction is None else fraction)))
        for i in range(len(seq)):
            key = "labeled" if i in chosen else "unlabeled"
            split[key].setdefault(str(seq.root), []).append(i)
            if i in chosen:
                path = box_file(seq, i)
                if not path.is_file():
                    raise DataError(path, "frame is in the labeled set but has no box file")
                seen |= {b.type.lower() for b in read_boxes(path)}
                labeled.append(DetectionRef(seq.root, i))
    absent = [c for c in classes if c.lower() not in seen]
    split["absent_classes"] = absent
    return labeled, split, absent


def box_set(boxes: list[Box3D], classes: Sequence[str], path: Path | str) -> BoxSet:
    """Boxes of the known ``classes`` as a :class:`BoxSet` (weight = score); boxes of
    other types are left out; class ids ``0..K-1`` in the order of ``classes``."""
    lookup = {c.lower(): i for i, c in enumerate(classes)}
    known = [b for b in boxes if b.type.lower() in lookup]
    if any(not 0 <= b.score <= 1 for b in known):
        raise DataError(path, "box scores must lie in [0, 1]")
    a = boxes_to_arrays(known)
    return BoxSet(
        a.center, a.size, a.yaw,
        np.array([lookup[t.lower()] for t in a.type], dtype=np.int64),
        a.score.astype(np.float32),
    )  # fmt: skip


def per_box_theta(
    theta: float | tuple[float, ...], label: npt.NDArray[np.int64], classes: Sequence[str],
    path: Path | str,
) -> npt.NDArray[np.float32]:  # fmt: skip
    """``(M,)`` the threshold of each box of class ids ``label``: ``theta`` itself, or its
    entry for the box's class; :class:`DataError` naming ``path`` when a per-class ``theta``
    does not have one entry per class."""
    th = np.asarray(theta, np.float32)
    if th.ndim == 0:
        return np.full(len(label), th, np.float32)
    if th.shape != (len(classes),):
        raise DataError(path, f"theta has {th.size} entries for {len(classes)} classes")
    return th[label]


class DetectionDataset:
    """Prepared windows plus box targets for a list of :class:`DetectionRef` (cached)."""

    def __init__(
        self,
        refs: list[DetectionRef],
        cfg: NetworkConfig,
        classes: Sequence[str] = CLASSES,
        workers: int = 1,
        pseudo_background: float = 1.0,
    ) -> None:
        self.refs, self.cfg, self.classes, self.workers = refs, cfg, tuple(classes), workers
        self.pseudo_background = pseudo_background
        self._sequences: dict[Path, LidarSequence] = {}
        self._cache: dict[int, tuple[Prepared, BoxSet, BoxSet | None]] = {}

    def __len__(self) -> int:
        return len(self.refs)

    def sequence(self, path: Path) -> LidarSequence:
        if path not in self._sequences:
            self._sequences[path] = LidarSequence(path)
        return self._sequences[path]

    def boxes(self, i: int) -> list[Box3D]:
        ref = self.refs[i]
        return read_boxes(ref.boxes or box_file(self.sequence(ref.sequence), ref.index))

    def scene(self, i: int) -> tuple[Prepared, BoxSet, BoxSet | None]:
        """Frame ``i``'s prepared window, its target boxes and its don't-care boxes (cached)."""
        if i in self._cache:
            return self._cache[i]
        ref = self.refs[i]
        seq = self.sequence(ref.sequence)
        prep = prepare_window(
            seq.window(ref.index, self.cfg.past, self.cfg.future), self.cfg, self.workers
        )
        path = ref.boxes or box_file(seq, ref.index)
        b = box_set(self.boxes(i), self.classes, path)
        dont_care: BoxSet | None = None
        if ref.theta is None:  # human boxes
            b = BoxSet(b.center, b.size, b.yaw, b.label, np.ones(len(b), np.float32))
        else:
            kept = b.weight >= per_box_theta(ref.theta, b.label, self.classes, path)
            b, dont_care = b.take(kept), b.take(~kept)
        self._cache[i] = (prep, b, dont_care)
        return self._cache[i]

    def __getitem__(self, i: int) -> tuple[Prepared, Targets]:
        """Frame ``i`` as it is (no augmentation) and its targets."""
        prep, b, dc = self.scene(i)
        return prep, self.targets(i, prep, b, dc)

    def augmented(
        self, i: int, aug: AugmentConfig, rng: np.random.Generator
    ) -> tuple[Prepared, Targets]:
        """Frame ``i`` under a random similarity (``models.dataset.augment``), its boxes
        moved with the points, and the targets of the moved scene."""
        prep, b, dc = self.scene(i)
        prep, rot = augment_with_transform(prep, aug, rng)
        return prep, self.targets(i, prep, moved(b, rot), None if dc is None else moved(dc, rot))

    def targets(self, i: int, prep: Prepared, b: BoxSet, dont_care: BoxSet | None) -> Targets:
        """Targets of frame ``i`` (its kind decides the background's weight) on ``prep``."""
        pseudo = self.refs[i].theta is not None
        return box_targets(
            b, prep.points, self.cfg.backbone, len(self.classes), dont_care,
            background=self.pseudo_background if pseudo else 1.0,
        )  # fmt: skip


def moved(b: BoxSet, rot: npt.NDArray[np.float32]) -> BoxSet:
    """Boxes under the similarity ``x' = rot @ x`` (a z-rotation, maybe after y -> -y, times
    a scale): centres moved, sizes scaled, headings turned (a mirrored box is the same box
    with the mirrored heading: boxes are symmetric)."""
    r = rot.astype(np.float64)
    scale = float(np.linalg.norm(r[:, 0]))
    heading = np.stack([np.cos(b.yaw), np.sin(b.yaw), np.zeros(len(b))], axis=1) @ r.T
    yaw = np.arctan2(heading[:, 1], heading[:, 0])
    return BoxSet(b.center @ r.T, b.size * scale, yaw, b.label, b.weight)


def _val_frames(
    net: torch.nn.Module, ds: DetectionDataset, device: torch.device
) -> tuple[list[BoxArrays], list[BoxArrays]]:
    gts, preds = [], []
    for i in range(len(ds)):
        prep, _ = ds[i]
        dets = detect(net, prep, device)
        gts.append(boxes_to_arrays(ds.boxes(i)))
        preds.append(boxes_to_arrays(detections_to_boxes(dets, ds.classes)))
    return gts, preds


def validation_metrics(
    net: torch.nn.Module, val: list[DetectionRef], classes: Sequence[str], device: torch.device
) -> dict[str, float | None]:
    """``val_map_3d_moderate`` (KITTI) and ``val_map_av2`` (Argoverse) of ``net`` on the
    human boxes of ``val`` within the grid's extent (3D distance from the sensor, m): no
    model can find a box beyond its grid. ``None`` where no box of any class is in range."""
    if not isinstance(net, ConcordDetNet):
        raise TypeError(f"not a detector: {type(net).__name__}")
    gts, preds = _val_frames(net, DetectionDataset(val, net.cfg, classes), device)
    res = evaluate_boxes(gts, preds, classes, max_range=net.cfg.backbone.extent)
    return {
        "val_map_3d_moderate": res["kitti"]["map"]["3d"]["moderate"],
        "val_map_av2": res["argoverse"]["map"],
    }


@torch.no_grad()
def detect(
    net: torch.nn.Module,
    prep: Prepared,
    device: torch.device,
    score_threshold: float = DECODE_SCORE,
    nms_iou: float = 0.2,
) -> Detections:
    """Decoded, NMS-filtered boxes of one prepared window (eval mode)."""
    if not isinstance(net, ConcordDetNet):
        raise TypeError(f"not a detector: {type(net).__name__}")
    net.eval()
    out = net(collate([prep]).inp.to(device))
    dets = decode(out, net.cfg.backbone, score_threshold=score_threshold)[0]
    return rotated_nms(dets, nms_iou)


def detections_to_boxes(dets: Detections, classes: Sequence[str]) -> list[Box3D]:
    """Detections as LiDAR-frame :class:`Box3D` (type from ``classes``, score)."""
    return [
        Box3D(
            type=classes[int(dets.label[m])],
            center=(float(dets.center[m, 0]), float(dets.center[m, 1]), float(dets.center[m, 2])),
            size=(float(dets.size[m, 0]), float(dets.size[m, 1]), float(dets.size[m, 2])),
            yaw=float(np.arctan2(np.sin(dets.yaw[m]), np.cos(dets.yaw[m]))),
            score=float(dets.score[m]),
        )
        for m in range(len(dets))
    ]


def train_detector(
    config: TrainConfig,
    data: list[DetectionRef],
    *,
    classes: Sequence[str] = CLASSES,
    val: list[DetectionRef] | None = None,
    split: dict[str, Any] | None = None,
    progress: Progress | None = None,
    checkpoint_path: str | Path | None = None,
) -> Checkpoint:
    """Train ``config.network`` (made a ``concord_det`` of ``classes``) on ``data``.

    Returns its checkpoint; ``metrics`` holds the loss per epoch and, with ``val`` (frames
    with human boxes), :func:`validation_metrics`."""
    if not data:
        raise ValueError("no training frames")
    net_cfg = detection_network(config.network, classes)
    config = config.model_copy(update={"network": net_cfg})
    cmap = detection_classmap(classes)
    device = resolve_device(config.device)
    torch.manual_seed(config.seed)
    net = build_network(net_cfg).to(device)
    # the batching only reads ``confidence`` of each frame, which DetectionRef has
    total = planned_steps(config, data)  # type: ignore[arg-type]
    opt, sched = optimizer_and_schedule(config, net, total)
    ds = DetectionDataset(
        data, net_cfg, classes, config.search_workers, config.pseudo_background_weight
    )

    def batch_loss(idx: npt.NDArray[np.int64], rng: np.random.Generator) -> torch.Tensor:
        items = [ds.augmented(int(i), config.augment, rng) for i in idx]
        inp = collate([p for p, _ in items]).inp.to(device)
        loss, _ = detection_loss(net(inp), stack_targets([t for _, t in items], device))
        return loss

    ckpt = run_epochs(
        config, net, data, batch_loss, opt, sched,  # type: ignore[arg-type]
        classmap_yaml=cmap.to_yaml(), metrics={"task": "detection"}, split=split,
        progress=progress, checkpoint_path=checkpoint_path,
    )  # fmt: skip
    if val:
        ckpt.metrics.update(validation_metrics(net, val, classes, device))
    if checkpoint_path is not None:
        save_checkpoint(checkpoint_path, ckpt)
    return ckpt
