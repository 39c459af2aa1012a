"""Wind: constant, discrete 1-cosine gusts and Dryden-like turbulence, as functions of t.

The wind w(t) is the air's velocity in NED (m/s); the plant's drag acts on the airspeed
V - w ((4.2) + linear drag). The thesis's model has no wind ("an ideal environment without
wind and turbulence", 4.2.1, 4.3.2); its flights met gusts "at about 100 s and 800 s"
(4.2.2) of unreported size: ``FOUR_STEP_FLIGHT_GUSTS`` places gusts at those times, with a
size chosen here (not from the thesis).

Every model is a pure function of t once built: turbulence is generated at construction
on a fixed grid from an injected, seeded ``np.random.Generator`` and read back by linear
interpolation, so the same t gives the same wind whatever the order of the queries.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from sitl_ctl._jit import jit

__all__ = [
    "Gust",
    "FOUR_STEP_FLIGHT_GUSTS",
    "flight_gusts_for",
    "DrydenTurbulence",
    "WindModel",
]


@jit
def _ar1(x: np.ndarray, noise: np.ndarray, a: float, b: float) -> None:
    """x_k = a x_{k-1} + b n_k for k >= 1, in place from x_0 (the exact discretisation of the
    first-order Dryden filter over dt)."""
    for k in range(1, x.shape[0]):
        x[k] = b * noise[k] + a * x[k - 1]


@dataclass(frozen=True, slots=True)
class Gust:
    """A discrete 1-cosine gust: w(t) = A/2 (1 - cos(2 pi (t - t0)/D)) along ``direction``
    for t0 <= t <= t0 + D (MIL-F-8785C's discrete gust shape, in time)."""

    t_start_s: float
    duration_s: float
    amplitude_m_s: float
    direction_ned: tuple[float, float, float] = (1.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if not (self.duration_s > 0 and math.isfinite(self.duration_s)):
            raise ValueError(f"gust duration must be > 0, got {self.duration_s}")
        if not (math.isfinite(self.t_start_s) and math.isfinite(self.amplitude_m_s)):
            raise ValueError("gust start and amplitude must be finite")
        n = math.sqrt(sum(c * c for c in self.direction_ned))
        if not n > 0:
            raise ValueError("gust direction must be a non-zero vector")

    def at(self, t_s: float) -> np.ndarray:
        return self.speed(t_s) * self._unit()

    def speed(self, t_s: float) -> float:
        tau = (t_s - self.t_start_s) / self.duration_s
        if tau <= 0.0 or tau >= 1.0:
            return 0.0
        return 0.5 * self.amplitude_m_s * (1.0 - math.cos(2.0 * math.pi * tau))

    def _unit(self) -> np.ndarray:
        d = np.asarray(self.direction_ned, dtype=float)
        return d / np.linalg.norm(d)


# 4.2.2: "gust of winds at about 100 s and 800 s". Size and shape are not reported; 4 m/s
# peak over 6 s from the north-east, then 5 m/s over 8 s from the west, is our choice.
FOUR_STEP_FLIGHT_GUSTS: tuple[Gust, ...] = (
    Gust(100.0, 6.0, 4.0, (-1.0, -1.0, 0.0)),
    Gust(800.0, 8.0, 5.0, (1.0, 0.0, 0.0)),
)
_FLIGHT_LENGTH_S = 900.0  # the four-step flight's record (Figs 4.10-4.11) is ~900 s long


def flight_gusts_for(duration_s: float) -> tuple[Gust, ...]:
    """The four-step flight's gusts, at their times when the run is long enough (>= 900 s),
    else at the same fractions of the run (100/900 and 800/900), shortened to fit."""
    if duration_s >= _FLIGHT_LENGTH_S:
        return FOUR_STEP_FLIGHT_GUSTS
    k = duration_s / _FLIGHT_LENGTH_S
    out = []
    for g in FOUR_STEP_FLIGHT_GUSTS:
        d = min(g.duration_s, max(0.1 * duration_s, 1e-3))
        out.append(Gust(g.t_start_s * k, d, g.amplitude_m_s, g.direction_ned))
    return tuple(out)


@dataclass(frozen=True)
class DrydenTurbulence:
    """Dryden-like turbulence along N, E, D, sampled on a grid and interpolated.

    Horizontal components: the Dryden longitudinal form, a first-order Gauss-Markov
    process with PSD Phi(w) = sigma^2 (2L/(pi V)) / (1 + (L w / V)^2), generated exactly
    (x_{k+1} = a x_k + sigma sqrt(1 - a^2) n_k, a = exp(-V dt / L)). Vertical: the same
    with its own sigma and length scale. (The full Dryden lateral/vertical forms have an
    extra lead term; we keep the first-order form for all three axes: "Dryden-like".)
    Defaults are low-altitude MIL-F-8785C numbers at 10 m for light turbulence: L_u = L_v
    = 67 m, L_w = 10 m, sigma_w = 0.1 W20 with W20 = 7.7 m/s, sigma_u/sigma_w = 1.9.
    ``airspeed_m_s`` is the speed at which the frozen field is carried past the vehicle
    (the mean wind for a hovering vehicle; at least 1 m/s so the process is defined).
    """

    duration_s: float
    rng: np.random.Generator = field(repr=False)
    sigma_ned_m_s: tuple[float, float, float] = (1.46, 1.46, 0.77)
    length_scale_ned_m: tuple[float, float, float] = (67.0, 67.0, 10.0)
    airspeed_m_s: float = 5.0
    dt_s: float = 0.01
    _t: np.ndarray = field(init=False, repr=False)
    _w: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not (self.duration_s >= 0 and math.isfinite(self.duration_s)):
            raise ValueError(f"duration_s must be >= 0, got {self.duration_s}")
        if not self.dt_s > 0:
            raise ValueError("dt_s must be > 0")
        if any(s < 0 for s in self.sigma_ned_m_s) or any(not L > 0 for L in self.length_scale_ned_m):
            raise ValueError("sigma must be >= 0 and length scales > 0")
        V = max(float(self.airspeed_m_s), 1.0)
        n = int(math.ceil(self.duration_s / self.dt_s)) + 2
        sig = np.asarray(self.sigma_ned_m_s, dtype=float)
        a = np.exp(-V * self.dt_s / np.asarray(self.length_scale_ned_m, dtype=float))
        b = sig * np.sqrt(1.0 - a * a)
        noise = self.rng.standard_normal((n, 3))
        w = np.empty((n, 3))
        w[0] = sig * noise[0]  # x_0 drawn from the stationary distribution N(0, sigma^2)
        for i in range(3):
            _ar1(w[:, i], noise[:, i], float(a[i]), float(b[i]))
        object.__setattr__(self, "_t", np.arange(n) * self.dt_s)
        object.__setattr__(self, "_w", w)

    def sample(self, t_s: np.ndarray) -> np.ndarray:
        """(n, 3) at each time of ``t_s`` (linear interpolation; clamped to the grid)."""
        t = np.asarray(t_s, dtype=float)
        return np.stack([np.interp(t, self._t, self._w[:, i]) for i in range(3)], axis=1)

    def at(self, t_s: float) -> np.ndarray:
        t = min(max(t_s, 0.0), self._t[-1])
        k = min(int(t / self.dt_s), len(self._t) - 2)
        f = (t - self._t[k]) / self.dt_s
        return (1.0 - f) * self._w[k] + f * self._w[k + 1]


@dataclass(frozen=True)
class WindModel:
    """w(t) = constant + sum of gusts + turbulence (any may be absent)."""

    constant_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gusts: tuple[Gust, ...] = ()
    turbulence: DrydenTurbulence | None = None

    @property
    def is_calm(self) -> bool:
        return not any(self.constant_ned_m_s) and not self.gusts and self.turbulence is None

    def at(self, t_s: float) -> np.ndarray:
        w = np.array(self.constant_ned_m_s, dtype=float)
        for g in self.gusts:
            s = g.speed(t_s)
            if s:
                w += s * g._unit()
        if self.turbulence is not None:
            w += self.turbulence.at(t_s)
        return w

    def sample(self, t_s: np.ndarray) -> np.ndarray:
        """(n, 3): w at each time of ``t_s`` (vectorised; equals ``at`` pointwise)."""
        t = np.asarray(t_s, dtype=float)
        out = np.empty((t.size, 3))
        out[:] = np.asarray(self.constant_ned_m_s, dtype=float)
        for g in self.gusts:
            tau = (t - g.t_start_s) / g.duration_s
            inside = (tau > 0.0) & (tau < 1.0)
            speed = np.where(inside, 0.5 * g.amplitude_m_s * (1.0 - np.cos(2.0 * np.pi * tau)), 0.0)
            out += speed[:, None] * g._unit()[None, :]
        if self.turbulence is not None:
            out += self.turbulence.sample(t)
        return out
