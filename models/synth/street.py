"""Street coordinates: arc length ``s`` along a centre line of constant curvature and signed
lateral offset ``n`` (left positive), and their map to world x, y (m).

The centre line starts at the world origin heading +x and bends left for ``curvature`` > 0
(1/m; 0 is a straight street): ``C(s) = (sin(k s) / k, (1 - cos(k s)) / k)``, heading
``k s``; a point is ``C(s) + n * (-sin(k s), cos(k s))``. The layout is drawn in street
coordinates, so lanes, kerbs and sidewalks follow the bend.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from models.synth.primitives import Primitives

F64 = npt.NDArray[np.float64]

_STRAIGHT = 1e-9  # below this curvature the street is treated as straight


@dataclass(frozen=True)
class StreetFrame:
    """The map between street (s, n) and world (x, y) coordinates for one ``curvature``."""

    curvature: float = 0.0

    @property
    def straight(self) -> bool:
        return abs(self.curvature) < _STRAIGHT

    def heading(self, s: F64) -> F64:
        """(N,) float64 world heading (rad) of the street direction at arc length ``s``."""
        out: F64 = np.asarray(s, dtype=np.float64) * (0.0 if self.straight else self.curvature)
        return out

    def to_world(self, s: F64, n: F64) -> tuple[F64, F64]:
        """World x, y (N,) float64 of street points ``s``, ``n`` (N,) float64."""
        s, n = np.asarray(s, dtype=np.float64), np.asarray(n, dtype=np.float64)
        if self.straight:
            return s.copy(), n.copy()
        k = self.curvature
        th = k * s
        return np.sin(th) / k - n * np.sin(th), (1.0 - np.cos(th)) / k + n * np.cos(th)

    def to_street(self, x: F64, y: F64) -> tuple[F64, F64]:
        """Street s, n (N,) float64 of world points ``x``, ``y`` (N,) float64.

        Exact for points on the near side of the centre of curvature (|n| < 1/|k|), which
        covers any street drawn here (radius >> street width).
        """
        x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
        if self.straight:
            return x.copy(), y.copy()
        radius = 1.0 / self.curvature
        sign = np.sign(radius)
        # (x, y - R) = (R - n) (sin th, -cos th)
        th = np.arctan2(sign * x, sign * (radius - y))
        return th * radius, radius - sign * np.hypot(x, y - radius)

    def place(self, prims: Primitives) -> Primitives:
        """Shapes given in street coordinates (centre x = s, y = n; yaw relative to the
        street direction) moved to world coordinates."""
        x, y = self.to_world(prims.center[:, 0], prims.center[:, 1])
        center = np.stack([x, y, prims.center[:, 2]], axis=1)
        yaw = prims.yaw + self.heading(prims.center[:, 0])
        return Primitives(
            prims.kind, center, prims.half, yaw, prims.label, prims.instance, prims.reflect
        )
