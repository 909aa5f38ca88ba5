"""How well a confidence means what it says: expected calibration error (ECE).

``ECE = sum_b (n_b / N) |acc_b - conf_b|`` over ``bins`` equal-width confidence bins on
[0, 1] (Guo et al., 2017): ``acc_b`` is the share of correct points in bin ``b``,
``conf_b`` their mean confidence. A confidence of exactly 1 falls into the last bin,
0 into the first.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt


@dataclass(frozen=True)
class Reliability:
    """Per bin (B,): ``count`` int64 points, ``confidence`` and ``accuracy`` float64 means
    (NaN for an empty bin); ``ece`` the count-weighted mean gap (0 without points)."""

    count: npt.NDArray[np.int64]
    confidence: npt.NDArray[np.float64]
    accuracy: npt.NDArray[np.float64]
    ece: float


def reliability(confidence: npt.ArrayLike, correct: npt.ArrayLike, bins: int = 15) -> Reliability:
    """Reliability table of ``confidence`` (N,) in [0, 1] against ``correct`` (N,) bool."""
    if bins < 1:
        raise ValueError(f"bins must be >= 1, got {bins}")
    c = np.asarray(confidence, dtype=np.float64).reshape(-1)
    ok = np.asarray(correct, dtype=bool).reshape(-1)
    if c.shape != ok.shape:
        raise ValueError(f"{c.size} confidences but {ok.size} correctness flags")
    if c.size and (np.nanmin(c) < 0 or np.nanmax(c) > 1 or not np.isfinite(c).all()):
        raise ValueError("confidences must be finite and within [0, 1]")
    b = np.minimum((c * bins).astype(np.int64), bins - 1)
    count = np.bincount(b, minlength=bins).astype(np.int64)
    conf_sum = np.bincount(b, weights=c, minlength=bins)
    acc_sum = np.bincount(b, weights=ok.astype(np.float64), minlength=bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_c = np.where(count > 0, conf_sum / count, np.nan)
        mean_a = np.where(count > 0, acc_sum / count, np.nan)
    ece = float(np.abs(acc_sum - conf_sum).sum() / c.size) if c.size else 0.0
    return Reliability(count, mean_c, mean_a, ece)


def expected_calibration_error(
    confidence: npt.ArrayLike, correct: npt.ArrayLike, bins: int = 15
) -> float:
    """ECE of ``confidence`` (N,) in [0, 1] against ``correct`` (N,) bool, ``bins`` bins."""
    return reliability(confidence, correct, bins).ece
