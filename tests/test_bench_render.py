"""sessions.bench: the render benchmark's report structure (not its timings)."""

from __future__ import annotations

import json

from sessions.bench import RENDER_TARGETS_MS, bench_render, format_table, synthetic_femur, write_report


def test_synthetic_femur_is_a_closed_outward_10k_face_mesh():
    mesh = synthetic_femur()
    assert mesh.is_closed and mesh.volume_mm3 > 0
    assert 9000 <= mesh.n_faces <= 11000
    lo, hi = mesh.bounding_box_mm
    assert 390 <= (hi - lo)[1] <= 410  # long axis along y


def test_bench_render_report_structure(tmp_path):
    report = bench_render(runs=3, width=160, height=120)
    assert report["runs"] == 3
    assert report["image_size"] == [160, 120]
    assert report["machine"]["cpu_count"] >= 1 and report["machine"]["platform"]
    assert {"numpy", "numba", "scipy", "opencv", "trimesh"} <= set(report["library_versions"])
    assert report["mesh"]["faces"] > 1000 and report["mesh"]["name"]
    assert 0 < report["mesh"]["image_coverage"] < 1
    assert set(report["results"]) == set(RENDER_TARGETS_MS)
    for name, r in report["results"].items():
        assert set(r) >= {"median_ms", "p90_ms", "min_ms", "target_ms", "meets_target"}
        assert 0 < r["min_ms"] <= r["median_ms"] <= r["p90_ms"]
        assert r["target_ms"] == RENDER_TARGETS_MS[name]
        assert isinstance(r["meets_target"], bool)

    table = format_table(report)
    for name in RENDER_TARGETS_MS:
        assert name in table
    assert "median" in table and "160x120" in table

    path = write_report(report, tmp_path / "sub" / "bench.json")
    assert json.loads(path.read_text()) == json.loads(json.dumps(report))
