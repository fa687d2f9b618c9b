"""``fluorokin bench shape`` (3-D part): shape models and template deformation on the bone population.

What it measures, per bone (femur, tibia), on the documented split of
:mod:`recon.shape_data` (rigid Procrustes, size kept; 10 held-out evaluation subjects,
seed 4; outliers 89, 170, 271 excluded from both):

* ``compactness``: cumulative variance fraction against the number of components for
  linear PCA and for kernel PCA at the paper's sigma sweep (Fig. 16).
* ``generalisation``: leave-one-out RMS (Eq. 19, mm) against the number of components
  1..10, linear PCA and KPCA for every sigma (Fig. 15), over every ``loo_every``-th
  training subject (all of them with ``loo_every=1``); and the same on the held-out
  subjects with models trained on the training set.
* ``best_fit``: the best 3-D-to-3-D fit of each model to each held-out subject (rigid
  alignment alternating with projection; the paper quotes 0.6-0.7 mm), RMS (Eq. 19) and
  point-to-surface statistics.
* ``laplacian``: Karade's template deformation of the mean femur to each held-out
  subject's simulated biplane outlines (:func:`recon.laplacian.deform_to_contours`),
  known pose, two camera set-ups (:func:`recon.synth.fluoroscope_cameras` with its
  default 75 deg oblique pair, and a 90 deg ML/AP pair as in the paper), SOM and
  closest-point correspondences: point-to-surface statistics before / after the
  alignment / after the deformation over the vertices seen by both images, and Eq. 19
  over those and over the whole bone.
* ``results``: timings (median / p90 / min ms) in the table every benchmark prints.

* ``table1`` (:func:`table1`): the KPCA paper's Table 1 layout -- per held-out subject the
  femur and tibia surface RMS (eq. 19 over corresponding vertices after rigid
  superimposition, size kept) of ``fluorokin reconstruct`` (the user's path:
  :func:`sessions.reconstruct_cmd.run_reconstruct` on a ``fluorokin synth`` folder: frame 0
  seeded 2 mm / 2 deg off the truth, tracked with the mean shape, two-stage reconstruction
  over every frame), mean +/- SD, for single-plane and biplane synthetic deep knee bends,
  with the time of each run; and a 120-frame two-bone single-plane run timed against the
  3-minute target (``reconstruct_120f_2bones`` in the timing table).

Caveat: the population's subjects are 10-mode PCA reconstructions, so linear PCA with 10
components rebuilds held-out subjects almost exactly (what remains is the rigid
alignment's residue); the component sweep is the informative part.

Measured Table 1, current defaults (profile edge offsets refining each joint round, single-plane
neighbour sweep and depth anchors; ``fluorokin bench shape --parts table1 --subjects 5 --frames 60
--views 1`` and ``... --views 2 --track-frames 0`` side by side, one thread each, on the 2 cores:
times are upper bounds). Whole-bone RMS / knee-region RMS (the paper's region: 120 mm from the joint)
--------------------------------------------------------------------------------------------
Calibration as below (subject 282). Subjects 26/147/163/198/230.

* Single plane: femur 2.57/1.19/0.47/0.33/1.67 mm (1.24 ± 0.92; knee region 0.49 ± 0.27), tibia
  0.37/0.25/1.92/0.93/0.85 mm (0.86 ± 0.66; knee region 0.43 ± 0.21). Target 1.0 mm: knee region met
  (both bones); whole bone tibia met, femur MISSED by 0.24 mm (26's femur is 2.3 % small, 230's 1 %: the
  cost is biased there, see recon.reconstruct). 112-170 s per run. With ``edge_offset_rounds=2`` (the
  120-frame run then took 195 s): femur 1.98/1.09/0.49/0.29/1.45 (1.06), tibia 0.40/0.26/1.87/0.64/1.00
  (0.83), knee region 0.44 / 0.41 mm.
* 120-frame two-bone single-plane run (subject 26): 168 s with the biplane rows running on the other core,
  158 s alone (a run calibrated on subject 147 instead; target 180 s met); femur 2.94 / tibia 0.49 mm (knee region 1.07 / 0.34 mm). Of the 168 s:
  tracking 61, joint stage 93 (its neighbour sweep 34, profile offsets 6), final posing 11.
* Biplane: femur 0.19/0.64/0.35/1.60/1.41 mm (0.84 ± 0.63; knee region 0.22 ± 0.14), tibia
  0.18/0.62/0.72/0.36/0.69 mm (0.51 ± 0.23; knee region 0.24 ± 0.07). Target 0.8 mm: knee region met;
  whole bone tibia met, femur MISSED by 0.04 mm. 198 and 230 keep a femur 1 % off in size (1.011, 0.991)
  with the knee region right (0.37, 0.33 mm): the shaft beyond the images follows the shape modes.
  171-231 s per run. With ``edge_offset_rounds=2``: femur 0.15/0.63/0.30/1.44/1.48 (0.80), tibia
  0.18/0.63/0.63/0.28/0.73 (0.49).
* The whole bone is the stricter measure: the paper's CT (its models and its Table 1) covers the knee
  region only, our bones are whole (femur 282-436 mm here) and a 640x480 knee view sees ~200 mm of them.

Before (constant edge offset, no sweep), with the edge offset calibrated, outline-only contours, the per-frame prior (6e-3
one view, 6e-5 two), the shape truncations per view count and the single-plane depth anchors
(``fluorokin bench shape --parts table1 --subjects 5 --frames 60 --views 1`` and the biplane rows of a
``--views 1,2`` run made before the single-plane prior and truncations changed -- biplane defaults are
the same; one run after the other on the 2 cores shared with other helpers, load average 1.5-4:
times are upper bounds)
--------------------------------------------------------------------------------------------
Calibration (subject 282, 6 frames, not evaluated): single plane femur 1.29 / tibia 1.36 px, biplane
1.23 / 1.27 px (outline median 1.31 / 1.24 px).

* Single plane, subjects 26/147/163/198/230: femur 0.98/0.88/1.36/0.34/1.63 mm (1.04 ± 0.49), tibia
  0.74/0.60/2.43/2.19/6.12 mm (2.42 ± 2.23); target 1.0 mm MISSED (femur by 0.04 mm, tibia by 1.4 mm).
  The single-plane tibia is bistable: 147 gave 0.45 mm with its offset 1.360 px and 5.11 mm with
  1.361 px (the same otherwise; prior 6e-5 then), so one subject's tibia row can move by mm between
  runs. Size ratios 0.99-1.01 (femur), 0.95-1.02 (tibia; 230 is 5 % small). 61-104 s per run.
* Biplane: femur 0.20/0.29/0.49/2.07/1.70 mm (0.95 ± 0.87), tibia 0.22/0.74/0.98/0.62/0.83 mm
  (0.68 ± 0.29); target 0.8 mm: tibia met, femur MISSED by 0.15 mm (198 and 230; size ratios 1.014
  and 0.989, all others within 0.3 %). 98-133 s per run.
* 120-frame two-bone single-plane run (subject 26): 92 s (target 180 s met); femur 0.96, tibia 0.39 mm.

Before (same command, contour "all", edge offset 0.5 px, prior 2e-4 without the ``/ F``, no depth
anchors; side by side with other benchmarks, load average 4-7)
--------------------------------------------------------------------------------------------
Protocol: 6 analyst seeds (truth 2 mm / 2 deg off) per sequence, tracking with the tracking
preset, single-plane size from the seeds' depths, biplane start = mean scaled by the seeds'
fitted scale, shape stage over 30 of the 60 frames.

* Single-plane, subjects 26/147/163/198/230: femur 1.31/0.87/1.93/2.28/4.54 mm (2.19 ± 1.43),
  tibia 1.43/9.39/7.15/0.89/2.65 mm (4.30 ± 3.76); target 1.0 mm MISSED (femur by 2x, tibia by
  4x; before this protocol 14.65 / 13.47 mm over 20-frame sequences). 136-472 s per run. The
  tibia (with its fibula) fails on 147 and 163: its depth runs off in the joint stage (world
  placement 320 / 34 mm off; the 10 % guard on the size re-check stops it growing, not the
  drift). Femur first pass: in-plane 8-38 mm, ~220 mm too deep for the two subjects the mean
  is ~25 % too large for: the size must come from the seeds.
* Biplane: femur 1.04/1.40/1.92/2.37/3.69 mm (2.08 ± 1.03), tibia 2.05/2.70/1.24/0.47/1.27 mm
  (1.54 ± 0.85); target 0.8 mm MISSED (by 2.6x / 1.9x; before: one subject, 3.91 / 3.20 mm).
  256-576 s per run. First pass (scaled mean) world RMS 5-19 mm median, final 1-6 mm.
* 120-frame two-bone single-plane run (subject 26): 130 s wall, target 180 s met (before
  2667 s): tracking 35 s (evidence, 6 seeds, 120 frames), joint stage 5 s over 30 frames,
  final posing of the other 82 frames 8 s, the rest model fitting, import and I/O. Its femur
  is 7.30 mm (tibia 0.86): with 30 of 112 frames in the shape stage; measured separately on
  the same sequence, 60 shape frames 3.39 / 0.64 mm (375 s loaded), 30 frames 6.02 / 0.53 mm.

Measured (full run, ``loo_every=1``: 314 folds; 2 busy cores, 19 min)
--------------------------------------------------------------------
* Compactness: PCA's first mode (size) holds 99.6 % (femur) / 99.7 % (tibia) of the
  variance; KPCA's first axis 1.7 % (sigma 1) ... 98.6 % (sigma 200) -- KPCA is more
  compact the wider the kernel, never more than PCA.
* Leave-one-out RMS, femur, k = 1 / 3 / 5 / 10 components: PCA 1.54 / 0.79 / 0.47 / 0.06
  mm; best KPCA (sigma 200) 1.76 / 0.96 / 0.60 / 0.20; sigma 50: 5.6 / 1.6 / 1.0 / 0.41;
  sigma 1 and 10 unusable (tens of mm). Tibia: PCA 1.04 / 0.58 / 0.37 / 0.05, KPCA
  sigma 200 1.14 / 0.70 / 0.46 / 0.09. Held-out subjects alike.
  **KPCA does not beat PCA on this population at any number of components or sigma**:
  the population is one dominant size mode plus small linear modes (it *is* a linear
  model), with none of the clusters the paper argues from.
* Best 3-D-to-3-D fit to the 10 held-out subjects (rigid + shape, RMS eq. 19): PCA 10
  components 0.04 mm (femur and tibia; trivially small, see the caveat), 5 components
  0.38 / 0.32 mm; KPCA sigma 200, 10 components 0.16 / 0.06 mm, 5 components 0.45 /
  0.41 mm. The paper's 0.6-0.7 mm is for real CT meshes, which this population cannot
  provide.
* Laplacian deformation of the mean femur to 10 held-out subjects' simulated outlines
  (point-to-surface over the vertices both images see, mean / RMS / max mm): template
  at the known pose 3.23 / 3.69 / 6.95; after the similarity alignment 0.61-0.65 / 0.77-0.80;
  after one SOM + Laplacian pass 0.57 / 0.76 / 2.76 (75 deg oblique pair, 7 of 10
  subjects improved) and 0.43 / 0.61 / 2.75 (90 deg ML/AP pair, 9 of 10); with
  closest-point correspondences 0.51 / 0.66 / 2.06 and 0.35 / 0.51 / 2.17 (10 of 10
  improved). Eq. 19 over the whole femur stays at 9.7 mm: the shaft and head are outside
  both images and follow the similarity's scale. About 0.6-2 s per case.
"""

from __future__ import annotations

import os
import platform
import shutil
import time
from pathlib import Path

import numpy as np

from .bench import _versions, results_table, time_ms, timing_stats

__all__ = ["bench_shape_models", "shape_model_tables", "laplacian_table", "table1", "format_table", "place_bone",
           "calibrate_edge_offsets",
           "TABLE1_TARGETS_MM", "TIMING_TARGET_S"]

#: Table 1 targets (mean RMS, mm) per number of views, both bones (issue 4 item 6).
TABLE1_TARGETS_MM = {1: 1.0, 2: 0.8}
#: A 120-frame two-bone sequence is reconstructed within this (s, 2 cores).
TIMING_TARGET_S = 180.0
#: Table 1's edge-offset calibration sequence: frames and noise seed (its subject: the first held-out one
#: not evaluated, else a training subject -- the calibration measures the images' edges, no shape model).
CALIBRATION_FRAMES = 6
CALIBRATION_SEED = 1000


def place_bone(vertices, frame, rotation, position_mm) -> np.ndarray:
    """Vertices moved so the bone's anatomical ``frame`` (4x4 frame -> vertices) sits at
    ``position_mm`` with axes ``rotation`` (3x3, anatomical -> world)."""
    pose = np.eye(4)
    pose[:3, :3] = rotation
    pose[:3, 3] = position_mm
    m = pose @ np.linalg.inv(frame)
    return np.asarray(vertices, float) @ m[:3, :3].T + m[:3, 3]


def _best_sigma(test_rms: dict, k_index: int) -> float:
    return min(test_rms, key=lambda s: test_rms[s][k_index])


def shape_model_tables(pop, sigmas_mm=None, components=range(1, 11), loo_every: int = 10,
                       n_neighbours: int = 20, compactness_components: int = 20, fit_subjects=None) -> dict:
    """Compactness, generalisation, held-out RMS and best 3-D fits for one bone (see the module notes)."""
    from recon import kpca as kp
    from recon.shape_data import surface_rms, training_set
    from recon.shape_metrics import best_fit, p2s_stats
    from recon.ssm import PCAModel
    from recon.ssm import generalisation as pca_generalisation

    sigmas = tuple(float(s) for s in (kp.PAPER_SIGMAS_MM if sigmas_mm is None else sigmas_mm))
    ks = [int(k) for k in components]
    t0 = time.perf_counter()
    ts = training_set(pop)
    x = ts.matrix
    d2 = kp.pairwise_sqdist(x)
    out: dict = {"bone": pop.bone, "split": ts.split.describe(), "alignment": ts.alignment,
                 "n_train": int(ts.n_train), "test_subjects": [int(i) for i in ts.test_subjects],
                 "n_vertices": int(ts.n_vertices)}
    out["compactness"] = kp.compactness_curves(x, sigmas, compactness_components, sqdist=d2)
    out["compactness"]["kpca"] = {str(k): v for k, v in out["compactness"]["kpca"].items()}

    folds = np.arange(0, ts.n_train, max(int(loo_every), 1))
    lin = pca_generalisation(x, ks, subset=folds)
    ker = kp.generalisation(x, sigmas, ks, subset=folds, n_neighbours=n_neighbours, sqdist=d2)
    out["generalisation"] = {
        "components": ks, "folds": int(len(folds)), "loo_every": int(loo_every), "n_neighbours": int(n_neighbours),
        "pca_mean_mm": lin["mean_mm"], "pca_sd_mm": lin["sd_mm"],
        "kpca_mean_mm": {str(s): v for s, v in ker["mean_mm"].items()},
        "kpca_sd_mm": {str(s): v for s, v in ker["sd_mm"].items()},
    }

    pca = PCAModel.fit(x, n_components=max(ks))
    kmodels = {s: kp.KernelPCA.fit(x, s, sqdist=d2, n_neighbours=n_neighbours) for s in sigmas}
    test = ts.test_shapes
    test_pca = [float(np.mean([surface_rms(pca.approximate(t, k), t) for t in test])) for k in ks]
    test_kpca = {}
    for s, m in kmodels.items():
        test_kpca[s] = [float(np.mean([surface_rms(m.approximate(t, k), t) for t in test])) if k <= m.n_components
                        else float("nan") for k in ks]
    out["held_out"] = {"components": ks, "pca_mean_mm": test_pca, "kpca_mean_mm": {str(s): v for s, v in test_kpca.items()}}

    # does KPCA beat PCA? best sigma per component count, held-out and leave-one-out
    verdict = []
    for a, k in enumerate(ks):
        s_best = _best_sigma(test_kpca, a)
        s_loo = min(ker["mean_mm"], key=lambda s: ker["mean_mm"][s][a])
        verdict.append({"k": k, "pca_held_out_mm": test_pca[a], "kpca_best_held_out_mm": test_kpca[s_best][a],
                        "kpca_best_sigma_held_out": s_best, "pca_loo_mm": lin["mean_mm"][a],
                        "kpca_best_loo_mm": ker["mean_mm"][s_loo][a], "kpca_best_sigma_loo": s_loo,
                        "kpca_beats_pca": bool(test_kpca[s_best][a] < test_pca[a] and
                                               ker["mean_mm"][s_loo][a] < lin["mean_mm"][a])})
    out["kpca_vs_pca"] = verdict

    # best achievable 3-D-to-3-D fit to each held-out subject, in its own (unaligned) frame
    k_fit = [k for k in (5, 10) if k <= max(ks)]
    s_fit = _best_sigma(test_kpca, ks.index(max(ks)))
    fits = {f"pca_k{k}": [] for k in k_fit}
    fits.update({f"kpca_sigma{s_fit:g}_k{k}": [] for k in k_fit})
    p2s_fit = {key: [] for key in fits}
    for subj in ts.test_subjects[: None if fit_subjects is None else int(fit_subjects)]:
        truth = pop.subject_vertices(int(subj))
        for k in k_fit:
            for key, approx, mean in (
                (f"pca_k{k}", lambda s, k=k: pca.approximate(s, k), pca.mean_shape()),
                (f"kpca_sigma{s_fit:g}_k{k}", lambda s, k=k: kmodels[s_fit].approximate(s, k),
                 kmodels[s_fit].mean_shape()),
            ):
                r = best_fit(approx, mean, truth)
                fits[key].append(r["rms_eq19"])
                p2s_fit[key].append(p2s_stats(r["vertices"], truth, pop.faces)["mean"])
    out["best_fit"] = {key: {"rms_mean_mm": float(np.mean(v)), "rms_sd_mm": float(np.std(v)),
                             "rms_max_mm": float(np.max(v)), "p2s_mean_mm": float(np.mean(p2s_fit[key])),
                             "per_subject_rms_mm": [float(a) for a in v]} for key, v in fits.items()}
    out["seconds"] = time.perf_counter() - t0
    return out


def _fov_mask(vertices, cameras) -> np.ndarray:
    seen = np.ones(len(vertices), bool)
    for cam in cameras:
        uv = cam.project(vertices)
        seen &= np.all(np.isfinite(uv), axis=1) & (uv[:, 0] >= 0) & (uv[:, 0] <= cam.width - 1) \
            & (uv[:, 1] >= 0) & (uv[:, 1] <= cam.height - 1)
    return seen


def laplacian_table(populations: dict, subjects, bone: str = "femur", setups=("oblique75", "mlap90"),
                    correspondences=("som", "closest"), maps_dir=None) -> dict:
    """Karade's deformation of the mean bone to each subject's simulated outlines (see the module notes)."""
    from recon.knee import femur_frame, landmarks_from_population, tibia_frame
    from recon.laplacian import deform_to_contours, outline_polylines
    from recon.mesh import SurfaceMesh
    from recon.motion import sagittal_view_rotation
    from recon.shape_metrics import p2s_stats, surface_rms
    from recon.synth import FluoroscopeSettings, fluoroscope_cameras

    pop = populations[bone]
    lm = landmarks_from_population(populations)
    frame = (lambda v: femur_frame(v, lm)) if bone == "femur" else (lambda v: tibia_frame(v, None, lm))
    knee = np.array([0.0, 0.0, 800.0])
    out: dict = {"bone": bone, "subjects": [int(s) for s in subjects], "setups": {}}
    for setup in setups:
        if setup == "oblique75":
            cams = fluoroscope_cameras(views=2)
            rot = sagittal_view_rotation(pop.side, 37.5)
        elif setup == "mlap90":
            cams = fluoroscope_cameras(views=2, settings=FluoroscopeSettings(biplane_angle_deg=90.0))
            rot = sagittal_view_rotation(pop.side, 0.0)
        else:
            raise ValueError(f"unknown camera set-up {setup!r}")
        template = SurfaceMesh(place_bone(pop.mean_vertices, frame(pop.mean_vertices), rot, knee), pop.faces,
                               name=f"mean_{bone}")
        rows = {c: [] for c in correspondences}
        for subj in subjects:
            raw = pop.subject_vertices(int(subj))
            truth = place_bone(raw, frame(raw), rot, knee)
            true_mesh = SurfaceMesh(truth, pop.faces, name=f"{bone}_subject{int(subj):03d}")
            contours = [outline_polylines(true_mesh, cam) for cam in cams]
            seen = _fov_mask(truth, cams)
            for corr in correspondences:
                res = deform_to_contours(template, cams, contours, correspondence=corr)
                row = {"subject": int(subj), "seconds": res.seconds, "fov_vertices": int(seen.sum())}
                for stage, v in (("before", template.vertices), ("aligned", res.aligned.vertices),
                                 ("after", res.mesh.vertices)):
                    st = p2s_stats(v, truth, pop.faces, mask=seen)
                    row[stage] = {"p2s_mean": st["mean"], "p2s_rms": st["rms"], "p2s_max": st["max"],
                                  "p2s_var": st["var"], "rms_eq19_fov": surface_rms(v[seen], truth[seen]),
                                  "rms_eq19_all": surface_rms(v, truth)}
                rows[corr].append(row)
                if maps_dir is not None and subj == subjects[0]:
                    from .shape_maps import save_distance_map

                    save_distance_map(Path(maps_dir) / f"{bone}_subject{int(subj):03d}_lsd_{corr}_{setup}",
                                      res.mesh, true_mesh)
        summary = {}
        for corr, rs in rows.items():
            summary[corr] = {
                stage: {key: float(np.mean([r[stage][key] for r in rs])) for key in rs[0][stage]}
                for stage in ("before", "aligned", "after")
            }
            summary[corr]["improved_subjects"] = int(sum(r["after"]["p2s_mean"] < r["aligned"]["p2s_mean"] for r in rs))
            summary[corr]["seconds_mean"] = float(np.mean([r["seconds"] for r in rs]))
        out["setups"][setup] = {"per_subject": rows, "mean": summary}
    return out


def _timings(populations: dict, runs: int) -> dict:
    from recon import kpca as kp
    from recon.laplacian import LaplacianDeformer, deform_to_contours, outline_polylines
    from recon.mesh import SurfaceMesh
    from recon.shape_data import training_set
    from recon.shape_metrics import p2s_stats
    from recon.ssm import PCAModel

    fem = populations["femur"]
    ts = training_set(fem)
    x = ts.matrix
    d2 = kp.pairwise_sqdist(x)
    pca = PCAModel.fit(x, n_components=10)
    kmodel = kp.KernelPCA.fit(x, 50.0, sqdist=d2)
    t = ts.test_shapes[0]
    mesh = fem.mean_mesh()
    rng = np.random.default_rng(0)
    ids = rng.choice(fem.n_vertices, 200, replace=False)
    targets = mesh.vertices[ids] + rng.normal(scale=0.5, size=(200, 3))
    deformer = LaplacianDeformer(mesh.vertices, mesh.faces)
    from recon.knee import femur_frame, landmarks_from_population
    from recon.motion import sagittal_view_rotation
    from recon.synth import fluoroscope_cameras

    lm = landmarks_from_population(populations)
    cams = fluoroscope_cameras(views=2)
    rot = sagittal_view_rotation("right", 37.5)
    knee = np.array([0.0, 0.0, 800.0])
    template = SurfaceMesh(place_bone(fem.mean_vertices, femur_frame(fem.mean_vertices, lm), rot, knee), fem.faces)
    sv = fem.subject_vertices(int(ts.test_subjects[0]))
    target = SurfaceMesh(place_bone(sv, femur_frame(sv, lm), rot, knee), fem.faces)
    contours = [outline_polylines(target, c) for c in cams]
    tasks = {
        "pca_fit_femur": (lambda: PCAModel.fit(x, n_components=10), max(1, runs // 2)),
        "kpca_fit_femur": (lambda: kp.KernelPCA.fit(x, 50.0, sqdist=d2), runs),
        "pairwise_sqdist": (lambda: kp.pairwise_sqdist(x), max(1, runs // 2)),
        "pca_project_rebuild": (lambda: pca.approximate(t, 10), runs),
        "kpca_project_preimage": (lambda: kmodel.approximate(t, 10), runs),
        "laplacian_solve": (lambda: LaplacianDeformer(mesh.vertices, mesh.faces).deform(ids, targets), runs),
        "laplacian_resolve": (lambda: deformer.deform(ids, targets), runs),
        "karade_pipeline": (lambda: deform_to_contours(template, cams, contours), max(1, runs // 2)),
        "p2s_stats_femur": (lambda: p2s_stats(template.vertices, target.vertices, target.faces), runs),
    }
    results = {}
    for name, (fn, n) in tasks.items():
        fn()
        results[name] = timing_stats(time_ms(fn, n), None)
    return results


def calibrate_edge_offsets(populations, workdir: Path, subject: int, views: int, *, frames: int = CALIBRATION_FRAMES,
                           width: int = 640, height: int = 480, seed: int = CALIBRATION_SEED) -> dict:
    """The reconstruction's ``edge_offset_px`` per bone for Table 1's images, from a calibration sequence
    that is not evaluated: a ``fluorokin synth`` deep knee bend of ``subject`` (not one of Table 1's) with
    ``views`` cameras and its own noise ``seed``, imported as ``fluorokin reconstruct`` imports one (the
    same evidence); per bone the median offset of the image edges from the true outline at the true pose
    over every frame and camera (:func:`recon.accuracy.outline_edge_offsets`; the tibia without its
    fibula). Returns the pooled statistics with ``edge_offset_px`` = ``{bone: px}`` and the sequence used."""
    from recon.accuracy import outline_edge_offsets

    from .imports import create_study_from_folder
    from .models import load_mesh
    from .reconstruct_cmd import _evidence
    from .synth_study import write_synth_study

    synth = write_synth_study(workdir / f"calibration_s{subject}_v{views}", subject=int(subject), motion="dkb",
                              frames=int(frames), views=int(views), seed=int(seed), width=width, height=height,
                              populations=populations)
    study = create_study_from_folder(synth, workdir / f"calibration_s{subject}_v{views}.study", user="fluorokin bench",
                                     models="mean")
    try:
        fs = list(range(study.n_frames))
        views_of = _evidence(study, fs)
        meshes = {b: load_mesh(synth / "models" / f"{b}.ply") for b in ("femur", "tibia")}
        scenes = [(meshes, {b: study.pose(f, b, "reference").pose for b in meshes}, views_of[f]) for f in fs]
        stats = outline_edge_offsets(scenes)
    finally:
        study.close()
        shutil.rmtree(synth, ignore_errors=True)
        shutil.rmtree(workdir / f"calibration_s{subject}_v{views}.study", ignore_errors=True)
    return {**stats, "edge_offset_px": {b: round(v, 3) for b, v in stats["per_bone_px"].items()},
            "subject": int(subject), "views": int(views), "frames": int(frames), "seed": int(seed)}


def _reconstruct_case(populations, workdir: Path, subject: int, frames: int, views: int, method: str,
                      width: int, height: int, options=None) -> dict:
    from .reconstruct_cmd import run_reconstruct
    from .synth_study import write_synth_study

    synth = write_synth_study(workdir / f"synth_s{subject}_v{views}_f{frames}", subject=subject, motion="dkb",
                              frames=frames, views=views, seed=subject, width=width, height=height,
                              populations=populations)
    t = time.perf_counter()
    rep = run_reconstruct(synth, workdir / f"out_s{subject}_v{views}_f{frames}", method=method,
                          populations=populations, options=options)
    seconds = time.perf_counter() - t
    row = {"subject": int(subject), "views": int(views), "frames": int(frames), "seconds": seconds,
           "timings_s": rep["timings_s"], "frames_used": len(rep["frames"]),
           "frames_left_out": rep["frames_left_out"], "frames_out_of_view": rep.get("frames_out_of_view", [])}
    tr = rep.get("tracking") or {}
    row["seed_frames"] = tr.get("seed_frames")
    row["tracking_flagged_left_out"] = sorted(int(f) for f in tr.get("flagged", {})) if tr.get("flagged_left_out") else []
    row["shape_frames"] = len(rep.get("shape_frames") or [])
    pe = rep.get("pose_errors") or {}
    size = rep.get("size_from_seeds") or {}
    for b, e in rep["bones"].items():
        ev = e["evaluation"]
        row[b] = {"rms_mm": ev["rms_mm"], "mean_shape_rms_mm": ev["mean_shape_rms_mm"], "size_ratio": ev["size_ratio"],
                  "p2s_mean_mm": ev["p2s_mm"]["mean"], "p2s_max_mm": ev["p2s_mm"]["max"],
                  "knee_rms_mm": ev["knee_rms_mm"], "knee_mean_shape_rms_mm": ev["knee_mean_shape_rms_mm"]}
        for stage in ("first_pass", "final"):  # the placed bone against the truth, per frame
            st = (pe.get(stage) or {}).get(b)
            if st:
                row[b][stage] = {k: v for k, v in st.items() if k != "per_frame"}
        if b in size.get("bones", {}):
            row[b]["size_from_seeds"] = size["bones"][b]["scale"]
        if (tr.get("fitted_scales") or {}).get(b) is not None:
            row[b]["fitted_scale"] = tr["fitted_scales"][b]
    shutil.rmtree(synth, ignore_errors=True)  # derived from the population: never kept
    shutil.rmtree(workdir / f"out_s{subject}_v{views}_f{frames}", ignore_errors=True)
    return row


def table1(populations: dict, subjects, *, frames: int = 60, views=(1, 2), method: str = "pca", width: int = 640,
           height: int = 480, timing_frames: int = 120, echo=None, calibration_subject: int | None = None,
           edge_offset_px=None) -> dict:
    """The paper's Table 1 over synthetic deep knee bends of held-out subjects (see the module notes).

    Before each view count's runs, the images' edge offset per bone is calibrated on a sequence of
    ``calibration_subject`` (not evaluated; :func:`calibrate_edge_offsets`) and every reconstruction of that
    view count uses it (``edge_offset_px`` given: that instead, no calibration)."""
    import tempfile

    from recon.reconstruct import ReconstructionOptions

    say = echo or (lambda text: None)
    out = {"method": method, "frames": int(frames), "image_size": [int(width), int(height)],
           "subjects": [int(s) for s in subjects], "views": {}, "targets_mm": TABLE1_TARGETS_MM,
           "note": ("RMS = eq. 19 over corresponding vertices of the whole bone after rigid superimposition (size "
                    "kept); knee region: the same over the vertices within 120 mm of the joint (the paper's CT range, "
                    "distal femur and proximal tibia, the bones its Table 1 measures); seeds: 6 evenly spaced frames 2 mm / 2 deg off the truth (the analyst's), registered, then "
                    "tracking (single plane: the mean, its size from the seeds' depths; biplane: the mean scaled by "
                    "the seeds' fitted scale factor)")}
    with tempfile.TemporaryDirectory(prefix="fluorokin-table1-") as tmp:
        work = Path(tmp)
        out["edge_offset_calibration"] = {}
        options = {}
        for v in sorted({*views, *((1,) if timing_frames else ())}):
            if edge_offset_px is None:
                if calibration_subject is None or int(calibration_subject) in {int(s) for s in subjects}:
                    raise ValueError("Table 1's edge-offset calibration needs a subject that is not evaluated")
                cal = calibrate_edge_offsets(populations, work, int(calibration_subject), int(v), width=width,
                                             height=height)
                say(f"table 1: {v} view(s) edge offset calibrated on subject {calibration_subject}: "
                    + ", ".join(f"{b} {o:.2f} px" for b, o in cal["edge_offset_px"].items()))
            else:
                cal = {"edge_offset_px": edge_offset_px, "given": True}
            out["edge_offset_calibration"][str(v)] = cal
            options[v] = ReconstructionOptions(edge_offset_px=cal["edge_offset_px"])
        for v in views:
            rows = []
            for s in subjects:
                row = _reconstruct_case(populations, work, int(s), int(frames), int(v), method, width, height,
                                        options=options[int(v)])
                say(f"table 1: {v} view(s) subject {s}: femur {row['femur']['rms_mm']:.2f} mm (knee region "
                    f"{row['femur']['knee_rms_mm']:.2f}), tibia {row['tibia']['rms_mm']:.2f} mm (knee region "
                    f"{row['tibia']['knee_rms_mm']:.2f}), {row['seconds']:.0f} s")
                rows.append(row)
            summary = {}
            target = TABLE1_TARGETS_MM.get(int(v), 1.0)
            for b in ("femur", "tibia"):
                r = np.array([row[b]["rms_mm"] for row in rows])
                k = np.array([row[b]["knee_rms_mm"] for row in rows])
                sd = (lambda a: float(a.std(ddof=1)) if len(a) > 1 else 0.0)
                summary[b] = {"mean_mm": float(r.mean()), "sd_mm": sd(r), "meets_target": bool(r.mean() <= target),
                              "knee_mean_mm": float(k.mean()), "knee_sd_mm": sd(k),
                              "knee_meets_target": bool(k.mean() <= target)}
            summary["seconds_mean"] = float(np.mean([row["seconds"] for row in rows]))
            out["views"][str(v)] = {"rows": rows, "summary": summary}
        if timing_frames:
            row = _reconstruct_case(populations, work, int(subjects[0]), int(timing_frames), 1, method, width, height,
                                    options=options[1])
            say(f"table 1: {timing_frames}-frame two-bone single-plane run: {row['seconds']:.0f} s")
            out["timing_run"] = row
    return out


def bench_shape_models(runs: int = 5, loo_every: int = 10, bones=("femur", "tibia"), sigmas_mm=None,
                       laplacian_subjects: int = 10, fit_subjects: int | None = None, maps_dir=None,
                       timings: bool = True, table1_subjects: int = 5, table1_frames: int = 60,
                       table1_views=(1, 2), timing_frames: int = 120, parts=("3d", "table1"), echo=None) -> dict:
    """The shape benchmark report (JSON-ready). Needs the bone population (downloads it once).

    The defaults are the full benchmark (3-D parts about 8 min on 2 busy cores, Table 1 about
    an hour); ``loo_every``, ``laplacian_subjects``, ``fit_subjects`` (held-out subjects for the
    best fits, default all 10) and ``timings`` shrink the 3-D parts; ``table1_subjects``,
    ``table1_frames``, ``table1_views`` and ``timing_frames`` (0: no 120-frame run) Table 1;
    ``parts`` picks "3d" and/or "table1". ``maps_dir``: write signed-distance maps (PLY + VTK) of the
    first subject's Laplacian reconstructions there.
    """
    from recon import kpca as kp
    from recon.shape_data import held_out_split

    from .population import load_population

    runs = int(runs)
    if runs < 1:
        raise ValueError(f"runs must be at least 1, got {runs}")
    parts = tuple(parts)
    if set(parts) - {"3d", "table1"} or not parts:
        raise ValueError(f"--parts must be 3d and/or table1, got {','.join(parts) or 'none'}")
    if "table1" in parts and int(table1_frames) < 2:
        raise ValueError(f"--frames must be at least 2, got {table1_frames}")
    if "table1" in parts and (not table1_views or set(table1_views) - {1, 2}):
        raise ValueError(f"--views must be 1, 2 or 1,2, got {table1_views}")
    t0 = time.perf_counter()
    populations = load_population()
    sigmas = tuple(kp.PAPER_SIGMAS_MM if sigmas_mm is None else sigmas_mm)
    split = held_out_split(populations["femur"].n_subjects, exclude=populations["femur"].outlier_subjects)
    tables, lsd, results = {}, None, {}
    if "3d" in parts:
        tables = {bone: shape_model_tables(populations[bone], sigmas, loo_every=loo_every, fit_subjects=fit_subjects)
                  for bone in bones}
        subjects = list(split.test[: int(laplacian_subjects)])
        lsd = laplacian_table(populations, subjects, "femur", maps_dir=maps_dir) if laplacian_subjects else None
        results = _timings(populations, runs) if timings else {}
    t1 = None
    if "table1" in parts:
        n = int(table1_subjects)
        if not 1 <= n <= len(split.test):
            raise ValueError(f"--subjects must be in 1..{len(split.test)} (the held-out subjects), got {n}")
        t1 = table1(populations, split.test[:n], frames=int(table1_frames), views=tuple(table1_views),
                    timing_frames=int(timing_frames), echo=echo,
                    calibration_subject=int(split.test[n] if n < len(split.test) else split.train[0]))
        for v, block in t1["views"].items():
            results[f"reconstruct_{t1['frames']}f_{v}v"] = timing_stats(
                np.array([r["seconds"] * 1000.0 for r in block["rows"]]), None)
        if "timing_run" in t1:
            results[f"reconstruct_{timing_frames}f_2bones"] = timing_stats(
                np.array([t1["timing_run"]["seconds"] * 1000.0]), TIMING_TARGET_S * 1000.0)
    return {
        "benchmark": "shape",
        "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(),
                    "processor": platform.processor() or platform.machine()},
        "library_versions": _versions(),
        "runs": runs,
        "sigmas_mm": [float(s) for s in sigmas],
        "shape_models": tables,
        "laplacian": lsd,
        "results": results,
        "table1": t1,
        "parts": list(parts),
        "seconds": time.perf_counter() - t0,
    }


def _fmt_row(label: str, values, width: int = 7, fmt: str = "{:.3f}") -> str:
    return f"{label:<22}" + "".join(f"{fmt.format(v):>{width}}" for v in values)


def format_table(report: dict) -> str:
    """Readable tables of a :func:`bench_shape_models` report, then the timing table."""
    lines: list[str] = []
    for bone, t in report["shape_models"].items():
        ks = t["generalisation"]["components"]
        lines += ["", f"== {bone}: {t['split']}; {t['alignment']} alignment (size kept), {t['n_vertices']} vertices",
                  "", "compactness (cumulative variance fraction) vs components"]
        comp = t["compactness"]
        show = [1, 2, 3, 5, 10, 15, 20]
        show = [k for k in show if k <= len(comp["components"])]
        lines.append(_fmt_row("components", show, fmt="{:d}"))
        lines.append(_fmt_row("PCA", [comp["pca"][k - 1] for k in show], fmt="{:.4f}", width=8))
        for s, c in comp["kpca"].items():
            lines.append(_fmt_row(f"KPCA sigma {float(s):g}", [c[k - 1] for k in show], fmt="{:.4f}", width=8))
        g = t["generalisation"]
        lines += ["", f"generalisation: leave-one-out RMS (mm, eq 19) over {g['folds']} folds vs components"]
        lines.append(_fmt_row("components", ks, fmt="{:d}"))
        lines.append(_fmt_row("PCA", g["pca_mean_mm"]))
        for s, v in g["kpca_mean_mm"].items():
            lines.append(_fmt_row(f"KPCA sigma {float(s):g}", v))
        h = t["held_out"]
        lines += ["", "held-out subjects (trained on the training set): mean RMS (mm) vs components"]
        lines.append(_fmt_row("PCA", h["pca_mean_mm"]))
        for s, v in h["kpca_mean_mm"].items():
            lines.append(_fmt_row(f"KPCA sigma {float(s):g}", v))
        beats = [v["k"] for v in t["kpca_vs_pca"] if v["kpca_beats_pca"]]
        lines.append(f"KPCA (best sigma) beats PCA at components: {beats if beats else 'none'}")
        lines += ["", "best 3-D-to-3-D fit to the held-out subjects (rigid + shape): RMS mean / sd / max, P2S mean (mm)"]
        for key, v in t["best_fit"].items():
            lines.append(f"  {key:<24}{v['rms_mean_mm']:8.3f}{v['rms_sd_mm']:8.3f}{v['rms_max_mm']:8.3f}"
                         f"{v['p2s_mean_mm']:8.3f}")
    lsd = report.get("laplacian")
    if lsd:
        lines += ["", f"== Laplacian template deformation, mean {lsd['bone']} -> held-out subjects {lsd['subjects']}",
                  "   (vertices seen by both images; P2S mean / RMS / max, eq-19 RMS in view and whole bone, mm)"]
        for setup, s in lsd["setups"].items():
            for corr, m in s["mean"].items():
                lines.append(f"  {setup} {corr:<8} improved {m['improved_subjects']}/{len(lsd['subjects'])}, "
                             f"{m['seconds_mean']:.2f} s each")
                for stage in ("before", "aligned", "after"):
                    st = m[stage]
                    lines.append(f"    {stage:<8}{st['p2s_mean']:7.3f}{st['p2s_rms']:7.3f}{st['p2s_max']:7.3f}"
                                 f"{st['rms_eq19_fov']:8.3f}{st['rms_eq19_all']:8.3f}")
    t1 = report.get("table1")
    if t1:
        lines += ["", f"== Table 1: {t1['method']} reconstruction of held-out subjects, {t1['frames']}-frame deep "
                      f"knee bends, {t1['image_size'][0]}x{t1['image_size'][1]}",
                  f"   {t1['note']}"]
        for v, cal in (t1.get("edge_offset_calibration") or {}).items():
            where = ("given" if cal.get("given") else
                     f"calibrated on subject {cal['subject']} ({cal['frames']} frames, not evaluated; outline median "
                     f"{cal['median_px']:.2f} px, IQR {cal['p25_px']:.2f}-{cal['p75_px']:.2f})")
            lines.append(f"   edge offset, {v} view(s): " + ", ".join(f"{b} {o:.2f} px" for b, o in
                                                                    cal["edge_offset_px"].items()) + f" ({where})")
        lines.append("")
        views = sorted(t1["views"])
        kinds = [("single" if v == "1" else "bi") for v in views]
        head = "| subject |" + "".join(f" femur {k}-plane mm | tibia {k}-plane mm | s |" for k in kinds)
        sub = "| (whole bone / knee region) |" + " | | |" * len(views)
        lines += [head, "|---|" + "---|---|---|" * len(views), sub]
        both = (lambda e: f"{e['rms_mm']:.2f} / {e['knee_rms_mm']:.2f}")
        for i, s in enumerate(t1["subjects"]):
            cells = []
            for v in views:
                r = t1["views"][v]["rows"][i]
                cells.append(f" {both(r['femur'])} | {both(r['tibia'])} | {r['seconds']:.0f} |")
            lines.append(f"| {s} |" + "".join(cells))
        cells = []
        for v in views:
            sm = t1["views"][v]["summary"]
            cells.append("".join(f" {sm[b]['mean_mm']:.2f} ± {sm[b]['sd_mm']:.2f} / {sm[b]['knee_mean_mm']:.2f} ± "
                                 f"{sm[b]['knee_sd_mm']:.2f} |" for b in ("femur", "tibia")) + f" {sm['seconds_mean']:.0f} |")
        lines.append("| mean ± SD |" + "".join(cells))
        for v in views:
            sm = t1["views"][v]["summary"]
            target = t1["targets_mm"].get(int(v), t1["targets_mm"].get(str(v)))
            for label, key in (("whole bone", "meets_target"), ("knee region, the paper's protocol", "knee_meets_target")):
                ok = "met" if sm["femur"][key] and sm["tibia"][key] else "MISSED"
                lines.append(f"target {v} view(s), {label}: mean <= {target} mm per bone: {ok}")
        lines += ["", "first pass (mean shape; biplane: scaled by the seeds' fitted scale) and final reconstruction, "
                      "placed bone vs truth, world RMS mm median / max over the frames (no superimposition); size: centroid "
                  "size of the reconstruction over the truth's:", "",
                  "| views | subject | femur first pass | femur final | tibia first pass | tibia final | left out | "
                  "size femur / tibia |", "|---|---|---|---|---|---|---|---|"]
        for v in views:
            for r in t1["views"][v]["rows"]:
                def cell(b, stage, r=r):
                    e = r[b].get(stage)
                    return f"{e['world_rms_mm_median']:.1f} / {e['world_rms_mm_max']:.1f}" if e else "-"
                lines.append(f"| {v} | {r['subject']} | {cell('femur', 'first_pass')} | {cell('femur', 'final')} | "
                             f"{cell('tibia', 'first_pass')} | {cell('tibia', 'final')} | "
                             f"{len(r.get('tracking_flagged_left_out') or [])} | "
                             + " / ".join(f"{r[b]['size_ratio']:.3f}" if "size_ratio" in r[b] else "-"
                                          for b in ("femur", "tibia")) + " |")
        if t1.get("timing_run"):
            tr = t1["timing_run"]
            lines.append(f"{tr['frames']}-frame two-bone single-plane run (subject {tr['subject']}): {tr['seconds']:.0f} s "
                         f"(target {TIMING_TARGET_S:.0f} s; femur {tr['femur']['rms_mm']:.2f} mm, tibia "
                         f"{tr['tibia']['rms_mm']:.2f} mm; knee region {tr['femur']['knee_rms_mm']:.2f} / "
                         f"{tr['tibia']['knee_rms_mm']:.2f} mm)")
    machine = report["machine"]
    header = [f"shape benchmark: {machine['cpu_count']} CPUs, {machine['platform']}, {report['runs']} runs, "
              f"{report.get('seconds', 0):.0f} s in all"]
    return "\n".join(header + lines + ["", results_table(report, ["timings"], first_column="operation")])
