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
    """A ``.bin`` size that is not a multiple of 16 bytes, or points not shaped (N, 4)."""

    code = "scan-size"


class LabelCountError(DataError):
    """Label count != point count (or a ``.label`` size not a multiple of 4)."""

    code = "label-count"


class FrameCountError(LabelCountError):
    """A prediction folder holds fewer frames than its sequence's ``labels`` (evaluation)."""


class NonFiniteError(DataError):
    """NaN or infinite point coordinates/intensity (or times, poses)."""

    code = "non-finite"


class PoseCountError(DataError):
    """Number of poses != number of scans."""

    code = "pose-count"


class NonRigidPoseError(DataError):
    """A pose or ``Tr`` that is not a rigid transform."""

    code = "non-rigid-pose"


class UnknownLabelError(DataError):
    """Label ids that the class map does not know."""

    code = "unknown-label"


class CalibrationError(DataError):
    """``calib.txt`` without a ``Tr:`` line, or with a malformed line."""

    code = "calibration"


class UnreadableFileError(DataError):
    """A file that cannot be read or parsed (PCD, PLY, text files, missing file)."""

    code = "unreadable"


class LayoutError(DataError):
    """Not a sequence / dataset layout (no ``velodyne/``, no scans, orphan labels)."""

    code = "layout"


class TimesCountError(DataError):
    """Number of times in ``times.txt`` != number of scans."""

    code = "times-count"


class EmptyScanError(ScanSizeError):
    """A scan with no points: nothing to train on, label or review (the service refuses it)."""

    code = "empty-scan"
