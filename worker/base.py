"""The Celery side of a job: a task class that runs a domain body through
:func:`app.loop.jobs.run_job` (claim, heartbeat, finish) and retries by re-sending itself
with a countdown. Per-task metrics come from the job rows (:mod:`app.job_metrics`)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from celery import Task
from celery.exceptions import SoftTimeLimitExceeded

from app.loop.chunks import ChunkKind, run_chunk
from app.loop.enqueue import CHUNK_TASKS, job_queue
from app.loop.jobs import JobContext, JobInfo, run_job
from app.settings import get_settings


class JobTask(Task):  # type: ignore[misc]
    """Base class of job tasks: ``body(ctx) -> result dict`` does the work."""

    abstract = True

    def run_job(self, job_id: int, body: Callable[[JobContext], dict[str, Any]]) -> None:
        """Run ``body`` for ``job_id``; a transient error re-sends this task after a delay."""
        settings = get_settings()

        def retry_later(job: JobInfo, delay: float) -> None:
            self.apply_async(args=[job.id], countdown=delay, queue=job_queue(job.type, settings))

        run_job(job_id, body, settings, retry_later, (SoftTimeLimitExceeded,))


class ChunkTask(Task):  # type: ignore[misc]
    """Base class of chunk tasks of a fanned-out job type (argument: the chunk id)."""

    abstract = True
    job_type: str = ""

    def run_chunk(self, chunk_id: int, kind: ChunkKind) -> None:
        settings = get_settings()
        queue = job_queue(self.job_type, settings)

        def retry_later(cid: int, delay: float) -> None:
            self.apply_async(args=[cid], countdown=delay, queue=queue)

        worker = str(getattr(self.request, "hostname", "") or "")
        run_chunk(chunk_id, kind, settings, retry_later, worker, (SoftTimeLimitExceeded,))


def chunk_task(app: Any, job_type: str, kind: ChunkKind) -> Any:
    """Register the chunk task of ``job_type`` (its name from ``CHUNK_TASKS``)."""

    @app.task(name=CHUNK_TASKS[job_type], base=ChunkTask, bind=True)  # type: ignore[index]
    def _task(self: ChunkTask, chunk_id: int) -> None:
        self.job_type = job_type
        self.run_chunk(chunk_id, kind)

    return _task


def job_task(app: Any, name: str) -> Callable[[Callable[[JobContext], dict[str, Any]]], Any]:
    """Register ``fn(ctx) -> result`` as Celery task ``name`` taking a job id."""

    def deco(fn: Callable[[JobContext], dict[str, Any]]) -> Any:
        @app.task(name=name, base=JobTask, bind=True)
        def _task(self: JobTask, job_id: int) -> None:
            self.run_job(job_id, fn)

        return _task

    return deco
