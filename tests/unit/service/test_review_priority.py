"""Review priority: statistics per frame and the weighted score."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from app.loop.review import (
    PriorityWeights,
    class_frequencies,
    frame_priority,
    priority,
    review_stats,
)


def test_frame_stats_values() -> None:
    label = np.array([1, 1, 2, 3])
    conf = np.array([1.0, 0.5, 0.9, 0.2], dtype=np.float32)
    votes = np.array([3, 1, 2, 3])
    freq = class_frequencies([0, 90, 10, 0])  # class 3 absent from D^l, 2 at 10 %
    s = review_stats(label, conf, votes, n_teachers=3, theta=0.9, class_freq=freq, rare_freq=0.2)
    assert s.points == 4
    assert s.mean_confidence == pytest.approx(0.65)
    # disagreement per point: 0, 1, 0.5, 0 -> mean 0.375
    assert s.disagreement == pytest.approx(0.375)
    assert s.rare_fraction == pytest.approx(0.5)  # classes 2 (10 % < 20 %) and 3 (absent)
    assert s.coverage == pytest.approx(0.5)  # 1.0 and 0.9 reach theta


def test_single_teacher_has_no_disagreement_and_empty_frame() -> None:
    s = review_stats(
        [1, 2], [0.3, 0.4], [1, 1], n_teachers=1, theta=0.5, class_freq=[0.5, 0.5, 0.5]
    )
    assert s.disagreement == 0.0
    e = review_stats([], [], [], n_teachers=3, theta=0.5, class_freq=[1.0])
    assert (e.points, e.mean_confidence, e.coverage) == (0, 1.0, 1.0)


def test_mismatched_lengths_raise() -> None:
    with pytest.raises(ValueError, match="lengths differ"):
        review_stats([1, 2], [0.3], [1, 1], n_teachers=2, theta=0.5, class_freq=[1.0])


def test_doubtful_frame_ranks_first() -> None:
    freq = class_frequencies([0, 50, 50])
    sure = review_stats([1] * 10, [1.0] * 10, [3] * 10, 3, 0.9, freq)
    doubt = review_stats([1] * 10, [0.4] * 10, [1] * 10, 3, 0.9, freq)
    assert frame_priority(doubt) > frame_priority(sure)
    assert frame_priority(sure) == pytest.approx(0.0)
    assert frame_priority(doubt) == pytest.approx((0.6 + 1.0 + 0.0 + 1.0) / 4)


def test_weights_select_one_criterion() -> None:
    only_rare = PriorityWeights(confidence=0, disagreement=0, rare=1, coverage=0)
    out = priority([0.1, 0.9], [1.0, 0.0], [0.2, 0.7], [0.0, 1.0], only_rare)
    np.testing.assert_allclose(out, [0.2, 0.7])
    with pytest.raises(ValueError):
        priority([0.1], [0], [0], [0], PriorityWeights(0, 0, 0, 0))


@given(
    st.lists(
        st.tuples(st.floats(0, 1), st.floats(0, 1), st.floats(0, 1), st.floats(0, 1)),
        min_size=1,
        max_size=20,
    )
)
def test_priority_in_unit_interval_and_monotone_in_confidence(
    rows: list[tuple[float, ...]],
) -> None:
    a = np.array(rows)
    p = priority(a[:, 0], a[:, 1], a[:, 2], a[:, 3])
    assert ((p >= 0) & (p <= 1)).all()
    lower = priority(np.clip(a[:, 0] - 0.1, 0, 1), a[:, 1], a[:, 2], a[:, 3])
    assert (lower >= p - 1e-12).all()
