"""Thesis chapter 4 reproduced in simulation: what docs/chapter4.md found
to hold, asserted on short runs of the same scenarios (tools/reproduce_ch4.py builds every
SimConfig here, so the tests and the tables fly the same thing).

Asserted only where the full run found the outcome robust (every scenario and every seed of
the sweep); what was not robust is described in docs/chapter4.md and not asserted.
"""
import importlib.util
import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from sitl_ctl.sim.closed_loop import simulate

pytestmark = pytest.mark.slow  # chapter 4 reproduced: continuous-time runs of seconds each

_spec = importlib.util.spec_from_file_location("reproduce_ch4",
                                               Path(__file__).resolve().parents[1] / "tools" / "reproduce_ch4.py")
ch4 = importlib.util.module_from_spec(_spec)
sys.modules.setdefault("reproduce_ch4", ch4)  # dataclasses look their module up there
_spec.loader.exec_module(ch4)

SC = ch4.scenarios(quick=False)
SIM = ch4.THESIS_SIM


def row(controller, preset, scenario, mode, adapt=True, **kw):
    r = ch4.run_row(ch4.make_config(controller, preset, scenario, mode, adapt, **kw))
    assert "error" not in r, r.get("error")
    return r


def errors(cfg):
    res = simulate(cfg)
    a = res.arrays
    return a["t_s"], np.linalg.norm(a["p_d"] - a["true_p_ned_m"], axis=1), res


# ---------------------------------------------------------------------------------------
# a) 4.2.1 / 4.3.2: the simulation presets converge (continuous mode, as the thesis's ODE runs)
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("controller", ["two-step", "four-step"])
def test_sim_presets_track_a_step_from_rest_continuous(controller):
    r = row(controller, SIM[controller], replace(SC["conv-step"], duration_s=1.2), "continuous")
    assert not r["lost"] and r["max_err"] < 1e-4  # full run: 8.8e-6 m (two-step), 2.8e-5 m (four-step)


def test_two_step_sim_preset_converges_from_an_offset_at_its_slow_rate():
    """4.3.2's gains: near zero mu_d ~ kp e1 + kd e1' with kp = k1 eps2 / sqrt(eps1) = 15.8 and
    kd = K2 / sqrt(eps3) = 253 1/s (h of (4.86) linearised): an overdamped loop whose slow pole
    is kp / kd = 0.0625 1/s. The error falls monotonically, at about that rate (full run: 5 cm
    -> 1.83 cm in 20 s)."""
    t, e, res = errors(ch4.make_config("two-step", SIM["two-step"], replace(SC["conv-offset"], duration_s=2.0),
                                       "continuous"))
    assert not res.summary["diverged"]
    late = t >= 0.2
    assert np.all(np.diff(e[late]) <= 1e-9)  # monotone after the attitude transient
    rate = -math.log(e[-1] / e[t >= 1.0][0]) / (t[-1] - 1.0)  # measured decay rate over [1, 2] s
    assert 0.5 * 0.0625 < rate < 2.0 * 0.0625


def test_four_step_sim_preset_converges_from_an_offset():
    t, e, res = errors(ch4.make_config("four-step", SIM["four-step"], replace(SC["conv-offset"], duration_s=1.0),
                                       "continuous"))
    assert not res.summary["diverged"]
    assert e[-1] < 0.5 * e[0]  # full run (20 s): 2.6e-11 m
    assert np.max(e) <= e[0] + 1e-6


# ---------------------------------------------------------------------------------------
# b) 4.4 in continuous mode, thesis simulation presets
# ---------------------------------------------------------------------------------------


def test_jump_at_exact_equilibrium_changes_nothing():
    """Hovering with zero error, the torque is zero and the inertia does not enter (4.4): with
    or without adaptation nothing happens (the 'from rest' case, taken literally)."""
    for controller in ("two-step", "four-step"):
        for adapt in (True, False):
            r = row(controller, SIM[controller], replace(SC["jump-settled"], duration_s=1.0), "continuous", adapt)
            assert r["max_err"] == 0.0 and r["max_tilt"] == 0.0


@pytest.mark.parametrize("controller", ["two-step", "four-step"])
def test_with_adaptation_the_thesis_loop_holds_the_4_4_jump_mid_step(controller):
    r = row(controller, SIM[controller], replace(SC["jump-step"], duration_s=2.5), "continuous")
    assert not r["lost"]
    assert r["max_err_after"] < 1e-3 and r["final_err"] < 1e-3  # full run (5 s): <= 6.8e-5 m
    assert r["i_hat"] is not None and all(math.isfinite(v) and v > 0 for v in r["i_hat"])


@pytest.mark.parametrize("seed", [0, 1])
def test_two_step_without_adaptation_does_not_lose_control_in_continuous_mode(seed):
    """Not what 4.4.2 says ("loses control seriously"): in continuous time the 4.3.2 law with
    I_hat frozen at the old inertia rides the 10.8x jump; the error does not grow after it.
    Robust in the full run: 4 of 4 seeds, and the settled, offset, step and circle cases."""
    sp = ch4.perturbed(SC["jump-step"], seed)
    r = row("two-step", SIM["two-step"], sp, "continuous", adapt=False)
    assert not r["lost"] and r["max_tilt"] < 20.0
    assert r["max_err_after"] <= r["max_err"] + 1e-9 and r["final_err"] < r["max_err"]


def test_four_step_without_adaptation_oscillates_and_loses_control_mid_step():
    """4.4.1's claim, reproduced: with the 4.2.1 set and theta frozen, the jump to (2, 2, 2)
    starts an oscillation that grows until the vehicle tumbles (~2.5 s after the jump)."""
    r = row("four-step", SIM["four-step"], SC["jump-step"], "continuous", adapt=False)
    assert r["lost"] and r["max_tilt"] > 90.0 and r["max_err_after"] > 1.0


# ---------------------------------------------------------------------------------------
# c) the sampled presets at 100 Hz through the mixer
# ---------------------------------------------------------------------------------------


def test_thesis_presets_diverge_sampled_at_100_hz():
    for controller in ("two-step", "four-step"):
        r = row(controller, SIM[controller], SC["jump-offset"], "sampled")
        assert r["lost"]


@pytest.mark.parametrize("key", ["jump-offset", "jump-step", "jump-circle", "jump-circle0"])
def test_2step_sampled_holds_the_4_4_jump_with_adaptation_and_loses_it_without(key):
    a = row("two-step", "2step-sampled", SC[key], "sampled", adapt=True)
    assert not a["lost"] and a["converged"] and a["max_err_after"] < 0.1
    n = row("two-step", "2step-sampled", SC[key], "sampled", adapt=False)
    assert n["lost"]


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_2step_sampled_jump_outcome_is_robust_across_seeds(seed):
    sp = ch4.perturbed(SC["jump-step"], seed)
    a = row("two-step", "2step-sampled", sp, "sampled", adapt=True)
    assert not a["lost"] and a["converged"]
    assert row("two-step", "2step-sampled", sp, "sampled", adapt=False)["lost"]


@pytest.mark.parametrize("seed", [None, 0, 1, 2, 3])
def test_4step_sampled_wide_holds_the_10x_jump_with_adaptation_and_loses_it_without(seed):
    sp = SC["jump-step"] if seed is None else ch4.perturbed(SC["jump-step"], seed)
    a = row("four-step", "4step-sampled-wide", sp, "sampled", adapt=True, inertia_after=ch4.I_JUMP["two-step"])
    assert not a["lost"] and a["converged"]
    n = row("four-step", "4step-sampled-wide", sp, "sampled", adapt=False, inertia_after=ch4.I_JUMP["two-step"])
    assert n["lost"]


def test_config_text_is_exact_and_short():
    cfg = ch4.make_config("two-step", "2step-sampled", SC["jump-step"], "sampled", adapt=False)
    text = ch4.config_text(cfg)
    assert "options=ControllerOptions(adapt=False)" in text and "inertia_change=(1.5, 0.07, 0.07, 0.12)" in text
    assert "vehicle=" not in text  # default fields left out
    ns = {"SimConfig": ch4.SimConfig, "ControllerOptions": ch4.ControllerOptions}
    assert eval(text, ns) == cfg  # the printed text rebuilds the row's config
