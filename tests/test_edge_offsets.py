"""recon.edge_offsets (the per-point edge-offset model) and its use by FrameCost and register_frame."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from recon.camera import Camera
from recon.costs import BoneState, FrameCost, contour_sample, frame_evidence, model_centre, project_with_jacobian
from recon.edge_offsets import edge_offset_variation
from recon.mesh import SurfaceMesh
from recon.pose import Pose, pose_distance
from recon.register import RegistrationOptions, register_frame

from test_register import TRUE_POSE, _camera, _object, _perturb, _px_err, _xray

CAMERA = Camera(width=400, height=360, fx=2600.0, fy=2600.0, cx=199.5, cy=179.5, world_to_camera=np.eye(4), name="c")
AHEAD = Pose(np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 900.0], [0, 0, 0, 1.0]]))


def _ellipsoid(axes_mm) -> SurfaceMesh:
    s = trimesh.creation.icosphere(5, 1.0)
    return SurfaceMesh(np.asarray(s.vertices) * np.asarray(axes_mm, float), np.asarray(s.faces), name="ellipsoid")


def _outline(mesh, pose):
    state = BoneState(pose)
    sample = contour_sample(mesh, state, CAMERA, 1.0, contour="outer")
    uv, _ = project_with_jacobian(sample.points_model, state, model_centre(mesh), CAMERA)
    return uv, sample.outward_px


def test_a_sphere_has_the_same_edge_offset_all_round():
    sphere = _ellipsoid((20, 20, 20))
    uv, outward = _outline(sphere, AHEAD)
    variation = edge_offset_variation([sphere], [AHEAD], CAMERA, uv, outward)
    assert variation.shape == (len(uv),)
    assert abs(np.median(variation)) < 1e-9  # the variation about the median
    assert np.abs(variation).max() < 0.15  # rendered 2x finer: no pixel-phase artefact (0.37 px at 1x)


def test_a_slowly_rising_profile_puts_the_edge_further_in():
    # seen along z, the ends of the long (40 mm) axis are where the path length rises slowest
    # (T ~ 2c sqrt(2d/a)): their edge lies further inside than at the ends of the short axis
    ellipsoid = _ellipsoid((40, 10, 20))
    uv, outward = _outline(ellipsoid, AHEAD)
    variation = edge_offset_variation([ellipsoid], [AHEAD], CAMERA, uv, outward)
    centred = uv - [CAMERA.cx, CAMERA.cy]
    long_ends = np.abs(centred[:, 0]) > 0.95 * np.abs(centred[:, 0]).max()
    short_ends = np.abs(centred[:, 1]) > 0.95 * np.abs(centred[:, 1]).max()
    assert variation[long_ends].mean() > variation[short_ends].mean() + 0.2


def test_bad_model_settings_are_refused():
    sphere = _ellipsoid((20, 20, 20))
    uv, outward = _outline(sphere, AHEAD)
    with pytest.raises(ValueError, match="positive"):
        edge_offset_variation([sphere], [AHEAD], CAMERA, uv, outward, blur_px=0.0)
    with pytest.raises(ValueError, match="supersample"):
        edge_offset_variation([sphere], [AHEAD], CAMERA, uv, outward, supersample=0)
    with pytest.raises(ValueError, match="outline_of"):
        edge_offset_variation([sphere], [AHEAD], CAMERA, uv, outward, outline_of=1)
    assert edge_offset_variation([sphere], [AHEAD], CAMERA, np.empty((0, 2)), np.empty((0, 2))).shape == (0,)
    with pytest.raises(ValueError, match="edge_offset_model"):
        RegistrationOptions(edge_offset_model="curvature")
    with pytest.raises(ValueError, match="edge_offset_rounds"):
        RegistrationOptions(edge_offset_rounds=0)


def test_a_fixed_offset_field_is_the_constant_plus_the_field():
    block = _object()
    camera = _camera()
    view = frame_evidence(_xray([(block, TRUE_POSE)], camera, flat=False), camera, mask_collimation=False)
    state = [BoneState(TRUE_POSE)]
    base = FrameCost([block], [view], 5.0, edge_offset_px=0.5, polarity=1)
    shifted = FrameCost([block], [view], 5.0, edge_offset_px=1.25, polarity=1)
    sample = contour_sample(block, state[0], camera, 1.0, contour="outer")
    base.edge_offset_fields = {(0, 0): (cKDTree(sample.points_model), np.full(len(sample.points_model), 0.75))}
    a, b = base.linearise(state), shifted.linearise(state)
    np.testing.assert_allclose(a.residuals, b.residuals, atol=1e-12)
    np.testing.assert_allclose(a.jacobian, b.jacobian, atol=1e-12)
    # fix_edge_offsets predicts one field per bone and view; copies share it
    fields = base.with_truncation(5.0).fix_edge_offsets(state)
    assert set(fields) == {(0, 0)} and np.isfinite(fields[0, 0][1]).all()


def test_where_another_bone_reaches_into_the_profile_the_constant_is_kept():
    # two spheres 0.1 mm (0.3 px) apart in the image: the points of sphere 0 facing sphere 1 keep 0
    sphere = _ellipsoid((20, 20, 20))
    beside = Pose(np.array([[1.0, 0, 0, 40.1], [0, 1.0, 0, 0], [0, 0, 1.0, 900.0], [0, 0, 0, 1.0]]))
    uv, outward = _outline(sphere, AHEAD)
    alone = edge_offset_variation([sphere], [AHEAD], CAMERA, uv, outward, smooth_points=1)
    pair = edge_offset_variation([sphere, sphere], [AHEAD, beside], CAMERA, uv, outward, outline_of=0,
                                 smooth_points=1)
    facing = outward[:, 0] > 0.995  # the side towards the second sphere, within 1.5 px of it
    assert facing.any() and np.all(pair[facing] == 0.0)
    far = outward[:, 0] < -0.5
    np.testing.assert_allclose(pair[far], alone[far], atol=0.1)


def test_the_profile_model_fits_the_edges_of_an_attenuated_bone_better(population):
    # a synthetic attenuated frame of a population knee (Fregly's image set 2, the benchmark's
    # scene): at the true poses the image edges scatter less about the outline shifted by the
    # constant plus the predicted variation than about the constant alone
    from recon.costs import edge_line_residuals
    from sessions.bench_pose import BONES, DEFAULT_SUBJECTS, _frames, _load_subjects
    from recon.synth import fluoroscope_cameras

    subjects = _load_subjects(DEFAULT_SUBJECTS, population)
    cams = fluoroscope_cameras(1)
    before, after = [], []
    for k, (si, poses) in enumerate(_frames("random", subjects, cams, 4, 0)):
        sub = subjects[si]
        view = frame_evidence(sub.images(poses, cams, False, (0, 2, 1, k))[0], cams[0])
        meshes, truth = [sub.models[b] for b in BONES], [Pose(poses[b]) for b in BONES]
        for b, (mesh, pose) in enumerate(zip(meshes, truth)):
            state = BoneState(pose)
            sample = contour_sample(mesh, state, cams[0], 2.0, contour="outer")
            uv, _ = project_with_jacobian(sample.points_model, state, model_centre(mesh), cams[0])
            variation = edge_offset_variation(meshes, truth, cams[0], uv, sample.outward_px, outline_of=b)
            r, _ = edge_line_residuals(uv, None, view, 5.0, normaliser=0.2, outward=sample.outward_px, polarity=1)
            inlier = np.abs(r) < 4.99  # r: px the edge lies inside the outline
            before.append(np.std(r[inlier]))
            after.append(np.std(r[inlier] - variation[inlier]))
    assert np.mean(after) < 0.9 * np.mean(before), (before, after)


def test_registration_uses_the_profile_model_when_asked():
    block = _object()
    camera = _camera()
    view = frame_evidence(_xray([(block, TRUE_POSE)], camera), camera, mask_collimation=False)
    opts = RegistrationOptions(edge_offset_px=0.0, edge_offset_model="profile", edge_offset_rounds=1)
    res = register_frame(block, view, _perturb(TRUE_POSE, np.random.default_rng(3)), options=opts)
    best = res.starts[res.best_start]
    assert best.label == "edge-offset profile" and best.iterations >= 0
    assert np.isfinite(res.cost) and res.converged
