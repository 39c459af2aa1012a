"""The fixed-rate control loop: absolute monotonic deadlines, overruns, jitter, latency.

Two tickers drive the same loop body:

* ``WallClockTicker`` (real time, the default against SITL or a Pixhawk): deadlines
  ``d_k = t0 + k / rate`` on ``time.monotonic()`` (CLOCK_MONOTONIC), computed from ``t0``
  each time, never by adding periods to the last wake, so the schedule cannot drift. On
  Linux it waits on a ``timerfd`` armed at the absolute deadline and watched by the asyncio
  loop's selector (``add_reader``): the kernel wakes the process at the deadline to within
  scheduling latency, where ``asyncio.sleep`` would round every wait up to the epoll
  millisecond. Elsewhere it sleeps to 1 ms before the deadline and yields until it passes.
  A tick that ends after the next deadline is an overrun: the missed deadlines are counted
  and skipped (never run late in a burst). Jitter is wake time minus deadline.
* ``LockstepTicker`` (the embedded vehicle with ``--lockstep``): the vehicle advances one
  control period each time it hears from us and then sends the period's streams; a tick is
  due when that batch has arrived (the caller calls ``notify()``), so simulated time, not
  the wall clock, sets the pace, and a loaded machine changes nothing but the wall time.

Per tick the loop records: deadline, wake, end, and the input-to-command latency (the
command's send time minus the receipt time of the newest input it used, both on the link's
clock) -- ``LoopStats.summary()`` gives achieved rate, jitter p50/p99, overruns, latency p99.

Determinism rule (what ``sitl-ctl replay`` relies on)
-----------------------------------------------------
The tick's result is a pure function of the messages received before it, in order, and of
its tick time -- nothing else. Concretely (see ``sitl_ctl.runtime.pipeline.Pipeline``):

1. Every received message goes to ``Pipeline.on_message(t_rx_s, msg)`` in arrival order.
   ``t_rx_s`` is not used by the math: records carry the vehicle's own time from the
   message's time field, and the estimate and each input's age are evaluated at the newest
   vehicle time seen. Only ``CONSUMED_TYPES`` are used; the rest is ignored.
2. Every control tick calls ``Pipeline.tick(t_s)`` and sends exactly one command message
   (``pipeline.is_command`` picks them out of a tlog). In real time ``t_s = t_us / 1e6``
   with ``t_us`` the wall-clock microsecond of the tick (the monotonic wake time plus one
   offset fixed at session start, so no NTP step inside a session), and the command is
   written into the tlog stamped with exactly ``t_us`` (``Link.send(msg, t_wall_s)``); the
   replay reads the stamp and computes with ``stamp / 1e6``, the same float.
3. In lockstep the pipeline's clock is the vehicle's: tick k runs at t0_v + k / rate, with
   t0_v the newest vehicle time before the first tick; ``t_s`` is then not used at all.
4. No ``time.time()``/``time.monotonic()`` inside the pipeline; no random numbers without a
   seeded generator; no dependence on how messages were batched into reads. The first tick
   is the engage (the reference is anchored there), so a replay needs no other marker.
The pipeline configuration (controller, gains, output, rate, time base, the vehicle's
parameters read at preflight) is written beside the tlog (``session.json``) and into the
controller log's meta; ``Pipeline.from_config`` rebuilds it and ``sitl_ctl.replay.engine``
reruns it.
Tested byte for byte on a lockstep flight (tests/test_fly.py) and, by the replay's own
tests, on wall-clock flights.
"""
from __future__ import annotations

import ctypes
import gc
import math
import os
import struct
import sys
import time
from array import array
from dataclasses import dataclass, field
from typing import Awaitable, Callable

import numpy as np

MAX_RATE_HZ = 400.0
DEFAULT_RATE_HZ = 100.0


def check_rate(rate_hz: float) -> float:
    """A loop rate must be finite, positive and at most 400 Hz (ArduCopter's SCHED_LOOP_RATE)."""
    rate_hz = float(rate_hz)
    if not (math.isfinite(rate_hz) and 0.0 < rate_hz <= MAX_RATE_HZ):
        raise ValueError(f"loop rate must be in (0, {MAX_RATE_HZ:g}] Hz, got {rate_hz:g}")
    return rate_hz


# ---------------------------------------------------------------------------------------
# Statistics
# ---------------------------------------------------------------------------------------


@dataclass
class LoopStats:
    """Per-tick timing; all times on the monotonic clock (s). Kept as packed doubles (8 bytes a
    value, not a list's 32): a long flight's four series stay ~12 MB per hour at 100 Hz."""

    rate_hz_target: float
    deadline_s: array = field(default_factory=lambda: array("d"))
    wake_s: array = field(default_factory=lambda: array("d"))
    end_s: array = field(default_factory=lambda: array("d"))
    latency_s: array = field(default_factory=lambda: array("d"))  # NaN where the tick used no input
    overruns: int = 0

    def record(self, deadline_s: float, wake_s: float, end_s: float, latency_s: float = math.nan) -> None:
        self.deadline_s.append(deadline_s)
        self.wake_s.append(wake_s)
        self.end_s.append(end_s)
        self.latency_s.append(latency_s)

    def __len__(self) -> int:
        return len(self.wake_s)

    def summary(self) -> dict[str, float | int | None]:
        """rate_hz_target, rate_hz_achieved, jitter_p50_ms, jitter_p99_ms, overruns, latency_p99_ms."""
        n = len(self.wake_s)
        wake = np.asarray(self.wake_s)
        jitter = wake - np.asarray(self.deadline_s)
        lat = np.asarray(self.latency_s)
        lat = lat[np.isfinite(lat)]
        compute = np.asarray(self.end_s) - wake
        span = float(wake[-1] - wake[0]) if n > 1 else 0.0

        def ms(x: float) -> float:
            return round(1e3 * float(x), 4)

        return {
            "rate_hz_target": self.rate_hz_target,
            "rate_hz_achieved": round((n - 1) / span, 3) if span > 0 else None,
            "jitter_p50_ms": ms(np.percentile(jitter, 50)) if n else None,
            "jitter_p99_ms": ms(np.percentile(jitter, 99)) if n else None,
            "overruns": int(self.overruns),
            "latency_p99_ms": ms(np.percentile(lat, 99)) if len(lat) else None,
            "compute_p99_ms": ms(np.percentile(compute, 99)) if n else None,  # wake -> tick done
            "ticks": n,
        }


# ---------------------------------------------------------------------------------------
# timerfd (Linux): an absolute CLOCK_MONOTONIC deadline as a readable file descriptor
# ---------------------------------------------------------------------------------------


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


class _Itimerspec(ctypes.Structure):
    _fields_ = [("it_interval", _Timespec), ("it_value", _Timespec)]


_CLOCK_MONOTONIC = 1
_TFD_NONBLOCK = os.O_NONBLOCK
_TFD_CLOEXEC = 0o2000000
_TFD_TIMER_ABSTIME = 1


class _TimerFd:
    """One-shot absolute timer on CLOCK_MONOTONIC (the clock behind time.monotonic())."""

    def __init__(self) -> None:
        self._libc = ctypes.CDLL(None, use_errno=True)
        fd = self._libc.timerfd_create(_CLOCK_MONOTONIC, _TFD_NONBLOCK | _TFD_CLOEXEC)
        if fd < 0:
            raise OSError(ctypes.get_errno(), "timerfd_create failed")
        self.fd = fd

    def arm(self, deadline_s: float) -> None:
        sec = int(deadline_s)
        nsec = int(round((deadline_s - sec) * 1e9))
        if nsec >= 1_000_000_000:
            sec, nsec = sec + 1, nsec - 1_000_000_000
        spec = _Itimerspec(_Timespec(0, 0), _Timespec(sec, max(nsec, 1) if sec == 0 else nsec))
        if self._libc.timerfd_settime(self.fd, _TFD_TIMER_ABSTIME, ctypes.byref(spec), None) != 0:
            raise OSError(ctypes.get_errno(), "timerfd_settime failed")

    def drain(self) -> int:
        try:
            return struct.unpack("Q", os.read(self.fd, 8))[0]
        except BlockingIOError:
            return 0

    def close(self) -> None:
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1


def timerfd_available() -> bool:
    if not sys.platform.startswith("linux"):
        return False
    try:
        _TimerFd().close()
        return True
    except (OSError, AttributeError):
        return False


# ---------------------------------------------------------------------------------------
# Tickers
# ---------------------------------------------------------------------------------------


class WallClockTicker:
    """Fixed-rate deadlines on the monotonic clock (see the module docstring)."""

    lockstep = False

    def __init__(self, rate_hz: float = DEFAULT_RATE_HZ, *, use_timerfd: bool | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.rate_hz = check_rate(rate_hz)
        self.period_s = 1.0 / self.rate_hz
        self.clock = clock
        self.stats = LoopStats(self.rate_hz)
        self._use_timerfd = timerfd_available() if use_timerfd is None else use_timerfd
        self._timer: _TimerFd | None = None
        self._t0: float | None = None
        self._k = 0
        self.deadline_s = math.nan
        self.wake_s = math.nan

    def start(self, t0_s: float | None = None) -> None:
        if self._use_timerfd and self._timer is None:
            self._timer = _TimerFd()  # before t0: loading libc costs more than a period
        self._t0 = (self.clock() if t0_s is None else t0_s) + self.period_s
        self._k = 0

    def _deadline(self, k: int) -> float:
        return self._t0 + k * self.period_s  # absolute: no accumulated drift

    async def wait(self) -> float:
        """Wait for the next deadline; returns the wake time (monotonic s)."""
        if self._t0 is None:
            self.start()
        deadline = self._deadline(self._k)
        if self._use_timerfd:
            await self._wait_timerfd(deadline)
        else:
            await self._wait_sleep(deadline)
        self.deadline_s = deadline
        self.wake_s = self.clock()
        return self.wake_s

    async def _wait_timerfd(self, deadline: float) -> None:
        if self._timer is None:
            self._timer = _TimerFd()
        if self.clock() >= deadline:
            return
        import asyncio  # in the async code only: a replay imports this module for check_rate

        loop = asyncio.get_running_loop()
        fut = loop.create_future()
        fd = self._timer.fd

        def ready() -> None:
            self._timer.drain()
            if not fut.done():
                fut.set_result(None)

        self._timer.arm(deadline)
        loop.add_reader(fd, ready)
        try:
            await fut
        finally:
            loop.remove_reader(fd)

    async def _wait_sleep(self, deadline: float) -> None:
        # Portable fallback: coarse sleep, then yield to the loop until the deadline passes.
        import asyncio

        coarse = deadline - self.clock() - 1.5e-3
        if coarse > 0:
            await asyncio.sleep(coarse)
        while self.clock() < deadline:
            await asyncio.sleep(0)

    def done(self, latency_s: float = math.nan) -> None:
        """Close the tick begun by ``wait``: record it and pick the next deadline."""
        end = self.clock()
        self.stats.record(self.deadline_s, self.wake_s, end, latency_s)
        k_next = self._k + 1
        if end > self._deadline(k_next):
            # Overrun: skip every deadline already past, count them.
            k_due = int(math.floor((end - self._t0) / self.period_s)) + 1
            self.stats.overruns += k_due - k_next
            k_next = k_due
        self._k = k_next

    def close(self) -> None:
        if self._timer is not None:
            self._timer.close()
            self._timer = None


class LockstepTicker:
    """A tick is due when the vehicle's batch for the next period has arrived (``notify``).

    ``timeout_s`` bounds the wait on the wall clock; on timeout ``wait`` returns anyway
    and ``timed_out`` is set, so the session can treat a silent vehicle as link loss.
    """

    lockstep = True

    def __init__(self, rate_hz: float = DEFAULT_RATE_HZ, *, timeout_s: float = 1.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.rate_hz = check_rate(rate_hz)
        self.period_s = 1.0 / self.rate_hz
        self.timeout_s = timeout_s
        self.clock = clock
        self.stats = LoopStats(self.rate_hz)
        self._event: asyncio.Event | None = None
        self._pending = False
        self.timed_out = False
        self.deadline_s = math.nan
        self.wake_s = math.nan
        self._notified_at = math.nan

    def start(self, t0_s: float | None = None) -> None:
        pass

    def notify(self) -> None:
        """The batch for the next step is complete (called from the link reader)."""
        if not self._pending:
            self._notified_at = self.clock()
        self._pending = True
        if self._event is not None:
            self._event.set()

    async def wait(self) -> float:
        import asyncio

        if self._event is None:
            self._event = asyncio.Event()
        self.timed_out = False
        if not self._pending:
            self._event.clear()
            try:
                await asyncio.wait_for(self._event.wait(), self.timeout_s)
            except asyncio.TimeoutError:
                self.timed_out = True
        self._pending = False
        self.wake_s = self.clock()
        # "Deadline" in lockstep = when the data that makes the tick due arrived.
        self.deadline_s = self.wake_s if self.timed_out else min(self._notified_at, self.wake_s)
        return self.wake_s

    def mark_ready(self) -> None:
        """The data for the next tick is already in: the tick is due (and starts) now."""
        self._pending = False
        self.timed_out = False
        self.wake_s = self.deadline_s = self.clock()

    def done(self, latency_s: float = math.nan) -> None:
        self.stats.record(self.deadline_s, self.wake_s, self.clock(), latency_s)

    def close(self) -> None:
        pass


Ticker = WallClockTicker | LockstepTicker


class realtime_priority:
    """``with realtime_priority(True):`` runs the block under SCHED_FIFO (Linux, needs the
    right: root or CAP_SYS_NICE / an rtprio limit), restoring the old policy after.

    On a loaded machine the scheduler's time slices, not the loop, set the jitter; FIFO
    priority lets the loop's wake-ups preempt ordinary processes. The loop sleeps between
    ticks, so it cannot starve the machine. Without the right it says so and goes on.
    """

    def __init__(self, enabled: bool, priority: int = 20) -> None:
        self.enabled = enabled
        self.priority = priority
        self.active = False
        self.error = ""
        self._old = None

    def __enter__(self) -> "realtime_priority":
        if self.enabled:
            try:
                self._old = (os.sched_getscheduler(0), os.sched_getparam(0))
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.priority))
                self.active = True
            except (OSError, AttributeError) as exc:
                self.error = f"SCHED_FIFO not available ({exc}); running at normal priority"
        return self

    def __exit__(self, *exc) -> None:
        if self.active and self._old is not None:
            try:
                os.sched_setscheduler(0, self._old[0], self._old[1])
            except OSError:
                pass


class frozen_heap:
    """``with frozen_heap():`` runs the block with everything alive at its start (the imports,
    numba's compiled kernels, the link's and the log's buffers: a few hundred thousand
    objects) frozen out of the garbage collector (``gc.freeze``); unfrozen after.

    The collector's older generations are otherwise walked whole from time to time: with
    numba loaded a full collection takes tens of milliseconds, the middle one a few, both
    longer than a control period at 400 Hz. Frozen, a collection walks only what the flight
    has allocated since, and the loop's own garbage (one tick's records) is freed by
    reference counting as it goes. No collection is made first: it would stop the process
    (and a vehicle simulated in one of its threads) for as long, and what garbage is frozen
    with the rest is collected after the block.
    """

    def __enter__(self) -> "frozen_heap":
        gc.freeze()
        return self

    def __exit__(self, *exc) -> None:
        gc.unfreeze()


async def run_fixed_rate(ticker: Ticker, tick: Callable[[float], float | Awaitable[float]],
                         should_stop: Callable[[], bool]) -> LoopStats:
    """Call ``tick(wake_s) -> latency_s`` on every tick until ``should_stop()``."""
    import asyncio

    ticker.start()
    try:
        while not should_stop():
            wake = await ticker.wait()
            result = tick(wake)
            if asyncio.iscoroutine(result):
                result = await result
            ticker.done(math.nan if result is None else float(result))
    finally:
        ticker.close()
    return ticker.stats
