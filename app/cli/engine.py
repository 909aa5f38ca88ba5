"""``concord`` engine subcommands: train-teachers, pseudo-label, train-student, predict.

Dataset folders in, files out; no server needed. Heavy imports (torch) happen inside the
commands so ``concord --help`` stays fast.

Run folder written by ``train-teachers``::

    RUN/teacher-pN-fN.pt ...  one checkpoint per temporal range (past N, future N)
    RUN/run.json              teachers (file, window, val mIoU) + the labeled split
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from app.cli.errors import fail, one_line_errors
from app.cli.runs import (
    RUN_FILE,
    STUDENT_FILE,
    ProgressBar,
    explicit_epochs,
    labeled_by_name,
    load_run,
    student_frames,
)

if TYPE_CHECKING:
    from models.classmap import ClassMap
    from models.dataset import FrameRef
    from models.inference import Predictor
    from models.theta_choice import ThetaChoice
    from models.training import Progress, TrainConfig

DeviceOpt = Annotated[
    str | None, typer.Option("--device", help="auto, cpu or cuda (default: CONCORD_DEVICE).")
]
EpochsOpt = Annotated[
    int | None,
    typer.Option("--epochs", min=1, help="Training epochs (instead of the config's steps)."),
]
SeedOpt = Annotated[int, typer.Option("--seed", help="Random seed (weights, order, augmentation).")]
ConfigOpt = Annotated[
    Path | None,
    typer.Option("--config", help="YAML/JSON training config (network sizes, lr, batch size)."),
]
ClassMapOpt = Annotated[
    str | None, typer.Option("--class-map", help="Built-in map name or YAML file.")
]
ValOpt = Annotated[
    Path | None,
    typer.Option(
        "--val",
        help="Labeled validation dataset: records val mIoU (detection: val mAP) in checkpoints.",
    ),
]
TaskOpt = Annotated[
    str,
    typer.Option(
        "--task", help="segmentation (point labels) or detection (3D boxes, docs/DETECTION.md)."
    ),
]


def register(cli: typer.Typer) -> None:
    """Attach this module's commands to the root CLI."""
    cli.command("train-teachers")(train_teachers_cmd)
    cli.command("pseudo-label")(pseudo_label_cmd)
    cli.command("train-student")(train_student_cmd)
    cli.command("predict")(predict_cmd)


# ---------------------------------------------------------------------------- helpers
def parse_ranges(spec: str) -> list[int]:
    """``"1,2,3"`` -> ``[1, 2, 3]`` (positive, unique)."""
    try:
        ranges = [int(s) for s in spec.split(",") if s.strip()]
    except ValueError:
        raise ValueError(
            f"--ranges {spec!r}: expected comma-separated integers like 1,2,3"
        ) from None
    if not ranges or any(r < 0 for r in ranges) or len(set(ranges)) != len(ranges):
        raise ValueError(f"--ranges {spec!r}: expected distinct non-negative integers")
    return ranges


def parse_window(spec: str) -> tuple[int, int]:
    """``"-1:0"`` -> ``(past=1, future=0)``."""
    a, sep, b = spec.partition(":")
    try:
        lo, hi = int(a), int(b)
    except ValueError:
        raise ValueError(f"--window {spec!r}: expected -M:F such as -1:0") from None
    if not sep or lo > 0 or hi < 0:
        raise ValueError(f"--window {spec!r}: expected -M:F with M >= 0, F >= 0")
    return -lo, hi


def _settings_device(device: str | None) -> str:
    from app.settings import get_settings

    return device or get_settings().device


def _setup_torch() -> None:
    import torch

    from app.settings import get_settings

    torch.set_num_threads(max(1, get_settings().torch_threads))


def _folder_val_refs(val: Path | None) -> list[FrameRef] | None:
    """The labeled frames of the ``--val`` dataset folder."""
    if val is None:
        return None
    from models.dataset import FrameRef
    from models.sequence import find_sequences

    refs = [
        FrameRef(s.root, i) for s in find_sequences(val) for i in range(len(s)) if s.has_labels(i)
    ]
    if not refs:
        raise ValueError(f"{val}: --val dataset has no labeled frames")
    return refs


def _fit(
    cfg: TrainConfig,
    refs: list[FrameRef],
    classmap: ClassMap,
    out: Path,
    val: list[FrameRef] | None,
    split: dict[str, Any],
    progress: Progress,
    init: Path | None = None,
) -> dict[str, Any]:
    """:func:`app.loop.training.fit` into ``out`` (resumed or kept when already there)."""
    from app.loop.training import fit
    from models.checkpoint import load_checkpoint

    warm = load_checkpoint(init) if init is not None else None
    done = fit(cfg, refs, classmap, val=val, progress=progress, init=warm, out=out, split=split)
    if done.kept:
        typer.echo(f"{out}: already trained, kept", err=True)
    return done.checkpoint.metrics


# ---------------------------------------------------------------------------- commands
@one_line_errors
def train_teachers_cmd(
    data: Annotated[Path, typer.Argument(help="Dataset root (sequences/SS) or one sequence.")],
    out: Annotated[Path, typer.Option("--out", help="Run folder to write checkpoints into.")],
    ranges: Annotated[
        str, typer.Option("--ranges", help="Temporal ranges n of T_{-n:n}.")
    ] = "1,2,3",
    labeled_fraction: Annotated[
        float, typer.Option("--labeled-fraction", help="First fraction of every sequence labeled.")
    ] = 0.2,
    frames: Annotated[
        str | None,
        typer.Option("--frames", help="Explicit labeled frames, e.g. '00:0-9,20;01:0-4'."),
    ] = None,
    past_only: Annotated[
        bool, typer.Option("--past-only", help="Past-only teachers T_{-n:0}.")
    ] = False,
    epochs: EpochsOpt = None,
    seed: SeedOpt = 0,
    device: DeviceOpt = None,
    config: ConfigOpt = None,
    class_map: ClassMapOpt = None,
    val: ValOpt = None,
    task: TaskOpt = "segmentation",
) -> None:
    """Train one teacher per temporal range on the labeled split of DATA."""
    from app.cli import detection
    from models.classmap import ClassMap
    from models.sequence import find_sequences
    from models.splits import AbsentClassWarning, make_split, parse_frame_list
    from models.training import load_train_config, with_window

    if detection.check_task(task):
        if class_map is not None:
            raise fail("--class-map: detection uses the box classes (Car, Truck, ...)")
        _setup_torch()
        over = {"epochs": epochs, "seed": seed, "device": _settings_device(device)}
        fr = parse_frame_list(frames) if frames else None
        ranges_ = parse_ranges(ranges)
        detection.train_teachers(
            data, out, ranges_, labeled_fraction, fr, past_only, over, config, val
        )
        return
    _setup_torch()
    cm = ClassMap.resolve(class_map)
    seqs = find_sequences(data)
    rs = parse_ranges(ranges)
    base = load_train_config(config, cm.num_classes)  # fails before any work or warning
    import warnings

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", AbsentClassWarning)
        split = make_split(
            seqs, labeled_fraction, parse_frame_list(frames) if frames else None, classmap=cm
        )
    for w in caught:
        typer.echo(f"warning: {w.message}", err=True)
    if not split.labeled:
        raise fail("no labeled frames in the split")
    val_refs = _folder_val_refs(val)
    out.mkdir(parents=True, exist_ok=True)
    teachers = []
    for n in rs:
        cfg = with_window(
            base,
            n,
            0 if past_only else n,
            epochs=epochs,
            seed=seed,
            device=_settings_device(device),
        )
        cfg = explicit_epochs(cfg, epochs)
        path = out / f"teacher-p{cfg.network.past}-f{cfg.network.future}.pt"
        metrics = _fit(
            cfg,
            split.labeled,
            cm,
            path,
            val_refs,
            split.to_json(),
            ProgressBar(f"teacher {cfg.network.window_name}"),
        )
        teachers.append(
            {
                "file": path.name,
                "window": cfg.network.window_name,
                "val_miou": metrics.get("val_miou"),
            }
        )
    from models.atomic import atomic_write_text

    run = {"teachers": teachers, "split": split.to_json(), "data": str(data)}
    atomic_write_text(out / RUN_FILE, json.dumps(run, indent=2))
    typer.echo(f"wrote {len(teachers)} teachers to {out}")


@one_line_errors
def pseudo_label_cmd(
    data: Annotated[Path, typer.Argument(help="Dataset root (sequences/SS) or one sequence.")],
    teachers: Annotated[Path, typer.Option("--teachers", help="Run folder of train-teachers.")],
    out: Annotated[Path, typer.Option("--out", help="Pseudo-label folder PL to write.")],
    lam: Annotated[float | None, typer.Option("--lambda", min=0, help="Agreement bonus.")] = None,
    theta: Annotated[
        float | None, typer.Option("--theta", help="Confidence threshold (below: ignore).")
    ] = None,
    method: Annotated[
        str, typer.Option("--method", help="concordance, ct (best single teacher) or ensemble.")
    ] = "concordance",
    views: Annotated[
        int,
        typer.Option(
            "--views",
            min=1,
            help="Test-time augmentation: average each teacher over this many rotated / "
            "mirrored copies of every window (1: off; cost grows with it).",
        ),
    ] = 1,
    target_precision: Annotated[
        float | None,
        typer.Option(
            "--target-precision",
            min=0.01,
            max=1.0,
            help="Instead of --theta: the lowest theta whose pseudo-labels on the labeled "
            "frames of --val reach this precision (e.g. 0.9).",
        ),
    ] = None,
    val: Annotated[
        Path | None,
        typer.Option("--val", help="Labeled validation dataset for --target-precision (not D^l)."),
    ] = None,
    device: DeviceOpt = None,
    task: TaskOpt = "segmentation",
) -> None:
    """Pseudo-label every unlabeled frame of DATA with the teachers of a run."""
    from app.cli import detection
    from app.settings import get_settings
    from models.inference import METHODS, Predictor, pseudo_label_dataset
    from models.sequence import find_sequences

    if detection.check_task(task):
        if views != 1 or target_precision is not None or val is not None:
            raise fail("--views, --target-precision and --val are not built for detection")
        _setup_torch()
        s = get_settings()
        detection.pseudo_label(
            data,
            teachers,
            out,
            s.concordance_lambda if lam is None else lam,
            s.concordance_theta if theta is None else theta,
            method,
            _settings_device(device),
        )
        return
    if method not in METHODS:
        raise fail(f"--method {method!r}: choose from {', '.join(METHODS)}")
    if target_precision is not None and theta is not None:
        raise fail("--theta and --target-precision: give one (the target chooses theta)")
    if (target_precision is None) != (val is None):
        raise fail("--target-precision and --val go together (theta is chosen on --val)")
    _setup_torch()
    s = get_settings()
    run = load_run(teachers)
    dev = _settings_device(device)
    preds = [Predictor.load(teachers / t["file"], dev, views) for t in run["teachers"]]
    lam = s.concordance_lambda if lam is None else lam
    extra: dict[str, Any] = {"labeled": run.get("split", {}).get("labeled", {})}
    cmap = None
    if target_precision is not None and val is not None:
        choice = _choose_theta(preds, val, run, target_precision, lam, method)
        theta, cmap = choice.theta, choice.confidence_map
        extra["theta_choice"] = {**choice.describe(), "val": str(val)}
        met = "" if choice.met else f" (target {target_precision} not reached: most precise)"
        typer.echo(
            f"theta {choice.theta:g} chosen on {choice.frames} validation frames: precision "
            f"{choice.precision:.3f} at coverage {choice.coverage:.3f}{met}"
        )
    labeled = labeled_by_name(run.get("split", {}))
    frames = {
        seq.root: [i for i in range(len(seq)) if i not in labeled.get(seq.name, set())]
        for seq in find_sequences(data)
    }
    from tqdm import tqdm

    bar = tqdm(total=sum(map(len, frames.values())), desc=f"pseudo-label ({method})", unit="scan")
    manifest = pseudo_label_dataset(
        preds,
        frames,
        out,
        lam=lam,
        theta=s.concordance_theta if theta is None else theta,
        method=method,  # type: ignore[arg-type]
        progress=lambda done, total: bar.update(1),
        extra=extra,
        confidence_map=cmap,
    )
    bar.close()
    typer.echo(
        f"wrote {manifest['counts']['frames']} frames to {out} "
        f"(coverage {manifest['coverage']:.3f})"
    )
    none = [k for k, n in manifest["class_points"].items() if n == 0]
    counts = manifest["counts"]
    if manifest["theta"] is not None and counts["points"] and not counts["labeled_points"]:
        typer.echo(
            f"warning: theta {manifest['theta']:g} kept no point (every confidence is below "
            "it): lower --theta, or choose it with --target-precision and --val",
            err=True,
        )
    elif none:  # a student trained from this folder learns these from D^l alone, if at all
        typer.echo(f"warning: no pseudo-labeled points of: {', '.join(none)}", err=True)


def _choose_theta(
    preds: list[Predictor],
    val: Path,
    run: dict[str, Any],
    target: float,
    lam: float,
    method: str,
) -> ThetaChoice:
    """theta for ``target`` precision on the labeled frames of ``val`` that the teachers were
    not trained on (frames of the run's labeled split would flatter the teachers), with the
    map that calibrates ``c`` fitted on the same frames."""
    from models.dataset import FrameRef
    from models.sequence import find_sequences
    from models.theta_choice import choose_theta

    trained = {
        str(Path(k).resolve()): set(v)
        for k, v in (run.get("split", {}).get("labeled") or {}).items()
    }
    frames = [
        FrameRef(seq.root, i)
        for seq in find_sequences(val)
        for i in range(len(seq))
        if seq.has_labels(i) and i not in trained.get(str(seq.root.resolve()), set())
    ]
    if not frames:
        raise ValueError(f"{val}: --val has no labeled frames outside the teachers' training split")
    return choose_theta(preds, frames, target, lam=lam, method=method, calibrate=True)  # type: ignore[arg-type]


@one_line_errors
def train_student_cmd(
    data: Annotated[Path, typer.Argument(help="Dataset root (sequences/SS) or one sequence.")],
    pseudo_labels: Annotated[
        Path, typer.Option("--pseudo-labels", help="PL folder written by pseudo-label.")
    ],
    out: Annotated[Path, typer.Option("--out", help="Run folder for student.pt.")],
    window: Annotated[str, typer.Option("--window", help="Student window -M:0.")] = "-1:0",
    epochs: EpochsOpt = None,
    seed: SeedOpt = 0,
    device: DeviceOpt = None,
    config: ConfigOpt = None,
    val: ValOpt = None,
    init: Annotated[
        Path | None,
        typer.Option(
            "--init",
            help="Warm start from this checkpoint's weights (e.g. the supervised model or the "
            "previous round's student.pt); same layer sizes, any window.",
        ),
    ] = None,
    task: TaskOpt = "segmentation",
) -> None:
    """Train an online student on the labeled frames (c = 1) plus the pseudo-labels (c)."""
    from app.cli import detection
    from models.dataset import FrameRef
    from models.inference import PseudoLabelPaths

    past, future = parse_window(window)
    if future != 0:
        raise fail(f"--window {window!r}: a student sees no future frames (use -M:0)")
    if init is not None and not init.is_file():
        raise fail(f"--init {init}: no such checkpoint")
    is_detection = detection.check_task(task)
    _setup_torch()
    mpath = pseudo_labels / "manifest.json"
    try:
        manifest = json.loads(mpath.read_text("utf-8"))
    except FileNotFoundError:
        raise fail(f"{mpath}: not a pseudo-label folder (no manifest.json)") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise fail(f"{mpath}: unreadable manifest: {exc}") from None
    if is_detection:
        if init is not None:
            raise fail("--init is not built for detection")
        over = {"epochs": epochs, "seed": seed, "device": _settings_device(device)}
        detection.train_student(data, pseudo_labels, manifest, out, past, over, config, val)
        return
    if manifest.get("task") == "detection":
        raise fail(f"{pseudo_labels}: box pseudo-labels: train the student with --task detection")
    from models.classmap import ClassMap

    cm = ClassMap.from_yaml_text(manifest["classmap_yaml"], path=str(mpath))
    refs: list[FrameRef] = []
    for seq, i, pseudo in student_frames(data, manifest):
        if not pseudo:
            refs.append(FrameRef(seq.root, i))
            continue
        p = PseudoLabelPaths.of(pseudo_labels, seq.name, seq.frame_names[i])
        refs.append(FrameRef(seq.root, i, labels=p.labels, confidence=p.confidence))
    if not refs:
        raise fail(f"{data}: no frame is labeled or pseudo-labeled by {pseudo_labels}")
    from models.training import load_train_config, with_window

    cfg = with_window(
        load_train_config(config, cm.num_classes),
        past,
        0,
        epochs=epochs,
        seed=seed,
        device=_settings_device(device),
    )
    cfg = explicit_epochs(cfg, epochs)
    out.mkdir(parents=True, exist_ok=True)
    split = {
        "labeled": manifest.get("labeled", {}),
        "pseudo_labels": str(pseudo_labels),
        "pseudo_label_method": manifest.get("method"),
        **({"init": str(init)} if init is not None else {}),
    }
    path = out / STUDENT_FILE
    bar = ProgressBar(f"student {cfg.network.window_name}")
    metrics = _fit(cfg, refs, cm, path, _folder_val_refs(val), split, bar, init)
    extra = f", val mIoU {metrics['val_miou']:.3f}" if metrics.get("val_miou") is not None else ""
    typer.echo(f"wrote {path} ({len(refs)} frames{extra})")


@one_line_errors
def predict_cmd(
    source: Annotated[
        Path, typer.Argument(help="Dataset root, sequence folder, or one .bin/.pcd/.ply scan.")
    ],
    model: Annotated[Path, typer.Option("--model", help="Checkpoint (e.g. RUN/student.pt).")],
    out: Annotated[Path, typer.Option("--out", help="Output folder.")],
    device: DeviceOpt = None,
    task: TaskOpt = "segmentation",
) -> None:
    """Predict labels with a checkpoint; writes predictions/NNNNNN.label (raw ids), or with
    --task detection boxes/NNNNNN.txt (and label_2/ where the sequence has calib.txt)."""
    from app.cli import detection
    from models.formats.pointfile import POINT_SUFFIXES, read_scan
    from models.formats.semantickitti import write_label
    from models.inference import Predictor
    from models.sequence import find_sequences

    if detection.check_task(task):
        _setup_torch()
        detection.predict(source, model, out, _settings_device(device))
        return
    _setup_torch()
    pred = Predictor.load(model, _settings_device(device))
    cm = pred.classmap
    if source.is_file():
        if source.suffix.lower() not in POINT_SUFFIXES:
            raise fail(f"{source}: not a scan ({', '.join(POINT_SUFFIXES)}) or a dataset folder")
        points, _ = read_scan(source)
        write_label(
            out / "predictions" / f"{source.stem}.label",
            cm.to_raw(pred.predict_scan(points).argmax(1)),
        )
        typer.echo(f"wrote {out / 'predictions' / (source.stem + '.label')}")
        return
    from tqdm import tqdm

    seqs = find_sequences(source)
    n = 0
    for seq in seqs:
        for i in tqdm(range(len(seq)), desc=f"predict {seq.name}", unit="scan"):
            labels = cm.to_raw(pred.predict_probs(seq, i).argmax(1))
            write_label(
                out / "sequences" / seq.name / "predictions" / f"{seq.frame_names[i]}.label", labels
            )
            n += 1
    typer.echo(f"wrote {n} prediction files under {out}")
