"""The four-step law integrated with the plant (4.1)-(4.4) by RK4 in one compiled loop.

Continuous time as the thesis's Matlab ODE runs it: the law (and its adaptive laws (4.63),
(4.67)) is evaluated at every RK4 stage and theta is integrated with the plant. The loop is
stiff with the 4.2.1 gains (steps of 1e-5 s to 2e-6 s), which the record-level simulator of
closed_loop.py cannot afford step by step in Python; this loop serves the tests of 4.2.1 and
4.4 (convergence, boundedness (4.82), the inertia jump). The reference is the 9th-order
smooth step of sitl_ctl.control.reference; the plant's inertia may jump once (section 4.4).
"""
from __future__ import annotations

import math

import numpy as np

from sitl_ctl._jit import jit
from sitl_ctl.control.common import Inputs
from sitl_ctl.control.four_step import FourStepMemory, FourStepOutput, four_step_law
from sitl_ctl.control.reference import _step_kernel
from sitl_ctl.model.dynamics import derivative as _plant_derivative

__all__ = ["CL_COLS", "closed_loop_rk4", "simulate_four_step_rk4"]

CL_COLS = ("t_s", "p_x", "p_y", "p_z", "e1_norm", "q_e_norm", "omega_e_norm", "I_hat_x", "I_hat_y",
           "I_hat_z", "rho_hat_norm", "V4", "tau_max", "thrust_n", "tilt_deg", "omega_norm")


@jit
def _sumsq(a, b, c):
    """a^2 + b^2 + c^2 summed left to right from 0, as np.sum of the squares does."""
    s = 0.0
    s += a ** 2
    s += b ** 2
    s += c ** 2
    return s


@jit
def closed_loop_rk4(x0, theta0, t0, t_end, h, Params, I_before, I_after, t_jump, ref_p0, ref_dp, ref_t0, ref_T,
                    log_every):
    """Integrate plant + four-step law (+ theta) with RK4 at step h, the law evaluated at every
    stage (continuous time, as the thesis's Matlab ODE runs). Reference: the 9th-order smooth
    step of sitl_ctl.control.reference (ref_dp = 0: hover at ref_p0). The true inertia is
    I_before until t_jump, I_after from then on (section 4.4); the law is not told.
    ``Params`` is the controller's FourStepParams array (1,) (thrust commanded, thesis yaw,
    exact derivatives). Returns (log (n, len(CL_COLS)), x, theta, ok): ok False if anything
    went non-finite."""
    P = Params[0]
    mass, g, lo, hi = P.mass, P.g, P.lo, P.hi
    n = int(round((t_end - t0) / h))
    n_log = n // log_every + 1
    log = np.full((n_log, 16), np.nan)
    x = x0.copy()
    th = theta0.copy()
    nx = 13
    z = np.empty(nx + 30)
    z[:nx] = x
    z[nx:] = th
    # A record (``a[0]``) points into its array and does not keep it alive: numba frees an
    # array after its last use, so fields are always read as ``a[0].field``.
    mem = np.zeros(1, dtype=FourStepMemory)  # exact derivatives: the filters stay at zero
    zero3 = np.zeros(3)
    ok = True
    li = 0
    t = t0
    ks = np.empty((4, nx + 30))
    for k in range(n + 1):
        for stage in range(4):
            if k == n and stage > 0:
                break
            if stage == 0:
                ts, zs = t, z.copy()
            elif stage == 1:
                ts, zs = t + 0.5 * h, z + 0.5 * h * ks[0]
            elif stage == 2:
                ts, zs = t + 0.5 * h, z + 0.5 * h * ks[1]
            else:
                ts, zs = t + h, z + h * ks[2]
            r = _step_kernel(ts, ref_t0, ref_T, ref_p0, ref_dp, 0.0, 0.0)
            p = zs[0:3].copy()
            v = zs[3:6].copy()
            qn = zs[6:10].copy()
            nq = math.sqrt(qn[0] ** 2 + qn[1] ** 2 + qn[2] ** 2 + qn[3] ** 2)
            qn = qn / nq
            w = zs[10:13].copy()
            thz = zs[nx:].copy()
            for i in range(30):
                thz[i] = min(max(thz[i], lo[i]), hi[i])
            p_d, v_d, a_d = r[0, 0:3].copy(), r[1, 0:3].copy(), r[2, 0:3].copy()
            j_d, s_d = r[3, 0:3].copy(), r[4, 0:3].copy()
            inp = Inputs(ts, p, v, qn, w, p_d, v_d, a_d, j_d, s_d, 0.0, 0.0, 0.0, math.nan)
            rec = np.zeros(1, dtype=FourStepOutput)
            four_step_law(rec[0], inp, thz, P, mem[0].ext)
            Itrue = I_before if ts < t_jump else I_after
            tau = np.empty(3)
            for i in range(3):
                tau[i] = rec[0].torque_nm[i]
            xd = _plant_derivative(zs[:nx], rec[0].thrust_n, tau, mass, g, Itrue, 0.0, zero3)
            ks[stage, :nx] = xd
            for i in range(30):
                ks[stage, nx + i] = rec[0].theta_dot[i]
            if stage == 0 and k % log_every == 0:
                log[li, 0] = t
                log[li, 1:4] = p
                log[li, 4] = math.sqrt(_sumsq(rec[0].e1[0], rec[0].e1[1], rec[0].e1[2]))
                log[li, 5] = math.sqrt(_sumsq(rec[0].q_e[1], rec[0].q_e[2], rec[0].q_e[3]))
                log[li, 6] = math.sqrt(_sumsq(rec[0].omega_e[0], rec[0].omega_e[1], rec[0].omega_e[2]))
                log[li, 7:10] = thz[27:30]
                log[li, 10] = math.sqrt(np.sum(thz[0:27] ** 2))
                log[li, 11] = rec[0].V4
                log[li, 12] = max(abs(tau[0]), abs(tau[1]), abs(tau[2]))
                log[li, 13] = rec[0].thrust_n
                log[li, 14] = math.degrees(math.acos(min(1.0, max(-1.0, 1.0 - 2.0 * (qn[1] ** 2 + qn[2] ** 2)))))
                log[li, 15] = math.sqrt(np.sum(w ** 2))
                li += 1
        if k == n:
            break
        z = z + (h / 6.0) * (ks[0] + 2.0 * ks[1] + 2.0 * ks[2] + ks[3])
        nq = math.sqrt(z[6] ** 2 + z[7] ** 2 + z[8] ** 2 + z[9] ** 2)
        for i in range(4):
            z[6 + i] /= nq
        for i in range(30):
            z[nx + i] = min(max(z[nx + i], lo[i]), hi[i])
        t = t0 + (k + 1) * h
        if not np.all(np.isfinite(z)) or np.max(np.abs(z[0:6])) > 1e4:
            ok = False
            break
    return log[:li], z[:nx].copy(), z[nx:].copy(), ok


def simulate_four_step_rk4(ctl, x0, t_end_s: float, h_s: float, log_every: int = 100, step_from=None,
                           step_to=None, step_t0_s: float = 0.5, step_duration_s: float = 1.0,
                           inertia_after=None, t_jump_s: float = math.inf):
    """``closed_loop_rk4`` for a FourStepController (thrust commanded, thesis yaw, exact
    derivatives), from its current theta. Returns (dict of logged columns, x_end, theta_end, ok)."""
    v = ctl.vehicle
    p0 = np.array(step_from if step_from is not None else np.asarray(x0)[0:3], dtype=float)
    dp = np.zeros(3) if step_to is None else np.asarray(step_to, dtype=float) - p0
    I_before = v.inertia.copy()
    I_after = I_before if inertia_after is None else np.asarray(inertia_after, dtype=float)
    P = ctl._P.copy()
    P["use_yaw"], P["exact"] = False, True
    log, x, th, ok = closed_loop_rk4(np.asarray(x0, dtype=float), ctl.theta.copy(), 0.0, float(t_end_s), float(h_s),
                                     P, I_before, I_after, float(t_jump_s), p0, dp, float(step_t0_s),
                                     float(step_duration_s), int(log_every))
    return {name: log[:, i] for i, name in enumerate(CL_COLS)}, x, th, ok
