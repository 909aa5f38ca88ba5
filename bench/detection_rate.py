"""``python -m bench.detection_rate``: does a lower scan rate give the detection teachers a
lead over the past-only student? A probe on validation drives only
(``bench/results/detection-rate.{json,md}``).

At 10 scans/s a teacher ``T_{-4:4}`` sees 0.4 s of future: the ego has moved 2-6 m, so an
object ahead is seen from about where the student ``S_{-5:0}`` saw it, and the budget probe
found the teacher level with the student (lead -0.003 and +0.005 on worlds 7 and 8). Keeping
every 2nd or 4th scan of the same sensor (5 or 2.5 scans/s) stretches the same windows over
0.8 or 1.6 s, so the teacher's future scans see objects ahead from much nearer, which the
student cannot; it also spreads a drive's 30 frames over more street, and moving objects
smear further across a window. This probe trains the budget probe's three models (the
supervised student, the oracle and ``T_{-4:4}``, the full run's recipe and 960 steps) on
worlds recorded at each rate and scores them on the validation drives. The test drives are
not read.

What it decides: a rate other than 10 goes into the full run only if its teacher leads the
supervised student by clearly more than the seed noise (about 0.02) and a larger share of
the oracle's room than at 10 scans/s.
"""

from __future__ import annotations

import os
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import torch

from bench.detection import FULL, Scale, cpu_seconds, probe_parser, write_probe
from bench.detection_budget import TEACHER, class_lines, lead_cells, lead_head, probe


def at_rate(scale: Scale, rate: float) -> Scale:
    """``scale`` on the same world recorded at ``rate`` scans per second."""
    return replace(scale, synth={**scale.synth, "frame_rate": rate})


def markdown(doc: dict[str, Any]) -> str:
    cmd = "python -m bench.detection_rate --rates " + " ".join(doc["rates"])
    lines = lead_head(
        doc,
        doc["rates"],
        "Detection scan-rate probe (validation drives)",
        cmd,
        f"world seed {doc['world_seed']}",
        ["scans/s", "window of T_{-4:4}"],
    )
    for rate, row in doc["rates"].items():
        lines.append(f"| {rate} | {2 * TEACHER / float(rate):.1f} s | {lead_cells(row)}")
    lines += class_lines(doc["rates"], lambda rate: f"{rate} scans/s")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = probe_parser(__doc__.splitlines()[0])
    ap.add_argument("--rates", type=float, nargs="+", default=[10.0, 5.0, 2.5])
    ap.add_argument("--steps", type=int, default=FULL.steps)
    args = ap.parse_args()
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    work = args.work or Path("bench") / "cache" / "detection-rate"
    scale = replace(FULL, steps=args.steps)
    rates = probe([(f"{r:g}", at_rate(scale, r), work / f"rate-{r:g}") for r in args.rates],
                  args.world_seed, args.workers)  # fmt: skip
    doc = {"world_seed": args.world_seed, "steps": args.steps, "workers": args.workers,
           "minutes": (time.perf_counter() - t0) / 60, "load_1min_end": os.getloadavg()[0],
           "cpu_seconds": cpu_seconds(), "rates": rates}  # fmt: skip
    write_probe("detection-rate", args.world_seed, doc, markdown)


if __name__ == "__main__":
    main()
