"""Exact contact of the swept sphere with extruded footprints, against shapely's exact distances."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from world import generate_city, load_scenario
from world.motion import first_static_contact
from world.prisms import Prisms, distances_to_prisms, first_sphere_prism_contact

R = 0.7


class Reference:
    """First contact of a horizontal or vertical move with prisms, from shapely's exact 2D distances.

    The distance from the travelled part of a move, [p0, p0 + t d], to a prism never grows with t; the first
    contact is where it falls to r, found by bisection. For a horizontal move at height z it is
    hypot(distance of the 2D segment to the footprint, max(0, z - h)); for a vertical move at (x, y),
    hypot(distance of the point to the footprint, max(0, lowest z - h)).
    """

    def __init__(self, footprints, heights) -> None:
        self.polygons = np.array([shapely.Polygon(f) for f in footprints], dtype=object)
        self.heights = np.asarray(heights, dtype=np.float64)
        self.tree = shapely.STRtree(self.polygons)

    def distance_upto(self, p0: np.ndarray, d: np.ndarray, t: float, near: np.ndarray) -> float:
        p1 = p0 + t * d
        if d[2] == 0.0:
            geometry = shapely.LineString([p0[:2], p1[:2]]) if t > 0 and np.any(d[:2]) else shapely.Point(p0[:2])
            dz = np.maximum(0.0, p0[2] - self.heights[near])
        else:
            geometry = shapely.Point(p0[:2])
            dz = np.maximum(0.0, min(p0[2], p1[2]) - self.heights[near])
        dxy = shapely.distance(self.polygons[near], geometry)
        return float(np.min(np.hypot(dxy, dz))) if len(near) else np.inf

    def first_contact(self, p0: np.ndarray, d: np.ndarray, r: float) -> float | None:
        # Candidates by a generous buffer: a polygonal buffer falls short of the round one by up to 2%.
        reach = shapely.LineString([p0[:2], (p0 + d)[:2]]).buffer(r + 0.1) if np.any(d[:2]) else \
            shapely.Point(p0[:2]).buffer(r + 0.1)
        near = self.tree.query(reach, predicate="intersects")
        if self.distance_upto(p0, d, 1.0, near) > r:
            return None
        if self.distance_upto(p0, d, 0.0, near) <= r:
            return 0.0
        lo, hi = 0.0, 1.0
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            if self.distance_upto(p0, d, mid, near) <= r:
                hi = mid
            else:
                lo = mid
        return hi

    def touches(self, p0s: np.ndarray, ds: np.ndarray, r: float) -> np.ndarray:
        """(N,) whether each whole move comes within r of a prism, for many moves at once."""
        p1s = p0s + ds
        moving = np.any(ds[:, :2] != 0.0, axis=1)
        geometries = np.where(moving, shapely.linestrings(np.stack([p0s[:, :2], p1s[:, :2]], axis=1)),
                              shapely.points(p0s[:, :2]))
        lowest = np.minimum(p0s[:, 2], p1s[:, 2])
        best = np.full(len(p0s), np.inf)
        for polygon, height in zip(self.polygons, self.heights, strict=True):
            dxy = shapely.distance(polygon, geometries)
            best = np.minimum(best, np.hypot(dxy, np.maximum(0.0, lowest - height)))
        return best <= r


def _moves(rng: np.random.Generator, n: int, size: tuple[float, float], ceiling: float):
    """Random starts anywhere, with the world's own moves (4 m across, 1.6 m up or down) and moves in any
    horizontal direction and length (as a vehicle's flown step in the hardware-in-the-loop world)."""
    p0 = np.stack([rng.uniform(0, size[0], n), rng.uniform(0, size[1], n), rng.uniform(0.8, ceiling, n)], axis=1)
    kind = rng.integers(3, size=n)
    d = np.zeros((n, 3))
    axis = rng.integers(2, size=n)
    d[np.arange(n), axis] = rng.choice([-4.0, 4.0], size=n)
    vertical = kind == 1
    d[vertical] = 0.0
    d[vertical, 2] = rng.choice([-1.6, 1.6], size=int(vertical.sum()))
    free = kind == 2
    angle = rng.uniform(0, 2 * np.pi, int(free.sum()))
    length = rng.uniform(0.0, 8.0, int(free.sum()))
    d[free] = np.stack([length * np.cos(angle), length * np.sin(angle), np.zeros(len(angle))], axis=1)
    return p0, d


def test_no_disagreement_with_the_exact_reference_over_40000_moves_in_real_districts():
    """Every move: touches or not, as the reference says; a sample of the touching ones: at the same point."""
    config = load_scenario("helsinki-held-out")
    rng = np.random.default_rng(2026)
    moves, hits, disagreements, time_errors = 0, 0, 0, []
    for seed in (0, 1, 2, 3):
        city = generate_city(config.replace(city_seed=seed, city_seeds=""))
        reference = Reference(city.footprints, city.box_max[:, 2])
        p0s, ds = _moves(rng, 10_000, city.size_m, city.ceiling_m)
        expected = reference.touches(p0s, ds, R)
        found = np.array([first_sphere_prism_contact(p0, d, city.prisms, R)[0] for p0, d in zip(p0s, ds, strict=True)],
                         dtype=object)
        touched = np.array([t is not None for t in found])
        moves += len(p0s)
        hits += int(touched.sum())
        disagreements += int((touched != expected).sum())
        for k in rng.choice(np.flatnonzero(touched & expected), size=100, replace=False):
            time_errors.append(abs(found[k] - reference.first_contact(p0s[k], ds[k], R)))
    assert moves == 40_000
    assert disagreements == 0
    assert hits > 4_000  # a good share of the moves touch a building
    assert len(time_errors) == 400 and max(time_errors) < 1e-6  # and where they do, at the same point


def _l_shape() -> np.ndarray:
    """An L: a 12 m x 12 m square without its north-east 8 m x 8 m quarter; its concave corner at (4, 4)."""
    return np.array([[0.0, 0.0], [12.0, 0.0], [12.0, 4.0], [4.0, 4.0], [4.0, 12.0], [0.0, 12.0]])


def test_a_uav_cannot_pass_through_a_concave_corner_but_flies_in_the_notch():
    prisms = Prisms.from_footprints([_l_shape()], np.array([25.0]))
    # In the notch, a bounding box would be in the way; the L is not.
    assert first_sphere_prism_contact(np.array([8.0, 8.0, 10.0]), np.array([0.0, 2.0, 0.0]), prisms, R)[0] is None
    # Diagonally into the concave corner: stopped where the sphere meets the nearer wall (both at once here).
    t, index = first_sphere_prism_contact(np.array([8.0, 8.0, 10.0]), np.array([-4.0, -4.0, 0.0]), prisms, R)
    assert index == 0 and t == pytest.approx((4.0 - R) / 4.0)
    # A long move from the notch through the corner and out the far side never gets through.
    t, _ = first_sphere_prism_contact(np.array([10.0, 10.0, 10.0]), np.array([-12.0, -12.0, 0.0]), prisms, R)
    stop = np.array([10.0, 10.0, 10.0]) + t * np.array([-12.0, -12.0, 0.0])
    assert distances_to_prisms(stop[None], prisms)[0] == pytest.approx(R)
    # Over the roof, with the roof's corner in reach: the sphere clips the convex corner at (12, 0, 25).
    t, _ = first_sphere_prism_contact(np.array([12.5, -2.0, 25.3]), np.array([0.0, 4.0, 0.0]), prisms, R)
    assert t is not None
    assert first_sphere_prism_contact(np.array([12.5, -2.0, 25.6]), np.array([0.0, 4.0, 0.0]), prisms, R)[0] is None


def test_moves_in_any_direction_agree_with_dense_distances():
    """3D diagonal moves above the ground (no closed reference): the contact point is at distance r, and every
    point before it is farther."""
    prisms = Prisms.from_footprints([_l_shape(), _l_shape() + 20.0], np.array([25.0, 8.0]))
    rng = np.random.default_rng(5)
    checked = 0
    for _ in range(600):
        p0 = rng.uniform([-4, -4, 0.8], [36, 36, 30])
        d = rng.normal(size=3) * 10.0
        d[2] = max(d[2], 1.0 - p0[2])  # above the ground all along: the ground is met first, and tested apart
        if distances_to_prisms(p0[None], prisms)[0] <= R:
            continue
        t, _ = first_sphere_prism_contact(p0, d, prisms, R)
        ts = np.linspace(0.0, 1.0 if t is None else t, 80, endpoint=t is None)
        assert distances_to_prisms(p0 + ts[:, None] * d, prisms).min() > R - 1e-9
        if t is not None:
            assert distances_to_prisms((p0 + t * d)[None], prisms)[0] == pytest.approx(R, abs=1e-7)
            checked += 1
    assert checked > 40


def test_the_world_stops_a_uav_at_a_real_building():
    config = load_scenario("helsinki")
    city = generate_city(config)
    # Fly east along a row of the district until something stops the UAV: it stops at r from a footprint.
    for y in np.arange(20.0, 190.0, 7.0):
        p = np.array([5.0, y, 10.0])
        contact = first_static_contact(p, np.array([190.0, 0.0, 0.0]), city, R)
        if contact is not None and contact.what == "building":
            stop = p + contact.t * np.array([190.0, 0.0, 0.0])
            assert distances_to_prisms(stop[None], city.prisms)[0] == pytest.approx(R, abs=1e-7)
            return
    raise AssertionError("no building met along any row")
