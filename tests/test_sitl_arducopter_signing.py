"""MAVLink 2 signing against the real ArduCopter SITL (tests/sitl_arducopter.py starts it from
SITL_CTL_ARDUCOPTER; without it this skips).

``sitl-ctl fly --signing-passphrase ... --signing-setup`` provisions the key on the disarmed
vehicle over SERIAL1 with SETUP_SIGNING, as MAVProxy's ``signing setup`` does, then takes
off, flies and lands signed. Then ArduPilot's own rules are seen at work: on SERIAL1 an
unsigned GCS is no longer answered while a signed one is, and the pilot on SERIAL0 (channel 0,
exempt, as USB on a board) still flies unsigned. ArduPilot routes that pilot's unsigned
HEARTBEAT on to SERIAL1 as it came: the signed session drops it (counted as unsigned).
"""
from __future__ import annotations

import json
import subprocess
import time

import pytest

from sitl_arducopter import fly_cmd, fly_env

pytestmark = [pytest.mark.sitl, pytest.mark.integration]

PASSPHRASE = "sitl-ctl signing test"


@pytest.fixture(autouse=True)
def _bounded_wall_time():
    from _wall_limit import wall_limit

    with wall_limit(150):
        yield


def test_provision_fly_signed_and_arducopter_enforces_it(arducopter_ground):
    from sitl_ctl.link.connection import mavlink as M
    from sitl_ctl.link.connection import open_link
    from sitl_ctl.link.signing import Signing, passphrase_to_key

    f = arducopter_ground
    out_dir = f.log_dir / "signed"
    out_dir.mkdir(exist_ok=True)
    p = subprocess.Popen(fly_cmd(f.ctl_url, "--stale", "0.5", "--signing-passphrase", PASSPHRASE, "--signing-setup",
                                 "--takeoff", "3", "--land", "--engage-now", "--trajectory", "hover",
                                 "--duration", "4", "--log-dir", str(out_dir / "log"),
                                 "--json", str(out_dir / "fly.json")),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=fly_env())
    try:
        f.pilot.wait(lambda s: s["armed"] and s["alt_m"] > 1.0, 60.0, "armed and climbing")
        f.pilot.throttle_us = 1500  # mid: ALT_HOLD holds the altitude (SERIAL0: unsigned is still taken)
        stdout, stderr = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
    (out_dir / "stdout.txt").write_text(stdout + stderr)
    d = json.loads((out_dir / "fly.json").read_text())
    print(stdout)
    assert p.returncode == 0 and d["end_reason"] == "duration", stdout + stderr
    assert "SETUP_SIGNING" in stderr and "the vehicle signs with key" in stderr, stderr
    lk = d["link"]
    key = passphrase_to_key(PASSPHRASE)
    assert lk["signing"]["key_id"] == Signing(key).fingerprint
    # every frame the session believed carried ArduPilot's signature made with our key; the
    # only frames dropped are the pilot's HEARTBEATs, which ArduPilot routes from SERIAL0 to
    # SERIAL1 as they came: unsigned
    assert lk["rx_signed"] == lk["rx_messages"] > 500, lk
    assert set(lk["rejected"]) <= {"unsigned"} and set(lk["rejected_by_type"]) <= {"HEARTBEAT"}, lk
    assert all(r["system_id"] == 255 for r in lk["rejected_first"]), lk["rejected_first"]
    assert lk["locked_on"]["system_id"] == 1 and lk["locked_on"]["component_id"] == 1
    assert d["landing"]["disarmed"], d["landing"]

    # ArduPilot now refuses what is not signed on SERIAL1, and answers what is
    read = M.MAVLink_param_request_read_message(1, 1, b"ANGLE_MAX", -1)
    with open_link(f.ctl_url) as plain:
        plain.wait_heartbeat(5.0)
        for _ in range(3):
            plain.send(read)
            assert plain.wait_for(lambda m: m.get_type() == "PARAM_VALUE", 0.5) is None
    with open_link(f.ctl_url, signing=Signing(key)) as signed:
        signed.wait_heartbeat(5.0)
        time.sleep(0.2)  # our clock has caught up with the vehicle's (it starts a minute ahead)
        pv = None
        for _ in range(3):
            signed.send(read)
            pv = signed.wait_for(lambda m: m.get_type() == "PARAM_VALUE", 1.0)
            if pv is not None:
                break
        assert pv is not None and pv.get_signed() and pv.param_value == 3000
    # the pilot on SERIAL0 is still heard unsigned: it holds the throttle and reads parameters
    f.pilot.set_param("RC_OVERRIDE_TIME", 3.0)
