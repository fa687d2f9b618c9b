"""``fluorokin bench session``: speed of the study store on this machine.

:func:`bench_session` builds a 600-frame, two-bone, single-camera study (640x480 8-bit
TIFF frames of noise, so the files are realistic in size: 300 kB each), seeds, optimises
and accepts every frame of both bones, then times (median over ``runs``):

* ``open_study``: :meth:`Study.open` with full sha256 verification of every frame,
  calibration and model file (the default), and ``open_study_quick`` (sizes only);
* ``save_pose``: one committed seed-pose save (``BEGIN IMMEDIATE`` ... ``COMMIT`` with
  ``synchronous=FULL``, i.e. an fsync), as the viewer does per drag;
* ``export_csv`` / ``export_json`` / ``export_tra``: 600 frames x 2 bones with the
  Grood & Suntay kinematics;
* ``undo``: one undo of a pose save.

The report has the shape of :func:`sessions.bench.bench_render`'s (``machine``,
``library_versions``, ``runs``, ``results`` {name: median_ms, p90_ms, min_ms, target_ms,
meets_target}); :func:`format_table` prints it.
"""

from __future__ import annotations

import os
import platform
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

__all__ = ["SESSION_TARGETS_MS", "bench_session", "build_bench_study", "format_table"]

#: Median targets (ms), from the sessions issue. Rows without a target carry ``None``.
SESSION_TARGETS_MS = {
    "open_study": 500.0,
    "open_study_quick": 500.0,
    "save_pose": 5.0,
    "export_csv": 1000.0,
    "export_json": 1000.0,
    "export_tra": 1000.0,
    "undo": 5.0,
}


def _mesh(length: float):
    """A closed bone-like stand-in (~3.8k faces); no population download needed."""
    from .bench import synthetic_femur

    return synthetic_femur(n_around=48, n_along=40, length_mm=length)


def build_bench_study(folder: Path, n_frames: int = 600, width: int = 640, height: int = 480, seed: int = 0):
    """The benchmark study (returned open); every frame of femur and tibia seeded, optimised and accepted."""
    from recon.camera import Camera
    from recon.pose import Pose

    from .calibration import write_mayacam
    from .imports import create_study
    from .models import save_mesh

    rng = np.random.default_rng(seed)
    src = folder.parent / (folder.name + "-sources")
    frames_dir = src / "cam1"
    frames_dir.mkdir(parents=True, exist_ok=True)
    import tifffile

    base = rng.integers(0, 256, size=(height, width), dtype=np.uint8)
    for i in range(n_frames):
        img = np.roll(base, i, axis=1)
        tifffile.imwrite(frames_dir / f"{i:06d}.tif", img, photometric="minisblack")
    cam = Camera(width, height, 2400.0, 2400.0, (width - 1) / 2, (height - 1) / 2, name="cam1")
    write_mayacam(src / "cam1.txt", cam)
    save_mesh(src / "femur.ply", _mesh(400.0))
    save_mesh(src / "tibia.ply", _mesh(360.0))
    study = create_study(folder, {"cam1": frames_dir}, {"cam1": src / "cam1.txt"},
                         {"femur": src / "femur.ply", "tibia": src / "tibia.ply"},
                         acs={"femur": "model-axes:+x+y+z", "tibia": "model-axes:+x+y+z"}, user="bench")
    shutil.rmtree(src, ignore_errors=True)
    t = np.linspace(0, 1, n_frames)
    for bone, offset in (("femur", 0.0), ("tibia", -40.0)):
        seeds = {i: Pose.from_jt_euler312(5 * np.sin(6 * t[i]), offset, 1000.0, 0.0, 0.0, 90 * t[i] if bone == "tibia" else 0)
                 for i in range(n_frames)}
        study.save_poses(bone, seeds, "seed", source="bench")
        with study.transaction(f"optimise {bone}") as tx:
            for i, p in seeds.items():
                study.write_pose(tx, i, bone, p, "optimised", cost=float(rng.random()), uncertainty={"x_mm": 0.1},
                                 settings={"method": "bench"})
        study.accept(range(n_frames), bone)
    return study


def bench_session(runs: int = 20, n_frames: int = 600, workdir: Path | None = None) -> dict:
    """Time the study store; returns a JSON-ready report (see the module notes)."""
    from recon.pose import Pose

    from .bench import _versions, time_ms, timing_stats
    from .exports import export
    from .store import Study

    runs = int(runs)
    if runs < 1:
        raise ValueError(f"runs must be at least 1, got {runs}")
    tmp = Path(tempfile.mkdtemp(prefix="fluorokin-bench-session-", dir=workdir))
    try:
        t0 = time.perf_counter()
        study = build_bench_study(tmp / "study", n_frames=n_frames)
        build_s = time.perf_counter() - t0
        folder = study.folder
        study.close()
        results = {}

        Study.open(folder).close()  # warm the page cache, as a reopened study would be
        results["open_study"] = timing_stats(time_ms(lambda: Study.open(folder).close(), runs), SESSION_TARGETS_MS["open_study"])
        results["open_study_quick"] = timing_stats(time_ms(lambda: Study.open(folder, verify="quick").close(), runs),
                                             SESSION_TARGETS_MS["open_study_quick"])
        study = Study.open(folder, verify="none")
        rng = np.random.default_rng(1)
        counter = iter(range(10**9))

        def save():
            i = next(counter)
            study.save_pose(i % n_frames, "femur", Pose.from_jt_euler312(*rng.normal(size=6)), "seed")

        time_ms(save, 5)
        results["save_pose"] = timing_stats(time_ms(save, max(runs, 50)), SESSION_TARGETS_MS["save_pose"])
        study.accept(range(n_frames), "femur")  # re-accept what the saves revoked
        for fmt in ("csv", "json", "tra"):
            out = tmp / f"export.{fmt}"
            export(study, fmt, out)
            results[f"export_{fmt}"] = timing_stats(time_ms(lambda: export(study, fmt, out), runs),
                                              SESSION_TARGETS_MS[f"export_{fmt}"])
        rows = sum(1 for _ in open(tmp / "export.csv")) - 1

        def undo_redo():
            study.undo()

        for _ in range(max(runs, 20)):
            save()
        results["undo"] = timing_stats(time_ms(undo_redo, max(runs, 20)), SESSION_TARGETS_MS["undo"])
        db_bytes = (folder / "study.sqlite").stat().st_size
        n_events = study.conn.execute("SELECT count(*) FROM events").fetchone()[0]
        study.close()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return {
        "benchmark": "session",
        "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(),
                    "processor": platform.processor() or platform.machine()},
        "library_versions": {**_versions(), "sqlite": __import__("sqlite3").sqlite_version},
        "study": {"frames": n_frames, "bones": 2, "cameras": 1, "image_size": [640, 480],
                  "frame_bytes": 640 * 480, "csv_rows": rows, "database_bytes": db_bytes, "events": int(n_events),
                  "build_s": build_s},
        "runs": runs,
        "results": results,
    }


def format_table(report: dict) -> str:
    """A fixed-width text table of a :func:`bench_session` report."""
    from .bench import results_table

    s, machine = report["study"], report["machine"]
    header = [
        f"session benchmark: {s['frames']} frames x {s['bones']} bones, {s['cameras']} camera "
        f"({s['image_size'][0]}x{s['image_size'][1]} TIFF), database {s['database_bytes'] / 1e6:.1f} MB, "
        f"{s['events']} events",
        f"{report['runs']} runs, {machine['cpu_count']} CPUs, {machine['platform']}",
    ]
    return results_table(report, header)
