"""ArduCopter from the ground to the air and back, as a GCS does it: readiness, arming,
GUIDED takeoff, LAND.

    wait_ready   EKF_STATUS_REPORT says the EKF has an absolute horizontal position (flag
                 EKF_POS_HORIZ_ABS, not in constant-position mode) and GPS_RAW_INT a 3D fix
    takeoff      GUIDED (4), MAV_CMD_COMPONENT_ARM_DISARM, MAV_CMD_NAV_TAKEOFF with param7 =
                 the altitude in metres above home (ArduCopter reads a COMMAND_LONG takeoff in
                 MAV_FRAME_GLOBAL_RELATIVE_ALT; param3 = 0: the autopilot navigates), then
                 wait until GLOBAL_POSITION_INT.relative_alt holds that altitude
    land         LAND (9), then wait for HEARTBEAT to say disarmed (ArduCopter disarms by
                 itself on touchdown)

When the vehicle refuses to arm, ``TakeoffError`` carries the autopilot's own reasons: the
"Arm: ..." / "PreArm: ..." STATUSTEXTs it sent around the refused command.

Every function is a coroutine on a ``Link`` (connection.py): it waits with
``Link.wait_for_async`` and so reads the link itself, or shares it with an asyncio reader.
A test or a script without an event loop runs them with ``asyncio.run``.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable

from sitl_ctl.link.ardupilot import COPTER_MODE_NUMBERS
from sitl_ctl.link.connection import Link, mavlink

__all__ = [
    "EKF_READY_FLAGS",
    "TakeoffError",
    "Readiness",
    "ekf_position_ok",
    "request_streams",
    "wait_ready",
    "set_mode",
    "arm",
    "takeoff",
    "throttle_hold_band_us",
    "wait_throttle_centred",
    "land",
]

# EKF_STATUS_FLAGS (common.xml): what a position controller needs from the autopilot's EKF.
EKF_READY_FLAGS = (mavlink.EKF_ATTITUDE | mavlink.EKF_VELOCITY_HORIZ | mavlink.EKF_VELOCITY_VERT
                   | mavlink.EKF_POS_HORIZ_ABS | mavlink.EKF_POS_VERT_ABS)
_EKF_CONST_POS_MODE = mavlink.EKF_CONST_POS_MODE  # "no position: holding a constant one"

# Streams the functions below watch (Hz); ArduPilot's SRn defaults may send none of them.
_WATCH_STREAMS = {"EKF_STATUS_REPORT": 2.0, "GPS_RAW_INT": 2.0, "GLOBAL_POSITION_INT": 10.0}

_ARM_TEXT_PREFIXES = ("PreArm:", "Arm:")


class TakeoffError(RuntimeError):
    """The vehicle could not be taken off; the message says why (the autopilot's words)."""


@dataclass(frozen=True, slots=True)
class Readiness:
    ready: bool
    ekf_flags: int | None
    gps_fix_type: int | None
    waited_s: float

    def describe(self) -> str:
        ekf = "no EKF_STATUS_REPORT" if self.ekf_flags is None else f"EKF flags 0x{self.ekf_flags:x}"
        gps = "no GPS_RAW_INT" if self.gps_fix_type is None else f"GPS fix_type {self.gps_fix_type}"
        return f"{ekf}, {gps}"


def ekf_position_ok(flags: int) -> bool:
    """The EKF has attitude, velocity and an absolute position (not a held constant one)."""
    return (flags & EKF_READY_FLAGS) == EKF_READY_FLAGS and not flags & _EKF_CONST_POS_MODE


def _text(m) -> str:
    t = m.text
    if isinstance(t, bytes):
        t = t.decode("ascii", "replace")
    return t.rstrip("\x00").strip()


def _from_vehicle(link: Link, m) -> bool:
    return link.target_system == 0 or m.get_srcSystem() == link.target_system


def _never() -> bool:
    return False


async def _wait(link: Link, pred: Callable, timeout_s: float, abort: Callable[[], bool]):
    """``link.wait_for_async`` that ``abort()`` ends early (checked on every message)."""
    m = await link.wait_for_async(lambda m: abort() or pred(m), timeout_s)
    if abort():
        raise TakeoffError("takeoff interrupted")
    return m


async def request_streams(link: Link, streams: dict[str, float]) -> None:
    for name, hz in streams.items():
        await link.set_message_interval_async(getattr(mavlink, f"MAVLINK_MSG_ID_{name}"), hz, 1.0, 3)


async def wait_ready(link: Link, timeout_s: float, abort: Callable[[], bool] = _never) -> Readiness:
    """Wait until the EKF has an absolute position and the GPS a 3D fix (or ``timeout_s``)."""
    await request_streams(link, {k: _WATCH_STREAMS[k] for k in ("EKF_STATUS_REPORT", "GPS_RAW_INT")})
    seen = {"ekf": None, "fix": None}

    def pred(m):
        if not _from_vehicle(link, m):
            return False
        mtype = m.get_type()
        if mtype == "EKF_STATUS_REPORT":
            seen["ekf"] = int(m.flags)
        elif mtype == "GPS_RAW_INT":
            seen["fix"] = int(m.fix_type)
        else:
            return False
        return seen["ekf"] is not None and ekf_position_ok(seen["ekf"]) and (seen["fix"] or 0) >= 3

    t0 = time.monotonic()
    ok = await _wait(link, pred, timeout_s, abort) is not None
    return Readiness(ok, seen["ekf"], seen["fix"], time.monotonic() - t0)


async def _wait_heartbeat_where(link: Link, cond: Callable, timeout_s: float) -> bool:
    """Until the vehicle's HEARTBEAT satisfies ``cond(VehicleInfo)`` (it may already)."""
    if link.vehicle is not None and cond(link.vehicle):
        return True
    m = await link.wait_for_async(
        lambda m: m.get_type() == "HEARTBEAT" and _from_vehicle(link, m) and link.vehicle is not None
        and cond(link.vehicle), timeout_s)
    return m is not None


async def set_mode(link: Link, mode: str, timeout_s: float = 3.0) -> bool:
    """MAV_CMD_DO_SET_MODE with ArduCopter's mode number; True once HEARTBEAT shows it.
    HEARTBEAT comes at 1 Hz, so a mode change is seen up to a second after its ACK."""
    number = COPTER_MODE_NUMBERS[mode]
    if link.vehicle is not None and link.vehicle.custom_mode == number:
        return True
    await link.command_long_async(mavlink.MAV_CMD_DO_SET_MODE,
                                  (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, number), 1.0, 3)
    return await _wait_heartbeat_where(link, lambda v: v.custom_mode == number, timeout_s)


async def arm(link: Link, timeout_s: float = 3.0) -> tuple[bool, list[str]]:
    """MAV_CMD_COMPONENT_ARM_DISARM (no force); (armed, the autopilot's arming texts)."""
    texts: list[str] = []

    def collect(m):
        if m.get_type() == "STATUSTEXT" and _from_vehicle(link, m):
            t = _text(m)
            if t.startswith(_ARM_TEXT_PREFIXES) and t not in texts:
                texts.append(t)
        return False

    with link.watch(collect):  # every arming text read while we wait below
        ack = await link.command_long_async(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1.0, 0.0), 1.0, 3)
        if ack.accepted:
            ok = await _wait_heartbeat_where(link, lambda v: v.armed, timeout_s)
        else:
            ok = False
            # the refusal's STATUSTEXT goes out with the ACK; give it a moment to arrive
            await link.wait_for_async(lambda m: False, 0.5)
    return ok, texts


async def takeoff(link: Link, altitude_m: float, *, ready_timeout_s: float = 60.0,
                  climb_timeout_s: float | None = None, hold_s: float = 1.0,
                  say: Callable[[str], None] | None = None, abort: Callable[[], bool] = _never) -> dict:
    """Arm in GUIDED and climb to ``altitude_m`` above home with ArduCopter's own takeoff;
    return once the altitude has held (within max(0.3 m, 5 %), |climb rate| < 0.3 m/s) for
    ``hold_s``. Raises TakeoffError, with the autopilot's reasons, when it cannot, and when
    ``abort()`` turns true during a wait (the vehicle is then wherever the takeoff got it)."""
    if not (math.isfinite(altitude_m) and altitude_m > 0):
        raise ValueError(f"takeoff altitude must be > 0 m, got {altitude_m}")
    say = say or (lambda s: None)
    info = link.vehicle
    if info is None or not info.is_ardupilot:
        raise TakeoffError("takeoff: the vehicle is not ArduPilot (GUIDED + MAV_CMD_NAV_TAKEOFF is ArduCopter's)")
    if info.armed:
        raise TakeoffError(f"takeoff: the vehicle is already armed (in {info.mode_name}); --takeoff starts "
                           f"from the ground, disarmed")
    t0 = time.monotonic()
    say(f"takeoff: waiting for the EKF position and a 3D fix (up to {ready_timeout_s:g} s)")
    ready = await wait_ready(link, ready_timeout_s, abort)
    if not ready.ready:  # try anyway: the arming refusal says why in the autopilot's words
        say(f"takeoff: not ready after {ready.waited_s:.0f} s ({ready.describe()}); trying to arm")
    if not await set_mode(link, "GUIDED"):
        raise TakeoffError(f"takeoff: the vehicle did not switch to GUIDED (it is in {link.vehicle.mode_name})")
    ok, texts = await arm(link)
    if not ok:
        why = "; ".join(texts) if texts else "no reason given (no Arm:/PreArm: STATUSTEXT)"
        raise TakeoffError(f"the vehicle refused to arm: {why}")
    await request_streams(link, {"GLOBAL_POSITION_INT": _WATCH_STREAMS["GLOBAL_POSITION_INT"]})
    ack = await link.command_long_async(mavlink.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0, 0, 0, float(altitude_m)), 1.0, 3)
    if not ack.accepted:
        raise TakeoffError(f"the vehicle refused MAV_CMD_NAV_TAKEOFF to {altitude_m:g} m ({ack.result_name}); "
                           f"it is armed in GUIDED on the ground and disarms by itself")
    say(f"takeoff: climbing to {altitude_m:g} m")
    tol = max(0.3, 0.05 * altitude_m)
    # WPNAV_SPEED_UP is 2.5 m/s by default: a generous bound at 1 m/s, plus the spin-up.
    climb_timeout_s = climb_timeout_s if climb_timeout_s is not None else altitude_m / 1.0 + 15.0
    st = {"since": None, "alt": math.nan}

    def holding(m):
        if m.get_type() != "GLOBAL_POSITION_INT" or not _from_vehicle(link, m):
            return False
        alt, vz = m.relative_alt * 1e-3, m.vz * 1e-2
        st["alt"] = alt
        if abs(alt - altitude_m) < tol and abs(vz) < 0.3:
            st["since"] = st["since"] if st["since"] is not None else time.monotonic()
            return time.monotonic() - st["since"] >= hold_s
        st["since"] = None
        return False

    if await _wait(link, holding, climb_timeout_s, abort) is None:
        raise TakeoffError(f"takeoff: not holding {altitude_m:g} m after {climb_timeout_s:g} s "
                           f"(at {st['alt']:.2f} m); the vehicle is in {link.vehicle.mode_name}")
    if link.vehicle.custom_mode != COPTER_MODE_NUMBERS["GUIDED"] or not link.vehicle.armed:
        raise TakeoffError(f"takeoff: the vehicle left GUIDED during the climb ({link.vehicle.describe()})")
    return {"altitude_m": float(altitude_m), "held_at_m": round(st["alt"], 3), "ready": ready.ready,
            "ready_wait_s": round(ready.waited_s, 2), "arm_texts": texts,
            "takeoff_s": round(time.monotonic() - t0, 2)}


def throttle_hold_band_us(rc_min_us: float, rc_max_us: float, thr_dz: float) -> tuple[float, float]:
    """The throttle PWMs at which ALT_HOLD holds its altitude: ArduCopter's climb rate is
    zero within THR_DZ (in the 0..1000 control range) of the stick's mid
    (get_pilot_desired_climb_rate_ms); mid is the middle of RC3_MIN..RC3_MAX, and the 0..1000
    range spans that width (less RC3_DZ at the bottom, ignored here: the band is narrower)."""
    mid = 0.5 * (rc_min_us + rc_max_us)
    half = thr_dz * (rc_max_us - rc_min_us) / 1000.0 * 0.9  # 10 % inside the dead band
    return mid - half, mid + half


async def wait_throttle_centred(link: Link, band_us: tuple[float, float], timeout_s: float,
                                channel: int = 3, abort: Callable[[], bool] = _never) -> tuple[bool, int | None]:
    """Until the pilot's throttle (RC_CHANNELS) is inside ``band_us``: (inside, last PWM
    seen, None if no RC_CHANNELS came)."""
    await request_streams(link, {"RC_CHANNELS": 5.0})
    seen = {"pwm": None}

    def pred(m):
        if m.get_type() != "RC_CHANNELS" or not _from_vehicle(link, m):
            return False
        seen["pwm"] = int(getattr(m, f"chan{channel}_raw"))
        return band_us[0] <= seen["pwm"] <= band_us[1]

    ok = await _wait(link, pred, timeout_s, abort) is not None
    return ok, seen["pwm"]


async def land(link: Link, timeout_s: float = 60.0, abort: Callable[[], bool] | None = None) -> dict:
    """Switch to LAND and wait for the vehicle to disarm (touchdown). ``abort()`` true ends
    the wait early; the vehicle keeps landing either way, in the autopilot's own mode."""
    t0 = time.monotonic()
    out = {"mode": "LAND", "disarmed": False}
    if link.vehicle is not None and not link.vehicle.armed:
        out.update(disarmed=True, land_s=0.0, note="already disarmed")
        return out
    if not await set_mode(link, "LAND"):
        mode = link.vehicle.mode_name if link.vehicle is not None else "unknown"
        out.update(note=f"the vehicle did not switch to LAND (it is in {mode})")
        return out
    abort = abort or (lambda: False)
    m = await link.wait_for_async(
        lambda m: abort() or (m.get_type() == "HEARTBEAT" and _from_vehicle(link, m)
                              and link.vehicle is not None and not link.vehicle.armed), timeout_s)
    out["disarmed"] = bool(link.vehicle is not None and not link.vehicle.armed)
    out["land_s"] = round(time.monotonic() - t0, 2)
    if not out["disarmed"]:
        out["note"] = "wait ended before touchdown (the vehicle is landing in LAND)" if m is not None else \
            f"not disarmed within {timeout_s:g} s (the vehicle is in {link.vehicle.mode_name})"
    return out
