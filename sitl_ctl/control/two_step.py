"""Two-step adaptive backstepping position controller (thesis 4.3, (4.83)-(4.135)).

The law, term by term (numbers are the thesis's):

    e1 = P_d - P                                                        (4.9)
    e2 = V_d - V                                                        (4.83)
    mu_d = V_d' + Gamma_e2^-1 [k1 eps2 h(e1, eps1, eps2) + K2 h(e2, eps3, eps4)]     (4.93)
    T = m u_t, u_t = ||mu_d - g e3||                                    (D.2)-(D.3)
    Q_d from mu_d (App. C), omega_d = M(mu_d) mu_d' (4.102), (D.14)
    Q_e = Q_d^-1 ⊙ Q                                                    (4.7)
    omega_alpha = -W Gamma_e2^T e2 - K_q q_e + omega_d                  (4.106), W of (A.22)
    omega_e = omega - omega_alpha                                       (4.95)
    tau_i = I^_i (-k_ui w_ei - 1/2 w_ei - q_ei + omega_alpha_i' - delta^_i w_j w_k)   (4.122)
    delta^_i' = gamma_i^-1 w_ei w_j w_k                                 (4.115)
    I^_i' = -w_ei u_i / lambda_i, u_i = tau_i / I^_i                    (4.113), (4.119)

with (i, j, k) = (1, 2, 3), (2, 1, 3), (3, 1, 2) and w_ei the components of omega_e.

Slips and choices (docs/thesis-notes.md):
- (4.88) cites "(??)": it is (4.84), e1' = e2.
- (4.115) names the laws rho^ (varrho-hat); they are the delta^ laws of (4.110)-(4.112).
- (4.110) writes gamma_1 in all three delta rows; gamma_1, gamma_2, gamma_3 is meant.
- 4.3.2/4.3.3 give eps2, eps4 as "0.5 I3"; (4.86) makes them scalars: 0.5.
- The 1/2 omega_e term of (4.121) is extra damping that (4.123) drops: with it
  V' = -e2^T K2 h(e2) - q_e^T K_q q_e - omega_e^T (K_u + I/2) omega_e <= 0. Kept by default
  (the published gains assume it); ``half_omega_e = false`` removes it.
- The proof (4.124) was checked as a test (tests/test_lyapunov_two_step.py): V = V2 + V6 of
  (4.97), (4.110) does not increase along the closed loop in continuous time. No slip in the
  law itself was found; (4.125) and (4.135) drop the eps2 of k1 eps2 h(e1) (a typo there only).
- W and (A.23) hold for whatever T is applied; with thrust from outside W uses the given T.
- u_i = tau_i / I^_i of (4.113) is computed as the bracket of (4.121)-(4.122) (it does not
  depend on I^_i), so the law needs no division by I^ and is exactly the thesis's for every
  I^. In continuous time (4.119) can drive I^_z through zero for a few ms with the 4.3.2
  gains; the sampled step's projection (``project_kernel``) keeps I^ >= I_HAT_MIN always,
  and inside a band around the nominal inertia when ``projection`` is on.

Extension (not in the thesis, off unless ``gamma_d`` > 0; docs/force-disturbance.md): an
adaptive estimate d^ of a constant force per unit mass, theta = [delta^, I^, d^] (9):
    mu_d^F = mu_d - d^                                                  (F.3)
    e2_bar = e2 + kappa_d h(e1, eps1, eps2), in omega_alpha (4.106)     (F.8)
    d^' = Proj(-gamma_d Gamma_e2 e2_bar), |d^_i| <= d_max               (F.9), (F.6)
and the derivatives below are taken along V' = mu + d^.

The derivatives the law needs are exact along the model (ControllerOptions.derivatives =
"exact"): omega_alpha depends on (t, P, V, Q) only, not on omega, so omega_alpha' is its
derivative along (1, V, mu(Q, T), 1/2 Q ⊙ [0, omega]) (4.1)-(4.3); no circularity. The kernel
propagates value, first and second derivative through each stage:
    e2' = V_d' - mu, mu = g e3 - u_t R(Q)^T e3 (4.2);   e2'' = V_d'' - mu',
    mu' = -u_t' R^T e3 - u_t R^T S(omega) e3 (4.5);
    mu_d', mu_d'' (4.131), (4.133) through h_jet; Q_d, Q_d', Q_d'', omega_d, omega_d' through
    the desired-attitude jets (attitude.py); W' (4.129)-(4.130); q_e' from Q_d', Q';
    omega_alpha' = -W' Gamma e2 - W Gamma e2' - K_q q_e' + omega_d'      (4.128).
"filtered" (for flight data) replaces omega_alpha' by a first-order-filtered backward
difference of omega_alpha between ticks (time constant ``deriv_filter_tau_s``); the filter
state lives in the shell's TwoStepMemory record, which only the sampled ``step`` (dt > 0)
advances, so the pure ``law`` does not change it.

The kernel (``two_step_kernel``) follows the layout of sitl_ctl/control/common.py: gains in
a TwoStepParams record, theta and the filter in TwoStepMemory, the result in TwoStepOutput,
fields named as above.

``reference_law`` is a readable numpy version in the thesis's matrix forms ((C.5), (D.14),
(A.19)) with omega_alpha' by complex-step differentiation of omega_alpha along the model; the
test holds the fast kernel to it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from sitl_ctl._jit import jit
from sitl_ctl.control import attitude as _att
from sitl_ctl.control.attitude import desired_attitude_kernel, h_jet, kbar, kbar_dot
from sitl_ctl.control.common import (Derivatives, Inputs, LazyInternals, ThetaInMemory, YawMode, derivatives_of,
                                     record_dtype, record_of, thrust_arg, unit_q, yaw_mode_of)
from sitl_ctl.control.domain import BAD_RESULT, REASONS, VALID, check_inputs
from sitl_ctl.control.registry import ControllerKind, ControllerOptions, register
from sitl_ctl.frames import R_ib, q_nearest, qerr
from sitl_ctl.model.params import VehicleParams
from sitl_ctl.params import ParamError, from_mapping, require
from sitl_ctl.records import ControlOutput, ReferenceSample, VehicleState

__all__ = ["TwoStepGains", "TwoStepController", "build", "reference_law", "I_HAT_MIN",
           "two_step_kernel", "TwoStepParams", "TwoStepMemory", "TwoStepOutput", "lyapunov_kernel",
           "lyapunov_force_term"]

I_HAT_MIN = 1e-6  # kg m^2: floor of I^ applied by ``project`` (the sampled shell)


@dataclass(frozen=True, slots=True)
class TwoStepGains:
    """Gains of (4.83)-(4.122). Defaults are the simulation set of 4.3.2."""

    eps1: float = 0.001  # (4.86) in h(e1, eps1, eps2)
    eps2: float = 0.5  # scalar: "0.5 I3" in 4.3.2 is a slip (docs/thesis-notes.md)
    eps3: float = 0.001  # h(e2, eps3, eps4)
    eps4: float = 0.5
    k1: float = 1.0  # (4.87), "K1 = I3" in 4.3.2
    k2: tuple[float, float, float] = (8.0, 8.0, 8.0)  # K2 diagonal (4.93)
    kq: tuple[float, float, float] = (200.0, 200.0, 200.0)  # K_q diagonal (4.106)
    ku: tuple[float, float, float] = (30.0, 30.0, 30.0)  # K_u diagonal (4.122)
    gamma: tuple[float, float, float] = (0.5, 0.5, 0.5)  # gamma_i (4.110), (4.115)
    gamma_e2: tuple[float, float, float] = (1.0, 1.0, 1.0)  # Gamma_e2 diagonal (4.87)
    lam: tuple[float, float, float] = (0.1, 0.1, 0.1)  # lambda_i (4.110), (4.119)
    half_omega_e: bool = True  # keep the 1/2 omega_e term of (4.121)-(4.122)
    # Initial estimates. Empty: I^ = the vehicle's nominal inertia, delta^ from I^ (4.110).
    inertia_hat0: tuple[float, ...] = ()
    delta_hat0: tuple[float, ...] = ()
    # Projection of the sampled shell (``project``): I^ in [lo, hi] x nominal, |delta^_i| <=
    # delta_max. Off in the thesis presets (the thesis has none).
    projection: bool = False
    inertia_band: tuple[float, float] = (0.25, 4.0)
    delta_max: float = 2.0
    # "filtered" derivatives: time constant of the first-order filter on d(omega_alpha)/dt.
    deriv_filter_tau_s: float = 0.02
    # Extension (not in the thesis; docs/force-disturbance.md): an adaptive estimate d^ of a
    # constant force disturbance per unit mass (m/s^2, NED) in (4.2), subtracted from mu_d
    # (4.93), with d^' = Proj(-gamma_d Gamma_e2 e2), |d^_i| <= d_max. gamma_d = 0 (the
    # default) is off: the law is exactly the thesis's and theta keeps its six entries.
    gamma_d: tuple[float, float, float] = (0.0, 0.0, 0.0)
    d_max: float = 3.0
    # With the force estimate on: e2 enters omega_alpha (4.106) and the law of d^ as
    # e2 + kappa_d h(e1, eps1, eps2), the cross term that lets d^ converge to d (F.8).
    kappa_d: float = 0.0

    @property
    def force(self) -> bool:
        return any(x > 0 for x in self.gamma_d)

    def __post_init__(self) -> None:
        for name in ("eps1", "eps2", "eps3", "eps4", "k1"):
            v = getattr(self, name)
            require(v > 0 and math.isfinite(v), f"{name} must be a positive number, got {v}")
        for name in ("k2", "kq", "ku", "gamma", "gamma_e2", "lam"):
            v = getattr(self, name)
            require(len(v) == 3, f"{name} needs three values (x, y, z), got {len(v)}")
            require(all(isinstance(x, float) and x > 0 and math.isfinite(x) for x in v),
                    f"{name} must be three positive numbers, got {v}")
        require(len(self.inertia_hat0) in (0, 3), "inertia_hat0 needs three values or none")
        require(all(x > 0 and math.isfinite(x) for x in self.inertia_hat0),
                f"inertia_hat0 must be positive, got {self.inertia_hat0}")
        require(len(self.delta_hat0) in (0, 3), "delta_hat0 needs three values or none")
        require(all(math.isfinite(x) for x in self.delta_hat0), "delta_hat0 must be finite")
        require(len(self.inertia_band) == 2 and 0 < self.inertia_band[0] < self.inertia_band[1],
                f"inertia_band must be (lo, hi) with 0 < lo < hi, got {self.inertia_band}")
        require(self.delta_max > 0, f"delta_max must be > 0, got {self.delta_max}")
        require(self.deriv_filter_tau_s >= 0, "deriv_filter_tau_s must be >= 0")
        require(len(self.gamma_d) == 3 and all(math.isfinite(x) and x >= 0 for x in self.gamma_d),
                f"gamma_d must be three numbers >= 0 (0 = no force estimate), got {self.gamma_d}")
        require(all(x > 0 for x in self.gamma_d) or not any(x > 0 for x in self.gamma_d),
                f"gamma_d must be all zero (off) or all positive, got {self.gamma_d}")
        require(math.isfinite(self.d_max) and self.d_max > 0, f"d_max must be > 0, got {self.d_max}")
        require(math.isfinite(self.kappa_d) and self.kappa_d >= 0, f"kappa_d must be >= 0, got {self.kappa_d}")


# The kernel's records (sitl_ctl.control.common describes the layout every controller uses).
TwoStepParams = record_dtype([
    ("eps1", "f8"), ("eps2", "f8"), ("eps3", "f8"), ("eps4", "f8"), ("k1", "f8"),  # (4.86), (4.87)
    ("k2", "f8", 3), ("kq", "f8", 3), ("ku", "f8", 3),  # K2 (4.93), K_q (4.106), K_u (4.122)
    ("gamma", "f8", 3), ("gamma_e2", "f8", 3), ("lam", "f8", 3),  # (4.110), (4.87), (4.119)
    ("half", "f8"),  # 0.5 with the 1/2 omega_e term of (4.121), else 0
    ("tau_f", "f8"),  # s, filter of the "filtered" omega_alpha'
    ("mass", "f8"), ("g", "f8"), ("max_tilt_rad", "f8"),
    ("use_yaw", "?"), ("exact", "?"), ("adapt", "?"), ("projection", "?"),
    # extension: the force estimate d^ (docs/force-disturbance.md); n_theta = 6, or 9 with it
    ("force", "?"), ("gamma_d", "f8", 3), ("d_max", "f8"), ("kappa_d", "f8"), ("n_theta", "i8"),
    ("theta0", "f8", 9), ("lo", "f8", 9), ("hi", "f8", 9),  # initial estimates and the band of ``project``
])
TwoStepMemory = record_dtype([
    ("theta", "f8", 9),  # [delta^ (3), I^ (3)] and, with the force estimate, d^ (3)
    # "filtered" derivatives: the previous tick's time, omega_alpha and filtered omega_alpha'
    ("filt_valid", "?"), ("filt_t", "f8"), ("filt_wa", "f8", 3), ("filt_wad", "f8", 3),
])
TwoStepOutput = record_dtype([
    ("thrust_n", "f8"), ("torque_nm", "f8", 3), ("q_d", "f8", 4),  # T (D.2), tau (4.122), Q_d
    ("omega_alpha", "f8", 3), ("mu_d", "f8", 3), ("theta_dot", "f8", 9),  # (4.106), (4.93), (4.115), (4.119), d^'

    ("e1", "f8", 3), ("e2", "f8", 3), ("q_e", "f8", 4), ("omega_e", "f8", 3), ("omega_d", "f8", 3),
    ("omega_alpha_dot", "f8", 3), ("mu_d_eff", "f8", 3), ("u_t", "f8"),
    ("theta", "f8", 9),  # the estimates this output used (the first n_theta)
    ("tilt_limited", "f8"), ("assumption1_guard", "f8"), ("thrust_floor", "f8"),
    ("invalid_input", "f8"), ("reason", "i8"),  # domain.REASONS[reason]
])


def make_params(gains: TwoStepGains, mass: float, g: float, max_tilt_rad: float, use_yaw: bool, exact: bool,
                adapt: bool, theta0: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    P = np.zeros(1, dtype=TwoStepParams)
    r = P[0]
    r["eps1"], r["eps2"], r["eps3"], r["eps4"], r["k1"] = gains.eps1, gains.eps2, gains.eps3, gains.eps4, gains.k1
    r["k2"], r["kq"], r["ku"] = gains.k2, gains.kq, gains.ku
    r["gamma"], r["gamma_e2"], r["lam"] = gains.gamma, gains.gamma_e2, gains.lam
    r["half"] = 0.5 if gains.half_omega_e else 0.0
    r["tau_f"] = gains.deriv_filter_tau_s
    r["mass"], r["g"], r["max_tilt_rad"] = mass, g, max_tilt_rad
    r["use_yaw"], r["exact"], r["adapt"], r["projection"] = use_yaw, exact, adapt, gains.projection
    r["force"], r["gamma_d"], r["d_max"], r["kappa_d"] = gains.force, gains.gamma_d, gains.d_max, gains.kappa_d
    n = 9 if gains.force else 6
    r["n_theta"] = n
    r["theta0"][:n], r["lo"][:n], r["hi"][:n] = theta0, lo, hi
    return P


@jit
def _safe_output(r, mass, g, thrust_given, theta, code):
    """Level attitude, hover thrust (or the given one when finite), zero torque and rates."""
    r.q_d[0] = 1.0
    r.q_e[0] = 1.0
    if math.isfinite(thrust_given) and thrust_given >= 0.0:
        r.thrust_n = thrust_given
    else:
        r.thrust_n = mass * g if (math.isfinite(mass) and math.isfinite(g)) else 0.0
    for i in range(min(theta.shape[0], 9)):
        if math.isfinite(theta[i]):
            r.theta[i] = theta[i]
    r.invalid_input = 1.0
    r.reason = code


@jit
def _output_finite(r):
    ok = math.isfinite(r.thrust_n) and math.isfinite(r.u_t)
    for i in range(3):
        ok = ok and math.isfinite(r.torque_nm[i]) and math.isfinite(r.omega_alpha[i]) and math.isfinite(r.mu_d[i])
        ok = ok and math.isfinite(r.e1[i]) and math.isfinite(r.e2[i]) and math.isfinite(r.omega_e[i])
        ok = ok and math.isfinite(r.omega_d[i]) and math.isfinite(r.omega_alpha_dot[i])
        ok = ok and math.isfinite(r.mu_d_eff[i])
    for i in range(4):
        ok = ok and math.isfinite(r.q_d[i]) and math.isfinite(r.q_e[i])
    for i in range(9):
        ok = ok and math.isfinite(r.theta_dot[i])
    return ok


@jit
def _law(r, x, theta, P, M):
    """One evaluation of (4.83)-(4.122) into the output record ``r``; ``x`` the Inputs.

    ``x.thrust_n`` NaN: thrust commanded, T = m u_t (D.2); else the pilot's T (N).
    ``P.exact`` True: omega_alpha' along the model; False: filtered difference using the
    filter state in ``M`` (read only here).
    """
    mass, g = P.mass, P.g
    thrust_given = x.thrust_n
    Q = x.q
    q0, q1, q2, q3 = Q[0], Q[1], Q[2], Q[3]
    w1, w2, w3 = x.omega[0], x.omega[1], x.omega[2]
    pd, vd, ad, jd, sd = x.p_d, x.v_d, x.a_d, x.j_d, x.s_d
    commanded = math.isnan(thrust_given)
    exact = P.exact

    eps1, eps2, eps3, eps4 = P.eps1, P.eps2, P.eps3, P.eps4
    k1 = P.k1
    ge = P.gamma_e2

    e1 = np.empty(3)
    e2 = np.empty(3)
    for i in range(3):
        e1[i] = pd[i] - x.p[i]  # (4.9)
        e2[i] = vd[i] - x.v[i]  # (4.83)
    z3 = np.zeros(3)

    # mu_d (4.93): value first (it fixes T, hence mu)
    h1 = h_jet(e1, e2, z3, eps1, eps2)
    h2 = h_jet(e2, z3, z3, eps3, eps4)

    # Extension (docs/force-disturbance.md): the force estimate d^ = theta[6:9] enters mu_d
    # as -d^ (F.3), and the model the derivatives are taken along is V' = mu + d^. With it
    # e2 couples into omega_alpha and d^ as e2_bar = e2 + kappa_d h(e1, eps1, eps2) (F.8);
    # d^' = -gamma_d Gamma_e2 e2_bar (F.9), zeroed where it would leave |d^_i| <= d_max (F.6).
    force = P.force
    dh = np.zeros(3)  # d^
    dhd = np.zeros(3)  # d^' (projected)
    dgain = np.zeros(3)  # d(d^')/d(e2_bar), 0 where the projection holds d^
    kd = P.kappa_d if force else 0.0
    if force:
        for i in range(3):
            dh[i] = theta[6 + i]
            rate = -P.gamma_d[i] * ge[i] * (e2[i] + kd * h1[0, i])
            held = (dh[i] >= P.d_max and rate > 0.0) or (dh[i] <= -P.d_max and rate < 0.0)
            if P.adapt and not held:
                dhd[i] = rate
                dgain[i] = -P.gamma_d[i] * ge[i]
    mud = np.empty(3)
    for i in range(3):
        mud[i] = ad[i] + (k1 * eps2 * h1[0, i] + P.k2[i] * h2[0, i]) / ge[i]
        if force:
            mud[i] -= dh[i]  # (F.3)

    ug = math.nan if commanded else thrust_given / mass
    yaw, yaw_rate, yaw_acc, use_yaw, max_tilt_rad = x.yaw, x.yaw_rate, x.yaw_acc, P.use_yaw, P.max_tilt_rad
    da = desired_attitude_kernel(mud, z3, z3, g, ug, yaw, yaw_rate, yaw_acc, use_yaw, max_tilt_rad)
    # u_t = T/m actually applied: commanded (guarded) or the given one
    u = da.u_t if commanded else ug
    # body z axis in NED, b3 = R(Q)^T e3 (2.31), and its rate R^T S(omega) e3 (4.5)
    # R^T's columns are R_ib's rows (2.30)
    R = R_ib(Q)
    b1, b2, b3 = R[2, 0], R[2, 1], R[2, 2]
    # S(omega) e3 = (w2, -w1, 0); R^T (.) = body -> NED
    sx, sy = w2, -w1
    bd1 = R[0, 0] * sx + R[1, 0] * sy
    bd2 = R[0, 1] * sx + R[1, 1] * sy
    bd3 = R[0, 2] * sx + R[1, 2] * sy
    mu = np.array([-u * b1, -u * b2, g - u * b3])  # (4.2)
    e2d = np.empty(3)
    for i in range(3):
        e2d[i] = ad[i] - mu[i]  # e2' = V_d' - V'
        if force:
            e2d[i] -= dh[i]  # along V' = mu + d^

    # mu_d' (4.131)
    h2 = h_jet(e2, e2d, z3, eps3, eps4)
    mudd = np.empty(3)
    for i in range(3):
        mudd[i] = jd[i] + (k1 * eps2 * h1[1, i] + P.k2[i] * h2[1, i]) / ge[i]
        if force:
            mudd[i] -= dhd[i]

    if exact:
        da = desired_attitude_kernel(mud, mudd, z3, g, ug, yaw, yaw_rate, yaw_acc, use_yaw, max_tilt_rad)
        ud = da.u_t_dot if commanded else 0.0
        # mu' = -u' b3 - u b3' ; e2'' = V_d'' - mu'
        e2dd = np.array([jd[0] + ud * b1 + u * bd1, jd[1] + ud * b2 + u * bd2,
                         jd[2] + ud * b3 + u * bd3])
        if force:
            for i in range(3):
                e2dd[i] -= dhd[i]  # V'' = mu' + d^'
        h1 = h_jet(e1, e2, e2d, eps1, eps2)
        h2 = h_jet(e2, e2d, e2dd, eps3, eps4)
        muddd = np.empty(3)
        for i in range(3):
            muddd[i] = sd[i] + (k1 * eps2 * h1[2, i] + P.k2[i] * h2[2, i]) / ge[i]  # (4.133)
            if force:
                muddd[i] -= dgain[i] * (e2d[i] + kd * h1[1, i])  # d^'' = -gamma_d Gamma_e2 e2_bar'
    else:
        ud = 0.0
        muddd = z3
    da = desired_attitude_kernel(mud, mudd, muddd, g, ug, yaw, yaw_rate, yaw_acc, use_yaw, max_tilt_rad)
    if commanded:
        ud = da.u_t_dot
    QD = da.q_d
    QDd = da.q_d_dot
    # the error (4.7), its rate, -K_q q_e and W on the Q in Q_d's hemisphere (frames.q_nearest)
    Q = q_nearest(Q, QD)
    q0, q1, q2, q3 = Q[0], Q[1], Q[2], Q[3]

    # Q_e = Q_d^-1 ⊙ Q (4.7)
    qe = qerr(QD, Q)
    # Q' = 1/2 Q ⊙ [0, omega] (4.3)
    Qd = np.empty(4)
    Qd[0] = 0.5 * (-q1 * w1 - q2 * w2 - q3 * w3)
    Qd[1] = 0.5 * (q0 * w1 + (q2 * w3 - q3 * w2))
    Qd[2] = 0.5 * (q0 * w2 + (q3 * w1 - q1 * w3))
    Qd[3] = 0.5 * (q0 * w3 + (q1 * w2 - q2 * w1))
    # Q_e' = (Q_d^-1)' ⊙ Q + Q_d^-1 ⊙ Q' with (Q_d^-1)' = conj(Q_d')
    qed = qerr(QDd, Q) + qerr(QD, Qd)

    # W = (2 u_t k-bar)^T (A.22); omega_alpha (4.106): -W Gamma^T e2 = -2 u_t k-bar^T (Gamma e2)
    K = kbar(Q, qe)
    ge2 = np.array([ge[0] * e2[0], ge[1] * e2[1], ge[2] * e2[2]])
    e2bd = e2d.copy()  # e2' (e2_bar' with the extension)
    if force:  # Gamma_e2 e2_bar (F.8) and e2_bar'
        for i in range(3):
            ge2[i] = ge[i] * (e2[i] + kd * h1[0, i])
            e2bd[i] += kd * h1[1, i]
    wa = np.empty(3)
    for i in range(3):
        wa[i] = (-2.0 * u * (K[0, i] * ge2[0] + K[1, i] * ge2[1] + K[2, i] * ge2[2])
                 - P.kq[i] * qe[1 + i] + da.omega_d[i])

    wad = np.empty(3)
    if exact:
        # (4.128): -W' Gamma e2 - W Gamma e2' - K_q q_e' + omega_d', W' of (4.129)
        Kd = kbar_dot(Q, Qd, qe, qed)
        for i in range(3):
            wad[i] = (-2.0 * (ud * K[0, i] + u * Kd[0, i]) * ge2[0]
                      - 2.0 * (ud * K[1, i] + u * Kd[1, i]) * ge2[1]
                      - 2.0 * (ud * K[2, i] + u * Kd[2, i]) * ge2[2]
                      - 2.0 * u * (K[0, i] * ge[0] * e2bd[0] + K[1, i] * ge[1] * e2bd[1]
                                   + K[2, i] * ge[2] * e2bd[2])
                      - P.kq[i] * qed[1 + i] + da.omega_d_dot[i])
    else:
        # backward difference of omega_alpha between ticks, first-order filtered
        tau_f = P.tau_f
        dt = x.t_s - M.filt_t
        if M.filt_valid and dt > 0.0:
            a = dt / (tau_f + dt)
            for i in range(3):
                raw = (wa[i] - M.filt_wa[i]) / dt
                wad[i] = M.filt_wad[i] + a * (raw - M.filt_wad[i])
        else:
            for i in range(3):
                wad[i] = M.filt_wad[i] if M.filt_valid else 0.0

    # omega_e (4.95); torque (4.122); adaptation (4.115), (4.119)
    we = np.array([w1 - wa[0], w2 - wa[1], w3 - wa[2]])
    cross = np.array([w2 * w3, w1 * w3, w1 * w2])
    half = P.half
    for i in range(3):
        # u_i = tau_i / I^_i (4.113) is, by (4.121), the bracket below: it does not depend on
        # I^_i, so there is no division and the law is defined for every I^ (the proof's
        # identity (4.114) holds for any I^ as well). I^ is kept positive by ``project``.
        ui = -P.ku[i] * we[i] - half * we[i] - qe[1 + i] + wad[i] - theta[i] * cross[i]
        r.torque_nm[i] = theta[3 + i] * ui  # (4.122)
        if P.adapt:
            r.theta_dot[i] = we[i] * cross[i] / P.gamma[i]  # (4.115)
            r.theta_dot[3 + i] = -we[i] * ui / P.lam[i]  # (4.119)
            if force:
                r.theta_dot[6 + i] = dhd[i]  # (F.4), (F.6)
        r.e1[i] = e1[i]
        r.e2[i] = e2[i]
        r.omega_alpha[i] = wa[i]
        r.omega_e[i] = we[i]
        r.omega_d[i] = da.omega_d[i]
        r.omega_alpha_dot[i] = wad[i]
        r.mu_d[i] = mud[i]
        r.mu_d_eff[i] = da.mu_d_eff[i]
    for i in range(4):
        r.q_d[i] = QD[i]
        r.q_e[i] = qe[i]
    for i in range(P.n_theta):
        r.theta[i] = theta[i]
    # (D.2); a given (pilot's) thrust passes through, a negative one (impossible) as 0
    r.thrust_n = mass * u if commanded else max(thrust_given, 0.0)
    r.u_t = u
    r.tilt_limited = 1.0 if da.tilt_limited else 0.0
    r.assumption1_guard = 1.0 if da.fz_guard else 0.0
    r.thrust_floor = 1.0 if da.thrust_floor else 0.0


@jit
def project_kernel(theta, P, out):
    """theta into ``out``: NaN -> theta0; inside [P.lo, P.hi] when ``projection``; I^ >= I_HAT_MIN;
    the force estimate d^ (theta[6:9], when on) always inside |d^_i| <= d_max (F.6)."""
    for i in range(P.n_theta):
        x = theta[i]
        if not math.isfinite(x):
            x = P.theta0[i]
        if P.projection or i >= 6:
            x = min(max(x, P.lo[i]), P.hi[i])
        if 3 <= i < 6:
            x = max(x, I_HAT_MIN)
        out[i] = x


@jit
def two_step_kernel(t, p, v, q, w, p_d, v_d, a_d, j_d, s_d, yaw, yaw_rate, yaw_acc, thrust_n, theta, P, M, dt):
    """Check, evaluate (4.83)-(4.122), and with dt > 0 advance M: theta by Euler (ZOH) and
    projection, the "filtered" derivative's state. Returns a TwoStepOutput record (1,)."""
    o = np.zeros(1, dtype=TwoStepOutput)
    r = record_of(o)
    P0, M0 = record_of(P), record_of(M)
    code = check_inputs(t, p, v, q, w, p_d, v_d, a_d, j_d, s_d, yaw, yaw_rate, yaw_acc, thrust_n, theta, P0.n_theta)
    if code == VALID:
        Q = unit_q(q)
        x = Inputs(t, p, v, Q, w, p_d, v_d, a_d, j_d, s_d, yaw, yaw_rate, yaw_acc, thrust_n)
        _law(r, x, theta, P0, M0)
        if not _output_finite(r):  # overflow from huge (finite) inputs: never let NaN/inf out
            code = BAD_RESULT
    if code != VALID:
        o = np.zeros(1, dtype=TwoStepOutput)  # nothing of a failed evaluation leaks out
        r = record_of(o)
        _safe_output(r, P0.mass, P0.g, thrust_n, theta, code)
        return o
    if dt > 0.0 and math.isfinite(dt):
        if P0.adapt:
            th = np.empty(P0.n_theta)
            for i in range(P0.n_theta):
                th[i] = theta[i] + dt * r.theta_dot[i]  # Euler (ZOH)
            project_kernel(th, P0, M0.theta)
        if not P0.exact:
            M0.filt_valid = True
            M0.filt_t = t
            for i in range(3):
                M0.filt_wa[i] = r.omega_alpha[i]
                M0.filt_wad[i] = r.omega_alpha_dot[i]
    return o


@jit
def lyapunov_kernel(e1, e2, qe, we, theta, P, true_inertia):
    """V = V2 + V6, (4.87), (4.97), (4.110), with beta_i = 1/I_i and delta_i of (4.110)."""
    eps1, eps2, k1 = P.eps1, P.eps2, P.k1
    ix, iy, iz = true_inertia[0], true_inertia[1], true_inertia[2]
    delta = np.array([(iy - iz) / ix, (iz - ix) / iy, (ix - iy) / iz])
    V1 = k1 * (math.sqrt(eps1 + eps2 * (e1[0] ** 2 + e1[1] ** 2 + e1[2] ** 2)) - math.sqrt(eps1))
    V = V1
    for i in range(3):
        V += 0.5 * P.gamma_e2[i] * e2[i] * e2[i]  # (4.87)
        V += qe[1 + i] * qe[1 + i] + 0.5 * we[i] * we[i]  # (4.97)
        V += 0.5 * P.gamma[i] * (delta[i] - theta[i]) ** 2  # (4.110)
        V += 0.5 * P.lam[i] * (true_inertia[i] - theta[3 + i]) ** 2 / true_inertia[i]
    V += (qe[0] - 1.0) ** 2
    return V


@jit
def lyapunov_force_term(e1, e2, theta, P, true_force):
    """The extension's terms of V (F.10): kappa_d h(e1, eps1, eps2)^T Gamma_e2 e2 +
    sum_i (d_i - d^_i)^2 / (2 gamma_d_i), d = F / m the true constant force disturbance per
    unit mass (m/s^2, NED); 0 without the force estimate."""
    V = 0.0
    if P.force:
        s = 1.0 / math.sqrt(P.eps1 + P.eps2 * (e1[0] ** 2 + e1[1] ** 2 + e1[2] ** 2))
        for i in range(3):
            V += P.kappa_d * s * e1[i] * P.gamma_e2[i] * e2[i]
            V += 0.5 * (true_force[i] - theta[6 + i]) ** 2 / P.gamma_d[i]
    return V


def _ref_arrays(ref: ReferenceSample):
    return (np.asarray(ref.p, float), np.asarray(ref.v, float), np.asarray(ref.a, float),
            np.asarray(ref.j, float), np.asarray(ref.s, float))


@dataclass
class TwoStepController(ThetaInMemory):
    """The Controller protocol (sitl_ctl.contracts) around ``two_step_kernel``.

    theta = [delta^ (3), I^ (3)]. ``true_inertia`` (optional, set by a simulator that knows
    the plant) adds V = V2 + V6 to the internals.
    """

    vehicle: VehicleParams
    gains: TwoStepGains
    options: ControllerOptions = field(default_factory=ControllerOptions)
    name: str = "two-step"
    true_inertia: np.ndarray | None = None

    def __post_init__(self) -> None:
        o = self.options
        self.yaw_mode = yaw_mode_of(o)
        self.derivatives = derivatives_of(o)
        if not (0.0 < o.max_tilt_deg < 90.0):
            raise ParamError(f"max_tilt_deg must be in (0, 90), got {o.max_tilt_deg}")
        self._nominal_inertia = self.vehicle.inertia
        ih = np.array(self.gains.inertia_hat0) if self.gains.inertia_hat0 else self.vehicle.inertia
        if self.gains.delta_hat0:
            dh = np.array(self.gains.delta_hat0)
        else:  # delta of (4.110) from the initial I^
            dh = np.array([(ih[1] - ih[2]) / ih[0], (ih[2] - ih[0]) / ih[1], (ih[0] - ih[1]) / ih[2]])
        self.theta0 = np.concatenate([dh, ih]).astype(float)
        lo, hi = self.gains.inertia_band
        self._lo = np.concatenate([np.full(3, -self.gains.delta_max), lo * self._nominal_inertia])
        self._hi = np.concatenate([np.full(3, self.gains.delta_max), hi * self._nominal_inertia])
        if self.gains.force:  # theta = [delta^, I^, d^], d^ from 0 inside |d^_i| <= d_max
            dm = self.gains.d_max
            self.theta0 = np.concatenate([self.theta0, np.zeros(3)])
            self._lo = np.concatenate([self._lo, np.full(3, -dm)])
            self._hi = np.concatenate([self._hi, np.full(3, dm)])
        self.n_theta = self.theta0.size
        self._mass = float(self.vehicle.mass_kg)
        self._g = float(self.vehicle.g_m_s2)
        self._tilt = math.radians(o.max_tilt_deg)
        self._P = make_params(self.gains, self._mass, self._g, self._tilt, self.yaw_mode is YawMode.SETPOINT,
                              self.derivatives is Derivatives.EXACT, bool(o.adapt), self.theta0, self._lo, self._hi)
        self.last_invalid_reason = ""
        self.reset()

    # -- protocol ----------------------------------------------------------------------
    def reset(self, state: VehicleState | None = None, ref: ReferenceSample | None = None) -> None:
        self._new_memory(TwoStepMemory, self.theta0)

    def evaluate(self, t_s: float, state: VehicleState, ref: ReferenceSample, theta: np.ndarray,
                 thrust_n: float | None = None) -> np.ndarray:
        """The kernel's TwoStepOutput record (1,) at theta; changes nothing."""
        return two_step_kernel(float(t_s), state.p_ned_m, state.v_ned_m_s, state.q, state.omega_rad_s,
                               ref.p, ref.v, ref.a, ref.j, ref.s, float(ref.yaw_rad),
                               float(ref.yaw_rate_rad_s), float(ref.yaw_acc_rad_s2), thrust_arg(thrust_n),
                               np.asarray(theta, dtype=float), self._P, self._M, 0.0)

    def law(self, t_s: float, state: VehicleState, ref: ReferenceSample, theta: np.ndarray,
            thrust_n: float | None = None) -> tuple[ControlOutput, np.ndarray]:
        o = self.evaluate(t_s, state, ref, theta, thrust_n)
        return self._output(t_s, o), o["theta_dot"][0][:self.n_theta]

    def project(self, theta: np.ndarray) -> np.ndarray:
        """Keep theta inside its band (``projection``); I^ always >= I_HAT_MIN; d^ always inside
        |d^_i| <= d_max; NaN -> theta0."""
        out = np.empty(self.n_theta)
        project_kernel(np.asarray(theta, dtype=float), self._P[0], out)
        return out

    def step(self, t_s: float, state: VehicleState, ref: ReferenceSample, dt_s: float,
             thrust_n: float | None = None) -> ControlOutput:
        o = two_step_kernel(t_s, state.p_ned_m, state.v_ned_m_s, state.q, state.omega_rad_s,
                            ref.p, ref.v, ref.a, ref.j, ref.s, ref.yaw_rad, ref.yaw_rate_rad_s,
                            ref.yaw_acc_rad_s2, thrust_arg(thrust_n), self._theta, self._P, self._M, dt_s)
        return self._output(t_s, o)

    # -- helpers -----------------------------------------------------------------------
    def lyapunov(self, state: VehicleState, ref: ReferenceSample, theta: np.ndarray,
                 true_inertia, thrust_n: float | None = None, true_force=(0.0, 0.0, 0.0)) -> float:
        """V = V2 + V6 ((4.97), (4.110)) at (state, ref, theta) for the true inertia; with the
        force estimate on, plus (F.5) for the true disturbance ``true_force`` (F/m, m/s^2)."""
        o = self.evaluate(state.t_s, state, ref, theta, thrust_n)
        th = np.asarray(theta, float)
        return float(lyapunov_kernel(o["e1"][0], o["e2"][0], o["q_e"][0], o["omega_e"][0],
                                     th, self._P[0], np.asarray(true_inertia, float))
                     + lyapunov_force_term(o["e1"][0], o["e2"][0], th, self._P[0], np.asarray(true_force, float)))

    def _output(self, t_s: float, o: np.ndarray) -> ControlOutput:
        r = o.reshape(())  # 0-d: r[name] is the field itself, a view
        invalid = float(r["invalid_input"])
        if invalid:
            self.last_invalid_reason = REASONS[int(r["reason"])]
        return ControlOutput(t_s, float(r["thrust_n"]), r["torque_nm"], r["q_d"], r["omega_alpha"],
                             r["mu_d"], LazyInternals(lambda: self._internals(r, invalid)))

    def _internals(self, r: np.ndarray, invalid: float) -> dict:
        """What ``ControlOutput.internals`` holds for the step whose record is ``r``."""
        th = r["theta"][:self.n_theta]
        internals = {
            "e1": r["e1"],
            "e2": r["e2"],
            "q_e": r["q_e"],
            "omega_e": r["omega_e"],
            "omega_alpha": r["omega_alpha"],
            "omega_alpha_dot": r["omega_alpha_dot"],
            "omega_d": r["omega_d"],
            "mu_d_eff": r["mu_d_eff"],
            "delta_hat": th[0:3],
            "I_hat": th[3:6],
            "tilt_limited": float(r["tilt_limited"]),
            "assumption1_guard": float(r["assumption1_guard"]),
            "thrust_floor": float(r["thrust_floor"]),
            "invalid_input": invalid,
        }
        if self.n_theta == 9:  # theta ends with d^ when gains.force (read once, not per step)
            internals["d_hat"] = th[6:9]
        if not invalid and self.true_inertia is not None:
            internals["V"] = float(lyapunov_kernel(r["e1"], r["e2"], r["q_e"], r["omega_e"], th,
                                                   self._P[0], np.asarray(self.true_inertia, float)))
        return internals


def build(vehicle: VehicleParams, gains_mapping, options: ControllerOptions = ControllerOptions()):
    """Registry factory: gains table (unknown keys -> ParamError) -> TwoStepController."""
    gains = from_mapping(TwoStepGains, dict(gains_mapping), "two-step gains")
    return TwoStepController(vehicle, gains, options)


register(ControllerKind.TWO_STEP, "sitl_ctl.control.two_step:build", "2step-sampled")


# ---------------------------------------------------------------------------------------
# Readable reference: the thesis's matrix forms in numpy, omega_alpha' by complex step
# ---------------------------------------------------------------------------------------


def _h_ref(x, eps_a, eps_b):
    return x / np.sqrt(eps_a + eps_b * (x @ x))  # (4.85)-(4.86)


def _dh_ref(x, eps_a, eps_b):
    d = 1.0 / np.sqrt(eps_a + eps_b * (x @ x))
    return d * np.eye(3) - eps_b * d ** 3 * np.outer(x, x)  # App. F


def _R_ref(q):
    q0, q1, q2, q3 = q
    return np.array([  # (A.5) = (2.30)
        [-2 * q2 ** 2 - 2 * q3 ** 2 + 1, 2 * q0 * q3 + 2 * q1 * q2, 2 * q1 * q3 - 2 * q0 * q2],
        [2 * q1 * q2 - 2 * q0 * q3, -2 * q1 ** 2 - 2 * q3 ** 2 + 1, 2 * q0 * q1 + 2 * q2 * q3],
        [2 * q0 * q2 + 2 * q1 * q3, 2 * q2 * q3 - 2 * q0 * q1, -2 * q1 ** 2 - 2 * q2 ** 2 + 1]])


def _kbar_ref(q, qe):
    q0, q1, q2, q3 = q
    e0, e1, e2 = qe[0], qe[1], qe[2]
    return np.array([  # (A.19)
        [2 * ((q0 * q2 + q1 * q3) * e1 + (q0 * q3 - q1 * q2) * e0),
         2 * (q0 * q2 + q1 * q3) * e2 + (1 - 2 * q2 ** 2 - 2 * q3 ** 2) * e0,
         (1 - 2 * q0 ** 2 - 2 * q1 ** 2) * e1 + 2 * (q0 * q3 - q1 * q2) * e2],
        [(1 - 2 * q0 ** 2 - 2 * q2 ** 2) * e0 + 2 * (q2 * q3 - q0 * q1) * e1,
         2 * ((-q0 * q1 + q2 * q3) * e2 + (q0 * q3 + q1 * q2) * e0),
         (1 - 2 * q0 ** 2 - 2 * q2 ** 2) * e2 + 2 * (-q0 * q3 - q1 * q2) * e1],
        [(1 - 2 * q1 ** 2 - 2 * q2 ** 2) * e1 + 2 * (-q0 * q1 - q2 * q3) * e0,
         (1 - 2 * q1 ** 2 - 2 * q2 ** 2) * e2 + 2 * (q1 * q3 - q0 * q2) * e0,
         2 * ((-q1 * q3 + q0 * q2) * e1 + (-q2 * q3 - q0 * q1) * e2)]])


def _qe_ref(qd, q):
    d0, d1, d2, d3 = qd
    q0, q1, q2, q3 = q
    # Q_d^-1 ⊙ Q (4.7), in the form used by (4.8) and App. A (see frames.qerr on the rows)
    return np.array([d0 * q0 + d1 * q1 + d2 * q2 + d3 * q3,
                     d0 * q1 - q0 * d1 - d2 * q3 + d3 * q2,
                     d0 * q2 - q0 * d2 - d3 * q1 + d1 * q3,
                     d0 * q3 - q0 * d3 - d1 * q2 + d2 * q1])


def _omega_alpha_ref(gains, m, g, pd, vd, ad, jd, p, v, q, d_hat, flow_force):
    """omega_alpha of (4.106) as a function of (t via the reference, P, V, Q, d^); complex-safe.

    With the force estimate (gains.force): mu_d of (F.3), e2_bar of (F.8), d^' of (F.9)
    (unprojected), and the model's V' = mu + ``flow_force`` in mu_d' ((4.131): d^ for the
    law as implemented, the true F / m for the flow the proof differentiates along).
    """
    e3 = np.array([0.0, 0.0, 1.0])
    Ge = np.diag(gains.gamma_e2)
    K2 = np.diag(gains.k2)
    e1, e2 = pd - p, vd - v  # (4.9), (4.83)
    h1 = _h_ref(e1, gains.eps1, gains.eps2)
    mu_d = ad + np.linalg.solve(Ge, gains.k1 * gains.eps2 * h1
                                + K2 @ _h_ref(e2, gains.eps3, gains.eps4))  # (4.93)
    e2_bar, d_hat_dot = e2, np.zeros(3)
    if gains.force:
        mu_d = mu_d - d_hat  # (F.3)
        e2_bar = e2 + gains.kappa_d * h1  # (F.8)
        d_hat_dot = -np.array(gains.gamma_d) * (Ge @ e2_bar)  # (F.9)
    u_t = np.sqrt((mu_d - g * e3) @ (mu_d - g * e3))  # (D.3), no conjugate: analytic
    mu = g * e3 - u_t * _R_ref(q).T @ e3  # (4.2) with T = m u_t (D.2)
    e2_dot = ad - mu - flow_force
    mu_d_dot = jd + np.linalg.solve(Ge, gains.k1 * gains.eps2 * _dh_ref(e1, gains.eps1, gains.eps2) @ e2
                                    + K2 @ _dh_ref(e2, gains.eps3, gains.eps4) @ e2_dot) - d_hat_dot  # (4.131)
    q_d = _att.q_d_thesis(mu_d, g)  # (C.5)
    omega_d = _att.M_matrix(mu_d, g) @ mu_d_dot  # (4.102), (D.14)
    qe = _qe_ref(q_d, q)  # (4.7)
    W = (2.0 * u_t * _kbar_ref(q, qe)).T  # (A.22)
    omega_alpha = -W @ Ge.T @ e2_bar - np.diag(gains.kq) @ qe[1:] + omega_d  # (4.106)
    return omega_alpha, dict(e1=e1, e2=e2, mu_d=mu_d, u_t=u_t, q_d=q_d, q_e=qe, omega_d=omega_d, W=W,
                             d_hat_dot=d_hat_dot)


def reference_law(gains: TwoStepGains, mass: float, g: float, state: VehicleState,
                  ref: ReferenceSample, theta: np.ndarray, true_force=None) -> dict:
    """The two-step law (thesis form: thrust commanded, q_d3 = 0, no limits) in numpy.

    omega_alpha' is the derivative of omega_alpha along (1, V, mu, 1/2 Q ⊙ [0, omega]) by
    complex-step differentiation (exact to rounding): each argument x goes to x + i h x'.
    With the force estimate (theta[6:9] = d^, unprojected) the flow is V' = mu + d^ (the law
    as implemented); ``true_force`` (F / m) differentiates along V' = mu + F / m instead, the
    derivatives the proof of docs/force-disturbance.md assumes (an oracle: d is unknown).
    """
    p, v, q, w = state.p_ned_m, state.v_ned_m_s, state.q, state.omega_rad_s
    pd, vd, ad, jd, sd = _ref_arrays(ref)
    d_hat = np.asarray(theta[6:9], float) if gains.force else np.zeros(3)
    flow = d_hat if true_force is None else np.asarray(true_force, float)
    wa, parts = _omega_alpha_ref(gains, mass, g, pd, vd, ad, jd, p, v, q, d_hat, flow)
    mu = np.array([0.0, 0.0, g]) - parts["u_t"] * _R_ref(q).T @ np.array([0.0, 0.0, 1.0])
    q_dot = 0.5 * np.array([-q[1:] @ w, *(q[0] * w + np.cross(q[1:], w))])  # (4.3)
    hc = 1e-30
    d_hat_c = d_hat + 1j * hc * parts["d_hat_dot"]
    wa_c, _ = _omega_alpha_ref(gains, mass, g, pd + 1j * hc * vd, vd + 1j * hc * ad, ad + 1j * hc * jd,
                               jd + 1j * hc * sd, p + 1j * hc * v, v + 1j * hc * (mu + flow), q + 1j * hc * q_dot,
                               d_hat_c, d_hat_c if true_force is None else flow)
    wa_dot = np.imag(wa_c) / hc
    we = w - wa  # (4.95)
    cross = np.array([w[1] * w[2], w[0] * w[2], w[0] * w[1]])
    half = 0.5 if gains.half_omega_e else 0.0
    ih, dh = theta[3:6], theta[:3]
    qe = parts["q_e"]
    tau = ih * (-np.array(gains.ku) * we - half * we - qe[1:] + wa_dot - dh * cross)  # (4.122)
    u = tau / ih  # (4.113)
    theta_dot = np.concatenate([we * cross / np.array(gains.gamma),  # (4.115)
                                -we * u / np.array(gains.lam)])  # (4.119)
    if gains.force:
        theta_dot = np.concatenate([theta_dot, parts["d_hat_dot"]])  # (F.9)
    return dict(parts, omega_alpha=wa, omega_alpha_dot=wa_dot, omega_e=we, tau=tau,
                theta_dot=theta_dot, thrust_n=mass * parts["u_t"])
