"""Sensor models: gyro, accelerometer, magnetometer and GPS from the truth state.

x is the 13-state [P, V, Q, omega] of ``sitl_ctl.model.dynamics`` (Q body -> NED, R(Q)
inertial -> body, (2.30)). Every sample is built from truth plus bias plus white noise:

    gyro   = omega + b_g + n_g                          (body, rad/s)
    accel  = R(Q) (a - g e3) + b_a + n_a                (body specific force, m/s^2;
                                                          level at rest it reads -g on z)
    mag    = R(Q) m_ned + b_m + n_m                     (body, gauss)
    GPS    = geodetic(P(t - latency) + n_p), V(t - latency) + n_v

with a = V' the translational acceleration of (4.2). Biases b_g, b_a are a constant plus a
random walk, b_{k+1} = b_k + sigma_rw sqrt(dt) w_k. White noise is given as a density and
sampled as sigma = density * sqrt(rate) (a continuous white noise of that density seen by a
sampler at ``rate``, the convention of Kalibr/RotorPy's IMU models); magnetometer and GPS
noise are given directly as per-sample standard deviations.

Defaults (every number with its source):
- IMU noise densities: MPU-6000 datasheet typical values (the IMU of the APM 2.x and of the
  Pixhawk the thesis flew, Table 3.3): gyro 0.005 deg/s/sqrt(Hz), accel 400 ug/sqrt(Hz).
- Biases: assumed residuals after a ground calibration (a few tenths of a deg/s; a few
  hundredths of g), not from the thesis.
- Magnetic field: the World Magnetic Model (estimation/magfield.py, the model the estimator
  uses) at the simulated home on ``mag_year``; the defaults, Thunder Bay (Lakehead
  University, where the thesis flew) in June 2018, give about X = 15650 nT north,
  Y = -1020 nT east, Z = 54110 nT down (inclination 73.8 deg, declination -3.7 deg).
  ``mag_field_ned_gauss`` set to a value overrides the model. tests/test_sensors.py
  checks the default against an independent WMM implementation (ahrs).
- GPS: 5 Hz (a u-blox M8's usual ArduPilot rate), 0.3 m horizontal / 0.5 m vertical white
  position noise (assumed short-term noise), velocity noise 0.05 m/s horizontal (the u-blox
  NEO-M8 datasheet's velocity accuracy) and 0.08 m/s vertical (assumed), latency 0.12 s
  (about what ArduPilot assumes for a u-blox M8).
- Home: Thunder Bay, 48.42 N, 89.26 W, 200 m (approximate; the thesis gives no site).

Random draws: standard normals from the injected generator, used in the order the samples
are taken (IMU: bias random walk 6 then noise 6; magnetometer 3; GPS position 3 then
velocity 3). They are drawn in blocks into a pool (the numbers and their use are those of
drawing sample by sample; only the generator's state runs ahead), so that the compiled
sample steps (``imu_step``, ``mag_step``), which the record methods and the simulator's
fast path share, need no generator.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Mapping

import numpy as np

from sitl_ctl import geo
from sitl_ctl._jit import jit
from sitl_ctl.frames import R_ib
from sitl_ctl.params import ParamError, from_mapping, load, require
from sitl_ctl.records import GpsSample, ImuSample, MagSample

__all__ = ["SensorParams", "SensorModel", "load_sensors", "imu_kernel", "mag_kernel", "imu_step", "mag_step"]

_DEG = math.pi / 180.0
_UG = 9.80665e-6  # m/s^2 per micro-g


def _vec3(name: str, v) -> None:
    require(len(v) == 3, f"{name} needs three values, got {len(v)}")
    require(all(math.isfinite(float(c)) for c in v), f"{name} must be finite, got {v}")


@dataclass(frozen=True, slots=True)
class SensorParams:
    """Sensor noise, bias, rates, magnetic field, GPS and home (see the module docstring)."""

    # IMU ------------------------------------------------------------------------------
    imu_rate_hz: float = 400.0
    gyro_noise_density_rad_s_sqrt_hz: float = 0.005 * _DEG  # MPU-6000 typ.
    gyro_bias_rad_s: tuple[float, float, float] = (0.005, -0.004, 0.003)  # assumed residual
    gyro_bias_random_walk_rad_s_sqrt_s: float = 1e-5  # assumed
    accel_noise_density_m_s2_sqrt_hz: float = 400.0 * _UG  # MPU-6000 typ.
    accel_bias_m_s2: tuple[float, float, float] = (0.03, -0.03, 0.05)  # assumed residual
    accel_bias_random_walk_m_s2_sqrt_s: float = 1e-4  # assumed
    # Magnetometer ---------------------------------------------------------------------
    mag_rate_hz: float = 100.0
    mag_field_ned_gauss: tuple[float, float, float] | None = None  # None: the WMM at home on mag_year
    mag_year: float = 2018.42  # decimal year of the world's field: 2018-06-01, the thesis's flights
    mag_noise_std_gauss: float = 0.003  # per sample (HMC5883L/LSM303D class: ~2-3 mG)
    mag_bias_gauss: tuple[float, float, float] = (0.0, 0.0, 0.0)  # residual hard iron
    # GPS ------------------------------------------------------------------------------
    gps_rate_hz: float = 5.0
    gps_pos_noise_std_m: tuple[float, float, float] = (0.3, 0.3, 0.5)  # N, E, D per fix
    gps_vel_noise_std_m_s: tuple[float, float, float] = (0.05, 0.05, 0.08)  # N, E, D per fix (M8 0.05 m/s)
    gps_latency_s: float = 0.12
    gps_provides_velocity: bool = True
    gps_satellites: int = 12
    # Home (origin of the local NED frame) ---------------------------------------------
    home_lat_deg: float = 48.42
    home_lon_deg: float = -89.26
    home_alt_m: float = 200.0

    def __post_init__(self) -> None:
        for name in ("imu_rate_hz", "mag_rate_hz", "gps_rate_hz"):
            v = getattr(self, name)
            require(math.isfinite(v) and v > 0, f"{name} must be > 0, got {v}")
        require(self.gps_rate_hz <= 50.0, f"gps_rate_hz {self.gps_rate_hz} is not a GPS rate (<= 50 Hz)")
        for name in ("gyro_noise_density_rad_s_sqrt_hz", "gyro_bias_random_walk_rad_s_sqrt_s",
                     "accel_noise_density_m_s2_sqrt_hz", "accel_bias_random_walk_m_s2_sqrt_s",
                     "mag_noise_std_gauss", "gps_latency_s"):
            v = getattr(self, name)
            require(math.isfinite(v) and v >= 0, f"{name} must be >= 0, got {v}")
        require(self.gps_latency_s <= 2.0, f"gps_latency_s {self.gps_latency_s} s is implausible (> 2 s)")
        for name in ("gyro_bias_rad_s", "accel_bias_m_s2", "mag_bias_gauss",
                     "gps_pos_noise_std_m", "gps_vel_noise_std_m_s"):
            _vec3(name, getattr(self, name))
        require(all(s >= 0 for s in self.gps_pos_noise_std_m + self.gps_vel_noise_std_m_s),
                "GPS noise standard deviations must be >= 0")
        if self.mag_field_ned_gauss is not None:
            _vec3("mag_field_ned_gauss", self.mag_field_ned_gauss)
            require(math.sqrt(sum(c * c for c in self.mag_field_ned_gauss)) > 1e-6,
                    "mag_field_ned_gauss must not be zero")
        require(math.isfinite(self.mag_year) and 1900.0 <= self.mag_year <= 2100.0,
                f"mag_year must be a decimal year, got {self.mag_year}")
        require(self.gps_satellites >= 0, "gps_satellites must be >= 0")
        try:
            geo.as_home(self.home)
        except geo.GeoError as exc:
            raise ParamError(str(exc)) from None

    # Derived ------------------------------------------------------------------------
    @property
    def home(self) -> geo.Home:
        return geo.Home(self.home_lat_deg, self.home_lon_deg, self.home_alt_m)

    @property
    def gyro_noise_std_rad_s(self) -> float:
        """Per-sample gyro noise sigma = density * sqrt(rate)."""
        return self.gyro_noise_density_rad_s_sqrt_hz * math.sqrt(self.imu_rate_hz)

    @property
    def accel_noise_std_m_s2(self) -> float:
        return self.accel_noise_density_m_s2_sqrt_hz * math.sqrt(self.imu_rate_hz)

    @property
    def field_ned_gauss(self) -> tuple[float, float, float]:
        """The world's magnetic field (NED, gauss): the configured one, else the WMM at home."""
        if self.mag_field_ned_gauss is not None:
            return tuple(float(c) for c in self.mag_field_ned_gauss)
        from sitl_ctl.estimation.magfield import wmm_field

        return wmm_field(self.home_lat_deg, self.home_lon_deg, self.home_alt_m, self.mag_year).ned_gauss

    @property
    def mag_field_unit_ned(self) -> np.ndarray:
        m = np.array(self.field_ned_gauss, dtype=float)
        return m / np.linalg.norm(m)

    @property
    def has_noise(self) -> bool:
        """True when any noise or bias is non-zero (the simulator then defaults to ECF)."""
        vals = (self.gyro_noise_density_rad_s_sqrt_hz, self.gyro_bias_random_walk_rad_s_sqrt_s,
                self.accel_noise_density_m_s2_sqrt_hz, self.accel_bias_random_walk_m_s2_sqrt_s,
                self.mag_noise_std_gauss) + self.gyro_bias_rad_s + self.accel_bias_m_s2 \
            + self.mag_bias_gauss + self.gps_pos_noise_std_m + self.gps_vel_noise_std_m_s
        return any(v != 0.0 for v in vals)

    def noiseless(self) -> "SensorParams":
        """The same sensors with every noise and bias set to zero (rates, latency kept)."""
        z3 = (0.0, 0.0, 0.0)
        return replace(
            self, gyro_noise_density_rad_s_sqrt_hz=0.0, gyro_bias_rad_s=z3,
            gyro_bias_random_walk_rad_s_sqrt_s=0.0, accel_noise_density_m_s2_sqrt_hz=0.0,
            accel_bias_m_s2=z3, accel_bias_random_walk_m_s2_sqrt_s=0.0, mag_noise_std_gauss=0.0,
            mag_bias_gauss=z3, gps_pos_noise_std_m=z3, gps_vel_noise_std_m_s=z3,
        )


def load_sensors(source: str | Path | Mapping | None = None, table: str | None = None) -> SensorParams:
    """Defaults (``None``), or SensorParams keys from a TOML file/mapping (unknown keys raise)."""
    if source is None:
        return SensorParams()
    if isinstance(source, Mapping) and table is None:
        return from_mapping(SensorParams, source, "<sensors>")
    return load(SensorParams, source, table)


# ---------------------------------------------------------------------------------------
# Kernels (pure: new arrays out, inputs untouched)
# ---------------------------------------------------------------------------------------


@jit
def _ned_to_body(x, vx, vy, vz):
    """R(Q) v with Q = x[6:10], R of (2.30) from frames.R_ib, row by row."""
    R = R_ib(x[6:10])
    out = np.empty(3)
    for i in range(3):
        out[i] = R[i, 0] * vx + R[i, 1] * vy + R[i, 2] * vz
    return out


@jit
def imu_kernel(x, accel_ned, g, bias_g, bias_a, noise6):
    """(gyro(3), specific force(3)) in body axes: omega + b_g + n, R(Q)(a - g e3) + b_a + n."""
    # f_ned = a - g e3 ; f_b = R(Q) f_ned
    acc = _ned_to_body(x, accel_ned[0], accel_ned[1], accel_ned[2] - g)
    gyro = np.empty(3)
    for i in range(3):
        gyro[i] = x[10 + i] + bias_g[i] + noise6[i]
        acc[i] += bias_a[i] + noise6[3 + i]
    return gyro, acc


@jit
def mag_kernel(x, field_ned, bias, noise3):
    """R(Q) m_ned + b_m + n (body)."""
    out = _ned_to_body(x, field_ned[0], field_ned[1], field_ned[2])
    for i in range(3):
        out[i] += bias[i] + noise3[i]
    return out


# ---------------------------------------------------------------------------------------
# Packed sensor state and the compiled sample steps (shared by every caller)
# ---------------------------------------------------------------------------------------
#
# The model's state is one float64 array ``st`` (indices SS_*), its constants one array C
# (SC_*), the truth history for the GPS latency the rows [t, P, V] hist[h:h + n] of a
# buffer, hist_ix = [h, n] (oldest first), and the random draws come from a pool of standard
# normals ``z`` (cursor z_ix[0]) refilled from the injected generator in order. Every
# sample takes the next normals of the pool in the order the samples are taken, so the
# numbers are those of drawing from ``rng`` sample by sample (np.random.Generator's
# standard_normal(n) is n single draws in sequence); only the generator's own state runs
# ahead of what was used. ``SensorModel.imu``/``mag`` and the simulator's batched fast path
# (sim/closed_loop.py) call the same steps.
SS_NEXT_IMU, SS_NEXT_MAG, SS_NEXT_GPS, SS_LAST_IMU_T = 0, 1, 2, 3
SS_BIAS_G, SS_BIAS_A = 4, 7  # (3) each: constant + random walk so far
SS_SIZE = 10
SC_IMU_PERIOD, SC_MAG_PERIOD, SC_GPS_PERIOD = 0, 1, 2
SC_NOISE6 = 3  # per-sample sigma of gyro (3), accel (3)
SC_RW6 = 9  # random-walk sigma per sqrt(s) of gyro (3), accel (3)
SC_MAG_STD, SC_FIELD, SC_BIAS_M, SC_G, SC_HIST_S = 15, 16, 19, 22, 23  # SC_FIELD, SC_BIAS_M: (3)
SC_SIZE = 24
N_NORMALS_IMU = 12  # the most one IMU sample draws (bias random walk 6, noise 6)
N_NORMALS_MAG = 3
N_NORMALS_GPS = 6


@jit
def due(next_t, t):
    """A sample is due once t reaches its next instant (1e-9 s tolerance)."""
    return t >= next_t - 1e-9


@jit
def next_instant(t, period):
    """The next instant strictly after t on the k / rate grid (no drift, no burst catch-up)."""
    return (math.floor(t / period + 1e-6) + 1.0) * period


@jit
def history_make_room(buf, head, n):
    """Room for one more row after buf[head:head + n]: the oldest row goes when the buffer is
    full, and the rows move to the front when they reach its end. Returns (head, n)."""
    cap = buf.shape[0]
    if n == cap:
        head += 1
        n -= 1
    if head + n == cap:
        for i in range(n):  # forward copy: the destination is before the source
            buf[i, :] = buf[head + i, :]
        head = 0
    return head, n


@jit
def hist_record(hist, hist_ix, t, x, keep_s):
    """Append (t, P, V) when t is newer than the last row; drop rows older than t - keep_s
    (the two newest before that are kept)."""
    head, n = hist_ix[0], hist_ix[1]
    if n > 0 and t <= hist[head + n - 1, 0]:
        return
    head, n = history_make_room(hist, head, n)
    hist[head + n, 0] = t
    hist[head + n, 1:7] = x[0:6]
    n += 1
    horizon = t - keep_s
    while n > 2 and hist[head + 1, 0] < horizon:
        head += 1
        n -= 1
    hist_ix[0], hist_ix[1] = head, n


@jit
def imu_step(st, C, z, z_ix, hist, hist_ix, t, x, accel_ned):
    """One IMU sample at t (the schedule moves on): bias random walk, noise, imu_kernel."""
    st[SS_NEXT_IMU] = next_instant(t, C[SC_IMU_PERIOD])
    hist_record(hist, hist_ix, t, x, C[SC_HIST_S])
    k = z_ix[0]
    last = st[SS_LAST_IMU_T]
    if last == last and t > last and (C[SC_RW6] > 0 or C[SC_RW6 + 3] > 0):
        sq = math.sqrt(t - last)
        for i in range(6):  # b_{k+1} = b_k + sigma_rw sqrt(dt) w_k
            st[SS_BIAS_G + i] = st[SS_BIAS_G + i] + z[k + i] * C[SC_RW6 + i] * sq
        k += 6
    st[SS_LAST_IMU_T] = t
    noise = z[k:k + 6] * C[SC_NOISE6:SC_NOISE6 + 6]
    z_ix[0] = k + 6
    return imu_kernel(x, accel_ned, C[SC_G], st[SS_BIAS_G:SS_BIAS_G + 3], st[SS_BIAS_A:SS_BIAS_A + 3], noise)


@jit
def mag_step(st, C, z, z_ix, hist, hist_ix, t, x):
    """One magnetometer sample at t (the schedule moves on)."""
    st[SS_NEXT_MAG] = next_instant(t, C[SC_MAG_PERIOD])
    hist_record(hist, hist_ix, t, x, C[SC_HIST_S])
    k = z_ix[0]
    noise = z[k:k + 3] * C[SC_MAG_STD]
    z_ix[0] = k + 3
    return mag_kernel(x, C[SC_FIELD:SC_FIELD + 3], C[SC_BIAS_M:SC_BIAS_M + 3], noise)


# ---------------------------------------------------------------------------------------
# Shell
# ---------------------------------------------------------------------------------------


def _check_x(x) -> None:
    if not isinstance(x, np.ndarray) or x.shape != (13,):
        raise ValueError(f"x must be the (13,) state [P, V, Q, omega], got {getattr(x, 'shape', type(x))}")


class SensorModel:
    """Sensors on a truth state, at their own rates, with every random draw from ``rng``.

    ``imu_due(t)`` / ``mag_due(t)`` / ``gps_due(t)`` say whether a sample is due at t on
    its rate grid; ``imu(t, x, accel_ned)`` / ``mag(t, x)`` / ``gps(t, x)`` take it (and
    move that sensor's schedule on). ``poll(t, x, accel_ned)`` does both for all three.

    GPS latency: ``gps(t, x)`` returns the fix of the truth at t - latency (stamped
    ``t_s = t - latency``, the fix's epoch, as GPS_RAW_INT's time_usec), delivered at t. The
    truth in between comes from a short history of the states passed to imu/mag/gps
    (linear interpolation); before the history reaches back that far, the oldest state is
    used.

    Random draws: standard normals are taken from ``rng`` in blocks of ``pool_size`` and
    used in order (see the SS_* comment above): the samples are those of drawing per sample,
    but ``rng`` itself is ahead of them; do not draw from it elsewhere.
    """

    def __init__(self, params: SensorParams, rng: np.random.Generator, g_m_s2: float = 9.81,
                 pool_size: int = 4096) -> None:
        if not isinstance(rng, np.random.Generator):
            raise TypeError("rng must be a numpy.random.Generator (seed it: np.random.default_rng(seed))")
        require(math.isfinite(g_m_s2) and g_m_s2 > 0, f"g_m_s2 must be > 0, got {g_m_s2}")
        require(pool_size >= 64, f"pool_size must be >= 64, got {pool_size}")
        self.params = params
        self.rng = rng
        self.g_m_s2 = float(g_m_s2)
        p = params
        st = np.zeros(SS_SIZE)
        st[SS_NEXT_IMU] = st[SS_NEXT_MAG] = st[SS_NEXT_GPS] = -math.inf  # the first call is due whatever t is
        st[SS_LAST_IMU_T] = math.nan
        st[SS_BIAS_G:SS_BIAS_G + 3] = p.gyro_bias_rad_s
        st[SS_BIAS_A:SS_BIAS_A + 3] = p.accel_bias_m_s2
        self.st = st
        hist_s = p.gps_latency_s + 0.5  # history kept for the GPS latency
        C = np.zeros(SC_SIZE)
        C[SC_IMU_PERIOD], C[SC_MAG_PERIOD], C[SC_GPS_PERIOD] = 1.0 / p.imu_rate_hz, 1.0 / p.mag_rate_hz, 1.0 / p.gps_rate_hz
        C[SC_NOISE6:SC_NOISE6 + 6] = [p.gyro_noise_std_rad_s] * 3 + [p.accel_noise_std_m_s2] * 3
        C[SC_RW6:SC_RW6 + 6] = [p.gyro_bias_random_walk_rad_s_sqrt_s] * 3 + [p.accel_bias_random_walk_m_s2_sqrt_s] * 3
        C[SC_MAG_STD] = p.mag_noise_std_gauss
        C[SC_FIELD:SC_FIELD + 3] = p.field_ned_gauss
        C[SC_BIAS_M:SC_BIAS_M + 3] = p.mag_bias_gauss
        C[SC_G] = self.g_m_s2
        C[SC_HIST_S] = hist_s
        self.C = C
        # one row per distinct sample time over the kept window, and spare
        rows = int(math.ceil((hist_s + 0.1) * (p.imu_rate_hz + p.mag_rate_hz + p.gps_rate_hz))) + 16
        self.hist = np.zeros((rows, 7))
        self.hist_ix = np.zeros(2, dtype=np.int64)
        self.z = rng.standard_normal(int(pool_size))
        self.z_ix = np.zeros(1, dtype=np.int64)
        self._pos_std = np.array(p.gps_pos_noise_std_m, dtype=float)
        self._vel_std = np.array(p.gps_vel_noise_std_m_s, dtype=float)
        self._home = p.home

    def ensure_normals(self, n: int) -> None:
        """At least n unused normals in the pool: the rest moves to the front, then new
        draws from ``rng`` (in place, so the order of use is the order of drawing)."""
        z, k = self.z, int(self.z_ix[0])
        if z.size - k >= n:
            return
        if n > z.size:
            raise ValueError(f"{n} normals needed at once, the pool holds {z.size}")
        r = z.size - k
        z[:r] = z[k:]
        z[r:] = self.rng.standard_normal(z.size - r)
        self.z_ix[0] = 0

    def _normals(self, n: int) -> np.ndarray:
        self.ensure_normals(n)
        k = int(self.z_ix[0])
        self.z_ix[0] = k + n
        return self.z[k:k + n]

    # Rates ------------------------------------------------------------------------
    def imu_due(self, t: float) -> bool:
        return t >= self.st[SS_NEXT_IMU] - 1e-9

    def mag_due(self, t: float) -> bool:
        return t >= self.st[SS_NEXT_MAG] - 1e-9

    def gps_due(self, t: float) -> bool:
        return t >= self.st[SS_NEXT_GPS] - 1e-9

    @property
    def gyro_bias_rad_s(self) -> np.ndarray:
        """The true gyro bias now (constant + random walk so far), for tests and logs."""
        return self.st[SS_BIAS_G:SS_BIAS_G + 3].copy()

    @property
    def accel_bias_m_s2(self) -> np.ndarray:
        return self.st[SS_BIAS_A:SS_BIAS_A + 3].copy()

    # Samples ----------------------------------------------------------------------
    def _truth_at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """P, V at t, linear between the history rows around it (the oldest before them)."""
        head, n = int(self.hist_ix[0]), int(self.hist_ix[1])
        h = self.hist[head:head + n]
        if t <= h[0, 0] or n == 1:
            return h[0, 1:4].copy(), h[0, 4:7].copy()
        # the newest row i - 1 (i <= n - 1) with t_{i-1} <= t, and the next one
        i = min(int(np.searchsorted(h[:, 0], t, side="right")), n - 1)
        a, b = h[i - 1], h[i]
        t0, t1 = a[0], b[0]
        w = (t - t0) / (t1 - t0) if t1 > t0 else 1.0
        w = min(1.0, w)
        return a[1:4] + w * (b[1:4] - a[1:4]), a[4:7] + w * (b[4:7] - a[4:7])

    def imu(self, t: float, x: np.ndarray, accel_ned: np.ndarray) -> ImuSample:
        """Gyro and specific force at t from the truth x and its acceleration V' (NED)."""
        _check_x(x)
        self.ensure_normals(N_NORMALS_IMU)
        gyro, acc = imu_step(self.st, self.C, self.z, self.z_ix, self.hist, self.hist_ix, float(t), x,
                             np.asarray(accel_ned, dtype=float))
        return ImuSample(t, gyro, acc)

    def mag(self, t: float, x: np.ndarray) -> MagSample:
        """Magnetometer (gauss, body) at t."""
        _check_x(x)
        self.ensure_normals(N_NORMALS_MAG)
        return MagSample(t, mag_step(self.st, self.C, self.z, self.z_ix, self.hist, self.hist_ix, float(t), x))

    def gps(self, t: float, x: np.ndarray) -> GpsSample:
        """The fix delivered at t: truth at t - latency plus noise, geodetic about home."""
        _check_x(x)
        self.st[SS_NEXT_GPS] = next_instant(float(t), self.C[SC_GPS_PERIOD])
        hist_record(self.hist, self.hist_ix, float(t), x, self.C[SC_HIST_S])
        return self.gps_fix(t)

    def gps_fix(self, t: float) -> GpsSample:
        """The fix delivered at t from the truth history (``gps`` after its schedule moved on
        and x was recorded; the simulator's fast path does those two in its compiled call)."""
        t_fix = t - self.params.gps_latency_s
        p, v = self._truth_at(t_fix)
        z = self._normals(N_NORMALS_GPS)
        p_meas = p + z[0:3] * self._pos_std
        v_draw = z[3:6] * self._vel_std  # drawn always: same stream either way
        lat, lon, alt = geo.geodetic_from_ned(p_meas, self._home)
        v_meas = (v + v_draw) if self.params.gps_provides_velocity else None
        return GpsSample(t_fix, lat, lon, alt, v_meas, 3, self.params.gps_satellites)

    def poll(self, t: float, x: np.ndarray, accel_ned: np.ndarray) -> list:
        """Every sample due at t, in the order IMU, magnetometer, GPS."""
        out: list = []
        if self.imu_due(t):
            out.append(self.imu(t, x, accel_ned))
        if self.mag_due(t):
            out.append(self.mag(t, x))
        if self.gps_due(t):
            out.append(self.gps(t, x))
        return out


def _param_names() -> list[str]:  # for CLI help / docs
    return [f.name for f in fields(SensorParams)]
