"""sessions.imports: frames, calibrations, models, poses and folders; bad input leaves nothing behind."""

from __future__ import annotations

import numpy as np
import pytest
import tifffile

from _study_helpers import make_inputs, tree_snapshot, write_frames
from recon.pose import Pose
from sessions.imports import StudyImportError, create_study, create_study_from_folder, import_poses, scan_frames
from sessions.pose_files import write_jts, write_tra
from sessions.store import Study, sha256_file


def _create(tmp_path, kw=None, **override):
    kw = dict(kw or make_inputs(tmp_path, n=4, cameras=2))
    kw.update(override)
    return create_study(tmp_path / "study", user="t", **kw)


def test_folder_import_copies_frames_byte_for_byte_with_hashes(tmp_path):
    s = _create(tmp_path)
    with s:
        assert s.n_frames == 4 and s.camera_names() == ["cam1", "cam2"]
        for i in range(4):
            src = tmp_path / "src" / "cam2" / f"frame_{i:05d}.tif"
            dst = s.frame_path("cam2", i)
            assert dst.read_bytes() == src.read_bytes()
            assert s.conn.execute("SELECT sha256 FROM frame_files WHERE camera='cam2' AND idx=?", (i,)).fetchone()[0] \
                == sha256_file(src)
        cam2 = s.camera("cam2")
        assert not np.allclose(cam2.world_to_camera, np.eye(4))  # camera 2 relative to camera 1 (the world)
        np.testing.assert_allclose(s.camera("cam1").world_to_camera, np.eye(4), atol=1e-12)
        assert s.camera_native("cam1") == "opencv"
        assert s.check_files() == []
    assert not list(tmp_path.glob(".study.creating-*"))


@pytest.mark.parametrize("dtype,suffix", [(np.uint16, ".tif"), (np.uint8, ".png"), (np.uint16, ".png")])
def test_8_and_16_bit_tiff_and_png(tmp_path, dtype, suffix):
    kw = make_inputs(tmp_path, n=3)
    kw["cameras"] = {"cam1": write_frames(tmp_path / "f", 3, dtype=dtype, suffix=suffix)}
    with create_study(tmp_path / "study", **kw) as s:
        img = s.read_frame("cam1", 2)
        assert img.dtype == dtype and img.shape == (32, 48)


def test_multipage_tiff_and_video(tmp_path):
    import cv2

    kw = make_inputs(tmp_path, n=5)
    stack = np.random.default_rng(0).integers(0, 65535, size=(5, 32, 48), dtype=np.uint16)
    tifffile.imwrite(tmp_path / "stack.tif", stack, photometric="minisblack")
    kw["cameras"] = {"cam1": tmp_path / "stack.tif"}
    with create_study(tmp_path / "s1", **kw) as s:
        assert s.n_frames == 5
        np.testing.assert_array_equal(s.read_frame("cam1", 4), stack[4])
    video = tmp_path / "clip.avi"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (48, 32), isColor=True)
    assert w.isOpened()
    for i in range(5):
        w.write(np.full((32, 48, 3), 40 * i, np.uint8))
    w.release()
    frames, what = scan_frames(video)
    assert len(frames) == 5 and "video" in what
    kw["cameras"] = {"cam1": video}
    with create_study(tmp_path / "s2", **kw) as s:
        assert s.n_frames == 5
        assert abs(float(s.read_frame("cam1", 3).mean()) - 120) < 3


def test_ssm_models_get_landmark_frames(tmp_path, request):
    pytest.importorskip("sessions.population")
    from sessions.population import PopulationUnavailable, fetch_population_wheel

    try:
        fetch_population_wheel()
    except PopulationUnavailable as exc:
        pytest.skip(f"bone population unavailable: {exc}")
    kw = make_inputs(tmp_path, n=2)
    kw["models"] = {"femur": "ssm:femur", "tibia": "ssm:tibia:12"}
    kw["acs"] = {}
    with create_study(tmp_path / "study", **kw) as s:
        f, t = s.model("femur"), s.model("tibia")
        assert f["kind"] == "ssm" and f["acs_method"] == "ssm-landmarks" and "head" in f["landmarks"]
        assert t["n_vertices"] == 4646 and t["acs_method"].startswith("ssm-landmarks")
        assert s.load_model_mesh("tibia").n_vertices == 4646
        assert f["acs"][1, 1] > 0.9  # y superior


# ----------------------------------------------------------------------------------------------
# Bad input: a clear error naming the problem, and nothing written
# ----------------------------------------------------------------------------------------------
def _bad(tmp_path, kw, match, **override):
    before = tree_snapshot(tmp_path)
    with pytest.raises(StudyImportError, match=match):
        _create(tmp_path, kw, **override)
    after = tree_snapshot(tmp_path)
    new = set(after) - set(before)
    assert not (tmp_path / "study").exists()
    assert not [p for p in new if not p.startswith("src/")], new  # only the inputs we wrote ourselves


def test_truncated_image(tmp_path):
    kw = make_inputs(tmp_path, n=4, cameras=2)
    f = kw["cameras"]["cam2"] / "frame_00002.tif"
    f.write_bytes(f.read_bytes()[:200])
    _bad(tmp_path, kw, r"frame_00002.tif: unreadable or truncated TIFF")


def test_corrupt_and_wrong_format_calibration(tmp_path):
    kw = make_inputs(tmp_path, n=4, cameras=2)
    text = kw["calibrations"]["cam2"].read_text().replace("camera matrix\n", "camera matrix\nNaN,")
    kw["calibrations"]["cam2"].write_text(text)
    _bad(tmp_path, kw, r"camera 'cam2': .*cam2.txt")
    kw["calibrations"]["cam2"].write_bytes(b"\x89PNG\r\n\x1a\n binary")
    _bad(tmp_path, kw, r"camera 'cam2': .*not a")
    (tmp_path / "src" / "jt.txt").write_text("JT_INTCALIB\n1198\n0\n0\n-0.3\n")
    _bad(tmp_path, kw, r"pixel pitch \(mm\) must be positive", calibrations={"cam1": tmp_path / "src" / "jt.txt",
                                                                        "cam2": kw["calibrations"]["cam1"]})


def test_calibration_image_size_mismatch(tmp_path):
    from _study_helpers import write_calibration

    kw = make_inputs(tmp_path, n=4, cameras=2)
    cal = write_calibration(tmp_path / "src" / "big.txt", width=1024, height=1024)
    _bad(tmp_path, kw, r"calibrated for 1024x1024 images, but the frame is 48x32",
         calibrations={"cam1": cal, "cam2": cal})


def test_wrong_formats(tmp_path):
    kw = make_inputs(tmp_path, n=4, cameras=2)
    (tmp_path / "src" / "notes.docx").write_text("hello")
    _bad(tmp_path, kw, r"notes.docx: not a frame source", cameras={"cam1": tmp_path / "src" / "notes.docx",
                                                                "cam2": kw["cameras"]["cam2"]})
    (tmp_path / "src" / "model.fbx").write_text("x")
    _bad(tmp_path, kw, r"model.fbx: not a mesh format", models={"femur": tmp_path / "src" / "model.fbx"}, acs={})
    _bad(tmp_path, kw, r"ssm:BONE\[:SUBJECT\]", models={"femur": "ssm:patella"}, acs={})
    (tmp_path / "src" / "empty").mkdir()
    _bad(tmp_path, kw, r"empty: the folder holds no images", cameras={"cam1": tmp_path / "src" / "empty",
                                                                   "cam2": kw["cameras"]["cam2"]})


def test_mismatched_frame_counts(tmp_path):
    kw = make_inputs(tmp_path, n=4, cameras=2)
    (kw["cameras"]["cam2"] / "frame_00003.tif").unlink()
    _bad(tmp_path, kw, r"different numbers of frames: cam1 4, cam2 3")


def test_mismatched_frame_sizes(tmp_path):
    kw = make_inputs(tmp_path, n=4, cameras=2)
    write_frames(kw["cameras"]["cam1"], 1, width=50, start=3)
    _bad(tmp_path, kw, r"frame_00003.tif: 50x32 uint8, but camera 'cam1'")


def test_duplicate_frame_numbers(tmp_path):
    kw = make_inputs(tmp_path, n=4, cameras=2)
    write_frames(kw["cameras"]["cam1"], 1, start=2, suffix=".png")
    _bad(tmp_path, kw, r"duplicate frame number 2: frame_00002.png and frame_00002.tif")


def test_names_that_escape_the_study_folder(tmp_path):
    kw = make_inputs(tmp_path, n=4, cameras=2)
    _bad(tmp_path, kw, r"camera name '\.\./\.\./x' is not allowed",
         cameras={"../../x": kw["cameras"]["cam1"], "cam2": kw["cameras"]["cam2"]},
         calibrations={"../../x": kw["calibrations"]["cam1"], "cam2": kw["calibrations"]["cam2"]})
    _bad(tmp_path, kw, r"bone name '\.\./femur' is not allowed", models={"../femur": kw["models"]["femur"]}, acs={})
    _bad(tmp_path, kw, r"bone name 'a/b' is not allowed", models={"a/b": kw["models"]["femur"]}, acs={})
    assert not (tmp_path.parent / "x").exists()


def test_missing_calibration_and_existing_folder(tmp_path):
    kw = make_inputs(tmp_path, n=4, cameras=2)
    _bad(tmp_path, kw, r"cam2 have no calibration", calibrations={"cam1": kw["calibrations"]["cam1"]})
    with _create(tmp_path, kw):
        pass
    with pytest.raises(StudyImportError, match="already exists and is not empty"):
        _create(tmp_path, kw)


# ----------------------------------------------------------------------------------------------
# Poses
# ----------------------------------------------------------------------------------------------
def test_import_poses_jts_tra_and_bad_files(tmp_path):
    with _create(tmp_path) as s:
        rng = np.random.default_rng(3)
        poses = [Pose.from_jt_euler312(*rng.normal(size=3), *rng.uniform(-40, 40, size=3)) for _ in range(4)]
        write_jts(tmp_path / "f.jts", poses)
        r = import_poses(s, "femur", tmp_path / "f.jts", "cam1")
        assert r["frames"] == [0, 1, 2, 3] and r["rows"] == "index"
        assert all(s.pose(i, "femur").pose.allclose(p, 1e-6, 1e-6) for i, p in enumerate(poses))
        # Poses in camera 2's frame are brought into the world (camera 1) frame.
        cam2 = s.camera("cam2")
        write_tra(tmp_path / "t.tra", [[Pose(cam2.world_to_camera @ p.matrix)] for p in poses[:3]] + [[None]])
        r = import_poses(s, "tibia", tmp_path / "t.tra", "cam2", kind="optimised")
        assert r["skipped"] == 1 and r["frames"] == [0, 1, 2]
        assert s.pose(1, "tibia").pose.allclose(poses[1], 1e-9, 1e-9)
        s.undo()
        assert s.pose(1, "tibia") is None  # one undo removes the whole import
        revision = s.revision
        write_jts(tmp_path / "short.jts", poses[:3])
        with pytest.raises(StudyImportError, match="3 pose rows, but the study has 4 frames"):
            import_poses(s, "femur", tmp_path / "short.jts", "cam1")
        (tmp_path / "bad.jts").write_text("JT_EULER_312\nheader\n1,2,3,4,5\n")
        with pytest.raises(StudyImportError, match="line 3 has 5 values"):
            import_poses(s, "femur", tmp_path / "bad.jts")
        with pytest.raises(StudyImportError, match="no camera 'cam7'"):
            import_poses(s, "femur", tmp_path / "f.jts", "cam7")
        assert s.revision == revision  # nothing written


# ----------------------------------------------------------------------------------------------
# Folders: the real data and the synthetic study
# ----------------------------------------------------------------------------------------------
@pytest.mark.realdata
def test_real_kneel1_folder(shared_data, tmp_path):
    with create_study_from_folder(shared_data / "jointtrack-kneel1", tmp_path / "k1") as s:
        assert s.n_frames == 2 and s.frame_numbers().tolist() == [160, 170]
        assert s.camera("cam1").width == 1024 and s.camera_native("cam1") == "jointtrack"
        ref = s.pose(0, "femur", "reference").pose
        np.testing.assert_allclose(ref.as_jt_euler312(), [18.52191, 19.69514, -1027.713, -26.69708, -7.419319,
                                                          -0.2587041], atol=1e-6)
        from sessions.exports import knee_kinematics, select_poses

        knee = knee_kinematics(s, select_poses(s, accepted_only=False, kind="reference"))
        assert np.all(knee["values"][:, 0] > 95)  # kneeling: deep flexion
        assert s.undo() is None  # the references came with the study: in the history, not on the undo stack
        assert s.pose(0, "femur", "reference") is not None


@pytest.mark.realdata
def test_real_subject0_biplane_folder_decodes_both_cameras_consistently(shared_data, tmp_path):
    src = shared_data / "jointtrack-subject0-biplane"
    with create_study_from_folder(src, tmp_path / "s0") as s:
        assert s.n_frames == 11 and s.frame_numbers().tolist() == list(range(0, 241, 24))
        assert s.camera_names() == ["cam1", "cam2"]
        ref1 = s.pose_matrices("femur", "reference")
        # camera 2's reference rows, decoded with the same convention, give the same world poses
        import_poses(s, "femur", src / "poses" / "cam2_fem_poses.jts", "cam2", kind="seed", rows="number",
                     convention="subject0-jts")
        ref2 = s.pose_matrices("femur", "seed")
        for a, b in zip(ref1, ref2):
            dt, dr = Pose(a).distance(Pose(b))
            assert dt < 0.5 and dr < 0.1
        assert s.frame_status("tibia")["seeded"].all()  # JointTrack Auto rows as seeds


@pytest.mark.network
def test_synth_study_folder_keeps_truth_and_gives_its_knee_angles(tmp_path):
    import json

    from sessions.population import PopulationUnavailable

    write_synth_study = pytest.importorskip("sessions.synth_study").write_synth_study

    try:
        src = write_synth_study(tmp_path / "syn", subject=3, motion="dkb", frames=3, views=2, width=96, height=72)
    except PopulationUnavailable as exc:
        pytest.skip(f"bone population unavailable: {exc}")
    truth = json.loads((src / "truth.json").read_text())
    with create_study_from_folder(src, tmp_path / "study") as s:
        assert (s.folder / "evaluation" / "truth.json").is_file()
        assert s.camera_names() == ["cam1", "cam2"] and s.n_frames == 3
        for i, fr in enumerate(truth["frames"]):
            np.testing.assert_allclose(s.pose(i, "femur", "reference").pose.matrix, fr["poses"]["femur"])
        from sessions.exports import knee_kinematics, select_poses

        knee = knee_kinematics(s, select_poses(s, accepted_only=False, kind="reference"))
        for (flex, add, rot), fr in zip(knee["values"][:, :3], truth["frames"]):
            j = fr["joint"]
            assert (flex, add, rot) == (pytest.approx(j["flexion_deg"], abs=1e-6),
                                        pytest.approx(j["adduction_deg"], abs=1e-6),
                                        pytest.approx(j["internal_rotation_deg"], abs=1e-6))
    with Study.open(tmp_path / "study") as s:
        assert s.problems == []
