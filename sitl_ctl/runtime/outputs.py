"""Output modes: from a ControlOutput to what the autopilot is sent (firmware_notes/ has the
vehicle settings each one needs).

* ``angles`` (default; ArduPilot STABILIZE or ALT_HOLD): RC_CHANNELS_OVERRIDE on roll, pitch
  and yaw. The controller's desired attitude Q_d (App. C) fixes the desired thrust axis;
  roll and pitch are the stick deflections that make ArduCopter's own pilot-input path
  (``norm_input_dz`` then ``rc_input_to_roll_pitch``, AP_Math/control.cpp) ask for that
  axis at the vehicle's current heading, scaled by ANGLE_MAX. Yaw is a rate stick
  (``PILOT_Y_RATE``, ``PILOT_Y_EXPO``). Channel 3 is 65535 (ignore): the throttle stays
  with the pilot. Every channel not driven is "ignore" (65535 on 1-8, 0 on 9-18). Beyond
  ANGLE_MAX the tilt vector is shortened keeping its direction (``encode.lean_sticks``).
* ``rates`` (ArduPilot GUIDED_NOGPS, PX4 offboard): SET_ATTITUDE_TARGET with the attitude
  ignored, body rates omega_alpha ((4.44) / (4.106)) and a 0..1 thrust: with ``--altitude
  hold``/``auto`` the altitude loop's (``sitl_ctl.control.altitude``); with ``pilot`` the
  pilot's throttle stick read from RC_CHANNELS, as the 0..1 thrust STABILIZE would make of it (ArduCopter's
  throttle curve, mid stick = MOT_THST_HOVER: ``pilot_desired_throttle``; on PX4 its own
  manual throttle curve, mid stick = MPC_THR_HOVER; linear 0..1 where neither is known). ArduPilot reads ``thrust`` as a climb rate
  unless GUID_OPTIONS bit 3 (value 8) is set: ``check_rates_allowed`` refuses otherwise.
* ``motors`` (the full thesis loop; SITL or props off only): per-motor PWM from tau by
  (G.7)-(G.10) with P_set = the pilot's throttle PWM (App. G: "P_set is the thrust input of
  the system in PWM signal"), sent as RC overrides on the channels the vehicle passes to
  its motor outputs (SERVOn_FUNCTION = 50 + k: output n follows RC input k).

Everything here is a pure function of (ControlOutput, VehicleState, pilot RC, settings):
no clock, no I/O. The messages are built by ``sitl_ctl.link.encode`` (the one encoder:
stick math, clamping, and CommandError on anything non-finite); this module picks the
settings from the autopilot's parameters and the quantities to send.
"""
from __future__ import annotations

import math
import operator
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np

from sitl_ctl.control.registry import OutputMode  # noqa: F401 (re-exported: the runtime's name for it)
from sitl_ctl.records import ControlOutput, VehicleState

from sitl_ctl.link import encode
from sitl_ctl.link.ardupilot import RC_IGNORE, RC_IGNORE_HIGH, RC_RELEASE_HIGH, RC_RELEASE_LOW
from sitl_ctl.link.params import COPTER_DEAD_ZONE_US, RC_DEFAULTS, StickCal, rc_channel, rc_map, stick_cal

N_OVERRIDE = encode.N_RC


class OutputError(ValueError):
    """The vehicle's settings do not allow this output mode; the message says what to set."""


def is_release(msg) -> bool:
    """An RC_CHANNELS_OVERRIDE that drives nothing (every field ignore or release)."""
    return all(getattr(msg, f"chan{i}_raw") in (RC_IGNORE, RC_IGNORE_HIGH, RC_RELEASE_LOW, RC_RELEASE_HIGH)
               for i in range(1, N_OVERRIDE + 1))


def _stick_cal(params: Mapping[str, float], ch: int, axis: str) -> StickCal:
    """Channel ``ch``'s calibration (``link.params.stick_cal``: ArduPilot's defaults where missing)."""
    try:
        return stick_cal(params, ch, COPTER_DEAD_ZONE_US[axis])
    except ValueError as exc:
        raise OutputError(f"RC{ch}: {exc}") from None


# ---------------------------------------------------------------------------------------
# angles
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class AnglesSettings:
    """What the angles mode needs from the vehicle (read at preflight, or defaults)."""

    angle_max_cdeg: float = 3000.0  # ANGLE_MAX (ArduCopter default 3000 cdeg = 30 deg)
    pilot_yaw_rate_deg_s: float = 202.5  # PILOT_Y_RATE (ACRO_YAW_P 4.5 x 45 deg/s before 4.5)
    pilot_yaw_expo: float = 0.0  # PILOT_Y_EXPO
    roll_ch: int = 1  # RCMAP_ROLL
    pitch_ch: int = 2  # RCMAP_PITCH
    throttle_ch: int = 3  # RCMAP_THROTTLE (never driven: 65535)
    yaw_ch: int = 4  # RCMAP_YAW
    roll: StickCal = field(default_factory=StickCal)  # ArduPilot's defaults (link.params)
    pitch: StickCal = field(default_factory=StickCal)
    yaw: StickCal = field(default_factory=StickCal)
    yaw_control: bool = True  # False leaves the yaw stick to the pilot (65535)

    def __post_init__(self) -> None:
        if not (100.0 <= self.angle_max_cdeg <= 8000.0):
            raise OutputError(f"ANGLE_MAX {self.angle_max_cdeg:g} cdeg is outside 100..8000")
        if not self.pilot_yaw_rate_deg_s > 0:
            raise OutputError("PILOT_Y_RATE must be > 0")
        chans = {self.roll_ch, self.pitch_ch, self.throttle_ch, self.yaw_ch}
        if len(chans) != 4 or not all(1 <= c <= 8 for c in chans):
            raise OutputError(f"RCMAP channels must be four distinct channels in 1..8, got {sorted(chans)}")

    @property
    def angle_max_rad(self) -> float:
        # rc_input_to_roll_pitch caps ANGLE_MAX at 85 deg
        return math.radians(min(self.angle_max_cdeg / 100.0, 85.0))

    @property
    def stick_map(self) -> encode.StickMap:
        """The link encoder's view of these settings."""
        return encode.StickMap(self.angle_max_rad, math.radians(self.pilot_yaw_rate_deg_s), self.pilot_yaw_expo,
                               self.roll, self.pitch, self.yaw, self.roll_ch, self.pitch_ch, self.throttle_ch,
                               self.yaw_ch)

    @staticmethod
    def from_params(params: Mapping[str, float], **kw) -> "AnglesSettings":
        rmap = dict(zip(("ROLL", "PITCH", "THROTTLE", "YAW"), rc_map(params)))
        rate = params.get("PILOT_Y_RATE")
        if rate is None or rate <= 0:  # before 4.5: ACRO_YAW_P (x 45 deg/s), 0 means default
            rate = 45.0 * float(params.get("ACRO_YAW_P", 4.5))
        return AnglesSettings(
            angle_max_cdeg=float(params.get("ANGLE_MAX", 3000.0)),
            pilot_yaw_rate_deg_s=float(rate),
            pilot_yaw_expo=float(params.get("PILOT_Y_EXPO", 0.0)),
            roll_ch=rmap["ROLL"], pitch_ch=rmap["PITCH"], throttle_ch=rmap["THROTTLE"], yaw_ch=rmap["YAW"],
            roll=_stick_cal(params, rmap["ROLL"], "roll"),
            pitch=_stick_cal(params, rmap["PITCH"], "pitch"),
            yaw=_stick_cal(params, rmap["YAW"], "yaw"),
            **kw,
        )


def _floats(v) -> list[float]:
    """Plain floats of a vector (ndarray.tolist is the cheap way; same values as float(x))."""
    return v.tolist() if isinstance(v, np.ndarray) else [float(x) for x in v]


def yaw_of(q: np.ndarray) -> float:
    """psi of (2.29) from a scalar-first quaternion (body -> NED)."""
    q0, q1, q2, q3 = _floats(q)
    return math.atan2(2.0 * (q0 * q3 + q1 * q2), 1.0 - 2.0 * (q2 * q2 + q3 * q3))


def euler_of(q: np.ndarray) -> tuple[float, float, float]:
    """(phi, theta, psi) of (2.29), ZYX, plain floats."""
    q0, q1, q2, q3 = _floats(q)
    phi = math.atan2(2.0 * (q0 * q1 + q2 * q3), 1.0 - 2.0 * (q1 * q1 + q2 * q2))
    s = max(-1.0, min(1.0, 2.0 * (q0 * q2 - q3 * q1)))
    return phi, math.asin(s), math.atan2(2.0 * (q0 * q3 + q1 * q2), 1.0 - 2.0 * (q2 * q2 + q3 * q3))


def euler_yaw_rate(omega_rad_s: np.ndarray, phi: float, theta: float) -> float:
    """psi' from body rates (2.29) kinematics: (q sin phi + r cos phi) / cos theta."""
    ct = max(math.cos(theta), 1e-3)
    return (float(omega_rad_s[1]) * math.sin(phi) + float(omega_rad_s[2]) * math.cos(phi)) / ct


def angles_command(out: ControlOutput, state: VehicleState, cfg: AnglesSettings, target_system: int = 1,
                   target_component: int = 1, stick_map: encode.StickMap | None = None,
                   encoder: encode.AnglesEncoder | None = None):
    """RC_CHANNELS_OVERRIDE for the angles mode (``encode.angles_override``), plus what was
    asked (for the log). The throttle channel stays 65535: the pilot keeps the throttle.

    ``encoder`` (an ``encode.AnglesEncoder`` of ``cfg.stick_map``) or ``stick_map`` when the
    caller has it already (the pipeline builds it once per settings rather than once per
    tick)."""
    if encoder is None:
        encoder = encode.AnglesEncoder(cfg.stick_map if stick_map is None else stick_map)
    fast = encoder.encode_attitude(target_system, target_component, out.q_d, state.q, out.omega_cmd_rad_s,
                                   cfg.yaw_control)
    if fast is not None:  # compiled: the steps below in one kernel, the same bits
        msg, roll, pitch, yaw_rate = fast
    else:
        phi, theta, psi = euler_of(state.q)
        yaw_rate = euler_yaw_rate(out.omega_cmd_rad_s, phi, theta)
        # one lean_sticks: the message and the tilt it asks for (q_d and psi checked first)
        msg, roll, pitch = encoder.encode(target_system, target_component, out.q_d, psi,
                                          yaw_rate if cfg.yaw_control else None)
    return msg, {"cmd.roll_rad": roll, "cmd.pitch_rad": pitch, "cmd.yaw_rate_rad_s": yaw_rate}


# ---------------------------------------------------------------------------------------
# rates
# ---------------------------------------------------------------------------------------

GUID_OPTIONS_THRUST_AS_THROTTLE = 8  # ArduCopter GUID_OPTIONS bit 3: SET_ATTITUDE_TARGET thrust is 0..1 throttle


def check_rates_allowed(autopilot: str, params: Mapping[str, float]) -> None:
    """Refuse rates against an ArduPilot whose GUID_OPTIONS would read thrust as a climb rate."""
    if autopilot != "ardupilot":
        return
    if "GUID_OPTIONS" not in params:
        raise OutputError("rates output: could not read GUID_OPTIONS from the vehicle; refusing, because "
                          "ArduPilot reads SET_ATTITUDE_TARGET thrust as a climb rate unless GUID_OPTIONS "
                          "bit 3 (value 8) is set")
    opts = int(params["GUID_OPTIONS"])
    if not opts & GUID_OPTIONS_THRUST_AS_THROTTLE:
        raise OutputError(f"rates output refused: GUID_OPTIONS = {opts} has bit 3 (value 8) clear, so ArduPilot "
                          "would read our thrust (the pilot's throttle, 0..1) as a climb rate. Set "
                          f"GUID_OPTIONS = {opts | GUID_OPTIONS_THRUST_AS_THROTTLE} and fly GUIDED_NOGPS.")


@dataclass(frozen=True, slots=True)
class ThrottleCal:
    """The throttle channel's RCn_MIN / RCn_MAX (us): 0..1 throttle between them."""

    min_us: float = RC_DEFAULTS["MIN"]
    max_us: float = RC_DEFAULTS["MAX"]

    def __post_init__(self) -> None:
        if not self.max_us > self.min_us:
            raise OutputError(f"throttle calibration needs RCn_MAX > RCn_MIN, got {self}")


@dataclass(frozen=True, slots=True)
class RatesSettings:
    throttle: ThrottleCal = field(default_factory=ThrottleCal)
    throttle_ch: int = 3
    max_rate_rad_s: float = math.radians(360.0)  # clamp of omega_alpha sent
    # ArduPilot: MOT_THST_HOVER and the throttle channel's RCn_DZ / RCn_REVERSED. With
    # thst_hover set the stick maps to thrust by ArduCopter's own throttle curve
    # (``pilot_desired_throttle``); None (PX4, or not readable) keeps the linear 0..1.
    thst_hover: float | None = None
    throttle_dz_us: float = COPTER_DEAD_ZONE_US["throttle"]
    throttle_reversed: bool = False
    # PX4 (MPC_THR_HOVER read): its manual throttle curve, thrust at stick 0, 0.5, 1
    # (MulticopterAttitudeControl::throttle_curve: MPC_THR_CURVE 0 rescales mid stick to
    # MPC_THR_HOVER; 1 is linear, the middle point then half way).
    px4_curve: tuple[float, float, float] | None = None

    @staticmethod
    def from_params(params: Mapping[str, float]) -> "RatesSettings":
        ch = rc_map(params)[2]
        c = rc_channel(params, ch, COPTER_DEAD_ZONE_US["throttle"])
        hover = params.get("MOT_THST_HOVER")
        px4_curve = None
        if params.get("MPC_THR_HOVER") is not None:
            lo, hi = float(params.get("MPC_MANTHR_MIN", 0.08)), float(params.get("MPC_THR_MAX", 1.0))
            mid = float(params["MPC_THR_HOVER"]) if int(params.get("MPC_THR_CURVE", 0)) != 1 else 0.5 * (lo + hi)
            px4_curve = (lo, mid, hi)
        return RatesSettings(ThrottleCal(c["MIN"], c["MAX"]), ch,
                             thst_hover=None if hover is None or not math.isfinite(hover) else float(hover),
                             throttle_dz_us=c["DZ"], throttle_reversed=bool(int(c["REVERSED"])),
                             px4_curve=px4_curve)


def throttle_fraction(pwm_us: float, cal: ThrottleCal) -> float:
    """The pilot's throttle, 0..1 (NaN -- no RC yet -- reads as 0: no climb, no thrust)."""
    if not math.isfinite(pwm_us):
        return 0.0
    return min(1.0, max(0.0, (pwm_us - cal.min_us) / (cal.max_us - cal.min_us)))


def pilot_desired_throttle(pwm_us: float, cfg: RatesSettings) -> float:
    """The thrust (0..1) ArduCopter's STABILIZE makes of this throttle stick, so that the
    SET_ATTITUDE_TARGET thrust is what the pilot was flying with before the switch.

    With GUID_OPTIONS bit 3 ModeGuided::angle_control_run passes ``thrust`` straight to
    ``set_throttle_out(thrust, true, ..)``: the same input (motor thrust fraction, angle
    boost applied there) that STABILIZE feeds with Mode::get_pilot_desired_throttle(). That
    is not linear in the stick: mid stick = MOT_THST_HOVER. Sending the stick linearly (mid
    = 0.5) hands over 0.5 / MOT_THST_HOVER x the hover thrust (2.1 x on the QAV250 model).
    Steps as ArduCopter, in its integers: control_in = RC_Channel::pwm_to_range_dz (0..1000
    above RCn_MIN + RCn_DZ), mid_stick = RC_Channel::get_control_mid, the two-branch
    normalisation, expo = -(thr_mid - 0.5) / 0.375 on thr_mid = MOT_THST_HOVER clamped to
    0.125..0.6875 (AP_MotorsMulticopter). MOT_THST_EXPO is not needed: both modes go
    through the same set_throttle_out and motor linearisation after this point."""
    if cfg.px4_curve is not None:  # PX4: interpolateN over (stick 0, 0.5, 1)
        f = throttle_fraction(pwm_us, cfg.throttle)
        lo, mid, hi = cfg.px4_curve
        return lo + (mid - lo) * 2.0 * f if f < 0.5 else mid + (hi - mid) * (2.0 * f - 1.0)
    if cfg.thst_hover is None:
        return throttle_fraction(pwm_us, cfg.throttle)
    ctl, mid = throttle_control_in(pwm_us, cfg)
    if not math.isfinite(ctl):
        return 0.0
    thr_in = ctl * 0.5 / mid if ctl < mid else 0.5 + (ctl - mid) * 0.5 / (1000 - mid)
    thr_mid = min(0.6875, max(0.125, cfg.thst_hover))
    expo = min(1.0, max(-0.5, -(thr_mid - 0.5) / 0.375))
    return min(1.0, max(0.0, thr_in * (1.0 - expo) + expo * thr_in * thr_in * thr_in))


def throttle_control_in(pwm_us: float, cfg: RatesSettings) -> tuple[float, int]:
    """(control_in 0..1000, mid stick) of the throttle channel as ArduCopter computes them:
    RC_Channel::pwm_to_range_dz above RCn_MIN + RCn_DZ (reversal applied) and
    RC_Channel::get_control_mid (500 where degenerate). NaN control_in without a stick."""
    lo, hi = int(cfg.throttle.min_us), int(cfg.throttle.max_us)
    low = lo + int(cfg.throttle_dz_us)
    if not math.isfinite(pwm_us) or hi <= low:
        return math.nan, 500
    r = min(hi, max(lo, int(pwm_us)))
    if cfg.throttle_reversed:
        r = hi - (r - lo)
    ctl = 1000 * (r - low) // (hi - low) if r > low else 0
    mid = 1000 * ((lo + hi) // 2 - low) // (hi - low)
    return float(ctl), (500 if mid <= 0 or mid >= 1000 else mid)


def rates_command(out: ControlOutput, pilot_throttle_us: float, cfg: RatesSettings, target_system: int = 1,
                  target_component: int = 1, time_boot_ms: int = 0, thrust_frac: float | None = None):
    """SET_ATTITUDE_TARGET (``encode.attitude_target_rates``): omega_alpha clamped to
    +-max_rate, thrust = the pilot's throttle as ArduCopter's throttle curve makes it
    (``pilot_desired_throttle``; linear 0..1 without MOT_THST_HOVER), or ``thrust_frac``
    when the altitude loop sets it (``sitl_ctl.control.altitude``: hold, auto)."""
    thr = pilot_desired_throttle(pilot_throttle_us, cfg) if thrust_frac is None else thrust_frac
    msg = encode.attitude_target_rates(target_system, target_component, out.omega_cmd_rad_s, thr, time_boot_ms,
                                       cfg.max_rate_rad_s)
    return msg, {"cmd.thrust_frac": thr}


# ---------------------------------------------------------------------------------------
# motors
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class MotorsSettings:
    """Which RC channel each motor (ArduCopter QUAD/X numbering 1..4) follows."""

    motor_channels: tuple[int, int, int, int] = (9, 10, 11, 12)
    throttle_ch: int = 3

    def __post_init__(self) -> None:
        if len(set(self.motor_channels)) != 4 or not all(1 <= c <= 16 for c in self.motor_channels):
            raise OutputError(f"motor channels must be four distinct RC channels in 1..16, got {self.motor_channels}")
        if self.throttle_ch in self.motor_channels:
            raise OutputError("a motor channel cannot be the pilot's throttle channel")

    @staticmethod
    def from_params(params: Mapping[str, float]) -> "MotorsSettings":
        """SERVOi_FUNCTION = 50 + k (RCINk passthrough) for the outputs 1..4 that drive motors 1..4."""
        chans = []
        for i in range(1, 5):
            f = params.get(f"SERVO{i}_FUNCTION")
            if f is None or not 51 <= int(f) <= 66:
                raise OutputError(f"motors output needs SERVO{i}_FUNCTION in 51..66 (RCIN1..16 passthrough) so "
                                  f"motor {i} follows an RC channel; it is {f if f is not None else 'unreadable'}. "
                                  "Suggested: SERVO1..4_FUNCTION = 59, 60, 61, 62 (RC channels 9-12)")
            chans.append(int(f) - 50)
        return MotorsSettings(tuple(chans), rc_map(params)[2])


def motors_command(pwm_us: Sequence[float], cfg: MotorsSettings, target_system: int = 1, target_component: int = 1):
    """RC_CHANNELS_OVERRIDE of motor i's PWM on its passthrough channel (``encode.motors_override``)."""
    return encode.motors_override(target_system, target_component, pwm_us, cfg.motor_channels)


_RC_CHANNELS_1_16 = operator.attrgetter(*(f"chan{i}_raw" for i in range(1, 17)))


def command_fields(msg) -> dict[str, float | np.ndarray]:
    """Log columns for a command message."""
    if msg.get_type() == "RC_CHANNELS_OVERRIDE":
        return {"cmd.rc_us": np.array(_RC_CHANNELS_1_16(msg), dtype=float)}
    return {"cmd.body_rates_rad_s": np.array([msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate]),
            "cmd.thrust": msg.thrust}
