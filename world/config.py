"""World configuration: one frozen dataclass, loaded from a scenario TOML file, validated on construction."""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

RENDERERS = ("tiny", "egl")
LAYOUTS = ("blocks", "wall", "osm", "plan", "mix")


@dataclass(frozen=True)
class WorldConfig:
    """Everything that defines a world: the city, the UAVs, the target, the camera and the reward."""

    scenario: str = "s1"
    """Scenario name, for logs and file names."""
    description: str = ""
    """One line saying what the scenario asks of the swarm."""
    city_seed: int = 7
    """Seed of the city layout: the same seed gives the same city, whatever the episode seed."""
    city_seeds: str = ""
    """A pool of cities instead of the one of ``city_seed``: ``"1000-1015"``, ``"3,9,12"`` or ``"fresh"`` (a new
    city every episode). Each episode draws its city from its own seed (``world.pools``); empty: no pool."""
    city_size_m: tuple[float, float] = (200.0, 200.0)
    """City extent along x (east, the cameras' forward) and y (north); leaving it ends a UAV."""
    layout: str = "blocks"
    """``blocks``: city blocks between roads (the paper's city); ``wall``: an open field crossed by one tall wall
    with one opening, both placed by the city seed (wall in ``blocks_x_m``, opening ``gap_m`` wide); ``osm``: a real
    district (``world.osm``); ``plan``: a city of its own plan (``world.plans``): extent, block size, road width and
    an irregular grid drawn by the city seed in the ``plan_*`` ranges; it needs ``start_region`` and
    ``target_region``."""
    mix: tuple[str, ...] = ()
    """With ``layout = "mix"``: the scenarios whose cities take turns, city seed ``k`` giving the city of seed
    ``k`` of scenario ``mix[k % len(mix)]`` (its plan, extent, target zone and start region; a district's or a
    plan's split is the seed's own: seeds 0-999 are held out in every scenario). They share this scenario's
    camera, UAVs and moves (``MIX_SHARED``); ``city_size_m`` here is the largest extent a city may have."""
    osm_file: str = ""
    """With ``layout = "osm"``: the ``.osm.pbf`` file whose buildings make the districts (empty: the bundled
    central Helsinki extract, ``world/data/helsinki.osm.pbf``); see ``world.osm``."""
    storey_m: float = 3.0
    """With ``layout = "osm"``: height of one storey, for buildings tagged with ``building:levels`` only."""
    untagged_height_m: tuple[float, float] = (9.0, 30.0)
    """With ``layout = "osm"``: range of the heights drawn for buildings with neither tag."""
    target_region: tuple[float, ...] = ()
    """(x_min, y_min, x_max, y_max): each city places its target zone (``target_zone_size_m``) anywhere in free
    space in it, by its seed, instead of at ``target_zone``; empty: ``target_zone`` (``layout = "osm"`` needs it).
    With ``layout = "plan"`` it is relative to each city's drawn extent: a value below 0 is measured back from the
    east edge (x) or the north edge (y), so ``[-46, 4, -4, -4]`` is the band 4 m to 46 m from the east edge, 4 m
    clear of the south and north edges, in a city of any extent; values of 0 and above are plain coordinates.
    The blocks of a plan stop one road west of the region, which stays open ground."""
    target_zone_size_m: tuple[float, float] = (16.0, 50.0)
    """Width (east-west) and length (north-south) of a target zone placed in ``target_region``."""
    plan_extent_m: tuple[float, float] = (150.0, 300.0)
    """With ``layout = "plan"``: range of a city's extent, drawn by its seed along x and along y separately;
    ``city_size_m`` is the largest extent (it must hold this range's high on both axes)."""
    plan_block_m: tuple[float, float] = (18.0, 35.0)
    """With ``layout = "plan"``: range of the side of a city's blocks (one side per city, drawn by its seed)."""
    plan_road_m: tuple[float, float] = (7.0, 14.0)
    """With ``layout = "plan"``: range of the width of a city's roads (one width per city, drawn by its seed)."""
    plan_offset_rows: float = 0.3
    """With ``layout = "plan"``: chance that a column of blocks has its rows shifted north against the rows of the
    column west of it (each column after the first drawn alone), so that the east-west streets jog there."""
    plan_dead_ends: float = 0.05
    """With ``layout = "plan"``: chance that a street between two blocks (or a block and the city's edge) is
    blocked part-way by a tall building across it (each such piece of street drawn alone)."""
    plan_merged: float = 0.05
    """With ``layout = "plan"``: chance that a block is merged with its north or east neighbour across the road
    between them into one tall block (each block drawn alone)."""
    block_m: float = 25.0
    """Side of a city block, the space between two roads."""
    road_m: float = 10.0
    """Width of the roads between blocks."""
    blocks_x_m: tuple[float, float] = (25.0, 160.0)
    """Range along x that holds city blocks; west of it is the take-off area, east of it the target zone."""
    tall_fraction: float = 0.7
    """Share of blocks holding tall buildings (the rest hold low villas)."""
    tall_height_m: tuple[float, float] = (38.0, 70.0)
    """Height range of tall buildings; their roofs are above the ceiling, so they cannot be overflown."""
    villa_height_m: tuple[float, float] = (4.0, 9.0)
    """Height range of villas; below the ceiling, so a UAV can climb over them."""
    gap_m: tuple[float, float] = (3.0, 5.0)
    """Width range of the narrow gaps that split a tall block into buildings."""
    thin_wall_m: float = 1.0
    """Thickness of the thin buildings (walls) that some tall blocks hold."""
    ceiling_m: float = 30.0
    """Highest altitude a UAV's centre may reach; flying above it ends the UAV."""
    starts: tuple[tuple[float, float, float], ...] = ((8.0, 40.0, 10.0), (8.0, 110.0, 10.0), (8.0, 180.0, 10.0))
    """Start position (x, y, z) of each UAV; one entry per UAV."""
    start_jitter_m: float = 1.0
    """Uniform jitter added to each start position along x and y at every reset."""
    start_region: tuple[float, ...] = ()
    """(x_min, y_min, x_max, y_max): draw each UAV's start anywhere in it at every reset (at the altitude of its
    entry in ``starts``, clear of buildings, ``start_separation_m`` apart) instead of jittering ``starts``."""
    start_separation_m: float = 6.0
    """Least distance between two drawn starts (with ``start_region``)."""
    target_zone: tuple[float, float, float, float] = (172.0, 85.0, 188.0, 135.0)
    """Green target zone (x_min, y_min, x_max, y_max); the target moves inside it."""
    target_speed_mps: float = 0.8
    """Speed of the target as it moves back and forth along the zone's long side."""
    target_height_m: float = 45.0
    """Height of the target's beacon pillar, seen from afar above the villas."""
    arrival_radius_m: float = 6.0
    """A UAV arrives when its path passes within this horizontal distance of the target."""
    uav_radius_m: float = 0.7
    """Radius of the sphere a UAV occupies, for collisions with buildings, the ground and other UAVs."""
    step_horizontal_m: float = 4.0
    """Distance of one front, back, left or right move."""
    step_vertical_m: float = 1.6
    """Distance of one up or down move."""
    step_duration_s: float = 1.0
    """Simulated time of one step."""
    max_steps: int = 1000
    """Steps before the episode is truncated (time limit)."""
    reward_arrival: float = 20.0
    """Reward on arrival."""
    reward_collision: float = -20.0
    """Reward on collision or on leaving the city."""
    image_size: int = 84
    """Side of the square RGB camera frame, in pixels."""
    fov_deg: float = 90.0
    """Vertical field of view of the first-person camera."""
    renderer: str = "tiny"
    """'tiny' (PyBullet's TinyRenderer, CPU) or 'egl' (PyBullet's EGL plugin, worth it on a real GPU only)."""

    def __post_init__(self) -> None:
        _check_positive("block_m", self.block_m)
        _check_positive("road_m", self.road_m)
        _check_positive("thin_wall_m", self.thin_wall_m)
        _check_positive("ceiling_m", self.ceiling_m)
        _check_positive("target_height_m", self.target_height_m)
        _check_positive("arrival_radius_m", self.arrival_radius_m)
        _check_positive("uav_radius_m", self.uav_radius_m)
        _check_positive("step_horizontal_m", self.step_horizontal_m)
        _check_positive("step_vertical_m", self.step_vertical_m)
        _check_positive("step_duration_s", self.step_duration_s)
        _check_range("target_speed_mps", self.target_speed_mps, 0.0, 50.0)
        _check_range("start_jitter_m", self.start_jitter_m, 0.0, 10.0)
        _check_range("tall_fraction", self.tall_fraction, 0.0, 1.0)
        _check_range("fov_deg", self.fov_deg, 10.0, 170.0)
        if not isinstance(self.max_steps, int) or self.max_steps < 1:
            raise ValueError(f"max_steps={self.max_steps!r} is out of range: an integer >= 1 is allowed")
        if not isinstance(self.image_size, int) or not 16 <= self.image_size <= 1024:
            raise ValueError(f"image_size={self.image_size!r} is out of range: an integer in 16..1024 is allowed")
        if self.layout not in LAYOUTS:
            raise ValueError(f"layout={self.layout!r} is unknown: one of {', '.join(LAYOUTS)} is allowed")
        if self.renderer not in RENDERERS:
            raise ValueError(f"renderer={self.renderer!r} is unknown: one of {', '.join(RENDERERS)} is allowed")
        sx, sy = _pair("city_size_m", self.city_size_m)
        if sx <= 0 or sy <= 0:
            raise ValueError(f"city_size_m={self.city_size_m!r} is out of range: two positive sizes are allowed")
        for name in ("tall_height_m", "villa_height_m", "gap_m", "blocks_x_m"):
            lo, hi = _pair(name, getattr(self, name))
            if not 0 <= lo <= hi:
                raise ValueError(f"{name}={getattr(self, name)!r} is out of range: 0 <= low <= high is allowed")
        if self.tall_height_m[0] <= self.ceiling_m:
            raise ValueError(
                f"tall_height_m={self.tall_height_m!r} is out of range: tall roofs must be above "
                f"ceiling_m={self.ceiling_m}"
            )
        if self.villa_height_m[1] >= self.ceiling_m:
            raise ValueError(
                f"villa_height_m={self.villa_height_m!r} is out of range: villas must be below "
                f"ceiling_m={self.ceiling_m}"
            )
        if len(self.starts) < 1:
            raise ValueError("starts=() is out of range: at least one UAV start position is allowed")
        for i, start in enumerate(self.starts):
            if len(start) != 3:
                raise ValueError(f"starts[{i}]={start!r} is malformed: (x, y, z) is allowed")
            x, y, z = start
            if not (0 < x < sx and 0 < y < sy and self.uav_radius_m < z <= self.ceiling_m):
                raise ValueError(
                    f"starts[{i}]={start!r} is out of range: inside the city (0..{sx}, 0..{sy}) "
                    f"and between the ground and ceiling_m={self.ceiling_m} is allowed"
                )
        _check_range("start_separation_m", self.start_separation_m, 0.0, 100.0)
        if self.start_separation_m < 2.0 * self.uav_radius_m and self.start_region:
            raise ValueError(
                f"start_separation_m={self.start_separation_m!r} is out of range: at least two UAV radii "
                f"({2.0 * self.uav_radius_m:g} m) is allowed"
            )
        if self.start_region:
            if len(self.start_region) != 4:
                raise ValueError(
                    f"start_region={self.start_region!r} is malformed: (x_min, y_min, x_max, y_max) is allowed"
                )
            rx0, ry0, rx1, ry1 = self.start_region
            if not (0 < rx0 <= rx1 < sx and 0 < ry0 <= ry1 < sy):
                raise ValueError(
                    f"start_region={self.start_region!r} is out of range: a rectangle strictly inside the city "
                    f"(0..{sx}, 0..{sy}) is allowed"
                )
        if not isinstance(self.city_seeds, str):
            raise ValueError(f"city_seeds={self.city_seeds!r} is malformed: a string such as '1000-1015' is allowed")
        if self.city_seeds:
            from world.pools import parse_city_seeds

            parse_city_seeds(self.city_seeds)
        if len(self.target_zone) != 4:
            raise ValueError(f"target_zone={self.target_zone!r} is malformed: (x_min, y_min, x_max, y_max) is allowed")
        _check_positive("storey_m", self.storey_m)
        lo, hi = _pair("untagged_height_m", self.untagged_height_m)
        if not 0 < lo <= hi:
            raise ValueError(
                f"untagged_height_m={self.untagged_height_m!r} is out of range: 0 < low <= high is allowed")
        zw, zl = _pair("target_zone_size_m", self.target_zone_size_m)
        if zw <= 0 or zl <= 0:
            raise ValueError(
                f"target_zone_size_m={self.target_zone_size_m!r} is out of range: two sizes > 0 are allowed")
        if self.target_region:
            if len(self.target_region) != 4:
                raise ValueError(
                    f"target_region={self.target_region!r} is malformed: (x_min, y_min, x_max, y_max) is allowed")
            tx0, ty0, tx1, ty1 = self.target_region
            if self.layout != "plan" and not (0 <= tx0 < tx1 and 0 <= ty0 < ty1 and tx1 - tx0 >= zw
                                              and ty1 - ty0 >= zl):
                raise ValueError(f"target_region={self.target_region!r} is out of range: a rectangle at least "
                                 f"target_zone_size_m={self.target_zone_size_m!r} in size is allowed")
        if self.layout == "mix":
            if not self.mix or not all(isinstance(name, str) and name for name in self.mix):
                raise ValueError(f"mix={self.mix!r} is not allowed: layout='mix' needs the names of the scenarios "
                                 "whose cities take turns")
            if not self.start_region:
                raise ValueError("layout='mix' needs start_region: where UAVs take off in a city whose scenario "
                                 "draws no starts of its own")
        elif self.mix:
            raise ValueError(f"mix={self.mix!r} needs layout='mix', not {self.layout!r}")
        if self.layout == "osm" and not self.target_region:
            raise ValueError("layout='osm' needs target_region: where in each district the target zone may lie")
        for name in ("plan_extent_m", "plan_block_m", "plan_road_m"):
            lo, hi = _pair(name, getattr(self, name))
            if not (0 < lo <= hi and math.isfinite(hi)):
                raise ValueError(f"{name}={getattr(self, name)!r} is out of range: 0 < low <= high is allowed")
        for name in ("plan_offset_rows", "plan_dead_ends", "plan_merged"):
            _check_range(name, getattr(self, name), 0.0, 1.0)
        if self.layout == "plan":
            self._check_plan(sx, sy)
        x0, y0, x1, y1 = self.target_zone
        if not (0 <= x0 < x1 <= sx and 0 <= y0 < y1 <= sy):
            raise ValueError(
                f"target_zone={self.target_zone!r} is out of range: a non-empty rectangle inside the city is allowed"
            )

    def _check_plan(self, sx: float, sy: float) -> None:
        """With ``layout = "plan"``: the ranges fit ``city_size_m``, and the strip, a column and a row of blocks and
        the target region fit the smallest city they can draw."""
        low, high = self.plan_extent_m
        block, road = self.plan_block_m[1], self.plan_road_m[1]
        if high > min(sx, sy):
            raise ValueError(f"plan_extent_m={self.plan_extent_m!r} is out of range: at most city_size_m="
                             f"{self.city_size_m!r} on both axes is allowed")
        if not self.start_region:
            raise ValueError("layout='plan' needs start_region: the take-off strip along each city's west edge")
        if not self.target_region:
            raise ValueError("layout='plan' needs target_region: where in each city the target zone may lie")
        rx0, ry0, rx1, ry1 = plan_strip(self.start_region, self.city_size_m, (low, low))
        if ry1 <= ry0:
            raise ValueError(f"start_region={self.start_region!r} is out of range: its margin from the north edge "
                             f"leaves no strip in a city of {low:g} m (plan_extent_m)")
        zw, zl = self.target_zone_size_m
        for extent in ((low, low), (high, high)):
            tx0, ty0, tx1, ty1 = plan_region(self.target_region, extent)
            if not (0 <= tx0 < tx1 <= extent[0] and 0 <= ty0 < ty1 <= extent[1] and tx1 - tx0 >= zw
                    and ty1 - ty0 >= zl):
                raise ValueError(f"target_region={self.target_region!r} is out of range: in a city of {extent[0]:g} m "
                                 f"(plan_extent_m) it must be a rectangle inside the city at least target_zone_size_m="
                                 f"{self.target_zone_size_m!r} in size")
            if tx0 - road < rx1 + road + block:
                raise ValueError(f"target_region={self.target_region!r} is out of range: in a city of "
                                 f"{extent[0]:g} m (plan_extent_m) it leaves no room for a column of blocks west of it")
        if low - 2.0 * road < block:
            raise ValueError(f"plan_extent_m={self.plan_extent_m!r} is out of range: a city of {low:g} m holds no "
                             f"row of blocks of plan_block_m={self.plan_block_m!r} between roads of "
                             f"plan_road_m={self.plan_road_m!r}")

    @property
    def n_uavs(self) -> int:
        return len(self.starts)

    def replace(self, **changes: Any) -> WorldConfig:
        """A copy with some fields changed (validated again); unknown field names raise ValueError."""
        known = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(changes) - known)
        if unknown:
            raise ValueError(f"unknown world config field(s) {unknown}: allowed are {sorted(known)}")
        return dataclasses.replace(self, **_normalise(changes))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def plan_region(region: tuple[float, ...], extent: tuple[float, float]) -> tuple[float, float, float, float]:
    """A ``layout = "plan"`` target region in the coordinates of a city of ``extent``: values below 0 are measured
    back from the east edge (x) or the north edge (y)."""
    out = []
    for k, value in enumerate(region):
        size = float(extent[k % 2])
        out.append(size + float(value) if value < 0 else float(value))
    return out[0], out[1], out[2], out[3]


def plan_strip(region: tuple[float, ...], city_size_m: tuple[float, float],
               extent: tuple[float, float]) -> tuple[float, float, float, float]:
    """A ``layout = "plan"`` city's take-off strip: ``start_region`` with its north side kept as far from the north
    edge of the drawn ``extent`` as it is from that of ``city_size_m``."""
    x0, y0, x1, y1 = (float(v) for v in region)
    return x0, y0, x1, float(extent[1]) - (float(city_size_m[1]) - y1)


def _check_positive(name: str, value: float) -> None:
    if not isinstance(value, int | float) or not math.isfinite(value) or value <= 0:
        raise ValueError(f"{name}={value!r} is out of range: a finite number > 0 is allowed")


def _check_range(name: str, value: float, lo: float, hi: float) -> None:
    if not isinstance(value, int | float) or not lo <= value <= hi:
        raise ValueError(f"{name}={value!r} is out of range: a number in {lo}..{hi} is allowed")


def _pair(name: str, value: Any) -> tuple[float, float]:
    if len(value) != 2:
        raise ValueError(f"{name}={value!r} is malformed: two numbers are allowed")
    return float(value[0]), float(value[1])


def _normalise(values: dict[str, Any]) -> dict[str, Any]:
    """TOML gives lists; the frozen config holds tuples (hashable, immutable)."""
    out: dict[str, Any] = {}
    for key, value in values.items():
        if key == "city_seeds" and isinstance(value, list | tuple | int) and not isinstance(value, bool):
            value = ",".join(str(v) for v in value) if isinstance(value, list | tuple) else str(value)
        elif isinstance(value, list):
            value = tuple(tuple(v) if isinstance(v, list) else v for v in value)
        out[key] = value
    return out


SCENARIO_DIR = "scenarios"


def list_scenarios() -> list[str]:
    """Names of the scenarios shipped with the package."""
    folder = resources.files("world").joinpath(SCENARIO_DIR)
    return sorted(p.name.removesuffix(".toml") for p in folder.iterdir() if p.name.endswith(".toml"))


def load_scenario(name_or_path: str, **overrides: Any) -> WorldConfig:
    """A scenario's config, by shipped name (``s1``) or path to a TOML file, with optional overrides."""
    path = Path(name_or_path)
    if path.suffix == ".toml" and path.exists():
        text = path.read_text()
    else:
        names = list_scenarios()
        if name_or_path not in names:
            raise ValueError(f"unknown scenario {name_or_path!r}: one of {', '.join(names)} or a .toml path is allowed")
        text = resources.files("world").joinpath(SCENARIO_DIR, f"{name_or_path}.toml").read_text()
    data = tomllib.loads(text)
    known = {f.name for f in dataclasses.fields(WorldConfig)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(f"scenario {name_or_path!r} has unknown field(s) {unknown}")
    return WorldConfig(**_normalise(data)).replace(**overrides) if overrides else WorldConfig(**_normalise(data))


MIX_SHARED = ("fov_deg", "image_size", "starts", "uav_radius_m", "step_horizontal_m", "step_vertical_m",
              "arrival_radius_m", "step_duration_s", "target_speed_mps")
"""What the scenarios of a ``mix`` share with it: the camera, the UAVs and how they move, the target's speed."""
CAMERA_FIELDS = ("fov_deg", "image_size")
"""The world config fields that make a UAV's camera: a policy sees frames only as the camera it was trained
with draws them."""


def camera_mismatch(trained_scenario: str, config: Any) -> str | None:
    """A one-line warning when ``config``'s camera differs from that of ``trained_scenario`` (the scenario a
    policy was trained on, from its manifest or run), or None when they agree or the scenario is not known."""
    try:
        trained = load_scenario(str(trained_scenario))
    except (FileNotFoundError, ValueError, KeyError):
        return None
    differ = [f"{name} {getattr(config, name)!r} here, {getattr(trained, name)!r} there"
              for name in CAMERA_FIELDS if getattr(config, name) != getattr(trained, name)]
    if not differ:
        return None
    return (f"scenario {config.scenario!r} has another camera than {trained_scenario!r}, which the policies were "
            f"trained on ({', '.join(differ)}): they will see frames unlike any they learnt from")


__all__ = ["WorldConfig", "list_scenarios", "load_scenario", "RENDERERS", "CAMERA_FIELDS", "MIX_SHARED",
           "camera_mismatch"]
