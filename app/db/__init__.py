"""Persistence: SQLAlchemy tables, the per-process engine/session factory, migrations."""
