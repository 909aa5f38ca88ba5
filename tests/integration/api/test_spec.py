"""The OpenAPI document says what the server does: statuses it answers, the methods of a
405's ``Allow``, and constraints that match the server's own validation, so a generated
client can check a request before it sends it (each case is checked on both sides)."""

from __future__ import annotations

import re
from typing import Any

import pytest

from tests.integration.api.conftest import Api, assert_problem


@pytest.fixture(scope="module")
def spec(api: Api) -> dict[str, Any]:
    with api.client() as c:
        doc: dict[str, Any] = c.get("/openapi.json").json()
    return doc


def _param(spec: dict[str, Any], path: str, method: str, name: str) -> dict[str, Any]:
    params = spec["paths"][path][method]["parameters"]
    found: dict[str, Any] = next(p for p in params if p["name"] == name)
    return found


def _nonnull(schema: dict[str, Any]) -> dict[str, Any]:
    """The non-null branch of an optional schema."""
    for branch in schema.get("anyOf", [schema]):
        if branch.get("type") != "null":
            return dict(branch)
    raise AssertionError(schema)


def test_405_allows_every_method_the_spec_lists(api: Api, spec: dict[str, Any]) -> None:
    every = {"GET", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"}
    with api.client() as c:
        for template, ops in spec["paths"].items():
            path = re.sub(r"\{[^}]+\}", "1", template)
            served = {m.upper() for m in ops}
            for method in sorted(every - served):
                r = c.request(method, path)
                assert_problem(r, 405)
                allow = {m.strip() for m in r.headers["allow"].split(",")}
                assert allow == served, (method, template, allow)
        r = c.options("/api/v1/projects")
        assert r.headers["allow"] == "GET, POST"


def test_repeated_job_is_the_documented_200(api: Api, spec: dict[str, Any]) -> None:
    responses = spec["paths"]["/api/v1/projects/{project_id}/jobs"]["post"]["responses"]
    assert {"200", "201"} <= set(responses)
    pid = api.create_project("spec-jobs")
    body = {"type": "export", "idempotency_key": "spec-1"}
    with api.client() as c:
        first = c.post(f"/api/v1/projects/{pid}/jobs", json=body)
        again = c.post(f"/api/v1/projects/{pid}/jobs", json=body)
    assert first.status_code == 201 and again.status_code == 200, (first.text, again.text)
    assert again.json()["id"] == first.json()["id"]


@pytest.mark.parametrize(
    ("value", "schema_ok", "status", "code"),
    [
        ("0", False, 422, "validation"),  # one field
        ("99 * * * *", False, 422, "validation"),  # minute out of range
        ("0 3 * * *", True, 200, None),
        ("*/15 0-6,22 1 1-12/2 7", True, 200, None),
        ("5-3 * * * *", True, 422, "invalid"),  # a backwards range: only the server sees it
    ],
)
def test_retrain_cron_schema_matches_the_server(
    api: Api, spec: dict[str, Any], value: str, schema_ok: bool, status: int, code: str | None
) -> None:
    settings = spec["components"]["schemas"]["ProjectSettings"]["properties"]["retrain_cron"]
    pattern = _nonnull(settings)["pattern"]
    assert bool(re.match(pattern, value)) == schema_ok
    pid = api.create_project(f"spec-cron-{abs(hash(value))}")
    with api.client() as c:
        r = c.patch(f"/api/v1/projects/{pid}", json={"retrain_cron": value})
    if status == 200:
        assert r.status_code == 200 and r.json()["retrain_cron"] == value, r.text
    else:
        assert assert_problem(r, status, mentions="retrain_cron")["code"] == code


def test_settings_that_cannot_be_null_say_so(api: Api, spec: dict[str, Any]) -> None:
    props = spec["components"]["schemas"]["ProjectSettings"]["properties"]
    assert props["theta"]["type"] == "number" and "anyOf" not in props["theta"]
    assert any(b.get("type") == "null" for b in props["retrain_cron"]["anyOf"])  # clears it
    pid = api.create_project("spec-null")
    with api.client() as c:
        assert_problem(c.patch(f"/api/v1/projects/{pid}", json={"theta": None}), 422)
        r = c.patch(f"/api/v1/projects/{pid}", json={"retrain_cron": None})
        assert r.status_code == 200, r.text


def test_json_types_are_strict(api: Api) -> None:
    # JSON Schema counts 2.0 as an integer, never false or "2"
    pid = api.create_project("spec-strict")
    with api.client() as c:
        assert c.patch(f"/api/v1/projects/{pid}", json={"student_past": 2.0}).status_code == 200
        for bad in (False, "2"):
            r = c.patch(f"/api/v1/projects/{pid}", json={"student_past": bad})
            assert_problem(r, 422, mentions="student_past")


def test_cursor_key_and_pose_constraints_are_declared_and_enforced(
    api: Api, spec: dict[str, Any]
) -> None:
    cursor = _nonnull(
        _param(spec, "/api/v1/projects/{project_id}/review-queue", "get", "cursor")["schema"]
    )
    key = _nonnull(
        _param(spec, "/api/v1/projects/{project_id}/sequences", "post", "Idempotency-Key")["schema"]
    )
    assert key["maxLength"] == 200 and key["minLength"] == 1
    body = spec["paths"]["/api/v1/sequences/{sequence_id}/frames"]["post"]["requestBody"]
    ref = body["content"]["multipart/form-data"]["schema"]["$ref"].rsplit("/", 1)[1]
    assert spec["components"]["schemas"][ref]["properties"]["pose"]["minLength"] == 1
    assert re.match(cursor["pattern"], "0.25:17") and not re.match(cursor["pattern"], "abc")
    assert not re.match(key["pattern"], "has space")
    pid = api.create_project("spec-params")
    with api.client() as c:
        r = c.get(f"/api/v1/projects/{pid}/review-queue", params={"cursor": "abc"})
        assert_problem(r, 422, mentions="cursor")
        for ok in ("0.25:17", "1e+300:9999999999"):  # ids past INTEGER: none, not a 400
            r = c.get(f"/api/v1/projects/{pid}/review-queue", params={"cursor": ok})
            assert r.status_code == 200 and r.json()["items"] == [], r.text
        sid = c.post(f"/api/v1/projects/{pid}/sequences", json={"name": "s"}).json()["id"]
        r = c.post(
            f"/api/v1/sequences/{sid}/frames",
            files={"scan": ("a.bin", bytes(16))},
            data={"pose": ""},
        )
        assert_problem(r, 422, mentions="pose")


def test_multipart_field_limit_is_documented(api: Api, spec: dict[str, Any]) -> None:
    body = spec["paths"]["/api/v1/projects/{project_id}/sequences"]["post"]["requestBody"]
    form = body["content"]["multipart/form-data"]["schema"]
    limit = form["maxProperties"] - 1  # the archive itself is one property
    pid = api.create_project("spec-form")
    fields = {f"f{i}": "x" for i in range(limit + 1)}
    with api.client() as c:
        r = c.post(
            f"/api/v1/projects/{pid}/sequences",
            files={"file": ("a.tar.gz", b"\x1f\x8b", "application/gzip")},
            data=fields,
        )
    problem = assert_problem(r, 422, mentions="body")
    assert problem["code"] == "validation" and str(limit) in problem["detail"]
