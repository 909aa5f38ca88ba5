"""The Celery app, configured from :mod:`app.settings` alone.

Production: ``CONCORD_BROKER_URL=redis://...``. Embedded default: kombu's filesystem
transport under ``<data_dir>/broker`` (works across processes on one host; it cannot
redeliver a message whose worker died, which the reconciler covers from the database).

The broker only carries job ids; every task takes ``job_id`` and reads the rest from the
database, so a lost or duplicated message is harmless (see ``docs/SERVICE.md``).
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path
from typing import Any

from celery import Celery
from celery.signals import worker_process_init
from kombu.entity import Queue
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.db.session import session_scope
from app.db.tables import Job, Project, utcnow
from app.settings import Settings, get_settings
from worker.schedule import beat_schedule

log = logging.getLogger("concord.worker")

# Job type -> (task name, queue kind). Training-like work never blocks labeling.
JOB_TASKS: dict[str, tuple[str, str]] = {
    "train_teachers": ("concord.train_teachers", "training"),
    "train_student": ("concord.train_student", "training"),
    "retrain": ("concord.retrain", "training"),
    "evaluate": ("concord.evaluate", "training"),
    "pseudo_label": ("concord.pseudo_label", "inference"),
    "export": ("concord.export", "inference"),
}


def queue_name(kind: str, settings: Settings | None = None) -> str:
    """Concrete queue for a queue kind (``training``/``inference``), from settings."""
    s = settings or get_settings()
    return s.queue_training if kind == "training" else s.queue_inference


def broker_folders(settings: Settings) -> dict[str, Path]:
    """Folders of the filesystem broker (created on demand)."""
    root = settings.broker_dir
    folders = {"data": root / "data", "processed": root / "processed", "control": root / "control"}
    for f in folders.values():
        f.mkdir(parents=True, exist_ok=True)
    return folders


def visibility_timeout_s(settings: Settings) -> int:
    """Redis visibility timeout: longer than the longest hard time limit, so a message of a
    long-running task is never handed to a second worker while the first still runs."""
    return int(settings.task_hard_time_limit_s * 1.25) + 600


def celery_config(settings: Settings) -> dict[str, Any]:
    """The Celery configuration mapping derived from ``settings``."""
    transport: dict[str, Any]
    if settings.broker_url.startswith("filesystem"):
        folders = broker_folders(settings)
        transport = {
            "data_folder_in": str(folders["data"]),
            "data_folder_out": str(folders["data"]),
            "processed_folder": str(folders["processed"]),
            # kombu defaults this to ./control, i.e. the caller's working directory
            "control_folder": str(folders["control"]),
            "store_processed": False,
        }
    else:
        transport = {"visibility_timeout": visibility_timeout_s(settings)}
    training, inference = settings.queue_training, settings.queue_inference
    control = settings.queue_control
    routes = {task: {"queue": queue_name(kind, settings)} for task, kind in JOB_TASKS.values()}
    routes["concord.reconcile"] = {"queue": control}
    routes["concord.retrain_tick"] = {"queue": control}
    return {
        "broker_url": settings.broker_url,
        "broker_transport_options": transport,
        "broker_connection_retry_on_startup": True,
        # No result backend: job state lives in the database.
        "result_backend": settings.result_backend or None,
        "task_ignore_result": True,
        "task_acks_late": True,
        "task_reject_on_worker_lost": True,
        "worker_prefetch_multiplier": settings.worker_prefetch,
        "worker_concurrency": settings.worker_concurrency,
        "task_soft_time_limit": settings.task_soft_time_limit_s,
        "task_time_limit": settings.task_hard_time_limit_s,
        "task_queues": (Queue(training), Queue(inference), Queue(control)),
        "task_default_queue": inference,
        "task_routes": routes,
        "task_serializer": "json",
        "accept_content": ["json"],
        "worker_hijack_root_logger": False,
        "worker_send_task_events": False,
        "beat_schedule_filename": str(
            settings.beat_schedule_file or settings.data_dir / "celerybeat-schedule"
        ),
    }


# Task modules a worker imports: every task, or (the control worker, worker.control_app)
# only beat's ticks, which need no torch (about 60 instead of 290 MiB per process).
CONTROL_TASK_MODULES = ("worker.reconciler", "worker.schedule")
TASK_MODULES = ("worker.tasks", *CONTROL_TASK_MODULES)


def make_celery(settings: Settings | None = None) -> Celery:
    """A Celery app for ``settings`` (default: the process settings)."""
    s = settings or get_settings()
    app = Celery("concord")
    app.conf.update(celery_config(s))
    # Import tasks lazily on worker start so the API can enqueue without loading torch.
    app.conf.imports = TASK_MODULES
    app.conf.beat_schedule = beat_schedule(s)
    return app


celery_app = make_celery()


@worker_process_init.connect
def _init_worker_process(**_: Any) -> None:
    """Per worker process: torch thread count (DB engines are already per-process); a
    worker whose task modules never loaded torch (the control worker) stays without it."""
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(max(1, get_settings().torch_threads))


def enqueue_job(
    job_id: int, job_type: str, app: Celery | None = None, settings: Settings | None = None
) -> None:
    """Send ``job_id`` to its queue. Callers commit the job row *before* calling this.

    If sending fails the committed row stays ``queued`` and the reconciler sends it later.
    """
    task, kind = JOB_TASKS[job_type]
    (app or celery_app).send_task(task, args=[job_id], queue=queue_name(kind, settings))


def create_job_row(
    db: Session,
    project_id: int,
    job_type: str,
    params: dict[str, Any] | None = None,
    idempotency_key: str | None = None,
) -> tuple[Job, bool]:
    """Add a queued job to ``db`` (not committed); ``(job, created)``.

    A ``retrain`` job takes the project's ``retrain_params`` for every knob ``params`` does
    not set, whoever creates it (the API or the policy). With an ``idempotency_key`` already
    used in the project, returns that job instead.
    """
    if job_type not in JOB_TASKS:
        raise ValueError(f"unknown job type {job_type!r}; choose from {sorted(JOB_TASKS)}")
    if idempotency_key:
        existing = db.scalar(
            select(Job).where(Job.project_id == project_id, Job.idempotency_key == idempotency_key)
        )
        if existing is not None:
            return existing, False
    params = dict(params or {})
    if job_type == "retrain":
        project = db.get(Project, project_id)
        params = {**((project.retrain_params or {}) if project is not None else {}), **params}
    job = Job(
        project_id=project_id,
        type=job_type,
        params=params,
        status="queued",
        progress={"stage": "queued", "done": 0, "total": 0, "eta_s": None},
        idempotency_key=idempotency_key,
        heartbeat_at=utcnow(),
    )
    db.add(job)
    db.flush()
    return job, True


def try_enqueue(
    job_id: int, job_type: str, app: Celery | None = None, settings: Settings | None = None
) -> bool:
    """:func:`enqueue_job`, logging instead of raising: a committed row is never lost, the
    reconciler sends it once the broker is back."""
    try:
        enqueue_job(job_id, job_type, app, settings)
        return True
    except Exception as exc:
        log.warning("enqueue of job %s failed (reconciler will retry): %s", job_id, exc)
        return False


def submit_job(
    project_id: int,
    job_type: str,
    params: dict[str, Any] | None = None,
    idempotency_key: str | None = None,
    settings: Settings | None = None,
) -> int:
    """Create a queued job row, commit, then enqueue its id; returns the job id."""
    s = settings or get_settings()
    with session_scope(s.database_url) as db:
        job, created = create_job_row(db, project_id, job_type, params, idempotency_key)
        job_id = int(job.id)
    if created:
        try_enqueue(job_id, job_type, None, s)
    return job_id
