"""Alembic environment: runs migrations on the engine of :mod:`app.db.session`."""

from __future__ import annotations

from alembic import context

from app.db.session import get_engine
from app.db.tables import Base

config = context.config
_url = config.attributes.get("database_url") or config.get_main_option("sqlalchemy.url")
if not _url:
    raise RuntimeError("no database URL given to the migration environment")
url: str = str(_url)


def run_migrations_offline() -> None:
    context.configure(
        url=url, target_metadata=Base.metadata, literal_binds=True, render_as_batch=True
    )
    with context.begin_transaction():
        context.run_migrations()


def run_migrations_online() -> None:
    with get_engine(url).connect() as connection:
        # render_as_batch: SQLite needs table rebuilds for ALTERs in later migrations.
        context.configure(
            connection=connection, target_metadata=Base.metadata, render_as_batch=True
        )
        with context.begin_transaction():
            context.run_migrations()
        connection.commit()


if context.is_offline_mode():
    run_migrations_offline()
else:
    run_migrations_online()
