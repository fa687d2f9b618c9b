"""Pose parameterisations: round trips, explicit matrix products, algebra."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from recon.pose import Pose, interpolate_poses, pose_distance

translations = st.lists(st.floats(-2000, 2000, allow_nan=False), min_size=3, max_size=3)
# Keep the middle Euler angle away from gimbal lock, where the angle triple is not unique.
angles = st.tuples(st.floats(-179, 179), st.floats(-85, 85), st.floats(-179, 179))
quaternions = st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > 0.1)


def rx(a):
    a = np.radians(a)
    return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])


def ry(a):
    a = np.radians(a)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def rz(a):
    a = np.radians(a)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


@given(translations, angles)
def test_jt_euler312_is_rz_rx_ry_and_round_trips(t, a):
    z, x, y = a
    pose = Pose.from_jt_euler312(*t, z, x, y)
    np.testing.assert_allclose(pose.rotation, rz(z) @ rx(x) @ ry(y), atol=1e-12)
    np.testing.assert_allclose(pose.as_jt_euler312(), [*t, z, x, y], atol=1e-7)


@given(translations, angles)
def test_kpca_convention_is_rz_gamma_ry_beta_rx_alpha(t, a):
    gamma, beta, alpha = a
    pose = Pose.from_kpca(*t, alpha, beta, gamma)
    np.testing.assert_allclose(pose.rotation, rz(gamma) @ ry(beta) @ rx(alpha), atol=1e-12)
    np.testing.assert_allclose(pose.as_kpca(), [*t, alpha, beta, gamma], atol=1e-7)


@given(translations, angles)
def test_autoscoper_xyzypr_is_rz_ry_rx(t, a):
    yaw, pitch, roll = a
    pose = Pose.from_xyzypr(*t, yaw, pitch, roll)
    np.testing.assert_allclose(pose.rotation, rz(yaw) @ ry(pitch) @ rx(roll), atol=1e-12)
    np.testing.assert_allclose(pose.as_xyzypr(), [*t, yaw, pitch, roll], atol=1e-7)


@given(translations, quaternions)
def test_quaternion_and_rotvec_views_round_trip(t, q):
    pose = Pose.from_quaternion(q, t)
    q2 = pose.as_quaternion()
    assert q2[0] >= 0 and np.isclose(np.linalg.norm(q2), 1)
    assert Pose.from_quaternion(q2, t).allclose(pose, 1e-9, 1e-7)
    assert Pose.from_rotvec(pose.as_rotvec(), pose.translation_mm).allclose(pose, 1e-9, 1e-7)
    assert Pose.from_vector6(pose.as_vector6()).allclose(pose, 1e-9, 1e-7)
    # all views describe one matrix
    assert Pose.from_jt_euler312(*pose.as_jt_euler312()).allclose(pose, 1e-9, 1e-6)


@given(translations, quaternions, translations, quaternions)
@settings(max_examples=50)
def test_compose_and_invert(t1, q1, t2, q2):
    a, b = Pose.from_quaternion(q1, t1), Pose.from_quaternion(q2, t2)
    p = np.array([[1.0, 2.0, 3.0], [-40.0, 5.0, 600.0]])
    np.testing.assert_allclose((a @ b).apply(p), a.apply(b.apply(p)), atol=1e-8)
    assert (a @ a.inverse()).allclose(Pose.identity(), 1e-8, 1e-6)
    dt, dr = pose_distance(a, a)
    assert dt == 0 and dr < 1e-6


def test_distance_reports_mm_and_geodesic_degrees():
    a = Pose.from_jt_euler312(0, 0, 0, 0, 0, 0)
    b = Pose.from_jt_euler312(3, 4, 0, 0, 30, 0)
    dt, dr = pose_distance(a, b)
    assert dt == pytest.approx(5.0) and dr == pytest.approx(30.0)
    dt, dr = pose_distance(a, Pose.from_jt_euler312(0, 0, 0, 180, 0, 0))
    assert dr == pytest.approx(180.0)
    _, dr = pose_distance(a, Pose.from_jt_euler312(0, 0, 0, 1e-4, 0, 0))
    assert dr == pytest.approx(1e-4, rel=1e-6)


@given(translations, quaternions, translations, quaternions, st.floats(0, 1))
@settings(max_examples=50)
def test_slerp_interpolates_along_the_geodesic(t1, q1, t2, q2, f):
    a, b = Pose.from_quaternion(q1, t1), Pose.from_quaternion(q2, t2)
    assert interpolate_poses(a, b, 0.0).allclose(a, 1e-9, 1e-6)
    assert interpolate_poses(a, b, 1.0).allclose(b, 1e-9, 1e-5)
    mid = interpolate_poses(a, b, f)
    _, total = pose_distance(a, b)
    _, first = pose_distance(a, mid)
    _, second = pose_distance(mid, b)
    assert first + second == pytest.approx(total, abs=1e-5)
    if total < 179:
        assert first == pytest.approx(f * total, abs=1e-5)
    assert len(interpolate_poses(a, b, [0.0, 0.5, 1.0])) == 3


def test_invalid_matrices_are_refused():
    with pytest.raises(ValueError, match="4x4"):
        Pose(np.eye(3))
    bad = np.eye(4)
    bad[0, 0] = 2
    with pytest.raises(ValueError, match="proper rotation"):
        Pose(bad)
    mirror = np.diag([1.0, 1.0, -1.0, 1.0])
    with pytest.raises(ValueError, match="proper rotation"):
        Pose(mirror)
    nan = np.eye(4)
    nan[0, 3] = np.nan
    with pytest.raises(ValueError, match="finite"):
        Pose(nan)
    with pytest.raises(ValueError, match="no direction"):
        Pose.from_quaternion([0, 0, 0, 0], [0, 0, 0])
