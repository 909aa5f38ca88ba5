"""KITTI ``label_2``-style object files in the camera frame, converted through ``calib.txt``.

One line per box, KITTI's 15 fields plus the score (16; readers accept 15)::

    type truncated occluded alpha bbox_left bbox_top bbox_right bbox_bottom
    h w l x y z rotation_y score

In the camera frame of ``Tr`` (LiDAR -> camera; x right, y down, z forward, m):

- ``x y z``: the **bottom** centre of the box, ``Tr @ (centre - h/2 * up)``;
- ``rotation_y``: heading about the camera's y axis, KITTI's convention (a box heading along
  camera +x has 0, along +z has -pi/2): the LiDAR heading ``(cos yaw, sin yaw, 0)`` rotated
  by ``Tr`` is ``(cos ry, ., -sin ry)``. Boxes are upright in both frames: for a ``Tr`` that
  tilts the ground plane the heading is the projection of the rotated one;
- ``alpha`` = ``rotation_y - atan2(x, z)`` wrapped to [-pi, pi), as KITTI's devkit;
- ``bbox``: the image box of the projected corners when a projection ``P`` (3x4, e.g.
  ``P2``) is given and the whole box is in front of the camera (clipped to ``image_size``),
  else ``-1 -1 -1 -1``. KITTI's evaluator measures difficulty by this box's height, so it
  ignores boxes without one.

Every box is written, also those behind the camera (KITTI itself only labels the field of
view; its tools then ignore them, having no image box). Reading converts back to
:class:`~models.formats.boxes.Box3D` in the LiDAR frame; errors name the file and line.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import numpy.typing as npt

from models.atomic import atomic_write_text
from models.errors import DataError, UnreadableFileError
from models.formats.boxes import Box3D, wrap_angle

F64 = npt.NDArray[np.float64]
KITTI_FIELDS = 15
KITTI_IMAGE_SIZE = (1242, 375)  # width, height of KITTI's colour camera, px


def _rigid(tr: npt.ArrayLike) -> F64:
    m = np.asarray(tr, dtype=np.float64)
    if m.shape == (3, 4):
        m = np.vstack([m, [0.0, 0.0, 0.0, 1.0]])
    if m.shape != (4, 4) or not np.isfinite(m).all():
        raise DataError("Tr", f"expected a finite 3x4 or 4x4 matrix, got shape {m.shape}")
    return m


def _corners(box: Box3D) -> F64:
    """``(8, 3)`` corners in the LiDAR frame."""
    length, w, h = box.size
    u = np.array([1, 1, -1, -1, 1, 1, -1, -1]) * length / 2
    v = np.array([1, -1, -1, 1, 1, -1, -1, 1]) * w / 2
    z = np.array([-1, -1, -1, -1, 1, 1, 1, 1]) * h / 2
    c, s = math.cos(box.yaw), math.sin(box.yaw)
    local = np.stack([u * c - v * s, u * s + v * c, z], axis=1)
    return np.asarray(local + np.asarray(box.center, dtype=np.float64), dtype=np.float64)


def _image_box(
    box: Box3D, tr: F64, proj: F64 | None, image_size: tuple[int, int]
) -> tuple[float, float, float, float]:
    if proj is None:
        return (-1.0, -1.0, -1.0, -1.0)
    cam = _corners(box) @ tr[:3, :3].T + tr[:3, 3]
    if (cam[:, 2] <= 0.1).any():  # not wholly in front of the camera
        return (-1.0, -1.0, -1.0, -1.0)
    pix = np.c_[cam, np.ones(8)] @ proj[:3, :4].T
    uv = pix[:, :2] / pix[:, 2:3]
    wd, ht = image_size
    x0, y0 = np.clip(uv.min(axis=0), 0, [wd - 1, ht - 1])
    x1, y1 = np.clip(uv.max(axis=0), 0, [wd - 1, ht - 1])
    if x1 <= x0 or y1 <= y0:  # outside the image
        return (-1.0, -1.0, -1.0, -1.0)
    return (float(x0), float(y0), float(x1), float(y1))


def to_kitti_line(
    box: Box3D,
    tr: npt.ArrayLike,
    proj: npt.ArrayLike | None = None,
    image_size: tuple[int, int] = KITTI_IMAGE_SIZE,
) -> str:
    """One ``label_2`` line (16 fields, no newline) of a LiDAR-frame box."""
    m = _rigid(tr)
    length, w, h = box.size
    bottom = np.asarray(box.center) - np.array([0.0, 0.0, h / 2])
    x, y, z = m[:3, :3] @ bottom + m[:3, 3]
    heading = m[:3, :3] @ np.array([math.cos(box.yaw), math.sin(box.yaw), 0.0])
    ry = wrap_angle(math.atan2(-heading[2], heading[0]))
    alpha = wrap_angle(ry - math.atan2(x, z))
    p = None if proj is None else np.asarray(proj, dtype=np.float64)
    bbox = _image_box(box, m, p, image_size)
    if not box.type or any(c.isspace() for c in box.type):
        raise ValueError(f"box type must be one word, got {box.type!r}")
    vals = [
        box.type, f"{box.truncated:.2f}", str(int(box.occluded)), f"{alpha:.6f}",
        *(f"{v:.2f}" for v in bbox),
        f"{h:.6f}", f"{w:.6f}", f"{length:.6f}", f"{x:.6f}", f"{y:.6f}", f"{z:.6f}",
        f"{ry:.6f}", f"{box.score:.6f}",
    ]  # fmt: skip
    return " ".join(vals)


def write_kitti_labels(
    path: str | Path,
    boxes: list[Box3D],
    tr: npt.ArrayLike,
    proj: npt.ArrayLike | None = None,
    image_size: tuple[int, int] = KITTI_IMAGE_SIZE,
) -> None:
    """Write ``label_2/NNNNNN.txt`` atomically (an empty file for no boxes)."""
    lines = [to_kitti_line(b, tr, proj, image_size) for b in boxes]
    atomic_write_text(path, "".join(f"{ln}\n" for ln in lines))


def parse_kitti_line(
    line: str, tr: npt.ArrayLike, path: str | Path = "<label_2>", lineno: int = 1
) -> Box3D:
    """A ``label_2`` line (15 or 16 fields; score 1 when absent) as a LiDAR-frame box."""
    parts = line.split()
    if len(parts) not in (KITTI_FIELDS, KITTI_FIELDS + 1):
        raise DataError(
            path,
            f"line {lineno}: expected {KITTI_FIELDS} or {KITTI_FIELDS + 1} fields, "
            f"got {len(parts)}",
        )
    try:
        nums = [float(v) for v in parts[1:]]
        occluded = int(float(parts[2]))
    except ValueError as exc:
        raise DataError(path, f"line {lineno}: not a number ({exc})") from exc
    if not all(math.isfinite(v) for v in nums):
        raise DataError(path, f"line {lineno}: NaN or infinite value")
    h, w, length = nums[7:10]
    if min(h, w, length) < 0:
        raise DataError(path, f"line {lineno}: negative box size")
    m = _rigid(tr)
    inv = np.linalg.inv(m)
    bottom = inv[:3, :3] @ np.asarray(nums[10:13]) + inv[:3, 3]
    ry = nums[13]
    heading = inv[:3, :3] @ np.array([math.cos(ry), 0.0, -math.sin(ry)])
    return Box3D(
        type=parts[0],
        center=(float(bottom[0]), float(bottom[1]), float(bottom[2] + h / 2)),
        size=(length, w, h),
        yaw=wrap_angle(math.atan2(heading[1], heading[0])),
        score=nums[14] if len(nums) > 14 else 1.0,
        truncated=nums[0],
        occluded=occluded,
        bbox=(nums[3], nums[4], nums[5], nums[6]),
    )


def read_kitti_labels(path: str | Path, tr: npt.ArrayLike) -> list[Box3D]:
    """Read a ``label_2`` file into LiDAR-frame boxes (blank lines skipped)."""
    p = Path(path)
    try:
        text = p.read_text("utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise UnreadableFileError(p, f"cannot read labels: {exc}") from exc
    lines = enumerate(text.splitlines(), start=1)
    return [parse_kitti_line(ln, tr, p, i) for i, ln in lines if ln.strip()]
