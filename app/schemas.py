"""Pydantic request and response models of the HTTP API."""

from __future__ import annotations

import datetime as dt
from typing import Annotated, Any, Generic, Literal, TypeVar

from pydantic import BaseModel as _PydanticBase
from pydantic import ConfigDict, Field, StringConstraints, field_validator, model_validator

from app.enums import JobStatus, JobType, KeyRole, ReviewStatus, Split
from app.loop.cron import parse_cron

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


def integral_floats(value: Any) -> Any:
    """``value`` with every integral float (``3.0``) made an int, in nested lists and dicts:
    JSON Schema counts ``3.0`` as an integer, pydantic's strict mode does not."""
    if isinstance(value, float) and value.is_integer():
        return int(value)
    if isinstance(value, dict):
        return {k: integral_floats(v) for k, v in value.items()}
    if isinstance(value, list):
        return [integral_floats(v) for v in value]
    return value


class RequestModel(BaseModel):
    """Base of request bodies: strict types (below), integral floats read as integers."""

    @model_validator(mode="before")
    @classmethod
    def _json_integers(cls, data: Any) -> Any:
        return integral_floats(data)


# Request bodies are strict: JSON ``false`` is not the integer 0 nor ``"1"`` the number 1,
# exactly as the OpenAPI types say (a lax model would accept what the schema forbids).
REQUEST = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)


def _cron_field(numbers: str) -> str:
    """Regex of one cron field whose numbers match ``numbers`` (``*``, n, a-b, /s, lists)."""
    num = f"({numbers})"
    item = rf"(\*|{num}(-{num})?)(/[1-9][0-9]{{0,2}})?"
    return rf"{item}(,{item})*"


# Five fields (minute hour day-of-month month day-of-week), each within its range, so a
# client can check an expression before it sends it; the server also checks a <= b in ranges.
CRON_PATTERN = (
    r"^ *"
    + r" +".join(
        _cron_field(numbers)
        for numbers in (
            r"[0-9]|[1-5][0-9]",  # minute
            r"[0-9]|1[0-9]|2[0-3]",  # hour
            r"[1-9]|[12][0-9]|3[01]",  # day of month
            r"[1-9]|1[0-2]",  # month
            r"[0-7]",  # day of week (0 and 7: Sunday)
        )
    )
    + r" *$"
)


def _settings_not_null(schema: dict[str, Any]) -> None:
    """Only :data:`CLEARABLE_SETTINGS` take ``null``; the others may only be left out."""
    drop_null(
        schema,
        {
            f.alias or name
            for name, f in ProjectSettings.model_fields.items()
            if name not in CLEARABLE_SETTINGS
        },
    )


def _project_create_schema(schema: dict[str, Any]) -> None:
    _settings_not_null(schema)
    # class_map_yaml with 'custom' only, and then required
    schema["if"] = {"properties": {"class_map": {"const": "custom"}}, "required": ["class_map"]}
    schema["then"] = {
        "required": ["class_map_yaml"],
        "properties": {"class_map_yaml": {"type": "string", "minLength": 1}},
    }
    schema["else"] = {
        "properties": {"class_map_yaml": {"anyOf": [{"type": "null"}, {"const": ""}]}}
    }


# Settings that ``null`` clears; the others may be left out but not set to null.
CLEARABLE_SETTINGS = frozenset({"retrain_after_n_accepted", "retrain_cron", "retrain_params"})


def drop_null(schema: dict[str, Any], names: set[str]) -> None:
    """Make the properties ``names`` of a JSON schema non-nullable (optional all the same)."""
    for name in names:
        prop = schema.get("properties", {}).get(name)
        if prop is None or "anyOf" not in prop:
            continue
        rest = [s for s in prop["anyOf"] if s != {"type": "null"}]
        del prop["anyOf"]
        if len(rest) == 1:
            prop.update(rest[0])
        else:
            prop["anyOf"] = rest
        if "default" in prop and prop["default"] is None:
            del prop["default"]


class Health(BaseModel):
    status: Literal["ok"]


class Ready(BaseModel):
    status: Literal["ok"]
    checks: dict[str, str]


# ---------------------------------------------------------------------------- projects
class TrainingParams(RequestModel):
    """Training knobs of a job; a project's ``retrain_params`` holds defaults of the same
    fields for every retraining, policy-triggered or not (a job's own params win)."""

    model_config = REQUEST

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


class ProjectSettings(RequestModel):
    """Concordance and retraining settings of a project (all optional on update)."""

    model_config = ConfigDict(
        populate_by_name=True,
        extra="forbid",
        allow_inf_nan=False,
        strict=True,
        json_schema_extra=lambda schema, cls: _settings_not_null(schema),
    )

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
    retrain_cron: Annotated[str, StringConstraints(max_length=100, pattern=CRON_PATTERN)] | None = (
        Field(
            None,
            description="Five-field cron expression (UTC; minute hour day-of-month month "
            "day-of-week: *, n, a-b, /step and lists), e.g. '0 3 * * *'",
        )
    )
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
    def _parses(cls, v: str | None) -> str | None:
        if v is not None:
            parse_cron(v)  # ValueError naming the field at fault (e.g. a range 5-3)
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

    model_config = ConfigDict(json_schema_extra=lambda schema, cls: _project_create_schema(schema))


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
class SequenceCreate(RequestModel):
    """An empty sequence to be filled frame by frame."""

    model_config = REQUEST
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


class SplitRequest(RequestModel):
    """Set frame splits: explicit frames, and/or the first ``labeled_percent`` of each sequence.

    With ``labeled_percent`` the first ``ceil(p% * F)`` frames of every sequence become
    ``labeled`` (they must carry labels) and the rest ``unlabeled``; validation frames stay.
    """

    model_config = ConfigDict(
        extra="forbid",
        allow_inf_nan=False,
        strict=True,
        json_schema_extra={
            "anyOf": [
                {
                    "required": ["labeled_percent"],
                    "properties": {"labeled_percent": {"type": "number"}},
                },
                {
                    "required": ["frames"],
                    "properties": {"frames": {"type": "array", "minItems": 1}},
                },
            ]
        },
    )
    labeled_percent: float | None = Field(None, gt=0.0, le=100.0)
    sequence_ids: list[Annotated[int, Field(ge=1, le=2_147_483_647)]] | None = Field(
        None,
        max_length=10_000,
        description="Limit to these sequences (default: all of the project)",
    )
    frames: list[FrameSplit] | None = Field(None, max_length=1_000_000)


class FrameSplit(RequestModel):
    model_config = REQUEST
    sequence_id: int = Field(ge=1, le=2_147_483_647)
    index: int = Field(ge=0, le=2_147_483_647)
    split: Split = Field(strict=False)  # an enum: its JSON string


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
class KeyCreate(RequestModel):
    model_config = ConfigDict(
        extra="forbid",
        allow_inf_nan=False,
        strict=True,
        json_schema_extra={
            # A global admin must name the project of an annotator key (a project admin's
            # own project is the default, so the server is laxer than this)
            "if": {"properties": {"role": {"const": "annotator"}}, "required": ["role"]},
            "then": {"required": ["project_id"], "properties": {"project_id": {"type": "integer"}}},
        },
    )
    role: Role = Field(strict=False)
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
    chunk_frames: int | None = Field(
        None,
        ge=1,
        le=1_000_000,
        description="pseudo_label/evaluate/export: frames per chunk of this job "
        "(default CONCORD_CHUNK_FRAMES)",
    )


class JobCreate(BaseModel):
    model_config = REQUEST
    type: JobType = Field(strict=False)
    params: JobParams = Field(default_factory=JobParams)
    idempotency_key: str | None = Field(None, min_length=1, max_length=200, pattern=r"^[!-~]+$")


class Progress(BaseModel):
    stage: str = "queued"
    done: int = 0
    total: int = 0
    eta_s: float | None = None
    chunks: int | None = Field(None, description="fanned-out job: its chunks (null otherwise)")
    chunks_done: int | None = Field(None, description="fanned-out job: chunks finished")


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
