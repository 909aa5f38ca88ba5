"""API keys: generated once, stored as prefix + sha256 hash, with a role and a project scope.

A key looks like ``ck_<prefix>_<secret>``; the prefix (public, unique) finds the row and the
hash of the whole key is compared in constant time. ``annotator`` keys may upload, read and
review; ``admin`` keys may do everything. A key with a project id sees only that project;
a key without one is a global admin (annotator keys are always scoped).
"""

from __future__ import annotations

import datetime as dt
import hashlib
import hmac
import re
import secrets
from dataclasses import dataclass
from typing import Any

from sqlalchemy import Select, bindparam, select
from sqlalchemy.orm import Session

from app.db.session import first_precompiled
from app.db.tables import ApiKey, Project, utcnow

ROLE_RANK = {"annotator": 1, "admin": 2}
KEY_RE = re.compile(r"^ck_([0-9a-f]{12})_([A-Za-z0-9_-]{20,64})$")


class KeyRequestError(ValueError):
    """Bad arguments for a new key (unknown role, annotator without a project, no such project)."""


class UnknownProjectError(KeyRequestError):
    """The key's project does not exist."""


@dataclass(frozen=True)
class Principal:
    """The authenticated caller."""

    key_id: int
    role: str
    project_id: int | None

    @property
    def is_admin(self) -> bool:
        return self.role == "admin"

    @property
    def is_global(self) -> bool:
        return self.project_id is None

    def can_see(self, project_id: int) -> bool:
        return self.project_id is None or self.project_id == project_id

    def has_role(self, role: str) -> bool:
        return ROLE_RANK[self.role] >= ROLE_RANK[role]


def hash_key(key: str) -> str:
    """sha256 hex of the full key text."""
    return hashlib.sha256(key.encode("utf-8")).hexdigest()


def create_key(
    session: Session, role: str, project_id: int | None = None, name: str = ""
) -> tuple[ApiKey, str]:
    """Insert a new key row; returns the row and the plaintext key (shown once, never stored)."""
    if role not in ROLE_RANK:
        raise KeyRequestError(f"role must be one of {sorted(ROLE_RANK)}, got {role!r}")
    if role != "admin" and project_id is None:
        raise KeyRequestError("annotator keys must be scoped to a project (--project ID)")
    if project_id is not None and session.get(Project, project_id) is None:
        raise UnknownProjectError(f"project {project_id} does not exist")
    prefix = secrets.token_hex(6)
    key = f"ck_{prefix}_{secrets.token_urlsafe(32)}"
    row = ApiKey(prefix=prefix, key_hash=hash_key(key), role=role, project_id=project_id, name=name)
    session.add(row)
    session.flush()
    return row, key


def _key_query(prefix: str = "") -> Select[int, str, int | None, str, dt.datetime | None]:
    """The key's columns by prefix (bound as ``prefix``)."""
    cols = (ApiKey.id, ApiKey.role, ApiKey.project_id, ApiKey.key_hash, ApiKey.revoked_at)
    return select(*cols).where(ApiKey.prefix == bindparam("prefix", prefix))


def authenticate(session: Session, key: str) -> Principal | None:
    """The principal for ``key``, or ``None`` when it is malformed, unknown or revoked."""
    m = KEY_RE.match(key)
    if m is None:
        return None
    row: Any
    if session.get_bind().dialect.name == "postgresql":  # every request runs this
        row = first_precompiled(session, "auth.key", _key_query, {"prefix": m.group(1)})
    else:
        row = session.execute(_key_query(m.group(1))).mappings().first()
    if row is None or row["revoked_at"] is not None:
        return None
    if not hmac.compare_digest(row["key_hash"], hash_key(key)):
        return None
    return Principal(key_id=row["id"], role=row["role"], project_id=row["project_id"])


def revoke_key(session: Session, key_id: int) -> ApiKey | None:
    """Mark a key revoked (idempotent); ``None`` when there is no such key."""
    row = session.get(ApiKey, key_id)
    if row is not None and row.revoked_at is None:
        row.revoked_at = utcnow()
    return row
