"""The embedded vehicle: the thesis's quadrotor behind a MAVLink endpoint, acting like ArduCopter SITL.

With no autopilot at hand ``sitl-ctl fly`` still flies something real over a real link:
this module puts the project's plant ((4.1)-(4.4), App. G motors and mixer,
``sitl_ctl.model``), its sensor models and a simulated pilot behind a MAVLink 2 endpoint
on loopback, and behaves like ArduCopter SITL wherever the runtime depends on it:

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
- RC_CHANNELS_OVERRIDE by ArduPilot's rules (GCS_Common.cpp handle_rc_channels_override):
  only from the GCS system id (MAV_GCS_SYSID, 255); channels 1-8: 65535 ignore, 0 release,
  else override; channels 9-16: 0 and 65535 ignore, 65534 release; each channel times out
  RC_OVERRIDE_TIME s after its last override (-1 never, 0 disables overrides).
  RC_CHANNELS reports the channels after overrides, as ArduPilot does.
- STABILIZE/ALT_HOLD: roll/pitch sticks -> angle targets by ArduCopter's own mapping
  (``sitl_ctl.link.ardupilot``: norm_input_dz, rc_input_to_roll_pitch with ANGLE_MAX), yaw
  stick -> yaw rate (PILOT_Y_RATE); STABILIZE throttle through ArduCopter's throttle curve
  (mid stick = MOT_THST_HOVER) with angle boost; ALT_HOLD throttle stick = climb rate
  (THR_DZ dead band, PILOT_SPEED_UP) into a P-position / PI-velocity vertical loop.
- GUIDED_NOGPS: SET_ATTITUDE_TARGET body rates into the rate loop; thrust is a thrust
  (throttle 0..1) when GUID_OPTIONS & 8, else a climb rate (0.5 = hold, as
  handle_message_set_attitude_target); after GUID_TIMEOUT s without a target it levels and
  holds altitude, as ModeGuided's angle timeout.
- Motors passthrough: SERVOn_FUNCTION 51..66 = RCIN1..16 passes that RC channel to motor
  output n, **armed or not**, as ArduPilot does (that is why ``motors`` mode is SITL or
  props-off only).
- A simulated pilot (``pilot.py``) holds the throttle (altitude truly manual) and has an
  engage switch (RC7); ``NAMED_VALUE_INT`` "ENGAGE" 0/1 flips it (a test hook of this
  vehicle only, not an ArduPilot feature).

The autopilot's own controllers (angle P 4.5 1/s as ArduCopter's ATC_ANG_*_P default, rate
PI on angular acceleration, torque = I alpha + omega x I omega) run at the physics rate,
1 kHz. They are simple stand-ins for AC_AttitudeControl, tuned for the QAV250 model, not a
copy of it. SCHED_LOOP_RATE reports that loop rate (1000 by default; ``--sched-loop-rate 400``
for a stock ArduCopter) and caps stream rates at 0.8 x itself, as on ArduPilot: at 400 a
400 Hz request becomes 3 ms (333 Hz). Note ArduPilot's whole-millisecond intervals too:
400 Hz = 2500 us -> 2 ms (500 Hz) when not capped.

Time
----
Physics runs at ``physics_hz`` (1 kHz). Without ``lockstep`` simulated time follows the
wall clock (monotonic), catching up in bursts after a stall and giving up the backlog when
more than 0.1 s behind (counted in ``stats["resyncs"]``).

Lockstep protocol (``--lockstep``, ``rate_hz`` = the controller's rate)
------------------------------------------------------------------------
Simulated time advances only when the controller has answered:

1. When a client is present the vehicle emits, at t = 0, every stream due at t = 0.
2. Each *tick message* from the GCS system id (MAV_GCS_SYSID) advances simulated time by
   exactly one control period P = 1/rate_hz: RC_CHANNELS_OVERRIDE, SET_ATTITUDE_TARGET, or
   TIMESYNC with tc1 == 0 (send TIMESYNC on ticks where no command goes out, including
   during preflight: streams only flow while ticks come). Send exactly one tick message per
   tick; two in a row advance two periods. The command is applied first, then time advances.
3. The period is integrated in ceil(P x physics_hz) equal physics steps; every stream whose
   deadline falls in (t, t + P] is emitted at the physics step that reaches it, stamped with
   that step's simulated time (time_boot_ms / time_usec), all in one write after the step.
4. After each tick's messages the vehicle sends SYSTEM_TIME (time_boot_ms = the new simulated
   time, time_unix_usec = 0): the end-of-tick marker. Wait for it rather than for a stream
   message, whose interval (whole milliseconds, capped) need not divide the period.
5. Everything else (commands, parameters, SET_MESSAGE_INTERVAL) is answered at once without
   advancing time. HEARTBEAT goes out at 1 Hz of simulated time, and also every 0.5 s of
   wall time while no tick comes (liveness only; it carries the same state).

So a flight in lockstep is a deterministic function of the seed and the commands, however
loaded the machine is. Only the controller should send tick messages from the GCS system id:
a second GCS on 255 (MAVProxy sending overrides) would advance time too; peers with other
ids (MAVSDK's TIMESYNC from 245) do not.

Python API
----------
``EmbeddedVehicle(VehicleConfig(...)).start()`` runs the vehicle in a subprocess
(``python -m sitl_ctl.cli vehicle``, the second core) or, with ``mode="thread"``, in a
daemon thread; ``.url`` is the connection string for the client (``tcp:127.0.0.1:PORT``),
``.stop()`` ends it. ``VehicleSim`` is the socket-free core that tests drive directly.
"""
from __future__ import annotations

import math
import os
import select
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, replace

import numpy as np

from sitl_ctl import geo
from sitl_ctl.frames import q_to_euler
from sitl_ctl.link.ardupilot import (
    COPTER_MODES,
    input_expo,
    norm_input_dz,
    rc_input_to_roll_pitch,
)
from sitl_ctl.link.connection import Link, LinkError, mavlink, open_link, parse_url
from sitl_ctl.model.dynamics import Plant, hover_state
from sitl_ctl.model.mixer import Mixer
from sitl_ctl.model.params import VehicleParams, load_vehicle
from sitl_ctl.estimation.magfield import decimal_year
from sitl_ctl.model.sensors import SensorModel, SensorParams
from sitl_ctl.sim.pilot import PilotParams, SimulatedPilot, parse_stick_profile

__all__ = ["VehicleConfig", "VehicleSim", "VehicleServer", "EmbeddedVehicle", "default_params",
           "client_url_for", "SUPPORTED_MODES"]

DEFAULT_LISTEN = "tcpin:127.0.0.1:5760"
SUPPORTED_MODES = {"STABILIZE": 0, "ALT_HOLD": 2, "GUIDED_NOGPS": 20}
_GRAVITY_MSS = 9.80665  # ArduPilot GRAVITY_MSS (the g of milli-g on the wire)
_N_RC = 16  # ArduPilot NUM_RC_CHANNELS


@dataclass(frozen=True)
class VehicleConfig:
    listen: str = DEFAULT_LISTEN
    lockstep: bool = False
    rate_hz: float = 100.0  # the controller's rate: one lockstep tick = 1 / rate_hz
    physics_hz: float = 1000.0
    wind_m_s: float = 0.0  # constant wind speed
    wind_from_deg: float = 0.0  # direction it blows from (0 = from the north)
    drag_n_s_m: float | None = None  # None: the vehicle file's (0), or 0.1 when wind is set
    seed: int = 0
    start: str = "air"  # "air": armed, hovering at start_alt_m; "ground": disarmed on the ground
    start_alt_m: float = 10.0
    start_mode: str = "STABILIZE"
    system_id: int = 1
    sched_loop_rate_hz: float | None = None  # None: physics_hz, the rate our autopilot loop runs at
    gcs_sysid_param: str = "MAV_GCS_SYSID"  # "SYSID_MYGCS" to look like ArduPilot < 4.7
    engage_at_s: float | None = None  # the pilot flips his engage switch at this sim time
    sensor_noise: bool = True
    vehicle_file: str | None = None  # VehicleParams TOML; None = the packaged QAV250
    tlog_path: str | None = None  # the vehicle's own tlog (optional)
    home: tuple[float, float, float] | None = None  # (lat, lon, alt); None = sensor defaults
    pilot_sticks: str | None = None  # scripted stick profile, sim time (sim/pilot.py parse_stick_profile)

    def __post_init__(self):
        parse_url(self.listen)  # raises LinkError with a clear message
        if not (math.isfinite(self.rate_hz) and 1.0 <= self.rate_hz <= 1000.0):
            raise ValueError(f"rate_hz must be in [1, 1000], got {self.rate_hz}")
        if not (math.isfinite(self.physics_hz) and 100.0 <= self.physics_hz <= 10000.0):
            raise ValueError(f"physics_hz must be in [100, 10000], got {self.physics_hz}")
        if not (math.isfinite(self.wind_m_s) and 0.0 <= self.wind_m_s <= 30.0):
            raise ValueError(f"wind_m_s must be in [0, 30], got {self.wind_m_s}")
        if self.start not in ("air", "ground"):
            raise ValueError(f"start must be 'air' or 'ground', got {self.start!r}")
        if self.start_mode not in SUPPORTED_MODES:
            raise ValueError(f"start_mode must be one of {sorted(SUPPORTED_MODES)}, got {self.start_mode!r}")
        if not (math.isfinite(self.start_alt_m) and 0.0 <= self.start_alt_m <= 500.0):
            raise ValueError(f"start_alt_m must be in [0, 500], got {self.start_alt_m}")
        if self.gcs_sysid_param not in ("MAV_GCS_SYSID", "SYSID_MYGCS"):
            raise ValueError("gcs_sysid_param must be MAV_GCS_SYSID or SYSID_MYGCS")
        if not 1 <= self.system_id <= 254:
            raise ValueError("system_id must be 1..254")
        if self.sched_loop_rate_hz is not None and not (50.0 <= self.sched_loop_rate_hz <= 10000.0):
            raise ValueError(f"sched_loop_rate_hz must be in [50, 10000], got {self.sched_loop_rate_hz}")
        parse_stick_profile(self.pilot_sticks)  # raises ValueError naming the bad segment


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
    raise LinkError(f"the embedded vehicle listens with tcpin: or udpin:, not {listen!r}")


def default_params(vehicle: VehicleParams, cfg: VehicleConfig) -> dict[str, list]:
    """name -> [value, MAV_PARAM_TYPE]: ArduCopter defaults for what this vehicle implements."""
    T = mavlink
    i8, i16, i32, f32 = T.MAV_PARAM_TYPE_INT8, T.MAV_PARAM_TYPE_INT16, T.MAV_PARAM_TYPE_INT32, T.MAV_PARAM_TYPE_REAL32
    max_thrust = 4.0 * (vehicle.pwm_max_us - vehicle.pwm_zero_thrust_us) * vehicle.c_f_n_per_us
    p: dict[str, list] = {
        "FORMAT_VERSION": [120, i16],
        "SYSID_THISMAV": [cfg.system_id, i16],
        cfg.gcs_sysid_param: [255, i16],
        "ANGLE_MAX": [3000, i16],  # cdeg
        "RC_OVERRIDE_TIME": [3.0, f32],  # s
        "GUID_OPTIONS": [0, i32],
        "GUID_TIMEOUT": [3.0, f32],  # s
        "SCHED_LOOP_RATE": [int(cfg.sched_loop_rate_hz or cfg.physics_hz), i16],
        "PILOT_Y_RATE": [202.5, f32],  # deg/s
        "PILOT_Y_EXPO": [0.0, f32],
        "PILOT_SPEED_UP": [250, i16],  # cm/s
        "PILOT_SPEED_DN": [0, i16],  # 0 = PILOT_SPEED_UP
        "THR_DZ": [100, i16],  # of 1000
        "MOT_THST_HOVER": [round(vehicle.weight_n / max_thrust, 4), f32],  # as learned in flight
        "MOT_PWM_MIN": [int(vehicle.pwm_min_us), i16],
        "MOT_PWM_MAX": [int(vehicle.pwm_max_us), i16],
        "FRAME_CLASS": [1, i8],  # quad
        "FRAME_TYPE": [1, i8],  # X
        "RCMAP_ROLL": [1, i8], "RCMAP_PITCH": [2, i8], "RCMAP_THROTTLE": [3, i8], "RCMAP_YAW": [4, i8],
        "FLTMODE_CH": [5, i8],
        "ATC_ANG_RLL_P": [4.5, f32], "ATC_ANG_PIT_P": [4.5, f32], "ATC_ANG_YAW_P": [4.5, f32],
    }
    for ch in range(1, _N_RC + 1):
        dz = 30 if ch == 3 else (20 if ch in (1, 2, 4) else 0)  # Copter::default_dead_zones
        sitl = ch <= 8  # Tools/autotest/default_params/copter.parm calibrates RC1..8 to 1000/1500/2000
        p[f"RC{ch}_MIN"] = [1000 if sitl else 1100, i16]  # RC_Channel defaults 1100/1500/1900 beyond
        p[f"RC{ch}_TRIM"] = [1500, i16]
        p[f"RC{ch}_MAX"] = [2000 if sitl else 1900, i16]
        p[f"RC{ch}_DZ"] = [dz, i16]
        p[f"RC{ch}_REVERSED"] = [0, i8]
    for n in range(1, 9):
        p[f"SERVO{n}_FUNCTION"] = [32 + n if n <= 4 else 0, i16]  # 33..36 = Motor1..4
    return p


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

_TICK_TYPES = ("RC_CHANNELS_OVERRIDE", "SET_ATTITUDE_TARGET", "TIMESYNC")


def _clamp(v, lo, hi):
    return lo if v < lo else (hi if v > hi else v)


def _i16(v: float) -> int:
    return int(_clamp(round(v), -32768, 32767))


class VehicleSim:
    """The socket-free vehicle: feed it messages with ``handle``, advance it with ``step``
    / ``advance``, collect what it would send from ``take_outbox``."""

    def __init__(self, cfg: VehicleConfig = VehicleConfig()):
        self.cfg = cfg
        vehicle = load_vehicle(cfg.vehicle_file)
        drag = cfg.drag_n_s_m
        if drag is None:
            drag = vehicle.linear_drag_n_s_m if (cfg.wind_m_s == 0.0 or vehicle.linear_drag_n_s_m > 0) else 0.1
        self.vehicle = replace(vehicle, linear_drag_n_s_m=float(drag))
        self.sysid = cfg.system_id
        self.compid = mavlink.MAV_COMP_ID_AUTOPILOT1
        rng = np.random.default_rng(cfg.seed)
        self._rng_pilot, self._rng_sensors = rng.spawn(2)
        # the field of today (the WMM at home), as the companion's estimator looks it up
        home = {} if cfg.home is None else dict(home_lat_deg=cfg.home[0], home_lon_deg=cfg.home[1],
                                                 home_alt_m=cfg.home[2])
        sp = SensorParams(mag_year=decimal_year(time.time()), **home)
        if not cfg.sensor_noise:
            sp = sp.noiseless()
        self.sensor_params = sp
        self.home = sp.home
        self.sensors = SensorModel(sp, self._rng_sensors, self.vehicle.g_m_s2)
        self.mixer = Mixer(self.vehicle)
        self.max_thrust_n = self.vehicle.max_thrust_n
        self.params = default_params(self.vehicle, cfg)
        self._param_names = list(self.params)
        # parameter keys precomputed: the step runs 1000 times a second
        self._k_rc = {ch: (f"RC{ch}_MIN", f"RC{ch}_TRIM", f"RC{ch}_MAX", f"RC{ch}_DZ", f"RC{ch}_REVERSED")
                      for ch in range(1, _N_RC + 1)}
        self._k_servo = tuple(f"SERVO{n}_FUNCTION" for n in range(1, 5))
        w = cfg.wind_m_s
        a = math.radians(cfg.wind_from_deg)
        self.wind_ned = np.array([-w * math.cos(a), -w * math.sin(a), 0.0])  # blows *from* wind_from_deg
        x0 = hover_state((0.0, 0.0, -cfg.start_alt_m if cfg.start == "air" else 0.0))
        self.plant = Plant(self.vehicle, x0)
        self.t = 0.0
        self.armed = cfg.start == "air"
        self.landed = cfg.start == "ground"
        self.mode = SUPPORTED_MODES[cfg.start_mode]
        self.pilot = SimulatedPilot(PilotParams(target_alt_m=cfg.start_alt_m,
                                                stick_profile=parse_stick_profile(cfg.pilot_sticks)), self._rng_pilot)
        # RC: the pilot's radio, then overrides per channel (value, last time)
        self.rc_radio = [0] * _N_RC
        self.rc_override = [0] * _N_RC
        self.rc_override_t = [-math.inf] * _N_RC
        self.rc = [0] * _N_RC
        self.pwm_out = [1000.0] * 4
        # controller state
        self._yaw_t = 0.0
        self._int_rate = [0.0, 0.0, 0.0]
        self._alt_t = -x0[2]
        self._int_vz = 0.0
        self._guided = None  # (t_received, q or None, body rates (3), thrust or climb rate, use_thrust)
        self.thrust_n = self.vehicle.weight_n
        self.torque_nm = (0.0, 0.0, 0.0)
        # sensors' latest samples
        self.imu = None
        self.mag = None
        self.gps = None
        # streams: msgid -> [interval_s (0 = off), next_due]
        self.streams: dict[int, list[float]] = {}
        for mid, hz in _STREAM_DEFAULT_HZ.items():
            self.streams[mid] = [1.0 / hz if hz > 0 else 0.0, 0.0]
        self._outbox: list = []
        self._engage_pending = cfg.engage_at_s is not None
        self.ticks = 0
        self.stats = {"rc_override_rejected_sysid": 0, "resyncs": 0, "physics_steps": 0, "ticks": 0}
        self._set_yaw_target_from_state()
        self._sample_sensors()

    # -- parameters ------------------------------------------------------------------
    def param(self, name: str) -> float:
        return self.params[name][0]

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
        """A lockstep tick message (see the module docstring)."""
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
        if m.get_srcSystem() != self.gcs_sysid:
            self.stats["rc_override_rejected_sysid"] += 1
            return  # "Only accept control from our gcs"
        now = self.t
        for i in range(_N_RC):
            v = int(getattr(m, f"chan{i + 1}_raw"))
            if i < 8:
                if v == 65535:
                    continue  # ignore
                self.rc_override[i] = v  # 0 = release
                self.rc_override_t[i] = now
            else:
                if v in (0, 65535):
                    continue  # ignore on 9-16
                self.rc_override[i] = 0 if v == 65534 else v  # UINT16_MAX-1 = release
                self.rc_override_t[i] = now

    def _on_set_attitude_target(self, m) -> None:
        if self.mode != SUPPORTED_MODES["GUIDED_NOGPS"]:
            return  # "exit if vehicle is not in Guided mode"
        tm = m.type_mask
        rates_ignored = [bool(tm & b) for b in (1, 2, 4)]
        if tm & mavlink.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE:
            self._guided = None
            return
        q = None
        if not tm & mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE:
            q = [float(c) for c in m.q]
            n = math.sqrt(sum(c * c for c in q))
            if not (math.isfinite(n) and abs(n - 1.0) < 1e-3):
                self._guided = None  # "The attitude quaternion is ill-defined"
                return
        if all(rates_ignored):
            rates = (0.0, 0.0, 0.0)
        elif any(rates_ignored):
            self._guided = None  # "The body rates are ill-defined"
            return
        else:
            rates = (float(m.body_roll_rate), float(m.body_pitch_rate), float(m.body_yaw_rate))
        thrust = float(m.thrust)
        if not all(math.isfinite(c) for c in (*rates, thrust)):
            self._guided = None
            return
        use_thrust = bool(int(self.param("GUID_OPTIONS")) & 8)
        if use_thrust:
            value = _clamp(thrust, -1.0, 1.0)
        else:
            thrust = _clamp(thrust, 0.0, 1.0)
            up = self.param("PILOT_SPEED_UP") * 0.01  # stands in for WPNAV_SPEED_UP (and _DN: same here)
            value = 0.0 if thrust == 0.5 else (thrust - 0.5) * 2.0 * up
        self._guided = (self.t, q, rates, value, use_thrust)

    def _on_timesync(self, m) -> None:
        if m.tc1 == 0:
            self._emit(mavlink.MAVLink_timesync_message(int(self.t * 1e9) + 1, m.ts1))

    def _on_heartbeat(self, m) -> None:
        pass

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
        if custom_mode not in SUPPORTED_MODES.values():
            return mavlink.MAV_RESULT_FAILED
        if custom_mode != self.mode:
            self.mode = custom_mode
            self._alt_t = -self.plant.x[2]
            self._int_vz = 0.0
            self._guided = None
            self._set_yaw_target_from_state()
        return mavlink.MAV_RESULT_ACCEPTED

    def _on_command_int(self, m) -> None:
        self._command(m, int(m.command), [m.param1, m.param2, m.param3, m.param4, m.x, m.y, m.z])

    def _on_command_long(self, m) -> None:
        self._command(m, int(m.command), [m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7])

    def _command(self, m, cmd: int, p: list) -> None:
        C = mavlink
        if cmd == C.MAV_CMD_COMPONENT_ARM_DISARM:
            arm = p[0] > 0.5
            if arm and not self.armed:
                self.armed = True
                self._set_yaw_target_from_state()
                self._int_rate = [0.0, 0.0, 0.0]
                self._alt_t = -self.plant.x[2]
            elif not arm:
                self.armed = False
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
            else:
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
        if interval_us == 0:
            hz = _STREAM_DEFAULT_HZ.get(msg_id, 0.0)
            if hz <= 0:
                return mavlink.MAV_RESULT_FAILED  # no default interval
            interval_ms = int(1000.0 / hz)
        elif interval_us == -1:
            interval_ms = 0
        elif interval_us < 1000:
            interval_ms = 1
        elif interval_us > 60_000_000:
            interval_ms = 60000
        else:
            interval_ms = interval_us // 1000
        loop_period_us = 1.0e6 / max(1.0, float(self.param("SCHED_LOOP_RATE")))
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

    # parameters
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

    # -- RC ----------------------------------------------------------------------------
    def _update_rc(self) -> None:
        radio = self.pilot.update(self.t, -self.plant.x[2], -self.plant.x[5])
        timeout = float(self.param("RC_OVERRIDE_TIME"))
        for i in range(_N_RC):
            self.rc_radio[i] = radio[i]
            ov = self.rc_override[i]
            active = ov > 0 and (timeout < 0 or (timeout > 0 and self.t - self.rc_override_t[i] < timeout))
            self.rc[i] = ov if active else radio[i]

    def override_active(self, ch: int) -> bool:
        timeout = float(self.param("RC_OVERRIDE_TIME"))
        i = ch - 1
        return self.rc_override[i] > 0 and (timeout < 0 or (timeout > 0 and self.t - self.rc_override_t[i] < timeout))

    def _norm(self, ch: int) -> float:
        p = self.params
        k = self._k_rc[ch]
        return norm_input_dz(self.rc[ch - 1], p[k[0]][0], p[k[1]][0], p[k[2]][0], p[k[3]][0], bool(p[k[4]][0]))

    def _throttle_range(self) -> tuple[int, int, int]:
        """(RCn_MIN, RCn_MAX, RCn_MIN + RCn_DZ) of the throttle channel, in whole us."""
        k = self._k_rc[int(self.param("RCMAP_THROTTLE"))]
        p = self.params
        lo, hi = int(p[k[0]][0]), int(p[k[2]][0])
        return lo, hi, lo + int(p[k[3]][0])

    def _throttle_control(self) -> float:
        """channel_throttle->get_control_in() / 1000: 0..1 above RC3_MIN + dead zone, in
        RC_Channel::pwm_to_range_dz's integer arithmetic (control_in is an int16 of 0..1000)."""
        ch = int(self.param("RCMAP_THROTTLE"))
        k = self._k_rc[ch]
        lo, hi, low = self._throttle_range()
        r = int(_clamp(int(self.rc[ch - 1]), lo, hi))
        if self.params[k[4]][0]:
            r = hi - (r - lo)
        return (1000 * (r - low) // (hi - low)) / 1000.0 if r > low and hi > low else 0.0

    def _throttle_mid(self) -> int:
        """RC_Channel::get_control_mid(): control_in at (RCn_MIN + RCn_MAX) / 2 (484 of 1000
        for 1000..2000 with the throttle's 30 us dead zone), 500 if degenerate
        (Copter::get_throttle_mid's divide-by-zero guard)."""
        lo, hi, low = self._throttle_range()
        mid = 1000 * ((lo + hi) // 2 - low) // (hi - low) if hi > low else 0
        return mid if 0 < mid < 1000 else 500

    # -- controllers -------------------------------------------------------------------
    def _set_yaw_target_from_state(self) -> None:
        self._yaw_t = float(q_to_euler(self.plant.x[6:10])[2])

    def _pilot_attitude_targets(self, dt: float):
        """STABILIZE/ALT_HOLD: (roll_t, pitch_t, yaw_rate_t) from the sticks."""
        amax = math.radians(self.param("ANGLE_MAX") / 100.0)
        r_in = self._norm(int(self.param("RCMAP_ROLL")))
        p_in = self._norm(int(self.param("RCMAP_PITCH")))
        y_in = self._norm(int(self.param("RCMAP_YAW")))
        roll_t, pitch_t = rc_input_to_roll_pitch(r_in, p_in, amax, amax)
        yaw_rate = math.radians(self.param("PILOT_Y_RATE")) * input_expo(y_in, float(self.param("PILOT_Y_EXPO")))
        return roll_t, pitch_t, yaw_rate

    def _attitude_to_rates(self, roll_t, pitch_t, yaw_rate_t, dt):
        """Angle P (ATC_ANG_*_P) on the body-frame attitude error, yaw-rate feed-forward."""
        x = self.plant.x
        q0, q1, q2, q3 = x[6], x[7], x[8], x[9]
        yaw = math.atan2(2.0 * (q0 * q3 + q1 * q2), 1.0 - 2.0 * (q2 * q2 + q3 * q3))
        self._yaw_t += yaw_rate_t * dt
        e = math.remainder(self._yaw_t - yaw, 2.0 * math.pi)
        if abs(e) > 0.5:  # keep the yaw target within reach (ArduPilot limits its error too)
            self._yaw_t = yaw + math.copysign(0.5, e)
        # target quaternion (2.28), then q_e = Q^-1 (x) Q_t in body axes
        cr, sr = math.cos(0.5 * roll_t), math.sin(0.5 * roll_t)
        cp, sp = math.cos(0.5 * pitch_t), math.sin(0.5 * pitch_t)
        cy, sy = math.cos(0.5 * self._yaw_t), math.sin(0.5 * self._yaw_t)
        t0 = cr * cp * cy + sr * sp * sy
        t1 = sr * cp * cy - cr * sp * sy
        t2 = cr * sp * cy + sr * cp * sy
        t3 = cr * cp * sy - sr * sp * cy
        # conj(q) (x) t
        w = q0 * t0 + q1 * t1 + q2 * t2 + q3 * t3
        vx = q0 * t1 - q1 * t0 - q2 * t3 + q3 * t2
        vy = q0 * t2 + q1 * t3 - q2 * t0 - q3 * t1
        vz = q0 * t3 - q1 * t2 + q2 * t1 - q3 * t0
        if w < 0:
            w, vx, vy, vz = -w, -vx, -vy, -vz
        n = math.sqrt(vx * vx + vy * vy + vz * vz)
        k = 2.0 * math.atan2(n, w) / n if n > 1e-12 else 2.0
        kr, kp, ky = self.param("ATC_ANG_RLL_P"), self.param("ATC_ANG_PIT_P"), self.param("ATC_ANG_YAW_P")
        # yaw-rate feed-forward: earth z in body axes = R_ib e3 (2.30)
        ez = (2.0 * (q1 * q3 - q0 * q2), 2.0 * (q2 * q3 + q0 * q1), 1.0 - 2.0 * (q1 * q1 + q2 * q2))
        return (kr * k * vx + yaw_rate_t * ez[0], kp * k * vy + yaw_rate_t * ez[1], ky * k * vz + yaw_rate_t * ez[2])

    _RATE_KP = 25.0  # 1/s: angular-acceleration per rate error (rate-loop bandwidth)
    _RATE_KI = 30.0  # 1/s^2
    _RATE_I_MAX = 8.0  # rad/s^2
    _RATE_MAX = 3.5  # rad/s (200 deg/s)

    def _rates_to_torque(self, rt, dt):
        x = self.plant.x
        w = (x[10], x[11], x[12])
        I = self.plant.inertia
        tau = []
        for i in range(3):
            err = _clamp(rt[i], -self._RATE_MAX, self._RATE_MAX) - w[i]
            self._int_rate[i] = _clamp(self._int_rate[i] + self._RATE_KI * err * dt, -self._RATE_I_MAX, self._RATE_I_MAX)
            tau.append(I[i] * (self._RATE_KP * err + self._int_rate[i]))
        # + omega x (I omega): cancel the gyroscopic term of (4.4)
        Iw = (I[0] * w[0], I[1] * w[1], I[2] * w[2])
        tau[0] += w[1] * Iw[2] - w[2] * Iw[1]
        tau[1] += w[2] * Iw[0] - w[0] * Iw[2]
        tau[2] += w[0] * Iw[1] - w[1] * Iw[0]
        return tau

    def _cos_tilt(self) -> float:
        x = self.plant.x
        return 1.0 - 2.0 * (x[7] * x[7] + x[8] * x[8])

    def _stabilize_throttle(self, thr_ctl: float) -> float:
        """Mode::get_pilot_desired_throttle(): mid stick = MOT_THST_HOVER, then angle boost.
        ``thr_ctl`` = throttle control_in / 1000. The stick is first normalised about
        mid_stick = get_control_mid() (two branches, so that the centred stick, 1500 us, is
        exactly 0.5 and hence exactly MOT_THST_HOVER), then the expo curve."""
        ctl, mid = round(thr_ctl * 1000.0), self._throttle_mid()
        thr_in = ctl * 0.5 / mid if ctl < mid else 0.5 + (ctl - mid) * 0.5 / (1000 - mid)
        thr_mid = _clamp(float(self.param("MOT_THST_HOVER")), 0.125, 0.6875)
        expo = _clamp(-(thr_mid - 0.5) / 0.375, -0.5, 1.0)
        return self._boosted(thr_in * (1.0 - expo) + expo * thr_in ** 3)

    def _boosted(self, throttle: float) -> float:
        """AC_AttitudeControl_Multi::get_throttle_boosted: / cos(tilt), fading out when inverted."""
        c = self._cos_tilt()
        inverted = _clamp(10.0 * c, 0.0, 1.0)
        return throttle * inverted / _clamp(c, 0.1, 1.0)

    def _climb_from_stick(self) -> float:
        """Mode::get_pilot_desired_climb_rate() with THR_DZ, PILOT_SPEED_UP (m/s)."""
        from sitl_ctl.control.altitude import pilot_climb_rate

        up = self.param("PILOT_SPEED_UP") * 0.01
        dn = (self.param("PILOT_SPEED_DN") or self.param("PILOT_SPEED_UP")) * 0.01
        return pilot_climb_rate(self._throttle_control() * 1000.0, 500.0, float(self.param("THR_DZ")), up, dn)

    def _vertical_thrust(self, climb_t: float, dt: float) -> float:
        """P position / PI velocity on altitude -> thrust (N), tilt-compensated."""
        x = self.plant.x
        alt, v_up = -x[2], -x[5]
        self._alt_t = _clamp(self._alt_t + climb_t * dt, alt - 3.0, alt + 3.0)
        v_t = _clamp(climb_t + 1.0 * (self._alt_t - alt), -3.0, 3.0)
        err = v_t - v_up
        self._int_vz = _clamp(self._int_vz + 2.0 * err * dt, -3.0, 3.0)
        a_up = 4.0 * err + self._int_vz
        t = self.vehicle.mass_kg * (self.vehicle.g_m_s2 + a_up) / _clamp(self._cos_tilt(), 0.5, 1.0)
        return _clamp(t, 0.0, self.max_thrust_n)

    def _autopilot(self, dt: float):
        """(thrust_n, torque_nm) of the flight mode, or None when disarmed."""
        if not self.armed:
            self._int_rate = [0.0, 0.0, 0.0]
            return None
        if self.mode == SUPPORTED_MODES["GUIDED_NOGPS"]:
            g = self._guided
            timeout = float(self.param("GUID_TIMEOUT"))
            if g is None or self.t - g[0] > timeout:
                rates = self._attitude_to_rates(0.0, 0.0, 0.0, dt)  # level, hold heading
                thrust = self._vertical_thrust(0.0, dt)
            else:
                _t, q, body_rates, value, use_thrust = g
                if q is None:
                    rates = body_rates
                    self._set_yaw_target_from_state()
                else:
                    e = q_to_euler(np.array(q))
                    self._yaw_t = float(e[2])
                    rates = self._attitude_to_rates(float(e[0]), float(e[1]), 0.0, dt)
                    rates = (rates[0] + body_rates[0], rates[1] + body_rates[1], rates[2] + body_rates[2])
                if use_thrust:
                    # set_throttle_out(thrust, apply_angle_boost=true, ...) in angle_control_run
                    thrust = _clamp(self._boosted(_clamp(value, 0.0, 1.0)), 0.0, 1.0) * self.max_thrust_n
                    self._alt_t = -self.plant.x[2]
                else:
                    thrust = self._vertical_thrust(value, dt)
            return thrust, self._rates_to_torque(rates, dt)
        roll_t, pitch_t, yaw_rate = self._pilot_attitude_targets(dt)
        rates = self._attitude_to_rates(roll_t, pitch_t, yaw_rate, dt)
        if self.mode == SUPPORTED_MODES["ALT_HOLD"]:
            thrust = self._vertical_thrust(self._climb_from_stick(), dt)
        else:
            tc = self._throttle_control()
            thrust = _clamp(self._stabilize_throttle(tc), 0.0, 1.0) * self.max_thrust_n
            if tc <= 0.0:
                self._int_rate = [0.0, 0.0, 0.0]  # throttle at zero: relax the rate controller
        return thrust, self._rates_to_torque(rates, dt)

    # -- physics -----------------------------------------------------------------------
    def step(self, dt: float) -> None:
        """One physics step: pilot/RC, autopilot, motors (and passthrough), plant, sensors."""
        self._update_rc()
        cmd = self._autopilot(dt)
        pwm_ctrl = None
        if cmd is not None:
            self.thrust_n, tau = cmd
            self.torque_nm = tuple(tau)
            pwm_ctrl, _sat = self.mixer.pwm_from_thrust_torque(self.thrust_n, tau)
        for i in range(4):
            f = int(self.params[self._k_servo[i]][0])
            if 51 <= f <= 66:
                self.pwm_out[i] = float(self.rc[f - 51])  # RCINn passthrough, armed or not
            elif f == 33 + i and pwm_ctrl is not None:
                self.pwm_out[i] = float(pwm_ctrl[i])
            else:
                self.pwm_out[i] = 1000.0  # disarmed / no function: motor stopped
        self.plant.step_pwm(dt, self.pwm_out, self.wind_ned)
        self.t += dt
        self._ground()
        self.stats["physics_steps"] += 1
        self._sample_sensors()
        if self._engage_pending and self.t >= self.cfg.engage_at_s:
            self._engage_pending = False  # once: the switch may be flipped back later
            self.pilot.set_engage(True)

    def _ground(self) -> None:
        """Flat ground at D = 0: no falling through it; resting there when thrust < weight."""
        x = self.plant.x
        if x[2] >= 0.0:
            thrust = sum(max(0.0, p - self.vehicle.pwm_zero_thrust_us) for p in self.pwm_out) * self.vehicle.c_f_n_per_us
            if x[5] > 0.0 or thrust < self.vehicle.weight_n:
                yaw = float(q_to_euler(x[6:10])[2])
                x[2] = 0.0
                x[3:6] = 0.0
                x[6:10] = (math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw))
                x[10:13] = 0.0
                self.plant.accel_ned_m_s2 = np.zeros(3)
                self.landed = True
        else:
            self.landed = False

    def _sample_sensors(self) -> None:
        for s in self.sensors.poll(self.t, self.plant.x, self.plant.accel_ned_m_s2):
            name = type(s).__name__
            if name == "ImuSample":
                self.imu = s
            elif name == "MagSample":
                self.mag = s
            else:
                self.gps = s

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
        """Advance by ``duration_s`` in equal physics steps no longer than 1/physics_hz."""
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
                                                     mg[0], mg[1], mg[2], 0.0, 0.0, 0.0, 25.0, 0x1FF)
            k = 1000.0 / _GRAVITY_MSS
            vals = (_i16(a[0] * k), _i16(a[1] * k), _i16(a[2] * k), _i16(g[0] * 1e3), _i16(g[1] * 1e3),
                    _i16(g[2] * 1e3), _i16(mg[0] * 1e3), _i16(mg[1] * 1e3), _i16(mg[2] * 1e3))
            if mid == C.MAVLINK_MSG_ID_SCALED_IMU:
                return C.MAVLink_scaled_imu_message(int(self.imu.t_s * 1000.0 + 1e-6), *vals, 2500)
            return C.MAVLink_raw_imu_message(int(self.imu.t_s * 1e6), *vals, 0, 2500)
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
                return C.MAVLink_gps_raw_int_message(int(self.t * 1e6), 0, 0, 0, 0, 65535, 65535, 65535, 65535, 0)
            vel, cog = 65535, 65535
            if g.v_ned_m_s is not None:
                vel = int(round(math.hypot(g.v_ned_m_s[0], g.v_ned_m_s[1]) * 100.0))
                cog = int(round(math.degrees(math.atan2(g.v_ned_m_s[1], g.v_ned_m_s[0])) * 100.0)) % 36000
            # time_usec: the fix's epoch on the boot clock (ArduPilot: last_fix_time_ms * 1000)
            return C.MAVLink_gps_raw_int_message(int(max(0.0, g.t_s) * 1e6), g.fix_type, geo.deg_to_e7(g.lat_deg),
                                                 geo.deg_to_e7(g.lon_deg), int(round(g.alt_m * 1000.0)), 70, 120,
                                                 min(vel, 65534), cog, g.satellites)
        if mid == C.MAVLINK_MSG_ID_RC_CHANNELS:
            n = max(8, max((i + 1 for i in range(_N_RC) if self.rc[i] > 0), default=8))
            ch = [int(v) if v > 0 else 65535 for v in self.rc] + [65535, 65535]
            ch = [ch[i] if i < n else 65535 for i in range(18)]
            return C.MAVLink_rc_channels_message(tb, n, *ch, 255)
        if mid == C.MAVLINK_MSG_ID_ATTITUDE_TARGET:
            # GCS_MAVLINK_Copter::send_attitude_target: the attitude controller's target and the
            # throttle it was given (get_throttle_in: in GUIDED_NOGPS with GUID_OPTIONS & 8 the
            # SET_ATTITUDE_TARGET thrust as received), type_mask 0
            g = self._guided
            if g is not None and self.t - g[0] > float(self.param("GUID_TIMEOUT")):
                g = None  # timed out: levelling on its own
            rates = g[2] if g is not None else (0.0, 0.0, 0.0)
            thr = (_clamp(g[3], 0.0, 1.0) if g is not None and g[4]
                   else self.thrust_n / self.max_thrust_n if self.armed else 0.0)
            return C.MAVLink_attitude_target_message(tb, 0, [float(v) for v in x[6:10]], *rates, thr)
        if mid == C.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW:
            out = [int(round(p)) for p in self.pwm_out] + [0] * 4
            return C.MAVLink_servo_output_raw_message(int(self.t * 1e6) & 0xFFFFFFFF, 0, *out)
        if mid == C.MAVLINK_MSG_ID_SYS_STATUS:
            S = C
            bits = (S.MAV_SYS_STATUS_SENSOR_3D_GYRO | S.MAV_SYS_STATUS_SENSOR_3D_ACCEL | S.MAV_SYS_STATUS_SENSOR_3D_MAG
                    | S.MAV_SYS_STATUS_SENSOR_GPS | S.MAV_SYS_STATUS_SENSOR_RC_RECEIVER
                    | S.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | S.MAV_SYS_STATUS_AHRS)
            return C.MAVLink_sys_status_message(bits, bits, bits, 150, 12600, -1, 90, 0, 0, 0, 0, 0, 0)
        if mid == C.MAVLINK_MSG_ID_VFR_HUD:
            yaw = float(q_to_euler(x[6:10])[2])
            thr = int(_clamp(100.0 * self.thrust_n / self.max_thrust_n, 0, 100)) if self.armed else 0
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
            return C.MAVLink_autopilot_version_message(caps, (4 << 24) | (7 << 16), 0, 0, 0, [0] * 8, [0] * 8, [0] * 8,
                                                       0, 0, 0x5157_0000 | self.sysid)
        return None

    def heartbeat(self):
        C = mavlink
        base = C.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | C.MAV_MODE_FLAG_STABILIZE_ENABLED | C.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        if self.armed:
            base |= C.MAV_MODE_FLAG_SAFETY_ARMED
        status = C.MAV_STATE_ACTIVE if self.armed else C.MAV_STATE_STANDBY
        return C.MAVLink_heartbeat_message(C.MAV_TYPE_QUADROTOR, C.MAV_AUTOPILOT_ARDUPILOTMEGA, base, self.mode, status, 3)

    @property
    def mode_name(self) -> str:
        return COPTER_MODES.get(self.mode, f"MODE({self.mode})")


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
    for custom_mode in (0, 2, 20):  # STABILIZE, ALT_HOLD, GUIDED_NOGPS
        scratch._set_mode(custom_mode)
        scratch.tick()


class VehicleServer:
    """Runs a VehicleSim behind a listening Link until ``stop()`` (or ``max_sim_s``)."""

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
                                    tlog_path=cfg.tlog_path, heartbeat_hz=0.0)
        self.max_sim_s = max_sim_s
        self._stop = threading.Event()

    @property
    def port(self) -> int:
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
        self._next_parent_check = now + 0.5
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
            if now - sim.t > 0.1:  # more than 0.1 s behind: give up the backlog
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
            if started and now - last_tick_wall > 0.5 and now - last_hb_wall > 0.5:
                self.link.send(sim.heartbeat())  # liveness while nobody ticks
                last_hb_wall = now
            if not msgs:
                self._wait(0.05)


# ---------------------------------------------------------------------------------------
# Start/stop from Python (the runtime's `sitl-ctl fly` with no --connect, and the tests)
# ---------------------------------------------------------------------------------------


def _cli_args(cfg: VehicleConfig, listen: str) -> list[str]:
    a = ["vehicle", "--listen", listen, "--rate", repr(cfg.rate_hz), "--seed", str(cfg.seed),
         "--wind", repr(cfg.wind_m_s), "--wind-from", repr(cfg.wind_from_deg), "--start", cfg.start,
         "--start-alt", repr(cfg.start_alt_m), "--mode", cfg.start_mode, "--physics-hz", repr(cfg.physics_hz),
         "--sysid-param", cfg.gcs_sysid_param, "--announce"]
    if cfg.sched_loop_rate_hz is not None:
        a += ["--sched-loop-rate", repr(cfg.sched_loop_rate_hz)]
    if cfg.lockstep:
        a.append("--lockstep")
    if not cfg.sensor_noise:
        a.append("--no-noise")
    if cfg.engage_at_s is not None:
        a += ["--engage-at", repr(cfg.engage_at_s)]
    if cfg.drag_n_s_m is not None:
        a += ["--drag", repr(cfg.drag_n_s_m)]
    if cfg.vehicle_file is not None:
        a += ["--vehicle", cfg.vehicle_file]
    if cfg.tlog_path is not None:
        a += ["--tlog", str(cfg.tlog_path)]
    if cfg.pilot_sticks:
        a += ["--pilot-sticks", cfg.pilot_sticks]
    return a


class EmbeddedVehicle:
    """Start the embedded vehicle in a subprocess (default) or a thread; ``url`` to connect.

    ``listen`` with port 0 picks a free port. The subprocess prints ``READY <url>`` once it
    listens; ``start()`` waits for that line (``timeout_s``, numba's first compile included).
    """

    def __init__(self, config: VehicleConfig | None = None, mode: str = "process", max_sim_s: float | None = None):
        if mode not in ("process", "thread"):
            raise ValueError("mode must be 'process' or 'thread'")
        self.config = config if config is not None else VehicleConfig(listen="tcpin:127.0.0.1:0")
        self.mode = mode
        self.max_sim_s = max_sim_s
        self.url: str | None = None
        self.proc: subprocess.Popen | None = None
        self.server: VehicleServer | None = None
        self._thread: threading.Thread | None = None

    @property
    def port(self) -> int | None:
        return None if self.url is None else int(self.url.rsplit(":", 1)[1])

    def start(self, timeout_s: float = 120.0, notice=None) -> "EmbeddedVehicle":
        """Start it and wait until it listens. ``notice`` (a line sink) hears what it waits
        for if that takes more than a second (the first run compiles the model's kernels),
        and every 10 s that it is still alive."""
        if self.mode == "thread":
            self.server = VehicleServer(self.config, max_sim_s=self.max_sim_s)
            self.url = self.server.client_url
            self._thread = threading.Thread(target=self.server.run, name="embedded-vehicle", daemon=True)
            self._thread.start()
            return self
        argv = [sys.executable, "-m", "sitl_ctl.cli"] + _cli_args(self.config, self.config.listen)
        argv += ["--parent-pid", str(os.getpid())]
        if self.max_sim_s is not None:
            argv += ["--duration", repr(self.max_sim_s)]
        # stderr to a file, not a pipe nobody drains (a full pipe would stall the vehicle)
        self._stderr = tempfile.TemporaryFile(mode="w+")
        self.proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=self._stderr, text=True,
                                     start_new_session=True)
        t0 = time.monotonic()
        deadline = t0 + timeout_s
        next_notice = t0 + 1.0
        line = ""
        while time.monotonic() < deadline:
            if notice is not None and time.monotonic() >= next_notice:
                notice("starting the embedded vehicle (a first run compiles its kernels; cached afterwards) ..."
                       if next_notice == t0 + 1.0 else f"  still starting: {time.monotonic() - t0:.0f} s")
                next_notice = time.monotonic() + 10.0
            r, _w, _x = select.select([self.proc.stdout], [], [], 0.2)
            if r:
                line = self.proc.stdout.readline()
                if line.startswith("READY "):
                    self.url = line.split()[1]
                    return self
                if line == "":
                    break
            if self.proc.poll() is not None:
                break
        err = ""
        if self.proc.poll() is not None:
            self._stderr.seek(0)
            err = self._stderr.read()[-2000:]
        self.stop()
        raise RuntimeError(f"embedded vehicle did not start: {line.strip()} {err}".strip())

    def stop(self, timeout_s: float = 5.0) -> None:
        if self.server is not None:
            self.server.stop()
            if self._thread is not None:
                self._thread.join(timeout_s)
            self.server = None
        if self.proc is not None:
            if self.proc.poll() is None:
                self.proc.send_signal(signal.SIGTERM)
                try:
                    self.proc.wait(timeout_s)
                except subprocess.TimeoutExpired:
                    self.proc.kill()
                    self.proc.wait(timeout_s)
            if self.proc.stdout is not None:
                self.proc.stdout.close()
            self._stderr.close()
            self.proc = None

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

