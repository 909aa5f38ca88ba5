"""Build (good and deliberately bad) upload archives in memory for the API tests."""

from __future__ import annotations

import io
import shutil
import tarfile
import zipfile
from collections.abc import Callable
from pathlib import Path

Mutator = Callable[[Path], None]


def copy_sequence(src: Path, dest: Path, mutate: Mutator | None = None) -> Path:
    """Copy a sequence folder (velodyne, labels, poses, calib, times) and optionally break it."""
    shutil.copytree(src, dest, ignore=shutil.ignore_patterns("boxes"))
    if mutate is not None:
        mutate(dest)
    return dest


def tar_bytes(root: Path, arcname: str, mode: str = "w:gz") -> bytes:
    """A tar (``w``) or tar.gz (``w:gz``) of ``root`` stored as ``arcname/``."""
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode=mode) as tf:
        tf.add(root, arcname=arcname)
    return buf.getvalue()


def zip_bytes(root: Path, arcname: str) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for p in sorted(root.rglob("*")):
            if p.is_file():
                zf.write(p, f"{arcname}/{p.relative_to(root).as_posix()}")
    return buf.getvalue()


def tar_with(root: Path, arcname: str, extra: list[tarfile.TarInfo], data: bytes = b"") -> bytes:
    """A tar.gz of ``root`` plus crafted members (links, devices, odd names)."""
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tf:
        tf.add(root, arcname=arcname)
        for info in extra:
            tf.addfile(info, io.BytesIO(data) if info.isfile() else None)
    return buf.getvalue()


def member(
    name: str, kind: bytes = tarfile.REGTYPE, size: int = 0, linkname: str = ""
) -> tarfile.TarInfo:
    info = tarfile.TarInfo(name)
    info.type = kind
    info.size = size
    info.linkname = linkname
    return info


def zip_with_symlink(root: Path, arcname: str) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for p in sorted(root.rglob("*")):
            if p.is_file():
                zf.write(p, f"{arcname}/{p.relative_to(root).as_posix()}")
        link = zipfile.ZipInfo(f"{arcname}/velodyne/link.bin")
        link.external_attr = 0o120777 << 16
        zf.writestr(link, "/etc/passwd")
    return buf.getvalue()


def zip_members(entries: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, data in entries.items():
            zf.writestr(name, data)
    return buf.getvalue()


def v7_tar_bytes(root: Path, arcname: str) -> bytes:
    """An old (v7) tar of ``root``: headers without the ``ustar`` magic, user or group names."""
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w", format=tarfile.USTAR_FORMAT) as tf:
        tf.add(root, arcname=arcname)
    body = bytearray(buf.getvalue())
    with tarfile.open(fileobj=io.BytesIO(bytes(body))) as tf:
        offsets = [m.offset for m in tf.getmembers()]
    for at in offsets:
        body[at + 257 : at + 500] = bytes(243)  # magic, version, uname, gname, dev, prefix
        body[at + 148 : at + 156] = b" " * 8
        body[at + 148 : at + 156] = b"%06o\0 " % sum(body[at : at + 512])
    return bytes(body)
