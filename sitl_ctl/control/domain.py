"""The input domain every controller accepts; outside it a controller emits its safe output.

One meaning of "invalid input" for the four controllers: the state, the reference, the given
thrust or the adaptive estimates are not finite, Q is not a unit quaternion (|Q| outside
(0.5, 1.5); inside, the controllers normalise it), or a magnitude is beyond the bounds
below. Then the controller emits its safe output (level Q_d, zero torque and rates, hover
thrust or the given one), flags ``internals["invalid_input"] = 1``, says why in its
``last_invalid_reason``, and leaves its estimates and filters as they were. A result that
comes out non-finite (overflow from huge but finite input) is treated the same way.

Finite is not enough: a rate of 1e307 rad/s is finite and makes omega x J omega overflow.
These bounds are far beyond anything a quadrotor does, so they only ever catch garbage
(a corrupt message, a diverged estimator), never a flight.

``check_inputs`` is the compiled check every kernel runs first; ``out_of_domain`` is the same
bounds test on the records, for readers and tests.
"""
from __future__ import annotations

import math

import numpy as np

from sitl_ctl._jit import jit

MAX_POS_ERR_M = 1e4  # |P_d - P| per axis
MAX_SPEED_M_S = 1e3  # |V| per axis
MAX_RATE_RAD_S = 1e3  # |omega| per axis
MAX_REF_DERIV = 1e6  # |V_d|, |V_d'|, ... per axis

# Codes ``check_inputs`` returns; REASONS[code] is the text for a log or a message.
VALID, BAD_SHAPE, NOT_FINITE, NOT_UNIT_Q, POS_ERR, SPEED, RATE, REF_DERIV, BAD_THRUST, BAD_RESULT = range(10)
REASONS = ("", "input array of the wrong size", "input not finite", "Q is not a unit quaternion",
           "position error out of range", "speed out of range", "body rate out of range",
           "reference derivative out of range", "given thrust not finite", "non-finite result")


def out_of_domain(state, ref) -> str | None:
    """Why (state, ref) is outside the bounds, or None. Assumes finite arrays."""
    if np.max(np.abs(ref.p - state.p_ned_m)) > MAX_POS_ERR_M:
        return REASONS[POS_ERR]
    if np.max(np.abs(state.v_ned_m_s)) > MAX_SPEED_M_S:
        return REASONS[SPEED]
    if np.max(np.abs(state.omega_rad_s)) > MAX_RATE_RAD_S:
        return REASONS[RATE]
    for a in (ref.v, ref.a, ref.j, ref.s):
        if np.max(np.abs(a)) > MAX_REF_DERIV:
            return REASONS[REF_DERIV]
    return None


@jit
def _finite(a):
    for i in range(a.shape[0]):
        if not math.isfinite(a[i]):
            return False
    return True


@jit
def _max_abs(a):
    m = 0.0
    for i in range(a.shape[0]):
        m = max(m, abs(a[i]))
    return m


@jit
def check_inputs(t, p, v, q, w, p_d, v_d, a_d, j_d, s_d, yaw, yaw_rate, yaw_acc, thrust_n, theta, n_theta):
    """VALID or the code of the first reason the input is invalid (module docstring).

    The arguments are the fields of VehicleState and ReferenceSample in their order, the
    given thrust (NaN: commanded) and the adaptive estimates (``n_theta`` of them).
    """
    if (p.shape[0] != 3 or v.shape[0] != 3 or q.shape[0] != 4 or w.shape[0] != 3 or p_d.shape[0] != 3
            or v_d.shape[0] != 3 or a_d.shape[0] != 3 or j_d.shape[0] != 3 or s_d.shape[0] != 3
            or theta.shape[0] != n_theta):
        return BAD_SHAPE
    if not (_finite(p) and _finite(v) and _finite(q) and _finite(w) and _finite(p_d) and _finite(v_d)
            and _finite(a_d) and _finite(j_d) and _finite(s_d) and _finite(theta)
            and math.isfinite(t) and math.isfinite(yaw) and math.isfinite(yaw_rate) and math.isfinite(yaw_acc)):
        return NOT_FINITE
    if _max_abs(q) >= 2.0:
        return NOT_UNIT_Q
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if not (0.5 < n < 1.5):
        return NOT_UNIT_Q
    if math.isinf(thrust_n):
        return BAD_THRUST
    for i in range(3):
        if abs(p_d[i] - p[i]) > MAX_POS_ERR_M:
            return POS_ERR
    if _max_abs(v) > MAX_SPEED_M_S:
        return SPEED
    if _max_abs(w) > MAX_RATE_RAD_S:
        return RATE
    if (_max_abs(v_d) > MAX_REF_DERIV or _max_abs(a_d) > MAX_REF_DERIV or _max_abs(j_d) > MAX_REF_DERIV
            or _max_abs(s_d) > MAX_REF_DERIV):
        return REF_DERIV
    return VALID
