"""Per-class cross-entropy weights: rare classes up, mean weight over the points 1."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from models.class_balance import class_weights, label_counts


def test_counts_and_inverse_sqrt_weights_by_hand() -> None:
    counts = label_counts([np.array([0, 1, 1, 1, 2]), np.array([1, 0, 3, 1, 1, 1, 1])], 5)
    assert counts.tolist() == [2, 8, 1, 1, 0]
    w = class_weights(counts, "inverse_sqrt")
    assert w is not None and w.dtype == np.float32
    f = np.array([0, 8, 1, 1, 0]) / 10
    s = np.sqrt(f[1:4]).sum()
    np.testing.assert_allclose(w, [0, f[1] ** -0.5 / s, f[2] ** -0.5 / s, f[3] ** -0.5 / s, 0])
    assert w[2] == w[3] > w[1]  # the rare classes weigh more; ignored (0), absent (4): 0
    assert class_weights(counts, "none") is None
    assert class_weights(np.zeros(3, np.int64), "inverse_sqrt").tolist() == [0, 0, 0]


@given(st.lists(st.integers(0, 10_000), min_size=2, max_size=20))
def test_mean_weight_over_the_counted_points_is_one(raw: list[int]) -> None:
    counts = np.array(raw, dtype=np.int64)
    w = class_weights(counts, "inverse_sqrt", ignore=(0,))
    assert w is not None and (w >= 0).all()
    kept = counts[1:].sum()
    if kept:
        assert float((counts[1:] * w[1:]).sum() / kept) == pytest.approx(1.0, rel=1e-5)
    assert w[0] == 0 and all(w[k] == 0 for k in range(1, len(raw)) if counts[k] == 0)
