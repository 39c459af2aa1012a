"""GPS position filtering: the first-order RC low-pass of thesis 1.7, in local NED.

The thesis smooths the GPS position with "a Resistor Capacitor (RC) low pass filter" (1.7)
and gives neither its cutoff nor its discrete form. Choices made here:

- Continuous filter RC p_f' = p - p_f, RC = 1 / (2 pi f_c), cutoff ``cutoff_hz``.
- Discrete form: the exact solution for the input held between fixes (zero-order hold),
      p_f,k = p_f,k-1 + alpha_k (p_k - p_f,k-1),   alpha_k = 1 - exp(-dt_k / RC),
  with dt_k the time since the previous fix. It is exact for any, also irregular, sample
  interval (the step response at t = RC is 1 - e^-1 = 63.2 % whatever the GPS rate),
  where the common alpha = dt / (RC + dt) (backward Euler) is exact only as dt -> 0.
- The first fix initialises p_f (no step from zero).
- Velocity: the receiver's NED velocity when the fix carries one (Doppler velocity is
  already smooth and is not delayed by this filter); otherwise the difference of
  consecutive filtered positions, passed through the same RC low-pass.
- ``velocity_feedforward`` (default on) when the fix carries a velocity: the low-pass
  acts on the position's departure from the path the receiver's velocity predicts,
      p_pred = p_f,k-1 + (v_k-1 + v_k) dt_k / 2,   p_f,k = p_pred + alpha_k (p_k - p_pred),
  the discrete form of RC p_f' = RC v + (p - p_f): GPS position noise is still smoothed
  with the same cutoff, but a vehicle moving at a steady velocity is not followed RC
  behind. The plain RC low-pass lags a ramp by RC |v| (0.53 s at 0.3 Hz: 1 m at 2 m/s),
  which a position controller flying a circle on this estimate tracks as if it were true.
- Acceleration (for the ECF's optional compensation): differences of that velocity,
  low-passed with ``accel_cutoff_hz``.
- Local frame: NED about ``home`` (given, or the first fix), flat earth (sitl_ctl.geo).

Rejected (counted, estimate untouched): non-finite values, fix_type < 3 (no 3D fix), a time
stamp not after the previous fix, and a jump of more than ``max_jump_m`` from the filtered
position. After ``reinit_after`` consecutive jump rejections the filter re-initialises at
the new position (a receiver that really moved, e.g. after a reset, is not ignored forever).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sitl_ctl import geo
from sitl_ctl.params import require
from sitl_ctl.records import GpsSample, LocalPositionSample

__all__ = ["GpsFilterParams", "rc_alpha", "GpsFilter"]


def rc_alpha(dt_s: float, rc_s: float) -> float:
    """alpha = 1 - exp(-dt / RC): the exact ZOH discretisation of RC y' = u - y."""
    return -math.expm1(-dt_s / rc_s)


@dataclass(frozen=True, slots=True)
class GpsFilterParams:
    # f_c of the RC low-pass. Not in the thesis: chosen in the closed loop (sitl-ctl
    # simulate, hover, se3/two-step on the ECF): at 1 Hz the controllers chase the GPS
    # noise (max tilt 36-54 deg), at 0.3 Hz 13-21 deg with the same position RMSE.
    cutoff_hz: float = 0.3
    accel_cutoff_hz: float = 0.5  # for the acceleration estimate only
    max_jump_m: float = 50.0  # a fix this far from the filtered position is an outlier
    reinit_after: int = 5  # consecutive outliers after which the filter restarts there
    min_fix_type: int = 3  # MAVLink GPS_FIX_TYPE_3D_FIX
    velocity_feedforward: bool = True  # the receiver's velocity carries the low-pass (module docstring)

    def __post_init__(self) -> None:
        require(math.isfinite(self.cutoff_hz) and self.cutoff_hz > 0, f"cutoff_hz must be > 0, got {self.cutoff_hz}")
        require(math.isfinite(self.accel_cutoff_hz) and self.accel_cutoff_hz > 0, "accel_cutoff_hz must be > 0")
        require(self.max_jump_m > 0, "max_jump_m must be > 0")
        require(self.reinit_after >= 1, "reinit_after must be >= 1")
        require(0 <= self.min_fix_type <= 6, "min_fix_type is a MAVLink GPS_FIX_TYPE (0..6)")

    @property
    def rc_s(self) -> float:
        return 1.0 / (2.0 * math.pi * self.cutoff_hz)


class GpsFilter:
    """RC low-pass of GPS position in local NED, with velocity and acceleration estimates.

    ``on_gps(GpsSample)`` (geodetic) or ``on_local(LocalPositionSample)`` (already NED) feed
    it; ``p_ned_m``, ``v_ned_m_s``, ``a_ned_m_s2`` and ``t_fix_s`` (the epoch of the last
    accepted fix) read it. ``ready`` once a first fix was accepted.
    """

    def __init__(self, params: GpsFilterParams | None = None, home=None) -> None:
        self.params = params or GpsFilterParams()
        self._rc = self.params.rc_s
        self._rc_a = 1.0 / (2.0 * math.pi * self.params.accel_cutoff_hz)
        self.home: geo.Home | None = geo.as_home(home) if home is not None else None
        self.reset()

    def reset(self) -> None:
        self.ready = False
        self.p_ned_m = np.zeros(3)
        self.v_ned_m_s = np.zeros(3)
        self.a_ned_m_s2 = np.zeros(3)
        self.t_fix_s = -math.inf
        self._v_prev: np.ndarray | None = None
        self._outliers = 0
        self.rejected = {"gps_invalid": 0, "gps_no_fix": 0, "gps_time": 0, "gps_jump": 0}
        self.accepted = 0

    # Inputs -------------------------------------------------------------------------
    def on_gps(self, s: GpsSample) -> bool:
        if s.fix_type < self.params.min_fix_type:
            self.rejected["gps_no_fix"] += 1
            return False
        try:
            if self.home is None:
                home = geo.as_home((s.lat_deg, s.lon_deg, s.alt_m))
            else:
                home = self.home
            p = geo.ned_from_geodetic(s.lat_deg, s.lon_deg, s.alt_m, home)
        except (geo.GeoError, TypeError, ValueError):
            self.rejected["gps_invalid"] += 1
            return False
        ok = self._update(float(s.t_s), p, s.v_ned_m_s)
        if ok and self.home is None:
            self.home = home  # the first accepted fix is home
        return ok

    def on_local(self, s: LocalPositionSample) -> bool:
        return self._update(float(s.t_s), s.p_ned_m, s.v_ned_m_s)

    # Kernel (plain floats on 3-vectors: a few per second, not worth a JIT) -------------
    def _update(self, t: float, p_in, v_in) -> bool:
        try:
            p = np.array(p_in, dtype=float)
            v = None if v_in is None else np.array(v_in, dtype=float)
        except (TypeError, ValueError):
            self.rejected["gps_invalid"] += 1
            return False
        if (not math.isfinite(t) or p.shape != (3,) or not np.all(np.isfinite(p))
                or (v is not None and (v.shape != (3,) or not np.all(np.isfinite(v))))):
            self.rejected["gps_invalid"] += 1
            return False
        if not self.ready:
            self.p_ned_m = p
            self.v_ned_m_s = v.copy() if v is not None else np.zeros(3)
            self.a_ned_m_s2 = np.zeros(3)
            self._v_prev = self.v_ned_m_s.copy()
            self.t_fix_s = t
            self.ready = True
            self._outliers = 0
            self.accepted += 1
            return True
        dt = t - self.t_fix_s
        if not dt > 0:
            self.rejected["gps_time"] += 1
            return False
        if np.linalg.norm(p - self.p_ned_m) > self.params.max_jump_m:
            self._outliers += 1
            self.rejected["gps_jump"] += 1
            if self._outliers >= self.params.reinit_after:
                self.ready = False
                return self._update(t, p, v)
            return False
        self._outliers = 0
        alpha = rc_alpha(dt, self._rc)
        p_prev = self.p_ned_m
        if v is not None and self.params.velocity_feedforward:
            p_prev = p_prev + 0.5 * (self._v_prev + v) * dt  # the path the velocity predicts
        p_f = p_prev + alpha * (p - p_prev)  # RC low-pass, exact ZOH form
        p_prev = self.p_ned_m
        if v is not None:
            v_new = v
        else:
            v_new = self.v_ned_m_s + alpha * ((p_f - p_prev) / dt - self.v_ned_m_s)
        a_raw = (v_new - self._v_prev) / dt
        self.a_ned_m_s2 = self.a_ned_m_s2 + rc_alpha(dt, self._rc_a) * (a_raw - self.a_ned_m_s2)
        self._v_prev = v_new.copy()
        self.p_ned_m, self.v_ned_m_s, self.t_fix_s = p_f, v_new, t
        self.accepted += 1
        return True
