"""Calibration files: JointTrack ``JT_INTCALIB`` and MayaCam 2.0 (XMALab), read and written here only.

Both produce a :class:`recon.Camera`. The format is detected from the content,
not the file name.

``JT_INTCALIB``::

    JT_INTCALIB
    1198        principal distance (mm)
    0           principal point x offset (mm, detector x right)
    0           principal point y offset (mm, detector y up)
    0.373       pixel pitch (mm)

It has no image size: the camera needs the frame's size (``image_size``).
Its native frame (source at the origin, y up, beam along -z) is the world frame.

MayaCam 2.0 (as XMALab writes it)::

    image size
    1024,1024

    camera matrix
    fx,0,cx
    0,fy,cy
    0,0,1

    rotation
    r00,r01,r02
    ...

    translation
    tx
    ty
    tz

with ``x_cam = R X_world + t`` in OpenCV's camera frame (x right, y down, z forward).

Distortion model (``fluorokin-distortion`` JSON, written by ``fluorokin calibrate``): the
image-intensifier distortion of one camera measured from bead-grid images
(:class:`recon.distortion.DistortionCalibration`)::

    {"format": "fluorokin-distortion", "version": 1, "camera": "cam1", "image_size": [640, 480],
     "grid": {"rows": 11, "cols": 15, "pitch_mm": 15.0},
     "brown_conrady": {"k1": ..., "k2": ..., "p1": ..., "p2": ..., "k3": ...,
                       "camera_matrix": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], "rms_px": ...},
     "warp": {"method": "polynomial", "degree": 5, "neighbours": 12, "smoothing": 1.0,
              "reject_sigma": 3.0, "n_images": 1, "fit_rms_px": ..., "inverse_rms_px": ...,
              "control_distorted": [[u, v], ...], "control_ideal": [[u, v], ...], "inliers": [true, ...]},
     "per_image": [{"beads_found": ..., "beads_matched": ..., ...}]}

``brown_conrady`` (or null) is the parametric model (OpenCV's k1, k2, p1, p2, k3 in normalised
coordinates of ``camera_matrix``) that :class:`recon.camera.Camera` applies; ``warp`` the
non-parametric observed -> ideal pixel warp, rebuilt exactly from its control points.
A calibration file ``X.txt`` with a sibling ``X.distortion.json`` is read with that
distortion applied (:func:`read_calibration`, ``distortion="auto"``), so every command that
reads calibrations (study import, overlay, register) sees it.

Calibration-object files for ``fluorokin calibrate``: a bead grid is ``ROWSxCOLS@PITCH``
(e.g. ``11x15@15`` or ``11x15@15mm``) or a JSON file ``{"rows": 11, "cols": 15,
"pitch_mm": 15}``; a 3-D calibration object ("cube") is a JSON file ``{"points_mm":
[[x, y, z], ...], "diameter_mm": 2.0}`` or a CSV/text file of ``x,y,z`` rows (mm, the
object's own frame).
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from recon.camera import Camera, jointtrack_camera, jointtrack_principal_point_mm

from .atomic import atomic_write_text

__all__ = [
    "CalibrationFileError", "JointTrackIntrinsics", "detect_calibration_format", "read_calibration",
    "read_jt_intcalib", "read_mayacam", "write_calibration", "write_jt_intcalib", "write_mayacam",
    "calibration_info", "DISTORTION_FORMAT", "distortion_path_for", "distortion_to_dict", "distortion_from_dict",
    "write_distortion", "read_distortion", "parse_grid_spec", "read_cube_spec", "write_cube_spec",
]

DISTORTION_FORMAT = "fluorokin-distortion"
DISTORTION_VERSION = 1


class CalibrationFileError(ValueError):
    """A calibration file that cannot be used; the message names the file and the field."""


@dataclass(frozen=True)
class JointTrackIntrinsics:
    """The four numbers of a ``JT_INTCALIB`` file."""

    principal_distance_mm: float
    principal_point_x_mm: float
    principal_point_y_mm: float
    pixel_pitch_mm: float

    def camera(self, width: int, height: int, name: str = "cam1") -> Camera:
        return jointtrack_camera(
            self.principal_distance_mm, self.pixel_pitch_mm, width, height,
            principal_point_mm=(self.principal_point_x_mm, self.principal_point_y_mm), name=name,
        )


def _read_text(path: Path) -> str:
    path = Path(path)
    if not path.is_file():
        raise CalibrationFileError(f"{path}: calibration file not found")
    try:
        return path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as exc:
        raise CalibrationFileError(f"{path}: not a text calibration file ({exc.reason} at byte {exc.start})") from None


def detect_calibration_format(path) -> str:
    """``"jt_intcalib"`` or ``"mayacam"``, from the file's content."""
    text = _read_text(path)
    first = next((line.strip() for line in text.splitlines() if line.strip()), "")
    if first.upper().startswith("JT_INTCALIB"):
        return "jt_intcalib"
    if first.startswith("{") and DISTORTION_FORMAT in text[:2000]:
        return "distortion"
    if re.search(r"^\s*camera matrix\s*$", text, re.IGNORECASE | re.MULTILINE):
        return "mayacam"
    raise CalibrationFileError(
        f"{path}: not a calibration file fluorokin reads (expected a JT_INTCALIB header or MayaCam 2.0 "
        f"'image size' / 'camera matrix' / 'rotation' / 'translation' sections; first line is {first[:60]!r})"
    )


def _number(path, field: str, token: str, *, positive: bool = False) -> float:
    try:
        value = float(token)
    except ValueError:
        raise CalibrationFileError(f"{path}: {field} is not a number ({token!r})") from None
    if not math.isfinite(value):
        raise CalibrationFileError(f"{path}: {field} must be finite, got {token!r}")
    if positive and value <= 0:
        raise CalibrationFileError(f"{path}: {field} must be positive, got {value:g}")
    return value


def read_jt_intcalib(path) -> JointTrackIntrinsics:
    text = _read_text(path)
    tokens = [t for line in text.splitlines() for t in re.split(r"[\s,]+", line.strip()) if t]
    if not tokens or tokens[0].upper() != "JT_INTCALIB":
        raise CalibrationFileError(f"{path}: missing the JT_INTCALIB header line")
    fields = ["principal distance (mm)", "principal point x (mm)", "principal point y (mm)", "pixel pitch (mm)"]
    values = tokens[1:]
    if len(values) < len(fields):
        missing = ", ".join(fields[len(values):])
        raise CalibrationFileError(f"{path}: JT_INTCALIB is missing {missing}")
    pd = _number(path, fields[0], values[0], positive=True)
    ppx = _number(path, fields[1], values[1])
    ppy = _number(path, fields[2], values[2])
    pitch = _number(path, fields[3], values[3], positive=True)
    return JointTrackIntrinsics(pd, ppx, ppy, pitch)


def _sections(path, text: str) -> dict[str, list[list[str]]]:
    sections: dict[str, list[list[str]]] = {}
    current = None
    for raw in text.splitlines():
        line = raw.strip()
        if not line:
            continue
        if re.fullmatch(r"[A-Za-z][A-Za-z ]*", line):
            current = line.lower()
            sections[current] = []
        elif current is None:
            raise CalibrationFileError(f"{path}: numbers before the first section heading: {line[:60]!r}")
        else:
            sections[current].append([t for t in re.split(r"[\s,;]+", line) if t])
    return sections


def _matrix(path, sections, name: str, shape: tuple[int, int]) -> np.ndarray:
    if name not in sections:
        raise CalibrationFileError(f"{path}: MayaCam 2.0 section {name!r} is missing")
    tokens = [t for row in sections[name] for t in row]
    n = shape[0] * shape[1]
    if len(tokens) != n:
        raise CalibrationFileError(f"{path}: section {name!r} must hold {n} numbers, found {len(tokens)}")
    return np.array([_number(path, f"{name} value {i + 1}", t) for i, t in enumerate(tokens)]).reshape(shape)


def read_mayacam(path, name: str = "cam1") -> Camera:
    """A MayaCam 2.0 camera; its ``world_to_camera`` is the file's ``[R | t]``."""
    text = _read_text(path)
    sections = _sections(path, text)
    size = _matrix(path, sections, "image size", (1, 2))[0]
    if np.any(size <= 0) or np.any(size != np.round(size)):
        raise CalibrationFileError(f"{path}: image size must be two positive integers, got {size.tolist()}")
    K = _matrix(path, sections, "camera matrix", (3, 3))
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise CalibrationFileError(f"{path}: camera matrix focal lengths must be positive, got fx={K[0, 0]:g}, fy={K[1, 1]:g}")
    if not np.allclose(K[2], [0, 0, 1]) or abs(K[1, 0]) > 1e-9:
        raise CalibrationFileError(f"{path}: camera matrix is not an upper-triangular K with last row 0,0,1")
    R = _matrix(path, sections, "rotation", (3, 3))
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-5) or np.linalg.det(R) <= 0:
        raise CalibrationFileError(f"{path}: rotation is not a proper rotation matrix (R R^T != I or det <= 0)")
    t = _matrix(path, sections, "translation", (3, 1))[:, 0]
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = R, t
    # Re-orthonormalise: files carry ~1e-9 rounding.
    u, _, vt = np.linalg.svd(R)
    m[:3, :3] = u @ vt
    return Camera.from_K(K, int(size[0]), int(size[1]), world_to_camera=m, name=name)


def read_calibration(path, image_size: tuple[int, int] | None = None, name: str = "cam1",
                     distortion="auto") -> Camera:
    """Read either format (detected from content) into a :class:`recon.Camera`.

    ``image_size`` (width, height) is needed for ``JT_INTCALIB``, which stores none;
    for MayaCam it is checked against the file's size when given.
    ``distortion``: ``"auto"`` applies the Brown-Conrady model of a sibling distortion file
    (``X.txt`` -> ``X.distortion.json``, see :func:`distortion_path_for`) when there is one;
    a path applies that file; ``None`` reads the pinhole camera only.
    """
    fmt = detect_calibration_format(path)
    if fmt == "distortion":
        raise CalibrationFileError(f"{path}: a distortion model, not a camera calibration; give the MayaCam 2.0 or "
                                   "JT_INTCALIB file it belongs to (it is applied from next to that file)")
    if fmt == "jt_intcalib":
        if image_size is None:
            raise CalibrationFileError(f"{path}: a JT_INTCALIB file has no image size; give the frame's width and height")
        camera = read_jt_intcalib(path).camera(int(image_size[0]), int(image_size[1]), name=name)
    else:
        camera = read_mayacam(path, name=name)
        if image_size is not None and tuple(int(v) for v in image_size) != camera.image_size:
            raise CalibrationFileError(
                f"{path}: calibrated for {camera.width}x{camera.height} images, but the frame is "
                f"{int(image_size[0])}x{int(image_size[1])}"
            )
    if distortion is None or distortion is False:
        return camera
    dpath = distortion_path_for(path) if distortion == "auto" else Path(distortion)
    if distortion == "auto" and not dpath.is_file():
        return camera
    cal = read_distortion(dpath)
    if cal.brown is None and cal.warp is None:  # pragma: no cover - read_distortion refuses these
        return camera
    try:
        return cal.apply_to(camera)
    except ValueError as exc:
        raise CalibrationFileError(f"{dpath}: {exc}") from None


def _fmt(v: float) -> str:
    return repr(float(v))


def write_mayacam(path, camera: Camera) -> Path:
    """Write a camera as MayaCam 2.0 (K, R, t; OpenCV frame)."""
    K, m = camera.K, camera.world_to_camera
    lines = ["image size", f"{camera.width},{camera.height}", "", "camera matrix"]
    lines += [",".join(_fmt(v) for v in row) for row in K]
    lines += ["", "rotation"] + [",".join(_fmt(v) for v in row) for row in m[:3, :3]]
    lines += ["", "translation"] + [_fmt(v) for v in m[:3, 3]]
    return atomic_write_text(path, "\n".join(lines) + "\n")


def write_jt_intcalib(path, camera: Camera) -> Path:
    """Write a camera as ``JT_INTCALIB``. It must be a JointTrack-frame camera with square pixels."""
    if camera.pixel_pitch_mm is None:
        raise CalibrationFileError(f"{path}: camera {camera.name!r} has no pixel pitch; JT_INTCALIB needs one")
    if not np.isclose(camera.fx, camera.fy, rtol=1e-9) or camera.skew != 0:
        raise CalibrationFileError(f"{path}: JT_INTCALIB needs square pixels and no skew (fx={camera.fx:g}, fy={camera.fy:g})")
    ppx, ppy = jointtrack_principal_point_mm(camera)
    text = "\n".join(["JT_INTCALIB", _fmt(camera.principal_distance_mm), _fmt(ppx), _fmt(ppy), _fmt(camera.pixel_pitch_mm)])
    return atomic_write_text(path, text + "\n")


def write_calibration(path, camera: Camera, fmt: str = "mayacam") -> Path:
    if fmt == "mayacam":
        return write_mayacam(path, camera)
    if fmt == "jt_intcalib":
        return write_jt_intcalib(path, camera)
    raise ValueError(f"unknown calibration format {fmt!r} (expected 'mayacam' or 'jt_intcalib')")


def _sibling_distortion(path) -> dict:
    d = distortion_path_for(path)
    return {"distortion_file": d.name} if d.is_file() else {}


def calibration_info(path) -> dict:
    """What a calibration file holds, for ``fluorokin info``."""
    fmt = detect_calibration_format(path)
    if fmt == "distortion":
        cal = read_distortion(path)
        b = cal.brown
        return {
            "format": "fluorokin distortion model",
            "image_size": list(cal.image_size),
            "warp": f"{cal.warp.method} (degree {cal.warp.degree}), {cal.warp.n_beads} beads from "
                    f"{cal.warp.n_images} image(s), {cal.warp.n_rejected} rejected",
            "warp_rms_px": cal.warp.fit_rms_px,
            "brown_conrady": None if b is None else [b.k1, b.k2, b.p1, b.p2, b.k3],
            "brown_rms_px": cal.brown_rms_px,
            "grid": None if cal.grid is None else str(cal.grid),
        }
    if fmt == "jt_intcalib":
        jt = read_jt_intcalib(path)
        return {
            "format": "JT_INTCALIB",
            "principal_distance_mm": jt.principal_distance_mm,
            "principal_point_mm": [jt.principal_point_x_mm, jt.principal_point_y_mm],
            "pixel_pitch_mm": jt.pixel_pitch_mm,
            "focal_length_px": jt.principal_distance_mm / jt.pixel_pitch_mm,
            **_sibling_distortion(path),
        }
    cam = read_mayacam(path)
    return {
        "format": "MayaCam 2.0",
        "image_size": [cam.width, cam.height],
        "focal_length_px": [cam.fx, cam.fy],
        "principal_point_px": [cam.cx, cam.cy],
        "skew": cam.skew,
        "source_position_mm": cam.source_position_mm.tolist(),
        "viewing_direction": cam.viewing_direction.tolist(),
        **_sibling_distortion(path),
    }



# ---------------------------------------------------------------------------------------------
# Distortion models, grid and cube specifications (fluorokin calibrate)
# ---------------------------------------------------------------------------------------------
def distortion_path_for(calibration_path) -> Path:
    """The distortion file that belongs to a calibration file: ``X.txt`` -> ``X.distortion.json``."""
    p = Path(calibration_path)
    return p.with_name(p.stem + ".distortion.json")


def _floats(where, field: str, value, shape=None) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise CalibrationFileError(f"{where}: {field} must be numbers") from None
    if shape is not None and (a.ndim != len(shape) or any(s is not None and a.shape[i] != s for i, s in enumerate(shape))):
        raise CalibrationFileError(f"{where}: {field} must have shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise CalibrationFileError(f"{where}: {field} must be finite")
    return a


def distortion_to_dict(cal, camera: str | None = None) -> dict:
    """A JSON-ready dict of a :class:`recon.distortion.DistortionCalibration` (the file's content)."""
    w = cal.warp
    b = cal.brown
    return {
        "format": DISTORTION_FORMAT,
        "version": DISTORTION_VERSION,
        "camera": camera,
        "image_size": [int(v) for v in cal.image_size],
        "grid": None if cal.grid is None else {"rows": int(cal.grid.rows), "cols": int(cal.grid.cols),
                                               "pitch_mm": float(cal.grid.pitch_mm)},
        "brown_conrady": None if b is None else {
            "k1": float(b.k1), "k2": float(b.k2), "p1": float(b.p1), "p2": float(b.p2), "k3": float(b.k3),
            "camera_matrix": np.asarray(cal.camera_K, float).tolist() if cal.camera_K is not None else None,
            "rms_px": None if cal.brown_rms_px is None else float(cal.brown_rms_px),
        },
        "warp": {
            "method": w.method, "degree": int(w.degree), "neighbours": int(w.neighbours),
            "smoothing": float(w.smoothing), "reject_sigma": None if w.reject_sigma is None else float(w.reject_sigma),
            "n_images": int(w.n_images), "fit_rms_px": float(w.fit_rms_px), "inverse_rms_px": float(w.inverse_rms_px),
            "control_distorted": w.control_distorted.tolist(), "control_ideal": w.control_ideal.tolist(),
            "inliers": [bool(v) for v in w.inliers],
        },
        "per_image": [{k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in d.items()}
                      for d in cal.per_image],
    }


def distortion_from_dict(d: dict, where: str = "distortion model"):
    """The inverse of :func:`distortion_to_dict` (checks the content; errors name ``where`` and the field)."""
    from recon.camera import Distortion
    from recon.distortion import WARP_METHODS, DistortionCalibration, GridSpec, GridWarp

    if not isinstance(d, dict) or d.get("format") != DISTORTION_FORMAT:
        raise CalibrationFileError(f"{where}: not a {DISTORTION_FORMAT} model")
    if int(d.get("version", 0)) > DISTORTION_VERSION:
        raise CalibrationFileError(f"{where}: version {d.get('version')} is newer than this fluorokin reads "
                                   f"({DISTORTION_VERSION})")
    size = _floats(where, "image_size", d.get("image_size"), (2,))
    w = d.get("warp")
    if not isinstance(w, dict):
        raise CalibrationFileError(f"{where}: the warp is missing")
    if w.get("method") not in WARP_METHODS:
        raise CalibrationFileError(f"{where}: warp method {w.get('method')!r} is not one of {', '.join(WARP_METHODS)}")
    src = _floats(where, "warp control_distorted", w.get("control_distorted"), (None, 2))
    dst = _floats(where, "warp control_ideal", w.get("control_ideal"), (len(src), 2))
    inl = w.get("inliers")
    inliers = None if inl is None else np.asarray(inl, bool)
    if inliers is not None and inliers.shape != (len(src),):
        raise CalibrationFileError(f"{where}: warp inliers must have one flag per control point")
    try:
        warp = GridWarp(w["method"], (int(size[0]), int(size[1])), src, dst, degree=int(w.get("degree", 5)),
                        neighbours=int(w.get("neighbours", 12)), smoothing=float(w.get("smoothing", 1.0)),
                        reject_sigma=w.get("reject_sigma", 3.0), n_images=int(w.get("n_images", 1)), inliers=inliers)
    except ValueError as exc:
        raise CalibrationFileError(f"{where}: the warp cannot be rebuilt ({exc})") from None
    b = d.get("brown_conrady")
    brown = K = brown_rms = None
    if b is not None:
        coeff = {k: float(_floats(where, f"brown_conrady {k}", b.get(k, 0.0), ())) for k in ("k1", "k2", "p1", "p2", "k3")}
        brown = Distortion(**coeff)
        K = None if b.get("camera_matrix") is None else _floats(where, "brown_conrady camera_matrix",
                                                                   b["camera_matrix"], (3, 3))
        brown_rms = b.get("rms_px")
    g = d.get("grid")
    grid = None
    if g is not None:
        try:
            grid = GridSpec(int(g["rows"]), int(g["cols"]), float(g["pitch_mm"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise CalibrationFileError(f"{where}: bad grid specification ({exc})") from None
    return DistortionCalibration(warp, brown, K, brown_rms, tuple(d.get("per_image") or ()), grid)


def write_distortion(path, cal, camera: str | None = None) -> Path:
    """Write a distortion model as ``fluorokin-distortion`` JSON (atomically)."""
    return atomic_write_text(path, json.dumps(distortion_to_dict(cal, camera), indent=1) + "\n")


def read_distortion(path):
    """Read a ``fluorokin-distortion`` JSON file into a :class:`recon.distortion.DistortionCalibration`."""
    text = _read_text(path)
    try:
        d = json.loads(text)
    except json.JSONDecodeError as exc:
        raise CalibrationFileError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
    return distortion_from_dict(d, where=str(path))


_GRID_RE = re.compile(r"^\s*(\d+)\s*[xX*]\s*(\d+)\s*@\s*([0-9.eE+-]+)\s*(mm)?\s*$")


def parse_grid_spec(text):
    """A :class:`recon.distortion.GridSpec` from ``ROWSxCOLS@PITCH[mm]`` or a JSON file
    ``{"rows", "cols", "pitch_mm"}``."""
    from recon.distortion import GridSpec

    s = str(text)
    m = _GRID_RE.match(s)
    if m:
        return GridSpec(int(m.group(1)), int(m.group(2)), float(m.group(3)))
    p = Path(s)
    if p.is_file():
        try:
            d = json.loads(_read_text(p))
            return GridSpec(int(d["rows"]), int(d["cols"]), float(d["pitch_mm"]))
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
            raise CalibrationFileError(f"{p}: a grid specification file must be JSON with rows, cols and pitch_mm "
                                       f"({type(exc).__name__}: {exc})") from None
    raise CalibrationFileError(f"grid specification {s!r}: expected ROWSxCOLS@PITCH_MM (e.g. 11x15@15) or a JSON file "
                               "with rows, cols and pitch_mm")


def read_cube_spec(path) -> tuple[np.ndarray, float | None]:
    """A 3-D calibration object: ``(points_mm (N, 3), diameter_mm or None)`` from JSON
    (``points_mm``, optional ``diameter_mm``) or a CSV/text file of ``x,y,z`` rows."""
    p = Path(path)
    text = _read_text(p)
    if text.lstrip().startswith("{"):
        try:
            d = json.loads(text)
        except json.JSONDecodeError as exc:
            raise CalibrationFileError(f"{p}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
        if "points_mm" not in d:
            raise CalibrationFileError(f"{p}: a calibration-object file needs 'points_mm' ([[x, y, z], ...] in mm)")
        pts = _floats(p, "points_mm", d["points_mm"], (None, 3))
        diameter = d.get("diameter_mm")
        diameter = None if diameter is None else float(_floats(p, "diameter_mm", diameter, ()))
    else:
        rows = []
        for k, line in enumerate(text.splitlines()):
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            parts = [t for t in re.split(r"[\s,;]+", line) if t]
            try:
                vals = [float(t) for t in parts]
            except ValueError:
                if not rows:  # a header line
                    continue
                raise CalibrationFileError(f"{p}: line {k + 1} is not three numbers x,y,z: {line[:60]!r}") from None
            if len(vals) != 3:
                raise CalibrationFileError(f"{p}: line {k + 1} has {len(vals)} values, expected x,y,z")
            rows.append(vals)
        pts = _floats(p, "bead coordinates", rows, (None, 3)) if rows else np.zeros((0, 3))
        diameter = None
    if len(pts) < 6:
        raise CalibrationFileError(f"{p}: {len(pts)} bead(s); a calibration object needs at least 6")
    return pts, diameter


def write_cube_spec(path, points_mm, diameter_mm: float | None = None) -> Path:
    """Write a calibration object as JSON (the format :func:`read_cube_spec` reads)."""
    d = {"points_mm": np.asarray(points_mm, float).tolist()}
    if diameter_mm is not None:
        d["diameter_mm"] = float(diameter_mm)
    return atomic_write_text(path, json.dumps(d, indent=1) + "\n")
