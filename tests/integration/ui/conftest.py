"""Fixtures for the review page tests: a REAL stack (uvicorn, a Celery worker, beat) with a
project taken to the review stage by its own jobs, and headless Chromium via Playwright.

The browser is Debian's ``chromium`` (``scripts/browser.sh`` installs it; Playwright never
downloads one), with SwiftShader as its software WebGL.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from playwright.sync_api import Browser, Page, ViewportSize, sync_playwright

from bench.client import Api
from tests.integration.worker.conftest import Stack, make_dataset, stack
from tests.support.servers import create_key, sqlite_url

CHROMIUM = os.environ.get("CONCORD_CHROMIUM", "/usr/bin/chromium")
# Software WebGL (no GPU on CI): ANGLE on SwiftShader.
CHROMIUM_ARGS = ["--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--no-sandbox"]
VIEWPORT: ViewportSize = {"width": 1400, "height": 860}
LEASE_S = 6  # short leases, so the expired-lease test waits seconds, not minutes
SHOTS_ENV = "CONCORD_SCREENSHOT_DIR"  # set to docs/images to refresh the committed pictures


@dataclass
class Review:
    """A stack whose project has a review queue, plus one annotator key per reviewer."""

    stack: Stack
    project_id: int
    sequence_id: int
    admin: Api
    keys: dict[str, str]

    @property
    def url(self) -> str:
        return f"{self.stack.base_url}/ui/"

    def api(self, who: str) -> Api:
        return Api(self.stack.base_url, self.keys[who])

    def queue(self) -> list[dict[str, Any]]:
        return list(self.admin.review_queue(self.project_id))


def launch(playwright: Any) -> Browser:
    """Headless Debian Chromium with software GL."""
    browser: Browser = playwright.chromium.launch(
        executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS
    )
    return browser


@pytest.fixture(scope="module")
def browser() -> Iterator[Browser]:
    if not Path(CHROMIUM).exists():
        raise RuntimeError(f"{CHROMIUM} is missing: run `bash scripts/browser.sh` (make test does)")
    with sync_playwright() as p:
        b = launch(p)
        try:
            yield b
        finally:
            b.close()


@pytest.fixture(scope="module")
def review(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Review]:
    """Embedded stack (SQLite + filesystem broker); project: sequence 00 (8 tiny frames,
    2 labeled) pseudo-labeled by 2 teachers trained for 30 steps, sequence 01 validation.
    Six review items."""
    root = tmp_path_factory.mktemp("ui")
    data = make_dataset(root / "synth", (("00", 8, 1), ("01", 4, 2)))
    extra = {"CONCORD_REVIEW_LEASE_S": str(LEASE_S)}
    with stack(root / "stack", sqlite_url(root), "filesystem://", extra=extra) as st:
        api = st.api()
        p = api.create_project(
            "review-ui", teacher_ranges=[1, 2], student_past=1, theta=0.3,
            retrain_after_n_accepted=100,
        )  # fmt: skip
        s0 = api.upload_sequence(p["id"], data / "00")
        s1 = api.upload_sequence(p["id"], data / "01")
        api.set_split(p["id"], {"labeled_percent": 25, "sequence_ids": [s0["id"]]})
        frames = [{"sequence_id": s1["id"], "index": i, "split": "validation"} for i in range(4)]
        api.set_split(p["id"], {"frames": frames})
        api.wait_job(api.start_job(p["id"], "train_teachers", steps=30)["id"], timeout_s=300)
        api.wait_job(api.start_job(p["id"], "pseudo_label")["id"], timeout_s=300)
        keys = {who: create_key(st.env, "annotator", p["id"]) for who in ("ann", "bob")}
        yield Review(st, p["id"], s0["id"], api, keys)


@pytest.fixture
def shots(tmp_path: Path) -> Path:
    """Where the tests save their screenshots: ``$CONCORD_SCREENSHOT_DIR`` or a temp dir."""
    out = Path(os.environ.get(SHOTS_ENV) or tmp_path)
    out.mkdir(parents=True, exist_ok=True)
    return out


def new_page(browser: Browser) -> Page:
    """A fresh browser context (own sessionStorage) and page; JS errors fail the test."""
    ctx = browser.new_context(viewport=VIEWPORT)
    page = ctx.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    page.errors = errors  # type: ignore[attr-defined]
    return page


def sign_in(page: Page, url: str, key: str) -> None:
    page.goto(url)
    page.fill("#api-key", key)
    page.click("#signin-button")
    page.wait_for_selector("#projects")
