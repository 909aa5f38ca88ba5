"""Sending a job to its queue, by task name: the one seam between the loop and the broker.

The broker only carries a job id; the row in the database is the truth, so a lost or
duplicated message is harmless (the reconciler re-sends lost ones, a claim drops
duplicates). The API and the worker both send through a :class:`Sender`: the default one,
:func:`sender_for`, is a producer-only Celery app on the configured broker, so nothing in
``app/`` needs the worker's task modules (or torch) to enqueue.
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path
from typing import Any, Protocol

from app.enums import JobType
from app.settings import Settings, get_settings

log = logging.getLogger("concord.enqueue")

# Job type -> (task name, queue kind). Training-like work never blocks labeling.
JOB_TASKS: dict[JobType, tuple[str, str]] = {
    JobType.TRAIN_TEACHERS: ("concord.train_teachers", "training"),
    JobType.TRAIN_STUDENT: ("concord.train_student", "training"),
    JobType.RETRAIN: ("concord.retrain", "training"),
    JobType.PSEUDO_LABEL: ("concord.pseudo_label", "inference"),
    JobType.EXPORT: ("concord.export", "inference"),
    # forward passes over frames, fanned out like pseudo-labeling: every inference worker
    JobType.EVALUATE: ("concord.evaluate", "inference"),
}
# Fanned-out job types (app.loop.chunks): the task of one chunk (argument: the chunk id),
# on the job's queue, and the finaliser the reconciler re-sends (argument: the job id).
CHUNK_TASKS: dict[JobType, str] = {
    JobType.PSEUDO_LABEL: "concord.pseudo_label_chunk",
    JobType.EVALUATE: "concord.evaluate_chunk",
    JobType.EXPORT: "concord.export_chunk",
}
FINALISE_TASK = "concord.finalise_job"
# Beat's periodic tasks, on the control queue.
RECONCILE_TASK = "concord.reconcile"
RETRAIN_TICK_TASK = "concord.retrain_tick"


class Sender(Protocol):
    """Sends ``job_id`` as the only argument of task ``task`` to ``queue``."""

    def send(self, task: str, job_id: int, queue: str, countdown: float | None = None) -> None:
        """Raises on a broker error (the caller decides whether that is fatal)."""


def queue_name(kind: str, settings: Settings) -> str:
    """Concrete queue for a queue kind (``training``/``inference``), from settings: the gpu
    queue when ``CONCORD_GPU_WORK`` sends that kind there."""
    if settings.gpu_work in (kind, "all"):
        return settings.queue_gpu
    return settings.queue_training if kind == "training" else settings.queue_inference


def job_queue(job_type: str, settings: Settings) -> str:
    """The queue of jobs of ``job_type``."""
    return queue_name(JOB_TASKS[JobType(job_type)][1], settings)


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


def broker_transport(settings: Settings) -> str | None:
    """Kombu transport of the configured broker: for the embedded filesystem broker, the
    one whose messages appear whole (:mod:`app.loop.file_broker`); else the URL's own."""
    if settings.is_filesystem_broker:
        return "app.loop.file_broker:Transport"
    return None


def broker_transport_options(settings: Settings) -> dict[str, Any]:
    """Kombu transport options of the configured broker (producer and consumer alike)."""
    if settings.is_filesystem_broker:
        folders = broker_folders(settings)
        return {
            "data_folder_in": str(folders["data"]),
            "data_folder_out": str(folders["data"]),
            "processed_folder": str(folders["processed"]),
            # kombu defaults this to ./control, i.e. the caller's working directory
            "control_folder": str(folders["control"]),
            "store_processed": False,
        }
    return {"visibility_timeout": visibility_timeout_s(settings)}


class CelerySender:
    """A :class:`Sender` over a Celery app (the worker's own, or a producer-only one)."""

    def __init__(self, app: Any) -> None:
        self.app = app

    def send(self, task: str, job_id: int, queue: str, countdown: float | None = None) -> None:
        self.app.send_task(task, args=[job_id], queue=queue, countdown=countdown)


_SENDERS: dict[tuple[str, str], CelerySender] = {}
_SENDERS_LOCK = threading.Lock()


def sender_for(settings: Settings) -> CelerySender:
    """A producer-only sender on ``settings``' broker, one per broker and process."""
    from celery import Celery

    key = (settings.broker_url, str(settings.broker_dir))
    with _SENDERS_LOCK:
        hit = _SENDERS.get(key)
        if hit is None:
            app = Celery("concord-producer")
            app.conf.update(
                broker_url=settings.broker_url,
                broker_transport=broker_transport(settings),
                broker_transport_options=broker_transport_options(settings),
                broker_connection_retry_on_startup=True,
                task_serializer="json",
                accept_content=["json"],
            )
            hit = _SENDERS[key] = CelerySender(app)
        return hit


def enqueue_job(
    job_id: int, job_type: str, sender: Sender | None = None, settings: Settings | None = None
) -> None:
    """Send ``job_id`` to its queue. Callers commit the job row *before* calling this.

    If sending fails the committed row stays ``queued`` and the reconciler sends it later.
    """
    s = settings or get_settings()
    task, _kind = JOB_TASKS[JobType(job_type)]
    (sender or sender_for(s)).send(task, job_id, job_queue(job_type, s))


def try_enqueue(
    job_id: int, job_type: str, sender: Sender | None = None, settings: Settings | None = None
) -> bool:
    """:func:`enqueue_job`, logging instead of raising: a committed row is never lost, the
    reconciler sends it once the broker is back."""
    try:
        enqueue_job(job_id, job_type, sender, settings)
        return True
    except Exception as exc:
        log.warning("enqueue of job %s failed (reconciler will retry): %s", job_id, exc)
        return False


def try_send_chunk(
    chunk_id: int, job_type: str, sender: Sender | None = None, settings: Settings | None = None
) -> bool:
    """Send chunk ``chunk_id`` of a ``job_type`` job to the job's queue; logs instead of
    raising (the committed chunk row stays ``queued`` and the reconciler re-sends it)."""
    s = settings or get_settings()
    try:
        task = CHUNK_TASKS[JobType(job_type)]
        (sender or sender_for(s)).send(task, chunk_id, job_queue(job_type, s))
        return True
    except Exception as exc:
        log.warning("send of chunk %s failed (reconciler will retry): %s", chunk_id, exc)
        return False
