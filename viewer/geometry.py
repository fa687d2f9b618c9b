"""Scene geometry of the viewer: detector planes, clicks on them, gizmo <-> pose, colour maps.

Pure numpy (no viser), so it is tested without a browser.

The world is camera 1's frame (the study's pose frame), in mm. Each X-ray camera is drawn
as its source (the projection centre) and its detector: the frame image lies on a plane
perpendicular to the principal ray at ``detector_distance_mm`` from the source (the
principal distance when the calibration gives the pixel pitch, else 1000 mm), oriented
like the camera's OpenCV frame (image +x = camera x, image +y = camera y), so that a
pixel ``(u, v)`` sits at ``((u - cx) / fx * d, (v - cy) / fy * d, d)`` in camera
coordinates and the model's projected contour lands on the image where the X-ray
shadow is.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from recon.camera import Camera
from recon.pose import Pose

__all__ = ["Detector", "detector_for", "wxyz_from_matrix", "matrix_from_wxyz_position", "gizmo_matrix",
           "pose_from_gizmo", "nudge_pose", "diverging_colours", "DEFAULT_DETECTOR_MM"]

DEFAULT_DETECTOR_MM = 1000.0


def wxyz_from_matrix(rotation: np.ndarray) -> np.ndarray:
    x, y, z, w = Rotation.from_matrix(np.asarray(rotation, float)[:3, :3]).as_quat()
    return np.array([w, x, y, z])


def matrix_from_wxyz_position(wxyz, position) -> np.ndarray:
    w, x, y, z = (float(v) for v in wxyz)
    m = np.eye(4)
    m[:3, :3] = Rotation.from_quat([x, y, z, w]).as_matrix()
    m[:3, 3] = np.asarray(position, float)
    return m


@dataclass(frozen=True)
class Detector:
    """One camera's detector plane in the world."""

    camera: Camera
    distance_mm: float

    @property
    def rotation(self) -> np.ndarray:
        """Camera -> world rotation (the plane's orientation; columns: image right, image down, beam)."""
        return self.camera.camera_to_world[:3, :3]

    @property
    def source(self) -> np.ndarray:
        return self.camera.source_position_mm

    @property
    def size_mm(self) -> tuple[float, float]:
        c, d = self.camera, self.distance_mm
        return c.width / c.fx * d, c.height / c.fy * d

    def pixel_to_camera(self, uv) -> np.ndarray:
        c, d = self.camera, self.distance_mm
        uv = np.asarray(uv, float).reshape(-1, 2)
        return np.stack([(uv[:, 0] - c.cx) / c.fx * d, (uv[:, 1] - c.cy) / c.fy * d, np.full(len(uv), d)], axis=1)

    def pixel_to_world(self, uv) -> np.ndarray:
        return self.pixel_to_camera(uv) @ self.rotation.T + self.source

    @property
    def centre(self) -> np.ndarray:
        """World position of the image centre (the node position of the image)."""
        c = self.camera
        return self.pixel_to_world([((c.width - 1) / 2.0, (c.height - 1) / 2.0)])[0]

    @property
    def corners(self) -> np.ndarray:
        """World positions of the four outer image corners (top-left, top-right, bottom-right, bottom-left)."""
        c = self.camera
        uv = [(-0.5, -0.5), (c.width - 0.5, -0.5), (c.width - 0.5, c.height - 0.5), (-0.5, c.height - 0.5)]
        return self.pixel_to_world(uv)

    def frustum_segments(self) -> np.ndarray:
        """(8, 2, 3) line segments: source to each corner, and the detector outline."""
        k = self.corners
        s = self.source
        return np.array([[s, k[i]] for i in range(4)] + [[k[i], k[(i + 1) % 4]] for i in range(4)])

    def ray_to_pixel(self, origin, direction) -> np.ndarray | None:
        """Where a world ray meets the detector plane, as ``(u, v)`` pixels; None if it misses the plane."""
        o = np.asarray(origin, float)
        d = np.asarray(direction, float)
        n = self.rotation[:, 2]
        denom = float(d @ n)
        if abs(denom) < 1e-12:
            return None
        s = float((self.centre - o) @ n) / denom
        if s <= 0:
            return None
        hit = o + s * d
        p = (hit - self.source) @ self.rotation  # camera coordinates
        c, dist = self.camera, self.distance_mm
        return np.array([p[0] / dist * c.fx + c.cx, p[1] / dist * c.fy + c.cy])

    def view_fov_rad(self) -> float:
        """Vertical field of view that shows the whole detector from the source (radians)."""
        c = self.camera
        return float(2.0 * np.arctan2(c.height / 2.0, c.fy))


def detector_for(camera: Camera, fallback_mm: float = DEFAULT_DETECTOR_MM) -> Detector:
    """The detector at the principal distance; without a pixel pitch (MayaCam) at ``fallback_mm``."""
    pd = camera.principal_distance_mm
    return Detector(camera, float(pd) if pd and np.isfinite(pd) and pd > 0 else float(fallback_mm))


def gizmo_matrix(pose: Pose, centre_model) -> np.ndarray:
    """The gizmo's world transform for a bone pose: the pose moved to the model's centre (rotations about it)."""
    m = pose.matrix.copy()
    m[:3, 3] = pose.matrix[:3, :3] @ np.asarray(centre_model, float) + pose.matrix[:3, 3]
    return m


def pose_from_gizmo(wxyz, position, centre_model) -> Pose:
    g = matrix_from_wxyz_position(wxyz, position)
    m = g.copy()
    m[:3, 3] = g[:3, 3] - g[:3, :3] @ np.asarray(centre_model, float)
    return Pose(m)


def nudge_pose(pose: Pose, centre_model, view_rotation: np.ndarray, dof: int, amount: float) -> Pose:
    """Nudge a pose along / about the view axes through the model centre.

    ``dof`` 0-2: translation along view x, y, z (mm); 3-5: rotation about view x, y, z (deg).
    ``view_rotation``: camera -> world rotation of the view (columns are its axes in the world).
    """
    axis = np.asarray(view_rotation, float)[:, dof % 3]
    g = gizmo_matrix(pose, centre_model)
    if dof < 3:
        g[:3, 3] += axis * amount
    else:
        r = Rotation.from_rotvec(axis * np.radians(amount)).as_matrix()
        g[:3, :3] = r @ g[:3, :3]
    m = g.copy()
    m[:3, 3] = g[:3, 3] - g[:3, :3] @ np.asarray(centre_model, float)
    return Pose(m)


def diverging_colours(values, limit: float | None = None) -> tuple[np.ndarray, float]:
    """Per-value RGB uint8 on a blue-white-red scale symmetric about 0; returns (colours, limit)."""
    v = np.asarray(values, float)
    if limit is None:
        finite = np.abs(v[np.isfinite(v)])
        limit = float(np.percentile(finite, 99)) if finite.size else 1.0
    limit = max(float(limit), 1e-6)
    t = np.clip(np.nan_to_num(v) / limit, -1.0, 1.0)
    blue, white, red = np.array([33, 102, 172.]), np.array([247, 247, 247.]), np.array([178, 24, 43.])
    out = np.where(t[:, None] < 0, white + (-t[:, None]) * (blue - white), white + t[:, None] * (red - white))
    return np.clip(np.round(out), 0, 255).astype(np.uint8), limit


def colour_bar_html(limit: float, title: str = "signed distance (mm)") -> str:
    """A small horizontal colour bar for :func:`diverging_colours`."""
    return (
        f'<div style="font-size:0.8em">{title}'
        '<div style="height:12px;border-radius:3px;margin:2px 0;'
        'background:linear-gradient(to right,rgb(33,102,172),rgb(247,247,247),rgb(178,24,43))"></div>'
        f'<div style="display:flex;justify-content:space-between"><span>&minus;{limit:.2f}</span><span>0</span>'
        f'<span>+{limit:.2f}</span></div></div>'
    )
