"""Pinhole X-ray cameras: intrinsics, extrinsics, projection, back-projection, distortion.

Frames and units
----------------
* World frame: camera 1's frame, the frame poses are expressed in (mm).
* Each camera holds ``world_to_camera``, a 4x4 transform from the world frame to its
  own *OpenCV* frame (x right, y down, z forward, the X-ray source at the origin).
* A JointTrack ``JT_INTCALIB`` camera's native frame has the source at the origin,
  y up and the beam along -z; its ``world_to_camera`` is ``diag(1, -1, -1, 1)`` when
  that frame is the world. :func:`jointtrack_camera` builds it.
* Pixels: origin top-left, x (column) right, y (row) down, pixel centres at integers.
  JointTrack's published formula puts the image centre at ``W/2`` (a pixel corner);
  we subtract 0.5 so it is ``(W-1)/2`` in our convention.
* Distortion (image intensifier pincushion) is a Brown-Conrady polynomial in
  normalised image coordinates ``((u-cx)/fx, (v-cy)/fy)``: ``distort`` maps ideal
  to observed pixels, ``undistort`` inverts it iteratively.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

__all__ = ["Distortion", "Camera", "jointtrack_camera", "jointtrack_principal_point_mm", "rebase_to_first_camera", "JOINTTRACK_TO_OPENCV"]

#: JointTrack source frame (y up, beam along -z) -> OpenCV camera frame (y down, z forward).
JOINTTRACK_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclass(frozen=True)
class Distortion:
    """Radial (k1, k2, k3) and tangential (p1, p2) distortion, OpenCV's ordering and meaning.

    Positive ``k1`` is pincushion (points move outward), negative is barrel.
    """

    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    k3: float = 0.0

    @property
    def coefficients(self) -> np.ndarray:
        """``[k1, k2, p1, p2, k3]`` as OpenCV expects them."""
        return np.array([self.k1, self.k2, self.p1, self.p2, self.k3], dtype=float)

    @property
    def is_identity(self) -> bool:
        return not np.any(self.coefficients)

    def distort_normalised(self, xy) -> np.ndarray:
        """Ideal normalised coordinates (N, 2) -> distorted normalised coordinates."""
        xy = np.asarray(xy, dtype=float)
        x, y = xy[..., 0], xy[..., 1]
        r2 = x * x + y * y
        radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3))
        xd = x * radial + 2 * self.p1 * x * y + self.p2 * (r2 + 2 * x * x)
        yd = y * radial + self.p1 * (r2 + 2 * y * y) + 2 * self.p2 * x * y
        return np.stack([xd, yd], axis=-1)

    def undistort_normalised(self, xy_distorted, iterations: int = 30, tol: float = 1e-12) -> np.ndarray:
        """Invert :meth:`distort_normalised` by fixed-point iteration (as OpenCV does)."""
        xyd = np.asarray(xy_distorted, dtype=float)
        xy = xyd.copy()
        for _ in range(iterations):
            err = self.distort_normalised(xy) - xyd
            xy = xy - err
            if np.max(np.abs(err), initial=0.0) < tol:
                break
        return xy


@dataclass(frozen=True, eq=False)
class Camera:
    """A pinhole X-ray camera.

    Parameters
    ----------
    width, height : image size in pixels.
    fx, fy : focal lengths in pixels (principal distance / pixel pitch).
    cx, cy : principal point in pixels (pixel-centre-at-integer convention).
    world_to_camera : 4x4 transform world (camera 1) -> this camera's OpenCV frame.
    pixel_pitch_mm : detector pixel size, when known (JointTrack calibrations give it).
    distortion : image-intensifier distortion, or ``None``.
    skew : the K[0, 1] term (pixels), 0 for X-ray detectors.
    name : a label, e.g. ``"cam1"``.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    world_to_camera: np.ndarray = field(default_factory=lambda: np.eye(4))
    pixel_pitch_mm: float | None = None
    distortion: Distortion | None = None
    skew: float = 0.0
    name: str = "cam1"

    def __post_init__(self):
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise ValueError(f"camera {self.name!r}: image size must be positive, got {self.width}x{self.height}")
        for label in ("fx", "fy", "cx", "cy", "skew"):
            value = float(getattr(self, label))
            if not np.isfinite(value):
                raise ValueError(f"camera {self.name!r}: {label} must be finite, got {value}")
        if float(self.fx) <= 0 or float(self.fy) <= 0:
            raise ValueError(f"camera {self.name!r}: focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        if self.pixel_pitch_mm is not None and not (np.isfinite(self.pixel_pitch_mm) and self.pixel_pitch_mm > 0):
            raise ValueError(f"camera {self.name!r}: pixel pitch must be a positive number of mm, got {self.pixel_pitch_mm}")
        m = np.array(self.world_to_camera, dtype=float)
        if m.shape != (4, 4) or not np.all(np.isfinite(m)):
            raise ValueError(f"camera {self.name!r}: world_to_camera must be a finite 4x4 matrix")
        r = m[:3, :3]
        if not np.allclose(r @ r.T, np.eye(3), atol=1e-5) or np.linalg.det(r) <= 0:
            raise ValueError(f"camera {self.name!r}: world_to_camera rotation is not a proper rotation")
        m.setflags(write=False)
        object.__setattr__(self, "world_to_camera", m)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        for label in ("fx", "fy", "cx", "cy", "skew"):
            object.__setattr__(self, label, float(getattr(self, label)))

    # -- construction -------------------------------------------------------
    @classmethod
    def from_K(cls, K, width: int, height: int, world_to_camera=None, **kwargs) -> "Camera":
        """From an OpenCV 3x3 camera matrix (pixels)."""
        K = np.asarray(K, dtype=float)
        if K.shape != (3, 3):
            raise ValueError(f"camera matrix must be 3x3, got shape {K.shape}")
        return cls(
            width=width, height=height, fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2], skew=K[0, 1],
            world_to_camera=np.eye(4) if world_to_camera is None else world_to_camera, **kwargs,
        )

    def with_world_to_camera(self, world_to_camera) -> "Camera":
        return replace(self, world_to_camera=np.asarray(world_to_camera, dtype=float))

    def with_distortion(self, distortion: Distortion | None) -> "Camera":
        return replace(self, distortion=distortion)

    def with_image_size(self, width: int, height: int) -> "Camera":
        """The same camera seen through an image resampled to ``width x height``."""
        sx, sy = width / self.width, height / self.height
        # Pixel centres at integers: a resampling maps u -> (u + 0.5) * s - 0.5.
        return replace(
            self, width=width, height=height, fx=self.fx * sx, fy=self.fy * sy, skew=self.skew * sx,
            cx=(self.cx + 0.5) * sx - 0.5, cy=(self.cy + 0.5) * sy - 0.5,
            pixel_pitch_mm=None if self.pixel_pitch_mm is None else self.pixel_pitch_mm / sx,
        )

    # -- views --------------------------------------------------------------
    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, self.skew, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def image_size(self) -> tuple[int, int]:
        """``(width, height)`` in pixels."""
        return self.width, self.height

    @property
    def principal_distance_mm(self) -> float | None:
        """Source-to-detector distance along the principal ray (needs the pixel pitch)."""
        return None if self.pixel_pitch_mm is None else self.fx * self.pixel_pitch_mm

    @property
    def camera_to_world(self) -> np.ndarray:
        r = self.world_to_camera[:3, :3]
        m = np.eye(4)
        m[:3, :3] = r.T
        m[:3, 3] = -r.T @ self.world_to_camera[:3, 3]
        return m

    @property
    def source_position_mm(self) -> np.ndarray:
        """The X-ray source (projection centre) in world coordinates."""
        return self.camera_to_world[:3, 3]

    @property
    def viewing_direction(self) -> np.ndarray:
        """Unit principal ray direction in world coordinates."""
        return self.camera_to_world[:3, 2]

    # -- projection ---------------------------------------------------------
    def to_camera(self, points_world) -> np.ndarray:
        """World points (N, 3) -> this camera's OpenCV frame (mm)."""
        p = np.asarray(points_world, dtype=float)
        return p @ self.world_to_camera[:3, :3].T + self.world_to_camera[:3, 3]

    def project_camera_points(self, points_cam, apply_distortion: bool = True) -> np.ndarray:
        """Points in this camera's frame (N, 3) -> pixels (N, 2). Points behind the source give NaN."""
        p = np.asarray(points_cam, dtype=float)
        z = p[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xn = np.where(z > 0, p[..., 0] / z, np.nan)
            yn = np.where(z > 0, p[..., 1] / z, np.nan)
        xy = np.stack([xn, yn], axis=-1)
        if apply_distortion and self.distortion is not None and not self.distortion.is_identity:
            xy = self.distortion.distort_normalised(xy)
        u = self.fx * xy[..., 0] + self.skew * xy[..., 1] + self.cx
        v = self.fy * xy[..., 1] + self.cy
        return np.stack([u, v], axis=-1)

    def project(self, points_world, apply_distortion: bool = True) -> np.ndarray:
        """World points (N, 3) in mm -> pixel coordinates (N, 2) (column, row)."""
        return self.project_camera_points(self.to_camera(points_world), apply_distortion)

    def pixels_to_normalised(self, uv, remove_distortion: bool = True) -> np.ndarray:
        uv = np.asarray(uv, dtype=float)
        yn = (uv[..., 1] - self.cy) / self.fy
        xn = (uv[..., 0] - self.cx - self.skew * yn) / self.fx
        xy = np.stack([xn, yn], axis=-1)
        if remove_distortion and self.distortion is not None and not self.distortion.is_identity:
            xy = self.distortion.undistort_normalised(xy)
        return xy

    def backproject(self, uv, remove_distortion: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (N, 2) -> rays in world coordinates: ``(origin (3,), unit directions (N, 3))``.

        Every ray starts at the X-ray source; ``origin + s * direction`` for ``s > 0``
        projects back onto the pixel.
        """
        xy = self.pixels_to_normalised(uv, remove_distortion)
        d_cam = np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], axis=-1)
        d_cam /= np.linalg.norm(d_cam, axis=-1, keepdims=True)
        d_world = d_cam @ self.world_to_camera[:3, :3]  # R^T d for row vectors
        return self.source_position_mm, d_world

    # -- distortion in pixels -----------------------------------------------
    def distort_pixels(self, uv_ideal) -> np.ndarray:
        """Ideal (pinhole) pixel positions -> observed (distorted) pixel positions."""
        if self.distortion is None:
            return np.asarray(uv_ideal, dtype=float).copy()
        xy = self.pixels_to_normalised(uv_ideal, remove_distortion=False)
        return self._normalised_to_pixels(self.distortion.distort_normalised(xy))

    def undistort_pixels(self, uv_observed) -> np.ndarray:
        """Observed (distorted) pixel positions -> ideal pinhole pixel positions."""
        if self.distortion is None:
            return np.asarray(uv_observed, dtype=float).copy()
        return self._normalised_to_pixels(self.pixels_to_normalised(uv_observed, remove_distortion=True))

    def _normalised_to_pixels(self, xy) -> np.ndarray:
        u = self.fx * xy[..., 0] + self.skew * xy[..., 1] + self.cx
        v = self.fy * xy[..., 1] + self.cy
        return np.stack([u, v], axis=-1)

    def undistortion_maps(self) -> tuple[np.ndarray, np.ndarray]:
        """``(map_x, map_y)`` float32 images for ``cv2.remap``: the observed pixel behind each ideal pixel."""
        vv, uu = np.mgrid[0 : self.height, 0 : self.width].astype(float)
        uv = self.distort_pixels(np.stack([uu, vv], axis=-1))
        return uv[..., 0].astype(np.float32), uv[..., 1].astype(np.float32)

    def distortion_maps(self) -> tuple[np.ndarray, np.ndarray]:
        """``(map_x, map_y)`` float32 images for ``cv2.remap``: the ideal pixel behind each observed pixel.

        ``cv2.remap(ideal, map_x, map_y, ...)`` turns an image rendered with the pinhole model
        into the image this (distorted) camera observes. Computed once and cached on the
        camera (it is immutable); the arrays are read-only.
        """
        cached = self.__dict__.get("_distortion_maps")
        if cached is None:
            vv, uu = np.mgrid[0 : self.height, 0 : self.width].astype(float)
            uv = self.undistort_pixels(np.stack([uu, vv], axis=-1))
            cached = (uv[..., 0].astype(np.float32), uv[..., 1].astype(np.float32))
            for a in cached:
                a.setflags(write=False)
            self.__dict__["_distortion_maps"] = cached
        return cached


def jointtrack_camera(
    principal_distance_mm: float,
    pixel_pitch_mm: float,
    width: int,
    height: int,
    principal_point_mm=(0.0, 0.0),
    name: str = "cam1",
) -> Camera:
    """A JointTrack ``JT_INTCALIB`` camera whose native frame is the world frame.

    JointTrack's frame: source at the origin, x right, y up, detector at
    ``z = -principal_distance``. A point projects to
    ``col = -pd X/Z / pitch + W/2 + ppx/pitch``, ``row = H/2 + pd Y/Z / pitch - ppy/pitch``,
    i.e. the principal point offset (ppx, ppy) is measured on the detector from the
    image centre, x right and y up. We then subtract 0.5 px (pixel centres at integers).
    """
    pd, pitch = float(principal_distance_mm), float(pixel_pitch_mm)
    if not (np.isfinite(pd) and pd > 0):
        raise ValueError(f"principal distance must be a positive number of mm, got {principal_distance_mm}")
    if not (np.isfinite(pitch) and pitch > 0):
        raise ValueError(f"pixel pitch must be a positive number of mm, got {pixel_pitch_mm}")
    ppx, ppy = (float(v) for v in principal_point_mm)
    f = pd / pitch
    return Camera(
        width=width, height=height, fx=f, fy=f,
        cx=width / 2.0 - 0.5 + ppx / pitch, cy=height / 2.0 - 0.5 - ppy / pitch,
        world_to_camera=JOINTTRACK_TO_OPENCV, pixel_pitch_mm=pitch, name=name,
    )


def jointtrack_principal_point_mm(camera: Camera) -> tuple[float, float]:
    """Inverse of the principal-point mapping in :func:`jointtrack_camera`."""
    if camera.pixel_pitch_mm is None:
        raise ValueError(f"camera {camera.name!r} has no pixel pitch: it cannot be written as JT_INTCALIB")
    pitch = camera.pixel_pitch_mm
    return (camera.cx - (camera.width / 2.0 - 0.5)) * pitch, ((camera.height / 2.0 - 0.5) - camera.cy) * pitch


def rebase_to_first_camera(cameras) -> list[Camera]:
    """Make camera 1's own frame the world frame (poses are model -> camera 1).

    Each camera's ``world_to_camera`` becomes ``T_i @ inv(T_1)``; camera 1's becomes identity
    (up to the fixed JointTrack axis flip, which is kept: a JointTrack camera's world is its
    native y-up frame).
    """
    cameras = list(cameras)
    if not cameras:
        return []
    first = cameras[0]
    native = JOINTTRACK_TO_OPENCV if np.allclose(first.world_to_camera, JOINTTRACK_TO_OPENCV) else np.eye(4)
    # world_new -> camera1 must equal `native`; so world_new = inv(native) @ T_1 @ world_old.
    world_old_to_new = np.linalg.inv(native) @ first.world_to_camera
    new_to_old = np.linalg.inv(world_old_to_new)
    return [cam.with_world_to_camera(cam.world_to_camera @ new_to_old) for cam in cameras]
