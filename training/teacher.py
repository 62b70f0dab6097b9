"""A privileged teacher: plans a route for one UAV from the city map, its own pose and the target.

It never sees another UAV. It flies at its take-off altitude band (10 m in the s1 family: above every villa,
below the ceiling, so only the tall buildings and walls are in the way) on the lattice of the world's moves
anchored at the UAV's start (4 m steps east, west, north, south), and at every step takes the move that
starts the shortest lattice route to the cells from which the target is within reach. Edges are checked
against the buildings grown by the UAV's radius and a margin, along the whole move. A UAV below its band
climbs first.

``swarm distill`` uses it to label what a pixel policy sees (``training.distill``). ``GiveWay`` wraps either
teacher: it also waits while another UAV stands close ahead in its own camera's view.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence

import numpy as np

from swarm.fabric.actions import ACTION_NAMES, HOVER
from world.city import block_origins
from world.motion import first_static_contact
from world.osm import footprint_tests
from world.scene import CAMERA_AHEAD_M

UP, FRONT, BACK, LEFT, RIGHT = (ACTION_NAMES.index(n) for n in ("up", "front", "back", "left", "right"))
DOWN = ACTION_NAMES.index("down")
MOVES = ((FRONT, 1, 0), (LEFT, 0, 1), (RIGHT, 0, -1), (BACK, -1, 0))
"""Lattice moves in order of preference on ties: east first (where the target zone is)."""
LATTICE = {action: (float(di), float(dj)) for action, di, dj in MOVES}
"""Each lattice move's horizontal direction."""
MARGIN_M = 0.15
"""Clearance kept beyond the UAV's radius from every building, on every planned move."""
REACH_SLACK_M = 1.0
"""A cell is a goal when the target is within the arrival radius less this (the target moves meanwhile); where
no cell is that close, the free cells nearest to the target are."""


class RouteTeacher:
    """The teacher of one UAV for one episode: ``action(position, target_xy)`` after each step."""

    def __init__(self, config, city, start: np.ndarray) -> None:
        self.config = config
        step = float(config.step_horizontal_m)
        sx, sy = city.size_m
        start = np.asarray(start, dtype=np.float64)
        self.altitude = float(start[2])
        radius = float(config.uav_radius_m) + MARGIN_M
        # Lattice anchored at the start: every horizontal move keeps a UAV on it.
        self.xs = start[0] + step * np.arange(-int(start[0] // step), int((sx - start[0]) // step) + 1)
        self.ys = start[1] + step * np.arange(-int(start[1] // step), int((sy - start[1]) // step) + 1)
        self.xs = self.xs[(self.xs > radius) & (self.xs < sx - radius)]
        self.ys = self.ys[(self.ys > radius) & (self.ys < sy - radius)]
        self.step = step
        tall = city.box_max[:, 2] + radius > self.altitude - 0.8  # what is in the way at the band's bottom
        if city.footprints:
            inside_any, segments_hit = footprint_tests([city.footprints[k] for k in np.flatnonzero(tall)], radius)
        else:
            lo = city.box_min[tall, :2] - radius
            hi = city.box_max[tall, :2] + radius

            def inside_any(points: np.ndarray) -> np.ndarray:
                return _inside_any(points, lo, hi)

            def segments_hit(a: np.ndarray, b: np.ndarray) -> np.ndarray:
                return _segments_hit(a, b, lo, hi)
        self._cached: tuple[bytes, np.ndarray] | None = None
        """The goal cells of the last ``distances`` call and its result."""
        gx, gy = np.meshgrid(self.xs, self.ys, indexing="ij")
        points = np.stack([gx.ravel(), gy.ravel()], axis=1)
        free = ~inside_any(points)
        self.free = free.reshape(gx.shape)
        nx, ny = self.free.shape
        # edges[k][i, j]: the move MOVES[k] from cell (i, j) stays clear along its whole segment
        self.edges = []
        for _, di, dj in MOVES:
            ok = np.zeros_like(self.free)
            src_i = slice(max(0, -di), nx - max(0, di))
            src_j = slice(max(0, -dj), ny - max(0, dj))
            dst_i = slice(max(0, di), nx - max(0, -di))
            dst_j = slice(max(0, dj), ny - max(0, -dj))
            both = self.free[src_i, src_j] & self.free[dst_i, dst_j]
            a = np.stack([gx[src_i, src_j].ravel(), gy[src_i, src_j].ravel()], axis=1)
            b = np.stack([gx[dst_i, dst_j].ravel(), gy[dst_i, dst_j].ravel()], axis=1)
            clear = ~segments_hit(a, b)
            ok[src_i, src_j] = both & clear.reshape(both.shape)
            self.edges.append(ok)

    def cell(self, position: np.ndarray) -> tuple[int, int] | None:
        i = int(np.argmin(np.abs(self.xs - position[0]))) if len(self.xs) else -1
        j = int(np.argmin(np.abs(self.ys - position[1]))) if len(self.ys) else -1
        if i < 0 or j < 0 or abs(self.xs[i] - position[0]) > 0.5 or abs(self.ys[j] - position[1]) > 0.5:
            return None
        return i, j

    def distances(self, target_xy: np.ndarray) -> np.ndarray:
        """Lattice moves from every cell to the nearest goal cell (inf where none is reachable)."""
        reach = float(self.config.arrival_radius_m) - REACH_SLACK_M
        gx, gy = np.meshgrid(self.xs, self.ys, indexing="ij")
        away = np.where(self.free, np.hypot(gx - target_xy[0], gy - target_xy[1]), np.inf)
        goal = away <= max(reach, float(away.min()) + 1e-9)
        key = goal.tobytes()
        if self._cached is not None and self._cached[0] == key:  # the moving target still has the same goal cells
            return self._cached[1]
        dist = self._search(goal)
        dist.flags.writeable = False  # shared by the calls until the goal cells change
        self._cached = (key, dist)
        return dist

    def _search(self, goal: np.ndarray) -> np.ndarray:
        """Breadth-first lattice distances to the ``goal`` cells, one wavefront of whole arrays at a time."""
        dist = np.full(self.free.shape, np.inf)
        dist[goal] = 0.0
        front = goal.copy()
        nx, ny = self.free.shape
        step = 0.0
        while front.any():
            step += 1.0
            reached = np.zeros_like(front)
            for k, (_, di, dj) in enumerate(MOVES):
                # cells (pi, pj) whose move (di, dj) lands on the front at (pi + di, pj + dj)
                src_i, dst_i = slice(max(0, -di), nx - max(0, di)), slice(max(0, di), nx - max(0, -di))
                src_j, dst_j = slice(max(0, -dj), ny - max(0, dj)), slice(max(0, dj), ny - max(0, -dj))
                reached[src_i, src_j] |= front[dst_i, dst_j] & self.edges[k][src_i, src_j]
            front = reached & (dist == np.inf)
            dist[front] = step
        return dist

    def action(self, position: np.ndarray, target_xy: np.ndarray, others: Sequence[np.ndarray] = ()) -> int:
        """The teacher's move for a UAV at ``position`` with the target at ``target_xy``."""
        return self.actions(position, target_xy, others)[0]

    def actions(self, position: np.ndarray, target_xy: np.ndarray,
                others: Sequence[np.ndarray] = ()) -> tuple[int, ...]:
        """Every move that starts a shortest route, in order of preference (``action`` is the first).

        Routes on the lattice tie often (east then north, or north then east); a pixel policy cannot tell
        which of the tied moves a planner would break the tie with, and need not: any of them is right.
        ``others`` (the other UAVs' positions) goes unused: this teacher never sees another UAV.
        """
        position = np.asarray(position, dtype=np.float64)
        if position[2] < self.altitude - 0.8:
            return (UP,)
        here = self.cell(position)
        if here is None:
            return (_towards(position, target_xy),)
        dist = self.distances(np.asarray(target_xy, dtype=np.float64))
        i, j = here
        if dist[i, j] == 0.0:
            return (_towards(position, target_xy),)
        nx, ny = dist.shape
        options = []
        for k, (action, di, dj) in enumerate(MOVES):
            ni, nj = i + di, j + dj
            if 0 <= ni < nx and 0 <= nj < ny and self.edges[k][i, j] and dist[ni, nj] < dist[i, j]:
                options.append((dist[ni, nj], action))
        if not options:
            return (FRONT,) if dist[i, j] == np.inf else (HOVER,)
        best = min(d for d, _ in options)
        return tuple(a for d, a in options if d == best)


def _towards(position: np.ndarray, target_xy: np.ndarray) -> int:
    dx, dy = target_xy[0] - position[0], target_xy[1] - position[1]
    if abs(dx) >= abs(dy):
        return FRONT if dx > 0 else BACK
    return LEFT if dy > 0 else RIGHT


def _inside_any(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    if not len(lo):
        return np.zeros(len(points), dtype=bool)
    inside = (points[:, None, :] >= lo[None]) & (points[:, None, :] <= hi[None])
    return inside.all(axis=2).any(axis=1)


def _segments_hit(a: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Whether each 2D segment a->b meets any of the boxes (slab test, segments x boxes at once)."""
    if not len(lo) or not len(a):
        return np.zeros(len(a), dtype=bool)
    d = (b - a)[:, None, :]
    p = a[:, None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (lo[None] - p) / d
        t2 = (hi[None] - p) / d
    still = d == 0
    inside = (p >= lo[None]) & (p <= hi[None])
    t_near = np.where(still, np.where(inside, -np.inf, np.inf), np.minimum(t1, t2))
    t_far = np.where(still, np.where(inside, np.inf, -np.inf), np.maximum(t1, t2))
    enter = t_near.max(axis=2)
    leave = t_far.min(axis=2)
    return ((enter <= leave) & (leave >= 0.0) & (enter <= 1.0)).any(axis=1)


class StreetTeacher:
    """A teacher whose every move can be told from the UAV's own wide camera: it keeps to the streets.

    In the take-off strip it moves north to the next east-west street, flies east along it to the open ground
    past the last blocks (and on, while the beacon lies less than ``close_in_deg`` off its nose), then sideways
    until level with the target and east into it. Every one of these moves
    follows from what is in view: whether a street opens straight ahead, that it runs on, and where the beacon
    stands once the blocks are behind. (The shortest route, by contrast, often turns on buildings out of
    sight.) Off the streets (where a student has strayed) it takes ``RouteTeacher``'s shortest route. Like
    ``RouteTeacher`` it sees the city map, its own pose and the target, never another UAV. Streets come from
    the layout rules of the ``blocks`` layout (``world.city``).

    With ``layer_steps`` K, UAV number ``index`` first climbs ``index * K`` vertical steps, to the bottom of its
    layer, and then keeps within the layer: K - 1 steps above that bottom are as good, and only above them does
    it descend. So each UAV flies its own layer, one step clear of the next, and two UAVs never meet, whichever
    streets they share, with no word between them. The layer's slack is for the student: a frame shows the
    altitude only faintly (the ground is flat), so a student that has climbed one step too many keeps flying
    instead of being told down, then up, then down again. Its layer is a fixed part of each UAV's own policy, as
    the UAV's index is.
    """

    LEVEL_M = 3.0
    """Sideways offset from the target below which the east area's move is east."""

    def __init__(self, config, city, start: np.ndarray, close_in_deg: float = 0.0, turn_margin_m: float = 0.0,
                 layer_steps: int = 0, index: int = 0) -> None:
        plan = city.plan if isinstance(city.plan, dict) and {"rows", "columns"} <= set(city.plan) else None
        if config.layout not in ("blocks", "plan") or (config.layout == "plan" and plan is None):
            raise ValueError(f"StreetTeacher needs layout 'blocks' or 'plan' (a city with its street plan), "
                             f"not {config.layout!r}")
        check_teacher("street", close_in_deg, turn_margin_m, layer_steps)
        if isinstance(index, bool) or not isinstance(index, int) or index < 0:
            raise ValueError(f"index = {index!r} is out of range: an integer >= 0 is allowed")
        self.config = config
        self.layered = layer_steps > 0
        start = np.array(start, dtype=np.float64)
        start[2] += index * layer_steps * float(config.step_vertical_m)
        self.layer_top = start[2] + max(0, layer_steps - 1) * float(config.step_vertical_m)
        """The highest altitude of the UAV's layer (its bottom is ``altitude``); above it the teacher descends."""
        if self.layer_top + float(config.uav_radius_m) >= float(config.ceiling_m):
            raise ValueError(f"layer_steps = {layer_steps} puts UAV {index} up to {self.layer_top:g} m, at or above "
                             f"the ceiling ({config.ceiling_m:g} m less the UAV's radius): fewer steps are allowed")
        self.turn_margin = float(turn_margin_m)
        """How far past the line where a turn first becomes safe the teacher turns: into a street from the strip
        only this far inside its band, sideways past the blocks only this far beyond their clearance. A student
        judges those lines from pixels and turns a little early now and then; with the margin, early is still
        clear of the corner."""
        self.close_in = float(np.tan(np.radians(close_in_deg)))
        """East of the blocks, the UAV keeps flying east until the beacon lies at least this far off its nose
        (the tangent of ``close_in_deg``; 0: it turns towards the beacon's line at once). Turning at once brings
        every UAV onto the beacon's line, where those still flying east meet those moving sideways onto it;
        keeping each to the line of the street it left until the beacon is well to the side spreads them out."""
        self.routes = RouteTeacher(config, city, start)
        self.altitude = self.routes.altitude
        clearance = float(config.uav_radius_m) + MARGIN_M
        if plan is None:
            columns, rows = block_origins(config)
            edges = [0.0] + [v for y0 in rows for v in (y0, y0 + config.block_m)] + [float(city.size_m[1])]
            streets = list(zip(edges[::2], edges[1::2], strict=True))
            west, east = columns[0], columns[-1] + config.block_m
        else:  # the plan layout (world.plans): the streets that run through every column, dead ends and all, and
            # wide enough for a step north or south in the strip to land in (shifted rows leave slivers)
            streets = [(lo, hi) for lo, hi in plan["streets"]
                       if hi - lo - 2 * clearance >= float(config.step_horizontal_m)]
            west, east = plan["strip_x"], plan["east_x"]
        self.bands = [(lo + clearance, hi - clearance) for lo, hi in streets if hi - lo > 2 * clearance]
        """(y_min, y_max) of each east-west street that a UAV's centre may fly along."""
        step = float(config.step_horizontal_m)
        self.turn_bands = [(lo + m, hi - m) for lo, hi in self.bands
                           for m in [min(self.turn_margin, max(0.0, (hi - lo - step) / 2))]]
        """The bands less the turn margin (never narrower than a step, so every street still has a lattice
        point to turn at): where a UAV in the strip turns east."""
        self.strip_x = west - clearance if self.bands or plan is None else -math.inf
        """A UAV west of this is in the take-off strip, clear of every block. Where no street runs through the
        blocks (a plan whose rows are shifted), there is no street to turn into: ``-inf``, and the UAV takes
        ``RouteTeacher``'s route until the blocks are behind it."""
        self.east_x = east + clearance
        """A UAV east of this has the blocks behind it."""

    def in_band(self, y: float) -> bool:
        return any(lo <= y <= hi for lo, hi in self.bands)

    def action(self, position: np.ndarray, target_xy: np.ndarray, others: Sequence[np.ndarray] = ()) -> int:
        return self.actions(position, target_xy, others)[0]

    def actions(self, position: np.ndarray, target_xy: np.ndarray,
                others: Sequence[np.ndarray] = ()) -> tuple[int, ...]:
        """The street route's move; ``others`` goes unused (see ``RouteTeacher.actions``)."""
        position = np.asarray(position, dtype=np.float64)
        x, y = float(position[0]), float(position[1])
        if position[2] < self.altitude - 0.8:
            return (UP,)
        if self.layered and position[2] > self.layer_top + 0.8:
            return (DOWN,)
        if x >= self.east_x + self.turn_margin:
            dx, dy = target_xy[0] - x, target_xy[1] - y
            if abs(dy) > self.LEVEL_M and abs(dy) >= self.close_in * abs(dx):
                return (LEFT,) if dy > 0 else (RIGHT,)
            return (FRONT,) if dx > 0 else (BACK,)
        if x < self.strip_x:
            if any(lo <= y <= hi for lo, hi in self.turn_bands):
                return (FRONT,)
            # Always north to the next street, not to the nearest one: the nearest is a choice between two
            # directions, made at a boundary a camera places only roughly, and a policy that places it wrong
            # turns back and forth across it; north needs only "is a street ahead?".
            return (LEFT,) if any(lo > y for lo, _ in self.turn_bands) else (RIGHT,)
        if self.in_band(y):
            return (FRONT,)
        return self.routes.actions(position, target_xy)


class CorridorTeacher:
    """A teacher for a city of any plan, real districts included: east along open corridors, moves a camera can
    tell, with no street plan to read.

    A corridor is a row of the lattice (``RouteTeacher``'s, at the take-off altitude) that runs clear east from
    a cell to the target's column, and from whose end the target can be reached. Every move follows from what is
    in view: on a corridor the way ahead is open as far as the frame shows, so the move is east; off one, the
    move is north or south to the nearest cell of a corridor (in the take-off strip, always north to the next
    one where there is one, as ``StreetTeacher`` turns: "is the way ahead open?" is what a camera tells, not
    which of two corridors is nearer); near the target (within ``approach_m`` along x, where its beacon is in
    view), and where no corridor runs at all, the shortest route. Like the other teachers it sees the map, its own
    pose and the target, never another UAV. Every move of a tie is given (``actions``), as ``RouteTeacher`` does.
    """

    slides = False
    """Whether it slides north (or south) along a clear column to the next corridor everywhere, not only in the
    take-off strip (``SlideTeacher``)."""
    sight_cells = 0
    """Where above 0, a corridor is also a row clear east for this many moves, as far as a frame shows a street
    to be open, whether or not it runs on to the target's column, where the route from its far end is shorter
    than from its start (``SightTeacher``)."""
    either = False
    """Whether a slide's label holds both ways where a corridor lies north and another south, and east too where
    that does not take the UAV further from a corridor (``EitherTeacher``)."""

    def __init__(self, config, city, start: np.ndarray, approach_m: float = 24.0) -> None:
        self.routes = RouteTeacher(config, city, start)
        self.config = config
        self.altitude = self.routes.altitude
        self.approach_m = float(approach_m)
        r = self.routes
        clearance = float(config.uav_radius_m) + MARGIN_M
        tall = city.box_max[:, 2] + clearance > self.altitude - 0.8
        self.strip_x = float(city.box_min[tall, 0].min()) - clearance if tall.any() else math.inf
        """West of this no building stands in the way: the take-off strip."""
        self.approaching = False
        """Set once the UAV first comes within ``approach_m`` of the target along x: from then on it takes the
        shortest route whatever its position (a route around a building near the target may lead west again,
        and turning back to a corridor there would go to and fro)."""
        self._target_column: int | None = None
        self._corridor = np.zeros_like(r.free)
        self._to_corridor = np.full(r.free.shape, np.inf)
        self._dist = np.full(r.free.shape, np.inf)

    def _plan(self, target_xy: np.ndarray) -> None:
        """Corridors towards the target's column (replanned when the moving target changes column)."""
        r = self.routes
        column = int(np.argmin(np.abs(r.xs - (target_xy[0] - self.approach_m))))
        self._dist = r.distances(target_xy)
        if column == self._target_column:
            return
        self._target_column = column
        nx, ny = r.free.shape
        east = r.edges[0]  # MOVES[0] is FRONT
        corridor = np.zeros_like(r.free)
        for j in range(ny):
            reaches = r.free[column, j] and self._dist[column, j] < np.inf
            for i in range(column, -1, -1):
                if i < column:
                    reaches = reaches and bool(east[i, j])
                corridor[i, j] = reaches
        if self.sight_cells:  # or clear east as far as the camera tells, to a cell from which the target is reached
            run = np.zeros(r.free.shape, dtype=np.int64)  # clear moves east in a row from each cell
            for i in range(nx - 2, -1, -1):
                run[i] = np.where(east[i], run[i + 1] + 1, 0)
            ahead = np.full(r.free.shape, np.inf)  # the route's length from sight_cells moves east
            ahead[: nx - self.sight_cells] = self._dist[self.sight_cells:]
            # ... and shorter from there than from here: not a street that a block closes behind the frame's
            # reach, from whose end the way to the target leads back west.
            sight = r.free & (run >= self.sight_cells) & (ahead < self._dist)
            for i in range(1, nx):  # and on along the same clear run, while the way east stays open
                sight[i] |= sight[i - 1] & east[i - 1] & (run[i] > 0)
            corridor = self._leading(corridor, sight, run, target_xy)
        corridor[column + 1:, :] = False
        self._corridor = corridor
        to_corridor = np.full(r.free.shape, np.inf)
        queue = deque(zip(*np.nonzero(corridor), strict=True))
        for i, j in queue:
            to_corridor[i, j] = 0.0
        while queue:
            i, j = queue.popleft()
            for k, (_, di, dj) in enumerate(MOVES):
                pi, pj = i - di, j - dj
                if 0 <= pi < nx and 0 <= pj < ny and to_corridor[pi, pj] == np.inf and r.edges[k][pi, pj]:
                    to_corridor[pi, pj] = to_corridor[i, j] + 1.0
                    queue.append((pi, pj))
        self._to_corridor = to_corridor

    def _leading(self, corridor: np.ndarray, sight: np.ndarray, run: np.ndarray, target_xy: np.ndarray) -> np.ndarray:
        """``corridor`` and the cells of ``sight`` that lead on by this teacher's own moves: east along their run
        into the approach zone, or from its end north (else south) along a clear column to a corridor cell that
        does. Found by growing the set until it stops: a street closed by a block with no way north or south
        from it is left out, so the teacher never turns back west into it."""
        r = self.routes
        ny = r.free.shape[1]
        zone = r.xs >= float(target_xy[0]) - self.approach_m
        good = corridor.copy()
        cells = list(zip(*np.nonzero(sight & ~good), strict=True))
        changed = True
        while changed and cells:
            changed, left = False, []
            for i, j in cells:
                end = i + int(run[i, j])
                leads = bool(zone[end])
                if not leads:
                    north = next((jj for jj in range(j + 1, ny) if not r.free[end, jj] or good[end, jj]), None)
                    south = next((jj for jj in range(j - 1, -1, -1) if not r.free[end, jj] or good[end, jj]), None)
                    leads = (north is not None and bool(good[end, north])) or (
                        south is not None and bool(good[end, south]))
                if leads:
                    good[i, j], changed = True, True
                else:
                    left.append((i, j))
            cells = left
        return good

    def action(self, position: np.ndarray, target_xy: np.ndarray, others: Sequence[np.ndarray] = ()) -> int:
        return self.actions(position, target_xy, others)[0]

    def actions(self, position: np.ndarray, target_xy: np.ndarray,
                others: Sequence[np.ndarray] = ()) -> tuple[int, ...]:
        """The corridor route's moves; ``others`` goes unused (see ``RouteTeacher.actions``)."""
        position = np.asarray(position, dtype=np.float64)
        target_xy = np.asarray(target_xy, dtype=np.float64)
        if position[2] < self.altitude - 0.8:
            return (UP,)
        here = self.routes.cell(position)
        self.approaching = self.approaching or position[0] >= target_xy[0] - self.approach_m
        if here is None or self.approaching:
            return self.routes.actions(position, target_xy)
        self._plan(target_xy)
        i, j = here
        if self._corridor[i, j]:
            return (FRONT,)
        if self._to_corridor[i, j] == np.inf:
            return self.routes.actions(position, target_xy)
        r = self.routes
        nx, ny = r.free.shape
        if self.slides or position[0] < self.strip_x:  # north to the next corridor where one lies north
            north = [jj for jj in range(j + 1, ny) if self._corridor[i, jj] and r.free[i, j:jj + 1].all()]
            south = [jj for jj in range(j - 1, -1, -1) if self._corridor[i, jj] and r.free[i, jj:j + 1].all()]
            if north or south:
                if not self.either:
                    return (LEFT,) if north else (RIGHT,)
                moves = ((LEFT,) if north else ()) + ((RIGHT,) if south else ())
                east = i + 1 < nx and r.edges[0][i, j] and self._to_corridor[i + 1, j] <= self._to_corridor[i, j]
                return moves + ((FRONT,) if east else ())
        options = []
        for k, (action, di, dj) in enumerate(MOVES):
            ni, nj = i + di, j + dj
            inside = 0 <= ni < nx and 0 <= nj < ny
            if inside and r.edges[k][i, j] and self._to_corridor[ni, nj] < self._to_corridor[i, j]:
                options.append(action)
        return tuple(options) or self.routes.actions(position, target_xy)


class SlideTeacher(CorridorTeacher):
    """``CorridorTeacher`` with one rule everywhere: off a corridor, north along a clear column to the next
    corridor cell where one lies north, else south to one, and only where neither does, to the nearest.

    The corridor teacher goes to the nearest corridor cell once past the strip: a choice between north and south
    that turns on how far two corridors are, often beyond the frame. Sliding north only asks what a camera shows:
    is the way east still blocked?
    """

    slides = True


class EitherTeacher(SlideTeacher):
    """``SlideTeacher`` whose labels off a corridor hold every move a camera cannot be asked to choose between:
    north where a corridor lies north along a clear column, south where one lies south, and east where the cell
    east is no further from a corridor. Its own move (the first) is the slide teacher's, so it flies as that one
    does; a student may take any of them.

    The slide teacher's north-else-south turns on what lies beyond the frame (is there a corridor north at
    all?), and so does whether east is a corridor or a row that a block closes further on. A student that holds
    to any of these moves from frame to frame still reaches a corridor: sliding either way ends on one, and east
    keeps the distance to one.
    """

    either = True


class SightTeacher(SlideTeacher):
    """``SlideTeacher`` whose corridors need only be clear as far as a camera sees: a row clear east for
    ``sight_cells`` moves (40 m) is one too. Where such a street closes further on, the UAV slides north (else
    south) along the block that closes it to the next one, as it does in the take-off strip; so every move turns
    on what the frame shows (is the street ahead open for a while?), not on whether it runs through the city.
    """

    sight_cells = 10


class LookTeacher(CorridorTeacher):
    """A teacher whose moves away from the target follow from what the UAV's camera shows, not from the map
    beyond it: east while the way ahead is clear for ``open_m`` (as the frame's depth tells along its centre);
    where it is not, north or south towards the nearer end of what blocks it: the side whose rays first reach
    past the blocking face at the smaller angle off the axis (moving that way only brings that end nearer, so the
    choice holds from step to step). Clear distances are sweeps of the UAV's sphere (its radius and the planner's
    margin) through the city at the UAV's altitude: what a depth image shows of the buildings in the way.

    Where no end is in view, the side whose view is the more open; where neither side move is clear (a pocket),
    it takes the shortest route until it has moved north or south once (the one move its frame cannot tell).
    Near the target (``approach_m``, its beacon in view) and below its band it flies as the corridor teachers
    do: the shortest route, and up first.
    """

    REASONS = ("climb", "approach", "open", "end in view", "held", "pocket")
    """Why a move was taken: below the band; near the target; the way ahead open; the nearer end of what blocks
    it, as the view shows it; a slide held on where the view alone would now turn the other way; in a pocket."""
    open_m = 12.0
    """How far ahead the way must be clear for the move east (three moves)."""
    look_m = 40.0
    """How far the rays reach."""
    ray_step_deg = 5.0
    """Angle between two rays of a side's fan, from this much off the axis to the edge of the camera's view less
    half of it (75 degrees at most)."""

    def __init__(self, config, city, start: np.ndarray, approach_m: float = 24.0) -> None:
        super().__init__(config, city, start, approach_m)
        self.city = city
        self.radius = float(config.uav_radius_m) + MARGIN_M
        self.step = float(config.step_horizontal_m)
        edge = min(float(config.fov_deg) / 2.0, 77.5) - self.ray_step_deg / 2.0
        angles = np.radians(np.arange(self.ray_step_deg, max(edge, self.ray_step_deg) + 1e-9, self.ray_step_deg))
        self.fan = np.stack([np.cos(angles), np.sin(angles)], axis=1)
        self.escaping = False
        """Set in a pocket: the shortest route until the next move north or south."""
        self.sliding: int | None = None
        """The side move taken since the way ahead was last open: held while it stays clear."""
        self.reason = ""
        """Why the last move was taken (one of ``REASONS``)."""
        self.said: tuple[int, ...] = ()
        """The moves of the last label."""

    def clear(self, position: np.ndarray, direction: Sequence[float], reach_m: float) -> float:
        """How far the UAV's sphere moves from ``position`` along the horizontal ``direction`` before it touches
        a building, the city's edge, the ground or the ceiling (``reach_m`` at most)."""
        position = np.asarray(position, dtype=np.float64)
        for axis in (0, 1):  # the city's edge, less the sphere's radius, is a wall too
            towards = float(direction[axis])
            if towards:
                edge = self.city.size_m[axis] - self.radius if towards > 0 else self.radius
                reach_m = max(min(reach_m, (edge - position[axis]) / towards), 0.0)
        d = np.array([direction[0], direction[1], 0.0]) * reach_m
        contact = first_static_contact(position, d, self.city, self.radius) if reach_m > 0 else None
        return reach_m if contact is None else float(contact.t) * reach_m

    def end_in_view(self, position: np.ndarray, side: float, face_m: float) -> int:
        """How far off the axis one half of the view (``side`` 1: north) shows the end of what blocks the way
        ahead ``face_m`` away: the index of the first ray of its fan that reaches a move past that face (the fan's
        length where none does)."""
        for k, (c, s) in enumerate(self.fan):
            if self.clear(position, (c, side * s), self.look_m) * c >= face_m + self.step:
                return k
        return len(self.fan)

    def openness(self, position: np.ndarray, side: float) -> float:
        """The mean clear distance of the rays of one half of the view (``side`` 1: north)."""
        return float(np.mean([self.clear(position, (c, side * s), self.look_m) for c, s in self.fan]))

    def fresh_side(self, position: np.ndarray, sides: list[tuple[float, int]], face_m: float) -> int:
        """Of the clear side moves ``sides`` ((side, move) pairs), the one towards the nearer end in view, else
        towards the more open half of the view; north on a tie."""
        if len(sides) == 1:
            return sides[0][1]
        ends = [(self.end_in_view(position, side, face_m), side, move) for side, move in sides]
        if ends[0][0] != ends[1][0]:
            return min(ends)[2]
        return max((self.openness(position, side), side, move) for side, move in sides)[2]

    def actions(self, position: np.ndarray, target_xy: np.ndarray,
                others: Sequence[np.ndarray] = ()) -> tuple[int, ...]:
        """The move the view calls for; ``others`` goes unused (see ``RouteTeacher.actions``). Why is left in
        ``reason`` (``REASONS``)."""
        self.said = self._choose(position, target_xy)
        return self.said

    def _choose(self, position: np.ndarray, target_xy: np.ndarray) -> tuple[int, ...]:
        position = np.asarray(position, dtype=np.float64)
        target_xy = np.asarray(target_xy, dtype=np.float64)
        if position[2] < self.altitude - 0.8:
            self.reason = "climb"
            return (UP,)
        self.approaching = self.approaching or position[0] >= target_xy[0] - self.approach_m
        if self.approaching or self.routes.cell(position) is None:
            self.reason = "approach"
            return self.routes.actions(position, target_xy)
        if self.escaping:
            self.reason = "pocket"
            moves = self.routes.actions(position, target_xy)
            if moves[0] in LATTICE and self.clear(position, LATTICE[moves[0]], self.step) < self.step:
                # no route from here (a cell the lattice holds closed): back the way that is clear
                moves = tuple(m for m in (BACK, LEFT, RIGHT, FRONT)
                              if self.clear(position, LATTICE[m], self.step) >= self.step) or (HOVER,)
            self.escaping = moves[0] not in (LEFT, RIGHT)
            if not self.escaping:  # out of the pocket: held on as a slide would be
                self.sliding = moves[0]
            return moves
        ahead = self.clear(position, (1.0, 0.0), self.look_m)
        if ahead >= self.open_m:
            self.sliding, self.reason = None, "open"
            return (FRONT,)
        sides = [(side, move) for side, move in ((1.0, LEFT), (-1.0, RIGHT))
                 if self.clear(position, (0.0, side), self.step) >= self.step]
        held = [move for _, move in sides if move == self.sliding]
        if held or (sides and self.sliding is None):
            fresh = self.fresh_side(position, sides, ahead)
            self.reason = "end in view" if fresh == (held or [fresh])[0] else "held"
            self.sliding = held[0] if held else fresh
            return (self.sliding,)
        self.escaping, self.sliding = True, None
        return self._choose(position, target_xy)

    def flown(self, move: int) -> None:
        """The move the UAV took after this teacher's last label: its own, or in DAgger the student's. A slide
        flown against the label, off the approach and out of a pocket, is the one held from then on, so that a
        held slide is a move the UAV made (which its last two frames show), not the teacher's own earlier choice
        that the student flew against. A move the label holds changes nothing: where the teacher flies itself,
        it flies as before."""
        if move in self.said or move not in (LEFT, RIGHT) or self.escaping or self.approaching:
            return
        self.sliding = move


class GiveWay:
    """A teacher that waits (hovers) while another UAV stands close ahead in its own camera's view.

    The meetings of two UAVs flown by a bare teacher, as measured (``docs/generalization.md``), are one UAV
    flying into the path of another that it cannot see (it lies beside or behind it, out of its forward
    camera's view), while that other one sees it ahead and flies on. ``GiveWay`` makes the one that sees give
    way: while any other UAV lies within ``give_way_m`` of its camera, inside the camera's view and not behind
    a building, it hovers instead of moving. Only what the UAV's own frame shows decides it (what a pixel
    policy would have to learn); no word passes between UAVs, and the one in front never waits for the one
    behind it (the cameras all look east), so no two UAVs wait for each other.
    """

    def __init__(self, inner: RouteTeacher | StreetTeacher | CorridorTeacher, config, city, give_way_m: float) -> None:
        self.inner = inner
        self.range = float(give_way_m)
        self.tan_half = math.tan(math.radians(float(config.fov_deg) / 2.0))
        self.box_min, self.box_max = np.asarray(city.box_min), np.asarray(city.box_max)

    def sees(self, position: np.ndarray, other: np.ndarray) -> bool:
        """Whether ``other`` is within range of the UAV's camera, inside its view and not behind a building."""
        eye = np.asarray(position, dtype=np.float64) + (CAMERA_AHEAD_M, 0.0, 0.0)
        other = np.asarray(other, dtype=np.float64)
        d = other - eye
        if d[0] <= 0.0 or float(np.linalg.norm(d)) > self.range:
            return False
        if abs(d[1]) > self.tan_half * d[0] or abs(d[2]) > self.tan_half * d[0]:
            return False
        return not bool(_segments_hit(eye[None], other[None], self.box_min, self.box_max)[0])

    def action(self, position: np.ndarray, target_xy: np.ndarray, others: Sequence[np.ndarray] = ()) -> int:
        return self.actions(position, target_xy, others)[0]

    def actions(self, position: np.ndarray, target_xy: np.ndarray,
                others: Sequence[np.ndarray] = ()) -> tuple[int, ...]:
        """Hover while another live UAV (``others``: their positions) is in view within range; else the
        wrapped teacher's moves."""
        return self.decide(position, target_xy, others)[0]

    def decide(self, position: np.ndarray, target_xy: np.ndarray,
               others: Sequence[np.ndarray]) -> tuple[tuple[int, ...], bool]:
        """``actions``, and whether the UAV waits for one of ``others`` (whatever its route's move would be)."""
        waits = any(self.sees(position, other) for other in others)
        moves = self.inner.actions(position, target_xy)
        return ((HOVER,) if waits and moves[0] != HOVER else moves), waits

    def flown(self, move: int) -> None:
        """The move the UAV took (see ``LookTeacher.flown``), for a wrapped teacher that follows it."""
        if hasattr(self.inner, "flown"):
            self.inner.flown(move)


TEACHERS = {"route": RouteTeacher, "street": StreetTeacher, "corridor": CorridorTeacher, "slide": SlideTeacher,
            "either": EitherTeacher, "sight": SightTeacher, "look": LookTeacher}
LAYERED = ("street", "corridor", "slide", "either", "sight", "look")
"""The teachers that fly a layer per UAV (``layer_steps``)."""
LAYERED_NAMES = f"{', '.join(repr(t) for t in LAYERED[:-1])} or {LAYERED[-1]!r}"
"""``LAYERED`` as an error message lists them."""


def layer_start(config, start: np.ndarray, layer_steps: int, index: int) -> np.ndarray:
    """Where the corridor teacher of UAV ``index`` plans from with ``layer_steps``: its take-off position raised by
    ``index * layer_steps`` vertical steps (it climbs there first, then plans around what stands that high), or a
    one-line error where that reaches the ceiling."""
    start = np.array(start, dtype=np.float64)
    start[2] += index * layer_steps * float(config.step_vertical_m)
    if layer_steps and start[2] + float(config.uav_radius_m) >= float(config.ceiling_m):
        raise ValueError(f"layer_steps = {layer_steps} puts UAV {index} at {start[2]:g} m, at or above the ceiling "
                         f"({config.ceiling_m:g} m less the UAV's radius): fewer steps are allowed")
    return start
"""The teachers by name, as ``swarm distill --teacher`` and ``swarm eval --teacher`` take them."""
MAX_LAYER_STEPS = 8
"""Most vertical steps between two UAVs' layers that ``layer_steps`` takes."""
MAX_GIVE_WAY_M = 30.0
"""Longest range of ``give_way_m``."""


def check_teacher(name: str, close_in_deg: float = 0.0, turn_margin_m: float = 0.0, layer_steps: int = 0,
                  give_way_m: float = 0.0) -> None:
    """A one-line ValueError for a teacher name or option that ``make_teacher`` would not take."""
    if name not in TEACHERS:
        raise ValueError(f"teacher = {name!r} is unknown: one of {', '.join(TEACHERS)} is allowed")
    if isinstance(layer_steps, bool) or not isinstance(layer_steps, int) or not 0 <= layer_steps <= MAX_LAYER_STEPS:
        raise ValueError(f"layer_steps = {layer_steps!r} is out of range: an integer 0 .. {MAX_LAYER_STEPS}")
    if layer_steps and name not in LAYERED:
        raise ValueError(f"layer_steps = {layer_steps!r} needs teacher = {LAYERED_NAMES}, not {name!r}")
    if isinstance(give_way_m, bool) or not isinstance(give_way_m, (int, float)) or not (
            0.0 <= give_way_m <= MAX_GIVE_WAY_M):
        raise ValueError(f"give_way_m = {give_way_m!r} is out of range: 0 .. {MAX_GIVE_WAY_M:g} (0: never)")
    for option, value, top, closed in (("close_in_deg", close_in_deg, 90.0, False),
                                       ("turn_margin_m", turn_margin_m, 2.0, True)):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
                0.0 <= value <= top if closed else 0.0 <= value < top):
            raise ValueError(f"{option} = {value!r} is out of range: 0 .. {top:g}" + ("" if closed else " (exclusive)"))
        if value and name != "street":
            raise ValueError(f"{option} = {value!r} needs teacher = 'street', not {name!r}")


def make_teacher(name: str, config, city, start: np.ndarray, close_in_deg: float = 0.0,
                 turn_margin_m: float = 0.0, layer_steps: int = 0, index: int = 0,
                 give_way_m: float = 0.0) -> RouteTeacher | StreetTeacher | GiveWay:
    """The teacher ``name`` of UAV number ``index`` for one episode, planned from its take-off position ``start``
    (wrapped in ``GiveWay`` where ``give_way_m`` is above 0)."""
    check_teacher(name, close_in_deg, turn_margin_m, layer_steps, give_way_m)
    if name == "street":
        teacher = StreetTeacher(config, city, start, close_in_deg=close_in_deg, turn_margin_m=turn_margin_m,
                                layer_steps=layer_steps, index=index)
    elif name in LAYERED:  # the corridor teachers: each UAV from its layer's start
        teacher = TEACHERS[name](config, city, layer_start(config, start, layer_steps, index))
    else:
        teacher = TEACHERS[name](config, city, start)
    return GiveWay(teacher, config, city, give_way_m) if give_way_m else teacher
