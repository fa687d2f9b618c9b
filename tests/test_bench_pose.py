"""recon.accuracy (pose errors, starts, bias/precision, t-test, edge offsets) and `fluorokin bench pose`."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats
from scipy.spatial.transform import Rotation

from recon.accuracy import (
    DOFS, FLUOROSCOPIC_FROM_CAMERA, bias_precision, edge_offsets_px, one_sample_t_test, perturbed_pose, pose_errors,
)
from recon.costs import frame_evidence
from recon.mesh import SurfaceMesh
from recon.pose import Pose
from recon.synth import SynthSettings, flat_image, fluoroscope_cameras

small = st.floats(-0.2, 0.2, allow_nan=False)
mm = st.floats(-30.0, 30.0, allow_nan=False)


def _truth(seed: int) -> Pose:
    rng = np.random.default_rng(seed)
    return Pose.from_rt(Rotation.random(random_state=seed).as_matrix(), rng.uniform(-50, 50, 3) + [0, 0, 800])


# -- pose errors -------------------------------------------------------------------------------
def test_pose_errors_in_the_fluoroscopic_frame():
    truth = _truth(1)
    assert np.allclose(pose_errors(truth, truth), 0.0)
    # 5 mm further along the beam (OpenCV +z, away from the source) is z = -5 (into the image plane)
    moved = Pose.from_rt(truth.rotation, truth.translation_mm + [1.0, 2.0, 5.0])
    assert np.allclose(pose_errors(moved, truth), [1.0, -2.0, -5.0, 0, 0, 0])
    # 2 deg about the camera's z axis (the line of sight), through the model origin
    r = Rotation.from_rotvec([0, 0, math.radians(2.0)]).as_matrix()
    turned = Pose.from_rt(r @ truth.rotation, truth.translation_mm)
    assert np.allclose(pose_errors(turned, truth), [0, 0, 0, 0, 0, -2.0])
    # the error of another model point includes the rotation's lever arm
    e = pose_errors(turned, truth, point_model=truth.rotation.T @ [100.0, 0, 0])
    assert e[1] == pytest.approx(-100 * math.sin(math.radians(2.0)), abs=1e-6)


@settings(max_examples=50, deadline=None)
@given(rx=small, ry=small, rz=small, tx=mm, ty=mm, tz=mm, seed=st.integers(0, 1000))
def test_pose_errors_recover_a_known_perturbation(rx, ry, rz, tx, ty, tz, seed):
    truth = _truth(seed)
    rv = np.array([rx, ry, rz])
    r = Rotation.from_rotvec(rv).as_matrix() @ truth.rotation
    est = Pose.from_rt(r, truth.translation_mm + [tx, ty, tz])  # the model origin moves by (tx, ty, tz)
    a = FLUOROSCOPIC_FROM_CAMERA
    assert np.allclose(pose_errors(est, truth), np.concatenate([a @ [tx, ty, tz], np.degrees(a @ rv)]), atol=1e-7)
    # swapping estimate and truth reverses the errors to first order
    back = pose_errors(truth, est)
    assert np.allclose(back[:3], -(a @ [tx, ty, tz]) , atol=1e-7)
    assert np.allclose(back[3:], -np.degrees(a @ rv), atol=1e-7)


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_perturbed_starts_stay_in_their_ranges(seed):
    truth = _truth(seed % 97)
    start = perturbed_pose(truth, np.random.default_rng(seed))
    rv = np.degrees(Rotation.from_matrix(start.rotation @ truth.rotation.T).as_rotvec())
    dt = start.translation_mm - truth.translation_mm  # the model origin's displacement (camera axes)
    assert np.all(np.abs(rv) <= 4.0 + 1e-9)
    assert np.all(np.abs(dt) <= np.array([3.0, 3.0, 20.0]) + 1e-9)
    # and the same seed gives the same start
    assert np.allclose(perturbed_pose(truth, np.random.default_rng(seed)).matrix, start.matrix)


# -- bias, precision, t-test -------------------------------------------------------------------
def test_bias_precision_on_known_numbers():
    e = np.zeros((3, 6))
    e[:, 0] = [1.0, 2.0, 3.0]
    e[:, 2] = [-5.0, -5.2, -4.8]
    e[:, 5] = [0.0, np.nan, 0.0]
    out = bias_precision(e)
    assert list(out) == list(DOFS)
    x = out["x_mm"]
    assert x["n"] == 3 and x["bias"] == pytest.approx(2.0) and x["precision"] == pytest.approx(1.0)
    assert x["rms"] == pytest.approx(math.sqrt(14.0 / 3.0))
    assert x["t"] == pytest.approx(2.0 * math.sqrt(3.0)) and x["p"] == pytest.approx(0.0742, abs=1e-3)
    assert not x["significant"]  # p = 0.074 > 0.05
    z = out["z_mm"]
    assert z["bias"] == pytest.approx(-5.0) and z["precision"] == pytest.approx(0.2) and z["significant"]
    assert out["y_mm"]["t"] == 0.0 and out["y_mm"]["p"] == 1.0 and not out["y_mm"]["significant"]
    assert out["rz_deg"]["n"] == 2  # the NaN row is left out of that column only
    with pytest.raises(ValueError, match="columns"):
        bias_precision(np.zeros((3, 5)))


def test_t_test_degenerate_cases():
    assert all(math.isnan(v) for v in one_sample_t_test([1.0]))
    assert one_sample_t_test([0.0, 0.0, 0.0]) == (0.0, 1.0)
    t, p = one_sample_t_test([-0.3, -0.3, -0.3])
    assert t == -math.inf and p == 0.0


@settings(max_examples=60, deadline=None)
@given(values=st.lists(st.floats(-100, 100, allow_nan=False), min_size=2, max_size=40),
       shift=st.floats(-10, 10, allow_nan=False))
def test_t_test_matches_scipy_and_precision_ignores_a_shift(values, shift):
    x = np.asarray(values)
    if x.std() < 1e-6:
        return
    t, p = one_sample_t_test(x)
    ref = stats.ttest_1samp(x, 0.0)
    assert t == pytest.approx(float(ref.statistic), rel=1e-9, abs=1e-9)
    assert p == pytest.approx(float(ref.pvalue), rel=1e-6, abs=1e-12)
    a = bias_precision(x, ("v",))["v"]
    b = bias_precision(x + shift, ("v",))["v"]
    assert b["bias"] == pytest.approx(a["bias"] + shift, abs=1e-9)
    assert b["precision"] == pytest.approx(a["precision"], rel=1e-6, abs=1e-9)
    assert a["significant"] == (p < 0.05)


# -- edge offsets ------------------------------------------------------------------------------
def test_edge_offsets_of_a_sharp_and_of_a_shrunken_outline():
    cam = fluoroscope_cameras(1)[0]
    tm = trimesh.creation.icosphere(subdivisions=4, radius=30.0)
    sphere = SurfaceMesh(tm.vertices, tm.faces, name="sphere")
    pose = Pose.from_rt(np.eye(3), [0.0, 0.0, 800.0])
    radius_px = cam.fx * 30.0 / 800.0
    for scale, expected in ((1.0, 0.0), (0.98, 0.02 * radius_px)):
        drawn = SurfaceMesh(scale * sphere.vertices, sphere.faces, name="drawn")
        image = flat_image([(drawn, pose)], cam, SynthSettings(flat=True)).image
        off = edge_offsets_px(sphere, pose, frame_evidence(image, cam))
        assert len(off) > 100
        assert np.median(off) == pytest.approx(expected, abs=0.25), (scale, np.median(off))


# -- the command -------------------------------------------------------------------------------
@pytest.mark.network
def test_bench_pose_command_end_to_end(tmp_path, population, capsys):
    from viewer.cli import main

    out = tmp_path / "pose.json"
    rc = main(["bench", "pose", "--images", "2", "--sets", "2", "--methods", "lm", "--views", "1",
               "--track-frames", "3", "--runs", "2", "--calibration-images", "2", "--out", str(out)])
    printed = capsys.readouterr().out
    assert rc == 0
    report = json.loads(out.read_text())
    for key in ("machine", "accuracy", "edge_offset_calibration", "edge_bias", "speed", "targets", "results",
                "error_frame", "fregly_table2", "seconds"):
        assert key in report, key
    row = report["accuracy"]["2/1"]["lm"]
    for bone in ("femur", "tibia"):
        r = row[bone]
        assert r["n"] == 2 and len(r["errors"]) == 2
        assert set(r["dofs"]) == set(DOFS)
        for d in DOFS:
            assert {"bias", "precision", "significant", "p"} <= set(r["dofs"][d])
        assert r["median_ms_per_evaluation"] > 0
    cal = report["edge_offset_calibration"]
    assert 0.8 < cal["attenuated"]["outline_median_px"] < 1.8 and abs(cal["flat"]["outline_median_px"]) < 0.3
    assert set(cal["attenuated"]["edge_offset_px"]) == {"femur", "tibia"}
    (section,) = report["edge_bias"]
    assert section["set"] == "2" and len(section["variants"]) == 6
    assert any("per-point profile model" in label for label in section["variants"])
    assert cal["attenuated"]["edge_offset_model"] == "profile" and cal["flat"]["edge_offset_model"] == "constant"
    sp = report["speed"]
    assert sp["frames"] == 3 and set(sp["neighbour_ms"]) == {"femur", "tibia"}
    names = [t["target"] for t in report["targets"]]
    assert any("set 2 single-plane femur out-of-plane precision" in n for n in names)
    assert any("neighbour" in n for n in names) and any("track 3 frames" in n for n in names)
    md = out.with_suffix(".md").read_text()
    for text in ("## Targets", "## Edge bias", "Fregly 2005 Table 2 set 2", "| lm | femur | 2 |", "## Speed"):
        assert text in md and text in printed, text


def test_bench_pose_bad_options_are_one_line_errors(capsys):
    from viewer.cli import main

    assert main(["bench", "pose", "--sets", "4"]) == 2
    assert "--sets must be a comma-separated subset of 1, 2, 3" in capsys.readouterr().err
    assert main(["bench", "pose", "--images", "1"]) == 2
    assert "--images must be at least 2" in capsys.readouterr().err
    assert main(["bench", "pose", "--methods", "simplex"]) == 2
    assert "--methods" in capsys.readouterr().err


def test_bench_out_must_be_a_file_name_checked_before_the_run(tmp_path, capsys):
    """A folder (or a file in a missing folder) as --out is refused up front: a benchmark can run
    for an hour, and its report must have somewhere to go."""
    from viewer.cli import main

    assert main(["bench", "pose", "--out", str(tmp_path)]) == 2
    assert "give the report's file name" in capsys.readouterr().err
    assert main(["bench", "pose", "--out", str(tmp_path / "missing" / "r.json")]) == 2
    assert "give the report's file name" in capsys.readouterr().err
