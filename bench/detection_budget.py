"""``python -m bench.detection_budget``: does a larger step budget open the detection
benchmark's room and the teachers' lead? A probe on validation drives only
(``bench/results/detection-budget.json``).

At 480 steps (the full detection run's earlier budget) the oracle was under-trained (5 epochs)
and its room over the supervised model was 0.017-0.030 Argoverse mAP, the size of the seed
noise, so the gap closure and the student ordering changed sign from one world to the next.
This probe trains, on each given world, the supervised student ``S_{-5:0}`` (D^l), the
oracle (every training frame) and the middle teacher ``T_{-4:4}`` (D^l) at each step budget,
with the full run's recipe otherwise, and scores them on the full run's validation drives.
The test drives are not read.

What it decides: a budget goes into the full run only if it fits the run's 90-minute floor
on 2 cores and, on every probed world, the oracle's room and the teacher's lead over the
supervised model are clearly larger than at 480 steps.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from statistics import fmean
from typing import Any

import torch

from bench.detection import (
    FULL,
    RESULTS,
    Job,
    Scale,
    all_refs,
    cell,
    cpu_seconds,
    ensure_data,
    in_processes,
    train_config,
    val_score,
)
from bench.detection_background import ensure_trained
from models.atomic import atomic_write_text
from models.checkpoint import load_checkpoint
from models.detection_inference import DetectionPredictor
from models.detection_training import box_split
from models.sequence import find_sequences

TEACHER = 4
# the three models every variant trains, in the order the tables list them
MODELS = ("supervised", f"teacher_{TEACHER}", "oracle")


def seeded(name: str, seed: int) -> str:
    """A probe model's job name at replicate ``seed``: the first keeps the plain name, so
    models trained before probes had replicates are reused."""
    return name if seed == 0 else f"{name}-s{seed}"


def probe(
    variants: list[tuple[str, Scale, Path]], world_seed: int, workers: int, seeds: int = 1
) -> dict[str, dict[str, Any]]:
    """For each variant ``(key, scale, work)``: train the three models of ``scale`` on
    ``world_seed`` (data and models under ``work``) ``seeds`` times (replicate ``s``: the
    teacher with training seed ``s + 1``, the others with ``s``) and score them on its
    validation drives; ``{key: {model: scores, "room": ..., "teacher_lead": ...}}``, each
    score the mean over the replicates, ``"by_seed"`` each one's. Every variant's trainings
    share one pool, and so do the scorings; a model whose checkpoint is already in ``work``
    with the same config and frames is reused."""
    jobs, keys = [], []
    for key, scale, work in variants:
        p = scale.student_past
        data = ensure_data(work / "data", scale, world_seed)
        labeled, _, _ = box_split(find_sequences(data["train"]), scale.labeled_fraction)
        for s in range(seeds):
            for name, cfg, refs in (
                (f"teacher_{TEACHER}", train_config(scale, TEACHER, TEACHER, s + 1), labeled),
                ("supervised", train_config(scale, p, 0, s), labeled),
                ("oracle", train_config(scale, p, 0, s), all_refs(data["train"])),
            ):
                jobs.append(Job(seeded(f"w{world_seed}-{key}-{name}", s), cfg, refs, work,
                                None))  # fmt: skip
                keys.append((key, name, (scale.extent, data["val"])))
    doc: dict[str, Any] = {"training": {}}
    # the teachers (the longest) first, so that two workers stay busy to the end
    ensure_trained(sorted(jobs, key=lambda j: "teacher" not in j.name), workers, doc)
    saved = [(j.work / "models" / f"{j.name}.pt", *k[2]) for j, k in zip(jobs, keys, strict=True)]
    scored = in_processes(score_job, saved, workers)
    runs: dict[str, dict[str, list[dict[str, Any]]]] = {}
    for job, (key, name, _), (res, loss) in zip(jobs, keys, scored, strict=True):
        runs.setdefault(key, {}).setdefault(name, []).append({
            "val_av2_map": res["av2_map"],
            "val_av2_ap": res["av2_ap"],
            "frames": len(job.refs),
            "final_loss": loss[-1],
            "epochs": len(loss),
            "seconds": doc["training"].get(job.name, {}).get("seconds"),  # None: reused
        })  # fmt: skip
    out: dict[str, dict[str, Any]] = {
        key: {name: pooled(reps) for name, reps in row.items()} for key, row in runs.items()
    }
    for row in out.values():
        m = {k: v["val_av2_map"] or 0.0 for k, v in row.items()}
        row["room"] = m["oracle"] - m["supervised"]
        row["teacher_lead"] = m[f"teacher_{TEACHER}"] - m["supervised"]
        if seeds > 1:  # replicate s's teacher against replicate s's supervised model
            t, sup = (row[k]["by_seed"] for k in (f"teacher_{TEACHER}", "supervised"))
            row["lead_by_seed"] = [(a["val_av2_map"] or 0.0) - (b["val_av2_map"] or 0.0)
                                   for a, b in zip(t, sup, strict=True)]  # fmt: skip
    return out


def score_job(args: tuple[Path, float, Path]) -> tuple[dict[str, Any], list[float]]:
    """A saved model's :func:`val_score` on the validation drives and its loss per epoch
    (``(checkpoint, extent, val)``; a worker process's job)."""
    path, extent, val = args
    torch.set_num_threads(1)
    ckpt = load_checkpoint(path)
    return val_score(DetectionPredictor(ckpt, "cpu"), val, extent), ckpt.metrics["loss"]


def pooled(reps: list[dict[str, Any]]) -> dict[str, Any]:
    """One model's replicates as one: the mean mAP, per-class AP and final loss; the
    first's frames and epochs; ``seconds`` None if any was reused; ``"by_seed"`` (two or
    more replicates) the replicates themselves."""
    if len(reps) == 1:
        return reps[0]
    first = reps[0]
    # a class absent from the validation drives has no AP in any replicate
    per_class = {c: None if all(r["val_av2_ap"][c] is None for r in reps)
                 else fmean(r["val_av2_ap"][c] or 0.0 for r in reps)
                 for c in first["val_av2_ap"]}  # fmt: skip
    secs = [r["seconds"] for r in reps]
    return {"val_av2_map": fmean(r["val_av2_map"] or 0.0 for r in reps),
            "val_av2_ap": per_class, "frames": first["frames"],
            "final_loss": fmean(r["final_loss"] for r in reps), "epochs": first["epochs"],
            "seconds": None if None in secs else sum(secs), "by_seed": reps}  # fmt: skip


# The columns of a teacher-lead table row (:func:`lead_cells`).
LEAD_HEADER = (
    "supervised S_{-5:0} | teacher T_{-4:4} | oracle | room | teacher lead | lead / room |"
)


def lead_cells(row: dict[str, Any]) -> str:
    """One :func:`probe` row's :data:`LEAD_HEADER` cells (validation Argoverse mAP)."""
    share = row["teacher_lead"] / row["room"] if row["room"] > 0 else float("nan")
    m = {k: row[k]["val_av2_map"] or 0.0 for k in MODELS}
    return (f"{m['supervised']:.3f} | {m[f'teacher_{TEACHER}']:.3f} | {m['oracle']:.3f} | "
            f"{row['room']:+.3f} | {row['teacher_lead']:+.3f} | {share:.2f} |")  # fmt: skip


def class_lines(rows: dict[str, dict[str, Any]], label: Callable[[str], str]) -> list[str]:
    """Every :func:`probe` model's per-class AP and final loss, as list items headed
    ``label(key)``."""
    lines = ["", "Per class (Argoverse AP: Car / Truck / Pedestrian / Cyclist; final loss):", ""]
    for key, row in rows.items():
        for name in MODELS:
            m = row[name]
            per = " / ".join(cell(v) for v in m["val_av2_ap"].values())
            lines.append(f"- {label(key)}, {name}: {per}; loss {m['final_loss']:.3f}")
    return lines


def lead_head(
    doc: dict[str, Any], rows: dict[str, dict[str, Any]], title: str, command: str, world: str,
    first: list[str],
) -> list[str]:  # fmt: skip
    """A lead probe's markdown down to its table's first row: the title, the command, the
    world, the sizes and the cost, and the header with the ``first`` columns before
    :data:`LEAD_HEADER`'s."""
    n = doc.get("seeds", 1)
    seeds = "one seed per model" if n == 1 else f"{n} seeds per model (their means)"
    return [f"# {title}", "",
            f"`{command}`: {world}, {doc.get('val_drives', FULL.val_sequences)} validation "
            f"drives, {doc['steps']} steps, {seeds}; {doc['minutes']:.1f} min on "
            f"{doc['workers']} workers "
            f"({doc['cpu_seconds']:.0f} CPU-s; {reused(rows)} models reused, trained by an "
            "earlier invocation on the same folder).", "",
            f"| {' | '.join(first)} | {LEAD_HEADER}", "|---" * (len(first) + 6) + "|"]  # fmt: skip


def reused(rows: dict[str, dict[str, Any]]) -> int:
    """How many of :func:`probe`'s models (replicates counted apart) were reused, not
    trained by this invocation."""
    return sum(r.get("seconds", 0) is None
               for row in rows.values() for m in row.values() if isinstance(m, dict)
               for r in m.get("by_seed", [m]))  # fmt: skip


def seed_lines(rows: dict[str, dict[str, Any]], label: Callable[[str], str]) -> list[str]:
    """Each replicated :func:`probe` row's models and teacher lead per replicate, as list
    items headed ``label(key)`` (none for rows of one replicate)."""
    lines = []
    for key, row in rows.items():
        if "lead_by_seed" not in row:
            continue
        per = "; ".join(f"{name} " + " / ".join(f"{r['val_av2_map'] or 0.0:.3f}"
                                                for r in row[name]["by_seed"])
                        for name in MODELS)  # fmt: skip
        leads = " / ".join(f"{x:+.3f}" for x in row["lead_by_seed"])
        lines.append(f"- {label(key)}: {per}; teacher lead {leads}")
    return (
        ["", "Per replicate (validation mAP, replicate 1 / 2 / ...):", "", *lines] if lines else []
    )


def probe_world(world_seed: int, budgets: list[int], work: Path, workers: int) -> dict[str, Any]:
    """The three models at each step budget on ``world_seed``, the full run's drives."""
    by_steps = probe([(str(n), replace(FULL, steps=n), work) for n in budgets], world_seed,
                     workers)  # fmt: skip
    first = next(iter(by_steps.values()))
    return {"labeled_frames": first["supervised"]["frames"],
            "training_frames": first["oracle"]["frames"], "by_steps": by_steps}  # fmt: skip


def markdown(doc: dict[str, Any]) -> str:
    lines = [
        "# Detection budget probe (validation drives)",
        "",
        f"`python -m bench.detection_budget`: {FULL.val_sequences} validation drives per world, "
        f"one seed per model, {doc['minutes']:.1f} min on {doc['workers']} workers.",
        "",
        "| world | steps | supervised | oracle | teacher T_{-4:4} | room | teacher lead | "
        "oracle epochs / final loss |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for w, world in doc["worlds"].items():
        for steps, row in world["by_steps"].items():
            o = row["oracle"]
            lines.append(
                f"| {w} | {steps} | {row['supervised']['val_av2_map']:.3f} | "
                f"{o['val_av2_map']:.3f} | {row[f'teacher_{TEACHER}']['val_av2_map']:.3f} | "
                f"{row['room']:+.3f} | {row['teacher_lead']:+.3f} | "
                f"{o['epochs']} / {o['final_loss']:.2f} |"
            )
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--world-seeds", type=int, nargs="+", default=[7, 8])
    ap.add_argument("--steps", type=int, nargs="+", default=[480, 960])
    ap.add_argument("--work", type=Path, default=Path("bench") / "cache" / "detection-budget")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    worlds = {str(w): probe_world(w, args.steps, args.work, args.workers)
              for w in args.world_seeds}  # fmt: skip
    doc = {"scale": FULL.name, "val_drives": FULL.val_sequences, "workers": args.workers,
           "minutes": (time.perf_counter() - t0) / 60, "load_1min_end": os.getloadavg()[0],
           "cpu_seconds": cpu_seconds(),
           "worlds": worlds}  # fmt: skip
    RESULTS.mkdir(parents=True, exist_ok=True)
    atomic_write_text(RESULTS / "detection-budget.json", json.dumps(doc, indent=2) + "\n")
    atomic_write_text(RESULTS / "detection-budget.md", markdown(doc))
    print(markdown(doc))


if __name__ == "__main__":
    main()
