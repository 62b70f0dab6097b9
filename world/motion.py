"""UAV kinematics: discrete moves, checked along their whole segment against the city and each other.

A move is a straight segment travelled during one step. A UAV is a sphere of radius r. It stops at the
first contact with a building, the ground, the ceiling, the city's edge or another UAV (both moving at
once), so nothing can be passed through, however thin, whatever the step length. Contact with a building
is exact: the first time the sphere's centre comes within r of the box (the capsule swept by the sphere
touches it), so a UAV may pass a roof's edge or a corner closer than r along each axis, as long as its
distance to the edge stays above r.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from swarm.fabric import actions
from swarm.fabric.actions import ACTION_NAMES, HOVER, N_ACTIONS
from world.city import City
from world.config import WorldConfig
from world.prisms import first_sphere_prism_contact

__all__ = ["ACTION_NAMES", "HOVER", "N_ACTIONS", "action_deltas"]


def action_deltas(config: WorldConfig) -> np.ndarray:
    """(N_ACTIONS, 3) displacement of each action in one step; front is +x, left is +y, up is +z."""
    deltas = actions.action_deltas(config.step_horizontal_m, config.step_vertical_m)
    return np.array(deltas, dtype=np.float64)


@dataclass(frozen=True)
class Contact:
    """Where along its segment a UAV stopped, and against what."""

    t: float
    """Fraction of the segment travelled before contact, in 0..1."""
    what: str
    """'building', 'ground', 'ceiling', 'uav' or 'out_of_bounds'."""
    detail: str
    """Which one: a building index and kind, or a UAV name."""


def first_static_contact(p0: np.ndarray, d: np.ndarray, city: City, radius: float) -> Contact | None:
    """Earliest contact of the sphere moving from p0 by d with buildings, ground, ceiling or the city's edge."""
    best: Contact | None = None
    prisms = city.prisms
    if prisms is not None:
        t_building, index = first_sphere_prism_contact(p0, d, prisms, radius)
    else:
        t_building, index = first_sphere_box_contact(p0, d, city.box_min, city.box_max, radius)
    if t_building is not None:
        best = Contact(t_building, "building", f"{index}:{city.kinds[index]}")
    candidates = []
    if d[2] < 0:
        candidates.append(((radius - p0[2]) / d[2], "ground", "ground"))
    if d[2] > 0 and p0[2] + d[2] > city.ceiling_m + 1e-9:
        candidates.append(((city.ceiling_m - p0[2]) / d[2], "ceiling", "ceiling"))
    for axis, size in ((0, city.size_m[0]), (1, city.size_m[1])):
        if d[axis] < 0 and p0[axis] + d[axis] < 0:
            candidates.append(((0.0 - p0[axis]) / d[axis], "out_of_bounds", "xy"[axis] + "<0"))
        if d[axis] > 0 and p0[axis] + d[axis] > size:
            candidates.append(((size - p0[axis]) / d[axis], "out_of_bounds", "xy"[axis] + f">{size:g}"))
    for t, what, detail in candidates:
        if t <= 1.0 and (best is None or max(t, 0.0) < best.t):
            best = Contact(max(float(t), 0.0), what, detail)
    return best


def first_sphere_box_contact(
    p0: np.ndarray, d: np.ndarray, lo: np.ndarray, hi: np.ndarray, radius: float
) -> tuple[float | None, int]:
    """Earliest time in 0..1 at which a sphere of ``radius`` moving from p0 by d touches one of M boxes
    (lo, hi: (M, 3) corners), and that box; (None, -1) if it touches none.

    The sphere touches a box when its centre enters the box grown by r with rounded edges and corners
    (the points within r of the box). The slab test against the box grown by r finds every box that can
    be touched, and is exact where the centre enters through a face; an entry into the grown box's edge
    or corner region is refined against the rounded shape: the box grown along one axis at a time, the
    cylinders of radius r around its 12 edges and the spheres around its 8 corners.
    """
    t_enter, hit = _box_entries(p0, d, lo - radius, hi + radius)
    if not hit.any():
        return None, -1
    enter = np.where(hit, np.maximum(t_enter, 0.0), np.inf)
    at = p0 + enter[hit, None] * d
    outside = ((at < lo[hit] - 1e-12) | (at > hi[hit] + 1e-12)).sum(axis=1)
    corner = outside >= 2
    if corner.any():
        rows = np.flatnonzero(hit)[corner]
        enter[rows] = _rounded_box_entries(p0, d, lo[rows], hi[rows], radius)
    index = int(np.argmin(enter))
    if not np.isfinite(enter[index]):
        return None, -1
    return float(enter[index]), index


def _box_entries(p0: np.ndarray, d: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Slab test of one segment against M boxes: each box's entry time and whether the segment meets it in 0..1."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (lo - p0) / d
        t2 = (hi - p0) / d
    t_near = np.minimum(t1, t2)
    t_far = np.maximum(t1, t2)
    still = d == 0
    inside = (p0 >= lo) & (p0 <= hi)
    # An axis the segment does not move along either always overlaps (inside the slab) or never does.
    t_near = np.where(still, np.where(inside, -np.inf, np.inf), t_near)
    t_far = np.where(still, np.where(inside, np.inf, -np.inf), t_far)
    enter = t_near.max(axis=-1)
    leave = t_far.min(axis=-1)
    return enter, (enter <= leave) & (leave >= 0.0) & (enter <= 1.0)


def _rounded_box_entries(p0: np.ndarray, d: np.ndarray, lo: np.ndarray, hi: np.ndarray, r: float) -> np.ndarray:
    """(K,) first time in 0..1 at which the segment comes within r of each of K boxes (inf: never)."""
    best = np.full(len(lo), np.inf)
    for axis in range(3):
        # The face slabs: the box grown by r along one axis only.
        grow = np.zeros(3)
        grow[axis] = r
        enter, hit = _box_entries(p0, d, lo - grow, hi + grow)
        best = np.minimum(best, np.where(hit, np.maximum(enter, 0.0), np.inf))
    corners = np.stack([lo, hi])  # (2, K, 3)
    for axis in range(3):
        # The edges along ``axis``: cylinders of radius r around the 4 lines at the other axes' corners.
        a, b = [k for k in range(3) if k != axis]
        for ia, ib in itertools.product((0, 1), repeat=2):
            ca, cb = corners[ia, :, a], corners[ib, :, b]
            t = _first_within(np.stack([p0[a] - ca, p0[b] - cb], axis=-1), np.array([d[a], d[b]]), r)
            along = p0[axis] + np.where(np.isfinite(t), t, 0.0) * d[axis]
            ok = np.isfinite(t) & (along >= lo[:, axis]) & (along <= hi[:, axis])
            best = np.minimum(best, np.where(ok, t, np.inf))
    for pick in itertools.product((0, 1), repeat=3):
        corner = np.stack([corners[pick[k], :, k] for k in range(3)], axis=-1)
        best = np.minimum(best, _first_within(p0 - corner, d, r))
    return best


def _first_within(rel: np.ndarray, v: np.ndarray, r: float) -> np.ndarray:
    """(K,) first time in 0..1 at which rel + t v (rel: (K, n), v: (n,)) has length <= r (inf: never)."""
    c = (rel * rel).sum(axis=-1) - r * r
    a = float(v @ v)
    b = 2.0 * (rel @ v)
    if a == 0.0:
        return np.where(c <= 0.0, 0.0, np.inf)
    disc = b * b - 4.0 * a * c
    with np.errstate(invalid="ignore"):
        t = (-b - np.sqrt(disc)) / (2.0 * a)
    ok = (disc >= 0.0) & (t <= 1.0) & (t + np.sqrt(np.maximum(disc, 0.0)) / a >= 0.0)
    return np.where(c <= 0.0, 0.0, np.where(ok, np.maximum(t, 0.0), np.inf))


def _earliest_pair_contact(
    pi: np.ndarray, di: np.ndarray, si: float, pj: np.ndarray, dj: np.ndarray, sj: float, dist: float
) -> float | None:
    """First time in 0..1 at which two UAVs, each stopping at its own stop time, come closer than dist."""
    marks = sorted({0.0, si, sj, 1.0})
    for a, b in itertools.pairwise(marks):
        qi = pi + min(a, si) * di
        qj = pj + min(a, sj) * dj
        vi = di if a < si else np.zeros(3)
        vj = dj if a < sj else np.zeros(3)
        rel, vel = qi - qj, vi - vj
        c = float(rel @ rel) - dist * dist
        if c < 0:
            return a
        aa = float(vel @ vel)
        if aa == 0.0:
            continue
        bb = 2.0 * float(rel @ vel)
        disc = bb * bb - 4.0 * aa * c
        if disc < 0:
            continue
        tau = (-bb - np.sqrt(disc)) / (2.0 * aa)
        if 0.0 <= tau <= b - a:
            return a + float(tau)
    return None


def resolve_moves(
    positions: np.ndarray, deltas: np.ndarray, names: list[str], city: City, radius: float,
    static: dict[int, Contact | None] | None = None,
) -> tuple[np.ndarray, list[Contact | None], np.ndarray]:
    """Move every UAV along its segment at once.

    Returns the end positions, each UAV's contact (None if it flew the whole segment freely) and the
    fraction of its segment each one travelled. ``static``: the UAVs (by row) whose `first_static_contact` on
    these very segments is known already, with it.
    """
    n = len(positions)
    known = static or {}
    contacts: list[Contact | None] = [known[i] if i in known else first_static_contact(positions[i], deltas[i], city,
                                                                                         radius) for i in range(n)]
    stop = np.array([c.t if c is not None else 1.0 for c in contacts])
    for _ in range(4 * n * n + 1):
        earliest: tuple[float, int, int] | None = None
        for i, j in itertools.combinations(range(n), 2):
            t = _earliest_pair_contact(positions[i], deltas[i], stop[i], positions[j], deltas[j], stop[j], 2.0 * radius)
            if t is not None and (t < stop[i] or t < stop[j]) and (earliest is None or t < earliest[0]):
                earliest = (t, i, j)
        if earliest is None:
            break
        t, i, j = earliest
        for me, other in ((i, j), (j, i)):
            if t < stop[me] or contacts[me] is None:
                stop[me] = min(stop[me], t)
                contacts[me] = Contact(t, "uav", names[other])
    ends = positions + stop[:, None] * deltas
    return ends, contacts, stop


def segment_point_distance_xy(p0: np.ndarray, p1: np.ndarray, q: np.ndarray) -> float:
    """Horizontal distance from point q to the segment p0..p1."""
    a, b, c = p0[:2], p1[:2], q[:2]
    ab = b - a
    denom = float(ab @ ab)
    t = 0.0 if denom == 0.0 else float(np.clip((c - a) @ ab / denom, 0.0, 1.0))
    return float(np.linalg.norm(a + t * ab - c))
