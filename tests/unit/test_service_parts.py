"""Unit tests of the service's pure parts: blob store, archive member rules, content hash,
pose parsing, export folder names, the per-process engine."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from app.db.session import get_engine
from app.loop.export import folder_names
from app.problems import Problem
from app.responses import attachment
from app.routes.frames import parse_pose
from app.storage import BlobNotFoundError, BlobStore, sha256_file
from app.upload import archive_kind, content_hash, safe_member_name


def test_blob_store_is_content_addressed_and_idempotent(tmp_path: Path) -> None:
    store = BlobStore(tmp_path)
    a = store.put_bytes(b"hello")
    assert a == store.put_bytes(b"hello") == store.put_chunks([b"he", b"llo"])
    assert store.get_bytes(a) == b"hello" and store.size(a) == 5
    assert store.list_ids() == [a]
    arr = np.arange(12, dtype=np.float32).reshape(3, 4)
    b = store.put_array(arr)
    got = store.get_array(b)
    assert got.dtype == np.float32 and np.array_equal(got, arr)
    f = tmp_path / "x.bin"
    f.write_bytes(b"abc")
    assert store.put_file(f) == sha256_file(f)
    assert not list(store.tmp_root.iterdir())  # no temp files left behind


def test_blob_ids_cannot_escape_the_store(tmp_path: Path) -> None:
    store = BlobStore(tmp_path)
    for bad in ("../../etc/passwd", "A" * 64, "0" * 63, ""):
        with pytest.raises(BlobNotFoundError):
            store.path(bad)
    with pytest.raises(BlobNotFoundError):
        store.get_bytes("0" * 64)


def test_adopt_moves_a_scratch_file(tmp_path: Path) -> None:
    store = BlobStore(tmp_path)
    with store.scratch_dir() as d:
        f = d / "scan.bin"
        f.write_bytes(b"\x00" * 16)
        h = sha256_file(f)
        assert store.adopt(f, h) == h
        assert not f.exists() and store.get_bytes(h) == b"\x00" * 16
    assert not d.exists()


def test_sweep_removes_only_old_scratch(tmp_path: Path) -> None:
    store = BlobStore(tmp_path)
    old, new = store.tmp_root / "upload-old", store.tmp_root / "upload-new"
    old.mkdir()
    (old / "body").write_bytes(b"x")
    new.mkdir()
    os.utime(old, (0, 0))
    assert store.sweep_scratch(3600) == 1
    assert not old.exists() and new.exists()


@pytest.mark.parametrize(
    ("raw", "ok"),
    [
        ("00/velodyne/000000.bin", "00/velodyne/000000.bin"),
        ("./00/velodyne/000000.bin", "00/velodyne/000000.bin"),
        ("00//labels/./000000.label", "00/labels/000000.label"),
    ],
)
def test_safe_member_names(raw: str, ok: str) -> None:
    assert safe_member_name(raw) == ok


@pytest.mark.parametrize(
    "raw", ["/etc/passwd", "../x.bin", "00/../../x", "C:/x.bin", "a\\b.bin", "", "a\x00b", "."]
)
def test_unsafe_member_names(raw: str) -> None:
    with pytest.raises(Problem) as err:
        safe_member_name(raw)
    assert err.value.status == 422 and err.value.extra["member"] == raw


def test_directory_entry_dot_is_allowed() -> None:
    assert safe_member_name("./", is_dir=True) == ""


def test_content_hash_ignores_order_only() -> None:
    a = {"velodyne/000000.bin": "1" * 64, "poses.txt": "2" * 64}
    assert content_hash(a) == content_hash(dict(reversed(list(a.items()))))
    assert content_hash(a) != content_hash({**a, "poses.txt": "3" * 64})


def test_archive_kinds() -> None:
    assert archive_kind("application/gzip") == "tar"
    assert archive_kind("application/zip; charset=binary") == "zip"
    assert archive_kind("application/octet-stream") is None
    with pytest.raises(Problem) as err:
        archive_kind("image/png")
    assert err.value.status == 415


def test_parse_pose() -> None:
    m = np.eye(4)
    m[:3, 3] = [1, 2, 3]
    assert np.array_equal(parse_pose(str(m.tolist())), m)
    assert np.array_equal(parse_pose(" ".join(map(str, m[:3].ravel()))), m)
    for bad in (
        "1 2 3",
        "[[1,2],[3]]",
        "x",
        "[[NaN,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]",
        "2 0 0 0 0 2 0 0 0 0 2 0",
    ):
        with pytest.raises(Problem) as err:
            parse_pose(bad)
        assert err.value.status == 422


def test_folder_names_keep_numeric_names_and_avoid_clashes() -> None:
    class S:
        def __init__(self, id_: int, name: str) -> None:
            self.id, self.name = id_, name

    seqs = [S(1, "8"), S(2, "drive"), S(3, "11"), S(4, "11"), S(5, "02")]
    out = folder_names(seqs)  # type: ignore[arg-type]
    assert out[1] == "08" and out[5] == "02"
    assert len(set(out.values())) == len(seqs)
    assert out[3] != "11" and out[4] != "11"  # ambiguous names fall back to ids


def test_attachment_names_are_header_safe() -> None:
    assert attachment("000001.label") == 'attachment; filename="000001.label"'
    assert "\n" not in attachment('a"\nb\u2603.bin')


def test_engine_is_per_process(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'e.db'}"
    engine = get_engine(url)
    assert get_engine(url) is engine
    with engine.connect() as conn:
        assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert conn.exec_driver_sql("PRAGMA busy_timeout").scalar() >= 1000
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # child: must get a fresh engine, never the parent's
        os.close(r)
        os.write(w, b"1" if get_engine(url) is not engine else b"0")
        os._exit(0)
    os.close(w)
    assert os.read(r, 1) == b"1"
    os.waitpid(pid, 0)
