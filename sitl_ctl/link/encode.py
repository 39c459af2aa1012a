"""Commands -> MAVLink messages. Nothing non-finite ever reaches the wire.

Every builder checks its inputs: a NaN or infinity raises ``CommandError`` (a ValueError)
so that the caller disengages and releases the overrides; finite values out of range are
clamped to the documented limits. Builders are pure: they return a message and send
nothing (``Link.send`` does).

Output modes:

- ``angles`` -- RC_CHANNELS_OVERRIDE for STABILIZE/ALT_HOLD: roll and pitch sticks from
  the tilt of Q_d, yaw as a rate stick, and **channel 3 = 65535 (ignore) so the throttle
  stays with the pilot**. Undriven channels are "ignore" (65535 on 1-8, 0 on 9-18).
  The tilt is taken in the vehicle's *current* heading frame, because ArduCopter applies
  roll/pitch targets relative to its own heading while the yaw stick only commands a rate.
  The sticks are the exact inverse of ArduCopter's own mapping (``ardupilot.py``):
  rc_input_to_roll_pitch() with ANGLE_MAX (beyond it the tilt vector is shortened keeping
  its direction, as ArduCopter limits it), and the RCn_MIN/TRIM/MAX/DZ calibration with
  its dead zone stepped over, so a 0.5 deg command is not lost in the 20 us dead band.
- ``rates`` -- SET_ATTITUDE_TARGET with body rates (type_mask ignores the attitude) and a
  thrust in [0, 1]. ArduCopter reads ``thrust`` as a climb rate unless GUID_OPTIONS bit 3
  (8) is set (GCS_MAVLink_Copter.cpp handle_message_set_attitude_target); check it first.
- ``motors`` -- RC_CHANNELS_OVERRIDE of per-motor PWM on the channels the vehicle passes
  through to its motors (SERVOn_FUNCTION 51..66 = RCIN1..16).

Release: 0 on channels 1-8, 65534 on 9-18 (``rc_release``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np

from sitl_ctl._jit import JIT_ENABLED, jit
from sitl_ctl.frames import q_to_euler
from sitl_ctl.link.ardupilot import (
    RC_IGNORE,
    RC_IGNORE_HIGH,
    RC_RELEASE_HIGH,
    RC_RELEASE_LOW,
    input_expo_inverse,
    pwm_from_norm,
)
from sitl_ctl.link.connection import mavlink
from sitl_ctl.link.params import ArduPilotSettings, StickCal

__all__ = [
    "CommandError",
    "RC_IGNORE",
    "RC_RELEASE_LOW",
    "RC_RELEASE_HIGH",
    "RC_IGNORE_HIGH",
    "rc_override",
    "rc_release",
    "StickMap",
    "tilt_in_heading_frame",
    "stick_pwm",
    "lean_sticks",
    "angle_sticks",
    "angles_override",
    "angles_override_lean",
    "AnglesEncoder",
    "attitude_target_rates",
    "ATTITUDE_TARGET_RATES_MASK",
    "motors_override",
    "timesync_request",
]

N_RC = 18
PWM_MIN_US = 1000
PWM_MAX_US = 2000


class CommandError(ValueError):
    """A command that must not be sent (non-finite, or nonsense)."""


def _check_finite(name: str, *vals: float) -> None:
    for v in vals:
        if not math.isfinite(v):
            raise CommandError(f"{name} is not finite ({v}); refusing to send it")


def _rc_message(target_system: int, target_component: int, fields: list[int]):
    """RC_CHANNELS_OVERRIDE from its 18 channel fields (already ints in range). pymavlink's
    constructor is cheap enough (~1.5 us here); measured, a message filled from a template
    of its attributes was slower."""
    return mavlink.MAVLink_rc_channels_override_message(target_system, target_component, *fields)


def _fields(values: Mapping[int, int]) -> list[int]:
    """18 RC_CHANNELS_OVERRIDE fields: given channels, the rest ignore."""
    out = [RC_IGNORE] * 8 + [RC_IGNORE_HIGH] * 10
    for ch, v in values.items():
        out[ch - 1] = int(v)
    return out


def _check_channel(ch) -> int:
    if isinstance(ch, bool) or not isinstance(ch, (int, np.integer)) or not 1 <= int(ch) <= N_RC:
        raise CommandError(f"RC channel must be 1..{N_RC}, got {ch!r}")
    return int(ch)


def rc_override(target_system: int, target_component: int, channels_us: Mapping[int, float],
                pwm_min_us: float = PWM_MIN_US, pwm_max_us: float = PWM_MAX_US):
    """RC_CHANNELS_OVERRIDE driving ``channels_us`` {channel (1-based): PWM}; others ignored.

    PWM is rounded and clamped to [pwm_min_us, pwm_max_us]; NaN/inf raises CommandError.
    """
    vals = {}
    for ch, pwm in channels_us.items():
        ch = _check_channel(ch)
        pwm = float(pwm)
        _check_finite(f"RC{ch} PWM", pwm)
        vals[ch] = int(round(min(pwm_max_us, max(pwm_min_us, pwm))))
    return _rc_message(int(target_system), int(target_component), _fields(vals))


def _pwm_field(ch: int, pwm, pwm_min_us: float = PWM_MIN_US, pwm_max_us: float = PWM_MAX_US) -> int:
    """One PWM as ``rc_override`` stores it on channel ``ch``: finite-checked, clamped, rounded."""
    pwm = float(pwm)
    if not math.isfinite(pwm):
        _check_finite(f"RC{ch} PWM", pwm)
    return int(round(min(pwm_max_us, max(pwm_min_us, pwm))))


_IGNORE_FIELDS = [RC_IGNORE] * 8 + [RC_IGNORE_HIGH] * 10


def _channel_ok(ch) -> int:
    return ch if (type(ch) is int and 1 <= ch <= N_RC) else _check_channel(ch)


def rc_release(target_system: int, target_component: int, channels: Sequence[int] | None = None):
    """Give ``channels`` (default all 18) back to the RC radio: 0 on 1-8, 65534 on 9-18."""
    chans = range(1, N_RC + 1) if channels is None else channels
    vals = {}
    for ch in chans:
        ch = _check_channel(ch)
        vals[ch] = RC_RELEASE_LOW if ch <= 8 else RC_RELEASE_HIGH
    return mavlink.MAVLink_rc_channels_override_message(int(target_system), int(target_component), *_fields(vals))


@dataclass(frozen=True, slots=True)
class StickMap:
    """How ArduCopter turns sticks into angle/rate targets (read it with
    ``params.read_ardupilot_settings`` and ``StickMap.from_settings``)."""

    angle_max_rad: float = math.radians(30.0)  # ANGLE_MAX 3000 cdeg
    yaw_rate_max_rad_s: float = math.radians(202.5)  # PILOT_Y_RATE
    yaw_expo: float = 0.0  # PILOT_Y_EXPO
    roll: StickCal = field(default_factory=StickCal)
    pitch: StickCal = field(default_factory=StickCal)
    yaw: StickCal = field(default_factory=StickCal)
    roll_channel: int = 1  # RCMAP_ROLL
    pitch_channel: int = 2  # RCMAP_PITCH
    throttle_channel: int = 3  # RCMAP_THROTTLE: never driven in angles mode
    yaw_channel: int = 4  # RCMAP_YAW

    def __post_init__(self):
        if not (0.0 < self.angle_max_rad <= math.radians(85.0)):
            raise ValueError(f"angle_max_rad must be in (0, 85 deg], got {self.angle_max_rad}")
        if not self.yaw_rate_max_rad_s > 0.0:
            raise ValueError("yaw_rate_max_rad_s must be > 0")
        chans = {self.roll_channel, self.pitch_channel, self.throttle_channel, self.yaw_channel}
        if len(chans) != 4:
            raise ValueError("roll/pitch/throttle/yaw channels must be distinct")

    @staticmethod
    def from_settings(s: ArduPilotSettings) -> "StickMap":
        return StickMap(
            angle_max_rad=s.angle_max_rad,
            yaw_rate_max_rad_s=s.pilot_yaw_rate_rad_s,
            yaw_expo=s.pilot_yaw_expo,
            roll=s.sticks["roll"], pitch=s.sticks["pitch"], yaw=s.sticks["yaw"],
            roll_channel=s.rcmap[0], pitch_channel=s.rcmap[1], throttle_channel=s.rcmap[2],
            yaw_channel=s.rcmap[3],
        )


def _axis_in_heading_frame(q_d, yaw_rad: float) -> tuple[float, float, float]:
    """Q_d's body z axis, z = R(Q_d)^T e3 (2.31), rotated by -yaw about down: h = Rz(-yaw) z."""
    # tolist: the same floats as float(c), without a generator (this runs every tick)
    w, x, y, z = (q_d.tolist() if isinstance(q_d, np.ndarray) and q_d.dtype.kind == "f"
                  else (float(c) for c in q_d))
    isfinite = math.isfinite
    if not (isfinite(w) and isfinite(x) and isfinite(y) and isfinite(z) and isfinite(yaw_rad)):
        _check_finite("q_d", w, x, y, z)
        _check_finite("yaw", yaw_rad)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if n < 1e-6:
        raise CommandError("q_d has zero norm")
    return _unit_axis_in_heading_frame(w / n, x / n, y / n, z / n, float(yaw_rad))


@jit
def _unit_axis_in_heading_frame(w, x, y, z, yaw_rad):
    """``_axis_in_heading_frame`` of the unit quaternion (w, x, y, z), unchecked: compiled,
    so that ``_k_sticks`` computes it with the same code."""
    zx = 2.0 * (x * z + w * y)
    zy = 2.0 * (y * z - w * x)
    zz = 1.0 - 2.0 * (x * x + y * y)
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return c * zx + s * zy, -s * zx + c * zy, zz


def tilt_in_heading_frame(q_d, yaw_rad: float) -> tuple[float, float]:
    """(roll, pitch) of Q_d's thrust axis seen in the frame yawed by ``yaw_rad`` (rad).

    With h = Rz(-yaw) R(Q_d)^T e3 = Ry(th) Rx(phi) e3 = [cos(phi) sin(th), -sin(phi),
    cos(phi) cos(th)] for ZYX Euler (phi, th): roll = atan2(-h_y, hypot(h_x, h_z)) and
    pitch = atan2(h_x, h_z). Q_d's own yaw does not matter: only its thrust axis does.
    """
    hx, hy, hz = _axis_in_heading_frame(q_d, yaw_rad)
    return math.atan2(-hy, math.hypot(hx, hz)), math.atan2(hx, hz)


def stick_pwm(u: float, cal: StickCal) -> int:
    """The integer PWM (us) that ArduPilot's norm_input_dz reads back as stick ``u``."""
    return int(round(pwm_from_norm(u, cal.min_us, cal.trim_us, cal.max_us, cal.dz_us, cal.reversed)))


def lean_sticks(q_d, yaw_now_rad: float, angle_max_rad: float) -> tuple[float, float, float, float]:
    """(roll_in, pitch_in, roll_rad, pitch_rad): sticks in [-1, 1] that make ArduCopter tilt to Q_d.

    The desired thrust axis is the body z of Q_d, z = R(Q_d)^T e3 (2.31); ArduCopter reads
    the sticks in the vehicle's *current* heading frame, so the axis is rotated by -psi_now
    first (Q_d's own yaw does not matter). ZYX Euler gives z_h = (c_phi s_theta, -s_phi,
    c_phi c_theta), and rc_input_to_roll_pitch (ardupilot.py) maps sticks to the horizontal
    thrust t = (-tan(A pitch_in), tan(A roll_in)), pitch = -atan(t_x), roll =
    atan(cos(pitch) t_y). Here t = -z_h[:2] / z_h[2] is limited to |t| <= tan(A) -- the
    vector shortened, its direction kept, as ArduCopter's limit_length of the same vector
    (the total tilt limit ANGLE_MAX, not one per axis) -- and inverted:
    pitch_in = -atan(t_x) / A, roll_in = atan(t_y) / A. A desired axis at or past the
    horizontal leans the limit in its horizontal direction.
    """
    a = min(float(angle_max_rad), math.radians(85.0))  # rc_input_to_roll_pitch's cap
    return _lean_from_axis(*_axis_in_heading_frame(q_d, yaw_now_rad), a, math.tan(a))


@jit
def _lean_from_axis(zx, zy, zz, a, lim):
    """``lean_sticks`` from the axis in the heading frame, ``a`` the capped ANGLE_MAX and
    ``lim`` = tan(a): (roll_in, pitch_in, roll_rad, pitch_rad). Compiled, and called by
    ``_k_sticks`` too."""
    # |t| as the square root of the sum of squares (correctly rounded in CPython and in
    # numba alike, unlike math.hypot's last bit): the same bits interpreted
    if zz <= 1e-9:
        h = math.sqrt(zx * zx + zy * zy)
        tx, ty = (-zx / h * lim, -zy / h * lim) if h > 0.0 else (0.0, 0.0)
    else:
        tx, ty = -zx / zz, -zy / zz
        h = math.sqrt(tx * tx + ty * ty)
        if h > lim:
            tx, ty = tx * lim / h, ty * lim / h
    pitch = -math.atan(tx)
    roll = math.atan(math.cos(pitch) * ty)
    return math.atan(ty) / a, -math.atan(tx) / a, roll, pitch


def angle_sticks(q_d, yaw_now_rad: float, yaw_rate_rad_s: float | None, m: StickMap = StickMap()) -> dict[int, int]:
    """{channel: PWM} for roll, pitch and yaw (never the throttle) that make ArduCopter's
    STABILIZE/ALT_HOLD target the tilt of Q_d (``lean_sticks``) and turn at
    ``yaw_rate_rad_s`` (None: the yaw stick is left to the pilot)."""
    roll_in, pitch_in, _, _ = lean_sticks(q_d, yaw_now_rad, m.angle_max_rad)
    out = {m.roll_channel: stick_pwm(roll_in, m.roll), m.pitch_channel: stick_pwm(pitch_in, m.pitch)}
    if yaw_rate_rad_s is not None:
        _check_finite("yaw rate", yaw_rate_rad_s)
        out[m.yaw_channel] = stick_pwm(input_expo_inverse(yaw_rate_rad_s / m.yaw_rate_max_rad_s, m.yaw_expo), m.yaw)
    return out


def angles_override(target_system: int, target_component: int, q_d, yaw_now_rad: float,
                    yaw_rate_rad_s: float | None, m: StickMap = StickMap()):
    """RC_CHANNELS_OVERRIDE for the ``angles`` mode; the throttle channel is 65535."""
    return angles_override_lean(target_system, target_component, q_d, yaw_now_rad, yaw_rate_rad_s, m)[0]


def angles_override_lean(target_system: int, target_component: int, q_d, yaw_now_rad: float,
                         yaw_rate_rad_s: float | None, m: StickMap = StickMap()):
    """(``angles_override(...)``, roll_rad, pitch_rad): the message and the tilt it asks for
    (``lean_sticks``'s last two), computed once. ``AnglesEncoder(m)`` does the work; a caller
    that sends many commands with one StickMap keeps the encoder."""
    return AnglesEncoder(m).encode(target_system, target_component, q_d, yaw_now_rad, yaw_rate_rad_s)


# The compiled angles encoder takes only inputs whose every intermediate is finite and far
# from overflow; anything else goes the Python way (which raises CommandError where it must).
_K_INPUT_MAX = 1.0e3


@jit
def _k_sticks(q_d, yaw_now, yaw_rate, has_yaw, P):
    """AnglesEncoder's sticks, compiled: (ok, roll_rad, pitch_rad, pwm_roll, pwm_pitch, pwm_yaw).

    ok = False leaves the command to ``AnglesEncoder._encode`` (the same steps in Python,
    which also raises CommandError): an input outside _K_INPUT_MAX or |Q_d| < 1e-6.
    P = [A, tan(A), yaw rate max, yaw expo, then per stick (roll, pitch, yaw) reversed,
    trim + dz, max - trim - dz, trim - dz, trim - dz - min, trim].
    """
    big = _K_INPUT_MAX
    w, x, y, z = q_d[0], q_d[1], q_d[2], q_d[3]
    if not (abs(w) <= big and abs(x) <= big and abs(y) <= big and abs(z) <= big and abs(yaw_now) <= big
            and abs(yaw_rate) <= big):  # (NaN fails every comparison)
        return False, 0.0, 0.0, 0, 0, 0
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if n < 1e-6:
        return False, 0.0, 0.0, 0, 0, 0
    # Q_d's body z axis, z = R(Q_d)^T e3 (2.31), in the heading frame, then the sticks
    # (rc_input_to_roll_pitch inverted, t shortened to ANGLE_MAX keeping its direction)
    zx, zy, zz = _unit_axis_in_heading_frame(w / n, x / n, y / n, z / n, yaw_now)
    u_roll, u_pitch, roll, pitch = _lean_from_axis(zx, zy, zz, P[0], P[1])
    u_yaw = 0.0
    if has_yaw:  # input_expo_inverse (ardupilot.py)
        u_yaw = min(1.0, max(-1.0, yaw_rate / P[2]))
        e = P[3]
        if e < 0.95:
            d = (1.0 - e) + e * abs(u_yaw)
            u_yaw = u_yaw / d if d > 0.0 else 0.0
    return (True, roll, pitch, _k_stick_pwm(u_roll, P, 4), _k_stick_pwm(u_pitch, P, 10),
            _k_stick_pwm(u_yaw, P, 16))


@jit
def _k_angles(q_d, q, omega_cmd, has_yaw, P):
    """The angles command from the vehicle's attitude Q: its heading psi and the yaw rate
    psi' of the commanded body rates, (2.29) (``outputs.euler_of``, ``euler_yaw_rate``),
    then ``_k_sticks``: (ok, roll_rad, pitch_rad, yaw_rate, pwm_roll, pwm_pitch, pwm_yaw)."""
    big = _K_INPUT_MAX
    if not (abs(q[0]) <= big and abs(q[1]) <= big and abs(q[2]) <= big and abs(q[3]) <= big
            and abs(omega_cmd[1]) <= big and abs(omega_cmd[2]) <= big):
        return False, 0.0, 0.0, 0.0, 0, 0, 0
    e = q_to_euler(q)
    phi, theta = e[0], e[1]
    yaw_rate = (omega_cmd[1] * math.sin(phi) + omega_cmd[2] * math.cos(phi)) / max(math.cos(theta), 1e-3)
    ok, roll, pitch, pr, pp, py = _k_sticks(q_d, e[2], yaw_rate, has_yaw, P)
    return ok, roll, pitch, yaw_rate, pr, pp, py


@jit
def _k_stick_pwm(u, P, o):
    """stick_pwm with the stick's numbers at P[o:o + 6]: pwm_from_norm (ardupilot.py), rounded
    half to even as round() rounds, then clamped to 1000..2000 as _pwm_field clamps."""
    u = min(1.0, max(-1.0, u))
    if P[o] != 0.0:
        u = -u
    if u > 0.0:
        v = P[o + 1] + u * P[o + 2]
    elif u < 0.0:
        v = P[o + 3] + u * P[o + 4]
    else:
        v = P[o + 5]
    return min(2000, max(1000, round(v)))


class AnglesEncoder:
    """The angles mode's command for one StickMap, its numbers bound once: the per-tick path.

    ``encode`` takes the same steps as ``rc_override(angle_sticks(...))`` in the same float
    operations -- ``lean_sticks`` (the thrust axis of Q_d (2.31) in the heading frame,
    shortened to ANGLE_MAX), ``input_expo_inverse`` for the yaw rate, ``stick_pwm`` per
    channel (the constants of ``pwm_from_norm`` summed here as it sums them), each PWM
    clamped to 1000..2000 and every other channel "ignore": compiled (``_k_sticks``; with
    the heading and yaw rate from the attitude, ``_k_angles``) for the common case, by
    those functions themselves (``_encode``) for the rest and where numba is off.
    tests/test_pipeline_fast.py holds both to the straightforward code bit for bit.
    StickMap guarantees the throttle channel is none of these, so it stays "ignore".
    """

    __slots__ = ("stick_map", "_a", "_lim", "_rate_max", "_expo", "_chans", "_P", "compiled")

    def __init__(self, m: StickMap = StickMap(), compiled: bool = True) -> None:
        self.stick_map = m
        self._a = min(float(m.angle_max_rad), math.radians(85.0))  # rc_input_to_roll_pitch's cap
        self._lim = math.tan(self._a)
        self._rate_max = m.yaw_rate_max_rad_s
        self._expo = m.yaw_expo
        self._chans = tuple(_channel_ok(c) - 1 for c in (m.roll_channel, m.pitch_channel, m.yaw_channel))
        # per stick (roll, pitch, yaw), for _k_stick_pwm: reversed, pwm_from_norm's sums for
        # u > 0 and u < 0, trim
        cals = [(bool(c.reversed), c.trim_us + c.dz_us, c.max_us - c.trim_us - c.dz_us,
                 c.trim_us - c.dz_us, c.trim_us - c.dz_us - c.min_us, c.trim_us) for c in (m.roll, m.pitch, m.yaw)]
        self._P = np.array([self._a, self._lim, self._rate_max, self._expo]
                           + [float(v) for cal in cals for v in cal], dtype=float)
        self.compiled = bool(compiled) and JIT_ENABLED

    def encode(self, target_system: int, target_component: int, q_d, yaw_now_rad: float,
               yaw_rate_rad_s: float | None):
        """(RC_CHANNELS_OVERRIDE, roll_rad, pitch_rad); CommandError on anything non-finite."""
        if self.compiled and type(q_d) is np.ndarray and q_d.dtype == np.float64 and q_d.shape == (4,):
            has_yaw = yaw_rate_rad_s is not None
            ok, roll, pitch, pr, pp, py = _k_sticks(q_d, float(yaw_now_rad),
                                                    float(yaw_rate_rad_s) if has_yaw else 0.0, has_yaw, self._P)
            if ok:
                return self._message(target_system, target_component, pr, pp, py if has_yaw else None), roll, pitch
        return self._encode(target_system, target_component, q_d, yaw_now_rad, yaw_rate_rad_s)

    def encode_attitude(self, target_system: int, target_component: int, q_d, q, omega_cmd, yaw_control: bool):
        """``encode`` at the heading of the vehicle's attitude ``q`` with the yaw rate psi' of
        the commanded body rates ``omega_cmd`` (2.29), both computed in the same kernel:
        (RC_CHANNELS_OVERRIDE, roll_rad, pitch_rad, yaw_rate), or None where the compiled
        path does not take the inputs (the caller then takes the steps in Python)."""
        if not (self.compiled and type(q_d) is np.ndarray and q_d.dtype == np.float64 and q_d.shape == (4,)
                and type(q) is np.ndarray and q.dtype == np.float64 and q.shape == (4,)
                and type(omega_cmd) is np.ndarray and omega_cmd.dtype == np.float64 and omega_cmd.shape == (3,)):
            return None
        ok, roll, pitch, yaw_rate, pr, pp, py = _k_angles(q_d, q, omega_cmd, yaw_control, self._P)
        if not ok:
            return None
        return (self._message(target_system, target_component, pr, pp, py if yaw_control else None),
                roll, pitch, yaw_rate)

    def _message(self, target_system: int, target_component: int, pwm_roll: int, pwm_pitch: int,
                 pwm_yaw: int | None):
        fields = _IGNORE_FIELDS.copy()
        ch = self._chans
        fields[ch[0]] = pwm_roll
        fields[ch[1]] = pwm_pitch
        if pwm_yaw is not None:
            fields[ch[2]] = pwm_yaw
        return _rc_message(int(target_system), int(target_component), fields)

    def _encode(self, target_system: int, target_component: int, q_d, yaw_now_rad: float,
                yaw_rate_rad_s: float | None):
        """``encode`` in Python: every input, and the errors."""
        roll_in, pitch_in, roll, pitch = _lean_from_axis(*_axis_in_heading_frame(q_d, yaw_now_rad),
                                                         self._a, self._lim)
        m = self.stick_map
        sticks = [(roll_in, m.roll), (pitch_in, m.pitch)]
        if yaw_rate_rad_s is not None:
            _check_finite("yaw rate", yaw_rate_rad_s)
            sticks.append((input_expo_inverse(yaw_rate_rad_s / self._rate_max, self._expo), m.yaw))
        fields = _IGNORE_FIELDS.copy()
        for (u, cal), ch in zip(sticks, self._chans):
            pwm = stick_pwm(u, cal)
            # an int PWM inside 1000..2000 is its own field (_pwm_field would clamp and round it to itself)
            fields[ch] = pwm if 1000 <= pwm <= 2000 else _pwm_field(ch + 1, pwm)
        return _rc_message(int(target_system), int(target_component), fields), roll, pitch


# Ignore the attitude quaternion; use the three body rates and the thrust.
ATTITUDE_TARGET_RATES_MASK = mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE


def attitude_target_rates(target_system: int, target_component: int, omega_rad_s, thrust: float,
                          time_boot_ms: int = 0, max_rate_rad_s: float = 2.0 * math.pi):
    """SET_ATTITUDE_TARGET with body rates (FRD, rad/s) and thrust in [0, 1].

    Rates are clamped to +-max_rate_rad_s, thrust to [0, 1]. ArduCopter ignores ``q`` when
    the attitude is masked; we send identity, as the field must hold something finite.
    """
    wx, wy, wz = (float(c) for c in omega_rad_s)
    _check_finite("body rate", wx, wy, wz)
    thrust = float(thrust)
    _check_finite("thrust", thrust)
    lim = float(max_rate_rad_s)
    wx, wy, wz = min(lim, max(-lim, wx)), min(lim, max(-lim, wy)), min(lim, max(-lim, wz))
    thrust = min(1.0, max(0.0, thrust))
    return mavlink.MAVLink_set_attitude_target_message(
        int(time_boot_ms) & 0xFFFFFFFF, int(target_system), int(target_component), ATTITUDE_TARGET_RATES_MASK,
        [1.0, 0.0, 0.0, 0.0], wx, wy, wz, thrust)


def motors_override(target_system: int, target_component: int, pwm_us, channels: Sequence[int] = (1, 2, 3, 4),
                    pwm_min_us: float = 1100.0, pwm_max_us: float = 1900.0):
    """RC_CHANNELS_OVERRIDE carrying motor i's PWM on ``channels[i]`` (motors mode).

    The vehicle must map those RC inputs to its motor outputs (SERVOn_FUNCTION = 50 + channel)
    -- and ArduPilot passes them through even when disarmed: SITL or props off only.
    """
    pwm = [float(p) for p in pwm_us]
    if len(pwm) != len(channels):
        raise CommandError(f"{len(pwm)} motor PWMs for {len(channels)} channels")
    _check_finite("motor PWM", *pwm)
    # = rc_override(..., dict(zip(channels, pwm)), ...): the fields in the same order (a
    # repeated channel keeps its last PWM, as the dict did)
    fields = _IGNORE_FIELDS.copy()
    for ch, p in zip(channels, pwm):
        fields[_channel_ok(ch) - 1] = int(round(min(pwm_max_us, max(pwm_min_us, p))))
    return _rc_message(int(target_system), int(target_component), fields)


def timesync_request(ts1_ns: int):
    """TIMESYNC with tc1 = 0 (a request). The embedded vehicle in lockstep also takes it as
    "the controller has answered this tick" when no other command is sent."""
    return mavlink.MAVLink_timesync_message(0, int(ts1_ns))
