"""Desired trajectories P_d(t) with analytic derivatives up to the fourth (Assumption 2).

The backstepping laws of chapter 4 need V_d, V_d', V_d'' and V_d''' (Assumption 2: P_d and
its first four derivatives exist and are bounded), so every reference here returns
``ReferenceSample(p, v, a, j, s)`` = (P_d, P_d', P_d'', P_d''', P_d'''') in closed form: no
numerical differentiation anywhere. NED: altitude is -z; the default hover is (0, 0, -1).

Kinds (choose with ``make_reference(name, **kwargs)``):

- ``hover``      hold a point and a heading.
- ``step``       a smoothed step: the 9th-order blend B(tau) = 126 tau^5 - 420 tau^6 +
                 540 tau^7 - 315 tau^8 + 70 tau^9 has B' .. B'''' = 0 at both ends, so P_d and
                 its derivatives up to the 4th are continuous (the 5th is not; nothing needs it).
- ``circle``     radius R, angular speed omega, altitude; the phase phi(t) spins up from rest
                 over ``spin_up_s`` with phi' = omega B(t / T_su), so the start is feasible
                 (a circle entered at full speed asks for a velocity step).
- ``figure8``    horizontal Lissajous 1:2, x = A sin(phi), y = B sin(2 phi) (the shape of
                 Neural-Fly's figure-8), same spin-up.
- ``waypoints``  a path through N >= 2 points: piecewise 9th-order polynomials that minimise
                 the integral of |d^5 P/dt^5|^2 ("minimum-crackle", one order above minimum
                 snap, so that snap itself is continuous), C^8 at interior waypoints and at
                 rest (derivatives 1..4 zero) at both ends. Minimum snap proper (7th order)
                 would leave P_d'''' discontinuous where the path starts and stops, which the
                 (4.x) feed-forward terms would see as a jump.

Per-tick cost: ``sample()`` is one call into a numba kernel that fills a (5, 4) array
[derivative order 0..4] x [N, E, D, yaw], plus the record; the rows are views of that fresh
array (the record owns it; consumers never write into it, records.py).
"""
from __future__ import annotations

import math
from typing import Callable, Sequence

import numpy as np

from sitl_ctl._jit import jit
from sitl_ctl.control.registry import TrajectoryKind
from sitl_ctl.records import ReferenceSample

__all__ = [
    "ReferenceError",
    "ReferenceKind",
    "TableReference",
    "Hover",
    "SmoothStep",
    "Circle",
    "Figure8",
    "Waypoints",
    "make_reference",
    "reference_kinds",
    "blend9",
]


class ReferenceError(ValueError):
    """Bad reference parameters; the message names the parameter."""


# ---------------------------------------------------------------------------------------
# Kernels (scalar arithmetic; numba-compiled, see _jit.py)
# ---------------------------------------------------------------------------------------


@jit
def _blend9(tau, out):
    """B(tau) of the 9th-order smoothstep and dB/dtau .. d^4B/dtau^4, clamped to [0, 1].

    out[0] = integral_0^tau B, out[1] = B, out[2..5] = B', B'', B''', B''''.
    B = 126 t^5 - 420 t^6 + 540 t^7 - 315 t^8 + 70 t^9 (B(0) = 0, B(1) = 1, B^(k) = 0 at both
    ends for k = 1..4); its integral over [0, 1] is 1/2.
    """
    if tau <= 0.0:
        for k in range(6):
            out[k] = 0.0
        return
    if tau >= 1.0:
        out[0] = 0.5 + (tau - 1.0)
        out[1] = 1.0
        for k in range(2, 6):
            out[k] = 0.0
        return
    t = tau
    t2 = t * t
    t3 = t2 * t
    t4 = t3 * t
    t5 = t4 * t
    t6 = t5 * t
    out[0] = t6 * (21.0 + t * (-60.0 + t * (67.5 + t * (-35.0 + t * 7.0))))
    out[1] = t5 * (126.0 + t * (-420.0 + t * (540.0 + t * (-315.0 + t * 70.0))))
    out[2] = t4 * (630.0 + t * (-2520.0 + t * (3780.0 + t * (-2520.0 + t * 630.0))))
    out[3] = t3 * (2520.0 + t * (-12600.0 + t * (22680.0 + t * (-17640.0 + t * 5040.0))))
    out[4] = t2 * (7560.0 + t * (-50400.0 + t * (113400.0 + t * (-105840.0 + t * 35280.0))))
    out[5] = t * (15120.0 + t * (-151200.0 + t * (453600.0 + t * (-529200.0 + t * 211680.0))))


@jit
def _hover_kernel(p, yaw):
    out = np.zeros((5, 4))
    out[0, 0] = p[0]
    out[0, 1] = p[1]
    out[0, 2] = p[2]
    out[0, 3] = yaw
    return out


@jit
def _step_kernel(t, t0, duration, p0, dp, yaw0, dyaw):
    """P_d = p0 + dp B(tau), tau = (t - t0)/T; d^k/dt^k = dp B^(k)(tau) / T^k."""
    b = np.empty(6)
    _blend9((t - t0) / duration, b)
    out = np.empty((5, 4))
    scale = 1.0
    for k in range(5):
        for i in range(3):
            out[k, i] = dp[i] * b[k + 1] * scale
        out[k, 3] = dyaw * b[k + 1] * scale
        scale /= duration
    for i in range(3):
        out[0, i] += p0[i]
    out[0, 3] += yaw0
    return out


@jit
def _phase(t, omega, spin_up, ph):
    """phi(t) and phi' .. phi'''' with phi' = omega B(t / T_su) (a smooth spin-up from rest).

    For t <= 0 the phase is held at 0; for T_su = 0 it is omega t from t = 0 (no spin-up).
    """
    if t <= 0.0:
        for k in range(5):
            ph[k] = 0.0
        return
    if spin_up <= 0.0:
        ph[0] = omega * t
        ph[1] = omega
        ph[2] = 0.0
        ph[3] = 0.0
        ph[4] = 0.0
        return
    b = np.empty(6)
    _blend9(t / spin_up, b)
    ph[0] = omega * spin_up * b[0]
    ph[1] = omega * b[1]
    ph[2] = omega * b[2] / spin_up
    ph[3] = omega * b[3] / (spin_up * spin_up)
    ph[4] = omega * b[4] / (spin_up * spin_up * spin_up)


@jit
def _harmonic(n, ph, phase0, cs):
    """cos(psi), sin(psi) and their 1st..4th time derivatives, psi = n phi(t) + phase0.

    With z = exp(i psi), z^(k) = (a_k + i b_k) z (Faa di Bruno):
      (a1, b1) = (0, psi1)
      (a2, b2) = (-psi1^2, psi2)
      (a3, b3) = (-3 psi1 psi2, psi3 - psi1^3)
      (a4, b4) = (psi1^4 - 3 psi2^2 - 4 psi1 psi3, psi4 - 6 psi1^2 psi2)
    cs[k, 0] = d^k cos(psi), cs[k, 1] = d^k sin(psi).
    """
    psi = n * ph[0] + phase0
    p1 = n * ph[1]
    p2 = n * ph[2]
    p3 = n * ph[3]
    p4 = n * ph[4]
    c = math.cos(psi)
    s = math.sin(psi)
    a1, b1 = 0.0, p1
    a2, b2 = -p1 * p1, p2
    a3, b3 = -3.0 * p1 * p2, p3 - p1 * p1 * p1
    a4, b4 = p1 * p1 * p1 * p1 - 3.0 * p2 * p2 - 4.0 * p1 * p3, p4 - 6.0 * p1 * p1 * p2
    cs[0, 0] = c
    cs[0, 1] = s
    cs[1, 0] = a1 * c - b1 * s
    cs[1, 1] = a1 * s + b1 * c
    cs[2, 0] = a2 * c - b2 * s
    cs[2, 1] = a2 * s + b2 * c
    cs[3, 0] = a3 * c - b3 * s
    cs[3, 1] = a3 * s + b3 * c
    cs[4, 0] = a4 * c - b4 * s
    cs[4, 1] = a4 * s + b4 * c


@jit
def _wrap_pi(a):
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@jit
def _circle_kernel(t, center, radius, omega, spin_up, phase0, yaw, tangent):
    """x = cx + R cos(phi + phi0), y = cy + R sin(phi + phi0), z = cz."""
    ph = np.empty(5)
    _phase(t, omega, spin_up, ph)
    cs = np.empty((5, 2))
    _harmonic(1.0, ph, phase0, cs)
    out = np.zeros((5, 4))
    for k in range(5):
        out[k, 0] = radius * cs[k, 0]
        out[k, 1] = radius * cs[k, 1]
    out[0, 0] += center[0]
    out[0, 1] += center[1]
    out[0, 2] = center[2]
    if tangent:
        # heading along the velocity: psi = phi + phi0 + sign(omega) pi/2, psi' = phi', psi'' = phi''
        sgn = 1.0 if omega > 0.0 else -1.0
        out[0, 3] = _wrap_pi(ph[0] + phase0 + sgn * 0.5 * math.pi)
        out[1, 3] = ph[1]
        out[2, 3] = ph[2]
        out[3, 3] = ph[3]
        out[4, 3] = ph[4]
    else:
        out[0, 3] = yaw
    return out


@jit
def _figure8_kernel(t, center, amp_x, amp_y, omega, spin_up, yaw):
    """x = cx + A sin(phi), y = cy + B sin(2 phi): a 1:2 Lissajous figure-8 about the centre."""
    ph = np.empty(5)
    _phase(t, omega, spin_up, ph)
    c1 = np.empty((5, 2))
    c2 = np.empty((5, 2))
    _harmonic(1.0, ph, 0.0, c1)
    _harmonic(2.0, ph, 0.0, c2)
    out = np.zeros((5, 4))
    for k in range(5):
        out[k, 0] = amp_x * c1[k, 1]
        out[k, 1] = amp_y * c2[k, 1]
    out[0, 0] += center[0]
    out[0, 1] += center[1]
    out[0, 2] = center[2]
    out[0, 3] = yaw
    return out


@jit
def _pp_kernel(t, knots, coeffs):
    """Evaluate the piecewise 9th-order polynomial (4 columns: N, E, D, yaw) and 4 derivatives.

    Segment i covers [knots[i], knots[i+1]] in local time u = (t - knots[i]) / T_i;
    coeffs[i, k, c] multiplies u^k. Before the first knot / after the last the end point is
    held (its derivatives 1..4 are zero by construction).
    """
    m = coeffs.shape[0]
    out = np.zeros((5, 4))
    if t <= knots[0]:
        for c in range(4):
            out[0, c] = coeffs[0, 0, c]
        return out
    if t >= knots[m]:
        for c in range(4):
            acc = 0.0
            for k in range(10):
                acc += coeffs[m - 1, k, c]
            out[0, c] = acc
        return out
    lo = 0
    hi = m
    while hi - lo > 1:  # bisection: knots[lo] <= t < knots[hi]
        mid = (lo + hi) // 2
        if knots[mid] <= t:
            lo = mid
        else:
            hi = mid
    i = lo
    dur = knots[i + 1] - knots[i]
    u = (t - knots[i]) / dur
    inv = 1.0 / dur
    for c in range(4):
        scale = 1.0
        for r in range(5):
            # d^r/dt^r = T^-r sum_k k!/(k-r)! c_k u^(k-r), by Horner
            acc = 0.0
            for k in range(9, r - 1, -1):
                f = 1.0
                for q in range(r):
                    f *= k - q
                acc = acc * u + f * coeffs[i, k, c]
            out[r, c] = acc * scale
            scale *= inv
    return out


def _sample_from(t_s: float, out: np.ndarray) -> ReferenceSample:
    r = out[:, :3]  # P_d and its derivatives: views of its rows
    yaw, yaw_rate, yaw_acc = out[:3, 3].tolist()
    return ReferenceSample(t_s, r[0], r[1], r[2], r[3], r[4], yaw, yaw_rate, yaw_acc)


@jit
def shift_table(out, shift):
    """A table moved in space: P_d += shift[:3], yaw_d += shift[3] (its derivatives unchanged)."""
    out[0, 0] += shift[0]
    out[0, 1] += shift[1]
    out[0, 2] += shift[2]
    out[0, 3] += shift[3]


# ---------------------------------------------------------------------------------------
# Validation helpers (the shells validate once; kernels never do)
# ---------------------------------------------------------------------------------------


def _finite(name: str, value, *, positive: bool = False, nonneg: bool = False, nonzero: bool = False) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ReferenceError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(x):
        raise ReferenceError(f"{name} must be finite, got {x!r}")
    if positive and x <= 0:
        raise ReferenceError(f"{name} must be > 0, got {x!r}")
    if nonneg and x < 0:
        raise ReferenceError(f"{name} must be >= 0, got {x!r}")
    if nonzero and x == 0:
        raise ReferenceError(f"{name} must be nonzero, got {x!r}")
    return x


def _vec(name: str, value, n: int) -> np.ndarray:
    try:
        v = np.array(value, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise ReferenceError(f"{name} must be {n} numbers, got {value!r}") from None
    if v.shape != (n,):
        raise ReferenceError(f"{name} must have {n} components, got {v.size}")
    if not np.all(np.isfinite(v)):
        raise ReferenceError(f"{name} must be finite, got {v.tolist()}")
    return v


# ---------------------------------------------------------------------------------------
# References (thin shells around the kernels)
# ---------------------------------------------------------------------------------------


class TableReference:
    """A reference whose kernel returns its table: row k = d^k/dt^k of (P_d, psi_d), k = 0..4.

    ``table(t)`` is that (5, 4) array, a new one per call; ``sample(t)`` the ReferenceSample
    of it (the position part a view of the table). ``steady``: the table is the same at
    every t (a holder may compute it once and copy it)."""

    steady = False

    def table(self, t_s: float) -> np.ndarray:
        raise NotImplementedError

    def sample(self, t_s: float) -> ReferenceSample:
        return _sample_from(t_s, self.table(t_s))


class Hover(TableReference):
    """Hold ``p_ned_m`` at heading ``yaw_rad``; every derivative is zero."""

    kind = "hover"
    steady = True

    def __init__(self, p_ned_m: Sequence[float] = (0.0, 0.0, -1.0), yaw_rad: float = 0.0):
        self.p_ned_m = _vec("p_ned_m", p_ned_m, 3)
        self.yaw_rad = _finite("yaw_rad", yaw_rad)
        self.nominal_duration_s = 10.0

    def table(self, t_s: float) -> np.ndarray:
        return _hover_kernel(self.p_ned_m, self.yaw_rad)

    def __repr__(self) -> str:
        return f"Hover(p_ned_m={self.p_ned_m.tolist()}, yaw_rad={self.yaw_rad})"


class SmoothStep(TableReference):
    """From ``start_ned_m`` to ``end_ned_m`` over [t_start_s, t_start_s + duration_s].

    P_d = P0 + (P1 - P0) B((t - t0)/T) with the 9th-order blend B (module docstring), so
    P_d .. P_d'''' are continuous; the peak speed is 2.46 |P1 - P0| / T (B' max = 315/128).
    The heading blends from ``yaw_start_rad`` to ``yaw_end_rad`` the same way.
    """

    kind = "step"

    def __init__(self, start_ned_m: Sequence[float] = (0.0, 0.0, -1.0), end_ned_m: Sequence[float] = (1.0, 0.0, -1.0),
                 t_start_s: float = 1.0, duration_s: float = 2.0, yaw_start_rad: float = 0.0, yaw_end_rad: float | None = None):
        self.start_ned_m = _vec("start_ned_m", start_ned_m, 3)
        self.end_ned_m = _vec("end_ned_m", end_ned_m, 3)
        self.t_start_s = _finite("t_start_s", t_start_s)
        self.duration_s = _finite("duration_s", duration_s, positive=True)
        self.yaw_start_rad = _finite("yaw_start_rad", yaw_start_rad)
        self.yaw_end_rad = self.yaw_start_rad if yaw_end_rad is None else _finite("yaw_end_rad", yaw_end_rad)
        self._dp = self.end_ned_m - self.start_ned_m
        self.nominal_duration_s = max(self.t_start_s, 0.0) + self.duration_s + 5.0

    def table(self, t_s: float) -> np.ndarray:
        return _step_kernel(float(t_s), self.t_start_s, self.duration_s, self.start_ned_m, self._dp,
                            self.yaw_start_rad, self.yaw_end_rad - self.yaw_start_rad)

    def __repr__(self) -> str:
        return (f"SmoothStep(start_ned_m={self.start_ned_m.tolist()}, end_ned_m={self.end_ned_m.tolist()}, "
                f"t_start_s={self.t_start_s}, duration_s={self.duration_s})")


class Circle(TableReference):
    """A horizontal circle at ``altitude_m`` (z = -altitude), radius R, angular speed omega.

    x = c_N + R cos(phi + phi0), y = c_E + R sin(phi + phi0); omega > 0 turns N -> E
    (clockwise seen from above in NED). The phase spins up from rest over ``spin_up_s``
    (phi' = omega B(t/T_su)); 0 enters the circle at full speed (a velocity step at t = 0).
    ``center_ne_m=None`` puts the centre so that the path starts at N = E = 0, i.e. at the
    default hover point. ``heading="tangent"`` points the nose along the velocity
    (yaw = phi + phi0 + sign(omega) pi/2), ``"fixed"`` holds ``yaw_rad``.
    Centripetal acceleration at full speed: R omega^2.
    """

    kind = "circle"

    def __init__(self, radius_m: float = 1.0, omega_rad_s: float = 0.5, altitude_m: float = 1.0,
                 center_ne_m: Sequence[float] | None = None, phase0_rad: float = 0.0, spin_up_s: float = 2.0,
                 yaw_rad: float = 0.0, heading: str = "fixed"):
        self.radius_m = _finite("radius_m", radius_m, positive=True)
        self.omega_rad_s = _finite("omega_rad_s", omega_rad_s, nonzero=True)
        self.altitude_m = _finite("altitude_m", altitude_m)
        self.phase0_rad = _finite("phase0_rad", phase0_rad)
        self.spin_up_s = _finite("spin_up_s", spin_up_s, nonneg=True)
        self.yaw_rad = _finite("yaw_rad", yaw_rad)
        if heading not in ("fixed", "tangent"):
            raise ReferenceError(f"heading must be 'fixed' or 'tangent', got {heading!r}")
        self.heading = heading
        if center_ne_m is None:
            c = -self.radius_m * np.array([math.cos(self.phase0_rad), math.sin(self.phase0_rad)])
        else:
            c = _vec("center_ne_m", center_ne_m, 2)
        self.center_ned_m = np.array([c[0], c[1], -self.altitude_m])
        # one lap at full speed after the spin-up (which covers half the spin-up time's angle)
        self.nominal_duration_s = self.spin_up_s + 2.0 * math.pi / abs(self.omega_rad_s)

    def table(self, t_s: float) -> np.ndarray:
        return _circle_kernel(float(t_s), self.center_ned_m, self.radius_m, self.omega_rad_s,
                              self.spin_up_s, self.phase0_rad, self.yaw_rad, self.heading == "tangent")

    def __repr__(self) -> str:
        return (f"Circle(radius_m={self.radius_m}, omega_rad_s={self.omega_rad_s}, altitude_m={self.altitude_m}, "
                f"center_ned_m={self.center_ned_m.tolist()}, spin_up_s={self.spin_up_s}, heading={self.heading!r})")


class Figure8(TableReference):
    """Horizontal figure-8, Lissajous 1:2: x = c_N + A sin(phi), y = c_E + B sin(2 phi).

    One figure per 2 pi / omega at full speed; starts at the centre (default N = E = 0, the
    default hover point) with the same smooth spin-up as the circle. The peak horizontal
    speed is omega sqrt(A^2 + 4 B^2) (at the crossing), the peak acceleration ~ omega^2
    max(A, 4 B).
    """

    kind = "figure8"

    def __init__(self, amp_x_m: float = 1.0, amp_y_m: float = 0.5, omega_rad_s: float = 0.5, altitude_m: float = 1.0,
                 center_ne_m: Sequence[float] = (0.0, 0.0), spin_up_s: float = 2.0, yaw_rad: float = 0.0):
        self.amp_x_m = _finite("amp_x_m", amp_x_m, positive=True)
        self.amp_y_m = _finite("amp_y_m", amp_y_m, positive=True)
        self.omega_rad_s = _finite("omega_rad_s", omega_rad_s, nonzero=True)
        self.altitude_m = _finite("altitude_m", altitude_m)
        c = _vec("center_ne_m", center_ne_m, 2)
        self.center_ned_m = np.array([c[0], c[1], -self.altitude_m])
        self.spin_up_s = _finite("spin_up_s", spin_up_s, nonneg=True)
        self.yaw_rad = _finite("yaw_rad", yaw_rad)
        self.nominal_duration_s = self.spin_up_s + 2.0 * math.pi / abs(self.omega_rad_s)

    def table(self, t_s: float) -> np.ndarray:
        return _figure8_kernel(float(t_s), self.center_ned_m, self.amp_x_m, self.amp_y_m,
                               self.omega_rad_s, self.spin_up_s, self.yaw_rad)

    def __repr__(self) -> str:
        return (f"Figure8(amp_x_m={self.amp_x_m}, amp_y_m={self.amp_y_m}, omega_rad_s={self.omega_rad_s}, "
                f"altitude_m={self.altitude_m}, spin_up_s={self.spin_up_s})")


_FACT = np.array([float(math.factorial(k)) for k in range(10)])


def _dpoly_row(k_order: int, u: float) -> np.ndarray:
    """Row vector r with r @ c = d^k/du^k sum_j c_j u^j at u (u = 0 or 1)."""
    row = np.zeros(10)
    for j in range(k_order, 10):
        row[j] = _FACT[j] / _FACT[j - k_order] * (u ** (j - k_order))
    return row


def min_crackle_coeffs(points: np.ndarray, durations: np.ndarray) -> np.ndarray:
    """Coefficients (M, 10, C) of the piecewise 9th-order spline through ``points`` (M+1, C).

    Minimises sum_i integral |d^5 p/dt^5|^2 over the segments: the Euler-Lagrange equation
    p^(10) = 0 makes each piece a 9th-order polynomial; the optimum is C^8 at interior knots.
    Constraints (10 M in all): 2 M interpolation, 4 + 4 end derivatives (1..4) = 0, 8 (M - 1)
    continuity conditions of derivatives 1..8. In local time u = (t - t_i)/T_i the r-th time
    derivative is T_i^-r d^r/du^r; each continuity row is scaled by T_i^r to keep the system
    well conditioned.
    """
    m = len(durations)
    n = 10 * m
    a = np.zeros((n, n))
    rhs = np.zeros((n, points.shape[1]))
    row = 0
    for i in range(m):
        a[row, 10 * i:10 * i + 10] = _dpoly_row(0, 0.0)
        rhs[row] = points[i]
        row += 1
        a[row, 10 * i:10 * i + 10] = _dpoly_row(0, 1.0)
        rhs[row] = points[i + 1]
        row += 1
    for r in range(1, 5):  # at rest at both ends
        a[row, 0:10] = _dpoly_row(r, 0.0)
        row += 1
        a[row, 10 * (m - 1):10 * m] = _dpoly_row(r, 1.0)
        row += 1
    for i in range(m - 1):
        ratio = durations[i] / durations[i + 1]
        for r in range(1, 9):
            a[row, 10 * i:10 * i + 10] = _dpoly_row(r, 1.0)
            a[row, 10 * (i + 1):10 * (i + 2)] = -_dpoly_row(r, 0.0) * ratio**r
            row += 1
    assert row == n
    sol = np.linalg.solve(a, rhs)
    return np.ascontiguousarray(sol.reshape(m, 10, points.shape[1]))


class Waypoints(TableReference):
    """A path through ``points_ned_m`` (N >= 2) on a minimum-crackle spline (module docstring).

    Segment durations are ``durations_s`` (N - 1 positive numbers) or, when not given, the
    leg length over the mean speed ``speed_m_s`` (at least ``min_segment_s``). The path
    starts at ``t_start_s`` (the first point is held before) and holds the last point after.
    The heading is ``yaw_rad`` throughout, or follows ``yaws_rad`` (one per waypoint) on the
    same spline.
    """

    kind = "waypoints"

    DEFAULT_POINTS = ((0.0, 0.0, -1.0), (1.0, 0.0, -1.0), (1.0, 1.0, -1.0), (0.0, 1.0, -1.0), (0.0, 0.0, -1.0))

    def __init__(self, points_ned_m: Sequence[Sequence[float]] = DEFAULT_POINTS, durations_s: Sequence[float] | None = None,
                 speed_m_s: float = 0.5, min_segment_s: float = 1.0, t_start_s: float = 0.0,
                 yaw_rad: float = 0.0, yaws_rad: Sequence[float] | None = None):
        try:
            pts = np.array(points_ned_m, dtype=float)
        except (TypeError, ValueError):
            raise ReferenceError(f"points_ned_m must be a list of (N, E, D) points, got {points_ned_m!r}") from None
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ReferenceError(f"points_ned_m must be a list of (N, E, D) points, got an array of shape {pts.shape}")
        if pts.shape[0] < 2:
            raise ReferenceError(f"waypoints needs at least 2 points, got {pts.shape[0]}")
        if not np.all(np.isfinite(pts)):
            raise ReferenceError("points_ned_m must be finite")
        m = pts.shape[0] - 1
        self.speed_m_s = _finite("speed_m_s", speed_m_s, positive=True)
        self.min_segment_s = _finite("min_segment_s", min_segment_s, positive=True)
        if durations_s is None:
            legs = np.linalg.norm(np.diff(pts, axis=0), axis=1)
            dur = np.maximum(legs / self.speed_m_s, self.min_segment_s)
        else:
            dur = np.array(durations_s, dtype=float).reshape(-1)
            if dur.size != m:
                raise ReferenceError(f"durations_s must have {m} entries (one per segment), got {dur.size}")
            if not np.all(np.isfinite(dur)) or np.any(dur <= 0):
                raise ReferenceError(f"durations_s must be positive and finite, got {dur.tolist()}")
        self.t_start_s = _finite("t_start_s", t_start_s)
        self.yaw_rad = _finite("yaw_rad", yaw_rad)
        if yaws_rad is None:
            yaws = np.full(m + 1, self.yaw_rad)
        else:
            yaws = np.array(yaws_rad, dtype=float).reshape(-1)
            if yaws.size != m + 1 or not np.all(np.isfinite(yaws)):
                raise ReferenceError(f"yaws_rad must have {m + 1} finite entries (one per waypoint), got {yaws.tolist()}")
        self.points_ned_m = pts
        self.durations_s = dur
        self.knots_s = self.t_start_s + np.concatenate([[0.0], np.cumsum(dur)])
        self._coeffs = min_crackle_coeffs(np.column_stack([pts, yaws]), dur)
        self.nominal_duration_s = float(self.knots_s[-1]) + 3.0

    def table(self, t_s: float) -> np.ndarray:
        return _pp_kernel(float(t_s), self.knots_s, self._coeffs)

    def __repr__(self) -> str:
        return f"Waypoints(points_ned_m={self.points_ned_m.tolist()}, durations_s={self.durations_s.tolist()})"


# ---------------------------------------------------------------------------------------
# Choice by name: an Enum and a table
# ---------------------------------------------------------------------------------------


# The names live in the registry (one list for every command); this table holds the
# analytic kinds. STICKS is not here: it is control.stick_reference, built by the pipeline.
ReferenceKind = TrajectoryKind

_TABLE: dict[TrajectoryKind, Callable[..., object]] = {
    TrajectoryKind.HOVER: Hover,
    TrajectoryKind.STEP: SmoothStep,
    TrajectoryKind.CIRCLE: Circle,
    TrajectoryKind.FIGURE8: Figure8,
    TrajectoryKind.WAYPOINTS: Waypoints,
}


def reference_kinds() -> list[str]:
    return [k.value for k in _TABLE]


def make_reference(name: TrajectoryKind | str, **kwargs):
    """Build a reference by name (hover, step, circle, figure8, waypoints) with keyword parameters.

    Unknown names and unknown keywords raise ReferenceError naming them.
    """
    try:
        kind = TrajectoryKind(name)
    except ValueError:
        kind = None
    if kind not in _TABLE:
        raise ReferenceError(f"unknown reference {name!r}; choose one of {', '.join(reference_kinds())}") from None
    cls = _TABLE[kind]
    import inspect

    known = [p for p in inspect.signature(cls.__init__).parameters if p != "self"]
    unknown = sorted(set(kwargs) - set(known))
    if unknown:
        raise ReferenceError(f"{kind.value}: unrecognized parameter(s) {', '.join(map(repr, unknown))} "
                             f"(known: {', '.join(known)})")
    return cls(**kwargs)


def blend9(tau: float) -> np.ndarray:
    """[integral B, B, B', B'', B''', B''''] at tau (for tests and plots)."""
    out = np.empty(6)
    _blend9(float(tau), out)
    return out
