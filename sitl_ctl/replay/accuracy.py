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

__all__ = ["estimator_accuracy", "angle_stats_deg"]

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
