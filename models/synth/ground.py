"""The ground: a 2D raster of region codes (road, marking, parking, sidewalk, terrain), each
region a flat surface at its own height, so kerbs are small vertical steps.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from models.synth.classes import G_TERRAIN
from models.synth.street import StreetFrame

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]


@dataclass
class GroundMap:
    """``region``: (NX, NY) uint8 region codes of cells ``cell`` m wide starting at street
    coordinates (``x0``, ``y0``) = (s, n) (see :mod:`models.synth.street`; ``street`` maps
    them to the world); ``heights``: (K,) float64 surface height (m above road) per code.
    Outside the raster the ground is terrain.
    """

    region: npt.NDArray[np.uint8]
    x0: float
    y0: float
    cell: float
    heights: F64
    street: StreetFrame = field(default_factory=StreetFrame)

    def index(self, x: F64, y: F64) -> tuple[I64, I64]:
        """Raster indices of world points (unclipped)."""
        return (
            np.floor((x - self.x0) / self.cell).astype(np.int64),
            np.floor((y - self.y0) / self.cell).astype(np.int64),
        )

    def paint(self, x_lo: float, x_hi: float, y_lo: float, y_hi: float, code: int) -> None:
        """Set the code of every cell whose centre lies in the street-coordinate rectangle."""
        nx, ny = self.region.shape
        i0 = max(int(np.ceil((x_lo - self.x0) / self.cell - 0.5)), 0)
        i1 = min(int(np.floor((x_hi - self.x0) / self.cell - 0.5)) + 1, nx)
        j0 = max(int(np.ceil((y_lo - self.y0) / self.cell - 0.5)), 0)
        j1 = min(int(np.floor((y_hi - self.y0) / self.cell - 0.5)) + 1, ny)
        if i0 < i1 and j0 < j1:
            self.region[i0:i1, j0:j1] = code

    def lookup_world(self, x: F64, y: F64) -> npt.NDArray[np.uint8]:
        """(N,) uint8 region codes at world points ``x``, ``y`` (N,) float64."""
        return self.lookup(*self.street.to_street(x, y))

    def lookup(self, x: F64, y: F64) -> npt.NDArray[np.uint8]:
        """(N,) uint8 region codes at street points ``x`` = s, ``y`` = n (N,) float64."""
        i, j = self.index(x, y)
        nx, ny = self.region.shape
        inside = (i >= 0) & (i < nx) & (j >= 0) & (j < ny)
        flat = np.clip(i, 0, nx - 1) * ny + np.clip(j, 0, ny - 1)
        out: npt.NDArray[np.uint8] = np.where(
            inside, np.take(self.region.reshape(-1), flat), np.uint8(G_TERRAIN)
        )
        return out

    def cast(self, dirs: F64, origin: F64, yaw: float) -> tuple[F64, npt.NDArray[np.uint8]]:
        """First ground hit of rays from a sensor at world ``origin`` (3,) with heading ``yaw``.

        ``dirs``: (R, 3) float64 unit directions in the sensor frame. Returns ``t`` (R,)
        float64 range (inf when the ray never meets the ground) and ``code`` (R,) uint8.
        A ray meets the highest surface level whose crossing point lies on a region at
        least that high; when that region is higher than the level the ray struck a kerb's
        vertical face, reported at the crossing point.
        """
        n = len(dirs)
        t = np.full(n, np.inf)
        code = np.zeros(n, dtype=np.uint8)
        down = np.flatnonzero(dirs[:, 2] < -1e-9)
        d = dirs[down]
        c, s = np.cos(yaw), np.sin(yaw)
        wx, wy = c * d[:, 0] - s * d[:, 1], s * d[:, 0] + c * d[:, 1]
        t_above = np.zeros(len(down))  # range at which the ray was last seen above ground
        for level in np.unique(self.heights)[::-1]:
            # Only rays still above ground are followed down to the next level.
            tl = (level - origin[2]) / d[:, 2]
            got = self.lookup_world(origin[0] + tl * wx, origin[1] + tl * wy)
            ok = self.heights[got] >= level - 1e-9
            face = ok & (self.heights[got] > level + 1e-9)
            if face.any():
                tl[face], got[face] = self._face(
                    origin, d[face], wx[face], wy[face], t_above[face], tl[face]
                )
            t[down[ok]] = tl[ok]
            code[down[ok]] = got[ok]
            rest = ~ok
            down, d, wx, wy, t_above = down[rest], d[rest], wx[rest], wy[rest], tl[rest]
        return t, code

    def _face(
        self, origin: F64, d: F64, wx: F64, wy: F64, lo: F64, hi: F64
    ) -> tuple[F64, npt.NDArray[np.uint8]]:
        """Bisect for a kerb face: the ray is above ground at ``lo`` and below it at ``hi``.

        Returns the range just past the face and the code of the region it belongs to."""
        for _ in range(10):
            mid = 0.5 * (lo + hi)
            got = self.lookup_world(origin[0] + mid * wx, origin[1] + mid * wy)
            below = self.heights[got] >= origin[2] + mid * d[:, 2]
            hi = np.where(below, mid, hi)
            lo = np.where(below, lo, mid)
        return hi, self.lookup_world(origin[0] + hi * wx, origin[1] + hi * wy)
