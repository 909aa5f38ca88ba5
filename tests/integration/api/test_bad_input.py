"""Every bad upload is a 4xx problem+json naming the member/field, and changes nothing.

Each case builds its request body, snapshots row counts of every table and the storage
listing, sends it, and checks the snapshot is unchanged afterwards.
"""

from __future__ import annotations

import gzip
import io
import json
import tarfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from tests.integration.api.archives import (
    copy_sequence,
    member,
    tar_bytes,
    tar_with,
    zip_members,
    zip_with_symlink,
)
from tests.integration.api.conftest import Api, assert_problem

GZ = {"Content-Type": "application/gzip"}
JSON = "application/json"
Case = tuple[bytes, dict[str, str], int, str]
Builder = Callable[[Path, Path], Case]


def _broken(mutate: Callable[[Path], None], mention: str, status: int = 422) -> Builder:
    def build(seq: Path, tmp: Path) -> Case:
        root = copy_sequence(seq, tmp / "00", mutate)
        return tar_bytes(root, "00"), GZ, status, mention

    return build


def _odd_size(root: Path) -> None:
    with open(root / "velodyne/000002.bin", "ab") as fh:
        fh.write(b"\x00\x01\x02")


def _short_labels(root: Path) -> None:
    p = root / "labels/000001.label"
    p.write_bytes(p.read_bytes()[:-4])


def _nan(root: Path) -> None:
    p = root / "velodyne/000003.bin"
    pts = np.fromfile(p, dtype=np.float32).reshape(-1, 4)
    pts[7, 1] = np.nan
    pts.tofile(p)


def _pose_count(root: Path) -> None:
    p = root / "poses.txt"
    p.write_text("".join(p.read_text().splitlines(keepends=True)[:-1]))


def _nonrigid(root: Path) -> None:
    p = root / "poses.txt"
    lines = p.read_text().splitlines()
    vals = [float(v) for v in lines[2].split()]
    vals[0] *= 3.0
    lines[2] = " ".join(f"{v:.9e}" for v in vals)
    p.write_text("\n".join(lines) + "\n")


def _unknown_label(root: Path) -> None:
    p = root / "labels/000000.label"
    lab = np.fromfile(p, dtype=np.uint32)
    lab[:5] = 999
    lab.tofile(p)


def _crafted(extra: list[tarfile.TarInfo], mention: str, data: bytes = b"") -> Builder:
    def build(seq: Path, tmp: Path) -> Case:
        root = copy_sequence(seq, tmp / "00")
        return tar_with(root, "00", extra, data), GZ, 422, mention

    return build


def _zip_symlink(seq: Path, tmp: Path) -> Case:
    body = zip_with_symlink(copy_sequence(seq, tmp / "00"), "00")
    return body, {"Content-Type": "application/zip"}, 422, "00/velodyne/link.bin"


def _zip_dotdot(seq: Path, tmp: Path) -> Case:
    body = zip_members({"00/velodyne/000000.bin": b"\x00" * 16, "00/../../evil.bin": b"x"})
    return body, {"Content-Type": "application/zip"}, 422, "00/../../evil.bin"


def _too_big(seq: Path, tmp: Path) -> Case:
    root = copy_sequence(seq, tmp / "00")
    rng = np.random.default_rng(0)
    (root / "velodyne/000099.bin").write_bytes(rng.bytes(3_300_000 // 16 * 16))
    return tar_bytes(root, "00", "w"), {"Content-Type": "application/x-tar"}, 413, "upload limit"


def _bomb_ratio(seq: Path, tmp: Path) -> Case:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tf:
        zeros = member("00/velodyne/000000.bin", size=5 * 1024 * 1024)
        tf.addfile(zeros, io.BytesIO(bytes(zeros.size)))
    return buf.getvalue(), GZ, 413, "00/velodyne/000000.bin"


def _bomb_other_member(seq: Path, tmp: Path) -> Case:
    # A huge member outside the sequence layout is never extracted, but still counts.
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tf:
        tf.add(copy_sequence(seq, tmp / "00"), arcname="00")
        junk = member("00/image_2/blob.png", size=8 * 1024 * 1024)
        tf.addfile(junk, io.BytesIO(bytes(junk.size)))
    return buf.getvalue(), GZ, 413, "00/image_2/blob.png"


def _bomb_size(seq: Path, tmp: Path) -> Case:
    rng = np.random.default_rng(1)
    body = zip_members(
        {
            "00/velodyne/000000.bin": rng.bytes(2_400_000 // 16 * 16),
            "00/velodyne/000001.bin": bytes(4 * 1024 * 1024),
        }
    )
    return body, {"Content-Type": "application/zip"}, 413, "6291456 bytes"


def _wrong_type(seq: Path, tmp: Path) -> Case:
    body = tar_bytes(copy_sequence(seq, tmp / "00"), "00")
    return body, {"Content-Type": "text/plain"}, 415, "Content-Type"


def _type_mismatch(seq: Path, tmp: Path) -> Case:
    body = tar_bytes(copy_sequence(seq, tmp / "00"), "00")
    return body, {"Content-Type": "application/zip"}, 415, "zip"


def _truncated_gzip(seq: Path, tmp: Path) -> Case:
    body = tar_bytes(copy_sequence(seq, tmp / "00"), "00")
    return body[: len(body) // 2], GZ, 422, "corrupt"


def _not_gzip_inside(seq: Path, tmp: Path) -> Case:
    return gzip.compress(b"this is not a tar archive" * 40), GZ, 422, "corrupt"


def _empty(seq: Path, tmp: Path) -> Case:
    return b"", GZ, 422, "empty"


def _no_velodyne(seq: Path, tmp: Path) -> Case:
    body = zip_members({"00/poses.txt": b"1 0 0 0 0 1 0 0 0 0 1 0\n"})
    return body, {"Content-Type": "application/zip"}, 422, "velodyne"


def _bad_idempotency_key(seq: Path, tmp: Path) -> Case:
    body = tar_bytes(copy_sequence(seq, tmp / "00"), "00")
    return body, {**GZ, "Idempotency-Key": "has space"}, 422, "Idempotency-Key"


CASES: dict[str, Builder] = {
    "odd-size-bin": _broken(_odd_size, "00/velodyne/000002.bin"),
    "label-count": _broken(_short_labels, "00/labels/000001.label"),
    "nan": _broken(_nan, "00/velodyne/000003.bin"),
    "pose-count": _broken(_pose_count, "00/poses.txt"),
    "non-rigid-pose": _broken(_nonrigid, "00/poses.txt"),
    "unknown-label": _broken(_unknown_label, "00/labels/000000.label"),
    "absolute-path": _crafted([member("/etc/evil.bin", size=4)], "/etc/evil.bin", b"evil"),
    "dotdot": _crafted([member("00/../../evil.bin", size=4)], "00/../../evil.bin", b"evil"),
    "symlink": _crafted(
        [member("00/velodyne/000009.bin", tarfile.SYMTYPE, linkname="/etc/passwd")],
        "00/velodyne/000009.bin",
    ),
    "hardlink": _crafted(
        [member("00/velodyne/000010.bin", tarfile.LNKTYPE, linkname="00/velodyne/000000.bin")],
        "00/velodyne/000010.bin",
    ),
    "device": _crafted([member("00/ttyS0", tarfile.CHRTYPE)], "00/ttyS0"),
    "fifo": _crafted([member("00/pipe", tarfile.FIFOTYPE)], "00/pipe"),
    "zip-symlink": _zip_symlink,
    "zip-dotdot": _zip_dotdot,
    "too-large": _too_big,
    "expansion-ratio": _bomb_ratio,
    "expansion-size": _bomb_size,
    "expansion-other-member": _bomb_other_member,
    "wrong-content-type": _wrong_type,
    "type-mismatch": _type_mismatch,
    "truncated-gzip": _truncated_gzip,
    "gzip-not-tar": _not_gzip_inside,
    "empty-body": _empty,
    "no-velodyne": _no_velodyne,
    "bad-idempotency-key": _bad_idempotency_key,
}


@pytest.fixture(scope="module")
def project(api: Api) -> int:
    return api.create_project("bad-inputs")


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_archive_is_rejected_and_leaves_nothing(
    api: Api, project: int, synth_seq: Path, tmp_path: Path, case: str
) -> None:
    body, headers, status, mention = CASES[case](synth_seq, tmp_path)
    before = api.snapshot()
    with api.client() as c:
        r = c.post(f"/api/v1/projects/{project}/sequences", content=body, headers=headers)
    problem = assert_problem(r, status, mentions=mention)
    assert problem["instance"] == f"/api/v1/projects/{project}/sequences"
    assert api.snapshot() == before
    assert not list((api.server.storage_dir / "tmp").iterdir())  # scratch cleaned up


def test_validation_reports_every_problem(
    api: Api, project: int, synth_seq: Path, tmp_path: Path
) -> None:
    def two(root: Path) -> None:
        _odd_size(root)
        _unknown_label(root)

    body = tar_bytes(copy_sequence(synth_seq, tmp_path / "00", two), "00")
    with api.client() as c:
        r = c.post(f"/api/v1/projects/{project}/sequences", content=body, headers=GZ)
    problem = assert_problem(r, 422)
    members = {e["member"] for e in problem["errors"]}
    assert {"00/velodyne/000002.bin", "00/labels/000000.label"} <= members


@pytest.mark.parametrize("declared", [True, False], ids=["content-length", "chunked"])
def test_json_body_over_the_cap_is_413_and_creates_nothing(api: Api, declared: bool) -> None:
    body = json.dumps({"name": "big", "review_settings": {"note": "x" * 70_000}}).encode()
    before = api.snapshot()
    with api.client() as c:
        # A generator body goes out chunked, without Content-Length: the stream is counted.
        content = body if declared else iter([body[:40_000], body[40_000:]])
        r = c.post("/api/v1/projects", content=content, headers={"Content-Type": JSON})
        problem = assert_problem(r, 413, mentions="body")
        assert str(64 * 1024) in problem["detail"]
        assert api.snapshot() == before
        # Under the cap the same route still works, with and without a content type.
        small = json.dumps({"name": f"small-{declared}"}).encode()
        assert c.post("/api/v1/projects", content=small, headers={"Content-Type": JSON}).is_success
        r = c.post("/api/v1/projects", content=iter([small]), headers={"Content-Type": JSON})
        assert r.status_code == 409  # same name again: the body arrived whole


def _frame_case(
    kind: str, seq: Path
) -> tuple[dict[str, tuple[str, bytes]], dict[str, str], int, str]:
    pts = np.fromfile(seq / "velodyne/000000.bin", dtype=np.float32).reshape(-1, 4)
    lab = np.fromfile(seq / "labels/000000.label", dtype=np.uint32)
    pose = json.dumps(np.eye(4).tolist())
    good = {"scan": ("000000.bin", pts.tobytes())}
    if kind == "suffix":
        return {"scan": ("scan.txt", b"1 2 3 4")}, {"pose": pose}, 415, "scan.txt"
    if kind == "pose-short":
        return good, {"pose": "1 2 3"}, 422, "pose"
    if kind == "pose-nonrigid":
        return good, {"pose": json.dumps((2 * np.eye(4)).tolist())}, 422, "pose"
    if kind == "pose-nan":
        return good, {"pose": "[[NaN,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]"}, 422, "pose"
    if kind == "label-count":
        files = {**good, "label": ("000000.label", lab[:-1].tobytes())}
        return files, {"pose": pose}, 422, "000000.label"
    if kind == "odd-size":
        return {"scan": ("000000.bin", pts.tobytes()[:-3])}, {"pose": pose}, 422, "000000.bin"
    if kind == "nan":
        bad = pts.copy()
        bad[3, 0] = np.inf
        return {"scan": ("x.bin", bad.tobytes())}, {"pose": pose}, 422, "x.bin"
    if kind == "bad-pcd":
        return {"scan": ("x.pcd", b"VERSION .7\nFIELDS x\nnonsense")}, {"pose": pose}, 422, "x.pcd"
    if kind == "unknown-label":
        files = {**good, "label": ("000000.label", np.full_like(lab, 999).tobytes())}
        return files, {"pose": pose}, 422, "000000.label"
    if kind == "no-pose":
        return good, {}, 422, "pose"
    raise AssertionError(kind)


FRAME_CASES = [
    "suffix",
    "pose-short",
    "pose-nonrigid",
    "pose-nan",
    "label-count",
    "odd-size",
    "nan",
    "bad-pcd",
    "unknown-label",
    "no-pose",
]


@pytest.mark.parametrize("kind", FRAME_CASES)
def test_bad_frame_upload(api: Api, project: int, synth_seq: Path, kind: str) -> None:
    with api.client() as c:
        seq = c.post(
            f"/api/v1/projects/{project}/sequences", json={"name": f"frames-{kind}"}
        ).json()
        files, data, status, mention = _frame_case(kind, synth_seq)
        before = api.snapshot()
        r = c.post(f"/api/v1/sequences/{seq['id']}/frames", files=files, data=data)
        assert_problem(r, status, mentions=mention)
        assert api.snapshot() == before
        assert c.get(f"/api/v1/sequences/{seq['id']}").json()["frame_count"] == 0


def test_archive_sequences_are_immutable(
    api: Api, project: int, synth_seq: Path, tmp_path: Path
) -> None:
    body = tar_bytes(copy_sequence(synth_seq, tmp_path / "00"), "00")
    with api.client() as c:
        sid = c.post(f"/api/v1/projects/{project}/sequences", content=body, headers=GZ).json()["id"]
        files, *_ = _frame_case("pose-short", synth_seq)
        r = c.post(
            f"/api/v1/sequences/{sid}/frames",
            files=files,
            data={"pose": json.dumps(np.eye(4).tolist())},
        )
        assert_problem(r, 409, mentions="immutable")
