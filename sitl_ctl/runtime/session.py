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

Disengage on: the switch going low, a signal (SIGINT, SIGTERM, SIGHUP, SIGQUIT), the
vehicle's heartbeat lost for 1 s, a needed stream older than ``stale_s`` (0.2 s), our loop
stalled longer than that, a NaN or an exception in the tick, the horizontal tracking error
above ``max_error_m``, another party driving what we send, or the duration reached. If the
event loop itself stops running, a watchdog thread sends the release without it. ArduPilot's
own override timeout (RC_OVERRIDE_TIME, default 3 s) is only the second line of defence.

Where things live: this module is the state machine (the phases, engage, disengage,
release, the logs); what each autopilot must say before it is flown is
``sitl_ctl.link.preflight``; the failsafe checks, the watchdog and the foreign-control
watches are ``sitl_ctl.runtime.failsafe``; end reasons and exit codes ``runtime.ending``.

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
from dataclasses import dataclass, field, replace
from enum import Enum
from pathlib import Path
from typing import Any, Callable

import numpy as np

from sitl_ctl.link import preflight as pf
from sitl_ctl.link.encode import rc_release, timesync_request
from sitl_ctl.link.preflight import PreflightError, needed_streams, needs_rc, stale_checked  # noqa: F401
from sitl_ctl.runlog import RunLog
from sitl_ctl.runtime import failsafe as fs
from sitl_ctl.runtime.ending import (EXIT_CODES, EXIT_FAILSAFE, EXIT_INTERRUPTED, EXIT_NOT_STARTED,  # noqa: F401
                                     EXIT_OK, EndReason)
from sitl_ctl.runtime.loop import LockstepTicker, WallClockTicker, frozen_heap, realtime_priority
from sitl_ctl.runtime.outputs import OutputError, OutputMode, check_rates_allowed
from sitl_ctl.runtime.pipeline import Pipeline, PipelineConfig, TickError

__all__ = ["Session", "SessionOptions", "SessionResult", "Phase", "EndReason", "PreflightError", "EXIT_CODES",
           "EXIT_OK", "EXIT_NOT_STARTED", "EXIT_FAILSAFE", "EXIT_INTERRUPTED", "claim_log_dir", "LOG_FILES",
           "altitude_summary", "needed_streams", "needs_rc", "stale_checked"]


# What a session writes into its log directory; a directory holding any of them is a flight.
LOG_FILES = ("flight.tlog", "controller.npz", "controller.npz.partial", "session.json")
CHECKPOINT_S = 0.25  # rows of the run log held in memory between two writes to its partial file
# Reads of the link before the control grid starts (Session._drain_backlog): up to 64 KiB each,
# 4 MiB in all, minutes of an autopilot's streams.
_BACKLOG_READS = 64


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
    max_tilt_deg: float = 60.0  # tilt of the estimated attitude that ends the session (runtime/failsafe.py)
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
    # A hook into the control loop, for tests and diagnostics: called as ``tick_hook(session,
    # result)`` after each tick's computation, before its command goes out. What it raises is a
    # fault in the tick (TickError: ``nan``, anything else: ``exception``); what it blocks blocks
    # the event loop (the watchdog then releases from its own thread).
    tick_hook: Callable[["Session", Any], None] | None = None
    watchdog: bool = True  # release from a thread if the event loop stops running (failsafe.LoopWatchdog)
    # ArduCopter, from the ground: arm in GUIDED and take off to this height (m above home)
    # before switching to the output's mode (link/ardupilot_flight.py); needs set_mode
    takeoff_m: float | None = None
    ready_timeout_s: float = 60.0  # takeoff: wait this long for the EKF position and a 3D fix
    land: bool = False  # at the end, after the release: LAND, and wait for the disarm
    land_timeout_s: float = 120.0
    signing: Any = None  # link.signing.Signing: our frames signed, only the vehicle's signed ones believed
    # motors: engage only once the vehicle is near rest (failsafe.RestLimits says why)
    rest: fs.RestLimits = field(default_factory=fs.RestLimits)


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


ALTITUDE_KEYS = ("p_ned_m", "alt.target_m")  # what altitude_summary reads


def altitude_summary(arrays) -> dict:
    """Altitude error RMSE and max (m): against our altitude target (``alt.target_m``, hold
    and auto), else against the altitude at engage (pilot: how far the pilot's altitude moved)."""
    alt = -np.asarray(arrays["p_ned_m"], dtype=float)[:, 2]
    tgt = np.asarray(arrays["alt.target_m"], dtype=float) if "alt.target_m" in arrays else np.full_like(alt, alt[0])
    e = (tgt - alt)[np.isfinite(tgt - alt)]
    if not len(e):
        return {"rmse_altitude_m": None, "max_altitude_error_m": None}
    return {"rmse_altitude_m": float(np.sqrt(np.mean(e ** 2))), "max_altitude_error_m": float(np.abs(e).max())}


class Session:
    """Runs one session; ``await Session(opts).run()`` returns a SessionResult whatever happens."""

    def __init__(self, opts: SessionOptions, link_factory=None) -> None:
        self.opts = opts
        self.cfg = opts.pipeline
        if self.cfg.estimator == "ecf" and self.cfg.mag_year is None:  # the day of the flight, in session.json
            from sitl_ctl.estimation.magfield import decimal_year

            self.cfg = replace(self.cfg, mag_year=decimal_year(time.time()))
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
        # Sends and reads of the link are made under this lock, so that the watchdog thread
        # never writes into the middle of one of ours.
        self._tx_lock = threading.Lock()
        self._watchdog: fs.LoopWatchdog | None = None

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

    def _ingest(self) -> int:
        """Drain the link and feed every message, in order, to the pipeline and monitors;
        returns how many arrived (one read of the link: a stream read is bounded)."""
        if self.link is None or self.link.closed:
            return 0
        with self._tx_lock:
            received = self.link.recv_nonblocking()
        for t_rx, msg in received:
            if self.end_reason is None:
                why = fs.same_identity(msg, self.link.source_system, self.link.source_component)
                if why is not None:
                    self.stop(EndReason.FOREIGN_CONTROL, why)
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
            vt = fs.vehicle_time_s(msg)
            if vt is not None:
                self.last_vt[mtype] = vt
                if vt > self.t_vehicle_s:
                    if self.t_vehicle_s == -math.inf and self.counts.get("HEARTBEAT"):
                        self.hb_vt = vt  # heartbeats seen before the vehicle clock was
                    self.t_vehicle_s = vt
            if self._stream_times is not None and mtype in self._stream_times:
                ts = pf.stream_time(msg, self.lockstep, t_rx)
                if ts is not None:
                    self._stream_times[mtype].append(ts)
            if mtype == "HEARTBEAT":
                self.hb_vt = self.t_vehicle_s
            elif mtype == "RC_CHANNELS":
                self.rc = fs.rc_report_us(msg)
            elif mtype == "GPS_RAW_INT":
                self._gps_fix = pf.gps_fix_type(msg)
            if self._foreign is not None and self.end_reason is None:
                why = self._foreign.seen_message(msg)
                if why is not None:
                    self.stop(EndReason.FOREIGN_CONTROL, why)
            self._latest[mtype] = (t_rx, msg)
            if self.pipeline is not None:
                self.pipeline.on_message(t_rx, msg)
        # Lockstep: the embedded vehicle writes a period's streams in one write after the
        # step (sim/vehicle.py, "Lockstep protocol"); a read that brings a newer vehicle
        # time than the last tick saw means that period's batch is in.
        if self.lockstep and self.ticker is not None and self.t_vehicle_s > self._vt_notified:
            self._vt_notified = self.t_vehicle_s
            self.ticker.notify()
        return len(received)

    def _drain_backlog(self) -> None:
        """Take in, before the control grid starts, everything the vehicle streamed during the
        warm-up. A first run after an install compiles for seconds, and the stream piles up
        more than one bounded read of the link holds. Left in the socket, it would be parsed
        in the loop's first periods instead: a first tick ~10 ms late (overruns at 400 Hz), and
        RC_CHANNELS reports older than our first command read after it, where they use up the
        foreign-override watch's grace and can end the session as foreign control. The bound
        on the reads stops a link that delivers faster than we parse."""
        for _ in range(_BACKLOG_READS):
            if not self._ingest():
                return

    def _send(self, msg, t_wall_s: float | None = None) -> None:
        with self._tx_lock:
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
        vt0 = self.t_vehicle_s
        self._send(msg if msg is not None else timesync_request(0))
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
        """PREFLIGHT: the autopilot's own policy (link/preflight.py), the flight mode, the
        streams requested and measured, the GPS fix; the vehicle's parameters into the pipeline."""
        link = self.link
        info = link.vehicle
        self.preflight["vehicle"] = info.describe()
        if info.type_name not in ("QUADROTOR",):
            raise PreflightError(f"vehicle is a {info.type_name}, this controller flies a quadrotor")
        if info.system_id == self.opts.sysid:  # our frames would pass for the vehicle's own
            raise PreflightError(f"--sysid {self.opts.sysid} is the vehicle's own system id: our commands and "
                                 "heartbeats would pass for the vehicle's (and its tlog could not tell them apart); "
                                 "use a ground station's id (255, the default, or the vehicle's MAV_GCS_SYSID)")
        if info.is_ardupilot:
            params, restore = await pf.read_ardupilot(link, self.mode, self.opts.sysid, self.opts.motors_handover)
            self._servo_restore = None if self.cfg.dry_run else restore  # a dry run switches nothing
        elif info.is_px4:
            params, self.preflight["px4_offboard"] = await pf.read_px4(link, self.mode, self.cfg.rate_hz)
        else:
            raise PreflightError(f"unsupported autopilot {info.autopilot!r}")
        self.preflight["params"] = dict(params)
        if self.mode is OutputMode.RATES:
            check_rates_allowed(info.autopilot, params)
        if self.opts.takeoff_m is not None:  # after the checks above: never take off to refuse
            await self._takeoff(params)
            info = link.vehicle
        # flight mode
        allowed, why = pf.mode_refusal(info, self.mode)
        if allowed is not None and info.custom_mode not in allowed:
            if not self.opts.set_mode:
                raise PreflightError(why)
            ack, name = await pf.request_mode(link, self.mode)
            await self._pace(1.5, lambda: link.vehicle.custom_mode in allowed)
            if link.vehicle.custom_mode not in allowed:
                raise PreflightError(f"vehicle refused mode {name} (ack {ack})")
        # streams
        max_hz = 0.8 * params.get("SCHED_LOOP_RATE", 400.0) if info.is_ardupilot else math.inf
        self._rc = pf.needs_rc(self.cfg, self.opts.engage_now)
        self._pilot = pf.pilot_message(info.is_px4)
        if info.is_px4 and not self.opts.engage_now:
            raise PreflightError("on PX4 engage with --engage-now: the engage switch is an RC channel, and PX4 "
                                 "passes on only its pilot's sticks (MANUAL_CONTROL)")
        streams = pf.needed_streams(self.cfg, max_hz, self._rc, self._pilot)
        await pf.request_streams(link, streams)
        optional = pf.watch_streams(self.cfg)
        if optional:
            accepted = await pf.request_optional_streams(link, optional)
            self.preflight["watch_streams"] = {n: n in accepted for n in optional}
            streams = {**streams, **accepted}
        self._streams_requested = True
        self._stream_times = {n: [] for n in streams}
        await self._pace(self.opts.stream_check_s + 0.2)
        times, self._stream_times = self._stream_times, None
        rates = pf.stream_rates(times)
        self.preflight["stream_hz"] = {n: round(v, 1) for n, v in rates.items()}
        self.preflight["stream_hz_requested"] = streams
        self._stale_limit.update(pf.stream_requirements(streams, rates, params, self.opts.stale_s, info.is_px4,
                                                        self.cfg, self.opts.engage_now, times,
                                                        self.opts.stream_check_s + 0.2))
        if self.cfg.estimator == "ecf":
            imu = pf.imu_stream(self.cfg)
            latest = self._latest.get(imu)
            pf.check_compass(imu, latest[1] if latest is not None else None)
        if self.opts.require_gps:
            self.preflight["gps_fix_type"] = pf.check_gps(self._gps_fix)  # the newest GPS_RAW_INT's
        self.pipeline.set_vehicle_params(params, link.target_system, link.target_component,
                                         "px4" if info.is_px4 else "ardupilot")
        self.cfg = self.pipeline.config

    _gps_fix: int | None = None
    _foreign = None  # a foreign-control watch (runtime/failsafe.py) while we send commands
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
        """GUIDED takeoff; for ALT_HOLD, and for ``--altitude hold`` (our own climb-rate map of
        the stick, control/altitude.py), also wait for the pilot's throttle in its hold band:
        ArduCopter arms only at idle throttle, and a climb-rate stick left there descends at
        full rate (the vehicle waits in GUIDED, holding its position, meanwhile)."""
        from sitl_ctl.link import ardupilot_flight as af
        from sitl_ctl.link.params import COPTER_DEAD_ZONE_US, rc_channel, rc_map

        def ended() -> bool:  # a signal (Ctrl-C) while waiting
            return self.end_reason is not None

        try:
            self.preflight["takeoff"] = await af.takeoff(self.link, self.opts.takeoff_m, abort=ended,
                                                         ready_timeout_s=self.opts.ready_timeout_s, say=self._notice)
        except af.TakeoffError as exc:
            raise PreflightError(str(exc)) from None
        alt_hold = pf.PREFERRED_MODE[self.mode] == pf.COPTER_MODE_NUMBERS["ALT_HOLD"]
        if not (alt_hold or self.cfg.altitude == "hold"):
            return  # pilot throttle passed through as is, or --altitude auto: the stick is not read
        then = "in ALT_HOLD" if alt_hold else "(--altitude hold: the stick is a climb rate, mid holds)"
        ch = rc_map(params)[2]  # RCMAP_THROTTLE
        cal = rc_channel(params, ch, COPTER_DEAD_ZONE_US["throttle"])  # ArduPilot's defaults where unread
        thr_dz = params.get("THR_DZ")  # read in preflight; ArduCopter's default 100
        band = af.throttle_hold_band_us(cal["MIN"], cal["MAX"], 100.0 if thr_dz is None else thr_dz)
        timeout = self.opts.engage_timeout_s
        self._notice(f"takeoff: holding in GUIDED; centre the throttle (RC{ch} {band[0]:.0f}..{band[1]:.0f} us) "
                     f"to go on {then} (giving up after {timeout:g} s)")
        t0 = time.monotonic()
        try:
            while True:  # in pieces of notice_every_s, saying what the stick reads between them
                left = timeout - (time.monotonic() - t0)
                ok, pwm = await af.wait_throttle_centred(self.link, band, max(0.0, min(self.opts.notice_every_s, left)),
                                                         ch, ended)
                if ok or ended() or time.monotonic() - t0 >= timeout:
                    break
                self._notice(f"  still waiting for the throttle: RC{ch} = "
                             f"{'no RC_CHANNELS yet' if pwm is None else f'{pwm} us'}, "
                             f"{time.monotonic() - t0:.0f} of {timeout:g} s")
        except af.TakeoffError as exc:
            raise PreflightError(str(exc)) from None
        if not ok:
            raise PreflightError(f"the pilot's throttle (RC{ch}) reads {pwm} us, outside the hold band "
                                 f"{band[0]:.0f}..{band[1]:.0f} us: the vehicle would climb or sink; it "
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
        # The run log goes to its partial file in blocks of a quarter second of rows: writing
        # a block takes the loop's time between two ticks, so a block must fit inside one
        # control period at the highest rate (400 Hz), which a second's block does not.
        self._checkpoint_every = max(1, int(round(self.cfg.rate_hz * CHECKPOINT_S)))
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
            if self.end_reason is None and self.pipeline.mode is OutputMode.MOTORS:
                why = await self._wait_at_rest()
                if why is not None:
                    self.stop(EndReason.NOT_ENGAGED, f"motors: the vehicle did not come to rest within "
                                                     f"{self.opts.rest.timeout_s:g} s ({why}): not engaged")
            if self.end_reason is None:
                self.phase = Phase.CONTROL
                with _speak_if_slow(self._notice, "compiling the controller and estimator kernels (first run "
                                                  "after an install; cached afterwards)"):
                    self._warm_up()
                with frozen_heap():
                    if self.link.vehicle.is_px4 and not self.cfg.dry_run:
                        await self._enter_offboard()
                    if self._servo_restore:
                        await self._take_motors()
                    with realtime_priority(self.opts.realtime) as rt:
                        self.preflight["realtime"] = rt.active if not rt.error else rt.error
                        self._start_watchdog()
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
                self._stop_watchdog()
                if self.opts.land and self.link is not None and not self.link.closed:
                    self.landing = await self._land()
            finally:
                self._stop_watchdog()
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

    async def _wait_at_rest(self) -> str | None:
        """WAIT (motors): until the estimate has been inside ``opts.rest`` for its hold time
        (vehicle time), the autopilot still flying its own motors; None then, else what was
        last not at rest after the timeout. Says so when it has to wait."""
        lim = self.opts.rest
        pipe = self.pipeline
        why: str | None = "no attitude or position yet"  # what was last not at rest
        since: float | None = None  # vehicle time the vehicle has been at rest since

        def held() -> bool:
            nonlocal why, since
            if not pipe.ready:
                return False
            st = pipe.estimator.state(pipe.t_vehicle_s)
            why = fs.not_at_rest(st.v_ned_m_s, st.omega_rad_s, st.q, lim)
            if why is not None:
                since = None
                return False
            if since is None:
                since = pipe.t_vehicle_s
            return pipe.t_vehicle_s - since >= lim.hold_s

        self._ingest()
        held()
        t0 = pipe.t_vehicle_s
        if why is not None:
            self._notice(f"motors: waiting for the vehicle to come to rest before engaging ({why}); "
                         f"an engage in motion winds up the adaptive gains (giving up after {lim.timeout_s:g} s)")
        if await self._pace(lim.timeout_s, held):
            waited = pipe.t_vehicle_s - t0 if math.isfinite(t0) else math.nan
            self._notice(f"motors: the vehicle is at rest: engaging (after {waited:.1f} s of vehicle time)")
            return None
        return why or f"not at rest for {lim.hold_s:g} s without a break"

    def _warm_up(self) -> None:
        """Two throwaway ticks on a copy of the pipeline (the engage, then a steady tick, which
        may be the compiled one: ``runtime.compiled_tick``), so that the real ticks do not pay
        numba's compile and first-call costs (~0.5 s): in real time those would be overruns.
        The copy is discarded; the session's pipeline has not ticked."""
        try:
            scratch = Pipeline(self.pipeline.config)
            for t_rx, m in sorted(self._latest.values(), key=lambda tm: tm[0]):
                scratch.on_message(t_rx, m)
            for k in range(2):
                scratch.tick(k * scratch.period_s).row  # the row's kernels too (q_to_euler)
        except Exception:
            pass  # the real tick will say what is wrong

    def _on_readable(self) -> None:
        self._ingest()

    def _failsafes(self) -> fs.Failsafes:
        o = self.opts
        limits = fs.FailsafeLimits(o.stale_s, o.heartbeat_timeout_s, o.max_error_m, o.gps_stale_s, self._stale_limit,
                                   o.max_tilt_deg)
        return fs.Failsafes(limits, pf.stale_checked(self.cfg, self._rc, self._pilot))

    def _disengage_reason(self) -> str | None:
        """The state machine's own ends: PX4 out of OFFBOARD, the engage switch low."""
        why = self._offboard.left_offboard() if self._offboard is not None else None
        if why:
            return why
        if self.opts.engage_now is False or self.switch_high_at_engage:
            if not self._switch_high():
                return f"engage switch (channel {self.opts.engage_channel}) low"
        return None

    def _watchdog_tripped(self) -> bool:
        """The watchdog released while the event loop was stuck: end here, send nothing more."""
        w = self._watchdog
        if w is None or not w.fired:
            return False
        self.stop(EndReason.STALLED, f"the event loop did not run for {w.stuck_s:.3f} s (> {w.limit_s:g} s): "
                                     f"the watchdog thread released control ({w.releases} releases sent)")
        return True

    async def _control(self) -> None:
        opts, pipe, ticker = self.opts, self.pipeline, self.ticker
        self.switch_high_at_engage = self._switch_high()
        if not self.cfg.dry_run:
            self._foreign = fs.foreign_control_watch(self.cfg.output, self.link.vehicle.autopilot)
        checks = self._failsafes()
        self._drain_backlog()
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
                trip = checks.loop_stalled(ticker.wake_s - prev_wake)
                if trip:
                    self.stop(*trip)
                    break
            if self._watchdog_tripped():
                break
            self._ingest()
            trip = checks.link(self._heartbeat_age(), self._age,
                               f" (t_v {self.t_vehicle_s:.3f}, last at {self.hb_vt:.3f})")
            if trip:
                self.stop(*trip)
                break
            why = self._disengage_reason()
            if why:
                self.stop(EndReason.SWITCH, why)
                break
            # The tick time: wall-clock microseconds (the tlog's resolution), taken from the
            # monotonic wake time plus one offset fixed at start (no NTP steps inside a
            # session); the command is stamped in the tlog with exactly this value, so replay
            # reads t_us back and computes with t_us / 1e6, the same float.
            t_us = int(round((self._wall_offset + ticker.wake_s) * 1e6))
            t_tick = t_us / 1e6
            try:
                res = pipe.tick(t_tick)
                if opts.tick_hook is not None:
                    opts.tick_hook(self, res)
            except TickError as exc:
                self.stop(EndReason.NAN, str(exc))
                ticker.done()
                break
            except Exception as exc:
                self.stop(EndReason.EXCEPTION, f"{type(exc).__name__}: {exc}")
                ticker.done()
                break
            if self._watchdog_tripped():  # stuck inside the tick: this command is stale
                ticker.done()
                break
            if not self.cfg.dry_run:
                for m in res.messages:
                    self._send(m, (t_us + 0.5) / 1e6)  # int(stamp * 1e6) == t_us in the tlog
                    if self._foreign is not None:
                        self._foreign.sent_message(m)
            elif self.lockstep:
                self._send(timesync_request(0))
            t_sent = time.monotonic()
            latency = t_sent - self.newest_rx_s if math.isfinite(self.newest_rx_s) else math.nan
            ticker.done(latency)
            self.ticks += 1
            if self.ticks == 1 and self._watchdog is not None:
                self._watchdog.arm()  # our first command is out: from now on there is something to release
            row = res.row
            row["loop.deadline_s"] = ticker.deadline_s
            row["loop.jitter_s"] = ticker.wake_s - ticker.deadline_s
            row["loop.latency_s"] = latency
            row["loop.compute_s"] = t_sent - ticker.wake_s
            row["loop.tick_wall_s"] = t_tick
            self.log.append(row)
            if self.ticks % self._checkpoint_every == 0:
                self.log.checkpoint(self.runlog_path)  # a killed session loses at most CHECKPOINT_S of rows
            elapsed = row["t_s"] - pipe.t_engage_s
            trip = checks.result(res.horizontal_error_m,
                                 res.state.ages_s.get("gps", 0.0) if self.cfg.estimator == "ecf" else 0.0, res.state.q)
            if trip:
                self.stop(*trip)
                break
            if elapsed >= opts.duration_s - 1e-9:
                self.stop(EndReason.DURATION, f"{opts.duration_s:g} s flown")
                break
            self._status(f"t {elapsed:5.1f}/{opts.duration_s:g} s  err {res.horizontal_error_m:5.2f} m  "
                         f"tilt {math.degrees(math.acos(max(-1, min(1, 1 - 2 * (res.state.q[1]**2 + res.state.q[2]**2))))):4.1f} deg  "
                         f"ticks {self.ticks}  overruns {ticker.stats.overruns}")

    # -- the watchdog -------------------------------------------------------------------
    def _watchdog_release(self) -> None:
        """From the watchdog thread: the output's release, sent without the event loop. Skipped
        this round if the loop is stuck inside one of its own sends (the lock is held)."""
        link = self.link
        if link is None or link.closed or self.pipeline is None or self.ticks == 0:
            return
        if not self._tx_lock.acquire(timeout=0.05):
            return
        try:
            for m in fs.release_messages(self.cfg.target_system, self.cfg.target_component, self.cfg.output,
                                         link.vehicle.autopilot if link.vehicle is not None else "",
                                         self.pipeline.driven_channels):
                link.send(m)
        finally:
            self._tx_lock.release()

    def _start_watchdog(self) -> None:
        """On the wall clock only: in lockstep the vehicle steps on our ticks alone, so a stuck
        loop freezes it and nothing flies a stale command (a silent loop is a lost link to it)."""
        if self.opts.watchdog and not self.cfg.dry_run and not self.lockstep:
            self._watchdog = fs.LoopWatchdog(self.opts.stale_s, self._watchdog_release).start(
                asyncio.get_running_loop())

    def _stop_watchdog(self) -> None:
        if self._watchdog is not None:
            self._watchdog.stop()

    async def _release(self) -> None:
        """Release every override at once and keep releasing for ``release_s``."""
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
        from sitl_ctl.metrics import TRACKING_KEYS, tracking_summary

        reason = self.end_reason or EndReason.EXCEPTION
        self.log.meta.update({"kind": "fly", "end_reason": reason.value, "end_detail": self.detail,
                              "pipeline": self.cfg.to_dict(), "session": {
                                  "url": self.opts.url, "duration_s": self.opts.duration_s,
                                  "engage_now": self.opts.engage_now, "engage_channel": self.opts.engage_channel,
                                  "sysid": self.opts.sysid, "stale_s": self.opts.stale_s,
                                  "max_error_m": self.opts.max_error_m, "max_tilt_deg": self.opts.max_tilt_deg},
                              "preflight": self.preflight, "tlog": str(self.tlog_path)})
        loop_summary = self.ticker.stats.summary() if self.ticker is not None else {}
        loop_summary["lockstep"] = self.lockstep
        w = self._watchdog
        if w is not None:
            loop_summary["watchdog"] = {"limit_s": w.limit_s, "fired": w.fired, "releases": w.releases,
                                        "stuck_s": None if not w.fired else round(w.stuck_s, 3),
                                        "errors": w.errors}
        self.log.meta["loop"] = loop_summary
        try:
            if self.link is not None:
                self.link.close()  # flushes and closes the tlog
        except Exception as exc:
            self.detail += f" (link close: {exc})"
        self.log.save(self.runlog_path)
        arrays = self.log.arrays(TRACKING_KEYS + ALTITUDE_KEYS)  # only what the metrics read: a long log stays on disk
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
