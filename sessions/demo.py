"""``fluorokin demo`` in the terminal: a demo study built from the real bone population, end to end.

Steps, each reported as it runs:
1. fetch (once) and read the articulated-ssm bone population;
2. synthesise a single-plane deep-knee-bend study of one training subject (frames,
   calibration, true meshes, truth) through the same code as ``fluorokin synth``;
3. detect image edges in every frame and measure how far the projected occluding
   contours of the true femur and tibia lie from them (a check that the calibration,
   the poses and the images agree), and write overlay images for review.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

__all__ = ["run_terminal_demo", "DEMO_SUBJECT"]

DEMO_SUBJECT = 0
_DEMO_BONES = ("femur", "tibia")


def _build_session(synth_dir: Path, session_dir: Path) -> Path:
    """The demo's study store, built by :func:`sessions.imports.create_study_from_folder` (truth kept)."""
    import shutil

    from .imports import create_study_from_folder

    if (session_dir / "study.sqlite").is_file():  # the previous demo's study
        shutil.rmtree(session_dir)
    with create_study_from_folder(synth_dir, session_dir, user="demo"):
        pass
    return session_dir


def run_terminal_demo(out_dir: Path, frames: int = 12, echo=print) -> int:
    from recon.camera import rebase_to_first_camera
    from recon.features import edge_distance_map, gaussian_canny, sample_map
    from recon.overlay import draw_overlay
    from recon.pose import Pose
    from recon.render import occluding_contour

    from .calibration import read_calibration
    from .images import read_image, write_image
    from .models import load_mesh
    from .population import fetch_population_wheel, load_population
    from .synth_study import write_synth_study

    if frames < 2:
        raise ValueError(f"--frames must be at least 2, got {frames}")
    out_dir = Path(out_dir)
    t0 = time.perf_counter()
    wheel = fetch_population_wheel()
    population = load_population()
    femur = population["femur"]
    echo(f"[1/3] bone population: {wheel.name} ({femur.n_subjects} CT-segmented subjects, "
         f"{femur.n_modes} coupled PCA modes; right femur {femur.n_vertices} vertices) "
         f"in {time.perf_counter() - t0:.1f} s")

    t1 = time.perf_counter()
    study = write_synth_study(out_dir / "study", subject=DEMO_SUBJECT, motion="dkb", frames=frames, views=1,
                              flat=False, seed=0)
    truth = json.loads((study / "truth.json").read_text())
    echo(f"[2/3] synthesised a {frames}-frame single-plane deep knee bend of subject {DEMO_SUBJECT} "
         f"into {study} in {time.perf_counter() - t1:.1f} s")
    session_dir = _build_session(study, out_dir / "session")
    echo(f"      study store (same code as `fluorokin session new --from`): {session_dir}")

    t2 = time.perf_counter()
    meshes = {bone: load_mesh(study / "models" / f"{bone}.ply", require_closed=True) for bone in _DEMO_BONES}
    overlays = out_dir / "overlays"
    errors = {bone: [] for bone in _DEMO_BONES}
    camera = None
    for frame in truth["frames"]:
        image = read_image(study / frame["files"]["cam1"])
        if camera is None:
            height, width = image.shape
            camera = rebase_to_first_camera([read_calibration(study / "calibration" / "cam1.txt", (width, height))])[0]
        distance = edge_distance_map(gaussian_canny(image), truncate_px=20)
        models = []
        for bone in _DEMO_BONES:
            pose = Pose(np.array(frame["poses"][bone]))
            samples = occluding_contour(meshes[bone], pose, camera).sample(2.0)
            # Most of each bone's shaft leaves the field of view: score only what is in the frame.
            inside = (samples[:, 0] >= 0) & (samples[:, 0] <= width - 1) & (samples[:, 1] >= 0) & (samples[:, 1] <= height - 1)
            if inside.any():
                errors[bone].append(float(np.median(sample_map(distance, samples[inside]))))
            models.append((bone, meshes[bone], pose))
        write_image(overlays / f"{int(frame['index']):06d}.png", draw_overlay(image, camera, models))
    echo(f"[3/3] edges detected in {len(truth['frames'])} frames; projected true contours vs image edges, "
         f"median distance of the in-view contour points per frame (px):")
    for bone in _DEMO_BONES:
        e = np.array(errors[bone])
        echo(f"      {bone:6s} median {np.median(e):.2f}  worst frame {e.max():.2f}")
    flexion = [f.get("flexion_deg") for f in truth["frames"] if f.get("flexion_deg") is not None]
    if flexion:
        echo(f"      knee flexion across the sequence: {min(flexion):.0f} to {max(flexion):.0f} deg")
    echo(f"      overlays written to {overlays} in {time.perf_counter() - t2:.1f} s")
    echo(f"done in {time.perf_counter() - t0:.1f} s. Try: fluorokin info {study}")
    return 0
