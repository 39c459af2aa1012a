"""Our estimator on an autopilot's recorded sensors, against the simulator's truth.

``estimator_accuracy(tlog)`` feeds a tlog's IMU, magnetometer and GPS messages through the
same decoder (link/decode.py, ``gps_raw_velocity`` as the pipeline sets it for ``ecf``) and
``StateEstimator`` the live pipeline uses, and compares, at every SIMSTATE (ArduPilot SITL's
truth: the simulated vehicle's roll, pitch, yaw and position), our attitude and position with
the truth, and the autopilot's own estimate (ATTITUDE, the EKF3's; GLOBAL_POSITION_INT) with
the same truth: roll, pitch, yaw error RMS and max (deg), the rotation angle between the
attitudes (deg), and the horizontal position error (m).

Time alignment: SIMSTATE carries no time stamp. ArduPilot sends its streams from one loop,
so a SIMSTATE is stamped with the newest vehicle clock seen before it in the log (the IMU's
time_usec or ATTITUDE's time_boot_ms, whichever is newer); our estimate is the latest one at
that time, the autopilot's is its newest ATTITUDE. Both estimates are judged with the same
stamps, so neither gains from the alignment.

Errors are Euler-angle differences (ZYX, (2.28)), wrapped to +-180 deg, taken after
``skip_s`` of log time from our filter's initialisation (its fast start, and the GPS fix
that fixes the field, come first), and only while the truth's tilt is below 60 deg (Euler
roll and yaw are ill-defined near pitch +-90 deg).
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from sitl_ctl import geo
from sitl_ctl.frames import euler_to_q, q_to_euler
from sitl_ctl.link.decode import ARDUPILOT_TIMING, Decoder
from sitl_ctl.records import GpsSample, ImuSample, MagSample
from sitl_ctl.replay.tlog import TlogReader

__all__ = ["estimator_accuracy", "angle_stats_deg", "tracking_against_autopilot", "AttitudeJudge", "JUDGED_TYPES"]

_TYPES = ("RAW_IMU", "SCALED_IMU", "SCALED_IMU2", "GPS_RAW_INT", "ATTITUDE", "SIMSTATE", "GLOBAL_POSITION_INT")


def _wrap_deg(a: np.ndarray) -> np.ndarray:
    return (a + 180.0) % 360.0 - 180.0


def angle_stats_deg(est_rpy: np.ndarray, true_rpy: np.ndarray, q_est: np.ndarray, q_true: np.ndarray) -> dict:
    """RMS / max of the roll, pitch, yaw differences (deg, wrapped) and of the rotation angle."""
    d = _wrap_deg(np.degrees(est_rpy - true_rpy))
    out = {}
    for i, k in enumerate(("roll", "pitch", "yaw")):
        out[f"{k}_rms_deg"] = float(np.sqrt(np.mean(d[:, i] ** 2)))
        out[f"{k}_max_deg"] = float(np.max(np.abs(d[:, i])))
    ang = np.degrees(2.0 * np.arccos(np.clip(np.abs(np.sum(q_est * q_true, axis=1)), 0.0, 1.0)))
    out["angle_rms_deg"] = float(np.sqrt(np.mean(ang ** 2)))
    out["n"] = int(len(d))
    return out


def estimator_accuracy(path: str | Path, params=None, *, imu: str = "RAW_IMU", skip_s: float = 5.0,
                       year: float | None = None, series: bool = False, decoder=None) -> dict:
    """Replay ``path`` through ``StateEstimator('ecf', params)``; errors against SIMSTATE.

    ``decoder``: the link decoder (default: the pipeline's, with ArduCopter's stamp meanings,
    link/decode.py's ARDUPILOT_TIMING). ``imu``: which IMU message feeds the filter (RAW_IMU: ArduPilot's first IMU and compass;
    SCALED_IMU2: the second). ``year``: the date for the World Magnetic Model; None takes
    it from the log's own time stamps (Unix microseconds, MAVProxy's tlog format), so a log
    replayed years later uses the field of the day it was flown. ``series``: also return the
    compared samples (``series``: t_s and roll/pitch/yaw in rad of ours, the EKF3's, the truth).
    """
    from dataclasses import replace

    from sitl_ctl.estimation.estimator import EstimatorParams, StateEstimator
    from sitl_ctl.estimation.magfield import decimal_year

    reader = TlogReader(Path(path).read_bytes(), types=list(_TYPES))
    msgs = list(reader)
    if not msgs:
        raise ValueError(f"{path}: no IMU, GPS, ATTITUDE or SIMSTATE messages")
    p = params or EstimatorParams()
    if p.mag_year is None:
        p = replace(p, mag_year=year if year is not None else decimal_year(msgs[0][0]))
    est = StateEstimator("ecf", p)
    dec = decoder if decoder is not None else Decoder(gps_raw_velocity=True, **ARDUPILOT_TIMING)
    t_vehicle = -math.inf
    t_init = None
    ekf_rpy = None
    ekf_pos = None
    home = None
    rows = []  # t, ours rpy, ekf rpy, truth rpy, ours NE, ekf NE, truth NE
    for _t_log, msg in msgs:
        mt = msg.get_type()
        if mt == "SIMSTATE":
            if t_init is None or ekf_rpy is None or not est.ready or t_vehicle - t_init < skip_s:
                continue
            if home is None:
                home = est.gps.home
            s = est.state(t_vehicle)
            tr = (float(msg.roll), float(msg.pitch), float(msg.yaw))
            p_true = geo.ned_from_geodetic(msg.lat * 1e-7, msg.lng * 1e-7, home.alt_m, home)
            rows.append((t_vehicle, *q_to_euler(s.q), *ekf_rpy, *tr, s.p_ned_m[0], s.p_ned_m[1],
                         *(ekf_pos if ekf_pos is not None else (math.nan, math.nan)), p_true[0], p_true[1]))
            continue
        if mt == "ATTITUDE":
            ekf_rpy = (float(msg.roll), float(msg.pitch), float(msg.yaw))
            t_vehicle = max(t_vehicle, msg.time_boot_ms * 1e-3)
            continue
        if mt == "GLOBAL_POSITION_INT":
            if home is not None:
                ekf_pos = tuple(geo.ned_from_geodetic(msg.lat * 1e-7, msg.lon * 1e-7, home.alt_m, home)[:2])
            continue
        if mt in ("RAW_IMU", "SCALED_IMU", "SCALED_IMU2") and mt != imu:
            continue
        for r in dec.decode(msg):
            if isinstance(r, ImuSample):
                est.on_imu(r)
                t_vehicle = max(t_vehicle, r.t_s)
                if t_init is None and est.ecf.initialised:
                    t_init = r.t_s
            elif isinstance(r, MagSample):
                est.on_mag(r)
            elif isinstance(r, GpsSample):
                est.on_gps(r)
    if not rows:
        raise ValueError(f"{path}: no SIMSTATE after the estimator was ready (needs {imu}, GPS_RAW_INT, "
                         "ATTITUDE and SIMSTATE)")
    a = np.array(rows)
    tilt_ok = np.degrees(np.arccos(np.clip(np.cos(a[:, 7]) * np.cos(a[:, 8]), -1, 1))) < 60.0
    a = a[tilt_ok]
    q_true = np.array([euler_to_q(*r) for r in a[:, 7:10]])
    q_ours = np.array([euler_to_q(*r) for r in a[:, 1:4]])
    q_ekf = np.array([euler_to_q(*r) for r in a[:, 4:7]])
    ours = angle_stats_deg(a[:, 1:4], a[:, 7:10], q_ours, q_true)
    ekf = angle_stats_deg(a[:, 4:7], a[:, 7:10], q_ekf, q_true)
    e_ours = np.hypot(a[:, 10] - a[:, 14], a[:, 11] - a[:, 15])
    e_ekf = np.hypot(a[:, 12] - a[:, 14], a[:, 13] - a[:, 15])
    ours["horizontal_rms_m"] = float(np.sqrt(np.mean(e_ours ** 2)))
    ok = np.isfinite(e_ekf)
    ekf["horizontal_rms_m"] = float(np.sqrt(np.mean(e_ekf[ok] ** 2))) if ok.any() else None
    field = est.reference_field
    extra = {"series": {"t_s": a[:, 0], "ours_rpy_rad": a[:, 1:4], "ekf3_rpy_rad": a[:, 4:7],
                        "truth_rpy_rad": a[:, 7:10]}} if series else {}
    return {**extra, "file": str(path), "imu": imu, "duration_s": float(a[-1, 0] - a[0, 0]), "ours": ours, "ekf3": ekf,
            "reference_field": field.to_dict() if field is not None else None,
            "gyro_bias_rad_s": est.gyro_bias_rad_s.tolist()}


def tracking_against_autopilot(log_dir: str | Path) -> dict:
    """A ``sitl-ctl fly`` session's horizontal tracking error against the autopilot's own
    position estimate (LOCAL_POSITION_NED in the session's tlog) instead of against the
    session's estimate, which is what the session prints; the two are one on
    ``--estimator autopilot``. On ``ecf`` the error of our estimate is inside this one.

    Our NED origin is the first GPS fix, the autopilot's its EKF origin: the reference P_d is
    moved by the median of (autopilot's P - our P) over the flight, a constant (a constant
    offset of our estimate moves the anchored path with it and is not a tracking error).
    Returns RMS and max (m) and the RMS of our estimate against the autopilot's.
    """
    from sitl_ctl.runlog import load

    d = Path(log_dir)
    a, _meta = load(d / "controller.npz")
    reader = TlogReader((d / "flight.tlog").read_bytes(), types=["LOCAL_POSITION_NED"])
    lp = np.array([(m.time_boot_ms * 1e-3, m.x, m.y) for _t, m in reader])
    if len(lp) < 2 or not len(a.get("t_s", ())):
        raise ValueError(f"{d}: no LOCAL_POSITION_NED or no ticks to compare")
    tv = np.asarray(a["t_vehicle_s"], dtype=float)
    ok = (tv >= lp[0, 0]) & (tv <= lp[-1, 0])
    tv, p, pd = tv[ok], np.asarray(a["p_ned_m"])[ok, :2], np.asarray(a["p_d"])[ok, :2]
    p_ap = np.column_stack([np.interp(tv, lp[:, 0], lp[:, i]) for i in (1, 2)])
    off = np.median(p_ap - p, axis=0)
    e = np.hypot(*(pd + off - p_ap).T)
    e_est = np.hypot(*(p + off - p_ap).T)
    return {"rmse_m": float(np.sqrt(np.mean(e ** 2))), "max_m": float(e.max()),
            "estimate_rms_m": float(np.sqrt(np.mean(e_est ** 2))), "n": int(len(e))}


# What AttitudeJudge reads from a log, besides what the pipeline consumes.
JUDGED_TYPES = ("ATTITUDE_QUATERNION", "ATTITUDE", "SIMSTATE")


class AttitudeJudge:
    """During a replay: our estimator's attitude against the autopilot's own (ATTITUDE_QUATERNION,
    else ATTITUDE) and against the simulator's truth (SIMSTATE, ArduPilot SITL) when the log has it.

    ``see(msg, estimator, t_vehicle_s)`` takes every vehicle message in log order; at each
    judged message our estimate is sampled as the pipeline holds it then (its newest state,
    at the pipeline's newest vehicle time). The autopilot's attitude is judged at its own
    messages (ATTITUDE_QUATERNION if the log has any: ATTITUDE then is the same estimate
    again); SIMSTATE, which has no time stamp, at its place in the log, where the autopilot's
    newest attitude is judged too, so both estimates meet the truth at the same instants.
    As in ``estimator_accuracy``: from ``skip_s`` after our estimator is ready, while the
    truth's (or the autopilot's) tilt is below 60 deg, Euler differences (2.28) wrapped.
    """

    def __init__(self, skip_s: float = 5.0) -> None:
        self.skip_s = float(skip_s)
        self._t_ready: float | None = None
        self._ap_q = None  # the autopilot's newest attitude (Q)
        self._rows = {"ATTITUDE_QUATERNION": [], "ATTITUDE": [], "SIMSTATE": []}  # t, Q ours, Q other[, Q ap]

    def see(self, msg, estimator, t_vehicle_s: float) -> None:
        mt = msg.get_type()
        if mt not in self._rows:
            return
        try:
            if mt == "ATTITUDE_QUATERNION":
                q = np.array([msg.q1, msg.q2, msg.q3, msg.q4], dtype=float)
                q = q / np.linalg.norm(q)
            else:
                q = euler_to_q(float(msg.roll), float(msg.pitch), float(msg.yaw))  # (2.28)
        except (TypeError, ValueError, ZeroDivisionError):
            return
        if not np.all(np.isfinite(q)):
            return
        if mt != "SIMSTATE" and (mt == "ATTITUDE_QUATERNION" or not self._rows["ATTITUDE_QUATERNION"]):
            self._ap_q = q
        if not getattr(estimator, "ready", False) or not math.isfinite(t_vehicle_s):
            return
        if self._t_ready is None:
            self._t_ready = t_vehicle_s
        if t_vehicle_s - self._t_ready < self.skip_s:
            return
        ours = np.asarray(estimator.state(t_vehicle_s).q, dtype=float)
        if mt == "SIMSTATE":
            self._rows[mt].append((t_vehicle_s, ours, q, self._ap_q))
        else:
            self._rows[mt].append((t_vehicle_s, ours, q))

    @staticmethod
    def _stats(t, q_a, q_b) -> dict | None:
        if not len(t):
            return None
        e_b = np.array([q_to_euler(q) for q in q_b])
        keep = np.degrees(np.arccos(np.clip(np.cos(e_b[:, 0]) * np.cos(e_b[:, 1]), -1, 1))) < 60.0
        if not keep.any():
            return None
        e_a = np.array([q_to_euler(q) for q in q_a])
        out = angle_stats_deg(e_a[keep], e_b[keep], np.asarray(q_a)[keep], np.asarray(q_b)[keep])
        out["duration_s"] = float(t[keep][-1] - t[keep][0])
        return out

    def report(self, series: bool = False) -> dict:
        """JSON-ready: ``vs_autopilot`` ({roll,pitch,yaw}_{rms,max}_deg, angle_rms_deg, n,
        duration_s, ``source``), ``vs_simstate`` and ``autopilot_vs_simstate`` (None without
        SIMSTATE); with ``series`` also ``_series`` (t_s and roll, pitch, yaw in rad) for a figure."""
        src = "ATTITUDE_QUATERNION" if self._rows["ATTITUDE_QUATERNION"] else "ATTITUDE"
        ap = self._rows[src]
        sim = [r for r in self._rows["SIMSTATE"] if r[3] is not None]
        out: dict = {"skip_s": self.skip_s, "vs_autopilot": None, "vs_simstate": None, "autopilot_vs_simstate": None}
        if ap:
            t = np.array([r[0] for r in ap])
            out["vs_autopilot"] = self._stats(t, [r[1] for r in ap], [r[2] for r in ap])
            if out["vs_autopilot"] is not None:
                out["vs_autopilot"]["source"] = src
        if sim:
            t = np.array([r[0] for r in sim])
            out["vs_simstate"] = self._stats(t, [r[1] for r in sim], [r[2] for r in sim])
            out["autopilot_vs_simstate"] = self._stats(t, [r[3] for r in sim], [r[2] for r in sim])
        if series:
            eul = lambda rows, i: np.array([q_to_euler(r[i]) for r in rows]).reshape(-1, 3)  # noqa: E731
            out["_series"] = {
                "autopilot": {"t_s": np.array([r[0] for r in ap]), "ours_rpy_rad": eul(ap, 1), "other_rpy_rad": eul(ap, 2),
                              "source": src},
                "simstate": {"t_s": np.array([r[0] for r in sim]), "ours_rpy_rad": eul(sim, 1),
                             "other_rpy_rad": eul(sim, 2), "autopilot_rpy_rad": eul(sim, 3)} if sim else None}
        return out
