"""``python -m bench.detection_throughput [--repeats N]``: box pseudo-labeling throughput of
the committed detection run's teachers with 1 and 2 torch threads
(``bench/results/detection-throughput.{json,md}``).

Run after ``make bench-detection`` on the same machine: it reads that run's teachers from its
cache (``bench/cache/detection``) and its chosen lambda and theta from
``bench/results/detection.json``, and times the run's own measurement
(:func:`bench.detection.throughput`) ``--repeats`` times per thread count, reporting the
median. Runs before the benchmark measured both thread counts timed only 1 thread; this gives
their teachers' 2-thread figure, which the floor ("on 2 cores") reads.
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path
from typing import Any

from bench.detection import (
    FULL,
    RESULTS,
    THROUGHPUT_THREADS,
    load_model,
    throughput,
    used_theta,
)
from bench.world import DEFAULT_WORLD_SEED
from models.atomic import atomic_write_text


def measure(work: Path, run: dict[str, Any], repeats: int) -> dict[str, Any]:
    """Median scans per second per thread count over ``repeats`` alternating measurements."""
    teachers = [load_model(work, f"teacher-{n}") for n in run["scale"]["ranges"]]
    chosen = run["choice"]["concordance"]
    test = work / "data" / f"world{run['world_seed']}" / "test"
    samples: dict[str, list[float]] = {str(n): [] for n in THROUGHPUT_THREADS}
    for _ in range(repeats):
        r = throughput(teachers, test, run["scale"]["speed_points"], chosen["lambda"],
                       used_theta(chosen, tuple(teachers[0].classes)))  # fmt: skip
        for n, v in r["scans_per_second_by_threads"].items():
            samples[n].append(v)
    return {"run": "detection", "world_seed": run["world_seed"], "repeats": repeats,
            "points_per_scan": r["points_per_scan"], "window_frames": r["window_frames"],
            "teachers": r["teachers"], "samples": samples,
            "median_scans_per_second": {n: statistics.median(v) for n, v in samples.items()},
            "run_measured": run["throughput"]["scans_per_second"]}  # fmt: skip


def markdown(doc: dict[str, Any]) -> str:
    lines = ["# Detection pseudo-labeling throughput by thread count", "",
             f"The committed detection run's {doc['teachers']} teachers (world seed "
             f"{doc['world_seed']}), {doc['points_per_scan']:,} points per scan, a "
             f"{doc['window_frames']}-frame window; {doc['repeats']} alternating "
             "measurements per thread count (each the mean of 3 scans).", "",
             "| torch threads | median scans/s | samples |", "| --- | --- | --- |"]  # fmt: skip
    for n, med in doc["median_scans_per_second"].items():
        lines.append(f"| {n} | {med:.2f} | {', '.join(f'{v:.2f}' for v in doc['samples'][n])} |")
    lines += ["", f"The run itself measured {doc['run_measured']:.2f} scans/s at its end."]
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    if args.repeats < 1:
        raise SystemExit("--repeats must be at least 1")
    run = json.loads((RESULTS / "detection.json").read_text())
    if run["world_seed"] != DEFAULT_WORLD_SEED:
        raise SystemExit("detection.json is not a default-world run")
    work = Path("bench") / "cache" / FULL.name
    first = run["scale"]["ranges"][0]
    if not (work / "models" / f"teacher-{first}.pt").is_file():
        raise SystemExit("no cached teachers: run make bench-detection first")
    doc = measure(work, run, args.repeats)
    atomic_write_text(RESULTS / "detection-throughput.json", json.dumps(doc, indent=2) + "\n")
    atomic_write_text(RESULTS / "detection-throughput.md", markdown(doc))
    print(json.dumps(doc["median_scans_per_second"]))


if __name__ == "__main__":
    main()
