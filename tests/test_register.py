"""recon.costs, recon.register and recon.progress on synthetic scenes (no real data needed).

The scene: an asymmetric closed object (two boxes and a sphere) rendered as an X-ray
(Beer-Lambert of the exact path length, blurred, 8-bit) through one or two pinhole
cameras; registration must recover the pose it was rendered at.
"""

from __future__ import annotations

import threading
from dataclasses import replace

import cv2

import numpy as np
import pytest
import trimesh
from scipy.optimize import least_squares

from recon.camera import Camera, Distortion
from recon.costs import (
    BoneState, CollisionPenalty, CostWeights, FrameCost, apply_step, contour_sample,
    edge_distance_residuals, edge_line_residuals, frame_evidence, model_centre, project_with_jacobian,
)
from recon.mesh import SurfaceMesh
from recon.pose import Pose, pose_distance
from recon.progress import Cancelled, CancelToken, Progress, ProgressLog
from recon.register import (
    RegistrationOptions, RegistrationResult, grid64_states, mirror_states, register_frame, tilted_states,
)
from recon.render import silhouette_mask, thickness_image

W, H = 400, 360


def _object(offset=(0.0, 0.0, 0.0), name="block") -> SurfaceMesh:
    a = trimesh.creation.box((40, 20, 12))
    b = trimesh.creation.box((12, 30, 12))
    b.apply_translation((14, 22, 0))
    c = trimesh.creation.icosphere(3, 9)
    c.apply_translation((-15, -5, 8))
    m = trimesh.util.concatenate([a, b, c])
    return SurfaceMesh(np.asarray(m.vertices) + offset, np.asarray(m.faces), name=name)


@pytest.fixture(scope="module")
def block():
    return _object()


def _camera(name="cam1", world_to_camera=None) -> Camera:
    return Camera(width=W, height=H, fx=2600.0, fy=2600.0, cx=(W - 1) / 2 + 7.0, cy=(H - 1) / 2 - 5.0,
                  world_to_camera=np.eye(4) if world_to_camera is None else world_to_camera, name=name)


def _second_camera() -> Camera:
    # 80 deg about the y axis through a point 800 mm in front of camera 1
    r = cv2.Rodrigues(np.array([0.0, np.radians(80.0), 0.0]))[0]
    centre = np.array([0.0, 0.0, 800.0])
    m = np.eye(4)
    m[:3, :3] = r.T
    m[:3, 3] = -r.T @ centre + np.array([0.0, 0.0, 800.0])
    return _camera("cam2", m)


TRUE_POSE = Pose.from_jt_euler312(4.0, -3.0, 800.0, 20.0, 35.0, -25.0)


def _xray(meshes_poses, camera: Camera, blur_px: float = 1.0, flat: bool = True) -> np.ndarray:
    """A dark object on a bright background: flat-shaded (Fregly's image set 3: the silhouette,
    so edges sit exactly on the outline) or attenuated (Beer-Lambert of the path length)."""
    t = np.zeros((camera.height, camera.width), np.float32)
    for mesh, pose in meshes_poses:
        if flat:
            t += silhouette_mask(mesh, pose, camera) * np.float32(20.0)
        else:
            t += thickness_image(mesh, pose, camera)
    img = 40.0 + 180.0 * np.exp(-0.1 * t)
    img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), blur_px)
    rng = np.random.default_rng(1)
    img = img + rng.normal(0, 1.0, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def _perturb(pose: Pose, rng, mm=(2.0, 2.0, 15.0), deg=4.0) -> Pose:
    v = pose.as_jt_euler312() + rng.uniform(-1, 1, 6) * np.array([*mm, deg, deg, deg])
    return Pose.from_jt_euler312(*v)


def _rot_err(a: Pose, b: Pose) -> float:
    return pose_distance(a, b)[1]


def _px_err(camera: Camera, a: Pose, b: Pose, centre) -> float:
    pa = camera.project(a.apply(np.asarray(centre)[None]))[0]
    pb = camera.project(b.apply(np.asarray(centre)[None]))[0]
    return float(np.linalg.norm(pa - pb))


@pytest.fixture(scope="module")
def scene(block):
    cam1, cam2 = _camera(), _second_camera()
    views = [frame_evidence(_xray([(block, TRUE_POSE)], c), c, mask_collimation=False) for c in (cam1, cam2)]
    return block, views


OPTS = RegistrationOptions(edge_offset_px=0.0)


# -- derivatives ---------------------------------------------------------------------------------
@pytest.mark.parametrize("distorted", [False, True])
def test_projection_jacobian_matches_finite_differences(block, distorted):
    cam = _camera()
    if distorted:
        cam = cam.with_distortion(Distortion(k1=0.2, k2=-0.05, p1=0.003, p2=-0.002))
    state = BoneState(TRUE_POSE, 1.03)
    c = model_centre(block)
    pts = contour_sample(block, state, cam, 2.0).points_model
    uv, jac = project_with_jacobian(pts, state, c, cam)
    assert np.allclose(uv, cam.project(state.world_points(pts, c)), atol=1e-9)
    for q in range(7):
        h = 1e-6 if q < 3 or q == 6 else 1e-4
        d = np.zeros(7)
        d[q] = h
        up, _ = project_with_jacobian(pts, apply_step(state, d, c), c, cam)
        um, _ = project_with_jacobian(pts, apply_step(state, -d, c), c, cam)
        fd = (up - um) / (2 * h)
        assert np.abs(fd - jac[:, :, q]).max() < 1e-5 * max(1.0, np.abs(jac[:, :, q]).max())


@pytest.mark.parametrize("model", ["line", "distance"])
def test_edge_residual_jacobians_match_finite_differences(scene, model):
    block, views = scene
    ev = views[0]
    state = BoneState(Pose.from_rt(TRUE_POSE.rotation, TRUE_POSE.translation_mm + [0.3, -0.2, 2.0]))
    c = model_centre(block)
    smp = contour_sample(block, state, ev.camera, 2.0, contour="outer")
    uv, juv = project_with_jacobian(smp.points_model, state, c, ev.camera)
    fn = edge_line_residuals if model == "line" else edge_distance_residuals
    r, jac = fn(uv, juv[:, :, :6], ev, 5.0)
    for q in (0, 3, 4):  # a rotation and the two in-plane translations
        h = 1e-3 if q >= 3 else 1e-5
        d = np.zeros(6)
        d[q] = h
        rp, _ = fn(project_with_jacobian(smp.points_model, apply_step(state, d, c), c, ev.camera)[0], None, ev, 5.0)
        rm, _ = fn(project_with_jacobian(smp.points_model, apply_step(state, -d, c), c, ev.camera)[0], None, ev, 5.0)
        fd = (rp - rm) / (2 * h)
        # piecewise functions: compare where both sides stayed on the same piece
        same = np.abs(fd - jac[:, q]) < 1e-3 + 1e-2 * np.abs(jac[:, q])
        assert same.mean() > 0.9, (model, q, same.mean())


def test_subpixel_edges_lie_on_a_known_step():
    cam = _camera()
    img = np.full((H, W), 200, np.float32)
    img[:, : int(W / 2)] = 60  # a vertical step between columns 199 and 200
    img = cv2.GaussianBlur(img, (0, 0), 1.2)
    # shift the step by 0.3 px by resampling
    m = np.float32([[1, 0, 0.3], [0, 1, 0]])
    img = cv2.warpAffine(img, m, (W, H), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
    ev = frame_evidence(img.astype(np.uint8), cam, mask_collimation=False)
    mid = ev.edge_points_px[:, 1] > 40
    cols = ev.edge_subpixel_px[mid, 0]
    assert abs(np.median(cols) - 199.8) < 0.1
    assert np.allclose(np.abs(ev.edge_normals[mid, 0]), 1.0, atol=1e-3)


# -- registration --------------------------------------------------------------------------------
def test_single_plane_registration_recovers_the_pose(scene):
    block, views = scene
    rng = np.random.default_rng(3)
    c = model_centre(block)
    for _ in range(3):
        res = register_frame(block, views[0], _perturb(TRUE_POSE, rng), options=OPTS)
        assert isinstance(res, RegistrationResult)
        assert _px_err(views[0].camera, res.pose, TRUE_POSE, c) < 0.3
        assert _rot_err(res.pose, TRUE_POSE) < 1.0
        assert res.converged and not res.flagged, res.flags
        assert res.cost < 0.05
        # per-DOF uncertainty is reported in mm and deg, depth least certain
        sd = res.std_local[block.name]
        assert set(sd) == {"rx_deg", "ry_deg", "rz_deg", "x_mm", "y_mm", "z_mm"}
        assert sd["z_mm"] > 5 * max(sd["x_mm"], sd["y_mm"])
        assert set(res.std_jts[block.name]) == {"x_mm", "y_mm", "z_mm", "z_rot_deg", "x_rot_deg", "y_rot_deg"}
        assert len(res.starts) >= 2 and res.seconds > 0 and res.iterations > 0


def test_biplane_registration_is_accurate_in_all_six_dofs(scene):
    block, views = scene
    rng = np.random.default_rng(4)
    for _ in range(2):
        res = register_frame(block, views, _perturb(TRUE_POSE, rng, mm=(3, 3, 20)), options=OPTS)
        dt, dr = pose_distance(res.pose, TRUE_POSE)
        assert dt < 0.15 and dr < 0.2, (dt, dr)
        assert not res.flagged, res.flags
        assert max(res.std_local[block.name].values()) < 0.1


def test_fitted_scale_is_recovered_in_biplane(block):
    cams = [_camera(), _second_camera()]
    c = model_centre(block)
    big = SurfaceMesh(c + 1.03 * (block.vertices - c), block.faces, name=block.name)
    views = [frame_evidence(_xray([(big, TRUE_POSE)], cam), cam, mask_collimation=False) for cam in cams]
    res = register_frame(block, views, TRUE_POSE, options=RegistrationOptions(edge_offset_px=0.0, fit_scale=True))
    assert res.scales[block.name] == pytest.approx(1.03, abs=0.004)
    assert "scale" in res.std_local[block.name]
    assert pose_distance(res.pose, TRUE_POSE)[0] < 0.3


@pytest.mark.parametrize("method", ["pattern", "lm"])
def test_methods_and_the_matched_term(scene, method):
    block, views = scene
    rng = np.random.default_rng(5)
    start = _perturb(TRUE_POSE, rng, mm=(1, 1, 8), deg=2.0)
    opts = RegistrationOptions(method=method, edge_offset_px=0.0, starts="single",
                               weights=CostWeights(edge=1.0, matched=0.5 if method == "lm" else 0.0))
    res = register_frame(block, views[0], start, options=opts)
    assert _px_err(views[0].camera, res.pose, TRUE_POSE, model_centre(block)) < 0.3
    assert _rot_err(res.pose, TRUE_POSE) < 1.0
    if method == "lm":  # one view: Fregly's image-to-model term is on by default (image_term="single")
        assert set(res.terms) == {"edge", "matched", "image"}
        assert res.cost == pytest.approx(sum(res.terms.values()))
    off = register_frame(block, views[0], start, options=replace(opts, image_term="off"))
    assert "image" not in off.terms


def test_image_term_penalises_a_model_that_shrinks_onto_part_of_the_edges(scene):
    """The image-to-model term (Fregly's direction): fixed image edges near the initial outline,
    each to the nearest projected outline point. At the true pose it is ~0; moved away from the
    source (a smaller projection) the outer image edges go unexplained and it grows; its
    Jacobian matches finite differences."""
    block, views = scene
    cost = FrameCost([block], views[:1], 5.0, edge_offset_px=0.0, weights=CostWeights(image=1.0), polarity=1)
    truth = [BoneState(TRUE_POSE)]
    edges = cost.fix_image_edges(truth, band_px=10.0)
    assert len(edges) == 1 and len(edges[0][0]) > 100
    at_truth = cost.linearise(truth).terms["image"]
    away = cost.step(truth, [0, 0, 0, 0, 0, -15.0])  # 15 mm along -z of camera 1: away from the source
    assert at_truth < 0.02
    assert cost.linearise(away, jacobian=False).terms["image"] > 5 * at_truth + 0.01
    # the term's Jacobian against central differences (the edge term weighted ~0, so that the
    # rows compared are the image term's, fixed by the image edge set)
    cost = FrameCost([block], views[:1], 5.0, edge_offset_px=0.0, weights=CostWeights(edge=1e-12, image=1.0),
                     polarity=1)
    cost.fix_image_edges(truth, band_px=10.0)
    states = cost.step(truth, [0.004, -0.003, 0.002, 0.3, -0.2, 1.0])
    lin = cost.linearise(states)
    for i in range(6):
        d = np.zeros(6)
        d[i] = 1e-4 if i < 3 else 1e-3
        # the outline samples frozen in the model (re-extracting them slides them along the outline)
        plus = cost._evaluate(cost.step(states, d), lin.points, None, False).residuals
        minus = cost._evaluate(cost.step(states, -d), lin.points, None, False).residuals
        if len(plus) != len(lin.residuals) or len(minus) != len(plus):
            continue  # the outline sample changed size: not comparable
        fd = (plus - minus) / (2 * d[i])
        big = np.abs(fd) > 1e-3  # rows that move (a nearest-point switch shows as a lone outlier)
        assert np.median(np.abs(fd - lin.jacobian[:, i])[big]) < 0.05 * np.median(np.abs(fd[big])), i


def test_matched_term_alone_converges(scene):
    block, views = scene
    start = Pose.from_rt(TRUE_POSE.rotation, TRUE_POSE.translation_mm + [0.8, -0.6, 5.0])
    opts = RegistrationOptions(edge_offset_px=0.0, starts="single", weights=CostWeights(edge=0.0, matched=1.0))
    res = register_frame(block, views, start, options=opts)
    assert pose_distance(res.pose, TRUE_POSE)[0] < 0.3


def test_scipy_least_squares_runs_on_the_residual_vector(scene):
    block, views = scene
    cost = FrameCost([block], views, 5.0, edge_offset_px=0.0)
    states = [BoneState(Pose.from_rt(TRUE_POSE.rotation, TRUE_POSE.translation_mm + [0.5, 0.4, 3.0]))]
    for _ in range(3):  # Zhang's outer loop: re-extract the contour at the solution
        fun, jac, x0, states_of = cost.least_squares_problem(states)
        assert fun(x0).shape == (jac(x0).shape[0],) and jac(x0).shape[1] == 6
        sol = least_squares(fun, x0, jac=jac, method="lm")
        states = states_of(sol.x)
    assert pose_distance(states[0].pose, TRUE_POSE)[0] < 0.2


def test_two_bones_jointly_with_the_collision_term():
    a = _object(name="femur")
    b = _object(offset=(0.0, -55.0, 0.0), name="tibia")
    cams = [_camera(), _second_camera()]
    pa = TRUE_POSE
    pb = Pose.from_jt_euler312(4.0, -3.0, 800.0, 25.0, 30.0, -20.0)
    views = [frame_evidence(_xray([(a, pa), (b, pb)], cam), cam, mask_collimation=False) for cam in cams]
    rng = np.random.default_rng(6)
    init = {"femur": _perturb(pa, rng, mm=(2, 2, 10), deg=3.0), "tibia": _perturb(pb, rng, mm=(2, 2, 10), deg=3.0)}
    log = ProgressLog()
    res = register_frame({"femur": a, "tibia": b}, views, init, options=OPTS, callback=log)
    assert set(res.poses) == {"femur", "tibia"}
    for name, truth in (("femur", pa), ("tibia", pb)):
        dt, dr = pose_distance(res.poses[name], truth)
        assert dt < 0.3 and dr < 0.3, (name, dt, dr)
    assert "collision" in res.terms and res.terms["collision"] == pytest.approx(0.0, abs=1e-9)
    assert all(set(p.poses) == {"femur", "tibia"} for p in log.reports)


def test_collision_penalty_is_zero_apart_positive_inside_and_has_the_right_jacobian(block):
    other = _object(name="other")
    pen = CollisionPenalty(block, other, tolerance_mm=0.0)
    centres = [model_centre(block), model_centre(other)]
    apart = [BoneState(TRUE_POSE), BoneState(Pose.from_rt(TRUE_POSE.rotation, TRUE_POSE.translation_mm + [80, 0, 0]))]
    r, _ = pen.residuals(apart, centres)
    assert not r.any()
    inside = [BoneState(TRUE_POSE), BoneState(Pose.from_rt(TRUE_POSE.rotation, TRUE_POSE.translation_mm + [6, 3, 0]))]
    r, jac = pen.residuals(inside, centres)
    assert (r > 0).sum() > 20
    for q in (1, 3, 9):
        h = 1e-5 if q in (1,) else 1e-4
        d = np.zeros(12)
        d[q] = h
        plus = [apply_step(s, d[6 * i:6 * i + 6], c) for i, (s, c) in enumerate(zip(inside, centres))]
        minus = [apply_step(s, -d[6 * i:6 * i + 6], c) for i, (s, c) in enumerate(zip(inside, centres))]
        fd = (pen.residuals(plus, centres, want_jacobian=False)[0] - pen.residuals(minus, centres, want_jacobian=False)[0]) / (2 * h)
        ok = np.abs(fd - jac[:, q]) < 1e-4 + 1e-3 * np.abs(jac[:, q])
        assert ok.mean() > 0.95


def test_start_generators(block):
    cam = _camera()
    state = BoneState(TRUE_POSE)
    grid = grid64_states(block, state, step_deg=10.0)
    assert len(grid) == 64
    angles = sorted(_rot_err(s.pose, TRUE_POSE) for _, s in grid)
    assert angles[0] == pytest.approx(np.sqrt(3) * 5.0, abs=0.01) and angles[-1] == pytest.approx(np.sqrt(3) * 15, abs=0.01)
    c = model_centre(block)
    for label, s in tilted_states(block, state, cam, tilt_deg=5.0) + mirror_states(block, state, cam):
        # the centroid stays where it was
        assert np.allclose(s.pose.apply(c[None]), TRUE_POSE.apply(c[None]), atol=1e-9), label
    assert len(tilted_states(block, state, cam)) == 4


# -- progress and cancellation -------------------------------------------------------------------
def test_progress_reports_every_iteration_and_cancellation_stops_within_one(scene):
    block, views = scene
    log = ProgressLog()
    res = register_frame(block, views[0], _perturb(TRUE_POSE, np.random.default_rng(7)), options=OPTS, callback=log)
    assert len(log) == res.iterations
    assert [p.iteration for p in log.reports] == list(range(1, res.iterations + 1))
    p = log.reports[-1]
    assert isinstance(p, Progress) and set(p.poses) == {block.name} and p.shape_params is None
    assert p.cost == pytest.approx(sum(p.terms.values())) and "trunc" in p.stage

    token = CancelToken()
    seen = []

    def cancel_after_three(progress):
        seen.append(progress.iteration)
        if progress.iteration == 3:
            token.cancel()

    with pytest.raises(Cancelled) as info:
        register_frame(block, views[0], _perturb(TRUE_POSE, np.random.default_rng(7)), options=OPTS,
                       callback=cancel_after_three, cancel=token)
    assert seen == [1, 2, 3]
    partial = info.value.partial
    assert isinstance(partial, RegistrationResult) and partial.cancelled and partial.iterations == 3


def test_cancel_token_is_thread_safe_flag():
    token = CancelToken()
    assert not token.cancelled
    t = threading.Thread(target=token.cancel)
    t.start()
    t.join()
    assert token.cancelled
    token.reset()
    assert not token.cancelled


# -- bad input -----------------------------------------------------------------------------------
def test_bad_input_is_refused_clearly(scene):
    block, views = scene
    cam = views[0].camera
    with pytest.raises(ValueError, match="calibration is for"):
        frame_evidence(np.zeros((H + 2, W), np.uint8), cam)
    blank = frame_evidence(np.full((H, W), 128, np.uint8), cam)
    with pytest.raises(ValueError, match="no usable edges"):
        register_frame(block, blank, TRUE_POSE)
    far = Pose.from_rt(TRUE_POSE.rotation, TRUE_POSE.translation_mm + [400.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="outside the image"):
        register_frame(block, views[0], far)
    behind = Pose.from_rt(TRUE_POSE.rotation, [0.0, 0.0, -800.0])
    with pytest.raises(ValueError, match="outside the image"):
        register_frame(block, views[0], behind)
    with pytest.raises(ValueError, match="method"):
        RegistrationOptions(method="simplex")
    with pytest.raises(ValueError, match="image_band_px"):
        RegistrationOptions(image_band_px=0.0)
    with pytest.raises(ValueError, match="depth_search_truncation_px"):
        RegistrationOptions(depth_search_truncation_px=-5.0)
    with pytest.raises(ValueError, match="image_term"):
        RegistrationOptions(image_term="always")
    with pytest.raises(ValueError, match="rotation_centre"):
        RegistrationOptions(rotation_centre="origin")
    with pytest.raises(ValueError, match="no offset for"):
        register_frame(block, views[0], TRUE_POSE, options=RegistrationOptions(edge_offset_px={"femur": 1.0}))


def test_a_poor_fit_is_flagged(scene):
    block, views = scene
    # the frame shows a different object: the fit cannot be good and must say so
    other = SurfaceMesh(block.vertices * [1.0, 1.0, 3.0], block.faces, name="other")
    cam = views[0].camera
    ev = frame_evidence(_xray([(other, Pose.from_jt_euler312(-30, 20, 800, 80, -30, 40))], cam), cam,
                        mask_collimation=False)
    res = register_frame(block, ev, TRUE_POSE, options=OPTS)
    assert "poor_fit" in res.flags


def test_zhang_64_starting_rotations_recover_a_far_start(scene):
    block, views = scene
    # 45 deg off about two axes: outside the capture range of a single start
    far = Pose.from_rt(Pose.from_jt_euler312(0, 0, 0, 0, 45.0, -45.0).rotation @ TRUE_POSE.rotation,
                       TRUE_POSE.translation_mm)
    single = register_frame(block, views[0], far, options=RegistrationOptions(edge_offset_px=0.0, starts="single"))
    assert _rot_err(single.pose, TRUE_POSE) > 10.0
    grid = register_frame(block, views[0], far, options=RegistrationOptions(edge_offset_px=0.0, starts="grid64",
                                                                             grid_step_deg=15.0))
    assert len(grid.starts) == 3  # the best three of the 64 coarse runs were refined
    assert _rot_err(grid.pose, TRUE_POSE) < 0.5, grid.pose


# -- a synthetic study of SSM bones (sessions.synth_study) ----------------------------------------
def _visible_px_err(mesh, camera, pose, truth) -> float:
    """90th percentile image displacement of the vertices that the true pose puts in view (a long
    bone's centroid is often far outside the image, where depth errors are magnified)."""
    uv_true = camera.project(truth.apply(mesh.vertices))
    inside = np.all((uv_true >= 0) & (uv_true <= [camera.width - 1, camera.height - 1]), axis=1)
    uv = camera.project(pose.apply(mesh.vertices[inside]))
    return float(np.percentile(np.linalg.norm(uv - uv_true[inside], axis=1), 90))



@pytest.mark.network
@pytest.mark.parametrize("views, flat", [(2, False), (1, True)])
def test_bones_of_a_synthetic_study_are_registered(tmp_path, population, views, flat):
    import json

    from recon.camera import rebase_to_first_camera
    from sessions.calibration import read_calibration
    from sessions.images import read_image
    from sessions.models import load_mesh
    from sessions.synth_study import write_synth_study

    out = write_synth_study(tmp_path / "study", subject=3, motion="random", frames=3, views=views, flat=flat, seed=2,
                            populations=population)
    truth = json.loads((out / "truth.json").read_text())
    cams = rebase_to_first_camera([read_calibration(out / "calibration" / f"cam{i + 1}.txt", name=f"cam{i + 1}")
                                   for i in range(views)])
    femur = load_mesh(out / "models" / "femur.ply")
    tibia, fibula = load_mesh(out / "models" / "tibia.ply"), load_mesh(out / "models" / "fibula.ply")
    # the fibula is rigidly attached to the tibia (same pose): register them as one model
    shank = SurfaceMesh(np.vstack([tibia.vertices, fibula.vertices]),
                        np.vstack([tibia.faces, fibula.faces + tibia.n_vertices]), name="tibia")
    rng = np.random.default_rng(8)
    opts = RegistrationOptions(edge_offset_px=0.0 if flat else 0.5)
    for frame in truth["frames"]:
        evidence = [frame_evidence(read_image(out / frame["files"][c.name]), c) for c in cams]
        for name, mesh in (("femur", femur), ("tibia", shank)):
            pose = Pose(np.array(frame["poses"][name]))
            res = register_frame(mesh, evidence, _perturb(pose, rng, mm=(3, 3, 20)), options=opts)
            px = max(_visible_px_err(mesh, cam, res.pose, pose) for cam in cams)
            dt, dr = pose_distance(res.pose, pose)
            print(f"{views} view(s){' flat' if flat else ''} frame {frame['index']} {name}: {px:.2f} px, "
                  f"{dt:.2f} mm, {dr:.2f} deg, {res.seconds:.2f} s {res.flags}")
            # a functional check; the accuracy benchmark with its targets is issue 3 item 7
            assert px < 2.0 and dr < 1.5, (frame["index"], name, px, dr, res.flags)
            if views == 2:
                assert dt < 1.5, (frame["index"], name, dt)
