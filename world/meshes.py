"""Triangle meshes of extruded footprints (prisms) for rendering: walls and roofs, concave footprints included."""

from __future__ import annotations

import numpy as np


def triangulate(ring: np.ndarray) -> np.ndarray:
    """(T, 3, 2) triangles covering a simple polygon (its corners (K, 2)), by constrained Delaunay triangulation."""
    import shapely

    polygon = shapely.Polygon(ring)
    if not polygon.is_valid:
        polygon = polygon.buffer(0)
    triangles = shapely.constrained_delaunay_triangles(polygon)
    return np.array([np.asarray(t.exterior.coords)[:3] for t in triangles.geoms], dtype=np.float64).reshape(-1, 3, 2)


def prism_mesh(footprints, heights) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Vertices (V, 3), normals (V, 3), texture coordinates (V, 2) and triangle indices (3T,) of the prisms.

    Every face has its own vertices (flat shading); building k's vertices all sample texel k of a one-row
    texture of len(footprints) texels. Walls face outwards whichever way a footprint winds.
    """
    n = len(footprints)
    vertices, normals, uvs, indices = [], [], [], []
    count = 0
    for k, (ring, h) in enumerate(zip(footprints, heights, strict=True)):
        ring = np.asarray(ring, dtype=np.float64)
        u = (k + 0.5) / n
        area2 = float(np.sum(ring[:, 0] * np.roll(ring[:, 1], -1) - np.roll(ring[:, 0], -1) * ring[:, 1]))
        if area2 < 0:
            ring = ring[::-1]  # counter-clockwise: the outward normal of edge a->b is (dy, -dx)
        nxt = np.roll(ring, -1, axis=0)
        for a, b in zip(ring, nxt, strict=True):
            edge = b - a
            length = float(np.hypot(*edge))
            if length < 1e-9:
                continue
            normal = [edge[1] / length, -edge[0] / length, 0.0]
            quad = [[a[0], a[1], 0.0], [b[0], b[1], 0.0], [b[0], b[1], h], [a[0], a[1], h]]
            vertices.extend(quad)
            normals.extend([normal] * 4)
            uvs.extend([[u, 0.5]] * 4)
            indices.extend([count, count + 1, count + 2, count, count + 2, count + 3])
            count += 4
        for tri in triangulate(ring):
            (ax, ay), (bx, by), (cx, cy) = tri
            cross = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
            order = (0, 1, 2) if cross > 0 else (0, 2, 1)
            vertices.extend([[tri[i, 0], tri[i, 1], h] for i in order])
            normals.extend([[0.0, 0.0, 1.0]] * 3)
            uvs.extend([[u, 0.5]] * 3)
            indices.extend([count, count + 1, count + 2])
            count += 3
    return (np.array(vertices, dtype=np.float64).reshape(-1, 3), np.array(normals, dtype=np.float64).reshape(-1, 3),
            np.array(uvs, dtype=np.float64).reshape(-1, 2), np.array(indices, dtype=np.int64))


__all__ = ["prism_mesh", "triangulate"]
