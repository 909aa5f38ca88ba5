"""``make demo``: the whole review/retrain loop on embedded defaults, no servers to install.

1. generate a small synthetic dataset (``concord synth``);
2. start ``concord up`` (API + training worker + inference worker + beat; SQLite and the
   filesystem broker under ``demo-data/service``);
3. create an admin key and a project; upload the sequences over HTTP; sequences 00/01 are
   20 % labeled, 02 is the frozen validation split;
4. train teachers, pseudo-label ``D^u``, train a first student;
5. walk the review queue as a stand-in reviewer: accept frames whose pseudo-labels agree
   with the synthetic ground truth, correct the others with the ground truth, reject a few;
6. the retraining policy (N accepted/corrected frames) starts a retraining; wait for it;
7. download the pseudo-labels zip; print the report and write ``demo-report.json``.

Every process started here is stopped on exit, failure included.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from bench.client import Api

BIN = Path(sys.executable).parent
CONCORD = str(BIN / "concord")
ROOT = Path("demo-data")
# Stand-in reviewer: accept when >= settings.demo_accept_agreement of the kept points match
# the truth, correct otherwise, and reject frames where almost every point is don't-care.
REJECT_BELOW_COVERAGE = 0.05
MAX_REJECTS = 2


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _env(data: Path, port: int, cfg: Any) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("CONCORD_")}
    env.update(
        {
            "CONCORD_DATA_DIR": str(data.resolve()),
            "CONCORD_PORT": str(port),
            "CONCORD_TORCH_THREADS": "1",
            # A fixed step budget per training (teachers, student, retraining alike).
            "CONCORD_TRAIN_STEPS": str(cfg.demo_train_steps),
            "CONCORD_TRAIN_LR": str(cfg.demo_train_lr),
            "CONCORD_TRAIN_BATCH_SIZE": str(cfg.demo_train_batch_size),
            "CONCORD_RETRAIN_CHECK_INTERVAL_S": "5",
            "CONCORD_LOG_LEVEL": "WARNING",
            "CONCORD_DEVICE": "cpu",
            "PYTHONUNBUFFERED": "1",
        }
    )
    return env


def _wait_http(url: str, proc: subprocess.Popen[bytes], timeout_s: float = 120.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"concord up exited with {proc.returncode}; see its log")
        with contextlib.suppress(httpx.HTTPError):
            if httpx.get(url, timeout=2).status_code == 200:
                return
        time.sleep(0.2)
    raise TimeoutError(f"{url} did not answer in {timeout_s} s")


def _stop(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is not None:
        return
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C does: concord up stops its children
    try:
        proc.wait(60)
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(10)


def _semantic_train_ids(raw: np.ndarray, lut: dict[int, int]) -> np.ndarray:
    """Raw uint32 ids -> training ids through the learning map (unknown -> 0)."""
    sem = (raw & 0xFFFF).astype(np.int64)
    table = np.zeros(max(max(lut), int(sem.max(initial=0))) + 1, dtype=np.int64)
    for k, v in lut.items():
        table[k] = v
    return table[sem]


def _miou(pairs: list[tuple[np.ndarray, np.ndarray]], num_classes: int) -> float:
    from models.metrics import SegmentationEvaluator

    ev = SegmentationEvaluator(num_classes)
    for pred, gt in pairs:
        ev.add(pred, gt)
    return float(ev.result()["miou"])


def _mean_val(
    models: list[dict[str, Any]], role: str, promoted: bool | None = None
) -> float | None:
    vals = [
        m["metrics"].get("val_miou")
        for m in models
        if m["role"] == role and (promoted is None or m["promoted"] == promoted)
    ]
    vals = [v for v in vals if v is not None]
    return float(np.mean(vals)) if vals else None


def run(root: Path = ROOT) -> dict[str, Any]:
    from app.settings import Settings
    from models.classmap import ClassMap

    cfg = Settings()
    t_start = time.perf_counter()
    if root.exists():
        shutil.rmtree(root)
    synth, data = root / "synth", root / "service"
    data.mkdir(parents=True)
    # demo_sequences - 1 training sequences of demo_frames scans, plus one shorter
    # validation sequence (evaluating every model on it is part of the time budget).
    n_seq, n_frames = cfg.demo_sequences, cfg.demo_frames
    n_val = max(4, n_frames // 3)
    for out, seqs_n, frames_n, seed in (
        (synth, n_seq - 1, n_frames, 7),
        (root / "val", 1, n_val, 8),
    ):
        subprocess.run(
            [CONCORD, "synth", str(out), "--sequences", str(seqs_n), "--frames", str(frames_n),
             "--seed", str(seed), "--beams", str(cfg.demo_beams),
             "--columns", str(cfg.demo_columns), "--quiet"],
            check=True,
        )  # fmt: skip
    shutil.move(
        str(root / "val" / "sequences" / "00"), str(synth / "sequences" / f"{n_seq - 1:02d}")
    )
    shutil.rmtree(root / "val")
    seq_dirs = sorted((synth / "sequences").iterdir())
    port = _free_port()
    env = _env(data, port, cfg)
    log = open(root / "concord-up.log", "wb")  # noqa: SIM115 (closed in finally)
    up = subprocess.Popen(
        [CONCORD, "up"], env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True
    )
    timings: dict[str, float] = {}
    try:
        base = f"http://127.0.0.1:{port}"
        _wait_http(f"{base}/healthz", up)
        key = subprocess.run(
            [CONCORD, "admin", "create-key", "--role", "admin"],
            env=env, check=True, capture_output=True, text=True,
        ).stdout.strip().splitlines()[-1]  # fmt: skip
        api = Api(base, key, timeout=300)
        review_n = max(4, n_frames // 4)
        project = api.create_project(
            "demo", teacher_ranges=[1, 2, 3], student_past=1, theta=cfg.demo_theta,
            retrain_after_n_accepted=review_n,
        )  # fmt: skip
        pid = project["id"]
        cmap = ClassMap.builtin()
        t0 = time.perf_counter()
        seqs = [api.upload_sequence(pid, d, d.name) for d in seq_dirs]
        timings["upload_s"] = time.perf_counter() - t0
        train_ids = [s["id"] for s in seqs[:-1]]
        api.set_split(pid, {"labeled_percent": 20, "sequence_ids": train_ids})
        val = seqs[-1]
        api.set_split(pid, {"frames": [
            {"sequence_id": val["id"], "index": i, "split": "validation"}
            for i in range(val["frame_count"])
        ]})  # fmt: skip
        splits: dict[str, int] = {}
        for s in seqs:
            for f in api.get(f"/api/v1/sequences/{s['id']}/frames", limit=1000)["items"]:
                splits[f["split"]] = splits.get(f["split"], 0) + 1

        def job(kind: str, **params: Any) -> dict[str, Any]:
            t = time.perf_counter()
            print(f"demo: {kind} ...", flush=True)
            out = api.wait_job(api.start_job(pid, kind, **params)["id"], timeout_s=900)
            timings[f"{kind}_s"] = time.perf_counter() - t
            return out

        job("train_teachers")
        models0 = api.get(f"/api/v1/projects/{pid}/models")
        pl = job("pseudo_label")
        job("train_student")
        models1 = api.get(f"/api/v1/projects/{pid}/models")

        # Pseudo-label quality against the synthetic ground truth (D^u frames only).
        def pseudo_quality(label_set_id: int) -> dict[str, Any]:
            z = api.get(
                f"/api/v1/projects/{pid}/pseudo-labels.zip",
                label_set_id=label_set_id, include_labeled="false",
            )  # fmt: skip
            pairs, kept, total, right = [], 0, 0, 0
            with zipfile.ZipFile(io.BytesIO(z)) as zf:
                manifest = json.loads(zf.read("manifest.json"))
                for fr in manifest["frames"]:
                    if fr["source"] != "pseudo":
                        continue
                    name = f"sequences/{fr['sequence']}/predictions/{fr['frame']}.label"
                    pred = np.frombuffer(zf.read(name), dtype="<u4")
                    gt_path = (
                        synth / "sequences" / fr["sequence"] / "labels" / f"{fr['frame']}.label"
                    )
                    gt = np.fromfile(gt_path, dtype="<u4")
                    p_ids = _semantic_train_ids(pred, cmap.learning_map)
                    g_ids = _semantic_train_ids(gt, cmap.learning_map)
                    keep = p_ids != 0
                    kept, total = kept + int(keep.sum()), total + len(keep)
                    right += int((p_ids[keep] == g_ids[keep]).sum())
                    pairs.append((p_ids[keep], g_ids[keep]))
            return {
                "frames": len(pairs),
                "coverage": kept / total if total else 0.0,
                "miou_on_kept": _miou(pairs, cmap.num_classes) if pairs else None,
                "precision_on_kept": right / kept if kept else None,
                "zip_bytes": len(z),
            }

        quality0 = pseudo_quality(pl["result"]["label_set_id"])

        # Stand-in reviewer.
        t0 = time.perf_counter()
        decisions = {"accept": 0, "correct": 0, "reject": 0}
        reviewed = 0
        agreements: list[float] = []
        for item in list(api.review_queue(pid)):
            if decisions["accept"] + decisions["correct"] >= review_n:
                break
            api.post(f"/api/v1/review-items/{item['id']}/claim")
            pred = np.frombuffer(api.get(item["links"]["pseudo_labels"]), dtype="<u4")
            seq_name = next(s["name"] for s in seqs if s["id"] == item["sequence_id"])
            gt_file = synth / "sequences" / seq_name / "labels" / f"{item['frame_name']}.label"
            gt = np.fromfile(gt_file, dtype="<u4")
            keep = pred != 0
            agree = (
                float(np.mean((pred[keep] & 0xFFFF) == (gt[keep] & 0xFFFF))) if keep.any() else 0.0
            )
            coverage = float(keep.mean())
            agreements.append(round(agree, 3))
            if coverage < REJECT_BELOW_COVERAGE and decisions["reject"] < MAX_REJECTS:
                api.decide(item["id"], "reject")
                decisions["reject"] += 1
            elif agree >= cfg.demo_accept_agreement:
                api.decide(item["id"], "accept")
                decisions["accept"] += 1
            else:
                api.decide(item["id"], "correct", gt.tobytes())
                decisions["correct"] += 1
            reviewed += 1
        timings["review_s"] = time.perf_counter() - t0

        # The policy fires on the decision that reaches N; wait for that retraining.
        print("demo: waiting for the policy-triggered retraining ...", flush=True)
        t0 = time.perf_counter()
        deadline = time.monotonic() + 60
        retrains: list[dict[str, Any]] = []
        while not retrains and time.monotonic() < deadline:
            retrains = api.jobs(pid, type="retrain")
            time.sleep(0.5)
        if not retrains:
            raise RuntimeError("the retraining policy did not start a job")
        rt = api.wait_job(retrains[-1]["id"], timeout_s=1200)
        timings["retrain_s"] = time.perf_counter() - t0
        models2 = api.get(f"/api/v1/projects/{pid}/models")
        quality1 = pseudo_quality(rt["result"]["pseudo_labels"]["label_set_id"])
        t0 = time.perf_counter()
        final_zip = api.get(f"/api/v1/projects/{pid}/pseudo-labels.zip")
        (root / "pseudo-labels.zip").write_bytes(final_zip)
        timings["download_s"] = time.perf_counter() - t0
        first_teachers = [m for m in models0 if m["role"] == "teacher"]
        new_ids = set(rt["result"]["teachers"])
        report: dict[str, Any] = {
            "dataset": {"training_sequences": n_seq - 1, "frames_per_sequence": n_frames,
                        "validation_frames": n_val, "beams": cfg.demo_beams,
                        "columns": cfg.demo_columns, "train_steps": cfg.demo_train_steps,
                        "train_lr": cfg.demo_train_lr,
                        "train_batch_size": cfg.demo_train_batch_size},
            "frames_per_split": splits,
            "miou": {
                "teachers_before": _mean_val(first_teachers, "teacher"),
                "teachers_before_each": {
                    f"-{m['window_past']}:{m['window_future']}": m["metrics"].get("val_miou")
                    for m in first_teachers
                },
                "student_before": _mean_val(models1, "student"),
                "teachers_after_candidate": _mean_val(
                    [m for m in models2 if m["id"] in new_ids], "teacher"
                ),
                "student_after_candidate": next(
                    (m["metrics"].get("val_miou") for m in models2
                     if m["id"] == rt["result"]["student"]), None,
                ),
                "teachers_promoted_now": _mean_val(models2, "teacher", promoted=True),
                "student_promoted_now": _mean_val(models2, "student", promoted=True),
            },
            "pseudo_labels": {"before_retraining": quality0, "after_retraining": quality1,
                              "theta": project["theta"]},
            "review": {"reviewed": reviewed, **decisions, "policy_n": review_n,
                       "accept_agreement": cfg.demo_accept_agreement,
                       "agreement_per_item": agreements},
            "retraining": {"job": rt["id"], "trigger": rt["result"]["trigger"],
                           "promotion": rt["result"]["promotion"]},
            "download": {"zip_bytes": len(final_zip), "path": str(root / "pseudo-labels.zip")},
            "timings_s": {k: round(v, 2) for k, v in timings.items()},
        }  # fmt: skip
        report["timings_s"]["total_s"] = round(time.perf_counter() - t_start, 2)
        api.close()
        return report
    finally:
        _stop(up)
        log.close()


def _f(v: float | None, nd: int = 3) -> str:
    return "-" if v is None else f"{v:.{nd}f}"


def format_report(report: dict[str, Any]) -> str:
    """The printed report: short tables of what ``demo-report.json`` holds."""
    m, q, r, d = report["miou"], report["pseudo_labels"], report["review"], report["dataset"]
    prom = report["retraining"]["promotion"]
    lines = [
        "Concord demo report (also in demo-report.json)",
        f"data: {d['training_sequences']} training sequences x {d['frames_per_sequence']} "
        f"frames + {d['validation_frames']} validation frames, {d['beams']} beams x "
        f"{d['columns']} columns; {d['train_steps']} Adam steps of {d['train_batch_size']} "
        f"window(s) per training, lr {d['train_lr']}",
        "frames per split: " + ", ".join(f"{k} {v}" for k, v in report["frames_per_split"].items()),
        "",
        "| validation mIoU | first training | retraining (candidate) | promoted now |",
        "|---|---|---|---|",
        f"| teachers (mean) | {_f(m['teachers_before'])} | {_f(m['teachers_after_candidate'])} "
        f"| {_f(m['teachers_promoted_now'])} |",
        f"| student | {_f(m['student_before'])} | {_f(m['student_after_candidate'])} "
        f"| {_f(m['student_promoted_now'])} |",
        "teachers before, each: "
        + ", ".join(f"T{k} {_f(v)}" for k, v in m["teachers_before_each"].items()),
        "",
        f"| pseudo-labels (D^u, theta {q['theta']}) | frames | coverage | mIoU vs truth "
        "| precision |",
        "|---|---|---|---|---|",
    ]
    for when in ("before_retraining", "after_retraining"):
        x = q[when]
        lines.append(
            f"| {when.replace('_', ' ')} | {x['frames']} | {_f(x['coverage'])} "
            f"| {_f(x['miou_on_kept'])} | {_f(x['precision_on_kept'])} |"
        )
    lines += [
        "",
        f"review (stand-in reviewer: accept when >= {r['accept_agreement']:.0%} of kept points "
        f"agree with the truth, else correct): {r['reviewed']} reviewed, {r['accept']} "
        f"accepted, {r['correct']} corrected, {r['reject']} rejected; agreement per item "
        f"{r['agreement_per_item']}",
        f"retraining: job {report['retraining']['job']} triggered by "
        f"{report['retraining']['trigger']} (policy N = {r['policy_n']})",
    ]
    for role in ("teacher", "student"):
        p = prom[role]
        verdict = "promoted" if p.get("promote") else "kept the current one"
        lines.append(
            f"  {role}: candidate {_f(p.get('candidate_miou'))} vs promoted "
            f"{_f(p.get('incumbent_miou'))} -> {verdict} ({p.get('reason')})"
        )
    lines += ["", "| job / stage | seconds |", "|---|---|"]
    lines += [f"| {k.removesuffix('_s')} | {v:.1f} |" for k, v in report["timings_s"].items()]
    return "\n".join(lines)


def main() -> None:
    try:
        report = run()
    except Exception as exc:
        print(f"error: demo failed: {exc} (log: {ROOT / 'concord-up.log'})", file=sys.stderr)
        raise SystemExit(1) from None
    text = json.dumps(report, indent=2)
    Path("demo-report.json").write_text(text + "\n", "utf-8")
    print("\n" + format_report(report))


if __name__ == "__main__":
    main()
