"""Per-task Prometheus metrics of the worker, read from the job rows at scrape time.

Workers are separate processes (often separate hosts or containers), so metrics they
kept in memory would need a push gateway or a shared ``PROMETHEUS_MULTIPROC_DIR``; the job
table already records every run (``attempts``, ``status``, ``created_at``,
``started_at``, ``finished_at``) and every process reads the same database. The API
therefore exports them from the rows, consistent whichever replica is scraped (do not
sum them over replicas):

* ``concord_task_runs_total{task}``: attempts started (claims), retries included;
* ``concord_task_retries_total{task}``: attempts beyond the first (after a transient
  error, or re-run by the reconciler after a lost worker);
* ``concord_task_failures_total{task}``: jobs that ended ``failed``;
* ``concord_task_jobs{task,status}``: jobs per status now (queued, running, ...);
* ``concord_task_runtime_seconds{task}``: histogram, first start to finish of finished
  (succeeded or failed) jobs;
* ``concord_task_queue_seconds{task}``: histogram, creation to first start of started jobs.

``task`` is the Celery task name (``concord.pseudo_label``, ...). Deleting a project
deletes its jobs, and with them their share of the counters.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from typing import Any

import numpy as np
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, HistogramMetricFamily
from prometheus_client.registry import Collector
from sqlalchemy import case, func, select

from app.db.session import session_scope
from app.db.tables import Job
from app.enums import FINISHED_JOB, JobStatus, JobType
from app.loop.enqueue import JOB_TASKS

log = logging.getLogger("concord.api")

RUNTIME_BUCKETS_S = (1.0, 5.0, 15.0, 60.0, 300.0, 900.0, 3600.0, 4 * 3600.0, 24 * 3600.0)
QUEUE_BUCKETS_S = (0.1, 0.5, 1.0, 5.0, 15.0, 60.0, 300.0, 900.0, 3600.0)


def task_name(job_type: str) -> str:
    """The Celery task name of a job type (the type itself when it is unknown)."""
    try:
        return JOB_TASKS[JobType(job_type)][0]
    except ValueError:
        return job_type


def _histogram(
    name: str, doc: str, values: dict[str, list[float]], buckets: tuple[float, ...]
) -> HistogramMetricFamily:
    fam = HistogramMetricFamily(name, doc, labels=["task"])
    edges = np.asarray(buckets, dtype=np.float64)
    for task in sorted(values):
        v = np.asarray(values[task], dtype=np.float64)
        counts = [int((v <= e).sum()) for e in edges]
        pairs = [(f"{e:g}", float(c)) for e, c in zip(edges, counts, strict=True)]
        fam.add_metric([task], [*pairs, ("+Inf", float(len(v)))], float(v.sum()))
    return fam


class TaskMetrics(Collector):
    """A collector over the jobs table of ``database_url``."""

    def __init__(self, database_url: str) -> None:
        self.database_url = database_url

    def collect(self) -> Iterator[Any]:
        try:
            families = self._families()
        except Exception as exc:  # a scrape must never fail: HTTP metrics still count
            log.warning("task metrics unavailable: %s", exc)
            return
        yield from families

    def _families(self) -> list[Any]:
        runs = CounterMetricFamily(
            "concord_task_runs",
            "Task attempts started (claims), retries included.",
            labels=["task"],
        )
        retries = CounterMetricFamily(
            "concord_task_retries", "Task attempts beyond the first.", labels=["task"]
        )
        failures = CounterMetricFamily(
            "concord_task_failures", "Jobs that ended failed.", labels=["task"]
        )
        jobs = GaugeMetricFamily(
            "concord_task_jobs", "Jobs per task and status now.", labels=["task", "status"]
        )
        with session_scope(self.database_url) as db:
            per_type = db.execute(
                select(
                    Job.type,
                    func.coalesce(func.sum(Job.attempts), 0),
                    func.coalesce(func.sum(case((Job.attempts > 1, Job.attempts - 1), else_=0)), 0),
                    func.count(Job.id).filter(Job.status == JobStatus.FAILED),
                ).group_by(Job.type)
            ).all()
            per_status = db.execute(
                select(Job.type, Job.status, func.count(Job.id)).group_by(Job.type, Job.status)
            ).all()
            times = db.execute(
                select(Job.type, Job.status, Job.created_at, Job.started_at, Job.finished_at).where(
                    Job.started_at.is_not(None)
                )
            ).all()
        for job_type, n_runs, n_retries, n_failed in per_type:
            task = task_name(job_type)
            runs.add_metric([task], float(n_runs))
            retries.add_metric([task], float(n_retries))
            failures.add_metric([task], float(n_failed))
        for job_type, status, n in per_status:
            jobs.add_metric([task_name(job_type), str(status)], float(n))
        runtime: dict[str, list[float]] = {}
        queued: dict[str, list[float]] = {}
        for job_type, status, created, started, finished in times:
            if started is None:  # excluded by the query; keeps the types exact
                continue
            task = task_name(job_type)
            queued.setdefault(task, []).append(max(0.0, (started - created).total_seconds()))
            if status in FINISHED_JOB and finished is not None:
                runtime.setdefault(task, []).append(max(0.0, (finished - started).total_seconds()))
        return [
            runs,
            retries,
            failures,
            jobs,
            _histogram(
                "concord_task_runtime_seconds",
                "First start to finish of finished jobs (s).",
                runtime,
                RUNTIME_BUCKETS_S,
            ),
            _histogram(
                "concord_task_queue_seconds",
                "Creation to first start of started jobs (s).",
                queued,
                QUEUE_BUCKETS_S,
            ),
        ]
