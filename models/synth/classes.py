"""Raw SemanticKITTI ids and material reflectivities used by the synthetic world."""

from __future__ import annotations

from typing import Final

import numpy as np
import numpy.typing as npt

from models.synth.config import SynthConfig

CAR: Final = 10
BICYCLE: Final = 11
BUS: Final = 13  # "bus": other-vehicle in the 20-class map
MOTORCYCLE: Final = 15
TRUCK: Final = 18
PERSON: Final = 30
BICYCLIST: Final = 31
ROAD: Final = 40
PARKING: Final = 44
SIDEWALK: Final = 48
BUILDING: Final = 50
FENCE: Final = 51
LANE_MARKING: Final = 60
VEGETATION: Final = 70
TRUNK: Final = 71
TERRAIN: Final = 72
POLE: Final = 80
TRAFFIC_SIGN: Final = 81

# Static id -> moving id of the multi-scan ("semantic-kitti-all") map.
MOVING_ID: Final = {CAR: 252, BICYCLIST: 253, PERSON: 254, BUS: 257, TRUCK: 258}
STATIC_ID: Final = {v: k for k, v in MOVING_ID.items()}

# KITTI object type written to boxes/NNNNNN.txt for the boxed classes.
BOX_TYPE: Final = {
    CAR: "Car",
    TRUCK: "Truck",
    BUS: "Bus",
    BICYCLIST: "Cyclist",
    PERSON: "Pedestrian",
}

# Ground-map region codes (uint8 raster values) in a fixed order.
G_TERRAIN, G_ROAD, G_MARKING, G_PARKING, G_SIDEWALK = 0, 1, 2, 3, 4
GROUND_LABELS: Final = np.array([TERRAIN, ROAD, LANE_MARKING, PARKING, SIDEWALK], dtype=np.uint32)


# Raw id -> reflectivity of object surfaces (signs are retro-reflective; poles ~ trunks).
OBJECT_REFLECTIVITY: Final[dict[int, float]] = {
    CAR: 0.22,
    TRUCK: 0.26,
    BUS: 0.27,
    BICYCLE: 0.3,
    MOTORCYCLE: 0.28,
    BICYCLIST: 0.24,
    PERSON: 0.24,
    BUILDING: 0.28,
    FENCE: 0.32,
    VEGETATION: 0.36,
    TRUNK: 0.3,
    POLE: 0.33,
    TRAFFIC_SIGN: 0.9,
}


# Ground region codes' raw ids, then the object ids: the order material factors are drawn in.
MATERIAL_IDS: Final = (*GROUND_LABELS.tolist(), *OBJECT_REFLECTIVITY)


def material_factors(cfg: SynthConfig, rng: np.random.Generator) -> dict[int, float]:
    """Raw id -> reflectivity factor of one drive, uniform in ``1 +- cfg.material_jitter``
    (every id drawn, in :data:`MATERIAL_IDS` order); all 1 without jitter (no draw)."""
    if cfg.material_jitter <= 0:
        return {k: 1.0 for k in MATERIAL_IDS}
    j = cfg.material_jitter
    draws = rng.uniform(1 - j, 1 + j, len(MATERIAL_IDS))
    return {k: float(f) for k, f in zip(MATERIAL_IDS, draws, strict=True)}


def object_reflectivity(
    cfg: SynthConfig, factors: dict[int, float] | None = None
) -> dict[int, float]:
    """Raw id (static or moving) -> surface reflectivity; poles sit ``pole_trunk_contrast``
    above trunks (a small gap keeps them look-alikes); ``factors``: a drive's
    :func:`material_factors` (None: all 1)."""
    table = dict(OBJECT_REFLECTIVITY)
    table[POLE] = min(table[TRUNK] + cfg.pole_trunk_contrast, 1.0)
    if factors is not None:
        table = {k: min(v * factors.get(k, 1.0), 1.0) for k, v in table.items()}
    table.update({moving: table[static] for static, moving in MOVING_ID.items()})
    return table


def ground_heights(cfg: SynthConfig) -> npt.NDArray[np.float64]:
    """(5,) float64 surface height (m above road) of each ground region code."""
    return np.array(
        [cfg.terrain_height, 0.0, 0.0, cfg.parking_height, cfg.curb_height], dtype=np.float64
    )


def ground_reflectivity(
    cfg: SynthConfig, factors: dict[int, float] | None = None
) -> npt.NDArray[np.float64]:
    """(5,) float64 reflectivity in [0, 1] of each ground region code (``factors``: a
    drive's :func:`material_factors`, None: all 1)."""
    road, step = cfg.road_intensity, cfg.ground_contrast
    foliage = OBJECT_REFLECTIVITY[VEGETATION]
    values = [foliage - cfg.terrain_vegetation_contrast, road, 0.65, road + step, road + 2 * step]
    if factors is not None:
        values = [v * factors.get(int(k), 1.0) for v, k in zip(values, GROUND_LABELS, strict=True)]
    out: npt.NDArray[np.float64] = np.clip(np.array(values, dtype=np.float64), 0.0, 1.0)
    return out
