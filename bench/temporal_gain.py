"""``python -m bench.temporal_gain NAME [--synth JSON] [--steps N] [--set FIELD=VALUE]``:
how much temporal context pays in a synthetic world, before spending a full ``make bench``
on it (``--set`` changes a field of ``bench.segmentation.Scale``, e.g. ``frames=15``).

Trains the two models whose difference the whole method lives on, the single-scan
``S_20`` and the teacher ``T_{-1:1}``, on the benchmark's labeled frames (same seeds, step
budget and protocol as ``bench.segmentation``), and reports both on the unlabeled training
frames (what the pseudo-labels would be) and the test sequences. A world where the teacher
does not beat S_20 on the unlabeled frames gives the students nothing to learn. One seed
per model: differences under ~0.02 are noise. Each run is stored under NAME in
``bench/results/temporal-gain.json`` (and ``.md``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bench.run import overrides
from bench.segmentation import (
    FULL,
    RESULTS,
    Job,
    base_config,
    ensure_data,
    evaluate_frames,
    frames_of,
    protocol_split,
    single_scan_config,
    train_all,
    validation_frames,
    with_steps,
)
from models.atomic import atomic_write_text
from models.classmap import ClassMap
from models.dataset import FrameRef
from models.inference import Predictor
from models.sequence import Sequence, find_sequences
from models.training import with_window

OUT = RESULTS / "temporal-gain.json"


def _miou(pred: Predictor, frames: list[tuple[Sequence, int]], cm: ClassMap) -> float:
    return round(float(evaluate_frames(pred, frames, cm)["miou"]), 4)


def measure(
    synth: dict[str, Any],
    steps: int,
    work: Path,
    extra: tuple[str, ...] = (),
    processes: int = 2,
    **scale: Any,
) -> dict[str, Any]:
    """S_20 and T_{-1:1} mIoU on the unlabeled training frames, test and validation; with
    ``extra`` also ``teacher_3`` (T_{-3:3}) and / or ``oracle`` (S_{0:0} on every frame)."""
    sc = dataclasses.replace(FULL, synth=synth, steps=steps, **scale)
    data = ensure_data(work / "data", sc)
    cm = ClassMap.builtin()
    train = find_sequences(data["train"])
    split, _ = protocol_split(train, sc, cm)
    val = validation_frames(data["val"], sc.val_frames)
    base = base_config(sc, cm.num_classes)
    teacher = with_window(base, 1, 1).model_copy(update={"seed": 1})
    single = single_scan_config(base, sc)
    jobs = [
        Job("teacher_1", with_steps(teacher, split.labeled, steps), split.labeled),
        Job("supervised_20", with_steps(single, split.labeled, steps), split.labeled),
    ]
    if "teacher_3" in extra:
        t3 = with_window(base, 3, 3)
        jobs.append(Job("teacher_3", with_steps(t3, split.labeled, steps), split.labeled))
    if "oracle" in extra:
        every = [FrameRef(s.root, i) for s in train for i in range(len(s))]
        jobs.append(Job("oracle", with_steps(single, every, steps), every))
    ckpts = train_all(jobs, val, work, processes=processes)
    by_root = {str(s.root): s for s in train}
    unl = [(by_root[str(r.sequence)], r.index) for r in split.unlabeled]
    test = frames_of(data["test"])
    row: dict[str, Any] = {"synth": synth, "steps": steps, **scale}
    row["test_sequences"] = sc.test_sequences
    row["points_per_scan"] = round(float(np.mean([s.point_count(i) for s, i in test])))
    for j in jobs:
        pred = Predictor(ckpts[j.name], device="cpu")
        row[j.name] = {
            "unlabeled": _miou(pred, unl, cm),
            "test": _miou(pred, test, cm),
            "val": round(float(ckpts[j.name].metrics["val_miou"]), 4),
        }
    for part in ("unlabeled", "test"):
        row[f"gain_{part}"] = round(row["teacher_1"][part] - row["supervised_20"][part], 4)
    return row


_ROW_KEYS = {"synth", "steps", "test_sequences", "points_per_scan", "note"}


def _scale_note(row: dict[str, Any]) -> str:
    """`` train_sequences=6 frames=15`` for the Scale fields a run changed (none: "")."""

    def is_model(v: Any) -> bool:  # a trained model's {"unlabeled", "test", "val"} scores
        return isinstance(v, dict) and "test" in v

    changed = (k for k, v in row.items() if k not in _ROW_KEYS and not k.startswith("gain_"))
    return "".join(f" `{k}={row[k]}`" for k in changed if not is_model(row[k]))


def markdown(runs: dict[str, dict[str, Any]]) -> str:
    lines = [
        "# temporal gain: T_{-1:1} minus S_20 (mIoU), one seed each",
        "",
        "| world | steps | points/scan | S_20 unlabeled / test | T_{-1:1} unlabeled / test "
        "| gain unlabeled | gain test | T_{-3:3} unlabeled / test | oracle test |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in runs.items():
        s, t = r["supervised_20"], r["teacher_1"]
        t3 = (
            f"{r['teacher_3']['unlabeled']} / {r['teacher_3']['test']}" if "teacher_3" in r else "-"
        )
        oracle = str(r["oracle"]["test"]) if "oracle" in r else "-"
        lines.append(
            f"| {name} `{json.dumps(r['synth'])}`{_scale_note(r)} "
            f"| {r['steps']} | {r['points_per_scan']} "
            f"| {s['unlabeled']} / {s['test']} | {t['unlabeled']} / {t['test']} "
            f"| {r['gain_unlabeled']:+.4f} | {r['gain_test']:+.4f} | {t3} | {oracle} |"
        )
    notes = [f"- {name}: {r['note']}" for name, r in runs.items() if r.get("note")]
    return "\n".join(lines + (["", *notes] if notes else [])) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("name", help="key of this run in temporal-gain.json")
    ap.add_argument("--synth", default="{}", help="SynthConfig overrides as JSON")
    ap.add_argument("--steps", type=int, default=FULL.steps)
    ap.add_argument("--beams", type=int, default=FULL.beams)
    ap.add_argument("--columns", type=int, default=FULL.columns)
    ap.add_argument(
        "--extra",
        default="",
        help="comma list of further models to train: teacher_3, oracle",
    )
    ap.add_argument(
        "--set", action="append", default=[], help="FIELD=VALUE of bench Scale (e.g. frames=15)"
    )
    ap.add_argument("--processes", type=int, default=2, help="trainings run in parallel")
    ap.add_argument("--work", type=Path, default=Path("bench/cache/temporal-gain"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    extra = {k: v for k in ("beams", "columns") if (v := getattr(args, k)) != getattr(FULL, k)}
    try:
        extra |= overrides(args.set)
    except ValueError as exc:
        ap.error(str(exc))
    more = tuple(m for m in args.extra.split(",") if m)
    if unknown := set(more) - {"teacher_3", "oracle"}:
        ap.error(f"--extra: unknown model(s) {sorted(unknown)}; known: teacher_3, oracle")
    row = measure(
        json.loads(args.synth), args.steps, args.work / args.name, more, args.processes, **extra
    )
    runs = json.loads(OUT.read_text()) if OUT.is_file() else {}
    runs[args.name] = row
    RESULTS.mkdir(parents=True, exist_ok=True)
    atomic_write_text(OUT, json.dumps(runs, indent=2) + "\n")
    atomic_write_text(OUT.with_suffix(".md"), markdown(runs))
    print(json.dumps(row))


if __name__ == "__main__":
    main()
