"""Job rows and their lifecycle: create, claim, heartbeat, progress, finish, retry, cancel.

Ownership: a job is claimed by moving it ``queued -> running`` and bumping ``attempts`` in
one transaction; that attempt number is the owner's token. Every later write (heartbeat,
progress, result) is conditional on ``status = 'running' AND attempts = token``, so a
cancelled job, or one the reconciler handed to another worker, stops its old owner at the
next progress report instead of letting two runs interleave.

``heartbeat_at`` is the last sign of life: set when the job is created and refreshed by a
background thread while it runs; the reconciler re-enqueues jobs whose heartbeat is stale.

A message for a job that is already ``running`` is either a duplicate (its owner is alive)
or the redelivery of a message whose owner died (Celery gives a killed pool child's message
back at once). The claim tells them apart by the heartbeat: it takes the job over as soon
as the owner has missed :data:`TAKEOVER_HEARTBEATS` beats (waiting that long at most, and
dropping the message as soon as a new beat shows the owner alive), so a killed pool child's
job restarts within a few heartbeats instead of waiting for the reconciler.

Nothing here knows Celery: :func:`run_job` takes the body and a ``retry_later`` callback,
and the worker's task class (``worker/base.py``) passes its own.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import logging
import threading
import time
import traceback
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

from sqlalchemy import and_, func, or_, select, update
from sqlalchemy.exc import InterfaceError, OperationalError
from sqlalchemy.orm import Session

from app.db.session import session_scope
from app.db.tables import Job, utcnow
from app.enums import ACTIVE_JOB, JobStatus, JobType
from app.settings import Settings

log = logging.getLogger("concord.worker")

# Errors worth retrying: the database or broker briefly unreachable. Data errors are not.
TRANSIENT_ERRORS: tuple[type[BaseException], ...] = (
    OperationalError,
    InterfaceError,
    ConnectionError,
    TimeoutError,
)
# Seconds between progress writes (the last one of a stage is always written).
PROGRESS_MIN_INTERVAL_S = 0.5
# Missed heartbeats after which a message for a running job takes it over: the heartbeat
# thread writes every interval, so three silent intervals mean its process is gone.
TAKEOVER_HEARTBEATS = 3.0


class JobStoppedError(Exception):
    """The job was cancelled or handed to another attempt: stop without writing results."""


class JobFailedError(Exception):
    """A permanent, user-facing failure (bad input, missing prerequisite)."""


@dataclass(frozen=True)
class JobInfo:
    """The job row as the task sees it when it starts."""

    id: int
    project_id: int
    type: str
    params: dict[str, Any]
    attempt: int


@dataclass
class JobContext:
    """Handed to each job body: the job, settings, DB access and progress reporting."""

    job: JobInfo
    settings: Settings
    log: logging.LoggerAdapter[logging.Logger]
    _stage: str = ""
    _stage_started: float = 0.0
    _last_write: float = 0.0
    _stopped: threading.Event = field(default_factory=threading.Event)

    @contextlib.contextmanager
    def session(self) -> Iterator[Session]:
        """A committed-on-exit session on the configured database."""
        with session_scope(self.settings.database_url) as s:
            yield s

    def _owned(self, values: dict[str, Any]) -> bool:
        with self.session() as s:
            res = s.execute(
                update(Job)
                .where(Job.id == self.job.id, Job.status == JobStatus.RUNNING)
                .where(Job.attempts == self.job.attempt)
                .values(**values)
            )
            return bool(getattr(res, "rowcount", 0))

    def check(self) -> None:
        """Raise :class:`JobStoppedError` when the job was cancelled or taken over."""
        if self._stopped.is_set():
            j = self.job
            raise JobStoppedError(f"job {j.id} attempt {j.attempt} no longer owns the job")

    def progress(self, stage: str, done: int, total: int, **extra: Any) -> None:
        """Report ``done`` of ``total`` units of ``stage`` (with an ETA); checks cancellation."""
        now = time.monotonic()
        if stage != self._stage:
            self._stage, self._stage_started = stage, now
        self.check()
        if done < total and now - self._last_write < PROGRESS_MIN_INTERVAL_S:
            return
        elapsed = now - self._stage_started
        eta = elapsed / done * (total - done) if done > 0 else None
        prog = {"stage": stage, "done": done, "total": total, "eta_s": eta, **extra}
        self._last_write = now
        if not self._owned({"progress": prog, "heartbeat_at": utcnow()}):
            self._stopped.set()
            self.check()

    def callback(self, stage: str, total: int) -> Callable[[int], None]:
        """A ``done -> None`` callback for ``models/`` loops."""
        return lambda done: self.progress(stage, done, total)


def create_job_row(
    db: Session,
    project_id: int,
    job_type: str,
    params: dict[str, Any] | None = None,
    idempotency_key: str | None = None,
) -> tuple[Job, bool]:
    """Add a queued job to ``db`` (not committed); ``(job, created)``.

    ``params`` are stored as given (a retraining's defaults are merged by
    :func:`app.loop.retrain.create_retrain_job`). With an ``idempotency_key`` already used
    in the project, returns that job instead.
    """
    if job_type not in set(JobType):
        raise ValueError(f"unknown job type {job_type!r}; choose from {sorted(JobType)}")
    if idempotency_key:
        existing = db.scalar(
            select(Job).where(Job.project_id == project_id, Job.idempotency_key == idempotency_key)
        )
        if existing is not None:
            return existing, False
    job = Job(
        project_id=project_id,
        type=JobType(job_type).value,
        params=dict(params or {}),
        status=JobStatus.QUEUED.value,
        progress={"stage": "queued", "done": 0, "total": 0, "eta_s": None},
        idempotency_key=idempotency_key,
        heartbeat_at=utcnow(),
    )
    db.add(job)
    db.flush()
    return job, True


def cancel_job(db: Session, job: Job) -> bool:
    """Cancel a queued or running ``job`` (a running one stops at its next progress
    report); ``False`` when it had finished first. Commits."""
    db.execute(
        update(Job)
        .where(Job.id == job.id, Job.status.in_(ACTIVE_JOB))
        .values(status=JobStatus.CANCELLED.value, finished_at=utcnow())
    )
    db.commit()
    db.refresh(job)
    return job.status == JobStatus.CANCELLED


def claim(job_id: int, settings: Settings) -> JobInfo | None:
    """Move a queued job to running, or take over a running job whose owner stopped beating;
    its info, or ``None`` (finished, cancelled, or its owner is alive).

    For a running job this waits until the owner has been silent for
    :data:`TAKEOVER_HEARTBEATS` heartbeat intervals (at most that long), and gives up as soon
    as a newer heartbeat appears. The take-over is one conditional UPDATE on the status and
    the heartbeat age, so of two claimers (a redelivery, the reconciler's message) one wins.
    """
    silence = TAKEOVER_HEARTBEATS * settings.heartbeat_interval_s
    first_beat: dt.datetime | None = None
    while True:
        with session_scope(settings.database_url) as s:
            row = s.execute(
                select(Job.status, Job.heartbeat_at, Job.created_at).where(Job.id == job_id)
            ).first()
            if row is None or row.status not in (JobStatus.QUEUED, JobStatus.RUNNING):
                return None
            now = utcnow()
            cutoff = now - dt.timedelta(seconds=silence)
            last_seen = func.coalesce(Job.heartbeat_at, Job.created_at)
            res = s.execute(
                update(Job)
                .where(Job.id == job_id)
                .where(
                    or_(
                        Job.status == JobStatus.QUEUED,
                        and_(Job.status == JobStatus.RUNNING, last_seen < cutoff),
                    )
                )
                .values(
                    status=JobStatus.RUNNING.value,
                    attempts=Job.attempts + 1,
                    heartbeat_at=now,
                    error=None,
                )
            )
            if getattr(res, "rowcount", 0):
                job = s.get(Job, job_id)
                assert job is not None
                job.started_at = job.started_at or now
                if row.status == JobStatus.RUNNING:
                    log.warning(
                        "job %s: no heartbeat for %.1fs; attempt %s takes it over",
                        job_id, silence, job.attempts,
                    )  # fmt: skip
                return JobInfo(
                    job.id, job.project_id, job.type, dict(job.params or {}), job.attempts
                )
            beat = row.heartbeat_at or row.created_at
        if row.status != JobStatus.RUNNING:
            continue  # claimed or re-queued between the read and the update: look again
        if first_beat is None:
            first_beat = beat
        elif beat != first_beat:
            return None  # the owner beat since this message arrived: it is alive
        age = (utcnow() - beat).total_seconds()
        time.sleep(min(max(silence - age, 0.0) + 0.05, silence))


def _heartbeat(ctx: JobContext, stop: threading.Event) -> None:
    while not stop.wait(ctx.settings.heartbeat_interval_s):
        try:
            if not ctx._owned({"heartbeat_at": utcnow()}):
                ctx._stopped.set()
                return
        except TRANSIENT_ERRORS as exc:  # the DB blipped; the next beat may succeed
            ctx.log.warning("heartbeat failed: %s", exc)


def finish(ctx: JobContext, status: JobStatus, **values: Any) -> bool:
    """Record the end of the owned attempt; ``False`` when it no longer owns the job."""
    values.setdefault("finished_at", utcnow())
    return ctx._owned({"status": status.value, **values})


@dataclass(frozen=True)
class Outcome:
    """How one attempt ended: ``succeeded``, ``failed``, ``retry``, ``stopped`` or ``skipped``."""

    kind: str
    info: JobInfo | None = None


def run_job(
    job_id: int,
    body: Callable[[JobContext], dict[str, Any]],
    settings: Settings,
    retry_later: Callable[[JobInfo, float], None],
    time_limit_errors: tuple[type[BaseException], ...] = (),
) -> Outcome:
    """Claim ``job_id``, run ``body`` with heartbeats, record success or failure.

    A transient error puts the job back to ``queued`` and calls ``retry_later(job, delay)``
    (exponential backoff) until ``task_max_retries``; ``time_limit_errors`` (the worker's
    soft time limit) fail the job naming the setting.
    """
    info = claim(int(job_id), settings)
    if info is None:
        log.info("job %s: not queued (done, cancelled or owned elsewhere); skipping", job_id)
        return Outcome("skipped")
    adapter = logging.LoggerAdapter(log, {"job_id": info.id})
    ctx = JobContext(job=info, settings=settings, log=adapter)
    adapter.info("job %s (%s) attempt %s started", info.id, info.type, info.attempt)
    stop = threading.Event()
    beat = threading.Thread(target=_heartbeat, args=(ctx, stop), daemon=True)
    beat.start()
    try:
        result = body(ctx)
        ctx.check()
        done = {"stage": "done", "done": 1, "total": 1, "eta_s": 0.0}
        finish(ctx, JobStatus.SUCCEEDED, result=result, progress=done)
        adapter.info("job %s succeeded", info.id)
        return Outcome("succeeded", info)
    except JobStoppedError:
        adapter.info("job %s stopped (cancelled or taken over)", info.id)
        return Outcome("stopped", info)
    except TRANSIENT_ERRORS as exc:
        return _retry_or_fail(ctx, exc, retry_later)
    except time_limit_errors:
        error = "time limit exceeded (CONCORD_TASK_SOFT_TIME_LIMIT_S)"
        finish(ctx, JobStatus.FAILED, error=error)
        return Outcome("failed", info)
    except Exception as exc:
        adapter.error("job %s failed: %s\n%s", info.id, exc, traceback.format_exc())
        finish(ctx, JobStatus.FAILED, error=f"{type(exc).__name__}: {exc}")
        return Outcome("failed", info)
    finally:
        stop.set()
        beat.join(timeout=5)


def _retry_or_fail(
    ctx: JobContext, exc: BaseException, retry_later: Callable[[JobInfo, float], None]
) -> Outcome:
    s = ctx.settings
    if ctx.job.attempt > s.task_max_retries:
        finish(ctx, JobStatus.FAILED, error=f"transient error, retries exhausted: {exc}")
        return Outcome("failed", ctx.job)
    delay = s.task_retry_backoff_s * 2 ** (ctx.job.attempt - 1)
    ctx.log.warning("job %s transient error %s; retry in %.1fs", ctx.job.id, exc, delay)
    # Back to queued first (the DB is the truth), then a delayed message.
    with contextlib.suppress(*TRANSIENT_ERRORS):
        back = {
            "status": JobStatus.QUEUED.value,
            "error": f"retrying after: {exc}",
            "heartbeat_at": utcnow(),
        }
        ctx._owned(back)
    retry_later(ctx.job, delay)
    return Outcome("retry", ctx.job)
