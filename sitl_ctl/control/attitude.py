"""Desired attitude and its rates from the virtual acceleration (thesis App. A, C, D, E, F).

What is here, by thesis number:

- ``h``, ``h_jacobian``, ``h_hessian``, ``h_jet``: the saturation h(x, eps1, eps2) = Delta x
  with Delta = (eps1 + eps2 x^T x)^(-1/2), (4.85)-(4.86), its Jacobian and second derivative
  (App. F), and its value/first/second time derivative along a path x(t).
- ``thrust_accel``: u_t = T/m = ||mu_d - g e3||, (D.2)-(D.3).
- ``q_d_thesis``: Q_d from mu_d with q_d3 = 0, (C.5)/(D.5) as printed (reference form).
- ``M_matrix``: M(mu_d) of (D.14), so that omega_d = M(mu_d) mu_d' (4.102).
- ``kbar``, ``kbar_dot``, ``W_matrix``, ``W_dot``: k-bar of (A.19), its derivative (4.130),
  W = (2 T/m k-bar)^T of (A.22) and W' of (4.129); mu_d - mu = W^T q_e (A.23).
- ``desired_attitude``/``desired_attitude_kernel``: the fast path used by the controllers. It
  propagates value, first and second time derivative ("jets") through every stage:
  f = g e3 - mu_d (the specific thrust the attitude must produce), the Assumption-1 guard
  and the max-tilt limit, the optional yaw set-point, the unit thrust axis b3 = f/|f|, the
  tilt quaternion, and returns Q_d, Q_d', Q_d'', omega_d = vec(2 Q_d^-1 ⊙ Q_d') (D.1),
  omega_d' = vec(2 Q_d^-1 ⊙ Q_d''), u_t and its derivatives. With no yaw, no active limit and
  thrust commanded it is exactly (C.5) and (D.14) (tested).

Why omega_d' = vec(2 Q_d^-1 ⊙ Q_d''): differentiating (D.1),
    d/dt (2 Q_d^-1 ⊙ Q_d') = 2 (Q_d^-1)' ⊙ Q_d' + 2 Q_d^-1 ⊙ Q_d'',
and (Q_d^-1)' = -Q_d^-1 ⊙ Q_d' ⊙ Q_d^-1, so the first term is
    -2 (Q_d^-1 ⊙ Q_d') ⊙ (Q_d^-1 ⊙ Q_d') = -2 (1/2 [0, w]) ⊙ (1/2 [0, w])
                                         = -1/2 [-w.w, w x w] = [|w|^2 / 2, 0],
whose vector part is zero (w x w = 0). Only the second term reaches omega_d'.

Choices where the thesis is silent or singular (docs/thesis-notes.md):

- Assumption 1 guard. (C.5) divides by q_d0 = sqrt(c1 / (2 u_t)), c1 = u_t + g - mu_d3 (D.10),
  which vanishes when the commanded acceleration points straight down at g or more, and by
  u_t, which vanishes at mu_d = g e3. Here the vertical component of f is floored at
  ``FZ_MIN_M_S2`` (a commanded downward acceleration is capped at g - FZ_MIN_M_S2) and the
  tilt of f is limited to ``max_tilt``< 90 deg by shrinking the horizontal part of f
  (vertical kept, as ArduPilot keeps altitude first). Then u_t >= FZ_MIN_M_S2 and
  c1 >= 2 FZ_MIN_M_S2: never a division by zero. When a limit is active, Q_d and T realise
  mu_d_eff = g e3 - f_limited instead of mu_d; the kernel returns mu_d_eff and a flag.
- Yaw set-point (extension). App. C sets q_d3 = 0 (heading free). With ``use_yaw`` the
  desired attitude is Q_d = Q_z(psi_d) ⊙ Q_tilt, with Q_tilt built from f expressed in the
  yaw-rotated frame, so the thrust axis is unchanged and the heading (of the tilt/twist
  decomposition) is psi_d. ``use_yaw`` False is the thesis form and the default.
- Thrust from outside (the pilot's throttle in the flights, u_t = T/m given): only the
  horizontal part of mu_d shapes Q_d. The horizontal specific force is set to -mu_d's
  horizontal part, limited to u_t sin(max_tilt), and the vertical part is what is left:
  f_z = sqrt(u_t^2 - |f_h|^2). The throttle's own derivatives are unknown and taken as zero.
  A throttle below ``UT_MIN_M_S2`` gives the level attitude.
- Non-finite input: level Q_d, zero rates, u_t = g (hover), and the ``invalid_input`` flag.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from sitl_ctl import _jit
from sitl_ctl._jit import jit

__all__ = [
    "FZ_MIN_M_S2",
    "UT_MIN_M_S2",
    "h",
    "h_jacobian",
    "h_hessian",
    "h_jet",
    "thrust_accel",
    "q_d_thesis",
    "M_matrix",
    "omega_d_thesis",
    "kbar",
    "kbar_dot",
    "W_matrix",
    "W_dot",
    "DesiredAttitude",
    "desired_attitude",
    "desired_attitude_kernel",
]

# Assumption-1 guard: f_z = g - mu_d3 is kept >= this (m/s^2); see the module docstring.
FZ_MIN_M_S2 = 0.5
# Thrust from outside: a throttle giving less specific thrust than this flies level.
UT_MIN_M_S2 = 0.1


# ---------------------------------------------------------------------------------------
# h of (4.85)-(4.86) and its derivatives (App. F)
# ---------------------------------------------------------------------------------------


@jit
def h(x, eps1, eps2):
    """h(x, eps1, eps2) = Delta x, Delta = (eps1 + eps2 x^T x)^(-1/2), (4.85)-(4.86)."""
    d = 1.0 / math.sqrt(eps1 + eps2 * (x[0] * x[0] + x[1] * x[1] + x[2] * x[2]))
    out = np.empty(3)
    out[0] = d * x[0]
    out[1] = d * x[1]
    out[2] = d * x[2]
    return out


@jit
def h_jacobian(x, eps1, eps2):
    """dh/dx (App. F): dh_i/dx_j = Delta delta_ij - eps2 Delta^3 x_i x_j."""
    d = 1.0 / math.sqrt(eps1 + eps2 * (x[0] * x[0] + x[1] * x[1] + x[2] * x[2]))
    d3 = eps2 * d * d * d
    J = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            J[i, j] = -d3 * x[i] * x[j]
        J[i, i] += d
    return J


@jit
def h_hessian(x, eps1, eps2):
    """d2h_i/(dx_j dx_k) (App. F), a (3, 3, 3) array [i, j, k]:
    -eps2 Delta^3 (delta_ij x_k + delta_ik x_j + delta_jk x_i) + 3 eps2^2 Delta^5 x_i x_j x_k.
    """
    d = 1.0 / math.sqrt(eps1 + eps2 * (x[0] * x[0] + x[1] * x[1] + x[2] * x[2]))
    a = eps2 * d * d * d
    b = 3.0 * eps2 * eps2 * d * d * d * d * d
    H = np.empty((3, 3, 3))
    for i in range(3):
        for j in range(3):
            for k in range(3):
                v = b * x[i] * x[j] * x[k]
                if i == j:
                    v -= a * x[k]
                if i == k:
                    v -= a * x[j]
                if j == k:
                    v -= a * x[i]
                H[i, j, k] = v
    return H


@jit
def h_jet(x, xd, xdd, eps1, eps2):
    """h(x(t)) and its first two time derivatives, given x, x', x''.

    h'  = J x' = Delta x' - eps2 Delta^3 (x.x') x                                 (4.131)
    h'' = J x'' + d2h[x', x'] with
    d2h[v, v] = -eps2 Delta^3 (2 (x.v) v + (v.v) x) + 3 eps2^2 Delta^5 (x.v)^2 x    (4.133)
    Returns a (3, 3) array: rows h, h', h''.
    """
    x0, x1, x2 = x[0], x[1], x[2]  # each element read once (an interpreted read is costly)
    v0, v1, v2 = xd[0], xd[1], xd[2]
    s = eps1 + eps2 * (x0 * x0 + x1 * x1 + x2 * x2)
    d = 1.0 / math.sqrt(s)
    a = eps2 * d * d * d
    b = 3.0 * eps2 * eps2 * d * d * d * d * d
    xv = x0 * v0 + x1 * v1 + x2 * v2
    xa = x0 * xdd[0] + x1 * xdd[1] + x2 * xdd[2]
    vv = v0 * v0 + v1 * v1 + v2 * v2
    out = np.empty((3, 3))
    for i in range(3):
        xi, vi = x[i], xd[i]
        out[0, i] = d * xi
        out[1, i] = d * vi - a * xv * xi
        out[2, i] = (d * xdd[i] - a * xa * xi
                     - a * (2.0 * xv * vi + vv * xi) + b * xv * xv * xi)
    return out


# ---------------------------------------------------------------------------------------
# Thesis forms, as printed (readable references; App. C, D, A)
# ---------------------------------------------------------------------------------------


def thrust_accel(mu_d, g):
    """u_t = T/m = ||mu_d - g e3||, (D.2)-(D.3)."""
    return float(np.sqrt(mu_d[0] ** 2 + mu_d[1] ** 2 + (mu_d[2] - g) ** 2))


def q_d_thesis(mu_d, g):
    """Q_d from mu_d with q_d3 = 0, (C.5) with T/m = u_t (D.5). No guard: reference only."""
    u_t = np.sqrt(mu_d[0] ** 2 + mu_d[1] ** 2 + (mu_d[2] - g) ** 2)
    q0 = np.sqrt(0.5 * (1.0 - (mu_d[2] - g) / u_t))
    return np.array([q0, mu_d[1] / q0 / (2.0 * u_t), -mu_d[0] / q0 / (2.0 * u_t), 0.0 * q0])


def M_matrix(mu_d, g):
    """M(mu_d) of (D.14), omega_d = M(mu_d) mu_d' (4.102). Works on complex input too."""
    m1, m2, m3 = mu_d[0], mu_d[1], mu_d[2]
    u_t = np.sqrt(m1 * m1 + m2 * m2 + (m3 - g) ** 2)  # (D.3)
    c1 = u_t + g - m3  # (D.10)
    return np.array([
        [-m1 * m2, -m2 * m2 + u_t * c1, m2 * c1],
        [m1 * m1 - u_t * c1, m1 * m2, -m1 * c1],
        [m2 * u_t, -m1 * u_t, 0.0 * u_t],
    ]) / (u_t * u_t * c1)


def omega_d_thesis(mu_d, mu_d_dot, g):
    """omega_d = M(mu_d) mu_d', (4.102)/(D.14)."""
    return M_matrix(mu_d, g) @ mu_d_dot


@jit
def kbar(q, qe):
    """k-bar of (A.19): r-bar = k-bar q_e (A.18), with Q the attitude and Q_e = Q_d^-1 ⊙ Q."""
    q0, q1, q2, q3 = q[0], q[1], q[2], q[3]
    e0, e1, e2 = qe[0], qe[1], qe[2]
    K = np.empty((3, 3))
    K[0, 0] = 2.0 * ((q0 * q2 + q1 * q3) * e1 + (q0 * q3 - q1 * q2) * e0)
    K[0, 1] = 2.0 * (q0 * q2 + q1 * q3) * e2 + (1.0 - 2.0 * q2 * q2 - 2.0 * q3 * q3) * e0
    K[0, 2] = (1.0 - 2.0 * q0 * q0 - 2.0 * q1 * q1) * e1 + 2.0 * (q0 * q3 - q1 * q2) * e2
    K[1, 0] = (1.0 - 2.0 * q0 * q0 - 2.0 * q2 * q2) * e0 + 2.0 * (q2 * q3 - q0 * q1) * e1
    K[1, 1] = 2.0 * ((-q0 * q1 + q2 * q3) * e2 + (q0 * q3 + q1 * q2) * e0)
    K[1, 2] = (1.0 - 2.0 * q0 * q0 - 2.0 * q2 * q2) * e2 + 2.0 * (-q0 * q3 - q1 * q2) * e1
    K[2, 0] = (1.0 - 2.0 * q1 * q1 - 2.0 * q2 * q2) * e1 + 2.0 * (-q0 * q1 - q2 * q3) * e0
    K[2, 1] = (1.0 - 2.0 * q1 * q1 - 2.0 * q2 * q2) * e2 + 2.0 * (q1 * q3 - q0 * q2) * e0
    K[2, 2] = 2.0 * ((-q1 * q3 + q0 * q2) * e1 + (-q2 * q3 - q0 * q1) * e2)
    return K


@jit
def kbar_dot(q, qd, qe, qed):
    """d(k-bar)/dt of (4.130), given Q, Q', Q_e, Q_e' (the product rule on each entry of (A.19))."""
    q0, q1, q2, q3 = q[0], q[1], q[2], q[3]
    d0, d1, d2, d3 = qd[0], qd[1], qd[2], qd[3]
    e0, e1, e2 = qe[0], qe[1], qe[2]
    f0, f1, f2 = qed[0], qed[1], qed[2]
    # The entries of (A.19) use these polynomials of Q; p_x' is its time derivative.
    a = q0 * q2 + q1 * q3
    ad = d0 * q2 + q0 * d2 + d1 * q3 + q1 * d3
    b = q0 * q3 - q1 * q2
    bd = d0 * q3 + q0 * d3 - d1 * q2 - q1 * d2
    c = 1.0 - 2.0 * q2 * q2 - 2.0 * q3 * q3
    cd = -4.0 * (q2 * d2 + q3 * d3)
    n01 = 1.0 - 2.0 * q0 * q0 - 2.0 * q1 * q1
    n01d = -4.0 * (q0 * d0 + q1 * d1)
    n02 = 1.0 - 2.0 * q0 * q0 - 2.0 * q2 * q2
    n02d = -4.0 * (q0 * d0 + q2 * d2)
    n12 = 1.0 - 2.0 * q1 * q1 - 2.0 * q2 * q2
    n12d = -4.0 * (q1 * d1 + q2 * d2)
    r = q2 * q3 - q0 * q1
    rd = d2 * q3 + q2 * d3 - d0 * q1 - q0 * d1
    s = q0 * q3 + q1 * q2
    sd = d0 * q3 + q0 * d3 + d1 * q2 + q1 * d2
    u = q1 * q3 - q0 * q2
    ud = d1 * q3 + q1 * d3 - d0 * q2 - q0 * d2
    v = q2 * q3 + q0 * q1
    vd = d2 * q3 + q2 * d3 + d0 * q1 + q0 * d1
    K = np.empty((3, 3))
    K[0, 0] = 2.0 * (ad * e1 + a * f1 + bd * e0 + b * f0)
    K[0, 1] = 2.0 * (ad * e2 + a * f2) + cd * e0 + c * f0
    K[0, 2] = n01d * e1 + n01 * f1 + 2.0 * (bd * e2 + b * f2)
    K[1, 0] = n02d * e0 + n02 * f0 + 2.0 * (rd * e1 + r * f1)
    K[1, 1] = 2.0 * (rd * e2 + r * f2 + sd * e0 + s * f0)
    K[1, 2] = n02d * e2 + n02 * f2 - 2.0 * (sd * e1 + s * f1)
    K[2, 0] = n12d * e1 + n12 * f1 - 2.0 * (vd * e0 + v * f0)
    K[2, 1] = n12d * e2 + n12 * f2 + 2.0 * (ud * e0 + u * f0)
    K[2, 2] = -2.0 * (ud * e1 + u * f1 + vd * e2 + v * f2)
    return K


@jit
def W_matrix(u_t, q, qe):
    """W = (2 (T/m) k-bar)^T, (A.22), with u_t = T/m."""
    return (2.0 * u_t * kbar(q, qe)).T.copy()


@jit
def W_dot(u_t, u_t_dot, q, qd, qe, qed):
    """W' = 2 (T'/m) k-bar^T + 2 (T/m) k-bar'^T, (4.129)."""
    return (2.0 * u_t_dot * kbar(q, qe) + 2.0 * u_t * kbar_dot(q, qd, qe, qed)).T.copy()


# ---------------------------------------------------------------------------------------
# Fast path: Q_d and its derivatives through guard, tilt limit and yaw (jets)
# ---------------------------------------------------------------------------------------

class DesiredAttitude(NamedTuple):
    """What ``desired_attitude_kernel`` returns (NED, body rates in the desired body frame)."""

    q_d: np.ndarray  # (4,) Q_d
    q_d_dot: np.ndarray  # (4,)
    q_d_ddot: np.ndarray  # (4,)
    omega_d: np.ndarray  # (3,) rad/s, (D.1)/(D.14)
    omega_d_dot: np.ndarray  # (3,) rad/s^2
    u_t: float  # T/m, m/s^2 (D.3); the given one when thrust comes from outside
    u_t_dot: float
    u_t_ddot: float
    mu_d_eff: np.ndarray  # (3,) the acceleration Q_d and T realise (= mu_d when no limit acts)
    mu_d_eff_dot: np.ndarray  # (3,)
    tilt_limited: bool
    fz_guard: bool  # Assumption-1 guard active
    thrust_floor: bool  # given thrust below UT_MIN_M_S2: level attitude
    invalid_input: bool  # non-finite input: level attitude, hover thrust


@jit
def _scale_jet(x, xd, xdd, s, sd, sdd):
    """(s x) and its two derivatives (product rule), scalars."""
    return s * x, sd * x + s * xd, sdd * x + 2.0 * sd * xd + s * xdd


@jit
def _norm2_jet(x, y, xd, yd, xdd, ydd):
    """r = sqrt(x^2 + y^2) and r', r'' (r > 0 assumed by the caller)."""
    r = math.sqrt(x * x + y * y)
    rd = (x * xd + y * yd) / r
    rdd = (xd * xd + yd * yd + x * xdd + y * ydd - rd * rd) / r
    return r, rd, rdd


def _filled3(a, b, c):
    out = np.empty(3)
    out[0], out[1], out[2] = a, b, c
    return out


def _filled4(a, b, c, d):
    out = np.empty(4)
    out[0], out[1], out[2], out[3] = a, b, c, d
    return out


def _listed(*x):
    return np.array(x)


# A fresh float64 vector of scalars: compiled, filled in place (numba builds a list for
# np.array((...)) first); interpreted, np.array of the tuple (one call instead of four
# element stores). The same values either way.
_vec3 = jit(_filled3) if _jit.JIT_ENABLED else _listed
_vec4 = jit(_filled4) if _jit.JIT_ENABLED else _listed


@jit
def _qmul(p0, p1, p2, p3, q0, q1, q2, q3):
    """P ⊙ Q (2.20) on scalars (no array: the interpreted kernel pays for every element access)."""
    return (p0 * q0 - p1 * q1 - p2 * q2 - p3 * q3,
            q0 * p1 + p0 * q1 + (p2 * q3 - p3 * q2),
            q0 * p2 + p0 * q2 + (p3 * q1 - p1 * q3),
            q0 * p3 + p0 * q3 + (p1 * q2 - p2 * q1))


@jit
def _vec_of_2conj_mul(a0, a1, a2, a3, b0, b1, b2, b3):
    """Vector part of 2 conj(A) ⊙ B."""
    x = 2.0 * (a0 * b1 - b0 * a1 - (a2 * b3 - a3 * b2))
    y = 2.0 * (a0 * b2 - b0 * a2 - (a3 * b1 - a1 * b3))
    z = 2.0 * (a0 * b3 - b0 * a3 - (a1 * b2 - a2 * b1))
    return x, y, z


@jit
def desired_attitude_kernel(mu_d, mu_d_dot, mu_d_ddot, g, u_given, yaw, yaw_rate, yaw_acc,
                            use_yaw, max_tilt_rad):
    """Q_d, its derivatives, omega_d, omega_d', u_t and derivatives: a DesiredAttitude.

    ``u_given`` NaN: thrust commanded, u_t = ||g e3 - mu_d|| (D.3) (after the guard);
    otherwise the given u_t = T/m (thrust from outside; u_t' = u_t'' = 0).
    ``max_tilt_rad`` must be in (0, pi/2).
    """
    ok = math.isfinite(g) and math.isfinite(yaw) and math.isfinite(yaw_rate) and math.isfinite(yaw_acc)
    for i in range(3):
        ok = ok and math.isfinite(mu_d[i]) and math.isfinite(mu_d_dot[i]) and math.isfinite(mu_d_ddot[i])
    if not ok:
        level = np.zeros(4)
        level[0] = 1.0
        return DesiredAttitude(level, np.zeros(4), np.zeros(4), np.zeros(3), np.zeros(3),
                               g if math.isfinite(g) else 9.81, 0.0, 0.0, np.zeros(3), np.zeros(3),
                               False, False, False, True)
    commanded = math.isnan(u_given)

    # Specific thrust f = g e3 - mu_d in NED, jets (value, ', '').
    fx, fy = -mu_d[0], -mu_d[1]
    fxd, fyd = -mu_d_dot[0], -mu_d_dot[1]
    fxdd, fydd = -mu_d_ddot[0], -mu_d_ddot[1]

    # Yaw extension: express f in the frame turned by psi_d: f_r = R_z(psi)^T f.
    if use_yaw:
        c, s = math.cos(yaw), math.sin(yaw)
        cd, sd = -s * yaw_rate, c * yaw_rate
        cdd = -c * yaw_rate * yaw_rate - s * yaw_acc
        sdd = -s * yaw_rate * yaw_rate + c * yaw_acc
    else:
        c, s, cd, sd, cdd, sdd = 1.0, 0.0, 0.0, 0.0, 0.0, 0.0
    # x_r = c fx + s fy ; y_r = -s fx + c fy (product rule on each term)
    a1, a1d, a1dd = _scale_jet(fx, fxd, fxdd, c, cd, cdd)
    a2, a2d, a2dd = _scale_jet(fy, fyd, fydd, s, sd, sdd)
    a3, a3d, a3dd = _scale_jet(fx, fxd, fxdd, -s, -sd, -sdd)
    a4, a4d, a4dd = _scale_jet(fy, fyd, fydd, c, cd, cdd)
    hx, hxd, hxdd = a1 + a2, a1d + a2d, a1dd + a2dd
    hy, hyd, hydd = a3 + a4, a3d + a4d, a3dd + a4dd

    tilt_limited = False
    fz_guard = False
    thrust_floor = False
    if commanded:
        fz, fzd, fzdd = g - mu_d[2], -mu_d_dot[2], -mu_d_ddot[2]
        if fz < FZ_MIN_M_S2:  # Assumption 1 guard
            fz, fzd, fzdd = FZ_MIN_M_S2, 0.0, 0.0
            fz_guard = True
        lim = fz * math.tan(max_tilt_rad)
        limd = fzd * math.tan(max_tilt_rad)
        limdd = fzdd * math.tan(max_tilt_rad)
        r2 = hx * hx + hy * hy
        if r2 > lim * lim:  # shrink the horizontal part to the max tilt
            tilt_limited = True
            r, rd, rdd = _norm2_jet(hx, hy, hxd, hyd, hxdd, hydd)
            # k = lim / r and its derivatives
            k = lim / r
            kd = (limd - k * rd) / r
            kdd = (limdd - 2.0 * kd * rd - k * rdd) / r
            hx, hxd, hxdd = _scale_jet(hx, hxd, hxdd, k, kd, kdd)
            hy, hyd, hydd = _scale_jet(hy, hyd, hydd, k, kd, kdd)
    else:
        ut = u_given
        if not (ut > UT_MIN_M_S2):
            ut = UT_MIN_M_S2
            hx, hxd, hxdd, hy, hyd, hydd = 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
            thrust_floor = True
        lim = ut * math.sin(max_tilt_rad)
        r2 = hx * hx + hy * hy
        if r2 > lim * lim:
            tilt_limited = True
            r, rd, rdd = _norm2_jet(hx, hy, hxd, hyd, hxdd, hydd)
            k = lim / r
            kd = -k * rd / r
            kdd = (-2.0 * kd * rd - k * rdd) / r
            hx, hxd, hxdd = _scale_jet(hx, hxd, hxdd, k, kd, kdd)
            hy, hyd, hydd = _scale_jet(hy, hyd, hydd, k, kd, kdd)
        # the vertical part is what the throttle leaves: f_z = sqrt(u_t^2 - |f_h|^2)
        fz = math.sqrt(ut * ut - (hx * hx + hy * hy))
        pv = hx * hxd + hy * hyd
        fzd = -pv / fz
        fzdd = -(hxd * hxd + hyd * hyd + hx * hxdd + hy * hydd + fzd * fzd) / fz

    # u = |f| and the unit thrust axis b3 = f / u (in the yaw-rotated frame), jets.
    u = math.sqrt(hx * hx + hy * hy + fz * fz)
    bx, by, bz = hx / u, hy / u, fz / u
    ud = bx * hxd + by * hyd + bz * fzd
    bxd, byd, bzd = (hxd - bx * ud) / u, (hyd - by * ud) / u, (fzd - bz * ud) / u
    udd = (hxd * hxd + hyd * hyd + fzd * fzd - ud * ud) / u + bx * hxdd + by * hydd + bz * fzdd
    bxdd = (hxdd - 2.0 * bxd * ud - bx * udd) / u
    bydd = (hydd - 2.0 * byd * ud - by * udd) / u
    bzdd = (fzdd - 2.0 * bzd * ud - bz * udd) / u
    if not commanded:
        # The given thrust is constant over the tick (its derivatives are unknown): |f| = u_t.
        u, ud, udd = ut, 0.0, 0.0

    # Tilt quaternion (C.5): q0 = sqrt((1 + b3z)/2) = sqrt(c1/(2 u_t)); q1 = -b3y/(2 q0) =
    # mu_d2/(2 u_t q0); q2 = b3x/(2 q0) = -mu_d1/(2 u_t q0); q3 = 0.
    q0 = math.sqrt(0.5 * (1.0 + bz))
    q0d = bzd / (4.0 * q0)
    q0dd = (0.5 * bzdd - 2.0 * q0d * q0d) / (2.0 * q0)
    kk = 0.5 / q0
    kkd = -2.0 * kk * kk * q0d
    kkdd = -4.0 * kk * kkd * q0d - 2.0 * kk * kk * q0dd
    q1, q1d, q1dd = _scale_jet(-by, -byd, -bydd, kk, kkd, kkdd)
    q2, q2d, q2dd = _scale_jet(bx, bxd, bxdd, kk, kkd, kkdd)
    # Q_tilt = (q0, q1, q2, 0) and its derivatives; with yaw Q_d = Q_z ⊙ Q_tilt and the
    # product rule: Q_d' = Q_z' ⊙ Q_t + Q_z ⊙ Q_t', Q_d'' = Q_z'' ⊙ Q_t + 2 Q_z' ⊙ Q_t' + Q_z ⊙ Q_t''
    if use_yaw:
        ch, sh = math.cos(0.5 * yaw), math.sin(0.5 * yaw)  # Q_z = (ch, 0, 0, sh)
        zd0, zd3 = -0.5 * yaw_rate * sh, 0.5 * yaw_rate * ch
        zdd0 = -0.5 * yaw_acc * sh - 0.25 * yaw_rate * yaw_rate * ch
        zdd3 = 0.5 * yaw_acc * ch - 0.25 * yaw_rate * yaw_rate * sh
        d0, d1, d2, d3 = _qmul(ch, 0.0, 0.0, sh, q0, q1, q2, 0.0)
        a0, a1_, a2_, a3_ = _qmul(zd0, 0.0, 0.0, zd3, q0, q1, q2, 0.0)
        b0, b1_, b2_, b3_ = _qmul(ch, 0.0, 0.0, sh, q0d, q1d, q2d, 0.0)
        e0, e1, e2, e3 = a0 + b0, a1_ + b1_, a2_ + b2_, a3_ + b3_
        a0, a1_, a2_, a3_ = _qmul(zdd0, 0.0, 0.0, zdd3, q0, q1, q2, 0.0)
        b0, b1_, b2_, b3_ = _qmul(zd0, 0.0, 0.0, zd3, q0d, q1d, q2d, 0.0)
        c0, c1_, c2_, c3_ = _qmul(ch, 0.0, 0.0, sh, q0dd, q1dd, q2dd, 0.0)
        f0, f1, f2, f3 = a0 + 2.0 * b0 + c0, a1_ + 2.0 * b1_ + c1_, a2_ + 2.0 * b2_ + c2_, a3_ + 2.0 * b3_ + c3_
    else:
        d0, d1, d2, d3 = q0, q1, q2, 0.0
        e0, e1, e2, e3 = q0d, q1d, q2d, 0.0
        f0, f1, f2, f3 = q0dd, q1dd, q2dd, 0.0
    q_d = _vec4(d0, d1, d2, d3)
    q_d_dot = _vec4(e0, e1, e2, e3)
    q_d_ddot = _vec4(f0, f1, f2, f3)

    # omega_d = vec(2 Q_d^-1 ⊙ Q_d') (D.1); omega_d' = vec(2 Q_d^-1 ⊙ Q_d'') (module docstring)
    w0, w1, w2 = _vec_of_2conj_mul(d0, d1, d2, d3, e0, e1, e2, e3)
    omega_d = _vec3(w0, w1, w2)
    w0, w1, w2 = _vec_of_2conj_mul(d0, d1, d2, d3, f0, f1, f2, f3)
    omega_d_dot = _vec3(w0, w1, w2)

    # mu_d_eff = g e3 - f, back in NED: f_ned = R_z(psi) f_r (x = c xr - s yr, y = s xr + c yr)
    mu_eff = _vec3(-(c * hx - s * hy), -(s * hx + c * hy), g - fz)
    mu_eff_dot = _vec3(-(cd * hx + c * hxd - sd * hy - s * hyd), -(sd * hx + s * hxd + cd * hy + c * hyd), -fzd)
    return DesiredAttitude(q_d, q_d_dot, q_d_ddot, omega_d, omega_d_dot, u, ud, udd, mu_eff, mu_eff_dot,
                           tilt_limited, fz_guard, thrust_floor, False)


def desired_attitude(mu_d, mu_d_dot=None, mu_d_ddot=None, g: float = 9.81,
                     u_given: float | None = None, yaw: float = 0.0, yaw_rate: float = 0.0,
                     yaw_acc: float = 0.0, use_yaw: bool = False,
                     max_tilt_rad: float = math.radians(89.0)) -> DesiredAttitude:
    """Python-friendly wrapper of ``desired_attitude_kernel`` (not for the per-tick path)."""
    if not (0.0 < max_tilt_rad < 0.5 * math.pi):
        raise ValueError(f"max_tilt_rad must be in (0, pi/2), got {max_tilt_rad}")
    z = np.zeros(3)
    mu_d = np.asarray(mu_d, dtype=float)
    md = z if mu_d_dot is None else np.asarray(mu_d_dot, dtype=float)
    mdd = z if mu_d_ddot is None else np.asarray(mu_d_ddot, dtype=float)
    ug = math.nan if u_given is None else float(u_given)
    return desired_attitude_kernel(mu_d, md, mdd, float(g), ug, float(yaw), float(yaw_rate),
                                   float(yaw_acc), bool(use_yaw), float(max_tilt_rad))
