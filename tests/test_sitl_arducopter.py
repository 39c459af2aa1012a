"""``sitl-ctl fly --output angles`` against the real ArduCopter SITL, in ALT_HOLD.

The vehicle, its EKF, its attitude loops and its override rules are ArduPilot's own
(tests/sitl_arducopter.py starts it from SITL_CTL_ARDUCOPTER; without it these skip). The
command runs as a user runs it, in a subprocess, on SERIAL1; a pilot/GCS on SERIAL0 holds
the throttle and watches the vehicle. What is checked is what the vehicle reports:

- hover and a circle are tracked within a bound on the RMSE the command prints, and the
  circle on our complementary filter (``--estimator ecf``) within 3x the autopilot
  estimate's RMSE;
- every exit (Ctrl-C, SIGTERM, the vehicle's heartbeat lost, a tracking error, the engage
  switch low) leaves the vehicle in ALT_HOLD, armed, holding its altitude, with our RC1/2/4
  overrides released: RC_CHANNELS back at the radio's 1500 us *before* the command exited,
  so by our release, not by ArduPilot's RC_OVERRIDE_TIME (3 s) timeout;
- ``--takeoff`` / ``--land`` take the vehicle from the ground and back with the autopilot's
  own GUIDED takeoff and LAND, and a vehicle that will not arm is refused with its words.
"""
from __future__ import annotations

import json
import signal
import subprocess
import time

import pytest

from sitl_arducopter import fly_cmd, fly_env

pytestmark = [pytest.mark.sitl, pytest.mark.integration]

ALT_HOLD = 2
RADIO_US = 1500  # SITL's simulated radio with the sticks centred (channels 1, 2, 4)
# These run beside other work on a small machine: a 0.2 s stall of our own loop there is the
# machine's load, not the vehicle's, and would end a flight as 'stalled'; 0.5 s is still far
# inside RC_OVERRIDE_TIME. The frozen-vehicle test sets its own.
STALE = ("--stale", "0.5")


@pytest.fixture(autouse=True)
def _bounded_wall_time():
    from _wall_limit import wall_limit

    with wall_limit(150):
        yield


def _fly(field, name, *args, signal_after_s=None, sig=None, pause_sitl_s=None, timeout_s=90.0):
    """Run ``sitl-ctl fly`` against the field's SITL; returns (summary dict, exit code,
    stdout, monotonic time the process had exited by)."""
    out = field.log_dir / name
    out.mkdir(parents=True, exist_ok=True)
    js = out / "fly.json"
    cmd = fly_cmd(field.ctl_url, "--log-dir", str(out / "log"), "--json", str(js),
                  *(STALE if "--stale" not in args else ()), *args)
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=fly_env())
    try:
        if signal_after_s is not None or pause_sitl_s is not None:
            _wait_engaged(field, p, timeout_s=40.0)
            time.sleep(signal_after_s or 0.0)
            if sig is not None:
                p.send_signal(sig)
            if pause_sitl_s is not None:
                field.sitl.pause()
                try:
                    time.sleep(pause_sitl_s)
                finally:
                    field.sitl.resume()
        stdout, stderr = p.communicate(timeout=timeout_s)
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
    t_exit = time.monotonic()
    (out / "stdout.txt").write_text(stdout)
    (out / "stderr.txt").write_text(stderr)
    d = json.loads(js.read_text()) if js.exists() else {}
    return d, p.returncode, stdout + stderr, t_exit


def _wait_engaged(field, p, timeout_s):
    """Until the vehicle shows our override on roll or pitch (the session is in control)."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if p.poll() is not None:
            raise AssertionError(f"fly exited ({p.returncode}) before it engaged: {p.stderr.read()}")
        rc = field.pilot.now()["rc"]
        if rc is not None and (rc[0] != RADIO_US or rc[1] != RADIO_US):
            return
        time.sleep(0.05)
    raise AssertionError("the vehicle never showed our roll/pitch override")


def _assert_handed_back(field, t_exit, alt0_m, frozen_s=0.0):
    """On the vehicle: ALT_HOLD, armed, RC1/2/4 at the radio again before the command
    exited, within 1 s (plus the time the vehicle was frozen) of our last override seen, and
    the altitude held."""
    s = field.pilot.wait(_released, 3.0, "released on RC1/2/4")
    assert s["mode"] == ALT_HOLD and s["armed"], s
    rc = field.pilot.seen.rc
    ours = [t for t, ch in rc if ch[0] != RADIO_US or ch[1] != RADIO_US]
    assert ours, "our override was never seen on the vehicle"
    t_last = ours[-1]
    t_rel = next(t for t, ch in rc if t > t_last and ch[0] == ch[1] == ch[3] == RADIO_US)
    assert t_rel <= t_exit, "released only after the command exited: ArduPilot's timeout, not ours"
    assert t_rel - t_last < 1.0 + frozen_s, (t_rel - t_last)
    time.sleep(1.0)
    s = field.pilot.now()
    assert s["mode"] == ALT_HOLD and s["armed"] and abs(s["alt_m"] - alt0_m) < 1.5, (s, alt0_m)


def _released(s) -> bool:
    return s["rc"] is not None and s["rc"][0] == s["rc"][1] == s["rc"][3] == RADIO_US


def _hovering(field):
    """The shared vehicle as every test must leave it (a failed one cannot make the next fail)."""
    s = field.pilot.wait(lambda s: s["mode"] == ALT_HOLD and s["armed"] and s["alt_m"] > 2.0 and _released(s),
                         5.0, "hovering in ALT_HOLD, released")
    return s["alt_m"]


def test_hover_holds_position_and_hands_back(arducopter_hover):
    f = arducopter_hover
    alt0 = _hovering(f)
    d, code, out, t_exit = _fly(f, "hover", "--engage-now", "--trajectory", "hover", "--duration", "6")
    print(out)
    assert code == 0 and d["end_reason"] == "duration", out
    # (the loop's overruns are the machine's load, not the vehicle's: printed, not judged here)
    print("hover rmse", d["rmse_position_m"], "max", d["max_position_error_m"], "overruns", d["loop"]["overruns"])
    assert d["rmse_position_m"] < 0.1 and d["max_position_error_m"] < 0.2
    _assert_handed_back(f, t_exit, alt0)
    _assert_replays(next((f.log_dir / "hover" / "log").glob("*.tlog")))


def _assert_replays(tlog):
    """The real autopilot's tlog replayed: every command the flight sent, reproduced."""
    from sitl_ctl.replay.engine import replay_file

    r = replay_file(tlog)
    print("replay", r["recorded_commands"], "recorded commands,", r["commands_equal"], "equal; max diff",
          r["max_abs_command_diff"])
    assert r["recorded_commands"] > 500 and r["commands_equal"] == r["recorded_commands"], r.get("first_difference")


# bounds ~2.5 x what these printed here (circle 0.082 / 0.123 m, figure-8 0.025 / 0.048 m; a
# CI run on a loaded machine gave the figure-8 0.031 / 0.125 m: its max bound is 4 x)
@pytest.mark.parametrize("trajectory, duration, rmse_m, max_m",
                         [("circle:radius=5,speed=2", "18", 0.2, 0.3), ("figure8", "15", 0.06, 0.2)],
                         ids=["circle-5m-2ms", "figure8"])
def test_trajectory_is_tracked(arducopter_hover, trajectory, duration, rmse_m, max_m):
    """A 5 m circle at 2 m/s (15.7 s a lap) and the default figure-8 (1 m x 0.5 m, 0.5 rad/s),
    each after a 2 s spin-up: one lap and a bit."""
    f = arducopter_hover
    alt0 = _hovering(f)
    name = trajectory.split(":")[0]
    d, code, out, t_exit = _fly(f, name, "--engage-now", "--trajectory", trajectory, "--duration", duration)
    assert code == 0 and d["end_reason"] == "duration", out
    print(name, "rmse", d["rmse_position_m"], "max", d["max_position_error_m"], "tilt", d["max_tilt_deg"])
    assert d["rmse_position_m"] < rmse_m and d["max_position_error_m"] < max_m and not d["diverged"]
    _assert_handed_back(f, t_exit, alt0)


def test_circle_on_our_estimator_within_a_few_times_the_autopilots(arducopter_hover):
    """The same 5 m circle at 2 m/s on the autopilot's estimate and on our complementary
    filter (``--estimator ecf``: SCALED_IMU, the compass in it, GPS_RAW_INT). The goal is ecf
    within 2x the autopilot's RMSE (tools/sitl_ecf_circle.py measures it: ~1x as the
    flights print it, ~2x against the EKF3's position, docs/estimator-sitl.md); asserted
    loosely, 3x against the EKF3's position, because both flights share a loaded machine."""
    from sitl_ctl.replay.accuracy import tracking_against_autopilot

    f = arducopter_hover
    res = {}
    for est in ("autopilot", "ecf"):
        alt0 = _hovering(f)
        d, code, out, t_exit = _fly(f, f"circle-{est}", "--engage-now", "--estimator", est,
                                    "--trajectory", "circle:radius=5,speed=2", "--duration", "18")
        assert code == 0 and d["end_reason"] == "duration" and not d["diverged"], out
        res[est] = (d, tracking_against_autopilot(f.log_dir / f"circle-{est}" / "log"))
        print(est, "rmse", d["rmse_position_m"], "max tilt", d["max_tilt_deg"], "against the EKF3", res[est][1])
        _assert_handed_back(f, t_exit, alt0)
    (ap, ap_t), (ecf, ecf_t) = res["autopilot"], res["ecf"]
    assert ecf_t["rmse_m"] < 3.0 * max(ap_t["rmse_m"], 0.05) and ecf["rmse_position_m"] < 3.0 * max(ap["rmse_position_m"], 0.05)
    assert ecf_t["estimate_rms_m"] < 0.3  # our position against the EKF3's (the offset between origins removed)


@pytest.mark.parametrize("sig, reason", [(signal.SIGINT, "sigint"), (signal.SIGTERM, "sigterm")],
                         ids=["sigint", "sigterm"])
def test_signal_hands_back(arducopter_hover, sig, reason):
    """Ctrl-C (SIGINT) and SIGTERM to the ``fly`` process, 1.5 s into control."""
    f = arducopter_hover
    alt0 = _hovering(f)
    d, code, out, t_exit = _fly(f, reason, "--engage-now", "--trajectory", "circle", "--duration", "30",
                                signal_after_s=1.5, sig=sig)
    assert d["end_reason"] == reason, out
    assert d["releases_sent"] > 0 and 1.0 < d["duration_s"] < 10.0
    _assert_handed_back(f, t_exit, alt0)


def test_tracking_error_hands_back(arducopter_hover):
    """The default step (1 m north from 1 s to 3 s; tracked here with a lag under 0.1 m)
    flown with a 0.06 m error bound (hover stays within 0.03 m): it trips during the step."""
    f = arducopter_hover
    alt0 = _hovering(f)
    d, code, out, t_exit = _fly(f, "tracking", "--engage-now", "--trajectory", "step", "--duration", "20",
                                "--max-error", "0.06")
    assert d["end_reason"] == "tracking_error", out
    print("tracking error exit:", d["end_detail"], "after", d["duration_s"], "s")
    assert 1.0 < d["duration_s"] < 3.5  # during the step, not in the hover before it
    _assert_handed_back(f, t_exit, alt0)


def test_engage_switch_low_hands_back(arducopter_hover):
    """The pilot's engage switch (RC7, by an RC override from the GCS link: ArduPilot takes
    overrides from any link whose system id is MAV_GCS_SYSID) engages and disengages."""
    f = arducopter_hover
    alt0 = _hovering(f)
    f.pilot.engage_us = 2000
    try:
        out = f.log_dir / "switch"
        out.mkdir(exist_ok=True)
        p = subprocess.Popen(fly_cmd(f.ctl_url, *STALE, "--trajectory", "circle", "--duration", "30",
                                     "--log-dir", str(out / "log"), "--json", str(out / "fly.json")),
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=fly_env())
        try:
            _wait_engaged(f, p, 40.0)
            time.sleep(1.5)
            f.pilot.engage_us = 1000
            stdout, stderr = p.communicate(timeout=20)
        finally:
            if p.poll() is None:
                p.kill()
                p.communicate()
        t_exit = time.monotonic()
        d = json.loads((out / "fly.json").read_text())
        assert d["end_reason"] == "switch", stdout + stderr
        _assert_handed_back(f, t_exit, alt0)
    finally:
        f.pilot.engage_us = None


@pytest.mark.parametrize("stale, reason", [("0.5", "stale_stream"), ("3", "heartbeat_lost")])
def test_vehicle_silent_hands_back(arducopter_hover, stale, reason):
    """The vehicle freezes (SIGSTOP on the SITL process) 1.5 s into control, for 3 s. Its
    streams go stale after --stale (0.5 s here), before its heartbeat counts as lost (1 s past
    the next 1 Hz beat); with --stale 3 the heartbeat watchdog ends the session.
    Either way the session keeps releasing until the vehicle is heard again, so when the
    SITL runs again our release reaches it at once (a release sent into the frozen TCP link
    and then closed is dropped by SITL: the vehicle would fly our last sticks for
    RC_OVERRIDE_TIME), before the command exits."""
    f = arducopter_hover
    alt0 = _hovering(f)
    d, code, out, t_exit = _fly(f, reason, "--engage-now", "--trajectory", "circle", "--duration", "30",
                                "--stale", stale, signal_after_s=1.5, pause_sitl_s=3.0)
    assert d["end_reason"] == reason, out
    assert "until the vehicle was heard" in d["end_detail"], d["end_detail"]
    _assert_handed_back(f, t_exit, alt0, frozen_s=3.0)


def _modes_seen(pilot, since=0.0):
    modes = [m for t, m, _ in pilot.seen.hb if t >= since]
    return [m for i, m in enumerate(modes) if i == 0 or m != modes[i - 1]]


def test_takeoff_refused_interrupted_flown_and_landed(arducopter_ground):
    """``--takeoff`` on the ground, three times: with a battery below BATT_ARM_VOLT (the
    autopilot's reason is quoted, the vehicle stays disarmed); Ctrl-C while it waits in
    GUIDED for the pilot's throttle (``--land`` lands it); and flown: GUIDED takeoff to 3 m,
    the throttle centred, ALT_HOLD, engage, LAND, disarmed."""
    f = arducopter_ground
    f.pilot.set_param("BATT_ARM_VOLT", 20.0)  # SITL's battery is 12.6 V
    d, code, out, _ = _fly(f, "refused", "--takeoff", "3", "--land", "--engage-now", "--duration", "3")
    assert code == 3 and d["end_reason"] == "preflight_failed", out  # 3: did not start
    print("refusal:", d["end_detail"])
    assert "refused to arm" in d["end_detail"] and ("PreArm:" in d["end_detail"] or "Arm:" in d["end_detail"])
    assert "refused to arm" in out and not f.pilot.now()["armed"]

    f.pilot.set_param("BATT_ARM_VOLT", 0.0)
    t0 = time.monotonic()
    out_dir = f.log_dir / "interrupted"
    out_dir.mkdir(exist_ok=True)
    p = subprocess.Popen(fly_cmd(f.ctl_url, *STALE, "--takeoff", "3", "--land", "--engage-now", "--duration", "3",
                                 "--log-dir", str(out_dir / "log"), "--json", str(out_dir / "fly.json")),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=fly_env())
    try:
        f.pilot.wait(lambda s: s["armed"] and s["alt_m"] > 2.7, 40.0, "armed at 3 m")
        time.sleep(1.0)  # waiting in GUIDED for the throttle (the radio's is at idle)
        p.send_signal(signal.SIGINT)
        stdout, stderr = p.communicate(timeout=40)
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
    d = json.loads((out_dir / "fly.json").read_text())
    print("interrupted:", d["end_reason"], d["end_detail"], d["landing"])
    assert d["end_reason"] == "sigint" and d["ticks"] == 0 and d["landing"]["disarmed"], stdout + stderr
    assert _modes_seen(f.pilot, t0)[-2:] == [4, 9], _modes_seen(f.pilot, t0)  # GUIDED -> LAND
    f.pilot.wait(lambda s: not s["armed"] and s["alt_m"] < 0.5, 5.0, "on the ground, disarmed")

    t0 = time.monotonic()
    out_dir = f.log_dir / "takeoff"
    out_dir.mkdir(exist_ok=True)
    p = subprocess.Popen(fly_cmd(f.ctl_url, *STALE, "--takeoff", "3", "--land", "--engage-now", "--trajectory", "hover",
                                 "--duration", "4", "--log-dir", str(out_dir / "log"),
                                 "--json", str(out_dir / "fly.json")),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=fly_env())
    try:
        # the pilot's hand: idle throttle to arm, then mid once it climbs (ALT_HOLD holds there)
        f.pilot.wait(lambda s: s["armed"] and s["alt_m"] > 1.0, 40.0, "armed and climbing")
        f.pilot.throttle_us = 1500
        stdout, stderr = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
    d = json.loads((out_dir / "fly.json").read_text())
    print(stdout)
    assert p.returncode == 0 and d["end_reason"] == "duration", stdout + stderr
    to, ld = d["preflight"]["takeoff"], d["landing"]
    print("takeoff", to, "landing", ld)
    assert abs(to["held_at_m"] - 3.0) < 0.3 and ld["disarmed"]
    seq = _modes_seen(f.pilot, t0)
    assert seq[-3:] == [4, 2, 9], seq  # GUIDED -> ALT_HOLD -> LAND
    # this link's HEARTBEAT may come up to a second after the one fly saw the disarm on
    f.pilot.wait(lambda s: not s["armed"] and s["alt_m"] < 0.5, 3.0, "on the ground, disarmed")


GUIDED_NOGPS = 20


@pytest.mark.parametrize("altitude", ["hold", "auto"])
def test_rates_in_guided_nogps_hold_the_altitude_and_hand_back_in_alt_hold(arducopter_hover, altitude):
    """``rates``: SET_ATTITUDE_TARGET body rates and our own thrust in GUIDED_NOGPS
    (GUID_OPTIONS 8: thrust, not climb rate). With the pilot's throttle at mid, ``hold`` and
    ``auto`` must keep the altitude (mid stick through the throttle curve alone climbed
    ~1.7 m/s); at the end the vehicle is handed back in ALT_HOLD, seen on its heartbeat."""
    f = arducopter_hover
    alt0 = _hovering(f)
    f.pilot.set_param("GUID_OPTIONS", 8)
    try:
        d, code, out, t_exit = _fly(f, f"rates-{altitude}", "--output", "rates", "--altitude", altitude,
                                    "--set-mode", "--engage-now", "--trajectory", "hover", "--duration", "8")
        print(out)
        print("rates", altitude, "rmse", d.get("rmse_position_m"), "altitude rmse", d.get("rmse_altitude_m"),
              "max", d.get("max_altitude_error_m"))
        assert code == 0 and d["end_reason"] == "duration", out
        assert d["rmse_position_m"] < 0.5 and d["max_altitude_error_m"] < 1.0
        s = f.pilot.wait(lambda s: s["mode"] == ALT_HOLD, 3.0, "handed back in ALT_HOLD")
        assert s["armed"] and abs(s["alt_m"] - alt0) < 1.0, (s, alt0)
        assert "handed back in ALT_HOLD" in d["end_detail"]
    finally:
        f.pilot.set_param("GUID_OPTIONS", 0)
        f.pilot.set_mode("ALT_HOLD")


@pytest.mark.parametrize("altitude", ["hold", "auto"])
def test_motors_by_servo_passthrough_hover_and_hand_back(arducopter_hover, altitude):
    """``motors``: per-motor PWM by (G.7)-(G.10) on RC 9..12, which outputs 1..4 follow from
    engage (SERVO1..4_FUNCTION = RCIN9..12) to release, with the model of the SITL's quad X.
    Hovering with the pilot's throttle at mid, ``hold`` and ``auto`` must hold position and
    altitude; at the end SERVO1..4_FUNCTION are Motor1..4 again, RC 9..12 are the radio's
    again, and ArduCopter's mixer flies the vehicle on in ALT_HOLD (SERVO_OUTPUT_RAW at its
    hover, the altitude held)."""
    f = arducopter_hover
    alt0 = _hovering(f)
    assert tuple(int(f.pilot.read_param(f"SERVO{i}_FUNCTION")) for i in range(1, 5)) == MOTOR_FUNCTIONS
    radio_9_12 = f.pilot.now()["rc"][8:12]
    t0 = time.monotonic()
    d, code, out, t_exit = _fly(f, f"motors-{altitude}", "--output", "motors", "--altitude", altitude,
                                "--vehicle", "arducopter-sitl-x", "--i-confirm-props-off", "--engage-now",
                                "--trajectory", "hover", "--duration", "8")
    print(out)
    print("motors", altitude, "rmse", d.get("rmse_position_m"), "max", d.get("max_position_error_m"),
          "altitude rmse", d.get("rmse_altitude_m"), "max", d.get("max_altitude_error_m"))
    assert code == 0 and d["end_reason"] == "duration", out
    assert "SERVO1..4_FUNCTION restored" in d["end_detail"], d["end_detail"]
    # ours on the vehicle: RC 9..12 off the radio's values, and the outputs following them
    ours = [(t, ch[8:12]) for t, ch in f.pilot.seen.rc if t0 < t < t_exit and ch[8:12] != radio_9_12]
    assert len(ours) > 20, "our RC 9..12 override was never seen on the vehicle"
    t_mid, rc_mid = ours[len(ours) // 2]
    servo_mid = next(s for t, s in f.pilot.seen.servo if t >= t_mid)
    assert all(abs(a - b) <= 30 for a, b in zip(servo_mid, rc_mid)), (servo_mid, rc_mid)  # 0.1 s apart at most
    assert d["rmse_position_m"] < 0.5 and d["max_altitude_error_m"] < 1.0
    # handed back: the mixer's outputs, the radio's RC 9..12, ALT_HOLD, armed, holding
    assert tuple(int(f.pilot.read_param(f"SERVO{i}_FUNCTION")) for i in range(1, 5)) == MOTOR_FUNCTIONS
    s = f.pilot.wait(lambda s: s["rc"][8:12] == radio_9_12, 3.0, "RC 9..12 back at the radio's")
    time.sleep(2.0)
    s = f.pilot.now()
    assert s["mode"] == ALT_HOLD and s["armed"] and abs(s["alt_m"] - alt0) < 1.0, (s, alt0)
    assert all(1450 <= p <= 1750 for p in s["servo"]), s["servo"]  # ArduCopter's hover, ~1590 us


# Last: the motors tests above, engaged right after a circle with the vehicle still moving,
# lost their pitch or roll loop (bang-bang PWM, ended by the tilt failsafe); motors now waits
# for the vehicle to be at rest (docs/motors-engage.md).
def test_four_step_in_rates_keeps_its_heading_and_tracks_a_circle(arducopter_hover):
    """Four-step in ``rates`` with fly's default preset for it (4step-rates): a hover, then
    the 5 m circle at 2 m/s. With 4step-sampled's yaw gain (K3 yaw 20) the heading
    oscillated against ArduCopter's slower yaw rate loop and grew until the vehicle flipped
    (a tracking-error exit at 116 deg tilt within 20 s). Checked: both flights end by
    duration, upright, the heading held, the circle tracked loosely."""
    import numpy as np

    from sitl_ctl.runlog import load

    f = arducopter_hover
    alt0 = _hovering(f)
    f.pilot.set_param("GUID_OPTIONS", 8)
    try:
        for name, traj, dur, rmse_max in (("4step-rates-hover", "hover", "8", 0.3),
                                          ("4step-rates-circle", "circle:radius=5,speed=2", "20", 0.5)):
            d, code, out, _ = _fly(f, name, "--output", "rates", "--altitude", "hold", "--controller", "four-step",
                                   "--set-mode", "--engage-now", "--trajectory", traj, "--duration", dur)
            print(out)
            print(name, "rmse", d.get("rmse_position_m"), "max", d.get("max_position_error_m"),
                  "max tilt", d.get("max_tilt_deg"))
            assert code == 0 and d["end_reason"] == "duration", out
            assert d["gains"] == "4step-rates"
            assert d["rmse_position_m"] < rmse_max and d["max_tilt_deg"] < 30.0, d
            arrays, _ = load(f.log_dir / name / "log" / "controller.npz")
            yaw = np.unwrap(arrays["euler_rad"][:, 2])
            assert np.degrees(np.ptp(yaw)) < 10.0, f"heading swung {np.degrees(np.ptp(yaw)):.1f} deg"
            s = f.pilot.wait(lambda s: s["mode"] == ALT_HOLD, 3.0, "handed back in ALT_HOLD")
            assert s["armed"] and abs(s["alt_m"] - alt0) < 1.5, (s, alt0)
            f.pilot.set_mode("ALT_HOLD")
            _hovering(f)
    finally:
        f.pilot.set_param("GUID_OPTIONS", 0)
        f.pilot.set_mode("ALT_HOLD")


MOTOR_FUNCTIONS = (33, 34, 35, 36)  # SERVO1..4_FUNCTION = Motor1..4, ArduCopter's own mixer
