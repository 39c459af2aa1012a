"""PX4's side of the link: custom modes, the OFFBOARD handover, and what PX4 does if we stop.

Custom modes (PX4 ``px4_custom_mode.h``): HEARTBEAT.custom_mode carries the main mode in
bits 16..23 and the sub mode in bits 24..31. MAV_CMD_DO_SET_MODE takes param1 = base mode
with MAV_MODE_FLAG_CUSTOM_MODE_ENABLED (1), param2 = main mode, param3 = sub mode.

OFFBOARD rules (PX4 user guide, "Offboard Mode"): PX4 enters OFFBOARD only after setpoints
have streamed for about a second (proof of life at > 2 Hz), and leaves it when none has
arrived for COM_OF_LOSS_T seconds; it then flies its failsafe, COM_OBL_RC_ACT (the
parameter's name says "RC"; it is used with or without one). POSCTL / ALTCTL need a pilot's
sticks (RC or MANUAL_CONTROL): with no manual control, the holding mode PX4 accepts is
AUTO.LOITER ("Hold").

``OffboardHandover`` is the protocol as a session runs it: ``enter`` streams a neutral
setpoint (level at the current heading, hover thrust), switches to OFFBOARD and waits until
PX4 acknowledges; ``left_offboard`` tells the control loop when the vehicle is no longer in
OFFBOARD (a pilot or a failsafe took it: we stop, and do not take it back); ``release``
asks for LOITER (POSCTL as the fallback) while still streaming the neutral setpoint, until
the vehicle's heartbeat shows a holding mode. Everything here is MAVLink through the
session's own link (one MAVLink stack on the socket).
"""
from __future__ import annotations

import asyncio
import math
import time
from dataclasses import dataclass
from typing import Mapping

from pymavlink.dialects.v20 import common as mavlink

__all__ = ["MAIN", "AUTO_SUB", "custom_mode", "split_mode", "mode_name", "OFFBOARD_PARAMS", "OffboardReport",
           "offboard_report", "neutral_setpoint", "OffboardHandover", "OffboardError", "HOLDING_MODES"]

MAIN = {"MANUAL": 1, "ALTCTL": 2, "POSCTL": 3, "AUTO": 4, "ACRO": 5, "OFFBOARD": 6, "STABILIZED": 7}
AUTO_SUB = {"READY": 1, "TAKEOFF": 2, "LOITER": 3, "MISSION": 4, "RTL": 5, "LAND": 6, "FOLLOW_TARGET": 8,
            "PRECLAND": 9}
_MAIN_NAMES = {v: k for k, v in MAIN.items()}
_AUTO_NAMES = {v: k for k, v in AUTO_SUB.items()}

# COM_OBL_RC_ACT (PX4 commander params): what PX4 flies after losing the offboard stream.
OBL_ACTIONS = {0: "Position mode", 1: "Altitude mode", 2: "Manual", 3: "Return (RTL)", 4: "Land",
               5: "Hold (LOITER)", 6: "Terminate", 7: "Disarm"}


def custom_mode(main: str, sub: str | None = None) -> int:
    """HEARTBEAT custom_mode of a PX4 mode."""
    return (MAIN[main] << 16) | ((AUTO_SUB[sub] if sub else 0) << 24)


def split_mode(cm: int) -> tuple[int, int]:
    """(main, sub) of a PX4 custom_mode."""
    return (int(cm) >> 16) & 0xFF, (int(cm) >> 24) & 0xFF


def mode_name(cm: int) -> str:
    main, sub = split_mode(cm)
    name = _MAIN_NAMES.get(main, f"MAIN({main})")
    if main == MAIN["AUTO"]:
        return _AUTO_NAMES.get(sub, f"AUTO({sub})")
    return name


OFFBOARD_MODE = custom_mode("OFFBOARD")
LOITER_MODE = custom_mode("AUTO", "LOITER")
POSCTL_MODE = custom_mode("POSCTL")
HOLDING_MODES = (LOITER_MODE, POSCTL_MODE)

# Read at preflight: the offboard failsafe, the pilot's input source, the thrust scale.
OFFBOARD_PARAMS = ("COM_OF_LOSS_T", "COM_OBL_RC_ACT", "COM_RC_IN_MODE", "COM_RCL_EXCEPT", "NAV_RCL_ACT", "COM_RC_LOSS_T",
                   "MPC_THR_HOVER", "MPC_Z_VEL_MAX_UP", "MPC_Z_VEL_MAX_DN",
                   "MPC_MANTHR_MIN", "MPC_THR_MAX", "MPC_THR_CURVE")  # --altitude pilot: PX4's throttle curve


class OffboardError(RuntimeError):
    """PX4 did not take OFFBOARD (the message says what it answered)."""


@dataclass(frozen=True)
class OffboardReport:
    loss_timeout_s: float | None
    loss_action: int | None
    text: str


def offboard_report(params: Mapping[str, float]) -> OffboardReport:
    """What PX4 will do if our setpoints stop (for the preflight report)."""
    t = params.get("COM_OF_LOSS_T")
    act = params.get("COM_OBL_RC_ACT")
    a = None if act is None else int(act)
    what = "unknown (COM_OBL_RC_ACT unreadable)" if a is None else OBL_ACTIONS.get(a, f"action {a}")
    when = "COM_OF_LOSS_T (unreadable)" if t is None else f"{t:g} s"
    note = ""
    if a in (0, 1):
        note = " -- that mode needs a pilot's sticks; without RC or MANUAL_CONTROL PX4 falls back further"
    return OffboardReport(t, a, f"if sitl-ctl stops sending setpoints, PX4 leaves OFFBOARD after {when} and flies "
                                f"COM_OBL_RC_ACT = {what}{note}")


def neutral_setpoint(target_system: int, target_component: int, yaw_rad: float, thrust: float,
                     time_boot_ms: int = 0):
    """SET_ATTITUDE_TARGET: level at ``yaw_rad`` with ``thrust`` (0..1), body rates ignored
    (type_mask bits 0..2). What we stream before the switch and during the release."""
    yaw = yaw_rad if math.isfinite(yaw_rad) else 0.0
    thr = min(1.0, max(0.0, thrust)) if math.isfinite(thrust) else 0.5
    q = [math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw)]
    mask = (mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
            | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE)
    return mavlink.MAVLink_set_attitude_target_message(int(time_boot_ms) & 0xFFFFFFFF, int(target_system),
                                                       int(target_component), mask, q, 0.0, 0.0, 0.0, thr)


class OffboardHandover:
    """OFFBOARD in and out for one session on ``link`` (the session's Link).

    ``yaw`` and ``hover`` are callables giving the current heading (rad) and the hover
    thrust (0..1) for the neutral setpoint. The link's messages are read by the session's
    own reader while this awaits (the vehicle's mode comes from its heartbeats)."""

    def __init__(self, link, yaw, hover: float, rate_hz: float = 50.0, prestream_s: float = 1.0,
                 confirm_s: float = 2.5, release_s: float = 3.0) -> None:
        self.link = link
        self._yaw = yaw
        self.hover = float(hover)
        self.period_s = 1.0 / rate_hz
        self.prestream_s = prestream_s
        self.confirm_s = confirm_s
        self.release_s = release_s
        self.t_switch: float | None = None
        self.entered_seen = False  # the vehicle's heartbeat has shown OFFBOARD
        self.switch_s: float | None = None  # switch command -> OFFBOARD seen (s)
        self.released_to: str | None = None

    def _tgt(self):
        return self.link.target_system, self.link.target_component or 1

    def _neutral(self):
        ts, tc = self._tgt()
        return neutral_setpoint(ts, tc, self._yaw(), self.hover)

    @property
    def mode(self) -> int:
        return int(self.link.vehicle.custom_mode)

    async def _stream(self, seconds: float, until=None) -> bool:
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            self.link.send(self._neutral())
            await asyncio.sleep(self.period_s)
            if until is not None and until():
                return True
        return until is not None and bool(until())

    async def _set_mode(self, cm: int):
        main, sub = split_mode(cm)
        self.link.send(self._neutral())
        return await self.link.command_long_async(mavlink.MAV_CMD_DO_SET_MODE,
                                                  (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub), 1.0, 3)

    async def enter(self) -> None:
        """Stream the neutral setpoint, switch to OFFBOARD, wait for the ACK (the heartbeat's
        confirmation is checked by ``left_offboard`` while the loop runs)."""
        if not self.link.vehicle.armed:
            raise OffboardError("the vehicle is disarmed: arm and take off first (PX4 enters OFFBOARD in the air)")
        await self._stream(self.prestream_s)
        self.t_switch = time.monotonic()
        ack = await self._set_mode(OFFBOARD_MODE)
        if ack is None or not ack.accepted:
            raise OffboardError(f"PX4 refused OFFBOARD ({ack.result_name if ack is not None else 'no COMMAND_ACK'})")
        if self.mode == OFFBOARD_MODE:
            self._seen()

    def _seen(self) -> None:
        if not self.entered_seen:
            self.entered_seen = True
            self.switch_s = time.monotonic() - self.t_switch

    def left_offboard(self) -> str | None:
        """None while all is well; else why the session must stop (called every tick)."""
        if self.t_switch is None:
            return None
        if self.mode == OFFBOARD_MODE:
            self._seen()
            return None
        if not self.entered_seen:
            if time.monotonic() - self.t_switch > self.confirm_s:
                return (f"PX4 acknowledged OFFBOARD but its heartbeat still shows {mode_name(self.mode)} after "
                        f"{self.confirm_s:g} s")
            return None
        return f"vehicle left OFFBOARD (now {mode_name(self.mode)}): its pilot or its failsafe has it"

    async def release(self) -> str:
        """Hand back to a holding mode, seen on the vehicle. Only from OFFBOARD: a vehicle
        that someone else has taken is left where it is."""
        if self.t_switch is None:
            return "never switched to OFFBOARD"
        if self.mode != OFFBOARD_MODE and self.entered_seen:
            self.released_to = mode_name(self.mode)
            return f"left in {self.released_to} (not ours since it left OFFBOARD)"
        t0 = time.monotonic()
        tried = []
        for cm in HOLDING_MODES:
            ack = await self._set_mode(cm)
            tried.append(f"{mode_name(cm)}: {ack.result_name if ack is not None else 'no ACK'}")
            if ack is not None and ack.accepted:
                left = max(0.5, self.release_s - (time.monotonic() - t0))
                if await self._stream(left, lambda c=cm: self.mode == c):
                    self.released_to = mode_name(cm)
                    return f"handed back to {self.released_to} (seen on the vehicle after {time.monotonic() - t0:.2f} s)"
        self.released_to = None
        return ("could not hand back to LOITER/POSCTL (" + "; ".join(tried) + f"); the vehicle is in "
                f"{mode_name(self.mode)} and PX4's offboard-loss failsafe follows")
