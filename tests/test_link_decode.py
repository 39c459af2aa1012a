"""MAVLink -> SI records: units, axes, clocks, and bad values turned into counted Nones."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sitl_ctl.frames import euler_to_q
from sitl_ctl.link.connection import VehicleInfo, mavlink
from sitl_ctl.link.decode import G_MAVLINK_M_S2, Decoder
from sitl_ctl.records import AttitudeSample, GpsSample, ImuSample, LocalPositionSample, MagSample, RcSample


def wire(msg, src=(1, 1)):
    tx = mavlink.MAVLink(None, srcSystem=src[0], srcComponent=src[1])
    out = mavlink.MAVLink(None).parse_buffer(msg.pack(tx))
    return out[0]


def test_scaled_imu_units_and_axes():
    d = Decoder()
    recs = d.decode(wire(mavlink.MAVLink_scaled_imu_message(1234, 10, -20, -1000, 1000, -500, 250, 200, -30, 400, 0)))
    imu, mag = recs
    assert isinstance(imu, ImuSample) and isinstance(mag, MagSample)
    assert imu.t_s == pytest.approx(1.234)
    np.testing.assert_allclose(imu.accel_m_s2, np.array([10, -20, -1000]) * G_MAVLINK_M_S2 * 1e-3)
    assert imu.accel_m_s2[2] == pytest.approx(-9.80665)  # level at rest reads -g on z (FRD)
    np.testing.assert_allclose(imu.gyro_rad_s, [1.0, -0.5, 0.25])
    np.testing.assert_allclose(mag.field_body, [0.2, -0.03, 0.4])  # gauss
    assert d.counts["SCALED_IMU"] == 1


def test_a_decoder_that_wants_no_compass_gives_the_same_imu_samples_only():
    """want_mag False (the autopilot estimator's pipeline): each IMU message gives its
    ImuSample, the same as with the compass wanted, and no MagSample; the counts agree."""
    from sitl_ctl.runtime.pipeline import Pipeline, PipelineConfig

    msgs = [wire(mavlink.MAVLink_scaled_imu_message(1000 + 10 * k, 10 * k, -20, -1000, 1000, -500, 250,
                                                    200 + (k // 3), -30, 400, 0)) for k in range(12)]
    msgs.append(wire(mavlink.MAVLink_highres_imu_message(2_000_000, 0.1, 0.2, -9.8, 0.01, 0.02, 0.03,
                                                         math.nan, 0.1, 0.2, 1000.0, 0.0, 0.0, 20.0, 0x3F)))
    both, imu_only = Decoder(), Decoder()
    imu_only.want_mag = False
    a = [r for m in msgs for r in both.decode(m)]
    b = [r for m in msgs for r in imu_only.decode(m)]
    assert any(isinstance(r, MagSample) for r in a) and not any(isinstance(r, MagSample) for r in b)
    imu_a = [r for r in a if isinstance(r, ImuSample)]
    assert len(imu_a) == len(b) == 13 and all(
        x.t_s == y.t_s and np.array_equal(x.gyro_rad_s, y.gyro_rad_s) and np.array_equal(x.accel_m_s2, y.accel_m_s2)
        for x, y in zip(imu_a, b))
    assert both.counts == imu_only.counts and both.bad == imu_only.bad
    assert Pipeline(PipelineConfig()).decoder.want_mag is False
    assert Pipeline(PipelineConfig(estimator="ecf")).decoder.want_mag is True


def test_raw_imu_is_decoded_in_ardupilots_units_with_its_microsecond_clock():
    d = Decoder()
    imu, _mag = d.decode(wire(mavlink.MAVLink_raw_imu_message(2_500_000, 0, 0, -1000, 0, 0, 100, 1, 2, 3)))
    assert imu.t_s == pytest.approx(2.5)
    assert imu.gyro_rad_s[2] == pytest.approx(0.1)
    assert Decoder(ardupilot_raw_imu=False).decode(
        wire(mavlink.MAVLink_raw_imu_message(1, 0, 0, 0, 0, 0, 0, 0, 0, 0))) == []


def test_highres_imu_si_and_nan_magnetometer_keeps_the_imu():
    d = Decoder()
    m = mavlink.MAVLink_highres_imu_message(3_000_000, 0.1, 0.2, -9.8, 0.01, 0.02, 0.03,
                                            math.nan, math.nan, math.nan, 0, 0, 0, 0, 0)
    recs = d.decode(wire(m))
    assert len(recs) == 1 and isinstance(recs[0], ImuSample)
    np.testing.assert_allclose(recs[0].accel_m_s2, [0.1, 0.2, -9.8], rtol=1e-6)
    assert recs[0].t_s == pytest.approx(3.0)


def test_highres_imu_compass_reading_is_new_only_where_fields_updated_says_so():
    """PX4 repeats the last compass reading in every HIGHRES_IMU and marks a new one with
    fields_updated bits 6-8: a repeat is no sample, however much the vehicle turned since;
    a new reading equal to the last one still is one."""
    d = Decoder()

    def msg(t_us, fu, mag=(0.2, 0.01, -0.5)):
        return wire(mavlink.MAVLink_highres_imu_message(t_us, 0.0, 0.0, -9.8, 0.0, 0.0, 0.0, *mag,
                                                        0, 0, 0, 0, fu))

    new, imu_only = 0x1FF, 0x03F  # accel+gyro+mag, accel+gyro
    kinds = [[type(r).__name__ for r in d.decode(msg(1_000_000 + 4000 * k, fu))]
             for k, fu in enumerate([new, imu_only, imu_only, new, imu_only])]
    assert kinds == [["ImuSample", "MagSample"], ["ImuSample"], ["ImuSample"], ["ImuSample", "MagSample"],
                     ["ImuSample"]]
    recs = Decoder().decode(msg(2_000_000, new))
    assert recs[1].t_s == pytest.approx(2.0)
    np.testing.assert_allclose(recs[1].field_body, [0.2, 0.01, -0.5], rtol=1e-6)
    # a sender that leaves fields_updated empty: judged by value, as the other IMU messages
    e = Decoder()
    assert [len(e.decode(msg(3_000_000 + 4000 * k, 0))) for k in range(3)] == [2, 1, 1]


def test_gps_raw_int_without_a_stamp_takes_the_newest_vehicle_time():
    """PX4 SIH sends GPS_RAW_INT with time_usec = 0: stamped at the newest vehicle time seen
    (its arrival), so that every fix is newer than the last; a 0 at boot is still 0."""
    d = Decoder()
    fix = lambda: wire(mavlink.MAVLink_gps_raw_int_message(0, 3, -353632610, 1491652299, 584000,  # noqa: E731
                                                           100, 100, 0, 0, 10))
    assert d.decode(fix())[0].t_s == 0.0  # at boot: a stamp like any other
    d.decode(wire(mavlink.MAVLink_attitude_message(61_780, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)))
    assert d.decode(fix())[0].t_s == pytest.approx(61.78)
    d.decode(wire(mavlink.MAVLink_attitude_message(61_980, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)))
    assert d.decode(fix())[0].t_s == pytest.approx(61.98)


def test_attitude_quaternion_is_the_projects_q():
    d = Decoder()
    q = euler_to_q(0.1, -0.2, 2.0)
    (att,) = d.decode(wire(mavlink.MAVLink_attitude_quaternion_message(500, *q, 0.1, 0.2, 0.3)))
    assert isinstance(att, AttitudeSample) and att.t_s == pytest.approx(0.5)
    np.testing.assert_allclose(att.q, q, atol=1e-7)  # float32 on the wire
    np.testing.assert_allclose(att.omega_rad_s, [0.1, 0.2, 0.3], rtol=1e-6)


def test_attitude_euler_goes_through_2_28():
    d = Decoder()
    (att,) = d.decode(wire(mavlink.MAVLink_attitude_message(700, 0.1, -0.2, 2.0, 0.0, 0.0, 0.0)))
    np.testing.assert_allclose(att.q, euler_to_q(0.1, -0.2, 2.0), atol=1e-6)


@pytest.mark.parametrize("q", [(math.nan, 0, 0, 0), (1.0, math.inf, 0, 0), (2.0, 0, 0, 0), (0.0, 0, 0, 0)])
def test_bad_quaternion_is_none_and_counted(q):
    d = Decoder()
    assert d.decode(wire(mavlink.MAVLink_attitude_quaternion_message(1, *q, 0, 0, 0))) == []
    assert d.bad["ATTITUDE_QUATERNION"] == 1 and d.counts["ATTITUDE_QUATERNION"] == 0


def test_global_position_int_units():
    d = Decoder()
    m = mavlink.MAVLink_global_position_int_message(9000, int(-35.363261e7), int(149.165230e7), 584_090, 10_000,
                                                    150, -250, 30, 9000)
    (g,) = d.decode(wire(m))
    assert isinstance(g, GpsSample) and g.t_s == pytest.approx(9.0)
    assert g.lat_deg == pytest.approx(-35.363261, abs=1e-7) and g.lon_deg == pytest.approx(149.16523, abs=1e-7)
    assert g.alt_m == pytest.approx(584.09)
    np.testing.assert_allclose(g.v_ned_m_s, [1.5, -2.5, 0.3])  # vz positive down


def test_position_zero_zero_is_no_position():
    d = Decoder()
    assert d.decode(wire(mavlink.MAVLink_global_position_int_message(1, 0, 0, 0, 0, 0, 0, 0, 0))) == []
    assert d.bad["GLOBAL_POSITION_INT"] == 1


def test_gps_raw_int_fix_and_epoch_clock():
    d = Decoder()
    no_fix = mavlink.MAVLink_gps_raw_int_message(1_000_000, 1, 0, 0, 0, 65535, 65535, 65535, 65535, 0)
    assert d.decode(wire(no_fix)) == [] and d.gps_fix_type == 1
    d.decode(wire(mavlink.MAVLink_attitude_message(4200, 0, 0, 0, 0, 0, 0)))  # boot clock 4.2 s
    epoch_us = 1_765_000_000_000_000
    fix = mavlink.MAVLink_gps_raw_int_message(epoch_us, 3, int(47.3e7), int(8.5e7), 400_000, 80, 120, 50, 9000, 12)
    (g,) = d.decode(wire(fix))
    assert g.t_s == pytest.approx(4.2)  # epoch stamp -> newest boot time
    assert g.fix_type == 3 and g.satellites == 12 and g.v_ned_m_s is None
    assert g.alt_m == pytest.approx(400.0)


def test_gps_raw_int_ground_velocity_when_asked():
    d = Decoder(gps_raw_velocity=True)
    fix = mavlink.MAVLink_gps_raw_int_message(2_000_000, 3, int(47.3e7), int(8.5e7), 400_000, 80, 120, 250, 9000, 12)
    (g,) = d.decode(wire(fix))
    assert g.v_ned_m_s == pytest.approx([0.0, 2.5, 0.0], abs=1e-12)  # 2.5 m/s, course 90 deg = east
    unknown = mavlink.MAVLink_gps_raw_int_message(2_200_000, 3, int(47.3e7), int(8.5e7), 400_000, 80, 120, 65535,
                                                  65535, 12)
    (g,) = d.decode(wire(unknown))
    assert g.v_ned_m_s is None


def test_local_position_ned():
    d = Decoder()
    (p,) = d.decode(wire(mavlink.MAVLink_local_position_ned_message(100, 1.0, -2.0, -3.0, 0.1, 0.2, -0.3)))
    assert isinstance(p, LocalPositionSample)
    np.testing.assert_allclose(p.p_ned_m, [1, -2, -3]) and np.testing.assert_allclose(p.v_ned_m_s, [0.1, 0.2, -0.3], rtol=1e-6)
    nan = mavlink.MAVLink_local_position_ned_message(100, math.nan, 0, 0, 0, 0, 0)
    assert d.decode(wire(nan)) == [] and d.bad["LOCAL_POSITION_NED"] == 1


def test_rc_channels_unused_are_zero():
    d = Decoder()
    chans = [1500, 1500, 1200, 1500, 1000, 1000, 2000, 1000] + [65535] * 10
    (rc,) = d.decode(wire(mavlink.MAVLink_rc_channels_message(250, 8, *chans, 255)))
    assert isinstance(rc, RcSample) and rc.channels_us == tuple(chans[:8]) and rc.t_s == pytest.approx(0.25)
    (rc16,) = d.decode(wire(mavlink.MAVLink_rc_channels_message(250, 16, *chans, 255)))
    assert len(rc16.channels_us) == 16 and rc16.channels_us[8:] == (0,) * 8


def test_manual_control_is_px4s_pilot_input_as_rc_pwm():
    d = Decoder()
    mc = lambda x, y, z, r: wire(mavlink.MAVLink_manual_control_message(1, x, y, z, r, 0))  # noqa: E731
    assert d.decode(mc(0, 0, 500, 0)) == [] and d.bad["MANUAL_CONTROL"] == 1  # no vehicle time yet
    d.decode(wire(mavlink.MAVLink_local_position_ned_message(4000, 0, 0, 0, 0, 0, 0)))
    (rc,) = d.decode(mc(0, 0, 500, 0))
    assert isinstance(rc, RcSample) and rc.channels_us == (1500, 1500, 1500, 1500) and rc.t_s == 4.0
    (rc,) = d.decode(mc(1000, -1000, 1000, 500))  # stick forward, full left, full throttle, half right yaw
    assert rc.channels_us == (1100, 1100, 1900, 1700)
    (rc,) = d.decode(mc(32767, 32767, 0, 32767))  # INT16_MAX: axis absent (centred)
    assert rc.channels_us == (1500, 1500, 1100, 1500)
    for bad in ((0, 0, 32767, 0), (0, 0, -1, 0), (0, 0, 1001, 0), (2000, 0, 500, 0)):
        assert d.decode(mc(*bad)) == []


def test_heartbeat_vehicle_and_gcs():
    d = Decoder()
    hb = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                           mavlink.MAV_MODE_FLAG_SAFETY_ARMED | 1, 2, 4, 3)
    (info,) = d.decode(wire(hb), t_rx_s=5.0)
    assert isinstance(info, VehicleInfo)
    assert (info.autopilot, info.type_name, info.mode_name, info.armed) == ("ardupilot", "QUADROTOR", "ALT_HOLD", True)
    gcs = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)
    assert d.decode(wire(gcs, (255, 190))) == []


def test_unhandled_messages_are_ignored_not_bad():
    d = Decoder()
    assert d.decode(wire(mavlink.MAVLink_system_time_message(0, 0))) == []
    assert d.ignored["SYSTEM_TIME"] == 1 and not d.bad


_f = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=32), st.just(math.nan))


@settings(max_examples=150, deadline=None)
@given(vals=st.lists(_f, min_size=10, max_size=10))
def test_no_float_value_makes_the_decoder_raise(vals):
    d = Decoder()
    msgs = [
        mavlink.MAVLink_attitude_quaternion_message(1, *vals[:4], *vals[4:7]),
        mavlink.MAVLink_attitude_message(1, *vals[:6]),
        mavlink.MAVLink_highres_imu_message(1, *vals[:9], 0, 0, 0, 0, 0),
        mavlink.MAVLink_local_position_ned_message(1, *vals[:6]),
    ]
    for m in msgs:
        for rec in d.decode(wire(m)):
            for name in ("q", "omega_rad_s", "gyro_rad_s", "accel_m_s2", "field_body", "p_ned_m", "v_ned_m_s"):
                arr = getattr(rec, name, None)
                if arr is not None:
                    assert np.all(np.isfinite(arr))
