"""API fuzzing: schemathesis runs every operation of the OpenAPI document against a real
``concord serve`` on PostgreSQL (the production backend; the upload corpus and the other
API tests cover both), once with a global admin key and once with an annotator key scoped
to one project.

A run fails on any 5xx, any response that breaks the document (status, content type,
headers, body schema, ``Allow`` of a 405), any schema-invalid request the server accepts
(``negative_data_rejection``) and any schema-valid request the server refuses for its
shape (``tests/support/fuzz_checks.py``). ``CONCORD_FUZZ_LONG=1`` runs many more cases
per operation (``CONCORD_FUZZ_EXAMPLES``, default 60; the figures in ``docs/SERVICE.md``);
the default is a bounded CI run.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.integration.api.archives import copy_sequence
from tests.integration.api.conftest import Api, add_pseudo_labels
from tests.support.servers import REPO

LONG = os.environ.get("CONCORD_FUZZ_LONG") == "1"
MAX_EXAMPLES = int(os.environ.get("CONCORD_FUZZ_EXAMPLES", "60")) if LONG else 5
SEED = int(os.environ.get("CONCORD_FUZZ_SEED", "20261216"))
SCHEMATHESIS = str(Path(sys.executable).parent / "schemathesis")
CHECKS = [
    "not_a_server_error",
    "status_code_conformance",
    "content_type_conformance",
    "response_headers_conformance",
    "response_schema_conformance",
    "negative_data_rejection",
    "missing_required_header",
    "unsupported_method",
    "allow_header_conformance",
    "ignored_auth",
    "schema_valid_request_refused",
    "scoped_key_sees_only_its_project",
]


@dataclass(frozen=True)
class World:
    """Ids the fuzzer is steered to (most of the time) so requests reach real rows."""

    project: int
    sequence: int
    other_project: int  # with a sequence of its own: the scoped key must never see them
    other_sequence: int
    model: int
    job: int
    items: list[int]  # open review items of frames 0-3
    spare_key: int  # DELETE /admin/keys/{key_id} revokes only this one
    keys: dict[str, str]


@pytest.fixture(scope="module")
def world(api: Api, synth_seq: Path, tmp_path_factory: pytest.TempPathFactory) -> World:
    pid = api.create_project("fuzz")
    other = api.create_project("fuzz-other")
    sid = api.upload(pid, copy_sequence(synth_seq, tmp_path_factory.mktemp("fuzz") / "00"))["id"]
    model, items = add_pseudo_labels(api, pid, sid, synth_seq)
    with api.client() as c:
        job = c.post(f"/api/v1/projects/{pid}/jobs", json={"type": "export"})
        assert job.status_code == 201, job.text
        hidden = c.post(f"/api/v1/projects/{other}/sequences", json={"name": "hidden"})
        assert hidden.status_code == 201, hidden.text
        spare = c.post("/api/v1/admin/keys", json={"role": "annotator", "project_id": pid})
        assert spare.status_code == 201, spare.text
    return World(
        project=pid,
        sequence=sid,
        other_project=other,
        other_sequence=int(hidden.json()["id"]),
        model=model,
        job=int(job.json()["id"]),
        items=items,
        spare_key=int(spare.json()["id"]),
        keys={"admin": api.admin_key, "annotator": api.key("annotator", pid)},
    )


def config_toml(w: World) -> str:
    """The run's schemathesis.toml: id dictionaries, the pinned key id, the hooks' check."""
    return f"""
[checks.positive_data_acceptance]
enabled = false

# 413: a body over CONCORD_MAX_JSON_BYTES is refused before it is validated
[checks.negative_data_rejection]
expected-statuses = ["400", "401", "403", "404", "405", "409", "413", "415", "422"]

[dictionaries]
projects = {{ values = [{w.project}, {w.other_project}] }}
sequences = {{ values = [{w.sequence}, {w.other_sequence}] }}
indices = {{ values = [0, 3, 5] }}
models = {{ values = [{w.model}] }}
jobs = {{ values = [{w.job}] }}
items = {{ values = {w.items} }}

[parameters]
"path.project_id" = {{ dictionary = "projects", probability = 0.7 }}
"path.sequence_id" = {{ dictionary = "sequences", probability = 0.7 }}
"path.index" = {{ dictionary = "indices", probability = 0.5 }}
"path.model_id" = {{ dictionary = "models", probability = 0.7 }}
"path.job_id" = {{ dictionary = "jobs", probability = 0.7 }}
"path.item_id" = {{ dictionary = "items", probability = 0.8 }}

[[operations]]
include-path = "/api/v1/admin/keys/{{key_id}}"
parameters = {{ key_id = {w.spare_key} }}
"""


def run_schemathesis(api: Api, w: World, role: str, out: Path) -> dict[str, object]:
    out.mkdir(parents=True, exist_ok=True)
    config = out / "schemathesis.toml"
    config.write_text(config_toml(w))
    cmd = [
        SCHEMATHESIS,
        "--config-file",
        str(config),
        "run",
        f"{api.server.base_url}/openapi.json",
        "-H",
        f"X-API-Key: {w.keys[role]}",
        "--checks",
        ",".join(CHECKS),
        "--phases",
        "examples,coverage,fuzzing",
        "--max-examples",
        str(MAX_EXAMPLES),
        "--seed",
        str(SEED),
        "--workers",
        "1",
        "--request-timeout",
        "60",
        "--report",
        "json",
        "--report-json-path",
        str(out / "report.json"),
        "--output-truncate",
        "true",
    ]
    env = {**os.environ, "SCHEMATHESIS_HOOKS": "tests.support.fuzz_checks", "PYTHONPATH": str(REPO)}
    if role == "annotator":
        env["CONCORD_FUZZ_SCOPE_PROJECT"] = str(w.project)
    # cwd: the run's own folder, where schemathesis keeps its cache (no state across runs)
    proc = subprocess.run(
        cmd, cwd=out, env=env, capture_output=True, text=True, timeout=3600, check=False
    )
    (out / "output.txt").write_text(proc.stdout + proc.stderr)
    report: dict[str, object] = json.loads((out / "report.json").read_text())
    report["_output"] = proc.stdout[-12000:] + proc.stderr[-3000:]
    return report


@pytest.mark.slow
@pytest.mark.parametrize("api", ["postgres"], indirect=True)
@pytest.mark.parametrize("role", ["admin", "annotator"])
def test_fuzz_every_operation(api: Api, world: World, role: str, tmp_path: Path) -> None:
    report = run_schemathesis(api, world, role, tmp_path)
    cases = report["test_cases"]
    operations = report["operations"]
    assert isinstance(cases, dict) and isinstance(operations, dict)
    print(  # the figures docs/SERVICE.md reports (pytest -s shows them)
        f"\nfuzz {api.backend}/{role}: {cases['generated']} cases, "
        f"{operations['tested']}/{operations['total']} operations, {report['running_time']:.0f} s"
    )
    assert report["failures"] == [] and report["errors"] == [], report["_output"]
    assert operations["tested"] == operations["total"], report["_output"]
    assert int(cases["generated"]) >= 20 * int(operations["total"]), cases  # it really ran
