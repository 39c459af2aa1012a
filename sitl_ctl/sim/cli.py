"""``sitl-ctl simulate``: the offline flight a user runs first."""
from __future__ import annotations

import json
import math
import time
from pathlib import Path

import click

from sitl_ctl.cli_options import TrajectoryParam, controller_option, trajectory_epilog, trajectory_help
from sitl_ctl.control.registry import DEFAULT_CONTROLLER, LoopMode, YawMode, choices


def _floats(text: str, n: int | None, what: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise click.BadParameter(f"{what}: {text!r} is not a comma-separated list of numbers") from None
    if n is not None and len(vals) != n:
        raise click.BadParameter(f"{what}: expected {n} numbers, got {len(vals)} in {text!r}")
    if not all(math.isfinite(v) for v in vals):
        raise click.BadParameter(f"{what}: {text!r} has a non-finite number")
    return vals


MAX_DURATION_S = 7200.0  # two simulated hours


def _parse_inertia_change(ctx, param, value):
    """T:IX,IY,IZ -> (t, Ix, Iy, Iz)."""
    if value is None:
        return None
    t_text, sep, rest = value.partition(":")
    if not sep:
        raise click.BadParameter(f"{value!r}: expected T:IX,IY,IZ, e.g. 5:0.07,0.07,0.12")
    try:
        t = float(t_text)
    except ValueError:
        raise click.BadParameter(f"{value!r}: the time {t_text!r} is not a number") from None
    ix = _floats(rest, 3, "inertia after the change")
    if not (math.isfinite(t) and t >= 0):
        raise click.BadParameter(f"{value!r}: the time must be >= 0 s")
    if not all(v > 0 for v in ix):
        raise click.BadParameter(f"{value!r}: inertia values must be positive (kg m^2)")
    return (t, *ix)


def _parse_wind(ctx, param, value):
    """A speed (air moving towards +N, i.e. wind from the south) or an N,E,D vector."""
    if value is None:
        return (0.0, 0.0, 0.0)
    vals = _floats(value, None, "--wind")
    if len(vals) == 1:
        return (vals[0], 0.0, 0.0)
    if len(vals) == 3:
        return vals
    raise click.BadParameter(f"{value!r}: give one speed (m/s) or an N,E,D vector")


def _parse_ref_params(ctx, param, values):
    """KEY=VALUE pairs for make_reference: a number, a comma list, or a word."""
    out = {}
    for item in values:
        key, sep, text = item.partition("=")
        if not sep or not key:
            raise click.BadParameter(f"{item!r}: expected KEY=VALUE, e.g. radius_m=2")
        try:
            val = [float(v) for v in text.split(",")] if "," in text else float(text)
        except ValueError:
            val = text
        out[key.strip()] = val
    return out


def _parse_vec3(ctx, param, value):
    return (0.0, 0.0, 0.0) if value is None else _floats(value, 3, f"--{param.name.replace('_', '-')}")


class _Progress:
    """A status line on stderr, at most twice a second."""

    def __init__(self, duration_s: float, enabled: bool) -> None:
        self.duration_s, self.enabled = duration_s, enabled
        self.t0 = time.perf_counter()
        self.last = -1.0

    def __call__(self, frac: float) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if frac < 1.0 and now - self.last < 0.5:
            return
        self.last = now
        wall = now - self.t0
        eta = wall * (1.0 - frac) / frac if frac > 0 else float("nan")
        click.echo(f"\r  simulated {frac * self.duration_s:8.2f} / {self.duration_s:g} s  "
                   f"({100 * frac:5.1f} %, {wall:6.1f} s wall, eta {eta:6.1f} s)", err=True, nl=frac >= 1.0)


def _estimator_available() -> bool:
    try:
        from sitl_ctl.estimation.estimator import StateEstimator  # noqa: F401
        from sitl_ctl.model.sensors import SensorModel  # noqa: F401

        return True
    except ImportError:
        return False


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


@click.command("simulate", epilog=trajectory_epilog(rc=False))
@controller_option(DEFAULT_CONTROLLER.value,
                   help="Position controller: the thesis's four-step (4.2) or two-step (4.3) law, or a baseline.")
@click.option("--gains", "preset", metavar="PRESET", default=None,
              help="Gain preset name (sitl_ctl/data/gains) or TOML path; default: the controller's own.")
@click.option("--trajectory", type=TrajectoryParam(rc=False), default="hover", show_default=True,
              help="Reference P_d(t) (analytic derivatives to the 4th): " + trajectory_help(rc=False))
@click.option("--ref", "ref_params", multiple=True, callback=_parse_ref_params, metavar="KEY=VALUE",
              help="The reference's own keyword argument in SI units (repeatable), e.g. --ref radius_m=2 "
                   "--ref omega_rad_s=0.8; beside --trajectory's keys, not the same argument twice.")
@click.option("--duration", "duration_s", type=float, default=10.0, show_default=True, metavar="S",
              help="Simulated time (s).")
@click.option("--mode", type=click.Choice(choices(LoopMode)), default=LoopMode.SAMPLED.value, show_default=True,
              help="sampled: controller at --rate with zero-order hold through the mixer (a real flight). "
                   "continuous: controller at every integrator stage, adaptive states integrated with "
                   "the plant (reproducing chapter 4; slow).")
@click.option("--rate", "rate_hz", type=float, default=100.0, show_default=True, metavar="HZ",
              help="Controller rate (and log rate in continuous mode).")
@click.option("--physics-rate", "physics_hz", type=float, default=1000.0, show_default=True, metavar="HZ",
              help="Plant RK4 rate in sampled mode; an integer multiple of --rate.")
@click.option("--dt", "continuous_dt_s", type=float, default=2e-5, show_default=True, metavar="S",
              help="RK4 step in continuous mode (the published two-step gains need ~2e-5 s).")
@click.option("--solver", type=click.Choice(["rk4", "LSODA", "Radau", "BDF", "DOP853", "RK45"]), default="rk4",
              show_default=True, help="Continuous-mode integrator: fixed-step RK4 or a scipy adaptive solver.")
@click.option("--wind", "wind", metavar="M_S|N,E,D", callback=_parse_wind, default=None,
              help="Constant wind: a speed (air moving towards +N) or an NED vector (m/s).")
@click.option("--gusts", is_flag=True, help="1-cosine gusts as the four-step flight met (4.2.2: about 100 s "
              "and 800 s into 900 s; at the same fractions of a shorter run).")
@click.option("--turbulence", is_flag=True, help="Dryden-like turbulence (seeded).")
@click.option("--drag", "drag_n_s_m", type=float, default=None, metavar="N_S_M",
              help="Plant linear drag (N per m/s of airspeed); default 0 in calm air, 0.1 with wind.")
@click.option("--inertia-change", callback=_parse_inertia_change, default=None, metavar="T:IX,IY,IZ",
              help="The plant's inertia jumps at T s (section 4.4), e.g. 5:0.07,0.07,0.12; the controller is not told.")
@click.option("--no-adapt", is_flag=True, help="Freeze every adaptive estimate at its initial value.")
@click.option("--estimator", type=click.Choice(["truth", "ecf"]), default=None,
              help="State the controller sees: truth, or the complementary filter on simulated sensors. "
                   "Default: ecf with sensor noise on, truth with --no-noise or in continuous mode.")
@click.option("--estimator-beside", is_flag=True,
              help="Run the estimator beside the loop: the controller sees the truth, the estimate is "
                   "only logged and scored (its accuracy on the trajectory, without feedback).")
@click.option("--no-noise", is_flag=True, help="Noise-free, bias-free sensors.")
@click.option("--thrust", type=click.Choice(["commanded", "pilot"]), default="commanded", show_default=True,
              help="commanded: T = m |mu_d - g e3| (D.2); pilot: a simulated human holds altitude by "
                   "throttle (the flights' semi-automatic mode).")
@click.option("--yaw", "yaw_mode", type=click.Choice(choices(YawMode)), default=YawMode.THESIS.value, show_default=True,
              help="thesis: q_d3 = 0 (App. C, heading free); setpoint: track the reference's yaw.")
@click.option("--offset", "initial_offset", callback=_parse_vec3, default=None, metavar="N,E,D",
              help="Initial position error: start at P_d(0) + offset (m).")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of every random source.")
@click.option("--plot", "plot_dir", type=click.Path(file_okay=False, path_type=Path), default=None, metavar="DIR",
              help="Write the thesis's figure set as PNGs to DIR.")
@click.option("--json", "json_path", type=click.Path(dir_okay=False, path_type=Path), default=None, metavar="FILE",
              help="Write the summary as JSON ('-' for stdout).")
@click.option("--save", "save_path", type=click.Path(dir_okay=False, path_type=Path), default=None, metavar="FILE.npz",
              help="Save the run's arrays (RunLog format).")
@click.option("--quiet", is_flag=True, help="No progress line.")
def simulate(controller, preset, trajectory, ref_params, duration_s, mode, rate_hz, physics_hz, continuous_dt_s, solver, wind,
             gusts, turbulence, drag_n_s_m, inertia_change, no_adapt, estimator, estimator_beside, no_noise, thrust, yaw_mode,
             initial_offset, seed, plot_dir, json_path, save_path, quiet):
    """Fly a controller offline on the thesis's quadrotor model and print a summary.

    Examples:

      sitl-ctl simulate --controller two-step --trajectory circle --duration 20

      sitl-ctl simulate --controller two-step --gains thesis-2step-sim --mode continuous --trajectory step --duration 1
    """
    from sitl_ctl.control.registry import ControllerOptions
    from sitl_ctl.model.wind import flight_gusts_for
    from sitl_ctl.params import ParamError
    from sitl_ctl.sim.closed_loop import SimConfig, SimError, simulate as run

    from sitl_ctl.extras import require
    from sitl_ctl.outpaths import Report, check_dir, check_file

    if not (math.isfinite(duration_s) and 0 < duration_s <= MAX_DURATION_S):
        raise click.BadParameter(f"must be > 0 and at most {MAX_DURATION_S:g} s (a run is held in memory), "
                                 f"got {duration_s}", param_hint="--duration")
    if plot_dir is not None:
        require("matplotlib", "--plot")
    if mode == "continuous" and solver != "rk4":
        require("scipy", f"--solver {solver}")
    check_file(json_path, "--json")
    check_file(save_path, "--save")
    check_dir(plot_dir, "--plot")
    if save_path is not None and save_path.suffix != ".npz":
        raise click.BadParameter(f"{save_path}: the file name must end in .npz", param_hint="--save")
    note = None
    if estimator is None:
        if mode == "continuous" or no_noise:
            estimator = "truth"
        elif _estimator_available():
            estimator = "ecf"
        else:
            estimator = "truth"
            note = "note: the estimator package is not available; the controller sees the true state"
    overlap = sorted(set(trajectory.kwargs) & set(ref_params))
    if overlap:
        raise click.BadParameter(f"{', '.join(overlap)} already set by --trajectory {trajectory}", param_hint="--ref")
    ref_params = {**trajectory.kwargs, **ref_params}
    trajectory_text, trajectory = str(trajectory), trajectory.name
    resolved = preset
    try:
        from sitl_ctl.control import registry

        registry._ensure_registered()
        resolved = preset or registry.DEFAULT_PRESET.get(registry.ControllerKind(controller))
        options = ControllerOptions(adapt=not no_adapt, yaw_mode=yaw_mode, mode=mode)
        config = SimConfig(
            controller=controller, preset=resolved, options=options, reference=trajectory,
            reference_kwargs=ref_params,
            duration_s=duration_s, physics_hz=physics_hz, control_hz=rate_hz, mode=mode,
            continuous_dt_s=continuous_dt_s, continuous_solver=solver, wind_ned_m_s=wind,
            gusts=flight_gusts_for(duration_s) if gusts else (), turbulence=turbulence, drag_n_s_m=drag_n_s_m,
            inertia_change=inertia_change, estimator=estimator, estimator_in_loop=not estimator_beside,
            sensor_noise=not no_noise, thrust=thrust,
            initial_offset_ned_m=initial_offset, seed=seed,
        )
    except (SimError, ParamError, ValueError) as exc:
        raise click.ClickException(str(exc)) from None
    if note:
        click.echo(note, err=True)
    show = not quiet and (duration_s >= 20.0 or mode == "continuous")
    try:
        result = run(config, progress=_Progress(duration_s, show))
    except (SimError, ParamError) as exc:  # e.g. an unknown preset, found when the controller is built
        raise click.ClickException(str(exc)) from None
    except ValueError as exc:  # reference parameters (ReferenceError) and gains validation
        raise click.ClickException(str(exc)) from None

    s = result.summary
    report = {
        "controller": controller,
        "gains": resolved,
        "trajectory": trajectory,
        "reference_kwargs": ref_params,  # what --trajectory's keys and --ref made of it (SI)
        "duration_s": duration_s,
        "simulated_s": s.get("simulated_s"),
        "scored_axes": s.get("scored_axes"),  # NE with --thrust pilot (altitude is the pilot's)
        "rmse_position_m": s.get("rmse_position_m"),
        "final_position_error_m": s.get("final_position_error_m"),
        "max_position_error_m": s.get("max_position_error_m"),
        "max_tilt_deg": s.get("max_tilt_deg"),
        "saturation_fraction": s.get("saturation_fraction"),
        "diverged": bool(s.get("diverged")),
        "diverged_reason": s.get("diverged_reason"),
        "mode": mode,
        "rate_hz": rate_hz,
        "physics_hz": physics_hz if mode == "sampled" else None,
        "estimator": estimator,
        "estimator_in_loop": not estimator_beside,
        "thrust": thrust,
        "adapt": not no_adapt,
        "seed": seed,
        "wall_s": s.get("wall_s"),  # the whole run, setup included
        "realtime_factor": s.get("realtime_factor"),  # simulated_s / wall_s
        "setup_s": s.get("setup_s"),  # controller build, compiled-kernel loading
        "loop_realtime_factor": s.get("loop_realtime_factor"),  # the closed loop alone
    }
    if thrust == "pilot":
        report["altitude_rmse_m"] = s.get("altitude_rmse_m")
    if estimator != "truth":
        report["attitude_error_rms_deg"] = s.get("attitude_error_rms_deg")
        report["position_estimate_rms_m"] = s.get("position_estimate_rms_m")

    out = Report(json_path)
    width = max(len(k) for k in report)
    out.echo(f"sitl-ctl simulate: {controller} ({resolved}) on {trajectory_text}, {mode}")
    for key, val in report.items():
        if key in ("controller", "gains", "trajectory", "reference_kwargs", "mode") or (key == "diverged_reason" and not val):
            continue
        out.echo(f"  {key:<{width}}  {_fmt(val)}")

    if save_path is not None:
        result.save_npz(save_path)
        out.echo(f"saved {save_path}")
    out.write_json(json.dumps(report, indent=2))
    if plot_dir is not None:
        from sitl_ctl.plot import plot_run

        paths = plot_run(result.arrays, dict(result.meta, summary=s), plot_dir)
        out.echo(f"wrote {len(paths)} figures to {plot_dir}")
