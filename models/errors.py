"""One exception type per validation problem, each naming the file and the reason.

All derive from :class:`DataError` so callers (CLI, API) can catch one type and report
``str(err)`` verbatim: the message always starts with the offending path.
"""

from __future__ import annotations

from pathlib import Path


class DataError(ValueError):
    """Base class: a problem with user-supplied data, tied to one file."""

    code = "invalid-data"

    def __init__(self, path: str | Path, reason: str) -> None:
        self.path = str(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")


class ScanSizeError(DataError):
    code = "scan-size"


class LabelCountError(DataError):
    code = "label-count"


class NonFiniteError(DataError):
    code = "non-finite"


class PoseCountError(DataError):
    code = "pose-count"


class NonRigidPoseError(DataError):
    code = "non-rigid-pose"


class UnknownLabelError(DataError):
    code = "unknown-label"


class CalibrationError(DataError):
    code = "calibration"


class UnreadableFileError(DataError):
    code = "unreadable"


class LayoutError(DataError):
    code = "layout"


class TimesCountError(DataError):
    code = "times-count"
