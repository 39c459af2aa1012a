"""``motors`` engages only on a vehicle near rest (runtime/failsafe.py ``RestLimits``).

Against the embedded vehicle over loopback MAVLink, in lockstep: its scripted pilot flies
it forward in STABILIZE (the autopilot's own motors) when the session is ready to engage.
The session waits, says why, and engages once the estimate has been at rest for the hold
time; a vehicle that never comes to rest is not engaged at all, with the reason in words,
and its motors were never taken (SERVO1..4_FUNCTION untouched, nothing overridden).
"""
from __future__ import annotations

import asyncio
import math

import numpy as np
import pytest

from sitl_ctl import runlog
from sitl_ctl.runtime import failsafe as fs
from sitl_ctl.runtime.pipeline import PipelineConfig
from sitl_ctl.runtime.session import Session, SessionOptions

pytestmark = pytest.mark.integration

FORWARD = "0-0.5:pitch=-300"  # stick forward for the first half second of sim time


def _fly(tmp_path, vehicle_kw, rest, duration_s=0.5):
    from sitl_ctl.sim.vehicle import EmbeddedVehicle, VehicleConfig

    v = EmbeddedVehicle(VehicleConfig(listen="tcpin:127.0.0.1:0", lockstep=True, rate_hz=100.0, **vehicle_kw),
                        mode="thread").start()
    notices = []
    try:
        cfg = PipelineConfig(controller="two-step", trajectory="hover", time_base="lockstep", output="motors")
        s = Session(SessionOptions(url=v.url, pipeline=cfg, log_dir=tmp_path, engage_now=True, set_mode=True,
                                   stream_check_s=0.5, duration_s=duration_s, motors_handover=True, rest=rest,
                                   notice=notices.append))
        res = asyncio.run(s.run())
        sim = v.server.sim
        servo = [int(sim.params[f"SERVO{i}_FUNCTION"][0]) for i in range(1, 5)]
        overridden = [int(sim.rc_override[c - 1]) for c in (9, 10, 11, 12)]
        return res, notices, servo, overridden
    finally:
        v.stop()


def test_not_at_rest_words():
    lim = fs.RestLimits()
    level = (1.0, 0.0, 0.0, 0.0)
    assert fs.not_at_rest((0.1, 0.0, 0.0), (0.05, 0.0, 0.0), level, lim) is None
    assert fs.not_at_rest((0.66, 0.0, 0.0), (0.0, 0.0, 0.0), level, lim) == "speed 0.66 m/s > 0.2"
    s = math.sin(math.radians(15.0) / 2)
    why = fs.not_at_rest((0.0, 0.0, 0.0), (0.0, 0.5, 0.0), (math.cos(math.radians(15.0) / 2), 0.0, s, 0.0), lim)
    assert why == "body rate 0.50 rad/s > 0.2, tilt 15.0 deg > 10"
    assert fs.not_at_rest((math.nan, 0.0, 0.0), (0.0, 0.0, 0.0), level, lim).startswith("speed nan")


def test_motors_waits_for_rest_then_engages(tmp_path):
    """Flown forward for 0.5 s, then the stick centred: drag slows it; the first tick of
    ours is at rest (before this rule it engaged at once, with the vehicle moving)."""
    rest = fs.RestLimits(timeout_s=10.0)
    res, notices, servo, _ = _fly(tmp_path, {"pilot_sticks": FORWARD, "drag_n_s_m": 2.0}, rest)
    assert res.end_reason == "duration", res.detail
    waiting = [n for n in notices if n.startswith("motors: waiting for the vehicle to come to rest before engaging (speed ")]
    assert waiting, notices  # it was moving when the session was ready to engage
    assert any(n.startswith("motors: the vehicle is at rest: engaging (after ") for n in notices), notices
    a, _ = runlog.load(res.controller_log)
    v0 = float(np.linalg.norm(a["v_ned_m_s"][0]))
    w0 = float(np.linalg.norm(a["omega_rad_s"][0]))
    assert v0 <= rest.speed_m_s and w0 <= rest.rate_rad_s, (v0, w0)
    assert servo == [33, 34, 35, 36]  # handed back


def test_motors_never_at_rest_is_not_engaged(tmp_path):
    """Flown forward for the whole wait (no drag: it keeps its speed): refused in words,
    the motors never taken, nothing overridden."""
    rest = fs.RestLimits(timeout_s=1.5)
    res, notices, servo, overridden = _fly(tmp_path, {"pilot_sticks": "0-30:pitch=-300"}, rest)
    assert res.end_reason == "not_engaged", res.detail
    assert res.detail.startswith("motors: the vehicle did not come to rest within 1.5 s (speed "), res.detail
    assert res.ticks == 0
    assert servo == [33, 34, 35, 36] and overridden == [0, 0, 0, 0]
