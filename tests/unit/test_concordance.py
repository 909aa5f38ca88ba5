"""Concordance rule vs. a slow per-point reference written straight from METHOD.md."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from models.concordance import (
    AUTO_NUMBA_MIN_SIZE,
    PseudoLabels,
    apply_threshold,
    concordance,
    confidence_threshold,
    ensemble,
)
from models.errors import DataError

BACKENDS = ("numba", "numpy")


# ---------------------------------------------------------------------------- reference
def reference(probs: np.ndarray, lam: float, theta=None, ignore_id: int = 0) -> dict:
    """Per-point Python loop over the formula; ties: first maximum (like np.argmax)."""
    T, P, _ = probs.shape
    out = {k: [] for k in ("label", "confidence", "votes", "agreement", "entropy", "strongest")}
    for p in range(P):
        ks, ys = [], []
        for t in range(T):
            row = [float(v) for v in probs[t, p]]
            best = max(row)
            ks.append(row.index(best))  # first index of the maximum
            ys.append(best)
        t_star = ys.index(max(ys))  # first teacher with the strongest opinion
        k_star = ks[t_star]
        agree = [t for t in range(T) if ks[t] == k_star]
        others = len([t for t in agree if t != t_star])
        # float32 arithmetic like the implementation, so theta boundaries compare alike
        c = min(np.float32(1), np.float32(ys[t_star]) + np.float32(lam) * np.float32(others))
        counts = {k: ks.count(k) for k in set(ks)}
        ent = -sum((n / T) * math.log(n / T) for n in counts.values())
        label = k_star
        if theta is not None:
            th = theta if np.ndim(theta) == 0 else float(theta[k_star])
            if c < np.float32(th):
                label = ignore_id
        out["label"].append(label)
        out["confidence"].append(c)
        out["votes"].append(len(agree))
        out["agreement"].append(sum(1 << t for t in agree))
        out["entropy"].append(ent)
        out["strongest"].append(t_star)
    return {k: np.asarray(v) for k, v in out.items()}


def assert_matches(pl: PseudoLabels, ref: dict) -> None:
    np.testing.assert_array_equal(pl.label, ref["label"])
    np.testing.assert_allclose(pl.confidence, ref["confidence"], rtol=0, atol=1e-6)
    np.testing.assert_array_equal(pl.votes, ref["votes"])
    np.testing.assert_array_equal(pl.agreement, ref["agreement"].astype(np.uint64))
    np.testing.assert_allclose(pl.entropy, ref["entropy"], rtol=0, atol=1e-6)
    np.testing.assert_array_equal(pl.strongest, ref["strongest"])


def assert_dtypes(pl: PseudoLabels, P: int) -> None:
    expected = {
        "label": np.int64,
        "confidence": np.float32,
        "votes": np.uint8,
        "agreement": np.uint64,
        "entropy": np.float32,
        "strongest": np.int16,
    }
    for name, dtype in expected.items():
        arr = getattr(pl, name)
        assert arr.dtype == dtype, name
        assert arr.shape == (P,), name


def normalise(raw: np.ndarray) -> np.ndarray:
    return (raw / raw.sum(axis=2, keepdims=True)).astype(np.float32)


# Quantised probabilities make exact ties between classes and teachers frequent.
@st.composite
def prob_arrays(draw, max_t: int = 5, max_p: int = 12, max_k: int = 6):
    T = draw(st.integers(1, max_t))
    P = draw(st.integers(0, max_p))
    K = draw(st.integers(1, max_k))
    raw = draw(arrays(np.int64, (T, P, K), elements=st.integers(1, 4)))
    return normalise(raw.astype(np.float64))


@pytest.mark.parametrize("backend", BACKENDS)
@settings(max_examples=150, deadline=None)
@given(probs=prob_arrays(), lam=st.sampled_from([0.0, 0.05, 0.1, 0.3, 1.0]))
def test_matches_reference(backend, probs, lam):
    pl = concordance(probs, lam=lam, backend=backend)
    assert_dtypes(pl, probs.shape[1])
    assert_matches(pl, reference(probs, lam))


@pytest.mark.parametrize("backend", BACKENDS)
@settings(max_examples=80, deadline=None)
@given(
    probs=prob_arrays(max_k=5),
    lam=st.sampled_from([0.0, 0.1]),
    theta=st.one_of(
        st.floats(0.0, 1.0, width=32),
        arrays(np.float32, 5, elements=st.floats(0.0, 1.0, width=32)),
    ),
)
def test_threshold_matches_reference(backend, probs, lam, theta):
    K = probs.shape[2]
    if np.ndim(theta) == 1:
        theta = theta[:K]
    pl = concordance(probs, lam=lam, theta=theta, backend=backend)
    assert_matches(pl, reference(probs, lam, theta=theta))


@settings(max_examples=60, deadline=None)
@given(
    raw=arrays(
        np.float64,
        st.tuples(st.integers(1, 4), st.integers(1, 20), st.integers(1, 8)),
        elements=st.floats(1e-3, 1.0),
    ),
    lam=st.floats(0.0, 2.0),
)
def test_backends_agree_on_continuous_values(raw, lam):
    probs = normalise(raw)
    assert_matches(concordance(probs, lam=lam), reference(probs, lam))
    a = concordance(probs, lam=lam, backend="numba")
    b = concordance(probs, lam=lam, backend="numpy")
    for name in ("label", "confidence", "votes", "agreement", "strongest"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    np.testing.assert_allclose(a.entropy, b.entropy, atol=1e-6)


def test_larger_random_array_backends_identical():
    rng = np.random.default_rng(3)
    probs = normalise(rng.random((3, 5000, 20)))
    assert probs.size >= AUTO_NUMBA_MIN_SIZE
    a = concordance(probs, backend="numba")
    b = concordance(probs, backend="numpy")
    auto = concordance(probs)  # large enough for "auto" to take the numba path
    for name in ("label", "confidence", "votes", "agreement", "entropy", "strongest"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
        np.testing.assert_array_equal(getattr(auto, name), getattr(b, name))
    # invariants of the rule
    assert (a.confidence <= 1).all() and (a.confidence > 0).all()
    assert ((a.votes >= 1) & (a.votes <= 3)).all()
    assert (np.bitwise_count(a.agreement) == a.votes).all()
    assert (a.agreement >> a.strongest.astype(np.uint64) & np.uint64(1)).all()


FIELDS = ("label", "confidence", "votes", "agreement", "entropy", "strongest")


def assert_identical(a: PseudoLabels, b: PseudoLabels) -> None:
    for name in FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype, name
        np.testing.assert_array_equal(x, y, err_msg=name)


@pytest.mark.parametrize("teachers", [1, 2, 3, 4, 5])
@pytest.mark.parametrize("classes", [1, 2, 19, 256])
def test_fast_kernels_identical_to_numpy_with_many_ties(teachers, classes):
    # T <= 4 runs the block kernel, T = 5 the general one; 1,000 + 7 points leave a partial
    # block; values on a 1/8 grid make ties between classes and between teachers common.
    rng = np.random.default_rng(teachers * 1000 + classes)
    raw = rng.integers(0, 9, size=(teachers, 1007, classes)).astype(np.float64) + 1e-9
    probs = normalise(raw)
    probs[:, ::5] = np.round(probs[:, ::5] * 8) / 8
    for lam in (0.0, 0.1, 0.5):
        assert_identical(
            concordance(probs, lam=lam, backend="numba"),
            concordance(probs, lam=lam, backend="numpy"),
        )


def test_points_split_over_two_threads_give_the_same_result():
    rng = np.random.default_rng(7)
    for teachers in (3, 5):
        probs = normalise(rng.random((teachers, 40_000, 20)))
        one = concordance(probs, backend="numba", threads=1)
        two = concordance(probs, backend="numba", threads=2)
        assert_identical(one, two)
        assert_identical(two, concordance(probs, backend="numpy"))


@pytest.mark.parametrize("teachers", [3, 5])
def test_bad_value_in_the_second_thread_range_is_caught(teachers):
    probs = np.full((teachers, 40_000, 4), 0.25, dtype=np.float32)
    probs[teachers - 1, 39_999, 2] = np.nan
    with pytest.raises(DataError, match="NaN"):
        concordance(probs, backend="numba", threads=2)


def test_threads_must_be_positive():
    with pytest.raises(ValueError, match="threads"):
        concordance(np.full((1, 1, 2), 0.5, dtype=np.float32), threads=0)


# ---------------------------------------------------------------------------- edge cases
def test_single_teacher_is_plain_argmax_and_max():
    probs = np.array([[[0.2, 0.5, 0.3], [0.6, 0.3, 0.1]]], dtype=np.float32)
    pl = concordance(probs, lam=0.5)
    np.testing.assert_array_equal(pl.label, [1, 0])
    np.testing.assert_allclose(pl.confidence, [0.5, 0.6])
    np.testing.assert_array_equal(pl.votes, [1, 1])
    np.testing.assert_array_equal(pl.agreement, [1, 1])
    np.testing.assert_array_equal(pl.entropy, [0, 0])
    np.testing.assert_array_equal(pl.strongest, [0, 0])


def test_worked_example_with_agreement_bonus_and_clip():
    # point 0: teachers 0, 2 say class 1; teacher 1 (strongest, 0.7) says class 2
    # point 1: all three say class 0, strongest 0.95 + 2 * 0.1 clips at 1
    probs = np.array(
        [
            [[0.1, 0.6, 0.3], [0.90, 0.05, 0.05]],
            [[0.1, 0.2, 0.7], [0.95, 0.03, 0.02]],
            [[0.2, 0.5, 0.3], [0.80, 0.10, 0.10]],
        ],
        dtype=np.float32,
    )
    pl = concordance(probs, lam=0.1)
    np.testing.assert_array_equal(pl.label, [2, 0])
    np.testing.assert_allclose(pl.confidence, [0.7, 1.0], atol=1e-7)
    np.testing.assert_array_equal(pl.votes, [1, 3])
    np.testing.assert_array_equal(pl.agreement, [0b010, 0b111])
    np.testing.assert_array_equal(pl.strongest, [1, 1])
    h = -(2 / 3 * math.log(2 / 3) + 1 / 3 * math.log(1 / 3))
    np.testing.assert_allclose(pl.entropy, [h, 0.0], atol=1e-6)


def test_agreement_raises_confidence_over_strongest():
    probs = np.array([[[0.1, 0.6, 0.3]], [[0.1, 0.55, 0.35]], [[0.1, 0.5, 0.4]]], dtype=np.float32)
    pl = concordance(probs, lam=0.1)
    assert pl.label[0] == 1 and pl.votes[0] == 3
    np.testing.assert_allclose(pl.confidence, [0.8], atol=1e-6)


def test_lambda_zero_confidence_is_strongest_max():
    rng = np.random.default_rng(0)
    probs = normalise(rng.random((4, 50, 7)))
    pl = concordance(probs, lam=0.0)
    np.testing.assert_array_equal(pl.confidence, probs.max(axis=2).max(axis=0))


def test_tie_rule_lowest_class_and_lowest_teacher_win():
    # every class and both teachers tie exactly
    probs = np.full((2, 1, 4), 0.25, dtype=np.float32)
    for backend in BACKENDS:
        pl = concordance(probs, backend=backend)
        assert pl.label[0] == 0 and pl.strongest[0] == 0 and pl.votes[0] == 2
    # teachers tie on the maximum value but vote differently: teacher 0 wins
    probs = np.array([[[0.1, 0.6, 0.3]], [[0.6, 0.1, 0.3]]], dtype=np.float32)
    for backend in BACKENDS:
        pl = concordance(probs, backend=backend)
        assert pl.label[0] == 1 and pl.strongest[0] == 0 and pl.votes[0] == 1


def test_all_points_ignored_when_theta_above_one():
    rng = np.random.default_rng(1)
    probs = normalise(rng.random((3, 40, 5)))
    pl = concordance(probs, theta=1.01)
    assert (pl.label == 0).all()
    assert not pl.kept().any()
    # other fields keep the information for review
    assert (pl.votes >= 1).all()


def test_theta_zero_keeps_everything_and_ignore_id_is_configurable():
    rng = np.random.default_rng(2)
    probs = normalise(rng.random((2, 30, 5)))
    base = concordance(probs)
    np.testing.assert_array_equal(concordance(probs, theta=0.0).label, base.label)
    pl = concordance(probs, theta=1.01, ignore_id=255)
    assert (pl.label == 255).all()


def test_per_class_theta_indexed_by_label():
    probs = np.array([[[0.1, 0.8, 0.1], [0.1, 0.1, 0.8], [0.7, 0.2, 0.1]]], dtype=np.float32)
    theta = np.array([0.0, 0.9, 0.5], dtype=np.float32)
    pl = concordance(probs, theta=theta)
    np.testing.assert_array_equal(pl.label, [0, 2, 0])  # 0.8 < 0.9 dropped; 0.8 >= 0.5 kept
    again = apply_threshold(concordance(probs), theta)
    np.testing.assert_array_equal(again.label, pl.label)


def test_empty_scan():
    pl = concordance(np.zeros((3, 0, 20), dtype=np.float32), theta=0.5)
    assert pl.num_points == 0 and pl.label.dtype == np.int64


def test_float64_input_is_accepted():
    probs = np.array([[[0.3, 0.7]], [[0.6, 0.4]]], dtype=np.float64)
    pl = concordance(probs)
    assert pl.label[0] == 1 and pl.confidence.dtype == np.float32


def test_tiny_rounding_outside_unit_interval_is_tolerated():
    probs = np.array([[[1.0000002, -1e-7, 0.0]]], dtype=np.float32)
    for backend in BACKENDS:
        pl = concordance(probs, backend=backend)
        assert pl.label[0] == 0 and pl.confidence[0] == 1.0


# ---------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize(
    ("value", "reason"),
    [(np.nan, "NaN"), (np.inf, "NaN or infinite"), (-0.5, "[0, 1]"), (3.0, "[0, 1]")],
)
def test_invalid_values_raise_naming_the_field(backend, value, reason):
    probs = np.full((2, 4, 3), 1 / 3, dtype=np.float32)
    probs[1, 2, 1] = value
    with pytest.raises(DataError, match=r"^probs: .*") as err:
        concordance(probs, backend=backend)
    assert reason in str(err.value)


@pytest.mark.parametrize(
    ("probs", "message"),
    [
        (np.zeros((4, 3), dtype=np.float32), "3-D"),
        (np.zeros((2, 4, 0), dtype=np.float32), "K >= 1"),
        (np.zeros((0, 4, 3), dtype=np.float32), "1..64 teachers"),
        (np.zeros((65, 1, 2), dtype=np.float32), "1..64 teachers"),
        (np.zeros((2, 4, 3), dtype=np.int64), "float"),
    ],
)
def test_bad_shapes_and_dtypes(probs, message):
    with pytest.raises(DataError, match=message):
        concordance(probs)


def test_bad_lambda_and_theta():
    probs = np.full((1, 2, 2), 0.5, dtype=np.float32)
    with pytest.raises(DataError, match="lambda"):
        concordance(probs, lam=-0.1)
    with pytest.raises(DataError, match="lambda"):
        concordance(probs, lam=float("nan"))
    with pytest.raises(DataError, match="theta"):
        concordance(probs, theta=np.zeros(3, dtype=np.float32))  # K = 2
    with pytest.raises(DataError, match="theta"):
        concordance(probs, theta=np.zeros((2, 2), dtype=np.float32))
    with pytest.raises(DataError, match="theta"):
        concordance(probs, theta=float("nan"))


# ---------------------------------------------------------------------------- baselines
def test_confidence_threshold_baseline():
    probs = np.array([[0.2, 0.5, 0.3], [0.9, 0.05, 0.05], [0.4, 0.4, 0.2]], dtype=np.float32)
    pl = confidence_threshold(probs, theta=0.45)
    np.testing.assert_array_equal(pl.label, [1, 0, 0])  # third: 0.4 < 0.45 -> ignore
    np.testing.assert_allclose(pl.confidence, [0.5, 0.9, 0.4])
    with pytest.raises(DataError, match="2-D"):
        confidence_threshold(probs[None])


@settings(max_examples=60, deadline=None)
@given(probs=prob_arrays())
def test_ensemble_matches_mean_reference(probs):
    pl = ensemble(probs)
    T, P, _ = probs.shape
    mean = probs.mean(axis=0, dtype=np.float32)
    for p in range(P):
        row = [float(v) for v in mean[p]]
        k = row.index(max(row))
        assert pl.label[p] == k
        assert pl.confidence[p] == pytest.approx(max(row), abs=1e-6)
        voters = [t for t in range(T) if int(np.argmax(probs[t, p])) == k]
        assert pl.votes[p] == len(voters)
        assert int(pl.agreement[p]) == sum(1 << t for t in voters)


def test_ensemble_threshold_and_difference_from_concordance():
    # one very confident dissenter dominates concordance but not the mean
    probs = np.array([[[0.0, 0.9, 0.1]], [[0.0, 0.2, 0.8]], [[0.0, 0.2, 0.8]]], dtype=np.float32)
    assert concordance(probs).label[0] == 1
    ens = ensemble(probs)
    assert ens.label[0] == 2
    np.testing.assert_allclose(ens.confidence, [(0.1 + 0.8 + 0.8) / 3], atol=1e-6)
    assert ens.votes[0] == 2 and int(ens.agreement[0]) == 0b110
    assert ensemble(probs, theta=0.6).label[0] == 0
