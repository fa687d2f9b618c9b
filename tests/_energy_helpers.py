"""A small synthetic knee frame (population mean knee at 60 deg flexion, 320x240; attenuated, or flat-shaded
as Fregly's image set 3) for the energy tests."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from recon.costs import BoneState, apply_step, model_centre
from recon.mesh import SurfaceMesh
from recon.pose import Pose

RIG_KW = dict(width=320, height=240, detector_width_mm=128.0)


@dataclass
class KneeScene:
    knee: object
    femur: SurfaceMesh
    shank: SurfaceMesh  # tibia with the fibula appended (they move together)
    cameras: list
    images: list
    truth: list  # BoneState of femur, shank

    @property
    def meshes(self):
        return [self.femur, self.shank]


def knee_scene(population, views: int = 2, flexion_frame: int = 1, seed: int = 0, flat: bool = False) -> KneeScene:
    from recon.knee import knee_from_population
    from recon.motion import deep_knee_bend
    from recon.synth import FluoroscopeSettings, SynthSettings, fluoroscope_cameras, synth_bone, synthesize_knee

    knee = knee_from_population(population, "mean")
    rig = FluoroscopeSettings(**RIG_KW)
    cams = fluoroscope_cameras(views, rig)
    poses = deep_knee_bend(knee, 3, knee_position_mm=rig.knee_position_mm).poses(flexion_frame)
    s = SynthSettings(flat=flat)
    bones = {n: synth_bone(m, s) for n, m in knee.meshes().items()}
    images = [synthesize_knee(knee, bones, poses, c, s, rng=seed + i).image for i, c in enumerate(cams)]
    t, f = knee.tibia, knee.fibula
    shank = SurfaceMesh(np.vstack([t.vertices, f.vertices]), np.vstack([t.faces, f.faces + t.n_vertices]), name="tibia")
    return KneeScene(knee, knee.femur, shank, cams, images,
                     [BoneState(Pose(poses["femur"])), BoneState(Pose(poses["tibia"]))])


def moved(state: BoneState, mesh: SurfaceMesh, dof: int, amount: float) -> BoneState:
    """``state`` moved along one local DOF (0-2: deg about the camera-1 axes through the centroid,
    3-5: mm along them)."""
    d = np.zeros(6)
    d[dof] = np.radians(amount) if dof < 3 else amount
    return apply_step(state, d, model_centre(mesh))


def perturbed(state: BoneState, mesh: SurfaceMesh, rng, mm: float = 2.0, deg: float = 3.0) -> BoneState:
    """``state`` with its JointTrack parameters (x, y, z mm; z_rot, x_rot, y_rot deg: rotations about
    the model origin, which for the knee models is at the knee) each moved by up to +/- ``mm`` /
    ``deg``. (``mesh`` is accepted for symmetry with :func:`moved`.)"""
    v = state.pose.as_jt_euler312() + np.r_[rng.uniform(-mm, mm, 3), rng.uniform(-deg, deg, 3)]
    return BoneState(Pose.from_jt_euler312(*v), state.scale)


def inplane_errors(pose: Pose, truth: Pose, point_model) -> tuple[float, float, float, float]:
    """Errors of ``pose`` against ``truth`` at a model point (mm, camera-1 axes: x, y in-plane,
    z depth) and the rotation error about the line of sight (deg)."""
    p = np.asarray(point_model, float)[None]
    d = pose.apply(p)[0] - truth.apply(p)[0]
    rv = np.degrees(Rotation.from_matrix(pose.rotation @ truth.rotation.T).as_rotvec())
    return float(d[0]), float(d[1]), float(d[2]), float(rv[2])
