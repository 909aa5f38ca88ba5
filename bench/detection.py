"""``python -m bench.detection [--quick] [--world-seed N] [--steps N]``
(``make bench-detection``): the paper's detection protocol on the synthetic world. Results:
``bench/results/detection[-quick].{json,md,png}``.

Protocol (docs/DETECTION.md, "Benchmark"): the first 10 % of every training drive is
labeled (``D^l``), the rest pseudo-labeled (``D^u``). Models, all the same detector
(``concord_det``) and the same number of optimisation steps:

- teachers ``T_{-n:n}`` for each range of ``Scale.ranges`` (the paper: 3, 4, 5) and a second
  seed of the widest range for the same-range ensemble ``E^{n,n}``, trained on ``D^l``;
- ``supervised``: the student window ``S_{-p:0}`` on ``D^l`` only;
- students ``S_{-p:0}`` on ``D^l`` + the pseudo-labels of each method: ``concordance``
  (all ranges), ``ct`` (the teacher with the best validation 3D mAP, its score as the
  confidence), ``ensemble`` (the two same-range teachers, probabilities averaged);
- ``oracle``: ``S_{-p:0}`` on the ground truth of every training frame.

Everything is evaluated once on the test drives (KITTI AP_R40 moderate 3D and BEV,
Argoverse mAP, ``max_range`` = the grid's extent). Every choice is made on the validation
drives: theta and lambda of each method by the F1 of its kept pseudo-boxes (with
``Scale.theta_per_class``, theta per class by each class's F1), the CT teacher
by its Argoverse mAP, and, where ``Scale.background_weights`` holds several, the students'
background weight in pseudo-labeled frames by the validation mAP of a concordance student
trained with each (the full run's one weight was chosen so by ``bench.detection_background``).
Pseudo-label precision / recall against theta compares each method's boxes with the ground
truth (on the validation drives for the choice, on ``D^u`` for the report) under Argoverse 2's
assignment, the one the students are scored by: a pseudo-box is right at a threshold when it
is the highest-scoring claimant of its nearest ground-truth box of the class and within the
threshold; precision and recall are means over 0.5, 1, 2 and 4 m. The stricter match (class
and BEV IoU >= 0.5) is reported beside it. Intervals: a paired
percentile bootstrap over the test drives and the seeds (``Scale.bootstrap`` draws).
Throughput: box pseudo-labeling (voxelisation, the three teachers, concordance) of
windows densified to ``speed_points`` points per scan, with 1 and 2 torch threads (the
floor reads the 2-thread figure).
"""

from __future__ import annotations

import argparse
import io
import json
import multiprocessing
import os
import resource
import time
from collections.abc import Callable, Mapping
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import numpy.typing as npt
import torch

from bench.world import DEFAULT_WORLD_SEED, WORLD, ensure_drives
from models.atomic import atomic_write_bytes, atomic_write_text
from models.box_concordance import Boxes, box_iou
from models.box_metrics import AV2_THRESHOLDS_M, argoverse_ap, argoverse_distances, evaluate_boxes
from models.checkpoint import save_checkpoint
from models.detection_inference import (
    DetectionPredictor,
    best_detector,
    fuse,
    pseudo_boxes,
    pseudo_label_boxes_dataset,
    teacher_detections,
)
from models.detection_training import DetectionRef, box_file, box_split, train_detector
from models.formats.boxes import Box3D, BoxArrays, boxes_to_arrays, read_boxes
from models.networks.config import BackboneConfig, EncoderConfig, NetworkConfig
from models.networks.detection_head import DECODE_SCORE
from models.sequence import Sequence, Window, find_sequences
from models.synth.config import SynthConfig
from models.training import TrainConfig, planned_steps

RESULTS = Path(__file__).resolve().parent / "results"
EXPERIMENTS = RESULTS / "experiments"
THETAS = np.round(np.linspace(0.05, 0.95, 19), 3)
LAMBDAS = (0.0, 0.05, 0.1, 0.2)  # concordance's candidates, chosen on validation
KEEP_NONE = 1.01  # a theta above every confidence (c <= 1): no box of the class is kept
METHODS = ("concordance", "ct", "ensemble")
VEHICLES = ("Car", "Truck")
# How a pseudo-box counts as right (match_pseudo_boxes): "centre" chooses theta and lambda
# and draws the curves; the stricter IoU match is reported beside it.
MATCHES = ("centre", "bev_iou_0.5")
# Pseudo-labeling throughput is measured with 1 and 2 torch threads; the floor ("on 2 cores")
# reads the 2-thread figure, as the segmentation benchmark's speed does.
THROUGHPUT_THREADS = (1, 2)
F64 = npt.NDArray[np.float64]
Right = npt.NDArray[np.bool_]  # (boxes, thresholds)

J = TypeVar("J")
R = TypeVar("R")


@dataclass(frozen=True)
class Scale:
    """Size of one run."""

    name: str
    train_sequences: int
    val_sequences: int
    test_sequences: int
    frames: int
    eval_frames: int
    beams: int
    columns: int
    steps: int
    ranges: tuple[int, ...]
    student_past: int
    seeds: tuple[int, ...] = (0,)
    labeled_fraction: float = 0.1
    theta: float = 0.3
    lam: float = 0.1  # not used by the run: theta and lambda are chosen on validation
    bootstrap: int = 1000
    batch_size: int = 2
    lr: float = 3e-3
    extent: float = 32.0
    cell_size: float = 0.64
    speed_points: int = 120_000
    # Share of every student batch drawn from D^l: the segmentation benchmark's student
    # recipe (chosen on its validation drives), not chosen again here. Without it a student
    # sees D^l in 1 batch of 10 while the supervised model sees nothing else, and the few
    # right pseudo-boxes cannot make up for it (docs/DETECTION.md).
    student_labeled_fraction: float | None = 0.5
    # The students' background weight in pseudo-labeled frames, where the objects no teacher
    # kept (most of them: kept pseudo-boxes recall about 15 %) are background in the target.
    # Several candidates: chosen in the run on validation, ties to the larger weight. The full
    # run keeps 1: of 1, 0.3, 0.1 and 0, 1 scored best on world 7's validation drives
    # (bench/results/detection-background.md), and the choice would cost about 15 minutes.
    background_weights: tuple[float, ...] = (1.0,)
    # theta per class (each class's own best F1 on validation) instead of one for all
    # classes. Off: on world 7's validation drives it raised the pseudo-boxes' class-mean F1
    # but not the students (bench/results/detection-theta.md).
    theta_per_class: bool = False
    # 1: the detectors max-pool the whole window into each BEV cell; 3: the past, reference
    # and future frames apart (BackboneConfig.window_time_bins).
    window_time_bins: int = 1
    # the segmentation benchmark's world: diverse drives, 30 % dropout (bench.world)
    synth: dict[str, Any] = field(default_factory=lambda: dict(WORLD))


QUICK = Scale("detection-quick", 2, 1, 1, 20, 12, 16, 256, steps=80, ranges=(1, 2, 3),
              student_past=1, background_weights=(1.0, 0.1))  # fmt: skip
# Sized by the budget probe (bench/results/detection-budget.md, validation drives of worlds
# 7 and 8): at 480 steps every model was under-trained (the supervised model scored 0.12-0.16,
# the oracle's room was 0.02-0.035, the size of the seed noise); at 960 steps the supervised
# model reached 0.22 and the room 0.07-0.10, and losses were still falling. 960 steps is the
# largest budget that fits the 90-minute floor on 2 cores: about 6,000 CPU-seconds, half of
# it the 14 trainings' second 480 steps. 3 validation drives for the choices and 12 test
# drives for the intervals (1 and 4 before) cost about 10 minutes of it.
FULL = Scale("detection", 6, 3, 12, 30, 30, 32, 512, steps=960, ranges=(3, 4, 5),
             student_past=5, seeds=(0, 1), bootstrap=400)  # fmt: skip


def network(scale: Scale, past: int, future: int) -> NetworkConfig:
    return NetworkConfig(
        name="concord_det",
        num_classes=5,
        past=past,
        future=future,
        encoder=EncoderConfig(channels=(16, 32), k=8),
        backbone=BackboneConfig(extent=scale.extent, cell_size=scale.cell_size,
                                channels=(24, 32, 48), point_channels=32,
                                window_time_bins=scale.window_time_bins),
    )  # fmt: skip


def train_config(
    scale: Scale, past: int, future: int, seed: int, student: bool = False,
    background: float = 1.0,
) -> TrainConfig:  # fmt: skip
    """A model's config: ``scale.steps`` optimisation steps (whole epochs, the product's
    rule); a ``student`` draws ``scale.student_labeled_fraction`` of every batch from D^l and
    weighs the background of its pseudo-labeled frames by ``background``."""
    return TrainConfig(
        network=network(scale, past, future),
        steps=scale.steps,
        batch_size=scale.batch_size,
        lr=scale.lr,
        seed=seed,
        device="cpu",
        calibrate=False,
        labeled_fraction_per_batch=scale.student_labeled_fraction if student else None,
        pseudo_background_weight=background if student else 1.0,
    )


def ensure_data(root: Path, scale: Scale, world_seed: int) -> dict[str, Path]:
    """The train/val/test drives of ``world_seed`` at ``scale``, generated once."""
    cfg = SynthConfig(beams=scale.beams, columns=scale.columns, **scale.synth)
    parts = [("train", scale.train_sequences, scale.frames),
             ("val", scale.val_sequences, scale.eval_frames),
             ("test", scale.test_sequences, scale.eval_frames)]  # fmt: skip
    return {part: ensure_drives(root / f"world{world_seed}" / part, n, frames,
                                world_seed * 100 + i, cfg)
            for i, (part, n, frames) in enumerate(parts)}  # fmt: skip


def all_refs(data: Path) -> list[DetectionRef]:
    return [DetectionRef(s.root, i) for s in find_sequences(data) for i in range(len(s))]


Frames = tuple[list[BoxArrays], list[BoxArrays]]


@dataclass(frozen=True)
class Job:
    """One model to train (in a worker process), save and evaluate on the test drives
    (``test``; ``None`` for a model that only informs a choice: it never sees them)."""

    name: str
    cfg: TrainConfig
    refs: list[DetectionRef]
    work: Path
    test: Path | None
    val: list[DetectionRef] | None = None


def fit(job: Job) -> tuple[dict[str, Any], list[Frames]]:
    """Train, save ``work/models/NAME.pt`` and predict the test drives; returns the
    training record (seconds, steps, loss per epoch, load, validation mAP with ``val``) and
    the test frames (none without ``test``)."""
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    ckpt = train_detector(job.cfg, job.refs, val=job.val)
    save_checkpoint(job.work / "models" / f"{job.name}.pt", ckpt)
    seconds = time.perf_counter() - t0
    steps = planned_steps(job.cfg, job.refs)  # type: ignore[arg-type]
    t1 = time.perf_counter()
    frames = [] if job.test is None else predict_frames(DetectionPredictor(ckpt, "cpu"), job.test)
    info = {"seconds": seconds, "steps": steps, "frames": len(job.refs),
            "seconds_per_step": seconds / steps, "loss": ckpt.metrics["loss"],
            "val_map_av2": ckpt.metrics.get("val_map_av2"),
            "test_seconds": time.perf_counter() - t1, "load_1min": os.getloadavg()[0]}  # fmt: skip
    print(f"[bench] trained {job.name} on {len(job.refs)} frames, {steps} steps in "
          f"{seconds:.0f}s (load {info['load_1min']:.2f})", flush=True)  # fmt: skip
    return info, frames


def load_model(work: Path, name: str) -> DetectionPredictor:
    return DetectionPredictor.load(work / "models" / f"{name}.pt", "cpu")


def in_processes(fn: Callable[[J], R], jobs: list[J], workers: int) -> list[R]:
    """``[fn(j) for j in jobs]``, ``workers`` spawned processes at a time (in this process
    when ``workers <= 1``); results in the order of ``jobs``."""
    if workers <= 1:
        return [fn(j) for j in jobs]
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(workers, mp_context=ctx) as pool:
        return list(pool.map(fn, jobs))


def fit_all(jobs: list[Job], workers: int, doc: dict[str, Any]) -> list[list[Frames]]:
    """Every job's test frames, trained ``workers`` at a time (one torch thread each)."""
    results = in_processes(fit, jobs, workers)
    for job, (info, _) in zip(jobs, results, strict=True):
        doc["training"][job.name] = info
    return [frames for _, frames in results]


def predict_frames(pred: DetectionPredictor, data: Path) -> list[Frames]:
    """Ground truth and predictions of every frame, one pair of lists per drive."""
    out = []
    for seq in find_sequences(data):
        gts, prs = [], []
        for i in range(len(seq)):
            dets = pred.predict_window(seq.window(i, pred.past, pred.future))
            prs.append(boxes_to_arrays(pred.boxes(dets)))
            gts.append(boxes_to_arrays(read_boxes(box_file(seq, i))))
        out.append((gts, prs))
    return out


def as_vehicles(frames: list[BoxArrays]) -> list[BoxArrays]:
    """The frames with car and truck boxes as one class, ``Vehicle``: Argoverse's vehicle
    category, whose AP is the paper's detection headline (other boxes keep their type)."""
    return [replace(f, type=["Vehicle" if t in VEHICLES else t for t in f.type]) for f in frames]


def score(gts: list[BoxArrays], prs: list[BoxArrays], extent: float) -> dict[str, Any]:
    res = evaluate_boxes(gts, prs, max_range=extent)
    vehicle = argoverse_ap(as_vehicles(gts), as_vehicles(prs), ("Vehicle",), max_range=extent)
    return {
        "av2_map": res["argoverse"]["map"],
        "av2_vehicle_ap": vehicle["map"],
        "kitti_3d_moderate": res["kitti"]["map"]["3d"]["moderate"],
        "kitti_bev_moderate": res["kitti"]["map"]["bev"]["moderate"],
        "av2_ap": res["argoverse"]["ap"],
        "kitti_3d_moderate_by_class": {c: v["moderate"] for c, v in res["kitti"]["3d"].items()},
    }


def pooled_map(
    runs: list[list[Frames]],
    seeds: npt.NDArray[np.int64],
    drives: npt.NDArray[np.int64],
    extent: float,
) -> float:
    """Mean over the drawn seeds of the Argoverse mAP over the drawn drives' frames."""
    vals = []
    for s_ in seeds:
        gts = [g for d in drives for g in runs[s_][d][0]]
        prs = [x for d in drives for x in runs[s_][d][1]]
        m = argoverse_ap(gts, prs, max_range=extent)["map"]
        vals.append(0.0 if m is None else m)
    return float(np.mean(vals))


def bootstrap(
    per_model: dict[str, list[list[Frames]]], extent: float, n: int, seed: int = 0
) -> dict[str, Any]:
    """95 % percentile intervals over test drives and seeds: each draw resamples the seeds and
    the drives with replacement, the same draw for every model (paired), and computes every
    model's mAP (mean over drawn seeds of the mAP over the drawn drives) and the gap closure.
    A model trained once (a teacher) has one seed; only its drives are resampled."""
    rng = np.random.default_rng(seed)
    n_seeds = max(len(r) for r in per_model.values())
    n_drives = len(next(iter(per_model.values()))[0])
    draws: dict[str, list[float]] = {k: [] for k in per_model}
    gaps = []
    for _ in range(n):
        sd = rng.integers(0, n_seeds, n_seeds)
        dd = rng.integers(0, n_drives, n_drives)
        vals = {}
        for name, runs in per_model.items():
            use = sd if len(runs) == n_seeds else np.zeros(1, np.int64)
            vals[name] = pooled_map(runs, use, dd, extent)
            draws[name].append(vals[name])
        g = gap_closure(vals)
        gaps.append(float("nan") if g is None else g)

    def interval(v: list[float]) -> dict[str, float | None]:
        a = np.asarray(v)
        a = a[np.isfinite(a)]
        if not a.size:
            return {"low": None, "high": None}
        lo, hi = np.percentile(a, [2.5, 97.5])
        return {"low": float(lo), "high": float(hi)}

    out: dict[str, Any] = {k: interval(v) for k, v in draws.items()}
    out["gap_closure"] = interval(gaps)
    diffs = {"concordance_minus_ensemble": ("student_concordance", "student_ensemble"),
             "ensemble_minus_supervised": ("student_ensemble", "supervised"),
             "concordance_minus_ct": ("student_concordance", "student_ct")}  # fmt: skip
    for key, (x, y) in diffs.items():
        out[key] = interval(list(np.subtract(draws[x], draws[y])))
    out["draws"] = n
    out["over"] = f"{n_seeds} seed(s) x {n_drives} test drive(s), resampled with replacement"
    return out


def match_pseudo_boxes(pl: list[Box3D], gt: list[Box3D]) -> tuple[F64, dict[str, Right]]:
    """Scores of one frame's pseudo-boxes (file order) and, under each criterion of
    ``MATCHES``, whether each is right: ``(n, k)``, one column per threshold.

    ``centre``: Argoverse 2's assignment, the one the students are scored by (the box is
    the highest-scoring claimant of its nearest ground truth of the class, within 0.5, 1, 2
    and 4 m). ``bev_iou_0.5``: it has the class and BEV IoU >= 0.5 with a ground-truth box
    not already matched (greedy, strongest first)."""
    scores = np.array([b.score for b in pl], np.float64)
    dist = argoverse_distances(boxes_to_arrays(gt), boxes_to_arrays(pl))
    by_iou = np.zeros((len(pl), 1), bool)
    free = np.ones(len(gt), bool)
    for i in np.argsort(-scores, kind="stable"):
        b = pl[i]
        cand = [j for j, g in enumerate(gt) if free[j] and g.type == b.type]
        if cand:
            ious = box_iou(_one(b), _many([gt[j] for j in cand]))
            j = int(np.argmax(ious))
            if ious[j] >= 0.5:
                free[cand[j]] = False
                by_iou[i, 0] = True
    centre = dist[:, None] < np.asarray(AV2_THRESHOLDS_M)[None, :]
    return scores, {"centre": centre, "bev_iou_0.5": by_iou}


def curve(scores: F64, right: Right, n_gt: int) -> dict[str, list[float]]:
    """Precision and recall of the pseudo-boxes kept at each theta of ``THETAS``, each the
    mean over the columns (thresholds) of ``right`` ``(n, k)``."""
    precision, recall = [], []
    for th in THETAS:
        kept = right[scores >= th]
        precision.append(float(kept.mean()) if len(kept) else float("nan"))
        recall.append(float(kept.sum(axis=0).mean() / max(n_gt, 1)))
    return {"theta": THETAS.tolist(), "precision": precision, "recall": recall}


def in_grid(boxes: list[Box3D], extent: float) -> list[Box3D]:
    return [b for b in boxes if max(abs(b.center[0]), abs(b.center[1])) < extent]


def pl_quality(
    pl_root: Path, frames: dict[Path, list[int]], extent: float,
    theta: float | tuple[float, ...], classes: tuple[str, ...],
) -> dict[str, Any]:  # fmt: skip
    """Precision and recall of the written pseudo-boxes against the ground truth, per theta
    of ``THETAS`` and at the ``theta`` used (``at_theta_used``; one per class of
    ``classes``, or one for all), under the ``centre`` match (top level) and each other one
    of ``MATCHES`` (by name)."""
    index = {c: k for k, c in enumerate(classes)}
    scores: list[F64] = []
    labels: list[npt.NDArray[np.int64]] = []
    right: dict[str, list[Right]] = {m: [] for m in MATCHES}
    n_gt = 0
    for root, idx in frames.items():
        seq = Sequence(root)
        for i in idx:
            gt = in_grid(read_boxes(box_file(seq, i)), extent)
            pl = read_boxes(pl_root / "sequences" / seq.name / "boxes"
                            / f"{seq.frame_names[i]}.txt")  # fmt: skip
            n_gt += len(gt)
            sc, by_match = match_pseudo_boxes(pl, gt)
            scores.append(sc)
            labels.append(np.array([index[b.type] for b in pl], np.int64))
            for m in MATCHES:
                right[m].append(by_match[m])
    s = np.concatenate(scores) if scores else np.zeros(0)
    lab = np.concatenate(labels) if labels else np.zeros(0, np.int64)
    th = np.broadcast_to(np.asarray(theta, np.float64), (len(classes),))
    q: dict[str, Any] = {}
    for m, r in right.items():
        ok = np.concatenate(r) if r else np.zeros((0, 1), bool)
        at = kept_quality(s, ok, lab, th, n_gt)
        q[m] = {**curve(s, ok, n_gt), "at_theta_used": {k: at[k] for k in ("precision", "recall")}}
    return {**q.pop("centre"), **q}


def f1(q: dict[str, list[float]]) -> npt.NDArray[np.float64]:
    p = np.nan_to_num(np.asarray(q["precision"]), nan=0.0)
    r = np.asarray(q["recall"])
    return np.where(p + r > 0, 2 * p * r / np.maximum(p + r, 1e-12), 0.0)


def pick(curves: dict[float, dict[str, list[float]]]) -> tuple[float, int]:
    """``(lambda, theta index)`` of the highest F1 over the ``curves`` (lambda -> curve over
    ``THETAS``); ties go to the lowest theta, then the lowest lambda."""
    best = max((float(f1(q)[j]), -float(THETAS[j]), -lam, j) for lam, q in curves.items()
               for j in range(len(THETAS)))  # fmt: skip
    return -best[2], int(best[3])


def kept_quality(
    scores: F64, right: Right, label: npt.NDArray[np.int64], theta: F64, n_gt: int
) -> dict[str, float]:
    """Precision, recall and F1 of the pseudo-boxes with ``score >= theta[label]`` (``theta``
    ``(K,)``, one per class), each the mean over the columns of ``right``."""
    kept = right[scores >= theta[label]]
    p = float(kept.mean()) if len(kept) else 0.0
    r = float(kept.sum(axis=0).mean() / max(n_gt, 1))
    return {"precision": p, "recall": r, "f1": 2 * p * r / (p + r) if p + r > 0 else 0.0}


def class_mean_f1(
    scores: F64, label: npt.NDArray[np.int64], right: Right, theta: F64, n_gt: Mapping[int, int]
) -> float:
    """The mean over the classes with validation boxes (``n_gt``: count per class id) of the
    F1 of each class's pseudo-boxes kept at its ``theta[k]``: what per-class thetas
    maximise, as the students' mean AP over classes weighs every class alike."""
    f1s = [kept_quality(scores[label == k], right[label == k], label[label == k], theta, n)["f1"]
           for k, n in sorted(n_gt.items()) if n]  # fmt: skip
    return float(np.mean(f1s)) if f1s else 0.0


@dataclass
class Matched:
    """One method's pseudo-boxes on the validation drives at one lambda, frame by frame: each
    box's score, class id and rightness ``(n, k)``."""

    scores: list[F64] = field(default_factory=list)
    labels: list[npt.NDArray[np.int64]] = field(default_factory=list)
    right: list[Right] = field(default_factory=list)

    def arrays(self) -> tuple[F64, npt.NDArray[np.int64], Right]:
        return np.concatenate(self.scores), np.concatenate(self.labels), np.concatenate(self.right)


def class_thetas(
    scores: F64, label: npt.NDArray[np.int64], right: Right, n_gt: Mapping[int, int],
    classes: tuple[str, ...], fallback: float, min_precision: float | None = None,
) -> dict[str, Any]:  # fmt: skip
    """theta per class: the one with the highest F1 of the class's kept pseudo-boxes (ties:
    the lowest), among those whose precision reaches ``min_precision`` where one is given.
    A class none of whose pseudo-boxes is right at any (such) theta gets ``KEEP_NONE``
    (its boxes are all don't care: the lowest theta would keep every one of them); a class
    without a validation box (``n_gt``: count per class id) gets ``fallback``. Returns
    ``{"theta": (K,), "by_class": {class: its curve's point}}``."""
    theta = np.full(len(classes), fallback)
    by_class: dict[str, Any] = {}
    for k, name in enumerate(classes):
        n = n_gt.get(k, 0)
        if not n:
            by_class[name] = {"theta": fallback, "num_gt": 0}
            continue
        q = curve(scores[label == k], right[label == k], n)
        score = f1(q)
        if min_precision is not None:
            score[~(np.nan_to_num(np.asarray(q["precision"])) >= min_precision)] = 0.0
        j = int(np.argmax(score))  # the first of the best: the lowest theta
        if not score[j]:
            theta[k] = KEEP_NONE
            by_class[name] = {"theta": KEEP_NONE, "num_gt": n, "f1": 0.0}
            continue
        theta[k] = THETAS[j]
        by_class[name] = {"theta": float(THETAS[j]), "num_gt": n, "f1": float(f1(q)[j]),
                          "precision": q["precision"][j], "recall": q["recall"][j]}  # fmt: skip
    return {"theta": theta, "by_class": by_class}


def choose_on_validation(
    teachers: list[DetectionPredictor], twin: DetectionPredictor, val: Path, extent: float,
    per_class: bool = True, min_precision: float | None = None,
) -> dict[str, Any]:  # fmt: skip
    """theta (and lambda for concordance) of each method, chosen on the validation drives:
    every method pseudo-labels the validation frames (their human boxes are the truth). One
    theta for all classes: the (theta, lambda) with the highest F1 of the kept pseudo-boxes
    under the ``centre`` match (ties: the lowest theta, then the lowest lambda). With
    ``per_class``, every lambda gets each class's own best theta (:func:`class_thetas`) and
    the lambda with the highest :func:`class_mean_f1` wins (ties: the lowest); the one-theta
    choice is reported beside it (``global``). ``min_precision`` (per class only): each
    class's theta is chosen among those whose kept boxes reach it. The test drives are not
    read."""
    classes = tuple(teachers[0].classes)
    index = {c: k for k, c in enumerate(classes)}
    ct = best_detector(teachers)
    runs: dict[str, dict[float, Matched]] = {
        m: {lam: Matched() for lam in (LAMBDAS if m == "concordance" else (0.0,))} for m in METHODS
    }
    n_gt: dict[int, int] = {}  # per class id; boxes of other types (a bus) count in total only
    total = 0
    for seq in find_sequences(val):
        for i in range(len(seq)):
            gt = in_grid(read_boxes(box_file(seq, i)), extent)
            total += len(gt)
            for k in (index[g.type] for g in gt if g.type in index):
                n_gt[k] = n_gt.get(k, 0) + 1
            # one voxelisation of the widest window for all four teachers
            dets = teacher_detections([*teachers, twin], seq.window(i, twin.past, twin.future))
            sources = {"concordance": dets[:-1], "ct": dets[:-1], "ensemble": dets[-2:]}
            for method, by_lam in runs.items():
                for lam, m in by_lam.items():
                    pl, used = fuse(sources[method], method, lam, None, ct_teacher=ct)  # type: ignore[arg-type]
                    boxes = pseudo_boxes(pl, used, classes)
                    a, b = match_pseudo_boxes(boxes, gt)
                    m.scores.append(a)
                    m.labels.append(np.array([index[x.type] for x in boxes], np.int64))
                    m.right.append(b["centre"])
    out: dict[str, Any] = {}
    for method, by_lam in runs.items():
        arrays = {lam: m.arrays() for lam, m in by_lam.items()}
        curves = {lam: curve(sc, ok, total) for lam, (sc, _, ok) in arrays.items()}
        lam, j = pick(curves)
        q = curves[lam]
        one = {"theta": float(THETAS[j]), "lambda": float(lam), "f1": float(f1(q)[j]),
               "precision": q["precision"][j], "recall": q["recall"][j]}  # fmt: skip
        common = {"curves": {f"{k:g}": v for k, v in curves.items()}, "num_gt": total}
        if not per_class:
            out[method] = {**one, **common}
            continue
        sc, lab, ok = arrays[lam]
        one["class_mean_f1"] = class_mean_f1(sc, lab, ok, np.full(len(classes), one["theta"]),
                                             n_gt)  # fmt: skip
        best: tuple[float, float, dict[str, Any]] | None = None
        for lam_k, (sc, lab, ok) in arrays.items():  # lambdas ascending: ties keep the lowest
            th = class_thetas(sc, lab, ok, n_gt, classes, one["theta"], min_precision)
            mean = class_mean_f1(sc, lab, ok, th["theta"], n_gt)
            if best is None or mean > best[1]:
                best = (lam_k, mean, th)
        assert best is not None
        lam_k, mean, th = best
        sc, lab, ok = arrays[lam_k]
        out[method] = {"theta": dict(zip(classes, th["theta"].tolist(), strict=True)),
                       "lambda": float(lam_k), **kept_quality(sc, ok, lab, th["theta"], total),
                       "class_mean_f1": mean, "by_class": th["by_class"], "global": one,
                       **common}  # fmt: skip
    out["ct_teacher"] = ct
    out["match"] = "centre"
    out["per_class"] = per_class
    out["min_precision"] = min_precision
    return out


def used_theta(choice: Mapping[str, Any], classes: tuple[str, ...]) -> float | tuple[float, ...]:
    """A method's chosen theta as the pseudo-labeler and the student take it: one number, or
    one per class in the order of ``classes``."""
    th = choice["theta"]
    return tuple(float(th[c]) for c in classes) if isinstance(th, Mapping) else float(th)


def pick_background(val_map: dict[float, float | None]) -> float:
    """The background weight with the highest validation mAP (``None`` counts as 0); ties go
    to the larger weight, the recipe of human-labeled frames."""
    return max(val_map, key=lambda w: (val_map[w] or 0.0, w))


def _one(b: Box3D) -> Boxes:
    return _many([b])


def _many(bs: list[Box3D]) -> Boxes:
    a = boxes_to_arrays(bs)
    return Boxes(a.center, a.size, a.yaw, np.ones((len(bs), 1), np.float32))


def throughput(
    teachers: list[DetectionPredictor],
    data: Path,
    points: int,
    lam: float,
    theta: float | tuple[float, ...],
    repeats: int = 3,
    threads: tuple[int, ...] = THROUGHPUT_THREADS,
) -> dict[str, Any]:
    """Scans per second of box pseudo-labeling on windows densified to ``points`` per scan,
    with each torch thread count of ``threads``; the top-level figures are the last's."""
    seq = find_sequences(data)[0]
    past = max(t.past for t in teachers)
    win = seq.window(len(seq) // 2, past, past)
    rng = np.random.default_rng(0)
    parts_p, parts_t = [], []
    for off in np.unique(win.t):  # each frame of the window copied, jittered, to ``points``
        pts = win.points[win.t == off]
        reps = -(-points // max(len(pts), 1))
        dense = np.repeat(pts, reps, axis=0)[:points].copy()
        dense[:, :3] += rng.normal(0, 0.05, (len(dense), 3)).astype(np.float32)
        parts_p.append(dense)
        parts_t.append(np.full(len(dense), off, np.int16))
    p, t = np.concatenate(parts_p), np.concatenate(parts_t)
    dense_win = Window(0, p, t, t.astype(np.int32), None, np.zeros(len(p), bool))
    before = torch.get_num_threads()
    by_threads: dict[str, float] = {}
    load = os.getloadavg()[0]
    try:
        for n in threads:
            torch.set_num_threads(n)
            teacher_detections(teachers, dense_win)  # warm-up
            t0 = time.perf_counter()
            for _ in range(repeats):
                fuse(teacher_detections(teachers, dense_win), "concordance", lam,
                     np.asarray(theta, np.float32))  # fmt: skip
            by_threads[str(n)] = repeats / (time.perf_counter() - t0)
    finally:
        torch.set_num_threads(before)
    sps = by_threads[str(threads[-1])]
    return {"points_per_scan": points, "teachers": len(teachers), "window_frames":
            len(np.unique(t)), "seconds_per_scan": 1 / sps, "scans_per_second": sps,
            "threads": threads[-1], "scans_per_second_by_threads": by_threads,
            "load_1min": [load, os.getloadavg()[0]]}  # fmt: skip


@dataclass(frozen=True)
class PseudoLabelJob:
    """One method's box pseudo-labels of ``frames`` (D^u), written under ``out``, by the
    teachers at ``paths`` decoding at ``decode_score``."""

    method: str
    paths: list[Path]
    frames: dict[Path, list[int]]
    out: Path
    lam: float
    theta: float | tuple[float, ...]  # one for all classes, or one per class
    extent: float
    decode_score: float = DECODE_SCORE


def pseudo_label_job(job: PseudoLabelJob) -> tuple[dict[str, Any], dict[str, Any]]:
    """Run ``job`` (in a worker): the manifest and the pseudo-boxes' precision and recall
    against theta."""
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    teachers = [DetectionPredictor.load(p_, "cpu", job.decode_score) for p_ in job.paths]
    man = pseudo_label_boxes_dataset(teachers, job.frames, job.out, lam=job.lam,
                                     theta=job.theta, method=job.method)  # type: ignore[arg-type]  # fmt: skip
    q: dict[str, Any] = dict(pl_quality(job.out, job.frames, job.extent, job.theta,
                                        tuple(man["classes"])))  # fmt: skip
    used = (job.theta if isinstance(job.theta, float)
            else dict(zip(man["classes"], job.theta, strict=True)))  # fmt: skip
    q.update(theta_used=used, lambda_used=job.lam, counts=man["counts"],
             seconds=time.perf_counter() - t0)  # fmt: skip
    return man, q


def teacher_jobs(
    scale: Scale, labeled: list[DetectionRef], work: Path, test: Path | None,
    val: list[DetectionRef],
) -> list[Job]:  # fmt: skip
    """The teachers on D^l: ``T_{-n:n}`` of every range (seed 1), then the widest range's
    second seed (seed 2) for the same-range ensemble; validated on ``val``."""
    wide = scale.ranges[-1]
    return [
        *(Job(f"teacher-{n}", train_config(scale, n, n, 1), labeled, work, test, val)
          for n in scale.ranges),
        Job(f"teacher-{wide}-seed2", train_config(scale, wide, wide, 2), labeled, work, test,
            val),
    ]  # fmt: skip


def student_refs(
    labeled: list[DetectionRef], unlabeled: dict[Path, list[int]], pl: Path,
    theta: float | tuple[float, ...],
) -> list[DetectionRef]:  # fmt: skip
    """A student's frames: D^l with its human boxes, D^u with the pseudo-boxes under ``pl``
    (boxes below ``theta``, one for all classes or one per class, are don't care)."""
    return labeled + [
        DetectionRef(root, i, pl / "sequences" / Sequence(root).name / "boxes"
                     / f"{Sequence(root).frame_names[i]}.txt", theta)
        for root, idx in unlabeled.items() for i in idx
    ]  # fmt: skip


def background_jobs(
    scale: Scale, refs: list[DetectionRef], work: Path, suffix: str = ""
) -> list[Job]:
    """One concordance student (the first seed) per candidate of
    ``scale.background_weights``, named ``choice-background-W`` + ``suffix``; none of them
    reads the test drives."""
    p, seed = scale.student_past, scale.seeds[0]
    return [
        Job(f"choice-background-{w:g}{suffix}",
            train_config(scale, p, 0, seed, student=True, background=w), refs, work, None)
        for w in scale.background_weights
    ]  # fmt: skip


def validation_scores(
    work: Path, jobs: list[Job], val: Path, extent: float
) -> dict[str, dict[str, Any]]:
    """Each trained job's :func:`score` on the validation drives ``val``, as the test drives
    are scored (boxes within ``extent``)."""
    return {job.name: val_score(load_model(work, job.name), val, extent) for job in jobs}


def val_score(pred: DetectionPredictor, val: Path, extent: float) -> dict[str, Any]:
    """``pred``'s :func:`score` over every frame of the drives under ``val``."""
    frames = predict_frames(pred, val)
    return score([g for d in frames for g in d[0]], [x for d in frames for x in d[1]], extent)


def run(
    scale: Scale, work: Path, world_seed: int = DEFAULT_WORLD_SEED, workers: int = 2
) -> dict[str, Any]:
    torch.set_num_threads(1)
    t_start = time.perf_counter()
    data = ensure_data(work / "data", scale, world_seed)
    train_seqs = find_sequences(data["train"])
    labeled, split, absent = box_split(train_seqs, scale.labeled_fraction)
    unlabeled = {Path(k): v for k, v in split["unlabeled"].items()}
    val = all_refs(data["val"])
    p = scale.student_past
    doc: dict[str, Any] = {"scale": asdict(scale), "world_seed": world_seed,
                           "labeled_frames": len(labeled), "absent_classes": absent,
                           "workers": workers, "ap": {}, "pseudo_labels": {}, "seconds": {},
                           "training": {}, "load_1min_start": os.getloadavg()[0]}  # fmt: skip
    per_model: dict[str, list[list[Frames]]] = {}
    test = data["test"]
    wide = scale.ranges[-1]
    jobs = teacher_jobs(scale, labeled, work, test, val)
    t0 = time.perf_counter()
    for n, frames in zip(scale.ranges, fit_all(jobs, workers, doc), strict=False):
        per_model[f"teacher_{n}"] = [frames]
    doc["seconds"]["teachers"] = time.perf_counter() - t0
    teachers = [load_model(work, f"teacher-{n}") for n in scale.ranges]
    twin = load_model(work, f"teacher-{wide}-seed2")
    t0 = time.perf_counter()
    classes = tuple(teachers[0].classes)
    choice = choose_on_validation(teachers, twin, data["val"], scale.extent,
                                  scale.theta_per_class)  # fmt: skip
    doc["seconds"]["choice_on_validation"] = time.perf_counter() - t0
    doc["choice"] = choice
    paths = {n: work / "models" / f"{n}.pt" for n in [j.name for j in jobs]}
    names = [f"teacher-{n}" for n in scale.ranges]
    sources = {"concordance": names, "ct": names,
               "ensemble": [names[-1], f"teacher-{wide}-seed2"]}  # fmt: skip
    pl_jobs = [
        PseudoLabelJob(m, [paths[n] for n in sources[m]], unlabeled, work / "pl" / m,
                       choice[m]["lambda"], used_theta(choice[m], classes), scale.extent)
        for m in METHODS
    ]  # fmt: skip
    t0 = time.perf_counter()
    pl_out = in_processes(pseudo_label_job, pl_jobs, workers)
    doc["seconds"]["pseudo_labels"] = time.perf_counter() - t0
    for m, (_, q) in zip(METHODS, pl_out, strict=True):
        doc["pseudo_labels"][m] = q
    doc["ct_teacher"] = scale.ranges[choice["ct_teacher"]]
    gt_all = [DetectionRef(s.root, i) for s in train_seqs for i in range(len(s))]

    def refs_of(method: str) -> list[DetectionRef]:
        return student_refs(labeled, unlabeled, work / "pl" / method,
                            used_theta(choice[method], classes))  # fmt: skip

    t0 = time.perf_counter()
    if len(scale.background_weights) > 1:
        bg_jobs = background_jobs(scale, refs_of("concordance"), work)
        fit_all(bg_jobs, workers, doc)
        on_val = validation_scores(work, bg_jobs, data["val"], scale.extent)
        val_map = {w: on_val[j.name]["av2_map"]
                   for w, j in zip(scale.background_weights, bg_jobs, strict=True)}  # fmt: skip
        background = pick_background(val_map)
        by = f"student_concordance, seed {scale.seeds[0]}"
    else:  # chosen ahead on validation (bench.detection_background)
        (background,), val_map, by = scale.background_weights, {}, "bench.detection_background"
    choice["pseudo_background_weight"] = {
        "chosen": background, "val_map_av2": {f"{w:g}": v for w, v in val_map.items()},
        "by": by}  # fmt: skip
    doc["seconds"]["choice_of_background"] = time.perf_counter() - t0
    jobs, kinds = [], []
    for seed in scale.seeds:
        jobs.append(Job(f"supervised-s{seed}", train_config(scale, p, 0, seed),
                        labeled, work, test))  # fmt: skip
        kinds.append("supervised")
        for method in METHODS:
            jobs.append(
                Job(
                    f"student-{method}-s{seed}",
                    train_config(scale, p, 0, seed, student=True, background=background),
                    refs_of(method),
                    work,
                    test,
                )
            )
            kinds.append(f"student_{method}")
        jobs.append(Job(f"oracle-s{seed}", train_config(scale, p, 0, seed), gt_all,
                        work, test))  # fmt: skip
        kinds.append("oracle")
    t0 = time.perf_counter()
    for kind, frames in zip(kinds, fit_all(jobs, workers, doc), strict=True):
        per_model.setdefault(kind, []).append(frames)
    doc["seconds"]["students"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    for name, runs in per_model.items():
        gts = [g for r in runs for d in r for g in d[0]]
        prs = [x for r in runs for d in r for x in d[1]]
        doc["ap"][name] = score(gts, prs, scale.extent)
    doc["ci"] = bootstrap(per_model, scale.extent, scale.bootstrap)
    doc["seconds"]["scoring"] = time.perf_counter() - t0
    doc["gap_closure"] = gap_closure({k: v["av2_map"] for k, v in doc["ap"].items()})
    # reported beside the floor's mAP, never chosen by: the paper's 0.63 divides vehicle AP
    doc["gap_closure_vehicle"] = gap_closure({k: v["av2_vehicle_ap"] for k, v in doc["ap"].items()})
    doc["throughput"] = throughput(teachers, test, scale.speed_points, choice[
        "concordance"]["lambda"], used_theta(choice["concordance"], classes))  # fmt: skip
    doc["floors"] = floors(doc)
    doc["seconds"]["total"] = time.perf_counter() - t_start
    doc["load_1min_end"] = os.getloadavg()[0]
    doc["cpu_seconds"] = cpu_seconds()
    return doc


def cpu_seconds() -> float:
    """CPU time of this process and its finished workers: what a run would take on idle
    cores."""
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(
        resource.RUSAGE_CHILDREN)  # fmt: skip
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def probe_parser(description: str) -> argparse.ArgumentParser:
    """The arguments of a probe over the benchmark's work folder: ``--world-seed``,
    ``--work`` (:func:`work_folder`) and ``--workers``."""
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--world-seed", type=int, default=DEFAULT_WORLD_SEED)
    ap.add_argument("--work", type=Path, default=None, help="default: the benchmark's")
    ap.add_argument("--workers", type=int, default=2)
    return ap


def write_probe(
    name: str, world_seed: int, doc: dict[str, Any], markdown: Callable[[dict[str, Any]], str]
) -> None:
    """Write a probe's ``doc`` and its ``markdown`` as ``RESULTS/NAME[-world-N].{json,md}``
    (the suffix on a world other than the default) and print the markdown."""
    stem = name + ("" if world_seed == DEFAULT_WORLD_SEED else f"-world-{world_seed}")
    text = markdown(doc)
    atomic_write_text(RESULTS / f"{stem}.json", json.dumps(doc, indent=2) + "\n")
    atomic_write_text(RESULTS / f"{stem}.md", text)
    print(text)


def work_folder(world_seed: int, work: Path | None = None) -> Path:
    """``work``, else the full benchmark's work folder on ``world_seed``."""
    return work or Path("bench") / "cache" / experiment(FULL, world_seed, None)[0].name


def gap_closure(score: Mapping[str, float | None]) -> float | None:
    """``(student_concordance - supervised) / (oracle - supervised)`` of the models' ``score``
    (``None`` counts as 0); ``None`` when the oracle does not lead the supervised model."""
    s = {k: v or 0.0 for k, v in score.items()}
    room = s["oracle"] - s["supervised"]
    return (s["student_concordance"] - s["supervised"]) / room if room else None


def floors(doc: dict[str, Any]) -> dict[str, Any]:
    ap = {k: v["av2_map"] or 0.0 for k, v in doc["ap"].items()}
    pl = doc["pseudo_labels"]

    def precision_at(q: dict[str, list[float]], recall: float) -> float | None:
        r, pr = np.asarray(q["recall"]), np.asarray(q["precision"])
        ok = r >= recall
        return float(np.nanmax(pr[ok])) if ok.any() else None

    def equal_recall(match: str | None) -> dict[str, Any]:
        qc, qt = ((pl["concordance"], pl["ct"]) if match is None
                  else (pl["concordance"][match], pl["ct"][match]))  # fmt: skip
        common = min(max(qc["recall"]), max(qt["recall"]))
        pc, pt = precision_at(qc, common), precision_at(qt, common)
        return {"recall": common, "concordance": pc, "ct": pt,
                "met": pc is not None and pt is not None and pc > pt}  # fmt: skip

    precise = equal_recall(None)
    for match in MATCHES[1:]:  # beside the floor's match, never chosen by
        if match in pl["concordance"]:
            precise[match] = equal_recall(match)
    return {
        "concordance_beats_ensemble_beats_supervised":
            ap["student_concordance"] > ap["student_ensemble"] > ap["supervised"],
        "gap_closure_at_least_0.60": (doc["gap_closure"] or 0.0) >= 0.60,
        "concordance_more_precise_than_ct_at_equal_recall": precise,
        "throughput_at_least_0.5_scans_per_second":
            doc["throughput"]["scans_per_second"] >= 0.5,
    }  # fmt: skip


def plot(path: Path, doc: dict[str, Any]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(9, 3.6))
    for method, q in doc["pseudo_labels"].items():
        line = ax[0].plot(q["theta"], q["precision"], marker=".", label=method)[0]
        ax[1].plot(q["theta"], q["recall"], marker=".", label=method)
        for a, what in zip(ax, ("precision", "recall"), strict=True):
            if isinstance(q["theta_used"], dict):  # per class: the kept boxes' level
                a.axhline(q["at_theta_used"][what], ls=":", color=line.get_color())
                continue
            j = int(np.argmin(np.abs(np.asarray(q["theta"]) - q["theta_used"])))
            a.plot([q["theta"][j]], [q[what][j]], "o", ms=9, color=line.get_color())
    for a, what in zip(ax, ("precision", "recall"), strict=True):
        a.set_xlabel("theta")
        a.set_ylabel(f"pseudo-box {what}")
        a.grid(alpha=0.3)
    ax[0].legend()
    fig.suptitle(f"box pseudo-labels on D^u ({doc['scale']['name']})")
    fig.tight_layout()
    buf = io.BytesIO()  # written whole or not at all, like every result file
    fig.savefig(buf, format="png", dpi=110)
    atomic_write_bytes(path, buf.getvalue())
    plt.close(fig)


def _match_words(choice: dict[str, Any]) -> str:
    """How the run's choice matched pseudo-boxes (runs before the centre match used IoU)."""
    if choice.get("match") == "centre":
        return ("Argoverse's centre-distance assignment, precision and recall averaged over "
                "0.5, 1, 2 and 4 m")  # fmt: skip
    return "class right, BEV IoU >= 0.5"


def _per_class_words(choice: dict[str, Any]) -> str:
    if not choice.get("per_class"):
        return ""
    return (": one theta per class, each class's best F1, and the lambda with the best mean "
            "of the classes' F1")  # fmt: skip


def cell(x: float | None, digits: int = 3) -> str:
    """A number in a results table: ``-`` for none."""
    return "-" if x is None else f"{x:.{digits}f}"


def theta_words(theta: float | dict[str, float]) -> str:
    if isinstance(theta, dict):  # above 1: none of the class is kept
        return ", ".join(f"{k} {'none' if v > 1 else f'{v:.2f}'}" for k, v in theta.items())
    return f"{theta:.2f}"


def _mixing(frac: float | None) -> str:
    return "drawn uniformly from D^l + D^p" if frac is None else f"{frac:g} from D^l"


def _world(synth: dict[str, Any]) -> str:
    kind = "diverse drives" if synth.get("diverse") else "one street kind"
    return f"{kind}, dropout {synth.get('dropout', 0.05):g}"


def markdown(doc: dict[str, Any]) -> str:
    s = doc["scale"]
    ch = doc["choice"]
    tr = doc["training"]
    steps = sorted({v["steps"] for v in tr.values()})
    lines = [f"# Detection benchmark ({s['name']}, world seed {doc['world_seed']})", "",
             f"{doc['labeled_frames']} labeled frames ({s['labeled_fraction']:.0%} of each of "
             f"{s['train_sequences']} drives), teachers T{list(s['ranges'])} (+ a second seed "
             f"of T{s['ranges'][-1]} for E^{{{s['ranges'][-1]},{s['ranges'][-1]}}}), student "
             f"S_-{s['student_past']}:0, about {s['steps']} steps per model ({steps[0]}-"
             f"{steps[-1]}: whole epochs), student batches "
             f"{_mixing(s.get('student_labeled_fraction'))}, seeds {list(s['seeds'])}, "
             f"world {_world(s.get('synth', {}))}. Test: "
             f"{s['test_sequences']} drive(s) x {s['eval_frames']} frames, boxes within "
             f"{s['extent']:g} m. 1 torch thread per model, 2 CPU cores (1-min "
             f"load {doc['load_1min_start']:.2f} at the start, {doc['load_1min_end']:.2f} at "
             f"the end); {doc['seconds']['total'] / 60:.0f} min in all.", "",
             "## Choices on the validation drives (never the test drives)", "",
             "Each method pseudo-labels the validation frames; theta (and lambda for "
             "concordance) with the highest F1 of the kept pseudo-boxes against the human "
             f"boxes ({_match_words(ch)}) is used on D^u and by the student"
             f"{_per_class_words(ch)}.", ""]  # fmt: skip
    per_class = bool(ch.get("per_class"))
    header = ["| method | theta | lambda | val precision | val recall | val F1 |"
              + (" val class-mean F1 |" if per_class else ""),
              "| --- " * (7 if per_class else 6) + "|"]  # fmt: skip

    def row(m: str, c: dict[str, Any]) -> str:
        mean = f" {c['class_mean_f1']:.3f} |" if per_class else ""
        return (f"| {m} | {theta_words(c['theta'])} | {c['lambda']:g} | {c['precision']:.3f} | "
                f"{c['recall']:.3f} | {c['f1']:.3f} |{mean}")  # fmt: skip

    lines += [*header, *(row(m, ch[m]) for m in METHODS)]
    if per_class:
        lines += ["", "One theta for all classes instead (reported, not used):", "", *header,
                  *(row(m, ch[m]["global"]) for m in METHODS)]  # fmt: skip
    bg = ch["pseudo_background_weight"]
    tried = ", ".join(f"{w}: {'-' if v is None else f'{v:.3f}'}"
                      for w, v in bg["val_map_av2"].items())  # fmt: skip
    how = (f"validation Argoverse mAP of {bg['by']} with each: {tried}" if tried
           else f"chosen ahead on validation by {bg['by']}")  # fmt: skip
    lines += ["", f"CT teacher (best validation Argoverse mAP): T{doc['ct_teacher']}.", "",
              f"Background weight of the students' pseudo-labeled frames: {bg['chosen']:g} "
              f"({how}).", "",
              "## AP on the test drives", "",
              "| model | Argoverse mAP | 95 % CI (drives x seeds) | vehicle AP | KITTI 3D mod "
              "| KITTI BEV mod |", "| --- | --- | --- | --- | --- | --- |"]  # fmt: skip

    for name, v in doc["ap"].items():
        ci = doc["ci"][name]
        lines.append(f"| {name} | {cell(v['av2_map'])} | {cell(ci['low'])} - "
                     f"{cell(ci['high'])} | {cell(v.get('av2_vehicle_ap'))} | "
                     f"{cell(v['kitti_3d_moderate'])} | "
                     f"{cell(v['kitti_bev_moderate'])} |")  # fmt: skip
    gc = doc["gap_closure"]
    gci = doc["ci"]["gap_closure"]
    tp = doc["throughput"]
    lines += ["", f"Intervals: {doc['ci']['over']}, {doc['ci']['draws']} paired draws.", "",
              f"Gap closure (Argoverse mAP, the floor's): {cell(gc)} (95 % CI {cell(gci['low'])} - "
              f"{cell(gci['high'])}). Of the Argoverse vehicle AP (cars and trucks as one class, "
              f"the paper's 0.63): {cell(doc.get('gap_closure_vehicle'))}.", ""]  # fmt: skip
    for key in ("concordance_minus_ensemble", "ensemble_minus_supervised",
                "concordance_minus_ct"):  # fmt: skip
        d = doc["ci"][key]
        lines.append(f"- {key.replace('_', ' ')}: 95 % CI {cell(d['low'])} - {cell(d['high'])}")
    by = tp.get("scans_per_second_by_threads", {str(tp["threads"]): tp["scans_per_second"]})
    rates = ", ".join(f"{v:.2f} scans/s with {k} thread{'s' if k != '1' else ''}"
                      for k, v in by.items())  # fmt: skip
    lines += ["", f"Throughput: {rates} ({tp['teachers']} teachers, "
              f"{tp['points_per_scan']:,} points per scan, {tp['window_frames']}-frame "
              f"window, 1-min load {tp['load_1min'][0]:.2f} - "
              f"{tp['load_1min'][1]:.2f}).", "",
              "## Training", "", "| model | steps | s/step | first -> last epoch loss |",
              "| --- | --- | --- | --- |"]  # fmt: skip
    for name, v in tr.items():
        lines.append(f"| {name} | {v['steps']} | {v['seconds_per_step']:.2f} | "
                     f"{v['loss'][0]:.3f} -> {v['loss'][-1]:.3f} |")  # fmt: skip
    lines += ["", "## Floors", ""]
    for k, v in doc["floors"].items():
        lines.append(f"- {k}: {json.dumps(v)}")
    lines += ["", "Pseudo-label precision and recall against theta on D^u: the PNG beside "
              "this file (dots: the theta chosen on validation)."]  # fmt: skip
    return "\n".join(lines) + "\n"


def experiment(scale: Scale, world_seed: int, steps: int | None) -> tuple[Scale, Path]:
    """The scale and results folder of a run on ``world_seed`` with ``steps`` per model: the
    default world and budget keep ``scale`` and ``RESULTS``; another world or budget is an
    experiment with its own name (so its own cache) under ``RESULTS/experiments``, and the
    committed default run's results and models stay."""
    results = RESULTS
    if world_seed != DEFAULT_WORLD_SEED:
        scale, results = replace(scale, name=f"{scale.name}-world-{world_seed}"), EXPERIMENTS
    if steps is not None and steps != scale.steps:
        scale = replace(scale, name=f"{scale.name}-steps-{steps}", steps=steps)
        results = EXPERIMENTS
    return scale, results


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="the small version (minutes)")
    ap.add_argument("--world-seed", type=int, default=DEFAULT_WORLD_SEED)
    ap.add_argument("--work", type=Path, default=None)
    ap.add_argument("--workers", type=int, default=2, help="models trained at a time")
    ap.add_argument("--steps", type=int, default=None,
                    help="another step budget for every model (an experiment)")  # fmt: skip
    args = ap.parse_args()
    scale, results = experiment(QUICK if args.quick else FULL, args.world_seed, args.steps)
    work = args.work or Path("bench") / "cache" / scale.name
    doc = run(scale, work, args.world_seed, args.workers)
    results.mkdir(parents=True, exist_ok=True)
    atomic_write_text(results / f"{scale.name}.json", json.dumps(doc, indent=2) + "\n")
    atomic_write_text(results / f"{scale.name}.md", markdown(doc))
    plot(results / f"{scale.name}.png", doc)
    print(json.dumps({k: doc[k] for k in ("gap_closure", "floors")}, indent=2))


if __name__ == "__main__":
    main()
