"""Synthetic calibration objects and beaded bones, and their X-ray images, for markers and calibration.

* :func:`render_bead_attenuation` -- the steel beads' line integral ``mu L`` per pixel,
  **area-averaged** over each pixel (``supersample`` x ``supersample`` rays per pixel,
  the transmission ``exp(-mu L)`` averaged, then ``-log``). Point-sampled chords
  (:func:`recon.synth.bead_path_length`, one ray through each pixel centre) alias for
  beads only 4-6 px across: the dark blob's centroid then sits 0.06 px (median) from the
  bead's projected centre, which would swamp a 0.1 px detection test. At 4 x 4 samples
  the centroid is within 0.014 px.
* :func:`bead_image` -- a whole frame: bones and soft tissue from :mod:`recon.synth`
  (``attenuation_image``) plus the beads, exposed with :func:`recon.synth.expose` (blur,
  Poisson noise, display curve, edge enhancement).
* :func:`grid_plate` -- the distortion plate of :func:`recon.synth.bead_grid` as world
  bead positions (the same lattice).
* :func:`calibration_cube` -- a 3-D calibration object: beads spread through a cube, at
  least ``min_separation_px`` apart in every view (so that their images never merge).
* :func:`place_beads` -- tantalum/steel beads on a bone surface (glued on, as in Zhang's
  printed bones, or embedded ``depth_mm`` inside), spread by farthest-point sampling
  over the part of the bone within ``region_mm`` of a point (the joint).

All positions in mm; cameras from :mod:`recon.camera` (OpenCV frames).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .camera import Camera
from .mesh import SurfaceMesh
from .synth import BeadGridSettings, SynthSettings, attenuation_image, bead_grid, expose, vertex_normals

__all__ = [
    "render_bead_attenuation", "bead_image", "grid_plate", "calibration_cube", "place_beads", "BeadSet",
    "projected_beads",
]


@dataclass(frozen=True, eq=False)
class BeadSet:
    """Beads in some frame (mm): ``positions_mm`` (N, 3), one ``diameter_mm``."""

    positions_mm: np.ndarray
    diameter_mm: float = 2.0

    def transformed(self, pose) -> "BeadSet":
        m = np.asarray(getattr(pose, "matrix", pose), float)
        return BeadSet(self.positions_mm @ m[:3, :3].T + m[:3, 3], self.diameter_mm)


def projected_beads(beads: BeadSet, camera: Camera, apply_distortion: bool = True) -> np.ndarray:
    """(N, 2) pixel centres of the beads (world positions) in ``camera``."""
    return camera.project(np.asarray(beads.positions_mm, float), apply_distortion=apply_distortion)


def render_bead_attenuation(beads, camera: Camera, *, mu_per_mm: float = 1.54, supersample: int = 4) -> np.ndarray:
    """float32 (H, W): the beads' area-averaged attenuation ``-log(mean exp(-mu L))`` per pixel.

    ``beads`` is a :class:`BeadSet` (world mm) or an iterable of them (different sizes). Each
    pixel is sampled by ``supersample`` x ``supersample`` rays (through the camera's distortion),
    only in a box around each bead; chord lengths of overlapping beads add up.
    """
    sets = [beads] if isinstance(beads, BeadSet) else list(beads)
    ss = int(supersample)
    if ss < 1:
        raise ValueError(f"supersample must be >= 1, got {supersample}")
    h, w = camera.height, camera.width
    total = np.zeros((h * ss, w * ss), np.float64)
    sub = (np.arange(ss) + 0.5) / ss - 0.5  # sub-pixel offsets within a pixel
    for bs in sets:
        p = np.asarray(bs.positions_mm, float).reshape(-1, 3)
        if len(p) == 0:
            continue
        r = 0.5 * float(bs.diameter_mm)
        centres = camera.to_camera(p)
        uv = camera.project_camera_points(centres)
        r_px = r * camera.fx / np.maximum(centres[:, 2], 1e-9) * 1.3 + 3.0
        for c, (u, v), rp in zip(centres, uv, r_px):
            if not (c[2] > 0 and np.isfinite(u) and np.isfinite(v)):
                continue
            x0, x1 = max(int(np.floor(u - rp)), 0), min(int(np.ceil(u + rp)), w - 1)
            y0, y1 = max(int(np.floor(v - rp)), 0), min(int(np.ceil(v + rp)), h - 1)
            if x1 < x0 or y1 < y0:
                continue
            xs = (np.arange(x0, x1 + 1)[:, None] + sub[None, :]).ravel()
            ys = (np.arange(y0, y1 + 1)[:, None] + sub[None, :]).ravel()
            gx, gy = np.meshgrid(xs, ys)
            xy = camera.pixels_to_normalised(np.stack([gx, gy], axis=-1), remove_distortion=True)
            d = np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], axis=-1)
            d /= np.linalg.norm(d, axis=-1, keepdims=True)
            b = d @ c
            disc = b * b - (c @ c - r * r)
            chord = np.where(disc > 0, 2.0 * np.sqrt(np.maximum(disc, 0.0)), 0.0)
            total[y0 * ss:(y1 + 1) * ss, x0 * ss:(x1 + 1) * ss] += chord
    if ss == 1:
        return (mu_per_mm * total).astype(np.float32)
    trans = np.exp(-mu_per_mm * total)
    trans = cv2.resize(trans, (w, h), interpolation=cv2.INTER_AREA)
    return (-np.log(np.maximum(trans, 1e-300))).astype(np.float32)


def bead_image(camera: Camera, beads, settings: SynthSettings = SynthSettings(), *, bones=(), capsules=(),
               rng=None, supersample: int = 4):
    """A synthetic frame (:class:`recon.synth.SynthImage`) of ``bones`` (``(SynthBone, pose)`` pairs),
    soft-tissue ``capsules`` and the area-averaged ``beads``."""
    att, paths = attenuation_image(list(bones), camera, settings, capsules=capsules)
    bead_att = render_bead_attenuation(beads, camera, mu_per_mm=settings.mu_steel_per_mm, supersample=supersample)
    out = expose(att + bead_att, settings, rng)
    paths = dict(paths)
    paths["steel_attenuation"] = bead_att
    return type(out)(out.image, out.transmission, out.counts, out.attenuation, paths)


def grid_plate(camera: Camera, settings: BeadGridSettings = BeadGridSettings()) -> BeadSet:
    """The distortion plate of :func:`recon.synth.bead_grid` (beads whose images fall inside the frame)."""
    g = bead_grid(camera, settings)
    return BeadSet(g.positions_mm, g.diameter_mm)


def calibration_cube(cameras, *, centre_mm=(0.0, 0.0, 800.0), size_mm: float = 80.0, n_beads: int = 40,
                     diameter_mm: float = 2.0, min_separation_px: float = 12.0, seed: int = 0,
                     max_tries: int = 20000) -> BeadSet:
    """``n_beads`` beads at random positions in a cube of ``size_mm`` about ``centre_mm`` (world),
    eight of them at the corners, every pair at least ``min_separation_px`` apart in the image
    of each of ``cameras`` (and 2.5 diameters apart in space)."""
    rng = np.random.default_rng(seed)
    c = np.asarray(centre_mm, float)
    half = 0.5 * float(size_mm)
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * half * 0.95 + c
    pts: list = []
    proj: list = [[] for _ in cameras]

    def ok(p):
        if pts and np.min(np.linalg.norm(np.array(pts) - p, axis=1)) < 2.5 * diameter_mm:
            return False
        for k, cam in enumerate(cameras):
            uv = cam.project(p[None])[0]
            if not (np.all(np.isfinite(uv)) and 8 <= uv[0] <= cam.width - 9 and 8 <= uv[1] <= cam.height - 9):
                return False
            if proj[k] and np.min(np.linalg.norm(np.array(proj[k]) - uv, axis=1)) < min_separation_px:
                return False
        return True

    def add(p):
        pts.append(p)
        for k, cam in enumerate(cameras):
            proj[k].append(cam.project(p[None])[0])

    for p in corners:
        if ok(p):
            add(p)
    tries = 0
    while len(pts) < n_beads and tries < max_tries:
        p = c + rng.uniform(-half, half, 3)
        if ok(p):
            add(p)
        tries += 1
    if len(pts) < n_beads:
        raise ValueError(f"could place only {len(pts)} of {n_beads} cube beads {min_separation_px} px apart in every "
                         "view; use fewer beads, a larger cube or a smaller separation")
    return BeadSet(np.array(pts), float(diameter_mm))


def place_beads(mesh: SurfaceMesh, n: int, *, seed: int = 0, diameter_mm: float = 2.0, depth_mm: float | None = None,
                region_mm: float = 70.0, centre_mm=(0.0, 0.0, 0.0)) -> BeadSet:
    """``n`` beads on (``depth_mm=None``: glued on the surface, centre one radius outside) or in
    (``depth_mm`` below the surface) ``mesh``, spread by farthest-point sampling over the vertices
    within ``region_mm`` of ``centre_mm`` (default the model origin: in a bone's anatomical frame
    the joint). Returns model-frame positions."""
    if int(n) < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    v = mesh.vertices
    normals = vertex_normals(mesh)
    sel = np.nonzero(np.linalg.norm(v - np.asarray(centre_mm, float), axis=1) <= float(region_mm))[0]
    if len(sel) < n:
        raise ValueError(f"only {len(sel)} vertices of {mesh.name!r} lie within {region_mm} mm of {list(centre_mm)}; "
                         f"cannot place {n} beads")
    rng = np.random.default_rng(seed)
    chosen = [int(rng.choice(sel))]
    d = np.linalg.norm(v[sel] - v[chosen[0]], axis=1)
    for _ in range(int(n) - 1):
        k = int(sel[np.argmax(d)])
        chosen.append(k)
        d = np.minimum(d, np.linalg.norm(v[sel] - v[k], axis=1))
    r = 0.5 * float(diameter_mm)
    offset = r if depth_mm is None else -float(depth_mm)
    return BeadSet(v[chosen] + offset * normals[chosen], float(diameter_mm))
