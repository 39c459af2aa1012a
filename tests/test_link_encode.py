"""Command encoders: ArduPilot's stick semantics, the ignore/release values, no NaN on the wire."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sitl_ctl.frames import euler_to_q, q_from_axis_angle, qmul
from sitl_ctl.link import encode
from sitl_ctl.link.ardupilot import (
    input_expo,
    norm_input_dz,
    pwm_from_norm,
    rc_input_to_roll_pitch,
)
from sitl_ctl.link.connection import mavlink
from sitl_ctl.link.encode import CommandError, StickMap
from sitl_ctl.link.params import StickCal

DEG = math.pi / 180.0


def wire_roundtrip(msg):
    """Pack with a MAVLink 2 codec and parse back: what the vehicle would see."""
    tx = mavlink.MAVLink(None, srcSystem=255, srcComponent=191)
    rx = mavlink.MAVLink(None)
    out = rx.parse_buffer(msg.pack(tx))
    assert out and len(out) == 1
    return out[0]


def ardupilot_reads(sticks: dict[int, int], m: StickMap, angle_limit_rad=None):
    """What ArduCopter's STABILIZE computes from our sticks (norm_input_dz + rc_input_to_roll_pitch)."""
    r = norm_input_dz(sticks[m.roll_channel], m.roll.min_us, m.roll.trim_us, m.roll.max_us, m.roll.dz_us)
    p = norm_input_dz(sticks[m.pitch_channel], m.pitch.min_us, m.pitch.trim_us, m.pitch.max_us, m.pitch.dz_us)
    y = norm_input_dz(sticks[m.yaw_channel], m.yaw.min_us, m.yaw.trim_us, m.yaw.max_us, m.yaw.dz_us)
    roll, pitch = rc_input_to_roll_pitch(r, p, m.angle_max_rad, angle_limit_rad or m.angle_max_rad)
    return roll, pitch, m.yaw_rate_max_rad_s * input_expo(y, m.yaw_expo)


# --- angles mode -------------------------------------------------------------------------


def test_throttle_channel_is_ignore_and_undriven_channels_are_ignore():
    msg = wire_roundtrip(encode.angles_override(1, 1, euler_to_q(0.1, 0.2, 0.0), 0.0, 0.1))
    assert msg.chan3_raw == 65535  # throttle stays with the pilot
    for ch in range(5, 9):
        assert getattr(msg, f"chan{ch}_raw") == 65535
    for ch in range(9, 19):
        assert getattr(msg, f"chan{ch}_raw") == 0  # 0 = ignore on 9-18
    assert 1000 <= msg.chan1_raw <= 2000 and 1000 <= msg.chan2_raw <= 2000 and 1000 <= msg.chan4_raw <= 2000


def test_throttle_channel_follows_rcmap():
    m = StickMap(roll_channel=2, pitch_channel=1, throttle_channel=4, yaw_channel=3)
    msg = encode.angles_override(1, 1, euler_to_q(0.1, 0.0, 0.0), 0.0, 0.0, m)
    assert msg.chan4_raw == 65535
    assert msg.chan2_raw > 1500  # roll right on the roll channel


def test_sign_conventions_match_ardupilot():
    m = StickMap()
    s = encode.angle_sticks(euler_to_q(10 * DEG, 0.0, 0.0), 0.0, 0.0, m)
    assert s[1] > 1520 and s[2] == 1500 and s[4] == 1500  # roll right = high PWM
    s = encode.angle_sticks(euler_to_q(0.0, 10 * DEG, 0.0), 0.0, 0.0, m)
    assert s[2] > 1520 and s[1] == 1500  # nose up = high PWM on channel 2
    s = encode.angle_sticks(euler_to_q(0.0, 0.0, 0.0), 0.0, 0.5, m)
    assert s[4] > 1520  # positive (clockwise from above) yaw rate = high PWM


@settings(max_examples=200, deadline=None)
@given(roll=st.floats(-25, 25), pitch=st.floats(-20, 20), yaw=st.floats(-180, 180),
       yaw_rate=st.floats(-3.0, 3.0), angle_max=st.sampled_from([30.0, 45.0]), expo=st.sampled_from([0.0, 0.3]))
def test_sticks_invert_ardupilots_own_mapping(roll, pitch, yaw, yaw_rate, angle_max, expo):
    """ArduCopter reading our PWM gets back the tilt we asked for, to PWM quantisation."""
    m = StickMap(angle_max_rad=angle_max * DEG, yaw_expo=expo)
    q_d = euler_to_q(roll * DEG, pitch * DEG, yaw * DEG)
    sticks = encode.angle_sticks(q_d, yaw * DEG, yaw_rate, m)
    r, p, yr = ardupilot_reads(sticks, m)
    # 1 us of stick is a_max/480 of angle (0.0625 deg at 30 deg) near the centre
    tol = angle_max / 480.0 * 1.5 * DEG / math.cos(math.radians(max(abs(roll), abs(pitch)))) ** 2
    # ArduCopter limits the horizontal thrust vector (-tan pitch, tan roll / cos pitch) to tan(ANGLE_MAX)
    t = math.hypot(math.tan(pitch * DEG), math.tan(roll * DEG) / math.cos(pitch * DEG))
    if t < 0.98 * math.tan(m.angle_max_rad):
        assert abs(r - roll * DEG) < tol
        assert abs(p - pitch * DEG) < tol
    else:  # beyond the limit: ArduCopter tilts by ANGLE_MAX at most, never more
        assert math.hypot(math.tan(p), math.tan(r) / math.cos(p)) <= math.tan(m.angle_max_rad) * (1 + 1e-9)
    assert abs(yr - yaw_rate) < m.yaw_rate_max_rad_s / 480.0 * 2.0


def test_small_angle_is_not_lost_in_the_dead_zone():
    m = StickMap()  # RCn_DZ 20 us: a naive 1500 + 500 u mapping would send 1508 and read 0
    sticks = encode.angle_sticks(euler_to_q(0.5 * DEG, 0.0, 0.0), 0.0, 0.0, m)
    r, _p, _y = ardupilot_reads(sticks, m)
    assert sticks[1] > 1500 + m.roll.dz_us
    assert abs(r - 0.5 * DEG) < 0.1 * DEG


def test_tilt_is_taken_in_the_current_heading_frame():
    """A pitch-forward target for a vehicle heading north, flown by one heading east,
    must become a roll command: ArduCopter holds roll/pitch relative to its own heading."""
    q_d = euler_to_q(0.0, -10 * DEG, 0.0)  # nose down heading north: accelerate north
    roll, pitch = encode.tilt_in_heading_frame(q_d, 90 * DEG)  # vehicle heads east
    assert abs(roll - (-10 * DEG)) < 1e-9  # north is to its left: roll left
    assert abs(pitch) < 1e-9


def test_q_d_yaw_about_its_own_thrust_axis_does_not_change_the_sticks():
    q_d = euler_to_q(8 * DEG, -5 * DEG, 20 * DEG)
    spun = qmul(q_d, q_from_axis_angle(np.array([0.0, 0.0, 1.0]), 1.1))  # same body z axis
    assert encode.angle_sticks(q_d, 0.3, 0.0) == encode.angle_sticks(spun, 0.3, 0.0)


def test_pwm_from_norm_inverts_norm_input_dz_with_an_offset_calibration():
    cal = StickCal(min_us=1100, trim_us=1520, max_us=1900, dz_us=30)
    for u in np.linspace(-1, 1, 41):
        pwm = pwm_from_norm(u, cal.min_us, cal.trim_us, cal.max_us, cal.dz_us)
        assert abs(norm_input_dz(pwm, cal.min_us, cal.trim_us, cal.max_us, cal.dz_us) - u) < 1e-12
    # reversed channel
    pwm = pwm_from_norm(0.5, 1000, 1500, 2000, 20, True)
    assert pwm < 1500 and abs(norm_input_dz(pwm, 1000, 1500, 2000, 20, True) - 0.5) < 1e-12


def test_tilt_beyond_angle_max_saturates_the_stick():
    s = encode.angle_sticks(euler_to_q(60 * DEG, 0.0, 0.0), 0.0, 0.0, StickMap())
    assert s[1] == StickMap().roll.max_us == 1900  # RC1_MAX, ArduPilot's default


# --- release and generic override ----------------------------------------------------------


def test_release_values():
    msg = wire_roundtrip(encode.rc_release(1, 1))
    for ch in range(1, 9):
        assert getattr(msg, f"chan{ch}_raw") == 0
    for ch in range(9, 19):
        assert getattr(msg, f"chan{ch}_raw") == 65534
    partial = wire_roundtrip(encode.rc_release(1, 1, [1, 2, 4]))
    assert partial.chan3_raw == 65535 and partial.chan1_raw == 0


def test_override_clamps_and_rejects_bad_channels():
    msg = encode.rc_override(1, 1, {1: 900.0, 2: 2500.0, 10: 1700.4})
    assert (msg.chan1_raw, msg.chan2_raw, msg.chan10_raw) == (1000, 2000, 1700)
    for bad in (0, 19, -1, 2.0, True):
        with pytest.raises(CommandError):
            encode.rc_override(1, 1, {bad: 1500})


# --- no NaN on the wire --------------------------------------------------------------------

BAD = [math.nan, math.inf, -math.inf]


@pytest.mark.parametrize("bad", BAD)
def test_every_encoder_refuses_non_finite(bad):
    with pytest.raises(CommandError):
        encode.rc_override(1, 1, {1: bad})
    with pytest.raises(CommandError):
        encode.angles_override(1, 1, np.array([bad, 0.0, 0.0, 0.0]), 0.0, 0.0)
    with pytest.raises(CommandError):
        encode.angles_override(1, 1, euler_to_q(0.1, 0, 0), bad, 0.0)
    with pytest.raises(CommandError):
        encode.angles_override(1, 1, euler_to_q(0.1, 0, 0), 0.0, bad)
    with pytest.raises(CommandError):
        encode.attitude_target_rates(1, 1, [0.0, bad, 0.0], 0.5)
    with pytest.raises(CommandError):
        encode.attitude_target_rates(1, 1, [0.0, 0.0, 0.0], bad)
    with pytest.raises(CommandError):
        encode.motors_override(1, 1, [1300, 1300, bad, 1300])


def test_zero_quaternion_is_refused():
    with pytest.raises(CommandError):
        encode.angle_sticks(np.zeros(4), 0.0, 0.0)


# --- rates and motors ----------------------------------------------------------------------


def test_attitude_target_rates_mask_and_clamps():
    msg = wire_roundtrip(encode.attitude_target_rates(1, 1, [0.1, -0.2, 20.0], 1.7, time_boot_ms=1234))
    assert msg.type_mask == mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE  # rates used, attitude ignored
    assert msg.body_roll_rate == pytest.approx(0.1) and msg.body_pitch_rate == pytest.approx(-0.2)
    assert msg.body_yaw_rate == pytest.approx(2 * math.pi, rel=1e-6)
    assert msg.thrust == 1.0 and msg.time_boot_ms == 1234
    assert all(math.isfinite(c) for c in msg.q)
    assert encode.attitude_target_rates(1, 1, [0, 0, 0], -0.3).thrust == 0.0


def test_motors_override_on_chosen_channels():
    msg = wire_roundtrip(encode.motors_override(1, 1, [1200, 1300, 1400, 1950], channels=(9, 10, 11, 12)))
    assert (msg.chan9_raw, msg.chan10_raw, msg.chan11_raw, msg.chan12_raw) == (1200, 1300, 1400, 1900)
    assert msg.chan1_raw == 65535 and msg.chan3_raw == 65535
    with pytest.raises(CommandError):
        encode.motors_override(1, 1, [1200, 1300, 1400], channels=(1, 2, 3, 4))


def test_timesync_request_has_tc1_zero():
    msg = wire_roundtrip(encode.timesync_request(123456789))
    assert msg.tc1 == 0 and msg.ts1 == 123456789


def test_stickmap_validation():
    with pytest.raises(ValueError):
        StickMap(angle_max_rad=0.0)
    with pytest.raises(ValueError):
        StickMap(roll_channel=3)  # collides with the throttle
