"""A semi-automatic flight session: connect -> preflight -> wait for engage -> control -> release.

    CONNECT    open the link (our GCS system id), wait for the vehicle's HEARTBEAT
    PREFLIGHT  vehicle type and mode for the output, parameters (ANGLE_MAX, RC_OVERRIDE_TIME,
               the GCS system id MAV_GCS_SYSID / SYSID_MYGCS, GUID_OPTIONS, SERVOn_FUNCTION,
               stick calibration), streams requested with SET_MESSAGE_INTERVAL and checked to
               arrive at the requested rates, GPS fix
    WAIT       until the engage switch (an RC channel, default 7) goes high, or at once
               with ``engage_now`` (SITL / the embedded vehicle)
    CONTROL    the fixed-rate loop: Pipeline.tick on every tick, one command sent
    RELEASE    every override released at once (0 on channels 1-8, 65534 on 9-18), the
               release repeated for ``release_s`` (0.5 s), the reason logged, the logs closed

From the ground (ArduCopter, ``takeoff_m``): after the parameter checks of PREFLIGHT, wait
for the EKF position and a 3D fix, arm in GUIDED and take off with MAV_CMD_NAV_TAKEOFF,
wait until the altitude holds, then switch to the output's mode. ``land``: after RELEASE
(whatever ended the session) LAND, and wait for the vehicle to disarm on touchdown.

PX4 (``sitl_ctl.link.px4``): preflight reads the offboard failsafe (COM_OF_LOSS_T,
COM_OBL_RC_ACT) and reports what PX4 will do if we stop; CONTROL starts by streaming a neutral
setpoint and switching to OFFBOARD (checked on the ACK and the heartbeat); the vehicle leaving
OFFBOARD ends the session; RELEASE asks for LOITER (POSCTL) until the heartbeat shows it.
RC_CHANNELS is needed only for an engage switch, the stick set-point or a pilot throttle.

Disengage on: the switch going low, Ctrl-C (SIGINT) / SIGTERM, the vehicle's heartbeat lost
for 1 s, a needed stream older than ``stale_s`` (0.2 s), a NaN or an exception in the tick,
the horizontal tracking error above ``max_error_m``, or the duration reached. ArduPilot's
own override timeout (RC_OVERRIDE_TIME, default 3 s) is only the second line of defence.

Time: the failsafe clocks run on the link's receive clock (monotonic) in real time, and on
the vehicle's clock (from the messages) in lockstep, so a loaded machine cannot trip a
lockstep session; a lockstep vehicle silent for ``lockstep_timeout_s`` of wall time is a
lost link.
"""
from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import signal
import threading
import time
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Any, Callable

import numpy as np

from sitl_ctl.runlog import RunLog
from sitl_ctl.runtime.loop import LockstepTicker, WallClockTicker, realtime_priority
from sitl_ctl.link.encode import rc_release
from sitl_ctl.runtime.outputs import OutputError, OutputMode, check_rates_allowed
from sitl_ctl.runtime.pipeline import IMU_TYPES, Pipeline, PipelineConfig, TickError


HEARTBEAT_PERIOD_S = 1.0  # autopilots send HEARTBEAT at 1 Hz


class EndReason(str, Enum):
    DURATION = "duration"
    SWITCH = "switch"
    SIGINT = "sigint"
    SIGTERM = "sigterm"
    SIGHUP = "sighup"  # the terminal or SSH session closed
    FOREIGN_CONTROL = "foreign_control"  # another party drives the channels we override
    STALLED = "stalled"  # our own loop did not run for longer than the stale limit
    SIGQUIT = "sigquit"
    HEARTBEAT_LOST = "heartbeat_lost"
    STALE_STREAM = "stale_stream"
    NAN = "nan"
    EXCEPTION = "exception"
    TRACKING_ERROR = "tracking_error"
    PREFLIGHT_FAILED = "preflight_failed"
    LINK_LOST = "link_lost"
    NOT_ENGAGED = "not_engaged"


# Exit status of `sitl-ctl fly` by how the session ended: the same event, the same code, on
# every time base. 2 is click's own for bad command-line input (nothing started).
EXIT_OK = 0          # ended as asked: the duration flown, or the pilot took over with the switch
EXIT_NOT_STARTED = 3  # preflight refused, no vehicle, never engaged
EXIT_FAILSAFE = 4     # a failsafe released control: link, heartbeat, stale data, tracking, NaN, exception
EXIT_INTERRUPTED = 5  # a signal: Ctrl-C, SIGTERM, SIGHUP, SIGQUIT
EXIT_CODES: dict[EndReason, int] = {
    EndReason.DURATION: EXIT_OK, EndReason.SWITCH: EXIT_OK,
    EndReason.PREFLIGHT_FAILED: EXIT_NOT_STARTED, EndReason.NOT_ENGAGED: EXIT_NOT_STARTED,
    EndReason.HEARTBEAT_LOST: EXIT_FAILSAFE, EndReason.STALE_STREAM: EXIT_FAILSAFE, EndReason.NAN: EXIT_FAILSAFE,
    EndReason.EXCEPTION: EXIT_FAILSAFE, EndReason.TRACKING_ERROR: EXIT_FAILSAFE, EndReason.LINK_LOST: EXIT_FAILSAFE,
    EndReason.STALLED: EXIT_FAILSAFE, EndReason.FOREIGN_CONTROL: EXIT_FAILSAFE,
    EndReason.SIGINT: EXIT_INTERRUPTED, EndReason.SIGTERM: EXIT_INTERRUPTED, EndReason.SIGHUP: EXIT_INTERRUPTED,
    EndReason.SIGQUIT: EXIT_INTERRUPTED,
}

# What a session writes into its log directory; a directory holding any of them is a flight.
LOG_FILES = ("flight.tlog", "controller.npz", "controller.npz.partial", "session.json")


def claim_log_dir(path: Path, overwrite: bool = False) -> Path:
    """Create ``path`` for a new session; refuse one that already holds a flight's logs
    (no log is ever overwritten silently) unless ``overwrite``."""
    path = Path(path)
    held = [n for n in LOG_FILES if (path / n).exists()]
    if held and not overwrite:
        raise ValueError(f"{path} already holds a flight ({', '.join(held)}): choose another --log-dir "
                         "or pass --overwrite")
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / ".write-test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise ValueError(f"cannot write logs into {path}: {exc.strerror or exc}") from None
    return path


class Phase(str, Enum):
    CONNECT = "connect"
    PREFLIGHT = "preflight"
    WAIT = "wait"
    CONTROL = "control"
    RELEASE = "release"
    DONE = "done"


class PreflightError(RuntimeError):
    pass


@contextlib.contextmanager
def _speak_if_slow(notice: Callable[[str], None], text: str, after_s: float = 0.5):
    """Say ``text`` (and how long it took) only if the block takes longer than ``after_s``:
    a first run's numba compile speaks, a cached start stays quiet."""
    t0 = time.monotonic()
    timer = threading.Timer(after_s, notice, [text + " ..."])
    timer.daemon = True
    timer.start()
    try:
        yield
    finally:
        timer.cancel()
        if time.monotonic() - t0 > after_s:
            notice(f"  done in {time.monotonic() - t0:.1f} s")


# ArduCopter custom_mode numbers the output modes may fly in.
_ARDUCOPTER_MODES = {OutputMode.ANGLES: {0: "STABILIZE", 2: "ALT_HOLD"}, OutputMode.RATES: {20: "GUIDED_NOGPS"},
                     OutputMode.MOTORS: None}
_PREFERRED_MODE = {OutputMode.ANGLES: 2, OutputMode.RATES: 20, OutputMode.MOTORS: 0}


@dataclass
class SessionOptions:
    url: str
    pipeline: PipelineConfig
    duration_s: float = 20.0
    log_dir: Path = Path("logs")
    sysid: int = 255
    engage_now: bool = False
    engage_channel: int = 7
    engage_threshold_us: int = 1800
    engage_timeout_s: float = 120.0
    stale_s: float = 0.2
    heartbeat_timeout_s: float = 1.0
    max_error_m: float = 5.0
    gps_stale_s: float = 1.0  # ecf: the estimate's GPS fix older than this (5 missed 5 Hz fixes) disengages
    release_s: float = 0.5
    silent_release_s: float = 5.0  # vehicle gone silent: keep releasing until it is heard again
    stream_check_s: float = 1.0
    require_gps: bool = True
    set_mode: bool = False  # ask the vehicle for the output's flight mode (SITL / embedded)
    props_off_confirmed: bool = False
    # motors: switch SERVO1..4_FUNCTION to RCIN9..12 at engage and restore them at release
    # (the embedded vehicle / SITL: the autopilot flies its own motors until engage)
    motors_handover: bool = False
    lockstep_timeout_s: float = 2.0
    overwrite: bool = False  # a log_dir that already holds a flight: refused unless True
    status: Callable[[str], None] | None = None  # live status line sink (~2 Hz)
    notice: Callable[[str], None] | None = None  # one line per wait: what it waits for, alive, why it gave up
    notice_every_s: float = 10.0  # a long wait says it is alive this often (wall time)
    realtime: bool = False  # SCHED_FIFO for the control phase (loop.realtime_priority)
    inject_fault: str | None = None  # tests only: "nan" | "exception" at 1 s after engage
    # ArduCopter, from the ground: arm in GUIDED and take off to this height (m above home)
    # before switching to the output's mode (link/ardupilot_flight.py); needs set_mode
    takeoff_m: float | None = None
    ready_timeout_s: float = 60.0  # takeoff: wait this long for the EKF position and a 3D fix
    land: bool = False  # at the end, after the release: LAND, and wait for the disarm
    land_timeout_s: float = 120.0
    signing: Any = None  # link.signing.Signing: our frames signed, only the vehicle's signed ones believed


@dataclass
class SessionResult:
    end_reason: str
    detail: str
    loop: dict
    tracking: dict
    tlog: str
    controller_log: str
    log_dir: str
    ticks: int
    releases_sent: int
    vehicle: str
    config: dict
    preflight: dict = field(default_factory=dict)
    landing: dict = field(default_factory=dict)
    link: dict = field(default_factory=dict)  # signing, the vehicle locked onto, frames dropped

    def to_json(self) -> dict:
        p = self.config
        d = {"controller": p["controller"], "gains": p["gains"], "trajectory": p["trajectory"],
             "output": p["output"], "altitude": p.get("altitude"), "duration_s": self.tracking.pop("duration_s", None)}
        d.update(self.tracking)
        d.update({"loop": self.loop, "end_reason": self.end_reason, "end_detail": self.detail, "tlog": self.tlog,
                  "controller_log": self.controller_log, "log_dir": self.log_dir, "ticks": self.ticks,
                  "releases_sent": self.releases_sent, "vehicle": self.vehicle, "preflight": self.preflight,
                  "landing": self.landing, "link": self.link})
        return d


def needs_rc(cfg: PipelineConfig, engage_now: bool) -> bool:
    """Whether the session needs the pilot's RC_CHANNELS: the engage switch, the stick
    set-point, or a pilot throttle (altitude pilot/hold). ``--altitude auto`` engaged at
    once needs none -- what an RC-less PX4 can fly."""
    return not (engage_now and cfg.altitude == "auto" and cfg.trajectory not in ("sticks", "pilot"))


def needed_streams(cfg: PipelineConfig, max_hz: float = math.inf, rc: bool = True,
                   pilot: str = "RC_CHANNELS") -> dict[str, float]:
    """Message -> requested rate (Hz). ATTITUDE_QUATERNION and SCALED_IMU belong to no
    ArduPilot SRn stream group, so SET_MESSAGE_INTERVAL is the only way to get them.
    ``pilot``: the message carrying the pilot's sticks (PX4: MANUAL_CONTROL, its own
    manual input from RC or joystick)."""
    r = min(cfg.rate_hz, max_hz)
    s = {"ATTITUDE_QUATERNION": r, "LOCAL_POSITION_NED": min(r, 50.0), "RC_CHANNELS": min(r, 20.0),
         "GPS_RAW_INT": 5.0}
    if cfg.output != OutputMode.ANGLES.value:
        s["RC_CHANNELS"] = min(r, 50.0)  # the pilot's throttle goes into every command
    if not rc:
        del s["RC_CHANNELS"]
    elif pilot != "RC_CHANNELS":  # PX4 passes its pilot input on as it comes: a GCS joystick's 20 Hz
        s[pilot] = min(s.pop("RC_CHANNELS"), 20.0)
    if cfg.estimator == "ecf":
        s[imu_stream(cfg)] = r
    return s


def stream_purpose(name: str, cfg: PipelineConfig) -> str:
    """What the session reads a stream for (the preflight's words when it is missing)."""
    ecf = cfg.estimator == "ecf"
    if name in IMU_TYPES:
        return "the complementary filter's gyro, accelerometer and compass (--estimator ecf)"
    return {"ATTITUDE_QUATERNION": "the autopilot's attitude" + (" (logged beside ours)" if ecf else ""),
            "LOCAL_POSITION_NED": "the autopilot's position" + (" (logged beside ours)" if ecf else ""),
            "GPS_RAW_INT": ("the complementary filter's position and ground velocity" if ecf
                            else "the GPS fix check"),
            "RC_CHANNELS": "the pilot's sticks, throttle and engage switch",
            "MANUAL_CONTROL": "the pilot's sticks (PX4)"}.get(name, "the session")


def imu_stream(cfg: PipelineConfig, autopilot: str = "ardupilot") -> str:
    """The IMU message the ECF reads (PipelineConfig.imu, settled for the vehicle at connect)."""
    from sitl_ctl.runtime.pipeline import imu_for_autopilot

    return cfg.imu if cfg.imu != "auto" else imu_for_autopilot(autopilot)


# Streams whose staleness ends a session (GPS_RAW_INT is checked in preflight only).
def stale_checked(cfg: PipelineConfig, rc: bool = True, pilot: str = "RC_CHANNELS") -> tuple[str, ...]:
    # ecf: the filter's inputs (the GPS fix's age is checked on the estimate, ``gps_stale_s``)
    s = [imu_stream(cfg)] if cfg.estimator == "ecf" else ["ATTITUDE_QUATERNION", "LOCAL_POSITION_NED"]
    if cfg.output != OutputMode.ANGLES.value and rc:
        s.append(pilot)
    return tuple(s)


def altitude_summary(arrays) -> dict:
    """Altitude error RMSE and max (m): against our altitude target (``alt.target_m``, hold
    and auto), else against the altitude at engage (pilot: how far the pilot's altitude moved)."""
    alt = -np.asarray(arrays["p_ned_m"], dtype=float)[:, 2]
    tgt = np.asarray(arrays["alt.target_m"], dtype=float) if "alt.target_m" in arrays else np.full_like(alt, alt[0])
    e = (tgt - alt)[np.isfinite(tgt - alt)]
    if not len(e):
        return {"rmse_altitude_m": None, "max_altitude_error_m": None}
    return {"rmse_altitude_m": float(np.sqrt(np.mean(e ** 2))), "max_altitude_error_m": float(np.abs(e).max())}


def _px4_no_pilot(cfg: PipelineConfig, engage_now: bool) -> str:
    need = []
    if not engage_now:
        need.append("the engage switch")
    if cfg.altitude in ("pilot", "hold"):
        need.append(f"the pilot's throttle (--altitude {cfg.altitude})")
    if cfg.trajectory in ("sticks", "pilot"):
        need.append("the pilot's sticks (--trajectory sticks)")
    return ("this PX4 has no pilot input (no MANUAL_CONTROL stream: no RC and no GCS joystick), so nothing "
            f"gives {' and '.join(need) or 'the session'}: fly --output rates --altitude auto --engage-now")


def _msg_vehicle_time(msg) -> float | None:
    t = getattr(msg, "time_boot_ms", None)
    if t is not None:
        return float(t) * 1e-3
    return None


class Session:
    """Runs one session; ``await Session(opts).run()`` returns a SessionResult whatever happens."""

    def __init__(self, opts: SessionOptions, link_factory=None) -> None:
        self.opts = opts
        self.cfg = opts.pipeline
        self.mode = OutputMode(self.cfg.output)
        self.lockstep = self.cfg.time_base == "lockstep"
        self.phase = Phase.CONNECT
        self.end_reason: EndReason | None = None
        self.detail = ""
        self._link_factory = link_factory
        self.link = None
        self.pipeline: Pipeline | None = None
        self.log = RunLog()
        self.log_dir = Path(opts.log_dir)
        self.tlog_path = self.log_dir / "flight.tlog"
        self.runlog_path = self.log_dir / "controller.npz"
        # per message type: last receipt (link clock) and last vehicle time; counts
        self.last_rx: dict[str, float] = {}
        self.last_vt: dict[str, float] = {}
        self.counts: dict[str, int] = {}
        self.t_vehicle_s = -math.inf
        self.hb_vt = -math.inf  # vehicle time at the last vehicle heartbeat (lockstep)
        self.newest_rx_s = math.nan
        self.rc: tuple[int, ...] | None = None
        self.ticker = None
        self.releases_sent = 0
        self.ticks = 0
        self.t_engage_s = math.nan
        self.switch_high_at_engage = False
        self.preflight: dict[str, Any] = {}
        self._status_next = 0.0
        self._pending: list = []  # messages read by the reader, not yet fed
        self._vt_notified = -math.inf
        self._latest: dict[str, tuple] = {}  # newest message of each type (for the warm-up)
        self._wall_offset = time.time() - time.monotonic()  # fixed for the session
        self.signals = 0  # signals received (a second one ends a landing wait)
        self.landing: dict[str, Any] = {}
        self._stale_limit: dict[str, float] = {}  # per-stream staleness limits other than stale_s

    # -- plumbing ---------------------------------------------------------------------
    def _open_link(self):
        if self._link_factory is not None:
            return self._link_factory(self.tlog_path)
        from sitl_ctl.link.connection import open_link

        return open_link(self.opts.url, source_system=self.opts.sysid, tlog_path=self.tlog_path,
                         signing=self.opts.signing)

    def stop(self, reason: EndReason, detail: str = "") -> None:
        """Ask the session to end (first reason wins)."""
        if self.end_reason is None:
            self.end_reason = reason
            self.detail = detail

    def _ingest(self) -> None:
        """Drain the link and feed every message, in order, to the pipeline and monitors."""
        if self.link is None or self.link.closed:
            return
        for t_rx, msg in self.link.recv_nonblocking():
            tsys = self.link.target_system
            if not tsys or msg.get_srcSystem() != tsys:
                continue  # not (yet) our vehicle
            if self.pipeline is not None and self.pipeline.config.target_system != tsys:
                self.pipeline.set_vehicle_params(self.pipeline.config.vehicle_params, tsys,
                                                 self.link.target_component)
            if (self.pipeline is not None and self.link.vehicle
                    and "auto" in (self.pipeline.config.sensor_timing, self.pipeline.config.imu)):
                self.pipeline.resolve_sensor_timing(self.link.vehicle.autopilot)
                self.cfg = self.pipeline.config
            mtype = msg.get_type()
            self.counts[mtype] = self.counts.get(mtype, 0) + 1
            self.last_rx[mtype] = t_rx
            self.newest_rx_s = t_rx
            vt = _msg_vehicle_time(msg)
            if vt is not None:
                self.last_vt[mtype] = vt
                if vt > self.t_vehicle_s:
                    if self.t_vehicle_s == -math.inf and self.counts.get("HEARTBEAT"):
                        self.hb_vt = vt  # heartbeats seen before the vehicle clock was
                    self.t_vehicle_s = vt
            if self._stream_times is not None and mtype in self._stream_times:
                if not self.lockstep:
                    self._stream_times[mtype].append(t_rx)
                elif vt is not None:
                    self._stream_times[mtype].append(vt)
                elif mtype == "GPS_RAW_INT":
                    self._stream_times[mtype].append(msg.time_usec * 1e-6)
            if mtype == "HEARTBEAT":
                self.hb_vt = self.t_vehicle_s
            elif mtype == "RC_CHANNELS":
                self.rc = tuple(int(getattr(msg, f"chan{i}_raw")) for i in range(1, 19))
                if self._override_watch is not None and self.end_reason is None:
                    why = self._override_watch.seen(self.rc)
                    if why is not None:
                        self.stop(EndReason.FOREIGN_CONTROL, why)
            elif mtype == "GPS_RAW_INT":
                self._gps_fix = int(msg.fix_type)
            self._latest[mtype] = (t_rx, msg)
            if self.pipeline is not None:
                self.pipeline.on_message(t_rx, msg)
        # Lockstep: the embedded vehicle writes a period's streams in one write after the
        # step (sim/vehicle.py, "Lockstep protocol"); a read that brings a newer vehicle
        # time than the last tick saw means that period's batch is in.
        if self.lockstep and self.ticker is not None and self.t_vehicle_s > self._vt_notified:
            self._vt_notified = self.t_vehicle_s
            self.ticker.notify()

    def _send(self, msg, t_wall_s: float | None = None) -> None:
        self.link.send(msg, t_wall_s)

    def _notice(self, text: str) -> None:
        if self.opts.notice is not None:
            self.opts.notice(text)

    def _status(self, text: str) -> None:
        if self.opts.status is None:
            return
        now = time.monotonic()
        if now >= self._status_next:
            self._status_next = now + 0.5
            self.opts.status(text)

    def _now_rx(self) -> float:
        return time.monotonic()

    # -- failsafe clocks ----------------------------------------------------------------
    def _age(self, mtype: str) -> float:
        if self.lockstep:
            vt = self.last_vt.get(mtype)
            return math.inf if vt is None else self.t_vehicle_s - vt
        t = self.last_rx.get(mtype)
        return math.inf if t is None else self._now_rx() - t

    def _heartbeat_age(self) -> float:
        if self.lockstep:
            return self.t_vehicle_s - self.hb_vt
        t = self.link.last_heartbeat_rx_s
        return math.inf if t is None else self._now_rx() - t

    def _switch_high(self) -> bool:
        ch = self.opts.engage_channel
        return self.rc is not None and len(self.rc) >= ch and self.rc[ch - 1] >= self.opts.engage_threshold_us

    # -- phases -------------------------------------------------------------------------
    async def _step_vehicle(self, msg=None) -> bool:
        """Lockstep: send one tick message (``msg``, or TIMESYNC tc1 = 0) and wait until the
        batch of the period it starts has arrived (a newer vehicle time). Exactly one tick
        message per batch, so the number of steps never depends on wall-clock timing."""
        from sitl_ctl.link.connection import mavlink

        vt0 = self.t_vehicle_s
        self._send(msg if msg is not None else mavlink.MAVLink_timesync_message(0, 0))
        return await self._await_vehicle_time(vt0)

    async def _await_vehicle_time(self, vt0: float) -> bool:
        """Wait (ticker) until the vehicle's clock has passed ``vt0``; False on silence."""
        if self.t_vehicle_s > vt0 + 1e-9:
            self.ticker.mark_ready()  # already in: the tick is due now
        while self.t_vehicle_s <= vt0 + 1e-9:  # (also after the end: the release steps too)
            await self.ticker.wait()
            self._ingest()
            if self.ticker.timed_out and self.t_vehicle_s <= vt0 + 1e-9:
                return False
        return True

    async def _pace(self, seconds: float, until: Callable[[], bool] | None = None) -> bool:
        """Let ``seconds`` pass (vehicle time in lockstep), ingesting; True if ``until`` held.

        Lockstep: before any stream flows (no vehicle clock yet) nothing is stepped -- the
        embedded vehicle answers commands and parameters without advancing and sends a
        liveness heartbeat on the wall clock -- so a session's step count, and with it the
        whole flight, is a function of the commands alone.
        """
        if self.lockstep:
            t_end = None
            t_wall_end = time.monotonic() + seconds + self.opts.lockstep_timeout_s
            while self.end_reason is None:
                self._ingest()
                if until is not None and until():
                    return True
                if not self._streams_requested:
                    if time.monotonic() > t_wall_end:
                        return False
                    await asyncio.sleep(0.005)
                    continue
                if t_end is None and math.isfinite(self.t_vehicle_s):
                    t_end = self.t_vehicle_s + seconds
                if t_end is not None and self.t_vehicle_s >= t_end - 1e-9:
                    return False
                if not await self._step_vehicle():
                    self.stop(EndReason.LINK_LOST, f"lockstep vehicle silent for {self.opts.lockstep_timeout_s:g} s")
            return False
        t_end = time.monotonic() + seconds
        while self.end_reason is None and time.monotonic() < t_end:
            self._ingest()
            if until is not None and until():
                return True
            await asyncio.sleep(0.01)
        return False

    async def _preflight(self) -> None:
        link = self.link
        info = link.vehicle
        self.preflight["vehicle"] = info.describe()
        if info.type_name not in ("QUADROTOR",):
            raise PreflightError(f"vehicle is a {info.type_name}, this controller flies a quadrotor")
        params: dict[str, float] = {}
        if info.is_ardupilot:
            from sitl_ctl.link.params import ParamClient

            pc = ParamClient(link)
            names = ["ANGLE_MAX", "RC_OVERRIDE_TIME", "GUID_OPTIONS", "SCHED_LOOP_RATE", "PILOT_Y_RATE",
                     "PILOT_Y_EXPO", "RCMAP_ROLL", "RCMAP_PITCH", "RCMAP_THROTTLE", "RCMAP_YAW",
                     "MOT_THST_HOVER",  # rates: stick -> thrust by ArduCopter's curve (outputs.py)
                     "PILOT_SPEED_UP", "PILOT_SPEED_DN", "THR_DZ"]  # --altitude hold (control/altitude.py)
            params.update({k: v for k, v in (await pc.read_many_async(names, 0.3, 2)).items() if v is not None})
            rmap = [int(params.get(f"RCMAP_{a}", d)) for a, d in (("ROLL", 1), ("PITCH", 2), ("THROTTLE", 3), ("YAW", 4))]
            more = [f"RC{ch}_{s}" for ch in sorted(set(rmap)) for s in ("MIN", "TRIM", "MAX", "DZ", "REVERSED")]
            if self.mode is OutputMode.MOTORS:
                more += [f"SERVO{i}_FUNCTION" for i in range(1, 5)]
            params.update({k: v for k, v in (await pc.read_many_async(more, 0.3, 2)).items() if v is not None})
            if self.mode is OutputMode.MOTORS:
                if self.opts.motors_handover:
                    # Outputs 1..4 follow RC 9..12 from engage to release (link/ardupilot_motors.py)
                    from sitl_ctl.link.ardupilot_motors import HandoverError, handover_plan

                    try:
                        plan = handover_plan(params)
                    except HandoverError as exc:
                        raise PreflightError(str(exc)) from None
                    if plan:
                        for i in range(1, 5):
                            params[f"SERVO{i}_FUNCTION"] = 58.0 + i  # RCIN9..12, what the pipeline drives
                        if not self.cfg.dry_run:  # a dry run sends nothing and switches nothing
                            self._servo_restore = plan
            sysid = await pc.read_first_async(("MAV_GCS_SYSID", "SYSID_MYGCS"), 0.5, 2)
            if sysid is None:
                raise PreflightError("could not read MAV_GCS_SYSID / SYSID_MYGCS: cannot tell whether the vehicle "
                                     "accepts our RC overrides")
            params[sysid[0]] = sysid[1]
            if int(sysid[1]) != self.opts.sysid and self.mode is not OutputMode.RATES:
                raise PreflightError(f"{sysid[0]} = {int(sysid[1])} but we send as system id {self.opts.sysid}: "
                                     f"ArduPilot would ignore our overrides (use --sysid {int(sysid[1])})")
            if "ANGLE_MAX" not in params:
                raise PreflightError("could not read ANGLE_MAX: the angle scale of the sticks is unknown")
        elif info.is_px4:
            if self.mode is OutputMode.ANGLES:
                # PX4 does fly ALTCTL from our MANUAL_CONTROL, but then counts that stream as its
                # RC: when it stops (every release, or sitl-ctl dying) PX4 flies its RC-loss
                # failsafe, even from LOITER (seen: RTL 6 s after the last MANUAL_CONTROL).
                raise PreflightError("angles on PX4 would be MANUAL_CONTROL sticks in ALTCTL, which PX4 takes as "
                                     "its RC: every release would end in its RC-loss failsafe (NAV_RCL_ACT, RTL by "
                                     "default). Use --output rates --altitude auto (OFFBOARD)")
            if self.mode is not OutputMode.RATES:
                raise PreflightError("PX4 takes no RC_CHANNELS_OVERRIDE for flight: use --output rates (offboard)")
            from sitl_ctl.link.params import ParamClient
            from sitl_ctl.link.px4 import OFFBOARD_PARAMS, offboard_report

            pc = ParamClient(link)
            params.update({k: v for k, v in (await pc.read_many_async(OFFBOARD_PARAMS, 0.5, 2)).items()
                           if v is not None})
            self.preflight["px4_offboard"] = offboard_report(params).text
            loss_s = max(float(params.get("COM_OF_LOSS_T", 1.0)), 1e-3)
            if self.cfg.rate_hz < max(2.0, 4.0 / loss_s):  # PX4's proof of life: > 2 Hz, and
                raise PreflightError(  # four setpoints inside COM_OF_LOSS_T
                    f"--rate {self.cfg.rate_hz:g} Hz is too slow for OFFBOARD (PX4 wants > 2 Hz and leaves after "
                    f"COM_OF_LOSS_T = {loss_s:g} s without a setpoint)")
        else:
            raise PreflightError(f"unsupported autopilot {info.autopilot!r}")
        self.preflight["params"] = dict(params)
        if self.mode is OutputMode.RATES:
            check_rates_allowed(info.autopilot, params)
        if self.opts.takeoff_m is not None:  # after the checks above: never take off to refuse
            await self._takeoff(params)
            info = link.vehicle
        # flight mode
        allowed = _ARDUCOPTER_MODES[self.mode] if info.is_ardupilot else None
        if allowed is not None and info.custom_mode not in allowed:
            if self.opts.set_mode:
                ack = await link.command_long_async(
                    176, (1, _PREFERRED_MODE[self.mode]), 1.0, 3)  # MAV_CMD_DO_SET_MODE, custom mode enabled
                # HEARTBEAT comes at 1 Hz: the new mode shows up to a second after the ACK
                await self._pace(1.5, lambda: link.vehicle.custom_mode in allowed)
                if link.vehicle.custom_mode not in allowed:
                    raise PreflightError(f"vehicle refused mode {allowed[_PREFERRED_MODE[self.mode]]} (ack {ack})")
            else:
                raise PreflightError(f"vehicle is in {info.mode_name}; the {self.mode.value} output flies in "
                                     f"{' or '.join(allowed.values())}")
        # streams
        max_hz = 0.8 * params.get("SCHED_LOOP_RATE", 400.0) if info.is_ardupilot else math.inf
        self._rc = needs_rc(self.cfg, self.opts.engage_now)
        self._pilot = "MANUAL_CONTROL" if info.is_px4 else "RC_CHANNELS"
        if info.is_px4 and not self.opts.engage_now:
            raise PreflightError("on PX4 engage with --engage-now: the engage switch is an RC channel, and PX4 "
                                 "passes on only its pilot's sticks (MANUAL_CONTROL)")
        streams = needed_streams(self.cfg, max_hz, self._rc, self._pilot)
        from sitl_ctl.link.connection import mavlink

        for name, hz in streams.items():
            msg_id = getattr(mavlink, f"MAVLINK_MSG_ID_{name}")
            ack = await link.set_message_interval_async(msg_id, hz, 1.0, 3)
            if not getattr(ack, "accepted", True):
                raise PreflightError(f"vehicle refused SET_MESSAGE_INTERVAL for {name} at {hz:g} Hz ({ack})")
        self._streams_requested = True
        # Rate of each stream over the check window: (n - 1) / (last - first) on the vehicle's
        # clock in lockstep (GPS_RAW_INT: time_usec), on the receive clock in real time.
        self._stream_times = {n: [] for n in streams}
        await self._pace(self.opts.stream_check_s + 0.2)
        times, self._stream_times = self._stream_times, None
        rates = {n: ((len(ts) - 1) / (ts[-1] - ts[0]) if len(ts) > 1 and ts[-1] > ts[0] else 0.0)
                 for n, ts in times.items()}
        self.preflight["stream_hz"] = {n: round(v, 1) for n, v in rates.items()}
        self.preflight["stream_hz_requested"] = streams
        # PX4 passes its pilot input on as it arrives (a joystick's rate): there it must flow
        # (>= 5 Hz), and it is stale after PX4's own manual-control loss time, COM_RC_LOSS_T.
        need = {n: (min(0.7 * hz, 5.0) if n == "MANUAL_CONTROL" else 0.7 * hz) for n, hz in streams.items()}
        if "MANUAL_CONTROL" in streams:
            self._stale_limit["MANUAL_CONTROL"] = max(self.opts.stale_s, params.get("COM_RC_LOSS_T", 0.5))
        slow = [f"{n} {rates[n]:.1f} Hz < {need[n]:.1f}" for n in streams if rates[n] < need[n]]
        if info.is_px4 and any(x.startswith("MANUAL_CONTROL") for x in slow):
            raise PreflightError(_px4_no_pilot(self.cfg, self.opts.engage_now))
        missing = [n for n in streams if not times[n]]
        if missing:
            raise PreflightError(
                f"no {', '.join(missing)} from the vehicle in {self.opts.stream_check_s + 0.2:g} s after asking for "
                f"{'it' if len(missing) == 1 else 'them'} (SET_MESSAGE_INTERVAL accepted); needed for "
                + "; ".join(f"{n}: {stream_purpose(n, self.cfg)}" for n in missing))
        if slow:
            raise PreflightError("streams below 70% of the requested rate: " + "; ".join(slow))
        if self.cfg.estimator == "ecf":
            self._check_compass(imu_stream(self.cfg))
        if self.opts.require_gps:
            fix = self._gps_fix  # newest GPS_RAW_INT fix_type
            if fix is None or fix < 3:
                raise PreflightError(f"no 3D GPS fix (fix_type {fix}); a position controller needs one")
            self.preflight["gps_fix_type"] = fix
        self.pipeline.set_vehicle_params(params, link.target_system, link.target_component,
                                         "px4" if info.is_px4 else "ardupilot")
        self.cfg = self.pipeline.config

    def _check_compass(self, imu: str) -> None:
        """The ECF's heading needs the compass the IMU message carries ([27]'s magnetometer)."""
        latest = self._latest.get(imu)
        if latest is None:
            return
        m = latest[1]
        mag = [float(getattr(m, k)) for k in ("xmag", "ymag", "zmag")]
        if not all(math.isfinite(v) for v in mag) or all(v == 0.0 for v in mag):
            raise PreflightError(f"{imu} carries no magnetometer (xmag, ymag, zmag = {mag}): --estimator ecf "
                                 "needs the vehicle's compass for its heading")

    _gps_fix: int | None = None
    _override_watch = None  # runtime.failsafe.ForeignOverrideWatch while we override RC (angles)
    _servo_restore: dict | None = None
    _servo_taken = False  # motors: SERVO1..4_FUNCTION switched to RC passthrough, not yet restored
    _rc = True
    _pilot = "RC_CHANNELS"  # the message with the pilot's sticks (PX4: MANUAL_CONTROL)
    _offboard = None  # PX4: the OFFBOARD handover (sitl_ctl.link.px4)

    async def _enter_offboard(self) -> None:
        """PX4: stream the neutral setpoint, switch to OFFBOARD, see the ACK (link/px4.py)."""
        from sitl_ctl.link.px4 import OffboardError, OffboardHandover
        from sitl_ctl.runtime.outputs import yaw_of

        def yaw():
            est = self.pipeline.estimator
            att = getattr(est, "att", None)
            return yaw_of(att.q) if att is not None else math.nan

        self._offboard = OffboardHandover(self.link, yaw,
                                          self.cfg.vehicle_params.get("MPC_THR_HOVER", 0.5))
        try:
            await self._offboard.enter()
        except OffboardError as exc:
            self.stop(EndReason.PREFLIGHT_FAILED, str(exc))
        self.preflight["offboard_ack_s"] = (None if self._offboard.t_switch is None
                                            else round(time.monotonic() - self._offboard.t_switch, 3))

    async def _takeoff(self, params: dict) -> None:
        """GUIDED takeoff; for ALT_HOLD also wait for the pilot's throttle in its hold band:
        ArduCopter arms only at idle throttle, and ALT_HOLD entered with the stick there
        descends (the vehicle waits in GUIDED, holding its position, meanwhile)."""
        from sitl_ctl.link import ardupilot_flight as af
        from sitl_ctl.link.params import ParamClient

        def ended() -> bool:  # a signal (Ctrl-C) while waiting
            return self.end_reason is not None

        try:
            self.preflight["takeoff"] = await af.takeoff(self.link, self.opts.takeoff_m, abort=ended,
                                                         ready_timeout_s=self.opts.ready_timeout_s, say=self._notice)
        except af.TakeoffError as exc:
            raise PreflightError(str(exc)) from None
        if _PREFERRED_MODE[self.mode] != 2:
            return
        ch = int(params.get("RCMAP_THROTTLE", 3))
        thr_dz = await ParamClient(self.link).read_async("THR_DZ", 0.3, 2)
        band = af.throttle_hold_band_us(params.get(f"RC{ch}_MIN", 1000.0), params.get(f"RC{ch}_MAX", 2000.0),
                                        100.0 if thr_dz is None else thr_dz)
        self._notice(f"takeoff: holding in GUIDED; centre the throttle (RC{ch} {band[0]:.0f}..{band[1]:.0f} us) "
                  f"to go on in ALT_HOLD")
        try:
            ok, pwm = await af.wait_throttle_centred(self.link, band, self.opts.engage_timeout_s, ch, ended)
        except af.TakeoffError as exc:
            raise PreflightError(str(exc)) from None
        if not ok:
            raise PreflightError(f"the pilot's throttle (RC{ch}) reads {pwm} us, outside ALT_HOLD's hold band "
                                 f"{band[0]:.0f}..{band[1]:.0f} us: ALT_HOLD would climb or sink; the vehicle "
                                 f"stays in GUIDED")

    async def _land(self) -> dict:
        """LAND and wait for the disarm; a second signal (Ctrl-C again) ends the wait, not the landing."""
        from sitl_ctl.link.ardupilot_flight import land

        v = self.link.vehicle
        if v is None or not v.armed:
            return {}  # nothing to land (never armed, or refused to)
        if not v.is_ardupilot:
            return {"disarmed": False, "note": "--land is ArduCopter's LAND mode; not sent"}
        self._notice("land: LAND, waiting for the touchdown and disarm (Ctrl-C again stops waiting)")
        try:
            return await land(self.link, self.opts.land_timeout_s, abort=lambda: self.signals >= 2)
        except Exception as exc:  # a dead link: the vehicle is in whatever mode it was
            return {"disarmed": False, "note": f"LAND not sent: {type(exc).__name__}: {exc}"}

    def _on_signal(self, reason: EndReason, detail: str) -> None:
        self.signals += 1
        self.stop(reason, detail)

    _stream_times: dict | None = None
    _streams_requested = False

    async def run(self) -> SessionResult:
        loop = asyncio.get_running_loop()
        installed = []
        for sig, reason in ((signal.SIGINT, EndReason.SIGINT), (signal.SIGTERM, EndReason.SIGTERM),
                            (signal.SIGHUP, EndReason.SIGHUP), (signal.SIGQUIT, EndReason.SIGQUIT)):
            try:
                loop.add_signal_handler(sig, self._on_signal, reason, f"received {sig.name}")
                installed.append(sig)
            except (NotImplementedError, RuntimeError, ValueError):
                pass
        claim_log_dir(self.log_dir, self.opts.overwrite)
        self._checkpoint_every = max(1, int(round(self.cfg.rate_hz)))
        # Written now so that a session killed outright still leaves its configuration.
        self.log.meta.update({"kind": "fly", "pipeline": self.cfg.to_dict(), "tlog": str(self.tlog_path)})
        self._write_summary(None, "running (a session that did not finish: killed, or the machine stopped)", {})
        self.ticker = (LockstepTicker(self.cfg.rate_hz, timeout_s=self.opts.lockstep_timeout_s) if self.lockstep
                       else WallClockTicker(self.cfg.rate_hz))
        reader_fd = None
        try:
            self.phase = Phase.CONNECT
            # Built before the first message so that it sees every input a replay will.
            self.pipeline = Pipeline(self.cfg)
            if self.cfg.estimator == "ecf":  # before any stream: see warm_kernels
                from sitl_ctl.estimation.estimator import warm_kernels

                with _speak_if_slow(self._notice, "loading the estimator's compiled kernels"):
                    warm_kernels()
            self._notice(f"connecting to {self.opts.url}; waiting for the vehicle's heartbeat (10 s)")
            self.link = self._open_link()
            reader_fd = self.link.fileno()
            if reader_fd is not None:  # read on arrival: receipt times are true arrival times
                loop.add_reader(reader_fd, self._on_readable)
            try:
                if self.lockstep:
                    # the vehicle is paused until we speak: step it while waiting
                    await self._pace(10.0, lambda: self.link.vehicle is not None)
                    if self.link.vehicle is None:
                        raise PreflightError("no vehicle heartbeat within 10 s" + self.link.silence_hint())
                else:
                    await self.link.wait_heartbeat_async(10.0)
                self.phase = Phase.PREFLIGHT
                self._notice(f"vehicle {self.link.vehicle.describe() if self.link.vehicle else '?'}; preflight: "
                             "type and mode, parameters, stream rates, GPS fix")
                await self._preflight()
            except (PreflightError, OutputError) as exc:
                self.stop(EndReason.PREFLIGHT_FAILED, str(exc))
            except Exception as exc:  # link timeouts and the like
                self.stop(EndReason.PREFLIGHT_FAILED, f"{type(exc).__name__}: {exc}")
            if self.end_reason is None:
                self.phase = Phase.WAIT
                if not self.opts.engage_now:
                    ok = await self._wait_for_switch()
                    if not ok:
                        self.stop(EndReason.NOT_ENGAGED, f"engage switch (channel {self.opts.engage_channel}) "
                                                         f"not high within {self.opts.engage_timeout_s:g} s")
            if self.end_reason is None:
                self.phase = Phase.CONTROL
                with _speak_if_slow(self._notice, "compiling the controller and estimator kernels (first run "
                                                  "after an install; cached afterwards)"):
                    self._warm_up()
                if self.link.vehicle.is_px4 and not self.cfg.dry_run:
                    await self._enter_offboard()
                if self._servo_restore:
                    await self._take_motors()
                with realtime_priority(self.opts.realtime) as rt:
                    self.preflight["realtime"] = rt.active if not rt.error else rt.error
                    await self._control()
        except Exception as exc:  # anything unforeseen still releases and closes
            from sitl_ctl.link.connection import LinkError

            if isinstance(exc, (LinkError, OSError)) and self.phase is Phase.CONNECT:
                self.stop(EndReason.PREFLIGHT_FAILED, str(exc))  # refused, no such device, no route
            else:
                self.stop(EndReason.EXCEPTION, f"{type(exc).__name__}: {exc}")
        finally:
            try:
                if self.link is not None and not self.link.closed and self.phase in (Phase.CONTROL, Phase.WAIT):
                    self.phase = Phase.RELEASE
                    await self._release()
                if self.opts.land and self.link is not None and not self.link.closed:
                    self.landing = await self._land()
            finally:
                if reader_fd is not None:
                    try:
                        loop.remove_reader(reader_fd)
                    except Exception:
                        pass
                for sig in installed:
                    loop.remove_signal_handler(sig)
                result = self._finish()
        return result

    async def _wait_for_switch(self) -> bool:
        """WAIT: until the engage switch is high, saying so at the start and every
        ``notice_every_s`` while it lasts (with the channel's value), within engage_timeout_s."""
        opts = self.opts
        ch = opts.engage_channel
        self._notice(f"waiting for RC{ch} high (>= {opts.engage_threshold_us} us) to engage: flip the switch, "
                     f"or use --engage-now on SITL (giving up after {opts.engage_timeout_s:g} s)")
        t0 = time.monotonic()
        left = opts.engage_timeout_s
        while left > 0 and self.end_reason is None:
            if await self._pace(min(opts.notice_every_s, left), self._switch_high):
                self._notice(f"RC{ch} high: engaging")
                return True
            left = opts.engage_timeout_s - (time.monotonic() - t0) if not self.lockstep else left - opts.notice_every_s
            if left > 0:
                val = self.rc[ch - 1] if self.rc is not None and len(self.rc) >= ch else None
                self._notice(f"  still waiting for RC{ch} high: RC{ch} = {'no RC_CHANNELS yet' if val is None else f'{val} us'}, "
                             f"{opts.engage_timeout_s - left:.0f} of {opts.engage_timeout_s:g} s")
        return False

    def _warm_up(self) -> None:
        """One throwaway tick on a copy of the pipeline, so that the first real tick does not
        pay numba's compile and first-call costs (~0.5 s): in real time those would be
        overruns. The copy is discarded; the session's pipeline has not ticked."""
        try:
            scratch = Pipeline(self.pipeline.config)
            for t_rx, m in sorted(self._latest.values(), key=lambda tm: tm[0]):
                scratch.on_message(t_rx, m)
            scratch.tick(0.0)
        except Exception:
            pass  # the real tick will say what is wrong

    def _on_readable(self) -> None:
        self._ingest()

    async def _control(self) -> None:
        from sitl_ctl.link.connection import mavlink

        opts, pipe, ticker = self.opts, self.pipeline, self.ticker
        self.switch_high_at_engage = self._switch_high()
        if self.cfg.output == OutputMode.ANGLES.value and not self.cfg.dry_run:
            from sitl_ctl.runtime.failsafe import ForeignOverrideWatch

            self._override_watch = ForeignOverrideWatch()
        checked = stale_checked(self.cfg, self._rc, self._pilot)
        engaged_vt = self.t_vehicle_s
        t_fault = None
        self._ingest()  # drain what piled up during the warm-up before the grid starts
        ticker.start()
        vt_sent = -math.inf  # lockstep: vehicle time when our last tick message went out
        while self.end_reason is None:
            if self.lockstep:
                # the first tick runs on the batch already in; then one batch per tick message
                if not await self._await_vehicle_time(vt_sent):
                    self.stop(EndReason.LINK_LOST, f"lockstep vehicle silent for {opts.lockstep_timeout_s:g} s")
                    break
                vt_sent = self.t_vehicle_s
            else:
                prev_wake = ticker.wake_s
                await ticker.wait()
                # Our own process stalled (SIGSTOP, swap, a blocking call): what it drains now
                # looks fresh but the commands it sent meanwhile were stale.
                if ticker.wake_s - prev_wake > opts.stale_s:
                    self.stop(EndReason.STALLED, f"our loop stalled for {ticker.wake_s - prev_wake:.3f} s "
                                                 f"(> {opts.stale_s:g} s)")
                    break
            self._ingest()
            # failsafes that do not need the tick
            # Lost = nothing for heartbeat_timeout_s past the due time of the next 1 Hz beat.
            hb = self._heartbeat_age()
            if hb > opts.heartbeat_timeout_s + HEARTBEAT_PERIOD_S:
                self.stop(EndReason.HEARTBEAT_LOST, f"no vehicle heartbeat for {hb:.2f} s "
                                                    f"(t_v {self.t_vehicle_s:.3f}, last at {self.hb_vt:.3f})")
                break
            stale = [(n, self._age(n)) for n in checked if self._age(n) > self._stale_limit.get(n, opts.stale_s)]
            if stale:
                self.stop(EndReason.STALE_STREAM, ", ".join(f"{n} {a:.3f} s old" for n, a in stale))
                break
            why = self._offboard.left_offboard() if self._offboard is not None else None
            if why:
                self.stop(EndReason.SWITCH, why)
                break
            if opts.engage_now is False or self.switch_high_at_engage:
                if not self._switch_high():
                    self.stop(EndReason.SWITCH, f"engage switch (channel {opts.engage_channel}) low")
                    break
            # The tick time: wall-clock microseconds (the tlog's resolution), taken from the
            # monotonic wake time plus one offset fixed at start (no NTP steps inside a
            # session); the command is stamped in the tlog with exactly this value, so replay
            # reads t_us back and computes with t_us / 1e6, the same float.
            t_us = int(round((self._wall_offset + ticker.wake_s) * 1e6))
            t_tick = t_us / 1e6
            try:
                res = pipe.tick(t_tick)
                if opts.inject_fault and res.row["t_s"] - pipe.t_engage_s >= 1.0:
                    t_fault = opts.inject_fault
                    if t_fault == "nan":
                        raise TickError("injected NaN (test)")
                    raise RuntimeError("injected exception (test)")
            except TickError as exc:
                self.stop(EndReason.NAN, str(exc))
                ticker.done()
                break
            except Exception as exc:
                self.stop(EndReason.EXCEPTION, f"{type(exc).__name__}: {exc}")
                ticker.done()
                break
            if not self.cfg.dry_run:
                for m in res.messages:
                    self._send(m, (t_us + 0.5) / 1e6)  # int(stamp * 1e6) == t_us in the tlog
                    if self._override_watch is not None and m.get_type() == "RC_CHANNELS_OVERRIDE":
                        self._override_watch.sent([getattr(m, f"chan{i}_raw") for i in range(1, 9)])
            elif self.lockstep:
                self._send(mavlink.MAVLink_timesync_message(0, 0))
            t_sent = time.monotonic()
            latency = t_sent - self.newest_rx_s if math.isfinite(self.newest_rx_s) else math.nan
            ticker.done(latency)
            self.ticks += 1
            row = res.row
            row["loop.deadline_s"] = ticker.deadline_s
            row["loop.jitter_s"] = ticker.wake_s - ticker.deadline_s
            row["loop.latency_s"] = latency
            row["loop.compute_s"] = t_sent - ticker.wake_s
            row["loop.tick_wall_s"] = t_tick
            self.log.append(row)
            if self.ticks % self._checkpoint_every == 0:
                self.log.checkpoint(self.runlog_path)  # a killed session loses at most ~1 s of rows
            elapsed = row["t_s"] - pipe.t_engage_s
            age_gps = res.state.ages_s.get("gps", 0.0) if self.cfg.estimator == "ecf" else 0.0
            if age_gps > opts.gps_stale_s:
                self.stop(EndReason.STALE_STREAM, f"GPS fix in the estimate {age_gps:.3f} s old")
                break
            if res.horizontal_error_m > opts.max_error_m:
                self.stop(EndReason.TRACKING_ERROR, f"horizontal error {res.horizontal_error_m:.2f} m > "
                                                    f"{opts.max_error_m:g} m")
                break
            if elapsed >= opts.duration_s - 1e-9:
                self.stop(EndReason.DURATION, f"{opts.duration_s:g} s flown")
                break
            self._status(f"t {elapsed:5.1f}/{opts.duration_s:g} s  err {res.horizontal_error_m:5.2f} m  "
                         f"tilt {math.degrees(math.acos(max(-1, min(1, 1 - 2 * (res.state.q[1]**2 + res.state.q[2]**2))))):4.1f} deg  "
                         f"ticks {self.ticks}  overruns {ticker.stats.overruns}")

    async def _release(self) -> None:
        """Release every override at once and keep releasing for ``release_s``."""
        from sitl_ctl.link.connection import mavlink

        if self._offboard is not None:  # PX4: out of OFFBOARD into a holding mode, seen on the vehicle
            try:
                said = await self._offboard.release()
            except Exception as exc:
                said = f"release interrupted: {type(exc).__name__}: {exc}"
            self.detail += f"; {said}"
            self.preflight["released_to"] = self._offboard.released_to
            self.preflight["offboard_seen_after_s"] = self._offboard.switch_s
            return
        if self._servo_taken:  # motors: the mixer's outputs back first, then our override released
            await self._give_motors_back()
        if self.cfg.dry_run or self.pipeline is None or self.ticks == 0:
            return  # nothing was overridden
        chans = self.pipeline.driven_channels
        if not chans:  # rates: no override was sent; stop the targets, release the sticks anyway
            chans = (1, 2, 4)
        # only the channels we drove: in SITL the pilot's throttle is itself an RC3 override
        # from our system id, and releasing channel 3 would cut it to RC3's idle reading
        rel = rc_release(self.cfg.target_system, self.cfg.target_component, chans)
        period = 1.0 / self.cfg.rate_hz
        try:
            if self.lockstep:
                # release_s of vehicle time, but never more than release_s + lockstep_timeout_s
                # of wall time: a vehicle whose clock crawls (or a starved machine) must not
                # keep the session here; the first release has gone out either way.
                t_end = self.t_vehicle_s + self.opts.release_s
                t_wall_end = time.monotonic() + self.opts.release_s + self.opts.lockstep_timeout_s
                while self.t_vehicle_s < t_end - 1e-9:
                    self.releases_sent += 1
                    if not await self._step_vehicle(rel):
                        break
                    if time.monotonic() > t_wall_end:
                        self.detail += f" (release stopped after {self.releases_sent} steps: wall-time bound)"
                        break
            else:
                self._send(rel)
                self.releases_sent += 1
                t_end = time.monotonic() + self.opts.release_s
                while time.monotonic() < t_end:
                    await asyncio.sleep(min(period, 0.02))
                    self._ingest()
                    self._send(rel)
                    self.releases_sent += 1
                if self.end_reason in (EndReason.HEARTBEAT_LOST, EndReason.STALE_STREAM):
                    await self._release_until_heard(rel)
                if self.cfg.output == OutputMode.RATES.value and self.link.vehicle is not None \
                        and self.link.vehicle.is_ardupilot:
                    await self._hand_rates_back()
        except Exception as exc:  # a dead link: nothing more can be sent
            self.detail += f" (release interrupted: {type(exc).__name__}: {exc})"

    async def _take_motors(self) -> None:
        """motors: outputs 1..4 onto RC 9..12, held at the model's hover PWM until the first tick."""
        from sitl_ctl.link.ardupilot_motors import take_motors

        v = self.pipeline.vehicle
        hold, _ = self.pipeline.mixer.pwm_from_wrench(v.hover_pwm_set_us, np.zeros(3))
        self._servo_taken = True  # whatever switched must be switched back
        failed = await take_motors(self.link, self._send, [float(x) for x in hold])
        if failed:
            self.stop(EndReason.PREFLIGHT_FAILED, f"motors handover: the vehicle did not confirm {', '.join(failed)}")

    async def _give_motors_back(self) -> None:
        from sitl_ctl.link.ardupilot_motors import give_motors_back

        try:
            failed = await give_motors_back(self.link, self._send, self._servo_restore)
        except Exception as exc:  # a dead link
            failed = [f"{type(exc).__name__}: {exc}"]
        self._servo_taken = bool(failed)
        self.preflight["servo_restored"] = not failed
        self.detail += ("; motors back on the autopilot's mixer (SERVO1..4_FUNCTION restored)" if not failed
                        else f"; SERVO1..4_FUNCTION NOT restored ({', '.join(failed)}): the motors follow RC 9..12")

    async def _hand_rates_back(self) -> None:
        """ArduCopter ``rates``: out of GUIDED_NOGPS into ALT_HOLD, seen on the heartbeat. With
        the attitude targets stopped GUIDED_NOGPS only levels after GUID_TIMEOUT; ALT_HOLD puts
        the pilot's sticks back in charge (mid throttle holds), as PX4 gets LOITER."""
        from sitl_ctl.link.ardupilot import COPTER_MODE_NUMBERS
        from sitl_ctl.link.ardupilot_flight import set_mode

        if self.link.vehicle.custom_mode != COPTER_MODE_NUMBERS["GUIDED_NOGPS"]:
            return  # the pilot (or a failsafe) has already chosen another mode: leave it there
        t0 = time.monotonic()
        ok = await set_mode(self.link, "ALT_HOLD", timeout_s=3.0)
        self.preflight["released_to"] = "ALT_HOLD" if ok else None
        self.detail += (f"; handed back in ALT_HOLD (seen after {time.monotonic() - t0:.2f} s)" if ok
                        else "; ALT_HOLD not confirmed: GUID_TIMEOUT levels and holds")

    async def _release_until_heard(self, rel) -> None:
        """The vehicle went silent, so the release may not have reached it: it sits in a
        buffer (a frozen process, a stalled radio) and ArduCopter SITL drops what is buffered
        on its TCP port when we close first. The vehicle would then fly our last sticks until
        its RC_OVERRIDE_TIME runs out after it wakes. Keep releasing at 10 Hz until the
        vehicle is heard again (then 0.5 s more), for at most ``silent_release_s``; a signal
        ends this wait."""
        t0 = time.monotonic()
        t_end = t0 + self.opts.silent_release_s
        heard = None
        while time.monotonic() < t_end and self.signals == 0:
            await asyncio.sleep(0.1)
            self._ingest()
            self._send(rel)
            self.releases_sent += 1
            if heard is None and self.newest_rx_s > t0:
                heard = time.monotonic() - t0
                t_end = min(t_end, time.monotonic() + 0.5)
        self.detail += (f" (released again until the vehicle was heard, {heard:.1f} s later)" if heard is not None
                        else f" (vehicle still silent after {time.monotonic() - t0:.1f} s more of releases)")

    def _write_summary(self, end_reason: str | None, detail: str, loop_summary: dict) -> None:
        """session.json, atomically (temp file + rename)."""
        path = self.log_dir / "session.json"
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps({"pipeline": self.cfg.to_dict(), "end_reason": end_reason, "detail": detail,
                                   "loop": loop_summary, "preflight": self.preflight, "landing": self.landing,
                                   "link": self.link.security_summary() if self.link is not None else {}},
                                   indent=2, default=str))
        os.replace(tmp, path)

    def _finish(self) -> SessionResult:
        from sitl_ctl.metrics import tracking_summary

        reason = self.end_reason or EndReason.EXCEPTION
        self.log.meta.update({"kind": "fly", "end_reason": reason.value, "end_detail": self.detail,
                              "pipeline": self.cfg.to_dict(), "session": {
                                  "url": self.opts.url, "duration_s": self.opts.duration_s,
                                  "engage_now": self.opts.engage_now, "engage_channel": self.opts.engage_channel,
                                  "sysid": self.opts.sysid, "stale_s": self.opts.stale_s,
                                  "max_error_m": self.opts.max_error_m},
                              "preflight": self.preflight, "tlog": str(self.tlog_path)})
        loop_summary = self.ticker.stats.summary() if self.ticker is not None else {}
        loop_summary["lockstep"] = self.lockstep
        self.log.meta["loop"] = loop_summary
        try:
            if self.link is not None:
                self.link.close()  # flushes and closes the tlog
        except Exception as exc:
            self.detail += f" (link close: {exc})"
        self.log.save(self.runlog_path)
        arrays = self.log.arrays()
        if len(self.log):
            tracking = tracking_summary(arrays, horizontal_only=True)
            tracking.update(altitude_summary(arrays))
            tracking["duration_s"] = float(arrays["t_s"][-1] - arrays["t_s"][0])
        else:
            tracking = {k: None for k in ("rmse_position_m", "final_position_error_m", "max_position_error_m",
                                          "max_tilt_deg")}
            tracking.update({"saturation_fraction": 0.0, "diverged": False, "duration_s": 0.0})
        self._write_summary(reason.value, self.detail, loop_summary)
        veh = self.link.vehicle.describe() if self.link is not None and self.link.vehicle is not None else ""
        return SessionResult(reason.value, self.detail, loop_summary, tracking, str(self.tlog_path),
                             str(self.runlog_path), str(self.log_dir), self.ticks, self.releases_sent, veh,
                             self.cfg.to_dict(), self.preflight, self.landing,
                             self.link.security_summary() if self.link is not None else {})
