"""Our estimator on real autopilot data: a recorded ArduCopter SITL flight against its truth.

tests/data/arducopter_sitl_flight.tlog was recorded by tools/record_sitl_estimation.py
(ArduCopter 4.7.0-dev SITL, X frame, Canberra home, GUIDED position targets with heading
changes, land): RAW_IMU at 200 Hz, SCALED_IMU2, GPS_RAW_INT, GLOBAL_POSITION_INT,
ATTITUDE / ATTITUDE_QUATERNION (the EKF3) and SIMSTATE (the simulator's truth) at 50 Hz.

    PYTHONPATH=. python -m pytest -s tests/test_sitl_estimation.py     # prints the table
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from sitl_ctl.estimation.ecf import EcfParams
from sitl_ctl.estimation.estimator import EstimatorParams
from sitl_ctl.link.decode import ARDUPILOT_TIMING, MAG_REPEAT_S, Decoder
from sitl_ctl.replay.accuracy import estimator_accuracy
from sitl_ctl.replay.tlog import read_tlog

LOG = Path(__file__).parent / "data" / "arducopter_sitl_flight.tlog"
GOAL_ROLL_PITCH_DEG = 0.5
GOAL_YAW_DEG = 3.0


@pytest.fixture(scope="module")
def result():
    return estimator_accuracy(LOG, series=True)


def _table(r: dict) -> str:
    rows = [f"{r['file']}: {r['duration_s']:.1f} s compared, {r['ours']['n']} SIMSTATE samples, IMU {r['imu']}",
            f"{'RMS vs SIMSTATE':18s} {'roll':>7s} {'pitch':>7s} {'yaw':>7s} {'angle':>7s} {'horiz':>7s}"]
    for name in ("ours", "ekf3"):
        a = r[name]
        rows.append(f"{name:18s} {a['roll_rms_deg']:6.3f}° {a['pitch_rms_deg']:6.3f}° {a['yaw_rms_deg']:6.3f}° "
                    f"{a['angle_rms_deg']:6.3f}° {a['horizontal_rms_m']:6.3f}m")
    f = r["reference_field"]
    rows.append(f"reference field {f['model']}: D {f['declination_deg']:.2f}°, I {f['inclination_deg']:.2f}°, "
                f"F {f['intensity_gauss']:.4f} G")
    return "\n".join(rows)


def test_log_is_a_real_flight_and_small():
    assert LOG.stat().st_size <= 2_000_000
    msgs, stats = read_tlog(LOG)
    assert stats.bad_frames == 0
    sim = np.array([(m.roll, m.pitch, m.yaw) for _, m in msgs if m.get_type() == "SIMSTATE"])
    # it manoeuvres: tilts beyond 15 deg, turns through more than 180 deg of heading
    assert np.degrees(np.abs(sim[:, :2]).max()) > 15.0
    assert np.degrees(np.ptp(np.unwrap(sim[:, 2]))) > 180.0


def test_attitude_accuracy_against_simstate_beside_the_ekf3(result):
    print("\n" + _table(result))
    ours = result["ours"]
    assert result["reference_field"]["model"] == "WMM-2025"
    assert ours["n"] > 2000 and result["duration_s"] > 50.0
    assert ours["roll_rms_deg"] <= GOAL_ROLL_PITCH_DEG
    assert ours["pitch_rms_deg"] <= GOAL_ROLL_PITCH_DEG
    assert ours["yaw_rms_deg"] <= GOAL_YAW_DEG
    # the judge is the same for both: the EKF3 on this log is good too (else the alignment
    # with SIMSTATE, not our filter, would be what the numbers measure)
    ekf = result["ekf3"]
    assert ekf["roll_rms_deg"] < 0.5 and ekf["pitch_rms_deg"] < 0.5 and ekf["yaw_rms_deg"] < 3.0


def test_the_second_imu_gives_the_same_accuracy():
    r = estimator_accuracy(LOG, imu="SCALED_IMU2")
    assert r["ours"]["roll_rms_deg"] <= GOAL_ROLL_PITCH_DEG and r["ours"]["pitch_rms_deg"] <= GOAL_ROLL_PITCH_DEG
    assert r["ours"]["yaw_rms_deg"] <= GOAL_YAW_DEG


def test_thunder_bays_field_costs_the_heading():
    """With the field hard-coded for Thunder Bay (D -3.8 deg), Canberra's heading is off by
    about the declination difference, 16 deg."""
    p = EstimatorParams(ecf=EcfParams(mag_field_ned=(0.15605, -0.01041, 0.54099)))
    r = estimator_accuracy(LOG, p)
    assert r["reference_field"]["model"] == "config"
    assert r["ours"]["yaw_rms_deg"] > 10.0


def test_ardupilot_stamp_meanings_help(result):
    """ARDUPILOT_TIMING against stamps taken as measurement times: the total attitude error
    falls (the held, averaged compass reading and the late GPS velocity, both undone)."""
    plain = estimator_accuracy(LOG, decoder=Decoder(gps_raw_velocity=True))
    assert result["ours"]["angle_rms_deg"] < 0.8 * plain["ours"]["angle_rms_deg"]
    # and emitting every repeated compass reading as new (no hold) is worse still
    repeated = estimator_accuracy(LOG, decoder=Decoder(gps_raw_velocity=True, mag_repeat_s=0.0))
    assert repeated["ours"]["yaw_rms_deg"] > plain["ours"]["yaw_rms_deg"]


def test_ardupilot_timing_is_what_the_log_shows():
    msgs, _ = read_tlog(LOG)
    # the compass reading in RAW_IMU changes every 0.1 s (ArduCopter reads it at 10 Hz)
    raw = np.array([(m.time_usec * 1e-6, m.xmag, m.ymag, m.zmag) for _, m in msgs if m.get_type() == "RAW_IMU"])
    changed = np.any(np.diff(raw[:, 1:], axis=0) != 0, axis=1)
    hold = np.median(np.diff(raw[1:][changed, 0]))
    assert abs(hold - 0.1) < 0.002 and MAG_REPEAT_S < hold and ARDUPILOT_TIMING["mag_delay_s"] == pytest.approx(hold / 2, abs=0.005)
    # GPS_RAW_INT's velocity (each fix once) against the EKF's GLOBAL_POSITION_INT velocity
    fixes, seen = [], set()
    for _, m in msgs:
        if m.get_type() == "GPS_RAW_INT" and m.time_usec not in seen:
            seen.add(m.time_usec)
            c = math.radians(m.cog * 1e-2)
            fixes.append((m.time_usec * 1e-6, m.vel * 1e-2 * math.cos(c), m.vel * 1e-2 * math.sin(c)))
    g = np.array(fixes)
    ekf = np.array([(m.time_boot_ms * 1e-3, m.vx * 1e-2, m.vy * 1e-2) for _, m in msgs
                    if m.get_type() == "GLOBAL_POSITION_INT"])
    lags = np.arange(0.0, 0.3, 0.01)
    err = [np.sqrt(np.mean((np.interp(g[:, 0] - L, ekf[:, 0], ekf[:, 1]) - g[:, 1]) ** 2
                           + (np.interp(g[:, 0] - L, ekf[:, 0], ekf[:, 2]) - g[:, 2]) ** 2)) for L in lags]
    best = float(lags[int(np.argmin(err))])
    print(f"\ncompass hold {hold:.4f} s; GPS velocity lag {best:.2f} s")
    assert abs(best - ARDUPILOT_TIMING["gps_delay_s"]) <= 0.03


def test_decoder_emits_a_held_reading_once_and_shifts_stamps():
    from pymavlink.dialects.v20 import ardupilotmega as mav

    def raw(t_us, mag):
        return mav.MAVLink_raw_imu_message(t_us, 0, 0, -1000, 0, 0, 0, *mag)

    d = Decoder(mag_delay_s=0.05)
    out = [d.decode(raw(1_000_000 + 5000 * k, (200, 50, -500))) for k in range(40)]  # 0.2 s, one value
    mags = [r for recs in out for r in recs if type(r).__name__ == "MagSample"]
    # first appearance, then (a still compass) again after MAG_REPEAT_S
    t_mag = np.array([m.t_s for m in mags])
    assert t_mag[0] == pytest.approx(0.95) and 2 <= len(t_mag) <= 3
    assert np.all(np.diff(t_mag) >= MAG_REPEAT_S - 1e-9) and np.all(np.diff(t_mag) <= MAG_REPEAT_S + 0.005)
    recs = d.decode(raw(1_200_000, (201, 50, -500)))  # a new value: emitted at once
    assert len(recs) == 2 and recs[1].t_s == pytest.approx(1.15)
    g = Decoder(gps_delay_s=0.1)
    fix = mav.MAVLink_gps_raw_int_message(2_000_000, 3, -353632610, 1491652299, 584000, 100, 100, 0, 0, 10)
    assert g.decode(fix)[0].t_s == pytest.approx(1.9)
