"""Inertia by the pendulum method (thesis 2.1): (2.10), the FFT method of 2.1.2, the command."""
import math
import struct

import numpy as np
import pytest
from click.testing import CliRunner

from sitl_ctl.cli import main
from sitl_ctl.inertia import (InertiaError, free_oscillation, analyse_oscillation, inertia_from_frequency, inertia_from_omega,
                              load_csv, load_tlog)

DEG = math.pi / 180
TABLE_2_1_HZ = {"roll": 0.9605, "pitch": 0.8248, "yaw": 0.8821}


swing = free_oscillation


@pytest.fixture
def rng():
    return np.random.default_rng(2018)


# ----------------------------------------------------------------------------- (2.10)

def test_table_2_1_yaw_and_roll_pitch_recomputed():
    # Yaw agrees with Table 2.1; roll/pitch recompute to 0.00851 / 0.01308.
    assert inertia_from_frequency(0.526, 0.1125, 0.8821) == pytest.approx(0.01224, abs=5e-6)
    assert inertia_from_frequency(0.526, 0.0905, 0.9605) == pytest.approx(0.00851, abs=5e-6)
    assert inertia_from_frequency(0.526, 0.0905, 0.8248) == pytest.approx(0.01308, abs=5e-6)


def test_2_9_and_2_10_are_inverse():
    m, g, l, inertia = 0.526, 9.81, 0.1, 0.0123
    w = math.sqrt(m * g * l / (inertia + m * l * l))  # (2.9)
    assert inertia_from_omega(m, l, w, g) == pytest.approx(inertia, rel=1e-12)


@pytest.mark.parametrize("kw, match", [
    ({"mass_kg": -0.5}, "mass must be a positive"),
    ({"mass_kg": 0.0}, "mass must be a positive"),
    ({"arm_m": float("nan")}, "arm must be a positive"),
    ({"frequency_hz": -1.0}, "frequency must be a positive"),
    ({"frequency_hz": 5.0}, "too high for a point pendulum"),
])
def test_bad_numbers(kw, match):
    args = {"mass_kg": 0.526, "arm_m": 0.1125, "frequency_hz": 0.8821} | kw
    with pytest.raises(InertiaError, match=match):
        inertia_from_frequency(**args)


# ----------------------------------------------------------------------------- FFT method

@pytest.mark.parametrize("axis", list(TABLE_2_1_HZ))
def test_finds_omega_n_through_noise_drift_and_98_hz(rng, axis):
    t, x, f_d = swing(rng, TABLE_2_1_HZ[axis])
    res = analyse_oscillation(t, x)
    # zero-padded FFT + parabolic interpolation: well inside one raw bin (1/40 s = 0.025 Hz)
    assert res.frequency_hz == pytest.approx(f_d, rel=5e-4)
    assert res.omega_n_rad_s == pytest.approx(2 * math.pi * res.frequency_hz)
    # the kept part is within +-10 deg of the neutral line and starts after the last larger swing
    assert np.abs(res.angle_rad[res.kept]).max() <= 10 * DEG
    assert res.t_s[res.kept][0] > 2.0 + 10.0
    assert res.snr > 1e3 and res.cycles > 20


@pytest.mark.parametrize("zeta", [0.005, 0.02, 0.05])
def test_damping_ratio_from_the_envelope(rng, zeta):
    t, x, f_d = swing(rng, 0.8821, zeta=zeta, a0_deg=12.0, duration_s=40.0)
    res = analyse_oscillation(t, x)
    assert res.zeta == pytest.approx(zeta, rel=0.15)


def test_picks_the_first_peak_not_the_highest(rng):
    t, x, f_d = swing(rng, 0.8821)
    x = x + 3 * DEG * np.sin(2 * math.pi * 7.3 * t)  # a larger line higher in the band
    res = analyse_oscillation(t, x)
    assert res.frequency_hz == pytest.approx(f_d, rel=5e-4)
    # and with a band that excludes the pendulum, the 7.3 Hz line is found instead
    assert analyse_oscillation(t, x, band_hz=(2.0, 20.0)).frequency_hz == pytest.approx(7.3, rel=1e-3)


def test_yaw_unwraps_across_180_deg(rng):
    t, x, f_d = swing(rng, 0.8821, neutral_deg=175.0, vib_deg=0.0)
    wrapped = (x + math.pi) % (2 * math.pi) - math.pi
    assert np.ptp(wrapped) > math.pi  # the record really wraps
    assert analyse_oscillation(t, wrapped).frequency_hz == pytest.approx(f_d, rel=5e-4)


def test_jittered_time_stamps_are_resampled(rng):
    # an ATTITUDE stream at ~50 Hz with +-30 % jitter (no vibration line: it would alias at 50 Hz)
    t, x, f_d = swing(rng, 0.9605, fs_hz=50.0, vib_deg=0.0, jitter=0.3)
    res = analyse_oscillation(t, x)
    assert res.resampled
    assert res.frequency_hz == pytest.approx(f_d, rel=1e-3)


def test_no_oscillation_is_rejected(rng):
    t = np.arange(0, 60, 0.01)
    noise = 0.5 * DEG * rng.normal(size=t.size) + 0.01 * t
    with pytest.raises(InertiaError, match="no oscillation"):
        analyse_oscillation(t, noise)
    with pytest.raises(InertiaError, match="no oscillation: the angle is constant"):
        analyse_oscillation(t, np.full(t.size, 0.3))


def test_too_short_records_are_rejected(rng):
    with pytest.raises(InertiaError, match="record too short: 10 samples"):
        analyse_oscillation(np.arange(10.0), np.zeros(10))
    t, x, _ = swing(rng, 0.8821, duration_s=4.0, hold_s=0.0, a0_deg=8.0)  # 1.8 cycles in 2 s
    with pytest.raises(InertiaError, match=r"record too short: 1\.\d cycles of .* Hz within \+-10 deg \(need at least 3\)"):
        analyse_oscillation(t[: t.size // 2], x[: t.size // 2])
    # never decays below the limit: nothing to keep
    t, x, _ = swing(rng, 0.8821, zeta=0.0, a0_deg=30.0, duration_s=20.0)
    with pytest.raises(InertiaError, match="only 0 samples within"):
        analyse_oscillation(t, x)


def test_bad_analysis_arguments():
    t = np.linspace(0, 10, 200)
    with pytest.raises(InertiaError, match="different lengths"):
        analyse_oscillation(t, t[:-1])
    with pytest.raises(InertiaError, match="search band"):
        analyse_oscillation(t, np.sin(t), band_hz=(5.0, 1.0))
    with pytest.raises(InertiaError, match="amplitude limit must be"):
        analyse_oscillation(t, np.sin(t), amplitude_limit_deg=-1.0)


# ----------------------------------------------------------------------------- files

def write_csv(path, t, x, header="time_s,angle", scale=1 / DEG):
    lines = ["# synthetic oscillation", header] + [f"{a:.6f},{b * scale:.6f}" for a, b in zip(t, x)]
    path.write_text("\n".join(lines) + "\n")


def test_csv_units_and_errors(tmp_path, rng):
    t, x, f_d = swing(rng, 0.8248, fs_hz=200.0, duration_s=50.0, vib_deg=0.0)
    write_csv(tmp_path / "deg.csv", t, x)
    write_csv(tmp_path / "rad.csv", t, x, header="time_s,angle_rad", scale=1.0)
    for path, unit in ((tmp_path / "deg.csv", "deg"), (tmp_path / "rad.csv", "deg")):
        tt, xx = load_csv(path, unit)
        np.testing.assert_allclose(xx, x, atol=1e-6 * DEG / DEG)
    (tmp_path / "nocol.csv").write_text("t,angle\n0,1\n")
    with pytest.raises(InertiaError, match="missing column 'time_s'"):
        load_csv(tmp_path / "nocol.csv")
    (tmp_path / "noang.csv").write_text("time_s,roll\n0,1\n")
    with pytest.raises(InertiaError, match="missing column 'angle'"):
        load_csv(tmp_path / "noang.csv")
    (tmp_path / "bad.csv").write_text("time_s,angle\n0,1\n0.1,x\n")
    with pytest.raises(InertiaError, match="row 3: not a number"):
        load_csv(tmp_path / "bad.csv")
    with pytest.raises(InertiaError, match="cannot read"):
        load_csv(tmp_path / "missing.csv")


def write_tlog(path, t, roll, pitch, yaw, with_attitude=True):
    """A tlog as MAVProxy writes it: 8-byte big-endian microseconds, then the MAVLink frame."""
    from pymavlink import mavutil

    path.touch()  # mavlink_connection treats a path that does not exist as a serial port
    mlog = mavutil.mavlink_connection(str(path), write=True)
    t0_us = 1_765_000_000_000_000
    for i, ti in enumerate(t):
        if i % 50 == 0:
            msg = mlog.mav.heartbeat_encode(2, 3, 0, 0, 4)
            mlog.write(struct.pack(">Q", t0_us + int(ti * 1e6)) + msg.pack(mlog.mav))
        if with_attitude:
            msg = mlog.mav.attitude_encode(int(round(ti * 1000)), roll[i], pitch[i], yaw[i], 0.0, 0.0, 0.0)
            mlog.write(struct.pack(">Q", t0_us + int(ti * 1e6) + 3000) + msg.pack(mlog.mav))
    mlog.close()


def test_tlog_roundtrip_and_no_attitude(tmp_path, rng):
    t, x, f_d = swing(rng, 0.9605, fs_hz=50.0, duration_s=50.0, vib_deg=0.0)
    t = np.round(t * 1000) / 1000
    write_tlog(tmp_path / "swing.tlog", t, x, 0.01 * np.ones_like(x), np.full_like(x, 2.0))
    tt, rr = load_tlog(tmp_path / "swing.tlog", "roll")
    np.testing.assert_allclose(tt, t, atol=1e-9)
    np.testing.assert_allclose(rr, x, atol=1e-6)  # float32 on the wire
    assert load_tlog(tmp_path / "swing.tlog", "yaw")[1][0] == pytest.approx(2.0)
    write_tlog(tmp_path / "hb.tlog", t[:200], x, x, x, with_attitude=False)
    with pytest.raises(InertiaError, match=r"no ATTITUDE messages in the log \(found: HEARTBEAT x4\)"):
        load_tlog(tmp_path / "hb.tlog", "roll")
    with pytest.raises(InertiaError, match="no such file"):
        load_tlog(tmp_path / "nope.tlog", "roll")


# ----------------------------------------------------------------------------- the command

def run(*args):
    return CliRunner().invoke(main, ["inertia", *args], catch_exceptions=False)


def test_cli_from_numbers_prints_table_2_1_yaw():
    r = run("--mass", "0.526", "--arm", "0.1125", "--frequency-hz", "0.8821")
    assert r.exit_code == 0, r.output
    assert "I = 0.0122" in r.output and "5.5424 rad/s" in r.output


@pytest.mark.parametrize("args, match", [
    (["--mass", "-0.526", "--arm", "0.1125", "--frequency-hz", "0.8821"], "mass must be a positive"),
    (["--mass", "0.526", "--arm", "0.1125"], "exactly one of --frequency-hz, --csv or --tlog"),
    (["--mass", "0.526", "--arm", "0.1125", "--tlog", "x.tlog"], "--tlog needs --axis"),
    (["--mass", "0.526", "--arm", "0.1125", "--csv", "missing.csv"], "cannot read missing.csv"),
])
def test_cli_bad_input_is_a_clear_error(args, match):
    r = run(*args)
    assert r.exit_code != 0
    assert match in r.output
    assert "Traceback" not in r.output


def test_cli_csv_yaw_gives_table_2_1_inertia(tmp_path, rng):
    # a yaw swing at Table 2.1's 0.8821 Hz (damping small enough that f_d = f_n to 1e-5)
    t, x, f_d = swing(rng, 0.8821, fs_hz=250.0, duration_s=60.0, zeta=0.004, a0_deg=15.0)
    write_csv(tmp_path / "yaw.csv", t, x, header="time_s,angle_rad", scale=1.0)
    r = run("--mass", "0.526", "--arm", "0.1125", "--csv", str(tmp_path / "yaw.csv"), "--axis", "yaw")
    assert r.exit_code == 0, r.output
    assert "I = 0.0122" in r.output, r.output


def test_cli_tlog_with_plots(tmp_path, rng):
    t, x, f_d = swing(rng, 0.9605, fs_hz=50.0, duration_s=45.0, vib_deg=0.0)
    write_tlog(tmp_path / "swing.tlog", t, x, 0 * x, 0 * x)
    r = run("--mass", "0.526", "--arm", "0.0905", "--tlog", str(tmp_path / "swing.tlog"), "--axis", "roll",
            "--plot", str(tmp_path / "fig"))
    assert r.exit_code == 0, r.output
    f_printed = float(r.output.split("omega_n = ")[1].split("(")[1].split(" Hz")[0])
    assert f_printed == pytest.approx(f_d, rel=1e-3)
    for name in ("inertia_roll_oscillation.png", "inertia_roll_fft.png"):
        p = tmp_path / "fig" / name
        assert p.exists() and p.stat().st_size > 10_000


def test_cli_no_oscillation_in_file(tmp_path, rng):
    t = np.arange(0, 30, 0.02)
    write_csv(tmp_path / "flat.csv", t, 0.2 * DEG * rng.normal(size=t.size))
    r = run("--mass", "0.526", "--arm", "0.1125", "--csv", str(tmp_path / "flat.csv"))
    assert r.exit_code == 1 and "no oscillation" in r.output


def test_peaks_and_prominences_equal_scipy_find_peaks():
    """The run-time peak finder gives scipy's peaks and prominences on noisy spectra,
    plateaus, flat and monotone records."""
    from sitl_ctl.inertia import peaks_with_prominence

    find_peaks = pytest.importorskip("scipy.signal").find_peaks
    gen = np.random.default_rng(7)
    cases = [gen.standard_normal(n) for n in (3, 10, 257, 2000)]
    cases += [np.round(gen.standard_normal(300), 1), np.zeros(20), np.arange(20.0), np.arange(20.0)[::-1],
              np.array([0, 1, 1, 1, 0, 2, 2, 0, 3.0]), np.array([1.0, 2.0])]
    for x in cases:
        peaks, props = find_peaks(x, prominence=0.0)
        ours, prom = peaks_with_prominence(x)
        assert np.array_equal(ours, peaks)
        assert np.array_equal(prom, props["prominences"])
