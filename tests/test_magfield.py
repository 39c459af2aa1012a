"""The reference magnetic field: the World Magnetic Model, where the vehicle is."""
from __future__ import annotations

import math

import numpy as np
import pytest

from sitl_ctl.estimation.ecf import EcfParams, ExplicitComplementaryFilter
from sitl_ctl.estimation.estimator import EstimatorParams, StateEstimator
from sitl_ctl.estimation.magfield import (DEFAULT_UPDATE_DISTANCE_M, FieldTracker, ReferenceField, decimal_year,
                                          wmm_field)
from sitl_ctl.frames import R_ib, euler_to_q, q_to_euler
from sitl_ctl.params import ParamError
from sitl_ctl.records import GpsSample, ImuSample, MagSample

# NOAA's WMM2025 test values: decimal year, height (km), latitude, longitude, declination
# (deg, printed to 0.01).
NOAA_WMM2025 = [
    (2025.0, 28, 89, -121, -99.77), (2025.0, 48, 80, -96, -29.91), (2025.0, 54, 82, 87, 54.89),
    (2025.0, 65, 43, 93, 0.50), (2025.0, 51, -33, 109, -5.49), (2025.5, 6, -36, -137, 20.28),
    (2025.5, 22, -37, 140, 9.28), (2026.0, 74, -57, 3, -22.51), (2026.0, 46, -24, -122, 14.01),
    (2026.5, 12, -79, 115, -137.58), (2026.5, 14, -33, -114, 18.12), (2027.0, 44, 22, 174, 6.46),
    (2028.0, 21, 6, -32, -14.34), (2029.5, 77, -18, 138, 4.45), (2029.5, 63, 88, 26, 36.52),
]
CANBERRA = (-35.363261, 149.165230, 584.0)  # ArduPilot SITL's default home
THUNDER_BAY = (48.42, -89.26, 200.0)


@pytest.mark.parametrize("year,h_km,lat,lon,d_ref", NOAA_WMM2025)
def test_declination_matches_noaa_test_values(year, h_km, lat, lon, d_ref):
    f = wmm_field(lat, lon, h_km * 1000.0, year)
    assert f.model == "WMM-2025" and not f.extrapolated
    assert abs(f.declination_deg - d_ref) <= 0.006  # NOAA rounds to 0.01


def test_components_are_consistent_and_sane():
    f = wmm_field(*CANBERRA, 2026.9)
    x, y, z = f.ned_gauss
    h = math.hypot(x, y)
    assert math.isclose(f.declination_deg, math.degrees(math.atan2(y, x)), abs_tol=1e-6)
    assert math.isclose(f.inclination_deg, math.degrees(math.atan2(z, h)), abs_tol=1e-6)
    assert math.isclose(f.intensity_gauss, math.sqrt(h * h + z * z), rel_tol=1e-6)
    # southern hemisphere: the field points up; Canberra's declination is east, about 12.7 deg
    assert z < 0 and 12.0 < f.declination_deg < 13.5 and 0.5 < f.intensity_gauss < 0.65
    # the conversion back from NED reproduces the angles
    g = ReferenceField.from_ned(f.ned_gauss)
    assert g.model == "config" and math.isclose(g.declination_deg, f.declination_deg, abs_tol=1e-9)


def test_model_choice_and_extrapolation():
    assert wmm_field(*THUNDER_BAY, 2018.42).model == "WMM-2015"
    assert wmm_field(*THUNDER_BAY, 2022.0).model == "WMM-2020"
    late = wmm_field(*THUNDER_BAY, 2031.0)
    assert late.model == "WMM-2025" and late.extrapolated
    early = wmm_field(*THUNDER_BAY, 2010.0)
    assert early.model == "WMM-2015" and early.extrapolated
    for bad in ((95.0, 0.0, 0.0, 2026.0), (0.0, 200.0, 0.0, 2026.0), (0.0, 0.0, 1e7, 2026.0),
                (0.0, 0.0, 0.0, math.nan), (math.nan, 0.0, 0.0, 2026.0)):
        with pytest.raises(ParamError):
            wmm_field(*bad)


def test_update_distance_moves_the_heading_reference_little():
    """DEFAULT_UPDATE_DISTANCE_M's reason: over 10 km the declination moves by < 0.15 deg
    at both homes the project uses."""
    for lat, lon, alt in (CANBERRA, THUNDER_BAY):
        d0 = wmm_field(lat, lon, alt, 2026.9).declination_deg
        dlat = DEFAULT_UPDATE_DISTANCE_M / 111_320.0
        dlon = dlat / math.cos(math.radians(lat))
        for la, lo in ((lat + dlat, lon), (lat, lon + dlon), (lat - dlat, lon - dlon)):
            assert abs(wmm_field(la, lo, alt, 2026.9).declination_deg - d0) < 0.15


def test_decimal_year():
    assert decimal_year(0.0) == 1970.0
    assert math.isclose(decimal_year(1735689600.0), 2025.0)  # 2025-01-01T00:00:00Z
    assert 2025.49 < decimal_year(1735689600.0 + 0.5 * 365 * 86400) < 2025.51


def test_tracker_fixed_at_first_good_fix_then_only_after_a_move():
    tr = FieldTracker(year=2026.9)
    assert tr.on_fix(*CANBERRA, fix_type=2) is None and tr.field is None  # 2D fix: not good enough
    f1 = tr.on_fix(*CANBERRA, fix_type=3)
    assert f1 is not None and tr.updates == 1
    # 5 km north, and nonsense: nothing changes
    assert tr.on_fix(CANBERRA[0] + 5000 / 111_320.0, CANBERRA[1], CANBERRA[2]) is None
    assert tr.on_fix(math.nan, 0.0, 0.0) is None
    # 20 km north: recomputed there
    f2 = tr.on_fix(CANBERRA[0] + 20_000 / 111_320.0, CANBERRA[1], CANBERRA[2])
    assert f2 is not None and tr.updates == 2 and f2.lat_deg > f1.lat_deg
    # an altitude the model refuses keeps the last field
    assert tr.on_fix(*THUNDER_BAY[:2], 2.0e6) is None and tr.field is f2
    with pytest.raises(ParamError):
        FieldTracker(update_distance_m=0.0)


def test_tracker_reads_the_clock_once_when_no_year_given():
    calls = []

    def clock():
        calls.append(1)
        return 1735689600.0  # 2025.0

    tr = FieldTracker(clock=clock)
    tr.on_fix(*CANBERRA)
    tr.on_fix(*THUNDER_BAY)
    assert tr.year == 2025.0 and len(calls) == 1 and tr.field.model == "WMM-2025"


def _still_samples(q, field_ned, t):
    acc = R_ib(q) @ np.array([0.0, 0.0, -9.81])
    return ImuSample(t, np.zeros(3), acc), MagSample(t, R_ib(q) @ np.asarray(field_ned))


def test_estimator_takes_the_field_at_the_first_fix_and_turns_its_heading():
    """A vehicle at rest in Canberra heading 40 deg true: before the fix the heading is
    magnetic (40 - D); at the fix the WMM's declination is added at once (no slow
    convergence, no b̂_z wound up on the way)."""
    world = wmm_field(*CANBERRA, 2026.9)
    q = euler_to_q(0.0, 0.0, math.radians(40.0))
    est = StateEstimator("ecf", EstimatorParams(mag_year=2026.9))
    assert est.reference_field is None
    for k in range(200):
        imu, mag = _still_samples(q, world.ned_gauss, k * 0.005)
        est.on_mag(mag)
        est.on_imu(imu)
    yaw_mag = math.degrees(q_to_euler(est.ecf.q)[2])
    assert abs(yaw_mag - (40.0 - world.declination_deg)) < 0.05
    assert est.on_gps(GpsSample(1.0, *CANBERRA, np.zeros(3)))
    assert est.reference_field.model == "WMM-2025"
    assert math.isclose(est.reference_field.declination_deg, world.declination_deg, abs_tol=1e-9)
    assert abs(math.degrees(q_to_euler(est.ecf.q)[2]) - 40.0) < 0.05  # turned at the fix
    for k in range(200, 400):
        imu, mag = _still_samples(q, world.ned_gauss, k * 0.005)
        est.on_mag(mag)
        est.on_imu(imu)
    assert abs(math.degrees(q_to_euler(est.ecf.q)[2]) - 40.0) < 0.05
    assert np.all(np.abs(est.gyro_bias_rad_s) < 1e-4)


def test_configured_field_overrides_the_model_and_home_sets_it_at_once():
    cfg = (0.15605, -0.01041, 0.54099)
    est = StateEstimator("ecf", EstimatorParams(ecf=EcfParams(mag_field_ned=cfg)))
    assert est.reference_field.model == "config"
    est.on_gps(GpsSample(0.0, *CANBERRA, np.zeros(3)))
    assert est.reference_field.model == "config"
    np.testing.assert_allclose(est.ecf.reference_field_unit_ned, np.array(cfg) / np.linalg.norm(cfg))
    # a home given: the WMM there before any fix
    est = StateEstimator("ecf", EstimatorParams(mag_year=2026.9), home=CANBERRA)
    assert est.reference_field.model == "WMM-2025" and est.reference_field.lat_deg == CANBERRA[0]


def test_full_mode_runs_horizontal_until_the_field_is_known():
    f = ExplicitComplementaryFilter(EcfParams(mag_mode="full"))
    assert int(f.K[12]) == 2  # K_MODE: horizontal, no inclination known yet
    assert f.set_reference_field((0.23, 0.05, -0.53))
    assert int(f.K[12]) == 1  # full
    assert not f.set_reference_field((0.0, 0.0, 0.5))  # no horizontal part: refused, unchanged
    assert not f.set_reference_field((math.nan, 0.0, 0.5))
    np.testing.assert_allclose(f.reference_field_unit_ned, np.array([0.23, 0.05, -0.53]) / np.linalg.norm([0.23, 0.05, -0.53]))


def test_a_missing_wmm_package_fails_at_start_up_with_the_fix_named(monkeypatch):
    import sys

    from sitl_ctl.estimation import magfield

    magfield._geomag.cache_clear()
    monkeypatch.setitem(sys.modules, "pygeomag", None)
    try:
        with pytest.raises(ImportError, match="pygeomag.*mag_field_ned"):
            StateEstimator("ecf")
        # a configured field needs no model
        assert not StateEstimator("ecf", EstimatorParams(ecf=EcfParams(mag_field_ned=(0.2, 0.0, 0.4)))).ready
    finally:
        magfield._geomag.cache_clear()
