"""Pydantic request and response models of the HTTP API."""

from __future__ import annotations

import datetime as dt
from typing import Annotated, Any, Generic, Literal, TypeVar

from pydantic import BaseModel as _PydanticBase
from pydantic import ConfigDict, Field, StringConstraints, field_validator

from app.enums import JobStatus, JobType, KeyRole, ReviewStatus, Split

# No control characters (NUL would be a database error) and no path separators.
Name = Annotated[
    str, StringConstraints(min_length=1, max_length=200, pattern=r"^[^\x00-\x1f/\\]+$")
]
Role = KeyRole
MAX_RANGE = 16
MAX_ID = 2_147_483_647  # PostgreSQL INTEGER; larger ids would be a database error, not a 404
IdField = Annotated[int, Field(ge=1, le=MAX_ID)]
T = TypeVar("T")
SafeText = Annotated[str, StringConstraints(max_length=1000, pattern=r"^[^\x00]*$")]


class BaseModel(_PydanticBase):
    """Base of every API model: NaN/Infinity are rejected (JSON has no such numbers)."""

    model_config = ConfigDict(allow_inf_nan=False)


class Health(BaseModel):
    status: Literal["ok"]


class Ready(BaseModel):
    status: Literal["ok"]
    checks: dict[str, str]


# ---------------------------------------------------------------------------- projects
class TrainingParams(BaseModel):
    """Training knobs of a job; a project's ``retrain_params`` holds defaults of the same
    fields for every retraining, policy-triggered or not (a job's own params win)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    epochs: int | None = Field(None, ge=1, le=10_000, description="training epochs")
    steps: int | None = Field(
        None, ge=1, le=10_000_000, description="training step budget (when epochs is unset)"
    )
    batch_size: int | None = Field(None, ge=1, le=256, description="training batch size")
    lr: float | None = Field(None, gt=0.0, le=1.0, description="Adam learning rate")
    seed: int | None = Field(None, ge=0, le=2**31 - 1)
    warm_start: bool | None = Field(
        None,
        description="train_student / retrain: start the student from the promoted student's "
        "weights instead of from scratch (default: from scratch)",
    )
    class_weighting: Literal["none", "inverse_sqrt"] | None = Field(
        None,
        description="training: per-class cross-entropy weights from the training labels' "
        "class shares ('inverse_sqrt' lifts rare classes; default 'none')",
    )
    target_precision: float | None = Field(
        None,
        gt=0.0,
        le=1.0,
        description="pseudo_label / retrain: theta = the lowest whose pseudo-labels on the "
        "validation split reach this precision, instead of the project's theta",
    )


class ProjectSettings(BaseModel):
    """Concordance and retraining settings of a project (all optional on update)."""

    model_config = ConfigDict(populate_by_name=True, extra="forbid", allow_inf_nan=False)

    teacher_ranges: list[Annotated[int, Field(ge=1, le=MAX_RANGE)]] | None = Field(
        None, min_length=1, max_length=8, description="Temporal range n of each teacher T_{-n:n}"
    )
    student_past: int | None = Field(
        None, ge=0, le=MAX_RANGE, description="Student window past frames"
    )
    student_future: int | None = Field(
        None, ge=0, le=0, description="Student is online: 0 future frames"
    )
    lambda_: float | None = Field(
        None, alias="lambda", ge=0.0, le=1.0, description="Agreement bonus λ"
    )
    theta: float | None = Field(None, ge=0.0, le=1.0, description="Confidence threshold θ")
    retrain_after_n_accepted: int | None = Field(None, ge=1, le=1_000_000)
    retrain_cron: (
        Annotated[str, StringConstraints(max_length=100, pattern=r"^[0-9*/,\- ]+$")] | None
    ) = Field(None, description="Five-field cron expression, e.g. '0 3 * * *'")
    retrain_params: TrainingParams | None = Field(
        None,
        description="Defaults for every retraining job (policy-triggered or created by hand; "
        "a job's own params win); null clears them",
    )
    review_settings: (
        dict[Annotated[str, StringConstraints(max_length=100)], float | int | SafeText | bool]
        | None
    ) = Field(None, max_length=100)

    @field_validator("retrain_cron")
    @classmethod
    def _five_fields(cls, v: str | None) -> str | None:
        if v is not None and len(v.split()) != 5:
            raise ValueError("cron expression needs 5 fields")
        return v


class ProjectCreate(ProjectSettings):
    name: Name
    class_map: Literal["semantic-kitti", "semantic-kitti-all", "custom"] = Field(
        "semantic-kitti",
        description="A built-in SemanticKITTI map, or 'custom' with class_map_yaml",
    )
    class_map_yaml: (
        Annotated[str, StringConstraints(max_length=1_000_000, pattern=r"^[^\x00]*$")] | None
    ) = Field(
        None, description="A class map YAML in the semantic-kitti.yaml format (class_map='custom')"
    )
    task_type: Literal["segmentation"] = "segmentation"


class ProjectOut(BaseModel):
    model_config = ConfigDict(populate_by_name=True)

    id: int
    name: str
    class_map_name: str
    task_type: str
    teacher_ranges: list[int]
    student_past: int
    student_future: int
    lambda_: float = Field(serialization_alias="lambda")
    theta: float
    retrain_after_n_accepted: int | None
    retrain_cron: str | None
    retrain_params: dict[str, Any]
    review_settings: dict[str, Any]
    num_classes: int
    created_at: dt.datetime
    updated_at: dt.datetime


# ---------------------------------------------------------------------------- sequences
class SequenceCreate(BaseModel):
    """An empty sequence to be filled frame by frame."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    name: Name


class SequenceOut(BaseModel):
    id: int
    project_id: int
    name: str
    frame_count: int
    content_hash: str | None
    source: str
    labeled_frames: int
    created_at: dt.datetime


class FrameOut(BaseModel):
    sequence_id: int
    index: int
    name: str
    point_count: int
    pose: list[list[float]] = Field(description="4x4 LiDAR pose (sensor -> world), row-major")
    time_s: float | None
    has_label: bool
    split: Split
    review_status: ReviewStatus
    scan_url: str
    label_url: str | None


class SplitRequest(BaseModel):
    """Set frame splits: explicit frames, and/or the first ``labeled_percent`` of each sequence.

    With ``labeled_percent`` the first ``ceil(p% * F)`` frames of every sequence become
    ``labeled`` (they must carry labels) and the rest ``unlabeled``; validation frames stay.
    """

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    labeled_percent: float | None = Field(None, gt=0.0, le=100.0)
    sequence_ids: list[Annotated[int, Field(ge=1, le=2_147_483_647)]] | None = Field(
        None,
        max_length=10_000,
        description="Limit to these sequences (default: all of the project)",
    )
    frames: list[FrameSplit] | None = Field(None, max_length=1_000_000)


class FrameSplit(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    sequence_id: int = Field(ge=1, le=2_147_483_647)
    index: int = Field(ge=0, le=2_147_483_647)
    split: Split


class SplitResult(BaseModel):
    counts: dict[str, int]


# ---------------------------------------------------------------------------- labels and models
class LabelSetOut(BaseModel):
    id: int
    project_id: int
    kind: str
    model_version_id: int | None
    job_id: int | None
    frame_count: int
    complete: bool = Field(
        description="Its job succeeded (or it has none): every frame it covers is in it"
    )
    created_at: dt.datetime


class ModelVersionOut(BaseModel):
    id: int
    project_id: int
    role: str
    window_past: int
    window_future: int
    config: dict[str, Any]
    metrics: dict[str, Any]
    promoted: bool
    has_checkpoint: bool
    job_id: int | None
    created_at: dt.datetime


# ---------------------------------------------------------------------------- keys
class KeyCreate(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    role: Role
    project_id: int | None = Field(None, ge=1, le=2_147_483_647)
    name: Annotated[str, StringConstraints(max_length=200, pattern=r"^[^\x00-\x1f]*$")] = ""


class KeyOut(BaseModel):
    id: int
    prefix: str
    role: str
    project_id: int | None
    name: str
    created_at: dt.datetime
    revoked_at: dt.datetime | None


class KeyCreated(KeyOut):
    key: str = Field(description="The secret key; shown only in this response")


class AuditOut(BaseModel):
    id: int
    actor_key_id: int | None
    action: str
    target_type: str
    target_id: str | None
    details: dict[str, Any]
    at: dt.datetime


# ---------------------------------------------------------------------------- jobs
class JobParams(TrainingParams):
    """Optional knobs; each job type reads the ones it understands."""

    sequence_id: IdField | None = Field(None, description="pseudo_label/export: one sequence only")
    model_version_id: IdField | None = Field(None, description="evaluate: this model version")
    min_confidence: float | None = Field(None, ge=0.0, le=1.0, description="export filter")


class JobCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    type: JobType
    params: JobParams = Field(default_factory=JobParams)
    idempotency_key: str | None = Field(None, min_length=1, max_length=200, pattern=r"^[!-~]+$")


class Progress(BaseModel):
    stage: str = "queued"
    done: int = 0
    total: int = 0
    eta_s: float | None = None


class JobOut(BaseModel):
    id: int
    project_id: int
    type: JobType
    params: dict[str, Any]
    status: JobStatus
    progress: Progress
    attempts: int
    error: str | None
    result: dict[str, Any]
    created_at: dt.datetime
    started_at: dt.datetime | None
    finished_at: dt.datetime | None
    heartbeat_at: dt.datetime | None


# ---------------------------------------------------------------------------- review
class ReviewLinks(BaseModel):
    scan: str
    pseudo_labels: str
    confidence: str
    votes: str


class ReviewItemOut(BaseModel):
    id: int
    project_id: int
    frame_id: int
    sequence_id: int
    frame_index: int
    frame_name: str
    label_set_id: int
    priority: float
    stats: dict[str, Any]
    status: str
    claimed_by: int | None
    lease_expires_at: dt.datetime | None
    decision: str | None
    decided_by: int | None
    decided_at: dt.datetime | None
    links: ReviewLinks


class ReviewPage(BaseModel):
    items: list[ReviewItemOut]
    next_cursor: str | None = None


class Page(BaseModel, Generic[T]):
    items: list[T]
    next_cursor: int | None = Field(None, description="Pass as ?cursor= for the next page")
