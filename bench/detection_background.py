"""``python -m bench.detection_background [--world-seed N] [--weights 1 0.3 0.1 0]
[--decode-scores 0.1 0.03]``: how much should a detection student trust the background of
its pseudo-labeled frames? A probe on validation drives only
(``bench/results/detection-background[-decode][-world-N].{json,md}``).

The kept pseudo-boxes find about 15 % of the objects, so most objects of a pseudo-labeled
frame are background in its target. Two levers act on that background:

- ``TrainConfig.pseudo_background_weight`` below 1 trusts all of it less;
- a teachers' decode score below ``DECODE_SCORE`` (0.1) turns their fainter detections into
  clusters, which the concordance keeps when ``c >= theta`` and otherwise marks don't care,
  so the student is no longer told that a faintly seen object is background.

The probe runs the detection benchmark's protocol up to its students (its data, teachers,
validation choices and concordance pseudo-labels of D^u; theta and lambda are chosen again
on validation for each decode score, with the teachers decoding at it), trains one
concordance student per (decode score, weight) (the benchmark's first seed) and scores each
on the validation drives as the benchmark scores its test drives (Argoverse mAP within the
grid, per class). The test drives are not read. What it decides: the settings the full
benchmark uses (``bench.detection.FULL``).

Models already in ``--work`` with the same training config and frames are reused, and so are
pseudo-labels made with the same theta, lambda and decode score: the benchmark's work folder
(the default) holds the same teachers.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import torch

from bench.detection import (
    FULL,
    RESULTS,
    Job,
    PseudoLabelJob,
    all_refs,
    background_jobs,
    cell,
    choose_on_validation,
    cpu_seconds,
    ensure_data,
    experiment,
    fit_all,
    probe_parser,
    pseudo_label_job,
    student_refs,
    teacher_jobs,
    theta_words,
    used_theta,
    validation_scores,
    work_folder,
)
from bench.world import DEFAULT_WORLD_SEED
from models.atomic import atomic_write_text
from models.checkpoint import load_checkpoint
from models.detection_inference import DetectionPredictor
from models.detection_training import box_split
from models.networks.detection_head import DECODE_SCORE
from models.sequence import find_sequences
from models.training import TrainConfig

WEIGHTS = (1.0, 0.3, 0.1, 0.0)


def trained(job: Job) -> bool:
    """Whether ``job``'s checkpoint exists with its training config and frames."""
    path = job.work / "models" / f"{job.name}.pt"
    if not path.is_file():
        return False
    ckpt = load_checkpoint(path)
    # validated first: a checkpoint saved before a config field with a default was added
    # (one that keeps the old behaviour) has the same config
    saved = TrainConfig.model_validate(ckpt.train_config).model_dump(mode="json")
    return saved == job.cfg.model_dump(mode="json") and ckpt.split == {
        "train": [r.to_json() for r in job.refs]
    }


def ensure_trained(jobs: list[Job], workers: int, doc: dict[str, Any]) -> None:
    """Train the jobs whose checkpoints are missing or stale; record which were reused."""
    todo = [j for j in jobs if not trained(j)]
    doc.setdefault("reused", []).extend(j.name for j in jobs if j not in todo)
    fit_all(todo, workers, doc)


def decode_tag(decode: float) -> str:
    """The suffix of the pseudo-label folder and student names made at ``decode``: none at
    the default, so those are the benchmark's own."""
    return "" if decode == DECODE_SCORE else f"-decode-{decode:g}"


def pseudo_labels(
    decode: float, teachers_jobs: list[Job], data: dict[str, Path],
    unlabeled: dict[Path, list[int]], work: Path, extent: float, per_class: bool,
) -> tuple[dict[str, Any], Path, dict[str, Any]]:  # fmt: skip
    """The concordance's validation choice with the teachers decoding at ``decode`` (theta
    per class or not), the folder of its pseudo-labels of D^u (made unless already there)
    and their manifest."""
    paths = [work / "models" / f"{j.name}.pt" for j in teachers_jobs]
    teachers = [DetectionPredictor.load(p, "cpu", decode) for p in paths]
    c = choose_on_validation(teachers[:-1], teachers[-1], data["val"], extent,
                             per_class)["concordance"]  # fmt: skip
    theta = used_theta(c, tuple(teachers[0].classes))
    pl = work / "pl" / f"concordance{decode_tag(decode)}"
    manifest = pl / "manifest.json"
    made = json.loads(manifest.read_text()) if manifest.is_file() else {}
    as_written = list(theta) if isinstance(theta, tuple) else theta
    wanted = (as_written, c["lambda"], [decode] * (len(paths) - 1))
    if (made.get("theta"), made.get("lambda"), made.get("decode_scores")) != wanted:
        job = PseudoLabelJob("concordance", paths[:-1], unlabeled, pl, c["lambda"], theta,
                             extent, decode)  # fmt: skip
        made, _ = pseudo_label_job(job)
    return c, pl, made


def probe(
    world_seed: int, weights: tuple[float, ...], decodes: tuple[float, ...], work: Path,
    workers: int,
) -> dict[str, Any]:  # fmt: skip
    scale = replace(experiment(FULL, world_seed, None)[0], background_weights=weights)
    data = ensure_data(work / "data", scale, world_seed)
    labeled, split, _ = box_split(find_sequences(data["train"]), scale.labeled_fraction)
    unlabeled = {Path(k): v for k, v in split["unlabeled"].items()}
    val = all_refs(data["val"])
    doc: dict[str, Any] = {"training": {}}
    teachers_jobs = teacher_jobs(scale, labeled, work, None, val)
    ensure_trained(teachers_jobs, workers, doc)
    rows: list[dict[str, Any]] = []
    jobs: list[Job] = []
    for decode in decodes:
        c, pl, made = pseudo_labels(decode, teachers_jobs, data, unlabeled, work, scale.extent,
                                    scale.theta_per_class)  # fmt: skip
        counts = made["counts"]
        theta = used_theta(c, tuple(made["classes"]))
        for w, job in zip(weights, background_jobs(
                scale, student_refs(labeled, unlabeled, pl, theta), work,
                decode_tag(decode)), strict=True):  # fmt: skip
            rows.append({"decode_score": decode, "weight": w, "theta": c["theta"],
                         "lambda": c["lambda"], "val_pl_f1": c["f1"],
                         "clusters_per_frame": counts["boxes"] / counts["frames"],
                         "kept_per_frame": counts["kept"] / counts["frames"],
                         "job": job.name})  # fmt: skip
            jobs.append(job)
    # every candidate's student at once, so the workers stay busy across decode scores
    ensure_trained(jobs, workers, doc)
    scores = validation_scores(work, jobs, data["val"], scale.extent)
    for row in rows:
        s = scores[row["job"]]
        loss = load_checkpoint(work / "models" / f"{row['job']}.pt").metrics["loss"]
        row.update(val_av2_map=s["av2_map"], val_av2_ap=s["av2_ap"],
                   val_av2_vehicle_ap=s["av2_vehicle_ap"], final_loss=loss[-1])  # fmt: skip
    # highest validation mAP; ties to the larger weight, then the larger decode score (the
    # recipe of human-labeled frames and the benchmark's default)
    best = max(rows, key=lambda r: (r["val_av2_map"] or 0.0, r["weight"], r["decode_score"]))
    return {"world_seed": world_seed, "rows": rows,
            "chosen": {"weight": best["weight"], "decode_score": best["decode_score"]},
            "reused": doc.get("reused", []), "trained": doc["training"]}  # fmt: skip


def markdown(doc: dict[str, Any]) -> str:
    classes = list(doc["rows"][0]["val_av2_ap"])
    lines = [
        "# Detection: how much a student trusts its pseudo-labeled frames' background "
        "(validation)",
        "",
        f"`{doc['command']}`: world seed {doc['world_seed']}, one concordance student (seed 0) "
        "per teachers' decode score and background weight; theta and lambda chosen on "
        "validation for each decode score; every student scored on "
        f"{FULL.val_sequences} validation drives (boxes within {FULL.extent:g} m); "
        f"{doc['minutes']:.1f} min, {len(doc['reused'])} models reused from the work folder.",
        "",
        "| decode score | weight | theta / lambda | clusters / kept per frame | Argoverse mAP | "
        "vehicle AP | " + " | ".join(classes) + " | final loss |",
        "|---" * (len(classes) + 7) + "|",
    ]  # fmt: skip

    for r in doc["rows"]:
        per = " | ".join(cell(r["val_av2_ap"][c]) for c in classes)
        lines.append(f"| {r['decode_score']:g} | {r['weight']:g} | {theta_words(r['theta'])} / "
                     f"{r['lambda']:g} | {r['clusters_per_frame']:.1f} / "
                     f"{r['kept_per_frame']:.1f} | {cell(r['val_av2_map'])} | "
                     f"{cell(r['val_av2_vehicle_ap'])} | {per} | "
                     f"{r['final_loss']:.3f} |")  # fmt: skip
    ch = doc["chosen"]
    lines += ["", "Chosen (highest validation mAP; ties to the larger weight, then the larger "
              f"decode score): decode score {ch['decode_score']:g}, "
              f"weight {ch['weight']:g}."]  # fmt: skip
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = probe_parser(__doc__.splitlines()[0])
    ap.add_argument("--weights", type=float, nargs="+", default=list(WEIGHTS))
    ap.add_argument("--decode-scores", type=float, nargs="+", default=[DECODE_SCORE])
    args = ap.parse_args()
    torch.set_num_threads(1)
    work = work_folder(args.world_seed, args.work)
    t0 = time.perf_counter()
    decodes = tuple(args.decode_scores)
    doc = probe(args.world_seed, tuple(args.weights), decodes, work, args.workers)
    weights = " ".join(f"{w:g}" for w in args.weights)
    scores = " ".join(f"{d:g}" for d in decodes)
    doc.update(minutes=(time.perf_counter() - t0) / 60, load_1min_end=os.getloadavg()[0],
               cpu_seconds=cpu_seconds(),
               command=f"python -m bench.detection_background --world-seed {args.world_seed} "
               f"--weights {weights} --decode-scores {scores}")  # fmt: skip
    name = "detection-background"
    if decodes != (DECODE_SCORE,):
        name += "-decode"
    if args.world_seed != DEFAULT_WORLD_SEED:
        name += f"-world-{args.world_seed}"
    atomic_write_text(RESULTS / f"{name}.json", json.dumps(doc, indent=2) + "\n")
    atomic_write_text(RESULTS / f"{name}.md", markdown(doc))
    print(markdown(doc))


if __name__ == "__main__":
    main()
