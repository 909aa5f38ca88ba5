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
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import IO, Any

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
    frame_id: int = 0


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
                    f.id,
                )
            elif include_labeled and f.label_blob is not None:
                entry = ExportFrame(
                    folders[s.id], f.name, f.point_count, "human", f.label_blob, None, None, {},
                    f.id,
                )  # fmt: skip
            else:
                entry = ExportFrame(
                    folders[s.id], f.name, f.point_count, "none", None, None, None, {}, f.id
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


# CONCORD_EXPORT_COMPRESSION -> zip member method (deflate at level 1, the fastest)
COMPRESSION = {"stored": zipfile.ZIP_STORED, "deflate": zipfile.ZIP_DEFLATED}


def _member(name: str, method: int = zipfile.ZIP_DEFLATED) -> zipfile.ZipInfo:
    info = zipfile.ZipInfo(name, date_time=ZIP_TIME)
    if name.endswith("/"):
        info.external_attr = (0o40777 << 16) | 0x10  # a directory, as ZipFile.mkdir writes
    else:
        info.compress_type = method
        info.external_attr = 0o600 << 16
    return info


def _put(zf: zipfile.ZipFile, name: str, data: bytes, method: int) -> None:
    """Write one file member: the only way members are written, so that an archive spliced
    from parts has the bytes of a streamed one."""
    zf.writestr(_member(name, method), data, compresslevel=1)


def archive_dirs(frames: list[ExportFrame]) -> list[str]:
    """The archive's explicit directory entries (``validate_submission.py`` looks for
    ``sequences/SS/predictions/``), in order, without the trailing slash."""
    dirs = ["sequences"]
    for folder in dict.fromkeys(e.folder for e in frames):
        dirs += [f"sequences/{folder}", f"sequences/{folder}/predictions"]
        dirs += [f"sequences/{folder}/confidence"]
        if any(e.votes_blob for e in frames if e.folder == folder):
            dirs.append(f"sequences/{folder}/votes")
    return dirs


def _put_dirs(zf: zipfile.ZipFile, frames: list[ExportFrame]) -> None:
    """Write the archive's directory entries (:func:`archive_dirs`), as every archive opens."""
    for d in archive_dirs(frames):
        zf.writestr(_member(d + "/"), b"")


def frame_files(store: BlobStore, e: ExportFrame, min_conf: float) -> list[tuple[str, bytes]]:
    """The members of one frame, in archive order: ``(name, bytes)`` of its ``.label``
    (raw uint32 ids), confidence ``.npy`` (float32) and, when pseudo-labeled, votes."""
    base = f"sequences/{e.folder}"
    if e.label_blob is not None:
        labels = filtered_labels(store, e.label_blob, e.confidence_blob, min_conf)
    else:
        labels = np.zeros(e.points, dtype="<u4").tobytes()
    out = [(f"{base}/predictions/{e.name}.label", labels)]
    if e.confidence_blob is not None:
        conf = store.get_bytes(e.confidence_blob)
    else:
        fill = 1.0 if e.source == "human" else 0.0
        conf = _npy(np.full(e.points, fill, dtype=np.float32))
    out.append((f"{base}/confidence/{e.name}.npy", conf))
    if e.votes_blob is not None:
        out.append((f"{base}/votes/{e.name}.npy", store.get_bytes(e.votes_blob)))
    return out


def frame_record(e: ExportFrame) -> dict[str, Any]:
    """The frame's entry in the manifest's ``frames``."""
    return {"sequence": e.folder, "frame": e.name, "points": e.points, "source": e.source, **e.meta}


def manifest_bytes(manifest: dict[str, Any], files: list[dict[str, Any]]) -> bytes:
    return json.dumps({**manifest, "frames": files}, indent=1).encode()


def stream_zip(store: BlobStore, plan: ExportPlan, compression: str = "stored") -> Iterator[bytes]:
    """Yield the archive of ``plan`` member by member (memory: one frame at a time);
    ``compression``: ``stored`` or ``deflate`` (``CONCORD_EXPORT_COMPRESSION``)."""
    sink = _Sink()
    files: list[dict[str, Any]] = []
    method = COMPRESSION[compression]
    with zipfile.ZipFile(sink, "w") as zf:
        _put_dirs(zf, plan.frames)
        yield sink.take()
        for e in plan.frames:
            for name, data in frame_files(store, e, plan.min_confidence):
                _put(zf, name, data, method)
            files.append(frame_record(e))
            yield sink.take()
        _put(zf, "manifest.json", manifest_bytes(plan.manifest, files), method)
    yield sink.take()


# ---------------------------------------------------------------------------- parts
# An export job's chunks each write the members of their frames as one *part* blob; the
# finaliser splices the parts, in chunk order, into one archive with the same bytes as
# stream_zip. A zip member (local header, data, data descriptor: the sink is unseekable)
# does not depend on where it lies in the archive; only the central directory does, and the
# finaliser writes that from the parts' member records with their offsets moved.
# Part layout: PART_MAGIC, the members' bytes, the JSON header, its length (8 bytes, big
# endian). The header names the job and chunk, so two jobs never share (and delete) a part.
PART_MAGIC = b"concord-export-part\n"


def _info_state(info: zipfile.ZipInfo) -> dict[str, Any]:
    """A member record as JSON (every ``ZipInfo`` slot; bytes as hex)."""
    out: dict[str, Any] = {}
    for slot in zipfile.ZipInfo.__slots__:
        if not hasattr(info, slot):
            continue
        v = getattr(info, slot)
        out[slot] = {"hex": v.hex()} if isinstance(v, bytes) else v
    return out


def _info_from(state: dict[str, Any]) -> zipfile.ZipInfo:
    info = zipfile.ZipInfo()
    for slot, v in state.items():
        if isinstance(v, dict):
            v = bytes.fromhex(v["hex"])
        elif slot == "date_time":
            v = tuple(v)
        setattr(info, slot, v)
    return info


def encode_part(
    store: BlobStore,
    frames: list[ExportFrame],
    min_conf: float,
    compression: str,
    tag: dict[str, Any],
    progress: Callable[[int], None] | None = None,
) -> Iterator[bytes]:
    """Yield the part blob of ``frames``: their members exactly as :func:`stream_zip`
    writes them, and the header (member records with offsets from the part's first member,
    the frames' manifest entries, ``tag``). ``progress(frames done)`` after each frame."""
    sink = _Sink()
    method = COMPRESSION[compression]
    files = []
    yield PART_MAGIC
    zf = zipfile.ZipFile(sink, "w")
    for i, e in enumerate(frames):
        for name, data in frame_files(store, e, min_conf):
            _put(zf, name, data, method)
        files.append(frame_record(e))
        yield sink.take()
        if progress is not None:
            progress(i + 1)
    head = {
        "tag": tag,
        "size": zf.start_dir,
        "members": [_info_state(i) for i in zf.filelist],
        "files": files,
    }
    zf.close()  # its central directory is not part of the part
    sink.take()
    blob = json.dumps(head).encode()
    yield blob + len(blob).to_bytes(8, "big")


def _part_header(fh: IO[bytes]) -> dict[str, Any]:
    fh.seek(-8, io.SEEK_END)
    n = int.from_bytes(fh.read(8), "big")
    fh.seek(-8 - n, io.SEEK_END)
    head: dict[str, Any] = json.loads(fh.read(n))
    return head


def assemble_zip(
    store: BlobStore, plan: ExportPlan, parts: list[str], compression: str = "stored"
) -> Iterator[bytes]:
    """Yield the archive of ``plan`` from the part blobs of its frames (in order), the same
    bytes as :func:`stream_zip` of ``plan`` (memory: one read buffer)."""
    sink = _Sink()
    files: list[dict[str, Any]] = []
    with zipfile.ZipFile(sink, "w") as zf:
        _put_dirs(zf, plan.frames)
        yield sink.take()
        out = zf.fp
        assert out is not None
        for part in parts:
            with store.open(part) as fh:
                head = _part_header(fh)
                fh.seek(len(PART_MAGIC))
                base, left = out.tell(), int(head["size"])
                while left > 0:
                    buf = fh.read(min(left, 1 << 20))
                    if not buf:
                        raise ValueError(f"export part {part[:12]} is truncated")
                    out.write(buf)
                    left -= len(buf)
                    yield sink.take()
            for state in head["members"]:
                info = _info_from(state)
                info.header_offset += base
                zf.filelist.append(info)
                zf.NameToInfo[info.filename] = info
            zf.start_dir = out.tell()  # where the next member (and the directory) goes
            files += head["files"]
        _put(zf, "manifest.json", manifest_bytes(plan.manifest, files), COMPRESSION[compression])
    yield sink.take()
