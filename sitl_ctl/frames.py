"""The project's one quaternion / rotation convention (thesis 2.2).

- Q = [q0, q1, q2, q3], scalar first, Hamilton product (2.25), unit norm (2.23).
- R(Q) is the rotation inertial -> body (2.30); R(Q)^T is body -> inertial (2.31), so a
  body vector v_b maps to NED as R(Q)^T v_b = Q ⊙ [0, v_b] ⊙ Q^-1. This is the same
  quaternion MAVLink's ATTITUDE_QUATERNION carries (w, x, y, z; body -> NED).
- Euler angles are ZYX (yaw psi, pitch theta, roll phi), (2.11)-(2.12), (2.28)-(2.29).
- The attitude error is Q_e = Q_d^-1 ⊙ Q (2.26), (4.7).

Every function takes float64 arrays and returns new arrays: the caller's arrays are never
modified. They are written in scalar arithmetic so that numba compiles them (see _jit.py);
tests hold them against scipy.spatial.transform.Rotation after mapping conventions.
"""
from __future__ import annotations

import math

import numpy as np

from sitl_ctl._jit import jit

__all__ = [
    "Q_IDENTITY",
    "qmul",
    "qinv",
    "qerr",
    "qnormalize",
    "qrotate_body_to_ned",
    "qrotate_ned_to_body",
    "R_ib",
    "R_bi",
    "skew",
    "euler_to_q",
    "q_to_euler",
    "q_to_euler_rows",
    "q_from_axis_angle",
    "q_log",
    "q_canonical",
    "q_nearest",
]

Q_IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])


@jit
def qmul(p, q):
    """Hamilton product P ⊙ Q, (2.25)."""
    p0, p1, p2, p3 = p[0], p[1], p[2], p[3]
    q0, q1, q2, q3 = q[0], q[1], q[2], q[3]
    out = np.empty(4)
    out[0] = p0 * q0 - p1 * q1 - p2 * q2 - p3 * q3
    out[1] = q0 * p1 + p0 * q1 + (p2 * q3 - p3 * q2)
    out[2] = q0 * p2 + p0 * q2 + (p3 * q1 - p1 * q3)
    out[3] = q0 * p3 + p0 * q3 + (p1 * q2 - p2 * q1)
    return out


@jit
def qinv(q):
    """Inverse of a unit quaternion, (2.21): [q0, -q]."""
    out = np.empty(4)
    out[0] = q[0]
    out[1] = -q[1]
    out[2] = -q[2]
    out[3] = -q[3]
    return out


@jit
def qerr(q_d, q):
    """Attitude error Q_e = Q_d^-1 ⊙ Q, (4.7) and (A.11)-(A.12) (Q_d ⊙ Q_e = Q).

    Slip: the component rows printed under (4.7) are those of Q^-1 ⊙ Q_d (the roles of P
    and Q in (2.26) swapped); their vector part is the negative of Q_d^-1 ⊙ Q. The
    derivation of (4.8) and Appendix A use Q_d^-1 ⊙ Q, which is what this returns.
    """
    d0, d1, d2, d3 = q_d[0], q_d[1], q_d[2], q_d[3]
    q0, q1, q2, q3 = q[0], q[1], q[2], q[3]
    out = np.empty(4)
    out[0] = d0 * q0 + d1 * q1 + d2 * q2 + d3 * q3
    out[1] = d0 * q1 - q0 * d1 - d2 * q3 + d3 * q2
    out[2] = d0 * q2 - q0 * d2 - d3 * q1 + d1 * q3
    out[3] = d0 * q3 - q0 * d3 - d1 * q2 + d2 * q1
    return out


@jit
def qnormalize(q):
    """Q / ||Q|| (2.22)-(2.23); a zero or non-finite input gives the identity."""
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    out = np.empty(4)
    if not (n > 1e-12) or not math.isfinite(n):
        out[0] = 1.0
        out[1] = 0.0
        out[2] = 0.0
        out[3] = 0.0
        return out
    inv = 1.0 / n
    out[0] = q[0] * inv
    out[1] = q[1] * inv
    out[2] = q[2] * inv
    out[3] = q[3] * inv
    return out


@jit
def q_canonical(q):
    """Same rotation with q0 >= 0 (Q and -Q are one attitude)."""
    out = q.copy()
    if q[0] < 0.0:
        out[0] = -q[0]
        out[1] = -q[1]
        out[2] = -q[2]
        out[3] = -q[3]
    return out


@jit
def q_nearest(q, q_ref):
    """The sign of Q on ``q_ref``'s side, Q . Q_ref >= 0 (Q and -Q are one attitude, (2.22)):
    ``q`` itself, or -Q. An error Q_ref^-1 ⊙ Q (4.7) of this Q has q_e0 >= 0, the short way
    round; with the other sign its vector part points the long way, and a law built on it
    turns the vehicle away from Q_ref (an autopilot's Q changes sign with each full turn of
    yaw: PX4 SIH tilted past 60 deg within 0.7 s of an engage so)."""
    if q_ref[0] * q[0] + q_ref[1] * q[1] + q_ref[2] * q[2] + q_ref[3] * q[3] < 0.0:
        return -q
    return q


@jit
def R_ib(q):
    """Rotation matrix inertial -> body, R(Q) of (2.30)."""
    q0, q1, q2, q3 = q[0], q[1], q[2], q[3]
    R = np.empty((3, 3))
    R[0, 0] = 1.0 - 2.0 * (q2 * q2 + q3 * q3)
    R[0, 1] = 2.0 * (q0 * q3 + q1 * q2)
    R[0, 2] = 2.0 * (q1 * q3 - q0 * q2)
    R[1, 0] = 2.0 * (q1 * q2 - q0 * q3)
    R[1, 1] = 1.0 - 2.0 * (q1 * q1 + q3 * q3)
    R[1, 2] = 2.0 * (q0 * q1 + q2 * q3)
    R[2, 0] = 2.0 * (q0 * q2 + q1 * q3)
    R[2, 1] = 2.0 * (q2 * q3 - q0 * q1)
    R[2, 2] = 1.0 - 2.0 * (q1 * q1 + q2 * q2)
    return R


@jit
def R_bi(q):
    """Rotation matrix body -> inertial, R(Q)^T of (2.31)."""
    return R_ib(q).T.copy()


@jit
def qrotate_body_to_ned(q, v_b):
    """R(Q)^T v_b (2.31), without building the matrix."""
    q0, q1, q2, q3 = q[0], q[1], q[2], q[3]
    x, y, z = v_b[0], v_b[1], v_b[2]
    # t = 2 q x v ; v' = v + q0 t + q x t
    tx = 2.0 * (q2 * z - q3 * y)
    ty = 2.0 * (q3 * x - q1 * z)
    tz = 2.0 * (q1 * y - q2 * x)
    out = np.empty(3)
    out[0] = x + q0 * tx + (q2 * tz - q3 * ty)
    out[1] = y + q0 * ty + (q3 * tx - q1 * tz)
    out[2] = z + q0 * tz + (q1 * ty - q2 * tx)
    return out


@jit
def qrotate_ned_to_body(q, v_n):
    """R(Q) v_n (2.30)."""
    return qrotate_body_to_ned(qinv(q), v_n)


@jit
def skew(w):
    """S(w) of (4.6): S(a) b = a x b."""
    S = np.zeros((3, 3))
    S[0, 1] = -w[2]
    S[0, 2] = w[1]
    S[1, 0] = w[2]
    S[1, 2] = -w[0]
    S[2, 0] = -w[1]
    S[2, 1] = w[0]
    return S


@jit
def euler_to_q(roll, pitch, yaw):
    """ZYX Euler angles (rad) -> Q, (2.28)."""
    cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
    cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
    cy, sy = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
    out = np.empty(4)
    out[0] = cr * cp * cy + sr * sp * sy
    out[1] = -cr * sp * sy + sr * cp * cy
    out[2] = cr * sp * cy + sr * cp * sy
    out[3] = cr * cp * sy - sr * sp * cy
    return out


@jit
def q_to_euler(q):
    """Q -> (roll, pitch, yaw) in rad, (2.29). Pitch is clipped into asin's domain."""
    q0, q1, q2, q3 = q[0], q[1], q[2], q[3]
    out = np.empty(3)
    out[0] = math.atan2(2.0 * (q0 * q1 + q2 * q3), 1.0 - 2.0 * (q1 * q1 + q2 * q2))
    s = 2.0 * (q0 * q2 - q3 * q1)
    if s > 1.0:
        s = 1.0
    elif s < -1.0:
        s = -1.0
    out[1] = math.asin(s)
    out[2] = math.atan2(2.0 * (q0 * q3 + q1 * q2), 1.0 - 2.0 * (q2 * q2 + q3 * q3))
    return out


def q_to_euler_rows(q: np.ndarray) -> np.ndarray:
    """(N, 4) -> (N, 3) roll, pitch, yaw of (2.29), for logs and plots: ``q_to_euler`` of
    each row, the same bits. Not numpy's vectorised arctan2/arcsin: on a CPU with AVX-512
    those take SIMD paths whose last bit differs from the C library's, and a log's angles
    would depend on the machine that wrote it."""
    return _euler_rows(np.ascontiguousarray(np.asarray(q, dtype=float).reshape(-1, 4)))


@jit
def _euler_rows(q):
    out = np.empty((q.shape[0], 3))
    for i in range(q.shape[0]):
        out[i] = q_to_euler(q[i])
    return out


@jit
def q_from_axis_angle(axis, angle):
    """(2.20): [cos(mu/2), k sin(mu/2)] for a rotation ``angle`` about unit ``axis``."""
    n = math.sqrt(axis[0] ** 2 + axis[1] ** 2 + axis[2] ** 2)
    out = np.empty(4)
    out[0] = math.cos(0.5 * angle)
    if n < 1e-15:
        out[1] = 0.0
        out[2] = 0.0
        out[3] = 0.0
        return out
    s = math.sin(0.5 * angle) / n
    out[1] = axis[0] * s
    out[2] = axis[1] * s
    out[3] = axis[2] * s
    return out


@jit
def q_log(q):
    """Rotation vector (axis * angle, rad) of Q, taking the short way (angle <= pi)."""
    qc = q_canonical(q)
    v = math.sqrt(qc[1] ** 2 + qc[2] ** 2 + qc[3] ** 2)
    out = np.zeros(3)
    if v < 1e-15:
        return out
    angle = 2.0 * math.atan2(v, qc[0])
    out[0] = qc[1] / v * angle
    out[1] = qc[2] / v * angle
    out[2] = qc[3] / v * angle
    return out
