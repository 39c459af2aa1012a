"""The four-step backstepping position controller with NN approximation, thesis 4.2.

Step by step, with the thesis's numbers (NED, Q scalar first, R(Q) inertial -> body):

    e1       = P_d - P                                           (4.9)
    alpha_1  = K1 e1 + P_d'                                      (4.16)  virtual velocity
    e2       = alpha_1 - V                                       (4.18)
    mu_d     = Kp e1 + K2 e2 + alpha_1'                          (4.23)  virtual acceleration
    Q_d      from mu_d (App. C, q_d3 = 0; yaw set-point as an extension)
    T        = m ||mu_d - g e3||  (D.2), or given (the pilot's throttle)
    Q_e      = Q_d^-1 ⊙ Q = [q_e0, q_e]                          (4.7)
    omega_d  = M(mu_d) mu_d'                                      (App. D, (D.14))
    omega_a  = -K3 q_e - W e2 + omega_d                           (4.44), W of (A.22)
    omega_e  = omega - omega_a                                    (4.42)
    f_hat_i  = rho_hat_i^T xi_i                                   (4.55)
    tau_i    = I_hat_i (-k4_i w_ei - w_ei/2 - q_ei + omega_a_i' - f_hat_i)      (4.78)
    rho_hat_i' = Gamma_i^-1 w_ei xi_i - sigma_i rho_hat_i        (4.63) (slip: omega_1e -> omega_e1)
    I_hat_i'   = -w_ei u_i / lambda_i - nu_i I_hat_i,  u_i = tau_i / I_hat_i    (4.67), (4.60)

theta = [rho_hat_1 (9), rho_hat_2 (9), rho_hat_3 (9), I_hat (3)] (30,).

Derivatives the law needs (exact mode, along the model (4.1)-(4.4) and the reference):
omega_a depends on (t, P, V, Q) only, so omega_a' is its derivative along
(1, V, mu, 1/2 Q ⊙ [0, omega]) with mu = g e3 - (T/m) R^T e3 (4.2), T the thrust this law
applies. Writing u_t = T/m:

    e1'      = V_d - V,                 e1'' = V_d' - mu
    alpha_1' = K1 e1' + V_d',           alpha_1'' = K1 e1'' + V_d'',  alpha_1''' = K1 (V_d'' - mu') + V_d'''
    e2'      = alpha_1' - mu  (4.19),   e2'' = alpha_1'' - mu'
    mu'      = -u_t' R^T e3 - u_t R^T S(omega) e3                  ((4.5): (R^T)' = R^T S(omega))
    mu_d'    = Kp e1' + K2 e2' + alpha_1'',   mu_d'' = Kp e1'' + K2 e2'' + alpha_1'''
    q_e'     = 1/2 (q_e0 (omega - omega_d) + S(q_e)(omega + omega_d)),  q_e0' = -1/2 q_e^T (omega - omega_d)   (4.8)
    omega_a' = -K3 q_e' - W' e2 - W e2' + omega_d'                 W' of (4.129)

u_t, u_t' (commanded thrust: (D.3)-(D.4), through attitude.py's guard and tilt limit; given
thrust: u_t' = 0, the throttle's rate is unknown), Q_d and its rates come from
``sitl_ctl.control.attitude.desired_attitude_kernel``. u_t' needs mu_d' and u_t needs mu_d,
so the kernel is evaluated three times with growing jets: no algebraic loop (tau does not
enter mu).

Filtered mode (ControllerOptions.derivatives == "filtered", for flight data): mu_d', mu_d''
and omega_a' are backward differences of the controller's own mu_d and omega_a over the
ticks, each through a first-order low-pass at ``deriv_filter_hz`` (one tick late); the
filters live in the shell's FourStepMemory record and only the sampled ``step`` (dt > 0)
advances them.

The kernel (``four_step_kernel``) follows the layout of sitl_ctl/control/common.py: gains in
a FourStepParams record, theta and the filters in FourStepMemory, the result in
FourStepOutput; ``four_step_law`` is the law alone, for callers that integrate it with the
plant (sitl_ctl/sim/continuous.py).

Bounds (every adaptive estimate is bounded): sigma and nu are the thesis's leakage;
on top, theta is projected into a band: I_hat_min <= I_hat <= I_hat_max, |rho_hat_k| <=
rho_hat_max. In the law the projection zeroes a rate that pushes an estimate out of its
band (the projection operator); the sampled step clips after its Euler step (``project``).

Extensions (off in the thesis presets): ``e2_sat_m_s`` > 0 passes e2 through a smooth
saturation where it enters -W e2 of (4.44), for sampled flight through a saturating mixer;
``gamma_d`` > 0 adds an adaptive estimate d_hat of a constant force per unit mass
(docs/force-disturbance.md): theta = [rho_hat, I_hat, d_hat] (33), mu_d^F = mu_d - d_hat (F.3),
d_hat' = Proj(-gamma_d e2) with |d_hat_i| <= d_max (F.4), (F.6), the derivatives taken along
V' = mu + d_hat.

Where the thesis is silent, the choices are written at the spot ("Choice:").

What the printed law does (tests/test_four_step.py and the gain presets' notes show it):
- With exact derivatives it tracks smooth references from zero error to nanometres in
  continuous time: the feed-forward is complete.
- It is stiff. With the 4.2.1 gains a 3-5 cm initial error puts omega_e at 20-35 rad/s and
  the law (4.67) lifts I_hat to 0.2-2 kg m^2 (30-300 x the true inertia) within
  milliseconds, where it stays: I_hat acts as an adaptive gain, not an inertia estimate.
  RK4 needs ~2e-6 s there. Since u_i ~ -k4 w_ei, I_hat' ~ k4 w_ei^2 / lambda >= 0: I_hat only
  ratchets up with excitation, and only the leakage -nu I_hat brings it down, towards 0, not
  towards the nominal value (e-folding 1/nu: 200 s for 4.2.1, 1 s for 4.2.2's nu = 1).
- The law has no sgn(q_e0): Q and -Q are different attitudes to it. Q is not canonicalised
  here (the plant keeps Q continuous).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping

import numpy as np

from sitl_ctl._jit import jit
from sitl_ctl.control import attitude as att
from sitl_ctl.control import nn
from sitl_ctl.control.common import (Derivatives, Inputs, LazyInternals, ThetaInMemory, YawMode, derivatives_of,
                                     record_dtype, record_of, thrust_arg, unit_q, yaw_mode_of)
from sitl_ctl.control.domain import BAD_RESULT, REASONS, VALID, check_inputs
from sitl_ctl.control.registry import ControllerKind, ControllerOptions, register
from sitl_ctl.frames import R_ib, q_nearest, qerr, qmul
from sitl_ctl.model.params import VehicleParams
from sitl_ctl.params import ParamError, from_mapping, require
from sitl_ctl.records import ControlOutput, ReferenceSample, VehicleState

__all__ = ["FourStepGains", "FourStepController", "build", "four_step_kernel", "four_step_law",
           "four_step_reference", "THETA_SIZE", "FourStepParams", "FourStepMemory", "FourStepOutput"]

THETA_SIZE = nn.N_WEIGHTS + 3  # rho_hat (27) + I_hat (3)
FORCE_THETA_SIZE = THETA_SIZE + 3  # + d_hat (3), the force-disturbance extension

def _vec3(name: str, v) -> None:
    require(len(v) == 3 and all(math.isfinite(x) for x in v), f"{name} needs 3 finite values, got {v}")


@dataclass(frozen=True, slots=True)
class FourStepGains:
    """Design parameters of 4.2 (diagonal matrices as 3-vectors), plus the projection band."""

    Kp: float = 0.5  # (4.10)
    K1: tuple[float, float, float] = (1.0, 1.0, 1.0)  # (4.16)
    K2: tuple[float, float, float] = (7.0, 7.0, 7.0)  # (4.23)
    K3: tuple[float, float, float] = (600.0, 600.0, 600.0)  # (4.44)
    K4: tuple[float, float, float] = (500.0, 500.0, 500.0)  # (4.78)
    sigma: tuple[float, float, float] = (0.5, 0.5, 0.5)  # (4.63)
    gamma: tuple[float, float, float] = (20.0, 20.0, 20.0)  # Gamma_i = gamma_i I9 (4.56)
    lam: tuple[float, float, float] = (1.0, 1.0, 1.0)  # lambda_i (4.56), (4.67)
    nu: tuple[float, float, float] = (0.005, 0.005, 0.005)  # (4.67)
    c: float = 1.0  # (4.81): enters only the bound (4.82), not the law
    activation: str = "triangular"  # nn.Activation: "triangular" (4.2.1) or "tanh" (4.2 text)
    nn_centres: tuple[float, float, float] = nn.THESIS_CENTRES  # rad/s, 3 x 3 grid
    nn_width: float = nn.THESIS_WIDTH  # rad/s
    rho_hat0: float = 0.0  # initial weights (4.2.1: 0)
    # Initial inertia estimate (kg m^2); None -> the vehicle's nominal inertia.
    I_hat0: tuple[float, float, float] | None = None
    # Projection band (Choice: not in the thesis). Wide by default so that 4.4's jump to
    # (2, 2, 2) kg m^2 is reachable; the sampled presets narrow it.
    I_hat_min: tuple[float, float, float] = (1e-4, 1e-4, 1e-4)
    I_hat_max: tuple[float, float, float] = (10.0, 10.0, 10.0)
    rho_hat_max: float = 1e3
    deriv_filter_hz: float = 20.0  # filtered-derivative low-pass (flight data)
    # Extension (not in the thesis; 0 = off = the thesis's (4.44)): e2 enters the -W e2 term
    # of (4.44) through the smooth saturation e2 / sqrt(1 + |e2|^2 / L^2) (m/s), so a large
    # velocity error cannot ask omega_alpha ~ 2 u_t |e2| (see 4step-sampled.toml). Below L it
    # is e2 (the proof's cancellation of q_e^T W e2 holds to O(|e2|^3 / L^2)).
    e2_sat_m_s: float = 0.0
    # Extension (not in the thesis; docs/force-disturbance.md): an adaptive estimate d_hat of
    # a constant force disturbance per unit mass (m/s^2, NED) in (4.2), subtracted from mu_d
    # (4.23), with d_hat' = Proj(-gamma_d e2), |d_hat_i| <= d_max. gamma_d = 0 (the default)
    # is off: the law is exactly the thesis's and theta keeps its 30 entries.
    gamma_d: tuple[float, float, float] = (0.0, 0.0, 0.0)
    d_max: float = 3.0

    @property
    def force(self) -> bool:
        return any(x > 0 for x in self.gamma_d)

    def __post_init__(self) -> None:
        require(math.isfinite(self.Kp) and self.Kp > 0, f"Kp must be > 0, got {self.Kp}")
        for name in ("K1", "K2", "K3", "K4", "gamma", "lam"):
            v = getattr(self, name)
            _vec3(name, v)
            require(all(x > 0 for x in v), f"{name} must be positive, got {v}")
        for name in ("sigma", "nu"):
            v = getattr(self, name)
            _vec3(name, v)
            require(all(x >= 0 for x in v), f"{name} must be >= 0, got {v}")
        require(self.c > 0, f"c must be > 0, got {self.c}")
        try:
            nn.Activation(self.activation)
        except ValueError:
            raise ParamError(f"activation must be one of {[a.value for a in nn.Activation]}, got {self.activation!r}") from None
        _vec3("nn_centres", self.nn_centres)
        require(self.nn_width > 0, f"nn_width must be > 0, got {self.nn_width}")
        _vec3("I_hat_min", self.I_hat_min)
        _vec3("I_hat_max", self.I_hat_max)
        require(all(0 < lo < hi for lo, hi in zip(self.I_hat_min, self.I_hat_max)),
                "need 0 < I_hat_min < I_hat_max on every axis")
        if self.I_hat0 is not None:
            _vec3("I_hat0", self.I_hat0)
            require(all(lo <= x <= hi for x, lo, hi in zip(self.I_hat0, self.I_hat_min, self.I_hat_max)),
                    f"I_hat0 {self.I_hat0} outside the band [I_hat_min, I_hat_max]")
        require(self.rho_hat_max > 0 and abs(self.rho_hat0) <= self.rho_hat_max, "need |rho_hat0| <= rho_hat_max, > 0")
        require(self.deriv_filter_hz > 0, "deriv_filter_hz must be > 0")
        require(math.isfinite(self.e2_sat_m_s) and self.e2_sat_m_s >= 0, "e2_sat_m_s must be >= 0 (0 = off)")
        _vec3("gamma_d", self.gamma_d)
        require(all(x >= 0 for x in self.gamma_d), f"gamma_d must be >= 0 (0 = no force estimate), got {self.gamma_d}")
        require(all(x > 0 for x in self.gamma_d) or not self.force,
                f"gamma_d must be all zero (off) or all positive, got {self.gamma_d}")
        require(math.isfinite(self.d_max) and self.d_max > 0, f"d_max must be > 0, got {self.d_max}")


# The kernel's records (sitl_ctl.control.common describes the layout every controller uses).
FourStepParams = record_dtype([
    ("Kp", "f8"), ("K1", "f8", 3), ("K2", "f8", 3), ("K3", "f8", 3), ("K4", "f8", 3),  # (4.10)-(4.78)
    ("sigma", "f8", 3), ("gamma", "f8", 3), ("lam", "f8", 3), ("nu", "f8", 3),  # (4.63), (4.67)
    ("nn_width", "f8"), ("activation", "i8"), ("ca", "f8", 9), ("cb", "f8", 9),  # the NN (4.55)
    ("I_hat_min", "f8", 3), ("I_hat_max", "f8", 3), ("rho_hat_max", "f8"),  # projection band
    ("e2_sat_m_s", "f8"), ("deriv_filter_hz", "f8"),
    ("mass", "f8"), ("g", "f8"), ("max_tilt_rad", "f8"),
    ("use_yaw", "?"), ("exact", "?"), ("adapt", "?"),
    ("I_ref", "f8", 3),  # the inertia V5 is reported against (the law never sees it)
    # extension: the force estimate (docs/force-disturbance.md); n_theta = 30, or 33 with it
    ("force", "?"), ("gamma_d", "f8", 3), ("d_max", "f8"), ("n_theta", "i8"),
    ("theta0", "f8", FORCE_THETA_SIZE), ("lo", "f8", FORCE_THETA_SIZE), ("hi", "f8", FORCE_THETA_SIZE),
])
FourStepMemory = record_dtype([
    ("theta", "f8", FORCE_THETA_SIZE),  # [rho_hat (27), I_hat (3)] and, with the extension, d_hat (3)
    # "filtered" derivatives: ext = [mu_d', mu_d'', omega_a'] and the previous tick's mu_d, omega_a
    ("ext", "f8", 9), ("primed", "?"), ("prev_mu_d", "f8", 3), ("prev_wa", "f8", 3),
])
FourStepOutput = record_dtype([
    ("thrust_n", "f8"), ("torque_nm", "f8", 3), ("q_d", "f8", 4),  # T, tau (4.78), Q_d
    ("omega_alpha", "f8", 3), ("mu_d", "f8", 3), ("theta_dot", "f8", FORCE_THETA_SIZE),  # (4.44), (4.23)
    ("e1", "f8", 3), ("e2", "f8", 3), ("q_e", "f8", 4), ("omega_e", "f8", 3),
    ("mu_d_dot", "f8", 3), ("mu_d_ddot", "f8", 3), ("omega_alpha_dot", "f8", 3), ("alpha1_dot", "f8", 3),
    ("omega_d", "f8", 3), ("omega_d_dot", "f8", 3), ("f_hat", "f8", 3), ("mu_d_eff", "f8", 3),
    ("u_t", "f8"), ("u_t_dot", "f8"),
    ("V4", "f8"), ("V5", "f8"), ("V", "f8"),  # (4.46), (4.56)
    ("theta", "f8", FORCE_THETA_SIZE), ("rho_hat_norm", "f8", 3),  # the estimates this output used
    ("tilt_limited", "f8"), ("fz_guard", "f8"), ("thrust_floor", "f8"),
    ("invalid_input", "f8"), ("reason", "i8"),  # domain.REASONS[reason]
])


def make_params(gains: FourStepGains, vehicle: VehicleParams, max_tilt_rad: float, use_yaw: bool, exact: bool,
                adapt: bool, theta0: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    P = np.zeros(1, dtype=FourStepParams)
    r = P[0]
    r["Kp"], r["K1"], r["K2"], r["K3"], r["K4"] = gains.Kp, gains.K1, gains.K2, gains.K3, gains.K4
    r["sigma"], r["gamma"], r["lam"], r["nu"] = gains.sigma, gains.gamma, gains.lam, gains.nu
    r["nn_width"], r["activation"] = gains.nn_width, nn.Activation(gains.activation).code
    r["ca"], r["cb"] = nn.grid_centres(gains.nn_centres)
    r["I_hat_min"], r["I_hat_max"], r["rho_hat_max"] = gains.I_hat_min, gains.I_hat_max, gains.rho_hat_max
    r["e2_sat_m_s"], r["deriv_filter_hz"] = gains.e2_sat_m_s, gains.deriv_filter_hz
    r["mass"], r["g"], r["max_tilt_rad"] = vehicle.mass_kg, vehicle.g_m_s2, max_tilt_rad
    r["use_yaw"], r["exact"], r["adapt"] = use_yaw, exact, adapt
    r["I_ref"] = vehicle.inertia
    r["force"], r["gamma_d"], r["d_max"] = gains.force, gains.gamma_d, gains.d_max
    n = FORCE_THETA_SIZE if gains.force else THETA_SIZE
    r["n_theta"] = n
    r["theta0"][:n], r["lo"][:n], r["hi"][:n] = theta0, lo, hi
    return P


# ---------------------------------------------------------------------------------------
# The kernel
# ---------------------------------------------------------------------------------------


@jit
def _mu_of(q, u_t, g):
    """mu = g e3 - u_t R^T e3 (4.2), R^T e3 = third column of R_bi = third row of R_ib."""
    R = R_ib(q)
    mu = np.empty(3)
    mu[0] = -u_t * R[2, 0]
    mu[1] = -u_t * R[2, 1]
    mu[2] = g - u_t * R[2, 2]
    return mu


@jit
def _mu_dot_of(q, w, u_t, u_t_dot):
    """mu' = -u_t' R^T e3 - u_t R^T S(omega) e3 (4.5); S(omega) e3 = (w2, -w1, 0)."""
    # R^T = R_bi, its columns are R_ib's rows; R^T (w2, -w1, 0) = w2 * col0 - w1 * col1
    R = R_ib(q)
    out = np.empty(3)
    for i in range(3):
        out[i] = -u_t_dot * R[2, i] - u_t * (w[1] * R[0, i] - w[0] * R[1, i])
    return out


@jit
def four_step_law(r, x, theta, P, ext):
    """One evaluation of the four-step law (4.9)-(4.78) and the adaptive laws (4.63), (4.67)
    into the output record ``r``; ``x`` the Inputs (finite, unit Q), ``theta`` inside its band.

    ``x.thrust_n`` NaN: thrust commanded (D.2); else T given (pilot). ``P.exact`` False:
    ``ext`` (9,) = [mu_d', mu_d'', omega_a'] from the shell's filters. ``P.I_ref`` is the
    inertia used in the V5 report only (the law never sees it).
    """
    p, v, q, w = x.p, x.v, x.q, x.omega
    p_d, v_d, a_d, j_d, s_d = x.p_d, x.v_d, x.a_d, x.j_d, x.s_d
    yaw, yaw_rate, yaw_acc = x.yaw, x.yaw_rate, x.yaw_acc
    mass, g, use_yaw, max_tilt_rad, exact, adapt = P.mass, P.g, P.use_yaw, P.max_tilt_rad, P.exact, P.adapt
    u_given = math.nan if math.isnan(x.thrust_n) else x.thrust_n / mass
    Kp = P.Kp
    # Step 1-2: (4.9), (4.16), (4.18), (4.23)
    e1 = p_d - p
    e1d = v_d - v
    a1d = np.empty(3)
    e2 = np.empty(3)
    mu_d = np.empty(3)
    for i in range(3):
        k1 = P.K1[i]
        e2[i] = k1 * e1[i] + v_d[i] - v[i]
        a1d[i] = k1 * e1d[i] + a_d[i]
        mu_d[i] = Kp * e1[i] + P.K2[i] * e2[i] + a1d[i]
    # Extension (docs/force-disturbance.md): the force estimate d_hat = theta[30:33] enters
    # mu_d as -d_hat (F.3), and the model the derivatives are taken along is V' = mu + d_hat.
    # Its law d_hat' = -gamma_d e2 (F.4), zeroed where it would leave |d_hat_i| <= d_max (F.6).
    force = P.force
    dh = np.zeros(3)  # d_hat
    dhd = np.zeros(3)  # d_hat' (projected)
    dgain = np.zeros(3)  # d(d_hat')/d(e2), 0 where the projection holds d_hat
    if force:
        for i in range(3):
            dh[i] = theta[THETA_SIZE + i]
            rate = -P.gamma_d[i] * e2[i]
            held = (dh[i] >= P.d_max and rate > 0.0) or (dh[i] <= -P.d_max and rate < 0.0)
            if adapt and not held:
                dhd[i] = rate
                dgain[i] = -P.gamma_d[i]
            mu_d[i] -= dh[i]
    z3 = np.zeros(3)
    commanded = math.isnan(u_given)
    if exact:
        # pass 1: u_t from mu_d (value only)
        da = att.desired_attitude_kernel(mu_d, z3, z3, g, u_given, yaw, yaw_rate, yaw_acc, use_yaw, max_tilt_rad)
        u_t = da.u_t
        mu = _mu_of(q, u_t, g)
        e1dd = a_d - mu
        if force:
            e1dd -= dh  # along V' = mu + d_hat
        a1dd = np.empty(3)
        e2d = np.empty(3)
        mu_d_dot = np.empty(3)
        for i in range(3):
            k1 = P.K1[i]
            a1dd[i] = k1 * e1dd[i] + j_d[i]
            e2d[i] = a1d[i] - mu[i]
            if force:
                e2d[i] -= dh[i]
            mu_d_dot[i] = Kp * e1d[i] + P.K2[i] * e2d[i] + a1dd[i]
            if force:
                mu_d_dot[i] -= dhd[i]
        # pass 2: u_t' from mu_d' (D.4)
        da = att.desired_attitude_kernel(mu_d, mu_d_dot, z3, g, u_given, yaw, yaw_rate, yaw_acc, use_yaw, max_tilt_rad)
        u_t_dot = da.u_t_dot if commanded else 0.0
        mud = _mu_dot_of(q, w, u_t, u_t_dot)
        if force:
            mud += dhd  # V'' = mu' + d_hat'
        mu_d_ddot = np.empty(3)
        for i in range(3):
            k1 = P.K1[i]
            a1ddd = k1 * (j_d[i] - mud[i]) + s_d[i]
            e2dd = a1dd[i] - mud[i]
            mu_d_ddot[i] = Kp * e1dd[i] + P.K2[i] * e2dd + a1ddd
            if force:
                mu_d_ddot[i] -= dgain[i] * e2d[i]  # d_hat'' = -gamma_d e2'

        # pass 3: Q_d, omega_d, omega_d' (App. C, D)
        da = att.desired_attitude_kernel(mu_d, mu_d_dot, mu_d_ddot, g, u_given, yaw, yaw_rate, yaw_acc,
                                         use_yaw, max_tilt_rad)
    else:
        mu_d_dot = ext[0:3].copy()
        mu_d_ddot = ext[3:6].copy()
        da = att.desired_attitude_kernel(mu_d, mu_d_dot, mu_d_ddot, g, u_given, yaw, yaw_rate, yaw_acc,
                                         use_yaw, max_tilt_rad)
        u_t = da.u_t
        u_t_dot = da.u_t_dot if commanded else 0.0
        mu = _mu_of(q, u_t, g)
        e2d = np.empty(3)
        for i in range(3):
            e2d[i] = a1d[i] - mu[i]  # (4.19): e2' = alpha_1' - mu
            if force:
                e2d[i] -= dh[i]
    q_d = da.q_d
    w_d = da.omega_d
    w_d_dot = da.omega_d_dot
    # the error (4.7) and W on the Q in Q_d's hemisphere (frames.q_nearest)
    q = q_nearest(q, q_d)
    # Step 3: (4.7), (A.22), (4.44)
    Qe = qerr(q_d, q)
    W = att.W_matrix(u_t, q, Qe)
    # e2 as it enters -W e2 (extension e2_sat_m_s; identity when 0) and its derivative
    L = P.e2_sat_m_s
    e2w = e2.copy()
    e2w_d = e2d.copy()
    if L > 0.0:
        n2 = e2[0] * e2[0] + e2[1] * e2[1] + e2[2] * e2[2]
        sc = 1.0 / math.sqrt(1.0 + n2 / (L * L))
        ed = e2[0] * e2d[0] + e2[1] * e2d[1] + e2[2] * e2d[2]
        for i in range(3):
            e2w[i] = sc * e2[i]
            e2w_d[i] = sc * e2d[i] - sc * sc * sc / (L * L) * ed * e2[i]
    wa = np.empty(3)
    for i in range(3):
        s = 0.0
        for j in range(3):
            s += W[i, j] * e2w[j]
        wa[i] = -P.K3[i] * Qe[1 + i] - s + w_d[i]
    we = w - wa  # (4.42)
    # omega_a' exactly along the model: (4.8), (4.129)
    if exact:
        dw0, dw1, dw2 = w[0] - w_d[0], w[1] - w_d[1], w[2] - w_d[2]
        sw0, sw1, sw2 = w[0] + w_d[0], w[1] + w_d[1], w[2] + w_d[2]
        qe0, qe1, qe2, qe3 = Qe[0], Qe[1], Qe[2], Qe[3]
        Qed = np.empty(4)
        Qed[0] = -0.5 * (qe1 * dw0 + qe2 * dw1 + qe3 * dw2)
        Qed[1] = 0.5 * (qe0 * dw0 + (qe2 * sw2 - qe3 * sw1))
        Qed[2] = 0.5 * (qe0 * dw1 + (qe3 * sw0 - qe1 * sw2))
        Qed[3] = 0.5 * (qe0 * dw2 + (qe1 * sw1 - qe2 * sw0))
        Qw = np.empty(4)
        Qw[0] = 0.0
        Qw[1], Qw[2], Qw[3] = w[0], w[1], w[2]
        Qdot = 0.5 * qmul(q, Qw)  # (4.3)
        Wd = att.W_dot(u_t, u_t_dot, q, Qdot, Qe, Qed)
        wa_dot = np.empty(3)
        for i in range(3):
            s = 0.0
            for j in range(3):
                s += Wd[i, j] * e2w[j] + W[i, j] * e2w_d[j]
            wa_dot[i] = -P.K3[i] * Qed[1 + i] - s + w_d_dot[i]
    else:
        wa_dot = ext[6:9].copy()
    # Step 4: NN (4.55) and torque (4.78)
    xi = nn.nn_xi(w, P.ca, P.cb, P.nn_width, P.activation)
    rho = theta[0:27]
    f_hat = nn.nn_output(rho, xi)
    tau = np.empty(3)
    uu = np.empty(3)
    for i in range(3):
        Ih = theta[27 + i]
        uu[i] = -P.K4[i] * we[i] - 0.5 * we[i] - Qe[1 + i] + wa_dot[i] - f_hat[i]  # u_i (4.60), (4.77)
        tau[i] = Ih * uu[i]
    # Adaptive laws (4.63), (4.67), with the projection operator at the band's edges
    theta_dot = r.theta_dot
    if adapt:
        rd = nn.weight_rate(rho, xi, we, P.gamma, P.sigma)
        rmax = P.rho_hat_max
        for k in range(27):
            rk = rho[k]
            if (rk >= rmax and rd[k] > 0.0) or (rk <= -rmax and rd[k] < 0.0):
                rd[k] = 0.0
            theta_dot[k] = rd[k]
        for i in range(3):
            Ih = theta[27 + i]
            d = -we[i] * uu[i] / P.lam[i] - P.nu[i] * Ih
            if (Ih >= P.I_hat_max[i] and d > 0.0) or (Ih <= P.I_hat_min[i] and d < 0.0):
                d = 0.0
            theta_dot[27 + i] = d
            if force:
                theta_dot[THETA_SIZE + i] = dhd[i]  # (F.4), (F.6)
    # Lyapunov functions: V4 of (4.46) and V5 of (4.56) with rho = 0 and I = I_ref as the
    # stand-ins for the unknown true values (Choice: the true rho is not known).
    V4 = 0.5 * Kp * (e1[0] * e1[0] + e1[1] * e1[1] + e1[2] * e1[2])
    V4 += 0.5 * (e2[0] * e2[0] + e2[1] * e2[1] + e2[2] * e2[2])
    V4 += Qe[1] * Qe[1] + Qe[2] * Qe[2] + Qe[3] * Qe[3] + (Qe[0] - 1.0) ** 2
    V4 += 0.5 * (we[0] * we[0] + we[1] * we[1] + we[2] * we[2])
    V5 = 0.0
    for i in range(3):
        s = 0.0
        for k in range(9):
            s += rho[9 * i + k] * rho[9 * i + k]
        V5 += 0.5 * P.gamma[i] * s
        dI = P.I_ref[i] - theta[27 + i]
        V5 += 0.5 * P.lam[i] / P.I_ref[i] * dI * dI
    r.thrust_n = mass * u_t
    for i in range(3):
        r.torque_nm[i] = tau[i]
        r.omega_alpha[i] = wa[i]
        r.mu_d[i] = mu_d[i]
        r.e1[i] = e1[i]
        r.e2[i] = e2[i]
        r.omega_e[i] = we[i]
        r.mu_d_dot[i] = mu_d_dot[i]
        r.mu_d_ddot[i] = mu_d_ddot[i]
        r.omega_alpha_dot[i] = wa_dot[i]
        r.alpha1_dot[i] = a1d[i]
        r.omega_d[i] = w_d[i]
        r.omega_d_dot[i] = w_d_dot[i]
        r.f_hat[i] = f_hat[i]
        r.mu_d_eff[i] = da.mu_d_eff[i]
    for i in range(4):
        r.q_d[i] = q_d[i]
        r.q_e[i] = Qe[i]
    r.V4 = V4
    r.V5 = V5
    r.V = V4 + V5
    r.tilt_limited = 1.0 if da.tilt_limited else 0.0
    r.fz_guard = 1.0 if da.fz_guard else 0.0
    r.thrust_floor = 1.0 if da.thrust_floor else 0.0
    r.u_t = u_t
    r.u_t_dot = u_t_dot
    for i in range(P.n_theta):
        r.theta[i] = theta[i]


@jit
def _output_finite(r):
    ok = (math.isfinite(r.thrust_n) and math.isfinite(r.V4) and math.isfinite(r.V5) and math.isfinite(r.u_t)
          and math.isfinite(r.u_t_dot))
    for i in range(3):
        ok = (ok and math.isfinite(r.torque_nm[i]) and math.isfinite(r.omega_alpha[i]) and math.isfinite(r.mu_d[i])
              and math.isfinite(r.e1[i]) and math.isfinite(r.e2[i]) and math.isfinite(r.omega_e[i])
              and math.isfinite(r.mu_d_dot[i]) and math.isfinite(r.mu_d_ddot[i])
              and math.isfinite(r.omega_alpha_dot[i]) and math.isfinite(r.alpha1_dot[i])
              and math.isfinite(r.omega_d[i]) and math.isfinite(r.omega_d_dot[i]) and math.isfinite(r.f_hat[i])
              and math.isfinite(r.mu_d_eff[i]))
    for i in range(4):
        ok = ok and math.isfinite(r.q_d[i]) and math.isfinite(r.q_e[i])
    for i in range(FORCE_THETA_SIZE):
        ok = ok and math.isfinite(r.theta_dot[i])
    return ok


@jit
def _safe_output(r, thrust_n, mass, g, code):
    """Level attitude, zero torque and rates, hover thrust (or the given one when finite)."""
    r.q_d[0] = 1.0
    r.q_e[0] = 1.0
    r.thrust_n = thrust_n if math.isfinite(thrust_n) else mass * g
    r.invalid_input = 1.0
    r.reason = code


@jit
def _clip_theta(theta, P, out):
    """theta into its band [P.lo, P.hi]; a non-finite entry -> theta0 (the projection ``project``)."""
    for i in range(P.n_theta):
        x = theta[i]
        if not math.isfinite(x):
            x = P.theta0[i]
        out[i] = min(max(x, P.lo[i]), P.hi[i])


@jit
def four_step_kernel(t, p, v, q, w, p_d, v_d, a_d, j_d, s_d, yaw, yaw_rate, yaw_acc, thrust_n, theta, P, M, dt):
    """Check, evaluate (4.9)-(4.78) at theta (clipped to its band), and with dt > 0 advance M:
    theta by Euler (ZOH) and projection, the "filtered" derivatives. Returns a FourStepOutput (1,)."""
    o = np.zeros(1, dtype=FourStepOutput)
    r = record_of(o)
    P0, M0 = record_of(P), record_of(M)
    code = check_inputs(t, p, v, q, w, p_d, v_d, a_d, j_d, s_d, yaw, yaw_rate, yaw_acc, thrust_n, theta, P0.n_theta)
    if code == VALID:
        Q = unit_q(q)
        th = np.empty(P0.n_theta)
        for i in range(P0.n_theta):
            th[i] = min(max(theta[i], P0.lo[i]), P0.hi[i])
        x = Inputs(t, p, v, Q, w, p_d, v_d, a_d, j_d, s_d, yaw, yaw_rate, yaw_acc, thrust_n)
        four_step_law(r, x, th, P0, M0.ext)
        if not _output_finite(r):  # cannot happen inside the domain; never emit NaN
            code = BAD_RESULT
    if code != VALID:
        o = np.zeros(1, dtype=FourStepOutput)  # nothing of a failed evaluation leaks out
        r = record_of(o)
        _safe_output(r, thrust_n, P0.mass, P0.g, code)
        return o
    if not math.isnan(thrust_n):
        r.thrust_n = thrust_n  # the given thrust is what is applied
    for i in range(3):
        s = 0.0
        for k in range(9):
            s += r.theta[9 * i + k] * r.theta[9 * i + k]
        r.rho_hat_norm[i] = math.sqrt(s)
    if dt > 0.0:
        th = np.empty(P0.n_theta)
        for i in range(P0.n_theta):
            th[i] = theta[i] + dt * r.theta_dot[i]  # Euler with ZOH, then projection
        _clip_theta(th, P0, M0.theta)
        if not P0.exact:
            _advance_filters(M0, r.mu_d, r.omega_alpha, dt, P0.deriv_filter_hz)
    return o


@jit
def _advance_filters(M, mu_d, wa, dt, f_hz):
    """Filtered backward differences of mu_d, mu_d' and omega_a (first-order low-pass at f_hz)."""
    a = dt / (dt + 1.0 / (2.0 * math.pi * f_hz))
    if M.primed:
        for i in range(3):
            d1_old = M.ext[i]
            M.ext[i] += a * ((mu_d[i] - M.prev_mu_d[i]) / dt - M.ext[i])
            M.ext[3 + i] += a * ((M.ext[i] - d1_old) / dt - M.ext[3 + i])
            M.ext[6 + i] += a * ((wa[i] - M.prev_wa[i]) / dt - M.ext[6 + i])
    M.primed = True
    for i in range(3):
        M.prev_mu_d[i] = mu_d[i]
        M.prev_wa[i] = wa[i]


# ---------------------------------------------------------------------------------------
# Readable reference (numpy, thesis forms as printed) for the equivalence test
# ---------------------------------------------------------------------------------------


def _dM_dmu(mu_d, g, h=1e-20):
    """dM/dmu_dk (App. E), k = 1..3, by complex step on attitude.M_matrix (exact to rounding)."""
    out = []
    for k in range(3):
        z = np.array(mu_d, dtype=complex)
        z[k] += 1j * h
        out.append(att.M_matrix(z, g).imag / h)
    return out


def four_step_reference(state: VehicleState, ref: ReferenceSample, theta: np.ndarray, gains: FourStepGains,
                        mass: float, g: float, true_force=None) -> dict:
    """The four-step law written out with the thesis's printed forms: Q_d by (C.5), omega_d =
    M(mu_d) mu_d' (D.14), omega_d' = (dM/dmu_d mu_d') mu_d' + M mu_d'', u_t' by (D.4).
    Thrust commanded, q_d3 = 0, no limits (the regime where the fast path must equal it).

    With the force estimate (theta[30:33] = d_hat, unprojected): mu_d of (F.3), d_hat' of
    (F.4), derivatives along V' = mu + d_hat (the law as implemented); ``true_force`` (F / m)
    takes them along the true flow V' = mu + F / m instead (the proof's; an oracle)."""
    P, V, Q, w = state.p_ned_m, state.v_ned_m_s, state.q, state.omega_rad_s
    Kp = gains.Kp
    K1, K2, K3, K4 = (np.array(x) for x in (gains.K1, gains.K2, gains.K3, gains.K4))
    e3 = np.array([0.0, 0.0, 1.0])
    e1 = ref.p - P  # (4.9)
    e1d = ref.v - V
    alpha1 = K1 * e1 + ref.v  # (4.16)
    e2 = alpha1 - V  # (4.18)
    a1d = K1 * e1d + ref.a
    mu_d = Kp * e1 + K2 * e2 + a1d  # (4.23)
    d_hat = np.asarray(theta[THETA_SIZE:FORCE_THETA_SIZE], float) if gains.force else np.zeros(3)
    d_hat_dot = -np.array(gains.gamma_d) * e2 if gains.force else np.zeros(3)  # (F.4)
    mu_d = mu_d - d_hat  # (F.3)
    oracle = true_force is not None
    flow = np.asarray(true_force, float) if oracle else d_hat  # V' = mu + flow
    u_t = np.linalg.norm(mu_d - g * e3)  # (D.3)
    R_T = np.array([[1 - 2 * (Q[2] ** 2 + Q[3] ** 2), 2 * (Q[1] * Q[2] - Q[0] * Q[3]), 2 * (Q[0] * Q[2] + Q[1] * Q[3])],
                    [2 * (Q[1] * Q[2] + Q[0] * Q[3]), 1 - 2 * (Q[1] ** 2 + Q[3] ** 2), 2 * (Q[2] * Q[3] - Q[0] * Q[1])],
                    [2 * (Q[1] * Q[3] - Q[0] * Q[2]), 2 * (Q[2] * Q[3] + Q[0] * Q[1]), 1 - 2 * (Q[1] ** 2 + Q[2] ** 2)]])
    mu = g * e3 - u_t * R_T @ e3  # (4.2)
    e1dd = ref.a - mu - flow
    a1dd = K1 * e1dd + ref.j
    e2d = a1d - mu - flow  # (4.19)
    mu_d_dot = Kp * e1d + K2 * e2d + a1dd - d_hat_dot
    u_t_dot = (mu_d - g * e3) @ mu_d_dot / u_t  # (D.4)
    S = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])  # (4.6)
    mu_dot = -u_t_dot * R_T @ e3 - u_t * R_T @ S @ e3  # (4.5)
    v_ddot = mu_dot + (0.0 if oracle else d_hat_dot)  # V''; the true d is constant
    a1ddd = K1 * (ref.j - v_ddot) + ref.s
    e2dd = a1dd - v_ddot
    d_hat_ddot = -np.array(gains.gamma_d) * e2d if gains.force else np.zeros(3)
    mu_d_ddot = Kp * e1dd + K2 * e2dd + a1ddd - d_hat_ddot
    q_d = att.q_d_thesis(mu_d, g)  # (C.5)
    M = att.M_matrix(mu_d, g)  # (D.14)
    w_d = M @ mu_d_dot
    dM = _dM_dmu(mu_d, g)
    Mdot = sum(dM[k] * mu_d_dot[k] for k in range(3))
    w_d_dot = Mdot @ mu_d_dot + M @ mu_d_ddot
    qd_inv = np.array([q_d[0], -q_d[1], -q_d[2], -q_d[3]])
    Qe = np.asarray(qmul(qd_inv, Q))  # (4.7)
    qe0, qe = Qe[0], Qe[1:]
    W = att.W_matrix(u_t, Q, Qe)  # (A.22)
    e2w, e2w_d = e2, e2d
    if gains.e2_sat_m_s > 0:  # extension: smooth saturation of e2 in -W e2
        L = gains.e2_sat_m_s
        sc = 1.0 / np.sqrt(1.0 + e2 @ e2 / L**2)
        e2w = sc * e2
        e2w_d = sc * e2d - sc**3 / L**2 * (e2 @ e2d) * e2
    wa = -K3 * qe - W @ e2w + w_d  # (4.44)
    we = w - wa  # (4.42)
    Sqe = np.array([[0, -qe[2], qe[1]], [qe[2], 0, -qe[0]], [-qe[1], qe[0], 0]])
    qe_dot = 0.5 * (qe0 * (w - w_d) + Sqe @ (w + w_d))  # (4.8)
    qe0_dot = -0.5 * qe @ (w - w_d)
    Qdot = 0.5 * np.asarray(qmul(Q, np.r_[0.0, w]))  # (4.3)
    Wd = att.W_dot(u_t, u_t_dot, Q, Qdot, Qe, np.r_[qe0_dot, qe_dot])  # (4.129)
    wa_dot = -K3 * qe_dot - Wd @ e2w - W @ e2w_d + w_d_dot
    ca, cb = nn.grid_centres(gains.nn_centres)
    act = nn.Activation(gains.activation)
    xi = np.array([nn.activations_reference(w[1], w[2], gains.nn_centres, gains.nn_width, act),
                   nn.activations_reference(w[0], w[2], gains.nn_centres, gains.nn_width, act),
                   nn.activations_reference(w[0], w[1], gains.nn_centres, gains.nn_width, act)])
    rho = theta[:27].reshape(3, 9)
    I_hat = theta[27:30]
    f_hat = np.sum(rho * xi, axis=1)  # (4.55)
    u = -K4 * we - 0.5 * we - qe + wa_dot - f_hat  # (4.77)
    tau = I_hat * u  # (4.78)
    rho_dot = we[:, None] * xi / np.array(gains.gamma)[:, None] - np.array(gains.sigma)[:, None] * rho  # (4.63)
    I_dot = -we * u / np.array(gains.lam) - np.array(gains.nu) * I_hat  # (4.67)
    theta_dot = np.r_[rho_dot.ravel(), I_dot, d_hat_dot] if gains.force else np.r_[rho_dot.ravel(), I_dot]
    return dict(e1=e1, e2=e2, mu_d=mu_d, mu_d_dot=mu_d_dot, mu_d_ddot=mu_d_ddot, q_d=q_d, omega_d=w_d,
                omega_d_dot=w_d_dot, q_e=Qe, omega_alpha=wa, omega_e=we, omega_alpha_dot=wa_dot, tau=tau,
                thrust=mass * u_t, theta_dot=theta_dot)


# ---------------------------------------------------------------------------------------
# Shell
# ---------------------------------------------------------------------------------------


class FourStepController(ThetaInMemory):
    """The four-step controller behind the Controller protocol."""

    name = "four-step"

    def __init__(self, vehicle: VehicleParams, gains: FourStepGains, options: ControllerOptions = ControllerOptions()):
        require(0.0 < options.max_tilt_deg < 89.0, f"max_tilt_deg must be in (0, 89), got {options.max_tilt_deg}")
        self.yaw_mode = yaw_mode_of(options)
        self.derivatives = derivatives_of(options)
        self.vehicle, self.gains, self.options = vehicle, gains, options
        self._I0 = np.array(gains.I_hat0 if gains.I_hat0 is not None else vehicle.inertia_kg_m2, dtype=float)
        require(bool(np.all(self._I0 >= np.array(gains.I_hat_min)) and np.all(self._I0 <= np.array(gains.I_hat_max))),
                f"initial inertia estimate {self._I0} outside [I_hat_min, I_hat_max]")
        self._lo = np.r_[np.full(27, -gains.rho_hat_max), gains.I_hat_min]
        self._hi = np.r_[np.full(27, gains.rho_hat_max), gains.I_hat_max]
        if gains.force:  # theta = [rho_hat, I_hat, d_hat], d_hat inside |d_hat_i| <= d_max
            self._lo = np.r_[self._lo, np.full(3, -gains.d_max)]
            self._hi = np.r_[self._hi, np.full(3, gains.d_max)]
        self.n_theta = self._lo.size
        self._max_tilt = math.radians(options.max_tilt_deg)
        self._P = make_params(gains, vehicle, self._max_tilt, self.yaw_mode is YawMode.SETPOINT,
                              self.derivatives is Derivatives.EXACT, bool(options.adapt), self.initial_theta(),
                              self._lo, self._hi)
        self.last_invalid_reason = ""
        self.reset()

    def initial_theta(self) -> np.ndarray:
        th = np.r_[np.full(27, self.gains.rho_hat0), self._I0]
        return np.r_[th, np.zeros(3)] if self.gains.force else th  # d_hat from 0

    def reset(self, state: VehicleState | None = None, ref: ReferenceSample | None = None) -> None:
        self._new_memory(FourStepMemory, self.initial_theta())

    def project(self, theta: np.ndarray) -> np.ndarray:
        out = np.empty(self.n_theta)
        _clip_theta(np.asarray(theta, dtype=float), self._P[0], out)
        return out

    def evaluate(self, t_s, state: VehicleState, ref: ReferenceSample, theta, thrust_n=None) -> np.ndarray:
        """The kernel's FourStepOutput record (1,) at theta; changes nothing."""
        return four_step_kernel(float(t_s), state.p_ned_m, state.v_ned_m_s, state.q, state.omega_rad_s,
                                ref.p, ref.v, ref.a, ref.j, ref.s, float(ref.yaw_rad), float(ref.yaw_rate_rad_s),
                                float(ref.yaw_acc_rad_s2), thrust_arg(thrust_n), np.asarray(theta, dtype=float),
                                self._P, self._M, 0.0)

    def law(self, t_s, state, ref, theta, thrust_n=None):
        o = self.evaluate(t_s, state, ref, theta, thrust_n)
        return self._output(t_s, o), o["theta_dot"][0][:self.n_theta]

    def step(self, t_s, state, ref, dt_s, thrust_n=None):
        if not (dt_s > 0 and math.isfinite(dt_s)):
            raise ParamError(f"dt_s must be > 0, got {dt_s}")
        o = four_step_kernel(t_s, state.p_ned_m, state.v_ned_m_s, state.q, state.omega_rad_s,
                             ref.p, ref.v, ref.a, ref.j, ref.s, ref.yaw_rad, ref.yaw_rate_rad_s, ref.yaw_acc_rad_s2,
                             thrust_arg(thrust_n), self._theta, self._P, self._M, dt_s)
        return self._output(t_s, o)  # invalid input: theta and the filters were left as they were

    def _output(self, t_s, o) -> ControlOutput:
        r = o.reshape(())  # 0-d: r[name] is the field itself, a view
        if r["invalid_input"]:
            self.last_invalid_reason = REASONS[int(r["reason"])]
            return ControlOutput(float(t_s) if math.isfinite(t_s) else 0.0, float(r["thrust_n"]),
                                 r["torque_nm"], r["q_d"], r["omega_alpha"], r["mu_d"],
                                 {"invalid_input": 1.0})
        return ControlOutput(t_s, float(r["thrust_n"]), r["torque_nm"], r["q_d"], r["omega_alpha"],
                             r["mu_d"], LazyInternals(lambda: self._internals(r)))

    def _internals(self, r: np.ndarray) -> dict:
        """What ``ControlOutput.internals`` holds for the (valid) step whose record is ``r``."""
        th = r["theta"]
        internals = {
            "e1": r["e1"], "e2": r["e2"], "q_e": r["q_e"], "omega_e": r["omega_e"],
            "omega_alpha": r["omega_alpha"], "omega_alpha_dot": r["omega_alpha_dot"],
            "omega_d": r["omega_d"], "omega_d_dot": r["omega_d_dot"], "alpha1_dot": r["alpha1_dot"],
            "mu_d_dot": r["mu_d_dot"], "mu_d_ddot": r["mu_d_ddot"], "mu_d_eff": r["mu_d_eff"],
            "f_hat": r["f_hat"], "I_hat": th[27:30], "rho_hat_norm": r["rho_hat_norm"],
            "V4": float(r["V4"]), "V5": float(r["V5"]), "V": float(r["V"]),
            "tilt_limited": float(r["tilt_limited"]), "fz_guard": float(r["fz_guard"]),
            "thrust_floor": float(r["thrust_floor"]), "invalid_input": 0.0,
        }
        if self.gains.force:
            internals["d_hat"] = th[THETA_SIZE:FORCE_THETA_SIZE]
        return internals


def build(vehicle: VehicleParams, gains: Mapping, options: ControllerOptions = ControllerOptions()) -> FourStepController:
    return FourStepController(vehicle, from_mapping(FourStepGains, gains, "four-step gains"), options)


register(ControllerKind.FOUR_STEP, "sitl_ctl.control.four_step:build", "4step-sampled")
