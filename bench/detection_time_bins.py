"""``python -m bench.detection_time_bins``: do the detection teachers lead the past-only
student when their BEV grid pools the past, reference and future frames apart? A probe on
validation drives only (``bench/results/detection-time-bins.{json,md}``).

Today every window point is max-pooled into its cell with its time offset as a feature, so
a moving car's trail through the other frames lands in the same channels as the car itself.
The wider the teacher's window, the longer the trail: on test, car AP falls from 0.65
(``T_{-3:3}``) to 0.43 (``T_{-5:5}``), and the scan-rate probe found the same at 5 scans/s.
With ``window_time_bins`` 3 each cell has separate channels for the past, the reference and
the future frames (``BackboneConfig.window_time_bins``), so the network can tell where an
object is now from where it was and will be. This probe trains the budget probe's three
models (``T_{-4:4}``, the supervised ``S_{-5:0}``, the oracle; the full run's recipe and 960
steps, world recorded at 10 scans/s) with 3 bins, beside the same models with 1 bin (reused
from the scan-rate probe's work folder when there), and scores them on the validation
drives. The test drives are not read.

What it decides: 3 bins go into the full run only if the teacher's lead over the supervised
student (each with its own bins) is clearly above the seed noise (about 0.02) and above the
1-bin lead. ``--seeds N`` trains every model N times and ``--val-drives N`` scores on N
validation drives (the first 3 are the benchmark's own) to measure that lead more tightly;
such a run writes ``detection-time-bins-replicated{,-world-N}.{json,md}``.
"""

from __future__ import annotations

import os
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import torch

from bench.detection import FULL, cpu_seconds, probe_parser, write_probe
from bench.detection_budget import class_lines, lead_cells, lead_head, probe, seed_lines
from bench.detection_rate import at_rate

RATE = 10.0


def replicated(doc: dict[str, Any]) -> bool:
    """Whether ``doc`` has more replicates or validation drives than the first probe's."""
    return (doc.get("seeds", 1), doc.get("val_drives", FULL.val_sequences)) != (
        1, FULL.val_sequences)  # fmt: skip


def command(doc: dict[str, Any]) -> str:
    """The command line that wrote ``doc``: the flags of a replicated run spelled out."""
    cmd = "python -m bench.detection_time_bins"
    if replicated(doc):
        bins = " ".join(doc["bins"])
        cmd += f" --bins {bins} --seeds {doc['seeds']} --val-drives {doc['val_drives']}"
        cmd += f" --world-seed {doc['world_seed']}"
    return cmd


def markdown(doc: dict[str, Any]) -> str:
    lines = lead_head(
        doc,
        doc["bins"],
        "Detection: the window pooled per time bin (validation drives)",
        command(doc),
        f"world seed {doc['world_seed']} at {RATE:g} scans/s",
        ["time bins"],
    )
    lines += [f"| {bins} | {lead_cells(row)}" for bins, row in doc["bins"].items()]
    lines += seed_lines(doc["bins"], lambda bins: f"{bins} bin(s)")
    lines += class_lines(doc["bins"], lambda bins: f"{bins} bin(s)")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = probe_parser(__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=FULL.steps)
    ap.add_argument("--bins", type=int, nargs="+", choices=(1, 3), default=[1, 3])
    ap.add_argument("--seeds", type=int, default=1, help="replicates of every model")
    ap.add_argument("--val-drives", type=int, default=FULL.val_sequences)
    args = ap.parse_args()
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    # the scan-rate probe's folder at this rate: its 1-bin models are these
    work = args.work or Path("bench") / "cache" / "detection-rate" / f"rate-{RATE:g}"
    scale = at_rate(replace(FULL, steps=args.steps, val_sequences=args.val_drives), RATE)
    # keys as the scan-rate probe's (its 1-bin models are reused), "-bins-3" for 3 bins
    keys = {1: f"{RATE:g}", 3: f"{RATE:g}-bins-3"}
    variants = [(keys[b], replace(scale, window_time_bins=b), work) for b in args.bins]
    rows = probe(variants, args.world_seed, args.workers, args.seeds)
    doc = {"world_seed": args.world_seed, "steps": args.steps, "workers": args.workers,
           "seeds": args.seeds, "val_drives": args.val_drives,
           "minutes": (time.perf_counter() - t0) / 60, "load_1min_end": os.getloadavg()[0],
           "cpu_seconds": cpu_seconds(),
           "bins": {str(b): rows[keys[b]] for b in args.bins}}  # fmt: skip
    name = "detection-time-bins" + ("-replicated" if replicated(doc) else "")
    write_probe(name, args.world_seed, doc, markdown)


if __name__ == "__main__":
    main()
