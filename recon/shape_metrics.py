"""Accuracy of reconstructed bone surfaces: the KPCA paper's RMS (Eq. 19) and Karade's point-to-surface
statistics, signed distance maps, and the best achievable 3-D-to-3-D fit of a shape model.

* :func:`surface_rms` -- Eq. 19, ``sqrt(mean |a_i - b_i|^2)`` over corresponding vertices; valid
  when the reconstruction keeps the model's vertex order (PCA / KPCA instances). For a
  deformed template it is an upper bound: a vertex may slide along the surface.
* :func:`p2s_stats` -- Karade's MP2S / RP2S / MaxP2S / VarP2S: mean, RMS, maximum and variance of
  the absolute point-to-surface distances (mm) from every reconstructed vertex to the true
  surface (:func:`recon.surface_distance.point_to_surface`).
* :func:`signed_distance_map` -- per-vertex signed distance (mm, + outside the true surface),
  for a colour map (write it with ``sessions.models.save_mesh(path, mesh,
  vertex_scalars={"signed_distance_mm": d})``).
* :func:`rigid_superimpose` -- Karade's superimposition before measuring: rigid ICP of the
  reconstructed vertices onto the true surface (closest points).
* :func:`knee_region` / :func:`knee_region_rms` -- the KPCA paper's evaluation region: its CT scans
  (and so its models and its Table 1) cover 120 mm proximal to 120 mm distal of the joint, the
  distal femur and the proximal tibia. Our bones are whole (femur 220-539 mm long) while a knee
  fluoroscopy sees about 200 mm of it; the whole-bone RMS also scores how well the shape model
  extrapolates the unseen shaft from the knee (a 1 % size error alone is ~1.5 mm RMS over a
  430 mm femur). Both are reported; the knee region is the like-for-like comparison with the paper.
* :func:`best_fit` -- the best 3-D-to-3-D fit of a shape model to a true shape in vertex
  correspondence (rigid alignment alternating with the model's projection; the paper's
  "best achievable accuracy", 0.6-0.7 mm for its femur KPCA model).
"""

from __future__ import annotations

import numpy as np

from .shape_data import apply_transform, similarity_transform, surface_rms
from .surface_distance import closest_points_on_triangles, point_to_surface

__all__ = ["surface_rms", "p2s_stats", "signed_distance_map", "rigid_superimpose", "best_fit",
           "evaluate_surface", "superimposed_rms", "knee_region", "knee_region_rms", "KNEE_END", "PAPER_KNEE_EXTENT_MM"]

#: the end of each bone at the knee (model frames are anatomical: +y superior)
KNEE_END = {"femur": "distal", "tibia": "proximal", "fibula": "proximal"}
#: the KPCA paper's CT range either side of the joint (its Sec. 3: "120-mm proximal to the joint to 120-mm distal")
PAPER_KNEE_EXTENT_MM = 120.0


def signed_distance_map(vertices, true_vertices, true_faces) -> np.ndarray:
    """Signed distance (mm) from each vertex (N, 3) to the true surface; + outside, - inside."""
    return point_to_surface(np.asarray(vertices, float).reshape(-1, 3), true_vertices, true_faces, signed=True)


def p2s_stats(vertices, true_vertices, true_faces, mask=None) -> dict:
    """Karade's point-to-surface statistics (mm): ``mean``, ``rms``, ``max``, ``var`` of |d|, and ``n``.

    ``mask`` optionally restricts the vertices (e.g. those in the images' field of view).
    """
    d = np.abs(signed_distance_map(vertices, true_vertices, true_faces))
    if mask is not None:
        d = d[np.asarray(mask, bool)]
    if d.size == 0:
        raise ValueError("no vertices to measure")
    return {"mean": float(d.mean()), "rms": float(np.sqrt(np.mean(d ** 2))), "max": float(d.max()),
            "var": float(d.var()), "n": int(d.size)}


class _SurfaceQuery:
    """Closest points on a triangle mesh (KD-tree of the face centroids built once)."""

    def __init__(self, vertices, faces, k: int = 16):
        from scipy.spatial import cKDTree

        self.tri = np.asarray(vertices, float)[np.asarray(faces, np.int64)]
        self.k = int(min(k, len(self.tri)))
        self.tree = cKDTree(self.tri.mean(axis=1))

    def closest(self, points, normals: bool = False):
        _, cand = self.tree.query(points, k=self.k)
        cand = np.asarray(cand).reshape(len(points), self.k)
        rep = np.repeat(points, self.k, axis=0)
        flat = cand.reshape(-1)
        t = self.tri
        q = closest_points_on_triangles(rep, t[flat, 0], t[flat, 1], t[flat, 2]).reshape(len(points), self.k, 3)
        best = np.argmin(np.sum((q - points[:, None, :]) ** 2, axis=2), axis=1)
        rows = np.arange(len(points))
        if not normals:
            return q[rows, best]
        f = t[cand[rows, best]]
        n = np.cross(f[:, 1] - f[:, 0], f[:, 2] - f[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
        return q[rows, best], n


def knee_region(true_vertices, bone: str, extent_mm: float = PAPER_KNEE_EXTENT_MM, superior=(0.0, 1.0, 0.0)) -> np.ndarray:
    """Mask of the vertices within ``extent_mm`` of the knee along the bone's superior axis.

    ``true_vertices`` (N, 3) mm in the bone's anatomical model frame (``superior`` its long axis,
    +y); the joint level is the bone's extreme vertex at its knee end (:data:`KNEE_END`: the
    femur's most distal condyle point, the tibia's highest point, the intercondylar eminence). The KPCA paper's models
    and accuracy cover this region only (:data:`PAPER_KNEE_EXTENT_MM` either side of the joint)."""
    if bone not in KNEE_END:
        raise ValueError(f"no knee end known for bone {bone!r} (known: {', '.join(KNEE_END)})")
    if not extent_mm > 0:
        raise ValueError(f"extent_mm must be > 0, got {extent_mm}")
    v = np.asarray(true_vertices, float).reshape(-1, 3)
    axis = np.asarray(superior, float)
    h = v @ (axis / np.linalg.norm(axis))
    above_joint = h - h.min() if KNEE_END[bone] == "distal" else h.max() - h
    return above_joint <= float(extent_mm)


def superimposed_rms(vertices, true_vertices, mask=None) -> float:
    """Eq. 19 after rigid superimposition (size kept) of corresponding vertices, optionally only those in
    ``mask`` (both the fit and the RMS)."""
    v = np.asarray(vertices, float).reshape(-1, 3)
    t = np.asarray(true_vertices, float).reshape(-1, 3)
    if mask is not None:
        v, t = v[np.asarray(mask, bool)], t[np.asarray(mask, bool)]
    return surface_rms(apply_transform(similarity_transform(v, t, scaling=False), v), t)


def knee_region_rms(vertices, true_vertices, bone: str, extent_mm: float = PAPER_KNEE_EXTENT_MM,
                    superior=(0.0, 1.0, 0.0)) -> tuple[float, int]:
    """``(rms_mm, n)``: Eq. 19 over the :func:`knee_region` vertices of the truth after rigid superimposition of
    those vertices only (size kept), ``vertices`` in correspondence with ``true_vertices``."""
    v = np.asarray(vertices, float).reshape(-1, 3)
    t = np.asarray(true_vertices, float).reshape(-1, 3)
    if v.shape != t.shape:
        raise ValueError(f"the reconstruction has {len(v)} vertices, the truth {len(t)}: eq. 19 needs correspondence")
    m = knee_region(t, bone, extent_mm, superior)
    if m.sum() < 3:
        raise ValueError(f"the knee region of {bone} ({extent_mm} mm) holds {int(m.sum())} vertices")
    return superimposed_rms(v, t, m), int(m.sum())


def rigid_superimpose(vertices, true_vertices, true_faces, iterations: int = 50, tol_mm: float = 1e-6):
    """Rigid ICP of ``vertices`` onto the true surface; returns ``(moved vertices, 4x4)``.

    Point-to-plane steps (closest point and its face normal, linearised rotation) which
    converge in a few iterations where point-to-point ICP creeps along the surface.
    """
    from scipy.spatial.transform import Rotation

    v = np.asarray(vertices, float).reshape(-1, 3)
    surface = _SurfaceQuery(true_vertices, true_faces)
    total = np.eye(4)
    moved = v.copy()
    previous = np.inf
    for _ in range(int(iterations)):
        q, n = surface.closest(moved, normals=True)
        c = moved.mean(axis=0)
        p = moved - c
        a = np.hstack([np.cross(p, n), n])
        b = np.einsum("ij,ij->i", q - moved, n)
        x, *_ = np.linalg.lstsq(a, b, rcond=None)
        m = np.eye(4)
        m[:3, :3] = Rotation.from_rotvec(x[:3]).as_matrix()
        m[:3, 3] = c + x[3:] - m[:3, :3] @ c
        moved = apply_transform(m, moved)
        total = m @ total
        err = float(np.sqrt(np.mean(b ** 2)))
        if previous - err < tol_mm and np.linalg.norm(x) < 1e-7:
            break
        previous = err
    return moved, total


def evaluate_surface(vertices, true_vertices, true_faces, mask=None, superimpose: bool = False) -> dict:
    """All the metrics of one reconstruction against its true mesh (mm).

    ``rms_eq19`` (only when the vertex counts match), ``p2s`` (:func:`p2s_stats`), optionally
    after Karade's rigid superimposition (``superimpose=True``).
    """
    v = np.asarray(vertices, float).reshape(-1, 3)
    t = np.asarray(true_vertices, float).reshape(-1, 3)
    if superimpose:
        v, _ = rigid_superimpose(v, t, true_faces)
    out: dict = {}
    if v.shape == t.shape:
        sel = slice(None) if mask is None else np.asarray(mask, bool)
        out["rms_eq19"] = surface_rms(v[sel], t[sel])
    out["p2s"] = p2s_stats(v, t, true_faces, mask)
    return out


def best_fit(approximate, mean_shape, target, scaling: bool = False, iterations: int = 30) -> dict:
    """The best 3-D-to-3-D fit of a model (``approximate(aligned_target) -> (N, 3)``) to ``target``.

    Returns ``{"vertices": instance in the target's frame, "transform": target -> model 4x4,
    "rms_eq19": mm}`` (see :func:`recon.ssm.fit_to_shape`).
    """
    from .ssm import fit_to_shape

    inst, m, rms = fit_to_shape(approximate, mean_shape, target, scaling=scaling, iterations=iterations)
    return {"vertices": inst, "transform": m, "rms_eq19": rms}
