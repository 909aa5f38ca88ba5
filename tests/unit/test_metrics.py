"""Metrics vs. a step-by-step re-statement of the official SemanticKITTI evaluator."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from models.classmap import ClassMap
from models.errors import DataError, LabelCountError, LayoutError, UnknownLabelError
from models.formats.semantickitti import write_label
from models.metrics import (
    PrecisionCoverage,
    SegmentationEvaluator,
    confusion_matrix,
    evaluate_folders,
    iou,
    precision_coverage,
)


# ---------------------------------------------------------------------------- reference
def official_style(pred: np.ndarray, gt: np.ndarray, K: int, ignore: list[int]):
    """np.add.at confusion (rows pred, cols gt), ignored gt columns zeroed, eps 1e-15."""
    conf = np.zeros((K, K), dtype=np.int64)
    np.add.at(conf, (pred.reshape(-1), gt.reshape(-1)), 1)
    conf[:, ignore] = 0
    tp = np.diag(conf)
    fp = conf.sum(axis=1) - tp
    fn = conf.sum(axis=0) - tp
    include = [k for k in range(K) if k not in ignore]
    per = tp / (tp + fp + fn + 1e-15)
    miou = (tp[include] / (tp + fp + fn + 1e-15)[include]).mean()
    acc = tp.sum() / (tp[include].sum() + fp[include].sum() + 1e-15)
    return conf, per, miou, acc


@st.composite
def pred_gt(draw):
    K = draw(st.integers(2, 8))
    n = draw(st.integers(0, 300))
    pred = draw(arrays(np.int64, n, elements=st.integers(0, K - 1)))
    gt = draw(arrays(np.int64, n, elements=st.integers(0, K - 1)))
    ignore = draw(st.lists(st.integers(0, K - 1), max_size=2, unique=True))
    ignore = sorted(set(ignore) | {0})
    if len(ignore) == K:  # at least one evaluated class, else the official mean is NaN
        ignore = [0]
    return pred, gt, K, ignore


@settings(max_examples=200, deadline=None)
@given(case=pred_gt())
def test_iou_matches_official_procedure(case):
    pred, gt, K, ignore = case
    conf = confusion_matrix(pred, gt, K)
    ref_conf = np.zeros((K, K), dtype=np.int64)
    np.add.at(ref_conf, (pred, gt), 1)
    np.testing.assert_array_equal(conf, ref_conf)
    res = iou(conf, ignore)
    _, per, miou, acc = official_style(pred, gt, K, ignore)
    np.testing.assert_allclose(res.iou, per, rtol=0, atol=1e-12)
    assert res.miou == pytest.approx(miou, abs=1e-12)
    assert res.accuracy == pytest.approx(acc, abs=1e-12)
    assert res.evaluated == [k for k in range(K) if k not in ignore]


def test_ignored_ground_truth_and_ignore_predictions():
    # gt 0 (ignored) never counts; a valid-gt point predicted as 0 is a false negative
    pred = np.array([0, 1, 1, 2, 2, 1])
    gt = np.array([0, 0, 1, 1, 2, 2])
    res = iou(confusion_matrix(pred, gt, 3))
    # class 1: tp 1 (pt 2), fp 1 (pt 5: pred 1 gt 2), fn 1 (pt 3: pred 2 gt 1); pt 1 gt ignored
    # class 2: tp 1 (pt 4), fp 1 (pt 3), fn 1 (pt 5)
    np.testing.assert_allclose(res.iou[1:], [1 / 3, 1 / 3])
    assert res.miou == pytest.approx(1 / 3)
    pred0 = np.array([0, 0])
    gt0 = np.array([1, 2])
    res0 = iou(confusion_matrix(pred0, gt0, 3))
    np.testing.assert_array_equal(res0.fn[1:], [1, 1])
    assert res0.miou == 0.0
    # official accuracy leaves points predicted as an ignored class out of the denominator
    assert res0.accuracy == 0.0


def test_class_with_empty_union_scores_zero_and_counts_in_the_mean():
    pred = np.array([1, 1, 2])
    gt = np.array([1, 1, 2])
    res = iou(confusion_matrix(pred, gt, 4))  # class 3 absent everywhere
    np.testing.assert_allclose(res.iou[1:], [1.0, 1.0, 0.0])
    assert res.miou == pytest.approx(2 / 3)


def test_confusion_rows_are_predictions():
    conf = confusion_matrix(np.array([2]), np.array([1]), 3)
    assert conf[2, 1] == 1 and conf.sum() == 1


def test_confusion_rejects_bad_input():
    with pytest.raises(DataError, match="pred"):
        confusion_matrix(np.array([1, 2]), np.array([1]), 3)
    with pytest.raises(DataError, match=r"\[0, 2\]"):
        confusion_matrix(np.array([3]), np.array([1]), 3)
    with pytest.raises(DataError, match="square"):
        iou(np.zeros((2, 3), dtype=np.int64))


def test_evaluator_accumulates_scans():
    rng = np.random.default_rng(0)
    ev = SegmentationEvaluator(5)
    preds, gts = [], []
    for _ in range(3):
        p, g = rng.integers(0, 5, 100), rng.integers(0, 5, 100)
        ev.add(p, g)
        preds.append(p)
        gts.append(g)
    _, _, miou, acc = official_style(np.concatenate(preds), np.concatenate(gts), 5, [0])
    out = ev.result()
    assert out["miou"] == pytest.approx(miou) and out["accuracy"] == pytest.approx(acc)
    assert out["scans"] == 3 and out["points"] == 300
    assert np.array(out["confusion"]).sum() == 300


# ---------------------------------------------------------------------------- folders
CM = ClassMap.builtin("semantic-kitti")
RAW_IDS = np.array(sorted(CM.learning_map), dtype=np.uint32)


def _write_pair(root: Path, pred_root: Path, seq: str, frame: int, rng, n: int = 400):
    gt = rng.choice(RAW_IDS, n) | (rng.integers(0, 50, n, dtype=np.uint32) << np.uint32(16))
    # predictions: mostly right (through the map), some random raw ids, some "unlabeled"
    gt_train = CM.to_train(gt)
    pred_train = np.where(rng.random(n) < 0.6, gt_train, rng.integers(0, CM.num_classes, n))
    pred = CM.to_raw(pred_train)
    write_label(root / "sequences" / seq / "labels" / f"{frame:06d}.label", gt)
    write_label(pred_root / "sequences" / seq / "predictions" / f"{frame:06d}.label", pred)
    return pred_train, gt_train


def test_evaluate_folders_matches_official_procedure(tmp_path):
    rng = np.random.default_rng(1)
    data, pred = tmp_path / "data", tmp_path / "pred"
    preds, gts = [], []
    for seq in ("00", "08"):
        for frame in range(3):
            p, g = _write_pair(data, pred, seq, frame, rng)
            preds.append(p)
            gts.append(g)
    out = evaluate_folders(data, pred, CM)
    _, per, miou, acc = official_style(
        np.concatenate(preds), np.concatenate(gts), CM.num_classes, sorted(CM.ignore)
    )
    assert out["sequences"] == ["00", "08"]
    assert out["miou"] == pytest.approx(miou, abs=1e-12)
    assert out["accuracy"] == pytest.approx(acc, abs=1e-12)
    assert out["iou"]["car"] == pytest.approx(per[1])
    assert len(out["iou"]) == 19 and "unlabeled" not in out["iou"]
    only8 = evaluate_folders(data, pred, CM, sequences=["8"])
    _, _, miou8, _ = official_style(
        np.concatenate(preds[3:]), np.concatenate(gts[3:]), CM.num_classes, [0]
    )
    assert only8["sequences"] == ["08"] and only8["miou"] == pytest.approx(miou8)


def test_evaluate_folders_errors(tmp_path):
    rng = np.random.default_rng(2)
    data, pred = tmp_path / "data", tmp_path / "pred"
    for frame in range(2):
        _write_pair(data, pred, "00", frame, rng)
    with pytest.raises(LayoutError, match="nowhere"):
        evaluate_folders(tmp_path / "nowhere", pred, CM)
    with pytest.raises(LayoutError, match="sequences/05/labels: folder not found"):
        evaluate_folders(data, pred, CM, sequences=["05"])
    # a label without a prediction: count mismatch, unless only predicted frames are wanted
    write_label(data / "sequences" / "00" / "labels" / "000002.label", np.full(10, 40, np.uint32))
    with pytest.raises(LabelCountError, match="2 prediction files but 3 label files"):
        evaluate_folders(data, pred, CM)
    assert evaluate_folders(data, pred, CM, only_predicted=True)["scans"] == 2
    # a prediction without ground truth
    write_label(pred / "sequences" / "00" / "predictions" / "000009.label", np.zeros(3, np.uint32))
    with pytest.raises(LabelCountError, match="000009"):
        evaluate_folders(data, pred, CM, only_predicted=True)
    (pred / "sequences" / "00" / "predictions" / "000009.label").unlink()
    # point count mismatch names the file
    write_label(pred / "sequences" / "00" / "predictions" / "000002.label", np.zeros(11, np.uint32))
    with pytest.raises(LabelCountError, match=r"000002\.label: 11 predictions but 10 labels"):
        evaluate_folders(data, pred, CM)
    # an id the class map does not know
    bad = np.full(10, 7, np.uint32)
    write_label(pred / "sequences" / "00" / "predictions" / "000002.label", bad)
    with pytest.raises(UnknownLabelError, match="000002"):
        evaluate_folders(data, pred, CM)


# ---------------------------------------------------------------------------- precision/coverage
def test_precision_coverage_matches_direct_computation():
    rng = np.random.default_rng(3)
    n, K = 2000, 6
    gt = rng.integers(0, K, n)
    pred = np.where(rng.random(n) < 0.7, gt, rng.integers(1, K, n))
    conf = rng.random(n).astype(np.float32)
    thetas = np.array([0.9, 0.0, 0.5, 0.25, 1.5], dtype=np.float32)  # unsorted on purpose
    res = precision_coverage(pred, conf, gt, thetas, num_classes=K)
    present = sorted(set(gt[gt != 0].tolist()))
    for j, th in enumerate(thetas):
        kept = (conf >= th) & (pred != 0) & (gt != 0)
        assert res["kept"][j] == kept.sum()
        assert res["coverage"][j] == pytest.approx(kept.sum() / (gt != 0).sum())
        if kept.any():
            assert res["precision"][j] == pytest.approx((pred[kept] == gt[kept]).mean())
            _, per, _, _ = official_style(pred[kept], gt[kept], K, [0])
            assert res["miou"][j] == pytest.approx(per[present].mean())
        else:
            assert np.isnan(res["precision"][j]) and res["miou"][j] == 0.0
    np.testing.assert_array_equal(res["theta"], thetas)


def test_precision_coverage_monotone_coverage_and_better_precision_when_confident():
    rng = np.random.default_rng(4)
    n = 5000
    gt = rng.integers(1, 4, n)
    conf = rng.random(n).astype(np.float32)
    # correct with probability equal to the confidence: a calibrated labeller
    pred = np.where(rng.random(n) < conf, gt, (gt % 3) + 1)
    thetas = np.linspace(0, 0.95, 20, dtype=np.float32)
    res = precision_coverage(pred, conf, gt, thetas)
    assert np.all(np.diff(res["coverage"]) <= 0)
    assert res["precision"][-1] > res["precision"][0] + 0.3


def test_precision_coverage_bad_input():
    with pytest.raises(DataError, match="differ"):
        precision_coverage(np.zeros(3, int), np.zeros(2, np.float32), np.zeros(3, int), [0.5])
    with pytest.raises(DataError, match="training ids"):
        precision_coverage(
            np.array([5]), np.zeros(1, np.float32), np.array([1]), [0.5], num_classes=3
        )


def test_repeated_class_names_stay_distinct_in_the_dict():
    res = iou(confusion_matrix(np.array([1, 2]), np.array([1, 2]), 3), class_names=["x", "a", "a"])
    assert res.to_dict()["iou"] == pytest.approx({"a-1": 1.0, "a-2": 1.0})
    res = iou(confusion_matrix(np.array([1, 2]), np.array([1, 1]), 3), class_names=["x", "a", "b"])
    assert res.to_dict()["iou"] == pytest.approx({"a": 0.5, "b": 0.0})


def test_accumulator_over_scans_equals_one_call():
    rng = np.random.default_rng(5)
    K, thetas = 5, np.array([0.2, 0.6, 0.95], dtype=np.float32)
    parts = [
        (rng.integers(0, K, 300), rng.random(300).astype(np.float32), rng.integers(0, K, 300))
        for _ in range(3)
    ]
    acc = PrecisionCoverage(thetas, K)
    for p, c, g in parts:
        acc.add(p, c, g)
    whole = precision_coverage(
        *[np.concatenate(x) for x in zip(*parts, strict=True)], thetas, num_classes=K
    )
    for key, value in acc.result().items():
        np.testing.assert_allclose(value, whole[key])


def test_evaluate_folders_with_confidences(tmp_path):
    rng = np.random.default_rng(6)
    data, pred = tmp_path / "data", tmp_path / "pred"
    preds, gts, confs = [], [], []
    for frame in range(2):
        p, g = _write_pair(data, pred, "00", frame, rng)
        c = rng.random(p.size).astype(np.float32)
        conf_path = pred / "sequences" / "00" / "confidence" / f"{frame:06d}.npy"
        conf_path.parent.mkdir(parents=True, exist_ok=True)
        np.save(conf_path, c)
        preds.append(p)
        gts.append(g)
        confs.append(c)
    out = evaluate_folders(data, pred, CM, thetas=[0.0, 0.5, 2.0])
    want = precision_coverage(
        np.concatenate(preds),
        np.concatenate(confs),
        np.concatenate(gts),
        np.array([0.0, 0.5, 2.0], np.float32),
        num_classes=CM.num_classes,
    )
    pc = out["precision_coverage"]
    np.testing.assert_allclose(pc["coverage"], want["coverage"])
    np.testing.assert_allclose(pc["precision"][:2], want["precision"][:2])
    assert pc["precision"][2] is None and pc["kept"][2] == 0  # nothing kept: None, not NaN
    np.save(pred / "sequences" / "00" / "confidence" / "000001.npy", np.zeros(3, np.float32))
    with pytest.raises(LabelCountError, match=r"000001\.npy: expected \(400,\)"):
        evaluate_folders(data, pred, CM, thetas=[0.5])
    (pred / "sequences" / "00" / "confidence" / "000001.npy").unlink()
    with pytest.raises(DataError, match=r"000001\.npy: cannot read confidences"):
        evaluate_folders(data, pred, CM, thetas=[0.5])


def test_evaluators_of_parts_add_up_to_the_one_pass_result() -> None:
    rng = np.random.default_rng(4)
    scans = [(rng.integers(0, 5, 300), rng.integers(0, 5, 300)) for _ in range(5)]
    whole = SegmentationEvaluator(5)
    for pred, gt in scans:
        whole.add(pred, gt)
    a, b = SegmentationEvaluator(5), SegmentationEvaluator(5)
    for j, (pred, gt) in enumerate(scans):
        (a if j < 2 else b).add(pred, gt)
    merged = SegmentationEvaluator(5)
    for part in (a, b):
        merged.add_counts(part.conf.tolist(), part.points, part.scans)
    np.testing.assert_array_equal(merged.conf, whole.conf)
    assert (merged.points, merged.scans) == (whole.points, whole.scans) == (1500, 5)
    assert merged.result()["miou"] == whole.result()["miou"]
    with pytest.raises(ValueError, match="does not match"):
        merged.add_counts(np.zeros((4, 4), np.int64), 0, 0)
