"""Small, fast study inputs for the session tests (no network, no real data)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import tifffile

from recon.camera import Camera
from recon.pose import Pose


def write_frames(folder: Path, n: int, width: int = 48, height: int = 32, dtype=np.uint8, start: int = 0,
                 step: int = 1, suffix: str = ".tif", seed: int = 0) -> Path:
    import cv2

    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    top = 255 if dtype == np.uint8 else 65535
    for i in range(n):
        img = rng.integers(0, top, size=(height, width), dtype=dtype)
        path = folder / f"frame_{start + i * step:05d}{suffix}"
        if suffix in (".tif", ".tiff"):
            tifffile.imwrite(path, img, photometric="minisblack")
        else:
            cv2.imwrite(str(path), img)
    return folder


def write_calibration(path: Path, width: int = 48, height: int = 32, world_to_camera=None) -> Path:
    from sessions.calibration import write_mayacam

    cam = Camera(width, height, 200.0, 200.0, (width - 1) / 2, (height - 1) / 2,
                 world_to_camera=np.eye(4) if world_to_camera is None else world_to_camera)
    return write_mayacam(path, cam)


def write_mesh(path: Path, length: float = 300.0) -> Path:
    from sessions.bench import synthetic_femur
    from sessions.models import save_mesh

    return save_mesh(path, synthetic_femur(n_around=16, n_along=12, length_mm=length))


def make_inputs(tmp: Path, n: int = 6, cameras: int = 1) -> dict:
    """Frame folders, calibrations and two meshes under ``tmp/src``; returns create_study kwargs."""
    src = tmp / "src"
    cams, cals = {}, {}
    for c in range(cameras):
        name = f"cam{c + 1}"
        cams[name] = write_frames(src / name, n, seed=c)
        w2c = np.eye(4)
        if c:
            from scipy.spatial.transform import Rotation

            w2c[:3, :3] = Rotation.from_euler("y", 60, degrees=True).as_matrix()
            w2c[:3, 3] = [10.0, -5.0, 300.0]
        cals[name] = write_calibration(src / f"{name}.txt", world_to_camera=w2c)
    models = {"femur": write_mesh(src / "femur.ply", 300.0), "tibia": write_mesh(src / "tibia.stl", 280.0)}
    return {"cameras": cams, "calibrations": cals, "models": models,
            "acs": {"femur": "model-axes:+x+y+z", "tibia": "model-axes:+x+y+z"}}


def make_study(tmp: Path, n: int = 6, cameras: int = 1, user: str = "tester"):
    from sessions.imports import create_study

    kw = make_inputs(tmp, n, cameras)
    return create_study(tmp / "study", user=user, **kw)


def random_pose(rng) -> Pose:
    return Pose.from_jt_euler312(*(rng.normal(size=3) * 20), *(rng.uniform(-60, 60, size=3)))


def analyst_start(pose: Pose, rng, mm: float = 2.0, deg: float = 2.0) -> Pose:
    """``pose`` moved as an analyst's start would be: a random rotation and translation in the model frame with
    ``deg`` / ``mm`` RMS magnitude (each axis normal with ``/ sqrt(3)`` of it)."""
    from scipy.spatial.transform import Rotation

    d = np.eye(4)
    d[:3, :3] = Rotation.from_rotvec(np.radians(deg) * rng.normal(size=3) / np.sqrt(3)).as_matrix()
    d[:3, 3] = rng.normal(size=3) * mm / np.sqrt(3)
    return Pose(pose.matrix @ d)


def tree_snapshot(folder: Path) -> dict:
    """{relative path: (size, mtime_ns)} of every file (to check that nothing was written)."""
    return {str(p.relative_to(folder)): (p.stat().st_size, p.stat().st_mtime_ns)
            for p in sorted(folder.rglob("*")) if p.is_file()}
