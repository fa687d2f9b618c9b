"""Camera calibration from calibration objects: DLT, resection, bundle adjustment.

* :func:`dlt` -- the 3x4 projection matrix from >= 6 non-coplanar 3-D <-> 2-D bead pairs
  (normalised direct linear transformation, Hartley & Zisserman alg. 7.1);
  :func:`decompose_projection` splits it into a :class:`recon.camera.Camera` (K by RQ
  decomposition, R, t, the sign fixed so that the object lies in front).
* :func:`calibrate_camera` -- single-plane intrinsics and pose from one image of a 3-D
  calibration object (a "cube" of beads): DLT, then Levenberg-Marquardt on the
  reprojection error (``scipy.optimize.least_squares``) over fx, fy (or one f), cx, cy,
  (skew) and the pose, with 3-sigma rejection of mismeasured beads.
* :func:`calibrate_planar` -- intrinsics from >= 3 views of a planar grid at different
  orientations (Zhang's method, through ``cv2.calibrateCamera`` with the distortion fixed at
  zero: distortion is :mod:`recon.distortion`'s job).
* :func:`calibrate_biplane` -- both cameras from one biplane exposure of the cube: DLT per
  camera, then one bundle adjustment of both cameras (and, with ``refine_points``, of the
  bead positions under a prior of ``point_sigma_mm``, which absorbs manufacturing error of
  the cube); the result is expressed with camera 1's frame as the world
  (:func:`recon.camera.rebase_to_first_camera`) and can be written as MayaCam 2.0.
* :func:`match_object` -- which detected bead is which cube bead: from an approximate camera
  (a nominal rig geometry or a previous calibration) project the cube, take mutual nearest
  detections within ``max_distance_px``, resect, re-project, re-match with a tighter
  radius (Zhang's projection-matching loop, applied to calibration).

All pixel coordinates are observed-then-undistorted positions: remove the image
intensifier's distortion first (:class:`recon.distortion.GridWarp`), then calibrate the
pinhole. Errors are :class:`CalibrationError` (a ``ValueError``) subclasses:
:class:`DegenerateGeometryError` (collinear or coplanar beads where a 3-D object is
needed) and :class:`recon.beads.TooFewBeadsError`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from .distortion import _normaliser  # Hartley normalisation, shared with the homography fit
from .beads import BeadDetectionError, TooFewBeadsError
from .camera import Camera, rebase_to_first_camera

__all__ = [
    "CalibrationError", "DegenerateGeometryError", "CameraCalibration", "BiplaneCalibration", "ObjectMatch",
    "dlt", "decompose_projection", "calibrate_camera", "calibrate_planar", "calibrate_biplane", "match_object",
    "reprojection_errors", "check_non_coplanar",
]


class CalibrationError(BeadDetectionError):
    """A calibration that cannot be computed from what was given; the message says what was found."""


class DegenerateGeometryError(CalibrationError):
    """The calibration object's beads cannot determine the camera (collinear or coplanar)."""


def _normalise_3d(points) -> np.ndarray:
    p = np.asarray(points, float)
    c = p.mean(axis=0)
    d = np.sqrt(np.mean(np.sum((p - c) ** 2, axis=1)))
    s = math.sqrt(3.0) / d if d > 0 else 1.0
    t = np.eye(4)
    t[:3, :3] *= s
    t[:3, 3] = -s * c
    return t


def check_non_coplanar(points_mm, *, what: str = "calibration object", tol: float = 1e-3) -> None:
    """Raise :class:`DegenerateGeometryError` if the 3-D points are collinear or coplanar
    (relative to their spread)."""
    p = np.asarray(points_mm, float).reshape(-1, 3)
    if len(p) < 4:
        raise TooFewBeadsError(f"{what}: {len(p)} bead(s); a camera needs at least 6 non-coplanar beads")
    sv = np.linalg.svd(p - p.mean(axis=0), compute_uv=False)
    if sv[1] <= tol * sv[0]:
        raise DegenerateGeometryError(f"{what}: all {len(p)} beads lie on one line (spread {sv[0] / math.sqrt(len(p)):.3g} mm "
                                      "along it, none across): a camera needs beads in 3-D")
    if sv[2] <= tol * sv[0]:
        raise DegenerateGeometryError(f"{what}: all {len(p)} beads lie in one plane: the DLT needs a 3-D object (beads "
                                      "in at least two planes); for a planar grid use several orientations "
                                      "(calibrate_planar) or known intrinsics")


def dlt(points_mm, points_px) -> np.ndarray:
    """The 3x4 projection matrix ``P`` with ``x ~ P X`` from >= 6 non-coplanar pairs (normalised DLT)."""
    X = np.asarray(points_mm, float).reshape(-1, 3)
    x = np.asarray(points_px, float).reshape(-1, 2)
    if len(X) != len(x):
        raise ValueError(f"{len(X)} 3-D points but {len(x)} image points")
    if len(X) < 6:
        raise TooFewBeadsError(f"the DLT needs at least 6 bead correspondences, got {len(X)}")
    check_non_coplanar(X)
    T, U = _normalise_3d(X), _normaliser(x)
    Xn = (np.c_[X, np.ones(len(X))] @ T.T)
    xn = (np.c_[x, np.ones(len(x))] @ U.T)[:, :2]
    n = len(X)
    a = np.zeros((2 * n, 12))
    a[0::2, 0:4] = Xn
    a[0::2, 8:12] = -xn[:, :1] * Xn
    a[1::2, 4:8] = Xn
    a[1::2, 8:12] = -xn[:, 1:] * Xn
    _, sv, vt = np.linalg.svd(a, full_matrices=False)
    if sv[-2] < 1e-12 * sv[0]:
        raise DegenerateGeometryError(f"the {n} bead correspondences do not determine a camera (rank-deficient DLT)")
    p = np.linalg.inv(U) @ vt[-1].reshape(3, 4) @ T
    return p / np.linalg.norm(p[2, :3])


def decompose_projection(P, width: int, height: int, *, name: str = "cam1", pixel_pitch_mm=None) -> Camera:
    """A :class:`Camera` (OpenCV frame, object in front: ``z > 0``) from a 3x4 projection matrix."""
    P = np.asarray(P, float)
    m = P[:, :3]
    if abs(np.linalg.det(m)) < 1e-300:
        raise DegenerateGeometryError("the projection matrix is singular")
    # RQ decomposition of M = K R via QR of the flipped transpose
    flip = np.flipud(np.eye(3))
    q, r = np.linalg.qr((flip @ m).T)
    K = flip @ r.T @ flip
    R = flip @ q.T
    # positive diagonal of K
    d = np.diag(np.sign(np.diag(K)))
    K, R = K @ d, d @ R
    t = np.linalg.solve(K, P[:, 3])
    if np.linalg.det(R) < 0:  # P was determined up to sign: flip it
        R, t = -R, -t
    K = K / K[2, 2]
    w2c = np.eye(4)
    w2c[:3, :3], w2c[:3, 3] = R, t
    u, _, vt = np.linalg.svd(R)
    w2c[:3, :3] = u @ vt
    return Camera.from_K(K, int(width), int(height), world_to_camera=w2c, name=name, pixel_pitch_mm=pixel_pitch_mm)


def reprojection_errors(camera: Camera, points_mm, points_px) -> np.ndarray:
    """(N,) pixel distances between detected and projected beads (pinhole: no distortion)."""
    uv = camera.project(np.asarray(points_mm, float), apply_distortion=False)
    return np.linalg.norm(uv - np.asarray(points_px, float), axis=1)


# ---------------------------------------------------------------------------------------------
# Parameter vectors
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Intrinsics:
    square: bool
    skew: bool

    def size(self) -> int:
        return (3 if self.square else 4) + (1 if self.skew else 0)

    def pack(self, cam: Camera) -> np.ndarray:
        f = [0.5 * (cam.fx + cam.fy)] if self.square else [cam.fx, cam.fy]
        return np.array(f + [cam.cx, cam.cy] + ([cam.skew] if self.skew else []), float)

    def unpack(self, v) -> tuple:
        if self.square:
            fx = fy = v[0]
            rest = v[1:]
        else:
            fx, fy = v[0], v[1]
            rest = v[2:]
        cx, cy = rest[0], rest[1]
        skew = rest[2] if self.skew else 0.0
        return fx, fy, cx, cy, skew


def _project(params_intr, rvec, tvec, X):
    fx, fy, cx, cy, skew = params_intr
    R = Rotation.from_rotvec(rvec).as_matrix()
    pc = X @ R.T + tvec
    z = pc[:, 2]
    xn, yn = pc[:, 0] / z, pc[:, 1] / z
    return np.stack([fx * xn + skew * yn + cx, fy * yn + cy], axis=1)


def _camera_from(intr: _Intrinsics, v_intr, rvec, tvec, size, name, pitch) -> Camera:
    fx, fy, cx, cy, skew = intr.unpack(v_intr)
    m = np.eye(4)
    m[:3, :3] = Rotation.from_rotvec(rvec).as_matrix()
    m[:3, 3] = tvec
    return Camera(width=int(size[0]), height=int(size[1]), fx=fx, fy=fy, cx=cx, cy=cy, skew=skew,
                  world_to_camera=m, name=name, pixel_pitch_mm=pitch)


def _std_from_jacobian(jac, residuals, n_params) -> np.ndarray:
    m = len(residuals)
    dof = max(m - n_params, 1)
    s2 = float(residuals @ residuals) / dof
    try:
        cov = np.linalg.pinv(jac.T @ jac) * s2
    except np.linalg.LinAlgError:
        return np.full(n_params, np.nan)
    return np.sqrt(np.maximum(np.diag(cov), 0.0))


# ---------------------------------------------------------------------------------------------
# Single camera
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class CameraCalibration:
    """One calibrated camera: ``camera`` (world = the calibration object's frame), the per-bead
    reprojection ``residuals_px`` (N,), the ``inliers`` (N,) kept by the 3-sigma rejection,
    ``rms_px`` over the inliers, and ``std`` the parameter standard deviations (``fx``, ``fy``,
    ``cx``, ``cy`` in px; ``rotation_deg`` (3,), ``translation_mm`` (3,))."""

    camera: Camera
    residuals_px: np.ndarray
    inliers: np.ndarray
    rms_px: float
    std: dict = field(default_factory=dict)
    dlt_rms_px: float = float("nan")

    @property
    def n_beads(self) -> int:
        return int(self.inliers.sum())


def calibrate_camera(points_mm, points_px, image_size, *, square_pixels: bool = False, skew: bool = False,
                     reject_sigma: float | None = 3.0, name: str = "cam1", pixel_pitch_mm=None,
                     initial: Camera | None = None) -> CameraCalibration:
    """Intrinsics and pose of one camera from one image of a 3-D calibration object (see the
    module notes). ``points_mm`` (N, 3) in the object's frame, ``points_px`` (N, 2) undistorted
    pixel centres; ``initial`` skips the DLT."""
    X = np.asarray(points_mm, float).reshape(-1, 3)
    x = np.asarray(points_px, float).reshape(-1, 2)
    if len(X) != len(x):
        raise ValueError(f"{len(X)} 3-D points but {len(x)} image points")
    if len(X) < 6:
        raise TooFewBeadsError(f"camera {name!r}: {len(X)} bead correspondence(s); calibration needs at least 6")
    check_non_coplanar(X, what=f"camera {name!r}: the beads matched")
    w, h = (int(v) for v in image_size)
    if initial is None:
        cam0 = decompose_projection(dlt(X, x), w, h, name=name, pixel_pitch_mm=pixel_pitch_mm)
    else:
        cam0 = initial
    dlt_rms = float(np.sqrt(np.mean(reprojection_errors(cam0, X, x) ** 2)))
    intr = _Intrinsics(bool(square_pixels), bool(skew))
    keep = np.ones(len(X), bool)
    v0 = np.concatenate([intr.pack(cam0), Rotation.from_matrix(cam0.world_to_camera[:3, :3]).as_rotvec(),
                         cam0.world_to_camera[:3, 3]])
    ni = intr.size()

    def residual(v, XX, xx):
        return (_project(intr.unpack(v[:ni]), v[ni:ni + 3], v[ni + 3:ni + 6], XX) - xx).ravel()

    for _ in range(5):
        if keep.sum() < 6:
            raise TooFewBeadsError(f"camera {name!r}: only {int(keep.sum())} beads left after outlier rejection")
        sol = least_squares(residual, v0, method="lm", x_scale="jac", args=(X[keep], x[keep]))
        v0 = sol.x
        r = np.linalg.norm(residual(sol.x, X, x).reshape(-1, 2), axis=1)
        if reject_sigma is None:
            break
        sigma = 1.4826 * np.median(r[keep]) + 1e-9
        new = r <= max(float(reject_sigma) * sigma, 1e-6)
        if np.array_equal(new, keep) or new.sum() < max(6, len(X) // 2):
            break
        keep = new
    cam = _camera_from(intr, sol.x[:ni], sol.x[ni:ni + 3], sol.x[ni + 3:], (w, h), name, pixel_pitch_mm)
    std_v = _std_from_jacobian(sol.jac, sol.fun, len(sol.x))
    std = _std_dict(intr, std_v[:ni], std_v[ni:ni + 3], std_v[ni + 3:ni + 6])
    rms = float(np.sqrt(np.mean(r[keep] ** 2)))
    return CameraCalibration(cam, r, keep, rms, std, dlt_rms)


def _std_dict(intr: _Intrinsics, si, sr, st) -> dict:
    names = (["f"] if intr.square else ["fx", "fy"]) + ["cx", "cy"] + (["skew"] if intr.skew else [])
    d = {k: float(v) for k, v in zip(names, si)}
    d["rotation_deg"] = np.degrees(sr).tolist()
    d["translation_mm"] = [float(v) for v in st]
    return d


def calibrate_planar(plane_points_mm, image_points_px, image_size, *, name: str = "cam1",
                     pixel_pitch_mm=None) -> tuple[Camera, float]:
    """Intrinsics from >= 3 views of a planar grid at different orientations (Zhang's method via
    ``cv2.calibrateCamera``, distortion fixed at 0). ``plane_points_mm``: per view (N_k, 2) plate
    coordinates; ``image_points_px``: per view (N_k, 2). Returns ``(camera, rms_px)``; the
    camera's extrinsics are identity (the views' poses are not kept)."""
    if len(plane_points_mm) != len(image_points_px):
        raise ValueError("give the same number of plate and image point sets")
    if len(plane_points_mm) < 3:
        raise TooFewBeadsError(f"planar calibration needs at least 3 views of the grid, got {len(plane_points_mm)}")
    obj, img = [], []
    for k, (pl, ip) in enumerate(zip(plane_points_mm, image_points_px)):
        pl = np.asarray(pl, float).reshape(-1, 2)
        ip = np.asarray(ip, float).reshape(-1, 2)
        if len(pl) < 6:
            raise TooFewBeadsError(f"view {k + 1}: {len(pl)} beads; need at least 6")
        obj.append(np.c_[pl, np.zeros(len(pl))].astype(np.float32))
        img.append(ip.astype(np.float32).reshape(-1, 1, 2))
    w, h = (int(v) for v in image_size)
    flags = (cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST)
    rms, K, _, _, _ = cv2.calibrateCamera(obj, img, (w, h), None, np.zeros(5), flags=flags)
    return Camera.from_K(K, w, h, name=name, pixel_pitch_mm=pixel_pitch_mm), float(rms)


# ---------------------------------------------------------------------------------------------
# Correspondence
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class ObjectMatch:
    """Detected beads matched to calibration-object beads: ``object_index`` (M,) and
    ``detection_index`` (M,), and the camera resected from them."""

    object_index: np.ndarray
    detection_index: np.ndarray
    camera: Camera
    rms_px: float

    def __len__(self) -> int:
        return int(len(self.object_index))


def _align_2d(uv: np.ndarray, d: np.ndarray, radius: float, iterations: int = 8) -> np.ndarray:
    """A 2-D affine map (2x3) taking projected points ``uv`` onto detections ``d``: the translation
    that lines up the most pairs within ``radius`` (every projected-detected pair voting), then
    affine ICP on mutual nearest neighbours."""
    tree = cKDTree(d)
    offsets = (d[None, :, :] - uv[:, None, :]).reshape(-1, 2)
    if len(offsets) > 40000:  # subsample the votes for big sets
        offsets = offsets[np.random.default_rng(0).choice(len(offsets), 40000, replace=False)]
    best, best_n = np.zeros(2), -1
    for off in offsets:
        n = int(np.sum(tree.query(uv + off, distance_upper_bound=radius)[0] < radius))
        if n > best_n:
            best, best_n = off, n
    a = np.c_[np.eye(2), best]
    for _ in range(int(iterations)):
        moved = uv @ a[:, :2].T + a[:, 2]
        dist, j = tree.query(moved)
        back = cKDTree(moved).query(d)[1]
        ok = (dist < radius) & (back[j] == np.arange(len(uv)))
        if ok.sum() < 3:
            break
        src = np.c_[uv[ok], np.ones(int(ok.sum()))]
        a = np.linalg.lstsq(src, d[j[ok]], rcond=None)[0].T
    return a


def match_object(points_mm, detections_px, initial: Camera, *, max_distance_px: float = 8.0,
                 final_distance_px: float = 3.0, rounds: int = 8, min_beads: int = 6) -> ObjectMatch:
    """Which detection is which object bead, starting from an approximate camera (see the module
    notes). The initial camera may be off by tens of pixels: the projected object is first
    aligned with the detections in 2-D (the translation most pairs agree on, then affine ICP);
    then mutual nearest neighbours within ``max_distance_px`` are resected, re-projected and
    re-matched with a radius shrinking to ``final_distance_px``."""
    X = np.asarray(points_mm, float).reshape(-1, 3)
    d = np.asarray(detections_px, float).reshape(-1, 2)
    if len(d) < min_beads:
        raise TooFewBeadsError(f"camera {initial.name!r}: {len(d)} bead(s) detected; calibration needs at least "
                               f"{min_beads}")
    uv0 = initial.project(X, apply_distortion=False)
    finite = np.all(np.isfinite(uv0), axis=1)
    if finite.sum() < min_beads:
        raise CalibrationError(f"camera {initial.name!r}: the initial camera sees only {int(finite.sum())} of the "
                               f"{len(X)} object beads in front of it")
    affine = _align_2d(uv0[finite], d, float(max_distance_px))
    tree = cKDTree(d)
    cam = None
    radius = float(max_distance_px)
    oi = di = prev = np.zeros(0, int)
    rms = float("nan")
    for k in range(int(rounds)):
        if cam is None:
            uv = np.where(finite[:, None], uv0, np.nan) @ affine[:, :2].T + affine[:, 2]
        else:
            uv = cam.project(X, apply_distortion=False)
        ok = np.all(np.isfinite(uv), axis=1)
        safe = np.where(ok[:, None], uv, 1e9)
        dist, nearest = tree.query(safe)
        back = cKDTree(safe).query(d)[1]
        mutual = ok & (back[nearest] == np.arange(len(X))) & (dist <= radius)
        oi, di = np.nonzero(mutual)[0], nearest[mutual]
        if len(oi) < min_beads:
            raise TooFewBeadsError(
                f"camera {initial.name!r}: only {len(oi)} of {len(X)} object beads have a detection within "
                f"{radius:.1f} px of their predicted position ({len(d)} beads detected); check the initial camera")
        try:
            cal = calibrate_camera(X[oi], d[di], initial.image_size, name=initial.name,
                                   pixel_pitch_mm=initial.pixel_pitch_mm)
        except DegenerateGeometryError as exc:
            raise DegenerateGeometryError(f"camera {initial.name!r}: the {len(oi)} matched beads: {exc}") from None
        done = cam is not None and len(oi) == len(prev) and np.array_equal(oi, prev)
        cam, rms, prev = cal.camera, cal.rms_px, oi
        radius = max(float(final_distance_px), min(radius, 6.0 * rms + 1.0))
        if done:
            break
    return ObjectMatch(oi, di, cam, rms)


# ---------------------------------------------------------------------------------------------
# Biplane bundle adjustment
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class BiplaneCalibration:
    """Two (or more) cameras calibrated together.

    ``cameras``: world = camera 1's frame (what MayaCam files hold); ``object_cameras``: world
    = the calibration object's frame; ``object_to_world``: 4x4 object -> camera-1 frame;
    ``rms_px`` per camera (inliers), ``residuals_px`` per camera, ``inliers`` per camera;
    ``point_corrections_mm`` (N, 3) when the bead positions were refined; ``std`` per camera.
    """

    cameras: list
    object_cameras: list
    object_to_world: np.ndarray
    rms_px: list
    residuals_px: list
    inliers: list
    point_corrections_mm: np.ndarray | None
    std: list
    dlt_rms_px: list

    @property
    def rms_all_px(self) -> float:
        r = np.concatenate([res[inl] for res, inl in zip(self.residuals_px, self.inliers)])
        return float(np.sqrt(np.mean(r ** 2)))


def calibrate_biplane(points_mm, observations, image_sizes, *, names=None, square_pixels: bool = False,
                      refine_points: bool = False, point_sigma_mm: float = 0.05, reject_sigma: float | None = 3.0,
                      pixel_pitch_mm=None) -> BiplaneCalibration:
    """Both cameras of a biplane rig from one exposure of a 3-D calibration object.

    ``points_mm`` (N, 3) object beads; ``observations``: per camera ``(object_index (M_k,),
    pixels (M_k, 2))`` of its undistorted bead centres; ``image_sizes`` per camera.
    DLT per camera, then one bundle adjustment over all cameras' intrinsics and poses (and the
    bead positions with ``refine_points``, each under a Gaussian prior of ``point_sigma_mm``
    about its nominal position), with 3-sigma rejection of mismeasured beads.
    """
    X = np.asarray(points_mm, float).reshape(-1, 3)
    n_cam = len(observations)
    if n_cam < 2:
        raise CalibrationError(f"a biplane calibration needs observations from at least 2 cameras, got {n_cam}")
    names = list(names) if names is not None else [f"cam{k + 1}" for k in range(n_cam)]
    pitches = pixel_pitch_mm if isinstance(pixel_pitch_mm, (list, tuple)) else [pixel_pitch_mm] * n_cam
    obs = []
    singles = []
    for k, (idx, px) in enumerate(observations):
        idx = np.asarray(idx, int).reshape(-1)
        px = np.asarray(px, float).reshape(-1, 2)
        if len(idx) != len(px):
            raise ValueError(f"camera {names[k]!r}: {len(idx)} object indices but {len(px)} pixel positions")
        if len(idx) and (idx.min() < 0 or idx.max() >= len(X)):
            raise ValueError(f"camera {names[k]!r}: object indices must be in 0..{len(X) - 1}")
        singles.append(calibrate_camera(X[idx], px, image_sizes[k], square_pixels=square_pixels, name=names[k],
                                        pixel_pitch_mm=pitches[k], reject_sigma=reject_sigma))
        obs.append((idx, px))
    intr = _Intrinsics(bool(square_pixels), False)
    ni = intr.size()
    per = ni + 6
    v0 = []
    for cal in singles:
        c = cal.camera
        v0.append(np.concatenate([intr.pack(c), Rotation.from_matrix(c.world_to_camera[:3, :3]).as_rotvec(),
                                  c.world_to_camera[:3, 3]]))
    v0 = np.concatenate(v0)
    if refine_points:
        v0 = np.concatenate([v0, np.zeros(3 * len(X))])
    keeps = [cal.inliers.copy() for cal in singles]
    sigma_px = [max(cal.rms_px, 1e-3) for cal in singles]

    def residual(v):
        corr = v[n_cam * per:].reshape(-1, 3) if refine_points else None
        out = []
        for k, (idx, px) in enumerate(obs):
            kk = keeps[k]
            p = v[k * per:(k + 1) * per]
            XX = X[idx[kk]] + (corr[idx[kk]] if refine_points else 0.0)
            out.append((_project(intr.unpack(p[:ni]), p[ni:ni + 3], p[ni + 3:], XX) - px[kk]).ravel())
        if refine_points:
            # prior, in the units of a typical pixel residual
            out.append(corr.ravel() / float(point_sigma_mm) * float(np.mean(sigma_px)))
        return np.concatenate(out)

    for _ in range(5):
        sol = least_squares(residual, v0, method="trf", x_scale="jac")
        v0 = sol.x
        changed = False
        residuals = []
        for k, (idx, px) in enumerate(obs):
            p = sol.x[k * per:(k + 1) * per]
            corr = sol.x[n_cam * per:].reshape(-1, 3) if refine_points else np.zeros_like(X)
            r = np.linalg.norm(_project(intr.unpack(p[:ni]), p[ni:ni + 3], p[ni + 3:], X[idx] + corr[idx]) - px, axis=1)
            residuals.append(r)
            if reject_sigma is not None:
                sigma = 1.4826 * np.median(r[keeps[k]]) + 1e-9
                new = r <= max(float(reject_sigma) * sigma, 1e-6)
                if not np.array_equal(new, keeps[k]) and new.sum() >= max(6, len(r) // 2):
                    keeps[k] = new
                    changed = True
        if not changed:
            break
    object_cams, std = [], []
    std_v = _std_from_jacobian(sol.jac, sol.fun, len(sol.x))
    for k in range(n_cam):
        p = sol.x[k * per:(k + 1) * per]
        object_cams.append(_camera_from(intr, p[:ni], p[ni:ni + 3], p[ni + 3:], image_sizes[k], names[k], pitches[k]))
        sp = std_v[k * per:(k + 1) * per]
        std.append(_std_dict(intr, sp[:ni], sp[ni:ni + 3], sp[ni + 3:]))
    world_cams = rebase_to_first_camera(object_cams)
    object_to_world = object_cams[0].world_to_camera.copy()
    corr = sol.x[n_cam * per:].reshape(-1, 3).copy() if refine_points else None
    rms = [float(np.sqrt(np.mean(r[kk] ** 2))) for r, kk in zip(residuals, keeps)]
    return BiplaneCalibration(world_cams, object_cams, object_to_world, rms, residuals, keeps, corr, std,
                              [cal.dlt_rms_px for cal in singles])
