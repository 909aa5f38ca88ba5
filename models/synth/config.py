"""Every knob of the synthetic LiDAR world in one pydantic model (see the package docstring)."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, model_validator


class SynthConfig(BaseModel):
    """Sensor, scene and difficulty parameters. Units: metres, seconds, degrees, m/s.

    Densities are objects per 100 m of street (per side where noted). Every field has a
    default that gives a 64-beam town drive; tests shrink ``beams``/``columns``.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    # ---------------------------------------------------------------- sensor
    beams: int = Field(64, ge=1, le=512, description="Vertical channels of the rotating LiDAR.")
    columns: int = Field(2048, ge=8, le=16384, description="Firings per revolution (azimuth bins).")
    fov_up_deg: float = Field(2.0, ge=-90, le=90, description="Elevation of the top beam.")
    fov_down_deg: float = Field(-24.8, ge=-90, le=90, description="Elevation of the bottom beam.")
    sensor_height: float = Field(1.73, gt=0, le=5, description="LiDAR height above the road.")
    max_range: float = Field(80.0, gt=1, le=300, description="Returns beyond this range are lost.")
    min_range: float = Field(2.5, ge=0, description="Returns closer than this (ego body) are lost.")
    range_noise: float = Field(0.02, ge=0, le=1, description="Std of the Gaussian range error.")
    dropout: float = Field(0.05, ge=0, lt=1, description="Probability a return is lost anywhere.")
    far_dropout: float = Field(
        0.35, ge=0, lt=1, description="Extra loss probability at max range, growing with (r/max)^2."
    )
    intensity_noise: float = Field(0.03, ge=0, le=1, description="Std of additive intensity noise.")
    vegetation_penetration: float = Field(
        0.15,
        ge=0,
        le=5,
        description="Mean extra depth (m) a ray travels into foliage before a return.",
    )
    frame_rate: float = Field(10.0, gt=0, le=100, description="Scans per second (times.txt step).")
    sensor_pitch_deg: float = Field(
        0.0, ge=-5, le=5, description="Mounting pitch of the LiDAR (nose down > 0)."
    )
    sensor_roll_deg: float = Field(0.0, ge=-5, le=5, description="Mounting roll of the LiDAR.")

    # ---------------------------------------------------------------- ego
    ego_speed_min: float = Field(5.0, ge=0, le=40, description="Slowest ego speed.")
    ego_speed_max: float = Field(14.0, ge=0, le=40, description="Fastest ego speed.")
    max_curvature: float = Field(
        0.004, ge=0, le=0.01, description="Street bend: curvature drawn in +-this (1/m)."
    )
    ego_sway: float = Field(0.3, ge=0, le=1.5, description="Amplitude of lateral in-lane drift.")

    # ---------------------------------------------------------------- street layout
    lanes_per_direction: int = Field(1, ge=1, le=3, description="Driving lanes each way.")
    lane_width: float = Field(3.2, ge=2.5, le=5, description="Driving lane width.")
    bike_lane_width: float = Field(
        1.5, ge=0, le=3, description="0 disables bike lanes/cyclists lane."
    )
    parking_width: float = Field(2.4, ge=0, le=5, description="Parking strip width (0: none).")
    parking_fraction: float = Field(0.7, ge=0, le=1, description="Share of the kerb with parking.")
    verge_fraction: float = Field(
        0.6, ge=0, le=1, description="Share of kerb without parking that is a grass verge."
    )
    sidewalk_width: float = Field(3.0, ge=0.5, le=10, description="Sidewalk width.")
    cross_street_spacing: float = Field(
        110.0, ge=30, description="Mean distance between junctions."
    )
    building_fraction: float = Field(0.5, ge=0, le=1, description="Share of lots with a building.")

    # ------------------------------------------------- look-alike difficulty knobs
    curb_height: float = Field(0.12, ge=0, le=0.5, description="Sidewalk step above the road.")
    parking_height: float = Field(0.03, ge=0, le=0.5, description="Parking strip step above road.")
    terrain_height: float = Field(0.10, ge=-0.5, le=0.5, description="Grass level above the road.")
    terrain_roughness: float = Field(0.04, ge=0, le=0.5, description="Std of grass height noise.")
    road_intensity: float = Field(0.18, ge=0, le=1, description="Asphalt reflectivity.")
    ground_contrast: float = Field(
        0.04,
        ge=0,
        le=0.5,
        description="Reflectivity step road -> parking -> sidewalk (small: look-alike).",
    )
    terrain_vegetation_contrast: float = Field(
        0.03, ge=0, le=0.5, description="Reflectivity gap between grass and foliage."
    )

    material_jitter: float = Field(
        0.0,
        ge=0,
        le=0.5,
        description="Every class's reflectivity times a factor drawn in 1 +- this per drive.",
    )
    pole_trunk_contrast: float = Field(
        0.03, ge=-0.3, le=0.7, description="Reflectivity of poles minus that of tree trunks."
    )

    # ---------------------------------------------------------------- objects
    parked_car_density: float = Field(7.0, ge=0, le=30, description="Parked cars /100 m /side.")
    truck_fraction: float = Field(
        0.12, ge=0, le=1, description="Share of vehicles that are trucks."
    )
    van_fraction: float = Field(0.0, ge=0, le=1, description="Share of cars that are vans.")
    bus_fraction: float = Field(
        0.0, ge=0, le=1, description="Share of moving-lane vehicles that are buses."
    )
    shape_variants: bool = Field(
        False,
        description="Car body variants, people with legs/torso/head (walking or standing), "
        "upright or leaning riders; False: the plain one-shape classes.",
    )
    moving_car_density: float = Field(3.0, ge=0, le=20, description="Moving cars /100 m /lane.")
    stopped_car_fraction: float = Field(
        0.15, ge=0, le=1, description="Chance a lane's traffic is a standing queue (static ids)."
    )
    cyclist_density: float = Field(1.0, ge=0, le=20, description="Cyclists /100 m /bike lane.")
    pedestrian_density: float = Field(4.0, ge=0, le=40, description="Pedestrians /100 m /sidewalk.")
    standing_fraction: float = Field(0.3, ge=0, le=1, description="Share of pedestrians standing.")
    child_fraction: float = Field(
        0.0, ge=0, le=1, description="Share of pedestrians that are children (0.95-1.4 m)."
    )
    tree_density: float = Field(6.0, ge=0, le=40, description="Street trees /100 m /side.")
    pole_density: float = Field(4.0, ge=0, le=40, description="Poles /100 m /side.")
    sign_fraction: float = Field(0.4, ge=0, le=1, description="Share of poles carrying a sign.")
    rare_object_density: float = Field(
        0.8, ge=0, le=20, description="Parked bicycles/motorcycles /100 m /side (rare classes)."
    )
    moving_labels: bool = Field(
        False, description="Label moving objects 252+ (semantic-kitti-all) instead of static ids."
    )
    box_min_points: int = Field(1, ge=0, description="Write a box only if it has this many points.")

    diverse: bool = Field(
        False,
        description="Every sequence draws its own street, materials, object mix, densities "
        "and sensor mounting from the ranges of models.synth.variation.",
    )

    # ---------------------------------------------------------------- raster
    ground_cell: float = Field(0.1, ge=0.02, le=1, description="Ground map resolution.")

    @model_validator(mode="after")
    def _check(self) -> SynthConfig:
        if self.fov_down_deg >= self.fov_up_deg:
            raise ValueError("fov_down_deg must be below fov_up_deg")
        if self.ego_speed_min > self.ego_speed_max:
            raise ValueError("ego_speed_min must not exceed ego_speed_max")
        if self.min_range >= self.max_range:
            raise ValueError("min_range must be below max_range")
        return self
