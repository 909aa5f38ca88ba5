"""bench.probes on a tiny world: both probes run end to end and report their floors."""

from __future__ import annotations

import dataclasses
import warnings
from pathlib import Path

import numpy as np

from bench.probes import (
    curve_interval,
    learning_curve,
    markdown,
    net_correction,
    student_targets,
    teacher_lead,
)
from bench.segmentation import FULL
from models.checkpoint import load_checkpoint

TINY = dataclasses.replace(
    FULL,
    train_sequences=16,
    val_sequences=1,
    test_sequences=1,
    frames=2,
    eval_frames=2,
    val_frames=2,
    beams=8,
    columns=64,
    steps=2,
    labeled_fraction=0.5,
    synth={"dropout": 0.3},
)


def test_net_correction_counts_fixed_minus_broken() -> None:
    gt = np.array([1, 1, 2, 2, 0])
    s20 = np.array([1, 2, 2, 1, 1])  # right, wrong, right, wrong, (ignored)
    pl = np.array([1, 1, 1, 1, 2])  # right, right, wrong, wrong
    assert net_correction(s20, pl, gt) == {"fixed": 0.25, "broken": 0.25, "net": 0.0}


def test_both_probes_run_and_share_their_models(tmp_path: Path) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # classes the tiny world never produces
        curve = learning_curve(TINY, tmp_path, processes=1)
        lead = teacher_lead(TINY, tmp_path, processes=1)
    assert [r["drives"] for r in curve["rows"]] == [4, 8, 16]
    assert curve["labeled_drives"] == 8 and isinstance(curve["floor_met"], bool)
    for r in curve["rows"]:
        assert 0.0 <= r["fit_miou"] <= 1.0 and set(r["val_iou"]) == set(curve["rows"][0]["val_iou"])
    # the per-class gain is the 16-drive (all) model's IoU minus the 8-drive (labeled) one's
    rows = {r["drives"]: r["val_iou"] for r in curve["rows"]}
    some = next(iter(curve["class_gain_20_to_100"]))
    assert curve["class_gain_20_to_100"][some] == round(rows[16][some] - rows[8][some], 4)
    assert set(lead["lead_unlabeled"]) == {"teacher_1", "teacher_2", "teacher_3"}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        binned = teacher_lead(TINY, tmp_path, processes=1, time_bins=3)
    assert set(binned["lead_unlabeled"]) == {f"teacher_{n}-bins-3" for n in (1, 2, 3)}
    saved = load_checkpoint(tmp_path / "teacher_2-bins-3.pt").train_config
    assert saved["network"]["backbone"]["window_time_bins"] == 3
    # S_20 and the oracle are the same models: the room is the same
    assert binned["room_validation"] == lead["room_validation"]
    ece = lead["ece_unlabeled"]
    assert 0.0 <= ece["calibrated_teachers"] <= 1.0 and 0.0 <= ece["raw_teachers"] <= 1.0
    nc = lead["net_correction_concordance"]
    assert abs(nc["net"] - (nc["fixed"] - nc["broken"])) <= 1e-4  # each rounded to 4 places
    # another seed on the two counts the floor compares: its own models, the same rows
    other = learning_curve(TINY, tmp_path, processes=1, seed=1, sizes=(8, 16))
    assert [r["drives"] for r in other["rows"]] == [8, 16] and other["from_cache"] == []
    assert (tmp_path / "drives_8_seed1.pt").is_file()
    assert "seed 1" in other["model"] and "gain_20_to_100" in other
    # both seeds' S_20 and all-drive models are cached now: the interval only evaluates
    ci = curve_interval(TINY, tmp_path, processes=1, seeds=(0, 1))
    assert sorted(ci["from_cache"]) == [
        "drives_16",
        "drives_16_seed1",
        "drives_8",
        "drives_8_seed1",
    ]
    gain, lo, hi = ci["gain_20_to_100"]
    assert lo <= gain <= hi and set(ci["gain_per_seed"]) == {"0", "1"}
    pooled = ci["miou"]["all_drives"][0] - ci["miou"]["supervised_20"][0]
    assert abs(gain - pooled) <= 1e-4  # the pooled means' difference, each rounded
    # the student recipes reuse the teacher-lead models and score on validation only
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        st = student_targets(TINY, tmp_path, processes=1, seeds=(0, 1))
    assert st["miou_validation"]["supervised_20"] == lead["miou_validation"]["drives_8"]
    assert set(st["gap_closure_validation"]) == {"theta", "all", "soft"}
    for r in ("theta", "all", "soft"):
        mean, lo, hi = st["miou_validation"][r]
        assert lo <= mean <= hi
    assert set(st["final_loss"]) == {
        f"student_{r}{s}" for r in st["gap_closure_validation"] for s in ("", "_seed1")
    }
    soft = sorted((tmp_path / "PL-targets-soft").rglob("soft/*.npy"))
    assert soft and not list((tmp_path / "PL-targets-all").rglob("soft/*.npy"))
    assert np.load(soft[0]).dtype == np.float16
    for doc in (curve, lead, ci, st):
        doc |= {"command": "x", "load": "y"}
        assert markdown(doc).startswith(f"# probe: {doc['probe']}")
