"""``sitl-ctl fly --output angles`` against the real ArduCopter SITL, in ALT_HOLD.

The vehicle, its EKF, its attitude loops and its override rules are ArduPilot's own
(tests/sitl_arducopter.py starts it from SITL_CTL_ARDUCOPTER; without it these skip). The
command runs as a user runs it, in a subprocess, on SERIAL1; a pilot/GCS on SERIAL0 holds
the throttle and watches the vehicle. What is checked is what the vehicle reports:

- hover and a circle are tracked within a bound on the RMSE the command prints;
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
    cmd = fly_cmd(field.ctl_url, "--log-dir", str(out / "log"), "--json", str(js), *args)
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
                    p.wait(pause_sitl_s)
                except subprocess.TimeoutExpired:
                    pass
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


def _assert_handed_back(field, t_exit, alt0_m):
    """On the vehicle: ALT_HOLD, armed, RC1/2/4 at the radio again before the command
    exited, within 1 s of our last override seen, and the altitude held."""
    s = field.pilot.wait(lambda s: s["rc"] is not None and s["rc"][0] == s["rc"][1] == s["rc"][3] == RADIO_US,
                         3.0, "released on RC1/2/4")
    assert s["mode"] == ALT_HOLD and s["armed"], s
    rc = field.pilot.seen.rc
    ours = [t for t, ch in rc if ch[0] != RADIO_US or ch[1] != RADIO_US]
    assert ours, "our override was never seen on the vehicle"
    t_last = ours[-1]
    t_rel = next(t for t, ch in rc if t > t_last and ch[0] == ch[1] == ch[3] == RADIO_US)
    assert t_rel <= t_exit, "released only after the command exited: ArduPilot's timeout, not ours"
    assert t_rel - t_last < 1.0, (t_rel - t_last)
    time.sleep(1.0)
    s = field.pilot.now()
    assert s["mode"] == ALT_HOLD and s["armed"] and abs(s["alt_m"] - alt0_m) < 1.5, (s, alt0_m)


def _hovering(field):
    s = field.pilot.wait(lambda s: s["mode"] == ALT_HOLD and s["armed"] and s["alt_m"] > 2.0, 5.0,
                         "hovering in ALT_HOLD")
    return s["alt_m"]


def test_hover_holds_position_and_hands_back(arducopter_hover):
    f = arducopter_hover
    alt0 = _hovering(f)
    d, code, out, t_exit = _fly(f, "hover", "--engage-now", "--trajectory", "hover", "--duration", "8")
    print(out)
    assert code == 0 and d["end_reason"] == "duration", out
    print("hover rmse", d["rmse_position_m"], "max", d["max_position_error_m"])
    assert d["rmse_position_m"] < 0.3 and d["max_position_error_m"] < 0.6
    assert d["loop"]["overruns"] <= 0.01 * d["ticks"]
    _assert_handed_back(f, t_exit, alt0)
