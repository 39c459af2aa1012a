"""The fixed-rate scheduler: absolute deadlines, overrun accounting, lockstep, statistics.

Timing assertions are structural (the deadline grid, counts) or loose enough for a loaded
2-core machine; the numbers themselves are benchmarks (``bench_loop``), not tests.
"""
from __future__ import annotations

import asyncio
import math
import time

import numpy as np
import pytest

from sitl_ctl.runtime.loop import (LockstepTicker, LoopStats, WallClockTicker, check_rate, run_fixed_rate,
                                   timerfd_available)


@pytest.mark.parametrize("use_timerfd", [True, False] if timerfd_available() else [False])
def test_deadlines_are_an_absolute_grid(use_timerfd):
    t = WallClockTicker(200.0, use_timerfd=use_timerfd)
    t_end = time.monotonic() + 0.3
    stats = asyncio.run(run_fixed_rate(t, lambda w: 0.0, lambda: time.monotonic() > t_end))
    d = np.asarray(stats.deadline_s)
    k = np.round((d - d[0]) / 0.005)
    # every deadline is t0 + k P exactly (no accumulation of wake errors)
    np.testing.assert_allclose(d, d[0] + k * 0.005, rtol=0, atol=1e-9)
    assert np.all(np.asarray(stats.wake_s) >= d)  # never early
    # how many ticks fit and how late they wake depend on the machine's load: the bench
    # measures rate and jitter; here only that the grid exists and never runs ahead
    assert 3 <= len(stats) <= 62 and np.all(np.diff(k) >= 1)


class _SteppedClock:
    """A monotonic clock that moves 0.1 ms per reading and jumps when told: the scheduler's
    overrun arithmetic, whatever the machine's load (real sleeps only shorten the spin)."""

    def __init__(self):
        self.now = 1000.0

    def __call__(self) -> float:
        self.now += 1e-4
        return self.now


def test_overruns_are_counted_and_skipped_not_bunched():
    clock = _SteppedClock()
    t = WallClockTicker(200.0, use_timerfd=False, clock=clock)
    n = [0]

    def tick(w):
        n[0] += 1
        if n[0] == 5:
            clock.now += 0.0175  # a 3.5-period tick: deadlines 6, 7, 8 are missed
        return 0.0

    stats = asyncio.run(run_fixed_rate(t, tick, lambda: n[0] >= 12))
    assert stats.overruns == 3
    d = np.asarray(stats.deadline_s)
    gaps = np.round(np.diff(d) / 0.005).astype(int)
    assert gaps[4] == stats.overruns + 1 and set(gaps[:4]) == {1} and set(gaps[5:]) == {1}  # one jump on the grid


def test_lockstep_ticks_on_data_and_times_out():
    async def main():
        t = LockstepTicker(100.0, timeout_s=0.05)
        t.notify()  # data already in: no wait
        w0 = time.monotonic()
        await t.wait()
        assert not t.timed_out and time.monotonic() - w0 < 0.04
        t.done(0.0)
        asyncio.get_running_loop().call_later(0.01, t.notify)
        await t.wait()
        assert not t.timed_out
        t.done(0.001)
        await t.wait()  # nobody notifies
        assert t.timed_out
        t.done()
        return t.stats

    stats = asyncio.run(main())
    assert len(stats) == 3 and stats.summary()["latency_p99_ms"] == pytest.approx(0.99, abs=0.02)


def test_stats_summary():
    s = LoopStats(100.0)
    for k in range(101):
        s.record(k * 0.01, k * 0.01 + (0.002 if k in (30, 60) else 0.0001), k * 0.01 + 0.0005, 0.0003)
    out = s.summary()
    assert out["rate_hz_achieved"] == pytest.approx(100.0, rel=1e-3)
    assert out["jitter_p50_ms"] == pytest.approx(0.1)
    assert 0.1 < out["jitter_p99_ms"] <= 2.0 and out["overruns"] == 0
    assert out["latency_p99_ms"] == pytest.approx(0.3)
    assert LoopStats(50.0).summary()["rate_hz_achieved"] is None  # no ticks: no made-up numbers


@pytest.mark.parametrize("bad", [0.0, -5.0, 400.5, math.nan, math.inf])
def test_rate_is_checked(bad):
    with pytest.raises(ValueError):
        check_rate(bad)
    with pytest.raises(ValueError):
        WallClockTicker(bad)


def test_pipeline_is_a_pure_function_of_its_inputs():
    """Same messages in the same order + same tick times -> the same commands, byte for byte."""
    import os

    os.environ["MAVLINK20"] = "1"
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    from sitl_ctl.runtime.pipeline import Pipeline, PipelineConfig

    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)

    def rx(m):
        return mavlink.MAVLink(None).decode(bytearray(m.pack(mav)))

    rng = np.random.default_rng(3)
    msgs = []
    for k in range(60):
        tb = 10 * k
        msgs.append(rx(mavlink.MAVLink_local_position_ned_message(tb, *rng.normal(0, 0.2, 3), *rng.normal(0, 0.1, 3))))
        q = np.array([1.0, *rng.normal(0, 0.02, 3)])
        q /= np.linalg.norm(q)
        msgs.append(rx(mavlink.MAVLink_attitude_quaternion_message(tb, *q, *rng.normal(0, 0.05, 3), [0, 0, 0, 0])))

    def run():
        pipe = Pipeline(PipelineConfig(controller="two-step", vehicle_params={"ANGLE_MAX": 3000.0}))
        out = []
        for i in range(0, len(msgs), 2):
            pipe.on_message(0.0, msgs[i])
            pipe.on_message(0.0, msgs[i + 1])
            out.append(pipe.tick(1000.0 + i * 0.005).messages[0].pack(mavlink.MAVLink(None, 255, 191)))
        return out

    a, b = run(), run()
    assert a == b and len(a) == 60


def test_frozen_heap_freezes_what_is_alive_and_unfreezes_after():
    """Inside the block what was alive at its start is out of the collector's reach (and a
    collection still frees the block's own cycles); after it, nothing stays frozen."""
    import gc
    import weakref

    from sitl_ctl.runtime.loop import frozen_heap

    class Node:
        pass

    assert gc.get_freeze_count() == 0
    with frozen_heap():
        assert gc.get_freeze_count() > 1000  # the imports, at least
        a = Node()
        a.self = a  # a cycle made inside the block, then dropped
        ref = weakref.ref(a)
        del a
        gc.collect()
        assert ref() is None
    assert gc.get_freeze_count() == 0
