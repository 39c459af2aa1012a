"""``sitl-ctl sweep``: parses the study and prints; the work is in sweep/engine.py."""
from __future__ import annotations

import json
import sys
import time

import click

from sitl_ctl.cluster import default_workers
from sitl_ctl.control.registry import LoopMode, choices, controller_names


def _grid_option(ctx, param, values):
    """NAME=V1,V2,... (repeatable) -> {name: (values...)}."""
    from sitl_ctl.params import ParamError
    from sitl_ctl.sweep.study import parse_value

    out = {}
    for text in values:
        name, sep, rest = text.partition("=")
        if not sep or not rest:
            raise click.BadParameter(f"{text!r}: expected NAME=V1,V2,... e.g. wind_m_s=0,2.5,5")
        try:
            out[name.strip()] = tuple(parse_value(name.strip(), v) for v in rest.split(","))
        except ParamError as exc:
            raise click.BadParameter(str(exc)) from None
    return out


def _random_option(ctx, param, values):
    """NAME=LAW:A,B (repeatable) -> {name: Distribution}."""
    from sitl_ctl.params import ParamError
    from sitl_ctl.sweep.study import Distribution, parse_value

    out = {}
    for text in values:
        name, sep, rest = text.partition("=")
        law, sep2, args = rest.partition(":")
        if not sep or not sep2 or not args:
            raise click.BadParameter(f"{text!r}: expected NAME=LAW:A,B e.g. mass_scale=uniform:0.8,1.2")
        name = name.strip()
        try:
            if law == "choice":
                vals = [parse_value(name, v) for v in args.split(",")]
            else:
                vals = [float(v) for v in args.split(",")]
            out[name] = Distribution.parse(name, {law: vals})
        except ValueError as exc:  # ParamError included
            raise click.BadParameter(str(exc) if isinstance(exc, ParamError) else f"{text!r}: {exc}") from None
    return out


def _heatmap_option(ctx, param, value):
    if value is None:
        return None
    parts = [p.strip() for p in value.split(",")]
    if len(parts) != 2 or not all(parts):
        raise click.BadParameter(f"{value!r}: expected X,Y, two parameter names")
    return tuple(parts)


def _progress_printer():
    t0 = time.perf_counter()

    def show(done: int, total: int, run, r) -> None:
        from sitl_ctl.sweep.engine import describe_result

        wall = time.perf_counter() - t0
        eta = wall / done * (total - done)
        vary = show.vary
        params = " ".join(f"{p}={getattr(run.scenario, p)!s}".lower() if isinstance(getattr(run.scenario, p), bool)
                          else f"{p}={getattr(run.scenario, p):.4g}" if isinstance(getattr(run.scenario, p), float)
                          else f"{p}={getattr(run.scenario, p)}" for p in vary)
        click.echo(f"[{done:>{len(str(total))}}/{total}] #{run.index} {run.arm.label}"
                   f"{' | ' + params if params else ''}: {describe_result(r)} ({r.wall_s:.1f} s; eta {eta:.0f} s)",
                   err=True)

    show.vary = []
    return show


EPILOG = """\b
Parameters (each can be a --grid axis, a --random law, or a [grid]/[random] key):
  task, wind_m_s, gusts, turbulence, inertia_scale, mass_scale, initial_error_m,
  sensor_noise, estimator, rate_hz, drag_n_s_m, adapt, seed  (--list-params says more)
"""


@click.command("sweep", epilog=EPILOG)
@click.argument("study_file", type=click.Path(dir_okay=False), required=False)
@click.option("--controller", "controllers", type=click.Choice(controller_names()), multiple=True,
              help="Only these controllers (repeatable; default: the study's, or all four).")
@click.option("--preset", "presets", multiple=True, metavar="NAME|FILE.toml",
              help="Gain presets (repeatable); each flies with the controller it is for.")
@click.option("--duration", "duration_s", type=click.FloatRange(min=0.1, max=7200.0), default=None,
              help="Simulated seconds per run (default: the study's, or 10).")
@click.option("--mode", type=click.Choice(choices(LoopMode)), default=None,
              help="How the controllers run (default: the simulator's, sampled).")
@click.option("--grid", "grid", multiple=True, callback=_grid_option, metavar="NAME=V1,V2,...",
              help="A grid axis (repeatable; replaces the study's entry for NAME).")
@click.option("--random", "random", multiple=True, callback=_random_option, metavar="NAME=LAW:A,B",
              help="A Monte-Carlo parameter: uniform:LO,HI, loguniform:LO,HI, normal:MEAN,STD or choice:V1,V2,...")
@click.option("--samples", type=click.IntRange(min=1), default=None, help="Monte-Carlo draws.")
@click.option("--random-seed", type=int, default=None, help="Seed of the Monte-Carlo draws (default 0).")
@click.option("--heatmap", callback=_heatmap_option, default=None, metavar="X,Y",
              help="The heat-maps' two parameters (default: the first two that vary).")
@click.option("--bins", type=click.IntRange(min=1), default=None, help="Heat-map cells per Monte-Carlo axis (6).")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), default=None,
              help="Write runs.csv (one row per run, every input and metric) and the heat-map PNGs here.")
@click.option("--table", "table_path", type=click.Path(dir_okay=False), default=None,
              help="Write the runs' table (CSV) to this file instead of OUT/runs.csv.")
@click.option("--no-plot", is_flag=True, help="No heat-maps (no matplotlib needed).")
@click.option("--jobs", type=click.IntRange(min=1), default=default_workers(), show_default=True,
              help="Workers of the local Dask cluster the runs go to (scheduler and workers on loopback).")
@click.option("--scheduler", default=None, metavar="tcp://HOST:PORT",
              help="Run on this existing Dask cluster instead of a local one (its workers need sitl-ctl).")
@click.option("--inline", is_flag=True, help="Run in this process, one run after another, without Dask.")
@click.option("--dry-run", is_flag=True, help="Check the study and list its runs' count; fly nothing.")
@click.option("--list-params", is_flag=True, help="List the scenario parameters with their defaults and exit.")
@click.option("--json", "json_path", type=click.Path(dir_okay=False), default=None,
              help="Also write the study, every row and the summary as JSON ('-': stdout, the table then to stderr).")
def sweep_cmd(study_file, controllers, presets, duration_s, mode, grid, random, samples, random_seed, heatmap, bins,
              out_dir, table_path, no_plot, jobs, scheduler, inline, dry_run, list_params, json_path) -> None:
    """Fly a grid or a Monte-Carlo study of scenarios x controllers x gain presets.

    Each run is one of compare's flights (hover, circle, figure-8 on the QAV250 with drag)
    with the scenario's wind, gusts, turbulence, plant inertia and mass, initial error,
    sensor noise, control rate and seed. The study comes from a TOML file, options, or
    both (options win). Progress goes to stderr; a summary table per controller to stdout;
    with --out, runs.csv and heat-maps of RMSE and loss of control over two parameters.
    The runs go to a local Dask cluster (--jobs workers), an existing one (--scheduler) or
    stay in this process (--inline); every run is seeded, and a failed or diverged run is a
    row, not a crash.

    Examples:

    \b
      sitl-ctl sweep --controller two-step --controller cascade --grid wind_m_s=0,2.5,5 \\
          --grid inertia_scale=1,2,3 --duration 10 --out sweep-wind
      sitl-ctl sweep docs/sweep-wind-inertia.toml --jobs 2 --out study-out   # a study in a checkout
      sitl-ctl sweep --random mass_scale=uniform:0.8,1.2 --random wind_m_s=uniform:0,6 --samples 40 \\
          --controller se3 --duration 5 --out mc
      sitl-ctl sweep docs/sweep-monte-carlo.toml --scheduler tcp://10.0.0.5:8786 --table runs.csv --no-plot
      sitl-ctl sweep --list-params
    """
    from sitl_ctl.outpaths import BadInput, Report, check_dir, check_file, jsonable
    from sitl_ctl.params import ParamError

    if list_params:
        from sitl_ctl.sweep.study import param_help

        rows = param_help()
        w = max(len(n) for n, _, _ in rows)
        for name, default, meaning in rows:
            click.echo(f"{name:<{w}}  {default:<8}  {meaning}")
        return
    from sitl_ctl.sweep import engine
    from sitl_ctl.sweep.study import load_study

    if scheduler and inline:
        raise click.UsageError("--scheduler and --inline exclude each other")
    overrides = dict(controllers=controllers, presets=presets, duration_s=duration_s, mode=mode, grid=grid,
                     random=random, samples=samples, random_seed=random_seed, heatmap=heatmap, bins=bins)
    try:
        study = load_study(study_file, overrides)
        runs = study.runs()
        engine.check_runs(runs)
    except ParamError as exc:
        raise BadInput(str(exc)) from None
    check_file(json_path, "--json")
    check_file(table_path, "--table")
    check_dir(out_dir, "--out")
    axes = study.heatmap_axes()
    plot = out_dir is not None and not no_plot and axes is not None
    if plot:
        from sitl_ctl.extras import require

        require("matplotlib", "the sweep's heat-maps (or --no-plot)")
    if not inline and not dry_run:
        from sitl_ctl.cluster import require_dask

        require_dask()
    from sitl_ctl.cluster import ClusterUnreachable, where

    arms = study.arms()
    click.echo(f"sweep: {len(runs)} runs ({len(runs) // len(arms)} scenarios x {len(arms)} controller/preset) "
               f"of {study.duration_s:g} s on {where(scheduler, jobs, inline)}", err=True)
    if dry_run:
        return
    progress = _progress_printer()
    progress.vary = study.varying()
    t0 = time.perf_counter()
    try:
        results = engine.run_study(study, scheduler=scheduler, workers=jobs, inline=inline, progress=progress)
    except ClusterUnreachable as exc:
        raise click.ClickException(str(exc)) from None
    wall = time.perf_counter() - t0
    report = Report(json_path)
    summary = engine.summary_markdown(results)
    report.echo(summary)
    written = []
    table = table_path or (f"{out_dir}/runs.csv" if out_dir else None)
    if table:
        written.append(engine.write_csv(results, table))
    if plot:
        from sitl_ctl.sweep.plots import draw_heatmaps, heatmap_cells

        written += draw_heatmaps(heatmap_cells(results, axes[0], axes[1], study.bins), out_dir)
    elif out_dir and not no_plot:
        click.echo("sweep: no heat-map (fewer than two parameters vary)", err=True)
    for p in written:
        click.echo(f"wrote {p}", err=True)
    lost = sum(1 for r in results if r.lost)
    errors = [r for r in results if r.error]
    click.echo(f"sweep: {len(results)} runs in {wall:.1f} s wall; {lost} lost control, {len(errors)} failed", err=True)
    if json_path:
        doc = {"command": "sitl-ctl " + " ".join(sys.argv[1:]) if sys.argv and sys.argv[0].endswith("sitl-ctl") else None,
               "study": study.describe(), "wall_s": wall, "runs": [r.row() for r in results],
               "summary": engine.summary_rows(results), "summary_markdown": summary,
               "files": [str(p) for p in written]}
        report.write_json(json.dumps(jsonable(doc), indent=2))
    if errors and len(errors) == len(results):
        raise click.ClickException(f"every run failed; the first: {errors[0].error}")
