"""Drawing projected model contours over a frame (for review images and the viewer)."""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["BONE_COLOURS", "bone_colour", "to_display_rgb", "draw_segments", "draw_points", "draw_overlay"]

#: One distinct colour per bone (RGB), used by the CLI overlay and the viewer alike.
BONE_COLOURS = {
    "femur": (255, 80, 40),
    "tibia": (40, 200, 255),
    "fibula": (255, 220, 40),
    "patella": (200, 80, 255),
}
_FALLBACK_COLOURS = [(80, 255, 80), (255, 80, 200), (255, 160, 0), (0, 160, 255)]

# cv2 draws at integer coordinates; a shift of 4 bits gives 1/16 px precision.
_SHIFT = 4


def bone_colour(bone: str, index: int = 0) -> tuple[int, int, int]:
    return BONE_COLOURS.get(bone, _FALLBACK_COLOURS[index % len(_FALLBACK_COLOURS)])


def to_display_rgb(image: np.ndarray) -> np.ndarray:
    """A grey frame (any dtype) as uint8 RGB, stretched between its 0.5 and 99.5 percentiles."""
    image = np.asarray(image)
    if image.ndim == 3:
        image = image[..., :3].mean(axis=2)
    if image.dtype == np.uint8:
        grey = image
    else:
        lo, hi = np.percentile(image, [0.5, 99.5])
        scale = 255.0 / (hi - lo) if hi > lo else 1.0
        grey = np.clip((image.astype(np.float64) - lo) * scale, 0, 255).astype(np.uint8)
    return np.repeat(grey[..., None], 3, axis=2)


def draw_segments(rgb: np.ndarray, segments_px: np.ndarray, colour, thickness_px: int = 1) -> np.ndarray:
    """Draw (E, 2, 2) line segments ((col, row) pixel-centre coordinates) anti-aliased, in place."""
    segments = np.asarray(segments_px, dtype=float).reshape(-1, 2, 2)
    finite = np.all(np.isfinite(segments), axis=(1, 2))
    fixed = np.round(segments[finite] * (1 << _SHIFT)).astype(np.int32)
    cv2.polylines(rgb, list(fixed), isClosed=False, color=tuple(int(c) for c in colour),
                  thickness=thickness_px, lineType=cv2.LINE_AA, shift=_SHIFT)
    return rgb


def draw_points(rgb: np.ndarray, points_px: np.ndarray, colour, radius_px: int = 3) -> np.ndarray:
    """Draw (N, 2) points as small circles, in place."""
    for col, row in np.asarray(points_px, dtype=float).reshape(-1, 2):
        if np.isfinite(col) and np.isfinite(row):
            centre = (int(round(col * (1 << _SHIFT))), int(round(row * (1 << _SHIFT))))
            cv2.circle(rgb, centre, radius_px << _SHIFT, tuple(int(c) for c in colour), 1, cv2.LINE_AA, _SHIFT)
    return rgb


def draw_overlay(image: np.ndarray, camera, models, thickness_px: int = 1) -> np.ndarray:
    """The frame as RGB with each model's projected occluding contour drawn in its bone's colour.

    ``models``: iterable of ``(bone_name, SurfaceMesh, pose)``, pose model -> world.
    """
    from .render import occluding_contour  # render pulls in numba; import on use

    rgb = to_display_rgb(image)
    for index, (bone, mesh, pose) in enumerate(models):
        contour = occluding_contour(mesh, pose, camera)
        draw_segments(rgb, contour.points_px, bone_colour(bone, index), thickness_px)
    return rgb
