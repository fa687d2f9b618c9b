"""Where along its outline an attenuating bone's image edge lies: a per-point edge-offset model.

Fregly's edge bias: the steepest gradient of a blurred projection of a rounded, attenuating
bone lies *inside* the true outline, by an amount that changes along the outline. Where the
ray skims a thin ridge (the trochlear facet) the transmitted intensity falls slowly and the
edge sits 2-3 px in; along the shaft, ~1.3 px. A constant ``edge_offset_px`` corrects the mean
only. In a single view the variation along the outline is what moves the fitted size, hence
the depth, and it changes with the pose.

The model: the bones' path-length image ``T`` (mm) at the current poses, rendered twice as
fine as the image, turned into the absorbed fraction ``1 - exp(-mu T)`` and blurred with a
Gaussian of ``blur_px`` (the image's own blur and the edge detector's smoothing together);
along each outline point's inward normal, the edge is where that profile rises fastest. Only
the variation about the median is returned (the calibrated constant keeps its meaning), and
points whose profile another bone reaches into (the joint line) keep the constant: there the
image edge may belong to either bone, and predicting it made the fit worse.

Measured (``fluorokin bench pose`` set 2: 30 attenuated Fregly random-knee frames, single
plane, femur and tibia registered together from the issue's starts, constant 1.35 / 1.34 px,
2 cores): femur depth precision 2.26 -> 1.62 mm, rotations 0.33/0.29/0.13 -> 0.23/0.23/0.08
deg, in-plane 0.11/0.12 -> 0.08/0.08 mm; tibia depth 0.88 -> 0.79 mm; no gross failures either
way. At the true poses the image edges scatter 0.81 -> 0.55 px about the outline where a ridge
forms it (frame 17's femur). Settings, measured from the true poses (femur alone, 1x render):
``mu`` 0.02 / 0.05 / 0.1 per mm gave 2.43 / 2.29 / 2.42 mm, ``blur_px`` 1.2 / 1.8 / 2.5 gave
2.44 / 2.29 / 2.41 mm, a linear profile (no exp) 3.1 mm. For flat-shaded images and saturating
metal the edge is on the outline: keep the constant (on a flat-shaded block the model costs
2 deg).
"""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
from scipy.spatial import cKDTree

from .camera import Camera
from .features import sample_map
from .render import thickness_image

__all__ = ["edge_offset_variation"]


def edge_offset_variation(meshes, poses, camera: Camera, uv_px: np.ndarray, outward_px: np.ndarray, *,
                          outline_of: int = 0, attenuation_per_mm: float = 0.05, blur_px: float = 1.8,
                          search_px: tuple[float, float] = (-1.5, 4.5), step_px: float = 0.25,
                          limits_px: tuple[float, float] = (-2.0, 3.0), smooth_points: int = 5,
                          supersample: int = 2) -> np.ndarray:
    """Per outline point, how much further inside (px, + inward) than the median its image
    edge is predicted to lie.

    Parameters
    ----------
    meshes, poses : every bone in the frame (closed meshes; :class:`recon.pose.Pose` or 4x4
        model -> camera-1 matrices).
    camera : the view.
    uv_px : (N, 2) projected outline points of bone ``outline_of`` in that view.
    outward_px : (N, 2) their outward unit normals in the image.
    outline_of : the index in ``meshes`` of the bone the points belong to. Where another bone
        reaches into a point's profile (the joint line: condyles against the plateau) the
        image edge belongs to either bone and the point keeps the constant (variation 0).
    attenuation_per_mm, blur_px : the profile model (see the module notes).
    search_px : the range along the normal searched for the steepest rise (px, + inward).
    limits_px : the variation is clipped to this range.
    supersample : the path lengths are rendered on a grid this many times finer than the
        image's (a square-root rim profile sampled at pixel centres and interpolated moves the
        steepest rise by the sub-pixel phase of the outline: +/-0.37 px round a sphere at 1x,
        +/-0.07 px at 2x).
    smooth_points : the median over this many nearest outline points (in the image) is taken,
        which removes the remaining noise of the steepest-rise search (1 = none).
    """
    uv = np.asarray(uv_px, float).reshape(-1, 2)
    out = np.asarray(outward_px, float).reshape(-1, 2)
    if len(uv) == 0:
        return np.zeros(0)
    if not attenuation_per_mm > 0 or not blur_px > 0 or not step_px > 0:
        raise ValueError("attenuation_per_mm, blur_px and step_px must be positive")
    f = int(supersample)
    if f < 1:
        raise ValueError(f"supersample must be >= 1, got {supersample}")
    if not 0 <= int(outline_of) < len(meshes):
        raise ValueError(f"outline_of must index the {len(meshes)} meshes, got {outline_of}")
    # profiles reach past the image border: render a canvas `margin` px wider on every side,
    # f times finer (pixel centre u -> f (u + margin) + (f - 1) / 2)
    margin = int(np.ceil(max(abs(search_px[0]), abs(search_px[1])) + 3.0 * blur_px))
    fine = replace(camera, width=(camera.width + 2 * margin) * f, height=(camera.height + 2 * margin) * f,
                   fx=camera.fx * f, fy=camera.fy * f, cx=(camera.cx + margin) * f + (f - 1) / 2.0,
                   cy=(camera.cy + margin) * f + (f - 1) / 2.0, skew=camera.skew * f)
    paths = [thickness_image(mesh, p.matrix if hasattr(p, "matrix") else np.asarray(p, float), fine)
             for mesh, p in zip(meshes, poses)]
    absorbed = (1.0 - np.exp(-float(attenuation_per_mm) * sum(paths))).astype(np.float32)
    profile_image = cv2.GaussianBlur(absorbed, (0, 0), float(blur_px) * f)
    others = sum((p for i, p in enumerate(paths) if i != int(outline_of)), np.zeros_like(paths[0]))
    depths = np.arange(search_px[0], search_px[1] + 1e-9, step_px)
    uv_fine = (uv + margin) * f + (f - 1) / 2.0
    along = uv_fine[:, None, :] - (depths * f)[None, :, None] * out[:, None, :]  # (N, depths, 2)
    profiles = sample_map(profile_image, along, outside=None)
    shared = sample_map(others, along, outside=None).max(axis=1) > 0
    rise = np.gradient(profiles, depths, axis=1)
    j = np.clip(np.argmax(rise, axis=1), 1, len(depths) - 2)
    rows = np.arange(len(j))
    y0, y1, y2 = rise[rows, j - 1], rise[rows, j], rise[rows, j + 1]
    curvature = y0 - 2.0 * y1 + y2
    vertex = np.where(np.abs(curvature) > 1e-12, 0.5 * (y0 - y2) / np.where(curvature == 0, 1.0, curvature), 0.0)
    edge = depths[j] + np.clip(vertex, -1.0, 1.0) * step_px
    outline = np.linalg.norm(out, axis=1) > 0  # internal contours have no outward side
    inside = (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] <= camera.width - 1) & (uv[:, 1] <= camera.height - 1)
    own = outline & ~shared
    ref = own & inside
    centre = float(np.median(edge[ref])) if ref.any() else (float(np.median(edge[own])) if own.any() else 0.0)
    variation = np.clip(edge - centre, *limits_px)
    variation[~own] = 0.0
    k = min(int(smooth_points), len(uv))
    if k > 1:
        _, near = cKDTree(uv).query(uv, k=k)
        variation = np.median(variation[near], axis=1)
        if ref.any():  # the smoothing moves the median: about it again, as documented
            variation -= np.median(variation[ref])
    variation[~own] = 0.0
    return variation
