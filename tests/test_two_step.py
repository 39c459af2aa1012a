"""Two-step controller (4.83)-(4.122): gains, fast path vs reference, exact derivatives,
protocol, limits, thrust from outside, no-NaN, and the sampled preset in closed loop."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sitl_ctl.contracts import Controller
from sitl_ctl.control import two_step as ts
from sitl_ctl.control.registry import DEFAULT_PRESET, ControllerKind, ControllerOptions, build_controller, load_preset
from sitl_ctl.frames import R_bi, qmul, q_from_axis_angle
from sitl_ctl.model.params import load_vehicle
from sitl_ctl.params import ParamError, from_mapping
from sitl_ctl.records import ReferenceSample, VehicleState

VEH = load_vehicle()
M, G = VEH.mass_kg, VEH.g_m_s2
E3 = np.array([0.0, 0.0, 1.0])


def _ctrl(preset="thesis-2step-sim", **opts):
    return build_controller("two-step", VEH, preset, ControllerOptions(**opts))


def _rand_state(rng, perr=0.02, verr=0.05, tilt=0.1, rate=1.0):
    ax = rng.normal(size=3)
    q = q_from_axis_angle(ax, rng.uniform(0, tilt))
    return VehicleState(0.0, rng.normal(size=3) * perr, rng.normal(size=3) * verr, q, rng.normal(size=3) * rate)


def _rand_ref(rng, s=0.3):
    return ReferenceSample(0.0, *(rng.normal(size=(5, 3)) * s))


# ------------------------------------------------------------------------------ gains


def test_presets_load_and_unknown_keys_are_errors():
    for name in ("thesis-2step-sim", "thesis-2step-flight", "2step-sampled"):
        kind, gains, desc = load_preset(name)
        assert kind is ControllerKind.TWO_STEP and desc
        from_mapping(ts.TwoStepGains, gains)
    g = from_mapping(ts.TwoStepGains, load_preset("thesis-2step-sim")[1])
    assert (g.eps1, g.eps2, g.eps3, g.eps4, g.k1) == (0.001, 0.5, 0.001, 0.5, 1.0)  # 4.3.2
    assert g.k2 == (8.0,) * 3 and g.kq == (200.0,) * 3 and g.ku == (30.0,) * 3
    assert g.gamma == (0.5,) * 3 and g.gamma_e2 == (1.0,) * 3 and g.lam == (0.1,) * 3
    f = from_mapping(ts.TwoStepGains, load_preset("thesis-2step-flight")[1])
    assert f.k1 == 0.5 and f.k2 == (1e-4,) * 3 and f.kq == (240.0, 260.0, 8.0)  # 4.3.3
    assert f.ku == (16.0, 17.0, 600.0) and f.gamma == (1e-4,) * 3
    with pytest.raises(ParamError, match="'kp'"):
        ts.build(VEH, {"kp": 1.0}, ControllerOptions())
    with pytest.raises(ParamError, match="eps2"):
        ts.build(VEH, {"eps2": [0.5, 0.5, 0.5]}, ControllerOptions())  # scalar (4.86)
    with pytest.raises(ParamError, match="kq"):
        ts.build(VEH, {"kq": [1.0, -1.0, 1.0]}, ControllerOptions())
    with pytest.raises(ParamError, match="inertia_band"):
        ts.build(VEH, {"inertia_band": [2.0, 1.0]}, ControllerOptions())
    with pytest.raises(ParamError, match="max_tilt_deg"):
        _ctrl(max_tilt_deg=95.0)
    with pytest.raises(ParamError, match="derivatives"):
        _ctrl(derivatives="magic")


def test_registry_default_is_the_sampled_preset():
    c = build_controller("two-step", VEH)
    assert DEFAULT_PRESET[ControllerKind.TWO_STEP] == "2step-sampled"
    assert isinstance(c, Controller) and c.name == "two-step"
    assert c.gains.projection


# ------------------------------------------------------------------------------ the law


FORCE_ON = {"gamma_d": [3.0, 2.0, 4.0], "kappa_d": 0.7}  # the force extension, off its defaults


@pytest.mark.parametrize("force", [False, True])
def test_fast_path_equals_numpy_reference(force):
    """The jit kernel against the thesis's matrix forms with omega_alpha' by complex step;
    with the force extension (docs/force-disturbance.md) too, d^ inside its band."""
    rng = np.random.default_rng(0)
    for preset in ("thesis-2step-sim", "thesis-2step-flight", "2step-sampled", "2step-sampled+force"):
        if preset.endswith("+force") and not force:
            continue
        over = FORCE_ON if force and not preset.endswith("+force") else {}
        c = build_controller("two-step", VEH, preset, ControllerOptions(max_tilt_deg=89.0), overrides=over)
        assert c.n_theta == (9 if force else 6)
        n = 0
        for _ in range(30):
            stt, ref = _rand_state(rng), _rand_ref(rng)
            th = c.theta0 * (1 + 0.3 * rng.uniform(-1, 1, size=c.n_theta))
            if force:
                th[6:9] = rng.uniform(-0.5, 0.5, size=3) * c.gains.d_max  # inside: no projection
            out, thd = c.law(0.0, stt, ref, th)
            if out.internals["tilt_limited"] or out.internals["assumption1_guard"]:
                continue  # the reference is the thesis form without limits
            n += 1
            r = ts.reference_law(c.gains, M, G, stt, ref, th)
            scale = 1.0 + np.abs(r["omega_alpha_dot"]).max()
            np.testing.assert_allclose(out.internals["omega_alpha"], r["omega_alpha"], atol=1e-11)
            np.testing.assert_allclose(out.internals["omega_alpha_dot"], r["omega_alpha_dot"], atol=1e-11 * scale)
            np.testing.assert_allclose(out.torque_nm, r["tau"], atol=1e-12 * scale)
            np.testing.assert_allclose(thd, r["theta_dot"], atol=1e-9 * (1 + np.abs(r["theta_dot"]).max()))
            np.testing.assert_allclose(out.q_d, r["q_d"], atol=1e-13)
            np.testing.assert_allclose(out.internals["q_e"], r["q_e"], atol=1e-13)
            np.testing.assert_allclose(out.mu_d_m_s2, r["mu_d"], atol=1e-12)
            assert out.thrust_n == pytest.approx(r["thrust_n"], abs=1e-12)
            # (A.23) holds at the law's own Q_d and T: mu_d - mu = W^T q_e
            mu = G * E3 - out.thrust_n / M * R_bi(stt.q) @ E3
            np.testing.assert_allclose(r["mu_d"] - mu, r["W"].T @ r["q_e"][1:], atol=1e-12)
        assert n >= 20


def _trajectory(c, x0, ref_fn, dt, n, thrust_n=None):
    """RK4 of the ideal model (4.1)-(4.4) with the law's wrench; law evaluated at each stage."""
    theta = c.theta0.copy()

    def f(t, x):
        s = VehicleState(t, x[0:3], x[3:6], x[6:10] / np.linalg.norm(x[6:10]), x[10:13])
        o = c.evaluate(t, s, ref_fn(t), theta, thrust_n)
        q, w = s.q, s.omega_rad_s
        xd = np.empty(13)
        xd[0:3] = x[3:6]
        xd[3:6] = G * E3 - o["thrust_n"][0] / M * R_bi(q) @ E3
        xd[6] = -0.5 * q[1:] @ w
        xd[7:10] = 0.5 * (q[0] * w + np.cross(q[1:], w))
        I = VEH.inertia
        xd[10:13] = (-np.cross(w, I * w) + o["torque_nm"][0]) / I
        return xd, o

    xs, outs, t, x = [], [], 0.0, x0.copy()
    for _ in range(n):
        k1, o = f(t, x)
        xs.append(x.copy())
        outs.append(o)
        k2, _ = f(t + dt / 2, x + dt / 2 * k1)
        k3, _ = f(t + dt / 2, x + dt / 2 * k2)
        k4, _ = f(t + dt, x + dt * k3)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        t += dt
    return np.array(xs), np.concatenate(outs)  # the kernel's output records, one per step


def _circle(t, R=0.8, w=1.2, yaw_rate=0.4):
    c, s = math.cos(w * t), math.sin(w * t)
    return ReferenceSample(t, np.array([R * c, R * s, -1.0]), np.array([-R * w * s, R * w * c, 0.0]),
                           np.array([-R * w * w * c, -R * w * w * s, 0.0]),
                           np.array([R * w ** 3 * s, -R * w ** 3 * c, 0.0]),
                           np.array([R * w ** 4 * c, R * w ** 4 * s, 0.0]),
                           0.3 + yaw_rate * t, yaw_rate, 0.0)


@pytest.mark.parametrize("preset,opts,thrust", [
    ("thesis-2step-flight", {}, None),
    ("2step-sampled", {}, None),
    ("2step-sampled", {"yaw_mode": "setpoint"}, None),
    ("2step-sampled", {"yaw_mode": "setpoint"}, 0.526 * 9.81 * 1.02),  # thrust from outside
    ("2step-sampled", {"max_tilt_deg": 8.0}, None),  # tilt limit active most of the time
])
def test_exact_derivatives_against_finite_differences_along_a_trajectory(preset, opts, thrust):
    c = _ctrl(preset, **opts)
    x0 = np.zeros(13)
    x0[0:3] = _circle(0.0).p + [0.3, -0.2, 0.1]
    x0[6:10] = [1.0, 0.0, 0.0, 0.0]
    dt = 1e-3 if preset == "2step-sampled" else 1e-4  # the published gains are stiff
    xs, outs = _trajectory(c, x0, _circle, dt, 400, thrust)
    wa = outs["omega_alpha"]
    wad = outs["omega_alpha_dot"]
    fd = (wa[2:] - wa[:-2]) / (2 * dt)
    # compare where the tilt limit does not switch between neighbours (a kink there)
    tl = outs["tilt_limited"]
    same = (tl[2:] == tl[1:-1]) & (tl[:-2] == tl[1:-1])
    assert same.sum() > 300
    if opts.get("max_tilt_deg"):
        assert tl.mean() > 0.3  # the limit really acted
    err = np.abs(fd - wad[1:-1])[same]
    assert err.max() < 2.5e-4 * (1 + np.abs(wad).max()), err.max()


def test_filtered_derivative_tracks_the_exact_one_on_a_smooth_path():
    exact = _ctrl("2step-sampled")
    filt = _ctrl("2step-sampled", derivatives="filtered")
    x0 = np.zeros(13)
    x0[0:3] = _circle(0.0).p
    x0[6:10] = [1.0, 0.0, 0.0, 0.0]
    xs, outs = _trajectory(exact, x0, _circle, 2.5e-3, 800)
    wad_f = []
    for k, x in enumerate(xs):
        s = VehicleState(k * 2.5e-3, x[0:3], x[3:6], x[6:10], x[10:13])
        o = filt.step(s.t_s, s, _circle(s.t_s), 2.5e-3)
        wad_f.append(o.internals["omega_alpha_dot"])
    wad_f = np.array(wad_f)[400:]
    wad_e = outs["omega_alpha_dot"][400:]
    # a first-order filter of 20 ms lags, so compare loosely
    assert np.abs(wad_f - wad_e).max() < 0.2 * np.abs(wad_e).max() + 0.05


# ------------------------------------------------------------------------------ protocol


def test_law_is_pure_step_adapts_and_no_adapt_freezes():
    rng = np.random.default_rng(1)
    c = _ctrl("2step-sampled")
    stt, ref = _rand_state(rng), _rand_ref(rng)
    th = c.theta.copy()
    o1, d1 = c.law(0.0, stt, ref, th)
    o2, d2 = c.law(0.0, stt, ref, th)
    assert np.array_equal(th, c.theta) and np.array_equal(d1, d2)
    assert np.array_equal(o1.torque_nm, o2.torque_nm)
    assert np.any(d1 != 0)
    c.step(0.0, stt, ref, 0.01)
    np.testing.assert_allclose(c.theta, c.project(th + 0.01 * d1))
    c.reset(stt, ref)
    assert np.array_equal(c.theta, c.theta0)
    frozen = _ctrl("2step-sampled", adapt=False)
    _, d = frozen.law(0.0, stt, ref, frozen.theta)
    assert np.all(d == 0)
    for _ in range(10):
        frozen.step(0.0, stt, ref, 0.01)
    assert np.array_equal(frozen.theta, frozen.theta0)
    out = c.step(0.0, stt, ref, 0.01)
    for key in ("e1", "e2", "q_e", "omega_e", "omega_alpha", "delta_hat", "I_hat"):
        assert key in out.internals
    c.true_inertia = VEH.inertia
    before = c.theta.copy()
    out = c.step(0.0, stt, ref, 0.01)
    assert out.internals["V"] == pytest.approx(c.lyapunov(stt, ref, before, VEH.inertia), rel=1e-12)
    np.testing.assert_array_equal(out.internals["I_hat"], before[3:])


def test_projection_bounds_theta():
    c = _ctrl("2step-sampled")
    lo, hi = c.gains.inertia_band
    th = np.array([9.0, -9.0, 0.1, 1.0, 1e-9, 0.01])
    p = c.project(th)
    assert np.all(np.abs(p[:3]) <= c.gains.delta_max)
    np.testing.assert_allclose(p[3:], np.clip(th[3:], lo * VEH.inertia, hi * VEH.inertia))
    p = c.project(np.array([math.nan, 0, 0, math.inf, 0.01, 0.01]))
    assert np.all(np.isfinite(p)) and p[0] == c.theta0[0] and p[3] == c.theta0[3]
    # the thesis presets have no band, but I^ stays positive
    t = _ctrl("thesis-2step-sim")
    p = t.project(np.array([50.0, 0, 0, 10.0, -1.0, 0.01]))
    assert p[0] == 50.0 and p[3] == 10.0 and p[4] == ts.I_HAT_MIN


def test_max_tilt_limits_q_d():
    c = _ctrl("thesis-2step-sim", max_tilt_deg=30.0)
    stt = VehicleState.hover(0.0, (0.0, 0.0, 0.0))
    z = np.zeros(3)
    ref = ReferenceSample(0.0, np.array([20.0, -10.0, 0.0]), np.array([10.0, -5.0, 0.0]), z, z, z)
    out, _ = c.law(0.0, stt, ref, c.theta)
    b3 = R_bi(out.q_d) @ E3
    assert math.degrees(math.acos(b3[2])) == pytest.approx(30.0, abs=1e-9)
    assert out.internals["tilt_limited"] == 1.0


def test_thrust_from_outside_shapes_only_horizontal():
    rng = np.random.default_rng(3)
    c = _ctrl("2step-sampled", max_tilt_deg=40.0)
    for _ in range(20):
        stt, ref = _rand_state(rng, perr=0.5, verr=0.3), _rand_ref(rng, 0.2)
        T = rng.uniform(4.0, 7.0)
        out, _ = c.law(0.0, stt, ref, c.theta, thrust_n=T)
        assert out.thrust_n == T
        f = T / M * R_bi(out.q_d) @ E3
        if out.internals["tilt_limited"] == 0.0:
            np.testing.assert_allclose(-f[:2], out.mu_d_m_s2[:2], atol=1e-12)
    out, _ = c.law(0.0, stt, ref, c.theta, thrust_n=0.0)
    assert out.thrust_n == 0.0 and np.all(np.isfinite(out.torque_nm))
    np.testing.assert_allclose(out.q_d, [1, 0, 0, 0])
    out, _ = c.law(0.0, stt, ref, c.theta, thrust_n=-3.0)
    assert out.thrust_n == 0.0 and out.internals["thrust_floor"] == 1.0
    np.testing.assert_allclose(out.q_d, [1, 0, 0, 0])


# ------------------------------------------------------------------------------ no NaN ever


def test_invalid_input_gives_safe_output_and_flag():
    c = _ctrl("2step-sampled")
    ref = ReferenceSample.hold(0.0, (0.0, 0.0, -1.0))
    good = VehicleState.hover(0.0, (0.0, 0.0, -1.0))
    bads = [
        VehicleState(0.0, np.array([math.nan, 0, 0]), good.v_ned_m_s, good.q, good.omega_rad_s),
        VehicleState(0.0, good.p_ned_m, good.v_ned_m_s, np.array([math.inf, 0, 0, 0]), good.omega_rad_s),
        VehicleState(0.0, good.p_ned_m, good.v_ned_m_s, np.zeros(4), good.omega_rad_s),
        VehicleState(0.0, good.p_ned_m, good.v_ned_m_s, good.q, np.array([0, -math.inf, 0])),
    ]
    th0 = c.theta.copy()
    for s in bads:
        out = c.step(0.0, s, ref, 0.01)
        assert out.internals["invalid_input"] == 1.0
        assert out.thrust_n == pytest.approx(M * G)
        assert np.all(out.torque_nm == 0) and np.allclose(out.q_d, [1, 0, 0, 0])
    assert np.array_equal(c.theta, th0)  # a bad sample does not move theta
    out = c.step(0.0, good, ReferenceSample(0.0, np.full(3, math.nan), *np.zeros((4, 3))), 0.01)
    assert out.internals["invalid_input"] == 1.0
    out = c.step(0.0, good, ref, 0.01, thrust_n=math.nan)
    assert out.internals["invalid_input"] == 1.0 and out.thrust_n == pytest.approx(M * G)
    out, d = c.law(0.0, good, ref, np.full(6, math.nan))
    assert out.internals["invalid_input"] == 1.0 and np.all(d == 0)


big = st.floats(-1e4, 1e4, allow_nan=False, allow_infinity=False)


@settings(max_examples=300, deadline=None)
@given(st.lists(big, min_size=9, max_size=9), st.lists(st.floats(-1, 1), min_size=4, max_size=4),
       st.lists(st.floats(-50, 50), min_size=3, max_size=3), st.lists(big, min_size=15, max_size=15),
       st.one_of(st.none(), st.floats(0.0, 1e6)), st.sampled_from(["thesis-2step-sim", "2step-sampled"]),
       st.booleans(), st.floats(-10, 10))
def test_outputs_always_finite(pv, q, w, r, thrust, preset, yaw, psi):
    c = _ctrl(preset, yaw_mode="setpoint" if yaw else "thesis")
    stt = VehicleState(0.0, np.array(pv[0:3]), np.array(pv[3:6]), np.array(q), np.array(w))
    ref = ReferenceSample(0.0, *np.array(r).reshape(5, 3), yaw_rad=psi, yaw_rate_rad_s=0.3)
    out, d = c.law(0.0, stt, ref, c.theta, thrust)
    for v in (out.thrust_n, out.torque_nm, out.q_d, out.omega_cmd_rad_s, out.mu_d_m_s2, d):
        assert np.all(np.isfinite(v))
    for v in out.internals.values():
        assert np.all(np.isfinite(v))


# ------------------------------------------------------------------------------ closed loop


@pytest.mark.parametrize("rate", [50.0, 100.0, 400.0])
def test_sampled_preset_step_is_stable_and_bounded(rate):
    from sitl_ctl.sim.closed_loop import SimConfig, simulate

    r = simulate(SimConfig(controller="two-step", preset="2step-sampled", reference="hover", duration_s=10.0,
                           control_hz=rate, physics_hz=rate * max(1, round(1000 / rate)),
                           initial_offset_ned_m=(1.0, -1.0, 0.5), sensor_noise=False))
    s = r.summary
    assert not s["diverged"] and s["final_position_error_m"] < 0.01
    ih = r.arrays["ctl.I_hat"]
    assert np.all(ih <= 4.0 * VEH.inertia * (1 + 1e-12)) and np.all(ih >= 0.5 * VEH.inertia * (1 - 1e-12))


def test_sampled_preset_inertia_jump_section_4_4():
    """4.4: inertia (6.47e-3, 6.47e-3, 12.75e-3) -> (0.07, 0.07, 0.12) on a circle at 100 Hz.
    With adaptation the loop stays bounded and converges; without it (same gains) it does not
    hold the path (measured: metres of error, > 90 deg tilt)."""
    from sitl_ctl.sim.closed_loop import SimConfig, simulate

    def run(adapt):
        return simulate(SimConfig(controller="two-step", preset="2step-sampled", reference="circle",
                                  duration_s=20.0, control_hz=100.0, inertia_change=(5.0, 0.07, 0.07, 0.12),
                                  options=ControllerOptions(adapt=adapt), sensor_noise=False))

    a = run(True)
    assert not a.summary["diverged"]
    assert a.summary["max_position_error_m"] < 0.05 and a.summary["final_position_error_m"] < 0.01
    n = run(False)
    assert n.summary["max_position_error_m"] > 10 * a.summary["max_position_error_m"]


def test_sampled_preset_with_noisy_states_stays_bounded():
    """100 Hz ZOH on the model with noise on every state the controller sees (2 cm, 5 cm/s,
    ~0.5 deg, 0.02 rad/s), circle, inertia jump to (0.07, 0.07, 0.12) at 10 s. Noise keeps
    omega_e away from zero, so I^_x, I^_y ratchet to the top of the band (I^' ~ (Ku + 1/2)
    omega_e^2 / lambda >= 0, (4.119)); the band holds them and the loop stays bounded."""
    from sitl_ctl.control.reference import make_reference
    from sitl_ctl.model.dynamics import Plant, hover_state

    rng = np.random.default_rng(0)
    c = build_controller("two-step", VEH, "2step-sampled")
    ref = make_reference("circle")
    plant = Plant(VEH, hover_state(ref.sample(0.0).p))
    rate, ns = 100.0, 10
    dt = 1.0 / rate
    errs = []
    for k in range(int(20 * rate)):
        t = k * dt
        if k == int(10 * rate):
            plant.set_inertia((0.07, 0.07, 0.12))
        x = plant.x
        qn = qmul(x[6:10], q_from_axis_angle(rng.normal(size=3), math.radians(0.5) * abs(rng.normal())))
        s = VehicleState(t, x[0:3] + rng.normal(size=3) * 0.02, x[3:6] + rng.normal(size=3) * 0.05, qn,
                         x[10:13] + rng.normal(size=3) * 0.02)
        r = ref.sample(t)
        o = c.step(t, s, r, dt)
        thrust = min(max(o.thrust_n, 0.0), VEH.max_thrust_n)
        plant.step_wrench(dt / ns, thrust, np.clip(o.torque_nm, -0.5, 0.5), None, n_steps=ns)
        errs.append(np.linalg.norm(plant.x[0:3] - r.p))
        assert np.all(np.isfinite(plant.x))
    errs = np.array(errs)
    assert errs.max() < 0.1 and np.sqrt(np.mean(errs[1200:] ** 2)) < 0.03
    hi = c.gains.inertia_band[1] * VEH.inertia
    assert np.all(c.theta[3:] <= hi * (1 + 1e-12))
    assert np.all(c.theta[3:5] > 0.9 * hi[:2])  # at the top of the band, as the docstring says
