"""Choosing the confidence threshold ``theta`` from a precision target on labeled frames.

Users know what they want from pseudo-labels ("at least 90 % of the kept points right"),
not which ``theta`` gives it: with calibrated teachers the same precision can sit at
theta 0.6 for one run and 0.9 for the next. :func:`choose_theta` pseudo-labels labeled
validation frames (never the frames it will label), measures precision and coverage for
every candidate theta in one pass (:class:`models.metrics.PrecisionCoverage`) and returns
the lowest theta whose precision reaches the target: the most pseudo-labels at that
precision. With ``calibrate`` it first fits the monotone map of ``c`` to the share of right
pseudo-labels on the same frames (:func:`models.calibration.fit_confidence_map`) and
chooses theta on the mapped confidences, so the theta and every written ``c`` are in the
same, calibrated, unit.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from models.calibration import ConfidenceMap, fit_confidence_map
from models.dataset import FrameRef, load_targets
from models.errors import DataError
from models.inference import Method, Predictor, best_teacher, pseudo_label_frames
from models.metrics import PrecisionCoverage
from models.sequence import Sequence

# candidate thresholds: 0.01 steps over [0, 1] (101 values; the histogram stays K*K each)
THETA_GRID: NDArray[np.float32] = np.round(np.linspace(0.0, 1.0, 101), 2).astype(np.float32)


def lowest_theta_at_precision(theta: ArrayLike, precision: ArrayLike, target: float) -> float:
    """The lowest ``theta`` (J,) whose ``precision`` (J,) reaches ``target``; when none does,
    the theta of the highest precision (NaN precisions, i.e. nothing kept, count as 0)."""
    th = np.asarray(theta, dtype=np.float64).reshape(-1)
    prec = np.nan_to_num(np.asarray(precision, dtype=np.float64).reshape(-1), nan=0.0)
    if th.shape != prec.shape or th.size == 0:
        raise DataError("theta", f"theta {th.shape} and precision {prec.shape} must match, J > 0")
    order = np.argsort(th, kind="stable")
    th, prec = th[order], prec[order]
    ok = np.flatnonzero(prec >= target)
    return float(th[ok[0]] if ok.size else th[int(np.argmax(prec))])


@dataclass(frozen=True)
class ThetaChoice:
    """The chosen ``theta`` and what it gave on the validation frames."""

    theta: float
    target_precision: float
    met: bool  # False: no candidate reached the target; theta is the most precise one
    precision: float  # of the kept validation points at ``theta``
    coverage: float  # kept / validation points with a ground-truth label
    frames: int
    points: int
    # the map of c fitted on the same frames (theta is in its unit); None: raw c
    confidence_map: ConfidenceMap | None = None

    def describe(self) -> dict[str, Any]:
        """JSON-ready fields (for a pseudo-label manifest)."""
        out = asdict(self) | {"confidence_map": None}
        if self.confidence_map is not None:
            out["confidence_map"] = self.confidence_map.to_dict()
        return out


def choose_theta(
    teachers: list[Predictor],
    frames: list[FrameRef],
    target_precision: float,
    lam: float = 0.1,
    method: Method = "concordance",
    thetas: ArrayLike = THETA_GRID,
    calibrate: bool = False,
) -> ThetaChoice:
    """Lowest theta whose pseudo-labels on the labeled ``frames`` (e.g. a validation
    sequence the teachers were not trained on; a ``FrameRef.labels`` override is read
    instead of the sequence's label file) reach ``target_precision`` (0 < p <= 1), for the
    same teachers, ``lam`` and ``method`` the labeling will use; with ``calibrate``, on the
    confidences mapped by the :class:`ConfidenceMap` fitted on these frames (returned in
    the choice). Raises :class:`DataError` naming the first frame without labels, before
    any inference."""
    if not 0.0 < target_precision <= 1.0:
        raise DataError("target_precision", f"must lie in (0, 1], got {target_precision}")
    if not frames:
        raise DataError("frames", "no validation frames to choose theta on")
    for ref in frames:
        if not ref.label_path().is_file():
            raise DataError(
                ref.label_path(), "validation frame has no labels: theta needs ground truth"
            )
    classmap = teachers[0].classmap
    acc = PrecisionCoverage(thetas, classmap.num_classes)
    ct = best_teacher(teachers)
    by_seq: dict[Path, list[FrameRef]] = {}
    for ref in frames:
        by_seq.setdefault(Path(ref.sequence), []).append(ref)
    # per frame (label, c, ground truth) of the labeled points: compact (int16 ids), since
    # the map needs every frame before any frame's confidences can be mapped
    kept: list[tuple[NDArray[np.int16], NDArray[np.float32], NDArray[np.int16]]] = []
    for root, refs in by_seq.items():
        seq, at = Sequence(root), {r.index: r for r in refs}
        for i, pl in pseudo_label_frames(teachers, seq, list(at), lam, None, method, ct):
            gt, _ = load_targets(at[i], len(pl.label), classmap)
            m = gt != 0
            kept.append((pl.label[m].astype(np.int16), pl.confidence[m], gt[m].astype(np.int16)))
    cmap = None
    if calibrate:
        cat = [np.concatenate(parts) for parts in zip(*kept, strict=True)]
        cmap = fit_confidence_map(np.clip(cat[1], 0.0, 1.0), cat[0] == cat[2])
    for pred, conf, truth in kept:
        acc.add(pred.astype(np.int64), conf if cmap is None else cmap(conf), truth.astype(np.int64))
    n_frames, n_points = len(kept), sum(len(k[0]) for k in kept)
    res = acc.result()
    theta = lowest_theta_at_precision(res["theta"], res["precision"], target_precision)
    j = int(np.flatnonzero(np.isclose(res["theta"], theta))[0])
    precision = float(np.nan_to_num(res["precision"][j], nan=0.0))
    return ThetaChoice(
        theta=round(theta, 4),
        target_precision=target_precision,
        met=precision >= target_precision,
        precision=round(precision, 4),
        coverage=round(float(res["coverage"][j]), 4),
        frames=n_frames,
        points=n_points,
        confidence_map=cmap,
    )
