"""Beat schedule and the per-project retraining policy check.

Run exactly one ``concord beat`` per deployment. Even so, a retraining is never started
twice: :func:`maybe_schedule_retrain` takes a lock on the project row (``SELECT ... FOR
UPDATE`` on PostgreSQL; SQLite transactions here are ``BEGIN IMMEDIATE``, i.e. a write
lock) and creates the job only when no retraining of that project is queued or running.
The same check runs right after each review decision, so the count trigger fires
immediately; the beat tick covers the cron trigger.
"""

from __future__ import annotations

import datetime as dt
import logging
from typing import Any

from celery import Celery, shared_task
from sqlalchemy import func, select

from app.retrain_policy import count_due, cron_due
from app.settings import Settings, get_settings

log = logging.getLogger("concord.schedule")

ACTIVE = ("queued", "running")


def beat_schedule(settings: Settings) -> dict[str, dict[str, Any]]:
    """Periodic tasks: the reconciler and the per-project retrain policy check (control queue)."""
    queue = settings.queue_control
    return {
        "reconcile-lost-jobs": {
            "task": "concord.reconcile",
            "schedule": settings.reconcile_interval_s,
            "options": {"queue": queue, "expires": settings.reconcile_interval_s},
        },
        "retrain-policy": {
            "task": "concord.retrain_tick",
            "schedule": settings.retrain_check_interval_s,
            "options": {"queue": queue, "expires": settings.retrain_check_interval_s},
        },
    }


def retrain_due(project_id: int, settings: Settings, now: dt.datetime | None = None) -> str | None:
    """Why a retraining of ``project_id`` is due now (``"count"``/``"cron"``), else ``None``.

    Count: accepted + corrected decisions since the last retraining job was created (or
    ever). Cron: a matching minute since the last cron-triggered retraining (or the
    project's creation).
    """
    from app.db.session import session_scope
    from app.db.tables import Job, Project, ReviewItem, utcnow

    now = now or utcnow()
    with session_scope(settings.database_url) as db:
        project = db.get(Project, project_id)
        if project is None:
            return None
        last_retrain = db.scalar(
            select(func.max(Job.created_at)).where(
                Job.project_id == project_id, Job.type == "retrain"
            )
        )
        if project.retrain_after_n_accepted:
            q = select(func.count(ReviewItem.id)).where(
                ReviewItem.project_id == project_id,
                ReviewItem.decision.in_(("accept", "correct")),
            )
            if last_retrain is not None:
                q = q.where(ReviewItem.decided_at > last_retrain)
            if count_due(int(db.scalar(q) or 0), project.retrain_after_n_accepted):
                return "count"
        if project.retrain_cron:
            history = db.execute(
                select(Job.created_at, Job.params)
                .where(Job.project_id == project_id, Job.type == "retrain")
                .order_by(Job.created_at.desc())
            ).all()
            cron_runs = (t for t, p in history if (p or {}).get("trigger") == "cron")
            last_cron = next(cron_runs, project.created_at)
            try:
                if cron_due(project.retrain_cron, last_cron, now):
                    return "cron"
            except ValueError as exc:
                log.warning("project %s: bad retrain_cron: %s", project_id, exc)
    return None


def maybe_schedule_retrain(
    project_id: int,
    settings: Settings | None = None,
    now: dt.datetime | None = None,
    app: Celery | None = None,
) -> int | None:
    """Create and enqueue a retraining job if the policy says so and none is active.

    Returns the new job id, or ``None``.
    """
    from app.db.session import session_scope
    from app.db.tables import Job, Project
    from worker.celery_app import create_job_row, try_enqueue

    s = settings or get_settings()
    trigger = retrain_due(project_id, s, now)
    if trigger is None:
        return None
    with session_scope(s.database_url) as db:
        # The lock: concurrent checkers serialise here and the loser sees the winner's job.
        db.execute(select(Project.id).where(Project.id == project_id).with_for_update())
        active = db.scalar(
            select(func.count(Job.id)).where(
                Job.project_id == project_id, Job.type == "retrain", Job.status.in_(ACTIVE)
            )
        )
        if active:
            return None
        job, _ = create_job_row(db, project_id, "retrain", {"trigger": trigger})
        job_id = int(job.id)
    log.info("project %s: retraining job %s created (trigger %s)", project_id, job_id, trigger)
    try_enqueue(job_id, "retrain", app, s)
    return job_id


def retrain_tick(settings: Settings | None = None) -> list[int]:
    """Check every project with a policy; returns the ids of jobs created."""
    from app.db.session import session_scope
    from app.db.tables import Project

    s = settings or get_settings()
    with session_scope(s.database_url) as db:
        ids = db.scalars(
            select(Project.id).where(
                (Project.retrain_after_n_accepted > 0) | (Project.retrain_cron.is_not(None))
            )
        ).all()
    created = [maybe_schedule_retrain(int(pid), s) for pid in ids]
    return [j for j in created if j is not None]


@shared_task(name="concord.retrain_tick", ignore_result=True)
def retrain_tick_task(**_: Any) -> list[int]:
    """The beat entry point."""
    return retrain_tick()
