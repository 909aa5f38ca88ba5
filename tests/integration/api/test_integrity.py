"""``concord admin check``: a clean store passes; each invariant broken on purpose is
reported (exit 1), and ``--repair`` applies only the safe fixes (orphan blobs, stale
leases), both backends, through the real CLI against the server's database and store."""

from __future__ import annotations

import datetime as dt
import os
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import select, update

from app.db.labelsets import create_label_set, write_label_set_frame
from app.db.session import dispose_all, session_scope
from app.db.tables import FrameRow, Job, JobChunk, LabelSet, ReviewItem, SequenceRow
from app.enums import Split
from app.loop.review import PriorityWeights, review_stats, upsert_review_item
from app.storage import BlobStore
from models.sequence import Sequence
from tests.integration.api.archives import copy_sequence
from tests.integration.api.conftest import Api, add_pseudo_labels
from tests.support.servers import CONCORD, REPO


def admin_check(api: Api, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [CONCORD, "admin", "check", *args],
        env=api.server.env,
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )


@pytest.fixture(scope="module")
def world(api: Api, synth_seq: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, int]:
    pid = api.create_project("integrity")
    sid = api.upload(pid, copy_sequence(synth_seq, tmp_path_factory.mktemp("i") / "00"))["id"]
    _, items = add_pseudo_labels(api, pid, sid, synth_seq)
    return {"pid": pid, "sid": sid, "item0": items[0], "item2": items[2]}


def test_a_clean_store_passes(api: Api, world: dict[str, int], synth_seq: Path) -> None:
    # A newer pseudo-label of frame 3 (through the service's upsert) supersedes its first
    # item: the frame then has a superseded and an open item, which is consistent.
    store = BlobStore(api.server.storage_dir)
    with session_scope(api.server.database_url) as s:
        frame = s.scalars(
            select(FrameRow).where(FrameRow.sequence_id == world["sid"], FrameRow.index == 3)
        ).one()
        frame.split = Split.UNLABELED  # pseudo-labeled frames are in D^u
        labels = Sequence(synth_seq).labels(3)
        assert labels is not None
        n = len(labels)
        newer = create_label_set(s, world["pid"], "pseudo", params={"theta": 0.5})
        lsf = write_label_set_frame(
            s, store, newer.id, frame.id, labels, np.full(n, 0.9, np.float32),
            np.full(n, 2, np.uint8), theta=0.5, n_teachers=2,
        )  # fmt: skip
        conf, votes = np.full(n, 0.9, np.float32), np.full(n, 2, np.uint8)
        stats = review_stats(np.ones(n, np.int64), conf, votes, 2, 0.5, np.full(20, 0.05))
        item = upsert_review_item(
            s, world["pid"], frame.id, lsf.id, stats, PriorityWeights(), n_teachers=2
        )
        assert item is not None
        states = sorted(i.status for i in s.scalars(select(ReviewItem).where(
            ReviewItem.frame_id == frame.id)))  # fmt: skip
    dispose_all()
    assert states == ["open", "superseded"]
    out = admin_check(api, "--grace", "0")
    assert out.returncode == 0, out.stdout + out.stderr
    assert out.stdout.strip().splitlines()[-1].endswith(": 0 problems"), out.stdout


def test_each_broken_invariant_is_reported_and_the_safe_ones_repaired(
    api: Api, world: dict[str, int], synth_seq: Path
) -> None:
    store = BlobStore(api.server.storage_dir)
    sid = world["sid"]
    old = time.time() - 7200
    orphan = store.put_bytes(b"nobody refers to me")
    os.utime(store.path(orphan), (old, old))
    young = store.put_bytes(b"an upload in flight")  # inside the grace period: left alone
    exported = store.put_bytes(b"an export's zip")
    os.utime(store.path(exported), (old, old))
    # an export chunk's part: kept while its job runs, scratch once the job was cancelled
    live_part, dead_part = store.put_bytes(b"part of a running export"), store.put_bytes(b"x")
    for blob in (live_part, dead_part):
        os.utime(store.path(blob), (old, old))
    with session_scope(api.server.database_url) as s:
        frames = {
            f.index: f for f in s.scalars(select(FrameRow).where(FrameRow.sequence_id == sid))
        }
        store.path(frames[1].scan_blob).unlink()  # missing-blob
        assert frames[2].label_blob is not None
        label = store.path(frames[2].label_blob)
        label.write_bytes(bytes(label.stat().st_size))  # corrupt-blob, same size
        frames[3].point_count += 1  # frame-size (scan, label) and label-set-frame
        frames[0].review_status = "accepted"  # its item is open: review-state
        frames[5].review_status = "pending"  # no item at all: review-state
        s.execute(update(SequenceRow).where(SequenceRow.id == sid).values(frame_count=7))
        # (A second live item for a frame cannot be made: a unique index forbids it.)
        # A succeeded job whose label set lacks frames; an export job naming its blob
        job = Job(
            project_id=world["pid"], type="pseudo_label", status="succeeded", result={"frames": 6}
        )
        export = Job(
            project_id=world["pid"], type="export", status="succeeded", result={"blob": exported}
        )
        running = Job(project_id=world["pid"], type="export", status="running")
        cancelled = Job(project_id=world["pid"], type="export", status="cancelled")
        s.add_all([job, export, running, cancelled])
        s.flush()
        for owner, part in ((running, live_part), (cancelled, dead_part)):
            s.add(JobChunk(job_id=owner.id, index=0, frame_ids=[1], status="succeeded",
                           total=1, result={"part": part}))  # fmt: skip
        first_set = s.scalar(
            select(LabelSet.id).where(LabelSet.project_id == world["pid"]).order_by(LabelSet.id)
        )
        s.execute(update(LabelSet).where(LabelSet.id == first_set).values(job_id=job.id))
        past = dt.datetime.now(dt.UTC) - dt.timedelta(minutes=5)
        s.execute(
            update(ReviewItem)
            .where(ReviewItem.id == world["item2"])
            .values(status="claimed", claimed_by=None, lease_expires_at=past)
        )
    dispose_all()

    out = admin_check(api)
    assert out.returncode == 1, out.stdout + out.stderr
    lines = out.stdout.splitlines()
    expected = {
        "missing-blob": f"sequence {sid} frame 1",
        "corrupt-blob": f"sequence {sid} frame 2",
        "orphan-blob": orphan,
        "frame-size": f"sequence {sid} frame 3",
        "sequence-frames": f"sequence {sid}",
        "label-set-frame": f"label set {first_set} sequence {sid} frame 3",
        "label-set-incomplete": f"label set {first_set}",
        "stale-lease": f"review item {world['item2']}",
    }
    for kind, subject in expected.items():
        assert any(ln.startswith(f"{kind}: {subject}") for ln in lines), (kind, out.stdout)
    review = [ln for ln in lines if ln.startswith("review-state: ")]
    assert any("frame 0: review_status accepted" in ln for ln in review), out.stdout
    assert any("frame 5: review_status pending without items" in ln for ln in review), out.stdout
    assert young not in out.stdout and exported not in out.stdout
    assert live_part not in out.stdout and f"orphan-blob: {dead_part}" in out.stdout
    assert str(api.server.data_dir) not in out.stdout + out.stderr

    fixed = admin_check(api, "--repair")
    assert fixed.returncode == 1  # what needs a person is still there
    assert f"repaired orphan-blob: {orphan}" in fixed.stdout
    assert f"repaired stale-lease: review item {world['item2']}" in fixed.stdout
    assert not store.exists(orphan) and store.exists(young) and store.exists(exported)
    assert store.exists(live_part) and not store.exists(dead_part)
    with session_scope(api.server.database_url) as s:
        item = s.get(ReviewItem, world["item2"])
        assert item is not None and item.status == "open" and item.lease_expires_at is None
    dispose_all()
    again = admin_check(api)
    assert "orphan-blob" not in again.stdout and "stale-lease" not in again.stdout
    assert "missing-blob" in again.stdout and again.returncode == 1
