"""Jobs: create (row committed, then its id enqueued), status with progress, cancel, list."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path, Query, Response
from sqlalchemy import select

from app.db.tables import FrameRow, Job, ModelVersion, SequenceRow
from app.deps import Admin, Annotator, ProjectId, SessionDep, SettingsDep
from app.enums import FINISHED_JOB, JobStatus, JobType, Split
from app.loop.enqueue import try_enqueue
from app.loop.jobs import cancel_job as cancel_job_row
from app.loop.jobs import create_job_row
from app.loop.retrain import create_retrain_job
from app.problems import conflict, invalid
from app.schemas import MAX_ID, JobCreate, JobOut, JobParams, Page, Progress
from app.scoping import visible_job, visible_project

router = APIRouter(tags=["jobs"])

JobId = Annotated[int, Path(ge=1, le=MAX_ID, description="Job id")]
TRAINING_JOBS = (JobType.TRAIN_TEACHERS, JobType.TRAIN_STUDENT, JobType.RETRAIN)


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
            chunks=prog.get("chunks"),
            chunks_done=prog.get("chunks_done"),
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


def _has_labeled_frames(session: SessionDep, project_id: int) -> bool:
    q = (
        select(FrameRow.id)
        .join(SequenceRow, FrameRow.sequence_id == SequenceRow.id)
        .where(SequenceRow.project_id == project_id, FrameRow.split == Split.LABELED)
        .limit(1)
    )
    return session.scalar(q) is not None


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
    settings: SettingsDep,
) -> JobOut:
    """Create a job row, commit it, then enqueue its id (the broker only carries the id).

    A retrain job takes the project's ``retrain_params`` for every knob it does not set.

    A repeated ``idempotency_key`` returns the existing job (200) instead of a new one.
    """
    visible_project(session, principal, project_id)
    _check_refs(session, project_id, body.params)
    if body.type in TRAINING_JOBS and not _has_labeled_frames(session, project_id):
        raise conflict(f"project {project_id} has no labeled frames to train on")
    params = body.params.model_dump(exclude_none=True)
    if body.type == JobType.RETRAIN:
        job, created = create_retrain_job(session, project_id, params, body.idempotency_key)
    else:
        job, created = create_job_row(session, project_id, body.type, params, body.idempotency_key)
    session.commit()
    if created:
        try_enqueue(job.id, job.type, settings=settings)
    else:
        response.status_code = 200
    return job_out(job)


@router.get("/jobs/{job_id}", response_model=JobOut)
def get_job(job_id: JobId, session: SessionDep, principal: Annotator) -> JobOut:
    """Status, progress (stage, done/total, ETA), attempts, error and result of a job."""
    return job_out(visible_job(session, principal, job_id))


@router.post("/jobs/{job_id}/cancel", response_model=JobOut)
def cancel_job(job_id: JobId, session: SessionDep, principal: Admin) -> JobOut:
    """Cancel a queued or running job (a running one stops at its next progress report).

    Cancelling a cancelled job is a no-op; a finished one is a 409.
    """
    job = visible_job(session, principal, job_id)
    if job.status in FINISHED_JOB:
        raise conflict(f"job {job_id} already {job.status}", job_status=job.status)
    if not cancel_job_row(session, job):  # finished between the read and the update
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
