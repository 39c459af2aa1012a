"""A sweep study: which runs to fly, from a small TOML file or the command's options.

    controllers = ["two-step", "cascade"]   # default: all four
    presets = ["2step-sampled"]             # gain presets; each goes with its own controller
    duration_s = 10.0                       # simulated seconds per run
    mode = "sampled"                        # optional: how the controllers run

    [grid]                                  # every combination of these (a scalar: one value)
    task = "hover"
    wind_m_s = [0.0, 2.5, 5.0]
    inertia_scale = [1.0, 2.0, 3.0]
    seed = [0, 1]

    [random]                                # Monte-Carlo: `samples` draws, from `seed`
    samples = 20
    seed = 0
    mass_scale = {uniform = [0.8, 1.2]}     # also loguniform = [lo, hi], normal = [mean, std],
    gusts = {choice = [0.0, 1.0]}           # choice = [values...]

    [plot]
    x = "wind_m_s"                          # the heat-maps' axes (default: the first two
    y = "inertia_scale"                     # parameters that vary)
    bins = 6                                # per axis, for parameters with many values

The runs are grid x samples x arms, an *arm* being a controller with one of its presets (a
controller none of the listed presets is for flies its default preset). Every arm flies the
same scenarios, the Monte-Carlo draws included (common random numbers: the draws come from
the study's random seed alone), so the arms are compared like for like. Each run's simulator
seed is the grid's ``seed`` (default 0) plus, in a Monte-Carlo study, the sample's index.

Unknown keys, unknown parameters and values out of range are errors naming the key.
"""
from __future__ import annotations

import itertools
import math
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from sitl_ctl.params import ParamError, read_toml

PHYSICS_HZ = 1000.0  # the simulator's default physics rate: a control rate must divide it
TASK_NAMES = ("hover", "circle", "figure8")
ESTIMATORS = ("truth", "ecf")


@dataclass(frozen=True)
class Scenario:
    """Every scenario input of one run: what the plant and its world do, which the
    controller is not told (except ``rate_hz``, ``estimator`` and ``adapt``, how it runs)."""

    task: str = "hover"  # compare's references: hover, circle (R 1 m, 1 rad/s), figure8
    wind_m_s: float = 0.0  # steady wind, air moving north (+N)
    gusts: float = 0.0  # the four-step flight's two 1-cosine gusts (4, 5 m/s) times this; 0: none
    turbulence: float = 0.0  # Dryden-like light turbulence, sigmas times this; 0: none
    inertia_scale: float = 1.0  # plant inertia / nominal, from t = 0
    mass_scale: float = 1.0  # plant mass / nominal, from t = 0
    initial_error_m: float = 0.0  # start this far north of P_d(0)
    sensor_noise: float = 1.0  # every sensor noise (not bias) times this; needs estimator = "ecf"
    estimator: str = "truth"  # truth: the controller sees the true state; ecf: sensors + filter
    rate_hz: float = 100.0  # control rate (sampled mode); must divide the 1000 Hz physics rate
    drag_n_s_m: float = 0.1  # plant's linear drag, N per m/s of airspeed (compare's value)
    adapt: bool = True  # False freezes the adaptive estimates (section 4.4's comparison)
    seed: int = 0  # the simulator's random generators

    def __post_init__(self) -> None:
        _need(self.task in TASK_NAMES, "task", f"must be one of {', '.join(TASK_NAMES)}, got {self.task!r}")
        _need(self.estimator in ESTIMATORS, "estimator",
              f"must be one of {', '.join(ESTIMATORS)}, got {self.estimator!r}")
        for name in ("wind_m_s", "gusts", "turbulence", "initial_error_m", "sensor_noise", "drag_n_s_m"):
            v = getattr(self, name)
            _need(math.isfinite(v) and (v >= 0 or name in ("wind_m_s", "initial_error_m")), name,
                  f"must be a finite number{'' if name in ('wind_m_s', 'initial_error_m') else ' >= 0'}, got {v}")
        for name in ("inertia_scale", "mass_scale", "rate_hz"):
            v = getattr(self, name)
            _need(math.isfinite(v) and v > 0, name, f"must be > 0, got {v}")
        ratio = PHYSICS_HZ / self.rate_hz
        _need(abs(ratio - round(ratio)) < 1e-9, "rate_hz",
              f"{self.rate_hz:g} Hz does not divide the {PHYSICS_HZ:g} Hz physics rate")
        _need(self.sensor_noise == 1.0 or self.estimator == "ecf", "sensor_noise",
              "acts through the sensors and the filter: set estimator = \"ecf\" with it")

    def differences(self) -> str:
        """The parameters that differ from the defaults, as ``name=value, ...``."""
        d = Scenario()
        return ", ".join(f"{f.name}={getattr(self, f.name)!r}" for f in fields(Scenario)
                         if getattr(self, f.name) != getattr(d, f.name)) or "the defaults"


PARAMS: tuple[str, ...] = tuple(f.name for f in fields(Scenario))
_TYPES: dict[str, type] = {f.name: type(f.default) for f in fields(Scenario)}


def _need(cond: bool, name: str, msg: str) -> None:
    if not cond:
        raise ParamError(f"{name}: {msg}")


PARAM_MEANING: dict[str, str] = {
    "task": "reference: hover, circle (R 1 m at 1 rad/s), figure8 (1.5 x 0.75 m, 0.8 rad/s)",
    "wind_m_s": "steady wind, m/s, air moving north",
    "gusts": "the flight's two 1-cosine gusts (4, 5 m/s) times this (0: none)",
    "turbulence": "Dryden-like light turbulence, sigmas times this (0: none)",
    "inertia_scale": "plant inertia / nominal (the controller is told the nominal)",
    "mass_scale": "plant mass / nominal (the controller is told the nominal)",
    "initial_error_m": "initial position error, m, north of the reference",
    "sensor_noise": "sensor noise times this (with estimator = ecf)",
    "estimator": "truth, or ecf (sensor models + complementary filter in the loop)",
    "rate_hz": "control rate, Hz (divides 1000)",
    "drag_n_s_m": "plant's linear drag, N per m/s of airspeed (the wind acts through it)",
    "adapt": "true/false: adaptive estimates on or frozen",
    "seed": "seed of the simulator's random generators",
}


def param_help() -> list[tuple[str, str, str]]:
    """(name, default, meaning) of every parameter (``sitl-ctl sweep --list-params``)."""
    return [(n, repr(getattr(Scenario(), n)).lower(), PARAM_MEANING[n]) for n in PARAMS]


def coerce(name: str, value: Any, where: str = "") -> Any:
    """``value`` as parameter ``name``'s type, or a ParamError naming it."""
    if name not in _TYPES:
        raise ParamError(f"{where}unknown parameter {name!r} (known: {', '.join(PARAMS)})")
    kind = _TYPES[name]
    ok = (isinstance(value, bool) if kind is bool else
          isinstance(value, int) and not isinstance(value, bool) if kind is int else
          isinstance(value, (int, float)) and not isinstance(value, bool) if kind is float else
          isinstance(value, str))
    if not ok:
        raise ParamError(f"{where}{name}: expected {kind.__name__}, got {value!r}")
    return float(value) if kind is float else value


def parse_value(name: str, text: str) -> Any:
    """One value of parameter ``name`` from the command line's text."""
    if name not in _TYPES:
        raise ParamError(f"unknown parameter {name!r} (known: {', '.join(PARAMS)})")
    kind = _TYPES[name]
    text = text.strip()
    try:
        if kind is bool:
            if text.lower() not in ("true", "false", "1", "0", "yes", "no"):
                raise ValueError
            return text.lower() in ("true", "1", "yes")
        return kind(text)
    except ValueError:
        raise ParamError(f"{name}: {text!r} is not a {kind.__name__}") from None


@dataclass(frozen=True)
class Distribution:
    """A Monte-Carlo parameter's law: uniform [lo, hi], loguniform [lo, hi], normal
    [mean, std] (numbers), or choice [values] (any type)."""

    kind: str
    args: tuple

    KINDS = ("uniform", "loguniform", "normal", "choice")

    def draw(self, rng: np.random.Generator) -> Any:
        a = self.args
        if self.kind == "uniform":
            return float(rng.uniform(a[0], a[1]))
        if self.kind == "loguniform":
            return float(math.exp(rng.uniform(math.log(a[0]), math.log(a[1]))))
        if self.kind == "normal":
            return float(rng.normal(a[0], a[1]))
        return a[int(rng.integers(len(a)))]

    @classmethod
    def parse(cls, name: str, spec: Any, where: str = "") -> "Distribution":
        if not (isinstance(spec, Mapping) and len(spec) == 1):
            raise ParamError(f"{where}{name}: a law is one of {{uniform|loguniform|normal|choice = [...]}}, got {spec!r}")
        (kind, args), = spec.items()
        if kind not in cls.KINDS:
            raise ParamError(f"{where}{name}: unknown law {kind!r} (known: {', '.join(cls.KINDS)})")
        if not isinstance(args, (list, tuple)) or not args:
            raise ParamError(f"{where}{name}.{kind}: expected a list, got {args!r}")
        if kind == "choice":
            return cls(kind, tuple(coerce(name, v, where) for v in args))
        if _TYPES[name] is not float:
            raise ParamError(f"{where}{name}: a {_TYPES[name].__name__} parameter takes choice = [...], not {kind}")
        if len(args) != 2 or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                                     for v in args):
            raise ParamError(f"{where}{name}.{kind}: expected two finite numbers, got {list(args)}")
        lo, hi = float(args[0]), float(args[1])
        if kind in ("uniform", "loguniform") and not lo < hi:
            raise ParamError(f"{where}{name}.{kind}: needs lo < hi, got {list(args)}")
        if kind == "loguniform" and lo <= 0:
            raise ParamError(f"{where}{name}.loguniform: needs lo > 0, got {lo}")
        if kind == "normal" and hi < 0:
            raise ParamError(f"{where}{name}.normal: std must be >= 0, got {hi}")
        return cls(kind, (lo, hi))

    def label(self) -> str:
        return f"{self.kind}{list(self.args)}"


@dataclass(frozen=True)
class Arm:
    """A controller with one gain preset (None: the controller's default preset)."""

    controller: str
    preset: str | None = None

    @property
    def label(self) -> str:
        return self.controller if self.preset is None else f"{self.controller} [{self.preset}]"


@dataclass(frozen=True)
class Run:
    """One run of a study: an arm on a scenario."""

    index: int
    arm: Arm
    scenario: Scenario
    duration_s: float
    mode: str | None = None  # None: the simulator's default
    sample: int | None = None  # the Monte-Carlo draw, None in a pure grid

    def inputs(self) -> dict[str, Any]:
        """The row's input columns."""
        return {"run": self.index, "controller": self.arm.controller, "preset": self.arm.preset,
                "sample": self.sample, "duration_s": self.duration_s, "mode": self.mode, **asdict(self.scenario)}


@dataclass(frozen=True)
class Study:
    controllers: tuple[str, ...]
    presets: tuple[str, ...] = ()
    duration_s: float = 10.0
    mode: str | None = None
    grid: Mapping[str, tuple] = field(default_factory=dict)
    random: Mapping[str, Distribution] = field(default_factory=dict)
    samples: int = 0  # Monte-Carlo draws; 0 without a [random] section
    random_seed: int = 0
    heatmap: tuple[str, str] | None = None  # None: the first two parameters that vary
    bins: int = 6

    def __post_init__(self) -> None:
        from sitl_ctl.control.registry import LoopMode, choices, controller_names

        known = controller_names()
        _need(bool(self.controllers), "controllers", "at least one")
        for c in self.controllers:
            _need(c in known, "controllers", f"unknown controller {c!r} (known: {', '.join(known)})")
        _need(len(set(self.controllers)) == len(self.controllers), "controllers", "listed twice")
        _need(math.isfinite(self.duration_s) and self.duration_s > 0, "duration_s", f"must be > 0, got {self.duration_s}")
        _need(self.mode is None or self.mode in choices(LoopMode), "mode",
              f"must be one of {', '.join(choices(LoopMode))}, got {self.mode!r}")
        both = sorted(set(self.grid) & set(self.random))
        _need(not both, both[0] if both else "", "is both a grid axis and a random parameter")
        _need("seed" not in self.random, "random.seed",
              "is the draws' seed; the runs' seeds are the grid's seed plus the sample's index")
        for name, values in self.grid.items():
            _need(len(values) >= 1, f"grid.{name}", "needs at least one value")
        _need(self.samples >= 0, "random.samples", f"must be >= 0, got {self.samples}")
        _need(not self.random or self.samples >= 1, "random.samples", "a [random] section needs samples >= 1")
        _need(self.bins >= 1, "plot.bins", f"must be >= 1, got {self.bins}")
        if self.heatmap is not None:
            for axis, name in zip(("x", "y"), self.heatmap):
                _need(name in PARAMS, f"plot.{axis}", f"unknown parameter {name!r} (known: {', '.join(PARAMS)})")
                _need(name in self.varying(), f"plot.{axis}", f"{name!r} does not vary in this study")
            _need(self.heatmap[0] != self.heatmap[1], "plot", "x and y are the same parameter")
        self.arms()  # presets checked against their controllers

    def varying(self) -> list[str]:
        """The parameters that take more than one value, grid axes first, in file order."""
        out = [n for n, v in self.grid.items() if len(set(v)) > 1]
        return out + [n for n in self.random if n not in out]

    def heatmap_axes(self) -> tuple[str, str] | None:
        if self.heatmap is not None:
            return self.heatmap
        v = self.varying()
        return (v[0], v[1]) if len(v) >= 2 else None

    def arms(self) -> list[Arm]:
        from sitl_ctl.control.registry import load_preset

        kind = {}
        for p in self.presets:
            kind[p] = load_preset(p)[0].value
            _need(kind[p] in self.controllers, "presets",
                  f"{p!r} is for the {kind[p]} controller, which is not in controllers")
        out = []
        for c in self.controllers:
            mine = [p for p in self.presets if kind[p] == c]
            out += [Arm(c, p) for p in mine] if mine else [Arm(c, None)]
        return out

    def draws(self) -> list[dict[str, Any]] | None:
        """The Monte-Carlo draws (one dict per sample), or None in a pure grid study."""
        if not self.random:
            return None
        rng = np.random.default_rng(self.random_seed)
        return [{n: d.draw(rng) for n, d in self.random.items()} for _ in range(self.samples)]

    def runs(self) -> list[Run]:
        """Every run: grid x samples x arms, arms innermost (a scenario's runs side by side)."""
        names = list(self.grid)
        combos = list(itertools.product(*(self.grid[n] for n in names))) if names else [()]
        draws = self.draws()
        arms = self.arms()
        out: list[Run] = []
        for combo in combos:
            fixed = dict(zip(names, combo))
            for k, drawn in enumerate(draws if draws is not None else [None]):
                values = dict(fixed, **(drawn or {}))
                values["seed"] = int(fixed.get("seed", 0)) + (k if draws is not None else 0)
                try:
                    scenario = Scenario(**values)
                except ParamError as exc:
                    where = f"sample {k}: " if draws is not None else ""
                    raise ParamError(f"{where}{exc}") from None
                for arm in arms:
                    out.append(Run(len(out), arm, scenario, self.duration_s, self.mode,
                                   k if draws is not None else None))
        return out

    def describe(self) -> dict[str, Any]:
        """The study as plain values (the JSON output's ``study``)."""
        return {"controllers": list(self.controllers), "presets": list(self.presets), "duration_s": self.duration_s,
                "mode": self.mode, "grid": {n: list(v) for n, v in self.grid.items()},
                "random": {n: d.label() for n, d in self.random.items()}, "samples": self.samples,
                "random_seed": self.random_seed, "heatmap": list(self.heatmap_axes() or []), "bins": self.bins,
                "arms": [a.label for a in self.arms()]}


# ---------------------------------------------------------------------------------------
# From TOML (and the command's options, which take precedence)
# ---------------------------------------------------------------------------------------

_TOP_KEYS = ("controllers", "presets", "duration_s", "mode", "grid", "random", "plot")
_RANDOM_KEYS = ("samples", "seed")
_PLOT_KEYS = ("x", "y", "bins")


def _unknown(table: Mapping, known: Sequence[str], where: str) -> None:
    bad = sorted(set(table) - set(known))
    if bad:
        raise ParamError(f"{where}unrecognized key(s) {', '.join(map(repr, bad))} (known: {', '.join(known)})")


def _list(value: Any, name: str, where: str) -> tuple:
    if isinstance(value, (list, tuple)):
        return tuple(value)
    if isinstance(value, Mapping):
        raise ParamError(f"{where}{name}: expected a value or a list of values, got a table")
    return (value,)


def study_from_mapping(data: Mapping[str, Any], where: str = "", overrides: Mapping[str, Any] | None = None) -> Study:
    """A Study from a TOML document's table; ``overrides`` (from the command line) replace
    the file's keys: controllers, presets, duration_s, mode, samples, random_seed, heatmap,
    bins, and ``grid``/``random`` entries one parameter at a time."""
    from sitl_ctl.control.registry import controller_names

    where = f"{where}: " if where else ""
    ov = dict(overrides or {})
    _unknown(data, _TOP_KEYS, where)
    for sect in ("grid", "random", "plot"):
        if sect in data and not isinstance(data[sect], Mapping):
            raise ParamError(f"{where}[{sect}] must be a table")
    grid_t, random_t, plot_t = (dict(data.get(s, {})) for s in ("grid", "random", "plot"))
    _unknown(plot_t, _PLOT_KEYS, f"{where}[plot] ")
    for name in grid_t:
        if name not in PARAMS:
            raise ParamError(f"{where}[grid] unknown parameter {name!r} (known: {', '.join(PARAMS)})")
    for name in random_t:
        if name not in PARAMS + _RANDOM_KEYS:
            raise ParamError(f"{where}[random] unknown parameter {name!r} (known: {', '.join(_RANDOM_KEYS + PARAMS)})")
    grid = {n: tuple(coerce(n, v, f"{where}[grid] ") for v in _list(vals, n, f"{where}[grid] "))
            for n, vals in grid_t.items()}
    samples = random_t.pop("samples", 0)
    random_seed = random_t.pop("seed", 0)
    for name, val in (("samples", samples), ("seed", random_seed)):
        if isinstance(val, bool) or not isinstance(val, int):
            raise ParamError(f"{where}[random] {name}: expected an integer, got {val!r}")
    random = {n: Distribution.parse(n, spec, f"{where}[random] ") for n, spec in random_t.items()}
    for name, vals in ov.pop("grid", {}).items():
        random.pop(name, None)
        grid[name] = tuple(vals)
    for name, dist in ov.pop("random", {}).items():
        grid.pop(name, None)
        random[name] = dist

    def pick(key: str, default: Any) -> Any:
        v = ov.get(key)
        return default if v in (None, ()) else v

    controllers = pick("controllers", data.get("controllers", list(controller_names())))
    presets = pick("presets", data.get("presets", []))
    for name, val in (("controllers", controllers), ("presets", presets)):
        if not isinstance(val, (list, tuple)) or not all(isinstance(v, str) for v in val):
            raise ParamError(f"{where}{name}: expected a list of names, got {val!r}")
    duration = pick("duration_s", data.get("duration_s", 10.0))
    if isinstance(duration, bool) or not isinstance(duration, (int, float)):
        raise ParamError(f"{where}duration_s: expected a number, got {duration!r}")
    mode = pick("mode", data.get("mode"))
    x, y = plot_t.get("x"), plot_t.get("y")
    if (x is None) != (y is None):
        raise ParamError(f"{where}[plot] give both x and y, or neither")
    heatmap = pick("heatmap", (x, y) if x is not None else None)
    bins = pick("bins", plot_t.get("bins", 6))
    if isinstance(bins, bool) or not isinstance(bins, int):
        raise ParamError(f"{where}[plot] bins: expected an integer, got {bins!r}")
    try:
        study = Study(controllers=tuple(controllers), presets=tuple(presets), duration_s=float(duration), mode=mode,
                      grid=grid, random=random, samples=int(pick("samples", samples)),
                      random_seed=int(pick("random_seed", random_seed)),
                      heatmap=tuple(heatmap) if heatmap else None, bins=int(bins))
        study.runs()  # every scenario is valid (a bad grid value or draw is named now)
        return study
    except ParamError as exc:
        raise ParamError(f"{where}{exc}") from None


def load_study(path: str | Path | None, overrides: Mapping[str, Any] | None = None) -> Study:
    """The study in the TOML file at ``path`` (None: options only), options applied."""
    data = read_toml(path) if path is not None else {}
    return study_from_mapping(data, str(path) if path is not None else "", overrides)
