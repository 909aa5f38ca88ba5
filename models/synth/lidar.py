"""A rotating multi-beam LiDAR ray caster with first-hit occlusion.

Rays leave the sensor origin (sensor frame: x forward, y left, z up) at ``beams``
elevations spaced evenly from ``fov_up_deg`` to ``fov_down_deg`` and ``columns`` azimuths.
Column ``c`` looks at azimuth ``pi - 2 pi (c + 0.5) / columns``, i.e. the scan starts behind
the car and turns clockwise (seen from above), like a Velodyne. Ray ``beam * columns + c``.

A mount with pitch or roll (``sensor_pitch_deg``, ``sensor_roll_deg``) tilts every ray:
rays are cast in the gravity-aligned frame at the sensor (``dirs``) and points are written
in the sensor's own frame (``sensor_dirs``); the culling widens its beam and column spans
by the most a tilted ray strays from its nominal beam and column.

Culling keeps a scan fast: each shape is tested only against the rays of its azimuth and
elevation span (from its bounding circle, or the four footprint corners of a box), so the
work grows with the number of rays that can hit something, not rays x shapes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from models.synth.config import SynthConfig
from models.synth.primitives import BOX, Primitives, intersect

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]


@dataclass(frozen=True)
class RayHits:
    """Per ray (R = beams * columns) first hit.

    ``t``: (R,) float64 range in m (inf: no object hit); ``shape``: (R,) int64 index of the
    hit shape (-1: none); ``cos``: (R,) float64 |cos| of the incidence angle.
    """

    t: F64
    shape: I64
    cos: F64


def mount_rotation(pitch_deg: float, roll_deg: float) -> F64:
    """(3, 3) float64 rotation sensor frame -> gravity-aligned frame of a LiDAR mounted with
    ``pitch_deg`` (nose down > 0: about +y) and ``roll_deg`` (about +x)."""
    p, r = np.deg2rad(pitch_deg), np.deg2rad(roll_deg)
    ry = np.array([[np.cos(p), 0.0, np.sin(p)], [0.0, 1.0, 0.0], [-np.sin(p), 0.0, np.cos(p)]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(r), -np.sin(r)], [0.0, np.sin(r), np.cos(r)]])
    out: F64 = ry @ rx
    return out


class Lidar:
    """Ray directions of one sensor configuration and the object ray cast."""

    def __init__(self, cfg: SynthConfig) -> None:
        self.beams, self.columns = cfg.beams, cfg.columns
        up, down = np.deg2rad(cfg.fov_up_deg), np.deg2rad(cfg.fov_down_deg)
        self.up = up
        self.step = (up - down) / max(cfg.beams - 1, 1)
        elev = up - self.step * np.arange(cfg.beams)
        azim = np.pi - 2 * np.pi * (np.arange(cfg.columns) + 0.5) / cfg.columns
        ce, se = np.cos(elev)[:, None], np.sin(elev)[:, None]
        # Ray directions in the sensor's own frame; ``dirs`` are the same rays in the
        # gravity-aligned frame at the sensor (equal when the mount has no pitch or roll).
        self.sensor_dirs: F64 = np.stack(
            [
                (ce * np.cos(azim)[None]).reshape(-1),
                (ce * np.sin(azim)[None]).reshape(-1),
                np.broadcast_to(se, (cfg.beams, cfg.columns)).reshape(-1),
            ],
            axis=1,
        )
        self.tilt = mount_rotation(cfg.sensor_pitch_deg, cfg.sensor_roll_deg)
        self.tilted = bool(cfg.sensor_pitch_deg or cfg.sensor_roll_deg)
        self.dirs: F64 = self.sensor_dirs @ self.tilt.T if self.tilted else self.sensor_dirs
        # Culling reasons in nominal beams and columns; a tilted ray lies a few of them off.
        self.beam_margin = self.column_margin = 0
        if self.tilted:
            d_el = np.arcsin(np.clip(self.dirs[:, 2], -1, 1)) - np.repeat(elev, cfg.columns)
            d_az = np.angle(
                np.exp(
                    1j * (np.arctan2(self.dirs[:, 1], self.dirs[:, 0]) - np.tile(azim, cfg.beams))
                )
            )
            self.beam_margin = int(np.ceil(np.abs(d_el).max() / max(self.step, 1e-9))) + 1
            self.column_margin = int(np.ceil(np.abs(d_az).max() * cfg.columns / (2 * np.pi))) + 1
        self.max_range = cfg.max_range

    @property
    def num_rays(self) -> int:
        return self.beams * self.columns

    def _column(self, azimuth: F64) -> F64:
        """Fractional column index of an azimuth (rad), not wrapped."""
        return (np.pi - azimuth) / (2 * np.pi) * self.columns - 0.5

    def _spans(self, prims: Primitives) -> tuple[I64, I64, I64, I64]:
        """First column, column count, first beam, beam count of rays that may hit each shape."""
        cx, cy = prims.center[:, 0], prims.center[:, 1]
        dist = np.hypot(cx, cy)
        rad = prims.footprint_radius()
        az = np.arctan2(cy, cx)
        half = np.arcsin(np.clip(rad / np.maximum(dist, 1e-9), 0.0, 1.0))
        lo, hi = az - half, az + half
        is_box = prims.kind == BOX
        if is_box.any():
            # Tighter azimuth span from the four corners of a box footprint.
            b = np.flatnonzero(is_box)
            c, s = np.cos(prims.yaw[b]), np.sin(prims.yaw[b])
            hl, hw = prims.half[b, 0:1], prims.half[b, 1:2]
            sx = np.array([[1.0, 1.0, -1.0, -1.0]])
            sy = np.array([[1.0, -1.0, 1.0, -1.0]])
            px = cx[b, None] + c[:, None] * hl * sx - s[:, None] * hw * sy
            py = cy[b, None] + s[:, None] * hl * sx + c[:, None] * hw * sy
            rel = np.angle(np.exp(1j * (np.arctan2(py, px) - az[b, None])))
            lo[b], hi[b] = az[b] + rel.min(axis=1), az[b] + rel.max(axis=1)
        full = dist <= rad
        c0 = np.ceil(self._column(hi)).astype(np.int64) - 1
        c1 = np.floor(self._column(lo)).astype(np.int64) + 1
        ncol = np.where(full, self.columns, np.clip(c1 - c0 + 1, 0, self.columns))
        c0 = np.where(full, 0, c0)
        if self.column_margin:
            m = self.column_margin
            c0 = np.where(full, 0, c0 - m)
            ncol = np.where(full, self.columns, np.minimum(ncol + 2 * m, self.columns))
        dmin, dmax = np.maximum(dist - rad, 0.05), dist + rad
        z0 = prims.center[:, 2] - prims.half[:, 2]
        z1 = prims.center[:, 2] + prims.half[:, 2]
        e_hi = np.arctan2(z1, np.where(z1 > 0, dmin, dmax))
        e_lo = np.arctan2(z0, np.where(z0 < 0, dmin, dmax))
        b0 = np.clip(np.floor((self.up - e_hi) / self.step), 0, self.beams - 1).astype(np.int64)
        b1 = np.clip(np.ceil((self.up - e_lo) / self.step), -1, self.beams - 1).astype(np.int64)
        if self.beam_margin:
            b0 = np.maximum(b0 - self.beam_margin, 0)
            b1 = np.minimum(b1 + self.beam_margin, self.beams - 1)
        nbeam = np.maximum(b1 - b0 + 1, 0)
        ncol = np.where(dmin > self.max_range, 0, ncol)
        return c0, ncol, b0, nbeam

    def hit_pairs(self, prims: Primitives) -> tuple[I64, I64, F64, F64]:
        """Every (ray, shape) hit of the culled candidates: ``ray``, ``shape`` (H,) int64,
        ``t`` (H,) float64 range, ``cos`` (H,) float64 |cos| incidence; unordered."""
        none = np.zeros(0, dtype=np.int64)
        if len(prims) == 0:
            return none, none, np.zeros(0), np.zeros(0)
        c0, ncol, b0, nbeam = self._spans(prims)
        count = ncol * nbeam
        total = int(count.sum())
        if total == 0:
            return none, none, np.zeros(0), np.zeros(0)
        shape = np.repeat(np.arange(len(prims), dtype=np.int64), count)
        local = np.arange(total, dtype=np.int64) - np.repeat(np.cumsum(count) - count, count)
        nb = nbeam[shape]
        col = (c0[shape] + local // nb) % self.columns
        ray = (b0[shape] + local % nb) * self.columns + col
        t, cos = intersect(prims, shape, self.dirs[ray])
        hit = np.isfinite(t)
        return ray[hit], shape[hit], t[hit], cos[hit]

    def cast(self, prims: Primitives) -> RayHits:
        """First hit of every ray against ``prims`` given in the sensor frame."""
        n_rays = self.num_rays
        best_t = np.full(n_rays, np.inf)
        best_shape = np.full(n_rays, -1, dtype=np.int64)
        best_cos = np.zeros(n_rays)
        ray, shape, t, cos = self.hit_pairs(prims)
        # First hit per ray: sort by (ray, t) and keep the first of every ray.
        order = np.lexsort((t, ray))
        ray, shape, t, cos = ray[order], shape[order], t[order], cos[order]
        first = np.ones(len(ray), dtype=bool)
        first[1:] = ray[1:] != ray[:-1]
        r = ray[first]
        best_t[r], best_shape[r], best_cos[r] = t[first], shape[first], cos[first]
        return RayHits(best_t, best_shape, best_cos)
