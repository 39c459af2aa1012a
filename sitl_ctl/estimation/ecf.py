"""Explicit complementary filter on unit quaternions: Mahony, Hamel & Pflimlin (IEEE TAC
2008), "Nonlinear complementary filters on the special orthogonal group", the thesis's
ref. [27] (used in 1.4 and 2.1 to estimate attitude from a 6-axis IMU and a magnetometer).

Project convention (frames.py): Q body -> NED, scalar first; R(Q) inertial -> body (2.30),
so a NED direction v0 is seen in body axes as v̂ = R(Q̂) v0. [27]'s R̂ is body -> inertial,
i.e. R(Q̂)^T here. With measured body directions v_i and their estimates v̂_i:

    omega_mes = sum_i k_i v_i x v̂_i                    ([27] (32c), quaternion form (48a))
    Q̂'      = 1/2 Q̂ ⊙ [0, Omega_y - b̂ + k_P omega_mes]  ([27] (48b), cf. (4.3))
    b̂'      = -k_I omega_mes                           ([27] (32b), (48c))

Directions used:
- accelerometer: v_a = -(f - R(Q̂) a_c) / |f - R(Q̂) a_c|, the measured "down" (the
  specific force f reads -g e3 when level at rest); v̂_a = R(Q̂) e3. a_c is an optional
  estimate of the translational acceleration (NED; zero = [27]'s assumption that the
  accelerometer sees gravity only). Gate: |f| outside [acc_gate_lo_g, acc_gate_hi_g] g
  skips the accelerometer term for that sample (counted).
- magnetometer: the measured direction is taken to NED once, when the sample arrives,
  with the estimate at the sample's own time (propagated from the last IMU sample with its
  rate): h = R(Q̂)^T m / |m|, so a magnetometer slower than the IMU is not used stale in
  the wrong body axes. With f0 the reference field direction (NED),
  R(Q̂)^T (m x v̂_m) = h x f0, so the body term is R(Q̂) (h x f0):
  * ``MAG_FULL``: [27]'s form, the whole field vector (roll and pitch see any field error);
  * ``MAG_HORIZONTAL`` (default): h and f0 projected on the horizontal plane first, so the
    error h_h x f0_h is along e3 and the correction is a rotation about the estimated
    vertical: the magnetometer moves yaw only (motor currents disturb it; the same choice
    as PX4's attitude_estimator_q). Its weight k_mag de-weights it; ``MAG_OFF`` removes it.
    Known cost: a tilt error eps of the estimate leaks into heading as up to eps tan(I)
    (I = inclination, 73.9 deg at Thunder Bay: x3.5), e.g. from an accelerometer bias.
- external aiding: a direction error e (NED, v x v̂ form) computed elsewhere enters as
  k_aid R(Q̂) e (estimator.py's GPS-aided gravity direction uses it).

Discretisation (choices): the shell holds the mean of the previous and the current gyro
sample over dt (trapezoid; the last sample alone lags by |omega| dt / 2) and the kernel
propagates the quaternion with exact exponentials Q̂ ⊙ [cos(|θ|/2), sin(|θ|/2) θ/|θ|]:
first the gyro, θ = (Omega_y - b̂) dt, then the correction, θ = k_P omega_mes dt, with
omega_mes computed on the predicted estimate so that the measurements of t_k meet the
estimate of t_k (using the estimate of t_k-1, as ahrs does, makes a spurious correction of
|omega| dt per sample); then normalised. b̂ is updated by explicit Euler with omega_mes of
the step and clipped to |b̂_i| <= bias_max (a bounded adaptive estimate).
Initialisation: TRIAD from the first valid accelerometer and magnetometer samples
(accelerometer only, yaw 0, when the magnetometer is off), then a fast start: k_P =
k_p_init and k_I = 0 for init_fast_s (a choice, not in [27]), without external aiding.
[27]'s equation numbers are as the ahrs package's source cites them.

``ecf_update`` is the pure kernel (numba): new arrays out, the caller's never written.
``ExplicitComplementaryFilter`` is the shell: validation, counting of rejected input,
initialisation, the magnetometer's NED direction, and storage. Its per-sample logic once
initialised is compiled too (``ecf_step_imu``, ``ecf_step_mag``, on the shell's packed
state ``st``/``cnt``), so that live flight, replay and the simulator's fast path
(sim/sensor_loop.py) run the same code; the TRIAD initialisation stays numpy.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from sitl_ctl._jit import jit
from sitl_ctl.frames import R_ib, euler_to_q, q_canonical, qmul, qrotate_body_to_ned
from sitl_ctl.params import require
from sitl_ctl.records import ImuSample, MagSample

__all__ = [
    "MagMode",
    "EcfParams",
    "ecf_update",
    "ecf_update_reference",
    "mag_to_ned",
    "q_propagate",
    "q_from_R_ib",
    "triad_q",
    "ExplicitComplementaryFilter",
    "REJ_DT",
    "REJ_GYRO",
    "REJ_ACCEL",
]

# Flags returned by the kernel (bit mask).
REJ_DT = 1  # dt not finite, <= 0 or > dt_max: nothing done
REJ_GYRO = 2  # gyro not finite: nothing done
REJ_ACCEL = 4  # accelerometer not finite or outside the gate: no accelerometer term


class MagMode(IntEnum):
    OFF = 0
    FULL = 1
    HORIZONTAL = 2


@dataclass(frozen=True, slots=True)
class EcfParams:
    """Gains and guards of the ECF. k_P and k_I default to [27]'s experiments (1, 0.3)."""

    k_p: float = 1.0  # rad/s per unit omega_mes, [27] (48b)
    k_i: float = 0.3  # [27] (48c)
    k_acc: float = 1.0  # weight of the accelerometer direction, k_1 of (32c)
    k_mag: float = 1.0  # weight of the magnetometer direction, k_2 of (32c)
    mag_mode: str = "horizontal"  # "horizontal" (yaw only), "full" ([27]), "off"
    # Reference field NED (any unit, direction only). None: the World Magnetic Model at the
    # vehicle, set by the StateEstimator (estimation/magfield.py); until it is known the
    # reference is magnetic north, horizontal (1, 0, 0), and "full" runs as "horizontal" (an
    # unknown inclination must not pull roll and pitch). A value here overrides the model.
    mag_field_ned: tuple[float, float, float] | None = None
    bias_max_rad_s: float = 0.2  # |b̂_i| bound (11 deg/s: far above a MEMS gyro's residual)
    acc_gate_lo_g: float = 0.5
    acc_gate_hi_g: float = 2.0
    g_m_s2: float = 9.81
    dt_max_s: float = 0.1  # a longer IMU gap is not integrated (the next sample restarts)
    mag_timeout_s: float = 0.5  # a magnetometer direction older than this is not used
    init_wait_mag_s: float = 0.5  # wait this long for a magnetometer before initialising without
    # Fast start: for init_fast_s after initialisation k_P is k_p_init and k_I is 0, so the
    # single-sample TRIAD error is averaged away in ~1/k_p_init s without winding b̂.
    k_p_init: float = 10.0
    init_fast_s: float = 1.0

    def __post_init__(self) -> None:
        for name in ("k_p", "k_i", "k_acc", "k_mag"):
            v = getattr(self, name)
            require(math.isfinite(v) and v >= 0, f"{name} must be >= 0, got {v}")
        require(self.mag_mode in ("horizontal", "full", "off"),
                f"mag_mode must be 'horizontal', 'full' or 'off', got {self.mag_mode!r}")
        if self.mag_field_ned is not None:
            require(len(self.mag_field_ned) == 3 and all(math.isfinite(c) for c in self.mag_field_ned),
                    "mag_field_ned needs three finite values")
            f = np.array(self.mag_field_ned, dtype=float)
            require(np.linalg.norm(f) > 0, "mag_field_ned must not be zero")
            if self.mag_mode == "horizontal":
                require(math.hypot(f[0], f[1]) > 1e-3 * np.linalg.norm(f),
                        "mag_field_ned has no horizontal part (magnetic pole): use mag_mode 'off'")
        require(self.bias_max_rad_s > 0, "bias_max_rad_s must be > 0")
        require(0 < self.acc_gate_lo_g < 1 < self.acc_gate_hi_g,
                "the accelerometer gate must bracket 1 g: 0 < acc_gate_lo_g < 1 < acc_gate_hi_g")
        require(self.g_m_s2 > 0, "g_m_s2 must be > 0")
        require(math.isfinite(self.k_p_init) and self.k_p_init >= 0 and self.init_fast_s >= 0,
                "k_p_init and init_fast_s must be >= 0")
        require(self.dt_max_s > 0 and self.mag_timeout_s > 0 and self.init_wait_mag_s >= 0,
                "dt_max_s and mag_timeout_s must be > 0, init_wait_mag_s >= 0")

    @property
    def mag_mode_enum(self) -> MagMode:
        return {"off": MagMode.OFF, "full": MagMode.FULL, "horizontal": MagMode.HORIZONTAL}[self.mag_mode]

    @property
    def mag_field_unit_ned(self) -> np.ndarray:
        """The configured reference direction; magnetic north (1, 0, 0) when none is set."""
        if self.mag_field_ned is None:
            return np.array([1.0, 0.0, 0.0])
        f = np.array(self.mag_field_ned, dtype=float)
        return f / np.linalg.norm(f)

    @property
    def kernel_mag_mode(self) -> MagMode:
        """The mode the kernel runs before any reference field is set (see mag_field_ned)."""
        m = self.mag_mode_enum
        return MagMode.HORIZONTAL if (m is MagMode.FULL and self.mag_field_ned is None) else m


# ---------------------------------------------------------------------------------------
# Kernels
# ---------------------------------------------------------------------------------------


@jit
def q_propagate(q, w, dt):
    """Q ⊙ exp(1/2 [0, w] dt) (4.3) for a rate held over dt (dt may be negative)."""
    tx, ty, tz = w[0] * dt, w[1] * dt, w[2] * dt
    th = math.sqrt(tx * tx + ty * ty + tz * tz)
    c = math.cos(0.5 * th)
    s = 0.5 - th * th / 48.0 if th < 1e-6 else math.sin(0.5 * th) / th
    dq = np.empty(4)
    dq[0], dq[1], dq[2], dq[3] = c, tx * s, ty * s, tz * s
    return qmul(q, dq)  # (2.25)


@jit
def ecf_update(q, b, gyro, accel, dt, a_comp_ned, h_ned, use_mag, mag_mode, f0_ned,
               k_p, k_i, k_acc, k_mag, bias_max, g, acc_lo_g, acc_hi_g, dt_max, e_aid_ned, k_aid):
    """One ECF step. Returns (q_new(4), b_new(3), omega_mes(3), flags).

    q, b: current estimate; gyro, accel: body IMU sample; dt: time since the previous
    sample (s); a_comp_ned: translational acceleration estimate (NED, zeros = none);
    h_ned: measured magnetometer direction in NED (unit), used when use_mag; mag_mode
    1 = full, 2 = horizontal; f0_ned: reference field direction (unit, NED); e_aid_ned:
    an externally computed direction error v x v̂ expressed in NED (the GPS-aided gravity
    term of estimator.py), added as k_aid R(Q̂) e_aid_ned (zeros / k_aid = 0: none).
    """
    q_new = q.copy()
    b_new = b.copy()
    w_mes = np.zeros(3)
    if not (dt > 0.0) or not (dt <= dt_max):
        return q_new, b_new, w_mes, REJ_DT
    if not (math.isfinite(gyro[0]) and math.isfinite(gyro[1]) and math.isfinite(gyro[2])):
        return q_new, b_new, w_mes, REJ_GYRO
    flags = 0
    # Predict with the gyro over dt, Q̂- = Q̂ ⊙ exp(1/2 (Omega_y - b̂) dt) (4.3), so that the
    # measurements of t_k are compared with the estimate of t_k (not of t_k-1, which
    # would make a spurious correction of |omega| dt per step).
    qp = q_propagate(q, gyro - b, dt)
    # R(Q̂-) of (2.30), inertial -> body.
    R = R_ib(qp)
    r00, r01, r02 = R[0, 0], R[0, 1], R[0, 2]
    r10, r11, r12 = R[1, 0], R[1, 1], R[1, 2]
    r20, r21, r22 = R[2, 0], R[2, 1], R[2, 2]

    # Accelerometer direction: v_a = measured down, v̂_a = R(Q̂) e3 = third column.
    ax, ay, az = accel[0], accel[1], accel[2]
    an = math.sqrt(ax * ax + ay * ay + az * az)
    if not (math.isfinite(an) and an >= acc_lo_g * g and an <= acc_hi_g * g):
        flags |= REJ_ACCEL
    elif k_acc > 0.0:
        cx, cy, cz = a_comp_ned[0], a_comp_ned[1], a_comp_ned[2]
        # f - R(Q̂) a_c = -g R e3 (if a_c is the true acceleration)
        dx = -(ax - (r00 * cx + r01 * cy + r02 * cz))
        dy = -(ay - (r10 * cx + r11 * cy + r12 * cz))
        dz = -(az - (r20 * cx + r21 * cy + r22 * cz))
        dn = math.sqrt(dx * dx + dy * dy + dz * dz)
        if dn > 1e-9:
            dx, dy, dz = dx / dn, dy / dn, dz / dn
            # k_a v_a x v̂_a, (32c)
            w_mes[0] += k_acc * (dy * r22 - dz * r12)
            w_mes[1] += k_acc * (dz * r02 - dx * r22)
            w_mes[2] += k_acc * (dx * r12 - dy * r02)
        else:
            flags |= REJ_ACCEL

    # Magnetometer direction: body term R(Q̂) (h x f0), see the module docstring.
    if use_mag and k_mag > 0.0:
        hx, hy, hz = h_ned[0], h_ned[1], h_ned[2]
        fx, fy, fz = f0_ned[0], f0_ned[1], f0_ned[2]
        ex, ey, ez = 0.0, 0.0, 0.0
        if mag_mode == 2:
            hn = math.sqrt(hx * hx + hy * hy)
            fn = math.sqrt(fx * fx + fy * fy)
            if hn > 1e-9 and fn > 1e-9:
                ez = (hx * fy - hy * fx) / (hn * fn)
        elif mag_mode == 1:
            ex = hy * fz - hz * fy
            ey = hz * fx - hx * fz
            ez = hx * fy - hy * fx
        w_mes[0] += k_mag * (r00 * ex + r01 * ey + r02 * ez)
        w_mes[1] += k_mag * (r10 * ex + r11 * ey + r12 * ez)
        w_mes[2] += k_mag * (r20 * ex + r21 * ey + r22 * ez)

    # External (GPS-aided) direction error, NED -> body.
    if k_aid > 0.0:
        ex, ey, ez = e_aid_ned[0], e_aid_ned[1], e_aid_ned[2]
        w_mes[0] += k_aid * (r00 * ex + r01 * ey + r02 * ez)
        w_mes[1] += k_aid * (r10 * ex + r11 * ey + r12 * ez)
        w_mes[2] += k_aid * (r20 * ex + r21 * ey + r22 * ez)

    # Correct: Q̂ = Q̂- ⊙ exp(1/2 k_P omega_mes dt); with the prediction this is (48b),
    # Q̂' = 1/2 Q̂ ⊙ [0, Omega_y - b̂ + k_P omega_mes], split into two exact exponentials.
    qc = q_propagate(qp, k_p * w_mes, dt)
    nn = math.sqrt(qc[0] * qc[0] + qc[1] * qc[1] + qc[2] * qc[2] + qc[3] * qc[3])
    for i in range(4):
        q_new[i] = qc[i] / nn
    # b̂' = -k_I omega_mes, (48c), bounded
    for i in range(3):
        bi = b[i] - k_i * w_mes[i] * dt
        if bi > bias_max:
            bi = bias_max
        elif bi < -bias_max:
            bi = -bias_max
        b_new[i] = bi
    return q_new, b_new, w_mes, flags


def ecf_update_reference(q, b, gyro, accel, dt, a_comp_ned, h_ned, use_mag, mag_mode, f0_ned,
                         k_p, k_i, k_acc, k_mag, bias_max, g, acc_lo_g, acc_hi_g, dt_max, e_aid_ned, k_aid):
    """Readable numpy version of ``ecf_update`` (matrices, np.cross); tests hold them equal."""
    from sitl_ctl.frames import R_ib, qmul, q_from_axis_angle

    q, b = np.array(q, float), np.array(b, float)
    if not (dt > 0 and dt <= dt_max) or not np.all(np.isfinite(gyro)):
        return q, b, np.zeros(3), (REJ_DT if not (dt > 0 and dt <= dt_max) else REJ_GYRO)
    n0 = np.linalg.norm(np.asarray(gyro) - b)
    q_pred = qmul(q, q_from_axis_angle((np.asarray(gyro) - b) / n0, n0 * dt)) if n0 > 0 else q
    R = R_ib(q_pred)
    e3 = np.array([0.0, 0.0, 1.0])
    w_mes, flags = np.zeros(3), 0
    an = np.linalg.norm(accel)
    if not (np.isfinite(an) and acc_lo_g * g <= an <= acc_hi_g * g):
        flags |= REJ_ACCEL
    elif k_acc > 0:
        v_a = -(np.asarray(accel) - R @ a_comp_ned)
        v_a = v_a / np.linalg.norm(v_a)
        w_mes += k_acc * np.cross(v_a, R @ e3)  # (32c)
    if use_mag and k_mag > 0:
        h, f0 = np.asarray(h_ned, float), np.asarray(f0_ned, float)
        if mag_mode == MagMode.HORIZONTAL:
            h = np.array([h[0], h[1], 0.0]) / np.hypot(h[0], h[1])
            f0 = np.array([f0[0], f0[1], 0.0]) / np.hypot(f0[0], f0[1])
        # m x v̂_m with m = R h, v̂_m = R f0
        w_mes += k_mag * np.cross(R @ h, R @ f0)
    if k_aid > 0:
        w_mes += k_aid * (R @ np.asarray(e_aid_ned, float))
    omega = k_p * w_mes  # (48b): the gyro part is in q_pred
    n = np.linalg.norm(omega)
    dq = q_from_axis_angle(omega / n, n * dt) if n > 0 else np.array([1.0, 0, 0, 0])
    q_new = qmul(q_pred, dq)
    q_new /= np.linalg.norm(q_new)
    b_new = np.clip(b - k_i * w_mes * dt, -bias_max, bias_max)  # (48c)
    return q_new, b_new, w_mes, flags


@jit
def mag_to_ned(q, m):
    """R(Q)^T m / |m| (2.31): a body magnetometer direction in NED (m must be non-zero)."""
    x, y, z = m[0], m[1], m[2]
    n = math.sqrt(x * x + y * y + z * z)
    u = np.empty(3)
    u[0], u[1], u[2] = x / n, y / n, z / n
    return qrotate_body_to_ned(q, u)


def q_from_R_ib(R: np.ndarray) -> np.ndarray:
    """Q (q0 >= 0) whose R(Q) of (2.30) is R (inertial -> body); Shepperd's branch choice.

    From (2.30): R01 - R10 = 4 q0 q3, R12 - R21 = 4 q0 q1, R20 - R02 = 4 q0 q2.
    """
    t = np.trace(R)
    cand = [t, R[0, 0], R[1, 1], R[2, 2]]
    k = int(np.argmax(cand))
    if k == 0:
        s = 2.0 * math.sqrt(max(1.0 + t, 0.0))
        q = [0.25 * s, (R[1, 2] - R[2, 1]) / s, (R[2, 0] - R[0, 2]) / s, (R[0, 1] - R[1, 0]) / s]
    elif k == 1:
        s = 2.0 * math.sqrt(max(1.0 + 2 * R[0, 0] - t, 0.0))
        q = [(R[1, 2] - R[2, 1]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif k == 2:
        s = 2.0 * math.sqrt(max(1.0 + 2 * R[1, 1] - t, 0.0))
        q = [(R[2, 0] - R[0, 2]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(max(1.0 + 2 * R[2, 2] - t, 0.0))
        q = [(R[0, 1] - R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


def triad_q(accel_b: np.ndarray, mag_b: np.ndarray | None, f0_ned: np.ndarray) -> np.ndarray:
    """Q from one accelerometer and one magnetometer sample (TRIAD, gravity first).

    Body triad: t1 = down = -f/|f|, t2 = t1 x m / |.|, t3 = t1 x t2; NED triad: r1 = e3,
    r2 = e3 x f0 / |.|, r3 = r1 x r2. R(Q) = [t1 t2 t3][r1 r2 r3]^T maps r_i to t_i.
    Without a usable magnetometer (None, or parallel to gravity) the heading is north
    (yaw 0) and roll/pitch come from down = R(Q) e3 = [-sin th, sin ph cos th, cos ph cos th].
    """
    t1 = -np.asarray(accel_b, float)
    t1 = t1 / np.linalg.norm(t1)
    r1 = np.array([0.0, 0.0, 1.0])
    if mag_b is not None:
        m = np.asarray(mag_b, float)
        t2 = np.cross(t1, m)
        r2 = np.cross(r1, f0_ned)
        if np.linalg.norm(t2) > 1e-3 * np.linalg.norm(m) and np.linalg.norm(r2) > 1e-9:
            t2 = t2 / np.linalg.norm(t2)
            r2 = r2 / np.linalg.norm(r2)
            T = np.column_stack([t1, t2, np.cross(t1, t2)])
            Rr = np.column_stack([r1, r2, np.cross(r1, r2)])
            return q_from_R_ib(T @ Rr.T)
    roll = math.atan2(t1[1], t1[2])
    pitch = math.atan2(-t1[0], math.hypot(t1[1], t1[2]))
    return q_canonical(euler_to_q(roll, pitch, 0.0))


# ---------------------------------------------------------------------------------------
# Packed filter state and the compiled update steps (shared by every caller)
# ---------------------------------------------------------------------------------------
#
# The shell's state lives in one float64 array ``st`` (indices below) and its counters in
# one int64 array ``cnt``, so that the per-sample logic of ``update_imu``/``update_mag``
# (trapezoid gyro, fast start, aiding window, magnetometer timeout, counting) is one
# compiled function that both the record path (live flight, replay) and the simulator's
# batched fast path call: the two give the same numbers by construction.
ST_Q = 0  # Q̂ (4)
ST_B = 4  # b̂ (3)
ST_WMES = 7  # omega_mes of the last step (3)
ST_GYRO = 10  # previous accepted gyro sample (3)
ST_H = 13  # h = R(Q̂)^T m / |m|, the magnetometer direction in NED (3)
ST_HT = 16  # its time stamp
ST_TIMU = 17  # integration clock: time of the previous IMU sample (NaN before the first)
ST_TINIT = 18  # initialisation time
ST_EAID = 19  # external aiding error e (NED, 3)
ST_KAID = 22  # its weight (0 = none)
ST_AID_UNTIL = 23  # ... used until this time
ST_KACC_AIDED = 24  # the accelerometer's weight meanwhile
ST_ACOMP = 25  # a_c, translational acceleration to remove (NED, 3)
ST_T_IMU_OK = 28  # t_imu_s: last accepted IMU sample
ST_T_MAG = 29  # t_mag_s: last accepted magnetometer sample
ST_INIT = 30  # 1.0 once initialised
ST_SIZE = 31
# counters
CNT_IMU_DT, CNT_GYRO, CNT_ACCEL, CNT_MAG, CNT_OK_IMU, CNT_OK_MAG = 0, 1, 2, 3, 4, 5
# constants K: gains as ecf_update takes them, then the shell's own
K_KP, K_KI, K_KACC, K_KMAG, K_BMAX, K_G, K_LO, K_HI, K_DTMAX = range(9)
K_KP_INIT, K_FAST_S, K_MAG_TIMEOUT, K_MODE, K_F0 = 9, 10, 11, 12, 13  # K_F0: 3 values
K_SIZE = 16


def ecf_constants(p: EcfParams) -> np.ndarray:
    """The K array of ``ecf_step_imu``/``ecf_step_mag`` for the parameters ``p``."""
    f0 = p.mag_field_unit_ned
    return np.array([p.k_p, p.k_i, p.k_acc, p.k_mag, p.bias_max_rad_s, p.g_m_s2, p.acc_gate_lo_g,
                     p.acc_gate_hi_g, p.dt_max_s, p.k_p_init, p.init_fast_s, p.mag_timeout_s,
                     float(int(p.kernel_mag_mode)), f0[0], f0[1], f0[2]], dtype=float)


@jit
def _finite_vec3(v):
    return math.isfinite(v[0]) and math.isfinite(v[1]) and math.isfinite(v[2])


@jit
def ecf_step_imu(st, K, cnt, t, gyro, accel):
    """``update_imu`` of an initialised filter on the packed state ``st`` (updated in place;
    it is the shell's own storage). gyro/accel: (3,) float arrays, NaN where invalid.
    Returns True when the sample was used; rejections are counted in ``cnt``."""
    t_prev = st[ST_TIMU]
    if not math.isfinite(t) or (t_prev == t_prev and t <= t_prev):
        cnt[CNT_IMU_DT] += 1
        return False
    if not _finite_vec3(gyro):
        cnt[CNT_GYRO] += 1
        return False
    dt = t - t_prev
    mode = int(K[K_MODE])
    use_mag = mode != 0 and (t - st[ST_HT]) <= K[K_MAG_TIMEOUT]
    acc_in = accel if _finite_vec3(accel) else np.full(3, np.nan)
    # The rate held over [t_k-1, t_k] is the mean of the two samples (trapezoid): the last
    # sample alone would lag the attitude by |omega| dt / 2.
    g_mean = 0.5 * (st[ST_GYRO:ST_GYRO + 3] + gyro)
    fast = t - st[ST_TINIT] <= K[K_FAST_S]
    k_p, k_i = (K[K_KP_INIT], 0.0) if fast else (K[K_KP], K[K_KI])
    k_acc = K[K_KACC]
    # external aiding is delayed (GPS): not during the high-gain fast start
    k_aid = 0.0
    if st[ST_KAID] > 0.0 and t <= st[ST_AID_UNTIL] and not fast:
        k_acc, k_aid = st[ST_KACC_AIDED], st[ST_KAID]
    q, b, w, flags = ecf_update(st[ST_Q:ST_Q + 4], st[ST_B:ST_B + 3], g_mean, acc_in, dt,
                                st[ST_ACOMP:ST_ACOMP + 3], st[ST_H:ST_H + 3], use_mag, mode,
                                K[K_F0:K_F0 + 3], k_p, k_i, k_acc, K[K_KMAG], K[K_BMAX], K[K_G],
                                K[K_LO], K[K_HI], K[K_DTMAX], st[ST_EAID:ST_EAID + 3], k_aid)
    if flags & REJ_DT:  # a gap longer than dt_max: restart the integration here
        cnt[CNT_IMU_DT] += 1
        st[ST_TIMU] = t
        return False
    if flags & REJ_ACCEL:
        cnt[CNT_ACCEL] += 1
    st[ST_Q:ST_Q + 4] = q
    st[ST_B:ST_B + 3] = b
    st[ST_WMES:ST_WMES + 3] = w
    st[ST_TIMU] = t
    st[ST_T_IMU_OK] = t
    st[ST_GYRO:ST_GYRO + 3] = gyro
    cnt[CNT_OK_IMU] += 1
    return True


@jit
def ecf_step_mag(st, K, cnt, t, m):
    """``update_mag`` on the packed state: check, then (once initialised and the
    magnetometer is on) h = R(Q̂(t))^T m / |m| with the estimate propagated from the last IMU
    sample to the magnetometer's own time (over at most dt_max). Returns True if used."""
    if not (_finite_vec3(m) and math.isfinite(t)) or not (math.sqrt(m[0] * m[0] + m[1] * m[1] + m[2] * m[2]) > 1e-12) \
            or t < st[ST_T_MAG]:
        cnt[CNT_MAG] += 1
        return False
    st[ST_T_MAG] = t
    if st[ST_INIT] != 0.0 and int(K[K_MODE]) != 0:
        q_m = st[ST_Q:ST_Q + 4]
        t_imu = st[ST_TIMU]
        if t_imu == t_imu:
            dt_max = K[K_DTMAX]
            lead = min(max(t - t_imu, -dt_max), dt_max)
            if lead != 0.0:
                q_m = q_propagate(q_m, st[ST_GYRO:ST_GYRO + 3] - st[ST_B:ST_B + 3], lead)
        st[ST_H:ST_H + 3] = mag_to_ned(q_m, m)
        st[ST_HT] = t
    cnt[CNT_OK_MAG] += 1
    return True


# ---------------------------------------------------------------------------------------
# Shell
# ---------------------------------------------------------------------------------------


_NAN3 = np.full(3, np.nan)


def _finite3(v) -> np.ndarray | None:
    try:
        a = np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        return None
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        return None
    return a


def as_vec3(v) -> np.ndarray:
    """v as a (3,) float64 array for the compiled steps; NaNs when it is not three numbers
    (the step then rejects it). A float64 (3,) array passes through uncopied."""
    if type(v) is np.ndarray and v.dtype == np.float64 and v.shape == (3,):
        return v
    try:
        a = np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        return _NAN3
    return a if a.shape == (3,) else _NAN3


def _vec_property(i: int, n: int, doc: str):
    def get(self):
        return self.st[i:i + n]

    def set_(self, v):
        self.st[i:i + n] = v

    return property(get, set_, doc=doc)


def _scalar_property(i: int, doc: str):
    def get(self):
        return float(self.st[i])

    def set_(self, v):
        self.st[i] = v

    return property(get, set_, doc=doc)


class ExplicitComplementaryFilter:
    """Stateful shell around ``ecf_update``: rates come from the samples' timestamps.

    ``update_imu(ImuSample)`` and ``update_mag(MagSample)`` return True when the sample was
    used. Rejected input (non-finite, zero, outside the accelerometer gate, out-of-order
    time stamps) is counted in ``rejected`` and leaves the estimate as it was.

    State: ``st`` (layout ``ST_*``) and ``cnt`` (``CNT_*``); ``q``, ``bias``, ``gyro``,
    ``omega_mes``, ``a_comp_ned`` are views into ``st`` (copy them to keep a value).
    """

    q = _vec_property(ST_Q, 4, "Q̂ (view into st)")
    bias = _vec_property(ST_B, 3, "b̂ (view into st)")
    omega_mes = _vec_property(ST_WMES, 3, "omega_mes of the last step (view)")
    gyro = _vec_property(ST_GYRO, 3, "latest accepted gyro sample (view)")
    a_comp_ned = _vec_property(ST_ACOMP, 3, "accelerometer compensation a_c, NED (view)")
    t_imu_s = _scalar_property(ST_T_IMU_OK, "time of the latest accepted IMU sample")
    t_mag_s = _scalar_property(ST_T_MAG, "time of the latest accepted magnetometer sample")
    _aid_until = _scalar_property(ST_AID_UNTIL, "external aiding is used until this time")

    def __init__(self, params: EcfParams | None = None) -> None:
        self.params = params or EcfParams()
        p = self.params
        self._f0 = p.mag_field_unit_ned
        self._mode = int(p.mag_mode_enum)
        self.K = ecf_constants(p)
        self.reset()

    def reset(self) -> None:
        st = np.zeros(ST_SIZE)
        st[ST_Q] = 1.0
        st[ST_HT] = -math.inf
        st[ST_TIMU] = math.nan
        st[ST_TINIT] = -math.inf
        st[ST_AID_UNTIL] = -math.inf
        st[ST_T_IMU_OK] = -math.inf
        st[ST_T_MAG] = -math.inf
        self.st = st
        self.cnt = np.zeros(6, dtype=np.int64)
        self._mag_body: np.ndarray | None = None  # latest raw direction, before initialisation
        self._t_first_imu: float | None = None

    @property
    def initialised(self) -> bool:
        return self.st[ST_INIT] != 0.0

    @property
    def rejected(self) -> dict[str, int]:
        c = self.cnt
        return {"imu_dt": int(c[CNT_IMU_DT]), "gyro": int(c[CNT_GYRO]), "accel": int(c[CNT_ACCEL]),
                "mag": int(c[CNT_MAG])}

    @property
    def accepted(self) -> dict[str, int]:
        return {"imu": int(self.cnt[CNT_OK_IMU]), "mag": int(self.cnt[CNT_OK_MAG])}

    def set_aiding(self, e_aid_ned, k_aid: float, valid_until_s: float, k_acc_while_aided: float = 0.0) -> None:
        """An external direction error (NED, v x v̂ form) used with weight k_aid until
        ``valid_until_s``; meanwhile the accelerometer's own term has k_acc_while_aided."""
        e = _finite3(e_aid_ned)
        if e is None or not (math.isfinite(k_aid) and k_aid >= 0) or not math.isfinite(valid_until_s):
            self.st[ST_KAID] = 0.0
            return
        st = self.st
        st[ST_EAID:ST_EAID + 3] = e
        st[ST_KAID], st[ST_AID_UNTIL] = float(k_aid), float(valid_until_s)
        st[ST_KACC_AIDED] = float(k_acc_while_aided)

    def set_accel_compensation(self, a_ned_m_s2) -> None:
        """Translational acceleration (NED) to remove from the accelerometer; zeros = none."""
        a = _finite3(a_ned_m_s2)
        self.st[ST_ACOMP:ST_ACOMP + 3] = a if a is not None else 0.0

    @property
    def reference_field_unit_ned(self) -> np.ndarray:
        """The reference field direction f0 (NED) in use."""
        return self._f0.copy()

    def set_reference_field(self, f_ned) -> bool:
        """Use the field ``f_ned`` (NED, any unit) as f0 from now on (the World Magnetic Model
        at the vehicle, magfield.py). Returns False, changing nothing, for a field without a
        usable direction or with no horizontal part where the mode needs one.

        An initialised estimate was heading-referenced to the old f0: it is turned about the
        NED vertical by the change of declination (the angle between the horizontal parts),
        and so is the stored magnetometer direction, so that the new reference does not show
        up as a yaw error for k_P and k_I to work off (k_I would wind b̂_z meanwhile).
        """
        f = _finite3(f_ned)
        if f is None or not np.linalg.norm(f) > 0:
            return False
        mode = int(self.params.mag_mode_enum)
        if mode != MagMode.OFF and math.hypot(f[0], f[1]) <= 1e-3 * np.linalg.norm(f):
            return False
        f = f / np.linalg.norm(f)
        dpsi = math.atan2(f[1], f[0]) - math.atan2(self._f0[1], self._f0[0])
        st = self.st
        if self.initialised and dpsi != 0.0:
            qz = np.array([math.cos(0.5 * dpsi), 0.0, 0.0, math.sin(0.5 * dpsi)])  # about NED e3
            st[ST_Q:ST_Q + 4] = qmul(qz, st[ST_Q:ST_Q + 4])
            c, s_ = math.cos(dpsi), math.sin(dpsi)
            h = st[ST_H:ST_H + 3].copy()
            st[ST_H], st[ST_H + 1] = c * h[0] - s_ * h[1], s_ * h[0] + c * h[1]
        self._f0 = f
        self.K[K_F0:K_F0 + 3] = f
        self.K[K_MODE] = float(mode)
        return True

    # Magnetometer -------------------------------------------------------------------
    def update_mag(self, s: MagSample) -> bool:
        m = as_vec3(s.field_body)
        ok = ecf_step_mag(self.st, self.K, self.cnt, float(s.t_s), m)
        if ok and not self.initialised:
            self._mag_body = m / np.linalg.norm(m)  # for the TRIAD initialisation
        return ok

    # IMU ----------------------------------------------------------------------------
    def _try_initialise(self, t: float, accel: np.ndarray) -> bool:
        p = self.params
        use_mag = self._mode != MagMode.OFF and p.k_mag > 0
        if self._t_first_imu is None:
            self._t_first_imu = t
        if use_mag and self._mag_body is None and t - self._t_first_imu < p.init_wait_mag_s:
            return False  # wait a little for the magnetometer
        mag = self._mag_body if use_mag else None
        st = self.st
        st[ST_Q:ST_Q + 4] = triad_q(accel, mag, self._f0)
        if mag is not None:
            st[ST_H:ST_H + 3] = mag_to_ned(st[ST_Q:ST_Q + 4], mag)
            st[ST_HT] = st[ST_T_MAG]
        st[ST_INIT] = 1.0
        st[ST_TINIT] = t
        return True

    def _gate_fails(self, accel: np.ndarray) -> bool:
        p = self.params
        an = float(np.linalg.norm(accel))
        return not (p.acc_gate_lo_g * p.g_m_s2 <= an <= p.acc_gate_hi_g * p.g_m_s2)

    def update_imu(self, s: ImuSample) -> bool:
        if self.st[ST_INIT] != 0.0:
            return ecf_step_imu(self.st, self.K, self.cnt, float(s.t_s), as_vec3(s.gyro_rad_s),
                                as_vec3(s.accel_m_s2))
        return self._update_imu_uninitialised(s)

    def _update_imu_uninitialised(self, s: ImuSample) -> bool:
        st = self.st
        t = float(s.t_s)
        gyro = _finite3(s.gyro_rad_s)
        accel = _finite3(s.accel_m_s2)
        t_prev = st[ST_TIMU]
        if not math.isfinite(t) or (not math.isnan(t_prev) and t <= t_prev):
            self.cnt[CNT_IMU_DT] += 1
            return False
        if gyro is None:
            self.cnt[CNT_GYRO] += 1
            return False
        if accel is None or self._gate_fails(accel):
            self.cnt[CNT_ACCEL] += 1
            return False
        if not self._try_initialise(t, accel):
            return False  # waiting for the magnetometer: not a rejection
        st[ST_TIMU] = t
        st[ST_T_IMU_OK] = t
        st[ST_GYRO:ST_GYRO + 3] = gyro
        self.cnt[CNT_OK_IMU] += 1
        return True

    @property
    def omega_rad_s(self) -> np.ndarray:
        """omega = gyro - b̂ from the latest accepted IMU sample."""
        return self.st[ST_GYRO:ST_GYRO + 3] - self.st[ST_B:ST_B + 3]
