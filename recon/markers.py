"""Marker-based registration: the pose of a bone from the beads implanted in (or glued on) it.

Given the beads' coordinates in the bone model (``model_mm`` (N, 3), e.g. segmented from CT)
and their detected image centres in one or two calibrated views, two estimators:

(a) **RSA** (radiostereometric analysis, two steps): triangulate every bead seen in two or
    more views (:func:`triangulate`: the least-squares intersection of its rays), then fit
    the rigid transform model -> world to the triangulated points with Horn's closed-form
    unit-quaternion absolute orientation (:func:`horn`, optionally with a scale).
(b) **One-step projection** (Zhang et al. 2023, eq. 7): minimise the 2-D distances between
    the detected centres and the projected model beads over the pose directly,
    ``sum_i |x_i^p(q, X_t) - x_i^m|^2 -> min``, with a unit-quaternion rotation
    ``q = (q0, q1, q2, q3)``: Gauss-Newton on the design matrix
    ``A = d(x_i^p, y_i^p, g) / d(X_t, Y_t, Z_t, q0, q1, q2, q3)`` whose last row is the unit
    constraint ``g = q0^2 + q1^2 + q2^2 + q3^2 = 1`` (a heavily weighted pseudo-observation,
    as Zhang writes it), optionally with Zhang's isotropic scale ``lambda`` about the beads'
    centroid. Correspondences are re-made by projection between rounds (the nearest
    detection of each projected bead), and observations whose distance exceeds three times
    the standard deviation are rejected as mismatches; the estimation is repeated until
    nothing changes (:func:`one_step`).

Single plane: only (b) applies (no triangulation); its depth precision is then much poorer,
as the covariance shows.

Precision: ``cov = s0^2 (A^T A)^-1`` at the solution (with ``s0^2 = v^T v / (n - u)`` from the
redundancy, the constraint counting as an observation) is propagated to the reported
parameters: the translation ``X_t`` of the bead centroid (world mm) and the Cardan angles
``omega, phi, kappa`` of ``M = R3(kappa) R2(phi) R1(omega)`` (deg; scipy ``"ZYX"``), as in
Zhang's Table 2. :func:`rsa` and :func:`one_step` both report the RMS reprojection residual
in pixels (Zhang's Table 1).

Pixels: detections are observed pixels; they are undistorted with each camera's distortion
(:meth:`recon.camera.Camera.undistort_pixels`) and the estimators work on ideal pixels.

:func:`identify_markers` finds which detection is which bead without a pose: every pair of
detections from two views that satisfies the epipolar constraint is triangulated, and the
model beads are assigned to the candidates by their pairwise distances (rigid invariants),
the classic RSA marker identification.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from .beads import BeadDetectionError, TooFewBeadsError
from .pose import Pose

__all__ = [
    "MarkerError", "DegenerateMarkersError", "MarkerFit", "triangulate", "horn", "rsa", "one_step",
    "identify_markers", "match_projected", "cardan_angles_deg", "DOF_NAMES", "reprojection_residuals",
]

#: The reported parameters, in order (Zhang's Table 2).
DOF_NAMES = ("X_mm", "Y_mm", "Z_mm", "omega_deg", "phi_deg", "kappa_deg")


class MarkerError(BeadDetectionError):
    """Marker registration that cannot be done with what was given; the message says what was found."""


class DegenerateMarkersError(MarkerError):
    """The beads cannot determine a pose (fewer than 3 non-collinear beads)."""


def _check_beads(model_mm, what: str = "model beads") -> np.ndarray:
    m = np.asarray(model_mm, float).reshape(-1, 3)
    if len(m) < 3:
        raise TooFewBeadsError(f"{what}: {len(m)} bead(s); a rigid pose needs at least 3 non-collinear beads")
    sv = np.linalg.svd(m - m.mean(axis=0), compute_uv=False)
    if sv[1] <= 1e-6 * max(sv[0], 1e-12):
        raise DegenerateMarkersError(f"{what}: all {len(m)} beads lie on one line: the rotation about it is undetermined")
    return m


def cardan_angles_deg(rotation) -> np.ndarray:
    """``(omega, phi, kappa)`` in degrees with ``M = R3(kappa) R2(phi) R1(omega)`` (scipy ``"ZYX"``)."""
    r = rotation if isinstance(rotation, Rotation) else Rotation.from_matrix(np.asarray(rotation, float))
    kappa, phi, omega = r.as_euler("ZYX", degrees=True)
    return np.array([omega, phi, kappa])


# ---------------------------------------------------------------------------------------------
# Triangulation and Horn
# ---------------------------------------------------------------------------------------------
def triangulate(cameras, points_px) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares intersection of the rays of one bead seen in several views.

    ``cameras``: sequence of :class:`Camera`; ``points_px``: (V, 2) observed pixels, or
    (N, V, 2) for N beads (NaN where a bead is not seen). Returns ``(X (N, 3), miss_mm (N,))``
    with ``miss_mm`` the RMS distance of the point from its rays (NaN for beads seen in fewer
    than two views).
    """
    pts = np.asarray(points_px, float)
    single = pts.ndim == 2
    if single:
        pts = pts[None]
    n, v = pts.shape[:2]
    if v != len(cameras):
        raise ValueError(f"{v} observations per bead but {len(cameras)} cameras")
    origins, dirs = [], []
    for k, cam in enumerate(cameras):
        o, d = cam.backproject(np.nan_to_num(pts[:, k]))
        origins.append(np.broadcast_to(o, (n, 3)))
        dirs.append(d)
    origins = np.stack(origins, axis=1)  # (n, v, 3)
    dirs = np.stack(dirs, axis=1)
    seen = np.all(np.isfinite(pts), axis=2)  # (n, v)
    X = np.full((n, 3), np.nan)
    miss = np.full(n, np.nan)
    for i in range(n):
        s = seen[i]
        if s.sum() < 2:
            continue
        o, d = origins[i, s], dirs[i, s]
        proj = np.eye(3)[None] - d[:, :, None] * d[:, None, :]
        a = proj.sum(axis=0)
        b = np.einsum("kij,kj->i", proj, o)
        try:
            X[i] = np.linalg.solve(a, b)
        except np.linalg.LinAlgError:
            continue
        r = np.einsum("kij,kj->ki", proj, X[i] - o)
        miss[i] = float(np.sqrt(np.mean(np.sum(r * r, axis=1))))
    return (X[0], miss[0]) if single else (X, miss)


def horn(model_mm, world_mm, *, scale: bool = False, weights=None) -> tuple[Pose, float]:
    """Horn's (1987) closed-form absolute orientation: the rigid transform (and with ``scale`` the
    isotropic scale about the model centroid) minimising ``sum w |world - (s R model + t)|^2``.

    Returns ``(Pose, s)``: ``world ~ s R model + t``; with ``scale=False`` ``s = 1`` and the pose is
    the model -> world transform. Raises :class:`DegenerateMarkersError` for collinear points.
    """
    a = _check_beads(model_mm, "Horn's method, model points")
    b = np.asarray(world_mm, float).reshape(-1, 3)
    if len(a) != len(b):
        raise ValueError(f"{len(a)} model points but {len(b)} world points")
    w = np.ones(len(a)) if weights is None else np.asarray(weights, float).reshape(-1)
    w = w / w.sum()
    ca, cb = w @ a, w @ b
    qa, qb = a - ca, b - cb
    m = (qa * w[:, None]).T @ qb  # S_ab = sum w a b^T
    sxx, sxy, sxz = m[0]
    syx, syy, syz = m[1]
    szx, szy, szz = m[2]
    nmat = np.array([
        [sxx + syy + szz, syz - szy, szx - sxz, sxy - syx],
        [syz - szy, sxx - syy - szz, sxy + syx, szx + sxz],
        [szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy],
        [sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz],
    ])
    ev, vec = np.linalg.eigh(nmat)
    q = vec[:, -1]  # (w, x, y, z) of the largest eigenvalue
    r = Rotation.from_quat(q, scalar_first=True).as_matrix()
    s = 1.0
    if scale:
        s = math.sqrt(float(np.sum(w * np.sum(qb * qb, axis=1))) / float(np.sum(w * np.sum(qa * qa, axis=1))))
    t = cb - s * (r @ ca)
    # the pose is rigid; a scale is reported separately (about the model origin: world = s R a + t)
    return Pose.from_rt(r, t), s


# ---------------------------------------------------------------------------------------------
# Results
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class MarkerFit:
    """A marker-based pose.

    ``pose``: model -> world (camera 1); ``scale``: Zhang's lambda about ``centre_model`` (1 for
    rigid); ``rms_px``: RMS 2-D distance between detected and projected beads over the
    observations used (``used``), ``rms_all_px`` over every matched observation;
    ``residuals_px``: (N, V) distances (NaN where not observed); ``observations``: (N, V, 2)
    the detections used per bead and view (NaN where none); ``used``: (N, V) bool;
    ``std``: per :data:`DOF_NAMES` (and ``"scale"``) standard deviations from the covariance
    (empty for RSA); ``cov``: the covariance of ``(X, Y, Z, omega, phi, kappa[, scale])`` in
    (mm, deg); ``iterations``; ``method`` "rsa" or "one-step"; ``rejected`` observations;
    ``points_mm`` (RSA) the triangulated beads and ``miss_mm`` their ray miss distances.
    """

    pose: Pose
    scale: float
    centre_model: np.ndarray
    rms_px: float
    rms_all_px: float
    residuals_px: np.ndarray
    observations: np.ndarray
    used: np.ndarray
    method: str
    std: dict = field(default_factory=dict)
    cov: np.ndarray | None = None
    iterations: int = 0
    rejected: int = 0
    points_mm: np.ndarray | None = None
    miss_mm: np.ndarray | None = None

    @property
    def parameters(self) -> np.ndarray:
        """``(X, Y, Z)`` world position of ``centre_model`` (mm) and ``(omega, phi, kappa)`` (deg)."""
        centre_world = self.pose.apply(self.centre_model[None])[0]
        return np.concatenate([centre_world, cardan_angles_deg(self.pose.rotation)])

    def bead_positions_mm(self, model_mm) -> np.ndarray:
        """The model beads placed by this fit (world mm), including the scale."""
        m = np.asarray(model_mm, float)
        return self.pose.apply(self.centre_model + self.scale * (m - self.centre_model))


def reprojection_residuals(pose: Pose, model_mm, cameras, observations, *, scale: float = 1.0,
                           centre_model=None) -> np.ndarray:
    """(N, V) pixel distances between observed beads (N, V, 2; NaN = not seen) and the model beads
    projected through ``pose`` (and ``scale`` about ``centre_model``)."""
    m = np.asarray(model_mm, float)
    c = m.mean(axis=0) if centre_model is None else np.asarray(centre_model, float)
    world = pose.apply(c + scale * (m - c))
    out = np.full(observations.shape[:2], np.nan)
    for k, cam in enumerate(cameras):
        uv = cam.project(world)
        out[:, k] = np.linalg.norm(uv - observations[:, k], axis=1)
    return out


def _as_observations(n_beads: int, cameras, detections, correspondence) -> np.ndarray:
    """(N, V, 2) observed pixels from per-view detections and per-view correspondences."""
    obs = np.full((n_beads, len(cameras), 2), np.nan)
    for k in range(len(cameras)):
        det = np.asarray(detections[k], float).reshape(-1, 2)
        corr = np.asarray(correspondence[k], int).reshape(-1)
        if len(corr) != len(det):
            raise ValueError(f"view {k + 1}: {len(det)} detections but {len(corr)} correspondences")
        for j, i in enumerate(corr):
            if i >= 0:
                if i >= n_beads:
                    raise ValueError(f"view {k + 1}: correspondence {i} is not a model bead (0..{n_beads - 1})")
                obs[i, k] = det[j]
    return obs


def _rms(d: np.ndarray, mask: np.ndarray) -> float:
    v = d[mask & np.isfinite(d)]
    return float(np.sqrt(np.mean(v * v))) if v.size else float("nan")


# ---------------------------------------------------------------------------------------------
# RSA
# ---------------------------------------------------------------------------------------------
def rsa(model_mm, cameras, observations, *, scale: bool = False) -> MarkerFit:
    """RSA: triangulate each bead seen in >= 2 views, then Horn (see the module notes).

    ``observations``: (N, V, 2) observed pixels per model bead and view (NaN = not seen), e.g.
    from :func:`match_projected` or :func:`identify_markers`.
    """
    m = _check_beads(model_mm)
    obs = np.asarray(observations, float)
    if obs.shape != (len(m), len(cameras), 2):
        raise ValueError(f"observations must be (N={len(m)}, V={len(cameras)}, 2), got {obs.shape}")
    if len(cameras) < 2:
        raise MarkerError("RSA needs two views (it triangulates); use one_step for a single view")
    X, miss = triangulate(cameras, obs)
    ok = np.all(np.isfinite(X), axis=1)
    if ok.sum() < 3:
        raise TooFewBeadsError(f"RSA: only {int(ok.sum())} of {len(m)} beads are seen in two views; need at least 3")
    _check_beads(m[ok], f"RSA: the {int(ok.sum())} beads seen in two views")
    pose, s = horn(m[ok], X[ok], scale=scale)
    centre = m.mean(axis=0)
    if scale:  # express about the bead centroid: world = R(c + s (m - c)) + t'
        pose = Pose.from_rt(pose.rotation, pose.translation_mm + (s - 1.0) * (pose.rotation @ centre))
    res = reprojection_residuals(pose, m, cameras, obs, scale=s, centre_model=centre)
    used = np.isfinite(obs[..., 0]) & ok[:, None]
    return MarkerFit(pose, s, centre, _rms(res, used), _rms(res, np.isfinite(obs[..., 0])), res, obs, used, "rsa",
                     points_mm=X, miss_mm=miss)


# ---------------------------------------------------------------------------------------------
# One-step projection (Zhang eq. 7)
# ---------------------------------------------------------------------------------------------
def _dR_dq(q) -> np.ndarray:
    """(3, 3, 4) derivative of the (unnormalised) quaternion rotation matrix w.r.t. (q0, q1, q2, q3)."""
    w, x, y, z = q
    d = np.zeros((3, 3, 4))
    d[..., 0] = 2 * np.array([[w, -z, y], [z, w, -x], [-y, x, w]])
    d[..., 1] = 2 * np.array([[x, y, z], [y, -x, -w], [z, w, -x]])
    d[..., 2] = 2 * np.array([[-y, x, w], [x, y, z], [-w, z, -y]])
    d[..., 3] = 2 * np.array([[-z, -w, x], [w, -z, y], [x, y, z]])
    return d


def _R(q) -> np.ndarray:
    w, x, y, z = q
    return np.array([
        [w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z],
    ])


def _design(params, m_c, cameras, obs_ideal, used, with_scale: bool):
    """Residuals (ideal px) and the design matrix for the observations ``used``; the last row is the
    unit-quaternion constraint ``g = |q|^2 - 1``."""
    xt, q = params[:3], params[3:7]
    lam = params[7] if with_scale else 1.0
    R = _R(q)
    dR = _dR_dq(q)
    v = lam * m_c  # (N, 3) model beads about the centre, scaled
    X = v @ R.T + xt  # world
    n_par = 8 if with_scale else 7
    rows, res = [], []
    for k, cam in enumerate(cameras):
        sel = used[:, k]
        if not sel.any():
            continue
        Rk, tk = cam.world_to_camera[:3, :3], cam.world_to_camera[:3, 3]
        pc = X[sel] @ Rk.T + tk
        x, y, z = pc[:, 0], pc[:, 1], pc[:, 2]
        u = cam.fx * x / z + cam.skew * y / z + cam.cx
        w = cam.fy * y / z + cam.cy
        res.append(np.stack([u, w], axis=1) - obs_ideal[sel, k])
        # d(u, v) / d(camera point)
        jp = np.zeros((len(x), 2, 3))
        jp[:, 0, 0] = cam.fx / z
        jp[:, 0, 1] = cam.skew / z
        jp[:, 0, 2] = -(cam.fx * x + cam.skew * y) / (z * z)
        jp[:, 1, 1] = cam.fy / z
        jp[:, 1, 2] = -cam.fy * y / (z * z)
        jw = jp @ Rk  # d(u, v) / d(world point)
        a = np.zeros((len(x), 2, n_par))
        a[:, :, 0:3] = jw
        dX_dq = np.einsum("ijq,nj->niq", dR, v[sel])  # (n, 3, 4)
        a[:, :, 3:7] = np.einsum("nai,niq->naq", jw, dX_dq)
        if with_scale:
            a[:, :, 7] = np.einsum("nai,ni->na", jw, m_c[sel] @ R.T)
        rows.append(a.reshape(-1, n_par))
    A = np.concatenate(rows)
    r = np.concatenate(res).ravel()
    g = np.zeros(n_par)
    g[3:7] = 2 * q
    return r, A, g, float(q @ q - 1.0)


def one_step(model_mm, cameras, observations=None, *, initial: Pose | None = None, detections=None,
             with_scale: bool = False, reject_sigma: float | None = 3.0, match_radius_px: float = 8.0,
             max_iterations: int = 30, tol: float = 1e-10, constraint_weight: float = 1e6,
             centre_model=None) -> MarkerFit:
    """Zhang's one-step projection least squares (see the module notes).

    Give either ``observations`` (N, V, 2) with known correspondences (NaN = not seen), or
    ``detections`` (per view (M_k, 2) observed pixels) and an ``initial`` pose: the
    correspondences are then found by projection (nearest detection within
    ``match_radius_px``, mutual) and re-found after each estimation. Without ``initial`` the
    start is RSA's solution (two views) or, single view, a DLT-free guess is not possible:
    ``initial`` is required. ``with_scale`` adds Zhang's isotropic scale about the bead centroid.
    """
    m = _check_beads(model_mm)
    cameras = list(cameras)
    c = m.mean(axis=0) if centre_model is None else np.asarray(centre_model, float)
    m_c = m - c
    if observations is None and detections is None:
        raise ValueError("give observations (with correspondences) or detections and an initial pose")
    if observations is not None:
        obs = np.asarray(observations, float)
        if obs.shape != (len(m), len(cameras), 2):
            raise ValueError(f"observations must be (N={len(m)}, V={len(cameras)}, 2), got {obs.shape}")
    else:
        if initial is None:
            raise ValueError("matching detections by projection needs an initial pose")
        obs = match_projected(m, initial, cameras, detections, max_distance_px=match_radius_px)
    if initial is None:
        if len(cameras) < 2:
            raise MarkerError("single-view one-step registration needs an initial pose")
        initial = rsa(m, cameras, obs).pose
    # parameters: world position of the centre, quaternion, (scale)
    q0 = Rotation.from_matrix(initial.rotation).as_quat(scalar_first=True)
    xt0 = initial.apply(c[None])[0]
    params = np.concatenate([xt0, q0, [1.0] if with_scale else []])
    n_par = len(params)
    observed = np.isfinite(obs[..., 0])
    used = observed.copy()
    rejected = 0
    iterations = 0
    obs_ideal = np.full_like(obs, np.nan)
    for k, cam in enumerate(cameras):
        sel = observed[:, k]
        if sel.any():
            obs_ideal[sel, k] = cam.undistort_pixels(obs[sel, k]) if cam.distortion is not None else obs[sel, k]
    for _round in range(20):
        n_obs = int(used.sum())
        if n_obs * 2 < n_par - 1 + 1 or n_obs < 3:
            raise TooFewBeadsError(f"one-step: {n_obs} bead observation(s) left; a pose needs at least 3 beads "
                                   f"({'with a scale, 4' if with_scale else 'and 6 coordinates'})")
        for it in range(int(max_iterations)):
            iterations += 1
            r, A, g, gval = _design(params, m_c, cameras, obs_ideal, used, with_scale)
            # normal equations with the constraint as a weighted observation (Zhang's design matrix)
            N = A.T @ A + constraint_weight * np.outer(g, g)
            b = -(A.T @ r) - constraint_weight * g * gval
            try:
                delta = np.linalg.solve(N, b)
            except np.linalg.LinAlgError:
                delta = np.linalg.lstsq(N, b, rcond=None)[0]
            params = params + delta
            params[3:7] /= np.linalg.norm(params[3:7])
            # converged when the step along the constraint surface vanishes (the radial part of the
            # quaternion step is undone by the normalisation)
            tangential = delta.copy()
            tangential[3:7] -= (tangential[3:7] @ params[3:7]) * params[3:7]
            if np.max(np.abs(tangential)) < tol * (1.0 + np.max(np.abs(params))):
                break
        # re-match by projection when detections were given
        if detections is not None:
            pose_now = _params_pose(params, c)
            new_obs = match_projected(m, pose_now, cameras, detections, max_distance_px=match_radius_px,
                                      scale=params[7] if with_scale else 1.0, centre_model=c)
            if not np.array_equal(np.isfinite(new_obs[..., 0]), observed) or not np.allclose(
                    np.nan_to_num(new_obs), np.nan_to_num(obs)):
                obs = new_obs
                observed = np.isfinite(obs[..., 0])
                used = observed.copy()
                obs_ideal = np.full_like(obs, np.nan)
                for k, cam in enumerate(cameras):
                    sel = observed[:, k]
                    if sel.any():
                        obs_ideal[sel, k] = cam.undistort_pixels(obs[sel, k]) if cam.distortion is not None else obs[sel, k]
                continue
        if reject_sigma is None:
            break
        r, A, g, _ = _design(params, m_c, cameras, obs_ideal, used, with_scale)
        d = np.full(used.shape, np.nan)
        dist = np.linalg.norm(r.reshape(-1, 2), axis=1)  # ordered view by view (as _design)
        start = 0
        for k in range(len(cameras)):
            sel = np.nonzero(used[:, k])[0]
            d[sel, k] = dist[start:start + len(sel)]
            start += len(sel)
        redundancy = max(2 * int(used.sum()) + 1 - n_par, 1)
        s0 = math.sqrt(float(r @ r) / redundancy)
        worst = np.nanargmax(np.where(used, d, -np.inf))
        wi, wk = np.unravel_index(worst, used.shape)
        # Zhang: pairs farther than three standard deviations are mismatches (one at a time, the worst)
        if d[wi, wk] > float(reject_sigma) * max(s0, 1e-12) * math.sqrt(2.0) and used.sum() - 1 >= max(3, n_par // 2):
            used[wi, wk] = False
            rejected += 1
            continue
        break
    r, A, g, _ = _design(params, m_c, cameras, obs_ideal, used, with_scale)
    redundancy = max(2 * int(used.sum()) + 1 - n_par, 1)
    s0_2 = float(r @ r) / redundancy
    N = A.T @ A + constraint_weight * np.outer(g, g)
    try:
        cov_p = np.linalg.inv(N) * s0_2
    except np.linalg.LinAlgError:
        cov_p = np.linalg.pinv(N) * s0_2
    pose = _params_pose(params, c)
    lam = float(params[7]) if with_scale else 1.0
    cov, std = _report_covariance(params, cov_p, with_scale)
    res = reprojection_residuals(pose, m, cameras, obs, scale=lam, centre_model=c)
    return MarkerFit(pose, lam, c, _rms(res, used), _rms(res, observed), res, obs, used, "one-step", std, cov,
                     iterations, rejected)


def _params_pose(params, centre) -> Pose:
    q = params[3:7] / np.linalg.norm(params[3:7])
    r = Rotation.from_quat(q, scalar_first=True).as_matrix()
    return Pose.from_rt(r, params[:3] - r @ centre)


def _report_covariance(params, cov_p, with_scale: bool):
    """Propagate the (X_t, q[, lambda]) covariance to (X, Y, Z, omega, phi, kappa[, lambda]) in mm, deg."""
    q = params[3:7]

    def angles(qq):
        return cardan_angles_deg(Rotation.from_quat(qq / np.linalg.norm(qq), scalar_first=True))

    jq = np.zeros((3, 4))
    h = 1e-7
    for i in range(4):
        dq = np.zeros(4)
        dq[i] = h
        diff = angles(q + dq) - angles(q - dq)
        diff = (diff + 180.0) % 360.0 - 180.0
        jq[:, i] = diff / (2 * h)
    n = 7 if with_scale else 6
    J = np.zeros((n, len(params)))
    J[0:3, 0:3] = np.eye(3)
    J[3:6, 3:7] = jq
    if with_scale:
        J[6, 7] = 1.0
    cov = J @ cov_p @ J.T
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    std = {name: float(v) for name, v in zip(DOF_NAMES, sd[:6])}
    if with_scale:
        std["scale"] = float(sd[6])
    return cov, std


# ---------------------------------------------------------------------------------------------
# Correspondence
# ---------------------------------------------------------------------------------------------
def match_projected(model_mm, pose: Pose, cameras, detections, *, max_distance_px: float = 8.0, scale: float = 1.0,
                    centre_model=None) -> np.ndarray:
    """(N, V, 2) observations: for each view, the mutual-nearest detection of each projected model
    bead within ``max_distance_px`` (NaN where none)."""
    m = np.asarray(model_mm, float)
    c = m.mean(axis=0) if centre_model is None else np.asarray(centre_model, float)
    world = pose.apply(c + scale * (m - c))
    obs = np.full((len(m), len(cameras), 2), np.nan)
    for k, cam in enumerate(cameras):
        det = np.asarray(detections[k], float).reshape(-1, 2)
        if len(det) == 0:
            continue
        uv = cam.project(world)
        ok = np.all(np.isfinite(uv), axis=1)
        safe = np.where(ok[:, None], uv, 1e9)
        dist, j = cKDTree(det).query(safe)
        back = cKDTree(safe).query(det)[1]
        good = ok & (dist <= max_distance_px) & (back[j] == np.arange(len(m)))
        obs[good, k] = det[j[good]]
    return obs


def identify_markers(model_mm, cameras, detections, *, epipolar_px: float = 2.0, distance_tol_mm: float = 1.0,
                     min_beads: int = 3) -> tuple[np.ndarray, Pose]:
    """Which detections are which model beads, from two views and no pose (see the module notes).

    Returns ``(observations (N, 2 views, 2), pose)`` with the pose from Horn's method on the
    identified beads. Raises :class:`TooFewBeadsError` when fewer than ``min_beads`` beads can be
    identified consistently.
    """
    m = _check_beads(model_mm)
    if len(cameras) != 2:
        raise MarkerError(f"marker identification needs exactly two views, got {len(cameras)}")
    d1 = np.asarray(detections[0], float).reshape(-1, 2)
    d2 = np.asarray(detections[1], float).reshape(-1, 2)
    if len(d1) < min_beads or len(d2) < min_beads:
        raise TooFewBeadsError(f"marker identification: {len(d1)} and {len(d2)} bead(s) detected in the two views; "
                               f"need at least {min_beads} in each")
    # candidate 3-D points from every pair of detections whose rays (nearly) meet
    ii, jj = np.meshgrid(np.arange(len(d1)), np.arange(len(d2)), indexing="ij")
    ii, jj = ii.ravel(), jj.ravel()
    X, _ = triangulate(cameras, np.stack([d1[ii], d2[jj]], axis=1))
    ok = np.all(np.isfinite(X), axis=1)
    err = np.full(len(X), np.inf)
    if ok.any():
        e1 = np.linalg.norm(cameras[0].project(X[ok]) - d1[ii[ok]], axis=1)
        e2 = np.linalg.norm(cameras[1].project(X[ok]) - d2[jj[ok]], axis=1)
        err[ok] = np.maximum(e1, e2)
    keep = err <= epipolar_px
    cand = X[keep]
    pairs = list(zip(ii[keep], jj[keep]))
    if len(cand) < min_beads:
        raise TooFewBeadsError(f"marker identification: only {len(cand)} detection pair(s) of the two views meet "
                               f"within {epipolar_px} px (epipolar test); need at least {min_beads}")
    dm = np.linalg.norm(m[:, None] - m[None], axis=2)
    dc = np.linalg.norm(cand[:, None] - cand[None], axis=2)
    # anchor triplets: the model-bead triangles with the largest areas (one of their beads may be
    # missing in an image, so several are tried); each candidate triplet with the same three
    # distances gives a pose (Horn); the pose placing most model beads on candidates wins
    tris = sorted(itertools.combinations(range(len(m)), 3),
                  key=lambda t: -np.linalg.norm(np.cross(m[t[1]] - m[t[0]], m[t[2]] - m[t[0]])))
    tree = cKDTree(cand)
    best = (0, None, None, np.inf)
    for a, b, cc in tris[:12]:
        near_ab = np.abs(dc - dm[a, b]) <= distance_tol_mm
        near_ac = np.abs(dc - dm[a, cc]) <= distance_tol_mm
        near_bc = np.abs(dc - dm[b, cc]) <= distance_tol_mm
        for i in range(len(cand)):
            for j in np.nonzero(near_ab[i])[0]:
                for k in np.nonzero(near_ac[i] & near_bc[j])[0]:
                    if k == i or k == j or j == i:
                        continue
                    pose, _ = horn(m[[a, b, cc]], cand[[i, j, k]])
                    dist, near = tree.query(pose.apply(m))
                    inl = dist <= 2 * distance_tol_mm
                    score = (int(inl.sum()), -float(np.sum(dist[inl] ** 2)))
                    if score > (best[0], -best[3]):
                        best = (score[0], pose, (inl, near), -score[1])
        if best[0] == len(m):
            break
    if best[1] is None or best[0] < min_beads:
        raise TooFewBeadsError(f"marker identification: no consistent set of {min_beads} beads: the {len(cand)} "
                               "triangulated candidates do not match the model's inter-bead distances")
    ok, near = best[2]
    obs = np.full((len(m), 2, 2), np.nan)
    for bead in np.nonzero(ok)[0]:
        i, j = pairs[near[bead]]
        obs[bead, 0], obs[bead, 1] = d1[i], d2[j]
    fit = rsa(m, cameras, obs)
    return obs, fit.pose
