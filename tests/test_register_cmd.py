"""``fluorokin register`` end to end on synthetic files (image, MayaCam calibration, STL)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import trimesh

from recon.camera import Camera
from recon.mesh import SurfaceMesh
from recon.pose import Pose, pose_distance
from recon.render import silhouette_mask
from sessions.calibration import write_calibration
from sessions.images import write_image
from sessions.models import save_mesh
from viewer.cli import main

W, H = 400, 360


def _object(offset=(0.0, 0.0, 0.0)) -> SurfaceMesh:
    a = trimesh.creation.box((40, 20, 12))
    b = trimesh.creation.box((12, 30, 12))
    b.apply_translation((14, 22, 0))
    c = trimesh.creation.icosphere(3, 9)
    c.apply_translation((-15, -5, 8))
    m = trimesh.util.concatenate([a, b, c])
    return SurfaceMesh(np.asarray(m.vertices) + offset, np.asarray(m.faces))


def _cameras():
    cam1 = Camera(width=W, height=H, fx=2600.0, fy=2600.0, cx=205.0, cy=172.0, name="cam1")
    r = cv2.Rodrigues(np.array([0.0, np.radians(80.0), 0.0]))[0]
    m = np.eye(4)
    m[:3, :3] = r.T
    m[:3, 3] = -r.T @ np.array([0.0, 0.0, 800.0]) + np.array([0.0, 0.0, 800.0])
    # a world frame that is not camera 1's: the command must rebase to camera 1
    world = np.eye(4)
    world[:3, :3] = cv2.Rodrigues(np.array([0.2, -0.1, 0.3]))[0]
    world[:3, 3] = [10.0, -20.0, 5.0]
    return cam1.with_world_to_camera(cam1.world_to_camera @ world), Camera(
        width=W, height=H, fx=2500.0, fy=2500.0, cx=195.0, cy=182.0, world_to_camera=m @ world, name="cam2")


def _frame(meshes_poses, camera_in_cam1_frame) -> np.ndarray:
    t = np.zeros((H, W), np.float32)
    for mesh, pose in meshes_poses:
        t += silhouette_mask(mesh, pose, camera_in_cam1_frame) * np.float32(20.0)
    img = cv2.GaussianBlur((40.0 + 180.0 * np.exp(-0.1 * t)).astype(np.float32), (0, 0), 1.0)
    return np.clip(img, 0, 255).astype(np.uint8)


TRUTH = Pose.from_jt_euler312(4.0, -3.0, 800.0, 20.0, 35.0, -25.0)
TRUTH_B = Pose.from_jt_euler312(4.0, -3.0, 800.0, 25.0, 30.0, -20.0)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    from recon.camera import rebase_to_first_camera

    d = tmp_path_factory.mktemp("register_cmd")
    cam1, cam2 = _cameras()
    local = rebase_to_first_camera([cam1, cam2])  # poses are model -> camera 1
    a, b = _object(), _object(offset=(0.0, -55.0, 0.0))
    save_mesh(d / "femur.stl", a)
    save_mesh(d / "tibia.stl", b)
    write_calibration(d / "cam1.txt", cam1)
    write_calibration(d / "cam2.txt", cam2)
    for i, cam in enumerate(local):
        write_image(d / f"one{i + 1}.png", _frame([(a, TRUTH)], cam))
        write_image(d / f"two{i + 1}.png", _frame([(a, TRUTH), (b, TRUTH_B)], cam))
    write_image(d / "blank.png", np.full((H, W), 128, np.uint8))
    write_image(d / "small.png", np.full((H - 10, W), 128, np.uint8))
    return d


def _init(pose: Pose, delta) -> str:
    return ",".join(f"{v:.4f}" for v in pose.as_jt_euler312() + np.asarray(delta, float))


def _pose(values) -> Pose:
    return Pose.from_jt_euler312(*values)


def test_single_plane_command_writes_the_result(files, capsys):
    out = files / "r1.json"
    rc = main(["register", str(files / "one1.png"), "--calibration", str(files / "cam1.txt"),
               "--model", str(files / "femur.stl"), "--init", _init(TRUTH, [1.5, -1.0, 12.0, 2.0, -2.5, 3.0]),
               "--out", str(out)])
    assert rc == 0
    res = json.loads(out.read_text())
    for key in ("pose_jts", "matrix", "cost", "iterations", "seconds"):
        assert key in res
    assert "scale" not in res
    assert len(res["pose_jts"]) == 6 and np.asarray(res["matrix"]).shape == (4, 4)
    assert np.allclose(_pose(res["pose_jts"]).matrix, res["matrix"], atol=1e-9)
    # single plane: in-plane accurate, depth the weak direction
    got = _pose(res["pose_jts"])
    assert pose_distance(got, TRUTH)[1] < 1.0
    assert abs(got.translation_mm[0] - TRUTH.translation_mm[0]) < 0.5
    assert res["flags"] == [] and res["converged"]
    assert "wrote" in capsys.readouterr().out


def test_edge_offset_model_through_the_command(tmp_path, population, capsys):
    """--edge-offset-model profile on an attenuated synthetic femur frame (a `fluorokin synth`
    study's files), from the issue's start range."""
    from sessions.synth_study import write_synth_study

    study = write_synth_study(tmp_path / "study", subject=3, motion="random", frames=1, views=1, seed=3,
                              populations=population)
    frame = json.loads((study / "truth.json").read_text())["frames"][0]
    truth = Pose(np.array(frame["poses"]["femur"]))
    out = tmp_path / "r.json"
    args = ["register", str(study / frame["files"]["cam1"]), "--calibration", str(study / "calibration" / "cam1.txt"),
            "--model", str(study / "models" / "femur.ply"), "--init", _init(truth, [2.0, -2.0, 15.0, 3.0, -3.0, 2.0]),
            "--out", str(out), "--edge-offset", "1.5"]
    assert main(args + ["--edge-offset-model", "profile"]) == 0
    res = json.loads(out.read_text())
    assert res["starts"][res["best_start"]]["label"] == "edge-offset profile"
    got = _pose(res["pose_jts"])
    assert pose_distance(got, truth)[1] < 1.0
    assert np.abs(got.translation_mm[:2] - truth.translation_mm[:2]).max() < 0.5
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:  # argparse's own usage error
        main(args + ["--edge-offset-model", "curvature"])
    assert exc.value.code == 2 and "curvature" in capsys.readouterr().err


def test_cubic_method_through_the_command(files):
    """--method cubic (Fregly's univariate cubic-fit search) from the issue's start range, next to
    --method lm from the same start."""
    init = _init(TRUTH, [2.5, -2.0, 18.0, 3.5, -3.0, 3.0])
    got = {}
    for method in ("cubic", "lm"):
        out = files / f"r-{method}.json"
        rc = main(["register", str(files / "one1.png"), "--calibration", str(files / "cam1.txt"),
                   "--model", str(files / "femur.stl"), "--init", init, "--out", str(out),
                   "--method", method, "--starts", "single", "--edge-offset", "0"])
        assert rc == 0
        res = json.loads(out.read_text())
        assert res["method"] == method and res["converged"] and res["flags"] == []
        got[method] = res
    assert got["cubic"]["evaluations"] > 10 * got["lm"]["evaluations"]
    cubic, lm = _pose(got["cubic"]["pose_jts"]), _pose(got["lm"]["pose_jts"])
    assert pose_distance(cubic, TRUTH)[1] < 0.5
    assert abs(cubic.translation_mm[0] - TRUTH.translation_mm[0]) < 0.3
    assert abs(cubic.translation_mm[1] - TRUTH.translation_mm[1]) < 0.3
    assert got["cubic"]["cost"] < 1.5 * got["lm"]["cost"]
    assert pose_distance(cubic, lm)[1] < 0.5


def test_biplane_command_with_scale(files):
    # flat-shaded synthetic frames have unbiased edges: no edge-offset correction, so the
    # fitted scale must come out 1 (with the default 0.5 px correction it is ~1.006)
    out = files / "r2.json"
    rc = main(["register", str(files / "one1.png"), str(files / "one2.png"),
               "--calibration", str(files / "cam1.txt"), "--calibration2", str(files / "cam2.txt"),
               "--model", str(files / "femur.stl"), "--init", _init(TRUTH, [-2.0, 2.0, -15.0, -3.0, 3.0, 2.0]),
               "--out", str(out), "--scale", "--method", "lm", "--edge-offset", "0"])
    assert rc == 0
    res = json.loads(out.read_text())
    assert res["scale"] == pytest.approx(1.0, abs=0.005)
    dt, dr = pose_distance(_pose(res["pose_jts"]), TRUTH)
    assert dt < 0.3 and dr < 0.3
    assert set(res["std_jts"]) == {"x_mm", "y_mm", "z_mm", "z_rot_deg", "x_rot_deg", "y_rot_deg"}


def test_two_models_with_negative_init_values(files):
    out = files / "r3.json"
    neg = Pose.from_rt(TRUTH.rotation, TRUTH.translation_mm)  # x = 4 > 0: make one init value negative below
    rc = main(["register", str(files / "two1.png"), str(files / "two2.png"),
               "--calibration", str(files / "cam1.txt"), "--calibration2", str(files / "cam2.txt"),
               "--model", str(files / "femur.stl"), "--init", _init(neg, [-6.0, 1.0, 10.0, 2.0, 2.0, -2.0]),
               "--model", str(files / "tibia.stl"), "--init", _init(TRUTH_B, [1.0, -1.0, -10.0, -2.0, 2.0, 2.0]),
               "--out", str(out), "--edge-offset", "0"])
    assert rc == 0
    res = json.loads(out.read_text())
    assert [m["name"] for m in res["models"]] == ["femur", "tibia"]
    assert res["pose_jts"] == res["models"][0]["pose_jts"]
    for m, truth in zip(res["models"], (TRUTH, TRUTH_B)):
        dt, dr = pose_distance(_pose(m["pose_jts"]), truth)
        assert dt < 0.4 and dr < 0.4, (m["name"], dt, dr)
    assert "collision" in res["terms"]


@pytest.mark.parametrize("case, message", [
    ("size", "calibrated for"),
    ("outside", "outside the image"),
    ("blank", "no usable edges"),
    ("counts", "one --init per --model"),
    ("half-biplane", "one calibration per image"),
])
def test_bad_input_exits_2_with_a_clear_message(files, capsys, case, message):
    image, init = files / "one1.png", _init(TRUTH, np.zeros(6))
    extra = []
    if case == "size":
        image = files / "small.png"
    elif case == "outside":
        init = _init(TRUTH, [300.0, 0, 0, 0, 0, 0])
    elif case == "blank":
        image = files / "blank.png"
    elif case == "counts":
        extra = ["--init", init]
    elif case == "half-biplane":
        extra = ["--calibration2", str(files / "cam2.txt")]
    rc = main(["register", str(image), "--calibration", str(files / "cam1.txt"), "--model", str(files / "femur.stl"),
               "--init", init, "--out", str(files / f"bad-{case}.json"), *extra])
    assert rc == 2
    assert message in capsys.readouterr().err
    assert not (files / f"bad-{case}.json").exists()
