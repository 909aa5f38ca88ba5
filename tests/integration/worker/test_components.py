"""Worker building blocks against a real database (SQLite file) and the real filesystem
broker: claim/ownership, cancellation, the reconciler, the locked retrain policy check."""

from __future__ import annotations

import datetime as dt
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import select

from app.db.labelsets import create_label_set, latest_complete_pseudo_set
from app.db.migrate import upgrade
from app.db.session import dispose_all, session_scope
from app.db.tables import FrameRow, Job, Project, ReviewItem, SequenceRow, utcnow
from app.loop.enqueue import visibility_timeout_s
from app.loop.jobs import JobContext, JobStoppedError, claim
from app.loop.materialize import materialize
from app.loop.retrain import maybe_schedule_retrain, retrain_due
from app.settings import Settings
from app.storage import open_store
from models.classmap import ClassMap
from models.sequence import Sequence
from worker.celery_app import beat_schedule, celery_config, make_celery, sender
from worker.reconciler import reconcile


def _due(settings: Settings, project_id: int, now: dt.datetime | None = None) -> str | None:
    with session_scope(settings.database_url) as db:
        return retrain_due(db, project_id, now)


@pytest.fixture
def settings(tmp_path: Path) -> Iterator[Settings]:
    s = Settings(
        data_dir=tmp_path,
        broker_url="filesystem://",
        reconcile_stale_after_s=60,
        queue_training=f"training-{tmp_path.name}",
        queue_inference=f"inference-{tmp_path.name}",
    )
    upgrade(s.database_url)
    yield s
    dispose_all()


def _project(s: Settings, **kw: object) -> int:
    with session_scope(s.database_url) as db:
        p = Project(name="p", class_map_name="semantic-kitti",
                    class_map_yaml=ClassMap.builtin().to_yaml(), **kw)  # fmt: skip
        db.add(p)
        db.flush()
        return int(p.id)


def _job(s: Settings, pid: int, status: str = "queued", age_s: float = 0.0, **kw: object) -> int:
    with session_scope(s.database_url) as db:
        seen = utcnow() - dt.timedelta(seconds=age_s)
        job = Job(project_id=pid, type="pseudo_label", status=status, heartbeat_at=seen,
                  created_at=seen, **kw)  # fmt: skip
        db.add(job)
        db.flush()
        return int(job.id)


def _get(s: Settings, job_id: int) -> Job:
    with session_scope(s.database_url) as db:
        job = db.get(Job, job_id)
        assert job is not None
        db.expunge(job)
        return job


def test_celery_config_reliability_settings(settings: Settings) -> None:
    conf = celery_config(settings)
    assert conf["task_acks_late"] and conf["task_reject_on_worker_lost"]
    assert conf["worker_prefetch_multiplier"] == 1
    assert conf["task_routes"]["concord.train_teachers"]["queue"] == settings.queue_training
    assert conf["task_routes"]["concord.pseudo_label"]["queue"] == settings.queue_inference
    # beat's ticks never wait behind a job: their own queue, in the schedule and the routes
    for task in ("concord.reconcile", "concord.retrain_tick"):
        assert conf["task_routes"][task]["queue"] == settings.queue_control
    assert {e["options"]["queue"] for e in beat_schedule(settings).values()} == {
        settings.queue_control
    }
    assert settings.queue_control not in (settings.queue_training, settings.queue_inference)
    assert (settings.data_dir / "broker" / "data").is_dir()
    redis = settings.model_copy(update={"broker_url": "redis://127.0.0.1:6379/15"})
    vt = celery_config(redis)["broker_transport_options"]["visibility_timeout"]
    assert vt == visibility_timeout_s(redis) > redis.task_hard_time_limit_s


def test_claim_is_exclusive_and_writes_need_ownership(settings: Settings) -> None:
    pid = _project(settings)
    jid = _job(settings, pid)
    info = claim(jid, settings)
    assert info is not None and info.attempt == 1
    import logging

    ctx = JobContext(info, settings, logging.LoggerAdapter(logging.getLogger("t"), {}))
    ctx.progress("stage", 1, 2)
    assert _get(settings, jid).progress["done"] == 1
    with session_scope(settings.database_url) as db:  # what POST /cancel does
        job = db.get(Job, jid)
        assert job is not None
        job.status = "cancelled"
    with pytest.raises(JobStoppedError):
        ctx.progress("stage", 2, 2)
    assert _get(settings, jid).status == "cancelled"


def test_reconciler_requeues_only_stale_jobs(settings: Settings) -> None:
    pid = _project(settings)
    lost_queued = _job(settings, pid, "queued", age_s=600)
    dead_running = _job(settings, pid, "running", age_s=600, attempts=1)
    fresh = _job(settings, pid, "running", age_s=1, attempts=1)
    done = _job(settings, pid, "succeeded", age_s=600)
    app = make_celery(settings)
    sent = reconcile(settings, app=app)
    assert sorted(sent) == [lost_queued, dead_running]
    assert _get(settings, dead_running).status == "queued"
    assert _get(settings, fresh).status == "running"
    assert _get(settings, done).status == "succeeded"
    # The messages really are in the filesystem broker.
    msgs = list((settings.data_dir / "broker" / "data").glob("*.msg"))
    assert len(msgs) == 2
    # A second pass right away finds nothing stale (the re-enqueue touched the heartbeat).
    assert reconcile(settings, app=app) == []
    # The re-queued job can be claimed again, as a new attempt.
    info = claim(dead_running, settings)
    assert info is not None and info.attempt == 2


def test_retrain_policy_count_trigger_creates_one_job(settings: Settings) -> None:
    pid = _project(settings, retrain_after_n_accepted=2)
    app = make_celery(settings)
    assert _due(settings, pid) is None
    with session_scope(settings.database_url) as db:
        from app.db.tables import FrameRow, LabelSet, LabelSetFrame, SequenceRow

        seq = SequenceRow(project_id=pid, name="s")
        db.add(seq)
        db.flush()
        ls = LabelSet(project_id=pid, kind="pseudo")
        db.add(ls)
        db.flush()
        for i, decision in enumerate(("accept", "correct", "reject")):
            fr = FrameRow(sequence_id=seq.id, index=i, name=f"{i:06d}", point_count=1,
                          scan_blob="0" * 64, pose=[[1, 0, 0, 0]] * 4)  # fmt: skip
            db.add(fr)
            db.flush()
            lsf = LabelSetFrame(label_set_id=ls.id, frame_id=fr.id, label_blob="0" * 64)
            db.add(lsf)
            db.flush()
            db.add(ReviewItem(project_id=pid, frame_id=fr.id, label_set_frame_id=lsf.id,
                              priority=0.5, status="decided", decision=decision,
                              decided_at=utcnow()))  # fmt: skip
    assert _due(settings, pid) == "count"
    first = maybe_schedule_retrain(pid, settings, sender=sender(app))
    assert first is not None
    assert maybe_schedule_retrain(pid, settings, sender=sender(app)) is None  # one active at a time
    with session_scope(settings.database_url) as db:
        jobs = db.scalars(select(Job).where(Job.type == "retrain")).all()
        assert [j.params["trigger"] for j in jobs] == ["count"]
        jobs[0].status = "succeeded"
    # Decisions counted since the last retraining: none new, so nothing is due.
    assert _due(settings, pid) is None


def test_retrain_policy_cron_trigger(settings: Settings) -> None:
    pid = _project(settings, retrain_cron="* * * * *")
    later = utcnow() + dt.timedelta(minutes=2)
    assert _due(settings, pid, now=later) == "cron"
    assert maybe_schedule_retrain(pid, settings, now=later, sender=sender(make_celery(settings)))


def test_policy_retrain_takes_the_project_retrain_params(settings: Settings) -> None:
    defaults = {"warm_start": True, "target_precision": 0.95, "steps": 40}
    pid = _project(settings, retrain_cron="* * * * *", retrain_params=defaults)
    later = utcnow() + dt.timedelta(minutes=2)
    job_id = maybe_schedule_retrain(pid, settings, now=later, sender=sender(make_celery(settings)))
    assert job_id is not None
    assert _get(settings, job_id).params == {**defaults, "trigger": "cron"}


def test_transient_errors_retry_with_backoff_then_fail(
    settings: Settings, monkeypatch: pytest.MonkeyPatch
) -> None:
    from sqlalchemy.exc import OperationalError

    from app.settings import get_settings
    from worker.base import job_task

    for k, v in {
        "CONCORD_DATA_DIR": str(settings.data_dir),
        "CONCORD_BROKER_URL": "filesystem://",
        "CONCORD_QUEUE_INFERENCE": settings.queue_inference,
        "CONCORD_TASK_MAX_RETRIES": "1",
        "CONCORD_HEARTBEAT_INTERVAL_S": "0.1",
    }.items():
        monkeypatch.setenv(k, v)
    get_settings.cache_clear()
    try:
        app = make_celery(get_settings())
        calls: list[int] = []

        def flaky(ctx: JobContext) -> dict[str, object]:
            calls.append(ctx.job.attempt)
            raise OperationalError("SELECT 1", {}, Exception("database is restarting"))

        task = job_task(app, "concord.test_flaky")(flaky)
        pid = _project(settings)
        jid = _job(settings, pid)
        task.run_job(jid, flaky)
        job = _get(settings, jid)
        assert job.status == "queued" and job.attempts == 1
        assert job.error is not None and "retrying after" in job.error
        msgs = list((settings.data_dir / "broker" / "data").glob("*.msg"))
        assert len(msgs) == 1  # the delayed retry message
        task.run_job(jid, flaky)  # attempt 2 > max retries 1: fails for good
        job = _get(settings, jid)
        assert job.status == "failed" and "retries exhausted" in (job.error or "")
        assert calls == [1, 2]

        def bad_input(ctx: JobContext) -> dict[str, object]:
            raise ValueError("frame 3: 10 labels for 12 points")

        jid2 = _job(settings, pid)
        task.run_job(jid2, bad_input)  # not transient: fails at once, no retry
        job = _get(settings, jid2)
        assert job.status == "failed" and job.attempts == 1 and "10 labels" in (job.error or "")
    finally:
        get_settings.cache_clear()


def test_latest_label_set_skips_sets_of_unfinished_jobs(settings: Settings) -> None:
    """A student or an export must never use the partial set of a job that did not succeed."""
    pid = _project(settings)
    with session_scope(settings.database_url) as db:
        assert latest_complete_pseudo_set(db, pid) is None
    sets, jobs = {}, {}
    for status in ("succeeded", "cancelled", "failed", "running", "queued"):
        jobs[status] = _job(settings, pid, status=status)
        with session_scope(settings.database_url) as db:
            sets[status] = int(create_label_set(db, pid, "pseudo", job_id=jobs[status]).id)
    with session_scope(settings.database_url) as db:
        create_label_set(db, pid, "human")  # newest, but not a pseudo set
        assert latest_complete_pseudo_set(db, pid) == sets["succeeded"]
        assert latest_complete_pseudo_set(db, pid + 1) is None
        running = db.get(Job, jobs["running"])
        assert running is not None
        running.status = "succeeded"  # it finished: its set is whole now
    with session_scope(settings.database_url) as db:
        assert latest_complete_pseudo_set(db, pid) == sets["running"]


def test_materialized_view_has_the_frame_times_only_when_every_frame_has_one(
    settings: Settings,
) -> None:
    """The encoder's radius follows times.txt, so the view the tasks train on must carry it."""
    pid = _project(settings)
    store = open_store(settings.storage_dir)
    scan = store.put_bytes(np.zeros((4, 4), dtype=np.float32).tobytes())
    with session_scope(settings.database_url) as db:
        seq = SequenceRow(project_id=pid, name="drive", frame_count=3)
        for i, t in enumerate(1.7e9 + np.array([0.0, 0.4, 0.8])):  # 2.5 Hz, epoch seconds
            pose = np.eye(4).tolist()
            seq.frames.append(
                FrameRow(
                    index=i,
                    name=f"{i:06d}",
                    point_count=4,
                    scan_blob=scan,
                    pose=pose,
                    time_s=float(t),
                )
            )
        db.add(seq)
    work = settings.data_dir / "view"
    with session_scope(settings.database_url) as db:
        root = next(iter(materialize(db, store, pid, work).sequences.values())).root
    window = Sequence(root).window(1, 1, 1)
    assert window.seconds == pytest.approx({-1: -0.4, 0: 0.0, 1: 0.4})
    with session_scope(settings.database_url) as db:
        frame = db.scalars(select(FrameRow).where(FrameRow.index == 2)).one()
        frame.time_s = None  # e.g. a single frame uploaded without a time
    with session_scope(settings.database_url) as db:
        materialize(db, store, pid, work)
    assert not (root / "times.txt").exists()
    assert Sequence(root).window(1, 1, 1).seconds is None
