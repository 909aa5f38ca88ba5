"""Sequence and frame uploads over HTTP, read back byte-identical; idempotency; splits."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from models.formats.pointfile import write_pcd, write_ply
from models.formats.semantickitti import read_bin, read_label
from models.sequence import Sequence
from tests.integration.api.archives import copy_sequence, tar_bytes, v7_tar_bytes, zip_bytes
from tests.integration.api.conftest import Api, assert_problem

GZ = {"Content-Type": "application/gzip"}


@pytest.fixture(scope="module")
def project(api: Api) -> int:
    return api.create_project("uploads")


def _upload(api: Api, project: int, body: bytes, headers: dict[str, str], name: str | None = None):
    params = {"name": name} if name else {}
    with api.client() as c:
        return c.post(
            f"/api/v1/projects/{project}/sequences", content=body, headers=headers, params=params
        )


@pytest.mark.parametrize("fmt", ["tar.gz", "tar", "zip", "v7-tar"])
def test_archive_upload_reads_back_byte_identical(
    api: Api, project: int, synth_seq: Path, tmp_path: Path, fmt: str
) -> None:
    # A distinct copy per format (times shifted) so each upload is new content.
    def shift(root: Path) -> None:
        times = np.loadtxt(root / "times.txt") + {"tar.gz": 1, "tar": 2, "zip": 3, "v7-tar": 4}[fmt]
        (root / "times.txt").write_text("".join(f"{t:.6e}\n" for t in times))

    seq_dir = copy_sequence(synth_seq, tmp_path / "00", shift)
    if fmt == "zip":
        body, ctype = zip_bytes(seq_dir, "sequences/00"), "application/zip"
    elif fmt == "v7-tar":  # no ustar magic: recognised by its header checksum
        body, ctype = v7_tar_bytes(seq_dir, "00"), "application/octet-stream"
        assert b"ustar" not in body
    else:
        body = tar_bytes(seq_dir, "00", "w:gz" if fmt == "tar.gz" else "w")
        ctype = "application/gzip" if fmt == "tar.gz" else "application/x-tar"
    r = _upload(api, project, body, {"Content-Type": ctype})
    assert r.status_code == 201, r.text
    seq = r.json()
    assert seq["name"] == "00" and seq["frame_count"] == 6 and seq["labeled_frames"] == 6
    local = Sequence(seq_dir)
    with api.client() as c:
        frames = c.get(f"/api/v1/sequences/{seq['id']}/frames").json()["items"]
        assert [f["index"] for f in frames] == list(range(6))
        for i, f in enumerate(frames):
            assert f["point_count"] == len(read_bin(local.scan_path(i)))
            assert f["split"] == "labeled" and f["has_label"]
            np.testing.assert_allclose(np.asarray(f["pose"]), local.poses[i], atol=1e-9)
            scan = c.get(f"/api/v1/sequences/{seq['id']}/frames/{i}/scan")
            assert scan.status_code == 200
            assert scan.content == local.scan_path(i).read_bytes()
            label = c.get(f"/api/v1/sequences/{seq['id']}/frames/{i}/label")
            assert label.content == local.label_path(i).read_bytes()
        one = c.get(f"/api/v1/sequences/{seq['id']}/frames/3").json()
        assert one["name"] == "000003" and one["time_s"] == pytest.approx(local.times[3])
        assert c.get(f"/api/v1/sequences/{seq['id']}").json()["content_hash"] == seq["content_hash"]
        listed = c.get(f"/api/v1/projects/{project}/sequences").json()["items"]
        assert seq["id"] in [s["id"] for s in listed]


def test_resent_upload_is_not_duplicated(
    api: Api, project: int, synth_seq: Path, tmp_path: Path
) -> None:
    def shift(root: Path) -> None:
        times = np.loadtxt(root / "times.txt") + 10
        (root / "times.txt").write_text("".join(f"{t:.6e}\n" for t in times))

    body = tar_bytes(copy_sequence(synth_seq, tmp_path / "s", shift), "s")
    first = _upload(api, project, body, {**GZ, "Idempotency-Key": "resend-1"})
    assert first.status_code == 201, first.text
    before = api.snapshot()
    again = _upload(api, project, body, {**GZ, "Idempotency-Key": "resend-1"})
    assert again.status_code == 200 and again.json()["id"] == first.json()["id"]
    # Same content without a key, or repacked as zip: still the same sequence.
    same = _upload(
        api, project, zip_bytes(tmp_path / "s", "s"), {"Content-Type": "application/zip"}
    )
    assert same.status_code == 200 and same.json()["id"] == first.json()["id"]
    assert api.snapshot() == before
    # The key reused for other content is a conflict, and stores nothing.
    other = tar_bytes(copy_sequence(synth_seq, tmp_path / "o"), "o")
    assert_problem(_upload(api, project, other, {**GZ, "Idempotency-Key": "resend-1"}), 409)
    assert api.snapshot() == before


def test_frame_by_frame_upload(api: Api, project: int, synth_seq: Path, tmp_path: Path) -> None:
    local = Sequence(synth_seq)
    with api.client() as c:
        r = c.post(f"/api/v1/projects/{project}/sequences", json={"name": "live"})
        assert r.status_code == 201, r.text
        sid = r.json()["id"]
        assert r.json()["source"] == "frames" and r.json()["frame_count"] == 0
        pts = [np.array(local.scan(i)) for i in range(3)]
        labels = [local.labels(i) for i in range(3)]
        write_pcd(tmp_path / "a.pcd", pts[1], labels[1])
        write_ply(tmp_path / "a.ply", pts[2])
        uploads = [
            {
                "files": {
                    "scan": ("000000.bin", pts[0].tobytes()),
                    "label": ("000000.label", labels[0].tobytes()),
                }
            },
            {"files": {"scan": ("a.pcd", (tmp_path / "a.pcd").read_bytes())}},
            {"files": {"scan": ("a.ply", (tmp_path / "a.ply").read_bytes())}},
        ]
        for i, up in enumerate(uploads):
            pose = json.dumps(local.poses[i].tolist())
            r = c.post(
                f"/api/v1/sequences/{sid}/frames",
                files=up["files"],
                data={"pose": pose, "time_s": str(0.1 * i)},
            )
            assert r.status_code == 201, r.text
            assert r.json()["index"] == i and r.json()["point_count"] == len(pts[i])
        # Resending frame 2 (same index, same content) is idempotent; different content conflicts.
        same = c.post(
            f"/api/v1/sequences/{sid}/frames",
            files=uploads[2]["files"],
            data={"pose": json.dumps(local.poses[2].tolist()), "index": "2"},
        )
        assert same.status_code == 200, same.text
        before = api.snapshot()
        clash = c.post(
            f"/api/v1/sequences/{sid}/frames",
            files=uploads[0]["files"],
            data={"pose": json.dumps(local.poses[0].tolist()), "index": "2"},
        )
        assert_problem(clash, 409)
        assert api.snapshot() == before
        frames = c.get(f"/api/v1/sequences/{sid}/frames").json()["items"]
        assert [f["split"] for f in frames] == ["labeled", "labeled", "unlabeled"]
        for i in range(3):
            scan = c.get(f"/api/v1/sequences/{sid}/frames/{i}/scan").content
            assert scan == pts[i].astype("<f4").tobytes()
            np.testing.assert_allclose(frames[i]["pose"], local.poses[i], atol=1e-12)
        lab = c.get(f"/api/v1/sequences/{sid}/frames/1/label").content
        assert np.array_equal(np.frombuffer(lab, "<u4"), labels[1])
        assert c.get(f"/api/v1/sequences/{sid}").json()["frame_count"] == 3


def test_split_endpoint(api: Api, synth_seq: Path, tmp_path: Path) -> None:
    pid = api.create_project("splits")
    body = tar_bytes(copy_sequence(synth_seq, tmp_path / "07"), "07")
    sid = _upload(api, pid, body, GZ).json()["id"]
    with api.client() as c:
        r = c.put(f"/api/v1/projects/{pid}/split", json={"labeled_percent": 20})
        assert r.status_code == 200, r.text
        assert r.json()["counts"] == {"labeled": 2, "unlabeled": 4, "validation": 0}
        r = c.put(
            f"/api/v1/projects/{pid}/split",
            json={"frames": [{"sequence_id": sid, "index": 5, "split": "validation"}]},
        )
        assert r.json()["counts"] == {"labeled": 2, "unlabeled": 3, "validation": 1}
        splits = [f["split"] for f in c.get(f"/api/v1/sequences/{sid}/frames").json()["items"]]
        assert splits == ["labeled", "labeled", "unlabeled", "unlabeled", "unlabeled", "validation"]
        bad = c.put(
            f"/api/v1/projects/{pid}/split",
            json={"frames": [{"sequence_id": sid, "index": 99, "split": "labeled"}]},
        )
        assert_problem(bad, 422, mentions="frames")
        assert_problem(c.put(f"/api/v1/projects/{pid}/split", json={}), 422)


def test_read_side_errors(api: Api, project: int) -> None:
    with api.client() as c:
        assert_problem(c.get("/api/v1/sequences/987654"), 404)
        assert_problem(c.get("/api/v1/sequences/987654/frames/0/scan"), 404)
        assert_problem(c.get("/api/v1/sequences/1/frames/-1"), 422)
        seqs = c.get(f"/api/v1/projects/{project}/sequences").json()["items"]
        sid = seqs[0]["id"]
        assert_problem(c.get(f"/api/v1/sequences/{sid}/frames/999/scan"), 404, mentions="999")
        page = c.get(f"/api/v1/sequences/{sid}/frames", params={"limit": 2}).json()
        assert len(page["items"]) == 2 and page["next_cursor"] == 1
        rest = c.get(f"/api/v1/sequences/{sid}/frames", params={"cursor": 1}).json()["items"]
        assert rest[0]["index"] == 2


def test_read_label_helper_matches(synth_seq: Path) -> None:
    # Guards the test data: labels exist and match the scans, so the comparisons mean something.
    local = Sequence(synth_seq)
    assert all(
        len(read_label(local.label_path(i))) == len(local.scan(i)) for i in range(len(local))
    )


def test_multipart_archive_upload(api: Api, project: int, synth_seq: Path, tmp_path: Path) -> None:
    def shift(root: Path) -> None:
        times = np.loadtxt(root / "times.txt") + 20
        (root / "times.txt").write_text("".join(f"{t:.6e}\n" for t in times))

    root = copy_sequence(synth_seq, tmp_path / "05", shift)
    body = tar_bytes(root, "05")
    url = f"/api/v1/projects/{project}/sequences"
    with api.client() as c:
        r = c.post(url, files={"file": ("05.tar.gz", body, "application/octet-stream")})
        assert r.status_code == 201, r.text
        assert r.json()["name"] == "05" and r.json()["frame_count"] == 6
        sid = r.json()["id"]
        scan = c.get(f"/api/v1/sequences/{sid}/frames/4/scan").content
        assert scan == (root / "velodyne/000004.bin").read_bytes()
        before = api.snapshot()
        assert_problem(
            c.post(url, files={"file": ("notes.txt", b"hi", "text/plain")}),
            415,
            mentions="notes.txt",
        )
        assert_problem(
            c.post(url, files={"other": ("05.tar.gz", body, "application/gzip")}),
            422,
            mentions="file",
        )
        assert api.snapshot() == before


def test_dataset_root_archive_with_extra_files(api: Api, synth_root: Path) -> None:
    # A whole dataset root (sequences/00/..., boxes/, synth.json): extra files are ignored.
    pid = api.create_project("dataset-root")
    body = tar_bytes(synth_root, "dataset")
    r = _upload(api, pid, body, GZ)
    assert r.status_code == 201, r.text
    assert r.json()["name"] == "00" and r.json()["frame_count"] == 6
