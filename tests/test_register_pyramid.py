"""The coarse-to-fine image pyramid of register_frame: pooled edge evidence at half / quarter
resolution, the level cameras' geometry, and registration through it."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from recon.camera import Camera
from recon.costs import FrameEvidence, evidence_level, frame_evidence, model_centre
from recon.features import pool_edges, pyramid_points
from recon.pose import Pose, pose_distance
from recon.progress import ProgressLog
from recon.register import RegistrationOptions, pyramid_level, register_frame
from test_register import TRUE_POSE, _camera, _object, _perturb, _px_err, _xray


def _odd_camera() -> Camera:
    # odd sizes: the level images drop the last row / column that does not fill a block
    return Camera(width=403, height=361, fx=2600.0, fy=2610.0, cx=207.3, cy=176.9, skew=0.4, name="odd")


def frame_evidence_free(edges, cam):
    return FrameEvidence.from_edges(edges, cam)


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 3), st.floats(-60, 60), st.floats(-60, 60), st.floats(700, 900))
def test_a_point_projects_at_level_k_where_its_level_0_projection_maps(level, x, y, z):
    cam = _odd_camera()
    edges = np.zeros((cam.height, cam.width), bool)
    edges[100:300, 150] = True
    coarse = evidence_level(frame_evidence_free(edges, cam), level)
    f = 2 ** level
    assert (coarse.camera.width, coarse.camera.height) == (cam.width // f, cam.height // f)
    assert coarse.shape == (cam.height // f, cam.width // f)
    point = np.array([[x, y, z]])
    u0 = cam.project(point)
    uk = coarse.camera.project(point)
    # "area" pyramid, pixel centres at integers: u_k = (u_0 + 0.5) / 2^k - 0.5
    assert np.allclose(uk, (u0 + 0.5) / f - 0.5, atol=1e-9)
    assert np.allclose(uk, pyramid_points(u0, 0, level, method="area"), atol=1e-9)
    assert coarse.camera.source_position_mm == pytest.approx(cam.source_position_mm)


def test_pooled_edges_keep_their_subpixel_position_and_normal():
    cam = Camera(width=400, height=360, fx=2600.0, fy=2600.0, cx=199.5, cy=179.5)
    # a vertical dark-to-bright step whose steepest gradient lies at column 120.3
    cols = np.arange(cam.width, dtype=np.float32)
    img = np.tile(40.0 + 80.0 * (1.0 + np.tanh((cols - 120.3) / 1.6)), (cam.height, 1)).astype(np.float32)
    ev = frame_evidence(np.clip(img, 0, 255).astype(np.uint8), cam, mask_collimation=False, border_px=0)
    rows = np.nonzero(ev.edges[:, 119:123].any(axis=1))[0]
    assert len(rows) > 300
    for level in (1, 2):
        coarse = evidence_level(ev, level)
        f = 2 ** level
        near = np.abs(coarse.edge_subpixel_px[:, 0] - ((120.3 + 0.5) / f - 0.5)) < 0.35 / f + 0.1
        assert near.mean() > 0.95
        assert np.allclose(coarse.edge_normals[near], [1.0, 0.0], atol=0.05)
        assert coarse.has_subpixel and coarse.n_edge_pixels == len(coarse.edge_subpixel_px)
        # distances are in the level's pixels
        assert coarse.distance_map(5.0)[100 // f, 60 // f] == pytest.approx(5.0)
    assert evidence_level(ev, 1) is evidence_level(ev, 1)  # cached
    assert evidence_level(ev, 0) is ev


def test_pool_edges_any_block_and_majority_ignore():
    e = np.zeros((9, 10), bool)
    e[2, 4] = e[3, 5] = True  # one block at level 1
    e[8, 9] = True  # in the dropped last row
    ignore = np.zeros((9, 10), bool)
    ignore[0:2, 0:2] = True  # a whole block
    ignore[0, 2] = True  # one pixel of four: not ignored
    sub = np.array([[4.2, 2.0], [5.0, 3.1], [9.0, 8.0]])
    normals = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 0.0]])
    pooled, s, n, ig = pool_edges(e, 1, subpixel_px=sub, normals=normals, ignore_mask=ignore)
    assert pooled.shape == (4, 5) and np.argwhere(pooled).tolist() == [[1, 2]]
    assert s.tolist() == [[pytest.approx((4.6 + 0.5) / 2 - 0.5), pytest.approx((2.55 + 0.5) / 2 - 0.5)]]
    assert np.allclose(n, [[np.sqrt(0.5), np.sqrt(0.5)]])
    assert ig[0, 0] and not ig[0, 1] and ig.sum() == 1
    with pytest.raises(ValueError, match="too small"):
        pool_edges(e, 4)


def test_pyramid_levels_of_the_truncation_schedule():
    assert [pyramid_level(t, 5.0, 2) for t in (20.0, 10.0, 5.0)] == [2, 1, 0]
    assert [pyramid_level(t, 5.0, 1) for t in (20.0, 10.0, 5.0)] == [1, 1, 0]
    assert [pyramid_level(t, 5.0, 0) for t in (60.0, 20.0, 10.0, 5.0)] == [0, 0, 0, 0]
    assert [pyramid_level(t, 5.0, 3) for t in (60.0, 20.0, 10.0, 5.0)] == [3, 2, 1, 0]
    assert pyramid_level(60.0, 5.0, 3, width_px=300) == 2  # never narrower than 64 px
    with pytest.raises(ValueError, match="pyramid_levels"):
        RegistrationOptions(pyramid_levels=-1)


@pytest.mark.parametrize("method", ["lm", "cubic"])
def test_registration_through_the_pyramid(method):
    block = _object()
    cam = _camera()
    ev = frame_evidence(_xray([(block, TRUE_POSE)], cam), cam, mask_collimation=False)
    c = model_centre(block)
    init = _perturb(TRUE_POSE, np.random.default_rng(5), mm=(3, 3, 20), deg=4.0)
    log = ProgressLog()
    res = register_frame(block, ev, init, callback=log, options=RegistrationOptions(
        method=method, edge_offset_px=0.0, starts="single", pyramid_levels=2))
    assert _px_err(cam, res.pose, TRUE_POSE, c) < 0.3
    assert pose_distance(res.pose, TRUE_POSE)[1] < 0.4
    assert res.converged and not res.flagged
    # the coarse stages ran (at quarter and half resolution), the result is the full-resolution cost
    stages = {p.stage for p in log.reports}
    assert any("trunc 20px" in s for s in stages) and evidence_level(ev, 2).camera.width == 100
    assert res.inlier_fraction[f"{block.name}/{cam.name}"] > 0.9
    assert isinstance(res.pose, Pose)
