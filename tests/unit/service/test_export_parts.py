"""An export job's archive spliced from its chunks' parts is byte for byte the archive the
one streaming exporter writes, however the frames are cut into chunks."""

from __future__ import annotations

import io
import zipfile
from pathlib import Path

import numpy as np
import pytest

from app.loop.export import ExportFrame, ExportPlan, assemble_zip, encode_part, stream_zip
from app.storage import BlobStore


def _plan(store: BlobStore, min_conf: float) -> ExportPlan:
    """Two sequences: pseudo-labeled frames (labels, confidence, votes), a human frame and
    an unlabeled one, of different point counts."""
    rng = np.random.default_rng(0)
    frames = []
    for k in range(7):
        n = 50 + 13 * k
        folder, name = ("00" if k < 4 else "01"), f"{k:06d}"
        if k in (1, 5):
            lab = store.put_bytes(rng.integers(0, 60, n).astype("<u4").tobytes())
            frames.append(ExportFrame(folder, name, n, "human", lab, None, None, {}, k + 1))
        elif k == 3:
            frames.append(ExportFrame(folder, name, n, "none", None, None, None, {}, k + 1))
        else:
            lab = store.put_bytes(rng.integers(0, 60, n).astype("<u4").tobytes())
            conf = store.put_array(rng.random(n).astype(np.float32))
            votes = store.put_array(rng.integers(1, 3, n).astype(np.uint8))
            meta = {"label_set_id": 9, "model_version_id": 2, "mean_confidence": 0.1 * k}
            frames.append(ExportFrame(folder, name, n, "pseudo", lab, conf, votes, meta, k + 1))
    manifest = {"format": "semantickitti-predictions", "min_confidence": min_conf}
    return ExportPlan(frames, manifest, min_conf)


@pytest.mark.parametrize("compression", ["stored", "deflate"])
@pytest.mark.parametrize("cuts", [[7], [1, 1, 1, 1, 1, 1, 1], [3, 4], [2, 0, 5]])
def test_spliced_parts_equal_the_streamed_archive(
    tmp_path: Path, compression: str, cuts: list[int]
) -> None:
    store = BlobStore(tmp_path)
    plan = _plan(store, min_conf=0.3)
    whole = b"".join(stream_zip(store, plan, compression))
    parts, start = [], 0
    for i, n in enumerate(cuts):
        frames = plan.frames[start : start + n]
        start += n
        done: list[int] = []
        tag = {"job": 1, "chunk": i}
        parts.append(
            store.put_chunks(encode_part(store, frames, 0.3, compression, tag, done.append))
        )
        assert done == list(range(1, n + 1))
    spliced = b"".join(assemble_zip(store, plan, parts, compression))
    assert spliced == whole
    with zipfile.ZipFile(io.BytesIO(spliced)) as zf:
        assert zf.testzip() is None
        assert len([n for n in zf.namelist() if n.endswith(".label")]) == 7


def test_parts_of_two_jobs_over_the_same_frames_are_distinct_blobs(tmp_path: Path) -> None:
    """The tag makes each job's part its own blob: removing one job's parts after its
    archive is written never takes another job's."""
    store = BlobStore(tmp_path)
    plan = _plan(store, 0.0)
    a = store.put_chunks(encode_part(store, plan.frames, 0.0, "stored", {"job": 1, "chunk": 0}))
    b = store.put_chunks(encode_part(store, plan.frames, 0.0, "stored", {"job": 2, "chunk": 0}))
    assert a != b
    assert b"".join(assemble_zip(store, plan, [a])) == b"".join(assemble_zip(store, plan, [b]))
