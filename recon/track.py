"""Sequence tracking: single-frame registration repeated along the frames, each started from a prediction.

Plain functions over poses and callables; no files (the study-side glue is
:func:`sessions.tracking.track_study`).

One chain: :func:`track_sequence`
---------------------------------
:func:`track_sequence` walks ``frames`` in the order given (forward or backward from a start
frame). The first frame starts from ``init``; every later frame starts from a prediction
(``predict``):

``"previous"``
    the previous frame's result (the safe predictor at fluoroscopy frame rates);
``"velocity"``
    linear extrapolation: that result moved once more by the last frame-to-frame motion (the
    rotation about the bone's centroid repeated, the centroid moved on in a straight line;
    follows fast smooth motion such as a sparsely sampled deep knee bend, overshoots by
    one step at turning points; only across consecutive frames, else "previous");
``"spline"``
    spline through the seeds: for frames between the first and the last seeded frame, a
    cubic spline over frame number through the seed poses (:class:`SeedSpline`: the bone
    centroid's position componentwise by :class:`scipy.interpolate.CubicSpline`, the
    rotation by :class:`scipy.spatial.transform.RotationSpline`); outside that span, the
    previous result. Needs at least two seeded frames.

``init_frame`` says which frame ``init`` belongs to: ``None`` (default) means the frame just
before ``frames[0]`` in the walking direction (the viewer tracks forward from the shown
frame's pose); ``frames[0]`` means ``init`` is a seed of the first frame itself (it is then
only that frame's initial guess, not a motion sample for ``"velocity"``).

Each frame is registered by ``register`` -- by default :func:`recon.register.register_frame`
with ``options`` -- so tracking reports progress and honours cancellation exactly like one
frame does (:mod:`recon.progress`): the callback sees every iteration of every frame, with
the stage prefixed by ``"frame F (k/n)"``; a set cancel token stops within one iteration and
raises :class:`~recon.progress.Cancelled` whose ``partial`` is the dict of frames finished
so far. When ``fallback`` options are given and a frame's result is flagged
``not_converged`` or ``poor_fit``, the frame is registered again from the same start with
``fallback`` and the lower cost kept (:func:`tracking_options` is a quick schedule for
neighbour starts; the fallback is the full single-frame schedule).

A frame that cannot be registered at all (``register`` raises ``ValueError``: an image with
no usable edges, a model entirely outside the view at its start) raises
:class:`TrackingError` naming the frame, with the frames finished so far in ``partial``.

``seed_for(frame)`` may return a pose dict to use instead of the prediction (for frames the
analyst has accepted or seeded: tracking then carries on from the analyst's pose), or
``None``. ``skip(frame)`` may return True for frames that must not be re-registered
(accepted frames): their ``seed_for`` pose is passed on unchanged. ``on_frame(frame,
result)`` is called after each frame (store the result there, so a cancelled run keeps
what it finished).

Several seeds: :func:`track_from_seeds`
---------------------------------------
Every frame is tracked from its nearest seeded frame (ties go to the earlier seed, i.e. are
tracked forward): from each seed, the seed frame itself first (its seed pose is its initial
guess), then forward to the midpoint towards the next seed and backward to the midpoint
towards the previous one (:func:`plan_chains`). A seed outside ``frames`` is an anchor:
the frames next to it start from its pose but it is not re-registered (re-registering a
frame range from the poses around it).

Sequence flags: :func:`sequence_flags`
--------------------------------------
Frames are flagged for review (robust statistics: residuals from the running median of
``window`` = :data:`OUTLIER_WINDOW` (9) frames, their MAD scaled by 1.4826 to a normal sigma,
threshold ``running median + k * sigma`` with ``k`` = :data:`SEQUENCE_FLAG_K` (4) and at least
``ratio`` = 1.5 times the running median, so that a slow trend along the sequence is not an
outlier; only with at least :data:`MIN_FRAMES_FOR_STATISTICS` (5) frames):

``cost_outlier``
    the final cost is an outlier; or it exceeds :data:`SEED_COST_RATIO` (4) times the
    largest cost of the frames registered from a seed (catches a sequence that went wrong
    as a whole, which a running median cannot);
``uncertainty_outlier``
    some bone's 1-sigma in some JointTrack DOF (``std_jts``) is an outlier among that
    bone's and DOF's values;
``pose_jump``
    a bone's pose deviates from the interpolation of its two neighbours (slerp of the
    rotation, linear centroid position; at an end of the sequence, the ``"velocity"`` extrapolation
    of the two frames next to it, with twice the thresholds) by more than ``jump_mm``
    (default :data:`JUMP_MM` = 3 mm, centroid position) or ``jump_deg`` (:data:`JUMP_DEG` =
    3 deg), and by more than the robust threshold of those deviations over the sequence
    (smooth fast motion has large but similar deviations everywhere; a jump stands out). A
    jump at frame f moves the interpolations of f-1 and f+1 by half as much: only the
    largest deviation of three neighbours is flagged.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation, RotationSpline

from .pose import Pose, interpolate_poses, pose_distance
from .progress import Cancelled, CancelToken, Progress, ProgressCallback, check_cancelled

__all__ = [
    "track_sequence", "track_from_seeds", "plan_chains", "tracking_options", "fallback_options", "SeedSpline",
    "TrackingError", "sequence_flags", "SequenceFlags", "PREDICTORS", "SEQUENCE_FLAG_K", "JUMP_MM", "JUMP_DEG",
    "MIN_FRAMES_FOR_STATISTICS", "RETRY_FLAGS", "OUTLIER_WINDOW", "SEED_COST_RATIO",
]

PREDICTORS = ("previous", "velocity", "spline")
#: Robust outlier threshold: median + k * 1.4826 * MAD.
SEQUENCE_FLAG_K = 4.0
#: ... and at least this many times the median (costs and sigmas are positive and skewed).
SEQUENCE_FLAG_RATIO = 1.5
#: A frame whose cost exceeds this many times the largest cost of the frames registered from a seed is flagged.
SEED_COST_RATIO = 4.0
#: Cost and uncertainty outliers are judged against the running median of this many frames.
OUTLIER_WINDOW = 9
#: Pose-jump floors: centroid deviation from the neighbours' interpolation (mm) and rotation (deg).
JUMP_MM = 3.0
JUMP_DEG = 3.0
#: Fewer tracked frames than this: no statistics (cost / uncertainty outliers); jumps use the floors only.
MIN_FRAMES_FOR_STATISTICS = 5
#: Engine flags that make :func:`track_sequence` retry a frame with the fallback options.
RETRY_FLAGS = ("not_converged", "poor_fit")


class TrackingError(ValueError):
    """A frame that could not be registered; ``frame`` names it, ``partial`` holds the frames finished."""

    def __init__(self, message: str, frame: int, partial: dict | None = None):
        super().__init__(message)
        self.frame = int(frame)
        self.partial = dict(partial or {})


# ---------------------------------------------------------------------------------------------
# Options
# ---------------------------------------------------------------------------------------------
def tracking_options(**overrides):
    """The :class:`recon.register.RegistrationOptions` for a frame started from its neighbour's pose.

    The neighbour's pose is within a few pixels of the answer at fluoroscopy frame rates, so
    one start (``starts="single"``: no tilts, no mirrors) and only the final truncation stage
    (5 px, after the in-plane first stage) suffice. Measured on a 120-frame single-plane deep
    knee bend (``fluorokin synth --subject 3 --frames 120``, femur + tibia jointly, seeded at
    frame 60 from the truth): the same accuracy as the (10, 5) px schedule (in-plane error
    <= 0.7 mm, rotations median 0.9 / 1.3 deg, max 1.5 / 2.6 deg) in 80 % of its CPU time;
    dropping the in-plane stage as well is faster still but loses the tibia's rotation
    (max 3.3 deg) and flags five frames. No single-plane depth search (the neighbour's depth is
    the best guess there is, and the search costs ~40 evaluations per bone) and no ``image``
    term (it guards wide starts against shrinking onto inner edges, at 2-3x the time; a
    neighbour's pose is not a wide start). Frames whose result is flagged not_converged or
    poor_fit are retried with :func:`fallback_options` by :func:`track_sequence`.
    ``overrides`` replace any field (e.g. ``method="pattern"``, ``starts="auto"``).
    """
    from .register import RegistrationOptions

    base = dict(starts="single", truncations_px=(5.0,), single_depth_search=False, image_term="off")
    base.update(overrides)
    return RegistrationOptions(**base)


def fallback_options(options):
    """The full single-frame schedule (default truncations) with the other settings of ``options``."""
    return replace(options, truncations_px=None)


# ---------------------------------------------------------------------------------------------
# Predictors
# ---------------------------------------------------------------------------------------------
def _centre_of(meshes, name) -> np.ndarray:
    mesh = meshes.get(name) if isinstance(meshes, Mapping) else None
    if mesh is None or not hasattr(mesh, "vertices"):
        return np.zeros(3)
    from .costs import model_centre

    return np.asarray(model_centre(mesh), float)


class SeedSpline:
    """Cubic spline through seed poses over frame number, per bone.

    ``seeds``: ``{frame: {bone: Pose}}`` (at least two frames); ``centres``: per bone the model
    point whose world position is splined (the centroid; default the model origin). The
    rotation follows :class:`scipy.spatial.transform.RotationSpline` (C2, through the seed
    rotations), the centre position a natural :class:`scipy.interpolate.CubicSpline`
    componentwise (straight lines for two seeds). ``spline(frame)`` gives ``{bone: Pose}``
    for frames within ``[first, last]`` seed frame and ``None`` outside (no extrapolation).
    Bones missing from some seeds are splined through the seeds that have them (two needed).
    """

    def __init__(self, seeds: Mapping[int, Mapping[str, Pose]], centres: Mapping[str, np.ndarray] | None = None):
        frames = sorted(int(f) for f in seeds)
        if len(frames) < 2:
            raise ValueError(f"a spline through the seeds needs at least two seeded frames, got {len(frames)}"
                             + (f" (frame {frames[0]})" if frames else ""))
        self.frames = frames
        self.first, self.last = frames[0], frames[-1]
        bones = sorted({b for f in frames for b in seeds[f]})
        self._splines = {}
        for b in bones:
            have = [f for f in frames if b in seeds[f]]
            if len(have) < 2:
                continue
            c = np.zeros(3) if centres is None or b not in centres else np.asarray(centres[b], float)
            poses = [seeds[f][b] if isinstance(seeds[f][b], Pose) else Pose(seeds[f][b]) for f in have]
            rot = Rotation.from_matrix(np.stack([p.rotation for p in poses]))
            pos = np.stack([p.apply(c[None])[0] for p in poses])
            t = np.asarray(have, float)
            self._splines[b] = (t[0], t[-1], RotationSpline(t, rot),
                                CubicSpline(t, pos, axis=0, bc_type="natural"), c)

    def __call__(self, frame: int) -> dict[str, Pose] | None:
        out = {}
        for b, (lo, hi, rs, ps, c) in self._splines.items():
            if lo <= frame <= hi:
                r = rs([float(frame)]).as_matrix()[0]
                out[b] = Pose.from_rt(r, ps(float(frame)) - r @ c)
        return out or None


def _velocity(last: Pose, before: Pose, centre=None) -> Pose:
    """Constant velocity: the last frame-to-frame rotation applied once more (world frame), and the
    ``centre`` point (model frame; the centroid) moved on along a straight line."""
    c = np.zeros(3) if centre is None else np.asarray(centre, float)
    r = last.rotation @ before.rotation.T @ last.rotation
    pos = 2.0 * last.apply(c[None])[0] - before.apply(c[None])[0]
    return Pose.from_rt(r, pos - r @ c)


# ---------------------------------------------------------------------------------------------
# One chain
# ---------------------------------------------------------------------------------------------
def track_sequence(
    meshes: Mapping,
    views_for: Callable[[int], list],
    frames: Iterable[int],
    init: Mapping[str, Pose],
    *,
    options=None,
    fallback=None,
    register: Callable | None = None,
    seed_for: Callable[[int], Mapping[str, Pose] | None] | None = None,
    skip: Callable[[int], bool] | None = None,
    on_frame: Callable[[int, object], None] | None = None,
    callback: ProgressCallback | None = None,
    cancel: CancelToken | None = None,
    predict: str = "previous",
    seeds: Mapping[int, Mapping[str, Pose]] | None = None,
    init_frame: int | None = None,
    _iteration_base: list | None = None,
) -> dict:
    """Register ``frames`` one after another; returns ``{frame: RegistrationResult}``.

    ``views_for(frame)`` gives the frame's evidence (one :class:`recon.costs.FrameEvidence`
    per camera). Skipped frames are not in the returned dict. ``seeds`` (``{frame: {bone:
    Pose}}``) feed the ``"spline"`` predictor. See the module notes.
    """
    if register is None:
        from .register import register_frame as register
    if predict not in PREDICTORS:
        raise ValueError(f"predict must be one of {', '.join(PREDICTORS)}, got {predict!r}")
    spline = None
    if predict == "spline":
        if not seeds or len(seeds) < 2:
            raise ValueError("predict='spline' needs at least two seeded frames "
                             f"(got {len(seeds or {})}); use 'previous' or 'velocity' with one seed")
        spline = SeedSpline(seeds, {n: _centre_of(meshes, n) for n in init})
    frames = [int(f) for f in frames]
    results: dict = {}
    current = {name: (p if isinstance(p, Pose) else Pose(p)) for name, p in init.items()}
    centres = {n: _centre_of(meshes, n) for n in current}
    # motion samples for "velocity": (frame number or None, poses)
    history: list[tuple[int | None, dict]] = []
    if init_frame is None or not frames or int(init_frame) != frames[0]:
        history.append((None if init_frame is None else int(init_frame), dict(current)))
    base = _iteration_base if _iteration_base is not None else [0]
    for k, frame in enumerate(frames):
        check_cancelled(cancel, dict(results))
        seeded = seed_for(frame) if seed_for is not None else None
        start = dict(current)
        if seeded:
            current = {**current, **{n: p for n, p in seeded.items() if n in current}}
            start = dict(current)
            history = []
        elif predict == "velocity" and len(history) >= 2:
            (f1, p1), (f0, p0) = history[-1], history[-2]
            consecutive = f1 is not None and abs(frame - f1) == 1 and (f0 is None or abs(f1 - f0) == 1)
            if consecutive:
                start = {n: _velocity(p1[n], p0[n], centres[n]) if n in p0 and n in p1 else current[n]
                         for n in current}
        elif spline is not None:
            guess = spline(frame)
            if guess:
                start = {**start, **{n: p for n, p in guess.items() if n in start}}
        if skip is not None and skip(frame):
            history.append((frame, dict(current)))
            continue
        label = f"frame {frame} ({k + 1}/{len(frames)})"

        def relay(progress: Progress, _label=label) -> None:
            if callback is not None:
                callback(replace(progress, iteration=base[0] + progress.iteration,
                                 stage=f"{_label} {progress.stage}".strip()))

        try:
            views = views_for(frame)
            result = register(meshes, views, start, options=options, callback=relay, cancel=cancel)
            base[0] += int(getattr(result, "iterations", 0))
            if fallback is not None and set(RETRY_FLAGS) & set(getattr(result, "flags", ())):
                retry = register(meshes, views, start, options=fallback, callback=relay, cancel=cancel)
                base[0] += int(getattr(retry, "iterations", 0))
                if retry.cost <= result.cost:
                    retry.iterations = int(retry.iterations) + int(getattr(result, "iterations", 0))
                    result = retry
        except Cancelled:
            raise Cancelled("tracking cancelled", dict(results)) from None
        except TrackingError:
            raise
        except ValueError as exc:
            raise TrackingError(f"frame {frame}: {exc}", frame, results) from exc
        results[frame] = result
        current = {n: result.poses[n] for n in current if n in result.poses}
        history.append((frame, dict(current)))
        if on_frame is not None:
            on_frame(frame, result)
    return results


# ---------------------------------------------------------------------------------------------
# Several seeds
# ---------------------------------------------------------------------------------------------
def plan_chains(frames: Iterable[int], seed_frames: Iterable[int]) -> list[tuple[int, list[int], list[int]]]:
    """Split ``frames`` among the seeds: ``[(seed, forward, backward)]`` in seed order.

    Each frame goes to its nearest seed (ties to the earlier one). ``forward`` is the seed frame
    (when it is one of ``frames``) then its later frames in increasing order; ``backward`` its
    earlier frames in decreasing order. Seeds that own no frames are left out.
    """
    frames = sorted({int(f) for f in frames})
    seeds = sorted({int(s) for s in seed_frames})
    if not seeds:
        raise ValueError("tracking needs at least one seeded frame")
    owned: dict[int, list[int]] = {s: [] for s in seeds}
    arr = np.asarray(seeds)
    for f in frames:
        d = np.abs(arr - f)
        owned[int(arr[int(np.argmin(d))])].append(f)   # argmin: first (earlier) seed on ties
    out = []
    for s in seeds:
        mine = owned[s]
        if not mine:
            continue
        forward = [f for f in mine if f >= s]
        backward = sorted((f for f in mine if f < s), reverse=True)
        out.append((s, forward, backward))
    return out


def track_from_seeds(
    meshes: Mapping,
    views_for: Callable[[int], list],
    frames: Iterable[int],
    seeds: Mapping[int, Mapping[str, Pose]],
    *,
    options=None,
    fallback=None,
    register: Callable | None = None,
    seed_for: Callable[[int], Mapping[str, Pose] | None] | None = None,
    skip: Callable[[int], bool] | None = None,
    on_frame: Callable[[int, object], None] | None = None,
    callback: ProgressCallback | None = None,
    cancel: CancelToken | None = None,
    predict: str = "previous",
    spline_seeds: Mapping[int, Mapping[str, Pose]] | None = None,
) -> dict:
    """Track ``frames`` forward and backward from every seeded frame; returns ``{frame: result}``.

    ``seeds``: ``{frame: {bone: Pose}}`` with a pose for every bone of ``meshes``. See the module
    notes (:func:`plan_chains`) for which frame is tracked from which seed; the other
    arguments are those of :func:`track_sequence`. Cancellation and :class:`TrackingError`
    carry every frame finished so far (all chains) in ``partial``. ``spline_seeds`` are the poses
    the ``"spline"`` predictor runs through (default: ``seeds``).
    """
    names = list(meshes)
    seeds = {int(f): dict(p) for f, p in seeds.items()}
    for f, poses in seeds.items():
        missing = [n for n in names if n not in poses]
        if missing:
            raise ValueError(f"seed of frame {f} has no pose for {', '.join(missing)}")
    if predict not in PREDICTORS:
        raise ValueError(f"predict must be one of {', '.join(PREDICTORS)}, got {predict!r}")
    through = seeds if spline_seeds is None else {int(f): dict(p) for f, p in spline_seeds.items()}
    if predict == "spline" and len(through) < 2:
        raise ValueError(f"predict 'spline' needs at least two seeded frames, got {len(through)}; "
                         "use previous or velocity")
    frames = sorted({int(f) for f in frames})
    results: dict = {}
    base = [0]
    common = dict(options=options, fallback=fallback, register=register, seed_for=seed_for, skip=skip,
                  on_frame=on_frame, callback=callback, cancel=cancel, predict=predict,
                  seeds=through if predict == "spline" else None, _iteration_base=base)
    try:
        for s, forward, backward in plan_chains(frames, seeds):
            if forward:
                results.update(track_sequence(meshes, views_for, forward, seeds[s], init_frame=s, **common))
            if backward:
                start = results[s].poses if s in results else seeds[s]
                start = {n: start[n] for n in names}
                results.update(track_sequence(meshes, views_for, backward, start, init_frame=s, **common))
    except Cancelled as exc:
        raise Cancelled("tracking cancelled", {**results, **(exc.partial or {})}) from None
    except TrackingError as exc:
        raise TrackingError(str(exc), exc.frame, {**results, **exc.partial}) from exc.__cause__
    return results


# ---------------------------------------------------------------------------------------------
# Sequence flags
# ---------------------------------------------------------------------------------------------
@dataclass
class SequenceFlags:
    """Per frame, the sequence-level reasons to review it, with the numbers behind them."""

    flags: dict = field(default_factory=dict)       # {frame: ["cost_outlier", ...]}
    details: dict = field(default_factory=dict)     # {frame: ["cost 0.31 > 0.12 (median 0.05)", ...]}
    thresholds: dict = field(default_factory=dict)  # what was used

    def add(self, frame: int, flag: str, detail: str) -> None:
        f = int(frame)
        if flag not in self.flags.setdefault(f, []):
            self.flags[f].append(flag)
        self.details.setdefault(f, []).append(detail)


def _robust_threshold(values, k: float, ratio: float) -> tuple[float, float]:
    v = np.asarray([x for x in values if np.isfinite(x)], float)
    if len(v) == 0:
        return math.inf, math.nan
    med = float(np.median(v))
    sigma = 1.4826 * float(np.median(np.abs(v - med)))
    return max(med + k * sigma, ratio * med), med


def _local_outliers(values: Mapping[int, float], k: float, ratio: float, window: int):
    """Frames whose value stands out against the running median of ``window`` frames around it.

    Returns ``{frame: (value, threshold, running median)}`` for the outliers. The residual
    scale is the MAD of all residuals (x 1.4826); a slow trend along the sequence (costs
    that grow with flexion) is not an outlier, a single frame above its neighbours is.
    """
    frames = sorted(f for f, v in values.items() if np.isfinite(v))
    if not frames:
        return {}
    v = np.array([values[f] for f in frames], float)
    half = window // 2
    local = np.array([np.median(v[max(0, i - half):i + half + 1]) for i in range(len(v))])
    resid = v - local
    sigma = 1.4826 * float(np.median(np.abs(resid - np.median(resid))))
    out = {}
    for f, x, m in zip(frames, v, local):
        thr = max(m + k * sigma, ratio * m)
        if x > thr:
            out[f] = (float(x), float(thr), float(m))
    return out


def sequence_flags(
    results: Mapping[int, object],
    *,
    k: float = SEQUENCE_FLAG_K,
    ratio: float = SEQUENCE_FLAG_RATIO,
    jump_mm: float = JUMP_MM,
    jump_deg: float = JUMP_DEG,
    min_frames: int = MIN_FRAMES_FOR_STATISTICS,
    window: int = OUTLIER_WINDOW,
    seed_frames: Iterable[int] = (),
    seed_cost_ratio: float = SEED_COST_RATIO,
) -> SequenceFlags:
    """Flag frames whose cost or per-DOF uncertainty is an outlier, or whose pose jumps (module notes).

    ``results``: ``{frame: RegistrationResult}`` (``cost``, ``std_jts``, ``poses``, ``centres_mm``).
    ``seed_frames``: frames registered from a seed (an analyst's or reference pose); a frame
    whose cost exceeds ``seed_cost_ratio`` times the largest of their costs is a
    ``cost_outlier`` too, even when most of the sequence went wrong (a running median
    cannot see that).
    """
    out = SequenceFlags(thresholds={"k": k, "ratio": ratio, "jump_mm": jump_mm, "jump_deg": jump_deg,
                                    "min_frames": min_frames, "window": window,
                                    "sigma": "1.4826 * MAD of the residuals from the running median"})
    frames = sorted(int(f) for f in results)
    seeded = [float(results[f].cost) for f in seed_frames if f in results and np.isfinite(results[f].cost)]
    if seeded:
        ref = seed_cost_ratio * max(seeded)
        out.thresholds["seed_cost"] = {"seed_frames": sorted(int(f) for f in seed_frames if f in results),
                                       "threshold": ref}
        for f in frames:
            c = float(results[f].cost)
            if f not in seed_frames and c > ref:
                out.add(f, "cost_outlier", f"cost {c:.4g} > {seed_cost_ratio:g} x the seed frames' {max(seeded):.4g}")
    stats = len(frames) >= min_frames
    if stats:
        w = int(window)
        for f, (c, thr, med) in _local_outliers({f: float(results[f].cost) for f in frames}, k, ratio, w).items():
            out.add(f, "cost_outlier", f"cost {c:.4g} > {thr:.4g} (running median {med:.4g})")
        keys = sorted({(b, dof) for f in frames for b, d in (getattr(results[f], "std_jts", None) or {}).items()
                       for dof in d})
        for b, dof in keys:
            vals = {f: float(results[f].std_jts.get(b, {}).get(dof, math.nan)) for f in frames}
            unit = "deg" if dof.endswith("deg") else "mm"
            for f, (v, thr, med) in _local_outliers(vals, k, ratio, w).items():
                out.add(f, "uncertainty_outlier", f"{b} sd {dof} {v:.3g} {unit} > {thr:.3g} (running median {med:.3g})")
    # pose jumps against the neighbours
    bones = sorted({b for f in frames for b in results[f].poses})
    for b in bones:
        devs: dict[int, tuple[float, float, float]] = {}   # frame -> (mm, deg, threshold factor)
        for f in frames:
            pose = results[f].poses.get(b)
            if pose is None:
                continue
            c = np.asarray((getattr(results[f], "centres_mm", None) or {}).get(b, np.zeros(3)), float)
            prev_, next_ = results.get(f - 1), results.get(f + 1)
            pred, factor = None, 1.0
            if prev_ is not None and next_ is not None and b in prev_.poses and b in next_.poses:
                pred = interpolate_poses(prev_.poses[b], next_.poses[b], 0.5)
            else:
                step = 1 if prev_ is None else -1       # the side that has two neighbours
                n1, n2 = results.get(f + step), results.get(f + 2 * step)
                if n1 is not None and n2 is not None and b in n1.poses and b in n2.poses:
                    pred, factor = _velocity(n1.poses[b], n2.poses[b], c), 2.0
            if pred is None:
                continue
            d_mm = float(np.linalg.norm(pose.apply(c[None])[0] - pred.apply(c[None])[0]))
            d_deg = pose_distance(pose, pred)[1]
            devs[f] = (d_mm, d_deg, factor)
        if not devs:
            continue
        if len(devs) >= min_frames:
            thr_mm, med_mm = _robust_threshold([d[0] / d[2] for d in devs.values()], k, ratio)
            thr_deg, med_deg = _robust_threshold([d[1] / d[2] for d in devs.values()], k, ratio)
        else:
            thr_mm = thr_deg = 0.0
        lim_mm, lim_deg = max(jump_mm, thr_mm), max(jump_deg, thr_deg)
        out.thresholds.setdefault("pose_jump", {})[b] = {"mm": lim_mm, "deg": lim_deg}
        score = {f: max(d[0] / lim_mm, d[1] / lim_deg) / d[2] for f, d in devs.items()}
        for f, (d_mm, d_deg, factor) in devs.items():
            # a jump at f also moves its neighbours' interpolations by half as much: flag the peak only
            if score[f] > 1.0 and all(score[f] >= score.get(g, 0.0) for g in (f - 1, f + 1)):
                what = "interpolation" if factor == 1.0 else "extrapolation"
                out.add(f, "pose_jump", f"{b} {d_mm:.2f} mm / {d_deg:.2f} deg off its neighbours' {what} "
                                        f"(limits {factor * lim_mm:.2f} mm / {factor * lim_deg:.2f} deg)")
    return out
