"""Job tasks: one Celery task per job type, each the domain body of
:mod:`app.loop.job_bodies` run through :class:`worker.base.JobTask`."""

from __future__ import annotations

from app.loop.enqueue import JOB_TASKS
from app.loop.job_bodies import BODIES
from worker.base import job_task
from worker.celery_app import celery_app

TASKS = {
    job_type: job_task(celery_app, JOB_TASKS[job_type][0])(body)
    for job_type, body in BODIES.items()
}
