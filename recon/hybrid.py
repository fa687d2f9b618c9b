"""The KPCA paper's hybrid energy (its eqs. 14-18 and Algorithm 2) for one or two bones in one or two views.

Paper: "Kernel PCA based statistical shape model for single-plane knee reconstruction", sec. 2.3
(``../shared/papers/kpca-ssm-single-plane-knee-reconstruction.md``). Its energy is

    E = -[c1 u(x) E_e + c2 u(x) E_r - c3 E_h - c4 E_c]                     (eq. 14)

to be minimised. :class:`HybridEnergy` returns the same function plus the constant ``c1 + c2``,

    total = c1 (1 - E_e) + c2 (1 - E_r) + c3 E_h + c4 E_c,

so that it is about 0 for a perfect fit, like the other costs (:mod:`recon.costs`), with the
weighted terms ``{"edge", "region", "homogeneity", "collision"}`` and the raw scores (``E_e``,
``E_r``, ``E_h``, ``E_c`` and the collision counts; per bone and view as ``"E_e/<mesh>/<camera>"`` ...) in the
:class:`recon.energy.EnergyValue`.

Inputs per view (:class:`HybridView`): the frame ``I_1`` as a fraction of full scale (0..1), and
its edge image ``C_1`` -- "a bilateral filter followed by a Canny edge detector" (paper;
:func:`recon.features.bilateral_canny`) -- with its distance map (a
:class:`recon.costs.FrameEvidence`). The projected model image ``I_2`` is the model's filled
silhouette (1 inside, 0 outside) rendered over the box its projection covers; ``C_2``, its edge
image, is the projected outline of the model (:func:`recon.costs.contour_sample`, the occluding
contour's outline sampled every ``spacing_px``), which is what a Canny detector finds on a
silhouette, without its pixel quantisation.

Scores (per bone and view; averaged over the bones and views)
-------------------------------------------------------------
``E_e`` edge score (eq. 16): ``sum C_1(i) C_2(i) / sum C_2(i)``, the fraction of model edge points
    that lie on image edges. Read literally (``sum over i in Omega_1, j in Omega_2``) the
    numerator factorises to a constant; the pixel-wise product is meant. Binary edge images
    coincide exactly only by chance, so ``C_1`` is taken as ``exp(-d^2 / (2 sigma_e^2))`` with
    ``d`` the distance (px, bilinear) from the model edge point to the nearest image edge pixel
    and ``sigma_e = edge_sigma_px`` (default 1.5 px; ``-> 0`` is the paper's exact coincidence).
    Model edge points outside the image count in the denominator (with ``C_1 = 0``): a model
    cannot raise its score by leaving the view.
``E_r`` region score (eq. 15): the local cross-correlation of ``I_1`` and ``I_2`` in a Gaussian
    window ``G_p`` (``region_sigma_px``, default 2 px) around each pixel ``j``, averaged over the
    ``N`` pixels where it is defined (the model image is not constant in the window: pixels
    within ~3 sigma of the projected outline). The printed eq. 15 squares the deviations inside
    the sum, which is not a correlation (and not the cited local cross-correlation); we use the
    squared local correlation coefficient ``cov_G(I1, I2)^2 / (var_G(I1) var_G(I2))`` (the cited
    form, in [0, 1], blind to contrast polarity as the printed one is).
``E_h`` homogeneity score (eq. 17): for each model outline point ``i`` the square window ``n(i)``
    (``homogeneity_radius_px``, default 4 px: 9 x 9) is split by the silhouette into its inside
    and outside pixels. ``homogeneity="paper"``: ``E_h(i)`` = mean absolute deviation of ``I_1``
    from its mean over the inside pixels + the same over the outside pixels (``n_in``, ``n_out``
    read as the pixel counts of the two parts of the window), in units of full scale. That
    form is not minimal at the true pose of a bone: a window over any flat stretch of soft
    tissue is as homogeneous as a window split exactly at the bone's edge, and the cortical rim
    makes the inside heterogeneous, so on our synthetic frames it *drops* as the model slides
    off the bone (the paper is inconsistent here too: the text says ``E_h`` is minimal at the
    match, its Fig. 7(c) shows a sharp maximum). ``homogeneity="ratio"`` (default) normalises
    each window by its unsplit deviation: ``E_h(i) = (SAD_in + SAD_out) / SAD_window`` with
    ``SAD`` the sums of absolute deviations from the part's mean -- 1 where the split explains
    nothing (flat areas, the wrong place), near 0 where the outline separates two homogeneous
    regions (an L1 within/total ratio, as in Fisher's criterion). Either way the paper's sum
    over the contour is replaced by the mean over the outline points, so that a smaller or
    partly hidden outline cannot lower the score.
``E_c`` collision score (eq. 18, Algorithm 2): :class:`CondyleCollision` -- ``C H`` with the
    Heaviside ``H`` = 1 when a femoral-condyle vertex lies at or below the tibial-plateau vertex
    under it, measured as heights above the tibia's bottom plane (see the class).

Neighbour mask ``u(x)`` (two bones): for bone ``b`` the pixels inside the other bone's projected
silhouette are left out of ``E_e`` (model edge points there are dropped from numerator and
denominator) and of ``E_r`` (they are removed from the windows by normalised convolution and
from the average). As in eq. 14, ``E_h`` is not masked.

Weights (:class:`HybridWeights`): the paper gives none, only that the edge score weighs more than
the intensity scores, the homogeneity weight makes its term comparable with them, and the
collision weight is a large constant. Defaults: ``c1 = 1``, ``c2 = 0.5``, ``c3 = 0.5``, ``c4 = 10``
with ``C = 1`` (a collision outweighs every image term together). On the synthetic frames
``E_e`` runs from ~0.7 at the true pose to ~0.1 a few pixels off, ``E_r`` from ~0.4 to ~0.1 and
``E_h`` (ratio form) from ~0.45 to ~0.9.

Speed: only the box covered by the projections is rendered and filtered. ``fluorokin bench
energy`` measures ms per evaluation and accuracy against the DRR and edge costs;
on this (shared, loaded) 2-core machine one evaluation with the population femur in a 640x480
frame took 3.3 ms at best (median ~8-16 ms under a load average of 7-11), femur and tibia
together about twice that.

Registration: :func:`recon.energy.register_energy` (pattern search, as in the paper), e.g. with
``[energy.with_scale(2.0), energy]`` coarse to fine. Measured on attenuated synthetic frames of
the mean knee (``tests/test_hybrid.py``, ``sessions.bench_energy``): from starts +/-2 mm and
+/-3 deg off, single plane, the femur ends within ~0.4 mm in-plane and ~0.5 deg about the line of
sight, but 15-20 mm too far from the source: blurred, attenuated edges lie inside the true
outline and every term of the energy prefers a smaller projection (Fregly's edge bias, issue 3
item 6; ``edge_offset_px`` corrects ``E_e`` only). Biplane: all six DOFs within ~0.2 mm and
~0.6 deg.

Poses are :class:`recon.costs.BoneState` (rigid; ``scale`` 1). Lengths mm, image positions px.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numba
import numpy as np
from scipy.spatial import cKDTree

from . import features as F
from .camera import Camera
from .costs import MIN_VISIBLE_POINTS, BoneState, FrameEvidence, contour_sample, model_centre
from .energy import EnergyValue, Roi, _box_corners, projection_roi, render_in_roi
from .mesh import SurfaceMesh
from .pose import Pose
from .render import silhouette_mask

__all__ = ["HybridWeights", "HybridView", "hybrid_view", "HybridEnergy", "CondyleCollision", "CollisionTest",
           "unit_intensity"]


# ---------------------------------------------------------------------------------------------
# Inputs
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class HybridWeights:
    """``c1 .. c4`` of eq. 14 (0 switches a term off)."""

    edge: float = 1.0
    region: float = 0.5
    homogeneity: float = 0.5
    collision: float = 10.0

    def __post_init__(self):
        for name in ("edge", "region", "homogeneity", "collision"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"hybrid weight {name!r} must be a non-negative number, got {getattr(self, name)!r}")


def unit_intensity(image) -> np.ndarray:
    """float32 image as a fraction of full scale: uint8 / 255, uint16 / 65535, floats as given."""
    img = np.asarray(image)
    if img.ndim != 2:
        raise ValueError(f"expected a 2-D grey image, got shape {img.shape}")
    if img.dtype == np.uint8:
        return img.astype(np.float32) / np.float32(255.0)
    if img.dtype == np.uint16:
        return img.astype(np.float32) / np.float32(65535.0)
    out = img.astype(np.float32)
    if not np.all(np.isfinite(out)):
        raise ValueError("the image has non-finite pixels")
    return out


@dataclass(frozen=True, eq=False)
class HybridView:
    """One camera's frame for the hybrid energy: ``image`` float32 (H, W) in units of full scale,
    ``evidence`` its edge image ``C_1`` with distance maps."""

    camera: Camera
    image: np.ndarray
    evidence: FrameEvidence

    def local_moments(self, sigma_px: float) -> tuple[np.ndarray, np.ndarray]:
        """``(G * I1, G * I1^2)`` with the Gaussian window of ``sigma_px`` (cached per sigma)."""
        cache = self.__dict__.setdefault("_moments", {})
        key = float(sigma_px)
        if key not in cache:
            g1 = cv2.GaussianBlur(self.image, (0, 0), key, borderType=cv2.BORDER_REFLECT)
            g11 = cv2.GaussianBlur(self.image * self.image, (0, 0), key, borderType=cv2.BORDER_REFLECT)
            for a in (g1, g11):
                a.setflags(write=False)
            cache[key] = (g1, g11)
        return cache[key]

    def __post_init__(self):
        img = np.ascontiguousarray(self.image, dtype=np.float32)
        img.setflags(write=False)
        object.__setattr__(self, "image", img)
        cam = self.camera
        for what, shape in (("image", self.image.shape), ("edge map", self.evidence.shape)):
            if tuple(shape) != (cam.height, cam.width):
                raise ValueError(f"camera {cam.name!r}: the {what} is {shape[1]}x{shape[0]} px but the calibration "
                                 f"is for {cam.width}x{cam.height} px images")


def hybrid_view(image, camera: Camera, *, evidence: FrameEvidence | None = None, ignore_mask=None,
                mask_collimation: bool = True, border_px: int = 8, low: float = 10.0, high: float = 30.0,
                **bilateral) -> HybridView:
    """A :class:`HybridView` of ``image`` (2-D, uint8/uint16/float 0..1).

    The edges are the paper's: :func:`recon.features.bilateral_canny` (``bilateral`` keywords go
    to it), with Canny thresholds ``low/high`` (8-bit units; 10/30 as for bone in
    :func:`recon.costs.frame_evidence`) and the same ignore mask (``ignore_mask`` OR the blank
    collimation surround OR a ``border_px`` border). Pass ``evidence`` to use other edges.
    """
    img = unit_intensity(image)
    if img.shape != (camera.height, camera.width):
        raise ValueError(f"camera {camera.name!r}: the image is {img.shape[1]}x{img.shape[0]} px but the calibration "
                         f"is for {camera.width}x{camera.height} px images")
    if evidence is None:
        ignore = np.zeros(img.shape, bool) if ignore_mask is None else np.asarray(ignore_mask, bool).copy()
        if ignore.shape != img.shape:
            raise ValueError(f"camera {camera.name!r}: the ignore mask is {ignore.shape[1]}x{ignore.shape[0]} px, "
                             f"the image {img.shape[1]}x{img.shape[0]} px")
        img255 = np.clip(img * 255.0, 0, 255).astype(np.uint8)
        if mask_collimation:
            ignore |= F.ignore_collimation(img255)
        if border_px > 0:
            ignore |= F.ignore_border(img.shape, int(border_px))
        edges = F.bilateral_canny(img255, low=low, high=high, ignore_mask=ignore, **bilateral)
        evidence = FrameEvidence.from_edges(edges, camera, ignore_mask=ignore)
    return HybridView(camera, img, evidence)


# ---------------------------------------------------------------------------------------------
# Collision: Algorithm 2
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CollisionTest:
    """Algorithm 2's outcome: ``collided`` (H), how many condyle vertices were tested (lay over
    the plateau), how many collided, and the deepest one's depth below the plateau (mm, 0 if none)."""

    collided: bool
    n_tested: int
    n_colliding: int
    max_depth_mm: float


class CondyleCollision:
    """The KPCA paper's collision score (eq. 18) by its Algorithm 2, for a femur and a tibia.

    Algorithm 2 (paper): (1) the tibial bottom plane; (2) for each femoral-condyle vertex the
    closest tibial-plateau vertex; (3) ``h1``, the plateau vertex's distance to the bottom plane;
    (4) ``h2``, the condyle vertex's; (5) collision when ``h2 <= h1`` (the printed step reads
    ``h_f <= h_2``, a typo). Only the condyle and plateau patches are tested: collisions between
    femur and tibia happen there, and the test is independent of flexion.

    Choices where the paper is silent:

    * The bottom plane is the plane normal to the tibia's long axis (``tibia_axis``, model frame,
      pointing superior; the :class:`recon.knee.Knee` tibia frame's ``y``) through its most
      distal vertex, instead of a plane through three picked vertices; only height differences
      matter, so its position does not.
    * "Closest" is measured in that plane (across the long axis): the plateau vertex *under* the
      condyle vertex, so that ``h2 <= h1`` means the condyle vertex is at or below the plateau
      surface there. Condyle vertices further than ``max_offset_mm`` (default: twice the
      plateau's vertex spacing) from every plateau vertex in the plane are not over the plateau
      and are not tested.
    * ``tolerance_mm`` (default 0) is allowed below the plateau before a vertex counts.
    * ``graded=False`` (the paper): ``E_c = constant * H``. ``graded=True``: ``E_c = constant *
      (H + max_depth_mm / 1 mm)``, which also tells a search how far in it is.

    ``femur_index``/``tibia_index``: where the two bones are in the states passed to
    :meth:`evaluate` (and in :attr:`meshes`).
    """

    def __init__(self, femur: SurfaceMesh, tibia: SurfaceMesh, condyle_vertices, plateau_vertices, *,
                 tibia_axis=(0.0, 1.0, 0.0), max_offset_mm: float | None = None, tolerance_mm: float = 0.0,
                 graded: bool = False, constant: float = 1.0, femur_index: int = 0):
        cond = np.unique(np.asarray(condyle_vertices, dtype=np.int64).ravel())
        plat = np.unique(np.asarray(plateau_vertices, dtype=np.int64).ravel())
        for what, ids, mesh in (("condyle", cond, femur), ("plateau", plat, tibia)):
            if ids.size < 3 or ids.min() < 0 or ids.max() >= mesh.n_vertices:
                raise ValueError(f"the {what} vertex list must hold at least 3 indices into {mesh.name!r} "
                                 f"(0..{mesh.n_vertices - 1})")
        axis = np.asarray(tibia_axis, float)
        if axis.shape != (3,) or not np.linalg.norm(axis) > 0:
            raise ValueError(f"the tibia axis must be a non-zero 3-vector, got {tibia_axis!r}")
        axis = axis / np.linalg.norm(axis)
        if femur_index not in (0, 1):
            raise ValueError("femur_index must be 0 or 1")
        self.femur_index = int(femur_index)
        self.tibia_index = 1 - self.femur_index
        self.meshes = [femur, tibia] if self.femur_index == 0 else [tibia, femur]
        self.femur, self.tibia = femur, tibia
        self.axis = axis
        self.base_mm = float((tibia.vertices @ axis).min())  # the bottom plane's offset
        e1 = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
        e1 /= np.linalg.norm(e1)
        self._plane = np.stack([e1, np.cross(axis, e1)])  # (2, 3) in-plane basis
        plateau = tibia.vertices[plat]
        self.condyle_model = femur.vertices[cond]
        self.plateau_heights_mm = plateau @ axis - self.base_mm
        p2 = plateau @ self._plane.T
        self._tree = cKDTree(p2)
        if max_offset_mm is None:
            d, _ = self._tree.query(p2, k=2)
            max_offset_mm = 2.0 * float(np.median(d[:, 1]))
        self.max_offset_mm = float(max_offset_mm)
        self.tolerance_mm = float(tolerance_mm)
        self.graded = bool(graded)
        self.constant = float(constant)
        self._fem_centre = model_centre(femur)
        self._tib_centre = model_centre(tibia)

    @classmethod
    def from_knee(cls, knee, *, femur: SurfaceMesh | None = None, tibia: SurfaceMesh | None = None,
                  **kwargs) -> "CondyleCollision":
        """From a :class:`recon.knee.Knee`: its femoral articular (condyle) and tibial articular
        (plateau) vertex lists and long axis. ``femur``/``tibia`` replace the knee's meshes by
        meshes whose first vertices are the same (e.g. the tibia with the fibula appended)."""
        fem = knee.femur if femur is None else femur
        tib = knee.tibia if tibia is None else tibia
        for mine, theirs in ((fem, knee.femur), (tib, knee.tibia)):
            n = theirs.n_vertices
            if mine.n_vertices < n or not np.array_equal(mine.vertices[:n], theirs.vertices):
                raise ValueError(f"{mine.name!r} does not start with the knee's {theirs.name!r} vertices")
        return cls(fem, tib, knee.femur_articular, knee.tibia_articular, tibia_axis=knee.long_axis, **kwargs)

    def test(self, femur_state: BoneState | Pose, tibia_state: BoneState | Pose) -> CollisionTest:
        """Algorithm 2 at these poses (model -> world)."""
        fs = femur_state if isinstance(femur_state, BoneState) else BoneState(femur_state)
        ts = tibia_state if isinstance(tibia_state, BoneState) else BoneState(tibia_state)
        q_world = fs.world_points(self.condyle_model, self._fem_centre)
        r, t = ts.pose.rotation, ts.pose.translation_mm
        c = self._tib_centre
        q = c + ((q_world - t) @ r - c) / ts.scale  # in the tibia's model frame
        h2 = q @ self.axis - self.base_mm
        d, nn = self._tree.query(q @ self._plane.T, k=1, distance_upper_bound=self.max_offset_mm / ts.scale)
        over = np.isfinite(d)
        depth = self.plateau_heights_mm[nn[over]] - h2[over] - self.tolerance_mm
        hit = depth >= 0.0
        n_hit = int(hit.sum())
        return CollisionTest(n_hit > 0, int(over.sum()), n_hit, float(depth[hit].max()) * ts.scale if n_hit else 0.0)

    def score(self, femur_state, tibia_state) -> tuple[float, CollisionTest]:
        """``(E_c, test)``: ``constant * H`` (or graded, see the class)."""
        t = self.test(femur_state, tibia_state)
        e = float(t.collided)
        if self.graded and t.collided:
            e += t.max_depth_mm
        return self.constant * e, t

    def evaluate(self, states: Sequence[BoneState]) -> EnergyValue:
        """As an energy (e.g. in a :class:`recon.energy.EnergySum` with the edge cost)."""
        e, t = self.score(states[self.femur_index], states[self.tibia_index])
        return EnergyValue(e, {"collision": e}, _collision_scores(e, t))


def _collision_scores(e: float, t: CollisionTest) -> dict:
    return {"E_c": e, "collided": float(t.collided), "colliding_vertices": float(t.n_colliding),
            "tested_vertices": float(t.n_tested), "max_depth_mm": t.max_depth_mm}


# ---------------------------------------------------------------------------------------------
# numba kernels
# ---------------------------------------------------------------------------------------------
@numba.njit(cache=True, nogil=True)
def _edge_kernel(uv, dist, ignore, other, ox, oy, sigma):  # pragma: no cover - numba
    """``(sum, n_seen, n_all)``: the sum of exp(-d^2 / 2 sigma^2) over the model edge points that
    can show an edge (inside the image and not in ``ignore``), how many those are, and how many
    points count at all (the points in the other bone's mask ``other`` -- ROI coordinates,
    origin (ox, oy) -- do not: u(x) = 0)."""
    h, w = dist.shape
    mh, mw = other.shape
    ih, iw = ignore.shape
    total = 0.0
    seen = 0
    count = 0
    inv = 0.5 / (sigma * sigma)
    for i in range(uv.shape[0]):
        x = uv[i, 0]
        y = uv[i, 1]
        if not (x == x and y == y):
            count += 1
            continue
        c = int(math.floor(x + 0.5))
        r = int(math.floor(y + 0.5))
        mc, mr = c - ox, r - oy
        if 0 <= mc < mw and 0 <= mr < mh and other[mr, mc]:
            continue
        count += 1
        if x < 0.0 or y < 0.0 or x > w - 1.0 or y > h - 1.0:
            continue
        if ih == h and iw == w and ignore[r, c]:
            continue
        seen += 1
        x0 = min(int(math.floor(x)), w - 2)
        y0 = min(int(math.floor(y)), h - 2)
        fx = x - x0
        fy = y - y0
        top = dist[y0, x0] + fx * (dist[y0, x0 + 1] - dist[y0, x0])
        bot = dist[y0 + 1, x0] + fx * (dist[y0 + 1, x0 + 1] - dist[y0 + 1, x0])
        d = top + fy * (bot - top)
        total += math.exp(-d * d * inv)
    return total, seen, count


@numba.njit(cache=True, nogil=True)
def _homogeneity_kernel(img, mask, uv, radius, ratio):  # pragma: no cover - numba
    """Mean over the outline points (ROI coordinates) of MAD(inside) + MAD(outside) in the window
    (``ratio``: (SAD(inside) + SAD(outside)) / SAD(window), sums of absolute deviations)."""
    h, w = img.shape
    total = 0.0
    count = 0
    for i in range(uv.shape[0]):
        x = uv[i, 0]
        y = uv[i, 1]
        if not (x == x and y == y):
            continue
        c = int(math.floor(x + 0.5))
        r = int(math.floor(y + 0.5))
        if c < 0 or r < 0 or c >= w or r >= h:
            continue
        r0, r1 = max(r - radius, 0), min(r + radius, h - 1)
        c0, c1 = max(c - radius, 0), min(c + radius, w - 1)
        s_in = 0.0
        s_out = 0.0
        n_in = 0
        n_out = 0
        for rr in range(r0, r1 + 1):
            for cc in range(c0, c1 + 1):
                if mask[rr, cc]:
                    s_in += img[rr, cc]
                    n_in += 1
                else:
                    s_out += img[rr, cc]
                    n_out += 1
        m_in = s_in / n_in if n_in else 0.0
        m_out = s_out / n_out if n_out else 0.0
        m_all = (s_in + s_out) / (n_in + n_out)
        a_in = 0.0
        a_out = 0.0
        a_all = 0.0
        for rr in range(r0, r1 + 1):
            for cc in range(c0, c1 + 1):
                v = img[rr, cc]
                a_all += abs(v - m_all)
                if mask[rr, cc]:
                    a_in += abs(v - m_in)
                else:
                    a_out += abs(v - m_out)
        if ratio:
            e = (a_in + a_out) / (a_all + 1e-4 * (n_in + n_out))
        else:
            e = 0.0
            if n_in:
                e += a_in / n_in
            if n_out:
                e += a_out / n_out
        total += e
        count += 1
    return total, count


@numba.njit(cache=True, nogil=True)
def _lcc_kernel(g1, g11, g2, g12, other, min_var2):  # pragma: no cover - numba
    """Mean of the squared local correlation over the pixels where the (binary) model image varies
    (``g2 = G * I2 = G * I2^2``), leaving out the pixels of ``other`` (u(x) = 0)."""
    h, w = g2.shape
    use_other = other.shape[0] == h and other.shape[1] == w
    total = 0.0
    count = 0
    for r in range(h):
        for c in range(w):
            m2 = g2[r, c]
            v2 = m2 - m2 * m2
            if v2 <= min_var2:
                continue
            if use_other and other[r, c]:
                continue
            m1 = g1[r, c]
            v1 = g11[r, c] - m1 * m1
            cov = g12[r, c] - m1 * m2
            count += 1
            if v1 > 1e-9:
                cc = cov * cov / (v1 * v2)
                total += min(cc, 1.0)
    return total, count


# ---------------------------------------------------------------------------------------------
# The energy
# ---------------------------------------------------------------------------------------------
class HybridEnergy:
    """Eq. 14 for ``meshes`` (one or two bones) in ``views`` (one or two :class:`HybridView`).

    Parameters
    ----------
    weights : :class:`HybridWeights` (c1..c4).
    collision : a :class:`CondyleCollision` over the same two meshes (two bones), or None.
    edge_sigma_px : tolerance of the edge coincidence (see the module notes).
    region_sigma_px : the Gaussian window of the local cross-correlation.
    homogeneity_radius_px : half-size of the homogeneity window.
    spacing_px : model edge point spacing along the outline.
    contour : "outer" (the silhouette outline: the edges of ``I_2``) or "all" (with the internal
        occluding contours, e.g. the second condyle, as model edges of ``E_e``; ``E_h`` always
        uses the outline).
    neighbour_mask : apply ``u(x)`` (two bones).
    homogeneity : "ratio" (default) or "paper" (see the module notes).
    edge_offset_px : the edge-bias correction of :class:`recon.costs.FrameCost` for ``E_e``: model
        outline points are compared with the image edges ``edge_offset_px`` inside the outline
        (blurred, attenuated edges lie inside the true outline and pull the model away from the
        source). 0 (default) is the paper's energy.
    """

    def __init__(self, meshes: Sequence[SurfaceMesh], views: Sequence[HybridView], *,
                 weights: HybridWeights = HybridWeights(), collision: CondyleCollision | None = None,
                 edge_sigma_px: float = 1.5, region_sigma_px: float = 2.0, homogeneity_radius_px: int = 4,
                 spacing_px: float = 1.0, contour: str = "outer", neighbour_mask: bool = True,
                 homogeneity: str = "ratio", edge_offset_px: float = 0.0):
        self.meshes = list(meshes)
        self.views = list(views)
        if not 1 <= len(self.meshes) <= 2 or not 1 <= len(self.views) <= 2:
            raise ValueError(f"the hybrid energy takes one or two bones in one or two views, got "
                             f"{len(self.meshes)} bones and {len(self.views)} views")
        for v in self.views:
            if not isinstance(v, HybridView):
                raise TypeError(f"expected HybridView views (recon.hybrid.hybrid_view), got {type(v).__name__}")
        if collision is not None:
            if len(self.meshes) != 2 or {id(m) for m in collision.meshes} != {id(m) for m in self.meshes}:
                raise ValueError("the collision score needs the same two meshes as the energy")
            if collision.meshes[collision.femur_index] is not self.meshes[collision.femur_index]:
                raise ValueError("the collision score's femur/tibia order differs from the energy's meshes")
        if contour not in ("outer", "all"):
            raise ValueError(f"contour must be 'outer' or 'all', got {contour!r}")
        for name, v in (("edge_sigma_px", edge_sigma_px), ("region_sigma_px", region_sigma_px),
                        ("spacing_px", spacing_px)):
            if not (math.isfinite(float(v)) and float(v) > 0):
                raise ValueError(f"{name} must be a positive number of pixels, got {v!r}")
        if homogeneity not in ("ratio", "paper"):
            raise ValueError(f"homogeneity must be 'ratio' or 'paper', got {homogeneity!r}")
        self.homogeneity = homogeneity
        if not math.isfinite(float(edge_offset_px)):
            raise ValueError(f"edge_offset_px must be a finite number of pixels, got {edge_offset_px!r}")
        self.edge_offset_px = float(edge_offset_px)
        if int(homogeneity_radius_px) < 1:
            raise ValueError("homogeneity_radius_px must be at least 1")
        self.weights = weights
        self.collision = collision
        self.edge_sigma_px = float(edge_sigma_px)
        self.region_sigma_px = float(region_sigma_px)
        self.homogeneity_radius_px = int(homogeneity_radius_px)
        self.spacing_px = float(spacing_px)
        self.contour = contour
        self.neighbour_mask = bool(neighbour_mask)
        self.centres = [model_centre(m) for m in self.meshes]
        self.margin_px = int(math.ceil(max(3.0 * self.region_sigma_px, self.homogeneity_radius_px))) + 2
        self._caches = {}

    def with_scale(self, factor: float) -> "HybridEnergy":
        """The same energy with the edge tolerance, the region window and the homogeneity window
        ``factor`` times wider: a coarser stage of a coarse-to-fine registration (wider basins)."""
        f = float(factor)
        if not (math.isfinite(f) and f > 0):
            raise ValueError(f"the scale factor must be positive, got {factor!r}")
        return HybridEnergy(self.meshes, self.views, weights=self.weights, collision=self.collision,
                            edge_sigma_px=self.edge_sigma_px * f, region_sigma_px=self.region_sigma_px * f,
                            homogeneity_radius_px=max(1, int(round(self.homogeneity_radius_px * f))),
                            spacing_px=self.spacing_px, contour=self.contour, neighbour_mask=self.neighbour_mask,
                            homogeneity=self.homogeneity, edge_offset_px=self.edge_offset_px)

    # -- pieces -------------------------------------------------------------------------------
    def masks(self, states: Sequence[BoneState], v: int) -> tuple[Roi, list[np.ndarray], list[Roi]]:
        """The ROI of view ``v`` (all bones' projections plus a margin), each bone's silhouette in it,
        and each bone's own ROI (its projection plus the margin)."""
        cam = self.views[v].camera
        rois = [projection_roi(mesh, s, cam, self.margin_px) for mesh, s in zip(self.meshes, states)]
        roi = Roi(0, 0, 0, 0)
        for r in rois:
            roi = roi.union(r)
        masks = [render_in_roi(silhouette_mask, mesh, s.pose, cam, roi) for mesh, s in zip(self.meshes, states)]
        return roi, masks, rois

    def outline_px(self, b: int, state: BoneState, v: int, contour: str = "outer", *, mask=None,
                   roi: Roi | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Bone ``b``'s model edge points ``C_2`` in view ``v``: ``(uv (N, 2) px, outward (N, 2))`` with the
        outline's outward unit image direction (0 for internal contours). ``mask``/``roi``: the bone's
        silhouette at ``state`` over ``roi`` (from :meth:`masks`), handed to
        :func:`recon.costs.contour_sample` through its ``mask_cache`` so that the outline test does
        not rasterise the model a second time."""
        cam = self.views[v].camera
        mesh = self.meshes[b]
        cache = self._caches.setdefault((b, v, contour), {})
        if mask is not None and roi is not None and state.scale == 1.0:
            corners = cam.project(state.pose.apply(_box_corners(mesh)))
            cache["mask"] = (corners, (mask, roi.x0, roi.y0))
        smp = contour_sample(mesh, state, cam, self.spacing_px, contour=contour, mask_cache=cache)
        if len(smp) == 0:
            return np.empty((0, 2)), np.empty((0, 2))
        return cam.project(state.world_points(smp.points_model, self.centres[b])), smp.outward_px

    def evaluate(self, states: Sequence[BoneState]) -> EnergyValue:
        states = [s if isinstance(s, BoneState) else BoneState(s) for s in states]
        if len(states) != len(self.meshes):
            raise ValueError(f"expected {len(self.meshes)} bone states, got {len(states)}")
        w = self.weights
        ee, er, eh = [], [], []
        per = {}
        for v, view in enumerate(self.views):
            roi, masks, rois = self.masks(states, v)
            img = np.ascontiguousarray(view.image[roi.slices]) if not roi.empty else np.zeros((0, 0), np.float32)
            for b, state in enumerate(states):
                other = None
                if self.neighbour_mask and len(states) == 2:
                    other = masks[1 - b]
                outline, outward = self.outline_px(b, state, v, "outer", mask=masks[b], roi=roi)
                if self.contour == "all":
                    edges, outward = self.outline_px(b, state, v, "all", mask=masks[b], roi=roi)
                else:
                    edges = outline
                if self.edge_offset_px != 0.0:
                    edges = edges - self.edge_offset_px * outward
                key = f"{self.meshes[b].name}/{view.camera.name}"
                if w.edge > 0:
                    ee.append(self._edge_score(edges, view, roi, other))
                    per[f"E_e/{key}"] = ee[-1]
                if w.region > 0:  # over the bone's own box: the model image is constant elsewhere
                    sub = rois[b]
                    ls = (slice(sub.y0 - roi.y0, sub.y0 - roi.y0 + sub.height),
                          slice(sub.x0 - roi.x0, sub.x0 - roi.x0 + sub.width))
                    er.append(self._region_score(view, img[ls], masks[b][ls], None if other is None else other[ls],
                                                 sub))
                    per[f"E_r/{key}"] = er[-1]
                if w.homogeneity > 0:
                    eh.append(self._homogeneity_score(img, masks[b], outline, roi))
                    per[f"E_h/{key}"] = eh[-1]
        scores, terms = {}, {}
        if w.edge > 0:
            scores["E_e"] = float(np.mean(ee))
            terms["edge"] = w.edge * (1.0 - scores["E_e"])
        if w.region > 0:
            scores["E_r"] = float(np.mean(er))
            terms["region"] = w.region * (1.0 - scores["E_r"])
        if w.homogeneity > 0:
            scores["E_h"] = float(np.mean(eh))
            terms["homogeneity"] = w.homogeneity * scores["E_h"]
        if self.collision is not None and w.collision > 0:
            e, t = self.collision.score(states[self.collision.femur_index], states[self.collision.tibia_index])
            scores.update(_collision_scores(e, t))
            terms["collision"] = w.collision * e
        scores.update(per)
        return EnergyValue(float(sum(terms.values())), terms, scores)

    def _edge_score(self, uv, view: HybridView, roi: Roi, other) -> float:
        if len(uv) == 0:
            return 0.0
        other_mask = other if other is not None else _NO_MASK
        ignore = view.evidence.ignore_mask if view.evidence.ignore_mask is not None else _NO_MASK
        total, seen, count = _edge_kernel(np.ascontiguousarray(uv, dtype=np.float64), view.evidence.distance_px,
                                          ignore, other_mask, roi.x0, roi.y0, self.edge_sigma_px)
        # points that cannot show an edge (outside the image, ignored) are left out while enough remain
        n = seen if seen >= MIN_VISIBLE_POINTS else count
        return float(total / n) if n else 0.0

    def _region_score(self, view: HybridView, img, mask, other, roi: Roi) -> float:
        if img.size == 0:
            return 0.0
        sigma = self.region_sigma_px
        g1, g11 = view.local_moments(sigma)
        i2 = mask.astype(np.float32)
        g2 = cv2.GaussianBlur(i2, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
        g12 = cv2.GaussianBlur(img * i2, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
        total, count = _lcc_kernel(g1[roi.slices], g11[roi.slices], g2, g12,
                                   other if other is not None else _NO_MASK, 1e-3)
        return float(total / count) if count else 0.0

    def _homogeneity_score(self, img, mask, outline, roi: Roi) -> float:
        if img.size == 0 or len(outline) == 0:
            return 1.0 if self.homogeneity == "ratio" else 0.5  # no outline in view: the worst value
        uv = np.ascontiguousarray(outline - [roi.x0, roi.y0], dtype=np.float64)
        total, count = _homogeneity_kernel(img, mask, uv, self.homogeneity_radius_px, self.homogeneity == "ratio")
        if not count:
            return 1.0 if self.homogeneity == "ratio" else 0.5
        return float(total / count)


_NO_MASK = np.zeros((1, 1), np.bool_)
_NO_MASK.setflags(write=False)
