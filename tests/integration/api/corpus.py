"""The malformed-upload corpus: every bad archive the service must refuse, built as data.

Each :class:`Case` builds its request body from the small synthetic sequence (``00/`` with
6 labeled frames) and states what the server must answer: the status, the problem
``code`` and the archive ``member`` (or request ``field``) the problem names. The cases
cover traversal, links, devices, bombs, truncation, NaN and inf, count mismatches, bad
poses, calibration and times, empty archives, duplicates, odd unicode and deep paths.
"""

from __future__ import annotations

import dataclasses
import gzip
import io
import tarfile
import warnings
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tests.integration.api.archives import (
    copy_sequence,
    member,
    tar_bytes,
    tar_with,
    zip_bytes,
    zip_members,
    zip_with_symlink,
)

GZ = {"Content-Type": "application/gzip"}
TAR = {"Content-Type": "application/x-tar"}
ZIP = {"Content-Type": "application/zip"}
# The corpus module's server counts members against this (tests set CONCORD_MAX_ARCHIVE_MEMBERS).
MAX_MEMBERS = 500

Body = tuple[bytes, dict[str, str]]
Build = Callable[[Path, Path], Body]


@dataclass(frozen=True)
class Case:
    """One bad upload and the answer it must get.

    ``member``: the exact ``member`` of the problem (``None``: the problem names ``field``
    instead, for faults of the request rather than of one archive member). ``mentions``:
    text the ``detail`` must hold.
    """

    build: Build
    status: int
    code: str
    member: str | None = None
    field: str | None = None
    mentions: str = ""
    headers: dict[str, str] = dataclasses.field(default_factory=dict)


# ---------------------------------------------------------------------------- builders
def broken(mutate: Callable[[Path], None], fmt: str = "gz") -> Build:
    """The synthetic sequence with one file broken by ``mutate``, packed as ``fmt``."""

    def build(seq: Path, tmp: Path) -> Body:
        root = copy_sequence(seq, tmp / "00", mutate)
        if fmt == "zip":
            return zip_bytes(root, "00"), ZIP
        return tar_bytes(root, "00", "w:gz" if fmt == "gz" else "w"), GZ if fmt == "gz" else TAR

    return build


def crafted(extra: list[tarfile.TarInfo], data: bytes = b"", **open_kw: object) -> Build:
    """The synthetic sequence plus crafted tar members (links, devices, odd names)."""

    def build(seq: Path, tmp: Path) -> Body:
        root = copy_sequence(seq, tmp / "00")
        if not open_kw:
            return tar_with(root, "00", extra, data), GZ
        buf = io.BytesIO()
        with tarfile.open(fileobj=buf, mode="w:gz", **open_kw) as tf:  # type: ignore[call-overload]
            tf.add(root, arcname="00")
            for info in extra:
                tf.addfile(info, io.BytesIO(data) if info.isfile() else None)
        return buf.getvalue(), GZ

    return build


def only(entries: list[tuple[tarfile.TarInfo, bytes]], mode: str = "w:gz", **kw: object) -> Build:
    """A tar of just these members."""

    def build(seq: Path, tmp: Path) -> Body:
        buf = io.BytesIO()
        with tarfile.open(fileobj=buf, mode=mode, **kw) as tf:  # type: ignore[call-overload]
            for info, data in entries:
                tf.addfile(info, io.BytesIO(data) if info.isfile() else None)
        return buf.getvalue(), GZ if mode.endswith("gz") else TAR

    return build


def sized(name: str, data: bytes) -> tuple[tarfile.TarInfo, bytes]:
    return member(name, size=len(data)), data


def zipped(entries: dict[str, bytes]) -> Build:
    return lambda seq, tmp: (zip_members(entries), ZIP)


def raw(body: bytes, headers: dict[str, str]) -> Build:
    return lambda seq, tmp: (body, headers)


# ---------------------------------------------------------------------------- mutations
def scan_path(root: Path, i: int) -> Path:
    return root / f"velodyne/{i:06d}.bin"


def append_bytes(rel: str, data: bytes) -> Callable[[Path], None]:
    def mutate(root: Path) -> None:
        with open(root / rel, "ab") as fh:
            fh.write(data)

    return mutate


def drop_last_line(rel: str) -> Callable[[Path], None]:
    def mutate(root: Path) -> None:
        p = root / rel
        p.write_text("".join(p.read_text().splitlines(keepends=True)[:-1]))

    return mutate


def add_line(rel: str, line: str) -> Callable[[Path], None]:
    def mutate(root: Path) -> None:
        p = root / rel
        p.write_text(p.read_text() + line + "\n")

    return mutate


def replace_line(rel: str, index: int, line: str) -> Callable[[Path], None]:
    def mutate(root: Path) -> None:
        p = root / rel
        lines = p.read_text().splitlines()
        lines[index] = line
        p.write_text("\n".join(lines) + "\n")

    return mutate


def write_file(rel: str, data: bytes) -> Callable[[Path], None]:
    def mutate(root: Path) -> None:
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_bytes(data)

    return mutate


def point_value(i: int, value: float) -> Callable[[Path], None]:
    def mutate(root: Path) -> None:
        pts = np.fromfile(scan_path(root, i), dtype=np.float32).reshape(-1, 4)
        pts[7, 1] = value
        pts.tofile(scan_path(root, i))

    return mutate


def empty_frame(root: Path) -> None:
    scan_path(root, 2).write_bytes(b"")
    (root / "labels/000002.label").write_bytes(b"")


def truncate_labels(root: Path) -> None:
    p = root / "labels/000001.label"
    p.write_bytes(p.read_bytes()[:-4])


def unknown_label(root: Path) -> None:
    p = root / "labels/000000.label"
    lab = np.fromfile(p, dtype=np.uint32)
    lab[:5] = 999
    lab.tofile(p)


def nonrigid_pose(root: Path) -> None:
    p = root / "poses.txt"
    lines = p.read_text().splitlines()
    vals = [float(v) for v in lines[2].split()]
    vals[0] *= 3.0
    lines[2] = " ".join(f"{v:.9e}" for v in vals)
    p.write_text("\n".join(lines) + "\n")


def nonrigid_tr(root: Path) -> None:
    p = root / "calib.txt"
    lines = [
        "Tr: 2 0 0 0 0 1 0 0 0 0 1 0" if ln.startswith("Tr:") else ln
        for ln in p.read_text().splitlines()
    ]
    p.write_text("\n".join(lines) + "\n")


def no_tr(root: Path) -> None:
    p = root / "calib.txt"
    p.write_text("".join(ln for ln in p.read_text().splitlines(True) if not ln.startswith("Tr:")))


# ---------------------------------------------------------------------------- special archives
def big_body(seq: Path, tmp: Path) -> Body:
    root = copy_sequence(seq, tmp / "00")
    rng = np.random.default_rng(0)
    (root / "velodyne/000099.bin").write_bytes(rng.bytes(3_300_000 // 16 * 16))
    return tar_bytes(root, "00", "w"), TAR


def ratio_bomb(seq: Path, tmp: Path) -> Body:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tf:
        zeros = member("00/velodyne/000000.bin", size=5 * 1024 * 1024)
        tf.addfile(zeros, io.BytesIO(bytes(zeros.size)))
    return buf.getvalue(), GZ


def bomb_other_member(seq: Path, tmp: Path) -> Body:
    # A huge member outside the sequence layout is never extracted, but still counts.
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tf:
        tf.add(copy_sequence(seq, tmp / "00"), arcname="00")
        junk = member("00/image_2/blob.png", size=8 * 1024 * 1024)
        tf.addfile(junk, io.BytesIO(bytes(junk.size)))
    return buf.getvalue(), GZ


def zip_size_bomb(seq: Path, tmp: Path) -> Body:
    rng = np.random.default_rng(1)
    body = zip_members(
        {
            "00/velodyne/000000.bin": rng.bytes(2_400_000 // 16 * 16),
            "00/velodyne/000001.bin": bytes(4 * 1024 * 1024),
        }
    )
    return body, ZIP


def many_members(seq: Path, tmp: Path) -> Body:
    # The unsafe first member would be a 422; counting comes first, so it is a 413.
    entries = [sized("../first-is-unsafe", b"x")]
    entries += [(member(f"00/junk/{i:05d}"), b"") for i in range(MAX_MEMBERS)]
    return only(entries)(seq, tmp)


def truncated(fmt: str) -> Build:
    def build(seq: Path, tmp: Path) -> Body:
        body, headers = broken(lambda r: None, fmt)(seq, tmp)
        return body[: len(body) // 2], headers

    return build


def zip_bad_crc(seq: Path, tmp: Path) -> Body:
    buf = io.BytesIO()
    data = np.zeros((8, 4), np.float32).tobytes()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as zf:
        zf.writestr("00/velodyne/000000.bin", data)
    body = bytearray(buf.getvalue())
    at = bytes(body).index(data)
    body[at + 3] ^= 0xFF  # stored data no longer matches its CRC-32
    return bytes(body), ZIP


def zip_flagged(flag_bits: int = 0, mode: int = 0) -> Build:
    def build(seq: Path, tmp: Path) -> Body:
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w") as zf:
            info = zipfile.ZipInfo("00/velodyne/000000.bin")
            info.external_attr = mode << 16
            zf.writestr(info, bytes(16))
        body = bytearray(buf.getvalue())
        if flag_bits:  # set the bit in the local and the central header
            for sig in (b"PK\x03\x04", b"PK\x01\x02"):
                at = bytes(body).index(sig) + (6 if sig == b"PK\x03\x04" else 8)
                body[at] |= flag_bits
        return bytes(body), ZIP

    return build


def zip_duplicate(seq: Path, tmp: Path) -> Body:
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # zipfile warns about the duplicate
        with zipfile.ZipFile(buf, "w") as zf:
            zf.writestr("00/velodyne/000000.bin", bytes(16))
            zf.writestr("00/velodyne/000000.bin", bytes(32))
    return buf.getvalue(), ZIP


def empty_tar(seq: Path, tmp: Path) -> Body:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w"):
        pass
    return buf.getvalue(), TAR


def empty_zip(seq: Path, tmp: Path) -> Body:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w"):
        pass
    return buf.getvalue(), ZIP


def two_sequences(seq: Path, tmp: Path) -> Body:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tf:
        tf.add(copy_sequence(seq, tmp / "a"), arcname="seqs/00")
        tf.add(copy_sequence(seq, tmp / "b"), arcname="seqs/01")
    return buf.getvalue(), GZ


def multipart(parts: list[tuple[str, str | None, bytes]]) -> Build:
    """A hand-made multipart body: ``(field name, filename or None, data)`` per part."""

    def build(seq: Path, tmp: Path) -> Body:
        out = b""
        for name, filename, data in parts:
            disp = f'form-data; name="{name}"' + (f'; filename="{filename}"' if filename else "")
            out += f"--b\r\nContent-Disposition: {disp}\r\n\r\n".encode() + data + b"\r\n"
        return out + b"--b--\r\n", {"Content-Type": "multipart/form-data; boundary=b"}

    return build


DEEP = "00/" + "d/" * 600 + "velodyne/000000.bin"
LONG_PART = "00/" + "a" * 300 + "/velodyne/000000.bin"
LATIN1 = {"format": tarfile.GNU_FORMAT, "encoding": "latin-1"}
SCAN16 = bytes(16 * 8)

CASES: dict[str, Case] = {
    # -- data of the sequence files
    "odd-size-bin": Case(
        broken(append_bytes("velodyne/000002.bin", b"\0\1\2")),
        422,
        "scan-size",
        "00/velodyne/000002.bin",
    ),
    "empty-scan": Case(broken(empty_frame), 422, "empty-scan", "00/velodyne/000002.bin"),
    "label-count": Case(broken(truncate_labels), 422, "label-count", "00/labels/000001.label"),
    "label-odd-size": Case(
        broken(append_bytes("labels/000003.label", b"\0\0")),
        422,
        "label-count",
        "00/labels/000003.label",
    ),
    "orphan-label": Case(
        broken(write_file("labels/000042.label", bytes(8))),
        422,
        "layout",
        "00/labels/000042.label",
    ),
    "unknown-label": Case(broken(unknown_label), 422, "unknown-label", "00/labels/000000.label"),
    "nan-point": Case(
        broken(point_value(3, float("nan"))), 422, "non-finite", "00/velodyne/000003.bin"
    ),
    "inf-point": Case(
        broken(point_value(4, float("inf")), "zip"), 422, "non-finite", "00/velodyne/000004.bin"
    ),
    # -- poses, calibration, times
    "pose-count-short": Case(
        broken(drop_last_line("poses.txt")), 422, "pose-count", "00/poses.txt"
    ),
    "pose-count-long": Case(
        broken(add_line("poses.txt", "1 0 0 0 0 1 0 0 0 0 1 0")), 422, "pose-count", "00/poses.txt"
    ),
    "pose-non-rigid": Case(broken(nonrigid_pose), 422, "non-rigid-pose", "00/poses.txt"),
    "pose-nan": Case(
        broken(replace_line("poses.txt", 1, "nan 0 0 0 0 1 0 0 0 0 1 0")),
        422,
        "non-finite",
        "00/poses.txt",
    ),
    "pose-garbage": Case(
        broken(replace_line("poses.txt", 0, "one two three")), 422, "unreadable", "00/poses.txt"
    ),
    "pose-columns": Case(
        broken(replace_line("poses.txt", 0, "1 0 0 0 0 1 0 0")),
        422,
        "unreadable",
        "00/poses.txt",
    ),
    "calib-no-tr": Case(broken(no_tr), 422, "calibration", "00/calib.txt"),
    "calib-non-rigid-tr": Case(broken(nonrigid_tr), 422, "non-rigid-pose", "00/calib.txt"),
    "calib-garbage": Case(
        broken(write_file("calib.txt", b"Tr: x y z\n")), 422, "calibration", "00/calib.txt"
    ),
    "times-count": Case(broken(drop_last_line("times.txt")), 422, "times-count", "00/times.txt"),
    "times-nan": Case(
        broken(replace_line("times.txt", 2, "nan")), 422, "non-finite", "00/times.txt"
    ),
    "times-inf": Case(
        broken(replace_line("times.txt", 0, "inf"), "tar"), 422, "non-finite", "00/times.txt"
    ),
    "times-garbage": Case(
        broken(replace_line("times.txt", 1, "soon")), 422, "unreadable", "00/times.txt"
    ),
    # -- unsafe members: traversal, links, devices
    "absolute-path": Case(
        crafted([member("/etc/evil.bin", size=4)], b"evil"), 422, "unsafe-member", "/etc/evil.bin"
    ),
    "dotdot": Case(
        crafted([member("00/../../evil.bin", size=4)], b"evil"),
        422,
        "unsafe-member",
        "00/../../evil.bin",
    ),
    "backslash": Case(
        crafted([member("00\\..\\evil.bin", size=4)], b"evil"),
        422,
        "unsafe-member",
        "00\\..\\evil.bin",
    ),
    "windows-drive": Case(
        crafted([member("C:/evil.bin", size=4)], b"evil"), 422, "unsafe-member", "C:/evil.bin"
    ),
    "symlink": Case(
        crafted([member("00/velodyne/000009.bin", tarfile.SYMTYPE, linkname="/etc/passwd")]),
        422,
        "unsafe-member",
        "00/velodyne/000009.bin",
    ),
    "hardlink": Case(
        crafted(
            [member("00/velodyne/000010.bin", tarfile.LNKTYPE, linkname="00/velodyne/000000.bin")]
        ),
        422,
        "unsafe-member",
        "00/velodyne/000010.bin",
    ),
    "char-device": Case(
        crafted([member("00/ttyS0", tarfile.CHRTYPE)]), 422, "unsafe-member", "00/ttyS0"
    ),
    "block-device": Case(
        crafted([member("00/sda", tarfile.BLKTYPE)]), 422, "unsafe-member", "00/sda"
    ),
    "fifo": Case(crafted([member("00/pipe", tarfile.FIFOTYPE)]), 422, "unsafe-member", "00/pipe"),
    "zip-symlink": Case(
        lambda seq, tmp: (zip_with_symlink(copy_sequence(seq, tmp / "00"), "00"), ZIP),
        422,
        "unsafe-member",
        "00/velodyne/link.bin",
    ),
    "zip-dotdot": Case(
        zipped({"00/velodyne/000000.bin": SCAN16, "00/../../evil.bin": b"x"}),
        422,
        "unsafe-member",
        "00/../../evil.bin",
    ),
    "zip-device": Case(zip_flagged(mode=0o020644), 422, "unsafe-member", "00/velodyne/000000.bin"),
    "zip-encrypted": Case(
        zip_flagged(flag_bits=0x1), 422, "unsafe-member", "00/velodyne/000000.bin"
    ),
    "file-and-folder": Case(
        only([sized("00/poses.txt", b"x"), sized("00/poses.txt/velodyne/000000.bin", SCAN16)]),
        422,
        "unsafe-member",
        "00/poses.txt/velodyne/000000.bin",
    ),
    # -- duplicates, names: odd unicode, not UTF-8, deep and long paths
    "tar-duplicate": Case(
        only([sized("00/velodyne/000000.bin", SCAN16), sized("00/velodyne/000000.bin", SCAN16)]),
        422,
        "unsafe-member",
        "00/velodyne/000000.bin",
    ),
    "zip-duplicate": Case(zip_duplicate, 422, "unsafe-member", "00/velodyne/000000.bin"),
    "not-utf8-unsafe": Case(
        only([sized("../\udcfe\udcff", b"x")], mode="w", **LATIN1),
        422,
        "unsafe-member",
        "../\\xfe\\xff",
    ),
    "not-utf8-scan": Case(
        crafted([member("00/velodyne/\udcff00000.bin", size=16)], bytes(16), **LATIN1),
        422,
        "unsafe-member",
        "00/velodyne/\\xff00000.bin",
    ),
    "control-char-scan": Case(
        crafted([member("00/velodyne/00\n0099.bin", size=16)], bytes(16)),
        422,
        "unsafe-member",
        "00/velodyne/00\\x0a0099.bin",
    ),
    "rtl-override-scan": Case(
        crafted([member("00/velodyne/\u202e000099.bin", size=16)], bytes(16)),
        422,
        "unsafe-member",
        "00/velodyne/\\u202e000099.bin",
    ),
    "deep-path": Case(
        only([sized(DEEP, SCAN16)], format=tarfile.PAX_FORMAT),
        422,
        "unsafe-member",
        mentions="longer than 1024",
    ),
    "long-component": Case(
        only([sized(LONG_PART, SCAN16)], format=tarfile.PAX_FORMAT),
        422,
        "unsafe-member",
        mentions="255 bytes",
    ),
    # -- size limits and bombs
    "too-large": Case(big_body, 413, "too-large", field="body", mentions="upload limit"),
    "too-many-members": Case(many_members, 413, "too-large", field="body", mentions="members"),
    "expansion-ratio": Case(ratio_bomb, 413, "too-large", "00/velodyne/000000.bin"),
    "expansion-size": Case(
        zip_size_bomb, 413, "too-large", "00/velodyne/000001.bin", mentions="6291456 bytes"
    ),
    "expansion-other-member": Case(bomb_other_member, 413, "too-large", "00/image_2/blob.png"),
    # -- truncation and corruption
    "truncated-gzip": Case(truncated("gz"), 422, "corrupt-archive", field="body"),
    "truncated-tar": Case(truncated("tar"), 422, "corrupt-archive"),
    "truncated-zip": Case(truncated("zip"), 422, "corrupt-archive", field="body"),
    "zip-bad-crc": Case(zip_bad_crc, 422, "corrupt-archive", "00/velodyne/000000.bin"),
    "gzip-not-tar": Case(
        raw(gzip.compress(b"this is not a tar archive" * 40), GZ),
        422,
        "corrupt-archive",
        field="body",
    ),
    # -- empty archives and layout
    "empty-body": Case(raw(b"", GZ), 422, "empty-body", field="body"),
    "empty-tar": Case(empty_tar, 422, "layout", "velodyne/"),
    "empty-zip": Case(empty_zip, 422, "layout", "velodyne/"),
    "no-velodyne": Case(
        zipped({"00/poses.txt": b"1 0 0 0 0 1 0 0 0 0 1 0\n"}), 422, "layout", "velodyne/"
    ),
    "two-sequences": Case(two_sequences, 422, "layout", "seqs/01/velodyne/"),
    # -- the request around the archive
    "wrong-content-type": Case(
        broken(lambda r: None),
        415,
        "unsupported-media-type",
        field="Content-Type",
        headers={"Content-Type": "text/plain"},
    ),
    "type-mismatch": Case(
        broken(lambda r: None),
        415,
        "unsupported-media-type",
        field="Content-Type",
        headers={"Content-Type": "application/zip"},
    ),
    "not-an-archive": Case(
        raw(b"hello, this is text" * 30, {"Content-Type": "application/octet-stream"}),
        415,
        "unsupported-media-type",
        field="Content-Type",
    ),
    "bad-idempotency-key": Case(
        broken(lambda r: None),
        422,
        "validation",
        field="Idempotency-Key",
        headers={"Idempotency-Key": "has space"},
    ),
    "long-idempotency-key": Case(
        broken(lambda r: None),
        422,
        "validation",
        field="Idempotency-Key",
        headers={"Idempotency-Key": "k" * 201},
    ),
    "multipart-no-file": Case(
        multipart([("other", "a.tar.gz", b"x")]), 422, "validation", field="file"
    ),
    "multipart-not-archive": Case(
        multipart([("file", "notes.txt", b"hello")]),
        415,
        "unsupported-media-type",
        "notes.txt",
    ),
}
