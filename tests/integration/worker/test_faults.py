"""Faults: one of two workers SIGKILLed mid pseudo-label job, and Redis restarted with an
empty queue.

Both run on PostgreSQL with a private redis-server (never the shared one), so a restart
touches nothing of other test runs.
"""

from __future__ import annotations

import subprocess
import time
from pathlib import Path

import pytest
from sqlalchemy import create_engine, func, select

from app.db.tables import JobChunk, LabelSet, LabelSetFrame, ReviewItem
from tests.integration.worker.conftest import RedisServer, make_dataset, stack
from tests.integration.worker.test_loop import setup_project

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def long_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """00: 40 frames (4 labeled, 36 to pseudo-label: long enough to kill mid-way); 01: 4."""
    return make_dataset(tmp_path_factory.mktemp("synth-long"), (("00", 40, 3), ("01", 4, 4)))


def test_pseudo_label_chunks_over_two_workers_survive_one_sigkilled(
    tmp_path: Path, pg_url: str, private_redis: RedisServer, long_dataset: Path
) -> None:
    """Both workers take chunks; one is SIGKILLed holding a chunk; the reconciler re-sends
    that chunk to the survivor and the job ends with one label set."""
    with stack(tmp_path, pg_url, private_redis.url, workers=2,
               extra={"CONCORD_CHUNK_FRAMES": "3"}) as st:  # fmt: skip
        api = st.api()
        pid, _s0, _s1 = setup_project(api, long_dataset, "faults")
        api.set_split(pid, {"labeled_percent": 10})
        api.wait_job(api.start_job(pid, "train_teachers")["id"], timeout_s=300)

        engine = create_engine(pg_url)
        job = api.start_job(pid, "pseudo_label")
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline:  # until both workers hold a running chunk
            with engine.connect() as db:
                running = db.execute(
                    select(JobChunk.worker, JobChunk.index).where(
                        JobChunk.job_id == job["id"], JobChunk.status == "running"
                    )
                ).all()
            if len({w for w, _i in running}) == 2:  # both take chunks
                break
            assert api.job(job["id"])["status"] in ("queued", "running")
            time.sleep(0.05)
        else:
            raise AssertionError(f"two workers never held chunks: {api.job(job['id'])}")
        victim, lost_index = running[0]
        st.kill_worker(victim.split("@")[0])  # SIGKILL: the chunk stays running, unacked
        assert api.job(job["id"])["status"] == "running"

        done = api.wait_job(job["id"], timeout_s=240)
        assert done["attempts"] == 1  # the job itself was never retried: one chunk was
        assert done["result"]["frames"] == done["progress"]["total"] == 36
        with engine.connect() as db:
            chunks = db.execute(
                select(JobChunk.index, JobChunk.status, JobChunk.attempts, JobChunk.worker)
                .where(JobChunk.job_id == job["id"])
                .order_by(JobChunk.index)
            ).all()
            sets = db.scalars(select(LabelSet.id).where(LabelSet.job_id == job["id"])).all()
            assert len(sets) == 1
            n_rows = db.scalar(
                select(func.count())
                .select_from(LabelSetFrame)
                .where(LabelSetFrame.label_set_id == sets[0])
            )
            n_frames = db.scalar(
                select(func.count(func.distinct(LabelSetFrame.frame_id))).where(
                    LabelSetFrame.label_set_id == sets[0]
                )
            )
            assert n_rows == n_frames == 36
            per_frame = db.execute(
                select(ReviewItem.frame_id, func.count())
                .where(ReviewItem.project_id == pid)
                .group_by(ReviewItem.frame_id)
            ).all()
            assert len(per_frame) == 36 and all(c == 1 for _f, c in per_frame)
            blobs = db.execute(
                select(LabelSetFrame.label_blob, LabelSetFrame.confidence_blob).where(
                    LabelSetFrame.label_set_id == sets[0]
                )
            ).all()
        engine.dispose()
        assert len(chunks) == 12 and all(c.status == "succeeded" for c in chunks)
        lost = next(c for c in chunks if c.index == lost_index)
        assert lost.attempts == 2 and lost.worker != victim  # re-sent to the survivor
        logs = "".join(p.read_text(errors="replace") for p in st.logs)
        assert "re-sent chunk" in logs and logs.count(f"job {job['id']} finalised") == 1
        store = st.data_dir / "blobs" / "sha256"
        for lab, conf in blobs:
            assert (store / lab[:2] / lab[2:4] / lab).is_file()
            assert (store / conf[:2] / conf[2:4] / conf).is_file()
        assert not list(store.rglob(".tmp-*"))  # no half-written blobs
        assert not list((st.data_dir / "work").glob(f"job-{job['id']}*"))


def test_redis_restart_with_empty_queue_is_reconciled(
    tmp_path: Path, pg_url: str, private_redis: RedisServer, tiny_dataset: Path
) -> None:
    with stack(tmp_path, pg_url, private_redis.url, workers=0) as st:
        api = st.api()
        pid, _s0, _s1 = setup_project(api, tiny_dataset, "redis-restart")
        job = api.start_job(pid, "train_teachers")  # the message sits in Redis, no worker
        queue = st.env["CONCORD_QUEUE_TRAINING"]
        depth = subprocess.run(
            ["redis-cli", "-p", str(private_redis.port), "llen", queue],
            capture_output=True,
            text=True,
            check=True,
        )
        assert depth.stdout.strip() == "1"
        private_redis.restart_empty()
        depth = subprocess.run(
            ["redis-cli", "-p", str(private_redis.port), "llen", queue],
            capture_output=True,
            text=True,
            check=True,
        )
        assert depth.stdout.strip() == "0"
        st.start_worker()
        done = api.wait_job(job["id"], timeout_s=300)
        assert done["attempts"] == 1 and len(done["result"]["teachers"]) == 2
        reconciled = "re-enqueued train_teachers job" in "".join(
            p.read_text(errors="replace") for p in st.logs
        )
        assert reconciled
