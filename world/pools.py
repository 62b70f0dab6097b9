"""World distributions: pools of cities and regions of starts, drawn from each episode's seed.

A config names a pool with ``city_seeds``: ``"1000-1015"`` (a range), ``"3,9,12"`` (a list), both mixed
(``"1000-1007,2000"``), or ``"fresh"`` (a new city every episode, any seed from ``FRESH_FIRST_SEED`` up).
An empty string keeps the one city of ``city_seed``. Each episode's city is the first draw of the Generator
that the episode's seed starts, so the same episode seed always gives the same city, and a run that resumes
at an episode gets that episode's city.

City seeds are split in two families that never meet:

- ``HELD_OUT_CITY_SEEDS`` (0-999): for evaluation only; ``s1``'s and ``s2``'s city 7 is one of them;
- ``VALIDATION_CITY_SEEDS`` (500000-500999): for choosing recipes and checkpoints, never for training;
- training pools: seeds from ``TRAINING_FIRST_SEED`` (1000) up; ``fresh`` draws from 1,000,000 up.

A start region (``start_region = [x_min, y_min, x_max, y_max]``) replaces the fixed starts: each UAV's start
is drawn uniformly from it, at its own altitude from ``starts``, never inside or within ``START_CLEARANCE_M``
of a building, and at least ``start_separation_m`` from every other UAV's start.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

HELD_OUT_CITY_SEEDS = "0-999"
"""City seeds kept for evaluation: no shipped training scenario draws from them."""
VALIDATION_CITY_SEEDS = "500000-500999"
"""City seeds kept for choosing recipes and checkpoints: no shipped training scenario draws from them, and
held-out figures are not used to choose."""
TRAINING_FIRST_SEED = 1000
"""Lowest city seed a training pool may hold."""
FRESH_FIRST_SEED = 1_000_000
"""Lowest seed of the ``fresh`` pool (a new city every episode)."""
MAX_CITY_SEED = 2**31 - 1
START_CLEARANCE_M = 0.5
"""Gap kept between a drawn start's sphere and the nearest building, beyond the UAV's radius."""
START_TRIES = 2000
"""Draws per UAV before a start region is declared too crowded."""
CITY_REDRAWS = 8
"""How many more cities of its pool an episode draws where no start can be placed in the one drawn."""


class NoStartError(ValueError):
    """No start could be drawn in a city's start region (``sample_starts``)."""


@dataclass(frozen=True)
class CityPool:
    """A set of city seeds as sorted, disjoint, inclusive ranges; ``draw`` picks one uniformly."""

    ranges: tuple[tuple[int, int], ...]
    spec: str

    @property
    def size(self) -> int:
        return sum(hi - lo + 1 for lo, hi in self.ranges)

    def __contains__(self, seed: object) -> bool:
        return isinstance(seed, int | np.integer) and any(lo <= seed <= hi for lo, hi in self.ranges)

    def seeds(self, limit: int = 100_000) -> list[int]:
        """Every seed, in order; refuses a pool larger than ``limit``."""
        if self.size > limit:
            raise ValueError(f"city pool {self.spec!r} holds {self.size} seeds, more than {limit} to list")
        return [seed for lo, hi in self.ranges for seed in range(lo, hi + 1)]

    def draw(self, rng: np.random.Generator) -> int:
        """One seed, uniformly over the pool: one draw of ``rng``."""
        k = int(rng.integers(self.size))
        for lo, hi in self.ranges:
            if k <= hi - lo:
                return lo + k
            k -= hi - lo + 1
        raise AssertionError("unreachable: k < size")

    def overlaps(self, other: CityPool) -> bool:
        return any(a <= d and c <= b for a, b in self.ranges for c, d in other.ranges)


def parse_city_seeds(spec: str) -> CityPool:
    """A pool from ``"A-B"``, ``"A,B,C"``, a mix of both, or ``"fresh"``; one-line ValueError otherwise."""
    if not isinstance(spec, str) or not spec.strip():
        raise ValueError(f"city_seeds={spec!r} is empty: give a range A-B, a list A,B,C or 'fresh'")
    text = spec.strip()
    if text == "fresh":
        return CityPool(((FRESH_FIRST_SEED, MAX_CITY_SEED),), text)
    ranges: list[tuple[int, int]] = []
    for item in text.split(","):
        item = item.strip()
        lo_text, dash, hi_text = item.partition("-")
        try:
            lo = int(lo_text)
            hi = int(hi_text) if dash else lo
        except ValueError:
            raise ValueError(
                f"city_seeds={spec!r}: {item!r} is not a seed or a range A-B of seeds "
                "(allowed: '1000-1015', '3,9,12', 'fresh')"
            ) from None
        if not 0 <= lo <= hi <= MAX_CITY_SEED:
            raise ValueError(f"city_seeds={spec!r}: {item!r} is out of range: 0 <= A <= B <= {MAX_CITY_SEED}")
        ranges.append((lo, hi))
    ranges.sort()
    merged: list[tuple[int, int]] = []
    for lo, hi in ranges:
        if merged and lo <= merged[-1][1] + 1:
            merged[-1] = (merged[-1][0], max(merged[-1][1], hi))
        else:
            merged.append((lo, hi))
    return CityPool(tuple(merged), text)


HELD_OUT = parse_city_seeds(HELD_OUT_CITY_SEEDS)
VALIDATION = parse_city_seeds(VALIDATION_CITY_SEEDS)


def is_training_pool(pool: CityPool) -> bool:
    """Whether a pool keeps off the held-out seeds (every seed >= TRAINING_FIRST_SEED) and the validation ones."""
    return not pool.overlaps(HELD_OUT) and not pool.overlaps(VALIDATION)


def sample_starts(
    region: tuple[float, float, float, float],
    altitudes: list[float],
    separation_m: float,
    clear_of: object,
    rng: np.random.Generator,
) -> np.ndarray:
    """(N, 3) starts drawn uniformly in ``region``, one per altitude, each clear of buildings and of the others.

    ``clear_of(point) -> bool`` says whether a point keeps its clearance from every building (the world gives
    it the city). Draws are taken two numbers at a time from ``rng``, in UAV order.
    """
    x0, y0, x1, y1 = region
    starts = np.zeros((len(altitudes), 3))
    for i, z in enumerate(altitudes):
        for _ in range(START_TRIES):
            x, y = rng.uniform((x0, y0), (x1, y1))
            point = np.array([x, y, z])
            if not clear_of(point):
                continue
            if i and np.min(np.linalg.norm(starts[:i] - point, axis=1)) < separation_m:
                continue
            starts[i] = point
            break
        else:
            raise NoStartError(
                f"no start for UAV {i} in start_region={tuple(region)} after {START_TRIES} draws: the region is "
                f"too crowded for start_separation_m={separation_m} or covered by buildings"
            )
    return starts


__all__ = [
    "FRESH_FIRST_SEED",
    "HELD_OUT",
    "HELD_OUT_CITY_SEEDS",
    "CITY_REDRAWS",
    "START_CLEARANCE_M",
    "TRAINING_FIRST_SEED",
    "VALIDATION",
    "VALIDATION_CITY_SEEDS",
    "CityPool",
    "NoStartError",
    "is_training_pool",
    "parse_city_seeds",
    "sample_starts",
]
