"""Wind models: gust shape, flight preset, turbulence statistics, determinism."""
from __future__ import annotations

import math

import numpy as np
import pytest

from sitl_ctl.model.wind import (
    FOUR_STEP_FLIGHT_GUSTS,
    DrydenTurbulence,
    Gust,
    WindModel,
    flight_gusts_for,
)


def test_one_minus_cosine_gust_shape():
    g = Gust(10.0, 4.0, 3.0, (0.0, 2.0, 0.0))
    assert g.speed(9.99) == 0.0 and g.speed(14.01) == 0.0
    assert g.speed(12.0) == pytest.approx(3.0)  # peak at mid-gust
    assert g.speed(11.0) == pytest.approx(1.5)  # half way up
    np.testing.assert_allclose(g.at(12.0), [0.0, 3.0, 0.0])
    # continuous at the ends (no step in the wind)
    assert g.speed(10.0 + 1e-6) < 1e-9 and g.speed(14.0 - 1e-6) < 1e-9


def test_bad_gusts_rejected():
    with pytest.raises(ValueError):
        Gust(0.0, 0.0, 1.0)
    with pytest.raises(ValueError):
        Gust(0.0, 1.0, 1.0, (0.0, 0.0, 0.0))
    with pytest.raises(ValueError):
        Gust(math.nan, 1.0, 1.0)


def test_four_step_flight_preset_gusts_at_100_and_800_s():
    w = WindModel(gusts=FOUR_STEP_FLIGHT_GUSTS)
    ts = np.arange(0.0, 900.0, 0.5)
    speed = np.linalg.norm(w.sample(ts), axis=1)
    windy = ts[speed > 0.1]
    assert windy.size > 0
    assert set(np.round(windy, -2)) == {100.0, 800.0}
    assert np.all(speed[(ts < 99) | ((ts > 120) & (ts < 799)) | (ts > 820)] == 0.0)


def test_flight_gusts_scale_to_a_short_run():
    gusts = flight_gusts_for(18.0)
    assert [g.t_start_s for g in gusts] == pytest.approx([2.0, 16.0])
    assert all(g.t_start_s + g.duration_s <= 18.0 for g in gusts)
    assert flight_gusts_for(1000.0) == FOUR_STEP_FLIGHT_GUSTS


def test_vectorised_sample_equals_pointwise():
    turb = DrydenTurbulence(20.0, np.random.default_rng(0))
    w = WindModel((2.0, -1.0, 0.0), flight_gusts_for(20.0), turb)
    ts = np.linspace(0.0, 20.0, 777)
    np.testing.assert_allclose(w.sample(ts), np.array([w.at(t) for t in ts]), atol=1e-12)


def test_turbulence_statistics_match_the_gauss_markov_process():
    sigma = (1.0, 0.5, 0.3)
    L = (20.0, 20.0, 5.0)
    V = 5.0
    turb = DrydenTurbulence(2000.0, np.random.default_rng(42), sigma, L, V, dt_s=0.05)
    w = turb._w
    # stationary variance sigma^2 (tolerance from the effective sample count: 2000 s over
    # a correlation time L/V = 4 s gives ~500 independent samples -> ~6 % on the variance)
    np.testing.assert_allclose(w.std(axis=0), sigma, rtol=0.15)
    # lag-1 autocorrelation exp(-V dt / L)
    for i in range(3):
        r = np.corrcoef(w[:-1, i], w[1:, i])[0, 1]
        assert r == pytest.approx(math.exp(-V * 0.05 / L[i]), abs=0.01)


def test_turbulence_is_seeded_and_pure_in_t():
    a = DrydenTurbulence(10.0, np.random.default_rng(7))
    b = DrydenTurbulence(10.0, np.random.default_rng(7))
    c = DrydenTurbulence(10.0, np.random.default_rng(8))
    ts = [3.3, 0.1, 9.99, 3.3]
    wa = [a.at(t) for t in ts]
    np.testing.assert_array_equal(wa[0], wa[3])  # same t, same wind, whatever the order
    np.testing.assert_array_equal(np.array(wa), np.array([b.at(t) for t in ts]))
    assert not np.allclose(a.at(3.3), c.at(3.3))


def test_calm_and_constant():
    assert WindModel().is_calm
    np.testing.assert_array_equal(WindModel().at(5.0), 0.0)
    w = WindModel((3.0, 4.0, 0.0))
    assert not w.is_calm
    np.testing.assert_array_equal(w.sample(np.array([0.0, 1.0])), [[3, 4, 0], [3, 4, 0]])


def test_turbulence_is_the_recursion_it_claims():
    # x_0 = sigma n_0, x_k = a x_{k-1} + sigma sqrt(1 - a^2) n_k, same Generator stream
    t = DrydenTurbulence(1.0, np.random.default_rng(0), (1.0, 0.5, 2.0), (10.0, 10.0, 5.0), 10.0, dt_s=0.1)
    n = np.random.default_rng(0).standard_normal((t._w.shape[0], 3))
    sig = np.array([1.0, 0.5, 2.0])
    a = np.exp(-10.0 * 0.1 / np.array([10.0, 10.0, 5.0]))
    x = sig * n[0]
    rows = [x]
    for k in range(1, len(n)):
        x = a * x + sig * np.sqrt(1 - a * a) * n[k]
        rows.append(x)
    np.testing.assert_allclose(t._w, np.array(rows), atol=1e-14)


def test_turbulence_recursion_equals_scipy_lfilter():
    """The AR(1) loop is the same filter scipy.signal.lfilter runs, to the bit."""
    lfilter = pytest.importorskip("scipy.signal").lfilter
    for seed in range(3):
        t = DrydenTurbulence(duration_s=20.0, rng=np.random.default_rng(seed), airspeed_m_s=3.0)
        n = t._w.shape[0]
        sig = np.asarray(t.sigma_ned_m_s)
        a = np.exp(-3.0 * t.dt_s / np.asarray(t.length_scale_ned_m))
        b = sig * np.sqrt(1.0 - a * a)
        noise = np.random.default_rng(seed).standard_normal((n, 3))
        ref = np.empty((n, 3))
        ref[0] = sig * noise[0]
        for i in range(3):
            ref[1:, i], _ = lfilter([b[i]], [1.0, -a[i]], noise[1:, i], zi=[a[i] * ref[0, i]])
        assert np.array_equal(ref, t._w)
