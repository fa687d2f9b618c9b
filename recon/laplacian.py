"""Template deformation to biplane contours (Karade & Ravi 2014): Laplacian surface deformation.

The method, step by step (every 2-D step in pixels of the observed image; cameras are
:class:`recon.camera.Camera`, the template a :class:`recon.mesh.SurfaceMesh` already
placed in the world by its known pose):

1. **Template projection contour.** Per camera, the template's silhouette vertices: the
   vertices of its occluding-contour edges (:func:`recon.render.occluding_contour`) whose
   projections lie on the *outer* outline of its filled silhouette
   (:func:`recon.render.silhouette_mask`, outline by marching squares), internal contours
   dropped, and nothing within ``border_px`` of the image frame (a bone cut by the frame
   has no outline there).
2. **Initial alignment** (:func:`align_template`). Per camera a 2-D similarity ICP
   (:func:`recon.som.icp_similarity_2d`) of the template projection contour onto the input
   contour; each silhouette vertex ``a_m`` is paired with the closest point ``b_m`` on the
   projection ray through its aligned 2-D position; one 3-D similarity (Umeyama) of all
   pairs of all cameras moves the template. Repeated until the 2-D MAD stops improving.
3. **2-D correspondence** by the SOM (:func:`recon.som.som_adapt`, Eqs. 1-2; the paper's
   schedules: learning rate 0.5 -> 0.1, sigma 3 -> 0.1 taken in pixels, MAD threshold
   0.15 mm = 0.375 px at 0.4 mm/px; see :func:`deform_to_contours` for why pixels).
   Adapted points farther than ``anchor_tol_px`` from the input contour give no constraint.
4. **Target positions on the projection rays**: the point of the ray (source through the
   adapted 2-D point, :meth:`recon.camera.Camera.backproject`) closest to the silhouette
   vertex.
5. **Laplacian surface deformation** (:func:`laplacian_deform`, Eqs. 3-9): the uniform
   Laplacian ``A`` (``A_ii = 1``, ``A_ij = -1/|N(i)|`` for neighbours; Eq. 5) gives the
   differential coordinates ``D = A V``; the anchors add rows ``w (V'_s = targets)``
   (Eqs. 6-8) and the over-determined system is solved in the least-squares sense (Eq. 9)
   through its sparse normal equations ``(A'A + w^2 S'S) V' = A'D + w^2 S'V_s'``
   (``scipy.sparse.linalg.splu``, three right-hand sides).

Steps 1, 3-5 can be repeated (``iterations``) with the deformed mesh as the new template;
the paper does one pass.

``delta_transform`` ("none" as in the paper's Eq. 5, "similarity" or "affine") first maps
the differential coordinates by the linear part of the transform that best carries the
anchors' current positions to their targets, the "new (deformed) Laplacian coordinates
d'_i" of the paper's text: with "affine" an affine deformation of the whole mesh is
reproduced exactly from four or more non-coplanar anchors; with "none" only translations
are.

Measured on the population (``fluorokin bench shape``): mean femur -> 10 held-out subjects,
point-to-surface mean over the vertices in both images 3.2 mm at the known pose, 0.61-0.65
mm after the alignment, 0.43 mm after one SOM + Laplacian pass with a 90 deg ML/AP pair
(0.57 mm with the synthetic fluoroscope's 75 deg oblique pair), 0.35 / 0.51 mm with
closest-point correspondences. With contours already ~1 px apart the SOM slides points
along the outline and is the weaker correspondence; for larger mismatches (a sphere
template on an ellipsoid, tests) it is the better one.

User-edited contours are accepted as they are drawn: per camera a list of polylines
(arrays (k, 2), pixels, column-row), resampled to 1 px (:func:`recon.som.contour_points`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu
from scipy.spatial import cKDTree

from .camera import Camera
from .mesh import SurfaceMesh
from .shape_data import apply_transform, similarity_transform
from .som import contour_points, distance_to_polylines, icp_similarity_2d, som_adapt

__all__ = [
    "uniform_laplacian", "LaplacianDeformer", "laplacian_deform", "outline_polylines", "silhouette_vertices",
    "closest_points_on_rays", "align_template", "deform_to_contours", "ContourDeformation", "DeformationStep",
    "mask_outline",
]


# ---------------------------------------------------------------------------------------------
# Laplacian surface deformation
# ---------------------------------------------------------------------------------------------
def uniform_laplacian(n_vertices: int, faces) -> sp.csr_matrix:
    """The n x n uniform Laplacian of Eq. 5: ``A_ii = 1``, ``A_ij = -1/|N(i)|`` for each edge neighbour."""
    f = np.asarray(faces, dtype=np.int64)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    e = np.unique(np.sort(e, axis=1), axis=0)
    i = np.concatenate([e[:, 0], e[:, 1]])
    j = np.concatenate([e[:, 1], e[:, 0]])
    n = int(n_vertices)
    adj = sp.csr_matrix((np.ones(len(i)), (i, j)), shape=(n, n))
    deg = np.asarray(adj.sum(axis=1)).ravel()
    inv = np.where(deg > 0, 1.0 / np.maximum(deg, 1), 0.0)
    return (sp.identity(n, format="csr") - sp.diags(inv) @ adj).tocsr()


def _delta_map(current, targets, kind: str) -> np.ndarray:
    """3x3 linear part of the transform taking the anchors' current positions onto their targets."""
    if kind not in ("none", "similarity", "affine"):
        raise ValueError(f"delta_transform must be 'none', 'similarity' or 'affine', got {kind!r}")
    if kind == "none" or len(current) < 3:
        return np.eye(3)
    if kind == "similarity":
        return similarity_transform(current, targets, scaling=True)[:3, :3]
    if kind == "affine":
        if len(current) < 4:
            return np.eye(3)
        a = np.hstack([current, np.ones((len(current), 1))])
        sol, *_ = np.linalg.lstsq(a, targets, rcond=None)
        if np.linalg.matrix_rank(a) < 4:
            return np.eye(3)
        return sol[:3].T


class LaplacianDeformer:
    """Eqs. 3-9 for one mesh: ``deform(anchor_ids, targets)`` -> new vertex positions (N, 3)."""

    def __init__(self, vertices, faces, weight: float = 1.0, delta_transform: str = "none"):
        self.vertices = np.asarray(vertices, float).reshape(-1, 3)
        self.laplacian = uniform_laplacian(len(self.vertices), faces)
        self.delta = self.laplacian @ self.vertices  # Eq. 5: D = A V
        self.weight = float(weight)
        if not self.weight > 0:
            raise ValueError(f"the anchor weight must be positive, got {weight}")
        _delta_map(np.zeros((0, 3)), np.zeros((0, 3)), delta_transform)  # validates the name
        self.delta_transform = delta_transform
        self._ltl = (self.laplacian.T @ self.laplacian).tocsc()

    def deform(self, anchor_ids, targets, soft_ids=None, soft_targets=None, soft_weight: float = 0.0) -> np.ndarray:
        """New vertex positions (N, 3): anchors pulled to ``targets`` with the weight ``w``, and
        optionally further ``soft_ids`` held at ``soft_targets`` with ``soft_weight`` (these do not
        take part in the ``delta_transform`` estimate). A vertex may appear several times."""
        ids = np.asarray(anchor_ids, dtype=np.int64).reshape(-1)
        tg = np.asarray(targets, float).reshape(-1, 3)
        if len(ids) != len(tg):
            raise ValueError(f"{len(ids)} anchors but {len(tg)} target positions")
        if len(ids) == 0:
            raise ValueError("Laplacian deformation needs at least one anchor")
        n = len(self.vertices)
        if ids.min() < 0 or ids.max() >= n:
            raise IndexError("an anchor refers to a vertex that does not exist")
        w2 = self.weight ** 2
        # S'S is diagonal with the (weighted) anchor counts; S' V_s' sums the targets per vertex
        diag = w2 * np.bincount(ids, minlength=n).astype(float)
        rhs_anchor = np.zeros((n, 3))
        np.add.at(rhs_anchor, ids, w2 * tg)
        if soft_ids is not None and len(soft_ids) and soft_weight > 0:
            sid = np.asarray(soft_ids, dtype=np.int64).reshape(-1)
            stg = np.asarray(soft_targets, float).reshape(-1, 3)
            if len(sid) != len(stg):
                raise ValueError(f"{len(sid)} soft anchors but {len(stg)} soft targets")
            if sid.min() < 0 or sid.max() >= n:
                raise IndexError("a soft anchor refers to a vertex that does not exist")
            s2 = float(soft_weight) ** 2
            diag += s2 * np.bincount(sid, minlength=n)
            np.add.at(rhs_anchor, sid, s2 * stg)
        lin = _delta_map(self.vertices[ids], tg, self.delta_transform)
        delta = self.delta @ lin.T  # d'_i
        system = (self._ltl + sp.diags(diag)).tocsc()  # Eq. 9's A'A
        rhs = self.laplacian.T @ delta + rhs_anchor
        # symmetric positive definite: symmetric ordering, diagonal pivots (10x faster than the default)
        lu = splu(system, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
        return lu.solve(rhs)


def laplacian_deform(vertices, faces, anchor_ids, targets, weight: float = 1.0,
                     delta_transform: str = "none") -> np.ndarray:
    """Deform a mesh so that the anchor vertices move to ``targets`` while the differential
    coordinates are kept (least squares, Eq. 4 / 9). See :class:`LaplacianDeformer`."""
    return LaplacianDeformer(vertices, faces, weight, delta_transform).deform(anchor_ids, targets)


# ---------------------------------------------------------------------------------------------
# Contours and silhouettes
# ---------------------------------------------------------------------------------------------
def mask_outline(mask) -> list[np.ndarray]:
    """Outline polylines (column, row) of a boolean mask: the 0.5 level of marching squares."""
    from skimage.measure import find_contours

    m = np.asarray(mask, dtype=float)
    return [c[:, ::-1].copy() for c in find_contours(m, 0.5) if len(c) >= 2]


def outline_polylines(mesh: SurfaceMesh, camera: Camera, border_px: float = 3.0) -> list[np.ndarray]:
    """The outer outline of a mesh's filled silhouette in one camera, as polylines (column, row),
    with the parts within ``border_px`` of the image frame cut away (simulated input contours)."""
    from .render import silhouette_mask

    mask = silhouette_mask(mesh, np.eye(4), camera)
    out = []
    for line in mask_outline(mask):
        inside = _inside_frame(line, camera, border_px)
        # split the polyline where it leaves the frame
        breaks = np.flatnonzero(np.diff(inside.astype(np.int8)) != 0) + 1
        for piece, ok in zip(np.split(line, breaks), np.split(inside, breaks)):
            if ok[0] and len(piece) >= 2:
                out.append(piece)
    return out


def _inside_frame(points, camera: Camera, border_px: float) -> np.ndarray:
    p = np.asarray(points, float)
    b = float(border_px)
    return ((p[:, 0] >= b) & (p[:, 0] <= camera.width - 1 - b) & (p[:, 1] >= b)
            & (p[:, 1] <= camera.height - 1 - b) & np.all(np.isfinite(p), axis=1))


def silhouette_vertices(mesh: SurfaceMesh, camera: Camera, tol_px: float = 1.0,
                        border_px: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """The template's silhouette vertices in one camera: ``(vertex ids (M,), projections (M, 2) px)``.

    Occluding-contour vertices on the outer outline of the filled silhouette (within
    ``tol_px`` of it), away from the image frame.
    """
    from .render import occluding_contour, silhouette_mask

    contour = occluding_contour(mesh, np.eye(4), camera)
    ids = np.unique(contour.edges.reshape(-1))
    if len(ids) == 0:
        return ids.astype(np.int64), np.zeros((0, 2))
    uv = camera.project(mesh.vertices[ids])
    keep = _inside_frame(uv, camera, border_px)
    outline = mask_outline(silhouette_mask(mesh, np.eye(4), camera))
    if not outline:
        return np.zeros(0, np.int64), np.zeros((0, 2))
    tree = cKDTree(np.vstack([contour_points(outline, 0.5)]))
    keep &= tree.query(np.where(np.isfinite(uv), uv, -1e9))[0] <= tol_px
    return ids[keep].astype(np.int64), uv[keep]


def closest_points_on_rays(camera: Camera, uv, points) -> np.ndarray:
    """For each pixel ``uv[i]`` the point of its projection ray closest to ``points[i]`` (world, mm)."""
    origin, d = camera.backproject(np.asarray(uv, float))
    p = np.asarray(points, float)
    s = np.einsum("ij,ij->i", p - origin, d)
    return origin + np.maximum(s, 0.0)[:, None] * d


# ---------------------------------------------------------------------------------------------
# The pipeline
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class DeformationStep:
    """One pass: the 2-D MAD (px) per camera before and after the SOM, anchors per camera, seconds."""

    stage: str
    mad_before_px: list
    mad_after_px: list
    anchors: list
    seconds: float


@dataclass(frozen=True, eq=False)
class ContourDeformation:
    """Result of :func:`deform_to_contours`: the deformed mesh (world frame), the aligned
    (undeformed) template, the 4x4 similarity of the initial alignment, and the steps."""

    mesh: SurfaceMesh
    aligned: SurfaceMesh
    alignment: np.ndarray
    steps: list = field(default_factory=list)
    seconds: float = 0.0


def _prepare_contours(cameras, contours) -> list[tuple[np.ndarray, list]]:
    if len(contours) != len(cameras):
        raise ValueError(f"{len(cameras)} cameras but {len(contours)} contours")
    out = []
    for cam, c in zip(cameras, contours):
        lines = [np.asarray(c, float)] if isinstance(c, np.ndarray) and np.asarray(c).ndim == 2 else \
            [np.asarray(x, float) for x in c]
        lines = [x for x in lines if len(x) > 0]
        if not lines:
            raise ValueError(f"{cam.name}: the contour has no points")
        for x in lines:
            if x.ndim != 2 or x.shape[1] != 2 or not np.all(np.isfinite(x)):
                raise ValueError(f"{cam.name}: contour polylines must be finite (k, 2) pixel arrays")
        out.append((contour_points(lines, 1.0), lines))
    return out


def align_template(mesh: SurfaceMesh, cameras, contours, iterations: int = 5, border_px: float = 3.0,
                   tol_px: float = 1e-3) -> tuple[SurfaceMesh, np.ndarray, list]:
    """Karade's initial alignment (2-D similarity ICP per camera, 3-D similarity of the ray
    point pairs). Returns ``(aligned mesh, 4x4 similarity applied, per iteration the list of
    each camera's MAD (px) between the template projection contour and the input contour
    before that iteration's ICP)``."""
    prepared = _prepare_contours(cameras, contours)
    total = np.eye(4)
    history = []
    current = mesh
    for _ in range(int(iterations)):
        src, dst, mads = [], [], []
        for cam, (pts, lines) in zip(cameras, prepared):
            ids, uv = silhouette_vertices(current, cam, border_px=border_px)
            if len(ids) < 3:
                continue
            icp = icp_similarity_2d(uv, contour_points(lines, 0.25))
            mads.append(float(np.mean(cKDTree(pts).query(uv)[0])))
            src.append(current.vertices[ids])
            dst.append(closest_points_on_rays(cam, icp.points, current.vertices[ids]))
        if not src:
            raise ValueError("the template has no silhouette inside any image")
        m = similarity_transform(np.vstack(src), np.vstack(dst), scaling=True)
        history.append(mads)
        current = SurfaceMesh(apply_transform(m, current.vertices), current.faces, name=current.name)
        total = m @ total
        if len(history) > 1 and max(abs(a - b) for a, b in zip(history[-1], history[-2])) < tol_px:
            break
    return current, total, history


def _seen(mesh: SurfaceMesh, cameras, border_px: float) -> np.ndarray:
    seen = np.zeros(mesh.n_vertices, bool)
    for cam in cameras:
        seen |= _inside_frame(cam.project(mesh.vertices), cam, border_px)
    return seen


def deform_to_contours(template: SurfaceMesh, cameras, contours, *, iterations: int = 1, align: bool = True,
                       weight: float = 1.0, delta_transform: str = "none", som_cycles: int = 60,
                       som_learning_rate=(0.5, 0.1), som_sigma_px=(3.0, 0.1), som_mad_threshold_px: float = 0.375,
                       anchor_tol_px: float = 1.0, border_px: float = 3.0, hold_unseen_weight: float = 0.1,
                       correspondence: str = "som", seed: int = 0) -> ContourDeformation:
    """Deform ``template`` (world frame, placed by its known pose) to the input contours of each camera.

    ``contours[c]``: camera ``c``'s outline as an (K, 2) pixel array or a list of polylines
    (user-drawn or edited). See the module notes for the steps; ``iterations`` repeats the
    SOM + Laplacian pass on the deformed mesh (the paper: 1).

    SOM units: the paper's schedule sigma 3 -> 0.1 is used in pixels (``som_sigma_px``); read
    as mm on the detector (7.5 -> 0.25 px at 0.4 mm/px) the neighbourhood spans more than
    one template-point spacing and the map slides points 20-30 px along the contour, which
    drags the anchors along the bone (measured on the population femur: anchor targets'
    90th-percentile distance to the true surface 2.7 mm against 0.6 mm). The MAD threshold
    default 0.375 px is the paper's 0.15 mm at the synthetic fluoroscope's 0.4 mm pitch.

    ``hold_unseen_weight``: vertices that project outside every image (the femoral shaft and
    head in a knee view) are softly held where the alignment put them (0 = the paper's
    unconstrained Laplacian, where the unseen part drifts by tens of mm as the Laplacian
    extrapolates small slopes at the frame edge; the paper truncates the template instead).

    ``correspondence``: "som" (the paper) or "closest" (each template contour point goes to
    the closest input contour point, if within 15 px; no sliding along the contour). After the alignment the
    contours already agree to about 1 px, and then "closest" gives the better anchors
    (measured in the shape benchmark).
    """
    if correspondence not in ("som", "closest"):
        raise ValueError(f"correspondence must be 'som' or 'closest', got {correspondence!r}")
    t0 = time.perf_counter()
    cameras = list(cameras)
    prepared = _prepare_contours(cameras, contours)
    steps: list[DeformationStep] = []
    alignment = np.eye(4)
    current = template
    if align:
        ta = time.perf_counter()
        current, alignment, hist = align_template(template, cameras, contours, border_px=border_px)
        steps.append(DeformationStep("align", hist[0] if hist else [], hist[-1] if hist else [], [],
                                     time.perf_counter() - ta))
    aligned = current
    for _ in range(int(iterations)):
        ts = time.perf_counter()
        ids_all, targets_all, before, after, counts = [], [], [], [], []
        for cam, (pts, lines) in zip(cameras, prepared):
            ids, uv = silhouette_vertices(current, cam, border_px=border_px)
            if len(ids) < 3:
                before.append(float("nan"))
                after.append(float("nan"))
                counts.append(0)
                continue
            if correspondence == "som":
                moved = som_adapt(uv, pts, cycles=som_cycles, learning_rate=som_learning_rate, sigma=som_sigma_px,
                                  mad_threshold=som_mad_threshold_px, shuffle_seed=seed).points
            else:
                moved = pts[cKDTree(pts).query(uv)[1]]
            near = distance_to_polylines(moved, lines) <= anchor_tol_px
            if correspondence == "closest":  # a closest point always lies on the contour: cap the shift
                near &= np.linalg.norm(moved - uv, axis=1) <= 15.0
            before.append(float(np.mean(distance_to_polylines(uv, lines))))
            after.append(float(np.mean(distance_to_polylines(moved[near], lines))) if near.any() else float("nan"))
            counts.append(int(near.sum()))
            ids_all.append(ids[near])
            targets_all.append(closest_points_on_rays(cam, moved[near], current.vertices[ids[near]]))
        if not ids_all or sum(counts) < 4:
            raise ValueError("too few silhouette vertices matched the input contours to deform the template")
        unseen = np.flatnonzero(~_seen(current, cameras, 0.0))
        deformer = LaplacianDeformer(current.vertices, current.faces, weight, delta_transform)
        new = deformer.deform(np.concatenate(ids_all), np.vstack(targets_all), soft_ids=unseen,
                              soft_targets=current.vertices[unseen], soft_weight=hold_unseen_weight)
        current = SurfaceMesh(new, current.faces, name=template.name)
        steps.append(DeformationStep("deform", before, after, counts, time.perf_counter() - ts))
    return ContourDeformation(current, aligned, alignment, steps, time.perf_counter() - t0)
