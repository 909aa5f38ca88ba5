"""``python -m bench.detection_coverage [--world-seed N]``: what a student's target makes of
each ground-truth object of ``D^u``, per class and method (``bench/results/
detection-coverage[-world-N].{json,md}``).

A pseudo-labeled frame's target has three kinds of cell: a kept pseudo-box's peak (a
positive of its class), a not-kept cluster's footprint (don't care), and everything else
(background: a negative for every class). This reads the pseudo-box files a finished
``bench.detection`` run (or ``bench.detection_theta``) left in its work folder, every
cluster with its confidence, and puts each in-grid ground-truth box of ``D^u`` in the first
that applies, by the centre distance to the nearest cluster (``RADIUS_M``): a kept box of
its class, a kept box of another class, a not-kept cluster, none (background). No model is
trained or run, and no test drive is read.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from bench.detection import (
    FULL,
    METHODS,
    cell,
    ensure_data,
    experiment,
    in_grid,
    probe_parser,
    work_folder,
    write_probe,
)
from models.box_metrics import AV2_THRESHOLDS_M
from models.detection_training import box_file, box_split
from models.formats.boxes import Box3D, read_boxes
from models.sequence import Sequence, find_sequences

RADIUS_M = 2.0  # the middle of the Argoverse thresholds (0.5, 1, 2, 4 m)
KINDS = ("kept", "kept_other_class", "dont_care", "background")


def categorise(
    gt: list[Box3D], pl: list[Box3D], theta: npt.NDArray[np.float64], classes: tuple[str, ...],
    radius: float = RADIUS_M,
) -> npt.NDArray[np.int64]:  # fmt: skip
    """``(G,)`` the index in ``KINDS`` of each ground-truth box (all of types in
    ``classes``): a pseudo-box within ``radius`` metres (BEV centre distance) kept (score >=
    ``theta`` of its class, ``(K,)`` in the order of ``classes``) of the same class, kept of
    another class, not kept; else background."""
    if not gt:
        return np.zeros(0, np.int64)
    if not pl:
        return np.full(len(gt), KINDS.index("background"), np.int64)
    index = {c: k for k, c in enumerate(classes)}
    g = np.array([b.center[:2] for b in gt], np.float64)
    p = np.array([b.center[:2] for b in pl], np.float64)
    near = np.linalg.norm(g[:, None] - p[None], axis=2) < radius  # (G, P)
    pl_class = np.array([index[b.type] for b in pl])
    kept = np.array([b.score for b in pl]) >= theta[pl_class]
    same = np.array([index[b.type] for b in gt])[:, None] == pl_class[None]
    hits = [near & kept & same, near & kept & ~same, near & ~kept]
    kind = np.full(len(gt), len(hits), np.int64)  # background unless one applies
    for k in reversed(range(len(hits))):  # the first kind that applies wins
        kind[hits[k].any(axis=1)] = k
    return kind


def kept_boxes(
    gt: list[Box3D], pl: list[Box3D], theta: npt.NDArray[np.float64], classes: tuple[str, ...]
) -> npt.NDArray[np.float64]:
    """``(n, 5)`` one row per kept pseudo-box: class id, score, supporting teachers, and the
    BEV centre distance (m; ``inf`` without one) to the nearest ground-truth box of its class
    and to the nearest of any class."""
    index = {c: k for k, c in enumerate(classes)}
    label = np.array([index[b.type] for b in pl], np.int64)
    score = np.array([b.score for b in pl], np.float64)
    kept = score >= theta[label] if pl else np.zeros(0, bool)
    if not kept.any():
        return np.zeros((0, 5))
    p = np.array([b.center[:2] for b in pl], np.float64)[kept]
    support = np.array([b.support.teachers if b.support else 0 for b in pl], np.float64)
    same = np.full(len(p), np.inf)
    near = np.full(len(p), np.inf)
    if gt:
        g = np.array([b.center[:2] for b in gt], np.float64)
        d = np.linalg.norm(p[:, None] - g[None], axis=2)
        match = label[kept][:, None] == np.array([index[b.type] for b in gt])[None]
        same, near = np.where(match, d, np.inf).min(axis=1), d.min(axis=1)
    return np.column_stack([label[kept], score[kept], support[kept], same, near])


def coverage(pl_root: Path, frames: dict[Path, list[int]], extent: float) -> dict[str, Any]:
    """Per class, over ``frames``: the count and share of each kind (:func:`categorise`) of
    the ground-truth boxes; the share of the kept pseudo-boxes within each Argoverse
    threshold of a ground-truth box of their class (:func:`kept_boxes`); and, for the kept
    boxes within the largest threshold (right) and the others (false), the median score and
    mean number of supporting teachers, and the share of false ones that far from any
    object. For the pseudo-labels under ``pl_root`` (its manifest gives theta and the
    classes)."""
    man = json.loads((pl_root / "manifest.json").read_text())
    classes = tuple(man["classes"])
    theta = np.broadcast_to(np.asarray(man["theta"], np.float64), (len(classes),))
    counts = np.zeros((len(classes), len(KINDS)), np.int64)
    index = {c: k for k, c in enumerate(classes)}
    rows = []
    for root, idx in frames.items():
        seq = Sequence(root)
        for i in idx:
            # boxes of types no detector class has (a bus) are in no student's target
            gt = [b for b in in_grid(read_boxes(box_file(seq, i)), extent) if b.type in index]
            pl = read_boxes(pl_root / "sequences" / seq.name / "boxes"
                            / f"{seq.frame_names[i]}.txt")  # fmt: skip
            kind = categorise(gt, pl, theta, classes)
            np.add.at(counts, (np.array([index[b.type] for b in gt], np.int64), kind), 1)
            rows.append(kept_boxes(gt, pl, theta, classes))
    kept = np.concatenate(rows) if rows else np.zeros((0, 5))
    far = max(AV2_THRESHOLDS_M)

    def stat(x: npt.NDArray[np.float64], how: Any) -> float | None:
        return float(how(x)) if len(x) else None

    out: dict[str, Any] = {}
    for k, name in enumerate(classes):
        n = int(counts[k].sum())
        mine = kept[kept[:, 0] == k]
        right = mine[:, 3] < far
        out[name] = {"boxes": n, **{kind: int(counts[k, j]) for j, kind in enumerate(KINDS)},
                     "share": {kind: counts[k, j] / n if n else None
                               for j, kind in enumerate(KINDS)},
                     "kept_boxes": len(mine),
                     "kept_within_m": {f"{t:g}": stat(mine[:, 3] < t, np.mean)
                                       for t in AV2_THRESHOLDS_M},
                     "median_score": {"right": stat(mine[right, 1], np.median),
                                      "false": stat(mine[~right, 1], np.median)},
                     "mean_teachers": {"right": stat(mine[right, 2], np.mean),
                                       "false": stat(mine[~right, 2], np.mean)},
                     "false_far_from_any_object": stat(mine[~right, 4] >= far,
                                                       np.mean)}  # fmt: skip
    return {"theta": man["theta"], "lambda": man["lambda"], "by_class": out}


def probe(world_seed: int, work: Path, folders: dict[str, str]) -> dict[str, Any]:
    scale, _ = experiment(FULL, world_seed, None)
    data = ensure_data(work / "data", scale, world_seed)
    _, split, _ = box_split(find_sequences(data["train"]), scale.labeled_fraction)
    unlabeled = {Path(k): v for k, v in split["unlabeled"].items()}
    methods = {m: coverage(work / "pl" / f, unlabeled, scale.extent) for m, f in folders.items()}
    return {"world_seed": world_seed, "radius_m": RADIUS_M, "folders": folders,
            "frames": sum(len(v) for v in unlabeled.values()), "methods": methods}  # fmt: skip


def markdown(doc: dict[str, Any]) -> str:
    lines = [
        f"# Detection: what the students' targets make of D^u's objects (world seed "
        f"{doc['world_seed']})", "",
        f"`{doc['command']}`: every in-grid ground-truth box of the {doc['frames']} D^u frames, "
        f"by the nearest pseudo-box cluster within {doc['radius_m']:g} m (centre, BEV): kept "
        "of its class (a positive), kept of another class, not kept (don't care), none "
        "(background, a negative). Shares of the class's boxes. Then the kept pseudo-boxes "
        "of the class, and the share of them within 0.5 / 1 / 2 / 4 m of a ground-truth box "
        "of their class.", "",
        "| method (folder, theta) | class | boxes | kept | kept, other class | don't care | "
        "background | kept pseudo-boxes | within 0.5 / 1 / 2 / 4 m |",
        "|---|---|---|---|---|---|---|---|---|",
    ]  # fmt: skip
    tail = ["", "Kept pseudo-boxes within 4 m of a ground-truth box of their class (right) "
            "and the others (false): median score, mean supporting teachers, and the share "
            "of false ones 4 m or more from any object.", "",
            "| method | class | median score, right / false | teachers, right / false | "
            "false far from any object |", "|---|---|---|---|---|"]  # fmt: skip

    for m, q in doc["methods"].items():
        for c, v in q["by_class"].items():
            shares = " | ".join(cell(v["share"][k], 2) for k in KINDS)
            near = " / ".join(cell(x, 2) for x in v["kept_within_m"].values())
            lines.append(f"| {m} ({doc['folders'][m]}, {q['theta']}) | {c} | {v['boxes']} | "
                         f"{shares} | {v['kept_boxes']} | {near} |")  # fmt: skip
            if v["kept_boxes"]:
                sc, te = v["median_score"], v["mean_teachers"]
                tail.append(f"| {m} | {c} | {cell(sc['right'], 2)} / {cell(sc['false'], 2)} | "
                            f"{cell(te['right'], 2)} / {cell(te['false'], 2)} | "
                            f"{cell(v['false_far_from_any_object'], 2)} |")  # fmt: skip
    return "\n".join(lines + tail) + "\n"


def main() -> None:
    ap = probe_parser(__doc__.splitlines()[0])
    ap.add_argument("--one-theta", action="store_true",
                    help="read the one-theta pseudo-labels bench.detection_theta made "
                    "(pl/METHOD-one-theta) instead of the run's own (pl/METHOD)")  # fmt: skip
    args = ap.parse_args()
    folders = {m: f"{m}-one-theta" if args.one_theta else m for m in METHODS}
    doc = probe(args.world_seed, work_folder(args.world_seed, args.work), folders)
    doc["command"] = (f"python -m bench.detection_coverage --world-seed {args.world_seed}"
                      + (" --one-theta" if args.one_theta else ""))  # fmt: skip
    write_probe("detection-coverage", args.world_seed, doc, markdown)


if __name__ == "__main__":
    main()
