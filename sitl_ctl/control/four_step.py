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
ticks, each through a first-order low-pass at ``deriv_filter_hz`` (one tick late); the shell
keeps the filters and ``step`` advances them.

Bounds (every adaptive estimate is bounded): sigma and nu are the thesis's leakage;
on top, theta is projected into a band: I_hat_min <= I_hat <= I_hat_max, |rho_hat_k| <=
rho_hat_max. In ``law`` the projection zeroes a rate that pushes an estimate out of its
band (the projection operator); ``project`` clips.

Extension (off in the thesis presets): ``e2_sat_m_s`` > 0 passes e2 through a smooth
saturation where it enters -W e2 of (4.44), for sampled flight through a saturating mixer.

Where the thesis is silent, the choices are written at the spot ("Choice:").

What the printed law does (measured; tests/test_four_step.py and the gain presets' notes):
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
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

from sitl_ctl._jit import jit
from sitl_ctl.control.domain import out_of_domain
from sitl_ctl.control import attitude as att
from sitl_ctl.control import nn
from sitl_ctl.control.registry import ControllerKind, ControllerOptions, register
from sitl_ctl.control.reference import _step_kernel
from sitl_ctl.frames import R_ib, qerr, qmul
from sitl_ctl.model.dynamics import derivative as _plant_derivative
from sitl_ctl.model.params import VehicleParams
from sitl_ctl.params import ParamError, from_mapping, require
from sitl_ctl.records import ControlOutput, ReferenceSample, VehicleState

__all__ = ["FourStepGains", "FourStepController", "build", "four_step_kernel", "four_step_reference",
           "THETA_SIZE", "FS_SIZE"]

THETA_SIZE = nn.N_WEIGHTS + 3  # rho_hat (27) + I_hat (3)
_IH = nn.N_WEIGHTS  # index of I_hat in theta

# Output layout of four_step_kernel
FS_T, FS_TAU, FS_QD, FS_WA, FS_MUD = 0, 1, 4, 8, 11
FS_E1, FS_E2, FS_QE, FS_WE = 14, 17, 20, 24
FS_MUD_DOT, FS_MUD_DDOT, FS_WA_DOT, FS_A1_DOT = 27, 30, 33, 36
FS_WD, FS_WD_DOT = 39, 42
FS_V4, FS_V5 = 45, 46
FS_TILT, FS_GUARD, FS_FLOOR = 47, 48, 49
FS_FHAT, FS_MU_EFF, FS_UT, FS_UT_DOT = 50, 53, 56, 57
FS_SIZE = 58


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

    def packed(self) -> np.ndarray:
        """G: the float vector the kernel reads (layout in four_step_kernel)."""
        return np.array([self.Kp, *self.K1, *self.K2, *self.K3, *self.K4, *self.sigma, *self.gamma,
                         *self.lam, *self.nu, self.nn_width, nn.Activation(self.activation).code,
                         *self.I_hat_min, *self.I_hat_max, self.rho_hat_max, self.e2_sat_m_s], dtype=float)


# G layout
_G_KP, _G_K1, _G_K2, _G_K3, _G_K4 = 0, 1, 4, 7, 10
_G_SIG, _G_GAM, _G_LAM, _G_NU = 13, 16, 19, 22
_G_W, _G_ACT, _G_IMIN, _G_IMAX, _G_RMAX, _G_E2SAT = 25, 26, 27, 30, 33, 34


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
def four_step_kernel(p, v, q, w, p_d, v_d, a_d, j_d, s_d, yaw, yaw_rate, yaw_acc, theta, G, ca, cb,
                     mass, g, u_given, use_yaw, max_tilt_rad, exact, ext, adapt, I_ref):
    """One evaluation of the four-step law (4.9)-(4.78) and the adaptive laws (4.63), (4.67).

    ``u_given`` NaN: thrust commanded (D.2); else u_t = T/m given (pilot). ``exact`` False:
    ``ext`` (9,) = [mu_d', mu_d'', omega_a'] from the shell's filters. ``I_ref`` (3,) is the
    inertia used in the V5 report only (the law never sees it). Returns (out (FS_SIZE,),
    theta_dot (30,)). Inputs are assumed finite (the shell checks).
    """
    out = np.zeros(FS_SIZE)
    Kp = G[_G_KP]
    # Step 1-2: (4.9), (4.16), (4.18), (4.23)
    e1 = p_d - p
    e1d = v_d - v
    a1d = np.empty(3)
    e2 = np.empty(3)
    mu_d = np.empty(3)
    for i in range(3):
        k1 = G[_G_K1 + i]
        e2[i] = k1 * e1[i] + v_d[i] - v[i]
        a1d[i] = k1 * e1d[i] + a_d[i]
        mu_d[i] = Kp * e1[i] + G[_G_K2 + i] * e2[i] + a1d[i]
    z3 = np.zeros(3)
    commanded = math.isnan(u_given)
    if exact:
        # pass 1: u_t from mu_d (value only)
        da = att.desired_attitude_kernel(mu_d, z3, z3, g, u_given, yaw, yaw_rate, yaw_acc, use_yaw, max_tilt_rad)
        u_t = da[att.DA_UT]
        mu = _mu_of(q, u_t, g)
        e1dd = a_d - mu
        a1dd = np.empty(3)
        e2d = np.empty(3)
        mu_d_dot = np.empty(3)
        for i in range(3):
            k1 = G[_G_K1 + i]
            a1dd[i] = k1 * e1dd[i] + j_d[i]
            e2d[i] = a1d[i] - mu[i]
            mu_d_dot[i] = Kp * e1d[i] + G[_G_K2 + i] * e2d[i] + a1dd[i]
        # pass 2: u_t' from mu_d' (D.4)
        da = att.desired_attitude_kernel(mu_d, mu_d_dot, z3, g, u_given, yaw, yaw_rate, yaw_acc, use_yaw, max_tilt_rad)
        u_t_dot = da[att.DA_UT_DOT] if commanded else 0.0
        mud = _mu_dot_of(q, w, u_t, u_t_dot)
        mu_d_ddot = np.empty(3)
        for i in range(3):
            k1 = G[_G_K1 + i]
            a1ddd = k1 * (j_d[i] - mud[i]) + s_d[i]
            e2dd = a1dd[i] - mud[i]
            mu_d_ddot[i] = Kp * e1dd[i] + G[_G_K2 + i] * e2dd + a1ddd
        # pass 3: Q_d, omega_d, omega_d' (App. C, D)
        da = att.desired_attitude_kernel(mu_d, mu_d_dot, mu_d_ddot, g, u_given, yaw, yaw_rate, yaw_acc,
                                         use_yaw, max_tilt_rad)
    else:
        mu_d_dot = ext[0:3].copy()
        mu_d_ddot = ext[3:6].copy()
        da = att.desired_attitude_kernel(mu_d, mu_d_dot, mu_d_ddot, g, u_given, yaw, yaw_rate, yaw_acc,
                                         use_yaw, max_tilt_rad)
        u_t = da[att.DA_UT]
        u_t_dot = da[att.DA_UT_DOT] if commanded else 0.0
        mu = _mu_of(q, u_t, g)
        e2d = np.empty(3)
        for i in range(3):
            e2d[i] = a1d[i] - mu[i]  # (4.19): e2' = alpha_1' - mu
    q_d = da[att.DA_QD:att.DA_QD + 4].copy()
    w_d = da[att.DA_OMEGA_D:att.DA_OMEGA_D + 3].copy()
    w_d_dot = da[att.DA_OMEGA_D_DOT:att.DA_OMEGA_D_DOT + 3].copy()
    # Step 3: (4.7), (A.22), (4.44)
    Qe = qerr(q_d, q)
    W = att.W_matrix(u_t, q, Qe)
    # e2 as it enters -W e2 (extension e2_sat_m_s; identity when 0) and its derivative
    L = G[_G_E2SAT]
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
        wa[i] = -G[_G_K3 + i] * Qe[1 + i] - s + w_d[i]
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
            wa_dot[i] = -G[_G_K3 + i] * Qed[1 + i] - s + w_d_dot[i]
    else:
        wa_dot = ext[6:9].copy()
    # Step 4: NN (4.55) and torque (4.78)
    xi = nn.nn_xi(w, ca, cb, G[_G_W], int(G[_G_ACT]))
    rho = theta[0:27]
    f_hat = nn.nn_output(rho, xi)
    tau = np.empty(3)
    uu = np.empty(3)
    for i in range(3):
        Ih = theta[27 + i]
        uu[i] = -G[_G_K4 + i] * we[i] - 0.5 * we[i] - Qe[1 + i] + wa_dot[i] - f_hat[i]  # u_i (4.60), (4.77)
        tau[i] = Ih * uu[i]
    # Adaptive laws (4.63), (4.67), with the projection operator at the band's edges
    theta_dot = np.zeros(30)
    if adapt:
        rd = nn.weight_rate(rho, xi, we, G[_G_GAM:_G_GAM + 3], G[_G_SIG:_G_SIG + 3])
        rmax = G[_G_RMAX]
        for k in range(27):
            r = rho[k]
            if (r >= rmax and rd[k] > 0.0) or (r <= -rmax and rd[k] < 0.0):
                rd[k] = 0.0
            theta_dot[k] = rd[k]
        for i in range(3):
            Ih = theta[27 + i]
            d = -we[i] * uu[i] / G[_G_LAM + i] - G[_G_NU + i] * Ih
            if (Ih >= G[_G_IMAX + i] and d > 0.0) or (Ih <= G[_G_IMIN + i] and d < 0.0):
                d = 0.0
            theta_dot[27 + i] = d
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
        V5 += 0.5 * G[_G_GAM + i] * s
        dI = I_ref[i] - theta[27 + i]
        V5 += 0.5 * G[_G_LAM + i] / I_ref[i] * dI * dI
    out[FS_T] = mass * u_t
    out[FS_TAU:FS_TAU + 3] = tau
    out[FS_QD:FS_QD + 4] = q_d
    out[FS_WA:FS_WA + 3] = wa
    out[FS_MUD:FS_MUD + 3] = mu_d
    out[FS_E1:FS_E1 + 3] = e1
    out[FS_E2:FS_E2 + 3] = e2
    out[FS_QE:FS_QE + 4] = Qe
    out[FS_WE:FS_WE + 3] = we
    out[FS_MUD_DOT:FS_MUD_DOT + 3] = mu_d_dot
    out[FS_MUD_DDOT:FS_MUD_DDOT + 3] = mu_d_ddot
    out[FS_WA_DOT:FS_WA_DOT + 3] = wa_dot
    out[FS_A1_DOT:FS_A1_DOT + 3] = a1d
    out[FS_WD:FS_WD + 3] = w_d
    out[FS_WD_DOT:FS_WD_DOT + 3] = w_d_dot
    out[FS_V4] = V4
    out[FS_V5] = V5
    out[FS_TILT] = da[att.DA_TILT_LIMITED]
    out[FS_GUARD] = da[att.DA_FZ_GUARD]
    out[FS_FLOOR] = da[att.DA_THRUST_FLOOR]
    out[FS_FHAT:FS_FHAT + 3] = f_hat
    out[FS_MU_EFF:FS_MU_EFF + 3] = da[att.DA_MU_EFF:att.DA_MU_EFF + 3]
    out[FS_UT] = u_t
    out[FS_UT_DOT] = u_t_dot
    return out, theta_dot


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
                        mass: float, g: float) -> dict:
    """The four-step law written out with the thesis's printed forms: Q_d by (C.5), omega_d =
    M(mu_d) mu_d' (D.14), omega_d' = (dM/dmu_d mu_d') mu_d' + M mu_d'', u_t' by (D.4).
    Thrust commanded, q_d3 = 0, no limits (the regime where the fast path must equal it)."""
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
    u_t = np.linalg.norm(mu_d - g * e3)  # (D.3)
    R_T = np.array([[1 - 2 * (Q[2] ** 2 + Q[3] ** 2), 2 * (Q[1] * Q[2] - Q[0] * Q[3]), 2 * (Q[0] * Q[2] + Q[1] * Q[3])],
                    [2 * (Q[1] * Q[2] + Q[0] * Q[3]), 1 - 2 * (Q[1] ** 2 + Q[3] ** 2), 2 * (Q[2] * Q[3] - Q[0] * Q[1])],
                    [2 * (Q[1] * Q[3] - Q[0] * Q[2]), 2 * (Q[2] * Q[3] + Q[0] * Q[1]), 1 - 2 * (Q[1] ** 2 + Q[2] ** 2)]])
    mu = g * e3 - u_t * R_T @ e3  # (4.2)
    e1dd = ref.a - mu
    a1dd = K1 * e1dd + ref.j
    e2d = a1d - mu  # (4.19)
    mu_d_dot = Kp * e1d + K2 * e2d + a1dd
    u_t_dot = (mu_d - g * e3) @ mu_d_dot / u_t  # (D.4)
    S = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])  # (4.6)
    mu_dot = -u_t_dot * R_T @ e3 - u_t * R_T @ S @ e3  # (4.5)
    a1ddd = K1 * (ref.j - mu_dot) + ref.s
    e2dd = a1dd - mu_dot
    mu_d_ddot = Kp * e1dd + K2 * e2dd + a1ddd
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
    return dict(e1=e1, e2=e2, mu_d=mu_d, mu_d_dot=mu_d_dot, mu_d_ddot=mu_d_ddot, q_d=q_d, omega_d=w_d,
                omega_d_dot=w_d_dot, q_e=Qe, omega_alpha=wa, omega_e=we, omega_alpha_dot=wa_dot, tau=tau,
                thrust=mass * u_t, theta_dot=np.r_[rho_dot.ravel(), I_dot])


# ---------------------------------------------------------------------------------------
# Shell
# ---------------------------------------------------------------------------------------


def _finite_inputs(state: VehicleState, ref: ReferenceSample, theta: np.ndarray, thrust_n) -> str | None:
    for name, a in (("P", state.p_ned_m), ("V", state.v_ned_m_s), ("Q", state.q), ("omega", state.omega_rad_s),
                    ("P_d", ref.p), ("V_d", ref.v), ("V_d'", ref.a), ("V_d''", ref.j), ("V_d'''", ref.s),
                    ("theta", theta)):
        want = (4,) if name == "Q" else (THETA_SIZE,) if name == "theta" else (3,)
        if a.shape != want:
            return f"{name} has shape {a.shape}, expected {want}"
        if not np.all(np.isfinite(a)):
            return f"{name} not finite"
    for name, x in (("yaw", ref.yaw_rad), ("yaw rate", ref.yaw_rate_rad_s), ("yaw acc", ref.yaw_acc_rad_s2),
                    ("t", state.t_s)):
        if not math.isfinite(x):
            return f"{name} not finite"
    n = float(np.linalg.norm(state.q)) if np.max(np.abs(state.q)) < 2.0 else math.inf
    if not 0.5 < n < 1.5:
        return f"|Q| = {n:.3g} is not a unit quaternion"
    if thrust_n is not None and not math.isfinite(thrust_n):
        return "given thrust not finite"
    return None


# Choice: beyond these magnitudes the inputs are garbage, not a flight state; the law would
# still be finite but its torques meaningless. The shell flags them like non-finite input.



class FourStepController:
    """The four-step controller behind the Controller protocol."""

    name = "four-step"

    def __init__(self, vehicle: VehicleParams, gains: FourStepGains, options: ControllerOptions = ControllerOptions()):
        require(0.0 < options.max_tilt_deg < 89.0, f"max_tilt_deg must be in (0, 89), got {options.max_tilt_deg}")
        self.vehicle, self.gains, self.options = vehicle, gains, options
        self._G = gains.packed()
        self._ca, self._cb = nn.grid_centres(gains.nn_centres)
        self._I0 = np.array(gains.I_hat0 if gains.I_hat0 is not None else vehicle.inertia_kg_m2, dtype=float)
        require(bool(np.all(self._I0 >= np.array(gains.I_hat_min)) and np.all(self._I0 <= np.array(gains.I_hat_max))),
                f"initial inertia estimate {self._I0} outside [I_hat_min, I_hat_max]")
        self._I_ref = vehicle.inertia.copy()
        self._lo = np.r_[np.full(27, -gains.rho_hat_max), gains.I_hat_min]
        self._hi = np.r_[np.full(27, gains.rho_hat_max), gains.I_hat_max]
        self._max_tilt = math.radians(options.max_tilt_deg)
        self._exact = options.derivatives == "exact"
        self.theta = self.initial_theta()
        self._filt = _DerivFilters()
        self.last_invalid_reason = ""

    def initial_theta(self) -> np.ndarray:
        return np.r_[np.full(27, self.gains.rho_hat0), self._I0]

    def reset(self, state: VehicleState, ref: ReferenceSample) -> None:
        self.theta = self.initial_theta()
        self._filt = _DerivFilters()

    def project(self, theta: np.ndarray) -> np.ndarray:
        th = np.asarray(theta, dtype=float)
        bad = ~np.isfinite(th)
        th = np.clip(np.where(bad, self.initial_theta(), th), self._lo, self._hi)
        return th

    def _safe(self, t_s, thrust_n, reason):
        """Non-finite or absurd input: level attitude, zero torque, hover (or the given)
        thrust, ``internals['invalid_input'] = 1``; ``last_invalid_reason`` says why. The
        runtime decides what to do (e.g. hand back to the autopilot)."""
        self.last_invalid_reason = reason
        v = self.vehicle
        T = v.weight_n if thrust_n is None or not math.isfinite(thrust_n) else float(thrust_n)
        return ControlOutput(t_s if math.isfinite(t_s) else 0.0, T, np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]),
                             np.zeros(3), np.zeros(3), {"invalid_input": 1.0})

    def _evaluate(self, t_s, state, ref, theta, thrust_n, ext):
        reason = _finite_inputs(state, ref, np.asarray(theta, dtype=float), thrust_n)
        if reason is None:
            reason = out_of_domain(state, ref)
        if reason is not None:
            return None, self._safe(t_s, thrust_n, reason), np.zeros(THETA_SIZE)
        v = self.vehicle
        q = state.q / np.linalg.norm(state.q)
        th = np.clip(np.asarray(theta, dtype=float), self._lo, self._hi)
        use_yaw = self.options.yaw_mode == "setpoint"
        u_given = math.nan if thrust_n is None else float(thrust_n) / v.mass_kg
        out, theta_dot = four_step_kernel(
            state.p_ned_m, state.v_ned_m_s, q, state.omega_rad_s, ref.p, ref.v, ref.a, ref.j, ref.s,
            float(ref.yaw_rad), float(ref.yaw_rate_rad_s), float(ref.yaw_acc_rad_s2), th, self._G,
            self._ca, self._cb, v.mass_kg, v.g_m_s2, u_given, use_yaw, self._max_tilt, self._exact, ext,
            bool(self.options.adapt), self._I_ref)
        if not (np.all(np.isfinite(out)) and np.all(np.isfinite(theta_dot))):  # cannot happen; never emit NaN
            return None, self._safe(t_s, thrust_n, "non-finite result"), np.zeros(THETA_SIZE)
        thrust = float(out[FS_T]) if thrust_n is None else float(thrust_n)
        internals = {
            "e1": out[FS_E1:FS_E1 + 3].copy(), "e2": out[FS_E2:FS_E2 + 3].copy(),
            "q_e": out[FS_QE:FS_QE + 4].copy(), "omega_e": out[FS_WE:FS_WE + 3].copy(),
            "omega_alpha": out[FS_WA:FS_WA + 3].copy(), "omega_alpha_dot": out[FS_WA_DOT:FS_WA_DOT + 3].copy(),
            "omega_d": out[FS_WD:FS_WD + 3].copy(), "omega_d_dot": out[FS_WD_DOT:FS_WD_DOT + 3].copy(),
            "alpha1_dot": out[FS_A1_DOT:FS_A1_DOT + 3].copy(),
            "mu_d_dot": out[FS_MUD_DOT:FS_MUD_DOT + 3].copy(), "mu_d_ddot": out[FS_MUD_DDOT:FS_MUD_DDOT + 3].copy(),
            "mu_d_eff": out[FS_MU_EFF:FS_MU_EFF + 3].copy(), "f_hat": out[FS_FHAT:FS_FHAT + 3].copy(),
            "I_hat": th[27:30].copy(),
            "rho_hat_norm": np.array([np.linalg.norm(th[9 * i:9 * i + 9]) for i in range(3)]),
            "V4": float(out[FS_V4]), "V5": float(out[FS_V5]), "V": float(out[FS_V4] + out[FS_V5]),
            "tilt_limited": float(out[FS_TILT]), "fz_guard": float(out[FS_GUARD]),
            "thrust_floor": float(out[FS_FLOOR]), "invalid_input": 0.0,
        }
        co = ControlOutput(t_s, thrust, out[FS_TAU:FS_TAU + 3].copy(), out[FS_QD:FS_QD + 4].copy(),
                           out[FS_WA:FS_WA + 3].copy(), out[FS_MUD:FS_MUD + 3].copy(), internals)
        return out, co, theta_dot

    def law(self, t_s, state, ref, theta, thrust_n=None):
        _, co, theta_dot = self._evaluate(t_s, state, ref, theta, thrust_n, self._filt.ext)
        return co, theta_dot

    def step(self, t_s, state, ref, dt_s, thrust_n=None):
        require(dt_s > 0 and math.isfinite(dt_s), f"dt_s must be > 0, got {dt_s}")
        out, co, theta_dot = self._evaluate(t_s, state, ref, self.theta, thrust_n, self._filt.ext)
        if out is None:
            return co  # invalid input: theta and the filters are left as they were
        self.theta = self.project(self.theta + dt_s * theta_dot)  # Euler with ZOH, then projection
        if not self._exact:
            self._filt.update(out[FS_MUD:FS_MUD + 3], out[FS_WA:FS_WA + 3], dt_s, self.gains.deriv_filter_hz)
        return co


@dataclass
class _DerivFilters:
    """Filtered backward differences of mu_d, mu_d' and omega_a (ControllerOptions.derivatives
    == "filtered"). ``ext`` = [mu_d', mu_d'', omega_a'] as the kernel reads it."""

    ext: np.ndarray = field(default_factory=lambda: np.zeros(9))
    prev_mu_d: np.ndarray | None = None
    prev_wa: np.ndarray | None = None

    def update(self, mu_d, wa, dt, f_hz):
        a = dt / (dt + 1.0 / (2.0 * math.pi * f_hz))
        if self.prev_mu_d is not None:
            d1_old = self.ext[0:3].copy()
            self.ext[0:3] += a * ((mu_d - self.prev_mu_d) / dt - self.ext[0:3])
            self.ext[3:6] += a * ((self.ext[0:3] - d1_old) / dt - self.ext[3:6])
            self.ext[6:9] += a * ((wa - self.prev_wa) / dt - self.ext[6:9])
        self.prev_mu_d = np.array(mu_d, dtype=float)
        self.prev_wa = np.array(wa, dtype=float)


def build(vehicle: VehicleParams, gains: Mapping, options: ControllerOptions = ControllerOptions()) -> FourStepController:
    return FourStepController(vehicle, from_mapping(FourStepGains, gains, "four-step gains"), options)


register(ControllerKind.FOUR_STEP, "sitl_ctl.control.four_step:build", "4step-sampled")


# ---------------------------------------------------------------------------------------
# Continuous mode, fast: the law integrated with the plant (4.1)-(4.4) by RK4, all in numba
# ---------------------------------------------------------------------------------------

CL_COLS = ("t_s", "p_x", "p_y", "p_z", "e1_norm", "q_e_norm", "omega_e_norm", "I_hat_x", "I_hat_y",
           "I_hat_z", "rho_hat_norm", "V4", "tau_max", "thrust_n", "tilt_deg", "omega_norm")


@jit
def closed_loop_rk4(x0, theta0, t0, t_end, h, log_every, G, ca, cb, mass, g, I_before, I_after, t_jump,
                    max_tilt_rad, adapt, I_ref, ref_p0, ref_dp, ref_t0, ref_T, lo, hi):
    """Integrate plant + four-step law (+ theta) with RK4 at step h, the law evaluated at every
    stage (continuous time, as the thesis's Matlab ODE runs). Reference: the 9th-order smooth
    step of sitl_ctl.control.reference (ref_dp = 0: hover at ref_p0). The true inertia is
    I_before until t_jump, I_after from then on (section 4.4); the law is not told.
    Returns (log (n, len(CL_COLS)), x, theta, ok): ok False if anything went non-finite."""
    n = int(round((t_end - t0) / h))
    n_log = n // log_every + 1
    log = np.full((n_log, 16), np.nan)
    x = x0.copy()
    th = theta0.copy()
    nx = 13
    z = np.empty(nx + 30)
    z[:nx] = x
    z[nx:] = th
    ext = np.zeros(9)
    zero3 = np.zeros(3)
    ok = True
    li = 0
    t = t0
    ks = np.empty((4, nx + 30))
    for k in range(n + 1):
        for stage in range(4):
            if k == n and stage > 0:
                break
            if stage == 0:
                ts, zs = t, z.copy()
            elif stage == 1:
                ts, zs = t + 0.5 * h, z + 0.5 * h * ks[0]
            elif stage == 2:
                ts, zs = t + 0.5 * h, z + 0.5 * h * ks[1]
            else:
                ts, zs = t + h, z + h * ks[2]
            r = _step_kernel(ts, ref_t0, ref_T, ref_p0, ref_dp, 0.0, 0.0)
            p = zs[0:3].copy()
            v = zs[3:6].copy()
            qn = zs[6:10].copy()
            nq = math.sqrt(qn[0] ** 2 + qn[1] ** 2 + qn[2] ** 2 + qn[3] ** 2)
            qn = qn / nq
            w = zs[10:13].copy()
            thz = zs[nx:].copy()
            for i in range(30):
                thz[i] = min(max(thz[i], lo[i]), hi[i])
            out, thd = four_step_kernel(p, v, qn, w, r[0, 0:3].copy(), r[1, 0:3].copy(), r[2, 0:3].copy(),
                                        r[3, 0:3].copy(), r[4, 0:3].copy(), 0.0, 0.0, 0.0, thz, G, ca, cb,
                                        mass, g, math.nan, False, max_tilt_rad, True, ext, adapt, I_ref)
            Itrue = I_before if ts < t_jump else I_after
            xd = _plant_derivative(zs[:nx], out[FS_T], out[FS_TAU:FS_TAU + 3].copy(), mass, g, Itrue, 0.0, zero3)
            ks[stage, :nx] = xd
            ks[stage, nx:] = thd
            if stage == 0 and k % log_every == 0:
                log[li, 0] = t
                log[li, 1:4] = p
                log[li, 4] = math.sqrt(np.sum(out[FS_E1:FS_E1 + 3] ** 2))
                log[li, 5] = math.sqrt(np.sum(out[FS_QE + 1:FS_QE + 4] ** 2))
                log[li, 6] = math.sqrt(np.sum(out[FS_WE:FS_WE + 3] ** 2))
                log[li, 7:10] = thz[27:30]
                log[li, 10] = math.sqrt(np.sum(thz[0:27] ** 2))
                log[li, 11] = out[FS_V4]
                log[li, 12] = np.max(np.abs(out[FS_TAU:FS_TAU + 3]))
                log[li, 13] = out[FS_T]
                log[li, 14] = math.degrees(math.acos(min(1.0, max(-1.0, 1.0 - 2.0 * (qn[1] ** 2 + qn[2] ** 2)))))
                log[li, 15] = math.sqrt(np.sum(w ** 2))
                li += 1
        if k == n:
            break
        z = z + (h / 6.0) * (ks[0] + 2.0 * ks[1] + 2.0 * ks[2] + ks[3])
        nq = math.sqrt(z[6] ** 2 + z[7] ** 2 + z[8] ** 2 + z[9] ** 2)
        for i in range(4):
            z[6 + i] /= nq
        for i in range(30):
            z[nx + i] = min(max(z[nx + i], lo[i]), hi[i])
        t = t0 + (k + 1) * h
        if not np.all(np.isfinite(z)) or np.max(np.abs(z[0:6])) > 1e4:
            ok = False
            break
    return log[:li], z[:nx].copy(), z[nx:].copy(), ok


def simulate_continuous(ctl: "FourStepController", x0, t_end_s: float, h_s: float, log_every: int = 100,
                        step_from=None, step_to=None, step_t0_s: float = 0.5, step_duration_s: float = 1.0,
                        inertia_after=None, t_jump_s: float = math.inf):
    """Convenience wrapper of ``closed_loop_rk4`` for a controller object (thrust commanded,
    thesis yaw). Returns (dict of logged columns, x_end, theta_end, ok)."""
    v = ctl.vehicle
    p0 = np.array(step_from if step_from is not None else np.asarray(x0)[0:3], dtype=float)
    dp = np.zeros(3) if step_to is None else np.asarray(step_to, dtype=float) - p0
    I_before = v.inertia.copy()
    I_after = I_before if inertia_after is None else np.asarray(inertia_after, dtype=float)
    log, x, th, ok = closed_loop_rk4(np.asarray(x0, dtype=float), ctl.theta.copy(), 0.0, float(t_end_s), float(h_s),
                                     int(log_every), ctl._G, ctl._ca, ctl._cb, v.mass_kg, v.g_m_s2, I_before,
                                     I_after, float(t_jump_s), ctl._max_tilt, bool(ctl.options.adapt), ctl._I_ref,
                                     p0, dp, float(step_t0_s), float(step_duration_s), ctl._lo, ctl._hi)
    return {name: log[:, i] for i, name in enumerate(CL_COLS)}, x, th, ok
