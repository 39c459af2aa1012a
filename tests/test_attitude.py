"""Desired attitude and its rates (App. A, C, D, E, F): thesis identities as tests."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sitl_ctl.control import attitude as att
from sitl_ctl.frames import R_bi, qerr, qinv, qmul, q_to_euler

G = 9.81


def _rand_q(rng):
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


def _vec_2conj(a, b):
    return (2.0 * qmul(qinv(a), b))[1:]


# ---------------------------------------------------------------- h (4.85)-(4.86), App. F


def test_h_properties_P1_P2_P3():
    rng = np.random.default_rng(1)
    for eps1, eps2 in [(0.001, 0.5), (1.0, 1.0), (1e-4, 3.0)]:
        assert np.all(att.h(np.zeros(3), eps1, eps2) == 0.0)  # P1, h(0) = 0
        for scale in (1e-4, 1e-2, 1.0, 1e2, 1e6):
            for _ in range(50):
                x = rng.normal(size=3) * scale
                hx = att.h(x, eps1, eps2)
                assert x @ hx > 0.0  # P1
                assert np.linalg.norm(hx) <= 1.0 / math.sqrt(eps2) * (1 + 1e-12)  # P2
                J = att.h_jacobian(x, eps1, eps2)
                H = att.h_hessian(x, eps1, eps2)
                assert np.max(np.abs(J)) <= 1.0 / math.sqrt(eps1) * (1 + 1e-12)  # P3 (App. F)
                assert np.max(np.abs(H)) <= 5.0 * math.sqrt(eps2) / eps1 * (1 + 1e-12)


def test_h_derivatives_against_finite_differences():
    rng = np.random.default_rng(2)
    eps1, eps2 = 0.05, 0.5
    for _ in range(20):
        x = rng.normal(size=3)
        d = 1e-6
        J_fd = np.column_stack([(att.h(x + d * e, eps1, eps2) - att.h(x - d * e, eps1, eps2)) / (2 * d)
                                for e in np.eye(3)])
        np.testing.assert_allclose(att.h_jacobian(x, eps1, eps2), J_fd, atol=1e-8)
        H_fd = np.stack([(att.h_jacobian(x + d * e, eps1, eps2) - att.h_jacobian(x - d * e, eps1, eps2)) / (2 * d)
                         for e in np.eye(3)], axis=-1)
        np.testing.assert_allclose(att.h_hessian(x, eps1, eps2), H_fd, atol=1e-7)


def test_h_jet_along_a_path():
    rng = np.random.default_rng(3)
    eps1, eps2 = 0.01, 0.5
    for _ in range(20):
        c0, c1, c2, c3 = rng.normal(size=(4, 3))
        path = lambda t: c0 + c1 * t + c2 * t * t + c3 * t ** 3  # noqa: E731
        x, xd, xdd = c0, c1, 2 * c2
        jet = att.h_jet(x, xd, xdd, eps1, eps2)
        d = 1e-4
        hp, h0, hm = (att.h(path(s), eps1, eps2) for s in (d, 0.0, -d))
        np.testing.assert_allclose(jet[0], h0, atol=1e-15)
        np.testing.assert_allclose(jet[1], (hp - hm) / (2 * d), atol=1e-6)
        np.testing.assert_allclose(jet[2], (hp - 2 * h0 + hm) / d ** 2, atol=1e-4)
        # and the Jacobian/Hessian form of (4.131)/(4.133)
        J, H = att.h_jacobian(x, eps1, eps2), att.h_hessian(x, eps1, eps2)
        np.testing.assert_allclose(jet[1], J @ xd, atol=1e-12)
        np.testing.assert_allclose(jet[2], J @ xdd + np.einsum("ijk,j,k->i", H, xd, xd), atol=1e-10)


# ---------------------------------------------------------------- App. A: mu_d - mu = W^T q_e


def test_A23_mu_tilde_equals_WT_qe_200_random_states():
    rng = np.random.default_rng(4)
    e3 = np.array([0.0, 0.0, 1.0])
    worst = 0.0
    for _ in range(200):
        q, q_d = _rand_q(rng), _rand_q(rng)
        u_t = rng.uniform(0.1, 30.0)
        mu = G * e3 - u_t * R_bi(q) @ e3  # (A.2)
        mu_d = G * e3 - u_t * R_bi(q_d) @ e3  # (A.3)
        qe = qerr(q_d, q)  # (4.7)
        W = att.W_matrix(u_t, q, qe)  # (A.22)
        worst = max(worst, np.max(np.abs((mu_d - mu) - W.T @ qe[1:])))
    assert worst < 1e-12


def test_kbar_dot_and_W_dot_against_finite_differences():
    rng = np.random.default_rng(5)

    def qpath(q0, w, t):  # a unit quaternion path
        ang = np.linalg.norm(w) * t
        ax = w / np.linalg.norm(w)
        return qmul(q0, np.concatenate([[math.cos(ang / 2)], ax * math.sin(ang / 2)]))

    for _ in range(20):
        qa, qb = _rand_q(rng), _rand_q(rng)
        wa, wb = rng.normal(size=3), rng.normal(size=3)
        d = 1e-6
        Q = lambda t: qpath(qa, wa, t)  # noqa: E731
        Qd = lambda t: qpath(qb, wb, t)  # noqa: E731
        Qe = lambda t: qerr(Qd(t), Q(t))  # noqa: E731
        qdot = (Q(d) - Q(-d)) / (2 * d)
        qedot = (Qe(d) - Qe(-d)) / (2 * d)
        K_fd = (att.kbar(Q(d), Qe(d)) - att.kbar(Q(-d), Qe(-d))) / (2 * d)
        np.testing.assert_allclose(att.kbar_dot(Q(0), qdot, Qe(0), qedot), K_fd, atol=1e-8)
        u, ud = 7.0, -3.0
        W_fd = (att.W_matrix(u + ud * d, Q(d), Qe(d)) - att.W_matrix(u - ud * d, Q(-d), Qe(-d))) / (2 * d)
        np.testing.assert_allclose(att.W_dot(u, ud, Q(0), qdot, Qe(0), qedot), W_fd, atol=1e-6)


# ---------------------------------------------------------------- App. C, D


def _rand_mu(rng):
    # accelerations well inside Assumption 1 (g - mu_d3 > 0)
    return np.array([rng.uniform(-8, 8), rng.uniform(-8, 8), rng.uniform(-15, 7)])


def test_C5_realises_mu_d_and_D2():
    rng = np.random.default_rng(6)
    e3 = np.array([0.0, 0.0, 1.0])
    for _ in range(100):
        mu_d = _rand_mu(rng)
        q_d = att.q_d_thesis(mu_d, G)
        assert abs(np.linalg.norm(q_d) - 1.0) < 1e-12  # unit, (2.23) as used in (D.2)
        u_t = att.thrust_accel(mu_d, G)
        np.testing.assert_allclose(G * e3 - u_t * R_bi(q_d) @ e3, mu_d, atol=1e-12)  # (C.1)


def test_D1_M_times_mu_d_dot_equals_2_qd_inv_qd_dot_by_finite_differences():
    rng = np.random.default_rng(7)
    worst = 0.0
    for _ in range(100):
        mu_d, mu_dd = _rand_mu(rng), rng.normal(size=3) * 3
        d = 1e-6
        qd_dot = (att.q_d_thesis(mu_d + d * mu_dd, G) - att.q_d_thesis(mu_d - d * mu_dd, G)) / (2 * d)
        w_fd = _vec_2conj(att.q_d_thesis(mu_d, G), qd_dot)
        w = att.M_matrix(mu_d, G) @ mu_dd  # (D.14)
        worst = max(worst, np.max(np.abs(w - w_fd)))
        # (D.1): the scalar part of 2 Q_d^-1 ⊙ Q_d' is zero
        assert abs((2 * qmul(qinv(att.q_d_thesis(mu_d, G)), qd_dot))[0]) < 1e-7
    assert worst < 1e-7


def test_fast_path_equals_thesis_forms():
    rng = np.random.default_rng(8)
    for _ in range(100):
        mu_d, md, mdd = _rand_mu(rng), rng.normal(size=3), rng.normal(size=3)
        da = att.desired_attitude(mu_d, md, mdd, G)
        if da.tilt_limited:
            continue
        np.testing.assert_allclose(da.q_d, att.q_d_thesis(mu_d, G), atol=1e-13)
        np.testing.assert_allclose(da.omega_d, att.M_matrix(mu_d, G) @ md, atol=1e-11)
        assert da.u_t == pytest.approx(att.thrust_accel(mu_d, G), abs=1e-12)
        np.testing.assert_allclose(da.mu_d_eff, mu_d, atol=1e-12)
        # (D.4): u_t' = u_t^-1 (mu_d - g e3)^T mu_d'
        assert da.u_t_dot == pytest.approx((mu_d - [0, 0, G]) @ md / da.u_t, abs=1e-12)


@pytest.mark.parametrize("use_yaw", [False, True])
@pytest.mark.parametrize("given", [False, True])
def test_jets_against_finite_differences_along_a_path(use_yaw, given):
    rng = np.random.default_rng(9)
    for _ in range(30):
        m0, m1, m2 = _rand_mu(rng) * 0.5, rng.normal(size=3), rng.normal(size=3)
        y0, y1, y2 = rng.uniform(-3, 3), rng.normal(), rng.normal()
        ug = 12.0 if given else None

        def at(t):
            return att.desired_attitude(m0 + m1 * t + 0.5 * m2 * t * t, m1 + m2 * t, m2, G, ug,
                                        y0 + y1 * t + 0.5 * y2 * t * t, y1 + y2 * t, y2, use_yaw,
                                        math.radians(80.0))

        d = 1e-5
        a, p, m = at(0.0), at(d), at(-d)
        if a.tilt_limited or p.tilt_limited or m.tilt_limited:
            continue
        np.testing.assert_allclose(a.q_d_dot, (p.q_d - m.q_d) / (2 * d), atol=1e-7)
        np.testing.assert_allclose(a.q_d_ddot, (p.q_d_dot - m.q_d_dot) / (2 * d), atol=1e-6)
        np.testing.assert_allclose(a.omega_d, _vec_2conj(a.q_d, a.q_d_dot), atol=1e-12)
        np.testing.assert_allclose(a.omega_d_dot, (p.omega_d - m.omega_d) / (2 * d), atol=1e-6)
        assert a.u_t_dot == pytest.approx((p.u_t - m.u_t) / (2 * d), abs=1e-6)
        assert a.u_t_ddot == pytest.approx((p.u_t_dot - m.u_t_dot) / (2 * d), abs=1e-5)
        np.testing.assert_allclose(a.mu_d_eff_dot, (p.mu_d_eff - m.mu_d_eff) / (2 * d), atol=1e-6)


def test_jets_with_active_tilt_limit_against_finite_differences():
    rng = np.random.default_rng(10)
    n = 0
    for _ in range(60):
        m0 = np.array([rng.uniform(-20, 20), rng.uniform(-20, 20), rng.uniform(-5, 5)])
        m1, m2 = rng.normal(size=3), rng.normal(size=3)

        def at(t):
            return att.desired_attitude(m0 + m1 * t + 0.5 * m2 * t * t, m1 + m2 * t, m2, G,
                                        max_tilt_rad=math.radians(30.0))

        d = 1e-5
        a, p, m = at(0.0), at(d), at(-d)
        if not (a.tilt_limited and p.tilt_limited and m.tilt_limited):
            continue
        n += 1
        np.testing.assert_allclose(a.q_d_dot, (p.q_d - m.q_d) / (2 * d), atol=1e-7)
        np.testing.assert_allclose(a.omega_d_dot, (p.omega_d - m.omega_d) / (2 * d), atol=1e-6)
        assert a.u_t_dot == pytest.approx((p.u_t - m.u_t) / (2 * d), abs=1e-6)
    assert n > 20


def test_tilt_limit_commanded_keeps_vertical_and_caps_tilt():
    e3 = np.array([0.0, 0.0, 1.0])
    mu_d = np.array([30.0, -10.0, -2.0])
    da = att.desired_attitude(mu_d, g=G, max_tilt_rad=math.radians(45.0))
    assert da.tilt_limited
    b3 = R_bi(da.q_d) @ e3
    assert math.degrees(math.acos(b3[2])) == pytest.approx(45.0, abs=1e-9)
    assert da.mu_d_eff[2] == pytest.approx(mu_d[2], abs=1e-12)  # vertical kept
    # horizontal direction kept
    h = da.mu_d_eff[:2]
    assert abs(h[0] * mu_d[1] - h[1] * mu_d[0]) < 1e-9 and h @ mu_d[:2] > 0
    np.testing.assert_allclose(G * e3 - da.u_t * b3, da.mu_d_eff, atol=1e-12)


def test_yaw_extension_keeps_thrust_axis_and_sets_heading():
    e3 = np.array([0.0, 0.0, 1.0])
    rng = np.random.default_rng(11)
    for _ in range(50):
        mu_d = _rand_mu(rng) * 0.4
        psi = rng.uniform(-3.0, 3.0)
        a = att.desired_attitude(mu_d, g=G)
        b = att.desired_attitude(mu_d, g=G, yaw=psi, use_yaw=True)
        np.testing.assert_allclose(R_bi(b.q_d) @ e3, R_bi(a.q_d) @ e3, atol=1e-12)
        assert b.u_t == pytest.approx(a.u_t)
        # Q_d = Q_z(psi) ⊙ Q_tilt with Q_tilt of the thesis form (q3 = 0, App. C)
        qz = np.array([math.cos(psi / 2), 0, 0, math.sin(psi / 2)])
        q_tilt = qmul(qinv(qz), b.q_d)
        assert abs(q_tilt[3]) < 1e-12 and q_tilt[0] > 0
    # level: the heading is psi itself
    b = att.desired_attitude(np.zeros(3), g=G, yaw=1.2, use_yaw=True)
    assert q_to_euler(b.q_d)[2] == pytest.approx(1.2, abs=1e-12)


def test_thrust_from_outside_matches_horizontal_part():
    e3 = np.array([0.0, 0.0, 1.0])
    rng = np.random.default_rng(12)
    for _ in range(50):
        mu_d = np.array([rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(-5, 5)])
        u_t = rng.uniform(8.0, 14.0)
        da = att.desired_attitude(mu_d, g=G, u_given=u_t, max_tilt_rad=math.radians(45.0))
        assert not da.tilt_limited
        assert da.u_t == u_t and da.u_t_dot == 0.0
        f = da.u_t * R_bi(da.q_d) @ e3  # specific thrust the attitude produces with this T
        np.testing.assert_allclose(-f[:2], mu_d[:2], atol=1e-12)  # horizontal part matched
        assert f[2] > 0
    # beyond the max tilt: capped at it
    da = att.desired_attitude([40.0, 0.0, 0.0], g=G, u_given=10.0, max_tilt_rad=math.radians(30.0))
    assert da.tilt_limited
    assert math.degrees(math.acos((R_bi(da.q_d) @ e3)[2])) == pytest.approx(30.0, abs=1e-9)
    # zero throttle: level, flagged, finite
    da = att.desired_attitude([3.0, 1.0, 0.0], g=G, u_given=0.0)
    assert da.thrust_floor and np.allclose(da.q_d, [1, 0, 0, 0])


@pytest.mark.parametrize("mu_d", [[0.0, 0.0, G], [0.0, 0.0, 2 * G], [1e-12, -1e-12, G + 5.0],
                                  [0.0, 0.0, 1e9], [1e-300, 0.0, G], [1e6, 1e6, 1e6]])
def test_assumption_1_guard_never_nan(mu_d):
    # c1 = u_t + g - mu_d3 -> 0 (straight down at >= g) and u_t -> 0 (free fall)
    for md in ([0.0, 0.0, 0.0], [1.0, -2.0, 3.0], [1e3, 1e3, 1e3]):
        da = att.desired_attitude(mu_d, md, md, G, max_tilt_rad=math.radians(60.0))
        for v in da[:10]:
            assert np.all(np.isfinite(v))
        assert da.u_t >= att.FZ_MIN_M_S2
        assert abs(np.linalg.norm(da.q_d) - 1) < 1e-12
        if mu_d[2] > G - att.FZ_MIN_M_S2:
            assert da.fz_guard


def test_thesis_form_is_singular_where_the_guard_acts():
    # (C.5) as printed divides by zero at c1 = 0: the guard is needed, not decorative
    with np.errstate(all="ignore"):
        q = att.q_d_thesis(np.array([0.0, 0.0, 2 * G]), G)
    assert not np.all(np.isfinite(q))


def test_nonfinite_input_gives_level_and_flag():
    da = att.desired_attitude([math.nan, 0.0, 0.0], g=G)
    assert da.invalid_input and np.allclose(da.q_d, [1, 0, 0, 0]) and da.u_t == G
    da = att.desired_attitude([0.0, 0.0, 0.0], [math.inf, 0, 0], g=G)
    assert da.invalid_input


finite = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False)


@settings(max_examples=300, deadline=None)
@given(st.lists(finite, min_size=9, max_size=9), st.floats(1.0, 89.0),
       st.one_of(st.none(), st.floats(0.0, 1e4)), st.floats(-10, 10), st.booleans())
def test_outputs_always_finite(v, tilt_deg, ug, yaw, use_yaw):
    da = att.desired_attitude(v[0:3], v[3:6], v[6:9], G, ug, yaw, 0.5, 0.1, use_yaw, math.radians(tilt_deg))
    for x in da[:10]:
        assert np.all(np.isfinite(x))
