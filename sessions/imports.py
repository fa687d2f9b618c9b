"""Bringing data into a study: frames, calibrations, models, poses, and whole folders.

Everything is checked before anything is written: a failed import leaves no study
(:func:`create_study` builds the study in a hidden sibling folder and renames it into
place only when complete) or an unchanged study (:func:`import_poses` is one
transaction). Errors are :class:`StudyImportError` (a ``ValueError``) naming the file
and the problem.

Frames (``--camera NAME=FRAMES``)
    FRAMES is a folder of images (8/16-bit TIFF, PNG, JPEG, BMP; one frame per file;
    the frame number is the last run of digits in the file name, files are ordered by
    it and duplicates are refused), a multi-page TIFF (pages 0..K-1), or a video
    (``.avi .mp4 .mov .mkv .m4v .mpg .mpeg .wmv``, decoded with OpenCV to 8-bit grey,
    frames 0..K-1). Every frame is decoded while importing (truncated or corrupt files
    are refused), its size and type must match the camera's other frames, and all
    cameras must have the same number of frames (frame i of every camera is one
    instant). Files are copied byte for byte (single-image files) or written losslessly
    (TIFF pages as TIFF, video frames as PNG) into ``frames/<camera>/NNNNNN.<ext>``
    with their sha256, which :meth:`Study.open` checks.

Calibrations (``--calibration NAME=CAL``)
    JT_INTCALIB or MayaCam 2.0, detected from the content; one per camera. Camera 1
    (the first ``--camera``) defines the world frame (:func:`recon.camera.rebase_to_first_camera`).

Models (``--model BONE=MESH_OR_SSM``)
    A mesh file (STL, PLY, OBJ, OFF; mm), copied into ``models/``, or an SSM bone of the
    bone population: ``ssm:BONE[:SUBJECT]`` with BONE ``femur``, ``tibia`` or ``fibula``
    and SUBJECT ``mean`` (default) or a training-subject index 0-326, on the study's
    side (``--side``), e.g. ``--model femur=ssm:femur --model tibia=ssm:tibia:12``.
    The SSM mesh is written into the study as PLY (in the population's vertex order).
    Anatomical frames (``--acs BONE=SPEC``): ``auto`` (SSM landmarks for SSM bones,
    principal axes otherwise), ``ssm-landmarks``, ``principal-axes[:centroid|inferior|superior]``,
    ``model-axes[:+x+y+z]`` (signed model axes pointing anterior, superior, right),
    ``landmarks:FILE.json`` (picked points in model mm: femur ``hip_centre``,
    ``lateral_epicondyle``, ``medial_epicondyle``; tibia ``lateral_condyle``,
    ``medial_condyle``, ``ankle_centre`` or ``medial_malleolus`` + ``lateral_malleolus``,
    optional ``plateau_centre``), or ``none``.

Poses (:func:`import_poses`)
    JointTrack ``.jts`` / ``.jtak``, Autoscoper ``.tra``, and fluorokin's own CSV and
    JSON exports. A pose file's poses are model -> the named camera's frame (the
    JointTrack frame for a JT_INTCALIB camera, the OpenCV frame for a MayaCam camera;
    camera 1's frame is the world, so exports re-import through camera 1 unchanged).
    Rows map to study frames by index (row i = frame i) or by sequence frame number
    (row k = the frame whose number is k), chosen automatically when unambiguous.
    Conventions for the real data in ../shared/data (see their READMEs):
    ``subject0-jts`` (angles z, y in radians and x in degrees; ``X_cam = R X + (x, -y, -z)``
    in the OpenCV frame), ``subject0-jtak-femur`` / ``subject0-jtak-tibia`` (JointTrack Auto
    with the axis change ``X_jt = B X_stl + b``; approximate: fitted camera constants).

Folders (:func:`create_study_from_folder`)
    A study folder written by ``fluorokin synth`` (the truth is kept: ``evaluation/truth.json``
    and ``reference`` poses), ``jointtrack-kneel1`` and ``jointtrack-subject0-biplane``.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from recon import kinematics
from recon.camera import JOINTTRACK_TO_OPENCV, rebase_to_first_camera
from recon.pose import Pose

from .images import IMAGE_SUFFIXES, ImageFileError, read_image_stack, write_image
from .store import POSE_KINDS, Study, StudyError, _ranges, camera_to_json, sha256_file

__all__ = [
    "StudyImportError", "check_name", "scan_frames", "parse_model_spec", "create_study", "import_poses",
    "create_study_from_folder", "detect_folder", "VIDEO_SUFFIXES", "POSE_CONVENTIONS", "read_pose_file",
]

VIDEO_SUFFIXES = (".avi", ".mp4", ".mov", ".mkv", ".m4v", ".mpg", ".mpeg", ".wmv")
POSE_CONVENTIONS = ("jt", "subject0-jts", "subject0-jtak-femur", "subject0-jtak-tibia", "world")
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,62}$")


class StudyImportError(StudyError):
    """Input that cannot be imported; nothing was written."""


def check_name(kind: str, name: str) -> str:
    """Camera and bone names become file names inside the study: letters, digits, ``_ - .`` only."""
    name = str(name)
    if not _NAME_RE.match(name) or ".." in name or name in (".", ".."):
        raise StudyImportError(
            f"{kind} name {name!r} is not allowed: use 1-63 letters, digits, '_', '-' or '.', starting with a "
            "letter or digit (names become file names inside the study folder and must not escape it)")
    return name


def _inside(folder: Path, rel: str) -> Path:
    path = (folder / rel).resolve()
    if not path.is_relative_to(folder.resolve()):
        raise StudyImportError(f"{rel!r} would be written outside the study folder {folder}")
    return path


# ---------------------------------------------------------------------------------------------
# Frames
# ---------------------------------------------------------------------------------------------
@dataclass
class _Frame:
    number: int
    source: Path
    page: int | None      # None: the whole single-image file (copied byte for byte)
    suffix: str           # suffix of the file written into the study


def _frame_number(path: Path) -> int | None:
    digits = re.findall(r"\d+", path.stem)
    return int(digits[-1]) if digits else None


def scan_frames(source) -> tuple[list[_Frame], str]:
    """The frames of a source (folder, multi-page TIFF, video or one image) and a description."""
    source = Path(source)
    if not source.exists():
        raise StudyImportError(f"{source}: frames not found (expected a folder of images, a TIFF stack or a video)")
    if source.is_dir():
        files = sorted(p for p in source.iterdir()
                       if p.is_file() and not p.name.startswith(".") and p.suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            raise StudyImportError(f"{source}: the folder holds no images ({', '.join(IMAGE_SUFFIXES)})")
        numbers = [_frame_number(p) for p in files]
        if all(n is None for n in numbers):
            numbers = list(range(len(files)))
        elif any(n is None for n in numbers):
            bad = files[numbers.index(None)]
            raise StudyImportError(f"{bad}: has no frame number in its name, but other files in {source} do")
        seen: dict[int, Path] = {}
        for n, p in zip(numbers, files):
            if n in seen:
                raise StudyImportError(f"{source}: duplicate frame number {n}: {seen[n].name} and {p.name}")
            seen[n] = p
        frames = [_Frame(n, seen[n], None, seen[n].suffix.lower()) for n in sorted(seen)]
        return frames, f"folder {source} ({len(frames)} images)"
    suffix = source.suffix.lower()
    if suffix in VIDEO_SUFFIXES:
        count = _video_frames(source, count_only=True)
        return [_Frame(i, source, i, ".png") for i in range(count)], f"video {source} ({count} frames)"
    if suffix in (".tif", ".tiff"):
        stack = _read_stack(source)
        if len(stack) > 1:
            return [_Frame(i, source, i, ".tif") for i in range(len(stack))], f"multi-page TIFF {source} ({len(stack)} pages)"
    if suffix in IMAGE_SUFFIXES:
        return [_Frame(_frame_number(source) or 0, source, None, suffix)], f"image {source}"
    raise StudyImportError(f"{source}: not a frame source fluorokin reads (a folder of images, a TIFF stack, "
                           f"or a video {', '.join(VIDEO_SUFFIXES)})")


def _read_stack(path: Path) -> np.ndarray:
    try:
        return read_image_stack(path)
    except ImageFileError as exc:
        raise StudyImportError(str(exc)) from None


def _video_frames(path: Path, count_only: bool = False):
    import cv2

    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise StudyImportError(f"{path}: OpenCV cannot open this video (unsupported codec or not a video)")
    declared = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
    frames = []
    try:
        while True:
            ok, image = cap.read()
            if not ok:
                break
            if image.ndim == 3:
                image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
            frames.append(None if count_only else image)
    finally:
        cap.release()
    if not frames:
        raise StudyImportError(f"{path}: no frame could be decoded from the video")
    if declared > 0 and len(frames) < declared:
        raise StudyImportError(f"{path}: the video declares {declared} frames but only {len(frames)} could be "
                               "decoded (truncated?)")
    return len(frames) if count_only else frames


def _stage_camera(name: str, frames: list[_Frame], staging: Path, numbers=None) -> list[dict]:
    """Decode, check and copy one camera's frames into ``staging/frames/<name>/``; returns frame_files rows."""
    out_dir = staging / "frames" / name
    out_dir.mkdir(parents=True, exist_ok=True)
    rows, shape, dtype = [], None, None
    video = None
    stacks: dict[Path, np.ndarray] = {}
    for idx, fr in enumerate(frames):
        rel = f"frames/{name}/{idx:06d}{fr.suffix}"
        dest = staging / rel
        if fr.page is None:
            data = fr.source.read_bytes()
            stack = _read_stack(fr.source)
            if len(stack) != 1:
                raise StudyImportError(f"{fr.source}: holds {len(stack)} frames; import a multi-page TIFF on its own, "
                                       "not inside a folder of frames")
            image = stack[0]
            dest.write_bytes(data)
            digest, size = hashlib.sha256(data).hexdigest(), len(data)
        else:
            if fr.source.suffix.lower() in VIDEO_SUFFIXES:
                if video is None:
                    video = _video_frames(fr.source)
                image = video[fr.page]
            else:
                if fr.source not in stacks:
                    stacks[fr.source] = _read_stack(fr.source)
                image = stacks[fr.source][fr.page]
            if image.dtype not in (np.uint8, np.uint16):
                raise StudyImportError(f"{fr.source}: page {fr.page} is {image.dtype}; 8- or 16-bit frames are imported")
            write_image(dest, image)
            digest, size = sha256_file(dest), dest.stat().st_size
        if shape is None:
            shape, dtype = image.shape, image.dtype
        elif image.shape != shape or image.dtype != dtype:
            where = fr.source if fr.page is None else f"{fr.source} frame {fr.page}"
            raise StudyImportError(f"{where}: {image.shape[1]}x{image.shape[0]} {image.dtype}, but camera {name!r}'s "
                                   f"first frame is {shape[1]}x{shape[0]} {dtype}")
        rows.append({"camera": name, "idx": idx, "path": rel, "sha256": digest, "size": size,
                     "width": int(shape[1]), "height": int(shape[0]), "dtype": str(dtype),
                     "source": str(fr.source) + ("" if fr.page is None else f"#{fr.page}"),
                     "number": int(fr.number if numbers is None else numbers[idx])})
    return rows


# ---------------------------------------------------------------------------------------------
# Models and anatomical frames
# ---------------------------------------------------------------------------------------------
def parse_model_spec(spec: str) -> dict:
    """``ssm:femur``, ``ssm:tibia:12``, ``ssm:femur:mean`` -> SSM bone; anything else is a mesh file path."""
    spec = str(spec)
    if not spec.lower().startswith("ssm:") and spec.lower() != "ssm":
        return {"kind": "mesh", "path": Path(spec)}
    parts = spec.split(":")
    if len(parts) < 2 or len(parts) > 3 or parts[1] not in ("femur", "tibia", "fibula"):
        raise StudyImportError(f"model {spec!r}: expected ssm:BONE[:SUBJECT] with BONE femur, tibia or fibula and "
                               "SUBJECT 'mean' or a training-subject index, e.g. ssm:femur or ssm:tibia:12")
    subject = parts[2] if len(parts) == 3 else "mean"
    if subject != "mean":
        try:
            subject = int(subject)
        except ValueError:
            raise StudyImportError(f"model {spec!r}: subject must be 'mean' or an integer, got {subject!r}") from None
    return {"kind": "ssm", "bone": parts[1], "subject": subject}


def _load_mesh_checked(path: Path, bone: str):
    from .models import load_mesh

    try:
        return load_mesh(path, kind="bone", name=bone)
    except ValueError as exc:
        raise StudyImportError(str(exc)) from None


def _ssm_model(spec: dict, side: str):
    from .population import load_population

    bones = (spec["bone"], "fibula") if spec["bone"] == "tibia" else (spec["bone"],)
    try:
        pop = load_population(bones=bones, side=side)
    except Exception as exc:  # PopulationUnavailable (network), ValueError
        raise StudyImportError(f"ssm:{spec['bone']}: the bone population is not available ({exc})") from None
    bp = pop[spec["bone"]]
    if spec["subject"] == "mean":
        mesh = bp.mean_mesh()
        fib = pop["fibula"].mean_vertices if "fibula" in pop and spec["bone"] == "tibia" else None
    else:
        i = spec["subject"]
        if not 0 <= i < bp.n_subjects:
            raise StudyImportError(f"ssm:{spec['bone']}:{i}: the population has subjects 0-{bp.n_subjects - 1}")
        mesh = bp.subject_mesh(i)
        fib = pop["fibula"].subject_vertices(i) if spec["bone"] == "tibia" else None
    landmarks = {k: np.asarray(v).astype(int).tolist() for k, v in bp.landmarks.items()}
    fib_landmarks = ({k: np.asarray(v).astype(int).tolist() for k, v in pop["fibula"].landmarks.items()}
                     if spec["bone"] == "tibia" else None)
    return mesh, landmarks, fib, fib_landmarks


def _acs_for(bone: str, spec: str, mesh, side: str, landmarks=None, fibula=None, fibula_landmarks=None):
    """(4x4 or None, method description)."""
    spec = spec or "auto"
    kind_bone = "femur" if "fem" in bone.lower() else "tibia" if "tib" in bone.lower() else None
    try:
        if spec == "none":
            return None, None
        if spec == "auto":
            if landmarks and kind_bone:
                spec = "ssm-landmarks"
            else:
                spec = "principal-axes:" + {"femur": "inferior", "tibia": "superior"}.get(kind_bone, "centroid")
        if spec == "ssm-landmarks":
            if not landmarks or kind_bone is None:
                raise StudyImportError(f"{bone}: ACS 'ssm-landmarks' needs an SSM femur or tibia")
            if kind_bone == "femur":
                return kinematics.femur_acs_from_regions(mesh.vertices, landmarks, side), "ssm-landmarks"
            return (kinematics.tibia_acs_from_regions(mesh.vertices, landmarks, side, fibula, fibula_landmarks),
                    "ssm-landmarks" + (" (malleoli midpoint with the fibula)" if fibula is not None else ""))
        if spec.startswith("principal-axes"):
            origin = spec.split(":", 1)[1] if ":" in spec else "centroid"
            return kinematics.principal_axes_acs(mesh.vertices, origin=origin), f"principal-axes:{origin}"
        if spec.startswith("model-axes"):
            axes = spec.split(":", 1)[1] if ":" in spec else "+x+y+z"
            return kinematics.model_axes_acs(axes), f"model-axes:{axes}"
        if spec.startswith("landmarks:"):
            return _acs_from_points(bone, kind_bone, Path(spec.split(":", 1)[1]), side)
    except kinematics.KinematicsError as exc:
        raise StudyImportError(f"{bone}: anatomical frame {spec!r}: {exc}") from None
    raise StudyImportError(f"{bone}: unknown anatomical frame spec {spec!r} (auto, ssm-landmarks, principal-axes[:ORIGIN], "
                           "model-axes[:AXES], landmarks:FILE.json, none)")


def _acs_from_points(bone: str, kind_bone: str | None, path: Path, side: str):
    try:
        pts = {k: np.asarray(v, float).reshape(3) for k, v in json.loads(path.read_text()).items()}
    except FileNotFoundError:
        raise StudyImportError(f"{path}: landmark file not found") from None
    except (ValueError, TypeError) as exc:
        raise StudyImportError(f"{path}: landmarks must be a JSON object of name -> [x, y, z] (mm): {exc}") from None

    def need(*names):
        missing = [n for n in names if n not in pts]
        if missing:
            raise StudyImportError(f"{path}: {bone} landmarks are missing {', '.join(missing)}")
        return [pts[n] for n in names]

    if kind_bone == "femur":
        return kinematics.femur_acs(*need("hip_centre", "lateral_epicondyle", "medial_epicondyle"), side), f"landmarks:{path.name}"
    if kind_bone == "tibia":
        lat, med = need("lateral_condyle", "medial_condyle")
        ankle = pts["ankle_centre"] if "ankle_centre" in pts else 0.5 * sum(need("medial_malleolus", "lateral_malleolus"))
        plateau = pts.get("plateau_centre", 0.5 * (lat + med))
        return kinematics.tibia_acs(plateau, ankle, lat, med, side), f"landmarks:{path.name}"
    raise StudyImportError(f"{bone}: picked landmarks define femur and tibia frames only")


def _stage_model(bone: str, spec_text: str, acs_spec: str | None, staging: Path, side: str, position: int) -> dict:
    from .models import save_mesh

    spec = parse_model_spec(spec_text)
    landmarks = fibula = fib_lm = None
    if spec["kind"] == "mesh":
        src = spec["path"]
        mesh = _load_mesh_checked(src, bone)
        rel = f"models/{bone}{src.suffix.lower()}"
        dest = staging / rel
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src, dest)
    else:
        mesh, landmarks, fibula, fib_lm = _ssm_model(spec, side)
        rel = f"models/{bone}.ply"
        dest = staging / rel
        save_mesh(dest, mesh)
    acs, method = _acs_for(bone, acs_spec, mesh, side, landmarks, fibula, fib_lm)
    return {"bone": bone, "position": position, "kind": spec["kind"], "spec": str(spec_text), "path": rel,
            "sha256": sha256_file(dest), "n_vertices": mesh.n_vertices, "n_faces": mesh.n_faces,
            "landmarks_json": json.dumps(landmarks) if landmarks else None,
            "acs_json": None if acs is None else json.dumps(acs.tolist()), "acs_method": method}


# ---------------------------------------------------------------------------------------------
# Creating a study
# ---------------------------------------------------------------------------------------------
def create_study(folder, cameras: dict, calibrations: dict, models: dict | None = None, *, side: str = "right",
                 acs: dict | None = None, name: str | None = None, user: str | None = None,
                 frame_numbers=None, extra_files: dict | None = None, on_created=None) -> Study:
    """Create a study folder from frame sources, calibrations and models (all or nothing).

    ``cameras``: {name: frames source} in order (the first is camera 1, the world frame);
    ``calibrations``: {name: calibration file}; ``models``: {bone: mesh path or ``ssm:...``};
    ``acs``: {bone: ACS spec}; ``frame_numbers``: sequence numbers of the study frames
    (default: camera 1's file numbers); ``extra_files``: {relative path in the study: source
    file} copied in (e.g. evaluation truth); ``on_created(study)`` runs inside the creation
    (before the rename) so that what it writes is also all-or-nothing.
    Returns the open :class:`Study`.
    """
    from .calibration import CalibrationFileError, detect_calibration_format, read_calibration

    folder = Path(folder)
    if side not in ("right", "left"):
        raise StudyImportError(f"side must be 'right' or 'left', got {side!r}")
    if folder.exists() and (not folder.is_dir() or any(folder.iterdir())):
        raise StudyImportError(f"{folder}: already exists and is not empty; choose a new study folder")
    if not folder.parent.is_dir():
        raise StudyImportError(f"{folder.parent}: the parent folder does not exist")
    if not cameras:
        raise StudyImportError("a study needs at least one camera (--camera NAME=FRAMES)")
    for cam in cameras:
        check_name("camera", cam)
    for bone in models or {}:
        check_name("bone", bone)
    unknown = [c for c in calibrations if c not in cameras]
    if unknown:
        raise StudyImportError(f"calibration for unknown camera(s) {', '.join(unknown)} (cameras: {', '.join(cameras)})")
    missing = [c for c in cameras if c not in calibrations]
    if missing:
        raise StudyImportError(f"camera(s) {', '.join(missing)} have no calibration (--calibration NAME=CAL)")
    for bone in acs or {}:
        if bone not in (models or {}):
            raise StudyImportError(f"anatomical frame given for {bone!r}, which has no --model")
    for rel in extra_files or {}:
        _inside(folder, rel)

    staging = folder.parent / f".{folder.name}.creating-{uuid.uuid4().hex[:8]}"
    staging.mkdir()
    study = None
    try:
        frame_rows, counts, described = {}, {}, []
        for cam, src in cameras.items():
            frames, what = scan_frames(src)
            described.append(f"{cam}: {what}")
            counts[cam] = len(frames)
            numbers = frame_numbers if (frame_numbers is not None and cam == next(iter(cameras))) else None
            if numbers is not None and len(numbers) != len(frames):
                raise StudyImportError(f"{len(numbers)} frame numbers given for {len(frames)} frames of {cam!r}")
            frame_rows[cam] = _stage_camera(cam, frames, staging, numbers)
        if len(set(counts.values())) > 1:
            raise StudyImportError("cameras have different numbers of frames: "
                                   + ", ".join(f"{c} {n}" for c, n in counts.items())
                                   + " (frame i of every camera must be the same instant)")
        first = next(iter(cameras))
        numbers = [r["number"] for r in frame_rows[first]]
        if len(set(numbers)) != len(numbers):
            raise StudyImportError(f"duplicate frame numbers for {first!r}")

        cams, cam_rows = [], []
        for cam in cameras:
            path = Path(calibrations[cam])
            size = (frame_rows[cam][0]["width"], frame_rows[cam][0]["height"])
            try:
                fmt = detect_calibration_format(path)
                cams.append(read_calibration(path, image_size=size, name=cam))
            except CalibrationFileError as exc:
                raise StudyImportError(f"camera {cam!r}: {exc}") from None
            rel = f"calibration/{cam}.txt"
            (staging / "calibration").mkdir(exist_ok=True)
            shutil.copyfile(path, staging / rel)
            cam_rows.append({"name": cam, "native": "jointtrack" if fmt == "jt_intcalib" else "opencv",
                             "calibration_file": rel, "calibration_sha256": sha256_file(staging / rel),
                             "calibration_format": "JT_INTCALIB" if fmt == "jt_intcalib" else "MayaCam 2.0",
                             "source": str(path)})
        for row, cam in zip(cam_rows, rebase_to_first_camera(cams)):
            row["camera_json"] = camera_to_json(cam)

        model_rows = [_stage_model(bone, spec, (acs or {}).get(bone), staging, side, i)
                      for i, (bone, spec) in enumerate((models or {}).items())]
        for rel, src in (extra_files or {}).items():
            dest = staging / rel
            dest.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src, dest)

        study = Study.create(staging, name=name or folder.name, side=side, user=user)
        with study._lock() as conn:
            conn.executemany("INSERT INTO cameras (name, position, native, calibration_file, calibration_sha256, "
                             "calibration_format, camera_json, source) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                             [(r["name"], i, r["native"], r["calibration_file"], r["calibration_sha256"],
                               r["calibration_format"], r["camera_json"], r["source"]) for i, r in enumerate(cam_rows)])
            conn.executemany("INSERT INTO frames (idx, number) VALUES (?, ?)", enumerate(numbers))
            for cam, rows in frame_rows.items():
                conn.executemany(
                    "INSERT INTO frame_files (camera, idx, path, sha256, size, width, height, dtype, source) "
                    "VALUES (:camera, :idx, :path, :sha256, :size, :width, :height, :dtype, :source)", rows)
            for r in model_rows:
                conn.execute("INSERT INTO models (bone, position, kind, spec, path, sha256, n_vertices, n_faces, "
                             "landmarks_json, acs_json, acs_method) VALUES (:bone, :position, :kind, :spec, :path, "
                             ":sha256, :n_vertices, :n_faces, :landmarks_json, :acs_json, :acs_method)", r)
            for d in described:
                study._log("import frames", d)
            for r in cam_rows:
                study._log("import calibration", f"{r['name']}: {r['calibration_format']} from {r['source']}")
            for r in model_rows:
                study._log("import model", f"{r['bone']}: {r['spec']} ({r['n_vertices']} vertices; ACS "
                                           f"{r['acs_method'] or 'none'})")
        if on_created is not None:
            on_created(study)
        study.close()
        if folder.exists():
            folder.rmdir()  # empty (checked above)
        os.replace(staging, folder)
    except BaseException:
        if study is not None:
            study.close()
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return Study.open(folder, user=user, verify="quick")


# ---------------------------------------------------------------------------------------------
# Poses
# ---------------------------------------------------------------------------------------------
def _subject0_rows(rows: np.ndarray) -> list[np.ndarray]:
    """Subject0 ``*_fem_poses.jts``: z_rot, y_rot radians, x_rot degrees; X_cv = R X + (x, -y, -z)."""
    from scipy.spatial.transform import Rotation

    out = []
    for x, y, z, zr, xr, yr in rows:
        r = Rotation.from_euler("ZXY", [np.degrees(zr), xr, np.degrees(yr)], degrees=True).as_matrix()
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = r, [x, -y, -z]
        out.append(m)
    return out


_SUBJECT0_B = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]])
_SUBJECT0_b = {"femur": np.array([-0.4, -6.6, 0.0]), "tibia": np.zeros(3)}


def _subject0_jtak_rows(rows: np.ndarray, component: str) -> list[np.ndarray]:
    """JointTrack Auto rows with the axis change X_jt = B X_stl + b; result in the OpenCV frame."""
    out = []
    for row in rows:
        p = Pose.from_jt_euler312(*row).matrix
        r, t = p[:3, :3], p[:3, 3]
        m = np.eye(4)
        m[:3, :3] = r @ _SUBJECT0_B
        m[:3, 3] = r @ _SUBJECT0_b[component] + t
        out.append(JOINTTRACK_TO_OPENCV @ m)  # JointTrack source frame (y up, -z) -> OpenCV
    return out


def read_pose_file(path, bone: str | None = None, convention: str = "jt", tra_column: int | None = None,
                   bones: list[str] | None = None) -> tuple[list[np.ndarray | None], str]:
    """Poses (4x4 or None per row) from a pose file, and the frame they are in: ``"native"``,
    ``"opencv"`` or ``"world"``. CSV/JSON are fluorokin exports (world frame, rows = frames)."""
    from .pose_files import PoseFileError, read_jts_rows, read_tra

    path = Path(path)
    suffix = path.suffix.lower()
    if convention not in POSE_CONVENTIONS:
        raise StudyImportError(f"unknown pose convention {convention!r} (one of {', '.join(POSE_CONVENTIONS)})")
    try:
        if suffix in (".jts", ".jtak"):
            rows = read_jts_rows(path)
            if convention == "subject0-jts":
                return _subject0_rows(rows), "opencv"
            if convention.startswith("subject0-jtak-"):
                return _subject0_jtak_rows(rows, convention.rsplit("-", 1)[1]), "opencv"
            return [Pose.from_jt_euler312(*r).matrix for r in rows], "world" if convention == "world" else "native"
        if suffix == ".tra":
            frames = read_tra(path)
            widths = {len(f) for f in frames}
            if len(widths) > 1:
                raise StudyImportError(f"{path}: lines hold different numbers of bones ({sorted(widths)})")
            width = widths.pop() if widths else 1
            col = tra_column
            if col is None:
                if width == 1:
                    col = 0
                elif bones and bone in bones and width == len(bones):
                    col = bones.index(bone)
                else:
                    raise StudyImportError(f"{path}: holds {width} bones per line; say which column is {bone!r}")
            if not 0 <= col < width:
                raise StudyImportError(f"{path}: has {width} bone column(s); column {col} does not exist")
            return [None if f[col] is None else f[col].matrix for f in frames], "world" if convention == "world" else "native"
        if suffix in (".csv", ".json"):
            from .exports import read_export

            table = read_export(path)
            if bone not in table:
                raise StudyImportError(f"{path}: has no poses of {bone!r} (bones: {', '.join(table) or 'none'})")
            per = table[bone]
            n = max(per) + 1 if per else 0
            return [per.get(i) for i in range(n)], "world"
    except PoseFileError as exc:
        raise StudyImportError(str(exc)) from None
    raise StudyImportError(f"{path}: not a pose file fluorokin reads (.jts, .jtak, .tra, or a fluorokin .csv/.json export)")


def import_poses(study: Study, bone: str, file, camera: str | None = None, *, kind: str = "seed",
                 rows: str = "auto", convention: str = "jt", tra_column: int | None = None,
                 who: str | None = None, undoable: bool = True) -> dict:
    """Import one bone's poses from a file into the study as one undoable event.

    ``camera``: the camera whose frame the file's poses are in (default: camera 1);
    ``rows``: ``"index"``, ``"number"`` or ``"auto"`` (see the module notes).
    Returns ``{"event": id, "frames": [...], "skipped": n}``.
    """
    path = Path(file)
    if kind not in POSE_KINDS:
        raise StudyImportError(f"pose kind must be one of {', '.join(POSE_KINDS)}, got {kind!r}")
    if bone not in study.bones():
        raise StudyImportError(f"{study.folder}: no bone {bone!r} (bones: {', '.join(study.bones()) or 'none'})")
    names = study.camera_names()
    camera = camera or names[0]
    if camera not in names:
        raise StudyImportError(f"{study.folder}: no camera {camera!r} (cameras: {', '.join(names)})")
    matrices, frame = read_pose_file(path, bone, convention, tra_column, study.bones())
    n, numbers = study.n_frames, study.frame_numbers()
    if rows == "auto":
        if len(matrices) == n:
            rows = "index"
        elif len(numbers) and numbers.max() < len(matrices):
            rows = "number"
        else:
            raise StudyImportError(
                f"{path}: {len(matrices)} pose rows, but the study has {n} frames (numbers {_ranges(numbers.tolist())}); "
                "rows must be one per study frame or one per sequence frame number")
    if rows == "index":
        if len(matrices) != n:
            raise StudyImportError(f"{path}: {len(matrices)} pose rows, but the study has {n} frames")
        mapping = {i: matrices[i] for i in range(n)}
    elif rows == "number":
        if len(numbers) and numbers.max() >= len(matrices):
            raise StudyImportError(f"{path}: {len(matrices)} pose rows, but the study has frame number {numbers.max()}")
        mapping = {i: matrices[int(k)] for i, k in enumerate(numbers)}
    else:
        raise StudyImportError(f"rows must be 'index', 'number' or 'auto', got {rows!r}")

    cam = study.camera(camera)
    if frame == "world":
        to_world = np.eye(4)
    else:
        native = JOINTTRACK_TO_OPENCV if (frame == "native" and study.camera_native(camera) == "jointtrack") else np.eye(4)
        to_world = cam.camera_to_world @ native
    poses, skipped = {}, 0
    for i, m in mapping.items():
        if m is None:
            skipped += 1
            continue
        try:
            poses[i] = Pose(to_world @ m)
        except ValueError as exc:
            raise StudyImportError(f"{path}: row for frame {i}: {exc}") from None
    if not poses:
        raise StudyImportError(f"{path}: no poses to import (every row is empty)")
    event = study.save_poses(bone, poses, kind, source=f"{path.name} ({convention}, {camera})", who=who,
                             action=f"import {kind} poses {bone}", undoable=undoable)
    return {"event": event, "frames": sorted(poses), "skipped": skipped, "rows": rows}


# ---------------------------------------------------------------------------------------------
# Whole folders
# ---------------------------------------------------------------------------------------------
def detect_folder(src) -> str:
    """``"synth"``, ``"jointtrack-kneel1"`` or ``"jointtrack-subject0-biplane"`` from a folder's layout."""
    src = Path(src)
    if (src / "truth.json").is_file() and (src / "cam1").is_dir():
        return "synth"
    if (src / "calibration.txt").is_file() and (src / "images").is_dir() and (src / "models").is_dir():
        return "jointtrack-kneel1"
    if (src / "calibration" / "Camcal1.txt").is_file() and (src / "cam1").is_dir() and (src / "cam2").is_dir():
        return "jointtrack-subject0-biplane"
    raise StudyImportError(f"{src}: not a folder layout fluorokin knows (a `fluorokin synth` study with truth.json, "
                           "or the jointtrack-kneel1 / jointtrack-subject0-biplane layouts)")


def create_study_from_folder(src, folder, *, user: str | None = None, side: str | None = None,
                             models: str = "true") -> Study:
    """A study from a known folder layout (see :func:`detect_folder`); returns the open study.

    Synthetic studies: ``models="true"`` uses the subject's true meshes, ``"mean"`` the mean
    meshes; the truth poses become ``reference`` poses and ``truth.json`` is kept in
    ``evaluation/``.
    """
    src = Path(src)
    layout = detect_folder(src)
    if layout == "synth":
        return _from_synth(src, Path(folder), user, side, models)
    if layout == "jointtrack-kneel1":
        return _from_kneel1(src, Path(folder), user, side or "right")
    return _from_subject0(src, Path(folder), user, side or "right")


def _from_synth(src: Path, folder: Path, user, side, which: str) -> Study:
    try:
        truth = json.loads((src / "truth.json").read_text())
    except ValueError as exc:
        raise StudyImportError(f"{src / 'truth.json'}: not valid JSON ({exc})") from None
    side = side or truth.get("side") or truth.get("settings", {}).get("side") or "right"
    views = sorted(p.name for p in src.iterdir() if p.is_dir() and re.fullmatch(r"cam\d+", p.name))
    cams = {v: src / v for v in views}
    cal = {v: src / "calibration" / f"{v}.txt" for v in views}
    models, acs = {}, {}
    frames = truth.get("frames", [])
    bones = [b for b in ("femur", "tibia", "fibula") if frames and b in frames[0].get("poses", {})]
    if not bones:
        bones = [b for b in ("femur", "tibia", "fibula") if (src / "models" / f"{b}.ply").is_file()]
    for b in bones:
        p = src / "models" / (f"{b}.ply" if which == "true" else f"mean_{b}.ply")
        if not p.is_file():
            raise StudyImportError(f"{p}: model missing from the synthetic study")
        models[b] = p
        acs[b] = _synth_acs(truth, b)
    extra = {"evaluation/truth.json": src / "truth.json"}
    for b in bones:
        if (src / "models" / f"{b}.ply").is_file():
            extra[f"evaluation/{b}_true.ply"] = src / "models" / f"{b}.ply"

    def seed_truth(study: Study):
        n = study.n_frames
        if len(frames) != n:
            raise StudyImportError(f"{src / 'truth.json'}: {len(frames)} frames of truth for {n} frames of images")
        for b in bones:
            poses = {i: Pose(np.asarray(fr["poses"][b], float)) for i, fr in enumerate(frames) if b in fr.get("poses", {})}
            study.save_poses(b, poses, "reference", source="synthetic truth (truth.json)", action=f"truth {b}",
                             undoable=False)

    numbers = [int(fr.get("index", i)) for i, fr in enumerate(frames)] if frames else None
    return create_study(folder, cams, cal, models, side=side, acs=acs, user=user, extra_files=extra,
                        name=f"synth {truth.get('motion', '')} subject {truth.get('subject', '')}".strip(),
                        frame_numbers=numbers, on_created=seed_truth)


def _synth_acs(truth: dict, bone: str) -> str:
    """Synthetic models are written in their anatomical frames when truth.json says so."""
    frames_info = truth.get("model_frames") or truth.get("model_frame") or ""
    if isinstance(frames_info, dict):
        frames_info = frames_info.get(bone, "")
    if "anatomical" in str(frames_info).lower() or truth.get("models_in_anatomical_frames"):
        return "model-axes:+x+y+z"
    return "auto"


def _from_kneel1(src: Path, folder: Path, user, side: str) -> Study:
    models_dir = src / "models"
    fem = sorted(models_dir.glob("*fem*.stl"))
    tib = sorted(models_dir.glob("*tib*.stl"))
    models = {}
    if fem:
        models["femur"] = fem[0]
    if tib:
        models["tibia"] = tib[0]
    # JointTrack implant models: x anterior-posterior, y superior (the flange and the tray's stem say so),
    # z medial-lateral. The signs are chosen so that the kneeling frames give positive flexion (about 107 deg):
    # anterior = -x, right = -z. An approximate implant frame, not an anatomical one.
    acs = {b: "model-axes:-x+y-z" for b in models}

    def refs(study: Study):
        for bone, name in (("femur", "fem.jts"), ("tibia", "tib.jts")):
            p = src / "poses" / name
            if bone in models and p.is_file():
                import_poses(study, bone, p, "cam1", kind="reference", rows="index", undoable=False)

    return create_study(folder, {"cam1": src / "images"}, {"cam1": src / "calibration.txt"}, models, side=side,
                        acs=acs, user=user, name="jointtrack-kneel1", on_created=refs,
                        frame_numbers=None)


def _from_subject0(src: Path, folder: Path, user, side: str) -> Study:
    c1 = sorted(p for p in (src / "cam1").iterdir() if p.suffix.lower() in (".tif", ".tiff"))
    c2 = sorted(p for p in (src / "cam2").iterdir() if p.suffix.lower() in (".tif", ".tiff"))
    k1 = [_frame_number(p) for p in c1]
    k2 = [_frame_number(p) for p in c2]
    if len(k1) != len(k2):
        raise StudyImportError(f"{src}: cam1 has {len(k1)} frames and cam2 {len(k2)}")
    # README: cam1 file = 2k, cam2 file = 522 + 2k.
    seq = [n // 2 for n in k1]
    bad = [(a, b) for a, b in zip(k1, k2) if a % 2 or b != 522 + a]
    if bad:
        raise StudyImportError(f"{src}: frame files do not pair as cam1 = 2k, cam2 = 522 + 2k: {bad[:3]}")
    models = {"femur": src / "models" / "femur0.stl", "tibia": src / "models" / "tibia0.stl"}
    # Subject0 STLs: x medial-lateral, y anterior-posterior, z superior (the tray's stem points to -z). Signs
    # chosen so that the JointTrack Auto rows flex positively (18 -> 57 deg over the 11 frames); side unknown,
    # taken as right. An approximate implant frame, not an anatomical one.
    acs = {"femur": "model-axes:+y+z+x", "tibia": "model-axes:+y+z+x"}

    def refs(study: Study):
        import_poses(study, "femur", src / "poses" / "cam1_fem_poses.jts", "cam1", kind="reference", rows="number",
                     convention="subject0-jts", undoable=False)
        for bone, name in (("femur", "cam1_fem.jtak"), ("tibia", "cam1_tib.jtak")):
            import_poses(study, bone, src / "poses" / name, "cam1", kind="seed", rows="number",
                         convention=f"subject0-jtak-{bone}", undoable=False)

    return create_study(folder, {"cam1": src / "cam1", "cam2": src / "cam2"},
                        {"cam1": src / "calibration" / "Camcal1.txt", "cam2": src / "calibration" / "Camcal2.txt"},
                        models, side=side, acs=acs, user=user, name="jointtrack-subject0-biplane",
                        frame_numbers=seq, on_created=refs)
