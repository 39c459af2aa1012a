"""The state the controllers see, assembled from the estimators.

``StateEstimator(kind, params)`` takes measurements (``on_imu``, ``on_mag``, ``on_gps``,
``on_local_position``, ``on_attitude``) and gives ``state(t_s) -> VehicleState`` at the
controller's rate:

- ``EstimatorKind.ECF``: Q from the explicit complementary filter (ecf.py, ref. [27]) on
  IMU + magnetometer, omega = gyro - b̂ from the latest IMU sample; P, V from the RC
  low-pass of the GPS (gps.py, thesis 1.7). A LocalPositionSample (an autopilot's
  LOCAL_POSITION_NED) goes through the same low-pass when it is the position source.
- ``EstimatorKind.TRUTH``: pass-through of the latest LocalPositionSample (P, V) and
  AttitudeSample (Q, omega): the simulator's truth, or an autopilot's own estimate.

Between GPS fixes the velocity and position are propagated from the fix's epoch (which
also bridges the GPS latency), for at most ``propagate_max_s``; then they are held (and the
GPS age shows they are stale). The velocity (``propagate_velocity``, a choice beyond the
thesis) by the accelerometer seen through the ECF's attitude, as the GPS aiding below
integrates it: V(t) = V_fix + S(t) - S(t_fix) + g e3 (t - t_fix), S = integral of
R(Q̂) f (2.31), (4.2); the position by the mean of the two, P(t) = P_f + (V_fix + V(t))
(t - t_fix) / 2. A held receiver velocity is 0.1 s (the receiver's latency) plus up to a
fix period old: at 5 Hz on ArduCopter's SITL, 0.25-0.45 s, through which a position
controller damps its motion on a velocity that is not the vehicle's. Without the S history
(gravity aiding off, or the fix outside it) V is held and P(t) = P_f + V (t - t_fix). Set
``propagate_position = false`` to hold P_f and V.

``ages_s`` gives, for each input the kind uses, t_s minus the time of its latest accepted
sample (math.inf if none yet): "imu", "mag", "gps" for ECF (plus "local_position" once one
arrives), "local_position" and "attitude" for TRUTH. ``rejected`` counts bad input.

GPS-aided gravity direction (``gravity_aiding``, on by default; a choice, not in the
thesis). [27] uses the accelerometer as the gravity direction. On the thesis's model (4.2)
(no drag) the accelerometer reads -(T/m) e3 whatever the tilt, so that direction says
"level" whenever the vehicle accelerates, and in the closed loop the position controller
tilts further. Measured with ``sitl-ctl simulate`` (20 s, two-step and se3, hover and
figure8, default noise): without aiding, RMS attitude error 4.6-9.8 deg (max tilt 12-41
deg) with the GPS cutoff at 0.3 Hz, and 33-37 deg with divergence at 1 Hz; with aiding
0.92-0.97 deg. As ArduPilot's DCM does,
the estimator compares, over each GPS fix-to-fix interval (epochs, so the GPS latency is
matched), the mean specific force seen through the estimate, mean(R(Q̂)^T f), with the
GPS's V' - g e3 (4.2). Both pass through the same RC low-pass (``aid_cutoff_hz``) so that
their comparison stays time-aligned; the direction error e = u(ga_b) x u(ga_e) (NED, the
v x v̂ form of [27] (32c)) enters the ECF with weight ``aid_k`` in place of the plain
accelerometer term (weight ``k_acc_while_aided``) for ``aid_hold_s`` after the fix arrives
(the latest IMU time then);
with no fresh GPS velocity the plain term of [27] is back. A receiver without velocity
gives no aiding (filtered position differences lag the accelerometer).

Reference magnetic field (ecf.py's f0): with ``EcfParams.mag_field_ned`` unset (the
default), the World Magnetic Model at the vehicle (magfield.py): at ``home`` when one is
given, else at the first 3D fix, and again whenever a fix is more than
``mag_update_distance_m`` from where it was last computed; ``mag_year`` is the date (None:
the companion computer's UTC clock). ``reference_field`` says which field is in use. A
configured ``mag_field_ned`` overrides the model.

Optional (off by default): ``accel_compensation`` subtracts the low-passed GPS acceleration
from each accelerometer sample instead; it is not time-aligned and did worse in the loop.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from sitl_ctl._jit import jit
from sitl_ctl.estimation.ecf import (K_DTMAX, ST_B, ST_GYRO, ST_INIT, ST_Q, ST_T_IMU_OK, ST_T_MAG, EcfParams,
                                     ExplicitComplementaryFilter, as_vec3, ecf_step_imu)
from sitl_ctl.estimation.gps import GpsFilter, GpsFilterParams, rc_alpha
from sitl_ctl.estimation.magfield import DEFAULT_UPDATE_DISTANCE_M, FieldTracker, ReferenceField
from sitl_ctl.frames import qrotate_body_to_ned
from sitl_ctl.model.sensors import history_make_room
from sitl_ctl.params import ParamError, require
from sitl_ctl.records import (AttitudeSample, GpsSample, ImuSample, LocalPositionSample, MagSample,
                              VehicleState)

__all__ = ["EstimatorKind", "EstimatorParams", "StateEstimator", "bench_estimator", "warm_kernels"]


class EstimatorKind(str, Enum):
    TRUTH = "truth"
    ECF = "ecf"


@dataclass(frozen=True, slots=True)
class EstimatorParams:
    ecf: EcfParams = field(default_factory=EcfParams)
    gps: GpsFilterParams = field(default_factory=GpsFilterParams)
    propagate_position: bool = True
    propagate_velocity: bool = True  # V between fixes from the accelerometer (module docstring)
    propagate_max_s: float = 0.5
    accel_compensation: bool = False
    accel_compensation_max_age_s: float = 1.0
    # GPS-aided gravity direction (see the module docstring): weight, matched low-pass
    # cutoff, how long one fix's error is used, and the plain accelerometer term's weight
    # while aided.
    gravity_aiding: bool = True
    aid_k: float = 1.0
    aid_cutoff_hz: float = 0.5
    aid_timeout_s: float = 1.0  # longest fix-to-fix interval that is compared
    aid_hold_s: float = 0.3  # a fix's error is applied this long after it arrives (1.5 periods)
    k_acc_while_aided: float = 0.0
    # World Magnetic Model (see the module docstring): decimal year (None: the UTC clock) and
    # how far the vehicle moves before the field is computed again.
    mag_year: float | None = None
    mag_update_distance_m: float = DEFAULT_UPDATE_DISTANCE_M

    def __post_init__(self) -> None:
        require(self.mag_year is None or (math.isfinite(self.mag_year) and 1900.0 <= self.mag_year <= 2100.0),
                f"mag_year must be a decimal year, got {self.mag_year}")
        require(math.isfinite(self.mag_update_distance_m) and self.mag_update_distance_m > 0,
                "mag_update_distance_m must be > 0")
        require(self.propagate_max_s >= 0, "propagate_max_s must be >= 0")
        require(math.isfinite(self.aid_k) and self.aid_k >= 0, "aid_k must be >= 0")
        require(math.isfinite(self.aid_cutoff_hz) and self.aid_cutoff_hz > 0, "aid_cutoff_hz must be > 0")
        require(self.aid_timeout_s > 0 and self.aid_hold_s > 0, "aid_timeout_s and aid_hold_s must be > 0")
        require(math.isfinite(self.k_acc_while_aided) and self.k_acc_while_aided >= 0, "k_acc_while_aided must be >= 0")
        require(self.accel_compensation_max_age_s > 0, "accel_compensation_max_age_s must be > 0")


_Q_ID = np.array([1.0, 0.0, 0.0, 0.0])

# GPS-aided gravity: the running integral S(t) of R(Q̂)^T f and its recent history. E holds
# [S (3), the last valid R(Q̂)^T f (3)]; the history is the rows [t, S] ring[h:h + n] of a
# buffer, ring_ix = [h, n], oldest first (moved to the front when the buffer's end is
# reached). Rows older than S_HIST_S are dropped (two are always kept), as are the oldest
# once S_HIST_ROWS are held (2 s at 4 kHz).
S_HIST_S = 2.0
S_HIST_ROWS = 8192


@jit
def aid_accumulate(E, ring, ring_ix, t, t_prev, accel, q, dt_max):
    """One IMU sample into S: S += R(Q̂)^T f (t - t_prev) (2.31), then the history row."""
    if math.isfinite(accel[0]) and math.isfinite(accel[1]) and math.isfinite(accel[2]):
        E[3:6] = qrotate_body_to_ned(q, accel)
    if math.isfinite(t_prev) and 0.0 < t - t_prev <= dt_max:
        for i in range(3):
            E[i] = E[i] + E[3 + i] * (t - t_prev)
    else:  # first sample or a gap: restart the history
        ring_ix[0] = 0
        ring_ix[1] = 0
    head, n = history_make_room(ring, ring_ix[0], ring_ix[1])
    ring[head + n, 0] = t
    ring[head + n, 1:4] = E[0:3]
    n += 1
    while n > 2 and ring[head + 1, 0] < t - S_HIST_S:
        head += 1
        n -= 1
    ring_ix[0], ring_ix[1] = head, n


@jit
def estimator_step_imu(st, K, cnt, t, gyro, accel, E, ring, ring_ix, aiding):
    """``StateEstimator.on_imu`` (ECF, no accelerometer compensation) on packed state: the
    ECF step (ecf.ecf_step_imu) and, when it was used and ``aiding``, the S integral."""
    t_prev = st[ST_T_IMU_OK]  # the previous accepted sample
    ok = ecf_step_imu(st, K, cnt, t, gyro, accel)
    if ok and aiding:
        aid_accumulate(E, ring, ring_ix, t, t_prev, accel, st[ST_Q:ST_Q + 4], K[K_DTMAX])
    return ok


class StateEstimator:
    """Measurements in, VehicleState out (see the module docstring)."""

    def __init__(self, kind: EstimatorKind | str = EstimatorKind.ECF, params: EstimatorParams | None = None,
                 home=None) -> None:
        try:
            self.kind = EstimatorKind(kind)
        except ValueError:
            raise ParamError(f"unknown estimator {kind!r} (known: {', '.join(k.value for k in EstimatorKind)})") from None
        self.params = params or EstimatorParams()
        self.ecf = ExplicitComplementaryFilter(self.params.ecf)
        self.gps = GpsFilter(self.params.gps, home)
        # latest accepted sample times (imu and mag: the ECF's own, see _ages)
        self._t = {"gps": -math.inf, "local_position": -math.inf, "attitude": -math.inf}
        self._truth_p = np.zeros(3)
        self._truth_v = np.zeros(3)
        self._truth_q = _Q_ID.copy()
        self._truth_w = np.zeros(3)
        self._rejected_other = {"local_position": 0, "attitude": 0}
        # GPS-aided gravity: running integral S(t) of R(Q̂)^T f over IMU samples (NED), its
        # recent history, the previous fix's velocity, and the matched low-passed averages.
        self._E = np.array([0.0, 0.0, 0.0, 0.0, 0.0, -self.params.ecf.g_m_s2])
        self._S_ring = np.zeros((S_HIST_ROWS, 4))
        self._S_ix = np.zeros(2, dtype=np.int64)
        self._ecf_only = self.kind is EstimatorKind.ECF and not self.params.accel_compensation
        self._aid_prev: tuple[float, np.ndarray] | None = None
        self._S_fix: np.ndarray | None = None  # S at the latest fix's epoch (velocity propagation)
        self._ga_b = None
        self._ga_e = None
        self._rc_aid = 1.0 / (2.0 * math.pi * self.params.aid_cutoff_hz)
        # the reference magnetic field: configured, or the WMM at home / the first fix
        cfg = self.params.ecf.mag_field_ned
        self._field_cfg = ReferenceField.from_ned(cfg) if cfg is not None else None
        self._field_tracker = None
        if cfg is None and self.kind is EstimatorKind.ECF:
            self._field_tracker = FieldTracker(self.params.mag_year, self.params.mag_update_distance_m)
            if self.gps.home is not None:
                h = self.gps.home
                self._set_field(self._field_tracker.on_fix(h.lat_deg, h.lon_deg, h.alt_m))

    def _set_field(self, f: ReferenceField | None) -> None:
        if f is not None:
            self.ecf.set_reference_field(f.ned_gauss)

    @property
    def reference_field(self) -> ReferenceField | None:
        """The reference field in use: configured (model 'config'), the WMM's, or None
        (magnetic north, until the first fix)."""
        if self._field_cfg is not None:
            return self._field_cfg
        return self._field_tracker.field if self._field_tracker is not None else None

    # Inputs ---------------------------------------------------------------------------
    def on_imu(self, s: ImuSample) -> bool:
        f = self.ecf
        if self._ecf_only and f.st[ST_INIT] != 0.0:  # initialised: one compiled step
            return estimator_step_imu(f.st, f.K, f.cnt, float(s.t_s), as_vec3(s.gyro_rad_s),
                                      as_vec3(s.accel_m_s2), self._E, self._S_ring, self._S_ix,
                                      self.params.gravity_aiding)
        if self.kind is not EstimatorKind.ECF:
            return False
        if self.params.accel_compensation:
            fresh = self.gps.ready and (s.t_s - self.gps.t_fix_s) <= self.params.accel_compensation_max_age_s
            f.set_accel_compensation(self.gps.a_ned_m_s2 if fresh else np.zeros(3))
        t_prev = f.t_imu_s
        ok = f.update_imu(s)
        if ok and self.params.gravity_aiding:
            aid_accumulate(self._E, self._S_ring, self._S_ix, float(s.t_s), t_prev, as_vec3(s.accel_m_s2),
                           f.q, self.params.ecf.dt_max_s)
        return ok

    # GPS-aided gravity ----------------------------------------------------------------
    def _S_at(self, t: float):
        """S at t, linear between the history rows around t; None outside the history."""
        head, n = int(self._S_ix[0]), int(self._S_ix[1])
        h = self._S_ring[head:head + n]
        if n == 0 or t < h[0, 0] or t > h[n - 1, 0]:
            return None
        if n == 1:
            return h[0, 1:4].copy()
        # the newest row i - 1 (i <= n - 1) with t_{i-1} <= t, and the next one
        i = min(int(np.searchsorted(h[:, 0], t, side="right")), n - 1)
        t0, t1 = h[i - 1, 0], h[i, 0]
        w = (t - t0) / (t1 - t0) if t1 > t0 else 1.0
        return h[i - 1, 1:4] + w * (h[i, 1:4] - h[i - 1, 1:4])

    def _aid(self, t_fix: float, v_ned) -> None:
        """Compare the fix-to-fix mean of R(Q̂)^T f with the GPS's V' - g e3 (same window)."""
        if v_ned is None:
            return  # no receiver velocity: differences of filtered positions lag; not used
        v = np.asarray(v_ned, dtype=float)
        prev, self._aid_prev = self._aid_prev, (t_fix, v.copy())
        if prev is None or not t_fix > prev[0] or t_fix - prev[0] > self.params.aid_timeout_s:
            return
        s1, s0 = self._S_at(t_fix), self._S_at(prev[0])
        if s1 is None or s0 is None:
            return
        dt = t_fix - prev[0]
        g = self.params.ecf.g_m_s2
        ga_b = (s1 - s0) / dt  # measured specific force, NED through the estimate
        ga_e = (v - prev[1]) / dt - np.array([0.0, 0.0, g])  # expected: V' - g e3 (4.2)
        if not (0.5 * g <= np.linalg.norm(ga_e) <= 2.0 * g) or not (0.5 * g <= np.linalg.norm(ga_b) <= 2.0 * g):
            self.ecf.set_aiding(None, 0.0, -math.inf)
            return
        if self._ga_b is None:
            self._ga_b, self._ga_e = ga_b, ga_e
        else:  # the same RC low-pass on both: their comparison stays time-aligned
            a = rc_alpha(dt, self._rc_aid)
            self._ga_b = self._ga_b + a * (ga_b - self._ga_b)
            self._ga_e = self._ga_e + a * (ga_e - self._ga_e)
        e = np.cross(self._ga_b / np.linalg.norm(self._ga_b), self._ga_e / np.linalg.norm(self._ga_e))
        # held like a sample: not longer than ~1.5 fix periods after its epoch, or a stale
        # error would keep turning the estimate (it is not consumed by the correction)
        t_now = max(t_fix, self.ecf.t_imu_s)  # arrival: the latest IMU time
        self.ecf.set_aiding(e, self.params.aid_k, t_now + self.params.aid_hold_s, self.params.k_acc_while_aided)

    def on_mag(self, s: MagSample) -> bool:
        if self.kind is not EstimatorKind.ECF:
            return False
        return self.ecf.update_mag(s)

    def on_gps(self, s: GpsSample) -> bool:
        if self.kind is not EstimatorKind.ECF:
            return False
        ok = self.gps.on_gps(s)
        if ok:
            self._t["gps"] = float(s.t_s)
            if self._field_tracker is not None:
                self._set_field(self._field_tracker.on_fix(s.lat_deg, s.lon_deg, s.alt_m, s.fix_type))
            if self.params.gravity_aiding:
                self._aid(float(s.t_s), s.v_ned_m_s)
            self._S_fix = self._S_at(float(s.t_s)) if self.params.propagate_velocity else None
        return ok

    def on_local_position(self, s: LocalPositionSample) -> bool:
        if self.kind is EstimatorKind.ECF:
            ok = self.gps.on_local(s)
            if ok and self.params.gravity_aiding:
                self._aid(float(s.t_s), s.v_ned_m_s)
        else:
            p = np.asarray(s.p_ned_m, dtype=float)
            v = np.asarray(s.v_ned_m_s, dtype=float)
            ok = (p.shape == (3,) and v.shape == (3,) and bool(np.all(np.isfinite(p)) and np.all(np.isfinite(v)))
                  and math.isfinite(s.t_s))
            if ok:
                self._truth_p, self._truth_v = p.copy(), v.copy()
            else:
                self._rejected_other["local_position"] += 1
        if ok:
            self._t["local_position"] = float(s.t_s)
        return ok

    def on_attitude(self, s: AttitudeSample) -> bool:
        if self.kind is not EstimatorKind.TRUTH:
            return False
        q = np.asarray(s.q, dtype=float)
        w = np.asarray(s.omega_rad_s, dtype=float)
        n = float(np.linalg.norm(q)) if q.shape == (4,) else 0.0
        if not (q.shape == (4,) and w.shape == (3,) and np.all(np.isfinite(q)) and np.all(np.isfinite(w))
                and abs(n - 1.0) < 1e-3 and math.isfinite(s.t_s)):
            self._rejected_other["attitude"] += 1
            return False
        self._truth_q, self._truth_w = q / n, w.copy()
        self._t["attitude"] = float(s.t_s)
        return True

    # Output ---------------------------------------------------------------------------
    @property
    def ready(self) -> bool:
        """True once attitude and position have been initialised from real samples."""
        if self.kind is EstimatorKind.TRUTH:
            return math.isfinite(self._t["attitude"]) and math.isfinite(self._t["local_position"])
        return self.ecf.initialised and self.gps.ready

    @property
    def rejected(self) -> dict[str, int]:
        out = dict(self.ecf.rejected)
        out.update(self.gps.rejected)
        out.update(self._rejected_other)
        return out

    @property
    def gyro_bias_rad_s(self) -> np.ndarray:
        return self.ecf.bias.copy()

    def _ages(self, t_s: float, keys) -> dict[str, float]:
        st = self.ecf.st
        times = dict(self._t, imu=float(st[ST_T_IMU_OK]), mag=float(st[ST_T_MAG]))
        return {k: (t_s - times[k]) if math.isfinite(times[k]) else math.inf for k in keys}

    def state(self, t_s: float) -> VehicleState:
        t_s = float(t_s)
        if self.kind is EstimatorKind.TRUTH:
            st = self.ecf.st
            keys = ["local_position", "attitude"] + [k for k, tk in (("imu", st[ST_T_IMU_OK]), ("mag", st[ST_T_MAG]),
                                                                     ("gps", self._t["gps"])) if math.isfinite(tk)]
            return VehicleState(t_s, self._truth_p.copy(), self._truth_v.copy(), self._truth_q.copy(),
                                self._truth_w.copy(), self._ages(t_s, keys))
        st = self.ecf.st
        gps = self.gps
        inf = math.inf
        t_imu, t_mag, t_gps = float(st[ST_T_IMU_OK]), float(st[ST_T_MAG]), self._t["gps"]
        ages = {"imu": t_s - t_imu if t_imu != -inf else inf, "mag": t_s - t_mag if t_mag != -inf else inf,
                "gps": t_s - t_gps if t_gps != -inf else inf}  # (sample times are finite or -inf)
        t_lp = self._t["local_position"]
        if t_lp != -inf:
            ages["local_position"] = t_s - t_lp
        v = gps.v_ned_m_s.copy()
        if self.params.propagate_position and gps.ready:
            h = min(max(t_s - gps.t_fix_s, 0.0), self.params.propagate_max_s)
            s_fix = self._S_fix
            if s_fix is not None and t_s - gps.t_fix_s <= self.params.propagate_max_s:
                # V(t) = V_fix + S(t) - S(t_fix) + g e3 (t - t_fix), S up to the newest IMU sample
                h_imu = max(t_imu - gps.t_fix_s, 0.0)
                v_fix = v
                v = v_fix + (self._E[0:3] - s_fix)
                v[2] += self.params.ecf.g_m_s2 * h_imu
                p = gps.p_ned_m + 0.5 * (v_fix + v) * h
            else:
                p = gps.p_ned_m + v * h
        else:
            p = gps.p_ned_m.copy()
        return VehicleState(t_s, p, v, st[ST_Q:ST_Q + 4].copy(), st[ST_GYRO:ST_GYRO + 3] - st[ST_B:ST_B + 3], ages)


def warm_kernels() -> None:
    """Load the ECF's compiled kernels (numba's cache, or a compile) on a scratch estimator.

    The first compiled call in a process costs seconds (numba loads its registries). A live
    session calls this before it asks for streams: paid at the first magnetometer sample
    instead, it stalls the reading of the link while the preflight measures the stream rates.
    """
    est = StateEstimator(EstimatorKind.ECF, EstimatorParams(ecf=EcfParams(mag_field_ned=(0.2, 0.0, 0.4))))
    g = np.array([0.0, 0.0, -est.params.ecf.g_m_s2])
    est.on_mag(MagSample(0.0, np.array([0.2, 0.0, 0.4])))
    for k in range(3):
        est.on_imu(ImuSample(0.01 * k, np.zeros(3), g))
    est.on_gps(GpsSample(0.02, 0.0, 0.0, 0.0, np.zeros(3), fix_type=3, satellites=10))
    est.state(0.03)


def bench_estimator(n: int = 5000, seed: int = 0) -> dict:
    """Per-sample update cost (median, us) of the ECF beside ahrs's Mahony, same data, one run.

    Measures ``ExplicitComplementaryFilter.update_imu`` (the shell: validation + kernel),
    the bare ``ecf_update`` kernel, ``StateEstimator.on_imu`` (with the GPS-aiding
    integral), ``on_mag`` and ``state``, and, when the
    test-only ``ahrs`` package is installed, ``ahrs.filters.Mahony.updateMARG`` on the same
    samples (perf_counter around each call). Keys ending in ``_us`` are medians.
    """
    from sitl_ctl.estimation.ecf import ecf_update
    from sitl_ctl.frames import euler_to_q
    from sitl_ctl.model.sensors import SensorModel, SensorParams

    if n < 10:
        raise ValueError("n must be >= 10")
    rng = np.random.default_rng(seed)
    sp = SensorParams(mag_rate_hz=SensorParams().imu_rate_hz)
    sm = SensorModel(sp, rng)
    dt = 1.0 / sp.imu_rate_hz
    imus, mags = [], []
    for k in range(n):
        t = k * dt
        x = np.zeros(13)
        x[6:10] = euler_to_q(0.3 * math.sin(0.7 * t), 0.2 * math.sin(1.1 * t), 0.5 * t)
        x[10:13] = (0.2, -0.1, 0.5)
        imus.append(sm.imu(t, x, np.zeros(3)))
        mags.append(sm.mag(t, x))
    pc = time.perf_counter

    def median_us(samples):
        return float(np.median(samples) * 1e6)

    # warm up the JIT (compilation is not a per-sample cost)
    warm = ExplicitComplementaryFilter()
    warm.update_mag(mags[0]), warm.update_imu(imus[0]), warm.update_imu(imus[1])

    f = ExplicitComplementaryFilter()
    t_shell = []
    for s, m in zip(imus, mags):
        f.update_mag(m)
        t0 = pc()
        f.update_imu(s)
        t_shell.append(pc() - t0)
    out = {"n": n, "ecf_update_imu_median_us": median_us(t_shell[1:])}

    est = StateEstimator(EstimatorKind.ECF)
    t_mag, t_imu, t_state = [], [], []
    for s, m in zip(imus, mags):
        t0 = pc()
        est.on_mag(m)
        t1 = pc()
        est.on_imu(s)
        t2 = pc()
        est.state(s.t_s)
        t_mag.append(t1 - t0)
        t_imu.append(t2 - t1)
        t_state.append(pc() - t2)
    out["estimator_on_imu_median_us"] = median_us(t_imu[1:])
    out["estimator_on_mag_median_us"] = median_us(t_mag[1:])
    out["estimator_state_median_us"] = median_us(t_state[1:])

    p = f.params
    args = (float(p.k_p), float(p.k_i), float(p.k_acc), float(p.k_mag), float(p.bias_max_rad_s),
            float(p.g_m_s2), float(p.acc_gate_lo_g), float(p.acc_gate_hi_g), float(p.dt_max_s))
    q, b, z3 = f.q.copy(), np.zeros(3), np.zeros(3)
    f0 = sp.mag_field_unit_ned
    h = f0.copy()
    t_k = []
    for s in imus:
        t0 = pc()
        q, b, _, _ = ecf_update(q, b, s.gyro_rad_s, s.accel_m_s2, dt, z3, h, True, 2, f0, *args, z3, 0.0)
        t_k.append(pc() - t0)
    out["ecf_kernel_median_us"] = median_us(t_k[1:])

    try:
        from ahrs.filters import Mahony
    except ImportError:
        out["ahrs_mahony_updateMARG_median_us"] = None
        return out
    mah = Mahony(frequency=sp.imu_rate_hz)
    qa = np.array([1.0, 0.0, 0.0, 0.0])
    t_a = []
    for s, m in zip(imus, mags):
        t0 = pc()
        qa = mah.updateMARG(qa, s.gyro_rad_s, s.accel_m_s2, m.field_body)
        t_a.append(pc() - t0)
    out["ahrs_mahony_updateMARG_median_us"] = median_us(t_a[1:])
    return out
