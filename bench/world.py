"""The synthetic world every benchmark runs on, and the world seed of committed results.

The world loses 30 % of returns at random (``SynthConfig.dropout``, default 0.05): at the
default a single scan is so complete that, trained to 2,160 steps, S_20 matched every
teacher and there was nothing for pseudo-labels to teach (docs/experiments.md, item 11).
Every drive draws its own street, materials, objects and mounting (``SynthConfig.diverse``,
models/synth/variation.py; docs/benchmark.md). ``--world-seed N`` reruns a benchmark on
another world of the same kind.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

from models.synth.config import SynthConfig
from models.synth.generate import generate_dataset

WORLD: dict[str, Any] = {"dropout": 0.3, "diverse": True}
DEFAULT_WORLD_SEED = 7


def ensure_drives(out: Path, drives: int, frames: int, seed: int, cfg: SynthConfig) -> Path:
    """``out`` holding ``drives`` generated drives of ``frames`` scans from ``seed`` and
    ``cfg``: kept when its ``synth.json`` says exactly that, else generated again (a cache
    of another size, seed or world, for example another scan rate, is never reused)."""
    want = {"seed": seed, "sequences": drives, "frames": frames,
            "config": json.loads(json.dumps(cfg.model_dump()))}  # fmt: skip
    meta = out / "synth.json"
    have = json.loads(meta.read_text()) if meta.is_file() else None
    if have is None or {k: have.get(k) for k in want} != want:
        shutil.rmtree(out, ignore_errors=True)
        generate_dataset(out, drives, frames, seed, cfg)
    return out
