"""95 % bootstrap intervals over test drives and seeds.

Every model's test result is kept as one confusion matrix per (seed, test drive):
``conf[model]`` (S, D, K, K) int64, rows = prediction. One bootstrap draw resamples the S
seeds and the D drives with replacement, the same draw for every model (paired, so a
difference between two models keeps their shared drive-to-drive variation out of its
interval); a model's mIoU in the draw is the mean over the drawn seeds of the official
mIoU of its drawn drives' summed confusion. Derived numbers (the gap closure, from the
pooled means of the draw, and student-vs-student differences) are computed in every draw.
Intervals are the 2.5 and 97.5 percentiles over the draws.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np
import numpy.typing as npt

from models.metrics import iou

I64 = npt.NDArray[np.int64]


def miou_of(conf: I64, ignore: Iterable[int]) -> float:
    """Official mIoU of one (K, K) confusion matrix."""
    return iou(conf, ignore).miou


def pooled_miou(conf: I64, ignore: Iterable[int]) -> float:
    """Mean over seeds of the mIoU over all drives: ``conf`` (S, D, K, K)."""
    return float(np.mean([miou_of(c.sum(axis=0), ignore) for c in conf]))


def gap_closure(student: float, s20: float, oracle: float) -> float:
    """(student - S_20) / (oracle - S_20); NaN when the oracle does not differ from S_20."""
    return (student - s20) / (oracle - s20) if oracle != s20 else float("nan")


def _draw_mious(
    conf: dict[str, I64], ignore: tuple[int, ...], seeds: I64, drive_counts: I64
) -> dict[str, float]:
    out = {}
    for name, c in conf.items():
        summed = np.tensordot(drive_counts, c[seeds], axes=([0], [1]))  # (S*, K, K)
        out[name] = float(np.mean([miou_of(m, ignore) for m in summed]))
    return out


def bootstrap(
    conf: dict[str, I64],
    ignore: Iterable[int],
    differences: Iterable[tuple[str, str]] = (),
    gap: tuple[str, str, str] | None = None,
    draws: int = 1000,
    seed: int = 0,
) -> dict[str, Any]:
    """Point values and 95 % intervals: ``miou`` {model: [mean, lo, hi]}, ``difference``
    {"a - b": [mean, lo, hi]} for each pair, ``gap_closure`` [value, lo, hi] of
    ``gap = (student, s20, oracle)`` from the pooled means.

    ``conf``: model -> (S, D, K, K) confusions, the same S seeds and D drives for all.
    """
    ign = tuple(int(i) for i in ignore)
    shapes = {c.shape[:2] for c in conf.values()}
    if len(shapes) != 1:
        raise ValueError(f"every model needs the same (seeds, drives), got {sorted(shapes)}")
    ((n_seeds, n_drives),) = shapes
    pairs = list(differences)
    rng = np.random.default_rng(seed)
    point = {m: pooled_miou(c, ign) for m, c in conf.items()}
    samples: dict[str, list[float]] = {m: [] for m in conf}
    for _ in range(draws):
        seeds: I64 = np.asarray(rng.integers(0, n_seeds, n_seeds), dtype=np.int64)
        drives = np.bincount(rng.integers(0, n_drives, n_drives), minlength=n_drives)
        for m, v in _draw_mious(conf, ign, seeds, drives).items():
            samples[m].append(v)
    arr = {m: np.asarray(v) for m, v in samples.items()}

    def interval(values: npt.NDArray[np.float64], value: float) -> list[float]:
        finite = values[np.isfinite(values)]
        if not finite.size:
            return [round(value, 4), float("nan"), float("nan")]
        lo, hi = np.percentile(finite, [2.5, 97.5])
        return [round(value, 4), round(float(lo), 4), round(float(hi), 4)]

    out: dict[str, Any] = {
        "draws": draws,
        "seeds": n_seeds,
        "drives": n_drives,
        "miou": {m: interval(arr[m], point[m]) for m in conf},
        "difference": {
            f"{a} - {b}": interval(arr[a] - arr[b], point[a] - point[b]) for a, b in pairs
        },
    }
    if gap is not None:
        st, s20, orc = gap
        with np.errstate(divide="ignore", invalid="ignore"):
            g = (arr[st] - arr[s20]) / (arr[orc] - arr[s20])
        out["gap_closure"] = interval(g, gap_closure(point[st], point[s20], point[orc]))
    return out
