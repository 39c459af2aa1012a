"""The motors handover's plan, and the packaged model of ArduPilot's SITL quad X."""
from __future__ import annotations

import math

import numpy as np
import pytest

from sitl_ctl.link.ardupilot_motors import HandoverError, handover_plan
from sitl_ctl.model.mixer import Mixer
from sitl_ctl.model.params import load_vehicle


def _servo(*funcs):
    return {f"SERVO{i}_FUNCTION": float(f) for i, f in enumerate(funcs, start=1)}


def test_plan_restores_motor_functions():
    assert handover_plan(_servo(33, 34, 35, 36)) == _servo(33, 34, 35, 36)


def test_plan_leaves_a_passthrough_setup_alone():
    assert handover_plan(_servo(59, 60, 61, 62)) is None


@pytest.mark.parametrize("funcs", [(33, 34, 36, 35), (33, 34, 35, 0), (59, 60, 61, 36)])
def test_plan_refuses_other_assignments(funcs):
    with pytest.raises(HandoverError, match="Motor1..4"):
        handover_plan(_servo(*funcs))


def test_plan_refuses_unread_functions():
    with pytest.raises(HandoverError, match="SERVO3_FUNCTION"):
        handover_plan({"SERVO1_FUNCTION": 33.0, "SERVO2_FUNCTION": 34.0, "SERVO4_FUNCTION": 36.0})


def _arducopter_pwm(thrust: float, hover=0.39, expo=0.65, spin_min=0.15, spin_max=0.95, lo=1000.0, hi=2000.0):
    """AP_MotorsMulticopter's thrust (0..1) -> PWM with the SITL's MOT_* settings."""
    a = ((expo - 1.0) + math.sqrt((1.0 - expo) ** 2 + 4.0 * expo * thrust)) / (2.0 * expo)
    return lo + (spin_min + (spin_max - spin_min) * a) * (hi - lo)


def test_sitl_model_hovers_where_arducopter_does():
    """(G.5) of the packaged SITL model is the tangent of ArduCopter's thrust curve at its hover
    (MOT_THST_HOVER 0.39): the mixer's hover PWM is the autopilot's, and a small thrust step
    moves it as the curve does."""
    v = load_vehicle("arducopter-sitl-x")
    pwm, sat = Mixer(v).pwm_from_wrench(v.hover_pwm_set_us, np.zeros(3))
    assert not sat and np.allclose(pwm, _arducopter_pwm(0.39), atol=0.5)
    per_motor_full = v.weight_n / 4.0 / 0.39  # N at thrust 1
    d_pwm = _arducopter_pwm(0.40) - _arducopter_pwm(0.38)
    assert abs(0.02 * per_motor_full / d_pwm - v.c_f_n_per_us) < 0.01 * v.c_f_n_per_us


def test_unknown_vehicle_names_the_packaged_ones():
    with pytest.raises(ValueError, match="arducopter-sitl-x"):
        load_vehicle("no-such-vehicle")
