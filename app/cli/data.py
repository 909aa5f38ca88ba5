"""``concord inspect``: summarise and validate a dataset, a sequence folder or one scan."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from app.cli.errors import one_line_errors

if TYPE_CHECKING:
    from models.inspection import (
        ClassCount,
        Inspection,
        Problem,
        ScanSummary,
        SequenceSummary,
        Stats,
    )

# Problems listed in the text table; --json always carries all of them.
_MAX_LISTED_PROBLEMS = 50
EXIT_PROBLEMS = 1


def register(cli: typer.Typer) -> None:
    """Attach this module's commands to the root CLI."""
    cli.command("inspect")(inspect_cmd)


@one_line_errors
def inspect_cmd(
    path: Annotated[
        Path, typer.Argument(help="Dataset root, sequence folder, or .bin/.pcd/.ply scan.")
    ],
    as_json: Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")] = False,
    class_map: Annotated[
        str | None,
        typer.Option(
            "--class-map",
            help="Built-in map (semantic-kitti, semantic-kitti-all) or a YAML file.",
        ),
    ] = None,
    fast: Annotated[
        bool,
        typer.Option("--fast", help="Skip reading point values (no NaN/inf check); sizes only."),
    ] = False,
) -> None:
    """Frames, points per frame, class histogram, labeled frames, pose steps and problems.

    Exit code 0 when valid, 1 when validation problems were found (they are printed), 2 when
    PATH cannot be inspected at all.
    """
    # Imported here so `concord --help` stays fast (numpy, yaml load only when needed).
    from app.settings import get_settings
    from models.classmap import ClassMap
    from models.inspection import inspect_path

    cmap = ClassMap.resolve(class_map)
    result = inspect_path(
        path, cmap, check_points=not fast, rigid_tol=get_settings().pose_rigid_tol
    )
    if as_json:
        typer.echo(json.dumps(result.to_dict(), indent=2))
    else:
        typer.echo(render(result))
    if not result.ok:
        typer.echo(f"error: {len(result.problems)} validation problem(s) in {path}", err=True)
        raise typer.Exit(EXIT_PROBLEMS)


# ---------------------------------------------------------------------------- text output
def _num(v: float, digits: int = 0) -> str:
    return f"{v:,.{digits}f}"


def _stats(s: Stats | None, digits: int) -> str:
    if s is None:
        return "-"
    return (
        f"min {_num(s.min, digits)}  median {_num(s.median, digits)}  "
        f"max {_num(s.max, digits)}  mean {_num(s.mean, digits)}"
    )


def _classes(classes: list[ClassCount]) -> list[str]:
    if not classes:
        return ["  classes           (no labels)"]
    rows = [
        "  classes",
        f"    {'raw id':>6}  {'name':<22} {'train':>5} {'points':>14} {'share':>7}",
    ]
    for c in classes:
        train = "-" if c.train_id is None else str(c.train_id)
        rows.append(
            f"    {c.raw_id:>6}  {c.name:<22} {train:>5} {c.points:>14,} {100 * c.share:>6.2f}%"
        )
    return rows


def _problems(problems: list[Problem]) -> list[str]:
    rows = [f"  problems          {len(problems)}"]
    rows += [f"    [{p.code}] {p}" for p in problems[:_MAX_LISTED_PROBLEMS]]
    if len(problems) > _MAX_LISTED_PROBLEMS:
        rows.append(f"    ... {len(problems) - _MAX_LISTED_PROBLEMS} more (see --json)")
    return rows


def _sequence(s: SequenceSummary) -> list[str]:
    rows = [
        f"sequence {s.name}  ({s.path})",
        f"  frames            {s.frames:,}  (labeled {s.labeled_frames:,})",
        f"  points/frame      {_stats(s.points_per_frame, 0)}  (total {s.total_points:,})",
        f"  pose step (m)     {_stats(s.pose_step_m, 3)}",
        f"  duration (s)      {'-' if s.duration_s is None else _num(s.duration_s, 2)}",
        *_classes(s.classes),
        *_problems(s.problems),
    ]
    rows += [f"  note: {n}" for n in s.notes]
    return rows


def _scan(s: ScanSummary) -> list[str]:
    def vec(v: list[float] | None) -> str:
        return "-" if v is None else "(" + ", ".join(f"{x:.2f}" for x in v) + ")"

    return [
        f"scan {s.path}  ({s.format})",
        f"  points            {s.points:,}  ({'labeled' if s.labeled else 'unlabeled'})",
        f"  bounds (m)        min {vec(s.bounds_min)}  max {vec(s.bounds_max)}",
        f"  intensity         {vec(s.intensity_range)}",
        *_classes(s.classes),
        *_problems(s.problems),
    ]


def render(result: Inspection) -> str:
    """The human-readable table printed by ``concord inspect``."""
    lines = [f"{result.kind} {result.path}  (class map {result.class_map})", ""]
    if result.scan is not None:
        lines += _scan(result.scan)
    for seq in result.sequences:
        lines += [*_sequence(seq), ""]
    n = len(result.problems)
    lines.append("OK: no validation problems" if n == 0 else f"FAILED: {n} validation problem(s)")
    return "\n".join(lines)
