"""Pseudo-label downloads: one frame's ``.label`` / confidence / votes, or a streamed zip
of a sequence or project in the SemanticKITTI layout (:mod:`app.loop.export`, the same
archive the ``export`` job writes)."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Depends, Query, Response
from fastapi.responses import StreamingResponse
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.db.labelsets import is_complete, latest_pseudo
from app.db.tables import FrameRow, LabelSet, LabelSetFrame, SequenceRow
from app.deps import Annotator, FrameIndex, ProjectId, SequenceId, SessionDep, StoreDep
from app.loop.export import filtered_labels, plan_export, project_sequences, stream_zip
from app.problems import not_found
from app.responses import NPY, OCTET, ZIP, attachment, blob_response
from app.schemas import MAX_ID, LabelSetOut
from app.scoping import get_frame, visible_project, visible_sequence
from app.storage import BlobStore

router = APIRouter(tags=["pseudo-labels"])

ModelFilter = Annotated[
    int | None, Query(ge=1, le=MAX_ID, description="Only labels from this model version")
]
SetFilter = Annotated[int | None, Query(ge=1, le=MAX_ID, description="Only this label set")]
MinConf = Annotated[
    float, Query(ge=0.0, le=1.0, description="Points with a lower confidence get raw id 0")
]


@router.get("/projects/{project_id}/label-sets", response_model=list[LabelSetOut])
def list_label_sets(
    project_id: ProjectId, session: SessionDep, principal: Annotator
) -> list[LabelSetOut]:
    visible_project(session, principal, project_id)
    rows = session.execute(
        select(LabelSet, func.count(LabelSetFrame.id), is_complete())
        .outerjoin(LabelSetFrame, LabelSetFrame.label_set_id == LabelSet.id)
        .where(LabelSet.project_id == project_id)
        .group_by(LabelSet.id)
        .order_by(LabelSet.id)
    ).tuples()
    return [
        LabelSetOut(
            id=ls.id,
            project_id=ls.project_id,
            kind=ls.kind,
            model_version_id=ls.model_version_id,
            job_id=ls.job_id,
            frame_count=int(n),
            complete=bool(whole),
            created_at=ls.created_at,
        )
        for ls, n, whole in rows
    ]


def pseudo_frame(
    sequence_id: SequenceId,
    index: FrameIndex,
    session: SessionDep,
    principal: Annotator,
    model_version_id: ModelFilter = None,
    label_set_id: SetFilter = None,
) -> tuple[FrameRow, LabelSetFrame]:
    """Dependency: the frame and its newest matching pseudo label; 404 when there is none."""
    visible_sequence(session, principal, sequence_id)
    f = get_frame(session, sequence_id, index)
    found = latest_pseudo(session, [f.id], model_version_id, label_set_id).get(f.id)
    if found is None:
        raise not_found(f"pseudo label of frame {index} of sequence", sequence_id)
    return f, found[0]


PseudoFrame = Annotated[tuple[FrameRow, LabelSetFrame], Depends(pseudo_frame)]


@router.get(
    "/sequences/{sequence_id}/frames/{index}/pseudo-label",
    response_class=Response,
    responses={200: {"content": {OCTET: {}}, "description": ".label: N uint32 raw ids"}},
)
def download_pseudo_label(
    found: PseudoFrame, store: StoreDep, min_confidence: MinConf = 0.0
) -> Response:
    f, lsf = found
    if min_confidence <= 0.0:
        return blob_response(store, lsf.label_blob, f"{f.name}.label")
    data = filtered_labels(store, lsf.label_blob, lsf.confidence_blob, min_confidence)
    return Response(
        data, media_type=OCTET, headers={"Content-Disposition": attachment(f"{f.name}.label")}
    )


def _npy_blob(store: BlobStore, f: FrameRow, blob: str | None, what: str) -> StreamingResponse:
    if blob is None:
        raise not_found(f"{what} of frame {f.index} of sequence", f.sequence_id)
    return blob_response(store, blob, f"{f.name}.npy", NPY)


@router.get(
    "/sequences/{sequence_id}/frames/{index}/confidence",
    response_class=Response,
    responses={200: {"content": {NPY: {}}, "description": ".npy: (N,) float32 in [0, 1]"}},
)
def download_confidence(found: PseudoFrame, store: StoreDep) -> Response:
    return _npy_blob(store, found[0], found[1].confidence_blob, "confidence")


@router.get(
    "/sequences/{sequence_id}/frames/{index}/votes",
    response_class=Response,
    responses={
        200: {
            "content": {NPY: {}},
            "description": ".npy: (N,) uint8 number of teachers voting the chosen label",
        }
    },
)
def download_votes(found: PseudoFrame, store: StoreDep) -> Response:
    return _npy_blob(store, found[0], found[1].votes_blob, "votes")


# ---------------------------------------------------------------------------- zip export
def zip_response(
    session: Session,
    store: BlobStore,
    seqs: list[SequenceRow],
    project_id: int,
    model_version_id: int | None,
    label_set_id: int | None,
    min_conf: float,
    include_labeled: bool,
    filename: str,
) -> StreamingResponse:
    plan = plan_export(
        session, seqs, project_id, model_version_id, label_set_id, min_conf, include_labeled
    )
    session.commit()  # everything is planned: release the database before streaming
    return StreamingResponse(
        stream_zip(store, plan),
        media_type=ZIP,
        headers={"Content-Disposition": attachment(filename)},
    )


IncludeLabeled = Annotated[
    bool, Query(description="Frames without a pseudo label get their human label (else zeros)")
]
_ZIP_DOC: dict[int | str, dict[str, Any]] = {
    200: {"content": {ZIP: {}}, "description": "SemanticKITTI predictions layout, streamed"}
}


@router.get(
    "/sequences/{sequence_id}/pseudo-labels.zip",
    response_class=StreamingResponse,
    responses=_ZIP_DOC,
)
def download_sequence_zip(
    sequence_id: SequenceId,
    session: SessionDep,
    store: StoreDep,
    principal: Annotator,
    model_version_id: ModelFilter = None,
    label_set_id: SetFilter = None,
    min_confidence: MinConf = 0.0,
    include_labeled: IncludeLabeled = True,
) -> StreamingResponse:
    s = visible_sequence(session, principal, sequence_id)
    return zip_response(
        session,
        store,
        [s],
        s.project_id,
        model_version_id,
        label_set_id,
        min_confidence,
        include_labeled,
        f"sequence-{s.id}-pseudo-labels.zip",
    )


@router.get(
    "/projects/{project_id}/pseudo-labels.zip", response_class=StreamingResponse, responses=_ZIP_DOC
)
def download_project_zip(
    project_id: ProjectId,
    session: SessionDep,
    store: StoreDep,
    principal: Annotator,
    model_version_id: ModelFilter = None,
    label_set_id: SetFilter = None,
    min_confidence: MinConf = 0.0,
    include_labeled: IncludeLabeled = True,
) -> StreamingResponse:
    visible_project(session, principal, project_id)
    seqs = project_sequences(session, project_id)
    return zip_response(
        session,
        store,
        seqs,
        project_id,
        model_version_id,
        label_set_id,
        min_confidence,
        include_labeled,
        f"project-{project_id}-pseudo-labels.zip",
    )
