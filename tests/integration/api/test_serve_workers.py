"""``concord serve --workers 2``: a listening socket per worker (``SO_REUSEPORT``).

A burst of keep-alive connections lands on both workers (uvicorn's shared socket let the
first worker to wake take them nearly all), a second server cannot take the port, and a
killed worker is replaced on its own socket, so no share of new connections goes
unanswered.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import time
from pathlib import Path

import httpx
import pytest

from bench.loadgen import RawClient, connections_by_pid
from tests.support.servers import CONCORD, REPO, postgres_database, start_server

pytestmark = pytest.mark.skipif(
    not hasattr(socket, "SO_REUSEPORT"), reason="needs SO_REUSEPORT (Linux, BSD)"
)


def _workers(parent: int) -> list[int]:
    out = subprocess.run(["pgrep", "-P", str(parent)], capture_output=True, text=True).stdout
    workers = []
    for k in (int(p) for p in out.split()):
        try:
            cmdline = Path(f"/proc/{k}/cmdline").read_bytes()
        except FileNotFoundError:  # exited (the killed worker) between pgrep and here
            continue
        # uvicorn's workers (the resource tracker of multiprocessing is a child too)
        if b"resource_tracker" not in cmdline:
            workers.append(k)
    return workers


def _listening(port: int) -> list[str]:
    out = subprocess.run(
        ["ss", "-tlnH", f"( sport = :{port} )"], capture_output=True, text=True, check=True
    ).stdout
    return out.splitlines()


def test_connections_spread_over_workers_and_a_killed_worker_is_replaced(
    tmp_path: Path,
) -> None:
    with (
        postgres_database() as url,
        start_server(tmp_path / "srv", url, {}, ("--workers", "2")) as srv,
    ):
        port = int(srv.base_url.rsplit(":", 1)[1])
        # a worker's socket takes connections once that worker listens on it: wait for
        # both (uvicorn's shared socket is one listening socket)
        deadline = time.monotonic() + 60
        while len(_listening(port)) < 2 and time.monotonic() < deadline:
            time.sleep(0.2)
        assert len(_listening(port)) == 2, _listening(port)
        clients = [RawClient(srv.base_url, {}) for _ in range(32)]
        try:
            for c in clients:
                assert c.request("GET", "/healthz")[0] == 200
            spread = connections_by_pid(port)
        finally:
            for c in clients:
                c.close()
        # spread by the kernel's hash over the 2 sockets, binomially: 4 or fewer on one of
        # them has p = 2e-5; uvicorn's shared socket gave 2 : 30, 3 : 29 and 7 : 25
        assert len(spread) == 2 and sum(spread) == 32 and min(spread) >= 5, spread

        # the port is taken: a second server exits instead of sharing it
        second = subprocess.run(
            [CONCORD, "serve", "--host", "127.0.0.1", "--port", str(port), "--no-migrate",
             "--workers", "2"],
            env=srv.env, cwd=REPO, capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert second.returncode != 0

        before = _workers(srv.process.pid)
        assert len(before) == 2, before
        os.kill(before[1], signal.SIGKILL)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            after = _workers(srv.process.pid)
            if len(after) == 2 and before[1] not in after:
                break
            time.sleep(0.2)
        assert len(after) == 2 and before[1] not in after, after
        # every new connection is answered: the replacement serves the dead worker's socket
        time.sleep(1.0)
        for _ in range(40):
            assert httpx.get(f"{srv.base_url}/healthz", timeout=10).status_code == 200
