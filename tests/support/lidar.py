"""Hand-made LiDAR sequences for data-layer tests: known world points, poses and ``Tr``.

A static world (points on a few walls and a ground patch) is observed from ``frames`` ego
poses that drive forward, yaw and pitch a little; each scan holds the world points in that
frame's LiDAR coordinates, so a correct window maps every frame back onto the same points.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from models.sequence import write_sequence

# Lines in the layout of real SemanticKITTI files (sequence 00 style values).
REAL_POSES = (
    "1.000000e+00 9.043680e-12 2.326809e-11 5.551115e-17 9.043683e-12 1.000000e+00 "
    "2.392370e-10 3.330669e-16 2.326810e-11 2.392370e-10 9.999999e-01 -4.440892e-16\n"
    "9.999978e-01 5.272628e-04 -2.066935e-03 -4.690294e-02 -5.296506e-04 9.999992e-01 "
    "-1.154865e-03 -2.839928e-02 2.066324e-03 1.155958e-03 9.999971e-01 8.586941e-01\n"
)
REAL_CALIB = (
    "P0: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 0.000000000000e+00 "
    "0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 0.000000000000e+00 "
    "0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00\n"
    "P1: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 -3.861448000000e+02 "
    "0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 0.000000000000e+00 "
    "0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00\n"
    "P2: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 4.538225000000e+01 "
    "0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 -1.130887000000e-01 "
    "0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 3.779761000000e-03\n"
    "P3: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 -3.372877000000e+02 "
    "0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 2.369057000000e+00 "
    "0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 4.915215000000e-03\n"
    "Tr: 4.276802385584e-04 -9.999672484946e-01 -8.084491683471e-03 -1.198459927713e-02 "
    "-7.210626507497e-03 8.081198471645e-03 -9.999413164504e-01 -5.403984729748e-02 "
    "9.999738645903e-01 4.859485810390e-04 -7.206933692422e-03 -2.921968648686e-01\n"
)

# A real-looking LiDAR -> camera transform: axes swapped (x forward -> camera z forward),
# a small extra rotation and an offset, so Tr is far from identity.
_AXES = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


def rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_y(pitch: float) -> np.ndarray:
    c, s = np.cos(pitch), np.sin(pitch)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rigid(rot: np.ndarray, t: np.ndarray | list[float]) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = rot
    m[:3, 3] = t
    return m


def example_tr() -> np.ndarray:
    """(4, 4) LiDAR -> camera, non-identity."""
    return rigid(_AXES @ rot_z(0.02) @ rot_y(-0.01), [0.03, -0.08, -0.27])


@dataclass
class HandMade:
    root: Path
    world: np.ndarray  # (P, 3) float64 static world points (m)
    poses_lidar: np.ndarray  # (F, 4, 4) LiDAR -> world
    tr: np.ndarray  # (4, 4)
    scans: list[np.ndarray]  # F x (P, 4) float32
    labels: list[np.ndarray] | None  # F x (P,) uint32


def make_world(n: int = 400, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) float64 world points up to ~40 m away, and (n,) uint32 raw labels."""
    rng = np.random.default_rng(seed)
    ground = np.c_[rng.uniform(-20, 40, n // 2), rng.uniform(-10, 10, n // 2), np.zeros(n // 2)]
    m = n - n // 2
    wall = np.c_[rng.uniform(-20, 40, m), np.full(m, 8.0), rng.uniform(0, 5, m)]
    world = np.concatenate([ground, wall])
    # road (40) on the ground, building (50) on the wall; instance id 7 on the wall
    labels = np.concatenate([np.full(n // 2, 40, np.uint32), np.full(m, 50 | (7 << 16), np.uint32)])
    return world, labels


def make_sequence(
    root: Path, frames: int = 5, points: int = 400, labeled: bool = True, seed: int = 0
) -> HandMade:
    """Write a hand-made sequence folder at ``root`` and return what went into it."""
    world, lab = make_world(points, seed)
    poses = np.stack(
        [
            rigid(rot_z(0.05 * f) @ rot_y(0.01 * f), [1.2 * f, 0.3 * f, 0.02 * f])
            for f in range(frames)
        ]
    )
    scans = []
    rng = np.random.default_rng(seed + 1)
    for pose in poses:
        inv = np.linalg.inv(pose)
        local = world @ inv[:3, :3].T + inv[:3, 3]
        scans.append(np.c_[local, rng.uniform(0, 1, len(local))].astype(np.float32))
    labels = [lab.copy() for _ in range(frames)] if labeled else None
    tr = example_tr()
    write_sequence(root, scans, labels, poses, tr, np.arange(frames) * 0.1)
    return HandMade(root, world, poses, tr, scans, labels)
