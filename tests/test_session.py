"""Session state machine and every exit path, over real MAVLink on loopback UDP.

The peer here is a small stand-in vehicle (``StubVehicle``): a real MAVLink 2 endpoint on
its own UDP socket and thread that answers heartbeats, parameters and SET_MESSAGE_INTERVAL,
sends the streams, applies RC overrides per channel (ArduPilot's release/ignore values)
and steps a point-mass model in lockstep. It exists so the session's exit paths can be
driven deliberately (silence, stale streams, a switch); the flight against the project's
embedded vehicle is in test_fly.py.
"""
from __future__ import annotations

import asyncio
import itertools
import math
import os
import signal
import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from sitl_ctl import runlog  # noqa: E402
from sitl_ctl.records import ControlOutput  # noqa: E402
from sitl_ctl.runtime.pipeline import Pipeline, PipelineConfig  # noqa: E402
from sitl_ctl.runtime.session import Phase, Session, SessionOptions  # noqa: E402


@pytest.fixture(autouse=True)
def _bounded_wall_time():
    """Every test here talks to a vehicle: a hung one fails after 60 s (tests/_wall_limit.py)."""
    from _wall_limit import wall_limit

    with wall_limit(60):
        yield


_PIPELINE_INIT = Pipeline.__init__


class StubVehicle(threading.Thread):
    """ArduCopter-like MAVLink peer: lockstep point mass flown by roll/pitch sticks."""

    PARAMS = {"ANGLE_MAX": 3000.0, "RC_OVERRIDE_TIME": 3.0, "MAV_GCS_SYSID": 255.0, "GUID_OPTIONS": 0.0,
              "SCHED_LOOP_RATE": 400.0, "PILOT_Y_RATE": 202.5, "PILOT_Y_EXPO": 0.0,
              "RC1_MIN": 1100.0, "RC1_TRIM": 1500.0, "RC1_MAX": 1900.0, "RC1_DZ": 20.0,
              "RC2_MIN": 1100.0, "RC2_TRIM": 1500.0, "RC2_MAX": 1900.0, "RC2_DZ": 20.0,
              "RC4_MIN": 1100.0, "RC4_TRIM": 1500.0, "RC4_MAX": 1900.0, "RC4_DZ": 20.0,
              "RC3_MIN": 1000.0, "RC3_TRIM": 1000.0, "RC3_MAX": 2000.0, "RC3_DZ": 30.0,
              "RC1_REVERSED": 0.0, "RC2_REVERSED": 0.0, "RC3_REVERSED": 0.0, "RC4_REVERSED": 0.0,
              "RCMAP_ROLL": 1.0, "RCMAP_PITCH": 2.0, "RCMAP_THROTTLE": 3.0, "RCMAP_YAW": 4.0}

    def __init__(self, dt_s: float = 0.01, mode: int = 2, p0=(0.3, -0.2, -1.0)):
        super().__init__(daemon=True)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.mav.robust_parsing = True
        self.peer = None
        self.dt = dt_s
        self.t = 0.0
        self.mode = mode
        self.p = np.array(p0, dtype=float)
        self.v = np.zeros(3)
        self.rc_pilot = [1500, 1500, 1500, 1500, 1000, 1000, 1000, 1000] + [0] * 10
        self.override = [0] * 18  # 0 = not overridden
        self.intervals: dict[int, float] = {}
        self.next_due: dict[int, float] = {}
        self.next_hb = 0.0
        self.stop_flag = threading.Event()
        self.silent = False  # stop answering and sending altogether
        self.mute = set()  # message names no longer sent
        self.heartbeat_off = False
        self.override_log: list[tuple[float, list[int]]] = []
        self.steps = 0
        self.wall_hb = 0.0

    # helpers ---------------------------------------------------------------------------
    def send(self, msg):
        if self.peer is not None and not self.silent:
            self.sock.sendto(msg.pack(self.mav), self.peer)

    def rc(self, ch):
        v = self.override[ch - 1]
        return v if v else self.rc_pilot[ch - 1]

    def handle(self, m):
        t = m.get_type()
        if t == "PARAM_REQUEST_READ":
            name = m.param_id if isinstance(m.param_id, str) else m.param_id.decode()
            if name in self.PARAMS:
                self.send(mavlink.MAVLink_param_value_message(name.encode(), self.PARAMS[name], 9,
                                                              len(self.PARAMS), 0))
        elif t == "COMMAND_LONG":
            if m.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
                self.intervals[int(m.param1)] = m.param2 * 1e-6
                self.next_due[int(m.param1)] = self.t
            self.send(mavlink.MAVLink_command_ack_message(m.command, 0))
        elif t == "RC_CHANNELS_OVERRIDE" and m.get_srcSystem() == 255:
            vals = [getattr(m, f"chan{i}_raw") for i in range(1, 19)]
            for i, v in enumerate(vals):
                if i < 8:
                    if v == 0:
                        self.override[i] = 0
                    elif v != 65535:
                        self.override[i] = v
                else:
                    if v == 65534:
                        self.override[i] = 0
                    elif v not in (0, 65535):
                        self.override[i] = v
            self.override_log.append((self.t, list(self.override)))
            self.step()
        elif t == "TIMESYNC" and m.tc1 == 0:
            self.step()

    def step(self):
        if self.silent:
            return
        self.t += self.dt
        self.steps += 1
        # ArduCopter-like: stick -> lean angle (rc_input_to_roll_pitch, small-angle part), then
        # the horizontal acceleration g tan(angle) with a first-order attitude response.
        a_max = math.radians(30.0)
        roll = a_max * _norm(self.rc(1))
        pitch = a_max * _norm(self.rc(2))
        acc = np.array([-9.81 * math.tan(pitch), 9.81 * math.tan(roll), 0.0])
        self.v = self.v + self.dt * (acc - 0.5 * self.v)
        self.p = self.p + self.dt * self.v
        self.roll, self.pitch = roll, pitch
        self.emit()

    def emit(self):
        tb = int(round(self.t * 1e3))
        self.wall_hb = time.monotonic()
        if self.t >= self.next_hb and not self.heartbeat_off:
            self.next_hb += 1.0
            self.send(self._heartbeat())
        due = [mid for mid, iv in self.intervals.items() if iv > 0 and self.t + 1e-9 >= self.next_due[mid]]
        for mid in due:
            self.next_due[mid] += self.intervals[mid]
        # ATTITUDE_QUATERNION last: it marks the end of a step's batch
        for mid in sorted(due, key=lambda i: i == mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION):
            name = mavlink.mavlink_map[mid].msgname
            if name in self.mute:
                continue
            if name == "ATTITUDE_QUATERNION":
                r, p = getattr(self, "roll", 0.0), getattr(self, "pitch", 0.0)
                cr, sr, cp, sp = math.cos(r / 2), math.sin(r / 2), math.cos(p / 2), math.sin(p / 2)
                self.send(mavlink.MAVLink_attitude_quaternion_message(tb, cr * cp, sr * cp, cr * sp, -sr * sp,
                                                                      0.0, 0.0, 0.0, [0, 0, 0, 0]))
            elif name == "LOCAL_POSITION_NED":
                self.send(mavlink.MAVLink_local_position_ned_message(tb, *self.p, *self.v))
            elif name == "RC_CHANNELS":
                self.send(mavlink.MAVLink_rc_channels_message(tb, 16, *[self.rc(c) for c in range(1, 19)], 255))
            elif name == "GPS_RAW_INT":
                self.send(mavlink.MAVLink_gps_raw_int_message(int(self.t * 1e6), 3, 485000000, -1230000000,
                                                              100000, 100, 100, 0, 0, 12))

    def _heartbeat(self):
        return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                 mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, self.mode, 4, 3)

    def run(self):
        while not self.stop_flag.is_set():
            try:
                data, addr = self.sock.recvfrom(65536)
            except socket.timeout:
                # liveness heartbeat on the wall clock while no tick comes (as the embedded vehicle)
                if self.peer is not None and not self.heartbeat_off and time.monotonic() - self.wall_hb > 0.5:
                    self.wall_hb = time.monotonic()
                    self.send(self._heartbeat())
                continue
            except OSError:
                break
            self.peer = addr
            if self.silent:
                continue
            for m in self.mav.parse_buffer(data) or []:
                self.handle(m)

    def close(self):
        self.stop_flag.set()
        self.join(1.0)
        self.sock.close()


def _norm(pwm):
    if pwm > 1520:
        return (pwm - 1520) / 380.0
    if pwm < 1480:
        return (pwm - 1480) / 380.0
    return 0.0


class HoldController:
    """A plain PD position hold: mu_d -> tilt (stand-in for the registry's controllers)."""

    name = "pd-test"
    theta = np.zeros(0)

    def reset(self, state, ref):
        pass

    def step(self, t, state, ref, dt, thrust_n=None):
        from sitl_ctl.frames import euler_to_q

        a = 1.5 * (ref.p - state.p_ned_m) + 1.8 * (ref.v - state.v_ned_m_s)
        pitch = -math.atan2(a[0], 9.81)
        roll = math.atan2(a[1], 9.81)
        q_d = np.asarray(euler_to_q(roll, pitch, 0.0))
        return ControlOutput(t, thrust_n or 5.0, np.zeros(3), q_d, np.zeros(3), a)


@pytest.fixture
def stub():
    v = StubVehicle()
    v.start()
    yield v
    v.close()


_LOG_DIRS = itertools.count()


def _session(stub, tmp_path, **kw) -> Session:
    """A session with a log folder of its own (a folder holding a flight is refused)."""
    cfg_kw = kw.pop("cfg", {})
    cfg = PipelineConfig(controller="cascade", rate_hz=100.0, time_base=kw.pop("time_base", "lockstep"), **cfg_kw)
    opts = SessionOptions(url=f"udpout:127.0.0.1:{stub.port}", pipeline=cfg,
                          log_dir=tmp_path / f"log{next(_LOG_DIRS)}", engage_now=kw.pop("engage_now", True), stream_check_s=0.3, **kw)
    s = Session(opts)
    orig = _PIPELINE_INIT

    def make(self, config, **k):  # inject the test controller
        orig(self, config, controller=HoldController(), **k)

    s._pipeline_cls_init = make
    return s


def _run(session, monkeypatch, during=None):
    monkeypatch.setattr(Pipeline, "__init__", session._pipeline_cls_init)

    async def main():
        task = asyncio.ensure_future(session.run())
        if during is not None:
            await during(session)
        return await task

    return asyncio.run(main())


async def _ticks(sess, n):
    """Until the session has run ``n`` ticks; an error if it ends first (not a hang)."""
    while sess.ticks < n:
        if sess.phase is Phase.DONE or sess.end_reason is not None:
            raise AssertionError(f"the session ended after {sess.ticks} of {n} ticks: {sess.end_reason} {sess.detail}")
        await asyncio.sleep(0.01)


def _after_ticks(n, act):
    """A ``during`` for _run: once the session has run ``n`` ticks, call ``act()``."""
    async def during(sess):
        await _ticks(sess, n)
        act()

    return during


def _check_logs(res, stub, min_ticks=1):
    """Both logs readable; the overrides released on the vehicle side."""
    arrays, meta = runlog.load(res.controller_log)
    assert meta["end_reason"] == res.end_reason
    assert len(arrays["t_s"]) == res.ticks >= min_ticks
    from pymavlink import mavutil

    mlog = mavutil.mavlink_connection(res.tlog)
    types = set()
    while (m := mlog.recv_match()) is not None:
        types.add(m.get_type())
    assert {"HEARTBEAT", "RC_CHANNELS_OVERRIDE", "ATTITUDE_QUATERNION"} <= types
    assert res.releases_sent >= 2
    # on the vehicle: roll, pitch, yaw back with the pilot, and the throttle never touched
    assert stub.override[0] == stub.override[1] == stub.override[3] == 0
    assert all(ov[2] == 0 for _, ov in stub.override_log)


def test_duration_holds_position_and_releases(stub, tmp_path, monkeypatch):
    s = _session(stub, tmp_path, duration_s=3.0)
    res = _run(s, monkeypatch)
    assert res.end_reason == "duration", res.detail
    _check_logs(res, stub, 290)
    # anchored at engage: the hold keeps the vehicle near where it was
    assert res.tracking["max_position_error_m"] < 0.2
    assert res.loop["rate_hz_target"] == 100.0


def test_tracking_error_bound(stub, tmp_path, monkeypatch):
    s = _session(stub, tmp_path, duration_s=5.0, max_error_m=0.3,
                 cfg={"trajectory": "step", "trajectory_kw": {"end_ned_m": [3.0, 0.0, -1.0], "duration_s": 0.5,
                                                              "t_start_s": 0.2}})
    res = _run(s, monkeypatch)
    assert res.end_reason == "tracking_error", res.detail
    _check_logs(res, stub)


def test_switch_engages_and_disengages(stub, tmp_path, monkeypatch):
    stub.rc_pilot[6] = 1000
    s = _session(stub, tmp_path, engage_now=False, duration_s=30.0, engage_timeout_s=20.0)

    async def pilot(sess):
        while sess.phase != Phase.WAIT or not math.isfinite(sess.t_vehicle_s):
            await asyncio.sleep(0.001)
        # 0.3 s of the vehicle's time, not the wall's: in lockstep the session paces the
        # wait as fast as the stub steps, tens of times real time on a fast machine
        t_wait = sess.t_vehicle_s
        while sess.t_vehicle_s < t_wait + 0.3:
            await asyncio.sleep(0.001)
        assert sess.phase == Phase.WAIT and sess.ticks == 0  # not engaged while the switch is low
        stub.rc_pilot[6] = 1900  # engage
        await _ticks(sess, 30)
        stub.rc_pilot[6] = 1000  # take it back

    res = _run(s, monkeypatch, pilot)
    assert res.end_reason == "switch", res.detail
    _check_logs(res, stub)


@pytest.mark.parametrize("sig, reason", [(signal.SIGINT, "sigint"), (signal.SIGTERM, "sigterm")])
def test_signals(stub, tmp_path, monkeypatch, sig, reason):
    s = _session(stub, tmp_path, duration_s=30.0)

    res = _run(s, monkeypatch, _after_ticks(50, lambda: os.kill(os.getpid(), sig)))
    assert res.end_reason == reason
    _check_logs(res, stub)


def test_stale_stream(stub, tmp_path, monkeypatch):
    s = _session(stub, tmp_path, duration_s=30.0)

    res = _run(s, monkeypatch, _after_ticks(50, lambda: stub.mute.add("LOCAL_POSITION_NED")))
    assert res.end_reason == "stale_stream" and "LOCAL_POSITION_NED" in res.detail
    _check_logs(res, stub)


def test_heartbeat_lost(stub, tmp_path, monkeypatch):
    s = _session(stub, tmp_path, duration_s=30.0)

    res = _run(s, monkeypatch, _after_ticks(20, lambda: setattr(stub, "heartbeat_off", True)))
    assert res.end_reason == "heartbeat_lost"
    _check_logs(res, stub)


def test_link_lost(stub, tmp_path, monkeypatch):
    s = _session(stub, tmp_path, duration_s=30.0, lockstep_timeout_s=0.3)

    res = _run(s, monkeypatch, _after_ticks(20, lambda: setattr(stub, "silent", True)))
    assert res.end_reason == "link_lost"
    arrays, meta = runlog.load(res.controller_log)
    assert meta["end_reason"] == "link_lost" and len(arrays["t_s"]) == res.ticks
    assert res.releases_sent >= 1  # sent, though nobody listens


def _fault_after_1s(fault):
    """A tick_hook raising ``fault`` once the session has flown 1 s."""
    from sitl_ctl.runtime.pipeline import TickError

    def hook(sess, res):
        if res.row["t_s"] - sess.pipeline.t_engage_s >= 1.0:
            raise TickError("injected NaN (test)") if fault == "nan" else RuntimeError("injected exception (test)")

    return hook


@pytest.mark.parametrize("fault, reason", [("nan", "nan"), ("exception", "exception")])
def test_fault_in_tick(stub, tmp_path, monkeypatch, fault, reason):
    s = _session(stub, tmp_path, duration_s=30.0, tick_hook=_fault_after_1s(fault))
    res = _run(s, monkeypatch)
    assert res.end_reason == reason
    _check_logs(res, stub)


def test_preflight_refuses_wrong_mode_and_rates_without_guid_options(stub, tmp_path, monkeypatch):
    stub.mode = 5  # LOITER
    res = _run(_session(stub, tmp_path), monkeypatch)
    assert res.end_reason == "preflight_failed" and "LOITER" in res.detail
    stub.mode = 20
    res = _run(_session(stub, tmp_path, cfg={"output": "rates"}), monkeypatch)
    assert res.end_reason == "preflight_failed" and "GUID_OPTIONS" in res.detail
    assert res.releases_sent == 0 and not stub.override_log  # never sent a thing


def test_preflight_names_a_missing_stream_and_what_it_is_for(stub, tmp_path, monkeypatch):
    """This peer accepts SET_MESSAGE_INTERVAL for SCALED_IMU but never sends one (it has no
    IMU stream): --estimator ecf is refused before engage, naming the stream and its use."""
    res = _run(_session(stub, tmp_path, cfg={"estimator": "ecf"}), monkeypatch)
    assert res.end_reason == "preflight_failed", res.detail
    assert res.detail.startswith("no SCALED_IMU from the vehicle") and "complementary filter" in res.detail
    assert res.releases_sent == 0 and not stub.override_log


def test_dry_run_sends_nothing(stub, tmp_path, monkeypatch):
    res = _run(_session(stub, tmp_path, duration_s=1.0, cfg={"dry_run": True}), monkeypatch)
    assert res.end_reason == "duration" and res.ticks >= 99
    assert not stub.override_log


def test_lockstep_release_is_bounded_in_wall_time(tmp_path):
    """A lockstep vehicle whose clock crawls (1 us per step, as a stalled or starved vehicle
    might report) must not keep the release loop going for 0.5 s of *its* time: the loop
    stops after release_s + lockstep_timeout_s of wall time, having sent the release."""
    cfg = PipelineConfig(time_base="lockstep")
    s = Session(SessionOptions(url="tcp:127.0.0.1:1", pipeline=cfg, log_dir=tmp_path, release_s=0.5,
                               lockstep_timeout_s=0.3))
    s.pipeline = Pipeline(cfg)
    s.ticks = 1
    s.t_vehicle_s = 10.0
    sent = []

    async def crawl(msg=None):
        sent.append(msg)
        await asyncio.sleep(0.001)
        s.t_vehicle_s += 1e-6
        return True

    s._step_vehicle = crawl
    t0 = time.monotonic()
    asyncio.run(s._release())
    assert time.monotonic() - t0 < 0.8 + 3.0  # the bound, plus scheduling slack on a loaded machine
    assert sent and sent[0].get_type() == "RC_CHANNELS_OVERRIDE" and "wall-time bound" in s.detail
    assert [getattr(sent[0], f"chan{i}_raw") for i in (1, 2, 3, 4)] == [0, 0, 65535, 0]


@pytest.mark.integration
def test_what_piled_up_during_the_warm_up_is_taken_in_before_the_first_period(tmp_path, monkeypatch):
    """A first run compiles in the warm-up for seconds while the vehicle streams on: more
    than one bounded read of the link. All of it is parsed before the control grid starts,
    not in the first period. Here the read is cut to 2 KiB and the warm-up made 1 s longer,
    against the embedded vehicle streaming on the wall clock at 400 Hz."""
    from sitl_ctl.link import connection
    from sitl_ctl.runtime.loop import WallClockTicker
    from sitl_ctl.sim.vehicle import EmbeddedVehicle, VehicleConfig

    monkeypatch.setattr(connection, "_READ_CHUNK", 2048)
    seen = {"before_grid": 0, "in_first_period": 0, "grid": False, "ticked": False}
    warm_up, ingest, start = Session._warm_up, Session._ingest, WallClockTicker.start

    def slow_warm_up(self):
        warm_up(self)
        time.sleep(1.0)  # as a first run's compile: the vehicle streams on

    def counted_ingest(self):
        n = ingest(self)
        if self.phase is Phase.CONTROL and not seen["ticked"]:
            seen["in_first_period" if seen["grid"] else "before_grid"] += n
        return n

    def started(self, *a, **k):
        seen["grid"] = True
        return start(self, *a, **k)

    def first_tick(sess, res):
        seen["ticked"] = True

    monkeypatch.setattr(Session, "_warm_up", slow_warm_up)
    monkeypatch.setattr(Session, "_ingest", counted_ingest)
    monkeypatch.setattr(WallClockTicker, "start", started)
    veh = EmbeddedVehicle(VehicleConfig(listen="tcpin:127.0.0.1:0", start_mode="ALT_HOLD"), mode="thread").start()
    try:
        cfg = PipelineConfig(controller="two-step", trajectory="hover", time_base="wall", rate_hz=400.0)
        opts = SessionOptions(url=veh.url, pipeline=cfg, log_dir=tmp_path / "log", engage_now=True, set_mode=True,
                              duration_s=0.5, stream_check_s=0.5, tick_hook=first_tick)
        res = asyncio.run(Session(opts).run())
    finally:
        veh.stop()
    assert res.end_reason == "duration", res.detail
    # a second of streams (several reads' worth) before the grid; after it, only what arrived
    # until the first tick (a few messages a period; a stalled host's tens, not the backlog)
    assert seen["before_grid"] > 200 and seen["in_first_period"] < seen["before_grid"] / 4, seen
