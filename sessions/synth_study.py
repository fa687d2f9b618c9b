"""A synthetic fluoroscopy study on disk: frames, calibrations, the true meshes and ``truth.json``.

Layout written by :func:`write_synth_study`::

    cam1/000000.tif ...        frames of camera 1 (and cam2/ for biplane)
    calibration/cam1.txt       MayaCam 2.0 (OpenCV K, R, t; camera 1's frame is the world)
    calibration/cam2.txt       MayaCam 2.0, biplane only
    calibration/cam1_jt.txt    JT_INTCALIB of camera 1 (the same camera; JointTrack frame)
    models/femur.ply ...       the subject's true femur, tibia, fibula, each in its own model frame
    models/mean_femur.ply ...  the population mean's bones, in their own model frames
    truth.json                 the ground truth (below)

Frames of the poses
-------------------
``frames[k].poses[bone]`` is the 4x4 model -> camera-1 pose in camera 1's **OpenCV
frame** (x right, y down, z along the beam, the X-ray source at the origin) -- the frame
of the MayaCam files (camera 1's extrinsics are the identity). ``frames[k].
pose_jointtrack_frame[bone]`` is the same pose in JointTrack's frame (source at the origin,
y up, beam along -z): ``diag(1, -1, -1, 1) @ pose``; with ``calibration/cam1_jt.txt`` and
``pose_jt_euler312[bone]`` (its ``x, y, z, z_rot, x_rot, y_rot``) ``fluorokin overlay``
reproduces the overlay. The fibula's pose is the tibia's (rigidly attached).

Model frames: each bone's anatomical frame (:mod:`recon.knee`: x anterior, y superior, z
to the subject's right; femur origin at the epicondyle midpoint, tibia origin at the plateau
centre; the fibula in the tibia's frame). ``model_frames[bone].population_to_model`` maps
the population's coordinates (``BonePopulation.subject_vertices(i)``) into the model frame.

Nothing here is derived from committed data: the meshes come from the bone population
downloaded at run time (never commit a study written from it).
"""

from __future__ import annotations

import json
import math
import shutil
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from recon.camera import JOINTTRACK_TO_OPENCV, jointtrack_camera
from recon.knee import knee_from_population
from recon.motion import MOTIONS, knee_motion
from recon.pose import Pose
from recon.synth import (
    BeadGridSettings, FluoroscopeSettings, SynthSettings, bead_grid, fluoroscope_cameras, pixel_rays,
    synth_bone, synthesize_knee,
)

from .atomic import atomic_write_text
from .calibration import write_calibration
from .images import write_image

__all__ = ["write_synth_study", "TRUTH_FORMAT", "TRUTH_VERSION", "IMAGE_FORMATS"]

TRUTH_FORMAT = "fluorokin-synth"
TRUTH_VERSION = 1
IMAGE_FORMATS = ("tif", "tiff", "png")
_BONES = ("femur", "tibia", "fibula")


def _check_subject(subject):
    if isinstance(subject, str):
        if subject != "mean":
            raise ValueError(f"subject must be a training-subject index 0..326 or 'mean', got {subject!r}")
        return subject
    if isinstance(subject, (bool, np.bool_)) or not isinstance(subject, (int, np.integer)):
        raise ValueError(f"subject must be a training-subject index 0..326 or 'mean', got {subject!r}")
    if subject < 0:
        raise ValueError(f"subject {subject} is out of range 0..326")
    return int(subject)


def _check_int(name: str, value, low: int) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) or value < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    return int(value)


def _prepare_out_dir(out_dir: Path) -> None:
    if out_dir.exists():
        if not out_dir.is_dir():
            raise ValueError(f"{out_dir} exists and is not a folder")
        contents = [p for p in out_dir.iterdir()]
        if contents:
            truth = out_dir / "truth.json"
            previous = None
            if truth.is_file():
                try:
                    previous = json.loads(truth.read_text()).get("format")
                except (OSError, ValueError):
                    previous = None
            if previous != TRUTH_FORMAT:
                raise ValueError(f"{out_dir} is not empty and holds no synthetic study; choose an empty or new folder")
            for sub in ("cam1", "cam2", "models", "calibration"):  # a previous synthetic study: replace it
                shutil.rmtree(out_dir / sub, ignore_errors=True)
    out_dir.mkdir(parents=True, exist_ok=True)


def _save_mesh(path: Path, mesh) -> None:
    try:
        from .models import save_mesh
    except ImportError:  # pragma: no cover - sessions.models is part of the package
        import trimesh

        path.parent.mkdir(parents=True, exist_ok=True)
        trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).export(path)
        return
    save_mesh(path, mesh)


def _matrix_list(m) -> list:
    return [[float(v) for v in row] for row in np.asarray(m, float)]


def _camera_json(camera, files: dict) -> dict:
    d = camera.distortion
    return {
        **files,
        "width": camera.width, "height": camera.height, "K": _matrix_list(camera.K),
        "world_to_camera": _matrix_list(camera.world_to_camera),
        "pixel_pitch_mm": camera.pixel_pitch_mm, "principal_distance_mm": camera.principal_distance_mm,
        "source_position_mm": camera.source_position_mm.tolist(),
        "viewing_direction": camera.viewing_direction.tolist(),
        "distortion": None if d is None else {"k1": d.k1, "k2": d.k2, "p1": d.p1, "p2": d.p2, "k3": d.k3},
    }


def _jsonable(value):
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    return value


def write_synth_study(
    out_dir,
    *,
    subject=0,
    motion: str = "dkb",
    frames: int = 60,
    views: int = 1,
    flat: bool = False,
    seed: int = 0,
    image_format: str = "tif",
    width: int = 640,
    height: int = 480,
    progress=None,
    settings: SynthSettings | None = None,
    fluoroscope: FluoroscopeSettings | None = None,
    beads: bool | BeadGridSettings = False,
    distortion_k1: float | None = None,
    cartilage_gap_mm: float = 4.0,
    side: str = "right",
    populations: dict | None = None,
) -> Path:
    """Write a synthetic fluoroscopy study folder and return its path.

    Parameters
    ----------
    subject : training subject index (0..326) of the bone population, or ``"mean"``.
    motion : ``"dkb"`` (deep knee bend), ``"stair"`` (stair rise) or ``"random"`` (Fregly random poses).
    frames : number of frames (>= 1). views : 1 (sagittal) or 2 (biplane).
    flat : flat-shaded silhouettes (Fregly image set 3) instead of thickness-based images.
    seed : makes the motion's random parts, the random poses and the noise reproducible.
    image_format : ``"tif"`` or ``"png"``. width, height : pixels.
    progress : ``callable(done, total)`` called after each image written (total = frames * views).
    settings : image formation (:class:`recon.synth.SynthSettings`); ``flat`` overrides its ``flat``.
    fluoroscope : the rig (:class:`recon.synth.FluoroscopeSettings`); ``width``/``height`` override its size.
    beads : True (or a :class:`recon.synth.BeadGridSettings`) adds a steel bead grid in front of each detector.
    distortion_k1 : image-intensifier pincushion (``k1 > 0``) for every camera (the calibration files
        stay pinhole; the coefficients are in truth.json).
    cartilage_gap_mm : the femoro-tibial gap the joint is seated with (both compartments).
    side : ``"right"`` or ``"left"`` knee (of the population; ignored when ``populations`` is given).
    populations : ``{"femur", "tibia", "fibula"} -> BonePopulation``; loaded (and downloaded once) if None.
    """
    t_start = time.perf_counter()
    subject = _check_subject(subject)
    if motion not in MOTIONS:
        raise ValueError(f"unknown motion {motion!r}; expected one of {', '.join(MOTIONS)}")
    frames = _check_int("frames", frames, 1)
    if isinstance(views, (bool, np.bool_)) or views not in (1, 2):
        raise ValueError(f"views must be 1 or 2, got {views!r}")
    seed = _check_int("seed", seed, 0)
    fmt = str(image_format).lower().lstrip(".")
    if fmt not in IMAGE_FORMATS:
        raise ValueError(f"image_format must be one of {', '.join(IMAGE_FORMATS)}, got {image_format!r}")
    width, height = _check_int("width", width, 16), _check_int("height", height, 16)
    if side not in ("right", "left"):
        raise ValueError(f"side must be 'right' or 'left', got {side!r}")
    if progress is not None and not callable(progress):
        raise ValueError("progress must be a callable(done, total) or None")

    rig = replace(fluoroscope or FluoroscopeSettings(), width=width, height=height)
    if distortion_k1 is not None:
        rig = replace(rig, distortion_k1=float(distortion_k1))
    settings = replace(settings or SynthSettings(), flat=bool(flat))
    bead_settings = beads if isinstance(beads, BeadGridSettings) else (BeadGridSettings() if beads else None)
    if bead_settings is not None:
        settings = replace(settings, beads=bead_settings)

    if populations is None:
        from .population import load_population

        populations = load_population(bones=_BONES, side=side)
    n_subjects = populations["femur"].n_subjects
    if subject != "mean" and not 0 <= subject < n_subjects:
        raise ValueError(f"subject {subject} is out of range 0..{n_subjects - 1}")

    out_dir = Path(out_dir)
    _prepare_out_dir(out_dir)

    mean_knee = knee_from_population(populations, "mean", cartilage_gap_mm=cartilage_gap_mm)
    knee = mean_knee if subject == "mean" else knee_from_population(
        populations, subject, mean_knee=mean_knee, cartilage_gap_mm=cartilage_gap_mm)
    cameras = fluoroscope_cameras(views, rig)
    yaw = rig.biplane_angle_deg / 2.0 if views == 2 else 0.0
    mot = knee_motion(motion, knee, frames, seed=seed, cameras=cameras, knee_position_mm=rig.knee_position_mm,
                      view_yaw_deg=yaw)
    meshes = knee.meshes()
    bones = {name: synth_bone(mesh, settings) for name, mesh in meshes.items()}
    grids = {cam.name: bead_grid(cam, bead_settings) for cam in cameras} if bead_settings is not None else {}
    rays = {cam.name: pixel_rays(cam) for cam in cameras} if (not settings.flat or grids) else {}

    # -- models and calibration --------------------------------------------------------------
    for name, mesh in meshes.items():
        _save_mesh(out_dir / "models" / f"{name}.ply", mesh)
    for name, mesh in mean_knee.meshes().items():
        _save_mesh(out_dir / "models" / f"mean_{name}.ply", mesh)
    camera_json = {}
    for cam in cameras:
        files = {"file": f"calibration/{cam.name}.txt"}
        write_calibration(out_dir / files["file"], cam, fmt="mayacam")
        if cam.name == "cam1":
            jt = jointtrack_camera(cam.principal_distance_mm, cam.pixel_pitch_mm, cam.width, cam.height)
            if not (np.isclose(jt.cx, cam.cx) and np.isclose(jt.cy, cam.cy) and np.isclose(jt.fx, cam.fx)):
                raise AssertionError("camera 1 is not representable as JT_INTCALIB")  # pragma: no cover
            files["jointtrack_file"] = "calibration/cam1_jt.txt"
            write_calibration(out_dir / files["jointtrack_file"], jt, fmt="jt_intcalib")
        camera_json[cam.name] = _camera_json(cam, files)

    # -- frames ------------------------------------------------------------------------------
    total = frames * views
    done = 0
    frame_json = []
    t_frames = time.perf_counter()
    for k in range(frames):
        poses = mot.poses(k)
        files = {}
        for ci, cam in enumerate(cameras):
            rng = np.random.default_rng([seed, k, ci])
            image = synthesize_knee(knee, bones, poses, cam, settings, beads=grids.get(cam.name), rng=rng,
                                    rays=rays.get(cam.name))
            rel = f"{cam.name}/{k:06d}.{fmt}"
            write_image(out_dir / rel, image.image)
            files[cam.name] = rel
            done += 1
            if progress is not None:
                progress(done, total)
        entry = {
            "index": k,
            "files": files,
            "poses": {b: _matrix_list(poses[b]) for b in _BONES if b in meshes},
            "pose_jointtrack_frame": {b: _matrix_list(JOINTTRACK_TO_OPENCV @ poses[b]) for b in _BONES if b in meshes},
            "pose_jt_euler312": {b: Pose(JOINTTRACK_TO_OPENCV @ poses[b]).as_jt_euler312().tolist()
                                 for b in _BONES if b in meshes},
            "flexion_deg": float(mot.flexion_deg[k]),
            "joint": asdict(mot.joint[k]),
        }
        if motion != "random":
            entry["law"] = {"internal_rotation_deg": float(mot.internal_rotation_deg[k]),
                            "rollback_mm": float(mot.rollback_mm[k])}
            entry["contact"] = asdict(knee.measure_contact(mot.joint[k]))
        else:
            entry["perturbation"] = mot.perturbations[k]
        frame_json.append(entry)
    t_end = time.perf_counter()

    # -- truth -------------------------------------------------------------------------------
    angle = None
    if views == 2:
        c = float(np.clip(cameras[0].viewing_direction @ cameras[1].viewing_direction, -1, 1))
        angle = math.degrees(math.acos(c))
    truth = {
        "format": TRUTH_FORMAT,
        "version": TRUTH_VERSION,
        "subject": subject,
        "side": knee.side,
        "motion": motion,
        "views": views,
        "flat": bool(settings.flat),
        "seed": seed,
        "n_frames": frames,
        "pose_frame": ("model -> camera 1's OpenCV frame (x right, y down, z along the beam, X-ray source at "
                       "the origin; the MayaCam frame, camera 1's extrinsics are the identity), mm. "
                       "pose_jointtrack_frame = diag(1,-1,-1,1) @ pose is the same pose in JointTrack's frame "
                       "(y up, beam along -z) for calibration/cam1_jt.txt; pose_jt_euler312 is that as "
                       "x,y,z (mm), z_rot,x_rot,y_rot (deg), R = Rz Rx Ry. The fibula's pose is the tibia's."),
        "model_frame": ("each bone's anatomical frame: x anterior, y superior, z to the subject's right; femur "
                        "origin at the epicondyle midpoint, tibia origin at the plateau centre; the fibula is in "
                        "the tibia's frame (see recon.knee)"),
        "biplane_angle_deg": angle,
        "cameras": camera_json,
        "models": {
            b: {"file": f"models/{b}.ply", "mean_file": f"models/mean_{b}.ply",
                "population_to_model": _matrix_list(np.linalg.inv(knee.model_to_source[b])),
                "mean_population_to_model": _matrix_list(np.linalg.inv(mean_knee.model_to_source[b]))}
            for b in meshes
        },
        "knee": {
            "cartilage_gap_mm": knee.cartilage_gap_mm,
            "epicondylar_width_mm": knee.epicondylar_width_mm,
            "neutral_joint": asdict(knee.neutral),
            "neutral_contact": asdict(knee.contact) if knee.contact is not None else None,
            "tibia_to_knee": _matrix_list(knee.tibia_to_knee),
            "femur_to_knee": _matrix_list(knee.femur_to_knee),
            "landmarks_mm": {k: v.tolist() for k, v in knee.landmarks_mm.items()},
            "joint_convention": ("tibia -> femur R = Rz(-flexion) Rx(s*adduction) Ry(s*internal), s = +1 right, "
                                 "-1 left (Grood & Suntay, scipy 'ZXY'); femur_origin_in_tibia_mm in the tibia's "
                                 "frame (anterior, superior, right)"),
        },
        "motion_parameters": mot.parameters,
        "settings": {"synthesis": asdict(settings), "fluoroscope": asdict(rig)},
        "beads": {name: grid.to_json() for name, grid in grids.items()} if grids else None,
        "frames": frame_json,
        "timing_s": {"total": t_end - t_start, "frames": t_end - t_frames},
    }
    if mot.nominal_poses:
        truth["nominal_poses"] = {b: _matrix_list(m) for b, m in mot.nominal_poses.items()}
    atomic_write_text(out_dir / "truth.json", json.dumps(_jsonable(truth), indent=1))
    return out_dir
