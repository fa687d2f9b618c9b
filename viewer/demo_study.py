"""The study ``fluorokin demo`` opens in the browser.

A synthetic single-plane deep knee bend of training subject :data:`sessions.demo.DEMO_SUBJECT`
of the real bone population, written by the same code as ``fluorokin synth``
(:func:`sessions.synth_study.write_synth_study`) and imported by the same code as
``fluorokin session new --from`` (:func:`sessions.imports.create_study_from_folder`).

The study's models are the population's **mean** bones (``models="mean"``): what an analyst
has before the patient's shape is reconstructed. The subject's true meshes stay in the
study's ``evaluation/`` folder, so the review tab's surface-distance map shows how far the
mean model is from the true bone, and the true poses are kept as ``reference`` poses.
Seeds, as an analyst would drag them roughly into place, are on a few frames (first,
middle, last): the true pose moved by a few mm and degrees, reproducibly.
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import numpy as np

__all__ = ["build_demo_study", "DEMO_FRAMES", "DEMO_SEED_FRAMES", "seed_offset"]

#: Frames in the demo sequence: 0-120 deg of flexion in 3 deg steps, fine enough that each
#: frame's pose is a good start for the next (tracking from the seeds works; 12 frames, 11 deg
#: apart, were too coarse).
DEMO_FRAMES = 41

#: Which frames get seeds, as fractions of the sequence (first, middle, last).
DEMO_SEED_FRAMES = (0.0, 0.5, 1.0)


def seed_offset(frame: int):
    """The demo's seed error of a frame: a pose offset (model frame) of about 3-4 mm and 3-4 degrees."""
    from recon.pose import Pose

    rng = np.random.default_rng(1000 + int(frame))
    t = rng.choice([-1.0, 1.0], 3) * rng.uniform(2.0, 3.5, 3)
    r = rng.choice([-1.0, 1.0], 3) * rng.uniform(2.0, 3.5, 3)
    return Pose.from_jt_euler312(*t, *r)


def seed_frames(n_frames: int) -> list[int]:
    return sorted({int(round(f * (n_frames - 1))) for f in DEMO_SEED_FRAMES})


def build_demo_study(out_dir, frames: int = DEMO_FRAMES, *, fresh: bool = False, echo=print) -> Path:
    """Build (or reuse) the demo study under ``out_dir``; returns the study folder ``out_dir/viewer-study``.

    ``out_dir/study`` is the synthetic folder (frames, calibration, true meshes, truth.json).
    An existing ``viewer-study`` is reused (the analyst's work in it is kept) unless ``fresh``.
    """
    from recon.pose import Pose
    from sessions.demo import DEMO_SUBJECT
    from sessions.imports import create_study_from_folder
    from sessions.store import DB_NAME, Study

    if frames < 2:
        raise ValueError(f"--frames must be at least 2, got {frames}")
    out_dir = Path(out_dir)
    synth = out_dir / "study"
    folder = out_dir / "viewer-study"
    if (folder / DB_NAME).is_file() and not fresh:
        with Study.open(folder, verify="quick") as study:
            if study.n_frames == frames:
                echo(f"reusing the demo study {folder} ({study.n_frames} frames; --fresh rebuilds it)")
                return folder
    t0 = time.perf_counter()
    if fresh or not (synth / "truth.json").is_file() or _synth_frames(synth) != frames:
        from sessions.population import fetch_population_wheel
        from sessions.synth_study import write_synth_study

        fetch_population_wheel()
        write_synth_study(synth, subject=DEMO_SUBJECT, motion="dkb", frames=frames, views=1, flat=False, seed=0)
        echo(f"synthesised a {frames}-frame single-plane deep knee bend of subject {DEMO_SUBJECT} into {synth} "
             f"in {time.perf_counter() - t0:.1f} s")
    if folder.exists():
        shutil.rmtree(folder)
    with create_study_from_folder(synth, folder, user="demo", models="mean") as study:
        for f in seed_frames(study.n_frames):
            offset = seed_offset(f)
            for bone in study.bones():
                ref = study.pose(f, bone, "reference")
                if ref is not None:
                    study.save_pose(f, bone, Pose(ref.pose.matrix @ offset.matrix), "seed",
                                    source="demo: the true pose moved by a few mm and degrees", who="demo")
        echo(f"demo study {folder}: mean-shape models, seeds on frames "
             f"{', '.join(str(f) for f in seed_frames(study.n_frames))} ({time.perf_counter() - t0:.1f} s)")
    return folder


def _synth_frames(synth: Path) -> int:
    import json

    try:
        return int(json.loads((synth / "truth.json").read_text())["n_frames"])
    except (OSError, ValueError, KeyError):
        return -1
