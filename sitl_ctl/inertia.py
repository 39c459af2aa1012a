"""Moment of inertia by the pendulum method of thesis 2.1.

(2.9):  omega_n = sqrt(m g l / (I + m l^2))
(2.10): I = m g l / omega_n^2 - m l^2, with omega_n in rad/s.

omega_n comes either from a number (``--frequency-hz``) or from a recorded free oscillation
(``--csv`` or ``--tlog``), analysed as in 2.1.2:

1. the angle is unwrapped (yaw crosses +-180 deg) and a straight line (the neutral angle
   plus any drift of the estimator) is fitted to the whole record and removed;
2. only the part whose amplitude is within +-10 deg is kept, so that sin(theta) ~ theta of
   (2.6) holds: the record from the last sample beyond the limit onwards (a free
   oscillation decays, so this is the small-amplitude tail);
3. that part is resampled on a uniform grid if its time stamps are not uniform (a tlog's
   ATTITUDE stream jitters), detrended again, Hann-windowed and zero-padded; its FFT
   magnitude is searched for peaks in a band (default 0.2-20 Hz): below it is the near-DC
   peak the thesis's figures show, above it the ~98 Hz vibration peak it saw;
4. the first (lowest-frequency) prominent peak in the band is omega_n — the thesis's
   "first visible peak" — refined by parabolic interpolation of the log-magnitude around
   the peak bin (exact for a Gaussian-shaped peak, within 1e-3 bins for a Hann window).

A record with no peak well above the noise floor, or too few cycles within +-10 deg, is
rejected with an error that says so.
"""
from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path

import click
import numpy as np

from sitl_ctl.extras import load, require


class InertiaError(ValueError):
    """Bad input to the inertia method; the message says what is wrong."""


def _check_positive(name: str, val) -> float:
    if not (isinstance(val, (int, float)) and not isinstance(val, bool) and math.isfinite(val) and val > 0):
        raise InertiaError(f"{name} must be a positive finite number, got {val!r}")
    return float(val)


def inertia_from_omega(mass_kg: float, arm_m: float, omega_n_rad_s: float, g_m_s2: float = 9.81) -> float:
    """(2.10): I = m g l / omega_n^2 - m l^2."""
    for name, val in (("mass", mass_kg), ("arm", arm_m), ("omega_n", omega_n_rad_s), ("g", g_m_s2)):
        _check_positive(name, val)
    inertia = mass_kg * g_m_s2 * arm_m / omega_n_rad_s**2 - mass_kg * arm_m**2
    if inertia <= 0:
        f_hz = omega_n_rad_s / (2 * math.pi)
        raise InertiaError(
            f"(2.10) gives I = {inertia:.3g} kg*m^2 <= 0: a frequency of {f_hz:.4g} Hz is too high "
            f"for a point pendulum of length {arm_m} m (limit {math.sqrt(g_m_s2 / arm_m) / (2 * math.pi):.4f} Hz)"
        )
    return inertia


def inertia_from_frequency(mass_kg: float, arm_m: float, frequency_hz: float, g_m_s2: float = 9.81) -> float:
    """(2.10) with omega_n = 2 pi f."""
    _check_positive("frequency", frequency_hz)
    return inertia_from_omega(mass_kg, arm_m, 2.0 * math.pi * frequency_hz, g_m_s2)


# ---------------------------------------------------------------------------------------
# Reading a recorded oscillation
# ---------------------------------------------------------------------------------------


class Axis(str, Enum):
    ROLL = "roll"
    PITCH = "pitch"
    YAW = "yaw"


_DEG = math.pi / 180.0


def load_csv(path: str | Path, angle_unit: str = "deg") -> tuple[np.ndarray, np.ndarray]:
    """(t_s, angle_rad) from a CSV with a header naming ``time_s`` and ``angle``.

    ``angle_deg`` or ``angle_rad`` may stand for ``angle`` (the unit then comes from the
    name and must agree with ``angle_unit`` if that is given explicitly). Lines starting
    with '#' are comments.
    """
    path = Path(path)
    if angle_unit not in ("deg", "rad"):
        raise InertiaError(f"angle unit must be 'deg' or 'rad', got {angle_unit!r}")
    try:
        text = path.read_text()
    except OSError as exc:
        raise InertiaError(f"cannot read {path}: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise InertiaError(f"{path}: not a text CSV (binary data; a tlog goes to --tlog)") from None
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise InertiaError(f"{path}: empty file (expected a header with columns time_s, angle)")
    reader = csv.reader(lines)
    header = [h.strip() for h in next(reader)]
    if "time_s" not in header:
        raise InertiaError(f"{path}: missing column 'time_s' (columns found: {', '.join(header)})")
    angle_cols = [c for c in ("angle", "angle_deg", "angle_rad") if c in header]
    if not angle_cols:
        raise InertiaError(f"{path}: missing column 'angle' (or 'angle_deg'/'angle_rad'; columns found: {', '.join(header)})")
    col = angle_cols[0]
    unit = {"angle": angle_unit, "angle_deg": "deg", "angle_rad": "rad"}[col]
    it, ia = header.index("time_s"), header.index(col)
    t, a = [], []
    for lineno, row in enumerate(reader, start=2):
        if len(row) <= max(it, ia):
            raise InertiaError(f"{path}: data row {lineno} has {len(row)} fields, header has {len(header)}")
        try:
            t.append(float(row[it]))
            a.append(float(row[ia]))
        except ValueError:
            raise InertiaError(f"{path}: data row {lineno}: not a number in {row[it]!r} or {row[ia]!r}") from None
    t_s, ang = np.array(t), np.array(a)
    if unit == "deg":
        ang = ang * _DEG
    return t_s, ang


def load_tlog(path: str | Path, axis: Axis | str) -> tuple[np.ndarray, np.ndarray]:
    """(t_s, angle_rad) of one axis from the ATTITUDE messages of a MAVLink telemetry log.

    Time is the autopilot's ``time_boot_ms`` (the sample time, free of the link's jitter);
    when it is absent or not increasing (all zero, a reboot), the log's own 8-byte
    timestamps are used.
    """
    from pymavlink import mavutil

    axis = Axis(axis)
    path = Path(path)
    if not path.is_file():
        raise InertiaError(f"cannot read {path}: no such file")
    try:
        conn = mavutil.mavlink_connection(str(path), notimestamps=False, robust_parsing=True)
    except Exception as exc:  # pymavlink raises many kinds on a malformed file
        raise InertiaError(f"{path}: not a readable MAVLink log ({exc})") from None
    boot_s, log_s, ang = [], [], []
    seen: dict[str, int] = {}
    try:
        while True:
            msg = conn.recv_match(blocking=False)
            if msg is None:
                break
            mtype = msg.get_type()
            seen[mtype] = seen.get(mtype, 0) + 1
            if mtype != "ATTITUDE":
                continue
            boot_s.append(msg.time_boot_ms * 1e-3)
            log_s.append(getattr(msg, "_timestamp", 0.0))
            ang.append(getattr(msg, axis.value))
    finally:
        conn.close()
    if not ang:
        found = ", ".join(f"{k} x{v}" for k, v in sorted(seen.items()) if k != "BAD_DATA") or "nothing MAVLink"
        raise InertiaError(f"{path}: no ATTITUDE messages in the log (found: {found})")
    boot, logt = np.array(boot_s), np.array(log_s)
    t_s = boot if np.all(np.diff(boot) > 0) else logt
    return t_s, np.array(ang, dtype=float)


# ---------------------------------------------------------------------------------------
# Analysis (2.1.2)
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class OscillationAnalysis:
    """What the FFT method found; arrays for the plots of Figs 2.2-2.7."""

    frequency_hz: float
    omega_n_rad_s: float
    t_s: np.ndarray  # the whole record (after sorting), s
    angle_rad: np.ndarray  # the whole record minus its fitted neutral line, rad
    kept: slice  # the part within the amplitude limit
    sample_rate_hz: float
    resampled: bool
    freqs_hz: np.ndarray  # spectrum of the kept part
    magnitude: np.ndarray
    peak_index: int  # bin of the chosen peak (before interpolation)
    band_hz: tuple[float, float]
    snr: float  # peak power over the median in-band power
    cycles: float  # cycles of omega_n inside the kept part
    zeta: float | None = None  # damping ratio from the envelope (information only)
    notes: list[str] = field(default_factory=list)


MIN_SAMPLES = 32
MIN_CYCLES = 3.0
MIN_SNR = 25.0  # peak / median power in band; a noise-only periodogram stays below ~10


def _linear_detrend(t: np.ndarray, x: np.ndarray) -> np.ndarray:
    a = np.vstack([t - t.mean(), np.ones_like(t)]).T
    coef, *_ = np.linalg.lstsq(a, x, rcond=None)
    return x - a @ coef


def analyse_oscillation(t_s, angle_rad, band_hz: tuple[float, float] = (0.2, 20.0), amplitude_limit_deg: float = 10.0,
                        pad_factor: int = 16, min_cycles: float = MIN_CYCLES) -> OscillationAnalysis:
    """Natural frequency of a free oscillation by the FFT method of 2.1.2 (module docstring)."""
    t = np.asarray(t_s, dtype=float).reshape(-1)
    x = np.asarray(angle_rad, dtype=float).reshape(-1)
    notes: list[str] = []
    if t.shape != x.shape:
        raise InertiaError(f"time and angle have different lengths ({t.size} and {x.size})")
    good = np.isfinite(t) & np.isfinite(x)
    if not np.all(good):
        notes.append(f"dropped {int((~good).sum())} non-finite samples")
        t, x = t[good], x[good]
    if t.size < MIN_SAMPLES:
        raise InertiaError(f"record too short: {t.size} samples (need at least {MIN_SAMPLES})")
    lo_hz, hi_hz = float(band_hz[0]), float(band_hz[1])
    if not (math.isfinite(lo_hz) and math.isfinite(hi_hz) and 0 <= lo_hz < hi_hz):
        raise InertiaError(f"search band must satisfy 0 <= low < high, got {band_hz}")
    _check_positive("amplitude limit", amplitude_limit_deg)
    order = np.argsort(t, kind="stable")
    t, x = t[order], x[order]
    keep_t = np.concatenate([[True], np.diff(t) > 0])
    if not np.all(keep_t):
        notes.append(f"dropped {int((~keep_t).sum())} samples with repeated time stamps")
        t, x = t[keep_t], x[keep_t]
    if t.size < MIN_SAMPLES:
        raise InertiaError(f"record too short: {t.size} distinct time stamps (need at least {MIN_SAMPLES})")

    x = np.unwrap(x)  # yaw crosses +-pi; a no-op for roll and pitch within +-180 deg
    centred = _linear_detrend(t, x)  # neutral angle + drift removed (step 1)
    if np.ptp(centred) < 1e-6:
        raise InertiaError("no oscillation: the angle is constant over the record")

    limit = amplitude_limit_deg * _DEG  # step 2: (2.6) needs sin(theta) ~ theta
    beyond = np.flatnonzero(np.abs(centred) > limit)
    start = int(beyond[-1]) + 1 if beyond.size else 0
    if beyond.size:
        notes.append(f"kept t >= {t[start]:.3f} s (|angle| <= {amplitude_limit_deg:g} deg after the last larger swing)"
                     if start < t.size else "no sample within the limit")
    kept = slice(start, t.size)
    tk, xk = t[kept], x[kept]
    if tk.size < MIN_SAMPLES:
        raise InertiaError(
            f"record too short: only {tk.size} samples within +-{amplitude_limit_deg:g} deg of the neutral angle "
            f"(need at least {MIN_SAMPLES}); record longer after the swing has decayed below the limit")

    dt = np.diff(tk)
    dt_med = float(np.median(dt))
    resampled = bool(np.max(np.abs(dt - dt_med)) > 0.01 * dt_med)
    if resampled:  # step 3: uniform grid at the median interval
        n = int(math.floor((tk[-1] - tk[0]) / dt_med)) + 1
        tu = tk[0] + dt_med * np.arange(n)
        xk = np.interp(tu, tk, xk)
        tk = tu
        notes.append(f"resampled {tk.size} samples onto a uniform {1 / dt_med:.2f} Hz grid")
    fs = 1.0 / dt_med
    nyq = 0.5 * fs
    if lo_hz >= nyq:
        raise InertiaError(f"search band starts at {lo_hz} Hz, above the Nyquist frequency {nyq:.3g} Hz of the record")
    if hi_hz > nyq:
        notes.append(f"search band clipped to the Nyquist frequency {nyq:.3g} Hz")
        hi_hz = nyq

    xk = _linear_detrend(tk, xk)
    n = xk.size
    window = np.hanning(n)
    nfft = 1 << int(math.ceil(math.log2(n * pad_factor)))
    spec = np.fft.rfft(xk * window, nfft)
    mag = np.abs(spec) * 2.0 / window.sum()  # amplitude spectrum: a sinusoid of amplitude A peaks ~A
    freqs = np.fft.rfftfreq(nfft, d=dt_med)

    in_band = (freqs >= lo_hz) & (freqs <= hi_hz)
    idx_band = np.flatnonzero(in_band)
    if idx_band.size < 3:
        raise InertiaError(f"record too short: the band {lo_hz}-{hi_hz} Hz holds fewer than 3 spectral bins")
    power = mag**2
    band_power = power[idx_band]
    peaks, prom = peaks_with_prominence(band_power)
    floor = float(np.median(band_power))
    if peaks.size == 0:
        raise InertiaError(f"no oscillation: the spectrum has no peak between {lo_hz:g} and {hi_hz:g} Hz")
    # step 4: the first prominent peak (>= 25 % of the largest prominence), not simply the highest
    candidates = peaks[prom >= 0.25 * prom.max()]
    k = int(idx_band[candidates[0]])
    snr = float(power[k] / floor) if floor > 0 else math.inf
    if snr < MIN_SNR:
        raise InertiaError(
            f"no oscillation: the largest peak between {lo_hz:g} and {hi_hz:g} Hz stands only {snr:.1f}x above the "
            f"noise floor in power (need {MIN_SNR:g}x); is this a free oscillation?")
    # parabolic interpolation of log|X| around the peak bin
    if 0 < k < mag.size - 1 and mag[k - 1] > 0 and mag[k + 1] > 0:
        a, b, c = np.log(mag[k - 1]), np.log(mag[k]), np.log(mag[k + 1])
        denom = a - 2 * b + c
        delta = 0.5 * (a - c) / denom if denom < 0 else 0.0
    else:
        delta = 0.0
    f_hz = float(freqs[k] + delta * (freqs[1] - freqs[0]))
    cycles = f_hz * (tk[-1] - tk[0] + dt_med)
    if cycles < min_cycles:
        raise InertiaError(
            f"record too short: {cycles:.1f} cycles of {f_hz:.4g} Hz within +-{amplitude_limit_deg:g} deg "
            f"(need at least {min_cycles:g})")
    zeta = damping_ratio(xk, dt_med, f_hz)
    return OscillationAnalysis(
        frequency_hz=f_hz, omega_n_rad_s=2 * math.pi * f_hz, t_s=t, angle_rad=centred, kept=kept,
        sample_rate_hz=fs, resampled=resampled, freqs_hz=freqs, magnitude=mag, peak_index=k,
        band_hz=(lo_hz, hi_hz), snr=snr, cycles=cycles, zeta=zeta, notes=notes)


def damping_ratio(x: np.ndarray, dt_s: float, f_hz: float, half_width: float = 0.3) -> float | None:
    """Damping ratio zeta of a decaying oscillation at f_hz, from its envelope (for information).

    The spectrum is kept within +-30 % of f_hz on the positive side only, so the inverse FFT
    is the analytic signal of the band-passed record; ln|.| decays as -zeta omega_n t, fitted
    over the middle 80 % (the ends carry the filter's transients) until it has fallen to 10 %. (2.6) has no damping: the
    FFT peak is the damped omega_d = omega_n sqrt(1 - zeta^2), which for zeta = 0.05 is 0.13 %
    below omega_n; the command reports zeta so the user can judge. None if it cannot tell.
    """
    n = x.size
    spec = np.fft.fft(x)
    freqs = np.fft.fftfreq(n, d=dt_s)
    keep = (freqs > f_hz * (1 - half_width)) & (freqs < f_hz * (1 + half_width))
    if keep.sum() < 2:
        return None
    analytic = np.fft.ifft(np.where(keep, 2.0 * spec, 0.0))
    env = np.abs(analytic)
    i0, i1 = int(0.1 * n), int(0.9 * n)
    if i1 - i0 < 8 or np.any(env[i0:i1] <= 0):
        return None
    # stop where the envelope has fallen to 10 % of its start: beyond, noise flattens it
    below = np.flatnonzero(env[i0:i1] < 0.1 * env[i0])
    if below.size:
        i1 = i0 + int(below[0])
    if (i1 - i0) * dt_s * f_hz < 1.0:
        return None
    t = np.arange(i0, i1) * dt_s
    slope = np.polyfit(t, np.log(env[i0:i1]), 1)[0]
    sigma = max(-slope, 0.0)
    w_d = 2 * math.pi * f_hz
    return float(sigma / math.hypot(w_d, sigma))


def peaks_with_prominence(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Local maxima of ``x`` (a plateau counts once, at its middle; the ends never) and each
    one's topographic prominence: its height above the higher of the lowest points between it
    and the nearest higher sample on either side (or the end). The same peaks and numbers as
    scipy.signal.find_peaks(x, prominence=0) (tested equal), without needing scipy at run time."""
    x = np.asarray(x, dtype=float)
    n = x.size
    peaks = []
    i = 1
    while i < n - 1:
        if x[i - 1] < x[i]:
            ahead = i + 1
            while ahead < n - 1 and x[ahead] == x[i]:
                ahead += 1
            if x[ahead] < x[i]:
                peaks.append((i + ahead - 1) // 2)
                i = ahead
        i += 1
    prom = np.empty(len(peaks))
    for j, p in enumerate(peaks):
        top = x[p]
        left_min = top
        k = p
        while k >= 0 and x[k] <= top:
            left_min = min(left_min, x[k])
            k -= 1
        right_min = top
        k = p
        while k < n and x[k] <= top:
            right_min = min(right_min, x[k])
            k += 1
        prom[j] = top - max(left_min, right_min)
    return np.asarray(peaks, dtype=np.intp), prom


def free_oscillation(rng: np.random.Generator, f_n_hz: float, *, fs_hz=500.0, duration_s=60.0, hold_s=2.0, a0_deg=30.0, zeta=0.01, noise_deg=0.2,
          drift_deg_s=0.3, vib_deg=1.0, vib_hz=98.0, neutral_deg=0.0, jitter=0.0):
    """A released pendulum: held at a0 for hold_s, then a damped free oscillation at f_n.

    Plus white noise, a drift (linear + a slow quadratic bend) and a vibration line at vib_hz,
    like the records of Figs 2.2-2.7 (a stand-in record for examples and tests).
    Returns (t_s, angle_rad, f_damped_hz).
    """
    n = int(duration_s * fs_hz)
    t = np.arange(n) / fs_hz
    if jitter:
        t = t + rng.uniform(-jitter, jitter, n) / fs_hz
    w_n = 2 * math.pi * f_n_hz
    w_d = w_n * math.sqrt(1 - zeta**2)
    tau = np.clip(t - hold_s, 0.0, None)
    x = a0_deg * np.exp(-zeta * w_n * tau) * (np.cos(w_d * tau) + zeta / math.sqrt(1 - zeta**2) * np.sin(w_d * tau))
    x = x + drift_deg_s * t + 0.002 * (t - duration_s / 2) ** 2
    x = x + vib_deg * np.sin(2 * math.pi * vib_hz * t + 0.3) + noise_deg * rng.normal(size=n) + neutral_deg
    return t, x * _DEG, w_d / (2 * math.pi)


def plot_analysis(res: OscillationAnalysis, out_dir: str | Path, axis: str = "angle",
                  amplitude_limit_deg: float = 10.0) -> list[Path]:
    """The oscillation (like Figs 2.2/2.4/2.6) and its spectrum (Figs 2.3/2.5/2.7) as PNGs."""
    matplotlib = load("matplotlib", "the inertia plot")
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    name = "" if axis == "angle" else axis.capitalize() + " "
    paths = []

    def finish(fig, ax, legend_loc: str, file_name: str) -> None:
        ax.legend(loc=legend_loc, fontsize=8)
        fig.tight_layout()
        p = out / file_name
        fig.savefig(p, dpi=120)
        plt.close(fig)
        paths.append(p)

    fig, ax = plt.subplots(figsize=(8, 4))
    deg = res.angle_rad / _DEG
    ax.plot(res.t_s, deg, color="0.6", lw=0.8, label="whole record (neutral line removed)")
    ax.plot(res.t_s[res.kept], deg[res.kept], color="C0", lw=1.0, label=f"used: within ±{amplitude_limit_deg:g}°")
    for s in (-1, 1):
        ax.axhline(s * amplitude_limit_deg, color="C3", ls="--", lw=0.8)
    ax.set_xlabel("time (s)")
    ax.set_ylabel(f"{axis} angle (deg)")
    ax.set_title(f"Oscillation of the {name}Angle")
    ax.grid(True, alpha=0.3)
    finish(fig, ax, "upper right", f"inertia_{axis}_oscillation.png")

    fig, ax = plt.subplots(figsize=(8, 4))
    mag_deg = res.magnitude / _DEG
    ax.plot(res.freqs_hz, mag_deg, color="C0", lw=0.8)
    ax.axvspan(res.band_hz[0], res.band_hz[1], color="C2", alpha=0.08, label=f"search band {res.band_hz[0]:g}-{res.band_hz[1]:g} Hz")
    k = res.peak_index
    ax.plot(res.freqs_hz[k], mag_deg[k], "v", color="C3", ms=8,
            label=f"first peak: {res.frequency_hz:.4f} Hz ({res.omega_n_rad_s:.4f} rad/s)")
    ax.annotate(f"{res.frequency_hz:.4f} Hz", (res.freqs_hz[k], mag_deg[k]), textcoords="offset points",
                xytext=(8, 4), fontsize=8)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlim(max(res.freqs_hz[1], 1e-3), res.freqs_hz[-1])
    ax.set_ylim(max(mag_deg[1:].min(), mag_deg.max() * 1e-8), mag_deg.max() * 3)
    ax.set_xlabel("frequency (Hz)")
    ax.set_ylabel("|FFT| amplitude (deg)")
    ax.set_title(f"FFT of the {name}Angle")
    ax.grid(True, which="both", alpha=0.3)
    finish(fig, ax, "lower left", f"inertia_{axis}_fft.png")
    return paths


# ---------------------------------------------------------------------------------------
# The command
# ---------------------------------------------------------------------------------------


@click.command("inertia")
@click.option("--mass", "mass_kg", type=float, default=None, help="Vehicle mass m (kg), e.g. 0.526. Required.")
@click.option("--arm", "arm_m", type=float, default=None,
              help="Distance l from the centre to the suspension point (m), e.g. 0.1125 (Table 2.1, yaw).")
@click.option("--frequency-hz", type=float, default=None, help="Natural frequency of the oscillation (Hz), if known.")
@click.option("--csv", "csv_path", type=click.Path(dir_okay=False), default=None,
              help="Recorded oscillation: CSV with columns time_s and angle (see --angle-unit).")
@click.option("--tlog", "tlog_path", type=click.Path(dir_okay=False), default=None,
              help="Recorded oscillation: MAVLink telemetry log with ATTITUDE messages (needs --axis).")
@click.option("--axis", type=click.Choice([a.value for a in Axis]), default=None,
              help="Which ATTITUDE angle of the tlog to analyse (also labels the plots).")
@click.option("--angle-unit", type=click.Choice(["deg", "rad"]), default="deg", show_default=True,
              help="Unit of the CSV 'angle' column.")
@click.option("--band-hz", type=(float, float), default=(0.2, 20.0), show_default=True,
              help="Search band for the first peak: above the near-DC peak, below the ~98 Hz vibration peak.")
@click.option("--amplitude-limit-deg", type=float, default=10.0, show_default=True,
              help="Keep only the part within +- this amplitude (2.1.2; small-angle (2.6)).")
@click.option("--plot", "plot_dir", type=click.Path(file_okay=False), default=None,
              help="Write the oscillation and its spectrum (like Figs 2.2-2.7) as PNGs into this folder.")
@click.option("--g", "g_m_s2", type=float, default=9.81, show_default=True, help="Gravity (m/s^2).")
@click.option("--write-example", "example_path", type=click.Path(dir_okay=False), default=None,
              help="Write a stand-in record (CSV, deg) of the yaw swing of Table 2.1 (0.8821 Hz, released from 30 deg, "
                   "noise, drift and a 98 Hz vibration line, seeded) and exit: something to try the analysis on.")
def inertia_cmd(mass_kg: float | None, arm_m: float | None, frequency_hz: float | None, csv_path: str | None,
                tlog_path: str | None, axis: str | None, angle_unit: str, band_hz: tuple[float, float],
                amplitude_limit_deg: float, plot_dir: str | None, g_m_s2: float, example_path: str | None) -> None:
    """Moment of inertia from a pendulum oscillation (thesis 2.1, (2.10)).

    Give the natural frequency directly, or a recorded free oscillation (CSV or tlog) from
    which it is found by FFT as in 2.1.2 (a tlog's ATTITUDE roll, pitch or yaw: --axis).

    Examples:

    \b
      sitl-ctl inertia --mass 0.526 --arm 0.1125 --frequency-hz 0.8821     # Table 2.1, yaw
      sitl-ctl inertia --write-example yaw.csv                             # a stand-in record
      sitl-ctl inertia --mass 0.526 --arm 0.1125 --csv yaw.csv --plot out/ # Figs 2.6/2.7 style
    """
    if example_path is not None:
        t, ang, _f = free_oscillation(np.random.default_rng(2018), 0.8821, fs_hz=200.0, duration_s=40.0)
        try:
            with open(example_path, "w", newline="") as fh:
                fh.write("time_s,angle\n")
                fh.writelines(f"{ti:.4f},{ai / _DEG:.4f}\n" for ti, ai in zip(t, ang))
        except OSError as exc:
            raise click.ClickException(f"cannot write {example_path}: {exc.strerror}") from None
        click.echo(f"wrote {example_path}: {t.size} samples over {t[-1]:.1f} s (time_s, angle in deg); "
                   f"try: sitl-ctl inertia --mass 0.526 --arm 0.1125 --csv {example_path}")
        return
    if mass_kg is None or arm_m is None:
        raise click.UsageError("--mass and --arm are required")
    sources = [s for s in (frequency_hz is not None, csv_path, tlog_path) if s]
    if len(sources) != 1:
        raise click.UsageError("give exactly one of --frequency-hz, --csv or --tlog")
    try:
        _check_positive("mass", mass_kg)
        _check_positive("arm", arm_m)
        _check_positive("g", g_m_s2)
    except InertiaError as exc:
        raise click.BadParameter(str(exc)) from None
    if plot_dir:
        require("matplotlib", "--plot")
    if frequency_hz is not None:
        if plot_dir:
            raise click.UsageError("--plot needs a recorded oscillation (--csv or --tlog)")
        try:
            inertia = inertia_from_frequency(mass_kg, arm_m, frequency_hz, g_m_s2)
        except InertiaError as exc:
            raise click.BadParameter(str(exc)) from None
        omega_n = 2 * math.pi * frequency_hz
        click.echo(f"omega_n = {omega_n:.4f} rad/s ({frequency_hz:.4f} Hz)")
        click.echo(f"I = {inertia:.5f} kg*m^2   (2.10): I = m g l / omega_n^2 - m l^2")
        return
    if tlog_path and axis is None:
        raise click.UsageError("--tlog needs --axis roll|pitch|yaw")
    try:
        if tlog_path:
            t, ang = load_tlog(tlog_path, axis)
            what = f"{tlog_path} ATTITUDE.{axis}"
        else:
            t, ang = load_csv(csv_path, angle_unit)
            what = f"{csv_path}"
        res = analyse_oscillation(t, ang, band_hz=band_hz, amplitude_limit_deg=amplitude_limit_deg)
        inertia = inertia_from_omega(mass_kg, arm_m, res.omega_n_rad_s, g_m_s2)
    except InertiaError as exc:
        raise click.ClickException(str(exc)) from None
    tk = res.t_s[res.kept]
    click.echo(f"record: {what}, {res.t_s.size} samples over {res.t_s[-1] - res.t_s[0]:.2f} s")
    for note in res.notes:
        click.echo(f"  {note}")
    click.echo(f"used: {tk[0]:.2f}-{tk[-1]:.2f} s at {res.sample_rate_hz:.1f} Hz, {res.cycles:.1f} cycles; "
               f"first peak in {res.band_hz[0]:g}-{res.band_hz[1]:g} Hz, {res.snr:.3g}x the noise floor")
    if res.zeta is not None:
        shift = 1.0 / math.sqrt(1.0 - min(res.zeta, 0.99) ** 2) - 1.0
        click.echo(f"damping ratio zeta ~ {res.zeta:.4f} (envelope; the undamped omega_n is {100 * shift:.3f} % above "
                   "the peak, which (2.6) neglects)")
    click.echo(f"omega_n = {res.omega_n_rad_s:.4f} rad/s ({res.frequency_hz:.4f} Hz)")
    click.echo(f"I = {inertia:.5f} kg*m^2   (2.10): I = m g l / omega_n^2 - m l^2")
    if plot_dir:
        for p in plot_analysis(res, plot_dir, axis or "angle", amplitude_limit_deg):
            click.echo(f"wrote {p}")
