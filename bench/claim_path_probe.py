"""A/B probe of the review claim path: this tree's API against an older tree's, one run.

    git worktree add /tmp/concord-base <commit>
    python -m bench.claim_path_probe --baseline-tree /tmp/concord-base [--rounds 3]

Both servers (2 uvicorn processes each) run on one PostgreSQL database with the same
review items; batches of claims from ``--clients`` clients alternate between them
(baseline, candidate, baseline, ...), so the machine's load hits both alike. Writes
``bench/results/claim-path-probe.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from app.db.session import dispose_all
from app.storage import BlobStore
from bench.client import Api
from bench.service_speed import RESULTS, claims, load, seed_review_items
from models.atomic import atomic_write_text
from tests.support.servers import create_key, postgres_database, start_server


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--baseline-tree", type=Path, required=True)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--batch", type=int, default=1000)
    ap.add_argument("--clients", type=int, default=32)
    args = ap.parse_args(argv)
    n = 2 * args.rounds * args.batch
    out: dict[str, Any] = {"load_average_1m_start": load(), "cpus": os.cpu_count()}
    with tempfile.TemporaryDirectory(prefix="concord-claim-probe-") as d:
        work = Path(d)
        base_env = {"PYTHONPATH": str(args.baseline_tree.resolve())}
        with (
            postgres_database("concord_claim_probe") as db_url,
            start_server(work / "new", db_url, {}, args=("--workers", "2")) as new,
            start_server(
                work / "base", db_url, base_env, args=("--workers", "2", "--no-migrate")
            ) as base,
        ):
            key = create_key(new.env)
            pid = int(Api(new.base_url, key).create_project("probe")["id"])
            blob = BlobStore(new.storage_dir).put_bytes(np.zeros((1, 4), "<f4").tobytes())
            ids = seed_review_items(db_url, pid, blob, n)
            dispose_all()
            runs: dict[str, list[dict[str, Any]]] = {"baseline": [], "candidate": []}
            for r in range(args.rounds):
                for k, (name, srv) in enumerate((("baseline", base), ("candidate", new))):
                    start = (2 * r + k) * args.batch
                    part = ids[start : start + args.batch]
                    runs[name].append(claims(srv.base_url, key, part, args.clients))
    for name, rs in runs.items():
        out[name] = {
            "claims_per_s_median": float(np.median([x["claims_per_s"] for x in rs])),
            "claim_p99_ms_median": float(np.median([x["claim_p99_ms"] for x in rs])),
            "runs": rs,
        }
    out["claims_per_s_ratio"] = round(
        out["candidate"]["claims_per_s_median"] / out["baseline"]["claims_per_s_median"], 3
    )
    out["load_average_1m_end"] = load()
    out["command"] = (
        f"python -m bench.claim_path_probe --baseline-tree TREE --rounds {args.rounds} "
        f"--batch {args.batch} --clients {args.clients}"
    )
    RESULTS.mkdir(parents=True, exist_ok=True)
    atomic_write_text(RESULTS / "claim-path-probe.json", json.dumps(out, indent=2) + "\n")
    print(json.dumps(out, indent=2))
    return out


if __name__ == "__main__":
    main()
