"""Concord's service edge: settings, database, blob storage, FastAPI routes and the CLI."""
