"""A SemanticKITTI-layout view of a project's sequences, built from blob storage.

``models/`` functions take dataset folders; the service keeps scans in content-addressed
blobs. :func:`materialize` builds ``<work>/sequences/<SS>/velodyne/<name>.bin`` as hard
links to the scan blobs (symlinks across filesystems, copies as a last resort), writes
``poses.txt`` (the LiDAR-frame poses of the database, with no ``calib.txt``, so ``Tr`` is
the identity), ``times.txt`` when every frame has a time (the encoder's neighbour radius
follows the time between scans) and links ``labels/<name>.label`` **only for frames in
``D^l``**: windows may read labels of neighbouring frames, and the ground truth of
unlabeled or validation frames must never leak into training. Every other label
(validation ground truth, pseudo-labels, confidences) is handed to ``models/`` as a
per-frame override path into the blob store.
"""

from __future__ import annotations

import contextlib
import os
import shutil
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.db.tables import FrameRow, SequenceRow
from app.enums import Split
from app.storage import BlobStore
from models.formats.semantickitti import write_poses, write_times


@dataclass(frozen=True)
class FrameInfo:
    """One frame of the view: its database ids and state."""

    frame_id: int
    sequence_id: int
    index: int
    name: str
    split: str
    review_status: str
    label_blob: str | None
    point_count: int


@dataclass
class SequenceView:
    sequence_id: int
    name: str
    root: Path
    frames: list[FrameInfo] = field(default_factory=list)


@dataclass
class ProjectView:
    """The materialized project: ``root/sequences/<SS>`` per sequence."""

    root: Path
    sequences: dict[int, SequenceView] = field(default_factory=dict)

    def frames(self, *splits: str) -> Iterator[tuple[SequenceView, FrameInfo]]:
        """Frames in ``splits`` (all when empty), by sequence then index."""
        for seq in self.sequences.values():
            for f in seq.frames:
                if not splits or f.split in splits:
                    yield seq, f


def _link(src: Path, dst: Path) -> None:
    """Hard link ``src`` at ``dst`` (replacing it); symlink or copy where links fail."""
    with contextlib.suppress(OSError):
        if dst.exists() and os.path.samefile(src, dst):
            return  # already linked (a re-run); rename() onto the same inode is a no-op
    # The temporary name must not end in .bin/.label: readers glob for those.
    tmp = dst.with_name(f".{dst.name}.tmp")
    with contextlib.suppress(FileNotFoundError):
        tmp.unlink()
    try:
        os.link(src, tmp)
    except OSError:
        try:
            os.symlink(src.resolve(), tmp)
        except OSError:
            shutil.copyfile(src, tmp)
    os.replace(tmp, dst)
    with contextlib.suppress(FileNotFoundError):
        tmp.unlink()


def sequence_folder_name(seq: SequenceRow) -> str:
    """Folder name of a sequence in the view: its id, zero-padded like SemanticKITTI's."""
    return f"{seq.id:02d}"


def materialize(
    db: Session,
    store: BlobStore,
    project_id: int,
    work_dir: Path,
    sequence_ids: list[int] | None = None,
) -> ProjectView:
    """Build (or refresh) the view of ``project_id`` under ``work_dir``; idempotent."""
    q = select(SequenceRow).where(SequenceRow.project_id == project_id).order_by(SequenceRow.id)
    if sequence_ids is not None:
        q = q.where(SequenceRow.id.in_(sequence_ids))
    view = ProjectView(root=work_dir)
    for seq in db.scalars(q).all():
        root = work_dir / "sequences" / sequence_folder_name(seq)
        vel, labels = root / "velodyne", root / "labels"
        if labels.exists():  # labels of frames that left D^l must disappear
            shutil.rmtree(labels)
        vel.mkdir(parents=True, exist_ok=True)
        labels.mkdir(parents=True, exist_ok=True)
        rows = db.scalars(
            select(FrameRow).where(FrameRow.sequence_id == seq.id).order_by(FrameRow.index)
        ).all()
        sv = SequenceView(seq.id, seq.name, root)
        for fr in rows:
            _link(store.path(fr.scan_blob), vel / f"{fr.name}.bin")
            if fr.split == Split.LABELED and fr.label_blob:
                _link(store.path(fr.label_blob), labels / f"{fr.name}.label")
            sv.frames.append(
                FrameInfo(
                    fr.id,
                    seq.id,
                    fr.index,
                    fr.name,
                    fr.split,
                    fr.review_status,
                    fr.label_blob,
                    fr.point_count,
                )
            )
        if rows:
            poses = np.asarray([fr.pose for fr in rows], dtype=np.float64).reshape(-1, 4, 4)
            write_poses(root / "poses.txt", poses)
            with contextlib.suppress(FileNotFoundError):
                (root / "calib.txt").unlink()
            times = [fr.time_s for fr in rows]
            if all(t is not None for t in times):  # the encoder's radius follows them
                # relative to the first scan, as SemanticKITTI's times.txt is
                t = np.asarray(times, dtype=np.float64)
                write_times(root / "times.txt", t - t[0])
            else:  # a frame without a time: the whole sequence counts frames
                with contextlib.suppress(FileNotFoundError):
                    (root / "times.txt").unlink()
        view.sequences[seq.id] = sv
    return view


def blob_path(store: BlobStore, blob_id: str | None) -> Path | None:
    """Filesystem path of a blob (a per-frame label/confidence override), or ``None``."""
    return None if blob_id is None else store.path(blob_id)
