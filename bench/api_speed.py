"""Speed and memory of the HTTP API on real-size scans.

Goals: an archive upload is streamed and validated without holding it in memory (server
peak RSS grows by far less than the archive), and uploads, scan downloads and the streamed
pseudo-label zip move tens of MB/s on one core.

    .venv/bin/python -m bench.api_speed [--frames 20] [--beams 64] [--columns 2048]

Starts a real ``concord serve`` on the embedded defaults (SQLite) in a scratch folder,
generates a synthetic sequence with ``concord synth``, and measures: upload of a ``.tar`` and
of a ``.tar.gz`` (wall time, MB/s, server peak RSS before/after), downloading every scan, and
the pseudo-label zip of the sequence (label sets written through ``app.db.labelsets``).
Writes ``bench/results/api-speed.json`` and ``.md``.
"""

from __future__ import annotations

import argparse
import io
import json
import platform
import shutil
import subprocess
import tarfile
import tempfile
import time
from pathlib import Path
from typing import Any, Literal

import httpx
import numpy as np

from app.db.labelsets import create_label_set, write_label_set_frame
from app.db.session import dispose_all, session_scope
from app.db.tables import FrameRow
from app.storage import BlobStore
from models.atomic import atomic_write_text
from tests.support.servers import CONCORD, create_key, sqlite_url, start_server

RESULTS = Path(__file__).resolve().parent / "results"
MB = 1e6


def peak_rss_mb(pid: int) -> float:
    """Peak resident set size (VmHWM) of a process, MB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024 / MB
    raise RuntimeError("no VmHWM")


def tar_of(seq: Path, arcname: str, mode: Literal["w", "w:gz"]) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode=mode) as tf:
        for sub in ("velodyne", "labels"):
            tf.add(seq / sub, arcname=f"{arcname}/{sub}")
        for f in ("poses.txt", "calib.txt", "times.txt"):
            tf.add(seq / f, arcname=f"{arcname}/{f}")
    return buf.getvalue()


def run(frames: int, beams: int, columns: int, work: Path) -> dict[str, Any]:
    data = work / "synth"
    subprocess.run(
        [
            CONCORD,
            "synth",
            str(data),
            "--sequences",
            "1",
            "--frames",
            str(frames),
            "--beams",
            str(beams),
            "--columns",
            str(columns),
            "--seed",
            "0",
        ],
        check=True,
        capture_output=True,
    )
    seq = data / "sequences" / "00"
    raw = tar_of(seq, "00", "w")
    # A second sequence with other content (times shifted): a repeat would be deduplicated.
    other = work / "01"
    shutil.copytree(seq, other)
    times = np.loadtxt(other / "times.txt") + 1000.0
    (other / "times.txt").write_text("".join(f"{t:.6e}\n" for t in times))
    gz = tar_of(other, "01", "w:gz")
    out: dict[str, Any] = {
        "frames": frames,
        "sensor": f"{beams}x{columns}",
        "points_per_scan_median": int(
            np.median([p.stat().st_size // 16 for p in (seq / "velodyne").glob("*.bin")])
        ),
        "tar_mb": round(len(raw) / MB, 2),
        "tar_gz_mb": round(len(gz) / MB, 2),
    }
    limits = {
        "CONCORD_MAX_UPLOAD_BYTES": str(4 * len(raw)),
        "CONCORD_MAX_EXPANDED_BYTES": str(8 * len(raw)),
    }
    with start_server(work / "srv", sqlite_url(work / "srv"), limits) as srv:
        key = create_key(srv.env)
        with httpx.Client(base_url=srv.base_url, headers={"X-API-Key": key}, timeout=600) as c:
            pid = c.post("/api/v1/projects", json={"name": "bench"}).json()["id"]
            c.get("/api/v1/projects")  # warm imports
            out["server_rss_idle_mb"] = round(peak_rss_mb(srv.process.pid), 1)
            sids = {}
            for label, body, ctype in (
                ("tar", raw, "application/x-tar"),
                ("tar_gz", gz, "application/gzip"),
            ):
                t0 = time.perf_counter()
                r = c.post(
                    f"/api/v1/projects/{pid}/sequences",
                    content=body,
                    headers={"Content-Type": ctype},
                )
                dt = time.perf_counter() - t0
                assert r.status_code == 201, r.text
                sids[label] = r.json()["id"]
                out[f"upload_{label}_s"] = round(dt, 3)
                out[f"upload_{label}_mb_per_s"] = round(len(body) / MB / dt, 1)
                out[f"server_rss_peak_after_{label}_mb"] = round(peak_rss_mb(srv.process.pid), 1)
            sid = sids["tar"]
            t0 = time.perf_counter()
            total = 0
            for i in range(frames):
                total += len(c.get(f"/api/v1/sequences/{sid}/frames/{i}/scan").content)
            dt = time.perf_counter() - t0
            out["scan_download_mb_per_s"] = round(total / MB / dt, 1)
            out["scan_download_ms_per_frame"] = round(1000 * dt / frames, 2)

            store = BlobStore(srv.storage_dir)
            rng = np.random.default_rng(0)
            with session_scope(srv.database_url) as s:
                ls = create_label_set(s, pid, "pseudo")
                for f in s.query(FrameRow).filter(FrameRow.sequence_id == sid):
                    n = f.point_count
                    lab = rng.choice(np.array([40, 50, 70], np.uint32), n)
                    conf = rng.random(n, dtype=np.float32)
                    votes = np.full(n, 3, np.uint8)  # agreement counts: all 3 teachers agree
                    write_label_set_frame(
                        s, store, ls.id, f.id, lab, conf, votes, theta=0.5, n_teachers=3
                    )
            dispose_all()
            t0 = time.perf_counter()
            zsize = 0
            with c.stream(
                "GET", f"/api/v1/sequences/{sid}/pseudo-labels.zip", params={"min_confidence": 0.3}
            ) as r:
                for chunk in r.iter_bytes():
                    zsize += len(chunk)
            dt = time.perf_counter() - t0
            out["zip_mb"] = round(zsize / MB, 2)
            out["zip_s"] = round(dt, 3)
            out["zip_mb_per_s"] = round(zsize / MB / dt, 1)
            out["server_rss_peak_end_mb"] = round(peak_rss_mb(srv.process.pid), 1)
    out["rss_growth_during_uploads_mb"] = round(
        out["server_rss_peak_after_tar_gz_mb"] - out["server_rss_idle_mb"], 1
    )
    out["python"] = platform.python_version()
    out["cpu"] = platform.processor() or platform.machine()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--beams", type=int, default=64)
    ap.add_argument("--columns", type=int, default=2048)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="concord-api-bench-") as d:
        doc = run(args.frames, args.beams, args.columns, Path(d))
    cmd = (
        f"python -m bench.api_speed --frames {args.frames} --beams {args.beams} "
        f"--columns {args.columns}"
    )
    doc["command"] = cmd
    RESULTS.mkdir(parents=True, exist_ok=True)
    atomic_write_text(RESULTS / "api-speed.json", json.dumps(doc, indent=2) + "\n")
    rows = "\n".join(f"| {k} | {v} |" for k, v in doc.items() if k != "command")
    md = (
        "# HTTP API speed and memory (embedded SQLite, one server process)\n\n"
        f"`{cmd}`\n\n| measure | value |\n|---|---|\n{rows}\n\n"
        "`rss_growth_during_uploads_mb` is the server's peak-RSS growth while receiving, "
        "unpacking and validating both archives: bodies are streamed to disk, never held.\n"
    )
    atomic_write_text(RESULTS / "api-speed.md", md)
    print(json.dumps(doc, indent=2))


if __name__ == "__main__":
    main()
