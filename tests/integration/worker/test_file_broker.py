"""The embedded broker under concurrent producers and consumers in separate processes, as
``concord up`` runs them: every message arrives whole, exactly once."""

from __future__ import annotations

import multiprocessing as mp
from pathlib import Path
from queue import Empty
from typing import Any

import pytest
from kombu import Connection

from app.loop.enqueue import broker_transport, broker_transport_options, sender_for
from app.loop.file_broker import Transport
from app.settings import Settings
from worker.celery_app import make_celery

PRODUCERS, CONSUMERS, PER_PRODUCER = 2, 3, 150
# Large enough that writing one takes many write calls' worth of time next to a listdir.
PAYLOAD_BYTES = 256 * 1024
QUEUE = "q"


def _connection(settings: Settings, transport: str) -> Connection:
    return Connection(
        settings.broker_url,
        transport=transport,
        transport_options=broker_transport_options(settings),
    )


def _produce(settings: Settings, transport: str, producer: int) -> None:
    with _connection(settings, transport) as conn:
        q = conn.SimpleQueue(QUEUE)
        for i in range(PER_PRODUCER):
            q.put({"id": f"{producer}-{i}", "pad": "x" * PAYLOAD_BYTES})
        q.close()


def _consume(settings: Settings, transport: str, out: Any, done: Any) -> None:
    """Take messages and report each to ``out`` until ``done`` is set."""
    with _connection(settings, transport) as conn:
        q = conn.SimpleQueue(QUEUE)
        while not done.is_set():
            try:
                msg = q.get(timeout=0.05)
            except Empty:
                continue
            except Exception as exc:  # an empty or cut message fails to decode
                out.put(("error", type(exc).__name__))
                break
            body = msg.payload
            msg.ack()
            if len(body["pad"]) != PAYLOAD_BYTES:
                out.put(("error", "short payload"))
            out.put(("id", body["id"]))
        q.close()


def _run(settings: Settings, transport: str) -> tuple[list[str], list[str]]:
    """Ids taken by the consumers, and their errors, once all were taken or one failed."""
    ctx = mp.get_context("spawn")
    out, done = ctx.Queue(), ctx.Event()
    procs = [ctx.Process(target=_consume, args=(settings, transport, out, done))
             for _ in range(CONSUMERS)]  # fmt: skip
    procs += [ctx.Process(target=_produce, args=(settings, transport, p)) for p in range(PRODUCERS)]
    for p in procs:
        p.start()
    ids: list[str] = []
    errors: list[str] = []
    while len(ids) < PRODUCERS * PER_PRODUCER and not errors:
        try:
            kind, value = out.get(timeout=60)
        except Empty:
            break
        (ids if kind == "id" else errors).append(value)
    done.set()
    for p in procs:
        p.join(timeout=30)
        if p.is_alive():
            p.kill()
    # a duplicate delivery may still be in flight; collect what has arrived
    while not out.empty():
        kind, value = out.get()
        (ids if kind == "id" else errors).append(value)
    return ids, errors


@pytest.fixture
def settings(tmp_path: Path) -> Settings:
    return Settings(data_dir=tmp_path, broker_url="filesystem://")


def test_every_message_arrives_whole_and_exactly_once(settings: Settings) -> None:
    transport = broker_transport(settings)
    assert transport is not None
    ids, errors = _run(settings, transport)
    assert errors == []
    assert sorted(ids) == sorted(f"{p}-{i}" for p in range(PRODUCERS) for i in range(PER_PRODUCER))
    data = settings.broker_dir / "data"
    assert list(data.iterdir()) == []  # nothing half-written left behind
    assert list((settings.broker_dir / "processed").iterdir()) == []


def test_the_embedded_celery_app_and_producer_use_it(settings: Settings) -> None:
    for app in (make_celery(settings), sender_for(settings).app):  # the worker's, the API's
        with app.connection_for_write() as conn:
            assert isinstance(conn.transport, Transport)
    redis = Settings(data_dir=settings.data_dir, broker_url="redis://127.0.0.1:6379/0")
    assert settings.is_filesystem_broker and not redis.is_filesystem_broker
    assert broker_transport(redis) is None
    with make_celery(redis).connection_for_write() as conn:
        assert not isinstance(conn.transport, Transport)


BINDERS, ROUNDS = 8, 30


def _bind_each_round(settings: Settings, transport: str, me: int, barrier: Any) -> None:
    """Bind queue ``q<me>`` to a fresh exchange each round, all binders at once; in every
    other round also unbind it again, so that adds and removals race too."""
    with _connection(settings, transport) as conn:
        channel = conn.channel()
        for r in range(ROUNDS):
            channel.exchange_declare(f"ex{r}", "direct")
            channel.queue_declare(f"q{me}-{r}")
            barrier.wait(timeout=60)  # every binder creates round r's table together
            channel.queue_bind(f"q{me}-{r}", f"ex{r}", routing_key=f"q{me}")
            if r % 2:
                barrier.wait(timeout=60)
                if me % 2:
                    channel.queue_delete(f"q{me}-{r}")


def test_bindings_made_at_once_are_all_kept(settings: Settings) -> None:
    """Workers starting together on a fresh broker folder each bind their queue: no binding
    is lost and no table is left cut (kombu's own writer truncates a new table outside its
    lock, and here lost about one binding in 80 and corrupted tables)."""
    transport = broker_transport(settings)
    assert transport is not None
    ctx = mp.get_context("spawn")
    barrier = ctx.Barrier(BINDERS)
    procs = [ctx.Process(target=_bind_each_round, args=(settings, transport, me, barrier))
             for me in range(BINDERS)]  # fmt: skip
    for p in procs:
        p.start()
    for p in procs:
        p.join(timeout=120)
    assert [p.exitcode for p in procs] == [0] * BINDERS
    with _connection(settings, transport) as conn:
        channel = conn.channel()
        for r in range(ROUNDS):
            kept = sorted(b.queue for b in channel.get_table(f"ex{r}"))
            odd_removed = [f"q{me}-{r}" for me in range(BINDERS) if not (r % 2 and me % 2)]
            assert kept == sorted(odd_removed), f"exchange ex{r}"
    # the tables and their lock files only: no temporary file left behind
    control = settings.broker_dir / "control"
    names = {p.name for p in control.iterdir()}
    assert names == {f"ex{r}.exchange{s}" for r in range(ROUNDS) for s in ("", ".lock")}


def test_a_cut_table_from_kombus_writer_is_started_afresh(settings: Settings) -> None:
    """A broker folder whose table kombu's writer left cut (its bytes overwritten by a
    shorter table) does not fail every later bind: the next bind starts it afresh."""
    transport = broker_transport(settings)
    assert transport is not None
    control = settings.broker_dir / "control"
    control.mkdir(parents=True)
    (control / "ex.exchange").write_text('[["a", "", "a"]]"", "b"]]')
    with _connection(settings, transport) as conn:
        channel = conn.channel()
        channel.exchange_declare("ex", "direct")
        channel.queue_declare("a")
        channel.queue_bind("a", "ex", routing_key="a")
        assert channel.get_table("ex") == [("a", "", "a")]
        channel.queue_delete("a")
        assert channel.get_table("ex") == []
