"""Accuracy evaluation of registered poses against known truth (Fregly et al. 2005 style), and
the edge-bias measurement.

Pose errors
-----------
:func:`pose_errors` gives the six absolute pose-parameter errors of an estimated pose against
the true one, in a fixed "fluoroscopic" frame attached to camera 1, as Fregly's Table 2:
``x`` and ``y`` parallel to the image plane, ``z`` perpendicular to it. By default that frame
is camera 1's with **x right, y up and z pointing from the detector towards the X-ray source**
(``FLUOROSCOPIC_FROM_CAMERA = diag(1, -1, -1)`` applied to fluorokin's OpenCV camera frame;
it is JointTrack's camera frame). So, as in Fregly's paper, a *negative* z error means the
model was pushed *into* the image plane, away from the source.

* ``x_mm, y_mm, z_mm``: the error of the position of one model point (default the model
  origin: the anatomical origin of a bone, near the joint) along those axes.
* ``rx_deg, ry_deg, rz_deg``: the components, along the same fixed axes, of the rotation
  vector of the residual rotation ``R_est R_true^T`` (world frame): small rotations about
  axes through the bone parallel to the camera's x (out-of-plane), y (out-of-plane) and z
  (in-plane, about the line of sight). For errors of a few degrees these are the
  sequence-independent small-angle rotations; Fregly's paper gives rotations "with respect
  to the fluoroscopic coordinate system" without a sequence, which these match to first order.

Bias and precision
------------------
:func:`bias_precision` summarises errors per DOF: bias = mean, precision = sample standard
deviation (n - 1), RMS, and a two-sided one-sample Student's t-test of "mean = 0"
(:func:`one_sample_t_test`); ``significant`` when p < ``alpha`` (0.05), Fregly's flag.

Edge bias
---------
:func:`edge_offsets_px` measures, at the true pose, where the image's sub-pixel edges lie
relative to the projected true outline, along the outline's outward normal: positive =
the edge is *inside* the outline (attenuated bone edges: the steepest gradient of a rounded,
blurred object lies inside its silhouette). Its median is the ``edge_offset_px`` of
:class:`recon.register.RegistrationOptions` for that kind of image. :func:`outline_edge_offsets`
pools it over calibration frames (per bone and overall): ``fluorokin bench pose`` starts its
calibration there, ``fluorokin bench shape`` uses the per-bone medians as the reconstruction's
offsets (:class:`recon.reconstruct.ReconstructionOptions`).
"""

from __future__ import annotations

import math

import numpy as np
from scipy import stats
from scipy.spatial.transform import Rotation

from .costs import BoneState, FrameEvidence, contour_sample, edge_line_residuals, model_centre, project_with_jacobian
from .mesh import SurfaceMesh
from .pose import Pose

__all__ = [
    "DOFS", "FLUOROSCOPIC_FROM_CAMERA", "pose_errors", "perturbed_pose", "one_sample_t_test", "bias_precision",
    "edge_offsets_px", "outline_edge_offsets",
]

#: The six absolute pose parameters, in the order of :func:`pose_errors`.
DOFS = ("x_mm", "y_mm", "z_mm", "rx_deg", "ry_deg", "rz_deg")
#: camera 1's OpenCV axes (x right, y down, z along the beam) -> Fregly's fluoroscopic axes
#: (x right, y up, z towards the source).
FLUOROSCOPIC_FROM_CAMERA = np.diag([1.0, -1.0, -1.0])


def _matrix(pose) -> np.ndarray:
    return np.asarray(pose.matrix if isinstance(pose, Pose) else pose, float)


def pose_errors(estimate, truth, *, point_model=(0.0, 0.0, 0.0), axes=FLUOROSCOPIC_FROM_CAMERA) -> np.ndarray:
    """The six errors ``(x_mm, y_mm, z_mm, rx_deg, ry_deg, rz_deg)`` of ``estimate`` against ``truth``.

    Both are model -> world (camera 1) poses (:class:`~recon.pose.Pose` or 4x4). ``point_model``
    is the model point whose position error is reported (mm, model frame); ``axes`` (3x3) maps
    world (camera-1 OpenCV) vectors to the reporting frame (default: Fregly's fluoroscopic
    frame, see the module notes).
    """
    e, t = _matrix(estimate), _matrix(truth)
    a = np.asarray(axes, float)
    p = np.asarray(point_model, float).reshape(3)
    dt = (e[:3, :3] @ p + e[:3, 3]) - (t[:3, :3] @ p + t[:3, 3])
    rv = Rotation.from_matrix(e[:3, :3] @ t[:3, :3].T).as_rotvec()
    return np.concatenate([a @ dt, np.degrees(a @ rv) * (1.0 if np.linalg.det(a) > 0 else -1.0)])


def perturbed_pose(pose, rng: np.random.Generator, *, centre_model=(0.0, 0.0, 0.0), mm=(3.0, 3.0, 20.0),
                   deg: float = 4.0) -> Pose:
    """A start for a registration: ``pose`` moved by uniform random offsets.

    Rotation: a rotation vector with components uniform in +/- ``deg`` about the world
    (camera-1) axes through the model point ``centre_model``; translation of that point
    uniform in +/- ``mm`` = (x, y, z) along the camera-1 axes (z: the line of sight, i.e. the
    out-of-plane direction). Issue 3's protocol: +/- 3 mm in-plane, +/- 20 mm out-of-plane,
    +/- 4 deg.
    """
    m = _matrix(pose)
    c = np.asarray(centre_model, float).reshape(3)
    r = Rotation.from_rotvec(np.radians(rng.uniform(-deg, deg, 3))).as_matrix() @ m[:3, :3]
    c_world = m[:3, :3] @ c + m[:3, 3] + rng.uniform(-1.0, 1.0, 3) * np.asarray(mm, float)
    return Pose.from_rt(r, c_world - r @ c)


def one_sample_t_test(values) -> tuple[float, float]:
    """Two-sided one-sample Student's t-test of ``mean(values) == 0``: ``(t, p)``.

    ``t = mean / (sd / sqrt(n))`` with the n - 1 standard deviation, ``p`` from Student's t with
    n - 1 degrees of freedom. Degenerate cases: fewer than 2 values give ``(nan, nan)``; zero
    spread gives ``(0, 1)`` for a zero mean and ``(+/-inf, 0)`` otherwise (an exactly constant
    non-zero error is as systematic as an error can be).
    """
    x = np.asarray(values, float).ravel()
    n = len(x)
    if n < 2 or not np.all(np.isfinite(x)):
        return math.nan, math.nan
    mean = float(x.mean())
    sd = float(x.std(ddof=1))
    if sd <= 1e-12 * max(1.0, abs(mean)):
        if mean == 0.0:
            return 0.0, 1.0
        return math.copysign(math.inf, mean), 0.0
    t = mean / (sd / math.sqrt(n))
    p = float(2.0 * stats.t.sf(abs(t), n - 1))
    return float(t), p


def bias_precision(errors, dofs=DOFS, *, alpha: float = 0.05) -> dict:
    """Per DOF: ``{n, bias, precision, rms, t, p, significant}`` of an (n, k) error array.

    bias = mean, precision = sample SD (n - 1; NaN for n < 2), rms = root mean square,
    ``significant`` = the one-sample t-test rejects a zero mean at level ``alpha``. Rows with a
    non-finite value in a column are left out of that column.
    """
    e = np.asarray(errors, float)
    if e.ndim == 1:
        e = e[:, None]
    if e.shape[1] != len(dofs):
        raise ValueError(f"errors have {e.shape[1]} columns but {len(dofs)} DOF names were given")
    out = {}
    for j, name in enumerate(dofs):
        col = e[:, j][np.isfinite(e[:, j])]
        n = len(col)
        t, p = one_sample_t_test(col)
        out[name] = {
            "n": int(n),
            "bias": float(col.mean()) if n else math.nan,
            "precision": float(col.std(ddof=1)) if n > 1 else math.nan,
            "rms": float(np.sqrt(np.mean(col ** 2))) if n else math.nan,
            "t": t, "p": p,
            "significant": bool(np.isfinite(p) and p < alpha),
        }
    return out


def edge_offsets_px(mesh: SurfaceMesh, pose, evidence: FrameEvidence, *, spacing_px: float = 2.0,
                    max_distance_px: float = 3.0, polarity: int = 1) -> np.ndarray:
    """Signed offsets (px, positive inward) of the image edges from the true outline of ``mesh``.

    At ``pose`` (the truth) the silhouette outline is sampled every ``spacing_px``
    (:func:`recon.costs.contour_sample`, ``contour="outer"``); each sample is matched to the
    sub-pixel edge line of its nearest edge pixel (:func:`recon.costs.edge_line_residuals`,
    with ``polarity``: +1 = the model is darker than its surroundings) and the signed
    distance along the edge normal is returned for the samples with a matching edge within
    ``max_distance_px``. Needs evidence with sub-pixel edges (:func:`recon.costs.frame_evidence`).
    """
    state = pose if isinstance(pose, BoneState) else BoneState(pose if isinstance(pose, Pose) else Pose(pose))
    sample = contour_sample(mesh, state, evidence.camera, spacing_px, contour="outer")
    if len(sample) == 0:
        return np.empty(0)
    uv, _ = project_with_jacobian(sample.points_model, state, model_centre(mesh), evidence.camera)
    tau = float(max_distance_px)
    r, _ = edge_line_residuals(uv, None, evidence, tau, normaliser=1.0 / tau, outward=sample.outward_px,
                               polarity=polarity)
    return r[np.abs(r) < tau]


def outline_edge_offsets(scenes, *, spacing_px: float = 2.0, max_distance_px: float = 3.0, polarity: int = 1) -> dict:
    """The edge bias of a kind of image, pooled over calibration frames: per bone and overall.

    ``scenes``: iterable of ``(meshes, poses, views)`` -- ``{bone: SurfaceMesh}`` at the true
    ``{bone: Pose}`` (model -> camera 1) seen in ``views`` (one :class:`~recon.costs.FrameEvidence`
    per camera, cameras relative to camera 1; each needs sub-pixel edges). Every bone's offsets in
    every view (:func:`edge_offsets_px`) are collected. Returns ``{"per_bone_px": {bone: median},
    "per_bone_points": {bone: n}, "median_px", "p25_px", "p75_px", "points", "frames"}`` (px,
    positive inward; medians NaN for a bone with no matched outline point)."""
    per_bone: dict = {}
    n_frames = 0
    for meshes, poses, views in scenes:
        n_frames += 1
        for b, mesh in meshes.items():
            for ev in views:
                per_bone.setdefault(b, []).append(edge_offsets_px(mesh, poses[b], ev, spacing_px=spacing_px,
                                                                  max_distance_px=max_distance_px, polarity=polarity))
    values = {b: (np.concatenate(v) if v else np.empty(0)) for b, v in per_bone.items()}
    allv = np.concatenate(list(values.values())) if values else np.empty(0)
    if len(allv) == 0:
        raise ValueError("no image edge matched any true outline point: cannot calibrate the edge offset")
    return {"per_bone_px": {b: float(np.median(v)) if len(v) else math.nan for b, v in values.items()},
            "per_bone_points": {b: int(len(v)) for b, v in values.items()},
            "median_px": float(np.median(allv)), "p25_px": float(np.percentile(allv, 25)),
            "p75_px": float(np.percentile(allv, 75)), "points": int(len(allv)), "frames": n_frames}
