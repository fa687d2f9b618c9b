"""recon.reconstruct: the single-plane size from the seeds, scaled starts and the shape-frame subsample (issue 4)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from recon.pose import Pose
from recon.reconstruct import (
    ReconstructionOptions, pca_shape_model, scaled_start, shape_from_scale, source_scale, subsample_frames,
)
from recon.ssm import PCAModel
from sessions.reconstruct_cmd import seed_frames


def _scaling_model(seed=0, n=30):
    """A PCA whose span holds every isotropic scaling of its mean (subjects = scaled copies + one other mode)."""
    rng = np.random.default_rng(seed)
    base = rng.normal(size=(n, 3)) * 25 + [0.0, -150.0, 0.0]
    other = rng.normal(size=(n, 3)) * 2
    shapes = np.stack([base * (1 + a) + b * other for a, b in rng.normal(size=(12, 2)) * [0.1, 1.0]])
    pca = PCAModel.fit(shapes, n_components=2)
    return pca_shape_model(pca, np.array([[0, 1, 2]]), name="bone")


@settings(max_examples=30, deadline=None)
@given(st.floats(0.7, 1.3), st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1), st.floats(-80, 80),
       st.floats(-80, 80), st.floats(700, 1100))
def test_a_scaled_start_is_the_scene_scaled_about_the_source(scale, rx, ry, rz, x, y, depth):
    model = _scaling_model()
    pose = Pose.from_rt(Rotation.from_rotvec([rx, ry, rz]).as_matrix(), np.array([x, y, depth]))
    z0, moved = scaled_start(model, {0: pose}, scale)
    mean = model.vertices(np.zeros(model.n_params))
    expected = scale * pose.apply(mean)  # every point scaled about the camera origin (the X-ray source)
    got = moved[0].apply(model.vertices(z0))
    assert np.max(np.linalg.norm(got - expected, axis=1)) < 1e-6 * depth
    # one view sees no difference: the projections (x/z, y/z) are the same
    np.testing.assert_allclose(got[:, :2] / got[:, 2:], expected[:, :2] / expected[:, 2:], atol=1e-9)
    # and the size is what the seeds say: the analyst's pose at `scale` times the distance
    analyst = Pose.from_rt(pose.rotation, scale * pose.translation_mm)
    assert source_scale([analyst], [pose]) == pytest.approx(scale, rel=1e-9)


@settings(max_examples=20, deadline=None)
@given(st.floats(0.7, 1.3), st.floats(-0.5, 0.5))
def test_shape_from_scale_from_another_shape_scales_that_shape(scale, z1):
    model = _scaling_model(seed=1)
    zb = np.array([0.3, z1])
    z, offset = shape_from_scale(model, scale, centre=np.zeros(3), z_base=zb)
    np.testing.assert_allclose(model.vertices(z) + offset, scale * model.vertices(zb), atol=1e-6)


def test_source_scale_is_the_median_and_needs_poses():
    p = Pose.from_rt(np.eye(3), np.array([0.0, 0.0, 1000.0]))
    analysts = [Pose.from_rt(np.eye(3), np.array([0.0, 0.0, d])) for d in (800.0, 810.0, 2000.0)]
    assert source_scale(analysts, [p, p, p]) == pytest.approx(0.81)
    with pytest.raises(ValueError, match="at least one"):
        source_scale([], [])


@given(st.lists(st.integers(0, 500), min_size=1, max_size=80, unique=True), st.integers(0, 40))
def test_subsample_frames_keeps_the_ends_and_at_most_the_count(frames, most):
    if most == 1:
        most = 2
    out = subsample_frames(frames, most)
    s = sorted(frames)
    assert out == sorted(set(out)) and set(out) <= set(s)
    if most == 0 or len(s) <= most:
        assert out == s
    else:
        assert len(out) <= most and out[0] == s[0] and out[-1] == s[-1]


def test_max_shape_frames_is_checked():
    with pytest.raises(ValueError, match="max_shape_frames"):
        ReconstructionOptions(max_shape_frames=1)
    with pytest.raises(ValueError, match="max_shape_frames"):
        ReconstructionOptions(max_shape_frames=-3)


@given(st.integers(1, 300), st.integers(1, 12))
def test_seed_frames_are_evenly_spaced_with_both_ends(n, k):
    out = seed_frames(n, k)
    assert out[0] == 0 and out[-1] == n - 1 and len(out) == min(k, n) or (k == 1 and out == [0])
    assert out == sorted(set(out)) and all(0 <= f < n for f in out)
    with pytest.raises(ValueError, match="--seeds"):
        seed_frames(n, 0)
