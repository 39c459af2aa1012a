"""sitl_ctl.model.sensors: IMU / magnetometer / GPS from truth, against (2.30) and the noise."""
import datetime
import math

import numpy as np
import pytest

from sitl_ctl import geo
from sitl_ctl.frames import R_ib, euler_to_q
from sitl_ctl.model.sensors import SensorModel, SensorParams, load_sensors
from sitl_ctl.params import ParamError

G = 9.81


def state(p=(0, 0, 0), v=(0, 0, 0), q=(1, 0, 0, 0), w=(0, 0, 0)):
    return np.concatenate([p, v, q, w]).astype(float)


def test_level_at_rest_reads_minus_g_on_z():
    m = SensorModel(SensorParams().noiseless(), np.random.default_rng(0))
    s = m.imu(0.0, state(), np.zeros(3))
    np.testing.assert_allclose(s.accel_m_s2, [0.0, 0.0, -G], atol=1e-12)
    np.testing.assert_allclose(s.gyro_rad_s, 0.0, atol=1e-15)


def test_specific_force_and_field_rotate_by_R_of_Q():
    rng = np.random.default_rng(1)
    m = SensorModel(SensorParams().noiseless(), rng)
    for k in range(20):
        q = euler_to_q(*rng.uniform(-3, 3, 3))
        a = rng.normal(size=3)
        w = rng.normal(size=3)
        x = state(q=q, w=w)
        s = m.imu(0.01 * k, x, a)
        np.testing.assert_allclose(s.accel_m_s2, R_ib(q) @ (a - G * np.array([0, 0, 1.0])), atol=1e-12)
        np.testing.assert_allclose(s.gyro_rad_s, w, atol=1e-15)
        mg = m.mag(0.01 * k, x)
        np.testing.assert_allclose(mg.field_body, R_ib(q) @ np.array(SensorParams().field_ned_gauss), atol=1e-12)


def test_inputs_not_modified():
    m = SensorModel(SensorParams(), np.random.default_rng(2))
    x = state(q=euler_to_q(0.1, 0.2, 0.3), w=(0.1, 0.2, 0.3))
    a = np.array([0.1, 0.2, 0.3])
    x0, a0 = x.copy(), a.copy()
    m.imu(0.0, x, a), m.mag(0.0, x), m.gps(0.0, x)
    np.testing.assert_array_equal(x, x0)
    np.testing.assert_array_equal(a, a0)


def test_noise_std_and_bias_match_params():
    p = SensorParams(gyro_bias_random_walk_rad_s_sqrt_s=0.0, accel_bias_random_walk_m_s2_sqrt_s=0.0)
    m = SensorModel(p, np.random.default_rng(3))
    n = 8000
    g = np.empty((n, 3))
    a = np.empty((n, 3))
    for k in range(n):
        s = m.imu(k / p.imu_rate_hz, state(), np.zeros(3))
        g[k], a[k] = s.gyro_rad_s, s.accel_m_s2
    # sigma = density * sqrt(rate); the sample std of n draws is within ~4/sqrt(2n) relative
    tol = 4.0 / math.sqrt(2 * n)
    np.testing.assert_allclose(g.std(axis=0), p.gyro_noise_std_rad_s, rtol=tol)
    np.testing.assert_allclose(a.std(axis=0), p.accel_noise_std_m_s2, rtol=tol)
    np.testing.assert_allclose(g.mean(axis=0), p.gyro_bias_rad_s, atol=4 * p.gyro_noise_std_rad_s / math.sqrt(n))
    np.testing.assert_allclose(a.mean(axis=0) - [0, 0, -G], p.accel_bias_m_s2, atol=4 * p.accel_noise_std_m_s2 / math.sqrt(n))


def test_bias_random_walk_variance():
    # 200 independent models, 10 s each at 50 Hz sampling: Var(b(T) - b(0)) = sigma_rw^2 T
    sig = 1e-3
    p = SensorParams(imu_rate_hz=50.0, gyro_bias_random_walk_rad_s_sqrt_s=sig, gyro_noise_density_rad_s_sqrt_hz=0.0)
    rng = np.random.default_rng(4)
    drift = []
    for _ in range(200):
        m = SensorModel(p, rng)
        for k in range(501):
            m.imu(k / 50.0, state(), np.zeros(3))
        drift.append(m.gyro_bias_rad_s - p.gyro_bias_rad_s)
    var = np.var(np.array(drift).ravel())
    assert var == pytest.approx(sig**2 * 10.0, rel=4 * math.sqrt(2 / 600))


def test_rates_on_their_grid():
    p = SensorParams()
    m = SensorModel(p, np.random.default_rng(5))
    counts = {"imu": 0, "mag": 0, "gps": 0}
    x = state()
    for k in range(3000):  # 3 s at a 1 kHz physics step
        t = k * 1e-3
        for s in m.poll(t, x, np.zeros(3)):
            counts[{"ImuSample": "imu", "MagSample": "mag", "GpsSample": "gps"}[type(s).__name__]] += 1
    assert counts["imu"] == pytest.approx(3 * p.imu_rate_hz, abs=1)
    assert counts["mag"] == pytest.approx(3 * p.mag_rate_hz, abs=1)
    assert counts["gps"] == pytest.approx(3 * p.gps_rate_hz, abs=1)
    # due() is a query without side effect; the next GPS instant is 3.0 s
    assert not m.gps_due(2.999) and not m.gps_due(2.999)
    assert m.gps_due(3.0) and m.gps_due(3.0)


def test_gps_is_delayed_by_latency_and_geodetic_about_home():
    p = SensorParams().noiseless()
    m = SensorModel(p, np.random.default_rng(6))
    v = np.array([3.0, -2.0, 0.5])
    fixes = []
    for k in range(2000):
        t = k * 1e-3
        x = state(p=v * t, v=v)
        if m.imu_due(t):
            m.imu(t, x, np.zeros(3))
        if m.gps_due(t):
            fixes.append((t, m.gps(t, x)))
    for t, f in fixes[2:]:
        assert f.t_s == pytest.approx(t - p.gps_latency_s)
        p_fix = geo.ned_from_geodetic(f.lat_deg, f.lon_deg, f.alt_m, p.home)
        np.testing.assert_allclose(p_fix, v * (t - p.gps_latency_s), atol=1e-6)
        np.testing.assert_allclose(f.v_ned_m_s, v, atol=1e-12)


def test_gps_without_velocity_and_noise_level():
    p = SensorParams(gps_provides_velocity=False)
    m = SensorModel(p, np.random.default_rng(7))
    ps = []
    for k in range(2000):
        f = m.gps(k * 0.2, state())
        assert f.v_ned_m_s is None
        ps.append(geo.ned_from_geodetic(f.lat_deg, f.lon_deg, f.alt_m, p.home))
    np.testing.assert_allclose(np.std(ps, axis=0), p.gps_pos_noise_std_m, rtol=4 / math.sqrt(4000))


def test_seeded_is_deterministic():
    def run(seed):
        m = SensorModel(SensorParams(), np.random.default_rng(seed))
        return np.concatenate([m.imu(k * 0.0025, state(), np.zeros(3)).gyro_rad_s for k in range(50)])
    np.testing.assert_array_equal(run(11), run(11))
    assert not np.array_equal(run(11), run(12))


def test_default_field_is_the_wmm_at_thunder_bay():
    # ahrs is an independent WMM implementation; for 2018 it has the original WMM2015
    # coefficients, pygeomag the out-of-cycle WMM2015v2 (2019): they differ by tens of nT.
    ahrs_utils = pytest.importorskip("ahrs.utils")
    w = ahrs_utils.WMM(latitude=48.42, longitude=-89.26, height=0.2, date=datetime.date(2018, 6, 1))
    np.testing.assert_allclose(np.array(SensorParams().field_ned_gauss) * 1e5, [w.X, w.Y, w.Z], atol=100.0)
    assert SensorParams(mag_field_ned_gauss=(0.2, 0.0, 0.4)).field_ned_gauss == (0.2, 0.0, 0.4)  # config wins
    # the field follows the simulated home: Canberra is another place
    canberra = SensorParams(home_lat_deg=-35.363261, home_lon_deg=149.165230, home_alt_m=584.0, mag_year=2026.9)
    d = math.degrees(math.atan2(canberra.field_ned_gauss[1], canberra.field_ned_gauss[0]))
    assert 12.0 < d < 13.5 and canberra.field_ned_gauss[2] < 0  # east declination, field points up


def test_params_toml_and_validation(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text("imu_rate_hz = 200\nmag_field_ned_gauss = [0.2, 0.0, 0.4]\n")
    p = load_sensors(f)
    assert p.imu_rate_hz == 200.0 and p.mag_field_ned_gauss == (0.2, 0.0, 0.4)
    f.write_text("imu_rate = 200\n")
    with pytest.raises(ParamError, match="imu_rate"):
        load_sensors(f)
    for bad in ({"imu_rate_hz": 0}, {"gps_rate_hz": 100.0}, {"mag_field_ned_gauss": [0, 0, 0]},
                {"gyro_bias_rad_s": [0.0, 0.1]}, {"home_lat_deg": 95.0}, {"gps_latency_s": -0.1},
                {"accel_noise_density_m_s2_sqrt_hz": float("nan")}):
        with pytest.raises(ParamError):
            load_sensors(bad)
    assert SensorParams().has_noise and not SensorParams().noiseless().has_noise
    with pytest.raises(TypeError):
        SensorModel(SensorParams(), 42)


def test_wrong_state_shape_is_a_clear_error():
    m = SensorModel(SensorParams(), np.random.default_rng(0))
    with pytest.raises(ValueError, match="13"):
        m.imu(0.0, np.zeros(12), np.zeros(3))
    with pytest.raises(ValueError, match="13"):
        m.gps(0.0, [0.0] * 13)


def _reference_stream(params, rng, n_steps, dt):
    """The sensor model written plainly, drawing from ``rng`` sample by sample (the draw
    order before the normal pool): IMU (bias random walk, then noise), magnetometer, GPS
    (position, then velocity), on a moving state; interpolation of the truth for the GPS
    latency over every sampled state."""
    R = R_ib
    bg, ba = np.array(params.gyro_bias_rad_s), np.array(params.accel_bias_m_s2)
    n6 = np.array([params.gyro_noise_std_rad_s] * 3 + [params.accel_noise_std_m_s2] * 3)
    rw = np.array([params.gyro_bias_random_walk_rad_s_sqrt_s] * 3 + [params.accel_bias_random_walk_m_s2_sqrt_s] * 3)
    nxt = {"imu": -math.inf, "mag": -math.inf, "gps": -math.inf}
    per = {"imu": 1 / params.imu_rate_hz, "mag": 1 / params.mag_rate_hz, "gps": 1 / params.gps_rate_hz}
    hist, out, last = [], [], None

    def mark(k, t):
        nxt[k] = (math.floor(t / per[k] + 1e-6) + 1.0) * per[k]

    def record(t, x):
        if not hist or t > hist[-1][0]:
            hist.append((t, x[0:3].copy(), x[3:6].copy()))

    for j in range(n_steps):
        t = j * dt
        x, acc = _moving_state(t)
        if t >= nxt["imu"] - 1e-9:
            mark("imu", t), record(t, x)
            if last is not None and t > last:
                w = rng.standard_normal(6) * rw * math.sqrt(t - last)
                bg, ba = bg + w[:3], ba + w[3:]
            last = t
            nz = rng.standard_normal(6) * n6
            out.append(("imu", t, x[10:13] + bg + nz[:3], R(x[6:10]) @ (acc - [0, 0, G]) + ba + nz[3:]))
        if t >= nxt["mag"] - 1e-9:
            mark("mag", t), record(t, x)
            nz = rng.standard_normal(3) * params.mag_noise_std_gauss
            out.append(("mag", t, R(x[6:10]) @ np.array(params.field_ned_gauss) + nz))
        if t >= nxt["gps"] - 1e-9:
            mark("gps", t), record(t, x)
            tf = t - params.gps_latency_s
            ts = np.array([h[0] for h in hist])
            p = np.array([np.interp(tf, ts, [h[1][i] for h in hist]) for i in range(3)])
            v = np.array([np.interp(tf, ts, [h[2][i] for h in hist]) for i in range(3)])
            z = rng.standard_normal(6)
            out.append(("gps", tf, p + z[:3] * params.gps_pos_noise_std_m, v + z[3:] * params.gps_vel_noise_std_m_s))
    return out


def _moving_state(t):
    x = state(p=(math.sin(t), 0.5 * t, -1.0 - 0.1 * t), v=(math.cos(t), 0.5, -0.1),
              q=euler_to_q(0.2 * math.sin(2 * t), 0.1 * t, 0.3 * t), w=(0.4, -0.2, 0.3))
    return x, np.array([-math.sin(t), 0.0, 0.0])


def test_the_normal_pool_gives_the_per_sample_draws():
    # A small pool (refilled many times) and a plain per-sample model on the same seed agree:
    # the pool changes when numbers are drawn from rng, not which number goes where.
    p = SensorParams(gyro_bias_random_walk_rad_s_sqrt_s=1e-3, accel_bias_random_walk_m_s2_sqrt_s=1e-2)
    dt, n = 0.001, 3000
    ref = _reference_stream(p, np.random.default_rng(21), n, dt)
    m = SensorModel(p, np.random.default_rng(21), G, pool_size=64)
    got = []
    for j in range(n):
        x, acc = _moving_state(j * dt)
        for s in m.poll(j * dt, x, acc):
            if hasattr(s, "gyro_rad_s"):
                got.append(("imu", s.t_s, s.gyro_rad_s, s.accel_m_s2))
            elif hasattr(s, "field_body"):
                got.append(("mag", s.t_s, s.field_body))
            else:
                got.append(("gps", s.t_s, geo.ned_from_geodetic(s.lat_deg, s.lon_deg, s.alt_m, p.home), s.v_ned_m_s))
    assert [g[0] for g in got] == [r[0] for r in ref] and len(got) > 1500
    for g, r in zip(got, ref):
        assert g[1] == pytest.approx(r[1], abs=1e-12)
        if g[0] == "gps":  # through geodetic and back: mm
            np.testing.assert_allclose(g[2], r[2], atol=1e-6)
            np.testing.assert_allclose(g[3], r[3], rtol=0, atol=1e-12)
        else:
            for a, b in zip(g[2:], r[2:]):
                np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)


def test_history_buffer_keeps_the_newest_rows_in_order():
    from sitl_ctl.model.sensors import hist_record

    hist, ix = np.zeros((7, 7)), np.zeros(2, dtype=np.int64)
    ref = []
    for k in range(60):
        t = 0.1 * k
        x = np.full(13, float(k))
        hist_record(hist, ix, t, x, 0.35)
        hist_record(hist, ix, t, x + 1, 0.35)  # same time: not recorded again
        ref.append(t)
        while len(ref) > 2 and ref[1] < t - 0.35:
            ref.pop(0)
        h, n = ix
        np.testing.assert_array_equal(hist[h:h + n, 0], ref)
        np.testing.assert_array_equal(hist[h:h + n, 1], np.round(np.array(ref) / 0.1))
