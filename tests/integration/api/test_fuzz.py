"""Spec-driven fuzzing: random requests to every operation of the OpenAPI document never
produce a 5xx, and every error is problem+json (against the real server, both backends)."""

from __future__ import annotations

import json
import random
import re
from collections import Counter
from pathlib import Path
from typing import Any
from urllib.parse import quote

import pytest

from tests.integration.api.archives import copy_sequence, tar_bytes
from tests.integration.api.conftest import Api

ROUNDS = 3
WEIRD = [
    "",
    "0",
    "1",
    "-1",
    "2",
    "99999999999999999999",
    "1e309",
    "NaN",
    "abc",
    "\x00",
    "é",
    "../x",
    "true",
    "null",
    " ",
    "2147483648",
    "-2147483649",
    "0.5",
    "%00",
]


def _value(rng: random.Random) -> str:
    r = rng.random()
    if r < 0.5:
        return rng.choice(WEIRD)
    if r < 0.8:
        return str(rng.randint(-3, 5))
    return "".join(rng.choice("ab\x01\u2603{}[]\"'") for _ in range(rng.randint(0, 8)))


def _json_body(rng: random.Random) -> str:
    doc: dict[str, Any] = {
        "name": _value(rng),
        "theta": rng.choice([0.5, -1, 2, "x", None]),
        "lambda": rng.choice([0.1, 5, None]),
        "review_settings": {"a": rng.choice([1, "x\u0000", None, [1]])},
        "teacher_ranges": rng.choice([[1], [], [0], [1] * 10, "x"]),
        "class_map": rng.choice(["custom", "semantic-kitti", "x"]),
        "class_map_yaml": rng.choice(["labels: {}", "x: [", None]),
        "role": rng.choice(["admin", "annotator", "x"]),
        "project_id": rng.choice([1, 2, 0, 10**12, None]),
        "labeled_percent": rng.choice([10, 0, 200, None]),
        "frames": rng.choice([None, [{"sequence_id": 1, "index": 0, "split": "validation"}], [{}]]),
    }
    keep = {k: v for k, v in doc.items() if rng.random() < 0.5}
    return json.dumps(keep).replace('"NaN"', "NaN")


def _body(rng: random.Random, archive: bytes) -> tuple[str, bytes]:
    pose = rng.choice([b"1 0 0 0 0 1 0 0 0 0 1 0", b"[[1]]", b"x", b"[[[[", b"1e400 " * 12])
    form = (
        b'--x\r\nContent-Disposition: form-data; name="scan"; filename="a.bin"\r\n\r\n'
        + bytes(32)
        + b'\r\n--x\r\nContent-Disposition: form-data; name="pose"\r\n\r\n'
        + pose
        + b"\r\n--x--\r\n"
    )
    options: list[tuple[str, bytes]] = [
        ("application/json", _json_body(rng).encode()),
        ("application/json", b"{"),
        ("application/json", b"NaN"),
        ("application/json", b"[1, 2]"),
        ("application/gzip", archive[: rng.randint(0, 2000)]),
        ("application/zip", bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 300)))),
        ("application/octet-stream", b"PK\x03\x04" + bytes(50)),
        ("text/plain", b"hello"),
        ("multipart/form-data", b"--x\r\n"),
        ("multipart/form-data; boundary=x", form),
    ]
    return rng.choice(options)


@pytest.mark.slow
def test_no_request_gets_a_5xx(api: Api, synth_seq: Path, tmp_path: Path) -> None:
    pid = api.create_project("fuzz")
    archive = tar_bytes(copy_sequence(synth_seq, tmp_path / "00"), "00")
    with api.client() as c:
        assert (
            c.post(
                f"/api/v1/projects/{pid}/sequences",
                content=archive,
                headers={"Content-Type": "application/gzip"},
            ).status_code
            == 201
        )
        spec = c.get("/openapi.json").json()
    rng = random.Random(1234)
    seen: Counter[int] = Counter()
    bad: list[str] = []
    with api.client() as c:
        for _ in range(ROUNDS):
            for path, ops in spec["paths"].items():
                for method, op in ops.items():
                    if method == "delete":  # revoking our own key would end the run
                        continue
                    url = re.sub(
                        r"\{[^}]+\}",
                        lambda _m: quote(rng.choice(["1", "1", "2", "0", _value(rng)]), safe=""),
                        path,
                    )
                    params = {
                        p["name"]: _value(rng)
                        for p in op.get("parameters", [])
                        if p["in"] == "query" and rng.random() < 0.7
                    }
                    headers = {}
                    if rng.random() < 0.3:
                        headers["Idempotency-Key"] = rng.choice(["k", "a b", "x" * 300])
                    content = None
                    if method in ("post", "put", "patch"):
                        headers["Content-Type"], content = _body(rng, archive)
                    r = c.request(
                        method.upper(), url, params=params, headers=headers, content=content
                    )
                    seen[r.status_code] += 1
                    ctype = r.headers.get("content-type", "")
                    if r.status_code >= 500 or (
                        r.status_code >= 400 and "problem+json" not in ctype
                    ):
                        bad.append(
                            f"{r.status_code} {method.upper()} {url} {params}: {r.text[:200]}"
                        )
    assert not bad, "\n".join(bad[:10])
    assert sum(n for code, n in seen.items() if 200 <= code < 300) > 20  # the fuzz reached handlers
