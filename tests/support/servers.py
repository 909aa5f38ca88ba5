"""Reusable helpers for integration tests against real services.

* :func:`postgres_database` creates a uniquely named PostgreSQL database (trust auth on
  127.0.0.1:5432) and drops it afterwards; :func:`sqlite_url` gives an SQLite URL in a dir.
* :func:`start_server` runs a REAL ``concord serve`` (uvicorn) subprocess on a free port with
  ``CONCORD_*`` env and waits for ``/healthz``; :func:`create_key` runs
  ``concord admin create-key`` and returns the printed key.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import psycopg

PG_ADMIN_DSN = os.environ.get(
    "CONCORD_TEST_PG_DSN", "host=127.0.0.1 port=5432 user=postgres dbname=test"
)
PG_URL_BASE = os.environ.get("CONCORD_TEST_PG_URL", "postgresql+psycopg://postgres@127.0.0.1:5432")
REDIS_URL = os.environ.get("CONCORD_TEST_REDIS_URL", "redis://127.0.0.1:6379")
BIN = Path(sys.executable).parent
CONCORD = str(BIN / "concord")
REPO = Path(__file__).resolve().parents[2]


def free_port() -> int:
    """A TCP port that was free a moment ago on 127.0.0.1."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def unique_name(prefix: str = "concord_test") -> str:
    return f"{prefix}_{os.getpid()}_{uuid.uuid4().hex[:10]}"


@contextlib.contextmanager
def postgres_database(prefix: str = "concord_test") -> Iterator[str]:
    """Create a fresh PostgreSQL database; yields its SQLAlchemy URL; drops it on exit."""
    name = unique_name(prefix)
    with psycopg.connect(PG_ADMIN_DSN, autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    try:
        yield f"{PG_URL_BASE}/{name}"
    finally:
        with psycopg.connect(PG_ADMIN_DSN, autocommit=True) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


def sqlite_url(directory: str | Path) -> str:
    """An SQLite URL for a database file in ``directory``."""
    return f"sqlite:///{Path(directory).resolve() / 'concord.db'}"


@dataclass
class ServerHandle:
    """A running ``concord serve`` process."""

    base_url: str
    env: dict[str, str]
    data_dir: Path
    database_url: str
    process: subprocess.Popen[bytes]
    log_path: Path
    keys: dict[str, str] = field(default_factory=dict)

    @property
    def storage_dir(self) -> Path:
        return Path(self.env["CONCORD_STORAGE_DIR"])

    def client(self, key: str | None = None, timeout: float = 60.0) -> httpx.Client:
        headers = {"X-API-Key": key} if key else {}
        return httpx.Client(base_url=self.base_url, headers=headers, timeout=timeout)

    def log(self) -> str:
        return self.log_path.read_text("utf-8", errors="replace")


def service_env(
    data_dir: Path, database_url: str, extra: Mapping[str, str] | None = None
) -> dict[str, str]:
    """Environment for a service process: inherited env minus other CONCORD_*, plus ours."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("CONCORD_")}
    env.update(
        {
            "CONCORD_DATA_DIR": str(data_dir),
            "CONCORD_DATABASE_URL": database_url,
            "CONCORD_STORAGE_DIR": str(data_dir / "blobs"),
            "CONCORD_LOG_LEVEL": "WARNING",
            "CONCORD_TORCH_THREADS": "1",
            "PYTHONUNBUFFERED": "1",
        }
    )
    env.update(extra or {})
    return env


def wait_http(url: str, proc: subprocess.Popen[bytes] | None, timeout_s: float = 60.0) -> None:
    """Poll ``url`` until it answers 200; raises if ``proc`` dies or time runs out."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"server exited with {proc.returncode} before {url} answered")
        with contextlib.suppress(httpx.HTTPError):
            if httpx.get(url, timeout=2.0).status_code == 200:
                return
        time.sleep(0.1)
    raise TimeoutError(f"{url} did not answer within {timeout_s} s")


def stop_process(proc: subprocess.Popen[bytes], timeout_s: float = 15.0) -> None:
    """SIGTERM, then SIGKILL if it does not exit in time (only this process group)."""
    if proc.poll() is not None:
        return
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGTERM)
    try:
        proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout_s)


@contextlib.contextmanager
def start_server(
    data_dir: str | Path,
    database_url: str,
    extra_env: Mapping[str, str] | None = None,
    args: tuple[str, ...] = (),
) -> Iterator[ServerHandle]:
    """Run ``concord serve`` (migrations run at start) on a free port until the block exits.

    ``args`` are extra ``concord serve`` options (e.g. ``("--no-migrate",)``).
    """
    data = Path(data_dir)
    data.mkdir(parents=True, exist_ok=True)
    port = free_port()
    env = service_env(data, database_url, {"CONCORD_PORT": str(port), **(extra_env or {})})
    log_path = data / f"server-{port}.log"
    with open(log_path, "wb") as log:
        proc = subprocess.Popen(
            [CONCORD, "serve", "--host", "127.0.0.1", "--port", str(port), *args],
            env=env,
            cwd=REPO,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,  # own process group: stop_process kills exactly this tree
        )
    handle = ServerHandle(f"http://127.0.0.1:{port}", env, data, database_url, proc, log_path)
    try:
        try:
            wait_http(f"{handle.base_url}/healthz", proc)
        except Exception as exc:
            raise RuntimeError(f"{exc}\n--- server log ---\n{handle.log()}") from exc
        yield handle
    finally:
        stop_process(proc)


def create_key(env: Mapping[str, str], role: str = "admin", project: int | None = None) -> str:
    """Run ``concord admin create-key`` with ``env``; returns the printed key."""
    cmd = [CONCORD, "admin", "create-key", "--role", role]
    if project is not None:
        cmd += ["--project", str(project)]
    out = subprocess.run(cmd, env=dict(env), cwd=REPO, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise RuntimeError(f"create-key failed ({out.returncode}): {out.stderr.strip()}")
    return out.stdout.strip().splitlines()[-1]
