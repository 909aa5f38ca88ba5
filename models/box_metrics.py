"""3D detection AP: KITTI's IoU-based AP (R40, difficulty levels) and Argoverse 2's
centre-distance AP, both replicated from the official evaluators (docs/DETECTION.md).

Boxes are :class:`~models.formats.boxes.BoxArrays`, one per frame, ground truth and
predictions paired by position; every frame is in its own sensor frame (metres, yaw about +z).
Class names match case-insensitively.

**KITTI** (``cpp/evaluate_object.cpp``, ported in ``kitti-object-eval-python``), per class,
difficulty and overlap kind (rotated ``"bev"`` or ``"3d"`` IoU, ``box_concordance.paired_iou``):

- a ground-truth box is *valid* (0) if it has the class and meets the difficulty, *ignored*
  (1) if it has a neighbouring class (Van for Car, Person_sitting for Pedestrian) or fails
  the difficulty, else not considered (-1). A prediction of the class is valid, or ignored
  when its image height is below the difficulty's minimum (a small prediction of any other
  class is ignored too, as in the original: it can absorb a match without counting);
- difficulties: easy = occluded <= 0, truncated <= 0.15, height > 40 px; moderate = <= 1,
  <= 0.30, > 25 px; hard = <= 2, <= 0.50, > 25 px (occlusion 3 = unknown is never valid);
- image height: ``|bbox_bottom - bbox_top|`` when the box has an image box, else the
  pinhole estimate ``KITTI_FOCAL_PX * h / d`` with ``d`` the horizontal distance of the
  centre from the sensor (no camera: the one approximation, documented);
- matching per frame, ground truth in file order: each takes, among the predictions not yet
  taken with IoU strictly above the class's minimum overlap, first to find the score
  thresholds the prediction with the highest score, then at each threshold the valid
  prediction with the largest IoU (else the first ignored one). A valid match with valid
  ground truth is a TP; matches involving ignored boxes count nowhere; unmatched valid
  predictions above the threshold are FPs;
- up to 41 score thresholds at recall steps of 1/40 from the TP scores; precision at each,
  made monotone from the right; ``AP_R40`` = mean of the 40 precisions after the first.
  Values are in [0, 1] (KITTI tables print them x 100).

**Argoverse 2** (``av2.evaluation.detection``), per class: predictions within ``max_range``
and the 100 highest-scoring per frame; in a frame, predictions by descending score each
pick their nearest ground truth (3D centre distance); the first prediction picking a ground
truth is a TP at threshold ``t`` when its distance is below ``t`` m, everything else an FP.
Over all frames by descending score: cumulative precision, made monotone, interpolated at 101
recall points (0 beyond the last recall), averaged; ``AP`` = mean over 0.5, 1, 2, 4 m. ATE (m,
3D centre distance), ASE (``1 - prod(min(l,w,h)) / prod(max(l,w,h))`` of the two boxes, as av2)
and AOE (|yaw difference| wrapped to [0, pi], rad) are means over the TPs at 2 m.

Both exclude boxes, ground truth and predictions, whose centre is farther than
``max_range`` m from the sensor (3D distance; ``None``: no limit). A class with no valid
ground truth has ``None`` for its AP and does not enter the mean.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from models.box_concordance import Boxes, paired_iou
from models.errors import DataError
from models.formats.boxes import BoxArrays

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
Overlap = Literal["bev", "3d"]
OVERLAPS: tuple[Overlap, ...] = ("bev", "3d")

CLASSES = ("Car", "Truck", "Pedestrian", "Cyclist")
MIN_OVERLAP = {"car": 0.7, "truck": 0.7, "pedestrian": 0.5, "cyclist": 0.5}
NEIGHBOURS = {"car": ("van",), "pedestrian": ("person_sitting",)}
DIFFICULTIES = ("easy", "moderate", "hard")
MIN_HEIGHT_PX = (40.0, 25.0, 25.0)
MAX_OCCLUSION = (0, 1, 2)
MAX_TRUNCATION = (0.15, 0.3, 0.5)
KITTI_FOCAL_PX = 721.5377  # f_y of KITTI's P2: height-in-image without a camera
N_SAMPLE_PTS = 41

AV2_THRESHOLDS_M = (0.5, 1.0, 2.0, 4.0)
AV2_TP_THRESHOLD_M = 2.0
AV2_RECALL_SAMPLES = 101
AV2_MAX_DETECTIONS = 100  # per frame and class
_AV2_EPS = 1e-10


@dataclass(frozen=True)
class _Flat:
    """The boxes of all frames in one table, frame-major, file order within a frame."""

    frame: I64
    pos: I64  # index within its frame
    kind: NDArray[np.str_]  # lower-case type
    boxes: Boxes
    score: F64
    occluded: I64
    truncated: F64
    height_px: F64
    dist: F64  # 3D distance of the centre from the sensor, m


def _flatten(frames: Sequence[BoxArrays]) -> _Flat:
    n = [len(f.type) for f in frames]
    cat = np.concatenate
    center = cat([f.center.reshape(-1, 3) for f in frames]) if frames else np.zeros((0, 3))
    size = cat([f.size.reshape(-1, 3) for f in frames]) if frames else np.zeros((0, 3))
    yaw = cat([f.yaw.reshape(-1) for f in frames]) if frames else np.zeros(0)
    bbox = cat([f.bbox.reshape(-1, 4) for f in frames]) if frames else np.zeros((0, 4))
    total = int(sum(n))
    has_image = (bbox[:, 1] >= 0) & (bbox[:, 3] > bbox[:, 1])
    depth = np.hypot(center[:, 0], center[:, 1])
    pinhole = KITTI_FOCAL_PX * size[:, 2] / np.maximum(depth, 1e-6)
    return _Flat(
        frame=np.repeat(np.arange(len(frames), dtype=np.int64), n),
        pos=cat([np.arange(k, dtype=np.int64) for k in n]) if frames else np.zeros(0, np.int64),
        kind=np.array([t.lower() for f in frames for t in f.type], dtype=np.str_).reshape(total),
        boxes=Boxes(center, size, yaw, np.zeros((total, 1), dtype=np.float32)),
        score=cat([f.score for f in frames]) if frames else np.zeros(0),
        occluded=cat([f.occluded for f in frames]) if frames else np.zeros(0, np.int64),
        truncated=cat([f.truncated for f in frames]) if frames else np.zeros(0),
        height_px=np.where(has_image, np.abs(bbox[:, 3] - bbox[:, 1]), pinhole),
        dist=np.linalg.norm(center, axis=1),
    )


def _in_range(flat: _Flat, max_range: float | None) -> NDArray[np.bool_]:
    return np.ones(len(flat.dist), dtype=bool) if max_range is None else flat.dist < max_range


def _padded(frame: I64, n_frames: int) -> I64:
    """``(F, Kmax)`` row indices of each frame's entries in order (-1 = padding)."""
    counts = np.bincount(frame, minlength=n_frames)
    width = int(counts.max(initial=0))
    out = np.full((n_frames, width), -1, dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    order = np.argsort(frame, kind="stable")
    out[frame[order], np.arange(len(frame)) - starts[frame[order]]] = order
    return out


def _take(flat: _Flat, idx: I64) -> Boxes:
    b = flat.boxes
    return Boxes(b.center[idx], b.size[idx], b.yaw[idx], b.probs[idx])


# ---------------------------------------------------------------------------- KITTI
def _kitti_match(
    ov: F64,
    ign_gt: I64,
    ign_det: I64,
    score: F64,
    thresholds: F64,
    min_overlap: float,
    compute_fp: bool,
) -> tuple[I64, I64, I64, F64]:
    """KITTI's ``compute_statistics`` for all frames and thresholds at once.

    ``ov`` (F, D, G) IoU of prediction d with ground truth g (padding: -1); ``ign_gt`` (F, G),
    ``ign_det`` (F, D) in {-1, 0, 1} (padding -1); ``score`` (F, D); ``thresholds`` (T,).
    Returns tp, fp, fn (T,) and the (F, G) scores of the TPs at the first threshold (NaN
    where none). Sequential over the ground truth of a frame, as the original.
    """
    T = thresholds.shape[0]
    F, D, G = ov.shape
    if D == 0:  # nothing predicted: every valid ground truth is missed
        zero = np.zeros(T, dtype=np.int64)
        return zero, zero, np.full(T, int((ign_gt == 0).sum())), np.full((F, G), np.nan)
    avail = (ign_det != -1)[None] & (score[None] >= thresholds[:, None, None])  # (T, F, D)
    taken = np.zeros((T, F, D), dtype=bool)
    tp, fn = np.zeros(T, dtype=np.int64), np.zeros(T, dtype=np.int64)
    tp_score = np.full((F, G), np.nan)
    det_valid, det_ignored = (ign_det == 0)[None], (ign_det == 1)[None]
    for i in range(G):  # loop over the ground-truth slot of every frame; vectorised over F, T
        gi = ign_gt[:, i][None, :]  # (1, F)
        ov_i = np.broadcast_to(ov[None, :, :, i], (T, F, D))
        cand = avail & ~taken & (ov_i > min_overlap) & (gi != -1)[..., None]
        if compute_fp:
            valid = cand & det_valid
            best = np.where(valid, ov_i, -np.inf).argmax(axis=-1)
            ignored = cand & det_ignored
            chosen = np.where(valid.any(axis=-1), best, ignored.argmax(axis=-1))
        else:
            chosen = np.where(cand, score[None], -np.inf).argmax(axis=-1)
        has = cand.any(axis=-1)  # (T, F)
        chosen_ign = np.take_along_axis(np.broadcast_to(ign_det, (T, F, D)), chosen[..., None], -1)
        chosen_ignored = chosen_ign[..., 0] == 1
        fn += ((~has) & (gi == 0)).sum(axis=-1)
        is_tp = has & (gi == 0) & ~chosen_ignored
        tp += is_tp.sum(axis=-1)
        hit = np.zeros((T, F, D), dtype=bool)
        np.put_along_axis(hit, chosen[..., None], has[..., None], axis=-1)
        taken |= hit
        picked = np.take_along_axis(score, chosen[0][:, None], axis=1)[:, 0]
        tp_score[:, i] = np.where(is_tp[0], picked, np.nan)
    fp = (avail & det_valid & ~taken).sum(axis=(1, 2)).astype(np.int64)
    return tp, fp, fn, tp_score


def _kitti_thresholds(scores: F64, num_gt: int) -> F64:
    """KITTI's ``get_thresholds``: the TP scores where recall passes each 1/40 step."""
    s = np.sort(scores)[::-1]
    out: list[float] = []
    current = 0.0
    last = len(s) - 1
    for i, v in enumerate(s.tolist()):  # loop over TP scores (boxes, not points)
        left = (i + 1) / num_gt
        right = (i + 2) / num_gt if i < last else left
        if (right - current) < (current - left) and i < last:
            continue
        out.append(v)
        current += 1 / (N_SAMPLE_PTS - 1.0)
    return np.asarray(out[:N_SAMPLE_PTS], dtype=np.float64)


def _kitti_flags(
    gt: _Flat, pred: _Flat, cls: str, difficulty: int, max_range: float | None
) -> tuple[I64, I64]:
    """``ign_gt`` and ``ign_det`` (-1 / 0 / 1) of every row for one class and difficulty."""
    neighbour = np.isin(gt.kind, NEIGHBOURS.get(cls, ()))
    hard = (
        (gt.occluded > MAX_OCCLUSION[difficulty])
        | (gt.truncated > MAX_TRUNCATION[difficulty])
        | (gt.height_px <= MIN_HEIGHT_PX[difficulty])
    )
    same = gt.kind == cls
    ign_gt = np.where(same & ~hard, 0, np.where(neighbour | same, 1, -1))
    ign_gt = np.where(_in_range(gt, max_range), ign_gt, -1)
    # as the original: a small prediction of *any* class is ignored (it can absorb a match)
    small = pred.height_px < MIN_HEIGHT_PX[difficulty]
    ign_det = np.where(small, 1, np.where(pred.kind == cls, 0, -1))
    ign_det = np.where(_in_range(pred, max_range), ign_det, -1)
    return ign_gt.astype(np.int64), ign_det.astype(np.int64)


def _overlaps(gt: _Flat, pred: _Flat, gslot: I64, dslot: I64, kind: Overlap) -> F64:
    """``(F, D, G)`` IoU of the padded predictions and ground truth of each frame (-1: pad)."""
    F = gslot.shape[0]
    ov = np.full((F, dslot.shape[1], gslot.shape[1]), -1.0)
    pair = (dslot[:, :, None] >= 0) & (gslot[:, None, :] >= 0)
    f, d, g = np.nonzero(pair)
    ov[f, d, g] = paired_iou(_take(pred, dslot[f, d]), _take(gt, gslot[f, g]), kind)
    return ov


def _gather(values: I64 | F64, slot: I64, fill: float) -> Any:
    return (
        np.where(slot >= 0, values[np.maximum(slot, 0)], fill)
        if values.size
        else np.full(slot.shape, fill)
    )


def kitti_class_ap(
    gt: _Flat, pred: _Flat, n_frames: int, cls: str, kind: Overlap, max_range: float | None
) -> tuple[list[float | None], list[int]]:
    """AP_R40 for the three difficulties of ``cls`` and the number of valid ground truth."""
    rows_gt = np.flatnonzero((gt.kind == cls) | np.isin(gt.kind, NEIGHBOURS.get(cls, ())))
    rows_det = np.arange(len(pred.kind))  # small predictions of other classes take part
    gslot = _padded(gt.frame[rows_gt], n_frames)
    dslot = _padded(pred.frame[rows_det], n_frames)
    gslot = np.where(gslot >= 0, rows_gt[np.maximum(gslot, 0)] if rows_gt.size else -1, -1)
    dslot = np.where(dslot >= 0, rows_det[np.maximum(dslot, 0)] if rows_det.size else -1, -1)
    ov = _overlaps(gt, pred, gslot, dslot, kind)
    score = _gather(pred.score, dslot, -np.inf)
    aps: list[float | None] = []
    counts: list[int] = []
    for d in range(len(DIFFICULTIES)):
        ig, idt = _kitti_flags(gt, pred, cls, d, max_range)
        ign_gt = _gather(ig, gslot, -1).astype(np.int64)
        ign_det = _gather(idt, dslot, -1).astype(np.int64)
        num_gt = int((ign_gt == 0).sum())
        counts.append(num_gt)
        if num_gt == 0:
            aps.append(None)
            continue
        thr = np.zeros(1)
        _, _, _, tps = _kitti_match(ov, ign_gt, ign_det, score, thr, MIN_OVERLAP[cls], False)
        thresholds = _kitti_thresholds(tps[np.isfinite(tps)], num_gt)
        precision = np.zeros(N_SAMPLE_PTS)
        if thresholds.size:
            tp, fp, _, _ = _kitti_match(
                ov, ign_gt, ign_det, score, thresholds, MIN_OVERLAP[cls], True
            )
            prec = tp / np.maximum(tp + fp, 1)
            precision[: prec.size] = np.maximum.accumulate(prec[::-1])[::-1]
        aps.append(float(precision[1:].sum() / (N_SAMPLE_PTS - 1)))
    return aps, counts


def _mean(values: Sequence[float | None]) -> float | None:
    got = [v for v in values if v is not None]
    return float(np.mean(got)) if got else None


def kitti_ap(
    gt: Sequence[BoxArrays],
    pred: Sequence[BoxArrays],
    classes: Sequence[str] = CLASSES,
    max_range: float | None = None,
) -> dict[str, Any]:
    """KITTI AP_R40 (module docstring) of paired frames.

    Returns ``{"bev"|"3d": {class: {difficulty: AP or None}}, "map": {"bev"|"3d":
    {difficulty: mean over classes with ground truth}}, "num_gt": {class: {difficulty: n}},
    "min_overlap": {class: IoU}}``.
    """
    g, p = _check_pairs(gt, pred)
    out: dict[str, Any] = {"bev": {}, "3d": {}, "map": {}, "num_gt": {}, "min_overlap": {}}
    for cls in classes:
        key = cls.lower()
        if key not in MIN_OVERLAP:
            raise DataError("classes", f"no KITTI minimum overlap for {cls!r}")
        out["min_overlap"][cls] = MIN_OVERLAP[key]
        for kind in OVERLAPS:
            aps, counts = kitti_class_ap(g, p, len(gt), key, kind, max_range)
            out[kind][cls] = dict(zip(DIFFICULTIES, aps, strict=True))
            out["num_gt"][cls] = dict(zip(DIFFICULTIES, counts, strict=True))
    for kind in OVERLAPS:
        out["map"][kind] = {d: _mean([out[kind][c][d] for c in classes]) for d in DIFFICULTIES}
    return out


def _check_pairs(gt: Sequence[BoxArrays], pred: Sequence[BoxArrays]) -> tuple[_Flat, _Flat]:
    if len(gt) != len(pred):
        raise DataError("pred", f"{len(pred)} prediction frames but {len(gt)} ground-truth frames")
    return _flatten(gt), _flatten(pred)


# ---------------------------------------------------------------------------- Argoverse 2
def _wrap(a: F64) -> F64:
    return np.asarray((a + np.pi) % (2 * np.pi) - np.pi)


def _av2_assign(
    gt: _Flat, pred: _Flat, n_frames: int, cls: str, max_range: float | None
) -> tuple[I64, F64, I64, int]:
    """Evaluated predictions of ``cls`` by descending score (global, stable), the centre
    distance to the ground truth each is matched to (inf: an FP at every threshold), that
    ground truth's row (-1) and the number of evaluated ground truth."""
    g_rows = np.flatnonzero((gt.kind == cls) & _in_range(gt, max_range))
    d_rows = np.flatnonzero((pred.kind == cls) & _in_range(pred, max_range))
    # per frame by descending score (stable in file order); at most 100 per frame
    d_rows = d_rows[np.lexsort((pred.pos[d_rows], -pred.score[d_rows], pred.frame[d_rows]))]
    first = np.searchsorted(pred.frame[d_rows], pred.frame[d_rows], side="left")
    d_rows = d_rows[np.arange(d_rows.size) - first < AV2_MAX_DETECTIONS]
    gslot = _padded(gt.frame[g_rows], n_frames)
    gslot = np.where(gslot >= 0, g_rows[np.maximum(gslot, 0)] if g_rows.size else -1, -1)
    cand = gslot[pred.frame[d_rows]]  # (Dn, Gmax) ground truth of the prediction's frame
    gc = gt.boxes.center[np.maximum(cand, 0)]
    dist = np.linalg.norm(gc - pred.boxes.center[d_rows][:, None, :], axis=-1)
    dist = np.where(cand >= 0, dist, np.inf)
    nearest = dist.argmin(axis=1) if cand.shape[1] else np.zeros(d_rows.size, dtype=np.int64)
    has_gt = (cand >= 0).any(axis=1) if cand.shape[1] else np.zeros(d_rows.size, dtype=bool)
    match = np.where(
        has_gt, np.take_along_axis(cand, nearest[:, None], 1)[:, 0] if cand.shape[1] else -1, -1
    )
    d = np.where(
        has_gt,
        np.take_along_axis(dist, nearest[:, None], 1)[:, 0] if cand.shape[1] else np.inf,
        np.inf,
    )
    # only the first (highest-scoring) prediction to pick a ground truth can be its TP
    _, firsts = np.unique(
        np.where(match >= 0, match, -1 - np.arange(match.size)), return_index=True
    )
    is_first = np.zeros(match.size, dtype=bool)
    is_first[firsts] = True
    d = np.where(is_first & (match >= 0), d, np.inf)
    match = np.where(np.isfinite(d), match, -1)
    order = np.argsort(-pred.score[d_rows], kind="stable")
    return d_rows[order], d[order], match[order], int(g_rows.size)


def _av2_ap(tps: NDArray[np.bool_], num_gt: int) -> float:
    """av2's ``compute_average_precision``: 101-point interpolated AP of ranked TPs."""
    cum_tp = np.cumsum(tps)
    cum_fp = np.cumsum(~tps)
    precision = cum_tp / (cum_tp + cum_fp + _AV2_EPS)
    recall = cum_tp / num_gt
    precision = np.maximum.accumulate(precision[::-1])[::-1]
    grid = np.linspace(0, 1, AV2_RECALL_SAMPLES)
    if not tps.size:
        return 0.0
    return float(np.interp(grid, recall, precision, right=0).mean())


def argoverse_distances(gt: BoxArrays, pred: BoxArrays, classes: Sequence[str] = CLASSES) -> F64:
    """Argoverse 2's assignment in one frame, per predicted box in file order: the centre
    distance (m) to the ground truth it is matched to, so that it is a TP at every threshold
    above it; ``inf`` when it matches none (not the highest-scoring claimant of its nearest
    ground truth of the class, a class outside ``classes``, beyond the 100 per class)."""
    g, p = _check_pairs([gt], [pred])
    out = np.full(len(pred.type), np.inf)
    for cls in classes:
        rows, dist, _, _ = _av2_assign(g, p, 1, cls.lower(), None)
        out[rows] = dist
    return out


def argoverse_ap(
    gt: Sequence[BoxArrays],
    pred: Sequence[BoxArrays],
    classes: Sequence[str] = CLASSES,
    max_range: float | None = None,
    thresholds: Sequence[float] = AV2_THRESHOLDS_M,
) -> dict[str, Any]:
    """Argoverse 2 centre-distance AP (module docstring) of paired frames.

    Returns ``{"ap": {class: AP or None}, "ap_by_threshold": {class: {"0.5": AP, ...}},
    "ate"|"ase"|"aoe": {class: mean error over the TPs at 2 m or None}, "map": mean AP over
    classes with ground truth, "num_gt": {class: n}, "thresholds": [...]}``.
    """
    g, p = _check_pairs(gt, pred)
    out: dict[str, Any] = {
        "ap": {},
        "ap_by_threshold": {},
        "ate": {},
        "ase": {},
        "aoe": {},
        "num_gt": {},
        "thresholds": [float(t) for t in thresholds],
    }
    for cls in classes:
        rows, dist, match, num_gt = _av2_assign(g, p, len(gt), cls.lower(), max_range)
        out["num_gt"][cls] = num_gt
        if num_gt == 0:
            out["ap"][cls] = None
            out["ap_by_threshold"][cls] = {f"{t:g}": None for t in thresholds}
            for err in ("ate", "ase", "aoe"):
                out[err][cls] = None
            continue
        by_t = {f"{t:g}": _av2_ap(dist < t, num_gt) for t in thresholds}
        out["ap_by_threshold"][cls] = by_t
        out["ap"][cls] = float(np.mean(list(by_t.values())))
        tp = dist < AV2_TP_THRESHOLD_M
        dr, gr = rows[tp], match[tp]
        ds, gs = p.boxes.size[dr], g.boxes.size[gr]
        errors = {
            "ate": np.linalg.norm(p.boxes.center[dr] - g.boxes.center[gr], axis=1),
            # av2's aligned "IoU": product of the smaller over product of the larger dims
            "ase": 1 - np.prod(np.minimum(ds, gs), axis=1) / np.prod(np.maximum(ds, gs), axis=1),
            "aoe": np.abs(_wrap(p.boxes.yaw[dr] - g.boxes.yaw[gr])),
        }
        for err, vals in errors.items():
            out[err][cls] = float(vals.mean()) if vals.size else None
    out["map"] = _mean([out["ap"][c] for c in classes])
    return out


def evaluate_boxes(
    gt: Sequence[BoxArrays],
    pred: Sequence[BoxArrays],
    classes: Sequence[str] = CLASSES,
    max_range: float | None = None,
) -> dict[str, Any]:
    """Both metrics: ``{"kitti": kitti_ap(...), "argoverse": argoverse_ap(...), "frames": F}``."""
    return {
        "frames": len(gt),
        "kitti": kitti_ap(gt, pred, classes, max_range),
        "argoverse": argoverse_ap(gt, pred, classes, max_range),
    }
