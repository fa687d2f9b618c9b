"""Registration of one frame: the poses of one or two bones seen by one or two cameras.

:func:`register_frame` minimises a :class:`recon.costs.FrameCost` (by default the edge term:
distance of the projected silhouette outline to the sub-pixel image edge lines, with edge
polarity, an edge-bias offset and truncation; optionally Zhang's one-to-one matched
residuals; for two bones a collision penalty and mutual occlusion) over the local pose
parameters of every bone jointly -- rotation vector about the camera-1 axes through the
bone's centroid, centroid translation in mm, optionally Zhang's isotropic scale factor --
coarse to fine over the truncation schedule, from several starts, and keeps the start with
the lowest final cost.

Schedule of one start
---------------------
1. Two views: a 1-D search of each bone's depth along camera 1's line of sight
   (``depth_search_mm``), because the depth camera 1 cannot see is an in-plane offset of
   tens of pixels in camera 2.
2. One view: an LM stage in the in-plane DOFs only (rotation about the line of sight,
   translation across it; Fregly orders his search the same way), so that an in-plane
   offset is not absorbed by out-of-plane rotation; then the same depth search, which in
   one view only resizes the projection (``single_depth_search``).

Every bone turns about the centroid of its part inside the field of view at the initial pose
(``rotation_centre``), not about a long bone's far-away vertex centroid.
3. LM (or pattern search) at each truncation of ``truncations_px``: (20, 10, 5) px for one
   view, (60, 20, 10, 5) px for two.

Optimisers (``options.method``)
-------------------------------
``"lm"``
    Levenberg-Marquardt with Marquardt's diagonal scaling on the analytic Jacobian. Every
    evaluation re-extracts the occluding contours (and re-matches the one-to-one pairs) at
    the pose evaluated, so the objective is always the true one; a trial step is kept only
    if it lowers the cost.
``"pattern"``
    A pattern search on the same cost, as in the KPCA paper (:func:`recon.search.pattern_search`,
    the same function other costs use): poll +/- one step along each
    pattern direction, move to the best improving poll point and double that step, else
    halve all steps; stop when every step is below its tolerance. The pattern is the
    eigenbasis of the local Gauss-Newton Hessian (one Jacobian per stage), so that the
    poorly determined depth and out-of-plane directions get steps of their own size.
    (Re-expressed on recon.search, which steps from the stage's start instead of composing
    each move into the pose: 12 starts each, single plane 0.06 px / 0.08 deg median before
    and after, biplane 0.18-0.20 deg median, final costs within 4 %.)
``"cubic"``
    Fregly's univariate cubic-fit search (:func:`recon.search.cubic_fit_search`: seven
    samples per direction, recentred on the lowest, a least-squares cubic whose adjusted R^2
    and standard error ``s`` steer the spacing, the analytic minimum) on the cost in px^2
    (``tau^2 * cost``, so that ``cubic_noise_px2`` plays the role of Fregly's ``s < 1`` px).
    Directions (``cubic_directions``): ``"hessian"`` (default) -- the eigenvectors of the
    local Gauss-Newton Hessian, most sensitive first (Fregly's sensitivity ordering applied
    to directions), recomputed for up to ``cubic_passes`` passes per stage; ``"pose"`` --
    Fregly's own pose parameters, in-plane rotation and translations first, then the
    out-of-plane rotations and depth (then scale). Measured on the synthetic block of
    tests/test_register.py (single plane, 10 starts within +/-3 mm, +/-20 mm depth, +/-4
    deg): "pose" stalls in the coupled out-of-plane valley (0.6 deg, 1 mm off after the
    schedule) while "hessian" ends at 0.05 px / 0.10 deg median (LM: 0.03 px / 0.07 deg),
    at ~3000 cost evaluations per start instead of LM's ~45. No separate in-plane stage.
``"auto"``
    ``"lm"``; when LM did not converge, a pattern search is run from its result and the
    lower cost kept.

Image pyramid (``options.pyramid_levels``)
-----------------------------------------
With ``pyramid_levels = L > 0`` the coarse truncation stages run on the frame's edges pooled
to half / quarter ... resolution (:func:`recon.costs.evidence_level`: the same edges with their
sub-pixel positions, a camera seen through the pooled image) with the truncation and the
edge offset in that level's pixels: stage ``tau`` runs at level
``min(L, floor(log2(tau / tau_final)))`` (:func:`pyramid_level`), so (20, 10, 5) px with L = 2
is 5 px at quarter, half and full resolution; the contour samples keep their spacing in the
level's pixels (2^-l as many points). The final stage and every reported cost are at full
resolution. See ``pyramid_levels`` for the measured effect and the default.

Starts (``options.starts``)
---------------------------
``"auto"``: the given start, then from its result four out-of-plane tilts
(:func:`tilted_states`) and, single-plane only, the out-of-plane "mirrors" of the result
(:func:`mirror_states`): near-symmetric implants such as femoral components have a second
minimum where the out-of-plane tilt is flipped, ~10-15 deg away. ``"single"``: only the
given start. ``"mirror"``: also the camera-1 mirrors of the *given start*, each through the
whole schedule (for starts from a single-plane estimate whose out-of-plane rotation may be
flipped, e.g. to begin a biplane registration), then the mirrors of the best result.
``"grid64"``: Zhang's 64 starting rotations (a 4 x 4 x 4 grid of offsets about the camera
axes, +/- 0.5 and 1.5 steps of ``grid_step_deg``) run at the coarsest truncation, then the
best ``grid_keep`` refined. An ``int`` ``n``: ``n`` extra random perturbations of the given
start (``perturb_deg``, ``perturb_mm``, seeded). Every start tried is reported in
:attr:`RegistrationResult.starts`.

Progress and cancellation follow :mod:`recon.progress`: ``callback(Progress)`` after every
accepted iteration (``Progress.iteration`` counts all stages and starts), and a set
:class:`~recon.progress.CancelToken` -- checked before every iteration, between trial steps
and during the depth search -- raises :class:`~recon.progress.Cancelled` whose ``partial``
is the best result so far (``cancelled=True``).

Uncertainty
-----------
From the final linearisation: ``cov = (J^T J)^-1 * s^2`` with ``s^2 = r^T r / (m - p)`` over
the m residuals that carry information (points within the truncation distance), i.e.
Zhang's precision. It ignores the correlation between neighbouring contour samples, so
it is optimistic; use it to compare frames and DOFs. Reported per bone and DOF in mm and
deg, both for the local parameters (rotations about the camera-1 axes through the
centroid, centroid translation along them) and for the JointTrack parameters.

Flags
-----
``RegistrationResult.flags`` lists reasons to review a result: ``"not_converged"``,
``"poor_fit"`` (fewer than ``min_inlier_fraction`` of a bone's outline points within the
final truncation of an edge in some view), ``"ambiguous_mirror"`` (another start reached a
pose more than 3 deg away at a cost within 5 %), ``"partly_outside_view"`` (less than 10 % of
a bone's contour in some view at the initial pose).
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.spatial.transform import Rotation

from .costs import (
    DEFAULT_TRUNCATIONS_PX, BoneState, CollisionPenalty, CostWeights, FrameCost, FrameEvidence, Linearisation,
    contour_sample, edge_polarity, evidence_level, model_centre, project_with_jacobian, visible_centre, visible_fraction,
)
from .features import sample_map
from .mesh import SurfaceMesh
from .pose import Pose, pose_distance
from .progress import Cancelled, CancelToken, Progress, ProgressCallback

__all__ = [
    "RegistrationOptions", "RegistrationResult", "StartRecord", "register_frame", "mirror_states",
    "perturbed_states", "tilted_states", "grid64_states", "pyramid_level", "METHODS", "SINGLE_VIEW_TRUNCATIONS_PX",
]

METHODS = ("auto", "lm", "cubic", "pattern")
_LOCAL_DOFS = ("rx_deg", "ry_deg", "rz_deg", "x_mm", "y_mm", "z_mm")
_JT_DOFS = ("x_mm", "y_mm", "z_mm", "z_rot_deg", "x_rot_deg", "y_rot_deg")
#: the default schedule for one view: :data:`recon.costs.DEFAULT_TRUNCATIONS_PX` and a 3 px stage
SINGLE_VIEW_TRUNCATIONS_PX: tuple[float, ...] = (*DEFAULT_TRUNCATIONS_PX, 3.0)


@dataclass(frozen=True)
class RegistrationOptions:
    """Settings of :func:`register_frame` (defaults measured on the real Kneel_1 frames).

    method : "auto", "lm", "cubic" or "pattern" (see the module notes).
    truncations_px : the coarse-to-fine truncation schedule; ``None``: (20, 10, 5, 3) px for
        one view (:data:`SINGLE_VIEW_TRUNCATIONS_PX`), (60, 20, 10, 5) for two (a depth error
        of camera 1 is an in-plane offset of tens of pixels in camera 2). The single-view 3 px
        stage: in one view the depth rests on the size of the outline alone, and the parts of
        an attenuated bone's outline whose edge lies 1.5-3 px further in than elsewhere (a
        thin ridge such as the trochlear facet, the joint line) pulled the size, hence the
        depth, while they were inside the truncation. Measured (``fluorokin bench pose`` set
        2, single plane, 30 attenuated Fregly random-knee frames, femur and tibia together,
        ``auto``): femur depth precision 2.91 -> 2.26 mm, rotations 0.39/0.38/0.15 ->
        0.33/0.29/0.13 deg; tibia gross failures 2 -> 0; a further 2 px stage: femur depth
        2.41 mm.
    weights : :class:`recon.costs.CostWeights` (edge, matched, collision).
    spacing_px : contour sample spacing in the image.
    contour : "outer" (silhouette outline; implants) or "all" (with internal contours).
    edge_offset_px : edge-bias correction, px inward (see :class:`recon.costs.FrameCost`), one
        number or a mapping ``model name -> px`` (a bone and an implant differ). The
        default 0.5 px was measured on the real implants (the steepest gradient lies 0.3-0.9 px
        inside the reference outlines); issue 3 item 6 calibrates it on synthetic images.
    edge_model : "auto", "line" or "distance" (see :class:`recon.costs.FrameCost`).
    edge_offset_model, edge_offset_rounds : "constant" (default: ``edge_offset_px`` everywhere;
        implants, flat-shaded images) or "profile" (attenuated bone): after the starts, the
        best result is refined ``edge_offset_rounds`` times at the final truncation with a
        per-point offset, the constant plus :func:`recon.edge_offsets.edge_offset_variation`
        predicted at the current poses (the edge lies further in where the ray skims a thin
        ridge). Measured (bench pose set 2, single plane, 30 attenuated random-knee frames,
        both bones): femur depth precision 2.26 -> 1.62 mm, rotations 0.33/0.29/0.13 ->
        0.23/0.23/0.08 deg (see :mod:`recon.edge_offsets`).
    polarity : +1 (the model is darker than its surroundings: bone and metal in fluoroscopy as
        displayed here, the default), -1 (brighter: inverted displays), 0 (either), or "auto"
        (decided per view from the edges at the initial pose, see
        :func:`recon.costs.edge_polarity`; unreliable when the start is tens of pixels off).
    fit_scale : also fit Zhang's isotropic scale factor per bone.
    max_iterations : LM iterations per truncation stage (pattern search: polls per stage x 4;
        cubic-fit search: sweeps over the directions per pass = max_iterations // 4).
    starts : "auto", "single", "mirror", "grid64" or an int (see the module notes).
    refine_truncations_px : schedule for the extra starts (they begin near a minimum).
    mirror_max_deg : largest out-of-plane flip tried as a mirror start.
    tilt_deg : "auto" starts also re-start from the first result tilted by +/- this much
        about the two axes across camera 1's line of sight (0: no tilts).
    grid_step_deg, grid_keep : the 64-start grid spacing and how many are refined.
    perturb_deg, perturb_mm, seed : random extra starts.
    max_step_rad, max_step_mm : the largest LM step per bone.
    inplane_first : single-plane only: begin the given start with an LM stage restricted to
        the in-plane DOFs (rotation about the line of sight, translation across it), as
        Fregly orders the search, so that an in-plane offset is not absorbed by out-of-plane
        rotation.
    occlusion : two bones: leave out outline points hidden behind the other bone (see
        :class:`recon.costs.FrameCost`).
    outside_view : "ignore" or "penalise" outline points outside the image or its ignore mask
        (see :class:`recon.costs.FrameCost`).
    min_inlier_fraction : flag "poor_fit" when fewer contour samples end within the final
        truncation of an edge (per bone and view).
    collision_tolerance_mm : penetration allowed before the collision term acts.
    depth_search_mm, depth_step_mm, depth_search_truncation_px, depth_search_keep_start : two
        views: before the given start's first stage, each bone is slid along camera 1's line
        of sight by up to +/- ``depth_search_mm`` and put where the cost at
        ``depth_search_truncation_px`` (None: the first, coarsest truncation) is lowest (0: no
        search); with ``depth_search_keep_start`` the unsearched start runs as well and the
        lower final cost wins. Measured (bench pose set 1 biplane, 30 frames, each bone
        alone): searched at 60 px, tibia 7 gross failures (the slide preferred depths 15-25
        mm off when the start's rotation was 3-4 deg off); at 10 px with the start kept,
        femur 0 and tibia 0. One view: the same search after
        the in-plane stage when ``single_depth_search`` (there the slide changes only the size
        of the projection; it catches starts whose depth is tens of mm off, which the coarse
        LM stage otherwise follows further off along the flat depth valley: synthetic set 2,
        30 attenuated random-pose frames, 2 of the femur's 6 gross failures).
    image_term, image_band_px : the ``image`` cost term (:class:`recon.costs.CostWeights`,
        :meth:`recon.costs.FrameCost.fix_image_edges`): Fregly's direction, each image edge
        point within ``image_band_px`` of the outlines at the initial pose to the nearest
        projected outline point. Without it a model can shrink (move away from the source)
        onto the inner edges of an attenuated bone -- the far condyle's outline, the tibial
        plateau -- and leave the outer edges unexplained: the wrong minima of single-plane
        registration were almost all such (z -10 to -90 mm). "single" (default): on with
        weight 1 for one view (when ``weights.image`` is 0); "on"; "off". Measured
        (``fluorokin bench pose``, single plane, 30 Fregly random-knee frames, both bones
        together): set 2 femur gross 3 -> 0, tibia 1 -> 2; set 3 (flat) tibia rotation
        precision 0.41/0.36/0.35 -> 0.26/0.12/0.10 deg; at 2-3x the time per frame. Off for
        two views: there the second camera fixes the size, and on the real subject0 implants
        the band's clutter pulled the femoral component 38 px off in camera 2.
    single_depth_search : see ``depth_search_mm`` (on by default; the tracking preset of
        :mod:`recon.track` turns it off, a neighbour's depth being the better guess).
    rotation_centre : "visible" (default): each bone turns (and scales) about the centroid of
        its vertices that project into the images at the initial pose
        (:func:`recon.costs.visible_centre`); "centroid": about the vertex centroid. A whole
        femur's centroid lies ~140 mm up its shaft, often outside the field of view, and
        rotating about it swings the condyles sideways, a coupling that the Marquardt-scaled
        LM and its step limits follow badly. Measured (``fluorokin bench pose`` set 2, single
        plane, 30 attenuated Fregly random-knee frames, femur alone, ``auto``): gross failures
        6 -> 2, and without them the precision of y 0.34 -> 0.10 mm and rx 0.90 -> 0.36 deg.
    max_travel_mm : a step that takes a bone's centroid further than this from where the
        registration started is refused (guards against running away along the flat depth
        direction when the model has lost the edges).
    cubic_directions : method "cubic": "hessian" (eigenvectors of the local Gauss-Newton
        Hessian, most sensitive first) or "pose" (Fregly's pose parameters, in-plane first).
    cubic_noise_px2, cubic_r2_min : method "cubic": the region thresholds on the standard
        error ``s`` (px^2, of the cost times tau^2) and the adjusted R^2 (Fregly: 1 and 0.99).
    cubic_passes : method "cubic", "hessian" directions: passes per truncation stage, each
        with directions recomputed at the previous pass's result (stops early when a pass
        gains less than the relative tolerance).
    pyramid_levels : coarse-to-fine image pyramid: the coarse truncation stages run on edges
        pooled to 2^-l resolution, l <= pyramid_levels (see the module notes); 0 = off, the
        default, because 2 did not win everywhere (LM, machine loaded, times are upper bounds):
        synthetic SSM single-plane 640x480 frames (36 starts each, success = 90 % of visible
        vertices within 1 px and rotation within 1 deg): flat, issue range 0.83 -> 0.78,
        twice the range 0.81 -> 0.86 (90th-percentile px 2.1 -> 1.0); attenuated 0.08 -> 0.06
        (p90 px 6.6 -> 4.7); time per frame the same within noise, +10 % evaluations. Real
        Kneel_1 (40 runs): 40/40 either way, worst rotation 0.83 -> 0.60 deg, 1.8 -> 1.0 s.
        Subject0 biplane femoral component: one frame fits its edges 0.06 px worse than the
        reference (0.51 px RMS), failing tests/test_register_realdata.py's fit check.
    """

    method: str = "auto"
    truncations_px: tuple | None = None
    weights: CostWeights = CostWeights()
    spacing_px: float = 2.0
    contour: str = "outer"
    edge_offset_px: float | Mapping = 0.5
    edge_model: str = "auto"
    edge_offset_model: str = "constant"
    edge_offset_rounds: int = 2
    polarity: str | int = 1
    coarse_edge_model: str | None = None
    inplane_first: bool = True
    occlusion: bool = True
    outside_view: str = "ignore"
    fit_scale: bool = False
    max_iterations: int = 40
    starts: str | int = "auto"
    refine_truncations_px: tuple = (10.0, 5.0)
    mirror_max_deg: float = 60.0
    tilt_deg: float = 5.0
    grid_step_deg: float = 10.0
    grid_keep: int = 3
    perturb_deg: float = 8.0
    perturb_mm: float = 3.0
    seed: int = 0
    max_step_rad: float = 0.1
    max_step_mm: float = 40.0
    min_inlier_fraction: float = 0.5
    collision_tolerance_mm: float = 0.5
    max_travel_mm: float = 150.0
    depth_search_mm: float = 40.0
    depth_step_mm: float = 2.0
    single_depth_search: bool = True
    rotation_centre: str = "visible"
    image_band_px: float = 10.0
    image_term: str = "single"
    depth_search_truncation_px: float | None = 10.0
    depth_search_keep_start: bool = True
    cubic_directions: str = "hessian"
    cubic_noise_px2: float = 1.0
    cubic_passes: int = 3
    pyramid_levels: int = 0
    cubic_r2_min: float = 0.99

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"unknown method {self.method!r} (expected one of {', '.join(METHODS)})")
        if self.truncations_px is not None and (not self.truncations_px
                                                or any(not (float(t) > 0) for t in self.truncations_px)):
            raise ValueError(f"truncations must be positive pixel distances, got {self.truncations_px}")
        if not self.image_band_px > 0:
            raise ValueError(f"image_band_px must be a positive pixel distance, got {self.image_band_px}")
        if self.depth_search_truncation_px is not None and not float(self.depth_search_truncation_px) > 0:
            raise ValueError("depth_search_truncation_px must be a positive pixel distance or None, "
                             f"got {self.depth_search_truncation_px}")
        if self.image_term not in ("single", "on", "off"):
            raise ValueError(f"unknown image_term {self.image_term!r} (single, on or off)")
        if self.rotation_centre not in ("visible", "centroid"):
            raise ValueError(f"unknown rotation_centre {self.rotation_centre!r} (visible or centroid)")
        if isinstance(self.starts, str) and self.starts not in ("auto", "single", "mirror", "grid64"):
            raise ValueError(f"unknown starts {self.starts!r} (auto, single, mirror, grid64 or a number)")
        if not isinstance(self.starts, str) and int(self.starts) < 0:
            raise ValueError("the number of extra starts must be >= 0")
        if not self.spacing_px > 0:
            raise ValueError("the contour sample spacing must be positive")
        if int(self.pyramid_levels) < 0:
            raise ValueError(f"pyramid_levels must be >= 0, got {self.pyramid_levels}")
        if self.edge_offset_model not in ("constant", "profile"):
            raise ValueError(f"unknown edge_offset_model {self.edge_offset_model!r} (constant or profile)")
        if int(self.edge_offset_rounds) < 1:
            raise ValueError(f"edge_offset_rounds must be >= 1, got {self.edge_offset_rounds}")
        if self.cubic_directions not in ("hessian", "pose"):
            raise ValueError(f"unknown cubic_directions {self.cubic_directions!r} (hessian or pose)")


@dataclass
class StartRecord:
    """One start tried: where it began, where it ended, its final cost."""

    label: str
    start: dict
    poses: dict
    cost: float
    iterations: int
    converged: bool
    scales: dict | None = None


@dataclass
class RegistrationResult:
    """The outcome of :func:`register_frame`.

    poses : final pose per bone (model -> world, i.e. camera 1).
    cost, terms : final cost at the last truncation and its weighted terms.
    iterations, evaluations : optimiser iterations and cost evaluations, all starts.
    seconds : wall time.
    converged : the kept start converged in its last stage.
    scales : fitted scale per bone (``None`` without ``fit_scale``); the scaled model is
        ``X = R (c + s (X_model - c)) + t`` with ``c = centres_mm[bone]``.
    std_local : per bone, 1-sigma of rotations about the camera-1 axes through the centroid
        (deg) and of the centroid's position (mm); keys ``rx_deg .. z_mm`` (+ ``scale``).
    std_jts : per bone, 1-sigma of the JointTrack parameters ``x_mm, y_mm, z_mm, z_rot_deg,
        x_rot_deg, y_rot_deg``.
    covariance : per bone, the local-parameter covariance (rad, mm[, scale]).
    inlier_fraction : per bone and view (``"femur/cam1"``), fraction of the contour samples
        that can show an edge (in view, not occluded) within the final truncation of one.
    starts : every start tried (the kept one is ``starts[best_start]``).
    flags : reasons to review the result ("not_converged", "poor_fit", "ambiguous_mirror",
        "partly_outside_view", ...). Empty when nothing looked wrong.
    cancelled : True for the partial result carried by :class:`recon.progress.Cancelled`.
    """

    poses: dict
    cost: float
    terms: dict
    iterations: int
    seconds: float
    converged: bool
    method: str
    scales: dict | None = None
    std_local: dict = field(default_factory=dict)
    std_jts: dict = field(default_factory=dict)
    covariance: dict = field(default_factory=dict)
    inlier_fraction: dict = field(default_factory=dict)
    starts: list = field(default_factory=list)
    best_start: int = 0
    flags: list = field(default_factory=list)
    evaluations: int = 0
    cancelled: bool = False
    centres_mm: dict = field(default_factory=dict)

    @property
    def pose(self) -> Pose:
        """The pose of the first (or only) bone."""
        return next(iter(self.poses.values()))

    @property
    def flagged(self) -> bool:
        return bool(self.flags)


# ---------------------------------------------------------------------------------------------
# Start generation
# ---------------------------------------------------------------------------------------------
def _principal_axes(mesh: SurfaceMesh) -> np.ndarray:
    cached = mesh.__dict__.get("_register_axes")
    if cached is None:
        v = mesh.vertices - model_centre(mesh)
        _, vecs = np.linalg.eigh(v.T @ v)
        cached = vecs.T.copy()
        mesh.__dict__["_register_axes"] = cached
    return cached


def _turn_centre(mesh: SurfaceMesh, centre_model) -> np.ndarray:
    """The model point a start generator turns about: ``centre_model``, or the vertex centroid."""
    return model_centre(mesh) if centre_model is None else np.asarray(centre_model, float)


def _with_rotation_about_centre(state: BoneState, centre_model, rotation_world: np.ndarray) -> BoneState:
    c = np.asarray(centre_model, float)
    c_world = state.pose.apply(c[None])[0]
    r_new = rotation_world @ state.pose.rotation
    return BoneState(Pose.from_rt(r_new, c_world - r_new @ c), state.scale)


def mirror_states(mesh: SurfaceMesh, state: BoneState, camera, *, max_angle_deg: float = 40.0,
                  min_angle_deg: float = 1.0, centre_model=None) -> list[tuple[str, BoneState]]:
    """Out-of-plane "mirror" poses of a nearly symmetric model seen by ``camera``.

    With ``d`` the line of sight to the centroid in the model frame and ``n`` a principal
    axis (a symmetry-plane normal of a near-symmetric model is one), viewing along
    ``d' = 2 (d.n) n - d`` shows the same silhouette up to an in-plane rotation: the
    out-of-plane tilt about ``n`` is flipped. Each flip of less than ``max_angle_deg`` gives a
    start; the centroid (or ``centre_model``) stays put and the in-plane part is left to the
    optimiser. ``centre_model`` here and in the other start generators: the model point turned
    about (default the vertex centroid).
    """
    c = _turn_centre(mesh, centre_model)
    c_world = state.pose.apply(c[None])[0]
    a = _sight_axes(state, c, camera)[0]
    r = state.pose.rotation
    d = r.T @ a
    out = []
    for k, n in enumerate(_principal_axes(mesh)):
        d2 = 2.0 * (d @ n) * n - d
        angle = math.degrees(math.acos(float(np.clip(d @ d2, -1.0, 1.0))))
        if not (min_angle_deg <= angle <= max_angle_deg):
            continue
        axis = np.cross(d2, d)
        axis /= np.linalg.norm(axis)
        q = Rotation.from_rotvec(axis * math.radians(angle)).as_matrix()  # q @ d2 == d
        r_new = r @ q
        out.append((f"mirror axis {k} ({angle:.1f} deg)",
                    BoneState(Pose.from_rt(r_new, c_world - r_new @ c), state.scale)))
    return out


def tilted_states(mesh: SurfaceMesh, state: BoneState, camera, *, tilt_deg: float = 5.0,
                  centre_model=None) -> list[tuple[str, BoneState]]:
    """Four out-of-plane tilts of ``state``: +/- ``tilt_deg`` about the two axes across the line
    of sight through the centroid (the DOFs single-plane registration resolves worst)."""
    c = _turn_centre(mesh, centre_model)
    _a, u1, u2 = _sight_axes(state, c, camera)
    out = []
    for name, axis in (("u", u1), ("v", u2)):
        for sign in (1.0, -1.0):
            rot = Rotation.from_rotvec(axis * sign * math.radians(tilt_deg)).as_matrix()
            out.append((f"tilt {'+' if sign > 0 else '-'}{tilt_deg:g} deg about {name}",
                        _with_rotation_about_centre(state, c, rot)))
    return out


def perturbed_states(mesh: SurfaceMesh, state: BoneState, n: int, *, deg: float, mm: float,
                     rng: np.random.Generator, centre_model=None) -> list[tuple[str, BoneState]]:
    """``n`` random perturbations: rotations uniform in +/- ``deg`` about each camera axis through
    the centroid, centroid shifts uniform in +/- ``mm`` in x and y (and 5x that in z)."""
    c = _turn_centre(mesh, centre_model)
    out = []
    for i in range(n):
        rv = np.radians(rng.uniform(-deg, deg, 3))
        shift = rng.uniform(-1, 1, 3) * np.array([mm, mm, 5 * mm])
        s = _with_rotation_about_centre(state, c, Rotation.from_rotvec(rv).as_matrix())
        s = BoneState(Pose.from_rt(s.pose.rotation, s.pose.translation_mm + shift), s.scale)
        out.append((f"random {i + 1}", s))
    return out


def grid64_states(mesh: SurfaceMesh, state: BoneState, *, step_deg: float = 10.0,
                  centre_model=None) -> list[tuple[str, BoneState]]:
    """Zhang's 64 starting rotations: offsets of (-1.5, -0.5, 0.5, 1.5) x ``step_deg`` about each
    camera axis through the centroid (rotation vectors), translation kept."""
    c = _turn_centre(mesh, centre_model)
    offsets = (np.arange(4) - 1.5) * step_deg
    out = []
    for ax in offsets:
        for ay in offsets:
            for az in offsets:
                rot = Rotation.from_rotvec(np.radians([ax, ay, az])).as_matrix()
                out.append((f"grid ({ax:+.0f},{ay:+.0f},{az:+.0f})", _with_rotation_about_centre(state, c, rot)))
    return out


# ---------------------------------------------------------------------------------------------
# Optimisers
# ---------------------------------------------------------------------------------------------
class _Run:
    """Book-keeping shared by the optimisers of one register_frame call."""

    def __init__(self, names, callback, cancel, centres):
        self.names = list(names)
        self.callback = callback
        self.cancel = cancel
        self.iterations = 0
        self.evaluations = 0
        self.best: tuple[float, list] | None = None
        self.centres = centres
        self.started = time.perf_counter()
        self.method = "lm"
        self.anchor = None
        self.max_travel_mm = float("inf")

    def poses(self, states) -> dict:
        return {n: s.pose for n, s in zip(self.names, states)}

    def admissible(self, states) -> bool:
        """False when a bone's centroid has travelled more than ``max_travel_mm`` from its start."""
        if self.anchor is None:
            return True
        for s, c, a in zip(states, self.centres, self.anchor):
            if np.linalg.norm(s.pose.apply(np.asarray(c)[None])[0] - a) > self.max_travel_mm:
                return False
        return True

    def note(self, lin: Linearisation, stage: str) -> None:
        self.iterations += 1
        if self.best is None or lin.cost < self.best[0]:
            self.best = (lin.cost, list(lin.states), dict(lin.terms))
        if self.callback is not None:
            self.callback(Progress(self.iterations, self.poses(lin.states), lin.cost, dict(lin.terms), None, stage))

    def check(self) -> None:
        if self.cancel is not None and self.cancel.cancelled:
            partial = None
            if self.best is not None:
                cost, states, terms = self.best
                partial = RegistrationResult(
                    self.poses(states), cost, terms, self.iterations, time.perf_counter() - self.started, False,
                    self.method, scales={n: s.scale for n, s in zip(self.names, states)},
                    flags=["cancelled"], evaluations=self.evaluations, cancelled=True,
                    centres_mm={n: np.asarray(c).tolist() for n, c in zip(self.names, self.centres)},
                )
            raise Cancelled("registration cancelled", partial)


def _limit_step(delta: np.ndarray, k: int, max_rad: float, max_mm: float) -> np.ndarray:
    delta = delta.copy()
    for b in range(len(delta) // k):
        rot = delta[b * k:b * k + 3]
        tr = delta[b * k + 3:b * k + 6]
        f = 1.0
        nr, nt = np.linalg.norm(rot), np.linalg.norm(tr)
        if nr > max_rad:
            f = min(f, max_rad / nr)
        if nt > max_mm:
            f = min(f, max_mm / nt)
        delta[b * k:b * k + k] *= f
    return delta


def _sight_axes(state: BoneState, centre_model, camera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit vectors (world frame): ``a`` along the line of sight from ``camera``'s source through the
    bone's centroid, and ``u1``, ``u2`` across it (a right-handed triple with ``a``)."""
    a = state.pose.apply(np.asarray(centre_model, float)[None])[0] - camera.source_position_mm
    a /= np.linalg.norm(a)
    u1 = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
    u1 /= np.linalg.norm(u1)
    return a, u1, np.cross(a, u1)


def _inplane_basis(cost: FrameCost, states, camera) -> np.ndarray:
    """Columns spanning the in-plane DOFs of every bone in ``camera``: rotation about the line of
    sight through the centroid and the two translations across it (Fregly: in-plane first)."""
    k = cost.n_per_bone
    basis = np.zeros((cost.n_params, 3 * len(states)))
    for b, (state, c) in enumerate(zip(states, cost.centres)):
        a, u1, u2 = _sight_axes(state, c, camera)
        basis[b * k:b * k + 3, 3 * b] = a
        basis[b * k + 3:b * k + 6, 3 * b + 1] = u1
        basis[b * k + 3:b * k + 6, 3 * b + 2] = u2
    return basis


def _lm_stage(cost: FrameCost, states, run: _Run, options: RegistrationOptions, stage: str, *, final: bool,
              basis: np.ndarray | None = None):
    """Levenberg-Marquardt at one truncation, optionally in the span of ``basis`` (columns of
    local-parameter steps). Returns ``(linearisation, converged)``."""
    lin = cost.linearise(states)
    run.evaluations += 1
    ftol = 1e-6 if final else 1e-4
    k = cost.n_per_bone
    lam = 1e-3
    nu = 2.0
    for _ in range(options.max_iterations):
        run.check()
        jac, res = lin.jacobian, lin.residuals
        if basis is not None:
            jac = jac @ basis
        g = jac.T @ res
        h = jac.T @ jac
        diag = np.diag(h).copy()
        floor = 1e-9 * max(float(diag.max()), 1e-30)
        diag = np.maximum(diag, floor)
        accepted = None
        for _inner in range(6):
            if _inner:
                run.check()
            try:
                xi = np.linalg.solve(h + lam * np.diag(diag), -g)
            except np.linalg.LinAlgError:
                lam *= nu
                nu *= 2.0
                continue
            delta = xi if basis is None else basis @ xi
            limited = _limit_step(delta, k, options.max_step_rad, options.max_step_mm)
            if basis is not None and not np.array_equal(limited, delta):
                xi = xi * (np.linalg.norm(limited) / max(np.linalg.norm(delta), 1e-300))
            delta = limited
            trial_states = cost.step(lin.states, delta)
            if not run.admissible(trial_states):
                lam *= nu
                nu *= 2.0
                continue
            trial = cost.linearise(trial_states)
            run.evaluations += 1
            predicted = -(2.0 * g @ xi + xi @ h @ xi)
            actual = lin.cost - trial.cost
            if actual > 0 and np.isfinite(trial.cost):
                rho = actual / predicted if predicted > 0 else 0.0
                lam *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
                nu = 2.0
                accepted = (trial, delta, actual)
                break
            lam *= nu
            nu *= 2.0
            if lam > 1e12:
                break
        if accepted is None:
            return lin, True  # no step lowers the cost: a (local) minimum at this resolution
        old_cost = lin.cost
        lin, delta, actual = accepted
        run.note(lin, stage)
        small_step = all(
            np.linalg.norm(delta[b * k:b * k + 3]) < 2e-6 and np.linalg.norm(delta[b * k + 3:b * k + 6]) < 2e-4
            for b in range(len(cost.meshes))
        )
        if actual <= ftol * old_cost or small_step:
            return lin, True
    return lin, False


def _pattern_directions(lin: Linearisation) -> np.ndarray:
    """Poll directions (rows): the eigenvectors of the Gauss-Newton Hessian ``J^T J``, each
    scaled so that a unit step raises the quadratic model of the cost by one unit."""
    h = lin.jacobian.T @ lin.jacobian
    scale = np.sqrt(np.maximum(np.diag(h), 1e-12 * max(float(np.diag(h).max()), 1e-30)))
    hs = h / np.outer(scale, scale)  # Jacobi-scaled: conditioning of the eigen-decomposition
    values, vectors = np.linalg.eigh(hs)
    values = np.maximum(values, 1e-9 * max(float(values.max()), 1e-30))
    return (vectors / np.sqrt(values)).T / scale


def _pattern_stage(cost: FrameCost, states, run: _Run, options: RegistrationOptions, stage: str, *, final: bool):
    """Pattern search at one truncation (the KPCA paper's optimiser, :func:`recon.search.pattern_search`):
    poll +/- one step along each direction of the pattern, move to the best improving point and
    double that step, or halve every step when no poll point improves; stop when every step is
    below tolerance.

    The pattern is the basis of the local quadratic model (:func:`_pattern_directions`,
    from one Jacobian per stage): a compass search along the raw parameters stalls in the
    narrow valleys of the depth and out-of-plane directions. The search runs over the
    coefficients of a step from the stage's start; each direction's step is capped where
    :func:`_limit_step` would shorten it (``max_step_rad``, ``max_step_mm``).
    """
    from .search import pattern_search

    lin = cost.linearise(states)
    run.evaluations += 1
    states = list(lin.states)
    dirs = _pattern_directions(lin)
    k = cost.n_per_bone
    caps = np.full(len(dirs), np.inf)
    for b in range(len(states)):
        rot = np.linalg.norm(dirs[:, b * k:b * k + 3], axis=1)
        tr = np.linalg.norm(dirs[:, b * k + 3:b * k + 6], axis=1)
        with np.errstate(divide="ignore"):
            caps = np.minimum(caps, np.minimum(options.max_step_rad / rot, options.max_step_mm / tr))
    base = max(math.sqrt(max(lin.cost, 0.0)), 1e-4)
    objective, report, seen = _search_objective(cost, states, run, stage)
    seen[np.zeros(cost.n_params).tobytes()] = lin
    res = pattern_search(objective, np.zeros(cost.n_params), 0.5 * base, tolerances=(1e-3 if final else 1e-2) * base,
                         directions=dirs, max_steps=caps, max_evaluations=None,
                         max_iterations=options.max_iterations * 4, callback=report)
    return seen[res.x.tobytes()], res.converged


def _search_objective(cost: FrameCost, states, run: _Run, stage: str, *, scale: float = 1.0):
    """``(objective, report, seen)`` for a derivative-free search (:mod:`recon.search`) over the
    local step ``x`` from ``states``: ``objective(x)`` is ``scale`` times the frame cost at the
    stepped states (inf where :meth:`_Run.admissible` refuses them; the cancel token is checked
    first), every evaluation's linearisation is kept in ``seen`` by ``x``'s bytes, and
    ``report`` relays a search iteration to the run's progress."""
    seen: dict = {}

    def objective(x):
        run.check()
        trial_states = cost.step(states, x)
        if not run.admissible(trial_states):
            return math.inf
        trial = cost.linearise(trial_states, jacobian=False)
        run.evaluations += 1
        seen[x.tobytes()] = trial
        return scale * trial.cost

    def report(_iteration, x, _value):
        run.note(seen[x.tobytes()], stage)

    return objective, report, seen


def _cubic_basis(cost: FrameCost, states, camera) -> tuple[np.ndarray, np.ndarray]:
    """Fregly's six pose parameters per bone as columns of local-parameter steps, in-plane first.

    Returns ``(basis, kind)``: columns ordered as every bone's in-plane DOFs
    (rotation about camera 1's line of sight through the centroid [rad], the two centroid
    translations across it [mm]), then every bone's out-of-plane DOFs (the two rotations
    across the line of sight [rad], the translation along it [mm]), then the scales;
    ``kind`` labels each column 0 in-plane rotation, 1 in-plane translation, 2 out-of-plane
    rotation, 3 depth, 4 scale.
    """
    k = cost.n_per_bone
    nb = len(states)
    inplane, outplane, scale = [], [], []
    for b, (state, c) in enumerate(zip(states, cost.centres)):
        a, u1, u2 = _sight_axes(state, c, camera)

        def col(rot=None, tr=None, sc=False):
            v = np.zeros(cost.n_params)
            if rot is not None:
                v[b * k:b * k + 3] = rot
            if tr is not None:
                v[b * k + 3:b * k + 6] = tr
            if sc:
                v[b * k + 6] = 1.0
            return v

        inplane += [(col(rot=a), 0), (col(tr=u1), 1), (col(tr=u2), 1)]
        outplane += [(col(rot=u1), 2), (col(rot=u2), 2), (col(tr=a), 3)]
        if k == 7:
            scale.append((col(sc=True), 4))
    cols = inplane + outplane + scale
    basis = np.stack([c for c, _ in cols], axis=1)
    kind = np.array([t for _, t in cols])
    assert basis.shape == (cost.n_params, cost.n_params) and nb * k == cost.n_params
    return basis, kind


#: Initial sample spacing of the cubic-fit search by DOF kind (see :func:`_cubic_basis`) at the
#: 20 px truncation: in-plane rotation, in-plane translation, out-of-plane rotation, depth, scale.
_CUBIC_STEPS = np.array([math.radians(1.0), 1.0, math.radians(2.0), 4.0, 0.01])
#: Convergence tolerances by DOF kind at the final truncation (x5 at coarser ones).
_CUBIC_TOLERANCES = np.array([math.radians(0.005), 0.005, math.radians(0.01), 0.02, 1e-4])


def _cubic_stage(cost: FrameCost, states, run: _Run, options: RegistrationOptions, stage: str, *, final: bool):
    """Fregly's univariate cubic-fit search (:func:`recon.search.cubic_fit_search`) at one
    truncation. The objective is the cost in px^2 (``tau^2 * cost``: the mean squared truncated
    edge distance for the edge term), so that the noise threshold ``options.cubic_noise_px2``
    has pixel units like Fregly's ``s < 1`` (his cost was a mean edge distance in px).

    Search directions (``options.cubic_directions``): ``"pose"`` -- Fregly's pose parameters
    (:func:`_cubic_basis`: in-plane rotation and translations first, then the out-of-plane
    rotations and depth, then scale); ``"hessian"`` -- the eigenvectors of the local
    Gauss-Newton Hessian (:func:`_pattern_directions`, one Jacobian per stage), most sensitive
    first: Fregly's sensitivity ordering applied to directions instead of single parameters,
    which removes the coupling that makes a one-parameter-at-a-time search zig-zag.
    """
    tau = cost.truncation_px
    scale = 1.0 if final else 5.0
    s_max = float(options.cubic_noise_px2)
    ftol = 1e-6 if final else 1e-4
    lin = cost.linearise(states, jacobian=options.cubic_directions != "pose")
    run.evaluations += 1
    converged = False
    for _pass in range(max(1, int(options.cubic_passes))):
        before = lin.cost
        lin, converged = _cubic_pass(cost, lin, run, options, stage, tau, scale, s_max, ftol)
        if before - lin.cost <= ftol * lin.cost:
            break
    return lin, converged


def _cubic_pass(cost: FrameCost, start: Linearisation, run: _Run, options, stage, tau, scale, s_max, ftol):
    """One cubic-fit search from ``start`` along directions fixed at ``start``; returns the best
    linearisation (with the Jacobian, for the next pass's directions) and the search's
    convergence."""
    from .search import cubic_fit_search

    states = list(start.states)
    objective, report, seen = _search_objective(cost, states, run, stage, scale=tau * tau)  # cost in px^2
    if options.cubic_directions == "pose":
        basis, kind = _cubic_basis(cost, states, cost.views[0].camera)
        dirs = basis.T
        tol = _CUBIC_TOLERANCES[kind] * scale
        steps = np.maximum(_CUBIC_STEPS[kind] * max(tau / float(DEFAULT_TRUNCATIONS_PX[0]), 0.25), 4.0 * tol)
        h_max = 16.0 * _CUBIC_STEPS[kind]
        order = None
    else:
        dirs = _pattern_directions(start)  # rows; a unit step raises the quadratic model by 1
        k = cost.n_per_bone
        per_param = np.array([_CUBIC_TOLERANCES[0]] * 3 + [_CUBIC_TOLERANCES[1]] * 3 + [_CUBIC_TOLERANCES[4]] * (k - 6))
        per_param = np.tile(per_param, len(states)) * scale
        tol = np.min(per_param[None, :] / np.maximum(np.abs(dirs), 1e-300), axis=1)
        # seven samples spanning a predicted rise of ~ s_max (the rule widens them)
        steps = np.maximum(np.full(len(dirs), math.sqrt(s_max / 9.0) / tau), 4.0 * tol)
        h_max = 64.0 * steps
        order = list(range(len(dirs) - 1, -1, -1))  # eigh: ascending eigenvalues
    seen[np.zeros(cost.n_params).tobytes()] = start
    res = cubic_fit_search(objective, np.zeros(cost.n_params), steps, tolerances=tol, directions=dirs,
                           dof_order=order, max_steps=h_max, s_max=s_max, r2_min=float(options.cubic_r2_min),
                           ftol_rel=ftol, max_sweeps=max(1, options.max_iterations // 4), callback=report)
    best = seen.get(res.x.tobytes())
    if best is None:  # pragma: no cover - the best point is always an evaluated one
        best = cost.linearise(cost.step(states, res.x), jacobian=False)
    lin = cost.linearise(best.states)  # with the Jacobian: the next pass's directions
    run.evaluations += 1
    return lin, res.converged


def _depth_search(cost: FrameCost, states, camera, run: _Run, options) -> list:
    """Biplane: slide each bone along camera 1's line of sight through its centroid (+/-
    ``depth_search_mm`` in ``depth_step_mm`` steps) and keep the lowest coarse cost. Camera 1
    hardly sees depth; the other camera sees it as an in-plane offset that can exceed the
    coarse truncation (20 mm of depth is ~65 px in a typical second view)."""
    states = list(states)
    offsets = np.arange(-options.depth_search_mm, options.depth_search_mm + 1e-9, options.depth_step_mm)
    for b, (state, c) in enumerate(zip(states, cost.centres)):
        a = _sight_axes(state, c, camera)[0]
        best = None
        for off in offsets:
            run.check()
            trial = list(states)
            trial[b] = BoneState(Pose.from_rt(state.pose.rotation, state.pose.translation_mm + off * a), state.scale)
            value = cost.linearise(trial, jacobian=False).cost
            run.evaluations += 1
            if best is None or value < best[0] - 1e-12 or (abs(value - best[0]) <= 1e-12 and abs(off) < abs(best[1])):
                best = (value, off, trial[b])
        states[b] = best[2]
    run.check()
    return states


def _run_schedule(costs: dict, states, truncations, run: _Run, options, method: str, label: str,
                  inplane_camera=None, free=None):
    """One start through the truncation schedule. ``free``: LM only, the bones (indices) it
    may move, the others held (a restart of one bone of two should not trade the other bone's
    fit for its own)."""
    converged = True
    lin = None
    stage_fn = {"lm": _lm_stage, "pattern": _pattern_stage, "cubic": _cubic_stage}[method]
    if free is not None and method == "lm" and len(states) > 1:
        k = costs[float(truncations[0])].n_per_bone
        cols = [b * k + i for b in free for i in range(k)]
        held = np.zeros((k * len(states), len(cols)))
        held[cols, np.arange(len(cols))] = 1.0
        stage_fn = lambda *a, **kw: _lm_stage(*a, basis=held, **kw)  # noqa: E731
    if inplane_camera is not None and method == "lm":
        tau = float(truncations[0])
        basis = _inplane_basis(costs[tau], states, inplane_camera)
        lin, _ = _lm_stage(costs[tau], states, run, options, f"{method} {label} in-plane trunc {tau:g}px",
                           final=False, basis=basis)
        states = lin.states
        if options.single_depth_search and options.depth_search_mm > 0:
            states = _depth_search(costs[tau], states, inplane_camera, run, options)
    for i, tau in enumerate(truncations):
        final = i == len(truncations) - 1
        lin, converged = stage_fn(costs[float(tau)], states, run, options, f"{method} {label} trunc {tau:g}px",
                                  final=final)
        states = lin.states
    return lin, converged


# ---------------------------------------------------------------------------------------------
# Entry point
# ---------------------------------------------------------------------------------------------
def _as_named(meshes, init, names):
    if isinstance(meshes, SurfaceMesh):
        meshes = {(names[0] if names else meshes.name): meshes}
    if not isinstance(meshes, Mapping):
        meshes = dict(zip(names or [m.name for m in meshes], meshes))
    if isinstance(init, (Pose, BoneState)):
        init = {next(iter(meshes)): init}
    if not isinstance(init, Mapping):
        init = dict(zip(meshes, init))
    if set(init) != set(meshes):
        raise ValueError(f"give one initial pose per model: models {sorted(meshes)}, poses {sorted(init)}")
    if len(meshes) not in (1, 2):
        raise ValueError(f"register one or two bones at a time, got {len(meshes)}")
    names = list(meshes)
    states = [init[n] if isinstance(init[n], BoneState) else BoneState(init[n]) for n in names]
    return names, [meshes[n] for n in names], states


def register_frame(
    meshes,
    views,
    init,
    *,
    options: RegistrationOptions | None = None,
    names: Sequence[str] | None = None,
    callback: ProgressCallback | None = None,
    cancel: CancelToken | None = None,
) -> RegistrationResult:
    """Register one or two bone (or implant) models to one frame from one or two cameras.

    Parameters
    ----------
    meshes : a :class:`~recon.mesh.SurfaceMesh`, a sequence, or a mapping ``name -> mesh``.
    views : one :class:`~recon.costs.FrameEvidence` or a sequence of them (one per camera;
        camera 1's frame is the world frame the poses live in).
    init : initial pose(s): a :class:`~recon.pose.Pose` (or :class:`~recon.costs.BoneState`),
        a sequence in mesh order, or a mapping by name.
    options : :class:`RegistrationOptions`.
    callback, cancel : see :mod:`recon.progress`.

    Raises
    ------
    ValueError
        A view without usable edges, or a model that projects entirely outside every view at
        its initial pose.
    recon.progress.Cancelled
        When ``cancel`` is set; ``exc.partial`` is the best result so far.
    """
    options = options or RegistrationOptions()
    t0 = time.perf_counter()
    names, mesh_list, states0 = _as_named(meshes, init, names)
    views = [views] if isinstance(views, FrameEvidence) else list(views)
    if not 1 <= len(views) <= 2:
        raise ValueError(f"register with one or two views, got {len(views)}")
    for v in views:
        v.require_edges()
    flags: list[str] = []
    for name, mesh, state in zip(names, mesh_list, states0):
        seen = [visible_fraction(mesh, state, v.camera) for v in views]
        if max(seen) == 0.0:
            raise ValueError(
                f"model {name!r} projects entirely outside the image of every view at its initial pose "
                f"(check --init, the pose convention and the calibration)")
        if min(seen) < 0.1:  # long bones reach beyond the field of view: only flag the extreme
            flags.append("partly_outside_view")
    truncations = tuple(float(t) for t in (options.truncations_px or (
        SINGLE_VIEW_TRUNCATIONS_PX if len(views) == 1 else (60.0, *DEFAULT_TRUNCATIONS_PX))))
    collision = None
    weights = options.weights
    if weights.image == 0 and (options.image_term == "on" or (options.image_term == "single" and len(views) == 1)):
        weights = replace(weights, image=1.0)
    elif options.image_term == "off":
        weights = replace(weights, image=0.0)
    if len(mesh_list) == 2 and options.weights.collision > 0:
        collision = CollisionPenalty(mesh_list[0], mesh_list[1], tolerance_mm=options.collision_tolerance_mm)
    centres = [visible_centre(m, s, [v.camera for v in views])
               if options.rotation_centre == "visible" and s.scale == 1.0 else model_centre(m)
               for m, s in zip(mesh_list, states0)]
    polarity = _polarities(mesh_list, states0, views, options, centres)
    offsets = _edge_offsets(options.edge_offset_px, names)
    final_tau = truncations[-1]

    def frame_cost(level: int, tau: float) -> FrameCost:
        f = float(1 << level)
        return FrameCost(mesh_list, [evidence_level(v, level) for v in views], tau / f, weights=weights,
                         spacing_px=options.spacing_px, fit_scale=options.fit_scale, collision=collision,
                         contour=options.contour, edge_offset_px=[o / f for o in offsets],
                         edge_model=options.edge_model, polarity=polarity,
                         occlusion=options.occlusion, outside_view=options.outside_view, centres=centres)

    all_taus = sorted({float(t) for t in (*truncations, *options.refine_truncations_px,
                                          *(() if options.depth_search_truncation_px is None
                                            else (options.depth_search_truncation_px,)))}, reverse=True)
    bases: dict = {}
    costs = {}
    for tau in all_taus:
        level = pyramid_level(tau, final_tau, options.pyramid_levels, min(v.camera.width for v in views))
        if level not in bases:
            bases[level] = frame_cost(level, tau)
            if weights.image > 0:  # Fregly's mask: the image edges near the initial outlines
                bases[level].fix_image_edges(states0, options.image_band_px / float(1 << level))
        costs[tau] = bases[level].with_truncation(tau / float(1 << level))
    if options.coarse_edge_model is not None:
        for tau in all_taus:
            if tau > truncations[-1]:
                costs[tau].edge_model = options.coarse_edge_model
    refine = tuple(options.refine_truncations_px)
    if float(refine[-1]) != final_tau:
        refine = (*refine, final_tau)
    run = _Run(names, callback, cancel, centres)
    run.anchor = [s.pose.apply(c[None])[0] for s, c in zip(states0, centres)]
    run.max_travel_mm = float(options.max_travel_mm)
    method = "lm" if options.method == "auto" else options.method
    run.method = method

    records: list[StartRecord] = []
    finals: list[tuple[Linearisation, bool]] = []

    def attempt(label, start_states, schedule, method_=method, inplane=False, free=None):
        cam = views[0].camera if (inplane and options.inplane_first and len(views) == 1) else None
        before = run.iterations
        lin, conv = _run_schedule(costs, start_states, schedule, run, options, method_, label, inplane_camera=cam,
                                  free=free)
        if float(schedule[-1]) != final_tau:
            lin = costs[final_tau].linearise(lin.states)
        records.append(StartRecord(label, run.poses(start_states), run.poses(lin.states), lin.cost,
                                   run.iterations - before, conv, {n: s.scale for n, s in zip(names, lin.states)}))
        finals.append((lin, conv))
        return lin, conv

    starts = options.starts
    if starts == "grid64":
        # Zhang: 64 starting rotations at the coarsest truncation, the best few refined.
        coarse = truncations[0]
        trial = []
        for b in range(len(mesh_list)):
            for label, s in grid64_states(mesh_list[b], states0[b], step_deg=options.grid_step_deg,
                                          centre_model=centres[b]):
                st = list(states0)
                st[b] = s
                lin, _ = _run_schedule(costs, st, (coarse,), run, options, method, label)
                trial.append((lin.cost, label, lin.states))
        trial.sort(key=lambda t: t[0])
        for _, label, st in trial[:max(1, options.grid_keep)]:
            attempt(label, st, truncations[1:] or (final_tau,))
    else:
        def attempt_full(label, states):
            if len(views) > 1 and options.depth_search_mm > 0:
                tau = truncations[0] if options.depth_search_truncation_px is None else \
                    float(options.depth_search_truncation_px)
                searched = _depth_search(costs[tau], states, views[0].camera, run, options)
                moved = [np.linalg.norm(a.pose.translation_mm - b.pose.translation_mm) > 0.5 * options.depth_step_mm
                         for a, b in zip(searched, states)]
                if any(moved) and options.depth_search_keep_start:
                    # the slide can prefer a wrong depth when the start's rotation is a few degrees
                    # off: the start as given runs too (and, for two bones that both moved, each
                    # bone's searched depth alone); the lowest final cost wins
                    attempt(label, states, truncations, inplane=True)
                    if sum(moved) > 1:
                        for b in range(len(states)):
                            mixed = list(states)
                            mixed[b] = searched[b]
                            attempt(f"{label}, {names[b]} depth searched", mixed, truncations, inplane=True)
                    label = f"{label}, depth searched"
                states = searched
            attempt(label, states, truncations, inplane=True)

        attempt_full("given", states0)
        if starts == "mirror":
            for b in range(len(mesh_list)):
                for label, s in mirror_states(mesh_list[b], states0[b], views[0].camera,
                                              max_angle_deg=options.mirror_max_deg, centre_model=centres[b]):
                    st = list(states0)
                    st[b] = s
                    attempt_full(f"{names[b]} start {label}", st)
        best_lin = min(finals, key=lambda f: f[0].cost)[0]
        extra: list[tuple[str, list]] = []
        want_mirror = starts == "mirror" or (starts == "auto" and len(views) == 1)
        if starts == "auto" and options.tilt_deg > 0:
            for b in range(len(mesh_list)):
                for label, s in tilted_states(mesh_list[b], best_lin.states[b], views[0].camera,
                                              tilt_deg=options.tilt_deg, centre_model=centres[b]):
                    st = list(best_lin.states)
                    st[b] = s
                    extra.append((f"{names[b]} {label}", st, b))
        if want_mirror:
            for b in range(len(mesh_list)):
                for label, s in mirror_states(mesh_list[b], best_lin.states[b], views[0].camera,
                                              max_angle_deg=options.mirror_max_deg, centre_model=centres[b]):
                    st = list(best_lin.states)
                    st[b] = s
                    extra.append((f"{names[b]} {label}", st, b))
        if not isinstance(starts, str) and int(starts) > 0:
            rng = np.random.default_rng(options.seed)
            for b in range(len(mesh_list)):
                for label, s in perturbed_states(mesh_list[b], states0[b], int(starts), deg=options.perturb_deg,
                                                 mm=options.perturb_mm, rng=rng, centre_model=centres[b]):
                    st = list(states0)
                    st[b] = s
                    extra.append((f"{names[b]} {label}", st, b))
        for label, st, b in extra:
            attempt(label, st, refine, free=[b])

    best = int(np.argmin([lin.cost for lin, _ in finals]))
    lin, converged = finals[best]
    if options.method == "auto" and not converged:
        before = run.iterations
        pat_lin, pat_conv = _run_schedule(costs, lin.states, (final_tau,), run, options, "pattern", "polish")
        records.append(StartRecord("pattern polish", run.poses(lin.states), run.poses(pat_lin.states),
                                   pat_lin.cost, run.iterations - before, pat_conv))
        finals.append((pat_lin, pat_conv))
        if pat_lin.cost < lin.cost:
            best, lin, converged = len(finals) - 1, pat_lin, pat_conv

    final_cost = costs[final_tau]
    if options.edge_offset_model == "profile":
        final_cost = final_cost.with_truncation(final_tau)
        start_poses, before, states = run.poses(lin.states), run.iterations, lin.states
        for i in range(int(options.edge_offset_rounds)):
            final_cost.fix_edge_offsets(states)
            lin, converged = _run_schedule({final_tau: final_cost}, states, (final_tau,), run, options, method,
                                           f"edge-offset profile {i + 1}")
            states = lin.states
        records.append(StartRecord("edge-offset profile", start_poses, run.poses(states), lin.cost,
                                   run.iterations - before, converged, {n: s.scale for n, s in zip(names, states)}))
        best = len(records) - 1

    # the final linearisation with the Jacobian (pattern search does not keep one)
    lin = final_cost.linearise(lin.states)
    run.evaluations += 1
    result = _finish(lin, final_cost, names, mesh_list, views, options, run, records, best, converged,
                     flags, time.perf_counter() - t0)
    return result


def pyramid_level(truncation_px: float, final_truncation_px: float, levels: int, width_px: int = 1 << 30) -> int:
    """The image pyramid level a truncation stage runs at: the coarsest level (at most ``levels``)
    at which the stage's truncation is still at least the final stage's in that level's pixels,
    ``floor(log2(tau / tau_final))``, so that (20, 10, 5) px with 2 levels runs at quarter,
    half and full resolution, each with a 5 px truncation in its own pixels. Never so coarse
    that the image is narrower than 64 px."""
    if levels <= 0 or truncation_px <= final_truncation_px:
        return 0
    level = int(math.floor(math.log2(truncation_px / final_truncation_px) + 1e-9))
    while level > 0 and (width_px >> level) < 64:
        level -= 1
    return max(0, min(int(levels), level))


def _edge_offsets(value, names) -> list[float]:
    """``RegistrationOptions.edge_offset_px`` per model: one number for all, or a mapping by name."""
    if isinstance(value, Mapping):
        missing = [n for n in names if n not in value]
        if missing:
            raise ValueError(f"edge_offset_px gives no offset for {', '.join(missing)} (has {', '.join(map(str, value))})")
        return [float(value[n]) for n in names]
    return [float(value)] * len(names)


def _polarities(meshes, states, views, options, centres) -> list[int]:
    if options.polarity != "auto":
        if options.polarity not in (-1, 0, 1):
            raise ValueError(f"polarity must be 'auto', -1, 0 or +1, got {options.polarity!r}")
        return [int(options.polarity)] * len(views)
    out = []
    for v in views:
        if not v.has_subpixel:
            out.append(0)
            continue
        uv_all, outward_all = [], []
        for mesh, state, centre in zip(meshes, states, centres):
            smp = contour_sample(mesh, state, v.camera, options.spacing_px, contour="outer")
            uv, _ = project_with_jacobian(smp.points_model, state, centre, v.camera)
            uv_all.append(uv)
            outward_all.append(smp.outward_px)
        out.append(edge_polarity(np.concatenate(uv_all), np.concatenate(outward_all), v))
    return out


def _finish(lin: Linearisation, cost: FrameCost, names, meshes, views, options, run: _Run, records, best,
            converged, flags, seconds) -> RegistrationResult:
    k = cost.n_per_bone
    jac, res = lin.jacobian, lin.residuals
    informative = np.any(jac != 0, axis=1)
    m = int(informative.sum())
    p = cost.n_params
    std_local, std_jts, covariance = {}, {}, {}
    if m > p:
        s2 = float(res[informative] @ res[informative]) / (m - p)
        jtj = jac[informative].T @ jac[informative]
        try:
            cov = np.linalg.pinv(jtj) * s2
        except np.linalg.LinAlgError:
            cov = np.full((p, p), np.nan)
        for b, name in enumerate(names):
            c = cov[b * k:(b + 1) * k, b * k:(b + 1) * k]
            covariance[name] = c
            sd = np.sqrt(np.maximum(np.diag(c), 0.0))
            d = {dof: float(np.degrees(v) if dof.endswith("deg") else v) for dof, v in zip(_LOCAL_DOFS, sd[:6])}
            if k == 7:
                d["scale"] = float(sd[6])
            std_local[name] = d
            g = _jts_jacobian(lin.states[b], cost.centres[b], k)
            cj = g @ c @ g.T
            std_jts[name] = {dof: float(v) for dof, v in zip(_JT_DOFS, np.sqrt(np.maximum(np.diag(cj), 0.0)))}
    # inliers per bone and view
    inliers = {}
    tau = cost.truncation_px
    for (b, v), sample in lin.points.items():
        key = f"{names[b]}/{views[v].camera.name or f'cam{v + 1}'}"
        if len(sample) == 0:
            inliers[key] = 0.0
            continue
        uv, _ = project_with_jacobian(sample.points_model, lin.states[b], cost.centres[b], views[v].camera)
        uv = uv - cost.edge_offsets_px[b] * sample.outward_px
        d = np.nan_to_num(sample_map(views[v].distance_map(tau), uv, outside=tau), nan=tau)
        hidden = cost._hidden(b, v, uv, views[v])
        if hidden is not None:
            d = d[~hidden]
        inliers[key] = float(np.mean(d < tau))
    if not converged:
        flags.append("not_converged")
    if any(f < options.min_inlier_fraction for f in inliers.values()):
        flags.append("poor_fit")
    # another start reached a clearly different pose at nearly the same cost: ambiguous
    for i, rec in enumerate(records):
        if i == best or not np.isfinite(rec.cost):
            continue
        if rec.cost <= lin.cost * 1.05:
            if any(pose_distance(rec.poses[n], lin.states[j].pose)[1] > 3.0 for j, n in enumerate(names)):
                flags.append("ambiguous_mirror")
                break
    scales = {n: float(s.scale) for n, s in zip(names, lin.states)} if options.fit_scale else None
    return RegistrationResult(
        poses=run.poses(lin.states), cost=lin.cost, terms=dict(lin.terms), iterations=run.iterations,
        seconds=seconds, converged=bool(converged), method=run.method if options.method != "auto" else "auto",
        scales=scales, std_local=std_local, std_jts=std_jts, covariance=covariance, inlier_fraction=inliers,
        starts=records, best_start=best, flags=sorted(set(flags)), evaluations=run.evaluations,
        centres_mm={n: np.asarray(c).tolist() for n, c in zip(names, cost.centres)},
    )


def _jts_jacobian(state: BoneState, centre, k: int) -> np.ndarray:
    """d(JointTrack parameters)/d(local parameters) by central differences (6 x k)."""
    from .costs import apply_step

    g = np.zeros((6, k))
    for q in range(k):
        h = 1e-6 if q < 3 else (1e-4 if q < 6 else 1e-6)
        d = np.zeros(k)
        d[q] = h
        plus = apply_step(state, d, centre).pose.as_jt_euler312()
        minus = apply_step(state, -d, centre).pose.as_jt_euler312()
        diff = plus - minus
        diff[3:] = (diff[3:] + 180.0) % 360.0 - 180.0
        g[:, q] = diff / (2 * h)
    return g
