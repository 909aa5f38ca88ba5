"""Pseudo-label downloads: one frame's ``.label`` / confidence / votes, or a streamed zip.

The zip has the SemanticKITTI submission layout the official ``validate_submission.py`` and
``evaluate_semantics.py`` read: ``sequences/SS/predictions/NNNNNN.label`` (raw uint32 ids,
one per point, for every frame), plus ``sequences/SS/confidence/NNNNNN.npy`` (float32),
``sequences/SS/votes/NNNNNN.npy`` and ``manifest.json`` -- the layout ``concord
pseudo-label`` writes. Votes are ``(N,)`` uint8 agreement counts: per point, the number of
teachers whose argmax is the chosen label (``1..T``); the manifest's ``label_sets`` give
each label set's ``n_teachers`` (T), ``lambda`` and ``theta`` so the counts can be read.
Points below ``min_confidence`` get raw id 0 (unlabeled, ignored by the evaluation). Frames
without a pseudo label get their human label (``include_labeled``, confidence 1) or zeros, so
every scan has a prediction; the manifest records each frame's source.
"""

from __future__ import annotations

import io
import json
import re
import zipfile
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, Depends, Query, Response
from fastapi.responses import StreamingResponse
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.db.labelsets import is_complete, label_set_manifest, latest_pseudo
from app.db.tables import FrameRow, LabelSet, LabelSetFrame, SequenceRow
from app.deps import (
    MAX_ID,
    Annotator,
    FrameIndex,
    ProjectId,
    SequenceId,
    SessionDep,
    StoreDep,
    visible_project,
)
from app.problems import not_found
from app.routes.frames import OCTET, attachment, blob_response, get_frame
from app.routes.sequences import visible_sequence
from app.schemas import LabelSetOut
from app.storage import BlobStore

router = APIRouter(tags=["pseudo-labels"])

ModelFilter = Annotated[
    int | None, Query(ge=1, le=MAX_ID, description="Only labels from this model version")
]
SetFilter = Annotated[int | None, Query(ge=1, le=MAX_ID, description="Only this label set")]
MinConf = Annotated[
    float, Query(ge=0.0, le=1.0, description="Points with a lower confidence get raw id 0")
]
NPY = "application/x-npy"
ZIP = "application/zip"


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


def filtered_labels(
    store: BlobStore, label_blob: str, conf_blob: str | None, min_conf: float
) -> bytes:
    """``.label`` bytes with points of confidence < ``min_conf`` set to 0 (unlabeled)."""
    if min_conf <= 0.0 or conf_blob is None:
        return store.get_bytes(label_blob)
    labels = store.get_raw(label_blob, "<u4")
    conf = store.get_array(conf_blob)
    labels[conf < min_conf] = 0
    return labels.astype("<u4").tobytes()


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


def _npy_blob(store: BlobStore, f: FrameRow, blob: str | None, what: str) -> Response:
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
@dataclass(frozen=True)
class ExportFrame:
    folder: str
    name: str
    points: int
    source: str  # pseudo | human | none
    label_blob: str | None
    confidence_blob: str | None
    votes_blob: str | None
    meta: dict[str, Any]


def folder_names(seqs: list[SequenceRow]) -> dict[int, str]:
    """``sequences/SS`` folder per sequence: its name when numeric and unique, else its id."""

    def numeric(s: SequenceRow) -> str | None:
        return f"{int(s.name):02d}" if re.fullmatch(r"\d{1,6}", s.name) else None

    counts = Counter(n for s in seqs if (n := numeric(s)) is not None)
    out = {s.id: n for s in seqs if (n := numeric(s)) is not None and counts[n] == 1}
    used = set(out.values())
    for s in seqs:
        if s.id in out:
            continue
        folder, k = f"{s.id:02d}", 0
        while folder in used:
            k += 1
            folder = f"{s.id:02d}-{k}"
        used.add(folder)
        out[s.id] = folder
    return out


def export_plan(
    session: Session,
    seqs: list[SequenceRow],
    model_version_id: int | None,
    label_set_id: int | None,
    include_labeled: bool,
) -> tuple[list[ExportFrame], list[dict[str, Any]], list[dict[str, Any]]]:
    """Every frame's export entry, the per-sequence manifest part and the label sets used."""
    folders = folder_names(seqs)
    plan: list[ExportFrame] = []
    manifest_seqs: list[dict[str, Any]] = []
    label_sets: dict[int, dict[str, Any]] = {}
    for s in seqs:
        frames = list(
            session.scalars(
                select(FrameRow).where(FrameRow.sequence_id == s.id).order_by(FrameRow.index)
            )
        )
        pseudo = latest_pseudo(session, [f.id for f in frames], model_version_id, label_set_id)
        counts = {"pseudo": 0, "human": 0, "none": 0}
        for f in frames:
            hit = pseudo.get(f.id)
            if hit is not None:
                lsf, ls = hit
                if ls.id not in label_sets:
                    label_sets[ls.id] = label_set_manifest(ls)
                entry = ExportFrame(
                    folders[s.id],
                    f.name,
                    f.point_count,
                    "pseudo",
                    lsf.label_blob,
                    lsf.confidence_blob,
                    lsf.votes_blob,
                    {
                        "label_set_id": ls.id,
                        "model_version_id": ls.model_version_id,
                        "mean_confidence": lsf.mean_confidence,
                    },
                )
            elif include_labeled and f.label_blob is not None:
                entry = ExportFrame(
                    folders[s.id], f.name, f.point_count, "human", f.label_blob, None, None, {}
                )
            else:
                entry = ExportFrame(
                    folders[s.id], f.name, f.point_count, "none", None, None, None, {}
                )
            counts[entry.source] += 1
            plan.append(entry)
        manifest_seqs.append(
            {
                "folder": folders[s.id],
                "sequence_id": s.id,
                "name": s.name,
                "frames": len(frames),
                "sources": counts,
            }
        )
    return plan, manifest_seqs, [label_sets[k] for k in sorted(label_sets)]


class _Sink(io.RawIOBase):
    """Unseekable write target: zipfile then writes data descriptors, so it can stream."""

    def __init__(self) -> None:
        self.parts: list[bytes] = []

    def writable(self) -> bool:
        return True

    def write(self, b: Any) -> int:
        self.parts.append(bytes(b))
        return len(b)

    def take(self) -> bytes:
        data = b"".join(self.parts)
        self.parts.clear()
        return data


def _npy(arr: np.ndarray[Any, Any]) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=False)
    return buf.getvalue()


def stream_zip(
    store: BlobStore, plan: list[ExportFrame], manifest: dict[str, Any], min_conf: float
) -> Iterator[bytes]:
    """Yield the zip archive member by member (memory: one frame at a time)."""
    sink = _Sink()
    files: list[dict[str, Any]] = []
    with zipfile.ZipFile(sink, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
        # validate_submission.py looks for explicit directory entries ("sequences/SS/predictions/").
        dirs = ["sequences"]
        for folder in dict.fromkeys(e.folder for e in plan):
            dirs += [f"sequences/{folder}", f"sequences/{folder}/predictions"]
            dirs += [f"sequences/{folder}/confidence"]
            if any(e.votes_blob for e in plan if e.folder == folder):
                dirs.append(f"sequences/{folder}/votes")
        for d in dirs:
            zf.mkdir(d)
        yield sink.take()
        for e in plan:
            base = f"sequences/{e.folder}"
            if e.label_blob is not None:
                labels = filtered_labels(store, e.label_blob, e.confidence_blob, min_conf)
            else:
                labels = np.zeros(e.points, dtype="<u4").tobytes()
            zf.writestr(f"{base}/predictions/{e.name}.label", labels)
            if e.confidence_blob is not None:
                zf.writestr(f"{base}/confidence/{e.name}.npy", store.get_bytes(e.confidence_blob))
            else:
                fill = 1.0 if e.source == "human" else 0.0
                zf.writestr(
                    f"{base}/confidence/{e.name}.npy",
                    _npy(np.full(e.points, fill, dtype=np.float32)),
                )
            if e.votes_blob is not None:
                zf.writestr(f"{base}/votes/{e.name}.npy", store.get_bytes(e.votes_blob))
            files.append(
                {
                    "sequence": e.folder,
                    "frame": e.name,
                    "points": e.points,
                    "source": e.source,
                    **e.meta,
                }
            )
            yield sink.take()
        manifest["frames"] = files
        zf.writestr("manifest.json", json.dumps(manifest, indent=1))
    yield sink.take()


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
    plan, manifest_seqs, label_sets = export_plan(
        session, seqs, model_version_id, label_set_id, include_labeled
    )
    manifest: dict[str, Any] = {
        "format": "semantickitti-predictions",
        "label_ids": "raw SemanticKITTI ids (uint32), 0 = unlabeled / below min_confidence",
        "votes": (
            "uint8 (N,): number of teachers whose argmax is the chosen label "
            "(1..n_teachers of the frame's label set)"
        ),
        "project_id": project_id,
        "model_version_id": model_version_id,
        "label_set_id": label_set_id,
        "min_confidence": min_conf,
        "include_labeled": include_labeled,
        "sequences": manifest_seqs,
        "label_sets": label_sets,
    }
    session.commit()  # everything is planned: release the database before streaming
    return StreamingResponse(
        stream_zip(store, plan, manifest, min_conf),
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
    seqs = list(
        session.scalars(
            select(SequenceRow).where(SequenceRow.project_id == project_id).order_by(SequenceRow.id)
        )
    )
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
