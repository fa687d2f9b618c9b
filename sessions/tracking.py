"""Tracking a study: evidence from its frames and calibrations, seeds from the session, results stored.

:func:`track_study` is the one path from a :class:`sessions.store.Study` to
:func:`recon.track.track_from_seeds` and back; both ``fluorokin track`` and the viewer's
track buttons call it.

* **Evidence** per camera and frame: ``evidence(camera, frame) -> (FrameEvidence,
  used_contours)``; the default (:func:`study_evidence`) detects the edges of the frame
  resampled onto the pinhole grid (:meth:`Study.read_frame_undistorted`) with
  :func:`recon.costs.frame_evidence`; the viewer passes its cached evidence with the
  analyst's contours.
* **Seeds**: ``{frame: {bone: Pose}}``; by default every frame where each tracked bone has a
  ``seed`` pose (:func:`study_seeds`). Frames where every tracked bone is accepted are not
  re-registered: their accepted pose is carried on (tracking continues from the analyst's
  pose).
* **Checks before anything runs**: every tracked frame's image size must match its camera's
  calibration (a clear error naming the camera, frame and file); a frame that cannot be
  registered (no usable edges, a model entirely outside the view at its start) stops the
  run with an error naming the frame and its file -- the frames finished before it are kept.
* **Storing**: each finished frame is one transaction (``optimised`` poses of the tracked
  bones with cost, per-DOF uncertainty, settings and the engine's review flags), so Ctrl-C,
  Cancel or an error keep what was finished. When the run ends (also when cancelled or
  stopped by an error), :func:`recon.track.sequence_flags` is computed over the frames of
  this run and the frames it flags get ``flagged`` with the reasons appended to
  ``flag_reason`` (one more transaction, "sequence flags").
"""

from __future__ import annotations

import time
from contextlib import nullcontext
from dataclasses import dataclass, field

import numpy as np

from recon.pose import Pose
from recon.progress import Cancelled

from .store import Study, StudyError

__all__ = ["track_study", "study_seeds", "study_evidence", "store_result", "check_frame_sizes", "TrackRun",
           "INFO_FLAGS", "default_bones"]

#: Engine flags that are informational, not a reason to review a frame (bone shafts always
#: leave a knee fluoroscopy field of view).
INFO_FLAGS = frozenset({"partly_outside_view"})


@dataclass
class TrackRun:
    """What a :func:`track_study` call did."""

    bones: list
    frames: list                    # the frames asked for
    seeds: dict                     # {frame: {bone: Pose}} tracked from
    predict: str
    results: dict = field(default_factory=dict)        # {frame: RegistrationResult} finished
    sequence: object = None         # recon.track.SequenceFlags
    skipped: list = field(default_factory=list)       # accepted frames carried on, not re-registered
    used_contours: dict = field(default_factory=dict)
    cancelled: bool = False
    error: str | None = None
    error_frame: int | None = None
    seconds: float = 0.0

    def review_flags(self, frame: int) -> list[str]:
        """Engine flags (without the informational ones) and sequence flags of a finished frame."""
        r = self.results[frame]
        seq = (self.sequence.flags.get(frame, []) if self.sequence is not None else [])
        return sorted({f for f in r.flags if f not in INFO_FLAGS} | set(seq))


def default_bones(study: Study) -> list[str]:
    """Femur and tibia when the study has them, else its first two bones."""
    bones = study.bones()
    knee = [b for b in ("femur", "tibia") if b in bones]
    return knee or bones[:2]


def study_seeds(study: Study, bones, kind: str = "seed", frames=None) -> dict:
    """``{frame: {bone: Pose}}`` for the frames where every bone of ``bones`` has a pose of ``kind``."""
    per_bone = {}
    for b in bones:
        mats = study.pose_matrices(b, kind)
        per_bone[b] = {i for i in range(len(mats)) if np.all(np.isfinite(mats[i]))}, mats
    common = set.intersection(*(s for s, _ in per_bone.values())) if per_bone else set()
    if frames is not None:
        common &= {int(f) for f in frames}
    return {f: {b: Pose(per_bone[b][1][f]) for b in bones} for f in sorted(common)}


def study_evidence(study: Study, camera: str, frame: int, **evidence_kw):
    """Edge evidence of one frame of one camera (distortion removed): ``(FrameEvidence, False)``."""
    from recon.costs import frame_evidence

    image, cam = study.read_frame_undistorted(camera, frame, check_hash=False)
    try:
        return frame_evidence(image, cam, **evidence_kw), False
    except ValueError as exc:
        raise StudyError(f"frame {frame} camera {camera} ({study.frame_path(camera, frame)}): {exc}") from None


def check_frame_sizes(study: Study, frames) -> None:
    """Refuse frames whose image size differs from their camera's calibrated size (names camera, frame, file)."""
    wanted = {int(f) for f in frames}
    for cam in study.camera_names():
        camera = study.camera(cam)
        rows = study.conn.execute("SELECT idx, path, width, height FROM frame_files WHERE camera = ? ORDER BY idx",
                                  (cam,)).fetchall()
        for idx, path, w, h in rows:
            if idx in wanted and (int(w), int(h)) != (camera.width, camera.height):
                raise StudyError(
                    f"frame {idx} camera {cam} ({study.folder / path}): the image is {w}x{h} px but camera {cam}'s "
                    f"calibration is for {camera.width}x{camera.height} px images")


def _uncertainty(result, bone: str) -> dict:
    return {"std_jts": result.std_jts.get(bone), "std_local": result.std_local.get(bone),
            "inlier_fraction": {k: v for k, v in result.inlier_fraction.items() if k.startswith(bone + "/")}}


def store_result(study: Study, frame: int, result, *, who: str | None = None, source: str = "fluorokin track",
                 settings: dict | None = None, used_contours: bool = False, extra_flags=()) -> None:
    """The ``optimised`` poses of one registered frame, in one transaction (review flag = engine flags
    without :data:`INFO_FLAGS`, plus ``extra_flags``)."""
    flags = sorted({f for f in result.flags if f not in INFO_FLAGS} | set(extra_flags))
    stored = {"engine": "recon.register.register_frame", "method": result.method,
              "iterations": int(result.iterations), "seconds": round(float(result.seconds), 3),
              "evidence": "image edges + user contours" if used_contours else "image edges",
              "engine_flags": list(result.flags), **(settings or {})}
    with study.transaction(f"optimise frame {frame}", who) as tx:
        for bone, pose in result.poses.items():
            study.write_pose(tx, int(frame), bone, pose, "optimised", cost=float(result.cost),
                             uncertainty=_uncertainty(result, bone), settings=stored, source=source,
                             flagged=bool(flags), flag_reason=", ".join(flags) or None)


def _store_sequence_flags(study: Study, run: TrackRun, who, source) -> None:
    flagged = {f: v for f, v in run.sequence.flags.items() if f in run.results and v}
    if not flagged:
        return
    with study.transaction(f"sequence flags ({len(flagged)} frame(s))", who) as tx:
        for f, seq in sorted(flagged.items()):
            for bone in run.results[f].poses:
                rec = study.pose(f, bone, "optimised")
                if rec is None:
                    continue
                reasons = [r.strip() for r in (rec.flag_reason or "").split(",") if r.strip()]
                reasons += [s for s in seq if s not in reasons]
                settings = dict(rec.settings or {})
                settings["sequence_flags"] = run.sequence.details.get(f, [])
                study.write_pose(tx, f, bone, rec.pose, "optimised", cost=rec.cost, uncertainty=rec.uncertainty,
                                 settings=settings, source=rec.source or source, flagged=True,
                                 flag_reason=", ".join(reasons))


def track_study(
    study: Study,
    *,
    bones=None,
    frames=None,
    seeds: dict | None = None,
    spline_seeds: dict | None = None,
    predict: str = "previous",
    options=None,
    fallback="auto",
    meshes: dict | None = None,
    evidence=None,
    lock=None,
    who: str | None = None,
    source: str = "fluorokin track",
    settings: dict | None = None,
    before_frame=None,
    on_frame=None,
    callback=None,
    cancel=None,
    flag_sequence: bool = True,
) -> TrackRun:
    """Track ``frames`` of ``study`` from ``seeds``; store every finished frame; returns a :class:`TrackRun`.

    bones : the one or two bones registered jointly (default :func:`default_bones`).
    frames : study frame indices (default: all).
    seeds : ``{frame: {bone: Pose}}`` (default :func:`study_seeds`); seeds outside ``frames``
        are anchors (not re-registered).
    spline_seeds : the seeds the ``"spline"`` predictor runs through (default ``seeds``).
    options : :class:`recon.register.RegistrationOptions` (default :func:`recon.track.tracking_options`).
    fallback : options for frames whose result is flagged not_converged / poor_fit; ``"auto"``:
        :func:`recon.track.fallback_options` of ``options``; ``None``: no retry.
    meshes : ``{bone: SurfaceMesh}`` (default: the study's models).
    evidence : ``evidence(camera, frame) -> (FrameEvidence, used_contours)`` (default :func:`study_evidence`).
    lock : a context manager held around every study access (the viewer's study lock).
    before_frame : ``before_frame(frame)`` before a frame's evidence is built (the viewer moves its slider).
    on_frame : ``on_frame(frame, result)`` after the frame was stored.
    callback, cancel : :mod:`recon.progress`.

    A cancelled run returns with ``cancelled=True`` (what finished is stored and flagged); a
    frame that cannot be registered raises :class:`sessions.store.StudyError` naming it,
    after the finished frames are stored and flagged (``exc.run`` is the :class:`TrackRun`).
    """
    from recon.track import fallback_options, sequence_flags, track_from_seeds, tracking_options

    t0 = time.perf_counter()
    lock = lock if lock is not None else nullcontext()
    with lock:
        all_bones = study.bones()
        bones = list(bones) if bones else default_bones(study)
        for b in bones:
            if b not in all_bones:
                raise StudyError(f"{study.folder}: no bone {b!r} (bones: {', '.join(all_bones) or 'none'})")
        if not 1 <= len(bones) <= 2:
            raise StudyError(f"track one or two bones at a time, got {len(bones)} ({', '.join(bones)})")
        n = study.n_frames
        frames = list(range(n)) if frames is None else sorted({int(f) for f in frames})
        bad = [f for f in frames if not 0 <= f < n]
        if bad:
            raise StudyError(f"{study.folder}: no frame {bad[0]} (the study has frames 0-{n - 1})")
        if not frames:
            raise StudyError("no frames to track")
        check_frame_sizes(study, frames)
        if seeds is None:
            seeds = study_seeds(study, bones)
        accepted = {b: set(study.accepted_frames(b)) for b in bones}
        if meshes is None:
            meshes = {b: study.load_model_mesh(b) for b in bones}
        else:
            meshes = {b: meshes[b] for b in bones}
    if not seeds:
        raise StudyError(f"{study.folder}: no frame has a seed pose for {' and '.join(bones)}; seed one frame "
                         "(the viewer, `fluorokin session import-poses ... --kind seed`, or --seed-from-truth)")
    seeds = {int(f): {b: (p if isinstance(p, Pose) else Pose(p)) for b, p in s.items()} for f, s in seeds.items()}
    options = options if options is not None else tracking_options()
    if fallback == "auto":
        fallback = fallback_options(options)
    run = TrackRun(bones=bones, frames=frames, seeds=seeds, predict=predict)
    cams = None
    with lock:
        cams = study.camera_names()
    if evidence is None:
        def evidence(camera, frame):
            with lock:
                return study_evidence(study, camera, frame)

    def views_for(frame: int):
        if before_frame is not None:
            before_frame(frame)
        out, used = [], False
        for c in cams:
            ev, u = evidence(c, frame)
            out.append(ev)
            used |= bool(u)
        run.used_contours[frame] = used
        return out

    def skip(frame: int) -> bool:
        return all(frame in accepted[b] for b in bones)

    def seed_for(frame: int):
        if not skip(frame):
            return None
        run.skipped.append(frame)
        with lock:
            recs = {b: study.pose(frame, b) for b in bones}
        return {b: r.pose for b, r in recs.items() if r is not None}

    stored_settings = {"predict": predict, "starts": str(options.starts), "tracked": True, **(settings or {})}

    def store(frame: int, result) -> None:
        run.results[frame] = result
        with lock:
            store_result(study, frame, result, who=who, source=source, settings=stored_settings,
                         used_contours=run.used_contours.get(frame, False))
        if on_frame is not None:
            on_frame(frame, result)

    def finish():
        run.seconds = time.perf_counter() - t0
        if flag_sequence:
            run.sequence = sequence_flags(run.results, seed_frames=[f for f in seeds if f in run.results])
            if run.sequence.flags:
                with lock:
                    _store_sequence_flags(study, run, who, source)

    from recon.track import TrackingError

    try:
        track_from_seeds(meshes, views_for, frames, seeds, options=options, fallback=fallback, skip=skip,
                         seed_for=seed_for, on_frame=store, callback=callback, cancel=cancel, predict=predict,
                         spline_seeds=spline_seeds)
    except Cancelled:
        run.cancelled = True
        finish()
        return run
    except TrackingError as exc:
        run.error, run.error_frame = str(exc), exc.frame
        finish()
        files = ", ".join(str(study.frame_path(c, exc.frame)) for c in cams)
        err = StudyError(f"{exc} [{files}]; {len(run.results)} frame(s) finished before it are stored in {study.folder}")
        err.run = run
        raise err from None
    finish()
    return run
