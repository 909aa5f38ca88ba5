"""Synthetic LiDAR world: a drive through a town, written as a SemanticKITTI dataset.

``generate_dataset(out, sequences, frames, seed, config)`` writes
``out/sequences/SS/{velodyne,labels,boxes}/NNNNNN.*``, ``poses.txt`` (camera frame, first
pose identity), ``calib.txt`` (``P0..P3``, ``Tr``), ``times.txt`` (``frame_rate`` Hz) and
``out/synth.json`` (seed and config). Same config + seed => byte-identical files (on one
machine and NumPy build: transcendental functions may round differently elsewhere); scan
``i`` of sequence ``k`` draws its noise from the stream ``(seed, k, 1, i)`` and the scene
from ``(seed, k, 0)``. CLI: ``concord synth OUT --sequences N --frames F --seed S``.

World (``scene.py``, ``street.py``): a main street (straight or gently bent) with two-way
traffic, lane markings (raw id 60), bike lanes, parking strips (44), kerbs, sidewalks (48),
junctions with zebra crossings; lots with buildings (50) or gardens of terrain (72) with
fences (51) or hedges, bushes and tree crowns (70) on trunks (71); grass verges with
shrubs; poles (80) with traffic signs (81); parked cars (10) and trucks (18); moving and
queued traffic in every lane but the ego's, cyclists (31) in bike lanes, pedestrians (30)
walking/standing on sidewalks; rare parked bicycles (11) and motorcycles (15). Moving
things get ids 252/253/254/258 when ``moving_labels`` is set (``--class-map
semantic-kitti-all``). Every thing has an instance id (high 16 bits of the label, also the
box ``track_id``). Boxes (``models/formats/boxes.py``) are in the LiDAR frame of their
scan; points inside a car's box are that car's.

Sensor (``lidar.py``, ``ground.py``): rotating multi-beam LiDAR, beams evenly spaced in
elevation, first-hit ray cast against oriented boxes, vertical cylinders and ellipsoids
(culled by azimuth/elevation span) and a ground raster of flat regions at their own
heights (kerbs are vertical faces). Range noise, dropout growing with range, a range
limit and per-material intensity scaled by incidence angle.

Why temporal context matters here: moving and queued cars look the same in one scan;
objects far away get few returns that grow denser as the ego approaches; moving traffic
occludes parked cars and facades that later scans see; road/parking/sidewalk differ by a
few cm and a small intensity step, terrain/vegetation and pole/trunk look alike; rare
classes (bicycles, motorcycles, signs) are small.

Knobs (:class:`SynthConfig`, default in brackets; metres, degrees, m/s):

- sensor: ``beams`` [64], ``columns`` [2048], ``fov_up_deg`` [2.0], ``fov_down_deg``
  [-24.8], ``sensor_height`` [1.73], ``max_range`` [80], ``min_range`` [2.5] (ego body),
  ``range_noise`` [0.02] (Gaussian std), ``dropout`` [0.05] (loss anywhere),
  ``far_dropout`` [0.35] (extra loss at max range, x (r/max)^2: sparse far returns),
  ``intensity_noise`` [0.03], ``vegetation_penetration`` [0.15] (mean extra depth into
  foliage), ``frame_rate`` [10], ``sensor_pitch_deg`` [0] / ``sensor_roll_deg`` [0]
  (mounting tilt: scans are written in the tilted sensor's frame, poses carry the tilt);
- ego: ``ego_speed_min`` [5], ``ego_speed_max`` [14] (smoothly varying speed),
  ``ego_sway`` [0.3] (in-lane lateral drift amplitude), ``max_curvature`` [0.004]
  (each sequence's street bends with a curvature drawn in +-this, 1/m; 0: straight);
- street: ``lanes_per_direction`` [1], ``lane_width`` [3.2], ``bike_lane_width`` [1.5]
  (0: no bike lanes, no cyclists), ``parking_width`` [2.4], ``parking_fraction`` [0.7],
  ``verge_fraction`` [0.6] (kerb stretches without parking that are grass verges with
  shrubs), ``sidewalk_width`` [3.0], ``cross_street_spacing`` [110],
  ``building_fraction`` [0.5];
- look-alike ground: ``curb_height`` [0.12], ``parking_height`` [0.03], ``terrain_height``
  [0.10], ``terrain_roughness`` [0.04], ``road_intensity`` [0.18], ``ground_contrast``
  [0.04] (reflectivity step road -> parking -> sidewalk), ``terrain_vegetation_contrast``
  [0.03], ``pole_trunk_contrast`` [0.03], ``material_jitter`` [0] (each class's
  reflectivity x a factor in 1 +- this, drawn per drive);
- objects (per 100 m): ``parked_car_density`` [7 /side], ``truck_fraction`` [0.12],
  ``van_fraction`` [0] (cars that are vans), ``bus_fraction`` [0] (moving-lane vehicles
  that are buses, raw id 13 / 257), ``shape_variants`` [False] (sedans, hatchbacks, SUVs;
  people with legs, torso, head, walking or standing; upright or leaning riders),
  ``child_fraction`` [0] (pedestrians 0.95-1.4 m tall),
  ``moving_car_density`` [3 /lane; every lane but the ego's], ``stopped_car_fraction``
  [0.15] (chance a lane is a standing queue: static ids), ``cyclist_density``
  [1 /bike lane], ``pedestrian_density`` [4 /sidewalk], ``standing_fraction`` [0.3],
  ``tree_density`` [6 /side], ``pole_density`` [4 /side], ``sign_fraction`` [0.4],
  ``rare_object_density`` [0.8 /side];
- labels/boxes: ``moving_labels`` [False], ``box_min_points`` [1];
- raster: ``ground_cell`` [0.1];
- ``diverse`` [False]: every sequence draws its own street, heights, materials, object
  mix, densities and sensor mounting from the documented ranges of
  :mod:`models.synth.variation` (written to ``synth-drive.json`` in its folder).

Speed: ``python -m bench.synth_speed`` (one pinned core) -> ``bench/results/synth-speed.*``.
"""

from models.synth.config import SynthConfig
from models.synth.generate import generate_dataset, generate_sequence

__all__ = ["SynthConfig", "generate_dataset", "generate_sequence"]
