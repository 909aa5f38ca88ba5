"""``concord`` subcommands: service (``serve``, ``admin create-key``, ``db upgrade``)."""

from __future__ import annotations

import socket
from typing import Any

import typer

from app.cli.errors import fail


def register(cli: typer.Typer) -> None:
    """Attach this module's commands to the root CLI."""
    admin = typer.Typer(help="Administration: API keys, integrity check.", no_args_is_help=True)
    db = typer.Typer(help="Database schema.", no_args_is_help=True)
    cli.add_typer(admin, name="admin")
    cli.add_typer(db, name="db")

    @cli.command("serve")
    def serve(
        host: str | None = typer.Option(None, help="Bind address (default CONCORD_HOST)"),
        port: int | None = typer.Option(None, help="Port (default CONCORD_PORT)"),
        workers: int | None = typer.Option(
            None, min=1, help="uvicorn worker processes (default CONCORD_API_WORKERS)"
        ),
        migrate: bool = typer.Option(True, help="Run database migrations first"),
    ) -> None:
        """Run the HTTP API with uvicorn; settings come from CONCORD_* environment variables."""
        import uvicorn

        from app.db.migrate import upgrade
        from app.settings import get_settings

        settings = get_settings()
        if migrate:
            try:
                upgrade(settings.database_url)
            except Exception as exc:
                raise fail(
                    f"database {_safe_url(settings.database_url)}: {_one_line(exc)}"
                ) from None
            # The parent must not hand its connection pool to forked workers.
            from app.db.session import dispose_all

            dispose_all()
        options: dict[str, Any] = {
            "factory": True,
            "host": host or settings.host,
            "port": port or settings.port,
            "workers": workers or settings.api_workers,
            "log_level": settings.log_level.lower(),
            "access_log": False,
        }
        if options["workers"] > 1 and hasattr(socket, "SO_REUSEPORT"):
            # a listening socket per worker: the kernel spreads connections over them
            from app.cli.reuseport import ReusePortMultiprocess, reuseport_sockets

            config = uvicorn.Config("app.main:app_from_env", **options)
            sockets = reuseport_sockets(config.host, config.port, config.workers)
            ReusePortMultiprocess(config, sockets).run()
            return
        uvicorn.run("app.main:app_from_env", **options)

    @db.command("upgrade")
    def db_upgrade(revision: str = typer.Argument("head")) -> None:
        """Apply migrations to CONCORD_DATABASE_URL (idempotent)."""
        from app.db.migrate import current, upgrade
        from app.settings import get_settings

        url = get_settings().database_url
        try:
            upgrade(url, revision)
            typer.echo(f"database at revision {current(url)}")
        except Exception as exc:
            raise fail(f"database {_safe_url(url)}: {_one_line(exc)}") from None

    @admin.command("create-key")
    def create_key(
        role: str = typer.Option(..., help="annotator or admin"),
        project: int | None = typer.Option(None, help="Scope the key to this project id"),
        name: str = typer.Option("", help="A note to recognise the key by"),
    ) -> None:
        """Create an API key and print it once (only its hash is stored)."""
        from app.auth import KeyRequestError
        from app.auth import create_key as _create
        from app.db.migrate import upgrade
        from app.db.session import session_scope
        from app.db.tables import AuditLog
        from app.settings import get_settings

        url = get_settings().database_url
        try:
            upgrade(url)
            with session_scope(url) as session:
                row, key = _create(session, role, project, name)
                session.add(
                    AuditLog(
                        actor_key_id=None,
                        action="key.create",
                        target_type="api_key",
                        target_id=str(row.id),
                        details={"role": role, "project_id": project, "via": "cli"},
                    )
                )
        except KeyRequestError as exc:
            raise fail(str(exc)) from None
        typer.echo(key)

    @admin.command("check")
    def check(
        repair: bool = typer.Option(
            False, help="Apply the safe fixes: delete orphan blobs, release expired leases"
        ),
        hashes: bool = typer.Option(True, help="Hash every referenced blob (reads them all)"),
        grace: float = typer.Option(
            3600.0, min=0.0, help="Seconds an unreferenced blob may be an upload in flight"
        ),
    ) -> None:
        """Check the database against the blob store; one line per problem, exit 1 on any.

        Exit 0 when everything holds (after --repair: when only repaired problems were found).
        """
        from app import integrity
        from app.db.session import session_scope
        from app.settings import get_settings
        from app.storage import BlobStore

        settings = get_settings()
        try:
            store = BlobStore(settings.blob_dir)
            with session_scope(settings.database_url) as session:
                report = integrity.check(session, store, verify_hashes=hashes, grace_s=grace)
                fixed = integrity.repair(session, store, report) if repair else []
        except Exception as exc:
            raise fail(f"database {_safe_url(settings.database_url)}: {_one_line(exc)}") from None
        left = [f for f in report.findings if f not in fixed]
        for f in fixed:
            typer.echo(f"repaired {f.line()}")
        for f in left:
            typer.echo(f.line())
        typer.echo(
            f"{report.blobs_checked} blobs, {report.rows_checked} rows checked: "
            f"{len(left)} problems" + (f", {len(fixed)} repaired" if repair else "")
        )
        if left:
            raise typer.Exit(1)


def _one_line(exc: BaseException) -> str:
    """The first line of an exception's text (driver errors span several lines)."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _safe_url(url: str) -> str:
    """The URL without its password, for error messages."""
    from sqlalchemy.engine import make_url

    try:
        return make_url(url).render_as_string(hide_password=True)
    except Exception:
        return "<unparseable URL>"
