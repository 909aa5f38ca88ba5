"""What a job needs to know about its project, and the materialized view it works on."""

from __future__ import annotations

import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sqlalchemy.orm import Session

from app.db.tables import Project
from app.loop.jobs import JobContext, JobFailedError
from app.loop.materialize import ProjectView, materialize
from app.storage import BlobStore
from models.classmap import ClassMap


@dataclass(frozen=True)
class ProjectConf:
    """A project's settings as a job reads them once at its start."""

    id: int
    classmap: ClassMap
    teacher_ranges: list[int]
    student_past: int
    student_future: int
    lam: float
    theta: float
    review: dict[str, Any]


def project_conf(db: Session, project_id: int) -> ProjectConf:
    """The settings of ``project_id``; :class:`JobFailedError` when it is gone."""
    p = db.get(Project, project_id)
    if p is None:
        raise JobFailedError(f"project {project_id} no longer exists")
    cm = ClassMap.from_yaml_text(p.class_map_yaml, name=p.class_map_name, path="project")
    return ProjectConf(
        p.id,
        cm,
        [int(r) for r in p.teacher_ranges],
        p.student_past,
        p.student_future,
        float(p.lambda_),
        float(p.theta),
        dict(p.review_settings or {}),
    )


def job_store(ctx: JobContext) -> BlobStore:
    return BlobStore(ctx.settings.blob_dir)


def work_dir(ctx: JobContext) -> Path:
    """The job's scratch folder (the materialized view), removed when the job ends."""
    return ctx.settings.data_dir / "work" / f"job-{ctx.job.id}"


Body = Callable[[JobContext, ProjectConf, ProjectView], dict[str, Any]]


def with_view(fn: Body) -> Callable[[JobContext], dict[str, Any]]:
    """A job body over the project's settings and its materialized view (of the job's
    ``sequence_id`` alone when the params name one); the view is removed afterwards."""

    def body(ctx: JobContext) -> dict[str, Any]:
        seq = ctx.job.params.get("sequence_id")
        with ctx.session() as db:
            conf = project_conf(db, ctx.job.project_id)
        try:
            with ctx.session() as db:
                view = materialize(
                    db,
                    job_store(ctx),
                    ctx.job.project_id,
                    work_dir(ctx),
                    [int(seq)] if seq else None,
                )
            return fn(ctx, conf, view)
        finally:
            shutil.rmtree(work_dir(ctx), ignore_errors=True)

    body.__name__ = getattr(fn, "__name__", "body")
    body.__doc__ = fn.__doc__
    return body
