"""``python -m bench.detection_probe [--steps N]``: time per optimisation step of the
detection benchmark's full-scale models, measured before sizing the full run
(``bench/results/detection-probe.json``).

It trains, on the full scale's data (``bench.detection.FULL``, world seed 7), the widest
teacher ``T_{-5:5}`` on the labeled frames and the student ``S_{-5:0}`` on all training
frames for a few epochs each, one torch thread as the benchmark uses, and records the seconds
per step (each epoch's wall time over its steps, the first epoch included), the loss per
epoch and the 1-minute load average before and after, since the machine is shared.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path
from typing import Any

import torch

from bench.detection import FULL, RESULTS, ensure_data, train_config
from models.detection_training import DetectionRef, box_split, train_detector
from models.sequence import find_sequences
from models.training import planned_epochs


def probe(
    name: str, past: int, future: int, refs: list[DetectionRef], steps: int
) -> dict[str, Any]:
    cfg = train_config(FULL, past, future, 0).model_copy(update={"steps": steps})
    per_epoch = -(-len(refs) // FULL.batch_size)
    cfg = cfg.model_copy(update={"epochs": planned_epochs(cfg, refs)})  # type: ignore[arg-type]
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    ckpt = train_detector(cfg, refs)
    sec = time.perf_counter() - t0
    m = ckpt.metrics
    done = per_epoch * cfg.epochs
    out = {
        "model": name,
        "frames": len(refs),
        "steps": done,
        "seconds": sec,
        "seconds_per_step": sec / done,
        "loss": m["loss"],
        "epoch_seconds": m["epoch_seconds"],
        "load_1min": [load0, os.getloadavg()[0]],
    }
    print(json.dumps(out), flush=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=24)
    ap.add_argument("--work", type=Path, default=Path("bench") / "cache" / FULL.name)
    args = ap.parse_args()
    torch.set_num_threads(1)
    data = ensure_data(args.work / "data", FULL, 7)
    seqs = find_sequences(data["train"])
    labeled, _, _ = box_split(seqs, FULL.labeled_fraction)
    every = [DetectionRef(s.root, i) for s in seqs for i in range(len(s))]
    wide = FULL.ranges[-1]
    runs = [probe(f"teacher_{wide}", wide, wide, labeled, args.steps),
            probe(f"student_S-{FULL.student_past}:0", FULL.student_past, 0,
                  every[:: max(1, len(every) // 48)], args.steps)]  # fmt: skip
    doc = {"scale": FULL.name, "threads": 1, "runs": runs}
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "detection-probe.json").write_text(json.dumps(doc, indent=2) + "\n")


if __name__ == "__main__":
    main()
