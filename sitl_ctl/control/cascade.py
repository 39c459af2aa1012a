"""Baseline 1: an ArduPilot-style cascade, position -> velocity -> attitude -> rate.

The shape of ArduCopter's AC_PosControl / AC_AttitudeControl, in SI units and with the
project's conventions (NED, Q scalar first body -> NED, R(Q) inertial -> body (2.30)):

    v_t   = V_d + Kp_pos (P_d - P)                  P on position, |v_t,xy| <= max_speed_xy,
                                                    |v_t,z| <= max_speed_z   (AC_PosControl)
    a_t   = V_d' + PID_vel(v_t - V)                  PID on velocity, I clamped to imax,
                                                    D on the filtered error derivative
    F     = g e3 - a_t                               specific thrust (4.2): a = g e3 - (T/m) R^T e3
    z_b   = F / |F|  limited to max_tilt from e3     lean angles (ANGLE_MAX), vertical first
    T     = m |F_limited|                            commanded thrust (vertical accel kept)
    Q_d   = attitude with body z = z_b, heading psi_d
    w_t   = 2 Kp_att sgn(e0) e,  [e0, e] = Q^-1 ⊙ Q_d, |w_t,i| <= max_rate     (P on attitude)
    tau   = J_nom PID_rate(w_t - omega)             PID on rates -> torque through a nominal
                                                    inertia (ArduPilot's rate PIDs output a
                                                    normalised torque; here J_nom makes it SI)

Thrust from outside (the pilot's throttle, semi-automatic mode): F's vertical part is set
to g, so only the horizontal part of a_t sets the tilt, and T is the pilot's.

Heading: yaw_mode "setpoint" tracks ReferenceSample.yaw_rad (with its rate as
feed-forward); "thesis" holds psi_d = 0, which is what App. C's q_d3 = 0 amounts to near
level flight.

``theta`` is empty (no adaptive estimate). The PID integrators and the filtered D terms
are the shell's state (a CascadeMemory record): ``step`` advances them by dt (sampled
mode); ``law`` (continuous mode) uses them as they stand and does not advance them, so in
continuous mode the cascade is the P/PD part with frozen integrators. The kernel follows
the layout of sitl_ctl/control/common.py (CascadeParams, CascadeMemory, CascadeOutput).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping

import numpy as np

from sitl_ctl._jit import jit
from sitl_ctl.control.common import Inputs, YawMode, record_dtype, record_of, thrust_arg, unit_q, yaw_mode_of
from sitl_ctl.control.domain import BAD_RESULT, REASONS, VALID, check_inputs
from sitl_ctl.control.registry import ControllerKind, ControllerOptions, register
from sitl_ctl.frames import R_ib, qinv, qmul
from sitl_ctl.model.params import VehicleParams
from sitl_ctl.params import ParamError, from_mapping, require
from sitl_ctl.records import ControlOutput, ReferenceSample, VehicleState

__all__ = ["CascadeGains", "CascadeController", "build", "rotation_to_q", "attitude_from_zb_yaw",
           "limit_tilt", "cascade_kernel", "CascadeParams", "CascadeMemory", "CascadeOutput",
           "safe_output_into", "baseline_output"]


@dataclass(frozen=True, slots=True)
class CascadeGains:
    """Gains of the cascade (ArduCopter 4.x defaults where a counterpart exists)."""

    pos_p_xy: float = 1.0  # 1/s, PSC_POSXY_P
    pos_p_z: float = 1.0  # 1/s, PSC_POSZ_P
    max_speed_xy: float = 5.0  # m/s, WPNAV_SPEED-like
    max_speed_z: float = 2.5  # m/s
    vel_p_xy: float = 2.0  # 1/s, PSC_VELXY_P
    vel_i_xy: float = 1.0  # 1/s^2, PSC_VELXY_I
    vel_d_xy: float = 0.5  # -, PSC_VELXY_D
    vel_p_z: float = 5.0  # 1/s, PSC_VELZ_P
    vel_i_z: float = 2.0  # 1/s^2
    vel_d_z: float = 0.0
    vel_imax: float = 2.0  # m/s^2, integrator clamp per axis
    vel_d_filter_hz: float = 5.0  # PSC_VELXY_FLTD
    att_p: tuple[float, float, float] = (4.5, 4.5, 4.5)  # 1/s, ATC_ANG_RLL/PIT/YAW_P
    max_rate: tuple[float, float, float] = (6.0, 6.0, 3.0)  # rad/s, rate-target clamp
    rate_p: tuple[float, float, float] = (25.0, 25.0, 10.0)  # 1/s: rad/s^2 per rad/s
    rate_i: tuple[float, float, float] = (10.0, 10.0, 2.0)  # 1/s^2
    rate_d: tuple[float, float, float] = (0.2, 0.2, 0.0)  # -
    rate_imax: float = 20.0  # rad/s^2, integrator clamp per axis
    rate_d_filter_hz: float = 20.0  # ATC_RAT_RLL_FLTD
    # Nominal inertia the rate loop converts angular acceleration with (kg m^2); None -> the
    # vehicle's. Kept separate so "inertia wrong" comparisons leave it at the nominal value.
    inertia_nominal_kg_m2: tuple[float, float, float] | None = None

    def __post_init__(self) -> None:
        for name in ("pos_p_xy", "pos_p_z", "max_speed_xy", "max_speed_z", "vel_p_xy", "vel_p_z",
                     "vel_d_filter_hz", "rate_d_filter_hz"):
            v = getattr(self, name)
            require(math.isfinite(v) and v > 0, f"{name} must be > 0, got {v}")
        for name in ("vel_i_xy", "vel_d_xy", "vel_i_z", "vel_d_z", "vel_imax", "rate_imax"):
            v = getattr(self, name)
            require(math.isfinite(v) and v >= 0, f"{name} must be >= 0, got {v}")
        for name in ("att_p", "max_rate", "rate_p", "rate_i", "rate_d"):
            v = getattr(self, name)
            require(len(v) == 3 and all(math.isfinite(x) and x >= 0 for x in v), f"{name} needs 3 values >= 0")
        require(all(x > 0 for x in self.att_p + self.max_rate + self.rate_p),
                "att_p, max_rate and rate_p must be > 0")
        if self.inertia_nominal_kg_m2 is not None:
            require(len(self.inertia_nominal_kg_m2) == 3 and all(x > 0 for x in self.inertia_nominal_kg_m2),
                    "inertia_nominal_kg_m2 needs 3 positive values")


# ---------------------------------------------------------------------------------------
# Kernels shared with the SE(3) baseline
# ---------------------------------------------------------------------------------------


@jit
def rotation_to_q(Rbi):
    """Q (scalar first) with R(Q)^T = Rbi (body -> NED), Shepperd's method, q0 >= 0."""
    m00, m11, m22 = Rbi[0, 0], Rbi[1, 1], Rbi[2, 2]
    tr = m00 + m11 + m22
    q = np.empty(4)
    # R(Q)^T of (2.30): element (i, j) of R_bi; (2,1)-(1,2) = 4 q0 q1 etc.
    if tr > 0.0:
        s = 2.0 * math.sqrt(1.0 + tr)
        q[0] = 0.25 * s
        q[1] = (Rbi[2, 1] - Rbi[1, 2]) / s
        q[2] = (Rbi[0, 2] - Rbi[2, 0]) / s
        q[3] = (Rbi[1, 0] - Rbi[0, 1]) / s
    elif m00 > m11 and m00 > m22:
        s = 2.0 * math.sqrt(max(1.0 + m00 - m11 - m22, 1e-300))
        q[0] = (Rbi[2, 1] - Rbi[1, 2]) / s
        q[1] = 0.25 * s
        q[2] = (Rbi[0, 1] + Rbi[1, 0]) / s
        q[3] = (Rbi[0, 2] + Rbi[2, 0]) / s
    elif m11 > m22:
        s = 2.0 * math.sqrt(max(1.0 + m11 - m00 - m22, 1e-300))
        q[0] = (Rbi[0, 2] - Rbi[2, 0]) / s
        q[1] = (Rbi[0, 1] + Rbi[1, 0]) / s
        q[2] = 0.25 * s
        q[3] = (Rbi[1, 2] + Rbi[2, 1]) / s
    else:
        s = 2.0 * math.sqrt(max(1.0 + m22 - m00 - m11, 1e-300))
        q[0] = (Rbi[1, 0] - Rbi[0, 1]) / s
        q[1] = (Rbi[0, 2] + Rbi[2, 0]) / s
        q[2] = (Rbi[1, 2] + Rbi[2, 1]) / s
        q[3] = 0.25 * s
    if q[0] < 0.0:
        for i in range(4):
            q[i] = -q[i]
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    for i in range(4):
        q[i] /= n
    return q


@jit
def limit_tilt(F, tan_max, g, pilot):
    """Specific-thrust vector F (NED, thrust/m along body -z... i.e. F = g e3 - a) limited.

    Vertical first: F_z is kept (at least 0.1 g: commanding a >= 0.9 g downward is not
    flyable and the direction would flip); the horizontal part is scaled so the tilt
    atan(|F_xy| / F_z) <= max tilt. With ``pilot`` (thrust from outside) F_z := g, so only
    the horizontal part of the commanded acceleration sets the tilt. Returns (F, limited).
    """
    out = np.empty(3)
    fz = F[2]
    if pilot:
        fz = g
    if not (fz > 0.1 * g):
        fz = 0.1 * g
    fh = math.sqrt(F[0] * F[0] + F[1] * F[1])
    lim = fz * tan_max
    s = 1.0
    limited = False
    if fh > lim:
        s = lim / fh
        limited = True
    out[0] = F[0] * s
    out[1] = F[1] * s
    out[2] = fz
    return out, limited


@jit
def attitude_from_zb_yaw(zb, yaw):
    """R_bi (body -> NED) with body z along unit ``zb`` and heading ``yaw`` (x_c = [c, s, 0])."""
    xc0, xc1 = math.cos(yaw), math.sin(yaw)
    # y_b = unit(z_b x x_c)
    y0 = zb[1] * 0.0 - zb[2] * xc1
    y1 = zb[2] * xc0 - zb[0] * 0.0
    y2 = zb[0] * xc1 - zb[1] * xc0
    n = math.sqrt(y0 * y0 + y1 * y1 + y2 * y2)
    if n < 1e-9:  # z_b horizontal along x_c: cannot happen inside the tilt limit
        y0, y1, y2, n = -xc1, xc0, 0.0, 1.0
    y0, y1, y2 = y0 / n, y1 / n, y2 / n
    R = np.empty((3, 3))
    # x_b = y_b x z_b
    R[0, 0] = y1 * zb[2] - y2 * zb[1]
    R[1, 0] = y2 * zb[0] - y0 * zb[2]
    R[2, 0] = y0 * zb[1] - y1 * zb[0]
    R[0, 1], R[1, 1], R[2, 1] = y0, y1, y2
    R[0, 2], R[1, 2], R[2, 2] = zb[0], zb[1], zb[2]
    return R


@jit
def _clip(x, lim):
    if x > lim:
        return lim
    if x < -lim:
        return -lim
    return x


@jit
def _lpf_alpha(dt, cutoff_hz):
    """Discrete first-order low-pass coefficient dt / (dt + RC), RC = 1/(2 pi f_c); 1 when dt = 0."""
    if dt > 0.0:
        rc = 1.0 / (2.0 * math.pi * cutoff_hz)
        return dt / (dt + rc)
    return 1.0


# The kernel's records (sitl_ctl.control.common describes the layout every controller uses).
CascadeParams = record_dtype([
    ("pos_p_xy", "f8"), ("pos_p_z", "f8"), ("max_speed_xy", "f8"), ("max_speed_z", "f8"),
    ("vel_p_xy", "f8"), ("vel_i_xy", "f8"), ("vel_d_xy", "f8"), ("vel_p_z", "f8"), ("vel_i_z", "f8"),
    ("vel_d_z", "f8"), ("vel_imax", "f8"), ("vel_d_filter_hz", "f8"),
    ("att_p", "f8", 3), ("max_rate", "f8", 3), ("rate_p", "f8", 3), ("rate_i", "f8", 3), ("rate_d", "f8", 3),
    ("rate_imax", "f8"), ("rate_d_filter_hz", "f8"),
    ("J", "f8", 3),  # nominal inertia of the rate loop (kg m^2)
    ("tan_max", "f8"), ("mass", "f8"), ("g", "f8"), ("use_yaw", "?"),
])
CascadeMemory = record_dtype([
    ("i_vel", "f8", 3), ("d_vel", "f8", 3),  # velocity PID: integrator, filtered D
    ("i_rate", "f8", 3), ("d_rate", "f8", 3),  # rate PID: integrator, filtered D
    ("e_vel_prev", "f8", 3), ("e_rate_prev", "f8", 3),  # the previous step's errors (for D)
    ("primed", "?"),  # False until the first step after reset: the D terms then do not kick
])
CascadeOutput = record_dtype([
    ("thrust_n", "f8"), ("torque_nm", "f8", 3), ("q_d", "f8", 4), ("omega_cmd", "f8", 3),
    ("mu_d", "f8", 3),  # the acceleration the limited thrust vector realises
    ("tilt_limited", "f8"), ("i_vel", "f8", 3), ("i_rate", "f8", 3),
    ("invalid_input", "f8"), ("reason", "i8"),  # domain.REASONS[reason]
])


def make_params(g: CascadeGains, J: np.ndarray, tan_max: float, mass: float, grav: float, use_yaw: bool) -> np.ndarray:
    P = np.zeros(1, dtype=CascadeParams)
    r = P[0]
    for name in CascadeGains.__dataclass_fields__:
        if name != "inertia_nominal_kg_m2":
            r[name] = getattr(g, name)
    r["J"], r["tan_max"], r["mass"], r["g"], r["use_yaw"] = J, tan_max, mass, grav, use_yaw
    return P


@jit
def _cascade(r, x, P, M, dt, S_new):
    """One evaluation of the cascade into ``r``; the advanced PID state into ``S_new`` (a copy
    of ``M`` on entry; with dt = 0 it stays that). ``x`` the Inputs (finite, unit Q)."""
    p, v, q, w, p_d, v_d, a_d = x.p, x.v, x.q, x.omega, x.p_d, x.v_d, x.a_d
    if P.use_yaw:
        yaw_d, yaw_rate_d = x.yaw, x.yaw_rate
    else:  # App. C's q_d3 = 0 amounts to psi_d = 0 near level flight
        yaw_d, yaw_rate_d = 0.0, 0.0
    thrust_given, mass, g, J, tan_max = x.thrust_n, P.mass, P.g, P.J, P.tan_max
    prime = not M.primed
    e_vel_prev = M.e_vel_prev.copy()
    e_rate_prev = M.e_rate_prev.copy()
    # -- position P -> velocity target (AC_PosControl)
    vt = np.empty(3)
    for i in range(3):
        kp = P.pos_p_xy if i < 2 else P.pos_p_z
        vt[i] = v_d[i] + kp * (p_d[i] - p[i])
    vh = math.sqrt(vt[0] * vt[0] + vt[1] * vt[1])
    vxy_max = P.max_speed_xy
    if vh > vxy_max:
        vt[0] *= vxy_max / vh
        vt[1] *= vxy_max / vh
    vt[2] = _clip(vt[2], P.max_speed_z)
    # -- velocity PID -> acceleration target
    at = np.empty(3)
    alpha_v = _lpf_alpha(dt, P.vel_d_filter_hz)
    for i in range(3):
        if i < 2:
            kp, ki, kd = P.vel_p_xy, P.vel_i_xy, P.vel_d_xy
        else:
            kp, ki, kd = P.vel_p_z, P.vel_i_z, P.vel_d_z
        e = vt[i] - v[i]
        if prime:
            e_vel_prev[i] = e
        if dt > 0.0:
            S_new.i_vel[i] = _clip(M.i_vel[i] + ki * e * dt, P.vel_imax)
            S_new.d_vel[i] = M.d_vel[i] + alpha_v * ((e - e_vel_prev[i]) / dt - M.d_vel[i])
            S_new.e_vel_prev[i] = e
        at[i] = a_d[i] + kp * e + S_new.i_vel[i] + kd * S_new.d_vel[i]
    # -- acceleration -> thrust direction and lean angles (limited)
    F = np.empty(3)
    F[0] = -at[0]
    F[1] = -at[1]
    F[2] = g - at[2]
    pilot = thrust_given == thrust_given  # not NaN
    Fl, limited = limit_tilt(F, tan_max, g, pilot)
    fn = math.sqrt(Fl[0] * Fl[0] + Fl[1] * Fl[1] + Fl[2] * Fl[2])
    zb = Fl / fn
    T = thrust_given if pilot else mass * fn
    Rd = attitude_from_zb_yaw(zb, yaw_d)
    qd = rotation_to_q(Rd)
    # -- attitude P: [e0, e] = Q^-1 ⊙ Q_d (rotation body -> desired, body axes)
    qe = qmul(qinv(q), qd)  # (2.21), (2.25)
    sg = 1.0 if qe[0] >= 0.0 else -1.0
    # heading-rate feed-forward: yaw rate about NED z, in body axes R(Q) e3 (2.30)
    Rq = R_ib(q)
    wt = np.empty(3)
    for i in range(3):
        wt[i] = _clip(2.0 * P.att_p[i] * sg * qe[1 + i] + yaw_rate_d * Rq[i, 2], P.max_rate[i])
    # -- rate PID -> angular acceleration -> torque through J_nom
    alpha_w = _lpf_alpha(dt, P.rate_d_filter_hz)
    for i in range(3):
        e = wt[i] - w[i]
        if prime:
            e_rate_prev[i] = e
        if dt > 0.0:
            S_new.i_rate[i] = _clip(M.i_rate[i] + P.rate_i[i] * e * dt, P.rate_imax)
            S_new.d_rate[i] = M.d_rate[i] + alpha_w * ((e - e_rate_prev[i]) / dt - M.d_rate[i])
            S_new.e_rate_prev[i] = e
        acc = P.rate_p[i] * e + S_new.i_rate[i] + P.rate_d[i] * S_new.d_rate[i]
        r.torque_nm[i] = J[i] * acc
    r.thrust_n = T
    for i in range(4):
        r.q_d[i] = qd[i]
    for i in range(3):
        r.omega_cmd[i] = wt[i]
        r.i_vel[i] = S_new.i_vel[i]
        r.i_rate[i] = S_new.i_rate[i]
    r.mu_d[0] = -Fl[0]
    r.mu_d[1] = -Fl[1]
    r.mu_d[2] = g - Fl[2] if not pilot else at[2]
    r.tilt_limited = 1.0 if limited else 0.0


@jit
def _finite_record(r, S):
    ok = math.isfinite(r.thrust_n)
    for i in range(3):
        ok = (ok and math.isfinite(r.torque_nm[i]) and math.isfinite(r.omega_cmd[i]) and math.isfinite(r.mu_d[i])
              and math.isfinite(S.i_vel[i]) and math.isfinite(S.d_vel[i]) and math.isfinite(S.i_rate[i])
              and math.isfinite(S.d_rate[i]) and math.isfinite(S.e_vel_prev[i]) and math.isfinite(S.e_rate_prev[i]))
    for i in range(4):
        ok = ok and math.isfinite(r.q_d[i])
    return ok


@jit
def safe_output_into(r, thrust_n, mass, g, code):
    """The safe output of a baseline (level Q_d, zero torque and rates, hover or given thrust)."""
    r.q_d[0] = 1.0
    r.thrust_n = thrust_n if math.isfinite(thrust_n) else mass * g
    r.invalid_input = 1.0
    r.reason = code


@jit
def cascade_kernel(t, p, v, q, w, p_d, v_d, a_d, j_d, s_d, yaw, yaw_rate, yaw_acc, thrust_n, theta, P, M, dt):
    """Check, evaluate the cascade, and with dt > 0 advance the PID state M. ``theta`` is empty
    (no adaptive estimate). Returns a CascadeOutput record (1,)."""
    o = np.zeros(1, dtype=CascadeOutput)
    r = record_of(o)
    P0 = record_of(P)
    code = check_inputs(t, p, v, q, w, p_d, v_d, a_d, j_d, s_d, yaw, yaw_rate, yaw_acc, thrust_n, theta, 0)
    S = M.copy()
    if code == VALID:
        Q = unit_q(q)
        x = Inputs(t, p, v, Q, w, p_d, v_d, a_d, j_d, s_d, yaw, yaw_rate, yaw_acc, thrust_n)
        S0 = record_of(S)
        _cascade(r, x, P0, record_of(M), dt, S0)
        if not _finite_record(r, S0):  # never emit NaN
            code = BAD_RESULT
    if code != VALID:
        o = np.zeros(1, dtype=CascadeOutput)
        r = record_of(o)
        safe_output_into(r, thrust_n, P0.mass, P0.g, code)
        return o
    if dt > 0.0:
        M[0] = S[0]
        M[0].primed = True
    return o


class CascadeController:
    """ArduPilot-style P/PID cascade behind the Controller protocol (theta empty)."""

    name = "cascade"

    def __init__(self, vehicle: VehicleParams, gains: CascadeGains, options: ControllerOptions = ControllerOptions()):
        require(0.0 < options.max_tilt_deg < 89.0, f"max_tilt_deg must be in (0, 89), got {options.max_tilt_deg}")
        self.yaw_mode = yaw_mode_of(options)
        self.vehicle, self.gains, self.options = vehicle, gains, options
        self.theta = np.zeros(0)
        self._J = np.array(gains.inertia_nominal_kg_m2 or vehicle.inertia_kg_m2, dtype=float)
        self._tan_max = math.tan(math.radians(options.max_tilt_deg))
        self._P = make_params(gains, self._J, self._tan_max, vehicle.mass_kg, vehicle.g_m_s2,
                              self.yaw_mode is YawMode.SETPOINT)
        self.last_invalid_reason = ""
        self.reset()

    def reset(self, state: VehicleState | None = None, ref: ReferenceSample | None = None) -> None:
        self._M = np.zeros(1, dtype=CascadeMemory)

    def project(self, theta: np.ndarray) -> np.ndarray:
        return np.asarray(theta, dtype=float).copy()

    def law(self, t_s, state, ref, theta, thrust_n=None):
        """The cascade with its integrators and D filters as they stand (not advanced)."""
        return self._run(t_s, state, ref, thrust_n, 0.0), np.zeros(0)

    def step(self, t_s, state, ref, dt_s, thrust_n=None):
        if not (dt_s > 0 and math.isfinite(dt_s)):
            raise ParamError(f"dt_s must be > 0, got {dt_s}")
        return self._run(t_s, state, ref, thrust_n, float(dt_s))

    def _run(self, t_s, state, ref, thrust_n, dt):
        o = cascade_kernel(t_s, state.p_ned_m, state.v_ned_m_s, state.q, state.omega_rad_s, ref.p, ref.v, ref.a,
                           ref.j, ref.s, ref.yaw_rad, ref.yaw_rate_rad_s, ref.yaw_acc_rad_s2, thrust_arg(thrust_n),
                           self.theta, self._P, self._M, dt)
        r = o.reshape(())  # 0-d: r[name] is the field itself
        return baseline_output(self, t_s, r, {"tilt_limited": float(r["tilt_limited"]),
                                              "i_vel": r["i_vel"], "i_rate": r["i_rate"]})


def baseline_output(ctl, t_s, r, internals: dict) -> ControlOutput:
    """ControlOutput of a baseline's 0-d output record ``r``; on invalid input only the flag in
    internals. ``r[name]`` is a view of the record's fresh storage, so nothing is copied."""
    if r["invalid_input"]:
        ctl.last_invalid_reason = REASONS[int(r["reason"])]
        internals = {"invalid_input": 1.0}
        t_s = float(t_s) if math.isfinite(t_s) else 0.0
    else:
        internals["invalid_input"] = 0.0
    return ControlOutput(t_s, float(r["thrust_n"]), r["torque_nm"], r["q_d"], r["omega_cmd"],
                         r["mu_d"], internals)


def build(vehicle: VehicleParams, gains: Mapping, options: ControllerOptions = ControllerOptions()) -> CascadeController:
    return CascadeController(vehicle, from_mapping(CascadeGains, gains, "cascade gains"), options)


register(ControllerKind.CASCADE, "sitl_ctl.control.cascade:build", "cascade-default")
