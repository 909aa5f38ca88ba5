"""``concord evaluate DATA PRED``: per-class IoU and mIoU as the official SemanticKITTI tool.

Reads ``DATA/sequences/SS/labels/*.label`` and ``PRED/sequences/SS/predictions/*.label``
(raw uint32 ids), maps both through the class map and prints the IoU table, or a JSON dict
with ``--json``. ``--sequences 08`` reproduces the official tool's default validation split.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import typer

from app.cli.errors import fail, one_line_errors


def register(cli: typer.Typer) -> None:
    """Attach this module's commands to the root CLI."""
    cli.command("evaluate")(evaluate_cmd)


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
    as_json: Annotated[bool, typer.Option("--json", help="Print the result as JSON.")] = False,
    sequences: Annotated[
        str | None,
        typer.Option(
            "--sequences",
            help="Comma-separated sequences (e.g. 08). Default: every sequence of PRED "
            "that has a predictions folder.",
        ),
    ] = None,
    class_map: Annotated[
        str | None,
        typer.Option(
            "--class-map", help="Built-in map (semantic-kitti, semantic-kitti-all) or a YAML file."
        ),
    ] = None,
    only_predicted: Annotated[
        bool,
        typer.Option(
            "--only-predicted",
            help="Evaluate only frames that have a prediction (e.g. a pseudo-label folder "
            "covering the unlabeled frames); by default every label file needs one.",
        ),
    ] = False,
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
