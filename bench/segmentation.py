"""The paper's protocol on synthetic data (issue 3, section 6).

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

import json
import os
import platform
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from models.atomic import atomic_write_text
from models.checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from models.classmap import ClassMap
from models.concordance import IGNORE_ID, PseudoLabels, Theta, apply_threshold, below_threshold
from models.dataset import FrameRef
from models.inference import Predictor, PseudoLabelPaths, combine, write_pseudo_labels
from models.metrics import PrecisionCoverage, SegmentationEvaluator, precision_coverage
from models.networks.config import BackboneConfig, EncoderConfig, NetworkConfig
from models.networks.registry import build_network, count_parameters
from models.sequence import Sequence, find_sequences
from models.splits import make_split
from models.synth.config import SynthConfig
from models.synth.generate import generate_dataset
from models.training import TrainConfig, steps_per_epoch, train

RESULTS = Path(__file__).resolve().parent / "results"
THETAS = np.round(np.linspace(0.30, 0.99, 24), 4).astype(np.float32)


@dataclass(frozen=True)
class Scale:
    """Size of one benchmark run (quick ~5 min, full ~1 h on 2 cores)."""

    name: str
    train_sequences: int
    val_sequences: int
    test_sequences: int
    frames: int
    beams: int
    columns: int
    teacher_epochs: int
    batch_size: int = 2
    labeled_fraction: float = 0.2
    theta: float = 0.9
    lam: float = 0.1
    lams: tuple[float, ...] = (0.1, 0.05, 0.0)
    seed: int = 7
    speed_points: int = 120_000
    val_frames: int = 10
    # Adam lr: the package default is 1e-3 (paper); at these short budgets (tens to a few
    # hundred steps) 5e-3 reached a lower loss in the same steps (docs/ENGINE.md).
    lr: float = 5e-3
    target_precision: float = 0.9
    # Optimisation steps of every single-scan model (S_20, the three students, the oracle);
    # the full run gives the teachers the same budget (teacher_epochs x 9 steps), since
    # under-trained teachers held the students back; epochs derived per model.
    single_scan_steps: int = 1080
    # Share of every student batch drawn from D^l (TrainConfig.labeled_fraction_per_batch):
    # human labels of rare classes are not diluted 5x by the pseudo-labeled frames.
    student_labeled_fraction: float | None = 0.5
    # theta per class (lowest theta with validation precision >= target_precision for
    # that class; classes with fewer than theta_min_points predicted validation points
    # fall back to the method's global theta), for every method alike.
    per_class_theta: bool = False
    theta_min_points: int = 200
    synth: dict[str, Any] = field(default_factory=dict)


QUICK = Scale(
    "segmentation-quick",
    2,
    1,
    1,
    20,
    16,
    256,
    teacher_epochs=10,
    val_frames=6,
    single_scan_steps=40,
    theta_min_points=50,
)
FULL = Scale("segmentation", 3, 1, 2, 30, 16, 256, teacher_epochs=120, val_frames=10)


def network(num_classes: int, past: int, future: int) -> NetworkConfig:
    """The benchmark's network (the package defaults)."""
    return NetworkConfig(
        num_classes=num_classes,
        past=past,
        future=future,
        encoder=EncoderConfig(),
        backbone=BackboneConfig(),
    )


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
        d = root / part
        if not (d / "synth.json").is_file():
            generate_dataset(d, n, scale.frames, scale.seed * 100 + i, cfg)
        out[part] = d
    return out


def refs_all(data: Path) -> list[FrameRef]:
    return [FrameRef(s.root, i) for s in find_sequences(data) for i in range(len(s))]


def evaluate(pred: Predictor, data: Path, classmap: ClassMap) -> dict[str, Any]:
    """Official-style mIoU of one network over every frame of ``data``."""
    ev = SegmentationEvaluator(classmap.num_classes, classmap.ignore)
    for seq in find_sequences(data):
        for i in range(len(seq)):
            gt = classmap.to_train(seq.labels(i))
            ev.add(pred.predict_probs(seq, i).argmax(1), gt)
    return ev.result(classmap)


def run_training(
    name: str,
    cfg: TrainConfig,
    refs: list[FrameRef],
    val: list[FrameRef],
    classmap: ClassMap,
    work: Path,
    timer: Timer,
    key: str = "",
) -> Predictor:
    path = work / f"{name}.pt"
    cached = _cached(path, cfg, len(refs), key)
    t0 = time.perf_counter()
    ckpt: Checkpoint = cached or train(cfg, refs, classmap, val=val)
    # A re-run after a crash in a later stage reuses finished trainings (and their timings).
    secs = ckpt.metrics.get("bench_train_seconds", time.perf_counter() - t0)
    ckpt.metrics["bench_train_seconds"] = secs
    ckpt.metrics["bench_frames"] = len(refs)
    ckpt.metrics["bench_key"] = key
    steps = len(ckpt.metrics["loss"]) * steps_per_epoch(cfg, refs)
    if cached is None:
        save_checkpoint(path, ckpt)
    timer.add(
        f"train_{name}",
        secs,
        frames=len(refs),
        epochs=cfg.epochs,
        steps=steps,
        step_seconds=round(secs / max(steps, 1), 4),
        val_miou=round(ckpt.metrics["val_miou"], 4),
        final_loss=round(ckpt.metrics["loss"][-1], 4),
    )
    return Predictor(ckpt, device=cfg.device, path=path)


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
) -> dict[str, dict[tuple[str, int], PseudoLabels]]:
    """Unthresholded pseudo-labels of every unlabeled frame for each method."""
    out: dict[str, dict[tuple[str, int], PseudoLabels]] = {
        m: {} for m in ("concordance", "ct", "ensemble")
    }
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
        out["ensemble"][key] = combine(
            np.stack([t.predict_window(w3) for t in ens]), "ensemble", lam, None
        )
        t_other += time.perf_counter() - t0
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
    """Quality at ``theta`` (a float or a (K,) per-class array) and the curve over the
    global THETAS; ``per_class`` holds predicted / correct point counts per class."""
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
    }


def ground_truth(refs: list[FrameRef], classmap: ClassMap) -> dict[tuple[str, int], np.ndarray]:
    """Training ids of every frame of ``refs`` keyed by (sequence name, index)."""
    return {
        (Path(r.sequence).name, r.index): classmap.to_train(Sequence(r.sequence).labels(r.index))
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
    theta = THETAS[first_ok].astype(np.float32)
    theta[kept[0] < min_points] = fallback
    theta[IGNORE_ID] = fallback
    return theta


def choose_theta(curve: dict[str, list[float]], target_precision: float) -> float:
    """Lowest theta of ``curve`` whose precision reaches the target (else the most precise)."""
    th = np.asarray(curve["theta"])
    prec = np.nan_to_num(np.asarray(curve["precision"]), nan=0.0)
    ok = np.flatnonzero(prec >= target_precision)
    return round(float(th[ok[0]] if len(ok) else th[int(np.argmax(prec))]), 4)


def precision_at_coverage(curve: dict[str, list[float]], coverage: float) -> float:
    """Precision interpolated at ``coverage`` along a precision-coverage curve."""
    cov = np.asarray(curve["coverage"])
    prec = np.nan_to_num(np.asarray(curve["precision"]), nan=1.0)
    order = np.argsort(cov)
    return float(np.interp(coverage, cov[order], prec[order]))


def write_pl_folder(
    out: Path,
    pls: dict[tuple[str, int], PseudoLabels],
    theta: Theta,
    classmap: ClassMap,
    roots: dict[str, Path],
) -> list[FrameRef]:
    refs = []
    for (name, i), pl in sorted(pls.items()):
        seq = Sequence(roots[name])
        fname = seq.frame_names[i]
        assert theta is not None
        thr = apply_threshold(pl, theta, num_classes=classmap.num_classes)
        write_pseudo_labels(out, name, fname, thr, classmap)
        p = PseudoLabelPaths.of(out, name, fname)
        refs.append(FrameRef(seq.root, i, labels=p.labels, confidence=p.confidence))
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
    fig.savefig(path, dpi=110)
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


def run(
    scale: Scale, work: Path, threads: int = 2, log: Callable[[str], None] = print
) -> dict[str, Any]:
    """Run the protocol at ``scale``; returns the result document (also written to results/)."""
    torch.set_num_threads(threads)
    t_start = time.perf_counter()
    timer = Timer()
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    data = ensure_data(work / "data", scale)
    timer.add("synth", time.perf_counter() - t0)
    cm = ClassMap.builtin()
    K = cm.num_classes
    train_seqs = find_sequences(data["train"])
    split = make_split(train_seqs, scale.labeled_fraction, classmap=cm)
    val = refs_all(data["val"])[: scale.val_frames]
    base = TrainConfig(
        network=network(K, 0, 0),
        epochs=scale.teacher_epochs,
        batch_size=scale.batch_size,
        seed=0,
        device="cpu",
        lr=scale.lr,
    )

    def cfg(past: int, future: int, epochs: int, seed: int = 0) -> TrainConfig:
        return base.model_copy(
            update={"network": network(K, past, future), "epochs": epochs, "seed": seed}
        )

    models: dict[str, Predictor] = {}
    for n in (1, 2, 3):
        models[f"teacher_{n}"] = run_training(
            f"teacher_{n}", cfg(n, n, scale.teacher_epochs), split.labeled, val, cm, work, timer
        )
    ens = [models["teacher_3"]]
    for s in (1, 2):
        ens.append(
            run_training(
                f"teacher_3_seed{s}",
                cfg(3, 3, scale.teacher_epochs, seed=s),
                split.labeled,
                val,
                cm,
                work,
                timer,
            )
        )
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
    pls = collect_pseudo(teachers, ct_index, split.unlabeled, cm, best_lam, timer)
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
    # equal-coverage comparison along the global-theta curves, at the coverage the
    # concordance reaches with its validation-chosen global theta
    cov = quality_global["concordance"]["coverage"]
    equal_cov = {m: precision_at_coverage(q["curve"], cov) for m, q in quality.items()}

    # Every single-scan model (S_20, the three students, the oracle) gets the same number of
    # optimisation steps: at these CPU budgets the networks are step-limited, so unequal
    # steps would measure the budget, not the labels.
    def single_scan(refs: list[FrameRef], **update: Any) -> TrainConfig:
        c = cfg(0, 0, 1).model_copy(update=update)
        epochs = max(1, round(scale.single_scan_steps / steps_per_epoch(c, refs)))
        return c.model_copy(update={"epochs": epochs})

    s20_cfg = single_scan(split.labeled)
    models["supervised_20"] = run_training(
        "supervised_20", s20_cfg, split.labeled, val, cm, work, timer
    )
    student_epochs = 0
    for method in ("concordance", "ct", "ensemble"):
        refs = split.labeled + write_pl_folder(
            work / f"PL-{method}", pls[method], thetas[method], cm, roots
        )
        scfg = single_scan(refs, labeled_fraction_per_batch=scale.student_labeled_fraction)
        student_epochs = scfg.epochs
        th_key = np.asarray(thetas[method]).round(4).tolist()
        # the pseudo-labels depend on the teachers' weights too: retrained teachers must
        # never reuse a student trained on the previous teachers' labels
        source = teachers["ensemble" if method == "ensemble" else "concordance"]
        teacher_key = ",".join(t.version[:12] for t in source)
        models[f"student_{method}"] = run_training(
            f"student_{method}",
            scfg,
            refs,
            val,
            cm,
            work,
            timer,
            key=f"theta={th_key},teachers={teacher_key}"
            + (f",lambda={best_lam}" if method == "concordance" else ""),
        )
    oracle_refs = [FrameRef(s.root, i) for s in train_seqs for i in range(len(s))]
    oracle_cfg = single_scan(oracle_refs)
    oracle_epochs = oracle_cfg.epochs
    models["oracle"] = run_training("oracle", oracle_cfg, oracle_refs, val, cm, work, timer)

    ens_pred = ens  # E^{3,3,3} evaluated as the mean of its members' probabilities
    miou: dict[str, float] = {}
    t0 = time.perf_counter()
    test_points = test_scans = 0
    for name, pred in models.items():
        res = evaluate(pred, data["test"], cm)
        miou[name] = res["miou"]
        test_points, test_scans = res["points"], res["scans"]
    ev = SegmentationEvaluator(K, cm.ignore)
    for seq in find_sequences(data["test"]):
        for i in range(len(seq)):
            w = seq.window(i, 3, 3)
            probs = np.mean([t.predict_window(w) for t in ens_pred], axis=0)
            ev.add(probs.argmax(1), cm.to_train(seq.labels(i)))
    miou["ensemble"] = ev.result(cm)["miou"]
    timer.add(
        "evaluate_test",
        time.perf_counter() - t0,
        scans=test_scans,
        points_per_scan=round(test_points / max(test_scans, 1)),
    )

    s20, so, sc = miou["supervised_20"], miou["oracle"], miou["student_concordance"]
    gap = (sc - s20) / (so - s20) if so != s20 else float("nan")
    speed = speed_at_scale(
        [work / "teacher_1.pt", work / "teacher_2.pt", work / "teacher_3.pt"], scale, work
    )
    timer.add(
        "pseudo_label_speed_120k",
        speed["seconds"],
        **{k: v for k, v in speed.items() if k != "seconds"},
    )

    net = build_network(network(K, 3, 3))
    floors = {
        "concordance_beats_ct_at_equal_coverage": equal_cov["concordance"] > equal_cov["ct"],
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
            "teacher_epochs": scale.teacher_epochs,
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
            "single_scan_steps": scale.single_scan_steps,
            "student_labeled_fraction_per_batch": scale.student_labeled_fraction,
            "seed": scale.seed,
            "synth_overrides": scale.synth,
            "absent_classes": split.absent_classes,
            "students": "S_{0:0} (single scan)",
            "ct_teacher": f"teacher_{ct_index + 1}",
        },
        "miou": {k: round(v, 4) for k, v in miou.items()},
        "pseudo_labels": {
            m: {**_pl_summary(q), "precision_at_concordance_coverage": round(equal_cov[m], 4)}
            for m, q in quality.items()
        },
        "pseudo_labels_global_theta": {m: _pl_summary(q) for m, q in quality_global.items()},
        "pseudo_label_curves": {m: q["curve"] for m, q in quality.items()},
        "gap_closure": round(gap, 4),
        "throughput": timer.stages,
        "floors": floors,
        "network": {
            "parameters_T3": count_parameters(net),
            "config": network(K, 3, 3).model_dump(),
        },
        "machine": {
            "cpus": os.cpu_count(),
            "torch_threads": threads,
            "python": platform.python_version(),
            "torch": torch.__version__,
        },
        "total_seconds": round(time.perf_counter() - t_start, 1),
    }
    RESULTS.mkdir(parents=True, exist_ok=True)
    atomic_write_text(RESULTS / f"{scale.name}.json", json.dumps(doc, indent=2) + "\n")
    plot(
        RESULTS / f"{scale.name}.png", quality, f"Pseudo-labels on unlabeled frames ({scale.name})"
    )
    atomic_write_text(RESULTS / f"{scale.name}.md", markdown(doc))
    return doc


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


def markdown(doc: dict[str, Any]) -> str:
    """The result table in Markdown."""
    p = doc["protocol"]
    lines = [
        f"# {doc['scale']}",
        "",
        f"Synthetic data: {p['train_sequences']} train / {p['val_sequences']} val / "
        f"{p['test_sequences']} test sequences x {p['frames_per_sequence']} frames, "
        f"{p['beams']} beams x {p['columns']} columns; {p['labeled_frames']} labeled / "
        f"{p['unlabeled_frames']} unlabeled training frames; "
        f"lambda {p['lambda']}; theta {p['theta_rule']}, global theta "
        f"{p.get('theta_global', p['theta'])}; {p.get('single_scan_steps', '?')} steps per "
        f"single-scan model, student batches {p.get('student_labeled_fraction_per_batch')} "
        "from D^l. "
        f"Wall time of this invocation {doc['total_seconds']} s; sum of stage times "
        f"{sum(v['seconds'] for v in doc['throughput'].values()):.1f} s (a re-run reuses "
        "finished trainings with their original timings).",
        "",
        "| model | test mIoU |",
        "|---|---|",
        *[f"| {k} | {v:.4f} |" for k, v in doc["miou"].items()],
        "",
        f"Gap closure (S_concord - S_20) / (S_oracle - S_20): **{doc['gap_closure']:.3f}**",
        "",
        "| pseudo-labels | mIoU | precision | coverage | theta | precision @ conc. coverage |",
        "|---|---|---|---|---|---|",
        *[
            f"| {m} | {q['miou']:.4f} | {q['precision']:.4f} | {q['coverage']:.4f} | "
            f"{_theta_text(q['theta'])} | "
            f"{q['precision_at_concordance_coverage']:.4f} |"
            for m, q in doc["pseudo_labels"].items()
        ],
        "",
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
