"""Writing and reading label sets: the one path the worker and the tests use.

Per frame a label set stores three blobs: the labels as a SemanticKITTI ``.label`` file
(raw uint32 ids, so downloads are a byte copy), the confidences as ``.npy`` float32 ``(N,)``
and the votes as ``.npy`` uint8 ``(N,)``: per point, the number of teachers whose argmax is
the chosen label ``k*`` (``1..T``, the strongest teacher included; ``PseudoLabels.votes`` of
``models/concordance.py``), the same file ``concord pseudo-label`` writes. ``T`` (and lambda,
theta) live in the label set's ``params``. Writes upsert by ``(label_set, frame)``, so
re-running a job leaves the same rows and files.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt
from sqlalchemy import ColumnElement, exists, or_, select
from sqlalchemy.orm import Session

from app.db.tables import FrameRow, Job, LabelSet, LabelSetFrame
from app.enums import JobStatus, LabelSetKind
from app.storage import BlobStore
from models.concordance import teacher_disagreement


def create_label_set(
    session: Session,
    project_id: int,
    kind: str,
    *,
    model_version_id: int | None = None,
    job_id: int | None = None,
    params: dict[str, Any] | None = None,
) -> LabelSet:
    """Insert a label set row (``kind``: ``human`` or ``pseudo``) and flush to get its id."""
    row = LabelSet(
        project_id=project_id,
        kind=kind,
        model_version_id=model_version_id,
        job_id=job_id,
        params=params or {},
    )
    session.add(row)
    session.flush()
    return row


def label_set_manifest(ls: LabelSet) -> dict[str, Any]:
    """A label set's entry in an export ``manifest.json``: what a reader needs to interpret
    its votes (``n_teachers`` = T, ``lambda``, ``theta``, ``method``, teacher model ids)."""
    p = ls.params or {}
    teachers = p.get("teachers")
    n = p.get("n_teachers", len(teachers) if isinstance(teachers, list) else None)
    return {
        "label_set_id": ls.id,
        "model_version_id": ls.model_version_id,
        "method": p.get("method"),
        "n_teachers": n,
        "teachers": teachers,
        "lambda": p.get("lambda"),
        "theta": p.get("theta"),
    }


def frame_summary(
    labels: npt.NDArray[np.uint32],
    confidence: npt.NDArray[np.float32] | None,
    votes: npt.NDArray[np.uint8] | None,
    theta: float | None,
    n_teachers: int | None = None,
) -> dict[str, Any]:
    """Summary of one frame: mean confidence, coverage (share with ``c >= theta``),
    teacher disagreement (:func:`models.concordance.teacher_disagreement`, the same value
    the review priority uses) and the semantic-id histogram ``{id: count}`` (instance bits
    dropped).

    ``labels``: (N,) uint32 raw ids; ``confidence``: (N,) float32; ``votes``: (N,) uint8
    agreement counts."""
    sem = labels & np.uint32(0xFFFF)
    ids, counts = np.unique(sem, return_counts=True)
    stats: dict[str, Any] = {
        "class_histogram": {str(int(i)): int(c) for i, c in zip(ids, counts, strict=True)},
        "mean_confidence": None,
        "coverage": None,
        "disagreement": None,
    }
    if confidence is not None and confidence.size:
        stats["mean_confidence"] = float(confidence.mean())
        if theta is not None:
            stats["coverage"] = float((confidence >= theta).mean())
    if votes is not None and votes.size and n_teachers is not None:
        stats["disagreement"] = teacher_disagreement(votes, n_teachers)
    return stats


def write_label_set_frame(
    session: Session,
    store: BlobStore,
    label_set_id: int,
    frame_id: int,
    labels: npt.ArrayLike,
    confidence: npt.ArrayLike | None = None,
    votes: npt.ArrayLike | None = None,
    theta: float | None = None,
    *,
    n_teachers: int | None = None,
) -> LabelSetFrame:
    """Store one frame's labels in a label set (insert or replace).

    ``labels``: (N,) uint32 raw ids; ``confidence``: (N,) float32 in [0, 1];
    ``votes``: (N,) agreement counts (teachers whose argmax is ``k*``, ``1..T``; stored as
    uint8), which need ``n_teachers`` (T). N must equal the frame's point count. Raises
    ``ValueError`` on a shape mismatch, a missing ``n_teachers`` or a count outside ``0..T``.
    """
    frame = session.get(FrameRow, frame_id)
    if frame is None:
        raise ValueError(f"frame {frame_id} does not exist")
    lab = np.ascontiguousarray(labels, dtype="<u4").reshape(-1)
    n = frame.point_count
    if lab.shape != (n,):
        raise ValueError(f"labels have {lab.size} entries for {n} points")
    conf = None if confidence is None else np.ascontiguousarray(confidence, dtype="<f4").reshape(-1)
    if conf is not None and conf.shape != (n,):
        raise ValueError(f"confidence has {conf.size} entries for {n} points")
    vts = None if votes is None else _agreement_counts(votes, n, n_teachers)
    stats = frame_summary(lab, conf, vts, theta, n_teachers)
    row = session.scalar(
        select(LabelSetFrame).where(
            LabelSetFrame.label_set_id == label_set_id, LabelSetFrame.frame_id == frame_id
        )
    )
    if row is None:
        row = LabelSetFrame(label_set_id=label_set_id, frame_id=frame_id)
        session.add(row)
    row.label_blob = store.put_bytes(lab.tobytes())
    row.confidence_blob = None if conf is None else store.put_array(conf)
    row.votes_blob = None if vts is None else store.put_array(vts)
    row.mean_confidence = stats["mean_confidence"]
    row.coverage = stats["coverage"]
    row.disagreement = stats["disagreement"]
    row.class_histogram = stats["class_histogram"]
    session.flush()
    return row


def _agreement_counts(
    votes: npt.ArrayLike, n: int, n_teachers: int | None
) -> npt.NDArray[np.uint8]:
    """Validate ``votes`` as (n,) counts in ``0..n_teachers`` and return them as uint8."""
    v = np.asarray(votes)
    if v.shape != (n,):
        raise ValueError(f"votes must be ({n},) agreement counts, got shape {v.shape}")
    if not np.issubdtype(v.dtype, np.integer):
        raise ValueError(f"votes must be integer agreement counts, got dtype {v.dtype}")
    if n_teachers is None or not 1 <= n_teachers <= 255:
        raise ValueError(f"votes need n_teachers in 1..255, got {n_teachers}")
    if v.size and (int(v.min()) < 0 or int(v.max()) > n_teachers):
        raise ValueError(
            f"votes must lie in 0..{n_teachers} (the number of teachers), "
            f"got {int(v.min())}..{int(v.max())}"
        )
    return np.ascontiguousarray(v, dtype=np.uint8)


def read_labels(store: BlobStore, row: LabelSetFrame) -> npt.NDArray[np.uint32]:
    """(N,) uint32 raw ids of a label set frame."""
    return store.get_raw(row.label_blob, "<u4").astype(np.uint32)


def read_confidence(store: BlobStore, row: LabelSetFrame) -> npt.NDArray[np.float32] | None:
    """(N,) float32 confidences, or ``None`` when the label set has none (human labels)."""
    if row.confidence_blob is None:
        return None
    return store.get_array(row.confidence_blob).astype(np.float32)


def is_complete() -> ColumnElement[bool]:
    """SQL condition: the label set is whole, i.e. written by a job that succeeded (or by
    no job). A queued, running, cancelled or failed job's set may hold only some frames."""
    done = exists().where(Job.id == LabelSet.job_id, Job.status == JobStatus.SUCCEEDED)
    return or_(LabelSet.job_id.is_(None), done)


def latest_complete_pseudo_set(session: Session, project_id: int) -> int | None:
    """Id of the project's newest complete pseudo label set (``None``: there is none)."""
    ls = session.scalar(
        select(LabelSet.id)
        .where(
            LabelSet.project_id == project_id, LabelSet.kind == LabelSetKind.PSEUDO, is_complete()
        )
        .order_by(LabelSet.id.desc())
        .limit(1)
    )
    return None if ls is None else int(ls)


IN_CHUNK = 5000  # ids per IN (...) list: well under every backend's parameter limit


def latest_pseudo(
    session: Session,
    frame_ids: list[int],
    model_version_id: int | None = None,
    label_set_id: int | None = None,
) -> dict[int, tuple[LabelSetFrame, LabelSet]]:
    """Per frame id, its newest pseudo label (optionally of one model version or label set)."""
    out: dict[int, tuple[LabelSetFrame, LabelSet]] = {}
    for start in range(0, len(frame_ids), IN_CHUNK):
        q = (
            select(LabelSetFrame, LabelSet)
            .join(LabelSet, LabelSetFrame.label_set_id == LabelSet.id)
            .where(
                LabelSet.kind == LabelSetKind.PSEUDO,
                LabelSetFrame.frame_id.in_(frame_ids[start : start + IN_CHUNK]),
            )
            .order_by(LabelSet.created_at.desc(), LabelSet.id.desc())
        )
        if model_version_id is not None:
            q = q.where(LabelSet.model_version_id == model_version_id)
        if label_set_id is not None:
            q = q.where(LabelSet.id == label_set_id)
        for lsf, ls in session.execute(q):
            out.setdefault(lsf.frame_id, (lsf, ls))
    return out
