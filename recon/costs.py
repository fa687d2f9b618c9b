"""Cost terms for registering bone or implant models to one frame seen by one or two cameras.

Every term is a vector of residuals with an analytic Jacobian, so that it can be used
alone or in a weighted sum by :func:`scipy.optimize.least_squares` (see
:meth:`FrameCost.least_squares_problem`) or by :mod:`recon.register`'s own
Levenberg-Marquardt loop. ``cost = sum(residuals ** 2)``; each term is normalised so that
its cost is dimensionless, about 0 for a perfect fit and 1 when nothing matches.

Model points
------------
Points are sampled every ``spacing_px`` of projected length along the occluding contour of
each model in each camera (:func:`contour_sample`, from :func:`recon.render.occluding_contour`).
``contour="outer"`` keeps only the silhouette's outline (metal implants show no internal
contours: the metal saturates); ``"all"`` keeps the internal contours too (bones). Outline
points know their outward image direction, which the edge polarity and the edge-bias
offset use.

Terms
-----
``"edge"`` -- edge distance (Fregly et al.), truncated at ``tau = truncation_px`` and divided
    by it, averaged over the points of each (bone, view) group and over the groups:
    ``cost = mean_g mean_i (min(|d_i|, tau) / tau)^2``. Two edge models:
    ``"line"`` (default when the evidence has sub-pixel edges): ``d`` is the signed distance
    to the tangent line of the nearest edge pixel's sub-pixel edge (:func:`edge_line_residuals`),
    with edge polarity (an outline point does not match an edge whose gradient points the
    wrong way); ``"distance"``: ``d`` is the bilinear distance-map value
    (:func:`edge_distance_residuals`). Points outside the image or behind the source cost
    the maximum. The edge-bias correction compares outline points with the image
    ``edge_offset_px`` inside the outline.
``"matched"`` -- one-to-one matched residuals (Zhang et al. 2023, section 2.3): every image
    edge point within ``tau`` of the projected outline is matched to its nearest outline
    point; of several edge points matched to one outline point only the closest is kept
    (one-to-one); pairs further apart than ``reject_sigma`` (3) times the RMS pair distance
    are rejected as mismatches. Each kept pair gives the two residuals
    ``(projected - edge) / tau``; an outline point without a kept pair costs the maximum (a
    constant 1, so that losing matches never lowers the cost). Normalised like "edge".
``"collision"`` -- for two bones, a cheap interpenetration penalty: a subset of each mesh's
    vertices is carried into the other mesh's frame and its signed distance approximated by
    ``n . (q - p)`` with ``p`` the nearest vertex of the other mesh and ``n`` its (area
    weighted) vertex normal; penetration depths beyond ``tolerance_mm`` are residuals in mm,
    divided by ``sqrt`` of the number of tested vertices. It is not the KPCA paper's
    collision score (its eq. 18 / Algorithm 2), which is a later item.

Points that cannot show an edge are left out of the edge term (each group is averaged over
the rest): outside the image or in its ignore mask (bones reach beyond the field of view),
and, with two bones, behind the other bone's silhouette (``outside_view`` and
``occlusion`` in :class:`FrameCost`).

Pose parameters
---------------
Around a current estimate each bone has the local parameters ``(omega (3, rad), delta
(3, mm)[, dscale])``: a rotation ``exp(omega)`` about the axes of the world (camera-1) frame
through the bone's current centroid, then a translation ``delta`` of the centroid in the
world frame, and optionally an additive change of the isotropic scale ``lambda`` (Zhang's
scale factor, applied about the model's vertex centroid ``c``:
``X_world = R (c + lambda (X_model - c)) + t``). Rotating about the centroid instead of the
model origin decouples rotation from translation (bone models are often far from their
origin). :func:`apply_step` composes a step into a :class:`BoneState`.

Per-frame evidence
------------------
:class:`FrameEvidence` holds what is computed once per frame and camera: the edge map, the
ignore mask, distance maps truncated at 20/10/5 px (others on demand), the nearest-edge
map, the edge pixel list and the edges' sub-pixel positions and normals. Build it with
:func:`frame_evidence` (from an image, ~45 ms at 1024x1024) or :meth:`FrameEvidence.from_edges`.

Speed (2 cores): one evaluation of the edge term with its Jacobian costs ~0.3 ms for a 12k-face
implant in one 1024x1024 view, ~1.5 ms for a 73k-face model in two views (the silhouette mask
that classifies the outline is reused while the projection moves by less than a pixel; a fresh
mask costs 1.5 ms / 6 ms per view for these models).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import cv2
import numba
import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from . import features as F
from .camera import Camera
from .edge_offsets import edge_offset_variation
from .mesh import SurfaceMesh
from .pose import Pose
from .render import occluding_contour, silhouette_mask

__all__ = [
    "FrameEvidence", "frame_evidence", "evidence_level", "BoneState", "apply_step", "model_centre", "visible_centre",
    "contour_points_model", "contour_sample", "ContourSample", "CONTOURS", "project_with_jacobian", "edge_distance_residuals", "edge_line_residuals", "edge_polarity", "matched_residuals",
    "CollisionPenalty", "CostWeights", "FrameCost", "Linearisation", "DEFAULT_TRUNCATIONS_PX",
]

#: The coarse-to-fine truncation schedule (px) whose distance maps are precomputed.
DEFAULT_TRUNCATIONS_PX: tuple[float, ...] = (20.0, 10.0, 5.0)
#: Edge models of the "edge" term.
EDGE_MODELS = ("auto", "line", "distance")
#: Hidden points (outside the view, occluded) are left out of a group only while at least
#: this many of its points remain (80 px of outline at the default 2 px spacing).
MIN_VISIBLE_POINTS = 40
#: Fewer edge pixels than this (after masking) and a frame has "no usable edges".
MIN_EDGE_PIXELS = 50


# ---------------------------------------------------------------------------------------------
# Per-frame evidence
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class FrameEvidence:
    """What one camera's frame offers the cost terms, computed once per frame.

    Attributes
    ----------
    camera : the camera that took the frame (its size is the maps' size).
    edges : bool (H, W) edge map, ignore mask already applied.
    ignore_mask : bool (H, W), True = ignored (collimation, border, user masks), or None.
    distance_px : float32 (H, W) untruncated Euclidean distance to the nearest edge pixel.
    nearest : int32 (H, W, 2) ``(row, col)`` of the nearest edge pixel (-1 without edges).
    edge_points_px : float64 (K, 2) ``(col, row)`` of every edge pixel (row-major order).
    distance_maps : truncated distance maps by truncation (px); see :meth:`distance_map`.
    edge_subpixel_px : float64 (K, 2) sub-pixel edge positions ``(col, row)`` (each edge pixel
        moved along its gradient to the vertex of a parabola through the gradient magnitude
        at -1, 0, +1 px), or None when built without the image gradient.
    edge_normals : float64 (K, 2) unit gradient directions ``(d/dcol, d/drow)`` at the edge
        pixels, or None.
    edge_index : int32 (H, W) index into the edge arrays of each edge pixel, -1 elsewhere.
    """

    camera: Camera
    edges: np.ndarray
    ignore_mask: np.ndarray | None
    distance_px: np.ndarray
    nearest: np.ndarray
    edge_points_px: np.ndarray
    distance_maps: dict = field(default_factory=dict)
    edge_subpixel_px: np.ndarray | None = None
    edge_normals: np.ndarray | None = None
    edge_index: np.ndarray | None = None

    @classmethod
    def from_edges(cls, edges, camera: Camera, *, ignore_mask=None, gradient=None, subpixel=None,
                   truncations_px: Sequence[float] = DEFAULT_TRUNCATIONS_PX) -> "FrameEvidence":
        """Evidence from a ready edge map (bool, ``(camera.height, camera.width)``).

        ``gradient``: optional ``(g_col, g_row)`` float images of the (smoothed) image gradient;
        with it the edges get sub-pixel positions and normals (the "line" edge model).
        ``subpixel``: instead, ready ``(positions (K, 2), normals (K, 2))`` of the K edge pixels
        in ``np.nonzero(edges)`` order (after the ignore mask), e.g. pooled for a pyramid level.
        """
        edges = np.ascontiguousarray(edges, dtype=bool)
        _check_shape(edges.shape, camera, "edge map")
        if ignore_mask is not None:
            ignore_mask = np.ascontiguousarray(ignore_mask, dtype=bool)
            _check_shape(ignore_mask.shape, camera, "ignore mask")
            edges = edges & ~ignore_mask
        dist, nearest = F.edge_distance_and_nearest(edges)
        rows, cols = np.nonzero(edges)
        points = np.stack([cols, rows], axis=1).astype(np.float64)
        maps = {float(t): np.minimum(dist, np.float32(t)) for t in truncations_px}
        index = np.full(edges.shape, -1, np.int32)
        index[rows, cols] = np.arange(len(rows), dtype=np.int32)
        sub = normals = None
        if gradient is not None:
            gx = np.ascontiguousarray(gradient[0], dtype=np.float32)
            gy = np.ascontiguousarray(gradient[1], dtype=np.float32)
            _check_shape(gx.shape, camera, "gradient image")
            _check_shape(gy.shape, camera, "gradient image")
            sub, normals = _subpixel_edges(points, gx, gy)
        elif subpixel is not None:
            sub = np.ascontiguousarray(subpixel[0], dtype=np.float64).reshape(-1, 2)
            normals = np.ascontiguousarray(subpixel[1], dtype=np.float64).reshape(-1, 2)
            if len(sub) != len(points) or len(normals) != len(points):
                raise ValueError(f"camera {camera.name!r}: {len(sub)} sub-pixel edges for {len(points)} edge pixels")
        arrays = [edges, dist, nearest, points, index, *maps.values()]
        arrays += [a for a in (sub, normals) if a is not None]
        for a in arrays:
            a.setflags(write=False)
        return cls(camera, edges, ignore_mask, dist, nearest, points, maps, sub, normals, index)

    @property
    def n_edge_pixels(self) -> int:
        return len(self.edge_points_px)

    @property
    def has_subpixel(self) -> bool:
        return self.edge_subpixel_px is not None

    @property
    def shape(self) -> tuple[int, int]:
        return self.edges.shape

    def distance_map(self, truncation_px: float) -> np.ndarray:
        """The distance map truncated at ``truncation_px`` (cached on first use)."""
        key = float(truncation_px)
        m = self.distance_maps.get(key)
        if m is None:
            if not (np.isfinite(key) and key > 0):
                raise ValueError(f"truncation must be a positive number of pixels, got {truncation_px}")
            m = np.minimum(self.distance_px, np.float32(key))
            m.setflags(write=False)
            self.distance_maps[key] = m
        return m

    def require_edges(self, minimum: int = MIN_EDGE_PIXELS) -> "FrameEvidence":
        if self.n_edge_pixels < minimum:
            raise ValueError(
                f"camera {self.camera.name!r}: the image has no usable edges ({self.n_edge_pixels} edge pixels "
                f"after masking, need at least {minimum}); check the image, the edge thresholds and the ignore mask"
            )
        return self


@numba.njit(cache=True, nogil=True)
def _bilinear(img, x, y):  # pragma: no cover - numba
    h, w = img.shape
    x = min(max(x, 0.0), w - 1.0)
    y = min(max(y, 0.0), h - 1.0)
    x0 = min(int(math.floor(x)), w - 2) if w > 1 else 0
    y0 = min(int(math.floor(y)), h - 2) if h > 1 else 0
    fx = x - x0
    fy = y - y0
    top = img[y0, x0] + fx * (img[y0, min(x0 + 1, w - 1)] - img[y0, x0])
    bot = img[min(y0 + 1, h - 1), x0] + fx * (img[min(y0 + 1, h - 1), min(x0 + 1, w - 1)] - img[min(y0 + 1, h - 1), x0])
    return top + fy * (bot - top)


@numba.njit(cache=True, nogil=True)
def _subpixel_edges(points, gx, gy):  # pragma: no cover - numba
    n = points.shape[0]
    sub = np.empty((n, 2))
    nrm = np.empty((n, 2))
    for k in range(n):
        c = int(points[k, 0])
        r = int(points[k, 1])
        ux = float(gx[r, c])
        uy = float(gy[r, c])
        m0 = math.sqrt(ux * ux + uy * uy)
        if m0 <= 0:
            sub[k, 0] = points[k, 0]
            sub[k, 1] = points[k, 1]
            nrm[k, 0] = 1.0
            nrm[k, 1] = 0.0
            continue
        ux /= m0
        uy /= m0
        ax = _bilinear(gx, c + ux, r + uy)
        ay = _bilinear(gy, c + ux, r + uy)
        bx = _bilinear(gx, c - ux, r - uy)
        by = _bilinear(gy, c - ux, r - uy)
        mp = math.sqrt(ax * ax + ay * ay)
        mm = math.sqrt(bx * bx + by * by)
        den = mm - 2.0 * m0 + mp
        off = 0.0
        if den < 0:
            off = 0.5 * (mm - mp) / den
            off = min(max(off, -0.5), 0.5)
        sub[k, 0] = c + off * ux
        sub[k, 1] = r + off * uy
        nrm[k, 0] = ux
        nrm[k, 1] = uy
    return sub, nrm


def _check_shape(shape, camera: Camera, what: str) -> None:
    if tuple(shape) != (camera.height, camera.width):
        raise ValueError(
            f"camera {camera.name!r}: the {what} is {shape[1]}x{shape[0]} px but the calibration is for "
            f"{camera.width}x{camera.height} px images"
        )


def frame_evidence(
    image,
    camera: Camera,
    *,
    sigma_px: float = 1.0,
    low: float = 10.0,
    high: float = 30.0,
    keep_near_dark=None,
    min_length_px: int = 0,
    ignore_mask=None,
    mask_collimation: bool = True,
    border_px: int = 8,
    truncations_px: Sequence[float] = DEFAULT_TRUNCATIONS_PX,
) -> FrameEvidence:
    """Edges (Gaussian ``sigma_px`` + Canny ``low/high``, 8-bit units) and their distance maps.

    The defaults (sigma 1 px, Canny 10/30) were chosen on the real frames: 30/90 misses long
    stretches of a femoral component's outline where it lies over dense soft tissue
    (gradient 14-40 units in the biplane frames), and sigma 1.5 costs accuracy; the clutter
    that low thresholds let in is handled by the truncation, the outline-only contour and
    the edge polarity.

    The ignore mask is ``ignore_mask`` OR the blank collimation surround
    (:func:`recon.features.ignore_collimation`, when ``mask_collimation``) OR a
    ``border_px`` frame border. ``keep_near_dark`` is passed to
    :func:`recon.features.gaussian_canny` (keeps edges near dark metal; off by default:
    bone is not dark, and a tight gate loses thin metal such as a tibial tray's rim).

    The edges get sub-pixel positions and normals from the Sobel gradient of the same
    smoothed image (see :class:`FrameEvidence`). Raises ``ValueError`` when the image size
    disagrees with the camera's.
    """
    img = np.asarray(image)
    if img.ndim != 2:
        raise ValueError(f"expected a 2-D grey image, got shape {img.shape}")
    _check_shape(img.shape, camera, "image")
    ignore = np.zeros(img.shape, bool) if ignore_mask is None else np.asarray(ignore_mask, bool).copy()
    _check_shape(ignore.shape, camera, "ignore mask")
    if mask_collimation:
        ignore |= F.ignore_collimation(img)
    if border_px:
        ignore |= F.ignore_border(img.shape, border_px)
    edges = F.gaussian_canny(img, sigma_px, low, high, keep_near_dark=keep_near_dark, ignore_mask=ignore,
                             min_length_px=min_length_px)
    smooth = F.normalise_image(img) * np.float32(255.0)
    if sigma_px > 0:
        smooth = cv2.GaussianBlur(smooth, (0, 0), float(sigma_px), borderType=cv2.BORDER_REFLECT_101)
    gx = cv2.Sobel(smooth, cv2.CV_32F, 1, 0, ksize=3, borderType=cv2.BORDER_REPLICATE)
    gy = cv2.Sobel(smooth, cv2.CV_32F, 0, 1, ksize=3, borderType=cv2.BORDER_REPLICATE)
    return FrameEvidence.from_edges(edges, camera, ignore_mask=ignore, gradient=(gx, gy),
                                    truncations_px=truncations_px)


def evidence_level(evidence: FrameEvidence, level: int) -> FrameEvidence:
    """``evidence`` at pyramid level ``level`` (half the resolution per level; 0: itself).

    The edges are pooled from the full-resolution ones (:func:`recon.features.pool_edges`,
    "area" convention: level-``l`` pixel centre ``u_l = (u_0 + 0.5) / 2^l - 0.5``), with their
    sub-pixel positions and normals, and the camera is the same camera seen through the
    pooled image (cropped to whole blocks, then :meth:`recon.camera.Camera.with_image_size`),
    so that a world point projects at level ``l`` exactly where its level-0 projection maps to.
    Distances in pixels are ``2^-l`` of the level-0 ones. Cached on the evidence.
    """
    level = int(level)
    if level == 0:
        return evidence
    cache = evidence.__dict__.setdefault("_levels", {})
    hit = cache.get(level)
    if hit is not None:
        return hit
    f = 1 << level
    cam = evidence.camera
    w, h = cam.width // f, cam.height // f
    crop = replace(cam, width=w * f, height=h * f)
    camera = crop.with_image_size(w, h)
    edges, sub, normals, ignore = F.pool_edges(evidence.edges, level, subpixel_px=evidence.edge_subpixel_px,
                                              normals=evidence.edge_normals, ignore_mask=evidence.ignore_mask)
    if ignore is not None:
        rows, cols = np.nonzero(edges)
        keep = ~ignore[rows, cols]
        edges = edges & ~ignore
        if sub is not None:
            sub, normals = sub[keep], normals[keep]
    truncations = tuple(sorted({t / f for t in evidence.distance_maps}))
    out = FrameEvidence.from_edges(edges, camera, ignore_mask=ignore, truncations_px=truncations or DEFAULT_TRUNCATIONS_PX,
                                   subpixel=None if sub is None else (sub, normals))
    cache[level] = out
    return out


# ---------------------------------------------------------------------------------------------
# Bone state and the local parameterisation
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class BoneState:
    """A bone's pose and isotropic scale: ``X_world = R (c + scale (X - c)) + t``.

    ``c`` is the model's vertex centroid (:func:`model_centre`); ``scale`` 1 is rigid.
    """

    pose: Pose
    scale: float = 1.0

    def world_points(self, points_model, centre_model) -> np.ndarray:
        p = np.asarray(points_model, float)
        c = np.asarray(centre_model, float)
        return self.pose.apply(c + self.scale * (p - c))


def model_centre(mesh: SurfaceMesh) -> np.ndarray:
    """The vertex centroid (model frame, mm) rotations and scaling are applied about."""
    cached = mesh.__dict__.get("_costs_centre")
    if cached is None:
        cached = mesh.vertices.mean(axis=0)
        cached.setflags(write=False)
        mesh.__dict__["_costs_centre"] = cached
    return cached


def visible_centre(mesh: SurfaceMesh, state: BoneState, cameras) -> np.ndarray:
    """The centroid (model frame, mm) of the vertices that project inside at least one camera's
    image at ``state``; the vertex centroid when none does or no camera is given.

    Registration turns a bone about this point: a long bone's vertex centroid lies far up its
    shaft, often outside the field of view, and rotating about it swings the visible part
    sideways, a rotation-translation coupling the optimisers follow badly (see
    :mod:`recon.register` and :func:`recon.energy.register_energy`)."""
    if not cameras:
        return np.asarray(model_centre(mesh), float)
    world = state.world_points(mesh.vertices, model_centre(mesh))
    seen = np.zeros(mesh.n_vertices, bool)
    for cam in cameras:
        uv = cam.project(world)
        seen |= np.all(np.isfinite(uv), axis=1) & (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & \
            (uv[:, 0] <= cam.width - 1) & (uv[:, 1] <= cam.height - 1)
    if seen.sum() < 3:
        return np.asarray(model_centre(mesh), float)
    return mesh.vertices[seen].mean(axis=0)


def apply_step(state: BoneState, step, centre_model, *, scale_bounds=(0.5, 2.0)) -> BoneState:
    """Compose a local step ``(omega (rad), delta (mm)[, dscale])`` into ``state``.

    The centroid moves from ``c_w`` to ``c_w + delta``; the rotation becomes
    ``exp(omega) R``; the scale ``scale + dscale`` (clipped to ``scale_bounds``).
    """
    step = np.asarray(step, float)
    r = state.pose.rotation
    c = np.asarray(centre_model, float)
    c_world = r @ c + state.pose.translation_mm
    r_new = Rotation.from_rotvec(step[:3]).as_matrix() @ r
    t_new = c_world + step[3:6] - r_new @ c
    scale = state.scale
    if len(step) > 6:
        scale = float(np.clip(scale + step[6], *scale_bounds))
    return BoneState(Pose.from_rt(r_new, t_new), scale)


def _left_jacobian_so3(omega) -> np.ndarray:
    """``exp(omega + d) ~= exp(J_l(omega) d) exp(omega)``."""
    omega = np.asarray(omega, float)
    theta = float(np.linalg.norm(omega))
    k = np.array([[0, -omega[2], omega[1]], [omega[2], 0, -omega[0]], [-omega[1], omega[0], 0]])
    if theta < 1e-8:
        return np.eye(3) + 0.5 * k
    return (np.eye(3) + (1 - math.cos(theta)) / theta ** 2 * k
            + (theta - math.sin(theta)) / theta ** 3 * (k @ k))


# ---------------------------------------------------------------------------------------------
# Contour points and their projection with derivatives
# ---------------------------------------------------------------------------------------------
def _contour_pose(state: BoneState, centre_model, camera: Camera) -> Pose:
    """A rigid pose under which the unscaled mesh has the scaled mesh's occluding contour.

    The contour depends on where the source lies in the model frame: map the source
    back through the scaling and place a rigid copy so that it sees the same.
    """
    if state.scale == 1.0:
        return state.pose
    c = np.asarray(centre_model, float)
    src_world = camera.source_position_mm
    r, t = state.pose.rotation, state.pose.translation_mm
    src_model = c + (r.T @ (src_world - t) - c) / state.scale
    return Pose.from_rt(r, src_world - r @ src_model)


CONTOURS = ("outer", "all")


@dataclass(frozen=True, eq=False)
class ContourSample:
    """Points along a model's occluding contour in one camera.

    points_model : (N, 3) model-frame points (mm).
    outward_px : (N, 2) unit image direction pointing out of the filled silhouette at each
        point on the outline; (0, 0) for internal-contour points (and for every point when
        the outline was not classified).
    """

    points_model: np.ndarray
    outward_px: np.ndarray

    def __len__(self) -> int:
        return len(self.points_model)


def contour_sample(mesh: SurfaceMesh, state: BoneState | Pose, camera: Camera, spacing_px: float = 2.0, *,
                   contour: str = "all", classify: bool | None = None, mask_cache: dict | None = None) -> ContourSample:
    """Points along the occluding contour seen by ``camera``, about ``spacing_px`` apart in the
    image (by cumulative projected length, so tiny mesh edges do not crowd the sample).

    ``contour="all"`` keeps every occluding-contour edge (the outline and the internal
    contours, e.g. the far condyle of a bone); ``"outer"`` keeps only the points on the
    outline of the filled silhouette. The outline test renders the silhouette mask over the
    contour's bounding box: a point is on the outline when the point 1.5 px to one side of
    it, across its edge, is outside the mask (that side is its outward direction). Metal
    implants show no internal contours (the metal saturates), so use ``"outer"`` for them.
    ``classify`` (default: only for ``"outer"``) also fills ``outward_px`` for ``"all"``.

    ``mask_cache``: a dict (one per mesh and camera) in which the last silhouette mask is kept
    and reused while the model's projection has moved by less than 0.5 px since it was
    rendered (the outline test has 1.5 px of margin); optimisers pass one to avoid a
    rasterisation per cost evaluation.
    """
    if contour not in CONTOURS:
        raise ValueError(f"contour must be one of {CONTOURS}, got {contour!r}")
    if isinstance(state, Pose):
        state = BoneState(state)
    classify = (contour == "outer") if classify is None else (bool(classify) or contour == "outer")
    rigid = _contour_pose(state, model_centre(mesh), camera)
    c = occluding_contour(mesh, rigid, camera)
    if len(c) == 0:
        return ContourSample(np.empty((0, 3)), np.empty((0, 2)))
    pts, uv, normal = _sample_edges_3d(c.edges, c.points_px, mesh.vertices, float(spacing_px))
    if not classify or len(pts) == 0:
        return ContourSample(pts, np.zeros((len(pts), 2)))
    if mask_cache is None:
        mask, x0, y0 = _cropped_mask(mesh, rigid, camera, c.points_px)
    else:
        mask, x0, y0 = _cached_mask(mask_cache, mesh, rigid, camera, c.points_px)
    side = _outline_side(mask, x0, y0, uv, normal, 1.5)
    outward = normal * side[:, None]
    if contour == "outer":
        keep = side != 0
        return ContourSample(pts[keep], outward[keep])
    return ContourSample(pts, outward)


def contour_points_model(mesh: SurfaceMesh, state: BoneState | Pose, camera: Camera,
                         spacing_px: float = 2.0, *, contour: str = "all") -> np.ndarray:
    """Model-frame points (N, 3) of :func:`contour_sample`."""
    return contour_sample(mesh, state, camera, spacing_px, contour=contour).points_model


def _box_corners(mesh: SurfaceMesh) -> np.ndarray:
    cached = mesh.__dict__.get("_costs_corners")
    if cached is None:
        lo, hi = mesh.bounding_box_mm
        cached = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        mesh.__dict__["_costs_corners"] = cached
    return cached


def _cached_mask(cache: dict, mesh, rigid_pose: Pose, camera: Camera, points_px, tolerance_px: float = 0.5):
    """The cached silhouette mask when the projection has moved by less than ``tolerance_px``, or
    has moved (nearly) rigidly in the image -- then the mask is reused shifted by whole pixels,
    as long as the remaining error stays below 0.75 px (the outline test has 1.5 px of margin)."""
    corners = camera.project(rigid_pose.apply(_box_corners(mesh)))
    hit = cache.get("mask")
    if hit is not None and np.all(np.isfinite(corners)):
        moved = corners - hit[0]
        if np.max(np.abs(moved)) < tolerance_px:
            cache["hits"] = cache.get("hits", 0) + 1
            return hit[1]
        shift = np.rint(moved.mean(axis=0))
        if np.max(np.abs(moved - shift)) < 0.75:
            cache["shifted"] = cache.get("shifted", 0) + 1
            mask, x0, y0 = hit[1]
            return mask, x0 + int(shift[0]), y0 + int(shift[1])
    out = _cropped_mask(mesh, rigid_pose, camera, points_px)
    cache["mask"] = (corners, out)
    cache["renders"] = cache.get("renders", 0) + 1
    return out


def _cropped_mask(mesh, rigid_pose, camera: Camera, points_px, margin_px: int = 4):
    """The filled silhouette over the contour's bounding box: ``(mask, col0, row0)``."""
    if camera.distortion is not None and not camera.distortion.is_identity:
        return silhouette_mask(mesh, rigid_pose, camera), 0, 0
    p = points_px.reshape(-1, 2)
    p = p[np.all(np.isfinite(p), axis=1)]
    x0 = int(math.floor(max(p[:, 0].min(), -margin_px))) - margin_px
    y0 = int(math.floor(max(p[:, 1].min(), -margin_px))) - margin_px
    x1 = int(math.ceil(min(p[:, 0].max(), camera.width + margin_px))) + margin_px
    y1 = int(math.ceil(min(p[:, 1].max(), camera.height + margin_px))) + margin_px
    crop = replace(camera, width=max(x1 - x0 + 1, 1), height=max(y1 - y0 + 1, 1),
                   cx=camera.cx - x0, cy=camera.cy - y0)
    return silhouette_mask(mesh, rigid_pose, crop), x0, y0


@numba.njit(cache=True, nogil=True)
def _outline_side(mask, x0, y0, uv, normal, offset):  # pragma: no cover - numba
    """+1 / -1: the side of ``normal`` that is outside the mask (the outline); 0: inside on
    both sides (an internal contour). Outside on both sides (a sliver) counts as +1."""
    h, w = mask.shape
    n = uv.shape[0]
    side = np.zeros(n)
    for i in range(n):
        for s in (1.0, -1.0):
            c = int(math.floor(uv[i, 0] + s * offset * normal[i, 0] - x0 + 0.5))
            r = int(math.floor(uv[i, 1] + s * offset * normal[i, 1] - y0 + 0.5))
            if c < 0 or r < 0 or c >= w or r >= h or not mask[r, c]:
                side[i] = s
                break
    return side


@numba.njit(cache=True, nogil=True)
def _sample_edges_3d(edges, points_px, vertices, spacing):  # pragma: no cover - numba
    """Points every ``spacing`` px of cumulative projected length: model-frame positions,
    image positions (linear in the image) and the unit image normal of their edge."""
    n = edges.shape[0]
    lengths = np.empty(n)
    total = 0.0
    for k in range(n):
        dx = points_px[k, 1, 0] - points_px[k, 0, 0]
        dy = points_px[k, 1, 1] - points_px[k, 0, 1]
        lengths[k] = math.sqrt(dx * dx + dy * dy)
        if not (lengths[k] == lengths[k]):
            lengths[k] = 0.0
        total += lengths[k]
    m = int(total / spacing) + 1
    out = np.empty((m, 3))
    uv = np.empty((m, 2))
    nrm = np.empty((m, 2))
    count = 0
    acc = 0.5 * spacing  # arc length at which the next point is due
    pos = 0.0
    for k in range(n):
        length = lengths[k]
        if length <= 0.0:
            continue
        end = pos + length
        dx = (points_px[k, 1, 0] - points_px[k, 0, 0]) / length
        dy = (points_px[k, 1, 1] - points_px[k, 0, 1]) / length
        while acc < end and count < m:
            f = (acc - pos) / length
            a = edges[k, 0]
            b = edges[k, 1]
            for j in range(3):
                out[count, j] = vertices[a, j] + f * (vertices[b, j] - vertices[a, j])
            uv[count, 0] = points_px[k, 0, 0] + f * (points_px[k, 1, 0] - points_px[k, 0, 0])
            uv[count, 1] = points_px[k, 0, 1] + f * (points_px[k, 1, 1] - points_px[k, 0, 1])
            nrm[count, 0] = -dy
            nrm[count, 1] = dx
            count += 1
            acc += spacing
        pos = end
    return out[:count].copy(), uv[:count].copy(), nrm[:count].copy()


def project_with_jacobian(points_model, state: BoneState, centre_model, camera: Camera):
    """Project model points and differentiate w.r.t. the local parameters.

    Returns ``(uv (N, 2) px, jac (N, 2, 7))`` with columns ``omega_x, omega_y, omega_z (per
    rad), delta_x, delta_y, delta_z (per mm), dscale``; see the module notes. Points at or
    behind the source give NaN and zero derivatives. Distortion is included.
    """
    p = np.ascontiguousarray(points_model, dtype=np.float64).reshape(-1, 3)
    d = camera.distortion
    has_dist = d is not None and not d.is_identity
    dist = d.coefficients if has_dist else np.zeros(5)
    w2c = camera.world_to_camera
    uv, jac = _project_kernel(
        p, np.ascontiguousarray(state.pose.rotation), np.ascontiguousarray(state.pose.translation_mm),
        np.ascontiguousarray(centre_model, dtype=np.float64), float(state.scale),
        np.ascontiguousarray(w2c[:3, :3]), np.ascontiguousarray(w2c[:3, 3]),
        camera.fx, camera.fy, camera.cx, camera.cy, camera.skew, dist, has_dist,
    )
    return uv, jac


@numba.njit(cache=True, nogil=True)
def _project_kernel(p, r, t, c, lam, a, b, fx, fy, cx, cy, skew, dist, has_dist):  # pragma: no cover
    n = p.shape[0]
    uv = np.empty((n, 2))
    jac = np.zeros((n, 2, 7))
    k1, k2, p1, p2, k3 = dist[0], dist[1], dist[2], dist[3], dist[4]
    dxw = np.empty((3, 7))
    dxc = np.empty((3, 7))
    for i in range(n):
        # Y = X_world - c_world = lam R (p - c);  X_world = R c + t + Y
        ux = p[i, 0] - c[0]
        uy = p[i, 1] - c[1]
        uz = p[i, 2] - c[2]
        rx = r[0, 0] * ux + r[0, 1] * uy + r[0, 2] * uz
        ry = r[1, 0] * ux + r[1, 1] * uy + r[1, 2] * uz
        rz = r[2, 0] * ux + r[2, 1] * uy + r[2, 2] * uz
        yx, yy, yz = lam * rx, lam * ry, lam * rz
        wx = r[0, 0] * c[0] + r[0, 1] * c[1] + r[0, 2] * c[2] + t[0] + yx
        wy = r[1, 0] * c[0] + r[1, 1] * c[1] + r[1, 2] * c[2] + t[1] + yy
        wz = r[2, 0] * c[0] + r[2, 1] * c[1] + r[2, 2] * c[2] + t[2] + yz
        xc = a[0, 0] * wx + a[0, 1] * wy + a[0, 2] * wz + b[0]
        yc = a[1, 0] * wx + a[1, 1] * wy + a[1, 2] * wz + b[1]
        zc = a[2, 0] * wx + a[2, 1] * wy + a[2, 2] * wz + b[2]
        if not zc > 1e-3:
            uv[i, 0] = np.nan
            uv[i, 1] = np.nan
            continue
        # d X_world / d params: omega -> e_k x Y ; delta -> I ; dscale -> R (p - c)
        dxw[0, 0] = 0.0
        dxw[1, 0] = -yz
        dxw[2, 0] = yy
        dxw[0, 1] = yz
        dxw[1, 1] = 0.0
        dxw[2, 1] = -yx
        dxw[0, 2] = -yy
        dxw[1, 2] = yx
        dxw[2, 2] = 0.0
        for q in range(3):
            for j in range(3):
                dxw[j, 3 + q] = 1.0 if j == q else 0.0
        dxw[0, 6] = rx
        dxw[1, 6] = ry
        dxw[2, 6] = rz
        for q in range(7):
            dxc[0, q] = a[0, 0] * dxw[0, q] + a[0, 1] * dxw[1, q] + a[0, 2] * dxw[2, q]
            dxc[1, q] = a[1, 0] * dxw[0, q] + a[1, 1] * dxw[1, q] + a[1, 2] * dxw[2, q]
            dxc[2, q] = a[2, 0] * dxw[0, q] + a[2, 1] * dxw[1, q] + a[2, 2] * dxw[2, q]
        iz = 1.0 / zc
        xn = xc * iz
        yn = yc * iz
        # d(xn, yn) / d X_cam
        if has_dist:
            r2 = xn * xn + yn * yn
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            drad = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)
            xd = xn * radial + 2 * p1 * xn * yn + p2 * (r2 + 2 * xn * xn)
            yd = yn * radial + p1 * (r2 + 2 * yn * yn) + 2 * p2 * xn * yn
            dxx = radial + 2 * xn * xn * drad + 2 * p1 * yn + 6 * p2 * xn
            dxy = 2 * xn * yn * drad + 2 * p1 * xn + 2 * p2 * yn
            dyx = dxy
            dyy = radial + 2 * yn * yn * drad + 6 * p1 * yn + 2 * p2 * xn
        else:
            xd, yd = xn, yn
            dxx, dxy, dyx, dyy = 1.0, 0.0, 0.0, 1.0
        uv[i, 0] = fx * xd + skew * yd + cx
        uv[i, 1] = fy * yd + cy
        # pixel = Kd . distorted(normalised(X_cam))
        du_dxd, du_dyd, dv_dyd = fx, skew, fy
        du_dxn = du_dxd * dxx + du_dyd * dyx
        du_dyn = du_dxd * dxy + du_dyd * dyy
        dv_dxn = dv_dyd * dyx
        dv_dyn = dv_dyd * dyy
        for q in range(7):
            dxn = (dxc[0, q] - xn * dxc[2, q]) * iz
            dyn = (dxc[1, q] - yn * dxc[2, q]) * iz
            jac[i, 0, q] = du_dxn * dxn + du_dyn * dyn
            jac[i, 1, q] = dv_dxn * dxn + dv_dyn * dyn
    return uv, jac


# ---------------------------------------------------------------------------------------------
# Residual terms on projected points
# ---------------------------------------------------------------------------------------------
def edge_distance_residuals(uv, jac_uv, evidence: FrameEvidence, truncation_px: float, *,
                            normaliser: float | None = None):
    """Truncated edge-distance residuals ``min(d, tau) / (tau * normaliser)`` and their Jacobian.

    ``uv`` (N, 2) projected points, ``jac_uv`` (N, 2, P) their derivatives (or None for no
    Jacobian). ``normaliser`` defaults to ``sqrt(N)`` (the cost is the mean). Points outside
    the image or NaN cost ``tau``. Returns ``(r (N,), J (N, P) or None)``.
    """
    uv = np.asarray(uv, float)
    tau = float(truncation_px)
    n = len(uv)
    norm = (math.sqrt(n) if normaliser is None else float(normaliser)) * tau
    if n == 0:
        return np.empty(0), (None if jac_uv is None else np.empty((0, jac_uv.shape[2])))
    dmap = evidence.distance_map(tau)
    if jac_uv is None:
        d = F.sample_map(dmap, uv, outside=tau)
        d = np.where(np.isfinite(d), d, tau)
        return d / norm, None
    d, g = F.sample_map(dmap, uv, outside=tau, return_gradient=True)
    bad = ~np.isfinite(d)
    if bad.any():
        d = np.where(bad, tau, d)
        g = np.where(bad[:, None], 0.0, g)
    jac = np.einsum("nk,nkp->np", g, np.nan_to_num(jac_uv))
    return d / norm, jac / norm


def edge_line_residuals(uv, jac_uv, evidence: FrameEvidence, truncation_px: float, *,
                        normaliser: float | None = None, outward=None, polarity: int = 0,
                        min_cos: float = 0.5):
    """Edge distance to the sub-pixel edge *line*: ``(uv - e) . n / (tau * normaliser)``.

    ``e`` and ``n`` are the sub-pixel position and normal of the edge pixel nearest to the
    pixel under ``uv`` (from the nearest-edge map); points whose nearest edge pixel is
    ``truncation_px`` or more away (or outside the image, or NaN) cost the constant ``tau``.
    Point-to-line residuals are smooth through the edge and free of the distance map's
    pixel quantisation. Needs :attr:`FrameEvidence.has_subpixel`.

    Polarity (oriented matching): with ``outward`` (N, 2) (the silhouette's outward image
    direction per point, 0 for internal contours) and ``polarity`` +1 (the model is darker
    than its surroundings, so the image gradient points outward: metal and bone in
    fluoroscopy) or -1 (brighter), an outline point whose nearest edge's gradient makes
    ``polarity * n . outward < min_cos`` is not matched (costs ``tau``): the edge on the
    wrong side of a thin dark plate cannot hold the outline. ``polarity=0`` ignores it.

    Returns ``(r, J or None)`` like :func:`edge_distance_residuals`.
    """
    if not evidence.has_subpixel:
        raise ValueError("the line edge model needs evidence built with the image gradient (frame_evidence)")
    uv = np.ascontiguousarray(uv, dtype=np.float64).reshape(-1, 2)
    tau = float(truncation_px)
    n = len(uv)
    norm = (math.sqrt(n) if normaliser is None else float(normaliser)) * tau
    if n == 0:
        return np.empty(0), (None if jac_uv is None else np.empty((0, jac_uv.shape[2])))
    if outward is None or polarity == 0:
        out = np.zeros((n, 2))
        pol = 0.0
    else:
        out = np.ascontiguousarray(outward, dtype=np.float64).reshape(n, 2)
        pol = float(np.sign(polarity))
    r, g = _line_kernel(uv, evidence.distance_px, evidence.nearest, evidence.edge_index,
                        evidence.edge_subpixel_px, evidence.edge_normals, tau, out, pol, float(min_cos))
    if jac_uv is None:
        return r / norm, None
    jac = np.einsum("nk,nkp->np", g, np.nan_to_num(jac_uv))
    return r / norm, jac / norm


@numba.njit(cache=True, nogil=True)
def _line_kernel(uv, dist, nearest, index, sub, normals, tau, outward, pol, min_cos):  # pragma: no cover
    h, w = dist.shape
    n = uv.shape[0]
    r = np.empty(n)
    g = np.zeros((n, 2))
    for i in range(n):
        x = uv[i, 0]
        y = uv[i, 1]
        r[i] = tau
        if not (x == x and y == y):
            continue
        c = int(math.floor(x + 0.5))
        rr = int(math.floor(y + 0.5))
        if c < 0 or rr < 0 or c >= w or rr >= h or dist[rr, c] >= tau:
            continue
        k = index[nearest[rr, c, 0], nearest[rr, c, 1]]
        if k < 0:
            continue
        if pol != 0.0 and (outward[i, 0] != 0.0 or outward[i, 1] != 0.0):
            if pol * (normals[k, 0] * outward[i, 0] + normals[k, 1] * outward[i, 1]) < min_cos:
                continue
        s = (x - sub[k, 0]) * normals[k, 0] + (y - sub[k, 1]) * normals[k, 1]
        if abs(s) >= tau:
            continue
        r[i] = s
        g[i, 0] = normals[k, 0]
        g[i, 1] = normals[k, 1]
    return r, g


def edge_polarity(uv, outward, evidence: FrameEvidence, *, max_distance_px: float = 3.0) -> int:
    """+1 when the image is darker inside the outline (the gradient at the nearest edges points
    along ``outward``), -1 when brighter, 0 when undecided (fewer than 60 % agree or too few
    edges near the outline)."""
    if not evidence.has_subpixel or len(uv) == 0:
        return 0
    uv = np.asarray(uv, float)
    outward = np.asarray(outward, float)
    ij = np.rint(uv).astype(np.int64)
    h, w = evidence.shape
    ok = (np.all(np.isfinite(uv), axis=1) & (ij[:, 0] >= 0) & (ij[:, 1] >= 0) & (ij[:, 0] < w) & (ij[:, 1] < h)
          & (np.abs(outward).sum(axis=1) > 0))
    ij, outward = ij[ok], outward[ok]
    near = evidence.distance_px[ij[:, 1], ij[:, 0]] <= max_distance_px
    if near.sum() < 20:
        return 0
    rc = evidence.nearest[ij[near, 1], ij[near, 0]]
    k = evidence.edge_index[rc[:, 0], rc[:, 1]]
    dots = np.einsum("ij,ij->i", evidence.edge_normals[k], outward[near])
    frac = float(np.mean(dots > 0))
    return 1 if frac >= 0.6 else (-1 if frac <= 0.4 else 0)


@dataclass(frozen=True)
class Matches:
    """One-to-one pairs: outline point ``index[k]`` <-> image edge point ``edge_px[k]``."""

    index: np.ndarray
    edge_px: np.ndarray
    n_rejected: int = 0


def match_edges(uv, evidence: FrameEvidence, max_distance_px: float, *, reject_sigma: float | None = 3.0) -> Matches:
    """Zhang's one-to-one correspondence between image edge points and projected outline points.

    Each edge point within ``max_distance_px`` of the outline picks its nearest outline point;
    each outline point keeps only its closest edge point; pairs further than
    ``reject_sigma`` x the RMS pair distance are dropped (``None``: no rejection).
    """
    uv = np.asarray(uv, float)
    good = np.all(np.isfinite(uv), axis=1)
    empty = Matches(np.empty(0, np.int64), np.empty((0, 2)))
    if not good.any() or evidence.n_edge_pixels == 0:
        return empty
    idx_good = np.flatnonzero(good)
    pts = uv[good]
    lo = pts.min(axis=0) - max_distance_px
    hi = pts.max(axis=0) + max_distance_px
    e = evidence.edge_points_px
    sel = np.all((e >= lo) & (e <= hi), axis=1)
    if not sel.any():
        return empty
    e = e[sel]
    dist, j = cKDTree(pts).query(e, k=1, distance_upper_bound=max_distance_px)
    ok = np.isfinite(dist)
    if not ok.any():
        return empty
    dist, j, e = dist[ok], j[ok], e[ok]
    # keep, for every outline point, the closest edge point (one-to-one)
    order = np.lexsort((dist, j))
    j, dist, e = j[order], dist[order], e[order]
    first = np.ones(len(j), bool)
    first[1:] = j[1:] != j[:-1]
    j, dist, e = j[first], dist[first], e[first]
    n_rejected = 0
    if reject_sigma is not None and len(dist) > 3:
        sigma = math.sqrt(float(np.mean(dist ** 2)))
        keep = dist <= reject_sigma * sigma
        n_rejected = int((~keep).sum())
        j, e = j[keep], e[keep]
    return Matches(idx_good[j], e, n_rejected)


def matched_residuals(uv, jac_uv, matches: Matches, truncation_px: float, *, normaliser: float | None = None):
    """Residuals of one-to-one pairs (Zhang): ``(uv - edge) / (tau * normaliser)`` per pair.

    Returns ``(r (2N,), J (2N, P) or None)`` for N outline points: rows ``2i, 2i+1`` are
    point i's x and y residuals; a point without a pair gets the constant ``1 / (sqrt(2)
    normaliser)`` in both rows (cost 1 / normaliser^2, zero gradient).
    """
    uv = np.asarray(uv, float)
    n = len(uv)
    tau = float(truncation_px)
    norm = (math.sqrt(n) if normaliser is None else float(normaliser))
    r = np.full((n, 2), 1.0 / math.sqrt(2.0))
    if len(matches.index):
        r[matches.index] = (uv[matches.index] - matches.edge_px) / tau
    r = np.where(np.isfinite(r), r, 1.0 / math.sqrt(2.0)) / norm
    if jac_uv is None:
        return r.reshape(-1), None
    jac = np.zeros_like(jac_uv)
    if len(matches.index):
        jac[matches.index] = jac_uv[matches.index]
    jac = np.nan_to_num(jac) / (tau * norm)
    return r.reshape(-1), jac.reshape(2 * n, -1)


# ---------------------------------------------------------------------------------------------
# Collision penalty between two bones
# ---------------------------------------------------------------------------------------------
def _vertex_normals(mesh: SurfaceMesh) -> np.ndarray:
    a, b, c = (mesh.vertices[mesh.faces[:, i]] for i in range(3))
    fn = np.cross(b - a, c - a)  # area weighted
    vn = np.zeros_like(mesh.vertices)
    for i in range(3):
        np.add.at(vn, mesh.faces[:, i], fn)
    length = np.linalg.norm(vn, axis=1, keepdims=True)
    return vn / np.where(length > 0, length, 1.0)


class CollisionPenalty:
    """Interpenetration of two meshes by a nearest-vertex signed-distance approximation.

    ``max_points`` vertices of each mesh (an even stride) are tested against the other.
    """

    def __init__(self, mesh_a: SurfaceMesh, mesh_b: SurfaceMesh, *, max_points: int = 1500,
                 tolerance_mm: float = 0.0):
        self.meshes = (mesh_a, mesh_b)
        self.tolerance_mm = float(tolerance_mm)
        self._normals = (_vertex_normals(mesh_a), _vertex_normals(mesh_b))
        self._trees = (cKDTree(mesh_a.vertices), cKDTree(mesh_b.vertices))
        self._boxes = (mesh_a.bounding_box_mm, mesh_b.bounding_box_mm)
        self._queries = tuple(m.vertices[:: max(1, int(math.ceil(m.n_vertices / max_points)))] for m in self.meshes)
        self.n_points = sum(len(q) for q in self._queries)

    def residuals(self, states: Sequence[BoneState], centres, *, want_jacobian: bool = True):
        """``(r (n_points,), J (n_points, 12) or None)`` in mm / sqrt(n_points); columns are
        bone a's then bone b's 6 local parameters (scale is not differentiated)."""
        r = np.zeros(self.n_points)
        jac = np.zeros((self.n_points, 12)) if want_jacobian else None
        offset = 0
        norm = math.sqrt(max(self.n_points, 1))
        for src, dst in ((0, 1), (1, 0)):
            q_model = self._queries[src]
            n_q = len(q_model)
            q_world = states[src].world_points(q_model, centres[src])
            sd_state = states[dst]
            rot, t = sd_state.pose.rotation, sd_state.pose.translation_mm
            c_dst = np.asarray(centres[dst], float)
            q_dst = c_dst + ((q_world - t) @ rot - c_dst) / sd_state.scale
            lo, hi = self._boxes[dst]
            near = np.all((q_dst >= lo - 2.0) & (q_dst <= hi + 2.0), axis=1)
            if near.any():
                ids = np.flatnonzero(near)
                _, nn = self._trees[dst].query(q_dst[ids], k=1)
                p = self._trees[dst].data[nn]
                n_dst = self._normals[dst][nn]
                sd = np.einsum("ij,ij->i", n_dst, q_dst[ids] - p) * sd_state.scale
                depth = -sd - self.tolerance_mm
                hit = depth > 0
                if hit.any():
                    rows = offset + ids[hit]
                    r[rows] = depth[hit] / norm
                    if want_jacobian:
                        n_w = n_dst[hit] @ rot.T
                        qw = q_world[ids[hit]]
                        c_src_w = states[src].pose.apply(np.asarray(centres[src], float)[None])[0]
                        c_dst_w = sd_state.pose.apply(c_dst[None])[0]
                        # sd = n.(q - p): d sd/d omega_src = (q - c_src) x n, d sd/d delta_src = n,
                        # d sd/d omega_dst = n x (q - c_dst), d sd/d delta_dst = -n; r = -sd.
                        cs, cd = 6 * src, 6 * dst
                        jac[rows, cs:cs + 3] = -np.cross(qw - c_src_w, n_w) / norm
                        jac[rows, cs + 3:cs + 6] = -n_w / norm
                        jac[rows, cd:cd + 3] = -np.cross(n_w, qw - c_dst_w) / norm
                        jac[rows, cd + 3:cd + 6] = n_w / norm
            offset += n_q
        return r, jac


# ---------------------------------------------------------------------------------------------
# The frame cost: bones x views x terms
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CostWeights:
    """Weights of the terms in the sum (0 switches a term off)."""

    edge: float = 1.0
    matched: float = 0.0
    collision: float = 1.0
    image: float = 0.0

    def __post_init__(self):
        for name in ("edge", "matched", "collision", "image"):
            v = float(getattr(self, name))
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"cost weight {name!r} must be a non-negative number, got {v}")
        if self.edge == 0 and self.matched == 0:
            raise ValueError("at least one image term (edge or matched) needs a positive weight")


@dataclass
class Linearisation:
    """Residuals (and Jacobian) of a :class:`FrameCost` at one set of bone states.

    ``points`` holds the frozen :class:`ContourSample` by (bone, view) and ``matches``
    the frozen one-to-one pairs, so that :meth:`FrameCost.least_squares_problem` can give
    fixed-length residual vectors around these states.
    """

    states: list
    residuals: np.ndarray
    jacobian: np.ndarray | None
    terms: dict
    points: dict
    matches: dict
    n_points: dict

    @property
    def cost(self) -> float:
        return float(self.residuals @ self.residuals)


class FrameCost:
    """The weighted sum of cost terms for ``meshes`` (one or two bones) in ``views`` (one or two
    cameras' :class:`FrameEvidence`) at one truncation.

    Parameters
    ----------
    meshes : the bone or implant meshes, in parameter order.
    views : one :class:`FrameEvidence` per camera (same frame time).
    truncation_px : truncation (edge distance) and match radius (matched term), in pixels.
    weights : :class:`CostWeights`.
    spacing_px : contour sample spacing in the image.
    fit_scale : add a scale parameter per bone (7 parameters per bone instead of 6).
    collision : a :class:`CollisionPenalty` for two bones, or None.
    reject_sigma : outlier rejection of the matched term (Zhang: 3).
    contour : "outer" (the silhouette outline only) or "all" (with internal contours);
        see :func:`contour_sample`.
    edge_offset_px : (one number, or one per mesh: a bone and an implant differ) where image
        edges lie relative to the true outline, in px, positive
        inward (the edge-bias correction: a blurred projection of a rounded object has its
        steepest gradient inside the outline, so fitting edges shrinks the silhouette and
        pushes the model away from the source). Outline points are compared with the
        image at ``uv - edge_offset_px * outward``. Measured on the Kneel_1 implants: 0.3-0.4 px
        (femoral component) and 0.8-0.9 px (tibial tray).
    edge_model : "line" (point to the sub-pixel edge line, :func:`edge_line_residuals`),
        "distance" (bilinear distance map, :func:`edge_distance_residuals`) or "auto" (line
        when every view has sub-pixel edges).
    polarity : +1 (models darker than their surroundings, as metal and bone are in
        fluoroscopy), -1 (brighter) or 0 (either), or one value per view: oriented matching of
        the line edge model (see :func:`edge_line_residuals`).
    occlusion : two bones: outline points of one bone that fall inside the other bone's
        silhouette are left out of the edge term (metal over metal shows no edge there; the
        group is averaged over its visible points).
    outside_view : "ignore" (default): points outside the image or in its ignore mask are
        left out of the edge term the same way (bones reach beyond the field of view);
        "penalise": they cost the maximum. Either way, when fewer than ``MIN_VISIBLE_POINTS``
        (40) of a group's points remain, all of them count.
    centres : per mesh, the model point (mm) rotations and scale are applied about (default
        :func:`model_centre`, the vertex centroid; registration passes :func:`visible_centre`).
    """

    def __init__(self, meshes: Sequence[SurfaceMesh], views: Sequence[FrameEvidence], truncation_px: float, *,
                 weights: CostWeights = CostWeights(), spacing_px: float = 2.0, fit_scale: bool = False,
                 collision: CollisionPenalty | None = None, reject_sigma: float | None = 3.0,
                 contour: str = "outer", edge_offset_px: float = 0.0, edge_model: str = "auto",
                 polarity=0, occlusion: bool = True, outside_view: str = "ignore", centres=None):
        if outside_view not in ("ignore", "penalise"):
            raise ValueError(f"outside_view must be 'ignore' or 'penalise', got {outside_view!r}")
        self.outside_view = outside_view
        self.occlusion = bool(occlusion)
        pol = list(polarity) if isinstance(polarity, (list, tuple)) else [polarity] * len(views)
        if len(pol) != len(views) or any(p not in (-1, 0, 1) for p in pol):
            raise ValueError(f"polarity must be -1, 0 or +1 (or one per view), got {polarity!r}")
        self.polarity = [int(p) for p in pol]
        if edge_model not in EDGE_MODELS:
            raise ValueError(f"edge model must be one of {EDGE_MODELS}, got {edge_model!r}")
        if edge_model == "auto":
            edge_model = "line" if all(v.has_subpixel for v in views) else "distance"
        elif edge_model == "line" and not all(v.has_subpixel for v in views):
            raise ValueError("the line edge model needs evidence built with the image gradient (frame_evidence)")
        self.edge_model = edge_model
        n_meshes = len(meshes)
        offsets = np.broadcast_to(np.asarray(edge_offset_px, float), (n_meshes,)) \
            if np.ndim(edge_offset_px) == 0 or len(edge_offset_px) == n_meshes else None
        if offsets is None:
            raise ValueError(f"give one edge offset, or one per mesh ({n_meshes}), got {edge_offset_px!r}")
        if not np.all(np.isfinite(offsets)):
            raise ValueError(f"edge offset must be a finite number of pixels, got {edge_offset_px}")
        self.edge_offsets_px = [float(o) for o in offsets]
        if contour not in CONTOURS:
            raise ValueError(f"contour must be one of {CONTOURS}, got {contour!r}")
        self.contour = contour
        self.meshes = list(meshes)
        self.views = list(views)
        if not self.meshes or not self.views:
            raise ValueError("need at least one mesh and one view")
        self.truncation_px = float(truncation_px)
        self.weights = weights
        self.spacing_px = float(spacing_px)
        self.fit_scale = bool(fit_scale)
        self.collision = collision if (collision is not None and weights.collision > 0 and len(self.meshes) == 2) else None
        self.reject_sigma = reject_sigma
        if centres is None:
            self.centres = [model_centre(m) for m in self.meshes]
        else:
            self.centres = [np.asarray(c, float).reshape(3) for c in centres]
            if len(self.centres) != len(self.meshes):
                raise ValueError(f"give one centre per mesh: {len(self.centres)} for {len(self.meshes)} meshes")
        self.n_per_bone = 7 if self.fit_scale else 6
        self._mask_caches: dict = {}  # shared by with_truncation copies: same meshes and views
        self.image_edges = None  # per view (points (M, 2), normals (M, 2)): see fix_image_edges
        self.edge_offset_fields: dict = {}  # (bone, view) -> (KD-tree of model points, px): fix_edge_offsets
        self.n_params = self.n_per_bone * len(self.meshes)
        self.n_groups = len(self.meshes) * len(self.views)

    def with_truncation(self, truncation_px: float) -> "FrameCost":
        new = object.__new__(FrameCost)
        new.__dict__.update(self.__dict__)
        new.truncation_px = float(truncation_px)
        return new

    def fix_image_edges(self, states: Sequence[BoneState], band_px: float = 10.0) -> list:
        """Fix the image edge points of the ``image`` term: per view, the edge pixels (sub-pixel
        positions and normals) within ``band_px`` of the projected outlines of every bone at
        ``states`` -- Fregly's mask "around the edges of the bone model in its initial pose".
        Sets (and returns) :attr:`image_edges`; copies made afterwards share it."""
        sets = []
        for v, ev in enumerate(self.views):
            outline = []
            for b, (mesh, state) in enumerate(zip(self.meshes, states)):
                smp = contour_sample(mesh, state, ev.camera, self.spacing_px, contour=self.contour,
                                     mask_cache=self._mask_caches.setdefault((b, v), {}))
                if len(smp):
                    uv, _ = project_with_jacobian(smp.points_model, state, self.centres[b], ev.camera)
                    outline.append(uv[np.all(np.isfinite(uv), axis=1)])
            pts = np.concatenate(outline) if outline else np.empty((0, 2))
            e = ev.edge_subpixel_px if ev.edge_subpixel_px is not None else ev.edge_points_px
            nrm = ev.edge_normals if ev.edge_normals is not None else np.zeros_like(e)
            if len(pts) == 0 or len(e) == 0:
                sets.append((np.empty((0, 2)), np.empty((0, 2))))
                continue
            lo, hi = pts.min(axis=0) - band_px, pts.max(axis=0) + band_px
            cand = np.flatnonzero(np.all((e >= lo) & (e <= hi), axis=1))
            d, _ = cKDTree(pts).query(e[cand], k=1, distance_upper_bound=band_px)
            keep = cand[np.isfinite(d)]
            sets.append((np.ascontiguousarray(e[keep], float), np.ascontiguousarray(nrm[keep], float)))
        self.image_edges = sets
        return sets

    def fix_edge_offsets(self, states: Sequence[BoneState], **model) -> dict:
        """Fix a per-point edge offset for every bone and view: the constant ``edge_offsets_px``
        plus :func:`recon.edge_offsets.edge_offset_variation` predicted at ``states`` (keyword
        ``model`` settings are passed on), looked up by the nearest model point. Sets (and
        returns) :attr:`edge_offset_fields`; copies made afterwards share it. Bones with a
        fitted scale other than 1 keep the constant."""
        states = list(states)
        fields = {}
        poses = [s.pose for s in states]
        for v, ev in enumerate(self.views):
            for b, (mesh, state) in enumerate(zip(self.meshes, states)):
                if state.scale != 1.0:
                    continue
                sample = contour_sample(mesh, state, ev.camera, min(self.spacing_px, 1.0), contour=self.contour,
                                        classify=True, mask_cache=self._mask_caches.setdefault((b, v), {}))
                if len(sample.points_model) == 0:
                    continue
                uv, _ = project_with_jacobian(sample.points_model, state, self.centres[b], ev.camera)
                variation = edge_offset_variation(self.meshes, poses, ev.camera, uv, sample.outward_px,
                                                  outline_of=b, **model)
                fields[b, v] = (cKDTree(sample.points_model), variation)
        self.edge_offset_fields = fields
        return fields

    def _image_residuals(self, v: int, projected: list, jacobian: bool):
        """The ``image`` term of view ``v``: each fixed image edge point's distance, along its own
        normal, to the nearest projected outline point of any bone (``projected``: per bone
        ``(uv, juv or None, outward)``), truncated at tau; with polarity, an outline point whose
        outward direction disagrees with the edge's gradient does not explain it. Returns
        ``[(bone, r, J or None)]`` (rows grouped by the bone that explains them)."""
        tau = self.truncation_px
        e, nrm = self.image_edges[v]
        m = len(e)
        if m == 0:
            return []
        norm = tau * math.sqrt(m * len(self.views))
        owners, uvs, juvs, outs = [], [], [], []
        for b, (uv, juv, outward) in enumerate(projected):
            ok = np.all(np.isfinite(uv), axis=1)
            owners.append(np.full(int(ok.sum()), b))
            uvs.append(uv[ok])
            outs.append(outward[ok])
            if jacobian:
                juvs.append(juv[ok])
        r = np.full(m, 1.0 / math.sqrt(m * len(self.views)))
        owner = np.zeros(m, np.int64)
        jrows = np.zeros((m, self.n_per_bone)) if jacobian else None
        if uvs and sum(len(u) for u in uvs):
            uv = np.concatenate(uvs)
            own = np.concatenate(owners)
            out = np.concatenate(outs)
            dist, j = cKDTree(uv).query(e, k=1, distance_upper_bound=tau)
            hit = np.flatnonzero(np.isfinite(dist))
            jj = j[hit]
            sgn = np.einsum("ij,ij->i", uv[jj] - e[hit], nrm[hit])
            good = np.abs(sgn) < tau
            pol = self.polarity[v]
            if pol != 0:
                facing = pol * np.einsum("ij,ij->i", out[jj], nrm[hit])
                good &= (facing >= 0.5) | np.all(out[jj] == 0.0, axis=1)
            hit, jj, sgn = hit[good], jj[good], sgn[good]
            r[hit] = sgn / norm
            owner[hit] = own[jj]
            if jacobian:
                juv_all = np.concatenate(juvs)
                jrows[hit] = np.einsum("ik,ikp->ip", nrm[hit], np.nan_to_num(juv_all[jj])) / norm
        return [(b, r[owner == b], None if jrows is None else jrows[owner == b])
                for b in range(len(projected)) if np.any(owner == b)]

    # -- parameters -------------------------------------------------------------------------
    def step(self, states: Sequence[BoneState], delta) -> list[BoneState]:
        """Compose a parameter step (length ``n_params``) into the bone states."""
        delta = np.asarray(delta, float)
        k = self.n_per_bone
        return [apply_step(s, delta[i * k:(i + 1) * k], c) for i, (s, c) in enumerate(zip(states, self.centres))]

    # -- evaluation -------------------------------------------------------------------------
    def linearise(self, states: Sequence[BoneState], *, jacobian: bool = True) -> Linearisation:
        """Fresh contours and matches at ``states``; residuals and (optionally) the Jacobian."""
        states = list(states)
        points = {}
        for b, (mesh, state) in enumerate(zip(self.meshes, states)):
            for v, ev in enumerate(self.views):
                points[b, v] = contour_sample(mesh, state, ev.camera, self.spacing_px, contour=self.contour,
                                              classify=(self.edge_offsets_px[b] != 0.0 or self.polarity[v] != 0
                                                        or (b, v) in self.edge_offset_fields
                                                        or (self.occlusion and len(self.meshes) == 2)),
                                              mask_cache=self._mask_caches.setdefault((b, v), {}))
        return self._evaluate(states, points, None, jacobian)

    def _edge_residuals(self, uv, juv, ev, tau, norm, outward, v):
        if self.edge_model == "line":
            return edge_line_residuals(uv, juv, ev, tau, normaliser=norm, outward=outward, polarity=self.polarity[v])
        return edge_distance_residuals(uv, juv, ev, tau, normaliser=norm)

    def _hidden(self, b: int, v: int, uv, ev: FrameEvidence) -> np.ndarray | None:
        """Points of bone ``b`` in view ``v`` that cannot be matched to an edge and are left out of
        the edge term: outside the image or in its ignore mask (``outside_view="ignore"``), and,
        for two bones, inside the other bone's silhouette (``occlusion``). ``None`` when nothing
        is left out -- or when fewer than ``MIN_VISIBLE_POINTS`` points would remain: then every
        point counts (hidden ones at the maximum cost), so that a model cannot lower its cost by
        leaving the view."""
        uv = np.nan_to_num(np.asarray(uv, float), nan=-1e9)
        hidden = np.zeros(len(uv), bool)
        if self.outside_view == "ignore":
            ij = np.rint(uv).astype(np.int64)
            inside = (ij[:, 0] >= 0) & (ij[:, 1] >= 0) & (ij[:, 0] < ev.camera.width) & (ij[:, 1] < ev.camera.height)
            hidden = ~inside
            if ev.ignore_mask is not None and inside.any():
                hidden[inside] = ev.ignore_mask[ij[inside, 1], ij[inside, 0]]
        if self.occlusion and len(self.meshes) == 2:
            hit = self._mask_caches.get((1 - b, v), {}).get("mask")
            if hit is not None:
                mask, x0, y0 = hit[1]
                ij = np.rint(uv - [x0, y0]).astype(np.int64)
                h, w = mask.shape
                ok = (ij[:, 0] >= 0) & (ij[:, 1] >= 0) & (ij[:, 0] < w) & (ij[:, 1] < h)
                hidden[ok] |= mask[ij[ok, 1], ij[ok, 0]]
        if not hidden.any() or int((~hidden).sum()) < MIN_VISIBLE_POINTS:
            return None
        return hidden

    def _evaluate(self, states, points, frozen_matches, jacobian: bool) -> Linearisation:
        w = self.weights
        tau = self.truncation_px
        blocks_r, blocks_j = [], []
        terms = {}
        matches_out = {}
        n_points = {}
        k = self.n_per_bone
        edge_cost = match_cost = 0.0
        projected = {}
        for (b, v), sample in points.items():
            pts = sample.points_model
            ev = self.views[v]
            state = states[b]
            n_points[b, v] = len(pts)
            n = max(len(pts), 1)
            uv, juv = project_with_jacobian(pts, state, self.centres[b], ev.camera)
            field = self.edge_offset_fields.get((b, v))
            if field is not None and len(pts):  # per point: the nearest fixed point's offset
                per_point = self.edge_offsets_px[b] + field[1][field[0].query(pts, k=1)[1]]
                uv = uv - per_point[:, None] * sample.outward_px
            elif self.edge_offsets_px[b] != 0.0 and len(pts):
                uv = uv - self.edge_offsets_px[b] * sample.outward_px
            juv = juv[:, :, :k] if jacobian else None
            projected[b, v] = (uv, juv, sample.outward_px)
            group_norm = math.sqrt(n * self.n_groups)
            if w.edge > 0:
                hidden = self._hidden(b, v, uv, ev) if len(pts) else None
                if hidden is not None:
                    seen = ~hidden
                    r = np.zeros(len(pts))
                    j = np.zeros((len(pts), k)) if jacobian else None
                    rv, jv = self._edge_residuals(uv[seen], None if juv is None else juv[seen], ev, tau,
                                                  math.sqrt(int(seen.sum()) * self.n_groups), sample.outward_px[seen], v)
                    r[seen] = rv
                    if jacobian:
                        j[seen] = jv
                else:
                    r, j = self._edge_residuals(uv, juv, ev, tau, group_norm, sample.outward_px, v)
                if len(pts) == 0:  # no contour in this view: the maximum cost
                    r, j = np.array([1.0 / math.sqrt(self.n_groups)]), (np.zeros((1, k)) if jacobian else None)
                sw = math.sqrt(w.edge)
                blocks_r.append(sw * r)
                edge_cost += float(r @ r) * w.edge
                if jacobian:
                    blocks_j.append((b, sw * j))
            if w.matched > 0:
                m = frozen_matches[b, v] if frozen_matches is not None else match_edges(
                    uv, ev, tau, reject_sigma=self.reject_sigma)
                matches_out[b, v] = m
                r, j = matched_residuals(uv, juv, m, tau, normaliser=group_norm)
                if len(pts) == 0:
                    r, j = np.array([1.0 / math.sqrt(self.n_groups)]), (np.zeros((1, k)) if jacobian else None)
                sw = math.sqrt(w.matched)
                blocks_r.append(sw * r)
                match_cost += float(r @ r) * w.matched
                if jacobian:
                    blocks_j.append((b, sw * j))
        if w.edge > 0:
            terms["edge"] = edge_cost
        if w.matched > 0:
            terms["matched"] = match_cost
        if w.image > 0 and self.image_edges is not None:
            sw = math.sqrt(w.image)
            image_cost = 0.0
            for v in range(len(self.views)):
                per_bone = [projected.get((b, v), (np.empty((0, 2)), np.empty((0, 2, k)), np.empty((0, 2))))
                            for b in range(len(self.meshes))]
                for b, r, j in self._image_residuals(v, per_bone, jacobian):
                    blocks_r.append(sw * r)
                    image_cost += float(r @ r) * w.image
                    if jacobian:
                        blocks_j.append((b, sw * j))
            terms["image"] = image_cost
        col_block = None
        if self.collision is not None:
            r, j = self.collision.residuals(states, self.centres, want_jacobian=jacobian)
            sw = math.sqrt(w.collision)
            blocks_r.append(sw * r)
            terms["collision"] = float(r @ r) * w.collision
            col_block = None if j is None else sw * j
        residuals = np.concatenate(blocks_r) if blocks_r else np.zeros(0)
        jac = None
        if jacobian:
            jac = np.zeros((len(residuals), self.n_params))
            row = 0
            for b, j in blocks_j:
                jac[row:row + len(j), b * k:(b + 1) * k] = j
                row += len(j)
            if col_block is not None:
                for bone in range(2):
                    jac[row:row + len(col_block), bone * k:bone * k + 6] = col_block[:, 6 * bone:6 * bone + 6]
                row += len(col_block)
        return Linearisation(states, residuals, jac, terms, points, matches_out, n_points)

    # -- scipy.optimize.least_squares -------------------------------------------------------
    def least_squares_problem(self, states: Sequence[BoneState]):
        """``(fun, jac, x0, states_of)`` for :func:`scipy.optimize.least_squares`.

        The contour samples and the one-to-one pairs are frozen at ``states`` (so the residual
        vector has a fixed length); ``x`` is the stacked local parameters around ``states``
        and ``states_of(x)`` turns a solution back into bone states. Call again at the
        solution to refresh the contour (an outer loop, as in Zhang's iteration).
        """
        base = self.linearise(states, jacobian=False)
        frozen_points, frozen_matches = base.points, (base.matches if self.weights.matched > 0 else None)
        k = self.n_per_bone
        states = list(states)

        def states_of(x):
            return self.step(states, x)

        def fun(x):
            return self._evaluate(states_of(x), frozen_points, frozen_matches, False).residuals

        def jac(x):
            lin = self._evaluate(states_of(x), frozen_points, frozen_matches, True)
            j = lin.jacobian.copy()
            x = np.asarray(x, float)
            for b in range(len(self.meshes)):
                jl = _left_jacobian_so3(x[b * k:b * k + 3])
                j[:, b * k:b * k + 3] = j[:, b * k:b * k + 3] @ jl
            return j

        return fun, jac, np.zeros(self.n_params), states_of


def visible_fraction(mesh: SurfaceMesh, state: BoneState, camera: Camera, spacing_px: float = 4.0) -> float:
    """Fraction of the contour samples that project inside the image (0 when none exist)."""
    pts = contour_points_model(mesh, state, camera, spacing_px)
    if len(pts) == 0:
        return 0.0
    uv, _ = project_with_jacobian(pts, state, model_centre(mesh), camera)
    inside = (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] <= camera.width - 1) & (uv[:, 1] <= camera.height - 1)
    return float(inside.mean())
