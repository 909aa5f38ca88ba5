"""The Celery app, configured from :mod:`app.settings` alone.

Production: ``CONCORD_BROKER_URL=redis://...``. Embedded default: a filesystem transport
under ``<data_dir>/broker`` (:mod:`app.loop.file_broker`; works across processes on one
host; it cannot redeliver a message whose worker died, which the reconciler covers from
the database).

The broker only carries job ids; every task takes ``job_id`` and reads the rest from the
database, so a lost or duplicated message is harmless (see ``docs/SERVICE.md``). Where a
message goes (task names, queues, transport options) is :mod:`app.loop.enqueue`'s.
"""

from __future__ import annotations

import sys
from typing import Any

from celery import Celery
from celery.signals import worker_init, worker_process_init
from kombu.entity import Queue

from app.loop.enqueue import (
    CHUNK_TASKS,
    FINALISE_TASK,
    JOB_TASKS,
    RECONCILE_TASK,
    RETRAIN_TICK_TASK,
    CelerySender,
    broker_transport,
    broker_transport_options,
    job_queue,
    queue_name,
)
from app.settings import Settings, get_settings
from worker.tempdirs import claim_temp_dir, remove_stale_temp_dirs


def beat_schedule(settings: Settings) -> dict[str, dict[str, Any]]:
    """Periodic tasks: the reconciler and the per-project retrain policy check (control queue).

    Run exactly one ``concord beat`` per deployment; a duplicate tick is harmless anyway
    (the reconciler resets rows conditionally, the policy locks the project row)."""
    queue = settings.queue_control
    return {
        "reconcile-lost-jobs": {
            "task": RECONCILE_TASK,
            "schedule": settings.reconcile_interval_s,
            "options": {"queue": queue, "expires": settings.reconcile_interval_s},
        },
        "retrain-policy": {
            "task": RETRAIN_TICK_TASK,
            "schedule": settings.retrain_check_interval_s,
            "options": {"queue": queue, "expires": settings.retrain_check_interval_s},
        },
    }


def celery_config(settings: Settings) -> dict[str, Any]:
    """The Celery configuration mapping derived from ``settings``."""
    training, inference = settings.queue_training, settings.queue_inference
    control = settings.queue_control
    routes = {task: {"queue": queue_name(kind, settings)} for task, kind in JOB_TASKS.values()}
    for job_type, task in CHUNK_TASKS.items():  # a chunk goes where its job goes
        routes[task] = {"queue": job_queue(job_type, settings)}
    routes[FINALISE_TASK] = {"queue": queue_name("inference", settings)}
    routes[RECONCILE_TASK] = {"queue": control}
    routes[RETRAIN_TICK_TASK] = {"queue": control}
    return {
        "broker_url": settings.broker_url,
        "broker_transport": broker_transport(settings),
        "broker_transport_options": broker_transport_options(settings),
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
        "task_queues": tuple(Queue(q) for q in (training, inference, control, settings.queue_gpu)),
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
    # Import tasks lazily on worker start so the app module never loads torch.
    app.conf.imports = TASK_MODULES
    app.conf.beat_schedule = beat_schedule(s)
    return app


celery_app = make_celery()


def sender(app: Celery | None = None) -> CelerySender:
    """A sender over the worker's own app (its broker connection pool)."""
    return CelerySender(app or celery_app)


@worker_init.connect
def _init_worker(**_: Any) -> None:
    """In the worker's main process, before its pool starts: claim this worker's
    multiprocessing temp folder, then remove those of killed workers (``worker.tempdirs``)."""
    claim_temp_dir()
    remove_stale_temp_dirs()


@worker_process_init.connect
def _init_worker_process(**_: Any) -> None:
    """Per worker process: torch thread count (DB engines are already per-process); a
    worker whose task modules never loaded torch (the control worker) stays without it."""
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(max(1, get_settings().torch_threads))
