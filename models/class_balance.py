"""Per-class weights of the training cross-entropy against class imbalance.

A rare class (a cyclist: 0.1 % of the labeled points) contributes almost nothing to a
point-averaged loss, so a network trained on few frames confidently calls it the common
class it resembles (car). ``inverse_sqrt`` weights class ``k`` by ``f_k^-1/2`` (``f_k``: its
share of the training labels), the milder of the usual inverse-frequency schemes, scaled
so that the mean weight over the training points is 1 (the loss keeps its scale, so the
learning rate means the same). Classes without a training point, and the ignore class,
get 0: no point of theirs ever enters the loss.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Literal

import numpy as np
from numpy.typing import NDArray

ClassWeighting = Literal["none", "inverse_sqrt"]


def label_counts(labels: Iterable[NDArray[np.int64]], num_classes: int) -> NDArray[np.int64]:
    """``(K,) int64`` points per training id over every ``(N_i,)`` label array."""
    n = np.zeros(num_classes, dtype=np.int64)
    for y in labels:
        n += np.bincount(np.asarray(y, dtype=np.int64), minlength=num_classes)[:num_classes]
    return n


def class_weights(
    counts: NDArray[np.int64], scheme: ClassWeighting, ignore: Iterable[int] = (0,)
) -> NDArray[np.float32] | None:
    """``(K,) float32`` weights for ``counts`` (``(K,)`` points per class), or ``None`` for
    ``scheme="none"``. ``inverse_sqrt``: ``w_k = f_k^-1/2 / sum_j f_j^1/2`` over the counted
    classes (so ``sum_k f_k w_k = 1``), 0 for ignored and absent classes."""
    if scheme == "none":
        return None
    n = np.asarray(counts, dtype=np.float64).copy()
    n[[i for i in ignore if 0 <= i < len(n)]] = 0.0
    total = n.sum()
    w = np.zeros(len(n), dtype=np.float64)
    if total == 0:
        return w.astype(np.float32)
    f = n / total
    seen = f > 0
    w[seen] = f[seen] ** -0.5 / np.sqrt(f[seen]).sum()
    return w.astype(np.float32)
