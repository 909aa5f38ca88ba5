"""``python -m bench.tta [--work DIR] [--models A,B] [--views 1,4,8]``: what test-time
augmentation (``Predictor(views=...)``) buys on the trained benchmark models.

Reads the checkpoints ``make bench`` left in ``--work`` (default its cache folder) and
reports every model's test mIoU and seconds per view count; nothing is trained. Results:
``bench/results/tta.{json,md}``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import torch

from bench.segmentation import FULL, RESULTS, evaluate
from models.atomic import atomic_write_text
from models.checkpoint import load_checkpoint
from models.classmap import ClassMap
from models.inference import Predictor


def measure(work: Path, models: list[str], views: list[int]) -> dict[str, Any]:
    """``{model: {views: {"miou", "seconds"}}}`` on the test sequences of ``work``."""
    cm = ClassMap.builtin()
    out: dict[str, Any] = {}
    for name in models:
        ckpt = load_checkpoint(work / f"{name}.pt")
        out[name] = {}
        for v in views:
            t0 = time.perf_counter()
            res = evaluate(Predictor(ckpt, device="cpu", views=v), work / "data" / "test", cm)
            out[name][str(v)] = {
                "miou": round(res["miou"], 4),
                "seconds": round(time.perf_counter() - t0, 1),
            }
            print(f"[tta] {name} views={v}: {out[name][str(v)]}", flush=True)
    return out


def markdown(doc: dict[str, Any]) -> str:
    views = doc["views"]
    lines = [
        "# Test-time augmentation",
        "",
        f"`python -m bench.tta`: test mIoU of the cached `make bench` models ({doc['work']}) "
        "with probabilities averaged over rotated / mirrored copies of every window; one "
        "torch thread.",
        "",
        "| model | " + " | ".join(f"{v} view(s)" for v in views) + " |",
        "|---|" + "---|" * len(views),
    ]
    for name, row in doc["results"].items():
        cells = [f"{row[str(v)]['miou']:.4f} ({row[str(v)]['seconds']:.0f} s)" for v in views]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--work", type=Path, default=Path("bench") / "cache" / FULL.name)
    ap.add_argument("--models", default="teacher_1,teacher_2,teacher_3,supervised_20")
    ap.add_argument("--views", default="1,4,8")
    args = ap.parse_args()
    torch.set_num_threads(1)
    views = [int(v) for v in args.views.split(",")]
    doc = {
        "work": str(args.work),
        "views": views,
        "results": measure(args.work, args.models.split(","), views),
    }
    RESULTS.mkdir(parents=True, exist_ok=True)
    atomic_write_text(RESULTS / "tta.json", json.dumps(doc, indent=2) + "\n")
    atomic_write_text(RESULTS / "tta.md", markdown(doc))


if __name__ == "__main__":
    main()
