"""Two-stage shape + pose reconstruction of femur and tibia over a fluoroscopy sequence (KPCA paper §2.2).

Inputs are numpy and recon objects only (no files): a :class:`ShapeModel` per bone (a linear
PCA or a kernel-PCA model expressed in the bone's *model frame*, see :func:`pca_shape_model`,
:func:`kpca_shape_model`), the per-frame evidence (one :class:`recon.costs.FrameEvidence` per
camera: single-plane or biplane) and an initial pose of every bone in every frame (accepted
poses of a study, or a tracked sequence). :func:`reconstruct_sequence` returns a
:class:`ReconstructionResult`: the meshes (the shape model's vertex order, in the model
frame), the per-frame poses, the shape coefficients, the cost history and timings.

Cost
----
``cost(z, poses) = mean_f FrameCost_f(meshes(z), poses_f) + prior_weight / F * |z|^2`` (``F`` frames): the
registration's edge term (:class:`recon.costs.FrameCost`: distance of the projected
occluding contour to the sub-pixel image edges, truncated, with polarity and the
edge-bias offset) averaged over the frames, femur and tibia together with the collision
penalty (:class:`recon.costs.CollisionPenalty`; the paper's eq. 18 collision score is not
in the tree yet), plus a Mahalanobis prior on the shape: ``z`` are the shape coefficients in
units of their standard deviation (PCA: ``score / sqrt(variance)``; KPCA: ``theta /
sqrt(lambda)``), so ``|z|^2`` is the squared Mahalanobis distance from the mean shape.

Stages (``ReconstructionOptions.strategy``)
-------------------------------------------
The shape stage runs over at most ``max_shape_frames`` (30) frames, evenly spaced over the
given ones (:func:`subsample_frames`); stage 1 (when asked for) and the outlier screen run on
those, and every other frame is posed at the end with the final shape by
:func:`recon.track.track_from_seeds` from the shape frames (anchors, spline predictor, the
reconstruction's :meth:`ReconstructionOptions.tracking_options`): a 120-frame sequence costs
about as much as a 30-frame one plus one tracking pass. Outlier frames (cost above
``outlier_factor`` x the lower quartile) are re-registered from their nearest good
neighbours, first with the quick tracking schedule, the full one (single plane: tilts and
mirrors) only if still bad; those that stay bad are left out of the shape stage
(``left_out``) and posed at the end like the others.

Stage 1 registers every shape frame with the current shape (the mean at first) by
:func:`recon.register.register_frame` (both bones jointly, LM with the default starts).

Size in one view: a bone scaled by ``s`` about the X-ray source projects exactly as before, so
a single-plane sequence cannot tell the size (only the population's size/shape correlation
and the prior speak to it, and the prior pulls towards the mean size along that flat valley).
:func:`source_scale` reads it from poses the analyst placed (seeds at the true depth) against
the registered model's, :func:`scaled_start` turns it into a start shape with every pose moved
along the valley, and ``prior_at_start=True`` centres the prior there
(``sessions.reconstruction.solve`` does this for studies).

``"alternate"`` (the paper): then repeat {stage 2: the shape coefficients with every pose
fixed, over all frames; stage 1 again from the previous poses (single start, fine
truncations)} until the cost falls by less than ``tol`` (relative) or ``rounds`` rounds.
Stage 2 is Gauss-Newton/LM (``shape_optimiser="gn"``) or the paper's pattern search
(``"pattern"``: poll +/- a step along each coefficient, move to the best improvement and
double that step, else halve every step).

``"joint"`` (default, the fast path): after stage 1, one Levenberg-Marquardt over the shape
coefficients *and* every frame's poses together (a bundle adjustment: the normal equations
have one 12x12 pose block per frame coupled only through the shape block, solved by the
Schur complement in O(frames)). Alternating pose and shape crawls along the valley where a
larger bone sits further from the source (in a single view, a bone scaled by ``s`` about
the X-ray source projects exactly as before); the joint step moves along it directly.

Shape Jacobian
--------------
Vertices are ``v(z)`` (PCA: ``mean + modes @ (sd * z)``, linear; KPCA: the pre-image of
Algorithm 1, differentiated by finite differences, 3-D only and cheap). Each edge residual
depends on one contour point ``p`` of one bone, so its derivative w.r.t. that point's world
position is exactly the registration Jacobian's translation columns of that bone (a
translation moves every point alike); the chain rule ``dr/dz = dr/dX . R . dv_i/dz`` uses the
nearest vertex ``i`` of the contour point (the point slides along the contour as the shape
changes, which is tangential and first-order free). Collision residuals use the query
vertex's own derivative (the other surface's motion is neglected). The residual itself is
always re-evaluated exactly (fresh contours), and an LM step is kept only if the true cost
falls.

Progress and cancellation follow :mod:`recon.progress`: ``callback(Progress)`` for every
iteration (stage-1 registrations are relayed with the stage prefixed ``"stage 1 frame F"``;
shape iterations report the first frame's poses and ``shape_params`` = ``{bone: z}``), and a
set :class:`~recon.progress.CancelToken` stops within one iteration, raising
:class:`~recon.progress.Cancelled` whose ``partial`` is a :class:`ReconstructionResult`
with the best shape and poses so far (``cancelled=True``).

Measured (2 cores shared with other helpers' benchmarks, load average 11-14: wall times are
upper bounds; CPU times in brackets)
--------------------------------------------------------------------------------------------
* Joint LM against the paper's alternation, the same stage-1 poses (mean shape, truth seeds),
  held-out subject 26, 3 biplane frames of a 640x480 deep knee bend: joint GN femur 0.46 mm,
  tibia 5.62 mm, 27 iterations, 20 s (3 s CPU); alternation with a GN shape stage: no progress
  (26.3 / 23.0 mm = the mean shape: with every pose fixed at the depth that suits the
  mean-sized bone the shape cannot move), 47 s (10 s CPU). Pattern search: functional (test),
  40 cost evaluations per sweep over 20 coefficients; not competitive in time.
* 12-frame deep knee bends of subject 26 from truth seeds, joint: biplane femur 1.4-1.5 mm,
  tibia 0.64 mm (the fibula in the tibia's model: without it 1.7 mm, the tibia outline locks
  onto fibula edges); single-plane femur 1.5 mm, tibia 1.5 mm with the extended frames (0-4,
  where the femur shaft lies along the image) left out as outliers.
* Through ``fluorokin reconstruct`` (seed + tracking with the mean shape) the single-plane
  results used to be much worse (14.7 / 13.5 mm over 5 subjects): the mean-sized model tracks
  at the depth that suits its own size (subject 26 is 21 % smaller than the mean: the mean
  femur registers ~220 mm further from the source), and the joint LM does not slide the
  whole way back along the valley. With the size from the seeds (``source_scale`` /
  ``scaled_start``, prior at the start, re-checked): subject 26 single plane, 20 frames
  femur 0.57 / tibia 0.70 mm, 60 frames 1.12 / 0.51 mm (was 9.9 / 11.9 mm at 20 frames with
  the same first pass and no size), 120 frames 6.0 / 0.53 mm with 30 shape frames, 3.4 / 0.64
  mm with 60 (the femur varies most; see ``fluorokin bench shape`` for Table 1).

* Where the remaining error came from (held-out subject 230, 60-frame biplane deep knee bend,
  helper measurement on 2 shared cores): the cost at the true shape and poses was *higher* than
  at the reconstruction, i.e. the cost's minimum was not the truth. Three biases, each measured
  by starting the joint stage at the true shape and poses and seeing where it goes: (1) the edge
  offset: Table 1's attenuated images have their edges 1.2-1.3 px inside the true outline
  (:func:`recon.accuracy.outline_edge_offsets`), not the default 0.5 px (implant frames); with
  it the tibia's size ratio went 0.991 -> 1.002 and its RMS 1.31 -> 0.79 mm, the femur stayed
  2.4 % small; (2) internal contours (``contour="all"``): the far condyle's and the plateau's
  inner edges lie at other offsets, and the femur's cost at the truth was 20 % above the
  reconstruction's; with the outline only the truth is the lower (femur 3.56 -> 2.42 mm);
  (3) the prior: at 2e-4 (frame-averaged) it pulled a started-at-the-truth femur from 0.07 to
  2.25 mm (2e-5: 1.19, 0: 0.27 mm) -- the population *is* a 10-mode model, and 0.1 SD of mode 0
  (size) is 2.6 mm RMS over the femur, so the size must not be shrunk. Defaults now: outline,
  prior 6e-5 per frame (``/ F``) biplane, 6e-3 single plane (the medio-lateral extent is the
  prior's there), truncations 20/10/5/3 px biplane (the 3 px stage: femur 2.45 ->
  1.70 mm; without the 20 px stage a 2-frame sequence loses a pose), 10/5/3 px single plane. Subject 230 biplane: femur 3.69
  -> 1.58 mm, tibia 1.27 -> 0.84 mm.
* Single plane, depth anchors (``depth_anchors``, the analyst's seed frames): subject 147,
  60 frames (outline, calibrated offset, prior 2e-6, truncations 10/5/3), the tibia 3.06 mm without them (its size re-check rejected: the tibia had run
  31 % off along the size/depth valley), 2.01 mm with them (the re-check then finds the seeds'
  depths held: scale 1.0000).

* Single plane, the remaining failures (helper measurement, 2 shared cores, 60 frames): subject 230's tibia
  (4.7-6.1 mm, 4-5 % small) was a *search* problem -- the cost at the true shape and poses was below the
  result's; the first pass had tracked the tibia into another minimum over the flexed frames -- fixed by
  the neighbour sweep (``neighbour_sweep``: 0.72 mm). Subject 26's femur (2.2-2.5 mm with the sweep) was a
  *biased* cost: started at the truth the joint stage walked to 2.45 mm with the constant edge offset,
  stayed at 0.96 mm with the per-point profile (``edge_offset_model``). Table 1 single plane, whole bone,
  subjects 26/147/163/198/230: before femur 0.98 0.88 1.36 0.34 1.63 (mean 1.04), tibia 0.74 0.60 2.43
  2.19 6.12 (2.42); with both femur 1.20 0.44 1.33 0.93 0.85 (0.95), tibia 0.43 1.17 3.17 2.43 2.15 (1.87);
  knee region femur 0.42, tibia 0.69 mm (the profile then fixed *before* each joint round; refining each
  round's result instead, the default since, one pass: femur 2.57 1.19 0.47 0.33 1.67 (1.24), tibia 0.37 0.25
  1.92 0.93 0.85 (0.86), knee region 0.49 / 0.43 mm). The tibia's size still varies (0.975-1.021): for 163, started at
  the truth with the profile fixed there the tibia stays at 1.0 mm at a lower cost than the result's 2.7 mm
  (a search problem again) but neither a restart from the seeds' scaled mean nor mode 0 +/- 0.5 SD (poses
  kept) reaches it.

Viewer / API seam: ``reconstruct_sequence(models, views, init_poses, options=..., callback=...,
cancel=...) -> ReconstructionResult`` -- models ``{bone: ShapeModel}``, views ``{frame:
[FrameEvidence per camera]}``, init_poses ``{frame: {bone: Pose}}`` (model -> camera 1).
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.spatial import cKDTree

from .costs import BoneState, CollisionPenalty, CostWeights, FrameCost, apply_step, model_centre
from .mesh import SurfaceMesh
from .pose import Pose
from .progress import Cancelled, CancelToken, Progress, ProgressCallback
from .shape_data import apply_transform, similarity_transform

__all__ = [
    "ShapeModel", "template_model", "shape_from_scale", "source_scale", "scaled_start", "coupled_population", "pca_shape_model", "kpca_shape_model", "model_frame_transform", "ReconstructionOptions",
    "ReconstructionResult", "reconstruct_sequence", "subsample_frames", "STRATEGIES", "SHAPE_OPTIMISERS",
]

STRATEGIES = ("joint", "alternate")
EDGE_OFFSET_MODELS = ("constant", "profile")
SHAPE_OPTIMISERS = ("gn", "pattern")


# ---------------------------------------------------------------------------------------------
# Shape models in a bone's model frame
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class ShapeModel:
    """A bone's shape model in its model frame, parameterised by standardised coefficients ``z``.

    kind : "pca" or "kpca". template : the mean-shape :class:`SurfaceMesh` (faces, vertex order).
    sd : (K,) standard deviation of each raw coefficient (PCA scores mm; KPCA theta).
    Use :meth:`vertices`, :meth:`jacobian` (N, 3, K) per unit of ``z``, :meth:`coefficients`
    (raw scores / theta).
    """

    name: str
    kind: str
    template: SurfaceMesh
    sd: np.ndarray
    _vertices: object = field(repr=False)
    _jacobian: object = field(repr=False)
    n_output: int | None = None
    output_faces: np.ndarray | None = None

    @property
    def n_params(self) -> int:
        return len(self.sd)

    @property
    def n_vertices(self) -> int:
        return self.template.n_vertices

    def vertices(self, z) -> np.ndarray:
        return np.asarray(self._vertices(np.asarray(z, float)), float).reshape(-1, 3)

    def jacobian(self, z) -> np.ndarray:
        return self._jacobian(np.asarray(z, float))

    def mesh(self, z) -> SurfaceMesh:
        return self.template.with_vertices(self.vertices(z))

    def coefficients(self, z) -> np.ndarray:
        return np.asarray(z, float) * self.sd

    @property
    def n_bone_vertices(self) -> int:
        """Vertices of the bone itself (the leading ones; the rest belong to attached bones)."""
        return self.n_vertices if self.n_output is None else int(self.n_output)

    def bone_mesh(self, vertices) -> SurfaceMesh:
        """The bone alone (without attached bones, e.g. the tibia without its fibula)."""
        v = np.asarray(vertices, float).reshape(-1, 3)
        if self.n_output is None:
            return self.template.with_vertices(v)
        return SurfaceMesh(v[: self.n_output], self.output_faces, name=self.name)


def model_frame_transform(shape_mean, model_vertices) -> np.ndarray:
    """The rigid 4x4 taking a shape model's frame (e.g. the aligned population frame) onto a
    bone model's frame, from corresponding vertices (the study's model must have the shape
    model's vertex count and order)."""
    a = np.asarray(shape_mean, float).reshape(-1, 3)
    b = np.asarray(model_vertices, float).reshape(-1, 3)
    if a.shape != b.shape:
        raise ValueError(f"the shape model has {len(a)} vertices but the bone model has {len(b)}: "
                         "they must be in the same vertex order (an SSM mesh)")
    return similarity_transform(a, b, scaling=False)


def template_model(template: SurfaceMesh, *, n_output: int | None = None, output_faces=None) -> ShapeModel:
    """A fixed template (no shape parameters): Karade's template deformation starts from one."""
    v = np.asarray(template.vertices, float)

    def vertices(z):
        return v

    def jacobian(z):
        return np.zeros((len(v), 3, 0))

    return ShapeModel(template.name, "template", template, np.zeros(0), vertices, jacobian, n_output, output_faces)


def shape_from_scale(model: ShapeModel, scale: float, centre=None, z_base=None) -> tuple[np.ndarray, np.ndarray]:
    """``(z, offset_mm)`` with ``model.vertices(z) + offset ~ c + scale (base - c)`` (least squares,
    one Gauss-Newton step from ``z_base``; exact for PCA).

    Turns an isotropic scale fitted to the base shape (``z_base``, default the mean; e.g. by
    tracking with Zhang's scale factor about the vertex centroid ``c``) into starting shape
    coefficients; a pose ``(R, t)`` of the scaled base becomes the rigid pose ``(R, R offset + t)``
    of the new shape.
    """
    zb = np.zeros(model.n_params) if z_base is None else np.asarray(z_base, float)
    mean = model.vertices(zb)
    c = mean.mean(axis=0) if centre is None else np.asarray(centre, float)
    target = c + float(scale) * (mean - c)
    j = model.jacobian(zb).reshape(-1, model.n_params)
    a = np.hstack([j, np.tile(np.eye(3), (len(mean), 1))])
    x = np.linalg.lstsq(a, (target - mean).reshape(-1), rcond=None)[0]
    return zb + x[: model.n_params], x[model.n_params:]


def source_scale(analyst_poses, registered_poses, point_model=(0.0, 0.0, 0.0)) -> float:
    """The size of a bone relative to the model's, from poses of the same frames (single plane).

    In one view a bone scaled by ``s`` about the X-ray source (camera 1's origin) projects
    exactly as before, so the images alone cannot tell its size. Given the analyst's poses of
    some frames (``analyst_poses``; the depth the analyst knows) and the model registered to
    those frames (``registered_poses``, same order), ``s`` is the median ratio of the distances
    from the source of the model point ``point_model`` (mm, model frame; default the model
    origin, the anatomical origin near the joint)."""
    p = np.asarray(point_model, float)
    ratios = [np.linalg.norm(a.apply(p[None])[0]) / np.linalg.norm(r.apply(p[None])[0])
              for a, r in zip(analyst_poses, registered_poses)]
    if not ratios:
        raise ValueError("source_scale needs at least one pair of poses")
    return float(np.median(ratios))


def scaled_start(model: "ShapeModel", poses: Mapping, scale: float, z_base=None) -> tuple[np.ndarray, dict]:
    """``(z0, poses)``: shape coefficients of the shape ``z_base`` (default the mean) scaled by
    ``scale`` (:func:`shape_from_scale` about the vertex centroid) and ``poses`` (``{frame: Pose}``
    of the unscaled shape, camera 1) moved so that the scaled bone sits where the whole scene
    scaled about the source puts it (the same projection in one view)."""
    zb = np.zeros(model.n_params) if z_base is None else np.asarray(z_base, float)
    mean = model.vertices(zb)
    c = mean.mean(axis=0)
    z0, offset = shape_from_scale(model, scale, centre=c, z_base=zb)
    s = float(scale)
    out = {}
    for f, pose in poses.items():
        r, t = pose.rotation, pose.translation_mm
        out[f] = Pose.from_rt(r, r @ offset - (1.0 - s) * (r @ c) + s * t)
    return z0, out


def coupled_population(main, *attached):
    """One :class:`recon.shapes.BonePopulation` of a bone with others rigidly attached (the tibia with
    its fibula: both are in every image), from a coupled model (shared scores): the main bone's
    vertices first. Returns ``(population, n_main_vertices, main_faces)``."""
    from .shapes import BonePopulation

    pops = (main, *attached)
    for p in attached:
        if p.subject_scores.shape != main.subject_scores.shape or not np.allclose(p.subject_scores, main.subject_scores):
            raise ValueError(f"{p.bone} and {main.bone} are not one coupled model (their subject scores differ)")
    offsets = np.cumsum([0] + [p.n_vertices for p in pops])
    combined = BonePopulation(
        main.bone, main.side, np.vstack([p.mean_vertices for p in pops]),
        np.vstack([p.faces + o for p, o in zip(pops, offsets)]), np.vstack([p.modes for p in pops]),
        main.variances_mm2, main.subject_scores, {}, main.outlier_subjects)
    return combined, main.n_vertices, main.faces


def pca_shape_model(pca, faces, *, to_model=None, n_components: int | None = None, name: str = "bone",
                    n_output: int | None = None, output_faces=None) -> ShapeModel:
    """A :class:`recon.ssm.PCAModel` as a :class:`ShapeModel`; ``to_model`` (4x4 rigid) maps the
    PCA's frame into the bone's model frame. ``n_output``/``output_faces``: the leading vertices
    and faces of the bone itself when the model carries attached bones (:func:`coupled_population`)."""
    k = pca.n_components if n_components is None else int(n_components)
    if not 1 <= k <= pca.n_components:
        raise ValueError(f"n_components must be in 1..{pca.n_components}, got {n_components}")
    m = np.eye(4) if to_model is None else np.asarray(to_model, float)
    r = m[:3, :3]
    mean = apply_transform(m, pca.mean.reshape(-1, 3))
    sd = np.sqrt(np.asarray(pca.variances_mm2[:k], float))
    basis = np.einsum("ij,njk->nik", r, pca.components[:, :k].reshape(-1, 3, k)) * sd  # (N, 3, K) per unit z
    basis.setflags(write=False)
    flat = basis.reshape(-1, k)

    def vertices(z):
        return mean + (flat @ z).reshape(-1, 3)

    def jacobian(z):
        return basis

    template = SurfaceMesh(mean, faces, name=name)
    return ShapeModel(name, "pca", template, sd, vertices, jacobian, n_output, output_faces)


def kpca_shape_model(kpca, faces, *, to_model=None, n_components: int | None = None, n_neighbours=None,
                     fd_step: float = 0.05, name: str = "bone", n_output: int | None = None,
                     output_faces=None) -> ShapeModel:
    """A :class:`recon.kpca.KernelPCA` as a :class:`ShapeModel`: vertices are the pre-image
    (Algorithm 1) of the feature-space point ``theta = sd * z``; the Jacobian is a central
    finite difference of the pre-image (``fd_step`` in units of z)."""
    k = kpca.n_components if n_components is None else int(n_components)
    if not 1 <= k <= kpca.n_components:
        raise ValueError(f"n_components must be in 1..{kpca.n_components}, got {n_components}")
    m = np.eye(4) if to_model is None else np.asarray(to_model, float)
    sd = np.sqrt(np.asarray(kpca.eigenvalues[:k], float))

    def vertices(z):
        return apply_transform(m, kpca.preimage(sd * z, n_neighbours))

    def jacobian(z):
        n = kpca.n_vertices
        out = np.empty((n, 3, k))
        for j in range(k):
            e = np.zeros(k)
            e[j] = fd_step
            out[:, :, j] = (vertices(z + e) - vertices(z - e)) / (2 * fd_step)
        return out

    template = SurfaceMesh(vertices(np.zeros(k)), faces, name=name)
    return ShapeModel(name, "kpca", template, sd, vertices, jacobian, n_output, output_faces)


# ---------------------------------------------------------------------------------------------
# Options and result
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ReconstructionOptions:
    """Settings of :func:`reconstruct_sequence`.

    strategy : "joint" (stage 1, then shape and poses together) or "alternate" (the paper).
    shape_optimiser : stage 2 of "alternate": "gn" (Gauss-Newton/LM) or "pattern".
    rounds : most stage-1/stage-2 rounds ("alternate"), or joint passes ("joint").
    registration : :class:`recon.register.RegistrationOptions` of the first stage-1 pass
        (default: LM, one start, the outline).
    refine_registration : stage-1 options of later rounds (default: single start, 10/5 px).
    truncations_px : coarse-to-fine truncations of the shape (and joint) stage; ``None``:
        (10, 5, 3) px for one view, (20, 10, 5, 3) for two (:meth:`truncations_for`). Measured:
        single plane, subject 147, 60 frames, the 20 px stage let the tibia latch onto other
        edges (4.79 mm; without it 0.45 mm, femur 1.02 -> 0.94); biplane it helps (subject 230
        femur 1.85 -> 1.58 mm; a 2-frame 320x240 sequence loses a pose without it).
    prior_weight : weight of ``|z|^2`` against one frame's edge cost (the edge term is averaged
        over the ``F`` shape frames, so the prior enters as ``prior_weight / F``: more frames,
        more evidence, a weaker pull to the mean). Measured (held-out subject 230, 60-frame
        biplane deep knee bend, started at the true shape and poses, calibrated edge offset):
        the old 2e-4 without the ``/ F`` (6e-3 per frame) moved the femur from 0.07 mm to
        2.25 mm, 2e-5 to 1.19 mm, 0 to 0.27 mm. ``None`` (default): 6e-5 for two views (2e-6 at
        30 frames; it keeps 2-frame sequences posed, tests/test_reconstruct.py) and 6e-3 for one
        (a sagittal view does not see the bones' medio-lateral extent, which only the prior
        speaks to: subject 147, 60 frames, tibia 5.11 mm at 6e-5, 1.78 at 6e-4, 0.60 at 6e-3).
    max_iterations : LM iterations (pattern: polls) per truncation of the shape stage.
    tol : relative cost decrease that ends a stage / the alternation.
    max_step_sd : largest change of any ``z`` per LM step.
    contour, edge_offset_px, polarity, spacing_px, collision_weight, collision_tolerance_mm :
        the frame cost (see :class:`recon.costs.FrameCost`). ``edge_offset_px``: one number (px,
        positive inward) or a mapping ``bone -> px`` (a property of the modality and the bone:
        ``fluorokin bench pose`` / ``fluorokin bench shape`` calibrate it from
        :func:`recon.accuracy.outline_edge_offsets`).
    max_shape_frames : most frames in the shape (joint / stage-2) stage, evenly spaced over the
        accepted ones (0: all); the other frames are posed afterwards with the final shape by
        :func:`recon.track.track_from_seeds` from the shape frames (anchors, spline predictor).
    depth_anchor_sd_mm, depth_anchor_weight : the depth anchors of :func:`reconstruct_sequence`
        (``depth_anchors``): a bone of an anchored frame costs ``weight * ((|p| - d) / sd)^2``
        (frame-averaged like the edge term) for a distance ``|p|`` from the source off the
        anchored ``d`` by ``|p| - d`` mm; 0 weight: no anchors.
    neighbour_sweep : ("joint") before every joint round after the first, each shape frame is
        re-registered from its neighbour's pose -- each bone alone from the neighbour's (femur
        and tibia move differently between frames), then both -- with the quick tracking
        schedule, forward then backward, keeping a pose only where the frame's cost with its
        depth anchors falls (``_Driver.sweep``). It is for runs of frames the first pass
        tracked into another minimum whose cost does not stand out as an outlier. Measured
        (single plane, held-out subject 230, 60 frames): the tibia sat 12-17 deg and 50-75 mm
        off over the flexed frames 39-58 and the cost at the true shape and poses (0.050) was
        *below* the result's (0.062): a search problem; registered from its neighbour, frame
        40's tibia cost 0.092 -> 0.028; with the sweep the tibia 4.72 -> 0.72 mm (about 25 s of
        sweep over 32 frames). ``None`` (default): on for one view, off for two (:meth:`sweep_for`;
        biplane the depth is seen and the sweep, with the profile offsets, made Table 1 worse).
        Table 1 single plane (5 subjects, 60 frames) with the constant offsets: tibia mean 2.42 ->
        1.41 mm, femur 1.04 -> 1.38 mm (its poses better, its size not: see ``edge_offset_model``).
    edge_offset_model, edge_offset_rounds : "constant" (``edge_offset_px`` along the whole outline) or
        "profile" (attenuated bone; the default: every reconstruction is of bone): after each
        joint round, ``edge_offset_rounds`` passes at the final truncation with every shape frame's
        per-point offsets predicted at the round's shape and poses
        (:meth:`recon.costs.FrameCost.fix_edge_offsets`: the edge lies further in where the ray skims
        a thin ridge; :mod:`recon.edge_offsets`), as registration refines its best result
        (:class:`recon.register.RegistrationOptions`). Measured (single plane, subject 26, 60 frames,
        the joint stage started at the true shape and poses): with the constant the femur walks to
        2.45 mm (tibia 0.71 mm), with the profile it stays at 0.96 mm (tibia 0.29 mm): the constant
        biases the cost. ``fluorokin bench shape --parts table1`` (5 held-out subjects, 60 frames;
        whole-bone RMS, knee region in brackets), against the constant without the sweep: biplane
        femur 0.95 (0.24) -> 0.84 (0.22) mm, tibia 0.68 (0.33) -> 0.51 (0.24) mm; single plane with
        the sweep femur 1.04 (0.51) -> 1.24 (0.49) mm, tibia 2.42 (0.87) -> 0.86 (0.43) mm (with two
        passes per round 0.80 / 0.49 biplane, 1.06 / 0.83 single plane, at 195 s for 120 frames). The
        cost at the result about halves (biplane subject 26: 0.0068 -> 0.0046). Single subjects
        are sensitive: biplane 198's femur came out 0.23 mm in one run and 1.44 mm in the bench
        with the same options. Fixing the offsets *before* each round instead (from the first
        pass's mean-shape poses) gave biplane femur 3.04 mm on 198: the offsets must be predicted
        where the bone is. It costs 1.5-2x the joint stage's time. ``edge_offset_rounds`` 1 (default):
        a second pass lowered the cost by < 1 % (biplane 26: 0.00467 -> 0.00464) and took the
        120-frame single-plane run from 158 to 195 s (target 180 s).
    """

    strategy: str = "joint"
    shape_optimiser: str = "gn"
    rounds: int = 2
    registration: object = None
    refine_registration: object = None
    truncations_px: tuple | None = None
    prior_weight: float | None = None
    max_iterations: int = 15
    tol: float = 1e-3
    max_step_sd: float = 2.0
    contour: str = "outer"
    edge_offset_px: float | Mapping = 0.5
    polarity: int = 1
    spacing_px: float = 2.0
    collision_weight: float = 1.0
    collision_tolerance_mm: float = 0.5
    pattern_step_sd: float = 0.5
    outlier_factor: float = 3.0
    outlier_min_cost: float = 0.08
    pattern_min_step_sd: float = 0.02
    max_shape_frames: int = 30
    depth_anchor_sd_mm: float = 2.0
    depth_anchor_weight: float = 1e-3
    neighbour_sweep: bool | None = None
    edge_offset_model: str = "profile"  # every reconstruction is of bone (attenuated edges)
    edge_offset_rounds: int = 1

    def __post_init__(self):
        if self.strategy not in STRATEGIES:
            raise ValueError(f"strategy must be one of {STRATEGIES}, got {self.strategy!r}")
        if self.shape_optimiser not in SHAPE_OPTIMISERS:
            raise ValueError(f"shape_optimiser must be one of {SHAPE_OPTIMISERS}, got {self.shape_optimiser!r}")
        if int(self.rounds) < 1:
            raise ValueError("rounds must be >= 1")
        if self.prior_weight is not None and not (self.prior_weight >= 0):
            raise ValueError("prior_weight must be >= 0")
        if self.truncations_px is not None and (not self.truncations_px or
                                                any(not float(t) > 0 for t in self.truncations_px)):
            raise ValueError("truncations must be positive pixel distances")
        if int(self.max_shape_frames) < 0 or int(self.max_shape_frames) == 1:
            raise ValueError(f"max_shape_frames must be 0 (all) or at least 2, got {self.max_shape_frames}")
        if not (self.depth_anchor_sd_mm > 0) or not (self.depth_anchor_weight >= 0):
            raise ValueError(f"depth_anchor_sd_mm must be > 0 and depth_anchor_weight >= 0, got "
                             f"{self.depth_anchor_sd_mm} and {self.depth_anchor_weight}")
        if int(self.edge_offset_rounds) < 1:
            raise ValueError(f"edge_offset_rounds must be >= 1, got {self.edge_offset_rounds}")
        if self.edge_offset_model not in EDGE_OFFSET_MODELS:
            raise ValueError(f"edge_offset_model must be one of {EDGE_OFFSET_MODELS}, got {self.edge_offset_model!r}")
        offsets = self.edge_offset_px.values() if isinstance(self.edge_offset_px, Mapping) else [self.edge_offset_px]
        if not all(isinstance(o, (int, float, np.floating)) and math.isfinite(o) for o in offsets):
            raise ValueError(f"edge_offset_px must be a finite number of pixels or a mapping bone -> px, got "
                             f"{self.edge_offset_px!r}")

    def prior_for(self, n_views: int) -> float:
        """The prior's weight per frame for ``n_views`` cameras (see ``prior_weight``)."""
        if self.prior_weight is not None:
            return float(self.prior_weight)
        return 6e-3 if int(n_views) == 1 else 6e-5

    def sweep_for(self, n_views: int) -> bool:
        """Whether the joint rounds sweep neighbour poses for ``n_views`` cameras (see ``neighbour_sweep``)."""
        if self.neighbour_sweep is not None:
            return bool(self.neighbour_sweep)
        return int(n_views) == 1

    def truncations_for(self, n_views: int) -> tuple:
        """The shape stage's truncations (px) for ``n_views`` cameras (see ``truncations_px``)."""
        if self.truncations_px is not None:
            return tuple(float(t) for t in self.truncations_px)
        return (10.0, 5.0, 3.0) if int(n_views) == 1 else (20.0, 10.0, 5.0, 3.0)

    def edge_offsets_for(self, names) -> list[float]:
        """The edge offset (px) of each bone in ``names`` (a mapping must name every one)."""
        value = self.edge_offset_px
        if isinstance(value, Mapping):
            missing = [n for n in names if n not in value]
            if missing:
                raise ValueError(f"edge_offset_px gives no offset for {', '.join(missing)} "
                                 f"(has {', '.join(map(str, value))})")
            return [float(value[n]) for n in names]
        return [float(value)] * len(names)

    def _cost_settings(self) -> dict:
        return dict(contour=self.contour, edge_offset_px=self.edge_offset_px, polarity=self.polarity,
                    spacing_px=self.spacing_px, collision_tolerance_mm=self.collision_tolerance_mm,
                    weights=CostWeights(collision=self.collision_weight))

    def tracking_options(self):
        """:func:`recon.track.tracking_options` (one start, 5 px) with this reconstruction's frame cost."""
        from .track import tracking_options

        return tracking_options(**self._cost_settings())

    def stage1_options(self, first: bool, n_views: int):
        from .register import RegistrationOptions

        common = self._cost_settings()
        if first:  # one start per frame (a tracked or accepted pose is near); outlier frames get more
            return self.registration or RegistrationOptions(method="lm", starts="single", **common)
        return self.refine_registration or RegistrationOptions(
            method="lm", starts="single", truncations_px=(10.0, 5.0), depth_search_mm=0.0, inplane_first=False,
            **common)


@dataclass
class ReconstructionResult:
    """What :func:`reconstruct_sequence` found.

    bones : bone names in parameter order. meshes : ``{bone: SurfaceMesh}`` (model frame, the
    shape model's vertex order; the bone alone, without attached bones). full_meshes: with them. poses : ``{frame: {bone: Pose}}`` (model -> camera 1).
    z : standardised coefficients per bone; coefficients : raw ones (PCA scores mm, KPCA theta).
    cost, terms : final cost (edge terms frame-averaged + prior) and its parts.
    history : one dict per stage / iteration (stage, cost, terms, seconds since the start).
    timings : seconds per stage kind ("stage1", "shape", "joint", "total").
    """

    bones: list
    meshes: dict
    poses: dict
    z: dict
    coefficients: dict
    cost: float
    terms: dict
    history: list = field(default_factory=list)
    timings: dict = field(default_factory=dict)
    iterations: int = 0
    rounds: int = 0
    converged: bool = False
    cancelled: bool = False
    frames: list = field(default_factory=list)
    strategy: str = "joint"
    flags: dict = field(default_factory=dict)
    left_out: list = field(default_factory=list)
    full_meshes: dict = field(default_factory=dict)
    shape_frames: list = field(default_factory=list)
    unposed: list = field(default_factory=list)  # frames outside the shape stage whose final posing failed


# ---------------------------------------------------------------------------------------------
# The sequence cost
# ---------------------------------------------------------------------------------------------
class _SequenceCost:
    def __init__(self, models: list, views: dict, frames: list, options: ReconstructionOptions, names: list):
        self.models = models
        self.views = views
        self.frames = frames
        self.active = list(frames)  # the frames the cost averages over (outlier frames are left out)
        self.o = options
        self.names = names
        self.sizes = [m.n_params for m in models]
        self.offsets = np.concatenate([[0], np.cumsum(self.sizes)]).astype(int)
        self.n_shape = int(self.offsets[-1])
        self.weights = CostWeights(collision=options.collision_weight)
        self._mesh_cache: tuple | None = None
        self.prior_mean = np.zeros(self.n_shape)  # the prior's centre (standardised coefficients)
        self.edge_offsets = options.edge_offsets_for(names)
        self.anchors: dict = {}  # frame -> [(bone index, model point (3,), distance from the source mm)]
        self.offset_fields: dict = {}  # frame -> FrameCost.edge_offset_fields (edge_offset_model="profile")
        n_views = len(next(iter(views.values()))) if views else 1
        self.taus = options.truncations_for(n_views)
        self.prior_per_frame = options.prior_for(n_views)
        self.final_tau = float(self.taus[-1])
        self.sweep = options.sweep_for(n_views)
        self.edge_offset_model = options.edge_offset_model

    @property
    def prior_w(self) -> float:
        """The prior's weight in the frame-averaged cost: ``prior_weight`` per frame over the frames."""
        return self.prior_per_frame / max(len(self.active), 1)

    def split(self, z):
        return [np.asarray(z[self.offsets[i]:self.offsets[i + 1]], float) for i in range(len(self.models))]

    def meshes(self, z):
        key = np.asarray(z, float).tobytes()
        if self._mesh_cache is not None and self._mesh_cache[0] == key:
            return self._mesh_cache[1]
        meshes = [m.mesh(zi) for m, zi in zip(self.models, self.split(z))]
        collision = None
        if len(meshes) == 2 and self.weights.collision > 0:
            collision = CollisionPenalty(meshes[0], meshes[1], tolerance_mm=self.o.collision_tolerance_mm)
        self._mesh_cache = (key, (meshes, collision))
        return meshes, collision

    def frame_cost(self, z, frame, tau):
        meshes, collision = self.meshes(z)
        cost = FrameCost(meshes, self.views[frame], tau, weights=self.weights, spacing_px=self.o.spacing_px,
                         collision=collision, contour=self.o.contour, edge_offset_px=self.edge_offsets,
                         polarity=self.o.polarity)
        if frame in self.offset_fields:
            cost.edge_offset_fields = self.offset_fields[frame]
        return cost

    def fix_offsets(self, z, poses, frames) -> None:
        """``edge_offset_model="profile"``: per frame, the per-point edge offsets predicted at the shape
        ``z`` and ``poses`` (:meth:`recon.costs.FrameCost.fix_edge_offsets`), kept for every cost of
        those frames until fixed again (looked up by the nearest model point, so they follow the
        shape); ``"constant"``: nothing."""
        self.offset_fields = {}
        if self.edge_offset_model != "profile":
            return
        for f in frames:
            self.offset_fields[f] = self.frame_cost(z, f, self.final_tau).fix_edge_offsets(
                [_state(poses[f][n]) for n in self.names])

    def constant_offset_cost(self, z, poses, tau) -> float:
        """The cost with the constant edge offsets (the per-point fields set aside): one measure across rounds."""
        fields, self.offset_fields = self.offset_fields, {}
        try:
            return self.evaluate(z, poses, tau, jacobian=False)[0]
        finally:
            self.offset_fields = fields

    def evaluate(self, z, states: dict, tau: float, *, jacobian: bool, pose_jacobian: bool = False):
        """Total cost and, with ``jacobian``, per frame ``(r, Jz, Jp)``."""
        z = np.asarray(z, float)
        nf = len(self.active)
        s = 1.0 / math.sqrt(nf)
        total = 0.0
        terms: dict = {}
        blocks = []
        meshes, collision = self.meshes(z)
        if jacobian:
            jv = [m.jacobian(zi) for m, zi in zip(self.models, self.split(z))]
            trees = [cKDTree(m.vertices) for m in meshes]
        for f in self.active:
            cost = self.frame_cost(z, f, tau)
            lin = cost.linearise([_state(states[f][n]) for n in self.names], jacobian=jacobian)
            total += lin.cost / nf
            for k, v in lin.terms.items():
                terms[k] = terms.get(k, 0.0) + v / nf
            ra, ja = self._anchor_rows(f, states[f], cost, jacobian)
            if len(ra):
                total += float(ra @ ra) / nf
                terms["depth_anchor"] = terms.get("depth_anchor", 0.0) + float(ra @ ra) / nf
            if jacobian:
                jz = self._shape_jacobian(lin, cost, jv, trees, meshes, collision)
                r, jp = lin.residuals, lin.jacobian
                if len(ra):  # the anchors depend on the poses only
                    r, jp = np.concatenate([r, ra]), np.vstack([jp, ja])
                    jz = np.vstack([jz, np.zeros((len(ra), jz.shape[1]))])
                blocks.append((r * s, jz * s, jp * s if pose_jacobian else None))
        dz = z - self.prior_mean
        prior = self.prior_w * float(dz @ dz)
        terms["prior"] = prior
        return total + prior, terms, blocks

    def _anchor_rows(self, frame, states, cost: FrameCost, jacobian: bool):
        """Depth-anchor residuals of ``frame`` (:func:`reconstruct_sequence` ``depth_anchors``):
        per anchored bone ``sqrt(w) (|p| - d) / sd`` with ``p`` the world position of the anchor's
        model point (its distance from the X-ray source, camera 1's origin) and ``d`` the anchored
        distance; the Jacobian in the pose-step parameters of :func:`recon.costs.apply_step` about
        the frame cost's centres (rotation ``(p - c) x u``, translation ``u``, ``u = p / |p|``)."""
        rows = self.anchors.get(frame)
        if not rows:
            return np.empty(0), None
        k = cost.n_per_bone
        scale = math.sqrt(float(self.o.depth_anchor_weight)) / float(self.o.depth_anchor_sd_mm)
        r = np.empty(len(rows))
        j = np.zeros((len(rows), k * len(self.names))) if jacobian else None
        for i, (b, point, dist) in enumerate(rows):
            pose = _state(states[self.names[b]]).pose
            p = pose.apply(point[None])[0]
            n = float(np.linalg.norm(p))
            r[i] = scale * (n - dist)
            if jacobian:
                u = p / n
                c = pose.apply(np.asarray(cost.centres[b], float)[None])[0]
                j[i, b * k:b * k + 3] = scale * np.cross(p - c, u)
                j[i, b * k + 3:b * k + 6] = scale * u
        return r, j

    def _shape_jacobian(self, lin, cost: FrameCost, jv, trees, meshes, collision):
        """dr/dz (rows of ``lin``) by the chain rule through the pose Jacobian's translation columns."""
        jac = lin.jacobian
        out = np.zeros((len(lin.residuals), self.n_shape))
        k = cost.n_per_bone
        row = 0
        for (b, v), sample in lin.points.items():
            n = len(sample.points_model)
            if n == 0:
                row += 1
                continue
            g = jac[row:row + n, b * k + 3:b * k + 6]  # dr / dX_world of the point
            rot = lin.states[b].pose.rotation
            _, vid = trees[b].query(sample.points_model)
            gm = g @ rot  # dr / dX_model
            out[row:row + n, self.offsets[b]:self.offsets[b + 1]] = np.einsum("ij,ijk->ik", gm, jv[b][vid])
            row += n
        if cost.collision is not None:
            for src in range(2):
                mesh = meshes[src]
                stride = max(1, int(math.ceil(mesh.n_vertices / 1500)))
                ids = np.arange(0, mesh.n_vertices, stride)
                rows = slice(row, row + len(ids))
                g = jac[rows, src * k + 3:src * k + 6]
                gm = g @ lin.states[src].pose.rotation
                out[rows, self.offsets[src]:self.offsets[src + 1]] = np.einsum("ij,ijk->ik", gm, jv[src][ids])
                row += len(ids)
        if row != len(lin.residuals):  # the FrameCost residual layout changed: refuse to guess
            raise RuntimeError(f"shape Jacobian: {row} rows mapped for {len(lin.residuals)} residuals")
        return out


# ---------------------------------------------------------------------------------------------
# The driver
# ---------------------------------------------------------------------------------------------
class _Driver:
    def __init__(self, models, views, frames, options, names, callback, cancel):
        self.seq = _SequenceCost(models, views, frames, options, names)
        self.o = options
        self.names = names
        self.frames = frames
        self.callback = callback
        self.cancel = cancel
        self.iterations = 0
        self.history: list = []
        self.t0 = time.perf_counter()
        self.timings = {"stage1": 0.0, "shape": 0.0, "joint": 0.0}
        self.best = None  # (z, poses) of the best so far
        self.rounds = 0
        self.left_out: list = []
        self.unposed: list = []

    # -- bookkeeping ------------------------------------------------------------------------
    def result(self, z, poses, cost, terms, converged=False, cancelled=False) -> ReconstructionResult:
        meshes, _ = self.seq.meshes(z)
        zs = self.seq.split(z)
        self.timings["total"] = time.perf_counter() - self.t0
        return ReconstructionResult(
            list(self.names), {n: mdl.bone_mesh(m.vertices) for n, mdl, m in zip(self.names, self.seq.models, meshes)},
            {f: dict(poses[f]) for f in self.frames}, {n: zi.copy() for n, zi in zip(self.names, zs)},
            {n: mdl.coefficients(zi) for n, mdl, zi in zip(self.names, self.seq.models, zs)},
            float(cost), dict(terms), list(self.history), dict(self.timings), self.iterations, self.rounds,
            converged, cancelled, list(self.frames), self.o.strategy,
            full_meshes={n: m for n, m in zip(self.names, meshes)})

    def check(self, z, poses):
        if self.cancel is not None and self.cancel.cancelled:
            tau = self.seq.final_tau
            try:
                cost, terms, _ = self.seq.evaluate(z, poses, tau, jacobian=False)
            except Exception:  # pragma: no cover - best effort for the partial result
                cost, terms = float("nan"), {}
            raise Cancelled("reconstruction cancelled", self.result(z, poses, cost, terms, cancelled=True))

    def report(self, stage, z, poses, cost, terms):
        self.iterations += 1
        self.history.append({"stage": stage, "cost": float(cost), "terms": {k: float(v) for k, v in terms.items()},
                             "seconds": time.perf_counter() - self.t0})
        if self.callback is not None:
            first = self.frames[0]
            self.callback(Progress(self.iterations, {n: poses[first][n] for n in self.names}, float(cost),
                                   dict(terms), {n: zi.copy() for n, zi in zip(self.names, self.seq.split(z))},
                                   stage))

    # -- stage 1 ----------------------------------------------------------------------------
    def stage1(self, z, poses, first: bool, starts=None, frames=None):
        from .register import register_frame

        t = time.perf_counter()
        meshes, _ = self.seq.meshes(z)
        named = dict(zip(self.names, meshes))
        new = {f: dict(p) for f, p in poses.items()}
        flags = {}
        frames = list(self.frames if frames is None else frames)
        for i, f in enumerate(frames):
            self.check(z, new)
            views = self.seq.views[f]
            opts = self.o.stage1_options(first, len(views))
            if starts is not None and not first and self.o.refine_registration is None:
                opts = replace(opts, starts=starts)
            label = f"stage 1 frame {f} ({i + 1}/{len(frames)})"

            def relay(p: Progress, _label=label):
                self.iterations += 1
                if self.callback is not None:
                    self.callback(replace(p, iteration=self.iterations, stage=f"{_label} {p.stage}",
                                          shape_params={n: zi.copy() for n, zi in zip(self.names, self.seq.split(z))}))

            try:
                res = register_frame(named, views, {n: new[f][n] for n in self.names}, options=opts,
                                     callback=relay, cancel=self.cancel)
            except Cancelled:
                self.check(z, new)
                raise
            new[f] = {n: res.poses[n] for n in self.names}
            if res.flags:
                flags[f] = list(res.flags)
        self.timings["stage1"] += time.perf_counter() - t
        return new, flags

    # -- outlier frames ---------------------------------------------------------------------
    def screen(self, z, poses, frames=None):
        """Frames whose cost is above ``outlier_factor`` times the lower quartile (and above
        ``outlier_min_cost``) are re-registered from their nearest good neighbours' poses (a frame
        caught in another minimum), nearest first, so a rescued frame seeds the next; the frames
        that stay bad are left out of the cost (``ReconstructionResult.left_out``). ``frames``:
        the frames screened (default all); the cost then averages over the good ones of them."""
        from .register import register_frame

        frames = list(self.frames if frames is None else frames)
        tau = self.seq.final_tau
        costs = _frame_costs(self.seq, z, poses, tau, frames)
        ref = float(np.percentile(list(costs.values()), 25))
        limit = max(self.o.outlier_factor * ref, self.o.outlier_min_cost)
        good = [f for f in frames if costs[f] <= limit]
        bad = [f for f in frames if costs[f] > limit]
        meshes, _ = self.seq.meshes(z)
        named = dict(zip(self.names, meshes))
        poses = {f: dict(p) for f, p in poses.items()}
        while bad and good:  # nearest to a good frame first; a rescued frame seeds its neighbours
            f = min(bad, key=lambda b: min(abs(b - g) for g in good))
            bad.remove(f)
            self.check(z, poses)
            seeds = sorted(good, key=lambda g: abs(g - f))[:2]
            full = self.o.stage1_options(True, len(self.seq.views[f]))
            if self.o.registration is None and len(self.seq.views[f]) == 1:
                full = replace(full, starts="auto")  # tilts and out-of-plane mirrors
            # the neighbours' poses with the quick tracking schedule first; the full schedule (single
            # plane: tilts and mirrors) from the nearest one only if the frame is still bad
            attempts = [(g, self.o.tracking_options()) for g in seeds] + [(seeds[0], full)]
            for k, (g, opts) in enumerate(attempts):
                if k == len(attempts) - 1 and costs[f] <= limit:
                    break
                t = time.perf_counter()
                try:
                    res = register_frame(named, self.seq.views[f], {n: poses[g][n] for n in self.names},
                                         options=opts, cancel=self.cancel)
                except ValueError:  # that start puts a bone out of view: try the next one
                    continue
                self.timings["screen"] = self.timings.get("screen", 0.0) + time.perf_counter() - t
                c = self.seq.frame_cost(z, f, tau).linearise([_state(res.poses[n]) for n in self.names],
                                                             jacobian=False).cost
                if c < costs[f]:
                    costs[f] = c
                    poses[f] = {n: res.poses[n] for n in self.names}
            if costs[f] <= limit:
                good.append(f)
        self.seq.active = [f for f in frames if costs[f] <= limit] or list(frames)
        self.left_out = sorted(set(self.left_out) | {f for f in frames if f not in self.seq.active})
        return poses

    # -- neighbour sweep ---------------------------------------------------------------------
    def frame_total(self, z, f, per, tau) -> float:
        """Frame ``f``'s cost with its depth anchors (the terms the joint stage minimises for it)."""
        cost = self.seq.frame_cost(z, f, tau)
        states = [_state(per[n]) for n in self.names]
        c = cost.linearise(states, jacobian=False).cost
        ra, _ = self.seq._anchor_rows(f, per, cost, False)
        return c + (float(ra @ ra) if len(ra) else 0.0)

    def sweep(self, z, poses, frames=None):
        """Each frame re-registered from its neighbour's pose (quick tracking schedule), forward then
        backward over ``frames``; the new pose is kept where the frame's cost (with its depth anchors)
        falls. A run of frames that the first pass tracked into another minimum (single plane: the
        tibia rotated 12-16 deg and 50-75 mm off in depth over the flexed frames of subject 230)
        costs more than its neighbours' pose, carried along the run, gives it
        (:attr:`ReconstructionOptions.neighbour_sweep`)."""
        from .register import register_frame

        frames = sorted(self.seq.active if frames is None else frames)
        if len(frames) < 2:
            return poses
        t = time.perf_counter()
        tau = self.seq.final_tau
        self.seq.offset_fields = {}  # per-point offsets belong to the poses they were fixed at
        meshes, _ = self.seq.meshes(z)
        named = dict(zip(self.names, meshes))
        opts = self.o.tracking_options()
        poses = {f: dict(p) for f, p in poses.items()}
        costs = {f: self.frame_total(z, f, poses[f], tau) for f in frames}
        # starts: each bone alone from the neighbour's pose (the other keeps its own: femur and tibia
        # move differently between frames), then both
        swaps = [[n] for n in self.names] + ([list(self.names)] if len(self.names) > 1 else [])
        for order in (frames, frames[::-1]):
            for prev, f in zip(order[:-1], order[1:]):
                best = None
                for swap in swaps:
                    self.check(z, poses)
                    start = {n: (poses[prev][n] if n in swap else poses[f][n]) for n in self.names}
                    try:
                        res = register_frame(named, self.seq.views[f], start, options=opts, cancel=self.cancel)
                    except ValueError:  # that start puts a bone out of view
                        continue
                    per = {n: res.poses[n] for n in self.names}
                    c = self.frame_total(z, f, per, tau)
                    if best is None or c < best[0]:
                        best = (c, per)
                if best is not None and best[0] < costs[f] * (1.0 - 1e-3):
                    costs[f], poses[f] = best
        self.timings["sweep"] = self.timings.get("sweep", 0.0) + time.perf_counter() - t
        return poses

    # -- the frames not in the shape stage ----------------------------------------------------
    def pose_rest(self, z, poses, frames):
        """Pose ``frames`` with the shape ``z``: tracked (:func:`recon.track.track_from_seeds`, the
        reconstruction's tracking options, full-schedule fallback) from the shape-stage frames as
        anchors, each started from the spline through them."""
        from .track import TrackingError, fallback_options, track_from_seeds

        frames = sorted(frames)
        anchors = {f: dict(poses[f]) for f in self.seq.active}
        spline = dict(anchors)  # the spline runs through the shape frames only
        if not frames or not anchors:
            return poses
        t = time.perf_counter()
        meshes, _ = self.seq.meshes(z)
        named = dict(zip(self.names, meshes))
        opts = self.o.tracking_options()
        base = self.iterations

        def relay(p: Progress):
            self.iterations = base + p.iteration
            if self.callback is not None:
                self.callback(replace(p, iteration=self.iterations, stage=f"final poses {p.stage}",
                                      shape_params={n: zi.copy() for n, zi in zip(self.names, self.seq.split(z))}))

        done, failed, todo = {}, [], list(frames)
        while todo:  # a frame that cannot be registered keeps its pose; tracking goes on without it
            try:
                done.update(track_from_seeds(named, lambda f: self.seq.views[f], todo, anchors, options=opts,
                                             fallback=fallback_options(opts), callback=relay, cancel=self.cancel,
                                             predict="spline" if len(anchors) >= 2 else "previous",
                                             spline_seeds=spline))
                todo = []
            except Cancelled as exc:
                partial = {f: dict(p) for f, p in poses.items()}
                for f, r in {**done, **(exc.partial or {})}.items():
                    partial[f] = {n: r.poses[n] for n in self.names}
                self.check(z, partial)
                raise
            except TrackingError as exc:
                done.update(exc.partial)
                failed.append(exc.frame)
                for f, r in exc.partial.items():  # finished frames start their neighbours
                    anchors[f] = {n: r.poses[n] for n in self.names}
                todo = [f for f in todo if f not in done and f not in failed]
        self.unposed = sorted(failed)
        out = {f: dict(p) for f, p in poses.items()}
        for f, r in done.items():
            out[f] = {n: r.poses[n] for n in self.names}
        self.timings["final_poses"] = self.timings.get("final_poses", 0.0) + time.perf_counter() - t
        return out

    # -- LM over shape (and optionally poses) ---------------------------------------------------
    def lm(self, z, poses, tau, *, with_poses: bool, label: str):
        seq = self.seq
        nb = len(self.names)
        active = list(seq.active)
        states = {f: [BoneState(poses[f][n]) for n in self.names] for f in active}
        as_poses = (lambda st: {**poses, **{f: {n: s.pose for n, s in zip(self.names, st[f])} for f in active}})
        w = seq.prior_w
        cost, terms, blocks = seq.evaluate(z, as_poses(states), tau, jacobian=True, pose_jacobian=with_poses)
        mu = 1e-3
        converged = False
        for it in range(int(self.o.max_iterations)):
            self.check(z, as_poses(states))
            # normal equations; poses eliminated by the Schur complement
            ns = seq.n_shape
            h = np.zeros((ns, ns))
            g = w * (z - seq.prior_mean)
            h[np.diag_indices(ns)] += w
            pose_terms = []
            for r, jz, jp in blocks:
                h += jz.T @ jz
                g += jz.T @ r
                if with_poses:
                    a = jp.T @ jp
                    bmat = jp.T @ jz
                    gp = jp.T @ r
                    pose_terms.append((a, bmat, gp))
            improved = False
            for _attempt in range(6):
                hd = h + mu * np.diag(np.maximum(np.diag(h), 1e-9))
                rhs = -g.copy()
                factors = []
                if with_poses:
                    for a, bmat, gp in pose_terms:
                        ad = a + mu * np.diag(np.maximum(np.diag(a), 1e-9)) + 1e-12 * np.eye(len(a))
                        ainv_b = np.linalg.solve(ad, np.column_stack([bmat, gp]))
                        hd -= bmat.T @ ainv_b[:, :-1]
                        rhs += bmat.T @ ainv_b[:, -1]
                        factors.append(ainv_b)
                try:
                    dz = np.linalg.solve(hd, rhs)
                except np.linalg.LinAlgError:
                    mu *= 10
                    continue
                big = float(np.max(np.abs(dz))) if len(dz) else 0.0
                if big > self.o.max_step_sd:
                    dz *= self.o.max_step_sd / big
                z_new = z + dz
                st_new = states
                if with_poses:  # local pose steps are about the centroids of the meshes at z
                    centres = [model_centre(m) for m in seq.meshes(z)[0]]
                    st_new = {}
                    for f, ainv_b in zip(active, factors):
                        dp = _limit_pose_step(-(ainv_b[:, -1] + ainv_b[:, :-1] @ dz), nb)
                        st_new[f] = [apply_step(s, dp[b * 6:(b + 1) * 6], c)
                                     for b, (s, c) in enumerate(zip(states[f], centres))]
                c_new, t_new, b_new = seq.evaluate(z_new, as_poses(st_new), tau, jacobian=True,
                                                   pose_jacobian=with_poses)
                if c_new < cost:
                    rel = (cost - c_new) / max(cost, 1e-12)
                    z, states, cost, terms, blocks = z_new, st_new, c_new, t_new, b_new
                    mu = max(mu / 3.0, 1e-7)
                    improved = True
                    self.report(f"{label} trunc {tau:g}px it {it + 1}", z, as_poses(states), cost, terms)
                    break
                mu *= 4.0
                self.check(z, as_poses(states))
            if not improved or rel < self.o.tol:
                converged = True
                break
        return z, as_poses(states), cost, terms, converged

    def pattern(self, z, poses, tau, label: str):
        """The paper's pattern search over the standardised coefficients, poses fixed
        (:func:`recon.search.pattern_search` on the coordinate axes of ``z``)."""
        from .search import pattern_search

        seq = self.seq
        terms_of: dict = {}

        def f(x):
            self.check(z, poses)
            c, t, _ = seq.evaluate(x, poses, tau, jacobian=False)
            terms_of[x.tobytes()] = t
            return c

        def cb(iteration, x, cost):
            self.report(f"{label} trunc {tau:g}px poll {iteration}", x, poses, cost, terms_of.get(x.tobytes(), {}))

        res = pattern_search(f, z, float(self.o.pattern_step_sd), tolerances=float(self.o.pattern_min_step_sd),
                             max_iterations=int(self.o.max_iterations) * 4, callback=cb, cancel=self.cancel)
        x = np.asarray(res.x, float)
        return x, poses, float(res.cost), terms_of.get(x.tobytes(), {}), bool(res.converged)


def _frame_costs(seq: "_SequenceCost", z, poses, tau, frames=None) -> dict:
    out = {}
    for f in (seq.frames if frames is None else frames):
        lin = seq.frame_cost(z, f, tau).linearise([_state(poses[f][n]) for n in seq.names], jacobian=False)
        out[f] = lin.cost
    return out


def _state(p) -> BoneState:
    return p if isinstance(p, BoneState) else BoneState(p)


def _pose(p) -> Pose:
    return p if isinstance(p, Pose) else Pose(np.asarray(p, float))


def _limit_pose_step(dp, nb, max_rad=0.1, max_mm=40.0):
    dp = np.asarray(dp, float).copy()
    for b in range(nb):
        r = dp[b * 6:b * 6 + 3]
        t = dp[b * 6 + 3:b * 6 + 6]
        nr, nt = np.linalg.norm(r), np.linalg.norm(t)
        s = min(1.0, max_rad / nr if nr > 0 else 1.0, max_mm / nt if nt > 0 else 1.0)
        dp[b * 6:b * 6 + 6] *= s
    return dp


def reconstruct_sequence(models: Mapping, views: Mapping, init_poses: Mapping, *,
                         options: ReconstructionOptions | None = None, frames=None,
                         callback: ProgressCallback | None = None, cancel: CancelToken | None = None,
                         z0: Mapping | None = None, stage1: bool = True,
                         prior_at_start: bool = False, depth_anchors: Mapping | None = None,
                         anchor_point_model=(0.0, 0.0, 0.0)) -> ReconstructionResult:
    """Reconstruct the shape of one or two bones and their pose in every frame (see the module notes).

    models : ``{bone: ShapeModel}`` (one or two bones; model frames).
    views : ``{frame: [FrameEvidence, ...]}`` one per camera, the same cameras in every frame.
    init_poses : ``{frame: {bone: Pose}}`` model -> camera 1, for every frame used.
    frames : the frames to use (default: every frame of ``init_poses``).
    z0 : optional starting standardised coefficients per bone (default the mean, 0).
    prior_at_start : centre the shape prior on ``z0`` instead of the mean (``z0`` carries knowledge
        the images lack, e.g. the single-plane size from the analyst's seeds: see
        :func:`source_scale`; a prior about the mean would pull the shape back along the flat
        size/depth valley).
    stage1 : run the first stage-1 pass (False: the initial poses are already registered with
        the starting shape).
    depth_anchors : ``{frame: {bone: Pose}}`` poses whose depth is known (single plane: the
        analyst's seeds, placed at the bone's true depth; one view cannot tell it). In the shape
        stage each anchored bone's model point ``anchor_point_model`` (mm, model frame; default the
        origin, the anatomical origin near the joint, as :func:`source_scale`) is held at the
        anchor's distance from the source (:class:`ReconstructionOptions` ``depth_anchor_sd_mm``,
        ``depth_anchor_weight``), so the shape cannot slide along the size/depth valley; anchored
        frames join the shape frames.
    """
    options = options or ReconstructionOptions()
    names = list(models)
    if not 1 <= len(names) <= 2:
        raise ValueError(f"reconstruct one or two bones, got {len(names)}")
    frames = sorted(int(f) for f in (init_poses if frames is None else frames))
    if not frames:
        raise ValueError("no frames to reconstruct from (no accepted poses)")
    for f in frames:
        if f not in views:
            raise ValueError(f"frame {f}: no image evidence")
        if f not in init_poses or any(n not in init_poses[f] for n in names):
            raise ValueError(f"frame {f}: no initial pose for every bone ({', '.join(names)})")
        if not 1 <= len(views[f]) <= 2:
            raise ValueError(f"frame {f}: one or two views expected, got {len(views[f])}")
    poses = {f: {n: (p if isinstance(p, Pose) else Pose(np.asarray(p, float)))
                 for n, p in init_poses[f].items() if n in names} for f in frames}
    drv = _Driver([models[n] for n in names], views, frames, options, names, callback, cancel)
    z = np.concatenate([np.asarray((z0 or {}).get(n, np.zeros(models[n].n_params)), float) for n in names])
    if prior_at_start:
        drv.seq.prior_mean = z.copy()
    flags = {}
    candidates = subsample_frames(frames, options.max_shape_frames)  # the rest is posed at the end
    if depth_anchors and options.depth_anchor_weight > 0:
        point = np.asarray(anchor_point_model, float).reshape(3)
        for f, per in depth_anchors.items():
            rows = [(i, point, float(np.linalg.norm(_pose(per[n]).apply(point[None])[0])))
                    for i, n in enumerate(names) if n in per]
            if int(f) in frames and rows:
                drv.seq.anchors[int(f)] = rows
        candidates = sorted(set(candidates) | set(drv.seq.anchors))
    if stage1:
        poses, flags = drv.stage1(z, poses, first=True, frames=candidates)
    poses = drv.screen(z, poses, frames=candidates)
    shape_frames = list(drv.seq.active)
    taus = list(drv.seq.taus)
    cost, terms, _ = drv.seq.evaluate(z, poses, taus[-1], jacobian=False)
    drv.report("stage 1 (mean shape)", z, poses, cost, terms)
    converged = False
    previous = cost
    for rnd in range(int(options.rounds)):
        drv.rounds = rnd + 1
        t = time.perf_counter()
        if options.strategy == "joint":
            if rnd > 0:  # re-register every shape frame with the new shape (escapes per-frame local minima)
                if drv.seq.sweep:
                    poses = drv.sweep(z, poses, shape_frames)
                poses, flags = drv.stage1(z, poses, first=False, frames=shape_frames)
                poses = drv.screen(z, poses, frames=shape_frames)
            for tau in taus:
                z, poses, cost, terms, conv = drv.lm(z, poses, tau, with_poses=True, label=f"joint round {rnd + 1}")
            if drv.seq.edge_offset_model == "profile":  # refine the round's result with per-point offsets
                for i in range(int(options.edge_offset_rounds)):
                    tp = time.perf_counter()
                    drv.seq.fix_offsets(z, poses, drv.seq.active)
                    drv.timings["edge_offsets"] = drv.timings.get("edge_offsets", 0.0) + time.perf_counter() - tp
                    cost, terms, _ = drv.seq.evaluate(z, poses, taus[-1], jacobian=False)
                    drv.report(f"joint round {rnd + 1} edge-offset profile {i + 1} (offsets fixed)", z, poses, cost,
                               terms)
                    z, poses, cost, terms, conv = drv.lm(z, poses, taus[-1], with_poses=True,
                                                         label=f"joint round {rnd + 1} edge-offset profile {i + 1}")
            drv.timings["joint"] += time.perf_counter() - t
        else:
            for tau in taus:
                if options.shape_optimiser == "gn":
                    z, poses, cost, terms, conv = drv.lm(z, poses, tau, with_poses=False,
                                                         label=f"stage 2 round {rnd + 1}")
                else:
                    z, poses, cost, terms, conv = drv.pattern(z, poses, tau, label=f"stage 2 round {rnd + 1}")
            drv.timings["shape"] += time.perf_counter() - t
            poses, flags = drv.stage1(z, poses, first=False, frames=shape_frames)
            cost, terms, _ = drv.seq.evaluate(z, poses, taus[-1], jacobian=False)
            drv.report(f"stage 1 round {rnd + 1}", z, poses, cost, terms)
        # the rounds are judged on the constant-offset cost: the profile passes change the cost function
        yardstick = drv.seq.constant_offset_cost(z, poses, taus[-1])
        if previous - yardstick < options.tol * max(previous, 1e-12):
            converged = True
            break
        previous = yardstick
    poses = drv.pose_rest(z, poses, [f for f in frames if f not in drv.seq.active])
    res = drv.result(z, poses, cost, terms, converged=converged)
    res.flags = flags
    res.left_out = list(drv.left_out)
    res.shape_frames = list(drv.seq.active)
    res.unposed = list(drv.unposed)
    return res


def subsample_frames(frames, most: int) -> list:
    """At most ``most`` of ``frames`` (sorted), evenly spaced and including the first and last (0: all)."""
    frames = sorted(int(f) for f in frames)
    most = int(most)
    if most <= 0 or len(frames) <= most:
        return frames
    picks = np.unique(np.linspace(0, len(frames) - 1, most).round().astype(int))
    return [frames[i] for i in picks]
