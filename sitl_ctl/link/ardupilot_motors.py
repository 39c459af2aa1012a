"""The ``motors`` output's handover on ArduCopter: its motor outputs 1..4 follow RC inputs
9..12 (which carry our RC_CHANNELS_OVERRIDE) from engage to release, and its own mixer
drives them before and after.

ArduPilot reads SERVOn_FUNCTION on every output cycle (``SRV_Channel::output_ch``: function
51..66 = RCIN1..16 passes ``RC_Channel::get_radio_in`` straight to the output, armed or
not), so the switch takes effect at the next loop; set back to Motor1..4 (33..36) the
mixer's PWMs are on the outputs again at the next loop. Seen on ArduCopter 4.7 SITL: both
switches while hovering in ALT_HOLD, SERVO_OUTPUT_RAW following our override in between
and ALT_HOLD holding the altitude after.

    handover_plan      which SERVOn_FUNCTION to restore at release (None: the vehicle
                       already passes RC through on outputs 1..4 -- the user's own setup)
    take_motors        an override at ``hold_us`` on RC 9..12 first, confirmed in the
                       vehicle's RC_CHANNELS, then SERVO1..4_FUNCTION = 59..62 one by one,
                       the override sent again between them, so no output ever follows an
                       RC input that carries no override
    give_motors_back   SERVO1..4_FUNCTION restored (before our override is released: the
                       other order leaves the motors on the radio's RC 9..12 meanwhile)

Not safe on a vehicle with propellers: if sitl-ctl dies without the restore (SIGKILL, the
machine, the link), the outputs stay on RC 9..12; ArduPilot drops our override after
RC_OVERRIDE_TIME and the motors then follow the radio's channels 9..12 (or none).
"""
from __future__ import annotations

import math
import time
from typing import Callable, Mapping, Sequence

from sitl_ctl.link.connection import Link, mavlink

__all__ = ["HANDOVER_CHANNELS", "MOTOR_FUNCTIONS", "handover_plan", "handover_functions", "take_motors",
           "give_motors_back", "set_int_params"]

HANDOVER_CHANNELS = (9, 10, 11, 12)  # motor i follows RCIN(8 + i): SERVOi_FUNCTION = 58 + i
MOTOR_FUNCTIONS = (33, 34, 35, 36)  # SRV_Channel::k_motor1..4
_RCIN1, _RCIN16 = 51, 66


def handover_functions() -> dict[str, float]:
    """SERVOi_FUNCTION -> RCIN(8 + i) (SRV_Channel::k_rcin1 = 51): outputs 1..4 follow RC 9..12."""
    return {f"SERVO{i}_FUNCTION": float(_RCIN1 - 1 + ch) for i, ch in zip(range(1, 5), HANDOVER_CHANNELS)}


class HandoverError(ValueError):
    """The vehicle's outputs are not set up as this handover needs; the message says how."""


def handover_plan(params: Mapping[str, float]) -> dict[str, float] | None:
    """{SERVOi_FUNCTION: value to restore} when outputs 1..4 are Motor1..4; None when all four
    already pass RC inputs through (no handover: they stay as the user set them)."""
    funcs = []
    for i in range(1, 5):
        v = params.get(f"SERVO{i}_FUNCTION")
        if v is None:
            raise HandoverError(f"motors: could not read SERVO{i}_FUNCTION")
        funcs.append(int(v))
    if all(_RCIN1 <= f <= _RCIN16 for f in funcs):
        return None
    if tuple(funcs) != MOTOR_FUNCTIONS:
        raise HandoverError(f"motors: SERVO1..4_FUNCTION are {funcs}; the handover needs outputs 1..4 = "
                            f"Motor1..4 (33, 34, 35, 36), or all four RC passthrough (51..66) set by you")
    return {f"SERVO{i}_FUNCTION": float(f) for i, f in zip(range(1, 5), funcs)}


def _override(link: Link, pwm_us: Sequence[float]):
    ch = [65535] * 8 + [0] * 10  # every channel "ignore" but the four below
    for c, p in zip(HANDOVER_CHANNELS, pwm_us):
        if not math.isfinite(p):
            raise ValueError(f"motor hold PWM {p} is not finite")
        ch[c - 1] = int(round(p))
    return mavlink.MAVLink_rc_channels_override_message(link.target_system, link.target_component or 1, *ch)


async def set_int_params(link: Link, send: Callable, values: Mapping[str, float], timeout_s: float = 0.5,
                         retries: int = 3, between: Callable[[], None] | None = None) -> list[str]:
    """PARAM_SET (INT16, as SERVOn_FUNCTION is) each in turn and wait for its echo; the names
    never confirmed. ``between`` runs before each attempt (the handover resends its override)."""
    failed = []
    tsys, tcomp = link.target_system, link.target_component or 1
    for name, value in values.items():
        for _ in range(max(1, retries)):
            if between is not None:
                between()
            send(mavlink.MAVLink_param_set_message(tsys, tcomp, name.encode(), float(value),
                                                   mavlink.MAV_PARAM_TYPE_INT16))
            m = await link.wait_for_async(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name
                                          and abs(m.param_value - float(value)) < 0.5, timeout_s)
            if m is not None:
                break
        else:
            failed.append(name)
    return failed


async def override_applied(link: Link, send: Callable, hold, hold_us: Sequence[float], timeout_s: float = 1.0,
                           resend_s: float = 0.05) -> bool | None:
    """Wait until the vehicle's RC_CHANNELS shows ``hold_us`` on RC 9..12, sending ``hold``
    again every ``resend_s``: True once it does, False if RC_CHANNELS came but never showed
    it, None if no RC_CHANNELS came at all (nothing to check against).

    ArduPilot stores an override when the message arrives but passes it to ``radio_in`` --
    what an RCIN output follows -- only at its next RC read, so a SERVOn_FUNCTION switch
    taken in between would put that motor on the old RC 9..12 input (0: motor off) for a
    loop or more. RC_CHANNELS reports ``radio_in``: seeing the hold there means the switch
    is safe."""
    want = [int(round(p)) for p in hold_us]
    deadline = time.monotonic() + timeout_s
    seen = False
    while time.monotonic() < deadline:
        m = await link.wait_for_async(lambda m: m.get_type() == "RC_CHANNELS", resend_s)
        if m is not None:
            seen = True
            got = [int(getattr(m, f"chan{c}_raw")) for c in HANDOVER_CHANNELS]
            if all(abs(g - w) <= 1 for g, w in zip(got, want)):
                return True
        send(hold)
    return False if seen else None


async def take_motors(link: Link, send: Callable, hold_us: Sequence[float]) -> list[str]:
    """Outputs 1..4 onto RC 9..12, holding ``hold_us`` (motor 1..4) meanwhile; what the
    vehicle did not confirm (empty: the hold applied, then all four switched). No output is
    switched before the vehicle reports the hold on RC 9..12 (``override_applied``)."""
    hold = _override(link, hold_us)
    send(hold)
    if await override_applied(link, send, hold, hold_us) is False:
        return ["the hold override on RC 9..12 (RC_CHANNELS never showed it)"]
    return await set_int_params(link, send, handover_functions(), between=lambda: send(hold))


async def give_motors_back(link: Link, send: Callable, restore: Mapping[str, float]) -> list[str]:
    """SERVO1..4_FUNCTION back to ``restore`` (the mixer's motors); the names not confirmed."""
    return await set_int_params(link, send, restore)
