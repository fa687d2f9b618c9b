"""Shape reconstruction of an open study: its accepted frames in, shape results stored in the session.

:func:`reconstruct_study` is the one path from a :class:`sessions.store.Study` to
:func:`recon.reconstruct.reconstruct_sequence` and back; the viewer's "Reconstruct shape"
button and ``fluorokin reconstruct`` on a session study both call it.

* **Frames**: only frames accepted for every reconstructed bone, each from its current pose
  (optimised, else seed); frames where a bone is out of view are left out, a bone out of
  view in most of them is an error (:func:`sessions.reconstruct_cmd._field_of_view`).
* **Evidence**: ``evidence(camera, frame) -> (FrameEvidence, used_contours)``, the protocol of
  :func:`sessions.tracking.track_study` (the viewer passes its cached evidence, which includes
  the analyst's edited contours), by default the frame's edges resampled onto the pinhole
  grid (:func:`sessions.tracking.study_evidence`).
* **Shape models**: PCA or kernel PCA trained on the population's documented training split,
  placed in each bone's model frame (:func:`sessions.reconstruct_cmd.shape_models_for`); the
  study's models must be the SSM meshes (same vertex order), else a clear error.
* **Size** (single plane): one view cannot tell a bone's size, so where the analyst's ``seed`` poses
  cover accepted frames the start shape is the mean scaled by the ratio of their distances from the
  source to the accepted poses', and re-checked after the reconstruction (:func:`solve`, shared with
  ``fluorokin reconstruct``).
* **Storing**: one shape result per bone with its mesh (``Study.add_shape_result``), only
  after the whole reconstruction finished -- a cancelled or failed run stores nothing.
"""

from __future__ import annotations

import time
from contextlib import nullcontext
from dataclasses import dataclass, field

from .store import Study
from .tracking import study_seeds

__all__ = ["StudyReconstruction", "reconstruct_study", "solve", "size_from_seeds", "rescale_rounds", "SHAPE_METHODS",
           "SIZE_ROUNDS", "SIZE_TOL"]

#: Methods of :func:`reconstruct_study` (``lsd``, Karade's biplane template deformation, is the
#: command's: it works on one frame's contours, not on the sequence).
SHAPE_METHODS = ("pca", "kpca")
#: Single plane: most re-checks of the size against the seeds, and the relative depth mismatch accepted.
SIZE_ROUNDS = 2
SIZE_TOL = 0.005
#: ... and the largest re-scale trusted (beyond it the reconstruction lost the bone's depth, not its size).
SIZE_MAX_STEP = 0.1


@dataclass
class StudyReconstruction:
    """What :func:`reconstruct_study` did: the engine's result and the stored shape results."""

    result: object                      # recon.reconstruct.ReconstructionResult
    shape_result_ids: dict = field(default_factory=dict)   # {bone: id}
    mesh_ids: dict = field(default_factory=dict)           # {bone: mesh id}
    model_info: dict = field(default_factory=dict)
    frames: list = field(default_factory=list)
    seconds: float = 0.0
    size: dict | None = None        # single plane: the size from the analyst's seeds (solve)


def reconstruct_study(study: Study, bones=("femur", "tibia"), method: str = "pca", *, evidence=None,
                      frames=None, accept_all: bool = False, components: int = 10, sigma_mm: float = 200.0,
                      populations=None, options=None, callback=None, cancel=None, who: str | None = None,
                      stage1: bool = True, lock=None) -> StudyReconstruction:
    """Reconstruct ``bones`` of ``study`` from its accepted frames and store the meshes in it.

    ``frames``: a frame-range text ("0-20,30") restricting the accepted frames. ``callback`` /
    ``cancel`` follow :mod:`recon.progress` (a cancelled run raises
    :class:`~recon.progress.Cancelled` and stores nothing). ``stage1=False`` keeps the accepted
    poses as the first stage's result (they were registered with the current models already).
    ``lock``: a context manager held around every study access, not during the computation
    (the viewer's study lock: its other controls keep working while the engine runs).
    """
    from recon.reconstruct import ReconstructionOptions

    from .reconstruct_cmd import _accepted, _field_of_view, shape_models_for
    from .tracking import study_evidence

    t0 = time.perf_counter()
    lock = lock if lock is not None else nullcontext()
    bones = list(bones)
    if method not in SHAPE_METHODS:
        raise ValueError(f"shape method must be one of {', '.join(SHAPE_METHODS)}, got {method!r}")
    if not bones or len(bones) > 2 or len(set(bones)) != len(bones):
        raise ValueError(f"reconstruct one or two different bones, got {','.join(bones) or 'none'}")
    with lock:
        for b in bones:
            if b not in study.bones():
                raise ValueError(f"{study.folder}: no model for bone {b!r} (bones: {', '.join(study.bones())})")
        init = _accepted(study, bones, frames, accept_all)
        model_meshes = {b: study.load_model_mesh(b) for b in bones}
        side = study.side
        cameras = study.camera_names()
    if populations is None:
        from .population import load_population

        populations = load_population(bones=tuple(bones) + (("fibula",) if "tibia" in bones else ()),
                                      side=side)
    models, model_info = shape_models_for(populations, bones, method, model_meshes, components=components,
                                          sigma_mm=sigma_mm)
    if evidence is None:
        def evidence(camera, frame):
            with lock:
                return study_evidence(study, camera, frame)
    views = {f: [evidence(c, f)[0] for c in cameras] for f in sorted(init)}
    used = _field_of_view(models, views, init, bones)
    init = {f: init[f] for f in used}
    with lock:
        seeds = study_seeds(study, bones, "seed")
    result, size, _ = solve(seeds, bones, models, views, init, options=options or ReconstructionOptions(),
                            callback=callback, cancel=cancel, stage1=stage1)
    out = StudyReconstruction(result, model_info=model_info, frames=sorted(result.poses), size=size)
    with lock:
        _store(study, out, models, method, components, sigma_mm, who)
    out.seconds = time.perf_counter() - t0
    return out


def size_from_seeds(seeds, bones, models, init):
    """Single plane: the bones' size from the analyst's seed poses ``seeds`` (``{frame: {bone: Pose}}``,
    :func:`sessions.tracking.study_seeds`); returns ``(z0, init, info)``, unchanged (``None, init, None``)
    when no frame of ``init`` has a seed.

    One view cannot tell a bone's size (scaled about the source it projects the same), so the mean
    shape registers at whatever depth suits its own size. Where the analyst seeded a frame that is
    also accepted, :func:`recon.reconstruct.source_scale` compares the two depths; the start shape
    becomes the mean scaled by that factor and every accepted pose is moved along with it
    (:func:`recon.reconstruct.scaled_start`)."""
    from recon.reconstruct import scaled_start, source_scale

    seeds = {f: p for f, p in seeds.items() if f in init}
    if not seeds:
        return None, init, None
    z0, info, new = {}, {}, {f: dict(p) for f, p in init.items()}
    for b in bones:
        scale = source_scale([seeds[f][b] for f in seeds], [init[f][b] for f in seeds])
        z0[b], moved = scaled_start(models[b], {f: p[b] for f, p in init.items()}, scale)
        for f, pose in moved.items():
            new[f][b] = pose
        info[b] = {"scale": scale, "z0": [float(v) for v in z0[b]]}
    return z0, new, {"seed_frames": sorted(seeds), "bones": info,
                     "note": "single plane: start shape = the mean scaled by the ratio of the seeds' distances from "
                             "the source to the registered mean's"}


def rescale_rounds(seeds, bones, models, views, res, size, opts, progress, cancel, rounds: int = SIZE_ROUNDS,
                   tol: float = SIZE_TOL, anchors=None):
    """Single plane: re-check the size against the analyst's seeds with the reconstructed shape.

    The reconstruction's poses of the seed frames are compared with the analyst's
    (:func:`recon.reconstruct.source_scale`); if their depths still disagree by more than ``tol``
    (relative: the joint stage slides along the flat size/depth valley), the shape and every pose
    are scaled about the source once more (:func:`recon.reconstruct.scaled_start` from the current
    shape) and the reconstruction is run again from there (no stage 1, prior about the rescaled
    shape); at most ``rounds`` times, and not when some bone's factor is off by more than
    :data:`SIZE_MAX_STEP` (that bone lost its depth; the check is marked ``rejected``). Each check is
    recorded in ``size["rounds"]``."""
    from recon.reconstruct import reconstruct_sequence, scaled_start, source_scale

    seeds = {f: seeds[f] for f in size["seed_frames"] if f in res.poses and f in seeds}
    size.setdefault("rounds", [])
    for _ in range(int(rounds)):
        scales = {b: source_scale([seeds[f][b] for f in seeds], [res.poses[f][b] for f in seeds]) for b in bones}
        size["rounds"].append({b: float(v) for b, v in scales.items()})
        if all(abs(v - 1.0) <= tol for v in scales.values()):
            break
        if any(abs(v - 1.0) > SIZE_MAX_STEP for v in scales.values()):  # a bone ran off along the depth
            size["rounds"][-1]["rejected"] = True
            break
        z0, init = {}, {f: dict(p) for f, p in res.poses.items()}
        for b in bones:
            z0[b], moved = scaled_start(models[b], {f: p[b] for f, p in res.poses.items()}, scales[b], z_base=res.z[b])
            for f, pose in moved.items():
                init[f][b] = pose
        res = reconstruct_sequence(models, views, init, options=opts, callback=progress, cancel=cancel,
                                   stage1=False, z0=z0, prior_at_start=True, depth_anchors=anchors)
    return res


def solve(seeds, bones, models, views, init, *, options, callback=None, cancel=None, stage1: bool = True,
          z0=None, size=None):
    """:func:`recon.reconstruct.reconstruct_sequence` of a study's frames with the single-plane size from the
    analyst's seeds (``seeds``: ``{frame: {bone: Pose}}``, the study's ``seed`` poses): single plane and no
    ``z0`` given, :func:`size_from_seeds` (which may find nothing to go by); with a size (``size`` info
    given or found) the prior sits at the start shape, the seed frames are the shape stage's depth
    anchors (``depth_anchors`` of :func:`recon.reconstruct.reconstruct_sequence`: the bones cannot
    walk off along the size/depth valley there) and :func:`rescale_rounds` re-checks it. The one
    path of ``fluorokin reconstruct`` and :func:`reconstruct_study`. Returns ``(result, size info or None,
    the start poses)``."""
    from recon.reconstruct import reconstruct_sequence

    single = all(len(v) == 1 for v in views.values())
    if z0 is None and size is None and single and seeds:
        z0, init, size = size_from_seeds(seeds, bones, models, init)
    anchors = {f: p for f, p in (seeds or {}).items() if f in init} if (single and size is not None) else None
    res = reconstruct_sequence(models, views, init, options=options, callback=callback, cancel=cancel, stage1=stage1,
                               z0=z0, prior_at_start=z0 is not None, depth_anchors=anchors)
    if size is not None and single:
        size["depth_anchor_frames"] = sorted(anchors or {}) if options.depth_anchor_weight > 0 else []
        res = rescale_rounds(seeds, bones, models, views, res, size, options, callback, cancel, anchors=anchors)
    return res, size, init


def _store(study: Study, out: StudyReconstruction, models, method, components, sigma_mm, who) -> None:
    result = out.result
    for b in result.bones:
        sid = study.add_shape_result(
            b, method, models[b].coefficients(result.z[b]), cost=float(result.cost), mesh=result.meshes[b],
            frames=sorted(result.poses), who=who,
            settings={"strategy": result.strategy, "components": int(components),
                      "sigma_mm": float(sigma_mm) if method == "kpca" else None, "source": "reconstruct_study"})
        out.shape_result_ids[b] = sid
        meshes = [m for m in study.meshes(b) if m["shape_result_id"] == sid]
        if meshes:
            out.mesh_ids[b] = int(meshes[-1]["id"])
