"""``fluorokin track`` end to end: a synthetic deep knee bend tracked forward and backward from a middle
seed, .tra / .jts round trips, the spline predictor, flags, bad input, the viewer's tracking path, and
(realdata) a few frames of jointtrack-kneel1 from one reference pose."""

from __future__ import annotations

import json
import shutil
import socket
from pathlib import Path

import cv2
import numpy as np
import pytest

from recon.pose import Pose
from sessions.pose_files import read_jts, read_tra
from viewer.cli import main

pytestmark = pytest.mark.network   # the synthetic study is rendered from the bone population

FRAMES = 40
TRACKED = (16, 23)     # frames tracked, seed in between
SEED = 20


@pytest.fixture(scope="module")
def synth(tmp_path_factory, population):
    folder = tmp_path_factory.mktemp("track") / "dkb"
    assert main(["synth", "--subject", "3", "--motion", "dkb", "--frames", str(FRAMES), "--views", "1",
                 "--out", str(folder)]) == 0
    return folder


@pytest.fixture(scope="module")
def tracked(synth, tmp_path_factory):
    """One run: frames 16-23 from the truth of frame 20, .tra + JSON report; the session next to the output."""
    out = tmp_path_factory.mktemp("run")
    rc = main(["track", str(synth), "--out", str(out / "poses.tra"), "--seed-from-truth", str(SEED),
               "--frames", f"{TRACKED[0]}-{TRACKED[1]}", "--json", str(out / "report.json")])
    assert rc == 0
    return out, out / f"{synth.name}.session"


def _truth(synth: Path) -> list[dict]:
    t = json.loads((synth / "truth.json").read_text())
    return [{b: Pose(np.asarray(fr["poses"][b], float)) for b in ("femur", "tibia")} for fr in t["frames"]]


def test_tracking_forward_and_backward_from_a_middle_seed_matches_the_truth(synth, tracked):
    out, session = tracked
    truth = _truth(synth)
    rows = read_tra(out / "poses.tra")
    assert len(rows) == FRAMES
    for f, row in enumerate(rows):
        if not TRACKED[0] <= f <= TRACKED[1]:
            assert row == [None, None], f          # untracked frames are NaN
            continue
        for b, pose in zip(("femur", "tibia"), row):
            d = pose.translation_mm - truth[f][b].translation_mm
            # in-plane (camera x, y) sub-mm; rotations within a few degrees (single plane, bones at 640x480);
            # depth carries the engine's edge bias (issue 3 item 6: ~18 mm measured here), gated loosely
            assert np.abs(d[:2]).max() < 1.0, (f, b, d)
            assert truth[f][b].distance(pose)[1] < 4.0, (f, b, truth[f][b].distance(pose))
            assert abs(d[2]) < 30.0, (f, b, d)
    report = json.loads((out / "report.json").read_text())
    assert report["bones"] == ["femur", "tibia"] and list(report["seeds"]) == [str(SEED)]
    status = {e["frame"]: e for e in report["per_frame"]}
    assert sorted(status) == list(range(TRACKED[0], TRACKED[1] + 1))
    for e in status.values():
        assert e["status"] == "tracked" and e["converged"] and e["cost"] > 0
        assert set(e["bones"]["femur"]["std_jts"]) == {"x_mm", "y_mm", "z_mm", "z_rot_deg", "x_rot_deg", "y_rot_deg"}
        assert e["flags"] == [], e        # a clean synthetic sequence: nothing to review
    assert report["sequence_flag_settings"]["k"] == 4.0
    # the session holds the results (same poses as the file) and what they were tracked with
    from sessions.store import Study

    with Study.open(session) as st:
        for f in range(TRACKED[0], TRACKED[1] + 1):
            rec = st.pose(f, "femur", "optimised")
            assert rec is not None and rec.settings["tracked"] and rec.settings["predict"] == "previous"
            assert rec.pose.allclose(rows[f][0], 1e-9, 1e-9) and not rec.flagged
            assert rec.uncertainty["std_jts"]["z_mm"] > 0
        assert st.pose(TRACKED[0] - 1, "femur", "optimised") is None


def test_jts_output_one_file_per_bone_round_trips(synth, tracked, tmp_path):
    out, session = tracked
    rc = main(["track", str(session), "--out", str(tmp_path / "p.jts"), "--frames", "21-22", "--predict", "velocity"])
    assert rc == 0            # seeds: the current poses of frames 20 and 23 next to the range
    from sessions.store import Study

    with Study.open(session) as st:
        for bone in ("femur", "tibia"):
            poses = read_jts(tmp_path / f"p_{bone}.jts")
            assert len(poses) == 2
            for pose, f in zip(poses, (21, 22)):
                assert pose.allclose(st.pose(f, bone, "optimised").pose, atol_mm=1e-6, atol_deg=1e-6)
    rc = main(["track", str(session), "--out", str(tmp_path / "f.jts"), "--bone", "femur", "--frames", "22"])
    assert rc == 0 and len(read_jts(tmp_path / "f.jts")) == 1 and not (tmp_path / "f_femur.jts").exists()


def test_spline_predictor_through_two_seeds(synth, tracked, tmp_path):
    _, session = tracked
    truth = _truth(synth)
    rc = main(["track", str(synth), "--session", str(session), "--out", str(tmp_path / "s.tra"),
               "--seed-from-truth", "17,21", "--frames", "17-21", "--predict", "spline", "--json", str(tmp_path / "s.json")])
    assert rc == 0
    rows = read_tra(tmp_path / "s.tra")
    for f in range(17, 22):
        for b, pose in zip(("femur", "tibia"), rows[f]):
            assert np.abs(pose.translation_mm - truth[f][b].translation_mm)[:2].max() < 1.0
    assert json.loads((tmp_path / "s.json").read_text())["predict"] == "spline"
    assert main(["track", str(session), "--out", str(tmp_path / "x.tra"), "--seed-from-truth", "20",
                 "--predict", "spline"]) == 2


def _copy_with(synth: Path, dest: Path, frame: int, image=None, source_frame=None) -> Path:
    shutil.copytree(synth, dest)
    target = dest / "cam1" / f"{frame:06d}.tif"
    if source_frame is not None:
        shutil.copyfile(synth / "cam1" / f"{source_frame:06d}.tif", target)
    else:
        cv2.imwrite(str(target), image)
    return dest


def test_a_wrong_frame_in_the_sequence_is_flagged_in_the_report_and_the_session(synth, tmp_path, capsys):
    # frame 22 shows the knee of frame 25: its fit and the frame after it go wrong, and are flagged
    folder = _copy_with(synth, tmp_path / "jump", 22, source_frame=25)
    rc = main(["track", str(folder), "--out", str(tmp_path / "j.tra"), "--seed-from-truth", str(SEED),
               "--frames", f"{TRACKED[0]}-{TRACKED[1]}", "--json", str(tmp_path / "j.json")])
    assert rc == 0
    assert "flagged for review" in capsys.readouterr().err
    report = {e["frame"]: e for e in json.loads((tmp_path / "j.json").read_text())["per_frame"]}
    assert "cost_outlier" in report[22]["flags"] and report[22]["sequence_details"]
    assert all(not report[f]["flags"] for f in range(TRACKED[0], SEED + 1)), report
    from sessions.store import Study

    with Study.open(tmp_path / "jump.session") as st:
        rec = st.pose(22, "femur", "optimised")
        assert rec.flagged and "cost_outlier" in rec.flag_reason and rec.settings["sequence_flags"]
        assert st.frame_status("tibia")["flagged"][22]


def test_a_frame_without_edges_stops_with_its_name_and_keeps_the_finished_frames(synth, tmp_path, capsys):
    blank = np.full((480, 640), 128, np.uint8)
    folder = _copy_with(synth, tmp_path / "blank", 21, image=blank)
    rc = main(["track", str(folder), "--out", str(tmp_path / "b.tra"), "--seed-from-truth", "20", "--frames", "19-22",
               "--json", str(tmp_path / "b.json")])
    err = capsys.readouterr().err
    assert rc == 2 and "frame 21: camera 'cam1': the image has no usable edges" in err, err
    assert "000021.tif" in err and "1 frame(s) finished before it are stored" in err
    assert not (tmp_path / "b.tra").exists()
    report = {e["frame"]: e["status"] for e in json.loads((tmp_path / "b.json").read_text())["per_frame"]}
    assert report == {19: "not_reached", 20: "tracked", 21: "failed", 22: "not_reached"}
    from sessions.store import Study

    with Study.open(tmp_path / "blank.session") as st:
        assert st.pose(20, "femur", "optimised") is not None and st.pose(21, "femur", "optimised") is None


def test_image_and_calibration_sizes_that_disagree_are_refused_naming_the_file(synth, tmp_path, capsys):
    # a frame of another size in the folder
    folder = _copy_with(synth, tmp_path / "small", 5, image=np.full((240, 320), 100, np.uint8))
    assert main(["track", str(folder), "--out", str(tmp_path / "a.tra"), "--seed-from-truth", "20"]) == 2
    err = capsys.readouterr().err
    assert "000005.tif" in err and "320x240" in err, err
    # a calibration for another image size
    folder = tmp_path / "cal"
    shutil.copytree(synth, folder)
    cal = folder / "calibration" / "cam1.txt"
    cal.write_text(cal.read_text().replace("640,480", "512,512", 1))
    assert main(["track", str(folder), "--out", str(tmp_path / "c.tra"), "--seed-from-truth", "20"]) == 2
    err = capsys.readouterr().err
    assert "cam1.txt" in err and "512x512" in err and "640x480" in err, err


def test_a_study_whose_frames_no_longer_match_the_calibration_is_refused_before_tracking(tracked, tmp_path, capsys):
    _, session = tracked
    copy = tmp_path / "edited"
    shutil.copytree(session, copy)
    import sqlite3

    con = sqlite3.connect(copy / "study.sqlite")
    con.execute("UPDATE frame_files SET width = 600 WHERE idx = 18")   # an edited study: frame 18 claims 600 px
    con.commit()
    con.close()
    assert main(["track", str(copy), "--out", str(tmp_path / "e.tra"), "--seed-from-truth", "20"]) == 2
    err = capsys.readouterr().err
    assert "frame 18 camera cam1" in err and "600x480" in err and "640x480" in err, err


def test_a_seed_outside_the_view_is_an_error_naming_the_frame_and_nothing_saved_is_lost(tracked, tmp_path, capsys):
    _, session = tracked
    copy = tmp_path / "far"
    shutil.copytree(session, copy)
    from sessions.store import Study

    with Study.open(copy) as st:
        before = st.pose(18, "femur", "optimised").pose
        for b in ("femur", "tibia"):
            m = st.pose(18, b).pose.matrix.copy()
            m[0, 3] += 3000.0                                  # 3 m sideways: nowhere near the image
            st.save_pose(18, b, Pose(m), "seed")
    rc = main(["track", str(copy), "--out", str(tmp_path / "f.tra"), "--frames", "18"])
    err = capsys.readouterr().err
    assert rc == 2 and "frame 18: model 'femur' projects entirely outside the image" in err, err
    with Study.open(copy) as st:
        assert st.pose(18, "femur", "optimised").pose.allclose(before)
        assert st.pose(17, "femur", "optimised") is not None


def test_no_seed_and_unknown_inputs_are_clear_errors(synth, tracked, tmp_path, capsys):
    _, session = tracked
    assert main(["track", str(synth), "--session", str(session), "--out", str(tmp_path / "x.tra")]) == 2
    assert "no seed pose of femur and tibia" in capsys.readouterr().err
    assert main(["track", str(session), "--out", str(tmp_path / "x.csv")]) == 2
    assert "the suffix picks the format" in capsys.readouterr().err
    assert main(["track", str(session), "--out", str(tmp_path / "x.tra"), "--bones", "femur,patella"]) == 2
    assert "no bone 'patella'" in capsys.readouterr().err
    assert main(["track", str(tmp_path), "--out", str(tmp_path / "x.tra")]) == 2
    assert "not a folder layout fluorokin knows" in capsys.readouterr().err


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_the_viewer_tracks_through_the_same_study_path(synth, tracked, tmp_path):
    """The viewer's Track forward (no browser): sessions.tracking.track_study stores and flags the frames."""
    from sessions.store import Study
    from viewer.app import FluorokinApp

    _, session = tracked
    copy = tmp_path / "viewer"
    shutil.copytree(session, copy)
    truth = _truth(synth)
    with Study.open(copy) as st:
        for b in ("femur", "tibia"):
            st.save_pose(FRAMES - 4, b, truth[FRAMES - 4][b], "seed")     # the analyst's seed
    app = FluorokinApp(copy, port=_free_port(), user="unit-test")
    try:
        for b in app.g_opt_bones:
            app.g_opt_bones[b].value = b in ("femur", "tibia")
        app.g_starts.value = "single"
        app.show_frame(FRAMES - 4)
        run = app.start_run("forward")
        assert run is not None
        done = app.wait_for_run(180)
        assert done.outcome == "done" and done.frames_done == 3, (done.outcome, done.message)
        for f in (FRAMES - 3, FRAMES - 2, FRAMES - 1):
            rec = app.study.pose(f, "femur", "optimised")
            assert rec is not None and rec.source == "viewer: optimise" and rec.settings["starts"] == "single"
        assert app.study.pose(FRAMES - 4, "femur", "optimised") is None    # the anchor is not re-registered
    finally:
        app.stop()


# -- real data ---------------------------------------------------------------------------------------
@pytest.mark.realdata
def test_kneel1_tracked_from_one_reference_pose_agrees_with_the_references_in_the_image(shared_data, tmp_path):
    from recon.camera import jointtrack_camera

    folder = shared_data / "jointtrack-kneel1"
    if not folder.is_dir():
        pytest.skip(f"{folder} not found")
    rc = main(["track", str(folder), "--out", str(tmp_path / "k.jts"), "--seed-from-truth", "0",
               "--json", str(tmp_path / "k.json")])
    assert rc == 0
    camera = jointtrack_camera(1198, 0.373, 1024, 1024)
    for bone, ref_file in (("femur", "fem.jts"), ("tibia", "tib.jts")):
        ours, refs = read_jts(tmp_path / f"k_{bone}.jts"), read_jts(folder / "poses" / ref_file)
        assert len(ours) == len(refs) == 2
        for f, (a, r) in enumerate(zip(ours, refs)):
            px = np.linalg.norm(camera.project(a.translation_mm[None])[0] - camera.project(r.translation_mm[None])[0])
            d = a.as_jt_euler312()[3:] - r.as_jt_euler312()[3:]
            rot = np.abs((d + 180.0) % 360.0 - 180.0)
            print(f"{bone} frame {f}: origin {px:.2f} px, rotations {np.round(rot, 2)} deg, "
                  f"depth {a.translation_mm[2] - r.translation_mm[2]:+.1f} mm")
            assert px < 1.0 and rot.max() < 1.0, (bone, f, px, rot)
    report = json.loads((tmp_path / "k.json").read_text())
    assert [e["status"] for e in report["per_frame"]] == ["tracked", "tracked"]


def test_ctrl_c_keeps_the_finished_frames_and_writes_what_it_has(tracked, tmp_path):
    import signal
    import subprocess
    import sys
    import time

    _, session = tracked
    copy = tmp_path / "interrupted"
    shutil.copytree(session, copy)
    cmd = [sys.executable, "-m", "viewer.cli", "track", str(copy), "--out", str(tmp_path / "i.tra"),
           "--seed-from-truth", "24", "--frames", "24-39", "--progress", "--json", str(tmp_path / "i.json")]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=Path(__file__).resolve().parents[1])
    lines = []
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        lines.append(line)
        if line.strip().startswith("frame") or not line:
            break
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    err = "".join(lines) + err
    assert proc.returncode == 130, err
    assert "interrupted" in err and "finished frame(s) kept" in err, err
    report = json.loads((tmp_path / "i.json").read_text())
    done = [e["frame"] for e in report["per_frame"] if e["status"] == "tracked"]
    assert report["cancelled"] and 1 <= len(done) < 16, report["frames_tracked"]
    rows = read_tra(tmp_path / "i.tra")
    from sessions.store import Study

    with Study.open(copy) as st:
        for f in range(24, 40):
            rec = st.pose(f, "femur", "optimised")
            assert (rec is not None) == (f in done), f
            if f in done:
                assert rows[f][0].allclose(rec.pose, 1e-9, 1e-9)
            else:
                assert rows[f] == [None, None]
