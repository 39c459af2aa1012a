"""Tracking summary shared by ``simulate``, ``fly`` and ``replay`` (same keys everywhere)."""
from __future__ import annotations

import math
from typing import Mapping

import numpy as np

# A run has diverged when its position error passes this, or any state is non-finite.
DIVERGENCE_POSITION_ERROR_M = 50.0


def tilt_deg(q: np.ndarray) -> np.ndarray:
    """Angle between body z and NED down, from R(Q)[2,2] = 1 - 2(q1^2 + q2^2) (2.30)."""
    q = np.atleast_2d(q)
    c = np.clip(1.0 - 2.0 * (q[:, 1] ** 2 + q[:, 2] ** 2), -1.0, 1.0)
    return np.degrees(np.arccos(c))


TRACKING_KEYS = ("t_s", "true_p_ned_m", "p_ned_m", "p_d", "true_q", "q", "saturated")  # what it reads


def tracking_summary(arrays: Mapping[str, np.ndarray], *, horizontal_only: bool = False,
                     settle_s: float = 0.0) -> dict[str, float | bool | None]:
    """rmse/final/max position error, max tilt, saturation fraction, diverged.

    Uses ``true_p_ned_m`` when present (simulation), else ``p_ned_m`` (the estimate, in
    flight). ``horizontal_only`` scores x, y alone (manual altitude). ``settle_s`` drops
    the first seconds from the RMSE and max (not from ``diverged``).
    """
    t = np.asarray(arrays["t_s"], dtype=float)
    p = np.asarray(arrays.get("true_p_ned_m", arrays.get("p_ned_m")), dtype=float)
    p_d = np.asarray(arrays["p_d"], dtype=float)
    cols = slice(0, 2) if horizontal_only else slice(0, 3)
    err = np.linalg.norm((p_d - p)[:, cols], axis=1) if len(t) else np.zeros(0)
    finite = np.isfinite(err)
    diverged = bool((~finite).any() or (err[finite] > DIVERGENCE_POSITION_ERROR_M).any()) if len(err) else False
    keep = (t - (t[0] if len(t) else 0.0)) >= settle_s
    e = err[keep & finite]
    q = arrays.get("true_q", arrays.get("q"))
    tilt = tilt_deg(np.asarray(q))[keep] if q is not None and len(t) else np.zeros(0)
    sat = arrays.get("saturated")

    def f(x: float) -> float | None:
        return float(x) if math.isfinite(x) else None

    return {
        "rmse_position_m": f(float(np.sqrt(np.mean(e**2)))) if len(e) else None,
        "final_position_error_m": f(float(err[-1])) if len(err) else None,
        "max_position_error_m": f(float(e.max())) if len(e) else None,
        "max_tilt_deg": f(float(np.nanmax(tilt))) if len(tilt) else None,
        "saturation_fraction": float(np.nanmean(sat)) if sat is not None and len(sat) else 0.0,
        "diverged": diverged,
    }
