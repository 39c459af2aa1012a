"""A steady control tick in one compiled call: the law on the reference's table, the
finiteness check of its command, and the angles command's sticks.

``Pipeline.tick`` takes these steps one call at a time (the controller's ``step``, the
pipeline's ``_all_finite``, ``outputs.angles_command``); after the engage, in the thesis's
semi-automatic mode (angles output, the pilot's throttle) with one of the two adaptive
backstepping laws on a tabled reference, it takes them here in one call instead. The
arithmetic is the same functions' (``two_step_kernel`` / ``four_step_kernel``,
``encode._k_angles``) in the same order, so the bits are the same:
tests/test_compiled_tick.py holds every message and log row to the step-by-step tick.

A law's kernel takes the reference as P_d and its four derivatives and the yaw set-point,
its rate and acceleration: here they are the rows of the reference table (``control.
reference``: rows 0..4 = P_d .. V_d''', column 3 = yaw and its derivatives).
"""
from __future__ import annotations

import math

from sitl_ctl._jit import jit
from sitl_ctl.control.common import record_of
from sitl_ctl.control.four_step import FourStepController, four_step_kernel
from sitl_ctl.control.two_step import TwoStepController, two_step_kernel
from sitl_ctl.link.encode import _k_angles

__all__ = ["TICK_KERNELS", "angles_command_of"]


@jit
def angles_command_of(o, q, has_yaw, encP):
    """(invalid input, finite, ok, roll_rad, pitch_rad, yaw_rate, pwm_roll, pwm_pitch, pwm_yaw)
    of a law's output record ``o`` (its command omega_alpha, (4.106)): ``finite`` as the
    pipeline's ``_all_finite`` of Q_d, omega_alpha and the torque, then ``_k_angles`` (``ok``
    False: the encoder refuses these inputs)."""
    r = record_of(o)
    q_d, omega_cmd, torque = r.q_d, r.omega_alpha, r.torque_nm
    invalid = r.invalid_input != 0.0
    finite = True
    for i in range(4):
        finite = finite and math.isfinite(q_d[i])
    for i in range(3):
        finite = finite and math.isfinite(omega_cmd[i]) and math.isfinite(torque[i])
    if not finite:
        return invalid, False, False, 0.0, 0.0, 0.0, 0, 0, 0
    ok, roll, pitch, yaw_rate, pr, pp, py = _k_angles(q_d, q, omega_cmd, has_yaw, encP)
    return invalid, True, ok, roll, pitch, yaw_rate, pr, pp, py


@jit
def two_step_angles_tick(t, p, v, q, w, d, thrust_n, theta, P, M, dt, has_yaw, encP):
    """``two_step_kernel`` on the table ``d``: (its record, ``angles_command_of`` it)."""
    o = two_step_kernel(t, p, v, q, w, d[0, :3], d[1, :3], d[2, :3], d[3, :3], d[4, :3], d[0, 3], d[1, 3], d[2, 3],
                        thrust_n, theta, P, M, dt)
    return o, angles_command_of(o, q, has_yaw, encP)


@jit
def four_step_angles_tick(t, p, v, q, w, d, thrust_n, theta, P, M, dt, has_yaw, encP):
    """``four_step_kernel`` on the table ``d``: (its record, ``angles_command_of`` it)."""
    o = four_step_kernel(t, p, v, q, w, d[0, :3], d[1, :3], d[2, :3], d[3, :3], d[4, :3], d[0, 3], d[1, 3], d[2, 3],
                         thrust_n, theta, P, M, dt)
    return o, angles_command_of(o, q, has_yaw, encP)


# controller class -> its compiled tick (the two laws whose command is omega_alpha, (4.106))
TICK_KERNELS = {TwoStepController: two_step_angles_tick, FourStepController: four_step_angles_tick}
