"""Evaluate and export jobs fanned out over two real worker processes (PostgreSQL, a
private redis-server, uvicorn, beat): both workers take chunks and the result equals the
one-chunk result; cancelling stops the chunks that have not started; a chunk lost with its
worker is re-sent by the reconciler. Tiny frames: each job takes seconds.

The cancel and lost-chunk tests run a job's parent task in this process (the chunk rows,
the plan and the messages are the real ones) so that they can hold the messages back or
lose one; everything else runs in the stack's workers.
"""

from __future__ import annotations

import datetime as dt
import re
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import select, update

from app.db.session import dispose_all, session_scope
from app.db.tables import JobChunk, utcnow
from app.enums import JobType
from app.loop import chunks as chunks_module
from app.loop.enqueue import try_send_chunk
from app.loop.job_bodies import BODIES
from app.loop.jobs import create_job_row, run_job
from app.settings import Settings
from app.storage import BlobStore
from tests.integration.worker.conftest import RedisServer, Stack, stack
from tests.integration.worker.test_loop import setup_project
from tests.support.servers import free_port, postgres_database

pytestmark = pytest.mark.slow


class Loop:
    """The module's stack: two workers, a project with promoted teachers and one complete
    pseudo-label set (so export has something to export)."""

    def __init__(self, st: Stack, pid: int, settings: Settings) -> None:
        self.st, self.pid, self.settings = st, pid, settings
        self.api = st.api()

    def chunks(self, job_id: int) -> list[Any]:
        with session_scope(self.settings.database_url) as db:
            return list(
                db.execute(
                    select(
                        JobChunk.id, JobChunk.index, JobChunk.status, JobChunk.attempts,
                        JobChunk.worker, JobChunk.started_at, JobChunk.result,
                    ).where(JobChunk.job_id == job_id).order_by(JobChunk.index)
                ).all()
            )  # fmt: skip

    def logs(self) -> str:
        return "".join(p.read_text(errors="replace") for p in self.st.logs)

    def job_row(self, job_type: JobType, **params: Any) -> int:
        """A queued job with no message: only this process runs its parent."""
        with session_scope(self.settings.database_url) as db:
            job, _ = create_job_row(db, self.pid, job_type, params)
            return int(job.id)

    def run_parent(self, job_id: int, job_type: JobType) -> None:
        out = run_job(job_id, BODIES[job_type], self.settings, lambda j, d: None)
        assert out.kind == "deferred", out


@pytest.fixture(scope="module")
def loop(tmp_path_factory: pytest.TempPathFactory, tiny_dataset: Path) -> Iterator[Loop]:
    tmp = tmp_path_factory.mktemp("fanout")
    redis = RedisServer(free_port(), tmp)
    redis.start()
    try:
        with (
            postgres_database("concord_fanout") as url,
            stack(tmp, url, redis.url, workers=2, extra={"CONCORD_CHUNK_FRAMES": "1"}) as st,
        ):
            api = st.api()
            pid, _s0, _s1 = setup_project(api, tiny_dataset, "fanout")
            api.wait_job(api.start_job(pid, "train_teachers")["id"], timeout_s=300)
            api.wait_job(api.start_job(pid, "pseudo_label")["id"], timeout_s=300)
            names = {k[len("CONCORD_") :].lower(): v for k, v in st.env.items()
                     if k.startswith("CONCORD_")}  # fmt: skip
            settings = Settings(**names)  # this process talks to the stack's DB and broker
            yield Loop(st, pid, settings)
    finally:
        dispose_all()
        redis.stop()


def _both_workers(loop: Loop, job_id: int) -> set[str]:
    return {str(c.worker) for c in loop.chunks(job_id)}


def test_evaluate_over_two_workers_equals_one_chunk_and_loads_models_once(loop: Loop) -> None:
    api = loop.api
    many = api.wait_job(api.start_job(loop.pid, "evaluate", chunk_frames=1)["id"], timeout_s=300)
    one = api.wait_job(api.start_job(loop.pid, "evaluate", chunk_frames=100)["id"], timeout_s=300)
    assert many["result"] == one["result"]  # integer confusion counts, summed: exact
    models = many["result"]["models"]
    assert len(models) == 2 and all(m["scans"] == 4 for m in models.values())
    assert 0.0 <= next(iter(models.values()))["miou"] <= 1.0
    rows = loop.chunks(many["id"])
    assert len(rows) == 4 and all(c.status == "succeeded" for c in rows)
    assert len(_both_workers(loop, many["id"])) == 2  # both workers took chunks
    assert many["progress"]["total"] == many["progress"]["done"] == 4
    assert many["progress"]["chunks"] == many["progress"]["chunks_done"] == 4
    assert len(loop.chunks(one["id"])) == 1
    for mv, res in models.items():  # the finaliser stored the metric once
        assert api.get(f"/api/v1/models/{mv}")["metrics"]["eval_miou"] == res["miou"]
    # Teachers load once per worker process, whatever the number of chunks it ran (the
    # pseudo-label chunks before included): one "loaded" line per (process, checkpoint).
    loads = Counter(re.findall(r"model (\w+) loaded in process (\d+)", loop.logs()))
    assert loads and max(loads.values()) == 1
    assert len({pid for _blob, pid in loads}) == 2


def test_export_over_two_workers_is_the_http_zip_byte_for_byte(loop: Loop) -> None:
    api = loop.api
    many = api.wait_job(api.start_job(loop.pid, "export", chunk_frames=1)["id"], timeout_s=300)
    one = api.wait_job(api.start_job(loop.pid, "export", chunk_frames=100)["id"], timeout_s=300)
    assert many["result"] == one["result"]  # the same blob: the same bytes
    res = many["result"]
    assert res["frames"] == 12 and res["sources"] == {"pseudo": 6, "human": 6}
    store = BlobStore(loop.settings.blob_dir)
    http_zip = api.get(
        f"/api/v1/projects/{loop.pid}/pseudo-labels.zip", label_set_id=res["label_set_id"]
    )
    assert store.get_bytes(res["blob"]) == http_zip
    rows = loop.chunks(many["id"])
    assert len(rows) == 12 and len(_both_workers(loop, many["id"])) == 2
    assert many["progress"]["chunks_done"] == 12 and many["progress"]["done"] == 12
    # the parts were scratch: gone once the archive committed
    assert not any(store.exists(str(c.result["part"])) for c in rows)


@pytest.mark.parametrize("job_type", [JobType.EVALUATE, JobType.EXPORT])
def test_cancel_stops_the_chunks_that_have_not_started(
    loop: Loop, job_type: JobType, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The parent fans out; the messages are held back until the job is cancelled, then
    delivered: every worker drops them, no chunk ever starts, the job stays cancelled."""
    held: list[tuple[int, str]] = []
    monkeypatch.setattr(
        chunks_module, "try_send_chunk", lambda cid, jt, *_a: held.append((cid, jt)) or True
    )
    jid = loop.job_row(job_type, chunk_frames=1)
    loop.run_parent(jid, job_type)
    assert len(held) == len(loop.chunks(jid)) >= 4
    loop.api.post(f"/api/v1/jobs/{jid}/cancel")
    for cid, jt in held:
        assert try_send_chunk(cid, jt, settings=loop.settings)
    deadline = time.monotonic() + 60
    skipped = [f"chunk {cid}: not queued or its job not running; skipping" for cid, _ in held]
    while not all(s in loop.logs() for s in skipped):  # every message reached a worker
        assert time.monotonic() < deadline, "chunk messages were not consumed"
        time.sleep(0.2)
    rows = loop.chunks(jid)
    assert all(c.status == "cancelled" and c.attempts == 0 for c in rows)
    assert all(c.started_at is None for c in rows)
    job = loop.api.job(jid)
    assert job["status"] == "cancelled" and job["result"] == {}


@pytest.mark.parametrize("job_type", [JobType.EVALUATE, JobType.EXPORT])
def test_a_chunk_lost_with_its_worker_is_resent_by_the_reconciler(
    loop: Loop, job_type: JobType, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Chunk 0's worker died holding it: the row says running, its heartbeat stops and its
    message is gone. The other chunks run; the reconciler re-sends chunk 0 once it is
    stale; the job then finishes once with the one-chunk result."""
    lost: list[int] = []

    def send(cid: int, jt: str, *_a: Any) -> bool:
        if not lost:
            lost.append(cid)
            return True
        return try_send_chunk(cid, jt, settings=loop.settings)

    monkeypatch.setattr(chunks_module, "try_send_chunk", send)
    jid = loop.job_row(job_type, chunk_frames=1)
    loop.run_parent(jid, job_type)
    then = utcnow() - dt.timedelta(seconds=1)
    with session_scope(loop.settings.database_url) as db:
        db.execute(
            update(JobChunk)
            .where(JobChunk.id == lost[0])
            .values(status="running", attempts=1, worker="dead@host", started_at=then,
                    heartbeat_at=then)
        )  # fmt: skip
    done = loop.api.wait_job(jid, timeout_s=120)
    rows = loop.chunks(jid)
    first = next(c for c in rows if c.id == lost[0])
    assert first.attempts == 2 and first.worker != "dead@host"
    assert all(c.status == "succeeded" for c in rows)
    assert f"re-sent chunk {lost[0]} " in loop.logs()
    assert loop.logs().count(f"job {jid} finalised") == 1
    one = loop.api.wait_job(
        loop.api.start_job(loop.pid, str(job_type), chunk_frames=100)["id"], timeout_s=300
    )
    assert done["result"] == one["result"]
