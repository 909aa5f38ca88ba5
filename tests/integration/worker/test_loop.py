"""End to end: upload -> train (tiny) -> pseudo-label -> review -> policy retrain -> download.

Runs against real uvicorn + a real Celery worker + beat, twice: PostgreSQL with Redis
(a private redis-server), and the embedded default (SQLite + filesystem broker).
"""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from prometheus_client.parser import text_string_to_metric_families

from app.storage import BlobStore
from bench.client import Api
from tests.integration.worker.conftest import RedisServer, stack
from tests.support.servers import create_key
from tests.support.submission import check_submission

pytestmark = pytest.mark.slow


def setup_project(api: Api, data: Path, name: str, **settings: Any) -> tuple[int, int, int]:
    """Project with sequence 00 (25 % labeled) and 01 (all validation)."""
    p = api.create_project(name, teacher_ranges=[1, 2], student_past=1, theta=0.6, **settings)
    s0 = api.upload_sequence(p["id"], data / "00")
    s1 = api.upload_sequence(p["id"], data / "01")
    api.set_split(p["id"], {"labeled_percent": 25, "sequence_ids": [s0["id"]]})
    frames = [{"sequence_id": s1["id"], "index": i, "split": "validation"} for i in range(4)]
    api.set_split(p["id"], {"frames": frames})
    return p["id"], s0["id"], s1["id"]


def run_loop(st: Any, data: Path) -> None:
    api = st.api()
    pid, s0, _s1 = setup_project(
        api, data, "loop", retrain_after_n_accepted=2, retrain_params={"seed": 3}
    )

    # --- train teachers: both ranges registered and (first time) promoted
    job = api.start_job(pid, "train_teachers")
    assert job["status"] == "queued"
    done = api.wait_job(job["id"], timeout_s=300)
    assert done["attempts"] == 1 and done["progress"]["stage"] == "done"
    teachers = done["result"]["teachers"]
    assert len(teachers) == 2
    promo = done["result"]["promotion"]["teacher"]
    assert promo["promote"] is True and promo["incumbent_miou"] is None

    # --- pseudo-label D^u (6 frames of sequence 00)
    pl = api.wait_job(api.start_job(pid, "pseudo_label")["id"], timeout_s=300)
    assert pl["result"]["frames"] == 6
    queue = list(api.review_queue(pid, limit=4))  # two pages
    assert len(queue) == 6
    prios = [it["priority"] for it in queue]
    assert prios == sorted(prios, reverse=True)
    assert len({it["id"] for it in queue}) == 6
    first = queue[0]
    for k in ("mean_confidence", "disagreement", "rare_fraction", "coverage"):
        assert 0.0 <= first["stats"][k] <= 1.0
    scan = api.get(first["links"]["scan"])
    labels = np.frombuffer(api.get(first["links"]["pseudo_labels"]), dtype="<u4")
    assert len(scan) == 16 * len(labels) and len(labels) > 0
    # votes = per-point agreement counts (1..T), the CLI's votes/ file; with T = 2 the review
    # disagreement 1 - (votes - 1) / (T - 1) is the share of points where one teacher differs.
    votes = np.load(io.BytesIO(api.get(first["links"]["votes"])))
    assert votes.dtype == np.uint8 and votes.shape == labels.shape
    assert votes.min() >= 1 and votes.max() <= 2 and first["stats"]["teachers"] == 2
    assert first["stats"]["disagreement"] == pytest.approx(float((votes < 2).mean()))

    # --- lease conflict: a second reviewer gets 409 until the lease is released
    other = Api(st.base_url, create_key(st.env, "annotator", pid))
    a, b, c = queue[0]["id"], queue[1]["id"], queue[2]["id"]
    api.post(f"/api/v1/review-items/{a}/claim")
    r = other.http.post(f"/api/v1/review-items/{a}/claim")
    assert r.status_code == 409 and r.headers["content-type"].startswith("application/problem+json")
    assert other.http.post(f"/api/v1/review-items/{a}/accept").status_code == 409
    api.post(f"/api/v1/review-items/{a}/release")
    other.post(f"/api/v1/review-items/{a}/claim")
    other.post(f"/api/v1/review-items/{a}/release")

    # --- decisions: accept, reject, correct (with the ground truth), each idempotent
    acc = api.decide(a, "accept")
    assert (
        acc["decision"] == "accept" and api.decide(a, "accept")["decided_at"] == acc["decided_at"]
    )
    api.decide(b, "reject")
    assert api.http.post(f"/api/v1/review-items/{b}/accept").status_code == 409
    frame_c = queue[2]
    gt = (data / "00" / "labels" / f"{frame_c['frame_name']}.label").read_bytes()
    bad = api.http.post(
        f"/api/v1/review-items/{c}/correct",
        files={"file": ("x.label", gt[:-4], "application/octet-stream")},
    )
    assert bad.status_code == 422 and "labels for" in bad.json()["detail"]
    api.decide(c, "correct", gt)
    api.decide(c, "correct", gt)  # idempotent repeat
    remaining = {it["id"] for it in api.review_queue(pid)}
    assert not remaining & {a, b, c} and len(remaining) == 3

    # accepted and corrected frames joined D^l; the rejected one stayed in D^u
    frames = {f["name"]: f for f in api.get(f"/api/v1/sequences/{s0}/frames")["items"]}
    assert frames[queue[0]["frame_name"]]["split"] == "labeled"
    assert frames[queue[0]["frame_name"]]["review_status"] == "accepted"
    assert frames[queue[1]["frame_name"]]["split"] == "unlabeled"
    assert frames[queue[1]["frame_name"]]["review_status"] == "rejected"
    assert frames[frame_c["frame_name"]]["review_status"] == "corrected"

    # --- the policy (2 accepted/corrected) started exactly one retraining
    retrains = api.jobs(pid, type="retrain")
    assert len(retrains) == 1  # with the project's retrain_params
    assert retrains[0]["params"] == {"seed": 3, "trigger": "count"}
    rt = api.wait_job(retrains[0]["id"], timeout_s=600)
    res = rt["result"]
    assert res["labeled_frames"] == 4  # 2 initial + accepted + corrected
    for role in ("teacher", "student"):
        dec = res["promotion"][role]
        assert isinstance(dec["promote"], bool) and isinstance(dec["candidate_miou"], float)
        assert "reason" in dec
    assert res["promotion"]["teacher"]["incumbent_miou"] is not None
    assert len(api.jobs(pid, type="retrain")) == 1  # no second run from the beat tick
    assert res["warm_start_from"] is None  # the policy's retraining starts from scratch

    # --- a student warm-started from the promoted one, with its own step budget over HTTP
    (promoted,) = api.get(f"/api/v1/projects/{pid}/models", role="student", promoted="true")
    warm = api.wait_job(
        api.start_job(
            pid, "train_student", warm_start=True, steps=4, lr=1e-4, class_weighting="inverse_sqrt"
        )["id"],
        timeout_s=300,
    )
    assert warm["status"] == "succeeded", warm["error"]
    assert warm["params"]["warm_start"] is True and warm["params"]["steps"] == 4
    assert warm["result"]["warm_start_from"] == promoted["id"]
    model = api.get(f"/api/v1/models/{warm['result']['student']}")
    assert model["metrics"]["warm_start_from"] == promoted["id"]
    weights = model["metrics"]["class_weights"]  # the rare classes weigh more, ignore 0
    assert weights["unlabeled"] == 0 and max(weights.values()) > 1 > min(
        w for w in weights.values() if w > 0
    )

    # --- download: the streamed zip has the CLI's layout and says how to read the votes
    with zipfile.ZipFile(io.BytesIO(api.get(f"/api/v1/sequences/{s0}/pseudo-labels.zip"))) as zf:
        manifest = json.loads(zf.read("manifest.json"))
        sets = {ls["label_set_id"]: ls for ls in manifest["label_sets"]}
        for ls in sets.values():  # the first pseudo-label run and the retrain's
            assert ls["n_teachers"] == 2 and ls["theta"] == 0.6
            assert isinstance(ls["lambda"], float) and ls["method"] == "concordance"
        pseudo = [f for f in manifest["frames"] if f["source"] == "pseudo"]
        assert len(pseudo) == 6 and {f["label_set_id"] for f in pseudo} == set(sets)
        for f in pseudo:
            v = np.load(io.BytesIO(zf.read(f"sequences/{f['sequence']}/votes/{f['frame']}.npy")))
            assert v.dtype == np.uint8 and v.shape == (f["points"],) and v.max() <= 2

    # --- download: export zip of the latest pseudo-labels
    ex = api.wait_job(api.start_job(pid, "export")["id"], timeout_s=120)
    assert ex["result"]["pseudo_frames"] == 4  # D^u after retraining: 6 - accepted - corrected
    store = BlobStore(Path(st.env["CONCORD_STORAGE_DIR"]))
    archive = store.get_bytes(ex["result"]["blob"])
    with zipfile.ZipFile(io.BytesIO(archive)) as zf:
        (ls,) = json.loads(zf.read("manifest.json"))["label_sets"]
        assert ls["label_set_id"] == ex["result"]["label_set_id"] and ls["n_teachers"] == 2
        votes_files = [n for n in zf.namelist() if "/votes/" in n and n.endswith(".npy")]
        assert len(votes_files) == 4
        assert all(np.load(io.BytesIO(zf.read(n))).dtype == np.uint8 for n in votes_files)
    # one exporter: the job's archive is the HTTP zip of that label set, byte for byte, and
    # both pass the official layout check (folders by sequence name, every scan predicted)
    http_zip = api.get(
        f"/api/v1/projects/{pid}/pseudo-labels.zip", label_set_id=ex["result"]["label_set_id"]
    )
    assert http_zip == archive
    for blob in (archive, http_zip):
        with zipfile.ZipFile(io.BytesIO(blob)) as zf:
            check_submission(zf, data, ["00", "01"])
    # every scan of both sequences: 4 pseudo-labeled, the rest (D^l, validation) human
    assert ex["result"]["frames"] == 12 and ex["result"]["sources"] == {"pseudo": 4, "human": 8}

    # --- the worker's per-task metrics, exported by the API from the job rows
    metrics = _task_metrics(httpx.get(f"{st.base_url}/metrics").text)
    for task in ("concord.train_teachers", "concord.pseudo_label", "concord.export"):
        assert metrics["concord_task_runs_total", task] >= 1
        assert metrics["concord_task_failures_total", task] == 0
        assert metrics["concord_task_runtime_seconds_count", task] >= 1
        assert metrics["concord_task_queue_seconds_count", task] >= 1
        assert metrics["concord_task_runtime_seconds_sum", task] > 0
    assert metrics["concord_task_runs_total", "concord.retrain"] == 1
    assert metrics["concord_task_retries_total", "concord.retrain"] == 0

    # --- theta from a precision target on the validation split instead of the project's 0.6
    tp = api.wait_job(api.start_job(pid, "pseudo_label", target_precision=0.5)["id"], timeout_s=300)
    assert tp["status"] == "succeeded", tp["error"]
    choice = tp["result"]["theta_choice"]
    assert choice["target_precision"] == 0.5 and choice["frames"] == 4  # sequence 01, 0-3
    assert tp["result"]["theta"] == choice["theta"] and 0.0 <= choice["theta"] <= 1.0
    assert choice["met"] == (choice["precision"] >= 0.5)
    # c is calibrated on the same validation frames and theta is in the mapped unit
    cmap = choice["confidence_map"]
    assert cmap and len(cmap["x"]) == len(cmap["y"]) and cmap["y"] == sorted(cmap["y"])

    # --- job list filters and cancel semantics
    assert {j["type"] for j in api.jobs(pid, status="succeeded")} >= {"train_teachers", "retrain"}
    r = api.http.post(f"/api/v1/jobs/{ex['id']}/cancel")
    assert r.status_code == 409

    # --- a retraining made by hand takes the project's retrain_params under its own
    own = api.start_job(pid, "retrain", seed=5, steps=1)
    default = api.start_job(pid, "retrain", steps=1)
    assert own["params"] == {"seed": 5, "steps": 1}
    assert default["params"] == {"seed": 3, "steps": 1}
    for job in (own, default):
        api.http.post(f"/api/v1/jobs/{job['id']}/cancel")
    assert httpx.get(f"{st.base_url}/api/v1/jobs/{ex['id']}").status_code == 401


def _task_metrics(text: str) -> dict[tuple[str, str], float]:
    """``(sample name, task) -> value`` of the ``concord_task_*`` samples of a scrape."""
    out: dict[tuple[str, str], float] = {}
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            per_task = not {"le", "status"} & set(sample.labels)
            if sample.name.startswith("concord_task_") and per_task:
                out[sample.name, sample.labels["task"]] = sample.value
    return out


def test_loop_postgres_redis(
    tmp_path: Path, pg_url: str, private_redis: RedisServer, tiny_dataset: Path
) -> None:
    with stack(tmp_path, pg_url, private_redis.url) as st:
        run_loop(st, tiny_dataset)


def test_loop_embedded_default(tmp_path: Path, sqlite_db: str, tiny_dataset: Path) -> None:
    with stack(tmp_path, sqlite_db, "filesystem://") as st:
        run_loop(st, tiny_dataset)
