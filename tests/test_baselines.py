"""Baselines in the Controller interface: ArduPilot-style cascade and Lee et al.'s SE(3)."""
import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from helpers import fly_sampled

from sitl_ctl.contracts import Controller
from sitl_ctl.control import cascade, se3
from sitl_ctl.control.reference import make_reference
from sitl_ctl.control.registry import ControllerOptions, build_controller
from sitl_ctl.frames import R_bi, euler_to_q, q_to_euler, qinv, qmul
from sitl_ctl.model.dynamics import derivative
from sitl_ctl.model.params import load_vehicle
from sitl_ctl.params import ParamError
from sitl_ctl.records import ReferenceSample, VehicleState

VEH = load_vehicle()
KINDS = ["cascade", "se3"]


def fly(ctl, ref_traj, seconds, x0=None, rate_hz=100.0, thrust_n=None):
    return fly_sampled(VEH, ctl, ref_traj, seconds, rate_hz=rate_hz, x0=x0, thrust_n=thrust_n)


def x_at(p, q=(1.0, 0.0, 0.0, 0.0)):
    x = np.zeros(13)
    x[0:3] = p
    x[6:10] = q
    return x


@pytest.mark.parametrize("kind", KINDS)
def test_protocol_registry_and_empty_theta(kind):
    ctl = build_controller(kind, VEH)
    assert isinstance(ctl, Controller) and ctl.theta.shape == (0,)
    with pytest.raises(ParamError, match="k_p_bogus"):
        build_controller(kind, VEH, overrides={"k_p_bogus": 1.0})


@pytest.mark.parametrize("kind", KINDS)
def test_hover_is_held_exactly(kind):
    ref = make_reference("hover", p_ned_m=[0.0, 0.0, -1.0])
    errs, tilts, outs, plant = fly(build_controller(kind, VEH), ref, 2.0, x0=x_at([0, 0, -1]))
    assert errs.max() < 1e-9
    assert outs[-1].thrust_n == pytest.approx(VEH.weight_n, rel=1e-9)


@pytest.mark.parametrize("kind", KINDS)
def test_step_converges(kind):
    ref = make_reference("step", start_ned_m=[0, 0, -1], end_ned_m=[1.0, -0.5, -1.5], t_start_s=0.5, duration_s=2.0)
    errs, tilts, outs, plant = fly(build_controller(kind, VEH), ref, 8.0, x0=x_at([0, 0, -1]))
    assert errs[-1] < 0.02
    assert errs.max() < 0.5


@pytest.mark.parametrize("kind", KINDS)
def test_initial_error_converges_and_max_tilt_holds(kind):
    ref = make_reference("hover", p_ned_m=[0.0, 0.0, -1.0])
    ctl = build_controller(kind, VEH, options=ControllerOptions(max_tilt_deg=20.0))
    errs, tilts, outs, plant = fly(ctl, ref, 10.0, x0=x_at([4.0, -3.0, -1.0]))
    assert errs[-1] < 0.05
    qd_tilts = [math.degrees(math.acos(min(1.0, 1 - 2 * (c.q_d[1] ** 2 + c.q_d[2] ** 2)))) for c in outs]
    assert max(qd_tilts) <= 20.0 + 1e-6
    assert max(c.internals["tilt_limited"] for c in outs) == 1.0  # the limit did act
    assert tilts.max() < 30.0


@pytest.mark.parametrize("kind", KINDS)
def test_thrust_given_only_horizontal_part_tilts(kind):
    ref = make_reference("step", start_ned_m=[0, 0, -1], end_ned_m=[0.5, 0.5, -1], t_start_s=0.5, duration_s=2.0)
    errs, tilts, outs, plant = fly(build_controller(kind, VEH), ref, 8.0, x0=x_at([0, 0, -1]),
                                   thrust_n=VEH.weight_n)
    assert all(c.thrust_n == VEH.weight_n for c in outs)
    np.testing.assert_allclose(plant.x[0:2], [0.5, 0.5], atol=0.03)


@pytest.mark.parametrize("kind", KINDS)
def test_yaw_setpoint(kind):
    ref0 = make_reference("hover", p_ned_m=[0.0, 0.0, -1.0], yaw_rad=0.8)
    ctl = build_controller(kind, VEH, options=ControllerOptions(yaw_mode="setpoint"))
    errs, tilts, outs, plant = fly(ctl, ref0, 6.0, x0=x_at([0, 0, -1]))
    assert q_to_euler(plant.x[6:10])[2] == pytest.approx(0.8, abs=0.01)
    ctl = build_controller(kind, VEH, options=ControllerOptions(yaw_mode="thesis"))
    errs, tilts, outs, plant = fly(ctl, ref0, 2.0, x0=x_at([0, 0, -1]))
    assert abs(q_to_euler(plant.x[6:10])[2]) < 1e-9  # thesis mode: heading held at 0


def test_rotation_to_q_inverts_R_bi():
    rng = np.random.default_rng(7)
    for _ in range(300):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        if q[0] < 0:
            q = -q
        np.testing.assert_allclose(cascade.rotation_to_q(R_bi(q)), q, atol=1e-12)


def test_attitude_from_zb_yaw_is_a_rotation_with_that_axis():
    rng = np.random.default_rng(8)
    for _ in range(100):
        zb = rng.normal(size=3)
        zb[2] = abs(zb[2]) + 0.5
        zb /= np.linalg.norm(zb)
        R = cascade.attitude_from_zb_yaw(zb, rng.uniform(-3, 3))
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        np.testing.assert_allclose(R[:, 2], zb, atol=1e-12)


def test_se3_desired_rates_are_the_derivative_of_R_d_along_the_model():
    # W_d = vec(2 Q_d^-1 ⊙ Q_d') with Q_d' by central differences along (1, V, mu, Q', w')
    ctl = build_controller("se3", VEH, options=ControllerOptions(yaw_mode="setpoint"))
    ref_traj = make_reference("figure8", amp_x_m=1.0, amp_y_m=0.5, omega_rad_s=0.8, altitude_m=1.0)
    rng = np.random.default_rng(9)
    for _ in range(10):
        t = rng.uniform(2.0, 15.0)
        r = ref_traj.sample(t)
        x = x_at(r.p + rng.normal(scale=0.1, size=3), euler_to_q(*rng.normal(scale=0.1, size=3)))
        x[3:6] = r.v + rng.normal(scale=0.1, size=3)
        x[10:13] = rng.normal(scale=0.3, size=3)
        s = VehicleState(t, x[0:3], x[3:6], x[6:10], x[10:13])
        co, _ = ctl.law(t, s, r, ctl.theta)
        xd = derivative(x, co.thrust_n, co.torque_nm, VEH.mass_kg, VEH.g_m_s2, VEH.inertia, 0.0, np.zeros(3))
        h = 1e-6

        def qd_at(dt):
            xs = x + dt * xd
            ss = VehicleState(t + dt, xs[0:3], xs[3:6], xs[6:10], xs[10:13])
            return ctl.law(t + dt, ss, ref_traj.sample(t + dt), ctl.theta)[0].q_d

        qdot = (qd_at(h) - qd_at(-h)) / (2 * h)
        w_fd = 2.0 * qmul(qinv(co.q_d), qdot)[1:]
        np.testing.assert_allclose(co.internals["omega_d"], w_fd, atol=1e-5)


def test_se3_rate_command_alone_brings_the_attitude_to_R_d():
    """The rates output: a vehicle whose body rates follow omega_cmd exactly (Q' = 1/2 Q ⊗ W,
    position and velocity held at the reference's) turns from a 40 deg error to R_d, with
    |e_R| decaying at about k_R / k_W; the feed-forward W_d alone (zero in a hover) would
    leave the error where it is."""
    from sitl_ctl.frames import qnormalize

    ctl = build_controller("se3", VEH, options=ControllerOptions(yaw_mode="setpoint"))
    ref = make_reference("hover", p_ned_m=(0.0, 0.0, -1.0), yaw_rad=0.3).sample(0.0)
    q = euler_to_q(0.5, -0.4, 1.2)
    dt, errs = 1e-3, []
    for k in range(3000):
        s = VehicleState(k * dt, ref.p.copy(), np.zeros(3), q, np.zeros(3))
        co = ctl.step(k * dt, s, ref, dt)
        errs.append(float(np.linalg.norm(co.internals["e_R"])))
        w = co.omega_cmd_rad_s
        q = qnormalize(q + 0.5 * dt * qmul(q, np.array([0.0, *w])))
    rate = min(ctl.gains.k_R[i] / ctl.gains.k_W[i] for i in range(3))
    assert errs[0] > 0.3
    assert errs[-1] < 1e-3 * errs[0]
    assert errs[1000] < errs[0] * math.exp(-0.8 * rate * 1.0)  # at least 80 % of the rate after 1 s
    assert all(b <= a + 1e-12 for a, b in zip(errs, errs[1:]))  # never grows


@pytest.mark.parametrize("kind", KINDS)
@settings(max_examples=80, deadline=None)
@given(vals=st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=16, max_size=16),
       thrust=st.one_of(st.none(), st.floats(allow_nan=True, allow_infinity=True)))
# found by hypothesis on a fresh machine: a finite but absurd body rate overflowed se3's
# omega x J omega into NaN; now outside the input domain (sitl_ctl/control/domain.py)
@example(vals=[0.0] * 9 + [1.0, 0.0, 1.1612869713803817e307, 0.0, 0.0, 0.0, 0.0], thrust=None)
def test_never_nan(kind, vals, thrust):
    ctl = _CTLS[kind]
    a = np.array(vals)
    s = VehicleState(0.0, a[0:3], a[3:6], a[6:10], a[10:13])
    ref = ReferenceSample(0.0, a[13:16], np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3))
    co = ctl.step(0.0, s, ref, 0.01, thrust)
    for arr in (co.torque_nm, co.q_d, co.omega_cmd_rad_s, co.mu_d_m_s2):
        assert np.all(np.isfinite(arr))
    assert math.isfinite(co.thrust_n)
    for k, v in co.internals.items():
        assert np.all(np.isfinite(np.asarray(v, dtype=float))), k
    if not (np.all(np.isfinite(a)) and (thrust is None or math.isfinite(thrust))):
        assert co.internals["invalid_input"] == 1.0


_CTLS = {k: build_controller(k, VEH) for k in KINDS}
