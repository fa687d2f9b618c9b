"""Pose files of the field: JointTrack ``.jts`` / ``.jtak`` and Autoscoper ``.tra``; read and written here only.

``.jts``: a ``JT_EULER_312`` line, a header line, then one row per frame:
``x_tran, y_tran, z_tran, z_rot, x_rot, y_rot`` (mm, deg), R = Rz Rx Ry, model -> camera.
``.jtak`` (JointTrack Auto): ``JTA_EULER_KINEMATICS``, a header, rows of the same six numbers.
``.tra``: no header, one line per frame, 16 comma-separated values per bone (row-major 4x4),
NaN for frames that were not tracked.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np

from recon.pose import Pose

from .atomic import atomic_write_text

__all__ = [
    "PoseFileError", "parse_jt_euler312", "read_jts_rows", "read_jts", "write_jts", "read_tra", "write_tra",
]

JTS_HEADER = "JT_EULER_312"
JTAK_HEADER = "JTA_EULER_KINEMATICS"
_JTS_COLUMNS = "          x_tran,          y_tran,          z_tran,                   z_rot,           x_rot,           y_rot"


class PoseFileError(ValueError):
    """A pose file that cannot be used; the message names the file, line and field."""


def parse_jt_euler312(text: str, what: str = "pose") -> Pose:
    """``"x,y,z,zrot,xrot,yrot"`` (mm, deg; JointTrack JT_EULER_312) -> :class:`Pose`, as typed on a command line."""
    parts = [p for p in str(text).replace(" ", "").split(",") if p]
    if len(parts) != 6:
        raise PoseFileError(f"{what} {text!r}: expected 6 comma-separated numbers x,y,z,zrot,xrot,yrot (mm, deg)")
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise PoseFileError(f"{what} {text!r}: every value must be a number") from None
    if not all(math.isfinite(v) for v in values):
        raise PoseFileError(f"{what} {text!r}: values must be finite")
    return Pose.from_jt_euler312(*values)


def _lines(path) -> list[str]:
    path = Path(path)
    if not path.is_file():
        raise PoseFileError(f"{path}: pose file not found")
    try:
        return path.read_text(encoding="utf-8-sig").splitlines()
    except UnicodeDecodeError:
        raise PoseFileError(f"{path}: not a text pose file") from None


def read_jts_rows(path) -> np.ndarray:
    """The (N, 6) numeric rows of a ``.jts`` or ``.jtak`` file, as written (no unit conversion)."""
    lines = _lines(path)
    first = lines[0].strip().upper() if lines else ""
    if first not in (JTS_HEADER, JTAK_HEADER):
        raise PoseFileError(f"{path}: expected a {JTS_HEADER} or {JTAK_HEADER} first line, found {first[:40]!r}")
    rows = []
    for number, line in enumerate(lines[2:], start=3):
        tokens = [t for t in re.split(r"[\s,]+", line.strip()) if t]
        if not tokens:
            continue
        if len(tokens) != 6:
            raise PoseFileError(f"{path}: line {number} has {len(tokens)} values, expected 6")
        try:
            values = [float(t) for t in tokens]
        except ValueError:
            raise PoseFileError(f"{path}: line {number} holds a value that is not a number: {line.strip()[:80]!r}") from None
        if not all(math.isfinite(v) for v in values):
            raise PoseFileError(f"{path}: line {number} holds a NaN or infinite value")
        rows.append(values)
    return np.array(rows, dtype=float).reshape(-1, 6)


def read_jts(path) -> list[Pose]:
    """Poses from a ``JT_EULER_312`` file (mm, degrees)."""
    return [Pose.from_jt_euler312(*row) for row in read_jts_rows(path)]


def write_jts(path, poses) -> Path:
    """Write poses (``Pose`` objects, or None for a frame without a pose is not allowed in .jts)."""
    lines = [JTS_HEADER, _JTS_COLUMNS]
    for i, pose in enumerate(poses):
        if pose is None:
            raise PoseFileError(f"{path}: frame {i} has no pose; .jts cannot store gaps (use .tra)")
        lines.append(",".join(f"{v:16.9f}" for v in pose.as_jt_euler312()))
    return atomic_write_text(path, "\n".join(lines) + "\n")


def read_tra(path, n_bones: int | None = None) -> list[list[Pose | None]]:
    """Autoscoper ``.tra``: per frame, a list with one pose (or None for NaN) per bone."""
    lines = _lines(path)
    frames = []
    for number, line in enumerate(lines, start=1):
        tokens = [t for t in re.split(r"[\s,]+", line.strip()) if t]
        if not tokens:
            continue
        if len(tokens) % 16:
            raise PoseFileError(f"{path}: line {number} has {len(tokens)} values, expected a multiple of 16")
        try:
            values = np.array([float(t) for t in tokens])
        except ValueError:
            raise PoseFileError(f"{path}: line {number} holds a value that is not a number") from None
        bones = []
        for b, block in enumerate(values.reshape(-1, 16)):
            if np.all(np.isnan(block)):
                bones.append(None)
                continue
            try:
                bones.append(Pose(block.reshape(4, 4)))
            except ValueError as exc:
                raise PoseFileError(f"{path}: line {number}, bone {b}: {exc}") from None
        if n_bones is not None and len(bones) != n_bones:
            raise PoseFileError(f"{path}: line {number} has {len(bones)} bones, expected {n_bones}")
        frames.append(bones)
    return frames


def write_tra(path, frames) -> Path:
    """``frames``: per frame a list of poses (or None for untracked), one per bone."""
    lines = []
    for frame in frames:
        values = []
        for pose in frame:
            values += ["NaN"] * 16 if pose is None else [repr(float(v)) for v in pose.matrix.ravel()]
        lines.append(",".join(values))
    return atomic_write_text(path, "\n".join(lines) + "\n")

