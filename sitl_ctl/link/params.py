"""Parameter protocol client (PARAM_REQUEST_READ -> PARAM_VALUE, PARAM_SET -> PARAM_VALUE).

Values come back as float32 in PARAM_VALUE.param_value. ArduPilot casts integers to float
(MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST); PX4 copies their bytes into the float
(PARAM_ENCODE_BYTEWISE), so an INT32 on PX4 must be reinterpreted: ``decode_param_value``
does that when told the vehicle is PX4.

A parameter the vehicle does not have is not answered at all (ArduPilot sends nothing), so
every read has a timeout and a retry count, and a missing parameter reads as None.

``read_ardupilot_settings`` reads what the runtime needs before it flies ArduCopter: the
lean-angle scale, the override timeout and GCS system id, GUID_OPTIONS, the scheduler rate
(which caps stream rates), and the stick calibration of the roll/pitch/yaw channels.
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field

from sitl_ctl.link.connection import Link, mavlink

__all__ = [
    "decode_param_value",
    "encode_param_value",
    "ParamClient",
    "StickCal",
    "ArduPilotSettings",
    "read_ardupilot_settings",
    "read_ardupilot_settings_async",
    "GUID_OPTIONS_SET_ATTITUDE_TARGET_THRUST",
]

# GUID_OPTIONS bit 3: "SetAttitudeTarget interprets Thrust As Thrust" (else as climb rate).
GUID_OPTIONS_SET_ATTITUDE_TARGET_THRUST = 8

_INT_TYPES = {
    mavlink.MAV_PARAM_TYPE_UINT8: "B", mavlink.MAV_PARAM_TYPE_INT8: "b",
    mavlink.MAV_PARAM_TYPE_UINT16: "H", mavlink.MAV_PARAM_TYPE_INT16: "h",
    mavlink.MAV_PARAM_TYPE_UINT32: "I", mavlink.MAV_PARAM_TYPE_INT32: "i",
}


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

    def set(self, name: str, value: float, param_type: int = mavlink.MAV_PARAM_TYPE_REAL32,
            timeout_s: float = 0.5, retries: int = 3) -> float | None:
        """PARAM_SET; returns the value the vehicle echoes (None if it never did)."""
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

    min_us: float = 1000.0
    trim_us: float = 1500.0
    max_us: float = 2000.0
    dz_us: float = 20.0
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


def _settings_from(values: dict[str, float], sysid: tuple[str, float] | None) -> ArduPilotSettings:
    d = ArduPilotSettings()
    missing = [k for k, v in values.items() if v is None]
    if sysid is None:
        missing.append("MAV_GCS_SYSID|SYSID_MYGCS")

    def g(name, default):
        v = values.get(name)
        return default if v is None else v

    rcmap = tuple(int(g(f"RCMAP_{a}", b)) for a, b in (("ROLL", 1), ("PITCH", 2), ("THROTTLE", 3), ("YAW", 4)))
    sticks = {}
    for axis, ch in (("roll", rcmap[0]), ("pitch", rcmap[1]), ("yaw", rcmap[3])):
        sticks[axis] = StickCal(g(f"RC{ch}_MIN", 1000.0), g(f"RC{ch}_TRIM", 1500.0), g(f"RC{ch}_MAX", 2000.0),
                                g(f"RC{ch}_DZ", 20.0), bool(g(f"RC{ch}_REVERSED", 0.0)))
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


_BASE_NAMES = ("ANGLE_MAX", "RC_OVERRIDE_TIME", "GUID_OPTIONS", "SCHED_LOOP_RATE", "PILOT_Y_RATE",
               "PILOT_Y_EXPO", "RCMAP_ROLL", "RCMAP_PITCH", "RCMAP_THROTTLE", "RCMAP_YAW")


def _stick_names(values) -> list[str]:
    chans = {int(values.get("RCMAP_ROLL") or 1), int(values.get("RCMAP_PITCH") or 2), int(values.get("RCMAP_YAW") or 4)}
    return [f"RC{c}_{s}" for c in sorted(chans) for s in ("MIN", "TRIM", "MAX", "DZ", "REVERSED")]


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
