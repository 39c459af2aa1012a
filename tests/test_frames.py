"""Conventions (thesis 2.2): identities (2.27), R R^T = I, det R = 1, round trips, scipy."""
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sitl_ctl import frames as F


def random_q(rng):
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


@pytest.fixture
def rng():
    return np.random.default_rng(20181)


def test_inverse_identity_2_27(rng):
    for _ in range(200):
        q = random_q(rng)
        np.testing.assert_allclose(F.qmul(F.qinv(q), q), F.Q_IDENTITY, atol=1e-15)
        np.testing.assert_allclose(F.qmul(q, F.qinv(q)), F.Q_IDENTITY, atol=1e-15)


def test_product_matches_scipy_after_mapping(rng):
    # scipy is scalar-last and its Rotation composes like Hamilton quaternions.
    for _ in range(100):
        p, q = random_q(rng), random_q(rng)
        ours = F.qmul(p, q)
        ref = (Rotation.from_quat(np.r_[p[1:], p[0]]) * Rotation.from_quat(np.r_[q[1:], q[0]])).as_quat()
        ref = np.r_[ref[3], ref[:3]]
        assert min(np.abs(ours - ref).max(), np.abs(ours + ref).max()) < 1e-12


def test_rotation_matrix_properties(rng):
    for _ in range(200):
        q = random_q(rng)
        R = F.R_ib(q)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-14)
        assert abs(np.linalg.det(R) - 1.0) < 1e-13  # (2.17), proper
        np.testing.assert_allclose(F.R_bi(q), R.T, atol=0)
        # (2.31) is body -> inertial, which is scipy's as_matrix for the same quaternion
        np.testing.assert_allclose(F.R_bi(q), Rotation.from_quat(np.r_[q[1:], q[0]]).as_matrix(), atol=1e-14)


def test_rotate_equals_matrix_and_sandwich(rng):
    for _ in range(100):
        q, v = random_q(rng), rng.normal(size=3)
        np.testing.assert_allclose(F.qrotate_body_to_ned(q, v), F.R_bi(q) @ v, atol=1e-14)
        np.testing.assert_allclose(F.qrotate_ned_to_body(q, v), F.R_ib(q) @ v, atol=1e-14)
        sandwich = F.qmul(F.qmul(q, np.r_[0.0, v]), F.qinv(q))
        np.testing.assert_allclose(sandwich[1:], F.R_bi(q) @ v, atol=1e-14)


def test_euler_round_trip_and_2_12(rng):
    for _ in range(200):
        roll, yaw = rng.uniform(-math.pi, math.pi, 2)
        pitch = rng.uniform(-1.5, 1.5)
        q = F.euler_to_q(roll, pitch, yaw)
        assert abs(np.linalg.norm(q) - 1) < 1e-14
        np.testing.assert_allclose(F.q_to_euler(q), [roll, pitch, yaw], atol=1e-10)
        # (2.12): R_z R_y R_x is body -> inertial, i.e. R(Q)^T
        ref = Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix()
        np.testing.assert_allclose(F.R_bi(q), ref, atol=1e-13)


def test_euler_rows_equal_per_row_2_29(rng):
    q = np.array([random_q(rng) for _ in range(300)])
    q[0] = [math.sqrt(0.5), 0.0, math.sqrt(0.5), 0.0]  # pitch +90 deg: asin's argument at its clip
    rows = F.q_to_euler_rows(q)
    assert rows.shape == (300, 3)
    # bit for bit, on any CPU (numpy's vectorised arctan2/arcsin differ in the last bit on some)
    assert rows.tobytes() == np.array([F.q_to_euler(r) for r in q]).tobytes()


def test_error_definition_4_7(rng):
    for _ in range(100):
        qd, q = random_q(rng), random_q(rng)
        qe = F.qerr(qd, q)
        np.testing.assert_allclose(qe, F.qmul(F.qinv(qd), q), atol=1e-15)
        np.testing.assert_allclose(F.qmul(qd, qe), q, atol=1e-14)  # (A.12)
    np.testing.assert_allclose(F.qerr(q, q), F.Q_IDENTITY, atol=1e-15)


def test_skew_4_6_and_appendix_b(rng):
    for _ in range(50):
        a, b = rng.normal(size=3), rng.normal(size=3)
        np.testing.assert_allclose(F.skew(a) @ b, np.cross(a, b), atol=1e-14)
        np.testing.assert_allclose(a @ F.skew(a), 0.0, atol=1e-14)  # (B.3)


def test_kinematics_4_3_equals_4_5(rng):
    # Q' = 1/2 Q ⊙ [0, w] (4.3) must agree with (R^T)' = R^T S(w) (4.5).
    q, w = random_q(rng), rng.normal(size=3)
    qdot = 0.5 * F.qmul(q, np.r_[0.0, w])
    h = 1e-6
    Rt_dot = (F.R_bi(q + h * qdot) - F.R_bi(q - h * qdot)) / (2 * h)
    np.testing.assert_allclose(Rt_dot, F.R_bi(q) @ F.skew(w), atol=1e-8)


def test_normalize_and_degenerate_inputs():
    np.testing.assert_allclose(F.qnormalize(np.array([2.0, 0, 0, 0])), F.Q_IDENTITY)
    np.testing.assert_allclose(F.qnormalize(np.zeros(4)), F.Q_IDENTITY)
    np.testing.assert_allclose(F.qnormalize(np.array([np.nan, 0, 0, 0])), F.Q_IDENTITY)
    q = np.array([0.0, 1.0, 0.0, 0.0])
    before = q.copy()
    F.q_canonical(q)
    F.qnormalize(q)
    np.testing.assert_array_equal(q, before)  # never mutates the caller's array


def test_axis_angle_and_log(rng):
    for _ in range(50):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        ang = rng.uniform(0, math.pi - 1e-6)
        q = F.q_from_axis_angle(axis, ang)
        np.testing.assert_allclose(F.q_log(q), axis * ang, atol=1e-10)
        np.testing.assert_allclose(F.q_log(-q), axis * ang, atol=1e-10)
