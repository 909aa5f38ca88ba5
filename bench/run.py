"""``python -m bench.run [--quick]``: the segmentation benchmark (``make bench-quick`` /
``make bench``). Results: ``bench/results/segmentation[-quick].{json,md,png}``.

``--world-seed N`` reruns the whole protocol on another world (data, split, everything);
its results go to ``bench/results/experiments/<scale>-world-N.*`` so the committed default
world's results stay (the default world seed is ``DEFAULT_WORLD_SEED``).

``--experiment NAME --set FIELD=VALUE ...`` runs the full scale with ``Scale`` fields
changed (e.g. ``--set teacher_views=8``, ``--set train_sequences=6 --set frames=15``) and
writes ``bench/results/experiments/NAME.*`` instead; ``--work`` then defaults to
``bench/cache/NAME``, so an experiment never overwrites the benchmark's cached models.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import json
from pathlib import Path
from typing import Any

from bench.segmentation import FULL, QUICK, RESULTS, Scale, run
from bench.world import DEFAULT_WORLD_SEED


def overrides(pairs: list[str]) -> dict[str, Any]:
    """``["teacher_views=8", "synth={'dropout': 0.2}"]`` -> Scale field values (Python
    literals); ValueError naming the pair for an unknown field or an unreadable value."""
    fields = {f.name for f in dataclasses.fields(Scale)}
    out: dict[str, Any] = {}
    for pair in pairs:
        key, sep, text = pair.partition("=")
        if not sep or key not in fields:
            raise ValueError(f"--set {pair!r}: expected FIELD=VALUE with FIELD one of Scale's")
        try:
            out[key] = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            raise ValueError(f"--set {pair!r}: {text!r} is not a Python literal") from None
    try:  # Scale checks its own values (e.g. student_targets)
        dataclasses.replace(FULL, **out)
    except ValueError as exc:
        raise ValueError(f"--set: {exc}") from None
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="~5 minute version")
    ap.add_argument("--work", type=Path, default=None, help="scratch folder (data, checkpoints)")
    ap.add_argument("--experiment", default=None, help="name of an experiment (full scale)")
    ap.add_argument(
        "--world-seed",
        type=int,
        default=DEFAULT_WORLD_SEED,
        help=f"seed of the synthetic world (default {DEFAULT_WORLD_SEED})",
    )
    ap.add_argument("--set", action="append", default=[], help="FIELD=VALUE of Scale")
    # 1 thread: on 2 shared cores, 2 torch threads per process thrash (measured 2-3x slower).
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument(
        "--processes", type=int, default=2, help="independent trainings run in parallel"
    )
    args = ap.parse_args()
    if args.set and not args.experiment:
        ap.error("--set needs --experiment NAME")
    try:
        over = overrides(args.set)
    except ValueError as exc:
        ap.error(str(exc))
    scale, results = (QUICK if args.quick else FULL), RESULTS
    if args.experiment:
        scale = dataclasses.replace(FULL, name=args.experiment, **over)
        results = RESULTS / "experiments"
    if args.world_seed != DEFAULT_WORLD_SEED:
        scale = dataclasses.replace(
            scale, seed=args.world_seed, name=f"{scale.name}-world-{args.world_seed}"
        )
        results = RESULTS / "experiments"
    work = args.work or Path("bench") / "cache" / scale.name
    doc = run(scale, work, threads=args.threads, processes=args.processes, results=results)
    print(
        json.dumps(
            {k: doc[k] for k in ("miou", "pseudo_labels", "gap_closure", "floors")}, indent=2
        )
    )


if __name__ == "__main__":
    main()
