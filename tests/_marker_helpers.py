"""Synthetic scenes shared by the bead, distortion, calibration and marker tests (built once per session)."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.spatial.transform import Rotation

from recon.camera import Distortion
from recon.pose import Pose
from recon.synth import Capsule, FluoroscopeSettings, SynthBone, SynthSettings, fluoroscope_cameras
from recon.synth_markers import BeadSet, bead_image, calibration_cube, grid_plate

#: Image-intensifier pincushion used by the tests: k1 = 1 moves the corners of a 640 x 480 frame
#: (f = 2500 px) by 5.5 px, the bead grid's outer beads by up to 4 px.
PINCUSHION = Distortion(k1=1.0, p1=0.0005, p2=-0.0003)
BEAD_RADIUS_PX = 2.6  # a 2 mm bead 40 mm in front of a 1000 mm detector, 0.4 mm pixels


def cameras(views: int = 1, distortion=PINCUSHION):
    cams = fluoroscope_cameras(views, FluoroscopeSettings())
    return [c.with_distortion(distortion) for c in cams]


@lru_cache(maxsize=None)
def femur_bone():
    """A femur-like closed surface (sessions.bench's stand-in, 2.5k faces) as a bone without a
    separate cancellous core (quick to build; its edges are what the tests need)."""
    from sessions.bench import synthetic_femur

    return SynthBone("femur", synthetic_femur(n_around=32, n_along=40), None)


@dataclass(frozen=True, eq=False)
class GridScene:
    camera: object
    plate: BeadSet
    image: np.ndarray
    truth_px: np.ndarray


@lru_cache(maxsize=None)
def grid_scene(with_bone: bool = True, seed: int = 0) -> GridScene:
    """A bead-grid frame at the default noise; with a femur-like bone and a soft-tissue cylinder."""
    cam = cameras(1)[0]
    plate = grid_plate(cam)
    bones, caps = (), ()
    if with_bone:
        pose = Pose.from_rt(Rotation.from_euler("z", 100, degrees=True).as_matrix(), [60.0, -20.0, 800.0])
        bones = [(femur_bone(), pose)]
        caps = [Capsule((-60.0, -250.0, 800.0), (60.0, 250.0, 800.0), 60.0)]
    img = bead_image(cam, plate, SynthSettings(), bones=bones, capsules=caps, rng=seed).image
    return GridScene(cam, plate, img, cam.project(plate.positions_mm))


@dataclass(frozen=True, eq=False)
class RigScene:
    """A biplane rig with pincushion: per camera a bead-grid exposure and a cube exposure."""

    cameras: list
    grid_images: list
    cube_images: list
    object_to_world: np.ndarray
    points_object: np.ndarray


@lru_cache(maxsize=None)
def rig_scene() -> RigScene:
    cams = cameras(2)
    quiet = SynthSettings(soft_tissue=None)
    grids = [bead_image(c, grid_plate(c), quiet, rng=10 + k).image for k, c in enumerate(cams)]
    cube = calibration_cube(cams, n_beads=40, size_mm=120.0, seed=5)
    t = np.eye(4)
    t[:3, :3] = Rotation.from_euler("xyz", [-5, 15, 10], degrees=True).as_matrix()
    t[:3, 3] = [0.0, 0.0, 800.0]
    obj = (cube.positions_mm - t[:3, 3]) @ t[:3, :3]
    cubes = [bead_image(c, cube, quiet, rng=20 + k).image for k, c in enumerate(cams)]
    return RigScene(cams, grids, cubes, t, obj)


def nominal_camera(camera, object_to_world, *, deg=(2.0, -2.0, 1.5), mm=(5.0, -4.0, 15.0), focal=1.03):
    """An approximate (pinhole) camera in the calibration object's frame: the true one perturbed."""
    from recon.camera import Camera

    off = np.eye(4)
    off[:3, :3] = Rotation.from_euler("xyz", deg, degrees=True).as_matrix()
    off[:3, 3] = mm
    return Camera(camera.width, camera.height, camera.fx * focal, camera.fy * focal, camera.cx + 5, camera.cy - 5,
                  world_to_camera=off @ camera.world_to_camera @ object_to_world, name=camera.name,
                  pixel_pitch_mm=camera.pixel_pitch_mm)
