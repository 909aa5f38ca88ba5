"""Pseudo-labeling speed of a teacher concordance at ~120,000 points per scan.

    python -m bench.pl_speed --points 120000 --out speed.json T1.pt T2.pt T3.pt

Generates (once) a 64-beam synthetic sequence dense enough for the point count, runs the
full pipeline (windows, neighbour search, every teacher, concordance) on its middle frames
and records scans/s and the process's peak resident memory. Run in a fresh process so the
memory peak is this stage's alone.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import time
from pathlib import Path

import numpy as np
import torch

from models.inference import Predictor, pseudo_label_frames
from models.sequence import Sequence
from models.synth.config import SynthConfig
from models.synth.generate import generate_dataset


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("checkpoints", nargs="+", type=Path)
    ap.add_argument("--points", type=int, default=120_000)
    ap.add_argument("--scans", type=int, default=4)
    ap.add_argument("--threads", type=int, default=2, help="the floor is stated for 2 cores")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    frames = args.scans + 6
    root = args.out.parent / f"speed-data-{args.points}"
    if not (root / "synth.json").is_file():
        # 64 beams; columns chosen so that the returns reach the requested count.
        generate_dataset(
            root, 1, frames, 99, SynthConfig(beams=64, columns=int(args.points / 64 / 0.8))
        )
    seq = Sequence(root / "sequences" / "00")
    teachers = [Predictor.load(p, "cpu") for p in args.checkpoints]
    idx = list(range(3, 3 + args.scans))
    points = [len(seq.scan(i)) for i in idx]
    list(pseudo_label_frames(teachers, seq, idx[:1], 0.1, 0.9))  # warm-up (allocator, caches)
    t0 = time.perf_counter()
    for _ in pseudo_label_frames(teachers, seq, idx, 0.1, 0.9):
        pass
    secs = time.perf_counter() - t0
    doc = {
        "seconds": round(secs, 3),
        "scans": len(idx),
        "scans_per_s": round(len(idx) / secs, 3),
        "points_per_scan": int(np.mean(points)),
        "teachers": [t.config.window_name for t in teachers],
        "peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "torch_threads": args.threads,
        # The 2 cores are shared with other work: the 1-minute load average at the end.
        "load_average_1m": round(os.getloadavg()[0], 2),
    }
    args.out.write_text(json.dumps(doc, indent=2))
    print(json.dumps(doc))


if __name__ == "__main__":
    main()
