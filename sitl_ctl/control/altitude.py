"""Altitude: where the collective thrust a ``rates`` or ``motors`` command carries comes from.

Three modes (``fly --altitude``):

* ``pilot`` -- the thesis's semi-automatic mode (4.2.2, 4.3.3): the pilot's throttle stick
  passes through (rates: ArduCopter's throttle curve, ``outputs.pilot_desired_throttle``;
  motors: P_set follows the stick, App. G). The controller is given T = m g, so only the
  horizontal part of mu_d shapes Q_d. Not handled here: the pipeline passes the stick on.
* ``hold`` -- the pilot's throttle stick is a climb-rate command as in ArduCopter's ALT_HOLD
  (``pilot_climb_rate``: mid stick = hold, THR_DZ dead zone, PILOT_SPEED_UP/DN), and this
  module closes the altitude loop on the thrust we send: an altitude target integrated from
  the climb rate, P on altitude -> climb-rate target, P on climb rate -> vertical
  acceleration, T = m (g + a_up) / cos(tilt) (the vertical part of (4.2) solved for T). The
  controller is given that T (its Q_d then tilts for the horizontal mu_d only).
* ``auto`` -- the controller's own thrust: T = m u_t, u_t = ||mu_d - g e3|| (D.2)-(D.3), with
  mu_d from the full 3-D error, so the trajectory's altitude is tracked as well.

In ``hold`` and ``auto`` the thrust is then sent as a fraction of the vehicle's hover thrust
(``thrust_scale``: 1 = hover), which keeps a model-mass error out of the command: the
vehicle's own hover thrust (ArduCopter MOT_THST_HOVER, learned in flight; PX4 MPC_THR_HOVER)
sets the scale, and a bounded integrator on the climb-rate error learns what is left
(``hover_learn``: the role of ArduCopter's hover-throttle learning). Every thrust leaving
here is finite and inside [SCALE_MIN, SCALE_MAX] x hover: a non-finite input gives hover.

Pure kernels (plain floats: a few flops per tick) and one thin shell, ``AltitudeLoop``.
Frames: NED, so altitude is -z and climb rate -v_z.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum
from typing import Mapping

__all__ = ["AltitudeMode", "AltitudeGains", "AltitudeSettings", "AltitudeLoop", "default_altitude",
           "pilot_climb_rate", "hold_accel", "hover_learn", "thrust_scale", "SCALE_MIN", "SCALE_MAX"]

# Bounds of the thrust sent in hold/auto, as multiples of hover thrust: never below 0.2 g of
# specific thrust (the vehicle keeps attitude authority), never above 1.8 g.
SCALE_MIN = 0.2
SCALE_MAX = 1.8


class AltitudeMode(str, Enum):
    PILOT = "pilot"
    HOLD = "hold"
    AUTO = "auto"


def default_altitude(output: str) -> str:
    """``pilot`` for angles (the autopilot's ALT_HOLD holds the pilot's stick); ``hold`` for
    rates and motors, where the thrust we send is raw and nobody else closes the loop."""
    return AltitudeMode.PILOT.value if output == "angles" else AltitudeMode.HOLD.value


@dataclass(frozen=True, slots=True)
class AltitudeGains:
    """Our own altitude loop (not the thesis's: its flights left altitude to the pilot).

    Closed loop on altitude with the integrator: s^3 + kp_vz s^2 + (kp_vz kp_alt + ki) s +
    ki kp_alt = s^3 + 4 s^2 + 6 s + 2 with the defaults (stable: 4 x 6 > 2)."""

    kp_alt_1_s: float = 1.0  # altitude error -> climb-rate target (ArduCopter PSC_POSZ_P 1.0)
    kp_vz_1_s: float = 4.0  # climb-rate error -> vertical acceleration
    ki_1_s2: float = 2.0  # climb-rate error -> hover-thrust correction (hover_learn)
    learn_limit: float = 0.3  # |hover correction| <= 30 % of the hover thrust read
    leash_m: float = 2.0  # hold: the altitude target stays within this of the altitude

    def __post_init__(self) -> None:
        for name in ("kp_alt_1_s", "kp_vz_1_s", "ki_1_s2", "learn_limit", "leash_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"altitude gain {name} must be finite and >= 0, got {v}")
        if self.learn_limit >= 1.0:
            raise ValueError("altitude learn_limit must be < 1")


@dataclass(frozen=True, slots=True)
class AltitudeSettings:
    """What the altitude loop needs from the vehicle (read at preflight, or defaults)."""

    mode: AltitudeMode = AltitudeMode.HOLD
    hover_frac: float = 0.5  # thrust fraction (0..1) at hover: MOT_THST_HOVER / MPC_THR_HOVER
    speed_up_m_s: float = 2.5  # PILOT_SPEED_UP (ArduCopter default 250 cm/s)
    speed_dn_m_s: float = 2.5  # PILOT_SPEED_DN (0 there means PILOT_SPEED_UP)
    throttle_dz: float = 100.0  # THR_DZ, of the 0..1000 throttle control_in
    autopilot_boosts: bool = False  # ArduPilot divides the thrust we send by cos(tilt) itself
    gains: AltitudeGains = AltitudeGains()

    def __post_init__(self) -> None:
        if not (math.isfinite(self.hover_frac) and 0.05 <= self.hover_frac <= 0.95):
            raise ValueError(f"hover thrust fraction {self.hover_frac!r} is outside 0.05..0.95")
        if not (self.speed_up_m_s > 0 and self.speed_dn_m_s > 0):
            raise ValueError("PILOT_SPEED_UP / PILOT_SPEED_DN must be > 0")
        if not 0.0 <= self.throttle_dz <= 400.0:
            raise ValueError(f"THR_DZ {self.throttle_dz:g} is outside 0..400")

    @staticmethod
    def from_params(mode: str, params: Mapping[str, float], autopilot: str = "ardupilot") -> "AltitudeSettings":
        """ArduPilot: MOT_THST_HOVER, PILOT_SPEED_UP/DN (cm/s), THR_DZ, angle boost on.
        PX4: MPC_THR_HOVER, MPC_Z_VEL_MAX_UP/DN (m/s); the stick dead zone as ArduCopter's."""
        if autopilot == "px4":
            hover = float(params.get("MPC_THR_HOVER", 0.5))
            up = float(params.get("MPC_Z_VEL_MAX_UP", 3.0))
            dn = float(params.get("MPC_Z_VEL_MAX_DN", 1.5))
            return AltitudeSettings(AltitudeMode(mode), hover, up, dn, 100.0, False)
        hover = float(params.get("MOT_THST_HOVER", 0.5))
        up = float(params.get("PILOT_SPEED_UP", 250.0)) * 0.01
        dn = float(params.get("PILOT_SPEED_DN", 0.0)) * 0.01 or up
        return AltitudeSettings(AltitudeMode(mode), hover, up, dn, float(params.get("THR_DZ", 100.0)), True)


# ---------------------------------------------------------------------------------------
# Kernels
# ---------------------------------------------------------------------------------------


def pilot_climb_rate(control_in: float, mid: float, dz: float, up_m_s: float, dn_m_s: float) -> float:
    """Copter::get_pilot_desired_climb_rate: throttle control_in (0..1000) -> climb rate (m/s,
    up positive). Inside mid +- THR_DZ: 0 (hold); below: -dn at zero stick; above: +up at full."""
    if not math.isfinite(control_in):
        return 0.0  # no stick: hold (ArduCopter returns 0 in radio failsafe too)
    c = min(1000.0, max(0.0, control_in))
    bottom, top = mid - dz, mid + dz
    if c < bottom:
        return dn_m_s * (c - bottom) / bottom if bottom > 0 else 0.0
    if c > top:
        return up_m_s * (c - top) / (1000.0 - top) if top < 1000.0 else 0.0
    return 0.0


def hold_accel(alt_m: float, climb_m_s: float, alt_t_m: float, climb_t_m_s: float, up_m_s: float,
               dn_m_s: float, kp_alt: float, kp_vz: float) -> tuple[float, float]:
    """(vertical acceleration up (m/s^2), climb-rate error (m/s)): P on altitude -> climb-rate
    target (feed-forward + kp_alt e, bounded by the pilot speed limits), P on climb rate."""
    v_t = min(up_m_s, max(-dn_m_s, climb_t_m_s + kp_alt * (alt_t_m - alt_m)))
    err = v_t - climb_m_s
    return kp_vz * err, err


def hover_learn(learn: float, climb_err_m_s: float, dt_s: float, ki: float, g: float, limit: float) -> float:
    """The hover-thrust correction, integrated from the climb-rate error and bounded:
    learn' = ki e_v / g, |learn| <= limit (a thrust scale of (1 + learn) x hover)."""
    if not (math.isfinite(climb_err_m_s) and math.isfinite(dt_s)):
        return learn
    return min(limit, max(-limit, learn + ki * climb_err_m_s / g * dt_s))


def thrust_scale(thrust_n: float, weight_n: float, learn: float) -> float:
    """Thrust to send, as a multiple of hover thrust: (1 + learn) T / (m g), bounded to
    [SCALE_MIN, SCALE_MAX]; a non-finite T gives hover (1 + learn)."""
    s = (1.0 + learn) * thrust_n / weight_n
    if not math.isfinite(s):
        s = 1.0 + learn if math.isfinite(learn) else 1.0
    return min(SCALE_MAX, max(SCALE_MIN, s))


# ---------------------------------------------------------------------------------------
# Shell
# ---------------------------------------------------------------------------------------


class AltitudeLoop:
    """hold / auto thrust for one engaged session.

    Per tick: ``given_thrust_n`` before the controller (hold: the T it must assume; auto:
    None, the controller commands its own), then ``scale`` with the thrust the controller
    used, which returns the multiple of hover thrust to send. ``engage`` anchors the hold
    target at the altitude of the engage moment (a bumpless handover)."""

    def __init__(self, settings: AltitudeSettings, mass_kg: float, g_m_s2: float) -> None:
        if settings.mode is AltitudeMode.PILOT:
            raise ValueError("the pilot altitude mode passes the throttle through: no altitude loop")
        self.s = settings
        self.mass_kg = float(mass_kg)
        self.g = float(g_m_s2)
        self.weight_n = self.mass_kg * self.g
        self.alt_t_m = math.nan
        self.learn = 0.0
        self.climb_t_m_s = 0.0
        self.climb_err_m_s = 0.0

    def engage(self, alt_m: float) -> None:
        self.alt_t_m = float(alt_m)
        self.learn = 0.0

    def given_thrust_n(self, alt_m: float, climb_m_s: float, cos_tilt: float, stick_in: float, stick_mid: float,
                       alt_ref_m: float, climb_ref_m_s: float, dt_s: float) -> float | None:
        """hold: T = m (g + a_up) / cos(tilt) (vertical part of (4.2)), the target moved by
        the pilot's stick; auto: None, and only the learning runs (on the reference)."""
        s, k = self.s, self.s.gains
        if s.mode is AltitudeMode.HOLD:
            climb_t = pilot_climb_rate(stick_in, stick_mid, s.throttle_dz, s.speed_up_m_s, s.speed_dn_m_s)
            if math.isfinite(alt_m):
                if not math.isfinite(self.alt_t_m):
                    self.alt_t_m = alt_m
                self.alt_t_m = min(alt_m + k.leash_m, max(alt_m - k.leash_m, self.alt_t_m + climb_t * dt_s))
            alt_t = self.alt_t_m
        else:
            climb_t, alt_t = climb_ref_m_s, alt_ref_m
        self.climb_t_m_s = climb_t
        a_up, err = hold_accel(alt_m, climb_m_s, alt_t, climb_t, s.speed_up_m_s, s.speed_dn_m_s,
                               k.kp_alt_1_s, k.kp_vz_1_s)
        self.climb_err_m_s = err
        self.learn = hover_learn(self.learn, err, dt_s, k.ki_1_s2, self.g, k.learn_limit)
        if s.mode is AltitudeMode.AUTO:
            return None
        c = min(1.0, max(0.5, cos_tilt)) if math.isfinite(cos_tilt) else 1.0
        t = self.mass_kg * (self.g + a_up) / c
        return t if math.isfinite(t) else self.weight_n

    def scale(self, thrust_n: float) -> float:
        """The thrust to send as a multiple of hover thrust (bounded, finite)."""
        return thrust_scale(thrust_n, self.weight_n, self.learn)

    def thrust_fraction(self, scale: float, cos_tilt: float) -> float:
        """rates: the 0..1 thrust of SET_ATTITUDE_TARGET. Hover fraction x scale; where the
        autopilot applies its angle boost (ArduCopter set_throttle_out(.., true, ..): / cos
        of the tilt, clamped at 0.1) ours is taken out, so the tilt is compensated once."""
        f = self.s.hover_frac * scale
        if self.s.autopilot_boosts:
            f *= min(1.0, max(0.1, cos_tilt)) if math.isfinite(cos_tilt) else 1.0
        return min(1.0, max(0.0, f))
