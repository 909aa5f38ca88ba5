"""Review priority: which pseudo-labeled frames a human should look at first (pure NumPy).

Per frame we compute four statistics from its pseudo-label arrays, each in ``[0, 1]``:

* ``mean_confidence``: mean concordance confidence ``c`` over the frame's points;
* ``disagreement``: mean fraction of the *other* teachers that did not vote for ``k*``,
  ``1 - (votes - 1) / (T - 1)`` (0 when ``T == 1``);
* ``rare_fraction``: fraction of points whose predicted class is rare in ``D^l``
  (labeled frequency below ``rare_freq``, or absent);
* ``coverage``: fraction of points with ``c >= theta`` (the rest become don't-care).

The priority (higher = review first) is a weighted sum, documented in ``docs/SERVICE.md``::

    priority = w_conf * (1 - mean_confidence) + w_dis * disagreement
             + w_rare * rare_fraction + w_cov * (1 - coverage)

normalised by the sum of the weights so it stays in ``[0, 1]``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import numpy.typing as npt


@dataclass(frozen=True)
class PriorityWeights:
    confidence: float = 1.0
    disagreement: float = 1.0
    rare: float = 1.0
    coverage: float = 1.0

    def total(self) -> float:
        t = self.confidence + self.disagreement + self.rare + self.coverage
        if t <= 0:
            raise ValueError("review priority weights must sum to a positive number")
        return t


@dataclass(frozen=True)
class FrameStats:
    mean_confidence: float
    disagreement: float
    rare_fraction: float
    coverage: float
    points: int

    def as_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in asdict(self).items()}


def class_frequencies(counts: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Per-class point counts ``(K,)`` in ``D^l`` -> frequencies ``(K,) float64``.

    Sums to 1; all zeros when ``D^l`` is empty.
    """
    c = np.asarray(counts, dtype=np.float64).reshape(-1)
    total = c.sum()
    return c / total if total > 0 else np.zeros_like(c)


def frame_stats(
    label: npt.ArrayLike,
    confidence: npt.ArrayLike,
    votes: npt.ArrayLike,
    n_teachers: int,
    theta: float,
    class_freq: npt.ArrayLike,
    rare_freq: float = 0.01,
) -> FrameStats:
    """Statistics of one pseudo-labeled frame.

    ``label``: (P,) int training ids ``k*`` (before the ``theta`` ignore), ``confidence``:
    (P,) float32 ``c``, ``votes``: (P,) int number of teachers agreeing with ``k*``
    (including the strongest one, so ``1..T``), ``class_freq``: (K,) float labeled-set
    frequency per training id. Empty frames get confidence 1 and no disagreement.
    """
    lab = np.asarray(label).reshape(-1).astype(np.int64)
    conf = np.asarray(confidence, dtype=np.float64).reshape(-1)
    v = np.asarray(votes).reshape(-1).astype(np.float64)
    freq = np.asarray(class_freq, dtype=np.float64).reshape(-1)
    if not (len(lab) == len(conf) == len(v)):
        raise ValueError(
            f"label/confidence/votes lengths differ: {len(lab)}, {len(conf)}, {len(v)}"
        )
    p = len(lab)
    if p == 0:
        return FrameStats(1.0, 0.0, 0.0, 1.0, 0)
    if n_teachers > 1:
        dis = float(np.mean(1.0 - np.clip(v - 1.0, 0.0, n_teachers - 1) / (n_teachers - 1)))
    else:
        dis = 0.0
    # A class id outside the map's range counts as rare (never seen in D^l).
    in_range = (lab >= 0) & (lab < len(freq))
    f = np.where(in_range, freq[np.clip(lab, 0, len(freq) - 1)], 0.0) if len(freq) else np.zeros(p)
    rare = float(np.mean(f < rare_freq))
    return FrameStats(
        mean_confidence=float(conf.mean()),
        disagreement=dis,
        rare_fraction=rare,
        # Compare in float32, as the concordance threshold does, so c == theta counts.
        coverage=float(np.mean(conf.astype(np.float32) >= np.float32(theta))),
        points=p,
    )


def priority(
    mean_confidence: npt.ArrayLike,
    disagreement: npt.ArrayLike,
    rare_fraction: npt.ArrayLike,
    coverage: npt.ArrayLike,
    weights: PriorityWeights | None = None,
) -> npt.NDArray[np.float64]:
    """Priority ``(F,) float64`` in ``[0, 1]`` for ``F`` frames (higher = review first)."""
    w = weights or PriorityWeights()
    mc = np.asarray(mean_confidence, dtype=np.float64)
    score = (
        w.confidence * (1.0 - mc)
        + w.disagreement * np.asarray(disagreement, dtype=np.float64)
        + w.rare * np.asarray(rare_fraction, dtype=np.float64)
        + w.coverage * (1.0 - np.asarray(coverage, dtype=np.float64))
    )
    return np.clip(score / w.total(), 0.0, 1.0)


def frame_priority(stats: FrameStats, weights: PriorityWeights | None = None) -> float:
    """Priority of one frame from its :class:`FrameStats`."""
    return float(
        priority(
            [stats.mean_confidence],
            [stats.disagreement],
            [stats.rare_fraction],
            [stats.coverage],
            weights,
        )[0]
    )
