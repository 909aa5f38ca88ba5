"""The synthetic world every benchmark runs on, and the world seed of committed results.

The world loses 30 % of returns at random (``SynthConfig.dropout``, default 0.05): at the
default a single scan is so complete that, trained to 2,160 steps, S_20 matched every
teacher and there was nothing for pseudo-labels to teach (docs/experiments.md, item 11).
Every drive draws its own street, materials, objects and mounting (``SynthConfig.diverse``,
models/synth/variation.py; docs/benchmark.md). ``--world-seed N`` reruns a benchmark on
another world of the same kind.
"""

from __future__ import annotations

from typing import Any

WORLD: dict[str, Any] = {"dropout": 0.3, "diverse": True}
DEFAULT_WORLD_SEED = 7
