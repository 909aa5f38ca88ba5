"""Speed of the concordance rule against one ``probs.max(axis=0)`` pass.

Goal: on ``3 x 120,000 x 20`` float32 probabilities, ``concordance()`` takes at most 1.5x
the time of ``probs.max(axis=0)`` over the same array (single-threaded, like that pass;
``concordance_2_threads`` beside it splits the points over two threads; ``read_once``, one
read of the array with no output, is the floor of any rule that looks at every value). Runs
are interleaved (baseline, candidate, baseline, ...) so that load from other processes on the
shared machine hits both alike; the reported figure is the ratio of the medians.

    .venv/bin/python -m bench.concordance_speed [--repeats 41] [--points 120000]

Writes ``bench/results/concordance-speed.json`` and ``.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
import tracemalloc
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from models.atomic import atomic_write_text
from models.concordance import concordance, confidence_threshold, ensemble

RESULTS = Path(__file__).resolve().parent / "results"
GOAL_RATIO = 1.5


def make_probs(teachers: int, points: int, classes: int, seed: int = 0) -> np.ndarray:
    """``(T, P, K)`` float32 softmax outputs of correlated teachers (they mostly agree)."""
    rng = np.random.default_rng(seed)
    shared = rng.normal(size=(1, points, classes)).astype(np.float32) * 2.0
    logits = shared + rng.normal(size=(teachers, points, classes)).astype(np.float32)
    logits -= logits.max(axis=2, keepdims=True)
    e = np.exp(logits, dtype=np.float32)
    return np.ascontiguousarray(e / e.sum(axis=2, keepdims=True), dtype=np.float32)


def _time_once(fn: Callable[[], Any]) -> tuple[float, float]:
    """(wall seconds, CPU seconds of the process) of one call."""
    w0, c0 = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - w0, time.process_time() - c0


def interleaved(
    baseline: Callable[[], Any], cases: dict[str, Callable[[], Any]], repeats: int
) -> tuple[dict[str, list[float]], dict[str, list[float]]]:
    """Wall and CPU seconds per run for the baseline and each case, measured round-robin.

    CPU seconds leave out the time the process waited for a core, which on a shared,
    loaded machine is most of the spread of the wall times.
    """
    for fn in (baseline, *cases.values()):  # warm-up: JIT compile, page in
        fn()
    names = ["baseline", *cases]
    wall: dict[str, list[float]] = {k: [] for k in names}
    cpu: dict[str, list[float]] = {k: [] for k in names}

    def one(name: str, fn: Callable[[], Any]) -> None:
        w, c = _time_once(fn)
        wall[name].append(w)
        cpu[name].append(c)

    for _ in range(repeats):
        one("baseline", baseline)
        for name, fn in cases.items():
            one(name, fn)
            one("baseline", baseline)
    return wall, cpu


def peak_bytes(fn: Callable[[], Any]) -> int:
    """Peak Python/NumPy allocation during one call (tracemalloc)."""
    tracemalloc.start()
    try:
        fn()
        return int(tracemalloc.get_traced_memory()[1])
    finally:
        tracemalloc.stop()


def run(teachers: int, points: int, classes: int, repeats: int) -> dict[str, Any]:
    probs = make_probs(teachers, points, classes)
    bits = probs.view(np.int32)
    load_before = os.getloadavg()[0]
    cases: dict[str, Callable[[], Any]] = {
        # the floor of any rule that looks at every value: one read, no output array
        "read_once": lambda: bits.max(),
        "concordance": lambda: concordance(probs, lam=0.1),
        "concordance_theta": lambda: concordance(probs, lam=0.1, theta=0.9),
        "concordance_2_threads": lambda: concordance(probs, lam=0.1, threads=2),
        "concordance_numpy_backend": lambda: concordance(probs, lam=0.1, backend="numpy"),
        "ct": lambda: confidence_threshold(probs[0], theta=0.9),
        "ensemble": lambda: ensemble(probs, theta=0.9),
    }
    times, cpu = interleaved(lambda: probs.max(axis=0), cases, repeats)
    base = float(np.median(times["baseline"]))
    base_cpu = float(np.median(cpu["baseline"]))
    rows = {}
    for name in cases:
        med = float(np.median(times[name]))
        med_cpu = float(np.median(cpu[name]))
        rows[name] = {
            "median_ms": med * 1e3,
            "p10_ms": float(np.percentile(times[name], 10)) * 1e3,
            "p90_ms": float(np.percentile(times[name], 90)) * 1e3,
            "ratio_to_max_axis0": med / base,
            "cpu_median_ms": med_cpu * 1e3,
            "cpu_ratio_to_max_axis0": med_cpu / base_cpu,
            "peak_alloc_mb": peak_bytes(cases[name]) / 2**20,
        }
    ratio = rows["concordance"]["ratio_to_max_axis0"]
    ratio_2 = rows["concordance_2_threads"]["ratio_to_max_axis0"]
    return {
        "shape": [teachers, points, classes],
        "dtype": "float32",
        "repeats": repeats,
        "baseline": "probs.max(axis=0)",
        "baseline_median_ms": base * 1e3,
        "baseline_p10_ms": float(np.percentile(times["baseline"], 10)) * 1e3,
        "baseline_cpu_median_ms": base_cpu * 1e3,
        "cpu_ratio": rows["concordance"]["cpu_ratio_to_max_axis0"],
        "cases": rows,
        "ratio": ratio,
        "goal_ratio": GOAL_RATIO,
        "meets_goal": bool(ratio <= GOAL_RATIO),
        "ratio_2_threads": ratio_2,
        "meets_goal_2_threads": bool(ratio_2 <= GOAL_RATIO),
        "input_mb": probs.nbytes / 2**20,
        "machine": {
            "python": platform.python_version(),
            "numpy": np.__version__,
            "processor": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(),
            # other processes share the cores: ratios within one run are what count
            "load_avg_1min_before": load_before,
            "load_avg_1min": os.getloadavg()[0],
        },
    }


def to_markdown(res: dict[str, Any]) -> str:
    T, P, K = res["shape"]
    lines = [
        "# Concordance speed",
        "",
        f"Input: {T} x {P:,} x {K} float32 probabilities ({res['input_mb']:.1f} MiB); "
        f"baseline `{res['baseline']}` median {res['baseline_median_ms']:.2f} ms "
        f"(p10 {res['baseline_p10_ms']:.2f} ms); "
        f"{res['repeats']} interleaved repeats; {res['machine']['cpus']} CPUs, load average "
        f"{res['machine']['load_avg_1min_before']:.1f} before and "
        f"{res['machine']['load_avg_1min']:.1f} after the run (other processes share the cores: "
        "compare ratios within this run, not times across runs).",
        "",
        f"**concordance / baseline = {res['ratio']:.2f}x** (goal <= {res['goal_ratio']:.1f}x: "
        f"{'met' if res['meets_goal'] else 'NOT met'}); "
        f"with the points split over 2 threads {res['ratio_2_threads']:.2f}x "
        f"({'met' if res['meets_goal_2_threads'] else 'NOT met'}). In CPU seconds (leaving out "
        f"the waits for a core): {res['cpu_ratio']:.2f}x, baseline "
        f"{res['baseline_cpu_median_ms']:.2f} ms.",
        "",
        "| case | median ms | p10 ms | p90 ms | x baseline | CPU ms | x baseline CPU "
        "| peak alloc MiB |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for name, r in res["cases"].items():
        lines.append(
            f"| {name} | {r['median_ms']:.2f} | {r['p10_ms']:.2f} | {r['p90_ms']:.2f} | "
            f"{r['ratio_to_max_axis0']:.2f} | {r['cpu_median_ms']:.2f} | "
            f"{r['cpu_ratio_to_max_axis0']:.2f} | {r['peak_alloc_mb']:.1f} |"
        )
    lines += ["", "Command: `.venv/bin/python -m bench.concordance_speed`", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    ap.add_argument("--teachers", type=int, default=3)
    ap.add_argument("--points", type=int, default=120_000)
    ap.add_argument("--classes", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=41)
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args(argv)
    res = run(args.teachers, args.points, args.classes, args.repeats)
    atomic_write_text(args.out / "concordance-speed.json", json.dumps(res, indent=2) + "\n")
    md = to_markdown(res)
    atomic_write_text(args.out / "concordance-speed.md", md)
    print(md)
    return res


if __name__ == "__main__":
    main()
