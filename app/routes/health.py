"""``/healthz`` (process up), ``/readyz`` (database and broker reachable), ``/metrics``."""

from __future__ import annotations

import socket
from pathlib import Path
from urllib.parse import urlparse

from fastapi import APIRouter, Request, Response
from sqlalchemy import text

from app.db.session import get_engine
from app.problems import Problem
from app.schemas import Health, Ready
from app.settings import Settings

router = APIRouter(tags=["health"])
PROBE_TIMEOUT_S = 2.0


@router.get("/healthz", response_model=Health, summary="Process is up")
def healthz() -> Health:
    return Health(status="ok")


def check_database(url: str) -> str | None:
    """``None`` when a ``SELECT 1`` succeeds, else the reason."""
    try:
        with get_engine(url).connect() as conn:
            conn.execute(text("SELECT 1"))
    except Exception as exc:
        return f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
    return None


def check_broker(settings: Settings) -> str | None:
    """``None`` when the broker answers (Redis PING, TCP connect, or a writable folder)."""
    url = settings.broker_url
    scheme = urlparse(url).scheme
    try:
        if scheme in ("redis", "rediss"):
            import redis

            client = redis.Redis.from_url(
                url, socket_timeout=PROBE_TIMEOUT_S, socket_connect_timeout=PROBE_TIMEOUT_S
            )
            try:
                client.ping()
            finally:
                client.close()
        elif settings.is_filesystem_broker:
            d = Path(settings.broker_dir)
            d.mkdir(parents=True, exist_ok=True)
            probe = d / ".readyz"
            probe.write_bytes(b"")
            probe.unlink()
        else:
            parsed = urlparse(url)
            port = parsed.port or {"amqp": 5672, "amqps": 5671}.get(scheme, 0)
            with socket.create_connection((parsed.hostname or "localhost", port), PROBE_TIMEOUT_S):
                pass
    except Exception as exc:
        return f"{type(exc).__name__}: {exc}"
    return None


@router.get(
    "/readyz",
    response_model=Ready,
    summary="Database and broker reachable",
    responses={503: {"description": "A dependency is down; `failing` names which"}},
)
def readyz(request: Request) -> Ready:
    settings: Settings = request.app.state.settings
    checks = {"database": check_database(settings.database_url), "broker": check_broker(settings)}
    failing = [name for name, err in checks.items() if err]
    if failing:
        raise Problem(
            503,
            "not-ready",
            f"not ready: {', '.join(failing)} unreachable",
            failing=failing,
            checks={k: v or "ok" for k, v in checks.items()},
        )
    return Ready(status="ok", checks={k: "ok" for k in checks})


@router.get("/metrics", summary="Prometheus metrics", response_class=Response)
def metrics(request: Request) -> Response:
    body, content_type = request.app.state.metrics.render()
    return Response(body, media_type=content_type)
