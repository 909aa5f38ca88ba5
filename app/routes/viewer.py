"""Endpoints of the review page (``/ui``): one binary payload per frame, the class legend,
and the project summary.

* ``GET /review-items/{id}/viewer-frame``: points, pseudo-label, confidence, votes and
  human label in one response (``application/x-concord-frame``; layout in
  :mod:`app.viewer_payload`); ``.../viewer-neighbours``: the neighbouring scans moved into
  this frame by the poses, fetched after the frame is drawn.
* ``GET /projects/{id}/classes``: class names and the official colours (RGB) of the map.
* ``GET /projects/{id}/summary``: queue counts, labeled-set growth, model metrics over
  time, the retraining policy's state.

Claims, lease renewals (a repeated claim), releases and decisions stay with the review
queue's own endpoints.
"""

from __future__ import annotations

import datetime as dt
from typing import Annotated, Any

import numpy as np
import numpy.typing as npt
from fastapi import APIRouter, Path, Query, Response
from pydantic import Field
from sqlalchemy import select

from app.class_legend import class_legend
from app.db.tables import FrameRow, LabelSet, LabelSetFrame, Project, utcnow
from app.deps import Annotator, ProjectId, SessionDep, SettingsDep, StoreDep
from app.project_summary import labeled_growth, model_history, policy_state, queue_counts
from app.schemas import MAX_ID, BaseModel
from app.scoping import project_class_map, visible_project, visible_review_item
from app.storage import BlobStore
from app.viewer_payload import move_into, pack, stride_for

router = APIRouter(tags=["review page"])


class ClassOut(BaseModel):
    train_id: int
    raw_id: int
    name: str
    color: list[int] = Field(description="RGB, 0-255 (the YAML's BGR turned around)")
    ignored: bool


class RawClassOut(BaseModel):
    raw_id: int
    name: str
    color: list[int]
    train_id: int | None


class ClassLegend(BaseModel):
    name: str
    classes: list[ClassOut] = Field(description="Training classes in id order: the legend")
    raw: list[RawClassOut] = Field(description="Every raw id of the map: the colour table")


class QueueCounts(BaseModel):
    open: int
    claimed: int = Field(description="Under a live lease")
    decided: int
    superseded: int = Field(0, description="Replaced by a newer pseudo-label, undecided")


class GrowthStep(BaseModel):
    at: dt.datetime
    labeled: int
    decision: str


class LabeledGrowth(BaseModel):
    labeled: int = Field(description="Frames in D^l now")
    initial: int = Field(description="Labeled without a review (uploads, splits)")
    series: list[GrowthStep]


class ModelPoint(BaseModel):
    id: int
    role: str
    window: list[int]
    promoted: bool
    job_id: int | None
    created_at: dt.datetime
    val_miou: float | None
    eval_miou: float | None


class ActiveRetrain(BaseModel):
    id: int
    status: str
    progress: dict[str, Any]


class PolicyState(BaseModel):
    retrain_after_n_accepted: int | None
    reviewed_since_last_retrain: int
    left_until_retrain: int | None
    last_retrain_at: dt.datetime | None
    retrain_cron: str | None
    next_cron_run: dt.datetime | None
    cron_error: str | None
    active_retrain_job: ActiveRetrain | None


class SummaryProject(BaseModel):
    id: int
    name: str
    theta: float


class ProjectSummary(BaseModel):
    project: SummaryProject
    queue: QueueCounts
    labeled: LabeledGrowth
    models: list[ModelPoint]
    policy: PolicyState
    server_time: dt.datetime


FRAME_MEDIA = "application/x-concord-frame"
ItemId = Annotated[int, Path(ge=1, le=MAX_ID, description="Review item id")]


def _scan_xyz(store: BlobStore, blob: str) -> npt.NDArray[np.float32]:
    """(N, 3) float32 x, y, z (m, LiDAR frame) of a stored ``.bin`` scan."""
    return np.ascontiguousarray(store.get_raw(blob, "<f4").reshape(-1, 4)[:, :3])


def _neighbours(
    session: SessionDep, store: BlobStore, frame: FrameRow, k: int, budget: int
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.int8], list[int]]:
    """Scans ``frame.index - k .. + k`` (not itself) moved into ``frame``'s sensor frame by
    the poses, each thinned by one stride so that all fit in ``budget`` points.

    Returns ``(M, 3)`` float32 points in random order, ``(M,)`` int8 frame offsets, the
    offsets present."""
    if k == 0 or budget == 0:
        return np.zeros((0, 3), np.float32), np.zeros(0, np.int8), []
    rows = session.scalars(
        select(FrameRow)
        .where(
            FrameRow.sequence_id == frame.sequence_id,
            FrameRow.index >= frame.index - k,
            FrameRow.index <= frame.index + k,
            FrameRow.index != frame.index,
        )
        .order_by(FrameRow.index)
    ).all()
    if not rows:
        return np.zeros((0, 3), np.float32), np.zeros(0, np.int8), []
    stride = stride_for(sum(r.point_count for r in rows), budget)
    parts = [move_into(_scan_xyz(store, r.scan_blob)[::stride], r.pose, frame.pose) for r in rows]
    offsets = [r.index - frame.index for r in rows]
    which = np.repeat(np.asarray(offsets, np.int8), [len(p) for p in parts])
    # shuffled (seeded by the frame): any prefix is a uniform subsample, so the page can
    # draw fewer of them while the camera moves
    order = np.random.default_rng(frame.id).permutation(len(which))
    return np.concatenate(parts)[order], which[order], offsets


@router.get(
    "/review-items/{item_id}/viewer-frame",
    response_class=Response,
    responses={200: {"content": {FRAME_MEDIA: {}}, "description": "The frame payload"}},
)
def viewer_frame(
    item_id: ItemId,
    session: SessionDep,
    store: StoreDep,
    settings: SettingsDep,
    principal: Annotator,
) -> Response:
    """The frame of a review item for the viewer, in one binary response.

    Arrays: ``xyz`` (N, 3) float32 m; ``label`` (N,) uint32 raw pseudo-label ids (0 = don't
    care); ``confidence`` (N,) float32; ``votes`` (N,) uint8 agreement counts (1..T);
    ``human`` (N,) uint32 raw ids when the frame has a human label. The header carries the
    item, the frame, ``theta``, ``n_teachers``, ``point_count`` and ``lease_s`` (a claim's
    length: the page renews its lease at a third of it).
    """
    item = visible_review_item(session, principal, item_id)
    frame = session.get(FrameRow, item.frame_id)
    lsf = session.get(LabelSetFrame, item.label_set_frame_id)
    project = session.get(Project, item.project_id)
    assert frame is not None and lsf is not None and project is not None  # foreign keys
    ls = session.get(LabelSet, lsf.label_set_id)
    params: dict[str, Any] = dict(ls.params or {}) if ls is not None else {}
    arrays: dict[str, npt.NDArray[Any]] = {
        "xyz": _scan_xyz(store, frame.scan_blob),
        "label": store.get_raw(lsf.label_blob, "<u4"),
    }
    if lsf.confidence_blob:
        arrays["confidence"] = store.get_array(lsf.confidence_blob).astype("<f4")
    if lsf.votes_blob:
        arrays["votes"] = store.get_array(lsf.votes_blob).astype(np.uint8)
    if frame.label_blob:
        arrays["human"] = store.get_raw(frame.label_blob, "<u4")
    header = {
        "item": {
            "id": item.id,
            "project_id": item.project_id,
            "status": item.status,
            "decision": item.decision,
            "priority": item.priority,
            "stats": dict(item.stats or {}),
            "label_set_id": lsf.label_set_id,
        },
        "frame": {
            "id": frame.id,
            "sequence_id": frame.sequence_id,
            "index": frame.index,
            "name": frame.name,
            "split": frame.split,
            "review_status": frame.review_status,
        },
        "point_count": frame.point_count,
        "theta": float(params.get("theta", project.theta)),
        "n_teachers": int(params.get("n_teachers") or (item.stats or {}).get("teachers") or 1),
        "lease_s": settings.review_lease_s,
        "server_time": utcnow().isoformat(),
    }
    return Response(pack(header, arrays), media_type=FRAME_MEDIA)


@router.get(
    "/review-items/{item_id}/viewer-neighbours",
    response_class=Response,
    responses={200: {"content": {FRAME_MEDIA: {}}, "description": "The neighbour payload"}},
)
def viewer_neighbours(
    item_id: ItemId,
    session: SessionDep,
    store: StoreDep,
    principal: Annotator,
    k: Annotated[int, Query(ge=0, le=8, description="Neighbouring scans on each side")] = 2,
    points: Annotated[
        int, Query(ge=0, le=2_000_000, description="At most this many points in all")
    ] = 200_000,
) -> Response:
    """The scans around a review item's frame, moved into its sensor frame by the poses
    (what the temporal teachers saw), thinned to ``points``; a separate request so the
    frame itself shows first.

    Arrays: ``neighbours`` (M, 3) float32 m in random order, ``neighbour_offset`` (M,) int8
    (frame index minus this frame's). Header: ``neighbour_offsets`` present."""
    item = visible_review_item(session, principal, item_id)
    frame = session.get(FrameRow, item.frame_id)
    assert frame is not None
    near, which, offsets = _neighbours(session, store, frame, k, points)
    header = {"item": {"id": item.id}, "neighbour_offsets": offsets}
    return Response(
        pack(header, {"neighbours": near, "neighbour_offset": which}), media_type=FRAME_MEDIA
    )


@router.get("/projects/{project_id}/classes", response_model=ClassLegend)
def project_classes(project_id: ProjectId, session: SessionDep, principal: Annotator) -> Any:
    """The project's classes (legend order = training ids) and the colour of every raw id."""
    p = visible_project(session, principal, project_id)
    return class_legend(project_class_map(p))


@router.get("/projects/{project_id}/summary", response_model=ProjectSummary)
def project_summary(project_id: ProjectId, session: SessionDep, principal: Annotator) -> Any:
    """Queue counts, labeled-set growth, model versions with validation metrics over time,
    and the retraining policy (count left, next cron run, the active retraining job)."""
    p = visible_project(session, principal, project_id)
    now = utcnow()
    return {
        "project": {"id": p.id, "name": p.name, "theta": p.theta},
        "queue": queue_counts(session, p.id, now),
        "labeled": labeled_growth(session, p.id),
        "models": model_history(session, p.id),
        "policy": policy_state(session, p, now),
        "server_time": now.isoformat(),
    }
