"""Per-box concordance of detection teachers (METHOD.md, "Concordance for object detection").

1. Pool the boxes of all teachers. A box's *strength* is its teacher's strongest opinion,
   ``max_k p_k``. Greedily: take the strongest remaining box (ties: lowest teacher, then
   lowest box index), gather every remaining box whose IoU with it is above
   ``iou_threshold``, remove that cluster, repeat.
2. In a cluster each teacher contributes the class probabilities of its strongest box in the
   cluster (a teacher without a box there contributes nothing, so it cannot agree). The
   per-point rule applies: ``T*`` = teacher of the seed box (the strongest), ``k*`` = its
   argmax (lowest class wins ties), ``c = min(1, y* + lam * #{other teachers voting k*})``.
3. Geometry is the strongest box's, unchanged (a confidence-weighted fusion would average
   yaw across the +-pi wrap and blur sizes of disagreeing teachers; the strongest box is
   a box some network really produced).
4. Clusters with ``c < theta`` (global, or per class indexed by k*) are marked not kept:
   they are *don't care* regions, returned so that a detector loss can mask them.

IoU is rotated: ``"bev"`` = intersection over union of the rotated footprints in the
ground plane; ``"3d"`` = rotated footprint intersection x vertical overlap over the union
of volumes. The intersection polygon is computed vectorised for one box against many: its
vertices are the corners of each rectangle inside the other plus all edge crossings,
ordered by angle around their centroid (the intersection of convex sets is convex).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from models.concordance import agreement_confidence, below_threshold, check_lambda, vote_stats
from models.errors import DataError

IGNORE_ID = 0
MAX_TEACHERS = 64
_EPS = 1e-9

F64 = NDArray[np.float64]
IoUKind = Literal["bev", "3d"]


@dataclass(frozen=True)
class Boxes:
    """``N`` oriented 3D boxes of one teacher.

    ``center``: ``(N, 3)`` float64 x, y, z (m, box centre); ``size``: ``(N, 3)`` float64
    length (along heading), width, height (m, > 0); ``yaw``: ``(N,)`` float64 heading about
    +z (rad); ``probs``: ``(N, K)`` float32 class probabilities.
    """

    center: F64
    size: F64
    yaw: F64
    probs: NDArray[np.float32]

    @classmethod
    def from_arrays(
        cls,
        center: ArrayLike,
        size: ArrayLike,
        yaw: ArrayLike,
        probs: ArrayLike,
        name: str = "boxes",
    ) -> Boxes:
        """Validate and convert; errors name ``name.field`` and the reason."""
        c = _rows(center, 3, f"{name}.center")
        n = c.shape[0]
        s = _rows(size, 3, f"{name}.size")
        y = np.asarray(yaw, dtype=np.float64).reshape(-1)
        p = np.asarray(probs, dtype=np.float32)
        if p.ndim != 2 or p.shape[0] != n or p.shape[1] < 1:
            raise DataError(f"{name}.probs", f"expected ({n}, K), got shape {p.shape}")
        if s.shape[0] != n or y.shape[0] != n:
            raise DataError(name, f"center has {n} rows, size {s.shape[0]}, yaw {y.shape[0]}")
        checks: tuple[tuple[str, NDArray[np.floating[Any]]], ...] = (
            ("center", c),
            ("size", s),
            ("yaw", y),
            ("probs", p),
        )
        for field, arr in checks:
            if not np.isfinite(arr).all():
                raise DataError(f"{name}.{field}", "contains NaN or infinite values")
        if n and (s <= 0).any():
            raise DataError(f"{name}.size", "box sizes must be > 0")
        if p.size and (p.min() < -1e-3 or p.max() > 1 + 1e-3):
            raise DataError(f"{name}.probs", "probabilities must lie in [0, 1]")
        return cls(c, s, y, p)

    def __len__(self) -> int:
        return int(self.center.shape[0])

    def corners_bev(self) -> F64:
        """``(N, 4, 2)`` footprint corners, counter-clockwise."""
        half = self.size[:, None, :2] / 2 * np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]])
        cos, sin = np.cos(self.yaw)[:, None], np.sin(self.yaw)[:, None]
        x = half[..., 0] * cos - half[..., 1] * sin
        y = half[..., 0] * sin + half[..., 1] * cos
        return np.stack([x, y], axis=-1) + self.center[:, None, :2]


def _rows(values: ArrayLike, width: int, what: str) -> F64:
    arr = np.asarray(values, dtype=np.float64)
    if arr.size == 0:
        return arr.reshape(0, width)
    if arr.ndim != 2 or arr.shape[1] != width:
        raise DataError(what, f"expected (N, {width}), got shape {arr.shape}")
    return arr


def _inside(points: F64, box: Boxes) -> NDArray[np.bool_]:
    """``points: (M, P, 2)`` in the footprint of ``box`` row m (``(M,)`` boxes) -> ``(M, P)``."""
    d = points - box.center[:, None, :2]
    cos, sin = np.cos(box.yaw)[:, None], np.sin(box.yaw)[:, None]
    u = d[..., 0] * cos + d[..., 1] * sin
    v = -d[..., 0] * sin + d[..., 1] * cos
    tol = 1e-7 * (1 + box.size[:, None, :2].max(axis=-1))
    half_l, half_w = box.size[:, None, 0] / 2 + tol, box.size[:, None, 1] / 2 + tol
    return np.asarray((np.abs(u) <= half_l) & (np.abs(v) <= half_w))


def _edge_crossings(a: F64, b: F64) -> tuple[F64, NDArray[np.bool_]]:
    """Crossings of the 4 edges of ``a: (M, 4, 2)`` with those of ``b`` -> ``(M, 16, 2)``."""
    p, r = a[:, :, None, :], (np.roll(a, -1, axis=1) - a)[:, :, None, :]
    q, s = b[:, None, :, :], (np.roll(b, -1, axis=1) - b)[:, None, :, :]
    denom = r[..., 0] * s[..., 1] - r[..., 1] * s[..., 0]
    qp = q - p
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (qp[..., 0] * s[..., 1] - qp[..., 1] * s[..., 0]) / denom
        u = (qp[..., 0] * r[..., 1] - qp[..., 1] * r[..., 0]) / denom
    ok = (np.abs(denom) > _EPS) & (t >= -_EPS) & (t <= 1 + _EPS) & (u >= -_EPS) & (u <= 1 + _EPS)
    pts = p + np.where(ok, t, 0.0)[..., None] * r
    m = a.shape[0]
    return pts.reshape(m, 16, 2), ok.reshape(m, 16)


def _convex_area(points: F64, valid: NDArray[np.bool_]) -> F64:
    """Area of the convex polygon through the valid ``points: (M, P, 2)`` -> ``(M,)``."""
    n = valid.sum(axis=1)
    cen = (points * valid[..., None]).sum(axis=1) / np.maximum(n, 1)[:, None]
    ang = np.arctan2(points[..., 1] - cen[:, None, 1], points[..., 0] - cen[:, None, 0])
    order = np.argsort(np.where(valid, ang, np.inf), axis=1, kind="stable")
    pts = np.take_along_axis(points, order[..., None], axis=1)
    ok = np.take_along_axis(valid, order, axis=1)
    # invalid slots (sorted last) repeat the last valid vertex: zero-length edges add 0
    last = np.maximum(n - 1, 0)
    fill = np.take_along_axis(pts, last[:, None, None].repeat(2, axis=2), axis=1)
    pts = np.where(ok[..., None], pts, fill)
    nxt = np.roll(pts, -1, axis=1)
    area = 0.5 * np.abs((pts[..., 0] * nxt[..., 1] - nxt[..., 0] * pts[..., 1]).sum(axis=1))
    return np.where(n >= 3, area, 0.0)


def _take(boxes: Boxes, idx: NDArray[np.int64]) -> Boxes:
    return Boxes(boxes.center[idx], boxes.size[idx], boxes.yaw[idx], boxes.probs[idx])


def box_iou(one: Boxes, many: Boxes, kind: IoUKind = "bev") -> F64:
    """IoU of the single box ``one`` (length 1) with each of ``many`` -> ``(M,)`` float64."""
    if len(one) != 1:
        raise DataError("one", f"expected exactly one box, got {len(one)}")
    return paired_iou(_take(one, np.zeros(len(many), dtype=np.int64)), many, kind)


def paired_iou(a: Boxes, b: Boxes, kind: IoUKind = "bev") -> F64:
    """IoU of row ``i`` of ``a`` with row ``i`` of ``b`` (same length ``M``) -> ``(M,)`` float64.

    A pairwise matrix is this applied to the repeated rows of both (see
    :mod:`models.box_metrics`); class probabilities are not used."""
    m = len(a)
    if len(b) != m:
        raise DataError("boxes", f"paired IoU needs equal lengths, got {m} and {len(b)}")
    if m == 0:
        return np.zeros(0, dtype=np.float64)
    ca, cb = a.corners_bev(), b.corners_bev()
    cross, cross_ok = _edge_crossings(ca, cb)
    pts = np.concatenate([ca, cb, cross], axis=1)
    ok = np.concatenate([_inside(ca, b), _inside(cb, a), cross_ok], axis=1)
    area_a = a.size[:, 0] * a.size[:, 1]
    area_b = b.size[:, 0] * b.size[:, 1]
    # The inside test's tolerance lets a corner a hair outside the other box into the hull
    # (two unit squares 6e-8 rad apart gave an IoU of 1 + 6e-8); no overlap exceeds the
    # smaller footprint, and with that bound the IoU stays <= 1.
    inter = np.minimum(_convex_area(pts, ok), np.minimum(area_a, area_b))
    if kind == "bev":
        return np.asarray(inter / np.maximum(area_a + area_b - inter, _EPS))
    if kind != "3d":
        raise DataError("iou_kind", f"must be 'bev' or '3d', got {kind!r}")
    top = np.minimum(a.center[:, 2] + a.size[:, 2] / 2, b.center[:, 2] + b.size[:, 2] / 2)
    bot = np.maximum(a.center[:, 2] - a.size[:, 2] / 2, b.center[:, 2] - b.size[:, 2] / 2)
    vol = inter * np.clip(top - bot, 0.0, None)
    union = area_a * a.size[:, 2] + area_b * b.size[:, 2] - vol
    return np.asarray(vol / np.maximum(union, _EPS))


@dataclass(frozen=True)
class BoxPseudoLabels:
    """One row per cluster, strongest first; ``M`` clusters.

    Geometry of the strongest box: ``center``/``size`` ``(M, 3)`` float64, ``yaw`` ``(M,)``;
    ``label`` int64 k*; ``confidence`` float32 c; ``votes`` uint8 teachers voting k*
    (T* included); ``agreement`` uint64 bitmask of them; ``strongest`` int16 teacher T*;
    ``source`` int64 index of the strongest box in T*'s list; ``members`` ``(M, T)`` int64
    index of each teacher's contributing box (-1: none); ``kept`` bool, False = don't care.
    """

    center: F64
    size: F64
    yaw: F64
    label: NDArray[np.int64]
    confidence: NDArray[np.float32]
    votes: NDArray[np.uint8]
    agreement: NDArray[np.uint64]
    strongest: NDArray[np.int16]
    source: NDArray[np.int64]
    members: NDArray[np.int64]
    kept: NDArray[np.bool_]

    def __len__(self) -> int:
        return int(self.label.shape[0])

    def selected(self) -> BoxPseudoLabels:
        """Only the kept clusters (confidence >= theta)."""
        k = self.kept
        return BoxPseudoLabels(
            self.center[k],
            self.size[k],
            self.yaw[k],
            self.label[k],
            self.confidence[k],
            self.votes[k],
            self.agreement[k],
            self.strongest[k],
            self.source[k],
            self.members[k],
            self.kept[k],
        )


def _near_pairs(pool: Boxes, rank: NDArray[np.int64]) -> tuple[NDArray[np.int64], ...]:
    """Pairs ``(i, j)`` of pool boxes, ``rank[i] < rank[j]``, whose BEV footprints' circumscribed
    circles touch (with a small slack): every pair with a non-zero IoU is among them."""
    n = len(pool)
    radius = 0.5 * np.hypot(pool.size[:, 0], pool.size[:, 1])
    gap = np.linalg.norm(pool.center[:, None, :2] - pool.center[None, :, :2], axis=-1)
    reach = radius[:, None] + radius[None, :]
    near = (gap <= reach * (1 + 1e-6) + 1e-6) & (rank[:, None] < rank[None, :])
    i, j = np.nonzero(near.reshape(n, n))
    return i.astype(np.int64), j.astype(np.int64)


def box_concordance(
    teachers: Sequence[Boxes],
    lam: float = 0.1,
    theta: float | NDArray[np.float32] | None = None,
    iou_threshold: float = 0.5,
    iou_kind: IoUKind = "bev",
) -> BoxPseudoLabels:
    """Cluster the boxes of ``T >= 1`` teachers and score each cluster (module docstring).

    ``teachers``: one :class:`Boxes` per teacher, all with the same K. ``lam`` >= 0;
    ``theta``: ``None``, a float or a ``(K,)`` per-class array; ``iou_threshold`` in [0, 1):
    a box joins the cluster when its IoU with the seed is strictly above it.
    """
    T = len(teachers)
    if not 1 <= T <= MAX_TEACHERS:
        raise DataError("teachers", f"needs 1..{MAX_TEACHERS} teachers, got {T}")
    lam = check_lambda(lam)
    if not 0 <= iou_threshold < 1:
        raise DataError("iou_threshold", f"must lie in [0, 1), got {iou_threshold}")
    if iou_kind not in ("bev", "3d"):
        raise DataError("iou_kind", f"must be 'bev' or '3d', got {iou_kind!r}")
    ks = {b.probs.shape[1] for b in teachers if len(b)} or {teachers[0].probs.shape[1]}
    if len(ks) != 1:
        raise DataError("teachers", f"teachers disagree on the number of classes: {sorted(ks)}")
    K = ks.pop()
    pool = Boxes(
        np.concatenate([b.center for b in teachers]).reshape(-1, 3),
        np.concatenate([b.size for b in teachers]).reshape(-1, 3),
        np.concatenate([b.yaw for b in teachers]).reshape(-1),
        np.concatenate([b.probs.reshape(-1, K) for b in teachers]).astype(np.float32),
    )
    teacher = np.concatenate([np.full(len(b), t, dtype=np.int64) for t, b in enumerate(teachers)])
    local = np.concatenate([np.arange(len(b), dtype=np.int64) for b in teachers])
    choice = pool.probs.argmax(axis=1) if len(pool) else np.zeros(0, dtype=np.int64)
    strength = pool.probs.max(axis=1) if len(pool) else np.zeros(0, dtype=np.float32)
    # strongest first; lexsort keys: last is primary -> ties by teacher, then box index
    order = np.lexsort((local, teacher, -strength.astype(np.float64)))
    remaining = np.ones(len(pool), dtype=bool)
    rank = np.empty(len(pool), dtype=np.int64)
    rank[order] = np.arange(len(pool))
    # IoU is 0 unless the footprints' circumscribed circles meet, so only those pairs are
    # measured, all in one vectorised call; the earlier-ranked box is always the seed's side
    # (``a``) of a pair, as the greedy loop below would pass it.
    first, second = _near_pairs(pool, rank)
    pair_iou = paired_iou(_take(pool, first), _take(pool, second), iou_kind)
    joins = pair_iou > iou_threshold
    first, second = first[joins], second[joins]
    by_seed = np.argsort(first, kind="stable")
    first, second = first[by_seed], second[by_seed]
    starts = np.searchsorted(first, np.arange(len(pool) + 1))
    rows: list[tuple[int, NDArray[np.int64]]] = []
    for seed in order:  # loop over clusters; each step is vectorised over its neighbours
        if not remaining[seed]:
            continue
        near = second[starts[seed] : starts[seed + 1]]
        members = np.concatenate([[seed], near[remaining[near]]]).astype(np.int64)
        remaining[members] = False
        # per teacher, its strongest member (members sorted by global rank)
        members = members[np.argsort(rank[members])]
        _, first = np.unique(teacher[members], return_index=True)
        best = np.full(T, -1, dtype=np.int64)
        best[teacher[members[first]]] = members[first]
        rows.append((int(seed), best))
    M = len(rows)
    seeds = np.array([r[0] for r in rows], dtype=np.int64)
    best_pool = np.array([r[1] for r in rows], dtype=np.int64).reshape(M, T)
    label = choice[seeds].astype(np.int64)
    has = best_pool >= 0
    voted = np.where(has, choice[np.where(has, best_pool, 0)], -1)
    votes, agreement = vote_stats(voted.T, label)
    conf = agreement_confidence(strength[seeds], votes, lam)
    below = np.zeros(M, dtype=bool) if theta is None else below_threshold(conf, label, theta, K)
    return BoxPseudoLabels(
        center=pool.center[seeds],
        size=pool.size[seeds],
        yaw=pool.yaw[seeds],
        label=label,
        confidence=conf,
        votes=votes,
        agreement=agreement,
        strongest=teacher[seeds].astype(np.int16),
        source=local[seeds],
        members=np.where(has, local[np.where(has, best_pool, 0)], -1),
        kept=~below,
    )


def member_spread(teachers: Sequence[Boxes], pl: BoxPseudoLabels) -> tuple[F64, F64]:
    """How far the boxes that vote a cluster's class lie from the cluster's box: the largest
    centre distance (m) and the largest yaw difference modulo pi (rad, in [0, pi/2]: a
    reversed heading has the same footprint) over those members, ``(M,)`` each (0 for a
    cluster with a single voter)."""
    M, T = pl.members.shape
    center = np.zeros((M, T, 3))
    yaw = np.zeros((M, T))
    votes = np.zeros((M, T), dtype=bool)
    for t, b in enumerate(teachers):  # loop over teachers (a handful), vectorised over clusters
        idx = pl.members[:, t]
        has = idx >= 0
        safe = np.where(has, idx, 0)
        if not len(b):
            continue
        center[:, t] = b.center[safe]
        yaw[:, t] = b.yaw[safe]
        votes[:, t] = has & (b.probs[safe].argmax(axis=1) == pl.label)
    dist = np.linalg.norm(center - pl.center[:, None, :], axis=2)
    turn = np.abs((yaw - pl.yaw[:, None] + np.pi / 2) % np.pi - np.pi / 2)
    return (
        np.where(votes, dist, 0.0).max(axis=1, initial=0.0),
        np.where(votes, turn, 0.0).max(axis=1, initial=0.0),
    )
