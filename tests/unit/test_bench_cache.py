"""The benchmark's caches: data is regenerated when the scale changes, and a cached model
is reused only for the same config, frame count and data key."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from bench.segmentation import (
    QUICK,
    SINGLE_SCAN,
    Job,
    _cached,
    _class_table,
    _pl_class_table,
    _unlabeled_text,
    class_gap_closure,
    data_key,
    ensure_data,
    pl_class_stats,
    pool_class_iou,
    pool_seeds,
    represented_classes,
    seed_suffix,
    train_all,
    write_pl_folder,
)
from models.classmap import ClassMap
from models.concordance import concordance
from models.dataset import FrameRef, WindowDataset
from models.training import TrainConfig
from tests.unit.engine_data import make_sequence, tiny_network


def test_data_is_regenerated_when_the_scale_changes(tmp_path: Path) -> None:
    small = dataclasses.replace(QUICK, frames=3, eval_frames=2, beams=4, columns=32)
    first = ensure_data(tmp_path, small)
    meta = json.loads((first["train"] / "synth.json").read_text())
    assert meta["frames"] == 3
    stamp = (first["train"] / "synth.json").stat().st_mtime_ns
    again = ensure_data(tmp_path, small)  # same scale: kept as it is
    assert (again["train"] / "synth.json").stat().st_mtime_ns == stamp
    longer = ensure_data(tmp_path, dataclasses.replace(small, frames=4))
    assert json.loads((longer["train"] / "synth.json").read_text())["frames"] == 4
    assert json.loads((longer["val"] / "synth.json").read_text())["frames"] == 2


def test_data_key_follows_training_and_validation_data_only(tmp_path: Path) -> None:
    small = dataclasses.replace(QUICK, frames=3, eval_frames=2, beams=4, columns=32)
    key = data_key(ensure_data(tmp_path, small))
    more_test = ensure_data(tmp_path, dataclasses.replace(small, test_sequences=2))
    assert data_key(more_test) == key  # test data reaches no training: models stay valid
    longer = ensure_data(tmp_path, dataclasses.replace(small, frames=4))
    assert data_key(longer) != key
    other_val = ensure_data(
        tmp_path, dataclasses.replace(small, val_sequences=small.val_sequences + 1)
    )
    assert data_key(other_val) != key


def test_cached_model_needs_same_config_frames_and_key(tmp_path: Path) -> None:
    seq = make_sequence(tmp_path / "00", frames=2, points=300)
    refs = [FrameRef(seq, 0), FrameRef(seq, 1)]
    cfg = TrainConfig(network=tiny_network(), epochs=1, device="cpu")
    train_all([Job("m", cfg, refs, "data=a")], refs[:1], tmp_path, processes=1)
    path = tmp_path / "m.pt"
    assert _cached(path, cfg, 2, "data=a") is not None
    assert _cached(path, cfg, 2, "data=b") is None  # other data: never reused
    assert _cached(path, cfg, 1, "data=a") is None
    assert _cached(path, cfg.model_copy(update={"seed": 1}), 2, "data=a") is None
    assert "temperature" in _cached(path, cfg, 2, "data=a").metrics  # type: ignore[union-attr]


def test_single_scan_models_are_reported_as_their_mean_over_seeds() -> None:
    miou = {"teacher_1": 0.5}
    for i, s in enumerate((0, 2)):
        miou.update(
            {f"{b}{seed_suffix(s)}": 0.1 * (i + 1) + 0.01 * j for j, b in enumerate(SINGLE_SCAN)}
        )
    per_seed = pool_seeds(miou, (0, 2))
    assert set(miou) == {"teacher_1", *SINGLE_SCAN}  # seed-suffixed names are gone
    assert per_seed["oracle"] == pytest.approx([0.14, 0.24])
    assert miou["oracle"] == pytest.approx(0.19)
    assert miou["teacher_1"] == 0.5  # not a single-scan model: untouched


def test_per_class_iou_is_pooled_over_seeds_and_tabulated() -> None:
    iou = {"teacher_1": {"car": 0.9, "fence": 0.1, "bicycle": 0.0}}
    for s, x in ((0, 0.2), (1, 0.4)):
        iou.update(
            {f"{b}{seed_suffix(s)}": {"car": 0.8, "fence": x, "bicycle": 0.0} for b in SINGLE_SCAN}
        )
    iou["oracle"]["fence"] = iou["oracle_seed1"]["fence"] = 0.9
    pool_class_iou(iou, (0, 1))
    assert set(iou) == {"teacher_1", *SINGLE_SCAN}
    assert iou["supervised_20"]["fence"] == pytest.approx(0.3)
    assert iou["oracle"]["fence"] == pytest.approx(0.9)
    points = {
        "labeled": {"car": 10, "fence": 1, "bicycle": 0},
        "unlabeled": {"car": 40, "fence": 30, "bicycle": 0},
        "test": {"car": 50, "fence": 20, "bicycle": 0},
    }
    table = _class_table({"iou_per_class": iou, "class_points": points})
    fence = next(line for line in table if line.startswith("| fence |"))
    # the oracle's lead in fence, as a share of the mIoU over the 3 classes: 0.6 / 3
    assert "| 1 / 30 / 20 |" in fence and fence.endswith("| +0.2000 | +0.0000 |")
    assert not any(line.startswith("| bicycle |") for line in table)
    assert any("never produces" in line and "bicycle" in line for line in table)
    assert _class_table({}) == []


def test_gap_closure_over_the_classes_that_the_labeled_frames_hold_in_proportion() -> None:
    points = {  # D^u has 4x the points of D^l overall; a cyclist 20x, a never-seen class 0
        "labeled": {"car": 100, "road": 100, "bicyclist": 5, "bicycle": 0, "fence": 0},
        "unlabeled": {"car": 400, "road": 400, "bicyclist": 100, "bicycle": 0, "fence": 20},
        "test": {"car": 500, "road": 500, "bicyclist": 100, "bicycle": 0, "fence": 50},
    }
    assert represented_classes(points) == ["car", "road"]
    iou = {
        "supervised_20": {"car": 0.5, "road": 0.8, "bicyclist": 0.0},
        "oracle": {"car": 0.7, "road": 0.9, "bicyclist": 0.6},
        "student_concordance": {"car": 0.65, "road": 0.85, "bicyclist": 0.0},
        "student_ct": {"car": 0.5, "road": 0.8, "bicyclist": 0.0},
        "student_ensemble": {"car": 0.4, "road": 0.8, "bicyclist": 0.0},
    }
    g = class_gap_closure(iou, ["car", "road"])
    assert g["student_concordance"] == pytest.approx(0.2 / 0.3)
    assert g["student_ct"] == 0.0 and g["student_ensemble"] == pytest.approx(-1 / 3)
    assert class_gap_closure(iou, ["bicyclist"])["student_concordance"] == 0.0


def test_pseudo_labels_per_class_split_what_theta_dropped_from_what_was_mislabeled() -> None:
    cm = ClassMap.builtin()
    car, road, person = (cm.class_names.index(n) for n in ("car", "road", "person"))
    # ground truth: 4 car, 2 person, 1 point whose truth is ignored
    gt = np.array([car, car, car, car, person, person, 0])
    # one car dropped by theta (0), one labeled road; one person labeled car; the
    # ignored-truth point labeled person does not count against person's precision
    kept = np.array([car, car, 0, road, car, person, person])
    st = pl_class_stats(kept, gt, cm)
    assert set(st) == {"car", "person"}  # only classes with ground-truth points
    assert st["car"] == {"points": 4, "kept": 0.75, "recall": 0.5, "precision": 0.6667}
    assert st["person"] == {"points": 2, "kept": 1.0, "recall": 0.5, "precision": 1.0}
    never = pl_class_stats(np.zeros(2, np.int64), np.array([car, car]), cm)
    assert never["car"] == {"points": 2, "kept": 0.0, "recall": 0.0, "precision": None}
    table = _pl_class_table({"pseudo_labels_per_class": {m: st for m in ("concordance", "ct")}})
    row = next(line for line in table if line.startswith("| car |"))
    assert row == "| car | 4 | 0.750 / 0.500 / 0.667 | 0.750 / 0.500 / 0.667 |"
    assert _pl_class_table({}) == []


def test_unlabeled_frames_line_names_teachers_and_every_seed() -> None:
    u = {"teacher_1": 0.45, "teacher_2": 0.41, "teacher_3": 0.44}
    u |= {"supervised_20": 0.43, "supervised_20_per_seed": [0.42, 0.44]}
    (line, blank) = _unlabeled_text({"miou_unlabeled": u})
    assert "teachers 0.4500 / 0.4100 / 0.4400, S_20 0.4300 (0.4200 / 0.4400)" in line
    assert blank == "" and _unlabeled_text({}) == []


def test_pseudo_label_folder_cuts_at_theta_and_carries_soft_targets(tmp_path: Path) -> None:
    seq = make_sequence(tmp_path / "data" / "00", frames=2, points=300)
    cm = ClassMap.builtin()
    n = len(np.fromfile(seq / "velodyne" / "000001.bin", dtype=np.float32)) // 4
    rng = np.random.default_rng(0)
    probs = rng.dirichlet(np.ones(cm.num_classes), size=(2, n)).astype(np.float32)
    probs[..., 0] = 0.0  # teachers that never vote for the ignore class
    probs /= probs.sum(axis=2, keepdims=True)
    pls = {("00", 1): concordance(probs, lam=0.1, theta=None)}
    soft = {("00", 1): rng.dirichlet(np.ones(cm.num_classes), size=n).astype(np.float16)}
    hard = write_pl_folder(tmp_path / "hard", pls, 0.99, cm, {"00": seq})
    every = write_pl_folder(tmp_path / "soft", pls, 0.0, cm, {"00": seq}, soft)
    assert hard[0].soft is None and every[0].soft is not None
    ds = WindowDataset([*hard, *every], tiny_network(), cm)
    # theta 0.99 drops (nearly) every point of random teachers; theta 0 keeps them all
    assert (ds[0].labels == 0).mean() > 0.9 and (ds[1].labels != 0).all()
    assert ds[0].soft is None
    np.testing.assert_allclose(ds[1].soft, soft[("00", 1)].astype(np.float32), atol=1e-3)
