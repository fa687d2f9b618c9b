"""Point-to-surface distances between meshes (for surface-distance maps); pure numpy + scipy.

:func:`point_to_surface` finds, for each query point, the closest point on a triangle mesh
among the triangles whose centroids are nearest (``k`` candidates from a KD-tree), with
an exact point-triangle distance for each candidate (Ericson, *Real-Time Collision
Detection*, 5.1.5). For bone meshes with even triangles, 16 candidates find the true
closest triangle; very long thin triangles may need a larger ``k``.

The sign is positive outside the reference surface (the query point lies on the side the
closest triangle's outward normal points to), negative inside; at edges and corners this
face-normal sign is an approximation.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["closest_points_on_triangles", "point_to_surface"]


def closest_points_on_triangles(p, a, b, c) -> np.ndarray:
    """Closest points on triangles (a, b, c) to points p; all (N, 3), vectorised."""
    p, a, b, c = (np.asarray(x, float) for x in (p, a, b, c))
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = np.einsum("ij,ij->i", ab, ap), np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3, d4 = np.einsum("ij,ij->i", ab, bp), np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5, d6 = np.einsum("ij,ij->i", ab, cp), np.einsum("ij,ij->i", ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = va + vb + vc
        v = np.where(denom != 0, vb / denom, 0.0)
        w = np.where(denom != 0, vc / denom, 0.0)
        out = a + ab * v[:, None] + ac * w[:, None]  # interior
        # edge regions
        t_ab = np.where((d1 - d3) != 0, d1 / (d1 - d3), 0.0)
        m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        out[m] = a[m] + ab[m] * t_ab[m, None]
        t_ac = np.where((d2 - d6) != 0, d2 / (d2 - d6), 0.0)
        m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        out[m] = a[m] + ac[m] * t_ac[m, None]
        t_bc = np.where(((d4 - d3) + (d5 - d6)) != 0, (d4 - d3) / ((d4 - d3) + (d5 - d6)), 0.0)
        m = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
        out[m] = b[m] + (c[m] - b[m]) * t_bc[m, None]
    # vertex regions (take precedence)
    m = (d1 <= 0) & (d2 <= 0)
    out[m] = a[m]
    m = (d3 >= 0) & (d4 <= d3)
    out[m] = b[m]
    m = (d6 >= 0) & (d5 <= d6)
    out[m] = c[m]
    return out


def point_to_surface(points, vertices, faces, k: int = 16, signed: bool = True) -> np.ndarray:
    """Distance (mm) from each of (N, 3) ``points`` to the surface (``vertices``, ``faces``).

    Signed (positive outside, for outward-wound faces) unless ``signed=False``.
    """
    pts = np.asarray(points, float).reshape(-1, 3)
    v = np.asarray(vertices, float)
    f = np.asarray(faces, np.int64)
    tri = v[f]
    k = int(min(max(k, 1), len(f)))
    _, cand = cKDTree(tri.mean(axis=1)).query(pts, k=k)
    cand = np.asarray(cand).reshape(len(pts), k)
    rep = np.repeat(pts, k, axis=0)
    flat = cand.reshape(-1)
    q = closest_points_on_triangles(rep, tri[flat, 0], tri[flat, 1], tri[flat, 2])
    d2 = ((rep - q) ** 2).sum(axis=1).reshape(len(pts), k)
    best = np.argmin(d2, axis=1)
    rows = np.arange(len(pts))
    dist = np.sqrt(d2[rows, best])
    if not signed:
        return dist
    face = cand[rows, best]
    t = tri[face]
    n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    closest = q.reshape(len(pts), k, 3)[rows, best]
    side = np.einsum("ij,ij->i", pts - closest, n)
    return np.where(side < 0, -dist, dist)
