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


def probe(
    variants: list[tuple[str, Scale, Path]], world_seed: int, workers: int
) -> dict[str, dict[str, Any]]:
    """For each variant ``(key, scale, work)``: train the three models of ``scale`` on
    ``world_seed`` (data and models under ``work``) and score them on its validation
    drives; ``{key: {model: scores, "room": ..., "teacher_lead": ...}}``. Every variant's
    trainings share one pool; a model whose checkpoint is already in ``work`` with the same
    config and frames is reused."""
    jobs, keys = [], []
    for key, scale, work in variants:
        p = scale.student_past
        data = ensure_data(work / "data", scale, world_seed)
        labeled, _, _ = box_split(find_sequences(data["train"]), scale.labeled_fraction)
        for name, cfg, refs in (
            (f"teacher_{TEACHER}", train_config(scale, TEACHER, TEACHER, 1), labeled),
            ("supervised", train_config(scale, p, 0, 0), labeled),
            ("oracle", train_config(scale, p, 0, 0), all_refs(data["train"])),
        ):
            jobs.append(Job(f"w{world_seed}-{key}-{name}", cfg, refs, work, None))
            keys.append((key, name, scale.extent, data["val"]))
    doc: dict[str, Any] = {"training": {}}
    # the teachers (the longest) first, so that two workers stay busy to the end
    ensure_trained(sorted(jobs, key=lambda j: "teacher" not in j.name), workers, doc)
    out: dict[str, dict[str, Any]] = {}
    for job, (key, name, extent, val) in zip(jobs, keys, strict=True):
        ckpt = load_checkpoint(job.work / "models" / f"{job.name}.pt")
        res = val_score(DetectionPredictor(ckpt, "cpu"), val, extent)
        loss = ckpt.metrics["loss"]
        out.setdefault(key, {})[name] = {
            "val_av2_map": res["av2_map"],
            "val_av2_ap": res["av2_ap"],
            "frames": len(job.refs),
            "final_loss": loss[-1],
            "epochs": len(loss),
            "seconds": doc["training"].get(job.name, {}).get("seconds"),  # None: reused
        }
    for row in out.values():
        m = {k: v["val_av2_map"] or 0.0 for k, v in row.items()}
        row["room"] = m["oracle"] - m["supervised"]
        row["teacher_lead"] = m[f"teacher_{TEACHER}"] - m["supervised"]
    return out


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
    return [f"# {title}", "",
            f"`{command}`: {world}, {FULL.val_sequences} validation drives, {doc['steps']} "
            f"steps, one seed per model; {doc['minutes']:.1f} min on {doc['workers']} workers "
            f"({doc['cpu_seconds']:.0f} CPU-s; {reused(rows)} models reused, trained by an "
            "earlier invocation on the same folder).", "",
            f"| {' | '.join(first)} | {LEAD_HEADER}", "|---" * (len(first) + 6) + "|"]  # fmt: skip


def reused(rows: dict[str, dict[str, Any]]) -> int:
    """How many of :func:`probe`'s models were reused, not trained by this invocation."""
    return sum(isinstance(m, dict) and m.get("seconds", 0) is None
               for row in rows.values() for m in row.values())  # fmt: skip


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
