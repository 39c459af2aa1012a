"""`sitl-ctl fly` against the project's embedded vehicle: real MAVLink over loopback TCP.

What is checked: the command with no --connect flies and prints its summary; the tlog it
writes opens in pymavlink; a lockstep flight is a deterministic function of the commands
(two runs send identical commands; the tlog replays through ``Pipeline`` to the commands
it recorded); each output mode tracks within the offline simulation's bound; the exit paths
release the overrides *on the vehicle* and leave both logs readable.
"""
from __future__ import annotations

import asyncio
import functools
import json
import os
import signal

import numpy as np
import pytest
from click.testing import CliRunner

from sitl_ctl import runlog
from helpers import replay_events
from sitl_ctl.runtime.pipeline import Pipeline, PipelineConfig, is_command
from sitl_ctl.runtime.session import Session, SessionOptions

pytestmark = pytest.mark.integration

SIM_KEYS = {"controller", "gains", "trajectory", "duration_s", "rmse_position_m", "final_position_error_m",
            "max_position_error_m", "max_tilt_deg", "saturation_fraction", "diverged"}
LOOP_KEYS = {"rate_hz_target", "rate_hz_achieved", "jitter_p50_ms", "jitter_p99_ms", "overruns", "latency_p99_ms"}


@pytest.fixture(autouse=True)
def _bounded_wall_time():
    """Every test here talks to a vehicle: a hung one fails after 120 s (tests/_wall_limit.py)."""
    from _wall_limit import wall_limit

    with wall_limit(120):
        yield


def _tlog_messages(path):
    from pymavlink import mavutil

    mlog = mavutil.mavlink_connection(str(path))
    out = []
    while (m := mlog.recv_match()) is not None:
        if m.get_type() != "BAD_DATA":
            out.append((m._timestamp, m))
    return out


def test_fly_cli_default_flies_embedded_vehicle(tmp_path):
    js = tmp_path / "fly.json"
    r = CliRunner().invoke(__import__("sitl_ctl.cli", fromlist=["main"]).main,
                           ["fly", "--duration", "2", "--log-dir", str(tmp_path / "log"), "--json", str(js)])
    assert r.exit_code == 0, r.output + str(r.exception)
    assert "ended: duration" in r.output and "target 100 Hz" in r.output and "rmse" in r.output
    d = json.loads(js.read_text())
    assert SIM_KEYS <= set(d) and LOOP_KEYS <= set(d["loop"]) and d["end_reason"] == "duration"
    assert d["controller"] == "two-step" and d["trajectory"] == "circle" and not d["diverged"]
    assert d["loop"]["overruns"] == 0 and d["ticks"] == 201
    # the tlog opens in pymavlink and holds both directions
    msgs = _tlog_messages(d["tlog"])
    types = {m.get_type() for _, m in msgs}
    assert {"HEARTBEAT", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "RC_CHANNELS", "RC_CHANNELS_OVERRIDE",
            "PARAM_VALUE", "COMMAND_ACK", "TIMESYNC"} <= types
    arrays, meta = runlog.load(d["controller_log"])
    assert len(arrays["t_s"]) == 201 and meta["end_reason"] == "duration"
    assert {"loop.jitter_s", "loop.latency_s", "p_d", "q_d", "cmd.rc_us"} <= set(arrays)


def _session(veh, tmp, **kw):
    cfg = PipelineConfig(**{"controller": "two-step", "trajectory": "circle", "time_base": "lockstep",
                            **kw.pop("cfg", {})})
    opts = SessionOptions(url=veh.url, pipeline=cfg, log_dir=tmp, engage_now=kw.pop("engage_now", True),
                          set_mode=True, stream_check_s=0.5, **kw)
    return Session(opts)


@pytest.fixture
def vehicle():
    from sitl_ctl.sim.vehicle import EmbeddedVehicle, VehicleConfig

    v = EmbeddedVehicle(VehicleConfig(listen="tcpin:127.0.0.1:0", lockstep=True, rate_hz=100.0,
                                      start_mode="ALT_HOLD"), mode="thread").start()
    yield v
    v.stop()


def test_lockstep_is_deterministic_and_replays_exactly(tmp_path):
    from sitl_ctl.sim.vehicle import EmbeddedVehicle, VehicleConfig

    runs = []
    for i in range(2):
        v = EmbeddedVehicle(VehicleConfig(listen="tcpin:127.0.0.1:0", lockstep=True, rate_hz=100.0,
                                          start_mode="ALT_HOLD")).start()
        try:
            res = asyncio.run(_session(v, tmp_path / f"r{i}", duration_s=1.0).run())
        finally:
            v.stop()
        assert res.end_reason == "duration", res.detail
        runs.append(res)
    a0, _ = runlog.load(runs[0].controller_log)
    a1, _ = runlog.load(runs[1].controller_log)
    assert np.array_equal(a0["cmd.rc_us"], a1["cmd.rc_us"])  # same vehicle seed, same commands
    # replay the first tlog through a fresh pipeline built from session.json
    cfg = json.loads((tmp_path / "r0" / "session.json").read_text())["pipeline"]
    pipe = Pipeline.from_config(cfg)
    events, recorded = [], []
    for t, m in _tlog_messages(runs[0].tlog):
        if m.get_srcSystem() == cfg["target_system"]:
            events.append(("rx", t, m))
        elif m.get_srcSystem() == 255 and is_command(m):
            events.append(("tick", t, m))
            recorded.append(m)
    produced = replay_events(pipe, events)
    assert len(produced) == len(recorded) == runs[0].ticks
    # byte for byte: the MAVLink 2 payload (header and CRC carry the sequence number)
    mav = pipe_mav()
    assert all(p.pack(mav)[10:-2] == r.get_msgbuf()[10:-2] for p, r in zip(produced, recorded))


def pipe_mav():
    from sitl_ctl.link.connection import mavlink

    return mavlink.MAVLink(None, srcSystem=255, srcComponent=191)


@functools.lru_cache(maxsize=1)
def _offline_rmse() -> float:
    from sitl_ctl.sim.closed_loop import SimConfig, simulate

    sim = simulate(SimConfig(controller="two-step", reference="circle", duration_s=3.0, control_hz=100.0))
    return sim.summary["rmse_position_m"]


@pytest.mark.parametrize("output", ["angles", "rates", "motors"])
def test_each_output_tracks_like_the_offline_simulation(tmp_path, output):
    from sitl_ctl.runtime.fly import run_fly

    d = run_fly(output=output, duration_s=3.0, trajectory="circle", log_dir=tmp_path / output)
    assert d["end_reason"] == "duration" and not d["diverged"], d["end_detail"]
    sim_rmse = _offline_rmse()
    # The embedded vehicle adds an autopilot (angle/rate loops), a human-like throttle and
    # sensor noise the offline loop does not have: within 5 cm of the simulation's RMSE.
    print(output, "fly rmse", d["rmse_position_m"], "sim rmse", sim_rmse)
    assert d["rmse_position_m"] < sim_rmse + 0.05, (d["rmse_position_m"], sim_rmse)
    assert d["max_tilt_deg"] < 15.0


def _released_on_vehicle(veh, channels):
    sim = veh.server.sim
    return all(sim.rc_override[c - 1] == 0 for c in channels)


def test_switch_exit_releases_on_vehicle(vehicle, tmp_path):
    from sitl_ctl.sim.vehicle import VehicleConfig  # noqa: F401  (engage through the pilot's switch)

    s = _session(vehicle, tmp_path, engage_now=False, duration_s=30.0, engage_timeout_s=30.0)

    async def main():
        task = asyncio.ensure_future(s.run())
        while s.phase.value != "wait":
            await asyncio.sleep(0.01)
        vehicle.server.sim.pilot.set_engage(True)
        while s.ticks < 100:
            await asyncio.sleep(0.01)
        assert any(vehicle.server.sim.rc_override[c] for c in (0, 1, 3))  # ours while engaged
        vehicle.server.sim.pilot.set_engage(False)
        return await task

    res = asyncio.run(main())
    assert res.end_reason == "switch", res.detail
    assert _released_on_vehicle(vehicle, (1, 2, 4)) and res.releases_sent >= 50
    assert vehicle.server.sim.rc_override[2] == 0  # the throttle was never ours
    a, meta = runlog.load(res.controller_log)
    assert meta["end_reason"] == "switch" and len(a["t_s"]) == res.ticks
    assert len(_tlog_messages(res.tlog)) > 0


def test_sigterm_and_tracking_error_release_on_vehicle(vehicle, tmp_path):
    s = _session(vehicle, tmp_path / "term", duration_s=30.0)

    async def main():
        task = asyncio.ensure_future(s.run())
        while s.ticks < 100:
            await asyncio.sleep(0.01)
        os.kill(os.getpid(), signal.SIGTERM)
        return await task

    res = asyncio.run(main())
    assert res.end_reason == "sigterm" and _released_on_vehicle(vehicle, (1, 2, 4))
    s = _session(vehicle, tmp_path / "err", duration_s=30.0, max_error_m=0.02,
                 cfg={"trajectory": "step", "trajectory_kw": {"end_ned_m": [2.0, 0.0, -1.0], "duration_s": 1.0}})
    res = asyncio.run(s.run())
    assert res.end_reason == "tracking_error" and _released_on_vehicle(vehicle, (1, 2, 4))
    for r in (res,):
        a, meta = runlog.load(r.controller_log)
        assert len(a["t_s"]) == r.ticks


def test_motors_handover_restores_servo_functions(tmp_path):
    from sitl_ctl.sim.vehicle import EmbeddedVehicle, VehicleConfig

    v = EmbeddedVehicle(VehicleConfig(listen="tcpin:127.0.0.1:0", lockstep=True, rate_hz=100.0),
                        mode="thread").start()
    try:
        s = _session(v, tmp_path, duration_s=1.0, motors_handover=True, cfg={"output": "motors"})
        res = asyncio.run(s.run())
        assert res.end_reason == "duration", res.detail
        sim = v.server.sim
        assert [int(sim.params[f"SERVO{i}_FUNCTION"][0]) for i in range(1, 5)] == [33, 34, 35, 36]
        assert _released_on_vehicle(v, (9, 10, 11, 12))
        a, _ = runlog.load(res.controller_log)
        assert np.all((a["pwm_us"] >= 1100) & (a["pwm_us"] <= 1900))
    finally:
        v.stop()


def test_motors_dry_run_leaves_the_servo_functions_alone(tmp_path):
    """A dry run sends nothing: no handover either (the outputs would follow RC inputs that
    carry no override)."""
    from sitl_ctl.sim.vehicle import EmbeddedVehicle, VehicleConfig

    v = EmbeddedVehicle(VehicleConfig(listen="tcpin:127.0.0.1:0", lockstep=False, rate_hz=100.0),
                        mode="thread").start()
    try:
        s = _session(v, tmp_path, duration_s=0.5, motors_handover=True,
                     cfg={"output": "motors", "dry_run": True, "time_base": "wall"})
        res = asyncio.run(s.run())
        assert res.end_reason == "duration", res.detail
        assert s._servo_restore is None and not s._servo_taken and "SERVO1..4" not in res.detail
        sim = v.server.sim
        assert [int(sim.params[f"SERVO{i}_FUNCTION"][0]) for i in range(1, 5)] == [33, 34, 35, 36]
    finally:
        v.stop()


def test_motors_refused_without_props_off_confirmation():
    r = CliRunner().invoke(__import__("sitl_ctl.cli", fromlist=["main"]).main,
                           ["fly", "--output", "motors", "--connect", "udpin:127.0.0.1:0"])
    assert r.exit_code != 0 and "--i-confirm-props-off" in r.output


def test_ecf_estimator_in_the_loop(tmp_path):
    """--estimator ecf: the complementary filter on SCALED_IMU (+ GPS) flies the vehicle."""
    from sitl_ctl.runtime.fly import run_fly

    d = run_fly(estimator="ecf", duration_s=2.0, trajectory="hover", log_dir=tmp_path)
    assert d["end_reason"] == "duration" and not d["diverged"], d["end_detail"]
    assert d["max_position_error_m"] < 0.5
    a, meta = runlog.load(d["controller_log"])
    assert meta["pipeline"]["estimator"] == "ecf" and np.all(a["age.imu_s"] < 0.05)


def test_ecf_position_comes_from_the_gps_fixes(vehicle, tmp_path):
    """--estimator ecf: every GPS_RAW_INT fix reaches the filter (thesis 1.7) -- the age of
    the newest fix stays within one 5 Hz period plus the receiver latency -- and the
    autopilot's LOCAL_POSITION_NED is not an input (it used to make the filter reject every
    fix as out of order, so the ECF flew on the autopilot's EKF with age.gps growing)."""
    s = _session(vehicle, tmp_path, duration_s=3.0, cfg={"estimator": "ecf", "trajectory": "hover"})
    res = asyncio.run(s.run())
    assert res.end_reason == "duration", res.detail
    est = s.pipeline.estimator
    assert est.gps.rejected["gps_time"] == 0 and est.gps.home is not None
    assert est._t["local_position"] == -np.inf  # never fed
    assert est.gps.accepted >= 15  # ~5 Hz over preflight + 3 s
    a, _ = runlog.load(res.controller_log)
    t = a["t_s"] - a["t_s"][0]
    assert np.all(a["age.gps_s"][t > 1.0] < 0.5), a["age.gps_s"].max()
    assert "age.local_position_s" not in a


@pytest.mark.parametrize("args, says", [
    (["--rate", "500"], "--rate"),
    (["--rate", "nan"], "--rate"),
    (["--duration", "-1"], "--duration"),
    (["--trajectory", "spiral"], "--trajectory"),
    (["--connect", "bogus:1"], "unknown scheme"),
    (["--gains", "nonexistent"], "unknown gain preset"),
    (["--controller", "cascade", "--gains", "2step-sampled"], "is for the two-step controller"),
    (["--takeoff", "3"], "--takeoff/--land"),  # the embedded vehicle starts in the air
    (["--land"], "--takeoff/--land"),
    (["--connect", "tcp:127.0.0.1:1", "--takeoff", "0.1"], "--takeoff"),
    (["--connect", "tcp:127.0.0.1:1", "--takeoff", "nan"], "--takeoff"),
])
def test_bad_input_is_a_clear_error_before_anything_starts(args, says):
    r = CliRunner().invoke(__import__("sitl_ctl.cli", fromlist=["main"]).main, ["fly", *args])
    assert r.exit_code != 0 and says in r.output and "Traceback" not in r.output


def _handover_alt_bound_m(T_s: float) -> float:
    """How far the simulated pilot's own hand can move the altitude in T_s after a *correct*
    thrust handover (stick at his trim = exactly hover thrust): his hover feel wanders as a
    random walk (3 sigma: 3 wander sqrt(T)) and his stick is noisy (3 sigma: 3 noise), and
    his proportional term kp holds the altitude error an offset w makes at w / kp. For the
    defaults and 3 s: (3*4*sqrt(3) + 3*3) / 60 = 0.50 m. The bug this guards (the stick sent
    linearly, 0.498 vs MOT_THST_HOVER 0.239) is an offset of ~290 us of stick: 3.7 m."""
    from sitl_ctl.sim.pilot import PilotParams

    p = PilotParams()
    return (3.0 * p.wander_us_per_sqrt_s * np.sqrt(T_s) + 3.0 * p.noise_us) / p.kp_us_per_m


def _alt_after_engage(arrays, T_s):
    t, alt = arrays["t_s"], -arrays["p_ned_m"][:, 2]
    first = t <= t[0] + T_s
    return alt[0], alt[first]


def test_rates_engage_in_hover_keeps_the_pilots_altitude(tmp_path):
    """rates: SET_ATTITUDE_TARGET thrust is the pilot's stick through ArduCopter's throttle
    curve (mid stick = MOT_THST_HOVER), so engaging in hover changes no thrust and the
    altitude stays the pilot's (it used to climb 10 -> 13.7 m in 1.5 s)."""
    from sitl_ctl.runtime.fly import run_fly

    d = run_fly(output="rates", altitude="pilot", duration_s=3.0, trajectory="hover", log_dir=tmp_path)
    assert d["end_reason"] == "duration" and not d["diverged"], d["end_detail"]
    a, meta = runlog.load(d["controller_log"])
    hover = meta["pipeline"]["vehicle_params"]["MOT_THST_HOVER"]
    alt0, alt = _alt_after_engage(a, 3.0)
    bound = _handover_alt_bound_m(3.0)
    print("rates hover: alt0 %.3f  min %.3f  max %.3f  bound %.3f  thrust[0] %.4f  hover %.4f"
          % (alt0, alt.min(), alt.max(), bound, a["cmd.thrust"][0], hover))
    assert np.max(np.abs(alt - alt0)) < bound
    # the thrust handed over is hover thrust: the stick at trim within a few us of noise
    # (8.8e-4 of thrust per us of stick near mid on this curve: 10 us = 0.009)
    assert abs(a["cmd.thrust"][0] - hover) < 0.01


def test_rates_switch_from_stabilize_keeps_the_thrust(tmp_path):
    """The real handover: the pilot flies STABILIZE (his stick through get_pilot_desired_
    throttle), the session switches to GUIDED_NOGPS and sends that same stick as thrust. The
    motor thrust must not step at the switch, and the altitude stays within the pilot's bound."""
    from sitl_ctl.link.connection import open_link
    from sitl_ctl.link.params import ParamClient
    from sitl_ctl.sim.vehicle import EmbeddedVehicle, VehicleConfig

    v = EmbeddedVehicle(VehicleConfig(listen="tcpin:127.0.0.1:0", lockstep=True, rate_hz=100.0,
                                      start_mode="STABILIZE")).start()
    try:
        with open_link(v.url) as link:
            link.wait_heartbeat(10.0)
            ParamClient(link).set("GUID_OPTIONS", 8.0)
        res = asyncio.run(_session(v, tmp_path, duration_s=3.0, cfg={"output": "rates", "altitude": "pilot",
                                                                       "trajectory": "hover"}).run())
    finally:
        v.stop()
    assert res.end_reason == "duration", res.detail
    a, _ = runlog.load(res.controller_log)
    alt0, alt = _alt_after_engage(a, 3.0)
    # the vehicle's own motor thrust (VFR_HUD.throttle, % of max) before and after the switch
    thr = [(t, m.throttle) for t, m in _tlog_messages(res.tlog)
           if m.get_type() == "VFR_HUD" and m.get_srcSystem() == 1]
    print("stabilize -> rates: alt0 %.3f  min %.3f  max %.3f  VFR_HUD throttle %s"
          % (alt0, alt.min(), alt.max(), sorted({p for _, p in thr})))
    modes = [m.custom_mode for _, m in _tlog_messages(res.tlog)
             if m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1]
    assert modes[0] == 0 and modes[-1] == 20  # it did switch STABILIZE -> GUIDED_NOGPS
    assert np.max(np.abs(alt - alt0)) < _handover_alt_bound_m(3.0)
    assert thr and max(p for _, p in thr) - min(p for _, p in thr) <= 3  # % of max thrust: no step


def test_our_sysid_equal_to_the_vehicle_s_is_refused(tmp_path):
    """--sysid set to the vehicle's own id: preflight fails with the reason, nothing is sent."""
    from sitl_ctl.runtime.fly import run_fly

    d = run_fly(sysid=1, duration_s=1.0, trajectory="hover", log_dir=tmp_path)
    assert d["end_reason"] == "preflight_failed" and "vehicle's own system id" in d["end_detail"], d["end_detail"]
    assert d["ticks"] == 0
