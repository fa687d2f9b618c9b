"""recon.kinematics: anatomical frames and Grood & Suntay angles (property tests)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from recon import kinematics as K

angles = st.floats(-170, 170)
small = st.floats(-80, 80)
mm = st.floats(-50, 50)
sides = st.sampled_from(["right", "left"])


def random_frame(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    m = np.eye(4)
    m[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    m[:3, 3] = rng.normal(size=3) * 100
    return m


@settings(max_examples=60, deadline=None)
@given(flex=angles, seed=st.integers(0, 10_000), side=sides)
def test_pure_flexion_about_the_femoral_axis_gives_only_flexion(flex, seed, side):
    femur = random_frame(seed)
    rel = np.eye(4)
    rel[:3, :3] = Rotation.from_euler("z", -flex, degrees=True).as_matrix()  # ankle swings posteriorly
    jk = K.grood_suntay(femur, femur @ rel, side=side)
    assert jk.flexion_deg == pytest.approx(flex, abs=1e-7)
    for other in (jk.adduction_deg, jk.internal_rotation_deg, jk.ml_mm, jk.ap_mm, jk.pd_mm):
        assert other == pytest.approx(0.0, abs=1e-7)


@settings(max_examples=100, deadline=None)
@given(flex=angles, add=small, rot=angles, ml=mm, ap=mm, pd=mm, seed=st.integers(0, 10_000), side=sides)
def test_known_joint_values_are_recovered_in_any_world_frame(flex, add, rot, ml, ap, pd, seed, side):
    femur = random_frame(seed)
    tibia = femur @ K.joint_matrix(flex, add, rot, ml, ap, pd, side=side)
    jk = K.grood_suntay(femur, tibia, side=side)
    got = np.array([jk.flexion_deg, jk.adduction_deg, jk.internal_rotation_deg, jk.ml_mm, jk.ap_mm, jk.pd_mm])
    np.testing.assert_allclose(got, [flex, add, rot, ml, ap, pd], atol=1e-6)


def test_sign_conventions_right_knee():
    # Flexion: the tibia's long axis tilts anteriorly in the femur's frame (ankle posterior).
    jk = K.grood_suntay(np.eye(4), K.joint_matrix(30, 0, 0))
    t = K.joint_matrix(30, 0, 0)
    assert t[0, 1] > 0 and jk.flexion_deg == pytest.approx(30)
    # Varus (adduction): the distal tibia moves medially = to the left for a right knee, so its
    # superior axis tilts to the right (+z).
    t = K.joint_matrix(0, 5, 0)
    assert t[2, 1] > 0
    # Internal rotation: the tibia's anterior axis turns medially (-z for a right knee).
    t = K.joint_matrix(0, 0, 10)
    assert t[2, 0] < 0
    # Left knee: the same anatomical motions give the same signs (mirrored axes).
    tl = K.joint_matrix(0, 5, 10, side="left")
    assert tl[2, 1] < 0 and tl[2, 0] > 0
    jl = K.grood_suntay(np.eye(4), tl, side="left")
    assert (jl.adduction_deg, jl.internal_rotation_deg) == (pytest.approx(5), pytest.approx(10))


def test_translations_are_the_grood_suntay_nonorthogonal_components():
    t = K.joint_matrix(40, 20, 0, ml_mm=3, ap_mm=4, pd_mm=-25)
    jk = K.grood_suntay(np.eye(4), t)
    e1 = np.array([0, 0, 1.0])
    e3 = t[:3, 1]
    e2 = np.cross(e3, e1) / np.linalg.norm(np.cross(e3, e1))
    h = jk.ml_mm * e1 + jk.ap_mm * e2 + jk.pd_mm * e3
    np.testing.assert_allclose(h, t[:3, 3], atol=1e-9)
    assert (jk.ml_mm, jk.ap_mm, jk.pd_mm) == (pytest.approx(3), pytest.approx(4), pytest.approx(-25))


def test_vectorised_and_nan_frames():
    f = np.stack([np.eye(4), np.full((4, 4), np.nan), np.eye(4)])
    t = np.stack([K.joint_matrix(10, 1, 2), K.joint_matrix(0, 0, 0), K.joint_matrix(90, -3, 4)])
    jk = K.grood_suntay(f, t)
    assert jk.as_array().shape == (3, 6)
    assert np.isnan(jk.flexion_deg[1])
    np.testing.assert_allclose(jk.flexion_deg[[0, 2]], [10, 90], atol=1e-9)
    with pytest.raises(K.KinematicsError, match="differ in number"):
        K.grood_suntay(f, t[:2])


def test_agrees_with_recon_knee_joint_pose():
    knee = pytest.importorskip("recon.knee")
    jp = knee.JointPose(47.0, -3.0, 8.0, (-5.0, 25.0, 2.0))
    for side in ("right", "left"):
        jk = K.grood_suntay(np.eye(4), jp.matrix(side), side=side)
        assert (jk.flexion_deg, jk.adduction_deg, jk.internal_rotation_deg) == (
            pytest.approx(47.0), pytest.approx(-3.0), pytest.approx(8.0))


def test_femur_and_tibia_acs_from_points():
    f = K.femur_acs(hip_centre=[0, 400, 0], lateral_epicondyle=[0, 0, 40], medial_epicondyle=[0, 0, -40])
    np.testing.assert_allclose(f, np.eye(4), atol=1e-12)
    fl = K.femur_acs([0, 400, 0], lateral_epicondyle=[0, 0, -40], medial_epicondyle=[0, 0, 40], side="left")
    np.testing.assert_allclose(fl, np.eye(4), atol=1e-12)  # z to the subject's right on both sides
    t = K.tibia_acs([0, 0, 0], [0, -380, 0], lateral_condyle=[0, 0, 35], medial_condyle=[0, 0, -35])
    np.testing.assert_allclose(t, np.eye(4), atol=1e-12)
    with pytest.raises(K.KinematicsError, match="parallel"):
        K.femur_acs([0, 0, 80], [0, 0, 40], [0, 0, -40])


def test_sphere_fit_recovers_a_sphere():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(200, 3))
    pts = np.array([3.0, -4.0, 5.0]) + 22.0 * d / np.linalg.norm(d, axis=1, keepdims=True)
    c, r = K.sphere_fit(pts)
    np.testing.assert_allclose(c, [3, -4, 5], atol=1e-9)
    assert r == pytest.approx(22.0)


def test_principal_axes_and_model_axes():
    rng = np.random.default_rng(1)
    v = rng.normal(size=(2000, 3)) * [10.0, 100.0, 25.0]  # long along y, wider in z than x
    acs = K.principal_axes_acs(v, origin="inferior")
    assert abs(acs[1, 1]) > 0.99 and acs[1, 1] > 0  # y superior
    assert acs[:3, 3][1] < -100  # origin at the inferior end
    assert np.linalg.det(acs[:3, :3]) == pytest.approx(1.0)
    np.testing.assert_allclose(K.parse_axes_spec("-y+z-x"), [[0, 0, -1], [-1, 0, 0], [0, 1, 0]])
    for bad in ("+x+x+z", "xyz", "+x+y-z"):
        with pytest.raises(K.KinematicsError):
            K.parse_axes_spec(bad)


def test_smoothing_is_optional_gap_aware_and_keeps_missing_values_missing():
    frames = np.array([0, 1, 2, 3, 10, 11, 12])
    values = np.array([0.0, 10.0, 0.0, 10.0, 5.0, np.nan, 5.0])
    out = K.smooth_series(frames, values, sigma_frames=1.0)
    assert np.isnan(out[5])
    assert out[4] == pytest.approx(5.0)  # the gap (4-9) isolates frames 10-12 from 0-3
    assert np.ptp(out[:4]) < np.ptp(values[:4])
    np.testing.assert_array_equal(K.smooth_series(frames, values, 0), values)
    wrapped = K.smooth_series([0, 1, 2], [179.0, -179.0, 179.0], 1.0, angles=True)
    assert np.all(np.abs(np.abs(wrapped) - 180) < 2)


@pytest.mark.network
def test_ssm_landmark_frames_on_the_mean_knee():
    """On the population mean (a real knee) the ACS from the landmark lists are ISB-like and the
    knee is nearly straight."""
    from sessions.population import load_population

    pop = load_population(("femur", "tibia", "fibula"))
    f = K.femur_acs_from_regions(pop["femur"].mean_vertices, pop["femur"].landmarks)
    t = K.tibia_acs_from_regions(pop["tibia"].mean_vertices, pop["tibia"].landmarks, "right",
                                 pop["fibula"].mean_vertices, pop["fibula"].landmarks)
    for acs in (f, t):
        assert acs[1, 1] > 0.95  # y superior in the ISB pelvis frame
        assert acs[2, 2] > 0.9   # z to the right
    jk = K.grood_suntay(f, t)
    assert abs(jk.flexion_deg) < 20 and abs(jk.adduction_deg) < 10 and abs(jk.internal_rotation_deg) < 25
    assert -60 < jk.pd_mm < 0  # the plateau below the epicondyles
