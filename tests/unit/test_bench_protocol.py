"""The benchmark's protocol pieces: drive-level split, replicate seeds, pooling, ECE of c."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from bench.drive_split import missing_classes
from bench.segmentation import (
    FULL,
    QUICK,
    _mean_tree,
    drive_class_counts,
    protocol_split,
    pseudo_label_ece,
    recalibrated_ece,
    replicate_scale,
)
from models.classmap import ClassMap
from models.concordance import PseudoLabels
from models.sequence import find_sequences
from models.splits import AbsentClassWarning
from models.synth import SynthConfig, generate_dataset


def test_full_protocol_has_many_drives_and_a_sealed_test() -> None:
    assert FULL.train_sequences >= 40 and FULL.test_sequences >= 12
    assert FULL.val_sequences >= 2 and len(FULL.seeds) >= 2 and len(QUICK.seeds) >= 2
    assert FULL.split == "drives" and FULL.synth["diverse"] is True


def test_drive_split_labels_whole_drives_covering_every_class(tmp_path: Path) -> None:
    cfg = SynthConfig(beams=16, columns=128, diverse=True)
    generate_dataset(tmp_path, sequences=6, frames=2, seed=5, config=cfg)
    seqs = find_sequences(tmp_path)
    cm = ClassMap.builtin()
    scale = dataclasses.replace(FULL, labeled_fraction=0.5, seed=5)
    with pytest.warns(AbsentClassWarning):  # classes this world never produces
        split, info = protocol_split(seqs, scale, cm)
    labeled = {Path(r.sequence).name for r in split.labeled}
    unlabeled = {Path(r.sequence).name for r in split.unlabeled}
    assert labeled == set(info["labeled_drives"]) and len(labeled) == 3
    assert not labeled & unlabeled and len(split.labeled) == 6
    counts = drive_class_counts(seqs, cm)
    pick = [i for i, q in enumerate(seqs) if q.name in labeled]
    assert missing_classes(counts, pick, list(cm.evaluated_ids)) == []
    with pytest.warns(AbsentClassWarning):
        again, _ = protocol_split(seqs, scale, cm)
    assert again.labeled == split.labeled  # drawn by the world seed: the same split


def test_replicates_offset_the_teachers_and_seed_the_students() -> None:
    r = replicate_scale(FULL, 1)
    assert r.single_scan_seeds == (1,) and r.teacher_seed_offset == 10
    assert replicate_scale(FULL, 0).teacher_seed_offset == 0


def test_mean_tree_pools_numbers_and_keeps_the_rest() -> None:
    trees = [
        {"a": 0.1, "b": {"c": 1}, "t": "x", "n": None},
        {"a": 0.3, "b": {"c": 2}, "t": "y", "n": 1},
    ]
    assert _mean_tree(trees) == {"a": 0.2, "b": {"c": 1.5}, "t": "x", "n": None}


def test_pseudo_label_ece_ignores_unlabeled_truth() -> None:
    n = 4
    pl = PseudoLabels(
        label=np.array([1, 1, 2, 2]),
        confidence=np.array([1.0, 1.0, 0.5, 0.9], np.float32),
        votes=np.ones(n, np.uint8),
        agreement=np.ones(n, np.uint64),
        entropy=np.zeros(n, np.float32),
        strongest=np.zeros(n, np.int16),
    )
    gt = np.array([1, 1, 0, 3])  # third point: ignored truth; fourth: wrong at 0.9
    # bins: two right at 1.0 (gap 0), one wrong at 0.9 (gap 0.9) -> ECE 0.9 / 3
    assert pseudo_label_ece({("00", 0): pl}, {("00", 0): gt}) == pytest.approx(0.3)


def test_recalibrated_ece_maps_the_confidences_with_the_validation_fit() -> None:
    def frames(seed: int) -> tuple[dict, dict]:
        r = np.random.default_rng(seed)
        n = 20_000
        c = np.sqrt(r.random(n)).astype(np.float32)  # right with probability c^2
        gt = np.where(r.random(n) < c**2, 1, 2)
        pl = PseudoLabels(
            label=np.ones(n, np.int64),
            confidence=c,
            votes=np.ones(n, np.uint8),
            agreement=np.ones(n, np.uint64),
            entropy=np.zeros(n, np.float32),
            strongest=np.zeros(n, np.int16),
        )
        return {("00", seed): pl}, {("00", seed): gt}

    val_pls, val_gts = frames(1)
    pls, gts = frames(2)
    before = pseudo_label_ece(pls, gts)
    after = recalibrated_ece(val_pls, val_gts, pls, gts)
    assert before > 0.1 and after < 0.02
