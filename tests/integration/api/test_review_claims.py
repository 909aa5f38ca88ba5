"""Review claims and the review queue over HTTP, on both backends.

The claim is one statement on PostgreSQL (the claim, its audit row and the response's
frame columns) and the ORM path on SQLite; the queue walks open and claimed items apart
and merges them. Both must answer what the leases mean: one winner among concurrent
claimants, a live lease hides an item from others and refuses their claim, an expired one
does not, a scoped key sees only its project, decided items are gone.
"""

from __future__ import annotations

import datetime as dt
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import httpx
from sqlalchemy import select, update

from app.db.session import dispose_all, session_scope
from app.db.tables import AuditLog, ReviewItem, utcnow
from tests.integration.api.conftest import Api, add_pseudo_labels, assert_problem


def _setup(api: Api, synth_seq: Path, name: str) -> tuple[int, int, list[int]]:
    pid = api.create_project(name)
    sid = int(api.upload(pid, synth_seq)["id"])
    _, items = add_pseudo_labels(api, pid, sid, synth_seq)
    return pid, sid, items


def _claims_of(api: Api, item_id: int) -> list[int | None]:
    with session_scope(api.server.database_url) as s:
        q = select(AuditLog.actor_key_id).where(
            AuditLog.action == "review.claim", AuditLog.target_id == str(item_id)
        )
        out = list(s.scalars(q))
    dispose_all()
    return out


def _queue(c: httpx.Client, pid: int, **params: Any) -> list[dict[str, Any]]:
    items: list[dict[str, Any]] = []
    cursor = None
    while True:
        q = {**params, **({"cursor": cursor} if cursor else {})}
        r = c.get(f"/api/v1/projects/{pid}/review-queue", params=q)
        assert r.status_code == 200, r.text
        body = r.json()
        items += body["items"]
        cursor = body["next_cursor"]
        if cursor is None:
            return items


def test_a_claim_answers_the_item_audits_it_and_one_of_many_claimants_wins(
    api: Api, synth_seq: Path
) -> None:
    pid, sid, items = _setup(api, synth_seq, "claims")
    alice, bob = api.key("annotator", pid), api.key("annotator", pid)
    first = items[0]
    with api.client(alice) as c:
        r = c.post(f"/api/v1/review-items/{first}/claim")
        assert r.status_code == 200, r.text
        got = r.json()
        with api.client() as admin:
            same = admin.get(f"/api/v1/review-items/{first}").json()
        # the claim's answer is the item as a read shows it (the frame's columns included)
        assert got == same
        assert got["status"] == "claimed" and got["sequence_id"] == sid
        assert got["frame_index"] == 0 and got["label_set_id"] > 0
        assert got["links"]["scan"] == f"/api/v1/review-items/{first}/scan"
        until = dt.datetime.fromisoformat(got["lease_expires_at"])
        assert until > utcnow() + dt.timedelta(seconds=500)  # CONCORD_REVIEW_LEASE_S: 600
        # re-claiming one's own item extends the lease
        again = c.post(f"/api/v1/review-items/{first}/claim").json()
        assert dt.datetime.fromisoformat(again["lease_expires_at"]) >= until
    with api.client(bob) as c:
        assert_problem(c.post(f"/api/v1/review-items/{first}/claim"), 409, mentions="claimed")
        # a live lease of another reviewer hides the item from bob's queue, not alice's
        assert first not in {it["id"] for it in _queue(c, pid)}
    with api.client(alice) as c:
        assert first in {it["id"] for it in _queue(c, pid)}
    assert len(_claims_of(api, first)) == 2  # alice twice; bob's refusal wrote nothing

    # 16 clients, 8 keys, one item: exactly one 200, every other answer a 409
    keys = [api.key("annotator", pid) for _ in range(8)]
    target = items[1]

    def attempt(key: str) -> tuple[str, int]:
        with api.client(key) as c:
            return key, c.post(f"/api/v1/review-items/{target}/claim").status_code

    with ThreadPoolExecutor(16) as pool:
        results = list(pool.map(attempt, keys + keys))
    assert {code for _, code in results} <= {200, 409}, results
    # the winner's second request may re-claim its own item; no other key gets a 200
    assert len({key for key, code in results if code == 200}) == 1, results
    winners = set(_claims_of(api, target))
    assert len(winners) == 1
    with api.client() as admin:
        holder = admin.get(f"/api/v1/review-items/{target}").json()["claimed_by"]
    assert winners == {holder}


def test_expired_leases_scoped_keys_and_decided_items(api: Api, synth_seq: Path) -> None:
    pid, _, items = _setup(api, synth_seq, "leases")
    other = api.create_project("other")
    alice, bob = api.key("annotator", pid), api.key("annotator", pid)
    stranger = api.key("annotator", other)
    item = items[2]
    with api.client(alice) as c:
        r = c.post(f"/api/v1/review-items/{item}/claim")
        assert r.status_code == 200
        alice_id = r.json()["claimed_by"]
    with api.client(stranger) as c:  # another project's key: 404, not 409
        assert_problem(c.post(f"/api/v1/review-items/{item}/claim"), 404, mentions="review item")
        assert_problem(c.post("/api/v1/review-items/999999/claim"), 404)
    with session_scope(api.server.database_url) as s:
        s.execute(
            update(ReviewItem)
            .where(ReviewItem.id == item)
            .values(lease_expires_at=utcnow() - dt.timedelta(seconds=1))
        )
    dispose_all()
    with api.client(bob) as c:
        assert item in {it["id"] for it in _queue(c, pid)}  # the lease ran out
        r = c.post(f"/api/v1/review-items/{item}/claim")
        assert r.status_code == 200, r.text
        taken = r.json()
        assert taken["status"] == "claimed" and taken["claimed_by"] not in (None, alice_id)
        assert c.post(f"/api/v1/review-items/{item}/accept").status_code == 200
        assert_problem(c.post(f"/api/v1/review-items/{item}/claim"), 409, mentions="decided")
        assert item not in {it["id"] for it in _queue(c, pid)}
    with api.client(alice) as c:
        assert_problem(c.post(f"/api/v1/review-items/{item}/claim"), 409)
    assert len(_claims_of(api, item)) == 2  # alice's and bob's


def test_the_queue_pages_in_priority_order_over_open_and_claimed_items(
    api: Api, synth_seq: Path
) -> None:
    pid, _, items = _setup(api, synth_seq, "queue")
    alice = api.key("annotator", pid)
    # equal priorities on two items: the id breaks the tie, across a page boundary too
    with session_scope(api.server.database_url) as s:
        s.execute(update(ReviewItem).where(ReviewItem.id.in_(items[:2])).values(priority=0.25))
    dispose_all()
    with api.client(alice) as c:
        assert c.post(f"/api/v1/review-items/{items[3]}/claim").status_code == 200
        assert c.post(f"/api/v1/review-items/{items[0]}/claim").status_code == 200
        for limit in (1, 2, 3, 50):
            got = _queue(c, pid, limit=limit)
            keys = [(-it["priority"], it["id"]) for it in got]
            assert keys == sorted(keys) and len(got) == 4, (limit, keys)
            assert {it["status"] for it in got} == {"open", "claimed"}
    with api.client() as admin:  # alice's two live leases hide her items from the admin
        assert {it["id"] for it in _queue(admin, pid, limit=1)} == {items[1], items[2]}
