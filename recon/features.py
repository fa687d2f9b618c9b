"""Image features for contour registration: edge maps, distance maps, sampling, pyramids.

Plain functions over numpy arrays (in the style of scikit-image). No file I/O, no
global state.

Conventions
-----------
* Images are 2-D ``(H, W)`` arrays: ``uint8``, ``uint16`` (any unsigned integer),
  ``bool`` or floating point. Floating-point images are taken to be in ``[0, 1]``
  (scikit-image's convention); pass anything else through :func:`normalise_image`
  with ``in_range=`` or ``percentiles=`` first (e.g. 12-bit data stored in
  ``uint16``: ``normalise_image(img, in_range=(0, 4095))``).
* Pixels: origin top-left, column ``x`` right, row ``y`` down, pixel *centres* at
  integer coordinates. Points are always given as ``(col, row)`` = ``(x, y)``
  pairs (the order ``cv2`` and the camera projection use); arrays are indexed
  ``[row, col]``. The only exception is :func:`edge_distance_and_nearest`, whose
  nearest-pixel array stores ``(row, col)`` so that it indexes arrays directly.
* Edge-detector thresholds and intensity thresholds are in **8-bit units**: the
  image is normalised to ``[0, 1]`` and multiplied by 255 before filtering, and
  the Canny thresholds compare against the 3x3-Sobel gradient magnitude of that
  0-255 image, exactly as ``cv2.Canny`` does on a ``uint8`` image. ``30/90``
  therefore means the same for an 8-bit, a 16-bit and a float image of the same
  scene. The default magnitude is OpenCV's ``|gx| + |gy|`` (``l2_gradient=False``).
* Edge maps are ``bool`` ``(H, W)``; ``True`` = edge pixel.
* Ignore masks are ``bool`` ``(H, W)``; ``True`` = ignore (no edges are reported
  there). Every edge function takes ``ignore_mask``; edges are detected on the
  whole image and then removed inside the mask, so a mask should cover a margin of
  about ``2 * sigma_px + 1`` px around an artefact whose own boundary must not
  produce edges (see :func:`ignore_collimation`).
* Distances are Euclidean, in pixels of the image they were computed on.

Observations on real fluoroscopy (``jointtrack-kneel1``, 1024x1024, 8-bit)
-------------------------------------------------------------------------
* Metal implants are **dark** (they attenuate most): femoral component 58-104
  (5th-95th percentile), tibial component 66-129, the 5-30 px ring of bone and soft
  tissue around them 109-207 (median 157). The table's metal frame is as dark
  (50-76), and the letterbox bars outside the detector field are exactly 0 (rows
  0-114 and 909-1023): mask them with :func:`ignore_collimation` (plus a few px of
  :func:`ignore_border`), or their boundary is the strongest edge in the image.
* Gaussian sigma 1.5 + Canny 30/90 (the design-notes recipe) puts an edge within
  2 px of 86 % of the femoral and 95 % of the tibial label-mask boundary (80 % /
  89 % within 1 px); the misses are the low-contrast box cut of the femoral
  component between its pegs. 20/60 gets 97 % / 96 % with 40 % more edge pixels.
* ``keep_near_dark`` (threshold 130, radius 3 px) removes only ~13 % of the edges
  away from the implants, because the table frame is dark too, and costs tibial
  boundary (95 -> 89 %): the tray rim seen edge-on is only 120-160. Threshold 110
  drops the tibial boundary to 80 %. Use it as a clutter filter, not as a segmenter.
* Computing the gradients in float matters: ``cv2.Canny`` on the blurred *uint8*
  image finds 93 % (30/90) and 61 % (45/135) of the tibial boundary, against
  95 % / 93 % here.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import cv2
import numba
import numpy as np
from skimage.morphology import thin

__all__ = [
    "normalise_image",
    "gaussian_canny",
    "bilateral_canny",
    "canny_bank",
    "DEFAULT_BANK_THRESHOLDS",
    "dark_metal_mask",
    "keep_edges_near",
    "dilate_disk",
    "thin_edges",
    "remove_small_components",
    "edge_distance_map",
    "edge_distance_and_nearest",
    "sample_map",
    "ignore_mask_from_polygons",
    "ignore_border",
    "ignore_collimation",
    "apply_ignore_mask",
    "image_pyramid",
    "pyramid_points",
    "pool_edges",
]

#: Zhang et al.'s bank idea with thresholds spanning weak to strong edges (8-bit units,
#: ``high = 3 * low``).
DEFAULT_BANK_THRESHOLDS: tuple[tuple[float, float], ...] = (
    (20.0, 60.0), (30.0, 90.0), (45.0, 135.0), (60.0, 180.0),
)

# Gradients are passed to cv2.Canny as int16; scaling them by this factor before
# rounding keeps 1/16 of an 8-bit gradient unit of precision (max |Sobel| of a 0-255
# image is 4 * 255 = 1020, times 16 = 16320 < 32767).
_GRADIENT_SCALE = 16.0


# --------------------------------------------------------------------------------------
# Intensity normalisation
# --------------------------------------------------------------------------------------

def normalise_image(
    image: np.ndarray,
    *,
    in_range: tuple[float, float] | None = None,
    percentiles: tuple[float, float] | None = None,
    ignore_mask: np.ndarray | None = None,
) -> np.ndarray:
    """Map an image to ``float32`` in ``[0, 1]``.

    Parameters
    ----------
    image
        ``(H, W)`` array. Without ``in_range``/``percentiles``: unsigned integers are
        divided by their dtype maximum (``uint8`` by 255, ``uint16`` by 65535), ``bool``
        becomes 0/1, floats are assumed to be in ``[0, 1]`` already, signed integers
        use ``[0, iinfo.max]``. Values outside the range are clipped; non-finite values
        become 0.
    in_range
        ``(lo, hi)`` in the image's own units, mapped to ``0`` and ``1``.
    percentiles
        ``(p_lo, p_hi)`` in percent: a robust ``in_range`` from the image's finite
        pixels (outside ``ignore_mask``), e.g. ``(1, 99)``.
    ignore_mask
        Pixels (``True``) excluded from the percentile computation only.

    Returns
    -------
    ``float32`` ``(H, W)`` array in ``[0, 1]``. A degenerate range (``hi <= lo``)
    yields zeros.
    """
    a = np.asarray(image)
    if a.ndim != 2:
        raise ValueError(f"expected a 2-D (H, W) image, got shape {a.shape}")
    if in_range is not None and percentiles is not None:
        raise ValueError("give in_range or percentiles, not both")
    if a.dtype == bool:
        a = a.astype(np.float32)
        lo, hi = 0.0, 1.0
    elif np.issubdtype(a.dtype, np.integer):
        lo, hi = 0.0, float(np.iinfo(a.dtype).max)
    elif np.issubdtype(a.dtype, np.floating):
        lo, hi = 0.0, 1.0
    else:
        raise TypeError(f"unsupported image dtype {a.dtype}")
    if in_range is not None:
        lo, hi = float(in_range[0]), float(in_range[1])
    elif percentiles is not None:
        values = a if ignore_mask is None else a[~_check_mask(ignore_mask, a.shape)]
        values = values[np.isfinite(values)] if values.dtype.kind == "f" else values
        if values.size == 0:
            return np.zeros(a.shape, np.float32)
        lo, hi = (float(v) for v in np.percentile(values, percentiles))
    if hi <= lo:
        return np.zeros(a.shape, np.float32)
    out = a.astype(np.float32, copy=True)
    bad = ~np.isfinite(out) if a.dtype.kind == "f" else None
    if lo != 0.0:
        out -= np.float32(lo)
    out *= np.float32(1.0 / (hi - lo))
    np.clip(out, 0.0, 1.0, out=out)
    if bad is not None and bad.any():
        out[bad] = 0.0
    return out


def _as_255(image: np.ndarray) -> np.ndarray:
    """``float32`` image in 8-bit units (0-255), C-contiguous."""
    out = normalise_image(image)
    out *= np.float32(255.0)
    return np.ascontiguousarray(out)


def _check_mask(mask, shape) -> np.ndarray:
    m = np.asarray(mask)
    if m.shape != tuple(shape):
        raise ValueError(f"mask shape {m.shape} does not match image shape {tuple(shape)}")
    return m.astype(bool, copy=False)


# --------------------------------------------------------------------------------------
# Canny on a float image (thresholds in 8-bit units)
# --------------------------------------------------------------------------------------

def _canny_float(smoothed255: np.ndarray, low: float, high: float, l2_gradient: bool) -> np.ndarray:
    """Canny with non-maximum suppression + hysteresis on a smoothed 0-255 float32 image.

    Gradients: 3x3 Sobel with replicated borders (what ``cv2.Canny`` does internally
    on ``uint8``), scaled by ``_GRADIENT_SCALE`` into int16 so 16-bit and float
    images are not quantised to 8 bits first.
    """
    if not 0 <= low <= high:
        raise ValueError(f"need 0 <= low <= high, got low={low}, high={high}")
    # scale inside Sobel, truncate to int16 (bias < 1/16 of a gradient unit)
    dx = cv2.Sobel(smoothed255, cv2.CV_32F, 1, 0, ksize=3, scale=_GRADIENT_SCALE,
                   borderType=cv2.BORDER_REPLICATE).astype(np.int16)
    dy = cv2.Sobel(smoothed255, cv2.CV_32F, 0, 1, ksize=3, scale=_GRADIENT_SCALE,
                   borderType=cv2.BORDER_REPLICATE).astype(np.int16)
    e = cv2.Canny(dx, dy, float(low) * _GRADIENT_SCALE, float(high) * _GRADIENT_SCALE,
                  L2gradient=bool(l2_gradient))
    return e > 0


def _gaussian(image255: np.ndarray, sigma_px: float) -> np.ndarray:
    if sigma_px < 0:
        raise ValueError(f"sigma_px must be >= 0, got {sigma_px}")
    if sigma_px == 0:
        return image255
    return cv2.GaussianBlur(image255, (0, 0), float(sigma_px), borderType=cv2.BORDER_REFLECT_101)


def _finish_edges(edges, ignore_mask, min_length_px) -> np.ndarray:
    if ignore_mask is not None:
        edges = apply_ignore_mask(edges, ignore_mask)
    if min_length_px and min_length_px > 1:
        edges = remove_small_components(edges, min_length_px)
    return edges


# --------------------------------------------------------------------------------------
# Edge detectors
# --------------------------------------------------------------------------------------

def dark_metal_mask(
    image: np.ndarray,
    *,
    threshold: float = 130.0,
    sigma_px: float = 1.5,
    ignore_mask: np.ndarray | None = None,
) -> np.ndarray:
    """Pixels darker than ``threshold`` (8-bit units) after a Gaussian of ``sigma_px``.

    In these fluoroscopy images metal is dark (see the module notes): this is the
    candidate-implant mask used by :func:`gaussian_canny`'s ``keep_near_dark``.
    Pixels in ``ignore_mask`` are never dark.
    """
    dark = _gaussian(_as_255(image), sigma_px) <= np.float32(threshold)
    if ignore_mask is not None:
        dark &= ~_check_mask(ignore_mask, dark.shape)
    return dark


def keep_edges_near(edges: np.ndarray, region: np.ndarray, radius_px: float) -> np.ndarray:
    """Edges whose Euclidean distance to a ``True`` pixel of ``region`` is ``<= radius_px``."""
    edges = _check_mask(edges, np.shape(edges))
    region = _check_mask(region, edges.shape)
    if not region.any():
        return np.zeros_like(edges)
    return edges & dilate_disk(region, radius_px)


def dilate_disk(mask: np.ndarray, radius_px: float) -> np.ndarray:
    """Pixels within Euclidean distance ``radius_px`` of a ``True`` pixel of ``mask``.

    A ``cv2.dilate`` with the disk ``{(dy, dx): dx^2 + dy^2 <= radius_px^2}``, i.e.
    exactly ``edge_distance_map(mask) <= radius_px`` but ~20x faster.
    """
    m = np.ascontiguousarray(mask, dtype=bool)
    if radius_px < 1:
        return m.copy()
    r = int(np.floor(radius_px))
    yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
    kernel = (xx * xx + yy * yy <= radius_px * radius_px).astype(np.uint8)
    return cv2.dilate(m.view(np.uint8), kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0) > 0


def gaussian_canny(
    image: np.ndarray,
    sigma_px: float = 1.5,
    low: float = 30.0,
    high: float = 90.0,
    *,
    keep_near_dark: bool | Mapping | None = None,
    ignore_mask: np.ndarray | None = None,
    min_length_px: int = 0,
    l2_gradient: bool = False,
) -> np.ndarray:
    """The design-notes recipe: Gaussian blur then Canny, optionally kept only near dark metal.

    Parameters
    ----------
    image
        ``(H, W)`` image (see module conventions for dtypes).
    sigma_px
        Gaussian standard deviation in pixels (0 = no smoothing).
    low, high
        Canny hysteresis thresholds on the Sobel gradient magnitude, 8-bit units.
    keep_near_dark
        ``None``/``False``: keep all edges. ``True`` or a dict with any of
        ``threshold`` (8-bit units, default 130: a pixel is "metal" when the smoothed
        image is ``<= threshold``) and ``radius_px`` (default 3.0): keep only edges
        within ``radius_px`` (Euclidean) of a metal pixel. Metal is *dark* in
        fluoroscopy; ignored pixels never count as metal.
    ignore_mask
        ``True`` = ignore: no edges are returned there.
    min_length_px
        Remove 8-connected edge components with fewer pixels (0 = keep all).
    l2_gradient
        Use ``sqrt(gx^2 + gy^2)`` instead of OpenCV's default ``|gx| + |gy|``.

    Returns
    -------
    ``bool`` ``(H, W)`` edge map, one pixel wide by non-maximum suppression except
    for a few 2x2 blocks at junctions (~10 per 1024x1024 frame; :func:`thin_edges`
    removes them).
    """
    smoothed = _gaussian(_as_255(image), sigma_px)
    edges = _canny_float(smoothed, low, high, l2_gradient)
    if keep_near_dark:
        opts = {} if keep_near_dark is True else dict(keep_near_dark)
        unknown = set(opts) - {"threshold", "radius_px"}
        if unknown:
            raise ValueError(f"unknown keep_near_dark options {sorted(unknown)}")
        dark = smoothed <= np.float32(opts.get("threshold", 130.0))
        if ignore_mask is not None:
            dark &= ~_check_mask(ignore_mask, dark.shape)
        edges = keep_edges_near(edges, dark, float(opts.get("radius_px", 3.0)))
    return _finish_edges(edges, ignore_mask, min_length_px)


def bilateral_canny(
    image: np.ndarray,
    *,
    diameter_px: int = 9,
    sigma_color: float = 20.0,
    sigma_space_px: float = 3.0,
    low: float = 30.0,
    high: float = 90.0,
    ignore_mask: np.ndarray | None = None,
    min_length_px: int = 0,
    l2_gradient: bool = False,
) -> np.ndarray:
    """Bilateral filter then Canny (the KPCA single-plane paper's edge image).

    Parameters
    ----------
    diameter_px
        Bilateral neighbourhood diameter in pixels (``cv2.bilateralFilter``'s ``d``).
    sigma_color
        Range (intensity) standard deviation, 8-bit units: differences much larger
        than this are not smoothed across, so implant boundaries stay sharp.
    sigma_space_px
        Spatial standard deviation, pixels.
    low, high
        Canny thresholds, 8-bit gradient units (see module notes).
    ignore_mask, min_length_px, l2_gradient
        As in :func:`gaussian_canny`.

    Returns
    -------
    ``bool`` ``(H, W)`` edge map.

    Notes
    -----
    The paper gives no parameters. The defaults were chosen on both
    ``jointtrack-kneel1`` frames: an edge within 2 px of 96 % of the femoral and
    95 % of the tibial label-mask boundary (Gaussian 1.5 + 30/90: 86 % / 95 %), with
    ~15 % more edge pixels; ``sigma_color=25`` loses the femoral box cut on one
    frame (87 %). Costs ~17 ms at 1024x1024 (the Gaussian recipe ~5 ms).
    """
    img = _as_255(image)
    smoothed = cv2.bilateralFilter(img, int(diameter_px), float(sigma_color), float(sigma_space_px),
                                   borderType=cv2.BORDER_REFLECT_101)
    edges = _canny_float(smoothed, low, high, l2_gradient)
    return _finish_edges(edges, ignore_mask, min_length_px)


def canny_bank(
    image: np.ndarray,
    *,
    thresholds: Sequence[tuple[float, float]] = DEFAULT_BANK_THRESHOLDS,
    sigma_px: float | Sequence[float] = 1.5,
    min_votes: int = 1,
    vote_radius_px: int = 1,
    min_length_px: int = 10,
    ignore_mask: np.ndarray | None = None,
    l2_gradient: bool = False,
) -> np.ndarray:
    """Zhang et al.'s multi-threshold Canny bank: detect at several settings, vote, thin.

    Every combination of ``sigma_px`` (one value or a sequence) and ``thresholds``
    is one detector. A pixel is kept when it is an edge of at least one detector and
    at least ``min_votes`` detectors have an edge within ``vote_radius_px``
    (Chebyshev, i.e. a ``(2r+1)^2`` square; 0 = the same pixel) - the tolerance lets
    detectors with different sigmas, whose edges are offset by a pixel, agree. The
    union is then thinned to one pixel width (``skimage.morphology.thin``) and
    8-connected components smaller than ``min_length_px`` pixels are removed.

    Parameters
    ----------
    thresholds
        ``(low, high)`` pairs, 8-bit gradient units.
    sigma_px
        Gaussian standard deviation(s), pixels.
    min_votes
        1 = Zhang's plain overlay; larger values keep only edges several detectors
        agree on (e.g. 2 drops edges seen only at the weakest threshold).
    vote_radius_px, min_length_px, ignore_mask, l2_gradient
        See above and :func:`gaussian_canny`.

    Returns
    -------
    ``bool`` ``(H, W)`` edge map, 8-connected and one pixel wide (no 2x2 blocks).
    """
    sigmas = [float(sigma_px)] if np.isscalar(sigma_px) else [float(s) for s in sigma_px]
    thresholds = [(float(lo), float(hi)) for lo, hi in thresholds]
    if not sigmas or not thresholds:
        raise ValueError("need at least one sigma and one threshold pair")
    n_detectors = len(sigmas) * len(thresholds)
    if not 1 <= min_votes <= n_detectors:
        raise ValueError(f"min_votes must be in [1, {n_detectors}], got {min_votes}")
    img = _as_255(image)
    union = np.zeros(img.shape, bool)
    votes = np.zeros(img.shape, np.uint16) if min_votes > 1 else None
    kernel = np.ones((2 * vote_radius_px + 1,) * 2, np.uint8) if vote_radius_px > 0 else None
    for s in sigmas:
        smoothed = _gaussian(img, s)
        for lo, hi in thresholds:
            e = _canny_float(smoothed, lo, hi, l2_gradient)
            union |= e
            if votes is not None:
                e8 = e.view(np.uint8)
                votes += cv2.dilate(e8, kernel) if kernel is not None else e8
    if votes is not None:
        union &= votes >= min_votes
    if ignore_mask is not None:
        union = apply_ignore_mask(union, ignore_mask)
    return _finish_edges(thin_edges(union), None, min_length_px)


def thin_edges(edges: np.ndarray) -> np.ndarray:
    """Thin an edge map to one pixel width: ``skimage.morphology.thin`` + 2x2-block removal.

    ``thin`` leaves a few fully-on 2x2 blocks at junctions (it also does on raw Canny
    output, ~10 per 1024x1024 frame); each is broken by deleting one of its four
    pixels, preferring one whose deletion keeps the 8-connectivity of its
    neighbours. The result has no 2x2 all-on block.
    """
    t = np.ascontiguousarray(thin(np.asarray(edges, bool)))
    _break_2x2_blocks(t)
    return t


@numba.njit(cache=True, nogil=True)
def _break_2x2_blocks(e):  # pragma: no cover - numba
    """In place: delete one pixel of every all-on 2x2 block (raster order).

    Block pixel ``(r+i, c+j)`` may go without disconnecting anything unless its
    outer diagonal neighbour is on while the two pixels beside that neighbour
    are off (then the block pixel is that neighbour's only link).
    """
    h, w = e.shape
    for r in range(h - 1):
        for c in range(w - 1):
            if not (e[r, c] and e[r, c + 1] and e[r + 1, c] and e[r + 1, c + 1]):
                continue
            done = False
            for k in range(4):
                i = k // 2
                j = k % 2
                pr = r + i
                pc = c + j
                dr = -1 if i == 0 else 1
                dc = -1 if j == 0 else 1
                qr = pr + dr
                qc = pc + dc
                if qr < 0 or qr >= h or qc < 0 or qc >= w:
                    linked = False
                else:
                    linked = e[qr, qc] and not e[qr, pc] and not e[pr, qc]
                if not linked:
                    e[pr, pc] = False
                    done = True
                    break
            if not done:
                e[r, c] = False


def remove_small_components(edges: np.ndarray, min_length_px: int) -> np.ndarray:
    """Drop 8-connected components of ``edges`` with fewer than ``min_length_px`` pixels."""
    edges = np.asarray(edges, bool)
    if min_length_px <= 1 or not edges.any():
        return edges.copy()
    n, labels, stats, _ = cv2.connectedComponentsWithStats(edges.astype(np.uint8), connectivity=8)
    keep = stats[:, cv2.CC_STAT_AREA] >= min_length_px
    keep[0] = False
    return keep[labels]


# --------------------------------------------------------------------------------------
# Ignore masks
# --------------------------------------------------------------------------------------

def ignore_mask_from_polygons(shape: tuple[int, int], polygons_px) -> np.ndarray:
    """Filled polygons as an ignore mask (``True`` inside).

    ``polygons_px``: a sequence of ``(K, 2)`` arrays of ``(col, row)`` vertices in
    pixels (sub-pixel allowed; rasterised at 1/256 px precision by ``cv2.fillPoly``
    with 8-connected boundaries, so pixels whose centre lies on the outline are
    inside). Polygons are filled one by one and OR-ed: overlapping polygons do not
    cancel (a single ``cv2.fillPoly`` call would use the even-odd rule).
    """
    h, w = int(shape[0]), int(shape[1])
    mask = np.zeros((h, w), np.uint8)
    shift = 8
    for poly in polygons_px:
        p = np.asarray(poly, dtype=np.float64).reshape(-1, 2)
        if len(p) < 3:
            raise ValueError("a polygon needs at least 3 vertices")
        pts = np.rint(p * (1 << shift)).astype(np.int32).reshape(-1, 1, 2)
        layer = np.zeros_like(mask)
        cv2.fillPoly(layer, [pts], 1, lineType=cv2.LINE_8, shift=shift)
        mask |= layer
    return mask.astype(bool)


def ignore_border(shape: tuple[int, int], width_px: int) -> np.ndarray:
    """Ignore mask of the ``width_px`` outermost rows and columns (``True`` there)."""
    h, w = int(shape[0]), int(shape[1])
    width_px = int(width_px)
    if width_px < 0:
        raise ValueError("width_px must be >= 0")
    mask = np.zeros((h, w), bool)
    if width_px:
        mask[:width_px] = mask[-width_px:] = True
        mask[:, :width_px] = mask[:, -width_px:] = True
    return mask


def ignore_collimation(image: np.ndarray, *, max_value: float = 5.0, margin_px: int = 5) -> np.ndarray:
    """Ignore mask of the blank surround of the detector field (letterbox bars, circular field).

    Pixels with value ``<= max_value`` (8-bit units) that are connected (8-connected)
    to the image border, dilated by ``margin_px`` so that the step at the field edge
    produces no edges either (use ``>= 2 * sigma_px + 2``).
    """
    img = _as_255(image)
    blank = (img <= np.float32(max_value)).astype(np.uint8)
    n, labels = cv2.connectedComponents(blank, connectivity=8)
    if n <= 1:
        return np.zeros(img.shape, bool)
    border = np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]])
    keep = np.zeros(n, bool)
    keep[np.unique(border)] = True
    keep[0] = False
    mask = keep[labels]
    if margin_px > 0 and mask.any():
        mask = dilate_disk(mask, margin_px)
    return mask


def apply_ignore_mask(edges: np.ndarray, ignore: np.ndarray | None) -> np.ndarray:
    """``edges & ~ignore`` (a new array; ``ignore=None`` returns a copy)."""
    edges = np.asarray(edges, bool)
    if ignore is None:
        return edges.copy()
    return edges & ~_check_mask(ignore, edges.shape)


# --------------------------------------------------------------------------------------
# Distance maps
# --------------------------------------------------------------------------------------

def edge_distance_map(
    edges: np.ndarray, *, truncate_px: float | None = None, method: str = "exact"
) -> np.ndarray:
    """Euclidean distance (px) from every pixel centre to the nearest edge pixel centre.

    Exact; 0 on edge pixels. ``truncate_px`` clips the result to
    ``[0, truncate_px]`` (a robust cost: points far from any edge all cost the
    same). Without edges the map is ``truncate_px`` everywhere, or ``inf`` without
    truncation.

    ``method="exact"`` (default) is the numba feature transform of
    :func:`edge_distance_and_nearest` (~10 ms at 1024x1024 for a real edge map);
    ``"opencv"`` is ``cv2.distanceTransform(DIST_L2, DIST_MASK_PRECISE)``, the same
    values to 2e-5 px but ~20-25 ms here (2 cores).

    Returns ``float32`` ``(H, W)``.
    """
    edges = np.ascontiguousarray(edges, dtype=bool)
    if edges.ndim != 2:
        raise ValueError("edges must be 2-D")
    if not edges.any():
        fill = np.inf if truncate_px is None else float(truncate_px)
        return np.full(edges.shape, fill, np.float32)
    if method == "exact":
        d = np.empty(edges.shape, np.float32)
        _feature_transform(edges, d, np.empty((0, 0, 2), np.int32), False)
    elif method == "opencv":
        d = cv2.distanceTransform((~edges).view(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    else:
        raise ValueError(f"method must be 'exact' or 'opencv', got {method!r}")
    if truncate_px is not None:
        np.minimum(d, np.float32(truncate_px), out=d)
    return d


def edge_distance_and_nearest(
    edges: np.ndarray, *, truncate_px: float | None = None, method: str = "exact"
) -> tuple[np.ndarray, np.ndarray]:
    """Distance to, and coordinates of, the nearest edge pixel for every pixel.

    Parameters
    ----------
    edges
        ``bool`` ``(H, W)`` edge map.
    truncate_px
        Clip the distance at this value (``nearest`` is not truncated).
    method
        ``"exact"`` (default): an exact Euclidean feature transform (per-column
        nearest edge, then Felzenszwalb-Huttenlocher lower envelopes per row; a
        numba loop, ~10-13 ms at 1024x1024). ``"opencv"``:
        ``cv2.distanceTransformWithLabels(..., DIST_LABEL_PIXEL)``, whose label
        propagation only exists for the 5x5 chamfer mask, so the returned pixel is
        not always the nearest one: measured on a real 1024x1024 edge map it is exact
        up to 5 px, wrong for ~0.7 % of pixels at 5-10 px (by <= 0.21 px) and ~3 %
        within 20 px (<= 0.7 px), and by up to ~10 px in large empty regions. It is
        also slower (~35 ms including the label lookup).

    Returns
    -------
    distance
        ``float32`` ``(H, W)``, Euclidean px, equal to the ``hypot`` of the offset
        to ``nearest`` (the pair is self-consistent), optionally truncated.
    nearest
        ``int32`` ``(H, W, 2)``: ``nearest[r, c] = (row, col)`` of the nearest edge
        pixel - row first, so ``edges[nearest[..., 0], nearest[..., 1]]`` is all
        True. Ties are broken deterministically. ``-1`` when there are no edges
        (distance ``inf``, or ``truncate_px``).
    """
    edges = np.ascontiguousarray(edges, dtype=bool)
    if edges.ndim != 2:
        raise ValueError("edges must be 2-D")
    h, w = edges.shape
    if not edges.any():
        fill = np.inf if truncate_px is None else float(truncate_px)
        return np.full((h, w), fill, np.float32), np.full((h, w, 2), -1, np.int32)
    if method == "exact":
        dist = np.empty((h, w), np.float32)
        nearest = np.empty((h, w, 2), np.int32)
        _feature_transform(edges, dist, nearest, True)
    elif method == "opencv":
        _, labels = cv2.distanceTransformWithLabels(
            (~edges).view(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_5, labelType=cv2.DIST_LABEL_PIXEL)
        # map labels to coordinates through the labels the edge pixels carry
        # themselves (no assumption about OpenCV's numbering)
        er, ec = np.nonzero(edges)
        lut = np.full((int(labels.max()) + 1, 2), -1, np.int32)
        lut[labels[er, ec], 0] = er
        lut[labels[er, ec], 1] = ec
        nearest = lut[labels]
        rows = np.arange(h, dtype=np.float32)[:, None]
        cols = np.arange(w, dtype=np.float32)[None, :]
        dist = np.hypot(nearest[..., 0] - rows, nearest[..., 1] - cols).astype(np.float32)
    else:
        raise ValueError(f"method must be 'exact' or 'opencv', got {method!r}")
    if truncate_px is not None:
        np.minimum(dist, np.float32(truncate_px), out=dist)
    return dist, nearest


@numba.njit(cache=True, nogil=True)
def _feature_transform(edges, dist, near, want_near):  # pragma: no cover - numba
    """Exact Euclidean distance (+ nearest-pixel) transform; needs >= 1 edge pixel."""
    h, w = edges.shape
    # 1. per column: row of the nearest edge pixel in the same column (-1: none)
    colrow = np.empty((h, w), np.int32)
    last = np.full(w, -1, np.int32)
    for r in range(h):
        for c in range(w):
            if edges[r, c]:
                last[c] = r
            colrow[r, c] = last[c]
    nxt = np.full(w, -1, np.int32)
    for r in range(h - 1, -1, -1):
        for c in range(w):
            if edges[r, c]:
                nxt[c] = r
            n_ = nxt[c]
            p_ = colrow[r, c]
            if n_ >= 0 and (p_ < 0 or n_ - r < r - p_):
                colrow[r, c] = n_
    # 2. per row: lower envelope of parabolas (c - q)^2 + g(q)^2
    f = np.empty(w, np.float64)
    v = np.empty(w, np.int64)
    z = np.empty(w + 1, np.float64)
    for r in range(h):
        for q in range(w):
            rr = colrow[r, q]
            f[q] = float((rr - r) * (rr - r)) if rr >= 0 else np.inf
        k = -1
        for q in range(w):
            if f[q] == np.inf:
                continue
            s = 0.0
            while k >= 0:
                p = v[k]
                s = ((f[q] + q * q) - (f[p] + p * p)) / (2.0 * (q - p))
                if s <= z[k]:
                    k -= 1
                else:
                    break
            if k < 0:
                k = 0
                v[0] = q
                z[0] = -np.inf
            else:
                k += 1
                v[k] = q
                z[k] = s
            z[k + 1] = np.inf
        if k < 0:  # no edge pixel in any column: impossible when edges.any()
            for c in range(w):
                dist[r, c] = np.inf
                if want_near:
                    near[r, c, 0] = -1
                    near[r, c, 1] = -1
            continue
        j = 0
        for c in range(w):
            while z[j + 1] < c:
                j += 1
            q = v[j]
            dc = c - q
            dist[r, c] = np.sqrt(dc * dc + f[q])
            if want_near:
                near[r, c, 0] = colrow[r, q]
                near[r, c, 1] = q


# --------------------------------------------------------------------------------------
# Bilinear sampling
# --------------------------------------------------------------------------------------

@numba.njit(cache=True, nogil=True)
def _bilinear_kernel(img, pts, outside, clamp, want_grad, out, grad):  # pragma: no cover - numba
    h, w = img.shape
    xmax = w - 1.0
    ymax = h - 1.0
    for i in range(pts.shape[0]):
        x = pts[i, 0]
        y = pts[i, 1]
        if not (x == x and y == y):  # NaN point
            out[i] = np.nan
            if want_grad:
                grad[i, 0] = np.nan
                grad[i, 1] = np.nan
            continue
        if clamp:
            x = min(max(x, 0.0), xmax)
            y = min(max(y, 0.0), ymax)
        elif x < 0.0 or y < 0.0 or x > xmax or y > ymax:
            out[i] = outside
            if want_grad:
                grad[i, 0] = 0.0
                grad[i, 1] = 0.0
            continue
        x0 = min(int(np.floor(x)), w - 2) if w > 1 else 0
        y0 = min(int(np.floor(y)), h - 2) if h > 1 else 0
        x1 = min(x0 + 1, w - 1)
        y1 = min(y0 + 1, h - 1)
        fx = x - x0
        fy = y - y0
        v00 = img[y0, x0]
        v01 = img[y0, x1]
        v10 = img[y1, x0]
        v11 = img[y1, x1]
        top = v00 + fx * (v01 - v00)
        bot = v10 + fx * (v11 - v10)
        out[i] = top + fy * (bot - top)
        if want_grad:
            grad[i, 0] = (v01 - v00) + fy * ((v11 - v10) - (v01 - v00))
            grad[i, 1] = bot - top


def sample_map(
    image_map: np.ndarray,
    points_px,
    *,
    outside: float | None = np.nan,
    return_gradient: bool = False,
):
    """Bilinear samples of a 2-D map at sub-pixel ``(col, row)`` points.

    Parameters
    ----------
    image_map
        ``(H, W)`` array (e.g. a distance map), any real dtype; ``float32`` and
        ``float64`` are used without a copy.
    points_px
        ``(..., 2)`` array of ``(col, row)`` = ``(x, y)`` pixel coordinates, pixel
        centres at integers.
    outside
        Value for points outside ``[0, W-1] x [0, H-1]`` (where the four bilinear
        neighbours do not exist); ``None`` clamps the points to that rectangle
        instead (border replication). For a distance map pass the truncation
        distance. NaN points give NaN.
    return_gradient
        Also return ``(..., 2)`` derivatives ``(d/dcol, d/drow)`` of the bilinear
        interpolant (per pixel; one-sided on cell boundaries, 0 outside).

    Returns
    -------
    ``float64`` array of shape ``points.shape[:-1]`` (and the gradient if asked).

    Notes
    -----
    Exact bilinear interpolation with float64 coordinates (a numba loop). Measured
    at N = 2000 on a 1024x1024 float32 map: ~12-17 us per call (~2 us fixed
    overhead); ``cv2.remap`` with float32 maps is about as fast (~13 us, +5 us to
    build the maps) but float32 coordinates resolve only ~6e-5 px at x ~ 1000, so
    forward-difference Jacobians with small steps (``least_squares``' default
    relative step 1.5e-8) see zero or noisy gradients; here use
    ``return_gradient=True`` or steps >= 1e-3 px.
    """
    img = np.asarray(image_map)
    if img.ndim != 2 or img.shape[0] < 1 or img.shape[1] < 1:
        raise ValueError(f"image_map must be a non-empty 2-D array, got shape {img.shape}")
    if img.dtype not in (np.float32, np.float64):
        img = img.astype(np.float64)
    img = np.ascontiguousarray(img)
    pts = np.asarray(points_px, dtype=np.float64)
    if pts.shape[-1:] != (2,):
        raise ValueError(f"points_px must have shape (..., 2), got {pts.shape}")
    lead = pts.shape[:-1]
    flat = np.ascontiguousarray(pts.reshape(-1, 2))
    out = np.empty(flat.shape[0], np.float64)
    grad = np.empty((flat.shape[0] if return_gradient else 0, 2), np.float64)
    clamp = outside is None
    _bilinear_kernel(img, flat, 0.0 if clamp else float(outside), clamp, bool(return_gradient), out, grad)
    if return_gradient:
        return out.reshape(lead), grad.reshape(lead + (2,))
    return out.reshape(lead)


# --------------------------------------------------------------------------------------
# Pyramids
# --------------------------------------------------------------------------------------

def image_pyramid(image: np.ndarray, levels: int, *, method: str = "gaussian") -> list[np.ndarray]:
    """``levels`` images, level 0 the input, each level half the size of the previous.

    Methods and pixel-coordinate mapping (pixel centres at integers; see
    :func:`pyramid_points`):

    * ``"gaussian"`` (default): ``cv2.pyrDown`` - 5x5 binomial blur, then every
      *even* row and column is kept, so level-l pixel ``i`` sits at level-0 pixel
      ``2^l * i``: **u_l = u_0 / 2^l** (measured: a blob's centroid maps this way to
      1e-6 px). Size ``((H+1)//2, (W+1)//2)``. Dtype preserved.
    * ``"area"``: 2x2 block means (odd last row/column dropped); level-l pixel ``i``
      covers level-0 pixels ``2^l i ... 2^l (i+1) - 1``: **u_l = (u_0 + 0.5) / 2^l -
      0.5**. Size ``(H//2, W//2)``. Dtype preserved (integers rounded).

    A camera matrix follows the same maps: for "gaussian" ``fx, fy, cx, cy`` all
    scale by ``2^-l``; for "area" ``f`` scales by ``2^-l`` and
    ``c_l = (c_0 + 0.5) / 2^l - 0.5``. Distances in px scale by ``2^-l``.
    """
    if levels < 1:
        raise ValueError("levels must be >= 1")
    if method not in ("gaussian", "area"):
        raise ValueError(f"method must be 'gaussian' or 'area', got {method!r}")
    a = np.asarray(image)
    if a.dtype == bool:
        a = a.astype(np.uint8)
    out = [a]
    for _ in range(levels - 1):
        prev = out[-1]
        h, w = prev.shape[:2]
        if method == "gaussian":
            if min(h, w) < 2:
                raise ValueError("image too small for another pyramid level")
            out.append(cv2.pyrDown(prev, borderType=cv2.BORDER_REFLECT_101))
        else:
            if min(h, w) < 2:
                raise ValueError("image too small for another pyramid level")
            crop = np.ascontiguousarray(prev[: 2 * (h // 2), : 2 * (w // 2)])
            out.append(cv2.resize(crop, (w // 2, h // 2), interpolation=cv2.INTER_AREA))
    return out


def pyramid_points(points_px, from_level: int, to_level: int, *, method: str = "gaussian") -> np.ndarray:
    """Map ``(..., 2)`` pixel coordinates between pyramid levels of :func:`image_pyramid`.

    ``"gaussian"``: ``u_to = u_from * 2^(from - to)``. ``"area"``:
    ``u_to = (u_from + 0.5) * 2^(from - to) - 0.5``. Works for (col, row) or
    (row, col) alike (both axes scale the same way).
    """
    p = np.asarray(points_px, dtype=np.float64)
    s = 2.0 ** (from_level - to_level)
    if method == "gaussian":
        return p * s
    if method == "area":
        return (p + 0.5) * s - 0.5
    raise ValueError(f"method must be 'gaussian' or 'area', got {method!r}")


def pool_edges(edges, level: int, *, subpixel_px=None, normals=None, ignore_mask=None):
    """An edge map at pyramid ``level`` of the "area" convention, pooled from the level-0 map.

    Level-``l`` pixel ``(r, c)`` covers level-0 pixels ``2^l r .. 2^l (r + 1) - 1`` (likewise
    columns), so ``u_l = (u_0 + 0.5) / 2^l - 0.5`` (:func:`pyramid_points` with ``"area"``);
    the last rows/columns that do not fill a block are dropped (size ``(H >> l, W >> l)``).
    A level-``l`` pixel is an edge when any level-0 pixel of its block is one. Optionally:

    ``subpixel_px`` (K, 2) ``(col, row)`` sub-pixel positions of the level-0 edge pixels in
    ``np.nonzero(edges)`` (row-major) order: each pooled edge gets the mean of its block's
    positions, mapped to level ``l``; ``normals`` (K, 2) unit gradient directions: each pooled
    edge gets the normalised sum of its block's (an edge whose normals cancel keeps the first
    one); ``ignore_mask`` (H, W) bool: a pooled pixel is ignored when more than half of its
    block is.

    Returns ``(edges_l, subpixel_l or None, normals_l or None, ignore_l or None)`` with the
    pooled arrays in ``np.nonzero(edges_l)`` order. Used for the coarse-to-fine pyramid of
    :func:`recon.register.register_frame` (evidence at half / quarter resolution derived from
    the full-resolution edges, so the same edges serve every level).
    """
    e = np.asarray(edges, dtype=bool)
    if level < 0:
        raise ValueError("level must be >= 0")
    f = 1 << int(level)
    h, w = e.shape[0] // f, e.shape[1] // f
    if h < 1 or w < 1:
        raise ValueError(f"a {e.shape[1]}x{e.shape[0]} edge map is too small for pyramid level {level}")
    e = e[: h * f, : w * f]
    pooled = e.reshape(h, f, w, f).any(axis=(1, 3))
    ignore_l = None
    if ignore_mask is not None:
        m = np.asarray(ignore_mask, dtype=bool)[: h * f, : w * f]
        ignore_l = m.reshape(h, f, w, f).mean(axis=(1, 3)) > 0.5
    sub_l = nrm_l = None
    if subpixel_px is not None or normals is not None:
        rows, cols = np.nonzero(np.asarray(edges, dtype=bool))
        keep = (rows < h * f) & (cols < w * f)
        cell = (rows[keep] // f) * w + (cols[keep] // f)
        order_rows, order_cols = np.nonzero(pooled)
        slot = np.full(h * w, -1, np.int64)
        slot[order_rows * w + order_cols] = np.arange(len(order_rows))
        idx = slot[cell]
        n_out = len(order_rows)
        if subpixel_px is not None:
            sp = np.asarray(subpixel_px, dtype=np.float64)[keep]
            count = np.bincount(idx, minlength=n_out).astype(np.float64)
            mean = np.stack([np.bincount(idx, sp[:, j], minlength=n_out) for j in range(2)], axis=1) / count[:, None]
            sub_l = (mean + 0.5) / f - 0.5
        if normals is not None:
            nr = np.asarray(normals, dtype=np.float64)[keep]
            total = np.stack([np.bincount(idx, nr[:, j], minlength=n_out) for j in range(2)], axis=1)
            norm = np.linalg.norm(total, axis=1)
            first = np.full(n_out, -1, np.int64)
            first[idx[::-1]] = np.arange(len(idx))[::-1]
            nrm_l = np.where(norm[:, None] > 1e-9, total / np.maximum(norm, 1e-300)[:, None], nr[first])
    return pooled, sub_l, nrm_l, ignore_l
