"""Bead detection: ellipse fits, sub-pixel centres on synthetic frames, enhancement, polarity, errors."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from recon.beads import (
    BeadDetectionError, BeadDetectionSettings, TooFewBeadsError, detect_beads, ellipse_residuals, fit_ellipse,
    fit_ellipses, fit_gaussian_blobs,
)

from _marker_helpers import BEAD_RADIUS_PX, grid_scene


def _ellipse_points(cx, cy, a, b, theta, n=40, noise=0.0, rng=None):
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    x = cx + a * np.cos(t) * np.cos(theta) - b * np.sin(t) * np.sin(theta)
    y = cy + a * np.cos(t) * np.sin(theta) + b * np.sin(t) * np.cos(theta)
    p = np.c_[x, y]
    if noise:
        p = p + (rng or np.random.default_rng(0)).normal(0, noise, p.shape)
    return p


@settings(max_examples=60, deadline=None)
@given(cx=st.floats(-500, 500), cy=st.floats(-500, 500), a=st.floats(1.5, 50), ratio=st.floats(0.3, 1.0),
       theta=st.floats(-3.1, 3.1))
def test_fit_ellipse_recovers_random_ellipses(cx, cy, a, ratio, theta):
    b = a * ratio
    e = fit_ellipse(_ellipse_points(cx, cy, a, b, theta))
    assert e is not None
    assert np.allclose(e.centre, (cx, cy), atol=1e-6 * (1 + a))
    assert e.a == pytest.approx(a, rel=1e-6) and e.b == pytest.approx(b, rel=1e-6)
    if ratio < 0.95:  # the axis direction is defined mod pi
        d = (math.degrees(e.angle_rad - theta) + 90.0) % 180.0 - 90.0
        assert abs(d) < 1e-4
    assert np.max(ellipse_residuals(e, _ellipse_points(cx, cy, a, b, theta))) < 1e-6 * (1 + a)


def test_fit_ellipses_batched_matches_single_and_rejects_lines():
    rng = np.random.default_rng(1)
    sets = [_ellipse_points(10, 20, 5, 3, 0.4, noise=0.05, rng=rng), _ellipse_points(-3, 7, 2, 2, 0.0, n=12),
            np.c_[np.arange(10.0), 2 * np.arange(10.0)], np.zeros((3, 2))]
    bounds = np.cumsum([0] + [len(s) for s in sets])
    batch = fit_ellipses(np.concatenate(sets), bounds)
    for s, e in zip(sets[:2], batch[:2]):
        single = fit_ellipse(s)
        assert np.allclose(e.centre, single.centre) and e.a == pytest.approx(single.a)
    assert batch[2] is None and batch[3] is None  # collinear, too few


def test_gaussian_blob_fit_is_subpixel():
    yy, xx = np.mgrid[0:40, 0:40]
    rng = np.random.default_rng(0)
    centres = np.array([[12.3, 15.7], [27.6, 24.2]])
    img = np.full((40, 40), 180.0) + 0.3 * xx
    for c in centres:
        img -= 90 * np.exp(-((xx - c[0]) ** 2 + (yy - c[1]) ** 2) / (2 * 1.4 ** 2))
    img += rng.normal(0, 1.0, img.shape)
    ctr, amp, sig, _, ok = fit_gaussian_blobs(img, np.round(centres), 1.0)
    assert ok.all()
    assert np.max(np.linalg.norm(ctr - centres, axis=1)) < 0.05
    assert np.allclose(sig, 1.4, atol=0.1) and np.allclose(amp, 90, rtol=0.1)


def _score(det, truth):
    dist, _ = cKDTree(det.centres_px).query(truth)
    back, _ = cKDTree(truth).query(det.centres_px)
    found = dist < 1.5
    return dist[found], int((~found).sum()), int((back >= 1.5).sum())


@pytest.mark.parametrize("with_bone", [False, True])
def test_grid_beads_found_with_subpixel_centres_at_default_noise(with_bone):
    scene = grid_scene(with_bone)
    det = detect_beads(scene.image, expected_radius_px=BEAD_RADIUS_PX)
    err, missed, extra = _score(det, scene.truth_px)
    assert missed == 0, det.summary()
    assert extra <= 1, det.summary()
    assert np.median(err) <= 0.1  # the target; measured ~0.025 px
    assert np.percentile(err, 90) <= 0.15


def test_edge_only_centres_are_also_subpixel():
    scene = grid_scene(False)
    det = detect_beads(scene.image, BeadDetectionSettings.for_radius(BEAD_RADIUS_PX, refine="ellipse"))
    err, missed, _ = _score(det, scene.truth_px)
    assert missed == 0 and np.median(err) <= 0.1


def test_contrast_enhancement_finds_beads_in_dark_regions():
    """Beads seen through thick bone: a dark, low-contrast region where plain Canny finds no ring."""
    rng = np.random.default_rng(3)
    yy, xx = np.mgrid[0:120, 0:200]
    img = np.where(xx < 100, 200.0, 22.0)
    truth = np.array([[30.2, 40.6], [60.7, 80.3], [140.4, 40.2], [170.6, 80.8], [150.1, 100.4]])
    for k, c in enumerate(truth):
        depth = 60.0 if c[0] < 100 else 12.0
        img = img - depth * np.exp(-((xx - c[0]) ** 2 + (yy - c[1]) ** 2) / (2 * 1.5 ** 2))
    img = np.clip(img + rng.normal(0, 0.6, img.shape), 0, 255).astype(np.uint8)
    plain = detect_beads(img, BeadDetectionSettings.for_radius(2.5, enhance=False, blob_pass=False))
    full = detect_beads(img, BeadDetectionSettings.for_radius(2.5, blob_pass=False))
    _, missed_plain, _ = _score(plain, truth)
    err, missed_full, extra = _score(full, truth)
    assert missed_plain >= 2  # the dark-side beads have too little gradient for plain Canny
    assert missed_full == 0 and extra == 0
    assert "enhanced" in set(full.source)
    assert np.max(err) < 0.2


def test_polarity_rejects_bright_blobs():
    yy, xx = np.mgrid[0:60, 0:60]
    img = 60 + 120 * np.exp(-((xx - 30.3) ** 2 + (yy - 29.6) ** 2) / (2 * 1.5 ** 2))
    img = img.astype(np.uint8)
    assert len(detect_beads(img, expected_radius_px=2.5)) == 0
    bright = detect_beads(img, BeadDetectionSettings.for_radius(2.5, polarity="bright"))
    assert len(bright) == 1 and np.allclose(bright.centres_px[0], (30.3, 29.6), atol=0.1)


def test_too_few_beads_and_bad_input_are_clear_errors():
    img = np.full((64, 64), 200, np.uint8)
    det = detect_beads(img)
    assert len(det) == 0
    with pytest.raises(TooFewBeadsError, match=r"found 0 bead\(s\), need at least 6"):
        det.require(6, "grid.png")
    with pytest.raises(BeadDetectionError, match="2-D image"):
        detect_beads(np.zeros((4, 4)))
    with pytest.raises(BeadDetectionError, match="low <= high"):
        BeadDetectionSettings(low=50, high=10)
    with pytest.raises(BeadDetectionError, match="refine"):
        BeadDetectionSettings(refine="magic")
