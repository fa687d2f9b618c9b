"""recon.render: occluding contours, filled masks, depth and thickness images.

Analytic shapes (spheres, boxes, tori) checked against closed-form silhouettes, depths
and chord lengths; consistency between the four renderers; distortion; clipping; and
the real JointTrack Kneel_1 implants against their label masks.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import ndimage
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from recon import Camera, Distortion, MeshError, Pose, SurfaceMesh, jointtrack_camera
from recon.render import Contour, depth_image, occluding_contour, silhouette_mask, thickness_image


# -- helpers ------------------------------------------------------------------------------------
def _mesh(tm: trimesh.Trimesh, name: str = "mesh") -> SurfaceMesh:
    return SurfaceMesh(np.asarray(tm.vertices), np.asarray(tm.faces), name=name)


def _camera(width=512, height=512, f=2000.0, cx=None, cy=None, **kwargs) -> Camera:
    cx = (width - 1) / 2.0 if cx is None else cx
    cy = (height - 1) / 2.0 if cy is None else cy
    return Camera(width, height, f, f, cx, cy, **kwargs)


def _at(distance_mm, x=0.0, y=0.0, rotation=None) -> Pose:
    return Pose.from_rt(np.eye(3) if rotation is None else rotation, [x, y, distance_mm])


def _inner_boundary(mask: np.ndarray) -> np.ndarray:
    """Mask pixels with a 4-neighbour outside the mask (or the image)."""
    padded = np.pad(mask, 1)
    eroded = ndimage.binary_erosion(padded)[1:-1, 1:-1]
    return mask & ~eroded


def _distance_to(pixels: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Exact distance (px) from each (col, row) point to the nearest True pixel centre."""
    centres = np.argwhere(pixels)[:, ::-1].astype(float)
    if len(centres) == 0:
        return np.full(len(points), np.inf)
    return cKDTree(centres).query(points)[0]


def _lookup(image: np.ndarray, points: np.ndarray) -> np.ndarray:
    """The nearest pixel's value at each (col, row) point (points must be on the image)."""
    ij = np.round(points).astype(int)
    return image[ij[:, 1], ij[:, 0]]


def _ray_path_lengths(mesh: SurfaceMesh, pose: Pose, directions: np.ndarray) -> np.ndarray:
    """Exact path length through a closed mesh of rays from the origin (camera frame), by
    Moller-Trumbore against every triangle: sum of exit distances minus entry distances."""
    tri = pose.apply(mesh.vertices)[mesh.faces]
    a, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    normal = np.cross(e1, e2)
    out = np.zeros(len(directions))
    for k, d in enumerate(directions):
        p = np.cross(d, e2)
        det = np.einsum("ij,ij->i", e1, p)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / det
            s = -a
            u = np.einsum("ij,ij->i", s, p) * inv
            qv = np.cross(s, e1)
            v = (qv @ d) * inv
            t = np.einsum("ij,ij->i", e2, qv) * inv
        hit = (np.abs(det) > 1e-12) & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
        out[k] = np.sum(t[hit] * np.sign(normal[hit] @ d))
    return out


def _chord_lengths(camera: Camera, centre_cam, radius, uv) -> tuple[np.ndarray, np.ndarray]:
    """Analytic path length of each pixel's ray through a sphere (camera frame), and the
    ray's distance from the centre."""
    _, d = camera.backproject(uv)  # world == camera frame here
    c = np.asarray(centre_cam, float)
    along = d @ c
    miss = np.linalg.norm(c[None] - along[:, None] * d, axis=1)
    chord = 2.0 * np.sqrt(np.clip(radius**2 - miss**2, 0.0, None))
    return chord, miss


@pytest.fixture(scope="module")
def sphere():
    m = _mesh(trimesh.creation.icosphere(subdivisions=4, radius=50.0), "sphere r50")
    assert m.is_closed and m.volume_mm3 > 0
    return m


@pytest.fixture(scope="module")
def box():
    m = _mesh(trimesh.creation.box(extents=[40.0, 30.0, 20.0]), "box 40x30x20")
    assert m.is_closed and m.volume_mm3 > 0
    return m


@pytest.fixture(scope="module")
def ellipsoid():
    tm = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    return SurfaceMesh(np.asarray(tm.vertices) * [30.0, 15.0, 8.0], np.asarray(tm.faces), name="ellipsoid")


# -- analytic: sphere ---------------------------------------------------------------------------
D_MM, R_MM, F_PX = 500.0, 50.0, 2000.0
R_SIL_PX = F_PX * R_MM / np.sqrt(D_MM**2 - R_MM**2)  # perspective silhouette radius of a sphere


def test_sphere_mask_area_is_the_analytic_disc(sphere):
    cam = _camera()
    mask = silhouette_mask(sphere, _at(D_MM), cam)
    assert mask.dtype == np.bool_ and mask.shape == (512, 512)
    assert mask.sum() == pytest.approx(np.pi * R_SIL_PX**2, rel=3e-3)
    # and it is the disc, not just the right area
    vv, uu = np.mgrid[0:512, 0:512]
    r = np.hypot(uu - cam.cx, vv - cam.cy)
    assert mask[r < R_SIL_PX - 1.0].all()
    assert not mask[r > R_SIL_PX + 1.0].any()


def test_sphere_contour_lies_on_the_analytic_circle(sphere):
    cam = _camera()
    contour = occluding_contour(sphere, _at(D_MM), cam)
    assert isinstance(contour, Contour)
    assert contour.edges.dtype == np.int32 and contour.edges.shape[1] == 2
    assert contour.points_px.shape == (len(contour.edges), 2, 2) and contour.points_px.dtype == np.float64
    assert len(contour) > 50
    r = np.hypot(*(contour.sample(0.5) - [cam.cx, cam.cy]).T)
    assert np.abs(r - R_SIL_PX).max() < 0.5
    # the endpoints are the projections of the edge vertices
    expected = cam.project(_at(D_MM).apply(sphere.vertices[contour.edges.ravel()])).reshape(-1, 2, 2)
    np.testing.assert_allclose(contour.points_px, expected, atol=1e-9)


def test_sphere_depth_and_thickness_at_the_centre(sphere):
    cam = _camera(511, 511)  # odd size: a pixel centre on the principal ray
    c = 255
    depth = depth_image(sphere, _at(D_MM), cam)
    thickness = thickness_image(sphere, _at(D_MM), cam)
    assert depth.dtype == np.float32 and thickness.dtype == np.float32
    assert depth[c, c] == pytest.approx(D_MM - R_MM, abs=0.1)
    assert thickness[c, c] == pytest.approx(2 * R_MM, abs=0.1)
    assert np.isinf(depth[0, 0]) and depth[0, 0] > 0 and thickness[0, 0] == 0


def test_sphere_thickness_off_centre_is_the_chord_length(sphere):
    cam = _camera()
    centre = [12.0, -7.0, D_MM]
    thickness = thickness_image(sphere, _at(D_MM, 12.0, -7.0), cam)
    vv, uu = np.mgrid[0:512, 0:512]
    uv = np.stack([uu.ravel(), vv.ravel()], axis=1).astype(float)
    chord, miss = _chord_lengths(cam, centre, R_MM, uv)
    near_axis = miss < 0.9 * R_MM
    err = np.abs(thickness.ravel()[near_axis] - chord[near_axis])
    # the icosphere is inscribed in the sphere: its chords are up to ~0.1 % shorter
    assert err.max() < 0.3 and err.mean() < 0.15
    assert thickness.max() <= 2 * R_MM + 1e-3 and thickness.min() >= 0


def test_thickness_is_the_exact_ray_path_length_through_the_mesh(ellipsoid):
    """Against ray casting through the same triangles, at random pixels and poses."""
    cam = _camera(256, 256, 1200.0)
    rng = np.random.default_rng(7)
    for _ in range(3):
        pose = Pose.from_rt(Rotation.random(random_state=rng), rng.uniform([-10, -10, 350], [10, 10, 450]))
        thickness = thickness_image(ellipsoid, pose, cam)
        inside = np.argwhere(thickness > 0)
        pick = inside[rng.choice(len(inside), size=150, replace=False)]
        uv = pick[:, ::-1].astype(float)
        _, d = cam.backproject(uv)
        expected = _ray_path_lengths(ellipsoid, pose, d)
        got = thickness[pick[:, 0], pick[:, 1]]
        # vertices are snapped to 1/256 px: micrometres, more where the chord changes fast
        np.testing.assert_allclose(got, expected, atol=0.05)
        assert np.median(np.abs(got - expected)) < 1e-3


def test_depth_is_perspective_correct_off_axis(sphere):
    """Depth at random pixel centres vs the analytic nearest intersection of the ray and sphere."""
    cam = _camera()
    c = np.array([30.0, 20.0, D_MM])
    depth = depth_image(sphere, _at(D_MM, 30.0, 20.0), cam)
    uv = np.random.default_rng(1).integers(0, 512, size=(2000, 2)).astype(float)
    _, d = cam.backproject(uv)
    along = d @ c
    miss = np.linalg.norm(c[None] - along[:, None] * d, axis=1)
    keep = miss < 0.85 * R_MM
    z = (along[keep] - np.sqrt(R_MM**2 - miss[keep] ** 2)) * d[keep, 2]  # camera z of the entry point
    got = depth[uv[keep, 1].astype(int), uv[keep, 0].astype(int)]
    assert keep.sum() > 200
    assert np.abs(got - z).max() < 0.1  # the icosphere's faces sit up to ~0.05 mm inside the sphere


# -- analytic: box ------------------------------------------------------------------------------
def test_box_thickness_is_exact_and_shared_edges_count_once(box):
    """Front face at z = 800 mm with f = 800 px: its corners and its diagonal fall exactly on
    pixel centres, so the fill rule decides; every ray through front and back face must see
    exactly 20 mm of box along z (no cracks, no double counts)."""
    cam = _camera(640, 480, 800.0, cx=320.0, cy=240.0)
    pose = _at(810.0)
    thickness = thickness_image(box, pose, cam)
    mask = silhouette_mask(box, pose, cam)
    vv, uu = np.mgrid[0:480, 0:640]
    xn, yn = (uu - 320.0) / 800.0, (vv - 240.0) / 800.0
    through = (np.abs(uu - 320) <= 19) & (np.abs(vv - 240) <= 14)  # enter the front, leave the back
    expected = 20.0 * np.sqrt(xn**2 + yn**2 + 1.0)
    np.testing.assert_allclose(thickness[through], expected[through], rtol=1e-5)
    assert mask[through].all()
    assert thickness.max() <= expected[mask].max() + 1e-3
    # the depth of the front face is 800 mm everywhere it is hit head-on
    depth = depth_image(box, pose, cam)
    np.testing.assert_allclose(depth[through], 800.0, rtol=1e-6)


# -- open meshes, overlaps ----------------------------------------------------------------------
def test_open_hemisphere_mask_is_filled(sphere):
    cam = _camera()
    full = silhouette_mask(sphere, _at(D_MM), cam)
    centroids = sphere.face_centroids
    for keep in (centroids[:, 2] > 0, centroids[:, 2] < 0):  # far half (seen from inside), near half
        half = SurfaceMesh(sphere.vertices, sphere.faces[keep], name="hemisphere")
        assert not half.is_closed
        mask = silhouette_mask(half, _at(D_MM), cam)
        assert np.array_equal(ndimage.binary_fill_holes(mask), mask)
        assert not (mask & ~full).any()
        assert mask.sum() > 0.97 * full.sum()
        # boundary edges of an open mesh are contour edges
        contour = occluding_contour(half, _at(D_MM), cam)
        open_edges = half.edges[half.edge_faces[:, 1] < 0]
        found = {tuple(e) for e in np.sort(contour.edges, axis=1)}
        assert {tuple(e) for e in open_edges} <= found
        with pytest.raises(MeshError):
            thickness_image(half, _at(D_MM), cam)


def test_overlapping_triangles_do_not_cancel(sphere):
    """Two overlapping spheres in one mesh: the mask is the union (no even-odd cancellation),
    the thickness the sum."""
    cam = _camera()
    shifted = sphere.vertices + [30.0, 0.0, 0.0]
    both = SurfaceMesh(np.concatenate([sphere.vertices, shifted]),
                       np.concatenate([sphere.faces, sphere.faces + sphere.n_vertices]), name="two spheres")
    a = silhouette_mask(sphere, _at(D_MM), cam)
    b = silhouette_mask(SurfaceMesh(shifted, sphere.faces), _at(D_MM), cam)
    assert np.array_equal(silhouette_mask(both, _at(D_MM), cam), a | b)
    ta = thickness_image(sphere, _at(D_MM), cam)
    tb = thickness_image(SurfaceMesh(shifted, sphere.faces), _at(D_MM), cam)
    np.testing.assert_allclose(thickness_image(both, _at(D_MM), cam), ta + tb, atol=1e-3)


# -- internal contours --------------------------------------------------------------------------
def test_tilted_torus_has_internal_contours():
    torus = _mesh(trimesh.creation.torus(major_radius=30.0, minor_radius=10.0, major_sections=96,
                                         minor_sections=48), "torus")
    cam = _camera(512, 512, 1500.0)
    pose = _at(500.0, rotation=Rotation.from_euler("x", 60, degrees=True).as_matrix())
    mask = silhouette_mask(torus, pose, cam)
    assert ndimage.binary_fill_holes(mask).sum() > mask.sum() + 1000  # the hole is seen
    samples = occluding_contour(torus, pose, cam).sample(1.0)
    d = _distance_to(_inner_boundary(mask), samples)
    # the hole's rim continues behind the near part of the tube: contour lines inside the silhouette
    assert (_lookup(mask, samples) & (d > 3.0)).sum() > 20
    assert (d < 1.5).sum() > 800  # and the outline, including the hole's rim
    assert _distance_to(mask, samples).max() < 1.5  # all on the silhouette


def test_double_condyle_like_shape_has_internal_contours(sphere):
    """Two spheres side by side, seen obliquely: the far one's outline shows inside the near one."""
    small = sphere.vertices * 0.5
    verts = np.concatenate([small - [20.0, 0, 0], small + [20.0, 0, 0]])
    pair = SurfaceMesh(verts, np.concatenate([sphere.faces, sphere.faces + sphere.n_vertices]), name="condyles")
    cam = _camera()
    pose = _at(D_MM, rotation=Rotation.from_euler("y", 70, degrees=True).as_matrix())
    mask = silhouette_mask(pair, pose, cam)
    samples = occluding_contour(pair, pose, cam).sample(1.0)
    d = _distance_to(_inner_boundary(mask), samples)
    assert (d > 3.0).sum() > 30
    assert (d < 1.5).sum() > 200


# -- consistency between the renderers (property-based) ----------------------------------------
@settings(max_examples=15, deadline=None)
@given(q=st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4).filter(lambda v: np.linalg.norm(v) > 0.1),
       x=st.floats(-15.0, 15.0), y=st.floats(-15.0, 15.0), z=st.floats(300.0, 700.0))
def test_renderers_agree_on_convex_shapes(ellipsoid, q, x, y, z):
    cam = _camera(256, 256, 1200.0)
    pose = Pose.from_quaternion(q, [x, y, z])
    mask = silhouette_mask(ellipsoid, pose, cam)
    depth = depth_image(ellipsoid, pose, cam)
    thickness = thickness_image(ellipsoid, pose, cam)
    assert mask.any()
    assert np.array_equal(np.isfinite(depth), mask)  # depth exactly where the mask is
    mismatch = (thickness > 0) != mask
    assert mismatch.sum() <= max(3, 0.01 * mask.sum())
    assert not (mismatch & ~_inner_boundary(mask)).any()  # only at the outline
    assert thickness.min() >= 0 and thickness.max() <= 60.0 * 1.01
    assert depth[mask].min() >= z - 30.0 - 1e-3
    # convex: every contour edge is on the outline
    samples = occluding_contour(ellipsoid, pose, cam).sample(1.0)
    samples = samples[np.all((samples >= 0) & (samples <= 255), axis=1)]
    assert len(samples) > 20
    assert _distance_to(_inner_boundary(mask), samples).max() < 1.5
    # a 4x4 array is the same pose
    assert np.array_equal(silhouette_mask(ellipsoid, pose.matrix, cam), mask)


def test_world_to_camera_composes_with_the_pose(ellipsoid):
    """The same scene with the camera moved (world_to_camera) or the model moved (pose)."""
    r = Rotation.from_euler("xyz", [20, -30, 10], degrees=True).as_matrix()
    w2c = np.eye(4)
    w2c[:3, :3] = r
    w2c[:3, 3] = [5.0, -3.0, 400.0]
    model = Pose.from_rt(Rotation.from_euler("z", 40, degrees=True), [2.0, 1.0, 3.0])
    moved_camera = _camera(256, 256, 1200.0, world_to_camera=w2c)
    fixed_camera = _camera(256, 256, 1200.0)
    combined = Pose(w2c) @ model
    for fn in (silhouette_mask, depth_image, thickness_image):
        np.testing.assert_array_equal(fn(ellipsoid, model, moved_camera), fn(ellipsoid, combined, fixed_camera))
    a = occluding_contour(ellipsoid, model, moved_camera)
    b = occluding_contour(ellipsoid, combined, fixed_camera)
    np.testing.assert_array_equal(a.edges, b.edges)
    np.testing.assert_allclose(a.points_px, b.points_px, atol=1e-9)


# -- clipping, degenerate input -----------------------------------------------------------------
def test_triangles_partly_off_image_are_clipped(sphere):
    """A small image is an exact crop of a large one with the principal point shifted."""
    pose = _at(D_MM, 40.0, -25.0)
    small = _camera(256, 192, cx=40.0, cy=150.0)
    large = _camera(1024, 1024, cx=40.0 + 300, cy=150.0 + 400)
    crop = np.s_[400 : 400 + 192, 300 : 300 + 256]
    m_small, m_large = silhouette_mask(sphere, pose, small), silhouette_mask(sphere, pose, large)
    assert m_small.any() and not m_small.all() and m_large.sum() > m_small.sum()
    np.testing.assert_array_equal(m_small, m_large[crop])
    np.testing.assert_allclose(thickness_image(sphere, pose, small), thickness_image(sphere, pose, large)[crop],
                               atol=1e-3)
    np.testing.assert_allclose(depth_image(sphere, pose, small), depth_image(sphere, pose, large)[crop], rtol=1e-6)


def test_geometry_at_or_behind_the_source_is_skipped(sphere):
    cam = _camera()
    behind = _at(-D_MM)
    assert not silhouette_mask(sphere, behind, cam).any()
    assert np.isinf(depth_image(sphere, behind, cam)).all()
    assert len(occluding_contour(sphere, behind, cam)) == 0
    assert occluding_contour(sphere, behind, cam).sample().shape == (0, 2)
    # straddling the source plane: the faces through it are dropped, the rest is drawn
    straddle = _at(10.0)
    contour = occluding_contour(sphere, straddle, cam)
    assert np.all(np.isfinite(contour.points_px))
    mask = silhouette_mask(sphere, straddle, cam)
    assert mask.shape == (512, 512)
    assert np.all(np.isfinite(thickness_image(sphere, straddle, cam)))


def test_contour_sample_spacing():
    pts = np.array([[[0.0, 0.0], [10.0, 0.0]], [[0.0, 5.0], [0.0, 5.3]]])
    c = Contour(np.array([[0, 1], [2, 3]], np.int32), pts)
    s = c.sample(1.0)
    assert len(s) == 10 + 1  # ten pieces on the first, one point on the short one
    np.testing.assert_allclose(s[:10, 0], np.arange(10) + 0.5)
    np.testing.assert_allclose(s[10], [0.0, 5.15])
    assert len(c.sample(0.25)) == 40 + 2
    with pytest.raises(ValueError):
        c.sample(0.0)


def test_bad_inputs_are_refused(sphere):
    cam = _camera()
    with pytest.raises(ValueError):
        silhouette_mask(sphere, np.eye(3), cam)
    skewed = np.eye(4)
    skewed[0, 1] = 0.5
    with pytest.raises(ValueError):
        depth_image(sphere, skewed, cam)
    inward = SurfaceMesh(sphere.vertices, sphere.faces[:, ::-1])
    with pytest.raises(MeshError, match="inward"):
        thickness_image(inward, _at(D_MM), cam)
    # winding does not matter to the contour or the mask
    np.testing.assert_array_equal(silhouette_mask(inward, _at(D_MM), cam), silhouette_mask(sphere, _at(D_MM), cam))
    assert len(occluding_contour(inward, _at(D_MM), cam)) == len(occluding_contour(sphere, _at(D_MM), cam))


def test_skew_is_honoured(ellipsoid):
    cam = Camera(256, 256, 1200.0, 1200.0, 127.5, 127.5, skew=40.0)
    pose = _at(400.0, rotation=Rotation.from_euler("z", 30, degrees=True).as_matrix())
    contour = occluding_contour(ellipsoid, pose, cam)
    expected = cam.project(pose.apply(ellipsoid.vertices[contour.edges.ravel()])).reshape(-1, 2, 2)
    np.testing.assert_allclose(contour.points_px, expected, atol=1e-9)
    mask = silhouette_mask(ellipsoid, pose, cam)
    assert _distance_to(_inner_boundary(mask), contour.sample()).max() < 1.5


# -- distortion ---------------------------------------------------------------------------------
@pytest.mark.parametrize("distortion", [Distortion(k1=0.25, k2=0.05, p1=0.002, p2=-0.003), Distortion(k1=-0.25)])
def test_distortion_maps_invert_the_distortion(distortion):
    cam = _camera(160, 120, 200.0, distortion=distortion)
    map_x, map_y = cam.distortion_maps()
    assert map_x.shape == (120, 160) and map_x.dtype == np.float32
    assert cam.distortion_maps()[0] is map_x  # cached
    observed = cam.distort_pixels(np.stack([map_x, map_y], axis=-1).astype(float))
    vv, uu = np.mgrid[0:120, 0:160]
    np.testing.assert_allclose(observed[..., 0], uu, atol=2e-3)
    np.testing.assert_allclose(observed[..., 1], vv, atol=2e-3)
    plain_x, plain_y = _camera(160, 120, 200.0).distortion_maps()
    np.testing.assert_array_equal(plain_x, uu)
    np.testing.assert_array_equal(plain_y, vv)


@pytest.mark.parametrize("k1, position", [(0.3, (150.0, 100.0)), (-0.3, (210.0, 155.0))])
def test_distorted_images_follow_the_distorted_contour(k1, position):
    """Pincushion, and barrel with the sphere near the corner, where its ideal (pinhole) image
    lies outside the ideal image: the canvas must be enlarged to draw it."""
    sphere = _mesh(trimesh.creation.icosphere(subdivisions=4, radius=20.0))
    cam = _camera(640, 480, 800.0, distortion=Distortion(k1=k1))
    pinhole = _camera(640, 480, 800.0)
    pose = _at(500.0, *position)
    contour = occluding_contour(sphere, pose, cam)
    expected = cam.project(pose.apply(sphere.vertices[contour.edges.ravel()])).reshape(-1, 2, 2)
    np.testing.assert_allclose(contour.points_px, expected, atol=1e-9)
    assert not np.allclose(contour.points_px, occluding_contour(sphere, pose, pinhole).points_px, atol=1.0)
    mask = silhouette_mask(sphere, pose, cam)
    depth = depth_image(sphere, pose, cam)
    thickness = thickness_image(sphere, pose, cam)
    assert mask.sum() > 1000
    if k1 < 0:  # the pinhole image of the sphere's centre is off the image: the canvas had to grow
        u, v = pinhole.project(np.array([[*position, 500.0]]))[0]
        assert u > 640 and v > 480
    assert np.array_equal(np.isfinite(depth), mask)
    samples = contour.sample(0.5)
    on_image = np.all((samples >= 1) & (samples <= [638, 478]), axis=1)
    assert _distance_to(_inner_boundary(mask), samples[on_image]).max() < 1.5
    # linear resampling of the path length: positive inside, zero well outside
    assert (thickness[ndimage.binary_erosion(mask, iterations=2)] > 0).all()
    assert (thickness[~ndimage.binary_dilation(mask, iterations=2)] == 0).all()
    assert thickness.max() == pytest.approx(40.0, abs=0.2)


# -- real data: JointTrack Kneel_1 --------------------------------------------------------------
KNEEL1_CASES = [
    ("0160", "fem", "KR_right_7_fem.stl", (18.52191, 19.69514, -1027.713, -26.69708, -7.419319, -0.2587041)),
    ("0160", "tib", "KR_right_6_tib.stl", (52.37997, 13.54817, -1028.196, 80.8777, 0.1397003, 14.1015)),
    ("0170", "fem", "KR_right_7_fem.stl", (19.01747, 20.15555, -1026.732, -27.37827, -7.56846, -0.2358893)),
    ("0170", "tib", "KR_right_6_tib.stl", (52.89906, 13.83701, -1027.196, 80.72131, 0.1058031, 14.13921)),
]


@pytest.mark.realdata
@pytest.mark.parametrize("frame, component, stl, jt_pose", KNEEL1_CASES)
def test_kneel1_silhouettes_match_the_label_masks(shared_data, frame, component, stl, jt_pose):
    folder = shared_data / "jointtrack-kneel1"
    if not folder.is_dir():
        pytest.skip(f"{folder} not found")
    tm = trimesh.load(folder / "models" / stl, force="mesh")
    # these STLs are wound inward: flip so that normals point out
    mesh = SurfaceMesh(np.asarray(tm.vertices), np.asarray(tm.faces)[:, ::-1], name=stl)
    assert mesh.is_closed and mesh.volume_mm3 > 0
    label = cv2.imread(str(folder / "labels" / f"AT_K1_V1_{frame}_label_{component}.tif"), cv2.IMREAD_UNCHANGED)
    assert label is not None and label.shape == (1024, 1024)
    reference = label > 0
    cam = jointtrack_camera(1198, 0.373, 1024, 1024)
    pose = Pose.from_jt_euler312(*jt_pose)
    mask = silhouette_mask(mesh, pose, cam)
    iou = (mask & reference).sum() / (mask | reference).sum()
    # Measured 0.9998-1.0000 (the labels look rendered from these models and poses); a
    # half-pixel convention error drops it to ~0.97, so hold it well above the 0.93 floor.
    assert iou >= 0.99, f"IoU {iou:.4f}"
    thickness = thickness_image(mesh, pose, cam)
    assert np.array_equal(thickness > 0, mask) or ((thickness > 0) != mask).sum() < 0.002 * mask.sum()
    assert 20.0 < thickness.max() < 80.0
    contour = occluding_contour(mesh, pose, cam)
    samples = contour.sample(1.0)
    assert _distance_to(mask, samples).max() < 1.5  # on the silhouette (slivers: up to ~1 px off)
    # the contour covers the whole outline, and has internal contours besides
    outline = _inner_boundary(mask)
    covered = cKDTree(samples).query(np.argwhere(outline)[:, ::-1].astype(float))[0] < 1.5
    assert covered.mean() > 0.98
    assert (_distance_to(outline, samples) > 3.0).sum() > 100
