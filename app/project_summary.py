"""What the review page's project view shows: queue counts, labeled-set growth, model
metrics over time, and where the retraining policy stands.

Read-only queries (annotator-visible; no checkpoints, no keys). The retraining count is
the one the policy checks (:func:`app.loop.retrain.reviewed_since_last_retrain`).
"""

from __future__ import annotations

import datetime as dt
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.db.tables import FrameRow, Job, ModelVersion, Project, ReviewItem, SequenceRow
from app.enums import ACTIVE_JOB, Decision, JobType, ReviewItemStatus
from app.loop.cron import parse_cron
from app.loop.retrain import reviewed_since_last_retrain

REVIEWED_IN = (Decision.ACCEPT, Decision.CORRECT)


def queue_counts(session: Session, project_id: int, now: dt.datetime) -> dict[str, int]:
    """Review items by state: ``open``, ``claimed`` (a live lease), ``decided``,
    ``superseded``."""
    rows = session.execute(
        select(ReviewItem.status, ReviewItem.lease_expires_at).where(
            ReviewItem.project_id == project_id
        )
    ).all()
    out = {str(s): 0 for s in ReviewItemStatus}
    for status, lease in rows:
        if status == ReviewItemStatus.CLAIMED and (lease is None or lease <= now):
            status = ReviewItemStatus.OPEN  # an expired lease is back in the queue
        out[str(status)] += 1
    return out


def labeled_growth(session: Session, project_id: int) -> dict[str, Any]:
    """Frames in ``D^l`` now, and how the set grew: the frames labeled without a review
    (uploads, splits) as the start, plus one step per accept/correct at its decision time.

    ``series``: ``[{"at": iso time, "labeled": count, "decision": "accept"|"correct"}]``.
    """
    in_project = (
        select(FrameRow.id)
        .join(SequenceRow, FrameRow.sequence_id == SequenceRow.id)
        .where(SequenceRow.project_id == project_id, FrameRow.split == "labeled")
    )
    labeled = int(session.scalar(select(func.count()).select_from(in_project.subquery())) or 0)
    decisions = session.execute(
        select(ReviewItem.decided_at, ReviewItem.decision, ReviewItem.frame_id)
        .where(ReviewItem.project_id == project_id, ReviewItem.decision.in_(REVIEWED_IN))
        .order_by(ReviewItem.decided_at)
    ).all()
    labeled_ids = set(session.scalars(in_project).all())
    still = [d for d in decisions if d.frame_id in labeled_ids]
    start = labeled - len({d.frame_id for d in still})
    series = [
        {"at": d.decided_at.isoformat(), "labeled": start + k + 1, "decision": d.decision}
        for k, d in enumerate(still)
    ]
    return {"labeled": labeled, "initial": start, "series": series}


def model_history(session: Session, project_id: int) -> list[dict[str, Any]]:
    """Every model version, oldest first, with its validation metrics (no checkpoint)."""
    rows = session.scalars(
        select(ModelVersion)
        .where(ModelVersion.project_id == project_id)
        .order_by(ModelVersion.created_at, ModelVersion.id)
    ).all()
    return [
        {
            "id": m.id,
            "role": m.role,
            "window": [m.window_past, m.window_future],
            "promoted": m.promoted,
            "job_id": m.job_id,
            "created_at": m.created_at.isoformat(),
            "val_miou": (m.metrics or {}).get("val_miou"),
            "eval_miou": (m.metrics or {}).get("eval_miou"),
        }
        for m in rows
    ]


def next_cron_run(expr: str, after: dt.datetime, horizon_days: int = 400) -> dt.datetime | None:
    """The first minute strictly after ``after`` (UTC) that ``expr`` matches, or ``None``
    within ``horizon_days``. Raises ``ValueError`` for a bad expression."""
    cron = parse_cron(expr)
    start = after.astimezone(dt.UTC).replace(second=0, microsecond=0) + dt.timedelta(minutes=1)
    day = start.replace(hour=0, minute=0)
    for _ in range(horizon_days):
        if day.month in cron.months:
            for h in sorted(cron.hours):
                for m in sorted(cron.minutes):
                    t = day.replace(hour=h, minute=m)
                    if t >= start and cron.matches(t):
                        return t
        day += dt.timedelta(days=1)
    return None


def policy_state(session: Session, project: Project, now: dt.datetime) -> dict[str, Any]:
    """The retraining policy: the count trigger's progress, the cron's next run, and the
    retraining job that is queued or running, if any."""
    reviewed, last = reviewed_since_last_retrain(session, project.id)
    n = project.retrain_after_n_accepted
    active = session.scalar(
        select(Job)
        .where(
            Job.project_id == project.id,
            Job.type == JobType.RETRAIN,
            Job.status.in_(ACTIVE_JOB),
        )
        .order_by(Job.id.desc())
        .limit(1)
    )
    next_run: str | None = None
    cron_error: str | None = None
    if project.retrain_cron:
        try:
            t = next_cron_run(project.retrain_cron, now)
            next_run = t.isoformat() if t else None
        except ValueError as exc:
            cron_error = str(exc)
    return {
        "retrain_after_n_accepted": n,
        "reviewed_since_last_retrain": reviewed,
        "left_until_retrain": max(0, n - reviewed) if n else None,
        "last_retrain_at": last.isoformat() if last else None,
        "retrain_cron": project.retrain_cron,
        "next_cron_run": next_run,
        "cron_error": cron_error,
        "active_retrain_job": None
        if active is None
        else {"id": active.id, "status": active.status, "progress": active.progress or {}},
    }
