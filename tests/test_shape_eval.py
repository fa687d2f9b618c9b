"""Reconstruction metrics (recon.shape_metrics), distance maps as mesh scalars (sessions.shape_maps) and
the 3-D shape benchmark report (sessions.bench_shape)."""

import json

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from recon.mesh import SurfaceMesh
from recon.shape_data import apply_transform
from recon.shape_metrics import best_fit, evaluate_surface, p2s_stats, rigid_superimpose, signed_distance_map, surface_rms
from recon.ssm import PCAModel
from sessions.models import load_mesh, read_vertex_scalars
from sessions.shape_maps import save_distance_map


def _sphere(radius=20.0, subdivisions=3):
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return SurfaceMesh(s.vertices, s.faces, name="sphere")


def test_surface_rms_is_eq_19():
    a = np.zeros((4, 3))
    b = np.array([[1.0, 0, 0], [0, 2.0, 0], [0, 0, 2.0], [0, 0, 0]])
    assert surface_rms(a, b) == pytest.approx(np.sqrt((1 + 4 + 4) / 4))
    with pytest.raises(ValueError):
        surface_rms(a, b[:3])


def test_p2s_of_a_scaled_sphere():
    truth = _sphere(20.0)
    bigger = truth.vertices * 1.05  # 1 mm outside everywhere (vertices on the sphere of radius 21)
    d = signed_distance_map(bigger, truth.vertices, truth.faces)
    assert np.all(d > 0)
    np.testing.assert_allclose(d, 1.0, atol=0.05)  # facets sit slightly inside the radius
    st = p2s_stats(bigger, truth.vertices, truth.faces)
    assert st["mean"] == pytest.approx(1.0, abs=0.05) and st["max"] >= st["rms"] >= st["mean"]
    assert st["var"] == pytest.approx(np.var(np.abs(d)))
    inside = p2s_stats(truth.vertices * 0.95, truth.vertices, truth.faces)
    assert inside["mean"] == pytest.approx(1.0, abs=0.1)
    assert np.all(signed_distance_map(truth.vertices * 0.95, truth.vertices, truth.faces) < 0)
    half = p2s_stats(bigger, truth.vertices, truth.faces, mask=np.arange(truth.n_vertices) < 10)
    assert half["n"] == 10
    ev = evaluate_surface(bigger, truth.vertices, truth.faces)
    assert ev["rms_eq19"] == pytest.approx(1.0, abs=1e-9)


def test_rigid_superimposition_undoes_a_small_motion():
    truth = _sphere(20.0)
    # an ellipsoid so the rotation is observable
    v = truth.vertices * [1.4, 1.0, 0.8]
    shape = SurfaceMesh(v, truth.faces)
    m = np.eye(4)
    m[:3, :3] = Rotation.from_euler("xyz", [4, -3, 5], degrees=True).as_matrix()
    m[:3, 3] = [1.0, -0.5, 0.8]
    moved = apply_transform(m, v)
    back, t = rigid_superimpose(moved, shape.vertices, shape.faces)
    assert p2s_stats(back, shape.vertices, shape.faces)["mean"] < 0.05
    assert p2s_stats(moved, shape.vertices, shape.faces)["mean"] > 0.5


def test_best_fit_of_a_pca_model_recovers_a_rigidly_moved_member():
    rng = np.random.default_rng(0)
    base = _sphere(20.0, 2).vertices
    shapes = np.stack([base * (1 + 0.1 * rng.normal()) + rng.normal(size=3) * 0 for _ in range(12)])
    model = PCAModel.fit(shapes)
    m = np.eye(4)
    m[:3, :3] = Rotation.from_euler("z", 20, degrees=True).as_matrix()
    m[:3, 3] = [5.0, 0.0, -3.0]
    target = apply_transform(m, base * 1.07)
    r = best_fit(lambda s: model.approximate(s), model.mean_shape(), target)
    assert r["rms_eq19"] < 1e-3


def test_distance_maps_are_written_as_ply_and_vtk_scalars(tmp_path):
    truth = _sphere(20.0)
    recon = SurfaceMesh(truth.vertices * 1.05, truth.faces, name="recon")
    out = save_distance_map(tmp_path / "maps" / "femur_recon", recon, truth)
    assert [p.split(".")[-1] for p in out["files"]] == ["ply", "vtk"]
    assert out["rms_eq19"] == pytest.approx(1.0, abs=1e-9) and out["p2s"]["mean"] == pytest.approx(1.0, abs=0.05)
    ply = tmp_path / "maps" / "femur_recon.ply"
    scalars = read_vertex_scalars(ply)
    np.testing.assert_allclose(scalars["signed_distance_mm"],
                               signed_distance_map(recon.vertices, truth.vertices, truth.faces), rtol=1e-6)
    np.testing.assert_allclose(scalars["vertex_error_mm"], 1.0, atol=1e-6)
    np.testing.assert_allclose(load_mesh(ply).vertices, recon.vertices, atol=1e-9)
    vtk = (tmp_path / "maps" / "femur_recon.vtk").read_text()
    assert "POINT_DATA" in vtk and "signed_distance_mm" in vtk


@pytest.mark.network
def test_bench_shape_report_small(population, tmp_path, monkeypatch, capsys):
    from sessions import bench_shape
    from sessions.bench import write_report
    from sessions.bench_shape import bench_shape_models, format_table
    from viewer.cli import main

    report = bench_shape_models(runs=1, loo_every=100, bones=("tibia",), sigmas_mm=(70.0,), laplacian_subjects=1,
                                fit_subjects=1, timings=False, maps_dir=tmp_path, parts=("3d",))
    for key in ("machine", "library_versions", "runs", "results", "shape_models", "laplacian"):
        assert key in report
    t = report["shape_models"]["tibia"]
    assert t["generalisation"]["folds"] == 4 and len(t["generalisation"]["pca_mean_mm"]) == 10
    assert t["compactness"]["pca"][0] > 0.99
    assert {"pca_k10", "kpca_sigma70_k10"} <= set(t["best_fit"])
    assert t["best_fit"]["pca_k10"]["rms_mean_mm"] < 0.1
    lsd = report["laplacian"]["setups"]["mlap90"]["mean"]["closest"]
    assert lsd["aligned"]["p2s_mean"] < lsd["before"]["p2s_mean"]
    assert any(p.suffix == ".vtk" for p in tmp_path.iterdir())
    text = format_table(report)
    assert "compactness" in text and "Laplacian" in text and "timings" in text
    json.loads(write_report(report, tmp_path / "bench-shape.json").read_text())

    # `fluorokin bench shape` dispatches to bench_shape_models (patched here: the full run takes minutes)
    seen = {}
    monkeypatch.setattr(bench_shape, "bench_shape_models", lambda **kw: seen.update(kw) or report)
    assert main(["bench", "shape", "--runs", "1", "--parts", "3d", "--out", str(tmp_path / "cli.json")]) == 0
    assert seen["runs"] == 1 and seen["parts"] == ("3d",)
    assert json.loads((tmp_path / "cli.json").read_text())["benchmark"] == "shape"
    assert "Laplacian template deformation" in capsys.readouterr().out


def _rod(length_mm=400.0, n=801):
    """Points along a bone-like rod on +y (model frame: y superior) with a little girth."""
    y = np.linspace(0.0, length_mm, n)
    a = np.linspace(0.0, 40 * np.pi, n)
    return np.column_stack([10 * np.cos(a), y, 10 * np.sin(a)])


def test_knee_region_is_the_papers_120_mm_at_each_bones_knee_end():
    from recon.shape_metrics import knee_region

    v = _rod()
    femur = knee_region(v, "femur")  # distal end: y = 0
    tibia = knee_region(v, "tibia")  # proximal end: y = 400
    assert femur.sum() == tibia.sum() == 241  # 0..120 mm at 0.5 mm spacing
    assert v[femur, 1].max() == pytest.approx(120.0) and v[tibia, 1].min() == pytest.approx(280.0)
    assert knee_region(v, "femur", extent_mm=60.0).sum() == 121
    with pytest.raises(ValueError, match="patella"):
        knee_region(v, "patella")


@settings(max_examples=25, deadline=None)
@given(st.floats(-0.05, 0.05), st.floats(0.0, 2 * np.pi), st.floats(-50, 50))
def test_knee_region_rms_ignores_the_shaft_and_any_rigid_motion(stretch, angle, shift):
    """A shaft stretched beyond the knee region leaves the knee-region RMS at 0 whatever the rigid pose;
    the whole-bone eq. 19 sees the stretch."""
    from recon.shape_data import similarity_transform
    from recon.shape_metrics import knee_region_rms

    truth = _rod()
    rec = truth.copy()
    beyond = rec[:, 1] > 150.0  # the femur's shaft, outside its knee region
    rec[beyond, 1] = 150.0 + (rec[beyond, 1] - 150.0) * (1 + stretch)
    moved = apply_transform(np.vstack([np.hstack([Rotation.from_rotvec([0, 0, angle]).as_matrix(), [[shift], [0], [0]]]),
                                       [0, 0, 0, 1]]), rec)
    rms, n = knee_region_rms(moved, truth, "femur")
    assert n == 241 and rms < 1e-6
    whole = surface_rms(apply_transform(similarity_transform(moved, truth), moved), truth)
    assert whole >= 0.0 and (abs(stretch) < 1e-3 or whole > 0.1)
    with pytest.raises(ValueError, match="correspondence"):
        knee_region_rms(moved[:-1], truth, "femur")
