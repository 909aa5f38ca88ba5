"""The retraining policy in one place: when a retraining is due, that only one runs at a
time, which knobs it trains with, and whether its models replace the promoted ones
(documented in ``docs/SERVICE.md``).

* Count trigger: retrain once ``N`` frames were accepted or corrected since the last
  retraining job was created (``N`` = the project's ``retrain_after_n_accepted``;
  ``None``/0 disables it). Checked right after each review decision, so it fires at once.
* Cron trigger: a five-field cron expression (:mod:`app.loop.cron`) fires once per
  matching minute since the last cron-triggered retraining (or the project's creation);
  beat's tick checks it.
* One at a time: :func:`maybe_schedule_retrain` locks the project row (``SELECT ... FOR
  UPDATE`` on PostgreSQL; SQLite transactions here are ``BEGIN IMMEDIATE``, a write lock)
  and creates the job only when no retraining of the project is queued or running.
* Parameters: a retraining job takes the project's ``retrain_params`` for every knob its
  own params do not set, whoever creates it (the API or the policy).
* Promotion: a new model version is promoted only when its validation mIoU beats the
  promoted one by more than ``min_gain`` (strictly); with no promoted model the first
  candidate is promoted. Teachers compete as a group (mean validation mIoU). The decision
  and both numbers are recorded.
"""

from __future__ import annotations

import datetime as dt
import logging
from dataclasses import dataclass
from typing import Any

import numpy as np
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.db.session import session_scope
from app.db.tables import Job, ModelVersion, Project, ReviewItem, utcnow
from app.enums import ACTIVE_JOB, Decision, JobType
from app.loop.cron import cron_due
from app.loop.enqueue import Sender, try_enqueue
from app.loop.jobs import create_job_row
from app.settings import Settings, get_settings

log = logging.getLogger("concord.schedule")


def count_due(new_reviewed: int, retrain_after: int | None) -> bool:
    """Count trigger: ``new_reviewed`` accepted/corrected frames since the last retraining."""
    return bool(retrain_after) and retrain_after is not None and new_reviewed >= retrain_after


def reviewed_since_last_retrain(db: Session, project_id: int) -> tuple[int, dt.datetime | None]:
    """What the count trigger counts: accepted + corrected decisions since the newest
    retraining job was created (or ever), and that job's creation time (``None``: none)."""
    last = db.scalar(
        select(func.max(Job.created_at)).where(
            Job.project_id == project_id, Job.type == JobType.RETRAIN
        )
    )
    q = select(func.count(ReviewItem.id)).where(
        ReviewItem.project_id == project_id,
        ReviewItem.decision.in_((Decision.ACCEPT, Decision.CORRECT)),
    )
    if last is not None:
        q = q.where(ReviewItem.decided_at > last)
    return int(db.scalar(q) or 0), last


def retrain_due(db: Session, project_id: int, now: dt.datetime | None = None) -> str | None:
    """Why a retraining of ``project_id`` is due now (``"count"``/``"cron"``), else ``None``."""
    now = now or utcnow()
    project = db.get(Project, project_id)
    if project is None:
        return None
    is_retrain = (Job.project_id == project_id) & (Job.type == JobType.RETRAIN)
    if project.retrain_after_n_accepted:
        reviewed, _ = reviewed_since_last_retrain(db, project_id)
        if count_due(reviewed, project.retrain_after_n_accepted):
            return "count"
    if project.retrain_cron:
        history = db.execute(
            select(Job.created_at, Job.params).where(is_retrain).order_by(Job.created_at.desc())
        ).all()
        cron_runs = (t for t, p in history if (p or {}).get("trigger") == "cron")
        last_cron = next(cron_runs, project.created_at)
        try:
            if cron_due(project.retrain_cron, last_cron, now):
                return "cron"
        except ValueError as exc:
            log.warning("project %s: bad retrain_cron: %s", project_id, exc)
    return None


def merge_retrain_params(db: Session, project_id: int, params: dict[str, Any]) -> dict[str, Any]:
    """``params`` over the project's ``retrain_params`` (a job's own knobs win)."""
    project = db.get(Project, project_id)
    defaults = (project.retrain_params or {}) if project is not None else {}
    return {**defaults, **params}


def create_retrain_job(
    db: Session,
    project_id: int,
    params: dict[str, Any] | None = None,
    idempotency_key: str | None = None,
) -> tuple[Job, bool]:
    """:func:`app.loop.jobs.create_job_row` for a retraining, with the project's defaults."""
    merged = merge_retrain_params(db, project_id, dict(params or {}))
    return create_job_row(db, project_id, JobType.RETRAIN, merged, idempotency_key)


def active_retrains(db: Session, project_id: int) -> int:
    """Retraining jobs of the project queued or running."""
    q = select(func.count(Job.id)).where(
        Job.project_id == project_id, Job.type == JobType.RETRAIN, Job.status.in_(ACTIVE_JOB)
    )
    return int(db.scalar(q) or 0)


def maybe_schedule_retrain(
    project_id: int,
    settings: Settings | None = None,
    now: dt.datetime | None = None,
    sender: Sender | None = None,
) -> int | None:
    """Create and enqueue a retraining job if the policy says so and none is active.

    Returns the new job id, or ``None``.
    """
    s = settings or get_settings()
    with session_scope(s.database_url) as db:
        trigger = retrain_due(db, project_id, now)
    if trigger is None:
        return None
    with session_scope(s.database_url) as db:
        # The lock: concurrent checkers serialise here and the loser sees the winner's job.
        db.execute(select(Project.id).where(Project.id == project_id).with_for_update())
        if active_retrains(db, project_id):
            return None
        job, _ = create_retrain_job(db, project_id, {"trigger": trigger})
        job_id = int(job.id)
    log.info("project %s: retraining job %s created (trigger %s)", project_id, job_id, trigger)
    try_enqueue(job_id, JobType.RETRAIN, sender, s)
    return job_id


def retrain_tick(settings: Settings | None = None, sender: Sender | None = None) -> list[int]:
    """Check every project with a policy; returns the ids of jobs created."""
    s = settings or get_settings()
    with session_scope(s.database_url) as db:
        ids = db.scalars(
            select(Project.id).where(
                (Project.retrain_after_n_accepted > 0) | (Project.retrain_cron.is_not(None))
            )
        ).all()
    created = [maybe_schedule_retrain(int(pid), s, sender=sender) for pid in ids]
    return [j for j in created if j is not None]


# ---------------------------------------------------------------------------- promotion
@dataclass(frozen=True)
class PromotionDecision:
    promote: bool
    candidate: float
    incumbent: float | None
    reason: str

    def as_dict(self) -> dict[str, object]:
        return {
            "promote": self.promote,
            "candidate_miou": self.candidate,
            "incumbent_miou": self.incumbent,
            "reason": self.reason,
        }


def decide_promotion(
    candidate: float, incumbent: float | None, min_gain: float = 0.0
) -> PromotionDecision:
    """Promote ``candidate`` (validation mIoU) only if it beats ``incumbent`` by > ``min_gain``."""
    if incumbent is None:
        return PromotionDecision(True, candidate, None, "no promoted model yet")
    if candidate > incumbent + min_gain:
        return PromotionDecision(
            True, candidate, incumbent, f"candidate {candidate:.4f} beats promoted {incumbent:.4f}"
        )
    return PromotionDecision(
        False,
        candidate,
        incumbent,
        f"candidate {candidate:.4f} does not beat promoted {incumbent:.4f}",
    )


def mean_val_miou(mvs: list[ModelVersion]) -> float | None:
    """Mean validation mIoU of a group of model versions; ``None`` when one has none."""
    vals = [m.metrics.get("val_miou") for m in mvs]
    if not vals or any(v is None for v in vals):
        return None
    return float(np.mean([float(v) for v in vals if v is not None]))


def promote(
    db: Session, project_id: int, role: str, candidate_ids: list[int], min_gain: float = 0.0
) -> dict[str, Any]:
    """Promote ``candidate_ids`` (one role) if they beat the promoted ones on validation.

    The decision and both numbers are returned and stored in each candidate's metrics.
    Locks the project row, so two finishing jobs never both promote.
    """
    db.execute(select(Project.id).where(Project.id == project_id).with_for_update())
    cands = list(db.scalars(select(ModelVersion).where(ModelVersion.id.in_(candidate_ids))).all())
    current = list(
        db.scalars(
            select(ModelVersion).where(
                ModelVersion.project_id == project_id,
                ModelVersion.role == role,
                ModelVersion.promoted.is_(True),
                ModelVersion.id.not_in(candidate_ids),
            )
        ).all()
    )
    cand, inc = mean_val_miou(cands), mean_val_miou(current)
    if not current:
        decision = decide_promotion(cand if cand is not None else 0.0, None)
    elif cand is None or inc is None:  # nothing to compare on: keep the promoted one
        decision = PromotionDecision(False, cand or 0.0, inc, "no validation mIoU to compare")
    else:
        decision = decide_promotion(cand, inc, min_gain)
    record = {**decision.as_dict(), "role": role, "candidates": candidate_ids}
    record["incumbents"] = [m.id for m in current]
    if decision.promote:
        for m in current:
            m.promoted = False
    for m in cands:
        m.promoted = decision.promote or m.promoted
        m.metrics = {**m.metrics, "promotion": record}
    log.info("promotion %s: %s", role, decision.reason)
    return record
