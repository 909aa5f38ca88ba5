"""Speed of the review page on real-size frames: time to a drawn frame, and orbit smoothness.

Goal: a ~120,000-point frame appears within about 1 s of opening its review item, on
headless Chromium with software GL (SwiftShader), and orbiting stays smooth.

    .venv/bin/python -m bench.ui_speed [--frames 6] [--beams 64] [--columns 2176]
                                       [--screenshot docs/images/review-frame-120k.png]

Starts a real ``concord serve`` (embedded SQLite) in a scratch folder, uploads a synthetic
sequence, writes a pseudo label set and review items for its frames directly through
``app.db`` (labels = the synthetic ground truth with noise; the teachers' speed is not what
is measured here), then drives Debian's Chromium with Playwright:

* **open**: from the key press that opens an item to the frame drawn (the page's own
  timing: payload fetch, parse, GPU upload and a first draw forced to finish with a
  one-pixel read), for every item; the first open also compiles the shaders.
* **neighbours**: when the neighbouring scans (fetched after the frame is drawn) are shown.
* **orbit**: a full turn in 120 animation frames through the page's camera with the
  neighbouring scans shown: the interval between animation frames (1000 / fps), once as
  the page orbits (a random subset of the points sized to a ~25 ms draw, at half
  resolution on slow GL, while moving; everything when it stops) and once drawing every
  point at full resolution in every frame (each draw forced to finish and timed); and the
  floor: animation frames that only clear the canvas, drawing no points.

Writes ``bench/results/ui-speed.json`` and ``.md``. The machine's load average is recorded
before and after: the numbers are wall-clock on shared cores.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from playwright.sync_api import ViewportSize, sync_playwright
from sqlalchemy import select

from app.db.labelsets import create_label_set, write_label_set_frame
from app.db.session import dispose_all, session_scope
from app.db.tables import FrameRow
from app.enums import Split
from app.loop.review import PriorityWeights, review_stats, upsert_review_item
from app.storage import BlobStore
from bench.client import tar_sequence
from models.atomic import atomic_write_text
from models.classmap import ClassMap
from tests.support.servers import CONCORD, create_key, sqlite_url, start_server

RESULTS = Path(__file__).resolve().parent / "results"
CHROMIUM = os.environ.get("CONCORD_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = ["--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--no-sandbox"]
VIEWPORT: ViewportSize = {"width": 1400, "height": 860}
THETA = 0.5
TEACHERS = 3
CLEAR_ONLY = """() => new Promise((done) => {
  const gl = window.concord.state.frameView.renderer.gl, gaps = [];
  let last = performance.now(), k = 0;
  const step = () => {
    const now = performance.now();
    if (k) gaps.push(now - last);
    last = now;
    gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
    if (++k < 60) requestAnimationFrame(step); else done(gaps);
  };
  requestAnimationFrame(step);
})"""


def seed_review(db_url: str, store: BlobStore, project_id: int, sequence_id: int) -> int:
    """A pseudo label set and one review item per frame (through the domain layer, as the
    pseudo_label job writes them); returns the item count."""
    rng = np.random.default_rng(0)
    cmap = ClassMap.builtin()
    with session_scope(db_url) as s:
        ls = create_label_set(
            s, project_id, "pseudo", params={"theta": THETA, "n_teachers": TEACHERS}
        )
        frames = s.scalars(select(FrameRow).where(FrameRow.sequence_id == sequence_id)).all()
        for f in frames:
            assert f.label_blob is not None
            f.split = Split.UNLABELED  # the review queue holds frames of D^u only
            gt = store.get_raw(f.label_blob, "<u4") & np.uint32(0xFFFF)
            conf = rng.beta(4, 2, f.point_count).astype(np.float32)
            noisy = rng.random(f.point_count) < 0.1
            labels = np.where(noisy, rng.choice(np.array([40, 48, 70, 72], np.uint32),
                                                f.point_count), gt)  # fmt: skip
            labels = np.where(conf < THETA, 0, labels).astype(np.uint32)
            votes = np.clip(np.round(conf * TEACHERS), 1, TEACHERS).astype(np.uint8)
            lsf = write_label_set_frame(
                s, store, ls.id, f.id, labels, conf, votes, THETA, n_teachers=TEACHERS
            )
            st = review_stats(
                cmap.to_train(labels), conf, votes, TEACHERS, THETA, np.zeros(cmap.num_classes)
            )
            upsert_review_item(s, project_id, f.id, lsf.id, st, PriorityWeights(), TEACHERS)
        n = len(frames)
    dispose_all()
    return n


def stats(xs: list[float]) -> dict[str, float]:
    a = np.asarray(xs, dtype=np.float64)
    return {
        "median": round(float(np.median(a)), 1),
        "p95": round(float(np.percentile(a, 95)), 1),
        "max": round(float(a.max()), 1),
    }


def drive(
    base_url: str, key: str, project_id: int, items: int, shot: Path | None
) -> dict[str, Any]:
    out: dict[str, Any] = {}
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
        page = browser.new_page(viewport=VIEWPORT)
        page.goto(f"{base_url}/ui/")
        page.evaluate(
            "() => { const g = document.createElement('canvas').getContext('webgl2');"
            " const d = g.getExtension('WEBGL_debug_renderer_info');"
            " window.__gl = d ? g.getParameter(d.UNMASKED_RENDERER_WEBGL) : ''; }"
        )
        out["gl_renderer"] = page.evaluate("window.__gl")
        page.fill("#api-key", key)
        page.click("#signin-button")
        page.click(f'a.project[data-project="{project_id}"]')
        page.wait_for_selector("#queue tr[data-item]")
        walls: list[float] = []
        page.keyboard.press("Enter")
        for k in range(items):
            t0 = time.perf_counter()
            if k:
                old = page.get_attribute("#canvas-wrap", "data-ready")
                page.keyboard.press("j")
                page.wait_for_function(
                    f"() => document.querySelector('#canvas-wrap').dataset.ready"
                    f" && document.querySelector('#canvas-wrap').dataset.ready !== '{old}'"
                )
            else:
                page.wait_for_selector("#canvas-wrap[data-ready]")
            walls.append(1000 * (time.perf_counter() - t0))
        timings = page.evaluate("window.concordTimings")
        out["points"] = timings[0]["points"]
        out["open_first_ms"] = {k: round(v, 1) for k, v in timings[0].items() if k.endswith("ms")}
        warm = timings[1:]
        for part in ("fetch_ms", "prepare_ms", "first_draw_ms", "total_ms"):
            out[f"open_warm_{part}"] = stats([t[part] for t in warm])
        out["open_wall_ms_incl_key_press"] = stats(walls[1:])
        page.wait_for_selector("#canvas-wrap[data-neighbours]")
        out["neighbour_points"] = page.evaluate("window.concord.state.frameView.near.length / 3")
        out["neighbours_shown_ms"] = round(
            page.evaluate("window.concord.state.frameView.timing.neighbours_ms"), 1
        )
        for label, lod in (("orbit_motion_subset", True), ("orbit_every_point", False)):
            res = page.evaluate("(lod) => window.concord.state.frameView.benchOrbit(120, lod)", lod)
            out[f"{label}_draw_ms"] = stats(res["draws"])
            out[f"{label}_frame_interval_ms"] = stats(res["intervals"])
            out[f"{label}_fps_median"] = round(1000 / float(np.median(res["intervals"])), 1)
            out[f"{label}_share_drawn_median"] = round(float(np.median(res["fractions"])), 3)
        out.pop("orbit_motion_subset_draw_ms")  # JS submit time only: not forced to finish
        # The floor: animation frames that only clear the page's canvas (no points at all).
        out["clear_only_frame_interval_ms"] = stats(page.evaluate(CLEAR_ONLY))
        page.keyboard.press("v")
        if shot is not None:
            page.wait_for_timeout(1500)  # the full-resolution redraw after the orbit settles
            page.locator(".frame-view").screenshot(path=str(shot))
        browser.close()
    return out


def run(frames: int, beams: int, columns: int, work: Path, shot: Path | None) -> dict[str, Any]:
    data = work / "synth"
    subprocess.run(
        [CONCORD, "synth", str(data), "--sequences", "1", "--frames", str(frames),
         "--beams", str(beams), "--columns", str(columns), "--seed", "0", "--quiet"],
        check=True,
    )  # fmt: skip
    seq = data / "sequences" / "00"
    out: dict[str, Any] = {"frames": frames, "sensor": f"{beams}x{columns}"}
    with start_server(work / "srv", sqlite_url(work / "srv")) as srv:
        key = create_key(srv.env)
        with httpx.Client(base_url=srv.base_url, headers={"X-API-Key": key}, timeout=600) as c:
            pid = c.post("/api/v1/projects", json={"name": "ui-bench"}).json()["id"]
            r = c.post(
                f"/api/v1/projects/{pid}/sequences", content=tar_sequence(seq),
                headers={"Content-Type": "application/x-tar"}, params={"name": "00"},
            )  # fmt: skip
            assert r.status_code == 201, r.text
            sid = r.json()["id"]
        seed_review(srv.database_url, BlobStore(srv.storage_dir), pid, sid)
        with httpx.Client(base_url=srv.base_url, headers={"X-API-Key": key}, timeout=600) as c:
            t0 = time.perf_counter()
            c.get("/api/v1/review-items/1/viewer-frame").raise_for_status()
            out["payload_server_ms"] = round(1000 * (time.perf_counter() - t0), 1)
        out["load_average_before"] = [round(x, 2) for x in os.getloadavg()]
        out.update(drive(srv.base_url, key, pid, frames, shot))
        out["load_average_after"] = [round(x, 2) for x in os.getloadavg()]
    out["chromium"] = subprocess.run(
        [CHROMIUM, "--version"], capture_output=True, text=True
    ).stdout.strip()
    out["cpus"] = os.cpu_count()
    out["python"] = platform.python_version()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--frames", type=int, default=6, help="review items opened in turn")
    ap.add_argument("--beams", type=int, default=64)
    ap.add_argument("--columns", type=int, default=2176, help="64 x 2176: ~120k points")
    ap.add_argument("--screenshot", type=Path, default=None, help="save the frame view here")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="concord-ui-bench-") as d:
        doc = run(args.frames, args.beams, args.columns, Path(d), args.screenshot)
    doc["command"] = (
        f"python -m bench.ui_speed --frames {args.frames} --beams {args.beams} "
        f"--columns {args.columns}"
    )
    RESULTS.mkdir(parents=True, exist_ok=True)
    atomic_write_text(RESULTS / "ui-speed.json", json.dumps(doc, indent=2) + "\n")
    rows = "\n".join(f"| {k} | {json.dumps(v)} |" for k, v in doc.items() if k != "command")
    md = (
        "# Review page speed (headless Chromium, SwiftShader software GL)\n\n"
        f"`{doc['command']}`\n\n| measure | value |\n|---|---|\n{rows}\n\n"
        "Goal: a ~120k-point frame drawn within ~1 s of opening it (`open_warm_total_ms`, "
        "`open_first_ms.total_ms` includes compiling the shaders); orbiting smooth "
        "(`orbit_*_frame_interval_ms`, 16.7 ms = 60 fps); `clear_only_frame_interval_ms` is "
        "the floor of presenting a frame with no points. Wall-clock on a shared machine: "
        "see the load averages.\n"
    )
    atomic_write_text(RESULTS / "ui-speed.md", md)
    print(json.dumps(doc, indent=2))


if __name__ == "__main__":
    main()
