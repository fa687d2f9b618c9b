"""Benchmark of the scalar registration energies: ms per evaluation and accuracy from perturbed starts.

Compares, on one attenuated synthetic frame of the population's mean knee (deep knee bend at
60 deg flexion, single plane, ``width x height``), the KPCA hybrid energy
(:class:`recon.hybrid.HybridEnergy`), the DRR normalised cross-correlation
(:class:`recon.drr.DrrNccCost`) and the edge-distance :class:`recon.costs.FrameCost` (its scalar
cost without the Jacobian, as a derivative-free search sees it):

* time per evaluation (median, p90, min over ``runs`` calls, after a warm-up): femur alone, and
  femur + tibia (hybrid with the collision score of Algorithm 2);
* accuracy: ``starts`` starts perturbed by up to +/-2 mm and +/-3 deg from the truth in each
  JointTrack parameter (rotations about the model origin, at the knee), each
  registered by :func:`recon.energy.register_energy` (pattern search); errors at the femur's
  articular centroid (x, y in-plane, z depth, mm) and of the rotation about the line of sight
  (deg): median and maximum of the absolute values, evaluations and seconds per registration.

Run ``fluorokin bench energy [--runs N] [--starts K] [--width W --height H] [--out FILE]`` (needs the bone
population, fetched once). Times measured on a shared machine are upper bounds.
"""

from __future__ import annotations

import os
import platform
import time

import numpy as np

from .bench import _versions, results_table, time_ms, timing_stats

__all__ = ["bench_energy", "format_table"]


def _scene(width: int, height: int):
    from recon.costs import BoneState
    from recon.knee import knee_from_population
    from recon.mesh import SurfaceMesh
    from recon.motion import deep_knee_bend
    from recon.pose import Pose
    from recon.synth import FluoroscopeSettings, SynthSettings, fluoroscope_cameras, synth_bone, synthesize_knee

    from .population import load_population

    knee = knee_from_population(load_population(), "mean")
    rig = FluoroscopeSettings(width=width, height=height, detector_width_mm=256.0 * width / 640.0)
    cam = fluoroscope_cameras(1, rig)[0]
    poses = deep_knee_bend(knee, 3, knee_position_mm=rig.knee_position_mm).poses(1)
    s = SynthSettings()
    bones = {n: synth_bone(m, s) for n, m in knee.meshes().items()}
    image = synthesize_knee(knee, bones, poses, cam, s, rng=0).image
    t, f = knee.tibia, knee.fibula
    shank = SurfaceMesh(np.vstack([t.vertices, f.vertices]), np.vstack([t.faces, f.faces + t.n_vertices]), name="tibia")
    truth = [BoneState(Pose(poses["femur"])), BoneState(Pose(poses["tibia"]))]
    return knee, shank, cam, image, truth


def bench_energy(runs: int = 20, starts: int = 5, width: int = 640, height: int = 480, seed: int = 0) -> dict:
    """The JSON-ready report (see the module notes)."""
    from scipy.spatial.transform import Rotation

    from recon.costs import BoneState, CostWeights, FrameCost, frame_evidence
    from recon.pose import Pose
    from recon.drr import DrrNccCost
    from recon.energy import FrameCostEnergy, register_energy
    from recon.hybrid import CondyleCollision, HybridEnergy, hybrid_view

    runs, starts = int(runs), int(starts)
    if runs < 1 or starts < 0:
        raise ValueError(f"runs must be >= 1 and starts >= 0, got {runs}, {starts}")
    knee, shank, cam, image, truth = _scene(int(width), int(height))
    femur = knee.femur
    t0 = time.perf_counter()
    view = hybrid_view(image, cam)
    evidence = frame_evidence(image, cam)
    frame_ms = {"hybrid_view (bilateral + Canny)": (time.perf_counter() - t0) * 1e3}
    hybrid1 = HybridEnergy([femur], [view])
    hybrid2 = HybridEnergy([femur, shank], [view], collision=CondyleCollision.from_knee(knee, tibia=shank))
    drr1 = DrrNccCost([femur], [cam], [image])
    drr2 = DrrNccCost([femur, shank], [cam], [image])
    edge1 = FrameCostEnergy(FrameCost([femur], [evidence], 5.0, contour="all", polarity=1, edge_offset_px=0.5))
    edge2 = FrameCostEnergy(FrameCost([femur, shank], [evidence], 5.0, contour="all", polarity=1, edge_offset_px=0.5,
                                      weights=CostWeights(collision=0.0)))
    tasks = {
        "hybrid femur": (hybrid1, truth[:1]), "hybrid femur+tibia": (hybrid2, truth),
        "drr femur": (drr1, truth[:1]), "drr femur+tibia": (drr2, truth),
        "edge femur": (edge1, truth[:1]), "edge femur+tibia": (edge2, truth),
    }
    for energy, st in tasks.values():
        for _ in range(3):
            energy.evaluate(st)  # numba compilation / cache loading, per-mesh caches
    results = {name: timing_stats(time_ms(lambda e=e, s=s: e.evaluate(s), runs), None)
               for name, (e, s) in tasks.items()}

    rng = np.random.default_rng(seed)
    art = femur.vertices[knee.femur_articular].mean(axis=0)
    jt = truth[0].pose.as_jt_euler312()
    start_states = [BoneState(Pose.from_jt_euler312(*(jt + np.r_[rng.uniform(-2, 2, 3), rng.uniform(-3, 3, 3)])))
                    for _ in range(starts)]
    schedules = {
        "hybrid": [hybrid1.with_scale(2.0), hybrid1],
        "drr": drr1,
        "edge": [FrameCostEnergy(edge1.cost.with_truncation(t)) for t in (20.0, 10.0, 5.0)],
    }
    accuracy = {}
    for name, energy in schedules.items():
        rows = []
        for s0 in start_states:
            res = register_energy(energy, [s0], method="pattern")
            d = res.pose.apply(art[None])[0] - truth[0].pose.apply(art[None])[0]
            rz = float(np.degrees(Rotation.from_matrix(res.pose.rotation @ truth[0].pose.rotation.T).as_rotvec())[2])
            rows.append([abs(d[0]), abs(d[1]), abs(d[2]), abs(rz), res.evaluations, res.seconds])
        a = np.array(rows) if rows else np.zeros((0, 6))
        accuracy[name] = {
            key: {"median": float(np.median(a[:, i])) if len(a) else None, "max": float(np.max(a[:, i])) if len(a) else None}
            for i, key in enumerate(("x_mm", "y_mm", "z_mm", "rz_deg", "evaluations", "seconds"))
        }
    return {
        "benchmark": "energy",
        "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(),
                    "processor": platform.processor() or platform.machine(),
                    "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None},
        "library_versions": _versions(),
        "scene": {"knee": "population mean", "frame": "attenuated, deep knee bend 60 deg flexion, single plane",
                  "femur_faces": int(femur.n_faces), "tibia_faces": int(shank.n_faces)},
        "image_size": [int(width), int(height)],
        "runs": runs,
        "starts": starts,
        "per_frame_ms": frame_ms,
        "results": results,
        "accuracy": accuracy,
    }


def format_table(report: dict) -> str:
    width, height = report["image_size"]
    m = report["machine"]
    header = [
        f"energy benchmark: ms per evaluation, image {width}x{height}, {report['runs']} runs, {m['cpu_count']} CPUs "
        f"(load {', '.join(f'{x:.1f}' for x in (m.get('load_average') or []))}; shared machine: upper bounds)",
        f"scene: {report['scene']['frame']}; femur {report['scene']['femur_faces']} faces, tibia+fibula "
        f"{report['scene']['tibia_faces']} faces",
    ]
    lines = [results_table(report, header, first_column="energy"), "",
             f"registration from {report['starts']} starts (+/-2 mm, +/-3 deg), pattern search: |error| median / max",
             f"{'energy':<10}{'x mm':>14}{'y mm':>14}{'z mm':>14}{'rz deg':>14}{'evals':>10}{'s':>8}", "-" * 84]
    for name, acc in report["accuracy"].items():
        if acc["x_mm"]["median"] is None:
            continue
        cells = [f"{acc[k]['median']:.2f} / {acc[k]['max']:.2f}" for k in ("x_mm", "y_mm", "z_mm", "rz_deg")]
        lines.append(f"{name:<10}" + "".join(f"{c:>14}" for c in cells)
                     + f"{acc['evaluations']['median']:>10.0f}{acc['seconds']['median']:>8.1f}")
    return "\n".join(lines)
