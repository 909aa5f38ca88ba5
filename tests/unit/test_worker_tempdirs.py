"""Stale ``pymp-*`` folders: a killed worker's is removed, a live worker's and a foreign
one are kept (real processes holding and losing the owner lock)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

from tests.support.servers import REPO
from worker.tempdirs import LOCK_NAME, remove_stale_temp_dirs

CLAIM = (
    "import sys, time; from worker.tempdirs import claim_temp_dir; "
    "print(claim_temp_dir(), flush=True); time.sleep(600)"
)


def _worker_like(tmp: Path) -> tuple[subprocess.Popen[str], Path]:
    """A process that claims its pymp folder under ``tmp`` and keeps running."""
    env = {**os.environ, "TMPDIR": str(tmp), "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(
        [sys.executable, "-c", CLAIM], stdout=subprocess.PIPE, text=True, env=env
    )
    assert proc.stdout is not None
    folder = Path(proc.stdout.readline().strip())
    assert folder.parent == tmp and folder.name.startswith("pymp-")
    assert (folder / LOCK_NAME).is_file()
    return proc, folder


def test_only_the_killed_workers_folder_is_removed(tmp_path: Path) -> None:
    live, live_dir = _worker_like(tmp_path)
    killed, killed_dir = _worker_like(tmp_path)
    foreign = tmp_path / "pymp-foreign"  # another program's: no owner lock
    foreign.mkdir()
    try:
        killed.send_signal(signal.SIGKILL)
        killed.wait(10)
        assert killed_dir.is_dir()  # SIGKILL runs no clean-up
        assert remove_stale_temp_dirs(tmp_path) == [killed_dir]
        assert not killed_dir.exists()
        assert live_dir.is_dir() and foreign.is_dir()
        assert remove_stale_temp_dirs(tmp_path) == []  # a second worker starting finds none
    finally:
        live.kill()
        live.wait(10)
    assert remove_stale_temp_dirs(tmp_path) == [live_dir]
