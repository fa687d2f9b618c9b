"""``fluorokin reconstruct``: a patient's femur and tibia from a fluoroscopy sequence (shape + pose).

::

    fluorokin reconstruct STUDY --bones femur,tibia --method kpca|pca|lsd --out DIR
        [--strategy joint|alternate] [--shape-optimiser gn|pattern] [--components K] [--sigma MM]
        [--frames RANGES] [--accept-all] [--shape-frames N] [--seeds N] [--edge-offset-px PX|BONE=PX,...]
        [--edge-offset-model constant|profile] [--progress]

STUDY is a session study (``study.sqlite``; only its ACCEPTED frames feed the
reconstruction, each from its accepted pose) or a ``fluorokin synth`` folder. A synth folder
is imported into ``DIR/study`` with the population-mean models and its first pass stands in
for the analyst (:func:`_seed_and_track`): ``--seeds`` (6) evenly spaced frames get the truth
moved by 2 mm / 2 deg in random directions as ``seed`` poses, each registered with the mean
(biplane: with Zhang's scale factor; the median scale makes the tracked shape), then
:func:`sessions.tracking.track_study` tracks the sequence from them with the tracking preset
(one start, 5 px; spline predictor through the seeds; full-schedule fallback), frames flagged
``pose_jump`` / ``cost_outlier`` / ``not_converged`` are left out and the rest accepted (who:
``fluorokin reconstruct``). ``--accept-all`` makes a session study's frames with a current
(optimised or seed) pose count as accepted too. Single plane (either kind of study): where
the analyst's ``seed`` poses cover accepted frames, the bones' size comes from the ratio of
their distances from the source (:func:`sessions.reconstruction.solve`; one view alone
cannot tell it). ``--shape-frames`` (default 30, 0 = all) caps the frames of the shape stage;
the others are posed afterwards with the final shape. ``--edge-offset-px`` is the images' edge
bias (px inward, one number or ``femur=X,tibia=Y``; :class:`recon.reconstruct.ReconstructionOptions`
``edge_offset_px``): a property of the modality, calibrated by ``fluorokin bench pose`` and, for
Table 1's attenuated synthetic images, by ``fluorokin bench shape`` (1.2-1.3 px; the default 0.5 px
was measured on real implant frames).

Measured first pass (subject 26, 640x480 deep knee bend, before: one seed at frame 0 and
every frame registered with the full multi-start schedule): a 120-frame single-plane
reconstruction took 2667 s (1831 s of it tracking); now 130 s in all, 35 s of it evidence +
seeds + tracking (``fluorokin bench shape``, 2 cores shared with other runs: upper bounds). From seeds the
mean's poses are good in-plane (femur centroid 0.5-4 mm) but sit ~220 mm too deep (the mean
is 21 % larger than that subject); the size step brings the final world placement to 8-20 mm
depth, 0.5-2 mm in-plane.

A SIGTERM stops the command like Ctrl-C (exit 130): the staging folder is removed, nothing of
DIR is written.

Methods: ``pca`` (linear PCA, ``--components`` modes, default 10) and ``kpca`` (Gaussian kernel
PCA, ``--sigma`` mm, default 200, the best width measured on this population; pre-image by
Algorithm 1) run :func:`recon.reconstruct.reconstruct_sequence` over all accepted frames;
``lsd`` is Karade's template deformation (:func:`recon.laplacian.deform_to_contours`) of the
mean to one biplane frame (the accepted frame with the most contour in view): the study's
contours of that frame where drawn, else the registered mean's outline snapped to the image
edges within 3 px. The shape models are trained on the population's documented training
split; a synth folder's own subject is moved out of the training set.

Outputs, all written into a temporary sibling of DIR and renamed into place at the end
(an error leaves no DIR and nothing of an existing one is touched; an existing non-empty DIR
is refused):

* ``DIR/femur.ply``, ``DIR/tibia.ply``: the reconstructed bones in each bone's model frame
  (the study's model frame), for pca/kpca in the SSM's vertex order.
* ``DIR/poses.json`` (per frame and bone the 4x4 model -> camera 1 and the JT_EULER_312 values)
  and ``DIR/poses.tra`` (Autoscoper: one line per frame, 16 values per bone in ``--bones``
  order).
* ``DIR/report.json`` and ``DIR/report.md``: settings, cost history, timings, frames used
  and left out, and, when the truth is known (synth), per bone the surface RMS (eq. 19,
  after rigid superimposition of the corresponding vertices), point-to-surface statistics
  and the mean shape's RMS for comparison.

The meshes are also stored in the session study (``Study.add_shape_result`` with the mesh),
so the viewer can show them.

Measured (see :mod:`recon.reconstruct` and ``fluorokin bench shape``): lsd on one biplane frame
of a 320x240 synthetic study moves the mean femur/tibia *away* from the subject over the whole
bone (eq.-19 RMS 26 -> 62 mm, 23 -> 75 mm; point-to-surface mean 4.0 mm): the deformation only
constrains what both images see and the similarity alignment rescales the unseen shaft; it is
not a whole-bone reconstruction method on these short knee views.

Bad input (exit 2, nothing written): no accepted frames, a bone outside the field of view in
most accepted frames, a study model whose vertex count does not match the shape model.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import sys
import threading
import time
import uuid
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path

import numpy as np

__all__ = ["add_reconstruct_parser", "cmd_reconstruct", "run_reconstruct", "METHODS", "shape_models_for"]

METHODS = ("kpca", "pca", "lsd")
WHO = "fluorokin reconstruct"
#: Seed offset of a synth folder's seed frames (mm, deg, random directions): the analyst's seed stand-in.
SEED_OFFSET = (2.0, 2.0)
#: Seeded frames of a synth folder (evenly spaced, first and last included) and the offsets' random seed.
N_SEEDS = 6
SEED_RNG = 4
#: Tracking flags that keep a synth folder's frame out of the reconstruction.
LEAVE_OUT_FLAGS = ("pose_jump", "cost_outlier", "not_converged")


def add_reconstruct_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "reconstruct", help="reconstruct femur and tibia shape and per-frame poses from a fluoroscopy sequence",
        description="Two-stage shape + pose reconstruction (KPCA paper §2.2) from the accepted frames of a study, "
                    "or Karade's template deformation (lsd) to one biplane frame.")
    p.add_argument("study", help="a study folder (study.sqlite) or a `fluorokin synth` folder")
    p.add_argument("--bones", default="femur,tibia", help="comma-separated bones (default: %(default)s)")
    p.add_argument("--method", choices=METHODS, default="pca", help="shape method (default: %(default)s)")
    p.add_argument("--out", required=True, help="output folder (must not exist or be empty)")
    p.add_argument("--strategy", choices=("joint", "alternate"), default="joint",
                   help="joint shape + pose LM after stage 1 (default), or the paper's alternation")
    p.add_argument("--shape-optimiser", choices=("gn", "pattern"), default="gn",
                   help="stage 2 of --strategy alternate: Gauss-Newton/LM or the paper's pattern search")
    p.add_argument("--components", type=int, default=10, help="shape components per bone (default 10)")
    p.add_argument("--sigma", type=float, default=200.0, help="kpca kernel width, mm (default 200)")
    p.add_argument("--frames", help="frame ranges to use, e.g. 0-59 (default: every accepted frame)")
    p.add_argument("--accept-all", action="store_true",
                   help="session study: frames with a current pose count as accepted")
    p.add_argument("--shape-frames", type=int, default=None,
                   help="most frames in the shape stage, evenly spaced (0: all; default 30); the others are "
                        "posed afterwards with the final shape")
    p.add_argument("--seeds", type=int, default=N_SEEDS,
                   help="synth folder: evenly spaced seeded frames the mean shape is tracked from (default %(default)s)")
    p.add_argument("--edge-offset-px", dest="edge_offset_px", default=None,
                   help="edge-bias correction of the images, px inward: one number or per bone, e.g. "
                        "femur=1.25,tibia=1.25 (a property of the modality: `fluorokin bench pose` / `bench shape` "
                        "calibrate it; default 0.5, measured on real implant frames)")
    p.add_argument("--edge-offset-model", dest="edge_offset_model", choices=("constant", "profile"), default=None,
                   help="the edge offset at every outline point (constant) or the constant plus the per-point "
                        "variation predicted from the bone's thickness along each ray (profile: attenuated bone; "
                        "default: profile, for bone)")
    p.add_argument("--progress", action="store_true", help="print progress on stderr")
    p.set_defaults(func=cmd_reconstruct)


def parse_edge_offset(text: str, bones) -> float | dict:
    """``--edge-offset-px``: ``"1.2"`` (every bone) or ``"femur=1.25,tibia=1.3"`` (every bone of ``bones``)."""
    import math

    def number(v, what):
        try:
            x = float(v)
        except ValueError:
            raise ValueError(f"--edge-offset-px: {what} {v!r} is not a number of pixels") from None
        if not math.isfinite(x):
            raise ValueError(f"--edge-offset-px: {what} must be finite, got {v!r}")
        return x

    text = str(text).strip()
    if "=" not in text:
        return number(text, "offset")
    out = {}
    for part in text.split(","):
        name, eq, value = part.partition("=")
        if not eq or not name.strip():
            raise ValueError(f"--edge-offset-px: expected BONE=PX items separated by commas, got {part!r}")
        out[name.strip()] = number(value.strip(), name.strip())
    missing = [b for b in bones if b not in out]
    if missing:
        raise ValueError(f"--edge-offset-px gives no offset for {', '.join(missing)}")
    return out


class Terminated(KeyboardInterrupt):
    """SIGTERM arrived: ``fluorokin reconstruct`` stops as on Ctrl-C (its clean-up runs; exit 130)."""


@contextmanager
def _sigterm_raises():
    """In the main thread, SIGTERM raises :class:`Terminated` (so the staging folder is removed and the
    study closed, as for Ctrl-C) until the block ends; elsewhere a no-op. Yields a
    :class:`recon.progress.CancelToken` that SIGTERM also sets (an exception raised while Python runs
    a finaliser or a C callback is only printed, so the engine's cancellation stops the run then;
    :class:`~recon.progress.Cancelled` after SIGTERM becomes :class:`Terminated`)."""
    from recon.progress import Cancelled, CancelToken

    token = CancelToken()
    if threading.current_thread() is not threading.main_thread():
        yield token
        return

    def handler(signum, frame):
        token.cancel()
        raise Terminated(f"terminated by signal {signum}")

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield token
    except Cancelled:
        if token.cancelled:
            raise Terminated("terminated by SIGTERM") from None
        raise
    finally:
        signal.signal(signal.SIGTERM, previous)


def cmd_reconstruct(args) -> int:
    bones = [b.strip() for b in str(args.bones).split(",") if b.strip()]
    opts = None
    extra = {}
    if args.shape_frames is not None:
        extra["max_shape_frames"] = args.shape_frames
    if getattr(args, "edge_offset_px", None) is not None:
        extra["edge_offset_px"] = parse_edge_offset(args.edge_offset_px, bones)
    if getattr(args, "edge_offset_model", None) is not None:
        extra["edge_offset_model"] = args.edge_offset_model
    if extra:
        from recon.reconstruct import ReconstructionOptions

        opts = ReconstructionOptions(strategy=args.strategy, shape_optimiser=args.shape_optimiser, **extra)
    with _sigterm_raises() as token:
        report = run_reconstruct(args.study, args.out, bones=bones, method=args.method, strategy=args.strategy,
                                 shape_optimiser=args.shape_optimiser, components=args.components,
                                 sigma_mm=args.sigma, frames=args.frames, accept_all=args.accept_all,
                                 seeds=args.seeds, options=opts, cancel=token,
                                 progress=_stderr_progress if args.progress else None)
    parts = []
    for b in bones:
        ev = report["bones"][b].get("evaluation")
        parts.append(f"{b}" + (f" RMS {ev['rms_mm']:.2f} mm (mean shape {ev['mean_shape_rms_mm']:.2f})" if ev and "rms_mm" in ev else "")
                     + (f", knee region {ev['knee_rms_mm']:.2f} mm" if ev and "knee_rms_mm" in ev else ""))
    print(f"wrote {args.out}: {report['method']} reconstruction of {', '.join(parts)} from {len(report['frames'])} "
          f"frame(s) in {report['timings_s']['total']:.1f} s")
    return 0


def _stderr_progress(p) -> None:
    if not ("frame" in p.stage and "joint" not in p.stage) or p.iteration % 50 == 0:
        print(f"  {p.iteration:5d}  {p.stage[:60]:60s}  cost {p.cost:.5g}", file=sys.stderr)


# ---------------------------------------------------------------------------------------------
# Inputs
# ---------------------------------------------------------------------------------------------
def _check_out(out: Path) -> None:
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ValueError(f"--out {out}: already exists and is not empty (nothing was overwritten; choose a new folder)")


def shape_models_for(populations: dict, bones, method: str, model_meshes: dict, *, components: int = 10,
                     sigma_mm: float = 200.0, exclude_subject=None) -> tuple[dict, dict]:
    """``({bone: recon.reconstruct.ShapeModel}, info)`` trained on the documented split (a synthetic
    subject moved out of training), placed in each bone's model frame (the study's model).
    ``method``: "pca", "kpca" or "template" (the population mean alone, no parameters)."""
    from recon.kpca import KernelPCA
    from recon.mesh import SurfaceMesh
    from recon.reconstruct import (
        coupled_population, kpca_shape_model, model_frame_transform, pca_shape_model, template_model,
    )
    from recon.shape_data import HeldOutSplit, apply_transform, held_out_split, training_set
    from recon.ssm import PCAModel

    models, info = {}, {}
    for b in bones:
        pop, n_out, out_faces = populations[b], None, None
        if b == "tibia" and "fibula" in populations:  # the fibula shows in every image: carry it along
            pop, n_out, out_faces = coupled_population(populations["tibia"], populations["fibula"])
        mesh = model_meshes[b]
        n_bone = pop.n_vertices if n_out is None else n_out
        if mesh.n_vertices != n_bone:
            raise ValueError(f"{b}: the study's model has {mesh.n_vertices} vertices but the {b} shape model has "
                             f"{n_bone}; reconstruct needs the model to be the SSM mesh (ssm:{b}) in its vertex order")
        if method == "template":  # the population mean only (Karade's template), nothing trained
            t = model_frame_transform(pop.mean_vertices[:n_bone], mesh.vertices)
            models[b] = template_model(SurfaceMesh(apply_transform(t, pop.mean_vertices), pop.faces, name=b),
                                       n_output=n_out, output_faces=out_faces)
            info[b] = {"template": "population mean", "population_to_model": t.tolist()}
            continue
        split = held_out_split(pop.n_subjects, exclude=pop.outlier_subjects)
        if exclude_subject is not None and int(exclude_subject) in split.train:
            s = int(exclude_subject)
            split = HeldOutSplit(split.n_subjects, tuple(i for i in split.train if i != s),
                                 tuple(sorted(split.test + (s,))), split.excluded, split.seed)
        ts = training_set(pop, split)
        k = int(components)
        kw = dict(name=b, n_output=n_out, output_faces=out_faces)
        if method == "kpca":
            kp = KernelPCA.fit(ts.shapes, sigma_mm=float(sigma_mm), n_components=k)
            t = model_frame_transform(kp.mean_shape()[:n_bone], mesh.vertices)
            models[b] = kpca_shape_model(kp, ts.faces, to_model=t, **kw)
        else:
            pca = PCAModel.fit(ts.shapes, n_components=k)
            t = model_frame_transform(pca.mean.reshape(-1, 3)[:n_bone], mesh.vertices)
            models[b] = pca_shape_model(pca, ts.faces, to_model=t, **kw)
        info[b] = {"training_subjects": len(split.train), "held_out": list(split.test), "components": k,
                   "population_to_model": t.tolist()}
    return models, info


def _open_study(src: Path, staging: Path):
    """``(study, truth or None, imported)``."""
    from .imports import create_study_from_folder
    from .store import DB_NAME, Study

    if (src / DB_NAME).is_file():
        study = Study.open(src, user=WHO)
        kept = study.folder / "evaluation" / "truth.json"  # a study imported from a synth folder keeps its truth
        return study, (json.loads(kept.read_text()) if kept.is_file() else None), False
    if (src / "truth.json").is_file():
        study = create_study_from_folder(src, staging / "study", user=WHO, models="mean")
        return study, json.loads((src / "truth.json").read_text()), True
    if not src.exists():
        raise ValueError(f"{src}: no such study")
    raise ValueError(f"{src}: not a study (no study.sqlite) and not a `fluorokin synth` folder (no truth.json)")


def _evidence(study, frames) -> dict:
    from recon.camera import rebase_to_first_camera
    from recon.costs import frame_evidence

    names = study.camera_names()
    out = {}
    for f in frames:
        pairs = [study.read_frame_undistorted(c, f) for c in names]
        cams = rebase_to_first_camera([cam for _, cam in pairs]) if len(pairs) > 1 else [pairs[0][1]]
        out[f] = [frame_evidence(img, cam) for (img, _), cam in zip(pairs, cams)]
    return out


def seed_frames(n_frames: int, n_seeds: int = N_SEEDS) -> list[int]:
    """The analyst's seed frames of an ``n_frames`` sequence: ``n_seeds`` evenly spaced, first and last included."""
    n, k = int(n_frames), int(n_seeds)
    if k < 1:
        raise ValueError(f"--seeds must be at least 1, got {n_seeds}")
    if n < 1:
        return []
    return sorted({int(round(x)) for x in np.linspace(0, n - 1, min(k, n))})


def _offset_about(pose, centre, mm: float, deg: float, rng):
    """``pose`` moved by ``mm`` along and turned ``deg`` about two random directions (the rotation about
    ``centre``, model frame)."""
    from recon.pose import Pose
    from scipy.spatial.transform import Rotation

    u, v = rng.normal(size=(2, 3))
    offset = np.eye(4)
    offset[:3, :3] = Rotation.from_rotvec(np.radians(deg) * v / np.linalg.norm(v)).as_matrix()
    offset[:3, 3] = mm * u / np.linalg.norm(u)
    to_c, back = np.eye(4), np.eye(4)
    to_c[:3, 3], back[:3, 3] = -np.asarray(centre, float), np.asarray(centre, float)
    return Pose(pose.matrix @ back @ offset @ to_c)


def _seed_and_track(study, truth, bones, models, progress, cancel, *, n_seeds: int = None, options=None):
    """A synth folder: the analyst's seeds stood in for, the sequence tracked with the mean shape.

    Seeds: :func:`seed_frames` (``n_seeds`` evenly spaced frames), each started from the truth moved by
    SEED_OFFSET (2 mm / 2 deg, random directions, reproducible; stored as the study's ``seed`` poses)
    and registered with the mean shape, full single-frame schedule (single plane: ``starts="auto"``,
    tilts and mirrors; biplane: with Zhang's scale factor, ``fit_scale``). Biplane: the median fitted
    scale per bone gives the start shape (:func:`recon.reconstruct.shape_from_scale` about the model
    origin), the seeds are registered once more with it and it is what is tracked (returned as
    ``z0``); single plane (size invisible): the mean is tracked, ``z0`` is None and the size comes from
    the seeds' depths afterwards (:func:`sessions.reconstruction.size_from_seeds`).
    Tracking: :func:`sessions.tracking.track_study` (the one study tracking path) from those seeds with
    the reconstruction's :meth:`~recon.reconstruct.ReconstructionOptions.tracking_options`, the
    full-schedule fallback and the spline predictor through the seeds. Tracked frames (not the seeds)
    that the tracker or the sequence statistics flag (:data:`LEAVE_OUT_FLAGS`; the sequence flags only
    with :data:`recon.track.MIN_FRAMES_FOR_STATISTICS` frames or more) are not accepted (left out of
    the reconstruction) unless that would leave out more than half of the frames (a
    sequence-wide problem: then all are kept, ``flagged_left_out`` False); every other tracked frame
    is accepted. Returns ``(views, info, z0)``."""
    from recon.costs import model_centre
    from recon.pose import Pose
    from recon.progress import Cancelled
    from recon.register import register_frame
    from recon.reconstruct import ReconstructionOptions, shape_from_scale

    from .tracking import track_study

    options = options or ReconstructionOptions()
    meshes = {b: models[b].template for b in bones}  # with attached bones (the tibia's fibula)
    t0 = time.perf_counter()
    frames = list(range(study.n_frames))
    views = _evidence(study, frames)
    t_evidence = time.perf_counter() - t0
    cams = study.camera_names()
    mm, deg = SEED_OFFSET
    rng = np.random.default_rng(SEED_RNG)
    seeds, analyst = {}, {}
    single = len(views[0]) == 1
    opts = options.stage1_options(True, len(views[0]))
    # single plane: tilted and mirrored starts too (the mean slides far along the depth to fit its size);
    # two views tell the size: Zhang's scale factor
    opts = replace(opts, starts="auto") if single else replace(opts, fit_scale=True)
    for f in seed_frames(len(frames), N_SEEDS if n_seeds is None else n_seeds):
        start = {}
        for b in bones:
            ref = study.pose(f, b, "reference")
            if ref is None:
                raise ValueError(f"{study.folder}: no truth pose of {b} in frame {f} to seed the tracking")
            start[b] = _offset_about(ref.pose, model_centre(meshes[b]), mm, deg, rng)
        res = register_frame(meshes, views[f], start, options=opts, cancel=cancel)
        seeds[f] = res
        analyst[f] = start
    # biplane: the size from the fitted scale factors, and the mean scaled by it is tracked; single
    # plane: the mean is tracked and the size comes later from the depths (reconstruction.size_from_seeds)
    scales, z0, scaled, offsets = {}, None, dict(meshes), {}
    if not single:
        z0 = {}
        for b in bones:
            scales[b] = float(np.median([(r.scales or {}).get(b, 1.0) for r in seeds.values()]))
            # about the model origin (the anatomical origin, near the joint, where the analyst placed it)
            z0[b], offsets[b] = shape_from_scale(models[b], scales[b], centre=np.zeros(3))
            scaled[b] = models[b].mesh(z0[b])
        again = replace(opts, fit_scale=False, depth_search_mm=0.0)
        for f in list(seeds):  # the seeds once more with the scaled shape, from the analyst's pose
            start = {b: Pose.from_rt(p.rotation, p.rotation @ offsets[b] + p.translation_mm)
                     for b, p in analyst[f].items()}
            seeds[f] = register_frame(scaled, views[f], start, options=again, cancel=cancel)
    seeds = {f: {b: r.poses[b] for b in bones} for f, r in seeds.items()}
    for b in bones:  # the analyst's poses are the seeds; tracking starts from them registered
        study.save_poses(b, {f: p[b] for f, p in analyst.items()}, "seed",
                         source="fluorokin reconstruct: truth moved 2 mm / 2 deg (the analyst's seed)", who=WHO)
    t_seeds = time.perf_counter() - t0 - t_evidence
    from recon.track import MIN_FRAMES_FOR_STATISTICS

    from .store import StudyError

    # a frame that cannot be registered (a bone out of view at its start) is left out; tracking goes
    # on around it, the frames finished so far as anchors
    results, review, failed, todo, t_track = {}, {}, [], list(frames), 0.0
    while todo:
        anchors = {**{f: {b: r.poses[b] for b in bones} for f, r in results.items()}, **seeds}
        try:
            run = track_study(study, bones=bones, frames=todo, seeds=anchors, spline_seeds=seeds,
                              predict="spline" if len(seeds) >= 2 else "previous",
                              options=options.tracking_options(), meshes=scaled,
                              evidence=lambda cam, f: (views[f][cams.index(cam)], False), who=WHO,
                              source="fluorokin reconstruct tracking (mean shape scaled to the seeds)",
                              callback=progress, cancel=cancel)
        except StudyError as exc:
            run = getattr(exc, "run", None)
            if run is None or run.error_frame is None:
                raise
            failed.append(run.error_frame)
        results.update(run.results)
        review.update({f: run.review_flags(f) for f in run.results})
        t_track += run.seconds
        if run.cancelled:
            raise Cancelled("reconstruction cancelled while tracking", None)
        todo = [f for f in todo if f not in results and f not in failed]
    leave_out = set(LEAVE_OUT_FLAGS) if len(results) >= MIN_FRAMES_FOR_STATISTICS else {"not_converged"}
    flagged = {f: sorted(set(review[f]) & leave_out) for f in results if f not in seeds}
    flagged = {f: v for f, v in flagged.items() if v}
    good = [f for f in sorted(results) if f not in flagged]
    kept_flagged = len(good) < len(results) / 2  # most frames flagged: a sequence-wide problem, keep them all
    if kept_flagged:
        good = sorted(results)
    if not good:
        raise ValueError(f"{study.folder}: no frame could be tracked (frames {failed[:10]} could not be registered)")
    for b in bones:
        study.accept(good, b, who=WHO)
    info = {"seed_frames": sorted(seeds), "flagged": {str(f): v for f, v in sorted(flagged.items())},
            "flagged_left_out": not kept_flagged, "fitted_scales": scales or None, "not_registered": sorted(failed),
            "seconds": {"evidence": t_evidence, "seeds": t_seeds, "track": t_track}}
    return views, info, z0


def _accepted(study, bones, frames_text, accept_all: bool) -> dict:
    from .store import parse_frame_ranges

    sets = []
    for b in bones:
        acc = set(study.accepted_frames(b))
        if accept_all:
            acc |= {f for f in range(study.n_frames) if study.pose(f, b) is not None}
        sets.append(acc)
    frames = sorted(set.intersection(*sets)) if sets else []
    if frames_text:
        wanted = set(parse_frame_ranges(frames_text, study.n_frames))
        frames = [f for f in frames if f in wanted]
    if not frames:
        raise ValueError(f"{study.folder}: no accepted frames for {' and '.join(bones)}"
                         + (f" in --frames {frames_text}" if frames_text else "")
                         + " (accept frames with `fluorokin session accept`, or pass --accept-all)")
    init = {}
    for f in frames:
        init[f] = {}
        for b in bones:
            rec = study.pose(f, b)
            if rec is None:
                raise ValueError(f"{study.folder}: frame {f} is accepted for {b} but has no pose")
            init[f][b] = rec.pose
    return init


def _field_of_view(meshes, views, init, bones) -> list:
    """Frames where every bone is in view; a bone out of view in most frames is an error.

    ``meshes``: per bone a :class:`recon.mesh.SurfaceMesh` or a :class:`recon.reconstruct.ShapeModel`
    (its mean template)."""
    from recon.costs import BoneState, visible_fraction

    meshes = {b: getattr(m, "template", m) for b, m in meshes.items()}

    out_of_view = {b: [] for b in bones}
    for f, poses in init.items():
        for b in bones:
            seen = max(visible_fraction(meshes[b], BoneState(poses[b]), ev.camera) for ev in views[f])
            if seen < 0.1:
                out_of_view[b].append(f)
    for b, bad in out_of_view.items():
        if len(bad) > len(init) / 2:
            raise ValueError(f"{b} is outside the field of view in {len(bad)} of {len(init)} accepted frames "
                             f"(frames {bad[:10]}{' ...' if len(bad) > 10 else ''}): check the accepted poses and the "
                             "calibration")
    return sorted(f for f in init if not any(f in out_of_view[b] for b in bones))


# ---------------------------------------------------------------------------------------------
# lsd: Karade's template deformation to one biplane frame
# ---------------------------------------------------------------------------------------------
def _snapped_outline(mesh_world, ev, max_px: float = 3.0) -> list:
    """The registered template's outline polylines with each point moved to the nearest image edge
    (sub-pixel) within ``max_px``; points without an edge split the polyline."""
    from recon.laplacian import outline_polylines

    out = []
    h, w = ev.shape
    for line in outline_polylines(mesh_world, ev.camera):
        ij = np.rint(line).astype(int)
        ok = (ij[:, 0] >= 0) & (ij[:, 1] >= 0) & (ij[:, 0] < w) & (ij[:, 1] < h)
        ij = np.clip(ij, 0, [w - 1, h - 1])
        near = ok & (ev.distance_px[ij[:, 1], ij[:, 0]] <= max_px)
        rc = ev.nearest[ij[:, 1], ij[:, 0]]
        k = ev.edge_index[rc[:, 0], rc[:, 1]]
        near &= k >= 0
        snapped = np.where(near[:, None], ev.edge_subpixel_px[np.maximum(k, 0)], line)
        breaks = np.flatnonzero(np.diff(near.astype(np.int8)) != 0) + 1
        for piece, good in zip(np.split(snapped, breaks), np.split(near, breaks)):
            if good[0] and len(piece) >= 5:
                out.append(piece)
    return out


def _lsd(study, bones, models, views, init):
    templates = {b: models[b].template for b in bones}
    from recon.laplacian import deform_to_contours
    from recon.costs import BoneState, visible_fraction

    if len(study.camera_names()) != 2:
        raise ValueError(f"{study.folder}: --method lsd needs a biplane study (Karade's biplane contours); it has "
                         f"{len(study.camera_names())} camera(s)")
    meshes, poses, used = {}, {}, {}
    for b in bones:
        frame = max(init, key=lambda f: min(visible_fraction(templates[b], BoneState(init[f][b]), ev.camera)
                                            for ev in views[f]))
        pose = init[frame][b]
        world = templates[b].with_vertices(pose.apply(templates[b].vertices))
        contours = []
        for cam_name, ev in zip(study.camera_names(), views[frame]):
            drawn = study.contour(frame, cam_name, b)
            lines = [np.asarray(x, float) for x in drawn] if drawn else _snapped_outline(world, ev)
            if not lines:
                raise ValueError(f"frame {frame} {cam_name}: no contour of {b} (draw one in the viewer)")
            contours.append(lines)
        res = deform_to_contours(world, [ev.camera for ev in views[frame]], contours, correspondence="closest")
        inv = np.linalg.inv(pose.matrix)
        meshes[b] = models[b].bone_mesh(res.mesh.vertices @ inv[:3, :3].T + inv[:3, 3])
        used[b] = frame
    for f in init:
        poses[f] = dict(init[f])
    return meshes, poses, used


# ---------------------------------------------------------------------------------------------
# The command
# ---------------------------------------------------------------------------------------------
def _evaluation(rec_vertices, true_mesh, mean_vertices, bone: str) -> dict:
    from recon.shape_data import apply_transform, similarity_transform
    from recon.shape_metrics import KNEE_END, PAPER_KNEE_EXTENT_MM, knee_region_rms, p2s_stats, superimposed_rms

    t = true_mesh.vertices
    if len(rec_vertices) != len(t):
        return {"note": f"true mesh has {len(t)} vertices, the reconstruction {len(rec_vertices)}"}
    aligned = apply_transform(similarity_transform(rec_vertices, t), rec_vertices)
    p2s = p2s_stats(aligned, t, true_mesh.faces)
    size = (lambda v: float(np.sqrt(np.mean(np.sum((v - v.mean(axis=0)) ** 2, axis=1)))))
    out = {"rms_mm": superimposed_rms(rec_vertices, t), "mean_shape_rms_mm": superimposed_rms(mean_vertices, t),
           "size_ratio": size(np.asarray(rec_vertices, float)) / size(np.asarray(t, float)),
           "p2s_mm": {k: float(v) for k, v in p2s.items() if np.isscalar(v)},
           "note": "eq. 19 over corresponding vertices after rigid superimposition (size kept); size_ratio: centroid "
                   "size (RMS distance of the vertices from their centroid) of the reconstruction over the truth's"}
    if bone in KNEE_END:  # the KPCA paper's region: its CT covered 120 mm either side of the joint
        out["knee_rms_mm"], n = knee_region_rms(rec_vertices, t, bone)
        out["knee_mean_shape_rms_mm"], _ = knee_region_rms(mean_vertices, t, bone)
        out["knee_region"] = {"extent_mm": PAPER_KNEE_EXTENT_MM, "joint_end": KNEE_END[bone], "n_vertices": n,
                              "note": "eq. 19 over the true bone's vertices within 120 mm of the joint along its "
                                      "long axis (the paper's CT range: distal femur, proximal tibia), after rigid "
                                      "superimposition of those vertices (size kept)"}
    return out


def _pose_error_summary(study, poses, bones, vertices) -> dict:
    """Per bone and frame, the placed bone against the truth: ``world_rms_mm`` (eq. 19 without any
    superimposition: the estimated shape at the estimated pose against the true mesh at the true
    pose, corresponding vertices), the bone centroid's in-plane and depth offsets (camera 1) and the
    rotation error; median / max over the frames and the per-frame values. ``vertices``: per bone
    the estimated model-frame vertices (the bone alone)."""
    from recon.accuracy import FLUOROSCOPIC_FROM_CAMERA, pose_errors

    from .models import load_mesh

    out = {}
    keys = ("world_rms_mm", "inplane_mm", "depth_mm", "rotation_deg")
    for b in bones:
        tm = study.folder / "evaluation" / f"{b}_true.ply"
        if not tm.is_file():
            continue
        true_v = load_mesh(tm).vertices
        est_v = np.asarray(vertices[b], float)
        if len(est_v) != len(true_v):
            continue
        rows = {}
        for f in sorted(poses):
            ref = study.pose(f, b, "reference")
            if ref is None or b not in poses[f]:
                continue
            e, t = poses[f][b].apply(est_v), ref.pose.apply(true_v)
            d = FLUOROSCOPIC_FROM_CAMERA @ (e.mean(axis=0) - t.mean(axis=0))
            rot = float(np.linalg.norm(pose_errors(poses[f][b], ref.pose)[3:]))
            rows[f] = (float(np.sqrt(np.mean(np.sum((e - t) ** 2, axis=1)))), float(np.hypot(d[0], d[1])),
                       float(abs(d[2])), rot)
        if not rows:
            continue
        arr = np.array(list(rows.values()))
        out[b] = {"frames": len(rows),
                  **{f"{k}_median": float(np.median(arr[:, j])) for j, k in enumerate(keys)},
                  **{f"{k}_max": float(arr[:, j].max()) for j, k in enumerate(keys)},
                  "per_frame": {str(f): [round(v, 3) for v in r] for f, r in rows.items()}}
    return out


def run_reconstruct(study_path, out, *, bones=("femur", "tibia"), method: str = "pca", strategy: str = "joint",
                    shape_optimiser: str = "gn", components: int = 10, sigma_mm: float = 200.0, frames=None,
                    accept_all: bool = False, progress=None, cancel=None, populations=None, options=None,
                    seeds: int = N_SEEDS) -> dict:
    """Run the command; returns the report (also written to ``out/report.json``). ``seeds``: seeded
    frames of a synth folder (:func:`seed_frames`)."""
    from recon.reconstruct import ReconstructionOptions

    from .models import load_mesh, save_mesh
    from .reconstruction import solve
    from .tracking import study_seeds
    from .pose_files import write_tra

    t_start = time.perf_counter()
    bones = list(bones)
    if method not in METHODS:
        raise ValueError(f"--method must be one of {', '.join(METHODS)}, got {method!r}")
    if not bones or len(bones) > 2 or len(set(bones)) != len(bones):
        raise ValueError(f"--bones: one or two different bones, got {','.join(bones) or 'none'}")
    src, out = Path(study_path), Path(out)
    _check_out(out)
    staging = out.parent / f".{out.name}.tmp-{uuid.uuid4().hex[:8]}"
    staging.mkdir(parents=True)
    study = None
    try:
        study, truth, imported = _open_study(src, staging)
        for b in bones:
            if b not in study.bones():
                raise ValueError(f"{src}: no model for bone {b!r} (bones: {', '.join(study.bones())})")
        model_meshes = {b: study.load_model_mesh(b) for b in bones}
        if populations is None:
            from .population import load_population

            populations = load_population(bones=tuple(bones) + (("fibula",) if "tibia" in bones else ()),
                                          side=study.side)
        subject = truth.get("subject") if truth else None

        def build(kind):
            return shape_models_for(populations, bones, kind, model_meshes, components=components, sigma_mm=sigma_mm,
                                    exclude_subject=subject if isinstance(subject, int) else None)

        # cheap checks first: the vertex counts, then (session study) the accepted frames and the view
        build("template")
        opts = options or ReconstructionOptions(strategy=strategy, shape_optimiser=shape_optimiser)
        t_track = time.perf_counter()
        views = None
        models = None
        tracking = z_tracked = None
        if imported:
            models, model_info = build("template" if method == "lsd" else method)
            views, tracking, z_tracked = _seed_and_track(study, truth, bones, models, progress, cancel, n_seeds=seeds,
                                                         options=opts)
        t_track = time.perf_counter() - t_track
        init = _accepted(study, bones, frames, accept_all)
        if views is None:
            views = _evidence(study, sorted(init))
        used = _field_of_view(model_meshes, views, init, bones)
        out_of_view = sorted(set(init) - set(used))
        init = {f: init[f] for f in used}
        if models is None:
            models, model_info = build("template" if method == "lsd" else method)
        templates = {b: models[b].template for b in bones}  # with attached bones (the tibia's fibula)
        first_pass = {f: dict(p) for f, p in init.items()}
        seeds_of_analyst = study_seeds(study, bones, "seed")
        z0 = z_tracked if method != "lsd" else None  # biplane synth: tracked with the mean scaled to the seeds
        first_shape = {b: models[b].vertices(z_tracked[b] if z_tracked else np.zeros(models[b].n_params))
                       [:models[b].n_bone_vertices] for b in bones}
        left_out, history, timings = [], [], {}
        size, start, unposed = None, init, []
        if method == "lsd":
            meshes, poses, lsd_frames = _lsd(study, bones, models, views, init)
            z = {}
            shape_frames = sorted(lsd_frames.values())
            timings = {"lsd": time.perf_counter() - t_start}
        else:
            res, size, start = solve(seeds_of_analyst, bones, models, views, init, options=opts, callback=progress,
                                     cancel=cancel, stage1=not imported, z0=z0)
            meshes, poses, z = res.meshes, res.poses, res.z
            left_out, history, timings = res.left_out, res.history, res.timings
            shape_frames = res.shape_frames
            unposed = res.unposed
            lsd_frames = None
        timings = {**timings, "tracking": t_track}

        # -- outputs into the staging folder --------------------------------------------------
        report = {"study": str(src), "method": method, "bones": {}, "frames": sorted(poses),
                  "frames_left_out": left_out, "frames_out_of_view": out_of_view, "views": len(study.camera_names()),
                  "strategy": strategy if method != "lsd" else None,
                  "imported_synthetic": bool(imported), "history": history, "shape_frames": shape_frames,
                  "edge_offset_px": opts.edge_offset_px,
                  "edge_offset_model": opts.edge_offset_model,
                  "frames_not_reposed": unposed}
        if tracking is not None:
            report["tracking"] = tracking
        if size is not None:
            report["size_from_seeds"] = size
        if truth is not None:
            nb = {b: models[b].n_bone_vertices for b in bones}
            report["pose_errors"] = {
                "first_pass": _pose_error_summary(study, first_pass, bones, first_shape),
                "final": _pose_error_summary(study, poses, bones, {b: meshes[b].vertices for b in bones}),
                **({"scaled_start": _pose_error_summary(study, start, bones,
                                                        {b: models[b].vertices(np.array(size["bones"][b]["z0"]))[:nb[b]]
                                                         for b in bones})}
                   if size is not None else {}),
                "note": "first pass: the mean shape at the tracked poses; final: the reconstructed shape at its poses; "
                        "against the true mesh at the true pose: world RMS over corresponding vertices, the centroid's "
                        "in-plane |x, y| and depth |z| offsets (camera 1) and the rotation error"}
        for b in bones:
            save_mesh(staging / f"{b}.ply", meshes[b])
            entry = {"file": f"{b}.ply", "n_vertices": int(meshes[b].n_vertices), "model": model_info[b]}
            if b in z:
                entry["z"] = [float(v) for v in z[b]]
                entry["coefficients"] = [float(v) for v in models[b].coefficients(z[b])]
            if lsd_frames:
                entry["lsd_frame"] = int(lsd_frames[b])
            if truth is not None:
                tm = study.folder / "evaluation" / f"{b}_true.ply"
                if tm.is_file():
                    entry["evaluation"] = _evaluation(meshes[b].vertices, load_mesh(tm),
                                                      templates[b].vertices[: models[b].n_bone_vertices], b)
            report["bones"][b] = entry
        pose_json = {}
        for f in sorted(poses):
            pose_json[str(f)] = {b: {"matrix": poses[f][b].matrix.tolist(),
                                     "pose_jt_euler312": [float(v) for v in poses[f][b].as_jt_euler312()]}
                                 for b in bones}
        (staging / "poses.json").write_text(json.dumps(
            {"convention": "model -> camera 1 (4x4, mm); JT_EULER_312 x,y,z (mm), z_rot,x_rot,y_rot (deg)",
             "bones": bones, "frames": pose_json}, indent=1))
        n = study.n_frames
        write_tra(staging / "poses.tra", [[poses[f][b] if f in poses else None for b in bones] for f in range(n)])
        # -- the study keeps the meshes (a session study: only now that everything worked) ----
        for b in bones:
            params = models[b].coefficients(z[b]) if b in z else []
            study.add_shape_result(b, method, params, mesh=meshes[b], frames=sorted(poses), who=WHO,
                                   settings={"strategy": strategy, "components": components,
                                             "sigma_mm": sigma_mm if method == "kpca" else None})
        report["timings_s"] = {**{k: float(v) for k, v in timings.items()}, "total": time.perf_counter() - t_start}
        (staging / "report.json").write_text(json.dumps(report, indent=1))
        (staging / "report.md").write_text(_markdown(report))
        study.close()
        study = None
        if out.exists():
            out.rmdir()  # empty (checked above)
        os.replace(staging, out)
        return report
    finally:
        if study is not None:
            study.close()
        if staging.exists():
            shutil.rmtree(staging, ignore_errors=True)


def _markdown(report: dict) -> str:
    lines = [f"# fluorokin reconstruct: {report['method']}", "",
             f"study `{report['study']}`, {report['views']} view(s), {len(report['frames'])} frame(s)"
             + (f", left out {report['frames_left_out']}" if report["frames_left_out"] else ""), "",
             "| bone | vertices | RMS mm (eq. 19) | mean shape RMS mm | knee region RMS mm (paper's ±120 mm) | "
             "p2s mean mm |", "|---|---|---|---|---|---|"]
    for b, e in report["bones"].items():
        ev = e.get("evaluation") or {}
        f = (lambda v: f"{v:.2f}" if isinstance(v, (int, float)) else "-")
        lines.append(f"| {b} | {e['n_vertices']} | {f(ev.get('rms_mm'))} | {f(ev.get('mean_shape_rms_mm'))} | "
                     f"{f(ev.get('knee_rms_mm'))} | {f((ev.get('p2s_mm') or {}).get('mean'))} |")
    pe = report.get("pose_errors")
    if pe:
        lines += ["", "| placed bone vs truth | bone | world RMS mm median / max | centroid in-plane mm median / max | "
                      "depth mm median / max | rotation deg median / max |", "|---|---|---|---|---|---|"]
        for stage in ("first_pass", "scaled_start", "final"):
            for b, e in pe.get(stage, {}).items():
                lines.append(f"| {stage.replace('_', ' ')} | {b} | {e['world_rms_mm_median']:.2f} / {e['world_rms_mm_max']:.2f} | "
                             f"{e['inplane_mm_median']:.2f} / {e['inplane_mm_max']:.2f} | "
                             f"{e['depth_mm_median']:.2f} / {e['depth_mm_max']:.2f} | "
                             f"{e['rotation_deg_median']:.2f} / {e['rotation_deg_max']:.2f} |")
    tr = report.get("tracking")
    if tr:
        lines += ["", f"tracking: seeds {tr['seed_frames']}, flagged and left out: "
                      + (", ".join(f"{f} ({'/'.join(v)})" for f, v in tr["flagged"].items()) or "none")]
    lines += ["", "timings (s): " + ", ".join(f"{k} {v:.1f}" for k, v in report["timings_s"].items()), ""]
    return "\n".join(lines)
