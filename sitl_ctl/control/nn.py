"""Neural-network approximators of the four-step controller, (4.54)-(4.55) and (4.63).

The gyroscopic terms of (4.54),

    f1 = (Iy - Iz)/Ix w2 w3,  f2 = (Iz - Ix)/Iy w1 w3,  f3 = (Ix - Iy)/Iz w1 w2,

are approximated by three single-hidden-layer networks (4.55), f_i ~ rho_i^T xi_i, each fed
the two angular velocities the term depends on (Figs 4.1-4.3):

    xi_1 = xi(w2, w3),  xi_2 = xi(w1, w3),  xi_3 = xi(w1, w2)

with 9 hidden cells each (4.2: "9 cells are good enough"). The weights follow the
sigma-modified law (4.63)

    rho_hat_i' = Gamma_i^-1 omega_ei xi_i - sigma_i rho_hat_i

(slip: (4.63) writes omega_1e for omega_e1; the proof (4.59) needs omega_ei, the i-th
component of omega_e = omega - omega_alpha (4.42)). Gamma_i = gamma_i I9 (4.2.1 uses
Gamma = 20 I9), so the kernels take one scalar gamma per network.

Activations (docs/thesis-notes.md): 4.2 calls them "tangential", 4.2.1 simulates with
triangular ones centred at -0.2 (cells 1-3), 0 (cells 4-6), 0.2 (cells 7-9), width 0.06.
Each cell has two inputs, so the nine centres are read as a 3 x 3 grid: cell k = 3 i + j
(i, j = 0, 1, 2) sits at (c_i, c_j) with c = (-0.2, 0, 0.2); cells 1-3 then share the
first input's centre -0.2, cells 4-6 share 0, cells 7-9 share 0.2, as the text says.

- TRIANGULAR: xi_k(a, b) = tri(a - c_i) tri(b - c_j), tri(x) = max(0, 1 - |x| / w).
  ``w`` (0.06) is read as the half-base: the cell is non-zero for |a - c_i| < w and
  |b - c_j| < w. With centres 0.2 apart the supports do not overlap, so at most one cell
  is active and ||xi|| <= 1; outside |a|, |b| < 0.26 rad/s every cell is 0 and the network
  is silent (the thesis's choice; the sigma term then decays the weights).
- TANH: xi_k(a, b) = tanh((a - c_i)/w) tanh((b - c_j)/w), the smooth reading of
  "tangential". Bounded, |xi_k| <= 1, so ||xi|| <= 3; the cell centred at (0, 0) is
  ~ a b / w^2 near the origin, the shape of the bilinear f_i.

Every kernel is @jit scalar code on float64 arrays and allocates only its outputs.
"""
from __future__ import annotations

import math
from enum import Enum

import numpy as np

from sitl_ctl._jit import jit

__all__ = [
    "Activation",
    "N_CELLS",
    "N_WEIGHTS",
    "THESIS_CENTRES",
    "THESIS_WIDTH",
    "grid_centres",
    "activations",
    "nn_xi",
    "nn_output",
    "weight_rate",
    "activations_reference",
]

N_CELLS = 9  # hidden cells per network (4.2)
N_WEIGHTS = 3 * N_CELLS  # rho_hat_1, rho_hat_2, rho_hat_3 stacked
THESIS_CENTRES = (-0.2, 0.0, 0.2)  # 4.2.1, rad/s
THESIS_WIDTH = 0.06  # 4.2.1, rad/s


class Activation(str, Enum):
    """Hidden-layer activation of (4.55)."""

    TRIANGULAR = "triangular"  # as simulated in 4.2.1
    TANH = "tanh"  # as 4.2's text says ("tangential")

    @property
    def code(self) -> int:
        return _CODES[self]


_CODES = {Activation.TRIANGULAR: 0, Activation.TANH: 1}


def grid_centres(centres=THESIS_CENTRES) -> tuple[np.ndarray, np.ndarray]:
    """(c_a, c_b), each (9,): cell k = 3 i + j at (centres[i], centres[j])."""
    c = np.asarray(centres, dtype=float)
    if c.shape != (3,):
        raise ValueError(f"need 3 centres per input for a 3 x 3 grid of 9 cells, got {c.shape}")
    ca = np.repeat(c, 3)
    cb = np.tile(c, 3)
    return ca, cb


# ---------------------------------------------------------------------------------------
# Kernels
# ---------------------------------------------------------------------------------------


@jit
def _cell(a, b, ca, cb, width, kind):
    if kind == 0:  # triangular
        ta = 1.0 - abs(a - ca) / width
        tb = 1.0 - abs(b - cb) / width
        if ta <= 0.0 or tb <= 0.0:
            return 0.0
        return ta * tb
    return math.tanh((a - ca) / width) * math.tanh((b - cb) / width)


@jit
def activations(a, b, ca, cb, width, kind):
    """xi(a, b) of (4.55): the nine hidden-cell outputs for the input pair (a, b)."""
    xi = np.empty(9)
    for k in range(9):
        xi[k] = _cell(a, b, ca[k], cb[k], width, kind)
    return xi


@jit
def nn_xi(omega, ca, cb, width, kind):
    """(3, 9): row i is xi_i of (4.55), fed (w2, w3), (w1, w3), (w1, w2) respectively."""
    w1, w2, w3 = omega[0], omega[1], omega[2]
    xi = np.empty((3, 9))
    for k in range(9):
        xi[0, k] = _cell(w2, w3, ca[k], cb[k], width, kind)
        xi[1, k] = _cell(w1, w3, ca[k], cb[k], width, kind)
        xi[2, k] = _cell(w1, w2, ca[k], cb[k], width, kind)
    return xi


@jit
def nn_output(rho_hat, xi):
    """f_hat_i = rho_hat_i^T xi_i (4.55), i = 1..3; rho_hat is (27,) = [rho_1, rho_2, rho_3]."""
    f = np.zeros(3)
    for i in range(3):
        s = 0.0
        for k in range(9):
            s += rho_hat[9 * i + k] * xi[i, k]
        f[i] = s
    return f


@jit
def weight_rate(rho_hat, xi, omega_e, gamma, sigma):
    """(4.63): rho_hat_i' = Gamma_i^-1 omega_ei xi_i - sigma_i rho_hat_i, Gamma_i = gamma_i I9.

    ``gamma`` and ``sigma`` are (3,), one per network; returns (27,).
    """
    out = np.empty(27)
    for i in range(3):
        g = omega_e[i] / gamma[i]
        for k in range(9):
            out[9 * i + k] = g * xi[i, k] - sigma[i] * rho_hat[9 * i + k]
    return out


# ---------------------------------------------------------------------------------------
# Readable reference (numpy, vectorised) for the equivalence tests
# ---------------------------------------------------------------------------------------


def activations_reference(a: float, b: float, centres=THESIS_CENTRES, width: float = THESIS_WIDTH,
                          activation: Activation = Activation.TRIANGULAR) -> np.ndarray:
    """Same as ``activations`` written on the 3 x 3 grid with numpy, for tests."""
    c = np.asarray(centres, dtype=float)
    if Activation(activation) is Activation.TRIANGULAR:
        ga = np.maximum(0.0, 1.0 - np.abs(a - c) / width)
        gb = np.maximum(0.0, 1.0 - np.abs(b - c) / width)
    else:
        ga = np.tanh((a - c) / width)
        gb = np.tanh((b - c) / width)
    return np.outer(ga, gb).ravel()  # cell 3 i + j = g_a[i] g_b[j]
