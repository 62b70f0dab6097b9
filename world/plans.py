"""Cities of every plan: the ``plan`` layout, an irregular grid of blocks drawn from the city seed.

Every draw comes from one Generator seeded by ``city_seed``, so a seed always gives the same city. In order:

- Extent: x and y drawn separately, uniformly in ``plan_extent_m`` (``city_size_m`` is the largest one).
- Block side (``plan_block_m``) and road width (``plan_road_m``), one of each per city.
- Columns of blocks from one road east of the take-off strip to one road west of the target region, a block
  plus a road apart. The strip is the config's ``start_region`` with its north side as far from the drawn
  north edge as it is from that of ``city_size_m`` (``world.config.plan_strip``); it is returned as
  ``City.start_region`` and holds no building.
- Rows of each column, a block plus a road apart from one road north of the south edge up to one road south
  of the north edge. With chance ``plan_offset_rows`` a column's rows are shifted north against those of the
  column west of it, by 25% to 75% of that pitch (taken modulo the pitch), so that its east-west streets jog.
- Merged blocks: with chance ``plan_merged`` a block is joined to its north neighbour or, where the rows line
  up, its east neighbour, across the road between them; the joined block holds one or two tall buildings.
- Dead ends: with chance ``plan_dead_ends`` each piece of street beside a block (east-west pieces between two
  blocks of a column or a block and the city's edge, north-south pieces between two columns beside a block of
  the western one) is blocked part-way by a tall building 2 m to 6 m deep across its whole width.
- Fillings: each other block holds tall buildings (chance ``tall_fraction``) or four villas, as in s1
  (``world.city.fill_block``), sized by the city's own block side and road width.
- Target zone: ``target_zone_size_m`` (long side north-south) at a free spot of a shuffled 2 m grid of spots in
  the target region (``world.config.plan_region``), free meaning no building within ``ZONE_CLEARANCE_M``.
- Colours (``world.city._distinct_colours``).

Reachability. On a grid of ``REACH_CELL_M`` cells a cell is open where no building that a UAV at its start
altitude (the lowest of ``starts``) cannot pass over comes within the UAV's radius plus ``REACH_MARGIN_M`` of
its centre, nor the city's edge: tall buildings, walls and dead ends block, villas whose roof stays more than
the UAV's radius below that altitude do not. The target can be reached when the open cells from which its path
(the long centre line of the zone) lies within the arrival radius less 1 m connect through open cells (4-way)
to the open cells of the take-off strip. Where it cannot, or no free spot holds the zone, the whole plan is
drawn again from the same Generator (its next draws), up to ``PLAN_TRIES`` times; after that the seed has no
city, with a one-line error. The strip is open ground one road west of the first column, so its open cells all
connect: a start drawn anywhere in it can reach the target.

``City.plan`` describes the plan for planners (``training.teacher.StreetTeacher``): ``extent``, ``block_m``,
``road_m``, ``columns`` (x of each column's west side), ``rows`` (for each column, the y of each of its rows'
south sides), ``offsets`` (each column's shift of its rows, in metres), ``merged`` (pairs of (column, row)
blocks), ``dead_ends`` ((x_min, y_min, x_max, y_max) of each blocking building), ``streets`` ((y_min, y_max) of
each east-west street open from the strip to the east of the last column), ``strip_x`` (west side of the
first column), ``east_x`` (east side of the last column), ``target_region`` and ``draws`` (plans drawn).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from world.city import City, _distinct_colours, corners, fill_block
from world.config import WorldConfig, plan_region, plan_strip

PLAN_TRIES = 50
"""Plans drawn for one seed before it is declared to have no city."""
SHIFT = (0.25, 0.75)
"""Range of a shifted column's offset, as a share of the pitch (block plus road)."""
PLUG_DEPTH_M = (2.0, 6.0)
"""Depth range (along the street) of a building that makes a dead end."""
ZONE_CLEARANCE_M = 2.0
"""Least gap between the target zone and any building."""
ZONE_SPOT_M = 2.0
"""Spacing of the grid of spots tried for the target zone's south-west corner."""
REACH_CELL_M = 1.0
"""Cell of the grid on which the target's reachability is checked."""
REACH_MARGIN_M = 0.5
"""Gap kept beyond the UAV's radius from blocking buildings and the city's edge, for a cell to be open."""


def generate_plan(config: WorldConfig) -> City:
    """The city of ``config.city_seed`` in the ``plan`` layout, or a one-line ValueError where no draw works."""
    rng = np.random.default_rng(config.city_seed)
    reasons: dict[str, int] = {}
    for draw in range(1, PLAN_TRIES + 1):
        found = _draw(config, rng, draw)
        if isinstance(found, City):
            return found
        reasons[found] = reasons.get(found, 0) + 1
    summary = ", ".join(f"{n} {why}" for why, n in sorted(reasons.items(), key=lambda kv: -kv[1]))
    raise ValueError(f"city seed {config.city_seed}: no plan in {PLAN_TRIES} draws ({summary})")


def _draw(config: WorldConfig, rng: np.random.Generator, draw: int) -> City | str:
    """One plan drawn from ``rng``: the city, or why it was refused."""
    sx = float(rng.uniform(*config.plan_extent_m))
    sy = float(rng.uniform(*config.plan_extent_m))
    block = float(rng.uniform(*config.plan_block_m))
    road = float(rng.uniform(*config.plan_road_m))
    pitch = block + road
    cfg = dataclasses.replace(config, block_m=block, road_m=road)
    strip = plan_strip(config.start_region, config.city_size_m, (sx, sy))
    region = plan_region(config.target_region, (sx, sy))

    columns: list[float] = []
    x = strip[2] + road
    while x + block <= region[0] - road + 1e-9:
        columns.append(x)
        x += pitch
    offsets: list[float] = []
    rows: list[list[float]] = []
    for c in range(len(columns)):
        shift = offsets[-1] if offsets else 0.0
        if c and rng.random() < config.plan_offset_rows:
            shift = (shift + float(rng.uniform(*SHIFT)) * pitch) % pitch
        offsets.append(shift)
        ys = []
        y = road + shift
        while y + block <= sy - road + 1e-9:
            ys.append(y)
            y += pitch
        rows.append(ys)

    merged: dict[tuple[int, int], tuple[int, int]] = {}  # west or south block -> the one joined to it
    joined: set[tuple[int, int]] = set()
    for c, ys in enumerate(rows):
        for r, y in enumerate(ys):
            if (c, r) in joined or rng.random() >= config.plan_merged:
                continue
            options = []
            if r + 1 < len(ys) and (c, r + 1) not in joined:
                options.append((c, r + 1))
            if c + 1 < len(rows):
                east = [k for k, v in enumerate(rows[c + 1]) if abs(v - y) < 1e-6 and (c + 1, k) not in joined]
                options.extend((c + 1, k) for k in east)
            if options:
                other = options[int(rng.integers(len(options)))]
                merged[(c, r)] = other
                joined.update({(c, r), other})

    boxes: list[tuple[list[float], list[float], str]] = []
    dead_ends: list[tuple[float, float, float, float]] = []

    def plug(x0: float, y0: float, x1: float, y1: float) -> None:
        boxes.append(([x0, y0, 0.0], [x1, y1, float(rng.uniform(*config.tall_height_m))], "tall"))
        dead_ends.append((x0, y0, x1, y1))

    for c, (x0, ys) in enumerate(zip(columns, rows, strict=True)):
        # east-west pieces of street in this column: south of each row (the first one from the edge) and north
        # of the last one (to the edge)
        for r in range(len(ys) + 1):
            if 0 < r < len(ys) and merged.get((c, r - 1)) == (c, r):
                continue
            lo = ys[r - 1] + block if r else 0.0
            hi = ys[r] if r < len(ys) else sy
            if rng.random() < config.plan_dead_ends:
                depth = float(rng.uniform(*PLUG_DEPTH_M))
                at = x0 + float(rng.uniform(0.0, block - depth))
                plug(at, lo, at + depth, hi)
        if c + 1 == len(columns):
            continue
        # north-south pieces of street between this column and the next, beside each of this column's blocks
        for r, y in enumerate(ys):
            if merged.get((c, r), (None, None))[0] == c + 1:
                continue
            if rng.random() < config.plan_dead_ends:
                depth = float(rng.uniform(*PLUG_DEPTH_M))
                at = y + float(rng.uniform(0.0, block - depth))
                plug(x0 + block, at, columns[c + 1], at + depth)

    for c, (x0, ys) in enumerate(zip(columns, rows, strict=True)):
        for r, y0 in enumerate(ys):
            if (c, r) in merged:
                oc, orow = merged[(c, r)]
                boxes.extend(_merged_block(x0, y0, columns[oc] + block, rows[oc][orow] + block, cfg, rng))
            elif (c, r) in joined:
                continue
            else:
                boxes.extend(fill_block(x0, y0, cfg, rng))

    lo, hi = corners(boxes)
    zone = _target_zone(config, region, lo, hi, rng)
    if zone is None:
        return "with no free target zone"
    reach = reachable_cells(config, (sx, sy), lo, hi, zone)
    strip_cells = _region_cells((sx, sy), strip)
    if not (reach & strip_cells).any():
        return "where the target cannot be reached from the take-off strip"

    footprints = [(x0, y0, x0 + block, y0 + block) for x0, ys in zip(columns, rows, strict=True) for y0 in ys]
    for (c, r), (oc, orow) in merged.items():  # the road built over between two merged blocks
        footprints.append((columns[c], rows[c][r], columns[oc] + block, rows[oc][orow] + block))
    footprints.extend(dead_ends)
    return City(
        box_min=lo,
        box_max=hi,
        colours=_distinct_colours(len(boxes), rng),
        kinds=tuple(b[2] for b in boxes),
        size_m=(sx, sy),
        ceiling_m=float(config.ceiling_m),
        target_zone=zone,
        start_region=strip,
        plan={
            "extent": (sx, sy),
            "block_m": block,
            "road_m": road,
            "columns": columns,
            "rows": rows,
            "offsets": offsets,
            "merged": sorted(merged.items()),
            "dead_ends": dead_ends,
            "streets": through_streets(footprints, sy),
            "strip_x": columns[0],
            "east_x": columns[-1] + block,
            "target_region": region,
            "draws": draw,
        },
        source=f"plan generator: seed {config.city_seed}, {sx:.0f} m x {sy:.0f} m, blocks of {block:.1f} m, "
               f"roads of {road:.1f} m",
    )


def _merged_block(x0: float, y0: float, x1: float, y1: float, cfg: WorldConfig, rng: np.random.Generator) -> list:
    """Two blocks and the road between them as one tall block: one building, or two split across its long side."""
    along_x = x1 - x0 > y1 - y0

    def box(a0: float, a1: float) -> tuple[list[float], list[float], str]:
        height = float(rng.uniform(*cfg.tall_height_m))
        if along_x:
            return [x0 + a0, y0, 0.0], [x0 + a1, y1, height], "tall"
        return [x0, y0 + a0, 0.0], [x1, y0 + a1, height], "tall"

    length = (x1 - x0) if along_x else (y1 - y0)
    if rng.random() < 0.5:
        return [box(0.0, length)]
    gap = float(rng.uniform(*cfg.gap_m))
    cut = float(rng.uniform(0.35, 0.65)) * (length - gap)
    return [box(0.0, cut), box(cut + gap, length)]


def through_streets(footprints: list[tuple[float, float, float, float]], sy: float) -> list[tuple[float, float]]:
    """(y_min, y_max) of each band across the city that no footprint ((x_min, y_min, x_max, y_max)) enters."""
    spans = sorted((f[1], f[3]) for f in footprints)
    out: list[tuple[float, float]] = []
    y = 0.0
    for lo, hi in spans:
        if lo > y:
            out.append((y, lo))
        y = max(y, hi)
    if y < sy:
        out.append((y, sy))
    return out


def _target_zone(config: WorldConfig, region, lo: np.ndarray, hi: np.ndarray, rng: np.random.Generator):
    """The first free spot of a shuffled grid of spots in ``region`` for the zone (None where none is free)."""
    w, length = (float(v) for v in config.target_zone_size_m)
    rx0, ry0, rx1, ry1 = region
    xs = np.arange(rx0, rx1 - w + 1e-9, ZONE_SPOT_M)
    ys = np.arange(ry0, ry1 - length + 1e-9, ZONE_SPOT_M)
    spots = np.array([(x, y) for x in xs for y in ys]).reshape(-1, 2)
    for k in rng.permutation(len(spots)):
        x, y = spots[k]
        near = ((lo[:, 0] < x + w + ZONE_CLEARANCE_M) & (hi[:, 0] > x - ZONE_CLEARANCE_M)
                & (lo[:, 1] < y + length + ZONE_CLEARANCE_M) & (hi[:, 1] > y - ZONE_CLEARANCE_M))
        if not near.any():
            return float(x), float(y), float(x + w), float(y + length)
    return None


def _cell_centres(extent: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    nx, ny = (int(math.ceil(v / REACH_CELL_M)) for v in extent)
    return (np.arange(nx) + 0.5) * REACH_CELL_M, (np.arange(ny) + 0.5) * REACH_CELL_M


def _region_cells(extent: tuple[float, float], region) -> np.ndarray:
    xs, ys = _cell_centres(extent)
    x0, y0, x1, y1 = region
    return ((xs >= x0) & (xs <= x1))[:, None] & ((ys >= y0) & (ys <= y1))[None, :]


def open_cells(config: WorldConfig, extent: tuple[float, float], lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(nx, ny) bool: the cells a UAV at its start altitude may stand in (see the module's reachability rule)."""
    xs, ys = _cell_centres(extent)
    grow = float(config.uav_radius_m) + REACH_MARGIN_M
    altitude = min(float(s[2]) for s in config.starts)
    free = np.ones((len(xs), len(ys)), dtype=bool)
    free &= ((xs > grow) & (xs < extent[0] - grow))[:, None]
    free &= ((ys > grow) & (ys < extent[1] - grow))[None, :]
    for a, b in zip(lo, hi, strict=True):
        if b[2] + config.uav_radius_m < altitude:
            continue  # passed over at the start altitude
        i0, i1 = np.searchsorted(xs, a[0] - grow, "left"), np.searchsorted(xs, b[0] + grow, "right")
        j0, j1 = np.searchsorted(ys, a[1] - grow, "left"), np.searchsorted(ys, b[1] + grow, "right")
        free[i0:i1, j0:j1] = False
    return free


def reachable_cells(config: WorldConfig, extent: tuple[float, float], lo: np.ndarray, hi: np.ndarray,
                    zone: tuple[float, float, float, float]) -> np.ndarray:
    """(nx, ny) bool: the open cells connected (4-way) to a cell from which the target's path is within reach."""
    import cv2

    free = open_cells(config, extent, lo, hi)
    xs, ys = _cell_centres(extent)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    x0, y0, x1, y1 = zone
    if x1 - x0 <= y1 - y0:  # the target runs north-south along the zone's middle
        px, py = np.full_like(gx, (x0 + x1) / 2.0), np.clip(gy, y0, y1)
    else:
        px, py = np.clip(gx, x0, x1), np.full_like(gy, (y0 + y1) / 2.0)
    goal = free & (np.hypot(gx - px, gy - py) <= float(config.arrival_radius_m) - 1.0)
    _, labels = cv2.connectedComponents(free.astype(np.uint8), connectivity=4)
    keep = np.unique(labels[goal])
    keep = keep[keep > 0]
    return np.isin(labels, keep) & free


__all__ = ["PLAN_TRIES", "REACH_CELL_M", "generate_plan", "open_cells", "reachable_cells", "through_streets"]
