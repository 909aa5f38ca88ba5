"""Sequence uploads: stream an archive to disk, unpack it safely, validate it whole, store it.

Order of work, so that nothing becomes visible (or is stored) unless all of it is valid:

1. :func:`receive_body` streams the request body into a scratch file, counting bytes
   (413 past ``CONCORD_MAX_UPLOAD_BYTES``) and hashing; the body is never held in memory.
2. :func:`unpack` checks every member header first (absolute paths, ``..``, symlinks, hard
   links, devices, member count, declared sizes) and then extracts the sequence files while
   counting real bytes against ``CONCORD_MAX_EXPANDED_BYTES`` and the expansion ratio
   ``CONCORD_MAX_EXPANSION_RATIO`` (413); every rejection names the member.
3. :func:`validate_unpacked` runs :func:`models.validation.examine_sequence` and reports the
   first problem with the member path inside the archive (422), all problems in ``errors``.
4. :func:`store_sequence` hashes the files into a canonical content hash, returns the
   existing sequence for a repeated upload (same ``Idempotency-Key`` or same content), and
   otherwise moves the files into the blob store and inserts all rows in one transaction.
"""

from __future__ import annotations

import contextlib
import gzip
import hashlib
import re
import stat
import tarfile
import zipfile
import zlib
from collections.abc import AsyncIterator, Iterator
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import IO, Any, Literal

import numpy as np
from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session
from starlette.datastructures import UploadFile as StarletteUploadFile
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import Request

from app.db.audit import record
from app.db.tables import FrameRow, SequenceRow
from app.enums import Split
from app.problems import Problem, printable
from app.storage import CHUNK, BlobStore, sha256_file
from models.classmap import ClassMap
from models.errors import DataError, EmptyScanError
from models.validation import SequenceReport, examine_sequence

ArchiveKind = Literal["tar", "zip"]

# Declared type -> archive kind. application/octet-stream is sniffed from the magic bytes.
CONTENT_TYPES: dict[str, ArchiveKind | None] = {
    "application/x-tar": "tar",
    "application/tar": "tar",
    "application/gzip": "tar",
    "application/x-gzip": "tar",
    "application/x-gtar": "tar",
    "application/x-compressed-tar": "tar",
    "application/tar+gzip": "tar",
    "application/zip": "zip",
    "application/x-zip-compressed": "zip",
    "application/octet-stream": None,
}
SEQUENCE_FILES = ("poses.txt", "calib.txt", "times.txt")
IDEMPOTENCY_KEY_MAX = 200
IDEMPOTENCY_KEY_PATTERN = r"^[\x21-\x7e]+$"  # printable ASCII, no space
IDEMPOTENCY_KEY_RE = re.compile(IDEMPOTENCY_KEY_PATTERN)
MAX_REPORTED = 20
# Longest member path (characters) and path component (bytes, the usual NAME_MAX) read from
# an archive: longer ones cannot be unpacked on common filesystems.
MAX_MEMBER_PATH = 1024
MAX_NAME_BYTES = 255


@dataclass(frozen=True)
class Limits:
    """Upload limits (from settings): bytes on the wire, bytes unpacked, ratio, members."""

    max_upload_bytes: int
    max_expanded_bytes: int
    max_expansion_ratio: float
    max_members: int


@dataclass(frozen=True)
class Received:
    path: Path
    size: int


# ---------------------------------------------------------------------------- 1. body
def archive_kind(content_type: str | None) -> ArchiveKind | None:
    """The archive kind a declared content type promises (``None``: sniff); 415 otherwise."""
    base = (content_type or "").split(";")[0].strip().lower()
    if base not in CONTENT_TYPES:
        raise Problem(
            415,
            "unsupported-media-type",
            f"content type {base or '(none)'!r} is not an archive; send one of "
            f"{', '.join(CONTENT_TYPES)} (a .tar, .tar.gz or .zip of a sequence folder)",
            field="Content-Type",
        )
    return CONTENT_TYPES[base]


def check_declared_length(header: str | None, limit: int) -> None:
    """413 up front when ``Content-Length`` already exceeds ``limit``."""
    if header is None:
        return
    try:
        declared = int(header)
    except ValueError:
        raise Problem(
            400, "bad-header", "Content-Length is not a number", field="Content-Length"
        ) from None
    if declared > limit:
        raise too_large(
            f"body of {declared} bytes exceeds the upload limit of {limit} bytes", field="body"
        )


def too_large(detail: str, **extra: Any) -> Problem:
    return Problem(413, "too-large", detail, **extra)


async def receive_body(stream: AsyncIterator[bytes], dest: Path, limit: int) -> Received:
    """Write the request body to ``dest`` chunk by chunk; 413 once it passes ``limit`` bytes.

    The body is not hashed: the files unpacked from it are (the blob ids), and a sequence is
    known by those (:func:`content_hash`)."""
    size = 0
    with open(dest, "wb") as fh:
        async for chunk in stream:
            size += len(chunk)
            if size > limit:
                raise too_large(f"body exceeds the upload limit of {limit} bytes", field="body")
            fh.write(chunk)
    if size == 0:
        raise Problem(422, "empty-body", "the request body is empty; send an archive", field="body")
    return Received(dest, size)


ARCHIVE_SUFFIXES: dict[str, ArchiveKind] = {
    ".zip": "zip",
    ".tar": "tar",
    ".tgz": "tar",
    ".tar.gz": "tar",
    ".gz": "tar",
}
FORM_FIELDS = ("file", "archive")
MAX_FORM_FIELDS = 8  # form fields besides the archive (the OpenAPI document says so too)


async def receive_form(
    request: Request, dest: Path, limit: int
) -> tuple[Received, ArchiveKind | None]:
    """A ``multipart/form-data`` upload: the archive in field ``file`` (or ``archive``).

    The kind comes from the part's content type, else its filename suffix; 415 otherwise.
    """
    try:
        form = await request.form(max_files=1, max_fields=MAX_FORM_FIELDS)
    except StarletteHTTPException as exc:  # too many parts, or a malformed form
        raise Problem(
            422,
            "validation",
            f"multipart form: {exc.detail} (one archive file and at most {MAX_FORM_FIELDS} "
            "other fields)",
            field="body",
        ) from None
    try:
        part = next((form[f] for f in FORM_FIELDS if f in form), None)
        if not isinstance(part, StarletteUploadFile):
            raise Problem(
                422,
                "validation",
                "multipart upload needs the archive in form field 'file'",
                field="file",
            )
        declared = CONTENT_TYPES.get((part.content_type or "").split(";")[0].strip().lower())
        if declared is None:
            fname = (part.filename or "").lower()
            suffix = next(
                (x for x in sorted(ARCHIVE_SUFFIXES, key=len, reverse=True) if fname.endswith(x)),
                None,
            )
            if (
                suffix is None
                and (part.content_type or "").split(";")[0].strip().lower() not in CONTENT_TYPES
            ):
                raise Problem(
                    415,
                    "unsupported-media-type",
                    f"{part.filename or 'file'}: not a .tar, .tar.gz or .zip archive",
                    field="file",
                    member=part.filename or "file",
                )
            declared = ARCHIVE_SUFFIXES[suffix] if suffix else None

        async def chunks() -> AsyncIterator[bytes]:
            while chunk := await part.read(CHUNK):
                yield chunk

        return await receive_body(chunks(), dest, limit), declared
    finally:
        await form.close()


def _tar_header(block: bytes) -> bool:
    """Whether a 512-byte block is a tar header (any format: v7, ustar, GNU, pax) or the
    all-zero block that ends (or, alone, makes up) an empty archive."""
    if len(block) < 512:
        return False
    if block.count(0) == 512:
        return True
    try:
        tarfile.TarInfo.frombuf(block, "utf-8", "surrogateescape")
    except tarfile.HeaderError:
        return False
    return True


def sniff(path: Path) -> ArchiveKind | None:
    """Archive kind from magic bytes: zip (``PK``), gzip (assumed tar.gz) or a tar header
    with a valid checksum (v7 tars have no ``ustar`` magic)."""
    with open(path, "rb") as fh:
        head = fh.read(512)
    if head[:4] in (b"PK\x03\x04", b"PK\x05\x06"):
        return "zip"
    if head[:2] == b"\x1f\x8b" or head[257:262] == b"ustar" or _tar_header(head):
        return "tar"
    return None


# ---------------------------------------------------------------------------- 2. unpack
@dataclass(frozen=True)
class Member:
    """One regular file of the archive that belongs to the sequence."""

    name: str  # normalised member path inside the archive
    size: int
    sha256: str  # of its bytes, taken while unpacking (the blob id it becomes)


def _unsafe(raw: str, reason: str) -> Problem:
    shown = printable(raw)
    return Problem(422, "unsafe-member", f"{shown}: {reason}", member=shown, reason=reason)


def _not_utf8(raw: str) -> bool:
    """Whether the name held bytes that are not UTF-8 (decoded as surrogate escapes)."""
    return any("\udc80" <= ch <= "\udcff" for ch in raw)


def safe_member_name(raw: str, is_dir: bool = False) -> str:
    """Normalised relative POSIX path of a member, or 422 naming it (absolute, ``..``, ...).

    The name shown in the error is :func:`app.problems.printable` (bytes that are not
    UTF-8 as ``\\xNN``, long names shortened)."""
    if not raw or "\x00" in raw:
        raise _unsafe(raw, "empty member name or NUL in it")
    if _not_utf8(raw):
        raise _unsafe(raw, "member name is not valid UTF-8")
    if len(raw) > MAX_MEMBER_PATH:
        raise _unsafe(raw, f"member path longer than {MAX_MEMBER_PATH} characters")
    if any(len(part.encode()) > MAX_NAME_BYTES for part in raw.split("/")):
        raise _unsafe(raw, f"a path component is longer than {MAX_NAME_BYTES} bytes")
    if "\\" in raw:
        raise _unsafe(raw, "backslash in member path")
    if raw.startswith("/") or re.match(r"^[A-Za-z]:", raw):
        raise _unsafe(raw, "absolute path in archive")
    parts = [p for p in PurePosixPath(raw).parts if p not in ("", ".")]
    if ".." in parts:
        raise _unsafe(raw, "'..' in archive member path")
    if not parts and not is_dir:  # "./" directory entries are common and harmless
        raise _unsafe(raw, "member path names no file")
    return "/".join(parts)


def _relevant(name: str) -> str | None:
    """The sequence root prefix if ``name`` is a sequence file (scan, label, metadata)."""
    p = PurePosixPath(name)
    if len(p.parts) >= 2 and p.parts[-2] in ("velodyne", "labels"):
        suffix = ".bin" if p.parts[-2] == "velodyne" else ".label"
        if p.suffix.lower() == suffix:
            return "/".join(p.parts[:-2])
        return None
    if p.name in SEQUENCE_FILES:
        return "/".join(p.parts[:-1])
    return None


class _Budget:
    """Running count of unpacked bytes against the size and ratio limits."""

    def __init__(self, limits: Limits, archive_size: int) -> None:
        self.limit = min(limits.max_expanded_bytes, int(limits.max_expansion_ratio * archive_size))
        self.by_ratio = self.limit < limits.max_expanded_bytes
        self.limits = limits
        self.used = 0

    def take(self, n: int, member: str) -> None:
        self.used += n
        if self.used > self.limit:
            what = (
                f"expansion ratio {self.limits.max_expansion_ratio:g}"
                if self.by_ratio
                else f"{self.limits.max_expanded_bytes} bytes"
            )
            raise too_large(
                f"{member}: archive expands past the limit of {what}",
                member=member,
                reason="expansion limit",
            )


def _copy(src: IO[bytes], dest: Path, budget: _Budget, member: str) -> str:
    """Write ``src`` to ``dest`` within the budget; returns the sha256 of the bytes (hashed
    on the way, so storing them needs no second read)."""
    digest = hashlib.sha256()
    try:
        dest.parent.mkdir(parents=True, exist_ok=True)
        with open(dest, "wb") as out:
            for chunk in iter(lambda: src.read(CHUNK), b""):
                budget.take(len(chunk), member)
                digest.update(chunk)
                out.write(chunk)
        return digest.hexdigest()
    except OSError as exc:
        # e.g. a file and a folder of the same name; the reason only, never the scratch path
        reason = f"cannot be unpacked ({exc.strerror or type(exc).__name__})"
        shown = printable(member)
        raise Problem(
            422, "unsafe-member", f"{shown}: {reason}", member=shown, reason=reason
        ) from None


def _raw_size(field: bytes) -> int | None:
    """A tar header's size field (octal, or GNU base-256); ``None`` when unreadable."""
    if field[:1] in (b"\x80", b"\xff"):
        return int.from_bytes(field[1:], "big", signed=field[:1] == b"\xff")
    text = field.rstrip(b"\x00 ").lstrip(b" ")
    try:
        return int(text or b"0", 8)
    except ValueError:
        return None


def count_tar_members(path: Path, limit: int) -> int:
    """Members of a tar or tar.gz counted from the raw headers, before anything is parsed
    or unpacked; 413 as soon as the count passes ``limit``.

    A header walk skips each member's data without decoding names or building
    ``TarInfo`` objects, so an archive of a million empty members costs a fraction of a
    second to refuse. pax and GNU long-name headers belong to the member after them and
    are not counted; the walk stops where ``tarfile`` would (a zero or invalid block).
    """
    with open(path, "rb") as fh:
        gz = fh.read(2) == b"\x1f\x8b"
    count = 0
    with gzip.open(path, "rb") if gz else open(path, "rb") as fh:
        while True:
            block = fh.read(512)
            if len(block) < 512 or block.count(0) == 512:
                return count
            stored = _raw_size(block[148:156])
            if stored is None or stored != sum(block) - sum(block[148:156]) + 8 * 32:
                return count  # not a header: tarfile reports what is wrong
            size = _raw_size(block[124:136])
            if size is None or size < 0:
                return count
            if block[156:157] not in (b"x", b"g", b"L", b"K"):
                count += 1
                if count > limit:
                    raise too_large(f"archive has more than {limit} members", field="body")
            fh.seek(-(-size // 512) * 512, 1)


CORRUPT = (tarfile.TarError, zipfile.BadZipFile, zlib.error, EOFError)


@contextlib.contextmanager
def _corrupt_names(member: str) -> Iterator[None]:
    """A member whose data is truncated or fails its checksum: 422 naming it."""
    try:
        yield
    except CORRUPT as exc:
        shown = printable(member)
        raise Problem(
            422,
            "corrupt-archive",
            f"{shown}: archive is corrupt or truncated in this member ({exc})",
            member=shown,
            reason="corrupt or truncated",
        ) from None


def _check_extracted_name(raw: str) -> None:
    """Sequence files (the members that are unpacked and stored) need printable names:
    control and invisible format characters (e.g. a right-to-left override) would
    disguise a frame's name. Other members are only checked for safety."""
    if not raw.isprintable():
        raise _unsafe(raw, "control or invisible character in a sequence file name")


def _tar_members(tf: tarfile.TarFile, limits: Limits) -> Iterator[tuple[tarfile.TarInfo, str]]:
    count = 0
    seen: set[str] = set()
    for info in tf:
        count += 1
        if count > limits.max_members:  # counted up front already; kept as the invariant
            raise too_large(f"archive has more than {limits.max_members} members", field="body")
        name = safe_member_name(info.name, info.isdir())
        if info.issym() or info.islnk():
            raise _unsafe(info.name, ("symbolic" if info.issym() else "hard") + " link in archive")
        if info.isdir():
            continue
        if not info.isfile():
            raise _unsafe(info.name, "device, FIFO or other special file in archive")
        if name in seen:  # tar would let the last copy win silently
            raise _unsafe(info.name, "duplicate member name")
        seen.add(name)
        yield info, name


def _unpack_tar(path: Path, dest: Path, limits: Limits, budget: _Budget) -> list[Member]:
    count_tar_members(path, limits.max_members)
    members: list[Member] = []
    with tarfile.open(path, mode="r:*") as tf:
        for info, name in _tar_members(tf, limits):
            if _relevant(name) is None:
                # Not extracted, but reading past it still costs decompression: count it.
                budget.take(info.size, name)
                continue
            _check_extracted_name(info.name)
            src = tf.extractfile(info)
            assert src is not None  # regular file
            with _corrupt_names(name):
                sha = _copy(src, dest / name, budget, name)
            members.append(Member(name, info.size, sha))
    return members


def _unpack_zip(path: Path, dest: Path, limits: Limits, budget: _Budget) -> list[Member]:
    members: list[Member] = []
    with zipfile.ZipFile(path) as zf:
        infos = zf.infolist()
        if len(infos) > limits.max_members:
            raise too_large(
                f"archive has {len(infos)} members, more than {limits.max_members}", field="body"
            )
        seen: set[str] = set()
        checked: list[tuple[zipfile.ZipInfo, str]] = []
        declared = 0
        for info in infos:  # every header first: reject before writing anything
            name = safe_member_name(info.filename, info.is_dir())
            mode = info.external_attr >> 16
            if stat.S_ISLNK(mode):
                raise _unsafe(info.filename, "symbolic link in archive")
            if info.is_dir():
                continue
            if stat.S_IFMT(mode) not in (0, stat.S_IFREG):  # many zips set no type bits
                raise _unsafe(info.filename, "special file in archive")
            if info.flag_bits & 0x1:
                raise _unsafe(info.filename, "encrypted member")
            if name in seen:
                raise _unsafe(info.filename, "duplicate member name")
            seen.add(name)
            declared += info.file_size
            if declared > budget.limit:
                budget.take(declared, name)  # raises with the limit that was hit
            checked.append((info, name))
        for info, name in checked:
            if _relevant(name) is None:
                continue
            _check_extracted_name(info.filename)
            with _corrupt_names(name), zf.open(info) as src:
                sha = _copy(src, dest / name, budget, name)
            members.append(Member(name, info.file_size, sha))
    return members


def unpack(
    received: Received, declared: ArchiveKind | None, dest: Path, limits: Limits
) -> tuple[Path, dict[str, str]]:
    """Extract the sequence files of the archive into ``dest``; returns the sequence folder
    and the sha256 of each file extracted under it (by path relative to that folder).

    The archive must hold exactly one SemanticKITTI sequence folder (``velodyne/``, optional
    ``labels/``, ``poses.txt``, ``calib.txt``, ``times.txt``), at its top level or below
    (e.g. ``sequences/08/``). Other files are checked for safety but not extracted.
    """
    kind = sniff(received.path)
    if kind is None or (declared is not None and declared != kind):
        expected = declared or "tar, tar.gz or zip"
        raise Problem(
            415,
            "unsupported-media-type",
            f"body is not a {expected} archive (content does not match the declared type)",
            field="Content-Type",
        )
    budget = _Budget(limits, received.size)
    try:
        members = (_unpack_tar if kind == "tar" else _unpack_zip)(
            received.path, dest, limits, budget
        )
    except CORRUPT as exc:
        raise Problem(
            422, "corrupt-archive", f"archive is corrupt or truncated: {exc}", field="body"
        ) from None
    except (OSError, NotImplementedError) as exc:
        # The reason only: str(exc) of an OSError shows the scratch path.
        reason = getattr(exc, "strerror", None) or type(exc).__name__
        raise Problem(
            422, "corrupt-archive", f"archive cannot be unpacked: {reason}", field="body"
        ) from None
    # A sequence root is the folder holding velodyne/; files under other roots are ignored.
    roots = sorted(
        {"/".join(PurePosixPath(m.name).parts[:-2]) for m in members if m.name.endswith(".bin")}
    )
    if not roots:
        raise Problem(
            422,
            "layout",
            "archive holds no sequence folder (expected velodyne/NNNNNN.bin, optional labels/, "
            "poses.txt, calib.txt, times.txt)",
            member="velodyne/",
            reason="no scans",
        )
    if len(roots) > 1:
        raise Problem(
            422,
            "layout",
            f"archive holds {len(roots)} sequence folders ({', '.join(r or '.' for r in roots)}); "
            "upload one sequence per request",
            member=f"{roots[1]}/velodyne/",
            reason="more than one sequence folder",
        )
    prefix = f"{roots[0]}/" if roots[0] else ""
    hashes = {m.name[len(prefix) :]: m.sha256 for m in members if m.name.startswith(prefix)}
    return (dest / roots[0] if roots[0] else dest), hashes


# ---------------------------------------------------------------------------- 3. validate
def member_of(path: str | Path, dest: Path) -> str:
    """Archive member name of an unpacked path (falls back to the path itself)."""
    try:
        return Path(path).resolve().relative_to(dest.resolve()).as_posix()
    except ValueError:
        return Path(path).name  # never a server path


def data_problem(errors: list[DataError], dest: Path, status: int = 422) -> Problem:
    """422 naming the first problem's member; all problems (up to 20) in ``errors``."""
    listed = [
        {"member": member_of(e.path, dest), "reason": e.reason, "code": e.code}
        for e in errors[:MAX_REPORTED]
    ]
    first = listed[0]
    more = f" (and {len(errors) - 1} more problems)" if len(errors) > 1 else ""
    return Problem(
        status,
        errors[0].code,
        f"{first['member']}: {first['reason']}{more}",
        member=first["member"],
        reason=first["reason"],
        errors=listed,
    )


EMPTY_SCAN = "scan has no points (a frame needs at least one point)"


def validate_unpacked(root: Path, dest: Path, class_map: ClassMap) -> SequenceReport:
    """Validate the unpacked sequence folder; 422 naming the member at fault.

    Scans with no points are refused too: a frame without points cannot be trained on,
    pseudo-labeled or reviewed, so the service never stores one."""
    report = examine_sequence(root, class_map, check_points=True)
    empty = [
        EmptyScanError(root / "velodyne" / f"{report.frame_names[i]}.bin", EMPTY_SCAN)
        for i in np.flatnonzero(report.point_counts == 0)
    ]
    problems = [*empty, *report.problems]
    if problems:
        raise data_problem(problems, dest)
    return report


# ---------------------------------------------------------------------------- 4. store
@dataclass(frozen=True)
class StoredSequence:
    sequence: SequenceRow
    created: bool


def _file_hashes(
    root: Path, report: SequenceReport, known: dict[str, str] | None = None
) -> dict[str, str]:
    """``{relative path: sha256}`` of every sequence file, in a canonical order; a file
    in ``known`` (hashed while it was unpacked) is not read again."""
    rels = [f"velodyne/{n}.bin" for n in report.frame_names]
    rels += [
        f"labels/{n}.label"
        for n in report.frame_names
        if (root / "labels" / f"{n}.label").is_file()
    ]
    rels += [f for f in SEQUENCE_FILES if (root / f).is_file()]
    known = known or {}
    return {rel: known.get(rel) or sha256_file(root / rel) for rel in rels}


def content_hash(hashes: dict[str, str]) -> str:
    """Canonical hash of a sequence: independent of archive format, order and compression."""
    text = "".join(f"{rel}\0{h}\n" for rel, h in sorted(hashes.items()))
    return hashlib.sha256(text.encode()).hexdigest()


def find_existing(
    session: Session, project_id: int, idempotency_key: str | None, chash: str
) -> SequenceRow | None:
    """The sequence a repeated upload refers to; 409 when the key was used for other content."""
    if idempotency_key is not None:
        row = session.scalar(
            select(SequenceRow).where(
                SequenceRow.project_id == project_id, SequenceRow.idempotency_key == idempotency_key
            )
        )
        if row is not None:
            if row.content_hash != chash:
                raise Problem(
                    409,
                    "idempotency-conflict",
                    f"Idempotency-Key {idempotency_key!r} was used for a different upload "
                    f"(sequence {row.id})",
                    field="Idempotency-Key",
                )
            return row
    return session.scalar(
        select(SequenceRow).where(
            SequenceRow.project_id == project_id, SequenceRow.content_hash == chash
        )
    )


def store_sequence(
    session: Session,
    store: BlobStore,
    project_id: int,
    root: Path,
    report: SequenceReport,
    name: str,
    idempotency_key: str | None,
    known_hashes: dict[str, str] | None = None,
) -> StoredSequence:
    """Insert the validated sequence (or return the one it duplicates) and move its blobs in.

    Blobs are content-addressed, so moving them in before the rows commit is harmless: a
    failed insert leaves only blobs identical to ones a retry writes. Frames with a label
    file start in the ``labeled`` split (``D^l``), the others ``unlabeled``.
    ``known_hashes``: sha256 by path relative to ``root``, taken while unpacking.
    """
    hashes = _file_hashes(root, report, known_hashes)
    chash = content_hash(hashes)
    existing = find_existing(session, project_id, idempotency_key, chash)
    if existing is not None:
        return StoredSequence(existing, created=False)
    store.adopt_many({root / rel: h for rel, h in hashes.items()})
    n = len(report.frame_names)
    poses = report.poses_lidar if report.poses_lidar is not None else np.tile(np.eye(4), (n, 1, 1))
    times = report.times
    seq = SequenceRow(
        project_id=project_id,
        name=name,
        frame_count=n,
        content_hash=chash,
        idempotency_key=idempotency_key,
        calib_blob=hashes.get("calib.txt"),
        poses_blob=hashes.get("poses.txt"),
        times_blob=hashes.get("times.txt"),
        source="archive",
    )
    for i, stem in enumerate(report.frame_names):
        label_blob = hashes.get(f"labels/{stem}.label")
        seq.frames.append(
            FrameRow(
                index=i,
                name=stem,
                point_count=int(report.point_counts[i]),
                scan_blob=hashes[f"velodyne/{stem}.bin"],
                pose=poses[i].tolist(),
                time_s=None if times is None else float(times[i]),
                label_blob=label_blob,
                split=Split.LABELED if label_blob else Split.UNLABELED,
            )
        )
    try:
        with session.begin_nested():
            session.add(seq)
    except IntegrityError:
        # A concurrent identical upload won the race: return its row.
        row = find_existing(session, project_id, idempotency_key, chash)
        if row is None:
            raise
        return StoredSequence(row, created=False)
    return StoredSequence(seq, created=True)


@dataclass(frozen=True)
class IngestRequest:
    """What an archive upload asks for, once its body is on disk."""

    project_id: int
    received: Received
    declared: ArchiveKind | None
    limits: Limits
    class_map: ClassMap
    name: str | None
    idempotency_key: str | None


def ingest_archive(
    session: Session, store: BlobStore, req: IngestRequest, scratch: Path, actor_key_id: int
) -> StoredSequence:
    """Unpack, validate and store a received archive; commits. Raises :class:`Problem`."""
    dest = scratch / "x"
    dest.mkdir()
    root, hashes = unpack(req.received, req.declared, dest, req.limits)
    report = validate_unpacked(root, dest, req.class_map)
    if req.name or root != dest:
        name = req.name or root.name
    else:  # a sequence at the archive's top level: named by its content
        name = f"upload-{content_hash(_file_hashes(root, report, hashes))[:8]}"
    stored = store_sequence(
        session, store, req.project_id, root, report, name, req.idempotency_key, hashes
    )
    if stored.created:
        record(
            session,
            actor_key_id,
            "sequence.upload",
            "sequence",
            stored.sequence.id,
            frames=stored.sequence.frame_count,
            bytes=req.received.size,
        )
    session.commit()
    return stored


def check_idempotency_key(value: str | None) -> str | None:
    """The header value if printable ASCII of 1-200 chars; 422 otherwise."""
    if value is None:
        return None
    if len(value) > IDEMPOTENCY_KEY_MAX or not IDEMPOTENCY_KEY_RE.match(value):
        raise Problem(
            422,
            "validation",
            "Idempotency-Key must be 1-200 printable ASCII characters",
            field="Idempotency-Key",
        )
    return value
