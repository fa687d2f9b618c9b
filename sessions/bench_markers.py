"""``fluorokin bench markers``: calibration and marker-based registration on synthetic beaded bones.

What it measures (all on synthetic images with known truth, default noise of
:class:`recon.synth.SynthSettings`; a biplane rig of :func:`recon.synth.fluoroscope_cameras`
with image-intensifier pincushion ``k1 = 1`` -- the corners move by 5.5 px):

1. **Beads** (issue 7 item 1): centre error of :func:`recon.beads.detect_beads` against the
   beads' projected centres, on a bead-grid exposure (plate only) and on the plate seen
   through the knee (the KPCA paper's per-frame grid: beads on bone edges and in dark bone);
   missed and spurious beads.
2. **Distortion** (item 2): RMS / max residual over the frame after correction
   (:func:`recon.distortion.warp_error_px`, a residual homography removed) for the
   polynomial, LWM and thin-plate warps and the Brown-Conrady fit.
3. **Calibration** (item 3): a 40-bead cube in both views, identified from a nominal rig
   2 deg / 15 mm / 3 % off, calibrated by DLT + bundle adjustment on warp-corrected
   centres: reprojection RMS, focal length and source position errors.
4. **Markers** (item 4; Zhang et al. 2023, Tables 1 and 2): a knee (the bone population's
   mean when its wheel is cached, else the procedural phantom) with 7 steel beads glued on
   the femur and 6 on the tibia (3 mm, as Zhang's printed bones), a deep knee bend of
   ``epochs`` frames. Per epoch and bone the beads are detected in both views, identified
   without a pose (:func:`recon.markers.identify_markers`) and registered by RSA
   (triangulation + Horn) and by the one-step projection least squares on the same
   observations; Table 1 is the RMS residual in pixels, Table 2 the one-step's mean
   precision per DOF (and, because the truth is known here, the actual RMS error).
   All of it runs on the *calibrated* cameras (items 2-3), as a lab would.
5. **Model-based vs marker-based** (item 5; Zhang section 3.1.2, Tables 3, 5, 6): with the
   marker solution as ground truth, :func:`recon.register.register_frame` registers the
   bone models (given a 1 % scale error, as a segmentation would have, so that the scale
   factor has something to find) from a start 2 mm / 2 deg (1 SD per DOF) off, rigid (the
   engine's default multi-start), then with the scale factor from the rigid result (one
   start); per-DOF differences (mean, SD, RMS) and the 3-D bead reconstruction error.

The report has the shape of :func:`sessions.bench.bench_render`'s (``machine``,
``library_versions``, ``runs``, ``results`` {name: median_ms, p90_ms, min_ms, target_ms,
meets_target}) plus ``tables``; :func:`format_table` prints it.
"""

from __future__ import annotations

import os
import platform
import time

import numpy as np

from .bench import _versions, results_table, time_ms, timing_stats

__all__ = ["MARKER_TARGETS_MS", "bench_markers", "format_table"]

#: Median targets (ms) on the 2-core benchmark machine, 640 x 480 frames.
MARKER_TARGETS_MS = {
    "detect_beads": 400.0,
    "fit_grid_distortion": 250.0,
    "calibrate_biplane": 1000.0,
    "identify_markers": 100.0,
    "rsa": 5.0,
    "one_step": 20.0,
}

_DOFS = ("X_mm", "Y_mm", "Z_mm", "omega_deg", "phi_deg", "kappa_deg")


def _knee(use_population: bool):
    """``(knee, source)``: the population mean knee when its wheel is cached (never downloads), else the phantom."""
    if use_population:
        try:
            from . import population

            if (population.default_cache_dir() / population.WHEEL_NAME).is_file():
                from recon.knee import knee_from_population

                pops = population.load_population(bones=("femur", "tibia", "fibula"), side="right")
                return knee_from_population(pops, "mean"), "bone population mean knee (articulated-ssm 0.2.0, cached)"
            why = "the population wheel is not cached"
        except Exception as exc:  # a benchmark falls back rather than fails; the report says why
            why = f"the population could not be read ({type(exc).__name__}: {exc})"
    else:
        why = "not asked for"
    from recon.phantom import phantom_knee

    return phantom_knee(), f"procedural phantom knee (recon.phantom): {why}"


def _match_stats(detected, truth):
    from scipy.spatial import cKDTree

    if len(detected) == 0:
        return {"found": 0, "truth": int(len(truth)), "missed": int(len(truth)), "extra": 0}
    dist, _ = cKDTree(detected).query(truth)
    back, _ = cKDTree(truth).query(detected)
    ok = dist < 1.5
    e = dist[ok]
    return {"found": int(len(detected)), "truth": int(len(truth)), "missed": int((~ok).sum()),
            "extra": int((back >= 1.5).sum()), "median_px": float(np.median(e)), "p90_px": float(np.percentile(e, 90)),
            "max_px": float(e.max()), "rms_px": float(np.sqrt(np.mean(e ** 2)))}


def _relative_dofs(est, ref, centre_model) -> np.ndarray:
    """(X, Y, Z) difference of the model centre (world mm) and (omega, phi, kappa) of est * ref^-1 (deg)."""
    from recon.markers import cardan_angles_deg

    c = np.asarray(centre_model, float)[None]
    dt = est.apply(c)[0] - ref.apply(c)[0]
    return np.concatenate([dt, cardan_angles_deg(est.rotation @ ref.rotation.T)])


def _dof_table(diffs: np.ndarray) -> dict:
    d = np.asarray(diffs, float).reshape(-1, 6)
    return {"mean": dict(zip(_DOFS, d.mean(axis=0).tolist())), "sd": dict(zip(_DOFS, d.std(axis=0, ddof=1 if len(d) > 1 else 0).tolist())),
            "rms": dict(zip(_DOFS, np.sqrt(np.mean(d ** 2, axis=0)).tolist())), "epochs": int(len(d))}


def bench_markers(runs: int = 20, epochs: int = 12, *, seed: int = 0, use_population: bool = True,
                  model_based: bool = True, model_epochs: int | None = 6, bead_diameter_mm: float = 3.0,
                  model_scale_error: float = 1.01, registration: dict | None = None, echo=None) -> dict:
    """Run the benchmark (see the module notes); returns a JSON-ready report.

    ``runs``: timing repetitions; ``epochs``: frames of the beaded knee; ``model_epochs``: how
    many of them get the model-based registration (default 6; None: all; 0 or ``model_based=False``
    skips item 5); ``registration``: extra :class:`recon.register.RegistrationOptions` fields for
    item 5; ``echo``: a progress printer (e.g. ``print``) or None.
    """
    from scipy.spatial.transform import Rotation

    from recon.beads import BeadDetectionSettings, detect_beads
    from recon.calibrate import calibrate_biplane, match_object
    from recon.camera import Camera, Distortion
    from recon.distortion import GridSpec, fit_grid_distortion, warp_error_px
    from recon.markers import identify_markers, one_step, rsa
    from recon.motion import knee_motion
    from recon.pose import Pose
    from recon.synth import FluoroscopeSettings, SynthSettings, fluoroscope_cameras, soft_tissue_capsules, synth_bone
    from recon.synth_markers import bead_image, calibration_cube, grid_plate, place_beads

    runs, epochs = int(runs), int(epochs)
    if runs < 1 or epochs < 2:
        raise ValueError(f"need runs >= 1 and epochs >= 2, got {runs} and {epochs}")
    say = echo or (lambda *_: None)
    t_start = time.perf_counter()
    rig = FluoroscopeSettings()
    true_cams = [c.with_distortion(Distortion(k1=1.0, p1=0.0005, p2=-0.0003)) for c in fluoroscope_cameras(2, rig)]
    quiet = SynthSettings(soft_tissue=None)
    settings = SynthSettings()
    grid_settings = BeadDetectionSettings.for_radius(2.6)
    timings = {}

    # -- 1-2: grid exposures, bead centres, distortion ---------------------------------------
    say("calibration: grid exposures")
    warps, grid_tables = {}, {}
    for k, cam in enumerate(true_cams):
        plate = grid_plate(cam)
        truth = cam.project(plate.positions_mm)
        img = bead_image(cam, plate, quiet, rng=[seed, 100, k]).image
        det = detect_beads(img, grid_settings)
        stats = _match_stats(det.centres_px, truth)
        pinhole = cam.with_distortion(None)
        per_method = {}
        for method in ("polynomial", "lwm", "tps"):
            cal = fit_grid_distortion([det], GridSpec(40, 40, 15.0), image_size=cam.image_size, camera=pinhole,
                                      method=method)
            per_method[method] = warp_error_px(cal.warp.undistort_points, cam)
            if method == "polynomial":
                warps[cam.name] = cal
        brown_cam = warps[cam.name].apply_to(pinhole)
        per_method["brown_conrady"] = warp_error_px(brown_cam.undistort_pixels, cam)
        grid_tables[cam.name] = {"beads": stats, "distortion": per_method,
                                 "brown": [float(v) for v in brown_cam.distortion.coefficients],
                                 "true_brown": [float(v) for v in cam.distortion.coefficients]}
        if k == 0:
            timings["detect_beads"] = timing_stats(time_ms(lambda: detect_beads(img, grid_settings), runs),
                                                   MARKER_TARGETS_MS["detect_beads"])
            timings["fit_grid_distortion"] = timing_stats(
                time_ms(lambda: fit_grid_distortion([det], GridSpec(40, 40, 15.0), image_size=cam.image_size,
                                                    camera=pinhole), runs), MARKER_TARGETS_MS["fit_grid_distortion"])

    knee, knee_source = _knee(use_population)
    say(f"knee: {knee_source}")
    meshes = knee.meshes()
    bones = {name: synth_bone(mesh, settings) for name, mesh in meshes.items()}
    motion = knee_motion("dkb", knee, epochs, seed=seed, cameras=true_cams, knee_position_mm=rig.knee_position_mm,
                         view_yaw_deg=rig.biplane_angle_deg / 2.0)

    # the KPCA per-frame grid: the plate seen through the knee (first frame)
    poses0 = motion.poses(0)
    caps0 = soft_tissue_capsules(knee, poses0["femur"], poses0["tibia"], settings.soft_tissue)
    through = {}
    for k, cam in enumerate(true_cams):
        plate = grid_plate(cam)
        img = bead_image(cam, plate, settings, bones=[(bones[n], poses0[n]) for n in bones], capsules=caps0,
                         rng=[seed, 200, k]).image
        through[cam.name] = _match_stats(detect_beads(img, grid_settings).centres_px, cam.project(plate.positions_mm))

    # -- 3: biplane cube --------------------------------------------------------------------
    say("calibration: biplane cube")
    cube = calibration_cube(true_cams, n_beads=40, size_mm=120.0, seed=seed + 3)
    obj_to_world = np.eye(4)
    obj_to_world[:3, :3] = Rotation.from_euler("xyz", [10, 20, 5], degrees=True).as_matrix()
    obj_to_world[:3, 3] = rig.knee_position_mm
    points_obj = (cube.positions_mm - obj_to_world[:3, 3]) @ obj_to_world[:3, :3]
    observations = []
    for k, cam in enumerate(true_cams):
        img = bead_image(cam, cube, quiet, rng=[seed, 300, k]).image
        det = detect_beads(img, grid_settings)
        ideal = warps[cam.name].warp.undistort_points(det.centres_px)
        off = np.eye(4)
        off[:3, :3] = Rotation.from_euler("xyz", [2, -2, 1.5], degrees=True).as_matrix()
        off[:3, 3] = [5.0, -4.0, 15.0]
        nominal = Camera(cam.width, cam.height, cam.fx * 1.03, cam.fy * 1.03, cam.cx + 5, cam.cy - 5,
                         world_to_camera=off @ cam.world_to_camera @ obj_to_world, name=cam.name,
                         pixel_pitch_mm=cam.pixel_pitch_mm)
        m = match_object(points_obj, ideal, nominal)
        observations.append((m.object_index, ideal[m.detection_index]))
    sizes = [c.image_size for c in true_cams]
    bc = calibrate_biplane(points_obj, observations, sizes, names=[c.name for c in true_cams], square_pixels=True)
    timings["calibrate_biplane"] = timing_stats(
        time_ms(lambda: calibrate_biplane(points_obj, observations, sizes, square_pixels=True), max(1, runs // 4)),
        MARKER_TARGETS_MS["calibrate_biplane"])
    cams = [warps[c.name].apply_to(est) for c, est in zip(true_cams, bc.cameras)]
    # the calibrated world (camera 1 as calibrated) vs the true one
    true_to_cal = bc.object_to_world @ np.linalg.inv(obj_to_world)
    # 3-D accuracy of the calibrated rig: points through the cube's volume, observed by the true
    # (distorted) cameras, triangulated with the calibrated ones
    from recon.markers import triangulate

    test_world = rig.knee_position_mm + np.random.default_rng(seed + 5).uniform(-60, 60, (300, 3))
    test_obs = np.stack([c.project(test_world) for c in true_cams], axis=1)
    rec, _ = triangulate(cams, test_obs)
    test_cal = test_world @ true_to_cal[:3, :3].T + true_to_cal[:3, 3]
    err3d = np.linalg.norm(rec - test_cal, axis=1)
    cube_table = {"beads": int(len(points_obj)), "size_mm": 120.0, "rms_px": [float(r) for r in bc.rms_px],
                  "dlt_rms_px": [float(r) for r in bc.dlt_rms_px], "cameras": {},
                  "reconstruction_rms_mm": float(np.sqrt(np.mean(err3d ** 2))), "reconstruction_max_mm": float(err3d.max())}
    for est, true in zip(cams, true_cams):
        cube_table["cameras"][true.name] = {
            "focal_error_percent": float(100 * (est.fx - true.fx) / true.fx),
            "principal_point_error_px": float(np.hypot(est.cx - true.cx, est.cy - true.cy)),
            "source_error_mm": float(np.linalg.norm(est.source_position_mm - true.source_position_mm)),
            "axis_error_deg": float(np.degrees(np.arccos(np.clip(est.viewing_direction @ true.viewing_direction, -1, 1))))}

    # -- 4: beaded bones, RSA vs one-step -----------------------------------------------------
    # beads glued within 45 mm of each bone's origin (epicondyle midpoint, plateau centre): in view
    bead_models = {"femur": place_beads(meshes["femur"], 7, seed=seed + 11, diameter_mm=bead_diameter_mm, region_mm=45.0),
                   "tibia": place_beads(meshes["tibia"], 6, seed=seed + 12, diameter_mm=bead_diameter_mm, region_mm=45.0)}
    bead_settings = BeadDetectionSettings.for_radius(0.5 * bead_diameter_mm * true_cams[0].fx / rig.source_to_knee_mm)
    per_bone = {b: {"rsa": [], "one_step": [], "one_step_rematched": [], "std": [], "err": [], "rsa_err": [],
                    "identified": [], "rejected": [], "fits": []} for b in bead_models}
    frames = []
    say(f"markers: {epochs} epochs")
    sample = None
    for e in range(epochs):
        poses = motion.poses(e)
        caps = soft_tissue_capsules(knee, poses["femur"], poses["tibia"], settings.soft_tissue)
        world_beads = [bead_models[b].transformed(poses[b]) for b in bead_models]
        images, dets = [], []
        for k, cam in enumerate(true_cams):
            img = bead_image(cam, world_beads, settings, bones=[(bones[n], poses[n]) for n in bones], capsules=caps,
                             rng=[seed, e, k]).image
            images.append(img)
            dets.append(detect_beads(img, bead_settings).centres_px)
        frames.append((images, dets, poses))
        for b, model in bead_models.items():
            rec = per_bone[b]
            try:
                obs, pose0 = identify_markers(model.positions_mm, cams, dets)
            except ValueError as exc:
                rec["fits"].append(None)
                say(f"  epoch {e} {b}: not identified ({exc})")
                continue
            a = rsa(model.positions_mm, cams, obs)
            o = one_step(model.positions_mm, cams, obs)
            r = one_step(model.positions_mm, cams, detections=dets, initial=o.pose)
            rec["rsa"].append(a.residuals_px[a.used])
            rec["one_step"].append(o.residuals_px[a.used])
            rec["one_step_rematched"].append(r.residuals_px[r.used])
            rec["std"].append([r.std[d] for d in _DOFS])
            truth = Pose(true_to_cal @ poses[b])  # the true pose in the calibrated world
            c = model.positions_mm.mean(axis=0)
            rec["err"].append(_relative_dofs(r.pose, truth, c))
            rec["rsa_err"].append(_relative_dofs(a.pose, truth, c))
            rec["identified"].append(int(np.isfinite(obs[..., 0]).all(axis=1).sum()))
            rec["rejected"].append(int(r.rejected))
            rec["fits"].append(r)
            if sample is None:
                sample = (model.positions_mm, obs, dets, o.pose)
    if sample is not None:
        m_, obs_, dets_, pose_ = sample
        timings["identify_markers"] = timing_stats(time_ms(lambda: identify_markers(m_, cams, dets_), runs),
                                                   MARKER_TARGETS_MS["identify_markers"])
        timings["rsa"] = timing_stats(time_ms(lambda: rsa(m_, cams, obs_), runs), MARKER_TARGETS_MS["rsa"])
        timings["one_step"] = timing_stats(time_ms(lambda: one_step(m_, cams, obs_), runs), MARKER_TARGETS_MS["one_step"])

    def rms(chunks):
        v = np.concatenate(chunks) if chunks else np.zeros(0)
        return float(np.sqrt(np.mean(v ** 2))) if v.size else float("nan")

    table1, table2 = {}, {}
    for b, rec in per_bone.items():
        r_rsa, r_one, r_re = rms(rec["rsa"]), rms(rec["one_step"]), rms(rec["one_step_rematched"])
        table1[b] = {"beads": int(len(bead_models[b].positions_mm)), "epochs": len(rec["rsa"]),
                     "identified_mean": float(np.mean(rec["identified"])) if rec["identified"] else 0.0,
                     "rsa_rms_px": r_rsa, "one_step_rms_px": r_one,
                     "improvement_percent": float(100 * (r_rsa - r_one) / r_rsa) if r_rsa > 0 else float("nan"),
                     "one_step_rematched_rms_px": r_re, "rejected_observations": int(np.sum(rec["rejected"]))}
        err = np.array(rec["err"]).reshape(-1, 6)
        rsa_err = np.array(rec["rsa_err"]).reshape(-1, 6)
        table2[b] = {"precision": dict(zip(_DOFS, np.mean(np.array(rec["std"]).reshape(-1, 6), axis=0).tolist())),
                     "error_rms_one_step": dict(zip(_DOFS, np.sqrt(np.mean(err ** 2, axis=0)).tolist())),
                     "error_rms_rsa": dict(zip(_DOFS, np.sqrt(np.mean(rsa_err ** 2, axis=0)).tolist()))}

    # -- 5: model-based vs marker-based ------------------------------------------------------
    model_tables = None
    n_model = epochs if model_epochs is None else min(int(model_epochs), epochs)
    if model_based and n_model > 0:
        model_tables = _model_based(frames[:n_model], per_bone, bead_models, meshes, cams, model_scale_error, seed, say,
                                    dict(registration or {}))

    return {
        "benchmark": "markers",
        "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(),
                    "processor": platform.processor() or platform.machine()},
        "library_versions": _versions(),
        "runs": runs,
        "epochs": epochs,
        "knee": knee_source,
        "bead_diameter_mm": float(bead_diameter_mm),
        "image_size": list(true_cams[0].image_size),
        "results": timings,
        "tables": {
            "beads": {"grid": {n: t["beads"] for n, t in grid_tables.items()}, "grid_through_knee": through},
            "distortion": {n: {"residual": t["distortion"], "brown": t["brown"], "true_brown": t["true_brown"]}
                           for n, t in grid_tables.items()},
            "calibration": cube_table,
            "table1_rms_px": table1,
            "table2_precision": table2,
            "model_vs_marker": model_tables,
        },
        "seconds": time.perf_counter() - t_start,
    }


def _model_based(frames, per_bone, bead_models, meshes, cams, scale_error, seed, say, extra_options: dict) -> dict:
    """Zhang section 3.1.2: model-based registration against the marker solution as ground truth."""
    from scipy.spatial.transform import Rotation

    from recon.costs import frame_evidence
    from recon.mesh import SurfaceMesh
    from recon.pose import Pose
    from recon.register import RegistrationOptions, register_frame

    names = ("femur", "tibia")
    # the models carry a segmentation-like scale error about their centroids
    models = {}
    for n in names:
        v = meshes[n].vertices
        c = v.mean(axis=0)
        models[n] = SurfaceMesh(c + float(scale_error) * (v - c), meshes[n].faces, name=f"{n} model")
    rng = np.random.default_rng(seed + 99)
    out = {}
    rigid_poses: dict = {}
    for label, fit_scale in (("rigid", False), ("scale", True)):
        diffs = {n: [] for n in names}
        beads3d = {n: [] for n in names}
        scales = {n: [] for n in names}
        secs = []
        per_epoch = []
        for e, (images, _dets, _poses) in enumerate(frames):
            ref = {n: per_bone[n]["fits"][e] for n in names}
            if any(r is None for r in ref.values()):
                continue
            views = [frame_evidence(img, cam) for img, cam in zip(images, cams)]
            opts = {"contour": "all", **extra_options, "fit_scale": fit_scale}
            if fit_scale:
                # the scale fit starts from the rigid result (a two-stage fit: with its own multi-start
                # the scale lets mirrored and tilted starts shrink onto the outline)
                init = rigid_poses[e]
                opts.setdefault("starts", "single")
            else:
                init = {}
                for n in names:  # a start 2 mm / 2 deg (1 sigma per DOF) off the marker solution
                    d = rng.normal(0, 2.0, 6)
                    p = ref[n].pose
                    r = Rotation.from_euler("xyz", d[3:], degrees=True).as_matrix() @ p.rotation
                    c = models[n].vertices.mean(axis=0)
                    t = p.apply(c[None])[0] + d[:3] - r @ c
                    init[n] = Pose.from_rt(r, t)
            t0 = time.perf_counter()
            res = register_frame({n: models[n] for n in names}, views, init, options=RegistrationOptions(**opts))
            secs.append(time.perf_counter() - t0)
            if not fit_scale:
                rigid_poses[e] = dict(res.poses)
            for n in names:
                s = 1.0 if res.scales is None else float(res.scales[n])
                cm = np.asarray(res.centres_mm.get(n, models[n].vertices.mean(axis=0)), float)
                m = bead_models[n].positions_mm
                placed = res.poses[n].apply(cm + s * (m - cm))
                marker_beads = ref[n].bead_positions_mm(m)
                # per-DOF difference at the beads' centroid (near the joint, where the bone is seen)
                cb = m.mean(axis=0)
                dt = res.poses[n].apply((cm + s * (cb - cm))[None])[0] - ref[n].pose.apply(cb[None])[0]
                from recon.markers import cardan_angles_deg

                dr = cardan_angles_deg(res.poses[n].rotation @ ref[n].pose.rotation.T)
                diffs[n].append(np.concatenate([dt, dr]))
                scales[n].append(s)
                beads3d[n].append(placed - marker_beads)
            per_epoch.append({"epoch": e, "flags": list(res.flags), "converged": bool(res.converged),
                              "cost": float(res.cost),
                              **{n: {"dofs": [float(v) for v in diffs[n][-1]], "scale": scales[n][-1]} for n in names}})
            say(f"  model-based {label}: epoch {e} in {secs[-1]:.1f} s" + (f" flags {res.flags}" if res.flags else "")
                + "".join(f"; {n}: |dt| {np.linalg.norm(diffs[n][-1][:3]):.2f} mm, |dr| "
                          f"{np.linalg.norm(diffs[n][-1][3:]):.2f} deg, scale {scales[n][-1]:.4f}" for n in names))
        tab = {}
        for n in names:
            d3 = np.concatenate(beads3d[n]) if beads3d[n] else np.zeros((0, 3))
            tab[n] = {"dofs": _dof_table(np.array(diffs[n])) if diffs[n] else None,
                      "scale_mean": float(np.mean(scales[n])) if scales[n] else None,
                      "scale_sd": float(np.std(scales[n])) if scales[n] else None,
                      "beads_3d_rms_mm": {"x": float(np.sqrt(np.mean(d3[:, 0] ** 2))) if len(d3) else None,
                                          "y": float(np.sqrt(np.mean(d3[:, 1] ** 2))) if len(d3) else None,
                                          "z": float(np.sqrt(np.mean(d3[:, 2] ** 2))) if len(d3) else None,
                                          "distance": float(np.sqrt(np.mean(np.sum(d3 ** 2, axis=1)))) if len(d3) else None}}
        out[label] = {"bones": tab, "seconds_per_frame": float(np.median(secs)) if secs else None,
                      "epochs": len(secs), "per_epoch": per_epoch}
    out["model_scale_error"] = float(scale_error)
    out["options"] = {"contour": "all", **extra_options}
    return out


# ---------------------------------------------------------------------------------------------
# Printing
# ---------------------------------------------------------------------------------------------
def _f(v, fmt="{:.3f}"):
    return "-" if v is None or (isinstance(v, float) and not np.isfinite(v)) else fmt.format(v)


def format_table(report: dict) -> str:
    """The timing table (:func:`sessions.bench.results_table`) and the accuracy tables, fixed width."""
    machine = report["machine"]
    t = report["tables"]
    header = [
        f"markers benchmark: {report['epochs']} epochs of a deep knee bend, biplane "
        f"{report['image_size'][0]}x{report['image_size'][1]}, {report['bead_diameter_mm']:g} mm steel beads",
        f"knee: {report['knee']}",
        f"{report['runs']} runs, {machine['cpu_count']} CPUs, {machine['platform']}",
    ]
    lines = [results_table(report, header), ""]
    lines.append("Bead centres (detected vs projected truth)")
    lines.append(f"{'image':<24}{'found':>7}{'truth':>7}{'missed':>8}{'extra':>7}{'median px':>11}{'p90 px':>9}{'max px':>9}")
    for kind, rows in (("grid plate", t["beads"]["grid"]), ("grid through knee", t["beads"]["grid_through_knee"])):
        for cam, s in rows.items():
            lines.append(f"{kind + ' ' + cam:<24}{s['found']:>7}{s['truth']:>7}{s['missed']:>8}{s['extra']:>7}"
                         f"{_f(s.get('median_px')):>11}{_f(s.get('p90_px')):>9}{_f(s.get('max_px')):>9}")
    lines += ["", "Distortion residual over the frame after correction (px; a residual homography removed)"]
    lines.append(f"{'camera':<8}{'uncorrected':>13}{'polynomial':>14}{'lwm':>14}{'tps':>14}{'brown':>14}")
    for cam, d in t["distortion"].items():
        r = d["residual"]
        row = f"{cam:<8}{r['polynomial']['uncorrected_rms_px']:>6.2f}/{r['polynomial']['uncorrected_max_px']:<6.2f}"
        for m in ("polynomial", "lwm", "tps", "brown_conrady"):
            row += f"{r[m]['rms_px']:>8.3f}/{r[m]['max_px']:<5.2f}"
        lines.append(row)
    lines.append("  (RMS/max; Brown k1..k3 fitted " + "; ".join(
        f"{cam}: {', '.join(f'{v:.3g}' for v in d['brown'])}" for cam, d in t["distortion"].items())
        + f"; true {', '.join(f'{v:.3g}' for v in next(iter(t['distortion'].values()))['true_brown'])})")
    c = t["calibration"]
    lines += ["", f"Biplane calibration from a {c['beads']}-bead {c['size_mm']:g} mm cube (DLT + bundle adjustment, "
                  "square pixels, warp-corrected centres)",
              f"  3-D reconstruction through the cube's volume: {c['reconstruction_rms_mm']:.3f} mm RMS, "
              f"{c['reconstruction_max_mm']:.3f} mm max (errors vs the true pinhole below include the homography "
              "by which the warp's ideal frame may differ)"]
    lines.append(f"{'camera':<8}{'reproj RMS px':>15}{'DLT RMS px':>12}{'focal err %':>13}{'pp err px':>11}"
                 f"{'source err mm':>15}{'axis err deg':>14}")
    for (cam, e), r, rd in zip(c["cameras"].items(), c["rms_px"], c["dlt_rms_px"]):
        lines.append(f"{cam:<8}{r:>15.3f}{rd:>12.3f}{e['focal_error_percent']:>13.3f}{e['principal_point_error_px']:>11.2f}"
                     f"{e['source_error_mm']:>15.2f}{e['axis_error_deg']:>14.3f}")
    lines += ["", "Table 1 - marker-based registration: RMS reprojection residual (px), both views, all epochs"]
    lines.append(f"{'bone':<8}{'beads':>6}{'epochs':>7}{'RSA':>9}{'one-step':>10}{'improvement':>13}"
                 f"{'re-matched+3sigma':>19}{'rejected':>10}")
    for b, r in t["table1_rms_px"].items():
        lines.append(f"{b:<8}{r['beads']:>6}{r['epochs']:>7}{_f(r['rsa_rms_px']):>9}{_f(r['one_step_rms_px']):>10}"
                     f"{_f(r['improvement_percent'], '{:.1f} %'):>13}{_f(r['one_step_rematched_rms_px']):>19}"
                     f"{r['rejected_observations']:>10}")
    lines += ["", "Table 2 - one-step precision per DOF (mean 1-sigma from the covariance) and actual RMS error vs truth (in the calibrated frame)",
              "  X, Y, Z: the beads' centroid in camera-1 axes (mm); omega, phi, kappa: M = R3(kappa) R2(phi) R1(omega) (deg)"]
    lines.append(f"{'bone':<8}{'':<18}" + "".join(f"{d:>11}" for d in _DOFS))
    for b, r in t["table2_precision"].items():
        for key, label in (("precision", "precision +/-"), ("error_rms_one_step", "error one-step"),
                           ("error_rms_rsa", "error RSA")):
            lines.append(f"{b:<8}{label:<18}" + "".join(f"{r[key][d]:>11.3f}" for d in _DOFS))
    mv = t.get("model_vs_marker")
    if mv:
        lines += ["", f"Tables 3/5 - model-based vs marker-based (ground truth) per DOF at the beads' centroid, model "
                      f"scale error {mv['model_scale_error']:g}: mean / SD / RMS"]
        lines.append(f"{'bone':<8}{'fit':<7}{'':<6}" + "".join(f"{d:>11}" for d in _DOFS) + f"{'scale':>9}")
        for label in ("rigid", "scale"):
            for b, r in mv[label]["bones"].items():
                if r["dofs"] is None:
                    continue
                for stat in ("mean", "sd", "rms"):
                    sc = _f(r["scale_mean"], "{:.4f}") if stat == "mean" and label == "scale" else ""
                    lines.append(f"{b:<8}{label:<7}{stat:<6}" + "".join(f"{r['dofs'][stat][d]:>11.3f}" for d in _DOFS)
                                 + f"{sc:>9}")
        for label in ("rigid", "scale"):
            flagged = [(pe["epoch"], pe["flags"]) for pe in mv[label].get("per_epoch", []) if pe["flags"]]
            if flagged:
                lines.append(f"  {label}: {len(flagged)} of {mv[label]['epochs']} epochs flagged by the registration: "
                             + "; ".join(f"epoch {e}: {', '.join(f)}" for e, f in flagged))
        lines += ["", "Table 6 - 3-D bead reconstruction accuracy, model-based vs marker-based (RMS mm)"]
        lines.append(f"{'bone':<8}{'fit':<7}{'x':>9}{'y':>9}{'z':>9}{'distance':>10}{'s/frame':>9}")
        for label in ("rigid", "scale"):
            for b, r in mv[label]["bones"].items():
                d = r["beads_3d_rms_mm"]
                lines.append(f"{b:<8}{label:<7}{_f(d['x']):>9}{_f(d['y']):>9}{_f(d['z']):>9}{_f(d['distance']):>10}"
                             f"{_f(mv[label]['seconds_per_frame'], '{:.1f}'):>9}")
    lines.append("")
    lines.append(f"total {report['seconds']:.1f} s")
    return "\n".join(lines)
