"""Periodic reconciler (runs from beat): re-enqueue jobs whose broker message was lost.

A job is *stale* when it is ``queued`` or ``running`` and its last sign of life
(``heartbeat_at``, else ``created_at``) is older than ``CONCORD_RECONCILE_STALE_AFTER_S``:

* a queued job whose message vanished (Redis restarted without persistence, the
  filesystem broker's message consumed by a worker that then died) is simply re-sent;
* a running job whose worker died (SIGKILL, OOM, machine lost) goes back to ``queued``
  and is re-sent. If its old owner is in fact alive, its next write fails the ownership
  check (``attempts`` changed at the new claim) and it stops (see :mod:`app.loop.jobs`).

A fanned-out job (it has chunk rows, :mod:`app.loop.chunks`) is alive through its chunks,
which are reconciled the same way, each on its own: a queued chunk whose message vanished
or a running chunk whose worker died goes back to ``queued`` and is re-sent (only while its
job runs). A job whose chunks all succeeded but whose finaliser never committed (its worker
died in between) gets its finaliser re-sent.

Each re-enqueue touches ``heartbeat_at``, so a job waiting behind a long one gets at most
one extra message per stale period; duplicates are dropped at claim time.
"""

from __future__ import annotations

import datetime as dt
import logging
from typing import Any

from celery import Celery
from sqlalchemy import exists, func, select, update

from app.db.session import session_scope
from app.db.tables import Job, JobChunk, utcnow
from app.enums import ACTIVE_JOB, JobStatus
from app.loop.enqueue import (
    FINALISE_TASK,
    RECONCILE_TASK,
    enqueue_job,
    job_queue,
    try_send_chunk,
)
from app.settings import Settings, get_settings
from worker.celery_app import celery_app, sender

log = logging.getLogger("concord.reconciler")


def stale_jobs(settings: Settings, now: dt.datetime | None = None) -> list[tuple[int, str, str]]:
    """``(id, type, status)`` of stale queued/running jobs, oldest first."""
    cutoff = (now or utcnow()) - dt.timedelta(seconds=settings.reconcile_stale_after_s)
    last_seen = func.coalesce(Job.heartbeat_at, Job.created_at)
    with session_scope(settings.database_url) as s:
        rows = s.execute(
            select(Job.id, Job.type, Job.status)
            .where(Job.status.in_(ACTIVE_JOB))
            .where(last_seen < cutoff)
            .where(~exists().where(JobChunk.job_id == Job.id))  # alive through its chunks
            .order_by(Job.id)
        ).all()
    return [(int(r[0]), str(r[1]), str(r[2])) for r in rows]


def reconcile(
    settings: Settings | None = None, now: dt.datetime | None = None, app: Celery | None = None
) -> list[int]:
    """Re-enqueue every stale job; returns their ids. Safe to run concurrently: each
    job is reset with a conditional update, and only the winner sends the message."""
    s = settings or get_settings()
    cutoff = (now or utcnow()) - dt.timedelta(seconds=s.reconcile_stale_after_s)
    last_seen = func.coalesce(Job.heartbeat_at, Job.created_at)
    sent: list[int] = []
    for job_id, job_type, status in stale_jobs(s, now):
        with session_scope(s.database_url) as db:
            res = db.execute(
                update(Job)
                .where(Job.id == job_id, Job.status == status, last_seen < cutoff)
                .values(status=JobStatus.QUEUED.value, heartbeat_at=utcnow())
            )
            won = bool(getattr(res, "rowcount", 0))
        if not won:
            continue
        try:
            enqueue_job(job_id, job_type, sender(app), s)
        except Exception as exc:  # broker down: the next tick retries (heartbeat is fresh)
            log.warning("reconciler: could not enqueue job %s: %s", job_id, exc)
            continue
        log.warning("reconciler: re-enqueued %s job %s (was %s)", job_type, job_id, status)
        sent.append(job_id)
    reconcile_chunks(s, now, app)
    return sent


def reconcile_chunks(
    settings: Settings, now: dt.datetime | None = None, app: Celery | None = None
) -> list[int]:
    """Re-send stale chunks of running jobs, and the finaliser of jobs whose chunks all
    succeeded long enough ago; returns the chunk ids re-sent."""
    cutoff = (now or utcnow()) - dt.timedelta(seconds=settings.reconcile_stale_after_s)
    last_seen = func.coalesce(JobChunk.heartbeat_at, JobChunk.created_at)
    running = select(Job.id).where(Job.status == JobStatus.RUNNING)
    with session_scope(settings.database_url) as db:
        stale = db.execute(
            select(JobChunk.id, JobChunk.status, Job.type)
            .join(Job, Job.id == JobChunk.job_id)
            .where(JobChunk.status.in_(ACTIVE_JOB), Job.status == JobStatus.RUNNING)
            .where(last_seen < cutoff)
            .order_by(JobChunk.id)
        ).all()
        unfinished = exists().where(
            JobChunk.job_id == Job.id, JobChunk.status != JobStatus.SUCCEEDED
        )
        last_done = (
            select(func.max(JobChunk.finished_at))
            .where(JobChunk.job_id == Job.id)
            .scalar_subquery()
        )
        unfinalised = db.execute(
            select(Job.id, Job.type)
            .where(Job.status == JobStatus.RUNNING, ~unfinished, last_done < cutoff)
            .where(exists().where(JobChunk.job_id == Job.id))
        ).all()
    sent: list[int] = []
    for chunk_id, status, job_type in stale:
        with session_scope(settings.database_url) as db:
            res = db.execute(
                update(JobChunk)
                .where(JobChunk.id == chunk_id, JobChunk.status == status, last_seen < cutoff)
                .where(JobChunk.job_id.in_(running))
                .values(status=JobStatus.QUEUED.value, heartbeat_at=utcnow())
            )
            won = bool(getattr(res, "rowcount", 0))
        if won and try_send_chunk(int(chunk_id), str(job_type), sender(app), settings):
            log.warning("reconciler: re-sent chunk %s of a %s job (was %s)", chunk_id, job_type,
                        status)  # fmt: skip
            sent.append(int(chunk_id))
    for job_id, job_type in unfinalised:
        try:
            sender(app).send(FINALISE_TASK, int(job_id), job_queue(str(job_type), settings))
            log.warning("reconciler: re-sent the finaliser of job %s", job_id)
        except Exception as exc:
            log.warning("reconciler: could not send the finaliser of job %s: %s", job_id, exc)
    return sent


@celery_app.task(name=RECONCILE_TASK, ignore_result=True)
def reconcile_task(**_: Any) -> list[int]:
    """The beat entry point."""
    return reconcile()
