"""FastAPI dependencies: settings, DB session, blob store, the authenticated principal."""

from __future__ import annotations

from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Annotated

import anyio
from fastapi import Depends, Path, Request
from fastapi.concurrency import run_in_threadpool
from sqlalchemy.orm import Session

from app.auth import Principal, authenticate
from app.db.session import get_sessionmaker
from app.metrics import Metrics
from app.problems import Problem
from app.schemas import MAX_ID
from app.settings import Settings
from app.storage import BlobStore


# The trivial dependencies are coroutines: a plain function would cost each request a
# hop to the thread pool and back.
async def get_settings_dep(request: Request) -> Settings:
    settings: Settings = request.app.state.settings
    return settings


async def get_store(request: Request) -> BlobStore:
    store: BlobStore = request.app.state.store
    return store


async def get_metrics(request: Request) -> Metrics:
    metrics: Metrics = request.app.state.metrics
    return metrics


async def get_session(request: Request) -> AsyncIterator[Session]:
    """A session per request; committed when the handler returns, rolled back on error.

    A coroutine: making the session touches no database (nor does anything block), and
    its end (commit or rollback, close) is one hop to the thread pool, where a plain
    generator would cost two. The end is shielded, so a cancelled request (a client that
    went away) still returns its connection to the pool.
    """
    # Looked up per call (cached per process id), so a forked server never reuses an engine.
    session = get_sessionmaker(request.app.state.settings.database_url)()
    ok = False
    try:
        yield session
        ok = True
    finally:
        with anyio.CancelScope(shield=True):
            await run_in_threadpool(_end_session, session, ok)


def _end_session(session: Session, commit: bool) -> None:
    """What :func:`app.db.session.session_scope` does when its block ends."""
    try:
        if commit:
            session.commit()
        else:
            session.rollback()
    except BaseException:
        session.rollback()
        raise
    finally:
        session.close()


# scope="function": commit before the response is sent, so a client that got a 2xx always
# reads its own write (the default "request" scope would commit after sending).
SessionDep = Annotated[Session, Depends(get_session, scope="function")]
StoreDep = Annotated[BlobStore, Depends(get_store)]
SettingsDep = Annotated[Settings, Depends(get_settings_dep)]
MetricsDep = Annotated[Metrics, Depends(get_metrics)]


def authenticated(request: Request, session: Session, role: str = "annotator") -> Principal:
    """The caller of this request, from the API key header, holding ``role`` (admin
    implies annotator): 401 when the key is missing or invalid, 403 without the role."""
    header = request.app.state.settings.api_key_header
    key = request.headers.get(header)
    challenge = {"WWW-Authenticate": f'ApiKey header="{header}"'}
    if not key:
        raise Problem(401, "unauthenticated", f"missing API key header {header}", headers=challenge)
    principal = authenticate(session, key)
    if session.get_bind().dialect.name == "sqlite":
        # End the lookup's transaction now: on SQLite it holds the write lock (BEGIN
        # IMMEDIATE). Elsewhere the request goes on in it, on the same connection.
        session.commit()
    if principal is None:
        raise Problem(401, "unauthenticated", "invalid or revoked API key", headers=challenge)
    if not principal.has_role(role):
        raise Problem(403, "forbidden", f"this action needs the {role} role")
    return principal


def get_principal(request: Request, session: SessionDep) -> Principal:
    """The caller of this request (any role); see :func:`authenticated`."""
    return authenticated(request, session)


def require(role: str) -> Callable[[Principal], Awaitable[Principal]]:
    """Dependency factory: the caller must hold ``role`` (admin implies annotator); else 403."""

    async def _check(principal: Annotated[Principal, Depends(get_principal)]) -> Principal:
        if not principal.has_role(role):
            raise Problem(403, "forbidden", f"this action needs the {role} role")
        return principal

    return _check


Annotator = Annotated[Principal, Depends(require("annotator"))]
Admin = Annotated[Principal, Depends(require("admin"))]

ProjectId = Annotated[int, Path(ge=1, le=MAX_ID, description="Project id")]
SequenceId = Annotated[int, Path(ge=1, le=MAX_ID, description="Sequence id")]
FrameIndex = Annotated[int, Path(ge=0, le=MAX_ID, description="Frame index within the sequence")]
ModelId = Annotated[int, Path(ge=1, le=MAX_ID, description="Model version id")]
