"""``fluorokin calibrate``, the distortion-model file, and distortion stored with a study's cameras."""

from __future__ import annotations

import json

import numpy as np
import pytest

from recon.distortion import warp_error_px
from sessions.calibration import (
    CalibrationFileError, calibration_info, distortion_path_for, parse_grid_spec, read_calibration, read_cube_spec,
    read_distortion, write_cube_spec, write_distortion, write_mayacam,
)
from sessions.images import write_image
from viewer.cli import main

from _marker_helpers import PINCUSHION, grid_scene, nominal_camera, rig_scene


def _run(capsys, *argv):
    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.fixture(scope="module")
def single(tmp_path_factory):
    """A grid image of camera 1 and its pinhole intrinsics as files."""
    d = tmp_path_factory.mktemp("single")
    scene = grid_scene(True)
    grid = write_image(d / "grid.png", scene.image)
    intr = write_mayacam(d / "pinhole.txt", scene.camera.with_distortion(None))
    return d, grid, intr, scene


def test_single_camera_distortion_and_intrinsics(single, capsys, tmp_path):
    d, grid, intr, scene = single
    out = tmp_path / "cal" / "cam1.txt"
    code, stdout, err = _run(capsys, "calibrate", grid, "--grid", "40x40@15", "--intrinsics", intr, "--out", out,
                             "--report", tmp_path / "report.json")
    assert code == 0, err
    assert "beads found, 165 on a 11 x 15 lattice" in stdout
    dist_file = distortion_path_for(out)
    assert out.is_file() and dist_file.is_file()
    # the calibration is read with its distortion, wherever calibrations are read
    cam = read_calibration(out)
    assert cam.distortion.k1 == pytest.approx(PINCUSHION.k1, rel=0.05)
    assert warp_error_px(cam.undistort_pixels, scene.camera)["rms_px"] < 0.05
    assert read_calibration(out, distortion=None).distortion is None
    info = calibration_info(dist_file)
    assert info["format"] == "fluorokin distortion model" and info["warp_rms_px"] < 0.1
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["cameras"]["cam1"]["per_image"][0]["beads_matched"] == 165
    with pytest.raises(CalibrationFileError, match="a distortion model, not a camera calibration"):
        read_calibration(dist_file)


def test_distortion_file_round_trip_and_errors(single, tmp_path):
    from recon.beads import detect_beads
    from recon.distortion import fit_grid_distortion

    _, _, _, scene = single
    cal = fit_grid_distortion([detect_beads(scene.image)], parse_grid_spec("40x40@15mm"),
                              image_size=scene.camera.image_size, camera=scene.camera.with_distortion(None), method="lwm")
    path = write_distortion(tmp_path / "x.distortion.json", cal, "cam1")
    back = read_distortion(path)
    p = np.random.default_rng(0).uniform([0, 0], [639, 479], (50, 2))
    assert np.allclose(back.warp.undistort_points(p), cal.warp.undistort_points(p), atol=1e-9)
    assert back.brown == cal.brown and back.grid == cal.grid
    d = json.loads(path.read_text())
    d["warp"]["method"] = "magic"
    (tmp_path / "bad.json").write_text(json.dumps(d))
    with pytest.raises(CalibrationFileError, match="warp method 'magic'"):
        read_distortion(tmp_path / "bad.json")
    with pytest.raises(CalibrationFileError, match="ROWSxCOLS@PITCH_MM"):
        parse_grid_spec("eleven by fifteen")


def test_biplane_cube_calibration_through_the_cli(capsys, tmp_path):
    rig = rig_scene()
    grids, args = [], []
    for k, cam in enumerate(rig.cameras):
        g = write_image(tmp_path / f"grid{k + 1}.png", rig.grid_images[k])
        c = write_image(tmp_path / f"cube{k + 1}.png", rig.cube_images[k])
        init = write_mayacam(tmp_path / f"nominal{k + 1}.txt", nominal_camera(cam, rig.object_to_world))
        grids.append(f"{cam.name}={g}")
        args += ["--cube-image", f"{cam.name}={c}", "--init", f"{cam.name}={init}"]
    args = grids + args
    cube = write_cube_spec(tmp_path / "cube.json", rig.points_object, 2.0)
    out = tmp_path / "rig"
    code, stdout, err = _run(capsys, "calibrate", *args, "--grid", "40x40@15", "--cube", cube, "--out", out,
                             "--square-pixels", "--report", tmp_path / "r.json")
    assert code == 0, err
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["biplane"]["rms_px"] < 0.1
    cams = [read_calibration(out / f"{c.name}.txt", name=c.name) for c in rig.cameras]
    assert np.allclose(cams[0].world_to_camera, np.eye(4), atol=1e-9)
    # 3-D accuracy: points observed by the true (distorted) cameras, triangulated with the calibration
    from recon.markers import triangulate

    true_to_cal = np.array(report["biplane"]["object_to_world"]) @ np.linalg.inv(rig.object_to_world)
    pts = np.array([0.0, 0.0, 800.0]) + np.random.default_rng(1).uniform(-50, 50, (100, 3))
    obs = np.stack([c.project(pts) for c in rig.cameras], axis=1)
    rec, _ = triangulate(cams, obs)
    expect = pts @ true_to_cal[:3, :3].T + true_to_cal[:3, 3]
    assert np.sqrt(np.mean(np.sum((rec - expect) ** 2, axis=1))) < 0.3
    assert read_cube_spec(cube)[0].shape == (40, 3)


def test_distortion_stored_and_applied_in_a_study(single, capsys, tmp_path):
    from sessions.imports import create_study
    from sessions.store import Study, StudyError

    d, grid, intr, scene = single
    frames = tmp_path / "frames"
    frames.mkdir()
    for i in range(2):
        write_image(frames / f"f{i}.png", scene.image)
    study_dir = tmp_path / "study"
    create_study(study_dir, {"cam1": frames}, {"cam1": intr}).close()
    with Study.open(study_dir) as st:
        assert st.camera("cam1").distortion is None
    code, stdout, err = _run(capsys, "calibrate", grid, "--grid", "40x40@15", "--out", tmp_path / "c" / "cam1.txt",
                             "--study", study_dir)
    assert code == 0, err
    assert "no intrinsics known" in stdout  # grid only: the distortion file, no MayaCam
    assert (tmp_path / "c" / "cam1.distortion.json").is_file() and not (tmp_path / "c" / "cam1.txt").exists()
    with Study.open(study_dir) as st:
        cam = st.camera("cam1")
        assert cam.distortion.k1 == pytest.approx(PINCUSHION.k1, rel=0.05)  # refitted for the study's K
        model = st.distortion_model("cam1")
        assert model is not None and model.warp.n_beads == 165
        assert st.summary()["cameras"][0]["distortion"][0] == pytest.approx(cam.distortion.k1)
        image, pinhole = st.read_frame_undistorted("cam1", 0)
        assert pinhole.distortion is None and image.shape == scene.image.shape
        st.undo()
        assert st.camera("cam1").distortion is None and st.distortion_model("cam1") is None
        st.redo()
        assert st.camera("cam1").distortion is not None
        moved = scene.camera.with_world_to_camera(np.diag([1.0, 1.0, 1.0, 1.0]) @ np.array(
            [[1, 0, 0, 5.0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]))
        with pytest.raises(StudyError, match="identity extrinsics"):
            st.set_camera("cam1", moved)


def test_bad_input_is_one_line_and_exit_2(single, capsys, tmp_path):
    d, grid, intr, scene = single
    small = write_image(tmp_path / "small.png", scene.image[120:360, 160:480])  # a 6 x 8 part of the grid
    code, out, err = _run(capsys, "calibrate", small, "--grid", "5x5@15", "--out", tmp_path / "a.txt")
    assert code == 2 and err.count("\n") == 1
    assert "larger than the 5 x 5 grid" in err
    blank = write_image(tmp_path / "blank.png", np.full((120, 160), 200, np.uint8))
    code, out, err = _run(capsys, "calibrate", blank, "--grid", "11x15@15", "--out", tmp_path / "b.txt")
    assert code == 2 and "found 0 bead(s), need at least 9" in err and err.count("\n") == 1
    # one row of beads: degenerate
    row = scene.image.copy()
    rows = np.rint(scene.truth_px[:, 1]).astype(int)
    keep_row = np.unique(rows)[len(np.unique(rows)) // 2]
    for (u, v), r in zip(np.rint(scene.truth_px).astype(int), rows):
        if abs(r - keep_row) > 3:
            row[max(v - 6, 0):v + 7, max(u - 6, 0):u + 7] = 230
    line = write_image(tmp_path / "line.png", row)
    code, out, err = _run(capsys, "calibrate", line, "--grid", "11x15@15", "--out", tmp_path / "c.txt")
    assert code == 2 and "one line" in err and err.count("\n") == 1
    code, out, err = _run(capsys, "calibrate", small, "--grid", "11 by 15", "--out", tmp_path / "d.txt")
    assert code == 2 and "ROWSxCOLS@PITCH_MM" in err
    flat = write_cube_spec(tmp_path / "flat.json", np.c_[np.random.default_rng(0).uniform(-40, 40, (20, 2)),
                                                         np.zeros(20)])
    nominal = write_mayacam(tmp_path / "n.txt", scene.camera.with_distortion(None).with_world_to_camera(
        np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 960.0], [0, 0, 0, 1]])))
    code, out, err = _run(capsys, "calibrate", grid, "--grid", "40x40@15", "--out", tmp_path / "e.txt", "--cube", flat,
                          "--cube-image", f"cam1={grid}", "--init", f"cam1={nominal}")
    assert code == 2 and "one plane" in err and err.count("\n") == 1
    code, out, err = _run(capsys, "calibrate", grid, "--grid", "40x40@15", "--out", tmp_path / "f.txt", "--cube", flat)
    assert code == 2 and "--cube-image" in err
