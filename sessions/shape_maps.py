"""Surface-distance maps of reconstructed bones, written as mesh scalars (PLY and VTK).

:func:`save_distance_map` measures a reconstruction against its true mesh
(:func:`recon.shape_metrics.signed_distance_map`: signed point-to-surface distance, mm,
positive outside the true surface) and writes the reconstruction with a per-vertex
``signed_distance_mm`` scalar (and ``vertex_error_mm``, the Eq. 19 per-vertex distance,
when the two meshes share their vertex order) as ``STEM.ply`` and ``STEM.vtk`` through
:func:`sessions.models.save_mesh`. Open the VTK in ParaView / pyvista and colour by the
scalar for a figure like the KPCA paper's Figs. 9-10.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from recon.mesh import SurfaceMesh
from recon.shape_metrics import p2s_stats, signed_distance_map, surface_rms

from .models import save_mesh

__all__ = ["save_distance_map"]


def save_distance_map(stem, mesh: SurfaceMesh, true_mesh: SurfaceMesh, formats=(".ply", ".vtk")) -> dict:
    """Write ``mesh`` with its distance to ``true_mesh`` as ``stem + suffix`` for each format.

    Returns ``{"files": [paths], "p2s": {mean, rms, max, var, n}, "rms_eq19": mm or None}``.
    """
    stem = Path(stem)
    d = signed_distance_map(mesh.vertices, true_mesh.vertices, true_mesh.faces)
    scalars = {"signed_distance_mm": d}
    rms = None
    if mesh.n_vertices == true_mesh.n_vertices:
        scalars["vertex_error_mm"] = np.linalg.norm(mesh.vertices - true_mesh.vertices, axis=1)
        rms = surface_rms(mesh.vertices, true_mesh.vertices)
    stem.parent.mkdir(parents=True, exist_ok=True)
    files = [str(save_mesh(stem.with_name(stem.name + suffix), mesh, vertex_scalars=scalars)) for suffix in formats]
    return {"files": files, "p2s": p2s_stats(mesh.vertices, true_mesh.vertices, true_mesh.faces), "rms_eq19": rms}
