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
* **Storing**: one shape result per bone with its mesh (``Study.add_shape_result``), only
  after the whole reconstruction finished -- a cancelled or failed run stores nothing.
"""

from __future__ import annotations

import time
from contextlib import nullcontext
from dataclasses import dataclass, field

from .store import Study

__all__ = ["StudyReconstruction", "reconstruct_study", "SHAPE_METHODS"]

#: Methods of :func:`reconstruct_study` (``lsd``, Karade's biplane template deformation, is the
#: command's: it works on one frame's contours, not on the sequence).
SHAPE_METHODS = ("pca", "kpca")


@dataclass
class StudyReconstruction:
    """What :func:`reconstruct_study` did: the engine's result and the stored shape results."""

    result: object                      # recon.reconstruct.ReconstructionResult
    shape_result_ids: dict = field(default_factory=dict)   # {bone: id}
    mesh_ids: dict = field(default_factory=dict)           # {bone: mesh id}
    model_info: dict = field(default_factory=dict)
    frames: list = field(default_factory=list)
    seconds: float = 0.0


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
    from recon.reconstruct import ReconstructionOptions, reconstruct_sequence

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
    result = reconstruct_sequence(models, views, init, options=options or ReconstructionOptions(),
                                  callback=callback, cancel=cancel, stage1=stage1)
    out = StudyReconstruction(result, model_info=model_info, frames=sorted(result.poses))
    with lock:
        _store(study, out, models, method, components, sigma_mm, who)
    out.seconds = time.perf_counter() - t0
    return out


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
