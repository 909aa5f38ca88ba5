"""The review queue over HTTP: most doubtful pseudo-labeled frames first, claimed with a
lease; decisions and their effect on the frame are :mod:`app.loop.review`'s.

Order: ``priority`` descending (see :mod:`app.loop.review` and ``docs/SERVICE.md``),
then item id ascending; the cursor is the last item's ``priority:id``. Items are listed
while undecided and not under another reviewer's live lease. After a decision the
retraining policy (:mod:`app.loop.retrain`) is checked, so the count trigger fires at once.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from typing import Annotated, Any

from fastapi import APIRouter, File, Path, Query, Request, UploadFile
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import StreamingResponse
from sqlalchemy import and_, or_, select, union_all

from app.db.session import session_scope
from app.db.tables import FrameRow, LabelSetFrame, ReviewItem, utcnow
from app.deps import Annotator, ProjectId, SessionDep, StoreDep, authenticated
from app.enums import Decision, ReviewItemStatus
from app.loop import review
from app.loop.retrain import maybe_schedule_retrain
from app.problems import invalid, not_found
from app.responses import NPY, blob_response
from app.schemas import MAX_ID, ReviewItemOut, ReviewLinks, ReviewPage
from app.scoping import visible_project, visible_review_item

log = logging.getLogger("concord.api")
router = APIRouter(tags=["review"])

ItemId = Annotated[int, Path(ge=1, le=MAX_ID, description="Review item id")]


def _out(row: Mapping[str, Any]) -> ReviewItemOut:
    """The response of one item from its columns and :data:`review.ITEM_VIEW_COLUMNS`."""
    base = f"/api/v1/review-items/{row['id']}"
    return ReviewItemOut(
        id=row["id"],
        project_id=row["project_id"],
        frame_id=row["frame_id"],
        sequence_id=row["sequence_id"],
        frame_index=row["frame_index"],
        frame_name=row["frame_name"],
        label_set_id=row["label_set_id"],
        priority=row["priority"],
        stats=dict(row["stats"] or {}),
        status=row["status"],
        claimed_by=row["claimed_by"],
        lease_expires_at=row["lease_expires_at"],
        decision=row["decision"],
        decided_by=row["decided_by"],
        decided_at=row["decided_at"],
        links=ReviewLinks(
            scan=f"{base}/scan",
            pseudo_labels=f"{base}/pseudo-labels",
            confidence=f"{base}/confidence",
            votes=f"{base}/votes",
        ),
    )


# A float as repr() writes it, then the item id (a PostgreSQL INTEGER: at most 10 digits).
CURSOR_PATTERN = r"^-?([0-9]+(\.[0-9]*)?|\.[0-9]+)([eE][-+]?[0-9]+)?:[0-9]{1,10}$"


def _parse_cursor(cursor: str) -> tuple[float, int]:
    try:
        p, i = cursor.split(":", 1)
        # No id passes MAX_ID; comparing with a larger one would be a database error.
        return float(p), min(int(i), MAX_ID)
    except ValueError:
        raise invalid(
            "cursor: expected the next_cursor of a previous page", field="cursor"
        ) from None


@router.get("/projects/{project_id}/review-queue", response_model=ReviewPage)
def review_queue(
    project_id: ProjectId,
    session: SessionDep,
    principal: Annotator,
    cursor: Annotated[
        str | None,
        Query(
            max_length=64,
            pattern=CURSOR_PATTERN,
            description="The next_cursor of the previous page ('priority:id')",
        ),
    ] = None,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
) -> ReviewPage:
    """Undecided pseudo-labeled frames, highest priority first (cursor pagination).

    ``priority = (w_conf (1 - mean confidence) + w_dis disagreement + w_rare rare-class share
    + w_cov (1 - coverage at theta)) / sum(w)``; all weights 1 unless the project's
    ``review_settings`` override them. Items under another reviewer's live lease are hidden.
    """
    visible_project(session, principal, project_id)
    now = utcnow()
    after = []
    if cursor:
        p, i = _parse_cursor(cursor)
        # `priority <= p` repeats what the OR implies so the index range can start at p
        after = [
            ReviewItem.priority <= p,
            or_(ReviewItem.priority < p, and_(ReviewItem.priority == p, ReviewItem.id > i)),
        ]
    # Open items and claimed ones this key may see, each walked in the order of
    # ix_review_items_queue (project, status, priority) and cut at the page size before
    # the two are merged and joined: one status IN (...) would make the database sort
    # every live item of the project (and join them all) to return one page.
    live = (
        (ReviewItem.status == ReviewItemStatus.OPEN,),
        (
            ReviewItem.status == ReviewItemStatus.CLAIMED,
            or_(ReviewItem.lease_expires_at < now, ReviewItem.claimed_by == principal.key_id),
        ),
    )
    order = (ReviewItem.priority.desc(), ReviewItem.id.asc())
    branches = [
        select(ReviewItem.id)
        .where(ReviewItem.project_id == project_id, *cond, *after)
        .order_by(*order)
        .limit(limit + 1)
        .subquery()
        for cond in live
    ]
    page_ids = union_all(*(select(b.c.id) for b in branches))
    q = (
        select(*ReviewItem.__table__.c, *review.ITEM_VIEW_COLUMNS)
        .join(FrameRow, ReviewItem.frame_id == FrameRow.id)
        .join(LabelSetFrame, ReviewItem.label_set_frame_id == LabelSetFrame.id)
        .where(ReviewItem.id.in_(page_ids))
        .order_by(*order)
        .limit(limit + 1)
    )
    rows = [dict(r) for r in session.execute(q).mappings()]
    items = [_out(r) for r in rows[:limit]]
    nxt = None
    if len(rows) > limit:
        last = rows[limit - 1]
        nxt = f"{last['priority']!r}:{last['id']}"
    return ReviewPage(items=items, next_cursor=nxt)


def _full(session: SessionDep, item: ReviewItem) -> ReviewItemOut:
    # one query for the item and its frame's columns: every decision's response
    session.flush()
    row = review.item_view(session, item.id)
    if row is None:
        raise not_found("frame of review item", item.id)
    return _out(row)


@router.get("/review-items/{item_id}", response_model=ReviewItemOut)
def get_item(item_id: ItemId, session: SessionDep, principal: Annotator) -> ReviewItemOut:
    return _full(session, visible_review_item(session, principal, item_id))


@router.post("/review-items/{item_id}/claim", response_model=ReviewItemOut)
async def claim(item_id: ItemId, request: Request) -> ReviewItemOut:
    """Take a lease of ``CONCORD_REVIEW_LEASE_S`` seconds (re-claiming extends it).

    409 while another reviewer's lease is live, or when the item is already decided.
    Needs an annotator (or admin) key, as every review action.
    """
    # The hot path of many reviewers: one hop to the thread pool for the key check, the
    # claim and the commit, where the session, key and endpoint dependencies of a plain
    # function (and its response check) would take four.
    return await run_in_threadpool(_claim, request, item_id)


def _claim(request: Request, item_id: int) -> ReviewItemOut:
    settings = request.app.state.settings
    # committed before the response is sent, as SessionDep does
    with session_scope(settings.database_url) as session:
        principal = authenticated(request, session, "annotator")
        lease = settings.review_lease_s
        row = review.claim_view(session, item_id, principal.key_id, lease, principal.project_id)
        if row is not None:
            return _out(row)
        # not claimable by this key: the full check names why (404 or 409)
        item = visible_review_item(session, principal, item_id, lock=True)
        review.claim(session, item, principal.key_id, lease)
        return _full(session, item)


@router.post("/review-items/{item_id}/release", response_model=ReviewItemOut)
def release(item_id: ItemId, session: SessionDep, principal: Annotator) -> ReviewItemOut:
    """Give the lease back (only its holder or an admin); releasing an open item is a no-op."""
    item = visible_review_item(session, principal, item_id, lock=True)
    review.release(session, item, principal.key_id, principal.is_admin)
    return _full(session, item)


def _decide(
    request: Request,
    session: SessionDep,
    store: StoreDep,
    principal: Annotator,
    item_id: int,
    decision: Decision,
    label: bytes | None = None,
    label_name: str = "label",
) -> ReviewItemOut:
    item = visible_review_item(session, principal, item_id, lock=True)
    review.decide(session, store, item, decision, principal.key_id, label, label_name)
    session.commit()
    _check_policy(request, item.project_id)
    return _full(session, item)


def _check_policy(request: Request, project_id: int) -> None:
    """Count trigger: start a retraining now if enough frames were accepted/corrected."""
    try:
        maybe_schedule_retrain(project_id, request.app.state.settings)
    except Exception as exc:  # the beat tick checks again; a decision never fails on this
        log.warning("retrain policy check failed: %s", exc)


@router.post("/review-items/{item_id}/accept", response_model=ReviewItemOut)
def accept(
    item_id: ItemId, request: Request, session: SessionDep, store: StoreDep, principal: Annotator
) -> ReviewItemOut:
    """The pseudo-label becomes the frame's human-verified label (the frame joins D^l)."""
    return _decide(request, session, store, principal, item_id, Decision.ACCEPT)


@router.post("/review-items/{item_id}/reject", response_model=ReviewItemOut)
def reject(
    item_id: ItemId, request: Request, session: SessionDep, store: StoreDep, principal: Annotator
) -> ReviewItemOut:
    """Exclude the frame from D^p; it stays in D^u."""
    return _decide(request, session, store, principal, item_id, Decision.REJECT)


@router.post("/review-items/{item_id}/correct", response_model=ReviewItemOut)
async def correct(
    item_id: ItemId,
    request: Request,
    session: SessionDep,
    store: StoreDep,
    principal: Annotator,
    file: Annotated[UploadFile, File(description="corrected .label: uint32 raw ids per point")],
) -> ReviewItemOut:
    """Upload a corrected ``.label``; it becomes the frame's label in D^l."""
    data = await file.read()
    # the decision does blocking database work: keep it off the event loop (SQLite writers
    # wait on a busy lock, which would stall every other request)
    return await run_in_threadpool(
        _decide,
        request,
        session,
        store,
        principal,
        item_id,
        Decision.CORRECT,
        data,
        file.filename or "label",
    )


def _item_frame(
    session: SessionDep, principal: Annotator, item_id: int
) -> tuple[ReviewItem, FrameRow, LabelSetFrame]:
    item = visible_review_item(session, principal, item_id)
    frame = session.get(FrameRow, item.frame_id)
    lsf = session.get(LabelSetFrame, item.label_set_frame_id)
    if frame is None or lsf is None:
        raise not_found("frame of review item", item_id)
    return item, frame, lsf


@router.get("/review-items/{item_id}/scan", response_class=StreamingResponse)
def item_scan(
    item_id: ItemId, session: SessionDep, store: StoreDep, principal: Annotator
) -> StreamingResponse:
    """The frame's scan: ``.bin`` float32 (N, 4)."""
    _, frame, _ = _item_frame(session, principal, item_id)
    return blob_response(store, frame.scan_blob, f"{frame.name}.bin")


@router.get("/review-items/{item_id}/pseudo-labels", response_class=StreamingResponse)
def item_labels(
    item_id: ItemId, session: SessionDep, store: StoreDep, principal: Annotator
) -> StreamingResponse:
    """The pseudo-label: ``.label`` uint32 raw ids (0 = don't care, ``c < theta``)."""
    _, frame, lsf = _item_frame(session, principal, item_id)
    return blob_response(store, lsf.label_blob, f"{frame.name}.label")


@router.get("/review-items/{item_id}/confidence", response_class=StreamingResponse)
def item_confidence(
    item_id: ItemId, session: SessionDep, store: StoreDep, principal: Annotator
) -> StreamingResponse:
    """Per-point concordance confidence: ``.npy`` float32 (N,)."""
    _, frame, lsf = _item_frame(session, principal, item_id)
    return blob_response(store, lsf.confidence_blob, f"{frame.name}.npy", NPY)


@router.get("/review-items/{item_id}/votes", response_class=StreamingResponse)
def item_votes(
    item_id: ItemId, session: SessionDep, store: StoreDep, principal: Annotator
) -> StreamingResponse:
    """Agreement counts: ``.npy`` uint8 (N,), teachers whose argmax is the chosen label."""
    _, frame, lsf = _item_frame(session, principal, item_id)
    return blob_response(store, lsf.votes_blob, f"{frame.name}.npy", NPY)
