"""A/B probe of upload ingest: this tree's server against an older tree's, one run.

    git archive <commit> | tar -x -C /tmp/concord-base
    python -m bench.ingest_probe --baseline-tree /tmp/concord-base [--rounds 4]

Both servers (2 uvicorn processes each) run on one PostgreSQL database. Each round uploads
the same synthetic 12-scan sequence (``--points`` a scan) to the baseline, then to the
candidate, each time with new content (shifted times, so nothing is deduplicated), and
times ``tar -x`` plus ``sha256sum`` of that archive on the same disk right after; the
ratio ``tar+sha seconds / upload seconds`` is ``bench.service_speed``'s
``ingest_vs_tar_sha``. Writes ``bench/results/ingest-probe.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from bench.client import Api
from bench.service_speed import RESULTS, load, make_sequence, tar_bytes, tar_sha_s
from models.atomic import atomic_write_text
from tests.support.servers import create_key, postgres_database, start_server


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--baseline-tree", type=Path, required=True)
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--points", type=int, default=120_000)
    args = ap.parse_args(argv)
    out: dict[str, Any] = {"load_average_1m_start": load(), "cpus": os.cpu_count()}
    runs: dict[str, list[dict[str, Any]]] = {"baseline": [], "candidate": []}
    with tempfile.TemporaryDirectory(prefix="concord-ingest-probe-") as d:
        work = Path(d)
        seq = make_sequence(work / "synth", args.frames, args.points)
        times0 = np.loadtxt(seq / "times.txt")
        archive = work / "seq.tar"
        lim = {"CONCORD_MAX_UPLOAD_BYTES": str(10**9), "CONCORD_MAX_EXPANDED_BYTES": str(10**10)}
        base_env = {**lim, "PYTHONPATH": str(args.baseline_tree.resolve())}
        with (
            postgres_database("concord_ingest_probe") as db_url,
            start_server(work / "new", db_url, lim, args=("--workers", "2")) as new,
            start_server(
                work / "base", db_url, base_env, args=("--workers", "2", "--no-migrate")
            ) as base,
        ):
            key = create_key(new.env)
            k = 0
            for r in range(args.rounds):
                for name, srv in (("baseline", base), ("candidate", new)):
                    k += 1
                    shifted = times0 + 1000.0 * k
                    (seq / "times.txt").write_text("".join(f"{t:.6e}\n" for t in shifted))
                    archive.write_bytes(tar_bytes(seq))
                    api = Api(srv.base_url, key, timeout=600)
                    pid = api.create_project(f"{name}-{r}")["id"]
                    body = archive.read_bytes()
                    out["archive_mb"] = round(len(body) / 1e6, 1)
                    t0 = time.perf_counter()
                    api.post(
                        f"/api/v1/projects/{pid}/sequences",
                        content=body,
                        headers={"Content-Type": "application/x-tar"},
                        params={"name": "00"},
                    )
                    up = time.perf_counter() - t0
                    (work / f"x{k}").mkdir()
                    ts = tar_sha_s(archive, work / f"x{k}")
                    runs[name].append(
                        {"upload_s": round(up, 3), "tar_sha_s": round(ts, 3),
                         "ratio": round(ts / up, 3), "load_average_1m": load()}
                    )  # fmt: skip
    for name, rs in runs.items():
        out[name] = {"ratio_median": float(np.median([x["ratio"] for x in rs])), "runs": rs}
    out["load_average_1m_end"] = load()
    out["command"] = (
        f"python -m bench.ingest_probe --baseline-tree TREE --rounds {args.rounds} "
        f"--frames {args.frames} --points {args.points}"
    )
    RESULTS.mkdir(parents=True, exist_ok=True)
    atomic_write_text(RESULTS / "ingest-probe.json", json.dumps(out, indent=2) + "\n")
    print(json.dumps(out, indent=2))
    return out


if __name__ == "__main__":
    main()
