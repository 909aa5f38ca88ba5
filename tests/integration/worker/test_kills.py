"""The standing faults suite: SIGKILL of the whole worker and of its pool child during each
long job type, and PostgreSQL restarted mid-job.

Each kill asserts that the job finishes exactly once (one success logged, one attempt more,
one set of result rows) and records how long recovery took: from the kill to the job
running again under its next attempt (``recovered_s``) and to its success (``done_s``),
as pytest properties (``--junitxml``) and on stdout (``-s``). A killed pool child's message
is redelivered by Celery at once and takes the job over after ``TAKEOVER_HEARTBEATS`` missed
beats; a whole worker's message stays unacknowledged in Redis, so the reconciler re-sends
it once the heartbeat is ``CONCORD_RECONCILE_STALE_AFTER_S`` old.

One stack (PostgreSQL database, private redis-server, one worker, beat) with trained
teachers serves every kill; the PostgreSQL restart runs on a private cluster started here
with ``initdb``/``pg_ctl`` on a free port, so it never disturbs the shared server.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import signal
import subprocess
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import psycopg
import pytest
from sqlalchemy import create_engine, func, select

from app.db.tables import Job, LabelSet, LabelSetFrame, ModelVersion, ReviewItem
from bench.client import Api
from tests.integration.worker.conftest import RedisServer, Stack, make_dataset, stack
from tests.integration.worker.test_loop import setup_project
from tests.support.servers import free_port, postgres_database

pytestmark = pytest.mark.slow

PG_BIN = Path(os.environ.get("CONCORD_TEST_PG_BIN", "/usr/lib/postgresql/15/bin"))
# Per job type: params long enough to be killed mid-way, the rows one success leaves.
JOBS: dict[str, dict[str, Any]] = {
    "train_teachers": {"epochs": 6},
    "pseudo_label": {},
    "retrain": {"epochs": 2},
}


# CONCORD_FAULTS_SERVICE_TIMINGS=1: the service's default heartbeat and reconciler timings
# instead of the fast ones, to measure recovery as deployed (minutes per kill: not for CI).
SERVICE_TIMINGS = {
    "CONCORD_HEARTBEAT_INTERVAL_S": "10",
    "CONCORD_RECONCILE_INTERVAL_S": "30",
    "CONCORD_RECONCILE_STALE_AFTER_S": "120",
}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """00: 40 frames (4 labeled, 36 to pseudo-label); 01: 4 validation frames."""
    return make_dataset(tmp_path_factory.mktemp("synth-kills"), (("00", 40, 5), ("01", 4, 6)))


@dataclass
class Trained:
    st: Stack
    project_id: int
    database_url: str
    tmpdir: Path


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory, dataset: Path) -> Iterator[Trained]:
    """A running stack whose project has promoted teachers; workers' TMPDIR is private."""
    tmp = tmp_path_factory.mktemp("kills")
    worker_tmp = tmp / "tmp"
    worker_tmp.mkdir()
    timings = SERVICE_TIMINGS if os.environ.get("CONCORD_FAULTS_SERVICE_TIMINGS") else {}
    redis = RedisServer(free_port(), tmp)
    redis.start()
    try:
        with (
            postgres_database("concord_kills") as url,
            stack(tmp, url, redis.url, extra={"TMPDIR": str(worker_tmp), **timings}) as st,
        ):
            api = st.api()
            pid, _s0, _s1 = setup_project(api, dataset, "kills")
            api.set_split(pid, {"labeled_percent": 10})
            api.wait_job(api.start_job(pid, "train_teachers")["id"], timeout_s=600)
            yield Trained(st, pid, url, worker_tmp)
    finally:
        redis.stop()


def pool_child(worker: subprocess.Popen[bytes]) -> int:
    """The pid of the (one) pool process of a prefork worker."""
    path = Path(f"/proc/{worker.pid}/task/{worker.pid}/children")
    kids = path.read_text().split()
    assert len(kids) == 1, f"expected one pool child of worker {worker.pid}: {kids}"
    return int(kids[0])


def poll(api: Api, job_id: int) -> dict[str, Any] | None:
    """The job, or ``None`` while the API cannot answer (its database restarting)."""
    try:
        return api.job(job_id)
    except Exception:
        return None


def wait_mid_job(api: Api, job_id: int, timeout_s: float = 300) -> dict[str, Any]:
    """Wait until the job is running and has reported progress, unfinished."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        j = api.job(job_id)
        p = j["progress"]
        if j["status"] == "running" and p["done"] >= 1 and p["stage"] != "done":
            return j
        assert j["status"] in ("queued", "running"), j
        time.sleep(0.05)
    raise AssertionError(f"job {job_id} never got going: {api.job(job_id)}")


def wait_recovered(api: Api, job_id: int, attempt: int, timeout_s: float = 300) -> None:
    """Wait until the job runs (or ran) an attempt after ``attempt``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        j = poll(api, job_id)
        if j is not None and j["attempts"] > attempt:
            return
        time.sleep(0.05)
    raise AssertionError(f"job {job_id} not taken over after {timeout_s}s: {api.job(job_id)}")


def successes_logged(st: Stack, job_id: int) -> int:
    pattern = re.compile(rf"\bjob {job_id} succeeded\b")
    return sum(len(pattern.findall(p.read_text(errors="replace"))) for p in st.logs)


def check_rows_once(database_url: str, job: dict[str, Any]) -> None:
    """One success's rows: a model version per (role, window), one complete label set,
    at most one live review item per frame."""
    engine = create_engine(database_url)
    try:
        with engine.connect() as db:
            models = db.execute(
                select(ModelVersion.role, ModelVersion.window_past, ModelVersion.window_future)
                .where(ModelVersion.job_id == job["id"])
            ).all()  # fmt: skip
            sets = db.scalars(select(LabelSet.id).where(LabelSet.job_id == job["id"])).all()
            frames = [
                db.execute(
                    select(func.count(), func.count(func.distinct(LabelSetFrame.frame_id)))
                    .where(LabelSetFrame.label_set_id == s)
                ).one()
                for s in sets
            ]  # fmt: skip
            live = db.execute(
                select(ReviewItem.frame_id, func.count())
                .where(ReviewItem.status.in_(("open", "claimed")))
                .group_by(ReviewItem.frame_id)
                .having(func.count() > 1)
            ).all()  # fmt: skip
    finally:
        engine.dispose()
    assert len(models) == len(set(models)), models
    expected_models = {"train_teachers": 2, "pseudo_label": 0, "retrain": 3}[job["type"]]
    assert len(models) == expected_models, models
    assert len(sets) == (0 if job["type"] == "train_teachers" else 1), sets
    for n_rows, n_frames in frames:
        assert n_rows == n_frames == 36
    assert live == []


def record(record_property: Any, name: str, **figures: float) -> None:
    for k, v in figures.items():
        record_property(f"{name}.{k}", round(v, 2))
    print(f"\nrecovery {name}: " + ", ".join(f"{k}={v:.2f}s" for k, v in figures.items()))


@pytest.mark.parametrize("mode", ["child", "worker"])
@pytest.mark.parametrize("job_type", list(JOBS))
def test_sigkill_mid_job_finishes_exactly_once(
    trained: Trained, job_type: str, mode: str, record_property: Any
) -> None:
    st, api = trained.st, trained.st.api()
    if not st.workers:
        st.start_worker()
    job = api.start_job(trained.project_id, job_type, **JOBS[job_type])
    mid = wait_mid_job(api, job["id"])
    worker = st.workers[0]
    killed_dirs = set(trained.tmpdir.glob("pymp-*"))
    assert killed_dirs, "the worker claims its multiprocessing temp folder at start-up"
    t0 = time.monotonic()
    if mode == "child":
        os.kill(pool_child(worker), signal.SIGKILL)  # the main process gives the message back
    else:
        st.kill_workers()  # SIGKILL of the group: the message stays unacknowledged in Redis
        st.start_worker()
    wait_recovered(api, job["id"], mid["attempts"])
    recovered = time.monotonic() - t0
    done = api.wait_job(job["id"], timeout_s=600, poll_s=0.1)
    record(record_property, f"{job_type}-{mode}", recovered_s=recovered,
           done_s=time.monotonic() - t0)  # fmt: skip
    assert done["attempts"] == mid["attempts"] + 1
    assert successes_logged(st, job["id"]) == 1
    check_rows_once(trained.database_url, done)
    if mode == "worker":  # the restarted worker removed the killed one's pymp folder
        left = set(trained.tmpdir.glob("pymp-*"))
        assert not killed_dirs & left and len(left) == 1, (killed_dirs, left)


# ---------------------------------------------------------------------------- PostgreSQL
@dataclass
class PrivatePostgres:
    """A throw-away PostgreSQL cluster (trust auth) on a free port, owned by ``postgres``
    when run as root (initdb refuses root)."""

    root: Path
    port: int

    def _run(self, *args: str) -> None:
        pre = ["runuser", "-u", "postgres", "--"] if os.geteuid() == 0 else []
        subprocess.run([*pre, *args], check=True, capture_output=True, timeout=120)

    def ctl(self, *args: str) -> None:
        opts = f"-p {self.port} -k {self.root} -c listen_addresses=127.0.0.1 -c fsync=off"
        self._run(str(PG_BIN / "pg_ctl"), "-D", str(self.root / "data"), "-l",
                  str(self.root / "log"), "-o", opts, "-w", *args)  # fmt: skip

    def url(self, db: str) -> str:
        return f"postgresql+psycopg://postgres@127.0.0.1:{self.port}/{db}"


@contextlib.contextmanager
def private_postgres() -> Iterator[PrivatePostgres]:
    if not (PG_BIN / "initdb").is_file():
        raise RuntimeError(f"the PostgreSQL restart test needs initdb in {PG_BIN}")
    root = Path(tempfile.mkdtemp(prefix="concord-pg-"))
    if os.geteuid() == 0:
        shutil.chown(root, "postgres")
    pg = PrivatePostgres(root, free_port())
    pg._run(str(PG_BIN / "initdb"), "-D", str(root / "data"), "-A", "trust", "-U", "postgres",
            "--no-sync")  # fmt: skip
    pg.ctl("start")
    try:
        with psycopg.connect(f"host=127.0.0.1 port={pg.port} user=postgres dbname=postgres",
                             autocommit=True) as conn:  # fmt: skip
            conn.execute("CREATE DATABASE concord")
        yield pg
    finally:
        with contextlib.suppress(subprocess.CalledProcessError):
            pg.ctl("stop", "-m", "immediate")
        shutil.rmtree(root, ignore_errors=True)


def test_postgres_restarted_mid_pseudo_label_leaves_one_complete_label_set(
    tmp_path: Path, dataset: Path, record_property: Any
) -> None:
    redis = RedisServer(free_port(), tmp_path)
    redis.start()
    try:
        with private_postgres() as pg, stack(tmp_path, pg.url("concord"), redis.url) as st:
            api = st.api()
            pid, _s0, _s1 = setup_project(api, dataset, "pg-restart")
            api.set_split(pid, {"labeled_percent": 10})
            api.wait_job(api.start_job(pid, "train_teachers", epochs=1)["id"], timeout_s=600)
            job = api.start_job(pid, "pseudo_label")
            wait_mid_job(api, job["id"])
            t0 = time.monotonic()
            pg.ctl("restart", "-m", "fast")  # every connection is cut mid-job
            restarted = time.monotonic() - t0
            deadline = time.monotonic() + 600
            while (j := poll(api, job["id"])) is None or j["status"] in ("queued", "running"):
                assert time.monotonic() < deadline, "job never finished after the restart"
                time.sleep(0.1)
            record(record_property, "postgres-restart", restart_s=restarted,
                   done_s=time.monotonic() - t0)  # fmt: skip
            assert j["status"] == "succeeded", j
            assert successes_logged(st, job["id"]) == 1
            check_rows_once(pg.url("concord"), j)
            engine = create_engine(pg.url("concord"))
            with engine.connect() as db:
                retried = db.scalar(select(Job.attempts).where(Job.id == job["id"]))
            engine.dispose()
            print(f"pseudo-label job attempts after the restart: {retried}")
    finally:
        redis.stop()
