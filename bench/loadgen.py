"""A lean HTTP/1.1 load generator, and CPU accounting per process group.

The service benchmarks run the server, PostgreSQL and the load generator on the same
cores, so every millisecond the client spends per request is taken from the server.
``httpx`` costs about 2 ms of CPU a request (URL parsing, header models, its transport
stack); :class:`RawClient` writes the request line and headers itself and reads the reply
with C-level buffered reads, about a tenth of that. It speaks only what the benchmarks
need: keep-alive requests without a body, answers with a ``Content-Length`` or chunked.
"""

from __future__ import annotations

import gc
import os
import re
import resource
import socket
import subprocess
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable
from typing import Any
from urllib.parse import urlsplit

import numpy as np

TCK = os.sysconf("SC_CLK_TCK")


class RawClient:
    """One keep-alive connection; :meth:`request` returns ``(status, body)``."""

    def __init__(self, base_url: str, headers: dict[str, str], timeout: float = 60.0) -> None:
        u = urlsplit(base_url)
        self.addr = (u.hostname or "127.0.0.1", u.port or 80)
        self.timeout = timeout
        extra = "".join(f"{k}: {v}\r\n" for k, v in headers.items())
        self.head = f"Host: {u.netloc}\r\n{extra}Content-Length: 0\r\n\r\n".encode()
        self.sock: socket.socket | None = None

    def _connect(self) -> None:
        self.sock = socket.create_connection(self.addr, timeout=self.timeout)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.rfile = self.sock.makefile("rb", buffering=65536)

    def close(self) -> None:
        if self.sock is not None:
            self.rfile.close()
            self.sock.close()
            self.sock = None

    def request(self, method: str, path: str) -> tuple[int, bytes]:
        if self.sock is None:
            self._connect()
        assert self.sock is not None
        self.sock.sendall(f"{method} {path} HTTP/1.1\r\n".encode() + self.head)
        status = int(self.rfile.readline().split(b" ", 2)[1])
        length, chunked, close = -1, False, False
        while (line := self.rfile.readline()) not in (b"\r\n", b"\n", b""):
            name, _, value = line.partition(b":")
            name = name.strip().lower()
            if name == b"content-length":
                length = int(value)
            elif name == b"transfer-encoding":
                chunked = b"chunked" in value.lower()
            elif name == b"connection":
                close = b"close" in value.lower()
        if chunked:
            parts = []
            while (size := int(self.rfile.readline().split(b";")[0], 16)) > 0:
                parts.append(self.rfile.read(size))
                self.rfile.readline()
            self.rfile.readline()
            body = b"".join(parts)
        else:
            body = self.rfile.read(length) if length >= 0 else self.rfile.read()
            close = close or length < 0
        if close:
            self.close()
        return status, body


def group_cpu_s(match: Callable[[int, str, int], bool]) -> float:
    """CPU seconds (user + system) used so far by the live processes ``match(pid, comm,
    pgid)`` selects (from ``/proc/*/stat``; a process that exited is not counted)."""
    total = 0.0
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as f:
                s = f.read()
        except OSError:
            continue
        comm = s[s.index("(") + 1 : s.rindex(")")]
        fields = s[s.rindex(")") + 2 :].split()
        if match(int(d), comm, int(fields[2])):
            total += (int(fields[11]) + int(fields[12])) / TCK
    return total


def reaped_children_cpu_s(pid: int) -> float:
    """CPU seconds of ``pid``'s children that exited and were reaped (``cutime + cstime``):
    for the PostgreSQL postmaster, the backends of closed connections."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[13]) + int(fields[14])) / TCK


def pct(xs: Iterable[float], q: float) -> float:
    return round(float(np.percentile(list(xs), q)), 2)


def hammer(
    base: str,
    headers: dict[str, str],
    method: str,
    paths: list[str],
    clients: int,
    snapshot: Callable[[], Any] | None = None,
) -> dict[str, Any]:
    """``clients`` threads, each on its own keep-alive connection, send their share of
    ``paths`` back to back: requests/s, latency percentiles, non-200 count and the load
    generator's own share of the machine's cores.

    All clients connect at once (a ``GET /healthz`` each) before the clock starts; then
    ``snapshot()``, when given, records what the server looks like with every connection
    open (``"snapshot"`` in the result, e.g. :func:`connections_by_pid`)."""
    lat: list[float] = []
    errors = [0]
    lock = threading.Lock()
    ready = threading.Barrier(clients + 1)

    def client(part: list[str]) -> None:
        mine, bad = [], 0
        c = RawClient(base, headers)
        try:
            c.request("GET", "/healthz")
            ready.wait()
            ready.wait()  # the snapshot is taken between the two
            for p in part:
                t0 = time.perf_counter()
                status, _ = c.request(method, p)
                mine.append(time.perf_counter() - t0)
                bad += status != 200
        except threading.BrokenBarrierError:
            bad += len(part)
        finally:
            c.close()
        with lock:
            lat.extend(mine)
            errors[0] += bad

    parts = [paths[k::clients] for k in range(clients)]
    # This process's heap (the bench imports torch) out of the collector's way while it
    # times: a full collection pauses every client thread and would count as server time.
    gc.collect()
    gc.freeze()
    threads = [threading.Thread(target=client, args=(part,)) for part in parts]
    for th in threads:
        th.start()
    try:
        ready.wait(timeout=120)
        seen = snapshot() if snapshot is not None else None
        r0, t0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
        ready.wait(timeout=120)
    except threading.BrokenBarrierError:
        ready.abort()
        raise
    finally:
        for th in threads:
            th.join()
        gc.unfreeze()
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_SELF)
    cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
    ms = [x * 1e3 for x in lat]
    out: dict[str, Any] = {
        "requests": len(paths),
        "clients": clients,
        "errors": errors[0],
        "per_s": round(len(paths) / wall, 1),
        "p50_ms": pct(ms, 50),
        "p90_ms": pct(ms, 90),
        "p99_ms": pct(ms, 99),
        "max_ms": round(max(ms), 2),
        "load_generator_cpu_share": round(cpu / (wall * (os.cpu_count() or 1)), 3),
        "load_generator_cpu_ms_per_request": round(cpu / len(paths) * 1e3, 3),
    }
    if snapshot is not None:
        out["snapshot"] = seen
    return out


def connections_by_pid(port: int) -> list[int]:
    """How many established connections to ``port`` each server process holds, sorted
    (from ``ss -tnp``; empty when ``ss`` is missing). uvicorn's workers share one
    listening socket and each accepts every connection pending when it wakes, so a burst
    of new connections may land unevenly."""
    try:
        out = subprocess.run(
            ["ss", "-tnpH", "state", "established", f"( sport = :{port} )"],
            capture_output=True, text=True, check=True,
        ).stdout  # fmt: skip
    except (OSError, subprocess.CalledProcessError):
        return []
    return sorted(Counter(re.findall(r"pid=(\d+)", out)).values())


def _pg_backends_of(db: str) -> Callable[[int, str, int], bool]:
    def match(pid: int, comm: str, _pgid: int) -> bool:
        if not comm.startswith("postgres"):
            return False
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                return f" {db} ".encode() in f.read().replace(b"\0", b" ")
        except OSError:
            return False

    return match


def _postmaster() -> int | None:
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/cmdline", "rb") as f:
                    cmd = f.read().split(b"\0")
            except OSError:
                continue
            if cmd[0].endswith(b"/postgres") and b"-D" in cmd:
                return int(d)
    return None


def _pg_cpu_s(db: str) -> float:
    """This database's live backends, plus every backend that exited (the postmaster's
    reaped children: connections closed by a pool, of any database)."""
    pm = _postmaster()
    return group_cpu_s(_pg_backends_of(db)) + (reaped_children_cpu_s(pm) if pm else 0.0)


def measured(
    run: Callable[[], dict[str, Any]], n: int, server_pgid: int, db: str
) -> dict[str, Any]:
    """``run()``'s result plus CPU ms per request of the server and of PostgreSQL."""
    srv = lambda _p, _c, g: g == server_pgid  # noqa: E731
    a, b, t0 = group_cpu_s(srv), _pg_cpu_s(db), time.perf_counter()
    out = run()
    wall = time.perf_counter() - t0
    a1, b1 = group_cpu_s(srv), _pg_cpu_s(db)
    out.update(
        server_cpu_ms_per_request=round((a1 - a) / n * 1e3, 3),
        postgres_cpu_ms_per_request=round((b1 - b) / n * 1e3, 3),
        server_cores_busy=round((a1 - a) / wall, 2),
        postgres_cores_busy=round((b1 - b) / wall, 2),
        load_average_1m=round(os.getloadavg()[0], 2),
    )
    return out
