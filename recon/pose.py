"""Rigid poses: one 4x4 transform, many parameterisations.

A :class:`Pose` maps model coordinates to the world (camera-1) frame,
``X_world = R @ X_model + t``. Lengths are mm, user-facing angles degrees.
The parameterisations are views of the same matrix:

======================  =====================================  =====================================
name                    parameters                              rotation
======================  =====================================  =====================================
JointTrack JT_EULER_312 x, y, z (mm), z_rot, x_rot, y_rot (deg) R = Rz(z_rot) Rx(x_rot) Ry(y_rot)
KPCA paper              tx, ty, tz (mm), alpha, beta, gamma     R = Rz(gamma) Ry(beta) Rx(alpha)
Autoscoper xyzypr       x, y, z (mm), yaw, pitch, roll (deg)    R = Rz(yaw) Ry(pitch) Rx(roll)
quaternion              (w, x, y, z) scalar first, t (mm)       unit quaternion
rotation vector         axis * angle (rad), t (mm)              exponential map
======================  =====================================  =====================================

scipy's :class:`~scipy.spatial.transform.Rotation` does the rotation algebra;
intrinsic (upper-case) Euler sequences give the matrix products above.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

__all__ = ["Pose", "pose_distance", "interpolate_poses"]


def _as_matrix(matrix) -> np.ndarray:
    m = np.array(matrix, dtype=float)
    if m.shape != (4, 4):
        raise ValueError(f"a pose matrix must be 4x4, got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise ValueError("a pose matrix must be finite")
    if not np.allclose(m[3], [0, 0, 0, 1]):
        raise ValueError(f"the last row of a pose matrix must be [0, 0, 0, 1], got {m[3].tolist()}")
    r = m[:3, :3]
    if not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
        raise ValueError("the rotation block of a pose matrix must be a proper rotation")
    return m


@dataclass(frozen=True, eq=False)
class Pose:
    """A rigid transform model -> world (camera 1), stored as a 4x4 matrix (mm)."""

    matrix: np.ndarray = field(default_factory=lambda: np.eye(4))

    def __post_init__(self):
        m = _as_matrix(self.matrix)
        m.setflags(write=False)
        object.__setattr__(self, "matrix", m)

    # -- construction -------------------------------------------------------
    @classmethod
    def identity(cls) -> "Pose":
        return cls(np.eye(4))

    @classmethod
    def from_rt(cls, rotation, translation_mm) -> "Pose":
        """From a 3x3 rotation matrix (or scipy Rotation) and a translation (mm)."""
        if isinstance(rotation, Rotation):
            rotation = rotation.as_matrix()
        m = np.eye(4)
        m[:3, :3] = rotation
        m[:3, 3] = np.asarray(translation_mm, dtype=float).reshape(3)
        return cls(m)

    @classmethod
    def from_jt_euler312(cls, x, y, z, z_rot_deg, x_rot_deg, y_rot_deg) -> "Pose":
        """JointTrack ``JT_EULER_312``: R = Rz * Rx * Ry, angles in degrees."""
        r = Rotation.from_euler("ZXY", [z_rot_deg, x_rot_deg, y_rot_deg], degrees=True)
        return cls.from_rt(r, [x, y, z])

    @classmethod
    def from_kpca(cls, tx, ty, tz, alpha_deg, beta_deg, gamma_deg) -> "Pose":
        """The KPCA paper's R = Rz(gamma) Ry(beta) Rx(alpha), angles in degrees."""
        r = Rotation.from_euler("ZYX", [gamma_deg, beta_deg, alpha_deg], degrees=True)
        return cls.from_rt(r, [tx, ty, tz])

    @classmethod
    def from_xyzypr(cls, x, y, z, yaw_deg, pitch_deg, roll_deg) -> "Pose":
        """Autoscoper xyzypr: R = Rz(yaw) Ry(pitch) Rx(roll), angles in degrees."""
        r = Rotation.from_euler("ZYX", [yaw_deg, pitch_deg, roll_deg], degrees=True)
        return cls.from_rt(r, [x, y, z])

    @classmethod
    def from_quaternion(cls, wxyz, translation_mm) -> "Pose":
        """From a quaternion (w, x, y, z), normalised here, and a translation (mm)."""
        q = np.asarray(wxyz, dtype=float).reshape(4)
        n = np.linalg.norm(q)
        if not np.isfinite(n) or n < 1e-12:
            raise ValueError(f"quaternion {q.tolist()} has no direction")
        return cls.from_rt(Rotation.from_quat(q / n, scalar_first=True), translation_mm)

    @classmethod
    def from_rotvec(cls, rotvec_rad, translation_mm) -> "Pose":
        """From a rotation vector (axis * angle, radians) and a translation (mm)."""
        return cls.from_rt(Rotation.from_rotvec(np.asarray(rotvec_rad, float).reshape(3)), translation_mm)

    @classmethod
    def from_vector6(cls, rotvec_rad_and_t_mm) -> "Pose":
        """From the 6-vector ``[rx, ry, rz, tx, ty, tz]`` used by optimisers."""
        v = np.asarray(rotvec_rad_and_t_mm, dtype=float).reshape(6)
        return cls.from_rotvec(v[:3], v[3:])

    # -- views --------------------------------------------------------------
    @property
    def rotation(self) -> np.ndarray:
        """The 3x3 rotation block."""
        return self.matrix[:3, :3]

    @property
    def translation_mm(self) -> np.ndarray:
        return self.matrix[:3, 3]

    @property
    def scipy_rotation(self) -> Rotation:
        return Rotation.from_matrix(self.rotation)

    def as_jt_euler312(self) -> np.ndarray:
        """``[x, y, z, z_rot, x_rot, y_rot]`` (mm, deg), JointTrack ``JT_EULER_312``."""
        z, x, y = self.scipy_rotation.as_euler("ZXY", degrees=True)
        return np.concatenate([self.translation_mm, [z, x, y]])

    def as_kpca(self) -> np.ndarray:
        """``[tx, ty, tz, alpha, beta, gamma]`` (mm, deg) for R = Rz(gamma) Ry(beta) Rx(alpha)."""
        gamma, beta, alpha = self.scipy_rotation.as_euler("ZYX", degrees=True)
        return np.concatenate([self.translation_mm, [alpha, beta, gamma]])

    def as_xyzypr(self) -> np.ndarray:
        """``[x, y, z, yaw, pitch, roll]`` (mm, deg), Autoscoper convention."""
        yaw, pitch, roll = self.scipy_rotation.as_euler("ZYX", degrees=True)
        return np.concatenate([self.translation_mm, [yaw, pitch, roll]])

    def as_quaternion(self) -> np.ndarray:
        """Unit quaternion ``(w, x, y, z)`` with w >= 0."""
        q = self.scipy_rotation.as_quat(canonical=True, scalar_first=True)
        return q

    def as_rotvec(self) -> np.ndarray:
        """Rotation vector (radians)."""
        return self.scipy_rotation.as_rotvec()

    def as_vector6(self) -> np.ndarray:
        """``[rx, ry, rz, tx, ty, tz]``: rotation vector (rad) then translation (mm)."""
        return np.concatenate([self.as_rotvec(), self.translation_mm])

    # -- algebra ------------------------------------------------------------
    def __matmul__(self, other: "Pose") -> "Pose":
        """Composition: ``(a @ b)`` applies ``b`` first, then ``a``."""
        if not isinstance(other, Pose):
            return NotImplemented
        return Pose(self.matrix @ other.matrix)

    def compose(self, other: "Pose") -> "Pose":
        return self @ other

    def inverse(self) -> "Pose":
        r = self.rotation
        m = np.eye(4)
        m[:3, :3] = r.T
        m[:3, 3] = -r.T @ self.translation_mm
        return Pose(m)

    def apply(self, points_mm) -> np.ndarray:
        """Transform (N, 3) points (mm)."""
        p = np.asarray(points_mm, dtype=float)
        return p @ self.rotation.T + self.translation_mm

    def distance(self, other: "Pose") -> tuple[float, float]:
        return pose_distance(self, other)

    def allclose(self, other: "Pose", atol_mm: float = 1e-6, atol_deg: float = 1e-6) -> bool:
        dt, dr = pose_distance(self, other)
        return dt <= atol_mm and dr <= atol_deg

    def __repr__(self) -> str:
        v = self.as_jt_euler312()
        return "Pose(jt_euler312=[" + ", ".join(f"{x:.4g}" for x in v) + "])"


def pose_distance(a: Pose, b: Pose) -> tuple[float, float]:
    """Translation distance (mm) and geodesic rotation angle (deg) between two poses."""
    dt = float(np.linalg.norm(a.translation_mm - b.translation_mm))
    rel = a.rotation.T @ b.rotation
    cos = np.clip((np.trace(rel) - 1.0) / 2.0, -1.0, 1.0)
    # arccos is ill-conditioned near 0: use the rotation vector there.
    dr = float(np.degrees(np.linalg.norm(Rotation.from_matrix(rel).as_rotvec()))) if cos > 0.99 else float(np.degrees(np.arccos(cos)))
    return dt, dr


def interpolate_poses(a: Pose, b: Pose, fraction) -> Pose | list[Pose]:
    """Slerp the rotation and linearly interpolate the translation.

    ``fraction`` 0 gives ``a``, 1 gives ``b``; an array of fractions gives a list.
    """
    f = np.atleast_1d(np.asarray(fraction, dtype=float))
    slerp = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([a.rotation, b.rotation])))
    rots = slerp(np.clip(f, 0.0, 1.0)).as_matrix()
    poses = [
        Pose.from_rt(r, (1 - fi) * a.translation_mm + fi * b.translation_mm) for r, fi in zip(rots, f)
    ]
    return poses[0] if np.ndim(fraction) == 0 else poses
