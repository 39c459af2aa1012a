"""The steady tick in one compiled call (``runtime.compiled_tick``) against the tick taken
step by step: the same command bytes, the same log rows, the same controller state, tick
for tick, for both adaptive backstepping laws and every tabled trajectory."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from helpers import assert_same_row

from sitl_ctl._jit import JIT_ENABLED
from sitl_ctl.link.connection import mavlink
from sitl_ctl.runtime.pipeline import Pipeline, PipelineConfig, TickError

SITL_LOG = Path(__file__).parent / "data" / "arducopter_sitl_flight.tlog"


def _stepwise(cfg: PipelineConfig) -> Pipeline:
    """A pipeline that never binds the compiled tick: every tick step by step."""
    p = Pipeline(cfg)
    p._bind_compiled = lambda: None
    return p


def _fly_both(msgs, cfg: PipelineConfig, rate_hz: float = 100.0, max_ticks: int = 600, mutate=None):
    fast, slow = Pipeline(cfg), _stepwise(cfg)
    mav_a = mavlink.MAVLink(None, srcSystem=255, srcComponent=191)
    mav_b = mavlink.MAVLink(None, srcSystem=255, srcComponent=191)
    t_next, n, errors = None, 0, 0
    for t, m in msgs:
        if t_next is None:
            t_next = t + 0.2
        while t >= t_next and n < max_ticks:
            if fast.ready:
                try:
                    a = fast.tick(t_next)
                except TickError as exc:
                    with pytest.raises(TickError, match=str(exc)[:20]):
                        slow.tick(t_next)
                    errors += 1
                else:
                    b = slow.tick(t_next)
                    assert bytes(a.command.pack(mav_a)) == bytes(b.command.pack(mav_b))
                    assert_same_row(a.row, b.row)
                    assert a.horizontal_error_m == b.horizontal_error_m
                    assert np.array_equal(fast.controller.theta, slow.controller.theta)
                    n += 1
            t_next += 1.0 / rate_hz
        if mutate is not None:
            m = mutate(m)
        fast.on_message(t, m)
        slow.on_message(t, m)
    return fast, slow, n, errors


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    from sitl_ctl.replay.engine import synthetic_tlog
    from sitl_ctl.replay.tlog import TlogReader

    path = tmp_path_factory.mktemp("tick") / "s.tlog"
    synthetic_tlog(path, 8.0)
    return list(TlogReader(path))


@pytest.mark.skipif(not JIT_ENABLED, reason="the compiled tick is bound only with the compiler on")
@pytest.mark.parametrize("controller", ["two-step", "four-step"])
@pytest.mark.parametrize("trajectory", ["hover", "circle", "figure8", "step"])
def test_compiled_tick_is_the_stepwise_tick_bit_for_bit(synthetic, controller, trajectory):
    cfg = PipelineConfig(controller=controller, trajectory=trajectory)
    fast, slow, n, errors = _fly_both(synthetic, cfg)
    assert fast._compiled is not None and slow._compiled is None  # the two ways were both taken
    assert n >= 500 and errors == 0


@pytest.mark.skipif(not JIT_ENABLED, reason="the compiled tick is bound only with the compiler on")
@pytest.mark.parametrize("kw", [{"estimator": "ecf", "mag_year": 2024.0}, {"yaw_mode": "thesis"},
                                {"gains": "4step-sampled", "controller": "four-step", "max_tilt_deg": 10.0}])
def test_compiled_tick_with_the_ecf_and_other_options(synthetic, kw):
    """Whatever the estimator (the thesis's ECF on the IMU and GPS), the yaw mode and the
    tilt limit: the same bytes and rows as step by step."""
    cfg = PipelineConfig(**{"controller": "two-step", "trajectory": "circle", **kw})
    fast, slow, n, errors = _fly_both(synthetic, cfg)
    assert fast._compiled is not None and n >= 500 and errors == 0


@pytest.mark.skipif(not JIT_ENABLED, reason="the compiled tick is bound only with the compiler on")
def test_compiled_tick_on_the_real_arducopter_log():
    from sitl_ctl.replay.tlog import TlogReader

    msgs = list(TlogReader(SITL_LOG.read_bytes(), types=sorted(["ATTITUDE_QUATERNION", "LOCAL_POSITION_NED",
                                                                  "SCALED_IMU", "RC_CHANNELS", "GPS_RAW_INT"])))
    fast, _, n, errors = _fly_both(msgs, PipelineConfig(trajectory="circle"), max_ticks=2000)
    assert fast._compiled is not None and n >= 1500 and errors == 0


@pytest.mark.skipif(not JIT_ENABLED, reason="the compiled tick is bound only with the compiler on")
def test_compiled_tick_takes_bad_input_as_the_stepwise_tick(synthetic):
    """A NaN in the attitude (the controllers' invalid-input fallback) and a huge position
    (an overflow the kernel refuses): the same commands, rows and errors both ways."""
    k = [0]

    def mutate(m):
        k[0] += 1
        if m.get_type() == "ATTITUDE_QUATERNION" and k[0] % 97 == 0:
            m.q2 = math.nan
        if m.get_type() == "LOCAL_POSITION_NED" and k[0] % 89 == 0:
            m.x = 3e38
        return m

    for controller in ("two-step", "four-step"):
        fast, slow, n, _ = _fly_both(synthetic, PipelineConfig(controller=controller, trajectory="circle"),
                                     mutate=mutate)
        assert fast._compiled is not None and n >= 400
        assert fast.controller.last_invalid_reason == slow.controller.last_invalid_reason


def test_the_compiled_tick_is_bound_only_where_it_applies(synthetic):
    """rates output (with the pilot's sticks too), our altitude loop, the baselines: step by step."""
    for cfg in (PipelineConfig(output="rates"), PipelineConfig(output="rates", altitude="auto"),
                PipelineConfig(controller="cascade"), PipelineConfig(controller="se3"),
                PipelineConfig(output="rates", trajectory="sticks")):
        fast, _, n, _ = _fly_both(synthetic, cfg, max_ticks=30)
        assert n == 30 and fast._compiled is None, cfg
