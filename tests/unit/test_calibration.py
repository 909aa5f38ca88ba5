"""Temperature scaling: recovers a known temperature, never changes a label, and the
temperature train() fits travels in the checkpoint into every Predictor output."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from models.calibration import (
    IDENTITY,
    T_MAX,
    T_MIN,
    ConfidenceMap,
    fit_confidence_map,
    fit_temperature,
    nll,
)
from models.calibration_metrics import expected_calibration_error
from models.checkpoint import load_checkpoint, save_checkpoint
from models.classmap import ClassMap
from models.dataset import FrameRef
from models.inference import Predictor
from models.sequence import Sequence
from models.training import TrainConfig, train
from tests.unit.engine_data import make_sequence, tiny_network

CM = ClassMap.builtin()


def _sampled(temperature: float, n: int = 40_000, k: int = 6, seed: int = 0) -> tuple:
    """Logits and labels drawn from softmax(logits / temperature): the truth is known."""
    rng = np.random.default_rng(seed)
    z = (rng.normal(size=(n, k)) * 4).astype(np.float32)
    p = np.exp(z / temperature - (z / temperature).max(1, keepdims=True))
    p /= p.sum(1, keepdims=True)
    y = (p.cumsum(1) > rng.random((n, 1))).argmax(1)
    return z, y


@pytest.mark.parametrize("true_t", [0.5, 1.0, 3.0])
def test_recovers_the_temperature_labels_were_drawn_with(true_t: float) -> None:
    z, y = _sampled(true_t)
    got = fit_temperature(z, y, ignore=())
    assert got == pytest.approx(true_t, rel=0.08)
    assert nll(z, y, got) <= nll(z, y, 1.0) + 1e-9


def test_over_confident_logits_get_a_temperature_above_one() -> None:
    z, y = _sampled(1.0)
    assert fit_temperature(z * 5, y, ignore=()) == pytest.approx(5.0, rel=0.08)


def test_ignore_points_are_left_out_and_nothing_labeled_gives_one() -> None:
    z, y = _sampled(2.0, n=5000)
    noisy = y.copy()
    noisy[:2500] = 0  # these points would pull T up if they counted
    z2 = z.copy()
    z2[:2500, 0] = -50.0
    assert fit_temperature(z2, noisy, ignore=(0,)) == pytest.approx(
        fit_temperature(z[2500:], y[2500:], ignore=(0,)), rel=1e-6
    )
    assert fit_temperature(z, np.zeros(len(z), int), ignore=(0,)) == 1.0
    assert nll(z, np.zeros(len(z), int), 1.0, ignore=(0,)) == 0.0


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000), st.floats(0.05, 50.0))
def test_result_stays_inside_the_search_bounds(seed: int, scale: float) -> None:
    z, y = _sampled(1.0, n=500, seed=seed)
    t = fit_temperature(z * np.float32(scale), y, ignore=())
    assert T_MIN <= t <= T_MAX


@pytest.fixture(scope="module")
def seq(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_sequence(tmp_path_factory.mktemp("calib") / "00", frames=3, points=500)


def test_train_with_val_stores_a_temperature_the_predictor_applies(
    seq: Path, tmp_path: Path
) -> None:
    cfg = TrainConfig(network=tiny_network(), epochs=2, device="cpu", lr=1e-2)
    refs = [FrameRef(seq, i) for i in range(3)]
    ckpt = train(cfg, refs, CM, val=refs[:2])
    t = ckpt.metrics["temperature"]
    assert T_MIN <= t <= T_MAX and t != 1.0
    assert ckpt.metrics["val_nll"]["calibrated"] <= ckpt.metrics["val_nll"]["raw"] + 1e-9
    save_checkpoint(tmp_path / "m.pt", ckpt)
    calibrated = Predictor.load(tmp_path / "m.pt", device="cpu")
    raw_ckpt = load_checkpoint(tmp_path / "m.pt")
    del raw_ckpt.metrics["temperature"]
    raw = Predictor(raw_ckpt, device="cpu")
    assert calibrated.temperature == t and raw.temperature == 1.0
    p_cal = calibrated.predict_probs(Sequence(seq), 0)
    p_raw = raw.predict_probs(Sequence(seq), 0)
    np.testing.assert_array_equal(p_cal.argmax(1), p_raw.argmax(1))
    np.testing.assert_allclose(p_cal.sum(1), 1.0, rtol=1e-5)
    assert not np.allclose(p_cal, p_raw)
    assert calibrated.describe()["temperature"] == t


def test_calibrate_off_or_no_val_stores_no_temperature(seq: Path) -> None:
    cfg = TrainConfig(network=tiny_network(), epochs=1, device="cpu", calibrate=False)
    refs = [FrameRef(seq, 0)]
    assert "temperature" not in train(cfg, refs, CM, val=refs).metrics
    assert "temperature" not in train(cfg.model_copy(update={"calibrate": True}), refs, CM).metrics


def _overconfident(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Confidences whose true probability of being right is c**2 (over-confident)."""
    rng = np.random.default_rng(seed)
    c = np.sqrt(rng.random(n))
    return c, rng.random(n) < c**2


def test_confidence_map_calibrates_held_out_confidences() -> None:
    c, ok = _overconfident(100_000, 0)
    m = fit_confidence_map(c, ok)
    held_c, held_ok = _overconfident(100_000, 1)
    assert expected_calibration_error(held_c, held_ok) > 0.1
    assert expected_calibration_error(m(held_c), held_ok) < 0.01
    # it learned the known curve p = c^2, not just a good average
    grid = np.linspace(0.2, 0.95, 16)
    assert np.abs(m(grid) - grid**2).max() < 0.05


def test_confidence_map_is_monotone_and_ties_share_one_value() -> None:
    rng = np.random.default_rng(2)
    c = np.concatenate([rng.random(5_000), np.ones(3_000)])  # a saturated run at c = 1
    ok = rng.random(c.size) < np.where(c < 1, 0.5, 0.9)
    m = fit_confidence_map(c, ok, bins=50)
    assert np.all(np.diff(m.x) > 0) and np.all(np.diff(m.y) >= 0)
    assert m.x[-1] == 1.0
    assert m(np.ones(1))[0] == pytest.approx(ok[5_000:].mean(), abs=1e-6)
    out = m(c)
    assert out.dtype == np.float32 and out.shape == c.shape
    assert out.min() >= 0 and out.max() <= 1


def test_confidence_map_edges() -> None:
    assert fit_confidence_map(np.zeros(0), np.zeros(0, bool)) is IDENTITY
    np.testing.assert_allclose(IDENTITY(np.array([0.0, 0.25, 1.0])), [0.0, 0.25, 1.0])
    with pytest.raises(ValueError, match="correctness flags"):
        fit_confidence_map(np.zeros(3), np.zeros(2, bool))
    m = fit_confidence_map(*_overconfident(2_000, 3), bins=20)
    back = ConfidenceMap.from_dict(m.to_dict())
    np.testing.assert_allclose(back(m.x), m(m.x), atol=1e-5)
    with pytest.raises(ValueError, match="increasing x"):
        ConfidenceMap.from_dict({"x": [0.5, 0.5], "y": [0.1, 0.2]})
