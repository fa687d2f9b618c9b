"""``fluorokin bench shape`` Table 1: the edge-offset calibration on a sequence that is not evaluated,
the reconstruction of each held-out subject with it, and the report (issue 4 item 6)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from recon.accuracy import outline_edge_offsets
from recon.costs import frame_evidence
from recon.mesh import SurfaceMesh
from recon.pose import Pose
from recon.synth import SynthSettings, flat_image, fluoroscope_cameras


def test_outline_edge_offsets_pool_per_bone_and_overall():
    """Two spheres drawn 2 % smaller than their models: the edges lie 2 % of the radius inside each."""
    cam = fluoroscope_cameras(1)[0]
    tm = trimesh.creation.icosphere(subdivisions=4, radius=30.0)
    meshes = {b: SurfaceMesh(tm.vertices, tm.faces, name=b) for b in ("femur", "tibia")}
    poses = {"femur": Pose.from_rt(np.eye(3), [-60.0, 0.0, 800.0]), "tibia": Pose.from_rt(np.eye(3), [60.0, 0.0, 800.0])}
    drawn = [(SurfaceMesh(0.98 * tm.vertices, tm.faces, name=b), poses[b]) for b in meshes]
    ev = frame_evidence(flat_image(drawn, cam, SynthSettings(flat=True)).image, cam)
    stats = outline_edge_offsets([(meshes, poses, [ev])])
    expected = 0.02 * cam.fx * 30.0 / 800.0
    assert set(stats["per_bone_px"]) == {"femur", "tibia"} and stats["frames"] == 1
    for b in meshes:
        assert stats["per_bone_px"][b] == pytest.approx(expected, abs=0.25)
        assert stats["per_bone_points"][b] > 100
    assert stats["p25_px"] <= stats["median_px"] <= stats["p75_px"]
    assert stats["points"] == sum(stats["per_bone_points"].values())
    with pytest.raises(ValueError, match="calibrate"):
        outline_edge_offsets([])


@pytest.mark.network
def test_table1_calibrates_the_edge_offset_on_another_subject_and_uses_it(population, monkeypatch):
    from sessions import bench_shape, reconstruct_cmd

    used = []
    real = reconstruct_cmd.run_reconstruct

    def spy(*args, **kw):
        used.append(kw.get("options"))
        return real(*args, **kw)

    monkeypatch.setattr(reconstruct_cmd, "run_reconstruct", spy)
    t1 = bench_shape.table1(population, [26], frames=3, views=(1,), width=320, height=240, timing_frames=0,
                            calibration_subject=147)
    cal = t1["edge_offset_calibration"]["1"]
    assert cal["subject"] == 147 and cal["frames"] == bench_shape.CALIBRATION_FRAMES
    assert set(cal["edge_offset_px"]) == {"femur", "tibia"}
    # attenuated images: the steepest gradient lies about a pixel inside the outline (flat images: ~0)
    assert all(0.6 < o < 2.0 for o in cal["edge_offset_px"].values()), cal
    assert [o.edge_offset_px for o in used] == [cal["edge_offset_px"]]  # the evaluated run used it
    (row,) = t1["views"]["1"]["rows"]
    for b in ("femur", "tibia"):
        assert row[b]["rms_mm"] > 0 and 0.5 < row[b]["size_ratio"] < 1.5 and row[b]["knee_rms_mm"] > 0
        sm = t1["views"]["1"]["summary"][b]
        assert sm["knee_mean_mm"] == pytest.approx(row[b]["knee_rms_mm"]) and isinstance(sm["knee_meets_target"], bool)
    report = {"machine": {"cpu_count": 2, "platform": "test"}, "runs": 1, "shape_models": {}, "results": {},
              "library_versions": {},
              "table1": t1}
    text = bench_shape.format_table(report)
    assert "edge offset, 1 view(s): femur" in text and "calibrated on subject 147" in text
    assert "size femur / tibia" in text and "(whole bone / knee region)" in text
    assert "target 1 view(s), knee region, the paper's protocol: mean <= 1.0 mm per bone" in text
    with pytest.raises(ValueError, match="not evaluated"):  # the calibration never uses an evaluated subject
        bench_shape.table1(population, [26], frames=3, views=(1,), timing_frames=0, calibration_subject=26)
