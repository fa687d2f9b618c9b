"""Distortion correction from a bead grid: homographies, lattice matching, warps, Brown-Conrady fits, errors."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from recon.beads import TooFewBeadsError, detect_beads
from recon.camera import Camera, Distortion
from recon.distortion import (
    DegenerateGridError, GridMismatchError, GridSpec, apply_homography, fit_brown_conrady, fit_grid_distortion,
    fit_homography, fit_warp, match_grid, undistort_image, warp_error_px,
)

from _marker_helpers import BEAD_RADIUS_PX, PINCUSHION, grid_scene


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-0.3, 0.3), min_size=8, max_size=8))
def test_fit_homography_recovers_random_homographies(h8):
    h = np.eye(3) + np.array(h8 + [0.0]).reshape(3, 3) * np.array([[1, 1, 100], [1, 1, 100], [1e-3, 1e-3, 0]])
    if abs(np.linalg.det(h)) < 0.1:
        return
    src = np.random.default_rng(0).uniform(-200, 200, (30, 2))
    dst = apply_homography(h, src)
    if not np.all(np.isfinite(dst)) or np.abs(dst).max() > 1e5:
        return
    est = fit_homography(src, dst)
    assert np.allclose(apply_homography(est, src), dst, atol=1e-6 * (1 + np.abs(dst).max()))


def _camera(distortion):
    return Camera(640, 480, 2500.0, 2500.0, 319.5, 239.5, distortion=distortion)


@settings(max_examples=25, deadline=None)
@given(k1=st.floats(-0.8, 2.0), p1=st.floats(-0.002, 0.002), p2=st.floats(-0.002, 0.002),
       method=st.sampled_from(["polynomial", "lwm", "tps"]))
def test_warp_fit_and_undo_round_trip(k1, p1, p2, method):
    """A warp fitted to (observed -> ideal) pairs of a Brown camera undoes its distortion, and its
    inverse re-applies it, over the whole frame."""
    cam = _camera(Distortion(k1=k1, p1=p1, p2=p2))
    gx, gy = np.meshgrid(np.linspace(10, 629, 16), np.linspace(10, 469, 12))
    observed = np.stack([gx.ravel(), gy.ravel()], axis=1)
    warp = fit_warp(observed, cam.undistort_pixels(observed), cam.image_size, method)
    err = warp_error_px(warp.undistort_points, cam)
    assert err["rms_px"] < 0.02, err
    p = np.random.default_rng(1).uniform([5, 5], [634, 474], (200, 2))
    assert np.max(np.linalg.norm(warp.distort_points(warp.undistort_points(p)) - p, axis=1)) < 0.05
    assert np.max(np.linalg.norm(warp.undistort_points(p) - cam.undistort_pixels(p), axis=1)) < 0.05


def _lattice_points(rows=9, cols=12, missing=0.0, extra=0, seed=0):
    cam = _camera(PINCUSHION)
    i, j = np.mgrid[0:rows, 0:cols]
    plane = np.stack([(j.ravel() - cols / 2) * 15.0, (i.ravel() - rows / 2) * 15.0, np.full(i.size, 960.0)], axis=1)
    uv = cam.project(plane)
    rng = np.random.default_rng(seed)
    keep = rng.random(len(uv)) >= missing
    lattice = np.stack([i.ravel(), j.ravel()], axis=1)[keep]
    pts = uv[keep] + rng.normal(0, 0.03, (keep.sum(), 2))
    if extra:
        pts = np.vstack([pts, rng.uniform([0, 0], [639, 479], (extra, 2))])
    return pts, lattice, cam


def test_match_grid_is_robust_to_missing_and_spurious_beads():
    pts, lattice, _ = _lattice_points(missing=0.2, extra=6, seed=4)
    m = match_grid(pts, GridSpec(20, 20, 15.0), image_size=(640, 480))
    n_true = len(lattice)
    assert len(m) >= n_true - 2
    assert all(k >= n_true for k in m.unmatched) or len(m.unmatched) >= 5
    # the lattice found equals the truth up to a shift
    truth = lattice[m.detection_index[m.detection_index < n_true]]
    found = m.lattice[m.detection_index < n_true]
    assert np.all(found - truth == (found - truth)[0])


def test_grid_errors_say_what_was_found():
    pts, _, _ = _lattice_points()
    with pytest.raises(GridMismatchError, match=r"found a 9 x 12 lattice .* larger than the 5 x 5 grid"):
        match_grid(pts, GridSpec(5, 5, 15.0), image_size=(640, 480))
    with pytest.raises(TooFewBeadsError, match="found 4 bead"):
        match_grid(pts[:4], image_size=(640, 480))
    line = np.c_[np.linspace(10, 600, 20), np.linspace(20, 400, 20)]
    with pytest.raises(DegenerateGridError, match="one line"):
        match_grid(line, image_size=(640, 480))
    scatter = np.random.default_rng(2).uniform([0, 0], [639, 479], (60, 2))
    with pytest.raises(GridMismatchError):
        match_grid(scatter, image_size=(640, 480))
    with pytest.raises(GridMismatchError, match="at least 2 x 2"):
        GridSpec(1, 8, 10.0)


def test_grid_image_distortion_is_corrected_to_below_a_tenth_of_a_pixel():
    scene = grid_scene(True)
    det = detect_beads(scene.image, expected_radius_px=BEAD_RADIUS_PX)
    pinhole = scene.camera.with_distortion(None)
    for method in ("polynomial", "lwm", "tps"):
        cal = fit_grid_distortion([det], GridSpec(40, 40, 15.0), image_size=scene.camera.image_size,
                                  camera=pinhole, method=method)
        err = warp_error_px(cal.warp.undistort_points, scene.camera)
        assert err["uncorrected_max_px"] > 3.0  # realistic pincushion
        assert err["rms_px"] <= 0.1, (method, err)
        assert cal.per_image[0]["beads_matched"] == len(scene.truth_px)
    brown = cal.apply_to(pinhole)
    assert brown.distortion.k1 == pytest.approx(PINCUSHION.k1, rel=0.05)
    assert warp_error_px(brown.undistort_pixels, scene.camera)["rms_px"] < 0.05


@dataclass(frozen=True)
class _SDistortion(Distortion):
    """Image-intensifier S-distortion (the earth's field twists the image by an angle growing with
    the radius): not a Brown-Conrady model."""

    twist: float = 0.0

    @property
    def is_identity(self) -> bool:
        return self.twist == 0 and super().is_identity

    def distort_normalised(self, xy):
        xy = super().distort_normalised(xy)
        r2 = np.sum(xy * xy, axis=-1)
        a = self.twist * r2
        c, s = np.cos(a), np.sin(a)
        return np.stack([c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]], axis=-1)


def test_non_parametric_warp_corrects_s_distortion_the_brown_model_cannot():
    cam = _camera(_SDistortion(k1=0.8, twist=4.0))
    i, j = np.mgrid[-6:7, -8:9]
    plane = np.stack([j.ravel() * 15.0, i.ravel() * 15.0, np.full(i.size, 960.0)], axis=1)
    obs = cam.project(plane) + np.random.default_rng(0).normal(0, 0.03, (i.size, 2))
    cal = fit_grid_distortion([obs], image_size=cam.image_size, camera=cam.with_distortion(None))
    assert warp_error_px(cal.warp.undistort_points, cam)["rms_px"] < 0.1
    brown = cal.apply_to(cam.with_distortion(None))
    assert warp_error_px(brown.undistort_pixels, cam)["rms_px"] > 0.2


def test_brown_conrady_fit_from_the_lattice():
    pts, lattice, cam = _lattice_points()
    dist, h, rms = fit_brown_conrady(lattice[:, ::-1] * 15.0, pts, cam.with_distortion(None))
    assert rms < 0.06
    assert dist.k1 == pytest.approx(PINCUSHION.k1, rel=0.1)
    with pytest.raises(TooFewBeadsError):
        fit_brown_conrady(lattice[:4], pts[:4], cam)


def test_undistort_image_moves_content_to_the_ideal_position():
    cam = _camera(PINCUSHION)
    yy, xx = np.mgrid[0:480, 0:640].astype(float)
    ideal_spot = np.array([600.0, 440.0])
    observed_spot = cam.distort_pixels(ideal_spot[None])[0]
    img = np.exp(-((xx - observed_spot[0]) ** 2 + (yy - observed_spot[1]) ** 2) / 8.0).astype(np.float32)
    gx, gy = np.meshgrid(np.linspace(5, 634, 14), np.linspace(5, 474, 11))
    o = np.stack([gx.ravel(), gy.ravel()], axis=1)
    warp = fit_warp(o, cam.undistort_pixels(o), cam.image_size)
    out = warp.undistort_image(img)
    c = np.array([(out * xx).sum(), (out * yy).sum()]) / out.sum()
    assert np.linalg.norm(c - ideal_spot) < 0.1
    out2 = undistort_image(img, cam)
    c2 = np.array([(out2 * xx).sum(), (out2 * yy).sum()]) / out2.sum()
    assert np.linalg.norm(c2 - ideal_spot) < 0.1
    with pytest.raises(ValueError, match="640x480"):
        warp.undistort_image(np.zeros((10, 10), np.float32))
