"""Segmentation metrics, computed as the official SemanticKITTI evaluator does.

Conventions of ``evaluate_semantics.py`` / ``auxiliary/np_ioueval.py`` that we replicate:

- the confusion matrix has rows = prediction, columns = ground truth, over training ids
  (raw ids go through the learning map first, semantic id = low 16 bits);
- for the statistics only the *columns* of ignored classes are zeroed, so points whose
  ground truth is ignored never count, while a point predicted as an ignored class with a
  valid ground truth is a false negative of its true class;
- ``IoU_k = tp / (tp + fp + fn + 1e-15)``; a class with empty union scores 0 and still
  enters the mean; ``mIoU`` = mean over all non-ignored classes;
- ``accuracy = sum(tp) / (sum(tp + fp) over non-ignored classes + 1e-15)``.

Pseudo-label quality vs. ``theta`` (precision, coverage, mIoU of the kept points) is in
:func:`precision_coverage`.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from models.classmap import ClassMap
from models.errors import (
    DataError,
    FrameCountError,
    LabelCountError,
    LayoutError,
    UnreadableFileError,
)
from models.formats.semantickitti import read_label

EPS = 1e-15  # the official evaluator's epsilon in the IoU and accuracy denominators
IGNORE_ID = 0


def confusion_matrix(
    pred: NDArray[np.integer[Any]], gt: NDArray[np.integer[Any]], num_classes: int
) -> NDArray[np.int64]:
    """``(K, K) int64`` counts, rows = prediction, columns = ground truth.

    ``pred``, ``gt``: same-shape integer training ids in ``[0, K)``.
    """
    p = np.asarray(pred).reshape(-1)
    g = np.asarray(gt).reshape(-1)
    if p.shape != g.shape:
        raise DataError("pred", f"has {p.size} points but ground truth has {g.size}")
    if p.size and (min(p.min(), g.min()) < 0 or max(p.max(), g.max()) >= num_classes):
        raise DataError("pred", f"training ids must lie in [0, {num_classes - 1}]")
    flat = p.astype(np.int64) * num_classes + g.astype(np.int64)
    counts = np.bincount(flat, minlength=num_classes * num_classes)
    return counts.reshape(num_classes, num_classes).astype(np.int64)


@dataclass(frozen=True)
class IoUResult:
    """Per-class IoU ``(K,) float64`` (ignored classes included, as the official code
    returns them), mIoU and accuracy over the ``evaluated`` ids."""

    iou: NDArray[np.float64]
    miou: float
    accuracy: float
    class_names: list[str]
    evaluated: list[int]
    tp: NDArray[np.int64] = field(repr=False)
    fp: NDArray[np.int64] = field(repr=False)
    fn: NDArray[np.int64] = field(repr=False)

    def _keys(self) -> list[str]:
        """Names of the evaluated classes, made unique (``name-id``) if a map repeats one."""
        names = [self.class_names[i] for i in self.evaluated]
        pairs = zip(names, self.evaluated, strict=True)
        return [n if names.count(n) == 1 else f"{n}-{i}" for n, i in pairs]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: ``miou``, ``accuracy``, ``iou`` per evaluated class name, counts."""
        return {
            "miou": self.miou,
            "accuracy": self.accuracy,
            "iou": dict(zip(self._keys(), self.iou[self.evaluated].tolist(), strict=True)),
            "evaluated": list(self.evaluated),
            "tp": [int(self.tp[i]) for i in self.evaluated],
            "fp": [int(self.fp[i]) for i in self.evaluated],
            "fn": [int(self.fn[i]) for i in self.evaluated],
        }


def iou(
    conf: NDArray[np.int64],
    ignore: Iterable[int] = (IGNORE_ID,),
    class_names: list[str] | None = None,
) -> IoUResult:
    """IoU, mIoU and accuracy from a ``(K, K)`` confusion matrix (rows = prediction)."""
    c = np.array(conf, dtype=np.int64, copy=True)
    if c.ndim != 2 or c.shape[0] != c.shape[1]:
        raise DataError("confusion", f"must be square (K, K), got shape {c.shape}")
    K = c.shape[0]
    ign = sorted({int(i) for i in ignore if 0 <= int(i) < K})
    evaluated = [k for k in range(K) if k not in ign]
    c[:, ign] = 0
    tp = np.diag(c).copy()
    fp = c.sum(axis=1) - tp
    fn = c.sum(axis=0) - tp
    per_class = tp / (tp + fp + fn + EPS)
    inc = np.asarray(evaluated, dtype=np.int64)
    miou = float(per_class[inc].mean()) if inc.size else 0.0
    accuracy = float(tp.sum() / (tp[inc].sum() + fp[inc].sum() + EPS))
    names = class_names if class_names is not None else [f"class-{k}" for k in range(K)]
    return IoUResult(per_class, miou, accuracy, list(names), evaluated, tp, fp, fn)


class SegmentationEvaluator:
    """Accumulates a confusion matrix over scans (training ids), like ``iouEval.addBatch``."""

    def __init__(self, num_classes: int, ignore: Iterable[int] = (IGNORE_ID,)) -> None:
        self.num_classes = num_classes
        self.ignore = tuple(ignore)
        self.conf = np.zeros((num_classes, num_classes), dtype=np.int64)
        self.points = 0
        self.scans = 0

    def add(
        self, pred_train_ids: NDArray[np.integer[Any]], gt_train_ids: NDArray[np.integer[Any]]
    ) -> None:
        """Add one scan: ``(N,)`` predicted and ground-truth training ids."""
        self.conf += confusion_matrix(pred_train_ids, gt_train_ids, self.num_classes)
        self.points += int(np.asarray(gt_train_ids).size)
        self.scans += 1

    def add_counts(self, confusion: ArrayLike, points: int, scans: int) -> None:
        """Add another evaluator's counts: a ``(K, K)`` integer confusion matrix and its
        point and scan counts. Integer sums, so evaluating parts of a data set apart and
        adding them gives exactly the one-pass result."""
        c = np.asarray(confusion, dtype=np.int64)
        if c.shape != self.conf.shape:
            raise ValueError(f"confusion {c.shape} does not match {self.conf.shape}")
        self.conf += c
        self.points += int(points)
        self.scans += int(scans)

    def iou(self, class_names: list[str] | None = None) -> IoUResult:
        return iou(self.conf, self.ignore, class_names)

    def result(self, classmap: ClassMap | None = None) -> dict[str, Any]:
        """JSON-ready dict: ``miou``, ``accuracy``, ``iou`` per class name, counts, confusion."""
        res = self.iou(classmap.class_names if classmap is not None else None)
        out = res.to_dict()
        out.update(scans=self.scans, points=self.points, confusion=self.conf.tolist())
        return out


def paired_files(
    gt_dir: Path,
    pr_dir: Path,
    pattern: str,
    only_predicted: bool,
    nouns: tuple[str, str] = ("prediction", "label"),
) -> list[tuple[Path, Path]]:
    """``(ground truth, prediction)`` files matching ``pattern`` paired by name, sorted.

    Every prediction needs its ground truth; unless ``only_predicted`` every ground-truth
    file needs a prediction (the official tool asserts equal counts). ``nouns`` name the two
    kinds of file in the errors."""
    for d in (gt_dir, pr_dir):
        if not d.is_dir():
            raise LayoutError(d, "folder not found")
    gts = {p.stem: p for p in sorted(gt_dir.glob(pattern))}
    prs = {p.stem: p for p in sorted(pr_dir.glob(pattern))}
    missing = sorted(set(prs) - set(gts))
    if missing:
        raise LabelCountError(
            pr_dir, f"{nouns[0]} files without ground truth: {', '.join(missing[:5])}"
        )
    if not only_predicted and len(gts) != len(prs):
        raise FrameCountError(
            pr_dir, f"{len(prs)} {nouns[0]} files but {len(gts)} {nouns[1]} files in {gt_dir}"
        )
    return [(gts[k], prs[k]) for k in sorted(prs)]


def _sequence_pairs(
    data_root: Path, pred_root: Path, seq: str, only_predicted: bool
) -> list[tuple[Path, Path]]:
    gt_dir = data_root / "sequences" / seq / "labels"
    pr_dir = pred_root / "sequences" / seq / "predictions"
    return paired_files(gt_dir, pr_dir, "*.label", only_predicted)


def discover_sequences(pred_root: Path, folder: str = "predictions") -> list[str]:
    """Sequences of ``pred_root/sequences`` that have a ``folder`` folder, sorted."""
    seq_dir = pred_root / "sequences"
    if not seq_dir.is_dir():
        raise LayoutError(seq_dir, "folder not found")
    return sorted(p.name for p in seq_dir.iterdir() if (p / folder).is_dir())


def evaluate_folders(
    data_root: Path,
    pred_root: Path,
    classmap: ClassMap,
    sequences: list[str] | None = None,
    only_predicted: bool = False,
    thetas: Sequence[float] | None = None,
) -> dict[str, Any]:
    """Official-style evaluation of ``PRED/sequences/SS/predictions/*.label`` against
    ``DATA/sequences/SS/labels/*.label`` (both raw uint32 ids, mapped by ``classmap``).

    ``sequences``: e.g. ``["08"]`` (numbers are zero-padded to two digits as the official
    tool does); ``None`` = every sequence with a ``predictions`` folder in ``pred_root``.
    Files are paired by name; unless ``only_predicted``, every label file needs a
    prediction (the official tool asserts equal counts). Returns the
    :meth:`SegmentationEvaluator.result` dict plus ``sequences``. With ``thetas`` the
    per-point confidences ``PRED/sequences/SS/confidence/NNNNNN.npy`` (as written by
    pseudo-labeling) are read too and ``precision_coverage`` holds
    :meth:`PrecisionCoverage.result` as lists.
    """
    data_root, pred_root = Path(data_root), Path(pred_root)
    for root in (data_root, pred_root):
        if not root.is_dir():
            raise LayoutError(root, "folder not found")
    if sequences is None:
        seqs = discover_sequences(pred_root)
        if not seqs:
            raise LayoutError(pred_root / "sequences", "no sequence has a predictions folder")
    else:
        seqs = [f"{int(s):02d}" if s.isdigit() else s for s in sequences]
    ev = SegmentationEvaluator(classmap.num_classes, sorted(classmap.ignore))
    cov = None if thetas is None else PrecisionCoverage(list(thetas), classmap.num_classes)
    for seq in seqs:
        for gt_path, pr_path in _sequence_pairs(data_root, pred_root, seq, only_predicted):
            gt = classmap.to_train(read_label(gt_path), gt_path)
            pr = classmap.to_train(read_label(pr_path), pr_path)
            if gt.shape != pr.shape:
                raise LabelCountError(
                    pr_path, f"{pr.size} predictions but {gt.size} labels in {gt_path}"
                )
            ev.add(pr, gt)
            if cov is not None:
                cov.add(pr, read_confidence(pr_path, pr.size), gt)
    out = ev.result(classmap)
    out["sequences"] = seqs
    if cov is not None:
        # NaN (nothing kept) -> None so that the dict stays strict JSON
        out["precision_coverage"] = {
            k: [None if x != x else x for x in v.tolist()] for k, v in cov.result().items()
        }
    return out


def read_confidence(pred_path: Path, n_points: int) -> NDArray[np.float32]:
    """``(N,) float32`` confidences beside a prediction: ``../confidence/NNNNNN.npy``."""
    path = pred_path.parent.parent / "confidence" / f"{pred_path.stem}.npy"
    try:
        arr = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise UnreadableFileError(path, f"cannot read confidences: {exc}") from exc
    if arr.shape != (n_points,) or not np.issubdtype(arr.dtype, np.floating):
        raise LabelCountError(
            path, f"expected ({n_points},) float confidences, got {arr.dtype} {arr.shape}"
        )
    return np.asarray(arr, dtype=np.float32)


class PrecisionCoverage:
    """Accumulates pseudo-label quality over scans for a fixed set of thresholds.

    For each theta the *kept* points have ``confidence >= theta``, a non-ignored prediction
    and a non-ignored ground truth. One ``(J + 1, K, K)`` histogram over (threshold bin,
    prediction, ground truth) holds everything, so memory does not grow with the scans.
    """

    def __init__(self, thetas: ArrayLike, num_classes: int, ignore_id: int = IGNORE_ID) -> None:
        th = np.atleast_1d(np.asarray(thetas, dtype=np.float32)).reshape(-1)
        if not np.isfinite(th).all():
            raise DataError("thetas", "thresholds must be finite")
        self.thetas = th
        self.num_classes = int(num_classes)
        self.ignore_id = ignore_id
        self._order = np.argsort(th, kind="stable")
        self._sorted = th[self._order]
        K = self.num_classes
        self._hist = np.zeros((th.shape[0] + 1) * K * K, dtype=np.int64)
        self._gt_counts = np.zeros(K, dtype=np.int64)

    def add(
        self,
        pred: NDArray[np.integer[Any]],
        confidence: NDArray[np.floating[Any]],
        gt: NDArray[np.integer[Any]],
    ) -> None:
        """One scan: ``(P,)`` predicted training ids, float32 confidences, ground truth."""
        p = np.asarray(pred, dtype=np.int64).reshape(-1)
        g = np.asarray(gt, dtype=np.int64).reshape(-1)
        c = np.asarray(confidence, dtype=np.float32).reshape(-1)
        if not (p.shape == g.shape == c.shape):
            raise DataError("pred", f"pred {p.shape}, confidence {c.shape} and gt {g.shape} differ")
        K = self.num_classes
        if p.size and (min(p.min(), g.min()) < 0 or max(p.max(), g.max()) >= K):
            raise DataError("pred", f"training ids must lie in [0, {K - 1}]")
        # bin b = number of thetas <= c: a point is kept for sorted theta j iff b > j, so a
        # reversed cumulative sum over bins gives the confusion matrix of every theta
        b = np.searchsorted(self._sorted, c, side="right")
        valid = (g != self.ignore_id) & (p != self.ignore_id)
        flat = (b[valid] * K + p[valid]) * K + g[valid]
        self._hist += np.bincount(flat, minlength=self._hist.size)
        self._gt_counts += np.bincount(g, minlength=K)

    def confusion(self) -> NDArray[np.int64]:
        """``(J, K, K)`` confusion matrix (rows = prediction) of the kept points per theta."""
        J, K = self.thetas.shape[0], self.num_classes
        hist = self._hist.reshape(J + 1, K, K)
        by_sorted = np.cumsum(hist[::-1], axis=0)[::-1][1:]  # row j: bins > j
        out = np.empty_like(by_sorted)
        out[self._order] = by_sorted
        return out

    def result(self) -> dict[str, NDArray[Any]]:
        """``(J,)`` arrays: ``theta``; ``coverage`` = kept / points with non-ignored ground
        truth; ``precision`` = accuracy of the kept points (NaN when none is kept); ``miou``
        = official-style mIoU of the kept points over the classes present in the ground
        truth (absent classes would add the same 0 to every method); ``kept`` counts."""
        confs = self.confusion()
        gt_counts = self._gt_counts.copy()
        gt_counts[self.ignore_id] = 0
        absent = [k for k in range(self.num_classes) if gt_counts[k] == 0] + [self.ignore_id]
        kept = confs.sum(axis=(1, 2))
        correct = np.trace(confs, axis1=1, axis2=2)
        with np.errstate(invalid="ignore", divide="ignore"):
            precision = np.where(kept > 0, correct / np.maximum(kept, 1), np.nan)
        present = bool(gt_counts.any())
        miou = [iou(m, absent).miou if present else 0.0 for m in confs]
        return {
            "theta": self.thetas,
            "coverage": (kept / max(int(gt_counts.sum()), 1)).astype(np.float64),
            "precision": precision.astype(np.float64),
            "miou": np.asarray(miou, dtype=np.float64),
            "kept": kept.astype(np.int64),
        }


def precision_coverage(
    pred: NDArray[np.int64],
    confidence: NDArray[np.float32],
    gt: NDArray[np.int64],
    thetas: NDArray[np.float32],
    ignore_id: int = IGNORE_ID,
    num_classes: int | None = None,
) -> dict[str, NDArray[Any]]:
    """Pseudo-label quality of one set of points as a function of the threshold.

    ``pred``, ``gt``: ``(P,)`` training ids (``pred`` before or after thresholding);
    ``confidence``: ``(P,)`` float32; ``thetas``: ``(J,)``; ``num_classes`` defaults to
    the largest id + 1. Returns :meth:`PrecisionCoverage.result`.
    """
    p, g = np.asarray(pred).reshape(-1), np.asarray(gt).reshape(-1)
    top = max(int(p.max(initial=0)), int(g.max(initial=0))) + 1
    K = num_classes if num_classes is not None else top
    acc = PrecisionCoverage(thetas, K, ignore_id)
    acc.add(p, confidence, g)
    return acc.result()
