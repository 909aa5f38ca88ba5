"""``concord evaluate DATA PRED``: per-class IoU and mIoU as the official SemanticKITTI tool.

Reads ``DATA/sequences/SS/labels/*.label`` and ``PRED/sequences/SS/predictions/*.label``
(raw uint32 ids), maps both through the class map and prints the IoU table, or a JSON dict
with ``--json``. ``--sequences 08`` reproduces the official tool's default validation split.

``concord evaluate-boxes GT PRED``: 3D detection AP (KITTI AP_R40 and Argoverse 2's
centre-distance AP) of ``PRED/sequences/SS/boxes/*.txt`` against ``GT``'s (docs/DETECTION.md).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import typer

from app.cli.errors import fail, one_line_errors

# options both commands share
AsJson = Annotated[bool, typer.Option("--json", help="Print the result as JSON.")]
Sequences = Annotated[
    str | None,
    typer.Option(
        "--sequences",
        help="Comma-separated sequences (e.g. 08). Default: every sequence of PRED that has "
        "a predictions folder (evaluate) or a boxes folder (evaluate-boxes).",
    ),
]
OnlyPredicted = Annotated[
    bool,
    typer.Option(
        "--only-predicted",
        help="Evaluate only frames that have a prediction file (e.g. a pseudo-label folder "
        "covering the unlabeled frames); by default every ground-truth file needs one.",
    ),
]


def register(cli: typer.Typer) -> None:
    """Attach this module's commands to the root CLI."""
    cli.command("evaluate")(evaluate_cmd)
    cli.command("evaluate-boxes")(evaluate_boxes_cmd)


def _parse_sequences(spec: str | None) -> list[str] | None:
    if spec is None:
        return None
    seqs = [s.strip() for s in spec.split(",") if s.strip()]
    if not seqs:
        raise fail("--sequences: give a comma-separated list such as 08 or 00,08")
    return seqs


def _parse_thetas(spec: str | None) -> list[float] | None:
    if spec is None:
        return None
    try:
        values = [float(s) for s in spec.split(",") if s.strip()]
    except ValueError:
        raise fail(f"--thetas: not a comma-separated list of numbers: {spec!r}") from None
    if not values:
        raise fail("--thetas: give thresholds such as 0.5,0.7,0.9")
    return values


@one_line_errors
def evaluate_cmd(
    data: Annotated[Path, typer.Argument(help="Dataset root with sequences/SS/labels.")],
    pred: Annotated[Path, typer.Argument(help="Prediction root with sequences/SS/predictions.")],
    as_json: AsJson = False,
    sequences: Sequences = None,
    class_map: Annotated[
        str | None,
        typer.Option(
            "--class-map", help="Built-in map (semantic-kitti, semantic-kitti-all) or a YAML file."
        ),
    ] = None,
    only_predicted: OnlyPredicted = False,
    thetas: Annotated[
        str | None,
        typer.Option(
            "--thetas",
            help="Comma-separated confidence thresholds: also report pseudo-label precision, "
            "coverage and mIoU per threshold from PRED/sequences/SS/confidence/*.npy.",
        ),
    ] = None,
) -> None:
    """Confusion matrix, per-class IoU, mIoU and accuracy, computed like evaluate_semantics.py."""
    from models.classmap import ClassMap
    from models.errors import FrameCountError
    from models.metrics import evaluate_folders

    cmap = ClassMap.resolve(class_map)
    try:
        result = evaluate_folders(
            data,
            pred,
            cmap,
            sequences=_parse_sequences(sequences),
            only_predicted=only_predicted,
            thetas=_parse_thetas(thetas),
        )
    except FrameCountError as exc:
        # a pseudo-label folder covers the unlabeled frames only: say how to evaluate it
        raise fail(f"{exc} (--only-predicted evaluates just the predicted frames)") from None
    result["class_map"] = cmap.name
    if as_json:
        typer.echo(json.dumps(result, indent=2))
    else:
        typer.echo(render(result))


def render(result: dict[str, Any]) -> str:
    """Text table: one row per evaluated class, then mIoU and accuracy (3 decimals, like the
    official tool, plus percentages)."""
    names = list(result["iou"])
    width = max([len(n) for n in names] + [5])
    lines = [
        f"sequences: {', '.join(result['sequences'])}   scans: {result['scans']}   "
        f"points: {result['points']:,}   class map: {result.get('class_map', '?')}",
        "",
        f"{'id':>3}  {'class':<{width}}  {'IoU':>6}  {'tp':>10}  {'fp':>10}  {'fn':>10}",
    ]
    for cls_id, name, tp, fp, fn in zip(
        result["evaluated"], names, result["tp"], result["fp"], result["fn"], strict=True
    ):
        value = result["iou"][name]
        lines.append(f"{cls_id:>3}  {name:<{width}}  {value:6.3f}  {tp:>10,}  {fp:>10,}  {fn:>10,}")
    lines += [
        "",
        f"mIoU      {result['miou']:.3f}  ({100 * result['miou']:.1f}%)",
        f"accuracy  {result['accuracy']:.3f}  ({100 * result['accuracy']:.1f}%)",
    ]
    pc = result.get("precision_coverage")
    if pc:
        lines += ["", f"{'theta':>6}  {'coverage':>8}  {'precision':>9}  {'mIoU':>6}  {'kept':>12}"]
        for th, cov, prec, miou, kept in zip(
            pc["theta"], pc["coverage"], pc["precision"], pc["miou"], pc["kept"], strict=True
        ):
            shown = "-" if prec is None else f"{prec:.3f}"
            lines.append(f"{th:6.3f}  {cov:8.3f}  {shown:>9}  {miou:6.3f}  {kept:>12,}")
    return "\n".join(lines)


def _parse_classes(spec: str | None) -> list[str]:
    from models.box_metrics import CLASSES, MIN_OVERLAP

    if spec is None:
        return list(CLASSES)
    names = [c.strip() for c in spec.split(",") if c.strip()]
    unknown = [c for c in names if c.lower() not in MIN_OVERLAP]
    if not names or unknown:
        raise fail(f"--classes: choose from {', '.join(CLASSES)} (got {spec!r})")
    return names


@one_line_errors
def evaluate_boxes_cmd(
    data: Annotated[Path, typer.Argument(help="Dataset root with sequences/SS/boxes.")],
    pred: Annotated[Path, typer.Argument(help="Prediction root with sequences/SS/boxes.")],
    as_json: AsJson = False,
    sequences: Sequences = None,
    only_predicted: OnlyPredicted = False,
    classes: Annotated[
        str | None,
        typer.Option(
            "--classes", help="Comma-separated classes (default: Car,Truck,Pedestrian,Cyclist)."
        ),
    ] = None,
    max_range: Annotated[
        float | None,
        typer.Option(
            "--max-range",
            min=0.0,
            help="Leave out boxes whose centre is this many metres or more from the sensor.",
        ),
    ] = None,
) -> None:
    """KITTI AP_R40 (BEV and 3D IoU, easy/moderate/hard) and Argoverse 2 centre-distance AP."""
    from models.box_evaluation import evaluate_box_folders
    from models.errors import FrameCountError

    try:
        result = evaluate_box_folders(
            data,
            pred,
            sequences=_parse_sequences(sequences),
            only_predicted=only_predicted,
            classes=_parse_classes(classes),
            max_range=max_range,
        )
    except FrameCountError as exc:
        raise fail(f"{exc} (--only-predicted evaluates just the predicted frames)") from None
    typer.echo(json.dumps(result, indent=2) if as_json else render_boxes(result))


def _ap(value: float | None) -> str:
    return "     -" if value is None else f"{value:6.3f}"


def render_boxes(result: dict[str, Any]) -> str:
    """Text tables: KITTI AP_R40 per class and difficulty (BEV, 3D), then Argoverse 2 AP."""
    kitti, av2 = result["kitti"], result["argoverse"]
    classes = result["classes"]
    width = max([len(c) for c in classes] + [5])
    rng = "none" if result["max_range"] is None else f"{result['max_range']:g} m"
    diffs = ("easy", "moderate", "hard")
    lines = [
        f"sequences: {', '.join(result['sequences'])}   frames: {result['frames']}   "
        f"max range: {rng}",
        "",
        "KITTI AP_R40 (IoU >= "
        + ", ".join(f"{c} {kitti['min_overlap'][c]:g}" for c in classes)
        + ")",
        f"{'class':<{width}}  {'n mod':>6}  {'BEV e':>6}  {'m':>6}  {'h':>6}  "
        f"{'3D e':>6}  {'m':>6}  {'h':>6}",
    ]
    for c in classes:
        vals = [_ap(kitti[k][c][d]) for k in ("bev", "3d") for d in diffs]
        lines.append(f"{c:<{width}}  {kitti['num_gt'][c]['moderate']:>6}  " + "  ".join(vals))
    mvals = [_ap(kitti["map"][k][d]) for k in ("bev", "3d") for d in diffs]
    lines += [f"{'mAP':<{width}}  {'':>6}  " + "  ".join(mvals), ""]
    thr = [f"{t:g}" for t in av2["thresholds"]]
    lines.append(f"Argoverse 2 AP (centre distance {' / '.join(thr)} m)")
    lines.append(
        f"{'class':<{width}}  {'n':>6}  {'AP':>6}  "
        + "  ".join(f"{t + ' m':>6}" for t in thr)
        + f"  {'ATE':>6}  {'ASE':>6}  {'AOE':>6}"
    )
    for c in classes:
        by_t = [_ap(av2["ap_by_threshold"][c][t]) for t in thr]
        errs = [_ap(av2[e][c]) for e in ("ate", "ase", "aoe")]
        lines.append(
            f"{c:<{width}}  {av2['num_gt'][c]:>6}  {_ap(av2['ap'][c])}  " + "  ".join(by_t + errs)
        )
    lines.append(f"{'mAP':<{width}}  {'':>6}  {_ap(av2['map'])}")
    return "\n".join(lines)
