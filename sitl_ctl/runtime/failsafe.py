"""Failsafe watchers, apart from the session's state machine: each takes what it needs
(ages on the failsafe clock, the tick's result, the vehicle's reports) and says, in words,
why control must be released.

``Failsafes``: the limits the control loop checks on every tick -- the vehicle's heartbeat
lost for ``heartbeat_timeout_s`` past its next 1 Hz beat, a needed stream older than its
stale limit, our own loop stalled longer than ``stale_s``, the estimate's GPS fix too old,
the horizontal tracking error above ``max_error_m``.

``RestLimits`` / ``not_at_rest``: before ``motors`` engages, the vehicle must be near rest
(speed, body rate, tilt); the session waits for it, or does not engage.

``LoopWatchdog``: a daemon thread outside the event loop. The loop pets it from a timer
callback; if the loop itself stops running (a callback that blocks, a hung system call)
for longer than the limit, the thread sends the release on its own (``release_messages``)
and keeps repeating it while the loop stays stuck; the session ends as soon as it runs again.

One controller per vehicle (the foreign-control watches): the vehicle reports back what it
applies, so a second companion, a GCS joystick or forged messages on the same channels or
setpoints show there as values we never sent.

``ForeignOverrideWatch``: while we override RC channels, the vehicle's RC_CHANNELS report
shows the override it applies; ArduPilot takes the newest RC_CHANNELS_OVERRIDE from any
sender with the GCS system id.

``ForeignTargetWatch``: while we send SET_ATTITUDE_TARGET (``rates``), ArduCopter's
ATTITUDE_TARGET reports the collective thrust its attitude controller was given
(``get_throttle_in``, the SET_ATTITUDE_TARGET thrust as received in GUIDED_NOGPS), and PX4's
in OFFBOARD the body rates it was given (its vehicle_rates_setpoint); a second sender's
setpoint shows there as values none of ours held.
"""
from __future__ import annotations

import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Callable, Iterable, Mapping, Sequence

from sitl_ctl.runtime.ending import EndReason

HEARTBEAT_PERIOD_S = 1.0  # autopilots send HEARTBEAT at 1 Hz
N_RC_REPORTED = 18  # RC_CHANNELS carries chan1_raw .. chan18_raw

Trip = tuple[EndReason, str]  # why a session must end, in words


def vehicle_time_s(msg) -> float | None:
    """The vehicle's clock in a message that carries it (time_boot_ms), in s: the failsafe
    clock in lockstep."""
    t = getattr(msg, "time_boot_ms", None)
    if t is not None:
        return float(t) * 1e-3
    return None


def rc_report_us(msg) -> tuple[int, ...]:
    """RC_CHANNELS as the vehicle applies them, channel 1 first, all 18 raw fields (an unused
    channel reads UINT16_MAX)."""
    return tuple(int(getattr(msg, f"chan{i}_raw")) for i in range(1, N_RC_REPORTED + 1))


def override_values_us(msg) -> list[int]:
    """RC_CHANNELS_OVERRIDE channels 1..18 as we sent them (motors drive RC 9..12)."""
    return [int(getattr(msg, f"chan{i}_raw")) for i in range(1, N_RC_REPORTED + 1)]


@dataclass
class FailsafeLimits:
    stale_s: float = 0.2
    heartbeat_timeout_s: float = 1.0
    max_error_m: float = 5.0
    gps_stale_s: float = 1.0
    stale_limit: dict[str, float] = field(default_factory=dict)  # per stream, where not stale_s
    # A tilt no position law in hover-to-cruise flight asks for: past it the vehicle is being
    # lost (flipping), whatever the position error says yet.
    max_tilt_deg: float = 60.0


class Failsafes:
    """The checks of the control loop, in the order it makes them; each returns a Trip or None."""

    def __init__(self, limits: FailsafeLimits, checked: Sequence[str]) -> None:
        self.limits = limits
        self.checked = tuple(checked)
        self._cos_max_tilt = math.cos(math.radians(limits.max_tilt_deg))  # once, not per tick

    def loop_stalled(self, gap_s: float) -> Trip | None:
        """Our own process stalled (SIGSTOP, swap, a blocking call) between two wakes: what it
        drains now looks fresh, but the commands it left in place meanwhile were stale."""
        if gap_s > self.limits.stale_s:
            return EndReason.STALLED, f"our loop stalled for {gap_s:.3f} s (> {self.limits.stale_s:g} s)"
        return None

    def link(self, heartbeat_age_s: float, age: Callable[[str], float], clock: str = "") -> Trip | None:
        """Heartbeat and streams, before the tick. Lost = nothing for ``heartbeat_timeout_s``
        past the due time of the next 1 Hz beat. ``clock``: where the ages were read (detail)."""
        lim = self.limits
        if heartbeat_age_s > lim.heartbeat_timeout_s + HEARTBEAT_PERIOD_S:
            return EndReason.HEARTBEAT_LOST, f"no vehicle heartbeat for {heartbeat_age_s:.2f} s{clock}"
        stale = [(n, a) for n in self.checked if (a := age(n)) > lim.stale_limit.get(n, lim.stale_s)]
        if stale:
            return EndReason.STALE_STREAM, ", ".join(f"{n} {a:.3f} s old" for n, a in stale)
        return None

    def result(self, horizontal_error_m: float, gps_age_s: float = 0.0, q=None) -> Trip | None:
        """After the tick: the estimate's GPS fix (ecf), the tilt of the estimated attitude
        ``q`` (w, x, y, z: cos tilt = 1 - 2 (x^2 + y^2)) and the tracking error."""
        lim = self.limits
        if gps_age_s > lim.gps_stale_s:
            return EndReason.STALE_STREAM, f"GPS fix in the estimate {gps_age_s:.3f} s old"
        if q is not None:
            cos_tilt = 1.0 - 2.0 * (float(q[1]) ** 2 + float(q[2]) ** 2)
            if not cos_tilt >= self._cos_max_tilt:
                tilt = math.degrees(math.acos(max(-1.0, min(1.0, cos_tilt)))) if math.isfinite(cos_tilt) else math.nan
                return EndReason.TILT, f"tilt {tilt:.1f} deg > {lim.max_tilt_deg:g} deg"
        if horizontal_error_m > lim.max_error_m:
            return EndReason.TRACKING_ERROR, f"horizontal error {horizontal_error_m:.2f} m > {lim.max_error_m:g} m"
        return None


@dataclass(frozen=True)
class RestLimits:
    """``motors`` engages only on a vehicle near rest (``not_at_rest``).

    The two-step law's inertia estimate (4.119) grows as I^_i' = -w_ei u_i / lambda_i with
    u_i ~ -(k_ui + 1/2) w_ei, i.e. by ~(k_ui + 1/2) w_ei^2 / lambda_i >= 0: an engage in
    motion (the reference is anchored at rest where the vehicle is, so e2 = -V and Q_d differs
    from Q) starts with a large omega_e and raises I^, which is the rate loop's gain, in the
    first tenths of a second. On ArduPilot's SITL, whose passthrough adds tens of ms of delay
    to the rate loop, a gain of ~2x nominal is already an oscillation that (4.119) feeds on up
    to the top of its band, and the saturated mixer then climbs (docs/motors-engage.md).
    """

    speed_m_s: float = 0.2  # |V| of the estimate
    rate_rad_s: float = 0.2  # |omega|
    tilt_deg: float = 10.0
    hold_s: float = 1.0  # all three inside their limits this long, without a break
    timeout_s: float = 30.0  # not at rest by then: the session is not engaged


def not_at_rest(v_ned_m_s, omega_rad_s, q, limits: RestLimits) -> str | None:
    """None when the vehicle is inside every limit of ``limits``; else what is not, in words
    (tilt from q = (w, x, y, z): cos tilt = 1 - 2 (x^2 + y^2)). Non-finite values are not rest."""
    speed = math.sqrt(sum(float(x) ** 2 for x in v_ned_m_s))
    rate = math.sqrt(sum(float(x) ** 2 for x in omega_rad_s))
    cos_tilt = 1.0 - 2.0 * (float(q[1]) ** 2 + float(q[2]) ** 2)
    tilt = math.degrees(math.acos(max(-1.0, min(1.0, cos_tilt)))) if math.isfinite(cos_tilt) else math.nan
    why = []
    if not speed <= limits.speed_m_s:
        why.append(f"speed {speed:.2f} m/s > {limits.speed_m_s:g}")
    if not rate <= limits.rate_rad_s:
        why.append(f"body rate {rate:.2f} rad/s > {limits.rate_rad_s:g}")
    if not tilt <= limits.tilt_deg:
        why.append(f"tilt {tilt:.1f} deg > {limits.tilt_deg:g}")
    return ", ".join(why) or None


# ---------------------------------------------------------------------------------------
# The watchdog outside the event loop
# ---------------------------------------------------------------------------------------


def release_messages(target_system: int, target_component: int, output: str, autopilot: str,
                     driven_channels: Sequence[int]) -> list:
    """What the watchdog sends to hand the vehicle back without the event loop: the RC
    release of the channels we drove (rates on ArduPilot: the sticks, 1, 2 and 4), and for
    ``rates`` the mode the session's own release would ask for -- ALT_HOLD on ArduCopter,
    LOITER on PX4 -- as one fire-and-forget MAV_CMD_DO_SET_MODE."""
    from sitl_ctl.link.ardupilot import COPTER_MODE_NUMBERS
    from sitl_ctl.link.connection import mavlink
    from sitl_ctl.link.encode import rc_release

    out = []
    if autopilot != "px4":
        out.append(rc_release(target_system, target_component, tuple(driven_channels) or (1, 2, 4)))
    if output == "rates":
        if autopilot == "px4":
            from sitl_ctl.link.px4 import LOITER_MODE, split_mode

            main, sub = split_mode(LOITER_MODE)
        else:
            main, sub = COPTER_MODE_NUMBERS["ALT_HOLD"], 0
        out.append(mavlink.MAVLink_command_long_message(
            target_system, target_component, mavlink.MAV_CMD_DO_SET_MODE, 0,
            mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub, 0, 0, 0, 0))
    return out


class LoopWatchdog:
    """Release control from a daemon thread when the event loop stops running.

    ``start(loop)`` schedules a pet on ``loop`` every ``period_s`` (``call_later``) and starts
    the thread, which checks every ``period_s`` how long ago the loop last ran. Past
    ``limit_s`` it calls ``release()`` (which sends; it must not wait for the loop) and repeats
    it every ``repeat_s`` while the loop stays stuck. It fires only once ``arm()`` has been
    called (the session arms it when its first command has gone out: before that nothing of
    ours is on the vehicle to release, and a first tick that loads its kernels may be slow).
    ``fired`` says it happened, ``stuck_s`` for how long the loop was stuck when it did.
    ``stop()`` ends both."""

    def __init__(self, limit_s: float, release: Callable[[], None], period_s: float | None = None,
                 repeat_s: float = 0.1, clock: Callable[[], float] = time.monotonic) -> None:
        self.limit_s = float(limit_s)
        self.period_s = float(period_s) if period_s is not None else min(0.05, self.limit_s / 4.0)
        self.repeat_s = float(repeat_s)
        self._release = release
        self._clock = clock
        self._last_pet = clock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._handle = None
        self._loop = None
        self.armed = False
        self.fired = False
        self.stuck_s = math.nan
        self.releases = 0
        self.errors: list[str] = []

    def _pet(self) -> None:
        self._last_pet = self._clock()
        if not self._stop.is_set():
            self._handle = self._loop.call_later(self.period_s, self._pet)

    def start(self, loop) -> "LoopWatchdog":
        self._loop = loop
        self._last_pet = self._clock()
        self._handle = loop.call_later(self.period_s, self._pet)
        self._thread = threading.Thread(target=self._run, name="sitl-ctl-watchdog", daemon=True)
        self._thread.start()
        return self

    def arm(self) -> None:
        self._last_pet = self._clock()
        self.armed = True

    def _run(self) -> None:
        next_release = -math.inf
        while not self._stop.wait(self.period_s):
            now = self._clock()
            stuck = now - self._last_pet
            if not self.armed or stuck <= self.limit_s or now < next_release:
                continue
            if not self.fired:
                self.fired = True
                self.stuck_s = stuck
            next_release = now + self.repeat_s
            try:
                self._release()
                self.releases += 1
            except Exception as exc:  # a dead link: nothing more this thread can do
                self.errors.append(f"{type(exc).__name__}: {exc}")

    def stop(self) -> None:
        self._stop.set()
        if self._handle is not None:
            self._handle.cancel()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(1.0)


# ---------------------------------------------------------------------------------------
# One controller per vehicle
# ---------------------------------------------------------------------------------------

# A channel value in an override: 800..2200 us drives it; 0 / 65535 (and 65534 on 9-18)
# release or ignore it.
_DRIVEN = range(800, 2201)


class ForeignOverrideWatch:
    """Watch the channels we override for values we did not send.

    Armed once the vehicle has shown one of our values on every watched channel (the first
    reports after engage still carry the pilot's sticks), or after ``grace_reports`` reports
    in any case (a sender already there before us may never let ours show); then ``strikes`` of the last
    ``reports`` RC_CHANNELS reports with a value that none of our last ``window`` commands
    held (within ``tol_us``) on some channel mean another party is driving it. A window, not
    a run: two senders on one channel take turns in the reports, and a single odd report
    (one that overtook our newest command) is forgiven. A sender the reports rarely catch
    (against the embedded vehicle a 200 Hz sender showed in only 1 report of 4-5 in some
    runs) can stay below the strikes while it still moves the vehicle; the tracking-error
    bound ends that session instead."""

    def __init__(self, channels: Iterable[int] | None = None, window: int = 25, strikes: int = 3,
                 reports: int = 5, grace_reports: int = 10, tol_us: int = 1) -> None:
        """``channels``: which to watch; None = those our first command drives."""
        self.channels = None if channels is None else tuple(int(c) for c in channels)
        self.tol_us = int(tol_us)
        self.strikes = int(strikes)
        self._sent: deque[tuple[int, ...]] = deque(maxlen=int(window))
        self._armed = False
        self._grace = int(grace_reports)
        self._recent: deque[bool] = deque(maxlen=int(reports))  # True: a report with a foreign value
        self._before: tuple[int, ...] = ()  # the newest report before our first command

    def sent(self, chans_us: Sequence[int]) -> None:
        """Our RC_CHANNELS_OVERRIDE values, channel 1 first."""
        values = tuple(int(v) for v in chans_us)
        if self.channels is None:
            self.channels = tuple(i + 1 for i, v in enumerate(values) if v in _DRIVEN)
        self._sent.append(values)

    def _ours(self, ch: int, value: int) -> bool:
        return any(len(s) >= ch and s[ch - 1] in _DRIVEN and abs(s[ch - 1] - value) <= self.tol_us
                   for s in self._sent)

    def sent_message(self, msg) -> None:
        """Every command we send; RC_CHANNELS_OVERRIDE is watched."""
        if msg.get_type() == "RC_CHANNELS_OVERRIDE":
            self.sent(override_values_us(msg))

    def seen_message(self, msg) -> str | None:
        """Every message from the vehicle; RC_CHANNELS is checked."""
        return self.seen(rc_report_us(msg)) if msg.get_type() == "RC_CHANNELS" else None

    def seen(self, rc_us: Sequence[int]) -> str | None:
        """One RC_CHANNELS report (channel 1 first); the reason to release, or None."""
        if not self._sent:
            self._before = tuple(rc_us)
            return None
        foreign = [(ch, rc_us[ch - 1]) for ch in self.channels
                   if len(rc_us) >= ch and not self._ours(ch, rc_us[ch - 1])]
        if not self._armed:
            self._grace -= 1
            self._armed = not foreign or self._grace <= 0
            return None
        self._recent.append(bool(foreign))
        if not foreign or sum(self._recent) < self.strikes:
            return None
        ch, v = foreign[0]
        mine = sorted({s[ch - 1] for s in self._sent if len(s) >= ch and s[ch - 1] in _DRIVEN})
        why = (f"another party overrides RC{ch}: the vehicle applies {v} us, our last commands held "
               f"{mine[0]}-{mine[-1]} us (a second controller, a GCS joystick or forged messages)")
        if len(self._before) >= ch and self._before[ch - 1] == v:
            # the value from before our override: a release (0 on channels 1-8) gives it back,
            # as MAVProxy's rc module sends on every channel it was not given, at 10 Hz
            why += (f"; RC{ch} read {v} us before our first command too: if that is the radio's, another GCS "
                    "releases the channel (MAVProxy's 'rc' sends 0, release, on every channel it was not "
                    "given: 'rc all -1' there first)")
        return why


class ForeignTargetWatch:
    """Watch what the vehicle reports in ATTITUDE_TARGET for setpoints we did not send.

    ``fields``: the ATTITUDE_TARGET fields that echo what SET_ATTITUDE_TARGET gave the vehicle
    -- ArduCopter's collective thrust (``THRUST``), PX4's body rates in OFFBOARD (``BODY_RATES``).
    The same rules as ``ForeignOverrideWatch``, on those values: armed once a report shows
    one of our setpoints (or after ``grace_reports`` reports: a sender already there before
    us); then ``strikes`` of the last ``reports`` reports with values none of our last
    ``window`` SET_ATTITUDE_TARGETs held (each field within ``tol``: the float32 on the wire)
    mean another party is sending setpoints. Our messages that ask the vehicle to ignore a
    watched field are not ours to compare (the vehicle then flies its own)."""

    THRUST = ("thrust",)
    BODY_RATES = ("body_roll_rate", "body_pitch_rate", "body_yaw_rate")

    def __init__(self, fields: Sequence[str] = THRUST, window: int = 25, strikes: int = 3, reports: int = 5,
                 grace_reports: int = 10, tol: float = 1e-4) -> None:
        self.fields = tuple(fields)
        self._ignore_mask = sum(_IGNORE_BIT[f] for f in self.fields)
        self.tol = float(tol)
        self.strikes = int(strikes)
        self._sent: deque[tuple[float, ...]] = deque(maxlen=int(window))
        self._armed = False
        self._grace = int(grace_reports)
        self._recent: deque[bool] = deque(maxlen=int(reports))

    def _values(self, msg) -> tuple[float, ...]:
        return tuple(float(getattr(msg, f)) for f in self.fields)

    def sent_message(self, msg) -> None:
        if msg.get_type() == "SET_ATTITUDE_TARGET" and not msg.type_mask & self._ignore_mask:
            self._sent.append(self._values(msg))

    def _ours(self, values: tuple[float, ...]) -> bool:
        tol = self.tol
        return any(all(abs(a - b) <= tol for a, b in zip(s, values)) for s in self._sent)

    def seen_message(self, msg) -> str | None:
        if msg.get_type() != "ATTITUDE_TARGET" or not self._sent:
            return None
        values = self._values(msg)
        foreign = not (all(math.isfinite(v) for v in values) and self._ours(values))
        if not self._armed:
            self._grace -= 1
            self._armed = not foreign or self._grace <= 0
            return None
        self._recent.append(foreign)
        if not foreign or sum(self._recent) < self.strikes:
            return None
        if self.fields == self.THRUST:
            s = [v[0] for v in self._sent]
            return (f"another party sends attitude targets: the vehicle flies thrust {values[0]:.4f}, our last "
                    f"commands held {min(s):.4f}-{max(s):.4f} (a second controller or forged messages)")
        last = self._sent[-1]
        return ("another party sends attitude targets: the vehicle flies body rates ("
                + ", ".join(f"{v:.3f}" for v in values) + ") rad/s, our last command held ("
                + ", ".join(f"{v:.3f}" for v in last) + ") (a second controller or forged messages)")


# ATTITUDE_TARGET_TYPEMASK bits (common.xml): the field a SET_ATTITUDE_TARGET asks to be ignored
_IGNORE_BIT = {"body_roll_rate": 1, "body_pitch_rate": 2, "body_yaw_rate": 4, "thrust": 64}


def same_identity(msg, system_id: int, component_id: int) -> str | None:
    """A HEARTBEAT from another process with our own system and component id: two
    controllers with one identity on the vehicle's network (seen through a router or a
    shared radio). None for anything else."""
    if msg.get_type() == "HEARTBEAT" and msg.get_srcSystem() == system_id and msg.get_srcComponent() == component_id:
        return (f"another party sends HEARTBEAT as system {system_id} component {component_id}, our own identity "
                "(a second controller on the same vehicle)")
    return None


def foreign_control_watch(output: str, autopilot: str):
    """The watch for a second party on what ``output`` sends, or None where the vehicle
    reports nothing to compare.

    ``angles`` and ``motors`` (ArduPilot) override RC channels -- the sticks, or RC 9..12
    that outputs 1..4 pass through -- and RC_CHANNELS reports the override applied.
    ``rates``: ArduCopter's ATTITUDE_TARGET carries the thrust it was given; PX4's, in
    OFFBOARD, carries the body rates of the newest SET_ATTITUDE_TARGET from any sender (its
    vehicle_rates_setpoint; its thrust there is a stale attitude setpoint's, not ours)."""
    if output in ("angles", "motors") and autopilot == "ardupilot":
        return ForeignOverrideWatch()
    if output == "rates":
        return ForeignTargetWatch(ForeignTargetWatch.THRUST if autopilot == "ardupilot"
                                  else ForeignTargetWatch.BODY_RATES)
    return None
