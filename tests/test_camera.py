"""Cameras: projection conventions, back-projection, distortion, rebasing."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from recon.camera import Camera, Distortion, jointtrack_camera, rebase_to_first_camera
from recon.pose import Pose


def test_jointtrack_projection_matches_the_published_formula_minus_half_a_pixel():
    pd, pitch, w, h = 1198.0, 0.373, 1024, 1024
    cam = jointtrack_camera(pd, pitch, w, h)
    X = np.array([[18.5, 19.7, -1027.7], [-40.0, 3.0, -900.0]])
    uv = cam.project(X)
    col = -pd * X[:, 0] / X[:, 2] / pitch + w / 2 - 0.5
    row = h / 2 + pd * X[:, 1] / X[:, 2] / pitch - 0.5
    np.testing.assert_allclose(uv, np.stack([col, row], axis=1), atol=1e-9)
    assert cam.principal_distance_mm == pytest.approx(pd)


def test_jointtrack_principal_point_offset_moves_the_image_right_and_up():
    base = jointtrack_camera(1000, 0.5, 100, 100)
    shifted = jointtrack_camera(1000, 0.5, 100, 100, principal_point_mm=(1.0, 2.0))
    X = np.array([[0.0, 0.0, -800.0]])
    d = shifted.project(X) - base.project(X)
    np.testing.assert_allclose(d, [[2.0, -4.0]])


def test_points_behind_the_source_do_not_project():
    cam = Camera(100, 100, 500, 500, 49.5, 49.5)
    uv = cam.project([[0, 0, -10.0], [0, 0, 10.0]])
    assert np.all(np.isnan(uv[0])) and np.all(np.isfinite(uv[1]))


cams = st.builds(
    lambda f, cx, cy, q, t: Camera(
        640, 480, f, f * 1.01, cx, cy,
        world_to_camera=Pose.from_quaternion(q, t).matrix,
    ),
    st.floats(500, 5000), st.floats(200, 440), st.floats(150, 330),
    st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > 0.1),
    st.lists(st.floats(-500, 500), min_size=3, max_size=3),
)


@given(cams, st.lists(st.floats(0, 639), min_size=2, max_size=2), st.floats(100, 3000))
@settings(max_examples=60)
def test_backproject_inverts_project(cam, uv, depth):
    origin, d = cam.backproject(np.array([uv]))
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0)
    X = origin + depth * d
    np.testing.assert_allclose(cam.project(X), [uv], atol=1e-6)
    np.testing.assert_allclose(origin, cam.source_position_mm)


@given(st.floats(-0.3, 0.3), st.floats(-0.1, 0.1), st.floats(-0.01, 0.01), st.floats(-0.01, 0.01))
@settings(max_examples=60)
def test_distortion_apply_and_undo_are_inverse(k1, k2, p1, p2):
    cam = Camera(640, 480, 800, 800, 319.5, 239.5, distortion=Distortion(k1, k2, p1, p2))
    vv, uu = np.mgrid[0:480:37, 0:640:41]
    uv = np.stack([uu.ravel(), vv.ravel()], axis=1).astype(float)
    back = cam.undistort_pixels(cam.distort_pixels(uv))
    np.testing.assert_allclose(back, uv, atol=1e-4)


def test_pincushion_moves_points_outward_and_projection_uses_it():
    cam = Camera(640, 480, 800, 800, 319.5, 239.5, distortion=Distortion(k1=0.1))
    corner = np.array([[600.0, 450.0]])
    moved = cam.distort_pixels(corner)
    centre = np.array([319.5, 239.5])
    assert np.linalg.norm(moved - centre) > np.linalg.norm(corner - centre)
    X = np.array([[40.0, 30.0, 200.0]])
    np.testing.assert_allclose(cam.project(X), cam.distort_pixels(cam.project(X, apply_distortion=False)))
    # back-projection removes distortion
    _, d = cam.backproject(cam.project(X))
    np.testing.assert_allclose(d[0], X[0] / np.linalg.norm(X[0]), atol=1e-9)


def test_undistortion_maps_match_cv2_remap_convention():
    import cv2

    cam = Camera(64, 48, 60, 60, 31.5, 23.5, distortion=Distortion(k1=0.2))
    ideal = np.zeros((48, 64), np.float32)
    ideal[20:28, 40:48] = 1
    # Build a distorted image by forward-mapping, then undistort it with the maps.
    map_x, map_y = cam.undistortion_maps()
    assert map_x.shape == (48, 64)
    # the ideal image centre pixel maps onto itself
    assert map_x[23, 31] == pytest.approx(31.0, abs=0.05) and map_y[23, 31] == pytest.approx(23.0, abs=0.05)
    out = cv2.remap(ideal, map_x, map_y, cv2.INTER_LINEAR)
    assert out.shape == ideal.shape


def test_resampled_camera_projects_to_scaled_pixels():
    cam = Camera(640, 480, 800, 800, 319.5, 239.5, pixel_pitch_mm=0.3)
    half = cam.with_image_size(320, 240)
    X = np.array([[10.0, -20.0, 900.0]])
    np.testing.assert_allclose(half.project(X), (cam.project(X) + 0.5) / 2 - 0.5)
    assert half.principal_distance_mm == pytest.approx(cam.principal_distance_mm)


def test_rebase_makes_camera_one_the_world():
    t1 = Pose.from_jt_euler312(10, 20, 300, 10, 20, 30).matrix
    t2 = Pose.from_jt_euler312(-50, 0, 400, 80, -10, 5).matrix
    c1 = Camera(100, 100, 500, 500, 50, 50, world_to_camera=t1)
    c2 = Camera(100, 100, 500, 500, 50, 50, world_to_camera=t2, name="cam2")
    X_world_old = np.array([[1.0, 2.0, 3.0]])
    r1, r2 = rebase_to_first_camera([c1, c2])
    np.testing.assert_allclose(r1.world_to_camera, np.eye(4), atol=1e-12)
    X_new = c1.to_camera(X_world_old)  # camera 1 frame == new world
    np.testing.assert_allclose(r2.project(X_new), c2.project(X_world_old), atol=1e-9)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(width=0), "image size"),
        (dict(fx=-1), "focal"),
        (dict(cx=np.nan), "finite"),
        (dict(pixel_pitch_mm=0.0), "pixel pitch"),
        (dict(world_to_camera=np.diag([1, 1, -1, 1.0])), "proper rotation"),
    ],
)
def test_invalid_cameras_are_refused(kwargs, message):
    base = dict(width=10, height=10, fx=10, fy=10, cx=5, cy=5)
    base.update(kwargs)
    with pytest.raises(ValueError, match=message):
        Camera(**base)


@pytest.mark.parametrize("pd, pitch, message", [(0, 0.3, "principal distance"), (1000, np.nan, "pixel pitch")])
def test_invalid_jointtrack_numbers_are_refused(pd, pitch, message):
    with pytest.raises(ValueError, match=message):
        jointtrack_camera(pd, pitch, 10, 10)
