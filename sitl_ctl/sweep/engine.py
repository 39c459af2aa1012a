"""The sweep's engine: a study's runs through the offline closed loop, their rows and summary.

One run is ``compare``'s: the same tasks (``compare.TASKS``), the same plant (QAV250 with the
linear drag the wind acts through), the same scoring (``compare.fly_and_score``), so a sweep
point that is one of compare's cases gives compare's numbers. The runs go through
``sitl_ctl.cluster.run_all`` (Dask, or this process); a run that fails or diverges is a row
with its reason. ``sitl_ctl.sweep.plots`` draws the heat-maps from the same results.
"""
from __future__ import annotations

import csv
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from sitl_ctl import compare
from sitl_ctl.sweep.study import PARAMS, Run, Study

# the sensor noise terms SensorParams has (biases are not noise: they stay)
_NOISE_FIELDS = ("gyro_noise_density_rad_s_sqrt_hz", "accel_noise_density_m_s2_sqrt_hz", "mag_noise_std_gauss",
                 "gps_pos_noise_std_m", "gps_vel_noise_std_m_s")


def _task_references() -> dict[str, tuple[str, dict]]:
    """task name -> (reference, kwargs), from compare's tasks (its hover-gusts is hover + gusts = 1)."""
    return {spec.reference: (spec.reference, dict(spec.reference_kwargs)) for spec in compare.TASKS.values()}


def sim_config(run: Run):
    """The closed loop's SimConfig for one run (the only place that maps a Scenario onto it)."""
    from sitl_ctl.control.registry import ControllerOptions
    from sitl_ctl.model.params import VehicleParams
    from sitl_ctl.model.wind import Gust, flight_gusts_for
    from sitl_ctl.sim.closed_loop import SimConfig

    s = run.scenario
    reference, reference_kwargs = _task_references()[s.task]
    vehicle = replace(VehicleParams(), linear_drag_n_s_m=s.drag_n_s_m)  # the plant's drag alone, as compare
    gusts: tuple = ()
    if s.gusts > 0:
        gusts = flight_gusts_for(run.duration_s)
        if s.gusts != 1.0:
            gusts = tuple(Gust(g.t_start_s, g.duration_s, g.amplitude_m_s * s.gusts, g.direction_ned) for g in gusts)
    kw: dict[str, Any] = dict(
        vehicle=vehicle,
        controller=run.arm.controller,
        preset=run.arm.preset,
        options=ControllerOptions(adapt=s.adapt),
        reference=reference,
        reference_kwargs=reference_kwargs,
        duration_s=run.duration_s,
        seed=s.seed,
        wind_ned_m_s=(float(s.wind_m_s), 0.0, 0.0),
        gusts=gusts,
        turbulence=s.turbulence > 0,
        turbulence_intensity=s.turbulence if s.turbulence > 0 else 1.0,
        plant_mass_scale=s.mass_scale,
        initial_offset_ned_m=(float(s.initial_error_m), 0.0, 0.0),
        estimator=s.estimator,
        control_hz=s.rate_hz,
    )
    if s.inertia_scale != 1.0:
        # the plant's inertia from t = 0; the controller keeps the nominal one (as compare)
        kw["inertia_change"] = (0.0, *(s.inertia_scale * i for i in vehicle.inertia_kg_m2))
    if s.estimator == "ecf":
        from sitl_ctl.model.sensors import SensorParams

        base = SensorParams()
        scaled = {}
        for name in _NOISE_FIELDS:
            v = getattr(base, name)
            scaled[name] = tuple(s.sensor_noise * c for c in v) if isinstance(v, tuple) else s.sensor_noise * v
        kw["sensors"] = replace(base, **scaled)
        kw["sensor_noise"] = s.sensor_noise > 0
    if run.mode is not None:
        kw["mode"] = run.mode
    return SimConfig(**kw)


@dataclass
class RunResult(compare.RunMetrics):
    """One row: the run's inputs and compare's metrics (``compare.METRICS`` and the rest)."""

    run: Run

    @property
    def lost(self) -> bool:
        """Failed, diverged, or tilted past 90 deg (``compare.lost_control``)."""
        return compare.lost_control(self)

    def row(self) -> dict[str, Any]:
        out = self.run.inputs()
        out.update({k: getattr(self, k) for k in compare.METRICS})
        out.update({k: self.extra.get(k) for k in compare.EXTRA_METRICS})
        out.update(lost_control=self.lost, diverged=self.diverged, diverged_at_s=self.diverged_at_s,
                   diverged_reason=self.diverged_reason, error=self.error, wall_s=self.wall_s)
        return out


def run_one(run: Run) -> RunResult:
    """Fly one run; a failure (building its config included) is a row with its error."""
    return compare.fly_and_score(lambda: sim_config(run), RunResult(run))


def failed_run(run: Run, exc: BaseException) -> RunResult:
    """The row of a run whose worker died or never answered."""
    return RunResult(run, diverged=True, error=f"{type(exc).__name__}: {exc}")


def check_runs(runs: Sequence[Run]) -> None:
    """Every run's SimConfig, and the plant it flies, can be built (bad combinations, like a
    plant the motors cannot lift, fail now, not in a worker)."""
    from sitl_ctl.params import ParamError
    from sitl_ctl.sim.closed_loop import SimError

    for run in runs:
        try:
            sim_config(run).plant_vehicle
        except (SimError, ParamError, ValueError) as exc:
            raise ParamError(f"run {run.index} ({run.arm.label}; {run.scenario.differences()}): {exc}") from None


def run_study(study: Study, *, scheduler: str | None = None, workers: int = 2, inline: bool = False,
              progress: Callable[[int, int, Run, RunResult], None] | None = None,
              runner: Callable[[Run], RunResult] = run_one) -> list[RunResult]:
    """Every run of ``study``, in the study's order (``Study.runs``)."""
    from sitl_ctl.cluster import run_all

    runs = study.runs()
    check_runs(runs)
    return run_all(runner, runs, scheduler=scheduler, workers=workers, inline=inline, progress=progress,
                   on_error=failed_run)


# ---------------------------------------------------------------------------------------
# The table file and the summary
# ---------------------------------------------------------------------------------------


def columns() -> list[str]:
    """The table's columns: every input, then every metric."""
    return (["run", "controller", "preset", "sample", "duration_s", "mode", *PARAMS, *compare.METRICS,
             *compare.EXTRA_METRICS, "lost_control", "diverged", "diverged_at_s", "diverged_reason", "error", "wall_s"])


def write_csv(results: Sequence[RunResult], path: str | Path) -> Path:
    """One row per run (empty cell: no value). Read back with any CSV reader."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cols = columns()
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=cols)
        w.writeheader()
        for r in results:
            row = r.row()
            w.writerow({k: ("" if row[k] is None else row[k]) for k in cols})
    tmp.replace(path)
    return path


def arm_labels(results: Sequence[RunResult]) -> list[str]:
    seen: dict[str, None] = {}
    for r in results:
        seen.setdefault(r.run.arm.label, None)
    return list(seen)


def varying_params(results: Sequence[RunResult]) -> list[str]:
    """The scenario parameters that take more than one value among ``results``."""
    return [p for p in PARAMS if len({getattr(r.run.scenario, p) for r in results}) > 1]


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.3g}"
    return str(v).lower() if isinstance(v, bool) else str(v)


def summary_rows(results: Sequence[RunResult]) -> list[dict[str, Any]]:
    """Per arm: runs, lost, RMSE median / 90th percentile / max of the runs that kept control,
    the worst tilt, and the worst run's varying parameters (the first lost one, else the
    largest RMSE)."""
    vary = varying_params(results)
    out = []
    for label in arm_labels(results):
        mine = [r for r in results if r.run.arm.label == label]
        kept = [r for r in mine if not r.lost and r.rmse_position_m is not None]
        rmse = np.array([r.rmse_position_m for r in kept], dtype=float)
        tilts = [r.max_tilt_deg for r in mine if r.max_tilt_deg is not None]
        lost = [r for r in mine if r.lost]
        worst = lost[0] if lost else (max(kept, key=lambda r: r.rmse_position_m) if kept else None)
        out.append({
            "arm": label, "runs": len(mine), "lost": len(lost), "errors": sum(1 for r in mine if r.error),
            "rmse_median_m": float(np.median(rmse)) if len(rmse) else None,
            "rmse_p90_m": float(np.percentile(rmse, 90)) if len(rmse) else None,
            "rmse_max_m": float(rmse.max()) if len(rmse) else None,
            "max_tilt_deg": max(tilts) if tilts else None,
            "worst_run": None if worst is None else worst.run.index,
            "worst": None if worst is None else ", ".join(f"{p}={_fmt(getattr(worst.run.scenario, p))}" for p in vary),
        })
    return out


def summary_markdown(results: Sequence[RunResult]) -> str:
    """The summary as a Markdown table (one line per arm)."""
    def num(v: Any, f: str) -> str:
        return "—" if v is None else format(v, f)

    head = ("| controller | runs | lost control | RMSE median (m) | RMSE p90 (m) | RMSE max (m) | max tilt (°) "
            "| worst run |")
    lines = [head, "|---|---:|---:|---:|---:|---:|---:|---|"]
    for s in summary_rows(results):
        lost = f"{s['lost']} ({100.0 * s['lost'] / s['runs']:.0f} %)" + (f", {s['errors']} failed" if s["errors"] else "")
        worst = "—" if s["worst_run"] is None else f"#{s['worst_run']}" + (f": {s['worst']}" if s["worst"] else "")
        lines.append(f"| {s['arm']} | {s['runs']} | {lost} | {num(s['rmse_median_m'], '.3f')} | "
                     f"{num(s['rmse_p90_m'], '.3f')} | {num(s['rmse_max_m'], '.3f')} | {num(s['max_tilt_deg'], '.1f')} "
                     f"| {worst} |")
    lines += ["", "RMSE over the runs that kept control; lost control = failed, diverged, or tilted past "
                  f"{compare.LOST_TILT_DEG:g}°."]
    return "\n".join(lines)


def describe_result(r: RunResult) -> str:
    """One progress line's verdict."""
    if r.error:
        return f"ERROR {r.error}"
    if r.diverged:
        return f"diverged at t = {r.diverged_at_s} s ({r.diverged_reason})"
    tilt = "n/a" if r.max_tilt_deg is None else f"{r.max_tilt_deg:.1f}"
    rmse = "n/a" if r.rmse_position_m is None else f"{r.rmse_position_m:.3f}"
    return f"rmse {rmse} m, max tilt {tilt} deg" + (" (tilted past 90 deg: lost)" if r.lost else "")
