"""docker-compose.yml, without Docker: every Concord service's own command, environment and
healthcheck, run directly against real PostgreSQL and a private redis-server.

No Docker engine runs here, so the test reads the compose file and starts exactly what it
would start (api, the three workers, beat) with only the addresses rewritten (the database,
the broker, the data volume and the port) and beat's reconcile interval shortened. It then
runs each service's healthcheck as compose would, sends one job to each queue to show the
workers consume what the API routes to them, and waits for a beat tick on the control
worker. A typo in the file (a setting name, a queue, a CLI option) fails here.
"""

from __future__ import annotations

import contextlib
import os
import re
import socket
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml

from app.settings import Settings
from bench.client import Api
from tests.integration.worker.conftest import RedisServer
from tests.support.servers import (
    BIN,
    REPO,
    create_key,
    free_port,
    postgres_database,
    stop_process,
)

pytestmark = pytest.mark.slow

COMPOSE = yaml.safe_load((REPO / "docker-compose.yml").read_text())
CONCORD_SERVICES = ("api", "worker-inference", "worker-training", "worker-control", "beat")


def test_compose_environment_names_real_settings() -> None:
    """Settings ignores unknown CONCORD_* variables, so a misspelt one would do nothing."""
    env = COMPOSE["x-concord-env"]
    unknown = [k for k in env if k.removeprefix("CONCORD_").lower() not in Settings.model_fields]
    assert unknown == []
    for name in CONCORD_SERVICES:
        service = COMPOSE["services"][name]
        assert service["environment"] == env and service["command"][0] == "concord", name
        assert service["image"] == "concord:latest"
    gpu = COMPOSE["services"]["worker-gpu"]  # the gpu profile: same settings, on CUDA
    assert gpu["environment"] == {**env, "CONCORD_DEVICE": "cuda"}
    assert gpu["command"][:4] == ["concord", "worker", "--queues", Settings().queue_gpu]
    devices = gpu["deploy"]["resources"]["reservations"]["devices"]
    assert devices[0]["driver"] == "nvidia" and "gpu" in devices[0]["capabilities"]
    assert Settings(gpu_work=_interpolated(env["CONCORD_GPU_WORK"])).gpu_work == "none"


def _interpolated(value: str) -> str:
    """``${VAR:-default}`` as compose expands it with ``VAR`` unset: the default."""
    return re.sub(r"\$\{\w+:-([^}]*)\}", r"\1", value)


def _local_env(data: Path, database_url: str, broker_url: str, port: int) -> dict[str, str]:
    """The compose environment with its addresses pointed at this machine."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("CONCORD_")}
    env.update({k: _interpolated(str(v)) for k, v in COMPOSE["x-concord-env"].items()})
    env.update(
        {
            "CONCORD_DATABASE_URL": database_url,
            "CONCORD_BROKER_URL": broker_url,
            "CONCORD_DATA_DIR": str(data),
            "CONCORD_STORAGE_DIR": str(data / "blobs"),
            "CONCORD_HOST": "127.0.0.1",
            "CONCORD_PORT": str(port),
            "CONCORD_TORCH_THREADS": "1",
            "CONCORD_RECONCILE_INTERVAL_S": "2",  # a beat tick within the test
            "HOSTNAME": socket.gethostname(),  # what the workers' node names expand %h to
            "PATH": f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}",
        }
    )
    return env


def _local(text: str, data: Path, port: int) -> str:
    """A compose string with the container's paths and port replaced (and ``$$`` unescaped)."""
    text = re.sub(r"(?<![\w/])/data\b", str(data), text.replace("$$", "$"))
    return text.replace("127.0.0.1:8000", f"127.0.0.1:{port}")


def _healthy(name: str, env: dict[str, str], data: Path, port: int) -> None:
    """Run the service's healthcheck like compose: every ``interval`` up to ``retries``."""
    check: dict[str, Any] = COMPOSE["services"][name]["healthcheck"]
    kind, *rest = check["test"]
    shell = kind == "CMD-SHELL"
    argv: str | list[str] = (
        _local(rest[0], data, port) if shell else [_local(a, data, port) for a in rest]
    )
    last = None
    for _ in range(int(check["retries"]) * 2):
        last = subprocess.run(
            argv, shell=shell, env=env, cwd=REPO, capture_output=True, text=True, timeout=60
        )
        if last.returncode == 0:
            return
        time.sleep(1.0)
    output = "" if last is None else last.stdout + last.stderr
    raise AssertionError(f"{name} never healthy: {output[-2000:]}")


@contextlib.contextmanager
def _services(env: dict[str, str], data: Path) -> Iterator[dict[str, subprocess.Popen[bytes]]]:
    procs: dict[str, subprocess.Popen[bytes]] = {}
    try:
        for name in CONCORD_SERVICES:
            log = open(data / f"{name}.log", "wb")  # noqa: SIM115 (closed with the process)
            procs[name] = subprocess.Popen(
                COMPOSE["services"][name]["command"],
                env=env,
                cwd=REPO,
                stdout=log,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
            log.close()
        yield procs
    except BaseException:
        for name in procs:
            print(f"--- {name}\n{(data / f'{name}.log').read_text(errors='replace')[-3000:]}")
        raise
    finally:
        for proc in procs.values():
            stop_process(proc)


def test_compose_services_start_pass_their_healthchecks_and_run_jobs(
    tmp_path: Path, private_redis: RedisServer
) -> None:
    data = tmp_path / "data"
    data.mkdir()
    port = free_port()
    with postgres_database("concord_compose") as url:
        env = _local_env(data, url, private_redis.url, port)
        with _services(env, data) as procs:
            for name in CONCORD_SERVICES:  # the api first: the others depend on it
                _healthy(name, env, data, port)
            assert all(p.poll() is None for p in procs.values())
            api = Api(f"http://127.0.0.1:{port}", create_key(env, "admin"))
            pid = api.create_project("compose")["id"]
            # One job per queue, each failing at once on an empty project (after a worker took
            # it); the worker logs show which service ran it, i.e. the API routes each type to
            # the queue compose gives that worker.
            evaluated = _finished(api, api.start_job(pid, "evaluate")["id"])
            assert evaluated["status"] == "failed" and "validation" in evaluated["error"]
            exported = _finished(api, api.start_job(pid, "export")["id"])
            assert exported["status"] == "failed" and "no pseudo-label set" in exported["error"]
            assert "concord.evaluate" in (data / "worker-training.log").read_text()
            assert "concord.export" in (data / "worker-inference.log").read_text()
            # beat's ticks reach the control worker, and only it (the banner lists every task)
            _logged(data / "worker-control.log", "Task concord.reconcile[")
            for name in ("worker-training", "worker-inference"):
                assert "Task concord.reconcile[" not in (data / f"{name}.log").read_text()
            # the control worker loads beat's tasks only (worker.control_app: no torch)
            control = (data / "worker-control.log").read_text()
            assert "concord.retrain_tick" in control and "concord.evaluate" not in control


def _logged(log: Path, text: str, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while text not in log.read_text(errors="replace"):
        if time.monotonic() > deadline:
            raise AssertionError(f"{text!r} not in {log.name} after {timeout_s} s")
        time.sleep(0.5)


def _finished(api: Api, job_id: int, timeout_s: float = 120.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        job = api.job(job_id)
        if job["status"] in ("succeeded", "failed", "cancelled"):
            return job
        time.sleep(0.3)
    raise TimeoutError(f"job {job_id} still {api.job(job_id)['status']} after {timeout_s} s")
