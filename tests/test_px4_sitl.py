"""`sitl-ctl fly --output rates` on a real PX4 SITL (SIH) through OFFBOARD (tests/sitl_px4.py).

What is checked on the real firmware: PX4's INT32 parameters read back right (bytewise
encoding); hover and a circle in OFFBOARD with ``--altitude auto`` (no pilot at all) within
a stated RMSE; every release hands the vehicle to LOITER, seen on the vehicle by an
independent MAVSDK peer -- after the duration, Ctrl-C, and a lost input stream; with
sitl-ctl killed outright PX4's own offboard-loss failsafe takes it; a pilot-throttle
altitude mode on an RC-less PX4 is refused with the reason.
"""
from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
import time

import pytest

from sitl_ctl.runtime.pipeline import PipelineConfig
from sitl_ctl.runtime.session import Session, SessionOptions

pytestmark = [pytest.mark.sitl, pytest.mark.integration]

# Horizontal RMSE bounds on PX4 SIH, scored on PX4's own estimate. That estimate wanders (its
# velocity is not the derivative of its position in a steady hold), so PX4's own LOITER misses
# its set-point by tenths of a metre on it too: the hover test prints that baseline beside ours.
HOVER_RMSE_M = 1.0
CIRCLE_RMSE_M = 1.0
ALT_RMSE_M = 0.3


@pytest.fixture(autouse=True)
def _bounded_wall_time():
    from _wall_limit import wall_limit

    with wall_limit(150):
        yield


def _fly(px4, tmp_path, **kw):
    from sitl_ctl.runtime.fly import run_fly

    args = dict(connect=px4.offboard_url, output="rates", altitude="auto", engage_now=True, trajectory="hover",
                duration_s=6.0, log_dir=tmp_path)
    args.update(kw)
    return run_fly(**args)


def test_px4_int32_parameters_read_bytewise(px4_sitl):
    from sitl_ctl.link.connection import open_link
    from sitl_ctl.link.params import ParamClient

    with open_link(px4_sitl.offboard_url) as link:
        link.wait_heartbeat(10.0)
        pc = ParamClient(link)
        assert pc.read("SYS_AUTOSTART") == 10040  # INT32: its bytes in the float field
        assert pc.read("MAV_SYS_ID") == px4_sitl.sysid
        assert pc.read("COM_OF_LOSS_T") > 0  # REAL32 as is


def _px4_own_hold_rmse(px4, seconds: float) -> float:
    """PX4's own LOITER: horizontal RMSE of LOCAL_POSITION_NED against POSITION_TARGET_LOCAL_NED."""
    import math

    import numpy as np

    from sitl_ctl.link.connection import mavlink, open_link

    with open_link(px4.offboard_url) as link:
        link.wait_heartbeat(10.0)
        link.set_message_interval(mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED, 50.0)
        tgt, err = None, []
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            for _, m in link.recv_nonblocking():
                if m.get_type() == "POSITION_TARGET_LOCAL_NED" and math.isfinite(m.x):
                    tgt = (m.x, m.y)
                elif m.get_type() == "LOCAL_POSITION_NED" and tgt is not None:
                    err.append(math.hypot(tgt[0] - m.x, tgt[1] - m.y))
            time.sleep(0.01)
    assert len(err) > 10 * seconds, "no LOCAL_POSITION_NED / POSITION_TARGET_LOCAL_NED from PX4"
    return float(np.sqrt(np.mean(np.square(err))))


def test_px4_hover_and_circle_in_offboard_with_auto_altitude(px4_airborne, tmp_path):
    px4 = px4_airborne
    own = _px4_own_hold_rmse(px4, 6.0)
    d = _fly(px4, tmp_path / "hover", duration_s=6.0)
    print(f"px4 LOITER's own hold (6 s, same estimate): rmse {own:.3f} m")
    print(f"px4 hover: rmse {d['rmse_position_m']:.3f} m  max {d['max_position_error_m']:.3f} m  "
          f"alt rmse {d['rmse_altitude_m']:.3f} m  loop {d['loop']['rate_hz_achieved']:.1f} Hz  {d['end_detail']}")
    assert d["end_reason"] == "duration", d["end_detail"]
    assert "RC_CHANNELS" not in d["preflight"]["stream_hz"]  # an RC-less PX4: not asked for
    assert "COM_OF_LOSS_T" in d["preflight"]["params"] and "PX4 leaves OFFBOARD" in d["preflight"]["px4_offboard"]
    assert d["preflight"]["released_to"] == "LOITER" and px4.flight_mode() == "HOLD"
    assert d["rmse_position_m"] < HOVER_RMSE_M and d["rmse_altitude_m"] < ALT_RMSE_M
    # the tlog replayed: every rates command reproduced (the neutral setpoints streamed before
    # the OFFBOARD switch and during the release are not ticks)
    from sitl_ctl.replay.engine import replay_file

    r = replay_file(next((tmp_path / "hover").glob("*.tlog")))
    print("px4 hover replay:", r["recorded_commands"], "recorded commands,", r["commands_equal"], "equal")
    assert r["recorded_commands"] > 500 and r["commands_equal"] == r["recorded_commands"], r.get("first_difference")
    d = _fly(px4, tmp_path / "circle", duration_s=12.0, trajectory="circle")
    print(f"px4 circle: rmse {d['rmse_position_m']:.3f} m  max {d['max_position_error_m']:.3f} m  "
          f"alt rmse {d['rmse_altitude_m']:.3f} m  {d['end_detail']}")
    assert d["end_reason"] == "duration", d["end_detail"]
    assert d["preflight"]["released_to"] == "LOITER" and px4.flight_mode() == "HOLD"
    assert d["rmse_position_m"] < CIRCLE_RMSE_M and d["rmse_altitude_m"] < ALT_RMSE_M


def _session(px4, tmp_path, altitude="auto", duration_s=30.0):
    cfg = PipelineConfig(output="rates", altitude=altitude, trajectory="hover")
    return Session(SessionOptions(url=px4.offboard_url, pipeline=cfg, log_dir=tmp_path, engage_now=True,
                                  duration_s=duration_s))


def test_px4_ctrl_c_and_lost_stream_hand_back_to_loiter(px4_airborne, tmp_path):
    px4 = px4_airborne
    s = _session(px4, tmp_path / "sigint")

    async def interrupt():
        task = asyncio.ensure_future(s.run())
        while s.ticks < 200 and not task.done():
            await asyncio.sleep(0.01)
        if not task.done():  # a session that ended by itself: its reason fails the test below
            os.kill(os.getpid(), signal.SIGINT)
        return await task

    res = asyncio.run(interrupt())
    print("px4 ctrl-c:", res.end_reason, res.detail)
    assert res.end_reason == "sigint" and res.preflight["released_to"] == "LOITER"
    assert px4.flight_mode() == "HOLD"
    # PX4's streams stop for 0.5 s (the process stopped): the session sees them stale,
    # releases, and the LOITER request is taken once PX4 runs again.
    s = _session(px4, tmp_path / "stale")

    async def stall():
        task = asyncio.ensure_future(s.run())
        while s.ticks < 200 and not task.done():
            await asyncio.sleep(0.01)
        os.kill(px4.pid, signal.SIGSTOP)
        await asyncio.sleep(0.5)
        os.kill(px4.pid, signal.SIGCONT)
        return await task

    try:
        res = asyncio.run(stall())
    finally:
        os.kill(px4.pid, signal.SIGCONT)
    print("px4 stalled streams:", res.end_reason, res.detail)
    assert res.end_reason in ("stale_stream", "heartbeat_lost"), res.detail
    assert res.preflight["released_to"] == "LOITER"
    assert px4.flight_mode() == "HOLD"


def test_px4_a_second_sender_of_rates_ends_the_session(px4_airborne, tmp_path):
    """A second party (here on PX4's GCS link) sending SET_ATTITUDE_TARGET body rates while
    we fly OFFBOARD: PX4's ATTITUDE_TARGET shows rates none of ours held; the session
    releases to LOITER with the reason."""
    import threading

    from sitl_ctl.link.connection import mavlink, open_link

    px4 = px4_airborne
    s = _session(px4, tmp_path / "intruder")
    stop = threading.Event()

    def intruder():  # yaw at 0.5 rad/s, thrust about hover, 100 Hz
        with open_link(f"udpout:127.0.0.1:{18570 + px4.instance}", source_system=254, source_component=190) as link:
            while not stop.is_set():
                link.send(mavlink.MAVLink_set_attitude_target_message(
                    0, px4.sysid, 1, mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE, [1, 0, 0, 0],
                    0.0, 0.0, 0.5, 0.5))
                time.sleep(0.01)

    async def fly():
        task = asyncio.ensure_future(s.run())
        while s.ticks < 200 and not task.done():
            await asyncio.sleep(0.01)
        th.start()
        return await task

    th = threading.Thread(target=intruder, daemon=True)
    try:
        res = asyncio.run(fly())
    finally:
        stop.set()
        if th.is_alive():
            th.join(5)
    print("px4 second sender:", res.end_reason, res.detail)
    assert res.preflight["watch_streams"] == {"ATTITUDE_TARGET": True}
    assert res.end_reason == "foreign_control", res.detail
    assert "body rates" in res.detail and "0.500) rad/s" in res.detail
    assert res.preflight["released_to"] == "LOITER" and px4.flight_mode() == "HOLD"


def test_px4_offboard_loss_is_pxs_own_failsafe(px4_airborne, tmp_path):
    """sitl-ctl killed (SIGKILL: no release at all): after COM_OF_LOSS_T PX4 leaves OFFBOARD
    and flies COM_OBL_RC_ACT; set to 5 (Hold) here, as firmware_notes/px4.md advises."""
    px4 = px4_airborne
    from sitl_ctl.link.connection import open_link
    from sitl_ctl.link.params import ParamClient
    from pymavlink.dialects.v20 import common as mavlink

    with open_link(px4.offboard_url) as link:
        link.wait_heartbeat(10.0)
        pc = ParamClient(link)
        assert pc.set("COM_OBL_RC_ACT", 5, mavlink.MAV_PARAM_TYPE_INT32) == 5
    js = tmp_path / "fly.json"
    proc = subprocess.Popen([sys.executable, "-c", "from sitl_ctl.cli import main; main()", "fly", "--connect",
                             px4.offboard_url, "--output", "rates", "--altitude", "auto", "--engage-now",
                             "--duration", "30", "--log-dir", str(tmp_path / "log"), "--json", str(js)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        t0 = time.monotonic()
        mode = None
        while time.monotonic() - t0 < 40:  # wait until sitl-ctl has PX4 in OFFBOARD
            mode = px4.flight_mode()
            if mode == "OFFBOARD":
                break
            assert proc.poll() is None, proc.stdout.read()
            time.sleep(0.5)
        assert mode == "OFFBOARD"
        time.sleep(1.0)
        proc.kill()
        proc.wait(5.0)
        t_kill = time.monotonic()
        while time.monotonic() - t_kill < 10 and (mode := px4.flight_mode()) == "OFFBOARD":
            time.sleep(0.2)
        print(f"px4 after SIGKILL of sitl-ctl: {mode} {time.monotonic() - t_kill:.1f} s later")
        assert mode == "HOLD"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5.0)


def test_px4_pilot_throttle_modes_refused_without_a_pilot(px4_sitl, tmp_path):
    d = _fly(px4_sitl, tmp_path / "hold", altitude="hold", duration_s=1.0)
    print("px4 hold, no pilot:", d["end_detail"])
    assert d["end_reason"] == "preflight_failed"
    assert "no pilot input" in d["end_detail"] and "--altitude auto" in d["end_detail"]
    d = _fly(px4_sitl, tmp_path / "angles", output="angles", altitude=None, duration_s=1.0)
    assert d["end_reason"] == "preflight_failed" and "RC-loss failsafe" in d["end_detail"], d["end_detail"]
    assert json.dumps(d)  # the summary stays serialisable


def test_px4_hold_flies_on_a_gcs_joysticks_throttle(px4_airborne, tmp_path):
    """--altitude hold on PX4 with the pilot on a GCS joystick (MAVSDK manual_control, the
    way QGC sends it): PX4 passes its manual input on as MANUAL_CONTROL; throttle at mid
    holds the altitude, then 0.8 climbs. Last in the module: letting go of the joystick is
    PX4's manual-control loss."""
    px4 = px4_airborne
    px4.joystick(0.5)
    s = _session(px4, tmp_path, altitude="hold", duration_s=8.0)

    async def fly():
        task = asyncio.ensure_future(s.run())
        while s.ticks < 400 and not task.done():
            await asyncio.sleep(0.01)
        px4.joystick(0.8)  # 0.8 of the stick: above the dead zone, climb
        return await task

    try:
        res = asyncio.run(fly())
    finally:
        px4.joystick(0.5)
    from sitl_ctl import runlog

    a, _ = runlog.load(res.controller_log)
    t = a["t_s"] - a["t_s"][0]
    alt = -a["p_ned_m"][:, 2]
    held = alt[(t > 1.0) & (t < 4.0)]
    climb = alt[-1] - alt[t <= 4.0][-1]
    print(f"px4 hold on a joystick: held {held.min():.2f}..{held.max():.2f} m, then climbed {climb:.2f} m in "
          f"{t[-1] - 4.0:.1f} s; {res.end_reason}: {res.detail}")
    assert res.end_reason == "duration", res.detail
    assert "MANUAL_CONTROL" in res.preflight["stream_hz"]
    assert held.max() - held.min() < 0.5
    assert climb > 1.0  # 0.8 stick: (800 - 600) / 400 x MPC_Z_VEL_MAX_UP 3 m/s = 1.5 m/s
    assert res.preflight["released_to"] in ("LOITER", "POSCTL")
    # --altitude pilot: the joystick's throttle through PX4's own curve (mid = MPC_THR_HOVER)
    d = _fly(px4, tmp_path / "pilot", altitude="pilot", duration_s=2.0)
    a, meta = runlog.load(d["controller_log"])
    hover = meta["pipeline"]["vehicle_params"]["MPC_THR_HOVER"]
    print(f"px4 pilot on a joystick at mid: thrust sent {a['cmd.thrust'].min():.3f}..{a['cmd.thrust'].max():.3f}, "
          f"MPC_THR_HOVER {hover:g}; {d['end_reason']}: {d['end_detail']}")
    assert d["end_reason"] == "duration" and d["preflight"]["released_to"] in ("LOITER", "POSCTL")
    assert abs(a["cmd.thrust"] - hover).max() < 0.01


def test_px4_highres_imu_units_clock_and_compass(px4_sitl):
    """What the ECF reads on PX4: HIGHRES_IMU decoded in SI (at rest: |f| = g, no rotation),
    stamped on the vehicle's boot clock (beside ATTITUDE's time_boot_ms), one compass sample
    per new reading (fields_updated bits 6-8), and a field in gauss whose inclination and
    intensity are the World Magnetic Model's where PX4 says it is (GPS_RAW_INT)."""
    import math

    import numpy as np

    from sitl_ctl.estimation.magfield import decimal_year, wmm_field
    from sitl_ctl.frames import qrotate_body_to_ned
    from sitl_ctl.link.connection import mavlink, open_link
    from sitl_ctl.link.decode import Decoder
    from sitl_ctl.records import ImuSample, MagSample

    dec = Decoder()
    hr, imu, mag, att, gps, q = [], [], [], [], None, None
    att_rates = []  # ATTITUDE's body rates (rad/s), to check the gyro's units whatever the motion
    with open_link(px4_sitl.offboard_url) as link:
        link.wait_heartbeat(10.0)
        link.set_message_interval(mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, 100.0)
        t_end = time.monotonic() + 4.0
        while time.monotonic() < t_end:
            for _, m in link.recv_nonblocking():
                mt = m.get_type()
                if mt == "HIGHRES_IMU":
                    hr.append(m)
                    for r in dec.decode(m):
                        if isinstance(r, ImuSample):
                            imu.append(r)
                        elif isinstance(r, MagSample):
                            mag.append((r, q))  # with the newest attitude, to take it to NED
                elif mt == "ATTITUDE":
                    att.append((m.time_boot_ms * 1e-3, hr[-1].time_usec * 1e-6 if hr else math.nan))
                    att_rates.append((m.rollspeed, m.pitchspeed, m.yawspeed))
                elif mt == "ATTITUDE_QUATERNION":
                    q = np.array([m.q1, m.q2, m.q3, m.q4])
                elif mt == "GPS_RAW_INT" and m.fix_type >= 3:
                    gps = m
            time.sleep(0.005)
    assert len(hr) > 150 and len(imu) == len(hr) and gps is not None, (len(hr), gps)
    t = np.array([m.time_usec for m in hr]) * 1e-6
    assert np.all(np.diff(t) > 0)
    rate = (len(t) - 1) / (t[-1] - t[0])
    new = sum(1 for m in hr if m.fields_updated & 0x1C0)
    print(f"HIGHRES_IMU {rate:.0f} Hz on the vehicle clock, new compass readings {new} of {len(hr)}")
    # the boot clock: HIGHRES_IMU's newest stamp within 0.1 s of ATTITUDE's when it arrives
    lag = [a - h for a, h in att if math.isfinite(h)]
    assert lag and max(abs(x) for x in lag) < 0.1, lag[:5]
    acc = np.array([s.accel_m_s2 for s in imu])
    gyro = np.array([s.gyro_rad_s for s in imu])
    assert abs(np.median(np.linalg.norm(acc, axis=1)) - 9.81) < 0.3 and np.median(acc[:, 2]) < -9.0
    # rad/s as ATTITUDE's rates (the vehicle may be hovering after another test: not at rest)
    w_gyro, w_att = np.median(np.linalg.norm(gyro, axis=1)), np.median(np.linalg.norm(att_rates, axis=1))
    assert abs(w_gyro - w_att) < 0.05 + 0.3 * w_att, (w_gyro, w_att)
    assert 0 < len(mag) == new < len(hr)  # a repeated reading is no sample
    pairs = [(r, qq) for r, qq in mag if qq is not None]
    assert pairs
    f_ned = np.array([qrotate_body_to_ned(qq, s.field_body) for s, qq in pairs])
    incl = np.degrees(np.arctan2(f_ned[:, 2], np.hypot(f_ned[:, 0], f_ned[:, 1])))
    wmm = wmm_field(gps.lat * 1e-7, gps.lon * 1e-7, gps.alt * 1e-3, decimal_year(time.time()))
    print(f"field {np.median(np.linalg.norm(f_ned, axis=1)):.3f} G, inclination {np.median(incl):.1f} deg; "
          f"WMM there {wmm.intensity_gauss:.3f} G, {wmm.inclination_deg:.1f} deg")
    assert abs(np.median(incl) - wmm.inclination_deg) < 5.0
    assert abs(np.median(np.linalg.norm(f_ned, axis=1)) / wmm.intensity_gauss - 1.0) < 0.15
