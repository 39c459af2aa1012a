"""Parameter protocol client (PARAM_REQUEST_READ -> PARAM_VALUE, PARAM_SET -> PARAM_VALUE).

Values come back as float32 in PARAM_VALUE.param_value. ArduPilot casts integers to float
(MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST); PX4 copies their bytes into the float
(PARAM_ENCODE_BYTEWISE), so an INT32 on PX4 must be reinterpreted: ``decode_param_value``
does that when told the vehicle is PX4.

A parameter the vehicle does not have is not answered at all (ArduPilot sends nothing), so
every read has a timeout and a retry count, and a missing parameter reads as None.

This module is the one place that reads ArduPilot's parameters and gives their defaults:
``read_ardupilot_params`` asks the vehicle for the names the runtime depends on (the
lean-angle scale, the override timeout and GCS system id, GUID_OPTIONS, the scheduler rate
that caps stream rates, the throttle curve, and the calibration of the mapped RC channels);
``rc_map``, ``rc_channel`` and ``stick_cal`` turn such a mapping into channel numbers and
calibrations, with ArduPilot's defaults for what is missing (RC_Channel: RCn_MIN 1100,
RCn_TRIM 1500, RCn_MAX 1900, RCn_REVERSED 0; Copter's default dead zones 20 us on roll,
pitch and yaw, 30 us on the throttle); ``read_ardupilot_settings`` is the two together.
The output modes (``sitl_ctl.runtime.outputs``) and the sticks reference build their
settings from these, never from parameter names of their own.
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Iterable, Mapping

if TYPE_CHECKING:  # pymavlink is imported where a message is built, not to read settings
    from sitl_ctl.link.connection import Link

__all__ = [
    "decode_param_value",
    "encode_param_value",
    "ParamClient",
    "StickCal",
    "ArduPilotSettings",
    "read_ardupilot_settings",
    "read_ardupilot_settings_async",
    "read_ardupilot_params",
    "read_ardupilot_params_async",
    "ardupilot_param_names",
    "rc_map",
    "rc_channel",
    "stick_cal",
    "RC_DEFAULTS",
    "COPTER_DEAD_ZONE_US",
    "GUID_OPTIONS_SET_ATTITUDE_TARGET_THRUST",
]

# GUID_OPTIONS bit 3: "SetAttitudeTarget interprets Thrust As Thrust" (else as climb rate).
GUID_OPTIONS_SET_ATTITUDE_TARGET_THRUST = 8

# MAV_PARAM_TYPE (common.xml): UINT8 1, INT8 2, UINT16 3, INT16 4, UINT32 5, INT32 6, REAL32 9
MAV_PARAM_TYPE_REAL32 = 9
_INT_TYPES = {1: "B", 2: "b", 3: "H", 4: "h", 5: "I", 6: "i"}

# RC_Channel::var_info defaults (RCn_DZ's own default is 0; Copter::default_dead_zones sets
# 20 us on roll, pitch and yaw and 30 us on the throttle, which is what a vehicle reports).
RC_DEFAULTS = {"MIN": 1100.0, "TRIM": 1500.0, "MAX": 1900.0, "REVERSED": 0.0}
COPTER_DEAD_ZONE_US = {"roll": 20.0, "pitch": 20.0, "throttle": 30.0, "yaw": 20.0}
RCMAP_DEFAULTS = (("ROLL", 1), ("PITCH", 2), ("THROTTLE", 3), ("YAW", 4))


def decode_param_value(value: float, param_type: int, bytewise: bool) -> float:
    """PARAM_VALUE.param_value as the number the vehicle holds."""
    if not bytewise or param_type not in _INT_TYPES:
        return float(value)
    raw = struct.pack("<f", value)
    fmt = _INT_TYPES[param_type]
    size = struct.calcsize(fmt)
    return float(struct.unpack("<" + fmt, raw[:size])[0])


def encode_param_value(value: float, param_type: int, bytewise: bool) -> float:
    """The float to put in PARAM_SET.param_value (inverse of ``decode_param_value``)."""
    if not bytewise or param_type not in _INT_TYPES:
        return float(value)
    fmt = _INT_TYPES[param_type]
    raw = struct.pack("<" + fmt, int(round(value))).ljust(4, b"\x00")
    return struct.unpack("<f", raw)[0]


def _name(msg) -> str:
    pid = msg.param_id
    if isinstance(pid, bytes):
        pid = pid.decode("ascii", "replace")
    return pid.rstrip("\x00")


class ParamClient:
    """Reads and sets parameters of the link's target vehicle (``link.target_system``)."""

    def __init__(self, link: Link):
        self.link = link
        self.values: dict[str, float] = {}  # every PARAM_VALUE seen through this client

    @property
    def _bytewise(self) -> bool:
        return self.link.vehicle is not None and self.link.vehicle.is_px4

    def _pred(self, name: str):
        tsys = self.link.target_system

        def pred(m):
            return (m.get_type() == "PARAM_VALUE" and _name(m) == name
                    and (tsys == 0 or m.get_srcSystem() == tsys))

        return pred

    def _request(self, name: str):
        from sitl_ctl.link.connection import mavlink

        if not name or len(name) > 16:
            raise ValueError(f"parameter names are 1..16 characters, got {name!r}")
        return mavlink.MAVLink_param_request_read_message(
            self.link.target_system, self.link.target_component or 1, name.encode("ascii"), -1)

    def _accept(self, name: str, m) -> float:
        v = decode_param_value(m.param_value, m.param_type, self._bytewise)
        self.values[name] = v
        return v

    def read(self, name: str, timeout_s: float = 0.5, retries: int = 3) -> float | None:
        """The parameter's value, or None if the vehicle never answered."""
        for _ in range(max(1, retries)):
            self.link.send(self._request(name))
            m = self.link.wait_for(self._pred(name), timeout_s)
            if m is not None:
                return self._accept(name, m)
        return None

    async def read_async(self, name: str, timeout_s: float = 0.5, retries: int = 3) -> float | None:
        for _ in range(max(1, retries)):
            self.link.send(self._request(name))
            m = await self.link.wait_for_async(self._pred(name), timeout_s)
            if m is not None:
                return self._accept(name, m)
        return None

    async def read_many_async(self, names, timeout_s: float = 0.5, retries: int = 3,
                              window: int = 8) -> dict[str, float | None]:
        """Several parameters at once: up to ``window`` requests in flight, each answer
        freeing a slot for the next; when nothing answers for ``timeout_s`` the requests in
        flight count as unanswered this round, and what is missing after a round is asked
        again, ``retries`` rounds in all (a name the vehicle lacks reads None). Same
        answers as ``read_async`` one by one, without a round trip per name. ArduPilot
        queues the requests it has not served (20 of them, GCS_Param.cpp param_requests) and
        drops what does not fit, so the window stays below that."""
        wanted = list(dict.fromkeys(names))
        for n in wanted:
            self._request(n)  # the name check, before anything is sent
        out: dict[str, float | None] = {n: None for n in wanted}
        tsys = self.link.target_system
        for _ in range(max(1, retries)):
            todo = [n for n in wanted if out[n] is None]
            if not todo:
                break
            inflight: set[str] = set()
            got: list[str] = []  # answered since the last look (the watch sees every message)

            def collect(m) -> bool:
                if m.get_type() == "PARAM_VALUE" and (tsys == 0 or m.get_srcSystem() == tsys):
                    name = _name(m)
                    if name in out and out[name] is None:  # in flight, or late from a round before
                        inflight.discard(name)
                        out[name] = self._accept(name, m)
                        got.append(name)
                return False  # keep watching

            with self.link.watch(collect):
                while todo or inflight:
                    while todo and len(inflight) < max(1, window):
                        n = todo.pop(0)
                        inflight.add(n)
                        self.link.send(self._request(n))
                    if not got and await self.link.wait_for_async(lambda m: bool(got), timeout_s) is None \
                            and not got:
                        inflight.clear()  # nothing answered for timeout_s: these are asked again next round
                    got.clear()
        return out

    def read_first(self, names, timeout_s: float = 0.5, retries: int = 2) -> tuple[str, float] | None:
        """The first of ``names`` the vehicle has (for renamed parameters)."""
        for n in names:
            v = self.read(n, timeout_s, retries)
            if v is not None:
                return n, v
        return None

    async def read_first_async(self, names, timeout_s: float = 0.5, retries: int = 2):
        for n in names:
            v = await self.read_async(n, timeout_s, retries)
            if v is not None:
                return n, v
        return None

    def set(self, name: str, value: float, param_type: int = MAV_PARAM_TYPE_REAL32,
            timeout_s: float = 0.5, retries: int = 3) -> float | None:
        """PARAM_SET; returns the value the vehicle echoes (None if it never did)."""
        from sitl_ctl.link.connection import mavlink

        value = float(value)
        if not math.isfinite(value):
            raise ValueError(f"{name}: refusing to set a non-finite value")
        wire = encode_param_value(value, param_type, self._bytewise)
        msg = mavlink.MAVLink_param_set_message(self.link.target_system, self.link.target_component or 1,
                                                name.encode("ascii"), wire, param_type)
        for _ in range(max(1, retries)):
            self.link.send(msg)
            m = self.link.wait_for(self._pred(name), timeout_s)
            if m is not None:
                return self._accept(name, m)
        return None


@dataclass(frozen=True, slots=True)
class StickCal:
    """One RC channel's calibration (RCn_MIN/TRIM/MAX/DZ/REVERSED), microseconds."""

    min_us: float = RC_DEFAULTS["MIN"]
    trim_us: float = RC_DEFAULTS["TRIM"]
    max_us: float = RC_DEFAULTS["MAX"]
    dz_us: float = COPTER_DEAD_ZONE_US["roll"]
    reversed: bool = False

    def __post_init__(self) -> None:
        if not (self.min_us < self.trim_us - self.dz_us and self.trim_us + self.dz_us < self.max_us):
            raise ValueError(f"RC calibration needs min < trim - dz and trim + dz < max, got {self}")


@dataclass(frozen=True, slots=True)
class ArduPilotSettings:
    """What the runtime needs from ArduCopter. Missing parameters keep ArduCopter's default
    and are listed in ``missing``."""

    angle_max_cdeg: float = 3000.0  # ANGLE_MAX
    rc_override_time_s: float = 3.0  # RC_OVERRIDE_TIME (-1 never times out, 0 disables overrides)
    gcs_sysid: int = 255  # MAV_GCS_SYSID (4.7+) or SYSID_MYGCS
    gcs_sysid_param: str = "MAV_GCS_SYSID"
    guid_options: int = 0  # GUID_OPTIONS
    sched_loop_rate_hz: float = 400.0  # SCHED_LOOP_RATE
    pilot_yaw_rate_deg_s: float = 202.5  # PILOT_Y_RATE
    pilot_yaw_expo: float = 0.0  # PILOT_Y_EXPO
    rcmap: tuple[int, int, int, int] = (1, 2, 3, 4)  # RCMAP_ROLL, _PITCH, _THROTTLE, _YAW
    sticks: dict[str, StickCal] = field(default_factory=lambda: {k: StickCal() for k in ("roll", "pitch", "yaw")})
    missing: tuple[str, ...] = ()

    @property
    def angle_max_rad(self) -> float:
        return math.radians(self.angle_max_cdeg / 100.0)

    @property
    def thrust_is_thrust(self) -> bool:
        """SET_ATTITUDE_TARGET.thrust read as thrust (GUID_OPTIONS bit 3), not a climb rate."""
        return bool(int(self.guid_options) & GUID_OPTIONS_SET_ATTITUDE_TARGET_THRUST)

    @property
    def max_stream_hz(self) -> float:
        """ArduPilot caps message rates at 0.8 x SCHED_LOOP_RATE (cap_message_interval)."""
        return 0.8 * self.sched_loop_rate_hz

    @property
    def pilot_yaw_rate_rad_s(self) -> float:
        return math.radians(self.pilot_yaw_rate_deg_s)


_SYSID_NAMES = ("MAV_GCS_SYSID", "SYSID_MYGCS")  # renamed in ArduPilot 4.7


def rc_map(params: Mapping[str, float]) -> tuple[int, int, int, int]:
    """(roll, pitch, throttle, yaw) RC channels: RCMAP_ROLL, _PITCH, _THROTTLE, _YAW (1, 2, 3, 4)."""
    return tuple(int(_get(params, f"RCMAP_{a}", d)) for a, d in RCMAP_DEFAULTS)


def rc_channel(params: Mapping[str, float], ch: int, dz_default_us: float) -> dict[str, float]:
    """RCn_MIN/TRIM/MAX/DZ/REVERSED of channel ``ch``, ArduPilot's default where one is missing."""
    out = {k: float(_get(params, f"RC{ch}_{k}", d)) for k, d in RC_DEFAULTS.items()}
    out["DZ"] = float(_get(params, f"RC{ch}_DZ", dz_default_us))
    return out


def stick_cal(params: Mapping[str, float], ch: int, dz_default_us: float = COPTER_DEAD_ZONE_US["roll"]) -> StickCal:
    """Channel ``ch``'s stick calibration (ValueError when MIN < TRIM - DZ < TRIM + DZ < MAX fails)."""
    c = rc_channel(params, ch, dz_default_us)
    return StickCal(c["MIN"], c["TRIM"], c["MAX"], c["DZ"], bool(int(c["REVERSED"])))


def _get(params: Mapping[str, float], name: str, default: float) -> float:
    v = params.get(name)
    return default if v is None else v


def _settings_from(values: dict[str, float | None], sysid: tuple[str, float] | None) -> ArduPilotSettings:
    d = ArduPilotSettings()
    missing = [k for k, v in values.items() if v is None]
    if sysid is None:
        missing.append("MAV_GCS_SYSID|SYSID_MYGCS")
    rcmap = rc_map(values)
    sticks = {axis: stick_cal(values, ch, COPTER_DEAD_ZONE_US[axis])
              for axis, ch in (("roll", rcmap[0]), ("pitch", rcmap[1]), ("yaw", rcmap[3]))}
    g = lambda name, default: _get(values, name, default)  # noqa: E731
    return ArduPilotSettings(
        angle_max_cdeg=g("ANGLE_MAX", d.angle_max_cdeg),
        rc_override_time_s=g("RC_OVERRIDE_TIME", d.rc_override_time_s),
        gcs_sysid=int(sysid[1]) if sysid else d.gcs_sysid,
        gcs_sysid_param=sysid[0] if sysid else d.gcs_sysid_param,
        guid_options=int(g("GUID_OPTIONS", d.guid_options)),
        sched_loop_rate_hz=g("SCHED_LOOP_RATE", d.sched_loop_rate_hz),
        pilot_yaw_rate_deg_s=g("PILOT_Y_RATE", d.pilot_yaw_rate_deg_s),
        pilot_yaw_expo=g("PILOT_Y_EXPO", d.pilot_yaw_expo),
        rcmap=rcmap,
        sticks=sticks,
        missing=tuple(missing),
    )


# What the runtime reads before it flies ArduCopter (the output modes, the altitude loop).
_BASE_NAMES = ("ANGLE_MAX", "RC_OVERRIDE_TIME", "GUID_OPTIONS", "SCHED_LOOP_RATE", "PILOT_Y_RATE",
               "PILOT_Y_EXPO", "RCMAP_ROLL", "RCMAP_PITCH", "RCMAP_THROTTLE", "RCMAP_YAW")
_RUNTIME_NAMES = ("MOT_THST_HOVER",  # rates: stick -> thrust by ArduCopter's curve (runtime.outputs)
                  "PILOT_SPEED_UP", "PILOT_SPEED_DN", "THR_DZ")  # --altitude hold (control.altitude)


def _stick_names(values) -> list[str]:
    return [f"RC{c}_{s}" for c in sorted(set(rc_map(values))) for s in ("MIN", "TRIM", "MAX", "DZ", "REVERSED")]


def ardupilot_param_names(values: Mapping[str, float] | None = None, motors: bool = False) -> list[str]:
    """The parameters the runtime reads: the base names, and (once RCMAP_* are in ``values``)
    the calibration of the four mapped channels; ``motors`` adds SERVO1..4_FUNCTION."""
    names = list(_BASE_NAMES) + list(_RUNTIME_NAMES)
    if values is not None:
        names += _stick_names(values)
    if motors:
        names += [f"SERVO{i}_FUNCTION" for i in range(1, 5)]
    return names


def read_ardupilot_params(link: "Link", motors: bool = False, timeout_s: float = 0.3,
                          retries: int = 2) -> dict[str, float]:
    """The parameters of ``ardupilot_param_names`` the vehicle answered (blocking)."""
    pc = ParamClient(link)
    out = _read_all(pc, ardupilot_param_names(motors=motors), timeout_s, retries)
    out.update(_read_all(pc, _stick_names(out), timeout_s, retries))
    return out


async def read_ardupilot_params_async(link: "Link", motors: bool = False, timeout_s: float = 0.3,
                                      retries: int = 2) -> dict[str, float]:
    pc = ParamClient(link)
    out: dict[str, float] = {}
    for names in (ardupilot_param_names(motors=motors), None):
        for n in (names if names is not None else _stick_names(out)):
            v = await pc.read_async(n, timeout_s, retries)
            if v is not None:
                out[n] = v
    return out


def _read_all(pc: ParamClient, names: Iterable[str], timeout_s: float, retries: int) -> dict[str, float]:
    vals = {n: pc.read(n, timeout_s, retries) for n in names}
    return {n: v for n, v in vals.items() if v is not None}


def read_ardupilot_settings(link: Link, timeout_s: float = 0.5, retries: int = 2) -> ArduPilotSettings:
    """Read the ArduCopter parameters the runtime depends on (blocking; before the loop)."""
    pc = ParamClient(link)
    values = {n: pc.read(n, timeout_s, retries) for n in _BASE_NAMES}
    values.update({n: pc.read(n, timeout_s, retries) for n in _stick_names(values)})
    sysid = pc.read_first(_SYSID_NAMES, timeout_s, retries)
    return _settings_from(values, sysid)


async def read_ardupilot_settings_async(link: Link, timeout_s: float = 0.5, retries: int = 2) -> ArduPilotSettings:
    pc = ParamClient(link)
    values = {n: await pc.read_async(n, timeout_s, retries) for n in _BASE_NAMES}
    for n in _stick_names(values):
        values[n] = await pc.read_async(n, timeout_s, retries)
    sysid = await pc.read_first_async(_SYSID_NAMES, timeout_s, retries)
    return _settings_from(values, sysid)
