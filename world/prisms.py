"""Exact contact of a moving sphere with buildings that are extruded polygons (prisms), concave ones included.

A prism is a footprint polygon (its outer ring, in metres) standing on the ground from z = 0 to its roof at
height h. The distance from a point p to it is ``sqrt(d_xy(p)^2 + max(0, z - h)^2)``, where ``d_xy`` is the
horizontal distance to the filled footprint (0 inside it). A sphere of radius r moving from p0 by d first
touches the prism at the first time t in 0..1 at which that distance falls to r.

The set of points within r of a prism is the union of

- the footprint extruded from below the ground to h + r (the roof, touched from above),
- for each side wall (an edge of the footprint from a to b, standing from 0 to h): the wall's slab (points
  whose projection falls on the wall and whose distance to its plane is at most r, below the roof),
- the cylinder of radius r around each roof edge (the wall's top edge), between its ends,
- the vertical cylinder of radius r around each corner of the footprint, below the roof,
- the sphere of radius r around each roof corner.

Each part's first entry time is exact for that part, or later than the union's first entry where it is not
(a segment that enters a part through another part's region enters that part first). The minimum over the
parts is the exact first contact. A segment whose start is already within r of a prism touches it at t = 0.

The footprints' holes (courtyards) are filled: a UAV treats a building with a courtyard as one solid block.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FAR_BELOW = -1.0e9
"""The walls' slabs and the corners' cylinders have no lower end: the ground is below them, and it is met first."""


@dataclass(frozen=True)
class Prisms:
    """The edges of M footprints in flat arrays, with each edge's building, for vectorised contact tests."""

    heights: np.ndarray
    """(M,) roof heights."""
    lo: np.ndarray
    """(M, 3) lower corners of the prisms' bounding boxes (z = 0)."""
    hi: np.ndarray
    """(M, 3) upper corners of the prisms' bounding boxes (z = the roof)."""
    a: np.ndarray
    """(E, 2) start of each edge; the footprint's corners, each once."""
    b: np.ndarray
    """(E, 2) end of each edge."""
    building: np.ndarray
    """(E,) index of the prism each edge belongs to."""
    first_edge: np.ndarray
    """(M + 1,) edges of prism k are first_edge[k]:first_edge[k + 1]."""
    length: np.ndarray
    """(E,) length of each edge."""
    along: np.ndarray
    """(E, 2) unit vector from a to b."""
    normal: np.ndarray
    """(E, 2) unit normal of each edge (along turned a quarter left)."""

    @staticmethod
    def from_footprints(footprints: list[np.ndarray] | tuple[np.ndarray, ...], heights: np.ndarray) -> Prisms:
        rings = [_clean_ring(np.asarray(f, dtype=np.float64)) for f in footprints]
        heights = np.asarray(heights, dtype=np.float64).reshape(-1)
        if len(rings) != len(heights):
            raise ValueError(f"{len(rings)} footprints but {len(heights)} heights")
        counts = np.array([len(r) for r in rings], dtype=np.int64)
        first = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        a = np.concatenate(rings) if rings else np.zeros((0, 2))
        b = np.concatenate([np.roll(r, -1, axis=0) for r in rings]) if rings else np.zeros((0, 2))
        lo = np.array([[*r.min(axis=0), 0.0] for r in rings]).reshape(-1, 3)
        hi = np.array([[*r.max(axis=0), h] for r, h in zip(rings, heights, strict=True)]).reshape(-1, 3)
        length = np.linalg.norm(b - a, axis=1)
        along = (b - a) / length[:, None]
        normal = np.stack([-along[:, 1], along[:, 0]], axis=1)
        return Prisms(heights, lo, hi, a, b, np.repeat(np.arange(len(rings)), counts), first, length, along, normal)


def _clean_ring(ring: np.ndarray) -> np.ndarray:
    """A ring without its closing vertex and repeated vertices, at least 3 corners."""
    if ring.ndim != 2 or ring.shape[1] != 2:
        raise ValueError(f"a footprint is an (K, 2) array of corners, got shape {ring.shape}")
    if len(ring) > 1 and np.allclose(ring[0], ring[-1]):
        ring = ring[:-1]
    keep = np.ones(len(ring), dtype=bool)
    keep[1:] = np.any(np.abs(np.diff(ring, axis=0)) > 1e-9, axis=1)
    ring = ring[keep]
    if len(ring) < 3:
        raise ValueError("a footprint needs at least 3 distinct corners")
    return ring


def first_sphere_prism_contact(p0: np.ndarray, d: np.ndarray, prisms: Prisms,
                               radius: float) -> tuple[float | None, int]:
    """Earliest time in 0..1 at which a sphere of ``radius`` moving from p0 by d touches one of the prisms,
    and that prism's index; (None, -1) if it touches none."""
    p0 = np.asarray(p0, dtype=np.float64)
    d = np.asarray(d, dtype=np.float64)
    r = float(radius)
    enter, hit = _slab_entries(p0, d, prisms.lo - r, prisms.hi + r)
    if not hit.any():
        return None, -1
    rows = np.flatnonzero(hit)
    edges = np.flatnonzero(hit[prisms.building])
    local = (np.cumsum(hit) - 1)[prisms.building[edges]]
    best = np.full(len(rows), np.inf)
    np.minimum.at(best, local, _edge_entries(p0, d, prisms, edges, prisms.heights[prisms.building[edges]], r))
    best = np.minimum(best, _roof_entries(p0, d, prisms, rows, edges, local, r))
    k = int(np.argmin(best))
    if not np.isfinite(best[k]):
        return None, -1
    return float(best[k]), int(rows[k])


def _slab_entries(p0: np.ndarray, d: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Entry time of segments (rows of p0, d, or one shared) into boxes lo..hi, and whether they meet in 0..1."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (lo - p0) / d
        t2 = (hi - p0) / d
    still = np.broadcast_to(d == 0, t1.shape)
    inside = (p0 >= lo) & (p0 <= hi)
    t_near = np.where(still, np.where(inside, -np.inf, np.inf), np.minimum(t1, t2))
    t_far = np.where(still, np.where(inside, np.inf, -np.inf), np.maximum(t1, t2))
    enter = t_near.max(axis=-1)
    leave = t_far.min(axis=-1)
    return enter, (enter <= leave) & (leave >= 0.0) & (enter <= 1.0)


def _first_within(rel: np.ndarray, vel: np.ndarray, r: float) -> np.ndarray:
    """(K,) first time in 0..1 at which rel + t vel (both (K, n)) has length <= r (inf: never)."""
    c = (rel * rel).sum(axis=-1) - r * r
    a = (vel * vel).sum(axis=-1)
    b = 2.0 * (rel * vel).sum(axis=-1)
    disc = b * b - 4.0 * a * c
    with np.errstate(invalid="ignore", divide="ignore"):
        root = np.sqrt(np.maximum(disc, 0.0))
        t = (-b - root) / (2.0 * a)
        t_out = (-b + root) / (2.0 * a)
    ok = (a > 0.0) & (disc >= 0.0) & (t <= 1.0) & (t_out >= 0.0)
    return np.where(c <= 0.0, 0.0, np.where(ok, np.maximum(t, 0.0), np.inf))


def _edge_entries(p0: np.ndarray, d: np.ndarray, prisms: Prisms, edges: np.ndarray, h: np.ndarray,
                  r: float) -> np.ndarray:
    """(E,) first contact time with each edge's wall slab, roof edge, corner cylinder and roof corner."""
    a, length, along, normal = prisms.a[edges], prisms.length[edges], prisms.along[edges], prisms.normal[edges]
    rel = p0[None, :2] - a
    u0, v0 = (rel * along).sum(axis=1), (rel * normal).sum(axis=1)
    du, dv = along @ d[:2], normal @ d[:2]
    z0, dz = p0[2], d[2]
    n = len(a)
    # The wall's slab: u in 0..L, v in -r..r, z below the roof, in the wall's own frame.
    start = np.stack([u0, v0, np.full(n, z0)], axis=1)
    vel = np.stack([du, dv, np.full(n, dz)], axis=1)
    lo = np.stack([np.zeros(n), np.full(n, -r), np.full(n, FAR_BELOW)], axis=1)
    hi = np.stack([length, np.full(n, r), h], axis=1)
    enter, hit = _slab_entries(start, vel, lo, hi)
    best = np.where(hit, np.maximum(enter, 0.0), np.inf)
    # The roof edge: within r of the line (v, z - h) = 0, between the edge's ends.
    t = _first_within(np.stack([v0, z0 - h], axis=1), np.stack([dv, np.full(n, dz)], axis=1), r)
    u = u0 + np.where(np.isfinite(t), t, 0.0) * du
    best = np.minimum(best, np.where(np.isfinite(t) & (u >= 0.0) & (u <= length), t, np.inf))
    # The corner's vertical cylinder below the roof.
    t = _first_within(rel, np.broadcast_to(d[:2], rel.shape), r)
    z = z0 + np.where(np.isfinite(t), t, 0.0) * dz
    best = np.minimum(best, np.where(np.isfinite(t) & (z <= h), t, np.inf))
    # The roof corner's sphere.
    corner_rel = np.concatenate([rel, (z0 - h)[:, None]], axis=1)
    return np.minimum(best, _first_within(corner_rel, np.broadcast_to(d, corner_rel.shape), r))


def _roof_entries(p0: np.ndarray, d: np.ndarray, prisms: Prisms, rows: np.ndarray, edges: np.ndarray,
                  local: np.ndarray, r: float) -> np.ndarray:
    """(K,) contact time with each candidate prism's footprint extruded up to h + r: 0 where the start is in
    it, the crossing of the plane z = h + r where the segment comes down through it over the footprint."""
    h = prisms.heights[rows]
    z0, dz = float(p0[2]), float(d[2])
    t = np.where(z0 <= h + r, 0.0, np.inf)
    if dz < 0.0:
        crossing = (h + r - z0) / dz
        t = np.where((z0 > h + r) & (crossing <= 1.0), crossing, t)
    t = np.where(np.isfinite(t), t, np.inf)
    if not np.isfinite(t).any():
        return t
    points = p0[None, :2] + np.where(np.isfinite(t), t, 0.0)[:, None] * d[None, :2]
    inside = points_in_footprints(points[local], prisms.a[edges], prisms.b[edges], local, len(rows))
    return np.where(inside, t, np.inf)


def points_in_footprints(q: np.ndarray, a: np.ndarray, b: np.ndarray, owner: np.ndarray, k: int) -> np.ndarray:
    """(k,) whether point q[e]'s footprint (the edges e with owner[e] == j) holds it, by the even-odd rule."""
    ya, yb = a[:, 1], b[:, 1]
    straddles = (ya > q[:, 1]) != (yb > q[:, 1])
    with np.errstate(divide="ignore", invalid="ignore"):
        x_cross = a[:, 0] + (q[:, 1] - ya) * (b[:, 0] - a[:, 0]) / (yb - ya)
    crossings = straddles & (q[:, 0] < x_cross)
    return (np.bincount(owner, weights=crossings.astype(np.float64), minlength=k) % 2) == 1


def distances_to_prisms(points: np.ndarray, prisms: Prisms) -> np.ndarray:
    """(N,) distance from each point (N, 3) to the nearest prism (inf with no prisms)."""
    points = np.atleast_2d(np.asarray(points, dtype=np.float64))
    out = np.full(len(points), np.inf)
    m = len(prisms.heights)
    if m == 0:
        return out
    for i, p in enumerate(points):
        rel = p[None, :2] - prisms.a
        seg = prisms.b - prisms.a
        s = np.clip((rel * seg).sum(axis=1) / (seg * seg).sum(axis=1), 0.0, 1.0)
        edge_d = np.linalg.norm(rel - s[:, None] * seg, axis=1)
        d_xy = np.full(m, np.inf)
        np.minimum.at(d_xy, prisms.building, edge_d)
        inside = points_in_footprints(np.broadcast_to(p[:2], prisms.a.shape), prisms.a, prisms.b,
                                      prisms.building, m)
        d_xy = np.where(inside, 0.0, d_xy)
        above = np.maximum(0.0, p[2] - prisms.heights)
        out[i] = float(np.sqrt(d_xy**2 + above**2).min())
    return out


__all__ = ["Prisms", "distances_to_prisms", "first_sphere_prism_contact", "points_in_footprints"]
