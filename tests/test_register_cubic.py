"""register_frame(method="cubic"): Fregly's univariate cubic-fit search on synthetic frames,
compared with Levenberg-Marquardt from the same perturbed starts."""

from __future__ import annotations

import numpy as np
import pytest

from recon.costs import frame_evidence, model_centre
from recon.pose import Pose, pose_distance
from recon.progress import Cancelled, CancelToken, ProgressLog
from recon.register import RegistrationOptions, RegistrationResult, register_frame
from test_register import TRUE_POSE, _camera, _object, _perturb, _px_err, _second_camera, _xray


@pytest.fixture(scope="module")
def scene():
    block = _object()
    cams = [_camera(), _second_camera()]
    views = [frame_evidence(_xray([(block, TRUE_POSE)], c), c, mask_collimation=False) for c in cams]
    return block, views


def test_cubic_recovers_a_single_plane_pose_about_as_well_as_lm(scene):
    block, views = scene
    c = model_centre(block)
    rng = np.random.default_rng(11)
    errors = {"lm": [], "cubic": []}
    for _ in range(3):
        # the start range: +/- 3 mm in-plane, +/- 20 mm depth, +/- 4 deg
        init = _perturb(TRUE_POSE, rng, mm=(3, 3, 20), deg=4.0)
        for method in errors:
            res = register_frame(block, views[0], init, options=RegistrationOptions(
                method=method, edge_offset_px=0.0, starts="single"))
            assert res.method == method and res.converged, (method, res.flags)
            errors[method].append((_px_err(views[0].camera, res.pose, TRUE_POSE, c),
                                   pose_distance(res.pose, TRUE_POSE)[1], res.cost, res.evaluations))
    lm, cubic = np.array(errors["lm"]), np.array(errors["cubic"])
    # absolute: the projected centroid within 0.3 px, rotations within 0.4 deg
    assert cubic[:, 0].max() < 0.3 and cubic[:, 1].max() < 0.4, cubic
    # relative to LM (measured over 10 starts: LM 0.03 px / 0.07 deg median, cubic 0.05 px /
    # 0.10 deg): within 0.15 px and 0.15 deg of it, at about the same final cost
    assert np.median(cubic[:, 0]) < np.median(lm[:, 0]) + 0.15
    assert np.median(cubic[:, 1]) < np.median(lm[:, 1]) + 0.15
    # the final costs: compared by median, because one outline point that ends unmatched (at
    # the truncation) adds 1/n ~ 0.0035 to a cost of ~0.001, at the same pose either way
    assert np.median(cubic[:, 2]) < 1.5 * np.median(lm[:, 2])
    # derivative-free: many more cost evaluations than LM
    assert np.all(cubic[:, 3] > 10 * lm[:, 3])


def test_cubic_with_fregly_pose_dofs_in_plane_first(scene):
    block, views = scene
    log = ProgressLog()
    init = _perturb(TRUE_POSE, np.random.default_rng(12), mm=(1, 1, 5), deg=1.0)
    res = register_frame(block, views[0], init, callback=log, options=RegistrationOptions(
        method="cubic", cubic_directions="pose", edge_offset_px=0.0, starts="single"))
    c = model_centre(block)
    # the literal univariate search in pose parameters gets the in-plane position (4.1 px off
    # at the start) but zig-zags in the coupled out-of-plane valley: measured 1.8 deg there
    # against 0.1 deg along the Hessian's eigenvectors (the default), so only in-plane is gated
    assert _px_err(views[0].camera, res.pose, TRUE_POSE, c) < 0.6
    assert [p.iteration for p in log.reports] == list(range(1, res.iterations + 1))
    assert log.reports[-1].cost == pytest.approx(res.cost, rel=0.05)
    with pytest.raises(ValueError, match="cubic_directions"):
        RegistrationOptions(cubic_directions="axes")


def test_cubic_two_bones_biplane_with_scale():
    a = _object(name="femur")
    b = _object(offset=(0.0, -55.0, 0.0), name="tibia")
    pa = TRUE_POSE
    pb = Pose.from_jt_euler312(4.0, -3.0, 800.0, 25.0, 30.0, -20.0)
    cams = [_camera(), _second_camera()]
    views = [frame_evidence(_xray([(a, pa), (b, pb)], cam), cam, mask_collimation=False) for cam in cams]
    rng = np.random.default_rng(13)
    init = {"femur": _perturb(pa, rng, mm=(1, 1, 3), deg=1.0), "tibia": _perturb(pb, rng, mm=(1, 1, 3), deg=1.0)}
    res = register_frame({"femur": a, "tibia": b}, views, init, options=RegistrationOptions(
        method="cubic", fit_scale=True, edge_offset_px=0.0, starts="single", truncations_px=(5.0,),
        depth_search_mm=0.0, max_iterations=8))  # a near start and a short budget: ~2000 evaluations
    assert set(res.poses) == {"femur", "tibia"} and set(res.scales) == {"femur", "tibia"}
    for name, truth in (("femur", pa), ("tibia", pb)):
        dt, dr = pose_distance(res.poses[name], truth)
        start_dt, start_dr = pose_distance(init[name], truth)
        assert dt < 0.5 and dr < 0.5, (name, dt, dr)
        assert dr < start_dr
        assert res.scales[name] == pytest.approx(1.0, abs=0.01)
    assert "collision" in res.terms and res.std_jts["femur"]


def test_cubic_cancels_within_one_iteration_with_the_best_so_far(scene):
    block, views = scene
    token = CancelToken()
    seen = []

    def stop_after_two(progress):
        seen.append(progress.iteration)
        if progress.iteration == 2:
            token.cancel()

    init = _perturb(TRUE_POSE, np.random.default_rng(14), mm=(3, 3, 20))
    with pytest.raises(Cancelled) as info:
        register_frame(block, views[0], init, callback=stop_after_two, cancel=token,
                       options=RegistrationOptions(method="cubic", starts="single"))
    assert seen == [1, 2]
    partial = info.value.partial
    assert isinstance(partial, RegistrationResult) and partial.cancelled and partial.iterations == 2
    assert partial.method == "cubic"
