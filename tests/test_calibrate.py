"""Camera calibration: DLT recovers random cameras, single-plane and biplane calibration from cube images."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from recon.beads import TooFewBeadsError, detect_beads
from recon.calibrate import (
    DegenerateGeometryError, calibrate_biplane, calibrate_camera, calibrate_planar, decompose_projection, dlt,
    match_object,
)
from recon.camera import Camera

from recon.distortion import fit_grid_distortion
from recon.markers import triangulate

from _marker_helpers import BEAD_RADIUS_PX, nominal_camera, rig_scene


def _random_camera(seed_values):
    f, ar, cx, cy, rx, ry, rz, tz = seed_values
    R = Rotation.from_euler("xyz", [rx, ry, rz], degrees=True).as_matrix()
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = R, [0.0, 0.0, tz]
    return Camera(800, 600, f, f * ar, cx, cy, world_to_camera=m)


@settings(max_examples=40, deadline=None)
@given(st.tuples(st.floats(500, 5000), st.floats(0.9, 1.1), st.floats(300, 500), st.floats(200, 400),
                 st.floats(-30, 30), st.floats(-30, 30), st.floats(-180, 180), st.floats(300, 2000)))
def test_dlt_recovers_a_random_camera(params):
    cam = _random_camera(params)
    X = np.random.default_rng(0).uniform(-50, 50, (20, 3))
    est = decompose_projection(dlt(X, cam.project(X)), cam.width, cam.height)
    assert np.allclose(est.K, cam.K, rtol=1e-5, atol=1e-4)
    assert np.allclose(est.world_to_camera, cam.world_to_camera, atol=1e-6 * (1 + params[-1]))


def test_degenerate_objects_are_refused_with_what_was_found():
    cam = _random_camera((2000, 1, 400, 300, 5, 5, 5, 800))
    plane = np.c_[np.random.default_rng(1).uniform(-50, 50, (20, 2)), np.zeros(20)]
    with pytest.raises(DegenerateGeometryError, match="all 20 beads lie in one plane"):
        dlt(plane, cam.project(plane))
    line = np.outer(np.linspace(-1, 1, 12), [10.0, 20.0, 5.0])
    with pytest.raises(DegenerateGeometryError, match="one line"):
        calibrate_camera(line, cam.project(line), (800, 600))
    with pytest.raises(TooFewBeadsError, match="at least 6"):
        dlt(line[:5], cam.project(line[:5]))


def test_single_plane_calibration_with_noise():
    cam = _random_camera((2500, 1.0, 400, 300, 10, -5, 30, 900))
    rng = np.random.default_rng(2)
    X = rng.uniform(-40, 40, (40, 3))
    x = cam.project(X) + rng.normal(0, 0.1, (40, 2))
    x[7] += [4.0, -3.0]  # one mismeasured bead
    cal = calibrate_camera(X, x, (800, 600), square_pixels=True)
    assert not cal.inliers[7] and cal.inliers.sum() >= 38
    assert cal.rms_px == pytest.approx(0.1 * np.sqrt(2), rel=0.35)
    # an 80 mm object at 900 mm: focal length and distance trade off (weak perspective); the
    # reported standard deviation says how well it is determined
    assert abs(cal.camera.fx - 2500) < 4 * cal.std["f"] and cal.camera.fx == pytest.approx(2500, rel=0.03)
    assert abs(cal.camera.cx - 400) < 4 * cal.std["cx"]
    assert np.linalg.norm(cal.camera.source_position_mm - cam.source_position_mm) < 40.0
    assert len(cal.std["rotation_deg"]) == 3


def test_planar_calibration_from_three_orientations():
    cam = Camera(640, 480, 2000.0, 2000.0, 321.0, 238.0)
    i, j = np.mgrid[0:8, 0:10]
    plate = np.stack([j.ravel() * 10.0, i.ravel() * 10.0], axis=1) - [45, 35]
    planes, images = [], []
    for k, angles in enumerate([(20, 0, 0), (0, 25, 10), (-15, -20, 0)]):
        R = Rotation.from_euler("xyz", angles, degrees=True).as_matrix()
        world = np.c_[plate, np.zeros(len(plate))] @ R.T + [0, 0, 700.0 + 30 * k]
        planes.append(plate)
        images.append(cam.project(world) + np.random.default_rng(k).normal(0, 0.05, (len(plate), 2)))
    est, rms = calibrate_planar(planes, images, (640, 480))
    assert rms < 0.15
    assert est.fx == pytest.approx(2000, rel=0.01) and est.cx == pytest.approx(321, abs=5)
    with pytest.raises(TooFewBeadsError, match="at least 3 views"):
        calibrate_planar(planes[:2], images[:2], (640, 480))


def test_biplane_calibration_from_a_rendered_cube():
    """Grid exposures correct each camera's pincushion; the cube, identified from a nominal rig 2 deg,
    15 mm and 3 % off, calibrates both cameras."""
    scene = rig_scene()
    obs, warps = [], []
    for cam, grid, image in zip(scene.cameras, scene.grid_images, scene.cube_images):
        warp = fit_grid_distortion([detect_beads(grid, expected_radius_px=BEAD_RADIUS_PX)],
                                   image_size=cam.image_size).warp
        det = detect_beads(image, expected_radius_px=BEAD_RADIUS_PX).require(20, cam.name)
        ideal = warp.undistort_points(det.centres_px)
        match = match_object(scene.points_object, ideal, nominal_camera(cam, scene.object_to_world))
        assert len(match) == len(scene.points_object)
        obs.append((match.object_index, ideal[match.detection_index]))
        warps.append(warp)
    bc = calibrate_biplane(scene.points_object, obs, [c.image_size for c in scene.cameras], square_pixels=True)
    assert max(bc.rms_px) < 0.1
    assert np.allclose(bc.cameras[0].world_to_camera, np.eye(4))
    # the calibrated rig reconstructs points through the cube's volume (observed by the true,
    # distorted cameras; undistorted by the warps) to a tenth of a millimetre
    true_to_cal = bc.object_to_world @ np.linalg.inv(scene.object_to_world)
    pts = np.array([0.0, 0.0, 800.0]) + np.random.default_rng(1).uniform(-50, 50, (100, 3))
    rays = np.stack([w.undistort_points(c.project(pts)) for w, c in zip(warps, scene.cameras)], axis=1)
    rec, _ = triangulate(bc.cameras, rays)
    expect = pts @ true_to_cal[:3, :3].T + true_to_cal[:3, 3]
    assert np.sqrt(np.mean(np.sum((rec - expect) ** 2, axis=1))) < 0.2
    # (the warp's ideal frame is a pinhole frame up to a homography, so the calibrated camera 1 may be
    # turned by a few tenths of a degree against the true one: the cube sits within mm of its place)
    assert np.allclose(bc.object_to_world[:3, 3], scene.object_to_world[:3, 3], atol=10.0)
    refined = calibrate_biplane(scene.points_object, obs, [c.image_size for c in scene.cameras], refine_points=True)
    assert refined.point_corrections_mm.shape == scene.points_object.shape
    assert np.abs(refined.point_corrections_mm).max() < 0.2
