"""Temperature scaling: make a network's probabilities mean what they say.

The concordance compares raw confidences *across* teachers (``T* = argmax_T max_k y^T_k``)
and adds agreement on top of them, so a teacher that is over-confident (typical after
many epochs on a few labeled frames) wins the strongest-opinion vote whether or not it
is right, and ``c = min(1, y* + lambda * agree)`` saturates at 1. One scalar temperature
per teacher, fitted on held-out labeled frames by minimising the negative log-likelihood
(Guo et al., 2017), fixes the scale without changing any argmax.

Temperatures calibrate each teacher; they do not calibrate the concordance confidence
``c`` built from them (the strongest of three opinions plus an agreement bonus is not a
probability). :class:`ConfidenceMap` does that: a monotone map from ``c`` to the share of
right pseudo-labels, fitted by isotonic regression on labeled frames the teachers did not
train on.
"""

from __future__ import annotations

from collections.abc import Collection
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.optimize import isotonic_regression, minimize_scalar
from scipy.special import logsumexp

F32 = npt.NDArray[np.float32]

# Bounds of the temperature search; outside them the data, not the scale, is the problem.
T_MIN, T_MAX = 0.05, 20.0


def nll(
    logits: F32,
    labels: npt.NDArray[np.integer],
    temperature: float,
    ignore: Collection[int] = (),
) -> float:
    """Mean negative log-likelihood of ``labels`` (N,) under ``softmax(logits / T)``,
    ``logits`` (N, K) float32; nats per point, points labeled in ``ignore`` excluded."""
    if ignore:
        keep = ~np.isin(labels, list(ignore))
        logits, labels = logits[keep], labels[keep]
    if len(labels) == 0:
        return 0.0
    z = logits.astype(np.float64) / temperature
    picked = np.take_along_axis(z, labels.astype(np.int64)[:, None], axis=1)[:, 0]
    return float(np.mean(logsumexp(z, axis=1) - picked))


def fit_temperature(
    logits: F32,
    labels: npt.NDArray[np.integer],
    ignore: Collection[int] = (0,),
    max_points: int = 200_000,
) -> float:
    """The temperature T > 0 minimising the NLL of ``softmax(logits / T)``.

    ``logits``: (N, K) float32; ``labels``: (N,) training ids, ids in ``ignore`` excluded.
    At most ``max_points`` points are used (an evenly strided subset: one scalar needs
    few). Returns 1.0 when no point is labeled.
    """
    keep = np.flatnonzero(~np.isin(labels, list(ignore)))
    if len(keep) == 0:
        return 1.0
    keep = keep[:: max(1, len(keep) // max_points)]
    z, y = logits[keep], labels[keep]
    res = minimize_scalar(
        lambda lt: nll(z, y, float(np.exp(lt))),
        bounds=(np.log(T_MIN), np.log(T_MAX)),
        method="bounded",
        options={"xatol": 1e-3},
    )
    return float(np.exp(res.x))


@dataclass(frozen=True)
class ConfidenceMap:
    """A non-decreasing map of a confidence in [0, 1] to the probability of being right:
    piecewise linear through the knots ``x`` (B,) float64, strictly increasing, and ``y``
    (B,) float64, non-decreasing, both in [0, 1]; constant beyond the end knots."""

    x: npt.NDArray[np.float64]
    y: npt.NDArray[np.float64]

    def __call__(self, confidence: npt.ArrayLike) -> F32:
        """The mapped confidences, float32 of ``confidence``'s shape."""
        c = np.asarray(confidence, dtype=np.float64)
        return np.interp(c, self.x, self.y).astype(np.float32)

    def to_dict(self) -> dict[str, list[float]]:
        return {
            "x": [round(float(v), 6) for v in self.x],
            "y": [round(float(v), 6) for v in self.y],
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ConfidenceMap:
        x, y = np.asarray(d["x"], np.float64), np.asarray(d["y"], np.float64)
        if x.ndim != 1 or x.shape != y.shape or len(x) == 0 or np.any(np.diff(x) <= 0):
            raise ValueError("a confidence map needs equal-length knots with increasing x")
        return cls(x, y)


IDENTITY = ConfidenceMap(np.array([0.0, 1.0]), np.array([0.0, 1.0]))


def fit_confidence_map(
    confidence: npt.ArrayLike, correct: npt.ArrayLike, bins: int = 200
) -> ConfidenceMap:
    """The isotonic regression of ``correct`` (N,) bool on ``confidence`` (N,) in [0, 1].

    The points are pooled first into at most ``bins`` equal-count bins of the sorted
    confidences (each bin: its mean confidence, its share of right points, its count as
    the weight), so the fit costs O(bins) after one sort and the map stays small enough to
    record with a run; a bin spans 1/``bins`` of the points, finer than any 15-bin
    reliability table. Returns the identity without points.
    """
    c = np.asarray(confidence, dtype=np.float64).reshape(-1)
    ok = np.asarray(correct, dtype=bool).reshape(-1)
    if c.shape != ok.shape:
        raise ValueError(f"{c.size} confidences but {ok.size} correctness flags")
    if c.size == 0:
        return IDENTITY
    order = np.argsort(c, kind="stable")
    c, ok = c[order], ok[order]
    # bin edges at equal ranks, merged where a run of equal confidences spans several
    # (saturated c = 1 is common): equal confidences must share one bin and one value
    starts = np.unique(
        np.searchsorted(c, c[np.linspace(0, c.size, bins, endpoint=False).astype(np.int64)])
    )
    count = np.diff(np.append(starts, c.size)).astype(np.float64)
    mean_c = np.add.reduceat(c, starts) / count
    acc = np.add.reduceat(ok.astype(np.float64), starts) / count
    fitted = isotonic_regression(acc, weights=count, increasing=True).x
    return ConfidenceMap(mean_c, np.clip(fitted, 0.0, 1.0))
