"""Town layout: a main street with junctions, drawn from a seeded numpy ``Generator``.

Everything is laid out in street coordinates (``s`` along the street, ``n`` to its left;
see :mod:`models.synth.street`): the street is straight along world +x, or bends with a
constant curvature drawn per sequence, and lanes, kerbs, sidewalks and traffic follow it.

Cross-section of each side (right side n < 0, mirrored on the left), from the centre line:
driving lanes (``lanes_per_direction`` x ``lane_width``), a bike lane, a parking strip
(``parking_height`` above the road), a grass verge or plain road, the kerb, the sidewalk
(``curb_height``), then lots: buildings, or gardens of grass with fences or hedges, bushes
and trees. Cross streets (road level, zebra crossings where the sidewalks cross them)
interrupt the kerb every ``cross_street_spacing`` m or so. Right-hand traffic; the ego
drives +s in the rightmost lane.

Objects that get boxes ("things": vehicles, cyclists, pedestrians, parked two-wheelers)
move along the street at constant speed (possibly 0) in lanes and on sidewalks; all
things in one lane (or walking lane) share a speed, so they never overlap. Pedestrians
walk along the sidewalks and cross the side streets on the zebra crossings.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from models.synth import classes as cl
from models.synth.config import SynthConfig
from models.synth.ground import GroundMap
from models.synth.primitives import BOX, CYLINDER, ELLIPSOID, Primitives
from models.synth.street import StreetFrame
from models.synth.variation import draw_drive

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
U32 = npt.NDArray[np.uint32]


@dataclass(frozen=True)
class Things:
    """K boxed objects. ``label``: (K,) uint32 raw id written for the object (moving id when
    it moves and the config asks for moving labels); ``base``: (K,) uint32 static class id;
    ``instance``: (K,) uint32 (1..K, also the box track id); ``size``: (K, 3) float64 length,
    width, height m; ``start``: (K, 3) float64 street s, n of the box centre and z of its
    bottom at t = 0; ``yaw``: (K,) float64 heading rad relative to the street direction;
    ``speed``: (K,) float64 m/s.
    """

    label: U32
    base: U32
    instance: U32
    size: F64
    start: F64
    yaw: F64
    speed: F64

    def __len__(self) -> int:
        return len(self.label)

    def street_positions(self, time: float) -> F64:
        """(K, 2) float64 street s, n of every box centre at ``time`` s (things move along
        the street: lanes and sidewalks follow its bend)."""
        step = self.speed * time
        return (
            self.start[:, :2]
            + np.stack([np.cos(self.yaw), np.sin(self.yaw)], axis=1) * step[:, None]
        )

    def world_poses(self, time: float, street: StreetFrame) -> tuple[F64, F64]:
        """World x, y (K, 2) float64 and heading (K,) float64 rad of every thing at ``time``."""
        sn = self.street_positions(time)
        x, y = street.to_world(sn[:, 0], sn[:, 1])
        return np.stack([x, y], axis=1), self.yaw + street.heading(sn[:, 0])


@dataclass(frozen=True)
class Scene:
    """A generated street. ``parts``: the things' shapes in their local frames (x along the
    heading, z from the world ground, i.e. ground height already added), ``owner``: (P,)
    int64 thing index of every part; ``ego``: (F, 3) float64 world x, y, yaw of the LiDAR
    per frame; ``static``: world shapes that never move; ``street``: the street-coordinate
    map of ``ground`` and ``things``."""

    ground: GroundMap
    static: Primitives
    things: Things
    parts: Primitives
    owner: I64
    ego: F64
    street: StreetFrame
    # the drive's own config (drawn from the ranges of models.synth.variation when the
    # world is diverse) and its material factors (raw id -> reflectivity factor)
    config: SynthConfig
    materials: dict[int, float]


@dataclass
class _Shapes:
    """Accumulates shapes as rows before they become one :class:`Primitives`."""

    rows: list[tuple[int, float, float, float, float, float, float, float, int, int]] = field(
        default_factory=list
    )

    def add(
        self,
        kind: int,
        center: tuple[float, float, float],
        half: tuple[float, float, float],
        yaw: float,
        label: int,
        instance: int = 0,
    ) -> None:
        self.rows.append((kind, *center, *half, yaw, label, instance))

    def build(self, reflectivity: dict[int, float]) -> Primitives:
        """The table; ``reflectivity`` maps every raw id used to its surface reflectivity."""
        if not self.rows:
            return Primitives.empty()
        a = np.array(self.rows, dtype=np.float64)
        label = a[:, 8].astype(np.uint32)
        reflect = np.array([reflectivity[int(v)] for v in label], dtype=np.float64)
        return Primitives(
            kind=a[:, 0].astype(np.int8),
            center=a[:, 1:4].copy(),
            half=a[:, 4:7].copy(),
            yaw=a[:, 7].copy(),
            label=label,
            instance=a[:, 9].astype(np.uint32),
            reflect=reflect,
        )


def ego_trajectory(cfg: SynthConfig, rng: np.random.Generator, frames: int, lane_y: float) -> F64:
    """(F, 3) float64 street s, n and heading relative to the street of the LiDAR: smooth
    speed changes within the ego speed range, a gentle in-lane sway."""
    dt = 1.0 / cfg.frame_rate
    time = np.arange(frames) * dt
    lo, hi = cfg.ego_speed_min, cfg.ego_speed_max
    mid = rng.uniform(lo, hi)
    amp = 0.5 * (hi - lo) * rng.uniform(0.3, 1.0)
    speed = np.clip(
        mid + amp * np.sin(2 * np.pi * time / rng.uniform(8, 20) + rng.uniform(0, 6.3)), lo, hi
    )
    x = np.concatenate([[0.0], np.cumsum(speed[:-1] * dt)])
    period, phase = rng.uniform(6, 15), rng.uniform(0, 6.3)
    y = lane_y + cfg.ego_sway * np.sin(2 * np.pi * time / period + phase)
    vy = cfg.ego_sway * 2 * np.pi / period * np.cos(2 * np.pi * time / period + phase)
    yaw = np.arctan2(vy, np.maximum(speed, 0.1))
    return np.stack([x, y, yaw], axis=1)


class _Street:
    """Builds one scene; each method draws from ``rng`` in a fixed order (determinism)."""

    def __init__(
        self,
        cfg: SynthConfig,
        rng: np.random.Generator,
        frames: int,
        materials: dict[int, float],
    ) -> None:
        self.cfg, self.rng = cfg, rng
        self.materials = materials
        self.duration = max(frames - 1, 0) / cfg.frame_rate
        self.lanes_edge = cfg.lanes_per_direction * cfg.lane_width
        self.road_edge = self.lanes_edge + cfg.bike_lane_width
        self.curb = self.road_edge + cfg.parking_width
        self.lot = self.curb + cfg.sidewalk_width
        self.street = StreetFrame(rng.uniform(-cfg.max_curvature, cfg.max_curvature))
        self.ego = ego_trajectory(cfg, rng, frames, -(self.lanes_edge - 0.5 * cfg.lane_width))
        margin = cfg.max_range + 20.0
        self.x_lo = float(self.ego[:, 0].min()) - margin
        self.x_hi = float(self.ego[:, 0].max()) + margin
        y_half = min(self.lot + 40.0, cfg.max_range + 5.0)
        n = (
            int(np.ceil((self.x_hi - self.x_lo) / cfg.ground_cell)),
            int(np.ceil(2 * y_half / cfg.ground_cell)),
        )
        self.ground = GroundMap(
            region=np.full(n, cl.G_TERRAIN, dtype=np.uint8),
            x0=self.x_lo,
            y0=-y_half,
            cell=cfg.ground_cell,
            heights=cl.ground_heights(cfg),
            street=self.street,
        )
        self.y_half = y_half
        self.static = _Shapes()
        self.parts = _Shapes()
        self.owner: list[int] = []
        self.things: list[
            tuple[int, int, float, float, float, float, float, float, float, float]
        ] = []
        self.junctions = self._junctions()
        self.verges: list[tuple[float, float, float]] = []  # side, x0, x1 of grass verges

    # ------------------------------------------------------------------ ground
    def _junctions(self) -> F64:
        sp = self.cfg.cross_street_spacing
        xs, x = [], self.x_lo + sp * self.rng.uniform(0.2, 1.0)
        while x < self.x_hi:
            xs.append(x)
            x += sp * self.rng.uniform(0.6, 1.4)
        return np.array(xs)

    def _junction_half(self) -> float:
        return self.cfg.lane_width + 1.0

    def in_junction(self, x: F64, pad: float) -> npt.NDArray[np.bool_]:
        """True where x lies within a cross street (plus its sidewalks when ``pad`` > 0)."""
        if not len(self.junctions):
            return np.zeros(len(x), dtype=bool)
        d = np.abs(x[:, None] - self.junctions[None, :]).min(axis=1)
        inside: npt.NDArray[np.bool_] = d < self._junction_half() + pad
        return inside

    def paint_ground(self) -> None:
        cfg, g = self.cfg, self.ground
        big = self.y_half + 1
        g.paint(self.x_lo, self.x_hi, -self.curb, self.curb, cl.G_ROAD)
        for side in (-1.0, 1.0):
            lo, hi = sorted((side * self.curb, side * self.lot))
            g.paint(self.x_lo, self.x_hi, lo, hi, cl.G_SIDEWALK)
            # Parking strips on random stretches of kerb, grass verges on some others.
            x = self.x_lo
            plo, phi = sorted((side * self.road_edge, side * self.curb))
            while x < self.x_hi:
                length = self.rng.uniform(15, 45)
                use = self.rng.random()
                if cfg.parking_width > 0 and use < cfg.parking_fraction:
                    g.paint(x, x + length, plo, phi, cl.G_PARKING)
                elif cfg.parking_width > 0 and self.rng.random() < cfg.verge_fraction:
                    g.paint(x, x + length, plo, phi, cl.G_TERRAIN)
                    self.verges.append((side, x, x + length))
                x += length
        # Lane markings: double centre line, dashed lane dividers, bike-lane lines.
        g.paint(self.x_lo, self.x_hi, -0.2, -0.08, cl.G_MARKING)
        g.paint(self.x_lo, self.x_hi, 0.08, 0.2, cl.G_MARKING)
        for k in range(1, cfg.lanes_per_direction):
            for x in np.arange(self.x_lo, self.x_hi, 9.0):
                for side in (-1.0, 1.0):
                    y = side * k * cfg.lane_width
                    g.paint(x, x + 3.0, y - 0.07, y + 0.07, cl.G_MARKING)
        if cfg.bike_lane_width > 0:
            for side in (-1.0, 1.0):
                y = side * self.lanes_edge
                g.paint(self.x_lo, self.x_hi, y - 0.08, y + 0.08, cl.G_MARKING)
        # Cross streets with sidewalks and zebra crossings where the main sidewalks cross.
        jh = self._junction_half()
        for xj in self.junctions:
            for side in (-1.0, 1.0):
                lo, hi = sorted((side * self.road_edge, side * big))
                g.paint(
                    xj - jh - cfg.sidewalk_width,
                    xj + jh + cfg.sidewalk_width,
                    lo,
                    hi,
                    cl.G_SIDEWALK,
                )
                g.paint(xj - jh, xj + jh, lo, hi, cl.G_ROAD)
                for y0 in np.arange(self.curb, self.lot, 1.0):
                    zlo, zhi = sorted((side * (y0 + 0.1), side * (y0 + 0.6)))
                    g.paint(xj - jh + 0.3, xj + jh - 0.3, zlo, zhi, cl.G_MARKING)
                # Keep the main road open across the junction.
                g.paint(xj - jh, xj + jh, -self.road_edge, self.road_edge, cl.G_ROAD)

    # ------------------------------------------------------------------ stuff
    def _positions(
        self, density: float, lo: float, hi: float, min_gap: float, pad: float | None
    ) -> F64:
        """Sorted x positions along [lo, hi): Poisson count (``density`` per 100 m), gaps
        above ``min_gap``, none within ``pad`` m of a cross street (``None``: anywhere)."""
        count = self.rng.poisson(density * (hi - lo) / 100.0)
        xs = np.sort(self.rng.uniform(lo, hi, count))
        keep = np.ones(len(xs), dtype=bool)
        keep[1:] = np.diff(xs) > min_gap
        xs = xs[keep]
        return xs if pad is None else xs[~self.in_junction(xs, pad)]

    def tree(self, x: float, y: float, z: float, crown_min: float) -> None:
        r = self.rng
        trunk_r = r.uniform(0.12, 0.28)
        crown_bottom = z + r.uniform(crown_min, crown_min + 1.5)
        cr, cv = r.uniform(1.4, 3.0), r.uniform(1.2, 2.4)
        top = crown_bottom + cv
        self.static.add(
            CYLINDER, (x, y, (z + top) / 2), (trunk_r, trunk_r, (top - z) / 2), 0.0, cl.TRUNK
        )
        self.static.add(ELLIPSOID, (x, y, top), (cr, cr, cv), 0.0, cl.VEGETATION)

    def street_furniture(self) -> None:
        cfg, r = self.cfg, self.rng
        for side in (-1.0, 1.0):
            h = cfg.curb_height
            for x in self._positions(
                cfg.tree_density, self.x_lo, self.x_hi, 4.0, cfg.sidewalk_width + 1
            ):
                y = side * (self.curb + min(0.8, 0.4 * cfg.sidewalk_width))
                self.ground.paint(x - 0.6, x + 0.6, y - 0.6, y + 0.6, cl.G_TERRAIN)
                # Street-tree crowns start high so trucks pass under them.
                self.tree(float(x), y, h, 4.0)
            for x in self._positions(cfg.pole_density, self.x_lo, self.x_hi, 3.0, 0.5):
                x = float(x + 1.5)  # off the tree positions' grid
                y = side * (self.curb + 0.3)
                sign = r.random() < cfg.sign_fraction
                height = r.uniform(2.6, 3.4) if sign and r.random() < 0.5 else r.uniform(4.5, 9.0)
                rad = r.uniform(0.04, 0.07) if height < 4 else r.uniform(0.07, 0.14)
                self.static.add(
                    CYLINDER, (x, y, h + height / 2), (rad, rad, height / 2), 0.0, cl.POLE
                )
                if sign:
                    zs = h + min(height - 0.4, r.uniform(2.2, 3.0))
                    s = r.uniform(0.3, 0.45)
                    self.static.add(BOX, (x, y, zs), (0.025, s, s), 0.0, cl.TRAFFIC_SIGN)

        # Low shrubs on the grass verges: foliage next to grass, near the road.
        for side, x0, x1 in self.verges:
            for x in self._positions(cfg.tree_density * 1.5, x0 + 1, x1 - 1, 3.0, 0.0):
                br = r.uniform(0.3, 0.8)
                y = side * (self.road_edge + cfg.parking_width / 2)
                h = min(br, cfg.parking_width / 2 - 0.1)
                self.static.add(
                    ELLIPSOID,
                    (float(x), y, cfg.terrain_height + 0.5 * br),
                    (h, h, br),
                    0.0,
                    cl.VEGETATION,
                )

    def lots(self) -> None:
        cfg, r = self.cfg, self.rng
        for side in (-1.0, 1.0):
            x = self.x_lo
            while x < self.x_hi:
                length = r.uniform(10, 35)
                x_end = x + length
                mid = np.array([x + 0.5 * length])
                if not self.in_junction(mid, cfg.sidewalk_width + 0.5 * length)[0]:
                    if r.random() < cfg.building_fraction:
                        self.building(side, x, x_end, r.uniform(0, 6))
                    else:
                        self.garden(side, x, x_end)
                x = x_end + r.uniform(0, 4)

    def building(self, side: float, x0: float, x1: float, setback: float) -> None:
        r = self.rng
        gap = r.uniform(0.3, 2.0)
        depth, height = r.uniform(8, 16), r.uniform(4, 20)
        cx, hl = (x0 + x1) / 2, max((x1 - x0) / 2 - gap, 1.0)
        # A straight box on a bend: keep its corners off the sidewalk (sagitta k hl^2 / 2).
        bend = abs(self.street.curvature) * hl * hl / 2
        y = side * (self.lot + setback + bend + depth / 2)
        self.static.add(BOX, (cx, y, height / 2), (hl, depth / 2, height / 2), 0.0, cl.BUILDING)
        if 2.0 < setback < 10.0 and r.random() < 0.7:
            self.bushes(side, x0, x1, 0.4, setback - 0.4, int(r.integers(1, 4)))

    def bushes(self, side: float, x0: float, x1: float, y0: float, y1: float, n: int) -> None:
        """``n`` bushes on grass between ``y0`` and ``y1`` m beyond the sidewalk."""
        r, z = self.rng, self.cfg.terrain_height
        for _ in range(n):
            br, bv = r.uniform(0.4, 1.4), r.uniform(0.4, 1.1)
            bx = r.uniform(x0 + br, max(x1 - br, x0 + br + 0.1))
            depth = max(y1 - y0 - 2 * br, 0.0)
            by = side * (self.lot + y0 + br + r.uniform(0, depth))
            self.static.add(ELLIPSOID, (bx, by, z + 0.6 * bv), (br, br, bv), 0.0, cl.VEGETATION)

    def garden(self, side: float, x0: float, x1: float) -> None:
        cfg, r = self.cfg, self.rng
        z = cfg.terrain_height
        edge = r.random()
        # Fences and hedges come in <= 5 m segments so they follow a bend.
        pieces = max(int(np.ceil((x1 - x0 - 0.6) / 5.0)), 1)
        seg = (x1 - x0 - 0.6) / pieces
        mids = x0 + 0.3 + seg * (np.arange(pieces) + 0.5)
        if edge < 0.5:
            fh = r.uniform(0.8, 1.8)
            y = side * (self.lot + 0.3)
            for xm in mids:
                self.static.add(BOX, (xm, y, fh / 2), (seg / 2, 0.03, fh / 2), 0.0, cl.FENCE)
        elif edge < 0.85:
            # A hedge: box-shaped foliage along the sidewalk.
            hh, hd = r.uniform(0.8, 1.8), r.uniform(0.6, 1.2)
            y = side * (self.lot + 0.2 + hd / 2)
            for xm in mids:
                self.static.add(
                    BOX, (xm, y, z + hh / 2), (seg / 2, hd / 2, hh / 2), 0.0, cl.VEGETATION
                )
        self.bushes(side, x0, x1, 1.5, 9.0, int(r.integers(3, 9)))
        for _ in range(r.integers(0, 3)):
            tx = r.uniform(x0 + 1, max(x1 - 1, x0 + 1.1))
            self.tree(tx, side * (self.lot + r.uniform(3, 9)), z, 1.5)
        if r.random() < 0.5:
            self.building(side, x0, x1, r.uniform(12, 25))

    # ------------------------------------------------------------------ things
    def thing(
        self,
        base: int,
        size: tuple[float, float, float],
        x: float,
        y: float,
        z: float,
        yaw: float,
        speed: float,
    ) -> int:
        """Register a thing (box), return its instance id; its shapes follow via ``part``."""
        label = cl.MOVING_ID[base] if speed > 0 and self.cfg.moving_labels else base
        self.things.append((label, base, *size, x, y, z, yaw, speed))
        return len(self.things)

    def part(
        self,
        inst: int,
        kind: int,
        center: tuple[float, float, float],
        half: tuple[float, float, float],
    ) -> None:
        label = self.things[inst - 1][0]
        self.parts.add(kind, center, half, 0.0, label, inst)
        self.owner.append(inst - 1)

    def vehicle_kind(self, moving_lane: bool) -> str:
        """``car``, ``van``, ``truck`` or ``bus`` (buses only in moving lanes); a knob at 0
        draws nothing, so worlds without vans or buses keep their random streams."""
        cfg, r = self.cfg, self.rng
        if moving_lane and cfg.bus_fraction > 0 and r.random() < cfg.bus_fraction:
            return "bus"
        if r.random() < cfg.truck_fraction:
            return "truck"
        if cfg.van_fraction > 0 and r.random() < cfg.van_fraction:
            return "van"
        return "car"

    def vehicle_size(self, kind: str) -> tuple[float, ...]:
        """Length, width, height and (cars, vans) body height of a new vehicle, m; cars with
        ``shape_variants`` add the cabin's half length and rear shift (shares of the length):
        sedan, hatchback or SUV."""
        r = self.rng
        if kind == "truck":
            return r.uniform(6.0, 9.5), r.uniform(2.3, 2.55), r.uniform(2.8, 3.6), 0.0
        if kind == "bus":
            return r.uniform(10.5, 12.5), r.uniform(2.45, 2.55), r.uniform(2.9, 3.3), 0.0
        if kind == "van":
            h = r.uniform(1.9, 2.4)
            return r.uniform(4.7, 5.6), r.uniform(1.9, 2.05), h, 0.55 * h
        if not self.cfg.shape_variants:
            return (
                r.uniform(3.7, 4.9),
                r.uniform(1.65, 1.95),
                r.uniform(1.4, 1.7),
                r.uniform(0.8, 0.95),
            )
        style = int(r.integers(0, 3))  # sedan, hatchback, SUV
        length = r.uniform(*((4.2, 4.9), (3.6, 4.3), (4.3, 4.9))[style])
        width = r.uniform(1.65, 1.95)
        h = r.uniform(*((1.35, 1.55), (1.4, 1.6), (1.6, 1.85))[style])
        hb = r.uniform(*((0.78, 0.9), (0.8, 0.92), (0.95, 1.1))[style])
        cabin, shift = ((0.26, 0.06), (0.3, 0.14), (0.34, 0.1))[style]
        return length, width, h, hb, cabin, shift

    def vehicle(
        self,
        x: float,
        y: float,
        z: float,
        yaw: float,
        speed: float,
        kind: str,
        size: tuple[float, ...] | None = None,
    ) -> float:
        """Place a car or van (body + cabin), truck (cab + cargo box) or bus (one box) with
        its box centre at x, y and bottom at z; ``size`` from :meth:`vehicle_size` (drawn
        when None). Returns the length."""
        length, w, h, hb, *cabin = size or self.vehicle_size(kind)
        if kind == "truck":
            inst = self.thing(cl.TRUCK, (length, w, h), x, y, z, yaw, speed)
            self.part(inst, BOX, (length / 2 - 1.0, 0.0, z + 0.4 * h), (1.0, w / 2 - 0.05, 0.4 * h))
            cargo = (length - 2.2) / 2
            self.part(inst, BOX, (-length / 2 + cargo, 0.0, z + h / 2), (cargo, w / 2, h / 2))
        elif kind == "bus":
            inst = self.thing(cl.BUS, (length, w, h), x, y, z, yaw, speed)
            self.part(
                inst, BOX, (0.0, 0.0, z + 0.2 + (h - 0.2) / 2), (length / 2, w / 2, (h - 0.2) / 2)
            )
        elif kind == "van":
            inst = self.thing(cl.CAR, (length, w, h), x, y, z, yaw, speed)
            self.part(inst, BOX, (0.0, 0.0, z + hb / 2), (length / 2, w / 2, hb / 2))
            top = (length - 0.9) / 2
            self.part(
                inst,
                BOX,
                (-length / 2 + top, 0.0, z + (hb + h) / 2),
                (top, w / 2 - 0.03, (h - hb) / 2),
            )
        else:
            half_cabin, shift = cabin if cabin else (0.28, 0.08)
            inst = self.thing(cl.CAR, (length, w, h), x, y, z, yaw, speed)
            self.part(inst, BOX, (0.0, 0.0, z + hb / 2), (length / 2, w / 2, hb / 2))
            self.part(
                inst,
                BOX,
                (-shift * length, 0.0, z + (hb + h) / 2),
                (half_cabin * length, w / 2 - 0.08, (h - hb) / 2),
            )
        return length

    def cyclist(self, x: float, y: float, z: float, yaw: float, speed: float) -> None:
        if self.cfg.shape_variants:
            self._rider(x, y, z, yaw, speed)
            return
        s = self.rng.uniform(0.95, 1.08)
        inst = self.thing(cl.BICYCLIST, (1.8, 0.6, 1.8 * s), x, y, z, yaw, speed)
        self.part(inst, BOX, (0.0, 0.0, z + 0.5 * s), (0.85, 0.07, 0.5 * s))
        self.part(inst, CYLINDER, (-0.1, 0.0, z + 1.325 * s), (0.2, 0.2, 0.475 * s))

    def _rider(self, x: float, y: float, z: float, yaw: float, speed: float) -> None:
        """A bicycle with an upright or a leaning rider (torso, head), size x 0.85-1.1."""
        r = self.rng
        s = r.uniform(0.85, 1.1)
        leaning = r.random() < 0.5
        height = (1.68 if leaning else 1.9) * s
        inst = self.thing(cl.BICYCLIST, (1.8 * s, 0.6, height), x, y, z, yaw, speed)
        self.part(inst, BOX, (0.0, 0.0, z + 0.5 * s), (0.85 * s, 0.07, 0.5 * s))
        if leaning:
            self.part(inst, CYLINDER, (0.15 * s, 0.0, z + 1.2 * s), (0.2, 0.2, 0.3 * s))
            self.part(inst, ELLIPSOID, (0.35 * s, 0.0, z + 1.5 * s), (0.11, 0.11, 0.12 * s))
        else:
            self.part(inst, CYLINDER, (-0.15 * s, 0.0, z + 1.3 * s), (0.19, 0.19, 0.33 * s))
            self.part(inst, ELLIPSOID, (-0.12 * s, 0.0, z + 1.72 * s), (0.11, 0.11, 0.12 * s))

    def pedestrian(self, x: float, y: float, z: float, yaw: float, speed: float) -> None:
        if self.cfg.shape_variants:
            self._person(x, y, z, yaw, speed)
            return
        rad, h = self.rng.uniform(0.2, 0.3), self.rng.uniform(1.55, 1.9)
        inst = self.thing(cl.PERSON, (2 * rad, 2 * rad, h), x, y, z, yaw, speed)
        self.part(inst, CYLINDER, (0.0, 0.0, z + h / 2), (rad, rad, h / 2))

    def _person(self, x: float, y: float, z: float, yaw: float, speed: float) -> None:
        """Legs (apart when walking), torso and head; an adult 1.55-1.95 m or a child
        0.95-1.4 m tall (``child_fraction``)."""
        cfg, r = self.cfg, self.rng
        child = cfg.child_fraction > 0 and r.random() < cfg.child_fraction
        h = r.uniform(0.95, 1.4) if child else r.uniform(1.55, 1.95)
        k = h / 1.75
        torso = r.uniform(0.16, 0.23) * k
        leg, hip = 0.065 * k, 0.09 * k
        stride = r.uniform(0.12, 0.25) * k if speed > 0 else 0.0
        half_l = max(torso, stride + leg)
        half_w = max(torso, hip + leg)
        inst = self.thing(cl.PERSON, (2 * half_l, 2 * half_w, h), x, y, z, yaw, speed)
        leg_h = 0.47 * h
        for side in (-1.0, 1.0):
            self.part(
                inst, CYLINDER, (side * stride, side * hip, z + leg_h / 2), (leg, leg, leg_h / 2)
            )
        self.part(inst, CYLINDER, (0.0, 0.0, z + 0.65 * h), (torso, torso, 0.18 * h))
        self.part(inst, ELLIPSOID, (0.0, 0.0, z + 0.9 * h), (0.1 * k, 0.1 * k, 0.12 * k))

    def two_wheeler(self, base: int, x: float, y: float, z: float, yaw: float) -> None:
        length, w, h = (1.7, 0.14, 1.0) if base == cl.BICYCLE else (2.0, 0.7, 1.15)
        self.things.append((base, base, length, w, h, x, y, z, yaw, 0.0))
        inst = len(self.things)
        self.part(inst, BOX, (0.0, 0.0, z + h / 2), (length / 2, w / 2, h / 2))

    def parked(self) -> None:
        cfg, r, g = self.cfg, self.rng, self.ground
        if cfg.parking_width <= 0:
            return
        spacing = 100.0 / max(cfg.parked_car_density, 1e-6)
        for side in (-1.0, 1.0):
            y = side * (self.road_edge + cfg.parking_width / 2)
            yaw = 0.0 if side < 0 else np.pi
            x = self.x_lo + r.uniform(0, spacing)
            while x < self.x_hi and cfg.parked_car_density > 0:
                kind = self.vehicle_kind(moving_lane=False)
                size = self.vehicle_size(kind)
                length = size[0]
                # Park only where the whole car is on the parking strip.
                code = g.lookup(np.array([x, x + length]), np.array([y, y]))
                if (code == cl.G_PARKING).all():
                    self.vehicle(x + length / 2, y, cfg.parking_height, yaw, 0.0, kind, size)
                x += length + r.uniform(0.6, max(2 * (spacing - length), 1.0))
            # Rare classes: motorcycles in parking gaps, bicycles along the lot edge.
            for xm in self._positions(cfg.rare_object_density / 2, self.x_lo, self.x_hi, 5.0, 2.0):
                if r.random() < 0.5:
                    self.two_wheeler(
                        cl.BICYCLE, float(xm), side * (self.lot - 0.3), cfg.curb_height, 0.0
                    )
                else:
                    gap_x = float(xm)
                    if self._parking_free(gap_x, y, 1.2):
                        self.two_wheeler(cl.MOTORCYCLE, gap_x, y, cfg.parking_height, yaw)

    def _parking_free(self, x: float, y: float, half: float) -> bool:
        for t in self.things:
            if abs(t[6] - y) < 1.5 and abs(t[5] - x) < t[2] / 2 + half:
                return False
        code = self.ground.lookup(np.array([x - half, x + half]), np.array([y, y]))
        return bool((code == cl.G_PARKING).all())

    def traffic(self) -> None:
        """Moving and stopped vehicles in every lane but the ego's, cyclists, pedestrians."""
        cfg, r = self.cfg, self.rng
        travel = 15.0 * self.duration + 30
        lo, hi = self.x_lo - travel, self.x_hi + travel
        for side in (-1.0, 1.0):
            yaw = 0.0 if side < 0 else np.pi
            for k in range(cfg.lanes_per_direction):
                if side < 0 and k == cfg.lanes_per_direction - 1:
                    continue  # the ego's lane
                y = side * (k + 0.5) * cfg.lane_width
                stopped = r.random() < cfg.stopped_car_fraction
                speed = 0.0 if stopped else r.uniform(6, 14)
                spacing = 100.0 / max(cfg.moving_car_density, 1e-6)
                x = lo + r.uniform(0, spacing)
                while x < hi and cfg.moving_car_density > 0:
                    length = self.vehicle(x, y, 0.0, yaw, speed, self.vehicle_kind(True))
                    x += length + r.uniform(4.0, max(2 * spacing, 8.0))
            if cfg.bike_lane_width > 0 and cfg.cyclist_density > 0:
                y = side * (self.lanes_edge + cfg.bike_lane_width / 2)
                speed = r.uniform(3, 7)
                spacing = 100.0 / cfg.cyclist_density
                x = lo + r.uniform(0, spacing)
                while x < hi:
                    self.cyclist(x, y, 0.0, yaw, speed)
                    x += 2.0 + r.uniform(1.0, 2 * spacing)
            self.walkers(side, lo, hi)

    def walkers(self, side: float, lo: float, hi: float) -> None:
        """Pedestrians in walking lanes 0.7 m apart; one speed and direction per lane (0 for
        a lane of people standing), at least 1 m apart, so nobody walks through anybody."""
        cfg, r = self.cfg, self.rng
        band_lo = self.curb + min(1.45, 0.5 * cfg.sidewalk_width)
        band_hi = max(self.lot - 0.7, band_lo)
        slots = band_lo + 0.7 * np.arange(int((band_hi - band_lo) / 0.7) + 1)
        for y in slots:
            standing = r.random() < cfg.standing_fraction
            speed = 0.0 if standing else r.uniform(0.8, 1.8)
            direction = 0.0 if r.random() < 0.5 else np.pi
            # Standing people stay off the cross streets; walkers cross them.
            x_lo, x_hi = (self.x_lo, self.x_hi) if standing else (lo, hi)
            density = cfg.pedestrian_density / len(slots)
            pad = 0.5 if standing else None
            for x in self._positions(density, x_lo, x_hi, 1.0, pad):
                self.pedestrian(float(x), side * float(y), cfg.curb_height, direction, speed)

    def _ego_world(self) -> F64:
        """(F, 3) world x, y, yaw of the LiDAR from its street coordinates."""
        s_, n_ = self.ego[:, 0], self.ego[:, 1]
        x, y = self.street.to_world(s_, n_)
        return np.stack([x, y, self.ego[:, 2] + self.street.heading(s_)], axis=1)

    def build(self) -> Scene:
        self.paint_ground()
        self.street_furniture()
        self.lots()
        self.parked()
        self.traffic()
        t = self.things
        if len(t) > 0xFFFF:
            raise ValueError(
                f"{len(t)} objects exceed the 16-bit instance id range; shorten the drive"
            )
        arr = np.array([row[2:] for row in t], dtype=np.float64).reshape(-1, 8)
        table = cl.object_reflectivity(self.cfg, self.materials)
        things = Things(
            label=np.array([row[0] for row in t], dtype=np.uint32),
            base=np.array([row[1] for row in t], dtype=np.uint32),
            instance=np.arange(1, len(t) + 1, dtype=np.uint32),
            size=arr[:, 0:3].copy(),
            start=arr[:, 3:6].copy(),
            yaw=arr[:, 6].copy(),
            speed=arr[:, 7].copy(),
        )
        return Scene(
            ground=self.ground,
            static=self.street.place(self.static.build(table)),
            things=things,
            parts=self.parts.build(table),
            owner=np.array(self.owner, dtype=np.int64),
            ego=self._ego_world(),
            street=self.street,
            config=self.cfg,
            materials=self.materials,
        )


def build_scene(cfg: SynthConfig, rng: np.random.Generator, frames: int) -> Scene:
    """Draw one street and the ego drive of ``frames`` scans from ``rng``; a ``diverse``
    ``cfg`` first draws the drive's own config (:func:`models.synth.variation.draw_drive`),
    then its material factors, from the same ``rng``."""
    drive = draw_drive(cfg, rng)
    street = _Street(drive, rng, frames, cl.material_factors(drive, rng))
    return street.build()
