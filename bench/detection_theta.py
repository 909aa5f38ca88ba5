"""``python -m bench.detection_theta [--world-seed N]``: box pseudo-labels kept by one theta
per class or by one theta for all classes? A probe on validation drives only
(``bench/results/detection-theta[-world-N].{json,md}``).

The detection benchmark can choose theta per class (``Scale.theta_per_class``: each
class's best F1 of its kept pseudo-boxes on the validation drives). This probe asks whether
that helps the students, on the benchmark's own drives, models and recipe: for each method
(concordance, CT, ensemble) it trains the seed-0 student on the pseudo-labels kept by the
per-class thetas, one on those kept by the one-theta choice, and one on per-class thetas
each chosen among those whose kept boxes are right at least half the time (``PRECISE``; all
chosen on validation by ``bench.detection.choose_on_validation``), and scores them, with
the supervised model beside them, on the validation drives as the test drives are scored.
The test drives are not read. Models already in the work folder with the same config and
frames are reused (a finished ``bench.detection`` run leaves the teachers, the supervised
model and, with per-class theta, its students); the rest are trained.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

import torch

from bench.detection import (
    FULL,
    METHODS,
    Job,
    PseudoLabelJob,
    all_refs,
    cell,
    choose_on_validation,
    cpu_seconds,
    ensure_data,
    experiment,
    in_processes,
    load_model,
    probe_parser,
    pseudo_label_job,
    student_refs,
    teacher_jobs,
    theta_words,
    train_config,
    used_theta,
    validation_scores,
    work_folder,
    write_probe,
)
from bench.detection_background import ensure_trained
from models.detection_training import box_split
from models.sequence import find_sequences

MODES = ("per_class", "one_theta", "per_class_precise")
# per_class_precise: each class's theta among those whose kept boxes are right more often
# than wrong on validation (none of the class kept if no theta gets there)
PRECISE = 0.5
TAGS = {"per_class": "", "one_theta": "-one-theta", "per_class_precise": "-precise"}


def probe(world_seed: int, work: Path, workers: int) -> dict[str, Any]:
    scale, _ = experiment(FULL, world_seed, None)
    data = ensure_data(work / "data", scale, world_seed)
    labeled, split, _ = box_split(find_sequences(data["train"]), scale.labeled_fraction)
    unlabeled = {Path(k): v for k, v in split["unlabeled"].items()}
    doc: dict[str, Any] = {"world_seed": world_seed, "training": {}}
    teachers_jobs = teacher_jobs(scale, labeled, work, None, all_refs(data["val"]))
    ensure_trained(teachers_jobs, workers, doc)
    wide = scale.ranges[-1]
    teachers = [load_model(work, f"teacher-{n}") for n in scale.ranges]
    classes = tuple(teachers[0].classes)
    twin = load_model(work, f"teacher-{wide}-seed2")
    choice = choose_on_validation(teachers, twin, data["val"], scale.extent, per_class=True)
    precise = choose_on_validation(teachers, twin, data["val"], scale.extent, per_class=True,
                                   min_precision=PRECISE)  # fmt: skip
    paths = {j.name: work / "models" / f"{j.name}.pt" for j in teachers_jobs}
    names = [f"teacher-{n}" for n in scale.ranges]
    sources = {"concordance": names, "ct": names,
               "ensemble": [names[-1], f"teacher-{wide}-seed2"]}  # fmt: skip
    chosen = {"per_class": choice, "per_class_precise": precise}
    picked = {(m, mode): chosen[mode][m] if mode in chosen else choice[m]["global"]
              for m in METHODS for mode in MODES}  # fmt: skip
    folder = {(m, mode): work / "pl" / f"{m}{TAGS[mode]}" for m, mode in picked}
    todo = [(m, mode) for (m, mode), c in picked.items() if not _made(folder[m, mode], c, classes)]
    pl_jobs = [PseudoLabelJob(m, [paths[n] for n in sources[m]], unlabeled, folder[m, mode],
                              picked[m, mode]["lambda"], used_theta(picked[m, mode], classes),
                              scale.extent) for m, mode in todo]  # fmt: skip
    in_processes(pseudo_label_job, pl_jobs, workers)
    p, seed = scale.student_past, scale.seeds[0]
    background = scale.background_weights[0]
    jobs = {("supervised", "-"): Job(f"supervised-s{seed}", train_config(scale, p, 0, seed),
                                     labeled, work, None)}  # fmt: skip
    for (m, mode), c in picked.items():
        refs = student_refs(labeled, unlabeled, folder[m, mode], used_theta(c, classes))
        cfg = train_config(scale, p, 0, seed, student=True, background=background)
        jobs[m, mode] = Job(f"student-{m}{TAGS[mode]}-s{seed}", cfg, refs, work, None)
    ensure_trained(list(jobs.values()), workers, doc)
    scores = validation_scores(work, list(jobs.values()), data["val"], scale.extent)
    rows = []
    for (m, mode), job in jobs.items():
        c = picked.get((m, mode), {})
        s = scores[job.name]
        rows.append({"method": m, "theta_mode": mode, "model": job.name,
                     "theta": c.get("theta"), "lambda": c.get("lambda"),
                     "val_pl_class_mean_f1": c.get("class_mean_f1"),
                     "val_av2_map": s["av2_map"], "val_av2_ap": s["av2_ap"],
                     "val_av2_vehicle_ap": s["av2_vehicle_ap"]})  # fmt: skip
    doc.update(choice={m: choice[m] for m in METHODS},
               choice_precise={m: precise[m] for m in METHODS}, min_precision=PRECISE,
               rows=rows, val_drives=scale.val_sequences)  # fmt: skip
    return doc


def _made(folder: Path, c: dict[str, Any], classes: tuple[str, ...]) -> bool:
    """Whether ``folder`` already holds pseudo-labels made with the choice ``c``."""
    manifest = folder / "manifest.json"
    if not manifest.is_file():
        return False
    made = json.loads(manifest.read_text())
    theta = used_theta(c, classes)
    return (made.get("theta"), made.get("lambda")) == (
        list(theta) if isinstance(theta, tuple) else theta, c["lambda"])  # fmt: skip


def markdown(doc: dict[str, Any]) -> str:
    classes = list(doc["rows"][0]["val_av2_ap"])
    lines = [
        f"# Detection: one theta per class or one for all (validation, world seed "
        f"{doc['world_seed']})", "",
        f"`{doc['command']}`: seed-0 students of each method on the pseudo-labels kept by "
        "each choice of theta (each chosen on validation), scored on "
        f"{doc['val_drives']} validation drives; {doc['minutes']:.1f} min, "
        f"{len(doc['reused'])} models reused from the work folder.", "",
        "| method | choice | theta | lambda | val PL class-mean F1 | Argoverse mAP | "
        "vehicle AP | " + " | ".join(classes) + " |",
        "|---" * (len(classes) + 7) + "|",
    ]  # fmt: skip

    for r in doc["rows"]:
        theta = "-" if r["theta"] is None else theta_words(r["theta"])
        lam = "-" if r["lambda"] is None else f"{r['lambda']:g}"
        per = " | ".join(cell(r["val_av2_ap"][c]) for c in classes)
        lines.append(f"| {r['method']} | {r['theta_mode'].replace('_', ' ')} | {theta} | "
                     f"{lam} | {cell(r['val_pl_class_mean_f1'])} | "
                     f"{cell(r['val_av2_map'])} | "
                     f"{cell(r['val_av2_vehicle_ap'])} | {per} |")  # fmt: skip
    return "\n".join(lines) + "\n"


def main() -> None:
    args = probe_parser(__doc__.splitlines()[0]).parse_args()
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    doc = probe(args.world_seed, work_folder(args.world_seed, args.work), args.workers)
    doc.update(minutes=(time.perf_counter() - t0) / 60, load_1min_end=os.getloadavg()[0],
               cpu_seconds=cpu_seconds(),
               command="python -m bench.detection_theta --world-seed "
               f"{args.world_seed}")  # fmt: skip
    write_probe("detection-theta", args.world_seed, doc, markdown)


if __name__ == "__main__":
    main()
