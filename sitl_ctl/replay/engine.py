"""Replay engine: recorded measurements through the live pipeline, as fast as the machine
goes (``sitl-ctl replay``'s work; the command itself is ``sitl_ctl.replay.cli``).

The pipeline is the runtime's own (``sitl_ctl.runtime.pipeline.Pipeline``): the same
decoding, estimator, controller, output mode and command encoding as ``sitl-ctl fly``, fed
from the tlog instead of a socket. Two ways to tick it:

* ``recorded`` (a ``sitl-ctl fly`` tlog): every command the session sent is in the tlog,
  stamped with its tick time; the replay ticks exactly there, after exactly the messages
  the session had received before it (the determinism rule in ``sitl_ctl.runtime.loop``),
  and compares what it produces with what was sent, byte for byte of the payload. A log
  replayed with the session's own configuration must give ``commands_equal ==
  recorded_commands`` and ``max_abs_command_diff == 0``; with another ``--controller`` or
  ``--gains`` the difference is the answer to "what would that one have done".
* ``rate`` (a log from an autopilot with no sitl_ctl in the loop, e.g. recorded by
  MAVProxy): ticks at ``--rate`` Hz on the log's clock from the first moment the pipeline
  has what it needs, answering "what would this controller have commanded"; the autopilot's
  own attitude estimate (ATTITUDE_QUATERNION, else ATTITUDE) is logged beside ours as
  ``ap.q``/``ap.euler_rad``. Commands found in such a log (a GCS joystick, say) are
  compared with our most recent one (zero-order hold).

``auto`` (the default) picks ``recorded`` when the session's configuration is found beside
the tlog or the log holds commands sent from an onboard-computer component (191, the
id ``sitl-ctl fly`` sends with), ``rate`` otherwise.

Damaged logs are replayed past their damage; ``bad_frames`` and the reader's counters
(``sitl_ctl.replay.tlog``) say what was skipped. A damaged *command* record loses its tick:
in the lockstep time base every later tick then runs one period early (tick k is
t0 + k / rate), so the commands after it differ; in the wall time base only the next
tick's dt differs. A lost vehicle message is simply missing from the estimator's input.
"""
from __future__ import annotations

import json
import math
import struct
import time
from dataclasses import fields as dc_fields
from pathlib import Path
from typing import Any, Callable, Mapping

import click
import numpy as np

from sitl_ctl.control.registry import DEFAULT_CONTROLLER
from sitl_ctl.link.framing import FramePacker
from sitl_ctl.replay.accuracy import JUDGED_TYPES, AttitudeJudge
from sitl_ctl.replay.tlog import HeaderRun, TlogReader, TlogStats, TlogWriter, pymavlink_parse_rate
from sitl_ctl.runtime.outputs import OutputMode

MAV_COMP_ID_ONBOARD_COMPUTER = 191
MSG_RC_CHANNELS_OVERRIDE = 70
MSG_SET_ATTITUDE_TARGET = 82
COMMAND_TYPES = ("RC_CHANNELS_OVERRIDE", "SET_ATTITUDE_TARGET")
SESSION_FILES = ("{stem}.session.json", "{stem}.json", "session.json")


class ReplayError(ValueError):
    """A replay that cannot start (unreadable file, bad configuration)."""


# ---------------------------------------------------------------------------------------
# configuration
# ---------------------------------------------------------------------------------------


def find_session_config(tlog: Path) -> tuple[dict | None, Path | None]:
    """The pipeline configuration written beside a fly session's tlog, if any."""
    for pattern in SESSION_FILES:
        p = tlog.with_name(pattern.format(stem=tlog.stem))
        if p.is_file():
            try:
                data = json.loads(p.read_text())
            except (OSError, ValueError):
                continue
            cfg = _pipeline_section(data)
            if cfg is not None:
                return cfg, p
    return None, None


def _pipeline_section(data: Any) -> dict | None:
    from sitl_ctl.runtime.pipeline import PipelineConfig

    known = {f.name for f in dc_fields(PipelineConfig)}
    if not isinstance(data, Mapping):
        return None
    for key in ("pipeline", "config", "pipeline_config"):
        if isinstance(data.get(key), Mapping):
            return {k: v for k, v in data[key].items() if k in known}
    if {"controller", "output"} & set(data):
        return {k: v for k, v in data.items() if k in known}
    return None


def has_frame(buf: bytes) -> bool:
    """Whether the bytes hold at least one CRC-valid tlog record."""
    return next(iter(TlogReader(buf)), None) is not None


def detect_vehicle(buf: bytes, scan_bytes: int = 4 << 20, autopilot: bool = False):
    """(system, component) of the first autopilot HEARTBEAT in the log's first bytes
    (``autopilot``: and its autopilot, "ardupilot", "px4" or "other")."""
    from sitl_ctl.link.connection import is_vehicle_heartbeat, vehicle_info_from_heartbeat

    for _t, m in TlogReader(buf[:scan_bytes], types=["HEARTBEAT"]):
        if is_vehicle_heartbeat(m):
            ids = (m.get_srcSystem(), m.get_srcComponent())
            return (*ids, vehicle_info_from_heartbeat(m, 0.0).autopilot) if autopilot else ids
    return None


def _has_companion_commands(buf: bytes) -> bool:
    """A v2 RC_CHANNELS_OVERRIDE / SET_ATTITUDE_TARGET from component 191 anywhere in the file.

    A byte search (no parse): compid, msgid (3 bytes LE) with the v2 magic 6 bytes before.
    """
    for mid in (MSG_RC_CHANNELS_OVERRIDE, MSG_SET_ATTITUDE_TARGET):
        pat = bytes((MAV_COMP_ID_ONBOARD_COMPUTER, mid, 0, 0))
        j = buf.find(pat)
        while j >= 0:
            if j >= 6 and buf[j - 6] == 0xFD:
                return True
            j = buf.find(pat, j + 1)
    return False


# What the pipeline's estimator needs before it can tick (for the message when it never can).
_NEEDS = {"autopilot": "ATTITUDE_QUATERNION (or ATTITUDE) and LOCAL_POSITION_NED (or GLOBAL_POSITION_INT)",
          "ecf": "an IMU (SCALED_IMU, RAW_IMU, HIGHRES_IMU or SCALED_IMU2/3) with its compass, and GPS_RAW_INT"}


class _Derive:
    """Streams the pipeline reads, made from the ones an autopilot's log has instead:

    * ATTITUDE_QUATERNION from ATTITUDE: Q from roll, pitch, yaw by (2.28); body rates as
      they are (both messages carry the same rollspeed/pitchspeed/yawspeed);
    * LOCAL_POSITION_NED from GLOBAL_POSITION_INT: flat earth about the first fix
      (``sitl_ctl.geo.ned_from_geodetic``, as ArduPilot's location offsets), down from the
      altitude above mean sea level, velocity from vx, vy, vz (cm/s, NED).

    The derived message carries the source's header (system, component) and time_boot_ms.
    Only made when the log has none of the native message: a log with both is used as is.
    """

    RULES = {"ATTITUDE_QUATERNION": "ATTITUDE", "LOCAL_POSITION_NED": "GLOBAL_POSITION_INT"}

    def __init__(self, make: set[str]) -> None:
        from sitl_ctl.link.connection import mavlink

        self.m = mavlink
        self.make = set(make)
        self.sources = {self.RULES[k] for k in make}
        self.home = None
        self.made = {k: 0 for k in make}
        self.bad = 0

    @classmethod
    def for_log(cls, counter: TlogReader, consumed: set[str]) -> "_Derive | None":
        for _ in counter:  # types=[]: a count of every message type, nothing decoded
            pass
        have = counter.stats.by_type
        make = {k for k, src in cls.RULES.items()
                if k in consumed and src not in consumed and not have.get(k) and have.get(src)}
        return cls(make) if make else None

    def describe(self) -> dict:
        return {k: {"from": self.RULES[k], "messages": self.made[k]} for k in sorted(self.make)} | \
            ({"invalid_sources": self.bad} if self.bad else {})

    def convert(self, msg):
        mt = msg._type
        m = self.m
        try:
            if mt == "ATTITUDE" and "ATTITUDE_QUATERNION" in self.make:
                from sitl_ctl.frames import euler_to_q

                r, p, y = float(msg.roll), float(msg.pitch), float(msg.yaw)
                if not all(map(math.isfinite, (r, p, y, msg.rollspeed, msg.pitchspeed, msg.yawspeed))):
                    self.bad += 1
                    return None
                q = euler_to_q(r, p, y)  # (2.28)
                out = m.MAVLink_attitude_quaternion_message(msg.time_boot_ms, *(float(v) for v in q), msg.rollspeed,
                                                            msg.pitchspeed, msg.yawspeed, [0.0, 0.0, 0.0, 0.0])
                self.made["ATTITUDE_QUATERNION"] += 1
            elif mt == "GLOBAL_POSITION_INT" and "LOCAL_POSITION_NED" in self.make:
                from sitl_ctl.geo import GeoError, ned_from_geodetic

                lat, lon, alt = msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3
                if msg.lat == 0 and msg.lon == 0:  # no fix yet (ArduPilot sends zeros)
                    return None
                try:
                    if self.home is None:
                        self.home = (lat, lon, alt)
                    p = ned_from_geodetic(lat, lon, alt, self.home)
                except GeoError:
                    self.bad += 1
                    return None
                out = m.MAVLink_local_position_ned_message(msg.time_boot_ms, float(p[0]), float(p[1]), float(p[2]),
                                                           msg.vx * 1e-2, msg.vy * 1e-2, msg.vz * 1e-2)
                self.made["LOCAL_POSITION_NED"] += 1
            else:
                return None
        except (TypeError, ValueError, AttributeError, OverflowError):
            self.bad += 1
            return None
        h = out._header
        h.srcSystem, h.srcComponent = msg._header.srcSystem, msg._header.srcComponent
        return out


def consumed_types(dialect=None) -> set[str]:
    """Message names the pipeline's decoder turns into records, plus what the replay reads.

    Found by asking ``sitl_ctl.runtime.pipeline.decode_message`` about an all-zero instance
    of every message in the dialect (one that raises counts as consumed), so the replay
    decodes exactly what the live pipeline would use and only CRC-checks the rest. A
    pipeline that declares ``CONSUMED_TYPES`` itself is taken at its word (plus ours).
    """
    from sitl_ctl.link.framing import FrameDecoder, default_dialect
    from sitl_ctl.runtime import pipeline as pl

    ours = set(COMMAND_TYPES)
    declared = getattr(pl, "CONSUMED_TYPES", None)
    if declared is not None:
        return set(declared) | ours
    d = dialect or default_dialect()
    dec = FrameDecoder(d)
    found = set(ours)
    for mid, cls in d.mavlink_map.items():
        frame = bytes((0xFD, 0, 0, 0, 0, 1, 1, mid & 0xFF, (mid >> 8) & 0xFF, mid >> 16, 0, 0))
        try:
            m = dec.decode(frame, 0, len(frame), 10, 0, 0)
        except Exception:
            found.add(cls.msgname)  # cannot build it: decode it in replays, to be safe
            continue
        try:
            if pl.decode_message(m) is not None:
                found.add(cls.msgname)
        except Exception:
            found.add(cls.msgname)
    return found


# ---------------------------------------------------------------------------------------
# command comparison
# ---------------------------------------------------------------------------------------


def _payload(msg, mav, _pack=FramePacker().pack) -> bytes:
    """The packed payload (what goes on the wire) of a message, without header and CRC."""
    buf = _pack(msg, mav)  # msg.pack(mav), as the link packs it
    hdr = 10 if buf[0] == 0xFD else 6
    return bytes(buf[hdr:-2])


def _recorded_payload(msg) -> bytes:
    """The payload bytes of a decoded message, from its frame (header and CRC off)."""
    buf = bytes(msg.get_msgbuf())
    hdr = 10 if buf[0] == 0xFD else 6
    sig = 13 if hdr == 10 and buf[2] & 1 else 0
    return buf[hdr:len(buf) - 2 - sig]


def command_field_names(mtype: str) -> tuple[str, ...]:
    """Names (with units) of ``_command_values`` for a command message type."""
    if mtype == "RC_CHANNELS_OVERRIDE":
        return tuple(f"ch{i} (µs)" for i in range(1, 19))
    return ("roll rate (rad/s)", "pitch rate (rad/s)", "yaw rate (rad/s)", "thrust (0..1)",
            "q0", "q1", "q2", "q3", "type_mask")


def _command_values(msg) -> np.ndarray:
    """The numbers a command carries, in the message's units (µs, rad/s, 0..1)."""
    if msg.get_type() == "RC_CHANNELS_OVERRIDE":
        return np.array([getattr(msg, f"chan{i}_raw") for i in range(1, 19)], dtype=float)
    return np.array([msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate, msg.thrust,
                     *msg.q, float(msg.type_mask)], dtype=float)


def _f32(msg, mav):
    """The message as the wire carries it (float fields rounded to float32): pack + decode."""
    return mav.decode(bytearray(msg.pack(mav)))


# ---------------------------------------------------------------------------------------
# the replay
# ---------------------------------------------------------------------------------------


def _log_year(data: bytes) -> float | None:
    """The decimal year of a tlog's first stamp (Unix microseconds), or None if it does not
    read as one (a damaged head: the estimator then takes the clock's year)."""
    from sitl_ctl.estimation.magfield import decimal_year

    if len(data) < 8:
        return None
    try:
        year = decimal_year(int.from_bytes(data[:8], "big") / 1e6)
    except (OverflowError, ValueError, OSError):
        return None
    return year if 1990.0 <= year <= 2100.0 else None


def replay_file(path: str | Path, *, overrides: Mapping[str, Any] | None = None, ticks: str = "auto",
                rate_hz: float | None = None, keep_log: bool = False, gap_s: float = 0.5,
                clock_jump_s: float = 60.0, session: str | Path | None = None,
                progress: Callable[[dict], None] | None = None, progress_every_s: float = 2.0) -> dict[str, Any]:
    """Replay one tlog; returns the JSON summary (and ``_runlog`` when ``keep_log``).

    A file without a single MAVLink frame is refused (``ReplayError``) before any work.
    ``progress``, when given, is called about every ``progress_every_s`` of wall time with
    ``{"fraction", "messages", "ticks", "wall_s"}`` (fraction: of the file's bytes read).
    In ``rate`` mode no tick runs more than ``gap_s`` after the newest vehicle message: the
    ticks are bounded by the data present (a silence is skipped, ``ticks_skipped`` counts it).
    """
    from sitl_ctl.runtime.pipeline import Pipeline, PipelineConfig, TickError, is_command

    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ReplayError(f"cannot read {path}: {exc}") from None
    if not has_frame(data):
        raise ReplayError(f"{path}: no MAVLink frame in its {len(data)} bytes: not a telemetry log "
                          "(a tlog as MAVProxy or sitl-ctl fly writes it)")
    # wall_s: everything from here (the scans for the session's shape, building the
    # pipeline, the replay itself), the file read from disk excepted
    wall0 = time.perf_counter()
    if session is not None:
        try:
            cfg_d = _pipeline_section(json.loads(Path(session).read_text()))
        except (OSError, ValueError) as exc:
            raise ReplayError(f"cannot read session file {session}: {exc}") from None
        if cfg_d is None:
            raise ReplayError(f"{session}: no pipeline configuration in it")
        session_path = Path(session)
    else:
        cfg_d, session_path = find_session_config(path)
    if ticks == "auto":
        ticks = "recorded" if (cfg_d is not None or _has_companion_commands(data)) else "rate"
    if ticks not in ("recorded", "rate"):
        raise ReplayError(f"ticks must be auto, recorded or rate, got {ticks!r}")
    consumed = consumed_types()
    # An autopilot's own log may lack the streams the pipeline reads (ArduPilot's default
    # stream groups carry ATTITUDE and GLOBAL_POSITION_INT, not ATTITUDE_QUATERNION and
    # LOCAL_POSITION_NED): then derive them (_Derive). Never for a fly session's log, whose
    # streams are exactly what the live pipeline had.
    derive = _Derive.for_log(TlogReader(data, types=[]), consumed) if ticks == "rate" else None
    # Decode what the pipeline uses and the commands; the autopilot's attitude only when a
    # log is kept (it is logged, not used); everything else is CRC-checked and counted only.
    # ecf: our attitude judged against the autopilot's and SIMSTATE (replay/accuracy.py)
    ecf = (dict(overrides or {}).get("estimator") or (cfg_d or {}).get("estimator")) == "ecf"
    read_by_replay = ({"ATTITUDE", "ATTITUDE_QUATERNION"} if keep_log else set()) | \
        (derive.sources if derive is not None else set()) | (set(JUDGED_TYPES) if ecf else set())
    types = consumed | read_by_replay
    cfg_all = dict(cfg_d or {})
    autopilot = None
    if cfg_d is None:
        ids = detect_vehicle(data, autopilot=True)
        if ids is not None:
            cfg_all.setdefault("target_system", ids[0])
            cfg_all.setdefault("target_component", ids[1])
            autopilot = ids[2]
            cfg_all.setdefault("sensor_timing", "auto")  # the stamps as that autopilot means them
    if ticks == "rate":
        cfg_all["time_base"] = "wall"  # no vehicle lockstep here: the log's clock
    over = {k: v for k, v in dict(overrides or {}).items() if v is not None}
    if rate_hz is not None:
        over["rate_hz"] = rate_hz
    cfg_all.update(over)
    if cfg_all.get("estimator") == "ecf" and cfg_all.get("mag_year") is None:
        cfg_all["mag_year"] = _log_year(data)  # a log without a session's year: the day it was flown
    try:
        config = PipelineConfig.from_dict(cfg_all)
        pipeline = Pipeline(config)
        if config.sensor_timing == "auto":  # (the IMU stays auto: the first one the log holds)
            pipeline.resolve_sensor_timing(autopilot or "other", imu=False)
            config = pipeline.config
    except click.ClickException:
        raise
    except Exception as exc:
        raise ReplayError(f"cannot build the pipeline: {exc}") from None
    # What the pipeline drops unread is only counted and timed (a vehicle message all the
    # same): its header is read, its payload not decoded -- unless something else reads it.
    header_only = pipeline.dropped_types() - set(COMMAND_TYPES) - read_by_replay
    reader = TlogReader(data, types=sorted(types), gap_s=gap_s, clock_jump_s=clock_jump_s,
                        header_only=sorted(header_only), header_runs=True)

    from sitl_ctl.link.connection import mavlink

    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=MAV_COMP_ID_ONBOARD_COMPUTER)
    target = config.target_system
    log = None
    if keep_log:
        from sitl_ctl.runlog import RunLog

        log = RunLog({"name": f"replay of {path.parent.name}/{path.name}" if path.parent.name else path.name,
                      "source": "replay", "tlog": str(path), "ticks": ticks,
                      "controller": config.controller, "gains": config.gains or "default",
                      "trajectory": config.trajectory, "output": config.output, "estimator": config.estimator,
                      "rate_hz": config.rate_hz, "session": str(session_path) if session_path else None,
                      "overrides": over})
    from sitl_ctl.frames import euler_to_q

    n_msgs = n_vehicle = recorded = equal = produced = tick_errors = 0
    max_diff: float | None = None
    first_diff: dict | None = None
    tick_error_first: str | None = None
    last_ours = None  # (msg) our most recent command, for the zero-order-hold comparison
    period_us = int(round(1e6 / config.rate_hz))
    next_tick_us: int | None = None
    k_tick = 0
    t0_tick_us = 0

    def compare(rec_msg, ours_msg, t: float) -> None:
        nonlocal equal, max_diff, first_diff
        if ours_msg is None:
            return
        if ours_msg.get_type() == rec_msg.get_type() and _payload(ours_msg, mav) == _recorded_payload(rec_msg):
            equal += 1
            d = 0.0
        elif ours_msg.get_type() != rec_msg.get_type():
            d = math.inf
        else:
            a, b = _command_values(rec_msg), _command_values(_f32(ours_msg, mav))
            d = float(np.max(np.abs(a - b))) if a.shape == b.shape else math.inf
            if d == 0.0:  # same numbers, different bytes elsewhere (targets, time_boot_ms)
                equal += 1
        if max_diff is None or d > max_diff:
            max_diff = d
        if d != 0.0 and first_diff is None:
            first_diff = {"t_s": t, "recorded": str(rec_msg), "replayed": str(ours_msg)}

    def ap_attitude():
        """The autopilot's own attitude now: ATTITUDE_QUATERNION, else ATTITUDE by (2.28)."""
        if ap_msg[0] is not None:
            m = ap_msg[0]
            return np.array([m.q1, m.q2, m.q3, m.q4], dtype=float)
        if ap_msg[1] is not None:
            m = ap_msg[1]
            return euler_to_q(float(m.roll), float(m.pitch), float(m.yaw))
        return None

    def do_tick(t: float, rec_msg=None) -> None:
        nonlocal produced, tick_errors, tick_error_first, last_ours, first_tick_s
        try:
            if produced == 0:  # the first tick loads the compiled kernels: timed apart
                t0 = time.perf_counter()
                res = pipeline.tick(t, log=log is not None)
                first_tick_s = time.perf_counter() - t0
            else:
                res = pipeline.tick(t, log=log is not None)  # no log kept: no row built
        except Exception as exc:  # TickError, or anything a garbled input provokes: counted
            tick_errors += 1
            if tick_error_first is None:
                kind = "" if isinstance(exc, TickError) else f"{type(exc).__name__}: "
                tick_error_first = f"t = {t:.6f} s: {kind}{exc}"
            return
        produced += 1
        ours = res.messages[0] if res.messages else None
        last_ours = ours
        if rec_msg is not None:
            compare(rec_msg, ours, t)
        if log is not None:
            row = dict(res.row)
            row["t_log_s"] = t
            q_ap = ap_attitude()
            if q_ap is not None:
                row["ap.q"] = q_ap
            if rec_msg is not None:
                row["rec.command"] = _command_values(rec_msg)
                if "command_fields" not in log.meta:
                    log.meta["command_fields"] = list(command_field_names(rec_msg.get_type()))
                if ours is not None and ours.get_type() == rec_msg.get_type():
                    row["command"] = _command_values(_f32(ours, mav))
            log.append(row)

    judge = AttitudeJudge() if config.estimator == "ecf" else None
    ap_msg = [None, None]  # newest ATTITUDE_QUATERNION, ATTITUDE from the vehicle
    message_errors = 0
    message_error_first: str | None = None
    first_tick_s = 0.0
    on_message = pipeline.on_message
    rate_mode = ticks == "rate"
    next_tick_s = math.inf  # rate mode: armed once the pipeline is ready
    t_vehicle_last = -math.inf  # rate mode: the newest vehicle message (replay clock)
    skipped = 0
    n_bytes = max(len(data), 1)
    t_report = time.perf_counter()
    n_report = 1024

    def ticks_due(t: float) -> None:
        """Rate mode, a vehicle message at t (> next_tick_s): the ticks due before it run
        first -- a tick at T sees every message stamped at or before T, none after (as a
        live loop ticking at T would) -- except in a silence of the vehicle."""
        nonlocal k_tick, next_tick_us, next_tick_s, skipped
        while t > next_tick_s:
            if next_tick_s > t_vehicle_last + gap_s:  # a silence: no data to tick on
                k_new = max(k_tick + 1, -(-(int(round(t * 1e6)) - t0_tick_us) // period_us))
                while (t0_tick_us + (k_new - 1) * period_us) / 1e6 >= t and k_new - 1 > k_tick:
                    k_new -= 1  # the first tick at or after t (float-exact)
                skipped += k_new - k_tick
                k_tick = k_new
            else:
                do_tick(next_tick_s)
                k_tick += 1
            next_tick_us = t0_tick_us + k_tick * period_us
            next_tick_s = next_tick_us / 1e6

    for t, msg in reader:
        if progress is not None and n_msgs >= n_report:
            n_report = n_msgs + 1024
            now = time.perf_counter()
            if now - t_report >= progress_every_s:
                t_report = now
                progress({"fraction": reader.position / n_bytes, "messages": n_msgs,
                          "ticks": produced + tick_errors, "wall_s": now - wall0})
        if type(msg) is HeaderRun:  # types the pipeline drops unread (header_only): counted and timed only
            n_msgs += len(msg)
            for t_h, sysid in zip(msg.t_s, msg.src_systems):
                if sysid == target:
                    n_vehicle += 1
                    if t_h > next_tick_s:  # (rate mode only: it is inf otherwise)
                        ticks_due(t_h)
                    if rate_mode and t_h > t_vehicle_last:
                        t_vehicle_last = t_h
            continue
        n_msgs += 1
        if msg._header.srcSystem == target:
            n_vehicle += 1
            if rate_mode:
                if t > next_tick_s:
                    ticks_due(t)
                if t > t_vehicle_last:
                    t_vehicle_last = t
            try:
                on_message(t, msg)
                mt = msg._type
                if derive is not None and mt in derive.sources:
                    d = derive.convert(msg)
                    if d is not None:
                        on_message(t, d)
            except Exception as exc:  # a CRC-valid frame with values the decoder rejects
                message_errors += 1
                if message_error_first is None:
                    message_error_first = f"t = {t:.6f} s, {msg._type}: {type(exc).__name__}: {exc}"
                mt = msg._type
            if judge is not None:
                judge.see(msg, pipeline.estimator, pipeline.t_vehicle_s)
            if mt == "ATTITUDE_QUATERNION":
                ap_msg[0] = msg
            elif mt == "ATTITUDE":
                ap_msg[1] = msg
            if rate_mode and next_tick_us is None and pipeline.ready:
                # Tick k at t0 + k / rate on the log's clock (t0: the pipeline became ready),
                # in whole microseconds as a live loop stamps its ticks.
                t0_tick_us = int(round(t * 1e6))
                next_tick_us = t0_tick_us
                next_tick_s = t0_tick_us / 1e6
        elif msg._type in COMMAND_TYPES and is_command(msg):
            recorded += 1
            if not rate_mode:
                do_tick(t, msg)
            elif last_ours is not None:
                compare(msg, last_ours, t)
    if rate_mode and next_tick_us is not None:
        last = reader.stats.last_t_s if reader.stats.last_t_s is not None else -math.inf
        last = min(last, t_vehicle_last + gap_s)
        while next_tick_s <= last:  # the ticks at the log's last stamp
            do_tick(next_tick_s)
            k_tick += 1
            next_tick_s = (t0_tick_us + k_tick * period_us) / 1e6
    wall = time.perf_counter() - wall0
    st: TlogStats = reader.stats
    dur = st.log_duration_s
    out: dict[str, Any] = {
        "file": str(path),
        "ticks_mode": ticks,
        "session": str(session_path) if session_path else None,
        "config": config.to_dict(),
        "messages": reader.stats.frames,
        "decoded_messages": n_msgs,
        "vehicle_messages": n_vehicle,
        "bad_frames": st.bad_frames,
        "log_duration_s": dur,
        "wall_s": wall,
        "realtime_factor": (dur / wall) if wall > 0 else None,
        # the first tick loads the JIT-compiled kernels from numba's cache (once per process)
        "first_tick_s": first_tick_s,
        "steady_realtime_factor": (dur / (wall - first_tick_s)) if wall > first_tick_s else None,
        "msgs_per_s": (n_msgs / wall) if wall > 0 else None,
        "commands": produced,
        "recorded_commands": recorded,
        "commands_equal": equal,
        "max_abs_command_diff": (None if recorded == 0 or max_diff is None else
                                 (max_diff if math.isfinite(max_diff) else "type mismatch")),
        "first_difference": first_diff,
        "tick_errors": tick_errors,
        "first_tick_error": tick_error_first,
        "message_errors": message_errors,
        "first_message_error": message_error_first,
        "derived_streams": derive.describe() if derive is not None else {},
        "never_ready": (produced + tick_errors == 0 and ticks == "rate"),
        "pipeline_needs": _NEEDS.get(config.estimator),
        "ticks": produced + tick_errors,
        "ticks_skipped": skipped,
        "reader": st.to_dict(),
    }
    if judge is not None:
        out["attitude_accuracy"] = judge.report(series=keep_log) | {"imu": pipeline.imu_type}
        out["_attitude_series"] = out["attitude_accuracy"].pop("_series", None)
    if log is not None:
        out["_runlog"] = log
        if len(log):
            try:
                from sitl_ctl.metrics import tracking_summary

                arrays = log.arrays()
                out["tracking"] = tracking_summary(arrays, horizontal_only=True)
                if "ap.q" in arrays and "q" in arrays:
                    out["attitude_vs_autopilot_deg"] = attitude_difference_deg(arrays["q"], arrays["ap.q"])
            except Exception as exc:  # a summary is a bonus, never a failure
                out["tracking"] = {"error": str(exc)}
    return out


def attitude_difference_deg(q: np.ndarray, q_ap: np.ndarray) -> dict[str, float | None]:
    """Angle of Q_ap^-1 (x) Q, the rotation between our attitude and the autopilot's:
    2 acos(|<q, q_ap>|) for unit quaternions (sign-free: Q and -Q are one attitude)."""
    q = np.asarray(q, dtype=float)
    q_ap = np.asarray(q_ap, dtype=float)
    ok = np.isfinite(q).all(axis=1) & np.isfinite(q_ap).all(axis=1)
    if not ok.any():
        return {"rms": None, "max": None, "n": 0}
    a, b = q[ok], q_ap[ok]
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    b = b / np.linalg.norm(b, axis=1, keepdims=True)
    ang = np.degrees(2.0 * np.arccos(np.clip(np.abs(np.sum(a * b, axis=1)), 0.0, 1.0)))
    return {"rms": float(np.sqrt(np.mean(ang**2))), "max": float(ang.max()), "n": int(ok.sum())}


# ---------------------------------------------------------------------------------------
# synthetic logs (bench, tests)
# ---------------------------------------------------------------------------------------


SYNTHETIC_HOME = (-35.3632621, 149.1652374, 584.0)  # lat, lon, alt AMSL (ArduPilot SITL's CMAC)


def synthetic_tlog(path: str | Path, seconds: float, *, imu_hz: float = 200.0, att_hz: float = 100.0,
                   pos_hz: float = 50.0, seed: int = 0, streams: str = "companion") -> dict:
    """A tlog like an autopilot streams it (no sitl_ctl in the loop), from a circle flown
    at 1 m radius, 2 m up. ``streams="companion"`` (what a companion computer asks for):
    SCALED_IMU at ``imu_hz``, ATTITUDE_QUATERNION and ATTITUDE at ``att_hz``,
    LOCAL_POSITION_NED at ``pos_hz``, RC_CHANNELS 10 Hz, GPS_RAW_INT 5 Hz, HEARTBEAT /
    SYS_STATUS 1 Hz. ``streams="gcs"`` (ArduPilot's stream groups as MAVProxy asks for
    them): ATTITUDE and GLOBAL_POSITION_INT at ``att_hz``, and RC/GPS/HEARTBEAT as above:
    no ATTITUDE_QUATERNION, LOCAL_POSITION_NED or IMU. Kinematics are exact ((2.31),
    (4.3)); sensors carry seeded noise. Stamps are epoch microseconds as MAVProxy writes.
    """
    from sitl_ctl.frames import euler_to_q, qrotate_ned_to_body
    from sitl_ctl.geo import geodetic_from_ned
    from sitl_ctl.link.connection import mavlink as m

    if streams not in ("companion", "gcs"):
        raise ValueError(f"streams must be 'companion' or 'gcs', got {streams!r}")
    gcs = streams == "gcs"

    rng = np.random.default_rng(seed)
    mav = m.MAVLink(None, srcSystem=1, srcComponent=1)
    t0_us = 1_700_000_000_000_000
    base_hz = 1000.0
    n = int(seconds * base_hz)
    rates = (("att", att_hz), ("rc", 10.0), ("gps", 5.0), ("hb", 1.0)) + \
        ((("gpi", att_hz),) if gcs else (("imu", imu_hz), ("pos", pos_hz)))
    every = {k: max(1, int(round(base_hz / hz))) for k, hz in rates}
    w = 2 * math.pi / 20.0  # one circle in 20 s
    count = 0
    with TlogWriter(path) as out:
        for k in range(n):
            t = k / base_hz
            due = [name for name, e in every.items() if k % e == 0]
            if not due:
                continue
            t_us = t0_us + k * 1000
            c, s = math.cos(w * t), math.sin(w * t)
            p = np.array([c - 1.0, s, -2.0])
            v = np.array([-w * s, w * c, 0.0])
            a = np.array([-w * w * c, -w * w * s, 0.0])
            yaw = w * t
            # tilt to make the horizontal acceleration: mu = g e3 - T/m R^T e3 (4.2)
            roll = math.atan2(-(-a[0] * math.sin(yaw) + a[1] * math.cos(yaw)), 9.81)
            pitch = math.atan2(-(a[0] * math.cos(yaw) + a[1] * math.sin(yaw)), 9.81)
            q = euler_to_q(roll, pitch, yaw % (2 * math.pi) - math.pi)
            ms = int(t * 1e3)
            for name in due:
                if name == "imu":
                    f_body = qrotate_ned_to_body(q, a - np.array([0.0, 0.0, 9.81]))
                    acc = (f_body + rng.normal(0, 0.05, 3)) / 9.80665e-3
                    gyr = (np.array([0.0, 0.0, w]) + rng.normal(0, 0.005, 3)) * 1e3
                    mag = qrotate_ned_to_body(q, np.array([200.0, 0.0, 450.0]))
                    msg = m.MAVLink_scaled_imu_message(ms, *(int(x) for x in acc), *(int(x) for x in gyr),
                                                       *(int(x) for x in mag))
                elif name == "att":
                    if not gcs:
                        msg = m.MAVLink_attitude_quaternion_message(ms, *(float(x) for x in q), 0.0, 0.0, w,
                                                                    [0, 0, 0, 0])
                        out.write_msg(t_us, msg, mav)
                        count += 1
                    msg = m.MAVLink_attitude_message(ms, roll, pitch, yaw % (2 * math.pi) - math.pi, 0.0, 0.0, w)
                elif name == "gpi":
                    lat, lon, alt = geodetic_from_ned(p, SYNTHETIC_HOME)
                    msg = m.MAVLink_global_position_int_message(ms, int(round(lat * 1e7)), int(round(lon * 1e7)),
                                                                int(round(alt * 1e3)), int(round(-p[2] * 1e3)),
                                                                *(int(round(x * 100)) for x in v), 0)
                elif name == "pos":
                    pn = p + rng.normal(0, 0.01, 3)
                    msg = m.MAVLink_local_position_ned_message(ms, *(float(x) for x in pn), *(float(x) for x in v))
                elif name == "rc":
                    msg = m.MAVLink_rc_channels_message(ms, 8, 1500, 1500, 1500, 1500, 1800, 1000, 1000, 1000,
                                                        *([0] * 10), 255)
                elif name == "gps":
                    msg = m.MAVLink_gps_raw_int_message(int(t * 1e6), 3, int(-35.3632621e7), int(149.1652374e7),
                                                        584000, 100, 100, 0, 0, 12)
                else:
                    out.write_msg(t_us, m.MAVLink_heartbeat_message(2, 3, 209, 0, 4, 3), mav)
                    count += 1
                    msg = m.MAVLink_sys_status_message(0, 0, 0, 500, 12000, 1000, 80, 0, 0, 0, 0, 0, 0)
                out.write_msg(t_us, msg, mav)
                count += 1
    return {"path": str(path), "seconds": seconds, "messages": count, "bytes": Path(path).stat().st_size,
            "streams_hz": ({"ATTITUDE": att_hz, "GLOBAL_POSITION_INT": att_hz} if gcs else
                           {"SCALED_IMU": imu_hz, "ATTITUDE_QUATERNION": att_hz, "ATTITUDE": att_hz,
                            "LOCAL_POSITION_NED": pos_hz}) |
            {"RC_CHANNELS": 10.0, "GPS_RAW_INT": 5.0, "HEARTBEAT": 1.0, "SYS_STATUS": 1.0}}


# ---------------------------------------------------------------------------------------
# the command
# ---------------------------------------------------------------------------------------


