"""One live review item per frame, on SQLite and a real PostgreSQL: a frame pseudo-labeled
again supersedes its older label set's undecided item (claimed or not), a decision on the
superseded item is a 409 naming the new one, and the partial unique index refuses a
second live item even when two writers race."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.db.migrate import upgrade
from app.db.session import dispose_all, session_scope
from app.db.tables import FrameRow, LabelSet, LabelSetFrame, Project, ReviewItem
from app.enums import Decision, ReviewItemStatus
from app.loop import review
from app.loop.errors import ConflictError
from app.storage import BlobStore
from tests.support.servers import postgres_database, sqlite_url
from tests.unit.service.test_loop_decisions import POINTS, _frames, _key, _project

STATS = review.FrameStats(0.5, 0.2, 0.1, 0.8, POINTS)


@pytest.fixture(params=["sqlite", "postgres"])
def db_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    if request.param == "sqlite":
        url = sqlite_url(tmp_path)
        upgrade(url)
        yield url
    else:
        with postgres_database("concord_review") as url:
            upgrade(url)
            yield url
            dispose_all()
    dispose_all()


def _label_set_frame(db: Session, store: BlobStore, project: Project, frame: FrameRow) -> int:
    ls = LabelSet(project_id=project.id, kind="pseudo", params={"n_teachers": 2})
    db.add(ls)
    db.flush()
    labels = store.put_bytes(np.full(POINTS, 40, "<u4").tobytes())
    lsf = LabelSetFrame(label_set_id=ls.id, frame_id=frame.id, label_blob=labels)
    db.add(lsf)
    db.flush()
    return int(lsf.id)


def _upsert(db: Session, project_id: int, frame_id: int, lsf: int) -> ReviewItem | None:
    w = review.PriorityWeights()
    return review.upsert_review_item(db, project_id, frame_id, lsf, STATS, w, 2)


def _setup(url: str, store: BlobStore) -> tuple[int, int, int, int, int]:
    """A project with one frame, a first label set's item claimed by alice, and a second
    label set's frame not yet upserted: (project, frame, first item, second lsf, alice)."""
    with session_scope(url) as db:
        p = _project(db)
        frame = _frames(db, store, p, 1)[0]
        first = _upsert(db, p.id, frame.id, _label_set_frame(db, store, p, frame))
        assert first is not None
        alice = _key(db)
        review.claim(db, first, alice, lease_s=600)
        second = _label_set_frame(db, store, p, frame)
        return p.id, frame.id, first.id, second, alice


def _live(url: str, frame_id: int) -> list[int]:
    with session_scope(url) as db:
        return list(
            db.scalars(
                select(ReviewItem.id).where(
                    ReviewItem.frame_id == frame_id,
                    ReviewItem.status.in_(("open", "claimed")),
                )
            )
        )


def test_a_new_label_set_supersedes_the_claimed_item_and_its_decision_is_a_409(
    db_url: str, tmp_path: Path
) -> None:
    store = BlobStore(tmp_path / "blobs")
    pid, fid, first_id, second_lsf, alice = _setup(db_url, store)
    with session_scope(db_url) as db:
        second = _upsert(db, pid, fid, second_lsf)
        assert second is not None
        second_id = second.id
    assert _live(db_url, fid) == [second_id]
    # the partial unique index itself refuses a second live item of the frame
    with pytest.raises(IntegrityError), session_scope(db_url) as db:
        p, frame = db.get(Project, pid), db.get(FrameRow, fid)
        assert p is not None and frame is not None
        third = _label_set_frame(db, store, p, frame)
        db.add(ReviewItem(project_id=pid, frame_id=fid, label_set_frame_id=third, priority=0))
        db.flush()
    with session_scope(db_url) as db:
        old = db.get(ReviewItem, first_id, with_for_update=True)
        assert old is not None
        assert old.status == ReviewItemStatus.SUPERSEDED and old.claimed_by is None
        for attempt in (
            lambda: review.decide(db, store, old, Decision.ACCEPT, alice),
            lambda: review.claim(db, old, alice, lease_s=60),
        ):
            with pytest.raises(ConflictError, match="superseded") as err:
                attempt()
            assert err.value.http_status == 409 and err.value.code == "superseded"
            assert err.value.extra == {"superseded_by": second_id}
        frame = db.get(FrameRow, fid)
        assert frame is not None and frame.review_status == "pending"
        new = db.get(ReviewItem, second_id)
        assert new is not None
        review.decide(db, store, new, Decision.ACCEPT, alice)


def _in_thread(fn: object) -> tuple[threading.Thread, list[object]]:
    out: list[object] = []

    def run() -> None:
        try:
            out.append(fn())  # type: ignore[operator]
        except Exception as exc:  # the main thread asserts on it
            out.append(exc)

    t = threading.Thread(target=run)
    t.start()
    return t, out


def test_a_decision_racing_a_new_label_set_leaves_one_consistent_frame(
    db_url: str, tmp_path: Path
) -> None:
    """The reviewer holds the old item's lock and accepts while the new label set is being
    written: the upsert waits, then finds the frame labeled and opens nothing."""
    store = BlobStore(tmp_path / "blobs")
    pid, fid, first_id, second_lsf, alice = _setup(db_url, store)

    def upsert() -> ReviewItem | None:
        with session_scope(db_url) as db2:
            return _upsert(db2, pid, fid, second_lsf)

    with session_scope(db_url) as db:
        old = db.get(ReviewItem, first_id, with_for_update=True)
        assert old is not None
        review.decide(db, store, old, Decision.ACCEPT, alice)
        db.flush()
        t, out = _in_thread(upsert)
        time.sleep(0.5)  # the upsert is now waiting on the decision's locks
        assert t.is_alive()
    t.join(30)
    assert out == [None]
    assert _live(db_url, fid) == []
    with session_scope(db_url) as db:
        frame = db.get(FrameRow, fid)
        assert frame is not None and (frame.split, frame.review_status) == ("labeled", "accepted")


def test_two_label_sets_racing_for_one_frame_leave_one_live_item(
    db_url: str, tmp_path: Path
) -> None:
    store = BlobStore(tmp_path / "blobs")
    with session_scope(db_url) as db:
        p = _project(db)
        frame = _frames(db, store, p, 1)[0]
        pid, fid = p.id, frame.id
        a, b = (_label_set_frame(db, store, p, frame) for _ in range(2))

    def upsert_b() -> int | None:
        with session_scope(db_url) as db2:
            item = _upsert(db2, pid, fid, b)
            return None if item is None else item.id

    with session_scope(db_url) as db:
        item_a = _upsert(db, pid, fid, a)
        assert item_a is not None
        t, out = _in_thread(upsert_b)  # waits on a's uncommitted index entry (or lock)
        time.sleep(0.5)
    t.join(30)
    assert len(out) == 1 and isinstance(out[0], int), out
    assert _live(db_url, fid) == [out[0]]
    with session_scope(db_url) as db:
        statuses = db.execute(
            select(ReviewItem.label_set_frame_id, ReviewItem.status).where(
                ReviewItem.frame_id == fid
            )
        ).all()
        assert sorted(statuses) == sorted([(a, "superseded"), (b, "open")])
        assert db.scalar(select(func.count()).select_from(ReviewItem)) == 2
