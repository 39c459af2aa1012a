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
"""
from __future__ import annotations

import json
import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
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

    @property
    def name(self) -> str:
        return f"{self.controller} / {self.task.value} / {self.condition.value}"


@dataclass
class CaseResult:
    controller: str
    task: str
    condition: str
    duration_s: float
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
    if inertia_scale != 1.0:
        # the plant's inertia from t = 0; the controller keeps the nominal one (4.4's jump, at 0)
        kw["inertia_change"] = (0.0, *(inertia_scale * i for i in vehicle.inertia_kg_m2))
    if case.mode is not None:
        kw["mode"] = case.mode
    if case.rate_hz is not None:
        kw["control_hz"] = case.rate_hz
    return SimConfig(**kw)


def run_case(case: Case) -> CaseResult:
    """Simulate one case; a failure is a row with its error, not an exception."""
    from sitl_ctl.sim.closed_loop import simulate

    out = CaseResult(case.controller, case.task.value, case.condition.value, case.duration_s)
    t0 = time.perf_counter()
    try:
        result = simulate(sim_config(case))
        summary = dict(result.summary)
    except Exception as exc:  # report, do not lose the rest of the table
        out.error = f"{type(exc).__name__}: {exc}"
        out.diverged = True
        out.wall_s = time.perf_counter() - t0
        return out
    out.wall_s = time.perf_counter() - t0
    for key in ("rmse_position_m", "max_tilt_deg", "max_position_error_m", "final_position_error_m",
                "saturation_fraction"):
        val = summary.get(key)
        setattr(out, key, None if val is None or not math.isfinite(float(val)) else float(val))
    out.diverged = bool(summary.get("diverged", False))
    if out.diverged:
        t = result.arrays.get("t_s")
        out.diverged_at_s = float(t[-1]) if t is not None and len(t) else None
        reason = summary.get("diverged_reason")
        out.diverged_reason = str(reason) if reason else None
    return out


def cases_for(controllers: Sequence[str], tasks: Sequence[Task], conditions: Sequence[Condition],
              duration_s: float, seed: int, mode: str | None = None, rate_hz: float | None = None,
              drag_n_s_m: float = 0.1, inertia_scale: float = DEFAULT_INERTIA_SCALE,
              wind_m_s: float = DEFAULT_WIND_M_S) -> list[Case]:
    return [Case(c, t, k, duration_s, seed, mode, rate_hz, drag_n_s_m, inertia_scale, wind_m_s)
            for t in tasks for c in controllers for k in conditions]


def run_cases(cases: Sequence[Case], jobs: int = 1,
              progress: Callable[[int, int, Case, CaseResult], None] | None = None,
              runner: Callable[[Case], CaseResult] = run_case) -> list[CaseResult]:
    """Run every case (in a process pool when jobs > 1); results in the order of ``cases``."""
    results: list[CaseResult | None] = [None] * len(cases)
    done = 0
    if jobs <= 1:
        for i, case in enumerate(cases):
            results[i] = runner(case)
            done += 1
            if progress:
                progress(done, len(cases), case, results[i])
    else:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            futures = {pool.submit(runner, case): i for i, case in enumerate(cases)}
            for fut in as_completed(futures):
                i = futures[fut]
                try:
                    results[i] = fut.result()
                except Exception as exc:  # a worker that died
                    c = cases[i]
                    results[i] = CaseResult(c.controller, c.task.value, c.condition.value, c.duration_s,
                                            diverged=True, error=f"{type(exc).__name__}: {exc}")
                done += 1
                if progress:
                    progress(done, len(cases), cases[i], results[i])
    return [r for r in results if r is not None]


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
              help="Runs in parallel (a process pool).")
@click.option("--controller", "controllers", type=click.Choice(CONTROLLERS), multiple=True,
              help="Only these controllers (repeatable; default all four).")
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
def compare_cmd(duration_s: float, jobs: int, controllers: tuple[str, ...], tasks: tuple[str, ...],
                conditions: tuple[str, ...], mode: str | None, rate_hz: float | None, drag_n_s_m: float,
                inertia_scale: float, wind_m_s: float, seed: int, json_path: str | None) -> None:
    """Compare the four controllers on the same flights: a Markdown table of position RMSE and max tilt.

    Tasks: hover through gusts, a circle, a figure-8; conditions: nominal, plant inertia three
    times what the controllers are told, a steady 5 m/s wind. Progress goes to stderr, the
    table to stdout.

    Examples:

    \b
      sitl-ctl compare --duration 20 --jobs 2 --json compare.json
      sitl-ctl compare --duration 5 --task circle --controller two-step --controller cascade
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
    cases = cases_for(ctrls, tks, conds, duration_s, seed, mode, rate_hz, drag_n_s_m, inertia_scale, wind_m_s)
    click.echo(f"compare: {len(cases)} runs of {duration_s:g} s on {jobs} process(es)", err=True)
    t0 = time.perf_counter()
    results = run_cases(cases, jobs=jobs, progress=_progress)
    wall = time.perf_counter() - t0
    table = markdown_table(results, ctrls, tks, conds, inertia_scale, wind_m_s)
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
            "runs": [asdict(r) for r in results],
            "table_markdown": table,
        }
        out.write_json(json.dumps(doc, indent=2))
    if errors and len(errors) == len(results):
        raise click.ClickException("every run failed (see the errors above)")
