"""Concurrency: 20 parallel uploads all land (none lost, none duplicated), and parallel
re-sends of one upload create exactly one sequence."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np
import pytest

from tests.integration.api.archives import copy_sequence, tar_bytes
from tests.integration.api.conftest import Api

N_PARALLEL = 20
GZ = {"Content-Type": "application/gzip"}


def _distinct_archives(synth_seq: Path, tmp: Path, n: int) -> list[bytes]:
    """``n`` archives of the synthetic sequence, each with its own times (so new content)."""
    out = []
    for i in range(n):

        def shift(root: Path, i: int = i) -> None:
            times = np.loadtxt(root / "times.txt") + 100 + i
            (root / "times.txt").write_text("".join(f"{t:.6e}\n" for t in times))

        out.append(tar_bytes(copy_sequence(synth_seq, tmp / f"{i:02d}", shift), f"{i:02d}"))
    return out


def _post(api: Api, url: str, body: bytes, headers: dict[str, str]) -> httpx.Response:
    with api.client() as c:
        return c.post(url, content=body, headers=headers)


@pytest.mark.slow
def test_parallel_uploads_all_land_once(api: Api, synth_seq: Path, tmp_path: Path) -> None:
    pid = api.create_project("parallel")
    url = f"/api/v1/projects/{pid}/sequences"
    bodies = _distinct_archives(synth_seq, tmp_path, N_PARALLEL)
    keys = [f"parallel-{i}" for i in range(N_PARALLEL)]
    with ThreadPoolExecutor(N_PARALLEL) as pool:
        results = list(
            pool.map(
                lambda bk: _post(api, url, bk[0], {**GZ, "Idempotency-Key": bk[1]}),
                zip(bodies, keys, strict=True),
            )
        )
    assert [r.status_code for r in results] == [201] * N_PARALLEL, [
        r.text for r in results if r.status_code != 201
    ]
    ids = [r.json()["id"] for r in results]
    assert len(set(ids)) == N_PARALLEL
    with api.client() as c:
        listed = c.get(url, params={"limit": 1000}).json()["items"]
    assert sorted(s["id"] for s in listed) == sorted(ids)
    assert sorted(s["name"] for s in listed) == [f"{i:02d}" for i in range(N_PARALLEL)]
    assert all(s["frame_count"] == 6 for s in listed)
    counts = api.row_counts()
    # Re-sending all of them in parallel changes nothing.
    with ThreadPoolExecutor(N_PARALLEL) as pool:
        again = list(
            pool.map(
                lambda bk: _post(api, url, bk[0], {**GZ, "Idempotency-Key": bk[1]}),
                zip(bodies, keys, strict=True),
            )
        )
    assert [r.status_code for r in again] == [200] * N_PARALLEL
    assert [r.json()["id"] for r in again] == ids
    assert api.row_counts() == counts


def test_parallel_resends_create_one_sequence(api: Api, synth_seq: Path, tmp_path: Path) -> None:
    pid = api.create_project("resend-race")
    url = f"/api/v1/projects/{pid}/sequences"
    body = tar_bytes(copy_sequence(synth_seq, tmp_path / "00"), "00")
    with ThreadPoolExecutor(6) as pool:
        results = list(
            pool.map(lambda _: _post(api, url, body, {**GZ, "Idempotency-Key": "same"}), range(6))
        )
    codes = sorted(r.status_code for r in results)
    assert codes == [200] * 5 + [201], [r.text for r in results]
    assert len({r.json()["id"] for r in results}) == 1
    with api.client() as c:
        assert len(c.get(url).json()["items"]) == 1
