"""Periodic reconciler (runs from beat): re-enqueue jobs whose broker message was lost.

A job is *stale* when it is ``queued`` or ``running`` and its last sign of life
(``heartbeat_at``, else ``created_at``) is older than ``CONCORD_RECONCILE_STALE_AFTER_S``:

* a queued job whose message vanished (Redis restarted without persistence, the
  filesystem broker's message consumed by a worker that then died) is simply re-sent;
* a running job whose worker died (SIGKILL, OOM, machine lost) goes back to ``queued``
  and is re-sent. If its old owner is in fact alive, its next write fails the ownership
  check (``attempts`` changed at the new claim) and it stops (see :mod:`app.loop.jobs`).

Each re-enqueue touches ``heartbeat_at``, so a job waiting behind a long one gets at most
one extra message per stale period; duplicates are dropped at claim time.
"""

from __future__ import annotations

import datetime as dt
import logging
from typing import Any

from celery import Celery
from sqlalchemy import func, select, update

from app.db.session import session_scope
from app.db.tables import Job, utcnow
from app.enums import ACTIVE_JOB, JobStatus
from app.loop.enqueue import RECONCILE_TASK, enqueue_job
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
    return sent


@celery_app.task(name=RECONCILE_TASK, ignore_result=True)
def reconcile_task(**_: Any) -> list[int]:
    """The beat entry point."""
    return reconcile()
