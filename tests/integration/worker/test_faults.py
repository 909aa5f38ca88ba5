"""Faults: a worker SIGKILLed mid-job, and Redis restarted with an empty queue.

Both run on PostgreSQL with a private redis-server (never the shared one), so a restart
touches nothing of other test runs.
"""

from __future__ import annotations

import subprocess
import time
from pathlib import Path

import pytest
from sqlalchemy import create_engine, func, select

from app.db.tables import LabelSet, LabelSetFrame, ReviewItem
from tests.integration.worker.conftest import RedisServer, make_dataset, stack
from tests.integration.worker.test_loop import setup_project

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def long_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """00: 40 frames (4 labeled, 36 to pseudo-label: long enough to kill mid-way); 01: 4."""
    return make_dataset(tmp_path_factory.mktemp("synth-long"), (("00", 40, 3), ("01", 4, 4)))


def test_sigkill_mid_pseudo_label_finishes_with_one_label_set(
    tmp_path: Path, pg_url: str, private_redis: RedisServer, long_dataset: Path
) -> None:
    with stack(tmp_path, pg_url, private_redis.url) as st:
        api = st.api()
        pid, _s0, _s1 = setup_project(api, long_dataset, "faults")
        api.set_split(pid, {"labeled_percent": 10})
        api.wait_job(api.start_job(pid, "train_teachers")["id"], timeout_s=300)

        job = api.start_job(pid, "pseudo_label")
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            j = api.job(job["id"])
            if j["status"] == "running" and j["progress"]["done"] >= 2:
                break
            assert j["status"] in ("queued", "running"), j
            time.sleep(0.05)
        else:
            raise AssertionError(f"pseudo-label job never got going: {api.job(job['id'])}")
        total = j["progress"]["total"]
        assert j["progress"]["done"] < total, "job finished before it could be killed"
        st.kill_workers()  # SIGKILL: no cleanup, the broker message stays unacknowledged
        killed_at = api.job(job["id"])
        assert killed_at["status"] == "running"

        st.start_worker()
        done = api.wait_job(job["id"], timeout_s=180)
        assert done["attempts"] == 2
        assert done["result"]["frames"] == total == 36

        engine = create_engine(pg_url)
        with engine.connect() as db:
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
        store = st.data_dir / "blobs" / "sha256"
        for lab, conf in blobs:
            assert (store / lab[:2] / lab[2:4] / lab).is_file()
            assert (store / conf[:2] / conf[2:4] / conf).is_file()
        # No half-written blobs and no leftover work folder of the killed attempt.
        assert not list(store.rglob(".tmp-*"))
        assert not (st.data_dir / "work" / f"job-{job['id']}").exists()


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
