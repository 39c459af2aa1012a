"""Offline closed loop: reference -> (estimator) -> controller -> mixer -> plant (4.1)-(4.4).

Two ways to run a controller ("continuous" and "sampled"):

- **sampled** (the default, what every MAVLink flight is): ``controller.step`` at
  ``control_hz`` with its command held (zero-order hold) over the control period; the
  command goes through the App. G mixer to four PWMs (so saturation is real) and the
  plant integrates them with RK4 at ``physics_hz`` — all physics steps of one control
  period in one compiled call (``rk4_hold_pwm``). ``physics_hz`` must be an integer
  multiple of ``control_hz`` (checked at construction).
- **continuous** (for reproducing chapter 4 and the Lyapunov test): ``controller.law`` is
  evaluated at every integrator stage and its adaptive states theta are integrated with
  the plant, on the augmented state z = [x, theta]: classical RK4 at ``continuous_dt_s``
  (default 2e-5 s: the published two-step gains are stiff and RK4 at 1e-4 s diverges,
  docs/thesis-notes.md) or one of scipy's adaptive solvers (``continuous_solver="LSODA"`` etc.),
  segment by segment between log instants. The wrench acts on the plant directly, as in
  the thesis's Matlab simulations (no mixer, no PWM limits); the ``saturated`` column
  then says whether the mixer *would* have saturated at the log instant. ``project`` is
  applied to theta after each step. Only the truth estimator makes sense here.

Estimator (sampled mode): with ``estimator="ecf"`` the sensor models (model/sensors.py) are
sampled on the physics grid — the plant's compiled call is cut only where a sensor is due —
and feed ``estimation.estimator.StateEstimator``; the controller sees its state. Fast path
(sim/sensor_loop.py): the physics steps of a control period, the IMU and magnetometer
samples at their instants and the ECF updates over them run in one compiled call on the
objects' packed states, without a record per sample; Python takes the GPS fixes (5 Hz) and,
before the ECF is initialised, feeds it the samples as records. The record path
(``SensorModel.poll`` -> ``StateEstimator.on_*``, as in live flight and replay) gives the
same numbers bit for bit (tests/test_closed_loop.py); it is used for estimator settings the
fast path does not serve (accelerometer compensation) and, for comparison, when the
environment variable ``SITL_CTL_SIM_RECORD_PATH`` is set. With
``estimator_in_loop=False`` the estimator runs beside a truth loop (scored, not used).
Before t = 0 the vehicle hovers at x0 for ``estimator_warmup_s`` with the sensors feeding
the estimator, so a run starts from a settled filter (as one engages a controller in flight).

Events: the inertia change (section 4.4, plant only) happens at the first physics step at
or after its time (sampled mode), at the first RK4 step at or after it (continuous, RK4),
or exactly at it (continuous, scipy solver restarted there). ``a_ned_m_s2`` is the truth acceleration at the tick (under the previous command).

Everything is logged at the control rate with RunLog key names (sitl_ctl/runlog.py), plus
``true_*`` truth, ``true_thrust_n``/``true_torque_nm`` (the wrench the mixer's PWMs give,
(G.1)-(G.6)), ``wind_ned_m_s``, ``true_inertia_kg_m2``, ``thrust_pilot_n`` and ``est.*``;
``SimResult.save_npz`` writes the same format ``runlog.load`` reads.

A run never crashes on a diverging loop: non-finite states, a position error beyond
``metrics.DIVERGENCE_POSITION_ERROR_M`` or a numerical exception in the controller stop it
early with ``diverged = True`` and the reason in ``summary["diverged_reason"]``.
"""
from __future__ import annotations

import json
import math
import os
import tempfile
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from sitl_ctl import metrics
from sitl_ctl.control.registry import ControllerOptions, LoopMode, choices
from sitl_ctl.estimation.ecf import EcfParams
from sitl_ctl.estimation.estimator import EstimatorParams, StateEstimator
from sitl_ctl.frames import q_to_euler_rows
from sitl_ctl.model import sensors as sensors_mod
from sitl_ctl.model.dynamics import Plant, hover_state
from sitl_ctl.model.mixer import mix_kernel
from sitl_ctl.model.params import VehicleParams
from sitl_ctl.model.wind import DrydenTurbulence, Gust, WindModel
from sitl_ctl.records import GpsSample, ImuSample, LocalPositionSample, MagSample, VehicleState
from sitl_ctl.sim.sensor_loop import GPS_DUE, POOL_LOW, RAW_IMU, RAW_MAG, advance_with_sensors

__all__ = ["SimError", "SimConfig", "SimResult", "PilotThrottle", "simulate", "euler_zyx"]

MODES = choices(LoopMode)
ESTIMATORS = ("truth", "ecf")
THRUST_SOURCES = ("commanded", "pilot")
CONTINUOUS_SOLVERS = ("rk4", "LSODA", "Radau", "BDF", "DOP853", "RK45")


# Not from the thesis: a linear rotor/body drag for a ~0.5 kg 250-size quad (RotorPy's
# Crazyflie rotor drag scaled by mass, ~0.2, rounded down; the value sitl-ctl compare uses).
# At 5 m/s airspeed it is 0.5 N, a 5.5 deg lean to hold station.
DEFAULT_WIND_DRAG_N_S_M = 0.1


class SimError(ValueError):
    """A configuration the simulator cannot run; the message says what to change."""


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise SimError(msg)


@dataclass(frozen=True)
class SimConfig:
    """One offline flight. Rates in Hz, times in s, SI everywhere."""

    vehicle: VehicleParams = field(default_factory=VehicleParams)
    controller: str = "two-step"  # a ControllerKind value
    preset: str | None = None  # gain preset name or TOML path; None = the kind's default
    options: ControllerOptions = field(default_factory=ControllerOptions)
    reference: str = "hover"  # make_reference name
    reference_kwargs: Mapping[str, Any] = field(default_factory=dict)
    duration_s: float = 10.0
    physics_hz: float = 1000.0
    control_hz: float = 100.0
    mode: str = "sampled"
    continuous_dt_s: float = 2e-5  # RK4 step in continuous mode (solver "rk4")
    continuous_solver: str = "rk4"
    continuous_rtol: float = 1e-8
    continuous_atol: float = 1e-10
    wind_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gusts: tuple[Gust, ...] = ()
    turbulence: bool = False
    turbulence_intensity: float = 1.0  # scales DrydenTurbulence's default sigmas
    # Linear drag of the *plant* (N per m/s of airspeed). None: the vehicle's own value, or
    # DEFAULT_WIND_DRAG_N_S_M when there is wind and the vehicle has none (the thesis's model
    # has no drag, and without drag wind would not act on the vehicle at all).
    drag_n_s_m: float | None = None
    # (t_s, Ix, Iy, Iz): the plant's inertia jumps at t_s (section 4.4); the controller is not told.
    inertia_change: tuple[float, float, float, float] | None = None
    estimator: str = "truth"
    # False: the estimator runs beside the loop (logged and scored as est.*) while the
    # controller sees the truth: the estimator's accuracy on the trajectory, without feedback.
    estimator_in_loop: bool = True
    estimator_warmup_s: float = 3.0  # sensors -> estimator at rest at x0 before t = 0
    sensor_noise: bool = True
    sensors: Any = None  # SensorParams; None = sitl_ctl.model.sensors defaults
    thrust: str = "commanded"  # "pilot": a simulated human holds altitude by throttle
    initial_offset_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  # x0 = P_d(0) + offset
    seed: int = 0
    # Test hook: build the controller directly, (vehicle, options) -> Controller.
    controller_factory: Callable | None = None

    def __post_init__(self) -> None:
        _check(math.isfinite(self.duration_s) and self.duration_s > 0, f"duration_s must be > 0, got {self.duration_s}")
        for name in ("physics_hz", "control_hz"):
            v = getattr(self, name)
            _check(isinstance(v, (int, float)) and math.isfinite(v) and v > 0, f"{name} must be > 0, got {v}")
        ratio = self.physics_hz / self.control_hz
        _check(abs(ratio - round(ratio)) < 1e-9 and round(ratio) >= 1,
               f"physics rate {self.physics_hz:g} Hz is not an integer multiple of the control rate "
               f"{self.control_hz:g} Hz")
        _check(self.mode in MODES, f"mode must be one of {MODES}, got {self.mode!r}")
        _check(self.estimator in ESTIMATORS, f"estimator must be one of {ESTIMATORS}, got {self.estimator!r}")
        _check(self.thrust in THRUST_SOURCES, f"thrust must be one of {THRUST_SOURCES}, got {self.thrust!r}")
        _check(self.continuous_solver in CONTINUOUS_SOLVERS,
               f"continuous_solver must be one of {CONTINUOUS_SOLVERS}, got {self.continuous_solver!r}")
        _check(0 < self.continuous_dt_s <= 1.0 / self.control_hz,
               f"continuous_dt_s must be in (0, 1/control_hz], got {self.continuous_dt_s}")
        _check(not (self.mode == "continuous" and self.estimator != "truth"),
               "continuous mode evaluates the controller at every integrator stage on the true state; "
               "use --estimator truth with it (estimators run in sampled mode)")
        _check(len(self.wind_ned_m_s) == 3 and all(math.isfinite(float(w)) for w in self.wind_ned_m_s),
               f"wind_ned_m_s must be three finite numbers, got {self.wind_ned_m_s}")
        _check(self.turbulence_intensity >= 0, "turbulence_intensity must be >= 0")
        _check(math.isfinite(self.estimator_warmup_s) and self.estimator_warmup_s >= 0,
               f"estimator_warmup_s must be >= 0, got {self.estimator_warmup_s}")
        _check(self.drag_n_s_m is None or (math.isfinite(self.drag_n_s_m) and self.drag_n_s_m >= 0),
               f"drag_n_s_m must be >= 0, got {self.drag_n_s_m}")
        _check(len(self.initial_offset_ned_m) == 3 and all(math.isfinite(float(v)) for v in self.initial_offset_ned_m),
               "initial_offset_ned_m must be three finite numbers")
        if self.inertia_change is not None:
            ic = tuple(float(v) for v in self.inertia_change)
            _check(len(ic) == 4, f"inertia_change is (t_s, Ix, Iy, Iz), got {self.inertia_change}")
            _check(math.isfinite(ic[0]) and ic[0] >= 0, f"inertia change time must be >= 0, got {ic[0]}")
            _check(all(math.isfinite(v) and v > 0 for v in ic[1:]),
                   f"inertia after the change must be positive, got {ic[1:]}")

    @property
    def windy(self) -> bool:
        return any(float(w) != 0.0 for w in self.wind_ned_m_s) or bool(self.gusts) or self.turbulence

    @property
    def plant_vehicle(self) -> VehicleParams:
        """The vehicle the plant flies: ``vehicle`` with the effective drag."""
        drag = self.drag_n_s_m
        if drag is None:
            drag = self.vehicle.linear_drag_n_s_m
            if drag == 0.0 and self.windy:
                drag = DEFAULT_WIND_DRAG_N_S_M
        return replace(self.vehicle, linear_drag_n_s_m=float(drag))

    @property
    def substeps(self) -> int:
        return int(round(self.physics_hz / self.control_hz))

    @property
    def n_ticks(self) -> int:
        return int(round(self.duration_s * self.control_hz))


@dataclass
class SimResult:
    """Arrays (RunLog key names, one row per control tick), metadata and summary."""

    arrays: dict[str, np.ndarray]
    meta: dict[str, Any]
    summary: dict[str, Any]

    def save_npz(self, path: str | Path) -> Path:
        """Atomically, in RunLog's format (``sitl_ctl.runlog.load`` reads it back)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp.npz")
        os.close(fd)
        meta = dict(self.meta, summary=self.summary)
        try:
            np.savez_compressed(tmp, meta=np.array(json.dumps(meta, default=str)), **self.arrays)
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
        return path


# ---------------------------------------------------------------------------------------
# The pilot (thrust from outside, the thesis's semi-automatic flights)
# ---------------------------------------------------------------------------------------


class PilotThrottle:
    """A human holding altitude with the throttle stick (the flights' manual altitude).

    Sees the vehicle's true altitude and climb rate ``delay_s`` late (visual reaction,
    ~0.25 s), and moves the throttle as a PD with a slow integral around a hover trim
    that is off by ``trim_error`` (pilots do not know the hover throttle exactly):

        T = (1 + trim_error) m g + m (kp e - kd h' + ki int e) + n(t),  e = h_d - h (delayed)

    n(t) is hand tremor/overcorrection: an Ornstein-Uhlenbeck process, ``noise_frac`` of
    m g RMS with ``noise_tau_s`` correlation, from the injected generator. The pilot's
    output is clipped to [0, max thrust]. The gains (chosen, not measured) cross over near
    2 rad/s with ~39 deg phase margin left after the delay (PD phase 67 deg - 28 deg of
    delay; the slow integral takes a few more): slower than any controller's loop. He
    damps the climb rate h' he sees; he has no reference climb rate.
    The altitude is genuinely not the controller's.
    """

    def __init__(self, vehicle: VehicleParams, rng: np.random.Generator, dt_s: float, delay_s: float = 0.25,
                 kp: float = 1.5, kd: float = 1.8, ki: float = 0.15, trim_error: float = 0.03,
                 noise_frac: float = 0.02, noise_tau_s: float = 1.0) -> None:
        self.v = vehicle
        self.rng = rng
        self.dt = float(dt_s)
        self.kp, self.kd, self.ki = kp, kd, ki
        self.trim = (1.0 + trim_error) * vehicle.weight_n
        self.n_delay = max(0, int(round(delay_s / self.dt)))
        self._hist: list[tuple[float, float]] = []
        self._int = 0.0
        self._a = math.exp(-self.dt / noise_tau_s)
        self._b = noise_frac * vehicle.weight_n * math.sqrt(1.0 - self._a * self._a)
        self._n = 0.0

    def thrust(self, altitude_m: float, climb_m_s: float, target_altitude_m: float) -> float:
        self._hist.append((altitude_m, climb_m_s))
        if len(self._hist) > self.n_delay + 1:
            self._hist.pop(0)
        h, hdot = self._hist[0]  # what the pilot saw delay_s ago
        e = target_altitude_m - h
        self._int = min(max(self._int + e * self.dt, -2.0), 2.0)
        self._n = self._a * self._n + self._b * float(self.rng.standard_normal())
        m = self.v.mass_kg
        T = self.trim + m * (self.kp * e - self.kd * hdot + self.ki * self._int) + self._n
        if not math.isfinite(T):
            T = self.trim
        return min(max(T, 0.0), self.v.max_thrust_n)


# ---------------------------------------------------------------------------------------
# Helpers
# ---------------------------------------------------------------------------------------


euler_zyx = q_to_euler_rows  # (N, 4) -> (N, 3) roll, pitch, yaw of (2.29); kept under its old name


def _attitude_error_deg(q_est: np.ndarray, q_true: np.ndarray) -> np.ndarray:
    d = np.abs(np.sum(q_est * q_true, axis=1)) / (np.linalg.norm(q_est, axis=1) * np.linalg.norm(q_true, axis=1))
    return np.degrees(2.0 * np.arccos(np.clip(d, -1.0, 1.0)))


def _build_controller(config: SimConfig):
    options = replace(config.options, mode=config.mode)
    if config.controller_factory is not None:
        return config.controller_factory(config.vehicle, options)
    from sitl_ctl.control.registry import build_controller

    return build_controller(config.controller, config.vehicle, config.preset, options)


def _build_wind(config: SimConfig, rng: np.random.Generator) -> WindModel:
    turb = None
    if config.turbulence and config.turbulence_intensity > 0:
        k = config.turbulence_intensity
        base = DrydenTurbulence.__dataclass_fields__["sigma_ned_m_s"].default
        turb = DrydenTurbulence(config.duration_s + 1.0, rng, tuple(k * s for s in base),
                                airspeed_m_s=max(float(np.linalg.norm(config.wind_ned_m_s)), 1.0))
    return WindModel(tuple(float(w) for w in config.wind_ned_m_s), tuple(config.gusts), turb)


class _Log:
    """Preallocated columns (no per-tick allocation); controller internals added on sight."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.cols: dict[str, np.ndarray] = {}
        self.skipped: set[str] = set()

    def col(self, key: str, shape: tuple[int, ...] = ()) -> np.ndarray:
        c = self.cols.get(key)
        if c is None:
            c = self.cols[key] = np.full((self.n,) + shape, np.nan)
        return c

    def internals(self, k: int, internals: Mapping[str, Any]) -> None:
        for key, val in internals.items():
            name = "ctl." + key
            c = self.cols.get(name)
            if c is None:
                if name in self.skipped:
                    continue
                try:
                    arr = np.asarray(val, dtype=float)
                except (TypeError, ValueError):
                    self.skipped.add(name)  # e.g. a 'reason' string: not an array
                    continue
                c = self.col(name, arr.shape)
            try:
                c[k] = val
            except (TypeError, ValueError):
                pass  # a value of another shape/type on this tick stays NaN

    def arrays(self, n_rows: int) -> dict[str, np.ndarray]:
        return {k: v[:n_rows].copy() for k, v in self.cols.items()}


# ---------------------------------------------------------------------------------------
# The run
# ---------------------------------------------------------------------------------------


def simulate(config: SimConfig, progress: Callable[[float], None] | None = None) -> SimResult:
    """Fly ``config`` offline. ``progress(fraction)`` is called about every 1 % of the run."""
    from sitl_ctl.control.reference import make_reference

    wall0 = time.perf_counter()
    # independent streams per random source, so turning one on does not change the others
    rng_wind, rng_sensors, rng_pilot = (np.random.default_rng(s)
                                        for s in np.random.SeedSequence(config.seed).spawn(3))
    reference = make_reference(config.reference, **dict(config.reference_kwargs))
    controller = _build_controller(config)
    wind = _build_wind(config, rng_wind)
    veh = config.vehicle

    ref0 = reference.sample(0.0)
    x0 = hover_state(np.asarray(ref0.p) + np.asarray(config.initial_offset_ned_m, dtype=float))
    x0[3:6] = ref0.v
    plant = Plant(config.plant_vehicle, x0)
    n_ticks = config.n_ticks
    dt_ctl = 1.0 / config.control_hz
    log = _Log(n_ticks + 1)
    pilot = PilotThrottle(veh, rng_pilot, dt_ctl) if config.thrust == "pilot" else None

    _warm_up(config, controller, plant, ref0)
    setup_s = time.perf_counter() - wall0
    if config.mode == "sampled":
        rows, reason = _run_sampled(config, plant, controller, reference, wind, pilot, log, rng_sensors, progress)
    else:
        rows, reason = _run_continuous(config, plant, controller, reference, wind, pilot, log, progress)
    wall = time.perf_counter() - wall0
    loop_wall = wall - setup_s

    arrays = log.arrays(rows)
    arrays["t_s"] = np.arange(rows) * dt_ctl
    arrays["euler_rad"] = euler_zyx(arrays["q"])
    arrays["true_euler_rad"] = euler_zyx(arrays["true_q"])
    # With the pilot on the throttle the altitude is not the controller's (the flights'
    # semi-automatic mode): score the horizontal position, report the altitude apart.
    manual_alt = config.thrust == "pilot"
    summary: dict[str, Any] = dict(metrics.tracking_summary(arrays, horizontal_only=manual_alt))
    summary["scored_axes"] = "NE" if manual_alt else "NED"
    if manual_alt and rows:
        dz = arrays["true_p_ned_m"][:, 2] - arrays["p_d"][:, 2]
        summary["altitude_rmse_m"] = float(np.sqrt(np.mean(dz**2))) if np.all(np.isfinite(dz)) else None
    if not reason and rows:
        # A vehicle that turned past 90 deg of tilt has lost control even if it found its
        # way back: R(Q)[2,2] = 1 - 2(q1^2 + q2^2) < 0 (2.30). The run goes on (it is logged),
        # but it counts as diverged.
        tq = arrays["true_q"]
        upside = np.nonzero(1.0 - 2.0 * (tq[:, 1] ** 2 + tq[:, 2] ** 2) < 0.0)[0]
        if len(upside):
            reason = f"tilt beyond 90 deg (lost control) at t = {arrays['t_s'][upside[0]]:.2f} s"
    if reason:
        summary["diverged"] = True
    summary["diverged_reason"] = reason
    if config.estimator != "truth" and rows:
        att = arrays["est.attitude_err_deg"]
        pos = arrays["est.position_err_m"]
        summary["attitude_error_rms_deg"] = float(np.sqrt(np.nanmean(att**2)))
        summary["position_estimate_rms_m"] = float(np.sqrt(np.nanmean(pos**2)))
    sim_s = (rows - 1) * dt_ctl if rows > 1 else 0.0
    summary.update({
        "simulated_s": sim_s,
        "wall_s": wall,  # everything: building the controller, loading compiled kernels, the loop
        "realtime_factor": (sim_s / wall) if wall > 0 else None,
        "setup_s": setup_s,
        "loop_realtime_factor": (sim_s / loop_wall) if loop_wall > 0 else None,  # the loop alone
        "mode": config.mode,
        "rate_hz": config.control_hz,
        "physics_hz": config.physics_hz if config.mode == "sampled" else None,
    })
    meta = {
        "source": "sitl_ctl.sim.closed_loop",
        "controller": config.controller if config.controller_factory is None else getattr(controller, "name", "custom"),
        "gains": config.preset,
        "trajectory": config.reference,
        "reference": repr(reference),
        "duration_s": config.duration_s,
        "mode": config.mode,
        "control_hz": config.control_hz,
        "physics_hz": config.physics_hz,
        "continuous_solver": config.continuous_solver if config.mode == "continuous" else None,
        "continuous_dt_s": config.continuous_dt_s if config.mode == "continuous" else None,
        "estimator": config.estimator,
        "estimator_in_loop": config.estimator_in_loop,
        "estimator_warmup_s": config.estimator_warmup_s if config.estimator != "truth" else None,
        "sensor_noise": config.sensor_noise,
        "thrust": config.thrust,
        "wind_ned_m_s": list(config.wind_ned_m_s),
        "gusts": [asdict(g) for g in config.gusts],
        "turbulence": config.turbulence,
        "inertia_change": list(config.inertia_change) if config.inertia_change else None,
        "options": asdict(config.options),
        "vehicle": asdict(veh),
        "plant_drag_n_s_m": config.plant_vehicle.linear_drag_n_s_m,
        "seed": config.seed,
        "motor_order": "FR, BL, FL, BR (ArduCopter QUAD/X)",
    }
    return SimResult(arrays, meta, summary)


def _warm_up(config: SimConfig, controller, plant: Plant, ref0) -> None:
    """Load the compiled kernels before the clock of the loop starts (all calls are pure)."""
    from sitl_ctl.model.dynamics import rk4_hold_pwm

    v = plant.vehicle
    mix_kernel(v.hover_pwm_set_us, 0.0, 0.0, 0.0, v.c_f_n_per_us, v.c_tau_nm_per_us, v.arm_l1_m, v.arm_l2_m,
               v.pwm_zero_thrust_us, v.pwm_min_us, v.pwm_max_us, np.empty(4))
    rk4_hold_pwm(plant.x, plant.motor_f_n, plant.motor_f_n, plant.A, 0.0, 1e-3, 1, v.mass_kg, v.g_m_s2,
                 plant.inertia, 0.0, np.zeros((1, 3)))
    try:  # ``law`` is the controller's pure kernel: calling it changes nothing
        controller.law(0.0, plant.state(), ref0, np.array(controller.theta, dtype=float),
                       plant.vehicle.weight_n if config.thrust == "pilot" else None)
    except Exception:  # noqa: BLE001 - a warm-up failure shows again, properly, in the loop
        pass
    if config.mode == "sampled" and config.estimator != "truth":
        # sensors -> estimator on scratch objects with their own generator, the plant held:
        # the fast path's compiled call and the record path's initialisation and GPS steps
        scratch = _Estimation(config, np.random.default_rng(0))
        scratch.advance(plant, np.zeros(4), np.zeros((1, 3)), 1.0 / config.physics_hz, -11, 0, 11, move=False)


def _inertia_step(config: SimConfig, rate_hz: float) -> int | None:
    """Index of the first step (at ``rate_hz``) at or after the inertia change."""
    if config.inertia_change is None:
        return None
    return int(math.ceil(config.inertia_change[0] * rate_hz - 1e-9))


def _log_tick(log: _Log, k: int, x: np.ndarray, accel: np.ndarray, state: VehicleState, ref, out, wind_now) -> None:
    c = log.col
    c("true_p_ned_m", (3,))[k] = x[0:3]
    c("true_v_ned_m_s", (3,))[k] = x[3:6]
    c("true_q", (4,))[k] = x[6:10]
    c("true_omega_rad_s", (3,))[k] = x[10:13]
    c("a_ned_m_s2", (3,))[k] = accel
    c("p_ned_m", (3,))[k] = state.p_ned_m
    c("v_ned_m_s", (3,))[k] = state.v_ned_m_s
    c("q", (4,))[k] = state.q
    c("omega_rad_s", (3,))[k] = state.omega_rad_s
    c("p_d", (3,))[k] = ref.p
    c("v_d", (3,))[k] = ref.v
    c("a_d", (3,))[k] = ref.a
    c("yaw_d_rad")[k] = ref.yaw_rad
    c("q_d", (4,))[k] = out.q_d
    c("mu_d_m_s2", (3,))[k] = out.mu_d_m_s2
    c("thrust_n")[k] = out.thrust_n
    c("torque_nm", (3,))[k] = out.torque_nm
    c("omega_cmd_rad_s", (3,))[k] = out.omega_cmd_rad_s
    c("wind_ned_m_s", (3,))[k] = wind_now
    log.internals(k, out.internals)


def _diverged(x: np.ndarray, p_d: np.ndarray, out) -> str | None:
    if not math.isfinite(float(x.sum())):  # a NaN or inf anywhere makes the sum non-finite
        return "non-finite plant state"
    if not (math.isfinite(out.thrust_n) and math.isfinite(float(out.torque_nm.sum()))):
        return "non-finite controller output"
    if out.internals.get("invalid_input", 0.0):
        # the controller refused its input (its safe output is level, zero torque): the
        # loop has already blown up even if the position error is still small
        return "controller rejected its input (state out of its domain)"
    err = math.sqrt((x[0] - p_d[0]) ** 2 + (x[1] - p_d[1]) ** 2 + (x[2] - p_d[2]) ** 2)
    if err > metrics.DIVERGENCE_POSITION_ERROR_M:
        return f"position error {err:.1f} m > {metrics.DIVERGENCE_POSITION_ERROR_M:g} m"
    return None


_NUMERIC_ERRORS = (FloatingPointError, ZeroDivisionError, OverflowError, np.linalg.LinAlgError)


class _Estimation:
    """Sensors (SensorModel) feeding the StateEstimator; the controller sees its state."""

    def __init__(self, config: SimConfig, rng: np.random.Generator) -> None:
        params = config.sensors if config.sensors is not None else sensors_mod.SensorParams()
        if not config.sensor_noise:
            params = params.noiseless()
        self.params = params
        self.sensors = sensors_mod.SensorModel(params, rng, config.vehicle.g_m_s2)
        self.estimator = _make_state_estimator(config, params)
        self._dispatch = {
            ImuSample: self.estimator.on_imu,
            MagSample: self.estimator.on_mag,
            GpsSample: self.estimator.on_gps,
            LocalPositionSample: self.estimator.on_local_position,
        }

        # The fast path (sensor_loop.advance_with_sensors) serves the ECF without
        # accelerometer compensation; anything else polls the record path step by step.
        self.fast = (self.estimator.kind.value == "ecf" and not self.estimator.params.accel_compensation
                     and not os.environ.get("SITL_CTL_SIM_RECORD_PATH"))
        self._raw = np.zeros(9)  # samples handed back by the fast path before initialisation

    def due(self, t: float) -> bool:
        s = self.sensors
        return s.imu_due(t) or s.mag_due(t) or s.gps_due(t)

    def poll(self, t: float, x: np.ndarray, accel: np.ndarray) -> None:
        """The record path at t: SensorModel.poll's samples into the StateEstimator."""
        if self.due(t):
            for sample in self.sensors.poll(t, x, accel):
                self._dispatch[type(sample)](sample)

    def advance(self, plant: Plant, f_cmd: np.ndarray, wind_seq: np.ndarray, dt: float, step0: int, j0: int,
                j1: int, move: bool = True) -> None:
        """Physics steps j0 < j <= j1 (instants (step0 + j) dt) with the sensors feeding the
        estimator at their own instants; ``move`` False holds the plant (the pre-roll).
        Fast path: whole stretches in one compiled call; Python only for GPS fixes and,
        before the ECF is initialised, to feed it the samples as records. Record path: the
        plant cut at every due instant and ``poll`` there."""
        if not self.fast:
            self._advance_record_path(plant, f_cmd, wind_seq, dt, step0, j0, j1, move)
            return
        sm, est = self.sensors, self.estimator
        ecf = est.ecf
        v = plant.vehicle
        x, motor_f, accel = plant.x, plant.motor_f_n, plant.accel_ned_m_s2
        # the packed states (arrays the objects own and update in place; looked up per call
        # in case one was replaced, e.g. by a reset)
        states = (sm.st, sm.C, sm.z, sm.z_ix, sm.hist, sm.hist_ix,
                  ecf.st, ecf.K, ecf.cnt, est._E, est._S_ring, est._S_ix, bool(est.params.gravity_aiding))
        raw = self._raw
        z, z_ix = sm.z, sm.z_ix
        j, pending = j0, False
        while True:
            need = min(z.size, 15 * (j1 - j) + 16)  # IMU + magnetometer at every step, at most
            if z.size - z_ix[0] < need:
                sm.ensure_normals(need)
            x, motor_f, accel, j, todo = advance_with_sensors(
                x, motor_f, accel, f_cmd, plant.A, v.motor_time_constant_s, dt, v.mass_kg, v.g_m_s2,
                plant.inertia, v.linear_drag_n_s_m, wind_seq, move, step0, j, j1, pending, raw, *states)
            if not todo:
                break
            pending = bool(todo & POOL_LOW)
            t = (step0 + j) * dt
            if todo & RAW_IMU:
                est.on_imu(ImuSample(t, raw[0:3].copy(), raw[3:6].copy()))
            if todo & RAW_MAG:
                est.on_mag(MagSample(t, raw[6:9].copy()))
            if todo & GPS_DUE:
                est.on_gps(sm.gps_fix(t))
        if move:
            plant.x, plant.motor_f_n, plant.accel_ned_m_s2 = x, motor_f, accel

    def _advance_record_path(self, plant, f_cmd, wind_seq, dt, step0, j0, j1, move) -> None:
        cuts = [j for j in range(j0 + 1, j1 + 1) if self.due((step0 + j) * dt)]
        if not cuts or cuts[-1] != j1:
            cuts.append(j1)
        ja = j0
        for jb in cuts:
            if move:
                plant.advance_thrusts(dt, f_cmd, wind_seq[ja:jb], jb - ja)
            self.poll((step0 + jb) * dt, plant.x, plant.accel_ned_m_s2)
            ja = jb

    def state(self, t: float) -> VehicleState:
        return self.estimator.state(t)


def _make_state_estimator(config: SimConfig, sensor_params):
    """StateEstimator (sitl_ctl.estimation.estimator) for ``config.estimator``, told the
    simulated world's magnetic field, gravity and home (what a user would configure)."""
    # the world's field: configured, or the WMM at home on the world's date (the estimator
    # evaluates the same model at the same home)
    field = sensor_params.mag_field_ned_gauss
    params = EstimatorParams(ecf=EcfParams(mag_field_ned=tuple(field) if field is not None else None,
                                           g_m_s2=config.vehicle.g_m_s2), mag_year=sensor_params.mag_year)
    return StateEstimator(config.estimator, params, home=sensor_params.home)


def _run_sampled(config, plant, controller, reference, wind, pilot, log, rng_sensors, progress):
    veh = config.vehicle
    n_ticks, n_sub = config.n_ticks, config.substeps
    dt_ctl = 1.0 / config.control_hz
    dt_phys = 1.0 / config.physics_hz
    est = _Estimation(config, rng_sensors) if config.estimator != "truth" else None
    # wind held over each physics step, precomputed for the whole run
    if wind.is_calm:
        wind_all = None
        wind_zero = np.zeros((n_sub, 3))
    else:
        wind_all = wind.sample(np.arange(n_ticks * n_sub + 1) * dt_phys)
    k_inertia = _inertia_step(config, config.physics_hz)
    mix_args = (veh.c_f_n_per_us, veh.c_tau_nm_per_us, veh.arm_l1_m, veh.arm_l2_m,
                veh.pwm_zero_thrust_us, veh.pwm_min_us, veh.pwm_max_us)
    c_f, pwm0 = veh.c_f_n_per_us, veh.pwm_zero_thrust_us
    pwm_log = log.col("pwm_us", (4,))
    sat_log = log.col("saturated")
    true_T = log.col("true_thrust_n")
    true_tau = log.col("true_torque_nm", (3,))
    thrust_pilot = log.col("thrust_pilot_n") if pilot is not None else None
    inertia_log = log.col("true_inertia_kg_m2", (3,))
    est_att = log.col("est.attitude_err_deg") if est is not None else None
    est_q_all = np.full((log.n, 4), np.nan) if est is not None else None
    est_pos = log.col("est.position_err_m") if est is not None else None
    est_p = log.col("est.p_ned_m", (3,)) if est is not None and not config.estimator_in_loop else None
    est_q = log.col("est.q", (4,)) if est is not None and not config.estimator_in_loop else None
    A = plant.A
    step_k = 0  # physics steps done
    every = max(1, n_ticks // 100)
    reason = None
    rows = 0
    if est is not None:
        # Pre-roll: the vehicle hovers at x0 for estimator_warmup_s before t = 0 while the
        # sensors feed the estimator (one waits for the estimate to settle before engaging a
        # controller in flight too); then the run starts with a settled filter.
        n_pre = int(round(config.estimator_warmup_s * config.physics_hz))
        est.advance(plant, np.zeros(4), np.zeros((1, 3)), dt_phys, -n_pre - 1, 0, n_pre + 1, move=False)
    first = True
    for k in range(n_ticks + 1):
        t = k * dt_ctl
        x = plant.x
        est_state = None if est is None else est.state(t)
        state = est_state if est_state is not None and config.estimator_in_loop else plant.state()
        ref = reference.sample(t)
        thrust_given = None
        if pilot is not None:
            thrust_given = pilot.thrust(-x[2], -x[5], -ref.p[2])
            thrust_pilot[k] = thrust_given
        try:
            if first:
                controller.reset(state, ref)
                first = False
            out = controller.step(t, state, ref, dt_ctl, thrust_given)
        except _NUMERIC_ERRORS as exc:
            reason = f"controller raised {type(exc).__name__}: {exc}"
            break
        wind_now = wind_zero[0] if wind_all is None else wind_all[step_k]
        _log_tick(log, k, x, plant.accel_ned_m_s2, state, ref, out, wind_now)
        inertia_log[k] = plant.inertia
        if est is not None:
            est_q_all[k] = est_state.q  # attitude errors: after the loop, vectorised
            p_est = est_state.p_ned_m
            d0, d1, d2 = p_est[0] - x[0], p_est[1] - x[1], p_est[2] - x[2]
            est_pos[k] = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            if not config.estimator_in_loop:
                est_p[k] = est_state.p_ned_m
                est_q[k] = est_state.q
        # mixer (G.7)-(G.10) with the saturation policy, PWMs straight into the log
        pwm = pwm_log[k]
        thrust = float(out.thrust_n)
        tau = out.torque_nm
        flags = mix_kernel(pwm0 + thrust / c_f, float(tau[0]), float(tau[1]), float(tau[2]), *mix_args, pwm)
        sat_log[k] = 1.0 if flags else 0.0
        w = A @ ((pwm - pwm0) * c_f)  # the wrench the motors are asked for (G.1)-(G.6)
        true_T[k] = w[0]
        true_tau[k] = w[1:]
        rows = k + 1
        reason = _diverged(x, ref.p, out)
        if reason or k == n_ticks:
            break
        # plant: n_sub RK4 steps with the PWMs held (the mixer kept them inside the ESC range)
        f_cmd = (pwm - pwm0) * c_f  # (G.5)
        ws = wind_zero if wind_all is None else wind_all[step_k:step_k + n_sub]
        # the inertia change (4.4) happens at the start of physics step k_inertia
        pieces = [(0, n_sub)]
        if k_inertia is not None and step_k <= k_inertia < step_k + n_sub:
            ji = k_inertia - step_k
            pieces = [(0, ji), (ji, n_sub)] if ji > 0 else [(0, n_sub)]
        for j0, j1 in pieces:
            if k_inertia is not None and step_k + j0 == k_inertia:
                plant.set_inertia(config.inertia_change[1:])
            if est is None:
                plant.advance_thrusts(dt_phys, f_cmd, ws[j0:j1], j1 - j0)
            else:  # sensors sample the state of their own instants, then feed the estimator
                est.advance(plant, f_cmd, ws, dt_phys, step_k, j0, j1)
        step_k += n_sub
        plant.t_s = step_k * dt_phys  # no accumulated rounding in the plant's clock
        if progress is not None and k % every == 0:
            progress(k / n_ticks)
    if est is not None:
        est_att[:] = _attitude_error_deg(est_q_all, log.col("true_q", (4,)))
    if progress is not None:
        progress(1.0)
    return rows, reason


def _run_continuous(config, plant, controller, reference, wind, pilot, log, progress):
    """Controller law at every stage; z = [x, theta] integrated together."""
    veh = config.plant_vehicle
    n_ticks = config.n_ticks
    dt_ctl = 1.0 / config.control_hz
    theta0 = np.array(controller.theta, dtype=float).ravel()
    n_th = theta0.size
    z = np.concatenate([plant.x, theta0])
    inertia = plant.inertia.copy()
    m, g, drag = veh.mass_kg, veh.g_m_s2, veh.linear_drag_n_s_m
    adapt = config.options.adapt
    calm = wind.is_calm
    zero3 = np.zeros(3)
    mix_args = (veh.c_f_n_per_us, veh.c_tau_nm_per_us, veh.arm_l1_m, veh.arm_l2_m,
                veh.pwm_zero_thrust_us, veh.pwm_min_us, veh.pwm_max_us)
    pwm_log = log.col("pwm_us", (4,))
    sat_log = log.col("saturated")
    thrust_pilot = log.col("thrust_pilot_n") if pilot is not None else None
    inertia_log = log.col("true_inertia_kg_m2", (3,))
    theta_log = log.col("ctl.theta", (n_th,)) if n_th else None
    t_change = config.inertia_change[0] if config.inertia_change is not None else math.inf
    changed = False if config.inertia_change is not None else None  # None: no change scheduled
    thrust_given: list[float | None] = [None]

    def rhs(t, zz):
        x = zz[:13]
        state = VehicleState(t, x[0:3].copy(), x[3:6].copy(), x[6:10] / math.sqrt(float(x[6:10] @ x[6:10])),
                             x[10:13].copy())
        ref = reference.sample(t)
        out, theta_dot = controller.law(t, state, ref, zz[13:].copy(), thrust_given[0])
        w = zero3 if calm else wind.at(t)
        xd = _deriv(x, float(out.thrust_n), out.torque_nm, m, g, inertia, drag, w)
        dz = np.empty_like(zz)
        dz[:13] = xd
        if n_th:
            dz[13:] = theta_dot if adapt else 0.0
        return dz, out, state, ref

    from sitl_ctl.model.dynamics import derivative as _deriv

    steps_per_tick = max(1, int(math.ceil(dt_ctl / config.continuous_dt_s - 1e-9)))
    h = dt_ctl / steps_per_tick  # divides the log period exactly (never larger than asked)
    every = max(1, n_ticks // 100)
    reason = None
    rows = 0
    controller.reset(plant.state(), reference.sample(0.0))
    for k in range(n_ticks + 1):
        t = k * dt_ctl
        if changed is False and t >= t_change - 1e-12:
            inertia = np.array(config.inertia_change[1:], dtype=float)
            changed = True
        x = z[:13]
        if pilot is not None:
            thrust_given[0] = pilot.thrust(-x[2], -x[5], -reference.sample(t).p[2])
            thrust_pilot[k] = thrust_given[0]
        try:
            dz, out, state, ref = rhs(t, z)
        except _NUMERIC_ERRORS as exc:
            reason = f"controller raised {type(exc).__name__}: {exc}"
            break
        wind_now = zero3 if calm else wind.at(t)
        _log_tick(log, k, x, dz[3:6], state, ref, out, wind_now)
        inertia_log[k] = inertia
        if n_th:
            theta_log[k] = z[13:]
        tau = out.torque_nm
        flags = mix_kernel(veh.pwm_zero_thrust_us + float(out.thrust_n) / veh.c_f_n_per_us,
                           float(tau[0]), float(tau[1]), float(tau[2]), *mix_args, pwm_log[k])
        sat_log[k] = 1.0 if flags else 0.0  # what the mixer would have done; not applied
        rows = k + 1
        reason = _diverged(x, ref.p, out)
        if reason or k == n_ticks:
            break
        try:
            if config.continuous_solver == "rk4":
                for i in range(steps_per_tick):
                    ti = t + i * h
                    if i and changed is False and ti >= t_change - 1e-12:  # 4.4's jump, on the RK4 grid
                        inertia = np.array(config.inertia_change[1:], dtype=float)
                        changed = True
                    k1 = dz if i == 0 else rhs(ti, z)[0]
                    k2 = rhs(ti + 0.5 * h, z + 0.5 * h * k1)[0]
                    k3 = rhs(ti + 0.5 * h, z + 0.5 * h * k2)[0]
                    k4 = rhs(ti + h, z + h * k3)[0]
                    z = z + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
                    z[6:10] /= math.sqrt(float(z[6:10] @ z[6:10]))
                    if n_th:
                        z[13:] = controller.project(z[13:])
                    if not np.all(np.isfinite(z)):
                        break
            else:
                from sitl_ctl.extras import load

                solve_ivp = load("scipy.integrate", f"the {config.continuous_solver} solver").solve_ivp

                pieces = [(t, t + dt_ctl)]
                if changed is False and t < t_change < t + dt_ctl:  # restart the solver at the jump
                    pieces = [(t, t_change), (t_change, t + dt_ctl)]
                ok = True
                for j, (ta, tb) in enumerate(pieces):
                    if j:
                        inertia = np.array(config.inertia_change[1:], dtype=float)
                        changed = True
                    sol = solve_ivp(lambda tt, zz: rhs(tt, zz)[0], (ta, tb), z,
                                    method=config.continuous_solver, rtol=config.continuous_rtol,
                                    atol=config.continuous_atol)
                    if not sol.success:
                        reason = f"solver {config.continuous_solver} failed: {sol.message}"
                        ok = False
                        break
                    z = sol.y[:, -1].copy()
                if not ok:
                    break
                z[6:10] /= math.sqrt(float(z[6:10] @ z[6:10]))
                if n_th:
                    z[13:] = controller.project(z[13:])
        except _NUMERIC_ERRORS as exc:
            reason = f"controller raised {type(exc).__name__}: {exc}"
            break
        if n_th:  # the controller's own theta follows the integrated one (for its logs)
            try:
                controller.theta = z[13:].copy()
            except AttributeError:
                pass
        if progress is not None and k % every == 0:
            progress(k / n_ticks)
    plant.x = z[:13].copy()
    if progress is not None:
        progress(1.0)
    return rows, reason
