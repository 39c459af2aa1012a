"""``sitl-ctl compare``: every controller on the same flights, like for like.

The four controllers (four-step, two-step, cascade, se3), each with its default preset and
options, fly three tasks under three conditions through the offline closed loop
(``sitl_ctl.sim.closed_loop``), and the position RMSE and the maximum tilt of each run are
printed as one Markdown table.

Tasks (references from ``sitl_ctl.control.reference``, all starting at the default hover
point (0, 0, -1) where the vehicle starts at rest):

- ``hover-gusts``  hold (0, 0, -1) through the four-step flight's two gusts (4 and 5 m/s,
                   1-cosine; ``model.wind.flight_gusts_for``: placed at the same fractions of
                   the run as at 100 s and 800 s of the 900 s flight);
- ``circle``       R = 1 m at 1 rad/s (1 m/s, 1 m/s^2 centripetal), 2 s smooth spin-up;
- ``figure8``      1:2 Lissajous, A = 1.5 m, B = 0.75 m, 0.8 rad/s (peak 1.7 m/s), 2 s spin-up.

Conditions (what the controller is not told):

- ``nominal``      the plant is the controller's model (QAV250 defaults);
- ``inertia-x3``   the plant's inertia is three times the nominal one (``--inertia-scale``)
                   from t = 0, while every controller is built with the nominal inertia (the
                   adaptive laws may learn it; the baselines use it in their torque scaling);
- ``wind-5``       a steady 5 m/s wind (``--wind``) from the south (air moving north, +N), on
                   top of the task's own gusts.

The plant has a linear drag of 0.1 N per m/s of airspeed (``--drag``) in every run: the
thesis's model (4.2) has no aerodynamic term, so without drag neither the wind nor the gusts
would touch the vehicle. 0.1 N s/m is our choice for a 0.5 kg 250-size quad (0.5 N, about
0.1 g, at 5 m/s: some 5.5 deg of lean to hold against it); no controller models it.

The RMSE is over the whole run, 3-D, against P_d (``metrics.tracking_summary``); a run that
diverges or fails is reported as such in the table, never silently dropped.

The runs go to a Dask cluster (``sitl_ctl.cluster``: a local one of ``--jobs`` workers, or
``--scheduler``'s), or stay in this process with ``--inline``; each carries its seed, so the
numbers are the same wherever they ran. ``sitl-ctl sweep`` flies the same tasks over any grid
of conditions, with this module's cases and metrics (``TASKS``, ``fly_and_score``).
"""
from __future__ import annotations

import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from enum import Enum
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import click

from sitl_ctl.control.registry import LoopMode, choices, controller_names

CONTROLLERS: tuple[str, ...] = controller_names()


class Task(str, Enum):
    HOVER_GUSTS = "hover-gusts"
    CIRCLE = "circle"
    FIGURE8 = "figure8"


class Condition(str, Enum):
    NOMINAL = "nominal"
    INERTIA_X3 = "inertia-x3"
    WIND_5 = "wind-5"


@dataclass(frozen=True)
class TaskSpec:
    reference: str
    reference_kwargs: Mapping[str, Any]
    gusts: bool
    label: str


@dataclass(frozen=True)
class ConditionSpec:
    wrong_inertia: bool  # the plant's inertia is inertia_scale x nominal
    windy: bool  # a steady wind of wind_m_s along +N
    label: str  # with {scale} and {wind} filled in from the run


DEFAULT_INERTIA_SCALE = 3.0
DEFAULT_WIND_M_S = 5.0


TASKS: dict[Task, TaskSpec] = {
    Task.HOVER_GUSTS: TaskSpec("hover", {}, True, "hover + gusts"),
    Task.CIRCLE: TaskSpec("circle", {"radius_m": 1.0, "omega_rad_s": 1.0, "spin_up_s": 2.0}, False, "circle"),
    Task.FIGURE8: TaskSpec("figure8", {"amp_x_m": 1.5, "amp_y_m": 0.75, "omega_rad_s": 0.8, "spin_up_s": 2.0},
                           False, "figure-8"),
}

CONDITIONS: dict[Condition, ConditionSpec] = {
    Condition.NOMINAL: ConditionSpec(False, False, "nominal"),
    Condition.INERTIA_X3: ConditionSpec(True, False, "inertia ×{scale:g}"),
    Condition.WIND_5: ConditionSpec(False, True, "wind {wind:g} m/s"),
}


def condition_label(cond: Condition, inertia_scale: float = DEFAULT_INERTIA_SCALE,
                    wind_m_s: float = DEFAULT_WIND_M_S) -> str:
    return CONDITIONS[Condition(cond)].label.format(scale=inertia_scale, wind=wind_m_s)


def condition_plant(cond: Condition, inertia_scale: float = DEFAULT_INERTIA_SCALE,
                    wind_m_s: float = DEFAULT_WIND_M_S) -> tuple[float, tuple[float, float, float]]:
    """(inertia scale, wind NED) of the plant under ``cond``."""
    spec = CONDITIONS[Condition(cond)]
    return (inertia_scale if spec.wrong_inertia else 1.0,
            (float(wind_m_s), 0.0, 0.0) if spec.windy else (0.0, 0.0, 0.0))



@dataclass(frozen=True)
class Case:
    controller: str
    task: Task
    condition: Condition
    duration_s: float
    seed: int
    mode: str | None = None  # None: the simulator's default
    rate_hz: float | None = None
    drag_n_s_m: float = 0.1  # the plant's linear drag: without it the wind cannot act, (4.2)
    inertia_scale: float = DEFAULT_INERTIA_SCALE  # used by the inertia condition only
    wind_m_s: float = DEFAULT_WIND_M_S  # used by the wind condition only
    preset: str | None = None  # gain preset (name or TOML); None: the controller's default

    @property
    def label(self) -> str:
        """The table's name for this controller and preset."""
        return arm_label(self.controller, self.preset)

    @property
    def name(self) -> str:
        return f"{self.label} / {self.task.value} / {self.condition.value}"


def arm_label(controller: str, preset: str | None) -> str:
    return controller if preset is None else f"{controller} [{preset}]"


BASELINES: tuple[str, ...] = ("cascade", "se3")  # the non-thesis controllers, at their default presets


@dataclass(kw_only=True)
class RunMetrics:
    """What one simulated run scored (``fly_and_score`` fills it): the METRICS, whether and
    where it diverged, an error instead of a run, the wall time, and EXTRA_METRICS in
    ``extra``. Keyword-only, so a result class puts its own identifying fields first."""

    rmse_position_m: float | None = None
    max_tilt_deg: float | None = None
    max_position_error_m: float | None = None
    final_position_error_m: float | None = None
    saturation_fraction: float | None = None
    diverged: bool = False
    error: str | None = None
    diverged_at_s: float | None = None  # simulated time where the run was stopped as diverged
    diverged_reason: str | None = None
    wall_s: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass
class CaseResult(RunMetrics):
    """One case of the comparison table and its metrics."""

    controller: str
    task: str
    condition: str
    duration_s: float

    def to_dict(self) -> dict[str, Any]:
        """The case first, then its metrics (the JSON's key order)."""
        d = asdict(self)
        return {**{k: d.pop(k) for k in ("controller", "task", "condition", "duration_s")}, **d}


# ---------------------------------------------------------------------------------------
# One run
# ---------------------------------------------------------------------------------------


def sim_config(case: Case):
    """The closed loop's SimConfig for one case (the only place that knows its fields)."""
    from sitl_ctl.model.params import VehicleParams
    from sitl_ctl.model.wind import flight_gusts_for
    from sitl_ctl.sim.closed_loop import SimConfig

    task = TASKS[case.task]
    inertia_scale, wind_ned = condition_plant(case.condition, case.inertia_scale, case.wind_m_s)
    # The controllers are built on this vehicle; none of them models drag, so the drag is
    # the plant's alone. (4.2) has no aerodynamic term: with zero drag wind would not act.
    vehicle = replace(VehicleParams(), linear_drag_n_s_m=case.drag_n_s_m)
    kw: dict[str, Any] = dict(
        vehicle=vehicle,
        controller=case.controller,
        reference=task.reference,
        reference_kwargs=dict(task.reference_kwargs),
        duration_s=case.duration_s,
        seed=case.seed,
        wind_ned_m_s=wind_ned,
        gusts=flight_gusts_for(case.duration_s) if task.gusts else (),
    )
    if case.preset is not None:
        kw["preset"] = case.preset
    if inertia_scale != 1.0:
        # the plant's inertia from t = 0; the controller keeps the nominal one (4.4's jump, at 0)
        kw["inertia_change"] = (0.0, *(inertia_scale * i for i in vehicle.inertia_kg_m2))
    if case.mode is not None:
        kw["mode"] = case.mode
    if case.rate_hz is not None:
        kw["control_hz"] = case.rate_hz
    return SimConfig(**kw)


METRICS: tuple[str, ...] = ("rmse_position_m", "max_tilt_deg", "max_position_error_m", "final_position_error_m",
                            "saturation_fraction")
# summary keys that only some runs have (with an estimator in the loop, with the pilot's throttle)
EXTRA_METRICS: tuple[str, ...] = ("attitude_error_rms_deg", "position_estimate_rms_m", "altitude_rmse_m")


def fly_and_score(make_config: Callable[[], Any], out: Any) -> Any:
    """Simulate ``make_config()`` and write its metrics into ``out`` (a ``RunMetrics``).
    A failure, building the config included, is recorded, never raised."""
    from sitl_ctl.sim.closed_loop import simulate

    t0 = time.perf_counter()
    try:
        result = simulate(make_config())
        summary = dict(result.summary)
    except Exception as exc:  # report, do not lose the rest of the table
        out.error = f"{type(exc).__name__}: {exc}"
        out.diverged = True
        out.wall_s = time.perf_counter() - t0
        return out
    out.wall_s = time.perf_counter() - t0
    for key in METRICS:
        setattr(out, key, _finite(summary.get(key)))
    for key in EXTRA_METRICS:
        if key in summary:
            out.extra[key] = _finite(summary[key])
    out.diverged = bool(summary.get("diverged", False))
    if out.diverged:
        t = result.arrays.get("t_s")
        out.diverged_at_s = float(t[-1]) if t is not None and len(t) else None
        reason = summary.get("diverged_reason")
        out.diverged_reason = str(reason) if reason else None
    return out


def _finite(val: Any) -> float | None:
    return None if val is None or not math.isfinite(float(val)) else float(val)


def run_case(case: Case) -> CaseResult:
    """Simulate one case; a failure is a row with its error, not an exception."""
    return fly_and_score(lambda: sim_config(case), CaseResult(case.label, case.task.value,
                                                              case.condition.value, case.duration_s))


def failed_case(case: Case, exc: BaseException) -> CaseResult:
    """The row of a case whose run never returned (its worker died, or the runner raised)."""
    return CaseResult(case.label, case.task.value, case.condition.value, case.duration_s,
                      diverged=True, error=f"{type(exc).__name__}: {exc}")


def cases_for(controllers: Sequence[str], tasks: Sequence[Task], conditions: Sequence[Condition],
              duration_s: float, seed: int, mode: str | None = None, rate_hz: float | None = None,
              drag_n_s_m: float = 0.1, inertia_scale: float = DEFAULT_INERTIA_SCALE,
              wind_m_s: float = DEFAULT_WIND_M_S, presets: Sequence[str] = ()) -> list[Case]:
    """Every task x arm x condition; the arms are the controllers at their default presets,
    then one per preset in ``presets`` (flown by the controller it is for)."""
    arms = [(c, None) for c in controllers] + [(preset_controller(p), p) for p in presets]
    return [Case(c, t, k, duration_s, seed, mode, rate_hz, drag_n_s_m, inertia_scale, wind_m_s, p)
            for t in tasks for c, p in arms for k in conditions]


def preset_controller(preset: str) -> str:
    """The controller a gain preset is for (ParamError for an unknown one)."""
    from sitl_ctl.control.registry import load_preset

    return load_preset(preset)[0].value


def run_cases(cases: Sequence[Case], jobs: int = 1,
              progress: Callable[[int, int, Case, CaseResult], None] | None = None,
              runner: Callable[[Case], CaseResult] = run_case, scheduler: str | None = None,
              inline: bool | None = None) -> list[CaseResult]:
    """Run every case; results in the order of ``cases``.

    On Dask (``sitl_ctl.cluster.run_all``): the cluster at ``scheduler``, or a local cluster of
    ``jobs`` workers; in this process when ``inline`` (default: when ``jobs`` is 1 and there is
    no scheduler). Each case carries its seed: the numbers do not depend on where it ran.
    """
    from sitl_ctl.cluster import run_all

    if inline is None:
        inline = jobs <= 1 and not scheduler
    return run_all(runner, cases, scheduler=scheduler, workers=jobs, inline=inline, progress=progress,
                   on_error=failed_case)


# ---------------------------------------------------------------------------------------
# The table
# ---------------------------------------------------------------------------------------


LOST_TILT_DEG = 90.0  # past this the vehicle was upside down: control lost, whatever the RMSE


def lost_control(r: CaseResult) -> bool:
    """Diverged, failed, or tilted past 90 deg (inverted) at some point."""
    return bool(r.error or r.diverged or (r.max_tilt_deg is not None and r.max_tilt_deg >= LOST_TILT_DEG))


def _cell(r: CaseResult | None, key: str, fmt: str) -> str:
    if r is None:
        return "—"
    if r.error:
        return "error"
    val = getattr(r, key)
    if r.diverged:
        return "diverged" if r.diverged_at_s is None else f"div. at {r.diverged_at_s:.1f} s"
    return "n/a" if val is None else format(val, fmt)


def markdown_table(results: Sequence[CaseResult], controllers: Sequence[str] = CONTROLLERS,
                   tasks: Sequence[Task] = tuple(Task), conditions: Sequence[Condition] = tuple(Condition),
                   inertia_scale: float = DEFAULT_INERTIA_SCALE, wind_m_s: float = DEFAULT_WIND_M_S) -> str:
    """One row per (task, controller); per condition the RMSE (m) and the max tilt (deg).

    The lowest RMSE of each (task, condition) among the controllers that did not diverge
    is in bold; a diverged run shows the simulated time at which it was stopped; a run that
    tilted past 90 deg is marked † (control lost) and never bold.
    """
    index = {(r.task, r.controller, r.condition): r for r in results}
    flagged = False
    head = ["task", "controller"]
    for k in conditions:
        lab = condition_label(Condition(k), inertia_scale, wind_m_s)
        head += [f"{lab}: RMSE (m)", f"{lab}: max tilt (°)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] * 2 + ["---:"] * (2 * len(conditions))) + "|"]
    for t in tasks:
        t = Task(t)
        best: dict[str, float] = {}
        for k in conditions:
            vals = [index[(t.value, c, Condition(k).value)].rmse_position_m for c in controllers
                    if (t.value, c, Condition(k).value) in index]
            vals = [v for v, c in zip(vals, controllers) if v is not None
                    and not lost_control(index[(t.value, c, Condition(k).value)])]
            if vals:
                best[Condition(k).value] = min(vals)
        for c in controllers:
            row = [TASKS[t].label, c]
            for k in conditions:
                k = Condition(k)
                r = index.get((t.value, c, k.value))
                rmse = _cell(r, "rmse_position_m", ".3f")
                if r is not None and not lost_control(r) and r.rmse_position_m is not None \
                        and r.rmse_position_m == best.get(k.value):
                    rmse = f"**{rmse}**"
                elif r is not None and not (r.error or r.diverged) and lost_control(r):
                    rmse = f"{rmse} †"
                    flagged = True
                row += [rmse, _cell(r, "max_tilt_deg", ".1f")]
            lines.append("| " + " | ".join(row) + " |")
    if flagged:
        lines += ["", f"† tilted past {LOST_TILT_DEG:g}° (inverted) during the run: control was lost, "
                      "even though the position error stayed under the divergence limit."]
    return "\n".join(lines)


def baseline_ratio_table(results: Sequence[CaseResult], arms: Sequence[str], tasks: Sequence[Task] = tuple(Task),
                         conditions: Sequence[Condition] = tuple(Condition),
                         inertia_scale: float = DEFAULT_INERTIA_SCALE, wind_m_s: float = DEFAULT_WIND_M_S,
                         baselines: Sequence[str] = BASELINES) -> str:
    """Per (task, condition), each non-baseline arm's RMSE over the best baseline's (cascade,
    se3; lowest RMSE among those that kept control): below 1 beats both. Empty without a
    baseline among the results."""
    index = {(r.task, r.controller, r.condition): r for r in results}
    others = [a for a in arms if a not in baselines]
    if not others or not any(b in arms for b in baselines):
        return ""
    head = ["task", "controller"] + [condition_label(Condition(k), inertia_scale, wind_m_s) for k in conditions]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] * 2 + ["---:"] * len(conditions)) + "|"]
    for t in tasks:
        t = Task(t)
        for a in others:
            row = [TASKS[t].label, a]
            for k in conditions:
                k = Condition(k)
                base = [index[(t.value, b, k.value)] for b in baselines if (t.value, b, k.value) in index]
                base = [r.rmse_position_m for r in base if r.rmse_position_m is not None and not lost_control(r)]
                r = index.get((t.value, a, k.value))
                if r is None or not base:
                    row.append("—")
                elif lost_control(r) or r.rmse_position_m is None:
                    row.append("lost")
                else:
                    row.append(f"{r.rmse_position_m / min(base):.2f}")
            lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------
# The command
# ---------------------------------------------------------------------------------------


def _progress(done: int, total: int, case: Case, r: CaseResult) -> None:
    if r.error:
        what = f"ERROR {r.error}"
    elif r.diverged:
        what = f"diverged at t = {r.diverged_at_s} s ({r.diverged_reason})"
    else:
        what = f"rmse {r.rmse_position_m:.3f} m, max tilt {r.max_tilt_deg:.1f} deg"
    click.echo(f"[{done:>{len(str(total))}}/{total}] {case.name}: {what} ({r.wall_s:.1f} s)", err=True)


@click.command("compare")
@click.option("--duration", "duration_s", type=click.FloatRange(min=0.1), default=20.0, show_default=True,
              help="Simulated seconds per run.")
@click.option("--jobs", type=click.IntRange(min=1), default=min(2, os.cpu_count() or 1), show_default=True,
              help="Workers of the local Dask cluster the runs go to (scheduler and workers on loopback).")
@click.option("--scheduler", default=None, metavar="tcp://HOST:PORT",
              help="Run on this existing Dask cluster instead of a local one (its workers need sitl-ctl).")
@click.option("--inline", is_flag=True, help="Run in this process, one run after another, without Dask.")
@click.option("--controller", "controllers", type=click.Choice(CONTROLLERS), multiple=True,
              help="Only these controllers (repeatable; default all four).")
@click.option("--preset", "presets", multiple=True, metavar="NAME|FILE.toml",
              help="Also fly this gain preset with the controller it is for (repeatable), e.g. "
                   "4step-sampled+force, 2step-sampled+force.")
@click.option("--task", "tasks", type=click.Choice([t.value for t in Task]), multiple=True,
              help="Only these tasks (repeatable; default all three).")
@click.option("--condition", "conditions", type=click.Choice([c.value for c in Condition]), multiple=True,
              help="Only these conditions (repeatable; default all three).")
@click.option("--mode", type=click.Choice(choices(LoopMode)), default=None,
              help="How the controllers run (default: the simulator's default, sampled).")
@click.option("--rate", "rate_hz", type=click.FloatRange(min=1.0), default=None,
              help="Control rate in sampled mode (Hz; default: the simulator's).")
@click.option("--drag", "drag_n_s_m", type=click.FloatRange(min=0.0), default=0.1, show_default=True,
              help="The plant's linear drag (N per m/s of airspeed); the wind acts through it. "
                   "Not modelled by any controller.")
@click.option("--inertia-scale", type=click.FloatRange(min=0.0, min_open=True), default=DEFAULT_INERTIA_SCALE,
              show_default=True, help="Plant inertia / nominal in the inertia-x3 condition.")
@click.option("--wind", "wind_m_s", type=click.FloatRange(min=0.0), default=DEFAULT_WIND_M_S, show_default=True,
              help="Steady wind speed (m/s, air moving north) in the wind-5 condition.")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of every random generator.")
@click.option("--json", "json_path", type=click.Path(dir_okay=False), default=None,
              help="Also write every run's numbers as JSON to this file ('-': stdout, the table then to stderr).")
def compare_cmd(duration_s: float, jobs: int, scheduler: str | None, inline: bool, controllers: tuple[str, ...],
                presets: tuple[str, ...], tasks: tuple[str, ...],
                conditions: tuple[str, ...], mode: str | None, rate_hz: float | None, drag_n_s_m: float,
                inertia_scale: float, wind_m_s: float, seed: int, json_path: str | None) -> None:
    """Compare the four controllers on the same flights: a Markdown table of position RMSE and max tilt.

    Tasks: hover through gusts, a circle, a figure-8; conditions: nominal, plant inertia three
    times what the controllers are told, a steady 5 m/s wind. Progress goes to stderr, the
    table to stdout.

    Examples:

    \b
      sitl-ctl compare --duration 20 --jobs 2 --json compare.json
      sitl-ctl compare --duration 5 --task circle --controller two-step --controller cascade --inline
      sitl-ctl compare --duration 20 --scheduler tcp://10.0.0.5:8786
    """
    from sitl_ctl.outpaths import Report, check_file

    check_file(json_path, "--json")
    for name, v in (("--duration", duration_s), ("--rate", rate_hz), ("--inertia-scale", inertia_scale),
                    ("--wind", wind_m_s), ("--drag", drag_n_s_m)):
        if v is not None and not math.isfinite(v):
            raise click.BadParameter(f"must be a finite number, got {v}", param_hint=name)
    ctrls = list(controllers) or list(CONTROLLERS)
    tks = [Task(t) for t in tasks] or list(Task)
    conds = [Condition(c) for c in conditions] or list(Condition)
    from sitl_ctl.params import ParamError

    try:
        arms = list(ctrls) + [arm_label(preset_controller(p), p) for p in presets]
    except ParamError as exc:
        raise click.BadParameter(str(exc), param_hint="--preset") from None
    cases = cases_for(ctrls, tks, conds, duration_s, seed, mode, rate_hz, drag_n_s_m, inertia_scale, wind_m_s,
                      presets)
    from sitl_ctl.cluster import ClusterUnreachable, require_dask, where

    if scheduler and inline:
        raise click.UsageError("--scheduler and --inline exclude each other")
    if not inline:
        require_dask()
    click.echo(f"compare: {len(cases)} runs of {duration_s:g} s on {where(scheduler, jobs, inline)}", err=True)
    t0 = time.perf_counter()
    try:
        results = run_cases(cases, jobs=jobs, progress=_progress, scheduler=scheduler, inline=inline)
    except ClusterUnreachable as exc:
        raise click.ClickException(str(exc)) from None
    wall = time.perf_counter() - t0
    table = markdown_table(results, arms, tks, conds, inertia_scale, wind_m_s)
    ratios = baseline_ratio_table(results, arms, tks, conds, inertia_scale, wind_m_s)
    if ratios:
        table += ("\n\nPosition RMSE over the best baseline's (" + ", ".join(BASELINES)
                  + "; below 1 beats both):\n\n" + ratios)
    out = Report(json_path)
    out.echo(table)
    errors = [r for r in results if r.error]
    for r in errors:
        click.echo(f"error in {r.controller} / {r.task} / {r.condition}: {r.error}", err=True)
    click.echo(f"compare: {len(results)} runs in {wall:.1f} s wall", err=True)
    if json_path:
        doc = {
            "command": "sitl-ctl " + " ".join(sys.argv[1:]) if sys.argv and sys.argv[0].endswith("sitl-ctl") else None,
            "duration_s": duration_s,
            "seed": seed,
            "mode": mode,
            "rate_hz": rate_hz,
            "drag_n_s_m": drag_n_s_m,
            "tasks": {t.value: {"reference": TASKS[t].reference, "reference_kwargs": dict(TASKS[t].reference_kwargs),
                                "gusts": TASKS[t].gusts} for t in tks},
            "conditions": {c.value: dict(zip(("label", "inertia_scale", "wind_ned_m_s"),
                                             (condition_label(c, inertia_scale, wind_m_s),
                                              *condition_plant(c, inertia_scale, wind_m_s)))) for c in conds},
            "wall_s": wall,
            "runs": [r.to_dict() for r in results],
            "table_markdown": table,
        }
        out.write_json(json.dumps(doc, indent=2))
    if errors and len(errors) == len(results):
        raise click.ClickException("every run failed (see the errors above)")
