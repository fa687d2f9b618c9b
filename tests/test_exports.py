"""sessions.exports and the `fluorokin session` CLI: round trips import(export(x)) == x."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from _study_helpers import make_inputs, make_study
from recon import kinematics as K
from recon.pose import Pose
from sessions.exports import ExportError, export, export_mesh, read_export
from sessions.imports import create_study, import_poses
from sessions.pose_files import read_jts, read_tra


@pytest.fixture
def posed(tmp_path):
    """Six frames; femur and tibia with known joint angles; frames 0-3 accepted for both, 4 for femur only."""
    s = make_study(tmp_path, n=6)
    femur = Pose.from_jt_euler312(10, -20, 900, 5, -3, 2)
    for i in range(6):
        tib = Pose(femur.matrix @ K.joint_matrix(15.0 * i, 2.0, -4.0, 1.0, 3.0, -30.0))
        s.save_pose(i, "femur", femur, "seed")
        s.save_pose(i, "tibia", tib, "optimised", cost=0.1 * i)
    s.accept(range(4), "femur", who="alice")
    s.accept(range(4), "tibia", who="bob")
    s.accept([4], "femur")
    yield s
    s.close()


def test_csv_accepted_only_with_kinematics(posed, tmp_path):
    r = export(posed, "csv", tmp_path / "out.csv")
    assert r["rows"] == 9 and r["kinematics_frames"] == 4
    rows = list(csv.DictReader(open(tmp_path / "out.csv")))
    assert [(int(x["frame"]), x["bone"]) for x in rows[:3]] == [(0, "femur"), (0, "tibia"), (1, "femur")]
    t2 = [x for x in rows if x["frame"] == "2" and x["bone"] == "tibia"][0]
    assert t2["accepted_by"] == "bob" and t2["pose_kind"] == "optimised" and float(t2["cost"]) == pytest.approx(0.2)
    assert float(t2["flexion_deg"]) == pytest.approx(30.0) and float(t2["adduction_deg"]) == pytest.approx(2.0)
    assert float(t2["internal_rotation_deg"]) == pytest.approx(-4.0)
    assert (float(t2["ml_mm"]), float(t2["ap_mm"]), float(t2["pd_mm"])) == (
        pytest.approx(1.0), pytest.approx(3.0), pytest.approx(-30.0))
    assert "not smoothed" in t2["kinematics"]
    f4 = [x for x in rows if x["frame"] == "4"][0]
    assert f4["bone"] == "femur" and f4["flexion_deg"] == "" and f4["kinematics"] == ""
    jt = [float(f4[c]) for c in ("x_mm", "y_mm", "z_mm", "z_rot_deg", "x_rot_deg", "y_rot_deg")]
    np.testing.assert_allclose(jt, [10, -20, 900, 5, -3, 2], atol=1e-9)


def test_smoothing_is_marked(posed, tmp_path):
    export(posed, "csv", tmp_path / "s.csv", smoothing_sigma_frames=1.0)
    rows = list(csv.DictReader(open(tmp_path / "s.csv")))
    assert all("smoothed: gaussian sigma=1 frames" in x["kinematics"] for x in rows if x["kinematics"])
    export(posed, "json", tmp_path / "s.json", smoothing_sigma_frames=1.0)
    doc = json.loads((tmp_path / "s.json").read_text())
    assert doc["kinematics"]["smoothed"] is True and doc["kinematics"]["smoothing_sigma_frames"] == 1.0


@pytest.mark.parametrize("fmt", ["csv", "json"])
def test_csv_and_json_round_trip_exactly(posed, tmp_path, fmt):
    out = tmp_path / f"all.{fmt}"
    export(posed, fmt, out, accepted_only=False)
    table = read_export(out)
    for bone in ("femur", "tibia"):
        assert sorted(table[bone]) == list(range(6))
        for i, m in table[bone].items():
            np.testing.assert_array_equal(m, posed.pose(i, bone).pose.matrix)  # bit-exact
    # import(export(x)) == x through a fresh study
    kw = make_inputs(tmp_path / "b", n=6)
    with create_study(tmp_path / "b" / "study", **kw) as other:
        import_poses(other, "tibia", out, kind="optimised")
        for i in range(6):
            np.testing.assert_array_equal(other.pose(i, "tibia").pose.matrix, posed.pose(i, "tibia").pose.matrix)


def test_tra_round_trip_and_gaps(posed, tmp_path):
    export(posed, "tra", tmp_path / "a.tra")
    frames = read_tra(tmp_path / "a.tra")
    assert len(frames) == 6 and all(len(f) == 2 for f in frames)
    assert frames[4][1] is None and frames[5][0] is None and frames[4][0] is not None
    np.testing.assert_array_equal(frames[2][1].matrix, posed.pose(2, "tibia").pose.matrix)
    kw = make_inputs(tmp_path / "b", n=6)
    with create_study(tmp_path / "b" / "study", **kw) as other:
        r = import_poses(other, "tibia", tmp_path / "a.tra", "cam1")  # column chosen by bone order
        assert r["frames"] == [0, 1, 2, 3] and r["skipped"] == 2
        for i in range(4):
            np.testing.assert_array_equal(other.pose(i, "tibia").pose.matrix, posed.pose(i, "tibia").pose.matrix)


def test_jts_round_trip_and_refusal_of_gaps(posed, tmp_path):
    with pytest.raises(ExportError, match="holds one bone"):
        export(posed, "jts", tmp_path / "x.jts")
    with pytest.raises(ExportError, match=r"frame\(s\) 4-5 are not accepted"):
        export(posed, "jts", tmp_path / "x.jts", bone="tibia")
    assert not (tmp_path / "x.jts").exists()
    export(posed, "jts", tmp_path / "t.jts", bone="tibia", accepted_only=False)
    back = read_jts(tmp_path / "t.jts")
    for i, p in enumerate(back):
        assert p.allclose(posed.pose(i, "tibia").pose, atol_mm=1e-6, atol_deg=1e-6)
    export(posed, "jts", tmp_path / "f.jts", bone="femur", frames=range(5))
    assert len(read_jts(tmp_path / "f.jts")) == 5
    kw = make_inputs(tmp_path / "b", n=6)
    with create_study(tmp_path / "b" / "study", **kw) as other:
        import_poses(other, "tibia", tmp_path / "t.jts")
        for i in range(6):
            assert other.pose(i, "tibia").pose.allclose(posed.pose(i, "tibia").pose, 1e-6, 1e-6)


def test_export_mesh_with_distance_scalars(posed, tmp_path):
    from sessions.bench import synthetic_femur
    from sessions.models import load_mesh, read_vertex_scalars, save_mesh

    ref = synthetic_femur(n_around=16, n_along=12, length_mm=300.0)
    bigger = ref.with_vertices(ref.vertices * 1.02)
    sid = posed.add_shape_result("femur", "pca", [1.0, 2.0], mesh=bigger)
    mesh_id = posed.meshes("femur")[0]["id"]
    save_mesh(tmp_path / "ref.ply", ref)
    r = export_mesh(posed, tmp_path / "d.ply", mesh_id=mesh_id, reference=tmp_path / "ref.ply")
    d = read_vertex_scalars(tmp_path / "d.ply")["distance_mm"]
    assert len(d) == bigger.n_vertices and r["distance_max_mm"] > 0
    assert np.median(d) > 0  # the scaled-up mesh lies outside the reference
    export_mesh(posed, tmp_path / "d.vtk", mesh_id=mesh_id, reference="femur")
    assert "distance_mm" in (tmp_path / "d.vtk").read_text()
    assert load_mesh(tmp_path / "d.ply", kind="other").n_vertices == bigger.n_vertices
    assert sid == 1


def test_point_to_surface_is_exact_on_a_cube():
    import trimesh

    from recon.surface_distance import point_to_surface

    cube = trimesh.creation.box(extents=(1, 1, 1))  # [-0.5, 0.5]^3, outward faces
    pts = np.array([[0.5, 0.5, 2.0], [0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [2.0, 2.0, 0.0], [0.2, 0.5, 0.1]])
    d = point_to_surface(pts, cube.vertices, cube.faces, k=12)
    np.testing.assert_allclose(d, [1.5, -0.5, -0.4, np.hypot(1.5, 1.5), 0.0], atol=1e-9)
    np.testing.assert_allclose(point_to_surface(pts, cube.vertices, cube.faces, signed=False),
                               np.abs(d), atol=1e-12)


# ----------------------------------------------------------------------------------------------
# The CLI
# ----------------------------------------------------------------------------------------------
def test_session_cli_end_to_end(tmp_path, capsys):
    from sessions.pose_files import write_jts
    from viewer.cli import main

    kw = make_inputs(tmp_path, n=4, cameras=2)
    study = tmp_path / "study"
    argv = ["session", "new", str(study), "--user", "carol"]
    for name, src in kw["cameras"].items():
        argv += ["--camera", f"{name}={src}", "--calibration", f"{name}={kw['calibrations'][name]}"]
    argv += ["--model", f"femur={kw['models']['femur']}", "--model", f"tibia={kw['models']['tibia']}",
             "--acs", "femur=model-axes", "--acs", "tibia=model-axes"]
    assert main(argv) == 0
    assert "created study" in capsys.readouterr().out
    poses = [Pose.from_jt_euler312(i, 2, 800, 10 * i, 0, 0) for i in range(4)]
    write_jts(tmp_path / "f.jts", poses)
    write_jts(tmp_path / "t.jts", [Pose.from_jt_euler312(i, -40, 800, 10 * i, 0, 0) for i in range(4)])
    assert main(["session", "import-poses", str(study), "--bone", "femur", "--camera", "cam1", str(tmp_path / "f.jts")]) == 0
    assert main(["session", "import-poses", str(study), "--bone", "tibia", "--camera", "cam1", str(tmp_path / "t.jts")]) == 0
    assert main(["session", "accept", str(study), "--bone", "femur", "--frames", "0-2", "--user", "dan"]) == 0
    assert main(["session", "accept", str(study), "--bone", "tibia", "--frames", "0-1,3"]) == 0
    capsys.readouterr()
    assert main(["session", "info", str(study)]) == 0
    out = capsys.readouterr().out
    assert "accepted 3" in out and "sha256 verified" in out and "dan" in out
    assert main(["session", "export", str(study), "--format", "csv", "--out", str(tmp_path / "o.csv")]) == 0
    rows = list(csv.DictReader(open(tmp_path / "o.csv")))
    assert len(rows) == 6 and {r["accepted_by"] for r in rows if r["bone"] == "femur"} == {"dan"}
    assert main(["session", "export", str(study), "--format", "json", "--out", str(tmp_path / "o.json")]) == 0
    assert main(["session", "export", str(study), "--format", "tra", "--out", str(tmp_path / "o.tra")]) == 0
    assert main(["session", "export", str(study), "--format", "jts", "--bone", "femur", "--all",
                 "--out", str(tmp_path / "o.jts")]) == 0
    assert [p.allclose(q, 1e-6, 1e-6) for p, q in zip(read_jts(tmp_path / "o.jts"), poses)] == [True] * 4
    assert main(["session", "undo", str(study)]) == 0
    assert "undid event" in capsys.readouterr().out
    assert main(["session", "redo", str(study)]) == 0
    capsys.readouterr()
    assert main(["session", "info", str(study), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["bones"][1]["accepted"] == 3 and info["history"][0]["kind"] == "redo"
    assert main(["session", "history", str(study)]) == 0


def test_session_cli_errors_are_one_line_exit_2(tmp_path, capsys):
    from viewer.cli import main

    kw = make_inputs(tmp_path, n=2)
    assert main(["session", "new", str(tmp_path / "s"), "--camera", f"../../x={kw['cameras']['cam1']}",
                 "--calibration", f"../../x={kw['calibrations']['cam1']}"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "camera name '../../x' is not allowed" in err
    assert not (tmp_path / "s").exists()
    assert main(["session", "info", str(tmp_path / "nope")]) == 2
    assert "not a fluorokin study" in capsys.readouterr().err
    assert main(["session", "new", str(tmp_path / "s"), "--camera", "cam1"]) == 2
    assert "expected NAME=VALUE" in capsys.readouterr().err
