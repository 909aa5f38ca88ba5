"""Frames: list and read metadata, download a scan or its human label, upload frame by frame."""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import numpy as np
import numpy.typing as npt
from fastapi import APIRouter, File, Form, Query, Request, Response, UploadFile, status
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import StreamingResponse
from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.auth import Principal
from app.db.audit import record
from app.db.tables import FrameRow, Project
from app.deps import (
    Annotator,
    FrameIndex,
    MetricsDep,
    SequenceId,
    SessionDep,
    SettingsDep,
    StoreDep,
)
from app.enums import Split
from app.problems import Problem, not_found
from app.responses import OCTET, blob_response
from app.schemas import MAX_ID, FrameOut, Page
from app.scoping import get_frame, project_class_map, visible_sequence
from app.storage import CHUNK, BlobStore
from app.upload import check_declared_length, data_problem, too_large
from models.checks import nonrigid_indices
from models.classmap import ClassMap
from models.errors import DataError
from models.formats.pointfile import POINT_SUFFIXES, read_scan
from models.formats.semantickitti import read_label
from models.validation import check_scan

router = APIRouter(tags=["frames"])


def frame_out(f: FrameRow) -> FrameOut:
    base = f"/api/v1/sequences/{f.sequence_id}/frames/{f.index}"
    return FrameOut(
        sequence_id=f.sequence_id,
        index=f.index,
        name=f.name,
        point_count=f.point_count,
        pose=f.pose,
        time_s=f.time_s,
        has_label=f.label_blob is not None,
        split=f.split,
        review_status=f.review_status,
        scan_url=f"{base}/scan",
        label_url=f"{base}/label" if f.label_blob else None,
    )


@router.get("/sequences/{sequence_id}/frames", response_model=Page[FrameOut])
def list_frames(
    sequence_id: SequenceId,
    session: SessionDep,
    principal: Annotator,
    cursor: Annotated[int | None, Query(ge=-1, le=MAX_ID, description="Last index seen")] = None,
    limit: Annotated[int, Query(ge=1, le=1000)] = 200,
) -> Page[FrameOut]:
    visible_sequence(session, principal, sequence_id)
    q = select(FrameRow).where(FrameRow.sequence_id == sequence_id)
    if cursor is not None:
        q = q.where(FrameRow.index > cursor)
    rows = list(session.scalars(q.order_by(FrameRow.index).limit(limit + 1)))
    more = len(rows) > limit
    rows = rows[:limit]
    return Page[FrameOut](
        items=[frame_out(f) for f in rows], next_cursor=rows[-1].index if more else None
    )


@router.get("/sequences/{sequence_id}/frames/{index}", response_model=FrameOut)
def read_frame(
    sequence_id: SequenceId, index: FrameIndex, session: SessionDep, principal: Annotator
) -> FrameOut:
    visible_sequence(session, principal, sequence_id)
    return frame_out(get_frame(session, sequence_id, index))


@router.get(
    "/sequences/{sequence_id}/frames/{index}/scan",
    response_class=StreamingResponse,
    responses={200: {"content": {OCTET: {}}, "description": "The scan as a .bin (N x 4 float32)"}},
)
def download_scan(
    sequence_id: SequenceId,
    index: FrameIndex,
    session: SessionDep,
    store: StoreDep,
    principal: Annotator,
) -> StreamingResponse:
    visible_sequence(session, principal, sequence_id)
    f = get_frame(session, sequence_id, index)
    return blob_response(store, f.scan_blob, f"{f.name}.bin")


@router.get(
    "/sequences/{sequence_id}/frames/{index}/label",
    response_class=StreamingResponse,
    responses={
        200: {"content": {OCTET: {}}, "description": "The human label as a .label (N uint32)"}
    },
)
def download_label(
    sequence_id: SequenceId,
    index: FrameIndex,
    session: SessionDep,
    store: StoreDep,
    principal: Annotator,
) -> StreamingResponse:
    visible_sequence(session, principal, sequence_id)
    f = get_frame(session, sequence_id, index)
    if f.label_blob is None:
        raise not_found(f"human label of frame {index} of sequence", sequence_id)
    return blob_response(store, f.label_blob, f"{f.name}.label")


def parse_pose(text: str) -> npt.NDArray[np.float64]:
    """A pose as JSON 4x4 / 3x4 nested lists, or 12 / 16 whitespace-separated numbers."""
    try:
        value = (
            json.loads(text) if text.strip().startswith("[") else [float(v) for v in text.split()]
        )
        arr = np.asarray(value, dtype=np.float64)
    except (ValueError, TypeError):
        raise Problem(422, "validation", "pose: not a list of numbers", field="pose") from None
    if arr.size not in (12, 16):
        raise Problem(
            422,
            "validation",
            f"pose: need 12 (3x4) or 16 (4x4) numbers, got {arr.size}",
            field="pose",
        )
    pose = np.eye(4)
    pose[: arr.size // 4] = arr.reshape(-1, 4)
    if not np.isfinite(pose).all():
        raise Problem(422, "non-finite", "pose: NaN or infinite value", field="pose")
    if nonrigid_indices(pose[None]).size:
        raise Problem(422, "non-rigid-pose", "pose: not a rigid transform", field="pose")
    return pose


async def _save_upload(upload: UploadFile, dest: Path, limit: int) -> int:
    size = 0
    with open(dest, "wb") as out:
        while chunk := await upload.read(CHUNK):
            size += len(chunk)
            if size > limit:
                raise too_large(f"{upload.filename}: over the upload limit of {limit} bytes")
            out.write(chunk)
    return size


def read_checked_scan(
    scan_path: Path, label_path: Path | None, cmap: ClassMap, names: dict[str, str], scratch: Path
) -> tuple[bytes, bytes | None]:
    """Read and validate an uploaded scan (+ labels); returns ``.bin`` and ``.label`` bytes.

    Raises a 422 :class:`Problem` naming the client's file names, not the scratch paths.
    """
    try:
        points, labels = read_scan(scan_path)
        if label_path is not None:
            labels = read_label(label_path)
        problems = check_scan(np.asarray(points), labels, scan_path, cmap, label_path)
    except DataError as exc:
        problems = [exc]
    if problems:
        for p in problems:
            p.path = names.get(str(p.path), Path(p.path).name)
        raise data_problem(problems, scratch)
    scan_bytes = np.ascontiguousarray(points, dtype="<f4").tobytes()
    label_bytes = None if labels is None else np.ascontiguousarray(labels, "<u4").tobytes()
    return scan_bytes, label_bytes


@router.post(
    "/sequences/{sequence_id}/frames",
    status_code=status.HTTP_201_CREATED,
    response_model=FrameOut,
    summary="Append one frame (.bin, .pcd or .ply scan with its pose, optional .label)",
    responses={
        200: {"description": "The same frame was uploaded before: the existing frame"},
        409: {"description": "A different frame already has this index"},
        415: {"description": "Scan file is not .bin, .pcd or .ply"},
        422: {"description": "Invalid scan, labels or pose; `member`/`field` names it"},
    },
)
async def upload_frame(
    sequence_id: SequenceId,
    request: Request,
    response: Response,
    session: SessionDep,
    store: StoreDep,
    settings: SettingsDep,
    metrics: MetricsDep,
    principal: Annotator,
    scan: Annotated[UploadFile, File(description="The scan: .bin (N x 4 float32), .pcd or .ply")],
    pose: Annotated[
        str,
        Form(
            max_length=4000, description="4x4 LiDAR pose (sensor -> world): JSON or 12/16 numbers"
        ),
    ],
    label: Annotated[
        UploadFile | None, File(description="Optional .label (N uint32 raw ids)")
    ] = None,
    time_s: Annotated[float | None, Form(allow_inf_nan=False)] = None,
    index: Annotated[
        int | None, Form(ge=0, le=MAX_ID, description="Frame index (default: next)")
    ] = None,
) -> FrameOut:
    check_declared_length(request.headers.get("content-length"), settings.max_upload_bytes)
    # Database work runs in the threadpool, never on the event loop: on SQLite a blocked
    # BEGIN IMMEDIATE on the loop would stall the request that holds the lock.
    cmap = await run_in_threadpool(_frame_target, session, principal, sequence_id)
    pose_m = parse_pose(pose)
    fname = Path(scan.filename or "scan").name
    suffix = Path(fname).suffix.lower()
    if suffix not in POINT_SUFFIXES:
        raise Problem(
            415,
            "unsupported-media-type",
            f"{fname}: scan must be one of {', '.join(POINT_SUFFIXES)}",
            member=fname,
            field="scan",
        )
    with store.scratch_dir("frame-") as scratch:
        scan_path = scratch / f"scan{suffix}"
        size = await _save_upload(scan, scan_path, settings.max_upload_bytes)
        label_path = None
        if label is not None:
            label_path = scratch / "upload.label"
            size += await _save_upload(label, label_path, settings.max_upload_bytes)
        metrics.upload_bytes.labels("frame").inc(size)
        label_name = Path(label.filename or "label").name if label is not None else "label"
        names = {str(scan_path): fname, str(label_path): label_name}
        try:
            scan_bytes, label_bytes = await run_in_threadpool(
                read_checked_scan, scan_path, label_path, cmap, names, scratch
            )
        except Problem:
            metrics.uploads.labels("frame", "rejected").inc()
            raise
    new = NewFrame(index, scan_bytes, label_bytes, pose_m.tolist(), time_s)
    out, created = await run_in_threadpool(
        _insert_frame, session, store, principal, sequence_id, new
    )
    metrics.uploads.labels("frame", "stored" if created else "duplicate").inc()
    if not created:
        response.status_code = status.HTTP_200_OK
    return out


def _frame_target(session: Session, principal: Principal, sequence_id: int) -> ClassMap:
    """The class map of the sequence's project; 409 for archive sequences. Commits."""
    seq = visible_sequence(session, principal, sequence_id)
    if seq.source != "frames":
        raise Problem(
            409,
            "conflict",
            f"sequence {seq.id} came from an archive and is immutable; "
            "create a sequence with a JSON body to upload frames",
        )
    project = session.get(Project, seq.project_id)
    if project is None:  # deleted since the sequence was read
        raise not_found("project", seq.project_id)
    session.commit()  # release the SQLite write lock while the files arrive
    return project_class_map(project)


@dataclass(frozen=True)
class NewFrame:
    index: int | None
    scan_bytes: bytes
    label_bytes: bytes | None
    pose: list[list[float]]
    time_s: float | None


def _insert_frame(
    session: Session, store: BlobStore, principal: Principal, sequence_id: int, new: NewFrame
) -> tuple[FrameOut, bool]:
    """Append the checked frame (or return the identical one already there). Commits."""
    scan_blob = hashlib.sha256(new.scan_bytes).hexdigest()
    label_blob = None if new.label_bytes is None else hashlib.sha256(new.label_bytes).hexdigest()
    seq = visible_sequence(session, principal, sequence_id)
    idx = seq.frame_count if new.index is None else new.index
    existing = session.scalar(
        select(FrameRow).where(FrameRow.sequence_id == seq.id, FrameRow.index == idx)
    )
    if existing is not None:
        if existing.scan_blob == scan_blob and existing.label_blob == label_blob:
            return frame_out(existing), False
        raise Problem(
            409, "conflict", f"sequence {seq.id} already has a different frame {idx}", field="index"
        )
    if idx != seq.frame_count:
        raise Problem(
            422, "validation", f"index must be {seq.frame_count} (the next frame)", field="index"
        )
    # Blobs only now, after every check passed: a rejected upload stores nothing.
    store.put_bytes(new.scan_bytes)
    if new.label_bytes is not None:
        store.put_bytes(new.label_bytes)
    frame = FrameRow(
        sequence_id=seq.id,
        index=idx,
        name=f"{idx:06d}",
        point_count=len(new.scan_bytes) // 16,
        scan_blob=scan_blob,
        pose=new.pose,
        time_s=new.time_s,
        label_blob=label_blob,
        split=Split.LABELED if label_blob else Split.UNLABELED,
    )
    try:
        with session.begin_nested():
            session.add(frame)
            seq.frame_count = idx + 1
            seq.content_hash = None
    except IntegrityError:
        raise Problem(
            409,
            "conflict",
            f"frame {idx} of sequence {seq.id} was uploaded concurrently",
            field="index",
        ) from None
    record(session, principal.key_id, "frame.upload", "sequence", seq.id, index=idx)
    session.commit()
    return frame_out(frame), True
