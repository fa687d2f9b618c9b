"""``fluorokin bench pose``: Fregly-style accuracy of single-frame registration, the edge-bias
correction before/after, and the tracking speed (issue 3 items 6 and 7).

Image sets (Fregly et al. 2005, J Biomech Eng 127:692-699, section 2.2; 640 x 480 frames of
:func:`recon.synth.fluoroscope_cameras`, bones of the articulated-ssm population, several
training subjects, never the mean):

1. attenuated deep knee bend (:func:`recon.motion.deep_knee_bend`): image k is frame k of a
   ``images``-frame bend of subject ``subjects[k % len(subjects)]`` (so the set covers the
   whole flexion range and every subject);
2. attenuated random poses (:func:`recon.motion.random_poses`, Fregly's ranges: +/- 50 mm,
   +/- 15 deg out of plane, +/- 45 deg in plane; the knee at 30 deg flexion moved as one rigid
   body, as Fregly's "three bone models randomly transformed as a single rigid body";
   ``--independent-bones`` moves each bone on its own instead, which puts the bones through
   each other by up to 18 mm in some frames, a pose no knee takes);
3. the same poses as set 2, flat-shaded (two grey levels, sharp edges).

Attenuated frames are :func:`recon.synth.synthesize_knee`'s full image chain (cortical shell,
cancellous core, soft tissue, blur, quantum noise, display sigmoid, edge enhancement).
Single-plane: camera 1 only; biplane: both cameras of the 75 deg rig, the knee yawed by half
the angle (as ``fluorokin synth --views 2``).

Femur and tibia (with the fibula attached, Fregly's "tibia/fibula") are registered together
by :func:`recon.register.register_frame` (``--register knee``, the default: the collision
term and mutual occlusion, so that neither bone's outline is pulled onto the other's edges;
this is how a knee frame is registered in the product), or each alone (``--register bones``,
Fregly's protocol, the other bone then being clutter), with the default
:class:`~recon.register.RegistrationOptions` of every optimiser in ``methods`` (default
:data:`recon.register.METHODS`), except ``edge_offset_px``, set per modality from the
edge-bias calibration below (per modality and bone). Starts: the truth perturbed (seeded, the same start for every
optimiser) by uniform +/- 3 mm in x and y, +/- 20 mm in z (camera 1's line of sight) and
+/- 4 deg about each camera axis through the bone's anatomical origin (Fregly's pose
parameters; about the centroid of a whole femur, 4 deg would swing the knee end by ~15 mm)
(:func:`recon.accuracy.perturbed_pose`). Optimisers other than ``lm``/``auto`` (pattern
search and the cubic-fit search need 20-100x more cost evaluations) run on the first
``slow_images`` (default 3) images of each set.

Errors (:func:`recon.accuracy.pose_errors`) are those of the bone's anatomical origin
(femur: epicondyle midpoint; tibia: plateau centre) and of its orientation, in Fregly's
fluoroscopic frame of camera 1: x right and y up in the image plane, z out of the image
plane towards the source (a negative z error = pushed into the image plane, away from the
source); rotations are the components of the residual rotation vector about axes through the
bone parallel to x, y (out-of-plane) and z (in-plane). Per set, view count, optimiser and
bone: bias (mean) +/- precision (SD) per DOF, flagged ``*`` where a one-sample t-test finds the
bias non-zero (p < 0.05) (:func:`recon.accuracy.bias_precision`); every image counts (no
outlier removal); "gross" counts results more than 5 deg or 10 mm off.

Edge bias (item 6)
------------------
Calibration, per modality (attenuated, flat) on separate images (other seeds): the signed
offset of the image edges from the projected true outline (:func:`recon.accuracy.edge_offsets_px`;
attenuated bone edges lie ~1.2 px inside it), then per bone the ``edge_offset_px`` that
zeroes the mean out-of-plane error of registrations started from the truth (a secant step
from the outline median; the fit does not weigh every outline point alike, so the median
under-corrects). Before/after, on sets 1 and 2
(single-plane, and set 2 biplane) with the default optimiser: no correction
(``edge_offset_px = 0``), Zhang's scale factor fitted per frame (``fit_scale``, no offset),
the calibrated constant edge offset, the calibrated offset with the per-point profile model
(:data:`EDGE_OFFSET_MODELS`: attenuated images are registered this way in the accuracy tables;
:mod:`recon.edge_offsets`), the calibrated offset with the scale fitted too (the check: the
scale should then come out 1), and Zhang's constant scale factor (the model scaled by the
mean fitted factor, rigid, no offset). Scaled models are scaled about their vertex centroid
(mid-shaft for a whole femur), so a scale below 1 also moves the knee end: errors are
always those of the anatomical origin of the scaled model.

Speed
-----
On a ``track_frames``-frame single-plane deep knee bend of ``subjects[0]``: re-registering a
frame from its neighbour's (true) pose, per bone (``runs`` frames), and tracking the whole
sequence with both bones jointly (:func:`recon.track.track_sequence`, ``tracking_options()``
of :mod:`recon.track` when it has one, else a single start), edge evidence included.

All timings are wall-clock on the machine the benchmark runs on, upper bounds when other
work shares it. The report: ``targets`` (target / measured / pass), ``edge_bias``,
``accuracy`` rows, ``speed``, plus ``results`` (timing rows of :func:`sessions.bench.timing_stats`)
in the shape of the other benchmarks; :func:`format_table` renders markdown.
"""

from __future__ import annotations

import math
import os
import platform
import time
from dataclasses import replace

import numpy as np

from .bench import _versions, results_table, timing_stats

__all__ = ["POSE_TARGETS", "FREGLY_TABLE2", "SETS", "DEFAULT_SUBJECTS", "bench_pose", "format_table"]

#: Issue 3 item 7 targets (2 CPU cores).
POSE_TARGETS = {
    "single_set2_femur_inplane_precision_mm": 0.25,
    "single_set2_femur_z_precision_mm": 2.0,
    "single_set2_femur_z_abs_bias_mm": 1.0,
    "single_set2_femur_rotation_precision_deg": 0.6,
    "biplane_translation_precision_mm": 0.3,
    "biplane_rotation_precision_deg": 0.3,
    "neighbour_reregistration_median_ms_per_bone": 50.0,
    "track_120_frames_two_bones_s": 15.0,
}

#: Fregly BJ, Rahman HA, Banks SA (2005) Theoretical accuracy of model-based shape matching for
#: measuring natural knee kinematics with single-plane fluoroscopy. J Biomech Eng 127:692-699,
#: Table 2 (absolute pose parameters, bias +/- precision; significant = t-test p < 0.05).
#: Their axes: x (forward) and y (upward) in the image plane, z (outward) perpendicular to it;
#: our x points right, so compare |bias| (their x forward is our -x for a right knee seen
#: laterally). Values: (bias, precision, significant).
FREGLY_TABLE2 = {
    "1": {
        "femur": {"x_mm": (-0.031, 0.27, False), "y_mm": (0.043, 0.28, False), "z_mm": (-3.3, 5.6, True),
                  "rx_deg": (0.15, 0.47, False), "ry_deg": (0.99, 0.72, True), "rz_deg": (-0.028, 0.56, False)},
        "tibia": {"x_mm": (0.081, 0.42, False), "y_mm": (-0.49, 0.21, True), "z_mm": (-11.0, 5.2, True),
                  "rx_deg": (-0.18, 1.3, False), "ry_deg": (-0.41, 0.40, True), "rz_deg": (-0.065, 0.22, False)},
    },
    "2": {
        "femur": {"x_mm": (0.17, 0.28, True), "y_mm": (0.059, 0.20, False), "z_mm": (-6.7, 5.7, True),
                  "rx_deg": (-0.32, 0.65, True), "ry_deg": (0.56, 0.60, True), "rz_deg": (-0.19, 0.36, True)},
        "tibia": {"x_mm": (0.031, 0.37, False), "y_mm": (-0.42, 0.36, True), "z_mm": (-11.0, 7.6, True),
                  "rx_deg": (-0.043, 0.87, False), "ry_deg": (-0.14, 0.65, False), "rz_deg": (0.014, 0.34, False)},
    },
    "3": {
        "femur": {"x_mm": (0.037, 0.16, False), "y_mm": (-0.058, 0.13, True), "z_mm": (0.57, 2.3, False),
                  "rx_deg": (-0.14, 0.47, False), "ry_deg": (0.060, 0.29, False), "rz_deg": (-0.046, 0.093, True)},
        "tibia": {"x_mm": (-0.037, 0.20, False), "y_mm": (0.0093, 0.18, False), "z_mm": (-0.46, 3.1, False),
                  "rx_deg": (0.028, 0.45, False), "ry_deg": (-0.074, 0.29, False), "rz_deg": (-0.0012, 0.14, False)},
    },
}

#: Fregly's images per set ("approximately 30") and the two-sided 95 % Student t for 29 degrees of
#: freedom: his bias estimates are known to +/- 2.045 SD / sqrt(30).
FREGLY_IMAGES_PER_SET = 30
FREGLY_T_CRIT = 2.045

#: image set -> (motion, flat shading, description)
SETS = {
    "1": ("dkb", False, "attenuated deep knee bend"),
    "2": ("random", False, "attenuated random poses"),
    "3": ("random", True, "flat-shaded random poses"),
}
#: Training subjects of the population used (never the mean; 89, 170 and 271 are outliers).
DEFAULT_SUBJECTS = (3, 17, 42, 120, 230)
BONES = ("femur", "tibia")
#: the edge-offset model per modality (:class:`recon.register.RegistrationOptions`): attenuated
#: bone edges lie further in where the ray skims a thin ridge (:mod:`recon.edge_offsets`); a
#: flat-shaded silhouette's edge is on the outline everywhere
EDGE_OFFSET_MODELS = {"attenuated": "profile", "flat": "constant"}
FAST_METHODS = ("lm", "auto")
GROSS_DEG, GROSS_MM = 5.0, 10.0


# ---------------------------------------------------------------------------------------------
# Scenes
# ---------------------------------------------------------------------------------------------
class _Subject:
    """One population subject's knee, its models (femur; tibia+fibula as one) and synthesis bones."""

    def __init__(self, knee, index):
        from recon.mesh import SurfaceMesh
        from recon.synth import SynthSettings, synth_bone

        self.knee = knee
        self.index = int(index)
        tib, fib = knee.tibia, knee.fibula
        shank = tib if fib is None else SurfaceMesh(np.vstack([tib.vertices, fib.vertices]),
                                                    np.vstack([tib.faces, fib.faces + tib.n_vertices]), name="tibia")
        self.models = {"femur": knee.femur, "tibia": shank}
        self.synth = {n: synth_bone(m, SynthSettings()) for n, m in knee.meshes().items()}

    def images(self, poses, cams, flat: bool, seed) -> list:
        from recon.synth import SynthSettings, synthesize_knee

        settings = replace(SynthSettings(), flat=bool(flat))
        return [synthesize_knee(self.knee, self.synth, poses, cam, settings,
                                rng=np.random.default_rng([*seed, ci])).image for ci, cam in enumerate(cams)]


def _load_subjects(subjects, populations) -> list[_Subject]:
    from recon.knee import knee_from_population

    if populations is None:
        from .population import load_population

        populations = load_population(bones=("femur", "tibia", "fibula"), side="right")
    n = populations["femur"].n_subjects
    mean = knee_from_population(populations, "mean")
    out = []
    for s in subjects:
        if isinstance(s, str) or not 0 <= int(s) < n:
            raise ValueError(f"subject {s!r} is not a training-subject index 0..{n - 1} (the mean is not used)")
        out.append(_Subject(knee_from_population(populations, int(s), mean_knee=mean), s))
    return out


def _frames(kind: str, subjects: list[_Subject], cams, n: int, seed: int,
            independent_bones: bool = False) -> list[tuple[int, dict]]:
    """``n`` (subject position, poses) pairs of a motion ``kind`` ("dkb" or "random"; random:
    the knee as one rigid body, Fregly's protocol, or each bone on its own)."""
    from recon.motion import RandomPoses, deep_knee_bend, random_poses
    from recon.synth import FluoroscopeSettings

    rig = FluoroscopeSettings()
    yaw = rig.biplane_angle_deg / 2.0 if len(cams) == 2 else 0.0
    m = len(subjects)
    per = math.ceil(n / m)
    motions = []
    for si, sub in enumerate(subjects):
        if kind == "dkb":
            motions.append(deep_knee_bend(sub.knee, n, seed=seed + si, knee_position_mm=rig.knee_position_mm,
                                          view_yaw_deg=yaw))
        else:
            motions.append(random_poses(sub.knee, per, seed=seed + si, cameras=cams,
                                        params=RandomPoses(independent=independent_bones),
                                        knee_position_mm=rig.knee_position_mm, view_yaw_deg=yaw))
    out = []
    for k in range(n):
        si = k % m
        frame = k if kind == "dkb" else k // m
        out.append((si, motions[si].poses(frame)))
    return out


# ---------------------------------------------------------------------------------------------
# Evaluation
# ---------------------------------------------------------------------------------------------
def _origin_point(result, mesh, bone) -> np.ndarray:
    """The model point that carries the anatomical origin under ``result``'s (possibly scaled) pose:
    the scale acts about the registration's centre ``c`` (``X = R (c + s (X_model - c)) + t``)."""
    from recon.costs import model_centre

    s = 1.0 if result.scales is None else float(result.scales[bone])
    c = np.asarray(result.centres_mm.get(bone, model_centre(mesh)), float)
    return (1.0 - s) * c


def _record(result, mesh, bone, truth, seconds, origin_model=None) -> dict:
    from recon.accuracy import pose_errors

    point = _origin_point(result, mesh, bone) if origin_model is None else origin_model
    err = pose_errors(result.poses[bone], truth, point_model=point)
    gross = bool(np.linalg.norm(err[3:]) > GROSS_DEG or np.linalg.norm(err[:3]) > GROSS_MM)
    return {"errors": [float(v) for v in err], "seconds": float(seconds), "evaluations": int(result.evaluations),
            "flags": list(result.flags), "gross": gross, "best_start": result.starts[result.best_start].label
            if result.starts else "", "scale": None if result.scales is None else float(result.scales[bone])}


def _summary(records: list[dict]) -> dict:
    from recon.accuracy import DOFS, bias_precision

    errs = np.array([r["errors"] for r in records], float).reshape(-1, 6)
    secs = np.array([r["seconds"] for r in records], float)
    evals = np.array([max(r["evaluations"], 1) for r in records], float)
    flags: dict = {}
    for r in records:
        for f in r["flags"]:
            flags[f] = flags.get(f, 0) + 1
    scales = [r["scale"] for r in records if r.get("scale") is not None]
    good = np.array([not r["gross"] for r in records], bool)
    return {
        "n": len(records),
        "dofs": bias_precision(errs, DOFS) if len(records) else {},
        "dofs_without_gross": bias_precision(errs[good], DOFS) if good.sum() else {},
        "median_s_per_frame": float(np.median(secs)) if len(secs) else None,
        "median_ms_per_evaluation": float(np.median(1e3 * secs / evals)) if len(secs) else None,
        "median_evaluations": float(np.median(evals)) if len(evals) else None,
        "gross": int(sum(r["gross"] for r in records)),
        "gross_kept_starts": [r["best_start"] for r in records if r["gross"]],
        "flags": flags,
        "scale_mean": float(np.mean(scales)) if scales else None,
        "scale_sd": float(np.std(scales, ddof=1)) if len(scales) > 1 else None,
        "errors": errs.tolist(),
    }


def _calibrate_edge_offsets(subjects, cams, seed: int, images: int, say, joint: bool = True) -> dict:
    """``edge_offset_px`` per modality and bone, calibrated on images (seeds) not used elsewhere,
    with the modality's ``edge_offset_model`` (:data:`EDGE_OFFSET_MODELS`).

    1. Geometry: the median offset of the image edges from the projected true outline
       (:func:`recon.accuracy.edge_offsets_px`, px, + inward).
    2. Registration: from the true poses (one start), the mean out-of-plane error with that
       offset and with 0.3 px more; the secant step to zero mean z error gives the bone's offset
       (the outline points do not all weigh the same in the fit), checked once more. Registered
       as the accuracy sets are (``joint``: both bones together, the other bone at the outline
       median while one bone's offset is stepped).
    """
    from recon.accuracy import outline_edge_offsets, pose_errors
    from recon.costs import frame_evidence
    from recon.pose import Pose
    from recon.register import RegistrationOptions

    frames = _frames("random", subjects, cams[:1], images, seed + 1000)
    out = {}
    for modality, flat in (("attenuated", False), ("flat", True)):
        model = EDGE_OFFSET_MODELS["flat" if flat else "attenuated"]
        scenes = []
        for k, (si, poses) in enumerate(frames):
            sub = subjects[si]
            img = sub.images(poses, cams[:1], flat, (seed + 1000, k))[0]
            ev = frame_evidence(img, cams[0])
            scenes.append((sub, poses, ev))
        outline = outline_edge_offsets(({b: sub.models[b] for b in BONES}, {b: Pose(poses[b]) for b in BONES}, [ev])
                                       for sub, poses, ev in scenes)
        geometric = outline["median_px"]

        def mean_z(bone, offset):
            offs = {b: geometric for b in BONES}
            offs[bone] = float(offset)
            opts = RegistrationOptions(edge_offset_px=offs, edge_offset_model=model, starts="single")
            z = [pose_errors(_register_knee(sub.models, [ev], {b: Pose(poses[b]) for b in BONES}, opts,
                                            joint)[bone][0].poses[bone], poses[bone])[2]
                 for sub, poses, ev in scenes]
            return float(np.mean(z))

        fitted, steps = {}, {}
        for b in BONES:
            tried = [(geometric, mean_z(b, geometric)), (geometric + 0.3, mean_z(b, geometric + 0.3))]
            for _ in range(3):  # secant steps on the two latest points, until |mean z| < 0.2 mm
                (o0, z0), (o1, z1) = tried[-2], tried[-1]
                o = o1 if abs(z1 - z0) < 1e-9 else o1 - z1 * (o1 - o0) / (z1 - z0)
                o = round(float(np.clip(o, geometric - 1.0, geometric + 1.0)), 2)
                tried.append((o, mean_z(b, o)))
                if abs(tried[-1][1]) < 0.2:
                    break
            best = min(tried, key=lambda t: abs(t[1]))
            steps[b] = {"offsets_px": [t[0] for t in tried], "mean_z_error_mm": [t[1] for t in tried]}
            fitted[b] = best[0]
        out[modality] = {
            "edge_offset_px": fitted,
            "edge_offset_model": model,
            "outline_median_px": geometric,
            "p25_px": outline["p25_px"], "p75_px": outline["p75_px"],
            "points": outline["points"], "images": len(frames),
            "per_bone_outline_median_px": outline["per_bone_px"],
            "registration_calibration": steps,
        }
        say(f"edge offset, {modality}: outline median {geometric:.2f} px; calibrated "
            + ", ".join(f"{b} {o:.2f} px (mean z {steps[b]['mean_z_error_mm'][0]:+.2f} -> "
                        f"{min(steps[b]['mean_z_error_mm'], key=abs):+.2f} mm)" for b, o in fitted.items()))
    return out


def _register(mesh, bone, evs, start, options):
    from recon.register import register_frame

    t0 = time.perf_counter()
    res = register_frame({bone: mesh}, evs, {bone: start}, options=options)
    return res, time.perf_counter() - t0


def _register_knee(models: dict, evs, starts: dict, options, joint: bool) -> dict:
    """``{bone: (result, seconds)}``: both bones in one registration (``joint``: collision and
    mutual occlusion, per-bone edge offsets) or each bone alone (Fregly's protocol; the other
    bone is clutter). ``options.edge_offset_px`` may map bone -> px."""
    from recon.register import register_frame

    if joint:
        t0 = time.perf_counter()
        res = register_frame({b: models[b] for b in BONES}, evs, {b: starts[b] for b in BONES}, options=options)
        secs = time.perf_counter() - t0
        return {b: (res, secs) for b in BONES}
    off = options.edge_offset_px
    return {b: _register(models[b], b, evs, starts[b],
                         replace(options, edge_offset_px=off[b] if isinstance(off, dict) else off)) for b in BONES}


def _accuracy(subjects, set_no: str, cams, images: int, methods, slow_images: int, offsets: dict, seed: int,
              say, keep_frames: bool, joint: bool = True, independent_bones: bool = False) -> tuple[dict, list]:
    """Register every bone of every image of one set with each optimiser: ``({method: {bone: records}}, frames)``."""
    from recon.accuracy import perturbed_pose
    from recon.costs import frame_evidence
    from recon.register import RegistrationOptions

    kind, flat, _ = SETS[set_no]
    frames = _frames(kind, subjects, cams, images, seed, independent_bones)
    offset = offsets["flat" if flat else "attenuated"]["edge_offset_px"]
    model = offsets["flat" if flat else "attenuated"].get("edge_offset_model", "constant")
    out = {m: {b: [] for b in BONES} for m in methods}
    kept = []
    t_set = time.perf_counter()
    for k, (si, poses) in enumerate(frames):
        sub = subjects[si]
        imgs = sub.images(poses, cams, flat, (seed, int(set_no), len(cams), k))
        evs = [frame_evidence(img, cam) for img, cam in zip(imgs, cams)]
        starts = {}
        for bi, b in enumerate(BONES):
            rng = np.random.default_rng([seed, int(set_no), len(cams), k, bi])
            starts[b] = perturbed_pose(poses[b], rng)  # about the anatomical origin (pose parameters)
        if keep_frames:  # images, not evidence (~8 MB per view): the before/after rebuilds it
            kept.append((si, poses, imgs, starts))
        for m in methods:
            if m not in FAST_METHODS and k >= slow_images:
                continue
            opts = RegistrationOptions(method=m, edge_offset_px=dict(offset), edge_offset_model=model)
            for b, (res, secs) in _register_knee(sub.models, evs, starts, opts, joint).items():
                out[m][b].append({**_record(res, sub.models[b], b, poses[b], secs), "image": k,
                                  "subject": sub.index})
        if (k + 1) % 5 == 0:
            say(f"  set {set_no}, {len(cams)} view(s): {k + 1}/{images} images, {time.perf_counter() - t_set:.0f} s")
    say(f"set {set_no} ({len(cams)} view{'s' if len(cams) > 1 else ''}): {images} images in "
        f"{time.perf_counter() - t_set:.0f} s")
    return out, kept


def _edge_bias(subjects, frames, set_no, views, corrected_records, offsets, say, joint: bool = True) -> dict:
    """Before/after the edge-bias correction on one set (default optimiser, same images and starts)."""
    from recon.costs import model_centre
    from recon.mesh import SurfaceMesh
    from recon.register import RegistrationOptions

    base = RegistrationOptions()
    off = offsets["attenuated"]["edge_offset_px"]
    variants = {}
    t0 = time.perf_counter()
    from recon.costs import frame_evidence
    from recon.synth import fluoroscope_cameras

    cams = fluoroscope_cameras(views)
    frames = [(si, poses, [frame_evidence(img, cam) for img, cam in zip(imgs, cams)], starts)
              for si, poses, imgs, starts in frames]

    def run(opts):
        recs = {b: [] for b in BONES}
        for si, poses, evs, starts in frames:
            sub = subjects[si]
            for b, (res, secs) in _register_knee(sub.models, evs, starts, opts, joint).items():
                recs[b].append(_record(res, sub.models[b], b, poses[b], secs))
        return recs

    variants["uncorrected (edge offset 0 px)"] = run(replace(base, edge_offset_px=0.0))
    variants["scale factor fitted per frame (Zhang; offset 0)"] = run(replace(base, edge_offset_px=0.0,
                                                                              fit_scale=True))
    variants[f"constant edge offset femur {off['femur']:g} px, tibia {off['tibia']:g} px"] = run(
        replace(base, edge_offset_px=dict(off)))
    variants[f"edge offset femur {off['femur']:g} px, tibia {off['tibia']:g} px + per-point profile model "
             "(calibrated; the accuracy tables)"] = corrected_records
    # the check of the calibration: with the offset, a fitted scale factor should come out 1
    # (a scaled bone keeps the constant offset: the profile model renders the unscaled model)
    variants["calibrated edge offset + scale factor fitted per frame"] = run(
        replace(base, edge_offset_px=dict(off), fit_scale=True))
    # Zhang's constant scale factor: the model scaled about its centroid by the mean fitted factor
    fitted = variants["scale factor fitted per frame (Zhang; offset 0)"]
    lam = {}
    for b in BONES:
        good = [r["scale"] for r in fitted[b] if not r["gross"] and r["scale"] is not None]
        lam[b] = float(np.mean(good)) if good else 1.0
    recs = {b: [] for b in BONES}
    opts = replace(base, edge_offset_px=0.0)
    for k, (si, poses, evs, starts) in enumerate(frames):
        sub = subjects[si]
        scaled, origins = {}, {}
        for b in BONES:
            mesh = sub.models[b]
            c = model_centre(mesh)
            scaled[b] = SurfaceMesh(c + lam[b] * (mesh.vertices - c), mesh.faces, name=b)
            origins[b] = (1.0 - lam[b]) * c
        for b, (res, secs) in _register_knee(scaled, evs, starts, opts, joint).items():
            recs[b].append(_record(res, scaled[b], b, poses[b], secs, origin_model=origins[b]))
    variants[f"constant scale factor (Zhang; femur {lam['femur']:.4f}, tibia {lam['tibia']:.4f}; offset 0)"] = recs
    say(f"edge bias before/after, set {set_no} ({views} view{'s' if views > 1 else ''}): "
        f"{time.perf_counter() - t0:.0f} s")
    return {"set": set_no, "views": views, "method": base.method, "constant_scale": lam,
            "variants": {label: {b: _summary(r[b]) for b in BONES} for label, r in variants.items()}}


def _tracking_options(offset_px: float):
    from recon import track
    from recon.register import RegistrationOptions

    preset = getattr(track, "tracking_options", None)
    if callable(preset):
        return preset(edge_offset_px=offset_px), "recon.track.tracking_options()"
    return RegistrationOptions(starts="single", edge_offset_px=offset_px), "RegistrationOptions(starts='single')"


def _speed(subject: _Subject, cams, frames: int, runs: int, offsets: dict, seed: int, say) -> dict:
    from recon.accuracy import pose_errors
    from recon.costs import frame_evidence
    from recon.motion import deep_knee_bend
    from recon.pose import Pose
    from recon.register import register_frame
    from recon.synth import FluoroscopeSettings
    from recon.track import track_sequence

    cam = cams[0]
    rig = FluoroscopeSettings()
    mot = deep_knee_bend(subject.knee, frames, seed=seed, knee_position_mm=rig.knee_position_mm)
    images = [subject.images(mot.poses(k), [cam], False, (seed, 99, k))[0] for k in range(frames)]
    per_bone_offset = offsets["attenuated"]["edge_offset_px"]
    # one edge offset serves both bones when they are registered jointly: their mean
    opts, opts_source = _tracking_options(round(float(np.mean(list(per_bone_offset.values()))), 2))
    # -- re-register a frame from its neighbour's pose, one bone at a time
    picks = np.unique(np.linspace(1, frames - 1, min(max(int(runs), 1), frames - 1)).round().astype(int))
    per_bone = {b: [] for b in BONES}
    cpu_bone = {b: [] for b in BONES}
    err_bone = {b: [] for b in BONES}
    for k in picks:
        ev = frame_evidence(images[k], cam)
        for b in BONES:
            start = Pose(mot.poses(k - 1)[b])
            t0, c0 = time.perf_counter(), time.process_time()
            res = register_frame({b: subject.models[b]}, [ev], {b: start},
                                 options=replace(opts, edge_offset_px=per_bone_offset[b]))
            per_bone[b].append((time.perf_counter() - t0) * 1e3)
            cpu_bone[b].append((time.process_time() - c0) * 1e3)
            err_bone[b].append(pose_errors(res.poses[b], mot.poses(k)[b]).tolist())
    say(f"neighbour re-registration: {len(picks)} frames per bone")
    # -- track the whole sequence, both bones jointly
    ev_ms = []

    def views_for(f):
        t0 = time.perf_counter()
        ev = frame_evidence(images[f], cam)
        ev_ms.append((time.perf_counter() - t0) * 1e3)
        return [ev]

    init = {b: Pose(mot.poses(0)[b]) for b in BONES}
    t0, c0 = time.perf_counter(), time.process_time()
    results = track_sequence(subject.models, views_for, range(frames), init, options=opts)
    track_s = time.perf_counter() - t0
    track_cpu_s = time.process_time() - c0
    terr = {b: np.array([pose_errors(results[f].poses[b], mot.poses(f)[b]) for f in range(frames)]) for b in BONES}
    say(f"tracking {frames} frames, two bones: {track_s:.1f} s")
    return {
        "subject": subject.index, "frames": frames, "options": opts_source,
        "edge_offset_px": opts.edge_offset_px,
        "neighbour_ms": {b: timing_stats(np.array(v), POSE_TARGETS["neighbour_reregistration_median_ms_per_bone"])
                         for b, v in per_bone.items()},
        "neighbour_errors": {b: _max_abs(np.array(v)) for b, v in err_bone.items()},
        "neighbour_cpu_median_ms": {b: float(np.median(v)) for b, v in cpu_bone.items()},
        "track_s": track_s,
        "track_cpu_s": track_cpu_s,
        "track_target_s": POSE_TARGETS["track_120_frames_two_bones_s"] * frames / 120.0,
        "track_evidence_s": float(np.sum(ev_ms) / 1e3),
        "track_frames_flagged": int(sum(bool(r.flags) for r in results.values())),
        "track_errors": {b: _max_abs(v) for b, v in terr.items()},
    }


def _max_abs(errs: np.ndarray) -> dict:
    from recon.accuracy import DOFS

    e = np.abs(np.asarray(errs, float).reshape(-1, 6))
    return {"max_translation_mm": float(np.linalg.norm(e[:, :3], axis=1).max()) if len(e) else None,
            "max_rotation_deg": float(np.linalg.norm(e[:, 3:], axis=1).max()) if len(e) else None,
            "rms": {d: float(np.sqrt(np.mean(e[:, j] ** 2))) for j, d in enumerate(DOFS)} if len(e) else {}}


# ---------------------------------------------------------------------------------------------
# Targets
# ---------------------------------------------------------------------------------------------
def _target(name, target, measured, passed, note="") -> dict:
    return {"target": name, "limit": target, "measured": measured,
            "pass": None if passed is None else bool(passed), "note": note}


def _targets(acc: dict, speed: dict | None, methods) -> list[dict]:
    T = POSE_TARGETS
    rows = []
    for m in methods:
        r = acc.get("2/1", {}).get(m, {}).get("femur")
        if r and r["n"] > 1:
            d, g = r["dofs"], r["dofs_without_gross"]
            note = f"n = {r['n']}, {r['gross']} gross"

            def both(f, unit, _d=d, _g=g, _r=r):
                text = f"{f(_d):.3f} {unit}"
                if _r["gross"] and _g:
                    text += f" ({f(_g):.3f} without the gross)"
                return text

            def inplane(x):
                return max(x["x_mm"]["precision"], x["y_mm"]["precision"])

            def rot(x):
                return max(x[k]["precision"] for k in ("rx_deg", "ry_deg", "rz_deg"))

            rows += [
                _target(f"{m}: set 2 single-plane femur in-plane precision (x, y)", f"<= {T['single_set2_femur_inplane_precision_mm']} mm",
                        both(inplane, "mm"), inplane(d) <= T["single_set2_femur_inplane_precision_mm"], note),
                _target(f"{m}: set 2 single-plane femur out-of-plane precision (z)", f"<= {T['single_set2_femur_z_precision_mm']} mm",
                        both(lambda x: x["z_mm"]["precision"], "mm"),
                        d["z_mm"]["precision"] <= T["single_set2_femur_z_precision_mm"], note),
                _target(f"{m}: set 2 single-plane femur |z bias| (edge-bias corrected)", f"<= {T['single_set2_femur_z_abs_bias_mm']} mm",
                        both(lambda x: x["z_mm"]["bias"], "mm"),
                        abs(d["z_mm"]["bias"]) <= T["single_set2_femur_z_abs_bias_mm"], note),
                _target(f"{m}: set 2 single-plane femur rotation precision", f"<= {T['single_set2_femur_rotation_precision_deg']} deg",
                        both(rot, "deg"), rot(d) <= T["single_set2_femur_rotation_precision_deg"], note),
            ]
        for b in BONES:
            r = acc.get("3/1", {}).get(m, {}).get(b)
            if r and r["n"] > 1:
                worse = []
                for dof, (fb, fp, _fs) in FREGLY_TABLE2["3"][b].items():
                    s = r["dofs"][dof]
                    if s["precision"] > fp:
                        worse.append(f"{dof} precision {s['precision']:.3g} > {fp:g}")
                    # Fregly's own bias is known only to +/- t * SD / sqrt(30): a bias of ours inside
                    # that band is not worse than his by any evidence his table holds
                    bound = abs(fb) + FREGLY_T_CRIT * fp / math.sqrt(FREGLY_IMAGES_PER_SET)
                    if s["significant"] and abs(s["bias"]) > bound:
                        worse.append(f"{dof} bias {s['bias']:+.3g} (significant) vs {fb:+g} (bound {bound:.3g})")
                rows.append(_target(f"{m}: set 3 single-plane {b} vs Fregly Table 2 set 3, every DOF",
                                    "precision <= Fregly's; |bias| not significant, or within Fregly's "
                                    "95 % interval of his bias (|b| + 2.045 SD / sqrt 30)",
                                    "all DOFs as good" if not worse else "; ".join(worse), not worse,
                                    f"n = {r['n']}, {r['gross']} gross"))
        for key, row in acc.items():
            set_no, views = key.split("/")
            if views != "2":
                continue
            for b in BONES:
                r = row.get(m, {}).get(b)
                if not r or r["n"] < 2:
                    continue
                d = r["dofs"]
                tp = max(d[k]["precision"] for k in ("x_mm", "y_mm", "z_mm"))
                rp = max(d[k]["precision"] for k in ("rx_deg", "ry_deg", "rz_deg"))
                tb = max(abs(d[k]["bias"]) for k in ("x_mm", "y_mm", "z_mm"))
                rb = max(abs(d[k]["bias"]) for k in ("rx_deg", "ry_deg", "rz_deg"))
                note = f"n = {r['n']}, {r['gross']} gross"
                rows.append(_target(f"{m}: set {set_no} biplane {b} translation precision", f"<= {T['biplane_translation_precision_mm']} mm",
                                    f"{tp:.3f} mm (max |bias| {tb:.3f})", tp <= T["biplane_translation_precision_mm"], note))
                rows.append(_target(f"{m}: set {set_no} biplane {b} rotation precision", f"<= {T['biplane_rotation_precision_deg']} deg",
                                    f"{rp:.3f} deg (max |bias| {rb:.3f})", rp <= T["biplane_rotation_precision_deg"], note))
    if speed:
        for b, st in speed["neighbour_ms"].items():
            rows.append(_target(f"re-register a frame from its neighbour's pose ({b})",
                                f"<= {T['neighbour_reregistration_median_ms_per_bone']:g} ms median",
                                f"{st['median_ms']:.1f} ms", st["meets_target"], speed["options"]))
        rows.append(_target(f"track {speed['frames']} frames, femur + tibia, single-plane",
                            f"<= {speed['track_target_s']:g} s", f"{speed['track_s']:.1f} s",
                            speed["track_s"] <= speed["track_target_s"],
                            f"incl. {speed['track_evidence_s']:.1f} s of edge evidence; {speed['options']}"
                            + ("" if speed["frames"] == 120 else " (target scaled from 120 frames)")))
    return rows


# ---------------------------------------------------------------------------------------------
# Entry point
# ---------------------------------------------------------------------------------------------
def _parse_list(value, allowed, what):
    if value is None:
        return tuple(allowed)
    items = [str(v).strip() for v in (value.split(",") if isinstance(value, str) else value) if str(v).strip()]
    bad = [v for v in items if v not in allowed]
    if bad or not items:
        raise ValueError(f"{what} must be a comma-separated subset of {', '.join(allowed)}, got {value!r}")
    return tuple(dict.fromkeys(items))


def bench_pose(images: int = 30, *, sets=None, methods=None, views=None, runs: int = 20, track_frames: int = 120,
               slow_images: int = 3, calibration_images: int = 10, subjects=DEFAULT_SUBJECTS, seed: int = 0,
               edge_bias: bool = True, register: str = "knee", independent_bones: bool = False,
               speed: bool = True, populations: dict | None = None, echo=None) -> dict:
    """Run the benchmark (see the module notes); returns a JSON-ready report.

    ``images``: per set (default 30); ``sets``: subset of "1", "2", "3"; ``methods``: subset of
    :data:`recon.register.METHODS`; ``views``: subset of 1, 2; ``runs``: frames re-registered
    from their neighbour per bone; ``track_frames``: length of the tracked deep knee bend (0:
    no speed section); ``slow_images``: images per set for optimisers other than lm/auto;
    ``calibration_images``: images per modality for the edge-offset calibration; ``register``:
    "knee" (femur and tibia in one registration, the default) or "bones" (each alone);
    ``independent_bones``: random poses per bone instead of the rigid knee; ``echo``: a
    progress printer or None.
    """
    from recon.register import METHODS
    from recon.synth import fluoroscope_cameras

    t_start = time.perf_counter()
    say = echo or (lambda *_: None)
    images, runs, track_frames, slow_images = int(images), int(runs), int(track_frames), int(slow_images)
    if images < 2:
        raise ValueError(f"--images must be at least 2 (a precision needs two errors), got {images}")
    calibration_images = int(calibration_images)
    if calibration_images < 1:
        raise ValueError(f"--calibration-images must be at least 1, got {calibration_images}")
    if runs < 1:
        raise ValueError(f"--runs must be at least 1, got {runs}")
    if register not in ("knee", "bones"):
        raise ValueError(f"--register must be knee or bones, got {register!r}")
    joint = register == "knee"
    if track_frames < 0 or track_frames == 1:
        raise ValueError(f"--track-frames must be 0 (no speed section) or at least 2, got {track_frames}")
    sets = _parse_list(sets, tuple(SETS), "--sets")
    methods = _parse_list(methods, METHODS, "--methods")
    views = tuple(int(v) for v in _parse_list(None if views is None else [str(v) for v in (
        views.split(",") if isinstance(views, str) else views)], ("1", "2"), "--views"))
    subject_list = _load_subjects(subjects, populations)
    say(f"subjects {', '.join(str(s.index) for s in subject_list)}")
    cams_by_views = {v: fluoroscope_cameras(v) for v in views}
    offsets = _calibrate_edge_offsets(subject_list, fluoroscope_cameras(1), seed, calibration_images, say, joint)

    accuracy, raw, kept = {}, {}, {}
    for v in views:
        for s in sets:
            want = edge_bias and not SETS[s][1] and (v == 1 or s == "2")
            recs, frames = _accuracy(subject_list, s, cams_by_views[v], images, methods, slow_images, offsets, seed,
                                     say, keep_frames=want, joint=joint, independent_bones=independent_bones)
            raw[f"{s}/{v}"] = recs
            if want:
                kept[f"{s}/{v}"] = frames
            accuracy[f"{s}/{v}"] = {m: {b: _summary(recs[m][b]) for b in BONES} for m in methods}

    bias_sections = []
    for key, frames in kept.items():
        s, v = key.split("/")
        from recon.register import RegistrationOptions

        default = RegistrationOptions().method
        corrected = raw[key].get(default)
        if corrected is None:  # the default optimiser was not benchmarked: register with it here
            recs, _ = _accuracy(subject_list, s, cams_by_views[int(v)], images, (default,), images, offsets, seed,
                                say, keep_frames=False, joint=joint, independent_bones=independent_bones)
            corrected = recs[default]
        bias_sections.append(_edge_bias(subject_list, frames, s, int(v), corrected, offsets, say, joint=joint))

    speed_report = _speed(subject_list[0], fluoroscope_cameras(1), track_frames, runs, offsets, seed, say) \
        if (speed and track_frames >= 2) else None

    results = {}
    for key, row in accuracy.items():
        for m, per in row.items():
            for b, r in per.items():
                secs = np.array([rec["seconds"] for rec in raw[key][m][b]]) * 1e3
                if len(secs):
                    results[f"set{key.replace('/', '_v')} {m} {b}"] = timing_stats(secs, None)
    if speed_report:
        for b, st in speed_report["neighbour_ms"].items():
            results[f"neighbour {b}"] = st

    import recon.register as register_module

    return {
        "benchmark": "pose",
        "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(),
                    "processor": platform.processor() or platform.machine(),
                    "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None},
        "library_versions": _versions(),
        "images": images, "slow_images": slow_images, "sets": list(sets), "views": list(views),
        "methods": list(methods), "available_methods": list(register_module.METHODS),
        "subjects": [s.index for s in subject_list], "seed": seed, "runs": runs,
        "image_size": [cams_by_views[views[0]][0].width, cams_by_views[views[0]][0].height],
        "error_frame": ("camera 1's fluoroscopic frame (Fregly Table 2): x right, y up in the image plane, z out of "
                        "the image plane towards the X-ray source (negative z = pushed into the image plane); "
                        "translations of the bone's anatomical origin; rotations = components of the residual "
                        "rotation vector R_est R_true^T about axes through the bone parallel to x, y, z"),
        "registration": {"knee": "femur and tibia registered together (collision, mutual occlusion)",
                         "bones": "each bone registered alone"}[register],
        "random_poses": "each bone independently" if independent_bones else "the knee as one rigid body (Fregly)",
        "start_perturbation": {"x_mm": 3.0, "y_mm": 3.0, "z_mm": 20.0, "rotation_deg": 4.0,
                               "distribution": "uniform, seeded; the same start for every optimiser"},
        "edge_offset_calibration": offsets,
        "accuracy": accuracy,
        "edge_bias": bias_sections,
        "speed": speed_report,
        "targets": _targets(accuracy, speed_report, methods),
        "fregly_table2": {s: {b: {d: {"bias": v[0], "precision": v[1], "significant": v[2]} for d, v in dofs.items()}
                              for b, dofs in per.items()} for s, per in FREGLY_TABLE2.items()},
        "results": results,
        "seconds": time.perf_counter() - t_start,
    }


# ---------------------------------------------------------------------------------------------
# Printing (markdown)
# ---------------------------------------------------------------------------------------------
_DOF_HEAD = ("x mm", "y mm", "z mm", "rx deg", "ry deg", "rz deg")


def _bp(s: dict) -> str:
    if not s or s.get("n", 0) == 0 or not np.isfinite(s["bias"]):
        return "-"
    prec = "-" if not np.isfinite(s["precision"]) else f"{s['precision']:.3g}"
    return f"{s['bias']:+.3g} ± {prec}{' *' if s['significant'] else ''}"


def _fregly_cell(v) -> str:
    return f"{v[0]:+.3g} ± {v[1]:.3g}{' *' if v[2] else ''}"


def format_table(report: dict) -> str:
    """The report as markdown: targets, edge bias before/after, accuracy per set, speed, timings."""
    from recon.accuracy import DOFS

    m = report["machine"]
    load = m.get("load_average")
    lines = [
        "# fluorokin bench pose",
        "",
        f"{report['images']} images per set ({report['slow_images']} for optimisers other than lm/auto), "
        f"{report['image_size'][0]}x{report['image_size'][1]} px, subjects {', '.join(map(str, report['subjects']))} "
        f"of the bone population; {m['cpu_count']} CPUs, {m['platform']}"
        + (f", load average at the end {load[0]:.1f}" if load else "")
        + f"; {report['seconds']:.0f} s in all. Timings are wall-clock upper bounds when the machine is shared.",
        "",
        f"Errors: {report['error_frame']}. Starts: truth perturbed by uniform ±3 mm (x, y), ±20 mm (z), ±4 deg "
        "(seeded). Cells: bias ± precision (mean ± SD over all images, none removed); * = bias non-zero "
        "(one-sample t-test, p < 0.05).",
        "",
        "## Targets",
        "",
        "| target | limit | measured | pass | note |",
        "|---|---|---|---|---|",
    ]
    for t in report["targets"]:
        ok = "-" if t["pass"] is None else ("yes" if t["pass"] else "**NO**")
        lines.append(f"| {t['target']} | {t['limit']} | {t['measured']} | {ok} | {t['note']} |")
    cal = report["edge_offset_calibration"]
    lines += ["", "## Edge bias (item 6)", "",
              "Calibration (true poses, separate images): offset of the image's sub-pixel edges from the projected "
              "true outline, px, positive = inside the outline.", "",
              "| modality | outline median | p25 | p75 | femur / tibia median | points | edge_offset_px calibrated (femur, tibia) | mean z error from the truth before -> after |",
              "|---|---|---|---|---|---|---|---|"]
    for mod, c in cal.items():
        rc = c["registration_calibration"]
        lines.append(f"| {mod} | {c['outline_median_px']:.2f} | {c['p25_px']:.2f} | {c['p75_px']:.2f} | "
                     f"{c['per_bone_outline_median_px']['femur']:.2f} / {c['per_bone_outline_median_px']['tibia']:.2f} | "
                     f"{c['points']} | {c['edge_offset_px']['femur']:.2f}, {c['edge_offset_px']['tibia']:.2f} | "
                     + "; ".join(f"{b} {r['mean_z_error_mm'][0]:+.2f} -> {min(r['mean_z_error_mm'], key=abs):+.2f} mm"
                                 for b, r in rc.items()) + " |")
    lines += ["", "Calibration: the outline median is where the edges lie; registering the calibration images from "
                  "the truth with it and with 0.3 px more, the secant step to zero mean z error gives each bone's "
                  "edge_offset_px (used for every registration below)."]
    for sec in report["edge_bias"]:
        lines += ["", f"Before/after, set {sec['set']} ({SETS[sec['set']][2]}), "
                      f"{'single-plane' if sec['views'] == 1 else 'biplane'}, optimiser {sec['method']}:", "",
                  "| correction | bone | " + " | ".join(_DOF_HEAD) + " | scale | gross |",
                  "|---|---|" + "---|" * (len(DOFS) + 2)]
        for label, per in sec["variants"].items():
            for b, r in per.items():
                sc = "-" if r["scale_mean"] is None else (
                    f"{r['scale_mean']:.4f}" + ("" if r["scale_sd"] is None else f" ± {r['scale_sd']:.4f}"))
                lines.append(f"| {label} | {b} | " + " | ".join(_bp(r["dofs"].get(d, {})) for d in DOFS)
                             + f" | {sc} | {r['gross']}/{r['n']} |")
    lines += ["", "## Accuracy per image set", ""]
    for key, row in report["accuracy"].items():
        s, v = key.split("/")
        lines += [f"Set {s} ({SETS[s][2]}), {'single-plane' if v == '1' else 'biplane'}:", "",
                  "| optimiser | bone | n | " + " | ".join(_DOF_HEAD) + " | s/frame | ms/eval | gross | flagged |",
                  "|---|---|---|" + "---|" * (len(DOFS) + 4)]
        for meth, per in row.items():
            for b, r in per.items():
                if r["n"] == 0:
                    continue
                nflag = sum(r["flags"].values())
                lines.append(f"| {meth} | {b} | {r['n']} | " + " | ".join(_bp(r["dofs"][d]) for d in DOFS)
                             + f" | {r['median_s_per_frame']:.2f} | {r['median_ms_per_evaluation']:.2f} | {r['gross']} | "
                             f"{nflag} |")
        if v == "1" and s in FREGLY_TABLE2:
            for b in BONES:
                lines.append(f"| Fregly 2005 Table 2 set {s} | {b} | ~30 | "
                             + " | ".join(_fregly_cell(FREGLY_TABLE2[s][b][d]) for d in DOFS) + " | | | | |")
        lines.append("")
    sp = report.get("speed")
    if sp:
        lines += ["## Speed", "",
                  f"Deep knee bend of subject {sp['subject']}, {sp['frames']} frames, single-plane; options "
                  f"{sp['options']}, edge offset {sp['edge_offset_px']:g} px.", "",
                  "| what | median | p90 | target | pass | max error |", "|---|---|---|---|---|---|"]
        for b, st in sp["neighbour_ms"].items():
            e = sp["neighbour_errors"][b]
            lines.append(f"| re-register from the neighbour's pose, {b} | {st['median_ms']:.1f} ms | {st['p90_ms']:.1f} ms | "
                         f"{st['target_ms']:g} ms | {'yes' if st['meets_target'] else '**NO**'} | "
                         f"{e['max_translation_mm']:.2f} mm, {e['max_rotation_deg']:.2f} deg; CPU time median "
                         f"{sp.get('neighbour_cpu_median_ms', {}).get(b, math.nan):.1f} ms |")
        e = sp["track_errors"]
        lines.append(f"| track {sp['frames']} frames, femur + tibia jointly | {sp['track_s']:.1f} s total "
                     f"({sp['track_evidence_s']:.1f} s edge evidence) | | {sp['track_target_s']:g} s | "
                     f"{'yes' if sp['track_s'] <= sp['track_target_s'] else '**NO**'} | femur "
                     f"{e['femur']['max_translation_mm']:.2f} mm, {e['femur']['max_rotation_deg']:.2f} deg; tibia "
                     f"{e['tibia']['max_translation_mm']:.2f} mm, {e['tibia']['max_rotation_deg']:.2f} deg; "
                     f"{sp['track_frames_flagged']} frames flagged; CPU time {sp.get('track_cpu_s', math.nan):.1f} s |")
        lines.append("")
    header = ["Registration wall time per bone and frame (ms)"]
    lines += ["## Timings", "", "```", results_table(report, header, first_column="set_views method bone"), "```"]
    return "\n".join(lines)
