"""Speed of ``concord inspect`` and of window building on a real-sized sequence.

Goal: ``inspect`` stays quick on a 4000-frame sequence of ~120k-point scans (it reads scan
sizes, label files and, unless ``--fast``, the point values for the NaN/inf check), and one
window reads only its own frames. The sequence is made of hard links to one scan and one
label file, so it costs ~2.5 MB of disk and the page cache is warm: the figures measure our
per-frame work, not the disk.

    .venv/bin/python -m bench.inspect_speed [--frames 4000] [--points 120000]

Writes ``bench/results/inspect-speed.json`` and ``.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import tempfile
import time
import tracemalloc
from pathlib import Path
from typing import Any

import numpy as np

from models.atomic import atomic_write_text
from models.formats.semantickitti import (
    write_bin,
    write_calib,
    write_label,
    write_poses,
    write_times,
)
from models.inspection import inspect_path
from models.sequence import Sequence, default_calib

RESULTS = Path(__file__).resolve().parent / "results"


def build(root: Path, frames: int, points: int) -> None:
    """A sequence of ``frames`` hard links to one ``(points, 4)`` scan and its labels."""
    rng = np.random.default_rng(0)
    scan = (rng.normal(size=(points, 4)) * [20, 20, 1, 0.2]).astype(np.float32)
    labels = rng.choice(np.array([10, 40, 44, 48, 50, 70, 72, 80], np.uint32), points)
    write_bin(root / "scan.bin", scan)
    write_label(root / "scan.label", labels | (rng.integers(0, 50, points, dtype=np.uint32) << 16))
    (root / "velodyne").mkdir()
    (root / "labels").mkdir()
    for i in range(frames):
        os.link(root / "scan.bin", root / "velodyne" / f"{i:06d}.bin")
        os.link(root / "scan.label", root / "labels" / f"{i:06d}.label")
    (root / "scan.bin").unlink()
    (root / "scan.label").unlink()
    poses = np.tile(np.eye(4), (frames, 1, 1))
    poses[:, 2, 3] = np.arange(frames) * 1.1  # camera z = forward, ~11 m/s at 10 Hz
    write_poses(root / "poses.txt", poses)
    tr = np.eye(4)
    tr[:3, :3] = [[0, -1, 0], [0, 0, -1], [1, 0, 0]]
    write_calib(root / "calib.txt", dict(default_calib(tr)))
    write_times(root / "times.txt", np.arange(frames) * 0.1)


def timed(fn: Any, repeats: int) -> tuple[float, Any]:
    """Median wall time (s) of ``repeats`` calls, and the last result."""
    out, times = None, []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=4000)
    ap.add_argument("--points", type=int, default=120_000)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="concord-inspect-bench-"))
    try:
        root = work / "sequences" / "00"
        root.mkdir(parents=True)
        build(root, args.frames, args.points)
        full_s, res = timed(lambda: inspect_path(root), args.repeats)
        assert res.ok, [str(p) for p in res.problems]
        fast_s, _ = timed(lambda: inspect_path(root, check_points=False), args.repeats)
        seq = Sequence(root)
        mid = args.frames // 2
        seq.window(mid, 2, 2)  # parse poses once, as a long-lived loader would
        win_s, win = timed(lambda: seq.window(mid, 2, 2), max(5, args.repeats))
        tracemalloc.start()
        seq.window(mid, 2, 2)
        win_peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    finally:
        shutil.rmtree(work, ignore_errors=True)
    doc = {
        "frames": args.frames,
        "points_per_frame": args.points,
        "inspect_full_s": round(full_s, 3),
        "inspect_fast_s": round(fast_s, 3),
        "inspect_full_ms_per_frame": round(1000 * full_s / args.frames, 3),
        "inspect_fast_ms_per_frame": round(1000 * fast_s / args.frames, 3),
        "window_5_frames_ms": round(1000 * win_s, 2),
        "window_points": len(win.points),
        "window_peak_mib": round(win_peak / 2**20, 1),
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cpus",
        "note": "hard-linked frames: warm page cache, measures per-frame work, not disk reads",
    }
    RESULTS.mkdir(parents=True, exist_ok=True)
    atomic_write_text(RESULTS / "inspect-speed.json", json.dumps(doc, indent=2) + "\n")
    md = [
        "# concord inspect / window speed",
        "",
        f"`python -m bench.inspect_speed --frames {args.frames} --points {args.points}`",
        "",
        "| measure | value |",
        "|---|---|",
        *[f"| {k} | {v} |" for k, v in doc.items()],
        "",
    ]
    atomic_write_text(RESULTS / "inspect-speed.md", "\n".join(md))
    print(json.dumps(doc, indent=2))


if __name__ == "__main__":
    main()
