"""Student loss: confidence-weighted cross-entropy + Lovász-softmax, ignore label excluded.

``L = (1/M) sum_i c_i CE_i + lovasz_weight * Lovasz(c ⊙ e)`` over the M non-ignored points,
with ``c = 1`` for human labels (METHOD.md "Student loss"). With soft targets ``q_i`` (a
distribution per point, e.g. the teacher's probabilities) ``CE_i = -sum_k q_ik log p_ik``,
which is the usual cross-entropy for a one-hot ``q_i``; Lovász keeps the hard labels.
Unlike the paper's reference code, ignored points are not counted in M and CE is not rescaled.

Weighting the Lovász term: the Lovász extension is positively homogeneous, so multiplying
each point's error ``e_i = |1[y_i = k] - p_ik|`` by ``c_i`` before sorting gives exactly
``c * Lovasz`` when every point has the same confidence c, matching ``c * L_task``; a
point with ``c = 0`` contributes nothing.
"""

from __future__ import annotations

import torch
import torch.nn.functional as nnf
from torch import Tensor

from models.errors import DataError

IGNORE_ID = 0


def _check_inputs(scores: Tensor, labels: Tensor, weights: Tensor | None, what: str) -> None:
    if scores.ndim != 2:
        raise DataError(what, f"expected (N, K), got shape {tuple(scores.shape)}")
    if labels.ndim != 1 or labels.shape[0] != scores.shape[0]:
        raise DataError("labels", f"expected ({scores.shape[0]},), got shape {tuple(labels.shape)}")
    if labels.dtype not in (torch.int64, torch.int32, torch.int16, torch.uint8):
        raise DataError("labels", f"expected an integer tensor, got {labels.dtype}")
    if labels.numel() and (int(labels.min()) < 0 or int(labels.max()) >= scores.shape[1]):
        raise DataError("labels", f"ids must lie in [0, {scores.shape[1] - 1}]")
    if weights is not None and (weights.ndim != 1 or weights.shape[0] != scores.shape[0]):
        got = tuple(weights.shape)
        raise DataError("weights", f"expected ({scores.shape[0]},), got shape {got}")


def _at_least_float32(x: Tensor) -> Tensor:
    """bf16/fp16 (autocast) -> float32 so sorting and cumulative sums stay exact enough."""
    return x if x.dtype == torch.float64 else x.float()


def lovasz_softmax(
    probs: Tensor,
    labels: Tensor,
    weights: Tensor | None = None,
    ignore_index: int = IGNORE_ID,
) -> Tensor:
    """Lovász-softmax loss averaged over the classes present among non-ignored labels.

    ``probs``: ``(N, K)`` float softmax probabilities; ``labels``: ``(N,)`` int64 training
    ids; ``weights``: ``(N,)`` float confidences in [0, 1] (``None`` = 1) that scale each
    point's errors. Returns a scalar tensor (0 with grad when no point is kept). All classes
    are handled at once: one sort of the ``(M, K)`` error matrix along the point axis.
    """
    _check_inputs(probs, labels, weights, "probs")
    keep = labels != ignore_index
    p = _at_least_float32(probs[keep])
    y = labels[keep].long()
    if y.numel() == 0:
        return probs.sum() * 0.0
    fg = nnf.one_hot(y, num_classes=p.shape[1]).to(p.dtype)  # (M, K)
    err = (fg - p).abs()
    if weights is not None:
        err = err * weights[keep].to(p.dtype)[:, None]
    err_sorted, order = torch.sort(err, dim=0, descending=True)
    fg_sorted = torch.gather(fg, 0, order)
    # gradient of the Lovász extension of the Jaccard loss (Berman et al. 2018, Alg. 1)
    gts = fg_sorted.sum(dim=0)
    inter = gts - fg_sorted.cumsum(dim=0)
    union = gts + (1.0 - fg_sorted).cumsum(dim=0)
    jac = 1.0 - inter / union
    grad = torch.cat([jac[:1], jac[1:] - jac[:-1]], dim=0)
    per_class = (err_sorted * grad).sum(dim=0)  # (K,)
    present = gts > 0
    return per_class[present].mean()


def weighted_cross_entropy(
    logits: Tensor,
    labels: Tensor,
    weights: Tensor | None = None,
    ignore_index: int = IGNORE_ID,
    class_weights: Tensor | None = None,
    soft: Tensor | None = None,
) -> Tensor:
    """``sum_i c_i w_{y_i} CE_i / M`` over the M non-ignored points; ``logits: (N, K)``
    float; ``class_weights``: ``(K,)`` float ``w`` (``None`` = 1 for every class);
    ``soft``: ``(N, K)`` target distributions (``None`` = one-hot ``labels``), then
    ``CE_i = -sum_k w_k q_ik log p_ik``."""
    _check_inputs(logits, labels, weights, "logits")
    if soft is not None and soft.shape != logits.shape:
        got = tuple(soft.shape)
        raise DataError("soft", f"expected {tuple(logits.shape)}, got shape {got}")
    if class_weights is not None:
        k = logits.shape[1]
        if class_weights.shape != (k,):
            got = tuple(class_weights.shape)
            raise DataError("class_weights", f"expected ({k},), got shape {got}")
        if not bool(class_weights.isfinite().all()) or bool((class_weights < 0).any()):
            raise DataError("class_weights", "must be finite and non-negative")
        class_weights = class_weights.to(device=logits.device, dtype=torch.float32)
    y = labels.long()
    keep = y != ignore_index
    if soft is None:
        ce = nnf.cross_entropy(
            _at_least_float32(logits),
            y,
            weight=class_weights,
            reduction="none",
            ignore_index=ignore_index,
        )
    else:
        q = soft.to(device=logits.device, dtype=torch.float32)
        if class_weights is not None:
            q = q * class_weights[None, :]
        logp = torch.log_softmax(_at_least_float32(logits), dim=1)
        ce = torch.where(keep, -(q * logp).sum(dim=1), torch.zeros((), device=logits.device))
    if weights is not None:
        ce = ce * weights.to(ce.dtype)
    # ignored points already have CE 0; dividing by M (not N) leaves them out of the mean
    return ce.sum() / keep.sum().clamp(min=1)


def student_loss(
    logits: Tensor,
    labels: Tensor,
    weights: Tensor | None = None,
    ignore_index: int = IGNORE_ID,
    lovasz_weight: float = 1.0,
    class_weights: Tensor | None = None,
    soft: Tensor | None = None,
) -> Tensor:
    """Confidence-weighted CE + ``lovasz_weight`` x weighted Lovász-softmax; a scalar.

    ``logits``: ``(N, K)`` float (any dtype; computed in float32); ``labels``: ``(N,)``
    int64 training ids with ``ignore_index`` for don't-care; ``weights``: ``(N,)`` float
    confidences c in [0, 1] (``None`` = human labels, c = 1); ``class_weights``: ``(K,)``
    per-class factors of the cross-entropy only (Lovász-softmax already averages over the
    classes present); ``soft``: ``(N, K)`` target distributions of the CE term
    (:func:`weighted_cross_entropy`). Returns 0 (with grad) when every point is ignored.
    """
    if (
        weights is not None
        and weights.numel()
        and (
            bool((weights < 0).any())
            or bool((weights > 1).any())
            or not bool(weights.isfinite().all())
        )
    ):
        raise DataError("weights", "confidences must be finite and lie in [0, 1]")
    ce = weighted_cross_entropy(logits, labels, weights, ignore_index, class_weights, soft)
    if lovasz_weight == 0.0:
        return ce
    probs = torch.softmax(_at_least_float32(logits), dim=1)
    return ce + lovasz_weight * lovasz_softmax(probs, labels, weights, ignore_index)
