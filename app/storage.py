"""Content-addressed blob store in ``CONCORD_STORAGE_DIR``.

A blob's id is the sha256 hex of its bytes; it lives at ``<root>/sha256/ab/cd/<id>``. Writes
go through :mod:`models.atomic` (temp file in the target directory, fsync, rename), so a
reader never sees a partial blob, and writing the same content twice is a no-op: every
writer is idempotent. Upload scratch space is ``<root>/tmp`` (same filesystem, so moving a
validated file into place is a rename). The database stores only these ids.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import os
import re
import shutil
import tempfile
import time
from collections.abc import Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import IO, Any

import numpy as np
import numpy.typing as npt

from models.atomic import atomic_open

CHUNK = 1 << 20
_ID = re.compile(r"^[0-9a-f]{64}$")


class BlobNotFoundError(KeyError):
    """No blob with this id in the store."""


class BlobStore:
    """Blobs under ``root``; safe for many processes and threads at once."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self.blob_root = self.root / "sha256"
        self.tmp_root = self.root / "tmp"
        self.blob_root.mkdir(parents=True, exist_ok=True)
        self.tmp_root.mkdir(parents=True, exist_ok=True)

    # ------------------------------------------------------------------ addressing
    def path(self, blob_id: str) -> Path:
        """Filesystem path of ``blob_id`` (64 lowercase hex chars; anything else is rejected)."""
        if not _ID.match(blob_id):
            raise BlobNotFoundError(blob_id)
        return self.blob_root / blob_id[:2] / blob_id[2:4] / blob_id

    def exists(self, blob_id: str) -> bool:
        return self.path(blob_id).is_file()

    def size(self, blob_id: str) -> int:
        try:
            return self.path(blob_id).stat().st_size
        except FileNotFoundError as exc:
            raise BlobNotFoundError(blob_id) from exc

    def list_ids(self) -> list[str]:
        """Every stored blob id, sorted (tests compare listings before/after a request)."""
        return sorted(p.name for p in self.blob_root.glob("*/*/*") if _ID.match(p.name))

    # ------------------------------------------------------------------ writing
    def put_bytes(self, data: bytes) -> str:
        """Store ``data``; returns its sha256 id."""
        blob_id = hashlib.sha256(data).hexdigest()
        target = self.path(blob_id)
        if not target.is_file():
            with atomic_open(target) as fh:
                fh.write(data)
        return blob_id

    def put_chunks(self, chunks: Iterable[bytes]) -> str:
        """Store a stream of byte chunks without holding it in memory; returns the id."""
        digest = hashlib.sha256()
        fd, tmp = tempfile.mkstemp(prefix=".tmp-", dir=self.tmp_root)
        try:
            with os.fdopen(fd, "wb") as fh:
                for chunk in chunks:
                    digest.update(chunk)
                    fh.write(chunk)
                fh.flush()
                os.fsync(fh.fileno())
            blob_id = digest.hexdigest()
            target = self.path(blob_id)
            if not target.is_file():
                target.parent.mkdir(parents=True, exist_ok=True)
                os.replace(tmp, target)
            return blob_id
        finally:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)

    def put_file(self, path: str | Path) -> str:
        """Store a copy of the file at ``path``; returns the id."""
        with open(path, "rb") as fh:
            return self.put_chunks(iter(lambda: fh.read(CHUNK), b""))

    def adopt(self, path: str | Path, blob_id: str) -> str:
        """Move a scratch file whose sha256 is ``blob_id`` into the store (fsync + rename).

        ``path`` must be on the store's filesystem (e.g. in :meth:`scratch_dir`); the caller
        vouches for the hash. A blob that already exists is left as is.
        """
        target = self.path(blob_id)
        if target.is_file():
            return blob_id
        with open(path, "rb") as fh:
            os.fsync(fh.fileno())
        target.parent.mkdir(parents=True, exist_ok=True)
        os.replace(path, target)
        return blob_id

    def adopt_many(self, files: dict[Path, str], threads: int = 16) -> None:
        """:meth:`adopt` for many scratch files (path -> blob id) at once: the fsyncs run
        concurrently, so the filesystem commits them together instead of each waiting out
        its own journal commit (about 7 ms a file on the development disk, most of a
        12-scan upload's store step), then each is renamed into place."""
        todo = {p: b for p, b in files.items() if not self.path(b).is_file()}

        def sync(path: Path) -> None:
            with open(path, "rb") as fh:
                os.fsync(fh.fileno())

        if todo:
            with ThreadPoolExecutor(min(threads, len(todo))) as pool:
                list(pool.map(sync, todo))
        for path, blob_id in todo.items():
            target = self.path(blob_id)
            if not target.is_file():
                target.parent.mkdir(parents=True, exist_ok=True)
                os.replace(path, target)

    def delete(self, blob_id: str) -> bool:
        """Remove a blob (``concord admin check --repair`` of orphans); False if absent."""
        try:
            self.path(blob_id).unlink()
        except FileNotFoundError:
            return False
        return True

    def put_array(self, array: npt.ArrayLike) -> str:
        """Store an array as ``.npy`` bytes (dtype and shape preserved); returns the id."""
        buf = io.BytesIO()
        np.save(buf, np.asarray(array), allow_pickle=False)
        return self.put_bytes(buf.getvalue())

    # ------------------------------------------------------------------ reading
    def open(self, blob_id: str) -> IO[bytes]:
        try:
            return open(self.path(blob_id), "rb")
        except FileNotFoundError as exc:
            raise BlobNotFoundError(blob_id) from exc

    def get_bytes(self, blob_id: str) -> bytes:
        with self.open(blob_id) as fh:
            return fh.read()

    def iter_chunks(self, blob_id: str, chunk: int = CHUNK) -> Iterator[bytes]:
        """Stream a blob (for HTTP responses)."""
        with self.open(blob_id) as fh:
            yield from iter(lambda: fh.read(chunk), b"")

    def get_array(self, blob_id: str) -> npt.NDArray[Any]:
        """Load a blob written by :meth:`put_array`."""
        with self.open(blob_id) as fh:
            arr: npt.NDArray[Any] = np.load(fh, allow_pickle=False)
        return arr

    def get_raw(self, blob_id: str, dtype: npt.DTypeLike) -> npt.NDArray[Any]:
        """A raw binary blob (``.bin`` scan: float32, ``.label``: uint32) as a flat array."""
        return np.fromfile(self.path(blob_id), dtype=dtype)

    # ------------------------------------------------------------------ scratch
    def sweep_scratch(self, older_than_s: float = 86_400.0) -> int:
        """Remove scratch entries left by crashed processes (older than ``older_than_s``).

        Only old entries go: another process may be using a fresh one right now.
        Returns how many were removed.
        """
        cutoff = time.time() - older_than_s
        removed = 0
        for entry in self.tmp_root.iterdir():
            try:
                if entry.stat().st_mtime >= cutoff:
                    continue
                if entry.is_dir():
                    shutil.rmtree(entry, ignore_errors=True)
                else:
                    entry.unlink()
                removed += 1
            except FileNotFoundError:  # another process swept it first
                continue
        return removed

    @contextlib.contextmanager
    def scratch_dir(self, prefix: str = "upload-") -> Iterator[Path]:
        """A private temporary directory inside the store, removed on exit."""
        d = Path(tempfile.mkdtemp(prefix=prefix, dir=self.tmp_root))
        try:
            yield d
        finally:
            shutil.rmtree(d, ignore_errors=True)


def sha256_file(path: str | Path) -> str:
    """sha256 hex of a file, read in chunks."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(CHUNK), b""):
            digest.update(chunk)
    return digest.hexdigest()


def open_store(root: str | Path) -> BlobStore:
    """The blob store at ``root`` (created when missing)."""
    return BlobStore(root)
