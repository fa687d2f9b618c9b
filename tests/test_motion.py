"""Knee construction (recon.knee) and motions (recon.motion) on the bone population.

Marked ``network``: they need the articulated-ssm wheel (cached in assets/cache/ after one download).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from recon.kinematics import grood_suntay
from recon.knee import JointPose, joint_angles, knee_from_population
from recon.motion import (
    DeepKneeBend, RandomPoses, StairRise, deep_knee_bend, knee_motion, random_poses, sagittal_view_rotation,
    stair_rise,
)
from recon.synth import FluoroscopeSettings, fluoroscope_cameras

pytestmark = pytest.mark.network


@pytest.fixture(scope="module")
def mean_knee(population):
    return knee_from_population(population, "mean")


@pytest.fixture(scope="module")
def subject_knee(population, mean_knee):
    return knee_from_population(population, 7, mean_knee=mean_knee)


def _is_rigid(m):
    r = m[:3, :3]
    return np.allclose(r @ r.T, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(r), 1.0)


# -- the knee ------------------------------------------------------------------------------------


@pytest.mark.parametrize("which", ["mean", "subject"])
def test_knee_is_seated_with_bicondylar_contact(which, mean_knee, subject_knee):
    knee = mean_knee if which == "mean" else subject_knee
    c = knee.contact
    assert c.medial_gap_mm == pytest.approx(knee.cartilage_gap_mm, abs=0.05)
    assert c.lateral_gap_mm == pytest.approx(knee.cartilage_gap_mm, abs=0.05)
    assert c.min_gap_mm > 0.0  # no interpenetration anywhere on the plateau (eminence included)
    assert knee.neutral.flexion_deg == 0.0
    assert _is_rigid(knee.tibia_to_knee) and np.allclose(knee.femur_to_knee, np.eye(4))


def test_bone_model_frames_are_anatomical(mean_knee):
    lm = mean_knee.landmarks_mm
    hip = lm["femur/hip_centre"]
    assert abs(hip[0]) < 1e-6 and abs(hip[2]) < 1e-6 and hip[1] > 250  # y: knee -> hip
    lat, med = lm["femur/lateral_epicondyle"], lm["femur/medial_epicondyle"]
    assert np.allclose(0.5 * (lat + med), 0.0, atol=1e-6)
    assert lat[2] > 30 and med[2] < -30                                  # z to the right = lateral (right knee)
    ankle = lm["tibia/ankle_centre"]
    assert abs(ankle[0]) < 1e-6 and abs(ankle[2]) < 1e-6 and ankle[1] < -250
    # The femoral condyles sit above the plateau at neutral: the tibia's origin is below the femur's.
    t = mean_knee.tibia_to_knee
    assert -45 < t[1, 3] < -15


def test_subject_knee_is_built_from_its_own_bones(population, mean_knee, subject_knee):
    # Subject 7's raw population relation is not a knee; ours is (see the seat test) and the meshes are its own.
    v = population["femur"].subject_vertices(7)
    back = subject_knee.femur.vertices @ subject_knee.model_to_source["femur"][:3, :3].T \
        + subject_knee.model_to_source["femur"][:3, 3]
    assert np.allclose(back, v, atol=1e-6)
    assert subject_knee.epicondylar_width_mm != pytest.approx(mean_knee.epicondylar_width_mm, abs=0.5)
    assert np.allclose(subject_knee.fibula.vertices,
                       (population["fibula"].subject_vertices(7) - subject_knee.model_to_source["tibia"][:3, 3])
                       @ subject_knee.model_to_source["tibia"][:3, :3], atol=1e-6)


def test_joint_pose_round_trips_and_matches_grood_suntay(mean_knee):
    pose = JointPose(37.0, 2.5, 8.0, (-6.0, 24.0, 3.0))
    m = pose.matrix("right")
    back = JointPose.from_matrix(m, "right")
    assert back.flexion_deg == pytest.approx(37.0) and back.adduction_deg == pytest.approx(2.5)
    assert back.internal_rotation_deg == pytest.approx(8.0)
    assert np.allclose(back.femur_origin_in_tibia_mm, (-6.0, 24.0, 3.0))
    gs = grood_suntay(np.eye(4), m, "right")  # the model frames are the anatomical frames
    assert gs.flexion_deg == pytest.approx(37.0) and gs.adduction_deg == pytest.approx(2.5)
    assert gs.internal_rotation_deg == pytest.approx(8.0)
    left = JointPose.from_matrix(pose.matrix("left"), "left")
    assert left.adduction_deg == pytest.approx(2.5) and left.internal_rotation_deg == pytest.approx(8.0)


def test_flexion_swings_the_ankle_posteriorly(mean_knee):
    ankle = np.r_[mean_knee.landmarks_mm["tibia/ankle_centre"], 1.0]
    straight = mean_knee.tibia_to_femur(0.0) @ ankle
    bent = mean_knee.tibia_to_femur(90.0) @ ankle
    assert bent[0] < straight[0] - 200  # x anterior: at 90 deg the ankle is far behind the knee
    assert bent[1] > straight[1] + 200


# -- motions -------------------------------------------------------------------------------------


def test_deep_knee_bend_spans_0_to_120_deg_monotonically(mean_knee):
    mot = deep_knee_bend(mean_knee, 25, seed=3)
    f = mot.flexion_deg
    assert len(mot) == 25 and f[0] == pytest.approx(0.0, abs=1e-9) and f[-1] == pytest.approx(120.0)
    assert np.all(np.diff(f) > 0)
    # Flexion measured from the world poses (Grood & Suntay with the anatomical model frames) agrees.
    gs = grood_suntay(mot.femur_poses, mot.tibia_poses, "right")
    assert np.allclose(gs.flexion_deg, f, atol=1e-6)
    # Coupled tibial internal rotation 0 -> 12 deg and roll-back 0 -> 12 mm.
    rot = np.array([j.internal_rotation_deg for j in mot.joint]) - mean_knee.neutral.internal_rotation_deg
    assert rot[0] == pytest.approx(0.0) and rot[-1] == pytest.approx(DeepKneeBend().max_internal_rotation_deg)
    assert np.all(np.diff(rot) >= 0)
    ap = np.array([j.femur_origin_in_tibia_mm[0] for j in mot.joint])
    assert ap[0] - ap[-1] == pytest.approx(DeepKneeBend().rollback_mm)  # the femur moves posteriorly
    # Every frame keeps the condyles on the plateau.
    for j in mot.joint[::6]:
        c = mean_knee.measure_contact(j)
        assert c.medial_gap_mm == pytest.approx(4.0, abs=0.1) and c.lateral_gap_mm == pytest.approx(4.0, abs=0.1)
        assert c.min_gap_mm > 0
    for m in list(mot.femur_poses) + list(mot.tibia_poses):
        assert _is_rigid(m)
    assert np.array_equal(mot.fibula_poses, mot.tibia_poses)


def test_deep_knee_bend_moves_the_femur_and_stays_in_view(mean_knee):
    rig = FluoroscopeSettings()
    cam = fluoroscope_cameras(1, rig)[0]
    mot = deep_knee_bend(mean_knee, 13, knee_position_mm=rig.knee_position_mm)
    origins = mot.femur_poses[:, :3, 3]
    assert np.linalg.norm(origins[-1] - origins[0]) > 15  # the femur travels as the body descends
    femur_long_axis = mot.femur_poses[:, :3, 1]           # its y axis in the world
    tilt = np.degrees(np.arccos(np.clip(femur_long_axis[:, 1] * -1, -1, 1)))  # from image-up
    assert tilt[-1] > 60                                   # the thigh swings back, not just the shank
    for k in range(len(mot)):
        for pose in (mot.femur_poses[k], mot.tibia_poses[k]):
            u, v = cam.project(pose[:3, 3][None])[0]
            assert 0 <= u < cam.width and 0 <= v < cam.height
    # The sagittal view: the beam runs along the knee's medial-lateral (femur z) axis at the start.
    z_world = mot.femur_poses[0][:3, 2]
    assert abs(z_world[2]) > 0.99


def test_motions_are_deterministic_for_a_seed(mean_knee):
    a = deep_knee_bend(mean_knee, 7, seed=11)
    b = deep_knee_bend(mean_knee, 7, seed=11)
    c = deep_knee_bend(mean_knee, 7, seed=12)
    assert np.array_equal(a.femur_poses, b.femur_poses) and np.array_equal(a.tibia_poses, b.tibia_poses)
    assert not np.allclose(a.femur_poses, c.femur_poses)  # the sway differs
    assert np.allclose(a.flexion_deg, c.flexion_deg)       # the joint does not
    r1, r2 = random_poses(mean_knee, 5, seed=2), random_poses(mean_knee, 5, seed=2)
    assert np.array_equal(r1.femur_poses, r2.femur_poses)
    assert not np.allclose(r1.femur_poses, random_poses(mean_knee, 5, seed=3).femur_poses)


def test_stair_rise_extends_the_knee(mean_knee):
    mot = stair_rise(mean_knee, 9, seed=0)
    p = StairRise()
    assert mot.flexion_deg[0] == pytest.approx(p.start_flexion_deg)
    assert mot.flexion_deg[-1] == pytest.approx(p.end_flexion_deg)
    assert np.all(np.diff(mot.flexion_deg) < 0)
    up = -mot.femur_poses[:, 1, 3]  # world y is down: the knee rises
    assert up[-1] > up[0] + 20


@pytest.mark.parametrize("independent", [True, False])
def test_random_poses_are_within_the_stated_ranges(mean_knee, independent):
    rig = FluoroscopeSettings()
    cams = fluoroscope_cameras(2, rig)
    params = RandomPoses(independent=independent)
    mot = random_poses(mean_knee, 30, seed=5, params=params, cameras=cams, knee_position_mm=rig.knee_position_mm)
    assert len(mot.perturbations) == 30
    dts, drs = [], []
    for k, frame in enumerate(mot.perturbations):
        for bone, poses in (("femur", mot.femur_poses), ("tibia", mot.tibia_poses)):
            dt = np.array(frame[bone]["translation_mm"])
            dr = np.array(frame[bone]["rotation_deg"])
            pivot = np.array(frame[bone]["pivot_mm"])
            dts.append(dt)
            drs.append(dr)
            assert np.all(np.abs(dt) <= params.translation_mm)
            assert np.all(np.abs(dr[:2]) <= params.out_of_plane_deg) and abs(dr[2]) <= params.in_plane_deg
            # The pose is the nominal one moved by the perturbation (R = Rz Ry Rx about the pivot).
            r = (Rotation.from_euler("z", dr[2], degrees=True) * Rotation.from_euler("y", dr[1], degrees=True)
                 * Rotation.from_euler("x", dr[0], degrees=True)).as_matrix()
            base = mot.nominal_poses[bone]
            assert np.allclose(poses[k][:3, :3], r @ base[:3, :3])
            assert np.allclose(poses[k][:3, 3], pivot + dt + r @ (base[:3, 3] - pivot))
            for cam in cams:  # every bone origin projects inside every view
                u, v = cam.project(poses[k][:3, 3][None])[0]
                assert 0 <= u < cam.width and 0 <= v < cam.height
        if not independent:
            assert frame["femur"] == frame["tibia"]
            rel0 = np.linalg.inv(mot.nominal_poses["femur"]) @ mot.nominal_poses["tibia"]
            rel = np.linalg.inv(mot.femur_poses[k]) @ mot.tibia_poses[k]
            assert np.allclose(rel, rel0)  # a fixed relative pose, as in Fregly et al.
    dts, drs = np.array(dts), np.array(drs)
    assert np.ptp(dts, axis=0).min() > 40 and np.ptp(drs[:, 2]) > 40  # the ranges are used, not just bounded
    # The joint angles reported are those of the poses.
    j = joint_angles(mot.femur_poses[0], mot.tibia_poses[0])
    assert j.flexion_deg == pytest.approx(mot.flexion_deg[0])


def test_motion_arguments_are_checked(mean_knee):
    with pytest.raises(ValueError, match="frames"):
        deep_knee_bend(mean_knee, 0)
    with pytest.raises(ValueError, match="unknown motion"):
        knee_motion("walk", mean_knee, 3)
    with pytest.raises(ValueError, match="side"):
        sagittal_view_rotation("up")
    one = deep_knee_bend(mean_knee, 1)
    assert len(one) == 1 and one.flexion_deg[0] == 0.0


def test_biplane_yaw_puts_the_knee_between_the_beams(mean_knee):
    rig = FluoroscopeSettings(biplane_angle_deg=80.0)
    c1, c2 = fluoroscope_cameras(2, rig)
    mot = deep_knee_bend(mean_knee, 2, knee_position_mm=rig.knee_position_mm, view_yaw_deg=40.0)
    ml = mot.femur_poses[0][:3, 2]
    a1 = np.degrees(np.arccos(abs(ml @ c1.viewing_direction)))
    a2 = np.degrees(np.arccos(abs(ml @ c2.viewing_direction)))
    assert a1 == pytest.approx(a2, abs=3.0) and a1 == pytest.approx(40.0, abs=3.0)
