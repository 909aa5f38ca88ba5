"""Where the pseudo-label zip download loses its time: server, HTTP path or client.

    python -m bench.zip_probe [--frames 12] [--points 120000]

Uploads a synthetic sequence to a ``concord serve`` (PostgreSQL, 1 uvicorn process),
stores a pseudo label set for every frame as the worker does (labels, float32 confidence,
uint8 votes), then measures on that one set: the zip made in this process
(:func:`app.loop.export.stream_zip`, stored members), the download over HTTP read by
``httpx`` (what ``bench.service_speed`` used) and by :class:`bench.loadgen.RawClient`,
each with the CPU seconds of the server and of this process. Writes
``bench/results/zip-probe.json`` (``--out`` to put it elsewhere).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from sqlalchemy import select

from app.db.labelsets import create_label_set, write_label_set_frame
from app.db.session import dispose_all, session_scope
from app.db.tables import FrameRow, SequenceRow
from app.loop.export import plan_export, stream_zip
from app.storage import BlobStore
from bench.client import Api
from bench.loadgen import RawClient, group_cpu_s
from bench.service_speed import MB, RESULTS, load, make_sequence, tar_bytes
from models.atomic import atomic_write_text
from tests.support.servers import create_key, postgres_database, start_server


def _self_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def timed(fn: Callable[[], int], server_pgid: int | None) -> dict[str, Any]:
    """MB/s of ``fn()`` (which returns the bytes it got), with both sides' CPU seconds."""
    srv = (lambda _p, _c, g: g == server_pgid) if server_pgid else None
    s0 = group_cpu_s(srv) if srv else 0.0
    c0, t0 = _self_cpu(), time.perf_counter()
    size = fn()
    secs = time.perf_counter() - t0
    c1 = _self_cpu()
    s1 = group_cpu_s(srv) if srv else 0.0
    return {
        "mb": round(size / MB, 2),
        "seconds": round(secs, 3),
        "mb_per_s": round(size / MB / secs, 1),
        "client_cpu_s": round(c1 - c0, 3),
        "server_cpu_s": round(s1 - s0, 3) if srv else None,
        "load_average_1m": load(),
    }


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--points", type=int, default=120_000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path, default=RESULTS / "zip-probe.json")
    args = ap.parse_args(argv)
    doc: dict[str, Any] = {"load_average_1m_start": load(), "cpus": os.cpu_count()}
    with (
        tempfile.TemporaryDirectory(prefix="concord-zip-probe-") as d,
        postgres_database("concord_zip_probe") as db_url,
        start_server(Path(d) / "srv", db_url, {"CONCORD_LOG_LEVEL": "WARNING"}) as srv,
    ):
        key = create_key(srv.env)
        api = Api(srv.base_url, key, timeout=600)
        pid = int(api.create_project("zip")["id"])
        seq = make_sequence(Path(d) / "synth", args.frames, args.points)
        s = api.post(
            f"/api/v1/projects/{pid}/sequences",
            content=tar_bytes(seq),
            headers={"Content-Type": "application/x-tar"},
            params={"name": "00"},
        )
        sid = int(s["id"])
        store = BlobStore(srv.storage_dir)
        rng = np.random.default_rng(0)
        with session_scope(db_url) as db:
            ls = create_label_set(db, pid, "pseudo", params={"theta": 0.9})
            ls_id = ls.id
            for f in db.scalars(select(FrameRow).where(FrameRow.sequence_id == sid)):
                n = f.point_count
                write_label_set_frame(
                    db, store, ls_id, f.id,
                    rng.choice([10, 40, 48, 50, 70], n).astype(np.uint32),
                    rng.random(n, dtype=np.float32),
                    rng.integers(1, 4, n), theta=0.9, n_teachers=3,
                )  # fmt: skip
        with session_scope(db_url) as db:
            seqs = [db.get_one(SequenceRow, sid)]
            plan = plan_export(db, seqs, pid, None, ls_id, 0.0, True)
        dispose_all()
        url = f"/api/v1/sequences/{sid}/pseudo-labels.zip?label_set_id={ls_id}"
        g = srv.process.pid

        def in_process() -> int:
            return sum(len(b) for b in stream_zip(store, plan, "stored"))

        def by_httpx() -> int:
            size = 0
            with (
                httpx.Client(base_url=srv.base_url, headers={"X-API-Key": key}, timeout=600) as c,
                c.stream("GET", url) as r,
            ):
                r.raise_for_status()
                for b in r.iter_bytes():
                    size += len(b)
            return size

        def by_raw() -> int:
            c = RawClient(srv.base_url, {"X-API-Key": key}, timeout=600)
            try:
                status, body = c.request("GET", url)
            finally:
                c.close()
            assert status == 200, status
            return len(body)

        runs: dict[str, list[dict[str, Any]]] = {"in_process": [], "httpx": [], "raw": []}
        for _ in range(args.repeats):
            runs["in_process"].append(timed(in_process, None))
            runs["httpx"].append(timed(by_httpx, g))
            runs["raw"].append(timed(by_raw, g))
        doc["runs"] = runs
        doc["median_mb_per_s"] = {
            k: float(np.median([r["mb_per_s"] for r in v])) for k, v in runs.items()
        }
    doc["load_average_1m_end"] = load()
    doc["command"] = (
        f"python -m bench.zip_probe --frames {args.frames} --points {args.points} "
        f"--repeats {args.repeats}"
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out, json.dumps(doc, indent=2) + "\n")
    print(json.dumps(doc, indent=2))
    return doc


if __name__ == "__main__":
    main()
