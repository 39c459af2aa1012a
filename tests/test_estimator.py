"""StateEstimator (estimator.py): the state the controllers see, its ages, and the anchor.

Truth is synthetic and seeded (sitl_ctl.estimation.synthetic + the sensor models).
"""
import dataclasses
import math

import numpy as np
import pytest

from sitl_ctl import geo
from sitl_ctl.estimation.ecf import EcfParams
from sitl_ctl.estimation.estimator import EstimatorKind, EstimatorParams, StateEstimator, bench_estimator
from sitl_ctl.estimation.gps import GpsFilterParams, rc_alpha
from sitl_ctl.estimation.synthetic import quad_figure8, sensor_run, truth_state
from sitl_ctl.frames import R_ib, q_log, qerr, qmul
from sitl_ctl.model.sensors import SensorModel, SensorParams
from sitl_ctl.params import ParamError
from sitl_ctl.records import AttitudeSample, GpsSample, ImuSample, LocalPositionSample, MagSample

SP = SensorParams()
DISPATCH = {ImuSample: "on_imu", MagSample: "on_mag", GpsSample: "on_gps"}


def feed(est, samples):
    for s in samples:
        getattr(est, DISPATCH[type(s)])(s)


def att_err_deg(q_true, q_est):
    return math.degrees(np.linalg.norm(q_log(qerr(q_true, q_est))))


def rms(x):
    return float(np.sqrt(np.mean(np.square(x))))


def test_kinds():
    assert EstimatorKind("truth") is EstimatorKind.TRUTH and EstimatorKind("ecf") is EstimatorKind.ECF
    assert StateEstimator("truth").kind is EstimatorKind.TRUTH
    with pytest.raises(ParamError, match="kalman"):
        StateEstimator("kalman")


def test_truth_pass_through_and_ages():
    est = StateEstimator(EstimatorKind.TRUTH)
    assert not est.ready
    s0 = est.state(0.0)
    assert s0.ages_s == {"local_position": math.inf, "attitude": math.inf}
    q = np.array([0.9, 0.1, -0.3, 0.2])
    q /= np.linalg.norm(q)
    assert est.on_local_position(LocalPositionSample(1.0, np.array([1.0, 2, 3]), np.array([0.1, 0.2, 0.3])))
    assert est.on_attitude(AttitudeSample(1.5, q, np.array([0.01, 0.02, 0.03])))
    s = est.state(2.0)
    assert est.ready
    np.testing.assert_array_equal(s.p_ned_m, [1, 2, 3])
    np.testing.assert_array_equal(s.v_ned_m_s, [0.1, 0.2, 0.3])
    np.testing.assert_allclose(s.q, q)
    np.testing.assert_array_equal(s.omega_rad_s, [0.01, 0.02, 0.03])
    assert s.ages_s == {"local_position": 1.0, "attitude": 0.5}
    # bad truth is rejected and counted, the last good one kept
    assert not est.on_attitude(AttitudeSample(3.0, np.array([np.nan, 0, 0, 1.0]), np.zeros(3)))
    assert not est.on_attitude(AttitudeSample(3.0, np.array([2.0, 0, 0, 0]), np.zeros(3)))
    assert not est.on_local_position(LocalPositionSample(3.0, np.array([np.inf, 0, 0]), np.zeros(3)))
    assert est.rejected["attitude"] == 2 and est.rejected["local_position"] == 1
    np.testing.assert_allclose(est.state(3.0).q, q)
    # the state's arrays are the estimator's copies: writing them changes nothing inside
    s.p_ned_m[0] = 99.0
    assert est.state(3.0).p_ned_m[0] == 1.0


def run_pipeline(kind, duration_s, sp=SP, seed=0, v_ned=(1.0, -0.5, 0.0), params=None, gps_until_s=math.inf,
                 physics_dt=1e-3, every=10):
    """Sensors at their rates on an attitude trajectory moving at constant velocity."""
    # the estimator looks the field up in the WMM at home, on the simulated world's date
    est = StateEstimator("ecf", dataclasses.replace(params or EstimatorParams(), mag_year=sp.mag_year), home=sp.home)
    sm = SensorModel(sp, np.random.default_rng(seed))
    v = np.asarray(v_ned, float)
    rows = []
    for k in range(int(round(duration_s / physics_dt))):
        t = k * physics_dt
        x = truth_state(t, kind)
        x[0:3], x[3:6] = v * t, v
        for s in sm.poll(t, x, np.zeros(3)):
            if isinstance(s, GpsSample) and t > gps_until_s:
                continue
            feed(est, [s])
        if k % every == 0 and est.ready:
            rows.append((t, x.copy(), est.state(t)))
    return est, sm, rows


def test_ecf_pipeline_attitude_position_omega_and_ages():
    # [27]'s form (accelerometer as gravity): this attitude-only truth satisfies its
    # assumption, and the brief's 1 deg holds through the whole pipeline
    _, _, rows_plain = run_pipeline("figure8", 12.0, seed=1, params=EstimatorParams(gravity_aiding=False))
    assert rms([att_err_deg(x[6:10], s.q) for t, x, s in rows_plain if t > 5.0]) < 1.0
    # default, GPS-aided gravity: its noise is the GPS velocity's, sigma_v sqrt 2 / T per
    # fix-to-fix acceleration, through the matched RC low-pass (variance alpha / (2 - alpha)),
    # per horizontal axis; plus the accelerometer-bias bound of test_ecf.py
    est, sm, rows = run_pipeline("figure8", 12.0, seed=1)
    late = [(t, x, s) for t, x, s in rows if t > 5.0]
    T = 1.0 / SP.gps_rate_hz
    a_aid = rc_alpha(T, 1.0 / (2 * math.pi * est.params.aid_cutoff_hz))
    sig_ga = math.sqrt(2) * SP.gps_vel_noise_std_m_s[0] / T * math.sqrt(a_aid / (2 - a_aid))
    sig_dir = math.degrees(sig_ga / 9.81) * math.sqrt(2)
    eps_a = math.degrees(math.atan(math.hypot(*SP.accel_bias_m_s2[:2]) / 9.81))
    tan_i = SP.field_ned_gauss[2] / math.hypot(*SP.field_ned_gauss[:2])
    e_aided = rms([att_err_deg(x[6:10], s.q) for _, x, s in late])
    print(f"pipeline attitude RMS: plain [27] {rms([att_err_deg(x[6:10], s.q) for t, x, s in rows_plain if t > 5.0]):.3f} deg, "
          f"GPS-aided {e_aided:.3f} deg (bound {sig_dir + eps_a * (1 + tan_i):.2f})")
    assert e_aided < sig_dir + eps_a * (1 + tan_i)
    # omega = gyro - b̂ of the latest IMU sample
    s = est.state(12.0)
    np.testing.assert_allclose(s.omega_rad_s, est.ecf.gyro - est.gyro_bias_rad_s)
    # and close to the true rate at the last IMU sample: noise (5 sigma) plus the bias error
    w_true = truth_state(est.ecf.t_imu_s, "figure8")[10:13]
    b_err = np.linalg.norm(sm.gyro_bias_rad_s - est.gyro_bias_rad_s)
    assert np.linalg.norm(s.omega_rad_s - w_true) < 5 * math.sqrt(3) * SP.gyro_noise_std_rad_s + b_err + 1e-9
    # position: the filtered noise sigma sqrt(alpha / (2 - alpha)) per axis plus the ramp lag
    a = rc_alpha(1.0 / SP.gps_rate_hz, est.params.gps.rc_s)
    sig_f = np.array(SP.gps_pos_noise_std_m) * math.sqrt(a / (2 - a))
    lag = (1 - a) * 1.118 / SP.gps_rate_hz / a  # |v| = 1.118 m/s
    perr = [np.linalg.norm(s.p_ned_m - x[0:3]) for _, x, s in late]
    assert rms(perr) < 2 * np.linalg.norm(sig_f) + lag
    # ages: each input within its period (+ the GPS latency: t_s is the fix epoch)
    for _, _, s in late:
        assert set(s.ages_s) == {"imu", "mag", "gps"}
        assert 0 <= s.ages_s["imu"] < 1 / SP.imu_rate_hz + 1e-3
        assert 0 <= s.ages_s["mag"] < 1 / SP.mag_rate_hz + 1e-3
        assert SP.gps_latency_s - 1e-9 <= s.ages_s["gps"] < SP.gps_latency_s + 1 / SP.gps_rate_hz + 1e-3
    assert all(v == 0 for v in est.rejected.values())


def test_stale_gps_is_known_and_propagation_is_bounded():
    sp = SP.noiseless()
    est, sm, rows = run_pipeline("hover", 4.0, sp=sp, gps_until_s=2.0)
    t_fix = est.gps.t_fix_s
    s = est.state(4.0)
    assert s.ages_s["gps"] == pytest.approx(4.0 - t_fix)
    assert s.ages_s["gps"] > 1.5  # stale, and the caller can see it
    # propagated along V for at most propagate_max_s, then held
    np.testing.assert_allclose(s.p_ned_m, est.gps.p_ned_m + est.gps.v_ned_m_s * est.params.propagate_max_s)
    np.testing.assert_allclose(est.state(10.0).p_ned_m, s.p_ned_m)


def test_propagation_between_fixes_removes_the_sawtooth():
    sp = SP.noiseless()
    v = np.array([2.0, 1.0, 0.0])
    _, _, rows_p = run_pipeline("hover", 10.0, sp=sp, v_ned=v, every=2)
    _, _, rows_h = run_pipeline("hover", 10.0, sp=sp, v_ned=v, every=2,
                                params=EstimatorParams(propagate_position=False))
    _, _, rows_l = run_pipeline("hover", 10.0, sp=sp, v_ned=v, every=2,
                                params=EstimatorParams(gps=GpsFilterParams(velocity_feedforward=False)))
    e_p = np.array([np.linalg.norm(s.p_ned_m - x[0:3]) for t, x, s in rows_p if t > 8])
    e_h = np.array([np.linalg.norm(s.p_ned_m - x[0:3]) for t, x, s in rows_h if t > 8])
    e_l = np.array([np.linalg.norm(s.p_ned_m - x[0:3]) for t, x, s in rows_l if t > 8])
    # the receiver's velocity carries the low-pass and the propagation: no lag at a steady velocity
    assert e_p.max() < 1e-5
    # the plain RC low-pass: the ramp lag, constant: (1 - alpha) |v| T / alpha
    a = rc_alpha(1.0 / sp.gps_rate_hz, EstimatorParams().gps.rc_s)
    # (after the filter's own start transient (1 - alpha)^k has died out)
    np.testing.assert_allclose(e_l, (1 - a) * np.linalg.norm(v) / sp.gps_rate_hz / a, atol=1e-5)
    # held: grows by |v| (latency + up to one GPS period)
    assert e_h.max() > e_p.max() + np.linalg.norm(v) * (sp.gps_latency_s + 0.9 / sp.gps_rate_hz)


@pytest.mark.slow
def test_velocity_between_fixes_follows_the_accelerometer():
    """A figure-8 flown by the thesis's model (accelerating all the time): between fixes V is
    the fix's plus the accelerometer's change since its epoch, not the fix's held (which is
    the GPS latency plus up to a fix period old)."""
    kw = dict(amp_x_m=2.0, amp_y_m=1.0, omega_rad_s=0.5)
    ev = {}
    for name, params in {"propagated": EstimatorParams(), "held": EstimatorParams(propagate_velocity=False)}.items():
        est = StateEstimator("ecf", dataclasses.replace(params, mag_year=SP.mag_year), home=SP.home)
        sm = SensorModel(SP, np.random.default_rng(4))
        errs = []
        for k in range(int(12 * SP.imu_rate_hz)):
            t = k / SP.imu_rate_hz
            x, a = quad_figure8(t, **kw)
            feed(est, sm.poll(t, x, a))
            if t > 6.0 and k % 4 == 0:
                errs.append(np.linalg.norm(est.state(t).v_ned_m_s - x[3:6]))
        ev[name] = rms(errs)
    print(f"velocity error rms (m/s): {ev}")
    assert ev["propagated"] < 0.5 * ev["held"]


def test_bad_input_counted_through_the_estimator():
    est, sm, rows = run_pipeline("hover", 2.0, seed=2)
    q0 = est.state(2.0).q
    t = 2.0
    est.on_imu(ImuSample(t + 0.0025, np.array([np.nan, 0, 0]), np.array([0, 0, -9.81])))
    est.on_imu(ImuSample(t + 0.005, np.zeros(3), np.zeros(3)))  # accel 0: gyro only
    est.on_imu(ImuSample(t + 0.0075, np.zeros(3), np.array([0, 0, -981.0])))  # 100 g
    est.on_mag(MagSample(t + 0.008, np.zeros(3)))
    est.on_gps(GpsSample(t + 0.01, float("nan"), 0.0, 0.0, None))
    r = est.rejected
    assert r["gyro"] == 1 and r["accel"] == 2 and r["mag"] == 1 and r["gps_invalid"] == 1
    s = est.state(t + 0.01)
    assert all(np.all(np.isfinite(a)) for a in (s.p_ned_m, s.v_ned_m_s, s.q, s.omega_rad_s))
    assert att_err_deg(q0, s.q) < 0.05


def test_inputs_of_the_other_kind_are_ignored():
    est = StateEstimator("ecf")
    assert not est.on_attitude(AttitudeSample(0.0, np.array([1.0, 0, 0, 0]), np.zeros(3)))
    tr = StateEstimator("truth")
    assert not tr.on_imu(ImuSample(0.0, np.zeros(3), np.array([0, 0, -9.81])))


# --- the anchor: ahrs's Mahony on the same data -------------------------------------------

def _p_ned_from_ahrs(field_ned):
    """ahrs works in ENU with north = magnetic north (its reference is [0, |h_xy|, h_z]):
    Q_ned = P ⊙ Q_ahrs, P = Rz(declination) ⊙ (180 deg about (1,1,0)/sqrt 2, ENU -> NED)."""
    d = math.atan2(field_ned[1], field_ned[0])
    return qmul(np.array([math.cos(d / 2), 0, 0, math.sin(d / 2)]), np.array([0.0, 1 / math.sqrt(2), 1 / math.sqrt(2), 0.0]))


def ours_and_ahrs(kind, sp, seed, duration_s=20.0, settle_s=5.0):
    """RMS and max attitude error (deg) after settle_s: ours (default, full-vector mode), ahrs.

    Same samples for all (magnetometer with every IMU sample, as ahrs's updateMARG needs),
    same gains ([27]'s k_P = 1, k_I = 0.3, ahrs's defaults too), same start: ahrs is given
    our TRIAD attitude as q0 (its own am2q divides by q0 and returns NaN at heading 180 deg,
    where the figure-8 starts).
    """
    from ahrs.filters import Mahony

    from sitl_ctl.estimation.ecf import ExplicitComplementaryFilter
    from sitl_ctl.frames import qinv

    d = sensor_run(kind, duration_s, sp, np.random.default_rng(seed), mag_every_imu=True)
    keep = d["t"] >= settle_s
    out = {}
    q_start = None
    for mode in ("horizontal", "full"):
        f = ExplicitComplementaryFilter(EcfParams(mag_mode=mode, mag_field_ned=sp.field_ned_gauss))
        qs = np.empty_like(d["q_true"])
        for k, t in enumerate(d["t"]):
            f.update_mag(MagSample(t, d["mag"][k]))
            f.update_imu(ImuSample(t, d["gyro"][k], d["accel"][k]))
            qs[k] = f.q
            if k == 0 and q_start is None:
                q_start = f.q.copy()
        e = [att_err_deg(q, e) for q, e in zip(d["q_true"][keep], qs[keep])]
        out[mode] = (rms(e), max(e))
    P = _p_ned_from_ahrs(sp.field_ned_gauss)
    mah = Mahony(gyr=d["gyro"], acc=d["accel"], mag=d["mag"], frequency=sp.imu_rate_hz, k_P=1.0, k_I=0.3,
                 q0=qmul(qinv(P), q_start))
    qa = np.array([qmul(P, q) for q in mah.Q])
    e = [att_err_deg(q, e) for q, e in zip(d["q_true"][keep], qa[keep])]
    out["ahrs"] = (rms(e), max(e))
    return out


def test_ahrs_frame_mapping_is_right():
    pytest.importorskip("ahrs")
    out = ours_and_ahrs("figure8", SP.noiseless(), 0, duration_s=3.0, settle_s=0.0)
    assert out["ahrs"][1] < 0.2  # noiseless: only ahrs's own discretisation lag remains


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["hover", "figure8"])
def test_at_least_as_accurate_as_ahrs_mahony(kind):
    """Mean over seeds of the RMS error after 5 s. The error of both is dominated by the
    accelerometer bias turned into heading error by tan(inclination) = 3.5 (see test_ecf.py),
    not by the filters' numerics; noiseless, ours has no |omega| dt lag and ahrs's has."""
    pytest.importorskip("ahrs")
    runs = [ours_and_ahrs(kind, SP, s) for s in range(4)]
    m = {k: float(np.mean([r[k][0] for r in runs])) for k in ("horizontal", "full", "ahrs")}
    print(f"{kind}: attitude RMS over 4 seeds: ours (default, mag yaw-only) {m['horizontal']:.3f} deg, "
          f"ours (full-vector, [27]'s form) {m['full']:.3f} deg, ahrs Mahony {m['ahrs']:.3f} deg")
    assert m["horizontal"] <= m["ahrs"]
    assert m["full"] <= m["ahrs"]  # the same [27] form as ahrs's updateMARG
    clean = ours_and_ahrs(kind, SP.noiseless(), 0, duration_s=8.0, settle_s=0.0)
    print(f"{kind} noiseless max error: ours {clean['horizontal'][1]:.2e} deg, ahrs {clean['ahrs'][1]:.2e} deg")
    assert clean["horizontal"][1] <= clean["ahrs"][1] + 1e-9


# --- a quadrotor-consistent manoeuvre (a documented limitation of [27]'s assumption) -------

@pytest.mark.slow
def test_quadrotor_figure8_accelerometer_sees_thrust_only():
    """On (4.2) without drag the accelerometer reads -(T/m) e3 whatever the tilt, so [27]'s
    gravity direction pulls the estimate towards level while the vehicle accelerates. The
    GPS-aided gravity direction (the default) removes that; the per-sample compensation
    (accel_compensation) only reduces it."""
    kw = dict(amp_x_m=1.0, amp_y_m=0.5, omega_rad_s=0.5)  # the references' default figure-8
    sm_probe = SensorModel(SP.noiseless(), np.random.default_rng(0))
    x, a = quad_figure8(3.0, **kw)
    f = sm_probe.imu(3.0, x, a).accel_m_s2
    assert abs(f[0]) < 1e-6 and abs(f[1]) < 1e-6  # thrust only, along body z
    cases = {"plain": EstimatorParams(gravity_aiding=False),
             "compensated": EstimatorParams(gravity_aiding=False, accel_compensation=True),
             "aided": EstimatorParams()}
    tilt, total = {}, {}
    for name, params in cases.items():
        est = StateEstimator("ecf", dataclasses.replace(params, mag_year=SP.mag_year), home=SP.home)
        sm = SensorModel(SP, np.random.default_rng(3))
        errs, tots = [], []
        for k in range(int(20 * SP.imu_rate_hz)):
            t = k / SP.imu_rate_hz
            x, a = quad_figure8(t, **kw)
            feed(est, sm.poll(t, x, a))
            if t > 8.0 and k % 4 == 0:
                q_est = est.state(t).q
                errs.append(math.degrees(math.acos(min(1.0, R_ib(x[6:10])[:, 2] @ R_ib(q_est)[:, 2]))))
                tots.append(att_err_deg(x[6:10], q_est))
        tilt[name], total[name] = rms(errs), rms(tots)
    print("quadrotor figure-8 (tilt / total RMS, deg): "
          + ", ".join(f"{k} {tilt[k]:.2f} / {total[k]:.2f}" for k in cases))
    assert tilt["plain"] > 1.0  # the limitation is real
    assert tilt["compensated"] < tilt["plain"]
    assert tilt["aided"] < tilt["compensated"] and total["aided"] < 1.0


def test_bench_estimator_runs():
    out = bench_estimator(200)
    for k in ("ecf_update_imu_median_us", "ecf_kernel_median_us", "estimator_on_imu_median_us",
              "estimator_on_mag_median_us", "estimator_state_median_us"):
        assert math.isfinite(out[k]) and out[k] > 0
    with pytest.raises(ValueError):
        bench_estimator(5)


def test_aiding_falls_back_to_the_accelerometer_when_gps_is_stale():
    est, sm, rows = run_pipeline("hover", 10.0, seed=4, gps_until_s=2.0)
    # the last fix's error was held aid_hold_s after it arrived, then [27]'s term is back
    assert est.ecf._aid_until < 2.0 + est.params.aid_hold_s + 0.01
    late = [att_err_deg(x[6:10], s.q) for t, x, s in rows if t > 8.0]
    assert rms(late) < 1.0 and est.state(10.0).ages_s["gps"] > 7.5


def test_params_from_toml_tables():
    from sitl_ctl.params import from_mapping
    p = from_mapping(EstimatorParams, {"gravity_aiding": False, "ecf": {"k_p": 0.5, "mag_mode": "full"},
                                       "gps": {"cutoff_hz": 0.8}})
    assert not p.gravity_aiding and p.ecf.k_p == 0.5 and p.ecf.mag_mode == "full" and p.gps.cutoff_hz == 0.8
    for bad in ({"ecf": {"kp": 1.0}}, {"gps": {"cutoff_hz": -1.0}}, {"aid_cutoff_hz": 0.0}, {"propagate": True}):
        with pytest.raises(ParamError):
            from_mapping(EstimatorParams, bad)
