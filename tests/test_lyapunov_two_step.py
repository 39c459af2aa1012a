"""The thesis's proof as a test: V = V2 + V6 ((4.97), (4.110)) never increases, (4.124).

The two-step law runs on the ideal model (4.1)-(4.4), written out here independently of
sitl_ctl.model, with the true inertia and delta unknown to it (I^ starts at the nominal
inertia, the plant's differs by up to +-30 %). Plant and theta are integrated together in
continuous time (RK4, the controller evaluated at every stage), and V(t_k+1) - V(t_k) must
stay at the integrator's error level at every step.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from sitl_ctl._jit import jit
from sitl_ctl.control import two_step as ts
from sitl_ctl.control.registry import ControllerOptions, build_controller
from sitl_ctl.model.params import load_vehicle

VEH = load_vehicle()
M, G = VEH.mass_kg, VEH.g_m_s2


def circle_ref(t, R=0.5, w=1.0, z=-1.0):
    """P_d = (R cos wt, R sin wt, z) and its derivatives 1..4 in closed form (R = 0: hover)."""
    out = np.zeros((5, 3))
    _ref_into(t, R, w, z, out)
    return out[0], out[1], out[2], out[3], out[4]


def hover_ref(t):
    return circle_ref(t, 0.0)


@jit
def _ref_into(t, R, w, z, out):
    c, s = math.cos(w * t), math.sin(w * t)
    out[0, 0], out[0, 1], out[0, 2] = R * c, R * s, z
    out[1, 0], out[1, 1], out[1, 2] = -R * w * s, R * w * c, 0.0
    out[2, 0], out[2, 1], out[2, 2] = -R * w * w * c, -R * w * w * s, 0.0
    out[3, 0], out[3, 1], out[3, 2] = R * w ** 3 * s, -R * w ** 3 * c, 0.0
    out[4, 0], out[4, 1], out[4, 2] = R * w ** 4 * c, R * w ** 4 * s, 0.0


@jit
def _stage(t, z, inertia, force, P, R, w, zz, mem, refbuf, zd):
    """d/dt [x, theta] with the law evaluated here; returns the kernel's output (1,).
    ``force``: a constant force disturbance per unit mass (m/s^2, NED) on the plant."""
    _ref_into(t, R, w, zz, refbuf)
    x = z[:13]
    th = z[13:]
    out = ts.two_step_kernel(t, x[0:3], x[3:6], x[6:10], x[10:13], refbuf[0], refbuf[1], refbuf[2],
                             refbuf[3], refbuf[4], 0.0, 0.0, 0.0, math.nan, th, P, mem, 0.0)
    o = out[0]  # a record points into ``out``; ``out`` is returned, so it outlives ``o``
    thrust = o.thrust_n
    q0, q1, q2, q3 = x[6], x[7], x[8], x[9]
    w1, w2, w3 = x[10], x[11], x[12]
    b1 = 2 * (q1 * q3 + q0 * q2)
    b2 = 2 * (q2 * q3 - q0 * q1)
    b3 = 1 - 2 * (q1 * q1 + q2 * q2)
    ix, iy, iz = inertia[0], inertia[1], inertia[2]
    zd[0], zd[1], zd[2] = x[3], x[4], x[5]  # (4.1)
    zd[3] = -thrust / M * b1 + force[0]  # (4.2), plus F / m
    zd[4] = -thrust / M * b2 + force[1]
    zd[5] = G - thrust / M * b3 + force[2]
    zd[6] = -0.5 * (q1 * w1 + q2 * w2 + q3 * w3)  # (4.3)
    zd[7] = 0.5 * (q0 * w1 + q2 * w3 - q3 * w2)
    zd[8] = 0.5 * (q0 * w2 + q3 * w1 - q1 * w3)
    zd[9] = 0.5 * (q0 * w3 + q1 * w2 - q2 * w1)
    zd[10] = ((iy - iz) * w2 * w3 + o.torque_nm[0]) / ix  # (4.4)
    zd[11] = ((iz - ix) * w1 * w3 + o.torque_nm[1]) / iy
    zd[12] = ((ix - iy) * w1 * w2 + o.torque_nm[2]) / iz
    for i in range(z.size - 13):
        zd[13 + i] = o.theta_dot[i]
    return out


@jit
def _run(x0, theta0, inertia, force, dt, n, P, R, w, zz, law_sign):
    mem = np.zeros(1, dtype=ts.TwoStepMemory)
    refbuf = np.zeros((5, 3))
    z = np.concatenate((x0, theta0))
    nz = z.size
    k1, k2, k3, k4 = np.empty(nz), np.empty(nz), np.empty(nz), np.empty(nz)
    Vs = np.empty(n + 1)
    ihat = np.empty((n + 1, 3))
    dhat = np.zeros((n + 1, 3))
    flags = 0.0
    t = 0.0
    for k in range(n + 1):
        out = _stage(t, z, inertia, force, P, R, w, zz, mem, refbuf, k1)
        # fields read as out[0].x: a record does not keep its array alive
        flags = max(flags, out[0].tilt_limited, out[0].assumption1_guard, out[0].invalid_input)
        Vs[k] = (ts.lyapunov_kernel(out[0].e1, out[0].e2, out[0].q_e, out[0].omega_e, z[13:], P[0], inertia)
                 + ts.lyapunov_force_term(out[0].e1, out[0].e2, z[13:], P[0], force))
        ihat[k] = z[16:19]
        if nz > 19:
            dhat[k] = z[19:22]
        if k == n:
            break
        _stage(t + dt / 2, z + dt / 2 * k1, inertia, force, P, R, w, zz, mem, refbuf, k2)
        _stage(t + dt / 2, z + dt / 2 * k2, inertia, force, P, R, w, zz, mem, refbuf, k3)
        _stage(t + dt, z + dt * k3, inertia, force, P, R, w, zz, mem, refbuf, k4)
        for i in range(law_sign.size):  # law_sign = 1: the thesis's laws; a mutation otherwise
            k1[13 + i] *= law_sign[i]
            k2[13 + i] *= law_sign[i]
            k3[13 + i] *= law_sign[i]
            k4[13 + i] *= law_sign[i]
        z = z + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        qn = math.sqrt(z[6] ** 2 + z[7] ** 2 + z[8] ** 2 + z[9] ** 2)
        for i in range(6, 10):
            z[i] /= qn
        t += dt
    return Vs, ihat, flags, dhat


def run_with_force(ctrl, x0, theta0, inertia, force, dt, n, ref=circle_ref, law_sign=None):
    """RK4 on z = [x, theta] with the law at every stage, the plant pushed by the constant
    ``force`` (F / m, m/s^2); V (with the extension's term), I^, flags and d^ at each step."""
    R, w = (0.0, 1.0) if ref is hover_ref else (0.5, 1.0)
    P = ctrl._P.copy()  # the thesis form: thrust commanded, q_d3 = 0, exact derivatives, adapting
    P["use_yaw"], P["exact"], P["adapt"] = False, True, True
    theta0 = np.asarray(theta0, float)
    signs = np.ones(theta0.size) if law_sign is None else np.asarray(law_sign, float)
    return _run(np.asarray(x0, float), theta0, np.asarray(inertia, float), np.asarray(force, float),
                dt, n, P, R, w, -1.0, signs)


def run(ctrl, x0, theta0, inertia, dt, n, ref=circle_ref, law_sign=(1.0,) * 6):
    """RK4 on z = [x, theta] with the law at every stage; V and I^ at each step, flags."""
    Vs, ihat, flags, _ = run_with_force(ctrl, x0, theta0, inertia, np.zeros(3), dt, n, ref, law_sign)
    return Vs, ihat, flags


def initial(rng, perr, ref=circle_ref, att_err=0.01):
    """A random position error of size perr, a small velocity, attitude and rate error.

    With eps3 = 0.001, h(e2) saturates already at a few cm/s of velocity error, and the
    attitude error the law then asks for makes Kq q_e and the I^ laws very fast (stiff):
    initial velocity errors are kept at perr / 25.
    """
    p, v, _, _, _ = ref(0.0)
    x0 = np.zeros(13)
    d = rng.normal(size=3)
    x0[0:3] = p - d / np.linalg.norm(d) * perr
    x0[3:6] = v - rng.normal(size=3) * perr / 25
    ang = rng.normal(size=3) * att_err
    x0[6:10] = np.concatenate([[math.cos(np.linalg.norm(ang) / 2)],
                               ang / np.linalg.norm(ang) * math.sin(np.linalg.norm(ang) / 2)])
    x0[10:13] = rng.normal(size=3) * 0.05
    return x0


@pytest.mark.parametrize("seed", [0] + [pytest.param(s, marks=pytest.mark.slow) for s in (1, 2, 3)])
def test_V_nonincreasing_thesis_sim_gains(seed):
    """4.3.2 gains, set-point, 5 cm position error, RK4 at 2e-5 s over 0.3 s."""
    rng = np.random.default_rng(seed)
    ctrl = build_controller("two-step", VEH, "thesis-2step-sim", ControllerOptions(max_tilt_deg=89.0))
    inertia = VEH.inertia * (1 + rng.uniform(-0.3, 0.3, size=3))  # unknown to the law
    x0 = initial(rng, 0.05, hover_ref, att_err=0.002)
    Vs, ihat, flags = run(ctrl, x0, ctrl.theta0, inertia, 2e-5, 15000, hover_ref)
    assert flags == 0.0  # no limit or guard acted: the law is exactly (4.83)-(4.122)
    assert np.all(np.isfinite(Vs))
    dV = np.diff(Vs)
    assert dV.max() <= 1e-10 * Vs[0], f"V increased by {dV.max():.3e} (V0 = {Vs[0]:.3e})"
    assert Vs[-1] < 0.1 * Vs[0]


@pytest.mark.slow
@pytest.mark.parametrize("seed", [4, 5])
def test_V_nonincreasing_thesis_flight_gains(seed):
    """4.3.3 gains on a circle (R = 0.5 m, 1 rad/s), 0.3 m error, RK4 at 1e-4 s over 2 s."""
    rng = np.random.default_rng(seed)
    ctrl = build_controller("two-step", VEH, "thesis-2step-flight", ControllerOptions(max_tilt_deg=89.0))
    inertia = VEH.inertia * (1 + rng.uniform(-0.3, 0.3, size=3))
    x0 = initial(rng, 0.3, circle_ref, att_err=0.02)
    Vs, ihat, flags = run(ctrl, x0, ctrl.theta0, inertia, 1e-4, 20000, circle_ref)
    assert flags == 0.0
    assert np.all(np.isfinite(Vs))
    dV = np.diff(Vs)
    assert dV.max() <= 1e-10 * Vs[0], f"V increased by {dV.max():.3e} (V0 = {Vs[0]:.3e})"
    assert Vs[-1] < Vs[0]


@pytest.mark.parametrize("law_sign", [(1, 1, 1, -1, -1, -1), (-1, -1, -1, 1, 1, 1), (0,) * 6])
def test_a_wrong_adaptive_law_is_caught(law_sign):
    """Control for the tests above: they can fail. With the sign of (4.119) or (4.115)
    flipped, or theta frozen (--no-adapt), the V6 terms of (4.112)/(4.118) no longer cancel
    and V = V2 + V6 increases somewhere along the same kind of run."""
    rng = np.random.default_rng(3)
    ctrl = build_controller("two-step", VEH, "thesis-2step-flight", ControllerOptions(max_tilt_deg=89.0))
    inertia = VEH.inertia * np.array([1.3, 0.7, 1.3])
    x0 = initial(rng, 0.3, circle_ref, att_err=0.02)
    x0[10:13] = [2.0, -2.0, 1.0]  # spinning, so that the delta terms matter too
    Vs, _, flags = run(ctrl, x0, ctrl.theta0, inertia, 1e-4, 20000, circle_ref, law_sign=law_sign)
    fin = Vs[np.isfinite(Vs)]
    assert np.diff(fin).max() > 1e-10 * Vs[0]  # (a run that blows up increases V too)


def test_I_hat_becomes_a_gain_with_the_published_sim_gains():
    """Measured: I^_x, I^_y settle at many times the true inertia.

    Not a property to be proud of, but a fact the users must know (I^ is an adaptive gain here,
    not an inertia estimate); this pins the number the report quotes.
    """
    rng = np.random.default_rng(0)
    ctrl = build_controller("two-step", VEH, "thesis-2step-sim", ControllerOptions(max_tilt_deg=89.0))
    inertia = VEH.inertia * (1 + rng.uniform(-0.3, 0.3, size=3))
    x0 = initial(rng, 0.05, hover_ref, att_err=0.002)
    _, ihat, _ = run(ctrl, x0, ctrl.theta0, inertia, 2e-5, 15000, hover_ref)
    ratio = ihat[-1] / inertia
    assert np.all(ratio[:2] > 10.0)


# ---------------------------------------------------------------------------------------
# The force-disturbance extension (docs/force-disturbance.md): V_F = V2 + V6 + (F.10)
# ---------------------------------------------------------------------------------------

FORCE = np.array([0.6, -0.4, 0.2])  # F / m, m/s^2 NED: about 0.3 N on the QAV250, unknown to the law


def _force_ctrl(**over):
    return build_controller("two-step", VEH, "2step-sampled+force", ControllerOptions(max_tilt_deg=89.0),
                            overrides=over)


def test_force_preset_is_2step_sampled_plus_the_extension():
    """The new preset changes nothing of 2step-sampled but adds the extension's keys."""
    from sitl_ctl.control.registry import load_preset

    _, base, _ = load_preset("2step-sampled")
    _, force, desc = load_preset("2step-sampled+force")
    assert {k: v for k, v in force.items() if k in base} == base
    assert set(force) - set(base) == {"gamma_d", "kappa_d", "d_max"} and "extension" in desc
    assert not build_controller("two-step", VEH, "2step-sampled").gains.force
    assert build_controller("two-step", VEH, "2step-sampled").n_theta == 6


@pytest.mark.parametrize("ref", [hover_ref, circle_ref])
def test_force_estimate_converges_and_removes_the_offset(ref):
    """Continuous time, the law as implemented (derivatives along V' = mu + d^): from a 0.3 m
    error under a constant force, d^ -> d and e1 -> 0; V_F ends far below its start.

    V_F is not exactly non-increasing here: the law's derivative chain uses d^ for the unknown
    d, which leaves the term d~^T rho of (F.12) in V_F'. Measured: the largest one-step rise is
    2e-4 V_F(0) (hover) and 4e-5 V_F(0) (circle), all in the first seconds while d~ is large;
    the bound below is 10x that."""
    rng = np.random.default_rng(0)
    ctrl = _force_ctrl()
    inertia = VEH.inertia * (1 + rng.uniform(-0.3, 0.3, size=3))
    x0 = initial(rng, 0.3, ref, att_err=0.01)
    Vs, _, flags, dhat = run_with_force(ctrl, x0, ctrl.theta0, inertia, FORCE, 1e-3, 20000, ref)
    assert flags == 0.0 and np.all(np.isfinite(Vs))
    np.testing.assert_allclose(dhat[-1], FORCE, atol=2e-3)
    assert np.max(np.diff(Vs)) < 2e-3 * Vs[0]
    assert Vs[-1] < 0.35 * Vs[0]  # what is left is V6's (I - I^)^2 terms: I^ is a gain here


def test_without_the_cross_term_d_hat_need_not_converge():
    """kappa_d = 0: V_F' is only -e2^T K2 h(e2) (F.7) and every (e1, d~) with
    k1 eps2 h(e1) = -Gamma_e2 d~ is an equilibrium: d^ stops short of d, an offset stays."""
    rng = np.random.default_rng(0)
    ctrl = _force_ctrl(kappa_d=0.0)
    inertia = VEH.inertia * (1 + rng.uniform(-0.3, 0.3, size=3))
    x0 = initial(rng, 0.3, hover_ref, att_err=0.01)
    _, _, flags, dhat = run_with_force(ctrl, x0, ctrl.theta0, inertia, FORCE, 1e-3, 20000, hover_ref)
    assert flags == 0.0
    assert np.max(np.abs(dhat[-1] - FORCE)) > 0.1


def test_a_wrong_force_law_is_caught():
    """Control: with the sign of (F.9) flipped the estimate runs away and V_F grows."""
    rng = np.random.default_rng(0)
    ctrl = _force_ctrl()
    inertia = VEH.inertia * (1 + rng.uniform(-0.3, 0.3, size=3))
    x0 = initial(rng, 0.3, hover_ref, att_err=0.01)
    Vs, _, _, dhat = run_with_force(ctrl, x0, ctrl.theta0, inertia, FORCE, 1e-3, 5000, hover_ref,
                                    law_sign=[1.0] * 6 + [-1.0] * 3)
    fin = Vs[np.isfinite(Vs)]
    assert fin.max() > 10 * Vs[0] or fin.size < Vs.size


def _oracle_rhs(ctrl, t, z, inertia, force, ref):
    """d/dt [x, theta] with the numpy reference law differentiating along the true flow."""
    from sitl_ctl.records import ReferenceSample, VehicleState

    p, v, w = z[0:3], z[3:6], z[10:13]
    q = z[6:10] / np.linalg.norm(z[6:10])
    pd, vd, ad, jd, sd = ref(t)
    r = ts.reference_law(ctrl.gains, M, G, VehicleState(t, p, v, q, w),
                         ReferenceSample(t, pd, vd, ad, jd, sd, 0.0, 0.0, 0.0), z[13:], true_force=force)
    zd = np.empty_like(z)
    zd[0:3] = v
    zd[3:6] = np.array([0.0, 0.0, G]) - r["thrust_n"] / M * ts._R_ref(q).T @ np.array([0.0, 0.0, 1.0]) + force
    zd[6] = -0.5 * q[1:] @ w
    zd[7:10] = 0.5 * (q[0] * w + np.cross(q[1:], w))
    ix, iy, iz = inertia
    zd[10:13] = (np.array([(iy - iz) * w[1] * w[2], (iz - ix) * w[0] * w[2], (ix - iy) * w[0] * w[1]])
                 + r["tau"]) / inertia
    zd[13:] = r["theta_dot"]
    P = ctrl._P[0]
    V = (ts.lyapunov_kernel(r["e1"], r["e2"], r["q_e"], r["omega_e"], z[13:], P, inertia)
         + ts.lyapunov_force_term(r["e1"], r["e2"], z[13:], P, force))
    return zd, V


@pytest.mark.slow
@pytest.mark.parametrize("ref", [hover_ref, circle_ref])
def test_V_F_nonincreasing_with_the_derivatives_of_the_proof(ref):
    """(F.11): with omega_d and omega_alpha' the time derivatives along the true flow (what
    (4.102) and (4.122) assume; an oracle here, by complex step on the numpy reference law),
    V_F = V2 + V6 + (F.10) does not increase under a constant force: the d~ terms cancel.
    Measured: no rise above 1e-10 V_F(0) at any of the 1500 RK4 steps."""
    rng = np.random.default_rng(0)
    ctrl = _force_ctrl()
    inertia = VEH.inertia * (1 + rng.uniform(-0.3, 0.3, size=3))
    x0 = initial(rng, 0.3, ref, att_err=0.01)
    z = np.concatenate([x0, ctrl.theta0])
    dt, Vs = 1e-3, []
    for k in range(1500):
        t = k * dt
        k1, V = _oracle_rhs(ctrl, t, z, inertia, FORCE, ref)
        Vs.append(V)
        k2, _ = _oracle_rhs(ctrl, t + dt / 2, z + dt / 2 * k1, inertia, FORCE, ref)
        k3, _ = _oracle_rhs(ctrl, t + dt / 2, z + dt / 2 * k2, inertia, FORCE, ref)
        k4, _ = _oracle_rhs(ctrl, t + dt, z + dt * k3, inertia, FORCE, ref)
        z = z + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        z[6:10] /= np.linalg.norm(z[6:10])
    Vs = np.array(Vs)
    assert np.all(np.isfinite(Vs))
    assert np.diff(Vs).max() <= 1e-10 * Vs[0], f"V_F rose by {np.diff(Vs).max():.3e} (V0 = {Vs[0]:.3e})"
    assert Vs[-1] < 0.6 * Vs[0]
    assert np.linalg.norm(z[19:22] - FORCE) < 0.5 * np.linalg.norm(FORCE)  # d^ on its way to d
