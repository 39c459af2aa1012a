"""Four-step controller (thesis 4.2): reference equality, exact derivatives, (4.82)'s
boundedness, convergence, section 4.4, sampled preset, limits and bad input."""
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from helpers import fly_sampled

from sitl_ctl.control import four_step as fs
from sitl_ctl.control.reference import make_reference
from sitl_ctl.control.registry import ControllerOptions, build_controller
from sitl_ctl.frames import euler_to_q, qinv, qmul
from sitl_ctl.model.dynamics import derivative
from sitl_ctl.model.params import load_vehicle
from sitl_ctl.params import ParamError
from sitl_ctl.records import ReferenceSample, VehicleState
from sitl_ctl.sim.continuous import simulate_four_step_rk4

VEH = load_vehicle()


def make(preset="thesis-4step-sim", **opts):
    return build_controller("four-step", VEH, preset, ControllerOptions(**opts))


def state_of(t, x):
    return VehicleState(t, x[0:3].copy(), x[3:6].copy(), x[6:10].copy(), x[10:13].copy())


def random_x(rng, pos=0.3, vel=0.3, ang=0.15, rate=0.5):
    x = np.zeros(13)
    x[0:3] = rng.normal(scale=pos, size=3)
    x[3:6] = rng.normal(scale=vel, size=3)
    x[6:10] = euler_to_q(*rng.normal(scale=ang, size=3))
    x[10:13] = rng.normal(scale=rate, size=3)
    return x


@pytest.fixture
def rng():
    return np.random.default_rng(4242)


# ---------------------------------------------------------------------------------------
# Parameters
# ---------------------------------------------------------------------------------------


def test_unknown_gain_key_is_an_error_naming_it():
    with pytest.raises(ParamError, match="K5"):
        build_controller("four-step", VEH, "thesis-4step-sim", overrides={"K5": [1.0, 1.0, 1.0]})
    with pytest.raises(ParamError, match="activation"):
        build_controller("four-step", VEH, "thesis-4step-sim", overrides={"activation": "sigmoid"})
    with pytest.raises(ParamError, match="I_hat_min"):
        build_controller("four-step", VEH, "thesis-4step-sim", overrides={"I_hat_min": [1.0, 1.0, 1.0]})


def test_presets_hold_the_thesis_numbers():
    g = make("thesis-4step-sim").gains  # 4.2.1
    assert (g.Kp, g.K1, g.K2, g.K3, g.K4) == (0.5, (1.0,) * 3, (7.0,) * 3, (600.0,) * 3, (500.0,) * 3)
    assert (g.sigma, g.gamma, g.lam, g.nu, g.c, g.activation) == ((0.5,) * 3, (20.0,) * 3, (1.0,) * 3,
                                                                   (0.005,) * 3, 1.0, "triangular")
    g = make("thesis-4step-flight").gains  # 4.2.2
    assert (g.K1, g.K2, g.K3, g.K4) == ((0.01,) * 3, (0.001,) * 3, (220.0, 260.0, 8.0), (10.5, 12.0, 600.0))
    assert (g.sigma, g.gamma, g.nu) == ((1e-4,) * 3, (1e-3,) * 3, (1.0,) * 3)
    default = build_controller("four-step", VEH)
    assert default.gains == make("4step-sampled").gains
    assert default.theta.shape == (fs.THETA_SIZE,)
    np.testing.assert_array_equal(default.theta[27:], VEH.inertia)


# ---------------------------------------------------------------------------------------
# Fast path = readable reference; derivatives exact
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("activation,e2_sat,gamma_d", [("triangular", 0.0, 0.0), ("tanh", 0.0, 0.0),
                                                     ("triangular", 0.05, 0.0), ("triangular", 0.05, 3.0)])
def test_fast_kernel_equals_readable_reference(rng, activation, e2_sat, gamma_d):
    """gamma_d > 0: with the force extension, d_hat inside its band (docs/force-disturbance.md)."""
    ctl = build_controller("four-step", VEH, "thesis-4step-sim",
                           overrides={"activation": activation, "e2_sat_m_s": e2_sat, "gamma_d": [gamma_d] * 3})
    ref_traj = make_reference("circle", radius_m=1.0, omega_rad_s=0.7, altitude_m=1.0)
    for _ in range(40):
        t = rng.uniform(0, 10)
        ref = ref_traj.sample(t)
        x = random_x(rng, pos=0.05, vel=0.05, ang=0.05, rate=0.2)
        x[0:3] += ref.p
        x[3:6] += ref.v
        theta = np.r_[rng.normal(scale=0.3, size=27), VEH.inertia * rng.uniform(0.5, 2.0, size=3)]
        if gamma_d:
            theta = np.r_[theta, rng.uniform(-1.0, 1.0, size=3)]
        co, thd = ctl.law(t, state_of(t, x), ref, theta)
        assert co.internals["tilt_limited"] == 0.0 and co.internals["fz_guard"] == 0.0
        r = fs.four_step_reference(state_of(t, x), ref, theta, ctl.gains, VEH.mass_kg, VEH.g_m_s2)
        scale = 1.0 + np.abs(r["tau"]).max()
        np.testing.assert_allclose(co.torque_nm, r["tau"], atol=1e-9 * scale, rtol=1e-9)
        np.testing.assert_allclose(co.omega_cmd_rad_s, r["omega_alpha"], atol=1e-9, rtol=1e-9)
        np.testing.assert_allclose(co.internals["omega_alpha_dot"], r["omega_alpha_dot"], atol=1e-7, rtol=1e-9)
        np.testing.assert_allclose(co.q_d, r["q_d"], atol=1e-12)
        np.testing.assert_allclose(co.internals["omega_d_dot"], r["omega_d_dot"], atol=1e-8, rtol=1e-8)
        np.testing.assert_allclose(co.thrust_n, r["thrust"], rtol=1e-12)
        np.testing.assert_allclose(thd, r["theta_dot"], atol=1e-9 * (1 + np.abs(r["theta_dot"]).max()), rtol=1e-9)


def _fd_check(ctl, ref_traj, x, t, thrust_n=None, h=1e-6):
    """d/dt along the model (1, V, mu(Q, T), 1/2 Q ⊙ [0, w]) by central differences."""
    co, _ = ctl.law(t, state_of(t, x), ref_traj.sample(t), ctl.theta, thrust_n)
    xd = derivative(x, co.thrust_n, co.torque_nm, VEH.mass_kg, VEH.g_m_s2, VEH.inertia, 0.0, np.zeros(3))

    def at(s):
        c, _ = ctl.law(t + s, state_of(t + s, x + s * xd), ref_traj.sample(t + s), ctl.theta, thrust_n)
        mu = xd[3:6]
        return {"mu_d": c.mu_d_m_s2, "mu_d_dot": c.internals["mu_d_dot"], "omega_d": c.internals["omega_d"],
                "omega_alpha": c.omega_cmd_rad_s, "alpha1": c.internals["e2"] + (x[3:6] + s * mu)}

    lo, hi = at(-h), at(h)
    pairs = (("mu_d", "mu_d_dot"), ("mu_d_dot", "mu_d_ddot"), ("omega_d", "omega_d_dot"),
             ("omega_alpha", "omega_alpha_dot"), ("alpha1", "alpha1_dot"))
    for key, dkey in pairs:
        fd = (hi[key] - lo[key]) / (2 * h)
        exact = co.internals[dkey]
        np.testing.assert_allclose(exact, fd, rtol=2e-5, atol=2e-5 * (1 + np.abs(fd).max()), err_msg=dkey)
    return co


@pytest.mark.parametrize("yaw_mode", ["thesis", "setpoint"])
def test_derivatives_exact_along_the_model(rng, yaw_mode):
    ctl = make("thesis-4step-sim", yaw_mode=yaw_mode)
    ref_traj = make_reference("figure8", amp_x_m=1.0, amp_y_m=0.5, omega_rad_s=0.8, altitude_m=1.0)
    for _ in range(12):
        t = rng.uniform(2, 20)
        x = random_x(rng, pos=0.1, vel=0.1, ang=0.08, rate=0.3)
        x[0:3] += ref_traj.sample(t).p
        _fd_check(ctl, ref_traj, x, t)


def test_derivatives_exact_with_thrust_given(rng):
    # Pilot throttle held constant over the tick: along the model T' = 0 exactly.
    ctl = make("4step-sampled")
    ref_traj = make_reference("circle", radius_m=1.0, omega_rad_s=0.5, altitude_m=1.0)
    for _ in range(8):
        t = rng.uniform(0, 10)
        x = random_x(rng, pos=0.1, vel=0.1, ang=0.08, rate=0.3)
        x[0:3] += ref_traj.sample(t).p
        _fd_check(ctl, ref_traj, x, t, thrust_n=VEH.weight_n * rng.uniform(0.9, 1.2))


def test_derivatives_exact_when_the_tilt_limit_acts():
    # A 3 m error asks for ~10 m/s^2 sideways: the 45 deg limit acts, and the jets of
    # attitude.py carry the derivatives through it.
    ctl = make("4step-sampled")
    ref_traj = make_reference("hover", p_ned_m=[0.0, 0.0, -1.0])
    x = np.zeros(13)
    x[0:3] = [3.0, -2.0, -1.0]
    x[6:10] = euler_to_q(0.1, -0.1, 0.0)
    x[10:13] = [0.2, -0.1, 0.05]
    co = _fd_check(ctl, ref_traj, x, 0.0)
    assert co.internals["tilt_limited"] == 1.0


# ---------------------------------------------------------------------------------------
# Continuous time with the 4.2.1 set: convergence and (4.82)'s boundedness
# ---------------------------------------------------------------------------------------


@pytest.mark.slow
def test_sim_preset_tracks_a_step_in_continuous_time():
    ctl = make("thesis-4step-sim", mode="continuous")
    x0 = np.zeros(13)
    x0[6] = 1.0
    log, x, th, ok = simulate_four_step_rk4(ctl, x0, 3.0, 1e-4, log_every=100, step_from=[0, 0, 0],
                                            step_to=[0.5, -0.3, -0.2], step_t0_s=0.5, step_duration_s=1.0)
    assert ok
    np.testing.assert_allclose(x[0:3], [0.5, -0.3, -0.2], atol=1e-4)
    assert np.max(log["e1_norm"]) < 1e-3  # exact feed-forward: tracks the smooth step to < 1 mm
    assert np.max(log["tilt_deg"]) > 10.0  # and the step did make it tilt


@pytest.mark.slow
def test_sim_preset_converges_from_an_initial_error():
    ctl = make("thesis-4step-sim", mode="continuous")
    x0 = np.zeros(13)
    x0[6] = 1.0
    x0[0:3] = [0.04, -0.03, 0.02]
    log, x, th, ok = simulate_four_step_rk4(ctl, x0, 2.0, 1e-5, log_every=1000, step_from=[0, 0, 0],
                                            step_to=[0, 0, 0])
    assert ok
    assert log["e1_norm"][-1] < 0.25 * log["e1_norm"][0]


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_bounded_errors_and_estimates_4_82(seed):
    """(4.82) V' <= -a V + b: every term of V stays bounded. Continuous time (RK4, the law at
    every stage), random initial errors, the 4.2.1 gains, I_hat starting 30 % off.

    The step is 2e-6 s because the loop is stiff: K3 q_e puts omega_e at 20-35 rad/s at
    t = 0 and the law (4.67) lifts I_hat to 0.2-2 kg m^2 (30-300 x the true inertia) within
    milliseconds; at 1e-5 s seeds 2 and 3 went non-finite (measured)."""
    rng = np.random.default_rng(seed)
    ctl = build_controller("four-step", VEH, "thesis-4step-sim", ControllerOptions(mode="continuous"),
                           overrides={"I_hat0": tuple(VEH.inertia * rng.uniform(0.7, 1.3, size=3))})
    x0 = random_x(rng, pos=0.03, vel=0.03, ang=0.03, rate=0.05)
    log, x, th, ok = simulate_four_step_rk4(ctl, x0, 0.4, 2e-6, log_every=2500, step_from=[0, 0, 0],
                                            step_to=[0, 0, 0])
    assert ok and np.all(np.isfinite(x)) and np.all(np.isfinite(th))
    e0 = log["e1_norm"][0]
    assert np.max(log["e1_norm"]) < 3.0 * e0 + 0.01
    assert np.max(log["q_e_norm"][1:]) < 0.3
    assert np.max(log["V4"][len(log["V4"]) // 2:]) < log["V4"][0]
    # estimates bounded by the law itself, inside the projection band (10 kg m^2, 1e3)
    I_hat = np.c_[log["I_hat_x"], log["I_hat_y"], log["I_hat_z"]]
    assert np.all(I_hat > 0) and np.max(I_hat) < 5.0
    assert np.max(log["rho_hat_norm"]) < 1.0


def test_section_4_4_inertia_jump_during_a_step():
    """4.4: inertia jumps from (6.47e-3, 6.47e-3, 12.75e-3) to (2, 2, 2) during a step.
    With adaptation the loop stays bounded and converges; frozen estimates lose it."""
    results = {}
    for adapt in (True, False):
        ctl = make("thesis-4step-sim", mode="continuous", adapt=adapt)
        x0 = np.zeros(13)
        x0[6] = 1.0
        log, x, th, ok = simulate_four_step_rk4(ctl, x0, 4.0, 1e-4, log_every=100, step_from=[0, 0, 0],
                                                step_to=[0.5, 0, 0], step_t0_s=0.5, step_duration_s=1.0,
                                                inertia_after=[2.0, 2.0, 2.0], t_jump_s=1.0)
        results[adapt] = (log, ok)
    log, ok = results[True]
    assert ok and log["e1_norm"][-1] < 1e-3 and np.max(log["e1_norm"]) < 0.01
    assert np.max(log["I_hat_y"]) > 0.5  # I_hat_y grew towards the new pitch inertia
    log, ok = results[False]
    assert (not ok) or np.nanmax(log["e1_norm"]) > 1.0 or np.nanmax(log["tilt_deg"]) > 90.0


# ---------------------------------------------------------------------------------------
# Sampled (ZOH) with the plant
# ---------------------------------------------------------------------------------------


def _fly(ctl, ref_traj, seconds, rate_hz=100.0, x0=None, thrust_n=None, jump=None):
    return fly_sampled(VEH, ctl, ref_traj, seconds, rate_hz=rate_hz, x0=x0, thrust_n=thrust_n, jump=jump,
                       stop_on_divergence=True)


def test_thesis_sim_set_is_unstable_sampled_at_100_hz():
    # The measured reason the sampled presets exist (see 4step-sampled.toml).
    ref_traj = make_reference("step", start_ned_m=[0, 0, -1], end_ned_m=[1, 0, -1], t_start_s=0.2, duration_s=2.0)
    x0 = np.zeros(13)
    x0[2], x0[6] = -1.0, 1.0
    errs, _, _, _ = _fly(make("thesis-4step-sim"), ref_traj, 2.0, x0=x0)
    assert errs.max() > 1.0


@pytest.mark.parametrize("rate_hz", [100.0, 400.0])
def test_sampled_preset_tracks_a_step(rate_hz):
    ref_traj = make_reference("step", start_ned_m=[0, 0, -1], end_ned_m=[1, 0, -1], t_start_s=0.5, duration_s=2.0)
    x0 = np.zeros(13)
    x0[2], x0[6] = -1.0, 1.0
    ctl = make("4step-sampled")
    errs, tilts, outs, plant = _fly(ctl, ref_traj, 5.0, rate_hz=rate_hz, x0=x0)
    assert errs.max() < 0.01 and errs[-1] < 1e-3
    lo, hi = ctl._lo[27:], ctl._hi[27:]
    assert np.all(ctl.theta[27:] >= lo) and np.all(ctl.theta[27:] <= hi)


def test_sampled_preset_recovers_from_a_large_initial_error():
    ref_traj = make_reference("hover", p_ned_m=[0.0, 0.0, -1.0])
    x0 = np.zeros(13)
    x0[0:3], x0[6] = [3.0, -2.0, 0.0], 1.0
    errs, tilts, outs, plant = _fly(make("4step-sampled"), ref_traj, 8.0, x0=x0)
    assert errs[-1] < 0.01
    # Q_d is limited to 45 deg; the vehicle overshoots it (74 deg measured) but never flips
    assert tilts.max() < 90.0


def test_filtered_derivatives_fly_the_step():
    ref_traj = make_reference("step", start_ned_m=[0, 0, -1], end_ned_m=[1, 0, -1], t_start_s=0.5, duration_s=2.0)
    x0 = np.zeros(13)
    x0[2], x0[6] = -1.0, 1.0
    errs, _, _, _ = _fly(make("4step-sampled", derivatives="filtered"), ref_traj, 6.0, rate_hz=200.0, x0=x0)
    assert errs.max() < 0.2 and errs[-1] < 0.02


def test_thrust_given_by_the_pilot():
    # Semi-automatic mode: the throttle holds the weight, the law steers horizontally.
    ref_traj = make_reference("step", start_ned_m=[0, 0, -1], end_ned_m=[0.5, 0.5, -1], t_start_s=0.5, duration_s=2.0)
    x0 = np.zeros(13)
    x0[2], x0[6] = -1.0, 1.0
    ctl = make("4step-sampled")
    errs, tilts, outs, plant = _fly(ctl, ref_traj, 6.0, x0=x0, thrust_n=VEH.weight_n)
    assert all(co.thrust_n == VEH.weight_n for co in outs)
    np.testing.assert_allclose(plant.x[0:2], [0.5, 0.5], atol=0.02)
    assert abs(plant.x[2] + 1.0) < 1.0  # altitude is the pilot's: a fixed throttle sags while tilted
    # only the horizontal part of mu_d shapes Q_d: sin(tilt) u_t = |mu_d,xy| when unlimited
    co = outs[100]
    qd = co.q_d
    tilt = math.acos(1.0 - 2.0 * (qd[1] ** 2 + qd[2] ** 2))
    assert math.sin(tilt) * VEH.g_m_s2 == pytest.approx(np.linalg.norm(co.mu_d_m_s2[:2]), rel=1e-9)


def test_adapt_false_freezes_theta():
    ctl = make("4step-sampled", adapt=False)
    ref = ReferenceSample.hold(0.0, [0.2, 0.1, -1.0])
    s = VehicleState(0.0, np.array([0.0, 0.0, -1.0]), np.zeros(3), euler_to_q(0.05, 0.02, 0.0), np.array([0.1, 0.2, 0.0]))
    th0 = ctl.theta.copy()
    co, thd = ctl.law(0.0, s, ref, ctl.theta)
    assert np.all(thd == 0.0)
    for _ in range(10):
        ctl.step(0.0, s, ref, 0.01)
    np.testing.assert_array_equal(ctl.theta, th0)
    ctl_a = make("4step-sampled")
    _, thd_a = ctl_a.law(0.0, s, ref, ctl_a.theta)
    assert np.any(thd_a != 0.0)  # the same state does adapt when allowed


def test_projection_band():
    ctl = make("4step-sampled")
    lo, hi = ctl._lo, ctl._hi
    th = ctl.project(np.r_[np.full(27, 1e6), [1e3, -1.0, np.nan]])
    assert np.all(th <= hi) and np.all(th >= lo) and np.all(np.isfinite(th))
    # at the top of the band the law's outward I_hat rate is zeroed (projection operator)
    ref = ReferenceSample.hold(0.0, [0.5, 0.0, -1.0])
    s = VehicleState(0.0, np.array([0.0, 0.0, -1.0]), np.zeros(3), euler_to_q(0.0, 0.1, 0.0), np.array([0.0, 1.0, 0.0]))
    theta = ctl.theta.copy()
    _, thd = ctl.law(0.0, s, ref, theta)
    i = 27 + int(np.argmax(thd[27:]))
    assert thd[i] > 0
    theta[i] = hi[i]
    _, thd2 = ctl.law(0.0, s, ref, theta)
    assert thd2[i] == 0.0


# ---------------------------------------------------------------------------------------
# Never NaN
# ---------------------------------------------------------------------------------------

big = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False)
anyf = st.floats(allow_nan=True, allow_infinity=True)
_CTL = {name: make(name) for name in ("thesis-4step-sim", "thesis-4step-flight", "4step-sampled")}


def _check_output(co):
    assert np.isfinite(co.thrust_n)
    for a in (co.torque_nm, co.q_d, co.omega_cmd_rad_s, co.mu_d_m_s2):
        assert np.all(np.isfinite(a))
    for k, v in co.internals.items():  # numeric, finite: the run log stores every one
        assert np.all(np.isfinite(np.asarray(v, dtype=float))), k


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(p=st.lists(big, min_size=3, max_size=3), v=st.lists(big, min_size=3, max_size=3),
       q=st.lists(st.floats(-1, 1), min_size=4, max_size=4), w=st.lists(big, min_size=3, max_size=3),
       pd=st.lists(big, min_size=3, max_size=3), ad=st.lists(big, min_size=3, max_size=3),
       thrust=st.one_of(st.none(), st.floats(0, 100)), preset=st.sampled_from(sorted(_CTL)))
def test_no_nan_for_extreme_finite_inputs(p, v, q, w, pd, ad, thrust, preset):
    ctl = _CTL[preset]
    q = np.array(q)
    if np.linalg.norm(q) < 0.6:
        q = np.array([1.0, 0.0, 0.0, 0.0])
    s = VehicleState(0.0, np.array(p), np.array(v), q / np.linalg.norm(q), np.array(w))
    ref = ReferenceSample(0.0, np.array(pd), np.zeros(3), np.array(ad), np.zeros(3), np.zeros(3))
    co, thd = ctl.law(0.0, s, ref, ctl.theta, thrust)
    _check_output(co)
    assert np.all(np.isfinite(thd))
    co = ctl.step(0.0, s, ref, 0.01, thrust)
    _check_output(co)
    assert np.all(np.isfinite(ctl.theta))


@settings(max_examples=60, deadline=None)
@given(vals=st.lists(anyf, min_size=16, max_size=16), thrust=st.one_of(st.none(), anyf))
def test_non_finite_input_gives_safe_output_and_flag(vals, thrust):
    ctl = _CTL["4step-sampled"]
    a = np.array(vals)
    s = VehicleState(0.0, a[0:3], a[3:6], a[6:10], a[10:13])
    ref = ReferenceSample(0.0, a[13:16], np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3))
    th0 = ctl.theta.copy()
    co = ctl.step(0.0, s, ref, 0.01, thrust)
    _check_output(co)
    finite = np.all(np.isfinite(a)) and (thrust is None or math.isfinite(thrust))
    if not finite:
        assert co.internals["invalid_input"] == 1.0
        np.testing.assert_array_equal(co.torque_nm, 0.0)
        np.testing.assert_array_equal(ctl.theta, th0)


def test_nan_theta_is_flagged_not_propagated():
    ctl = _CTL["4step-sampled"]
    s = VehicleState.hover(0.0, [0.0, 0.0, -1.0])
    theta = ctl.theta.copy()
    theta[3] = np.nan
    co, thd = ctl.law(0.0, s, ReferenceSample.hold(0.0, [0.0, 0.0, -1.0]), theta)
    assert co.internals["invalid_input"] == 1.0 and np.all(np.isfinite(thd))


# ---------------------------------------------------------------------------------------
# Through the App. G mixer (the simulator's sampled mode): the envelope that holds
# ---------------------------------------------------------------------------------------


def test_sampled_preset_through_the_mixer():
    from sitl_ctl.sim.closed_loop import SimConfig, simulate

    s = simulate(SimConfig(controller="four-step", reference="circle", duration_s=10.0, estimator="truth")).summary
    assert not s["diverged"] and s["max_position_error_m"] < 0.01
    # 3.7 m initial error: recovers without swinging out (thanks to e2_sat_m_s; without it,
    # 1 m diverged through the mixer, measured)
    s = simulate(SimConfig(controller="four-step", reference="hover", duration_s=10.0, estimator="truth",
                           initial_offset_ned_m=(3.0, -2.0, 1.0))).summary
    assert not s["diverged"] and s["final_position_error_m"] < 0.01 and s["max_position_error_m"] <= 3.75
    s = simulate(SimConfig(controller="four-step", reference="hover", duration_s=3.0, estimator="truth",
                           initial_offset_ned_m=(1.0, 0.0, 0.0), preset=None,
                           controller_factory=lambda veh, opts: build_controller(
                               "four-step", veh, "4step-sampled", opts, overrides={"e2_sat_m_s": 0.0}))).summary
    assert s["diverged"] or s["max_position_error_m"] > 5.0


def test_inertia_jump_10x_through_the_mixer():
    """The two-step scenario of 4.4 (jump to (0.07, 0.07, 0.12)) for the four-step law
    through the mixer: the wide-band preset holds it with adaptation, frozen it is lost."""
    from sitl_ctl.sim.closed_loop import SimConfig, simulate

    out = {}
    for adapt in (True, False):
        out[adapt] = simulate(SimConfig(controller="four-step", preset="4step-sampled-wide", reference="circle",
                                        duration_s=10.0, estimator="truth", options=ControllerOptions(adapt=adapt),
                                        inertia_change=(4.0, 0.07, 0.07, 0.12))).summary
    assert not out[True]["diverged"] and out[True]["max_position_error_m"] < 0.05
    assert out[False]["diverged"] or out[False]["max_position_error_m"] > 1.0


def test_yaw_setpoint_extension_and_thesis_heading():
    from sitl_ctl.frames import q_to_euler

    ref_traj = make_reference("hover", p_ned_m=[0.0, 0.0, -1.0], yaw_rad=0.8)
    x0 = np.zeros(13)
    x0[2], x0[6] = -1.0, 1.0
    errs, tilts, outs, plant = _fly(make("4step-sampled", yaw_mode="setpoint"), ref_traj, 4.0, x0=x0)
    assert q_to_euler(plant.x[6:10])[2] == pytest.approx(0.8, abs=1e-3)
    assert errs.max() < 1e-6
    # thesis form (App. C, q_d3 = 0): the reference's yaw is ignored, heading goes to Q_d's
    x0[6:10] = euler_to_q(0.0, 0.0, 0.3)
    errs, tilts, outs, plant = _fly(make("4step-sampled", yaw_mode="thesis"), ref_traj, 4.0, x0=x0)
    assert abs(q_to_euler(plant.x[6:10])[2]) < 1e-3


# ---------------------------------------------------------------------------------------
# The force-disturbance extension (docs/force-disturbance.md): V_F = V4 + V5 + (F.5)
# ---------------------------------------------------------------------------------------

from sitl_ctl._jit import jit  # noqa: E402
from test_lyapunov_two_step import _ref_into  # noqa: E402  (circle / hover set-points and derivatives)

FORCE = np.array([0.6, -0.4, 0.2])  # F / m, m/s^2 NED, unknown to the law
J_SPHERE = np.full(3, 0.01)  # kg m^2: f of (4.54) is 0, so the true NN weights are 0 and V5 is known


def _force_ctl(**over):
    """4step-sampled+force without leakage (sigma = nu = 0: (4.82)'s terms), V5 against the
    plant's inertia."""
    ctl = build_controller("four-step", VEH, "4step-sampled+force", ControllerOptions(mode="continuous"),
                           overrides={"sigma": [0.0] * 3, "nu": [0.0] * 3, **over})
    P = ctl._P.copy()
    P["use_yaw"], P["exact"], P["adapt"] = False, True, True
    P["I_ref"] = J_SPHERE
    return ctl, P


@jit
def _stage4(t, z, force, P, R, w, mem, refbuf, zd):
    """d/dt [x, theta] of the plant (4.1)-(4.4) with inertia J_SPHERE and F / m = force."""
    _ref_into(t, R, w, -1.0, refbuf)
    x = z[:13]
    out = fs.four_step_kernel(t, x[0:3], x[3:6], x[6:10], x[10:13], refbuf[0], refbuf[1], refbuf[2], refbuf[3],
                              refbuf[4], 0.0, 0.0, 0.0, math.nan, z[13:], P, mem, 0.0)
    o = out[0]
    thrust = o.thrust_n
    q0, q1, q2, q3 = x[6], x[7], x[8], x[9]
    w1, w2, w3 = x[10], x[11], x[12]
    g, m = P[0].g, P[0].mass
    zd[0], zd[1], zd[2] = x[3], x[4], x[5]
    zd[3] = -thrust / m * 2 * (q1 * q3 + q0 * q2) + force[0]
    zd[4] = -thrust / m * 2 * (q2 * q3 - q0 * q1) + force[1]
    zd[5] = g - thrust / m * (1 - 2 * (q1 * q1 + q2 * q2)) + force[2]
    zd[6] = -0.5 * (q1 * w1 + q2 * w2 + q3 * w3)
    zd[7] = 0.5 * (q0 * w1 + q2 * w3 - q3 * w2)
    zd[8] = 0.5 * (q0 * w2 + q3 * w1 - q1 * w3)
    zd[9] = 0.5 * (q0 * w3 + q1 * w2 - q2 * w1)
    for i in range(3):  # spherical inertia: no gyroscopic term
        zd[10 + i] = o.torque_nm[i] / 0.01
    for i in range(z.size - 13):
        zd[13 + i] = o.theta_dot[i]
    return out


@jit
def _run4(z0, force, P, R, w, dt, n, law_sign):
    mem = np.zeros(1, dtype=fs.FourStepMemory)
    refbuf = np.zeros((5, 3))
    z = z0.copy()
    nz = z.size
    k1, k2, k3, k4 = np.empty(nz), np.empty(nz), np.empty(nz), np.empty(nz)
    Vs = np.empty(n + 1)
    dhat = np.empty((n + 1, 3))
    e1n = np.empty(n + 1)
    t = 0.0
    for k in range(n + 1):
        out = _stage4(t, z, force, P, R, w, mem, refbuf, k1)
        V = out[0].V  # V4 + V5 with the true weights (0) and inertia
        for i in range(3):
            V += 0.5 * (force[i] - z[13 + 30 + i]) ** 2 / P[0].gamma_d[i]  # (F.5)
        Vs[k] = V
        dhat[k] = z[43:46]
        e1n[k] = math.sqrt(out[0].e1[0] ** 2 + out[0].e1[1] ** 2 + out[0].e1[2] ** 2)
        if k == n:
            break
        _stage4(t + dt / 2, z + dt / 2 * k1, force, P, R, w, mem, refbuf, k2)
        _stage4(t + dt / 2, z + dt / 2 * k2, force, P, R, w, mem, refbuf, k3)
        _stage4(t + dt, z + dt * k3, force, P, R, w, mem, refbuf, k4)
        for i in range(law_sign.size):
            k1[13 + i] *= law_sign[i]
            k2[13 + i] *= law_sign[i]
            k3[13 + i] *= law_sign[i]
            k4[13 + i] *= law_sign[i]
        z = z + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        qn = math.sqrt(z[6] ** 2 + z[7] ** 2 + z[8] ** 2 + z[9] ** 2)
        for i in range(6, 10):
            z[i] /= qn
        t += dt
    return Vs, dhat, e1n


def _z0(ctl, rng, R):
    x = random_x(rng, pos=0.2, vel=0.05, ang=0.02, rate=0.05)
    x[0] += R
    x[2] -= 1.0
    x[3:6] += [0.0, R * 1.0, 0.0]
    return np.r_[x, ctl.theta]


@pytest.mark.parametrize("R", [0.0, 0.5])
def test_force_estimate_converges_and_removes_the_offset(R):
    """Continuous time, the law as implemented (derivatives along V' = mu + d_hat), hover and
    a circle under a constant force: d_hat -> d and e1 -> 0. V_F = V4 + V5 + (F.5) is not
    exactly non-increasing (the d~^T rho term of (F.12)); measured, its largest one-step rise
    is 7e-6 V_F(0) (hover and circle), 0.8 s in, while d~ is large; the bound is 14x that."""
    ctl, P = _force_ctl()
    Vs, dhat, e1n = _run4(_z0(ctl, np.random.default_rng(1), R), FORCE, P, R, 1.0, 1e-3, 20000,
                          np.ones(33))
    assert np.all(np.isfinite(Vs))
    np.testing.assert_allclose(dhat[-1], FORCE, atol=2e-3)
    assert e1n[-1] < 1e-3
    assert np.max(np.diff(Vs)) < 1e-4 * Vs[0]
    assert Vs[-1] < 0.5 * Vs[0]


def test_four_step_force_law_flipped_is_caught():
    """Control: with the sign of (F.4) flipped V_F grows and d_hat runs to its band's edge."""
    ctl, P = _force_ctl()
    sign = np.ones(33)
    sign[30:] = -1.0
    Vs, dhat, _ = _run4(_z0(ctl, np.random.default_rng(1), 0.0), FORCE, P, 0.0, 1.0, 1e-3, 5000, sign)
    fin = Vs[np.isfinite(Vs)]
    assert fin.max() > 2 * Vs[0] or fin.size < Vs.size


@pytest.mark.slow
def test_V_F_nonincreasing_with_the_derivatives_of_the_proof():
    """(F.11): with omega_d and omega_alpha' along the true flow (an oracle: the readable
    reference told F / m), V_F does not increase under a constant force, from a 0.2 m error.
    Measured: no rise above 1e-10 V_F(0) at any of the 1500 RK4 steps."""
    ctl, P = _force_ctl()
    g = ctl.gains
    z = _z0(ctl, np.random.default_rng(1), 0.0)
    p_d = np.array([0.0, 0.0, -1.0])
    ref = ReferenceSample(0.0, p_d, np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3), 0.0, 0.0, 0.0)

    def f(t, z):
        q = z[6:10] / np.linalg.norm(z[6:10])
        r = fs.four_step_reference(VehicleState(t, z[0:3], z[3:6], q, z[10:13]), ref, z[13:], g,
                                   VEH.mass_kg, VEH.g_m_s2, true_force=FORCE)
        zd = np.empty_like(z)
        zd[0:3] = z[3:6]
        zd[3:6] = derivative(np.r_[z[0:6], q, z[10:13]], r["thrust"], r["tau"], VEH.mass_kg, VEH.g_m_s2,
                             J_SPHERE, 0.0, np.zeros(3))[3:6] + FORCE
        zd[6] = -0.5 * q[1:] @ z[10:13]
        zd[7:10] = 0.5 * (q[0] * z[10:13] + np.cross(q[1:], z[10:13]))
        zd[10:13] = r["tau"] / J_SPHERE
        zd[13:] = r["theta_dot"]
        rho, ihat, dhat = z[13:40], z[40:43], z[43:46]
        V = (0.5 * g.Kp * r["e1"] @ r["e1"] + 0.5 * r["e2"] @ r["e2"] + r["q_e"][1:] @ r["q_e"][1:]
             + (r["q_e"][0] - 1) ** 2 + 0.5 * r["omega_e"] @ r["omega_e"]  # V4 (4.46)
             + 0.5 * np.sum(np.repeat(g.gamma, 9) * rho ** 2)  # V5 (4.56), true weights 0
             + 0.5 * np.sum(np.array(g.lam) / J_SPHERE * (J_SPHERE - ihat) ** 2)
             + 0.5 * np.sum((FORCE - dhat) ** 2 / np.array(g.gamma_d)))  # (F.5)
        return zd, V

    dt, Vs = 1e-3, []
    for k in range(1500):
        t = k * dt
        k1, V = f(t, z)
        Vs.append(V)
        k2, _ = f(t + dt / 2, z + dt / 2 * k1)
        k3, _ = f(t + dt / 2, z + dt / 2 * k2)
        k4, _ = f(t + dt, z + dt * k3)
        z = z + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        z[6:10] /= np.linalg.norm(z[6:10])
    Vs = np.array(Vs)
    assert np.all(np.isfinite(Vs))
    assert np.diff(Vs).max() <= 1e-10 * Vs[0], f"V_F rose by {np.diff(Vs).max():.3e} (V0 = {Vs[0]:.3e})"
    assert Vs[-1] < 0.8 * Vs[0]
