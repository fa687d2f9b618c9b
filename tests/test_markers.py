"""Marker-based registration: Horn, triangulation, RSA vs Zhang's one-step projection, identification."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from recon.beads import TooFewBeadsError, detect_beads
from recon.markers import (
    DegenerateMarkersError, MarkerError, horn, identify_markers, one_step, rsa, triangulate,
)
from recon.pose import Pose
from recon.synth import SynthSettings
from recon.synth_markers import bead_image, place_beads

from _marker_helpers import cameras, femur_bone


@settings(max_examples=60, deadline=None)
@given(rot=st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3),
       t=st.lists(st.floats(-500, 500), min_size=3, max_size=3), s=st.floats(0.8, 1.25), with_scale=st.booleans())
def test_horn_recovers_random_rigid_transforms(rot, t, s, with_scale):
    model = np.random.default_rng(0).uniform(-40, 40, (6, 3))
    truth = Pose.from_rotvec(rot, t)
    scale = s if with_scale else 1.0
    world = scale * (model @ truth.rotation.T) + truth.translation_mm
    est, s_est = horn(model, world, scale=with_scale)
    assert est.allclose(truth, atol_mm=1e-6, atol_deg=1e-6)
    assert s_est == pytest.approx(scale, rel=1e-9)


def test_degenerate_and_too_few_beads():
    line = np.outer(np.arange(5.0), [1.0, 2.0, 3.0])
    with pytest.raises(DegenerateMarkersError, match="one line"):
        horn(line, line)
    with pytest.raises(TooFewBeadsError, match="at least 3"):
        horn(line[:2], line[:2])
    cams = cameras(2, distortion=None)
    with pytest.raises(MarkerError, match="two views"):
        rsa(np.eye(3) * 10, cams[:1], np.zeros((3, 1, 2)))


def _scene(seed=0, n=7, noise=0.3):
    rng = np.random.default_rng(seed)
    cams = cameras(2)
    model = rng.uniform(-30, 30, (n, 3))
    truth = Pose.from_rt(Rotation.from_euler("xyz", [20, -30, 50], degrees=True), [5.0, -10.0, 800.0])
    obs = np.stack([c.project(truth.apply(model)) + rng.normal(0, noise, (n, 2)) for c in cams], axis=1)
    return cams, model, truth, obs


def test_triangulation_is_exact_without_noise():
    cams, model, truth, _ = _scene()
    world = truth.apply(model)
    obs = np.stack([c.project(world) for c in cams], axis=1)
    X, miss = triangulate(cams, obs)
    assert np.allclose(X, world, atol=1e-6) and np.all(miss < 1e-6)


def test_one_step_is_at_least_as_good_as_rsa_and_its_precision_is_honest():
    rms_rsa, rms_one, params = [], [], []
    for seed in range(40):
        cams, model, truth, obs = _scene(seed)
        a, b = rsa(model, cams, obs), one_step(model, cams, obs)
        assert b.rms_px <= a.rms_px + 1e-9  # it minimises exactly this
        rms_rsa.append(a.rms_px)
        rms_one.append(b.rms_px)
        dt, dr = b.pose.distance(truth)
        assert dt < 0.3 and dr < 0.5
        params.append(b.parameters - np.concatenate([truth.apply(model.mean(0)[None])[0], [0, 0, 0]]))
    assert np.mean(rms_one) < np.mean(rms_rsa)
    # the covariance's standard deviations match the spread over epochs (within 40 %)
    spread = np.std(np.array(params), axis=0)
    predicted = np.array([b.std[k] for k in ("X_mm", "Y_mm", "Z_mm", "omega_deg", "phi_deg", "kappa_deg")])
    assert np.all(predicted < 1.6 * spread) and np.all(predicted > 0.6 * spread)


def test_three_sigma_rejection_drops_a_mismatched_bead():
    cams, model, truth, obs = _scene(5, n=8, noise=0.2)
    obs[3, 1] += [6.0, -5.0]
    fit = one_step(model, cams, obs)
    assert fit.rejected >= 1 and not fit.used[3, 1]
    assert fit.rms_px < 0.4
    assert fit.pose.distance(truth)[0] < 0.3


def test_single_view_one_step_is_weak_in_depth():
    cams, model, truth, obs = _scene(2)
    start = Pose.from_rt(truth.rotation, truth.translation_mm + [2.0, -2.0, 15.0])
    fit = one_step(model, cams[:1], obs[:, :1], initial=start)
    assert fit.pose.distance(truth)[1] < 2.0
    assert fit.std["Z_mm"] > 5 * max(fit.std["X_mm"], fit.std["Y_mm"])


def test_scale_factor_is_estimated():
    cams, model, truth, _ = _scene(3)
    c = model.mean(axis=0)
    scaled = c + 0.99 * (model - c)
    obs = np.stack([cam.project(truth.apply(scaled)) for cam in cams], axis=1)
    fit = one_step(model, cams, obs, with_scale=True)
    assert fit.scale == pytest.approx(0.99, abs=1e-6) and "scale" in fit.std
    assert fit.pose.allclose(truth, atol_mm=1e-6, atol_deg=1e-6)


def test_beaded_bone_images_register_by_markers():
    """Render a beaded femur-like bone in both views, detect, identify, register."""
    cams = cameras(2)
    bone = femur_bone()
    beads = place_beads(bone.outer, 7, seed=1, diameter_mm=2.0, region_mm=70.0, centre_mm=(0.0, 40.0, 0.0))
    truth = Pose.from_rt(Rotation.from_euler("xyz", [0, 15, 100], degrees=True), [60.0, -20.0, 800.0])
    world = beads.transformed(truth)
    detections = []
    for k, cam in enumerate(cams):
        img = bead_image(cam, world, SynthSettings(soft_tissue=None), bones=[(bone, truth)], rng=k).image
        det = detect_beads(img, expected_radius_px=2.0 * cam.fx / 800 / 2)
        detections.append(det.centres_px)
    obs, pose0 = identify_markers(beads.positions_mm, cams, detections)
    both = np.isfinite(obs[..., 0]).all(axis=1)
    assert both.sum() >= 5  # a bead is hidden in the second view (behind the shaft)
    base = rsa(beads.positions_mm, cams, obs)
    same = one_step(beads.positions_mm, cams, obs)
    assert same.rms_px <= base.rms_px + 1e-9
    # re-matched by projection: the beads seen in one view only join in
    fit = one_step(beads.positions_mm, cams, detections=detections, initial=pose0)
    assert fit.used.sum() > 2 * both.sum() and fit.rms_px < 0.5  # beads on bone edges measure 0.5-1 px off
    dt, dr = fit.pose.distance(truth)
    assert dt < 0.2 and dr < 0.3
