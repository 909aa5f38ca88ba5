"""``concord synth``: write a synthetic SemanticKITTI-layout dataset (with boxes)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from app.cli.errors import fail, one_line_errors

if TYPE_CHECKING:
    from models.synth.config import SynthConfig

CLASS_MAPS = ("semantic-kitti", "semantic-kitti-all")


def register(cli: typer.Typer) -> None:
    """Attach this module's commands to the root CLI."""
    cli.command("synth")(synth_cmd)


def _parse_value(raw: str) -> Any:
    """A ``--set`` value: JSON when it parses (numbers, true/false), else the string."""
    try:
        return json.loads(raw)
    except json.JSONDecodeError:
        return raw


def build_config(
    config_file: Path | None,
    overrides: dict[str, Any],
    sets: list[str],
) -> SynthConfig:
    """Config from an optional JSON file, then ``--set key=value`` pairs, then explicit options.

    Raises ``ValueError`` naming the file or the offending key.
    """
    from pydantic import ValidationError

    from models.synth.config import SynthConfig

    data: dict[str, Any] = {}
    if config_file is not None:
        try:
            loaded = json.loads(config_file.read_text("utf-8"))
        except OSError as exc:
            raise ValueError(f"{config_file}: cannot read config: {exc.strerror}") from None
        except json.JSONDecodeError as exc:
            raise ValueError(f"{config_file}: not valid JSON: {exc}") from None
        if not isinstance(loaded, dict):
            raise ValueError(f"{config_file}: config must be a JSON object of knobs")
        # synth.json written by a previous run nests the knobs under "config".
        data.update(loaded["config"] if isinstance(loaded.get("config"), dict) else loaded)
    for item in sets:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"--set {item!r}: expected KEY=VALUE")
        data[key.strip().replace("-", "_")] = _parse_value(raw.strip())
    data.update({k: v for k, v in overrides.items() if v is not None})
    try:
        return SynthConfig.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        where = ".".join(str(p) for p in err["loc"]) or "config"
        source = f"{config_file}: " if config_file is not None else ""
        raise ValueError(f"{source}synth knob {where}: {err['msg']}") from None


@one_line_errors
def synth_cmd(
    out: Annotated[Path, typer.Argument(help="Output dataset root (OUT/sequences/SS/...).")],
    sequences: Annotated[int, typer.Option("--sequences", min=1, max=100, help="Sequences.")] = 1,
    frames: Annotated[
        int, typer.Option("--frames", min=1, help="Scans per sequence (10 Hz).")
    ] = 50,
    seed: Annotated[int, typer.Option("--seed", min=0, help="Seed; same seed, same bytes.")] = 0,
    beams: Annotated[int | None, typer.Option("--beams", min=1, help="LiDAR beams (64).")] = None,
    columns: Annotated[
        int | None, typer.Option("--columns", min=8, help="Firings per revolution (2048).")
    ] = None,
    class_map: Annotated[
        str | None,
        typer.Option(
            "--class-map",
            help="semantic-kitti (default): moving objects get static ids; "
            "semantic-kitti-all: moving ones get 252+ ids.",
        ),
    ] = None,
    config: Annotated[
        Path | None,
        typer.Option("--config", help="JSON object of knobs (or a previous OUT/synth.json)."),
    ] = None,
    set_: Annotated[
        list[str] | None,
        typer.Option("--set", help="Any knob as KEY=VALUE, repeatable, e.g. --set dropout=0.1."),
    ] = None,
    quiet: Annotated[bool, typer.Option("--quiet", help="No progress bar.")] = False,
) -> None:
    """Generate a synthetic town drive: SemanticKITTI scans, labels, poses, calib, times, boxes.

    Knobs and their defaults: see ``python -c "import models.synth; help(models.synth)"``.
    """
    if class_map is not None and class_map not in CLASS_MAPS:
        raise fail(f"--class-map: choose one of {', '.join(CLASS_MAPS)}, got {class_map!r}")
    overrides: dict[str, Any] = {"beams": beams, "columns": columns}
    if class_map is not None:
        overrides["moving_labels"] = class_map == "semantic-kitti-all"
    cfg = build_config(config, overrides, set_ or [])

    from tqdm import tqdm

    from models.synth.generate import generate_dataset

    with tqdm(total=sequences * frames, unit="scan", disable=quiet, desc="synth") as bar:

        def progress(done: int, _total: int) -> None:
            bar.update(done - bar.n)

        try:
            generate_dataset(out, sequences, frames, seed, cfg, progress)
        except FileExistsError as exc:
            raise fail(str(exc)) from None
    if not quiet:
        typer.echo(f"wrote {sequences} sequence(s) x {frames} scans to {out / 'sequences'}")
