"""Explicit complementary filter ([27], ecf.py) against synthetic truth and its own reference.

Truth: smooth analytic attitude with exact body rates (sitl_ctl.estimation.synthetic), the
project's sensor models (seeded) with their default noise. Thresholds come from the
injected errors: the accelerometer bias b_a tilts the measured gravity by
eps_a = atan(|b_a,xy| / g), and the horizontal-mode magnetometer turns a tilt error eps into
a heading error up to eps tan(I) (I = field inclination, 73.9 deg at Thunder Bay: tan I = 3.5).
"""
import dataclasses
import math

import numpy as np
import pytest

from sitl_ctl.estimation import ecf as E
from sitl_ctl.estimation.synthetic import euler_and_rates, body_rates_from_euler, sensor_run, truth_state
from sitl_ctl.frames import R_ib, euler_to_q, q_log, qerr, qinv, qmul
from sitl_ctl.model.sensors import SensorParams
from sitl_ctl.records import ImuSample, MagSample

DEG = math.pi / 180.0
SP = SensorParams()
# These tests run the filter alone, on the sensor model's world: its field is configured, as a
# user without GPS would (the estimator's own WMM look-up is tested in test_magfield.py).
FIELD = SP.field_ned_gauss


def run_filter(data, params=None, settle_s=5.0):
    """Feed a sensor_run through the shell; return (total error deg (n,), tilt error deg (n,), filter)."""
    f = E.ExplicitComplementaryFilter(params or E.EcfParams(mag_field_ned=FIELD))
    mag_t, mag = data["mag_t"], data["mag"]
    j = 0
    err, tilt = np.full(len(data["t"]), np.nan), np.full(len(data["t"]), np.nan)
    for k, t in enumerate(data["t"]):
        while j < len(mag_t) and mag_t[j] <= t:
            f.update_mag(MagSample(mag_t[j], mag[j]))
            j += 1
        f.update_imu(ImuSample(t, data["gyro"][k], data["accel"][k]))
        if f.initialised:
            qt = data["q_true"][k]
            err[k] = np.linalg.norm(q_log(qerr(qt, f.q)))
            tilt[k] = math.acos(min(1.0, R_ib(qt)[:, 2] @ R_ib(f.q)[:, 2]))
    keep = data["t"] >= settle_s
    return np.degrees(err[keep]), np.degrees(tilt[keep]), f


def rms(x):
    return float(np.sqrt(np.mean(np.square(x))))


def accel_tilt_deg(sp=SP):
    return math.degrees(math.atan(math.hypot(*sp.accel_bias_m_s2[:2]) / 9.81))


TAN_I = math.tan(math.atan2(SP.field_ned_gauss[2], math.hypot(*SP.field_ned_gauss[:2])))


# --- the synthetic truth itself ---------------------------------------------------------

@pytest.mark.parametrize("kind", ["figure8", "tilt80", "roll80"])
def test_synthetic_rates_are_exact(kind):
    # omega = 2 Q^-1 ⊙ Q' (4.3), Q' by central differences (error ~ h^2)
    h = 1e-5
    for t in (0.3, 2.1, 7.7):
        q0, q1 = truth_state(t - h, kind)[6:10], truth_state(t + h, kind)[6:10]
        dq = (q1 - q0) / (2 * h)
        w = 2 * qmul(qinv(truth_state(t, kind)[6:10]), dq)
        np.testing.assert_allclose(w[1:], truth_state(t, kind)[10:13], atol=1e-8)


# --- kernel ---------------------------------------------------------------------------

def _kernel_args(rng, mode):
    q = euler_to_q(*rng.uniform(-1.4, 1.4, 3))
    b = rng.normal(scale=0.01, size=3)
    gyro = rng.normal(size=3)
    accel = R_ib(euler_to_q(*rng.uniform(-1.4, 1.4, 3))) @ np.array([0, 0, -9.81]) + rng.normal(scale=0.3, size=3)
    h = rng.normal(size=3)
    h /= np.linalg.norm(h)
    f0 = SP.mag_field_unit_ned
    a_c = rng.normal(scale=0.5, size=3)
    p = E.EcfParams()
    e_aid = rng.normal(scale=0.05, size=3)
    return (q, b, gyro, accel, 0.0025, a_c, h, True, mode, f0, 1.3, 0.4, 0.9, 0.7, p.bias_max_rad_s, 9.81, 0.5, 2.0, 0.1,
            e_aid, 0.6)


@pytest.mark.parametrize("mode", [E.MagMode.FULL, E.MagMode.HORIZONTAL])
def test_kernel_equals_numpy_reference(mode):
    rng = np.random.default_rng(0)
    for _ in range(50):
        args = _kernel_args(rng, int(mode))
        qk, bk, wk, fk = E.ecf_update(*args)
        qr, br, wr, fr = E.ecf_update_reference(*args)
        np.testing.assert_allclose(qk, qr, atol=1e-13)
        np.testing.assert_allclose(bk, br, atol=1e-15)
        np.testing.assert_allclose(wk, wr, atol=1e-13)
        assert fk == fr


def test_kernel_does_not_modify_inputs_and_keeps_unit_norm():
    rng = np.random.default_rng(1)
    args = _kernel_args(rng, 2)
    copies = [a.copy() if isinstance(a, np.ndarray) else a for a in args]
    q, b, w, flags = E.ecf_update(*args)
    for a, c in zip(args, copies):
        if isinstance(a, np.ndarray):
            np.testing.assert_array_equal(a, c)
    assert abs(np.linalg.norm(q) - 1.0) < 1e-15


def test_signs_correction_reduces_error_and_bias_law():
    # estimate rolled +5 deg from the truth (level); the accelerometer term must roll it back
    q_hat = euler_to_q(5 * DEG, 0, 0)
    accel = np.array([0, 0, -9.81])
    f0 = SP.mag_field_unit_ned
    args = (q_hat, np.zeros(3), np.zeros(3), accel, 0.01, np.zeros(3), f0, False, 2, f0,
            1.0, 0.3, 1.0, 1.0, 0.2, 9.81, 0.5, 2.0, 0.1, np.zeros(3), 0.0)
    q1, b1, w, _ = E.ecf_update(*args)
    assert w[0] < 0 and abs(w[0] - (-math.sin(5 * DEG))) < 1e-12  # |v x v̂| = sin(angle)
    assert q_log(q1)[0] < 5 * DEG
    np.testing.assert_allclose(b1, -0.3 * w * 0.01)  # b' = -k_I omega_mes (48c)
    # magnetometer (horizontal): estimate yawed +10 deg -> yaw-only correction of -sin(10 deg)
    q_hat = euler_to_q(0, 0, 10 * DEG)
    m_body = R_ib(np.array([1.0, 0, 0, 0])) @ f0  # truth level, heading 0
    h = E.mag_to_ned(q_hat, m_body)
    args = (q_hat, np.zeros(3), np.zeros(3), accel, 0.01, np.zeros(3), h, True, 2, f0,
            1.0, 0.3, 0.0, 1.0, 0.2, 9.81, 0.5, 2.0, 0.1, np.zeros(3), 0.0)
    _, _, w, _ = E.ecf_update(*args)
    np.testing.assert_allclose(w, [0, 0, -math.sin(10 * DEG)], atol=1e-12)


def test_bias_is_bounded():
    f0 = SP.mag_field_unit_ned
    b = np.array([0.199, -0.199, 0.0])
    args = (euler_to_q(0.5, 0, 0), b, np.zeros(3), np.array([0, 0, -9.81]), 0.1, np.zeros(3), f0, False, 2, f0,
            1.0, 50.0, 1.0, 1.0, 0.2, 9.81, 0.5, 2.0, 0.1, np.zeros(3), 0.0)
    _, b1, _, _ = E.ecf_update(*args)
    assert np.all(np.abs(b1) <= 0.2)


@pytest.mark.parametrize("euler", [(0, 0, 0), (0.3, -0.2, 3.1), (80 * DEG, 10 * DEG, -179 * DEG), (5 * DEG, 80 * DEG, 179.9 * DEG),
                                   (-2.5, 0.3, -1.0), (0.1, -1.5, 2.0)])
def test_triad_and_q_from_R_exact(euler):
    q = euler_to_q(*euler)
    q = -q if q[0] < 0 else q
    np.testing.assert_allclose(E.q_from_R_ib(R_ib(q)), q, atol=1e-12)
    f0 = SP.mag_field_unit_ned
    accel = R_ib(q) @ np.array([0, 0, -9.81])
    mag = R_ib(q) @ f0
    assert np.linalg.norm(q_log(qerr(q, E.triad_q(accel, mag, f0)))) < 1e-9
    q_acc = E.triad_q(accel, None, f0)  # no magnetometer: tilt right, heading north
    np.testing.assert_allclose(R_ib(q_acc)[:, 2], R_ib(q)[:, 2], atol=1e-9)


# --- accuracy against synthetic truth ---------------------------------------------------

@pytest.mark.parametrize("kind", ["hover", "figure8"])
def test_attitude_rms_under_1_deg_default_noise(kind):
    data = sensor_run(kind, 25.0, SP, np.random.default_rng(10))
    err, tilt, f = run_filter(data)
    eps_a = accel_tilt_deg()
    # tilt is set by the accelerometer: within its bias tilt plus the noise-driven part
    assert rms(tilt) < eps_a + 0.1
    # total: the brief's 1 deg, and the bound from the injected accelerometer bias
    assert rms(err) < 1.0
    assert rms(err) < eps_a * (1 + TAN_I) + 0.1
    assert f.rejected == {"imu_dt": 0, "gyro": 0, "accel": 0, "mag": 0}


@pytest.mark.parametrize("kind", ["hover", "figure8"])
def test_noiseless_error_is_discretisation_only(kind):
    data = sensor_run(kind, 12.0, SP.noiseless(), np.random.default_rng(0))
    err, _, _ = run_filter(data, settle_s=0.0)
    # trapezoid rate over dt = 2.5 ms: the error is O(|omega'| dt^2), far below 0.01 deg
    assert err.max() < 0.01


def test_gyro_bias_converges_to_injected_bias():
    b_true = (0.02, -0.015, 0.01)
    sp = dataclasses.replace(SP, gyro_bias_rad_s=b_true, gyro_bias_random_walk_rad_s_sqrt_s=0.0)
    data = sensor_run("figure8", 40.0, sp, np.random.default_rng(3))
    err, _, f = run_filter(data, settle_s=20.0)
    # 5 % of the injected bias: the accelerometer bias leaves a residual through the
    # ECF's integral (b̂ absorbs a rate that holds the biased equilibrium while moving)
    np.testing.assert_allclose(f.bias, b_true, atol=0.05 * np.linalg.norm(b_true))
    assert rms(err) < 1.0


@pytest.mark.parametrize("kind", ["tilt80", "roll80"])
def test_large_tilt_and_yaw_wrap(kind):
    # 80 deg of tilt with the heading turning through +-180 deg: no jump, no loss
    data = sensor_run(kind, 20.0, SP, np.random.default_rng(4))
    yaw = np.array([euler_and_rates(t, kind)[0][2] for t in data["t"]])
    wrapped = np.angle(np.exp(1j * yaw))
    assert np.any(np.abs(np.diff(wrapped)) > math.pi)  # the truth does cross +-180
    err, _, _ = run_filter(data, settle_s=2.0)
    # at 80 deg the accelerometer bias components across gravity change: bound with its norm
    bound = math.degrees(math.atan(np.linalg.norm(SP.accel_bias_m_s2) / 9.81)) * (1 + TAN_I) + 0.1
    assert rms(err) < bound and err.max() < bound + 0.5


def test_initialisation_from_first_samples():
    data = sensor_run("figure8", 0.5, SP, np.random.default_rng(5))
    f = E.ExplicitComplementaryFilter(E.EcfParams(mag_field_ned=FIELD))
    f.update_mag(MagSample(0.0, data["mag"][0]))
    f.update_imu(ImuSample(0.0, data["gyro"][0], data["accel"][0]))
    assert f.initialised
    # TRIAD from one noisy sample pair (gravity first): the accelerometer's direction error
    # (bias tilt + 3 sigma of one sample) also turns the heading by tan I; plus 3 sigma of
    # the magnetometer's horizontal direction
    e0 = math.degrees(np.linalg.norm(q_log(qerr(data["q_true"][0], f.q))))
    eps_acc = accel_tilt_deg() + math.degrees(3 * SP.accel_noise_std_m_s2 / 9.81)
    eps_mag = math.degrees(3 * SP.mag_noise_std_gauss / math.hypot(*SP.field_ned_gauss[:2]))
    assert e0 < eps_acc * (1 + TAN_I) + eps_mag


def test_waits_for_magnetometer_then_initialises_without():
    f = E.ExplicitComplementaryFilter(E.EcfParams(mag_field_ned=FIELD, init_wait_mag_s=0.1))
    acc = np.array([0, 0, -9.81])
    assert not f.update_imu(ImuSample(0.0, np.zeros(3), acc))
    assert not f.update_imu(ImuSample(0.05, np.zeros(3), acc)) and not f.initialised
    assert f.update_imu(ImuSample(0.11, np.zeros(3), acc)) and f.initialised
    assert f.rejected["accel"] == 0  # waiting is not a rejection


def test_mag_off_and_deweighted():
    sp = dataclasses.replace(SP, gyro_bias_rad_s=(0.0, 0.0, 0.02), gyro_bias_random_walk_rad_s_sqrt_s=0.0)
    data = sensor_run("hover", 10.0, sp, np.random.default_rng(6))
    _, tilt_off, f_off = run_filter(data, E.EcfParams(mag_field_ned=FIELD, mag_mode="off"), settle_s=3.0)
    err_on, _, _ = run_filter(data, settle_s=8.0)
    err_weak, _, _ = run_filter(data, E.EcfParams(mag_field_ned=FIELD, k_mag=0.2), settle_s=8.0)
    # off: roll/pitch still right, heading drifts with the z bias (0.02 rad/s * 10 s = 11 deg)
    assert rms(tilt_off) < accel_tilt_deg() + 0.1
    q_end = data["q_true"][-1]
    yaw_err_off = abs(math.degrees(q_log(qerr(q_end, f_off.q)) @ R_ib(q_end)[:, 2]))
    assert yaw_err_off > 5.0
    assert rms(err_on) < 1.0
    assert rms(err_on) < rms(err_weak) < yaw_err_off  # de-weighted: slower yaw correction


# --- bad input ------------------------------------------------------------------------

def test_bad_samples_rejected_counted_and_harmless():
    data = sensor_run("hover", 8.0, SP, np.random.default_rng(7), mag_every_imu=True)
    f = E.ExplicitComplementaryFilter(E.EcfParams(mag_field_ned=FIELD))
    g = 9.81
    bad_accels = [np.array([np.nan, 0, 0]), np.zeros(3), np.array([0, 0, -100 * g]), np.array([np.inf, 0, 0]),
                  np.array([0, 0, -0.3 * g])]
    n_bad_acc = n_bad_gyro = n_bad_mag = 0
    for k, t in enumerate(data["t"]):
        mag = data["mag"][k]
        gyro, acc = data["gyro"][k], data["accel"][k]
        if k > 400 and k % 7 == 0:
            acc = bad_accels[(k // 7) % len(bad_accels)]
            n_bad_acc += 1
        if k > 400 and k % 11 == 0:
            mag = [np.zeros(3), np.array([np.nan, 1, 1]), np.array([np.inf, 0, 0])][(k // 11) % 3]
            n_bad_mag += 1
        if k > 400 and k % 13 == 0:
            gyro = np.array([0, np.nan, 0])
            n_bad_gyro += 1
        f.update_mag(MagSample(t, mag))
        q_before = f.q.copy()
        ok = f.update_imu(ImuSample(t, gyro, acc))
        if not np.all(np.isfinite(gyro)):
            assert not ok
            np.testing.assert_array_equal(f.q, q_before)
        assert np.all(np.isfinite(f.q)) and np.all(np.isfinite(f.bias))
    assert f.rejected["accel"] == sum(1 for k in range(401, len(data["t"])) if k % 7 == 0 and k % 13 != 0)
    assert f.rejected["gyro"] == n_bad_gyro
    assert f.rejected["mag"] == n_bad_mag
    err = math.degrees(np.linalg.norm(q_log(qerr(data["q_true"][-1], f.q))))
    assert err < 1.0
    # time stamps that do not advance, and garbage shapes
    t_last = data["t"][-1]
    assert not f.update_imu(ImuSample(t_last, data["gyro"][-1], data["accel"][-1]))
    assert not f.update_imu(ImuSample(float("nan"), data["gyro"][-1], data["accel"][-1]))
    assert not f.update_imu(ImuSample(t_last + 1e-3, np.zeros(2), data["accel"][-1]))
    assert f.rejected["imu_dt"] == 2
    # a gap longer than dt_max is not integrated; the next sample restarts from there
    assert not f.update_imu(ImuSample(t_last + 5.0, data["gyro"][-1], data["accel"][-1]))
    assert f.update_imu(ImuSample(t_last + 5.0025, data["gyro"][-1], data["accel"][-1]))


def test_first_samples_bad_do_not_initialise():
    f = E.ExplicitComplementaryFilter(E.EcfParams(mag_field_ned=FIELD))
    f.update_mag(MagSample(0.0, np.array([0.0, 0.0, 0.0])))
    assert not f.update_imu(ImuSample(0.0, np.zeros(3), np.zeros(3)))
    assert not f.update_imu(ImuSample(0.01, np.zeros(3), np.array([np.nan, 0, 0])))
    assert not f.initialised and f.rejected["accel"] == 2 and f.rejected["mag"] == 1


def test_params_validation():
    from sitl_ctl.params import ParamError, from_mapping
    for bad in ({"k_p": -1.0}, {"mag_mode": "compass"}, {"mag_field_ned": [0, 0, 0]}, {"acc_gate_lo_g": 1.2},
                {"mag_field_ned": [0.0, 0.0, 0.5]}, {"bias_max_rad_s": 0.0}, {"kp": 1.0}):
        with pytest.raises(ParamError):
            from_mapping(E.EcfParams, bad)
    assert from_mapping(E.EcfParams, {"mag_field_ned": [0.0, 0.0, 0.5], "mag_mode": "off"}).mag_mode == "off"
