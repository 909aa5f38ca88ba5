"""Fixtures for the worker tests: a REAL stack of uvicorn, Celery worker(s) and beat.

Isolation from other test runs on the same machine: a fresh PostgreSQL database (or an
SQLite file) per stack, unique queue names, and either a private ``redis-server`` we
start ourselves on a free port (faults tests restart it) or the shared one at a unique db
number, or the embedded filesystem broker in the stack's data directory.
"""

from __future__ import annotations

import contextlib
import shutil
import subprocess
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from bench.client import Api
from tests.support.servers import (
    CONCORD,
    REPO,
    create_key,
    free_port,
    postgres_database,
    service_env,
    sqlite_url,
    start_server,
    stop_process,
)

TINY = {"beams": 16, "columns": 256}
# Fast failure detection: heartbeats every 0.5 s, stale after 4 s, reconcile every 1 s.
FAST_ENV = {
    "CONCORD_HEARTBEAT_INTERVAL_S": "0.5",
    "CONCORD_RECONCILE_INTERVAL_S": "1",
    "CONCORD_RECONCILE_STALE_AFTER_S": "4",
    "CONCORD_RETRAIN_CHECK_INTERVAL_S": "2",
    "CONCORD_TRAIN_EPOCHS": "1",
    "CONCORD_TASK_RETRY_BACKOFF_S": "0.5",
    "CONCORD_DEVICE": "cpu",
    "CONCORD_LOG_LEVEL": "INFO",
}


@dataclass
class RedisServer:
    """A private redis-server (no persistence) on a free port."""

    port: int
    workdir: Path
    proc: subprocess.Popen[bytes] | None = None

    @property
    def url(self) -> str:
        return f"redis://127.0.0.1:{self.port}/0"

    def start(self) -> None:
        self.proc = subprocess.Popen(
            ["redis-server", "--port", str(self.port), "--bind", "127.0.0.1", "--save", "",
             "--appendonly", "no", "--dir", str(self.workdir)],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
        )  # fmt: skip
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            ok = subprocess.run(
                ["redis-cli", "-p", str(self.port), "ping"], capture_output=True, text=True
            )
            if ok.stdout.strip() == "PONG":
                return
            time.sleep(0.1)
        raise RuntimeError(f"redis-server on port {self.port} did not start")

    def stop(self) -> None:
        if self.proc is not None:
            stop_process(self.proc)
            self.proc = None

    def restart_empty(self) -> None:
        """Stop and start again with nothing in it (no persistence): every message is lost."""
        self.stop()
        self.start()


@dataclass
class Stack:
    """API server + worker(s) + beat sharing one database, broker and data dir."""

    data_dir: Path
    env: dict[str, str]
    base_url: str
    key: str
    workers: list[subprocess.Popen[bytes]] = field(default_factory=list)
    beat: subprocess.Popen[bytes] | None = None
    logs: list[Path] = field(default_factory=list)
    names: dict[int, str] = field(default_factory=dict)  # worker pid -> its node name

    def api(self) -> Api:
        return Api(self.base_url, self.key)

    def _spawn(self, args: list[str], name: str) -> subprocess.Popen[bytes]:
        log = self.data_dir / f"{name}-{uuid.uuid4().hex[:6]}.log"
        self.logs.append(log)
        with open(log, "wb") as fh:
            return subprocess.Popen(
                [CONCORD, *args], env=self.env, cwd=REPO, stdout=fh, stderr=subprocess.STDOUT,
                start_new_session=True,
            )  # fmt: skip

    def start_worker(self) -> subprocess.Popen[bytes]:
        queues = ",".join(
            self.env[f"CONCORD_QUEUE_{q}"] for q in ("TRAINING", "INFERENCE", "CONTROL")
        )
        name = f"w{uuid.uuid4().hex[:6]}"
        w = self._spawn(
            ["worker", "--queues", queues, "--name", name,
             "--concurrency", "1", "--loglevel", "info"],
            "worker",
        )  # fmt: skip
        self.workers.append(w)
        self.names[w.pid] = name
        return w

    def kill_worker(self, name: str) -> None:
        """SIGKILL the process group of worker ``name`` (its main process and pool child)."""
        import os
        import signal

        w = next(w for w in self.workers if self.names[w.pid] == name)
        os.killpg(w.pid, signal.SIGKILL)
        w.wait(10)
        self.workers.remove(w)

    def start_beat(self) -> None:
        self.beat = self._spawn(["beat", "--loglevel", "info"], "beat")

    def kill_workers(self) -> None:
        """SIGKILL every worker process group (main process and pool children)."""
        import os
        import signal

        for w in self.workers:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(w.pid, signal.SIGKILL)
            w.wait(10)
        self.workers.clear()

    def stop(self) -> None:
        for w in self.workers:
            stop_process(w)
        self.workers.clear()
        if self.beat is not None:
            stop_process(self.beat)
            self.beat = None

    def dump_logs(self) -> str:
        return "\n".join(
            f"--- {p.name}\n{p.read_text(errors='replace')[-4000:]}" for p in self.logs
        )


@contextlib.contextmanager
def stack(
    tmp: Path, database_url: str, broker_url: str, beat: bool = True, workers: int = 1,
    extra: dict[str, str] | None = None,
) -> Iterator[Stack]:  # fmt: skip
    """Start server (+ migrations), ``workers`` workers and beat; stop them all after."""
    uid = uuid.uuid4().hex[:8]
    env_extra = {
        **FAST_ENV,
        "CONCORD_BROKER_URL": broker_url,
        "CONCORD_QUEUE_TRAINING": f"training-{uid}",
        "CONCORD_QUEUE_INFERENCE": f"inference-{uid}",
        "CONCORD_QUEUE_CONTROL": f"control-{uid}",
        **(extra or {}),
    }
    data = tmp / "data"
    with start_server(data, database_url, env_extra) as server:
        key = create_key(server.env, "admin")
        env = service_env(data, database_url, {**env_extra})
        st = Stack(data, env, server.base_url, key, logs=[server.log_path])
        try:
            for _ in range(workers):
                st.start_worker()
            if beat:
                st.start_beat()
            yield st
        except BaseException:
            print(st.dump_logs())
            raise
        finally:
            st.stop()


@pytest.fixture
def private_redis(tmp_path: Path) -> Iterator[RedisServer]:
    if shutil.which("redis-server") is None:
        raise RuntimeError("redis-server is required for the worker tests")
    r = RedisServer(free_port(), tmp_path)
    r.start()
    try:
        yield r
    finally:
        r.stop()


@pytest.fixture
def pg_url() -> Iterator[str]:
    with postgres_database("concord_worker") as url:
        yield url


@pytest.fixture
def sqlite_db(tmp_path: Path) -> str:
    return sqlite_url(tmp_path)


def make_dataset(root: Path, spec: tuple[tuple[str, int, int], ...]) -> Path:
    """Synthetic sequences ``(name, frames, seed)`` at ``TINY`` size, as ``root/<name>``."""
    for seq, frames, seed in spec:
        out = root / f"d{seq}"
        subprocess.run(
            [CONCORD, "synth", str(out), "--sequences", "1", "--frames", str(frames),
             "--seed", str(seed), "--beams", str(TINY["beams"]), "--columns",
             str(TINY["columns"]), "--quiet"],
            check=True, cwd=REPO,
        )  # fmt: skip
        shutil.move(str(out / "sequences" / "00"), str(root / seq))
        shutil.rmtree(out)
    return root


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two tiny synthetic sequences: 00 (8 frames, training) and 01 (4 frames, validation)."""
    return make_dataset(tmp_path_factory.mktemp("synth"), (("00", 8, 1), ("01", 4, 2)))
