"""A DRR-like similarity: normalised cross-correlation of a rendered attenuation image with the frame.

The intensity-based approach of Autoscoper (Brown University's XROMM tracker) renders a
digitally reconstructed radiograph (DRR) of the bone at the candidate pose and scores its
normalised cross-correlation (NCC) with the radiograph; here the cost to minimise is
``1 - NCC`` (issue 3 item 1(d)). This is modelled on that approach, not a port of Autoscoper's
code. Autoscoper ray-casts a CT volume; here the bone is a closed surface mesh of uniform
density, so the DRR is built from the path length of each pixel's ray through the mesh
(:func:`recon.render.thickness_image`), i.e. a homogeneous-bone DRR. It is for comparison
with the feature-based costs. Register with it through :func:`recon.energy.register_energy`.

:class:`DrrNccCost` per view:

1. ``L`` (mm): the sum over the bones of the path length through each mesh, rendered only over
   the region of interest (ROI): the box covered by the bones' projections, grown by
   ``margin_px``, clipped to the image (:func:`recon.energy.projection_roi`).
2. The DRR, a transmission image ``T = exp(-mu L)`` with ``mu = mu_per_mm`` (1/mm, default
   0.03: between cancellous and cortical bone at ~50 keV). Bone is dark in the frames as in
   ``T``, so the NCC of a good fit is positive. NCC is invariant to an affine change of
   either image's intensity, so only ``mu``'s shape of ``exp`` matters, not the display
   mapping's offset and gain.
3. Both images are high-pass filtered, ``X - G * X`` with a Gaussian ``G`` of
   ``highpass_sigma_px`` (default 4 px; 0 turns it off). Autoscoper, too, offers filters on both
   images before the correlation (Sobel, contrast, ...); here the filter removes what a
   bone-only DRR cannot explain -- the soft tissue's slow shading, the display curve's offset
   -- which otherwise biases the optimum by ~1 mm and ~1 deg on the synthetic frames. The frame
   is filtered once; the DRR over the ROI (whose margin is at least ``3 sigma + 2`` px).
4. ``NCC = sum (T - mean T)(I - mean I) / sqrt(sum (T - mean T)^2 sum (I - mean I)^2)`` over
   the ROI pixels (``roi="box"``, default: the outline and the background around it count, so
   a model cannot escape into a flat area), or only over the pixels the DRR covers (``roi=
   "mask"``, ``L > 0``: the DRR's own support). ``I`` is the frame as a fraction of full
   scale. A constant image or an empty ROI gives ``NCC = 0``.

``total = mean over views of (1 - NCC)``, dimensionless in [0, 2], 0 for a perfect match; terms
``{"ncc": total}``, scores ``{"NCC": mean NCC, "NCC/<camera>": per view}``.

The meshes must be closed and wound outward (:func:`recon.render.thickness_image`). Poses are
:class:`recon.costs.BoneState` (rigid). Cost: one path-length rasterisation per bone and view
over the ROI plus an O(ROI) correlation (numba).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numba
import numpy as np

from .camera import Camera
from .costs import BoneState
from .energy import EnergyValue, Roi, projection_roi, render_in_roi
from .hybrid import unit_intensity
from .mesh import SurfaceMesh
from .render import thickness_image

__all__ = ["DrrNccCost", "ncc", "drr_image"]


@numba.njit(cache=True, nogil=True)
def _ncc_kernel(a, b, support, use_support):  # pragma: no cover - numba
    h, w = a.shape
    n = 0
    sa = 0.0
    sb = 0.0
    for r in range(h):
        for c in range(w):
            if use_support and not support[r, c]:
                continue
            sa += a[r, c]
            sb += b[r, c]
            n += 1
    if n < 2:
        return 0.0, n
    ma = sa / n
    mb = sb / n
    saa = 0.0
    sbb = 0.0
    sab = 0.0
    for r in range(h):
        for c in range(w):
            if use_support and not support[r, c]:
                continue
            da = a[r, c] - ma
            db = b[r, c] - mb
            saa += da * da
            sbb += db * db
            sab += da * db
    den = math.sqrt(saa * sbb)
    if not den > 1e-12:
        return 0.0, n
    return sab / den, n


def ncc(a, b, support=None) -> float:
    """Normalised cross-correlation of two equally shaped images (over ``support`` if given);
    0 when either is constant there."""
    a = np.ascontiguousarray(a, dtype=np.float32)
    b = np.ascontiguousarray(b, dtype=np.float32)
    if a.shape != b.shape:
        raise ValueError(f"images of different shapes {a.shape} and {b.shape}")
    if support is None:
        return float(_ncc_kernel(a, b, np.zeros((1, 1), np.bool_), False)[0])
    s = np.ascontiguousarray(support, dtype=np.bool_)
    if s.shape != a.shape:
        raise ValueError(f"the support mask has shape {s.shape}, the images {a.shape}")
    return float(_ncc_kernel(a, b, s, True)[0])


def drr_image(meshes: Sequence[SurfaceMesh], states: Sequence[BoneState], camera: Camera, roi: Roi, *,
              mu_per_mm: float = 0.03) -> tuple[np.ndarray, np.ndarray]:
    """``(T, L)`` over ``roi``: the transmission DRR ``exp(-mu L)`` and the summed path length ``L`` (mm)."""
    path = np.zeros((max(roi.height, 0), max(roi.width, 0)), np.float32)
    if not roi.empty:
        for mesh, s in zip(meshes, states):
            if s.scale != 1.0:
                raise ValueError("the DRR cost is rigid: bone states must have scale 1")
            path += render_in_roi(thickness_image, mesh, s.pose, camera, roi)
    return np.exp(-np.float32(mu_per_mm) * path), path


class DrrNccCost:
    """``1 - NCC`` between a homogeneous-bone DRR of ``meshes`` and each view's frame (see the module notes).

    Parameters
    ----------
    meshes : one or two closed bone meshes (rendered together into one DRR per view).
    cameras, images : one or two cameras and their frames (2-D uint8/uint16, or float 0..1).
    mu_per_mm : attenuation coefficient of the DRR (1/mm).
    highpass_sigma_px : the high-pass filter's Gaussian (px), 0 for none.
    margin_px : the ROI's margin around the projections (at least ``3 highpass_sigma_px + 2``).
    roi : "box" or "mask" (see the module notes).
    """

    def __init__(self, meshes: Sequence[SurfaceMesh], cameras: Sequence[Camera], images, *,
                 mu_per_mm: float = 0.03, highpass_sigma_px: float = 4.0, margin_px: int = 10, roi: str = "box"):
        self.meshes = list(meshes)
        self.cameras = list(cameras)
        images = list(images)
        if not self.meshes or not self.cameras:
            raise ValueError("need at least one mesh and one camera")
        if len(images) != len(self.cameras):
            raise ValueError(f"{len(self.cameras)} cameras but {len(images)} images")
        self.images = []
        for cam, img in zip(self.cameras, images):
            u = unit_intensity(img)
            if u.shape != (cam.height, cam.width):
                raise ValueError(f"camera {cam.name!r}: the image is {u.shape[1]}x{u.shape[0]} px but the calibration "
                                 f"is for {cam.width}x{cam.height} px images")
            self.images.append(u)
        for mesh in self.meshes:
            if not mesh.is_closed:
                raise ValueError(f"{mesh.name}: the DRR needs a closed mesh (path lengths through it)")
        if not (math.isfinite(mu_per_mm) and mu_per_mm > 0):
            raise ValueError(f"mu_per_mm must be a positive number, got {mu_per_mm!r}")
        if roi not in ("box", "mask"):
            raise ValueError(f"roi must be 'box' or 'mask', got {roi!r}")
        if int(margin_px) < 0:
            raise ValueError("margin_px must be >= 0")
        if not (math.isfinite(highpass_sigma_px) and highpass_sigma_px >= 0):
            raise ValueError(f"highpass_sigma_px must be a number >= 0, got {highpass_sigma_px!r}")
        self.mu_per_mm = float(mu_per_mm)
        self.highpass_sigma_px = float(highpass_sigma_px)
        self.margin_px = max(int(margin_px), int(math.ceil(3 * self.highpass_sigma_px)) + 2 if highpass_sigma_px else 0)
        self.frames = [self._filter(u) for u in self.images]
        self.roi = roi

    def _filter(self, image: np.ndarray) -> np.ndarray:
        if self.highpass_sigma_px == 0:
            return image
        return image - cv2.GaussianBlur(image, (0, 0), self.highpass_sigma_px, borderType=cv2.BORDER_REFLECT)

    def view_roi(self, states: Sequence[BoneState], v: int) -> Roi:
        cam = self.cameras[v]
        roi = Roi(0, 0, 0, 0)
        for mesh, s in zip(self.meshes, states):
            roi = roi.union(projection_roi(mesh, s, cam, self.margin_px))
        return roi

    def evaluate(self, states: Sequence[BoneState]) -> EnergyValue:
        states = [s if isinstance(s, BoneState) else BoneState(s) for s in states]
        if len(states) != len(self.meshes):
            raise ValueError(f"expected {len(self.meshes)} bone states, got {len(states)}")
        values = {}
        for v, cam in enumerate(self.cameras):
            roi = self.view_roi(states, v)
            if roi.empty:
                values[cam.name or f"cam{v + 1}"] = 0.0
                continue
            drr, path = drr_image(self.meshes, states, cam, roi, mu_per_mm=self.mu_per_mm)
            frame = self.frames[v][roi.slices]
            values[cam.name or f"cam{v + 1}"] = ncc(self._filter(drr), frame, path > 0 if self.roi == "mask" else None)
        mean = float(np.mean(list(values.values())))
        total = 1.0 - mean
        scores = {"NCC": mean, **{f"NCC/{k}": x for k, x in values.items()}}
        return EnergyValue(total, {"ncc": total}, scores)
