"""Health, readiness, metrics, OpenAPI, and API-key access rules against a real server."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import httpx
import pytest

from tests.integration.api.conftest import Api, assert_problem
from tests.support.servers import (
    CONCORD,
    REDIS_URL,
    create_key,
    service_env,
    sqlite_url,
    start_server,
)


def test_health_ready_metrics_openapi(api: Api) -> None:
    with api.anon() as c:
        assert c.get("/healthz").json() == {"status": "ok"}
        ready = c.get("/readyz")
        assert ready.status_code == 200, ready.text
        assert ready.json()["checks"] == {"database": "ok", "broker": "ok"}
        spec = c.get("/openapi.json").json()
        assert "/api/v1/projects/{project_id}/sequences" in spec["paths"]
        assert "/api/v1/sequences/{sequence_id}/pseudo-labels.zip" in spec["paths"]
        upload = spec["paths"]["/api/v1/projects/{project_id}/sequences"]["post"]
        assert "application/gzip" in upload["requestBody"]["content"]
        # Every documented error is problem+json.
        for ops in spec["paths"].values():
            for op in ops.values():
                for code, resp in op["responses"].items():
                    if code[0] in "45" or code == "default":
                        assert list(resp["content"]) == ["application/problem+json"], (code, op)
        c.get("/api/v1/projects")  # a 401, counted below
        text = c.get("/metrics").text
    assert 'concord_http_requests_total{method="GET",route="/healthz",status="200"}' in text
    assert 'route="/api/v1/projects",status="401"' in text
    assert "concord_http_request_duration_seconds_bucket" in text


def test_keys_are_required_and_checked(api: Api) -> None:
    with api.anon() as c:
        body = assert_problem(c.get("/api/v1/projects"), 401, mentions="X-API-Key")
        assert body["code"] == "unauthenticated"
    bad: str | bytes
    for bad in (
        "nonsense",
        "ck_000000000000_" + "a" * 43,
        api.admin_key[:-1] + "x",
        "ck_é".encode(),
    ):
        with api.server.client(None) as c:
            r = c.get("/api/v1/projects", headers={"X-API-Key": bad})
        assert_problem(r, 401)


def test_roles_and_project_scoping(api: Api) -> None:
    a = api.create_project("scope-a")
    b = api.create_project("scope-b")
    ann_a = api.key("annotator", a)
    admin_a = api.key("admin", a)
    with api.client(ann_a) as c:
        assert [p["id"] for p in c.get("/api/v1/projects").json()] == [a]
        assert c.get(f"/api/v1/projects/{a}").status_code == 200
        assert_problem(c.get(f"/api/v1/projects/{b}"), 404)
        assert_problem(c.get(f"/api/v1/projects/{b}/sequences"), 404)
        assert_problem(c.post("/api/v1/projects", json={"name": "x"}), 403, mentions="admin")
        assert_problem(c.patch(f"/api/v1/projects/{a}", json={"theta": 0.7}), 403)
        assert_problem(c.get(f"/api/v1/projects/{a}/models"), 403)
        assert_problem(c.post("/api/v1/admin/keys", json={"role": "admin"}), 403)
    with api.client(admin_a) as c:
        r = c.patch(f"/api/v1/projects/{a}", json={"theta": 0.7, "lambda": 0.2})
        assert r.status_code == 200, r.text
        assert r.json()["theta"] == 0.7 and r.json()["lambda"] == 0.2
        r = c.patch(f"/api/v1/projects/{a}", json={"retrain_cron": "0 3 * * *"})
        assert r.json()["retrain_cron"] == "0 3 * * *"
        r = c.patch(f"/api/v1/projects/{a}", json={"retrain_cron": None})
        assert r.status_code == 200 and r.json()["retrain_cron"] is None
        assert_problem(
            c.patch(f"/api/v1/projects/{a}", json={"theta": None}), 422, mentions="theta"
        )
        assert_problem(c.patch(f"/api/v1/projects/{a}", json={"retrain_cron": "* *"}), 422)
        # Defaults of every retraining job: only the named knobs are stored; null clears.
        knobs = {"warm_start": True, "target_precision": 0.95, "steps": None}
        r = c.patch(f"/api/v1/projects/{a}", json={"retrain_params": knobs})
        assert r.status_code == 200, r.text
        assert r.json()["retrain_params"] == {"warm_start": True, "target_precision": 0.95}
        assert c.get(f"/api/v1/projects/{a}").json()["retrain_params"]["warm_start"] is True
        for bad in ({"bogus": 1}, {"target_precision": 1.5}, {"steps": 0}):
            field = next(iter(bad))
            body = assert_problem(
                c.patch(f"/api/v1/projects/{a}", json={"retrain_params": bad}), 422, mentions=field
            )
            assert "retrain_params" in json.dumps(body)
        r = c.patch(f"/api/v1/projects/{a}", json={"retrain_params": None})
        assert r.status_code == 200 and r.json()["retrain_params"] == {}
        assert_problem(c.patch(f"/api/v1/projects/{b}", json={"theta": 0.7}), 404)
        assert_problem(c.post("/api/v1/projects", json={"name": "y"}), 403, mentions="global")
        # A project admin creates keys only inside its project.
        assert_problem(
            c.post("/api/v1/admin/keys", json={"role": "annotator", "project_id": b}), 403
        )
        made = c.post("/api/v1/admin/keys", json={"role": "annotator"})
        assert made.status_code == 201, made.text
        assert made.json()["project_id"] == a
        new_key, new_id = made.json()["key"], made.json()["id"]
    with api.client(new_key) as c:
        assert c.get(f"/api/v1/projects/{a}").status_code == 200
    with api.client() as c:
        assert c.delete(f"/api/v1/admin/keys/{new_id}").status_code == 200
        audit = c.get("/api/v1/admin/audit").json()["items"]
        assert {"key.revoke", "key.create", "project.update"} <= {e["action"] for e in audit}
    with api.client(new_key) as c:
        assert_problem(c.get(f"/api/v1/projects/{a}"), 401, mentions="revoked")


def test_keys_are_stored_hashed(api: Api) -> None:
    from sqlalchemy import create_engine, select
    from sqlalchemy.pool import NullPool

    from app.db.tables import ApiKey

    key = api.key("admin", None)
    engine = create_engine(api.server.database_url, poolclass=NullPool)
    with engine.connect() as conn:
        rows = conn.execute(select(ApiKey.prefix, ApiKey.key_hash)).all()
    engine.dispose()
    assert all(key != h and key not in h for _, h in rows)
    assert key.split("_")[1] in {p for p, _ in rows}


def test_cli_create_key_errors(api: Api) -> None:
    with pytest.raises(RuntimeError, match="annotator keys must be scoped"):
        create_key(api.server.env, "annotator", None)
    with pytest.raises(RuntimeError, match="does not exist"):
        create_key(api.server.env, "admin", 999_999)


def test_cli_db_upgrade_reports_one_line(tmp_path: Path) -> None:
    env = service_env(tmp_path, "postgresql://postgres:hunter2@127.0.0.1:1/none")
    out = subprocess.run([CONCORD, "db", "upgrade"], env=env, capture_output=True, text=True)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: database postgresql://")
    assert "hunter2" not in out.stderr
    env = service_env(tmp_path, sqlite_url(tmp_path))
    ok = subprocess.run([CONCORD, "db", "upgrade"], env=env, capture_output=True, text=True)
    assert ok.returncode == 0 and "revision" in ok.stdout


def test_validation_errors_are_problems(api: Api) -> None:
    with api.client() as c:
        body = assert_problem(c.post("/api/v1/projects", json={"name": ""}), 422, mentions="name")
        assert body["errors"][0]["field"].endswith("name")
        assert_problem(
            c.post("/api/v1/projects", json={"name": "t", "theta": 2}), 422, mentions="theta"
        )
        assert_problem(
            c.post("/api/v1/projects", content=b"{", headers={"Content-Type": "application/json"}),
            422,
        )
        assert_problem(c.get("/api/v1/projects/99999999999999"), 422, mentions="project_id")
        assert_problem(c.get("/api/v1/projects/abc"), 422)
        assert_problem(c.get("/api/v1/nowhere"), 404)
        assert_problem(c.delete("/api/v1/projects"), 405)
        custom = {"name": "bad-map", "class_map": "custom", "class_map_yaml": "labels: [1"}
        assert_problem(c.post("/api/v1/projects", json=custom), 422, mentions="class_map_yaml")
        dup = api.create_project("dup-name")
        assert dup > 0
        assert_problem(c.post("/api/v1/projects", json={"name": "dup-name"}), 409)


def test_readyz_names_what_is_down(tmp_path: Path) -> None:
    env = {
        "CONCORD_BROKER_URL": "redis://127.0.0.1:1/0",
        "CONCORD_DATABASE_URL": "postgresql+psycopg://postgres@127.0.0.1:1/nowhere",
    }
    with start_server(tmp_path, sqlite_url(tmp_path), env, args=("--no-migrate",)) as s:
        r = httpx.get(f"{s.base_url}/readyz", timeout=30)
        body = assert_problem(r, 503)
        assert body["failing"] == ["database", "broker"]
        assert "database" in body["detail"] and "broker" in body["detail"]
        assert httpx.get(f"{s.base_url}/healthz").status_code == 200


def test_readyz_with_real_redis(tmp_path: Path) -> None:
    env = {"CONCORD_BROKER_URL": f"{REDIS_URL}/15"}
    with start_server(tmp_path, sqlite_url(tmp_path), env) as s:
        r = httpx.get(f"{s.base_url}/readyz", timeout=30)
        assert r.status_code == 200, r.text
