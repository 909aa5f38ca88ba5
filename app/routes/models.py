"""Model versions (admin): list with metrics, get one, download its checkpoint."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query
from fastapi.responses import StreamingResponse
from sqlalchemy import select

from app.db.tables import ModelVersion
from app.deps import Admin, ModelId, ProjectId, SessionDep, StoreDep
from app.enums import ModelRole
from app.problems import not_found
from app.responses import OCTET, blob_response
from app.schemas import ModelVersionOut
from app.scoping import visible_model, visible_project

router = APIRouter(tags=["models"])


def model_out(m: ModelVersion) -> ModelVersionOut:
    return ModelVersionOut(
        id=m.id,
        project_id=m.project_id,
        role=m.role,
        window_past=m.window_past,
        window_future=m.window_future,
        config=dict(m.config),
        metrics=dict(m.metrics),
        promoted=m.promoted,
        has_checkpoint=m.checkpoint_blob is not None,
        job_id=m.job_id,
        created_at=m.created_at,
    )


@router.get("/projects/{project_id}/models", response_model=list[ModelVersionOut])
def list_models(
    project_id: ProjectId,
    session: SessionDep,
    principal: Admin,
    role: Annotated[ModelRole | None, Query()] = None,
    promoted: Annotated[bool | None, Query()] = None,
) -> list[ModelVersionOut]:
    visible_project(session, principal, project_id)
    q = select(ModelVersion).where(ModelVersion.project_id == project_id)
    if role is not None:
        q = q.where(ModelVersion.role == role)
    if promoted is not None:
        q = q.where(ModelVersion.promoted == promoted)
    return [model_out(m) for m in session.scalars(q.order_by(ModelVersion.id))]


@router.get("/models/{model_id}", response_model=ModelVersionOut)
def get_model(model_id: ModelId, session: SessionDep, principal: Admin) -> ModelVersionOut:
    return model_out(visible_model(session, principal, model_id))


@router.get(
    "/models/{model_id}/checkpoint",
    response_class=StreamingResponse,
    responses={200: {"content": {OCTET: {}}, "description": "The checkpoint file (torch)"}},
)
def download_checkpoint(
    model_id: ModelId, session: SessionDep, store: StoreDep, principal: Admin
) -> StreamingResponse:
    m = visible_model(session, principal, model_id)
    if m.checkpoint_blob is None:
        raise not_found("checkpoint of model version", model_id)
    return blob_response(store, m.checkpoint_blob, f"model-{m.id}-{m.role}.pt")
