"""``concord serve --workers N`` with one listening socket per worker (``SO_REUSEPORT``).

uvicorn's own multi-process mode gives every worker the same listening socket, and a
worker that wakes accepts every connection pending at that moment: a burst of new
keep-alive connections (32 reviewers' clients at once) can land 3 : 29 on two workers,
and the busy one then serves most requests while the other idles (the service bench
measured 380 claims/s at 3 : 29 against 650 at 15 : 17). With a socket of its own per
worker, bound with ``SO_REUSEPORT``, the kernel spreads new connections over the sockets
by a hash of their addresses. Supervision (restarts of dead workers, signals) is uvicorn's
:class:`~uvicorn.supervisors.Multiprocess`; each worker slot keeps its socket, so a
restarted worker takes over its predecessor's.
"""

from __future__ import annotations

import logging
import socket

from uvicorn.config import STARTUP_FAILURE, Config
from uvicorn.supervisors import Multiprocess
from uvicorn.supervisors.multiprocess import Process

logger = logging.getLogger("uvicorn.error")


def reuseport_sockets(host: str, port: int, n: int) -> list[socket.socket]:
    """``n`` sockets bound to ``host:port`` with ``SO_REUSEPORT`` (as uvicorn binds one:
    ``SO_REUSEADDR``, inheritable for the worker processes)."""
    family, kind, proto, _, addr = socket.getaddrinfo(
        host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE
    )[0]
    # A plain bind first: a port some other server listens on is an error here as in
    # uvicorn's own mode (SO_REUSEPORT alone would share it silently); port 0 is resolved
    # to one port for all the sockets.
    with socket.socket(family, kind, proto) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        probe.bind(addr)
        addr = (addr[0], probe.getsockname()[1], *addr[2:])
    out = []
    try:
        for _ in range(n):
            s = socket.socket(family, kind, proto)
            out.append(s)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
            s.bind(addr)
            s.set_inheritable(True)
    except OSError:
        for s in out:
            s.close()
        raise
    return out


class ReusePortMultiprocess(Multiprocess):
    """uvicorn's supervisor, worker slot ``i`` serving ``sockets[i]`` only."""

    def __init__(self, config: Config, sockets: list[socket.socket]) -> None:
        super().__init__(config, sockets)
        self.slot_sockets = sockets
        self.processes_num = len(sockets)

    def _process(self, idx: int) -> Process:
        return Process(self.config, [self.slot_sockets[idx]])

    def init_processes(self) -> None:
        for idx in range(self.processes_num):
            process = self._process(idx)
            process.start()
            self.processes.append(process)

    def restart_all(self) -> None:
        for idx, old in enumerate(self.processes):
            if self.should_exit.is_set():
                return
            new = self._process(idx)
            new.start()
            if not new.wait_until_ready(self.config.timeout_worker_healthcheck, self.should_exit):
                new.kill()
                new.join()
                return
            old.terminate()
            old.join()
            self.processes[idx] = new

    def keep_subprocess_alive(self) -> None:
        """uvicorn's, with the replacement of a dead worker on that worker's socket."""
        if self.should_exit.is_set():
            return
        for idx, process in enumerate(self.processes):
            if process.is_alive(timeout=self.config.timeout_worker_healthcheck):
                continue
            process.kill()  # hung: kill it
            process.join()
            if process.exitcode == STARTUP_FAILURE:
                # failed before serving: the app or the socket is broken, every restart
                # would fail the same way
                logger.error(f"Child process [{process.pid}] failed to start, stopping.")
                self.should_exit.set()
                return
            if self.should_exit.is_set():
                return
            logger.info(f"Child process [{process.pid}] died")
            replacement = self._process(idx)
            replacement.start()
            self.processes[idx] = replacement
