"""Geometry primitives of the synthetic world and their ray intersections.

Three shapes cover a street scene and intersect rays in closed form:

- ``BOX``: oriented box (yaw about +z) — buildings, fences, vehicles, signs;
- ``CYLINDER``: vertical cylinder with a top cap — poles, trunks, pedestrians, riders;
- ``ELLIPSOID``: ellipsoid with a vertical axis (horizontal radii equal) — crowns, bushes.

A :class:`Primitives` table stores N shapes as parallel arrays: ``center`` (N, 3) float64
m, ``half`` (N, 3) float64 m (box: half length/width/height; cylinder: radius, radius,
half height; ellipsoid: radius, radius, vertical radius), ``yaw`` (N,) float64 rad,
``label`` (N,) uint32 raw SemanticKITTI id, ``instance`` (N,) uint32 (0 for stuff),
``reflect`` (N,) float64 in [0, 1].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]
U32 = npt.NDArray[np.uint32]
I64 = npt.NDArray[np.int64]

BOX, CYLINDER, ELLIPSOID = 0, 1, 2
_EPS = 1e-12


@dataclass(frozen=True)
class Primitives:
    """A table of N shapes (see the module docstring for fields and units)."""

    kind: npt.NDArray[np.int8]
    center: F64
    half: F64
    yaw: F64
    label: U32
    instance: U32
    reflect: F64

    def __len__(self) -> int:
        return len(self.kind)

    @staticmethod
    def empty() -> Primitives:
        return Primitives(
            kind=np.zeros(0, np.int8),
            center=np.zeros((0, 3)),
            half=np.zeros((0, 3)),
            yaw=np.zeros(0),
            label=np.zeros(0, np.uint32),
            instance=np.zeros(0, np.uint32),
            reflect=np.zeros(0),
        )

    @staticmethod
    def concat(parts: list[Primitives]) -> Primitives:
        """Stack tables in order."""
        if not parts:
            return Primitives.empty()
        return Primitives(
            kind=np.concatenate([p.kind for p in parts]),
            center=np.concatenate([p.center for p in parts]),
            half=np.concatenate([p.half for p in parts]),
            yaw=np.concatenate([p.yaw for p in parts]),
            label=np.concatenate([p.label for p in parts]),
            instance=np.concatenate([p.instance for p in parts]),
            reflect=np.concatenate([p.reflect for p in parts]),
        )

    def take(self, idx: I64 | npt.NDArray[np.bool_]) -> Primitives:
        """Subset by index or mask."""
        return Primitives(
            self.kind[idx], self.center[idx], self.half[idx], self.yaw[idx],
            self.label[idx], self.instance[idx], self.reflect[idx],
        )  # fmt: skip

    def moved(self, offset_xy: F64, yaw: F64, dz: float = 0.0) -> Primitives:
        """Apply per-shape rigid motions: rotate by ``yaw`` (N,) rad about the z axis, then
        add ``offset_xy`` (N, 2) m and ``dz`` m. Places object-local parts in the world and
        moves world shapes into a sensor frame.
        """
        c, s = np.cos(yaw), np.sin(yaw)
        x, y = self.center[:, 0], self.center[:, 1]
        center = np.stack(
            [
                c * x - s * y + offset_xy[:, 0],
                s * x + c * y + offset_xy[:, 1],
                self.center[:, 2] + dz,
            ],
            axis=1,
        )
        return Primitives(
            self.kind, center, self.half, self.yaw + yaw, self.label, self.instance, self.reflect
        )

    def footprint_radius(self) -> F64:
        """(N,) float64 horizontal bounding radius around ``center``."""
        r = np.hypot(self.half[:, 0], self.half[:, 1])
        return np.where(self.kind == BOX, r, self.half[:, 0])


def intersect(prims: Primitives, shape: I64, dirs: F64) -> tuple[F64, F64]:
    """Ray/shape hits for rays from the origin.

    ``shape``: (Q,) int64 index into ``prims``; ``dirs``: (Q, 3) float64 unit directions in
    the same frame as ``prims``. Returns ``t`` (Q,) float64 range to the first hit (inf on a
    miss or when the origin is inside) and ``cos`` (Q,) float64 |cos| of the incidence angle.
    """
    t = np.full(len(shape), np.inf)
    cos = np.zeros(len(shape))
    kinds = prims.kind[shape]
    for kind, fn in ((BOX, _boxes), (CYLINDER, _cylinders), (ELLIPSOID, _ellipsoids)):
        sel = np.flatnonzero(kinds == kind)
        if len(sel):
            t[sel], cos[sel] = fn(prims, shape[sel], dirs[sel])
    return t, cos


def _boxes(prims: Primitives, s: I64, d: F64) -> tuple[F64, F64]:
    # Slab test in each box's frame. Per-box terms (rotation, the origin -R^T c in box
    # coordinates) are computed once per box, then gathered per ray.
    cyb, syb = np.cos(prims.yaw), np.sin(prims.yaw)
    c = prims.center
    oxb, oyb = -(cyb * c[:, 0] + syb * c[:, 1]), syb * c[:, 0] - cyb * c[:, 1]
    cy, sy = cyb[s], syb[s]
    local = (cy * d[:, 0] + sy * d[:, 1], cy * d[:, 1] - sy * d[:, 0], d[:, 2])
    origin = (oxb[s], oyb[s], -c[s, 2])
    tmin = np.full(len(s), -np.inf)
    tmax = np.full(len(s), np.inf)
    cos = np.zeros(len(s))
    for axis in range(3):
        da = local[axis]
        inv = 1.0 / np.where(np.abs(da) < _EPS, _EPS, da)
        mid, span = -origin[axis] * inv, prims.half[s, axis] * np.abs(inv)
        near = mid - span
        # The entry face is the axis with the latest near crossing; its |cos| is |d_axis|.
        later = near > tmin
        cos = np.where(later, np.abs(da), cos)
        tmin = np.maximum(tmin, near)
        tmax = np.minimum(tmax, mid + span)
    hit = (tmin <= tmax) & (tmin > 0)
    return np.where(hit, tmin, np.inf), cos


def _cylinders(prims: Primitives, s: I64, d: F64) -> tuple[F64, F64]:
    c, h = prims.center[s], prims.half[s]  # vertical cylinders ignore yaw
    r, z0, z1 = h[:, 0], c[:, 2] - h[:, 2], c[:, 2] + h[:, 2]
    a = np.maximum(d[:, 0] ** 2 + d[:, 1] ** 2, _EPS)
    b = -(d[:, 0] * c[:, 0] + d[:, 1] * c[:, 1])
    cc = c[:, 0] ** 2 + c[:, 1] ** 2 - r**2
    disc = b * b - a * cc
    ts = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
    zs = ts * d[:, 2]
    side = (disc >= 0) & (ts > 0) & (zs >= z0) & (zs <= z1) & (cc > 0)
    # Top cap: seen by rays descending onto a shape below the sensor.
    dz = np.where(np.abs(d[:, 2]) < _EPS, _EPS, d[:, 2])
    tc = z1 / dz
    cap = (tc > 0) & ((tc * d[:, 0] - c[:, 0]) ** 2 + (tc * d[:, 1] - c[:, 1]) ** 2 <= r**2)
    t = np.where(side, ts, np.inf)
    t = np.where(cap & (tc < t), tc, t)
    hx, hy = ts * d[:, 0] - c[:, 0], ts * d[:, 1] - c[:, 1]
    side_cos = np.abs(hx * d[:, 0] + hy * d[:, 1]) / np.maximum(r, _EPS)
    cos = np.where(t == tc, np.abs(d[:, 2]), side_cos)
    return t, np.clip(cos, 0.0, 1.0)


def _ellipsoids(prims: Primitives, s: I64, d: F64) -> tuple[F64, F64]:
    c, h = prims.center[s], prims.half[s]  # equal horizontal radii: yaw does not matter
    o = -c / h
    ds = d / h
    a = (ds * ds).sum(axis=1)
    b = (o * ds).sum(axis=1)
    cc = (o * o).sum(axis=1) - 1.0
    disc = b * b - a * cc
    t = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
    hit = (disc >= 0) & (t > 0) & (cc > 0)
    n = (t[:, None] * d - c) / (h * h)
    cos = np.abs((n * d).sum(axis=1)) / np.maximum(np.linalg.norm(n, axis=1), _EPS)
    return np.where(hit, t, np.inf), cos
