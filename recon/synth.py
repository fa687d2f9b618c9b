"""Synthetic fluoroscopy: X-ray images of bones (and soft tissue, and a bead grid) from path lengths.

Image formation
---------------
For every pixel's ray the path lengths (mm) through each material are combined by
Beer-Lambert, ``I = I0 exp(-sum_i mu_i L_i)``:

* bones: a cortical shell and a cancellous core. The core is the bone's surface moved
  inward along its vertex normals by the cortical thickness (thin near the joint,
  thicker along the shafts, and never more than a third of the local bone thickness);
  ``L_cortical = L(outer) - L(core)``, ``L_cancellous = L(core)``, from
  :func:`recon.render.thickness_image`;
* soft tissue: the leg as a union of capsules (a thigh along the femur, a shank along
  the tibia; path length of the union computed analytically per ray), the bones
  displacing it (``L_soft = max(L_capsules - L_bones, 0)``);
* an optional grid of steel beads on a plate near the detector (analytic sphere chords).

The transmitted intensity ``I / I0`` is blurred (focal spot and image intensifier, a
Gaussian of ``blur_sigma_px``), turned into photon counts with Poisson noise at
``photons_per_pixel`` unattenuated photons per pixel, and shown like a fluoroscope's
video output after automatic brightness control: a sigmoid of the observed attenuation
``A = -ln(I / I0)``, ``v = black + (white - black) / (1 + exp((A - A_mid) / A_width))``
(``display_midpoint_attenuation``, ``display_width_attenuation``), so that air is nearly
white, the skin edge and thin soft tissue stay visible, the knee's soft tissue is light
grey and bone clearly darker; then the video chain's edge enhancement (unsharp masking,
``edge_enhancement`` x (v - Gaussian(v, edge_enhancement_sigma_px)), the halo seen along
edges in real frames; 0 turns it off); then 8- or 16-bit. Bone is dark, air bright, as
in real fluoroscopy.

Flat mode (Fregly et al. 2005, image set 3) draws the bones' filled silhouettes with one
uniform level over a uniform background: two levels, sharp edges, no noise, no blur.

Distortion: with ``camera.distortion`` set (image-intensifier pincushion, ``k1 > 0``) every
path length is computed for the observed (distorted) pixels: meshes through the
renderer's resampling, capsules and beads by undistorting each pixel's ray.

Units: mm, per-mm attenuation coefficients; the defaults are for an effective energy of
about 50 keV (NIST XCOM: water / soft tissue 0.0227 /mm, ICRU cortical bone 0.081 /mm,
cancellous bone about 0.034 /mm, iron 1.54 /mm).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import cv2
import numba
import numpy as np
from scipy.spatial import cKDTree

from .camera import Camera, Distortion
from .mesh import SurfaceMesh
from .pose import Pose
from .render import silhouette_mask, thickness_image

__all__ = [
    "SynthSettings", "SoftTissue", "BeadGridSettings", "SynthBone", "Capsule", "BeadGrid", "SynthImage",
    "FluoroscopeSettings", "fluoroscope_cameras", "vertex_normals", "cancellous_core", "synth_bone",
    "soft_tissue_capsules", "capsule_path_length", "bead_grid", "bead_path_length", "pixel_rays",
    "attenuation_image", "expose", "synthesize", "flat_image", "synthesize_knee",
]


# ---------------------------------------------------------------------------------------------
# Settings
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SoftTissue:
    """The leg's soft tissue as two capsules in the bones' anatomical frames (mm).

    Thigh: a capsule along the femur's y axis from ``thigh_start_mm`` to ``thigh_end_mm`` (model
    y), offset ``thigh_offset_mm`` anteriorly (negative: the femur lies in the front of the
    thigh). Shank likewise along the tibia. Radii are for a knee with a 70 mm epicondylar
    width and scale with the knee's width.
    """

    thigh_radius_mm: float = 60.0
    thigh_start_mm: float = 0.0
    thigh_end_mm: float = 250.0
    thigh_offset_mm: float = -12.0
    shank_radius_mm: float = 50.0
    shank_start_mm: float = 0.0
    shank_end_mm: float = -300.0
    shank_offset_mm: float = -18.0
    reference_epicondylar_width_mm: float = 70.0


@dataclass(frozen=True)
class BeadGridSettings:
    """A plate of steel beads in front of each detector (for distortion correction)."""

    spacing_mm: float = 15.0
    diameter_mm: float = 2.0
    distance_from_detector_mm: float = 40.0
    margin_px: float = 8.0


@dataclass(frozen=True)
class SynthSettings:
    """How a synthetic frame is formed; lengths mm, attenuation per mm, angles deg."""

    flat: bool = False
    cortical_thickness_mm: float = 1.5
    shaft_cortical_thickness_mm: float = 3.5
    shaft_transition_mm: tuple = (40.0, 100.0)
    mu_cortical_per_mm: float = 0.081
    mu_cancellous_per_mm: float = 0.034
    mu_soft_tissue_per_mm: float = 0.0227
    mu_steel_per_mm: float = 1.54
    soft_tissue: SoftTissue | None = field(default_factory=SoftTissue)
    beads: BeadGridSettings | None = None
    photons_per_pixel: float = 20000.0
    blur_sigma_px: float = 1.0
    display_midpoint_attenuation: float = 3.0
    display_width_attenuation: float = 0.9
    white_level: float = 0.92
    black_level: float = 0.02
    edge_enhancement: float = 0.4
    edge_enhancement_sigma_px: float = 3.0
    flat_background_level: float = 0.85
    flat_bone_level: float = 0.35
    bit_depth: int = 8

    def __post_init__(self):
        for name in ("cortical_thickness_mm", "shaft_cortical_thickness_mm", "mu_cortical_per_mm",
                     "mu_cancellous_per_mm", "mu_soft_tissue_per_mm", "mu_steel_per_mm", "photons_per_pixel",
                     "blur_sigma_px", "display_midpoint_attenuation", "white_level", "black_level",
                     "edge_enhancement", "edge_enhancement_sigma_px"):
            value = float(getattr(self, name))
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"SynthSettings.{name} must be a finite number >= 0, got {getattr(self, name)!r}")
        if self.bit_depth not in (8, 16):
            raise ValueError(f"SynthSettings.bit_depth must be 8 or 16, got {self.bit_depth!r}")
        if not self.display_width_attenuation > 0:
            raise ValueError(f"SynthSettings.display_width_attenuation must be > 0, got {self.display_width_attenuation!r}")
        for name in ("flat_background_level", "flat_bone_level", "black_level", "white_level"):
            if not 0.0 <= float(getattr(self, name)) <= 1.0:
                raise ValueError(f"SynthSettings.{name} must be in [0, 1], got {getattr(self, name)!r}")

    @property
    def max_value(self) -> int:
        return 255 if self.bit_depth == 8 else 65535


@dataclass(frozen=True)
class FluoroscopeSettings:
    """The fluoroscope: one (sagittal) or two views of the knee.

    Camera 1's frame is the world. The knee point ``(0, 0, source_to_knee_mm)`` lies on its
    principal ray; camera 2 (biplane) is camera 1 turned by ``biplane_angle_deg`` about the
    vertical (image y) axis through the knee point, at the same distances. The detector is
    ``detector_width_mm`` wide at any resolution unless ``pixel_pitch_mm`` is given.
    ``distortion_k1 > 0`` adds image-intensifier pincushion (normalised-coordinate Brown
    model, as :class:`recon.camera.Distortion`).
    """

    width: int = 640
    height: int = 480
    principal_distance_mm: float = 1000.0
    source_to_knee_mm: float = 800.0
    detector_width_mm: float = 256.0
    pixel_pitch_mm: float | None = None
    biplane_angle_deg: float = 75.0
    distortion_k1: float = 0.0

    def __post_init__(self):
        if int(self.width) < 16 or int(self.height) < 16:
            raise ValueError(f"image size must be at least 16x16 pixels, got {self.width}x{self.height}")
        if not 0 < self.source_to_knee_mm < self.principal_distance_mm:
            raise ValueError("the knee must lie between the source and the detector: 0 < source_to_knee_mm < "
                             f"principal_distance_mm (got {self.source_to_knee_mm}, {self.principal_distance_mm})")
        if not 0 < abs(self.biplane_angle_deg) < 180:
            raise ValueError(f"biplane_angle_deg must be in (0, 180), got {self.biplane_angle_deg}")

    @property
    def pitch_mm(self) -> float:
        return float(self.pixel_pitch_mm) if self.pixel_pitch_mm else self.detector_width_mm / int(self.width)

    @property
    def knee_position_mm(self) -> tuple:
        return (0.0, 0.0, float(self.source_to_knee_mm))


def fluoroscope_cameras(views: int = 1, settings: FluoroscopeSettings = FluoroscopeSettings()) -> list[Camera]:
    """``views`` (1 or 2) cameras; camera 1's OpenCV frame is the world (identity extrinsics)."""
    if views not in (1, 2):
        raise ValueError(f"views must be 1 or 2, got {views!r}")
    s = settings
    f = s.principal_distance_mm / s.pitch_mm
    dist = Distortion(k1=float(s.distortion_k1)) if s.distortion_k1 else None
    base = Camera(width=int(s.width), height=int(s.height), fx=f, fy=f, cx=(int(s.width) - 1) / 2.0,
                  cy=(int(s.height) - 1) / 2.0, world_to_camera=np.eye(4), pixel_pitch_mm=s.pitch_mm,
                  distortion=dist, name="cam1")
    cameras = [base]
    if views == 2:
        a = math.radians(s.biplane_angle_deg)
        z2 = np.array([math.sin(a), 0.0, math.cos(a)])  # viewing direction, turned about world y
        y2 = np.array([0.0, 1.0, 0.0])
        x2 = np.cross(y2, z2)
        r = np.stack([x2, y2, z2])
        knee = np.asarray(s.knee_position_mm)
        source = knee - s.source_to_knee_mm * z2
        m = np.eye(4)
        m[:3, :3] = r
        m[:3, 3] = -r @ source
        cameras.append(replace(base, world_to_camera=m, name="cam2"))
    return cameras


# ---------------------------------------------------------------------------------------------
# Bones: cortical shell and cancellous core
# ---------------------------------------------------------------------------------------------
def vertex_normals(mesh: SurfaceMesh) -> np.ndarray:
    """Area-weighted unit vertex normals (N, 3), outward for an outward-wound mesh."""
    v, f = mesh.vertices, mesh.faces
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # length = 2 * area
    out = np.zeros_like(v)
    for i in range(3):
        np.add.at(out, f[:, i], n)
    length = np.linalg.norm(out, axis=1, keepdims=True)
    return out / np.where(length > 0, length, 1.0)


def _local_thickness(mesh: SurfaceMesh, normals: np.ndarray, search_mm: float = 20.0) -> np.ndarray:
    """Rough local bone thickness at each vertex: the distance to the nearest vertex behind it that
    faces the other way (``inf`` if none within ``search_mm``)."""
    v = mesh.vertices
    tree = cKDTree(v)
    k = min(96, len(v))
    dist, idx = tree.query(v, k=k, distance_upper_bound=search_mm)
    valid = np.isfinite(dist)
    idx_safe = np.where(valid, idx, 0)
    d = v[idx_safe] - v[:, None, :]
    behind = np.einsum("nkj,nj->nk", d, normals) < -1e-6
    opposite = np.einsum("nkj,nj->nk", normals[idx_safe], normals) < -0.3
    ok = valid & behind & opposite
    return np.where(ok, dist, np.inf).min(axis=1)


def cancellous_core(mesh: SurfaceMesh, cortical_thickness_mm, *, max_fraction: float = 0.33) -> SurfaceMesh:
    """The inner (endosteal) surface: ``mesh`` moved inward along its vertex normals.

    ``cortical_thickness_mm`` is a scalar or one value per vertex. The offset is limited to
    ``max_fraction`` of the local bone thickness, and halved where a face would flip.
    """
    normals = vertex_normals(mesh)
    t = np.broadcast_to(np.asarray(cortical_thickness_mm, float), (mesh.n_vertices,)).copy()
    t = np.minimum(t, max_fraction * _local_thickness(mesh, normals))
    f = mesh.faces
    n0 = mesh.face_normals
    for _ in range(8):
        inner = mesh.vertices - normals * t[:, None]
        a, b, c = (inner[f[:, i]] for i in range(3))
        n1 = np.cross(b - a, c - a)
        ln = np.linalg.norm(n1, axis=1)
        bad = np.einsum("ij,ij->i", n1, n0) < 0.2 * ln
        if not bad.any():
            break
        t[np.unique(f[bad])] *= 0.5
    return SurfaceMesh(mesh.vertices - normals * t[:, None], mesh.faces, name=f"{mesh.name}_core")


@dataclass(frozen=True, eq=False)
class SynthBone:
    """A bone ready for synthesis: the outer (periosteal) surface and the cancellous core."""

    name: str
    outer: SurfaceMesh
    core: SurfaceMesh | None


def synth_bone(mesh: SurfaceMesh, settings: SynthSettings = SynthSettings(), *, name: str | None = None,
               long_axis_distance_mm=None) -> SynthBone:
    """Outer surface + core for ``mesh``. The cortex thickens from ``cortical_thickness_mm`` to
    ``shaft_cortical_thickness_mm`` with the distance from the joint, ``long_axis_distance_mm``
    per vertex (default ``|y|``: the bone's anatomical frame has its origin at the knee)."""
    mesh.require_closed()
    d = np.abs(mesh.vertices[:, 1]) if long_axis_distance_mm is None else np.asarray(long_axis_distance_mm, float)
    lo, hi = settings.shaft_transition_mm
    s = np.clip((d - lo) / max(hi - lo, 1e-9), 0.0, 1.0)
    s = s * s * (3 - 2 * s)
    t = settings.cortical_thickness_mm + (settings.shaft_cortical_thickness_mm - settings.cortical_thickness_mm) * s
    core = cancellous_core(mesh, t) if np.any(t > 0) else None
    return SynthBone(name or mesh.name, mesh, core)


# ---------------------------------------------------------------------------------------------
# Rays, soft tissue, beads
# ---------------------------------------------------------------------------------------------
def pixel_rays(camera: Camera) -> np.ndarray:
    """(H, W, 3) float64 unit ray directions in the camera's OpenCV frame, one per observed pixel
    (undistorted when the camera has distortion)."""
    vv, uu = np.mgrid[0:camera.height, 0:camera.width].astype(float)
    xy = camera.pixels_to_normalised(np.stack([uu, vv], axis=-1), remove_distortion=True)
    d = np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], axis=-1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    return np.ascontiguousarray(d)


@dataclass(frozen=True)
class Capsule:
    """A capsule (cylinder with hemispherical ends) from ``start_mm`` to ``end_mm`` (world), radius mm."""

    start_mm: tuple
    end_mm: tuple
    radius_mm: float


def soft_tissue_capsules(knee, femur_pose, tibia_pose, soft: SoftTissue = SoftTissue()) -> list[Capsule]:
    """Thigh and shank capsules (world frame) for a :class:`recon.knee.Knee` at the given poses."""
    scale = knee.epicondylar_width_mm / soft.reference_epicondylar_width_mm
    out = []
    for pose, a, b, off, r in (
        (femur_pose, soft.thigh_start_mm, soft.thigh_end_mm, soft.thigh_offset_mm, soft.thigh_radius_mm),
        (tibia_pose, soft.shank_start_mm, soft.shank_end_mm, soft.shank_offset_mm, soft.shank_radius_mm),
    ):
        m = np.asarray(getattr(pose, "matrix", pose), float)
        p0 = m[:3, :3] @ np.array([off * scale, a, 0.0]) + m[:3, 3]
        p1 = m[:3, :3] @ np.array([off * scale, b * scale, 0.0]) + m[:3, 3]
        out.append(Capsule(tuple(p0), tuple(p1), float(r * scale)))
    return out


@numba.njit(cache=True, nogil=True)
def _capsule_kernel(rays, caps):
    """Per-pixel path length through the union of capsules (camera frame, source at the origin)."""
    h, w = rays.shape[0], rays.shape[1]
    n = caps.shape[0]
    out = np.zeros((h, w), dtype=np.float32)
    starts = np.empty(3 * n)
    ends = np.empty(3 * n)
    for j in range(h):
        for i in range(w):
            dx, dy, dz = rays[j, i, 0], rays[j, i, 1], rays[j, i, 2]
            m = 0
            for c in range(n):
                ax, ay, az = caps[c, 0], caps[c, 1], caps[c, 2]
                bx, by, bz = caps[c, 3], caps[c, 4], caps[c, 5]
                r = caps[c, 6]
                ux, uy, uz = bx - ax, by - ay, bz - az
                length = math.sqrt(ux * ux + uy * uy + uz * uz)
                ux /= length
                uy /= length
                uz /= length
                # cylinder: |(o - a + t d) x u|^2 = r^2, o = 0
                wx, wy, wz = -ax, -ay, -az
                du = dx * ux + dy * uy + dz * uz
                wu = wx * ux + wy * uy + wz * uz
                qa = 1.0 - du * du
                qb = 2.0 * ((dx * wx + dy * wy + dz * wz) - du * wu)
                qc = (wx * wx + wy * wy + wz * wz) - wu * wu - r * r
                if qa > 1e-12:
                    disc = qb * qb - 4 * qa * qc
                    if disc > 0:
                        sq = math.sqrt(disc)
                        t0 = (-qb - sq) / (2 * qa)
                        t1 = (-qb + sq) / (2 * qa)
                        # slab 0 <= (w + t d).u <= L
                        if abs(du) > 1e-12:
                            s0 = (0.0 - wu) / du
                            s1 = (length - wu) / du
                            if s0 > s1:
                                s0, s1 = s1, s0
                            t0 = max(t0, s0)
                            t1 = min(t1, s1)
                        elif not (0.0 <= wu <= length):
                            t1 = t0
                        if t1 > t0:
                            starts[m] = t0
                            ends[m] = t1
                            m += 1
                for e in range(2):
                    if e == 0:
                        sx, sy, sz = ax, ay, az
                    else:
                        sx, sy, sz = bx, by, bz
                    # sphere: |t d - s|^2 = r^2
                    bq = dx * sx + dy * sy + dz * sz
                    cq = sx * sx + sy * sy + sz * sz - r * r
                    disc = bq * bq - cq
                    if disc > 0:
                        sq = math.sqrt(disc)
                        starts[m] = bq - sq
                        ends[m] = bq + sq
                        m += 1
            if m == 0:
                continue
            # union of intervals: insertion sort by start, then merge
            for a in range(1, m):
                ks, ke = starts[a], ends[a]
                b = a - 1
                while b >= 0 and starts[b] > ks:
                    starts[b + 1] = starts[b]
                    ends[b + 1] = ends[b]
                    b -= 1
                starts[b + 1] = ks
                ends[b + 1] = ke
            total = 0.0
            cur_s, cur_e = starts[0], ends[0]
            for a in range(1, m):
                if starts[a] <= cur_e:
                    if ends[a] > cur_e:
                        cur_e = ends[a]
                else:
                    total += cur_e - max(cur_s, 0.0) if cur_e > 0 else 0.0
                    cur_s, cur_e = starts[a], ends[a]
            total += cur_e - max(cur_s, 0.0) if cur_e > 0 else 0.0
            out[j, i] = total
    return out


def capsule_path_length(capsules, camera: Camera, rays: np.ndarray | None = None) -> np.ndarray:
    """float32 (H, W): path length (mm) of each pixel's ray through the union of ``capsules`` (world)."""
    rays = pixel_rays(camera) if rays is None else rays
    if not capsules:
        return np.zeros((camera.height, camera.width), np.float32)
    rows = []
    for c in capsules:
        a, b = camera.to_camera(np.array([c.start_mm, c.end_mm], float))
        if np.linalg.norm(b - a) < 1e-9:
            b = a + np.array([0.0, 0.0, 1e-6])
        rows.append(np.r_[a, b, c.radius_mm])
    return _capsule_kernel(rays, np.array(rows, float))


@dataclass(frozen=True, eq=False)
class BeadGrid:
    """Steel beads of one camera's plate: centres (world mm), ideal and observed pixel centres.

    ``ideal_px`` is the pinhole projection of each centre; ``distorted_px`` the same through the
    camera's distortion (equal without distortion). Under perspective the image of a sphere's
    centre differs from its projected outline's centre by a second-order amount (< 0.01 px here).
    """

    camera: str
    positions_mm: np.ndarray
    diameter_mm: float
    ideal_px: np.ndarray
    distorted_px: np.ndarray

    def to_json(self) -> dict:
        return {"camera": self.camera, "diameter_mm": self.diameter_mm, "positions_mm": self.positions_mm.tolist(),
                "ideal_px": self.ideal_px.tolist(), "distorted_px": self.distorted_px.tolist()}


def bead_grid(camera: Camera, settings: BeadGridSettings = BeadGridSettings()) -> BeadGrid:
    """A square grid of beads on a plate ``distance_from_detector_mm`` in front of ``camera``'s detector,
    centred on its principal ray, keeping the beads whose observed centres lie inside the image."""
    pitch = camera.pixel_pitch_mm or 0.4
    pd = camera.fx * pitch
    z = pd - settings.distance_from_detector_mm
    half_w = (camera.width / 2.0) * pitch * z / pd
    half_h = (camera.height / 2.0) * pitch * z / pd
    nx = int(math.ceil(half_w / settings.spacing_mm)) + 1
    ny = int(math.ceil(half_h / settings.spacing_mm)) + 1
    gx, gy = np.meshgrid(np.arange(-nx, nx + 1) * settings.spacing_mm, np.arange(-ny, ny + 1) * settings.spacing_mm)
    cam_pts = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, z)], axis=1)
    ideal = camera.project_camera_points(cam_pts, apply_distortion=False)
    observed = camera.project_camera_points(cam_pts, apply_distortion=True)
    m = settings.margin_px
    keep = ((observed[:, 0] >= m) & (observed[:, 0] <= camera.width - 1 - m)
            & (observed[:, 1] >= m) & (observed[:, 1] <= camera.height - 1 - m))
    c2w = camera.camera_to_world
    world = cam_pts[keep] @ c2w[:3, :3].T + c2w[:3, 3]
    return BeadGrid(camera.name, world, float(settings.diameter_mm), ideal[keep], observed[keep])


@numba.njit(cache=True, nogil=True)
def _sphere_kernel(rays, centres, radius, boxes, out):
    for s in range(centres.shape[0]):
        cx, cy, cz = centres[s, 0], centres[s, 1], centres[s, 2]
        cc = cx * cx + cy * cy + cz * cz - radius * radius
        for j in range(boxes[s, 2], boxes[s, 3] + 1):
            for i in range(boxes[s, 0], boxes[s, 1] + 1):
                b = rays[j, i, 0] * cx + rays[j, i, 1] * cy + rays[j, i, 2] * cz
                disc = b * b - cc
                if disc > 0:
                    out[j, i] += 2.0 * math.sqrt(disc)
    return out


def bead_path_length(beads: BeadGrid, camera: Camera, rays: np.ndarray | None = None) -> np.ndarray:
    """float32 (H, W): path length (mm) through the beads' steel spheres for each observed pixel."""
    rays = pixel_rays(camera) if rays is None else rays
    out = np.zeros((camera.height, camera.width), np.float64)
    if len(beads.positions_mm) == 0:
        return out.astype(np.float32)
    centres = camera.to_camera(beads.positions_mm)
    uv = camera.project_camera_points(centres, apply_distortion=True)
    r = 0.5 * beads.diameter_mm
    r_px = r * camera.fx / centres[:, 2] * 1.3 + 3.0
    boxes = np.stack([np.floor(uv[:, 0] - r_px), np.ceil(uv[:, 0] + r_px),
                      np.floor(uv[:, 1] - r_px), np.ceil(uv[:, 1] + r_px)], axis=1)
    boxes[:, 0:2] = np.clip(boxes[:, 0:2], 0, camera.width - 1)
    boxes[:, 2:4] = np.clip(boxes[:, 2:4], 0, camera.height - 1)
    return _sphere_kernel(rays, np.ascontiguousarray(centres), r, boxes.astype(np.int64), out).astype(np.float32)


# ---------------------------------------------------------------------------------------------
# Images
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class SynthImage:
    """One synthetic frame.

    image : uint8/uint16 (H, W) as written to disk.
    transmission : float32 (H, W) noise-free, blurred ``I / I0``.
    counts : float32 (H, W) detected photons (Poisson), or None without noise.
    attenuation : float32 (H, W) the line integral ``sum mu L`` before blur.
    path_lengths_mm : per material ("cortical", "cancellous", "soft_tissue", "steel") float32 (H, W).
    """

    image: np.ndarray
    transmission: np.ndarray | None
    counts: np.ndarray | None
    attenuation: np.ndarray | None
    path_lengths_mm: dict


def _matrix(pose) -> np.ndarray:
    return np.asarray(pose.matrix if isinstance(pose, Pose) else pose, float)


def attenuation_image(bones, camera: Camera, settings: SynthSettings = SynthSettings(), *, capsules=(),
                      beads: BeadGrid | None = None, rays: np.ndarray | None = None):
    """``(attenuation, path_lengths_mm)`` for ``bones`` = iterable of ``(SynthBone, pose)``."""
    h, w = camera.height, camera.width
    cortical = np.zeros((h, w), np.float32)
    cancellous = np.zeros((h, w), np.float32)
    outer_total = np.zeros((h, w), np.float32)
    for bone, pose in bones:
        m = _matrix(pose)
        outer = thickness_image(bone.outer, m, camera)
        core = thickness_image(bone.core, m, camera) if bone.core is not None else np.zeros_like(outer)
        core = np.minimum(core, outer)
        cortical += outer - core
        cancellous += core
        outer_total += outer
    need_rays = bool(capsules) or beads is not None
    if need_rays and rays is None:
        rays = pixel_rays(camera)
    soft = (np.maximum(capsule_path_length(capsules, camera, rays) - outer_total, 0.0)
            if capsules else np.zeros((h, w), np.float32))
    steel = bead_path_length(beads, camera, rays) if beads is not None else np.zeros((h, w), np.float32)
    att = (settings.mu_cortical_per_mm * cortical + settings.mu_cancellous_per_mm * cancellous
           + settings.mu_soft_tissue_per_mm * soft + settings.mu_steel_per_mm * steel).astype(np.float32)
    return att, {"cortical": cortical, "cancellous": cancellous, "soft_tissue": soft.astype(np.float32),
                 "steel": steel}


def _display(transmission: np.ndarray, settings: SynthSettings) -> np.ndarray:
    """Transmission I/I0 -> display value in [0, 1]: a sigmoid in the observed attenuation
    ``A = -ln(I/I0)`` (see the module notes)."""
    with np.errstate(divide="ignore"):
        a = -np.log(np.maximum(transmission.astype(np.float64), 0.0))
    x = (settings.display_midpoint_attenuation - a) / settings.display_width_attenuation
    s = 0.5 * (1.0 + np.tanh(0.5 * x))  # logistic, overflow-free
    return settings.black_level + (settings.white_level - settings.black_level) * s


def _quantise(v: np.ndarray, settings: SynthSettings) -> np.ndarray:
    q = np.rint(v * settings.max_value)
    return q.astype(np.uint8 if settings.bit_depth == 8 else np.uint16)


def expose(attenuation: np.ndarray, settings: SynthSettings = SynthSettings(), rng=None) -> SynthImage:
    """Blur, quantum noise and display mapping of an attenuation (line-integral) image."""
    transmission = np.exp(-attenuation.astype(np.float64)).astype(np.float32)
    if settings.blur_sigma_px > 0:
        transmission = cv2.GaussianBlur(transmission, (0, 0), settings.blur_sigma_px,
                                        borderType=cv2.BORDER_REPLICATE)
    counts = None
    observed = transmission
    if settings.photons_per_pixel > 0:
        rng = np.random.default_rng(rng)
        lam = transmission.astype(np.float64) * settings.photons_per_pixel
        counts = rng.poisson(lam).astype(np.float32)
        observed = counts / np.float32(settings.photons_per_pixel)
    display = _display(observed, settings)
    if settings.edge_enhancement > 0 and settings.edge_enhancement_sigma_px > 0:
        smooth = cv2.GaussianBlur(display.astype(np.float32), (0, 0), settings.edge_enhancement_sigma_px,
                                  borderType=cv2.BORDER_REPLICATE)
        display = np.clip(display + settings.edge_enhancement * (display - smooth), 0.0, 1.0)
    image = _quantise(display, settings)
    return SynthImage(image, transmission, counts, attenuation.astype(np.float32), {})


def flat_image(bones, camera: Camera, settings: SynthSettings = SynthSettings(), *,
               beads: BeadGrid | None = None, rays: np.ndarray | None = None) -> SynthImage:
    """Flat-shaded frame: the union of the bones' filled silhouettes at ``flat_bone_level`` over
    ``flat_background_level`` (beads, if any, drawn at the bone level). Two levels exactly."""
    mask = np.zeros((camera.height, camera.width), bool)
    for bone, pose in bones:
        outer = bone.outer if isinstance(bone, SynthBone) else bone
        mask |= silhouette_mask(outer, _matrix(pose), camera)
    if beads is not None:
        mask |= bead_path_length(beads, camera, rays) > 0
    v = np.where(mask, settings.flat_bone_level, settings.flat_background_level)
    return SynthImage(_quantise(v, settings), None, None, None, {"mask": mask})


def synthesize(bones, camera: Camera, settings: SynthSettings = SynthSettings(), *, capsules=(),
               beads: BeadGrid | None = None, rng=None, rays: np.ndarray | None = None) -> SynthImage:
    """One frame from ``bones`` = iterable of ``(SynthBone, pose)`` (pose model -> world).

    ``settings.flat`` gives the flat-shaded image (no soft tissue, no noise, no blur).
    """
    bones = list(bones)
    if settings.flat:
        return flat_image(bones, camera, settings, beads=beads, rays=rays)
    att, paths = attenuation_image(bones, camera, settings, capsules=capsules, beads=beads, rays=rays)
    out = expose(att, settings, rng)
    return SynthImage(out.image, out.transmission, out.counts, out.attenuation, paths)


def synthesize_knee(knee, bones: dict, poses: dict, camera: Camera, settings: SynthSettings = SynthSettings(), *,
                    beads: BeadGrid | None = None, rng=None, rays: np.ndarray | None = None) -> SynthImage:
    """A frame of a :class:`recon.knee.Knee`: ``bones`` name -> :class:`SynthBone` (from
    :func:`synth_bone`), ``poses`` name -> 4x4 (the fibula's defaults to the tibia's), soft tissue
    from ``settings.soft_tissue``."""
    pairs = []
    for name, bone in bones.items():
        pose = poses.get(name, poses["tibia"] if name == "fibula" else None)
        if pose is None:
            raise ValueError(f"no pose for bone {name!r}")
        pairs.append((bone, pose))
    capsules = ()
    if settings.soft_tissue is not None and not settings.flat:
        capsules = soft_tissue_capsules(knee, poses["femur"], poses["tibia"], settings.soft_tissue)
    return synthesize(pairs, camera, settings, capsules=capsules, beads=beads, rng=rng, rays=rays)
