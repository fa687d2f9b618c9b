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
"""

from __future__ import annotations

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
    "calibration_info",
]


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


def read_calibration(path, image_size: tuple[int, int] | None = None, name: str = "cam1") -> Camera:
    """Read either format (detected from content) into a :class:`recon.Camera`.

    ``image_size`` (width, height) is needed for ``JT_INTCALIB``, which stores none;
    for MayaCam it is checked against the file's size when given.
    """
    fmt = detect_calibration_format(path)
    if fmt == "jt_intcalib":
        if image_size is None:
            raise CalibrationFileError(f"{path}: a JT_INTCALIB file has no image size; give the frame's width and height")
        return read_jt_intcalib(path).camera(int(image_size[0]), int(image_size[1]), name=name)
    camera = read_mayacam(path, name=name)
    if image_size is not None and tuple(int(v) for v in image_size) != camera.image_size:
        raise CalibrationFileError(
            f"{path}: calibrated for {camera.width}x{camera.height} images, but the frame is "
            f"{int(image_size[0])}x{int(image_size[1])}"
        )
    return camera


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


def calibration_info(path) -> dict:
    """What a calibration file holds, for ``fluorokin info``."""
    fmt = detect_calibration_format(path)
    if fmt == "jt_intcalib":
        jt = read_jt_intcalib(path)
        return {
            "format": "JT_INTCALIB",
            "principal_distance_mm": jt.principal_distance_mm,
            "principal_point_mm": [jt.principal_point_x_mm, jt.principal_point_y_mm],
            "pixel_pitch_mm": jt.pixel_pitch_mm,
            "focal_length_px": jt.principal_distance_mm / jt.pixel_pitch_mm,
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
    }

