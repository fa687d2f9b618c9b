"""Knee motions as per-frame bone poses: deep knee bend, stair rise and Fregly-style random poses.

Every motion gives, per frame, the femur's and the tibia's model -> world 4x4 pose (the
fibula moves with the tibia: its pose is the tibia's), for the bones of a
:class:`recon.knee.Knee` in their anatomical model frames. The world is camera 1's
OpenCV frame (x right in the image, y down, z along the beam, the X-ray source at the
origin), as everywhere in fluorokin. Motions are deterministic functions of their
parameters and ``seed``.

The view
--------
Single-plane knee fluoroscopy is sagittal: the beam runs medial -> lateral (the image
intensifier on the lateral side of the knee), superior is up in the image, and for a
right knee anterior points to the image's left (for a left knee, to its right).
:func:`sagittal_view_rotation` is that rotation from the standing anatomical axes
(x anterior, y superior, z to the subject's right) to the world. The knee centre (the
midpoint of the femur's and the tibia's origins) is put at ``knee_position_mm`` --
by default 800 mm along the principal ray of camera 1, the image centre.

Activities
----------
* :func:`deep_knee_bend` -- flexion 0 -> ``max_flexion_deg`` (cosine ease, monotonic), tibial
  internal rotation rising linearly with flexion to ``max_internal_rotation_deg``, femoral
  roll-back (posterior translation of the femur on the tibia) linear to ``rollback_mm``.
  The shank tilts forward by ``shank_fraction`` of the flexion, the thigh back by the rest,
  and the knee travels ``knee_travel_mm`` (anterior, superior, right) as the body descends.
  A slow seeded sway (``sway_deg``) rotates the leg out of the sagittal plane.
* :func:`stair_rise` -- the same joint laws from ``start_flexion_deg`` (foot on the upper step)
  to ``end_flexion_deg``, the shank coming upright and the knee rising.
* :func:`random_poses` -- Fregly et al. (2005) image sets 2/3: around a nominal pose (the knee
  at ``nominal_flexion_deg`` in the view centre), each bone independently gets uniform random
  translations of +/- ``translation_mm`` along the camera-1 axes and rotations about its own
  origin (the femur's epicondyle midpoint, the tibia's plateau centre) of +/- ``out_of_plane_deg``
  about camera x and y and +/- ``in_plane_deg`` about camera z (``R = Rz Ry Rx``). Samples
  whose bone origins do not project inside every given camera (with a margin) are redrawn.
  With ``independent=False`` the knee moves as one rigid body about its centre (Fregly's own
  protocol: fixed relative pose). A perturbation ``(dt, dr)`` about pivot ``p`` maps a nominal
  pose ``[R, t]`` to ``[Rp R, p + dt + Rp (t - p)]``, ``Rp = Rz(rz) Ry(ry) Rx(rx)``.

Joint laws between flexion and the other joint coordinates are simple (linear) and
documented in the parameter classes; each frame's joint is seated (:func:`recon.knee.seat_knee`)
so the condyles rest on the plateau with the knee's cartilage gap.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from .knee import Knee, joint_angles

__all__ = [
    "DeepKneeBend", "StairRise", "RandomPoses", "KneeMotion", "sagittal_view_rotation", "deep_knee_bend",
    "stair_rise", "random_poses", "knee_motion", "MOTIONS",
]

MOTIONS = ("dkb", "stair", "random")
DEFAULT_KNEE_POSITION_MM = (0.0, 0.0, 800.0)


@dataclass(frozen=True)
class DeepKneeBend:
    """A deep knee bend. Angles in degrees, lengths in mm; see the module notes."""

    max_flexion_deg: float = 120.0
    max_internal_rotation_deg: float = 12.0
    rollback_mm: float = 12.0
    shank_fraction: float = 0.3
    knee_travel_mm: tuple = (25.0, -30.0, 0.0)
    sway_deg: float = 2.0


@dataclass(frozen=True)
class StairRise:
    """Stair ascent, from the foot landing on the upper step to the knee nearly straight."""

    start_flexion_deg: float = 65.0
    end_flexion_deg: float = 5.0
    max_internal_rotation_deg: float = 12.0  # at 120 deg, same coupling law as the deep knee bend
    rollback_mm: float = 12.0                # at 120 deg
    start_shank_tilt_deg: float = 25.0
    end_shank_tilt_deg: float = 0.0
    knee_travel_mm: tuple = (30.0, 40.0, 0.0)
    sway_deg: float = 2.0


@dataclass(frozen=True)
class RandomPoses:
    """Fregly et al. random poses: per bone, +/- ranges around a nominal pose (camera-1 axes)."""

    nominal_flexion_deg: float = 30.0
    translation_mm: float = 50.0
    out_of_plane_deg: float = 15.0
    in_plane_deg: float = 45.0
    fov_margin_fraction: float = 0.1
    max_tries: int = 2000
    independent: bool = True  # False: one perturbation of the whole knee about its centre (Fregly's protocol)


_LAW_REFERENCE_FLEXION_DEG = 120.0


@dataclass(frozen=True, eq=False)
class KneeMotion:
    """Per-frame poses (model -> world, 4x4) of the femur and the tibia (the fibula's is the tibia's).

    ``joint`` holds each frame's seated :class:`~recon.knee.JointPose` (tibia relative to femur);
    ``internal_rotation_deg`` and ``rollback_mm`` are the law inputs added to the neutral joint.
    ``perturbations`` (random poses only) holds per frame and bone the sampled
    ``translation_mm`` (camera-1 axes) and ``rotation_deg`` ``[rx, ry, rz]`` (R = Rz Ry Rx about
    the bone's origin), applied to ``nominal_poses``.
    """

    name: str
    femur_poses: np.ndarray
    tibia_poses: np.ndarray
    joint: tuple
    flexion_deg: np.ndarray
    internal_rotation_deg: np.ndarray
    rollback_mm: np.ndarray
    parameters: dict
    seed: int
    perturbations: tuple = ()
    nominal_poses: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.femur_poses)

    @property
    def fibula_poses(self) -> np.ndarray:
        return self.tibia_poses

    def poses(self, k: int) -> dict:
        """``{"femur", "tibia", "fibula"} -> 4x4`` model -> world for frame ``k``."""
        return {"femur": self.femur_poses[k], "tibia": self.tibia_poses[k], "fibula": self.tibia_poses[k]}


# ---------------------------------------------------------------------------------------------
def sagittal_view_rotation(side: str = "right", yaw_deg: float = 0.0) -> np.ndarray:
    """3x3 rotation: standing anatomical axes (x anterior, y superior, z right) -> world (camera 1).

    Superior -> image up (-y), lateral -> along the beam (+z), so the beam runs medial -> lateral.
    ``yaw_deg`` then turns the leg about the world's vertical (y) axis: with
    ``yaw_deg = biplane_angle_deg / 2`` the knee's medial-lateral axis bisects the two beams
    of :func:`recon.synth.fluoroscope_cameras` (both views oblique-sagittal).
    """
    if side == "right":
        base = np.array([[-1.0, 0, 0], [0, -1.0, 0], [0, 0, 1.0]])
    elif side == "left":
        base = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])
    else:
        raise ValueError(f"side must be 'right' or 'left', got {side!r}")
    return Rotation.from_euler("y", yaw_deg, degrees=True).as_matrix() @ base


def _check_frames(frames) -> int:
    if isinstance(frames, (bool, np.bool_)) or not isinstance(frames, (int, np.integer)) or frames < 1:
        raise ValueError(f"frames must be a positive integer, got {frames!r}")
    return int(frames)


def _ease(frames: int) -> np.ndarray:
    t = np.linspace(0.0, 1.0, frames) if frames > 1 else np.zeros(1)
    return 0.5 * (1.0 - np.cos(np.pi * t)), t


def _sway(rng: np.random.Generator, t: np.ndarray, amplitude_deg: float) -> np.ndarray:
    """(N, 2) slow smooth angles (deg) about the standing y (vertical) and x (AP) axes."""
    out = np.zeros((len(t), 2))
    if amplitude_deg <= 0:
        return out
    for axis in range(2):
        cycles = rng.uniform(0.3, 1.0)
        phase = rng.uniform(0.0, 2 * np.pi)
        out[:, axis] = amplitude_deg * np.sin(2 * np.pi * cycles * t + phase)
    return out


def _rz(deg: float) -> np.ndarray:
    return Rotation.from_euler("z", deg, degrees=True).as_matrix()


def _pose(r, t) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = r
    m[:3, 3] = t
    return m


def _law(flexion_deg, max_value) -> np.ndarray:
    return max_value * np.asarray(flexion_deg, float) / _LAW_REFERENCE_FLEXION_DEG


def _leg_sequence(knee: Knee, name: str, flexion, internal, rollback, shank_tilt, travel_fraction,
                  travel_mm, sway, knee_position_mm, parameters, seed, view_yaw_deg=0.0) -> KneeMotion:
    view = sagittal_view_rotation(knee.side, view_yaw_deg)
    femur_poses, tibia_poses, joints = [], [], []
    centre0 = np.asarray(knee_position_mm, float)
    travel_mm = np.asarray(travel_mm, float)
    for k in range(len(flexion)):
        joint = knee.joint_pose(float(flexion[k]), float(internal[k]), float(rollback[k]))
        t2f = joint.matrix(knee.side)
        sway_r = Rotation.from_euler("YX", sway[k], degrees=True).as_matrix()
        # The femur tilts back by (flexion - shank tilt) about the knee's flexion axis (standing z):
        # Rz(+a) swings the hip posteriorly.
        r_femur = view @ sway_r @ _rz(float(flexion[k] - shank_tilt[k]))
        centre_in_femur = 0.5 * t2f[:3, 3]  # midpoint of the femur origin (0) and the tibia origin
        centre = centre0 + view @ sway_r @ (travel_fraction[k] * travel_mm)
        femur = _pose(r_femur, centre - r_femur @ centre_in_femur)
        femur_poses.append(femur)
        tibia_poses.append(femur @ t2f)
        joints.append(joint)
    return KneeMotion(
        name=name, femur_poses=np.array(femur_poses), tibia_poses=np.array(tibia_poses), joint=tuple(joints),
        flexion_deg=np.array([j.flexion_deg for j in joints]), internal_rotation_deg=np.asarray(internal, float),
        rollback_mm=np.asarray(rollback, float), parameters=parameters, seed=int(seed),
    )


def deep_knee_bend(knee: Knee, frames: int, *, seed: int = 0, params: DeepKneeBend = DeepKneeBend(),
                   knee_position_mm=DEFAULT_KNEE_POSITION_MM, view_yaw_deg: float = 0.0) -> KneeMotion:
    """A deep knee bend of ``frames`` frames (flexion 0 -> ``params.max_flexion_deg``); see the module notes."""
    frames = _check_frames(frames)
    if not 0 < params.max_flexion_deg <= 160:
        raise ValueError(f"max_flexion_deg must be in (0, 160], got {params.max_flexion_deg}")
    rng = np.random.default_rng([int(seed), 1])
    ease, t = _ease(frames)
    flexion = params.max_flexion_deg * ease
    internal = _law(flexion, params.max_internal_rotation_deg)
    rollback = _law(flexion, params.rollback_mm)
    shank = params.shank_fraction * flexion
    return _leg_sequence(knee, "dkb", flexion, internal, rollback, shank, ease, params.knee_travel_mm,
                         _sway(rng, t, params.sway_deg), knee_position_mm,
                         {"activity": "deep knee bend", **asdict(params)}, seed, view_yaw_deg)


def stair_rise(knee: Knee, frames: int, *, seed: int = 0, params: StairRise = StairRise(),
               knee_position_mm=DEFAULT_KNEE_POSITION_MM, view_yaw_deg: float = 0.0) -> KneeMotion:
    """Stair ascent of ``frames`` frames (flexion ``start`` -> ``end``); see the module notes."""
    frames = _check_frames(frames)
    rng = np.random.default_rng([int(seed), 2])
    ease, t = _ease(frames)
    flexion = params.start_flexion_deg + (params.end_flexion_deg - params.start_flexion_deg) * ease
    internal = _law(flexion, params.max_internal_rotation_deg)
    rollback = _law(flexion, params.rollback_mm)
    shank = params.start_shank_tilt_deg + (params.end_shank_tilt_deg - params.start_shank_tilt_deg) * ease
    # The knee starts low and behind (foot on the step) and ends at the view centre: travel runs -1 -> 0.
    return _leg_sequence(knee, "stair", flexion, internal, rollback, shank, ease - 1.0, params.knee_travel_mm,
                         _sway(rng, t, params.sway_deg), knee_position_mm,
                         {"activity": "stair rise", **asdict(params)}, seed, view_yaw_deg)


def _in_view(point_world, cameras, margin_fraction) -> bool:
    for cam in cameras:
        uv = cam.project(np.asarray(point_world, float)[None])[0]
        if not np.all(np.isfinite(uv)):
            return False
        mx, my = margin_fraction * cam.width, margin_fraction * cam.height
        if not (mx <= uv[0] <= cam.width - 1 - mx and my <= uv[1] <= cam.height - 1 - my):
            return False
    return True


def random_poses(knee: Knee, frames: int, *, seed: int = 0, params: RandomPoses = RandomPoses(), cameras=(),
                 knee_position_mm=DEFAULT_KNEE_POSITION_MM, view_yaw_deg: float = 0.0) -> KneeMotion:
    """Fregly-style random poses, each bone independently; see the module notes.

    ``cameras``: the views every bone origin must project into (with ``fov_margin_fraction``
    of the image size as margin); empty for no check.
    """
    frames = _check_frames(frames)
    rng = np.random.default_rng([int(seed), 3])
    nominal = _leg_sequence(knee, "nominal", [params.nominal_flexion_deg],
                            _law([params.nominal_flexion_deg], DeepKneeBend().max_internal_rotation_deg),
                            _law([params.nominal_flexion_deg], DeepKneeBend().rollback_mm),
                            [DeepKneeBend().shank_fraction * params.nominal_flexion_deg], [0.0], (0.0, 0.0, 0.0),
                            np.zeros((1, 2)), knee_position_mm, {}, seed, view_yaw_deg)
    nominal_poses = {"femur": nominal.femur_poses[0], "tibia": nominal.tibia_poses[0]}
    lim = np.array([params.out_of_plane_deg, params.out_of_plane_deg, params.in_plane_deg], float)
    femur_poses, tibia_poses, joints, perturbations = [], [], [], []
    centre = 0.5 * (nominal_poses["femur"][:3, 3] + nominal_poses["tibia"][:3, 3])
    groups = (("femur",), ("tibia",)) if params.independent else (("femur", "tibia"),)
    for _ in range(frames):
        frame_poses, frame_perturbations = {}, {}
        for group in groups:
            # Rotate about the bone's own origin (independent) or the knee centre (rigid knee).
            pivot = nominal_poses[group[0]][:3, 3] if len(group) == 1 else centre
            for _attempt in range(params.max_tries):
                dt = rng.uniform(-params.translation_mm, params.translation_mm, 3)
                dr = rng.uniform(-lim, lim)
                r = Rotation.from_euler("ZYX", dr[::-1], degrees=True).as_matrix()  # Rz(rz) Ry(ry) Rx(rx)
                moved = {}
                for bone in group:
                    base = nominal_poses[bone]
                    moved[bone] = _pose(r @ base[:3, :3], pivot + dt + r @ (base[:3, 3] - pivot))
                if not cameras or all(_in_view(moved[b][:3, 3], cameras, params.fov_margin_fraction) for b in group):
                    break
            else:
                raise ValueError(f"random poses: no {'/'.join(group)} pose in {params.max_tries} tries projects "
                                 "inside the view; reduce translation_mm or fov_margin_fraction")
            for bone in group:
                frame_poses[bone] = moved[bone]
                frame_perturbations[bone] = {"translation_mm": dt.tolist(), "rotation_deg": dr.tolist(),
                                             "pivot_mm": pivot.tolist()}
        femur_poses.append(frame_poses["femur"])
        tibia_poses.append(frame_poses["tibia"])
        joints.append(joint_angles(frame_poses["femur"], frame_poses["tibia"], knee.side))
        perturbations.append(frame_perturbations)
    return KneeMotion(
        name="random", femur_poses=np.array(femur_poses), tibia_poses=np.array(tibia_poses), joint=tuple(joints),
        flexion_deg=np.array([j.flexion_deg for j in joints]), internal_rotation_deg=np.zeros(frames),
        rollback_mm=np.zeros(frames), parameters={"activity": "random poses (Fregly et al. 2005)", **asdict(params)},
        seed=int(seed), perturbations=tuple(perturbations), nominal_poses=nominal_poses,
    )


def knee_motion(kind: str, knee: Knee, frames: int, *, seed: int = 0, cameras=(),
                knee_position_mm=DEFAULT_KNEE_POSITION_MM, view_yaw_deg: float = 0.0, params=None) -> KneeMotion:
    """Dispatch on ``kind`` in :data:`MOTIONS` ("dkb", "stair", "random")."""
    common = dict(seed=seed, knee_position_mm=knee_position_mm, view_yaw_deg=view_yaw_deg)
    if kind == "dkb":
        return deep_knee_bend(knee, frames, params=params or DeepKneeBend(), **common)
    if kind == "stair":
        return stair_rise(knee, frames, params=params or StairRise(), **common)
    if kind == "random":
        return random_poses(knee, frames, params=params or RandomPoses(), cameras=cameras, **common)
    raise ValueError(f"unknown motion {kind!r}; expected one of {', '.join(MOTIONS)}")
