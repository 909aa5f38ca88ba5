"""The job lifecycle every task shares: claim, heartbeat, progress, finish, retry, cancel.

Ownership: a job is claimed by moving it ``queued -> running`` and bumping ``attempts`` in
one transaction; that attempt number is the owner's token. Every later write (heartbeat,
progress, result) is conditional on ``status = 'running' AND attempts = token``, so a
cancelled job, or one the reconciler handed to another worker, stops its old owner at the
next progress report instead of letting two runs interleave. A duplicate message (Redis
redelivery, reconciler re-enqueue) finds the job not ``queued`` and does nothing.

``heartbeat_at`` is the last sign of life: set when the job is enqueued and refreshed by a
background thread while it runs; the reconciler re-enqueues jobs whose heartbeat is stale.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
import traceback
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

from celery import Task
from celery.exceptions import SoftTimeLimitExceeded
from sqlalchemy import update
from sqlalchemy.exc import InterfaceError, OperationalError
from sqlalchemy.orm import Session

from app.db.session import session_scope
from app.db.tables import Job, utcnow
from app.settings import Settings, get_settings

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
    """Handed to each task body: the job, settings, DB access and progress reporting."""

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
                .where(Job.id == self.job.id, Job.status == "running")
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


def _claim(job_id: int, settings: Settings) -> JobInfo | None:
    """Move a queued job to running and return its info, or ``None`` if it is not queued."""
    with session_scope(settings.database_url) as s:
        job = s.get(Job, job_id, with_for_update=True)
        if job is None or job.status != "queued":
            return None
        job.status = "running"
        job.attempts += 1
        now = utcnow()
        job.started_at = job.started_at or now
        job.heartbeat_at = now
        job.error = None
        return JobInfo(job.id, job.project_id, job.type, dict(job.params or {}), job.attempts)


def _heartbeat(ctx: JobContext, stop: threading.Event) -> None:
    while not stop.wait(ctx.settings.heartbeat_interval_s):
        try:
            if not ctx._owned({"heartbeat_at": utcnow()}):
                ctx._stopped.set()
                return
        except TRANSIENT_ERRORS as exc:  # the DB blipped; the next beat may succeed
            ctx.log.warning("heartbeat failed: %s", exc)


def _finish(ctx: JobContext, status: str, **values: Any) -> bool:
    values.setdefault("finished_at", utcnow())
    return ctx._owned({"status": status, **values})


def mark_enqueued(session: Session, job_id: int) -> None:
    """Touch ``heartbeat_at`` when a message is sent, so the reconciler waits a full period."""
    session.execute(update(Job).where(Job.id == job_id).values(heartbeat_at=utcnow()))


class JobTask(Task):  # type: ignore[misc]
    """Base class of job tasks: ``body(ctx) -> result dict`` does the work."""

    abstract = True

    def run_job(self, job_id: int, body: Callable[[JobContext], dict[str, Any]]) -> None:
        """Claim ``job_id``, run ``body`` with heartbeats, record success or failure."""
        settings = get_settings()
        info = _claim(int(job_id), settings)
        if info is None:
            log.info("job %s: not queued (done, cancelled or owned elsewhere); skipping", job_id)
            return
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
            _finish(ctx, "succeeded", result=result, progress=done)
            adapter.info("job %s succeeded", info.id)
        except JobStoppedError:
            adapter.info("job %s stopped (cancelled or taken over)", info.id)
        except TRANSIENT_ERRORS as exc:
            self._retry_or_fail(ctx, exc)
        except SoftTimeLimitExceeded:
            _finish(ctx, "failed", error="time limit exceeded (CONCORD_TASK_SOFT_TIME_LIMIT_S)")
        except Exception as exc:
            adapter.error("job %s failed: %s\n%s", info.id, exc, traceback.format_exc())
            _finish(ctx, "failed", error=f"{type(exc).__name__}: {exc}")
        finally:
            stop.set()
            beat.join(timeout=5)

    def _retry_or_fail(self, ctx: JobContext, exc: BaseException) -> None:
        s = ctx.settings
        if ctx.job.attempt > s.task_max_retries:
            _finish(ctx, "failed", error=f"transient error, retries exhausted: {exc}")
            return
        delay = s.task_retry_backoff_s * 2 ** (ctx.job.attempt - 1)
        ctx.log.warning("job %s transient error %s; retry in %.1fs", ctx.job.id, exc, delay)
        # Back to queued first (the DB is the truth), then a delayed message.
        with contextlib.suppress(*TRANSIENT_ERRORS):
            back = {"status": "queued", "error": f"retrying after: {exc}", "heartbeat_at": utcnow()}
            ctx._owned(back)
        from worker.celery_app import JOB_TASKS, queue_name

        queue = queue_name(JOB_TASKS[ctx.job.type][1], s)
        self.apply_async(args=[ctx.job.id], countdown=delay, queue=queue)


def job_task(app: Any, name: str) -> Callable[[Callable[[JobContext], dict[str, Any]]], Any]:
    """Register ``fn(ctx) -> result`` as Celery task ``name`` taking a job id."""

    def deco(fn: Callable[[JobContext], dict[str, Any]]) -> Any:
        @app.task(name=name, base=JobTask, bind=True)
        def _task(self: JobTask, job_id: int) -> None:
            self.run_job(job_id, fn)

        return _task

    return deco
