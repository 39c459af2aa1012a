"""The pilot's stick-driven reference: the thesis's semi-automatic mode (4.2.2).

"The quadrotor is vertically controlled by a human operator. The desired velocities are
determined by using the signals from the RC system and the corresponding coordinates of the
desired position are calculated by integrating the desired velocities."

Per tick (``advance``), from the newest RC_CHANNELS the pipeline received before the tick:

1. stick -> [-1, 1] by ArduPilot's RC_Channel::norm_input_dz (RCn_MIN / TRIM / MAX / DZ from
   the autopilot's parameters when the session read them, else 1100 / 1500 / 1900 / 20 us;
   ArduCopter's default dead zone is 20 us). Channels from RCMAP_ROLL / PITCH / YAW, else
   1 / 2 / 4. No RC yet, an RC sample older than ``rc_timeout_s`` (vehicle time), or a
   channel reading outside 800..2200 us (0 = not on the radio) counts as centred sticks:
   the set-point stops.
2. body-frame (heading-frame) velocity command: forward = -pitch (stick forward = low PWM =
   nose down, as ArduCopter), right = +roll, scaled by ``max_speed_m_s`` at full stick, and
   a (circular) limit on the magnitude so that full diagonal stick is not faster;
3. rotated into NED by the vehicle's *current* heading psi (2.29):
   u_N = cos(psi) fwd - sin(psi) right, u_E = sin(psi) fwd + cos(psi) right;
   yaw stick -> heading rate u_psi = max_yaw_rate * yaw_in;
4. smoothed: each axis runs a critically damped 4th-order filter on the velocity command,
   V(s) / U(s) = w^4 / (s + w)^4, whose states are V_d, V_d', V_d'', V_d''' exactly, and
   P_d is their integral. Assumption 2 (the laws use P_d and its derivatives up to the 4th,
   i.e. V_d''' -- (4.71), (4.85)-(4.86)) then holds: V_d''' is continuous (a state of the
   filter), only V_d'''' = P_d^(5) jumps when a stick moves. The filter's step response is
   monotone (four real poles), so a released stick brings V_d to 0 without reversing and
   P_d to a stop without overshoot or jump: the set-point holds where it stopped.

Integration is exact for the stick value held over the tick interval (zero-order hold on
the command; ``filter_step``, the matrix exponential's map in closed form), so the result is a pure
function of the RC messages received before each tick and of the tick times: a replay with
the same tick times reproduces every sample bit for bit. No clock is read here.

Altitude: P_d's D component stays where the vehicle was at engage and its derivatives are 0
(the pilot flies the throttle; in the angles output the controller commands roll/pitch only).

Heading: yaw_d starts at the engage heading and integrates the (filtered) yaw-rate command;
the controller uses it with its yaw set-point mode.

The angles output overrides the roll/pitch (and yaw) channels, and RC_CHANNELS reports the
channels *after* overrides (ArduPilot, and the embedded vehicle): there the pilot's sticks
cannot be read, only our own command would come back. So this reference refuses a stick
channel that the output drives (``check_channels``); fly it with the rates or motors output,
or map the set-point to spare channels (``roll_ch`` / ``pitch_ch`` / ``yaw_ch``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any, Mapping

import numpy as np

from sitl_ctl._jit import jit
from sitl_ctl.control.registry import TrajectoryKind, trajectory_kind, trajectory_names
from sitl_ctl.records import RcSample, ReferenceSample

__all__ = ["STICK_NAMES", "StickParams", "StickReference", "StickError", "filter_step",
           "filter_matrices_expm", "stick_norm"]

# The names that choose this reference (the registry holds them, with their aliases).
STICK_NAMES = tuple(n for n in trajectory_names() if trajectory_kind(n) is TrajectoryKind.STICKS)

# ArduPilot RCn_* defaults (RC_Channel.cpp) and ArduCopter's stick dead zone
_VALID_US = (800, 2200)  # outside: a failed or absent channel (0 = not on the radio)


class StickError(ValueError):
    """Bad stick-reference configuration."""


@dataclass(frozen=True)
class StickParams:
    max_speed_m_s: float = 2.0  # horizontal speed at full stick
    # w of w^4 / (s + w)^4: peak accel 0.224 w dV (a 2 m/s step: 1.8 m/s^2, ~10 deg tilt), group
    # delay 4 / w (1 s: the set-point starts and stops about 1 s after the stick -- measured in
    # the loop, a yaw turn then a push flew the push at the mid-turn heading)
    bandwidth_rad_s: float = 4.0
    max_yaw_rate_deg_s: float = 45.0  # heading rate at full yaw stick
    dead_zone_us: float | None = None  # None: RCn_DZ from the autopilot, else 20 us
    rc_timeout_s: float = 0.5  # RC older than this (vehicle time) = sticks centred
    max_dt_s: float = 1.0  # one tick never integrates more than this (a stalled loop)
    roll_ch: int | None = None  # None: RCMAP_ROLL, else 1
    pitch_ch: int | None = None  # None: RCMAP_PITCH, else 2
    yaw_ch: int | None = None  # None: RCMAP_YAW, else 4

    def __post_init__(self) -> None:
        for name in ("max_speed_m_s", "bandwidth_rad_s", "rc_timeout_s", "max_dt_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise StickError(f"sticks: {name} must be finite and > 0, got {v!r}")
        if not (math.isfinite(self.max_yaw_rate_deg_s) and self.max_yaw_rate_deg_s >= 0):
            raise StickError(f"sticks: max_yaw_rate_deg_s must be finite and >= 0, got {self.max_yaw_rate_deg_s!r}")
        if self.bandwidth_rad_s > 50.0:
            raise StickError("sticks: bandwidth_rad_s above 50 rad/s is no smoothing (V_d''' ~ w^3)")
        if self.dead_zone_us is not None and not (math.isfinite(self.dead_zone_us) and 0 <= self.dead_zone_us < 200):
            raise StickError(f"sticks: dead_zone_us must be in [0, 200), got {self.dead_zone_us!r}")
        for name in ("roll_ch", "pitch_ch", "yaw_ch"):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, int) and 1 <= v <= 18):
                raise StickError(f"sticks: {name} must be an RC channel 1..18, got {v!r}")

    @staticmethod
    def from_mapping(kw: Mapping[str, Any]) -> "StickParams":
        known = [f.name for f in fields(StickParams)]
        unknown = sorted(set(kw) - set(known))
        if unknown:
            raise StickError(f"sticks: unrecognized parameter(s) {', '.join(map(repr, unknown))} "
                             f"(known: {', '.join(known)})")
        return StickParams(**dict(kw))


def stick_norm(pwm: float, min_us: float, trim_us: float, max_us: float, dz_us: float, reversed_: bool) -> float:
    """RC_Channel::norm_input_dz (as sitl_ctl.link.ardupilot): PWM -> [-1, 1], dead zone removed."""
    from sitl_ctl.link.ardupilot import norm_input_dz

    return norm_input_dz(pwm, min_us, trim_us, max_us, dz_us, reversed_)


def _augmented(w: float) -> np.ndarray:
    """The 6x6 [[A, b], [0, 0]] of one axis, state [P, V, V', V'', V''', u] (u held)."""
    M = np.zeros((6, 6))
    M[0, 1] = M[1, 2] = M[2, 3] = M[3, 4] = 1.0
    M[4, 1:5] = (-w ** 4, -4.0 * w ** 3, -6.0 * w ** 2, -4.0 * w)
    M[4, 5] = w ** 4
    return M


def filter_matrices_expm(w: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Readable reference for ``filter_step``: (Phi (5x5), Gamma (5,)) of one axis over ``dt``
    with the command held, x(t + dt) = Phi x(t) + Gamma u = expm([[A, b], [0, 0]] dt), where
    x = [P, V, V', V'', V'''] and x' = A x + b u is
        P' = V, V' = x3, x3' = x4, x4' = x5,
        x5' = w^4 (u - V) - 4 w^3 V' - 6 w^2 V'' - 4 w V'''      ((s + w)^4 expanded).
    """
    from scipy.linalg import expm

    E = expm(_augmented(w) * dt)
    return np.ascontiguousarray(E[:5, :5]), np.ascontiguousarray(E[:5, 5])


@jit
def _gamma_p(a: int, tau: float) -> float:
    """Regularised lower incomplete gamma P(a, tau) for integer a >= 1:
    e^-tau sum_{k >= a} tau^k / k! (the exponential series' tail: no cancellation) for
    tau < 1, else 1 - e^-tau sum_{k < a} tau^k / k!."""
    if tau < 1.0:
        term = 1.0
        for k in range(1, a + 1):
            term *= tau / k  # tau^a / a!
        s = 0.0
        k = a
        while term > 1e-18 * s or s == 0.0:
            s += term
            k += 1
            term *= tau / k
            if term == 0.0:
                break
        return math.exp(-tau) * s
    term = 1.0
    s = 0.0
    for k in range(a):
        s += term
        term *= tau / (k + 1)
    return 1.0 - math.exp(-tau) * s


@jit
def filter_step(x: np.ndarray, u: np.ndarray, w: float, dt: float) -> np.ndarray:
    """x (k, 5), rows [P, V, V', V'', V'''], u (k,) held over dt -> x(t + dt), exactly.

    e = V - u obeys (D + w)^4 e = 0, so g = e^(w t) e is a cubic: its Taylor coefficients
    G_m = g^(m)(0) = sum_n C(m, n) w^(m - n) e^(n)(0) (Leibniz), then
    e^(n)(dt) = e^(-w dt) sum_j C(n, j) (-w)^(n - j) g^(j)(dt), and
    P(dt) = P + u dt + int_0^dt e = P + u dt + sum_m G_m / w^(m + 1) P(m + 1, w dt).
    The same map as ``filter_matrices_expm`` (tests), without a matrix exponential per tick
    (on the wall-clock tick grid dt differs every tick).
    """
    k_rows = x.shape[0]
    out = np.empty_like(x)
    tau = w * dt
    ex = math.exp(-tau)
    pg = np.empty(4)
    for m in range(4):
        pg[m] = _gamma_p(m + 1, tau)
    e = np.empty(4)
    G = np.empty(4)
    gd = np.empty(4)
    for r in range(k_rows):
        for n in range(4):
            e[n] = x[r, 1 + n]
        e[0] -= u[r]
        G[0] = e[0]
        G[1] = e[1] + w * e[0]
        G[2] = e[2] + 2.0 * w * e[1] + w * w * e[0]
        G[3] = e[3] + 3.0 * w * e[2] + 3.0 * w * w * e[1] + w * w * w * e[0]
        # g^(j)(dt) = sum_{m >= j} G_m dt^(m - j) / (m - j)!
        gd[0] = G[0] + dt * (G[1] + dt * (G[2] / 2.0 + dt * G[3] / 6.0))
        gd[1] = G[1] + dt * (G[2] + dt * G[3] / 2.0)
        gd[2] = G[2] + dt * G[3]
        gd[3] = G[3]
        out[r, 1] = u[r] + ex * gd[0]
        out[r, 2] = ex * (gd[1] - w * gd[0])
        out[r, 3] = ex * (gd[2] - 2.0 * w * gd[1] + w * w * gd[0])
        out[r, 4] = ex * (gd[3] - 3.0 * w * gd[2] + 3.0 * w * w * gd[1] - w * w * w * gd[0])
        inc = G[0] / w * pg[0] + G[1] / (w * w) * pg[1] + G[2] / (w * w * w) * pg[2] + G[3] / (w * w * w * w) * pg[3]
        out[r, 0] = x[r, 0] + u[r] * dt + inc
    return out


class StickReference:
    """The set-point the pilot flies with the sticks; see the module docstring.

    Built unanchored (``StickReference(params)``); the pipeline calls ``anchor`` at engage
    and ``advance(t, rc, q, t_vehicle_s)`` once per tick, which returns the tick's sample.
    ``sample(t)`` returns the sample of the last ``advance`` (t must be that tick's time).
    """

    stateful = True

    def __init__(self, params: StickParams | None = None, **kw) -> None:
        if params is not None and kw:
            raise StickError("give StickParams or keywords, not both")
        self.p = params if params is not None else StickParams.from_mapping(kw)
        self._x = np.zeros((3, 5))  # rows N, E, yaw: [P, V, V', V'', V''']
        self._p_down = 0.0
        self._t = math.nan
        self._cal: dict[str, tuple] = {}
        self.channels = (1, 2, 4)
        self.u = np.zeros(3)  # last velocity / yaw-rate command (NED m/s, rad/s)
        self._last: ReferenceSample | None = None

    # -- engage -------------------------------------------------------------------------
    def channel_map(self, vehicle_params: Mapping[str, float]) -> tuple[int, int, int]:
        from sitl_ctl.link.params import rc_map

        r, p, _t, y = rc_map(vehicle_params)
        return self.p.roll_ch or r, self.p.pitch_ch or p, self.p.yaw_ch or y

    def check_channels(self, vehicle_params: Mapping[str, float], driven: tuple[int, ...]) -> None:
        """Refuse stick channels the output overrides (RC_CHANNELS would echo our command)."""
        r, p, y = self.channel_map(vehicle_params)
        clash = sorted({r, p} & set(driven)) + ([y] if (y in driven and self.p.max_yaw_rate_deg_s > 0) else [])
        if clash:
            raise StickError(
                f"the sticks reference reads the pilot's RC channel(s) {', '.join(map(str, sorted(set(clash))))} "
                "from RC_CHANNELS, but this output overrides them and the autopilot reports channels after "
                "overrides (our own command would come back): use --output rates or motors, or other "
                "channels (trajectory parameters roll_ch / pitch_ch / yaw_ch)")

    def anchor(self, p0_ned_m: np.ndarray, yaw0_rad: float, t0_s: float,
               vehicle_params: Mapping[str, float] | None = None, driven: tuple[int, ...] = ()) -> "StickReference":
        """Start at the engage point at rest: P_d = P0, V_d and its derivatives 0, yaw_d = psi0."""
        from sitl_ctl.link.params import COPTER_DEAD_ZONE_US, rc_channel

        vp = dict(vehicle_params or {})
        self.check_channels(vp, driven)
        self.channels = self.channel_map(vp)
        self._cal = {}
        for ch in self.channels:
            c = rc_channel(vp, ch, COPTER_DEAD_ZONE_US["roll"])  # ArduPilot's defaults where missing
            if self.p.dead_zone_us is not None:
                c["DZ"] = float(self.p.dead_zone_us)
            if not c["MIN"] < c["TRIM"] < c["MAX"]:
                raise StickError(f"RC{ch}: MIN {c['MIN']:g} < TRIM {c['TRIM']:g} < MAX {c['MAX']:g} does not hold")
            self._cal[ch] = (c["MIN"], c["TRIM"], c["MAX"], c["DZ"], bool(c["REVERSED"]))
        p0 = np.asarray(p0_ned_m, dtype=float)
        if not (np.all(np.isfinite(p0)) and math.isfinite(yaw0_rad) and math.isfinite(t0_s)):
            raise StickError("sticks: non-finite engage point")
        self._x[:] = 0.0
        self._x[0, 0], self._x[1, 0], self._x[2, 0] = p0[0], p0[1], float(yaw0_rad)
        self._p_down = float(p0[2])
        self._t = float(t0_s)
        self.u[:] = 0.0
        self._last = self._make_sample(self._t)
        return self

    # -- per tick -----------------------------------------------------------------------
    def sticks(self, rc: RcSample | None, t_vehicle_s: float) -> tuple[float, float, float]:
        """(roll, pitch, yaw) in [-1, 1], dead zone removed; centred when RC is missing or stale."""
        if rc is None or not (t_vehicle_s - rc.t_s <= self.p.rc_timeout_s):
            return 0.0, 0.0, 0.0
        out = []
        for ch in self.channels:
            v = rc.channels_us[ch - 1] if len(rc.channels_us) >= ch else 0
            if not (_VALID_US[0] <= v <= _VALID_US[1]):
                out.append(0.0)
                continue
            out.append(stick_norm(float(v), *self._cal[ch]))
        return out[0], out[1], out[2]

    def command(self, roll: float, pitch: float, yaw: float, psi: float) -> np.ndarray:
        """[u_N, u_E, u_psi]: sticks -> heading-frame velocity -> NED by the heading psi."""
        fwd, right = -pitch, roll  # stick forward = low PWM = nose down = forward
        n = math.hypot(fwd, right)
        if n > 1.0:  # full diagonal stick is no faster than full forward
            fwd, right = fwd / n, right / n
        vmax = self.p.max_speed_m_s
        c, s = math.cos(psi), math.sin(psi)
        return np.array([vmax * (c * fwd - s * right), vmax * (s * fwd + c * right),
                         math.radians(self.p.max_yaw_rate_deg_s) * yaw])

    def advance(self, t_s: float, rc: RcSample | None, q: np.ndarray, t_vehicle_s: float) -> ReferenceSample:
        """Integrate from the previous tick to ``t_s`` with the newest sticks held; sample."""
        if not math.isfinite(self._t):
            raise StickError("sticks reference used before anchor()")
        q0, q1, q2, q3 = (float(v) for v in q)
        psi = math.atan2(2.0 * (q0 * q3 + q1 * q2), 1.0 - 2.0 * (q2 * q2 + q3 * q3))  # (2.29)
        u = self.command(*self.sticks(rc, t_vehicle_s), psi if math.isfinite(psi) else float(self._x[2, 0]))
        dt = min(max(float(t_s) - self._t, 0.0), self.p.max_dt_s)
        if dt > 0.0:
            self._x = filter_step(self._x, u, self.p.bandwidth_rad_s, dt)
        self.u = u
        self._t = max(self._t, float(t_s))
        self._last = self._make_sample(float(t_s))
        return self._last

    def _make_sample(self, t_s: float) -> ReferenceSample:
        x = self._x
        p = np.array([x[0, 0], x[1, 0], self._p_down])
        v, a, j, s = (np.array([x[0, k], x[1, k], 0.0]) for k in (1, 2, 3, 4))
        return ReferenceSample(t_s, p, v, a, j, s, float(x[2, 0]), float(x[2, 1]), float(x[2, 2]))

    def sample(self, t_s: float) -> ReferenceSample:
        if self._last is None:
            raise StickError("sticks reference used before anchor()")
        if float(t_s) != self._last.t_s:
            raise StickError("the sticks reference is integrated tick by tick: sample(t) only at the last "
                             "advance(t) (it cannot look ahead: the pilot has not moved the sticks yet)")
        return self._last
