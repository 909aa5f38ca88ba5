"""Database tables (SQLAlchemy 2 declarative).

Portable types only, so one Alembic migration runs on SQLite and PostgreSQL: JSON via
``sqlalchemy.JSON``, enums as strings with a CHECK constraint (``native_enum=False``),
timestamps timezone-aware UTC (:class:`UTCDateTime` re-attaches UTC on SQLite, which
stores naive values). Point arrays never live here: only blob ids (sha256 hex) from
:mod:`app.storage` and small metadata.
"""

from __future__ import annotations

import datetime as dt
from typing import Any

from sqlalchemy import (
    JSON,
    Boolean,
    DateTime,
    Enum,
    Float,
    ForeignKey,
    Index,
    Integer,
    MetaData,
    String,
    Text,
    TypeDecorator,
    UniqueConstraint,
    text,
)
from sqlalchemy.engine import Dialect
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship

from app.enums import (
    Decision,
    JobStatus,
    KeyRole,
    LabelSetKind,
    ModelRole,
    ReviewItemStatus,
    ReviewStatus,
    Split,
    TaskType,
    values,
)
from app.settings import DEFAULT_LAMBDA, DEFAULT_THETA

BLOB_ID_LEN = 64  # sha256 hex

SPLITS = values(Split)
REVIEW_STATUSES = values(ReviewStatus)
LABEL_SET_KINDS = values(LabelSetKind)
JOB_STATUSES = values(JobStatus)
MODEL_ROLES = values(ModelRole)
REVIEW_ITEM_STATUSES = values(ReviewItemStatus)
LIVE_ITEM_SQL = "status IN ('open', 'claimed')"
REVIEW_DECISIONS = values(Decision)
ROLES = values(KeyRole)
TASK_TYPES = values(TaskType)


def utcnow() -> dt.datetime:
    """Timezone-aware current UTC time."""
    return dt.datetime.now(dt.UTC)


class UTCDateTime(TypeDecorator[dt.datetime]):
    """``DateTime(timezone=True)`` that always returns aware UTC datetimes (SQLite drops tz)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: dt.datetime | None, dialect: Dialect) -> dt.datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError("naive datetime; use timezone-aware UTC")
        return value.astimezone(dt.UTC)

    def process_result_value(
        self, value: dt.datetime | None, dialect: Dialect
    ) -> dt.datetime | None:
        if value is None:
            return None
        return value.replace(tzinfo=dt.UTC) if value.tzinfo is None else value.astimezone(dt.UTC)


def _enum(values: tuple[str, ...], name: str) -> Enum:
    return Enum(*values, name=name, native_enum=False, create_constraint=True, length=16)


NAMING = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING)
    type_annotation_map = {dt.datetime: UTCDateTime(), dict[str, Any]: JSON, list[Any]: JSON}  # noqa: RUF012


class Project(Base):
    """A labeling project: class map, task, concordance and retraining settings."""

    __tablename__ = "projects"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(200), unique=True)
    class_map_name: Mapped[str] = mapped_column(String(200))
    class_map_yaml: Mapped[str] = mapped_column(Text)
    task_type: Mapped[str] = mapped_column(
        _enum(TASK_TYPES, "task_type"), default=TaskType.SEGMENTATION.value
    )
    teacher_ranges: Mapped[list[Any]] = mapped_column(JSON, default=lambda: [1, 2, 3])
    student_past: Mapped[int] = mapped_column(Integer, default=2)
    student_future: Mapped[int] = mapped_column(Integer, default=0)
    lambda_: Mapped[float] = mapped_column("lambda", Float, default=DEFAULT_LAMBDA)
    theta: Mapped[float] = mapped_column(Float, default=DEFAULT_THETA)
    retrain_after_n_accepted: Mapped[int | None] = mapped_column(Integer, nullable=True)
    retrain_cron: Mapped[str | None] = mapped_column(String(100), nullable=True)
    # Defaults merged into every retraining job's params (app.schemas.TrainingParams).
    retrain_params: Mapped[dict[str, Any]] = mapped_column(
        JSON, default=dict, server_default=text("'{}'")
    )
    review_settings: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    updated_at: Mapped[dt.datetime] = mapped_column(default=utcnow, onupdate=utcnow)


class SequenceRow(Base):
    """An uploaded sequence. ``content_hash`` is the sha256 of the canonical content."""

    __tablename__ = "sequences"
    __table_args__ = (
        UniqueConstraint("project_id", "content_hash"),
        UniqueConstraint("project_id", "idempotency_key"),
    )
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    project_id: Mapped[int] = mapped_column(
        ForeignKey("projects.id", ondelete="CASCADE"), index=True
    )
    name: Mapped[str] = mapped_column(String(200))
    frame_count: Mapped[int] = mapped_column(Integer, default=0)
    content_hash: Mapped[str | None] = mapped_column(String(BLOB_ID_LEN), nullable=True)
    idempotency_key: Mapped[str | None] = mapped_column(String(200), nullable=True)
    calib_blob: Mapped[str | None] = mapped_column(String(BLOB_ID_LEN), nullable=True)
    poses_blob: Mapped[str | None] = mapped_column(String(BLOB_ID_LEN), nullable=True)
    times_blob: Mapped[str | None] = mapped_column(String(BLOB_ID_LEN), nullable=True)
    source: Mapped[str] = mapped_column(String(16), default="archive")  # archive | frames
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)

    frames: Mapped[list[FrameRow]] = relationship(
        back_populates="sequence", order_by="FrameRow.index", cascade="all, delete-orphan"
    )


class FrameRow(Base):
    """One scan of a sequence. ``pose`` is the 4x4 LiDAR-frame pose (sensor -> world)."""

    __tablename__ = "frames"
    __table_args__ = (UniqueConstraint("sequence_id", "index"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    sequence_id: Mapped[int] = mapped_column(
        ForeignKey("sequences.id", ondelete="CASCADE"), index=True
    )
    index: Mapped[int] = mapped_column(Integer)
    name: Mapped[str] = mapped_column(String(64))  # file stem, e.g. "000000"
    point_count: Mapped[int] = mapped_column(Integer)
    scan_blob: Mapped[str] = mapped_column(String(BLOB_ID_LEN))
    pose: Mapped[list[Any]] = mapped_column(JSON)
    time_s: Mapped[float | None] = mapped_column(Float, nullable=True)
    label_blob: Mapped[str | None] = mapped_column(String(BLOB_ID_LEN), nullable=True)
    split: Mapped[str] = mapped_column(_enum(SPLITS, "split"), default=Split.UNLABELED.value)
    review_status: Mapped[str] = mapped_column(
        _enum(REVIEW_STATUSES, "review_status"), default=ReviewStatus.NONE.value
    )
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)

    sequence: Mapped[SequenceRow] = relationship(back_populates="frames")


class ModelVersion(Base):
    """A trained teacher or student with its metrics and checkpoint blob."""

    __tablename__ = "model_versions"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    project_id: Mapped[int] = mapped_column(
        ForeignKey("projects.id", ondelete="CASCADE"), index=True
    )
    role: Mapped[str] = mapped_column(_enum(MODEL_ROLES, "model_role"))
    window_past: Mapped[int] = mapped_column(Integer)
    window_future: Mapped[int] = mapped_column(Integer)
    config: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    metrics: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    checkpoint_blob: Mapped[str | None] = mapped_column(String(BLOB_ID_LEN), nullable=True)
    promoted: Mapped[bool] = mapped_column(Boolean, default=False)
    job_id: Mapped[int | None] = mapped_column(
        ForeignKey("jobs.id", ondelete="SET NULL"), nullable=True
    )
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class Job(Base):
    """Background work; the row is the source of truth, the broker only carries its id."""

    __tablename__ = "jobs"
    __table_args__ = (
        UniqueConstraint("project_id", "idempotency_key"),
        Index("ix_jobs_status_heartbeat", "status", "heartbeat_at"),
    )
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    project_id: Mapped[int] = mapped_column(
        ForeignKey("projects.id", ondelete="CASCADE"), index=True
    )
    type: Mapped[str] = mapped_column(String(32))
    params: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    status: Mapped[str] = mapped_column(
        _enum(JOB_STATUSES, "job_status"), default=JobStatus.QUEUED.value
    )
    # {stage, done, total, eta_s}
    progress: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    result: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    # A fanned-out job's plan (app.loop.chunks.fan_out): what its chunks and finaliser read.
    plan: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    idempotency_key: Mapped[str | None] = mapped_column(String(200), nullable=True)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    started_at: Mapped[dt.datetime | None] = mapped_column(nullable=True)
    finished_at: Mapped[dt.datetime | None] = mapped_column(nullable=True)
    heartbeat_at: Mapped[dt.datetime | None] = mapped_column(nullable=True)


class JobChunk(Base):
    """One chunk of a fanned-out job: a slice of its frames, claimed and heartbeaten like a
    job (``attempts`` is the owner's token), so the reconciler re-sends a chunk lost with
    its worker. ``result`` holds what the finaliser needs (per-frame review statistics)."""

    __tablename__ = "job_chunks"
    __table_args__ = (
        UniqueConstraint("job_id", "index"),
        Index("ix_job_chunks_status_heartbeat", "status", "heartbeat_at"),
    )
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    job_id: Mapped[int] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"), index=True)
    index: Mapped[int] = mapped_column(Integer)
    frame_ids: Mapped[list[Any]] = mapped_column(JSON)
    # its frames' part of the job's plan (app.loop.chunks.fan_out)
    plan: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    status: Mapped[str] = mapped_column(
        _enum(JOB_STATUSES, "job_chunk_status"), default=JobStatus.QUEUED.value
    )
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    worker: Mapped[str | None] = mapped_column(String(200), nullable=True)
    done: Mapped[int] = mapped_column(Integer, default=0)
    total: Mapped[int] = mapped_column(Integer)
    result: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    started_at: Mapped[dt.datetime | None] = mapped_column(nullable=True)
    finished_at: Mapped[dt.datetime | None] = mapped_column(nullable=True)
    heartbeat_at: Mapped[dt.datetime | None] = mapped_column(nullable=True)


class LabelSet(Base):
    """A set of per-frame labels: human (imported/accepted) or pseudo (from a model version)."""

    __tablename__ = "label_sets"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    project_id: Mapped[int] = mapped_column(
        ForeignKey("projects.id", ondelete="CASCADE"), index=True
    )
    kind: Mapped[str] = mapped_column(_enum(LABEL_SET_KINDS, "label_set_kind"))
    model_version_id: Mapped[int | None] = mapped_column(
        ForeignKey("model_versions.id", ondelete="SET NULL"), nullable=True, index=True
    )
    job_id: Mapped[int | None] = mapped_column(
        ForeignKey("jobs.id", ondelete="SET NULL"), nullable=True
    )
    params: Mapped[dict[str, Any]] = mapped_column(
        JSON, default=dict
    )  # e.g. lambda, theta, method, teachers (ids), n_teachers
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class LabelSetFrame(Base):
    """One frame's labels in a label set: blobs for labels/confidence/votes plus summary stats."""

    __tablename__ = "label_set_frames"
    __table_args__ = (UniqueConstraint("label_set_id", "frame_id"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    label_set_id: Mapped[int] = mapped_column(
        ForeignKey("label_sets.id", ondelete="CASCADE"), index=True
    )
    frame_id: Mapped[int] = mapped_column(ForeignKey("frames.id", ondelete="CASCADE"), index=True)
    label_blob: Mapped[str] = mapped_column(String(BLOB_ID_LEN))
    confidence_blob: Mapped[str | None] = mapped_column(String(BLOB_ID_LEN), nullable=True)
    # .npy (N,) uint8: teachers whose argmax is the chosen label (T is in LabelSet.params).
    votes_blob: Mapped[str | None] = mapped_column(String(BLOB_ID_LEN), nullable=True)
    mean_confidence: Mapped[float | None] = mapped_column(Float, nullable=True)
    coverage: Mapped[float | None] = mapped_column(Float, nullable=True)
    # models.concordance.teacher_disagreement
    disagreement: Mapped[float | None] = mapped_column(Float, nullable=True)
    class_histogram: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class ApiKey(Base):
    """An API key: only its prefix (for lookup) and sha256 hash are stored."""

    __tablename__ = "api_keys"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    prefix: Mapped[str] = mapped_column(String(32), unique=True)
    key_hash: Mapped[str] = mapped_column(String(BLOB_ID_LEN))
    role: Mapped[str] = mapped_column(_enum(ROLES, "key_role"))
    project_id: Mapped[int | None] = mapped_column(
        ForeignKey("projects.id", ondelete="CASCADE"), nullable=True, index=True
    )
    name: Mapped[str] = mapped_column(String(200), default="")
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    revoked_at: Mapped[dt.datetime | None] = mapped_column(nullable=True)


class ReviewItem(Base):
    """A pseudo-labeled frame waiting for (or given) a human decision."""

    __tablename__ = "review_items"
    __table_args__ = (
        UniqueConstraint("label_set_frame_id"),
        Index("ix_review_items_queue", "project_id", "status", "priority"),
        # at most one live (open or claimed) item per frame, on both databases
        Index(
            "uq_review_items_live_frame",
            "frame_id",
            unique=True,
            postgresql_where=text(LIVE_ITEM_SQL),
            sqlite_where=text(LIVE_ITEM_SQL),
        ),
    )
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    project_id: Mapped[int] = mapped_column(ForeignKey("projects.id", ondelete="CASCADE"))
    frame_id: Mapped[int] = mapped_column(ForeignKey("frames.id", ondelete="CASCADE"), index=True)
    label_set_frame_id: Mapped[int] = mapped_column(
        ForeignKey("label_set_frames.id", ondelete="CASCADE")
    )
    priority: Mapped[float] = mapped_column(Float)
    stats: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    status: Mapped[str] = mapped_column(
        _enum(REVIEW_ITEM_STATUSES, "review_item_status"), default=ReviewItemStatus.OPEN.value
    )
    claimed_by: Mapped[int | None] = mapped_column(
        ForeignKey("api_keys.id", ondelete="SET NULL"), nullable=True
    )
    lease_expires_at: Mapped[dt.datetime | None] = mapped_column(nullable=True)
    decision: Mapped[str | None] = mapped_column(
        _enum(REVIEW_DECISIONS, "review_decision"), nullable=True
    )
    decided_by: Mapped[int | None] = mapped_column(
        ForeignKey("api_keys.id", ondelete="SET NULL"), nullable=True
    )
    decided_at: Mapped[dt.datetime | None] = mapped_column(nullable=True)
    corrected_label_blob: Mapped[str | None] = mapped_column(String(BLOB_ID_LEN), nullable=True)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class AuditLog(Base):
    """Who did what to which object, and when."""

    __tablename__ = "audit_log"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    actor_key_id: Mapped[int | None] = mapped_column(
        ForeignKey("api_keys.id", ondelete="SET NULL"), nullable=True
    )
    action: Mapped[str] = mapped_column(String(64))
    target_type: Mapped[str] = mapped_column(String(64))
    target_id: Mapped[str | None] = mapped_column(String(64), nullable=True)
    details: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    at: Mapped[dt.datetime] = mapped_column(default=utcnow, index=True)
