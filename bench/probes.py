"""``python -m bench.probes learning-curve|teacher-lead|curve-interval [--steps N]
[--world-seed N]``: cheap probes of the benchmark's world before a full ``make bench``
(docs/benchmark.md).

- ``learning-curve``: S_{0:0} trained on every frame of 4, 8, 16 and all training drives
  (the labeled drives first, so 8 of 40 is D^l), equal steps, scored on the validation
  drives. Labels are scarce when 20 % -> 100 % of the drives gains >= 0.08 mIoU.
- ``teacher-lead``: the teachers T_{-1:1}, T_{-2:2}, T_{-3:3} and S_20 scored on D^u, the
  room (oracle - S_20) on the validation drives; the teachers must lead S_20 on D^u by
  >= 0.6 x the room. Also the net correction on D^u: the share of points S_20 gets wrong
  and the (unthresholded) concordance pseudo-labels get right, minus the reverse - the
  ceiling of any student recipe that learns from them.

- ``student-targets``: students trained on the teacher-lead probe's concordance
  pseudo-labels handed over three ways (hard labels at the validation theta, hard labels
  on every point, soft targets on every point; ``bench.student_targets``), two seeds each,
  scored on the validation drives.

- ``curve-interval``: the learning curve's floor number (S_20 against all drives) pooled
  over the model seeds ``--seeds`` (default 0,1), with a 95 % bootstrap interval over the
  validation drives and the seeds; ``learning-curve --model-seed N --drives 8,40`` trains
  another seed's two models alone.

All use the full benchmark's world, split, networks and step budget
(``bench.segmentation.FULL``) and share one training cache (the 8- and 40-drive models
are S_20 and the oracle). Results: ``bench/results/probes/<probe>.{json,md}``.
``--set FIELD=VALUE --tag NAME`` changes ``Scale`` fields, as ``bench.run`` does (e.g.
``--set frames=20 --tag frames-20``: longer drives); the run gets its own cache and
writes ``<probe>-NAME.{json,md}``.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import os
import re
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bench.intervals import bootstrap, miou_of
from bench.run import overrides
from bench.segmentation import (
    FULL,
    RESULTS,
    Job,
    Scale,
    base_config,
    data_key,
    drive_class_counts,
    ensure_data,
    evaluate_drives,
    evaluate_frames,
    frames_of,
    gt_labels,
    protocol_split,
    seed_suffix,
    train_all,
    validation_frames,
    with_backbone,
    with_steps,
)
from bench.student_targets import markdown_lines as targets_markdown
from bench.student_targets import probe as targets_probe
from bench.world import DEFAULT_WORLD_SEED
from models.atomic import atomic_write_text
from models.calibration_metrics import expected_calibration_error
from models.classmap import ClassMap
from models.concordance import IGNORE_ID
from models.dataset import FrameRef
from models.inference import Predictor, combine
from models.sequence import Sequence, find_sequences
from models.training import with_window

OUT = RESULTS / "probes"
CURVE_DRIVES = (4, 8, 16)  # and all training drives
LEAD_FLOOR = 0.6
CURVE_FLOOR = 0.08
UNLABELED_STRIDE = 4
ECE_BINS, ECE_GOAL = 15, 0.05  # the benchmark's calibration goal for c
FIT_FRAMES = 60  # training frames the learning curve scores each model on (fit_miou)


def _setup(scale: Scale, work: Path) -> dict[str, Any]:
    data = ensure_data(work / "data", scale)
    cm = ClassMap.builtin()
    train = find_sequences(data["train"])
    split, info = protocol_split(train, scale, cm)
    val = validation_frames(data["val"], scale.val_frames)
    return {"data": data, "cm": cm, "train": train, "split": split, "info": info, "val": val}


def drive_order(train: list[Sequence], labeled: list[str], seed: int) -> list[Sequence]:
    """The labeled drives (in name order), then the others in a seeded order."""
    first = [q for q in train if q.name in labeled]
    rest = [q for q in train if q.name not in labeled]
    perm = np.random.default_rng([seed, 99]).permutation(len(rest))
    return first + [rest[i] for i in perm]


def curve_jobs(
    scale: Scale, ctx: dict[str, Any], seed: int = 0, sizes: tuple[int, ...] | None = None
) -> list[Job]:
    """S_{0:0} of ``seed`` on 4, 8, 16, the labeled (8 of 40) and all drives, or on the
    drive counts ``sizes`` (names ``drives_N`` plus ``seed_suffix(seed)``)."""
    cm, train = ctx["cm"], ctx["train"]
    order = drive_order(train, ctx["info"].get("labeled_drives", []), scale.seed)
    base = base_config(scale, cm.num_classes).model_copy(update={"seed": seed})
    key = data_key(ctx["data"])
    jobs = []
    n_labeled = len(ctx["info"].get("labeled_drives", []))
    every = {*(n for n in CURVE_DRIVES if n < len(train)), n_labeled, len(train)}
    for n in sorted(every if sizes is None else set(sizes)):
        drives = order[:n]
        refs = [FrameRef(q.root, i) for q in drives for i in range(len(q))]
        if n == n_labeled:  # exactly D^l, so the teacher-lead probe's S_20 is this model
            refs = list(ctx["split"].labeled)
        name = f"drives_{n}{seed_suffix(seed)}"
        jobs.append(Job(name, with_steps(base, refs, scale.steps), refs, key))
    return jobs


def learning_curve(
    scale: Scale,
    work: Path,
    processes: int,
    seed: int = 0,
    sizes: tuple[int, ...] | None = None,
) -> dict[str, Any]:
    """S_{0:0} of ``seed`` on the curve's drive counts (``sizes``: those only; they must
    hold the labeled count and all drives), scored on every validation frame."""
    ctx = _setup(scale, work)
    t0 = time.perf_counter()
    jobs = curve_jobs(scale, ctx, seed, sizes)
    # a cached rerun only evaluates: its seconds and load are not the trainings'
    cached = [j.name for j in jobs if (work / f"{j.name}.pt").is_file()]
    ckpts = train_all(jobs, ctx["val"], work, processes)
    val_frames = frames_of(ctx["data"]["val"])
    rows: list[dict[str, Any]] = []
    for j in jobs:
        pred = Predictor(ckpts[j.name], device="cpu")
        res = evaluate_frames(pred, val_frames, ctx["cm"])
        loss = ckpts[j.name].metrics["loss"]
        # mean loss of the epoch that ends half-way: how far from converged the run ended
        half = round(float(loss[len(loss) // 2 - 1]), 4) if len(loss) > 1 else None
        rows.append(
            {
                "drives": int(j.name.split("_")[1]),
                "frames": len(j.refs),
                "val_miou": round(float(res["miou"]), 4),
                "fit_miou": round(fit_miou(pred, j.refs, ctx["cm"]), 4),
                "final_loss": round(float(loss[-1]), 4),
                "loss_at_half": half,
                "train_seconds": round(float(ckpts[j.name].metrics["bench_train_seconds"]), 1),
                "val_iou": {k: round(float(v), 4) for k, v in res["iou"].items()},
            }
        )
    n_lab = len(ctx["info"].get("labeled_drives", []))
    at = {r["drives"]: r["val_miou"] for r in rows}
    gain = at[len(ctx["train"])] - at.get(n_lab, float("nan"))
    by: dict[int, dict[str, float]] = {r["drives"]: r["val_iou"] for r in rows}
    lo, hi = by.get(n_lab, {}), by[len(ctx["train"])]
    class_gain = {k: round(hi[k] - lo[k], 4) for k in hi if k in lo}
    return {
        "probe": "learning-curve",
        "model": f"S_{{0:0}}, seed {seed}, every frame of the first N drives (labeled first)",
        "steps": scale.steps,
        "scored_on": f"every frame of the {scale.val_sequences} validation drives",
        "rows": rows,
        "labeled_drives": n_lab,
        "gain_20_to_100": round(gain, 4),
        "class_gain_20_to_100": class_gain,
        "floor": CURVE_FLOOR,
        "floor_met": bool(gain >= CURVE_FLOOR),
        "seconds": round(time.perf_counter() - t0, 1),
        "from_cache": cached,
    }


def curve_interval(
    scale: Scale, work: Path, processes: int, seeds: tuple[int, ...] = (0, 1)
) -> dict[str, Any]:
    """The learning curve's floor number, S_{0:0} on D^l (S_20) against all drives, for
    every model seed in ``seeds``, with a 95 % bootstrap interval over the validation
    drives and the seeds (bench.intervals, paired). Models come from (or go to) the
    learning curve's cache."""
    ctx = _setup(scale, work)
    t0 = time.perf_counter()
    cm = ctx["cm"]
    n_lab, n_all = len(ctx["info"].get("labeled_drives", [])), len(ctx["train"])
    jobs = {s: curve_jobs(scale, ctx, s, (n_lab, n_all)) for s in seeds}
    cached = [j.name for js in jobs.values() for j in js if (work / f"{j.name}.pt").is_file()]
    ckpts = train_all([j for js in jobs.values() for j in js], ctx["val"], work, processes)
    conf: dict[str, np.ndarray] = {}
    for model, k in (("supervised_20", 0), ("all_drives", 1)):
        conf[model] = np.stack(
            [
                evaluate_drives(
                    Predictor(ckpts[jobs[s][k].name], device="cpu"), ctx["data"]["val"], cm
                )
                for s in seeds
            ]
        )
    b = bootstrap(conf, cm.ignore, differences=[("all_drives", "supervised_20")])
    gain = b["difference"]["all_drives - supervised_20"]
    per_seed = {
        str(s): round(
            miou_of(conf["all_drives"][i].sum(0), cm.ignore)
            - miou_of(conf["supervised_20"][i].sum(0), cm.ignore),
            4,
        )
        for i, s in enumerate(seeds)
    }
    return {
        "probe": "curve-interval",
        "steps": scale.steps,
        "seeds": list(seeds),
        "scored_on": f"every frame of the {scale.val_sequences} validation drives",
        "miou": b["miou"],
        "gain_20_to_100": gain,
        "gain_per_seed": per_seed,
        "floor": CURVE_FLOOR,
        "floor_met": bool(gain[0] >= CURVE_FLOOR),
        "bootstrap": {"draws": b["draws"], "seeds": b["seeds"], "drives": b["drives"]},
        "seconds": round(time.perf_counter() - t0, 1),
        "from_cache": cached,
    }


def fit_miou(pred: Predictor, refs: list[FrameRef], cm: ClassMap, n: int = FIT_FRAMES) -> float:
    """mIoU of a model on (at most ``n`` evenly spaced of) the frames it trained on: near
    its validation mIoU, the model under-fits (more labels cannot help a model that does
    not fit the ones it has); far above, it over-fits its drives."""
    pick = np.linspace(0, len(refs) - 1, min(n, len(refs))).round().astype(int)
    seqs = {refs[i].sequence: Sequence(refs[i].sequence) for i in pick}
    frames = [(seqs[refs[i].sequence], refs[i].index) for i in pick]
    return float(evaluate_frames(pred, frames, cm)["miou"])


def net_correction(s20: np.ndarray, pl: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """Shares of the points with a non-ignored ground truth: ``fixed`` (S_20 wrong, the
    pseudo-label right), ``broken`` (the reverse) and ``net`` = fixed - broken. All (P,)
    training ids."""
    keep = gt != IGNORE_ID
    s_ok, p_ok = s20[keep] == gt[keep], pl[keep] == gt[keep]
    n = max(int(keep.sum()), 1)
    fixed = float((~s_ok & p_ok).sum() / n)
    broken = float((s_ok & ~p_ok).sum() / n)
    return {"fixed": round(fixed, 4), "broken": round(broken, 4), "net": round(fixed - broken, 4)}


def lead_references(scale: Scale, ctx: dict[str, Any]) -> tuple[Job, Job]:
    """The learning curve's S_20 (exactly D^l) and oracle (every training drive) jobs."""
    curve = {j.name: j for j in curve_jobs(scale, ctx)}
    n_lab = len(ctx["info"]["labeled_drives"])
    return curve[f"drives_{n_lab}"], curve[f"drives_{len(ctx['train'])}"]


def teacher_jobs(scale: Scale, ctx: dict[str, Any], time_bins: int = 1) -> list[Job]:
    """T_{-1:1}, T_{-2:2}, T_{-3:3} on D^l (seeds 1, 2, 0, as the benchmark's first
    replicate); with ``time_bins`` 3 their grids pool the past, reference and future frames
    apart (``BackboneConfig.window_time_bins``; named ``teacher_N-bins-3``)."""
    split = ctx["split"]
    base = with_backbone(base_config(scale, ctx["cm"].num_classes), window_time_bins=time_bins)
    key = data_key(ctx["data"])
    suffix = "" if time_bins == 1 else f"-bins-{time_bins}"
    return [
        Job(
            f"teacher_{n}{suffix}",
            with_steps(
                with_window(base, n, n).model_copy(update={"seed": n % 3}),
                split.labeled,
                scale.steps,
            ),
            split.labeled,
            key,
        )
        for n in (1, 2, 3)
    ]


def teacher_lead(scale: Scale, work: Path, processes: int, time_bins: int = 1) -> dict[str, Any]:
    ctx = _setup(scale, work)
    t0 = time.perf_counter()
    cm, split = ctx["cm"], ctx["split"]
    n_lab = len(ctx["info"]["labeled_drives"])
    s20_job, oracle_job = lead_references(scale, ctx)
    teachers = teacher_jobs(scale, ctx, time_bins)
    jobs = [*teachers, s20_job, oracle_job]
    ckpts = train_all(jobs, ctx["val"], work, processes)
    preds = {j.name: Predictor(ckpts[j.name], device="cpu") for j in jobs}
    seqs = {r.sequence: Sequence(r.sequence) for r in split.unlabeled}
    # every UNLABELED_STRIDE-th frame of D^u: neighbouring scans of a 1 s drive repeat
    # each other, and the probe must stay cheap
    unl = [(seqs[r.sequence], r.index) for r in split.unlabeled][::UNLABELED_STRIDE]
    val_frames = frames_of(ctx["data"]["val"])
    miou_v = {
        n: round(float(evaluate_frames(preds[n], val_frames, cm)["miou"]), 4)
        for n in (s20_job.name, oracle_job.name)
    }
    # one pass over D^u: each teacher, S_20, the oracle and the unthresholded concordance
    # pseudo-labels (lambda 0.1), all against the ground truth
    conc = [preds[t.name] for t in teachers]
    names = [*(t.name for t in teachers), s20_job.name, oracle_job.name]
    # the same teachers without their validation temperatures, for the ECE before scaling
    raw = [copy.copy(p) for p in conc]
    for r in raw:
        r.temperature = 1.0
    keys = [*names, "concordance", "gt", "c", "concordance_raw", "c_raw"]
    labels: dict[str, list[np.ndarray]] = {n: [] for n in keys}
    for q, i in unl:
        w = q.window(i, 3, 3)
        probs = np.stack([t.predict_window(w) for t in conc])
        pl_i = combine(probs, "concordance", 0.1, None)
        labels["concordance"].append(pl_i.label)
        labels["c"].append(pl_i.confidence)
        pl_raw = combine(np.stack([r.predict_window(w) for r in raw]), "concordance", 0.1, None)
        labels["concordance_raw"].append(pl_raw.label)
        labels["c_raw"].append(pl_raw.confidence)
        for k, t in enumerate(teachers):
            labels[t.name].append(probs[k].argmax(1))
        for n in (s20_job.name, oracle_job.name):
            labels[n].append(preds[n].predict_probs(q, i).argmax(1))
        labels["gt"].append(cm.to_train(gt_labels(q, i)))
    flat = {n: np.concatenate(v) for n, v in labels.items()}
    gt, s20, pl = flat["gt"], flat[s20_job.name], flat["concordance"]
    miou_u = {n: round(evaluate_labels(flat[n], gt, cm), 4) for n in names}
    t_all = [flat[t.name] for t in teachers]
    room_val = miou_v[oracle_job.name] - miou_v[s20_job.name]
    s20_u = miou_u[s20_job.name]
    leads = {t.name: round(miou_u[t.name] - s20_u, 4) for t in teachers}
    pl_miou = evaluate_labels(pl, gt, cm)
    return {
        "probe": "teacher-lead",
        "steps": scale.steps,
        "teacher_time_bins": time_bins,
        "miou_unlabeled": miou_u,
        "miou_validation": miou_v,
        "room_validation": round(room_val, 4),
        "room_unlabeled": round(miou_u[oracle_job.name] - s20_u, 4),
        "lead_unlabeled": leads,
        "lead_over_room": {
            k: round(v / room_val, 3) if room_val else None for k, v in leads.items()
        },
        "floor": f"lead >= {LEAD_FLOOR} x room (validation room)",
        "floor_met": {
            k: bool(room_val > 0 and v >= LEAD_FLOOR * room_val) for k, v in leads.items()
        },
        "concordance_pseudo_label_miou_unlabeled": round(pl_miou, 4),
        "net_correction_concordance": net_correction(s20, pl, gt),
        "ece_unlabeled": {
            "calibrated_teachers": round(_ece(flat["c"], pl, gt), 4),
            "raw_teachers": round(_ece(flat["c_raw"], flat["concordance_raw"], gt), 4),
            "bins": ECE_BINS,
            "goal": ECE_GOAL,
        },
        "net_correction_per_teacher": {
            t.name: net_correction(s20, t_all[k], gt) for k, t in enumerate(teachers)
        },
        "unlabeled_frames_scored": len(unl),
        "note": f"S_20 = drives_{n_lab} (D^l), oracle = every training drive; the oracle's D^u "
        "score is on frames it trained on, so the room is measured on validation; D^u is "
        f"scored on every {UNLABELED_STRIDE}th frame ({len(unl)} scans)",
        "seconds": round(time.perf_counter() - t0, 1),
    }


def student_targets(
    scale: Scale, work: Path, processes: int, seeds: tuple[int, ...]
) -> dict[str, Any]:
    """The teacher-lead probe's teachers, S_20 and oracle (shared cache), then the students
    of ``bench.student_targets``."""
    ctx = _setup(scale, work)
    s20_job, oracle_job = lead_references(scale, ctx)
    teachers = teacher_jobs(scale, ctx)
    return targets_probe(scale, work, processes, ctx, teachers, s20_job, oracle_job, seeds)


def _ece(conf: np.ndarray, label: np.ndarray, gt: np.ndarray) -> float:
    """ECE (ECE_BINS bins) of the (P,) concordance confidence against the correctness of
    the (P,) pseudo-labels, over the points with a non-ignored ground truth."""
    keep = gt != IGNORE_ID
    ok = label[keep] == gt[keep]
    return expected_calibration_error(np.clip(conf[keep], 0, 1), ok, ECE_BINS)


def split_class_points(
    train: list[Sequence], labeled: list[str], cm: ClassMap
) -> dict[str, dict[str, int]]:
    """Ground-truth points per evaluated class in D^l (the ``labeled`` drives) and D^u."""
    counts = drive_class_counts(train, cm)
    lab = np.array([q.name in labeled for q in train])
    names = cm.class_names
    return {
        part: {names[k]: int(counts[mask, k].sum()) for k in cm.evaluated_ids}
        for part, mask in (("labeled", lab), ("unlabeled", ~lab))
    }


def evaluate_labels(pred: np.ndarray, gt: np.ndarray, cm: ClassMap) -> float:
    """Official mIoU of (P,) predicted training ids against (P,) ground truth."""
    from models.metrics import SegmentationEvaluator

    ev = SegmentationEvaluator(cm.num_classes, cm.ignore)
    ev.add(pred, gt)
    return float(ev.iou().miou)


def markdown(doc: dict[str, Any]) -> str:
    lines = [f"# probe: {doc['probe']}", "", f"`{doc['command']}` ({doc['load']})", ""]
    if doc["probe"] == "learning-curve":
        lines += [
            f"S_{{0:0}} at {doc['steps']} steps, scored on {doc['scored_on']}.",
            "",
            "| training drives | frames | val mIoU | mIoU on own training frames | loss at "
            "half / final | train s |",
            "|---|---|---|---|---|---|",
            *[
                f"| {r['drives']} | {r['frames']} | {r['val_miou']:.4f} | "
                f"{_num(r.get('fit_miou'))} | {_num(r.get('loss_at_half'), 3)} / "
                f"{r['final_loss']:.3f} | {r['train_seconds']} |"
                for r in doc["rows"]
            ],
            "",
            f"Gain from the {doc['labeled_drives']} labeled drives (20 %) to all: "
            f"**{doc['gain_20_to_100']:+.4f}** (floor +{doc['floor']}: "
            f"{'met' if doc['floor_met'] else 'NOT met'}).",
            *_class_rows(doc),
        ]
    elif doc["probe"] == "student-targets":
        lines += targets_markdown(doc)
    elif doc["probe"] == "curve-interval":
        g = doc["gain_20_to_100"]
        lines += [
            f"S_{{0:0}} at {doc['steps']} steps, seeds {doc['seeds']}, scored on "
            f"{doc['scored_on']}; 95 % intervals over the validation drives and the seeds "
            f"({doc['bootstrap']['draws']} paired draws).",
            "",
            "| model | val mIoU [95 % interval] |",
            "|---|---|",
            *[f"| {m} | {v[0]:.4f} [{v[1]:.4f}, {v[2]:.4f}] |" for m, v in doc["miou"].items()],
            "",
            f"Gain from the labeled drives (20 %) to all: **{g[0]:+.4f}** [{g[1]:+.4f}, "
            f"{g[2]:+.4f}] (per seed "
            + ", ".join(f"{k}: {v:+.4f}" for k, v in doc["gain_per_seed"].items())
            + f"; floor +{doc['floor']}: {'met' if doc['floor_met'] else 'NOT met'}).",
        ]
    else:
        lines += [
            f"At {doc['steps']} steps"
            + (
                f", teachers pooling their window per time bin ({doc['teacher_time_bins']})"
                if doc.get("teacher_time_bins", 1) != 1
                else ""
            )
            + ". mIoU on D^u: "
            + ", ".join(f"{k} {v:.4f}" for k, v in doc["miou_unlabeled"].items()),
            "",
            f"Room (oracle - S_20) on validation: {doc['room_validation']:+.4f} "
            f"(on D^u, where the oracle trained: {doc['room_unlabeled']:+.4f}).",
            "",
            "| teacher | lead over S_20 on D^u | lead / room | floor 0.6 met | net correction |",
            "|---|---|---|---|---|",
            *[
                f"| {k} | {v:+.4f} | {doc['lead_over_room'][k]} | "
                f"{'yes' if doc['floor_met'][k] else 'NO'} | "
                f"{doc['net_correction_per_teacher'][k]['net']:+.4f} |"
                for k, v in doc["lead_unlabeled"].items()
            ],
            "",
            f"Concordance pseudo-labels (unthresholded) on D^u: mIoU "
            f"{doc['concordance_pseudo_label_miou_unlabeled']:.4f}; net correction "
            f"{doc['net_correction_concordance']['net']:+.4f} (fixed "
            f"{doc['net_correction_concordance']['fixed']:.4f}, broken "
            f"{doc['net_correction_concordance']['broken']:.4f} of the D^u points).",
            *(
                [
                    "",
                    f"ECE ({doc['ece_unlabeled']['bins']} bins) of the concordance confidence "
                    f"c on D^u: {doc['ece_unlabeled']['calibrated_teachers']:.4f} with the "
                    f"temperature-scaled teachers, {doc['ece_unlabeled']['raw_teachers']:.4f} "
                    f"with the raw ones (goal <= {doc['ece_unlabeled']['goal']}).",
                ]
                if "ece_unlabeled" in doc
                else []
            ),
            "",
            doc["note"] + ".",
        ]
    return "\n".join(lines) + "\n"


def _num(v: float | None, places: int = 4) -> str:
    return "-" if v is None else f"{v:.{places}f}"


def _class_rows(doc: dict[str, Any]) -> list[str]:
    """Validation IoU per class and training-drive count, with the D^l / D^u points."""
    rows = [r for r in doc["rows"] if "val_iou" in r]
    if not rows:
        return []
    pts = doc.get("class_points", {})
    head = " | ".join(f"{r['drives']} drives" for r in rows)
    out = [
        "",
        "Validation IoU per class (points of the class in D^l / D^u):",
        "",
        f"| class | D^l / D^u points | {head} | gain 20 -> 100 % |",
        "|---|---|" + "---|" * len(rows) + "---|",
    ]
    for k in rows[-1]["val_iou"]:
        lab = pts.get("labeled", {}).get(k, "?")
        unl = pts.get("unlabeled", {}).get(k, "?")
        ious = " | ".join(f"{r['val_iou'].get(k, float('nan')):.3f}" for r in rows)
        gain = doc.get("class_gain_20_to_100", {}).get(k)
        out.append(f"| {k} | {lab} / {unl} | {ious} | {_num(gain, 3)} |")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument(
        "probe", choices=("learning-curve", "teacher-lead", "curve-interval", "student-targets")
    )
    ap.add_argument("--steps", type=int, default=FULL.steps)
    ap.add_argument("--world-seed", type=int, default=DEFAULT_WORLD_SEED)
    ap.add_argument("--processes", type=int, default=2)
    ap.add_argument("--work", type=Path, default=Path("bench/cache/probes"))
    ap.add_argument(
        "--model-seed", type=int, default=0, help="learning-curve: seed of the S_{0:0} models"
    )
    ap.add_argument(
        "--drives",
        type=lambda v: tuple(int(x) for x in v.split(",")),
        default=None,
        help="learning-curve: only these drive counts, e.g. 8,40 (the labeled count and all)",
    )
    ap.add_argument(
        "--seeds",
        type=lambda v: tuple(int(x) for x in v.split(",")),
        default=(0, 1),
        help="curve-interval, student-targets: the model seeds pooled",
    )
    ap.add_argument(
        "--teacher-time-bins",
        type=int,
        choices=(1, 3),
        default=1,
        help="teacher-lead: 3 pools the teachers' past, reference and future frames apart",
    )
    ap.add_argument("--set", action="append", default=[], help="FIELD=VALUE of Scale")
    ap.add_argument("--tag", default=None, help="with --set: names the run and its cache")
    args = ap.parse_args()
    if bool(args.set) != bool(args.tag):
        ap.error("--set and --tag go together")
    if args.tag and not re.fullmatch(r"[a-z0-9][a-z0-9-]*", args.tag):
        ap.error(f"--tag {args.tag!r}: lower-case letters, digits and '-' only")
    try:
        over = overrides(args.set)
    except ValueError as e:
        ap.error(str(e))
    if args.probe != "teacher-lead" and args.teacher_time_bins != 1:
        ap.error("--teacher-time-bins applies to teacher-lead only")
    if args.probe != "learning-curve" and (args.model_seed or args.drives):
        ap.error("--model-seed and --drives apply to learning-curve only")
    torch.set_num_threads(1)
    scale = dataclasses.replace(FULL, **over, steps=args.steps, seed=args.world_seed)
    work = args.work / f"world-{args.world_seed}-steps-{args.steps}"
    if args.tag:
        work = work.with_name(f"{work.name}-{args.tag}")
    load0 = os.getloadavg()[0]
    if args.probe == "learning-curve":
        doc = learning_curve(scale, work, args.processes, args.model_seed, args.drives)
    elif args.probe == "curve-interval":
        doc = curve_interval(scale, work, args.processes, args.seeds)
    elif args.probe == "student-targets":
        doc = student_targets(scale, work, args.processes, args.seeds)
    else:
        doc = teacher_lead(scale, work, args.processes, args.teacher_time_bins)
    extra = (f" --model-seed {args.model_seed}" if args.model_seed else "") + (
        f" --drives {','.join(map(str, args.drives))}" if args.drives else ""
    )
    if args.probe in ("curve-interval", "student-targets"):
        extra += f" --seeds {','.join(map(str, args.seeds))}"
    if args.teacher_time_bins != 1:
        extra += f" --teacher-time-bins {args.teacher_time_bins}"
    if args.tag:
        extra += "".join(f' --set "{pair}"' for pair in args.set) + f" --tag {args.tag}"
        doc["scale_overrides"] = over
    doc["command"] = (
        f"python -m bench.probes {args.probe} --steps {args.steps} "
        f"--world-seed {args.world_seed}{extra}"
    )
    doc["load"] = (
        f"2 cores, load average {load0:.1f} at the start and {os.getloadavg()[0]:.1f} at the end"
    )
    train = find_sequences(work / "data" / "train")
    cm = ClassMap.builtin()
    doc["split"] = protocol_split(train, scale, cm)[1]
    doc["class_points"] = split_class_points(train, doc["split"]["labeled_drives"], cm)
    OUT.mkdir(parents=True, exist_ok=True)
    name = (
        args.probe
        if args.world_seed == DEFAULT_WORLD_SEED
        else f"{args.probe}-world-{args.world_seed}"
    ) + (f"-seed{args.model_seed}" if args.model_seed else "")
    if args.steps != FULL.steps:  # the benchmark's budget keeps the plain name
        name += f"-steps-{args.steps}"
    if args.teacher_time_bins != 1:
        name += f"-bins-{args.teacher_time_bins}"
    if args.tag:
        name += f"-{args.tag}"
    atomic_write_text(OUT / f"{name}.json", json.dumps(doc, indent=2) + "\n")
    atomic_write_text(OUT / f"{name}.md", markdown(doc))
    print(json.dumps(doc, indent=2))


if __name__ == "__main__":
    main()
