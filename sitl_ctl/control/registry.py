"""The names a user can choose: controllers (with their gain presets) and trajectories.

Every command's ``--controller`` and ``--trajectory`` choices are built from the Enums here
(``sitl_ctl.cli_options``), so ``fly``, ``simulate``, ``compare`` and ``replay`` offer the
same lists. Choosing is an Enum and a table, no if/elif chains.

A preset is a TOML file in ``sitl_ctl/data/gains/`` (or any path) with

    controller = "two-step"            # which law it is for
    description = "..."                # one line: where the numbers come from
    [gains]                            # the law's Gains dataclass keys, nothing else

Each controller module exposes ``build(vehicle, gains: Mapping, options: ControllerOptions)``.
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Mapping

from sitl_ctl.contracts import Controller
from sitl_ctl.model.params import VehicleParams
from sitl_ctl.params import ParamError, packaged_data, read_packaged_toml, read_toml


class ControllerKind(str, Enum):
    FOUR_STEP = "four-step"  # 4.2: NN backstepping with adaptive inertia
    TWO_STEP = "two-step"  # 4.3: adaptive backstepping, saturated errors
    CASCADE = "cascade"  # baseline: ArduPilot-style P/PID cascade
    SE3 = "se3"  # baseline: Lee, Leok & McClamroch, CDC 2010


DEFAULT_CONTROLLER = ControllerKind.TWO_STEP


def controller_names() -> tuple[str, ...]:
    return tuple(k.value for k in ControllerKind)


class TrajectoryKind(str, Enum):
    """Where the set-point comes from: an analytic reference (control.reference) or the pilot."""

    HOVER = "hover"
    STEP = "step"
    CIRCLE = "circle"
    FIGURE8 = "figure8"
    WAYPOINTS = "waypoints"
    STICKS = "sticks"  # the pilot's sticks integrated into the set-point (control.stick_reference)


# Other names a user may type for a kind.
TRAJECTORY_ALIASES: dict[str, TrajectoryKind] = {"pilot": TrajectoryKind.STICKS}

# Kinds that need the pilot's RC sticks, which only a flight (or its replay) has.
NEEDS_RC: frozenset[TrajectoryKind] = frozenset({TrajectoryKind.STICKS})


def trajectory_kind(name: "TrajectoryKind | str") -> TrajectoryKind:
    """The kind a trajectory name (or alias) stands for; ValueError naming the choices."""
    if isinstance(name, TrajectoryKind):
        return name
    kind = TRAJECTORY_ALIASES.get(name)
    if kind is not None:
        return kind
    try:
        return TrajectoryKind(name)
    except ValueError:
        raise ValueError(f"unknown trajectory {name!r}; choose one of {', '.join(trajectory_names())}") from None


def trajectory_names(rc: bool = True) -> tuple[str, ...]:
    """Every name a user may give (aliases after their kind); ``rc=False`` leaves out the kinds
    that need the pilot's sticks (an offline simulation has none)."""
    out = []
    for kind in TrajectoryKind:
        if not rc and kind in NEEDS_RC:
            continue
        out.append(kind.value)
        out.extend(a for a, k in TRAJECTORY_ALIASES.items() if k is kind)
    return tuple(out)


class YawMode(str, Enum):
    THESIS = "thesis"  # q_d3 = 0 (App. C): heading not controlled
    SETPOINT = "setpoint"  # track ReferenceSample.yaw_rad (an extension)


class Derivatives(str, Enum):
    EXACT = "exact"  # along the model
    FILTERED = "filtered"  # numerical, for flight data


class OutputMode(str, Enum):
    """What the session sends the autopilot (runtime/outputs.py encodes each)."""

    ANGLES = "angles"  # RC override of the sticks: the autopilot's attitude loop flies Q_d
    RATES = "rates"  # SET_ATTITUDE_TARGET body rates and thrust
    MOTORS = "motors"  # RC override passed through to the ESCs: the App. G PWMs


class LoopMode(str, Enum):
    SAMPLED = "sampled"  # the controller at its rate, zero-order hold (every real flight)
    CONTINUOUS = "continuous"  # at every integrator stage, adaptive states with the plant (chapter 4)


def choices(enum: type[Enum]) -> tuple[str, ...]:
    """An Enum's values, for a click.Choice."""
    return tuple(e.value for e in enum)


@dataclass(frozen=True, slots=True)
class ControllerOptions:
    """Choices that are not gains: how the law is run, not how hard it pushes.

    The three named choices are checked here, once, against their Enums (and stored as
    their plain string values); every controller can rely on them.
    """

    adapt: bool = True  # False freezes every adaptive estimate at its initial value (--no-adapt)
    yaw_mode: str = YawMode.THESIS.value  # YawMode
    max_tilt_deg: float = 45.0  # like ArduPilot's ANGLE_MAX (4500 cdeg default)
    derivatives: str = Derivatives.EXACT.value  # Derivatives
    mode: str = LoopMode.SAMPLED.value  # LoopMode

    def __post_init__(self) -> None:
        for name, enum in (("yaw_mode", YawMode), ("derivatives", Derivatives), ("mode", LoopMode)):
            value = getattr(self, name)
            try:
                object.__setattr__(self, name, enum(value).value)
            except ValueError:
                raise ParamError(f"{name} must be one of {', '.join(choices(enum))}, got {value!r}") from None


# kind -> "module:function" building it; default preset per kind.
_FACTORIES: dict[ControllerKind, str] = {}
DEFAULT_PRESET: dict[ControllerKind, str] = {}


def register(kind: ControllerKind, factory: str, default_preset: str) -> None:
    _FACTORIES[kind] = factory
    DEFAULT_PRESET[kind] = default_preset


# (kind, output) -> the preset ``fly`` uses there when none is given. The rates output hands
# omega_alpha to the autopilot's own rate loop, whose yaw axis is slow: the four-step
# preset's yaw attitude gain (K3 yaw) is lowered for it (4step-rates.toml says why).
OUTPUT_PRESET: dict[tuple[ControllerKind, str], str] = {
    (ControllerKind.FOUR_STEP, "rates"): "4step-rates",
}


def output_preset(kind: ControllerKind | str, output: str) -> str | None:
    """The preset a controller flies with by default in this output mode (angles, rates,
    motors) when it differs from its DEFAULT_PRESET, else None."""
    return OUTPUT_PRESET.get((ControllerKind(kind), output))


def packaged_presets() -> list[str]:
    folder = packaged_data() / "gains"
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


def load_preset(name_or_path: str) -> tuple[ControllerKind, dict, str]:
    """(kind, gains table, description) of a packaged preset name or a TOML path."""
    if name_or_path.endswith(".toml") or Path(name_or_path).exists():
        data, where = read_toml(name_or_path), name_or_path
    elif name_or_path in packaged_presets():
        data, where = read_packaged_toml(f"gains/{name_or_path}.toml"), name_or_path
    else:
        raise ParamError(f"unknown gain preset {name_or_path!r}; packaged: {', '.join(packaged_presets())}")
    unknown = sorted(set(data) - {"controller", "description", "gains"})
    if unknown:
        raise ParamError(f"{where}: unrecognized key(s) {', '.join(map(repr, unknown))} (known: controller, description, gains)")
    try:
        kind = ControllerKind(data.get("controller", ""))
    except ValueError:
        raise ParamError(f"{where}: 'controller' must be one of {[k.value for k in ControllerKind]}") from None
    return kind, dict(data.get("gains", {})), str(data.get("description", ""))


def build_controller(kind: ControllerKind | str, vehicle: VehicleParams, preset: str | None = None,
                     options: ControllerOptions = ControllerOptions(),
                     overrides: Mapping | None = None) -> Controller:
    kind = ControllerKind(kind)
    _ensure_registered(kind)
    if kind not in _FACTORIES:
        raise ParamError(f"controller {kind.value!r} is not available")
    preset = preset or DEFAULT_PRESET[kind]
    preset_kind, gains, _ = load_preset(preset)
    if preset_kind is not kind:
        raise ParamError(f"preset {preset!r} is for the {preset_kind.value} controller, not {kind.value}")
    gains.update(overrides or {})
    module, attr = _FACTORIES[kind].split(":")
    return getattr(importlib.import_module(module), attr)(vehicle, gains, options)


# The module of each controller, which registers it (factory, default preset) on import.
_MODULES: dict[ControllerKind, str] = {
    ControllerKind.TWO_STEP: "sitl_ctl.control.two_step",
    ControllerKind.FOUR_STEP: "sitl_ctl.control.four_step",
    ControllerKind.CASCADE: "sitl_ctl.control.cascade",
    ControllerKind.SE3: "sitl_ctl.control.se3",
}


def _ensure_registered(kind: ControllerKind | None = None) -> None:
    """Import the controller modules (each registers itself): only ``kind``'s when given,
    so that building one controller does not pay for importing the other three."""
    for mod in ([_MODULES[kind]] if kind in _MODULES else _MODULES.values()):
        try:
            importlib.import_module(mod)
        except ModuleNotFoundError as exc:
            if exc.name != mod:
                raise
