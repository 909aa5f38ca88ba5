"""Expected calibration error against hand-computed answers."""

from __future__ import annotations

import numpy as np
import pytest

from models.calibration_metrics import expected_calibration_error, reliability


def test_known_answer_two_bins() -> None:
    # bin [0.6, 0.8): conf 0.7, 0.7 one right -> gap 0.2; bin [0.8, 1]: 0.9, 1.0 both right
    # -> mean conf 0.95, acc 1 -> gap 0.05; ECE = 0.5 * 0.2 + 0.5 * 0.05 = 0.125
    conf = [0.7, 0.7, 0.9, 1.0]
    ok = [True, False, True, True]
    assert expected_calibration_error(conf, ok, bins=5) == pytest.approx(0.125)
    rel = reliability(conf, ok, bins=5)
    assert rel.count.tolist() == [0, 0, 0, 2, 2]
    assert rel.accuracy[3] == pytest.approx(0.5) and np.isnan(rel.accuracy[0])


def test_perfectly_calibrated_and_overconfident() -> None:
    rng = np.random.default_rng(0)
    c = rng.uniform(0, 1, 200_000)
    ok = rng.uniform(0, 1, c.size) < c  # right with probability c
    assert expected_calibration_error(c, ok) < 0.01
    # always sure, right half the time: ECE 0.5
    assert expected_calibration_error(np.ones(100), np.arange(100) % 2 == 0) == pytest.approx(0.5)


def test_edges_and_bad_input() -> None:
    assert expected_calibration_error([], []) == 0.0
    assert expected_calibration_error([0.0, 1.0], [False, True], bins=15) == 0.0
    with pytest.raises(ValueError, match="within"):
        expected_calibration_error([1.2], [True])
    with pytest.raises(ValueError, match="flags"):
        expected_calibration_error([0.5, 0.5], [True])
