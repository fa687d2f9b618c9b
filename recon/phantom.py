"""A procedural knee phantom: our own femur, tibia and fibula, built from implicit functions.

The bone population fluorokin synthesises images from has no licence, so nothing derived
from it may be committed. This phantom is geometry written here from textbook adult
dimensions (epicondylar width about 78 mm, tibial plateau about 75 x 47 mm), so that meshes
and images of it may be committed (the README figure, test fixtures).

Construction
------------
Each bone is a signed distance field (negative inside) made of a few primitives joined by
smooth unions (polynomial smooth minimum) and carved by smooth subtractions, sampled on a
regular grid (``grid_mm``, default 1.5 mm), meshed with
:func:`skimage.measure.marching_cubes`, lightly Taubin-smoothed (trimesh), decimated to
``target_faces`` triangles (VTK's quadric decimation; VTK comes with pyvista; without it, or
should decimation not give a closed surface, the undecimated mesh is kept) and wound outward
(positive signed volume). The surfaces are closed two-manifolds of genus 0.

* Femur: a shaft capsule (cut ``femur_shaft_mm`` above the joint; along the anatomical axis,
  6 deg lateral of the mechanical axis, and in front of the condyles as in a lateral
  radiograph), a metaphyseal flare (a tapered capsule, wider medial-lateral than
  anterior-posterior), two condyles (ellipsoids; the medial one larger, reaching about 2 mm
  further distally and 4-5 mm further posteriorly, so that a lateral view shows two condyle
  outlines), flat side walls carrying the epicondyles, an intercondylar notch whose roof
  (Blumensaat's line) rises posteriorly at 40 deg to the long axis, and the trochlea: two
  facets (the lateral one higher) with the patellar groove between them.
* Tibia: a shaft (cut ``tibia_shaft_mm`` below the joint) in front of the plateau centre, a
  metaphyseal flare, a plateau (an elliptic slab with a 5 deg posterior slope and the
  posterior intercondylar fossa) with two slightly concave compartments (spherical dishes,
  about 1.5 mm deep), the intercondylar eminence (two tubercles) and the tibial tuberosity.
* Fibula: a thin shaft and a head below and behind the lateral tibial condyle (clear of the
  tibia by about 1 mm).

Frames
------
The meshes are returned in their anatomical model frames as :mod:`recon.knee` defines them
(x anterior, y superior, z to the subject's RIGHT; :func:`recon.kinematics.femur_acs` and
:func:`~recon.kinematics.tibia_acs` applied to the phantom's landmarks): the femur's origin
is the midpoint of its epicondyles (the most medial and lateral vertices), y the mechanical
axis towards the hip centre, z the transepicondylar axis; the tibia's origin is the centroid
of its articular (plateau) vertices, y from the ankle centre to there, z from the medial to
the lateral condyle point; the fibula is in the tibia's frame. The bones are truncated, so
the hip centre and the malleoli are virtual points on the mechanical axes
(:data:`FEMUR_LENGTH_MM` above / :data:`TIBIA_LENGTH_MM` below the joint).
A left knee is the mirror image (z negated, faces flipped).

:func:`phantom_knee` builds a seated :class:`recon.knee.Knee` from them, with the same
landmark names as a population knee, so :func:`recon.motion.deep_knee_bend` and
:func:`recon.synth.synthesize_knee` work on it unchanged. A build takes about 0.6 s (1.5 mm
grid); nothing is cached here (no global state): build once and pass the knee around.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
from skimage.measure import marching_cubes

from .kinematics import femur_acs, tibia_acs
from .knee import JointPose, Knee, seat_knee
from .mesh import MeshError, SurfaceMesh

__all__ = ["phantom_knee_meshes", "phantom_knee", "PHANTOM_BONES"]

PHANTOM_BONES = ("femur", "tibia", "fibula")

#: Virtual hip centre and ankle centre: distance from the joint along the mechanical axes (mm).
FEMUR_LENGTH_MM = 430.0
TIBIA_LENGTH_MM = 370.0


# ---------------------------------------------------------------------------------------------
# Signed distance primitives (numpy, broadcasting over coordinate arrays)
# ---------------------------------------------------------------------------------------------
def _smin(a, b, k):
    """Polynomial smooth minimum (smooth union) with blend radius ``k`` mm."""
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b + (a - b) * h - k * h * (1.0 - h)


def _smax(a, b, k):
    """Smooth maximum (smooth intersection; ``_smax(a, -b, k)`` subtracts ``b`` from ``a``)."""
    return -_smin(-a, -b, k)


def _ellipsoid(x, y, z, centre, radii):
    """Approximate signed distance to an axis-aligned ellipsoid (exact on the surface)."""
    px, py, pz = (x - centre[0]) / radii[0], (y - centre[1]) / radii[1], (z - centre[2]) / radii[2]
    k0 = np.sqrt(px * px + py * py + pz * pz)
    k1 = np.sqrt((px / radii[0]) ** 2 + (py / radii[1]) ** 2 + (pz / radii[2]) ** 2)
    return k0 * (k0 - 1.0) / np.maximum(k1, 1e-9)


def _segment(x, y, z, a, b):
    """Distance to the segment a-b and the clamped parameter along it."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    ab = b - a
    t = np.clip(((x - a[0]) * ab[0] + (y - a[1]) * ab[1] + (z - a[2]) * ab[2]) / (ab @ ab), 0.0, 1.0)
    dx, dy, dz = x - a[0] - t * ab[0], y - a[1] - t * ab[1], z - a[2] - t * ab[2]
    return np.sqrt(dx * dx + dy * dy + dz * dz), t


def _capsule(x, y, z, a, b, r):
    return _segment(x, y, z, a, b)[0] - r


def _tapered_capsule(x, y, z, a, b, ra, rb):
    """A capsule whose radius goes linearly from ``ra`` at ``a`` to ``rb`` at ``b`` (approximate
    distance, good for small tapers)."""
    d, t = _segment(x, y, z, a, b)
    return d - (ra + (rb - ra) * t)


def _rot_z(x, y, deg, cx=0.0, cy=0.0):
    """Coordinates rotated by -deg about a z-parallel axis through (cx, cy) (i.e. the shape turns by +deg)."""
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    dx, dy = x - cx, y - cy
    return cx + c * dx + s * dy, cy - s * dx + c * dy


# ---------------------------------------------------------------------------------------------
# The bones (design frame of a right knee: x anterior, y superior, z lateral, mm)
# ---------------------------------------------------------------------------------------------
def _femur_sdf(x, y, z, shaft_length_mm):
    # Condyles: the medial (z < 0) larger, reaching a little further distally and posteriorly.
    lateral = _ellipsoid(x, y, z, (4.5, -1.5, 17.0), (27.0, 22.5, 20.0))
    medial = _ellipsoid(x, y, z, (2.5, -2.0, -17.5), (29.5, 24.0, 21.0))
    condyles = _smin(lateral, medial, 6.0)
    # Trim the outer walls (the condyles' sides are nearly flat) ...
    condyles = _smax(condyles, np.abs(z + 0.5) - 35.5, 4.0)
    # ... and add the epicondyles on them.
    condyles = _smin(condyles, _ellipsoid(x, y, z, (1.0, 2.0, 31.5), (11.0, 11.0, 6.5)), 4.0)
    condyles = _smin(condyles, _ellipsoid(x, y, z, (0.0, 3.0, -33.0), (12.0, 12.0, 7.0)), 4.0)
    # The trochlea: two facets in front (the lateral one higher), the patellar groove between them.
    facets = _smin(_ellipsoid(x, y, z, (12.0, 9.0, 10.5), (18.0, 26.0, 18.0)),
                   _ellipsoid(x, y, z, (9.5, 6.0, -10.0), (17.5, 24.0, 18.0)), 4.0)
    bone = _smin(condyles, facets, 5.0)
    # Metaphyseal flare: wide medial-lateral near the condyles, round at the shaft; it sits in
    # front of the posterior condyles, which bulge behind it.
    yy = np.clip((y - 14.0) / 64.0, 0.0, 1.0)
    squash = 1.5 - 0.5 * yy
    flare = _tapered_capsule(x, y, z / squash, (6.0, 14.0, 0.0), (10.5, 78.0, 0.5), 20.0, 13.0)
    bone = _smin(bone, flare, 8.0)
    # Shaft: along the anatomical axis, 6 deg lateral of the mechanical axis (y).
    top = shaft_length_mm
    shaft = _capsule(x, y, z, (10.5, 60.0, 0.5), (10.0, top, 0.5 + (top - 60.0) * math.tan(math.radians(6.0))), 13.0)
    bone = _smin(bone, shaft, 12.0)
    # Intercondylar notch: between the condyles, posterior-inferior of the roof (Blumensaat's line,
    # about 40 deg to the long axis), arched in section.
    roof_dir = np.array([-math.sin(math.radians(40.0)), math.cos(math.radians(40.0))])  # posterior-superior
    normal = np.array([-roof_dir[1], roof_dir[0]])  # posterior-inferior
    p0 = (13.0, -13.0)
    below_roof = (x - p0[0]) * normal[0] + (y - p0[1]) * normal[1]
    notch = _smax(np.abs(z - 1.0) - 9.5, -below_roof, 8.0)
    bone = _smax(bone, -notch, 2.5)
    return bone


def _tibia_sdf(x, y, z, shaft_length_mm):
    # Plateau with a 5 deg posterior slope (the shape turns by +5 deg about z: posterior lower).
    xs, ys = _rot_z(x, y, 5.0)
    # Elliptic slab: semi-axes 23.5 mm (AP) x 35.5 mm (ML), from y = -14 to 0, edges rounded 4 mm.
    ell = _ellipsoid(xs, np.zeros_like(ys), z, (0.0, 0.0, 0.0), (23.5, 1.0, 35.5))
    slab = np.abs(ys + 7.0) - 7.0
    w0, w1 = ell + 4.0, slab + 4.0
    bone = np.minimum(np.maximum(w0, w1), 0.0) + np.sqrt(np.maximum(w0, 0) ** 2 + np.maximum(w1, 0) ** 2) - 4.0
    # Metaphyseal flare and shaft (the shaft lies in front of the plateau centre).
    yy = np.clip((-12.0 - y) / 78.0, 0.0, 1.0)
    squash = 1.8 - 0.8 * yy
    flare = _tapered_capsule(x, y, z / squash, (0.5, -12.0, 0.0), (6.5, -90.0, 0.5), 19.0, 12.5)
    flare = _smax(flare, y + 6.0, 3.0)  # its end cap stays under the plateau
    bone = _smin(bone, flare, 14.0)
    shaft = _tapered_capsule(x, y, z / 0.85, (6.5, -70.0, 0.5), (5.0, -shaft_length_mm, 1.0), 13.0, 11.5)
    bone = _smin(bone, shaft, 10.0)
    # Tibial tuberosity, anterior and slightly lateral.
    bone = _smin(bone, _ellipsoid(x, y, z, (19.0, -34.0, 5.0), (7.0, 14.0, 10.0)), 5.0)
    # Nothing of the blends above the plateau's top plane.
    bone = _smax(bone, ys, 2.0)
    # The posterior intercondylar fossa gives the plateau its kidney shape.
    bone = _smax(bone, -_ellipsoid(xs, ys, z, (-26.0, -5.0, 1.0), (8.0, 30.0, 8.5)), 4.0)
    # Two slightly concave compartments (spherical dishes, about 1.5 mm deep).
    for zc in (18.0, -18.0):
        dish = np.sqrt((xs + 1.0) ** 2 + (ys - 58.5) ** 2 + (z - zc) ** 2) - 60.0
        bone = _smax(bone, -dish, 1.5)
    # Intercondylar eminence: medial and lateral tubercles.
    bone = _smin(bone, _ellipsoid(xs, ys, z, (-1.0, -1.0, 5.0), (9.0, 8.0, 4.0)), 3.0)
    bone = _smin(bone, _ellipsoid(xs, ys, z, (-2.0, -1.0, -3.5), (10.0, 8.5, 4.0)), 3.0)
    return bone


#: Fibular head centre (design frame of the tibia, right knee).
_FIBULA_HEAD = (-15.5, -32.0, 32.5)


def _fibula_sdf(x, y, z, shaft_length_mm):
    head = _ellipsoid(x, y, z, _FIBULA_HEAD, (10.5, 12.0, 10.5))
    shaft = _tapered_capsule(x, y, z, (-15.5, -38.0, 32.5), (-9.0, -shaft_length_mm, 25.0), 7.5, 6.0)
    return _smin(head, shaft, 6.0)


# ---------------------------------------------------------------------------------------------
# Meshing
# ---------------------------------------------------------------------------------------------
def _mesh_sdf(sdf, lo, hi, grid_mm, target_faces, name, shaft_length_mm) -> SurfaceMesh:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    axes = [np.arange(lo[i] - 2 * grid_mm, hi[i] + 2 * grid_mm, grid_mm).astype(np.float32) for i in range(3)]
    x, y, z = np.meshgrid(*axes, indexing="ij", sparse=True)
    x, y, z = (np.broadcast_to(a, (len(axes[0]), len(axes[1]), len(axes[2]))) for a in (x, y, z))
    field = sdf(x, y, z, shaft_length_mm).astype(np.float32)
    faces_of_box = (field[[0, -1]], field[:, [0, -1]], field[:, :, [0, -1]])
    if min(float(f.min()) for f in faces_of_box) < grid_mm:  # pragma: no cover - a design error
        raise MeshError(f"phantom {name}: the bone reaches the edge of its meshing box")
    verts, faces, _, _ = marching_cubes(field, 0.0, spacing=(grid_mm,) * 3)
    verts = verts.astype(np.float64) + np.array([a[0] for a in axes], dtype=np.float64)
    verts = _smooth(verts, faces)
    mesh = SurfaceMesh(verts, faces, name=name)
    if not mesh.is_closed:  # pragma: no cover - marching cubes inside a positive border is closed
        raise MeshError(f"phantom {name}: the meshed surface is not closed")
    if len(faces) > target_faces:
        decimated = _decimate(verts, faces, target_faces)
        if decimated is not None:
            candidate = SurfaceMesh(*decimated, name=name)
            if candidate.is_closed:
                mesh = candidate
    if mesh.volume_mm3 < 0:
        mesh = SurfaceMesh(mesh.vertices, mesh.faces[:, ::-1], name=name)
    return mesh


def _smooth(verts, faces) -> np.ndarray:
    """Light Taubin smoothing (no shrinkage) of the marching-cubes vertices."""
    import trimesh

    tm = trimesh.Trimesh(verts, faces, process=False)
    trimesh.smoothing.filter_taubin(tm, lamb=0.5, nu=-0.53, iterations=6)
    return np.asarray(tm.vertices, dtype=np.float64)


def _decimate(verts, faces, target_faces):
    """Quadric decimation to about ``target_faces`` triangles: ``(vertices, faces)``, or None without VTK."""
    try:
        from vtkmodules.util.numpy_support import numpy_to_vtk, numpy_to_vtkIdTypeArray, vtk_to_numpy
        from vtkmodules.vtkCommonCore import vtkPoints
        from vtkmodules.vtkCommonDataModel import vtkCellArray, vtkPolyData
        from vtkmodules.vtkFiltersCore import vtkQuadricDecimation
    except ImportError:  # pragma: no cover - vtk comes with pyvista, a dependency
        return None
    points = vtkPoints()
    points.SetData(numpy_to_vtk(np.ascontiguousarray(verts, dtype=np.float64), deep=True))
    cells = vtkCellArray()
    offsets = np.arange(0, 3 * len(faces) + 1, 3, dtype=np.int64)
    cells.SetData(numpy_to_vtkIdTypeArray(offsets, deep=True),
                  numpy_to_vtkIdTypeArray(np.ascontiguousarray(faces, dtype=np.int64).ravel(), deep=True))
    poly = vtkPolyData()
    poly.SetPoints(points)
    poly.SetPolys(cells)
    dec = vtkQuadricDecimation()
    dec.SetInputData(poly)
    dec.SetTargetReduction(1.0 - target_faces / len(faces))
    dec.VolumePreservationOn()
    dec.Update()
    out = dec.GetOutput()
    v = vtk_to_numpy(out.GetPoints().GetData()).astype(np.float64)
    conn = vtk_to_numpy(out.GetPolys().GetConnectivityArray()).reshape(-1, 3)
    return v, conn


# ---------------------------------------------------------------------------------------------
# Public
# ---------------------------------------------------------------------------------------------
def _boxes(femur_shaft_mm, tibia_shaft_mm):
    """Bounding boxes (design frame, mm) that hold each bone with a margin."""
    return {
        "femur": ((-36.0, -34.0, -46.0), (40.0, femur_shaft_mm + 16.0, 46.0)),
        "tibia": ((-32.0, -tibia_shaft_mm - 16.0, -46.0), (36.0, 14.0, 46.0)),
        "fibula": ((-32.0, -tibia_shaft_mm - 12.0, 12.0), (4.0, -12.0, 50.0)),
    }


def _design_meshes(grid_mm, target_faces, femur_shaft_mm, tibia_shaft_mm):
    boxes = _boxes(femur_shaft_mm, tibia_shaft_mm)
    sdfs = {"femur": (_femur_sdf, femur_shaft_mm), "tibia": (_tibia_sdf, tibia_shaft_mm),
            "fibula": (_fibula_sdf, tibia_shaft_mm)}
    out = {}
    for name in PHANTOM_BONES:
        sdf, length = sdfs[name]
        faces = target_faces if name != "fibula" else max(target_faces // 2, 1000)
        out[name] = _mesh_sdf(sdf, *boxes[name], grid_mm, faces, name, length)
    return out


def _vertex_normals(mesh: SurfaceMesh) -> np.ndarray:
    v, f = mesh.vertices, mesh.faces
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    out = np.zeros_like(v)
    for i in range(3):
        np.add.at(out, f[:, i], n)
    return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)


def _landmarks(design: dict) -> dict:
    """Landmark vertex indices and virtual points in the (right-knee) design frame."""
    fv, tv = design["femur"].vertices, design["tibia"].vertices
    near = (np.abs(fv[:, 0]) < 15.0) & (np.abs(fv[:, 1] - 2.0) < 15.0)
    idx = np.flatnonzero(near)
    lat_epi = int(idx[np.argmax(fv[idx, 2])])
    med_epi = int(idx[np.argmin(fv[idx, 2])])
    fn = _vertex_normals(design["femur"])
    femur_articular = np.flatnonzero((fv[:, 1] < 8.0) & (np.abs(fv[:, 2]) < 33.0) & (np.abs(fn[:, 2]) < 0.7))
    tn = _vertex_normals(design["tibia"])
    tibia_articular = np.flatnonzero((tv[:, 1] > -6.0) & (tn[:, 1] > 0.6))
    for region in (femur_articular, tibia_articular):
        region.setflags(write=False)
    rim = np.flatnonzero((tv[:, 1] > -14.0) & (tv[:, 1] < -3.0) & (np.abs(tv[:, 0]) < 12.0))
    lat_con = int(rim[np.argmax(tv[rim, 2])])
    med_con = int(rim[np.argmin(tv[rim, 2])])
    return {
        "femur_articular": femur_articular, "femur_lateral_epicondyle": lat_epi, "femur_medial_epicondyle": med_epi,
        "tibia_articular": tibia_articular, "tibia_lateral_condyle": lat_con, "tibia_medial_condyle": med_con,
        # Virtual points on the mechanical axes (the bones are truncated).
        "hip_centre": np.array([0.0, FEMUR_LENGTH_MM, 0.0]),
        "medial_malleolus": np.array([8.0, -TIBIA_LENGTH_MM, -22.0]),
        "lateral_malleolus": np.array([-8.0, -TIBIA_LENGTH_MM - 8.0, 22.0]),
    }


def _mirror(mesh: SurfaceMesh) -> SurfaceMesh:
    return SurfaceMesh(mesh.vertices * np.array([1.0, 1.0, -1.0]), mesh.faces[:, ::-1], name=mesh.name)


def _inv(m) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = m[:3, :3].T
    out[:3, 3] = -m[:3, :3].T @ m[:3, 3]
    return out


def _apply(m, p) -> np.ndarray:
    return np.asarray(p, float) @ m[:3, :3].T + m[:3, 3]


def _build(side, grid_mm, target_faces, femur_shaft_mm, tibia_shaft_mm):
    if side not in ("right", "left"):
        raise ValueError(f"side must be 'right' or 'left', got {side!r}")
    if not 0.5 <= float(grid_mm) <= 3.0:
        raise ValueError(f"grid_mm must be in [0.5, 3] mm, got {grid_mm!r}")
    if isinstance(target_faces, bool) or not isinstance(target_faces, (int, np.integer)) or target_faces < 1000:
        raise ValueError(f"target_faces must be an integer >= 1000, got {target_faces!r}")
    for label, value in (("femur_shaft_mm", femur_shaft_mm), ("tibia_shaft_mm", tibia_shaft_mm)):
        if not 100.0 <= float(value) <= 400.0:
            raise ValueError(f"{label} must be in [100, 400] mm, got {value!r}")
    design = _design_meshes(float(grid_mm), int(target_faces), float(femur_shaft_mm), float(tibia_shaft_mm))
    lm = _landmarks(design)
    mirror = np.diag([1.0, 1.0, -1.0, 1.0]) if side == "left" else np.eye(4)
    if side == "left":
        design = {k: _mirror(m) for k, m in design.items()}
        for key in ("hip_centre", "medial_malleolus", "lateral_malleolus"):
            lm[key] = _apply(mirror, lm[key])
    fv, tv = design["femur"].vertices, design["tibia"].vertices
    F = femur_acs(lm["hip_centre"], fv[lm["femur_lateral_epicondyle"]], fv[lm["femur_medial_epicondyle"]], side)
    plateau_centre = tv[lm["tibia_articular"]].mean(axis=0)
    ankle = 0.5 * (lm["medial_malleolus"] + lm["lateral_malleolus"])
    T = tibia_acs(plateau_centre, ankle, tv[lm["tibia_lateral_condyle"]], tv[lm["tibia_medial_condyle"]], side)
    Fi, Ti = _inv(F), _inv(T)
    meshes = {"femur": design["femur"].transformed(Fi), "tibia": design["tibia"].transformed(Ti),
              "fibula": design["fibula"].transformed(Ti)}
    return meshes, lm, {"femur": F, "tibia": T, "fibula": T}


def phantom_knee_meshes(side: str = "right", *, grid_mm: float = 1.5, target_faces: int = 8000,
                        femur_shaft_mm: float = 200.0, tibia_shaft_mm: float = 200.0) -> dict:
    """``{"femur", "tibia", "fibula"} -> SurfaceMesh``: the phantom's bones in their anatomical frames (mm).

    ``grid_mm`` is the marching-cubes grid, ``target_faces`` the femur's and tibia's face count
    after decimation (the fibula gets half), ``femur_shaft_mm`` / ``tibia_shaft_mm`` where the
    shafts are cut (from the joint). Closed, outward-wound meshes; see the module notes.
    """
    return _build(side, grid_mm, target_faces, femur_shaft_mm, tibia_shaft_mm)[0]


def phantom_knee(side: str = "right", *, cartilage_gap_mm: float = 4.0, eminence_half_width_mm: float = 6.0,
                 grid_mm: float = 1.5, target_faces: int = 8000, femur_shaft_mm: float = 200.0,
                 tibia_shaft_mm: float = 200.0) -> Knee:
    """The phantom as a seated :class:`recon.knee.Knee` (0 deg flexion, both compartment gaps =
    ``cartilage_gap_mm``), named ``"phantom_knee"``.

    Its ``landmarks_mm`` has the same names as a population knee's; the hip centre and the
    malleoli (so the ankle centre) are virtual points (the bones are truncated).
    ``model_to_source`` maps each bone's model frame to the phantom's design frame.
    Takes about 0.6 s (meshing, at the default 1.5 mm grid): callers that need the knee more
    than once should build it once and keep it (e.g. a module- or session-scoped fixture).
    """
    if not cartilage_gap_mm >= 0:
        raise ValueError(f"the cartilage gap must be >= 0 mm, got {cartilage_gap_mm}")
    meshes, lm, frames = _build(side, grid_mm, target_faces, femur_shaft_mm, tibia_shaft_mm)
    fem, tib, fib = meshes["femur"], meshes["tibia"], meshes["fibula"]
    Fi, Ti = _inv(frames["femur"]), _inv(frames["tibia"])
    lat_t, med_t = tib.vertices[lm["tibia_lateral_condyle"]], tib.vertices[lm["tibia_medial_condyle"]]
    mm = {
        "femur/hip_centre": _apply(Fi, lm["hip_centre"]),
        "femur/lateral_epicondyle": fem.vertices[lm["femur_lateral_epicondyle"]],
        "femur/medial_epicondyle": fem.vertices[lm["femur_medial_epicondyle"]],
        "femur/articular_centroid": fem.vertices[lm["femur_articular"]].mean(axis=0),
        "tibia/plateau_centre": np.zeros(3),
        "tibia/lateral_condyle": lat_t,
        "tibia/medial_condyle": med_t,
        "tibia/condyle_midpoint": 0.5 * (lat_t + med_t),
        "tibia/medial_malleolus": _apply(Ti, lm["medial_malleolus"]),
        "tibia/lateral_malleolus": _apply(Ti, lm["lateral_malleolus"]),
    }
    mm["tibia/ankle_centre"] = 0.5 * (mm["tibia/medial_malleolus"] + mm["tibia/lateral_malleolus"])
    mm = {k: np.asarray(v, float) for k, v in mm.items()}
    neutral = JointPose(0.0, 0.0, 0.0, (0.0, 32.0, 0.0))
    knee = Knee(
        femur=fem, tibia=tib, fibula=fib, neutral=neutral, side=side, cartilage_gap_mm=float(cartilage_gap_mm),
        eminence_half_width_mm=float(eminence_half_width_mm),
        femur_articular=lm["femur_articular"], tibia_articular=lm["tibia_articular"],
        model_to_source=dict(frames), landmarks_mm=mm, name="phantom_knee",
    )
    seated, contact = seat_knee(knee, neutral)
    return replace(knee, neutral=seated, contact=contact, _grid=knee._grid)
