"""Jobs: create (row committed, then its id enqueued), status with progress, cancel, list."""

from __future__ import annotations

import datetime as dt
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Path, Query, Response
from pydantic import BaseModel, ConfigDict, Field
from sqlalchemy import select, update

from app.db.tables import FrameRow, Job, ModelVersion, SequenceRow, utcnow
from app.deps import MAX_ID, Admin, Annotator, ProjectId, SessionDep, visible_project
from app.problems import conflict, invalid, not_found
from app.schemas import Page, TrainingParams

router = APIRouter(tags=["jobs"])

JobType = Literal[
    "train_teachers", "pseudo_label", "train_student", "evaluate", "export", "retrain"
]
JobStatus = Literal["queued", "running", "succeeded", "failed", "cancelled"]
JobId = Annotated[int, Path(ge=1, le=MAX_ID, description="Job id")]
Id = Annotated[int, Field(ge=1, le=MAX_ID)]


class JobParams(TrainingParams):
    """Optional knobs; each job type reads the ones it understands."""

    sequence_id: Id | None = Field(None, description="pseudo_label/export: one sequence only")
    model_version_id: Id | None = Field(None, description="evaluate: this model version")
    min_confidence: float | None = Field(None, ge=0.0, le=1.0, description="export filter")


class JobCreate(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    type: JobType
    params: JobParams = Field(default_factory=JobParams)
    idempotency_key: str | None = Field(None, min_length=1, max_length=200, pattern=r"^[!-~]+$")


class Progress(BaseModel):
    stage: str = "queued"
    done: int = 0
    total: int = 0
    eta_s: float | None = None


class JobOut(BaseModel):
    id: int
    project_id: int
    type: str
    params: dict[str, Any]
    status: str
    progress: Progress
    attempts: int
    error: str | None
    result: dict[str, Any]
    created_at: dt.datetime
    started_at: dt.datetime | None
    finished_at: dt.datetime | None
    heartbeat_at: dt.datetime | None


def job_out(job: Job) -> JobOut:
    prog = job.progress or {}
    return JobOut(
        id=job.id,
        project_id=job.project_id,
        type=job.type,
        params=job.params or {},
        status=job.status,
        progress=Progress(
            stage=str(prog.get("stage", "queued")),
            done=int(prog.get("done", 0)),
            total=int(prog.get("total", 0)),
            eta_s=prog.get("eta_s"),
        ),
        attempts=job.attempts,
        error=job.error,
        result=job.result or {},
        created_at=job.created_at,
        started_at=job.started_at,
        finished_at=job.finished_at,
        heartbeat_at=job.heartbeat_at,
    )


def _check_refs(session: SessionDep, project_id: int, params: JobParams) -> None:
    if params.sequence_id is not None:
        seq = session.get(SequenceRow, params.sequence_id)
        if seq is None or seq.project_id != project_id:
            raise invalid(f"params.sequence_id: sequence {params.sequence_id} not in project")
    if params.model_version_id is not None:
        mv = session.get(ModelVersion, params.model_version_id)
        if mv is None or mv.project_id != project_id:
            raise invalid(
                f"params.model_version_id: model {params.model_version_id} not in project"
            )


def _labeled_frames(session: SessionDep, project_id: int) -> int:
    q = (
        select(FrameRow.id)
        .join(SequenceRow, FrameRow.sequence_id == SequenceRow.id)
        .where(SequenceRow.project_id == project_id, FrameRow.split == "labeled")
        .limit(1)
    )
    return len(session.scalars(q).all())


@router.post(
    "/projects/{project_id}/jobs",
    status_code=201,
    response_model=JobOut,
    responses={200: {"model": JobOut, "description": "A repeated idempotency_key: that job"}},
)
def create_job(
    project_id: ProjectId,
    body: JobCreate,
    session: SessionDep,
    principal: Admin,
    response: Response,
) -> JobOut:
    """Create a job row, commit it, then enqueue its id (the broker only carries the id).

    A retrain job takes the project's ``retrain_params`` for every knob it does not set.

    A repeated ``idempotency_key`` returns the existing job (200) instead of a new one.
    """
    from worker.celery_app import create_job_row, try_enqueue

    visible_project(session, principal, project_id)
    _check_refs(session, project_id, body.params)
    if body.type in ("train_teachers", "train_student", "retrain") and not _labeled_frames(
        session, project_id
    ):
        raise conflict(f"project {project_id} has no labeled frames to train on")
    params = body.params.model_dump(exclude_none=True)
    job, created = create_job_row(session, project_id, body.type, params, body.idempotency_key)
    session.commit()
    if created:
        try_enqueue(job.id, job.type)
    else:
        response.status_code = 200
    return job_out(job)


def _visible_job(session: SessionDep, principal: Annotator, job_id: int) -> Job:
    job = session.get(Job, job_id)
    if job is None or not principal.can_see(job.project_id):
        raise not_found("job", job_id)
    return job


@router.get("/jobs/{job_id}", response_model=JobOut)
def get_job(job_id: JobId, session: SessionDep, principal: Annotator) -> JobOut:
    """Status, progress (stage, done/total, ETA), attempts, error and result of a job."""
    return job_out(_visible_job(session, principal, job_id))


@router.post("/jobs/{job_id}/cancel", response_model=JobOut)
def cancel_job(job_id: JobId, session: SessionDep, principal: Admin) -> JobOut:
    """Cancel a queued or running job (a running one stops at its next progress report).

    Cancelling a cancelled job is a no-op; a finished one is a 409.
    """
    job = _visible_job(session, principal, job_id)
    if job.status in ("succeeded", "failed"):
        raise conflict(f"job {job_id} already {job.status}", job_status=job.status)
    session.execute(
        update(Job)
        .where(Job.id == job_id, Job.status.in_(("queued", "running")))
        .values(status="cancelled", finished_at=utcnow())
    )
    session.commit()
    session.refresh(job)
    if job.status != "cancelled":  # finished between the read and the update
        raise conflict(f"job {job_id} already {job.status}", job_status=job.status)
    return job_out(job)


@router.get("/projects/{project_id}/jobs", response_model=Page[JobOut])
def list_jobs(
    project_id: ProjectId,
    session: SessionDep,
    principal: Annotator,
    status: JobStatus | None = None,
    type: JobType | None = None,
    cursor: Annotated[int | None, Query(ge=1, le=MAX_ID)] = None,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
) -> Page[JobOut]:
    """Jobs of a project, newest first; filter by status and type; ``cursor`` = last id seen."""
    visible_project(session, principal, project_id)
    q = select(Job).where(Job.project_id == project_id)
    if status is not None:
        q = q.where(Job.status == status)
    if type is not None:
        q = q.where(Job.type == type)
    if cursor is not None:
        q = q.where(Job.id < cursor)
    rows = session.scalars(q.order_by(Job.id.desc()).limit(limit + 1)).all()
    items = [job_out(j) for j in rows[:limit]]
    nxt = rows[limit - 1].id if len(rows) > limit else None
    return Page[JobOut](items=items, next_cursor=nxt)
