"""The loop's decisions without Celery or a server: a SQLite database and the blob store.

Retraining due checks, the one-at-a-time lock and the param merge, the promotion rule over
model rows, review decisions and leases, the job lifecycle (claim, finish, retry, cancel),
the training budget and the export plan."""

from __future__ import annotations

import datetime as dt
import logging
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import select, text, update
from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session

from app.db.migrate import upgrade
from app.db.session import dispose_all, session_scope
from app.db.tables import (
    ApiKey,
    AuditLog,
    FrameRow,
    Job,
    JobChunk,
    LabelSet,
    LabelSetFrame,
    ModelVersion,
    Project,
    ReviewItem,
    SequenceRow,
    utcnow,
)
from app.enums import Decision, JobStatus, JobType, Split
from app.loop import review
from app.loop.chunks import (
    ChunkContext,
    ChunkKind,
    chunk_plans,
    claim_chunk,
    fan_out,
    finalise,
    job_plan,
    run_chunk,
    split_chunks,
)
from app.loop.enqueue import CHUNK_TASKS, JOB_TASKS, job_queue
from app.loop.errors import ConflictError, InvalidError
from app.loop.export import plan_export, project_sequences
from app.loop.jobs import (
    TAKEOVER_HEARTBEATS,
    JobContext,
    JobInfo,
    _heartbeat,
    cancel_job,
    claim,
    create_job_row,
    run_job,
)
from app.loop.retrain import create_retrain_job, maybe_schedule_retrain, promote, retrain_due
from app.loop.training import job_train_config
from app.settings import DEFAULT_THETA, Settings
from app.storage import BlobStore
from models.classmap import ClassMap
from models.dataset import FrameRef
from models.networks.config import NetworkConfig
from models.training import TrainConfig, epochs_for_steps, planned_epochs
from tests.support.servers import postgres_database

POINTS = 8


@pytest.fixture
def settings(tmp_path: Path) -> Iterator[Settings]:
    s = Settings(data_dir=tmp_path, broker_url="filesystem://", task_retry_backoff_s=2.0)
    upgrade(s.database_url)
    yield s
    dispose_all()


class SentMessages:
    """A :class:`app.loop.enqueue.Sender` that keeps what it was given."""

    def __init__(self) -> None:
        self.sent: list[tuple[str, int, str]] = []

    def send(self, task: str, job_id: int, queue: str, countdown: float | None = None) -> None:
        self.sent.append((task, job_id, queue))


def _project(db: Session, **kw: object) -> Project:
    p = Project(
        name=f"p{utcnow().timestamp()}",
        class_map_name="semantic-kitti",
        class_map_yaml=ClassMap.builtin().to_yaml(),
        **kw,
    )
    db.add(p)
    db.flush()
    return p


def _frames(
    db: Session, store: BlobStore, project: Project, n: int, name: str = "00"
) -> list[FrameRow]:
    seq = SequenceRow(project_id=project.id, name=name, frame_count=n)
    db.add(seq)
    db.flush()
    scan = store.put_bytes(np.zeros((POINTS, 4), "<f4").tobytes())
    rows = [
        FrameRow(
            sequence_id=seq.id,
            index=i,
            name=f"{i:06d}",
            point_count=POINTS,
            scan_blob=scan,
            pose=np.eye(4).tolist(),
        )
        for i in range(n)
    ]
    db.add_all(rows)
    db.flush()
    return rows


def _review_item(db: Session, store: BlobStore, project: Project, frame: FrameRow) -> ReviewItem:
    ls = LabelSet(project_id=project.id, kind="pseudo", params={"n_teachers": 2})
    db.add(ls)
    db.flush()
    labels = store.put_bytes(np.full(POINTS, 40, "<u4").tobytes())
    lsf = LabelSetFrame(label_set_id=ls.id, frame_id=frame.id, label_blob=labels)
    db.add(lsf)
    db.flush()
    item = ReviewItem(
        project_id=project.id, frame_id=frame.id, label_set_frame_id=lsf.id, priority=0.5
    )
    db.add(item)
    db.flush()
    return item


def _key(db: Session) -> int:
    k = ApiKey(prefix=f"k{utcnow().timestamp()}", key_hash="x", role="annotator")
    db.add(k)
    db.flush()
    return int(k.id)


# ---------------------------------------------------------------------------- retraining
def test_count_trigger_counts_decisions_since_the_last_retraining(settings: Settings) -> None:
    store = BlobStore(settings.blob_dir)
    with session_scope(settings.database_url) as db:
        p = _project(db, retrain_after_n_accepted=2)
        frames = _frames(db, store, p, 3)
        items = [_review_item(db, store, p, f) for f in frames]
        key = _key(db)
        assert retrain_due(db, p.id) is None
        review.decide(db, store, items[0], Decision.ACCEPT, key)
        review.decide(db, store, items[1], Decision.REJECT, key)
        db.flush()
        assert retrain_due(db, p.id) is None  # a rejection does not count
        review.decide(db, store, items[2], Decision.ACCEPT, key)
        db.flush()
        assert retrain_due(db, p.id) == "count"
        create_retrain_job(db, p.id, {"trigger": "count"})
        db.flush()
        assert retrain_due(db, p.id) is None  # counted again from that job on


def test_cron_trigger_fires_once_per_matching_minute(settings: Settings) -> None:
    with session_scope(settings.database_url) as db:
        p = _project(db, retrain_cron="0 3 * * *")
        p.created_at = dt.datetime(2026, 1, 1, 12, 0, tzinfo=dt.UTC)
        db.flush()
        assert retrain_due(db, p.id, dt.datetime(2026, 1, 2, 2, 59, tzinfo=dt.UTC)) is None
        at = dt.datetime(2026, 1, 2, 3, 0, tzinfo=dt.UTC)
        assert retrain_due(db, p.id, at) == "cron"
        job, _ = create_retrain_job(db, p.id, {"trigger": "cron"})
        job.created_at = at
        db.flush()
        assert retrain_due(db, p.id, at + dt.timedelta(hours=1)) is None


def test_retraining_params_merge_under_the_jobs_own(settings: Settings) -> None:
    with session_scope(settings.database_url) as db:
        p = _project(db, retrain_params={"seed": 3, "steps": 40})
        job, created = create_retrain_job(db, p.id, {"seed": 5})
        assert created and job.params == {"seed": 5, "steps": 40}
        other, _ = create_job_row(db, p.id, JobType.TRAIN_STUDENT, {"seed": 5})
        assert other.params == {"seed": 5}  # only retrainings take the defaults
        again, created = create_retrain_job(db, p.id, {}, idempotency_key="k")
        assert created
        assert create_retrain_job(db, p.id, {}, idempotency_key="k") == (again, False)


def test_one_retraining_at_a_time_and_it_is_sent_to_the_training_queue(
    settings: Settings,
) -> None:
    store = BlobStore(settings.blob_dir)
    with session_scope(settings.database_url) as db:
        p = _project(db, retrain_after_n_accepted=1)
        item = _review_item(db, store, p, _frames(db, store, p, 1)[0])
        review.decide(db, store, item, Decision.ACCEPT, _key(db))
        pid = p.id
    out = SentMessages()
    first = maybe_schedule_retrain(pid, settings, sender=out)
    assert first is not None
    assert out.sent == [(JOB_TASKS[JobType.RETRAIN][0], first, settings.queue_training)]
    with session_scope(settings.database_url) as db:  # due again, but one is queued
        db.add(Job(project_id=pid, type="retrain", status="succeeded", created_at=utcnow()))
        job = db.get(Job, first)
        assert job is not None and job.params == {"trigger": "count"}
        job.created_at = utcnow() - dt.timedelta(days=1)
    assert maybe_schedule_retrain(pid, settings, sender=out) is None
    assert len(out.sent) == 1


def _model(db: Session, project: Project, role: str, miou: float | None, promoted: bool) -> int:
    metrics = {} if miou is None else {"val_miou": miou}
    mv = ModelVersion(
        project_id=project.id,
        role=role,
        window_past=1,
        window_future=1,
        metrics=metrics,
        promoted=promoted,
    )
    db.add(mv)
    db.flush()
    return int(mv.id)


def test_promotion_needs_a_strictly_better_validation_miou(settings: Settings) -> None:
    with session_scope(settings.database_url) as db:
        p = _project(db)
        first = _model(db, p, "teacher", 0.30, False)
        assert promote(db, p.id, "teacher", [first])["promote"] is True  # nothing promoted yet
        worse = _model(db, p, "teacher", 0.30, False)
        dec = promote(db, p.id, "teacher", [worse])
        assert dec["promote"] is False and dec["incumbents"] == [first]
        better = [_model(db, p, "teacher", 0.32, False), _model(db, p, "teacher", 0.40, False)]
        dec = promote(db, p.id, "teacher", better, min_gain=0.05)  # group mean 0.36 > 0.35
        assert dec["promote"] is True and dec["candidate_miou"] == pytest.approx(0.36)
        promoted = {m.id for m in db.query(ModelVersion).filter(ModelVersion.promoted)}
        assert promoted == set(better)
        blind = _model(db, p, "teacher", None, False)
        assert promote(db, p.id, "teacher", [blind])["promote"] is False  # no number: keep


# ---------------------------------------------------------------------------- review
def test_decisions_move_frames_and_repeat_idempotently(settings: Settings) -> None:
    store = BlobStore(settings.blob_dir)
    with session_scope(settings.database_url) as db:
        p = _project(db)
        frames = _frames(db, store, p, 3)
        a, b, c = (_review_item(db, store, p, f) for f in frames)
        key = _key(db)
        review.decide(db, store, a, Decision.ACCEPT, key)
        assert frames[0].split == Split.LABELED and frames[0].review_status == "accepted"
        assert frames[0].label_blob is not None
        assert review.decide(db, store, a, Decision.ACCEPT, key) is a  # idempotent
        with pytest.raises(ConflictError):
            review.decide(db, store, a, Decision.REJECT, key)
        review.decide(db, store, b, Decision.REJECT, key)
        assert frames[1].split == Split.UNLABELED and frames[1].review_status == "rejected"
        with pytest.raises(InvalidError, match="7 labels for 8 points"):
            review.decide(db, store, c, Decision.CORRECT, key, np.zeros(7, "<u4").tobytes())
        fixed = np.full(POINTS, 48, "<u4").tobytes()
        review.decide(db, store, c, Decision.CORRECT, key, fixed)
        assert store.get_bytes(str(frames[2].label_blob)) == fixed
        assert frames[2].review_status == "corrected"


def test_a_live_lease_of_another_reviewer_blocks_claims_and_decisions(
    settings: Settings,
) -> None:
    store = BlobStore(settings.blob_dir)
    with session_scope(settings.database_url) as db:
        p = _project(db)
        item = _review_item(db, store, p, _frames(db, store, p, 1)[0])
        alice, bob = _key(db), _key(db)
        review.claim(db, item, alice, lease_s=60)
        with pytest.raises(ConflictError, match="claimed by another reviewer"):
            review.claim(db, item, bob, lease_s=60)
        with pytest.raises(ConflictError):
            review.decide(db, store, item, Decision.ACCEPT, bob)
        with pytest.raises(ConflictError):
            review.release(db, item, bob, is_admin=False)
        item.lease_expires_at = utcnow() - dt.timedelta(seconds=1)  # the lease ran out
        review.claim(db, item, bob, lease_s=60)
        review.release(db, item, alice, is_admin=True)
        assert item.status == "open" and item.claimed_by is None


def test_the_one_statement_claim_takes_only_what_claim_would(settings: Settings) -> None:
    store = BlobStore(settings.blob_dir)
    with session_scope(settings.database_url) as db:
        p, other = _project(db), _project(db)
        item = _review_item(db, store, p, _frames(db, store, p, 1)[0])
        iid, alice, bob = item.id, _key(db), _key(db)
        db.commit()
        assert review.claim_if_free(db, iid, alice, 60, other.id) is None  # not its project
        got = review.claim_if_free(db, iid, alice, 60, p.id)
        assert got is not None and got.claimed_by == alice and got.status == "claimed"
        assert review.claim_if_free(db, iid, bob, 60, None) is None  # alice's live lease
        again = review.claim_if_free(db, iid, alice, 120, None)  # her own: extended
        assert again is not None and again.lease_expires_at > utcnow() + dt.timedelta(seconds=90)
        db.execute(
            update(ReviewItem)
            .where(ReviewItem.id == iid)
            .values(lease_expires_at=utcnow() - dt.timedelta(seconds=1))
        )
        taken = review.claim_if_free(db, iid, bob, 60, None)  # the lease ran out
        assert taken is not None and taken.claimed_by == bob
        db.execute(update(ReviewItem).where(ReviewItem.id == iid).values(status="decided"))
        assert review.claim_if_free(db, iid, bob, 60, None) is None  # decided
        actions = db.scalars(select(AuditLog.action).where(AuditLog.target_id == str(iid))).all()
        assert actions.count("review.claim") == 3


# ---------------------------------------------------------------------------- jobs
def _queued(settings: Settings, job_type: JobType = JobType.EXPORT) -> int:
    with session_scope(settings.database_url) as db:
        job, _ = create_job_row(db, _project(db).id, job_type)
        return int(job.id)


def _job(settings: Settings, job_id: int) -> Job:
    with session_scope(settings.database_url) as db:
        job = db.get(Job, job_id)
        assert job is not None
        db.expunge(job)
        return job


def test_a_job_runs_once_and_records_its_result(settings: Settings) -> None:
    jid = _queued(settings)

    def never(job: JobInfo, delay: float) -> None:
        raise AssertionError("no retry expected")

    assert run_job(jid, lambda ctx: {"n": ctx.job.id}, settings, never).kind == "succeeded"
    job = _job(settings, jid)
    assert job.status == JobStatus.SUCCEEDED and job.result == {"n": jid} and job.attempts == 1
    assert run_job(jid, lambda ctx: {}, settings, never).kind == "skipped"  # a duplicate message


def test_transient_errors_back_off_then_fail(settings: Settings) -> None:
    jid = _queued(settings)
    delays: list[float] = []

    def flaky(ctx: object) -> dict[str, object]:
        raise OperationalError("SELECT 1", {}, Exception("database restarting"))

    def later(job: JobInfo, delay: float) -> None:
        delays.append(delay)

    settings = settings.model_copy(update={"task_max_retries": 2})
    assert run_job(jid, flaky, settings, later).kind == "retry"
    assert _job(settings, jid).status == JobStatus.QUEUED
    assert run_job(jid, flaky, settings, later).kind == "retry"
    assert run_job(jid, flaky, settings, later).kind == "failed"
    assert delays == [2.0, 4.0]
    assert "retries exhausted" in (_job(settings, jid).error or "")


def test_a_cancelled_job_stops_at_its_next_progress_report(settings: Settings) -> None:
    jid = _queued(settings)

    def body(ctx: object) -> dict[str, object]:
        with session_scope(settings.database_url) as db:
            job = db.get(Job, jid)
            assert job is not None
            assert cancel_job(db, job)
        ctx.progress("work", 1, 2)  # type: ignore[attr-defined]
        return {"never": True}

    assert run_job(jid, body, settings, lambda j, d: None).kind == "stopped"
    job = _job(settings, jid)
    assert job.status == JobStatus.CANCELLED and job.result == {}


def test_a_redelivered_message_takes_over_a_job_whose_owner_died(settings: Settings) -> None:
    """The owner (attempt 1) was SIGKILLed just after a heartbeat; Celery redelivers its
    message at once. The claim waits until the owner missed TAKEOVER_HEARTBEATS beats,
    then takes the job over; the dead attempt's late writes no longer match."""
    settings = settings.model_copy(update={"heartbeat_interval_s": 0.2})
    jid = _queued(settings)
    first = claim(jid, settings)
    assert first is not None and first.attempt == 1
    t0 = time.monotonic()
    out = run_job(jid, lambda ctx: {"attempt": ctx.job.attempt}, settings, lambda j, d: None)
    waited = time.monotonic() - t0
    job = _job(settings, jid)
    assert out.kind == "succeeded" and job.attempts == 2 and job.result == {"attempt": 2}
    assert TAKEOVER_HEARTBEATS * 0.2 <= waited < 5.0
    dead = JobContext(job=first, settings=settings, log=logging.LoggerAdapter(logging.getLogger()))
    assert not dead._owned({"progress": {"stage": "late"}})


def test_a_duplicate_message_of_a_live_job_is_dropped(settings: Settings) -> None:
    settings = settings.model_copy(update={"heartbeat_interval_s": 0.2})
    jid = _queued(settings)
    owner = claim(jid, settings)
    assert owner is not None
    ctx = JobContext(job=owner, settings=settings, log=logging.LoggerAdapter(logging.getLogger()))
    stop = threading.Event()
    beating = threading.Thread(target=_heartbeat, args=(ctx, stop), daemon=True)
    beating.start()
    try:
        out = run_job(jid, lambda c: {"twice": True}, settings, lambda j, d: None)
    finally:
        stop.set()
        beating.join()
    job = _job(settings, jid)
    assert out.kind == "skipped" and job.attempts == 1 and job.status == JobStatus.RUNNING


def test_job_queues_follow_the_job_type(settings: Settings) -> None:
    assert job_queue(JobType.RETRAIN, settings) == settings.queue_training
    assert job_queue(JobType.EXPORT, settings) == settings.queue_inference


def test_gpu_work_routes_its_kinds_to_the_gpu_queue(settings: Settings) -> None:
    gpu = settings.model_copy(update={"gpu_work": "inference"})
    assert job_queue(JobType.PSEUDO_LABEL, gpu) == gpu.queue_gpu == "gpu"
    assert job_queue(JobType.TRAIN_TEACHERS, gpu) == settings.queue_training
    every = settings.model_copy(update={"gpu_work": "all"})
    assert {job_queue(t, every) for t in JOB_TASKS} == {"gpu"}


# ---------------------------------------------------------------------------- training budget
def test_one_steps_to_epochs_rule(tmp_path: Path) -> None:
    refs = [FrameRef(tmp_path, i) for i in range(5)]  # 3 batches of 2
    net = NetworkConfig(num_classes=20)
    cfg = TrainConfig(network=net, batch_size=2, steps=30)
    assert planned_epochs(cfg, refs) == epochs_for_steps(cfg, refs, 30) == 10
    assert planned_epochs(cfg.model_copy(update={"steps": None, "epochs": 4}), refs) == 4
    s = Settings(data_dir=tmp_path, train_steps=12, train_batch_size=2)
    assert job_train_config({}, s, net).steps == 12
    assert job_train_config({"steps": 6}, s, net).steps == 6
    explicit = job_train_config({"epochs": 3, "steps": 6}, s, net)
    assert explicit.steps is None and explicit.epochs == 3  # explicit epochs win


def test_new_projects_take_the_clis_theta(settings: Settings) -> None:
    with session_scope(settings.database_url) as db:
        assert _project(db).theta == DEFAULT_THETA == settings.concordance_theta


# ---------------------------------------------------------------------------- export
def test_export_plan_fills_every_frame_and_names_folders_by_sequence(
    settings: Settings,
) -> None:
    store = BlobStore(settings.blob_dir)
    with session_scope(settings.database_url) as db:
        p = _project(db)
        frames = _frames(db, store, p, 3, name="7")
        item = _review_item(db, store, p, frames[0])
        frames[1].label_blob = store.put_bytes(np.full(POINTS, 40, "<u4").tobytes())
        db.flush()
        lsf = db.get(LabelSetFrame, item.label_set_frame_id)
        assert lsf is not None
        plan = plan_export(db, project_sequences(db, p.id), p.id, label_set_id=lsf.label_set_id)
        assert [(f.folder, f.name, f.source) for f in plan.frames] == [
            ("07", "000000", "pseudo"),
            ("07", "000001", "human"),
            ("07", "000002", "none"),
        ]
        assert plan.manifest["label_set_id"] == lsf.label_set_id
        assert plan.sources() == {"pseudo": 1, "human": 1, "none": 1}


# ---------------------------------------------------------------------------- chunks
def _fanned_out(settings: Settings, frames: int, chunk: int) -> tuple[int, SentMessages]:
    """A running pseudo-label job fanned out into chunks of ``chunk`` of ``frames`` ids."""
    jid = _queued(settings, JobType.PSEUDO_LABEL)
    sent = SentMessages()
    s = settings.model_copy(update={"chunk_frames": chunk})
    out = run_job(jid, lambda ctx: fan_out(ctx, list(range(frames)), sent), s, lambda j, d: None)
    assert out.kind == "deferred"
    return jid, sent


def test_a_fanned_out_job_finishes_once_after_its_last_chunk(settings: Settings) -> None:
    jid, sent = _fanned_out(settings, frames=5, chunk=2)
    assert [t for t, _i, _q in sent.sent] == [CHUNK_TASKS[JobType.PSEUDO_LABEL]] * 3
    assert {q for _t, _i, q in sent.sent} == {settings.queue_inference}
    job = _job(settings, jid)
    assert job.status == JobStatus.RUNNING and job.progress["total"] == 5
    calls: list[list[dict[str, object]]] = []

    def fin(
        db: Session,
        job: JobInfo,
        chunks: list[dict[str, object]],
        _s: Settings,
        _p: dict[str, object],
    ) -> dict[str, object]:
        calls.append(chunks)
        return {"frames": sum(len(c["ids"]) for c in chunks)}  # type: ignore[arg-type]

    def body(ctx: ChunkContext) -> dict[str, object]:
        ctx.progress("pseudo_label", 1, len(ctx.chunk.frame_ids))
        return {"ids": ctx.chunk.frame_ids}

    ids = [i for _t, i, _q in sent.sent]
    kind = ChunkKind(body, fin)
    never = lambda c, d: None  # noqa: E731
    assert run_chunk(ids[0], kind, settings, never, "w1").kind == "succeeded"
    assert run_chunk(ids[0], kind, settings, never, "w1").kind == "skipped"  # duplicate
    assert run_chunk(ids[1], kind, settings, never, "w2").kind == "succeeded"
    mid = _job(settings, jid)
    assert mid.status == JobStatus.RUNNING and calls == []
    assert mid.progress["done"] == 4 and mid.progress["chunks_done"] == 2
    assert run_chunk(ids[2], kind, settings, never, "w1").kind == "succeeded"
    job = _job(settings, jid)
    assert job.status == JobStatus.SUCCEEDED and job.result == {"frames": 5}
    assert len(calls) == 1 and [c["ids"] for c in calls[0]] == [[0, 1], [2, 3], [4]]
    assert not finalise(jid, settings, kind) and len(calls) == 1  # exactly once
    with session_scope(settings.database_url) as db:
        workers = db.scalars(select(JobChunk.worker).order_by(JobChunk.index)).all()
    assert workers == ["w1", "w2", "w1"]


def test_a_redelivered_chunk_message_takes_over_a_chunk_whose_owner_died(
    settings: Settings,
) -> None:
    """Worker w1's pool child was SIGKILLed holding a chunk; its message comes back at once.
    The claim waits until the chunk missed TAKEOVER_HEARTBEATS beats and takes it over
    (attempt 2), instead of dropping the message and waiting for the reconciler."""
    settings = settings.model_copy(update={"heartbeat_interval_s": 0.2})
    _jid, sent = _fanned_out(settings, frames=2, chunk=2)
    chunk_id = sent.sent[0][1]
    first = claim_chunk(chunk_id, settings, "w1")
    assert first is not None and first[1].attempt == 1
    t0 = time.monotonic()
    again = claim_chunk(chunk_id, settings, "w2")
    waited = time.monotonic() - t0
    assert again is not None and again[1].attempt == 2 and again[1].worker == "w2"
    assert TAKEOVER_HEARTBEATS * 0.2 <= waited < 5.0
    with session_scope(settings.database_url) as db:
        row = db.get(JobChunk, chunk_id)
        assert row is not None and row.worker == "w2" and row.attempts == 2


def test_a_duplicate_chunk_message_of_a_live_owner_is_dropped(settings: Settings) -> None:
    settings = settings.model_copy(update={"heartbeat_interval_s": 0.2})
    _jid, sent = _fanned_out(settings, frames=2, chunk=2)
    chunk_id = sent.sent[0][1]
    assert claim_chunk(chunk_id, settings, "w1") is not None
    stop = threading.Event()

    def beat() -> None:  # the live owner's heartbeat thread
        while not stop.wait(0.1):
            with session_scope(settings.database_url) as db:
                db.execute(
                    update(JobChunk).where(JobChunk.id == chunk_id).values(heartbeat_at=utcnow())
                )

    beating = threading.Thread(target=beat, daemon=True)
    beating.start()
    try:
        assert claim_chunk(chunk_id, settings, "w2") is None
    finally:
        stop.set()
        beating.join()
    with session_scope(settings.database_url) as db:
        row = db.get(JobChunk, chunk_id)
        assert row is not None and row.worker == "w1" and row.attempts == 1


def test_cancelling_a_fanned_out_job_stops_its_chunks(settings: Settings) -> None:
    jid, sent = _fanned_out(settings, frames=4, chunk=1)
    ids = [i for _t, i, _q in sent.sent]

    def fin(
        db: Session,
        job: JobInfo,
        chunks: list[dict[str, object]],
        _s: Settings,
        _p: dict[str, object],
    ) -> dict[str, object]:
        raise AssertionError("a cancelled job is never finalised")

    def cancel_then_report(ctx: ChunkContext) -> dict[str, object]:
        with session_scope(settings.database_url) as db:
            job = db.get(Job, jid)
            assert job is not None and cancel_job(db, job)
        ctx.progress("pseudo_label", 1, 1)  # the started chunk stops here
        return {}

    never = lambda c, d: None  # noqa: E731
    assert run_chunk(ids[0], ChunkKind(cancel_then_report, fin), settings, never).kind == "stopped"
    for cid in ids[1:]:  # not started: never run
        assert run_chunk(cid, ChunkKind(cancel_then_report, fin), settings, never).kind == "skipped"
    with session_scope(settings.database_url) as db:
        states = db.scalars(select(JobChunk.status).order_by(JobChunk.index)).all()
    assert states == [JobStatus.RUNNING] + [JobStatus.CANCELLED] * 3
    assert _job(settings, jid).status == JobStatus.CANCELLED


@pytest.fixture
def pg_settings(tmp_path: Path) -> Iterator[Settings]:
    """As :func:`settings` on a fresh PostgreSQL database (row locks are PostgreSQL's)."""
    with postgres_database("concord_decisions") as url:
        s = Settings(data_dir=tmp_path, database_url=url, broker_url="filesystem://")
        upgrade(s.database_url)
        yield s
        dispose_all()


def test_a_cancel_while_the_finaliser_prepares_wins_at_once(pg_settings: Settings) -> None:
    """What a finaliser prepares (an export's archive splice) runs with no row locked: a
    cancel meanwhile neither waits for it nor is overridden, and the finaliser never runs.
    The cancel's session has a lock timeout, so a held lock fails the test, not hangs it."""
    settings = pg_settings
    jid, sent = _fanned_out(settings, frames=2, chunk=2)
    cancelled: list[bool] = []

    def prepare(_s: Settings, job: JobInfo, chunks: list[dict[str, object]]) -> dict[str, object]:
        assert job.id == jid and chunks == [{"ids": [0, 1]}]
        with session_scope(settings.database_url) as db:
            db.execute(text("SET LOCAL lock_timeout = '2s'"))
            row = db.get(Job, jid)
            assert row is not None
            cancelled.append(cancel_job(db, row))
        return {"blob": "spliced"}

    def fin(
        db: Session, job: JobInfo, chunks: list[dict[str, object]], _s: Settings,
        _p: dict[str, object],
    ) -> dict[str, object]:  # fmt: skip
        raise AssertionError("a job cancelled while its finaliser prepared is never finalised")

    kind = ChunkKind(lambda ctx: {"ids": ctx.chunk.frame_ids}, fin, prepare=prepare)
    assert run_chunk(sent.sent[0][1], kind, settings, lambda c, d: None).kind == "succeeded"
    assert cancelled == [True]
    job = _job(settings, jid)
    assert job.status == JobStatus.CANCELLED and not job.result


def test_a_finaliser_gets_what_its_kind_prepared(settings: Settings) -> None:
    jid, sent = _fanned_out(settings, frames=3, chunk=2)

    def fin(
        db: Session, job: JobInfo, chunks: list[dict[str, object]], _s: Settings,
        prepared: dict[str, object],
    ) -> dict[str, object]:  # fmt: skip
        return {"archive": prepared["blob"], "chunks": len(chunks)}

    kind = ChunkKind(lambda ctx: {}, fin, prepare=lambda _s, _j, c: {"blob": f"{len(c)} parts"})
    for _t, cid, _q in sent.sent:
        assert run_chunk(cid, kind, settings, lambda c, d: None).kind == "succeeded"
    job = _job(settings, jid)
    assert job.status == JobStatus.SUCCEEDED and job.result == {"archive": "2 parts", "chunks": 2}


def test_a_failed_chunk_fails_its_job(settings: Settings) -> None:
    jid, sent = _fanned_out(settings, frames=2, chunk=1)

    def bad(ctx: ChunkContext) -> dict[str, object]:
        raise ValueError("frame 7 has no points")

    def fin(
        db: Session,
        job: JobInfo,
        chunks: list[dict[str, object]],
        _s: Settings,
        _p: dict[str, object],
    ) -> dict[str, object]:
        raise AssertionError("a failed job is never finalised")

    out = run_chunk(sent.sent[0][1], ChunkKind(bad, fin), settings, lambda c, d: None)
    assert out.kind == "failed"
    job = _job(settings, jid)
    assert job.status == JobStatus.FAILED and "chunk 0: ValueError" in (job.error or "")
    assert (
        run_chunk(sent.sent[1][1], ChunkKind(bad, fin), settings, lambda c, d: None).kind
        == "skipped"
    )


def test_a_jobs_chunk_frames_and_plans_reach_its_chunks(settings: Settings) -> None:
    """The job's ``chunk_frames`` wins over CONCORD_CHUNK_FRAMES; the shared plan lands in
    the job row and each chunk's part in its own row, read back at claim time."""
    with session_scope(settings.database_url) as db:
        job, _ = create_job_row(db, _project(db).id, JobType.EVALUATE, {"chunk_frames": 2})
        jid = int(job.id)
    sent = SentMessages()

    def parent(ctx: JobContext) -> dict[str, object]:
        fan_out(ctx, [5, 6, 7], sent, {"models": {"1": "b"}}, lambda ids: {"ids": ids})

    assert run_job(jid, parent, settings, lambda j, d: None).kind == "deferred"
    assert [t for t, _i, _q in sent.sent] == [CHUNK_TASKS[JobType.EVALUATE]] * 2
    assert {q for _t, _i, q in sent.sent} == {settings.queue_inference}
    with session_scope(settings.database_url) as db:
        assert job_plan(db, jid) == {"models": {"1": "b"}}
        assert chunk_plans(db, jid) == [{"ids": [5, 6]}, {"ids": [7]}]
    claimed = claim_chunk(sent.sent[1][1], settings, "w1")
    assert claimed is not None and claimed[1].plan == {"ids": [7]}
    assert _job(settings, jid).progress["stage"] == "evaluate"


def test_chunks_split_in_order() -> None:
    assert split_chunks([1, 2, 3, 4, 5], 2) == [[1, 2], [3, 4], [5]]
    assert split_chunks([], 3) == []
