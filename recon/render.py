"""Rendering a triangle mesh through a pinhole X-ray camera: contours, masks, depth, thickness.

Every function takes a :class:`~recon.mesh.SurfaceMesh`, a pose (a :class:`~recon.pose.Pose`
or a 4x4 rigid matrix, model -> world, mm) and a :class:`~recon.camera.Camera`. The model is
carried to the camera's OpenCV frame by ``camera.world_to_camera @ pose`` (x right, y down,
z forward, the X-ray source at the origin). Pixels: origin top-left, (column, row), pixel
centres at integer coordinates; images have shape ``(camera.height, camera.width)``.

* :func:`occluding_contour` -- the silhouette (occluding-contour) edges taken straight from the
  mesh: a face is front-facing when ``n_f . (C - centroid_f) > 0`` with the model-space outward
  normal ``n_f`` and the X-ray source ``C`` in model space; an edge is a contour edge where its
  two faces differ (and every boundary edge of an open mesh). That gives the outer outline and
  the internal contours (e.g. the second condyle). Only those edges' vertices are projected.
* :func:`silhouette_mask` -- the filled silhouette: every triangle is filled, so it works for
  open meshes and for meshes with inconsistent winding.
* :func:`depth_image` -- camera-frame ``z`` (mm) of the nearest surface, perspective-correct.
* :func:`thickness_image` -- the path length (mm) of each pixel's ray through a closed mesh,
  from one rasterisation pass: sum of the ray distances to the back faces minus those to
  the front faces.

Rasterisation
-------------
A numba scan-line rasteriser samples pixel centres. Projected vertices are snapped to
1/256 px and the edge functions are evaluated exactly in int64 with the top-left fill
rule, so triangles sharing an edge cover each pixel centre exactly once (no cracks, no
double counts -- what the thickness sum relies on). Depth and path length are
interpolated perspective-correctly (``1/z`` is linear in the image).

Clipping: faces with a vertex at ``z <= 1e-3 mm`` (at or behind the source plane), or
projecting more than 2**21 px from the image origin, are skipped by the rasteriser,
and contour edges with such a vertex are dropped. In fluoroscopy the bones are
hundreds of mm in front of the source, so this never happens in practice. Parts of
triangles outside the image are clipped.

Distortion
----------
When ``camera.distortion`` is set (and not the identity), contour points are projected with
distortion, exactly as :meth:`Camera.project` does. Masks, depth and thickness are rasterised
in the ideal (pinhole) image, on a canvas large enough to cover every observed pixel's ideal
position, and resampled into the observed image with ``cv2.remap`` through
:meth:`Camera.distortion_maps` (nearest neighbour for masks, bilinear for float images;
depth falls back to the nearest neighbour next to the silhouette so that it stays finite
exactly where the mask is set).

Meshes must be wound counter-clockwise seen from outside (outward normals, positive
:attr:`SurfaceMesh.volume_mm3`); :func:`thickness_image` refuses inward-wound or open
meshes. Per-mesh arrays (face planes, the edge table) are computed once and cached on the
mesh object, the distortion canvas on the camera object; both are immutable.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numba
import numpy as np

from .camera import Camera
from .mesh import MeshError, SurfaceMesh
from .pose import Pose

__all__ = ["Contour", "occluding_contour", "silhouette_mask", "depth_image", "thickness_image"]

#: Faces with a vertex at camera-frame z at or below this (mm) are not rasterised.
Z_NEAR_MM = 1e-3
#: Projected vertices are snapped to 1 / 2**SUBPIXEL_BITS px.
SUBPIXEL_BITS = 8
#: Vertices projecting further than this from the image origin (px) are not rasterised
#: (keeps the int64 edge functions exact).
_MAX_PIXEL = float(1 << 21)

_MODE_MASK, _MODE_DEPTH, _MODE_THICKNESS = 0, 1, 2
_MESH_CACHE_KEY = "_render_arrays"
_CAMERA_CACHE_KEY = "_render_distortion_canvas"


# ---------------------------------------------------------------------------------------------
# The contour
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Contour:
    """Occluding-contour edges of a mesh in one camera.

    Attributes
    ----------
    edges : (E, 2) int32 vertex indices of the contour (silhouette) edges.
    points_px : (E, 2, 2) float64 projected endpoints ``[edge, endpoint, (col, row)]`` in
        pixels of the observed (distorted, if the camera has distortion) image.
    """

    edges: np.ndarray
    points_px: np.ndarray

    def __len__(self) -> int:
        return len(self.edges)

    def sample(self, spacing_px: float = 1.0) -> np.ndarray:
        """Points (N, 2) (col, row) along the segments, at most ``spacing_px`` apart.

        Each segment of length ``L`` is cut into ``max(1, ceil(L / spacing_px))`` equal pieces
        and the piece midpoints are returned, so shared endpoints are not repeated and a
        segment shorter than the spacing still gives one point.
        """
        spacing = float(spacing_px)
        if not (np.isfinite(spacing) and spacing > 0):
            raise ValueError(f"the sample spacing must be a positive number of pixels, got {spacing_px}")
        return _sample_segments(self.points_px, spacing)


def occluding_contour(mesh: SurfaceMesh, pose, camera: Camera) -> Contour:
    """The occluding-contour edges of ``mesh`` seen by ``camera``, projected to pixels.

    Front/back-facing is decided per face with the model-space face normals and the X-ray
    source in model space (``C = -R^T t`` of the model -> camera transform), perspective-correct;
    an edge is kept where its two faces differ, and every boundary edge is kept. Edges with a
    vertex at or behind the source plane are dropped. See the module notes on distortion.
    """
    arrays = _mesh_arrays(mesh)
    m = _model_to_camera(pose, camera)
    dist, has_dist = _distortion_coefficients(camera)
    edges, points = _contour_kernel(
        arrays[0], arrays[1], mesh.vertices, m, camera.fx, camera.fy, camera.cx, camera.cy,
        camera.skew, dist, has_dist, Z_NEAR_MM,
    )
    return Contour(edges, points)


# ---------------------------------------------------------------------------------------------
# Images
# ---------------------------------------------------------------------------------------------
def silhouette_mask(mesh: SurfaceMesh, pose, camera: Camera) -> np.ndarray:
    """Filled silhouette, bool ``(H, W)``: pixel centres covered by any triangle.

    Every triangle is filled whatever its orientation, so open meshes work too.
    """
    return _render(mesh, pose, camera, _MODE_MASK)


def depth_image(mesh: SurfaceMesh, pose, camera: Camera) -> np.ndarray:
    """float32 ``(H, W)``: camera-frame ``z`` (mm) of the nearest surface, ``+inf`` where empty.

    ``z`` is the distance from the source plane along the principal axis, not along the ray.
    """
    return _render(mesh, pose, camera, _MODE_DEPTH)


def thickness_image(mesh: SurfaceMesh, pose, camera: Camera) -> np.ndarray:
    """float32 ``(H, W)``: path length (mm) of each pixel's ray through the closed ``mesh``.

    One rasterisation pass: per pixel, the sum of the ray distances to the back faces minus
    the sum of those to the front faces, with the ray distance ``z * |(x_n, y_n, 1)|`` for
    the pixel's normalised coordinates ``(x_n, y_n)``; 0 where the ray misses. Overlapping or
    nested closed surfaces add up. Tiny negative values from rounding are clipped to 0.

    Raises
    ------
    MeshError
        If the mesh is open or wound inward (negative volume): flip ``faces[:, ::-1]``.
    """
    arrays = _mesh_arrays(mesh)
    if not arrays[3]:
        mesh.require_closed()
    if arrays[4] < 0:
        raise MeshError(
            f"{mesh.name}: the faces are wound inward (volume {arrays[4]:.6g} mm^3 < 0); the thickness "
            "needs outward normals: use faces[:, ::-1]"
        )
    return _render(mesh, pose, camera, _MODE_THICKNESS)


def _render(mesh: SurfaceMesh, pose, camera: Camera, mode: int) -> np.ndarray:
    if not isinstance(mesh, SurfaceMesh):
        raise TypeError(f"expected a recon.SurfaceMesh, got {type(mesh).__name__}")
    m = _model_to_camera(pose, camera)
    canvas = _distortion_canvas(camera)
    if canvas is None:
        ox, oy, width, height = 0, 0, camera.width, camera.height
    else:
        ox, oy, width, height = canvas[:4]
    mask, depth, acc = _raster_kernel(
        mesh.vertices, mesh.faces, m, camera.fx, camera.fy, camera.cx - ox, camera.cy - oy, camera.skew,
        width, height, mode, Z_NEAR_MM, _MAX_PIXEL, SUBPIXEL_BITS,
    )
    if mode == _MODE_MASK:
        image = mask
    elif mode == _MODE_DEPTH:
        image = depth
    else:
        image = _finish_thickness(acc, camera.fx, camera.fy, camera.cx - ox, camera.cy - oy, camera.skew)
    if canvas is None:
        return image
    map_x, map_y = canvas[4], canvas[5]
    if mode == _MODE_MASK:
        out = cv2.remap(image.view(np.uint8), map_x, map_y, cv2.INTER_NEAREST,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        return out.view(np.bool_)
    if mode == _MODE_THICKNESS:
        return cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    near = cv2.remap(image, map_x, map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                     borderValue=float("inf"))
    lin = cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                    borderValue=float("inf"))
    return np.where(np.isfinite(lin), lin, near)


# ---------------------------------------------------------------------------------------------
# Inputs
# ---------------------------------------------------------------------------------------------
def _model_to_camera(pose, camera: Camera) -> np.ndarray:
    """The 4x4 model -> camera (OpenCV frame) transform, C-contiguous float64."""
    if isinstance(pose, Pose):
        p = pose.matrix
    else:
        p = np.asarray(pose, dtype=np.float64)
        if p.shape != (4, 4):
            raise ValueError(f"a pose must be a recon.Pose or a 4x4 matrix, got shape {p.shape}")
        r = p[:3, :3]
        if (not np.all(np.isfinite(p)) or np.abs(r @ r.T - np.eye(3)).max() > 1e-6
                or np.abs(p[3] - (0.0, 0.0, 0.0, 1.0)).max() > 1e-12 or np.linalg.det(r) <= 0):
            raise ValueError("a pose matrix must be a finite rigid transform (proper rotation, last row 0 0 0 1)")
    if not isinstance(camera, Camera):
        raise TypeError(f"expected a recon.Camera, got {type(camera).__name__}")
    return np.ascontiguousarray(camera.world_to_camera @ p)


def _mesh_arrays(mesh: SurfaceMesh):
    """Cached per-mesh arrays: ``(planes (F,4), edge_table (E,4), faces, is_closed, volume)``.

    ``planes[f] = (n_f, n_f . centroid_f)`` with unit outward normals; ``edge_table[e] =
    (v0, v1, f0, f1)`` with ``f1 = -1`` for boundary edges. The mesh is immutable, so the
    cache lives in its ``__dict__`` (as ``functools.cached_property`` does).
    """
    if not isinstance(mesh, SurfaceMesh):
        raise TypeError(f"expected a recon.SurfaceMesh, got {type(mesh).__name__}")
    cached = mesh.__dict__.get(_MESH_CACHE_KEY)
    if cached is None:
        planes = _face_planes(mesh.vertices, mesh.faces)
        edge_table = np.ascontiguousarray(np.concatenate([mesh.edges, mesh.edge_faces], axis=1), dtype=np.int32)
        for a in (planes, edge_table):
            a.setflags(write=False)
        cached = (planes, edge_table, mesh.faces, mesh.is_closed, mesh.volume_mm3)
        mesh.__dict__[_MESH_CACHE_KEY] = cached
    return cached


def _distortion_coefficients(camera: Camera):
    d = camera.distortion
    if d is None or d.is_identity:
        return _NO_DISTORTION, False
    return d.coefficients, True


_NO_DISTORTION = np.zeros(5)
_NO_DISTORTION.setflags(write=False)


def _distortion_canvas(camera: Camera):
    """``None`` without distortion, else ``(ox, oy, width, height, map_x, map_y)``.

    The ideal-image canvas covers the ideal position of every observed pixel (plus a margin);
    canvas pixel ``(i, j)`` is ideal pixel ``(i + ox, j + oy)``. ``map_x, map_y`` are
    :meth:`Camera.distortion_maps` shifted into canvas pixels. Cached on the camera.
    """
    if camera.distortion is None or camera.distortion.is_identity:
        return None
    cached = camera.__dict__.get(_CAMERA_CACHE_KEY)
    if cached is None:
        map_x, map_y = camera.distortion_maps()
        good = np.isfinite(map_x) & np.isfinite(map_y)
        # Far outside the image the inverse of a strong distortion can run away: bound the canvas.
        limit_x, limit_y = 2.0 * camera.width, 2.0 * camera.height
        xs = np.clip(map_x[good], -limit_x, camera.width + limit_x)
        ys = np.clip(map_y[good], -limit_y, camera.height + limit_y)
        ox = int(math.floor(xs.min())) - 2 if xs.size else 0
        oy = int(math.floor(ys.min())) - 2 if ys.size else 0
        width = (int(math.ceil(xs.max())) + 3 - ox) if xs.size else camera.width
        height = (int(math.ceil(ys.max())) + 3 - oy) if ys.size else camera.height
        mx = np.where(good, map_x - np.float32(ox), np.float32(-10.0)).astype(np.float32)
        my = np.where(good, map_y - np.float32(oy), np.float32(-10.0)).astype(np.float32)
        for a in (mx, my):
            a.setflags(write=False)
        cached = (ox, oy, width, height, mx, my)
        camera.__dict__[_CAMERA_CACHE_KEY] = cached
    return cached


# ---------------------------------------------------------------------------------------------
# numba kernels
# ---------------------------------------------------------------------------------------------
@numba.njit(cache=True, nogil=True)
def _face_planes(vertices, faces):
    n_faces = faces.shape[0]
    planes = np.empty((n_faces, 4))
    for f in range(n_faces):
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        ux = vertices[b, 0] - vertices[a, 0]
        uy = vertices[b, 1] - vertices[a, 1]
        uz = vertices[b, 2] - vertices[a, 2]
        vx = vertices[c, 0] - vertices[a, 0]
        vy = vertices[c, 1] - vertices[a, 1]
        vz = vertices[c, 2] - vertices[a, 2]
        nx = uy * vz - uz * vy
        ny = uz * vx - ux * vz
        nz = ux * vy - uy * vx
        length = math.sqrt(nx * nx + ny * ny + nz * nz)
        if length > 0:
            nx /= length
            ny /= length
            nz /= length
        gx = (vertices[a, 0] + vertices[b, 0] + vertices[c, 0]) / 3.0
        gy = (vertices[a, 1] + vertices[b, 1] + vertices[c, 1]) / 3.0
        gz = (vertices[a, 2] + vertices[b, 2] + vertices[c, 2]) / 3.0
        planes[f, 0] = nx
        planes[f, 1] = ny
        planes[f, 2] = nz
        planes[f, 3] = nx * gx + ny * gy + nz * gz
    return planes


@numba.njit(cache=True, nogil=True, inline="always")
def _project_point(m, x, y, z, fx, fy, cx, cy, skew, dist, has_dist):
    xc = m[0, 0] * x + m[0, 1] * y + m[0, 2] * z + m[0, 3]
    yc = m[1, 0] * x + m[1, 1] * y + m[1, 2] * z + m[1, 3]
    zc = m[2, 0] * x + m[2, 1] * y + m[2, 2] * z + m[2, 3]
    xn = xc / zc
    yn = yc / zc
    if has_dist:  # Brown-Conrady, exactly as Distortion.distort_normalised
        k1, k2, p1, p2, k3 = dist[0], dist[1], dist[2], dist[3], dist[4]
        r2 = xn * xn + yn * yn
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = xn * radial + 2 * p1 * xn * yn + p2 * (r2 + 2 * xn * xn)
        yd = yn * radial + p1 * (r2 + 2 * yn * yn) + 2 * p2 * xn * yn
        xn, yn = xd, yd
    return fx * xn + skew * yn + cx, fy * yn + cy, zc


@numba.njit(cache=True, nogil=True)
def _contour_kernel(planes, edge_table, vertices, m, fx, fy, cx, cy, skew, dist, has_dist, z_near):
    # The source in model space: C = -R^T t.
    cxm = -(m[0, 0] * m[0, 3] + m[1, 0] * m[1, 3] + m[2, 0] * m[2, 3])
    cym = -(m[0, 1] * m[0, 3] + m[1, 1] * m[1, 3] + m[2, 1] * m[2, 3])
    czm = -(m[0, 2] * m[0, 3] + m[1, 2] * m[1, 3] + m[2, 2] * m[2, 3])
    n_faces = planes.shape[0]
    front = np.empty(n_faces, dtype=np.bool_)
    for f in range(n_faces):
        front[f] = planes[f, 0] * cxm + planes[f, 1] * cym + planes[f, 2] * czm > planes[f, 3]
    n_edges = edge_table.shape[0]
    selected = np.empty(n_edges, dtype=np.int32)
    count = 0
    for e in range(n_edges):
        f1 = edge_table[e, 3]
        if f1 < 0 or front[edge_table[e, 2]] != front[f1]:
            selected[count] = e
            count += 1
    edges = np.empty((count, 2), dtype=np.int32)
    points = np.empty((count, 2, 2))
    kept = 0
    for k in range(count):
        e = selected[k]
        ok = True
        for s in range(2):
            v = edge_table[e, s]
            u, w, zc = _project_point(m, vertices[v, 0], vertices[v, 1], vertices[v, 2],
                                      fx, fy, cx, cy, skew, dist, has_dist)
            if not zc > z_near:
                ok = False
            points[kept, s, 0] = u
            points[kept, s, 1] = w
            edges[kept, s] = v
        if ok:
            kept += 1
    if kept < count:
        return edges[:kept].copy(), points[:kept].copy()
    return edges, points


@numba.njit(cache=True, nogil=True)
def _sample_segments(points, spacing):
    n_seg = points.shape[0]
    counts = np.empty(n_seg, dtype=np.int64)
    total = 0
    for k in range(n_seg):
        dx = points[k, 1, 0] - points[k, 0, 0]
        dy = points[k, 1, 1] - points[k, 0, 1]
        length = math.sqrt(dx * dx + dy * dy)
        n = int(math.ceil(length / spacing)) if length > spacing else 1
        counts[k] = n
        total += n
    out = np.empty((total, 2))
    i = 0
    for k in range(n_seg):
        n = counts[k]
        x0, y0 = points[k, 0, 0], points[k, 0, 1]
        dx = points[k, 1, 0] - x0
        dy = points[k, 1, 1] - y0
        for s in range(n):
            t = (s + 0.5) / n
            out[i, 0] = x0 + t * dx
            out[i, 1] = y0 + t * dy
            i += 1
    return out


@numba.njit(cache=True, nogil=True)
def _project_fixed(vertices, m, fx, fy, cx, cy, skew, z_near, max_pixel, subpixel_bits):
    """Vertices -> fixed-point pixel coordinates (int64, 1/2**bits px), camera z, validity."""
    n = vertices.shape[0]
    scale = float(1 << subpixel_bits)
    xs = np.empty(n, dtype=np.int64)
    ys = np.empty(n, dtype=np.int64)
    zs = np.empty(n)
    ok = np.empty(n, dtype=np.bool_)
    for k in range(n):
        x, y, z = vertices[k, 0], vertices[k, 1], vertices[k, 2]
        xc = m[0, 0] * x + m[0, 1] * y + m[0, 2] * z + m[0, 3]
        yc = m[1, 0] * x + m[1, 1] * y + m[1, 2] * z + m[1, 3]
        zc = m[2, 0] * x + m[2, 1] * y + m[2, 2] * z + m[2, 3]
        zs[k] = zc
        good = zc > z_near
        if good:
            xn = xc / zc
            yn = yc / zc
            u = fx * xn + skew * yn + cx
            v = fy * yn + cy
            good = abs(u) < max_pixel and abs(v) < max_pixel
            if good:
                xs[k] = int(math.floor(u * scale + 0.5))
                ys[k] = int(math.floor(v * scale + 0.5))
        if not good:
            xs[k] = 0
            ys[k] = 0
        ok[k] = good
    return xs, ys, zs, ok


@numba.njit(cache=True, nogil=True, inline="always")
def _edge_setup(xp, yp, xq, yq, scale):
    """Edge p -> q: ``E(i, j) = a * i + b * j + c`` (int64) at pixel centre (i, j), plus top-left bias.

    ``E = (xq - xp) (Y - yp) - (yq - yp) (X - xp)`` with ``X = i * scale``, ``Y = j * scale``;
    positive inside a triangle with positive signed area. Top-left edges (going up, or
    horizontal going right, in a y-down image) own the pixel centres lying on them.
    """
    dx = xq - xp
    dy = yq - yp
    a = -dy * scale
    b = dx * scale
    c = dy * xp - dx * yp
    top_left = dy < 0 or (dy == 0 and dx > 0)
    bias = 0 if top_left else 1
    return a, b, c, bias


@numba.njit(cache=True, nogil=True, inline="always")
def _span_limit(a, inv_a, e_row, lo, hi):
    """Narrow [lo, hi] to the integers i with ``a * i + e_row >= 0`` (exact).

    The crossing is estimated in floating point (``inv_a = 1 / a``, one division per
    triangle instead of an int64 division per row) and then corrected with exact integer
    tests; the estimate is within a pixel because |crossing| < 2**22 px.
    """
    if a > 0:
        start = np.int64(math.ceil(-e_row * inv_a))
        while a * start + e_row < 0:
            start += 1
        while a * (start - 1) + e_row >= 0:
            start -= 1
        if start > lo:
            lo = start
    elif a < 0:
        stop = np.int64(math.floor(-e_row * inv_a))
        while a * stop + e_row < 0:
            stop -= 1
        while a * (stop + 1) + e_row >= 0:
            stop += 1
        if stop < hi:
            hi = stop
    elif e_row < 0:
        hi = lo - 1
    return lo, hi


@numba.njit(cache=True, nogil=True)
def _raster_kernel(vertices, faces, m, fx, fy, cx, cy, skew, width, height, mode, z_near, max_pixel,
                   subpixel_bits):
    """Scan-line rasterisation of every triangle. Returns ``(mask, depth, acc)``; only the array
    of ``mode`` is full size (mask: bool coverage; depth: float32 nearest z; acc: float64 sum of
    +z for back faces and -z for front faces)."""
    xs, ys, zs, ok = _project_fixed(vertices, m, fx, fy, cx, cy, skew, z_near, max_pixel, subpixel_bits)
    scale = np.int64(1) << subpixel_bits
    if mode == 0:
        mask = np.zeros((height, width), dtype=np.bool_)
    else:
        mask = np.zeros((1, 1), dtype=np.bool_)
    if mode == 1:
        depth = np.full((height, width), np.inf, dtype=np.float32)
    else:
        depth = np.zeros((1, 1), dtype=np.float32)
    if mode == 2:
        acc = np.zeros((height, width))
    else:
        acc = np.zeros((1, 1))
    x_max_fixed = np.int64(width - 1) * scale
    y_max_fixed = np.int64(height - 1) * scale

    for f in range(faces.shape[0]):
        ia, ib, ic = faces[f, 0], faces[f, 1], faces[f, 2]
        if not (ok[ia] and ok[ib] and ok[ic]):
            continue
        xa, ya, xb, yb, xc, yc = xs[ia], ys[ia], xs[ib], ys[ib], xs[ic], ys[ic]
        # Quick reject against the image before anything else.
        x_lo = min(xa, min(xb, xc))
        x_hi = max(xa, max(xb, xc))
        y_lo = min(ya, min(yb, yc))
        y_hi = max(ya, max(yb, yc))
        if x_hi < 0 or y_hi < 0 or x_lo > x_max_fixed or y_lo > y_max_fixed:
            continue
        area = (xb - xa) * (yc - ya) - (yb - ya) * (xc - xa)
        if area == 0:
            continue
        za, zb, zc = zs[ia], zs[ib], zs[ic]
        sign = 1.0  # back face (+z) in the thickness sum
        if area < 0:  # front-facing (see module notes): reorient so that the area is positive
            xb, yb, xc, yc = xc, yc, xb, yb
            zb, zc = zc, zb
            area = -area
            sign = -1.0
        j0 = max(-((-y_lo) // scale), 0)
        j1 = min(y_hi // scale, height - 1)
        i0 = max(-((-x_lo) // scale), 0)
        i1 = min(x_hi // scale, width - 1)
        if j0 > j1 or i0 > i1:
            continue
        # Edge functions: e0 opposite a (b -> c), e1 opposite b (c -> a), e2 opposite c (a -> b).
        a0, b0, c0, s0 = _edge_setup(xb, yb, xc, yc, scale)
        a1, b1, c1, s1 = _edge_setup(xc, yc, xa, ya, scale)
        a2, b2, c2, s2 = _edge_setup(xa, ya, xb, yb, scale)
        ia0 = 1.0 / a0 if a0 != 0 else 0.0
        ia1 = 1.0 / a1 if a1 != 0 else 0.0
        ia2 = 1.0 / a2 if a2 != 0 else 0.0
        inv_area = 1.0 / float(area)
        wa, wb, wc = 1.0 / za, 1.0 / zb, 1.0 / zc
        dw = (a0 * wa + a1 * wb + a2 * wc) * inv_area  # d(1/z) per pixel step along a row
        for j in range(j0, j1 + 1):
            r0 = b0 * j + c0
            r1 = b1 * j + c1
            r2 = b2 * j + c2
            lo, hi = i0, i1
            lo, hi = _span_limit(a0, ia0, r0 - s0, lo, hi)
            lo, hi = _span_limit(a1, ia1, r1 - s1, lo, hi)
            lo, hi = _span_limit(a2, ia2, r2 - s2, lo, hi)
            if lo > hi:
                continue
            if mode == 0:
                for i in range(lo, hi + 1):
                    mask[j, i] = True
                continue
            e0 = float(a0 * lo + r0)
            e1 = float(a1 * lo + r1)
            e2 = float(a2 * lo + r2)
            w_lo = (e0 * wa + e1 * wb + e2 * wc) * inv_area
            if mode == 1:
                for i in range(lo, hi + 1):
                    z = 1.0 / (w_lo + (i - lo) * dw)
                    if z < depth[j, i]:
                        depth[j, i] = z
            else:
                for i in range(lo, hi + 1):
                    acc[j, i] += sign / (w_lo + (i - lo) * dw)
    return mask, depth, acc


@numba.njit(cache=True, nogil=True)
def _finish_thickness(acc, fx, fy, cx, cy, skew):
    """Signed z sums -> path lengths (float32): times the ray length per unit z, clipped at 0."""
    height, width = acc.shape
    out = np.zeros((height, width), dtype=np.float32)
    inv_fx = 1.0 / fx
    for j in range(height):
        yn = (j - cy) / fy
        x0 = (-cx - skew * yn) * inv_fx
        q = yn * yn + 1.0
        for i in range(width):  # branch-free so that it vectorises
            xn = x0 + i * inv_fx
            out[j, i] = max(acc[j, i], 0.0) * math.sqrt(xn * xn + q)
    return out
