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
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from app.db.session import dispose_all
from app.storage import BlobStore
from bench.client import Api
from bench.loadgen import group_cpu_s, hammer, reaped_children_cpu_s
from bench.service_speed import RESULTS, claims, load, seed_review_items
from models.atomic import atomic_write_text
from tests.support.servers import create_key, postgres_database, start_server


def _pg_backends_of(db: str) -> Callable[[int, str, int], bool]:
    def match(pid: int, comm: str, _pgid: int) -> bool:
        if not comm.startswith("postgres"):
            return False
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                return f" {db} ".encode() in f.read().replace(b"\0", b" ")
        except OSError:
            return False

    return match


def _postmaster() -> int | None:
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/cmdline", "rb") as f:
                    cmd = f.read().split(b"\0")
            except OSError:
                continue
            if cmd[0].endswith(b"/postgres") and b"-D" in cmd:
                return int(d)
    return None


def _pg_cpu_s(db: str) -> float:
    """This database's live backends, plus every backend that exited (the postmaster's
    reaped children: connections closed by a pool, of any database)."""
    pm = _postmaster()
    return group_cpu_s(_pg_backends_of(db)) + (reaped_children_cpu_s(pm) if pm else 0.0)


def measured(
    run: Callable[[], dict[str, Any]], n: int, server_pgid: int, db: str
) -> dict[str, Any]:
    """``run()``'s result plus CPU ms per request of the server and of PostgreSQL."""
    srv = lambda _p, _c, g: g == server_pgid  # noqa: E731
    a, b, t0 = group_cpu_s(srv), _pg_cpu_s(db), time.perf_counter()
    out = run()
    wall = time.perf_counter() - t0
    a1, b1 = group_cpu_s(srv), _pg_cpu_s(db)
    out.update(
        server_cpu_ms_per_request=round((a1 - a) / n * 1e3, 3),
        postgres_cpu_ms_per_request=round((b1 - b) / n * 1e3, 3),
        server_cores_busy=round((a1 - a) / wall, 2),
        postgres_cores_busy=round((b1 - b) / wall, 2),
        load_average_1m=load(),
    )
    return out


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
