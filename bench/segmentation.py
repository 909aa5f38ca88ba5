"""The paper's protocol on synthetic data.

Training sequences are split 20% labeled (first frames) / 80% unlabeled; separate
validation and test sequences. Trained: the supervised single-scan student ``S_{0:0}`` on
the 20%, teachers ``T_{-1:1}``, ``T_{-2:2}``, ``T_{-3:3}``, two more ``T_{-3:3}`` seeds for
the same-range ensemble ``E^{3,3,3}``, students from each kind of pseudo-label
(concordance, best single teacher with a confidence threshold = CT, ensemble) and the
oracle ``S_{0:0}`` on 100% of the training labels. Everything is reported on the test
sequences; pseudo-label quality is measured on the unlabeled training frames (their ground
truth exists in the synthetic world but is never used for training).
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import hashlib
import io
import json
import os
import platform
import subprocess
import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from bench.drive_split import labeled_drives
from bench.intervals import bootstrap
from bench.world import WORLD, ensure_drives
from models.atomic import atomic_write_bytes, atomic_write_text
from models.calibration import fit_confidence_map
from models.calibration_metrics import expected_calibration_error
from models.checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from models.class_balance import ClassWeighting, label_counts
from models.classmap import ClassMap
from models.concordance import IGNORE_ID, PseudoLabels, Theta, apply_threshold, below_threshold
from models.dataset import FrameRef
from models.inference import (
    Method,
    Predictor,
    PseudoLabelPaths,
    combine,
    soft_targets,
    write_pseudo_labels,
)
from models.metrics import (
    PrecisionCoverage,
    SegmentationEvaluator,
    confusion_matrix,
    iou,
    precision_coverage,
)
from models.networks.config import BackboneConfig, EncoderConfig, NetworkConfig
from models.networks.registry import build_network, count_parameters
from models.sequence import Sequence, find_sequences
from models.splits import Split, make_split
from models.synth.config import SynthConfig
from models.theta_choice import THETA_GRID, lowest_theta_at_precision
from models.training import TrainConfig, epochs_for_steps, steps_per_epoch, train, with_window

RESULTS = Path(__file__).resolve().parent / "results"
# Candidate thresholds: the product's grid, so the bench chooses theta as the service does.
THETAS = THETA_GRID
PL_METHODS = ("concordance", "ct", "ensemble")  # the pseudo-labels the students learn from
STUDENT_TARGETS = ("theta", "all", "soft")  # Scale.student_targets


@dataclass(frozen=True)
class Scale:
    """Size of one benchmark run (quick ~5 min, full ~1 h on 2 cores)."""

    name: str
    train_sequences: int
    val_sequences: int
    test_sequences: int
    # Frames per training sequence. 100-frame drives (D^l and D^u on different stretches of
    # street, as in SemanticKITTI) were measured and dropped: with 60 labeled frames the
    # single-scan S_20 came within 0.02-0.03 mIoU of every teacher, temporal context no
    # longer paid, and no pseudo-label could teach the student anything
    # (bench/results/experiments/segmentation-long-drives-*, docs/experiments.md, item 8).
    frames: int
    beams: int
    columns: int
    # Optimisation steps of every model (teachers, S_20, the three students, the oracle);
    # epochs derived per model. At CPU budgets the networks are step-limited, so unequal
    # steps would measure the budget, not the labels.
    steps: int
    # Steps of the teachers when they differ from ``steps`` (None: the same budget).
    teacher_steps: int | None = None
    # Seeds of the single-scan models (S_20, the three students, the oracle): each is
    # trained once per seed on the same pseudo-labels, and every reported single-scan
    # mIoU (and the gap closure, and the floors) is the mean over the seeds. One seed moves
    # a single-scan model by up to 0.07 (docs/experiments.md, item 12), more than the gaps the
    # floors compare. The teachers keep their own seeds (1, 2, 0 and the ensemble's 1, 2).
    single_scan_seeds: tuple[int, ...] = (0,)
    # Warm start: the three students, S_20 and the oracle all continue from the S_20 of
    # their seed for ``steps`` more steps (fresh optimizer and schedule), on D^l + D^p,
    # D^l alone and all ground truth respectively: one initialisation and one budget for
    # all five, so the comparison measures the labels only.
    warm_start: bool = False
    # Test-time views of every teacher (concordance, CT and ensemble alike) when it
    # pseudo-labels and when it is evaluated (Predictor views; 1: none).
    teacher_views: int = 1
    # Frames per validation / test sequence.
    eval_frames: int = 60
    batch_size: int = 2
    labeled_fraction: float = 0.2
    theta: float = 0.9
    lam: float = 0.1
    lams: tuple[float, ...] = (0.1, 0.05, 0.0)
    seed: int = 7
    speed_points: int = 120_000
    # Validation frames, evenly spaced over the validation sequences (theta, lambda and the
    # teachers' temperatures are chosen on them).
    val_frames: int = 20
    # Adam lr: the package default is 1e-3 (paper); at these short budgets (tens to a few
    # thousand steps) 5e-3 reached a lower loss in the same steps (docs/ENGINE.md).
    lr: float = 5e-3
    target_precision: float = 0.9
    # Share of every student batch drawn from D^l (TrainConfig.labeled_fraction_per_batch);
    # None: students sample D^l and D^p uniformly, exactly as the oracle samples its frames.
    student_labeled_fraction: float | None = 0.5
    # Teachers calibrated by temperature scaling on the validation frames (TrainConfig.
    # calibrate); the uncalibrated concordance is reported beside it.
    calibrate: bool = True
    # theta per class (lowest theta with validation precision >= target_precision for
    # that class; classes with fewer than theta_min_points predicted validation points
    # fall back to the method's global theta), for every method alike.
    per_class_theta: bool = False
    theta_min_points: int = 200
    synth: dict[str, Any] = field(default_factory=dict)
    # EncoderConfig overrides for every model (e.g. {"radius_growth": 2.0}); {}: defaults.
    encoder: dict[str, Any] = field(default_factory=dict)
    # BackboneConfig overrides for the single-scan models only (S_20, the three students,
    # the oracle; e.g. {"channels": (48, 64, 96)}); the teachers keep the default backbone.
    # {}: every model the same network.
    single_scan_backbone: dict[str, Any] = field(default_factory=dict)
    # Per-class cross-entropy weights of every model (TrainConfig.class_weighting).
    class_weighting: ClassWeighting = "none"
    # The labeled split: "drives" labels ceil(labeled_fraction * D) whole training drives,
    # drawn by the world seed and redrawn until every class the drives hold has labeled
    # points (bench.drive_split); "first_frames": the first frames of every drive.
    split: str = "drives"
    # Replicates: the whole pipeline (teachers, pseudo-labels, S_20, students, oracle)
    # once per seed r; teachers use their seeds + 10 r, the single-scan models seed r.
    # Every reported number is pooled over the replicates, with 95 % bootstrap intervals
    # over test drives and replicates (bench.intervals).
    seeds: tuple[int, ...] = (0,)
    # How the students get D^u's pseudo-labels (bench.student_targets): "theta", hard labels
    # where c reaches each method's theta; "all", hard labels on every point, weighted by
    # c; "soft", every point's target is the distribution its label comes from
    # (models.inference.soft_targets), weighted by c. theta is reported either way.
    student_targets: str = "theta"
    # Offset of the teachers' seeds in the replicate being run (set by run()).
    teacher_seed_offset: int = 0

    def __post_init__(self) -> None:
        if self.student_targets not in STUDENT_TARGETS:
            raise ValueError(
                f"student_targets {self.student_targets!r}: one of {', '.join(STUDENT_TARGETS)}"
            )


QUICK = Scale(
    "segmentation-quick",
    10,
    2,
    4,
    6,
    16,
    256,
    steps=40,
    eval_frames=6,
    val_frames=6,
    theta_min_points=50,
    seeds=(0, 1),
    synth=WORLD,
)
# Many short distinct drives (docs/benchmark.md): 40 training drives of 1 s (8 labeled),
# 6 validation drives (every choice), 12 test drives (computed once, never used to choose).
FULL = Scale(
    "segmentation",
    40,
    6,
    12,
    10,
    16,
    256,
    steps=2160,
    eval_frames=10,
    val_frames=30,
    seeds=(0, 1),
    synth=WORLD,
)


def seed_suffix(seed: int) -> str:
    """Name suffix of a single-scan model trained with ``seed`` (none for seed 0, whose
    cached checkpoints keep their names)."""
    return "" if seed == 0 else f"_seed{seed}"


SINGLE_SCAN = ("supervised_20", "student_concordance", "student_ct", "student_ensemble", "oracle")


def network(
    num_classes: int, past: int, future: int, encoder: dict[str, Any] | None = None
) -> NetworkConfig:
    """The benchmark's network (the package defaults; ``encoder``: EncoderConfig fields)."""
    return NetworkConfig(
        num_classes=num_classes,
        past=past,
        future=future,
        encoder=EncoderConfig(**(encoder or {})),
        backbone=BackboneConfig(),
    )


def single_scan_config(base: TrainConfig, scale: Scale) -> TrainConfig:
    """``base`` (the teachers' config at window 0:0) with the single-scan models' backbone
    overrides (``scale.single_scan_backbone``) applied; ``base`` itself when there are none."""
    return with_backbone(base, **scale.single_scan_backbone) if scale.single_scan_backbone else base


def with_backbone(cfg: TrainConfig, **fields: Any) -> TrainConfig:
    """``cfg`` with these fields of its network's backbone replaced (validated)."""
    backbone = BackboneConfig(**{**cfg.network.backbone.model_dump(), **fields})
    return cfg.model_copy(update={"network": cfg.network.model_copy(update={"backbone": backbone})})


def base_config(scale: Scale, num_classes: int) -> TrainConfig:
    """The benchmark's training config at window 0:0, seed 0 (epochs unset): the teachers'
    network (they set their window); the single-scan models' unless
    ``scale.single_scan_backbone`` changes it (:func:`single_scan_config`)."""
    return TrainConfig(
        network=network(num_classes, 0, 0, scale.encoder),
        batch_size=scale.batch_size,
        seed=0,
        device="cpu",
        lr=scale.lr,
        calibrate=scale.calibrate,
        class_weighting=scale.class_weighting,
    )


def pool_class_iou(iou: dict[str, dict[str, float]], seeds: tuple[int, ...]) -> None:
    """Per-class counterpart of :func:`pool_seeds`, in place: every single-scan model's
    per-seed ``{class: IoU}`` entries become one entry of per-class means."""
    for b in SINGLE_SCAN:
        runs = [iou.pop(f"{b}{seed_suffix(s)}") for s in seeds]
        iou[b] = {k: float(np.mean([r[k] for r in runs])) for k in runs[0]}


def class_points(labels: Iterable[np.ndarray], classmap: ClassMap) -> dict[str, int]:
    """Ground-truth points per evaluated class over ``labels``, training-id arrays."""
    n = label_counts(labels, classmap.num_classes)
    names = classmap.class_names
    return {names[k]: int(n[k]) for k in classmap.evaluated_ids}


def represented_classes(points: dict[str, dict[str, int]], ratio: float = 0.5) -> list[str]:
    """Classes that D^l holds in proportion: present in D^u and test, and with a share of
    D^l's points at least ``ratio`` times their share of D^u's. The rest (a cyclist the
    first 20 % of a drive barely passes) no teacher trained on D^l can label, as with a
    class absent from D^l (METHOD.md's known limit)."""
    lab, unl, test = points["labeled"], points["unlabeled"], points["test"]
    n_l, n_u = max(sum(lab.values()), 1), max(sum(unl.values()), 1)
    return [k for k in test if unl[k] and test[k] and lab[k] / n_l >= ratio * unl[k] / n_u]


def class_gap_closure(iou: dict[str, dict[str, float]], classes: list[str]) -> dict[str, float]:
    """Gap closure of every student over ``classes`` only: the summed per-class IoU lead
    over S_20 divided by the oracle's (NaN when the oracle has none)."""

    def lead(model: str) -> float:
        return sum(iou[model][k] - iou["supervised_20"][k] for k in classes)

    room = lead("oracle")
    students = ("student_concordance", "student_ct", "student_ensemble")
    return {m: lead(m) / room if room else float("nan") for m in students}


def represented_summary(doc: dict[str, Any]) -> dict[str, Any]:
    """The diagnostic ``gap_closure_represented_classes`` of a result document."""
    classes = represented_classes(doc["class_points"])
    return {
        "rule": "classes present in D^u and test whose share of the D^l points is at least "
        "half their share of the D^u points",
        "classes": classes,
        "left_out": [
            k
            for k in doc["class_points"]["test"]
            if k not in classes
            and any(doc["class_points"][part][k] for part in ("labeled", "unlabeled", "test"))
        ],
        "gap_closure": {
            m: round(v, 4) for m, v in class_gap_closure(doc["iou_per_class"], classes).items()
        },
    }


def with_steps(c: TrainConfig, refs: list[FrameRef], steps: int) -> TrainConfig:
    """``c`` with the epochs that give ``refs`` ``steps`` optimisation steps (the product's
    rule, ``models.training.epochs_for_steps``)."""
    return c.model_copy(update={"epochs": epochs_for_steps(c, refs, steps)})


def plain_names(values: dict[str, Any], seeds: tuple[int, ...]) -> dict[str, Any]:
    """``values`` with the single-scan models of a one-seed replicate under their plain
    names (``oracle_seed1`` -> ``oracle``; teachers keep theirs)."""
    if len(seeds) != 1:
        return values
    suffix = seed_suffix(seeds[0])
    renamed = {f"{b}{suffix}": b for b in SINGLE_SCAN} if suffix else {}
    return {renamed.get(k, k): v for k, v in values.items()}


def pool_seeds(miou: dict[str, float], seeds: tuple[int, ...]) -> dict[str, list[float]]:
    """Replace, in ``miou``, every single-scan model's per-seed entries (``oracle``,
    ``oracle_seed1``, ...) by their mean under the plain name; returns the per-seed values
    in ``seeds`` order."""
    per_seed = {b: [miou.pop(f"{b}{seed_suffix(s)}") for s in seeds] for b in SINGLE_SCAN}
    miou.update({b: float(np.mean(v)) for b, v in per_seed.items()})
    return per_seed


class Timer:
    """Wall time and counts per stage."""

    def __init__(self) -> None:
        self.stages: dict[str, dict[str, Any]] = {}

    def add(self, name: str, seconds: float, **info: Any) -> None:
        self.stages[name] = {"seconds": round(seconds, 3), **info}
        print(f"[bench] {name}: {seconds:.1f}s {info}", flush=True)


def ensure_data(root: Path, scale: Scale) -> dict[str, Path]:
    """Generate (once, cached by scale) the train/val/test datasets with fixed seeds."""
    cfg = SynthConfig(beams=scale.beams, columns=scale.columns, **scale.synth)
    out: dict[str, Path] = {}
    for i, (part, n) in enumerate(
        [
            ("train", scale.train_sequences),
            ("val", scale.val_sequences),
            ("test", scale.test_sequences),
        ]
    ):
        frames = scale.frames if part == "train" else scale.eval_frames
        out[part] = ensure_drives(root / part, n, frames, scale.seed * 100 + i, cfg)
    return out


def data_key(data: dict[str, Path]) -> str:
    """Key of the data every cached model was trained on: the training and validation
    sequences' synth.json (models from an older scale or world must never be reused; the
    test sequences reach no training, so adding some keeps every cached model)."""
    blob = b"".join((data[p] / "synth.json").read_bytes() for p in ("train", "val"))
    return hashlib.sha256(blob).hexdigest()[:12]


def refs_all(data: Path) -> list[FrameRef]:
    return [FrameRef(s.root, i) for s in find_sequences(data) for i in range(len(s))]


def validation_frames(val_data: Path, n: int) -> list[FrameRef]:
    """``n`` frames evenly spaced over the validation sequences (theta, lambda and the
    teachers' temperatures are chosen on them)."""
    frames = refs_all(val_data)
    pick = np.linspace(0, len(frames) - 1, min(n, len(frames))).round()
    return [frames[int(i)] for i in pick]


def evaluate_frames(
    pred: Predictor, frames: list[tuple[Sequence, int]], classmap: ClassMap
) -> dict[str, Any]:
    """Official-style mIoU of one network over ``(sequence, frame index)`` pairs."""
    ev = SegmentationEvaluator(classmap.num_classes, classmap.ignore)
    for seq, i in frames:
        ev.add(pred.predict_probs(seq, i).argmax(1), classmap.to_train(gt_labels(seq, i)))
    return ev.result(classmap)


def unlabeled_miou(
    models: dict[str, Predictor],
    refs: list[FrameRef],
    seeds: tuple[int, ...],
    classmap: ClassMap,
) -> dict[str, Any]:
    """mIoU on D^u of the three teachers and of S_20 (``per_seed`` and their mean): the
    teachers' lead there is what their pseudo-labels can teach beyond what S_20 knows."""
    seqs = {r.sequence: Sequence(r.sequence) for r in refs}
    frames = [(seqs[r.sequence], r.index) for r in refs]
    out: dict[str, Any] = {
        n: round(evaluate_frames(models[n], frames, classmap)["miou"], 4)
        for n in ("teacher_1", "teacher_2", "teacher_3")
    }
    s20 = [
        evaluate_frames(models[f"supervised_20{seed_suffix(s)}"], frames, classmap)["miou"]
        for s in seeds
    ]
    out["supervised_20"] = round(float(np.mean(s20)), 4)
    out["supervised_20_per_seed"] = [round(x, 4) for x in s20]
    return out


def frames_of(data: Path) -> list[tuple[Sequence, int]]:
    """Every ``(sequence, frame index)`` of the dataset folder ``data``."""
    return [(seq, i) for seq in find_sequences(data) for i in range(len(seq))]


def evaluate_drives(pred: Predictor, data: Path, classmap: ClassMap) -> np.ndarray:
    """(D, K, K) int64 confusion matrix of one network per drive (sequence) of ``data``,
    rows = prediction: the unit the bootstrap intervals resample."""
    out = []
    for seq in find_sequences(data):
        ev = SegmentationEvaluator(classmap.num_classes, classmap.ignore)
        for i in range(len(seq)):
            ev.add(pred.predict_probs(seq, i).argmax(1), classmap.to_train(gt_labels(seq, i)))
        out.append(ev.conf)
    return np.stack(out)


def confusion_result(conf: np.ndarray, classmap: ClassMap) -> dict[str, Any]:
    """``miou`` and per-class ``iou`` of one (K, K) confusion matrix."""
    return iou(conf, classmap.ignore, classmap.class_names).to_dict()


def drive_class_counts(seqs: list[Sequence], classmap: ClassMap) -> np.ndarray:
    """(D, K) int64 ground-truth points per drive and training id."""
    return np.stack(
        [
            label_counts(
                (classmap.to_train(gt_labels(q, i)) for i in range(len(q))), classmap.num_classes
            )
            for q in seqs
        ]
    )


def protocol_split(
    train_seqs: list[Sequence], scale: Scale, classmap: ClassMap
) -> tuple[Split, dict[str, Any]]:
    """D^l / D^u of ``scale.split`` and what was drawn (labeled drives, attempt)."""
    if scale.split == "first_frames":
        return make_split(train_seqs, scale.labeled_fraction, classmap=classmap), {
            "rule": "first frames of every drive"
        }
    if scale.split != "drives":
        raise ValueError(f"split must be 'drives' or 'first_frames', got {scale.split!r}")
    counts = drive_class_counts(train_seqs, classmap)
    pick, attempt = labeled_drives(
        counts, scale.labeled_fraction, scale.seed, list(classmap.evaluated_ids)
    )
    frames = {train_seqs[d].name: list(range(len(train_seqs[d]))) for d in pick}
    split = make_split(train_seqs, frames=frames, classmap=classmap)
    return split, {
        "rule": f"ceil({scale.labeled_fraction} x {len(train_seqs)}) whole drives drawn by "
        f"the world seed {scale.seed}, redrawn until every class the training drives hold "
        "has labeled points",
        "labeled_drives": [train_seqs[d].name for d in pick],
        "attempt": attempt,
    }


def pseudo_label_ece(
    pls: dict[tuple[str, int], PseudoLabels],
    gts: dict[tuple[str, int], np.ndarray],
    bins: int = 15,
) -> float:
    """ECE (``bins`` bins) of the unthresholded confidence ``c`` against pseudo-label
    correctness over every point with a non-ignored ground truth."""
    return expected_calibration_error(*confidence_and_correctness(pls, gts), bins)


def confidence_and_correctness(
    pls: dict[tuple[str, int], PseudoLabels], gts: dict[tuple[str, int], np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    """``c`` (N,) float in [0, 1] and whether the pseudo-label is right (N,) bool, over
    every point of ``pls`` with a non-ignored ground truth."""
    keys = sorted(pls)
    gt = np.concatenate([gts[k] for k in keys])
    lab = np.concatenate([pls[k].label for k in keys])
    conf = np.concatenate([pls[k].confidence for k in keys])
    keep = gt != IGNORE_ID
    return np.clip(conf[keep], 0, 1), lab[keep] == gt[keep]


def recalibrated_ece(
    val_pls: dict[tuple[str, int], PseudoLabels],
    val_gts: dict[tuple[str, int], np.ndarray],
    pls: dict[tuple[str, int], PseudoLabels],
    gts: dict[tuple[str, int], np.ndarray],
    bins: int = 15,
) -> float:
    """ECE of ``c`` on ``pls`` after the monotone map fitted on the validation frames'
    pseudo-labels ``val_pls`` (models.calibration.fit_confidence_map): what a map fitted
    on held-out labeled drives does to the confidences of drives it never saw."""
    cmap = fit_confidence_map(*confidence_and_correctness(val_pls, val_gts))
    conf, ok = confidence_and_correctness(pls, gts)
    return expected_calibration_error(cmap(conf), ok, bins)


def evaluate(pred: Predictor, data: Path, classmap: ClassMap) -> dict[str, Any]:
    """Official-style mIoU of one network over every frame of ``data``."""
    return evaluate_frames(pred, frames_of(data), classmap)


@dataclass(frozen=True)
class Job:
    """One training of the benchmark: trained in a worker process, cached as ``name.pt``."""

    name: str
    cfg: TrainConfig
    refs: list[FrameRef]
    key: str = ""
    init: Path | None = None  # warm start from this checkpoint's weights


def _train_job(job: Job, val: list[FrameRef], work: Path, threads: int) -> str:
    """Worker-process body: train ``job`` and save its checkpoint with the benchmark's
    cache fields, so the parent only loads it."""
    torch.set_num_threads(threads)
    cm = ClassMap.builtin()
    t0 = time.perf_counter()
    init = load_checkpoint(job.init) if job.init is not None else None
    ckpt = train(job.cfg, job.refs, cm, val=val, init=init)
    ckpt.metrics["bench_train_seconds"] = time.perf_counter() - t0
    ckpt.metrics["bench_frames"] = len(job.refs)
    ckpt.metrics["bench_key"] = job.key
    save_checkpoint(work / f"{job.name}.pt", ckpt)
    return job.name


def train_all(
    jobs: list[Job], val: list[FrameRef], work: Path, processes: int
) -> dict[str, Checkpoint]:
    """The checkpoint of every job: a valid cached one, else trained, ``processes`` at a
    time.

    Independent trainings run in parallel processes of one torch thread each: on the
    2-core machine two 1-thread processes finish about twice as fast as one process,
    while one 2-thread process gains little (small per-op work)."""
    done = {j.name: _cached(work / f"{j.name}.pt", j.cfg, len(j.refs), j.key) for j in jobs}
    todo = [j for j in jobs if done[j.name] is None]
    if processes <= 1 or len(todo) <= 1:
        for j in todo:
            _train_job(j, val, work, 1)
    else:
        from concurrent.futures import ProcessPoolExecutor
        from multiprocessing import get_context

        # longest first, so the pool does not end on one long job
        todo.sort(key=lambda j: -(j.cfg.network.past + j.cfg.network.future))
        with ProcessPoolExecutor(processes, mp_context=get_context("spawn")) as pool:
            body = functools.partial(_train_job, val=val, work=work, threads=1)
            for name in pool.map(body, todo):
                print(f"[bench] trained {name}", flush=True)
    out: dict[str, Checkpoint] = {}
    for j in jobs:
        ckpt = done[j.name]
        out[j.name] = ckpt if ckpt is not None else load_checkpoint(work / f"{j.name}.pt")
    return out


def trained_predictor(
    job: Job, ckpt: Checkpoint, work: Path, timer: Timer, views: int = 1
) -> Predictor:
    """Record ``job``'s training stage (timings from the run that produced ``ckpt``, also
    when it came from the cache) and load it for prediction (``views``: test-time
    augmentation, ``Predictor``)."""
    secs = ckpt.metrics["bench_train_seconds"]
    steps = len(ckpt.metrics["loss"]) * steps_per_epoch(job.cfg, job.refs)
    timer.add(
        f"train_{job.name}",
        secs,
        frames=len(job.refs),
        epochs=job.cfg.epochs,
        steps=steps,
        step_seconds=round(secs / max(steps, 1), 4),
        val_miou=round(ckpt.metrics["val_miou"], 4),
        final_loss=round(ckpt.metrics["loss"][-1], 4),
    )
    return Predictor(ckpt, device=job.cfg.device, path=work / f"{job.name}.pt", views=views)


def _cached(path: Path, cfg: TrainConfig, frames: int, key: str) -> Checkpoint | None:
    if not path.is_file():
        return None
    old = load_checkpoint(path)
    # validated, so checkpoints from before a new TrainConfig field (at its default) match
    same = TrainConfig.model_validate(old.train_config) == cfg and old.epoch == cfg.epochs
    same = same and old.metrics.get("bench_frames") == frames
    return old if same and old.metrics.get("bench_key", "") == key else None


def collect_pseudo(
    teachers: dict[str, list[Predictor]],
    ct_index: int,
    unlabeled: list[FrameRef],
    classmap: ClassMap,
    lam: float,
    timer: Timer | None,
    soft: dict[str, dict[tuple[str, int], np.ndarray]] | None = None,
) -> dict[str, dict[tuple[str, int], PseudoLabels]]:
    """Unthresholded pseudo-labels of every unlabeled frame for each method; with ``soft``
    (a dict), also each method's (P, K) float16 soft targets, stored there."""
    out: dict[str, dict[tuple[str, int], PseudoLabels]] = {m: {} for m in PL_METHODS}
    seqs: dict[Path, Sequence] = {}
    t_conc = 0.0
    t_other = 0.0
    points = 0
    for ref in unlabeled:
        seq = seqs.setdefault(ref.sequence, Sequence(ref.sequence))
        key = (seq.name, ref.index)
        t0 = time.perf_counter()
        conc = teachers["concordance"]
        w = seq.window(ref.index, max(t.past for t in conc), max(t.future for t in conc))
        probs = np.stack([t.predict_window(w) for t in conc])
        out["concordance"][key] = combine(probs, "concordance", lam, None)
        t_conc += time.perf_counter() - t0
        points += probs.shape[1]
        t0 = time.perf_counter()
        out["ct"][key] = combine(probs, "ct", lam, None, ct_teacher=ct_index)
        ens = teachers["ensemble"]
        w3 = seq.window(ref.index, ens[0].past, ens[0].future)
        ens_probs = np.stack([t.predict_window(w3) for t in ens])
        out["ensemble"][key] = combine(ens_probs, "ensemble", lam, None)
        t_other += time.perf_counter() - t0
        if soft is not None:
            sources: tuple[tuple[Method, np.ndarray], ...] = (
                ("concordance", probs),
                ("ct", probs),
                ("ensemble", ens_probs),
            )
            for m, p in sources:
                q = soft_targets(p, out[m][key], m, ct_teacher=ct_index)
                soft.setdefault(m, {})[key] = q.astype(np.float16)
    n = len(unlabeled)
    if timer is None:
        return out
    timer.add(
        "pseudo_label_concordance",
        t_conc,
        scans=n,
        scans_per_s=round(n / t_conc, 3),
        points_per_scan=round(points / max(n, 1)),
        teachers=len(teachers["concordance"]),
    )
    return out


def pl_quality(
    pls: dict[tuple[str, int], PseudoLabels],
    gts: dict[tuple[str, int], np.ndarray],
    theta: float | np.ndarray,
    classmap: ClassMap,
) -> dict[str, Any]:
    """Quality at ``theta`` (a float or a (K,) per-class array), the curve over the
    global THETAS and ``per_class`` (:func:`pl_class_stats` of the kept labels)."""
    keys = sorted(pls)
    pred = np.concatenate([pls[k].label for k in keys])
    conf = np.concatenate([pls[k].confidence for k in keys])
    gt = np.concatenate([gts[k] for k in keys])
    K = classmap.num_classes
    curve = precision_coverage(pred, conf, gt, THETAS, num_classes=K)
    # thresholded labels at theta, then everything non-ignored counts as kept
    kept = np.where(below_threshold(conf, pred, theta, K), 0, pred)
    at = precision_coverage(kept, conf, gt, np.array([0.0], np.float32), num_classes=K)
    th = np.asarray(theta)
    return {
        "theta": float(th) if th.ndim == 0 else [round(float(x), 4) for x in th],
        "miou": float(at["miou"][0]),
        "precision": float(at["precision"][0]),
        "coverage": float(at["coverage"][0]),
        "curve": {k: [float(x) for x in v] for k, v in curve.items()},
        "per_class": pl_class_stats(kept, gt, classmap),
    }


def pl_class_stats(
    kept: np.ndarray, gt: np.ndarray, classmap: ClassMap
) -> dict[str, dict[str, float | int | None]]:
    """Per evaluated class with ground-truth points: ``points`` (ground truth), ``kept``
    (share of them not ignored), ``recall`` (share pseudo-labeled as their class) and
    ``precision`` (share of the points pseudo-labeled as the class that are it).

    ``kept``, ``gt``: ``(P,)`` training ids, ``kept`` after thresholding (ignore = 0).
    Where a class's lead is lost: dropped by theta (low ``kept``) or mislabeled."""
    K = classmap.num_classes
    conf = confusion_matrix(kept, gt, K)  # rows = pseudo-label, columns = ground truth
    gt_n = conf.sum(axis=0)
    # points whose truth is ignored never count, as in the evaluator
    pred_n = conf[:, classmap.evaluated_ids].sum(axis=1)
    tp = np.diag(conf)
    names = classmap.class_names
    return {
        names[k]: {
            "points": int(gt_n[k]),
            "kept": round(float(1.0 - conf[0, k] / gt_n[k]), 4),
            "recall": round(float(tp[k] / gt_n[k]), 4),
            "precision": round(float(tp[k] / pred_n[k]), 4) if pred_n[k] else None,
        }
        for k in classmap.evaluated_ids
        if gt_n[k]
    }


def gt_labels(seq: Sequence, i: int) -> npt.NDArray[np.uint32]:
    """Raw labels of frame ``i``; every benchmark frame has them (synthetic ground truth)."""
    lab = seq.labels(i)
    if lab is None:
        raise RuntimeError(f"{seq.label_path(i)}: benchmark frame without labels")
    return lab


def ground_truth(refs: list[FrameRef], classmap: ClassMap) -> dict[tuple[str, int], np.ndarray]:
    """Training ids of every frame of ``refs`` keyed by (sequence name, index)."""
    seqs = {r.sequence: Sequence(r.sequence) for r in refs}
    return {
        (Path(r.sequence).name, r.index): classmap.to_train(gt_labels(seqs[r.sequence], r.index))
        for r in refs
    }


def choose_theta_per_class(
    pls: dict[tuple[str, int], PseudoLabels],
    gts: dict[tuple[str, int], np.ndarray],
    target_precision: float,
    fallback: float,
    min_points: int,
    num_classes: int,
) -> np.ndarray:
    """(K,) float32 theta: per class k, the lowest of THETAS at which the points labeled
    k with c >= theta reach ``target_precision`` on validation (else the most precise
    theta); ``fallback`` for the ignore class and classes predicted on fewer than
    ``min_points`` validation points (too few to estimate a precision)."""
    keys = sorted(pls)
    pred = np.concatenate([pls[k].label for k in keys])
    conf = np.concatenate([pls[k].confidence for k in keys])
    gt = np.concatenate([gts[k] for k in keys])
    acc = PrecisionCoverage(THETAS, num_classes)
    acc.add(pred, conf, gt)
    cm = acc.confusion()  # (J, K, K), rows = prediction; THETAS ascending
    kept = cm.sum(axis=2)  # (J, K)
    correct = np.diagonal(cm, axis1=1, axis2=2)  # (J, K)
    prec = np.where(kept > 0, correct / np.maximum(kept, 1), 0.0)
    ok = prec >= target_precision
    first_ok = np.where(ok.any(axis=0), ok.argmax(axis=0), prec.argmax(axis=0))
    theta: np.ndarray = THETAS[first_ok].astype(np.float32)
    theta[kept[0] < min_points] = fallback
    theta[IGNORE_ID] = fallback
    return theta


def choose_theta(curve: dict[str, list[float]], target_precision: float) -> float:
    """Lowest theta of ``curve`` whose precision reaches the target (else the most precise):
    the product's rule (``concord pseudo-label --target-precision``)."""
    return round(lowest_theta_at_precision(curve["theta"], curve["precision"], target_precision), 4)


def precision_at_coverage(curve: dict[str, list[float]], coverage: float) -> float:
    """Precision interpolated at ``coverage`` along a precision-coverage curve."""
    cov = np.asarray(curve["coverage"])
    prec = np.nan_to_num(np.asarray(curve["precision"]), nan=1.0)
    order = np.argsort(cov)
    return float(np.interp(coverage, cov[order], prec[order]))


def _raw(p: Predictor) -> Predictor:
    """``p`` without its calibration temperature (same network, shared weights)."""
    out = copy.copy(p)
    out.temperature = 1.0
    return out


def write_pl_folder(
    out: Path,
    pls: dict[tuple[str, int], PseudoLabels],
    theta: Theta,
    classmap: ClassMap,
    roots: dict[str, Path],
    soft: dict[tuple[str, int], np.ndarray] | None = None,
) -> list[FrameRef]:
    """The student's pseudo-labeled frames, written under ``out``: labels cut at ``theta``,
    and with ``soft`` each frame's soft targets."""
    refs = []
    for (name, i), pl in sorted(pls.items()):
        seq = Sequence(roots[name])
        fname = seq.frame_names[i]
        assert theta is not None
        thr = apply_threshold(pl, theta, num_classes=classmap.num_classes)
        q = None if soft is None else soft[(name, i)]
        write_pseudo_labels(out, name, fname, thr, classmap, q)
        p = PseudoLabelPaths.of(out, name, fname)
        refs.append(
            FrameRef(
                seq.root,
                i,
                labels=p.labels,
                confidence=p.confidence,
                soft=None if soft is None else p.soft,
            )
        )
    return refs


def plot(path: Path, quality: dict[str, dict[str, Any]], title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4.5))
    for name, q in quality.items():
        c = q["curve"]
        ax.plot(c["coverage"], c["precision"], marker=".", label=name)
        ax.scatter([q["coverage"]], [q["precision"]], marker="o", s=50)
    ax.set_xlabel("coverage (fraction of points kept)")
    ax.set_ylabel("precision of kept pseudo-labels")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    buf = io.BytesIO()  # written whole or not at all, like every result file
    fig.savefig(buf, format="png", dpi=110)
    atomic_write_bytes(path, buf.getvalue())
    plt.close(fig)


def speed_at_scale(checkpoints: list[Path], scale: Scale, work: Path) -> dict[str, Any]:
    """Three-teacher concordance at ~120k points per scan, in a fresh process (memory peak)."""
    cmd = [
        sys.executable,
        "-m",
        "bench.pl_speed",
        "--out",
        str(work / "speed.json"),
        "--points",
        str(scale.speed_points),
        *map(str, checkpoints),
    ]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, cwd=Path(__file__).resolve().parent.parent)
    res: dict[str, Any] = json.loads((work / "speed.json").read_text())
    res["wall_seconds_including_setup"] = round(time.perf_counter() - t0, 2)
    return res


@dataclass(frozen=True)
class Replicate:
    """One replicate's result document and its test confusions per model, (D, K, K)."""

    doc: dict[str, Any]
    test_conf: dict[str, np.ndarray]


def run_replicate(
    scale: Scale,
    work: Path,
    data: dict[str, Path],
    timer: Timer,
    processes: int = 2,
    measure_speed: bool = True,
) -> Replicate:
    """The protocol once, with the teachers' seeds offset by ``scale.teacher_seed_offset``
    and the single-scan models' seeds ``scale.single_scan_seeds``; trainings cached in
    ``work``. Validation makes every choice; the test drives are scored once at the end."""
    t_start = time.perf_counter()
    work.mkdir(parents=True, exist_ok=True)
    cm = ClassMap.builtin()
    K = cm.num_classes
    train_seqs = find_sequences(data["train"])
    split, split_info = protocol_split(train_seqs, scale, cm)
    val = validation_frames(data["val"], scale.val_frames)
    dkey = data_key(data)
    base = base_config(scale, K)

    def teacher(n: int, seed: int = 0) -> TrainConfig:
        c = with_window(base, n, n).model_copy(update={"seed": seed})
        return with_steps(c, split.labeled, scale.teacher_steps or scale.steps)

    single_base = single_scan_config(base, scale)

    def single_scan(refs: list[FrameRef], seed: int, **update: Any) -> TrainConfig:
        update = {"seed": seed, **update}
        return with_steps(single_base.model_copy(update=update), refs, scale.steps)

    seeds = scale.single_scan_seeds
    oracle_refs = [FrameRef(s.root, i) for s in train_seqs for i in range(len(s))]
    oracle_epochs = single_scan(oracle_refs, 0).epochs
    teacher_epochs = teacher(1).epochs
    # everything that does not depend on pseudo-labels trains first, in parallel
    first = [
        # the concordance's teachers are independent trainings (seeds 1, 2, 0: no shared
        # initialisation or data order, whose correlated errors would read as agreement);
        # T_{-3:3} seed 0 is also the first member of the same-range ensemble
        *(
            Job(f"teacher_{n}", teacher(n, n % 3 + scale.teacher_seed_offset), split.labeled, dkey)
            for n in (1, 2, 3)
        ),
        *(
            Job(
                f"teacher_3_seed{s}", teacher(3, s + scale.teacher_seed_offset), split.labeled, dkey
            )
            for s in (1, 2)
        ),
        *(
            Job(f"{name}{seed_suffix(s)}", single_scan(refs, s), refs, dkey)
            for s in seeds
            for name, refs in (("supervised_20", split.labeled), ("oracle", oracle_refs))
            if not (scale.warm_start and name == "oracle")  # warm: trained from S_20 below
        ),
    ]
    ckpts = train_all(first, val, work, processes)
    models: dict[str, Predictor] = {}
    trained = {
        j.name: trained_predictor(
            j,
            ckpts[j.name],
            work,
            timer,
            scale.teacher_views if j.name.startswith("teacher") else 1,
        )
        for j in first
    }
    models.update({f"teacher_{n}": trained[f"teacher_{n}"] for n in (1, 2, 3)})
    ens = [trained["teacher_3"], trained["teacher_3_seed1"], trained["teacher_3_seed2"]]
    conc = [models["teacher_1"], models["teacher_2"], models["teacher_3"]]
    val_mious = [t.checkpoint.metrics["val_miou"] for t in conc]
    ct_index = int(np.argmax(val_mious))

    teachers = {"concordance": conc, "ensemble": ens}
    # theta per method, chosen on the validation sequences (never on the frames it labels):
    # the lowest theta whose pseudo-label precision reaches scale.target_precision.
    # lambda of the concordance likewise on validation: the candidate giving the most
    # pseudo-labels at the target precision (ties keep the paper's 0.1).
    val_gt = ground_truth(val, cm)
    lam_cov: dict[float, float] = {}
    val_q: dict[str, dict[str, Any]] = {}
    for lam in scale.lams:
        val_pls = collect_pseudo(teachers, ct_index, val, cm, lam, None)
        q = pl_quality(val_pls["concordance"], val_gt, scale.theta, cm)
        th = choose_theta(q["curve"], scale.target_precision)
        lam_cov[lam] = pl_quality(val_pls["concordance"], val_gt, th, cm)["coverage"]
        if lam == scale.lam:
            val_q = {m: pl_quality(p, val_gt, scale.theta, cm) for m, p in val_pls.items()}
    best_lam = max(lam_cov, key=lambda k: (lam_cov[k], k == scale.lam))
    val_pls = collect_pseudo(teachers, ct_index, val, cm, best_lam, None)
    val_q["concordance"] = pl_quality(val_pls["concordance"], val_gt, scale.theta, cm)
    global_thetas = {m: choose_theta(q["curve"], scale.target_precision) for m, q in val_q.items()}
    thetas: dict[str, float | np.ndarray] = dict(global_thetas)
    if scale.per_class_theta:
        thetas = {
            m: choose_theta_per_class(
                p, val_gt, scale.target_precision, global_thetas[m], scale.theta_min_points, K
            )
            for m, p in val_pls.items()
        }
    soft: dict[str, dict[tuple[str, int], np.ndarray]] | None = (
        {} if scale.student_targets == "soft" else None
    )
    pls = collect_pseudo(teachers, ct_index, split.unlabeled, cm, best_lam, timer, soft)
    roots = {s.name: s.root for s in train_seqs}
    gts = ground_truth(split.unlabeled, cm)
    quality = {m: pl_quality(p, gts, thetas[m], cm) for m, p in pls.items()}
    # the same pseudo-labels at each method's single global theta, for comparison
    quality_global = {m: pl_quality(p, gts, global_thetas[m], cm) for m, p in pls.items()}
    if best_lam != scale.lam:  # also report the paper's lambda, same theta rule
        val_paper = collect_pseudo(teachers, ct_index, val, cm, scale.lam, None)["concordance"]
        th_paper = choose_theta(
            pl_quality(val_paper, val_gt, scale.theta, cm)["curve"], scale.target_precision
        )
        paper = collect_pseudo(teachers, ct_index, split.unlabeled, cm, scale.lam, None)
        q = pl_quality(paper["concordance"], gts, th_paper, cm)
        quality[f"concordance_lambda_{scale.lam}"] = q
    ece = {
        "calibrated_teachers": pseudo_label_ece(pls["concordance"], gts),
        "recalibrated": recalibrated_ece(val_pls["concordance"], val_gt, pls["concordance"], gts),
    }
    if scale.calibrate:  # ablation: the same rules on the raw (uncalibrated) probabilities
        raw = {"concordance": [_raw(t) for t in conc], "ensemble": [_raw(t) for t in ens]}
        val_raw = collect_pseudo(raw, ct_index, val, cm, best_lam, None)
        unl_raw = collect_pseudo(raw, ct_index, split.unlabeled, cm, best_lam, None)
        ece["raw_teachers"] = pseudo_label_ece(unl_raw["concordance"], gts)
        for m in ("concordance", "ct"):
            curve = pl_quality(val_raw[m], val_gt, scale.theta, cm)["curve"]
            th_raw = choose_theta(curve, scale.target_precision)
            quality[f"{m}_uncalibrated"] = pl_quality(unl_raw[m], gts, th_raw, cm)
    # equal-coverage comparison along the global-theta curves, at the coverage the
    # concordance reaches with its validation-chosen global theta
    cov = quality_global["concordance"]["coverage"]
    equal_cov = {m: precision_at_coverage(q["curve"], cov) for m, q in quality.items()}

    # S_20 and the oracle of every seed (pool_seeds orders the reported models)
    models.update({k: v for k, v in trained.items() if not k.startswith("teacher")})

    def warm_init(seed: int) -> Path | None:
        return work / f"supervised_20{seed_suffix(seed)}.pt" if scale.warm_start else None

    def warm_key(seed: int) -> str:
        name = f"supervised_20{seed_suffix(seed)}"
        return f",init={trained[name].version[:12]}" if scale.warm_start else ""

    student_jobs = []
    for method in PL_METHODS:
        # the students' cut: the method's theta, or every point ("all", "soft")
        cut = thetas[method] if scale.student_targets == "theta" else 0.0
        refs = split.labeled + write_pl_folder(
            work / f"PL-{method}",
            pls[method],
            cut,
            cm,
            roots,
            None if soft is None else soft[method],
        )
        th_key = np.asarray(cut).round(4).tolist()
        # the pseudo-labels depend on the teachers' weights too: retrained teachers must
        # never reuse a student trained on the previous teachers' labels
        source = teachers["ensemble" if method == "ensemble" else "concordance"]
        teacher_key = ",".join(t.version[:12] for t in source)
        student_key = f"data={dkey},theta={th_key},teachers={teacher_key}" + (
            f",lambda={best_lam}" if method == "concordance" else ""
        )
        if scale.teacher_views != 1:  # other views, other pseudo-labels
            student_key += f",views={scale.teacher_views}"
        if scale.student_targets != "theta":
            student_key += f",targets={scale.student_targets}"
        for s in seeds:
            scfg = single_scan(refs, s, labeled_fraction_per_batch=scale.student_labeled_fraction)
            name = f"student_{method}{seed_suffix(s)}"
            student_jobs.append(Job(name, scfg, refs, student_key + warm_key(s), warm_init(s)))
    student_epochs = student_jobs[0].cfg.epochs
    # warm start: S_20 and the oracle continue from S_20 too (reported under their names)
    reported_as: dict[str, str] = {}
    for s in seeds if scale.warm_start else ():
        for base_name, suffix, refs in (
            ("supervised_20", "_cont", split.labeled),
            ("oracle", "_warm", oracle_refs),
        ):
            name = f"{base_name}{suffix}{seed_suffix(s)}"
            reported_as[name] = f"{base_name}{seed_suffix(s)}"
            job = Job(name, single_scan(refs, s), refs, dkey + warm_key(s), warm_init(s))
            student_jobs.append(job)
    ckpts = train_all(student_jobs, val, work, processes)
    for j in student_jobs:
        models[reported_as.get(j.name, j.name)] = trained_predictor(j, ckpts[j.name], work, timer)

    ens_pred = ens  # E^{3,3,3} evaluated as the mean of its members' probabilities
    miou: dict[str, float] = {}
    class_iou: dict[str, dict[str, float]] = {}
    t0 = time.perf_counter()
    test_frames = frames_of(data["test"])
    test_scans = len(test_frames)
    test_points = sum(q.point_count(i) for q, i in test_frames)
    # the sealed test: every choice above was made on validation; scored here, once
    test_conf: dict[str, np.ndarray] = {}
    for name, pred in models.items():
        test_conf[name] = evaluate_drives(pred, data["test"], cm)
        res = confusion_result(test_conf[name].sum(axis=0), cm)
        miou[name], class_iou[name] = res["miou"], res["iou"]
    per_seed = pool_seeds(miou, seeds)
    if len(seeds) == 1:  # one single-scan seed per replicate: its models under plain names
        for b in SINGLE_SCAN:
            test_conf[b] = test_conf.pop(f"{b}{seed_suffix(seeds[0])}")
    pool_class_iou(class_iou, seeds)
    t1 = time.perf_counter()
    unlabeled = unlabeled_miou(models, split.unlabeled, seeds, cm)
    timer.add("evaluate_unlabeled", time.perf_counter() - t1, scans=len(split.unlabeled))
    ens_conf = []
    for seq in find_sequences(data["test"]):
        ev = SegmentationEvaluator(K, cm.ignore)
        for i in range(len(seq)):
            w = seq.window(i, 3, 3)
            probs = np.mean([t.predict_window(w) for t in ens_pred], axis=0)
            ev.add(probs.argmax(1), cm.to_train(gt_labels(seq, i)))
        ens_conf.append(ev.conf)
    test_conf["ensemble"] = np.stack(ens_conf)
    ens_res = confusion_result(test_conf["ensemble"].sum(axis=0), cm)
    miou["ensemble"], class_iou["ensemble"] = ens_res["miou"], ens_res["iou"]
    points = {
        "labeled": class_points(ground_truth(split.labeled, cm).values(), cm),
        "unlabeled": class_points(gts.values(), cm),  # D^u's labels, loaded above
        "test": class_points(
            (cm.to_train(gt_labels(q, i)) for q, i in frames_of(data["test"])), cm
        ),
    }
    timer.add(
        "evaluate_test",
        time.perf_counter() - t0,
        scans=test_scans,
        points_per_scan=round(test_points / max(test_scans, 1)),
    )

    s20, so, sc = miou["supervised_20"], miou["oracle"], miou["student_concordance"]
    gap = _gap_closure(sc, s20, so)
    gap_per_seed = [
        _gap_closure(*(per_seed[b][i] for b in ("student_concordance", "supervised_20", "oracle")))
        for i in range(len(seeds))
    ]
    wins = sum(
        c > e
        for c, e in zip(per_seed["student_concordance"], per_seed["student_ensemble"], strict=True)
    )
    speed: dict[str, Any] = {"scans_per_s": float("nan")}
    if measure_speed:
        speed = speed_at_scale(
            [work / "teacher_1.pt", work / "teacher_2.pt", work / "teacher_3.pt"], scale, work
        )
        timer.add(
            "pseudo_label_speed_120k",
            speed["seconds"],
            **{k: v for k, v in speed.items() if k != "seconds"},
        )

    t3_net = with_window(base, 3, 3).network
    net = build_network(t3_net)
    floors = {
        "concordance_beats_ct_at_equal_coverage": equal_cov["concordance"] > equal_cov["ct"],
        "concordance_beats_ensemble_at_equal_coverage": equal_cov["concordance"]
        > equal_cov["ensemble"],
        "student_concordance_beats_student_ensemble": miou["student_concordance"]
        > miou["student_ensemble"],
        "student_concordance_beats_supervised_20": sc > s20,
        "gap_closure_at_least_0.70": bool(gap >= 0.70),
        "pseudo_label_speed_at_least_0.5_scans_per_s": speed["scans_per_s"] >= 0.5,
    }
    doc: dict[str, Any] = {
        "scale": scale.name,
        "protocol": {
            "train_sequences": scale.train_sequences,
            "val_sequences": scale.val_sequences,
            "test_sequences": scale.test_sequences,
            "frames_per_sequence": scale.frames,
            "beams": scale.beams,
            "columns": scale.columns,
            "labeled_fraction": scale.labeled_fraction,
            "labeled_frames": len(split.labeled),
            "unlabeled_frames": len(split.unlabeled),
            "teacher_epochs": teacher_epochs,
            "student_epochs": student_epochs,
            "oracle_epochs": oracle_epochs,
            "lambda": best_lam,
            "lambda_rule": f"chosen on validation from {list(scale.lams)}: most pseudo-labels "
            f"at precision >= {scale.target_precision}",
            "lambda_validation_coverage": lam_cov,
            "theta": {m: np.asarray(t).round(4).tolist() for m, t in thetas.items()},
            "theta_global": global_thetas,
            "theta_rule": (
                f"per method and per class, lowest theta with validation precision >= "
                f"{scale.target_precision} for that class (global rule for classes with < "
                f"{scale.theta_min_points} predicted validation points)"
                if scale.per_class_theta
                else f"per method, lowest theta with validation precision >= "
                f"{scale.target_precision}"
            ),
            "steps": scale.steps,
            "eval_frames_per_sequence": scale.eval_frames,
            "val_frames": len(val),
            "calibrated_teachers": scale.calibrate,
            "class_weighting": scale.class_weighting,
            "temperatures": {
                k: round(v.temperature, 4) for k, v in trained.items() if k.startswith("teacher")
            },
            "student_labeled_fraction_per_batch": scale.student_labeled_fraction,
            "student_targets": scale.student_targets,
            "seed": scale.seed,
            "single_scan_seeds": list(seeds),
            "teacher_views": scale.teacher_views,
            "warm_start": (
                f"students, S_20 and the oracle continue from S_20 of their seed for "
                f"{scale.steps} more steps"
                if scale.warm_start
                else None
            ),
            "synth_overrides": scale.synth,
            "absent_classes": split.absent_classes,
            "split": split_info,
            "students": "S_{0:0} (single scan)",
            "single_scan_miou": f"mean over {len(seeds)} seeds (miou_per_seed)",
            "ct_teacher": f"teacher_{ct_index + 1}",
        },
        "miou": {k: round(v, 4) for k, v in miou.items()},
        "miou_per_seed": {b: [round(x, 4) for x in v] for b, v in per_seed.items()},
        "miou_unlabeled": unlabeled,
        # test IoU per class (single-scan models: mean over the seeds) and the ground-truth
        # points per class in D^l, D^u and test: where the oracle's lead lies
        "iou_per_class": {m: {k: round(v, 4) for k, v in c.items()} for m, c in class_iou.items()},
        "class_points": points,
        "pseudo_labels": {
            m: {**_pl_summary(q), "precision_at_concordance_coverage": round(equal_cov[m], 4)}
            for m, q in quality.items()
        },
        "pseudo_labels_global_theta": {m: _pl_summary(q) for m, q in quality_global.items()},
        # per ground-truth class on D^u: kept by theta, pseudo-labeled right, precision
        "pseudo_labels_per_class": {m: quality[m]["per_class"] for m in PL_METHODS},
        "pseudo_label_curves": {m: q["curve"] for m, q in quality.items()},
        "ece": {k: round(v, 4) for k, v in ece.items()},
        "final_loss": plain_names(
            {k: round(float(v.checkpoint.metrics["loss"][-1]), 4) for k, v in trained.items()}
            | {j.name: round(float(ckpts[j.name].metrics["loss"][-1]), 4) for j in student_jobs},
            seeds,
        ),
        "gap_closure": round(gap, 4),
        "gap_closure_per_seed": [round(g, 4) for g in gap_per_seed],
        "seeds_student_concordance_beats_student_ensemble": f"{wins}/{len(seeds)}",
        "throughput": timer.stages,
        "floors": floors,
        "network": {
            "parameters_T3": count_parameters(net),
            "config": t3_net.model_dump(),
            # the single-scan models' network when Scale.single_scan_backbone changes it
            **(
                {
                    "parameters_single_scan": count_parameters(build_network(single_base.network)),
                    "single_scan_config": single_base.network.model_dump(),
                }
                if scale.single_scan_backbone
                else {}
            ),
        },
        "machine": {
            "cpus": os.cpu_count(),
            "torch_threads": torch.get_num_threads(),
            "python": platform.python_version(),
            "torch": torch.__version__,
        },
        "total_seconds": round(time.perf_counter() - t_start, 1),
    }
    # diagnostic beside the floor (which stays the all-class gap closure above)
    doc["gap_closure_represented_classes"] = represented_summary(doc)
    doc["_quality"] = quality  # for the plot; dropped before writing
    return Replicate(doc, test_conf)


# Student-vs-student (and vs S_20) differences with intervals.
DIFFERENCES = (
    ("student_concordance", "student_ensemble"),
    ("student_concordance", "student_ct"),
    ("student_concordance", "supervised_20"),
    ("student_ct", "student_ensemble"),
    ("oracle", "supervised_20"),
)


def replicate_scale(scale: Scale, seed: int) -> Scale:
    """``scale`` for the replicate of ``seed``: teachers' seeds + 10 seed, single-scan
    models seed ``seed``."""
    return dataclasses.replace(scale, single_scan_seeds=(seed,), teacher_seed_offset=10 * seed)


def _mean_tree(values: list[Any]) -> Any:
    """Element-wise mean of equally shaped JSON trees of numbers (other leaves: the first)."""
    first = values[0]
    if isinstance(first, dict):  # a key some replicates lack: pooled over those with it
        return {k: _mean_tree([v[k] for v in values if k in v]) for k in first}
    numbers = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)
    return round(float(np.mean(values)), 4) if numbers else first


def pool_replicates(reps: list[Replicate], seeds: tuple[int, ...], cm: ClassMap) -> dict[str, Any]:
    """One result document from the replicates: means over them (the gap closure from the
    pooled means), per-replicate values, and 95 % bootstrap intervals over test drives and
    replicates (``ci``)."""
    docs = [r.doc for r in reps]
    doc = copy.deepcopy({k: v for k, v in docs[0].items() if not k.startswith("_")})
    models = list(docs[0]["miou"])
    doc["miou"] = {m: round(float(np.mean([d["miou"][m] for d in docs])), 4) for m in models}
    doc["miou_per_seed"] = {m: [d["miou"][m] for d in docs] for m in models}
    doc["iou_per_class"] = _mean_tree([d["iou_per_class"] for d in docs])
    unl = [
        {k: v for k, v in d["miou_unlabeled"].items() if not k.endswith("per_seed")} for d in docs
    ]
    doc["miou_unlabeled"] = _mean_tree(unl) | {
        "supervised_20_per_seed": [u["supervised_20"] for u in unl],
        "per_seed": unl,
    }
    for key in ("pseudo_labels", "pseudo_labels_global_theta", "pseudo_labels_per_class"):
        doc[key] = _mean_tree([d[key] for d in docs])
    doc["pseudo_labels_per_seed"] = [d["pseudo_labels"] for d in docs]
    doc["ece"] = _mean_tree([d["ece"] for d in docs]) | {"per_seed": [d["ece"] for d in docs]}
    doc["final_loss"] = {m: [d["final_loss"].get(m) for d in docs] for m in docs[0]["final_loss"]}
    conf = {m: np.stack([r.test_conf[m] for r in reps]) for m in reps[0].test_conf}
    doc["ci"] = bootstrap(
        conf,
        cm.ignore,
        differences=DIFFERENCES,
        gap=("student_concordance", "supervised_20", "oracle"),
    )
    m = doc["miou"]
    # from the unrounded pooled means (the same value as the interval's centre)
    doc["gap_closure"] = doc["ci"]["gap_closure"][0]
    doc["gap_closure_per_seed"] = [d["gap_closure"] for d in docs]
    wins = sum(d["miou"]["student_concordance"] > d["miou"]["student_ensemble"] for d in docs)
    doc["seeds_student_concordance_beats_student_ensemble"] = f"{wins}/{len(docs)}"
    p = doc["protocol"]
    p["seeds"] = list(seeds)
    p["single_scan_seeds"] = list(seeds)
    p["teacher_seeds"] = "per replicate r: T1 1 + 10 r, T2 2 + 10 r, T3 10 r; E^{3,3,3} adds 1, 2"
    p["single_scan_miou"] = f"mean over {len(seeds)} replicates (miou_per_seed)"
    p["theta"] = [d["protocol"]["theta"] for d in docs]
    p["lambda"] = [d["protocol"]["lambda"] for d in docs]
    p["temperatures"] = [d["protocol"]["temperatures"] for d in docs]
    p["sealed_test"] = (
        "theta, lambda, the CT teacher, the teachers' temperatures and every Scale setting "
        "are chosen on the validation drives; the test drives are scored once per run, "
        "after every training, and never feed a choice"
    )
    doc["throughput"] = {}
    for i, d in enumerate(docs):
        doc["throughput"] |= {
            (k if i == 0 else f"rep{seeds[i]}/{k}"): v for k, v in d["throughput"].items()
        }
    doc["total_seconds"] = round(sum(d["total_seconds"] for d in docs), 1)
    ci = doc["ci"]
    diff = ci["difference"]
    doc["floors"] = {
        **docs[0]["floors"],
        "concordance_beats_ct_at_equal_coverage": bool(
            doc["pseudo_labels"]["concordance"]["precision_at_concordance_coverage"]
            > doc["pseudo_labels"]["ct"]["precision_at_concordance_coverage"]
        ),
        "concordance_beats_ensemble_at_equal_coverage": bool(
            doc["pseudo_labels"]["concordance"]["precision_at_concordance_coverage"]
            > doc["pseudo_labels"]["ensemble"]["precision_at_concordance_coverage"]
        ),
        "student_concordance_beats_student_ensemble": bool(
            m["student_concordance"] > m["student_ensemble"]
        ),
        "student_concordance_beats_student_ensemble_lower_95": bool(
            diff["student_concordance - student_ensemble"][1] > 0
        ),
        "student_concordance_beats_supervised_20": bool(
            m["student_concordance"] > m["supervised_20"]
        ),
        "gap_closure_at_least_0.70": bool(doc["gap_closure"] >= 0.70),
        "gap_closure_lower_95_at_least_0.70": bool(ci["gap_closure"][1] >= 0.70),
        "ece_calibrated_at_most_0.05": bool(doc["ece"]["calibrated_teachers"] <= 0.05),
        "ece_recalibrated_at_most_0.05": bool(doc["ece"].get("recalibrated", 1.0) <= 0.05),
    }
    doc["gap_closure_represented_classes"] = represented_summary(doc)
    return doc


def run(
    scale: Scale,
    work: Path,
    threads: int = 2,
    processes: int = 2,
    log: Callable[[str], None] = print,
    results: Path = RESULTS,
) -> dict[str, Any]:
    """Run the protocol at ``scale``, once per replicate seed (``scale.seeds``), and pool;
    returns the result document (also written to ``results/``).

    ``processes`` independent trainings run at a time (one torch thread each); replicate
    ``r``'s trainings are cached in ``work/rep{r}``, the data in ``work/data``."""
    torch.set_num_threads(threads)
    t_start = time.perf_counter()
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    data = ensure_data(work / "data", scale)
    synth_s = time.perf_counter() - t0
    reps = []
    for i, seed in enumerate(scale.seeds):
        timer = Timer()
        if i == 0:
            timer.add("synth", synth_s)
        rep = run_replicate(
            replicate_scale(scale, seed), work / f"rep{seed}", data, timer, processes, i == 0
        )
        reps.append(rep)
    cm = ClassMap.builtin()
    doc = pool_replicates(reps, scale.seeds, cm)
    doc["total_seconds"] = round(time.perf_counter() - t_start, 1)
    doc["machine"]["torch_threads"] = threads
    results.mkdir(parents=True, exist_ok=True)
    atomic_write_text(results / f"{scale.name}.json", json.dumps(doc, indent=2) + "\n")
    plot(
        results / f"{scale.name}.png",
        reps[0].doc["_quality"],
        f"Pseudo-labels on unlabeled frames ({scale.name}, replicate {scale.seeds[0]})",
    )
    atomic_write_text(results / f"{scale.name}.md", markdown(doc))
    return doc


def _gap_closure(student: float, s20: float, oracle: float) -> float:
    """(student - S_20) / (oracle - S_20); NaN when the oracle does not differ from S_20."""
    return (student - s20) / (oracle - s20) if oracle != s20 else float("nan")


def _pl_summary(q: dict[str, Any]) -> dict[str, Any]:
    return {
        k: q[k] if k == "theta" else round(q[k], 4)
        for k in ("miou", "coverage", "precision", "theta")
    }


def _details(stage: dict[str, Any]) -> str:
    return ", ".join(f"{a}={b}" for a, b in stage.items() if a != "seconds")


def _theta_text(theta: float | list[float]) -> str:
    if isinstance(theta, list):
        return f"per class {min(theta[1:])}-{max(theta[1:])}"
    return str(theta)


def _interval(ci: list[float] | None) -> str:
    """``[lo, hi]`` of a ``[value, lo, hi]`` interval ('' without one)."""
    return f"[{ci[1]:.4f}, {ci[2]:.4f}]" if ci else ""


def _ci_text(doc: dict[str, Any], model: str) -> str:
    return _interval(doc.get("ci", {}).get("miou", {}).get(model))


def _loss_text(doc: dict[str, Any], model: str) -> str:
    """Final training losses of ``model`` (per seed; the ensemble: its members')."""
    losses = doc.get("final_loss", {})
    names = ["teacher_3", "teacher_3_seed1", "teacher_3_seed2"] if model == "ensemble" else [model]
    found = [
        v
        for name in names
        for k, vals in losses.items()
        if k == name
        for v in (vals if isinstance(vals, list) else [vals])
        if v is not None
    ]
    return " / ".join(f"{v:.3f}" for v in found)


def _difference_text(doc: dict[str, Any]) -> list[str]:
    diff = doc.get("ci", {}).get("difference")
    if not diff:
        return []
    ci = doc["ci"]
    return [
        f"Differences (paired bootstrap, {ci['draws']} draws over {ci['drives']} test drives "
        f"and {ci['seeds']} seeds):",
        "",
        "| difference | mIoU | 95 % interval |",
        "|---|---|---|",
        *[f"| {k} | {v[0]:+.4f} | {_interval(v)} |" for k, v in diff.items()],
        "",
    ]


def _ece_text(doc: dict[str, Any]) -> list[str]:
    ece = doc.get("ece")
    if not ece:
        return []
    raw, remapped = ece.get("raw_teachers"), ece.get("recalibrated")
    return [
        f"ECE (15 bins) of the concordance confidence c against pseudo-label correctness on "
        f"D^u: {ece['calibrated_teachers']:.4f} with temperature-scaled teachers"
        + (f", {raw:.4f} with the raw teachers" if raw is not None else "")
        + (
            f"; {remapped:.4f} after the monotone map of c fitted on the validation drives "
            "(isotonic regression, models.calibration.fit_confidence_map)"
            if remapped is not None
            else ""
        )
        + ".",
        "",
    ]


def _split_text(doc: dict[str, Any]) -> list[str]:
    split = doc["protocol"].get("split")
    if not split or "labeled_drives" not in split:
        return []
    return [
        f"Labeled split: {split['rule']}; labeled drives {', '.join(split['labeled_drives'])}"
        f" (draw {split['attempt']}).",
        "",
    ]


def _seeds_text(values: list[float] | None) -> str:
    return " / ".join(f"{x:.4f}" for x in values) if values else ""


def _mixing_text(fraction: float | None) -> str:
    if fraction is None:
        return "drawn uniformly from D^l and D^p (as the oracle draws its frames)"
    return f"{fraction} from D^l"


def _targets_text(recipe: str) -> str:
    return {
        "theta": "hard labels where c reaches theta",
        "all": "hard labels on every D^u point, weighted by c",
        "soft": "soft (the distribution each label comes from) on every D^u point, weighted by c",
    }[recipe]


def _unlabeled_text(doc: dict[str, Any]) -> list[str]:
    u = doc.get("miou_unlabeled")
    if not u:
        return []
    return [
        f"On the unlabeled training frames D^u (what the pseudo-labels can teach): teachers "
        f"{u['teacher_1']:.4f} / {u['teacher_2']:.4f} / {u['teacher_3']:.4f}, S_20 "
        f"{u['supervised_20']:.4f} ({_seeds_text(u['supervised_20_per_seed'])}).",
        "",
    ]


def _represented_text(doc: dict[str, Any]) -> list[str]:
    rep = doc.get("gap_closure_represented_classes")
    if not rep:
        return []
    g = rep["gap_closure"]
    return [
        f"Diagnostic, not the floor: over the {len(rep['classes'])} classes D^l holds in "
        f"proportion ({rep['rule']}; left out: {', '.join(rep['left_out']) or 'none'}) the gap "
        f"closure is {g['student_concordance']:.3f} for the concordance student, "
        f"{g['student_ct']:.3f} CT, {g['student_ensemble']:.3f} ensemble.",
        "",
    ]


CLASS_COLUMNS = (
    ("supervised_20", "S_20"),
    ("teacher_1", "T1"),
    ("teacher_2", "T2"),
    ("teacher_3", "T3"),
    ("ensemble", "E333"),
    ("student_concordance", "st. conc"),
    ("student_ct", "st. CT"),
    ("student_ensemble", "st. ens"),
    ("oracle", "oracle"),
)


def _class_table(doc: dict[str, Any]) -> list[str]:
    """Per-class test IoU with the class's points in D^l / D^u / test, and each class's
    share of the oracle's and the concordance student's mIoU lead over S_20."""
    iou, pts = doc.get("iou_per_class"), doc.get("class_points")
    if not iou or not pts:
        return []
    cols = [(m, h) for m, h in CLASS_COLUMNS if m in iou]
    n = len(pts["test"])
    seen = [k for k in pts["test"] if pts["labeled"][k] + pts["unlabeled"][k] + pts["test"][k]]
    never = [k for k in pts["test"] if k not in seen]

    def lead(model: str, k: str) -> str:
        return f"{(iou[model][k] - iou['supervised_20'][k]) / n:+.4f}"

    lines = [
        "Test IoU per class (single-scan models: mean over the seeds); points = ground-truth "
        "points in D^l / D^u / test; the last two columns are each class's share of the "
        "mIoU lead over S_20 (IoU difference / number of classes).",
        "",
        "| class | points D^l / D^u / test | "
        + " | ".join(h for _, h in cols)
        + " | oracle lead | st. conc lead |",
        "|---|---|" + "---|" * len(cols) + "---|---|",
    ]
    for k in seen:
        lines.append(
            f"| {k} | {pts['labeled'][k]} / {pts['unlabeled'][k]} / {pts['test'][k]} | "
            + " | ".join(f"{iou[m][k]:.3f}" for m, _ in cols)
            + f" | {lead('oracle', k)} | {lead('student_concordance', k)} |"
        )
    if never:
        lines += [
            "",
            f"Classes the world never produces (IoU 0 for every model): {', '.join(never)}.",
        ]
    return [*lines, ""]


def _single_scan_network_text(network: dict[str, Any]) -> str:
    """``; backbone ... (N parameters; teachers M)`` when the single-scan models differ."""
    if "single_scan_config" not in network:
        return ""
    b = network["single_scan_config"]["backbone"]
    return (
        f"; their backbone point {b['point_channels']} / U-Net {tuple(b['channels'])} / head "
        f"{b['head_channels']} ({network['parameters_single_scan']:,} parameters; teachers "
        f"{network['parameters_T3']:,})"
    )


def _pl_class_table(doc: dict[str, Any]) -> list[str]:
    """Per ground-truth class of D^u: what each method's pseudo-labels keep and get right."""
    per = doc.get("pseudo_labels_per_class")
    if not per:
        return []
    methods = [m for m in PL_METHODS if m in per]

    def cell(st: dict[str, Any] | None) -> str:
        if st is None:
            return ""
        prec = "-" if st["precision"] is None else f"{st['precision']:.3f}"
        return f"{st['kept']:.3f} / {st['recall']:.3f} / {prec}"

    classes = list(per[methods[0]])
    return [
        "Pseudo-labels per ground-truth class of D^u (at each method's theta): kept "
        "(share not ignored) / recall (share labeled as their class) / precision (share of "
        "the points labeled as the class that are it).",
        "",
        "| class | points D^u | " + " | ".join(methods) + " |",
        "|---|---|" + "---|" * len(methods),
        *[
            f"| {k} | {per[methods[0]][k]['points']} | "
            + " | ".join(cell(per[m].get(k)) for m in methods)
            + " |"
            for k in classes
        ],
        "",
    ]


def markdown(doc: dict[str, Any]) -> str:
    """The result table in Markdown."""
    p = doc["protocol"]
    lines = [
        f"# {doc['scale']}",
        "",
        f"Synthetic data: {p['train_sequences']} train / {p['val_sequences']} val / "
        f"{p['test_sequences']} test sequences, {p['frames_per_sequence']} frames per training "
        f"sequence, {p.get('eval_frames_per_sequence', p['frames_per_sequence'])} per "
        "validation / test sequence, "
        f"{p['beams']} beams x {p['columns']} columns; {p['labeled_frames']} labeled / "
        f"{p['unlabeled_frames']} unlabeled training frames; "
        f"lambda {p['lambda']}; theta {p['theta_rule']}, global theta "
        f"{p.get('theta_global', p['theta'])}; {p.get('steps', '?')} steps per "
        f"model, student batches {_mixing_text(p.get('student_labeled_fraction_per_batch'))}"
        f", student targets {_targets_text(p.get('student_targets', 'theta'))}"
        f"; teachers calibrated: {p.get('calibrated_teachers')} "
        f"(temperatures {p.get('temperatures')}). "
        f"Wall time of this invocation {doc['total_seconds']} s; sum of stage times "
        f"{sum(v['seconds'] for v in doc['throughput'].values()):.1f} s (a re-run reuses "
        "finished trainings with their original timings).",
        "",
        f"Single-scan models: {p.get('single_scan_miou', 'one seed')}"
        + _single_scan_network_text(doc.get("network", {}))
        + ".",
        "",
        "| model | test mIoU | 95 % interval | per seed | final loss |",
        "|---|---|---|---|---|",
        *[
            f"| {k} | {v:.4f} | {_ci_text(doc, k)} | "
            f"{_seeds_text(doc.get('miou_per_seed', {}).get(k))} | {_loss_text(doc, k)} |"
            for k, v in doc["miou"].items()
        ],
        "",
        f"Gap closure (S_concord - S_20) / (S_oracle - S_20) from the pooled means: "
        f"**{doc['gap_closure']:.3f}** {_interval(doc.get('ci', {}).get('gap_closure'))}"
        f" (per seed: {_seeds_text(doc.get('gap_closure_per_seed'))}); concordance student "
        f"ahead of the ensemble student in "
        f"{doc.get('seeds_student_concordance_beats_student_ensemble', '?')} seeds",
        "",
        *_difference_text(doc),
        *_ece_text(doc),
        *_split_text(doc),
        *_unlabeled_text(doc),
        *_represented_text(doc),
        *_class_table(doc),
        "| pseudo-labels | mIoU | precision | coverage | theta | precision @ conc. coverage |",
        "|---|---|---|---|---|---|",
        *[
            f"| {m} | {q['miou']:.4f} | {q['precision']:.4f} | {q['coverage']:.4f} | "
            f"{_theta_text(q['theta'])} | "
            f"{q['precision_at_concordance_coverage']:.4f} |"
            for m, q in doc["pseudo_labels"].items()
        ],
        "",
        *_pl_class_table(doc),
        "At each method's single global theta (same pseudo-labels):",
        "",
        "| pseudo-labels | mIoU | precision | coverage | theta |",
        "|---|---|---|---|---|",
        *[
            f"| {m} | {q['miou']:.4f} | {q['precision']:.4f} | {q['coverage']:.4f} | {q['theta']} |"
            for m, q in doc.get("pseudo_labels_global_theta", {}).items()
        ],
        "",
        "| stage | seconds | details |",
        "|---|---|---|",
        *[f"| {k} | {v['seconds']} | {_details(v)} |" for k, v in doc["throughput"].items()],
        "",
        "| floor | met |",
        "|---|---|",
        *[f"| {k} | {'yes' if v else 'NO'} |" for k, v in doc["floors"].items()],
        "",
    ]
    return "\n".join(lines)
