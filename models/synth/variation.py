"""Per-drive worlds: with ``SynthConfig.diverse`` every sequence draws its own street,
materials, object mix, densities and sensor mounting from the ranges below.

A benchmark of many short drives then holds many different streets, so labels of one
kind stop repeating themselves: the labeled drives are not the unlabeled ones' twins.
The drawn config of a drive is written to its ``synth-drive.json``.

Ranges (uniform unless noted; ``x`` = factor on the base config's value):

- street: ``lanes_per_direction`` 1 (70 %) or 2; ``lane_width`` 2.8-3.8 m;
  ``bike_lane_width`` 0 (20 %: no bike lane) or 1.2-2.0 m; ``parking_width`` 2.0-2.8 m;
  ``parking_fraction`` 0.3-0.9; ``verge_fraction`` 0.3-0.9; ``sidewalk_width`` 2.0-5.0 m;
  ``cross_street_spacing`` 60-180 m (intersections); ``building_fraction`` 0.2-0.8;
  ``max_curvature`` 0-0.01 1/m (bends up to a 100 m radius);
- heights: ``curb_height`` 0.08-0.20 m, ``parking_height`` 0-0.06 m, ``terrain_height``
  -0.05-0.20 m, ``terrain_roughness`` 0.02-0.08 m;
- materials: ``material_jitter`` 0.25 (every class's reflectivity x 0.75-1.25 per drive);
  ``road_intensity`` 0.13-0.23;
- objects: densities (parked / moving cars, cyclists, pedestrians, trees, poles, rare
  two-wheelers) x 0.5-2 (log-uniform); ``truck_fraction`` 0.05-0.2, ``van_fraction``
  0.1-0.35, ``bus_fraction`` 0-0.15, ``child_fraction`` 0-0.25, ``standing_fraction``
  0.1-0.5, ``sign_fraction`` 0.25-0.6; ``shape_variants`` on (sedans, hatchbacks, SUVs;
  walking and standing people with legs, torso and head; upright and leaning riders);
- sensor: ``sensor_height`` 1.6-1.95 m, ``sensor_pitch_deg`` -1.5-1.5,
  ``sensor_roll_deg`` -1-1.
"""

from __future__ import annotations

from typing import Any, Final

import numpy as np

from models.synth.config import SynthConfig

UNIFORM: Final[dict[str, tuple[float, float]]] = {
    "lane_width": (2.8, 3.8),
    "parking_width": (2.0, 2.8),
    "parking_fraction": (0.3, 0.9),
    "verge_fraction": (0.3, 0.9),
    "sidewalk_width": (2.0, 5.0),
    "cross_street_spacing": (60.0, 180.0),
    "building_fraction": (0.2, 0.8),
    "max_curvature": (0.0, 0.01),
    "curb_height": (0.08, 0.20),
    "parking_height": (0.0, 0.06),
    "terrain_height": (-0.05, 0.20),
    "terrain_roughness": (0.02, 0.08),
    "road_intensity": (0.13, 0.23),
    "truck_fraction": (0.05, 0.2),
    "van_fraction": (0.1, 0.35),
    "bus_fraction": (0.0, 0.15),
    "child_fraction": (0.0, 0.25),
    "standing_fraction": (0.1, 0.5),
    "sign_fraction": (0.25, 0.6),
    "sensor_height": (1.6, 1.95),
    "sensor_pitch_deg": (-1.5, 1.5),
    "sensor_roll_deg": (-1.0, 1.0),
}
DENSITIES: Final = (
    "parked_car_density",
    "moving_car_density",
    "cyclist_density",
    "pedestrian_density",
    "tree_density",
    "pole_density",
    "rare_object_density",
)
DENSITY_FACTOR: Final = (0.5, 2.0)
BIKE_LANE: Final = (0.2, 1.2, 2.0)  # chance of none, then the width range
TWO_LANES: Final = 0.3
MATERIAL_JITTER: Final = 0.25


def draw_drive(cfg: SynthConfig, rng: np.random.Generator) -> SynthConfig:
    """The config of one drive of a diverse world: ``cfg`` with the fields above drawn
    from ``rng`` (a fixed number of draws in a fixed order, so the same stream gives the
    same drive). ``cfg`` itself when it is not ``diverse``."""
    if not cfg.diverse:
        return cfg
    upd: dict[str, Any] = {k: float(rng.uniform(lo, hi)) for k, (lo, hi) in UNIFORM.items()}
    lo, hi = np.log(DENSITY_FACTOR[0]), np.log(DENSITY_FACTOR[1])
    for name in DENSITIES:
        bound = SynthConfig.model_fields[name].metadata
        top = min(getattr(m, "le", np.inf) for m in bound if hasattr(m, "le"))
        upd[name] = float(min(getattr(cfg, name) * np.exp(rng.uniform(lo, hi)), top))
    none, wlo, whi = BIKE_LANE
    width = float(rng.uniform(wlo, whi))
    upd["bike_lane_width"] = 0.0 if rng.random() < none else width
    upd["lanes_per_direction"] = 2 if rng.random() < TWO_LANES else 1
    upd["material_jitter"] = MATERIAL_JITTER
    upd["shape_variants"] = True
    upd["diverse"] = False  # the drawn drive is one concrete world
    return SynthConfig.model_validate({**cfg.model_dump(), **upd})
