"""One controller per vehicle: a second party overriding the channels we drive is seen in the
vehicle's RC_CHANNELS and releases control (unit rules, then a real second sender)."""
from __future__ import annotations

import asyncio
import math
import threading
import time

import pytest

from sitl_ctl.runtime.failsafe import ForeignOverrideWatch


def _rc(r, p, t, y):
    return (r, p, t, y) + (1500,) * 14


def test_a_sender_there_before_us_is_caught_after_the_grace_reports():
    w = ForeignOverrideWatch(grace_reports=4)
    w.sent([1510, 1490, 0, 1500, 0, 0, 0, 0])
    said = [w.seen(_rc(1900, 1490, 1500, 1500)) for _ in range(7)]
    assert said[:6] == [None] * 6 and said[6] is not None  # 4 to arm, then 3 of the last 5


def test_quiet_until_our_values_show_then_three_strikes():
    w = ForeignOverrideWatch()
    assert w.seen(_rc(1500, 1500, 1500, 1500)) is None  # nothing sent yet
    w.sent([1510, 1490, 0, 1500, 0, 0, 0, 0])  # ch3 released: not watched
    assert w.channels == (1, 2, 4)
    assert w.seen(_rc(1500, 1500, 1200, 1500)) is None  # the pilot's sticks before ours apply: not armed
    assert w.seen(_rc(1510, 1490, 1200, 1500)) is None  # ours: armed
    for _ in range(2):
        assert w.seen(_rc(1995, 1490, 1200, 1500)) is None
    why = w.seen(_rc(1995, 1490, 1200, 1500))
    assert why is not None and "RC1" in why and "1995" in why and "1510-1510" in why


def test_a_single_odd_report_is_forgiven_and_recent_commands_count():
    w = ForeignOverrideWatch()
    for v in range(1500, 1530):
        w.sent([v, 1500, 0, 1500, 0, 0, 0, 0])
        assert w.seen(_rc(v - 3, 1500, 1500, 1500)) is None  # a report a few ticks behind ours
    assert w.seen(_rc(1700, 1500, 1500, 1500)) is None
    for _ in range(4):
        assert w.seen(_rc(1529, 1500, 1500, 1500)) is None  # ours again: the odd one ages out
    assert w.seen(_rc(1700, 1500, 1500, 1500)) is None


def test_a_release_by_another_gcs_is_named_as_one():
    """Back at the value RC1 read before our first command (a GCS sending 0, release, on it,
    as MAVProxy's rc module does on every channel it was not given): the reason says so. A
    foreign value of its own does not get that hint."""
    w = ForeignOverrideWatch()
    assert w.seen(_rc(1500, 1500, 1000, 1500)) is None  # before engage: the radio's values
    w.sent([1460, 1490, 0, 1500, 0, 0, 0, 0])
    assert w.seen(_rc(1460, 1490, 1000, 1500)) is None  # ours: armed
    said = [w.seen(_rc(1500, 1490, 1000, 1500)) for _ in range(3)]
    assert said[:2] == [None, None] and "RC1" in said[2] and "before our first command" in said[2]
    assert "rc all -1" in said[2]
    w = ForeignOverrideWatch()
    w.seen(_rc(1500, 1500, 1000, 1500))
    w.sent([1460, 1490, 0, 1500, 0, 0, 0, 0])
    w.seen(_rc(1460, 1490, 1000, 1500))
    said = [w.seen(_rc(1900, 1490, 1000, 1500)) for _ in range(3)]
    assert "RC1" in said[2] and "before our first command" not in said[2]


def test_two_senders_taking_turns_in_the_reports_are_caught():
    w = ForeignOverrideWatch()
    w.sent([1510, 1490, 0, 1500, 0, 0, 0, 0])
    assert w.seen(_rc(1510, 1490, 1500, 1500)) is None  # armed
    said = [w.seen(_rc(1900 if k % 2 == 0 else 1510, 1490, 1500, 1500)) for k in range(6)]
    assert said[:4] == [None] * 4 and said[4] is not None and "RC1" in said[4]


def _fly_beside(veh, intruder, stop: threading.Event, tmp_path, output: str, **opts):
    """A 15 s two-step hover session on ``veh`` (wall clock) while ``intruder`` runs in a
    thread; the intruder is told to stop and the vehicle stopped on every way out.

    The tracking-error bound is set out of the way: an intruder there before the engage has
    pushed the vehicle for a while, and the watch then waits out its grace reports first, so
    with the default 5 m the tracking error could end the session before the watch does
    (the race seen here in about 1 run of 6). These tests are about the watch."""
    from sitl_ctl.runtime.pipeline import PipelineConfig
    from sitl_ctl.runtime.session import Session, SessionOptions

    opts.setdefault("max_error_m", 100.0)

    th = threading.Thread(target=intruder, daemon=True)
    th.start()
    try:
        cfg = PipelineConfig(controller="two-step", trajectory="hover", time_base="wall", output=output)
        opts = SessionOptions(url=veh.url, pipeline=cfg, log_dir=tmp_path / "log", engage_now=True, set_mode=True,
                              duration_s=15.0, stream_check_s=0.5, **opts)
        return asyncio.run(Session(opts).run())
    finally:
        stop.set()
        th.join(5)
        veh.stop()


@pytest.mark.integration
def test_a_second_sender_on_our_channels_ends_the_session(tmp_path):
    from sitl_ctl.link.connection import mavlink, open_link
    from sitl_ctl.runtime.session import EndReason
    from sitl_ctl.sim.vehicle import EmbeddedVehicle, VehicleConfig

    veh = EmbeddedVehicle(VehicleConfig(listen="tcpin:127.0.0.1:0", start_mode="ALT_HOLD"), mode="thread").start()
    stop = threading.Event()

    def intruder():  # another companion with the GCS system id, pushing roll right (before or
        time.sleep(3.0)  # after we engage, whichever comes first on this machine)
        with open_link(veh.url, source_system=255, source_component=191) as link:
            while not stop.is_set():
                link.send(mavlink.MAVLink_rc_channels_override_message(1, 1, 1900, 0, 0, 0, 0, 0, 0, 0))
                # 1 kHz: at 200 Hz its value showed in only 1 report of 4-5 in some runs, too
                # few for the watch's 3 of 5, while it still pushed the vehicle away: the
                # tracking-error bound ends such a session (_fly_beside sets it out of the way)
                time.sleep(0.001)

    res = _fly_beside(veh, intruder, stop, tmp_path, "angles")
    assert res.end_reason == EndReason.FOREIGN_CONTROL.value, res.detail
    assert "another party overrides RC1" in res.detail and "1900 us" in res.detail


@pytest.mark.integration
def test_a_second_sender_on_the_motor_channels_ends_a_motors_session(tmp_path):
    """motors: outputs 1..4 follow RC 9..12, which carry our override; another sender's
    value on RC 9 shows in RC_CHANNELS; the session releases and the SERVOn functions are
    restored."""
    from sitl_ctl.link.connection import mavlink, open_link
    from sitl_ctl.runtime.session import EndReason
    from sitl_ctl.sim.vehicle import EmbeddedVehicle, VehicleConfig

    veh = EmbeddedVehicle(VehicleConfig(listen="tcpin:127.0.0.1:0", start_mode="ALT_HOLD"), mode="thread").start()
    sim = veh.server.sim
    stop = threading.Event()

    def intruder():
        time.sleep(3.0)
        with open_link(veh.url, source_system=255, source_component=191) as link:
            while not stop.is_set():
                link.send(mavlink.MAVLink_rc_channels_override_message(1, 1, *([65535] * 8), 1234,
                                                                        *([65535] * 9)))  # RC 9 only
                time.sleep(0.005)

    res = _fly_beside(veh, intruder, stop, tmp_path, "motors", motors_handover=True)
    assert res.end_reason == EndReason.FOREIGN_CONTROL.value, res.detail
    assert "another party overrides RC9" in res.detail and "1234 us" in res.detail
    assert [int(sim.params[f"SERVO{i}_FUNCTION"][0]) for i in range(1, 5)] == [33, 34, 35, 36]


def _vehicle_with_overrides_that_never_time_out(**kw):
    """The embedded vehicle on the wall clock with RC_OVERRIDE_TIME = -1: an override stays
    until it is released, so only our release can hand the sticks back."""
    from sitl_ctl.link.connection import open_link
    from sitl_ctl.link.params import ParamClient
    from sitl_ctl.sim.vehicle import EmbeddedVehicle, VehicleConfig

    veh = EmbeddedVehicle(VehicleConfig(listen="tcpin:127.0.0.1:0", start_mode="ALT_HOLD", **kw), mode="thread").start()
    with open_link(veh.url, source_system=254) as link:
        link.wait_heartbeat(10.0)
        assert ParamClient(link).set("RC_OVERRIDE_TIME", -1.0) == -1.0
    return veh


@pytest.mark.integration
@pytest.mark.slow
def test_a_blocked_event_loop_is_released_by_the_watchdog(tmp_path):
    """A callback that blocks the event loop (time.sleep in the tick hook): the watchdog
    thread sends the release; the vehicle's RC_CHANNELS go back to the pilot's radio while
    the loop is still blocked, and the session then ends as stalled with both logs readable."""
    from sitl_ctl import runlog
    from sitl_ctl.runtime.pipeline import PipelineConfig
    from sitl_ctl.runtime.session import EndReason, Session, SessionOptions

    veh = _vehicle_with_overrides_that_never_time_out()
    sim = veh.server.sim
    seen: dict = {}

    def block(sess, res):
        if seen or res.row["t_s"] - sess.pipeline.t_engage_s < 1.0:
            return
        seen["ours_before"] = [sim.override_active(c) for c in (1, 2, 4)]
        give_up = time.monotonic() + 10.0  # a bound for a broken watchdog, not a timing goal
        while not (released := all(sim.rc[c - 1] == sim.rc_radio[c - 1] and not sim.override_active(c)
                                   for c in (1, 2, 4))) and time.monotonic() < give_up:
            time.sleep(0.01)  # the event loop is stuck here, as in a blocking call
        seen["released_while_blocked"] = released
        seen["watchdog_fired"] = sess._watchdog.fired

    try:
        cfg = PipelineConfig(controller="two-step", trajectory="hover", time_base="wall")
        opts = SessionOptions(url=veh.url, pipeline=cfg, log_dir=tmp_path / "log", engage_now=True, set_mode=True,
                              duration_s=15.0, stream_check_s=0.5, tick_hook=block)
        res = asyncio.run(Session(opts).run())
    finally:
        veh.stop()
    assert seen["ours_before"] == [True, True, True] and seen["released_while_blocked"] and seen["watchdog_fired"]
    assert res.end_reason == EndReason.STALLED.value and "watchdog thread released control" in res.detail, res.detail
    assert res.loop["watchdog"]["fired"] and res.loop["watchdog"]["releases"] >= 1
    arrays, meta = runlog.load(res.controller_log)
    assert meta["end_reason"] == "stalled" and len(arrays["t_s"]) == res.ticks > 0
    from pymavlink import mavutil

    mlog = mavutil.mavlink_connection(res.tlog)
    releases = 0
    while (m := mlog.recv_match(type="RC_CHANNELS_OVERRIDE")) is not None:
        releases += [m.chan1_raw, m.chan2_raw, m.chan4_raw] == [0, 0, 0]
    assert releases >= res.loop["watchdog"]["releases"]  # the watchdog's sends are in the tlog too


def _target(thrust, mask=0):
    from sitl_ctl.link.connection import mavlink

    return mavlink.MAVLink_set_attitude_target_message(0, 1, 1, mask, [1, 0, 0, 0], 0.0, 0.0, 0.0, thrust)


def _report(thrust):
    from sitl_ctl.link.connection import mavlink

    return mavlink.MAVLink_attitude_target_message(0, 0, [1, 0, 0, 0], 0.0, 0.0, 0.0, thrust)


def test_attitude_targets_we_did_not_send_are_caught():
    from sitl_ctl.runtime.failsafe import ForeignTargetWatch

    w = ForeignTargetWatch()
    assert w.seen_message(_report(0.9)) is None  # nothing sent yet
    w.sent_message(_target(0.0, mask=64))  # thrust ignored: nothing to compare
    assert w.seen_message(_report(0.9)) is None
    for k in range(10):
        w.sent_message(_target(0.40 + 0.001 * k))
        assert w.seen_message(_report(0.40 + 0.001 * max(k - 2, 0))) is None  # a few ticks behind: ours
    assert [w.seen_message(_report(0.9)) for _ in range(2)] == [None, None]
    why = w.seen_message(_report(0.9))
    assert why is not None and "thrust 0.9000" in why and "0.4000-0.4090" in why


def _rates_report(r, p, y):
    from sitl_ctl.link.connection import mavlink

    return mavlink.MAVLink_attitude_target_message(0, 0, [1, 0, 0, 0], r, p, y, 0.7)


def test_px4_body_rates_we_did_not_send_are_caught():
    """PX4's ATTITUDE_TARGET echoes the body rates it was sent (its thrust is not ours)."""
    from sitl_ctl.link.connection import mavlink
    from sitl_ctl.runtime.failsafe import ForeignTargetWatch, foreign_control_watch

    w = foreign_control_watch("rates", "px4")
    assert isinstance(w, ForeignTargetWatch) and w.fields == ForeignTargetWatch.BODY_RATES

    def ours(k):
        return mavlink.MAVLink_set_attitude_target_message(0, 1, 1, 128, [1, 0, 0, 0], 0.01 * k, -0.02, 0.0, 0.4)

    level = mavlink.MAVLink_set_attitude_target_message(0, 1, 1, 7, [1, 0, 0, 0], 0.0, 0.0, 0.0, 0.5)
    w.sent_message(level)  # rates ignored (the level hold before engage): nothing to compare
    assert w.seen_message(_rates_report(0.3, 0.3, 0.3)) is None
    for k in range(10):
        w.sent_message(ours(k))
        assert w.seen_message(_rates_report(0.01 * max(k - 2, 0), -0.02, 0.0)) is None  # ours, behind
    said = [w.seen_message(_rates_report(0.0, 0.0, 0.5)) for _ in range(3)]
    assert said[:2] == [None, None] and said[2] is not None
    assert "body rates (0.000, 0.000, 0.500) rad/s" in said[2] and "(0.090, -0.020, 0.000)" in said[2]


def test_every_output_that_the_vehicle_echoes_is_watched():
    from sitl_ctl.runtime.failsafe import ForeignOverrideWatch, ForeignTargetWatch, foreign_control_watch

    assert isinstance(foreign_control_watch("angles", "ardupilot"), ForeignOverrideWatch)
    assert isinstance(foreign_control_watch("motors", "ardupilot"), ForeignOverrideWatch)  # RC 9..12
    assert foreign_control_watch("rates", "ardupilot").fields == ForeignTargetWatch.THRUST
    assert foreign_control_watch("rates", "px4").fields == ForeignTargetWatch.BODY_RATES


def test_a_heartbeat_with_our_identity_is_foreign():
    from sitl_ctl.link.connection import mavlink
    from sitl_ctl.runtime.failsafe import same_identity

    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=191)
    hb = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID,
                                           0, 0, 4, 3)
    m = mav.parse_char(hb.pack(mav))
    assert same_identity(m, 255, 191) is not None and "system 255 component 191" in same_identity(m, 255, 191)
    assert same_identity(m, 255, 190) is None and same_identity(m, 1, 191) is None


@pytest.mark.integration
@pytest.mark.slow
def test_a_second_sender_of_attitude_targets_ends_a_rates_session(tmp_path):
    """rates: another process sending SET_ATTITUDE_TARGET (thrust 0.9) to the same vehicle
    shows in its ATTITUDE_TARGET report; the session releases with the reason."""
    from sitl_ctl.link.connection import mavlink, open_link
    from sitl_ctl.link.params import ParamClient
    from sitl_ctl.runtime.session import EndReason
    from sitl_ctl.sim.vehicle import EmbeddedVehicle, VehicleConfig

    veh = EmbeddedVehicle(VehicleConfig(listen="tcpin:127.0.0.1:0", start_mode="GUIDED_NOGPS"), mode="thread").start()
    with open_link(veh.url, source_system=254) as link:
        link.wait_heartbeat(10.0)
        assert ParamClient(link).set("GUID_OPTIONS", 8.0) == 8.0
    stop = threading.Event()

    def intruder():  # another companion computer, before or after we engage
        time.sleep(3.0)
        with open_link(veh.url, source_system=254, source_component=191) as link:
            while not stop.is_set():
                link.send(_target(0.9, mask=7))  # body rates ignored: level, thrust 0.9
                time.sleep(0.005)

    res = _fly_beside(veh, intruder, stop, tmp_path, "rates")
    assert res.preflight["watch_streams"] == {"ATTITUDE_TARGET": True}
    assert res.end_reason == EndReason.FOREIGN_CONTROL.value, res.detail
    assert "another party sends attitude targets" in res.detail and "thrust 0.9000" in res.detail


def test_the_watchdog_fires_only_armed_and_only_while_the_loop_is_stuck():
    from sitl_ctl.runtime.failsafe import LoopWatchdog

    async def main(arm: bool):
        calls = []
        w = LoopWatchdog(0.15, lambda: calls.append(time.monotonic()), period_s=0.02).start(asyncio.get_running_loop())
        await asyncio.sleep(0.2)  # the loop runs: pets keep it quiet
        quiet = list(calls)
        if arm:
            w.arm()
        time.sleep(0.6)  # the loop is stuck
        during = list(calls)
        await asyncio.sleep(0.2)
        w.stop()
        return quiet, during, w

    quiet, during, w = asyncio.run(main(arm=True))
    assert quiet == [] and len(during) >= 1 and w.fired and w.stuck_s > 0.15
    quiet, during, w = asyncio.run(main(arm=False))
    assert quiet == during == [] and not w.fired


def test_tilt_beyond_the_limit_trips_and_non_finite_attitude_too():
    from sitl_ctl.frames import euler_to_q
    from sitl_ctl.runtime.ending import EndReason
    from sitl_ctl.runtime.failsafe import FailsafeLimits, Failsafes

    checks = Failsafes(FailsafeLimits(max_tilt_deg=60.0), ())
    assert checks.result(0.1, 0.0, euler_to_q(0.0, math.radians(59.0), 1.0)) is None
    assert checks.result(0.1, 0.0, euler_to_q(math.radians(40.0), math.radians(40.0), 0.0)) is None  # 54.1 deg
    reason, detail = checks.result(0.1, 0.0, euler_to_q(math.radians(-61.0), 0.0, -2.0))
    assert reason is EndReason.TILT and "61.0 deg > 60 deg" in detail
    assert checks.result(0.1, 0.0, [math.nan, math.nan, 0.0, 0.0])[0] is EndReason.TILT
    assert checks.result(0.1, 0.0, None) is None  # no attitude: the tilt check is not made


def test_a_session_tilting_beyond_max_tilt_ends_as_a_failsafe(tmp_path):
    """A 5 m circle at 3 m/s needs ~10 deg of tilt (v^2/r = 1.8 m/s^2): with --max-tilt 5 the
    session ends `tilt` (exit status of a failsafe) and releases, in lockstep on the embedded vehicle."""
    from sitl_ctl.runtime.ending import EXIT_CODES, EXIT_FAILSAFE, EndReason
    from sitl_ctl.runtime.fly import run_fly

    d = run_fly(duration_s=4.0, trajectory="circle", trajectory_kw={"radius_m": 5.0, "omega_rad_s": 0.6},
                max_tilt_deg=5.0, log_dir=tmp_path / "fly")
    assert d["end_reason"] == "tilt" and "deg > 5 deg" in d["end_detail"], d["end_detail"]
    assert EXIT_CODES[EndReason(d["end_reason"])] == EXIT_FAILSAFE
    assert d["max_tilt_deg"] > 5.0
