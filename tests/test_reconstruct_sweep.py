"""recon.reconstruct: the neighbour sweep between joint rounds (issue 4 item 3, ReconstructionOptions.neighbour_sweep).

A frame that the first pass tracked into another minimum (not an outlier: its cost is only a
little above its neighbours') keeps its wrong pose through the joint LM and the single-start
re-registration; the sweep re-registers it from its neighbour's pose and keeps the lower cost.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from _study_helpers import analyst_start
from recon.pose import Pose
from recon.reconstruct import ReconstructionOptions, reconstruct_sequence

SUBJECT = 26  # held out: never in training


@pytest.fixture(scope="module")
def still_knee(tmp_path_factory, population):
    """Three frames of one single-plane image (a knee held still) and the truth moved 2 mm / 2 deg as starts."""
    from recon.camera import rebase_to_first_camera
    from recon.costs import frame_evidence
    from sessions.calibration import read_calibration
    from sessions.images import read_image
    from sessions.models import load_mesh
    from sessions.reconstruct_cmd import shape_models_for
    from sessions.synth_study import write_synth_study

    out = write_synth_study(tmp_path_factory.mktemp("sweep") / "s", subject=SUBJECT, motion="dkb", frames=2, views=1,
                            seed=4, width=320, height=240, populations=population)
    truth = json.loads((out / "truth.json").read_text())
    cam = rebase_to_first_camera([read_calibration(out / "calibration" / "cam1.txt", name="cam1")])[0]
    means = {b: load_mesh(out / "models" / f"mean_{b}.ply") for b in ("femur", "tibia")}
    models, _ = shape_models_for(population, ("femur", "tibia"), "pca", means, exclude_subject=SUBJECT)
    fr = truth["frames"][-1]
    evidence = frame_evidence(read_image(out / fr["files"][cam.name]), cam)
    true = {b: Pose(np.array(fr["poses"][b])) for b in models}
    rng = np.random.default_rng(1)
    init = {}
    for f in range(3):
        init[f] = {}
        for b, p in true.items():
            init[f][b] = analyst_start(p, rng)
    # frame 1: the tibia turned half a turn about its long axis (a minimum of its own in one view)
    flip = np.eye(4)
    flip[:3, :3] = Rotation.from_rotvec([0.0, 0.0, np.pi]).as_matrix()
    init[1]["tibia"] = Pose(init[1]["tibia"].matrix @ flip)
    return {"models": models, "views": {f: [evidence] for f in range(3)}, "init": init, "true": true}


def _rotation_error_deg(a: Pose, b: Pose) -> float:
    r = a.rotation @ b.rotation.T
    return float(np.degrees(np.arccos(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0))))


@pytest.mark.network
def test_the_sweep_brings_a_frame_out_of_its_wrong_minimum(still_knee):
    # the outlier screen off: the sweep is for frames whose cost does not stand out
    base = dict(max_iterations=3, outlier_factor=1e9, outlier_min_cost=1e9, prior_weight=6e-3)
    runs = {}
    for sweep in (False, True):
        opts = ReconstructionOptions(neighbour_sweep=sweep, edge_offset_model="constant", **base)
        runs[sweep] = reconstruct_sequence(still_knee["models"], still_knee["views"], still_knee["init"],
                                           options=opts, stage1=False)
    err = {s: _rotation_error_deg(r.poses[1]["tibia"], still_knee["true"]["tibia"]) for s, r in runs.items()}
    print("tibia rotation error in frame 1 (deg): without sweep", round(err[False], 1), "with", round(err[True], 1),
          "cost", runs[False].cost, runs[True].cost)
    assert err[False] > 90.0  # without it the frame stays turned (the test can fail)
    assert err[True] < 10.0  # one 320x240 view, 3 iterations: the still frames' own error is ~6 deg
    assert runs[True].cost < runs[False].cost
    assert runs[True].timings.get("sweep", 0.0) > 0.0 and "sweep" not in runs[False].timings


@pytest.mark.network
def test_the_profile_edge_offsets_are_fixed_per_round_and_keep_the_answer(still_knee):
    opts = ReconstructionOptions(max_iterations=3, outlier_factor=1e9, outlier_min_cost=1e9, prior_weight=6e-3,
                                 edge_offset_model="profile")
    res = reconstruct_sequence(still_knee["models"], still_knee["views"], still_knee["init"], options=opts,
                               stage1=False)
    assert res.timings.get("edge_offsets", 0.0) > 0.0  # fixed after each joint round, then refined
    errors = [_rotation_error_deg(res.poses[f]["tibia"], still_knee["true"]["tibia"]) for f in range(3)]
    print("tibia rotation errors (deg)", np.round(errors, 1))
    assert max(errors) < 10.0


def test_the_edge_offset_model_is_checked():
    with pytest.raises(ValueError, match="edge_offset_model"):
        ReconstructionOptions(edge_offset_model="ridge")
    opts = ReconstructionOptions()  # the defaults: one view sweeps; every reconstruction (bone) uses the profile
    assert opts.sweep_for(1) and not opts.sweep_for(2)
    assert opts.edge_offset_model == "profile"
    with pytest.raises(ValueError, match="edge_offset_rounds"):
        ReconstructionOptions(edge_offset_rounds=0)
    assert not ReconstructionOptions(neighbour_sweep=False).sweep_for(1)
