"""Speed of the concordance rule against one ``probs.max(axis=0)`` pass.

Goal: on ``3 x 120,000 x 20`` float32 probabilities, ``concordance()`` takes at most 3x the
time of ``probs.max(axis=0)`` over the same array. Runs are interleaved (baseline,
candidate, baseline, ...) so that load from other processes on the shared machine hits both
alike; the reported figure is the ratio of the medians.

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
GOAL_RATIO = 3.0


def make_probs(teachers: int, points: int, classes: int, seed: int = 0) -> np.ndarray:
    """``(T, P, K)`` float32 softmax outputs of correlated teachers (they mostly agree)."""
    rng = np.random.default_rng(seed)
    shared = rng.normal(size=(1, points, classes)).astype(np.float32) * 2.0
    logits = shared + rng.normal(size=(teachers, points, classes)).astype(np.float32)
    logits -= logits.max(axis=2, keepdims=True)
    e = np.exp(logits, dtype=np.float32)
    return np.ascontiguousarray(e / e.sum(axis=2, keepdims=True), dtype=np.float32)


def _time_once(fn: Callable[[], Any]) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def interleaved(
    baseline: Callable[[], Any], cases: dict[str, Callable[[], Any]], repeats: int
) -> dict[str, list[float]]:
    """Seconds per run for the baseline and each case, measured round-robin."""
    for fn in (baseline, *cases.values()):  # warm-up: JIT compile, page in
        fn()
    times: dict[str, list[float]] = {"baseline": [], **{k: [] for k in cases}}
    for _ in range(repeats):
        times["baseline"].append(_time_once(baseline))
        for name, fn in cases.items():
            times[name].append(_time_once(fn))
            times["baseline"].append(_time_once(baseline))
    return times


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
    cases: dict[str, Callable[[], Any]] = {
        "concordance": lambda: concordance(probs, lam=0.1),
        "concordance_theta": lambda: concordance(probs, lam=0.1, theta=0.9),
        "concordance_numpy_backend": lambda: concordance(probs, lam=0.1, backend="numpy"),
        "ct": lambda: confidence_threshold(probs[0], theta=0.9),
        "ensemble": lambda: ensemble(probs, theta=0.9),
    }
    times = interleaved(lambda: probs.max(axis=0), cases, repeats)
    base = float(np.median(times["baseline"]))
    rows = {}
    for name in cases:
        med = float(np.median(times[name]))
        rows[name] = {
            "median_ms": med * 1e3,
            "p10_ms": float(np.percentile(times[name], 10)) * 1e3,
            "p90_ms": float(np.percentile(times[name], 90)) * 1e3,
            "ratio_to_max_axis0": med / base,
            "peak_alloc_mb": peak_bytes(cases[name]) / 2**20,
        }
    ratio = rows["concordance"]["ratio_to_max_axis0"]
    return {
        "shape": [teachers, points, classes],
        "dtype": "float32",
        "repeats": repeats,
        "baseline": "probs.max(axis=0)",
        "baseline_median_ms": base * 1e3,
        "cases": rows,
        "ratio": ratio,
        "goal_ratio": GOAL_RATIO,
        "meets_goal": bool(ratio <= GOAL_RATIO),
        "input_mb": probs.nbytes / 2**20,
        "machine": {
            "python": platform.python_version(),
            "numpy": np.__version__,
            "processor": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(),
            "load_avg_1min": os.getloadavg()[0],  # other processes share the cores
        },
    }


def to_markdown(res: dict[str, Any]) -> str:
    T, P, K = res["shape"]
    lines = [
        "# Concordance speed",
        "",
        f"Input: {T} x {P:,} x {K} float32 probabilities ({res['input_mb']:.1f} MiB); "
        f"baseline `{res['baseline']}` median {res['baseline_median_ms']:.2f} ms; "
        f"{res['repeats']} interleaved repeats; {res['machine']['cpus']} CPUs, load average "
        f"{res['machine']['load_avg_1min']:.1f} during the run.",
        "",
        f"**concordance / baseline = {res['ratio']:.2f}x** (goal <= {res['goal_ratio']:.0f}x: "
        f"{'met' if res['meets_goal'] else 'NOT met'})",
        "",
        "| case | median ms | p10 ms | p90 ms | x baseline | peak alloc MiB |",
        "| --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for name, r in res["cases"].items():
        lines.append(
            f"| {name} | {r['median_ms']:.2f} | {r['p10_ms']:.2f} | {r['p90_ms']:.2f} | "
            f"{r['ratio_to_max_axis0']:.2f} | {r['peak_alloc_mb']:.1f} |"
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
