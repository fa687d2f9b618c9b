"""Image-intensifier distortion from a planar bead grid: correspondence, smooth warps, Brown-Conrady fits.

An image intensifier bends the image (pincushion, and the S-shaped distortion of the
earth's magnetic field); a plate of beads on a regular lattice in front of the detector
(the KPCA paper calibrates every frame with one) measures it. The pipeline:

1. :func:`match_grid` gives each detected bead its lattice coordinates ``(i, j)`` (row,
   column): from the bead nearest the image centre it grows ring by ring, predicting
   the next ring's positions with a homography plus a cubic polynomial correction fitted
   to the beads matched so far and taking the nearest detection within a third of the
   local spacing. Missing beads (lost under a dark bone, outside the field) leave holes
   but do not stop the growth; spurious detections off the lattice are not matched.
   The lattice found is checked against the :class:`GridSpec` (it cannot be larger
   than the plate) and for degenerate geometry (all beads on one line).
2. Ideal (pinhole) positions of the beads: a homography of the lattice, fitted to the
   beads near the image centre, where distortion is smallest (``central_fraction`` of
   the matched beads, as XMALab does). The ideal image is defined up to a homography
   (a different but equivalent pinhole camera); a later calibration on undistorted
   points absorbs it.
3. :func:`fit_warp` fits a smooth 2-D warp ``distorted -> ideal`` (and its inverse,
   ``ideal -> distorted``) to the pairs: ``"polynomial"`` (a bivariate polynomial of
   ``degree`` 5 by default in coordinates centred on the image and scaled by its half
   diagonal; least squares, so it also averages detection noise); ``"lwm"`` and ``"tps"``
   add to that polynomial an interpolation of its residuals -- Goshtasby's local weighted
   mean of local quadratic polynomials through the ``neighbours`` nearest beads (XMALab's
   choice) or a thin-plate spline (scipy's :class:`~scipy.interpolate.RBFInterpolator`,
   with ``smoothing``) -- so that they follow local detail inside the beads' hull and the
   polynomial outside it. Beads more than 3 robust SDs off the polynomial are rejected.
4. :func:`fit_brown_conrady` fits the parametric model the rest of fluorokin applies
   (:class:`recon.camera.Distortion` on a :class:`recon.camera.Camera`: the renderer, the
   costs and the overlay project through it, so raw frames need no resampling) for a
   camera with known intrinsics: the distortion coefficients and the plate's homography
   jointly, by ``scipy.optimize.least_squares``.

Accuracy measure (:func:`warp_error_px`): the RMS distance, over a dense set of image
points, between the warp's ideal positions and the true ones after the best homography
between the two (a residual homography changes nothing downstream).

Errors: :class:`GridMismatchError` (the detections do not form the specified grid),
:class:`DegenerateGridError` (collinear beads), :class:`recon.beads.TooFewBeadsError`.
All are ``ValueError`` subclasses whose messages say what was found.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial import cKDTree

from .beads import BeadDetectionError, TooFewBeadsError
from .camera import Camera, Distortion

__all__ = [
    "GridSpec", "GridMatch", "GridWarp", "GridMismatchError", "DegenerateGridError", "DistortionCalibration",
    "match_grid", "ideal_grid_positions", "fit_warp", "fit_grid_distortion", "fit_brown_conrady",
    "fit_homography", "apply_homography", "warp_error_px", "undistort_image", "WARP_METHODS", "polynomial_terms",
]

WARP_METHODS = ("polynomial", "lwm", "tps")


class GridMismatchError(BeadDetectionError):
    """The beads found do not form the grid the specification describes."""


class DegenerateGridError(BeadDetectionError):
    """The beads' geometry cannot determine what was asked (e.g. all beads on one line)."""


# ---------------------------------------------------------------------------------------------
# Grid specification and correspondence
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class GridSpec:
    """A plate of ``rows x cols`` beads on a square lattice of ``pitch_mm``.

    The plate may be larger than the field of view (only part of it is imaged); a lattice
    found larger than the plate (in either orientation) is a mismatch.
    """

    rows: int
    cols: int
    pitch_mm: float

    def __post_init__(self):
        if int(self.rows) < 2 or int(self.cols) < 2 or int(self.rows) != self.rows or int(self.cols) != self.cols:
            raise GridMismatchError(f"a bead grid needs at least 2 x 2 beads, got {self.rows} x {self.cols}")
        if not (math.isfinite(float(self.pitch_mm)) and float(self.pitch_mm) > 0):
            raise GridMismatchError(f"the grid pitch must be a positive number of mm, got {self.pitch_mm!r}")

    def __str__(self) -> str:
        return f"{self.rows}x{self.cols}@{self.pitch_mm:g}mm"

    @property
    def n_beads(self) -> int:
        return int(self.rows) * int(self.cols)


@dataclass(frozen=True, eq=False)
class GridMatch:
    """Beads of one image with lattice coordinates.

    ``lattice`` (N, 2) integer ``(i, j)`` = (row, column) relative to the seed bead (the
    one nearest the image centre, ``(0, 0)``); ``image_px`` (N, 2) the detected centres;
    ``detection_index`` (N,) into the detections passed in; ``unmatched`` (M,) indices of
    detections that are not on the lattice; ``spacing_px`` the median neighbour distance;
    ``fit_rms_px`` the RMS residual of the final lattice -> image model.
    """

    lattice: np.ndarray
    image_px: np.ndarray
    detection_index: np.ndarray
    unmatched: np.ndarray
    spacing_px: float
    fit_rms_px: float
    image_size: tuple

    def __len__(self) -> int:
        return int(len(self.lattice))

    @property
    def extent(self) -> tuple[int, int]:
        """Rows and columns spanned by the matched beads."""
        if not len(self):
            return (0, 0)
        span = self.lattice.max(axis=0) - self.lattice.min(axis=0) + 1
        return int(span[0]), int(span[1])

    def lattice_mm(self, pitch_mm: float) -> np.ndarray:
        """Plate coordinates (N, 2) in mm: ``(x, y) = pitch * (j, i)``."""
        return float(pitch_mm) * self.lattice[:, ::-1].astype(float)

    def summary(self) -> str:
        r, c = self.extent
        return (f"{len(self)} bead(s) on a {r} x {c} lattice, spacing {self.spacing_px:.1f} px, "
                f"{len(self.unmatched)} detection(s) off the lattice")


def apply_homography(h: np.ndarray, points) -> np.ndarray:
    """(N, 2) points through a 3x3 homography."""
    p = np.asarray(points, float).reshape(-1, 2)
    q = p @ h[:2, :2].T + h[:2, 2]
    w = p @ h[2, :2] + h[2, 2]
    return q / w[:, None]


def _normaliser(points) -> np.ndarray:
    p = np.asarray(points, float)
    c = p.mean(axis=0)
    d = np.sqrt(np.mean(np.sum((p - c) ** 2, axis=1)))
    s = math.sqrt(2.0) / d if d > 0 else 1.0
    return np.array([[s, 0, -s * c[0]], [0, s, -s * c[1]], [0, 0, 1.0]])


def fit_homography(src, dst, *, refine: bool = True) -> np.ndarray:
    """The 3x3 homography ``dst ~ H src`` from >= 4 point pairs: normalised DLT, then (``refine``)
    Gauss-Newton on the transfer error in ``dst``."""
    src = np.asarray(src, float).reshape(-1, 2)
    dst = np.asarray(dst, float).reshape(-1, 2)
    if len(src) < 4 or len(src) != len(dst):
        raise DegenerateGridError(f"a homography needs at least 4 point pairs, got {len(src)}")
    ts, td = _normaliser(src), _normaliser(dst)
    a = apply_homography(ts, src)
    b = apply_homography(td, dst)
    n = len(a)
    m = np.zeros((2 * n, 9))
    m[0::2, 0:2], m[0::2, 2] = a, 1
    m[0::2, 6:8], m[0::2, 8] = -b[:, :1] * a, -b[:, 0]
    m[1::2, 3:5], m[1::2, 5] = a, 1
    m[1::2, 6:8], m[1::2, 8] = -b[:, 1:] * a, -b[:, 1]
    ev, vec = np.linalg.eigh(m.T @ m)  # the right singular vectors of m, smallest first
    if ev[1] < 1e-14 * max(ev[-1], 1e-300):
        raise DegenerateGridError(f"the {n} points do not determine a homography (collinear or repeated)")
    h = np.linalg.inv(td) @ vec[:, 0].reshape(3, 3) @ ts
    h /= h[2, 2]
    if refine and n > 4:
        h = _refine_homography(h, src, dst)
    return h


def _refine_homography(h: np.ndarray, src: np.ndarray, dst: np.ndarray, iterations: int = 10) -> np.ndarray:
    """Gauss-Newton (Levenberg-damped) on the transfer error ``|H src - dst|^2`` with h33 = 1."""
    x = h.ravel()[:8].copy()
    sx, sy = src[:, 0], src[:, 1]

    def resid(x):
        den = x[6] * sx + x[7] * sy + 1.0
        u = (x[0] * sx + x[1] * sy + x[2]) / den
        v = (x[3] * sx + x[4] * sy + x[5]) / den
        return u, v, den

    u, v, den = resid(x)
    cost = np.sum((u - dst[:, 0]) ** 2 + (v - dst[:, 1]) ** 2)
    lam = 1e-6
    for _ in range(iterations):
        j = np.zeros((2 * len(src), 8))
        j[0::2, 0], j[0::2, 1], j[0::2, 2] = sx / den, sy / den, 1.0 / den
        j[0::2, 6], j[0::2, 7] = -u * sx / den, -u * sy / den
        j[1::2, 3], j[1::2, 4], j[1::2, 5] = sx / den, sy / den, 1.0 / den
        j[1::2, 6], j[1::2, 7] = -v * sx / den, -v * sy / den
        r = np.empty(2 * len(src))
        r[0::2], r[1::2] = u - dst[:, 0], v - dst[:, 1]
        jtj, jtr = j.T @ j, j.T @ r
        step = np.linalg.solve(jtj + lam * np.diag(np.diag(jtj) + 1e-12), -jtr)
        xn = x + step
        un, vn, dn = resid(xn)
        cn = np.sum((un - dst[:, 0]) ** 2 + (vn - dst[:, 1]) ** 2)
        if cn <= cost:
            x, u, v, den, lam = xn, un, vn, dn, lam * 0.1
            if cost - cn <= 1e-15 * (1.0 + cost):
                cost = cn
                break
            cost = cn
        else:
            lam *= 10.0
    return np.append(x, 1.0).reshape(3, 3)


def _collinear(points, tol: float = 1e-6) -> bool:
    p = np.asarray(points, float)
    if len(p) < 3:
        return True
    q = p - p.mean(axis=0)
    sv = np.linalg.svd(q, compute_uv=False)  # (2,) singular values
    return sv[1] <= tol * max(sv[0], 1e-12) or sv[1] / math.sqrt(len(p)) < 1e-9


def polynomial_terms(x: np.ndarray, y: np.ndarray, degree: int, min_degree: int = 0) -> np.ndarray:
    """(N, T) monomials ``x^a y^b`` with ``min_degree <= a + b <= degree``, ordered by degree then ``b``."""
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    px = [np.ones_like(x)]
    py = [np.ones_like(y)]
    for _ in range(int(degree)):
        px.append(px[-1] * x)
        py.append(py[-1] * y)
    cols = [px[d - b] * py[b] for d in range(int(min_degree), int(degree) + 1) for b in range(d + 1)]
    return np.stack(cols, axis=1) if cols else np.zeros((len(x), 0))


class _LatticeModel:
    """Lattice (i, j) -> image: a homography plus a polynomial correction of the residuals."""

    def __init__(self, lattice, image, degree: int):
        ll = np.asarray(lattice, float)[:, ::-1]  # (j, i) ~ (x, y)
        self.h = fit_homography(ll, image, refine=False) if len(ll) >= 4 and not _collinear(ll) else None
        if self.h is None:  # affine from fewer points
            a = np.c_[ll, np.ones(len(ll))]
            self.affine, *_ = np.linalg.lstsq(a, image, rcond=None)
            base = a @ self.affine
        else:
            base = apply_homography(self.h, ll)
        self.degree = degree if len(ll) >= 3 * (degree + 1) * (degree + 2) // 2 else 0
        self.coef = None
        if self.degree >= 2:
            self.c = base.mean(axis=0)
            self.s = max(float(np.abs(base - self.c).max()), 1.0)
            t = polynomial_terms(*((base - self.c) / self.s).T, self.degree)
            self.coef, *_ = np.linalg.lstsq(t, image - base, rcond=None)

    def __call__(self, lattice):
        ll = np.asarray(lattice, float).reshape(-1, 2)[:, ::-1]
        if self.h is None:
            base = np.c_[ll, np.ones(len(ll))] @ self.affine
        else:
            base = apply_homography(self.h, ll)
        if self.coef is not None:
            base = base + polynomial_terms(*((base - self.c) / self.s).T, self.degree) @ self.coef
        return base


def _basis_vectors(points: np.ndarray, tree: cKDTree, spacing: float):
    """Two lattice step vectors (image x-ish first) from the nearest-neighbour vectors."""
    k = min(5, len(points))
    dist, idx = tree.query(points, k=k)
    vecs = (points[idx[:, 1:]] - points[:, None, :]).reshape(-1, 2)
    lens = dist[:, 1:].ravel()
    vecs = vecs[(lens > 0.6 * spacing) & (lens < 1.4 * spacing)]
    if len(vecs) < 2:
        raise GridMismatchError("the beads have no regular neighbours: they do not form a grid")
    ang = np.mod(np.arctan2(vecs[:, 1], vecs[:, 0]), np.pi)
    hist, edges = np.histogram(ang, bins=36, range=(0, np.pi))
    hist = hist + np.roll(hist, 1) + np.roll(hist, -1)
    first = (edges[np.argmax(hist)] + np.pi / 72)
    def near(a, b):
        d = np.abs(np.mod(a - b + np.pi / 2, np.pi) - np.pi / 2)
        return d
    sel1 = near(ang, first) < np.radians(15)
    a1 = _mean_axis(vecs[sel1])
    far = near(ang, math.atan2(a1[1], a1[0])) > np.radians(35)
    if far.sum() < 2:
        raise DegenerateGridError("the beads lie along one line (one direction only): a distortion fit needs a 2-D grid")
    ang2 = ang[far]
    h2, e2 = np.histogram(ang2, bins=36, range=(0, np.pi))
    h2 = h2 + np.roll(h2, 1) + np.roll(h2, -1)
    second = e2[np.argmax(h2)] + np.pi / 72
    a2 = _mean_axis(vecs[far][near(ang2, second) < np.radians(15)])
    # x-ish first, both pointing to +x / +y
    if abs(a1[0]) < abs(a2[0]):
        a1, a2 = a2, a1
    if a1[0] < 0:
        a1 = -a1
    if a2[1] < 0:
        a2 = -a2
    return a1, a2


def _mean_axis(v: np.ndarray) -> np.ndarray:
    """Mean of vectors with sign ambiguity (principal direction times the mean projected length)."""
    _, _, vt = np.linalg.svd(v, full_matrices=False)
    d = vt[0]
    proj = v @ d
    return d * float(np.median(np.abs(proj)))


def match_grid(centres_px, spec: GridSpec | None = None, *, image_size=None, origin_px=None,
               tolerance: float = 0.33, min_beads: int = 9) -> GridMatch:
    """Lattice coordinates of detected bead centres (N, 2); see the module notes.

    ``image_size`` ``(width, height)`` (the seed is the bead nearest its centre unless
    ``origin_px`` is given); ``tolerance`` is the match radius as a fraction of the local
    spacing. Raises :class:`TooFewBeadsError` (fewer than ``min_beads`` on the lattice),
    :class:`DegenerateGridError` (collinear) or :class:`GridMismatchError` (not a grid, or
    larger than ``spec``).
    """
    pts = np.asarray(centres_px, float).reshape(-1, 2)
    n = len(pts)
    if n < min_beads:
        raise TooFewBeadsError(f"found {n} bead(s); a grid needs at least {min_beads}")
    if _collinear(pts, 1e-3):
        raise DegenerateGridError(f"all {n} beads found lie on one line: a grid needs two directions")
    if image_size is None:
        image_size = (float(pts[:, 0].max() + pts[:, 0].min()), float(pts[:, 1].max() + pts[:, 1].min()))
    w, h = image_size
    tree = cKDTree(pts)
    nn, _ = tree.query(pts, k=2)
    spacing = float(np.median(nn[:, 1]))
    if not spacing > 0:
        raise GridMismatchError("several detections coincide: not a bead grid")
    # a single (possibly bent) row of beads: nothing deviates from the best line by a grid step
    q = pts - pts.mean(axis=0)
    across = np.abs(q @ np.linalg.svd(q, full_matrices=False)[2][1])
    if np.percentile(across, 90) < 0.3 * spacing:
        raise DegenerateGridError(f"the {n} beads found lie along one line (spacing {spacing:.1f} px, at most "
                                  f"{across.max():.1f} px off it): a distortion fit needs a 2-D grid of beads")
    a1, a2 = _basis_vectors(pts, tree, spacing)
    origin = np.array([(w - 1) / 2.0, (h - 1) / 2.0]) if origin_px is None else np.asarray(origin_px, float)
    # the seed: a bead near the origin with at least 3 lattice neighbours where predicted
    order = np.argsort(np.linalg.norm(pts - origin, axis=1))
    seed = None
    for cand in order[: min(25, n)]:
        hits = 0
        for v in (a1, -a1, a2, -a2):
            d, _ = tree.query(pts[cand] + v)
            hits += d < tolerance * spacing
        if hits >= 3:
            seed = int(cand)
            break
    if seed is None:
        raise GridMismatchError(f"no bead near the image centre has grid neighbours (spacing {spacing:.1f} px); "
                                f"the {n} detections do not form a regular grid")
    assigned: dict[tuple[int, int], int] = {(0, 0): seed}
    used = {seed}
    # first ring from the basis vectors
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            if (di, dj) == (0, 0):
                continue
            p = pts[seed] + dj * a1 + di * a2
            d, k = tree.query(p)
            if d < tolerance * spacing and int(k) not in used:
                assigned[(di, dj)] = int(k)
                used.add(int(k))
    max_ring = int(2 * math.hypot(w, h) / max(spacing, 1.0)) + 2
    quiet = 0
    for ring in range(2, max_ring + 1):
        lat = np.array(list(assigned.keys()))
        model = _LatticeModel(lat, pts[list(assigned.values())], degree=3)
        added = 0
        ring_nodes = [(i, j) for i in range(-ring, ring + 1) for j in range(-ring, ring + 1)
                      if max(abs(i), abs(j)) <= ring and (i, j) not in assigned]
        if not ring_nodes:
            break
        pred = model(np.array(ring_nodes))
        d, k = tree.query(pred)
        # local spacing: the predicted step length at each node
        step = np.linalg.norm(model(np.array(ring_nodes) + [0, 1]) - pred, axis=1)
        for node, dd, kk, st in zip(ring_nodes, d, k, step):
            if dd < tolerance * min(st, 1.5 * spacing) and int(kk) not in used:
                assigned[node] = int(kk)
                used.add(int(kk))
                added += 1
        quiet = quiet + 1 if added == 0 else 0
        if quiet >= 3:
            break
    lat = np.array(list(assigned.keys()), int)
    idx = np.array(list(assigned.values()), int)
    # wrong assignments (a detection nearer another node's prediction than its own bead):
    # a quarter of the spacing off the final lattice model. Smaller deviations (beads
    # measured badly, e.g. on a bone edge) stay matched; the warp fit rejects those.
    model = _LatticeModel(lat, pts[idx], degree=3)
    res = np.linalg.norm(model(lat) - pts[idx], axis=1)
    good = res <= 0.25 * spacing
    lat, idx = lat[good], idx[good]
    if len(lat) >= 4:
        model = _LatticeModel(lat, pts[idx], degree=3)
    fit_rms = float(np.sqrt(np.mean(np.sum((model(lat) - pts[idx]) ** 2, axis=1)))) if len(lat) else float("nan")
    lat = lat - lat.min(axis=0) + 0  # non-negative, relative to the top-left matched bead
    unmatched = np.setdiff1d(np.arange(n), idx)
    match = GridMatch(lat, pts[idx], idx, unmatched, spacing, fit_rms, (int(round(w)), int(round(h))))
    if len(match) < min_beads:
        raise TooFewBeadsError(f"only {len(match)} of {n} beads lie on a regular grid (need {min_beads}): "
                               + match.summary())
    if _collinear(match.lattice.astype(float)):
        raise DegenerateGridError(f"the {len(match)} grid beads found lie on one line (a 1 x {len(match)} "
                                  "lattice); a distortion fit needs two directions")
    if len(match) < 0.5 * n:
        raise GridMismatchError(f"only {len(match)} of the {n} beads found lie on one regular grid: "
                                "the detections do not form the specified grid (" + match.summary() + ")")
    if spec is not None:
        r, c = match.extent
        found, allowed = sorted((r, c)), sorted((int(spec.rows), int(spec.cols)))
        if found[0] > allowed[0] or found[1] > allowed[1]:
            raise GridMismatchError(f"found a {r} x {c} lattice of beads ({len(match)} beads), larger than the "
                                    f"{spec.rows} x {spec.cols} grid specified ({spec})")
    return match


def ideal_grid_positions(match: GridMatch, *, central_fraction: float = 0.25, min_central: int = 9) -> tuple:
    """Ideal (pinhole) positions of the matched beads and the homography lattice -> ideal image.

    The homography is fitted to the ``central_fraction`` of the beads nearest the image
    centre (at least ``min_central``). Returns ``(ideal_px (N, 2), H)``.
    """
    w, h = match.image_size
    centre = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    r = np.linalg.norm(match.image_px - centre, axis=1)
    k = min(len(match), max(int(min_central), int(math.ceil(central_fraction * len(match)))))
    near = np.argsort(r)[:k]
    ll = match.lattice[:, ::-1].astype(float)
    if _collinear(ll[near]):
        raise DegenerateGridError(f"the {k} central beads lie on one line; cannot fix the ideal grid")
    sel = near
    for _ in range(4):  # robust: drop central beads more than 3 sigma (MAD) off the homography
        hmg = fit_homography(ll[sel], match.image_px[sel])
        r = np.linalg.norm(apply_homography(hmg, ll[near]) - match.image_px[near], axis=1)
        sigma = 1.4826 * np.median(r) + 1e-9
        keep = near[r <= max(3.0 * sigma, 0.02)]
        if len(keep) == len(sel) or len(keep) < max(6, len(near) // 2) or _collinear(ll[keep]):
            break
        sel = keep
    return apply_homography(hmg, ll), hmg


# ---------------------------------------------------------------------------------------------
# Warps
# ---------------------------------------------------------------------------------------------
def _poly_fit(src, dst, degree, centre, scale, ridge: float = 1e-9):
    t = polynomial_terms(*((src - centre) / scale).T, degree)
    if len(src) < t.shape[1]:
        raise TooFewBeadsError(f"a degree-{degree} polynomial warp needs at least {t.shape[1]} beads, "
                               f"got {len(src)}; lower the degree or use more grid images")
    # displacement model: dst - src (the identity needs no coefficients)
    a = t.T @ t + ridge * np.eye(t.shape[1]) * np.trace(t.T @ t) / t.shape[1]
    return np.linalg.solve(a, t.T @ (dst - src))


def _poly_eval(points, coef, degree, centre, scale):
    p = np.asarray(points, float).reshape(-1, 2)
    return p + polynomial_terms(*((p - centre) / scale).T, degree) @ coef


def _lwm_weight(r):
    r = np.clip(r, 0.0, 1.0)
    return 1.0 - 3.0 * r * r + 2.0 * r ** 3


class _LWM:
    """Goshtasby's local weighted mean of displacements ``dst - src``: a local quadratic (linear
    with fewer than 6 neighbours) through each control point's ``neighbours`` nearest, blended
    with the compactly supported weight ``1 - 3 r^2 + 2 r^3`` of the distance relative to the
    distance of its farthest neighbour. Zero where no control point reaches."""

    def __init__(self, src, disp, neighbours: int):
        self.src = np.asarray(src, float)
        self.tree = cKDTree(self.src)
        k = min(int(neighbours), len(self.src))
        dist, idx = self.tree.query(self.src, k=k)
        dist, idx = dist.reshape(len(self.src), -1), idx.reshape(len(self.src), -1)
        self.radius = np.maximum(dist[:, -1], 1e-6) * 1.0001
        self.degree = 2 if k >= 6 else 1
        q = (self.src[idx] - self.src[:, None, :]) / self.radius[:, None, None]  # (n, k, 2)
        t = polynomial_terms(q[..., 0].ravel(), q[..., 1].ravel(), self.degree).reshape(len(self.src), k, -1)
        self.coef = np.stack([np.linalg.lstsq(t[i], disp[idx[i]], rcond=None)[0] for i in range(len(self.src))])
        self.max_radius = float(self.radius.max())

    def __call__(self, points):
        p = np.asarray(points, float).reshape(-1, 2)
        out = np.zeros_like(p)
        pairs = self.tree.query_ball_point(p, self.max_radius)
        lens = np.fromiter((len(x) for x in pairs), int, len(pairs))
        if lens.sum() == 0:
            return out
        pi = np.repeat(np.arange(len(p)), lens)
        ci = np.fromiter((j for x in pairs for j in x), int, int(lens.sum()))
        d = np.linalg.norm(self.src[ci] - p[pi], axis=1) / self.radius[ci]
        inside = d < 1.0
        pi, ci, d = pi[inside], ci[inside], d[inside]
        wgt = _lwm_weight(d)
        q = (p[pi] - self.src[ci]) / self.radius[ci, None]
        t = polynomial_terms(q[:, 0], q[:, 1], self.degree)
        disp = np.einsum("kt,ktc->kc", t, self.coef[ci])
        num = np.zeros_like(p)
        np.add.at(num, pi, wgt[:, None] * disp)
        den = np.bincount(pi, weights=wgt, minlength=len(p))
        ok = den > 1e-12
        out[ok] = num[ok] / den[ok, None]
        return out


@dataclass(frozen=True, eq=False)
class GridWarp:
    """A smooth 2-D warp between observed (distorted) and ideal (pinhole) pixels of one camera.

    Every method starts from a bivariate polynomial of ``degree`` (least squares, in
    coordinates centred on the image and scaled by its half diagonal) fitted to the pairs
    ``control_distorted -> control_ideal``; ``"lwm"`` and ``"tps"`` then interpolate the
    polynomial's residuals with a local weighted mean (``neighbours``) or a thin-plate spline
    (``smoothing``), so that they follow local detail inside the beads' hull and the
    polynomial outside it. The inverse (ideal -> distorted) is fitted the same way.
    Robust: control points more than ``reject_sigma`` robust standard deviations (MAD) off the
    polynomial are dropped and the fit repeated (``inliers`` marks the points kept).
    ``fit_rms_px`` / ``inverse_rms_px``: RMS residual at the inliers.
    """

    method: str
    image_size: tuple
    control_distorted: np.ndarray
    control_ideal: np.ndarray
    degree: int = 5
    neighbours: int = 12
    smoothing: float = 1.0
    reject_sigma: float | None = 3.0
    n_images: int = 1
    inliers: np.ndarray | None = None
    fit_rms_px: float = float("nan")
    inverse_rms_px: float = float("nan")
    _state: dict = field(default_factory=dict, repr=False)

    def __post_init__(self):
        if self.method not in WARP_METHODS:
            raise ValueError(f"unknown warp method {self.method!r}; expected one of {', '.join(WARP_METHODS)}")
        d = np.array(self.control_distorted, float).reshape(-1, 2)
        i = np.array(self.control_ideal, float).reshape(-1, 2)
        if d.shape != i.shape:
            raise ValueError("control_distorted and control_ideal must have the same shape")
        if not (np.all(np.isfinite(d)) and np.all(np.isfinite(i))):
            raise ValueError("warp control points must be finite")
        if int(self.degree) < 1:
            raise ValueError(f"the warp's polynomial degree must be >= 1, got {self.degree}")
        for a in (d, i):
            a.setflags(write=False)
        object.__setattr__(self, "control_distorted", d)
        object.__setattr__(self, "control_ideal", i)
        object.__setattr__(self, "image_size", (int(self.image_size[0]), int(self.image_size[1])))
        inl = self._robust_inliers() if self.inliers is None else np.asarray(self.inliers, bool).copy()
        inl.setflags(write=False)
        object.__setattr__(self, "inliers", inl)
        self._build()
        di, ii = d[inl], i[inl]
        object.__setattr__(self, "fit_rms_px", float(np.sqrt(np.mean(np.sum((self.undistort_points(di) - ii) ** 2, axis=1)))))
        object.__setattr__(self, "inverse_rms_px", float(np.sqrt(np.mean(np.sum((self.distort_points(ii) - di) ** 2, axis=1)))))

    @property
    def _frame(self):
        w, h = self.image_size
        return np.array([(w - 1) / 2.0, (h - 1) / 2.0]), 0.5 * math.hypot(w, h)

    def _robust_inliers(self) -> np.ndarray:
        d, i = self.control_distorted, self.control_ideal
        keep = np.ones(len(d), bool)
        if self.reject_sigma is None:
            return keep
        centre, scale = self._frame
        n_terms = (int(self.degree) + 1) * (int(self.degree) + 2) // 2
        for _ in range(6):
            coef = _poly_fit(d[keep], i[keep], int(self.degree), centre, scale)
            r = np.linalg.norm(_poly_eval(d, coef, int(self.degree), centre, scale) - i, axis=1)
            sigma = 1.4826 * np.median(r[keep]) + 1e-9
            new = r <= max(float(self.reject_sigma) * sigma, 1e-6)
            if new.sum() < max(n_terms + 2, int(0.5 * len(d))) or np.array_equal(new, keep):
                break
            keep = new
        return keep

    def _build(self):
        centre, scale = self._frame
        inl = self.inliers
        d, i = self.control_distorted[inl], self.control_ideal[inl]
        st = self._state
        deg = int(self.degree)
        fwd = _poly_fit(d, i, deg, centre, scale)
        inv = _poly_fit(i, d, deg, centre, scale)
        st["coef_fwd"], st["coef_inv"] = fwd, inv
        poly_fwd = lambda p: _poly_eval(p, fwd, deg, centre, scale)  # noqa: E731
        poly_inv = lambda p: _poly_eval(p, inv, deg, centre, scale)  # noqa: E731
        if self.method == "polynomial":
            st["fwd"], st["inv"] = poly_fwd, poly_inv
            return
        res_f = i - poly_fwd(d)
        res_i = d - poly_inv(i)
        if self.method == "lwm":
            cf, ci = _LWM(d, res_f, self.neighbours), _LWM(i, res_i, self.neighbours)
        else:
            from scipy.interpolate import RBFInterpolator

            sm = float(self.smoothing)
            cf = RBFInterpolator(d, res_f, kernel="thin_plate_spline", smoothing=sm, degree=1)
            ci = RBFInterpolator(i, res_i, kernel="thin_plate_spline", smoothing=sm, degree=1)
        st["fwd"] = lambda p: poly_fwd(p) + cf(np.asarray(p, float).reshape(-1, 2))
        st["inv"] = lambda p: poly_inv(p) + ci(np.asarray(p, float).reshape(-1, 2))

    @property
    def n_beads(self) -> int:
        return int(len(self.control_distorted))

    @property
    def n_rejected(self) -> int:
        return int((~self.inliers).sum())

    @property
    def coefficients(self) -> tuple[np.ndarray, np.ndarray]:
        """The polynomial's displacement coefficients ``(forward, inverse)``, (T, 2) each, for the
        monomials of :func:`polynomial_terms` in ``(p - centre) / scale``."""
        return self._state["coef_fwd"].copy(), self._state["coef_inv"].copy()

    def undistort_points(self, uv) -> np.ndarray:
        """Observed (distorted) pixels (..., 2) -> ideal pixels."""
        a = np.asarray(uv, float)
        return self._state["fwd"](a.reshape(-1, 2)).reshape(a.shape)

    def distort_points(self, uv_ideal) -> np.ndarray:
        """Ideal pixels (..., 2) -> observed (distorted) pixels."""
        a = np.asarray(uv_ideal, float)
        return self._state["inv"](a.reshape(-1, 2)).reshape(a.shape)

    def undistortion_maps(self) -> tuple[np.ndarray, np.ndarray]:
        """float32 ``(map_x, map_y)`` for ``cv2.remap``: the observed pixel behind each ideal pixel
        (cached; read-only)."""
        cached = self._state.get("maps")
        if cached is None:
            w, h = self.image_size
            vv, uu = np.mgrid[0:h, 0:w].astype(float)
            src = self.distort_points(np.stack([uu.ravel(), vv.ravel()], axis=1)).reshape(h, w, 2)
            cached = (src[..., 0].astype(np.float32), src[..., 1].astype(np.float32))
            for a in cached:
                a.setflags(write=False)
            self._state["maps"] = cached
        return cached

    def undistort_image(self, image, *, interpolation=cv2.INTER_LINEAR, border_value=0) -> np.ndarray:
        """The frame resampled onto the ideal (pinhole) pixel grid, same size and dtype."""
        return undistort_image(image, self, interpolation=interpolation, border_value=border_value)


def undistort_image(image, warp, *, interpolation=cv2.INTER_LINEAR, border_value=0) -> np.ndarray:
    """Resample an observed frame onto the ideal pixel grid of ``warp`` (a :class:`GridWarp`
    or a :class:`recon.camera.Camera` with distortion)."""
    img = np.asarray(image)
    size = warp.image_size
    map_x, map_y = warp.undistortion_maps()
    if img.shape[:2] != (size[1], size[0]):
        raise ValueError(f"the image is {img.shape[1]}x{img.shape[0]} but the distortion model is for "
                         f"{size[0]}x{size[1]} images")
    src = img if img.dtype in (np.uint8, np.uint16, np.float32) else img.astype(np.float32)
    out = cv2.remap(src, map_x, map_y, interpolation, borderMode=cv2.BORDER_CONSTANT, borderValue=border_value)
    return out.astype(img.dtype, copy=False)


def fit_warp(distorted, ideal, image_size, method: str = "polynomial", *, degree: int = 5, neighbours: int = 12,
             smoothing: float = 1.0, reject_sigma: float | None = 3.0, n_images: int = 1) -> GridWarp:
    """A :class:`GridWarp` through point pairs ``distorted (N, 2) -> ideal (N, 2)``."""
    return GridWarp(method, tuple(image_size), np.asarray(distorted, float), np.asarray(ideal, float), degree=degree,
                    neighbours=neighbours, smoothing=smoothing, reject_sigma=reject_sigma, n_images=n_images)


# ---------------------------------------------------------------------------------------------
# Brown-Conrady fit (parametric, for recon.camera.Camera)
# ---------------------------------------------------------------------------------------------
_BROWN_TERMS = ("k1", "k2", "p1", "p2", "k3")


def fit_brown_conrady(plane_points, observed_px, camera: Camera, *, terms=("k1", "k2", "p1", "p2"),
                      homography: bool = True) -> tuple[Distortion, np.ndarray, float]:
    """Distortion coefficients of ``camera`` (its K fixes the normalised coordinates and the
    distortion centre) such that ``camera.distort_pixels(H plane_points) ~ observed_px``.

    ``plane_points`` (N, 2) are positions on a plane (the lattice in mm, or ideal pixels of a
    :class:`GridWarp`); with ``homography`` the 3x3 ``H`` (plane -> ideal pixels) is fitted
    jointly, else the plane points are taken to be ideal pixels already (``H = I``).
    Robust: beads more than 3 robust standard deviations off are dropped and the fit repeated.
    Returns ``(Distortion, H, rms_px)`` (the RMS over the beads kept).
    """
    plane = np.asarray(plane_points, float).reshape(-1, 2)
    obs = np.asarray(observed_px, float).reshape(-1, 2)
    terms = tuple(terms)
    unknown = [t for t in terms if t not in _BROWN_TERMS]
    if unknown:
        raise ValueError(f"unknown distortion terms {unknown}; expected some of {', '.join(_BROWN_TERMS)}")
    need = len(terms) + (8 if homography else 0)
    if 2 * len(plane) < need + 2:
        raise TooFewBeadsError(f"fitting {', '.join(terms)}{' and the plate homography' if homography else ''} needs "
                               f"at least {(need + 3) // 2} beads, got {len(plane)}")
    if homography and _collinear(plane):
        raise DegenerateGridError(f"all {len(plane)} beads lie on one line: the plate homography is undetermined")
    base = camera.with_distortion(None)
    # start: the homography from the central half of the beads, no distortion
    h0 = fit_homography(plane, obs) if homography else np.eye(3)
    h0 = h0 / h0[2, 2]

    def unpack(x):
        coeff = dict(zip(terms, x[:len(terms)]))
        hh = np.append(x[len(terms):], 1.0).reshape(3, 3) if homography else np.eye(3)
        return Distortion(**coeff), hh

    def residual(x, pl, ob):
        dist, hh = unpack(x)
        ideal = apply_homography(hh, pl) if homography else pl
        xy = base.pixels_to_normalised(ideal, remove_distortion=False)
        return (base._normalised_to_pixels(dist.distort_normalised(xy)) - ob).ravel()

    x0 = np.concatenate([np.zeros(len(terms)), h0.ravel()[:8] if homography else []])
    keep = np.ones(len(plane), bool)
    for _ in range(4):  # robust: refit without beads more than 3 sigma (MAD) off
        sol = least_squares(residual, x0, method="lm", x_scale="jac", args=(plane[keep], obs[keep]))
        x0 = sol.x
        r = np.linalg.norm(residual(sol.x, plane, obs).reshape(-1, 2), axis=1)
        sigma = 1.4826 * np.median(r[keep]) + 1e-9
        new = r <= 3.0 * sigma
        if np.array_equal(new, keep) or new.sum() < max(len(plane) // 2, (need + 3) // 2):
            break
        keep = new
    dist, hh = unpack(sol.x)
    rms = float(np.sqrt(np.mean(r[keep] ** 2)))
    return dist, hh, rms


# ---------------------------------------------------------------------------------------------
# The whole grid step
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class DistortionCalibration:
    """The distortion of one camera measured from bead-grid image(s).

    ``warp``: the non-parametric :class:`GridWarp` (observed <-> ideal pixels);
    ``brown``: Brown-Conrady coefficients for ``camera_K`` (the 3x3 intrinsics they are
    defined with; apply them as ``camera.with_distortion(brown)`` on a camera with that K),
    or None; ``brown_rms_px`` how well the Brown model reproduces the beads;
    ``per_image``: one dict per grid image (beads found, matched, lattice extent, RMS);
    ``grid``: the :class:`GridSpec`.
    """

    warp: GridWarp
    brown: Distortion | None = None
    camera_K: np.ndarray | None = None
    brown_rms_px: float | None = None
    per_image: tuple = ()
    grid: GridSpec | None = None

    @property
    def image_size(self) -> tuple:
        return self.warp.image_size

    def apply_to(self, camera: Camera) -> Camera:
        """``camera`` with this distortion as Brown-Conrady coefficients: the stored ones when they
        were fitted with ``camera``'s K, else coefficients refitted to the warp for its K."""
        if camera.image_size != tuple(self.image_size):
            raise ValueError(f"camera {camera.name!r} is {camera.width}x{camera.height} but the distortion was "
                             f"measured on {self.image_size[0]}x{self.image_size[1]} images")
        same_k = self.camera_K is not None and np.allclose(camera.K, self.camera_K, rtol=1e-6, atol=1e-6)
        if self.brown is not None and same_k:
            return camera.with_distortion(self.brown)
        return camera.with_distortion(refit_brown_for_camera(self, camera))


def refit_brown_for_camera(cal: DistortionCalibration, camera: Camera, terms=("k1", "k2", "p1", "p2")) -> Distortion:
    """Brown-Conrady coefficients for ``camera``'s K reproducing ``cal.warp`` (fitted to the warp's
    ideal <-> observed pairs at its control points and a grid of image points)."""
    w, h = cal.warp.image_size
    gx, gy = np.meshgrid(np.linspace(0, w - 1, 17), np.linspace(0, h - 1, 13))
    obs = np.concatenate([cal.warp.control_distorted, np.stack([gx.ravel(), gy.ravel()], axis=1)])
    ideal = cal.warp.undistort_points(obs)
    dist, _, _ = fit_brown_conrady(ideal, obs, camera, terms=terms, homography=True)
    return dist


def fit_grid_distortion(detections, spec: GridSpec | None = None, *, image_size, camera: Camera | None = None,
                        method: str = "polynomial", degree: int = 5, neighbours: int = 12, smoothing: float = 1.0,
                        central_fraction: float = 0.25, brown_terms=("k1", "k2", "p1", "p2"),
                        min_beads: int = 9) -> DistortionCalibration:
    """Distortion from one or several grid images' bead centres (a list of (N_k, 2) arrays or
    :class:`recon.beads.BeadDetections`) of one camera; see the module notes.

    Every image is matched to the lattice and gets its own ideal homography; one warp is
    fitted to all pairs. With ``camera`` (its K) a Brown-Conrady model is fitted too.
    """
    if not isinstance(detections, (list, tuple)):
        detections = [detections]
    if not detections:
        raise TooFewBeadsError("no grid images given")
    all_d, all_i, per_image, plane_pts, obs_pts = [], [], [], [], []
    for k, det in enumerate(detections):
        centres = det.centres_px if hasattr(det, "centres_px") else np.asarray(det, float)
        try:
            match = match_grid(centres, spec, image_size=image_size, min_beads=min_beads)
        except BeadDetectionError as exc:
            raise type(exc)(f"grid image {k + 1}: {exc}") from None
        ideal, hmg = ideal_grid_positions(match, central_fraction=central_fraction)
        all_d.append(match.image_px)
        all_i.append(ideal)
        plane_pts.append(match.lattice[:, ::-1].astype(float))
        obs_pts.append(match.image_px)
        per_image.append({"beads_found": int(len(centres)), "beads_matched": len(match),
                          "lattice": list(match.extent), "spacing_px": match.spacing_px,
                          "raw_rms_px": float(np.sqrt(np.mean(np.sum((match.image_px - ideal) ** 2, axis=1)))),
                          "max_displacement_px": float(np.max(np.linalg.norm(match.image_px - ideal, axis=1)))})
    d = np.concatenate(all_d)
    i = np.concatenate(all_i)
    warp = fit_warp(d, i, image_size, method, degree=degree, neighbours=neighbours, smoothing=smoothing,
                    n_images=len(detections))
    start = 0
    for k, m in enumerate(all_d):
        sl = slice(start, start + len(m))
        start += len(m)
        per_image[k]["warp_rms_px"] = float(np.sqrt(np.mean(np.sum((warp.undistort_points(d[sl]) - i[sl]) ** 2, axis=1))))
    brown = brown_rms = K = None
    if camera is not None:
        if tuple(camera.image_size) != tuple(int(v) for v in image_size):
            raise ValueError(f"camera {camera.name!r} is {camera.width}x{camera.height}, the grid images are "
                             f"{image_size[0]}x{image_size[1]}")
        # one homography per image: fit image by image, then keep the coefficients fitted to all
        if len(plane_pts) == 1:
            brown, _, brown_rms = fit_brown_conrady(plane_pts[0], obs_pts[0], camera, terms=brown_terms)
        else:
            cal0 = DistortionCalibration(warp)
            brown = refit_brown_for_camera(cal0, camera, terms=brown_terms)
            cam_d = camera.with_distortion(brown)
            brown_rms = float(np.sqrt(np.mean(np.sum((cam_d.distort_pixels(
                _to_camera_ideal(warp, cam_d, d)) - d) ** 2, axis=1))))
        K = camera.K
    return DistortionCalibration(warp, brown, K, brown_rms, tuple(per_image), spec)


def _to_camera_ideal(warp: GridWarp, camera: Camera, observed):
    """The warp's ideal points mapped by the homography that best aligns them with ``camera``'s ideal points."""
    ideal_w = warp.undistort_points(observed)
    ideal_c = camera.undistort_pixels(observed)
    hmg = fit_homography(ideal_w, ideal_c, refine=False)
    return apply_homography(hmg, ideal_w)


def warp_error_px(undistort, camera: Camera, *, n: int = 25, margin_px: float = 4.0) -> dict:
    """How well ``undistort`` (observed px -> ideal px, e.g. ``GridWarp.undistort_points``) matches
    ``camera``'s true distortion over an ``n x n`` grid of image points: the RMS and max distance
    after the best homography between estimated and true ideal points (a residual homography is
    an equivalent pinhole camera), and the raw distortion it corrects."""
    w, h = camera.image_size
    gx, gy = np.meshgrid(np.linspace(margin_px, w - 1 - margin_px, n), np.linspace(margin_px, h - 1 - margin_px, n))
    obs = np.stack([gx.ravel(), gy.ravel()], axis=1)
    truth = camera.undistort_pixels(obs)
    est = np.asarray(undistort(obs), float)
    hmg = fit_homography(est, truth)
    err = np.linalg.norm(apply_homography(hmg, est) - truth, axis=1)
    raw_h = fit_homography(obs, truth)
    raw = np.linalg.norm(apply_homography(raw_h, obs) - truth, axis=1)
    return {"rms_px": float(np.sqrt(np.mean(err ** 2))), "max_px": float(err.max()),
            "uncorrected_rms_px": float(np.sqrt(np.mean(raw ** 2))), "uncorrected_max_px": float(raw.max())}
