"""The review page in a real browser (headless Chromium, software WebGL) against a real
``concord serve`` with a worker: sign in, the queue, a claimed frame in every colour mode,
a box selection relabeled and submitted (the stored label must equal the edit point for
point), keyboard decisions, the project page; a wrong and a revoked key, an expired lease,
and a second reviewer on the same item.
"""

from __future__ import annotations

import hashlib
import io
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from playwright.sync_api import Browser, Page

from app.viewer_payload import unpack
from tests.integration.ui.conftest import LEASE_S, Review, new_page, sign_in

pytestmark = pytest.mark.slow

VEGETATION = 70  # raw SemanticKITTI id


def frame_view(page: Page, expr: str) -> Any:
    """Evaluate ``expr`` with ``fv`` bound to the page's frame view."""
    return page.evaluate(f"() => {{ const fv = window.concord.state.frameView; return {expr}; }}")


def wait_ready(page: Page, item_id: int | None = None) -> int:
    sel = "#canvas-wrap[data-ready]" if item_id is None else f'#canvas-wrap[data-ready="{item_id}"]'
    page.wait_for_selector(sel, timeout=20_000)
    return int(page.get_attribute("#canvas-wrap", "data-ready") or 0)


def wait_other_item(page: Page, old: int) -> int:
    page.wait_for_function(
        f"() => {{ const w = document.querySelector('#canvas-wrap');"
        f" return w && w.dataset.ready && w.dataset.ready !== '{old}'; }}",
        timeout=20_000,
    )
    return wait_ready(page)


def canvas_shot(page: Page, path: Path) -> str:
    page.locator(".frame-view").screenshot(path=str(path))
    canvas = page.locator("#cloud").screenshot()
    return hashlib.sha256(canvas).hexdigest()


def box_around_centre(sx: np.ndarray, sy: np.ndarray, w: float, h: float, want: int) -> tuple:
    """An integer screen box around the point nearest the canvas centre that holds at least
    ``want`` projected points; returns ``(x0, y0, x1, y1, indices)``."""
    on = (sx >= 0) & (sx <= w) & (sy >= 0) & (sy <= h)
    d = np.where(on, (sx - w / 2) ** 2 + (sy - h / 2) ** 2, np.inf)
    c = int(np.argmin(d))
    cx, cy = round(float(sx[c])), round(float(sy[c]))
    for half in range(4, 400, 2):
        x0, y0, x1, y1 = cx - half, cy - half, cx + half, cy + half
        inside = np.flatnonzero((sx >= x0) & (sx <= x1) & (sy >= y0) & (sy <= y1))
        if len(inside) >= want:
            return x0, y0, x1, y1, inside
    raise AssertionError("no box holds enough points")


def item_state(review: Review, item_id: int) -> dict[str, Any]:
    out: dict[str, Any] = review.admin.get(f"/api/v1/review-items/{item_id}")
    return out


def test_review_flow(review: Review, browser: Browser, shots: Path) -> None:
    page = new_page(browser)
    queue = review.queue()
    assert len(queue) == 6
    sign_in(page, review.url, review.keys["ann"])

    # --- the queue, in priority order with the reasons for each rank
    page.click(f'a.project[data-project="{review.project_id}"]')
    page.wait_for_selector("#queue tr[data-item]")
    rows = page.locator("#queue tr[data-item]")
    assert rows.count() == len(queue)
    assert [int(rows.nth(i).get_attribute("data-item") or 0) for i in range(len(queue))] == [
        q["id"] for q in queue
    ]
    first = rows.nth(0).inner_text()
    s = queue[0]["stats"]
    for value in (s["mean_confidence"], s["disagreement"], s["coverage"]):
        assert f"{value:.3f}" in first
    assert queue[0]["frame_name"] in first
    page.locator("#queue").screenshot(path=str(shots / "review-queue.png"))

    # --- open the first item from the keyboard: it is claimed with a lease
    page.keyboard.press("Enter")
    item_id = wait_ready(page, queue[0]["id"])
    page.wait_for_selector('#canvas-wrap[data-claim="held"]')
    held = item_state(review, item_id)
    assert held["status"] == "claimed" and held["lease_expires_at"] is not None
    time.sleep(LEASE_S / 3 + 1.5)  # a renewal happened: the lease moved on
    assert item_state(review, item_id)["lease_expires_at"] > held["lease_expires_at"]

    # --- every colour mode draws something different; theta greys exactly c < theta
    page.wait_for_selector("#canvas-wrap[data-neighbours]")  # the faint neighbouring scans
    assert int(page.get_attribute("#canvas-wrap", "data-neighbours") or 0) > 1000
    hashes = {}
    for key, mode in (("1", "class"), ("2", "confidence"), ("3", "votes"), ("4", "human")):
        page.keyboard.press(key)
        page.wait_for_selector(f'#canvas-wrap[data-mode="{mode}"]')
        page.wait_for_timeout(150)
        hashes[mode] = canvas_shot(page, shots / f"review-frame-{mode}.png")
    assert len(set(hashes.values())) == 4, "two colour modes drew the same picture"
    conf = np.load(io.BytesIO(review.admin.get(f"/api/v1/review-items/{item_id}/confidence")))
    page.keyboard.press("2")
    for _ in range(3):
        page.keyboard.press("=")  # theta 0.30 -> 0.45
    theta = float(page.input_value("#theta"))
    assert theta == pytest.approx(0.45)
    rgb = np.array(frame_view(page, "Array.from(fv.rgba)"), dtype=np.uint8).reshape(-1, 4)
    greyed = (rgb[:, :3] == 95).all(axis=1)  # GREY of colors.js; no viridis entry is grey
    below = conf.astype(np.float64) < theta  # the page compares in double precision
    assert np.array_equal(greyed, below)
    assert 0 < int(below.sum()) < len(conf)

    # --- hover: the tooltip names the point's class, c, votes and range
    proj = frame_view(
        page,
        "(() => { const p = fv.renderer.project();"
        " return {sx: Array.from(p.sx), sy: Array.from(p.sy), w: p.w, h: p.h}; })()",
    )
    sx, sy = np.array(proj["sx"]), np.array(proj["sy"])
    box = page.locator("#cloud").bounding_box()
    assert box is not None
    page.keyboard.press("1")
    x0, y0, x1, y1, inside = box_around_centre(sx, sy, proj["w"], proj["h"], 500)
    target = int(inside[0])
    page.mouse.move(box["x"] + sx[target], box["y"] + sy[target])
    page.wait_for_selector("#tooltip:not(.hidden)")
    tip = page.inner_text("#tooltip")
    for word in ("class:", "c:", "votes:", "of 2", "range:", "human:"):
        assert word in tip, tip

    # --- box-select ~500 points through the depth, relabel, undo, redo
    page.keyboard.press("x")  # through the depth: every point in the box
    assert "through depth" in page.inner_text("#depth-mode")
    page.keyboard.press("b")
    page.mouse.move(box["x"] + x0, box["y"] + y0)
    page.mouse.down()
    page.mouse.move(box["x"] + (x0 + x1) / 2, box["y"] + (y0 + y1) / 2, steps=3)
    page.mouse.move(box["x"] + x1, box["y"] + y1, steps=3)
    page.mouse.up()
    assert 500 <= len(inside) < 900
    page.wait_for_selector(f'#canvas-wrap[data-selected="{len(inside)}"]')
    assert frame_view(page, "Array.from(fv.selectedIndices())") == inside.tolist()
    pseudo = np.frombuffer(
        review.admin.get(f"/api/v1/review-items/{item_id}/pseudo-labels"), dtype="<u4"
    )
    page.click(f'#legend button[data-raw="{VEGETATION}"]')
    page.wait_for_selector('#canvas-wrap[data-edits="1"]')
    page.keyboard.press("Control+z")
    page.wait_for_selector('#canvas-wrap[data-edits="0"]')
    assert np.array_equal(np.array(frame_view(page, "Array.from(fv.edits.labels)")), pseudo)
    page.keyboard.press("Control+y")
    page.wait_for_selector('#canvas-wrap[data-edits="1"]')
    expected = pseudo.copy()
    expected[inside] = VEGETATION
    assert int((expected != pseudo).sum()) >= 300  # a real change, not a no-op

    # --- submit through the correct action; the stored label equals the edit point for point
    page.keyboard.press("s")
    next_id = wait_other_item(page, item_id)
    decided = item_state(review, item_id)
    assert decided["decision"] == "correct"
    stored = np.frombuffer(
        review.admin.get(
            f"/api/v1/sequences/{decided['sequence_id']}/frames/{decided['frame_index']}/label"
        ),
        dtype="<u4",
    )
    assert np.array_equal(stored, expected)

    # --- keyboard: next releases the lease, accept and reject are one key each
    page.wait_for_selector('#canvas-wrap[data-claim="held"]')
    page.keyboard.press("j")
    third = wait_other_item(page, next_id)
    assert item_state(review, next_id)["status"] == "open"  # released on leaving
    page.keyboard.press("k")
    assert wait_other_item(page, third) == next_id
    page.wait_for_selector('#canvas-wrap[data-claim="held"]')
    page.keyboard.press("a")
    after_accept = wait_other_item(page, next_id)
    assert item_state(review, next_id)["decision"] == "accept"
    page.wait_for_selector('#canvas-wrap[data-claim="held"]')
    page.keyboard.press("r")
    wait_other_item(page, after_accept)
    assert item_state(review, after_accept)["decision"] == "reject"
    page.wait_for_selector('#canvas-wrap[data-claim="held"]')

    # --- the project page: jobs, metrics over time, labeled growth, the policy
    page.click("#nav-project")
    page.wait_for_selector("#project-page[data-loaded]")
    jobs = page.locator("#jobs tr[data-job]")
    assert jobs.count() == 2
    assert page.locator('#jobs tr[data-status="succeeded"]').count() == 2
    listed = page.inner_text("#jobs")
    assert "train_teachers" in listed and "pseudo_label" in listed
    assert page.locator("#metrics circle.dot").count() == 2  # the two teachers
    growth = page.inner_text("#growth")
    assert "4 labeled now: 2 from uploads, 2 from reviews" in growth
    assert "98 more accepted or corrected frames" in page.inner_text("#policy")
    page.locator("#project-page").screenshot(path=str(shots / "review-project.png"))
    # leaving the frame view released the item that was open
    deadline = time.monotonic() + 10
    while any(q["status"] != "open" for q in review.queue()):
        assert time.monotonic() < deadline, "leaving the frame view did not release its lease"
        time.sleep(0.2)
    assert page.errors == []  # type: ignore[attr-defined]
    page.context.close()


def test_wrong_and_revoked_key(review: Review, browser: Browser) -> None:
    """A wrong key is refused at sign-in; a key revoked mid-session sends the reviewer back
    to sign in, and the page forgets it. A good key opens a project from the keyboard."""
    page = new_page(browser)
    page.goto(review.url)
    page.fill("#api-key", "ck_000000000000_not-a-key")
    page.click("#signin-button")
    page.wait_for_selector("#signin-error:has-text('not accepted')")
    assert "wrong, or it has been revoked" in page.inner_text("#signin-error")

    made = review.admin.post(
        "/api/v1/admin/keys", {"role": "annotator", "project_id": review.project_id}
    )
    sign_in(page, review.url, made["key"])
    page.keyboard.press("1")  # the first (only) project
    page.wait_for_selector("#queue")
    page.click("#nav a[href='#/projects']")
    page.wait_for_selector("#projects")
    assert review.admin.http.delete(f"/api/v1/admin/keys/{made['id']}").status_code == 200
    page.click(f'a.project[data-project="{review.project_id}"]')  # the next call is a 401
    page.wait_for_selector("#signin")
    assert "rejected" in page.inner_text("#signin-error")
    assert page.evaluate("sessionStorage.length") == 0  # the revoked key is forgotten
    page.context.close()


def open_first(page: Page, review: Review) -> int:
    page.click(f'a.project[data-project="{review.project_id}"]')
    page.wait_for_selector("#queue tr[data-item]")
    page.keyboard.press("Enter")
    return wait_ready(page)


def test_second_reviewer_sees_the_lease(review: Review, browser: Browser) -> None:
    ann, bob = new_page(browser), new_page(browser)
    sign_in(bob, review.url, review.keys["bob"])
    bob.click(f'a.project[data-project="{review.project_id}"]')
    bob.wait_for_selector("#queue tr[data-item]")  # bob's queue, loaded before ann claims
    sign_in(ann, review.url, review.keys["ann"])
    item_id = open_first(ann, review)
    ann.wait_for_selector('#canvas-wrap[data-claim="held"]')
    holder = item_state(review, item_id)["claimed_by"]

    bob.click(f'#queue tr[data-item="{item_id}"]')
    wait_ready(bob, item_id)  # bob may look at the frame...
    bob.wait_for_selector('#canvas-wrap[data-claim="refused"]')
    assert "Another reviewer is working on this frame" in bob.inner_text("#banner")
    bob.keyboard.press("a")  # ...but not decide it
    bob.keyboard.press("r")
    bob.wait_for_timeout(300)
    st = item_state(review, item_id)
    assert st["status"] == "claimed" and st["claimed_by"] == holder and st["decision"] is None

    ann.close()  # leaving the page gives the lease back
    deadline = time.monotonic() + 10
    while item_state(review, item_id)["status"] != "open":
        assert time.monotonic() < deadline, "closing the page did not release the lease"
        time.sleep(0.2)
    bob.keyboard.press("q")
    bob.wait_for_selector("#queue")
    assert bob.errors == []  # type: ignore[attr-defined]
    for p in (ann, bob):
        p.context.close()


def test_expired_lease(review: Review, browser: Browser) -> None:
    page = new_page(browser)
    sign_in(page, review.url, review.keys["ann"])
    item_id = open_first(page, review)
    page.wait_for_selector('#canvas-wrap[data-claim="held"]')

    # ann's tab loses the network: no renewals; the lease runs out and bob claims the item
    page.context.set_offline(True)
    page.wait_for_selector("#banner:has-text('Connection lost')", timeout=LEASE_S * 1000)
    bob = review.api("bob")
    deadline = time.monotonic() + LEASE_S + 10
    while bob.http.post(f"/api/v1/review-items/{item_id}/claim").status_code != 200:
        assert time.monotonic() < deadline, "the lease never expired"
        time.sleep(0.3)
    page.context.set_offline(False)
    page.wait_for_selector('#canvas-wrap[data-claim="lost"]', timeout=LEASE_S * 1000)
    assert "expired and another reviewer has claimed it" in page.inner_text("#banner")
    page.keyboard.press("a")
    page.wait_for_timeout(300)
    st = item_state(review, item_id)
    assert st["status"] == "claimed" and st["decision"] is None  # bob still holds it
    bob.post(f"/api/v1/review-items/{item_id}/release")
    assert page.errors == []  # type: ignore[attr-defined]
    page.context.close()


def test_viewer_payloads_match_the_downloads(review: Review) -> None:
    """The page's one-request frame equals the per-file downloads; the neighbouring scans
    are moved into the frame by the poses; the legend has the official colours in RGB."""
    ann = review.api("ann")
    item = review.queue()[0]
    seq, idx = item["sequence_id"], item["frame_index"]
    raw = ann.http.get(f"/api/v1/review-items/{item['id']}/viewer-frame")
    assert raw.status_code == 200 and raw.headers["content-type"] == "application/x-concord-frame"
    header, arrays = unpack(raw.content)
    scan = np.frombuffer(ann.get(f"/api/v1/sequences/{seq}/frames/{idx}/scan"), "<f4")
    assert np.array_equal(arrays["xyz"], scan.reshape(-1, 4)[:, :3])
    base = f"/api/v1/review-items/{item['id']}"
    assert np.array_equal(arrays["label"], np.frombuffer(ann.get(f"{base}/pseudo-labels"), "<u4"))
    assert np.array_equal(arrays["confidence"], np.load(io.BytesIO(ann.get(f"{base}/confidence"))))
    assert np.array_equal(arrays["votes"], np.load(io.BytesIO(ann.get(f"{base}/votes"))))
    human = np.frombuffer(ann.get(f"/api/v1/sequences/{seq}/frames/{idx}/label"), "<u4")
    assert np.array_equal(arrays["human"], human)
    assert header["point_count"] == len(human) and header["n_teachers"] == 2
    assert header["theta"] == pytest.approx(0.3) and header["lease_s"] == LEASE_S

    frames = {f["index"]: f for f in ann.get(f"/api/v1/sequences/{seq}/frames")["items"]}
    nh, near = unpack(ann.get(f"{base}/viewer-neighbours", k=1, points=2_000_000))
    assert sorted(nh["neighbour_offsets"]) == [o for o in (-1, 1) if idx + o in frames]
    for off in nh["neighbour_offsets"]:
        other = np.frombuffer(ann.get(f"/api/v1/sequences/{seq}/frames/{idx + off}/scan"), "<f4")
        xyz1 = np.c_[other.reshape(-1, 4)[:, :3], np.ones(len(other) // 4)]
        rel = np.linalg.inv(np.array(frames[idx]["pose"])) @ np.array(frames[idx + off]["pose"])
        want = (xyz1 @ rel.T)[:, :3]
        got = near["neighbours"][near["neighbour_offset"] == off].astype(np.float64)
        assert got.shape == want.shape
        order = lambda a: a[np.lexsort(np.round(a, 3).T[::-1])]  # noqa: E731 (shuffled rows)
        assert np.allclose(order(got), order(want), atol=1e-3)
    _, thin = unpack(ann.get(f"{base}/viewer-neighbours", k=2, points=1000))
    assert 0 < len(thin["neighbours"]) <= 1000

    legend = ann.get(f"/api/v1/projects/{review.project_id}/classes")
    car = next(c for c in legend["classes"] if c["name"] == "car")
    assert car["raw_id"] == 10 and car["color"] == [100, 150, 245]  # YAML holds BGR
    assert [c["train_id"] for c in legend["classes"]] == list(range(20))

    r = ann.http.get("/api/v1/review-items/999999/viewer-frame")
    assert r.status_code == 404 and r.headers["content-type"] == "application/problem+json"
    assert ann.http.get("/api/v1/projects/999/summary").status_code == 404
    root = review.stack.base_url
    assert httpx.get(f"{root}{base}/viewer-frame").status_code == 401
    page = httpx.get(review.url)
    assert page.status_code == 200
    assert "default-src 'self'" in page.headers["content-security-policy"]
    assert httpx.get(f"{root}/", follow_redirects=False).headers["location"] == "/ui/"
    for path in ("/ui/__init__.py", "/ui/%2e%2e/main.py", "/ui/js/%2E%2E/%2E%2E/routes/ui.py"):
        assert httpx.get(f"{root}{path}").status_code == 404, path


def test_lasso_brush_and_nearest_surface(review: Review, browser: Browser) -> None:
    """Lasso and brush select what they enclose; nearest-surface keeps a subset of the box
    (the points not hidden behind others); Esc clears; nothing is decided."""
    from matplotlib.path import Path as Polygon

    page = new_page(browser)
    sign_in(page, review.url, review.keys["ann"])
    item_id = open_first(page, review)
    proj = frame_view(
        page,
        "(() => { const p = fv.renderer.project();"
        " return {sx: Array.from(p.sx), sy: Array.from(p.sy), w: p.w, h: p.h}; })()",
    )
    sx, sy = np.array(proj["sx"]), np.array(proj["sy"])
    box = page.locator("#cloud").bounding_box()
    assert box is not None

    def drag(points: list[tuple[float, float]]) -> list[int]:
        page.mouse.move(box["x"] + points[0][0], box["y"] + points[0][1])
        page.mouse.down()
        for x, y in points[1:]:
            page.mouse.move(box["x"] + x, box["y"] + y, steps=4)
        page.mouse.up()
        page.wait_for_timeout(100)
        out: list[int] = frame_view(page, "Array.from(fv.selectedIndices())")
        return out

    x0, y0, x1, y1, inside = box_around_centre(sx, sy, proj["w"], proj["h"], 400)
    page.keyboard.press("b")
    assert "nearest surface" in page.inner_text("#depth-mode")  # the default
    surface = drag([(x0, y0), (x1, y1)])
    page.keyboard.press("x")
    through = drag([(x0, y0), (x1, y1)])
    assert through == inside.tolist()
    assert 0 < len(surface) <= len(through) and set(surface) <= set(through)

    page.keyboard.press("l")  # lasso, through the depth: a triangle
    tri = [(x0, y0), (x1, y0), ((x0 + x1) / 2, y1)]
    lasso = set(drag([*tri, tri[0]]))
    want = set(np.flatnonzero(Polygon(tri).contains_points(np.c_[sx, sy])).tolist())
    assert len(want) > 50 and len(lasso ^ want) <= 0.05 * len(want)  # pixel-edge rounding

    page.keyboard.press("Escape")
    page.wait_for_selector('#canvas-wrap[data-selected="0"]')
    page.keyboard.press("p")  # brush (radius 18 px) along a short stroke
    page.keyboard.press("x")  # back to nearest surface
    stroke = [(x0, y0), ((x0 + x1) / 2, (y0 + y1) / 2), (x1, y1)]
    brushed = drag(stroke)
    assert brushed
    px, py = sx[brushed], sy[brushed]
    line = np.linspace(stroke[0], stroke[-1], 200)
    dist = np.hypot(px[:, None] - line[None, :, 0], py[:, None] - line[None, :, 1]).min(1)
    assert dist.max() <= 18 + 1
    page.keyboard.press("Escape")
    page.wait_for_selector('#canvas-wrap[data-selected="0"]')
    assert page.get_attribute("#canvas-wrap", "data-edits") == "0"

    # --- the camera: orbit (drag), pan (shift-drag), zoom (wheel), top-down and reset keys
    cam = "(() => { const c = fv.renderer.camera; return [c.yaw, c.pitch, c.dist, ...c.target] })()"
    page.keyboard.press("o")
    yaw, pitch, dist, *target = frame_view(page, cam)
    cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    page.mouse.move(cx, cy)
    page.mouse.down()
    page.mouse.move(cx + 120, cy + 40, steps=6)
    page.mouse.up()
    yaw2, pitch2, *_ = frame_view(page, cam)
    assert yaw2 != pytest.approx(yaw) and pitch2 > pitch
    page.keyboard.down("Shift")
    page.mouse.down()
    page.mouse.move(cx + 200, cy + 40, steps=6)
    page.mouse.up()
    page.keyboard.up("Shift")
    assert frame_view(page, cam)[3:] != pytest.approx(target)  # panned
    page.mouse.wheel(0, 400)
    page.wait_for_timeout(100)
    assert frame_view(page, cam)[2] > dist  # zoomed out
    page.keyboard.press("t")
    assert frame_view(page, cam)[1] == pytest.approx(np.pi / 2, abs=0.01)  # top-down
    page.keyboard.press("v")
    assert frame_view(page, cam) == pytest.approx([yaw, pitch, dist, *target])
    page.keyboard.press("q")
    page.wait_for_selector("#queue")
    assert item_state(review, item_id)["decision"] is None
    assert page.errors == []  # type: ignore[attr-defined]
    page.context.close()
