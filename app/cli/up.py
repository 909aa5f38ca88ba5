"""``concord up`` (API + workers + beat in one command), ``concord worker``, ``concord beat``.

``up`` migrates the database, then runs each part as a child process in its own process
group; Ctrl-C (or SIGTERM) stops them all: SIGTERM first (Celery finishes nothing new,
uvicorn drains), SIGKILL after a grace period. If any child dies, the rest are stopped
and ``up`` exits non-zero, so a supervisor sees the failure. If ``up`` itself is killed
outright (SIGKILL), the children get SIGTERM from the kernel (Linux), so none outlives it.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass

import typer

PR_SET_PDEATHSIG = 1  # prctl(2): the signal a child gets when its parent dies
CELERY_APP = "worker.celery_app:celery_app"
CONTROL_CELERY_APP = "worker.control_app:celery_app"  # beat's tasks only: no torch
STOP_GRACE_S = 20.0


@dataclass
class Child:
    name: str
    argv: list[str]
    proc: subprocess.Popen[bytes] | None = None


def worker_argv(
    queues: list[str], name: str, concurrency: int, loglevel: str, control_only: bool = False
) -> list[str]:
    """Command line of one Celery worker consuming ``queues``; ``control_only`` (the
    queues are just the control queue) loads only beat's tasks."""
    app = CONTROL_CELERY_APP if control_only else CELERY_APP
    return [
        sys.executable, "-m", "celery", "-A", app, "worker",
        "-Q", ",".join(queues), "-n", f"{name}@%h",
        "--concurrency", str(concurrency), "--loglevel", loglevel,
        "--without-gossip", "--without-mingle",
    ]  # fmt: skip


def beat_argv(loglevel: str) -> list[str]:
    """Command line of the (single) beat scheduler."""
    from app.settings import get_settings

    s = get_settings()
    schedule = s.beat_schedule_file or s.data_dir / "celerybeat-schedule"
    schedule.parent.mkdir(parents=True, exist_ok=True)
    return [
        sys.executable, "-m", "celery", "-A", CELERY_APP, "beat",
        "--schedule", str(schedule), "--loglevel", loglevel,
    ]  # fmt: skip


def api_argv(host: str, port: int) -> list[str]:
    return [
        sys.executable, "-m", "uvicorn", "app.main:create_app", "--factory",
        "--host", host, "--port", str(port),
    ]  # fmt: skip


def _stop(children: list[Child]) -> None:
    live = [c.proc for c in children if c.proc is not None and c.proc.poll() is None]
    for proc in live:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGTERM)
    deadline = time.monotonic() + STOP_GRACE_S
    for proc in live:
        try:
            proc.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def _die_with_parent() -> None:  # pragma: no cover (runs in the forked child)
    """Linux: the child gets SIGTERM when ``up`` dies, even by SIGKILL (the OOM killer),
    which no signal handler of ``up`` sees; elsewhere a no-op."""
    if sys.platform.startswith("linux"):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


def run_children(children: list[Child]) -> int:
    """Start ``children``, wait until one exits or we are signalled, stop the rest."""
    stopping = {"sig": 0}

    def _on_signal(signum: int, _frame: object) -> None:
        stopping["sig"] = signum

    old = {s: signal.signal(s, _on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        for c in children:
            c.proc = subprocess.Popen(c.argv, start_new_session=True, preexec_fn=_die_with_parent)
            typer.echo(f"concord up: started {c.name} (pid {c.proc.pid})", err=True)
        code = 0
        while not stopping["sig"]:
            dead = [(c.name, c.proc) for c in children if c.proc and c.proc.poll() is not None]
            if dead:
                for name, proc in dead:
                    typer.echo(f"concord up: {name} exited with {proc.returncode}", err=True)
                code = 1
                break
            time.sleep(0.3)
        return code
    finally:
        typer.echo("concord up: stopping", err=True)
        _stop(children)
        for s, h in old.items():
            signal.signal(s, h)


def register(cli: typer.Typer) -> None:
    """Attach this module's commands to the root CLI."""

    @cli.command()
    def up(
        host: str = typer.Option(None, help="API host (default CONCORD_HOST)"),
        port: int = typer.Option(None, help="API port (default CONCORD_PORT)"),
        loglevel: str = typer.Option("info", help="Celery log level"),
        no_beat: bool = typer.Option(False, "--no-beat", help="Do not start the scheduler"),
    ) -> None:
        """Run the API, a training, an inference and a control worker and beat until Ctrl-C."""
        from app.db.migrate import upgrade
        from app.settings import get_settings

        s = get_settings()
        s.data_dir.mkdir(parents=True, exist_ok=True)
        upgrade(s.database_url)
        children = [
            Child("api", api_argv(host or s.host, port or s.port)),
            Child(
                "worker-training",
                worker_argv([s.queue_training], "training", s.worker_concurrency, loglevel),
            ),
            Child(
                "worker-inference",
                worker_argv([s.queue_inference], "inference", s.worker_concurrency, loglevel),
            ),
            # beat's ticks are short database work: one process is enough
            Child(
                "worker-control",
                worker_argv([s.queue_control], "control", 1, loglevel, control_only=True),
            ),
        ]
        if not no_beat:
            children.append(Child("beat", beat_argv(loglevel)))
        raise typer.Exit(run_children(children))

    @cli.command()
    def worker(
        queues: str = typer.Option(
            "",
            help="Comma-separated queues (default: training, inference and control from settings)",
        ),
        name: str = typer.Option("worker", help="Worker node name"),
        concurrency: int = typer.Option(None, help="Processes (CONCORD_WORKER_CONCURRENCY)"),
        loglevel: str = typer.Option("info"),
    ) -> None:
        """Run one Celery worker (replaces this process)."""
        from app.settings import get_settings

        s = get_settings()
        qs = [q for q in queues.split(",") if q] or [
            s.queue_training,
            s.queue_inference,
            s.queue_control,
        ]
        argv = worker_argv(
            qs, name, concurrency or s.worker_concurrency, loglevel, qs == [s.queue_control]
        )
        os.execv(argv[0], argv)

    @cli.command()
    def beat(loglevel: str = typer.Option("info")) -> None:
        """Run the beat scheduler (exactly one per deployment; replaces this process)."""
        argv = beat_argv(loglevel)
        os.execv(argv[0], argv)
