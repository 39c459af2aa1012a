"""The embedded vehicle behaves like ArduCopter SITL where the runtime depends on it."""
from __future__ import annotations

import math
import subprocess
import sys
import time

import numpy as np
import pytest

from sitl_ctl.frames import euler_to_q, q_to_euler
from sitl_ctl.link import encode
from sitl_ctl.link.connection import mavlink, open_link
from sitl_ctl.link.params import ParamClient, read_ardupilot_params, read_ardupilot_settings
from sitl_ctl.sim.pilot import PilotParams, SimulatedPilot
from sitl_ctl.sim.vehicle import EmbeddedVehicle, VehicleConfig, VehicleSim

DEG = math.pi / 180.0
M = mavlink


def from_sys(msg, sysid=255, compid=191):
    """The message as the vehicle receives it from (sysid, compid)."""
    tx = M.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    return M.MAVLink(None).parse_buffer(msg.pack(tx))[0]


def cmd(command, *params, sysid=255):
    p = list(params) + [0.0] * (7 - len(params))
    return from_sys(M.MAVLink_command_long_message(1, 1, command, 0, *p), sysid)


def acks(sim):
    return [m for m in sim.take_outbox() if m.get_type() == "COMMAND_ACK"]


def run(sim, seconds, every=None, period=0.01):
    """Advance ``seconds``; call ``every(sim)`` each ``period`` (a controller's tick)."""
    n = int(round(seconds / period))
    out = []
    for _ in range(n):
        if every is not None:
            every(sim)
        sim.advance(period)
        out.extend(sim.take_outbox())
    return out


def quiet_sim(**kw):
    kw.setdefault("sensor_noise", False)
    return VehicleSim(VehicleConfig(**kw))


def yaw_of(sim):
    return float(q_to_euler(sim.plant.x[6:10])[2])


# --- identity, modes, arming --------------------------------------------------------------


def test_heartbeat_is_an_arducopter_quad():
    sim = quiet_sim()
    hb = sim.heartbeat()
    assert hb.type == M.MAV_TYPE_QUADROTOR and hb.autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA
    assert hb.custom_mode == 0 and hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED


@pytest.mark.parametrize("name,number", [("ALT_HOLD", 2), ("GUIDED_NOGPS", 20), ("STABILIZE", 0)])
def test_mode_changes_with_ack(name, number):
    sim = quiet_sim()
    sim.handle(cmd(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, number))
    (ack,) = acks(sim)
    assert ack.command == M.MAV_CMD_DO_SET_MODE and ack.result == M.MAV_RESULT_ACCEPTED
    assert sim.heartbeat().custom_mode == number and sim.mode_name == name
    sim.handle(from_sys(M.MAVLink_set_mode_message(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0)))
    (ack,) = acks(sim)
    assert ack.command == M.MAVLINK_MSG_ID_SET_MODE and ack.result == M.MAV_RESULT_ACCEPTED and sim.mode == 0


def test_unsupported_mode_and_command_are_refused():
    sim = quiet_sim()
    sim.handle(cmd(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 3))  # AUTO
    assert acks(sim)[0].result == M.MAV_RESULT_FAILED and sim.mode == 0
    sim.handle(cmd(M.MAV_CMD_NAV_TAKEOFF))
    assert acks(sim)[0].result == M.MAV_RESULT_UNSUPPORTED


def test_arm_disarm():
    sim = quiet_sim(start="ground")
    assert not sim.armed and sim.landed
    sim.handle(cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 1))
    assert acks(sim)[0].result == M.MAV_RESULT_ACCEPTED and sim.armed
    assert sim.heartbeat().base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    sim.handle(cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 0))
    assert not sim.armed


def test_ground_start_arm_and_the_pilot_takes_off_to_his_altitude():
    sim = quiet_sim(start="ground", start_alt_m=5.0)
    run(sim, 1.0)
    assert sim.landed and sim.plant.x[2] == 0.0  # disarmed: motors stopped, resting on the ground
    sim.handle(cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 1))
    run(sim, 12.0)
    assert not sim.landed and abs(-sim.plant.x[2] - 5.0) < 0.5


def test_disarmed_vehicle_falls_to_the_ground_and_stays():
    sim = quiet_sim(start_alt_m=2.0)
    sim.handle(cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 0))
    run(sim, 1.5)
    assert sim.plant.x[2] == 0.0 and sim.landed and np.all(sim.plant.x[3:6] == 0.0)


def test_commands_for_another_system_are_not_ours():
    sim = quiet_sim()
    m = from_sys(M.MAVLink_command_long_message(7, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 0, 0, 0, 0, 0))
    sim.handle(m)
    assert sim.armed and not acks(sim)


# --- streams --------------------------------------------------------------------------------


def count(msgs, mtype):
    return sum(1 for m in msgs if m.get_type() == mtype)


def test_set_message_interval_rates_like_arducopter():
    sim = quiet_sim(sched_loop_rate_hz=400.0)  # a stock ArduCopter's loop
    sim.handle(cmd(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, 10_000))
    sim.handle(cmd(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_SCALED_IMU, 2_500))  # 400 Hz asked
    sim.handle(cmd(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 4_000))
    assert all(a.result == M.MAV_RESULT_ACCEPTED for a in acks(sim))
    msgs = run(sim, 1.0)
    assert count(msgs, "ATTITUDE_QUATERNION") == 100
    # 2500 us -> 2 ms (whole ms), then capped: 2*800 < 2500 us loop period -> 3 ms (333 Hz)
    assert count(msgs, "SCALED_IMU") == 333
    assert count(msgs, "LOCAL_POSITION_NED") == 250
    sim.params["SCHED_LOOP_RATE"][0] = 1000  # a faster loop lifts the cap: 2 ms
    sim.handle(cmd(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_SCALED_IMU, 2_500))
    sim.handle(cmd(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, -1))  # stop
    acks(sim)
    msgs = run(sim, 1.0)
    assert count(msgs, "SCALED_IMU") == 500 and count(msgs, "ATTITUDE_QUATERNION") == 0


def test_set_message_interval_unknown_message_fails_and_default_needs_one():
    sim = quiet_sim()
    sim.handle(cmd(M.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 10_000))
    sim.handle(cmd(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_SCALED_IMU, 0))  # no default rate
    sim.handle(cmd(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, 0))  # default 4 Hz
    assert [a.result for a in acks(sim)] == [M.MAV_RESULT_FAILED, M.MAV_RESULT_FAILED, M.MAV_RESULT_ACCEPTED]


def test_stream_messages_are_stamped_with_simulated_time_and_decode():
    from sitl_ctl.link.decode import Decoder

    sim = quiet_sim()
    for mid in (M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, M.MAVLINK_MSG_ID_SCALED_IMU, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_GPS_RAW_INT, M.MAVLINK_MSG_ID_RC_CHANNELS,
                M.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW, M.MAVLINK_MSG_ID_SYS_STATUS):
        sim.handle(cmd(M.MAV_CMD_SET_MESSAGE_INTERVAL, mid, 20_000))
    acks(sim)
    msgs = run(sim, 1.0)
    d = Decoder()
    recs = []
    for m in msgs:
        recs.extend(d.decode(from_sys(m, 1, 1)))
    assert not d.bad, d.bad
    att = [m for m in msgs if m.get_type() == "ATTITUDE_QUATERNION"]
    assert att[-1].time_boot_ms == 1000
    lp = [r for r in recs if type(r).__name__ == "LocalPositionSample"][-1]
    assert lp.p_ned_m[2] == pytest.approx(sim.plant.x[2], abs=0.05)
    imu = [r for r in recs if type(r).__name__ == "ImuSample"][-1]
    assert imu.accel_m_s2[2] == pytest.approx(-9.81, abs=0.5)  # hovering: specific force ~ -g on z
    gps = [r for r in recs if type(r).__name__ == "GpsSample" and r.fix_type == 3]
    assert gps and abs(gps[-1].alt_m - (sim.home.alt_m + 10.0)) < 1.5
    servo = [m for m in msgs if m.get_type() == "SERVO_OUTPUT_RAW"][-1]
    assert 1100 < servo.servo1_raw < 1900


def test_request_data_stream_for_mavproxy():
    sim = quiet_sim()
    sim.handle(from_sys(M.MAVLink_request_data_stream_message(1, 1, M.MAV_DATA_STREAM_POSITION, 10, 1)))
    msgs = run(sim, 1.0)
    assert count(msgs, "LOCAL_POSITION_NED") == 10 and count(msgs, "GLOBAL_POSITION_INT") == 10


def test_timesync_is_answered():
    sim = quiet_sim()
    sim.handle(from_sys(M.MAVLink_timesync_message(0, 12345)))
    (ts,) = [m for m in sim.take_outbox() if m.get_type() == "TIMESYNC"]
    assert ts.ts1 == 12345 and ts.tc1 > 0


# --- parameters -----------------------------------------------------------------------------


def test_parameters_read_set_and_unknown():
    sim = quiet_sim()
    sim.handle(from_sys(M.MAVLink_param_request_read_message(1, 1, b"ANGLE_MAX", -1)))
    (pv,) = sim.take_outbox()
    assert pv.param_id == "ANGLE_MAX" and pv.param_value == 3000.0 and pv.param_type == M.MAV_PARAM_TYPE_INT16
    sim.handle(from_sys(M.MAVLink_param_set_message(1, 1, b"GUID_OPTIONS", 8.0, M.MAV_PARAM_TYPE_INT32)))
    (pv,) = sim.take_outbox()
    assert pv.param_value == 8.0 and sim.param("GUID_OPTIONS") == 8
    sim.handle(from_sys(M.MAVLink_param_request_read_message(1, 1, b"NO_SUCH_PARAM", -1)))
    assert sim.take_outbox() == []  # ArduPilot does not answer
    sim.handle(from_sys(M.MAVLink_param_request_list_message(1, 1)))
    allp = sim.take_outbox()
    assert len(allp) == allp[0].param_count and {"RC_OVERRIDE_TIME", "MAV_GCS_SYSID", "SCHED_LOOP_RATE",
                                                   "SERVO1_FUNCTION"} <= {p.param_id for p in allp}


# --- RC override rules ----------------------------------------------------------------------


def override(sim, chans: dict, sysid=255):
    sim.handle(from_sys(encode.rc_override(1, 1, chans), sysid))


def test_override_only_from_the_gcs_sysid():
    sim = quiet_sim()
    override(sim, {1: 1700}, sysid=1)  # a companion with its own id: ignored by ArduPilot
    sim.advance(0.01)
    assert sim.rc[0] != 1700 and sim.stats["rc_override_rejected_sysid"] == 1
    override(sim, {1: 1700})
    sim.advance(0.01)
    assert sim.rc[0] == 1700


def test_override_ignore_and_release_values():
    sim = quiet_sim()
    override(sim, {1: 1600, 2: 1400, 9: 1800})
    sim.advance(0.01)
    assert (sim.rc[0], sim.rc[1], sim.rc[8]) == (1600, 1400, 1800)
    pilot_thr = sim.rc_radio[2]
    assert sim.rc[2] == pilot_thr  # 65535 on channel 3: throttle stays with the pilot
    sim.handle(from_sys(M.MAVLink_rc_channels_override_message(1, 1, 0, 65535, *([65535] * 6), 0, 0)))
    sim.advance(0.01)
    assert sim.rc[0] == sim.rc_radio[0] and sim.rc[1] == 1400 and sim.rc[8] == 1800  # 0 releases 1-8, ignores 9+
    sim.handle(from_sys(encode.rc_release(1, 1)))
    sim.advance(0.01)
    assert sim.rc[1] == sim.rc_radio[1] and sim.rc[8] == sim.rc_radio[8]  # 65534 releases 9-16


def test_override_times_out_per_channel_after_rc_override_time():
    sim = quiet_sim()
    override(sim, {1: 1600})
    sim.advance(1.5)
    override(sim, {2: 1400})
    sim.advance(1.6)  # ch1 last set 3.1 s ago, ch2 1.6 s ago
    assert sim.rc[0] == sim.rc_radio[0] and sim.rc[1] == 1400
    sim.params["RC_OVERRIDE_TIME"][0] = -1.0  # never times out
    override(sim, {1: 1600})
    sim.advance(5.0)
    assert sim.rc[0] == 1600
    sim.params["RC_OVERRIDE_TIME"][0] = 0.0  # overrides disabled
    sim.advance(0.01)
    assert sim.rc[0] == sim.rc_radio[0]


# --- flight modes ---------------------------------------------------------------------------


def stick_map(sim: VehicleSim) -> encode.StickMap:
    """The angles output's stick map from the vehicle's own parameters, as a session reads
    them (SITL's RC1..8 are calibrated 1000..2000, not RC_Channel's 1100..1900 defaults)."""
    from sitl_ctl.runtime.outputs import AnglesSettings

    return AnglesSettings.from_params({k: v[0] for k, v in sim.params.items()}).stick_map


def test_stabilize_follows_angle_sticks_from_our_encoder():
    sim = quiet_sim()
    q_d = euler_to_q(10 * DEG, -5 * DEG, 0.0)

    def tick(s):
        s.handle(from_sys(encode.angles_override(1, 1, q_d, yaw_of(s), 0.0, stick_map(s))))

    run(sim, 2.0, tick)
    roll, pitch, _ = q_to_euler(sim.plant.x[6:10])
    assert abs(roll - 10 * DEG) < 0.5 * DEG and abs(pitch + 5 * DEG) < 0.5 * DEG
    # the pilot holds altitude by hand (angle boost helps him)
    assert abs(-sim.plant.x[2] - 10.0) < 1.0


def test_yaw_stick_is_a_rate():
    sim = quiet_sim()

    def tick(s):
        s.handle(from_sys(encode.angles_override(1, 1, np.array([1.0, 0, 0, 0]), yaw_of(s), 0.5, stick_map(s))))

    run(sim, 1.0, tick)
    assert sim.plant.x[12] == pytest.approx(0.5, abs=0.03)


def test_alt_hold_centred_throttle_holds_altitude_while_tilting():
    sim = quiet_sim(start_mode="ALT_HOLD")
    q_d = euler_to_q(0.0, -8 * DEG, 0.0)

    def tick(s):
        s.handle(from_sys(encode.angles_override(1, 1, q_d, yaw_of(s), 0.0, stick_map(s))))
        s.handle(from_sys(encode.rc_override(1, 1, {3: 1500})))  # centred throttle

    run(sim, 3.0, tick)
    assert abs(-sim.plant.x[2] - 10.0) < 0.3
    assert sim.plant.x[3] > 1.0  # nose down: accelerating north


def guided(sim, rates, thrust):
    sim.handle(from_sys(encode.attitude_target_rates(1, 1, rates, thrust)))


def test_guided_nogps_body_rates_and_climb_rate_thrust():
    sim = quiet_sim(start_mode="GUIDED_NOGPS")
    run(sim, 1.5, lambda s: guided(s, [0.0, 0.0, 0.4], 0.5))  # 0.5 = hold altitude (climb rate)
    assert sim.plant.x[12] == pytest.approx(0.4, abs=0.03)
    assert abs(-sim.plant.x[2] - 10.0) < 0.3
    run(sim, 1.5, lambda s: guided(s, [0.0, 0.0, 0.0], 0.7))  # climb at 0.4 x PILOT_SPEED_UP
    assert -sim.plant.x[5] == pytest.approx(1.0, abs=0.25)


def test_guided_nogps_thrust_as_thrust_with_guid_options_8():
    sim = quiet_sim(start_mode="GUIDED_NOGPS")
    sim.params["GUID_OPTIONS"][0] = 8
    hover = sim.param("MOT_THST_HOVER")
    run(sim, 1.0, lambda s: guided(s, [0.0, 0.0, 0.0], hover))
    assert abs(sim.plant.x[5]) < 0.1 and sim.thrust_n == pytest.approx(sim.vehicle.weight_n, rel=0.01)
    run(sim, 1.0, lambda s: guided(s, [0.0, 0.0, 0.0], hover * 1.3))
    assert -sim.plant.x[5] > 2.0  # 30 % more thrust: climbing fast


def test_guided_target_ignored_outside_guided_and_nan_ignored():
    sim = quiet_sim()
    guided(sim, [0.0, 0.0, 1.0], 0.5)
    assert sim._guided is None
    sim._set_mode(20)
    m = M.MAVLink_set_attitude_target_message(0, 1, 1, 128, [1, 0, 0, 0], math.nan, 0.0, 0.0, 0.5)
    sim.handle(from_sys(m))
    assert sim._guided is None
    run(sim, 0.5)
    assert np.all(np.isfinite(sim.plant.x))


def test_guided_timeout_levels_and_holds():
    sim = quiet_sim(start_mode="GUIDED_NOGPS")
    guided(sim, [0.3, 0.0, 0.0], 0.5)
    run(sim, 0.3)
    assert abs(q_to_euler(sim.plant.x[6:10])[0]) > 3 * DEG
    run(sim, 4.0)  # GUID_TIMEOUT 3 s, then level
    assert abs(q_to_euler(sim.plant.x[6:10])[0]) < 1 * DEG and abs(-sim.plant.x[2] - sim._alt_t) < 0.5


def test_motor_passthrough_works_even_disarmed():
    sim = quiet_sim(start="ground")
    for n, ch in zip(range(1, 5), (9, 10, 11, 12)):
        sim.params[f"SERVO{n}_FUNCTION"][0] = 50 + ch  # RCIN9..12
    assert not sim.armed
    override(sim, {9: 1300, 10: 1300, 11: 1300, 12: 1300})
    sim.advance(0.01)
    assert sim.pwm_out == [1300.0] * 4
    override(sim, {9: 1900, 10: 1900, 11: 1900, 12: 1900})
    run(sim, 0.5)
    assert -sim.plant.x[2] > 0.3  # disarmed, and yet it flies: why motors mode needs SITL or props off


# --- the pilot ------------------------------------------------------------------------------


def test_pilot_holds_altitude_like_a_person():
    sim = VehicleSim(VehicleConfig(seed=3))
    alts, thr = [], []
    for _ in range(800):  # 8 s
        sim.advance(0.01)
        alts.append(-sim.plant.x[2])
        thr.append(sim.rc[2])
    alts = np.array(alts[200:])
    assert np.all(np.abs(alts - 10.0) < 1.0)  # holds it...
    assert np.std(alts) > 0.005  # ...not perfectly
    assert len(set(thr)) > 20  # his hand moves


def test_pilot_reacts_late():
    p = SimulatedPilot(PilotParams(noise_us=0.0, wander_us_per_sqrt_s=0.0, reaction_delay_s=0.25),
                       np.random.default_rng(0))
    t, outs = 0.0, []
    while t < 0.6:
        alt = 10.0 if t < 0.1 else 9.0  # drops 1 m at t = 0.1 s
        outs.append((t, p.update(t, alt, 0.0)[2]))
        t += 0.001
    before = [u for tt, u in outs if tt < 0.34]
    after = [u for tt, u in outs if tt > 0.40]
    assert max(before) <= 1501 and min(after) > 1540  # reacts 0.25 s later, adds throttle


def test_pilot_is_seeded():
    def trace(seed):
        sim = VehicleSim(VehicleConfig(seed=seed))
        run(sim, 1.0)
        return sim.plant.x.copy()

    np.testing.assert_array_equal(trace(5), trace(5))
    assert not np.array_equal(trace(5), trace(6))


def test_engage_switch_flips_rc7():
    sim = quiet_sim(engage_at_s=0.5)
    sim.advance(0.1)
    assert sim.rc[6] == 1000
    run(sim, 0.5)
    assert sim.rc[6] == 2000
    sim.handle(from_sys(M.MAVLink_named_value_int_message(0, b"ENGAGE", 0), 250))
    sim.advance(0.05)
    assert sim.rc[6] == 1000


# --- over a socket: lockstep and the Python API ------------------------------------------------


def lockstep_flight(seed):
    ev = EmbeddedVehicle(VehicleConfig(listen="tcpin:127.0.0.1:0", lockstep=True, rate_hz=100, seed=seed),
                         mode="thread").start()
    link = open_link(ev.url)
    try:
        link.wait_heartbeat(5.0)
        assert link.set_message_interval(M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, 100).accepted
        stamps, qs = [], []
        q_d = euler_to_q(5 * DEG, 0.0, 0.0)
        for k in range(150):
            if k % 2:
                link.send(encode.angles_override(1, 1, q_d, 0.0, 0.0))
            else:
                link.send(encode.timesync_request(k))
            m = link.wait_for(lambda m: m.get_type() == "ATTITUDE_QUATERNION" and m.time_boot_ms > (stamps or [-1])[-1],
                              2.0)
            assert m is not None, f"no step at tick {k}"
            stamps.append(m.time_boot_ms)
            qs.append((m.q1, m.q2, m.q3, m.q4))
        return stamps, qs
    finally:
        link.close()
        ev.stop()


def test_lockstep_advances_one_period_per_tick_and_is_deterministic():
    s1, q1 = lockstep_flight(7)
    s2, q2 = lockstep_flight(7)
    assert np.all(np.diff(s1) == 10)  # 100 Hz: exactly 10 ms of simulated time per tick
    assert s1 == s2 and q1 == q2  # same seed, same commands: the same flight, bit for bit
    assert q1[-1] != q1[0]  # and it did move (5 deg roll command)


def test_embedded_vehicle_subprocess_and_settings():
    ev = EmbeddedVehicle(VehicleConfig(listen="tcpin:127.0.0.1:0", gcs_sysid_param="SYSID_MYGCS")).start()
    link = open_link(ev.url)
    try:
        info = link.wait_heartbeat(5.0)
        assert info.is_ardupilot and info.mode_name == "STABILIZE" and info.armed
        s = read_ardupilot_settings(link, timeout_s=0.3, retries=2)
        assert s.gcs_sysid_param == "SYSID_MYGCS" and s.gcs_sysid == 255 and s.angle_max_cdeg == 3000
        assert s.sched_loop_rate_hz == 1000 and not s.thrust_is_thrust and s.rc_override_time_s == 3.0
        # one reading of the parameters, one interpretation: the angles output's stick map from
        # the runtime's parameter dict is the one the settings reader makes
        from sitl_ctl.link.encode import StickMap
        from sitl_ctl.runtime.outputs import AnglesSettings

        params = read_ardupilot_params(link)
        assert {"ANGLE_MAX", "RCMAP_ROLL", "RC1_MIN", "RC4_REVERSED", "MOT_THST_HOVER"} <= set(params)
        assert AnglesSettings.from_params(params).stick_map == StickMap.from_settings(s)
        import asyncio

        from sitl_ctl.link.params import read_ardupilot_params_async

        assert asyncio.run(read_ardupilot_params_async(link)) == params  # the session's path reads the same
        assert ParamClient(link).set("GUID_OPTIONS", 8, M.MAV_PARAM_TYPE_INT32) == 8.0
        assert link.set_mode(2).accepted
        assert link.wait_for(lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == 2, 3.0) is not None
    finally:
        link.close()
        ev.stop()
    assert ev.proc is None


def test_cli_rejects_bad_input_cleanly():
    r = subprocess.run([sys.executable, "-m", "sitl_ctl.cli", "vehicle", "--rate", "0"], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and "rate_hz" in r.stderr and "Traceback" not in r.stderr
    r = subprocess.run([sys.executable, "-m", "sitl_ctl.cli", "vehicle", "--listen", "bogus:1:2"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "unknown scheme" in r.stderr and "Traceback" not in r.stderr


def test_udp_listen_works_too():
    ev = EmbeddedVehicle(VehicleConfig(listen="udpin:127.0.0.1:0"), mode="thread").start()
    assert ev.url.startswith("udpout:127.0.0.1:")
    link = open_link(ev.url)
    try:
        t0 = time.monotonic()
        assert link.wait_heartbeat(5.0).is_ardupilot
        assert time.monotonic() - t0 < 5.0
    finally:
        link.close()
        ev.stop()


def test_lockstep_tick_ends_with_system_time_and_400_hz_streams_fill_every_tick():
    sim = quiet_sim(lockstep=True, rate_hz=400.0)  # SCHED_LOOP_RATE defaults to the 1 kHz loop
    sim.handle(cmd(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, 2500))
    assert acks(sim)[0].result == M.MAV_RESULT_ACCEPTED
    for k in range(1, 41):
        sim.tick()
        out = sim.take_outbox()
        assert out[-1].get_type() == "SYSTEM_TIME" and out[-1].time_boot_ms == int(k * 2.5)
        assert count(out, "ATTITUDE_QUATERNION") >= 1  # 2 ms (whole ms) < 2.5 ms period
    assert sim.t == pytest.approx(0.1, abs=1e-12)


@pytest.mark.slow
def test_subprocess_vehicle_does_not_outlive_a_killed_parent(tmp_path):
    """The program that started the vehicle dies by SIGKILL: the vehicle exits by itself."""
    import os
    import signal as sig

    script = (
        "from sitl_ctl.sim.vehicle import EmbeddedVehicle, VehicleConfig\n"
        "ev = EmbeddedVehicle(VehicleConfig(listen='tcpin:127.0.0.1:0')).start()\n"
        "print(ev.proc.pid, flush=True)\n"
        "import time; time.sleep(60)\n"
    )
    parent = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        child = int(parent.stdout.readline())
        os.kill(parent.pid, sig.SIGKILL)
        parent.wait(10)
        t_end = time.monotonic() + 10.0
        alive = True
        while time.monotonic() < t_end and alive:
            try:
                os.kill(child, 0)
                with open(f"/proc/{child}/stat") as f:
                    alive = f.read().split(")")[1].split()[0] != "Z"
            except (ProcessLookupError, FileNotFoundError):
                alive = False
            time.sleep(0.1)
        assert not alive, "the vehicle outlived its parent"
    finally:
        parent.stdout.close()
        if parent.poll() is None:
            parent.kill()


def test_wind_pushes_a_level_vehicle_downwind():
    sim = quiet_sim(wind_m_s=5.0, wind_from_deg=0.0)  # from the north; drag defaults to 0.1 N/(m/s)
    assert sim.vehicle.linear_drag_n_s_m == 0.1
    run(sim, 5.0)
    v_n, v_e = sim.plant.x[3], sim.plant.x[4]
    tau = sim.vehicle.mass_kg / 0.1
    assert v_n == pytest.approx(-5.0 * (1.0 - math.exp(-5.0 / tau)), abs=0.3) and abs(v_e) < 0.1


def test_garbage_in_never_crashes_the_vehicle():
    sim = quiet_sim(start_mode="GUIDED_NOGPS")
    nan, inf = math.nan, math.inf
    junk = [
        M.MAVLink_command_long_message(1, 1, M.MAV_CMD_DO_SET_MODE, 0, nan, inf, 0, 0, 0, 0, 0),
        M.MAVLink_command_long_message(1, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, nan, nan, 0, 0, 0, 0, 0),
        M.MAVLink_command_long_message(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, nan, 0, 0, 0, 0, 0, 0),
        M.MAVLink_set_attitude_target_message(0, 1, 1, 0, [nan, 0, 0, 0], inf, -inf, nan, nan),
        M.MAVLink_set_attitude_target_message(0, 1, 1, 128, [1, 0, 0, 0], 1e30, -1e30, 0.0, 0.5),
        M.MAVLink_param_set_message(1, 1, b"ANGLE_MAX", nan, M.MAV_PARAM_TYPE_INT16),
        M.MAVLink_param_request_read_message(1, 1, b"", 30000),
        M.MAVLink_request_data_stream_message(1, 1, 99, 65535, 1),
        M.MAVLink_rc_channels_override_message(1, 1, *([7] * 8)),
    ]
    for m in junk:
        sim.handle(from_sys(m))
        run(sim, 0.05)
    assert np.all(np.isfinite(sim.plant.x)) and sim.param("ANGLE_MAX") == 3000


def test_get_message_interval_and_request_message():
    sim = quiet_sim()
    sim.handle(cmd(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 20_000))
    sim.take_outbox()
    for mid in (M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_SCALED_IMU, 9999):
        sim.handle(cmd(M.MAV_CMD_GET_MESSAGE_INTERVAL, mid))
    out = sim.take_outbox()
    iv = [m.interval_us for m in out if m.get_type() == "MESSAGE_INTERVAL"]
    res = [m.result for m in out if m.get_type() == "COMMAND_ACK"]
    assert iv == [20_000, -1, 0] and res == [M.MAV_RESULT_ACCEPTED, M.MAV_RESULT_ACCEPTED, M.MAV_RESULT_FAILED]
    sim.handle(cmd(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION))
    out = sim.take_outbox()
    assert out[0].result == M.MAV_RESULT_ACCEPTED and out[1].get_type() == "AUTOPILOT_VERSION"
    assert out[1].capabilities & M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    sim.handle(cmd(M.MAV_CMD_REQUEST_MESSAGE, 9999))
    assert acks(sim)[0].result == M.MAV_RESULT_FAILED
    sim.handle(from_sys(M.MAVLink_set_mode_message(1, 0, 2)))  # no custom-mode flag
    assert acks(sim)[0].result == M.MAV_RESULT_UNSUPPORTED and sim.mode == 0


def test_scaled_imu_and_attitude_quaternion_need_set_message_interval():
    sim = quiet_sim()
    sim.handle(from_sys(M.MAVLink_request_data_stream_message(1, 1, M.MAV_DATA_STREAM_ALL, 10, 1)))
    msgs = run(sim, 1.0)
    assert count(msgs, "SCALED_IMU") == 0 and count(msgs, "ATTITUDE_QUATERNION") == 0
    assert count(msgs, "RAW_IMU") == 10 and count(msgs, "ATTITUDE") >= 10


def test_stabilize_centred_throttle_is_exactly_hover_and_the_rates_output_agrees():
    """STABILIZE: Mode::get_pilot_desired_throttle normalises the stick about
    RC_Channel::get_control_mid (484 of 1000 for 1000..2000 with the throttle's 30 us dead
    zone), so 1500 us is exactly MOT_THST_HOVER. The runtime's rates output sends the same
    stick as SET_ATTITUDE_TARGET thrust (GUID_OPTIONS 8 -> set_throttle_out, the same input):
    its map must be this vehicle's, stick for stick, or the handover steps the thrust."""
    from sitl_ctl.runtime.outputs import RatesSettings, pilot_desired_throttle

    sim = quiet_sim()
    hover = sim.param("MOT_THST_HOVER")
    assert sim._throttle_mid() == 484
    cfg = RatesSettings.from_params({k: float(v[0]) for k, v in sim.params.items()})
    assert cfg.thst_hover == hover and cfg.throttle_dz_us == 30.0
    for pwm in range(990, 2011, 7):
        sim.rc[2] = pwm
        ours = sim._stabilize_throttle(sim._throttle_control())  # level: angle boost 1
        assert pilot_desired_throttle(float(pwm), cfg) == pytest.approx(ours, abs=1e-12), pwm
    sim.rc[2] = 1500
    assert sim._stabilize_throttle(sim._throttle_control()) == pytest.approx(hover, abs=1e-12)
    assert pilot_desired_throttle(1500.0, cfg) == pytest.approx(hover, abs=1e-12)
    sim.rc[2] = 1000
    assert pilot_desired_throttle(1000.0, cfg) == 0.0 == sim._stabilize_throttle(sim._throttle_control())
    assert pilot_desired_throttle(float("nan"), cfg) == 0.0
