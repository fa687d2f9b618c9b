"""recon.reconstruct: two-stage shape + pose reconstruction over a sequence (issue 4 item 3)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from recon.mesh import SurfaceMesh
from _study_helpers import analyst_start
from recon.pose import Pose
from recon.progress import Cancelled, CancelToken, ProgressLog
from recon.reconstruct import (
    ReconstructionOptions, ReconstructionResult, model_frame_transform, pca_shape_model, reconstruct_sequence,
)
from recon.shape_data import apply_transform, similarity_transform, surface_rms
from recon.ssm import PCAModel


# -- shape models in the model frame (no population needed) -------------------------------------
def _toy_pca(seed=0, n=40, s=12):
    rng = np.random.default_rng(seed)
    base = rng.normal(size=(n, 3)) * 20
    shapes = base[None] + rng.normal(size=(s, n, 3)) * np.linspace(3, 0.2, n)[None, :, None]
    return PCAModel.fit(shapes, n_components=5), base


@settings(max_examples=25, deadline=None)
@given(st.floats(-3, 3), st.floats(-3, 3), st.floats(-3, 3), st.floats(-200, 200), st.integers(0, 4))
def test_pca_shape_model_is_the_pca_moved_rigidly(a, b, c, t, k):
    pca, _ = _toy_pca()
    m = np.eye(4)
    m[:3, :3] = Rotation.from_rotvec([a, b, c]).as_matrix()
    m[:3, 3] = [t, -t / 2, 3.0]
    faces = np.array([[0, 1, 2]])
    model = pca_shape_model(pca, faces, to_model=m)
    z = np.zeros(model.n_params)
    z[k] = 1.5
    # vertices(z) = the PCA instance with scores sd * z, moved by the transform
    expected = apply_transform(m, pca.reconstruct(model.coefficients(z)))
    assert np.allclose(model.vertices(z), expected, atol=1e-9)
    # the Jacobian is exact for the linear model
    e = np.zeros(model.n_params)
    e[k] = 1.0
    assert np.allclose(model.jacobian(z)[:, :, k], model.vertices(z + e) - model.vertices(z), atol=1e-9)
    # the model-frame transform is recovered from corresponding vertices
    assert np.allclose(model_frame_transform(pca.mean, model.vertices(np.zeros(model.n_params))), m, atol=1e-8)


def test_vertex_count_mismatch_is_refused():
    pca, _ = _toy_pca()
    with pytest.raises(ValueError, match="vertices"):
        model_frame_transform(pca.mean, np.zeros((7, 3)))


def test_options_are_checked():
    with pytest.raises(ValueError, match="strategy"):
        ReconstructionOptions(strategy="magic")
    with pytest.raises(ValueError, match="shape_optimiser"):
        ReconstructionOptions(shape_optimiser="simplex")


# -- a small synthetic sequence of a held-out subject ----------------------------------------------
SUBJECT = 26  # one of recon.shape_data.DEFAULT_TEST_SUBJECTS: never in training


@pytest.fixture(scope="module")
def sequence(tmp_path_factory, population):
    from recon.camera import rebase_to_first_camera
    from recon.costs import frame_evidence
    from sessions.calibration import read_calibration
    from sessions.images import read_image
    from sessions.models import load_mesh
    from sessions.reconstruct_cmd import shape_models_for
    from sessions.synth_study import write_synth_study

    out = write_synth_study(tmp_path_factory.mktemp("seq") / "s", subject=SUBJECT, motion="dkb", frames=2, views=2,
                            seed=3, width=320, height=240, populations=population)
    truth = json.loads((out / "truth.json").read_text())
    cams = rebase_to_first_camera([read_calibration(out / "calibration" / f"cam{i + 1}.txt", name=f"cam{i + 1}")
                                   for i in range(2)])
    means = {b: load_mesh(out / "models" / f"mean_{b}.ply") for b in ("femur", "tibia")}
    models, _ = shape_models_for(population, ("femur", "tibia"), "pca", means, exclude_subject=SUBJECT)
    views = {fr["index"]: [frame_evidence(read_image(out / fr["files"][c.name]), c) for c in cams]
             for fr in truth["frames"]}
    true_poses = {fr["index"]: {b: Pose(np.array(fr["poses"][b])) for b in models} for fr in truth["frames"]}
    true = {b: load_mesh(out / "models" / f"{b}.ply") for b in models}
    # the analyst's accepted poses: the truth moved by 2 mm and 2 deg (the mean model sits in the
    # mean's anatomical frame, which is where the subject's own frame puts the subject)
    rng = np.random.default_rng(0)
    init = {}
    for f, poses in true_poses.items():
        init[f] = {}
        for b, p in poses.items():
            init[f][b] = analyst_start(p, rng)
    return {"models": models, "views": views, "init": init, "true": true, "true_poses": true_poses, "cams": cams}


def _rms(vertices, true_vertices) -> float:
    m = similarity_transform(vertices, true_vertices)
    return surface_rms(apply_transform(m, vertices), true_vertices)


def _image_offset_px(seq, result, f, b) -> float:
    """The mean image displacement (a vector: the pose's share, not the shape's) of the bone's
    vertices that the truth puts in view, worst camera."""
    worst = 0.0
    for cam in seq["cams"]:
        uv_true = cam.project(seq["true_poses"][f][b].apply(seq["true"][b].vertices))
        inside = np.all((uv_true >= 0) & (uv_true <= [cam.width - 1, cam.height - 1]), axis=1)
        uv = cam.project(result.poses[f][b].apply(result.meshes[b].vertices[inside]))
        worst = max(worst, float(np.linalg.norm(np.mean(uv - uv_true[inside], axis=0))))
    return worst


@pytest.mark.network
def test_two_stage_reconstruction_lowers_the_rms_and_recovers_the_poses(sequence):
    log = ProgressLog()
    res = reconstruct_sequence(sequence["models"], sequence["views"], sequence["init"], callback=log)
    assert isinstance(res, ReconstructionResult) and not res.cancelled
    assert sorted(res.poses) == sorted(sequence["init"])
    for b, model in sequence["models"].items():
        true = sequence["true"][b].vertices
        mean_rms = _rms(model.template.vertices[: len(true)], true)
        rms = _rms(res.meshes[b].vertices, true)
        print(f"{b}: mean shape {mean_rms:.2f} mm -> {rms:.2f} mm; z {np.round(res.z[b], 2)}")
        assert res.meshes[b].n_vertices == len(true)  # SSM vertex order, the bone alone
        assert rms < 0.2 * mean_rms, (b, mean_rms, rms)
        for f in res.poses:
            px = _image_offset_px(sequence, res, f, b)
            print(f"  frame {f}: mean image offset {px:.2f} px")
            assert px < 3.0, (b, f, px)  # 320 x 240 frames: ~0.8 mm per pixel at the knee
    # one stream: stage 1 and shape iterations, costs reported, shape parameters included
    assert any(p.stage.startswith("stage 1 frame") for p in log.reports)
    shape = [p for p in log.reports if p.stage.startswith("joint")]
    assert shape and all(p.shape_params is not None for p in shape)
    assert res.history[-1]["cost"] < res.history[0]["cost"]
    assert {"stage1", "joint", "total"} <= set(res.timings)


@pytest.mark.network
def test_cancel_stops_within_one_iteration_with_the_best_so_far(sequence):
    token = CancelToken()
    seen = []

    def callback(p):
        seen.append(p)
        if p.stage.startswith("joint"):
            token.cancel()

    with pytest.raises(Cancelled) as info:
        reconstruct_sequence(sequence["models"], sequence["views"], sequence["init"], callback=callback, cancel=token,
                             stage1=False)
    partial = info.value.partial
    assert isinstance(partial, ReconstructionResult) and partial.cancelled
    joint = [p for p in seen if p.stage.startswith("joint")]
    assert len(joint) == 1  # nothing ran after the iteration that set the token
    assert set(partial.meshes) == {"femur", "tibia"} and sorted(partial.poses) == sorted(sequence["init"])
    assert np.isfinite(partial.cost)


def test_no_frames_is_an_error():
    pca, base = _toy_pca()
    mesh = SurfaceMesh(base, np.array([[0, 1, 2], [0, 2, 3]]))
    model = pca_shape_model(pca, mesh.faces)
    with pytest.raises(ValueError, match="no frames"):
        reconstruct_sequence({"femur": model}, {}, {})


@pytest.mark.network
def test_the_papers_alternation_with_pattern_search_lowers_the_cost(sequence):
    f = sorted(sequence["init"])[0]
    log = ProgressLog()
    opts = ReconstructionOptions(strategy="alternate", shape_optimiser="pattern", rounds=1, max_iterations=1,
                                 truncations_px=(5.0,))
    res = reconstruct_sequence(sequence["models"], {f: sequence["views"][f]}, {f: sequence["init"][f]}, options=opts,
                               callback=log, stage1=False)
    polls = [p for p in log.reports if "poll" in p.stage]
    assert polls and all(p.shape_params is not None for p in polls)
    assert min(p.cost for p in polls) < log.reports[0].cost  # the first report: the start (mean shape)
    assert any(np.any(z != 0) for z in res.z.values())


@pytest.mark.network
def test_the_profile_edge_offset_model_refines_the_joint_stage(sequence):
    """``edge_offset_model="profile"``: per-point offsets fixed at the joint stage's result, then more
    passes at the final truncation; the reconstruction stays as accurate as with the constant."""
    opts = ReconstructionOptions(edge_offset_model="profile", edge_offset_rounds=1)
    res = reconstruct_sequence(sequence["models"], sequence["views"], sequence["init"], options=opts)
    stages = [h["stage"] for h in res.history]
    fixed = stages.index("joint round 1 edge-offset profile 1 (offsets fixed)")
    assert fixed > max(i for i, s in enumerate(stages) if s.startswith("joint round 1 trunc 3px"))
    for b, model in sequence["models"].items():
        true = sequence["true"][b].vertices
        assert _rms(res.meshes[b].vertices, true) < 0.2 * _rms(model.template.vertices[: len(true)], true)
    with pytest.raises(ValueError, match="edge_offset_model"):
        ReconstructionOptions(edge_offset_model="ridge")
