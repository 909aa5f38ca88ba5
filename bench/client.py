"""A small HTTP client for the Concord API, shared by ``bench.demo`` and the worker tests.

Only what the review/retrain loop needs: upload a SemanticKITTI sequence folder as a tar,
set splits, start jobs and wait for them, walk the review queue, decide items.
"""

from __future__ import annotations

import io
import tarfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx

TERMINAL = ("succeeded", "failed", "cancelled")


def tar_sequence(folder: Path, include_labels: bool = True) -> bytes:
    """A tar of a sequence folder (``velodyne/``, ``labels/``, ``poses.txt``, ``calib.txt``)."""
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tf:
        for part in ("velodyne", "labels", "poses.txt", "calib.txt", "times.txt"):
            p = folder / part
            if not p.exists() or (part == "labels" and not include_labels):
                continue
            tf.add(p, arcname=f"{folder.name}/{part}")
    return buf.getvalue()


class Api:
    """Thin wrapper over ``httpx.Client``; every non-2xx response raises with its body."""

    def __init__(self, base_url: str, key: str, timeout: float = 120.0) -> None:
        self.http = httpx.Client(base_url=base_url, headers={"X-API-Key": key}, timeout=timeout)

    def close(self) -> None:
        self.http.close()

    def _ok(self, r: httpx.Response) -> Any:
        if r.status_code >= 400:
            raise RuntimeError(f"{r.request.method} {r.request.url}: {r.status_code} {r.text}")
        ctype = r.headers.get("content-type", "")
        return r.json() if "json" in ctype else r.content

    def get(self, path: str, **params: Any) -> Any:
        return self._ok(self.http.get(path, params=params))

    def post(self, path: str, json: Any = None, **kw: Any) -> Any:
        return self._ok(self.http.post(path, json=json, **kw))

    def create_project(self, name: str, **settings: Any) -> dict[str, Any]:
        out: dict[str, Any] = self.post("/api/v1/projects", {"name": name, **settings})
        return out

    def upload_sequence(self, project_id: int, folder: Path, name: str | None = None) -> Any:
        return self.post(
            f"/api/v1/projects/{project_id}/sequences",
            content=tar_sequence(folder),
            headers={"Content-Type": "application/x-tar"},
            params={"name": name or folder.name},
        )

    def set_split(self, project_id: int, body: dict[str, Any]) -> Any:
        return self._ok(self.http.put(f"/api/v1/projects/{project_id}/split", json=body))

    def start_job(self, project_id: int, job_type: str, **params: Any) -> dict[str, Any]:
        job: dict[str, Any] = self.post(
            f"/api/v1/projects/{project_id}/jobs", {"type": job_type, "params": params}
        )
        return job

    def job(self, job_id: int) -> dict[str, Any]:
        out: dict[str, Any] = self.get(f"/api/v1/jobs/{job_id}")
        return out

    def wait_job(
        self, job_id: int, timeout_s: float = 600.0, poll_s: float = 0.5
    ) -> dict[str, Any]:
        """Poll until the job is terminal; raises on timeout or when it did not succeed."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            job = self.job(job_id)
            if job["status"] in TERMINAL:
                if job["status"] != "succeeded":
                    raise RuntimeError(f"job {job_id} {job['status']}: {job['error']}")
                return job
            time.sleep(poll_s)
        raise TimeoutError(f"job {job_id} not finished after {timeout_s} s: {self.job(job_id)}")

    def jobs(self, project_id: int, **filters: Any) -> list[dict[str, Any]]:
        page: dict[str, Any] = self.get(f"/api/v1/projects/{project_id}/jobs", **filters)
        items: list[dict[str, Any]] = page["items"]
        return items

    def review_queue(self, project_id: int, limit: int = 50) -> Iterator[dict[str, Any]]:
        """Every item of the queue, page by page (highest priority first)."""
        cursor = None
        while True:
            params: dict[str, Any] = {"limit": limit}
            if cursor:
                params["cursor"] = cursor
            page = self.get(f"/api/v1/projects/{project_id}/review-queue", **params)
            yield from page["items"]
            cursor = page["next_cursor"]
            if not cursor:
                return

    def decide(self, item_id: int, decision: str, label: bytes | None = None) -> Any:
        if decision == "correct":
            assert label is not None
            files = {"file": ("corrected.label", label, "application/octet-stream")}
            return self.post(f"/api/v1/review-items/{item_id}/correct", files=files)
        return self.post(f"/api/v1/review-items/{item_id}/{decision}")
