"""The ``student-targets`` probe: what a single-scan student learns from the concordance's
pseudo-labels, by the way they are handed to it (docs/benchmark.md).

The teacher-lead probe's models (T_{-1:1}, T_{-2:2}, T_{-3:3}, S_20 and the oracle, one
seed, shared cache) label every frame of D^u with the concordance (lambda 0.1). Students
S_{0:0} then train, with the benchmark's budget and batch mixing, on D^l plus D^u handed
over by one of three recipes:

- ``theta``: hard labels where ``c`` reaches theta, chosen on the validation frames as the
  benchmark chooses it (the benchmark's students);
- ``all``: hard labels on every point, each weighted by its ``c``;
- ``soft``: every point's target is the distribution of the teacher its label comes from,
  weighted by ``c`` (``models.inference.soft_targets``).

Every student is scored on the validation drives (the test drives are never read), one
student per recipe and model seed, with 95 % bootstrap intervals over the validation
drives and the seeds; the room is the oracle's lead over S_20 there.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from bench.intervals import bootstrap, miou_of
from bench.segmentation import (
    Job,
    Scale,
    base_config,
    choose_theta,
    data_key,
    evaluate_drives,
    ground_truth,
    pl_quality,
    seed_suffix,
    single_scan_config,
    train_all,
    with_steps,
    write_pl_folder,
)
from models.classmap import ClassMap
from models.concordance import PseudoLabels
from models.dataset import FrameRef
from models.inference import (
    Predictor,
    combine,
    soft_targets,
)
from models.sequence import Sequence

RECIPES = ("theta", "all", "soft")
LAMBDA = 0.1  # the paper's; the benchmark's lambda search is not repeated here
F32 = npt.NDArray[np.float32]


def label_frames(
    teachers: list[Predictor], refs: list[FrameRef]
) -> dict[tuple[str, int], tuple[PseudoLabels, F32]]:
    """Unthresholded concordance pseudo-labels and their (P, K) soft targets per frame."""
    past, future = max(t.past for t in teachers), max(t.future for t in teachers)
    seqs: dict[Path, Sequence] = {}
    out = {}
    for ref in refs:
        seq = seqs.setdefault(ref.sequence, Sequence(ref.sequence))
        w = seq.window(ref.index, past, future)
        probs = np.stack([t.predict_window(w) for t in teachers])
        pl = combine(probs, "concordance", LAMBDA, None)
        out[(seq.name, ref.index)] = (pl, soft_targets(probs, pl, "concordance"))
    return out


def write_recipe(
    out: Path,
    labeled: dict[tuple[str, int], tuple[PseudoLabels, F32]],
    recipe: str,
    theta: float,
    roots: dict[str, Path],
    cm: ClassMap,
) -> list[FrameRef]:
    """The pseudo-labeled frames of one recipe, written under ``out``."""
    pls = {k: pl for k, (pl, _) in labeled.items()}
    soft = {k: q for k, (_, q) in labeled.items()} if recipe == "soft" else None
    return write_pl_folder(out, pls, theta if recipe == "theta" else 0.0, cm, roots, soft)


def probe(
    scale: Scale,
    work: Path,
    processes: int,
    ctx: dict[str, Any],
    teachers: list[Job],
    s20_job: Job,
    oracle_job: Job,
    seeds: tuple[int, ...] = (0, 1),
) -> dict[str, Any]:
    """Train the probe's students (``ctx``, the teacher jobs, S_20 and the oracle come from
    ``bench.probes``) and score everything on the validation drives."""
    t0 = time.perf_counter()
    cm, split = ctx["cm"], ctx["split"]
    ckpts = train_all([*teachers, s20_job, oracle_job], ctx["val"], work, processes)
    conc = [Predictor(ckpts[t.name], device="cpu") for t in teachers]
    val_pls = {k: pl for k, (pl, _) in label_frames(conc, ctx["val"]).items()}
    curve = pl_quality(val_pls, ground_truth(ctx["val"], cm), scale.theta, cm)["curve"]
    theta = choose_theta(curve, scale.target_precision)
    labeled = label_frames(conc, split.unlabeled)
    roots = {s.name: s.root for s in ctx["train"]}
    versions = ",".join(t.version[:12] for t in conc)
    base = single_scan_config(base_config(scale, cm.num_classes), scale)
    jobs = []
    for recipe in RECIPES:
        refs = split.labeled + write_recipe(
            work / f"PL-targets-{recipe}", labeled, recipe, theta, roots, cm
        )
        key = f"{data_key(ctx['data'])},targets={recipe},theta={theta},teachers={versions}"
        for s in seeds:
            cfg = base.model_copy(
                update={"seed": s, "labeled_fraction_per_batch": scale.student_labeled_fraction}
            )
            name = f"student_{recipe}{seed_suffix(s)}"
            jobs.append(Job(name, with_steps(cfg, refs, scale.steps), refs, key))
    students = train_all(jobs, ctx["val"], work, processes)
    val_data = ctx["data"]["val"]
    conf = {
        r: np.stack(
            [
                evaluate_drives(Predictor(students[f"student_{r}{seed_suffix(s)}"]), val_data, cm)
                for s in seeds
            ]
        )
        for r in RECIPES
    }
    single = {
        n: evaluate_drives(Predictor(ckpts[j.name]), val_data, cm)
        for n, j in (("supervised_20", s20_job), ("oracle", oracle_job))
    }
    pairs = [("soft", "theta"), ("all", "theta"), ("soft", "all")]
    b = bootstrap(conf, cm.ignore, differences=pairs)
    s20 = miou_of(single["supervised_20"].sum(0), cm.ignore)
    oracle = miou_of(single["oracle"].sum(0), cm.ignore)
    room = oracle - s20
    return {
        "probe": "student-targets",
        "steps": scale.steps,
        "seeds": list(seeds),
        "lambda": LAMBDA,
        "theta": theta,
        "scored_on": f"every frame of the {scale.val_sequences} validation drives",
        "miou_validation": {
            **b["miou"],
            "supervised_20": round(s20, 4),
            "oracle": round(oracle, 4),
        },
        "room_validation": round(room, 4),
        "gap_closure_validation": {
            r: round((b["miou"][r][0] - s20) / room, 3) if room else None for r in RECIPES
        },
        "difference": b["difference"],
        "final_loss": {
            n: round(float(c.metrics["loss"][-1]), 4) for n, c in sorted(students.items())
        },
        "bootstrap": {"draws": b["draws"], "seeds": b["seeds"], "drives": b["drives"]},
        "note": "S_20 and the oracle are one seed (the teacher-lead probe's); the students' "
        "intervals resample the validation drives and the student seeds",
        "seconds": round(time.perf_counter() - t0, 1),
    }


def markdown_lines(doc: dict[str, Any]) -> list[str]:
    """The probe's table and differences, for ``bench.probes.markdown``."""
    m = doc["miou_validation"]

    def cell(v: list[float]) -> str:
        return f"{v[0]:+.4f} [{v[1]:+.4f}, {v[2]:+.4f}]"

    return [
        f"Students S_{{0:0}} at {doc['steps']} steps, seeds {doc['seeds']}, on D^l plus the "
        f"concordance pseudo-labels of D^u (lambda {doc['lambda']}, validation theta "
        f"{doc['theta']}); scored on {doc['scored_on']}; 95 % intervals over the validation "
        f"drives and the seeds ({doc['bootstrap']['draws']} paired draws).",
        "",
        "| recipe | val mIoU [95 % interval] | gap closure on validation | final loss per seed |",
        "|---|---|---|---|",
        *[
            f"| {r} | {m[r][0]:.4f} [{m[r][1]:.4f}, {m[r][2]:.4f}] | "
            f"{doc['gap_closure_validation'][r]} | "
            + " / ".join(
                str(v)
                for k, v in doc["final_loss"].items()
                if k.split("_seed")[0] == f"student_{r}"
            )
            + " |"
            for r in RECIPES
        ],
        "",
        f"S_20 {m['supervised_20']:.4f}, oracle {m['oracle']:.4f}: room "
        f"{doc['room_validation']:+.4f} on validation.",
        "",
        "Differences: " + "; ".join(f"{k} {cell(v)}" for k, v in doc["difference"].items()) + ".",
        "",
        doc["note"] + ".",
    ]
