"""``python -m bench.run [--quick]``: the segmentation benchmark (``make bench-quick`` /
``make bench``). Results: ``bench/results/segmentation[-quick].{json,md,png}``."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from bench.segmentation import FULL, QUICK, run


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="~5 minute version")
    ap.add_argument("--work", type=Path, default=None, help="scratch folder (data, checkpoints)")
    # 1 thread: on 2 shared cores, 2 torch threads per process thrash (measured 2-3x slower).
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument(
        "--processes", type=int, default=2, help="independent trainings run in parallel"
    )
    args = ap.parse_args()
    scale = QUICK if args.quick else FULL
    work = args.work or Path("bench") / "cache" / scale.name
    doc = run(scale, work, threads=args.threads, processes=args.processes)
    print(
        json.dumps(
            {k: doc[k] for k in ("miou", "pseudo_labels", "gap_closure", "floors")}, indent=2
        )
    )


if __name__ == "__main__":
    main()
