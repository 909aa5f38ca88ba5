"""multiprocessing's temp folders (``pymp-*``) left behind by killed workers.

Python removes a process's ``pymp-*`` folder at a clean exit only, so a SIGKILLed or
OOM-killed worker leaves its folder in the temp dir. Each worker claims its folder at
start-up with an ``flock`` on ``owner.lock`` inside it, held open for the worker's life
(its forked pool processes share the folder and the lock); the kernel drops the lock when
the last of them dies. At start-up a worker then removes every ``pymp-*`` folder of its
user whose lock it can take: nobody holds it, so its owners are gone. A folder without the
lock file belongs to another program, or to a worker still creating it, and is left alone.
"""

from __future__ import annotations

import fcntl
import logging
import multiprocessing.util
import os
import shutil
import stat
import tempfile
from pathlib import Path

log = logging.getLogger("concord.worker")

LOCK_NAME = "owner.lock"
_held: list[int] = []  # the lock's descriptor, open for the life of the process


def claim_temp_dir() -> Path:
    """This process's ``pymp-*`` folder (created now if needed), locked as in use."""
    folder = Path(multiprocessing.util.get_temp_dir())
    lock = folder / LOCK_NAME
    if _held or lock.exists():
        return folder
    # Lock under a private name, then rename: a cleaner never sees an unlocked owner.lock.
    tmp = folder / f".{LOCK_NAME}.{os.getpid()}"
    fd = os.open(tmp, os.O_CREAT | os.O_WRONLY, 0o600)
    fcntl.flock(fd, fcntl.LOCK_EX)
    os.rename(tmp, lock)
    _held.append(fd)
    return folder


def remove_stale_temp_dirs(root: Path | None = None) -> list[Path]:
    """Remove the ``pymp-*`` folders under ``root`` (default: the temp dir) whose owner
    lock nobody holds; the removed folders."""
    removed = []
    uid = os.getuid()
    for folder in Path(root or tempfile.gettempdir()).glob("pymp-*"):
        try:
            st = folder.lstat()
            if not stat.S_ISDIR(st.st_mode) or st.st_uid != uid:
                continue
            fd = os.open(folder / LOCK_NAME, os.O_RDONLY | os.O_NOFOLLOW)
        except OSError:  # gone meanwhile, or no lock file: not a worker's folder
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:  # held: a live worker's
            os.close(fd)
            continue
        try:
            shutil.rmtree(folder, ignore_errors=True)
        finally:
            os.close(fd)
        removed.append(folder)
    if removed:
        log.info("removed %d stale pymp folder(s) of killed workers", len(removed))
    return removed
