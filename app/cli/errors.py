"""CLI error reporting: one line on stderr, non-zero exit."""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable, Sequence
from typing import Any, ParamSpec, TypeVar

import typer
from typer.core import TyperGroup

from models.errors import DataError

P = ParamSpec("P")
R = TypeVar("R")


def fail(message: str, code: int = 2) -> typer.Exit:
    """Print ``error: message`` to stderr and return the Exit to raise."""
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(code)


def one_line_errors(fn: Callable[P, R]) -> Callable[P, R]:
    """Turn data errors and missing files into a single ``error:`` line and exit code 2."""

    @functools.wraps(fn)
    def wrapper(*args: P.args, **kwargs: P.kwargs) -> R:
        try:
            return fn(*args, **kwargs)
        except (DataError, FileNotFoundError, ValueError) as exc:
            raise fail(str(exc)) from None

    return wrapper


class OneLineGroup(TyperGroup):
    """The top-level command group: the parser's own errors (an option out of range, a
    missing option, an unknown command) also end as one ``error:`` line and exit 2,
    instead of a usage box."""

    def main(  # type: ignore[override]
        self,
        args: Sequence[str] | None = None,
        prog_name: str | None = None,
        complete_var: str | None = None,
        standalone_mode: bool = True,
        **extra: Any,
    ) -> Any:
        argv = sys.argv[1:] if args is None else list(args)
        if not standalone_mode or not argv:  # bare `concord` prints its help, as before
            return super().main(argv, prog_name, complete_var, standalone_mode, **extra)
        try:
            rv = super().main(argv, prog_name, complete_var, False, **extra)
        except typer.Abort:
            typer.echo("error: aborted", err=True)
            sys.exit(1)
        except typer.TyperException as exc:  # every parser error (click's UsageError)
            fmt = getattr(exc, "format_message", None)
            msg = " ".join((fmt() if callable(fmt) else str(exc)).split())
            typer.echo(f"error: {msg}", err=True)
            sys.exit(int(getattr(exc, "exit_code", 2)))
        sys.exit(rv if isinstance(rv, int) else 0)
