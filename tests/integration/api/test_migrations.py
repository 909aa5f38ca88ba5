"""The one migration history builds exactly the ORM schema on SQLite and PostgreSQL."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import inspect, text
from sqlalchemy.exc import IntegrityError

from app.db.migrate import alembic_config, current, upgrade
from app.db.session import dispose_all, get_engine
from app.db.tables import Base
from tests.support.servers import postgres_database, sqlite_url


@pytest.fixture(params=["sqlite", "postgres"])
def db_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    if request.param == "sqlite":
        yield sqlite_url(tmp_path)
    else:
        with postgres_database("concord_mig") as url:
            yield url
            dispose_all()  # close our pooled connections before the database is dropped
    dispose_all()


def test_upgrade_matches_models_and_is_idempotent(db_url: str) -> None:
    assert current(db_url) is None
    upgrade(db_url)
    upgrade(db_url)  # a second run is a no-op
    assert current(db_url) is not None
    with get_engine(db_url).connect() as conn:
        diff = compare_metadata(MigrationContext.configure(conn), Base.metadata)
        tables = set(inspect(conn).get_table_names())
    assert diff == []
    assert {t.name for t in Base.metadata.sorted_tables} <= tables


def test_downgrade_to_base_and_back(db_url: str) -> None:
    upgrade(db_url)
    command.downgrade(alembic_config(db_url), "base")
    with get_engine(db_url).connect() as conn:
        assert "projects" not in inspect(conn).get_table_names()
    upgrade(db_url)
    assert current(db_url) is not None


def test_check_constraints_hold(db_url: str) -> None:
    upgrade(db_url)
    engine = get_engine(db_url)
    with engine.begin() as conn:
        conn.execute(
            text(
                "INSERT INTO projects (name, class_map_name, class_map_yaml, task_type, "
                "teacher_ranges, student_past, student_future, lambda, theta, review_settings, "
                "created_at, updated_at) VALUES ('p', 'm', 'y', 'segmentation', '[1]', 1, 0, "
                "0.1, 0.5, '{}', CURRENT_TIMESTAMP, CURRENT_TIMESTAMP)"
            )
        )
    with pytest.raises(IntegrityError, match=r"(?i)check|constraint"), engine.begin() as conn:
        conn.execute(
            text(
                "INSERT INTO api_keys (prefix, key_hash, role, name, created_at) "
                "VALUES ('x', 'h', 'superuser', '', CURRENT_TIMESTAMP)"
            )
        )
