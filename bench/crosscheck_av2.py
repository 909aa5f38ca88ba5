"""Cross-check ``models.box_metrics.argoverse_ap`` against the published ``av2`` evaluator.

``av2`` is not a project dependency (it pulls OpenCV, pandas, polars, pyarrow, kornia), so
this is a one-off check run by hand with av2 importable, e.g. after
``pip install --target /tmp/av2lib av2 ...`` and ``PYTHONPATH=/tmp/av2lib:$PWD``::

    python -m bench.crosscheck_av2 [--scenes 5] [--frames 200]

It draws random scenes (cars and pedestrians, noisy detections, false positives, boxes
beyond the range), evaluates them with both and writes ``bench/results/box-metrics-av2.json``
with the largest absolute difference of AP, ATE, ASE and AOE per class.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from models.box_metrics import argoverse_ap
from models.formats.boxes import Box3D, BoxArrays, boxes_to_arrays

SIZES = {"Car": (4.2, 1.8, 1.5), "Pedestrian": (0.6, 0.6, 1.7)}
MAX_RANGE = 60.0


def random_scene(
    rng: np.random.Generator, n_frames: int
) -> tuple[list[BoxArrays], list[BoxArrays]]:
    """Frames of ground truth and detections in the LiDAR frame (distinct random scores)."""
    gts, prs = [], []
    for _ in range(n_frames):
        g, p = [], []
        for _ in range(int(rng.integers(0, 8))):
            t = ("Car", "Pedestrian")[int(rng.integers(0, 2))]
            x, y = rng.uniform(-70, 70, 2)
            size = tuple(float(s) for s in np.asarray(SIZES[t]) * rng.uniform(0.8, 1.2, 3))
            yaw = float(rng.uniform(-math.pi, math.pi))
            g.append(Box3D(t, (float(x), float(y), -0.8), size, yaw))  # type: ignore[arg-type]
            for _ in range(int(rng.integers(0, 3))):
                d = rng.normal(0, [0.8, 0.8, 0.2])
                p.append(
                    Box3D(
                        t,
                        (float(x + d[0]), float(y + d[1]), float(-0.8 + d[2])),
                        tuple(float(v) for v in np.asarray(size) * rng.uniform(0.85, 1.15, 3)),  # type: ignore[arg-type]
                        yaw + float(rng.normal(0, 0.5)),
                        score=float(rng.uniform()),
                    )
                )
        for _ in range(int(rng.integers(0, 4))):
            x, y = rng.uniform(-70, 70, 2)
            p.append(
                Box3D(
                    "Car", (float(x), float(y), -0.8), SIZES["Car"], 0.0, score=float(rng.uniform())
                )
            )
        gts.append(boxes_to_arrays(g))
        prs.append(boxes_to_arrays(p))
    return gts, prs


def _frame_table(frames: list[BoxArrays], last: str) -> Any:
    import pandas as pd

    rows = []
    for f, b in enumerate(frames):
        for i, t in enumerate(b.type):
            half = b.yaw[i] / 2  # yaw about +z as a quaternion
            rows.append(
                {
                    "log_id": "scene",
                    "timestamp_ns": f,
                    "category": t.upper(),
                    "tx_m": b.center[i, 0],
                    "ty_m": b.center[i, 1],
                    "tz_m": b.center[i, 2],
                    "length_m": b.size[i, 0],
                    "width_m": b.size[i, 1],
                    "height_m": b.size[i, 2],
                    "qw": math.cos(half),
                    "qx": 0.0,
                    "qy": 0.0,
                    "qz": math.sin(half),
                    last: b.score[i] if last == "score" else 1,
                }
            )
    return pd.DataFrame(rows)


def av2_metrics(gts: list[BoxArrays], prs: list[BoxArrays]) -> dict[str, dict[str, float]]:
    from av2.evaluation.detection.eval import evaluate
    from av2.evaluation.detection.utils import DetectionCfg

    cfg = DetectionCfg(
        categories=("CAR", "PEDESTRIAN"), eval_only_roi_instances=False, max_range_m=MAX_RANGE
    )
    _, _, metrics = evaluate(
        _frame_table(prs, "score"), _frame_table(gts, "num_interior_pts"), cfg, n_jobs=1
    )
    return {
        c: {k: float(metrics.loc[c.upper(), k]) for k in ("AP", "ATE", "ASE", "AOE")}
        for c in ("Car", "Pedestrian")
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=5)
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--out", type=Path, default=Path("bench/results/box-metrics-av2.json"))
    args = ap.parse_args()
    from importlib.metadata import version

    worst: dict[str, float] = {}
    runs = []
    for seed in range(args.scenes):
        gts, prs = random_scene(np.random.default_rng(seed), args.frames)
        theirs = av2_metrics(gts, prs)
        ours = argoverse_ap(gts, prs, classes=("Car", "Pedestrian"), max_range=MAX_RANGE)
        for cls, vals in theirs.items():
            mine = {
                "AP": ours["ap"][cls],
                "ATE": ours["ate"][cls],
                "ASE": ours["ase"][cls],
                "AOE": ours["aoe"][cls],
            }
            for k, v in vals.items():
                key = f"{cls}.{k}"
                worst[key] = max(worst.get(key, 0.0), abs(v - mine[k]))
            runs.append(
                {
                    "seed": seed,
                    "class": cls,
                    "av2": vals,
                    "concord": mine,
                    "num_gt": ours["num_gt"][cls],
                }
            )
    result = {
        "av2_version": version("av2"),
        "scenes": args.scenes,
        "frames": args.frames,
        "max_range_m": MAX_RANGE,
        "max_abs_difference": worst,
        "runs": runs,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps({"max_abs_difference": worst}, indent=2))


if __name__ == "__main__":
    main()
