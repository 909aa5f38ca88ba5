"""``python -m bench.detection [--quick] [--world-seed N]`` (``make bench-detection``): the
paper's detection protocol on the synthetic world. Results:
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
Argoverse mAP, ``max_range`` = the grid's extent); theta and lambda are fixed in the scale
(no choice is made on the test drives; the CT teacher is chosen on the validation drive).
Pseudo-label precision / recall against theta compares each method's boxes on ``D^u``
with the ground truth (a pseudo-box is right when it has the class and BEV IoU >= 0.5 with a
ground-truth box not already matched, strongest first). Intervals: percentile bootstrap over
test frames (1,000 resamples) of the Argoverse mAP, per model, pooled over seeds.
Throughput: box pseudo-labeling (voxelisation, the three teachers, concordance) of
windows densified to ``speed_points`` points per scan.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from models.box_concordance import Boxes, box_iou
from models.box_metrics import evaluate_boxes
from models.checkpoint import save_checkpoint
from models.detection_inference import (
    DetectionPredictor,
    fuse,
    pseudo_label_boxes_dataset,
    teacher_detections,
)
from models.detection_training import DetectionRef, box_file, box_split, train_detector
from models.formats.boxes import Box3D, BoxArrays, boxes_to_arrays, read_boxes
from models.networks.config import BackboneConfig, EncoderConfig, NetworkConfig
from models.sequence import Sequence, Window, find_sequences
from models.synth.config import SynthConfig
from models.synth.generate import generate_dataset
from models.training import TrainConfig

RESULTS = Path(__file__).resolve().parent / "results"
THETAS = np.round(np.linspace(0.05, 0.95, 19), 3)
METHODS = ("concordance", "ct", "ensemble")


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
    lam: float = 0.1
    batch_size: int = 2
    lr: float = 3e-3
    extent: float = 32.0
    cell_size: float = 0.64
    speed_points: int = 120_000
    synth: dict[str, Any] = field(default_factory=lambda: {"dropout": 0.3})


QUICK = Scale("detection-quick", 2, 1, 1, 20, 12, 16, 256, steps=80, ranges=(1, 2, 3),
              student_past=1)  # fmt: skip
FULL = Scale("detection", 6, 1, 4, 40, 30, 32, 512, steps=2000, ranges=(3, 4, 5),
             student_past=5, seeds=(0, 1, 2))  # fmt: skip


def network(scale: Scale, past: int, future: int) -> NetworkConfig:
    return NetworkConfig(
        name="concord_det",
        num_classes=5,
        past=past,
        future=future,
        encoder=EncoderConfig(channels=(16, 32), k=8),
        backbone=BackboneConfig(extent=scale.extent, cell_size=scale.cell_size,
                                channels=(24, 32, 48), point_channels=32),
    )  # fmt: skip


def train_config(scale: Scale, past: int, future: int, seed: int, frames: int) -> TrainConfig:
    steps_per_epoch = -(-frames // scale.batch_size)
    return TrainConfig(
        network=network(scale, past, future),
        epochs=max(1, round(scale.steps / steps_per_epoch)),
        batch_size=scale.batch_size,
        lr=scale.lr,
        seed=seed,
        device="cpu",
        calibrate=False,
    )


def ensure_data(root: Path, scale: Scale, world_seed: int) -> dict[str, Path]:
    cfg = SynthConfig(beams=scale.beams, columns=scale.columns, **scale.synth)
    out = {}
    parts = [("train", scale.train_sequences, scale.frames),
             ("val", scale.val_sequences, scale.eval_frames),
             ("test", scale.test_sequences, scale.eval_frames)]  # fmt: skip
    for i, (part, n, frames) in enumerate(parts):
        d = root / f"world{world_seed}" / part
        if not (d / "synth.json").is_file():
            generate_dataset(d, n, frames, world_seed * 100 + i, cfg)
        out[part] = d
    return out


def all_refs(data: Path) -> list[DetectionRef]:
    return [DetectionRef(s.root, i) for s in find_sequences(data) for i in range(len(s))]


def train(name: str, cfg: TrainConfig, refs: list[DetectionRef], work: Path,
          val: list[DetectionRef] | None = None) -> tuple[DetectionPredictor, float]:
    t0 = time.perf_counter()
    path = work / "models" / f"{name}.pt"
    ckpt = train_detector(cfg, refs, val=val)
    save_checkpoint(path, ckpt)
    seconds = time.perf_counter() - t0
    print(f"[bench] trained {name} on {len(refs)} frames in {seconds:.0f}s", flush=True)
    return DetectionPredictor(ckpt, "cpu"), seconds


def predict_frames(pred: DetectionPredictor, data: Path) -> tuple[list[BoxArrays],
                                                                  list[BoxArrays]]:
    gts, prs = [], []
    for seq in find_sequences(data):
        for i in range(len(seq)):
            dets = pred.predict_window(seq.window(i, pred.past, pred.future))
            prs.append(boxes_to_arrays(pred.boxes(dets)))
            gts.append(boxes_to_arrays(read_boxes(box_file(seq, i))))
    return gts, prs


def score(gts: list[BoxArrays], prs: list[BoxArrays], extent: float) -> dict[str, Any]:
    res = evaluate_boxes(gts, prs, max_range=extent)
    return {
        "av2_map": res["argoverse"]["map"],
        "kitti_3d_moderate": res["kitti"]["map"]["3d"]["moderate"],
        "kitti_bev_moderate": res["kitti"]["map"]["bev"]["moderate"],
        "av2_ap": res["argoverse"]["ap"],
        "kitti_3d_moderate_by_class": {c: v["moderate"] for c, v in res["kitti"]["3d"].items()},
    }


def bootstrap(gts: list[BoxArrays], prs: list[BoxArrays], extent: float, n: int = 1000,
              seed: int = 0) -> tuple[float, float]:
    """95 % percentile interval of the Argoverse mAP over resampled test frames."""
    from models.box_metrics import argoverse_ap

    rng = np.random.default_rng(seed)
    vals = []
    for _ in range(n):
        idx = rng.integers(0, len(gts), len(gts))
        m = argoverse_ap([gts[i] for i in idx], [prs[i] for i in idx], max_range=extent)["map"]
        vals.append(0.0 if m is None else m)
    lo, hi = np.percentile(vals, [2.5, 97.5])
    return float(lo), float(hi)


def pl_quality(pl_root: Path, data: Path, frames: dict[Path, list[int]], extent: float
               ) -> dict[str, list[float]]:
    """Precision and recall of the kept pseudo-boxes against the ground truth, per theta."""
    scores, right = [], []
    n_gt = 0
    for root, idx in frames.items():
        seq = Sequence(root)
        for i in idx:
            gt = [b for b in read_boxes(box_file(seq, i))
                  if max(abs(b.center[0]), abs(b.center[1])) < extent]
            pl = read_boxes(pl_root / "sequences" / seq.name / "boxes"
                            / f"{seq.frame_names[i]}.txt")
            n_gt += len(gt)
            free = np.ones(len(gt), bool)
            for b in sorted(pl, key=lambda b: -b.score):  # greedy, strongest first
                ok = False
                cand = [j for j, g in enumerate(gt) if free[j] and g.type == b.type]
                if cand:
                    ious = box_iou(_one(b), _many([gt[j] for j in cand]))
                    j = int(np.argmax(ious))
                    if ious[j] >= 0.5:
                        free[cand[j]] = False
                        ok = True
                scores.append(b.score)
                right.append(ok)
    s, r = np.asarray(scores), np.asarray(right, bool)
    precision, recall = [], []
    for th in THETAS:
        kept = s >= th
        precision.append(float(r[kept].mean()) if kept.any() else float("nan"))
        recall.append(float(r[kept].sum() / max(n_gt, 1)))
    return {"theta": THETAS.tolist(), "precision": precision, "recall": recall}


def _one(b: Box3D) -> Boxes:
    return _many([b])


def _many(bs: list[Box3D]) -> Boxes:
    a = boxes_to_arrays(bs)
    return Boxes(a.center, a.size, a.yaw, np.ones((len(bs), 1), np.float32))


def throughput(teachers: list[DetectionPredictor], data: Path, points: int,
               lam: float, theta: float, repeats: int = 3) -> dict[str, Any]:
    """Scans per second of box pseudo-labeling on windows densified to ``points`` per scan."""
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
    teacher_detections(teachers, dense_win)  # warm-up
    t0 = time.perf_counter()
    for _ in range(repeats):
        fuse(teacher_detections(teachers, dense_win), "concordance", lam, theta)
    sec = (time.perf_counter() - t0) / repeats
    return {"points_per_scan": points, "teachers": len(teachers), "window_frames":
            len(np.unique(t)), "seconds_per_scan": sec, "scans_per_second": 1 / sec,
            "threads": torch.get_num_threads()}  # fmt: skip


def run(scale: Scale, work: Path, world_seed: int = 7) -> dict[str, Any]:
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
                           "ap": {}, "pseudo_labels": {}, "seconds": {}}  # fmt: skip
    per_model: dict[str, list[tuple[list[BoxArrays], list[BoxArrays]]]] = {}

    def record(name: str, pred: DetectionPredictor) -> None:
        gts, prs = predict_frames(pred, data["test"])
        per_model.setdefault(name, []).append((gts, prs))

    teachers: list[DetectionPredictor] = []
    for n in scale.ranges:
        cfg = train_config(scale, n, n, 1, len(labeled))
        t, sec = train(f"teacher-{n}", cfg, labeled, work, val)
        doc["seconds"][f"teacher_{n}"] = sec
        teachers.append(t)
        record(f"teacher_{n}", t)
    wide = scale.ranges[-1]
    twin, sec = train(f"teacher-{wide}-seed2", train_config(scale, wide, wide, 2, len(labeled)),
                      labeled, work, val)
    doc["seconds"]["teacher_ensemble_second"] = sec
    sources = {"concordance": teachers, "ct": teachers, "ensemble": [teachers[-1], twin]}
    manifests = {}
    for method in METHODS:
        t0 = time.perf_counter()
        manifests[method] = pseudo_label_boxes_dataset(
            sources[method], unlabeled, work / "pl" / method, lam=scale.lam,
            theta=scale.theta, method=method,  # type: ignore[arg-type]
        )
        doc["seconds"][f"pseudo_label_{method}"] = time.perf_counter() - t0
        q = pl_quality(work / "pl" / method, data["train"], unlabeled, scale.extent)
        doc["pseudo_labels"][method] = {**q, "theta_used": scale.theta,
                                        "counts": manifests[method]["counts"]}  # fmt: skip
    doc["ct_teacher"] = scale.ranges[manifests["ct"]["ct_teacher"] or 0]
    gt_all = [DetectionRef(s.root, i) for s in train_seqs for i in range(len(s))]
    for seed in scale.seeds:
        sup, sec = train(f"supervised-s{seed}", train_config(scale, p, 0, seed, len(labeled)),
                         labeled, work)
        record("supervised", sup)
        for method in METHODS:
            refs = labeled + [
                DetectionRef(root, i, work / "pl" / method / "sequences" / Sequence(root).name
                             / "boxes" / f"{Sequence(root).frame_names[i]}.txt", scale.theta)
                for root, idx in unlabeled.items() for i in idx
            ]  # fmt: skip
            st, _ = train(f"student-{method}-s{seed}",
                          train_config(scale, p, 0, seed, len(refs)), refs, work)
            record(f"student_{method}", st)
        orc, _ = train(f"oracle-s{seed}", train_config(scale, p, 0, seed, len(gt_all)),
                       gt_all, work)
        record("oracle", orc)
    doc["ci"] = {}
    for name, runs in per_model.items():
        gts = [g for r in runs for g in r[0]]
        prs = [x for r in runs for x in r[1]]
        doc["ap"][name] = score(gts, prs, scale.extent)
        doc["ci"][name] = dict(zip(("low", "high"), bootstrap(gts, prs, scale.extent),
                                   strict=True))  # fmt: skip
    ap = {k: v["av2_map"] or 0.0 for k, v in doc["ap"].items()}
    room = ap["oracle"] - ap["supervised"]
    doc["gap_closure"] = (ap["student_concordance"] - ap["supervised"]) / room if room else None
    doc["throughput"] = throughput(teachers, data["test"], scale.speed_points, scale.lam,
                                   scale.theta)
    doc["floors"] = floors(doc)
    doc["seconds"]["total"] = time.perf_counter() - t_start
    return doc


def floors(doc: dict[str, Any]) -> dict[str, Any]:
    ap = {k: v["av2_map"] or 0.0 for k, v in doc["ap"].items()}
    pl = doc["pseudo_labels"]

    def precision_at(method: str, recall: float) -> float | None:
        r, pr = np.asarray(pl[method]["recall"]), np.asarray(pl[method]["precision"])
        ok = r >= recall
        return float(np.nanmax(pr[ok])) if ok.any() else None

    common = min(max(pl["concordance"]["recall"]), max(pl["ct"]["recall"]))
    pc, pt = precision_at("concordance", common), precision_at("ct", common)
    return {
        "concordance_beats_ensemble_beats_supervised":
            ap["student_concordance"] > ap["student_ensemble"] > ap["supervised"],
        "gap_closure_at_least_0.60": (doc["gap_closure"] or 0.0) >= 0.60,
        "concordance_more_precise_than_ct_at_equal_recall": {
            "recall": common, "concordance": pc, "ct": pt,
            "met": pc is not None and pt is not None and pc > pt},
        "throughput_at_least_0.5_scans_per_second":
            doc["throughput"]["scans_per_second"] >= 0.5,
    }  # fmt: skip


def plot(path: Path, doc: dict[str, Any]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(9, 3.6))
    for method, q in doc["pseudo_labels"].items():
        ax[0].plot(q["theta"], q["precision"], marker=".", label=method)
        ax[1].plot(q["theta"], q["recall"], marker=".", label=method)
    for a, what in zip(ax, ("precision", "recall"), strict=True):
        a.set_xlabel("theta")
        a.set_ylabel(f"pseudo-box {what}")
        a.grid(alpha=0.3)
    ax[0].legend()
    fig.suptitle(f"box pseudo-labels on D^u ({doc['scale']['name']})")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def markdown(doc: dict[str, Any]) -> str:
    s = doc["scale"]
    lines = [f"# Detection benchmark ({s['name']}, world seed {doc['world_seed']})", "",
             f"{doc['labeled_frames']} labeled frames ({s['labeled_fraction']:.0%} of each of "
             f"{s['train_sequences']} drives), teachers T{list(s['ranges'])}, student "
             f"S_-{s['student_past']}:0, {s['steps']} steps per model, theta {s['theta']}, "
             f"lambda {s['lam']}, seeds {list(s['seeds'])}. Test: {s['test_sequences']} drive(s)"
             f" x {s['eval_frames']} frames, boxes within {s['extent']:g} m. Measured on 2 "
             "shared CPU cores under load.", "",
             "| model | Argoverse mAP | 95 % CI (bootstrap over frames) | KITTI 3D mod | "
             "KITTI BEV mod |", "| --- | --- | --- | --- | --- |"]  # fmt: skip
    for name, v in doc["ap"].items():
        ci = doc["ci"][name]

        def f(x: float | None) -> str:
            return "-" if x is None else f"{x:.3f}"

        lines.append(f"| {name} | {f(v['av2_map'])} | {ci['low']:.3f} - {ci['high']:.3f} | "
                     f"{f(v['kitti_3d_moderate'])} | {f(v['kitti_bev_moderate'])} |")
    gc = doc["gap_closure"]
    tp = doc["throughput"]
    lines += ["", f"Gap closure (Argoverse mAP): {'-' if gc is None else f'{gc:.2f}'} "
              "(paper: 0.63).", "",
              f"Throughput: {tp['scans_per_second']:.2f} scans/s ({tp['teachers']} teachers, "
              f"{tp['points_per_scan']:,} points per scan, {tp['window_frames']}-frame "
              f"window, {tp['threads']} thread).", "", "Floors:", ""]  # fmt: skip
    for k, v in doc["floors"].items():
        lines.append(f"- {k}: {json.dumps(v)}")
    lines += ["", "Pseudo-label precision and recall against theta: the PNG beside this file."]
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="the small version (minutes)")
    ap.add_argument("--world-seed", type=int, default=7)
    ap.add_argument("--work", type=Path, default=None)
    args = ap.parse_args()
    scale = QUICK if args.quick else FULL
    work = args.work or Path("bench") / "cache" / scale.name
    doc = run(scale, work, args.world_seed)
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / f"{scale.name}.json").write_text(json.dumps(doc, indent=2) + "\n")
    (RESULTS / f"{scale.name}.md").write_text(markdown(doc))
    plot(RESULTS / f"{scale.name}.png", doc)
    print(json.dumps({k: doc[k] for k in ("gap_closure", "floors")}, indent=2))


if __name__ == "__main__":
    main()
