"""Where the CPU of a review claim and a queue listing goes: server, PostgreSQL, client.

    python -m bench.service_probe [--workers 2] [--claims 2000] [--clients 32] [--httpx]

On one PostgreSQL database with ``--items`` review items, a ``concord serve`` of
``--workers`` uvicorn processes answers ``/healthz`` (the HTTP stack alone), claims and
queue listings from ``--clients`` keep-alive clients (:class:`bench.loadgen.RawClient`, or
``httpx`` with ``--httpx``). For each it reports the rate, latency and the CPU milliseconds
per request of the server's process group, of this database's PostgreSQL backends, and of
the load generator, read from ``/proc`` around the run. Writes
``bench/results/service-probe.json`` (``--out`` to put it elsewhere).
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
from bench.loadgen import hammer, measured
from bench.service_speed import RESULTS, claims, load, seed_review_items
from models.atomic import atomic_write_text
from tests.support.servers import create_key, postgres_database, start_server


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--items", type=int, default=10_000)
    ap.add_argument("--claims", type=int, default=2_000)
    ap.add_argument("--clients", type=int, default=32)
    ap.add_argument("--queue-requests", type=int, default=300)
    ap.add_argument("--httpx", action="store_true", help="load generator: httpx (as before)")
    ap.add_argument("--out", type=Path, default=RESULTS / "service-probe.json")
    args = ap.parse_args(argv)
    doc: dict[str, Any] = {"load_average_1m_start": load(), "cpus": os.cpu_count()}
    with (
        tempfile.TemporaryDirectory(prefix="concord-service-probe-") as d,
        postgres_database("concord_probe") as db_url,
        start_server(
            Path(d), db_url, {"CONCORD_LOG_LEVEL": "WARNING"}, ("--workers", str(args.workers))
        ) as srv,
    ):
        db = db_url.rsplit("/", 1)[1]
        key = create_key(srv.env)
        pid = int(Api(srv.base_url, key).create_project("probe")["id"])
        blob = BlobStore(srv.storage_dir).put_bytes(np.zeros((1, 4), "<f4").tobytes())
        ids = seed_review_items(db_url, pid, blob, args.items)
        dispose_all()
        hdr = {"X-API-Key": key}
        g = srv.process.pid
        warm = ids[:200]
        todo = ids[200 : 200 + args.claims]
        hammer(srv.base_url, hdr, "POST", [f"/api/v1/review-items/{i}/claim" for i in warm], 8)
        doc["healthz"] = measured(
            lambda: hammer(srv.base_url, {}, "GET", ["/healthz"] * args.claims, args.clients),
            args.claims, g, db,
        )  # fmt: skip
        qpath = f"/api/v1/projects/{pid}/review-queue?limit=50"
        doc["queue_serial"] = measured(
            lambda: hammer(srv.base_url, hdr, "GET", [qpath] * args.queue_requests, 1),
            args.queue_requests, g, db,
        )  # fmt: skip
        if args.httpx:
            run = lambda: claims(srv.base_url, key, todo, args.clients)  # noqa: E731
        else:
            paths = [f"/api/v1/review-items/{i}/claim" for i in todo]
            run = lambda: hammer(srv.base_url, hdr, "POST", paths, args.clients)  # noqa: E731
        doc["claims"] = measured(run, len(todo), g, db)
    doc["load_average_1m_end"] = load()
    doc["command"] = (
        f"python -m bench.service_probe --workers {args.workers} --items {args.items} "
        f"--claims {args.claims} --clients {args.clients}" + (" --httpx" if args.httpx else "")
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out, json.dumps(doc, indent=2) + "\n")
    print(json.dumps(doc, indent=2))
    return doc


if __name__ == "__main__":
    main()
