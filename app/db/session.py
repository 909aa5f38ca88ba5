"""One SQLAlchemy engine per process and URL, never shared across ``fork``.

SQLite (the embedded default) gets WAL journaling, a busy timeout, foreign keys and
``BEGIN IMMEDIATE`` transactions: a deferred transaction that reads and then writes can
fail instantly with SQLITE_BUSY under concurrent writers (the busy timeout does not apply
to that lock upgrade), so every transaction takes the write lock up front and waits.
"""

from __future__ import annotations

import contextlib
import os
import threading
from collections.abc import Callable, Iterator
from enum import Enum
from pathlib import Path
from typing import Any

from psycopg.rows import dict_row
from sqlalchemy import create_engine, event
from sqlalchemy.engine import Engine, make_url
from sqlalchemy.orm import Session, sessionmaker
from sqlalchemy.sql.elements import ClauseElement

SQLITE_BUSY_TIMEOUT_MS = 30_000
# Connections per process and server database (opened as needed, then kept).
POOL_SIZE = 15

_lock = threading.Lock()
_engines: dict[tuple[int, str], Engine] = {}
_factories: dict[tuple[int, str], sessionmaker[Session]] = {}


def _drop_inherited() -> None:
    # In a forked child the parent's pooled connections must not be used or closed
    # (that would break the parent's sockets): forget them without closing.
    for engine in _engines.values():
        engine.dispose(close=False)
    _engines.clear()
    _factories.clear()


os.register_at_fork(after_in_child=_drop_inherited)


def _configure_sqlite(engine: Engine) -> None:
    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_conn: Any, _record: Any) -> None:
        dbapi_conn.isolation_level = None  # we emit BEGIN ourselves (below)
        cur = dbapi_conn.cursor()
        cur.execute(f"PRAGMA busy_timeout = {SQLITE_BUSY_TIMEOUT_MS}")
        cur.execute("PRAGMA journal_mode = WAL")
        cur.execute("PRAGMA synchronous = NORMAL")
        cur.execute("PRAGMA foreign_keys = ON")
        cur.close()

    @event.listens_for(engine, "begin")
    def _on_begin(conn: Any) -> None:
        conn.exec_driver_sql("BEGIN IMMEDIATE")


def create_db_engine(url: str) -> Engine:
    """A new engine for ``url`` (prefer :func:`get_engine`, which caches one per process)."""
    u = make_url(url)
    if u.get_backend_name() == "sqlite":
        if u.database and u.database != ":memory:":
            Path(u.database).parent.mkdir(parents=True, exist_ok=True)
        engine = create_engine(url, connect_args={"check_same_thread": False, "timeout": 30})
        _configure_sqlite(engine)
        return engine
    if u.drivername in ("postgresql", "postgres"):
        # Production driver is psycopg 3; a bare postgresql:// URL would pick psycopg2.
        u = u.set(drivername="postgresql+psycopg")
    # 15 connections kept, none opened and closed past them: with many concurrent requests
    # an overflow connection is closed as soon as it is returned and opened again for the
    # next, and each new PostgreSQL backend costs milliseconds of CPU (fork, catalog caches).
    return create_engine(u, pool_pre_ping=True, pool_size=POOL_SIZE, max_overflow=0)


def get_engine(url: str) -> Engine:
    """The engine of this process for ``url`` (created on first use)."""
    key = (os.getpid(), url)
    with _lock:
        engine = _engines.get(key)
        if engine is None:
            engine = _engines[key] = create_db_engine(url)
        return engine


def get_sessionmaker(url: str) -> sessionmaker[Session]:
    """Session factory bound to this process's engine for ``url``."""
    key = (os.getpid(), url)
    with _lock:
        factory = _factories.get(key)
    if factory is None:
        factory = sessionmaker(bind=get_engine(url), expire_on_commit=False)
        with _lock:
            _factories[key] = factory
    return factory


@contextlib.contextmanager
def session_scope(url: str) -> Iterator[Session]:
    """A session that commits on clean exit and rolls back on error."""
    session = get_sessionmaker(url)()
    try:
        yield session
        session.commit()
    except BaseException:
        session.rollback()
        raise
    finally:
        session.close()


_compiled: dict[str, tuple[str, dict[str, Any]]] = {}


def first_precompiled(
    session: Session, name: str, build: Callable[[], ClauseElement], params: dict[str, Any]
) -> dict[str, Any] | None:
    """The first row (column name -> value) of the statement ``build()`` makes, run with
    ``params`` on PostgreSQL in the session's transaction; ``None`` when there is none.

    For statements every request runs. The statement is compiled once per process under
    ``name`` (the SQL text in the driver's paramstyle and the constants it binds, enums as
    their values) and goes to the psycopg cursor directly: building and compiling a
    SQLAlchemy statement, even one from its compiled cache, and setting up its result
    cost far more CPU than a short statement takes in PostgreSQL. The values are the
    driver's (psycopg decodes JSON and timestamps itself). Bound parameters need
    placeholder values for an ``IN`` list to compile.
    """
    dialect = session.get_bind().dialect
    if dialect.name != "postgresql" or dialect.driver != "psycopg":
        raise ValueError("first_precompiled is for PostgreSQL sessions on psycopg")
    if name not in _compiled:
        c = build().compile(dialect=dialect, compile_kwargs={"render_postcompile": True})
        consts = {k: v.value if isinstance(v, Enum) else v for k, v in c.params.items()}
        _compiled[name] = (str(c), consts)
    sql, consts = _compiled[name]
    conn: Any = session.connection().connection.driver_connection
    with conn.cursor(row_factory=dict_row) as cur:
        cur.execute(sql, {**consts, **params})
        row: dict[str, Any] | None = cur.fetchone()
        return row


def dispose_all() -> None:
    """Close every engine of this process (tests, shutdown)."""
    with _lock:
        for engine in _engines.values():
            engine.dispose()
        _engines.clear()
        _factories.clear()
