"""Choosing theta from a precision target: the pure rule and the run over labeled frames."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from models.calibration import fit_confidence_map
from models.calibration_metrics import expected_calibration_error
from models.classmap import ClassMap
from models.dataset import FrameRef
from models.errors import DataError
from models.inference import Predictor, pseudo_label_frames
from models.sequence import Sequence
from models.theta_choice import THETA_GRID, choose_theta, lowest_theta_at_precision
from tests.unit.engine_data import tiny_teachers

CM = ClassMap.builtin()


def test_lowest_theta_reaching_the_target_in_any_order() -> None:
    theta = [0.9, 0.5, 0.7, 0.3]
    precision = [0.97, 0.85, 0.92, 0.80]
    assert lowest_theta_at_precision(theta, precision, 0.9) == pytest.approx(0.7)
    assert lowest_theta_at_precision(theta, precision, 0.5) == pytest.approx(0.3)
    # not reachable: the most precise theta; NaN (nothing kept) never wins
    assert lowest_theta_at_precision(theta, precision, 0.99) == pytest.approx(0.9)
    assert lowest_theta_at_precision([0.1, 0.2], [0.6, np.nan], 0.99) == pytest.approx(0.1)
    with pytest.raises(DataError, match="theta"):
        lowest_theta_at_precision([0.1, 0.2], [0.5], 0.9)


@given(
    st.lists(st.floats(0.0, 1.0), min_size=1, max_size=30),
    st.floats(0.01, 1.0),
)
def test_choice_is_the_lowest_theta_that_reaches_the_target(
    precision: list[float], target: float
) -> None:
    theta = np.linspace(0.0, 1.0, len(precision))
    got = lowest_theta_at_precision(theta, precision, target)
    prec = np.asarray(precision)
    if (prec >= target).any():
        j = int(np.flatnonzero(np.isclose(theta, got))[0])
        assert prec[j] >= target and not (prec[theta < got] >= target).any()
    else:
        assert got == pytest.approx(theta[int(np.argmax(prec))])


@pytest.fixture(scope="module")
def teachers(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[Predictor]]:
    # 30 epochs: teachers that label a fifth of the points right, so a precision target
    # between theta 0's and the best is a real choice (2 epochs can label none right)
    seq, paths = tiny_teachers(tmp_path_factory.mktemp("theta"), epochs=30)
    return seq, [Predictor.load(p, device="cpu") for p in paths]


def _precision(pls: list[tuple[np.ndarray, np.ndarray]], gts: list[np.ndarray], th: float) -> float:
    label = np.concatenate([p for p, _ in pls])
    conf = np.concatenate([c for _, c in pls])
    gt = np.concatenate(gts)
    kept = (conf >= th) & (label != 0) & (gt != 0)
    return float((label[kept] == gt[kept]).mean()) if kept.any() else 0.0


def test_choose_theta_matches_a_direct_count(teachers: tuple[Path, list[Predictor]]) -> None:
    seq_root, preds = teachers
    seq, frames = Sequence(seq_root), [2, 3, 4]
    pls = [(p.label, p.confidence) for _, p in pseudo_label_frames(preds, seq, frames, 0.1)]
    gts = [CM.to_train(seq.labels(i)) for i in frames]  # type: ignore[arg-type]
    # a target between the precision at theta 0 and the best: reachable, not trivially
    best = max(_precision(pls, gts, float(t)) for t in THETA_GRID)
    target = round((_precision(pls, gts, 0.0) + best) / 2, 3)
    choice = choose_theta(preds, [FrameRef(seq_root, i) for i in frames], target, lam=0.1)
    assert choice.met and choice.frames == 3
    assert choice.precision == pytest.approx(_precision(pls, gts, choice.theta), abs=1e-4)
    assert choice.precision >= target
    lower = THETA_GRID[np.less(THETA_GRID, choice.theta - 1e-6)]
    assert all(_precision(pls, gts, float(t)) < target for t in lower)
    assert choice.describe()["theta"] == choice.theta
    unreachable = choose_theta(preds, [FrameRef(seq_root, i) for i in frames], 1.0, lam=0.1)
    assert not unreachable.met or unreachable.precision == 1.0


def test_calibrated_choice_maps_c_first_and_chooses_theta_in_the_mapped_unit(
    teachers: tuple[Path, list[Predictor]],
) -> None:
    seq_root, preds = teachers
    seq, frames = Sequence(seq_root), [2, 3, 4]
    pls = [(p.label, p.confidence) for _, p in pseudo_label_frames(preds, seq, frames, 0.1)]
    gts = [CM.to_train(seq.labels(i)) for i in frames]  # type: ignore[arg-type]
    label, conf, gt = (np.concatenate(a) for a in ([p for p, _ in pls], [c for _, c in pls], gts))
    m = gt != 0
    expected = fit_confidence_map(conf[m], label[m] == gt[m])
    refs = [FrameRef(seq_root, i) for i in frames]
    choice = choose_theta(preds, refs, 0.5, lam=0.1, calibrate=True)
    assert choice.confidence_map is not None
    np.testing.assert_allclose(choice.confidence_map.y, expected.y)
    mapped = [(p, choice.confidence_map(c)) for p, c in pls]
    assert choice.precision == pytest.approx(_precision(mapped, gts, choice.theta), abs=1e-4)
    # the mapped c means what it says on the frames it was fitted on
    before = expected_calibration_error(np.clip(conf[m], 0, 1), label[m] == gt[m])
    after = expected_calibration_error(expected(conf[m]), label[m] == gt[m])
    assert after < before and after < 0.02
    assert choice.describe()["confidence_map"] == choice.confidence_map.to_dict()
    assert choose_theta(preds, refs, 0.5, lam=0.1).describe()["confidence_map"] is None


def test_unlabeled_or_empty_validation_frames_are_refused(
    teachers: tuple[Path, list[Predictor]], tmp_path: Path
) -> None:
    seq_root, preds = teachers
    copy = tmp_path / "sequences" / "00"
    shutil.copytree(seq_root, copy)
    moved = tmp_path / "elsewhere.label"
    shutil.move(Sequence(copy).label_path(3), moved)
    with pytest.raises(DataError, match=r"000003\.label.*no labels"):
        choose_theta(preds, [FrameRef(copy, 2), FrameRef(copy, 3)], 0.9)
    # a label override (labels kept outside the sequence, as the service's blobs are) is read
    by_override = choose_theta(preds, [FrameRef(copy, 3, labels=moved)], 0.5)
    in_place = choose_theta(preds, [FrameRef(seq_root, 3)], 0.5)
    assert by_override == in_place
    with pytest.raises(DataError, match="no validation frames"):
        choose_theta(preds, [], 0.9)
    with pytest.raises(DataError, match="target_precision"):
        choose_theta(preds, [FrameRef(copy, 2)], 1.5)
