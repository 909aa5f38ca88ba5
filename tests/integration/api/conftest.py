"""Fixtures: one real ``concord serve`` per test module and database backend.

``server`` is parametrized over SQLite and PostgreSQL (a fresh uniquely named database,
dropped afterwards). Uploads use a synthetic sequence from ``concord synth``.
"""

from __future__ import annotations

import subprocess
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from sqlalchemy import create_engine, func, select
from sqlalchemy.pool import NullPool

from app.db.labelsets import create_label_set, write_label_set_frame
from app.db.session import dispose_all, session_scope
from app.db.tables import Base, FrameRow, ModelVersion, ReviewItem
from app.storage import BlobStore
from models.sequence import Sequence
from tests.integration.api.archives import tar_bytes
from tests.support.servers import (
    CONCORD,
    ServerHandle,
    create_key,
    postgres_database,
    sqlite_url,
    start_server,
)

# Small limits so the size/ratio tests need only small archives.
LIMITS = {
    "CONCORD_MAX_UPLOAD_BYTES": str(3 * 1024 * 1024),
    "CONCORD_MAX_EXPANDED_BYTES": str(6 * 1024 * 1024),
    "CONCORD_MAX_EXPANSION_RATIO": "40",
    "CONCORD_MAX_JSON_BYTES": str(64 * 1024),
}


@dataclass
class Api:
    """A running server, its admin key and helpers to inspect its database and storage."""

    server: ServerHandle
    admin_key: str
    backend: str

    def client(self, key: str | None = None) -> httpx.Client:
        return self.server.client(self.admin_key if key is None else key)

    def anon(self) -> httpx.Client:
        return self.server.client(None)

    def create_project(self, name: str, **body: Any) -> int:
        with self.client() as c:
            r = c.post("/api/v1/projects", json={"name": name, **body})
        assert r.status_code == 201, r.text
        return int(r.json()["id"])

    def upload(self, project: int, folder: Path) -> dict[str, Any]:
        """Upload a sequence folder as a tar.gz; returns the created sequence."""
        body = tar_bytes(folder, folder.name)
        with self.client() as c:
            r = c.post(
                f"/api/v1/projects/{project}/sequences",
                content=body,
                headers={"Content-Type": "application/gzip"},
            )
        assert r.status_code == 201, r.text
        out: dict[str, Any] = r.json()
        return out

    def key(self, role: str, project: int | None) -> str:
        """A new key made through the admin API (the CLI path is tested on its own)."""
        with self.client() as c:
            r = c.post("/api/v1/admin/keys", json={"role": role, "project_id": project})
        assert r.status_code == 201, r.text
        return str(r.json()["key"])

    def row_counts(self) -> dict[str, int]:
        """Rows per table (read through a separate connection of the test process)."""
        engine = create_engine(self.server.database_url, poolclass=NullPool)
        try:
            with engine.connect() as conn:
                return {
                    t.name: int(conn.execute(select(func.count()).select_from(t)).scalar_one())
                    for t in Base.metadata.sorted_tables
                }
        finally:
            engine.dispose()

    def storage_listing(self) -> list[str]:
        """Every file under the storage dir (blobs and scratch), relative paths."""
        root = self.server.storage_dir
        return sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file())

    def snapshot(self) -> tuple[dict[str, int], list[str]]:
        return self.row_counts(), self.storage_listing()


def add_pseudo_labels(api: Api, pid: int, sid: int, synth_seq: Path) -> tuple[int, list[int]]:
    """A teacher with a checkpoint, a pseudo label set of frames 0-3 and their open review
    items, stored as the worker stores them; returns the model id and the item ids."""
    store = BlobStore(api.server.storage_dir)
    local = Sequence(synth_seq)
    items = []
    with session_scope(api.server.database_url) as s:
        mv = ModelVersion(
            project_id=pid,
            role="teacher",
            window_past=1,
            window_future=1,
            metrics={"miou": 0.5},
            checkpoint_blob=store.put_bytes(b"checkpoint" * 10),
        )
        s.add(mv)
        s.flush()
        ls = create_label_set(s, pid, "pseudo", model_version_id=mv.id, params={"theta": 0.5})
        frames = s.query(FrameRow).filter(FrameRow.sequence_id == sid).order_by(FrameRow.index)
        for f in list(frames)[:4]:
            labels = local.labels(f.index)
            assert labels is not None
            n = len(labels)
            lsf = write_label_set_frame(
                s,
                store,
                ls.id,
                f.id,
                labels,
                np.full(n, 0.8, np.float32),
                np.full(n, 2, np.uint8),
                theta=0.5,
                n_teachers=2,
            )
            item = ReviewItem(
                project_id=pid, frame_id=f.id, label_set_frame_id=lsf.id, priority=0.1 * f.index
            )
            s.add(item)
            f.review_status = "pending"
            s.flush()
            items.append(item.id)
        model = mv.id
    dispose_all()
    return model, items


@pytest.fixture(scope="session")
def synth_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A synthetic dataset root: sequences/00 with 6 labeled frames of 16 x 256 beams."""
    out = tmp_path_factory.mktemp("synth") / "data"
    cmd = [
        CONCORD,
        "synth",
        str(out),
        "--sequences",
        "1",
        "--frames",
        "6",
        "--beams",
        "16",
        "--columns",
        "256",
        "--seed",
        "1",
    ]
    subprocess.run(cmd, check=True, capture_output=True)
    return out


@pytest.fixture(scope="session")
def synth_seq(synth_root: Path) -> Path:
    return synth_root / "sequences" / "00"


@pytest.fixture(scope="module", params=["sqlite", "postgres"])
def api(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Api]:
    backend = request.param
    data_dir = tmp_path_factory.mktemp(f"api-{backend}")
    extra = dict(LIMITS, **getattr(request.module, "SERVER_ENV", {}))
    if backend == "sqlite":
        with start_server(data_dir, sqlite_url(data_dir), extra) as server:
            yield Api(server, create_key(server.env), backend)
    else:
        with postgres_database() as url, start_server(data_dir, url, extra) as server:
            yield Api(server, create_key(server.env), backend)


def assert_problem(
    r: httpx.Response, status: int, *, mentions: str | None = None
) -> dict[str, Any]:
    """``r`` is an RFC 9457 problem with ``status``; its detail (or member) mentions a string."""
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/problem+json"), r.headers
    body: dict[str, Any] = r.json()
    for key in ("type", "title", "status", "detail"):
        assert key in body, body
    assert body["status"] == status
    if mentions is not None:
        text = f"{body['detail']} {body.get('member', '')} {body.get('field', '')}"
        assert mentions in text, body
    return body
