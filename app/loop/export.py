"""The one exporter of pseudo-labels: a zip in the SemanticKITTI layout the official
``validate_submission.py`` and ``evaluate_semantics.py`` read. The ``export`` job writes it
into a blob; ``GET .../pseudo-labels.zip`` streams it; the same label set gives the same
bytes (members are written in a fixed order with a fixed timestamp).

Layout: ``sequences/SS/predictions/NNNNNN.label`` (raw uint32 ids, one per point, for
every frame), ``sequences/SS/confidence/NNNNNN.npy`` (float32), ``sequences/SS/votes/
NNNNNN.npy`` and ``manifest.json`` -- the layout ``concord pseudo-label`` writes, with
explicit directory entries. ``SS`` is the sequence's name when numeric and unique in the
export (else its id). Votes are ``(N,)`` uint8 agreement counts: per point, the number of
teachers whose argmax is the chosen label (``1..T``); the manifest's ``label_sets`` give
each label set's ``n_teachers`` (T), ``lambda`` and ``theta`` so the counts can be read.
Points below ``min_confidence`` get raw id 0 (unlabeled, ignored by the evaluation). Frames
without a pseudo label get their human label (``include_labeled``, confidence 1) or zeros,
so every scan has a prediction; the manifest records each frame's source.
"""

from __future__ import annotations

import io
import json
import re
import zipfile
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.db.labelsets import label_set_manifest, latest_pseudo
from app.db.tables import FrameRow, SequenceRow
from app.storage import BlobStore

# Every member's timestamp: an archive depends on its content alone.
ZIP_TIME = (1980, 1, 1, 0, 0, 0)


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


@dataclass(frozen=True)
class ExportPlan:
    """Everything an archive holds, decided before any byte is written (the database can be
    released before streaming)."""

    frames: list[ExportFrame]
    manifest: dict[str, Any]
    min_confidence: float

    def sources(self) -> dict[str, int]:
        """Frames per source (pseudo, human, none)."""
        return dict(Counter(f.source for f in self.frames))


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


def project_sequences(session: Session, project_id: int) -> list[SequenceRow]:
    """A project's sequences, by id."""
    q = select(SequenceRow).where(SequenceRow.project_id == project_id).order_by(SequenceRow.id)
    return list(session.scalars(q))


def plan_export(
    session: Session,
    seqs: list[SequenceRow],
    project_id: int,
    model_version_id: int | None = None,
    label_set_id: int | None = None,
    min_confidence: float = 0.0,
    include_labeled: bool = True,
) -> ExportPlan:
    """Every frame's entry of the archive of ``seqs``: per frame its newest pseudo label
    (of ``model_version_id`` / ``label_set_id`` when given), else its human label
    (``include_labeled``), else zeros; and the manifest."""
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
        "min_confidence": min_confidence,
        "include_labeled": include_labeled,
        "sequences": manifest_seqs,
        "label_sets": [label_sets[k] for k in sorted(label_sets)],
    }
    return ExportPlan(plan, manifest, min_confidence)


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


def _member(name: str) -> zipfile.ZipInfo:
    info = zipfile.ZipInfo(name, date_time=ZIP_TIME)
    if name.endswith("/"):
        info.external_attr = (0o40777 << 16) | 0x10  # a directory, as ZipFile.mkdir writes
    else:
        info.compress_type = zipfile.ZIP_DEFLATED
        info.external_attr = 0o600 << 16
    return info


def stream_zip(store: BlobStore, plan: ExportPlan) -> Iterator[bytes]:
    """Yield the archive of ``plan`` member by member (memory: one frame at a time)."""
    sink = _Sink()
    files: list[dict[str, Any]] = []
    min_conf = plan.min_confidence

    def put(zf: zipfile.ZipFile, name: str, data: bytes) -> None:
        zf.writestr(_member(name), data, compresslevel=1)

    with zipfile.ZipFile(sink, "w") as zf:
        # validate_submission.py looks for explicit directory entries ("sequences/SS/predictions/").
        dirs = ["sequences"]
        for folder in dict.fromkeys(e.folder for e in plan.frames):
            dirs += [f"sequences/{folder}", f"sequences/{folder}/predictions"]
            dirs += [f"sequences/{folder}/confidence"]
            if any(e.votes_blob for e in plan.frames if e.folder == folder):
                dirs.append(f"sequences/{folder}/votes")
        for d in dirs:
            zf.writestr(_member(d + "/"), b"")
        yield sink.take()
        for e in plan.frames:
            base = f"sequences/{e.folder}"
            if e.label_blob is not None:
                labels = filtered_labels(store, e.label_blob, e.confidence_blob, min_conf)
            else:
                labels = np.zeros(e.points, dtype="<u4").tobytes()
            put(zf, f"{base}/predictions/{e.name}.label", labels)
            if e.confidence_blob is not None:
                conf = store.get_bytes(e.confidence_blob)
            else:
                fill = 1.0 if e.source == "human" else 0.0
                conf = _npy(np.full(e.points, fill, dtype=np.float32))
            put(zf, f"{base}/confidence/{e.name}.npy", conf)
            if e.votes_blob is not None:
                put(zf, f"{base}/votes/{e.name}.npy", store.get_bytes(e.votes_blob))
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
        manifest = {**plan.manifest, "frames": files}
        put(zf, "manifest.json", json.dumps(manifest, indent=1).encode())
    yield sink.take()
