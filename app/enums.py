"""The service's closed vocabularies, defined once: database CHECK constraints, request and
response models, the domain layer and the worker all use these (``StrEnum``: a member
compares equal to its string, so rows read back as plain strings still match)."""

from __future__ import annotations

from enum import StrEnum


class Split(StrEnum):
    """Which part of the data a frame belongs to: ``D^l``, ``D^u`` or the frozen validation."""

    LABELED = "labeled"
    UNLABELED = "unlabeled"
    VALIDATION = "validation"


class ReviewStatus(StrEnum):
    """A frame's review state (``none``: never pseudo-labeled)."""

    NONE = "none"
    PENDING = "pending"
    ACCEPTED = "accepted"
    REJECTED = "rejected"
    CORRECTED = "corrected"


class JobType(StrEnum):
    TRAIN_TEACHERS = "train_teachers"
    PSEUDO_LABEL = "pseudo_label"
    TRAIN_STUDENT = "train_student"
    EVALUATE = "evaluate"
    EXPORT = "export"
    RETRAIN = "retrain"


class JobStatus(StrEnum):
    QUEUED = "queued"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    CANCELLED = "cancelled"


ACTIVE_JOB = (JobStatus.QUEUED, JobStatus.RUNNING)
FINISHED_JOB = (JobStatus.SUCCEEDED, JobStatus.FAILED)


class ModelRole(StrEnum):
    TEACHER = "teacher"
    STUDENT = "student"


class LabelSetKind(StrEnum):
    HUMAN = "human"
    PSEUDO = "pseudo"


class ReviewItemStatus(StrEnum):
    """``open`` and ``claimed`` items are live (at most one per frame); ``superseded``: a
    newer pseudo-label of the frame replaced it before anyone decided."""

    OPEN = "open"
    CLAIMED = "claimed"
    DECIDED = "decided"
    SUPERSEDED = "superseded"


LIVE_REVIEW_ITEM = (ReviewItemStatus.OPEN, ReviewItemStatus.CLAIMED)


class Decision(StrEnum):
    """A reviewer's verdict on a pseudo-labeled frame."""

    ACCEPT = "accept"
    REJECT = "reject"
    CORRECT = "correct"


class KeyRole(StrEnum):
    ANNOTATOR = "annotator"
    ADMIN = "admin"


class TaskType(StrEnum):
    SEGMENTATION = "segmentation"
    DETECTION = "detection"


def values(enum: type[StrEnum]) -> tuple[str, ...]:
    """The members' strings, in definition order (for CHECK constraints)."""
    return tuple(m.value for m in enum)
