"""Per-frame 3D boxes in KITTI-style text: ``sequences/SS/boxes/NNNNNN.txt``.

One line per box, 17 whitespace-separated fields, the 15 of a KITTI object label plus
``score`` and ``track_id``, and for pseudo-labels 3 more (20 fields)::

    type truncated occluded alpha bbox_left bbox_top bbox_right bbox_bottom
    h w l x y z rotation_y score track_id [teachers center_spread yaw_spread]

(shown on two lines here; one line in the file). Readers accept both lengths.

Unlike KITTI (camera frame, location = bottom centre), **location and rotation are in the
LiDAR frame of that same frame (scan)** — x forward, y left, z up, metres:

- ``x y z``: the box's geometric centre (not its bottom);
- ``h w l``: height along z, width across and length along the heading, m;
- ``rotation_y``: yaw of the heading about the LiDAR +z axis, rad, counter-clockwise from +x,
  in [-pi, pi] (the name is kept from KITTI for tool compatibility);
- ``alpha``: observation angle ``rotation_y - atan2(y, x)`` wrapped to [-pi, pi];
- ``type``: ``Car``, ``Truck``, ``Cyclist``, ``Pedestrian`` (any word without spaces is read);
- ``truncated`` float in [0, 1] (0 for synthetic data); ``occluded`` int, KITTI codes
  0 visible, 1 partly, 2 largely occluded, 3 unknown (the synthetic world writes 0 when
  >= 80 % of the rays that would reach the object alone do reach it, 1 for >= 40 %, else 2);
- ``bbox``: 2D image box in pixels, ``-1 -1 -1 -1`` when there is no camera;
- ``score``: 1 for ground truth, a confidence for predictions;
- ``track_id``: int, the object's instance id in the ``.label`` files (high 16 bits), -1 if none;
- ``teachers``: int, the number of teachers whose boxes support the pseudo-label (they are in
  its cluster and vote its class, the strongest included); ``center_spread``: the largest
  distance of their box centres from the written one, m; ``yaw_spread``: the largest
  difference of their yaws from the written one modulo pi (a reversed heading has the same
  footprint), rad in [0, pi/2].

A file with no lines means a frame without boxes. Reading checks field count and numbers
and raises :class:`~models.errors.DataError` naming the file and line.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt

from models.atomic import atomic_write_text
from models.errors import DataError, UnreadableFileError

F64 = npt.NDArray[np.float64]
FIELDS = 17
FIELDS_WITH_SUPPORT = 20


def wrap_angle(a: float) -> float:
    """Angle in rad wrapped to [-pi, pi)."""
    return (a + math.pi) % (2 * math.pi) - math.pi


@dataclass(frozen=True)
class BoxSupport:
    """How the teachers behind a pseudo-label agree (module docstring): ``teachers`` count,
    ``center_spread`` m, ``yaw_spread`` rad."""

    teachers: int
    center_spread: float
    yaw_spread: float


@dataclass(frozen=True)
class Box3D:
    """One 3D box in the LiDAR frame of its scan (see the module docstring for units)."""

    type: str
    center: tuple[float, float, float]
    size: tuple[float, float, float]  # length, w, h
    yaw: float
    track_id: int = -1
    score: float = 1.0
    truncated: float = 0.0
    occluded: int = 3
    bbox: tuple[float, float, float, float] = field(default=(-1.0, -1.0, -1.0, -1.0))
    support: BoxSupport | None = None

    @property
    def alpha(self) -> float:
        """Observation angle: yaw relative to the ray from the sensor to the centre, rad."""
        return wrap_angle(self.yaw - math.atan2(self.center[1], self.center[0]))

    def to_line(self) -> str:
        """The box as one 17-field line (no newline)."""
        length, w, h = self.size
        x, y, z = self.center
        vals = [
            self.type,
            f"{self.truncated:.2f}",
            str(int(self.occluded)),
            f"{self.alpha:.6f}",
            *(f"{v:.2f}" for v in self.bbox),
            f"{h:.6f}", f"{w:.6f}", f"{length:.6f}",
            f"{x:.6f}", f"{y:.6f}", f"{z:.6f}",
            f"{self.yaw:.6f}",
            f"{self.score:.6f}",
            str(int(self.track_id)),
        ]  # fmt: skip
        if self.support is not None:
            sp = self.support
            vals += [str(int(sp.teachers)), f"{sp.center_spread:.6f}", f"{sp.yaw_spread:.6f}"]
        if not self.type or any(c.isspace() for c in self.type):
            raise ValueError(f"box type must be one word, got {self.type!r}")
        return " ".join(vals)


def parse_line(line: str, path: str | Path = "<boxes>", lineno: int = 1) -> Box3D:
    """Parse one 17- or 20-field line; raises :class:`DataError` naming ``path`` and ``lineno``."""
    parts = line.split()
    if len(parts) not in (FIELDS, FIELDS_WITH_SUPPORT):
        raise DataError(
            path,
            f"line {lineno}: expected {FIELDS} or {FIELDS_WITH_SUPPORT} fields, got {len(parts)}",
        )
    try:
        nums = [float(v) for v in parts[1:16]]
        occluded, track = int(parts[2]), int(parts[16])
        extra = parts[17:]
        support = BoxSupport(int(extra[0]), float(extra[1]), float(extra[2])) if extra else None
    except ValueError as exc:
        raise DataError(path, f"line {lineno}: not a number ({exc})") from exc
    spreads = () if support is None else (support.center_spread, support.yaw_spread)
    if not all(math.isfinite(v) for v in (*nums, *spreads)):
        raise DataError(path, f"line {lineno}: NaN or infinite value")
    h, w, length = nums[7:10]
    if min(h, w, length) < 0:
        raise DataError(path, f"line {lineno}: negative box size")
    if support is not None and (support.teachers < 0 or min(spreads) < 0):
        raise DataError(path, f"line {lineno}: negative teacher count or spread")
    return Box3D(
        type=parts[0],
        center=(nums[10], nums[11], nums[12]),
        size=(length, w, h),
        yaw=nums[13],
        track_id=track,
        score=nums[14],
        truncated=nums[0],
        occluded=occluded,
        bbox=(nums[3], nums[4], nums[5], nums[6]),
        support=support,
    )


def read_boxes(path: str | Path) -> list[Box3D]:
    """Read ``boxes/NNNNNN.txt``; blank lines are skipped."""
    p = Path(path)
    try:
        text = p.read_text("utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise UnreadableFileError(p, f"cannot read boxes: {exc}") from exc
    return [parse_line(ln, p, i) for i, ln in enumerate(text.splitlines(), start=1) if ln.strip()]


def write_boxes(path: str | Path, boxes: list[Box3D]) -> None:
    """Write boxes atomically, one line each (an empty file for no boxes)."""
    lines = [b.to_line() for b in boxes]
    atomic_write_text(path, "".join(f"{ln}\n" for ln in lines))


@dataclass(frozen=True)
class BoxArrays:
    """N boxes as arrays: ``center`` (N, 3) float64 m, ``size`` (N, 3) float64 length, w, h m,
    ``yaw`` (N,) float64 rad, ``track_id`` (N,) int64, ``score`` (N,) float64, ``type`` list,
    ``occluded`` (N,) int64 KITTI codes, ``truncated`` (N,) float64, ``bbox`` (N, 4) float64
    image box in pixels (-1 when there is no camera)."""

    type: list[str]
    center: F64
    size: F64
    yaw: F64
    track_id: npt.NDArray[np.int64]
    score: F64
    occluded: npt.NDArray[np.int64]
    truncated: F64
    bbox: F64


def boxes_to_arrays(boxes: list[Box3D]) -> BoxArrays:
    """Stack boxes into :class:`BoxArrays` (empty arrays for no boxes)."""
    return BoxArrays(
        type=[b.type for b in boxes],
        center=np.array([b.center for b in boxes], dtype=np.float64).reshape(-1, 3),
        size=np.array([b.size for b in boxes], dtype=np.float64).reshape(-1, 3),
        yaw=np.array([b.yaw for b in boxes], dtype=np.float64),
        track_id=np.array([b.track_id for b in boxes], dtype=np.int64),
        score=np.array([b.score for b in boxes], dtype=np.float64),
        occluded=np.array([b.occluded for b in boxes], dtype=np.int64),
        truncated=np.array([b.truncated for b in boxes], dtype=np.float64),
        bbox=np.array([b.bbox for b in boxes], dtype=np.float64).reshape(-1, 4),
    )


def points_in_box(xyz: npt.ArrayLike, box: Box3D, margin: float = 0.0) -> npt.NDArray[np.bool_]:
    """(N,) bool: points ``xyz`` (N, 3) (same frame as the box) inside ``box`` shrunk by
    ``margin`` m on every face (a negative margin grows it)."""
    p = np.asarray(xyz, dtype=np.float64).reshape(-1, 3) - np.asarray(box.center)
    c, s = math.cos(box.yaw), math.sin(box.yaw)
    u, v = c * p[:, 0] + s * p[:, 1], -s * p[:, 0] + c * p[:, 1]
    length, w, h = box.size
    inside: npt.NDArray[np.bool_] = (
        (np.abs(u) <= length / 2 - margin)
        & (np.abs(v) <= w / 2 - margin)
        & (np.abs(p[:, 2]) <= h / 2 - margin)
    )
    return inside
