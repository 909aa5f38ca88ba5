"""The drive-level labeled split: ``ceil(fraction * D)`` whole training drives labeled,
drawn by seed, redrawn until every class the world produced has points in them.

A class with no labeled point can never be pseudo-labeled (the teachers never learn it),
so the split is checked, not hoped for: among the classes with points in any training
drive, each must have at least ``min_points`` in the labeled drives.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt


class DriveSplitError(ValueError):
    """No draw of labeled drives covers every class the training drives hold."""


def missing_classes(
    counts: npt.NDArray[np.int64], labeled: list[int], classes: list[int], min_points: int = 1
) -> list[int]:
    """Of ``classes`` with points in any drive of ``counts`` (D, K), those with fewer than
    ``min_points`` points in the ``labeled`` drives."""
    present = [k for k in classes if counts[:, k].sum() > 0]
    held = counts[labeled].sum(axis=0)
    return [k for k in present if held[k] < min_points]


def labeled_drives(
    counts: npt.NDArray[np.int64],
    fraction: float,
    seed: int,
    classes: list[int],
    min_points: int = 1,
    attempts: int = 1000,
) -> tuple[list[int], int]:
    """Sorted labeled drive indices and the attempt that found them.

    ``counts``: (D, K) int64 ground-truth points per drive and training id; ``classes``:
    the evaluated training ids. Attempt ``a`` draws a permutation from ``(seed, a)`` and
    labels its first ``ceil(fraction * D)`` drives; the first draw that leaves no class of
    :func:`missing_classes` wins. Raises :class:`DriveSplitError` naming the classes that
    no draw covered.
    """
    d = counts.shape[0]
    if not 0 < fraction <= 1:
        raise ValueError(f"labeled fraction must be in (0, 1], got {fraction}")
    n = min(d, max(1, math.ceil(fraction * d - 1e-9)))
    worst: list[int] = []
    for a in range(attempts):
        pick = sorted(np.random.default_rng([seed, a]).permutation(d)[:n].tolist())
        miss = missing_classes(counts, pick, classes, min_points)
        if not miss:
            return pick, a
        worst = miss
    raise DriveSplitError(
        f"no draw of {n} of {d} drives in {attempts} attempts holds every class; "
        f"e.g. missing training ids {worst}"
    )
