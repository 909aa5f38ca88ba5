"""Job tasks: one Celery task per job type, each the domain body of
:mod:`app.loop.job_bodies` run through :class:`worker.base.JobTask`; per fanned-out job
type a chunk task (:class:`worker.base.ChunkTask`); and the finaliser the reconciler
re-sends when a job's chunks all succeeded but its finaliser did not commit."""

from __future__ import annotations

from sqlalchemy import select

from app.db.session import session_scope
from app.db.tables import Job
from app.enums import JobType
from app.loop.chunks import finalise
from app.loop.enqueue import FINALISE_TASK, JOB_TASKS
from app.loop.job_bodies import BODIES, CHUNK_KINDS
from app.settings import get_settings
from worker.base import chunk_task, job_task
from worker.celery_app import celery_app

TASKS = {
    job_type: job_task(celery_app, JOB_TASKS[job_type][0])(body)
    for job_type, body in BODIES.items()
}
CHUNK_TASKS = {
    job_type: chunk_task(celery_app, job_type, kind) for job_type, kind in CHUNK_KINDS.items()
}


@celery_app.task(name=FINALISE_TASK, ignore_result=True)
def finalise_task(job_id: int) -> bool:
    """Run the finaliser of a fanned-out job whose chunks all succeeded (idempotent)."""
    settings = get_settings()
    with session_scope(settings.database_url) as db:
        job_type = db.scalar(select(Job.type).where(Job.id == job_id))
    if job_type is None or JobType(job_type) not in CHUNK_KINDS:
        return False
    return finalise(job_id, settings, CHUNK_KINDS[JobType(job_type)])
