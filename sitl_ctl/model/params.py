"""Vehicle parameters: a frozen dataclass loaded from TOML, every number with its source."""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sitl_ctl.params import ParamError, from_mapping, read_packaged_toml, read_toml, require


@dataclass(frozen=True, slots=True)
class VehicleParams:
    """The QAV250 of the thesis unless a TOML file says otherwise (see data/qav250.toml)."""

    name: str = "qav250"
    mass_kg: float = 0.526  # Table 2.1
    g_m_s2: float = 9.81  # Table 2.1
    # Section 4.4's simulation inertia. Table 2.1 prints (0.0113, 0.0085, 0.0122); (2.10)
    # applied to its own frequencies gives (0.00851, 0.01308, 0.01224): docs/thesis-notes.md.
    inertia_kg_m2: tuple[float, float, float] = (6.47e-3, 6.47e-3, 12.75e-3)
    # App. G: l1 = half the FL-FR distance, l2 = half the FL-BL distance. Not given in the
    # thesis; a 250 mm-diagonal X frame has l1 = l2 = 0.25 / (2 sqrt 2) = 0.0884 m.
    arm_l1_m: float = 0.0884
    arm_l2_m: float = 0.0884
    # (G.5): F = (P - 1100) c_F with c_F = g / 1454.5 N/us; (G.6): tau = (P - 1100) c_tau.
    pwm_zero_thrust_us: float = 1100.0
    c_f_n_per_us: float = 9.81 / 1454.5
    c_tau_nm_per_us: float = 8.375e-5
    # ESC command range. The thesis gives none; 1100 is (G.5)'s zero-thrust point, 1900 a
    # usual MOT_PWM_MAX-like top (5.4 N per motor with (G.5): thrust/weight 4.2).
    pwm_min_us: float = 1100.0
    pwm_max_us: float = 1900.0
    # First-order motor lag (s); 0 = instantaneous, as the thesis's model (4.1)-(4.4).
    motor_time_constant_s: float = 0.0
    # Linear translational drag (N per m/s of airspeed); 0 = the thesis's model (4.2).
    linear_drag_n_s_m: float = 0.0

    def __post_init__(self) -> None:
        require(bool(self.name), "name must not be empty")
        require(self.mass_kg > 0 and math.isfinite(self.mass_kg), f"mass_kg must be > 0, got {self.mass_kg}")
        require(self.g_m_s2 > 0, f"g_m_s2 must be > 0, got {self.g_m_s2}")
        require(len(self.inertia_kg_m2) == 3, "inertia_kg_m2 needs three values (Ix, Iy, Iz)")
        require(all(i > 0 and math.isfinite(i) for i in self.inertia_kg_m2),
                f"inertia_kg_m2 must be positive, got {self.inertia_kg_m2}")
        require(self.arm_l1_m > 0 and self.arm_l2_m > 0, "arm lengths must be > 0")
        require(self.c_f_n_per_us > 0 and self.c_tau_nm_per_us > 0, "c_F and c_tau must be > 0")
        require(self.pwm_min_us >= self.pwm_zero_thrust_us,
                "pwm_min_us below the zero-thrust point would ask (G.5) for negative thrust")
        require(self.pwm_max_us > self.pwm_min_us, "pwm_max_us must exceed pwm_min_us")
        require(self.motor_time_constant_s >= 0, "motor_time_constant_s must be >= 0")
        require(self.linear_drag_n_s_m >= 0, "linear_drag_n_s_m must be >= 0")
        require(self.max_thrust_n > self.weight_n, "the motors cannot lift the vehicle")

    # Derived numbers ---------------------------------------------------------------
    @property
    def inertia(self) -> np.ndarray:
        return np.array(self.inertia_kg_m2, dtype=float)

    @property
    def weight_n(self) -> float:
        return self.mass_kg * self.g_m_s2

    @property
    def max_thrust_n(self) -> float:
        return 4.0 * (self.pwm_max_us - self.pwm_zero_thrust_us) * self.c_f_n_per_us

    @property
    def hover_pwm_set_us(self) -> float:
        """P_set of (G.7)-(G.10) at hover: F_set = (P_set - 1100) c_F = m g (about 1865 us)."""
        return self.pwm_zero_thrust_us + self.weight_n / self.c_f_n_per_us

    def with_inertia(self, inertia_kg_m2) -> "VehicleParams":
        from dataclasses import replace

        return replace(self, inertia_kg_m2=tuple(float(v) for v in inertia_kg_m2))


PACKAGED_VEHICLES = ("qav250", "arducopter-sitl-x")  # sitl_ctl/data/<name>.toml


def load_vehicle(source: str | Path | None = None) -> VehicleParams:
    """A packaged vehicle by name (``None`` = ``"qav250"``, the thesis's; ``"arducopter-sitl-x"``,
    ArduPilot's SITL quad X), or a TOML file of VehicleParams keys."""
    if source is None or str(source) in PACKAGED_VEHICLES:
        name = "qav250" if source is None else str(source)
        return from_mapping(VehicleParams, read_packaged_toml(f"{name}.toml"), f"{name}.toml")
    path = Path(source)
    if not path.exists():
        raise ParamError(f"{source}: no such vehicle file (or one of {', '.join(PACKAGED_VEHICLES)})")
    return from_mapping(VehicleParams, read_toml(path), str(path))
