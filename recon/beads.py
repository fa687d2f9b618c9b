"""Bead (marker) detection in X-ray images: Canny edges, ellipse fits, sub-pixel centres.

Zhang et al. (2023, section 2.2.1) find the steel beads of a calibration grid or of a
beaded bone by Canny edge detection, an ellipse fit to every connected edge component,
rejection of the ellipses whose semi-axes are out of the expected range, and a second
pass on a contrast-enhanced image for the beads lying in dark (low-contrast) regions.
:func:`detect_beads` does that:

1. **Edges.** Gaussian (``sigma_px``) + Canny (``low``/``high``, 8-bit units, see
   :mod:`recon.features`) on the image, and -- the enhancement pass -- on its CLAHE
   (contrast-limited adaptive histogram equalisation) version, which raises the local
   contrast of dark regions (beads seen through bone).
2. **Sub-pixel edge points.** Every edge pixel is moved along its gradient direction to
   the vertex of a parabola through the gradient magnitude at -1, 0, +1 px.
3. **Ellipses.** Each 8-connected edge component with at least ``min_points`` pixels is
   fitted with a direct least-squares ellipse (Fitzgibbon, Pilu & Fisher 1999, in the
   numerically stable form of Halir & Flusser 1998, on centred and scaled coordinates).
   Rejected: not an ellipse, semi-axes outside ``[min_semi_axis_px, max_semi_axis_px]``,
   axis ratio above ``max_axis_ratio``, RMS geometric residual of the edge points above
   ``max_fit_residual_px``, an arc covering less than ``min_arc_fraction`` of the
   ellipse, or a wrong polarity (beads are darker than their surroundings in fluoroscopy:
   ``polarity="dark"``), or too little contrast.
4. **Centres.** ``refine="gaussian"`` (the default) fits each accepted bead's window
   (about 3 edge radii) with a plane minus a Gaussian blob by a batched, Huber-weighted
   Levenberg-Marquardt (:func:`fit_gaussian_blobs`) -- which also measures its contrast and
   checks its polarity; ``refine="ellipse"`` keeps the ellipse centre; ``refine="centroid"``
   takes the darkness-weighted centroid inside the ellipse over a plane fitted to a ring
   around it. Measured on synthetic frames with known bead centres (5 px beads, default
   noise, area-sampled, see :mod:`recon.synth_markers`): median error 0.02-0.03 px
   (Gaussian), 0.03-0.045 px (ellipse), 0.06-0.07 px (centroid, biased by the display's
   edge-enhancement halo); beads on bone edges or saturated by dark bone: 0.3-0.9 px.
5. **Merging.** Detections of the two passes closer than ``merge_distance_px`` are one
   bead (the plain pass wins).

A bead crossed by a strong bone edge can join that edge's component; the component then
fails the fit. A last pass (``blob_pass``) looks for such beads: round dark blobs of the
beads' size (difference of Gaussians whose Hessian is round: blobs, not bone ridges) away
from the beads found, fitted by the same Gaussian model (with the beads' width fixed when
the free width absorbs the edge) and accepted when their amplitude is at least 0.55 of
the median bead's and the fit residual below 0.3 of the amplitude.

Pixels: origin top-left, ``(col, row)`` = ``(x, y)``, pixel centres at integers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from scipy.spatial import cKDTree

from .features import gaussian_canny, normalise_image

__all__ = [
    "BeadDetectionSettings", "BeadDetections", "Ellipse", "BeadDetectionError", "TooFewBeadsError",
    "detect_beads", "fit_ellipse", "fit_ellipses", "fit_gaussian_blobs", "ellipse_residuals", "subpixel_edge_points", "enhance_contrast",
    "expected_bead_radius_px",
]


class BeadDetectionError(ValueError):
    """A bead image or setting that cannot be used; the message says what was found."""


class TooFewBeadsError(BeadDetectionError):
    """Fewer beads were found than the caller needs."""


# ---------------------------------------------------------------------------------------------
# Settings and results
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class BeadDetectionSettings:
    """Parameters of :func:`detect_beads` (pixels; thresholds in 8-bit units).

    ``min_semi_axis_px`` / ``max_semi_axis_px`` bound both semi-axes of an accepted
    ellipse; :meth:`for_radius` sets them (and the blob scale) around an expected bead
    radius in pixels.
    """

    sigma_px: float = 0.8
    low: float = 15.0
    high: float = 45.0
    min_semi_axis_px: float = 1.0
    max_semi_axis_px: float = 12.0
    max_axis_ratio: float = 1.6
    max_fit_residual_px: float = 0.35
    min_points: int = 6
    min_arc_fraction: float = 0.6
    polarity: str = "dark"
    min_contrast: float = 6.0
    enhance: bool = True
    clahe_clip_limit: float = 3.0
    clahe_tile_px: int = 64
    blob_pass: bool = True
    blob_radius_px: float | None = None
    refine: str = "gaussian"
    merge_distance_px: float = 2.0

    def __post_init__(self):
        for name in ("sigma_px", "low", "high", "min_semi_axis_px", "max_semi_axis_px", "max_fit_residual_px",
                     "min_contrast", "clahe_clip_limit", "merge_distance_px"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v >= 0):
                raise BeadDetectionError(f"BeadDetectionSettings.{name} must be a finite number >= 0, got {v!r}")
        if not self.low <= self.high:
            raise BeadDetectionError(f"Canny thresholds need low <= high, got {self.low} and {self.high}")
        if not 0 < self.min_semi_axis_px < self.max_semi_axis_px:
            raise BeadDetectionError("need 0 < min_semi_axis_px < max_semi_axis_px, got "
                                     f"{self.min_semi_axis_px} and {self.max_semi_axis_px}")
        if self.max_axis_ratio < 1:
            raise BeadDetectionError(f"max_axis_ratio must be >= 1, got {self.max_axis_ratio}")
        if int(self.min_points) < 5:
            raise BeadDetectionError(f"an ellipse needs at least 5 edge points: min_points >= 5, got {self.min_points}")
        if self.polarity not in ("dark", "bright", "any"):
            raise BeadDetectionError(f"polarity must be 'dark', 'bright' or 'any', got {self.polarity!r}")
        if self.refine not in ("gaussian", "centroid", "ellipse"):
            raise BeadDetectionError(f"refine must be 'gaussian', 'centroid' or 'ellipse', got {self.refine!r}")
        if int(self.clahe_tile_px) < 8:
            raise BeadDetectionError(f"clahe_tile_px must be at least 8, got {self.clahe_tile_px}")

    @classmethod
    def for_radius(cls, radius_px: float, **kwargs) -> "BeadDetectionSettings":
        """Settings for beads of about ``radius_px`` (their image radius): semi-axes accepted
        within ``[0.35, 1.8] x radius + 1`` (at least 0.8 px): a bead over a bright background shows
        only its thick middle -- and the blob pass at that radius."""
        r = float(radius_px)
        if not (math.isfinite(r) and r > 0):
            raise BeadDetectionError(f"the expected bead radius must be a positive number of pixels, got {radius_px!r}")
        base = dict(min_semi_axis_px=max(0.8, 0.35 * r), max_semi_axis_px=max(2.5, 1.8 * r + 1.0), blob_radius_px=r)
        base.update(kwargs)
        return cls(**base)


@dataclass(frozen=True)
class Ellipse:
    """An ellipse: centre ``(x, y)`` px, semi-axes ``a >= b`` px, angle of the major axis (rad,
    from +x towards +y), and the conic ``A x^2 + B xy + C y^2 + D x + E y + F = 0``."""

    centre: tuple
    a: float
    b: float
    angle_rad: float
    conic: tuple


@dataclass(frozen=True, eq=False)
class BeadDetections:
    """Detected beads of one image (N of them), arrays aligned.

    ``centres_px`` (N, 2) sub-pixel centres ``(col, row)``; ``ellipse_centres_px`` the
    ellipse-fit centres; ``semi_axes_px`` (N, 2) ``(a, b)``; ``angles_rad`` (N,);
    ``residual_px`` (N,) RMS distance of the edge points to the ellipse; ``contrast`` (N,)
    background minus inside level (8-bit units, positive for dark beads); ``source`` (N,)
    ``"plain"``, ``"enhanced"`` or ``"blob"``; ``rejected`` counts why components failed.
    """

    centres_px: np.ndarray
    sigma_px: np.ndarray
    ellipse_centres_px: np.ndarray
    semi_axes_px: np.ndarray
    angles_rad: np.ndarray
    residual_px: np.ndarray
    contrast: np.ndarray
    source: np.ndarray
    image_shape: tuple
    rejected: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(len(self.centres_px))

    @property
    def mean_radius_px(self) -> float:
        return float(np.sqrt(self.semi_axes_px[:, 0] * self.semi_axes_px[:, 1]).mean()) if len(self) else float("nan")

    def subset(self, keep) -> "BeadDetections":
        keep = np.asarray(keep)
        return replace(self, centres_px=self.centres_px[keep], sigma_px=self.sigma_px[keep], ellipse_centres_px=self.ellipse_centres_px[keep],
                       semi_axes_px=self.semi_axes_px[keep], angles_rad=self.angles_rad[keep],
                       residual_px=self.residual_px[keep], contrast=self.contrast[keep], source=self.source[keep])

    def summary(self) -> str:
        by = {s: int(np.sum(self.source == s)) for s in ("plain", "enhanced", "blob")}
        found = ", ".join(f"{n} {s}" for s, n in by.items() if n)
        rej = ", ".join(f"{n} {k}" for k, n in sorted(self.rejected.items()) if n)
        return (f"{len(self)} bead(s) found ({found or 'none'}); mean radius {self.mean_radius_px:.2f} px"
                + (f"; rejected edge components: {rej}" if rej else ""))

    def require(self, n: int, what: str = "") -> "BeadDetections":
        """``self`` if at least ``n`` beads were found, else :class:`TooFewBeadsError`."""
        if len(self) < n:
            raise TooFewBeadsError(f"{what + ': ' if what else ''}found {len(self)} bead(s), need at least {n}. "
                                   + self.summary())
        return self


# ---------------------------------------------------------------------------------------------
# Ellipse fitting
# ---------------------------------------------------------------------------------------------
def fit_ellipse(points) -> Ellipse | None:
    """Direct least-squares ellipse through (N >= 5, 2) points, or None if no ellipse fits.

    Halir & Flusser's stable version of Fitzgibbon's ellipse-specific fit, on coordinates
    centred on the mean and scaled to unit RMS radius (then mapped back).
    """
    p = np.asarray(points, dtype=float).reshape(-1, 2)
    if len(p) < 5 or not np.all(np.isfinite(p)):
        return None
    fits = fit_ellipses(p, np.array([0, len(p)]))
    return fits[0]


def fit_ellipses(points: np.ndarray, bounds: np.ndarray) -> list:
    """:func:`fit_ellipse` for many point sets at once: ``points[bounds[k]:bounds[k + 1]]`` is set
    ``k``; returns one :class:`Ellipse` or None per set (vectorised over the sets)."""
    p = np.asarray(points, float).reshape(-1, 2)
    bounds = np.asarray(bounds, int)
    k = len(bounds) - 1
    counts = np.diff(bounds)
    out: list = [None] * k
    valid = counts >= 5
    if k == 0 or not valid.any():
        return out
    starts = bounds[:-1]
    seg = np.repeat(np.arange(k), counts)
    sums = np.add.reduceat(p, starts, axis=0) if len(p) else np.zeros((k, 2))
    mean = sums / np.maximum(counts, 1)[:, None]
    q = p - mean[seg]
    r2 = np.add.reduceat(np.sum(q * q, axis=1), starts) / np.maximum(counts, 1)
    scale = np.sqrt(np.maximum(r2, 1e-300))
    q = q / scale[seg, None]
    x, y = q[:, 0], q[:, 1]
    d1 = np.stack([x * x, x * y, y * y], axis=1)
    d2 = np.stack([x, y, np.ones_like(x)], axis=1)
    s1 = np.add.reduceat(d1[:, :, None] * d1[:, None, :], starts, axis=0)
    s2 = np.add.reduceat(d1[:, :, None] * d2[:, None, :], starts, axis=0)
    s3 = np.add.reduceat(d2[:, :, None] * d2[:, None, :], starts, axis=0)
    det3 = np.linalg.det(s3)
    ok = valid & (np.abs(det3) > 1e-12) & (scale > 1e-12)
    s3 = np.where(ok[:, None, None], s3, np.eye(3))
    t = -np.linalg.solve(s3, np.transpose(s2, (0, 2, 1)))
    m = s1 + np.matmul(s2, t)
    m = np.stack([m[:, 2] / 2.0, -m[:, 1], m[:, 0] / 2.0], axis=1)
    m = np.where(np.all(np.isfinite(m), axis=(1, 2))[:, None, None], m, np.eye(3))
    _, v = np.linalg.eig(m)
    v = np.real(v)
    cond = 4 * v[:, 0, :] * v[:, 2, :] - v[:, 1, :] ** 2  # (k, 3) per eigenvector
    has = cond > 0
    ok &= has.any(axis=1)
    pick = np.argmax(has, axis=1)
    a1 = v[np.arange(k), :, pick]  # (k, 3)
    a2 = np.matmul(t, a1[:, :, None])[:, :, 0]
    A, B, C = a1[:, 0], a1[:, 1], a1[:, 2]
    D, E, F = a2[:, 0], a2[:, 1], a2[:, 2]
    mx, my, sc = mean[:, 0], mean[:, 1], scale
    A2, B2, C2 = A / sc**2, B / sc**2, C / sc**2
    D2 = D / sc - 2 * A2 * mx - B2 * my
    E2 = E / sc - 2 * C2 * my - B2 * mx
    F2 = F + A2 * mx * mx + B2 * mx * my + C2 * my * my - (D / sc) * mx - (E / sc) * my
    for i in np.nonzero(ok)[0]:
        out[i] = _conic_to_ellipse((A2[i], B2[i], C2[i], D2[i], E2[i], F2[i]))
    return out


def _conic_to_ellipse(conic) -> Ellipse | None:
    A, B, C, D, E, F = (float(c) for c in conic)
    den = B * B - 4 * A * C
    if not den < 0:
        return None
    x0 = (2 * C * D - B * E) / den
    y0 = (2 * A * E - B * D) / den
    f0 = A * x0 * x0 + B * x0 * y0 + C * y0 * y0 + D * x0 + E * y0 + F  # the conic at the centre
    # eigenvalues of [[A, B/2], [B/2, C]] in closed form
    half_tr, half_diff = 0.5 * (A + C), 0.5 * (A - C)
    rad = math.hypot(half_diff, 0.5 * B)
    ev = np.array([half_tr - rad, half_tr + rad])
    if f0 == 0 or np.any(-f0 / ev <= 0):
        return None
    axes = np.sqrt(-f0 / ev)  # semi-axis along each eigenvector
    i_major = int(np.argmax(axes))
    lam = ev[i_major]
    # eigenvector of lam: (lam - C, B/2); for B = 0 an axis
    vx, vy = lam - C, 0.5 * B
    if abs(vx) + abs(vy) < 1e-12 * (abs(A) + abs(C) + 1e-300):
        vx, vy = (1.0, 0.0) if abs(lam - A) <= abs(lam - C) else (0.0, 1.0)
    angle = math.atan2(vy, vx)
    return Ellipse((x0, y0), float(axes.max()), float(axes.min()), angle, (A, B, C, D, E, F))


def ellipse_residuals(ellipse: Ellipse, points) -> np.ndarray:
    """Approximate geometric distance (px) of points to the ellipse (Sampson distance)."""
    p = np.asarray(points, float).reshape(-1, 2)
    A, B, C, D, E, F = ellipse.conic
    x, y = p[:, 0], p[:, 1]
    f = A * x * x + B * x * y + C * y * y + D * x + E * y + F
    gx = 2 * A * x + B * y + D
    gy = B * x + 2 * C * y + E
    g = np.sqrt(gx * gx + gy * gy)
    return np.abs(f) / np.maximum(g, 1e-12)


def _arc_fraction(ellipse: Ellipse, points) -> float:
    """Fraction of 16 angular sectors (about the ellipse centre) holding at least one point."""
    p = np.asarray(points, float) - np.asarray(ellipse.centre)
    ang = np.arctan2(p[:, 1], p[:, 0])
    sectors = np.floor((ang + np.pi) / (2 * np.pi) * 16).astype(int) % 16
    return np.count_nonzero(np.bincount(sectors, minlength=16)) / 16.0


# ---------------------------------------------------------------------------------------------
# Image preparation
# ---------------------------------------------------------------------------------------------
def enhance_contrast(image, *, clip_limit: float = 3.0, tile_px: int = 64) -> np.ndarray:
    """CLAHE of the image (normalised to 8 bits), ``uint8``: raises the local contrast of dark
    regions so that beads seen through bone give edges (Zhang's image enhancement)."""
    u8 = np.rint(normalise_image(np.asarray(image)) * 255.0).astype(np.uint8)
    h, w = u8.shape
    tiles = (max(1, int(round(w / tile_px))), max(1, int(round(h / tile_px))))
    clahe = cv2.createCLAHE(clipLimit=float(clip_limit), tileGridSize=tiles)
    return clahe.apply(u8)


def _smoothed_255(image, sigma_px: float) -> np.ndarray:
    img = normalise_image(np.asarray(image)) * np.float32(255.0)
    if sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), float(sigma_px), borderType=cv2.BORDER_REFLECT_101)
    return np.ascontiguousarray(img, dtype=np.float32)


def subpixel_edge_points(edges: np.ndarray, smoothed255: np.ndarray, rows=None, cols=None):
    """Sub-pixel positions ``(N, 2)`` (col, row) and unit gradients ``(N, 2)`` of edge pixels.

    Each pixel moves along its gradient direction to the vertex of the parabola through the
    gradient magnitude at offsets -1, 0, +1 px (bilinear samples; the shift is clipped to
    +/- 0.5 px). ``rows``/``cols`` select the pixels (default: all of ``edges``).
    """
    if rows is None:
        rows, cols = np.nonzero(edges)
    gx = cv2.Sobel(smoothed255, cv2.CV_32F, 1, 0, ksize=3, borderType=cv2.BORDER_REPLICATE)
    gy = cv2.Sobel(smoothed255, cv2.CV_32F, 0, 1, ksize=3, borderType=cv2.BORDER_REPLICATE)
    mag = np.sqrt(gx * gx + gy * gy)
    return _subpixel(rows, cols, gx, gy, mag)


def _bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    h, w = img.shape
    x = np.clip(x, 0, w - 1.000001)
    y = np.clip(y, 0, h - 1.000001)
    x0 = np.floor(x).astype(int)
    y0 = np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    v00 = img[y0, x0]
    v01 = img[y0, x0 + 1]
    v10 = img[y0 + 1, x0]
    v11 = img[y0 + 1, x0 + 1]
    return (v00 * (1 - fx) + v01 * fx) * (1 - fy) + (v10 * (1 - fx) + v11 * fx) * fy


def _subpixel(rows, cols, gx, gy, mag):
    rows = np.asarray(rows)
    cols = np.asarray(cols)
    g = np.stack([gx[rows, cols], gy[rows, cols]], axis=1).astype(float)
    n = np.linalg.norm(g, axis=1, keepdims=True)
    u = g / np.maximum(n, 1e-12)
    x, y = cols.astype(float), rows.astype(float)
    m0 = mag[rows, cols].astype(float)
    mp = _bilinear(mag, x + u[:, 0], y + u[:, 1])
    mm = _bilinear(mag, x - u[:, 0], y - u[:, 1])
    den = mp - 2 * m0 + mm
    with np.errstate(divide="ignore", invalid="ignore"):
        shift = np.where(den < 0, 0.5 * (mm - mp) / den, 0.0)
    shift = np.clip(np.nan_to_num(shift), -0.5, 0.5)
    pts = np.stack([x + shift * u[:, 0], y + shift * u[:, 1]], axis=1)
    return pts, u


# ---------------------------------------------------------------------------------------------
# Detection
# ---------------------------------------------------------------------------------------------
@dataclass
class _Candidate:
    ellipse: Ellipse
    residual: float
    source: str


def _components(edges: np.ndarray, s: "BeadDetectionSettings", rejected: dict):
    """Pixel lists (rows, cols) of the 8-connected edge components whose size and bounding box can
    be a bead's (a ring of semi-axes within the settings' range)."""
    n, labels, stats, _ = cv2.connectedComponentsWithStats(edges.view(np.uint8), connectivity=8)
    if n <= 1:
        return []
    area = stats[1:, cv2.CC_STAT_AREA]
    bw = stats[1:, cv2.CC_STAT_WIDTH]
    bh = stats[1:, cv2.CC_STAT_HEIGHT]
    lo, hi = 2.0 * s.min_semi_axis_px - 2.0, 2.0 * s.max_semi_axis_px + 3.0
    max_points = int(4 * math.pi * s.max_semi_axis_px + 16)
    ok = ((area >= int(s.min_points)) & (area <= max_points) & (np.minimum(bw, bh) >= lo) & (np.maximum(bw, bh) <= hi)
          & (np.maximum(bw, bh) <= s.max_axis_ratio * np.minimum(bw, bh) + 2.0))
    rejected["size"] = rejected.get("size", 0) + int((~ok).sum())
    keep = np.nonzero(ok)[0] + 1
    if len(keep) == 0:
        return []
    lut = np.zeros(n, bool)
    lut[keep] = True
    rows, cols = np.nonzero(lut[labels])
    lab = labels[rows, cols]
    order = np.argsort(lab, kind="stable")
    rows, cols, lab = rows[order], cols[order], lab[order]
    starts = np.searchsorted(lab, keep)
    ends = np.searchsorted(lab, keep, side="right")
    return [(rows[a:b], cols[a:b]) for a, b in zip(starts, ends)]


def _check_ellipse(e: Ellipse | None, pts: np.ndarray, s: BeadDetectionSettings, rejected: dict):
    if e is None:
        rejected["no ellipse"] = rejected.get("no ellipse", 0) + 1
        return None
    if not (s.min_semi_axis_px <= e.b and e.a <= s.max_semi_axis_px):
        rejected["size"] = rejected.get("size", 0) + 1
        return None
    if e.a > s.max_axis_ratio * e.b:
        rejected["elongated"] = rejected.get("elongated", 0) + 1
        return None
    res = float(np.sqrt(np.mean(ellipse_residuals(e, pts) ** 2)))
    if res > s.max_fit_residual_px:
        rejected["fit residual"] = rejected.get("fit residual", 0) + 1
        return None
    if _arc_fraction(e, pts) < s.min_arc_fraction:
        rejected["partial arc"] = rejected.get("partial arc", 0) + 1
        return None
    return res


def _ring_and_inside(shape, centre, a, b, angle, ring: tuple[float, float]):
    """Pixel indices (rows, cols, normalised radius) in a box around an ellipse, in elliptic radius."""
    h, w = shape
    cx, cy = centre
    reach = a * ring[1] + 1.5
    x0, x1 = max(int(math.floor(cx - reach)), 0), min(int(math.ceil(cx + reach)), w - 1)
    y0, y1 = max(int(math.floor(cy - reach)), 0), min(int(math.ceil(cy + reach)), h - 1)
    if x1 < x0 or y1 < y0:
        return None
    yy, xx = np.mgrid[y0:y1 + 1, x0:x1 + 1]
    dx, dy = xx - cx, yy - cy
    c, s_ = math.cos(angle), math.sin(angle)
    u = (dx * c + dy * s_) / a
    v = (-dx * s_ + dy * c) / b
    rho = np.sqrt(u * u + v * v)
    return yy, xx, rho


def _plane_background(img, yy, xx, rho, ring):
    sel = (rho >= ring[0]) & (rho <= ring[1])
    if sel.sum() < 6:
        return None
    X = np.stack([np.ones(sel.sum()), xx[sel], yy[sel]], axis=1).astype(float)
    z = img[yy[sel], xx[sel]].astype(float)
    # robust: two passes dropping the worst 20 %
    coef, *_ = np.linalg.lstsq(X, z, rcond=None)
    r = np.abs(X @ coef - z)
    keep = r <= np.percentile(r, 80) + 1e-9
    if keep.sum() >= 4:
        coef, *_ = np.linalg.lstsq(X[keep], z[keep], rcond=None)
    return coef


def _measure(img: np.ndarray, e: Ellipse, polarity: str, refine: str):
    """``(centre, contrast)`` of a bead: the contrast (background minus inside, 8-bit units,
    sign per polarity) and the refined centre."""
    ring = (1.6, 2.6)
    centre = np.array(e.centre, float)
    a, b = max(e.a, 1.0), max(e.b, 1.0)
    contrast = None
    for it in range(3):
        got = _ring_and_inside(img.shape, centre, a, b, e.angle_rad, ring)
        if got is None:
            return None, None
        yy, xx, rho = got
        coef = _plane_background(img, yy, xx, rho, ring)
        if coef is None:
            return None, None
        bg = coef[0] + coef[1] * xx + coef[2] * yy
        inside = rho <= 1.3
        if inside.sum() < 3:
            return None, None
        diff = bg[inside] - img[yy[inside], xx[inside]]
        core = rho[inside] <= 0.7
        if polarity == "bright":
            diff = -diff
        elif polarity == "any" and it == 0 and np.mean(diff[core] if core.any() else diff) < 0:
            polarity = "bright"
            diff = -diff
        contrast = float(np.mean(diff[core])) if core.any() else float(np.mean(diff))
        if refine != "centroid":
            break
        wgt = np.clip(diff, 0.0, None)
        total = wgt.sum()
        if not total > 0:
            break
        new = np.array([(wgt * xx[inside]).sum() / total, (wgt * yy[inside]).sum() / total])
        if np.linalg.norm(new - np.array(e.centre)) > 0.75 * b + 0.5:  # ran off: keep the ellipse centre
            new = np.array(e.centre, float)
            centre = new
            break
        done = np.linalg.norm(new - centre) < 1e-3
        centre = new
        if done:
            break
    return centre, contrast


def _fit_components(edges, gxyz, s: BeadDetectionSettings, source: str, rejected: dict):
    gx, gy, mag = gxyz
    comps = _components(edges, s, rejected)
    if not comps:
        return []
    rows = np.concatenate([c[0] for c in comps])
    cols = np.concatenate([c[1] for c in comps])
    pts_all, _ = _subpixel(rows, cols, gx, gy, mag)
    bounds = np.cumsum([0] + [len(c[0]) for c in comps])
    out = []
    for k, e in enumerate(fit_ellipses(pts_all, bounds)):
        pts = pts_all[bounds[k]:bounds[k + 1]]
        res = _check_ellipse(e, pts, s, rejected)
        if res is None:
            continue
        out.append(_Candidate(e, res, source))
    return out


def _gradients(smoothed):
    gx = cv2.Sobel(smoothed, cv2.CV_32F, 1, 0, ksize=3, borderType=cv2.BORDER_REPLICATE)
    gy = cv2.Sobel(smoothed, cv2.CV_32F, 0, 1, ksize=3, borderType=cv2.BORDER_REPLICATE)
    return gx, gy, np.sqrt(gx * gx + gy * gy)


def _blob_candidates(smoothed255: np.ndarray, radius: float, polarity: str, min_contrast: float) -> np.ndarray:
    """Local extrema of a difference of Gaussians tuned to blobs of ``radius`` px whose Hessian is
    round (two eigenvalues of the blob's sign, the smaller at least 0.3 of the larger: blobs,
    not the ridges and steps of bone edges): (M, 2) (col, row)."""
    s1 = max(radius / math.sqrt(2.0), 0.7)
    g1 = cv2.GaussianBlur(smoothed255, (0, 0), s1, borderType=cv2.BORDER_REFLECT_101)
    g2 = cv2.GaussianBlur(smoothed255, (0, 0), 1.6 * s1, borderType=cv2.BORDER_REFLECT_101)
    dog = g2 - g1  # positive at dark blobs
    if polarity == "bright":
        dog = -dog
    elif polarity == "any":
        dog = np.abs(dog)
    k = 2 * int(math.ceil(radius)) + 1
    peak = cv2.dilate(dog, np.ones((k, k), np.uint8))
    rows, cols = np.nonzero((dog >= peak) & (dog > 0.25 * min_contrast))
    if len(rows) == 0:
        return np.zeros((0, 2))
    hxx = cv2.Sobel(g1, cv2.CV_32F, 2, 0, ksize=3)[rows, cols]
    hyy = cv2.Sobel(g1, cv2.CV_32F, 0, 2, ksize=3)[rows, cols]
    hxy = cv2.Sobel(g1, cv2.CV_32F, 1, 1, ksize=3)[rows, cols]
    tr, disc = hxx + hyy, np.sqrt(np.maximum((hxx - hyy) ** 2 + 4 * hxy * hxy, 0.0))
    l1, l2 = 0.5 * (tr + disc), 0.5 * (tr - disc)
    sign = -1.0 if polarity == "bright" else 1.0  # a dark blob is a minimum: positive curvature
    if polarity == "any":
        ok = (np.sign(l1) == np.sign(l2)) & (np.minimum(np.abs(l1), np.abs(l2)) >= 0.3 * np.maximum(np.abs(l1), np.abs(l2)))
    else:
        a1, a2 = sign * l1, sign * l2
        ok = (np.minimum(a1, a2) > 0) & (np.minimum(a1, a2) >= 0.3 * np.maximum(a1, a2))
    return np.stack([cols[ok], rows[ok]], axis=1).astype(float)


def fit_gaussian_blobs(image255: np.ndarray, centres, sigma_px, *, half_px: int = 6, polarity: str = "dark",
                       iterations: int = 15, huber: float = 1.345, fit_sigma: bool = True):
    """Sub-pixel centres of blobs by a batched robust least-squares fit, per blob, of
    ``plane(x) -/+ A exp(-|x - c|^2 / (2 s^2))`` to the ``(2 half + 1)^2`` window around each
    start (Levenberg-Marquardt on all blobs at once, Huber-weighted residuals so that a bone
    edge crossing the window weighs less).

    Returns ``(centres (K, 2), amplitude (K,), sigma (K,), rms (K,), ok (K,))``; ``ok`` is False
    for windows leaving the image or fits that diverged. ``sigma_px`` is the start (scalar or
    per blob); ``fit_sigma=False`` keeps it fixed.
    """
    img = np.asarray(image255, np.float64)
    h, w = img.shape
    c0 = np.asarray(centres, float).reshape(-1, 2)
    k = len(c0)
    if k == 0:
        z = np.zeros(0)
        return np.zeros((0, 2)), z, z, z, np.zeros(0, bool)
    hp = int(half_px)
    ui = np.rint(c0[:, 0]).astype(int)
    vi = np.rint(c0[:, 1]).astype(int)
    inside = (ui - hp >= 0) & (vi - hp >= 0) & (ui + hp < w) & (vi + hp < h)
    uc, vc = np.clip(ui, hp, w - 1 - hp), np.clip(vi, hp, h - 1 - hp)
    off = np.arange(-hp, hp + 1)
    dy, dx = np.meshgrid(off, off, indexing="ij")
    dx, dy = dx.ravel().astype(float), dy.ravel().astype(float)
    xx = uc[:, None] + dx[None, :]
    yy = vc[:, None] + dy[None, :]
    z = img[yy.astype(int), xx.astype(int)]
    sgn = 1.0 if polarity == "bright" else -1.0
    if polarity == "any":
        centre_val = img[np.clip(vi, 0, h - 1), np.clip(ui, 0, w - 1)]
        sgn = np.where(centre_val > np.median(z, axis=1), 1.0, -1.0)
    sgn = np.broadcast_to(np.asarray(sgn, float), (k,))
    # parameters: cx, cy, A, b0, bx, by, s
    theta = np.zeros((k, 7))
    theta[:, 0], theta[:, 1] = c0[:, 0], c0[:, 1]
    theta[:, 3] = np.median(z, axis=1)
    theta[:, 2] = np.abs(z - theta[:, 3:4]).max(axis=1)
    theta[:, 6] = np.broadcast_to(np.asarray(sigma_px, float), (k,))

    def evaluate(th):
        ddx = xx - th[:, 0:1]
        ddy = yy - th[:, 1:2]
        s2 = th[:, 6:7] ** 2
        r2 = ddx * ddx + ddy * ddy
        g = np.exp(-0.5 * r2 / s2)
        amp = sgn[:, None] * th[:, 2:3]
        m = th[:, 3:4] + th[:, 4:5] * (xx - uc[:, None]) + th[:, 5:6] * (yy - vc[:, None]) + amp * g
        return m - z, g, ddx, ddy, r2, s2, amp

    def weights(res):
        scale = 1.4826 * np.median(np.abs(res), axis=1, keepdims=True) + 1e-6
        a = np.abs(res) / scale
        return np.where(a <= huber, 1.0, huber / np.maximum(a, 1e-12))

    lam = np.full(k, 1e-3)
    res, g, ddx, ddy, r2, s2, amp = evaluate(theta)
    wts = weights(res)
    cost = np.sum(wts * res * res, axis=1)
    for _ in range(int(iterations)):
        jac = np.empty(res.shape + (7,))
        jac[..., 0] = amp * g * ddx / s2
        jac[..., 1] = amp * g * ddy / s2
        jac[..., 2] = sgn[:, None] * g
        jac[..., 3] = 1.0
        jac[..., 4] = xx - uc[:, None]
        jac[..., 5] = yy - vc[:, None]
        jac[..., 6] = amp * g * r2 / (s2 * theta[:, 6:7])
        if not fit_sigma:
            jac = jac[..., :6]
        jw = jac * wts[..., None]
        jtj = np.matmul(jw.transpose(0, 2, 1), jac)
        jtr = np.matmul(jw.transpose(0, 2, 1), res[..., None])[..., 0]
        diag = np.einsum("kii->ki", jtj)
        npar = jtj.shape[-1]
        a = jtj + (lam[:, None] * (diag + 1e-9))[:, :, None] * np.eye(npar)[None]
        try:
            step = -np.linalg.solve(a, jtr[..., None])[..., 0]
        except np.linalg.LinAlgError:
            break
        if not fit_sigma:
            step = np.concatenate([step, np.zeros((k, 1))], axis=1)
        trial = theta + step
        trial[:, 6] = np.clip(trial[:, 6], 0.3, 3.0 * hp)
        res_t, g_t, ddx_t, ddy_t, r2_t, s2_t, amp_t = evaluate(trial)
        cost_t = np.sum(wts * res_t * res_t, axis=1)
        better = cost_t < cost
        theta = np.where(better[:, None], trial, theta)
        lam = np.where(better, lam * 0.3, lam * 10.0)
        res = np.where(better[:, None], res_t, res)
        g = np.where(better[:, None], g_t, g)
        ddx = np.where(better[:, None], ddx_t, ddx)
        ddy = np.where(better[:, None], ddy_t, ddy)
        r2 = np.where(better[:, None], r2_t, r2)
        s2 = np.where(better[:, None], s2_t, s2)
        amp = np.where(better[:, None], amp_t, amp)
        wts = weights(res)
        cost = np.sum(wts * res * res, axis=1)
        if np.all(np.abs(step[:, :2]).max(axis=1) < 1e-4):
            break
    rms = np.sqrt(np.mean(res * res, axis=1))
    ok = inside & np.all(np.isfinite(theta), axis=1) & (theta[:, 2] > 0)
    return theta[:, :2].copy(), theta[:, 2].copy(), np.abs(theta[:, 6]), rms, ok


def detect_beads(image, settings: BeadDetectionSettings | None = None, *, ignore_mask=None,
                 expected_radius_px: float | None = None) -> BeadDetections:
    """Beads in an ``(H, W)`` image (any dtype, see :mod:`recon.features`); see the module notes.

    ``expected_radius_px`` (the beads' image radius) tunes the size limits
    (:meth:`BeadDetectionSettings.for_radius`) unless ``settings`` is given. ``ignore_mask``
    (``True`` = ignore) drops beads centred there.
    """
    img = np.asarray(image)
    if img.ndim != 2 or min(img.shape) < 8:
        raise BeadDetectionError(f"expected a 2-D image of at least 8x8 pixels, got shape {img.shape}")
    if settings is None:
        settings = (BeadDetectionSettings.for_radius(expected_radius_px) if expected_radius_px is not None
                    else BeadDetectionSettings())
    s = settings
    rejected: dict = {}
    raw255 = normalise_image(img) * np.float32(255.0)
    smoothed = _smoothed_255(img, s.sigma_px)
    g_plain = _gradients(smoothed)
    edges = gaussian_canny(img, sigma_px=s.sigma_px, low=s.low, high=s.high)
    candidates = _fit_components(edges, g_plain, s, "plain", rejected)
    enhanced255 = g_enh = None
    if s.enhance:
        enh = enhance_contrast(img, clip_limit=s.clahe_clip_limit, tile_px=s.clahe_tile_px)
        enhanced255 = _smoothed_255(enh, s.sigma_px)
        g_enh = _gradients(enhanced255)
        e_edges = gaussian_canny(enh, sigma_px=s.sigma_px, low=s.low, high=s.high)
        candidates += _fit_components(e_edges, g_enh, s, "enhanced", rejected)

    accepted = []
    if s.refine == "gaussian":
        # contrast and polarity from a Gaussian blob fit on the plain image (which also centres it)
        merged = _merge([[c, np.array(c.ellipse.centre, float)] for c in candidates], s.merge_distance_px)
        typical = _typical_radius(merged, s)
        half = int(math.ceil(3.0 * max(typical, 1.0))) + 1
        if merged:
            start = np.array([m[1] for m in merged])
            ctr, amp, sig, _, ok = fit_gaussian_blobs(raw255, start, typical, half_px=half, polarity=s.polarity)
            moved = np.linalg.norm(ctr - start, axis=1)
            for (c, c0), cc, am, sg, good, mv in zip(merged, ctr, amp, sig, ok, moved):
                if not good:
                    rejected["outside"] = rejected.get("outside", 0) + 1
                elif am < s.min_contrast:
                    rejected["polarity/contrast"] = rejected.get("polarity/contrast", 0) + 1
                elif mv < 0.5 * max(typical, 1.0) + 0.25:
                    accepted.append([c, cc, float(am), float(sg), float(am)])
                else:  # the blob fit wandered off (a neighbour's edge): keep the ellipse centre
                    accepted.append([c, c0, float(am), np.nan, np.nan])
    else:
        for c in candidates:
            centre, contrast = _measure(raw255, c.ellipse, s.polarity, s.refine)
            if centre is None:
                rejected["outside"] = rejected.get("outside", 0) + 1
                continue
            if contrast < s.min_contrast:
                rejected["polarity/contrast"] = rejected.get("polarity/contrast", 0) + 1
                continue
            accepted.append([c, centre, contrast, np.nan, np.nan])
        accepted = _merge(accepted, s.merge_distance_px)
        typical = _typical_radius(accepted, s)
        half = int(math.ceil(3.0 * max(typical, 1.0))) + 1
    fitted = np.array([a[3] for a in accepted], float)
    fitted = fitted[np.isfinite(fitted)]
    sigma_ref = float(np.median(fitted)) if len(fitted) >= 3 else None

    if s.blob_pass:
        accepted += _blob_pass(raw255, smoothed, accepted, s, rejected, typical, half, sigma_ref)

    if ignore_mask is not None:
        m = np.asarray(ignore_mask, bool)
        if m.shape != img.shape:
            raise BeadDetectionError(f"ignore mask shape {m.shape} does not match the image {img.shape}")
        keep = []
        for item in accepted:
            c = np.clip(np.rint(item[1]).astype(int), 0, [img.shape[1] - 1, img.shape[0] - 1])
            keep.append(not m[c[1], c[0]])
        accepted = [a for a, k in zip(accepted, keep) if k]
        rejected["ignored"] = int(len(keep) - sum(keep))

    # order: row-major by position (top to bottom, then left to right) for readable output
    if accepted:
        order = np.lexsort((np.array([a[1][0] for a in accepted]), np.array([a[1][1] for a in accepted])))
        accepted = [accepted[i] for i in order]
    n = len(accepted)
    return BeadDetections(
        centres_px=np.array([a[1] for a in accepted], float).reshape(n, 2),
        sigma_px=np.array([a[3] for a in accepted], float),
        ellipse_centres_px=np.array([a[0].ellipse.centre for a in accepted], float).reshape(n, 2),
        semi_axes_px=np.array([[a[0].ellipse.a, a[0].ellipse.b] for a in accepted], float).reshape(n, 2),
        angles_rad=np.array([a[0].ellipse.angle_rad for a in accepted], float),
        residual_px=np.array([a[0].residual for a in accepted], float),
        contrast=np.array([a[2] for a in accepted], float),
        source=np.array([a[0].source for a in accepted], dtype=object),
        image_shape=tuple(img.shape),
        rejected=rejected,
    )


def _typical_radius(items, s: "BeadDetectionSettings") -> float:
    if items:
        return float(np.median([math.sqrt(it[0].ellipse.a * it[0].ellipse.b) for it in items]))
    return float(s.blob_radius_px or 0.5 * (s.min_semi_axis_px + s.max_semi_axis_px))


def _blob_pass(raw255, smoothed, accepted, s: "BeadDetectionSettings", rejected: dict, typical: float, half: int,
               sigma_ref: float | None) -> list:
    """Beads the edge passes missed -- typically beads on a strong bone edge, whose ring joins the
    edge's component and fails the ellipse tests: round dark blobs of the beads' size
    (:func:`_blob_candidates`) away from the beads found, centred by :func:`fit_gaussian_blobs`
    and accepted when the fit is a blob of the others' width and enough contrast."""
    cands = _blob_candidates(smoothed, max(typical, 1.0), s.polarity, s.min_contrast)
    if len(cands) == 0:
        return []
    have = np.array([a[1] for a in accepted]) if accepted else np.zeros((0, 2))
    if len(have):
        d, _ = cKDTree(have).query(cands)
        cands = cands[d >= max(2.5 * typical, s.merge_distance_px)]
    if len(cands) == 0:
        return []
    ref = sigma_ref if sigma_ref is not None else typical
    amps = np.array([a[4] for a in accepted], float)
    amps = amps[np.isfinite(amps)]
    min_amp = max(s.min_contrast, 0.55 * float(np.median(amps)) if len(amps) >= 3 else 0.0)
    ctr, amp, sig, rms, ok = fit_gaussian_blobs(raw255, cands, ref, half_px=half, polarity=s.polarity)
    # beads on a bone edge: the free width absorbs the edge; refit those with the beads' width
    wide = ok & ~((sig >= 0.7 * ref) & (sig <= 1.4 * ref))
    if wide.any():
        c2, a2, s2, r2, ok2 = fit_gaussian_blobs(raw255, ctr[wide] if False else cands[wide], ref, half_px=half,
                                                 polarity=s.polarity, fit_sigma=False)
        ctr[wide], amp[wide], sig[wide], rms[wide], ok[wide] = c2, a2, s2, r2, ok2
    out: list = []
    for c0, c, a, sg, r, good in zip(cands, ctr, amp, sig, rms, ok):
        if not good or np.linalg.norm(c - c0) > 1.5 * typical:
            rejected["blob fit"] = rejected.get("blob fit", 0) + 1
            continue
        if a < min_amp:
            rejected["blob contrast"] = rejected.get("blob contrast", 0) + 1
            continue
        if not 0.7 * ref <= sg <= 1.4 * ref:
            rejected["blob size"] = rejected.get("blob size", 0) + 1
            continue
        if r > 0.3 * a:
            rejected["blob residual"] = rejected.get("blob residual", 0) + 1
            continue
        if out and np.min(np.linalg.norm(np.array([o[1] for o in out]) - c, axis=1)) < 2.0 * typical:
            continue
        e = Ellipse((float(c[0]), float(c[1])), float(sg), float(sg), 0.0, (0.0,) * 6)
        out.append([_Candidate(e, float("nan"), "blob"), c, float(a), float(sg), float(a)])
    return out


def _merge(accepted, distance: float):
    """Keep one detection per bead: among detections closer than ``distance``, the plain pass's
    (then the best fit)."""
    rank = {"plain": 0, "enhanced": 1, "blob": 2}
    order = sorted(range(len(accepted)), key=lambda i: (rank[accepted[i][0].source], accepted[i][0].residual))
    kept: list = []
    pos: list = []
    for i in order:
        c = accepted[i][1]
        if pos and np.min(np.linalg.norm(np.array(pos) - c, axis=1)) < distance:
            continue
        kept.append(accepted[i])
        pos.append(c)
    return kept


def expected_bead_radius_px(diameter_mm: float, camera, distance_from_source_mm: float) -> float:
    """Image radius (px) of a bead of ``diameter_mm`` at ``distance_from_source_mm`` along the beam."""
    return 0.5 * float(diameter_mm) * camera.fx / float(distance_from_source_mm)
