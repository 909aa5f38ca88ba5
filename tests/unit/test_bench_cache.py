"""The benchmark's caches: data is regenerated when the scale changes, and a cached model
is reused only for the same config, frame count and data key."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from bench.segmentation import (
    QUICK,
    SINGLE_SCAN,
    Job,
    _cached,
    _class_table,
    data_key,
    ensure_data,
    pool_class_iou,
    pool_seeds,
    seed_suffix,
    train_all,
)
from models.dataset import FrameRef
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
    other_val = ensure_data(tmp_path, dataclasses.replace(small, val_sequences=2))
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
