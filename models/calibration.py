"""Temperature scaling: make a network's probabilities mean what they say.

The concordance compares raw confidences *across* teachers (``T* = argmax_T max_k y^T_k``)
and adds agreement on top of them, so a teacher that is over-confident (typical after
many epochs on a few labeled frames) wins the strongest-opinion vote whether or not it
is right, and ``c = min(1, y* + lambda * agree)`` saturates at 1. One scalar temperature
per teacher, fitted on held-out labeled frames by minimising the negative log-likelihood
(Guo et al., 2017), fixes the scale without changing any argmax.
"""

from __future__ import annotations

from collections.abc import Collection

import numpy as np
import numpy.typing as npt
from scipy.optimize import minimize_scalar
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
