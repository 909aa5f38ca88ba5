"""The detection benchmark's pseudo-label quality and floors on hand-built cases."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from bench.detection import (
    EXPERIMENTS,
    FULL,
    KEEP_NONE,
    QUICK,
    RESULTS,
    THETAS,
    bootstrap,
    class_mean_f1,
    class_thetas,
    ensure_data,
    experiment,
    floors,
    gap_closure,
    kept_quality,
    pick,
    pick_background,
    pl_quality,
    score,
    student_refs,
    theta_words,
    used_theta,
)
from bench.detection_budget import probe, reused
from bench.detection_rate import at_rate
from bench.detection_rate import markdown as rate_markdown
from bench.detection_time_bins import markdown as bins_markdown
from models.formats.boxes import Box3D, boxes_to_arrays, write_boxes
from models.sequence import find_sequences, write_sequence


def test_pseudo_label_precision_and_recall(tmp_path: Path) -> None:
    seq = tmp_path / "data" / "sequences" / "00"
    write_sequence(
        seq, [np.zeros((4, 4), np.float32)], None, np.eye(4)[None], np.eye(4), np.zeros(1)
    )
    car = Box3D("Car", (5.0, 0.0, -0.9), (4.0, 1.8, 1.5), 0.0)
    far = Box3D("Car", (-5.0, 3.0, -0.9), (4.0, 1.8, 1.5), 0.0)
    beyond = Box3D("Car", (50.0, 0.0, -0.9), (4.0, 1.8, 1.5), 0.0)  # outside the extent
    write_boxes(seq / "boxes" / "000000.txt", [car, far, beyond])
    pl = tmp_path / "pl" / "sequences" / "00" / "boxes" / "000000.txt"
    write_boxes(pl, [
        Box3D("Car", (5.1, 0.0, -0.9), (4.0, 1.8, 1.5), 0.0, score=0.9),  # right
        Box3D("Car", (5.0, 0.1, -0.9), (4.0, 1.8, 1.5), 0.0, score=0.8),  # a duplicate
        Box3D("Car", (-5.0, 4.5, -0.9), (4.0, 1.8, 1.5), 0.0, score=0.7),  # 1.5 m off
        Box3D("Truck", (-5.0, 3.0, -0.9), (4.0, 1.8, 1.5), 0.0, score=0.6),  # wrong class
    ])  # fmt: skip
    q = pl_quality(tmp_path / "pl", {seq: [0]}, 32.0, theta=(0.75, 0.5), classes=("Car", "Truck"))
    at = {float(t): i for i, t in enumerate(THETAS)}
    # centre match: the 1.5 m box is right at 2 and 4 m, half of the four thresholds
    assert q["precision"][at[0.5]] == pytest.approx((1 + 0.5) / 4)
    assert q["recall"][at[0.5]] == pytest.approx((1 + 0.5) / 2)
    assert q["precision"][at[0.85]] == 1.0 and q["recall"][at[0.85]] == pytest.approx(1 / 2)
    assert np.isnan(q["precision"][at[0.95]]) and q["recall"][at[0.95]] == 0.0
    # BEV IoU >= 0.5: the 1.5 m box overlaps its car by an IoU of 0.09
    iou = q["bev_iou_0.5"]
    assert iou["precision"][at[0.5]] == pytest.approx(1 / 4)
    assert iou["recall"][at[0.5]] == pytest.approx(1 / 2)
    # per class: cars kept from 0.75 (the right box and the duplicate), the truck from 0.5
    assert q["at_theta_used"] == pytest.approx({"precision": 1 / 3, "recall": 1 / 2})
    assert iou["at_theta_used"] == pytest.approx({"precision": 1 / 3, "recall": 1 / 2})


def test_theta_per_class_is_each_classs_best_f1_and_lambda_the_best_of_all_kept() -> None:
    # class 0: two right boxes above 0.6, a wrong one at 0.3; class 1: a wrong box at 0.9
    # and a right one at 0.5; class 2: one wrong box; class 3 has no validation box
    scores = np.array([0.9, 0.7, 0.3, 0.9, 0.5, 0.8])
    label = np.array([0, 0, 0, 1, 1, 2])
    right = np.array([[True], [True], [False], [False], [True], [False]])
    n_gt = {0: 2, 1: 1, 2: 1}
    classes = ("Car", "Truck", "Pedestrian", "Cyclist")
    th = class_thetas(scores, label, right, n_gt, classes, fallback=0.4)
    # Car: F1 1 from theta 0.35 up to 0.7 (the lowest wins); Truck: F1 2/3 up to 0.5;
    # Pedestrian: never right, so none is kept (not all, as the lowest theta would)
    np.testing.assert_allclose(th["theta"], [0.35, 0.05, KEEP_NONE, 0.4])
    assert th["by_class"]["Car"]["f1"] == pytest.approx(1.0)
    assert th["by_class"]["Truck"]["f1"] == pytest.approx(2 / 3)
    assert th["by_class"]["Pedestrian"] == {"theta": KEEP_NONE, "num_gt": 1, "f1": 0.0}
    assert th["by_class"]["Cyclist"] == {"theta": 0.4, "num_gt": 0}
    # with a precision floor of 0.9 the truck (precision 1/2 at best) keeps none either
    precise = class_thetas(scores, label, right, n_gt, classes, 0.4, min_precision=0.9)
    np.testing.assert_allclose(precise["theta"], [0.35, KEEP_NONE, KEEP_NONE, 0.4])
    q = kept_quality(scores, right, label, th["theta"][:3], n_gt=4)
    assert q == pytest.approx({"precision": 3 / 4, "recall": 3 / 4, "f1": 3 / 4})
    # one theta for all classes cannot do as well: 0.55 keeps the wrong truck and pedestrian
    one = kept_quality(scores, right, label, np.full(3, 0.55), n_gt=4)
    assert one["f1"] < q["f1"]
    # the classes' mean F1 (Car 1, Truck 2/3, Pedestrian 0; Cyclist has no box): what the
    # per-class thetas maximise
    assert class_mean_f1(scores, label, right, th["theta"], n_gt) == pytest.approx(5 / 9)
    assert class_mean_f1(scores, label, right, np.full(4, 0.55), n_gt) == pytest.approx(1 / 3)
    assert used_theta({"theta": {"Car": 0.35, "Truck": 0.05}}, ("Truck", "Car")) == (0.05, 0.35)
    assert used_theta({"theta": 0.45}, ("Car",)) == 0.45
    assert theta_words({"Car": 0.35, "Truck": KEEP_NONE}) == "Car 0.35, Truck none"
    assert theta_words(0.4) == "0.40"


def test_floors_read_the_measurements() -> None:
    pl = {"recall": [0.6, 0.4], "precision": [0.7, 0.9]}
    doc = {
        "ap": {"student_concordance": {"av2_map": 0.5}, "student_ensemble": {"av2_map": 0.4},
               "supervised": {"av2_map": 0.3}},
        "gap_closure": 0.61,
        "pseudo_labels": {"concordance": pl,
                          "ct": {"recall": [0.5, 0.3], "precision": [0.6, 0.8]}},
        "throughput": {"scans_per_second": 0.4},
    }  # fmt: skip
    f = floors(doc)
    assert f["concordance_beats_ensemble_beats_supervised"] is True
    assert f["gap_closure_at_least_0.60"] is True
    eq = f["concordance_more_precise_than_ct_at_equal_recall"]
    assert eq["recall"] == 0.5 and eq["concordance"] == 0.7 and eq["ct"] == 0.6 and eq["met"]
    assert "bev_iou_0.5" not in eq  # a run without the stricter match
    pl["bev_iou_0.5"] = {"recall": [0.2, 0.1], "precision": [0.1, 0.2]}
    doc["pseudo_labels"]["ct"]["bev_iou_0.5"] = {"recall": [0.3, 0.1], "precision": [0.2, 0.3]}
    strict = floors(doc)["concordance_more_precise_than_ct_at_equal_recall"]["bev_iou_0.5"]
    assert strict == {"recall": 0.2, "concordance": 0.1, "ct": 0.2, "met": False}
    assert f["throughput_at_least_0.5_scans_per_second"] is False


def test_the_validation_choice_takes_the_best_f1_lowest_theta_then_lambda() -> None:
    n = len(THETAS)
    flat = {"precision": [0.5] * n, "recall": [0.5] * n}
    better = {"precision": [0.5] * n, "recall": [0.5] * n}
    better["precision"][3] = better["precision"][5] = 0.9  # F1 peaks at theta index 3 and 5
    assert pick({0.0: flat, 0.1: better, 0.2: better}) == (0.1, 3)
    nothing = {"precision": [float("nan")] * n, "recall": [0.0] * n}
    assert pick({0.05: nothing, 0.0: nothing}) == (0.0, 0)  # all F1 0: the lowest of both


def test_vehicle_ap_counts_a_car_found_as_a_truck() -> None:
    car = Box3D("Car", (5.0, 0.0, -0.9), (4.0, 1.8, 1.5), 0.0)
    walker = Box3D("Pedestrian", (-4.0, 2.0, -0.9), (0.6, 0.6, 1.7), 0.0)
    as_truck = Box3D("Truck", (5.0, 0.0, -0.9), (4.0, 1.8, 1.5), 0.0, score=0.9)
    got = score([boxes_to_arrays([car, walker])], [boxes_to_arrays([as_truck])], 32.0)
    assert got["av2_vehicle_ap"] == pytest.approx(1.0)  # one vehicle class: found
    assert got["av2_ap"]["Car"] == 0.0 and got["av2_ap"]["Pedestrian"] == 0.0
    assert got["av2_map"] == 0.0  # mean over the classes with ground truth, all missed


def test_a_students_frames_are_human_boxes_then_pseudo_boxes_with_theta(tmp_path: Path) -> None:
    from models.detection_training import DetectionRef

    seq = tmp_path / "data" / "sequences" / "03"
    scans = [np.zeros((4, 4), np.float32)] * 3
    write_sequence(seq, scans, None, np.repeat(np.eye(4)[None], 3, 0), np.eye(4), np.zeros(3))
    labeled = [DetectionRef(seq, 0)]
    refs = student_refs(labeled, {seq: [1, 2]}, tmp_path / "pl", 0.4)
    assert refs[0] == labeled[0] and len(refs) == 3
    assert refs[2].boxes == tmp_path / "pl" / "sequences" / "03" / "boxes" / "000002.txt"
    assert (refs[2].index, refs[2].theta, refs[2].confidence) == (2, 0.4, refs[2].boxes)


def test_gap_closure_of_the_pooled_scores() -> None:
    ap = {"supervised": 0.2, "oracle": 0.3, "student_concordance": 0.26}
    assert gap_closure(ap) == pytest.approx(0.6)
    assert gap_closure({**ap, "oracle": 0.2}) is None  # no room
    assert gap_closure({**ap, "supervised": None}) == pytest.approx(0.26 / 0.3)


def test_the_background_weight_is_the_best_on_validation_ties_to_the_larger() -> None:
    assert pick_background({1.0: 0.20, 0.3: 0.24, 0.1: 0.22, 0.0: None}) == 0.3
    assert pick_background({1.0: 0.20, 0.3: 0.20, 0.1: 0.19}) == 1.0
    assert pick_background({1.0: None, 0.1: None}) == 1.0  # nothing scored: the plain recipe


def test_bootstrap_resamples_drives_and_seeds() -> None:
    car = Box3D("Car", (5.0, 0.0, -0.9), (4.0, 1.8, 1.5), 0.0, score=0.9)
    hit = ([boxes_to_arrays([car])], [boxes_to_arrays([car])])
    miss = ([boxes_to_arrays([car])], [boxes_to_arrays([])])
    # two drives: every model finds the car in drive 0 only, except the oracle (both)
    runs = [[hit, miss], [hit, miss]]  # seeds x drives
    per_model = {
        "supervised": runs,
        "student_concordance": runs,
        "student_ensemble": runs,
        "student_ct": runs,
        "oracle": [[hit, hit], [hit, hit]],
        "teacher_1": [runs[0]],
    }
    ci = bootstrap(per_model, 32.0, n=200)
    assert ci["oracle"] == {"low": pytest.approx(1.0), "high": pytest.approx(1.0)}
    # a draw of drive 0 twice scores 1, of drive 1 twice 0, one of each ~0.5 (1 of 2 found)
    assert ci["supervised"]["low"] == 0.0 and ci["supervised"]["high"] == pytest.approx(1.0)
    assert ci["teacher_1"] == ci["supervised"]
    assert ci["concordance_minus_ensemble"] == {"low": 0.0, "high": 0.0}
    assert "2 seed(s) x 2 test drive(s)" in ci["over"]


def test_another_world_or_budget_is_an_experiment_with_its_own_name() -> None:
    assert experiment(FULL, 7, None) == (FULL, RESULTS)
    assert experiment(FULL, 7, FULL.steps) == (FULL, RESULTS)
    world, where = experiment(FULL, 8, None)
    assert (world.name, world.steps, where) == ("detection-world-8", FULL.steps, EXPERIMENTS)
    n = 2 * FULL.steps
    both, where = experiment(FULL, 8, n)
    assert (both.name, both.steps, where) == (f"detection-world-8-steps-{n}", n, EXPERIMENTS)
    assert both.ranges == FULL.ranges and both.seeds == FULL.seeds


def test_throughput_times_each_thread_count_and_restores_torch(tmp_path: Path) -> None:
    import torch

    from bench.detection import throughput
    from models.detection_inference import DetectionPredictor
    from tests.unit.test_detection import untrained_checkpoint

    rng = np.random.default_rng(0)
    scans = [np.c_[rng.uniform(-10, 10, (300, 3)), rng.uniform(0, 1, 300)].astype(np.float32)
             for _ in range(3)]  # fmt: skip
    write_sequence(tmp_path / "sequences" / "00", scans, None, np.tile(np.eye(4), (3, 1, 1)),
                   np.eye(4), np.arange(3) * 0.1)  # fmt: skip
    teacher = DetectionPredictor(untrained_checkpoint(), "cpu")
    before = torch.get_num_threads()
    tp = throughput([teacher], tmp_path, 500, lam=0.0, theta=0.3, repeats=1, threads=(1, 2))
    assert set(tp["scans_per_second_by_threads"]) == {"1", "2"}
    assert tp["threads"] == 2
    assert tp["scans_per_second"] == tp["scans_per_second_by_threads"]["2"] > 0
    assert tp["points_per_scan"] == 500 and tp["window_frames"] >= 1
    assert torch.get_num_threads() == before


def test_the_theta_probe_reuses_pseudo_labels_made_with_the_same_choice(tmp_path: Path) -> None:
    import json

    from bench.detection_theta import _made

    classes = ("Car", "Truck")
    per_class = {"theta": {"Car": 0.4, "Truck": KEEP_NONE}, "lambda": 0.05}
    one = {"theta": 0.4, "lambda": 0.05}
    assert not _made(tmp_path, one, classes)  # nothing written yet
    (tmp_path / "manifest.json").write_text(json.dumps({"theta": [0.4, KEEP_NONE],
                                                        "lambda": 0.05}))  # fmt: skip
    assert _made(tmp_path, per_class, classes)
    assert not _made(tmp_path, one, classes)
    assert not _made(tmp_path, {**per_class, "lambda": 0.0}, classes)


def test_coverage_sorts_each_object_by_what_its_target_makes_of_it() -> None:
    from bench.detection_coverage import KINDS, categorise, kept_boxes

    classes = ("Car", "Pedestrian")
    box = (4.0, 1.8, 1.5)
    gt = [Box3D("Car", (0.0, 0.0, 0.0), box, 0.0), Box3D("Car", (10.0, 0.0, 0.0), box, 0.0),
          Box3D("Pedestrian", (20.0, 0.0, 0.0), box, 0.0),
          Box3D("Pedestrian", (30.0, 0.0, 0.0), box, 0.0)]  # fmt: skip
    pl = [
        Box3D("Car", (0.5, 0.0, 0.0), box, 0.0, score=0.9),  # kept, right class
        Box3D("Pedestrian", (10.0, 1.0, 0.0), box, 0.0, score=0.9),  # kept, other class
        Box3D("Pedestrian", (20.0, 1.5, 0.0), box, 0.0, score=0.3),  # not kept: don't care
        Box3D("Pedestrian", (-20.0, 0.0, 0.0), box, 0.0, score=0.8),
    ]  # kept, far from all
    theta = np.array([0.5, 0.5])
    kind = categorise(gt, pl, theta, classes)
    assert [KINDS[k] for k in kind] == ["kept", "kept_other_class", "dont_care", "background"]
    assert list(categorise(gt, [], theta, classes)) == [KINDS.index("background")] * 4
    kept = kept_boxes(gt, pl, theta, classes)  # class, score, teachers, same class, any
    np.testing.assert_allclose(kept[:, [0, 1, 2]], [[0, 0.9, 0], [1, 0.9, 0], [1, 0.8, 0]])
    np.testing.assert_allclose(kept[:, 3], [0.5, np.hypot(10.0, 1.0), 40.0])
    np.testing.assert_allclose(kept[:, 4], [0.5, 1.0, 20.0])


def test_a_world_at_another_scan_rate_keeps_its_drives_and_spaces_its_scans(
    tmp_path: Path,
) -> None:
    slow = at_rate(QUICK, 2.5)
    assert slow.synth == {**QUICK.synth, "frame_rate": 2.5} and "frame_rate" not in QUICK.synth
    data = ensure_data(tmp_path, slow, world_seed=3)
    seqs = find_sequences(data["train"])
    assert len(seqs) == QUICK.train_sequences
    times = np.loadtxt(seqs[0].root / "times.txt")
    assert len(times) == QUICK.frames and np.allclose(np.diff(times), 0.4)
    stamp = (data["train"] / "synth.json").stat().st_mtime_ns
    assert (ensure_data(tmp_path, slow, 3)["train"] / "synth.json").stat().st_mtime_ns == stamp
    # the same drives at the default rate are another world: generated again, not reused
    fast = find_sequences(ensure_data(tmp_path, QUICK, world_seed=3)["train"])
    assert np.allclose(np.diff(np.loadtxt(fast[0].root / "times.txt")), 0.1)


def test_a_probe_scores_each_variants_three_models_on_validation(tmp_path: Path) -> None:
    tiny = replace(QUICK, frames=4, eval_frames=2, beams=4, columns=32, steps=2)
    rows = probe([("10", tiny, tmp_path / "a"), ("2.5", at_rate(tiny, 2.5), tmp_path / "b")],
                 world_seed=3, workers=1)  # fmt: skip
    assert list(rows) == ["10", "2.5"]
    for row in rows.values():
        m = {k: row[k]["val_av2_map"] or 0.0 for k in ("supervised", "oracle", "teacher_4")}
        assert row["room"] == pytest.approx(m["oracle"] - m["supervised"])
        assert row["teacher_lead"] == pytest.approx(m["teacher_4"] - m["supervised"])
        assert row["oracle"]["frames"] == 2 * 4 and row["supervised"]["frames"] < 8
    assert (tmp_path / "b" / "models" / "w3-2.5-teacher_4.pt").is_file()
    again = probe([("10", tiny, tmp_path / "a")], world_seed=3, workers=1)
    assert reused(again) == 3 and reused(rows) == 0  # the same models, scored again
    for name in ("supervised", "oracle", "teacher_4"):
        first, second = rows["10"][name], again["10"][name]
        assert (second["val_av2_map"], second["final_loss"]) == (
            first["val_av2_map"], first["final_loss"])  # fmt: skip
    doc = {"world_seed": 3, "steps": 2, "workers": 1, "minutes": 0.1, "cpu_seconds": 1.0}
    text = rate_markdown({**doc, "rates": rows})
    assert "--rates 10 2.5" in text and "| 2.5 | 3.2 s |" in text
    assert "| 3 |" in bins_markdown({**doc, "bins": {"1": rows["10"], "3": rows["2.5"]}})


def test_a_replicated_probe_reuses_the_first_replicate_and_reports_the_means(
    tmp_path: Path,
) -> None:
    tiny = replace(QUICK, frames=4, eval_frames=2, beams=4, columns=32, steps=2)
    once = probe([("10", tiny, tmp_path)], world_seed=3, workers=1)
    rows = probe([("10", tiny, tmp_path)], world_seed=3, workers=2, seeds=2)
    row = rows["10"]
    assert reused(rows) == 3  # the first replicate's three models; the second's are new
    assert (tmp_path / "models" / "w3-10-teacher_4-s1.pt").is_file()
    for name in ("supervised", "oracle", "teacher_4"):
        reps = row[name]["by_seed"]
        assert reps[0]["val_av2_map"] == once["10"][name]["val_av2_map"]
        maps = [r["val_av2_map"] or 0.0 for r in reps]
        assert row[name]["val_av2_map"] == pytest.approx(sum(maps) / 2)
    sup, teacher = (row[k]["by_seed"] for k in ("supervised", "teacher_4"))
    assert row["lead_by_seed"] == pytest.approx(
        [
            (t["val_av2_map"] or 0.0) - (s["val_av2_map"] or 0.0)
            for t, s in zip(teacher, sup, strict=True)
        ]
    )
    doc = {"world_seed": 3, "steps": 2, "workers": 2, "minutes": 0.1, "cpu_seconds": 1.0,
           "seeds": 2, "val_drives": 1, "bins": {"3": row}}  # fmt: skip
    text = bins_markdown(doc)
    assert "--bins 3 --seeds 2 --val-drives 1 --world-seed 3`" in text
    assert "1 validation drives, 2 steps, 2 seeds per model" in text
    assert "- 3 bin(s): supervised " in text and "; teacher lead " in text
