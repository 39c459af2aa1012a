"""What every controller shares: one meaning of invalid input, options validated once, and
the compiled domain check equal to its readable form (sitl_ctl/control/domain.py)."""
import math

import numpy as np
import pytest

from sitl_ctl.control import domain
from sitl_ctl.control.common import YawMode
from sitl_ctl.control.registry import ControllerKind, ControllerOptions, build_controller
from sitl_ctl.model.params import load_vehicle
from sitl_ctl.params import ParamError
from sitl_ctl.records import ReferenceSample, VehicleState
from sitl_ctl.sim.closed_loop import _diverged

VEH = load_vehicle()
KINDS = [k.value for k in ControllerKind]
HOLD = ReferenceSample.hold(0.0, (0.0, 0.0, -1.0))


def _state(p=(0.0, 0.0, -1.0), v=(0.0, 0.0, 0.0), q=(1.0, 0.0, 0.0, 0.0), w=(0.0, 0.0, 0.0)):
    return VehicleState(0.0, np.array(p, float), np.array(v, float), np.array(q, float), np.array(w, float))


@pytest.mark.parametrize("kind", KINDS)
def test_unknown_yaw_mode_is_rejected_at_construction(kind):
    with pytest.raises(ParamError, match="yaw_mode"):
        build_controller(kind, VEH, options=ControllerOptions(yaw_mode="heading"))
    ctl = build_controller(kind, VEH, options=ControllerOptions(yaw_mode="setpoint"))
    assert ctl.yaw_mode is YawMode.SETPOINT


@pytest.mark.parametrize("kind", ["two-step", "four-step"])
def test_unknown_derivatives_is_rejected(kind):
    with pytest.raises(ParamError, match="derivatives"):
        build_controller(kind, VEH, options=ControllerOptions(derivatives="numerical"))


BAD = {
    "body rate out of range": _state(w=(0.0, 2e3, 0.0)),
    "speed out of range": _state(v=(5e3, 0.0, 0.0)),
    "position error out of range": _state(p=(0.0, 2e4, -1.0)),
    "Q is not a unit quaternion": _state(q=(0.3, 0.0, 0.0, 0.0)),
    "input not finite": _state(p=(math.nan, 0.0, -1.0)),
}


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("why", sorted(BAD))
def test_invalid_input_has_one_meaning_in_every_controller(kind, why):
    """Outside the domain every controller flags ``invalid_input``, says why, emits the safe
    output and leaves its estimates alone; ``last_invalid_reason`` names the cause."""
    ctl = build_controller(kind, VEH)
    theta0 = np.array(ctl.theta, dtype=float).copy()
    out = ctl.step(0.0, BAD[why], HOLD, 0.01)
    assert out.internals["invalid_input"] == 1.0
    assert ctl.last_invalid_reason == why
    assert np.all(out.torque_nm == 0.0) and np.array_equal(out.q_d, [1.0, 0.0, 0.0, 0.0])
    assert out.thrust_n == pytest.approx(VEH.mass_kg * VEH.g_m_s2)
    assert np.array_equal(ctl.theta, theta0)
    # the simulator's divergence check reads the same flag for all four
    assert _diverged(np.r_[BAD[why].p_ned_m, np.zeros(10)], HOLD.p, out) is not None
    good = ctl.step(0.01, _state(), HOLD, 0.01)
    assert good.internals["invalid_input"] == 0.0


@pytest.mark.parametrize("kind", KINDS)
def test_given_thrust_nan_is_invalid_and_the_safe_thrust_is_hover(kind):
    ctl = build_controller(kind, VEH)
    out = ctl.step(0.0, _state(), HOLD, 0.01, thrust_n=math.nan)
    assert out.internals["invalid_input"] == 1.0 and ctl.last_invalid_reason == "given thrust not finite"
    assert out.thrust_n == pytest.approx(VEH.mass_kg * VEH.g_m_s2)


def test_compiled_domain_check_equals_the_readable_one():
    rng = np.random.default_rng(4)
    scales = (1.0,) * 30 + (1e3, 1e4, 1e6, 1e7)  # mostly inside, each bound crossed now and then
    n_out = 0
    for _ in range(3000):
        s = [rng.normal(0, rng.choice(scales), 3) for _ in range(3)]
        r = [rng.normal(0, rng.choice(scales), 3) for _ in range(5)]
        q = np.array([1.0, 0.0, 0.0, 0.0])
        state = VehicleState(0.0, s[0], s[1], q, s[2])
        ref = ReferenceSample(0.0, *r)
        why = domain.out_of_domain(state, ref)
        code = domain.check_inputs(0.0, s[0], s[1], q, s[2], *r, 0.0, 0.0, 0.0, math.nan, np.zeros(0), 0)
        assert domain.REASONS[code] == (why or ""), (why, code)
        n_out += why is not None
    assert 300 < n_out < 2900  # both sides of the bounds were exercised


@pytest.mark.parametrize("kind", ["two-step", "four-step"])
def test_theta_is_a_snapshot_not_the_shells_storage(kind):
    """A logger that keeps ``ctl.theta`` keeps that tick's values: the step updates its own
    storage in place, so ``theta`` hands out a copy."""
    ctl = build_controller(kind, VEH)
    before = ctl.theta
    kept = before.copy()
    for k in range(5):
        ctl.step(0.01 * k, _state(p=(0.3, -0.2, -1.0), w=(0.2, -0.1, 0.05)), HOLD, 0.01)
    assert np.array_equal(before, kept)
    assert not np.array_equal(ctl.theta, kept)  # the estimates did move


def test_kernels_also_run_without_the_compiler(tmp_path):
    """SITL_CTL_NO_JIT=1 runs the kernels in CPython (steppable in pdb): the records must read
    by attribute there too, and give the compiled results to rounding."""
    import os
    import subprocess
    import sys

    script = tmp_path / "run.py"
    script.write_text(
        "import numpy as np\n"
        "from sitl_ctl.control.registry import build_controller, ControllerOptions\n"
        "from sitl_ctl.model.params import load_vehicle\n"
        "from sitl_ctl.records import VehicleState, ReferenceSample\n"
        "v = load_vehicle()\n"
        "s = VehicleState(0.0, np.array([0.1, -0.2, -1.1]), np.array([0.1, 0, 0]), np.array([0.99, 0.05, 0.0, 0.1]),"
        " np.array([0.1, -0.2, 0.05]))\n"
        "r = ReferenceSample.hold(0.0, (0, 0, -1))\n"
        "out = []\n"
        "for k in ('four-step', 'two-step', 'cascade', 'se3'):\n"
        "    for opts in (ControllerOptions(), ControllerOptions(derivatives='filtered', yaw_mode='setpoint')):\n"
        "        c = build_controller(k, v, options=opts)\n"
        "        for i in range(3):\n"
        "            co = c.step(0.01 * i, s, r, 0.01, None if i % 2 else 5.0)\n"
        "        out.extend([co.thrust_n, *co.torque_nm, *co.q_d, *np.ravel(c.theta)])\n"
        "np.save(__import__('sys').argv[1], np.array(out))\n")
    res = {}
    for jit in ("0", "1"):
        env = dict(os.environ, SITL_CTL_NO_JIT=jit)
        dest = tmp_path / f"out{jit}.npy"
        subprocess.run([sys.executable, str(script), str(dest)], env=env, check=True, timeout=600)
        res[jit] = np.load(dest)
    np.testing.assert_allclose(res["1"], res["0"], rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("kind", KINDS)
def test_q_and_minus_q_are_one_attitude_to_every_controller(kind):
    """(2.22): Q and -Q are the same attitude, and an autopilot's Q changes sign with each
    full turn of yaw. Facing south (yaw 175 deg, where q0 is small) and moving, the command,
    Q_d and torque must not depend on the sign the estimate came with; with the other sign
    the two adaptive laws once turned the vehicle away from Q_d (q_e0 < 0)."""
    from sitl_ctl.frames import euler_to_q

    q = np.asarray(euler_to_q(0.02, -0.03, math.radians(175.0)), float)
    ref = ReferenceSample.hold(0.0, (0.3, -0.2, -1.0), yaw_rad=math.radians(175.0))
    outs = []
    for sign in (1.0, -1.0):
        ctl = build_controller(kind, VEH)
        s = _state(p=(0.0, 0.0, -1.0), v=(-0.6, 0.05, -0.2), q=sign * q, w=(0.02, 0.07, -0.02))
        ctl.reset(s, ref)
        outs.append([ctl.step(k * 0.01, s, ref, 0.01) for k in range(3)])
    for a, b in zip(*outs):
        for f in ("omega_cmd_rad_s", "torque_nm", "mu_d_m_s2"):
            np.testing.assert_allclose(getattr(a, f), getattr(b, f), rtol=1e-12, atol=1e-12, err_msg=f)
        assert abs(float(np.dot(a.q_d, b.q_d))) == pytest.approx(1.0, abs=1e-12)  # Q_d up to its sign
