"""Every bad upload is a 4xx problem+json naming the member/field, and changes nothing.

The archive cases are the corpus of :mod:`tests.integration.api.corpus`. Each case builds
its request body, snapshots row counts of every table and the storage listing, sends it,
and checks the answer (status, code, the member or field named, no server path shown) and
that the snapshot is unchanged afterwards, scratch space included.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from tests.integration.api.archives import copy_sequence, tar_bytes
from tests.integration.api.conftest import Api, assert_problem
from tests.integration.api.corpus import CASES, GZ, MAX_MEMBERS, append_bytes, unknown_label

JSON = "application/json"
SERVER_ENV = {"CONCORD_MAX_ARCHIVE_MEMBERS": str(MAX_MEMBERS)}


def assert_no_server_path(api: Api, r: httpx.Response) -> None:
    """No error body shows a folder of the server (nor the placeholder that hides one)."""
    text = r.content.decode("utf-8", "replace")
    for path in {str(api.server.data_dir), str(api.server.data_dir.resolve())}:
        assert path not in text, text
        assert path.replace("/", "\\/") not in text, text  # JSON may escape slashes
    assert "<storage>" not in text, text
    assert "/tmp/" not in text and "upload-" not in text, text


@pytest.fixture(scope="module")
def project(api: Api) -> int:
    return api.create_project("bad-inputs")


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_archive_is_rejected_and_leaves_nothing(
    api: Api, project: int, synth_seq: Path, tmp_path: Path, case: str
) -> None:
    spec = CASES[case]
    body, headers = spec.build(synth_seq, tmp_path)
    headers = {**headers, **spec.headers}
    before = api.snapshot()
    with api.client() as c:
        r = c.post(f"/api/v1/projects/{project}/sequences", content=body, headers=headers)
    problem: dict[str, Any] = assert_problem(r, spec.status)
    assert problem["code"] == spec.code, problem
    assert problem["instance"] == f"/api/v1/projects/{project}/sequences"
    if spec.member is not None:
        assert problem.get("member") == spec.member, problem
    elif spec.field is not None:
        assert problem.get("field") == spec.field, problem
    else:
        assert problem.get("member") or problem.get("field"), problem
    if problem.get("member"):
        assert len(problem["member"]) <= 200 and problem["member"].isprintable(), problem
    assert spec.mentions in problem["detail"], problem
    assert_no_server_path(api, r)
    assert api.snapshot() == before
    assert not list((api.server.storage_dir / "tmp").iterdir())  # scratch cleaned up


def test_validation_reports_every_problem(
    api: Api, project: int, synth_seq: Path, tmp_path: Path
) -> None:
    def two(root: Path) -> None:
        append_bytes("velodyne/000002.bin", b"\0\1\2")(root)
        unknown_label(root)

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
    if kind == "empty-scan":
        return {"scan": ("empty.bin", b"")}, {"pose": pose}, 422, "empty.bin"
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
    "empty-scan",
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
