"""City generation: blocks of tall buildings, thin walls and villas between roads, from one seed.

The city is data (axis-aligned boxes with colours); `world.scene` turns it into PyBullet bodies and
`world.motion` checks UAV paths against it. Coordinates: x east (the cameras' forward), y north, z up.
"""

from __future__ import annotations

import colorsys
import dataclasses
import functools
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from world.config import WorldConfig

KINDS = ("tall", "wall", "villa")


@dataclass(frozen=True)
class City:
    """Axis-aligned buildings of one city plus the ground truth the world needs around them."""

    box_min: np.ndarray
    """(M, 3) lower corners of the buildings."""
    box_max: np.ndarray
    """(M, 3) upper corners of the buildings."""
    colours: np.ndarray
    """(M, 3) RGB colours in 0..1, distinct per building so that a view tells where it was taken."""
    kinds: tuple[str, ...]
    """Kind of each building: 'tall' (above the ceiling), 'wall' (thin and tall) or 'villa' (low)."""
    size_m: tuple[float, float]
    """City extent along x and y."""
    ceiling_m: float
    """Highest altitude a UAV's centre may reach."""
    target_zone: tuple[float, float, float, float]
    """Green zone (x_min, y_min, x_max, y_max) in which the target moves."""
    footprints: tuple[np.ndarray, ...] = ()
    """Each building's footprint polygon ((K, 2) corners) where the buildings are prisms (real districts);
    empty where they are the boxes themselves. ``box_min``/``box_max`` are then the prisms' bounding boxes."""
    start_region: tuple[float, float, float, float] | None = None
    """This city's take-off strip (x_min, y_min, x_max, y_max), where it has its own; None: the config's."""
    building_ids: tuple[int, ...] = ()
    """Where the buildings come from a map: each one's id there (OpenStreetMap way or relation id)."""
    plan: Any = field(default=None, compare=False)
    """What a generator knows of its plan (streets, blocks), for planners; None for real districts and boxes."""
    source: str = ""
    """Where the city comes from, in words (the generator, or the map file and window)."""

    @property
    def n_buildings(self) -> int:
        return len(self.kinds)

    @functools.cached_property
    def prisms(self):  # -> world.prisms.Prisms | None
        """The buildings as prisms for exact contact tests, or None where they are boxes."""
        if not self.footprints:
            return None
        from world.prisms import Prisms

        return Prisms.from_footprints(self.footprints, self.box_max[:, 2])

    @staticmethod
    def from_boxes(
        boxes: list[tuple[tuple[float, float, float], tuple[float, float, float]]],
        config: WorldConfig,
        kinds: list[str] | None = None,
    ) -> City:
        """A city made of the given (min corner, max corner) boxes, for tests and hand-made maps."""
        lo = np.array([b[0] for b in boxes], dtype=np.float64).reshape(-1, 3)
        hi = np.array([b[1] for b in boxes], dtype=np.float64).reshape(-1, 3)
        if np.any(hi <= lo):
            raise ValueError("every box needs max corner > min corner on all three axes")
        kinds = kinds or ["tall" if h > config.ceiling_m else "villa" for h in hi[:, 2]]
        rng = np.random.default_rng(config.city_seed)
        return City(
            box_min=lo,
            box_max=hi,
            colours=_distinct_colours(len(lo), rng),
            kinds=tuple(kinds),
            size_m=(float(config.city_size_m[0]), float(config.city_size_m[1])),
            ceiling_m=float(config.ceiling_m),
            target_zone=tuple(float(v) for v in config.target_zone),
        )


def generate_city(config: WorldConfig) -> City:
    """The city of a config: the same `city_seed` always gives the same buildings and colours."""
    rng = np.random.default_rng(config.city_seed)
    sx, sy = (float(v) for v in config.city_size_m)
    if config.layout == "wall":
        return _wall_field(config, rng)
    if config.layout == "osm":
        return _district(config)
    if config.layout == "plan":
        from world.plans import generate_plan
        return generate_plan(config)
    if config.layout == "mix":
        return _mixed(config)
    boxes: list[tuple[list[float], list[float], str]] = []
    columns, rows = block_origins(config)
    for x0 in columns:
        for y0 in rows:
            boxes.extend(fill_block(x0, y0, config, rng))
    lo, hi = corners(boxes)
    return City(
        box_min=lo,
        box_max=hi,
        colours=_distinct_colours(len(boxes), rng),
        kinds=tuple(b[2] for b in boxes),
        size_m=(sx, sy),
        ceiling_m=float(config.ceiling_m),
        target_zone=tuple(float(v) for v in config.target_zone),
    )


def mixed_scenario(config: WorldConfig) -> WorldConfig:
    """The config of the scenario whose city seed ``config.city_seed`` of a ``mix`` is (``WorldConfig.mix``)."""
    from world.config import MIX_SHARED, load_scenario

    name = config.mix[config.city_seed % len(config.mix)]
    sub = load_scenario(name)
    if sub.layout == "mix":
        raise ValueError(f"scenario {config.scenario!r} mixes {name!r}, itself a mix: name the scenarios it mixes")
    differ = [f"{field} {getattr(sub, field)!r} there, {getattr(config, field)!r} here" for field in MIX_SHARED
              if _normal(getattr(sub, field)) != _normal(getattr(config, field))]
    if differ:
        raise ValueError(f"scenario {config.scenario!r} mixes {name!r}, which differs from it: {'; '.join(differ)}")
    sx, sy = sub.city_size_m
    if sx > config.city_size_m[0] or sy > config.city_size_m[1]:
        raise ValueError(f"scenario {config.scenario!r} mixes {name!r}, whose cities ({sx:g} m x {sy:g} m) are larger "
                         f"than its city_size_m {tuple(config.city_size_m)!r}")
    return dataclasses.replace(sub, city_seed=config.city_seed, city_seeds="")


def _normal(value):
    return tuple(_normal(v) for v in value) if isinstance(value, (list, tuple)) else value


def _mixed(config: WorldConfig) -> City:
    """The city of seed ``config.city_seed`` in a ``mix``: its own scenario's city, with that scenario's start
    region where the city draws none."""
    sub = mixed_scenario(config)
    city = generate_city(sub)
    region = city.start_region or (tuple(float(v) for v in sub.start_region) if sub.start_region else None)
    if region is None:
        raise ValueError(f"scenario {config.scenario!r} mixes {sub.scenario!r}, which has no start_region: its UAVs "
                         "would take off at fixed starts in every city")
    return dataclasses.replace(city, start_region=region, source=f"{sub.scenario}: {city.source or sub.layout}")


def _district(config: WorldConfig) -> City:
    """A real district (``world.osm``): the footprints of the map's buildings in the window of the city seed."""
    from world.osm import district

    found = district(config)
    rings = tuple(found.rings)
    heights = np.asarray(found.heights, dtype=np.float64)
    lo = np.array([[*r.min(axis=0), 0.0] for r in rings])
    hi = np.array([[*r.max(axis=0), h] for r, h in zip(rings, heights, strict=True)])
    rng = np.random.default_rng(config.city_seed)
    return City(
        box_min=lo,
        box_max=hi,
        colours=_distinct_colours(len(rings), rng),
        kinds=tuple("tall" if h + config.uav_radius_m + config.step_vertical_m > config.ceiling_m else "villa"
                    for h in heights),
        size_m=(float(config.city_size_m[0]), float(config.city_size_m[1])),
        ceiling_m=float(config.ceiling_m),
        target_zone=found.target_zone,
        footprints=rings,
        start_region=tuple(float(v) for v in config.start_region) or None,
        building_ids=tuple(found.ids),
        plan={"reach": found.reach, "origin": found.origin, "split": found.split, "draws": found.draws,
              "tile": found.tile},
        source=f"{config.osm_file or 'bundled extract'}: {found.split} window at "
               f"({found.origin[0]:.0f}, {found.origin[1]:.0f}) m",
    )


def block_origins(config: WorldConfig) -> tuple[list[float], list[float]]:
    """The x of each column and the y of each row of the ``blocks`` layout's blocks (their south-west corners):
    the same in every city of a config, whatever its seed; the streets run between them."""
    pitch = config.block_m + config.road_m
    columns, rows = [], []
    x0 = config.blocks_x_m[0]
    while x0 + config.block_m <= config.blocks_x_m[1] + 1e-9:
        columns.append(x0)
        x0 += pitch
    y0 = config.road_m
    while y0 + config.block_m <= float(config.city_size_m[1]) - config.road_m + 1e-9:
        rows.append(y0)
        y0 += pitch
    return columns, rows


def _wall_field(config: WorldConfig, rng: np.random.Generator) -> City:
    """An open field crossed from edge to edge by one tall wall (along y) with one opening in it."""
    sx, sy = (float(v) for v in config.city_size_m)
    x = float(rng.uniform(*config.blocks_x_m))
    width = float(rng.uniform(*config.gap_m))
    margin = 1.0  # the opening keeps a piece of wall on both sides
    centre = float(rng.uniform(width / 2 + margin, sy - width / 2 - margin))
    height = float(rng.uniform(*config.tall_height_m))
    t = config.thin_wall_m
    lo = np.array([[x, 0.0, 0.0], [x, centre + width / 2, 0.0]])
    hi = np.array([[x + t, centre - width / 2, height], [x + t, sy, height]])
    return City(
        box_min=lo,
        box_max=hi,
        colours=_distinct_colours(2, rng),
        kinds=("wall", "wall"),
        size_m=(sx, sy),
        ceiling_m=float(config.ceiling_m),
        target_zone=tuple(float(v) for v in config.target_zone),
    )


def fill_block(x0: float, y0: float, cfg: WorldConfig, rng: np.random.Generator) -> list:
    """One block's buildings: tall ones with probability ``tall_fraction``, else villas."""
    if rng.random() < cfg.tall_fraction:
        return _tall_block(x0, y0, cfg, rng)
    return _villa_block(x0, y0, cfg, rng)


def corners(boxes: list) -> tuple[np.ndarray, np.ndarray]:
    """(M, 3) lower and upper corners of (lo, hi, kind) boxes."""
    lo = np.array([b[0] for b in boxes], dtype=np.float64).reshape(-1, 3)
    hi = np.array([b[1] for b in boxes], dtype=np.float64).reshape(-1, 3)
    return lo, hi


def _tall_block(x0: float, y0: float, cfg: WorldConfig, rng: np.random.Generator) -> list:
    """A block of tall buildings: one, two or three split by narrow gaps, or a building beside a thin wall."""
    b = cfg.block_m
    layout = rng.choice(["single", "split2", "split3", "wall"], p=[0.15, 0.4, 0.25, 0.2])
    along_x = bool(rng.random() < 0.5)

    def height() -> float:
        return float(rng.uniform(*cfg.tall_height_m))

    def box(a0: float, a1: float, kind: str = "tall") -> tuple[list[float], list[float], str]:
        # a0..a1 is the extent along the split axis; the other axis spans the whole block.
        if along_x:
            return [x0 + a0, y0, 0.0], [x0 + a1, y0 + b, height()], kind
        return [x0, y0 + a0, 0.0], [x0 + b, y0 + a1, height()], kind

    if layout == "single":
        return [box(0.0, b)]
    if layout == "split2":
        gap = float(rng.uniform(*cfg.gap_m))
        cut = float(rng.uniform(0.35, 0.65)) * (b - gap)
        return [box(0.0, cut), box(cut + gap, b)]
    if layout == "split3":
        gaps = rng.uniform(*cfg.gap_m, size=2)
        width = (b - gaps.sum()) / 3.0
        first_end = width
        second_start = first_end + gaps[0]
        second_end = second_start + width
        return [box(0.0, first_end), box(second_start, second_end), box(second_end + gaps[1], b)]
    lane = float(rng.uniform(6.0, 9.0))  # wide enough to fly between the building and its wall
    wall_at = b - cfg.thin_wall_m
    return [box(0.0, wall_at - lane), box(wall_at, b, "wall")]


def _villa_block(x0: float, y0: float, cfg: WorldConfig, rng: np.random.Generator) -> list:
    """A block of four low villas in its quadrants, each with a garden around it."""
    half = cfg.block_m / 2.0
    out = []
    for qx in (0, 1):
        for qy in (0, 1):
            w, d = rng.uniform(0.5, 0.8, size=2) * half
            ox = x0 + qx * half + rng.uniform(0.5, half - w - 0.5)
            oy = y0 + qy * half + rng.uniform(0.5, half - d - 0.5)
            h = float(rng.uniform(*cfg.villa_height_m))
            out.append(([ox, oy, 0.0], [ox + w, oy + d, h], "villa"))
    return out


def _distinct_colours(n: int, rng: np.random.Generator) -> np.ndarray:
    """n colours with evenly spread hues (in shuffled order), avoiding the target zone's green and the beacon's red."""
    if n == 0:
        return np.zeros((0, 3))
    allowed = [(0.06, 0.20), (0.47, 0.93)]
    span = sum(hi - lo for lo, hi in allowed)
    hues = []
    for u in (np.arange(n) + rng.uniform(0, 1)) / n:
        pos = u * span
        for lo, hi in allowed:
            if pos <= hi - lo:
                hues.append(lo + pos)
                break
            pos -= hi - lo
    hues = np.array(hues)[rng.permutation(n)]
    sats = rng.uniform(0.35, 0.9, size=n)
    vals = rng.uniform(0.5, 0.95, size=n)
    return np.array([colorsys.hsv_to_rgb(h, s, v) for h, s, v in zip(hues, sats, vals, strict=True)])
