"""A knee joint built from one subject's femur, tibia and fibula: anatomical frames and contact.

In the bone population each bone of a reconstructed subject scales about its own fixed
centre, so a subject's femur and tibia are not in a realistic relation (only the mean
has a real knee). :func:`build_knee` gives every bone its own model frame (its
anatomical frame) and constructs the joint: the tibia is placed against the femur the
way the mean's tibia sits against the mean's femur (relative rotation copied, relative
position scaled by the epicondylar width), then seated so that the femoral condyles
rest on the tibial plateau with a cartilage gap in both compartments.

Anatomical frames (approximate, Grood & Suntay / ISB-like, documented here)
---------------------------------------------------------------------------
Every frame has x anterior, y superior, z to the subject's RIGHT (ISB), so z is lateral
for a right knee and medial for a left knee.

* Femur: origin at the midpoint of the epicondyles; y from there to the hip centre
  (least-squares sphere through the femoral-head region) -- the mechanical axis; z along
  the transepicondylar axis (lateral minus medial epicondyle for a right knee), made
  perpendicular to y; x = y cross z. The **flexion axis is the femur's z axis** through
  the origin.
* Tibia: origin at the centroid of the tibial articular (plateau) region; y from the
  ankle centre (midpoint of the malleoli, the lateral one on the fibula) to that
  origin; z from the medial to the lateral condyle point (right knee), perpendicular to
  y; x = y cross z. The **long (internal-external rotation) axis is the tibia's y axis**.
* Fibula: expressed in the tibia's frame and rigidly attached (its pose is the tibia's).

The knee frame is the femur's frame (``femur_to_knee`` is the identity); the tibia's
place in it is the joint pose :meth:`Knee.tibia_to_femur`.

Joint parameters
----------------
A relative pose is ``tibia -> femur = [R, t]`` with ``R = Rz(-flexion) Rx(adduction)
Ry(internal)`` -- the Grood & Suntay sequence (femur z, floating x, tibia y), as
``Rotation.from_euler("ZXY", [-flexion, adduction, internal])`` -- and ``t`` such that the
femur's origin sits at ``femur_origin_in_tibia_mm`` (anterior, superior, right; tibia
frame). Positive flexion swings the ankle posteriorly. For a left knee ``internal``
and ``adduction`` change sign so that positive means internal rotation / adduction
(varus) on both sides. Femoral roll-back moves the femur's origin posteriorly
(``-x``) in the tibia's frame.

Contact ("seating")
-------------------
Height maps along the tibia's y axis on a 1 mm grid over the tibial articular region:
the highest tibial articular surface and the lowest femoral surface per cell; the gap
is their difference (negative = interpenetration). The medial and lateral
compartments are the cells beyond +/- ``eminence_half_width_mm`` of the tibia's
mid-condylar plane. :func:`seat_knee` solves the superior position of the femur and the
adduction angle so that both compartment gaps equal the cartilage gap (Newton on the
two compartment minima, finite-difference Jacobian), the adduction moving at most 6 deg
from its starting value (else the closer compartment touches and the other stays open).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numba
import numpy as np
from scipy.spatial.transform import Rotation

from .kinematics import anatomical_frame, side_sign, sphere_fit
from .mesh import MeshError, SurfaceMesh

__all__ = [
    "KneeLandmarks", "Knee", "KneeContact", "JointPose", "build_knee", "seat_knee", "femur_frame",
    "tibia_frame", "sphere_fit", "rigid_transform", "joint_angles", "landmarks_from_population",
    "knee_from_population",
]

#: Femur faces within this distance of the femur's origin take part in the contact height map.
_DISTAL_FEMUR_RADIUS_MM = 75.0


# ---------------------------------------------------------------------------------------------
# Landmarks and frames
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class KneeLandmarks:
    """Vertex indices (into each bone's own vertex array) that define the frames and the contact.

    ``femur_articular`` / ``tibia_articular`` are the distal femoral and tibial plateau
    contact surfaces; ``femur_head`` the femoral-head region (for the hip centre).
    """

    femur_articular: np.ndarray
    femur_head: np.ndarray
    femur_lateral_epicondyle: int
    femur_medial_epicondyle: int
    tibia_articular: np.ndarray
    tibia_lateral_condyle: int
    tibia_medial_condyle: int
    tibia_medial_malleolus: int
    fibula_lateral_malleolus: int

    def __post_init__(self):
        for name in ("femur_articular", "femur_head", "tibia_articular"):
            a = np.unique(np.asarray(getattr(self, name), dtype=np.int64).reshape(-1))
            if a.size == 0:
                raise ValueError(f"landmark region {name!r} is empty")
            a.setflags(write=False)
            object.__setattr__(self, name, a)
        for name in ("femur_lateral_epicondyle", "femur_medial_epicondyle", "tibia_lateral_condyle",
                     "tibia_medial_condyle", "tibia_medial_malleolus", "fibula_lateral_malleolus"):
            object.__setattr__(self, name, int(np.asarray(getattr(self, name)).reshape(-1)[0]))


def femur_frame(vertices, landmarks: KneeLandmarks, side: str = "right") -> np.ndarray:
    """The femur's anatomical frame as a 4x4 (frame -> the vertices' coordinates); see the module notes."""
    v = np.asarray(vertices, float)
    hip, _ = sphere_fit(v[landmarks.femur_head])
    lat, med = v[landmarks.femur_lateral_epicondyle], v[landmarks.femur_medial_epicondyle]
    origin = 0.5 * (lat + med)
    return anatomical_frame(origin, hip - origin, side_sign(side) * (lat - med))


def tibia_frame(tibia_vertices, fibula_vertices, landmarks: KneeLandmarks, side: str = "right") -> np.ndarray:
    """The tibia's anatomical frame as a 4x4 (frame -> the vertices' coordinates); see the module notes."""
    t = np.asarray(tibia_vertices, float)
    origin = t[landmarks.tibia_articular].mean(axis=0)
    medial_malleolus = t[landmarks.tibia_medial_malleolus]
    if fibula_vertices is not None:
        ankle = 0.5 * (medial_malleolus + np.asarray(fibula_vertices, float)[landmarks.fibula_lateral_malleolus])
    else:
        ankle = medial_malleolus
    lat, med = t[landmarks.tibia_lateral_condyle], t[landmarks.tibia_medial_condyle]
    return anatomical_frame(origin, origin - ankle, side_sign(side) * (lat - med))


def rigid_transform(source, target) -> np.ndarray:
    """Least-squares rigid 4x4 (Kabsch, no scaling) taking (N, 3) ``source`` onto ``target``."""
    a, b = np.asarray(source, float), np.asarray(target, float)
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    u, _, vt = np.linalg.svd((a - ca).T @ (b - cb))
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    m = np.eye(4)
    m[:3, :3] = r
    m[:3, 3] = cb - r @ ca
    return m


def _inv(m) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = m[:3, :3].T
    out[:3, 3] = -m[:3, :3].T @ m[:3, 3]
    return out


# ---------------------------------------------------------------------------------------------
# Joint pose
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class JointPose:
    """Tibia relative to femur in joint terms (deg, mm); see the module notes for the definition.

    ``femur_origin_in_tibia_mm`` is where the femur's origin (epicondyle midpoint) lies in
    the tibia's frame: (anterior, superior, right).
    """

    flexion_deg: float = 0.0
    adduction_deg: float = 0.0
    internal_rotation_deg: float = 0.0
    femur_origin_in_tibia_mm: tuple = (0.0, 30.0, 0.0)

    def matrix(self, side: str = "right") -> np.ndarray:
        """The 4x4 tibia -> femur transform."""
        s = side_sign(side)
        r = Rotation.from_euler(
            "ZXY", [-self.flexion_deg, s * self.adduction_deg, s * self.internal_rotation_deg], degrees=True
        ).as_matrix()
        m = np.eye(4)
        m[:3, :3] = r
        m[:3, 3] = -r @ np.asarray(self.femur_origin_in_tibia_mm, float)
        return m

    @classmethod
    def from_matrix(cls, tibia_to_femur, side: str = "right") -> "JointPose":
        m = np.asarray(tibia_to_femur, float)
        s = side_sign(side)
        z, x, y = Rotation.from_matrix(m[:3, :3]).as_euler("ZXY", degrees=True)
        origin = -m[:3, :3].T @ m[:3, 3]
        return cls(float(-z), float(s * x), float(s * y), tuple(float(v) for v in origin))


def joint_angles(femur_pose, tibia_pose, side: str = "right") -> JointPose:
    """Joint angles from two model -> world poses (4x4) of bones in their anatomical model frames."""
    f = np.asarray(getattr(femur_pose, "matrix", femur_pose), float)
    t = np.asarray(getattr(tibia_pose, "matrix", tibia_pose), float)
    return JointPose.from_matrix(_inv(f) @ t, side)


# ---------------------------------------------------------------------------------------------
# The knee
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class KneeContact:
    """Gaps (mm) between the femur and the tibial articular surface along the tibia's long axis."""

    medial_gap_mm: float
    lateral_gap_mm: float
    min_gap_mm: float  # over the whole articular region, the eminence included


@dataclass(frozen=True, eq=False)
class Knee:
    """A femur, tibia and fibula in their own model (anatomical) frames, and the joint between them.

    Attributes
    ----------
    femur, tibia, fibula : meshes in their model frames (the fibula in the tibia's frame).
    femur_to_knee, tibia_to_knee : 4x4 neutral (0 deg flexion, seated) bone -> knee transforms.
        The knee frame is the femur's frame.
    neutral : the :class:`JointPose` at 0 deg flexion (seated).
    model_to_source : per bone, the 4x4 model -> input (population) coordinates.
    landmarks_mm : named points in their bone's model frame (e.g. ``femur/hip_centre``).
    """

    femur: SurfaceMesh
    tibia: SurfaceMesh
    fibula: SurfaceMesh | None
    neutral: JointPose
    side: str
    cartilage_gap_mm: float
    eminence_half_width_mm: float
    femur_articular: np.ndarray
    tibia_articular: np.ndarray
    model_to_source: dict
    landmarks_mm: dict
    contact: KneeContact | None = None
    name: str = "knee"
    _grid: dict = field(default_factory=dict, repr=False)

    @property
    def femur_to_knee(self) -> np.ndarray:
        return np.eye(4)

    @property
    def tibia_to_knee(self) -> np.ndarray:
        return self.neutral.matrix(self.side)

    @property
    def fibula_to_tibia(self) -> np.ndarray:
        return np.eye(4)

    @property
    def epicondylar_width_mm(self) -> float:
        return float(np.linalg.norm(self.landmarks_mm["femur/lateral_epicondyle"]
                                    - self.landmarks_mm["femur/medial_epicondyle"]))

    @property
    def flexion_axis(self) -> np.ndarray:
        """Unit flexion axis (femur z, to the subject's right) in the femur/knee frame."""
        return np.array([0.0, 0.0, 1.0])

    @property
    def long_axis(self) -> np.ndarray:
        """Unit long axis (tibia y, superior) in the tibia frame."""
        return np.array([0.0, 1.0, 0.0])

    def meshes(self) -> dict:
        out = {"femur": self.femur, "tibia": self.tibia}
        if self.fibula is not None:
            out["fibula"] = self.fibula
        return out

    def joint_pose(self, flexion_deg: float = 0.0, internal_rotation_deg: float = 0.0, rollback_mm: float = 0.0,
                   *, seat: bool = True, bicondylar: bool = True) -> JointPose:
        """The neutral joint pose flexed, internally rotated and rolled back, then (by default) seated."""
        ox, oy, oz = self.neutral.femur_origin_in_tibia_mm
        pose = replace(
            self.neutral,
            flexion_deg=float(flexion_deg),
            internal_rotation_deg=self.neutral.internal_rotation_deg + float(internal_rotation_deg),
            femur_origin_in_tibia_mm=(ox - float(rollback_mm), oy, oz),
        )
        if seat:
            pose, _ = seat_knee(self, pose, bicondylar=bicondylar)
        return pose

    def tibia_to_femur(self, flexion_deg: float = 0.0, internal_rotation_deg: float = 0.0, rollback_mm: float = 0.0,
                       *, seat: bool = True, bicondylar: bool = True) -> np.ndarray:
        """4x4 tibia -> femur at the given flexion (deg), extra internal rotation (deg) and roll-back (mm)."""
        return self.joint_pose(flexion_deg, internal_rotation_deg, rollback_mm, seat=seat,
                               bicondylar=bicondylar).matrix(self.side)

    def measure_contact(self, pose: JointPose | np.ndarray) -> KneeContact:
        """The compartment gaps for a joint pose (or a 4x4 tibia -> femur)."""
        m = pose.matrix(self.side) if isinstance(pose, JointPose) else np.asarray(pose, float)
        return _contact(self, m)


# ---------------------------------------------------------------------------------------------
# Height maps and seating
# ---------------------------------------------------------------------------------------------
@numba.njit(cache=True, nogil=True)
def _height_map(vertices, faces, x0, z0, h, nx, nz, take_max):
    """Orthographic height map along y on the (x, z) grid: max (or min) surface y per cell, NaN if none."""
    out = np.full((nx, nz), np.nan)
    for f in range(faces.shape[0]):
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        xa, ya, za = vertices[a, 0], vertices[a, 1], vertices[a, 2]
        xb, yb, zb = vertices[b, 0], vertices[b, 1], vertices[b, 2]
        xc, yc, zc = vertices[c, 0], vertices[c, 1], vertices[c, 2]
        det = (xb - xa) * (zc - za) - (xc - xa) * (zb - za)
        if abs(det) < 1e-12:
            continue
        i0 = max(int(math.ceil((min(xa, min(xb, xc)) - x0) / h)), 0)
        i1 = min(int(math.floor((max(xa, max(xb, xc)) - x0) / h)), nx - 1)
        j0 = max(int(math.ceil((min(za, min(zb, zc)) - z0) / h)), 0)
        j1 = min(int(math.floor((max(za, max(zb, zc)) - z0) / h)), nz - 1)
        for i in range(i0, i1 + 1):
            px = x0 + i * h
            for j in range(j0, j1 + 1):
                pz = z0 + j * h
                u = ((px - xa) * (zc - za) - (xc - xa) * (pz - za)) / det
                v = ((xb - xa) * (pz - za) - (px - xa) * (zb - za)) / det
                if u < -1e-9 or v < -1e-9 or u + v > 1.0 + 1e-9:
                    continue
                y = ya + u * (yb - ya) + v * (yc - ya)
                old = out[i, j]
                if old != old or (take_max and y > old) or ((not take_max) and y < old):
                    out[i, j] = y
    return out


def _faces_within(mesh: SurfaceMesh, vertex_ids) -> np.ndarray:
    keep = np.zeros(mesh.n_vertices, dtype=bool)
    keep[vertex_ids] = True
    return np.ascontiguousarray(mesh.faces[keep[mesh.faces].all(axis=1)])


def _contact_grid(knee: Knee) -> dict:
    grid = knee._grid
    if not grid:
        tibia = knee.tibia
        art_faces = _faces_within(tibia, knee.tibia_articular)
        # Grow the articular patch by one ring of faces so that its rim is covered.
        touched = np.zeros(tibia.n_vertices, dtype=bool)
        touched[knee.tibia_articular] = True
        ring = tibia.faces[touched[tibia.faces].any(axis=1)]
        if len(ring) > len(art_faces):
            art_faces = np.ascontiguousarray(ring)
        pts = tibia.vertices[np.unique(art_faces)]
        h = 1.0
        x0, z0 = math.floor(pts[:, 0].min()) - 1.0, math.floor(pts[:, 2].min()) - 1.0
        nx = int(math.ceil(pts[:, 0].max() - x0)) + 2
        nz = int(math.ceil(pts[:, 2].max() - z0)) + 2
        tib_h = _height_map(tibia.vertices, art_faces, x0, z0, h, nx, nz, True)
        # Only the articular cells: keep cells whose surface lies close to the plateau level.
        zs = z0 + h * np.arange(nz)
        split = float(knee.landmarks_mm["tibia/condyle_midpoint"][2])
        s = side_sign(knee.side)
        lateral_side = (zs - split) * s > knee.eminence_half_width_mm   # z is lateral for a right knee
        medial_side = (zs - split) * s < -knee.eminence_half_width_mm
        femur = knee.femur
        near = np.linalg.norm(femur.vertices, axis=1) < _DISTAL_FEMUR_RADIUS_MM
        fem_faces = np.ascontiguousarray(femur.faces[near[femur.faces].all(axis=1)])
        used = np.unique(fem_faces)
        remap = np.full(femur.n_vertices, -1, dtype=np.int64)
        remap[used] = np.arange(len(used))
        grid.update(
            x0=x0, z0=z0, h=h, nx=nx, nz=nz, tibia_height=tib_h,
            medial=np.broadcast_to(medial_side, (nx, nz)) & np.isfinite(tib_h),
            lateral=np.broadcast_to(lateral_side, (nx, nz)) & np.isfinite(tib_h),
            femur_vertices=np.ascontiguousarray(femur.vertices[used]),
            femur_faces=np.ascontiguousarray(remap[fem_faces], dtype=np.int64),
        )
    return grid


def _contact(knee: Knee, tibia_to_femur: np.ndarray) -> KneeContact:
    g = _contact_grid(knee)
    femur_to_tibia = _inv(tibia_to_femur)
    v = g["femur_vertices"] @ femur_to_tibia[:3, :3].T + femur_to_tibia[:3, 3]
    fem_h = _height_map(np.ascontiguousarray(v), g["femur_faces"], g["x0"], g["z0"], g["h"], g["nx"], g["nz"], False)
    gap = fem_h - g["tibia_height"]
    big = 1e9

    def masked_min(mask):
        vals = gap[mask & np.isfinite(gap)]
        return float(vals.min()) if vals.size else big

    whole = np.isfinite(gap)
    return KneeContact(masked_min(g["medial"]), masked_min(g["lateral"]), masked_min(whole))


def seat_knee(knee: Knee, pose: JointPose, *, gap_mm: float | None = None, bicondylar: bool = True,
              max_adduction_change_deg: float = 6.0, iterations: int = 15,
              tolerance_mm: float = 0.02) -> tuple[JointPose, KneeContact]:
    """Move the femur along the tibia's long axis (and, if ``bicondylar``, adjust the adduction angle)
    until the medial and lateral compartment gaps equal ``gap_mm`` (default: the knee's cartilage gap).

    The adduction angle moves at most ``max_adduction_change_deg`` from ``pose``'s; where that is not
    enough (or without ``bicondylar``) the smaller of the two gaps is set and the other stays larger.
    Returns the seated pose and its contact.
    """
    target = knee.cartilage_gap_mm if gap_mm is None else float(gap_mm)
    start_adduction = pose.adduction_deg

    def evaluate(p: JointPose):
        c = _contact(knee, p.matrix(knee.side))
        return c, np.array([c.medial_gap_mm, c.lateral_gap_mm])

    def moved(p: JointPose, d_add: float, d_sup: float) -> JointPose:
        ox, oy, oz = p.femur_origin_in_tibia_mm
        return replace(p, adduction_deg=p.adduction_deg + d_add, femur_origin_in_tibia_mm=(ox, oy + d_sup, oz))

    contact, gaps = evaluate(pose)
    if not np.all(gaps < 1e8):
        raise MeshError(f"{knee.name}: the femur does not lie over both tibial compartments at this pose")
    both = bicondylar
    for _ in range(iterations):
        residual = gaps - target
        if np.max(np.abs(residual if both else [residual.min()])) < tolerance_mm:
            break
        if not both:
            pose = moved(pose, 0.0, -float(residual.min()))
            contact, gaps = evaluate(pose)
            continue
        step_add, step_sup = 0.5, 0.5
        _, g_add = evaluate(moved(pose, step_add, 0.0))
        _, g_sup = evaluate(moved(pose, 0.0, step_sup))
        jac = np.c_[(g_add - gaps) / step_add, (g_sup - gaps) / step_sup]
        if abs(np.linalg.det(jac)) < 1e-6:
            delta = np.array([0.0, -float(residual.mean())])
        else:
            delta = -np.linalg.solve(jac, residual)
        delta[0] = float(np.clip(delta[0], -3.0, 3.0))   # degrees per step
        delta[1] = float(np.clip(delta[1], -10.0, 10.0))  # mm per step
        new_adduction = pose.adduction_deg + delta[0]
        lo, hi = start_adduction - max_adduction_change_deg, start_adduction + max_adduction_change_deg
        if not lo <= new_adduction <= hi:
            # The compartments cannot both touch within the allowed rotation: rest on the closer one.
            delta[0] = float(np.clip(new_adduction, lo, hi)) - pose.adduction_deg
            delta[1] = 0.0
            both = False
        pose = moved(pose, float(delta[0]), float(delta[1]))
        contact, gaps = evaluate(pose)
    return pose, contact


# ---------------------------------------------------------------------------------------------
# Building the knee
# ---------------------------------------------------------------------------------------------
def build_knee(
    femur: SurfaceMesh,
    tibia: SurfaceMesh,
    fibula: SurfaceMesh | None,
    landmarks: KneeLandmarks,
    *,
    side: str = "right",
    reference: Knee | None = None,
    cartilage_gap_mm: float = 4.0,
    eminence_half_width_mm: float = 6.0,
    name: str = "knee",
) -> Knee:
    """A seated knee from one subject's bones (vertices in any common frame, e.g. the population's).

    With ``reference=None`` (the population mean) the bones' own relation gives the neutral
    joint rotation and position. With a reference knee (build the mean first) the subject's
    relation is ignored: the reference's neutral rotation (its flexion removed) is copied and
    its femur-origin position is scaled by the ratio of epicondylar widths. Either way the
    flexion is set to 0 and the joint is seated (both compartment gaps = ``cartilage_gap_mm``).
    The fibula keeps its relation to the tibia and moves with it.
    """
    side_sign(side)
    if not cartilage_gap_mm >= 0:
        raise ValueError(f"the cartilage gap must be >= 0 mm, got {cartilage_gap_mm}")
    for mesh in (femur, tibia) + ((fibula,) if fibula is not None else ()):
        if not isinstance(mesh, SurfaceMesh):
            raise TypeError(f"expected recon.SurfaceMesh bones, got {type(mesh).__name__}")
    F = femur_frame(femur.vertices, landmarks, side)
    T = tibia_frame(tibia.vertices, None if fibula is None else fibula.vertices, landmarks, side)
    Fi, Ti = _inv(F), _inv(T)
    fem = femur.transformed(Fi)
    tib = tibia.transformed(Ti)
    fib = None if fibula is None else fibula.transformed(Ti)
    if fem.volume_mm3 < 0 or tib.volume_mm3 < 0:
        raise MeshError(f"{name}: bone faces are wound inward")

    fv, tv = fem.vertices, tib.vertices
    hip, _ = sphere_fit(fv[landmarks.femur_head])
    lat_t, med_t = tv[landmarks.tibia_lateral_condyle], tv[landmarks.tibia_medial_condyle]
    landmarks_mm = {
        "femur/hip_centre": hip,
        "femur/lateral_epicondyle": fv[landmarks.femur_lateral_epicondyle],
        "femur/medial_epicondyle": fv[landmarks.femur_medial_epicondyle],
        "femur/articular_centroid": fv[landmarks.femur_articular].mean(axis=0),
        "tibia/plateau_centre": np.zeros(3),
        "tibia/lateral_condyle": lat_t,
        "tibia/medial_condyle": med_t,
        "tibia/condyle_midpoint": 0.5 * (lat_t + med_t),
        "tibia/medial_malleolus": tv[landmarks.tibia_medial_malleolus],
    }
    if fib is not None:
        landmarks_mm["tibia/lateral_malleolus"] = fib.vertices[landmarks.fibula_lateral_malleolus]
        landmarks_mm["tibia/ankle_centre"] = 0.5 * (landmarks_mm["tibia/medial_malleolus"]
                                                     + landmarks_mm["tibia/lateral_malleolus"])
    else:
        landmarks_mm["tibia/ankle_centre"] = landmarks_mm["tibia/medial_malleolus"]
    landmarks_mm = {k: np.asarray(v, float) for k, v in landmarks_mm.items()}

    if reference is None:
        own = JointPose.from_matrix(Fi @ T, side)
        neutral = replace(own, flexion_deg=0.0)
    else:
        width = float(np.linalg.norm(landmarks_mm["femur/lateral_epicondyle"] - landmarks_mm["femur/medial_epicondyle"]))
        scale = width / reference.epicondylar_width_mm
        ref = reference.neutral
        neutral = replace(ref, flexion_deg=0.0,
                          femur_origin_in_tibia_mm=tuple(scale * np.asarray(ref.femur_origin_in_tibia_mm)))
    knee = Knee(
        femur=fem, tibia=tib, fibula=fib, neutral=neutral, side=side, cartilage_gap_mm=float(cartilage_gap_mm),
        eminence_half_width_mm=float(eminence_half_width_mm),
        femur_articular=landmarks.femur_articular, tibia_articular=landmarks.tibia_articular,
        model_to_source={"femur": F, "tibia": T, "fibula": T}, landmarks_mm=landmarks_mm, name=name,
    )
    seated, contact = seat_knee(knee, neutral)
    return replace(knee, neutral=seated, contact=contact, _grid=knee._grid)


# ---------------------------------------------------------------------------------------------
# From the bone population
# ---------------------------------------------------------------------------------------------
def landmarks_from_population(populations: dict) -> KneeLandmarks:
    """:class:`KneeLandmarks` from ``{"femur", "tibia", "fibula"} -> recon.shapes.BonePopulation``.

    Uses the population's landmark names (``sessions.population.LANDMARK_NAMES``): femur
    ``condyles``, ``head``, ``lateral_epicondyle``, ``medial_epicondyle``; tibia ``plateau``,
    ``lateral_condyle``, ``medial_condyle``, ``medial_malleolus``; fibula ``lateral_malleolus``.
    """
    try:
        f, t, b = (populations[k].landmarks for k in ("femur", "tibia", "fibula"))
        return KneeLandmarks(
            femur_articular=f["condyles"], femur_head=f["head"],
            femur_lateral_epicondyle=f["lateral_epicondyle"][0], femur_medial_epicondyle=f["medial_epicondyle"][0],
            tibia_articular=t["plateau"], tibia_lateral_condyle=t["lateral_condyle"][0],
            tibia_medial_condyle=t["medial_condyle"][0], tibia_medial_malleolus=t["medial_malleolus"][0],
            fibula_lateral_malleolus=b["lateral_malleolus"][0],
        )
    except KeyError as exc:
        raise ValueError(f"the bone population lacks the knee landmark or bone {exc}") from None


def knee_from_population(populations: dict, subject="mean", *, mean_knee: Knee | None = None,
                         cartilage_gap_mm: float = 4.0, **kwargs) -> Knee:
    """The seated knee of training subject ``subject`` (an index) or of the population ``"mean"``.

    ``populations`` maps "femur", "tibia", "fibula" to :class:`recon.shapes.BonePopulation`
    (sharing one score vector, as the coupled model does). A subject's joint is built
    against the mean knee (``mean_knee``, built here if not given). Extra keywords go to
    :func:`build_knee`.
    """
    landmarks = landmarks_from_population(populations)
    side = populations["femur"].side
    pops = [populations[k] for k in ("femur", "tibia", "fibula")]
    if isinstance(subject, str):
        if subject != "mean":
            raise ValueError(f"subject must be a training-subject index or 'mean', got {subject!r}")
        meshes = [p.mean_mesh() for p in pops]
        return build_knee(*meshes, landmarks, side=side, cartilage_gap_mm=cartilage_gap_mm, name="mean_knee", **kwargs)
    if isinstance(subject, (bool, np.bool_)) or not isinstance(subject, (int, np.integer)):
        raise TypeError(f"subject must be an integer index or 'mean', got {type(subject).__name__}")
    n = pops[0].n_subjects
    if not 0 <= int(subject) < n:
        raise ValueError(f"subject {subject} is out of range 0..{n - 1}")
    if mean_knee is None:
        mean_knee = knee_from_population(populations, "mean", cartilage_gap_mm=cartilage_gap_mm, **kwargs)
    meshes = [p.subject_mesh(int(subject)) for p in pops]
    return build_knee(*meshes, landmarks, side=side, reference=mean_knee, cartilage_gap_mm=cartilage_gap_mm,
                      name=f"subject{int(subject):03d}_knee", **kwargs)
