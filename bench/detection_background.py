"""``python -m bench.detection_background [--world-seed N] [--weights 1 0.3 0.1 0]``: how much
should a detection student trust the background of its pseudo-labeled frames? A probe on
validation drives only (``bench/results/detection-background.{json,md}``).

The kept pseudo-boxes find about 15 % of the objects, so most objects of a pseudo-labeled
frame are background in its target. ``TrainConfig.pseudo_background_weight`` below 1 trusts
that background less. The probe runs the detection benchmark's protocol up to its students
(its data, teachers, validation choices and concordance pseudo-labels of D^u), trains one
concordance student per weight (the benchmark's first seed) and scores each on the
validation drives as the benchmark scores its test drives (Argoverse mAP within the grid, per
class). The test drives are not read. What it decides: the weight the full benchmark uses
(``bench.detection.FULL.background_weights``).

Models already in ``--work`` with the same training config and frames are reused, and so are
pseudo-labels made with the same theta and lambda: the benchmark's work folder (the default)
holds the same teachers.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import torch

from bench.detection import (
    FULL,
    RESULTS,
    Job,
    all_refs,
    background_jobs,
    choose_on_validation,
    ensure_data,
    experiment,
    fit_all,
    load_model,
    pick_background,
    pseudo_label_job,
    student_refs,
    teacher_jobs,
    validation_scores,
)
from bench.world import DEFAULT_WORLD_SEED
from models.atomic import atomic_write_text
from models.checkpoint import load_checkpoint
from models.detection_training import box_split
from models.sequence import find_sequences

WEIGHTS = (1.0, 0.3, 0.1, 0.0)


def trained(job: Job) -> bool:
    """Whether ``job``'s checkpoint exists with its training config and frames."""
    path = job.work / "models" / f"{job.name}.pt"
    if not path.is_file():
        return False
    ckpt = load_checkpoint(path)
    return ckpt.train_config == job.cfg.model_dump(mode="json") and ckpt.split == {
        "train": [r.to_json() for r in job.refs]
    }


def ensure_trained(jobs: list[Job], workers: int, doc: dict[str, Any]) -> None:
    """Train the jobs whose checkpoints are missing or stale; record which were reused."""
    todo = [j for j in jobs if not trained(j)]
    doc.setdefault("reused", []).extend(j.name for j in jobs if j not in todo)
    fit_all(todo, workers, doc)


def probe(world_seed: int, weights: tuple[float, ...], work: Path, workers: int) -> dict[str, Any]:
    scale = replace(experiment(FULL, world_seed, None)[0], background_weights=weights)
    data = ensure_data(work / "data", scale, world_seed)
    labeled, split, _ = box_split(find_sequences(data["train"]), scale.labeled_fraction)
    unlabeled = {Path(k): v for k, v in split["unlabeled"].items()}
    val = all_refs(data["val"])
    doc: dict[str, Any] = {"training": {}}
    teachers_jobs = teacher_jobs(scale, labeled, work, None, val)
    ensure_trained(teachers_jobs, workers, doc)
    teachers = [load_model(work, j.name) for j in teachers_jobs]
    choice = choose_on_validation(teachers[:-1], teachers[-1], data["val"], scale.extent)
    c = choice["concordance"]
    pl = work / "pl" / "concordance"
    manifest = pl / "manifest.json"
    made = json.loads(manifest.read_text()) if manifest.is_file() else {}
    if (made.get("theta"), made.get("lambda")) != (c["theta"], c["lambda"]):
        paths = [work / "models" / f"{j.name}.pt" for j in teachers_jobs[:-1]]
        pseudo_label_job(("concordance", paths, unlabeled, pl, c["lambda"], c["theta"],
                          scale.extent))  # fmt: skip
    jobs = background_jobs(scale, student_refs(labeled, unlabeled, pl, c["theta"]), work)
    ensure_trained(jobs, workers, doc)
    scores = validation_scores(work, jobs, data["val"], scale.extent)
    by_weight = {}
    for w, job in zip(weights, jobs, strict=True):
        s = scores[job.name]
        loss = load_checkpoint(work / "models" / f"{job.name}.pt").metrics["loss"]
        by_weight[f"{w:g}"] = {
            "val_av2_map": s["av2_map"],
            "val_av2_ap": s["av2_ap"],
            "val_av2_vehicle_ap": s["av2_vehicle_ap"],
            "final_loss": loss[-1],
        }
    chosen = pick_background(
        {w: scores[j.name]["av2_map"] for w, j in zip(weights, jobs, strict=True)}
    )
    return {"world_seed": world_seed, "theta": c["theta"], "lambda": c["lambda"],
            "by_weight": by_weight, "chosen": chosen, "reused": doc.get("reused", []),
            "trained": doc["training"]}  # fmt: skip


def markdown(doc: dict[str, Any]) -> str:
    classes = list(next(iter(doc["by_weight"].values()))["val_av2_ap"])
    lines = [
        "# Detection: the students' background weight in pseudo-labeled frames (validation)",
        "",
        f"`{doc['command']}`: world seed {doc['world_seed']}, one concordance student per "
        f"weight (seed 0, pseudo-labels at theta {doc['theta']:g}, lambda {doc['lambda']:g}), "
        f"scored on {FULL.val_sequences} validation drives (boxes within {FULL.extent:g} m); "
        f"{doc['minutes']:.1f} min, {len(doc['reused'])} models reused from the work folder.",
        "",
        "| weight | Argoverse mAP | vehicle AP | "
        + " | ".join(classes) + " | final loss |",
        "|---" * (len(classes) + 4) + "|",
    ]  # fmt: skip

    def f(x: float | None) -> str:
        return "-" if x is None else f"{x:.3f}"

    for w, row in doc["by_weight"].items():
        per = " | ".join(f(row["val_av2_ap"][c]) for c in classes)
        lines.append(f"| {w} | {f(row['val_av2_map'])} | {f(row['val_av2_vehicle_ap'])} | "
                     f"{per} | {row['final_loss']:.3f} |")  # fmt: skip
    lines += ["", f"Chosen (highest validation mAP, ties to the larger weight): {doc['chosen']:g}."]
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--world-seed", type=int, default=DEFAULT_WORLD_SEED)
    ap.add_argument("--weights", type=float, nargs="+", default=list(WEIGHTS))
    ap.add_argument("--work", type=Path, default=None, help="default: the benchmark's")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(1)
    scale, _ = experiment(FULL, args.world_seed, None)
    work = args.work or Path("bench") / "cache" / scale.name
    t0 = time.perf_counter()
    doc = probe(args.world_seed, tuple(args.weights), work, args.workers)
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(
        resource.RUSAGE_CHILDREN)  # fmt: skip
    weights = " ".join(f"{w:g}" for w in args.weights)
    doc.update(minutes=(time.perf_counter() - t0) / 60, load_1min_end=os.getloadavg()[0],
               cpu_seconds=me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime,
               command=f"python -m bench.detection_background --world-seed {args.world_seed} "
               f"--weights {weights}")  # fmt: skip
    name = "detection-background"
    if args.world_seed != DEFAULT_WORLD_SEED:
        name += f"-world-{args.world_seed}"
    atomic_write_text(RESULTS / f"{name}.json", json.dumps(doc, indent=2) + "\n")
    atomic_write_text(RESULTS / f"{name}.md", markdown(doc))
    print(markdown(doc))


if __name__ == "__main__":
    main()
