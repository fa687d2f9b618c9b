"""Knee kinematics: anatomical coordinate systems (ACS) and Grood & Suntay joint angles.

Pure numpy; no files. Every ACS here is a 4x4 matrix ``ACS -> model`` (its columns are
the x, y, z axes and the origin expressed in the bone model's coordinates), so the ACS
in the world at a frame is ``pose @ acs`` (``pose``: model -> world, camera 1).

Axes (ISB): **x anterior, y superior, z to the subject's right** for both bones and
both sides; z is therefore lateral for a right knee and medial for a left knee. This
is the frame used by :mod:`recon.knee` and by the bone population.

Anatomical coordinate systems
-----------------------------
* Femur (:func:`femur_acs`): origin at the midpoint of the epicondyles; y from there to
  the hip centre (the mechanical axis); z along the transepicondylar axis (lateral minus
  medial epicondyle for a right knee, medial minus lateral for a left knee), made
  perpendicular to y; x = y cross z.
* Tibia (:func:`tibia_acs`): origin at the plateau centre; y from the ankle centre
  (midpoint of the malleoli) to the origin; z from the medial to the lateral condyle
  (right knee; reversed for a left knee), made perpendicular to y; x = y cross z.
* From SSM landmark vertex lists: :func:`femur_acs_from_regions` and
  :func:`tibia_acs_from_regions` (hip centre = least-squares sphere through the
  femoral-head region; plateau centre = centroid of the plateau region).
* Other meshes: :func:`principal_axes_acs` (PCA of the vertices, signs and the choice
  of the anterior axis taken from hint directions, by default the model frame's own
  axes) or :func:`model_axes_acs` (the model frame is the ACS, up to a signed axis
  permutation such as ``"-y+z-x"``).

Grood & Suntay joint coordinate system (:func:`grood_suntay`)
-------------------------------------------------------------
``e1`` = the femur's z axis (flexion-extension axis, fixed in the femur), ``e3`` = the
tibia's y axis (long axis, internal-external rotation, fixed in the tibia),
``e2 = e3 x e1 / |e3 x e1|`` the floating axis (ab/adduction; anterior at zero angles).
With the femur's axes ``Xf, Yf, Zf`` and the tibia's ``Xt, Yt, Zt`` (world), and
``s = +1`` for a right knee, ``-1`` for a left knee:

* flexion   ``= -atan2(e2 . Yf, e2 . Xf)`` — positive when the ankle swings posteriorly;
* adduction ``= s * asin(e1 . e3)`` — positive is varus (the distal tibia moves medially);
* internal rotation ``= s * atan2(Zt . e2, Xt . e2)`` — positive turns the tibia's
  anterior face medially.

Equivalently the tibia -> femur rotation is
``Rz(-flexion) Rx(s * adduction) Ry(s * internal)`` (intrinsic, scipy ``"ZXY"``), the
convention of :class:`recon.knee.JointPose`; left knees mirror so that flexion, varus
and internal rotation are positive on both sides.

Translations: ``H`` is the vector from the femoral origin to the tibial origin (world,
mm), decomposed on the (non-orthogonal) joint axes as Grood & Suntay do,
``H = q1 e1 + q2 e2 + q3 e3``:

* ``ml_mm  = s * q1`` — positive: the tibia is lateral of the femoral origin (both sides);
* ``ap_mm  = q2``     — positive: the tibia is anterior (anterior drawer);
* ``pd_mm  = q3``     — positive: the tibial origin is proximal along the tibia's long
  axis (usually negative: the plateau lies below the epicondyles; joint distraction
  makes it more negative).

``q1 = (H.e1 - c H.e3) / (1 - c^2)``, ``q2 = H.e2``, ``q3 = (H.e3 - c H.e1) / (1 - c^2)``
with ``c = e1 . e3``. At 90 deg adduction (``e1`` parallel to ``e3``) the system is
singular and everything is NaN.

Smoothing (:func:`smooth_series`) is optional and never applied implicitly; exports
say when it was used.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

__all__ = [
    "KinematicsError", "JointKinematics", "side_sign", "anatomical_frame", "sphere_fit", "femur_acs",
    "tibia_acs", "femur_acs_from_regions", "tibia_acs_from_regions", "principal_axes_acs", "model_axes_acs",
    "parse_axes_spec", "grood_suntay", "joint_matrix", "smooth_series", "JOINT_FIELDS",
]

#: The six joint values in :class:`JointKinematics`, in export order.
JOINT_FIELDS = ("flexion_deg", "adduction_deg", "internal_rotation_deg", "ml_mm", "ap_mm", "pd_mm")


class KinematicsError(ValueError):
    """Landmarks or frames that cannot define an anatomical frame or a joint angle."""


def side_sign(side: str) -> float:
    """+1 for a right knee, -1 for a left knee."""
    if side not in ("right", "left"):
        raise KinematicsError(f"side must be 'right' or 'left', got {side!r}")
    return 1.0 if side == "right" else -1.0


# ---------------------------------------------------------------------------------------------
# Anatomical frames
# ---------------------------------------------------------------------------------------------
def anatomical_frame(origin, y_axis, z_hint) -> np.ndarray:
    """A right-handed 4x4 frame: y along ``y_axis``, z = ``z_hint`` made perpendicular to y, x = y x z."""
    y = np.asarray(y_axis, float).reshape(3)
    ny = np.linalg.norm(y)
    if not np.isfinite(ny) or ny < 1e-9:
        raise KinematicsError("degenerate anatomical frame: the long (y) axis has no length")
    y = y / ny
    z = np.asarray(z_hint, float).reshape(3)
    z = z - (z @ y) * y
    nz = np.linalg.norm(z)
    if not np.isfinite(nz) or nz < 1e-9 * max(1.0, np.linalg.norm(z_hint)):
        raise KinematicsError("degenerate anatomical frame: the medial-lateral direction is parallel to the long axis")
    z = z / nz
    x = np.cross(y, z)
    m = np.eye(4)
    m[:3, :3] = np.c_[x, y, z]
    m[:3, 3] = np.asarray(origin, float).reshape(3)
    return m


def sphere_fit(points) -> tuple[np.ndarray, float]:
    """Least-squares sphere through (N, 3) points: ``(centre, radius)`` (mm)."""
    p = np.asarray(points, dtype=float).reshape(-1, 3)
    if len(p) < 4:
        raise KinematicsError(f"a sphere fit needs at least 4 points, got {len(p)}")
    a = np.c_[2.0 * p, np.ones(len(p))]
    b = (p * p).sum(axis=1)
    x, *_ = np.linalg.lstsq(a, b, rcond=None)
    centre = x[:3]
    return centre, float(np.sqrt(max(x[3] + centre @ centre, 0.0)))


def femur_acs(hip_centre, lateral_epicondyle, medial_epicondyle, side: str = "right") -> np.ndarray:
    """Femur ACS (4x4, ACS -> model) from three points in model coordinates (mm)."""
    lat, med = np.asarray(lateral_epicondyle, float), np.asarray(medial_epicondyle, float)
    origin = 0.5 * (lat + med)
    return anatomical_frame(origin, np.asarray(hip_centre, float) - origin, side_sign(side) * (lat - med))


def tibia_acs(plateau_centre, ankle_centre, lateral_condyle, medial_condyle, side: str = "right") -> np.ndarray:
    """Tibia ACS (4x4, ACS -> model) from four points in model coordinates (mm)."""
    origin = np.asarray(plateau_centre, float)
    lat, med = np.asarray(lateral_condyle, float), np.asarray(medial_condyle, float)
    return anatomical_frame(origin, origin - np.asarray(ankle_centre, float), side_sign(side) * (lat - med))


def _region(vertices: np.ndarray, landmarks: dict, name: str, what: str) -> np.ndarray:
    if name not in landmarks:
        raise KinematicsError(f"{what}: landmark region {name!r} is missing (have: {', '.join(sorted(landmarks)) or 'none'})")
    idx = np.asarray(landmarks[name], dtype=np.int64).reshape(-1)
    if idx.size == 0 or idx.min() < 0 or idx.max() >= len(vertices):
        raise KinematicsError(f"{what}: landmark region {name!r} refers to vertices outside the mesh ({len(vertices)} vertices)")
    return vertices[idx]


def femur_acs_from_regions(vertices, landmarks: dict, side: str = "right") -> np.ndarray:
    """Femur ACS from SSM landmark vertex lists: ``head`` (region), ``lateral_epicondyle``, ``medial_epicondyle``."""
    v = np.asarray(vertices, float)
    hip, _ = sphere_fit(_region(v, landmarks, "head", "femur"))
    lat = _region(v, landmarks, "lateral_epicondyle", "femur").mean(axis=0)
    med = _region(v, landmarks, "medial_epicondyle", "femur").mean(axis=0)
    return femur_acs(hip, lat, med, side)


def tibia_acs_from_regions(vertices, landmarks: dict, side: str = "right", fibula_vertices=None,
                           fibula_landmarks: dict | None = None) -> np.ndarray:
    """Tibia ACS from SSM landmark vertex lists.

    Uses ``plateau`` (region: origin = its centroid), ``lateral_condyle``, ``medial_condyle``,
    ``medial_malleolus`` and, when the fibula (same frame) is given, its
    ``lateral_malleolus``; the ankle centre is the malleoli midpoint. Without the fibula
    the ankle centre is the medial malleolus alone, which tilts the long axis by a few
    degrees (documented approximation).
    """
    v = np.asarray(vertices, float)
    origin = _region(v, landmarks, "plateau", "tibia").mean(axis=0)
    lat = _region(v, landmarks, "lateral_condyle", "tibia").mean(axis=0)
    med = _region(v, landmarks, "medial_condyle", "tibia").mean(axis=0)
    ankle = _region(v, landmarks, "medial_malleolus", "tibia").mean(axis=0)
    if fibula_vertices is not None and fibula_landmarks:
        fib = _region(np.asarray(fibula_vertices, float), fibula_landmarks, "lateral_malleolus", "fibula").mean(axis=0)
        ankle = 0.5 * (ankle + fib)
    return tibia_acs(origin, ankle, lat, med, side)


def principal_axes_acs(vertices, superior_hint=(0.0, 1.0, 0.0), anterior_hint=(1.0, 0.0, 0.0),
                       origin: str = "centroid", end_fraction: float = 0.15) -> np.ndarray:
    """An ACS from the principal axes of a mesh's vertices (for meshes without landmarks).

    y = the first principal axis (the long axis), signed to agree with ``superior_hint``;
    x = whichever of the other two principal axes is closer to ``anterior_hint``, signed
    to agree with it; z = x cross y (so z points right when the hints are an ISB-like
    model frame). ``origin``: ``"centroid"`` of the vertices, or ``"inferior"`` /
    ``"superior"``: the centroid of the vertices within ``end_fraction`` of the long
    extent at that end (the knee end is ``"inferior"`` for a femur, ``"superior"`` for a
    tibia). Vertex PCA is a crude ACS: it has no anatomical meaning for implant
    components; use :func:`model_axes_acs` or picked landmarks for those.
    """
    v = np.asarray(vertices, float).reshape(-1, 3)
    if len(v) < 4:
        raise KinematicsError(f"principal axes need at least 4 vertices, got {len(v)}")
    centre = v.mean(axis=0)
    _, s, vt = np.linalg.svd(v - centre, full_matrices=False)
    if s[0] < 1e-9 or s[0] - s[1] < 1e-6 * s[0]:
        raise KinematicsError("principal axes: the mesh has no distinct long axis")
    sup, ant = np.asarray(superior_hint, float), np.asarray(anterior_hint, float)
    y = vt[0] * (1.0 if vt[0] @ sup >= 0 else -1.0)
    others = vt[1:3]
    k = int(np.argmax(np.abs(others @ ant)))
    x = others[k] * (1.0 if others[k] @ ant >= 0 else -1.0)
    z = np.cross(x, y)
    t = (v - centre) @ y
    lo, hi = t.min(), t.max()
    if origin == "centroid":
        o = centre
    elif origin == "inferior":
        o = v[t <= lo + end_fraction * (hi - lo)].mean(axis=0)
    elif origin == "superior":
        o = v[t >= hi - end_fraction * (hi - lo)].mean(axis=0)
    else:
        raise KinematicsError(f"origin must be 'centroid', 'inferior' or 'superior', got {origin!r}")
    m = np.eye(4)
    m[:3, :3] = np.c_[x, y, z]
    m[:3, 3] = o
    return m


_AXES_RE = re.compile(r"^([+-])([xyz])([+-])([xyz])([+-])([xyz])$")


def parse_axes_spec(spec: str) -> np.ndarray:
    """``"+x+y+z"``-style spec -> the 3x3 whose columns are the ACS axes (anterior, superior, right) in model axes.

    The three signed letters name the model axes that point anterior, superior and to the
    right, e.g. ``"-y+z-x"``: anterior = model -y, superior = model +z, right = model -x.
    """
    m = _AXES_RE.match(str(spec).replace(" ", ""))
    if not m or len({m.group(2), m.group(4), m.group(6)}) != 3:
        raise KinematicsError(f"axes spec {spec!r}: expected three signed, distinct model axes such as '+x+y+z' "
                              "or '-y+z-x' (anterior, superior, right)")
    cols = []
    for sign, axis in ((m.group(1), m.group(2)), (m.group(3), m.group(4)), (m.group(5), m.group(6))):
        c = np.zeros(3)
        c["xyz".index(axis)] = 1.0 if sign == "+" else -1.0
        cols.append(c)
    r = np.stack(cols, axis=1)
    if np.linalg.det(r) < 0:
        raise KinematicsError(f"axes spec {spec!r} is left-handed (anterior x superior must equal right)")
    return r


def model_axes_acs(spec: str = "+x+y+z", origin=(0.0, 0.0, 0.0)) -> np.ndarray:
    """The model frame (up to a signed axis permutation, see :func:`parse_axes_spec`) as the ACS."""
    m = np.eye(4)
    m[:3, :3] = parse_axes_spec(spec)
    m[:3, 3] = np.asarray(origin, float).reshape(3)
    return m


# ---------------------------------------------------------------------------------------------
# Grood & Suntay
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class JointKinematics:
    """Grood & Suntay angles (deg) and translations (mm) per frame; arrays of shape (N,) (NaN = undefined)."""

    flexion_deg: np.ndarray
    adduction_deg: np.ndarray
    internal_rotation_deg: np.ndarray
    ml_mm: np.ndarray
    ap_mm: np.ndarray
    pd_mm: np.ndarray
    side: str = "right"

    def as_array(self) -> np.ndarray:
        """(N, 6) in :data:`JOINT_FIELDS` order."""
        return np.stack([np.atleast_1d(getattr(self, f)) for f in JOINT_FIELDS], axis=-1)

    def __len__(self) -> int:
        return int(np.atleast_1d(self.flexion_deg).shape[0])


def _stack44(m, what: str) -> np.ndarray:
    a = np.asarray(getattr(m, "matrix", m), dtype=float)
    if a.shape[-2:] != (4, 4):
        raise KinematicsError(f"{what} must be 4x4 matrices, got shape {a.shape}")
    return a.reshape(-1, 4, 4)


def grood_suntay(femur_acs_world, tibia_acs_world, side: str = "right") -> JointKinematics:
    """Knee joint angles and translations from the femur and tibia ACS in the world.

    Parameters
    ----------
    femur_acs_world, tibia_acs_world : (4, 4) or (N, 4, 4)
        ``pose @ acs`` of each bone (ACS -> world). Frames with NaN give NaN.
    side : "right" or "left" (see the module notes for the sign conventions).
    """
    s = side_sign(side)
    f = _stack44(femur_acs_world, "femur_acs_world")
    t = _stack44(tibia_acs_world, "tibia_acs_world")
    if len(f) != len(t):
        raise KinematicsError(f"femur and tibia frames differ in number: {len(f)} and {len(t)}")
    xf, yf, e1 = f[:, :3, 0], f[:, :3, 1], f[:, :3, 2]
    xt, e3, zt = t[:, :3, 0], t[:, :3, 1], t[:, :3, 2]
    with np.errstate(invalid="ignore", divide="ignore"):
        e2 = np.cross(e3, e1)
        n2 = np.linalg.norm(e2, axis=1, keepdims=True)
        e2 = np.where(n2 > 1e-12, e2 / n2, np.nan)
        dot = lambda a, b: np.einsum("ij,ij->i", a, b)  # noqa: E731
        c = np.clip(dot(e1, e3), -1.0, 1.0)
        flexion = -np.degrees(np.arctan2(dot(e2, yf), dot(e2, xf)))
        adduction = s * np.degrees(np.arcsin(c))
        internal = s * np.degrees(np.arctan2(dot(zt, e2), dot(xt, e2)))
        h = t[:, :3, 3] - f[:, :3, 3]
        he1, he3 = dot(h, e1), dot(h, e3)
        det = 1.0 - c * c
        det = np.where(det > 1e-12, det, np.nan)
        q1 = (he1 - c * he3) / det
        q2 = dot(h, e2)
        q3 = (he3 - c * he1) / det
    single = np.ndim(getattr(femur_acs_world, "matrix", femur_acs_world)) == 2
    out = [flexion, adduction, internal, s * q1, q2, q3]
    if single:
        out = [float(v[0]) for v in out]
    return JointKinematics(*out, side=side)


def joint_matrix(flexion_deg, adduction_deg, internal_rotation_deg, ml_mm=0.0, ap_mm=0.0, pd_mm=0.0,
                 side: str = "right") -> np.ndarray:
    """The tibia ACS in the femur ACS (4x4) for given joint values: the inverse of :func:`grood_suntay`.

    ``grood_suntay(np.eye(4), joint_matrix(...))`` returns the same values (for |adduction| < 90).
    """
    from scipy.spatial.transform import Rotation

    s = side_sign(side)
    r = Rotation.from_euler("ZXY", [-flexion_deg, s * adduction_deg, s * internal_rotation_deg], degrees=True).as_matrix()
    e1 = np.array([0.0, 0.0, 1.0])
    e3 = r[:, 1]
    e2 = np.cross(e3, e1)
    e2 /= np.linalg.norm(e2)
    m = np.eye(4)
    m[:3, :3] = r
    m[:3, 3] = s * ml_mm * e1 + ap_mm * e2 + pd_mm * e3
    return m


def smooth_series(frames, values, sigma_frames: float = 2.0, angles: bool = False) -> np.ndarray:
    """OPTIONAL temporal smoothing: a Gaussian kernel average over frame numbers (gaps and NaN allowed).

    ``frames`` (N,) frame numbers (need not be contiguous); ``values`` (N,) or (N, K).
    Each output is the Gaussian-weighted mean (sigma in frames, kernel cut at 3 sigma) of the
    finite values nearby; frames whose own value is NaN stay NaN (nothing is filled in). ``angles=True`` unwraps
    degrees first so a jump across +/-180 does not smear. This changes the data: exports mark
    smoothed values as such. ``sigma_frames <= 0`` returns a copy.
    """
    fr = np.asarray(frames, dtype=float).reshape(-1)
    v = np.array(values, dtype=float)
    one = v.ndim == 1
    v = v.reshape(len(fr), -1)
    if len(fr) != len(v):
        raise KinematicsError(f"smoothing: {len(fr)} frames but {len(v)} values")
    if sigma_frames <= 0 or len(fr) == 0:
        return v.reshape(-1) if one else v
    if angles:
        for k in range(v.shape[1]):
            ok = np.isfinite(v[:, k])
            if ok.any():
                v[ok, k] = np.degrees(np.unwrap(np.radians(v[ok, k])))
    d = fr[:, None] - fr[None, :]
    w = np.exp(-0.5 * (d / sigma_frames) ** 2) * (np.abs(d) <= 3.0 * sigma_frames)
    out = np.empty_like(v)
    for k in range(v.shape[1]):
        ok = np.isfinite(v[:, k])
        ww = w[:, ok]
        den = ww.sum(axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            out[:, k] = np.where(den > 0, ww @ v[ok, k] / np.where(den > 0, den, 1.0), np.nan)
        out[~ok, k] = np.nan  # no value is invented where there was none
    return out.reshape(-1) if one else out
