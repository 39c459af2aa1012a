"""GPS RC low-pass of thesis 1.7 (gps.py): time constant, exactness, velocity, home, bad input."""
import math

import numpy as np
import pytest

from sitl_ctl import geo
from sitl_ctl.estimation.gps import GpsFilter, GpsFilterParams, rc_alpha
from sitl_ctl.records import GpsSample, LocalPositionSample

HOME = geo.Home(48.42, -89.26, 200.0)


def fix(t, p_ned, v=None, home=HOME, fix_type=3):
    lat, lon, alt = geo.geodetic_from_ned(p_ned, home)
    return GpsSample(t, lat, lon, alt, None if v is None else np.asarray(v, float), fix_type)


def local(t, p, v=(0.0, 0.0, 0.0)):
    return LocalPositionSample(t, np.asarray(p, float), np.asarray(v, float))


@pytest.mark.parametrize("cutoff_hz", [0.5, 1.0, 2.0])
def test_step_response_is_63_2_percent_at_RC(cutoff_hz):
    f = GpsFilter(GpsFilterParams(cutoff_hz=cutoff_hz))
    rc = 1.0 / (2 * math.pi * cutoff_hz)
    f.on_local(local(0.0, [0, 0, 0]))
    # irregular fix times (jittered 5 Hz) with t = RC among them: the ZOH-exact form is exact
    rng = np.random.default_rng(0)
    ts = np.sort(np.concatenate([np.cumsum(rng.uniform(0.1, 0.3, 40)), [rc, 3 * rc]]))
    out = {}
    for t in ts:
        f.on_local(local(t, [1.0, -2.0, 0.5]))
        out[t] = f.p_ned_m.copy()
    np.testing.assert_allclose(out[rc], (1 - math.exp(-1)) * np.array([1.0, -2.0, 0.5]), rtol=1e-12)
    np.testing.assert_allclose(out[3 * rc], (1 - math.exp(-3)) * np.array([1.0, -2.0, 0.5]), rtol=1e-12)
    assert (1 - math.exp(-1)) == pytest.approx(0.632, abs=5e-4)


def test_same_answer_at_any_sample_rate():
    # exact ZOH form: 5 Hz and 50 Hz sampling of the same step agree at common times
    p = GpsFilterParams(cutoff_hz=1.0)
    a, b = GpsFilter(p), GpsFilter(p)
    a.on_local(local(0.0, [0, 0, 0]))
    b.on_local(local(0.0, [0, 0, 0]))
    for k in range(1, 51):
        b.on_local(local(k * 0.02, [3.0, 0, 0]))
        if k % 10 == 0:
            a.on_local(local(k * 0.02, [3.0, 0, 0]))
            np.testing.assert_allclose(a.p_ned_m, b.p_ned_m, rtol=1e-12)
    # backward-Euler alpha = dt/(RC+dt) would not: it depends on the rate
    rc = p.rc_s
    assert abs((1 - (rc / (rc + 0.2))) - (1 - (rc / (rc + 0.02)) ** 10)) > 0.05
    assert rc_alpha(0.2, rc) == pytest.approx(1 - (1 - rc_alpha(0.02, rc)) ** 10, rel=1e-12)


def test_noise_variance_reduction():
    # white noise sigma at constant dt: stationary variance sigma^2 alpha / (2 - alpha)
    f = GpsFilter(home=HOME)
    rng = np.random.default_rng(1)
    sig, dt, n = 0.3, 0.2, 20000
    ps = []
    for k in range(n):
        f.on_gps(fix(k * dt, rng.normal(scale=sig, size=3), v=np.zeros(3)))
        ps.append(f.p_ned_m.copy())
    a = rc_alpha(dt, GpsFilterParams().rc_s)
    expected = sig * math.sqrt(a / (2 - a))
    # samples are correlated (~1/alpha apart): allow 5 % on 20000 samples
    np.testing.assert_allclose(np.std(ps[100:], axis=0), expected, rtol=0.05)


def test_velocity_from_receiver_when_given_else_from_differences():
    v = np.array([2.0, -1.0, 0.3])
    with_v, without = GpsFilter(home=HOME), GpsFilter(home=HOME)
    for k in range(60):
        t = 0.2 * k
        with_v.on_gps(fix(t, v * t, v=v + 0.01 * k))
        without.on_gps(fix(t, v * t))
    np.testing.assert_allclose(with_v.v_ned_m_s, v + 0.01 * 59)  # passed through as given
    np.testing.assert_allclose(without.v_ned_m_s, v, rtol=1e-6)  # a ramp: differences converge
    # the filtered position of a ramp lags by (1 - alpha) v dt / alpha in steady state
    a = rc_alpha(0.2, GpsFilterParams().rc_s)
    np.testing.assert_allclose(v * 0.2 * 59 - without.p_ned_m, (1 - a) * v * 0.2 / a, atol=1e-6)


def test_home_first_fix_or_given():
    f = GpsFilter()
    f.on_gps(fix(0.0, [10.0, 20.0, -5.0]))
    assert f.home is not None
    np.testing.assert_allclose(f.p_ned_m, 0.0, atol=1e-9)  # first fix is the origin
    g = GpsFilter(home=HOME)
    g.on_gps(fix(0.0, [10.0, 20.0, -5.0]))
    np.testing.assert_allclose(g.p_ned_m, [10.0, 20.0, -5.0], atol=1e-6)
    with pytest.raises(geo.GeoError):
        GpsFilter(home=(100.0, 0.0, 0.0))


def test_bad_fixes_rejected_and_counted():
    f = GpsFilter(GpsFilterParams(max_jump_m=20.0, reinit_after=3), home=HOME)
    assert f.on_gps(fix(0.0, [0, 0, 0]))
    bad = [
        GpsSample(0.2, float("nan"), HOME.lon_deg, 200.0, None),
        GpsSample(0.3, 95.0, HOME.lon_deg, 200.0, None),
        GpsSample(0.4, HOME.lat_deg, HOME.lon_deg, float("inf"), None),
        fix(0.5, [1, 0, 0], fix_type=2),
        fix(0.0, [1, 0, 0]),  # not after the previous fix
        fix(0.6, [1, 0, 0], v=[np.nan, 0, 0]),
        fix(0.7, [1, 0, 0], v=[1, 2]),
    ]
    for s in bad:
        assert not f.on_gps(s)
    np.testing.assert_allclose(f.p_ned_m, 0.0, atol=1e-9)
    assert f.rejected == {"gps_invalid": 5, "gps_no_fix": 1, "gps_time": 1, "gps_jump": 0}
    # a 1 km jump is an outlier; after 3 in a row the filter restarts there
    assert not f.on_gps(fix(1.0, [1000, 0, 0]))
    assert not f.on_gps(fix(1.2, [1000, 0, 0]))
    assert f.rejected["gps_jump"] == 2 and np.linalg.norm(f.p_ned_m) < 1e-6
    assert f.on_gps(fix(1.4, [1000, 0, 0]))
    np.testing.assert_allclose(f.p_ned_m, [1000, 0, 0], atol=1e-6)
    assert np.all(np.isfinite(f.v_ned_m_s)) and np.all(np.isfinite(f.a_ned_m_s2))


def test_params_validation():
    from sitl_ctl.params import ParamError, from_mapping
    for bad in ({"cutoff_hz": 0.0}, {"cutoff_hz": float("inf")}, {"reinit_after": 0}, {"cutoff": 1.0}):
        with pytest.raises(ParamError):
            from_mapping(GpsFilterParams, bad)


def test_receiver_velocity_carries_the_low_pass_no_ramp_lag():
    """With the fixes' velocity fed forward the filter follows a steady ramp exactly (the plain
    RC low-pass lags it by (1 - alpha) |v| T / alpha), and still smooths a position step."""
    v = np.array([2.0, -1.0, 0.0])
    ff, plain = GpsFilter(home=HOME), GpsFilter(GpsFilterParams(velocity_feedforward=False), home=HOME)
    for k in range(60):
        for f in (ff, plain):
            f.on_local(local(0.2 * k, v * 0.2 * k, v))
    t = 0.2 * 59
    assert np.linalg.norm(ff.p_ned_m - v * t) < 1e-9
    a = rc_alpha(0.2, GpsFilterParams().rc_s)
    assert np.linalg.norm(plain.p_ned_m - v * t) == pytest.approx((1 - a) * np.linalg.norm(v) * 0.2 / a, rel=1e-3)
    step = GpsFilter(home=HOME)
    step.on_local(local(0.0, (0.0, 0.0, 0.0)))
    step.on_local(local(0.2, (1.0, 0.0, 0.0)))  # a jump the (zero) velocity does not explain
    assert step.p_ned_m[0] == pytest.approx(a)
