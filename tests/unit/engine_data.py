"""Tiny synthetic street sequences for the engine tests (road, sidewalk, walls, cars).

Kept deliberately small (a few frames of ~1500 points) so tests run in seconds on 2 cores.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from models.networks.config import BackboneConfig, EncoderConfig, NetworkConfig
from models.sequence import write_sequence

ROAD, SIDEWALK, BUILDING, CAR = 40, 48, 50, 10


def street_scan(rng: np.random.Generator, ego_x: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    """One scan (n, 4) float32 in the sensor frame and its raw labels (n,) uint32."""
    kind = rng.choice(4, size=n, p=[0.4, 0.25, 0.25, 0.1])
    x = ego_x + rng.uniform(-20, 20, n)
    y = np.where(kind == 0, rng.uniform(-4, 4, n), rng.choice([-1, 1], n) * rng.uniform(4, 7, n))
    z = np.where(kind == 1, 0.15, 0.0)
    wall = kind == 2
    y[wall] = rng.choice([-1, 1], wall.sum()) * 7.0
    z[wall] = rng.uniform(0, 5, wall.sum())
    car = kind == 3  # cars parked every 10 m along y = +-2.5
    x[car] = np.round(x[car] / 10) * 10 + rng.uniform(-2, 2, car.sum())
    y[car] = rng.choice([-1, 1], car.sum()) * 2.5 + rng.uniform(-0.9, 0.9, car.sum())
    z[car] = rng.uniform(0.3, 1.5, car.sum())
    inten = np.choose(kind, [0.2, 0.35, 0.5, 0.8]) + rng.normal(0, 0.03, n)
    pts = np.stack([x - ego_x, y, z - 1.7, inten], 1).astype(np.float32)
    raw = np.choose(kind, [ROAD, SIDEWALK, BUILDING, CAR]).astype(np.uint32)
    return pts, raw


def make_sequence(root: Path, frames: int = 6, points: int = 1500, seed: int = 0) -> Path:
    """Write a sequence folder of ``frames`` scans, ego driving 1 m per frame along x."""
    rng = np.random.default_rng(seed)
    scans, labels, poses = [], [], []
    for i in range(frames):
        pts, raw = street_scan(rng, float(i), points)
        scans.append(pts)
        labels.append(raw)
        pose = np.eye(4)
        pose[0, 3], pose[2, 3] = float(i), 1.7
        poses.append(pose)
    write_sequence(root, scans, labels, np.stack(poses), np.eye(4), np.arange(frames) * 0.1)
    return root


def make_dataset(root: Path, sequences: int = 2, frames: int = 6, points: int = 1500) -> Path:
    """A dataset root ``root/sequences/SS`` with ``sequences`` sequences."""
    for s in range(sequences):
        make_sequence(root / "sequences" / f"{s:02d}", frames, points, seed=s)
    return root


def tiny_network(num_classes: int = 20, past: int = 0, future: int = 0) -> NetworkConfig:
    """A small network so tests train in about a second."""
    return NetworkConfig(
        num_classes=num_classes,
        past=past,
        future=future,
        encoder=EncoderConfig(channels=(16, 16), k=4),
        backbone=BackboneConfig(
            extent=24.0, cell_size=1.5, channels=(16, 16), point_channels=16, head_channels=16
        ),
    )


def tiny_teachers(
    root: Path, ranges: tuple[int, ...] = (1, 2), epochs: int = 2
) -> tuple[Path, list[Path]]:
    """A 5-frame sequence under ``root`` and one tiny teacher ``T_{-n:n}`` per range, trained
    for ``epochs`` on frames 0-1 (frame 2 validates); returns the sequence and checkpoints.
    Two epochs give a working network, not a useful one; a test that needs teachers that
    label some points right asks for more."""
    from models.checkpoint import save_checkpoint
    from models.classmap import ClassMap
    from models.dataset import FrameRef
    from models.training import TrainConfig, train

    seq = make_sequence(root / "sequences" / "00", frames=5, points=500)
    paths = []
    for n in ranges:
        cfg = TrainConfig(network=tiny_network(past=n, future=n), epochs=epochs, device="cpu")
        refs = [FrameRef(seq, 0), FrameRef(seq, 1)]
        ckpt = train(cfg, refs, ClassMap.builtin(), val=[FrameRef(seq, 2)])
        save_checkpoint(root / f"t{n}.pt", ckpt)
        paths.append(root / f"t{n}.pt")
    return seq, paths
