"""``concord up`` starts the API, three workers and beat on embedded defaults; Ctrl-C stops
all, and none outlives a killed ``up``."""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from tests.support.servers import CONCORD, REPO, free_port, service_env, sqlite_url, wait_http

pytestmark = pytest.mark.slow


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie is dead for our purposes.
    stat = Path(f"/proc/{pid}/stat")
    return stat.exists() and stat.read_text().split(")")[-1].split()[0] != "Z"


def _start_up(tmp_path: Path, port: int) -> subprocess.Popen[bytes]:
    env = service_env(tmp_path, sqlite_url(tmp_path), {"CONCORD_PORT": str(port)})
    env.pop("CONCORD_DATABASE_URL")  # the embedded default: <data_dir>/concord.db
    env.pop("CONCORD_STORAGE_DIR")
    with open(tmp_path / "up.err", "wb") as fh:
        return subprocess.Popen(
            [CONCORD, "up"], env=env, cwd=REPO, stdout=fh, stderr=fh, start_new_session=True
        )


def _children(tmp_path: Path, up: subprocess.Popen[bytes], port: int) -> dict[str, int]:
    """Name -> pid of every part ``up`` reports started, once the API answers."""
    wait_http(f"http://127.0.0.1:{port}/healthz", up, timeout_s=90)
    pattern = r"started (\S+) \(pid (\d+)\)"
    deadline = time.monotonic() + 60
    pids: dict[str, int] = {}
    while len(pids) < 5 and time.monotonic() < deadline:
        pids = {m[0]: int(m[1]) for m in re.findall(pattern, (tmp_path / "up.err").read_text())}
        time.sleep(0.2)
    assert set(pids) == {"api", "worker-training", "worker-inference", "worker-control", "beat"}
    return pids


def _kill_all(up: subprocess.Popen[bytes], pids: dict[str, int]) -> None:
    """Cleanup after a failed assertion: each child runs in its own process group."""
    if up.poll() is None:
        os.killpg(up.pid, signal.SIGKILL)
        up.wait()
    for pid in pids.values():
        with contextlib.suppress(ProcessLookupError):
            os.killpg(pid, signal.SIGKILL)


@contextlib.contextmanager
def _running_up(tmp_path: Path) -> Iterator[tuple[subprocess.Popen[bytes], int, dict[str, int]]]:
    """``up`` with its children booted: ``(up, port, name -> pid)``; killed afterwards."""
    port = free_port()
    up = _start_up(tmp_path, port)
    pids: dict[str, int] = {}
    try:
        pids.update(_children(tmp_path, up, port))
        yield up, port, pids
    finally:
        _kill_all(up, pids)


def _wait_gone(pids: dict[str, int], timeout_s: float) -> list[str]:
    deadline = time.monotonic() + timeout_s
    while any(_alive(p) for p in pids.values()) and time.monotonic() < deadline:
        time.sleep(0.2)
    return [n for n, p in pids.items() if _alive(p)]


def test_up_runs_everything_and_stops_cleanly_on_ctrl_c(tmp_path: Path) -> None:
    with _running_up(tmp_path) as (up, port, pids):
        assert (tmp_path / "concord.db").is_file() and (tmp_path / "broker" / "data").is_dir()
        assert httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=10).status_code == 200
        time.sleep(3)  # let the workers finish booting before we interrupt them
        assert all(_alive(p) for p in pids.values())
        # the control worker runs the app that loads beat's tasks only (no torch)
        argv = {n: Path(f"/proc/{p}/cmdline").read_bytes().split(b"\0") for n, p in pids.items()}
        assert b"worker.control_app:celery_app" in argv["worker-control"]
        assert b"worker.celery_app:celery_app" in argv["worker-training"]
        os.killpg(up.pid, signal.SIGINT)  # what Ctrl-C in a terminal does
        assert up.wait(60) == 0
        assert not _wait_gone(pids, 10)


def test_children_do_not_outlive_a_killed_up(tmp_path: Path) -> None:
    # SIGKILL (the OOM killer, a supervisor's last resort) gives up no chance to stop them
    with _running_up(tmp_path) as (up, _port, pids):
        time.sleep(3)  # booted, as above
        up.kill()
        up.wait()
        assert not _wait_gone(pids, 30)  # SIGTERM from the kernel: Celery's warm shutdown
