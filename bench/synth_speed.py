"""Speed of the synthetic LiDAR world on one core.

Goal: a 64 x 2048 scan (the default sensor) in well under a second on one core; target
< 0.3 s. Measures the ray cast + noise + labels + boxes of one scan (``render``), and the
whole ``generate_sequence`` (scene, render, writing every file) per scan.

    .venv/bin/python -m bench.synth_speed [--scans 30] [--beams 64] [--columns 2048]

Pins itself to one CPU and one BLAS/OpenMP thread. Writes ``bench/results/synth-speed.json``
and ``.md``.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import shutil  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from models.atomic import atomic_write_text  # noqa: E402
from models.synth import SynthConfig, generate_sequence  # noqa: E402
from models.synth.generate import Renderer, rng_stream  # noqa: E402
from models.synth.scene import build_scene  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scans", type=int, default=30)
    ap.add_argument("--beams", type=int, default=64)
    ap.add_argument("--columns", type=int, default=2048)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--diverse",
        action="store_true",
        help="a diverse world (SynthConfig.diverse: the drive draws its own config)",
    )
    args = ap.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    cfg = SynthConfig(beams=args.beams, columns=args.columns, diverse=args.diverse)

    t0 = time.perf_counter()
    scene = build_scene(cfg, rng_stream(args.seed, 0, 0), args.scans)
    scene_s = time.perf_counter() - t0
    renderer = Renderer(scene, cfg, args.seed, 0)
    renderer.render(0)  # warm-up (first-touch allocations)
    times, cpu, points, boxes = [], [], [], []
    for i in range(args.scans):
        t0, c0 = time.perf_counter(), time.process_time()
        fr = renderer.render(i)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        points.append(len(fr.points))
        boxes.append(len(fr.boxes))

    work = Path(tempfile.mkdtemp(prefix="concord-synth-bench-"))
    try:
        t0 = time.perf_counter()
        generate_sequence(work / "00", args.scans, args.seed, 0, cfg)
        full_s = time.perf_counter() - t0
    finally:
        shutil.rmtree(work, ignore_errors=True)

    per_scan = np.array(times)
    doc = {
        "sensor": f"{args.beams}x{args.columns}",
        "diverse": args.diverse,
        "rays_per_scan": args.beams * args.columns,
        "scans": args.scans,
        "render_s_median": round(float(np.median(per_scan)), 4),
        "render_s_p90": round(float(np.percentile(per_scan, 90)), 4),
        "render_scans_per_s": round(float(1.0 / np.median(per_scan)), 2),
        "render_cpu_s_median": round(float(np.median(cpu)), 4),
        "render_cpu_scans_per_s": round(float(1.0 / np.median(cpu)), 2),
        "generate_s_per_scan": round(full_s / args.scans, 4),
        "generate_scans_per_s": round(args.scans / full_s, 2),
        "scene_build_s": round(scene_s, 4),
        "points_per_scan_median": int(np.median(points)),
        "boxes_per_scan_median": float(np.median(boxes)),
        "target_render_s": 0.3,
        "meets_target_cpu": bool(np.median(cpu) < 0.3),
        "meets_target_wall": bool(np.median(per_scan) < 0.3),
        "load_average_1min": round(os.getloadavg()[0], 2),
        "threads": 1,
        "machine": f"{platform.machine()}, {os.cpu_count()} cpus, pinned to 1",
        "command": "python -m bench.synth_speed "
        f"--scans {args.scans} --beams {args.beams} --columns {args.columns}"
        + (" --diverse" if args.diverse else ""),
    }
    RESULTS.mkdir(parents=True, exist_ok=True)
    atomic_write_text(RESULTS / "synth-speed.json", json.dumps(doc, indent=2) + "\n")
    rows = "\n".join(f"| {k} | {v} |" for k, v in doc.items() if k != "command")
    md = (
        "# Synthetic LiDAR speed (one core)\n\n"
        f"`{doc['command']}`\n\n| measure | value |\n|---|---|\n{rows}\n\n"
        "`render` = ray cast, ground, noise, dropout, labels and boxes of one scan; "
        "`generate` also builds the scene and writes every file. `*_s` are wall seconds, "
        "`render_cpu_*` CPU seconds of the one pinned core (wall time grows when other "
        "processes share the core).\n"
    )
    atomic_write_text(RESULTS / "synth-speed.md", md)
    print(json.dumps(doc, indent=2))


if __name__ == "__main__":
    main()
