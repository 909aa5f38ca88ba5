"""The ``--task detection`` side of the engine commands (``app.cli.engine`` dispatches here).

Same folders and run files as segmentation, with boxes instead of point labels:

- ``train-teachers``: the labeled split needs ``boxes/NNNNNN.txt`` files; teachers are
  ``concord_det`` checkpoints; ``run.json`` has ``"task": "detection"``;
- ``pseudo-label``: ``PL/sequences/SS/boxes/*.txt`` (every cluster, score = c, support),
  ``PL/sequences/SS/label_2/*.txt`` (kept boxes, camera frame) and ``manifest.json``;
- ``train-student``: labeled frames with their boxes (c = 1) plus the pseudo-labeled frames
  (c from the file; below the manifest's theta: don't care);
- ``predict``: ``OUT/sequences/SS/boxes/*.txt`` (+ ``label_2`` when the sequence has a
  ``calib.txt``), or ``OUT/boxes/NAME.txt`` for one scan file.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import typer

from app.cli.errors import fail
from app.cli.runs import (
    RUN_FILE,
    STUDENT_FILE,
    ProgressBar,
    explicit_epochs,
    labeled_by_name,
    load_run,
    student_frames,
)

TASKS = ("segmentation", "detection")


def check_task(task: str) -> bool:
    """True for detection; a one-line error for an unknown task."""
    if task not in TASKS:
        raise fail(f"--task {task!r}: choose from {', '.join(TASKS)}")
    return task == "detection"


def _boxed_refs(root: Path | None) -> list[Any] | None:
    if root is None:
        return None
    from models.detection_training import DetectionRef, box_file
    from models.sequence import find_sequences

    refs = [
        DetectionRef(s.root, i)
        for s in find_sequences(root)
        for i in range(len(s))
        if box_file(s, i).is_file()
    ]
    if not refs:
        raise ValueError(f"{root}: --val dataset has no box files")
    return refs


def _train(
    cfg: Any, refs: list[Any], out: Path, val: list[Any] | None, split: dict[str, Any], desc: str
) -> dict[str, Any]:
    from models.checkpoint import save_checkpoint
    from models.detection_training import train_detector

    bar = ProgressBar(desc)
    ckpt = train_detector(cfg, refs, val=val, split=split, progress=bar, checkpoint_path=out)
    save_checkpoint(out, ckpt)
    return ckpt.metrics


def train_teachers(
    data: Path, out: Path, ranges: list[int], labeled_fraction: float,
    frames: dict[str, list[int]] | None, past_only: bool, over: dict[str, Any],
    config: Path | None, val: Path | None,
) -> None:  # fmt: skip
    """One detector teacher per temporal range on the labeled frames' boxes."""
    from models.atomic import atomic_write_text
    from models.detection_training import box_split, detection_classmap
    from models.sequence import find_sequences
    from models.training import load_train_config, with_window

    seqs = find_sequences(data)
    base = load_train_config(config, detection_classmap().num_classes)
    labeled, split, absent = box_split(seqs, labeled_fraction, frames)
    if absent:
        typer.echo(f"warning: no labeled box of: {', '.join(absent)}", err=True)
    if not labeled:
        raise fail("no labeled frames in the split")
    val_refs = _boxed_refs(val)
    out.mkdir(parents=True, exist_ok=True)
    teachers = []
    for n in ranges:
        cfg = explicit_epochs(with_window(base, n, 0 if past_only else n, **over), over["epochs"])
        path = out / f"teacher-p{cfg.network.past}-f{cfg.network.future}.pt"
        metrics = _train(cfg, labeled, path, val_refs, split, f"teacher {cfg.network.window_name}")
        teachers.append({
            "file": path.name, "window": cfg.network.window_name,
            "val_map_3d_moderate": metrics.get("val_map_3d_moderate"),
            "val_map_av2": metrics.get("val_map_av2"),
        })  # fmt: skip
    run = {"task": "detection", "teachers": teachers, "split": split, "data": str(data)}
    atomic_write_text(out / RUN_FILE, json.dumps(run, indent=2))
    typer.echo(f"wrote {len(teachers)} detection teachers to {out}")


def pseudo_label(
    data: Path, run_dir: Path, out: Path, lam: float, theta: float | None, method: str,
    device: str,
) -> None:  # fmt: skip
    """Box pseudo-labels of every unlabeled frame of DATA from a detection run's teachers."""
    from models.detection_inference import (
        BOX_METHODS,
        DetectionPredictor,
        pseudo_label_boxes_dataset,
    )
    from models.sequence import find_sequences

    if method not in BOX_METHODS:
        raise fail(f"--method {method!r}: for detection choose from {', '.join(BOX_METHODS)}")
    run = load_run(run_dir)
    if run.get("task") != "detection":
        raise fail(f"{run_dir}: not a detection run (train it with --task detection)")
    preds = [DetectionPredictor.load(run_dir / t["file"], device) for t in run["teachers"]]
    labeled = labeled_by_name(run.get("split", {}))
    frames = {
        seq.root: [i for i in range(len(seq)) if i not in labeled.get(seq.name, set())]
        for seq in find_sequences(data)
    }
    from tqdm import tqdm

    bar = tqdm(
        total=sum(map(len, frames.values())), desc=f"box pseudo-labels ({method})", unit="scan"
    )
    manifest = pseudo_label_boxes_dataset(
        preds,
        frames,
        out,
        lam=lam,
        theta=theta,
        method=method,  # type: ignore[arg-type]
        progress=lambda done, total: bar.update(1),
        extra={"labeled": run.get("split", {}).get("labeled", {})},
    )
    bar.close()
    c = manifest["counts"]
    typer.echo(f"wrote {c['frames']} frames to {out} ({c['kept']} of {c['boxes']} boxes kept)")
    none = [k for k, n in manifest["class_boxes"].items() if n == 0]
    if none:
        typer.echo(f"warning: no kept pseudo-box of: {', '.join(none)}", err=True)


def student_theta(theta: float | list[float] | None) -> float | tuple[float, ...]:
    """A manifest's theta as the student's frames take it: one for every class or one per
    class (``None``, no threshold, keeps every box)."""
    if theta is None:
        return 0.0
    return tuple(theta) if isinstance(theta, list) else theta


def train_student(
    data: Path, pl_dir: Path, manifest: dict[str, Any], out: Path, past: int,
    over: dict[str, Any], config: Path | None, val: Path | None,
) -> None:  # fmt: skip
    """A past-only detector on the labeled frames' boxes plus the box pseudo-labels."""
    from models.detection_training import DetectionRef, detection_classmap
    from models.training import load_train_config, with_window

    if manifest.get("task") != "detection":
        raise fail(f"{pl_dir}: not a box pseudo-label folder (pseudo-label --task detection)")
    theta = manifest.get("theta")
    refs: list[DetectionRef] = []
    for seq, i, pseudo in student_frames(data, manifest):
        if not pseudo:
            refs.append(DetectionRef(seq.root, i))
            continue
        path = pl_dir / "sequences" / seq.name / "boxes" / f"{seq.frame_names[i]}.txt"
        refs.append(DetectionRef(seq.root, i, path, student_theta(theta)))
    if not refs:
        raise fail(f"{data}: no frame is labeled or pseudo-labeled by {pl_dir}")
    base = load_train_config(config, detection_classmap().num_classes)
    cfg = explicit_epochs(with_window(base, past, 0, **over), over["epochs"])
    out.mkdir(parents=True, exist_ok=True)
    split = {
        "labeled": manifest.get("labeled", {}),
        "pseudo_labels": str(pl_dir),
        "pseudo_label_method": manifest.get("method"),
    }
    path = out / STUDENT_FILE
    metrics = _train(cfg, refs, path, _boxed_refs(val), split, f"student {cfg.network.window_name}")
    got = metrics.get("val_map_av2")
    extra = f", val Argoverse mAP {got:.3f}" if got is not None else ""
    typer.echo(f"wrote {path} ({len(refs)} frames{extra})")


def predict(source: Path, model: Path, out: Path, device: str) -> None:
    """Boxes of every scan of SOURCE (or of one scan file) with a detector checkpoint."""
    from models.detection_inference import DetectionPredictor, calibration
    from models.formats.boxes import write_boxes
    from models.formats.kitti_labels import write_kitti_labels
    from models.formats.pointfile import POINT_SUFFIXES, read_scan
    from models.sequence import find_sequences

    pred = DetectionPredictor.load(model, device)
    if source.is_file():
        if source.suffix.lower() not in POINT_SUFFIXES:
            raise fail(f"{source}: not a scan ({', '.join(POINT_SUFFIXES)}) or a dataset folder")
        points, _ = read_scan(source)
        path = out / "boxes" / f"{source.stem}.txt"
        write_boxes(path, pred.boxes(pred.predict_scan(points)))
        typer.echo(f"wrote {path}")
        return
    from tqdm import tqdm

    n = 0
    for seq in find_sequences(source):
        cal = calibration(seq)
        base = out / "sequences" / seq.name
        for i in tqdm(range(len(seq)), desc=f"detect {seq.name}", unit="scan"):
            boxes = pred.boxes(pred.predict_window(seq.window(i, pred.past, pred.future)))
            name = seq.frame_names[i]
            write_boxes(base / "boxes" / f"{name}.txt", boxes)
            if cal is not None:
                write_kitti_labels(base / "label_2" / f"{name}.txt", boxes, cal[0], cal[1])
            n += 1
    typer.echo(f"wrote {n} box files under {out}")
