"""Baseline 2: Lee, Leok & McClamroch's geometric tracking controller on SE(3) (CDC 2010).

Lee et al. write the model with e3 pointing down, gravity +m g e3 and thrust -f R e3, where
their R is body -> inertial. That is the project's NED frame with R_L = R(Q)^T (2.31) (the
thesis's R(Q) of (2.30) is inertial -> body), so the law carries over with R := R_L:

    e_x = P - P_d,  e_v = V - V_d
    A   = -k_x e_x - k_v e_v - m g e3 + m P_d''                    (the "desired force")
    b3d = -A / |A|,  b1d = [cos psi_d, sin psi_d, 0],  b2d = unit(b3d x b1d),  b1d' = b2d x b3d
    R_d = [b1d' b2d b3d]
    f   = -A . R_L e3                                               (thrust)
    e_R = 1/2 vee(R_d^T R_L - R_L^T R_d),  e_W = W - R_L^T R_d W_d
    M   = -k_R e_R - k_W e_W + W x J W - J (hat(W) R_L^T R_d W_d - R_L^T R_d W_d')

W_d = vee(R_d^T R_d') and W_d' = vee(R_d^T R_d'' - hat(W_d)^2) use the reference's jerk and
snap and the model's acceleration (exact along (4.2)): e_v' = mu - P_d'' with
mu = g e3 - (f/m) R_L e3, and e_v'' = mu' - P_d''' with mu' = -(f'/m) R_L e3 -
(f/m) R_L hat(W) e3, f' = -A' . R_L e3 - A . R_L hat(W) e3. (Lee et al. assume these are
available; nothing is differentiated numerically.)

Limits and thrust from outside, as in the cascade (sitl_ctl.control.cascade.limit_tilt):
the tilt of b3d is limited to ControllerOptions.max_tilt_deg (vertical first); when the
limit is active the horizontal part of A is scaled and taken as locally constant
(A_xy' = A_xy'' = 0: the feed-forward W_d then only carries heading). With thrust given
(the pilot's), A_z := -m g so only the horizontal part sets the tilt, f is the pilot's,
and f' = 0.

k_x, k_v (N/m, N s/m) and k_R, k_W (N m, N m s, per axis) are gains; ``theta`` is empty.

The body-rate command (``rates`` output: the autopilot's rate loop takes the place of M) is
the rate at which M's PD term -k_R e_R - k_W e_W vanishes,

    W_t = R_L^T R_d W_d - (k_R / k_W) e_R,

so that an attitude error decays at k_R / k_W per axis under a rate loop that follows W_t
(kinematically, e_R' ~ -(k_R / k_W) e_R near R_d). Lee et al. give only M; the feed-forward
W_d alone would leave the attitude error uncorrected.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping

import numpy as np

from sitl_ctl._jit import jit
from sitl_ctl.control.cascade import baseline_output, rotation_to_q, safe_output_into
from sitl_ctl.control.common import Inputs, YawMode, record_dtype, record_of, thrust_arg, unit_q, yaw_mode_of
from sitl_ctl.control.domain import BAD_RESULT, VALID, check_inputs
from sitl_ctl.control.registry import ControllerKind, ControllerOptions, register
from sitl_ctl.frames import R_bi
from sitl_ctl.model.params import VehicleParams
from sitl_ctl.params import ParamError, from_mapping, require
from sitl_ctl.records import ReferenceSample, VehicleState

__all__ = ["SE3Gains", "SE3Controller", "build", "se3_kernel", "unit_derivs", "SE3Params", "SE3Output"]


@dataclass(frozen=True, slots=True)
class SE3Gains:
    """Lee et al.'s gains, scaled to the QAV250 (m = 0.526 kg, J = diag(6.47, 6.47, 12.75) g m^2):
    their closed-loop k_x/m = 3.7 s^-2, k_v/m = 1.3 s^-1 (lightly damped) become 4 and 3
    (zeta 0.75); k_R/J ~ 107 s^-2 and k_W/J ~ 31 s^-1 are kept (in N m per unit J)."""

    k_x: tuple[float, float, float] = (2.104, 2.104, 2.104)  # N/m = 4 m
    k_v: tuple[float, float, float] = (1.578, 1.578, 1.578)  # N s/m = 3 m
    k_R: tuple[float, float, float] = (0.692, 0.692, 1.364)  # N m = 107 J
    k_W: tuple[float, float, float] = (0.2, 0.2, 0.395)  # N m s = 31 J
    # Nominal inertia the law uses (kg m^2); None -> the vehicle's.
    inertia_nominal_kg_m2: tuple[float, float, float] | None = None

    def __post_init__(self) -> None:
        for name in ("k_x", "k_v", "k_R", "k_W"):
            v = getattr(self, name)
            require(len(v) == 3 and all(math.isfinite(x) and x > 0 for x in v), f"{name} needs 3 values > 0")
        if self.inertia_nominal_kg_m2 is not None:
            require(len(self.inertia_nominal_kg_m2) == 3 and all(x > 0 for x in self.inertia_nominal_kg_m2),
                    "inertia_nominal_kg_m2 needs 3 positive values")


@jit
def _cross(a, b):
    out = np.empty(3)
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]
    return out


@jit
def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@jit
def unit_derivs(v, vd, vdd):
    """u = v/|v| and its first two time derivatives given v, v', v''."""
    n = math.sqrt(_dot(v, v))
    n3 = n * n * n
    a = _dot(v, vd)
    b = _dot(vd, vd) + _dot(v, vdd)
    u = v / n
    ud = vd / n - v * (a / n3)
    udd = vdd / n - vd * (2.0 * a / n3) - v * (b / n3) + v * (3.0 * a * a / (n3 * n * n))
    return u, ud, udd


@jit
def _vee_skew_part(M):
    """vee of the antisymmetric part of a 3x3 matrix."""
    out = np.empty(3)
    out[0] = 0.5 * (M[2, 1] - M[1, 2])
    out[1] = 0.5 * (M[0, 2] - M[2, 0])
    out[2] = 0.5 * (M[1, 0] - M[0, 1])
    return out


# The kernel's records (sitl_ctl.control.common describes the layout every controller uses).
SE3Params = record_dtype([
    ("k_x", "f8", 3), ("k_v", "f8", 3), ("k_R", "f8", 3), ("k_W", "f8", 3),
    ("J", "f8", 3),  # nominal inertia (kg m^2)
    ("mass", "f8"), ("g", "f8"), ("tan_max", "f8"), ("use_yaw", "?"),
])
SE3Output = record_dtype([
    ("thrust_n", "f8"), ("torque_nm", "f8", 3), ("q_d", "f8", 4),  # f, M, R_d
    ("omega_cmd", "f8", 3),  # the body-rate command W_t (module docstring)
    ("omega_d", "f8", 3), ("e_R", "f8", 3),  # W_d (R_d's frame), e_R
    ("mu_d", "f8", 3),  # what A asks for, (A + m g e3)/m
    ("tilt_limited", "f8"), ("invalid_input", "f8"), ("reason", "i8"),  # domain.REASONS[reason]
])


@jit
def _se3(r, x, P):
    """One evaluation of Lee et al.'s law into the output record ``r``; ``x`` the Inputs."""
    p, v, q, W, p_d, v_d, a_d, j_d, s_d = x.p, x.v, x.q, x.omega, x.p_d, x.v_d, x.a_d, x.j_d, x.s_d
    if P.use_yaw:
        yaw, yaw_rate, yaw_acc = x.yaw, x.yaw_rate, x.yaw_acc
    else:
        yaw, yaw_rate, yaw_acc = 0.0, 0.0, 0.0
    thrust_given, kx, kv, kR, kW = x.thrust_n, P.k_x, P.k_v, P.k_R, P.k_W
    mass, g, J, tan_max = P.mass, P.g, P.J, P.tan_max
    pilot = thrust_given == thrust_given
    # R_L = body -> NED = R(Q)^T (2.31)
    RL = R_bi(q)
    Re3 = RL[:, 2].copy()
    ReWe3 = RL @ _cross(W, np.array([0.0, 0.0, 1.0]))  # R_L hat(W) e3
    ex = p - p_d
    ev = v - v_d
    A = np.empty(3)
    for i in range(3):
        A[i] = -kx[i] * ex[i] - kv[i] * ev[i] + mass * a_d[i]
    A[2] -= mass * g
    if pilot:
        A[2] = -mass * g
    # tilt limit on b3d = -A/|A| (vertical first)
    limited = False
    if -A[2] < 0.1 * mass * g:
        A[2] = -0.1 * mass * g
    ah = math.sqrt(A[0] * A[0] + A[1] * A[1])
    lim = -A[2] * tan_max
    if ah > lim:
        A[0] *= lim / ah
        A[1] *= lim / ah
        limited = True
    f = thrust_given if pilot else -_dot(A, Re3)
    f_clipped = f < 0.0  # thrust cannot pull: clip at 0 (only when tilted past 90 deg from b3d)
    if f_clipped:
        f = 0.0
    # derivatives along the model: e_v' = mu - a_d, mu = g e3 - (f/m) R_L e3
    mu = -(f / mass) * Re3
    mu[2] += g
    Ad = np.empty(3)
    for i in range(3):
        Ad[i] = -kx[i] * ev[i] - kv[i] * (mu[i] - a_d[i]) + mass * j_d[i]
    fd = 0.0 if (pilot or f_clipped) else -_dot(Ad, Re3) - _dot(A, ReWe3)
    mud = -(fd / mass) * Re3 - (f / mass) * ReWe3
    Add = np.empty(3)
    for i in range(3):
        Add[i] = -kx[i] * (mu[i] - a_d[i]) - kv[i] * (mud[i] - j_d[i]) + mass * s_d[i]
    if pilot or limited:
        Ad[2] = 0.0
        Add[2] = 0.0
    if limited:
        Ad[0] = Ad[1] = Add[0] = Add[1] = 0.0
    b3, b3d, b3dd = unit_derivs(-A, -Ad, -Add)
    c, s = math.cos(yaw), math.sin(yaw)
    b1 = np.array([c, s, 0.0])
    b1d_ = np.array([-s * yaw_rate, c * yaw_rate, 0.0])
    b1dd = np.array([-c * yaw_rate * yaw_rate - s * yaw_acc, -s * yaw_rate * yaw_rate + c * yaw_acc, 0.0])
    C = _cross(b3, b1)
    Cd = _cross(b3d, b1) + _cross(b3, b1d_)
    Cdd = _cross(b3dd, b1) + 2.0 * _cross(b3d, b1d_) + _cross(b3, b1dd)
    b2, b2d, b2dd = unit_derivs(C, Cd, Cdd)
    x1 = _cross(b2, b3)
    x1d = _cross(b2d, b3) + _cross(b2, b3d)
    x1dd = _cross(b2dd, b3) + 2.0 * _cross(b2d, b3d) + _cross(b2, b3dd)
    Rd = np.empty((3, 3))
    Rdd = np.empty((3, 3))
    Rddd = np.empty((3, 3))
    for i in range(3):
        Rd[i, 0], Rd[i, 1], Rd[i, 2] = x1[i], b2[i], b3[i]
        Rdd[i, 0], Rdd[i, 1], Rdd[i, 2] = x1d[i], b2d[i], b3d[i]
        Rddd[i, 0], Rddd[i, 1], Rddd[i, 2] = x1dd[i], b2dd[i], b3dd[i]
    Wd = _vee_skew_part(Rd.T @ Rdd)
    Wh = np.zeros((3, 3))
    Wh[0, 1], Wh[0, 2], Wh[1, 2] = -Wd[2], Wd[1], -Wd[0]
    Wh[1, 0], Wh[2, 0], Wh[2, 1] = Wd[2], -Wd[1], Wd[0]
    Wdd = _vee_skew_part(Rd.T @ Rddd - Wh @ Wh)
    # attitude errors
    eR = _vee_skew_part(Rd.T @ RL - RL.T @ Rd)  # = 1/2 vee(R_d^T R - R^T R_d)
    RtRd = RL.T @ Rd
    Wd_b = RtRd @ Wd
    Wdd_b = RtRd @ Wdd
    eW = W - Wd_b
    JW = J * W
    gyro = _cross(W, JW)
    WxWd = _cross(W, Wd_b)
    r.thrust_n = f
    for i in range(3):
        r.torque_nm[i] = -kR[i] * eR[i] - kW[i] * eW[i] + gyro[i] - J[i] * (WxWd[i] - Wdd_b[i])
    qd = rotation_to_q(Rd)
    for i in range(4):
        r.q_d[i] = qd[i]
    for i in range(3):  # W_t = R_L^T R_d W_d - (k_R / k_W) e_R: where the PD term of M vanishes
        r.omega_cmd[i] = Wd_b[i] - (kR[i] / kW[i]) * eR[i]
        r.omega_d[i] = Wd[i]
        r.e_R[i] = eR[i]
    # virtual acceleration: what A asks for, (A + m g e3)/m
    r.mu_d[0] = A[0] / mass
    r.mu_d[1] = A[1] / mass
    r.mu_d[2] = A[2] / mass + g
    r.tilt_limited = 1.0 if limited else 0.0


@jit
def _finite_record(r):
    ok = math.isfinite(r.thrust_n)
    for i in range(3):
        ok = ok and math.isfinite(r.torque_nm[i]) and math.isfinite(r.omega_cmd[i]) and math.isfinite(r.mu_d[i])
        ok = ok and math.isfinite(r.omega_d[i]) and math.isfinite(r.e_R[i])
    for i in range(4):
        ok = ok and math.isfinite(r.q_d[i])
    return ok


@jit
def se3_kernel(t, p, v, q, w, p_d, v_d, a_d, j_d, s_d, yaw, yaw_rate, yaw_acc, thrust_n, theta, P, M, dt):
    """Check and evaluate Lee et al.'s law (no state: ``theta`` empty, ``M`` and ``dt`` unused,
    kept for the common kernel interface). Returns an SE3Output record (1,)."""
    o = np.zeros(1, dtype=SE3Output)
    r = record_of(o)
    P0 = record_of(P)
    code = check_inputs(t, p, v, q, w, p_d, v_d, a_d, j_d, s_d, yaw, yaw_rate, yaw_acc, thrust_n, theta, 0)
    if code == VALID:
        Q = unit_q(q)
        _se3(r, Inputs(t, p, v, Q, w, p_d, v_d, a_d, j_d, s_d, yaw, yaw_rate, yaw_acc, thrust_n), P0)
        if not _finite_record(r):  # never emit NaN
            code = BAD_RESULT
    if code != VALID:
        o = np.zeros(1, dtype=SE3Output)
        r = record_of(o)
        safe_output_into(r, thrust_n, P0.mass, P0.g, code)
    return o


class SE3Controller:
    """Lee, Leok & McClamroch (CDC 2010) behind the Controller protocol (theta empty)."""

    name = "se3"

    def __init__(self, vehicle: VehicleParams, gains: SE3Gains, options: ControllerOptions = ControllerOptions()):
        require(0.0 < options.max_tilt_deg < 89.0, f"max_tilt_deg must be in (0, 89), got {options.max_tilt_deg}")
        self.yaw_mode = yaw_mode_of(options)
        self.vehicle, self.gains, self.options = vehicle, gains, options
        self.theta = np.zeros(0)
        self._J = np.array(gains.inertia_nominal_kg_m2 or vehicle.inertia_kg_m2, dtype=float)
        self._tan_max = math.tan(math.radians(options.max_tilt_deg))
        self._P = np.zeros(1, dtype=SE3Params)
        r = self._P[0]
        r["k_x"], r["k_v"], r["k_R"], r["k_W"] = gains.k_x, gains.k_v, gains.k_R, gains.k_W
        r["J"], r["mass"], r["g"], r["tan_max"] = self._J, vehicle.mass_kg, vehicle.g_m_s2, self._tan_max
        r["use_yaw"] = self.yaw_mode is YawMode.SETPOINT
        self._M = np.zeros(0)
        self.last_invalid_reason = ""

    def reset(self, state: VehicleState | None = None, ref: ReferenceSample | None = None) -> None:
        pass

    def project(self, theta: np.ndarray) -> np.ndarray:
        return np.asarray(theta, dtype=float).copy()

    def law(self, t_s, state, ref, theta, thrust_n=None):
        return self._run(t_s, state, ref, thrust_n), np.zeros(0)

    def step(self, t_s, state, ref, dt_s, thrust_n=None):
        if not (dt_s > 0 and math.isfinite(dt_s)):
            raise ParamError(f"dt_s must be > 0, got {dt_s}")
        return self._run(t_s, state, ref, thrust_n)  # no state: the step is the law

    def _run(self, t_s, state, ref, thrust_n):
        o = se3_kernel(t_s, state.p_ned_m, state.v_ned_m_s, state.q, state.omega_rad_s, ref.p, ref.v, ref.a,
                       ref.j, ref.s, ref.yaw_rad, ref.yaw_rate_rad_s, ref.yaw_acc_rad_s2, thrust_arg(thrust_n),
                       self.theta, self._P, self._M, 0.0)
        r = o.reshape(())  # 0-d: r[name] is the field itself
        return baseline_output(self, t_s, r, {"tilt_limited": float(r["tilt_limited"]), "omega_d": r["omega_d"],
                                              "e_R": r["e_R"]})


def build(vehicle: VehicleParams, gains: Mapping, options: ControllerOptions = ControllerOptions()) -> SE3Controller:
    return SE3Controller(vehicle, from_mapping(SE3Gains, gains, "se3 gains"), options)


register(ControllerKind.SE3, "sitl_ctl.control.se3:build", "se3-default")
