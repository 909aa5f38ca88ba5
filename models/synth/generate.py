"""Render scans of a generated street and write SemanticKITTI-layout sequences with boxes."""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from models.atomic import atomic_write_text
from models.formats.boxes import Box3D, wrap_angle, write_boxes
from models.formats.semantickitti import join_label
from models.sequence import write_sequence
from models.synth import classes as cl
from models.synth.config import SynthConfig
from models.synth.lidar import Lidar
from models.synth.primitives import Primitives
from models.synth.scene import Scene, build_scene

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]
U32 = npt.NDArray[np.uint32]

# LiDAR -> camera of a KITTI-like rig: camera x right, y down, z forward, mounted a little
# behind and below the LiDAR.
TR_LIDAR_TO_CAMERA: F64 = np.array(
    [
        [0.0, -1.0, 0.0, 0.0],
        [0.0, 0.0, -1.0, -0.08],
        [1.0, 0.0, 0.0, -0.27],
        [0.0, 0.0, 0.0, 1.0],
    ]
)

Progress = Callable[[int, int], None]


@dataclass(frozen=True)
class Frame:
    """One rendered scan: ``points`` (N, 4) float32 x, y, z (m, LiDAR frame), intensity in
    [0, 1]; ``labels`` (N,) uint32 raw id | instance << 16; ``boxes`` in the LiDAR frame."""

    points: F32
    labels: U32
    boxes: list[Box3D]


def rng_stream(seed: int, *stream: int) -> np.random.Generator:
    """The generator of one random stream: scene ``(seed, k, 0)``, scan ``(seed, k, 1, i)``."""
    return np.random.default_rng(np.random.SeedSequence([seed, *stream]))


def lidar_poses(ego: F64) -> F64:
    """(F, 4, 4) float64 LiDAR -> world poses relative to the first scan (so the first
    written pose is the identity, as in SemanticKITTI). ``ego``: (F, 3) x, y, yaw; the
    sensor height is constant, so relative poses have no z motion."""
    c0, s0 = np.cos(ego[0, 2]), np.sin(ego[0, 2])
    dx, dy = ego[:, 0] - ego[0, 0], ego[:, 1] - ego[0, 1]
    yaw = ego[:, 2] - ego[0, 2]
    c, s = np.cos(yaw), np.sin(yaw)
    poses = np.tile(np.eye(4), (len(ego), 1, 1))
    poses[:, 0, 0], poses[:, 0, 1], poses[:, 1, 0], poses[:, 1, 1] = c, -s, s, c
    poses[:, 0, 3] = c0 * dx + s0 * dy
    poses[:, 1, 3] = -s0 * dx + c0 * dy
    return poses


def tilted_poses(poses: F64, tilt: F64) -> F64:
    """(F, 4, 4) poses of a sensor mounted with rotation ``tilt`` (3, 3; sensor ->
    gravity-aligned, :func:`models.synth.lidar.mount_rotation`) from the level poses
    ``poses`` of :func:`lidar_poses`: ``inv(T) @ P @ T``, so the first stays the identity
    and relative poses map the tilted scans' points onto each other."""
    t4 = np.eye(4)
    t4[:3, :3] = tilt
    out: F64 = np.linalg.inv(t4) @ poses @ t4
    return out


class Renderer:
    """Casts the scans of one scene; ``render(i)`` is deterministic for (seed, sequence, i)."""

    def __init__(self, scene: Scene, cfg: SynthConfig, seed: int, sequence: int) -> None:
        # the drive's own config: ``cfg`` itself unless the world is diverse
        self.scene, self.cfg = scene, scene.config if cfg.diverse else cfg
        self.seed, self.sequence = seed, sequence
        self.lidar = Lidar(self.cfg)
        self.ground_reflect = cl.ground_reflectivity(self.cfg, scene.materials)
        self.static_radius = scene.static.footprint_radius()

    def world_shapes(self, time: float) -> tuple[Primitives, F64, F64]:
        """All shapes at ``time`` s in world coordinates, the things' (K, 2) world x, y and
        (K,) headings."""
        sc = self.scene
        pos, yaw = sc.things.world_poses(time, sc.street)
        parts = sc.parts.moved(pos[sc.owner], yaw[sc.owner])
        return Primitives.concat([sc.static, parts]), pos, yaw

    def render(self, i: int) -> Frame:
        """Scan ``i``: first hits of every ray, noise, dropout, labels and boxes."""
        cfg, sc = self.cfg, self.scene
        rng = rng_stream(self.seed, self.sequence, 1, i)
        ex, ey, eyaw = (float(v) for v in sc.ego[i])
        time = i / cfg.frame_rate
        world, pos, heading = self.world_shapes(time)
        near = np.hypot(world.center[:, 0] - ex, world.center[:, 1] - ey)
        world = world.take(near - world.footprint_radius() < cfg.max_range)
        # Into the sensor frame: translate, then rotate by -yaw; z relative to the sensor.
        n = len(world)
        local = world.moved(np.full((n, 2), [-ex, -ey]), np.zeros(n)).moved(
            np.zeros((n, 2)), np.full(n, -eyaw), dz=-cfg.sensor_height
        )
        hits = self.lidar.cast(local)
        origin = np.array([ex, ey, cfg.sensor_height])
        t_ground, code = sc.ground.cast(self.lidar.dirs, origin, eyaw)
        on_obj = hits.t < t_ground
        shape = np.where(on_obj, hits.shape, 0)
        t = np.where(on_obj, hits.t, t_ground)
        dirs = self.lidar.dirs
        label = np.where(on_obj, local.label[shape] if n else 0, cl.GROUND_LABELS[code])
        instance = np.where(on_obj, local.instance[shape] if n else 0, 0).astype(np.uint32)
        reflect = np.where(on_obj, local.reflect[shape] if n else 0, self.ground_reflect[code])
        cos = np.where(on_obj, hits.cos, np.abs(dirs[:, 2]))

        n_rays = len(t)
        # Every random draw is made for every ray, so noise never depends on the scene.
        noise = rng.standard_normal((3, n_rays))
        u = rng.random(n_rays)
        depth = rng.exponential(1.0, n_rays)
        foliage = label == cl.VEGETATION
        t = t + cfg.vegetation_penetration * depth * foliage + cfg.range_noise * noise[0]
        frac = np.where(np.isfinite(t), t / cfg.max_range, 1.0)
        keep = (
            np.isfinite(t)
            & (t >= cfg.min_range)
            & (t <= cfg.max_range)
            & (u >= cfg.dropout + cfg.far_dropout * frac**2)
        )
        idx = np.flatnonzero(keep)
        xyz = dirs[idx] * t[idx, None]
        terrain = label[idx] == cl.TERRAIN
        xyz[:, 2] += cfg.terrain_roughness * noise[1, idx] * terrain
        if self.lidar.tilted:  # gravity-aligned -> the tilted sensor's own frame
            xyz = xyz @ self.lidar.tilt
        inten = reflect[idx] * (0.35 + 0.65 * cos[idx]) * (1.0 - 0.3 * frac[idx])
        inten = np.clip(inten + cfg.intensity_noise * noise[2, idx], 0.0, 1.0)
        points = np.empty((len(idx), 4), dtype=np.float32)
        points[:, :3] = xyz
        points[:, 3] = inten
        labels = join_label(label[idx], instance[idx])
        in_range = np.isfinite(t) & (t >= cfg.min_range) & (t <= cfg.max_range)
        visible = np.bincount(instance[in_range], minlength=len(sc.things) + 1)
        alone = self._unoccluded_rays(local)
        boxes = self._boxes(pos, heading, instance[idx], (ex, ey, eyaw), visible, alone)
        return Frame(points, labels, boxes)

    def _unoccluded_rays(self, local: Primitives) -> npt.NDArray[np.int64]:
        """(K + 1,) int64 rays within range that would hit each thing (by instance id) if
        nothing else were in the scene."""
        cfg = self.cfg
        things = local.take(local.instance > 0)
        ray, shape, t, _ = self.lidar.hit_pairs(things)
        ok = (t >= cfg.min_range) & (t <= cfg.max_range)
        inst = things.instance[shape[ok]].astype(np.int64)
        # A ray crossing two parts of one thing counts once.
        key = np.unique(ray[ok] * (len(self.scene.things) + 1) + inst)
        return np.bincount(key % (len(self.scene.things) + 1), minlength=len(self.scene.things) + 1)

    def _boxes(
        self,
        pos: F64,
        heading: F64,
        instance: U32,
        ego: tuple[float, float, float],
        visible: npt.NDArray[np.int64],
        alone: npt.NDArray[np.int64],
    ) -> list[Box3D]:
        """Boxes of cars, trucks, cyclists, pedestrians with enough points, in the LiDAR frame
        of the ego pose ``ego`` = world x, y, yaw; ``pos`` (K, 2), ``heading`` (K,) world.

        ``occluded`` (KITTI codes) from the share of a thing's rays that reach it, ``visible``
        over ``alone`` (both (K + 1,) by instance id): >= 0.8 -> 0, >= 0.4 -> 1, else 2.
        """
        ex, ey, eyaw = ego
        th = self.scene.things
        tilt = self.lidar.tilt
        counts = np.bincount(instance, minlength=len(th) + 1)[1:]
        boxed = np.isin(th.base, list(cl.BOX_TYPE))
        dx, dy = pos[:, 0] - ex, pos[:, 1] - ey
        c, s = np.cos(eyaw), np.sin(eyaw)
        lx, ly = c * dx + s * dy, -s * dx + c * dy
        near = np.hypot(lx, ly) <= self.cfg.max_range
        sel = np.flatnonzero(boxed & near & (counts >= max(self.cfg.box_min_points, 0)))
        share = visible[1:] / np.maximum(alone[1:], 1)
        occluded = np.where(
            alone[1:] == 0, 3, np.where(share >= 0.8, 0, np.where(share >= 0.4, 1, 2))
        )
        lz = th.start[:, 2] + th.size[:, 2] / 2 - self.cfg.sensor_height
        # centres in the sensor's frame (a tilted mount: rotated; yaw stays the heading)
        centre = np.stack([lx, ly, lz], axis=1) @ tilt if self.lidar.tilted else None
        return [
            Box3D(
                type=cl.BOX_TYPE[int(th.base[k])],
                center=(
                    (float(lx[k]), float(ly[k]), float(lz[k]))
                    if centre is None
                    else (float(centre[k, 0]), float(centre[k, 1]), float(centre[k, 2]))
                ),
                size=(float(th.size[k, 0]), float(th.size[k, 1]), float(th.size[k, 2])),
                yaw=wrap_angle(float(heading[k]) - eyaw),
                track_id=int(th.instance[k]),
                occluded=int(occluded[k]),
            )
            for k in sel
        ]


def generate_sequence(
    out: Path,
    frames: int,
    seed: int,
    sequence: int = 0,
    config: SynthConfig | None = None,
    progress: Progress | None = None,
) -> None:
    """Write one sequence folder ``out`` (velodyne/, labels/, boxes/, poses.txt, calib.txt,
    times.txt). Byte-identical for the same (config, seed, sequence, frames). The folder is
    built in a temporary sibling and renamed into place; ``out`` must not exist.

    ``progress(done, frames)`` is called after every rendered scan.
    """
    cfg = config or SynthConfig()
    if frames < 1:
        raise ValueError(f"frames must be >= 1, got {frames}")
    out = Path(out)
    if out.exists():
        raise FileExistsError(f"{out}: already exists; choose an empty output folder")
    scene = build_scene(cfg, rng_stream(seed, sequence, 0), frames)
    renderer = Renderer(scene, cfg, seed, sequence)
    scans, labels, boxes = [], [], []
    for i in range(frames):
        fr = renderer.render(i)
        scans.append(fr.points)
        labels.append(fr.labels)
        boxes.append(fr.boxes)
        if progress is not None:
            progress(i + 1, frames)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{out.name}-", dir=out.parent))
    try:
        seq_dir = tmp / "seq"
        times = np.arange(frames, dtype=np.float64) / cfg.frame_rate
        poses = lidar_poses(scene.ego)
        if renderer.lidar.tilted:
            poses = tilted_poses(poses, renderer.lidar.tilt)
        write_sequence(seq_dir, scans, labels, poses, TR_LIDAR_TO_CAMERA, times)
        for i, bx in enumerate(boxes):
            write_boxes(seq_dir / "boxes" / f"{i:06d}.txt", bx)
        if cfg.diverse:
            drive = {"config": scene.config.model_dump(), "materials": scene.materials}
            atomic_write_text(seq_dir / "synth-drive.json", json.dumps(drive, indent=2) + "\n")
        os.replace(seq_dir, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def generate_dataset(
    out: Path,
    sequences: int,
    frames: int,
    seed: int,
    config: SynthConfig | None = None,
    progress: Progress | None = None,
) -> None:
    """Write ``out/sequences/00 .. NN`` (``sequences`` folders of ``frames`` scans each) and
    ``out/synth.json`` (the config and seed). Sequence ``k`` uses streams (seed, k), so any
    sequence can be regenerated alone. Refuses to overwrite existing sequence folders.

    All sequences are built in a temporary folder under ``out`` and moved into place only
    when every one succeeded, so a failure leaves no sequence behind.
    ``progress(done, total)`` counts scans over all sequences.
    """
    cfg = config or SynthConfig()
    if sequences < 1:
        raise ValueError(f"sequences must be >= 1, got {sequences}")
    if sequences > 100:
        raise ValueError(f"at most 100 sequences (two-digit folder names), got {sequences}")
    root = Path(out) / "sequences"
    names = [f"{k:02d}" for k in range(sequences)]
    clash = [str(root / n) for n in names if (root / n).exists()]
    if clash:
        raise FileExistsError(f"{clash[0]}: already exists; choose an empty output folder")
    total = sequences * frames
    root.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".tmp-synth-", dir=root))
    try:
        for k, name in enumerate(names):
            done = k * frames

            def step(i: int, _n: int, done: int = done) -> None:
                if progress is not None:
                    progress(done + i, total)

            generate_sequence(tmp / name, frames, seed, k, cfg, step)
        for name in names:
            os.replace(tmp / name, root / name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    meta = {"seed": seed, "sequences": sequences, "frames": frames, "config": cfg.model_dump()}
    atomic_write_text(Path(out) / "synth.json", json.dumps(meta, indent=2, sort_keys=True) + "\n")
