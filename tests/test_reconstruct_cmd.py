"""``fluorokin reconstruct`` through the command line (issue 4 items 6 and 7)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from viewer.cli import main

SUBJECT = 26  # held out of the shape models' training set


@pytest.fixture(scope="module")
def synth(tmp_path_factory, population):
    """Biplane, 3 frames (sessions studies seed them from the truth)."""
    from sessions.synth_study import write_synth_study

    return write_synth_study(tmp_path_factory.mktemp("recon") / "synth", subject=SUBJECT, motion="dkb", frames=3,
                             views=2, seed=5, width=320, height=240, populations=population)


@pytest.fixture(scope="module")
def synth_single(tmp_path_factory, population):
    """Single-plane, 4 frames (the command seeds frame 0 and tracks the rest)."""
    from sessions.synth_study import write_synth_study

    return write_synth_study(tmp_path_factory.mktemp("recon1") / "synth", subject=SUBJECT, motion="dkb", frames=4,
                             views=1, seed=1, width=320, height=240, populations=population)


def _session_study(tmp_path, synth, *, accept=True, shift_mm=None, frames=(0, 1, 2)):
    """A session study of the synth folder (mean models); its truth poses become accepted seeds."""
    from recon.pose import Pose
    from sessions.imports import create_study_from_folder

    study = create_study_from_folder(synth, tmp_path / "study", models="mean")
    for b in ("femur", "tibia"):
        poses = {}
        for f in frames:
            m = study.pose(f, b, "reference").pose.matrix.copy()
            if shift_mm is not None:
                m[:3, 3] += shift_mm
            poses[f] = Pose(m)
        study.save_poses(b, poses, "seed")
        if accept:
            study.accept(list(frames), b)
    folder = study.folder
    study.close()
    return folder


@pytest.mark.network
def test_synth_folder_reconstruction_writes_meshes_poses_and_report(tmp_path, synth_single, population, capsys):
    out = tmp_path / "out"
    assert main(["reconstruct", str(synth_single), "--bones", "femur,tibia", "--method", "pca", "--out", str(out)]) == 0
    assert "wrote" in capsys.readouterr().out
    from sessions.models import load_mesh
    from sessions.store import Study

    for b in ("femur", "tibia"):
        mesh = load_mesh(out / f"{b}.ply")
        assert mesh.n_vertices == population[b].n_vertices  # the SSM's vertex order
    report = json.loads((out / "report.json").read_text())
    assert report["frames"] == [0, 1, 2, 3] and report["views"] == 1
    for b in ("femur", "tibia"):
        ev = report["bones"][b]["evaluation"]
        print(b, ev["mean_shape_rms_mm"], "->", ev["rms_mm"])
        assert ev["rms_mm"] < ev["mean_shape_rms_mm"]  # accuracy: tests/test_reconstruct.py and the benchmark
        # the paper's region (120 mm from the joint): part of the bone, scored on its own superimposition
        assert 0 < ev["knee_rms_mm"] and 100 < ev["knee_region"]["n_vertices"] < population[b].n_vertices
        assert ev["knee_region"]["joint_end"] == {"femur": "distal", "tibia": "proximal"}[b]
    assert "RMS mm" in (out / "report.md").read_text() and "knee region RMS" in (out / "report.md").read_text()
    # the first pass: every frame a seed here (4 frames, 6 seeds), the size from the seeds' depths
    assert report["tracking"]["seed_frames"] == [0, 1, 2, 3]
    assert set(report["size_from_seeds"]["bones"]) == {"femur", "tibia"}
    for stage in ("first_pass", "final"):
        e = report["pose_errors"][stage]["femur"]
        assert e["frames"] == 4 and e["world_rms_mm_max"] >= e["world_rms_mm_median"] > 0
    poses = json.loads((out / "poses.json").read_text())
    assert set(poses["frames"]) == {"0", "1", "2", "3"} and len(poses["frames"]["0"]["femur"]["matrix"]) == 4
    lines = (out / "poses.tra").read_text().splitlines()
    assert len(lines) == 4 and all(len(line.split(",")) == 32 for line in lines)
    # the imported study keeps the tracked, accepted frames and the reconstructed meshes
    with Study.open(out / "study") as study:
        assert study.accepted_frames("femur") == [0, 1, 2, 3]
        assert {m["bone"] for m in study.meshes()} == {"femur", "tibia"}
        assert [r["method"] for r in study.shape_results("tibia")] == ["pca"]
    assert not any(p.name.startswith(".out.tmp") for p in tmp_path.iterdir())


@pytest.mark.network
def test_tracked_frames_outside_the_shape_stage_get_poses_of_the_final_shape(tmp_path, synth_single, population):
    """Two seeds (frames 0 and 3), frames 1-2 tracked with the mean; a shape stage over 2 frames: the
    other accepted frames are posed afterwards with the reconstructed shape."""
    out = tmp_path / "out"
    assert main(["reconstruct", str(synth_single), "--out", str(out), "--seeds", "2", "--shape-frames", "2"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["tracking"]["seed_frames"] == [0, 3]
    used = report["frames"]
    assert len(report["shape_frames"]) == 2 and set(report["shape_frames"]) < set(used)
    assert report["timings_s"]["final_poses"] > 0
    poses = json.loads((out / "poses.json").read_text())
    assert {int(f) for f in poses["frames"]} == set(used)
    from sessions.store import Study

    with Study.open(out / "study") as study:  # the analyst's seeds are kept as seed poses
        assert sorted(f for f in range(study.n_frames) if study.pose(f, "femur", "seed") is not None) == [0, 3]


@pytest.mark.network
def test_sigterm_leaves_no_staging_folder(tmp_path, synth_single):
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "viewer.cli", "reconstruct", str(synth_single), "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not any(p.name.startswith(".out.tmp") for p in tmp_path.iterdir()):
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.05)
    time.sleep(1.0)  # inside the run
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "interrupted" in err, err[-2000:]
    assert not out.exists() and not any(p.name.startswith(".out.tmp") for p in tmp_path.iterdir())


@pytest.mark.network
def test_session_study_lsd_uses_accepted_frames_and_stores_the_meshes(tmp_path, synth, population):
    folder = _session_study(tmp_path, synth, frames=(1,))
    out = tmp_path / "lsd"
    assert main(["reconstruct", str(folder), "--method", "lsd", "--out", str(out)]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["frames"] == [1] and report["bones"]["femur"]["lsd_frame"] == 1
    for b in ("femur", "tibia"):  # the study kept the synth folder's truth in evaluation/
        ev = report["bones"][b]["evaluation"]
        print("lsd", b, ev["mean_shape_rms_mm"], "->", ev["rms_mm"], ev["p2s_mm"])
        assert np.isfinite(ev["rms_mm"]) and ev["p2s_mm"]["n"] == population[b].n_vertices
    from sessions.models import load_mesh
    from sessions.store import Study

    assert load_mesh(out / "tibia.ply").n_vertices == population["tibia"].n_vertices
    with Study.open(folder) as study:
        assert [r["method"] for r in study.shape_results("femur")] == ["lsd"]
        assert len(study.meshes("femur")) == 1


@pytest.mark.network
def test_no_accepted_frames_is_a_clear_error_and_writes_nothing(tmp_path, synth, capsys):
    folder = _session_study(tmp_path, synth, accept=False)
    out = tmp_path / "out"
    assert main(["reconstruct", str(folder), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "no accepted frames" in err and "fluorokin session accept" in err
    assert not out.exists() and not any(p.name.startswith(".out.tmp") for p in tmp_path.iterdir())


@pytest.mark.network
def test_bones_outside_the_field_of_view_are_refused(tmp_path, synth, capsys):
    folder = _session_study(tmp_path, synth, shift_mm=np.array([3000.0, 0.0, 0.0]))
    out = tmp_path / "out"
    assert main(["reconstruct", str(folder), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "outside the field of view in 3 of 3 accepted frames" in err
    assert not out.exists()
    from sessions.store import Study

    with Study.open(folder) as study:
        assert study.meshes() == [] and study.shape_results() == []


@pytest.mark.network
def test_a_model_with_another_vertex_count_is_refused(tmp_path, synth, capsys):
    from sessions.imports import create_study
    from sessions.models import load_mesh, save_mesh
    from sessions.store import Study

    mean = load_mesh(synth / "models" / "mean_femur.ply")
    small = tmp_path / "femur_part.ply"
    keep = np.flatnonzero(np.all(mean.faces < 3000, axis=1))
    from recon.mesh import SurfaceMesh

    save_mesh(small, SurfaceMesh(mean.vertices[:3000], mean.faces[keep]))
    study = create_study(tmp_path / "study", {"cam1": synth / "cam1"}, {"cam1": synth / "calibration" / "cam1.txt"},
                         {"femur": small, "tibia": synth / "models" / "mean_tibia.ply"})
    truth = json.loads((synth / "truth.json").read_text())
    from recon.pose import Pose

    for b in ("femur", "tibia"):
        study.save_pose(0, b, Pose(np.array(truth["frames"][0]["poses"][b])))
        study.accept([0], b)
    study.close()
    out = tmp_path / "out"
    assert main(["reconstruct", str(tmp_path / "study"), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "femur" in err and "3000 vertices" in err and "ssm:femur" in err
    assert not out.exists()
    with Study.open(tmp_path / "study") as study:
        assert study.meshes() == []


def test_an_existing_output_folder_is_not_overwritten(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "femur.ply").write_text("keep me")
    assert main(["reconstruct", str(tmp_path / "nothing"), "--out", str(out)]) == 2
    assert "not empty" in capsys.readouterr().err
    assert (out / "femur.ply").read_text() == "keep me"


def test_a_missing_study_is_a_clear_error(tmp_path, capsys):
    assert main(["reconstruct", str(tmp_path / "nothing"), "--out", str(tmp_path / "o")]) == 2
    assert "no such study" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("argv, message", [
    (["--parts", "table2"], "--parts must be 3d and/or table1"),
    (["--parts", "table1", "--frames", "1"], "--frames must be at least 2"),
    (["--parts", "table1", "--views", "3"], "--views must be 1, 2 or 1,2"),
])
def test_bench_shape_options_are_checked(argv, message, capsys):
    assert main(["bench", "shape", *argv, "--out", "unused.json"]) == 2
    assert message in capsys.readouterr().err


@pytest.mark.network
def test_reconstruct_study_single_plane_takes_the_size_from_the_seeds(tmp_path, synth_single, population):
    """The viewer's path (sessions.reconstruction.reconstruct_study): a single-plane session study whose
    accepted frames are the mean registered where its own size fits, with the analyst's seeds at the
    true depth: the start shape is the mean scaled by the depth ratio, and it is stored."""
    from recon.pose import Pose
    from sessions.imports import create_study_from_folder
    from sessions.reconstruction import reconstruct_study

    study = create_study_from_folder(synth_single, tmp_path / "study", models="mean")
    for b in ("femur", "tibia"):
        truth = {f: study.pose(f, b, "reference").pose for f in (0, 2)}
        study.save_poses(b, truth, "seed")
        far = {f: Pose.from_rt(p.rotation, p.translation_mm * 1.25) for f, p in truth.items()}  # 25 % further away
        study.save_poses(b, far, "optimised")
        study.accept([0, 2], b)
    out = reconstruct_study(study, method="pca", populations=population)
    assert out.size is not None and set(out.size["bones"]) == {"femur", "tibia"}
    for b in ("femur", "tibia"):
        assert out.size["bones"][b]["scale"] == pytest.approx(0.8, rel=1e-6)
        assert len(out.size["rounds"]) >= 1
    assert out.frames == [0, 2] and set(out.shape_result_ids) == {"femur", "tibia"}
    study.close()


@pytest.mark.network
def test_edge_offset_flags_reach_the_reconstruction(tmp_path, synth_single):
    out = tmp_path / "out"
    assert main(["reconstruct", str(synth_single), "--out", str(out), "--seeds", "2", "--shape-frames", "2",
                 "--edge-offset-px", "femur=1.25,tibia=1.3", "--edge-offset-model", "profile"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["edge_offset_px"] == {"femur": 1.25, "tibia": 1.3} and report["edge_offset_model"] == "profile"
    assert any("edge-offset profile 1 (offsets fixed)" in h["stage"] for h in report["history"])


@pytest.mark.parametrize("value, message", [
    ("wide", "not a number"), ("femur=1.2", "no offset for tibia"), ("femur=1,=2", "BONE=PX"), ("nan", "finite"),
])
def test_a_bad_edge_offset_is_a_one_line_error_and_writes_nothing(tmp_path, value, message, capsys):
    out = tmp_path / "out"
    assert main(["reconstruct", str(tmp_path / "nothing"), "--out", str(out), "--edge-offset-px", value]) == 2
    err = capsys.readouterr().err
    assert message in err and "--edge-offset-px" in err and len(err.strip().splitlines()) == 1
    assert not out.exists()
