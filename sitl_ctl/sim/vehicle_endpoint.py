"""The embedded vehicle's MAVLink endpoint: what ArduCopter SITL says and answers on its link.

``VehicleSim`` is the ArduCopter stand-in (``arducopter_standin``) with ArduPilot's GCS side
on top, socket-free: feed it messages with ``handle``, advance it with ``advance`` / ``tick``,
collect what it would send from ``take_outbox``. ``VehicleServer`` runs one behind a
listening ``Link``, in wall-clock time or in lockstep (the protocol is in ``sim/vehicle.py``).
Where the runtime depends on it, the endpoint behaves like ArduCopter's:

- HEARTBEAT as MAV_AUTOPILOT_ARDUPILOTMEGA / MAV_TYPE_QUADROTOR, ArduCopter custom_mode
  numbers (STABILIZE 0, ALT_HOLD 2, GUIDED_NOGPS 20), armed flag in base_mode.
- MAV_CMD_COMPONENT_ARM_DISARM, SET_MODE and MAV_CMD_DO_SET_MODE with COMMAND_ACK
  (SET_MODE is acknowledged with command = 11, the message id, as ArduPilot does).
- MAV_CMD_SET_MESSAGE_INTERVAL as GCS_Common.cpp: interval truncated to whole milliseconds,
  0 = default rate, -1 = stop, capped at 0.8 x SCHED_LOOP_RATE (cap_message_interval) while
  still answering ACCEPTED; unknown message ids FAILED. REQUEST_DATA_STREAM (MAVProxy) sets
  the stream groups. MAV_CMD_REQUEST_MESSAGE, GET_HOME_POSITION and
  REQUEST_AUTOPILOT_CAPABILITIES answer once.
- Streams: HEARTBEAT, SYS_STATUS, ATTITUDE, ATTITUDE_QUATERNION, SCALED_IMU, RAW_IMU,
  HIGHRES_IMU, GLOBAL_POSITION_INT, LOCAL_POSITION_NED, GPS_RAW_INT, RC_CHANNELS,
  SERVO_OUTPUT_RAW, VFR_HUD, EXTENDED_SYS_STATE, ATTITUDE_TARGET (the guided thrust as
  received, as ArduCopter's get_throttle_in). Attitude and position are the truth (they
  stand in for the EKF's estimate); IMU, magnetometer and GPS come from the sensor models.
- The parameter protocol (PARAM_REQUEST_LIST/READ, PARAM_SET) for the parameters in
  ``default_params``; an unknown name gets no answer, as ArduPilot.
- RC_CHANNELS_OVERRIDE only from the GCS system id (MAV_GCS_SYSID, 255): "Only accept
  control from our gcs"; the stand-in applies the channel values. RC_CHANNELS reports the
  channels after overrides, as ArduPilot does.
- SET_ATTITUDE_TARGET in GUIDED_NOGPS only, checked as handle_message_set_attitude_target
  (ill-defined quaternion or partly ignored body rates: no target).
- SETUP_SIGNING as handle_setup_signing: refused while armed; the new key (or none) is
  handed to the link through ``signing_request``.
- ``NAMED_VALUE_INT`` "ENGAGE" 0/1 flips the simulated pilot's engage switch (a test hook of
  this vehicle only, not an ArduPilot feature).

SCHED_LOOP_RATE reports the autopilot's loop rate (the physics rate, 1000 by default;
``--sched-loop-rate 400`` for a stock ArduCopter) and caps stream rates at 0.8 x itself, as
on ArduPilot: at 400 a 400 Hz request becomes 3 ms (333 Hz). Note ArduPilot's
whole-millisecond intervals too: 400 Hz = 2500 us -> 2 ms (500 Hz) when not capped.
"""
from __future__ import annotations

import math
import os
import select
import threading
import time

import numpy as np

from sitl_ctl import geo
from sitl_ctl.frames import q_to_euler
from sitl_ctl.link.connection import Link, LinkError, mavlink, open_link, parse_url
from sitl_ctl.sim.arducopter_standin import (
    ALT_HOLD,
    GUIDED_NOGPS,
    N_RC,
    N_RC_LOW,
    STABILIZE,
    ArduCopterStandin,
    clamp,
)
from sitl_ctl.sim.vehicle_config import VehicleConfig

__all__ = ["VehicleSim", "VehicleServer", "warm_kernels", "client_url_for"]

_GRAVITY_MSS = 9.80665  # ArduPilot GRAVITY_MSS (the g of milli-g on the wire)

# ---------------------------------------------------------------------------------------
# Streams: message id -> default rate (Hz, 0 = off until requested)
# ---------------------------------------------------------------------------------------

_M = mavlink
_STREAM_DEFAULT_HZ = {
    _M.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    _M.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    _M.MAVLINK_MSG_ID_GPS_RAW_INT: 2.0,
    _M.MAVLINK_MSG_ID_ATTITUDE: 4.0,
    _M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 4.0,
    _M.MAVLINK_MSG_ID_RC_CHANNELS: 2.0,
    _M.MAVLINK_MSG_ID_VFR_HUD: 2.0,
    _M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
    _M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 0.0,
    _M.MAVLINK_MSG_ID_SCALED_IMU: 0.0,
    _M.MAVLINK_MSG_ID_RAW_IMU: 0.0,
    _M.MAVLINK_MSG_ID_HIGHRES_IMU: 0.0,
    _M.MAVLINK_MSG_ID_ATTITUDE_TARGET: 0.0,
    _M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 0.0,
    _M.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: 0.0,
    _M.MAVLINK_MSG_ID_HOME_POSITION: 0.0,
}
# REQUEST_DATA_STREAM groups: ArduCopter's STREAM_*_msgs (GCS_Mavlink.cpp), abridged to what
# we send. SCALED_IMU (the first IMU) and ATTITUDE_QUATERNION are in none of them: they come
# only through SET_MESSAGE_INTERVAL, as on ArduPilot (RAW_SENSORS has RAW_IMU, SCALED_IMU2/3).
_DATA_STREAMS = {
    _M.MAV_DATA_STREAM_RAW_SENSORS: (_M.MAVLINK_MSG_ID_RAW_IMU,),
    _M.MAV_DATA_STREAM_EXTENDED_STATUS: (_M.MAVLINK_MSG_ID_SYS_STATUS, _M.MAVLINK_MSG_ID_GPS_RAW_INT),
    _M.MAV_DATA_STREAM_RC_CHANNELS: (_M.MAVLINK_MSG_ID_RC_CHANNELS, _M.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW),
    _M.MAV_DATA_STREAM_POSITION: (_M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, _M.MAVLINK_MSG_ID_LOCAL_POSITION_NED),
    _M.MAV_DATA_STREAM_EXTRA1: (_M.MAVLINK_MSG_ID_ATTITUDE,),
    _M.MAV_DATA_STREAM_EXTRA2: (_M.MAVLINK_MSG_ID_VFR_HUD,),
    _M.MAV_DATA_STREAM_EXTRA3: (_M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,),
}

# the messages that advance simulated time by one control period in lockstep
_TICK_TYPES = ("RC_CHANNELS_OVERRIDE", "SET_ATTITUDE_TARGET", "TIMESYNC")
# SET_ATTITUDE_TARGET type_mask bits of the three body rates
_BODY_RATE_IGNORE_BITS = (_M.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE,
                          _M.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE,
                          _M.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE)
_Q_NORM_TOL = 1e-3  # |q| further from 1 than this: an ill-defined attitude target
_UINT16_UNUSED = 65535  # UINT16_MAX: an RC channel not in use, a GPS field unknown
_RC_CHANNELS_WIRE = 18  # RC_CHANNELS carries chan1..chan18
_RSSI_UNKNOWN = 255
_MAVLINK_VERSION = 3  # HEARTBEAT.mavlink_version
# what SYS_STATUS reports (there is no battery model): 15 % load, a full 3S pack, current unknown
_SYS_LOAD_PERMILLE = 150
_BATTERY_MV = 12600
_BATTERY_CURRENT_UNKNOWN = -1
_BATTERY_REMAINING_PCT = 90
_GPS_EPH, _GPS_EPV = 70, 120  # GPS_RAW_INT eph, epv: HDOP 0.7, VDOP 1.2 (x 100)
_IMU_TEMPERATURE_CDEG = 2500  # 25 degC, SCALED_IMU / RAW_IMU in cdegC
_HIGHRES_IMU_FIELDS_UPDATED = 0x1FF  # accel, gyro, mag: the nine fields we fill
_FIRMWARE_VERSION = (4 << 24) | (7 << 16)  # AUTOPILOT_VERSION.flight_sw_version: 4.7.0
_UID_PREFIX = 0x5157_0000  # AUTOPILOT_VERSION.uid: this prefix | the system id
# MAV_CMD_SET_MESSAGE_INTERVAL limits (GCS_MAVLINK::set_message_interval)
_INTERVAL_MAX_US = 60_000_000
_INTERVAL_MAX_MS = 60_000
# the server loop (wall-clock time)
_RESYNC_BEHIND_S = 0.1  # further behind than this: give up the backlog (stats["resyncs"])
_IDLE_HEARTBEAT_S = 0.5  # lockstep: a HEARTBEAT every this much wall time while no tick comes
_PARENT_CHECK_S = 0.5
_IDLE_WAIT_S = 0.05


def _i16(v: float) -> int:
    return int(clamp(round(v), -32768, 32767))


def client_url_for(listen: str, port: int | None = None) -> str:
    """The connection string a client uses for a vehicle listening on ``listen``."""
    kind, args = parse_url(listen)
    host, p = args if kind in ("tcpin", "udpin") else (None, None)
    if port is not None:
        p = port
    if host in (None, "0.0.0.0", ""):
        host = "127.0.0.1"
    if kind == "tcpin":
        return f"tcp:{host}:{p}"
    if kind == "udpin":
        return f"udpout:{host}:{p}"
    if kind == "udpout":  # the vehicle sends to a client listening there (PX4's 14540 style)
        return f"udpin:{args[0]}:{args[1]}"
    raise LinkError(f"the embedded vehicle listens with tcpin: or udpin: (or sends with udpout:), not {listen!r}")


class VehicleSim(ArduCopterStandin):
    """The socket-free vehicle: the ArduCopter stand-in behind its MAVLink endpoint. Feed it
    messages with ``handle``, advance it with ``step`` / ``advance`` / ``tick``, collect what
    it would send from ``take_outbox``."""

    def __init__(self, cfg: VehicleConfig = VehicleConfig()):
        super().__init__(cfg)
        self.sysid = cfg.system_id
        self.compid = mavlink.MAV_COMP_ID_AUTOPILOT1
        self._param_names = list(self.params)
        # streams: msgid -> [interval_s (0 = off), next_due]
        self.streams: dict[int, list[float]] = {}
        for mid, hz in _STREAM_DEFAULT_HZ.items():
            self.streams[mid] = [1.0 / hz if hz > 0 else 0.0, 0.0]
        self._outbox: list = []
        self.ticks = 0
        self.stats.update({"rc_override_rejected_sysid": 0, "resyncs": 0, "ticks": 0,
                           "setup_signing": 0, "setup_signing_refused_armed": 0})
        # a SETUP_SIGNING taken and not yet applied by the link: (key or None = off, timestamp)
        self.signing_request: tuple[bytes | None, int] | None = None

    @property
    def gcs_sysid(self) -> int:
        return int(self.param(self.cfg.gcs_sysid_param))

    # -- outbox ------------------------------------------------------------------------
    def _emit(self, msg) -> None:
        self._outbox.append(msg)

    def take_outbox(self) -> list:
        out, self._outbox = self._outbox, []
        return out

    @property
    def time_boot_ms(self) -> int:
        return int(self.t * 1000.0 + 1e-6)

    # -- incoming ----------------------------------------------------------------------
    def is_tick(self, msg) -> bool:
        """A lockstep tick message (see "Lockstep protocol" in ``sim/vehicle.py``)."""
        mtype = msg.get_type()
        if mtype not in _TICK_TYPES or msg.get_srcSystem() != self.gcs_sysid:
            return False
        if mtype == "TIMESYNC":
            return msg.tc1 == 0
        return getattr(msg, "target_system", 0) in (0, self.sysid)

    def _for_us(self, msg) -> bool:
        ts = getattr(msg, "target_system", 0)
        return ts in (0, self.sysid)

    def handle(self, msg) -> None:
        """One received message, dispatched to ``_on_<type>``; others are ignored."""
        mtype = msg.get_type()
        fn = getattr(self, "_on_" + mtype.lower(), None)
        if fn is None:
            return
        if not self._for_us(msg):
            return  # routed to another system: not ours to handle (ArduPilot's routing)
        try:
            fn(msg)
        except (ValueError, TypeError, OverflowError, KeyError):
            pass  # a malformed field: ignore the message, as a robust autopilot must

    def _ack(self, command: int, result: int, msg) -> None:
        self._emit(mavlink.MAVLink_command_ack_message(command, result, 0, 0, msg.get_srcSystem(),
                                                       msg.get_srcComponent()))

    def _on_rc_channels_override(self, m) -> None:
        """GCS_MAVLINK::handle_rc_channels_override: from our GCS only, the 16 values to the stand-in."""
        if m.get_srcSystem() != self.gcs_sysid:
            self.stats["rc_override_rejected_sysid"] += 1
            return  # "Only accept control from our gcs"
        self.override_rc([int(getattr(m, f"chan{i + 1}_raw")) for i in range(N_RC)])

    def _on_set_attitude_target(self, m) -> None:
        """GCS_MAVLINK_Copter::handle_message_set_attitude_target's checks; the stand-in reads the thrust."""
        if self.mode != GUIDED_NOGPS:
            return  # "exit if vehicle is not in Guided mode"
        tm = m.type_mask
        rates_ignored = [bool(tm & b) for b in _BODY_RATE_IGNORE_BITS]
        if tm & mavlink.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE:
            self.clear_guided_target()
            return
        q = None
        if not tm & mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE:
            q = [float(c) for c in m.q]
            n = math.sqrt(sum(c * c for c in q))
            if not (math.isfinite(n) and abs(n - 1.0) < _Q_NORM_TOL):
                self.clear_guided_target()  # "The attitude quaternion is ill-defined"
                return
        if all(rates_ignored):
            rates = (0.0, 0.0, 0.0)
        elif any(rates_ignored):
            self.clear_guided_target()  # "The body rates are ill-defined"
            return
        else:
            rates = (float(m.body_roll_rate), float(m.body_pitch_rate), float(m.body_yaw_rate))
        thrust = float(m.thrust)
        if not all(math.isfinite(c) for c in (*rates, thrust)):
            self.clear_guided_target()
            return
        self.set_guided_target(q, rates, thrust)

    def _on_timesync(self, m) -> None:
        if m.tc1 == 0:
            self._emit(mavlink.MAVLink_timesync_message(int(self.t * 1e9) + 1, m.ts1))

    def _on_heartbeat(self, m) -> None:
        pass

    def _on_setup_signing(self, m) -> None:
        """GCS_MAVLINK::handle_setup_signing (GCS_Signing.cpp): refused while armed; an
        all-zero key with timestamp 0 turns signing off; else the key is stored and loaded at
        once, the clock starting a minute past the given timestamp (load_signing_key)."""
        from sitl_ctl.link.signing import KEY_LOAD_ADVANCE

        if self.armed:
            self.stats["setup_signing_refused_armed"] += 1
            self._emit(mavlink.MAVLink_statustext_message(mavlink.MAV_SEVERITY_WARNING,
                                                          b"ERROR: Won't setup signing when armed"))
            return
        key = bytes(bytearray(m.secret_key))
        ts = int(m.initial_timestamp)
        self.stats["setup_signing"] += 1
        if ts == 0 and not any(key):
            self.signing_request = (None, 0)
        else:
            self.signing_request = (key, ts + KEY_LOAD_ADVANCE)

    def _on_named_value_int(self, m) -> None:
        name = m.name.decode() if isinstance(m.name, bytes) else m.name
        if name.rstrip("\x00") == "ENGAGE":
            self.pilot.set_engage(m.value != 0)

    def _on_set_mode(self, m) -> None:
        # GCS_MAVLINK::_set_mode_common: only custom modes; without the flag UNSUPPORTED
        result = mavlink.MAV_RESULT_UNSUPPORTED
        if m.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            result = self._set_mode(int(m.custom_mode))
        self._emit(mavlink.MAVLink_command_ack_message(mavlink.MAVLINK_MSG_ID_SET_MODE, result, 0, 0,
                                                       m.get_srcSystem(), m.get_srcComponent()))

    def _set_mode(self, custom_mode: int) -> int:
        """The stand-in's mode change, as a MAV_RESULT."""
        return mavlink.MAV_RESULT_ACCEPTED if self.set_mode(custom_mode) else mavlink.MAV_RESULT_FAILED

    def _on_command_int(self, m) -> None:
        self._command(m, int(m.command), [m.param1, m.param2, m.param3, m.param4, m.x, m.y, m.z])

    def _on_command_long(self, m) -> None:
        self._command(m, int(m.command), [m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7])

    def _command(self, m, cmd: int, p: list) -> None:
        """COMMAND_LONG / COMMAND_INT, each answered with one COMMAND_ACK."""
        C = mavlink
        if cmd == C.MAV_CMD_COMPONENT_ARM_DISARM:
            self.set_armed(p[0] > 0.5)
            self._ack(cmd, C.MAV_RESULT_ACCEPTED, m)
        elif cmd == C.MAV_CMD_DO_SET_MODE:
            ok = int(p[0]) & C.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            self._ack(cmd, self._set_mode(int(p[1])) if ok else C.MAV_RESULT_UNSUPPORTED, m)
        elif cmd == C.MAV_CMD_SET_MESSAGE_INTERVAL:
            self._ack(cmd, self._set_interval(int(p[0]), int(p[1])), m)
        elif cmd == C.MAV_CMD_GET_MESSAGE_INTERVAL:
            mid = int(p[0])  # handle_command_get_message_interval
            s = self.streams.get(mid)
            if s is None:
                self._emit(C.MAVLink_message_interval_message(mid & 0xFFFF, 0))  # not available
                self._ack(cmd, C.MAV_RESULT_FAILED, m)
            else:  # -1 = stopped
                self._emit(C.MAVLink_message_interval_message(mid, -1 if s[0] == 0 else int(round(s[0] * 1e6))))
                self._ack(cmd, C.MAV_RESULT_ACCEPTED, m)
        elif cmd == C.MAV_CMD_REQUEST_MESSAGE:
            msg = self._build(int(p[0]))
            if msg is None:
                self._ack(cmd, C.MAV_RESULT_FAILED, m)  # handle_command_request_message: unknown id
            else:
                self._ack(cmd, C.MAV_RESULT_ACCEPTED, m)
                self._emit(msg)
        elif cmd == C.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._ack(cmd, C.MAV_RESULT_ACCEPTED, m)
            self._emit(self._build(C.MAVLINK_MSG_ID_AUTOPILOT_VERSION))
        elif cmd == C.MAV_CMD_GET_HOME_POSITION:
            self._ack(cmd, C.MAV_RESULT_ACCEPTED, m)
            self._emit(self._build(C.MAVLINK_MSG_ID_HOME_POSITION))
        else:
            self._ack(cmd, C.MAV_RESULT_UNSUPPORTED, m)

    def _set_interval(self, msg_id: int, interval_us: int) -> int:
        """GCS_MAVLINK::set_message_interval + cap_message_interval (GCS_Common.cpp)."""
        if msg_id not in self.streams and msg_id != mavlink.MAVLINK_MSG_ID_HOME_POSITION:
            return mavlink.MAV_RESULT_FAILED  # not a message we can stream
        if interval_us == 0:  # the default rate
            hz = _STREAM_DEFAULT_HZ.get(msg_id, 0.0)
            if hz <= 0:
                return mavlink.MAV_RESULT_FAILED  # no default interval
            interval_ms = int(1000.0 / hz)
        elif interval_us == -1:  # stop
            interval_ms = 0
        elif interval_us < 1000:
            interval_ms = 1
        elif interval_us > _INTERVAL_MAX_US:
            interval_ms = _INTERVAL_MAX_MS
        else:
            interval_ms = interval_us // 1000
        loop_period_us = 1.0e6 / max(1.0, float(self.param("SCHED_LOOP_RATE")))
        # interval_ms * 1000 < loop period / 0.8
        if interval_ms != 0 and interval_ms * 800 < loop_period_us:
            interval_ms = int(loop_period_us / 800.0)  # "can't be greater than 0.8 * SCHED_LOOP_RATE"
        s = self.streams.setdefault(msg_id, [0.0, self.t])
        s[0] = interval_ms * 1e-3
        s[1] = self.t + s[0]  # on the grid t0 + k x interval from the request
        return mavlink.MAV_RESULT_ACCEPTED

    def _on_request_data_stream(self, m) -> None:
        ids = []
        if m.req_stream_id == mavlink.MAV_DATA_STREAM_ALL:
            for v in _DATA_STREAMS.values():
                ids.extend(v)
        else:
            ids.extend(_DATA_STREAMS.get(m.req_stream_id, ()))
        rate = float(m.req_message_rate)
        for mid in ids:
            s = self.streams.setdefault(mid, [0.0, self.t])
            s[0] = (1.0 / rate) if (m.start_stop and rate > 0) else 0.0
            s[1] = self.t + s[0]

    # -- the parameter protocol ----------------------------------------------------------
    def _param_value(self, name: str):
        v, t = self.params[name]
        return mavlink.MAVLink_param_value_message(name.encode(), float(v), t, len(self._param_names),
                                                   self._param_names.index(name))

    def _on_param_request_list(self, m) -> None:
        for name in self._param_names:
            self._emit(self._param_value(name))

    def _on_param_request_read(self, m) -> None:
        name = m.param_id.decode("ascii", "replace") if isinstance(m.param_id, bytes) else m.param_id
        name = name.rstrip("\x00")
        if m.param_index >= 0:
            if m.param_index < len(self._param_names):
                self._emit(self._param_value(self._param_names[m.param_index]))
            return
        if name in self.params:
            self._emit(self._param_value(name))

    def _on_param_set(self, m) -> None:
        name = m.param_id.decode("ascii", "replace") if isinstance(m.param_id, bytes) else m.param_id
        name = name.rstrip("\x00")
        if name not in self.params or not math.isfinite(m.param_value):
            return
        entry = self.params[name]
        entry[0] = float(m.param_value) if entry[1] == mavlink.MAV_PARAM_TYPE_REAL32 else int(round(m.param_value))
        self._emit(self._param_value(name))

    # -- time and streams ----------------------------------------------------------------
    def emit_due(self) -> None:
        """Every stream whose deadline has come, stamped now."""
        t = self.t
        for mid, s in self.streams.items():
            if s[0] > 0.0 and t >= s[1] - 1e-9:
                msg = self._build(mid)
                if msg is not None:
                    self._emit(msg)
                s[1] += s[0]
                if s[1] <= t:  # fell behind (a long stall): no burst, next one a period from now
                    s[1] = t + s[0]

    def advance(self, duration_s: float) -> None:
        """Advance by ``duration_s`` in equal physics steps no longer than 1/physics_hz,
        emitting the streams due after each."""
        n = max(1, math.ceil(duration_s * self.cfg.physics_hz - 1e-6))
        dt = duration_s / n
        for _ in range(n):
            self.step(dt)
            self.emit_due()

    def tick(self) -> None:
        """One lockstep period, then the end-of-tick marker (SYSTEM_TIME)."""
        self.advance(1.0 / self.cfg.rate_hz)
        self.ticks += 1
        self.stats["ticks"] += 1
        self._emit(mavlink.MAVLink_system_time_message(0, self.time_boot_ms))

    # -- message builders ----------------------------------------------------------------
    def _build(self, mid: int):
        """Message ``mid`` from the stand-in's state now (None: one we do not send)."""
        C = mavlink
        x = self.plant.x
        tb = self.time_boot_ms
        if mid == C.MAVLINK_MSG_ID_HEARTBEAT:
            return self.heartbeat()
        if mid == C.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            return C.MAVLink_attitude_quaternion_message(tb, x[6], x[7], x[8], x[9], x[10], x[11], x[12])
        if mid == C.MAVLINK_MSG_ID_ATTITUDE:
            e = q_to_euler(x[6:10])
            return C.MAVLink_attitude_message(tb, e[0], e[1], e[2], x[10], x[11], x[12])
        if mid in (C.MAVLINK_MSG_ID_SCALED_IMU, C.MAVLINK_MSG_ID_RAW_IMU, C.MAVLINK_MSG_ID_HIGHRES_IMU):
            if self.imu is None:
                return None
            a, g = self.imu.accel_m_s2, self.imu.gyro_rad_s
            mg = self.mag.field_body if self.mag is not None else np.zeros(3)
            if mid == C.MAVLINK_MSG_ID_HIGHRES_IMU:
                return C.MAVLink_highres_imu_message(int(self.imu.t_s * 1e6), a[0], a[1], a[2], g[0], g[1], g[2],
                                                     mg[0], mg[1], mg[2], 0.0, 0.0, 0.0, _IMU_TEMPERATURE_CDEG / 100.0,
                                                     _HIGHRES_IMU_FIELDS_UPDATED)
            k = 1000.0 / _GRAVITY_MSS
            vals = (_i16(a[0] * k), _i16(a[1] * k), _i16(a[2] * k), _i16(g[0] * 1e3), _i16(g[1] * 1e3),
                    _i16(g[2] * 1e3), _i16(mg[0] * 1e3), _i16(mg[1] * 1e3), _i16(mg[2] * 1e3))
            if mid == C.MAVLINK_MSG_ID_SCALED_IMU:
                return C.MAVLink_scaled_imu_message(int(self.imu.t_s * 1000.0 + 1e-6), *vals, _IMU_TEMPERATURE_CDEG)
            return C.MAVLink_raw_imu_message(int(self.imu.t_s * 1e6), *vals, 0, _IMU_TEMPERATURE_CDEG)
        if mid == C.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            lat, lon, alt = geo.geodetic_from_ned(x[0:3], self.home)
            yaw = float(q_to_euler(x[6:10])[2])
            return C.MAVLink_global_position_int_message(
                tb, geo.deg_to_e7(lat), geo.deg_to_e7(lon), int(round(alt * 1000.0)), int(round(-x[2] * 1000.0)),
                _i16(x[3] * 100.0), _i16(x[4] * 100.0), _i16(x[5] * 100.0), int(math.degrees(yaw) * 100.0) % 36000)
        if mid == C.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            return C.MAVLink_local_position_ned_message(tb, x[0], x[1], x[2], x[3], x[4], x[5])
        if mid == C.MAVLINK_MSG_ID_GPS_RAW_INT:
            g = self.gps
            if g is None:
                return C.MAVLink_gps_raw_int_message(int(self.t * 1e6), mavlink.GPS_FIX_TYPE_NO_GPS, 0, 0, 0,
                                                     _UINT16_UNUSED, _UINT16_UNUSED, _UINT16_UNUSED, _UINT16_UNUSED, 0)
            vel, cog = _UINT16_UNUSED, _UINT16_UNUSED
            if g.v_ned_m_s is not None:
                vel = int(round(math.hypot(g.v_ned_m_s[0], g.v_ned_m_s[1]) * 100.0))
                cog = int(round(math.degrees(math.atan2(g.v_ned_m_s[1], g.v_ned_m_s[0])) * 100.0)) % 36000
            # time_usec: the fix's epoch on the boot clock (ArduPilot: last_fix_time_ms * 1000)
            return C.MAVLink_gps_raw_int_message(int(max(0.0, g.t_s) * 1e6), g.fix_type, geo.deg_to_e7(g.lat_deg),
                                                 geo.deg_to_e7(g.lon_deg), int(round(g.alt_m * 1000.0)),
                                                 _GPS_EPH, _GPS_EPV, min(vel, _UINT16_UNUSED - 1), cog, g.satellites)
        if mid == C.MAVLINK_MSG_ID_RC_CHANNELS:
            # chancount: at least the eight of the radio, up to the last channel with a value
            n = max(N_RC_LOW, max((i + 1 for i in range(N_RC) if self.rc[i] > 0), default=N_RC_LOW))
            ch = [int(v) if v > 0 else _UINT16_UNUSED for v in self.rc]
            ch += [_UINT16_UNUSED] * (_RC_CHANNELS_WIRE - N_RC)
            ch = [ch[i] if i < n else _UINT16_UNUSED for i in range(_RC_CHANNELS_WIRE)]
            return C.MAVLink_rc_channels_message(tb, n, *ch, _RSSI_UNKNOWN)
        if mid == C.MAVLINK_MSG_ID_ATTITUDE_TARGET:
            # GCS_MAVLINK_Copter::send_attitude_target: the attitude controller's target and the
            # throttle it was given (get_throttle_in: in GUIDED_NOGPS with GUID_OPTIONS & 8 the
            # SET_ATTITUDE_TARGET thrust as received), type_mask 0
            g = self._guided
            if g is not None and self.t - g[0] > float(self.param("GUID_TIMEOUT")):
                g = None  # timed out: levelling on its own
            rates = g[2] if g is not None else (0.0, 0.0, 0.0)
            thr = (clamp(g[3], 0.0, 1.0) if g is not None and g[4]
                   else self.thrust_n / self.max_thrust_n if self.armed else 0.0)
            return C.MAVLink_attitude_target_message(tb, 0, [float(v) for v in self.plant.x[6:10]], *rates, thr)
        if mid == C.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW:
            out = [int(round(p)) for p in self.pwm_out] + [0] * 4
            return C.MAVLink_servo_output_raw_message(int(self.t * 1e6) & 0xFFFFFFFF, 0, *out)
        if mid == C.MAVLINK_MSG_ID_SYS_STATUS:
            S = C
            bits = (S.MAV_SYS_STATUS_SENSOR_3D_GYRO | S.MAV_SYS_STATUS_SENSOR_3D_ACCEL | S.MAV_SYS_STATUS_SENSOR_3D_MAG
                    | S.MAV_SYS_STATUS_SENSOR_GPS | S.MAV_SYS_STATUS_SENSOR_RC_RECEIVER
                    | S.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | S.MAV_SYS_STATUS_AHRS)
            return C.MAVLink_sys_status_message(bits, bits, bits, _SYS_LOAD_PERMILLE, _BATTERY_MV,
                                                _BATTERY_CURRENT_UNKNOWN, _BATTERY_REMAINING_PCT, 0, 0, 0, 0, 0, 0)
        if mid == C.MAVLINK_MSG_ID_VFR_HUD:
            yaw = float(q_to_euler(x[6:10])[2])
            thr = int(clamp(100.0 * self.thrust_n / self.max_thrust_n, 0, 100)) if self.armed else 0
            return C.MAVLink_vfr_hud_message(math.hypot(x[3], x[4]), math.hypot(x[3], x[4]),
                                             int(math.degrees(yaw)) % 360, thr, self.home.alt_m - x[2], -x[5])
        if mid == C.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            return C.MAVLink_extended_sys_state_message(
                C.MAV_VTOL_STATE_UNDEFINED, C.MAV_LANDED_STATE_ON_GROUND if self.landed else C.MAV_LANDED_STATE_IN_AIR)
        if mid == C.MAVLINK_MSG_ID_HOME_POSITION:
            h = self.home
            return C.MAVLink_home_position_message(geo.deg_to_e7(h.lat_deg), geo.deg_to_e7(h.lon_deg),
                                                   int(round(h.alt_m * 1000.0)), 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0],
                                                   0.0, 0.0, 0.0, int(self.t * 1e6))
        if mid == C.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            caps = (C.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | C.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
                    | C.MAV_PROTOCOL_CAPABILITY_COMMAND_INT | C.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET)
            return C.MAVLink_autopilot_version_message(caps, _FIRMWARE_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8,
                                                       0, 0, _UID_PREFIX | self.sysid)
        return None

    def heartbeat(self):
        """HEARTBEAT as ArduCopter sends it: custom_mode = the flight mode, armed in base_mode."""
        C = mavlink
        base = (C.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | C.MAV_MODE_FLAG_STABILIZE_ENABLED
                | C.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED)
        if self.armed:
            base |= C.MAV_MODE_FLAG_SAFETY_ARMED
        status = C.MAV_STATE_ACTIVE if self.armed else C.MAV_STATE_STANDBY
        return C.MAVLink_heartbeat_message(C.MAV_TYPE_QUADROTOR, C.MAV_AUTOPILOT_ARDUPILOTMEGA, base, self.mode, status,
                                           _MAVLINK_VERSION)


# ---------------------------------------------------------------------------------------
# The network shell
# ---------------------------------------------------------------------------------------


def warm_kernels(cfg: VehicleConfig) -> None:
    """Compile (or load from numba's cache) every per-step kernel before the vehicle listens.

    A lockstep client waits a bounded wall time for each answer, and the first compile of the
    plant, mixer, sensor and autopilot kernels takes seconds: paid inside the first tick it
    would look like a dead link. A throwaway copy of the vehicle steps one tick in each flight
    mode; the real one has not moved."""
    scratch = VehicleSim(cfg)
    for custom_mode in (STABILIZE, ALT_HOLD, GUIDED_NOGPS):
        scratch.set_mode(custom_mode)
        scratch.tick()


class VehicleServer:
    """Runs a VehicleSim behind a listening Link until ``stop()`` (or ``max_sim_s``): in
    wall-clock time, or in lockstep when ``cfg.lockstep`` (see "Lockstep protocol" in
    ``sim/vehicle.py``). ArduPilot's signing on the link when the config has a key."""

    def __init__(self, cfg: VehicleConfig, sim: VehicleSim | None = None, max_sim_s: float | None = None,
                 parent_pid: int | None = None):
        """``parent_pid``: stop when that process is gone (a subprocess must not outlive
        the program that started it, even if that one was killed)."""
        self.cfg = cfg
        self.parent_pid = parent_pid
        self._next_parent_check = 0.0
        self.sim = sim if sim is not None else VehicleSim(cfg)
        warm_kernels(cfg)
        self.link: Link = open_link(cfg.listen, source_system=cfg.system_id,
                                    source_component=mavlink.MAV_COMP_ID_AUTOPILOT1,
                                    tlog_path=cfg.tlog_path, heartbeat_hz=0.0, lock_vehicle=False,
                                    signing=self._signing(cfg.signing_key))
        self.max_sim_s = max_sim_s
        self._stop = threading.Event()

    @staticmethod
    def _signing(key: bytes | None, initial_timestamp: int | None = None):
        """ArduPilot's signing on every link: outgoing signed, unsigned taken only for its
        accept list. The one port here is a telemetry port, not SERIAL0: no USB exemption."""
        if key is None:
            return None
        from sitl_ctl.link.signing import ACCEPT_UNSIGNED_ARDUPILOT, Signing

        return Signing(bytes(key), link_id=0, initial_timestamp=initial_timestamp,
                       accept_unsigned=ACCEPT_UNSIGNED_ARDUPILOT)

    @property
    def port(self) -> int:
        kind, args = parse_url(self.cfg.listen)
        if kind == "udpout":
            return int(args[1])  # where we send (the client listens there), not our own port
        return int(self.link.local_address[1])

    @property
    def client_url(self) -> str:
        return client_url_for(self.cfg.listen, self.port)

    def stop(self) -> None:
        self._stop.set()

    def _orphaned(self) -> bool:
        if self.parent_pid is None:
            return False
        now = time.monotonic()
        if now < self._next_parent_check:
            return False
        self._next_parent_check = now + _PARENT_CHECK_S
        return os.getppid() != self.parent_pid

    def _fds(self) -> list[int]:
        t = self.link._t
        if hasattr(t, "fds"):
            return t.fds()
        fd = t.fileno()
        return [] if fd is None else [fd]

    def _wait(self, timeout: float) -> None:
        fds = self._fds()
        if timeout <= 0:
            return
        if fds:
            try:
                select.select(fds, [], [], timeout)
            except (OSError, ValueError):
                time.sleep(min(timeout, 0.001))
        else:
            time.sleep(timeout)

    def _flush(self) -> None:
        req = self.sim.signing_request
        if req is not None:  # a SETUP_SIGNING taken: active at once, for what follows too
            self.sim.signing_request = None
            key, ts = req
            self.link.set_signing(None if key is None else self._signing(key, ts))
        out = self.sim.take_outbox()
        if out:
            self.link.send_many(out)

    def run(self) -> None:
        try:
            if self.cfg.lockstep:
                self._run_lockstep()
            else:
                self._run_wallclock()
        finally:
            self.link.close()

    def _run_wallclock(self) -> None:
        sim = self.sim
        dt = 1.0 / self.cfg.physics_hz
        t0 = time.monotonic() - sim.t
        while not self._stop.is_set() and not self._orphaned():
            for _t_rx, msg in self.link.recv_nonblocking():
                sim.handle(msg)
            now = time.monotonic() - t0
            if now - sim.t > _RESYNC_BEHIND_S:  # too far behind: give up the backlog
                t0 = time.monotonic() - sim.t
                sim.stats["resyncs"] += 1
                now = sim.t
            while sim.t + dt <= now + 1e-9:
                sim.step(dt)
                sim.emit_due()
            self._flush()
            if self.max_sim_s is not None and sim.t >= self.max_sim_s:
                break
            self._wait(sim.t + dt - (time.monotonic() - t0))

    def _run_lockstep(self) -> None:
        sim = self.sim
        started = False
        last_tick_wall = time.monotonic()
        last_hb_wall = 0.0
        while not self._stop.is_set() and not self._orphaned():
            msgs = self.link.recv_nonblocking()
            if not started and self.link.has_peer:
                started = True
                sim.emit_due()  # t = 0: everything due now
            for _t_rx, msg in msgs:
                sim.handle(msg)
                if started and sim.is_tick(msg):
                    sim.tick()
                    last_tick_wall = time.monotonic()
            self._flush()
            if self.max_sim_s is not None and sim.t >= self.max_sim_s:
                break
            now = time.monotonic()
            if started and now - last_tick_wall > _IDLE_HEARTBEAT_S and now - last_hb_wall > _IDLE_HEARTBEAT_S:
                self.link.send(sim.heartbeat())  # liveness while nobody ticks
                last_hb_wall = now
            if not msgs:
                self._wait(_IDLE_WAIT_S)
