"""The command line, driven the way a user drives it."""

import json

import numpy as np
import pytest

from sessions.images import read_image
from viewer.cli import main

KNEEL_POSES = {
    # frame: (femoral component, tibial component) JT_EULER_312 from poses/*.jts
    "0160": ("18.52191,19.69514,-1027.713,-26.69708,-7.419319,-0.2587041", "52.37997,13.54817,-1028.196,80.8777,0.1397003,14.1015"),
    "0170": ("19.01747,20.15555,-1026.732,-27.37827,-7.56846,-0.2358893", "52.89906,13.83701,-1027.196,80.72131,0.1058031,14.13921"),
}


def _iou(a, b):
    return (a & b).sum() / (a | b).sum()


@pytest.mark.realdata
@pytest.mark.parametrize("frame", sorted(KNEEL_POSES))
@pytest.mark.parametrize("component, model, label", [(0, "KR_right_7_fem.stl", "fem"), (1, "KR_right_6_tib.stl", "tib")])
def test_overlay_mask_reproduces_the_real_jointtrack_labels(shared_data, tmp_path, frame, component, model, label):
    root = shared_data / "jointtrack-kneel1"
    out, mask_out = tmp_path / "overlay.png", tmp_path / "mask.png"
    code = main([
        "overlay", str(root / "images" / f"AT_K1_V1_{frame}.tif"), "--calibration", str(root / "calibration.txt"),
        "--model", str(root / "models" / model), "--pose", KNEEL_POSES[frame][component],
        "--out", str(out), "--mask-out", str(mask_out),
    ])
    assert code == 0
    mask = read_image(mask_out) > 0
    truth = read_image(root / "labels" / f"AT_K1_V1_{frame}_label_{label}.tif") > 0
    assert mask.shape == truth.shape == (1024, 1024)
    assert _iou(mask, truth) >= 0.93
    overlay = read_image(out)  # grey view of an RGB overlay: contour pixels differ from the frame
    assert overlay.shape == (1024, 1024)


@pytest.mark.realdata
def test_overlay_of_both_components_draws_both_colours(shared_data, tmp_path):
    import cv2

    root = shared_data / "jointtrack-kneel1"
    out = tmp_path / "both.png"
    assert main([
        "overlay", str(root / "images" / "AT_K1_V1_0160.tif"), "--calibration", str(root / "calibration.txt"),
        "--model", str(root / "models" / "KR_right_7_fem.stl"), "--pose", KNEEL_POSES["0160"][0],
        "--model", str(root / "models" / "KR_right_6_tib.stl"), "--pose", KNEEL_POSES["0160"][1],
        "--out", str(out),
    ]) == 0
    rgb = cv2.imread(str(out))[..., ::-1]
    from recon.overlay import BONE_COLOURS

    for bone in ("femur", "tibia"):
        colour = np.array(BONE_COLOURS[bone])
        # anti-aliased lines blend with the frame: count pixels near the bone's colour
        near = np.linalg.norm(rgb.astype(float) - colour, axis=2) < 60
        assert near.sum() > 200, bone


@pytest.mark.realdata
def test_overlay_with_a_mayacam_calibration(shared_data, tmp_path):
    """A MayaCam pose is model -> that camera's OpenCV frame (biplane README conventions)."""
    from recon.pose import Pose

    root = shared_data / "jointtrack-subject0-biplane"
    x, y, z, zr, xr, yr = 52.089624, -3.275512, -1316.467, 1.7735997, 24.352573, -1.623054
    # *_fem_poses.jts: z_rot, y_rot in radians, x_rot in degrees; X_cam = R X + (x, -y, -z)
    pose = Pose.from_jt_euler312(x, -y, -z, np.degrees(zr), xr, np.degrees(yr))
    mask_out = tmp_path / "mask.png"
    assert main([
        "overlay", str(root / "cam1" / "000000.tif"), "--calibration", str(root / "calibration" / "Camcal1.txt"),
        "--model", str(root / "models" / "femur0.stl"), "--pose", ",".join(f"{v:.9g}" for v in pose.as_jt_euler312()),
        "--out", str(tmp_path / "o.png"), "--mask-out", str(mask_out),
    ]) == 0
    truth = read_image(root / "masks" / "cam1" / "fem_k000.jpeg") > 127
    assert _iou(read_image(mask_out) > 0, truth) >= 0.93


@pytest.mark.realdata
def test_info_prints_jointtrack_calibration_numbers(shared_data, capsys):
    assert main(["info", str(shared_data / "jointtrack-kneel1" / "calibration.txt")]) == 0
    out = capsys.readouterr().out
    assert "principal distance mm: 1198" in out
    assert "principal point mm: 0, 0" in out
    assert "pixel pitch mm: 0.373" in out
    assert main(["info", "--json", str(shared_data / "jointtrack-kneel1" / "models" / "KR_right_7_fem.stl")]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["kind"] == "model" and info["closed"] is True
    assert main(["info", str(shared_data / "jointtrack-kneel1" / "images" / "AT_K1_V1_0160.tif")]) == 0
    assert "width: 1024" in capsys.readouterr().out


def test_bad_inputs_give_one_clear_line_and_exit_2(tmp_path, capsys):
    cal = tmp_path / "cal.txt"
    cal.write_text("JT_INTCALIB\n1198\n0\n0\nnan\n")
    image = tmp_path / "f.png"
    from sessions.images import write_image

    write_image(image, np.zeros((64, 64), np.uint8))
    model = tmp_path / "m.stl"
    import trimesh

    trimesh.creation.icosphere(radius=20).export(model)
    args = ["overlay", str(image), "--calibration", str(cal), "--model", str(model), "--pose", "0,0,-1000,0,0,0",
            "--out", str(tmp_path / "o.png")]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert str(cal) in err and "pixel pitch" in err and "finite" in err
    assert not (tmp_path / "o.png").exists()

    cal.write_text("JT_INTCALIB\n1198\n0\n0\n0.373\n")
    bad_pose = args[:]
    bad_pose[bad_pose.index("--pose") + 1] = "1,2,3"
    assert main(bad_pose) == 2
    assert "6 comma-separated numbers" in capsys.readouterr().err

    image.write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    assert main(args) == 2
    assert "truncated" in capsys.readouterr().err

    assert main(["info", str(tmp_path / "missing.stl")]) == 2
    assert "missing.stl" in capsys.readouterr().err


def test_negative_pose_values_are_accepted_after_the_flag(tmp_path):
    import trimesh

    from sessions.images import write_image

    image = write_image(tmp_path / "f.png", np.full((200, 200), 128, np.uint8))
    cal = tmp_path / "cal.txt"
    cal.write_text("JT_INTCALIB\n1000\n0\n0\n0.5\n")
    model = tmp_path / "ball.stl"
    trimesh.creation.icosphere(radius=15).export(model)
    mask = tmp_path / "mask.png"
    assert main(["overlay", str(image), "--calibration", str(cal), "--model", str(model),
                 "--pose", "-10,5,-800,0,0,0", "--out", str(tmp_path / "o.png"), "--mask-out", str(mask)]) == 0
    m = read_image(mask) > 0
    rows, cols = np.nonzero(m)
    # x = -10 mm at 800 mm with f = 2000 px moves the ball 25 px left of centre (99.5)
    assert cols.mean() == pytest.approx(99.5 - 25.0, abs=0.5)
    assert rows.mean() == pytest.approx(99.5 - 12.5, abs=0.5)  # y up in the JointTrack frame


@pytest.mark.network
def test_synth_command_writes_a_study_whose_truth_overlays_its_frames(tmp_path, capsys):
    from recon.camera import rebase_to_first_camera
    from recon.pose import Pose
    from recon.render import silhouette_mask
    from sessions.calibration import read_calibration
    from sessions.models import load_mesh

    out = tmp_path / "study"
    assert main(["synth", "--subject", "5", "--motion", "dkb", "--frames", "3", "--views", "2", "--flat",
                 "--width", "320", "--height", "240", "--out", str(out)]) == 0
    truth = json.loads((out / "truth.json").read_text())
    assert truth["subject"] == 5 and truth["views"] == 2 and len(truth["frames"]) == 3
    cams = rebase_to_first_camera([read_calibration(out / "calibration" / f"{c}.txt", name=c) for c in ("cam1", "cam2")])
    femur = load_mesh(out / "models" / "femur.ply", require_closed=True)
    for frame in truth["frames"]:
        pose = Pose(np.array(frame["poses"]["femur"]))
        for cam in cams:
            image = read_image(out / frame["files"][cam.name])
            dark = image < image.max() - 10  # flat mode: bone is the darker of two levels
            mask = silhouette_mask(femur, pose, cam)
            assert (mask & dark).sum() / mask.sum() > 0.97
    assert main(["info", str(out)]) == 0
    assert "synthetic study" in capsys.readouterr().out


@pytest.mark.network
def test_info_describes_a_study_folder(tmp_path, capsys):
    assert main(["demo", "--terminal", "--out", str(tmp_path), "--frames", "3"]) == 0
    capsys.readouterr()
    assert main(["info", "--json", str(tmp_path / "session")]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["kind"] == "fluorokin study"
