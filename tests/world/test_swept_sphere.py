"""Building contact is exact: the first time the moving sphere's centre comes within its radius of a box,
edges and corners included (the capsule swept along a move against the box), not a box grown by the radius."""

from __future__ import annotations

import numpy as np
import pytest

from world.motion import first_sphere_box_contact

UP, DOWN, FRONT, BACK, LEFT, RIGHT, HOVER = range(7)
VILLA = ((14.0, 10.0, 0.0), (18.0, 30.0, 5.0))


def box_distance(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Distance of each point to the box (0 inside)."""
    return np.linalg.norm(np.maximum(np.maximum(lo - points, points - hi), 0.0), axis=-1)


def test_passing_a_roof_edge_with_more_than_the_radius_is_free(make_field):
    # 0.6 m beside and 0.6 m above the villa's roof edge: 0.849 m from it, more than the 0.7 m radius, though
    # within 0.7 m of the edge along x and along z.
    env = make_field([VILLA], starts=((18.6, 20.0, 5.6),))
    assert env.config.uav_radius_m == 0.7
    env.reset(seed=0)
    for action in (LEFT, RIGHT, RIGHT):
        _, rewards, terms, _, infos = env.step({"uav_0": action})
        assert not terms["uav_0"], infos["uav_0"]
        assert rewards["uav_0"] > -20.0


def test_closer_than_the_radius_to_the_edge_is_a_collision(make_field):
    # 0.45 m beside the roof edge, moving down: the sphere stops when it is 0.7 m from the edge, above the grown box's
    # top (5.7 m), where a box grown by the radius would have stopped it.
    env = make_field([VILLA], starts=((18.45, 20.0, 6.5),))
    env.reset(seed=0)
    _, rewards, terms, _, infos = env.step({"uav_0": DOWN})
    assert terms["uav_0"] and infos["uav_0"]["collided_with"] == "building" and rewards["uav_0"] == -20.0
    stop = env.positions[0]
    assert np.hypot(stop[0] - 18.0, stop[2] - 5.0) == pytest.approx(0.7, abs=1e-9)
    assert stop[2] == pytest.approx(5.0 + np.sqrt(0.7**2 - 0.45**2)) and stop[2] < 5.7


def test_a_corner_is_a_sphere():
    lo, hi = np.array([[0.0, 0.0, 0.0]]), np.array([[1.0, 1.0, 1.0]])
    # Along the diagonal towards the corner (1, 1, 1): contact at distance r from the corner, not at the grown box.
    p0 = np.array([3.0, 3.0, 3.0])
    d = np.array([-2.0, -2.0, -2.0])
    t, index = first_sphere_box_contact(p0, d, lo, hi, 0.7)
    assert index == 0
    contact = p0 + t * d
    assert np.linalg.norm(contact - 1.0) == pytest.approx(0.7)
    # Along y, 0.5 m beside and 0.5 m above the top edge at x = 1, z = 1: 0.707 m from it, never within 0.7 m,
    # though inside the box grown by 0.7 m the whole way.
    t, index = first_sphere_box_contact(np.array([1.5, -2.0, 1.5]), np.array([0.0, 6.0, 0.0]), lo, hi, 0.7)
    assert (t, index) == (None, -1)
    # A box that is not met at all, and no boxes.
    assert first_sphere_box_contact(np.array([5.0, 5.0, 5.0]), np.array([1.0, 0.0, 0.0]), lo, hi, 0.7) == (None, -1)
    empty = np.zeros((0, 3))
    assert first_sphere_box_contact(p0, d, empty, empty, 0.7) == (None, -1)


def test_agrees_with_dense_sampling_of_the_distance():
    rng = np.random.default_rng(7)
    radius = 0.7
    checked = grazing = hits = 0
    steps = np.linspace(0.0, 1.0, 40_001)
    for _ in range(1500):
        lo = rng.uniform(-3.0, 3.0, (3, 3))
        hi = lo + rng.uniform(0.2, 4.0, (3, 3))
        p0 = rng.uniform(-6.0, 6.0, 3)
        d = rng.uniform(-6.0, 6.0, 3) * (rng.random(3) < 0.8)
        t, index = first_sphere_box_contact(p0, d, lo, hi, radius)
        points = p0 + steps[:, None] * d
        distances = np.stack([box_distance(points, lo[k], hi[k]) for k in range(3)])  # (boxes, samples)
        within = distances <= radius
        if abs(distances.min() - radius) < 1e-3:
            grazing += 1  # a touch too shallow for the samples to decide
            continue
        checked += 1
        if not within.any():
            assert t is None, (p0, d, lo, hi)
            continue
        hits += 1
        assert t is not None, (p0, d, lo, hi)
        first = steps[np.flatnonzero(within.any(axis=0))[0]]
        assert first - 1 / 40_000 - 1e-9 <= t <= first + 1e-9
        # The box it names is touched then: at distance r, or within r from the start.
        distance = box_distance(p0 + t * d, lo[index], hi[index])
        assert distance == pytest.approx(radius, abs=1e-6) if t > 0 else distance <= radius
    assert checked > 1200 and grazing < 100 and 100 < hits < checked - 100
