"""Output-mode math: each command read back through ArduCopter's own input path.

The round trips go through ``sitl_ctl.link.ardupilot`` (the functions the embedded vehicle
uses, each mirroring an ArduPilot routine): what we send must be read as what we meant.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sitl_ctl.frames import euler_to_q, q_to_euler
from sitl_ctl.link import ardupilot as ap
from sitl_ctl.records import ControlOutput, VehicleState
from sitl_ctl.runtime import outputs as o


def _ch(msg) -> tuple[int, ...]:
    """RC_CHANNELS_OVERRIDE's 18 fields, channel 1 at index 0."""
    return tuple(getattr(msg, f"chan{i}_raw") for i in range(1, 19))


def _read_back(cmd, cfg: o.AnglesSettings):
    """ArduCopter: PWM -> norm_input_dz -> rc_input_to_roll_pitch (angle limit = ANGLE_MAX)."""
    r, p = cfg.roll, cfg.pitch
    u_r = ap.norm_input_dz(_ch(cmd)[0], r.min_us, r.trim_us, r.max_us, r.dz_us)
    u_p = ap.norm_input_dz(_ch(cmd)[1], p.min_us, p.trim_us, p.max_us, p.dz_us)
    return ap.rc_input_to_roll_pitch(u_r, u_p, cfg.angle_max_rad, cfg.angle_max_rad)


def _out(q_d, omega=(0.0, 0.0, 0.0)):
    return ControlOutput(0.0, 5.0, np.zeros(3), np.asarray(q_d, float), np.asarray(omega, float), np.zeros(3))


def _state(yaw):
    s = VehicleState.hover()
    return VehicleState(0.0, s.p_ned_m, s.v_ned_m_s, np.asarray(euler_to_q(0.0, 0.0, yaw)), np.zeros(3))


@settings(max_examples=200, deadline=None)
@given(st.floats(-0.45, 0.45), st.floats(-0.45, 0.45), st.floats(-math.pi, math.pi))
def test_angles_read_back_as_q_d_tilt(roll, pitch, yaw):
    """Inside ANGLE_MAX, ArduCopter reads our sticks as Q_d's roll and pitch (to the 1 us step)."""
    cfg = o.AnglesSettings(angle_max_cdeg=3000.0)
    if math.degrees(math.acos(math.cos(roll) * math.cos(pitch))) > 29.5:
        return  # beyond the tilt limit: see test_angles_limit_total_tilt
    cmd, extra = o.angles_command(_out(euler_to_q(roll, pitch, yaw)), _state(yaw), cfg)
    r2, p2 = _read_back(cmd, cfg)
    step = math.radians(30.0) / 380.0  # one microsecond of stick, at most ~0.08 deg
    assert abs(r2 - roll) < 1.5 * step and abs(p2 - pitch) < 1.5 * step
    assert abs(extra["cmd.roll_rad"] - roll) < 1e-9 and abs(extra["cmd.pitch_rad"] - pitch) < 1e-9


def test_angles_throttle_and_undriven_channels_are_ignore():
    ch = _ch(o.angles_command(_out(euler_to_q(0.1, -0.1, 0.0)), _state(0.0), o.AnglesSettings())[0])
    assert ch[2] == ap.RC_IGNORE  # channel 3: the throttle stays with the pilot
    assert all(v == ap.RC_IGNORE for v in ch[4:8]) and all(v == ap.RC_IGNORE_HIGH for v in ch[8:])
    assert all(1100 <= v <= 1900 for v in (ch[0], ch[1], ch[3]))
    cmd, _ = o.angles_command(_out(euler_to_q(0.1, -0.1, 0.0)), _state(0.0), o.AnglesSettings(yaw_control=False))
    assert _ch(cmd)[3] == ap.RC_IGNORE


def test_angles_use_the_current_heading_frame():
    """Q_d tilted north at heading 0, flown by a vehicle facing east: the tilt is a roll."""
    q_d = euler_to_q(0.0, -0.2, 0.0)  # nose down at heading north: accelerate north
    cfg = o.AnglesSettings()
    cmd, extra = o.angles_command(_out(q_d), _state(math.pi / 2), cfg)
    # facing east, north is to the left: roll left (negative), no pitch
    assert extra["cmd.roll_rad"] == pytest.approx(-0.2, abs=1e-9)
    assert extra["cmd.pitch_rad"] == pytest.approx(0.0, abs=1e-9)


def test_angles_limit_total_tilt_and_never_fail_on_extremes():
    cfg = o.AnglesSettings(angle_max_cdeg=3000.0)
    cmd, extra = o.angles_command(_out(euler_to_q(0.9, 0.9, 0.0)), _state(0.0), cfg)
    tilt = math.acos(math.cos(extra["cmd.roll_rad"]) * math.cos(extra["cmd.pitch_rad"]))
    assert tilt == pytest.approx(math.radians(30.0), abs=1e-9)
    r2, p2 = _read_back(cmd, cfg)
    assert math.acos(math.cos(r2) * math.cos(p2)) <= math.radians(30.0) + 1e-6
    # upside down / horizontal desired axis: the limit, in that direction, not NaN
    for q in (euler_to_q(math.pi, 0.0, 0.0), euler_to_q(0.0, math.pi / 2, 0.0)):
        cmd, extra = o.angles_command(_out(q), _state(0.0), cfg)
        assert all(np.isfinite([extra["cmd.roll_rad"], extra["cmd.pitch_rad"]]))


def test_stick_calibration_matches_ardupilot_norm_input_dz():
    from sitl_ctl.link.encode import stick_pwm
    from sitl_ctl.link.params import StickCal

    for cal in (StickCal(1000.0, 1500.0, 2000.0, 20.0), StickCal(1100.0, 1500.0, 1900.0, 20.0, reversed=True)):
        step = 1.0 / (cal.max_us - cal.trim_us - cal.dz_us)
        for u in np.linspace(-1, 1, 41):
            back = ap.norm_input_dz(stick_pwm(u, cal), cal.min_us, cal.trim_us, cal.max_us, cal.dz_us, cal.reversed)
            assert abs(back - u) <= step + 1e-12  # within the 1 us step
    with pytest.raises(ValueError):
        StickCal(1500.0, 1500.0, 1900.0, 20.0)
    with pytest.raises(o.OutputError, match="RC1"):
        o.AnglesSettings.from_params({"RC1_MIN": 1500.0})


@pytest.mark.parametrize("expo", [0.0, 0.3, -0.2])
def test_yaw_stick_inverts_pilot_y_rate_and_expo(expo):
    """psi' = r when level: ArduCopter reads the yaw stick back as that rate (1 us step)."""
    cfg = o.AnglesSettings(pilot_yaw_expo=expo)
    y = cfg.yaw
    for rate_deg in (-150.0, -20.0, 0.0, 5.0, 90.0, 202.5):
        cmd, _ = o.angles_command(_out([1, 0, 0, 0], omega=(0, 0, math.radians(rate_deg))), _state(0.0), cfg)
        u = ap.norm_input_dz(_ch(cmd)[3], y.min_us, y.trim_us, y.max_us, y.dz_us)
        slope = 202.5 / (y.max_us - y.trim_us - y.dz_us) / (1.0 - abs(expo))  # deg/s per us, worst case
        assert ap.input_expo(u, expo) * 202.5 == pytest.approx(rate_deg, abs=slope)
    cmd, _ = o.angles_command(_out([1, 0, 0, 0], omega=(0, 0, math.radians(1000.0))), _state(0.0), cfg)
    assert _ch(cmd)[3] == 1900  # clamped at PILOT_Y_RATE


def test_yaw_rate_from_body_rates():
    # level: psi' = r; rolled 90 deg: psi' = q
    assert o.euler_yaw_rate(np.array([0.0, 0.0, 0.3]), 0.0, 0.0) == pytest.approx(0.3)
    assert o.euler_yaw_rate(np.array([0.0, 0.3, 0.0]), math.pi / 2, 0.0) == pytest.approx(0.3)


def test_rates_command_and_guid_options_check():
    out = _out([1, 0, 0, 0], omega=(0.1, -0.2, 10.0))
    from sitl_ctl.link.encode import ATTITUDE_TARGET_RATES_MASK

    cmd, extra = o.rates_command(out, 1500.0, o.RatesSettings(o.ThrottleCal(1000.0, 2000.0)))
    assert cmd.thrust == pytest.approx(0.5) and cmd.type_mask == ATTITUDE_TARGET_RATES_MASK == 128
    assert (cmd.body_roll_rate, cmd.body_pitch_rate) == (0.1, -0.2)
    assert cmd.body_yaw_rate == pytest.approx(math.radians(360))
    with pytest.raises(o.OutputError, match="bit 3"):
        o.check_rates_allowed("ardupilot", {"GUID_OPTIONS": 0})
    with pytest.raises(o.OutputError, match="GUID_OPTIONS"):
        o.check_rates_allowed("ardupilot", {})
    o.check_rates_allowed("ardupilot", {"GUID_OPTIONS": 8 | 1})
    o.check_rates_allowed("px4", {})  # PX4 offboard thrust is a thrust
    assert o.throttle_fraction(float("nan"), o.ThrottleCal()) == 0.0


def test_px4_pilot_throttle_is_px4s_manual_throttle_curve():
    """MPC_THR_CURVE 0 (default): stick 0 / mid / full = MPC_MANTHR_MIN / MPC_THR_HOVER /
    MPC_THR_MAX, linear between; 1: linear from MPC_MANTHR_MIN to MPC_THR_MAX."""
    cfg = o.RatesSettings.from_params({"MPC_THR_HOVER": 0.3, "MPC_MANTHR_MIN": 0.08, "MPC_THR_MAX": 1.0})
    f = lambda pwm: o.pilot_desired_throttle(pwm, cfg)  # noqa: E731  (RC3 1100..1900: mid 1500)
    assert (f(1100.0), f(1500.0), f(1900.0)) == pytest.approx((0.08, 0.3, 1.0))
    assert f(1300.0) == pytest.approx(0.19) and f(1700.0) == pytest.approx(0.65)
    lin = o.RatesSettings.from_params({"MPC_THR_HOVER": 0.3, "MPC_THR_CURVE": 1})
    assert o.pilot_desired_throttle(1500.0, lin) == pytest.approx(0.54)
    assert o.pilot_desired_throttle(float("nan"), cfg) == pytest.approx(0.08)  # no stick: PX4's minimum


def test_motors_settings_from_servo_functions_and_command():
    params = {f"SERVO{i}_FUNCTION": 58.0 + i for i in range(1, 5)}
    cfg = o.MotorsSettings.from_params(params)
    assert cfg.motor_channels == (9, 10, 11, 12)
    ch = _ch(o.motors_command([1300.4, 1400.6, 1500.0, 1600.0], cfg))
    assert ch[8:12] == (1300, 1401, 1500, 1600)
    assert all(v == ap.RC_IGNORE for v in ch[:8]) and all(v == ap.RC_IGNORE_HIGH for v in ch[12:])
    with pytest.raises(o.OutputError, match="SERVO1_FUNCTION"):
        o.MotorsSettings.from_params({**params, "SERVO1_FUNCTION": 33.0})
    with pytest.raises(o.OutputError):
        o.MotorsSettings((3, 10, 11, 12))  # the throttle channel


def test_motors_pwm_follows_g7_to_g10():
    """The pipeline's motor PWMs are (G.7)-(G.10) of the controller's torque (unsaturated)."""
    from sitl_ctl.model.mixer import Mixer
    from sitl_ctl.model.params import VehicleParams

    veh = VehicleParams()
    p_set = veh.hover_pwm_set_us
    tau = np.array([0.01, -0.008, 0.002])
    pwm, sat = Mixer(veh).pwm_from_wrench(p_set, tau)
    cf, ct, l1, l2 = veh.c_f_n_per_us, veh.c_tau_nm_per_us, veh.arm_l1_m, veh.arm_l2_m
    fl = (p_set + tau[0] / (cf * l1) + tau[1] / (cf * l2) - tau[2] / ct + 3300) / 4  # (G.7)
    bl = (p_set + tau[0] / (cf * l1) - tau[1] / (cf * l2) + tau[2] / ct + 3300) / 4  # (G.8)
    fr = (p_set - tau[0] / (cf * l1) + tau[1] / (cf * l2) + tau[2] / ct + 3300) / 4  # (G.9)
    br = (p_set - tau[0] / (cf * l1) - tau[1] / (cf * l2) - tau[2] / ct + 3300) / 4  # (G.10)
    assert not sat
    np.testing.assert_allclose(pwm, [fr, bl, fl, br], atol=1e-9)  # QUAD/X order FR, BL, FL, BR


def test_release_values():
    from sitl_ctl.link.encode import CommandError, rc_release

    rel = rc_release(1, 1, (1, 2, 4, 9, 12))
    ch = _ch(rel)
    assert ch[0] == ch[1] == ch[3] == ap.RC_RELEASE_LOW
    assert ch[8] == ch[11] == ap.RC_RELEASE_HIGH
    assert ch[2] == ap.RC_IGNORE  # the throttle override (a SITL pilot's) is left alone
    assert o.is_release(rel) and o.is_release(rc_release(1, 1))
    assert _ch(rc_release(1, 1)) == tuple([0] * 8 + [65534] * 10)
    assert not o.is_release(o.angles_command(_out([1, 0, 0, 0]), _state(0.0), o.AnglesSettings())[0])
    with pytest.raises(CommandError):
        rc_release(1, 1, (19,))


@settings(max_examples=200, deadline=None)
@given(st.floats(-1.5, 1.5), st.floats(-1.5, 1.5), st.floats(-math.pi, math.pi))
def test_beyond_angle_max_the_tilt_is_shortened_keeping_its_direction(roll, pitch, yaw):
    """rc_input_to_roll_pitch limits the horizontal thrust vector's length, not each axis:
    what ArduCopter reads back leans the way Q_d leans, by at most ANGLE_MAX."""
    cfg = o.AnglesSettings(angle_max_cdeg=3000.0)
    q_d = euler_to_q(roll, pitch, yaw)  # flown at heading yaw: (roll, pitch) are the heading-frame tilt
    z = np.array([math.cos(roll) * math.sin(pitch), -math.sin(roll), math.cos(roll) * math.cos(pitch)])
    if math.hypot(z[0], z[1]) < 0.05:
        return  # (nearly) level or upside down: no direction to keep
    cmd, _ = o.angles_command(_out(q_d), _state(yaw), cfg)
    r2, p2 = _read_back(cmd, cfg)
    z2 = np.array([math.cos(r2) * math.sin(p2), -math.sin(r2), math.cos(r2) * math.cos(p2)])
    assert math.acos(min(1.0, z2[2])) <= math.radians(30.0) + 2e-3
    ang = math.atan2(z[1], z[0]) - math.atan2(z2[1], z2[0])
    assert abs(math.remainder(ang, 2 * math.pi)) < 0.02  # same direction (to the 1 us step)


def test_one_set_of_ardupilot_defaults_for_every_reader():
    """A parameter the vehicle did not answer takes ArduPilot's default wherever it is read:
    RC_Channel's RCn_MIN/TRIM/MAX 1100/1500/1900, Copter's dead zones 20 (sticks) / 30 (throttle)."""
    from sitl_ctl.control.stick_reference import StickReference
    from sitl_ctl.link import params as P

    want = P.StickCal(1100.0, 1500.0, 1900.0, 20.0, False)
    assert P.StickCal() == want
    ap = P._settings_from({}, None)
    ang = o.AnglesSettings.from_params({})
    assert ap.sticks == {"roll": want, "pitch": want, "yaw": want}
    assert (ang.roll, ang.pitch, ang.yaw) == (want, want, want) and o.AnglesSettings().roll == want
    rates = o.RatesSettings.from_params({})
    assert (rates.throttle.min_us, rates.throttle.max_us, rates.throttle_dz_us) == (1100.0, 1900.0, 30.0)
    assert rates.throttle == o.RatesSettings().throttle
    ref = StickReference().anchor(np.zeros(3), 0.0, 0.0, {})
    assert set(ref._cal.values()) == {(1100.0, 1500.0, 1900.0, 20.0, False)}
    # a remapped, calibrated radio: every reader follows RCMAP and the RCn values
    vp = {"RCMAP_ROLL": 2, "RCMAP_PITCH": 1, "RCMAP_THROTTLE": 4, "RCMAP_YAW": 3,
          "RC2_MIN": 990, "RC2_TRIM": 1510, "RC2_MAX": 2010, "RC2_DZ": 15, "RC4_MIN": 1005, "RC4_MAX": 1995}
    ang = o.AnglesSettings.from_params(vp)
    assert (ang.roll_ch, ang.pitch_ch, ang.throttle_ch, ang.yaw_ch) == (2, 1, 4, 3)
    assert ang.roll == P.StickCal(990.0, 1510.0, 2010.0, 15.0) == P._settings_from(vp, None).sticks["roll"]
    rates = o.RatesSettings.from_params(vp)
    assert (rates.throttle_ch, rates.throttle.min_us, rates.throttle.max_us) == (4, 1005.0, 1995.0)
    ref = StickReference().anchor(np.zeros(3), 0.0, 0.0, vp)
    assert ref.channels == (2, 1, 3) and ref._cal[2] == (990.0, 1510.0, 2010.0, 15.0, False)
