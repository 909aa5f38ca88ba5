"""The ``concord`` command. Each module registers its subcommands; imports stay lazy so
``concord synth`` never loads FastAPI or Celery."""

from __future__ import annotations

import typer

from app.cli import data, engine, evaluate, service, synth, up
from app.cli.errors import OneLineGroup

cli = typer.Typer(
    name="concord",
    cls=OneLineGroup,
    help="Concord: pseudo-label LiDAR sequences with a concordance of temporal teachers.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
for module in (data, synth, engine, evaluate, service, up):
    module.register(cli)


def main() -> None:
    cli()
