"""The service's own speed figures, against real PostgreSQL, Redis, uvicorn and Celery.

    python -m bench.service_speed [--frames 16] [--points 120000] [--items 10000]

In one run, on one machine (ratios within the run are what count: the cores are shared):

* ``pl_workers_speedup``: pseudo-label scans/s of one job through the service (job start
  to label set complete, 3 teachers, ``--points`` per scan) with 2 inference workers over
  1 worker, one torch thread each (the job is split into chunks, ``CONCORD_CHUNK_FRAMES``);
* ``service_vs_cli_pl``: the 1-worker service figure over ``bench.pl_speed`` (the CLI
  pipeline, same checkpoints, one thread) on the same scans;
* ``claims_per_s``, ``claim_p50_ms``, ``claim_p99_ms``: review claims from ``--clients``
  concurrent keep-alive clients over ``--items`` review items, after a warm-up of 200
  claims (the load generator is :class:`bench.loadgen.RawClient`, about 0.07 ms of CPU a
  request where ``httpx`` takes 2 ms; its CPU share is reported, and the server's and
  PostgreSQL's CPU milliseconds per claim); ``queue_p99_ms``: the review-queue listing
  (50 items a page), one client;
* ``ingest_vs_tar_sha``: upload ingest MB/s over ``tar -x`` plus ``sha256sum`` of the same
  archive on the same disk;
* ``zip_mb_per_s``: the pseudo-label zip download of the label set read by the lean client
  (``zip_mb_per_s_httpx``: read by ``httpx``), and ``zip_methods``: stored against
  deflate on those real-size label files (server-side MB/s and size);
* ``concordance_vs_max``: :func:`bench.concordance_speed.run`'s ratio, in the same run.

Teachers are freshly initialised networks registered as promoted model versions: inference
costs the same with trained weights, and training them would dominate the run.
Writes ``bench/results/service-speed.json`` and ``.md``.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import subprocess
import tarfile
import tempfile
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from sqlalchemy import insert, select

from app.db.session import dispose_all, session_scope
from app.db.tables import (
    FrameRow,
    Job,
    JobChunk,
    LabelSet,
    LabelSetFrame,
    ModelVersion,
    ReviewItem,
    SequenceRow,
)
from app.loop.export import plan_export, project_sequences, stream_zip
from app.storage import BlobStore
from bench.client import Api
from bench.loadgen import RawClient, connections_by_pid, hammer, measured
from models.atomic import atomic_write_text
from models.checkpoint import Checkpoint
from models.classmap import ClassMap
from models.networks.config import NetworkConfig
from models.networks.registry import build_network
from tests.support.servers import (
    CONCORD,
    REDIS_URL,
    REPO,
    create_key,
    postgres_database,
    start_server,
    stop_process,
)

RESULTS = Path(__file__).resolve().parent / "results"
MB = 1e6
RANGES = (1, 2, 3)


def load() -> float:
    return round(os.getloadavg()[0], 2)


def pct(xs: list[float], q: float) -> float:
    return round(float(np.percentile(xs, q)), 2)


# ---------------------------------------------------------------------------- data
def make_sequence(root: Path, frames: int, points: int, seed: int = 99) -> Path:
    """A 64-beam synthetic sequence of about ``points`` returns a scan (as pl_speed's)."""
    from models.synth.config import SynthConfig
    from models.synth.generate import generate_dataset

    generate_dataset(root, 1, frames, seed, SynthConfig(beams=64, columns=int(points / 64 / 0.8)))
    return root / "sequences" / "00"


def tar_bytes(seq: Path) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tf:
        tf.add(seq / "velodyne", arcname="00/velodyne")
        for f in ("poses.txt", "times.txt", "calib.txt"):
            if (seq / f).is_file():
                tf.add(seq / f, arcname=f"00/{f}")
    return buf.getvalue()


def tar_sha_s(archive: Path, work: Path) -> float:
    """Seconds for ``tar -x`` plus ``sha256sum`` of every extracted file (same disk)."""
    out = work / "untar"
    out.mkdir()
    t0 = time.perf_counter()
    subprocess.run(["tar", "-xf", str(archive), "-C", str(out)], check=True)
    files = sorted(str(p) for p in out.rglob("*") if p.is_file())
    subprocess.run(["sha256sum", *files], check=True, capture_output=True)
    return time.perf_counter() - t0


def teacher_checkpoints(cm: ClassMap, out: Path) -> list[Path]:
    """Untrained teachers T_{-n:n} for ``RANGES``, as checkpoint files."""
    import torch

    torch.manual_seed(0)
    paths = []
    for n in RANGES:
        net = NetworkConfig(num_classes=cm.num_classes, past=n, future=n)
        ck = Checkpoint(net, cm.to_yaml(), build_network(net).state_dict())
        p = out / f"teacher_{n}.pt"
        p.write_bytes(ck.to_bytes())
        paths.append(p)
    return paths


def register_teachers(db_url: str, store: BlobStore, project_id: int, paths: list[Path]) -> None:
    with session_scope(db_url) as db:
        for n, p in zip(RANGES, paths, strict=True):
            blob = store.put_bytes(p.read_bytes())
            db.add(
                ModelVersion(
                    project_id=project_id, role="teacher", window_past=n, window_future=n,
                    checkpoint_blob=blob, promoted=True, metrics={"bench": "untrained"},
                )
            )  # fmt: skip


# ---------------------------------------------------------------------------- workers
@contextlib.contextmanager
def workers(env: dict[str, str], n: int, log_dir: Path) -> Iterator[None]:
    """``n`` inference worker processes (one pool process each), once all are ready."""
    procs, logs = [], []
    try:
        for i in range(n):
            logs.append(log_dir / f"worker-{n}-{i}.log")
            with open(logs[-1], "wb") as log:
                procs.append(
                    subprocess.Popen(
                        [CONCORD, "worker", "--queues", env["CONCORD_QUEUE_INFERENCE"],
                         "--name", f"bench{n}-{i}-{uuid.uuid4().hex[:4]}", "--concurrency",
                         "1", "--loglevel", "info"],
                        env=env, cwd=REPO, stdout=log, stderr=subprocess.STDOUT,
                        start_new_session=True,
                    )
                )  # fmt: skip
        deadline = time.monotonic() + 300
        while not all(" ready." in p.read_text(errors="replace") for p in logs):
            if time.monotonic() > deadline:
                raise RuntimeError("workers never became ready")
            time.sleep(0.2)
        yield
    finally:
        for p in procs:
            stop_process(p)


def pl_run(
    api: Api, env: dict[str, str], pid: int, seqs: tuple[int, int], n: int, log_dir: Path
) -> dict[str, Any]:
    """One pseudo-label job of sequence ``seqs[0]`` over ``n`` workers: scans/s from job
    start to label set complete, after a warm-up job on ``seqs[1]`` (its chunks load torch
    and the teachers into each worker's cache, as a long-running worker has them)."""
    with workers(env, n, log_dir):
        api.wait_job(api.start_job(pid, "pseudo_label", sequence_id=seqs[1])["id"], 600)
        t0 = time.perf_counter()
        job = api.start_job(pid, "pseudo_label", sequence_id=seqs[0])
        done = api.wait_job(job["id"], timeout_s=3600)
        secs = time.perf_counter() - t0
    assert done["status"] == "succeeded", done
    with session_scope(env["CONCORD_DATABASE_URL"]) as db:
        rows = db.execute(
            select(JobChunk.worker, JobChunk.started_at, JobChunk.finished_at).where(
                JobChunk.job_id == job["id"]
            )
        ).all()
        jrow = db.get_one(Job, job["id"])
        t_job = (jrow.created_at, jrow.finished_at)
    by = [r.worker for r in rows]
    frames = int(done["result"]["frames"])
    # where the job's time went, from the rows' clocks: before the first chunk started,
    # in chunks (per worker), after the last chunk finished
    busy = {w: round(sum((r.finished_at - r.started_at).total_seconds() for r in rows
                         if r.worker == w and r.started_at and r.finished_at), 2)
            for w in set(by)}  # fmt: skip
    starts = [r.started_at for r in rows if r.started_at]
    ends = [r.finished_at for r in rows if r.finished_at]
    return {
        "workers": n,
        "frames": frames,
        "seconds": round(secs, 2),
        "scans_per_s": round(frames / secs, 3),
        "chunks_per_worker": sorted(by.count(w) for w in set(by)),
        "chunk_seconds_per_worker": sorted(busy.values()),
        "before_first_chunk_s": round((min(starts) - t_job[0]).total_seconds(), 2),
        "after_last_chunk_s": round((t_job[1] - max(ends)).total_seconds(), 2)
        if t_job[1]
        else None,
        "label_set_id": done["result"]["label_set_id"],
        "load_average_1m": load(),
    }


def cli_pl(paths: list[Path], points: int, scans: int, work: Path) -> dict[str, Any]:
    out = work / "pl-speed.json"
    cmd = ["python", "-m", "bench.pl_speed", *map(str, paths), "--points", str(points),
           "--scans", str(scans), "--threads", "1", "--out", str(out)]  # fmt: skip
    subprocess.run([str(Path(CONCORD).parent / cmd[0]), *cmd[1:]], check=True, cwd=REPO,
                   capture_output=True)  # fmt: skip
    return dict(json.loads(out.read_text()))


# ---------------------------------------------------------------------------- review
def seed_review_items(db_url: str, project_id: int, scan_blob: str, n: int) -> list[int]:
    """``n`` open review items on ``n`` frames of a sequence of their own (bulk inserts)."""
    rng = np.random.default_rng(0)
    with session_scope(db_url) as db:
        seq = SequenceRow(project_id=project_id, name="review-bench", frame_count=n)
        ls = LabelSet(project_id=project_id, kind="pseudo", params={"n_teachers": 3})
        db.add_all([seq, ls])
        db.flush()
        eye = np.eye(4).tolist()
        frames = [
            {"sequence_id": seq.id, "index": i, "name": f"{i:06d}", "point_count": 1,
             "scan_blob": scan_blob, "pose": eye, "split": "unlabeled"}
            for i in range(n)
        ]  # fmt: skip
        fids = db.scalars(insert(FrameRow).returning(FrameRow.id), frames).all()
        lsfs = db.scalars(
            insert(LabelSetFrame).returning(LabelSetFrame.id),
            [{"label_set_id": ls.id, "frame_id": f, "label_blob": scan_blob} for f in fids],
        ).all()
        prio = rng.random(n)
        items = [
            {"project_id": project_id, "frame_id": f, "label_set_frame_id": lf,
             "priority": float(p), "stats": {}, "status": "open"}
            for f, lf, p in zip(fids, lsfs, prio, strict=True)
        ]  # fmt: skip
        return [int(i) for i in db.scalars(insert(ReviewItem).returning(ReviewItem.id), items)]


def claims(base: str, key: str, ids: list[int], clients: int) -> dict[str, Any]:
    """Each of ``clients`` keep-alive clients (:class:`bench.loadgen.RawClient`) claims its
    share of ``ids``; throughput, latency, the load generator's share of the cores and how
    the clients' connections fell over the server's processes."""
    paths = [f"/api/v1/review-items/{i}/claim" for i in ids]
    port = int(base.rsplit(":", 1)[1])
    r = hammer(base, {"X-API-Key": key}, "POST", paths, clients,
               snapshot=lambda: connections_by_pid(port))  # fmt: skip
    return {
        "claims": r["requests"],
        "clients": clients,
        "errors": r["errors"],
        "claims_per_s": r["per_s"],
        "claim_p50_ms": r["p50_ms"],
        "claim_p90_ms": r["p90_ms"],
        "claim_p99_ms": r["p99_ms"],
        "claim_max_ms": r["max_ms"],
        "connections_per_process": r["snapshot"],
        "load_generator_cpu_share": r["load_generator_cpu_share"],
        "load_average_1m": load(),
    }


def claims_with_cpu(
    base: str, key: str, ids: list[int], clients: int, server_pgid: int, db_url: str
) -> dict[str, Any]:
    """:func:`claims`, with the CPU milliseconds per claim of the server's processes and of
    this database's PostgreSQL backends (:func:`bench.loadgen.measured`)."""
    out = measured(lambda: claims(base, key, ids, clients), len(ids), server_pgid,
                   db_url.rsplit("/", 1)[1])  # fmt: skip
    return {k: v for k, v in out.items() if "cores_busy" not in k}


def queue_listing(base: str, key: str, pid: int, n: int) -> dict[str, Any]:
    """``n`` listings of the first page (50 items), one after another, by one client."""
    r = hammer(base, {"X-API-Key": key}, "GET",
               [f"/api/v1/projects/{pid}/review-queue?limit=50"] * n, 1)  # fmt: skip
    return {"queue_requests": n, "errors": r["errors"], "queue_p50_ms": r["p50_ms"],
            "queue_p99_ms": r["p99_ms"], "load_average_1m": load()}  # fmt: skip


# ---------------------------------------------------------------------------- zip
def zip_methods(db_url: str, store: BlobStore, pid: int, ls_id: int) -> dict[str, Any]:
    """Server-side MB/s and size of the label set's zip, stored against deflate."""
    out: dict[str, Any] = {}
    with session_scope(db_url) as db:
        seqs = [s for s in project_sequences(db, pid) if s.name != "review-bench"]
        plan = plan_export(db, seqs, pid, None, ls_id, 0.0, True)
    for method in ("stored", "deflate"):
        t0 = time.perf_counter()
        size = sum(len(b) for b in stream_zip(store, plan, method))
        secs = time.perf_counter() - t0
        out[method] = {"mb": round(size / MB, 2), "mb_per_s": round(size / MB / secs, 1),
                       "seconds": round(secs, 3)}  # fmt: skip
    # what a user waits for: the slower of making and moving the bytes, on a 1 Gbit/s link
    link = 125.0
    for v in out.values():
        v["delivery_s_at_1gbit"] = round(max(v["seconds"], v["mb"] / link), 3)
    out["better"] = min(("stored", "deflate"), key=lambda m: out[m]["delivery_s_at_1gbit"])
    return out


def zip_download(base: str, key: str, sid: int, ls_id: int) -> dict[str, Any]:
    """The label set's zip over HTTP, read by a lean client (as ``curl`` would) and then by
    ``httpx`` (whose own CPU per MB is several times the server's: on 2 shared cores the
    client's cost shows in the figure)."""
    url = f"/api/v1/sequences/{sid}/pseudo-labels.zip?label_set_id={ls_id}"
    c = RawClient(base, {"X-API-Key": key}, timeout=600)
    try:
        t0 = time.perf_counter()
        status, body = c.request("GET", url)
        secs = time.perf_counter() - t0
    finally:
        c.close()
    if status != 200:
        raise RuntimeError(f"zip download: HTTP {status}")
    size = len(body)
    with httpx.Client(base_url=base, headers={"X-API-Key": key}, timeout=600) as hc:
        t0 = time.perf_counter()
        got = 0
        with hc.stream("GET", url) as r:
            r.raise_for_status()
            for b in r.iter_bytes():
                got += len(b)
        hsecs = time.perf_counter() - t0
    return {
        "zip_mb": round(size / MB, 2),
        "zip_mb_per_s": round(size / MB / secs, 1),
        "zip_mb_per_s_httpx": round(got / MB / hsecs, 1),
        "zip_load_average_1m": load(),
    }


# ---------------------------------------------------------------------------- run
def run(args: argparse.Namespace, work: Path) -> dict[str, Any]:
    from bench import concordance_speed

    doc: dict[str, Any] = {"load_average_1m_start": load(), "cpus": os.cpu_count()}
    seq = make_sequence(work / "synth", args.frames, args.points)
    archive = work / "seq.tar"
    archive.write_bytes(tar_bytes(seq))
    cm = ClassMap.builtin()
    paths = teacher_checkpoints(cm, work)
    uid = uuid.uuid4().hex[:8]
    extra = {
        "CONCORD_BROKER_URL": f"{REDIS_URL}/0",
        "CONCORD_QUEUE_INFERENCE": f"bench-inference-{uid}",
        "CONCORD_QUEUE_TRAINING": f"bench-training-{uid}",
        "CONCORD_QUEUE_CONTROL": f"bench-control-{uid}",
        "CONCORD_TORCH_THREADS": "1",
        "CONCORD_DEVICE": "cpu",
        "CONCORD_CHUNK_FRAMES": str(args.chunk_frames),
        "CONCORD_MAX_UPLOAD_BYTES": str(4 * archive.stat().st_size),
        "CONCORD_MAX_EXPANDED_BYTES": str(8 * archive.stat().st_size),
        "CONCORD_LOG_LEVEL": "WARNING",
    }
    with (
        postgres_database("concord_bench") as db_url,
        start_server(work / "srv", db_url, extra, args=("--workers", "2")) as srv,
    ):
        key = create_key(srv.env)
        api = Api(srv.base_url, key, timeout=600)
        p = api.create_project("bench", teacher_ranges=list(RANGES))
        pid = int(p["id"])
        t0 = time.perf_counter()
        s = api.post(
            f"/api/v1/projects/{pid}/sequences",
            content=archive.read_bytes(),
            headers={"Content-Type": "application/x-tar"},
            params={"name": "00"},
        )  # no labels: every frame in D^u
        up_s = time.perf_counter() - t0
        tar_s = tar_sha_s(archive, work)
        mb = archive.stat().st_size / MB
        doc["ingest"] = {"archive_mb": round(mb, 1), "upload_s": round(up_s, 2),
                         "tar_sha_s": round(tar_s, 2)}  # fmt: skip
        doc["ingest_vs_tar_sha"] = round(tar_s / up_s, 3)
        store = BlobStore(srv.storage_dir)
        warm = api.post(
            f"/api/v1/projects/{pid}/sequences",
            content=tar_bytes(make_sequence(work / "warm", 2 * args.chunk_frames, args.points, 7)),
            headers={"Content-Type": "application/x-tar"},
            params={"name": "01"},
        )
        register_teachers(db_url, store, pid, paths)
        dispose_all()

        env = {**srv.env}
        seqs = (int(s["id"]), int(warm["id"]))
        runs = [pl_run(api, env, pid, seqs, n, work) for n in (1, 2)]
        doc["pl_runs"] = runs
        doc["pl_workers_speedup"] = round(runs[1]["scans_per_s"] / runs[0]["scans_per_s"], 3)
        cli = cli_pl(paths, args.points, min(4, args.frames - 6), work)
        doc["cli_pl_speed"] = cli
        doc["service_vs_cli_pl"] = round(runs[0]["scans_per_s"] / cli["scans_per_s"], 3)

        ls_id = int(runs[1]["label_set_id"])
        doc["zip_methods"] = zip_methods(db_url, store, pid, ls_id)
        z = zip_download(srv.base_url, key, int(s["id"]), ls_id)
        doc.update(z)

        scan_blob = store.put_bytes(np.zeros((1, 4), "<f4").tobytes())
        ids = seed_review_items(db_url, pid, scan_blob, args.items)
        dispose_all()
        doc["queue"] = queue_listing(srv.base_url, key, pid, args.queue_requests)
        doc["queue_p99_ms"] = doc["queue"]["queue_p99_ms"]
        # warm-up: every pooled connection of both processes opened (and its statements
        # prepared), as on a server that has been answering for a while
        claims(srv.base_url, key, ids[-200:], args.clients)
        c2 = claims_with_cpu(srv.base_url, key, ids[: args.claims], args.clients,
                             srv.process.pid, db_url)  # fmt: skip
        doc["claim"] = {"uvicorn_2": c2}
        # the same claims on a second server of one uvicorn process, same database
        with start_server(work / "srv1", db_url, extra, args=("--no-migrate",)) as one:
            claims(one.base_url, key, ids[-400:-200], args.clients)
            part = ids[args.claims : 2 * args.claims]
            doc["claim"]["uvicorn_1"] = claims_with_cpu(
                one.base_url, key, part, args.clients, one.process.pid, db_url
            )
        best = max(doc["claim"].values(), key=lambda c: c["claims_per_s"])
        doc["claims_per_s"] = best["claims_per_s"]
        doc["claim_p99_ms"] = best["claim_p99_ms"]
    conc = concordance_speed.run(3, 120_000, 20, args.concordance_repeats)
    doc["concordance_vs_max"] = round(float(conc["ratio"]), 3)
    c = conc["cases"]["concordance"]
    doc["concordance"] = {
        "repeats": args.concordance_repeats,
        "baseline_median_ms": round(conc["baseline_median_ms"], 2),
        "median_ms": round(c["median_ms"], 2),
        "p10_p90_ms": [round(c["p10_ms"], 2), round(c["p90_ms"], 2)],
        "cpu_ratio": round(float(conc["cpu_ratio"]), 3),
        "load_average_1m": round(conc["machine"]["load_avg_1min"], 2),
    }
    doc["load_average_1m_end"] = load()
    return doc


GOALS = {
    "pl_workers_speedup": ">= 1.8",
    "service_vs_cli_pl": ">= 0.9",
    "claims_per_s": ">= 500",
    "claim_p99_ms": "<= 100",
    "queue_p99_ms": "<= 50",
    "ingest_vs_tar_sha": ">= 0.5",
    "zip_mb_per_s": ">= 50",
    "concordance_vs_max": "<= 1.5",
}


def to_markdown(doc: dict[str, Any]) -> str:
    rows = "\n".join(f"| `{k}` | {doc[k]} | {g} |" for k, g in GOALS.items())
    zm = doc["zip_methods"]
    zrows = "\n".join(
        f"| {m} | {zm[m]['mb']} | {zm[m]['mb_per_s']} | {zm[m]['delivery_s_at_1gbit']} |"
        for m in ("stored", "deflate")
    )
    return (
        "# Service speed (PostgreSQL, Redis, uvicorn, Celery on this machine)\n\n"
        f"`{doc['command']}`\n\n"
        f"Load average (1 min) {doc['load_average_1m_start']} at the start and "
        f"{doc['load_average_1m_end']} at the end on {doc['cpus']} cores shared with other "
        "work: every figure is under that load, and ratios measured in this one run are what "
        "count. A figure near its goal can fall on either side of it in a repeat run.\n\n"
        f"| figure | value | goal |\n|---|---|---|\n{rows}\n\n"
        f"Pseudo-label runs: {json.dumps(doc['pl_runs'])}\n\n"
        f"Review claims: {json.dumps(doc['claim'])}\n\n"
        f"Review queue: {json.dumps(doc['queue'])}\n\n"
        f"Zip download: {doc['zip_mb']} MB at {doc['zip_mb_per_s']} MB/s read by a lean client, "
        f"{doc['zip_mb_per_s_httpx']} MB/s read by httpx (load {doc['zip_load_average_1m']})\n\n"
        f"Ingest: {json.dumps(doc['ingest'])}\n\n"
        f"Concordance: {json.dumps(doc['concordance'])}\n\n"
        f"Zip members (server side, this label set; better: **{zm['better']}**):\n\n"
        f"| method | MB | MB/s | delivery s at 1 Gbit/s |\n|---|---|---|---|\n{zrows}\n"
    )


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--points", type=int, default=120_000)
    ap.add_argument("--chunk-frames", type=int, default=2)
    ap.add_argument("--items", type=int, default=10_000)
    ap.add_argument("--claims", type=int, default=2_000)
    ap.add_argument("--clients", type=int, default=32)
    ap.add_argument("--queue-requests", type=int, default=200)
    ap.add_argument("--concordance-repeats", type=int, default=41)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="concord-service-bench-") as d:
        doc = run(args, Path(d))
    doc["command"] = (
        f"python -m bench.service_speed --frames {args.frames} --points {args.points} "
        f"--chunk-frames {args.chunk_frames} --items {args.items} --claims {args.claims} "
        f"--clients {args.clients}"
    )
    RESULTS.mkdir(parents=True, exist_ok=True)
    atomic_write_text(RESULTS / "service-speed.json", json.dumps(doc, indent=2) + "\n")
    atomic_write_text(RESULTS / "service-speed.md", to_markdown(doc))
    print(json.dumps(doc, indent=2))
    return doc


if __name__ == "__main__":
    main()
