"""``sitl-ctl replay FILE.tlog``: the command; it parses and prints. The work is
``sitl_ctl.replay.engine.replay_file``."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import click

from sitl_ctl.cli_options import TrajectoryParam, controller_option, trajectory_epilog, trajectory_help
from sitl_ctl.control.registry import DEFAULT_CONTROLLER, OutputMode
from sitl_ctl.outpaths import jsonable

# Below this size a log is replayed with the kernels interpreted (--jit auto): loading the
# compiler takes about a second, an interpreted tick about a millisecond, and a fly log holds
# about 30 kB per second of flight at 100 Hz -- so roughly 8 s of flight or less.
INTERPRETED_BELOW_BYTES = 256 * 1024


def choose_kernels(jit: str, tlog: Path) -> bool:
    """on / off / auto (by the log's size): whether the kernels run compiled. The same
    bits either way; only the speed differs."""
    from sitl_ctl import _jit

    if jit == "auto":
        return _jit.choose(tlog.stat().st_size >= INTERPRETED_BELOW_BYTES)
    return _jit.choose(jit == "on")


def _progress_line(p: dict) -> None:
    """A progress line on stderr every few seconds of a long replay (rewritten on a terminal)."""
    _progress_line.shown = True
    text = (f"replay: {100 * p['fraction']:.0f}% of the file, {p['messages']:,} messages, {p['ticks']:,} ticks, "
            f"{p['wall_s']:.0f} s")
    sys.stderr.write("\r\x1b[2K" + text if sys.stderr.isatty() else text + "\n")
    sys.stderr.flush()


_progress_line.shown = False


@click.command("replay", epilog=trajectory_epilog())
@click.argument("tlog", type=click.Path(exists=True, dir_okay=False, path_type=Path))
@controller_option(None, help=f"Controller to replay with; default: the session's, or {DEFAULT_CONTROLLER.value}.")
@click.option("--gains", default=None, help="Gain preset name or TOML path (default: the session's / the controller's).")
@click.option("--output", type=click.Choice([m.value for m in OutputMode]), default=None,
              help="Output mode to encode (default: the session's, or angles).")
@click.option("--estimator", type=click.Choice(["autopilot", "ecf"]), default=None,
              help="autopilot: the vehicle's ATTITUDE_QUATERNION + LOCAL_POSITION_NED; ecf: our filter on the IMU, "
                   "its attitude judged against the autopilot's and SIMSTATE (JSON attitude_accuracy, "
                   "--plot attitude_accuracy.png).")
@click.option("--trajectory", type=TrajectoryParam(), default=None,
              help="Reference, anchored where the vehicle is at the first tick; it replaces the session's "
                   "(name and keys; default: the session's, or hover): " + trajectory_help())
@click.option("--rate", "rate_hz", type=float, default=None, help="Tick rate for logs without recorded commands (Hz).")
@click.option("--ticks", type=click.Choice(["auto", "recorded", "rate"]), default="auto", show_default=True,
              help="recorded: tick at each command the session sent; rate: tick at --rate on the log's clock.")
@click.option("--session", type=click.Path(exists=True, dir_okay=False, path_type=Path), default=None,
              help="Session configuration JSON (default: looked for beside the tlog).")
@click.option("--plot", "plot_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Write the figure set (sitl-ctl plot) of the replay here.")
@click.option("--json", "json_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Write the summary (messages, bad_frames, realtime_factor, commands, ...) as JSON here ('-': stdout).")
@click.option("--save", "save_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Save the replay's run log (.npz, as sitl-ctl fly writes) here.")
@click.option("--compare-pymavlink", is_flag=True,
              help="Also time pymavlink's own raw parse of the same file and report the ratio.")
@click.option("--jit", type=click.Choice(["auto", "on", "off"]), default="auto", show_default=True,
              help="Run the kernels compiled (on: ~1 s to load numba, then fast) or interpreted (off); auto: "
                   f"interpreted for a log under {INTERPRETED_BELOW_BYTES // 1024} KiB (about 8 s of flight). "
                   "The results are the same bits either way.")
def replay_cmd(tlog: Path, controller, gains, output, estimator, trajectory, rate_hz, ticks, session,
               plot_dir, json_path, save_path, compare_pymavlink, jit) -> None:
    """Replay TLOG (MAVProxy / sitl-ctl fly format) through the live estimator and controller.

    On a `sitl-ctl fly` tlog the replayed commands are compared with the recorded ones (they
    are equal when nothing is overridden). On an autopilot's own log it answers "what would
    this controller have commanded", with the autopilot's attitude beside ours. Damaged
    frames, gaps and clock jumps are counted and skipped, never fatal; records out of time
    order are replayed at the newest stamp (counted as late), and a file without a single
    MAVLink frame is refused (exit status 1). A long replay shows its progress on stderr.

    Examples:

    \b
      sitl-ctl fly --duration 5 --log-dir logs/fly-1
      sitl-ctl replay logs/fly-1/flight.tlog --json replay.json
      sitl-ctl replay logs/fly-1/flight.tlog --controller four-step --save replay.npz
      sitl-ctl replay logs/fly-1/flight.tlog --ticks rate --rate 100 --json -
    """
    from sitl_ctl.extras import require
    from sitl_ctl.outpaths import Report, check_dir, check_file

    if plot_dir is not None:
        require("matplotlib", "--plot")
    check_file(json_path, "--json")
    check_file(save_path, "--save")
    check_dir(plot_dir, "--plot")
    compiled = choose_kernels(jit, tlog)
    from sitl_ctl.replay.engine import ReplayError, replay_file
    from sitl_ctl.replay.tlog import pymavlink_parse_rate

    overrides = {"controller": controller, "gains": gains, "output": output, "estimator": estimator}
    if trajectory is not None:
        overrides.update(trajectory=trajectory.name, trajectory_kw=dict(trajectory.kwargs))
    try:
        res = replay_file(tlog, overrides=overrides, ticks=ticks, rate_hz=rate_hz,
                          keep_log=plot_dir is not None or save_path is not None, session=session,
                          progress=_progress_line)
    except ReplayError as exc:
        raise click.ClickException(str(exc)) from None
    except ValueError as exc:  # bad option values caught by the pipeline's own checks
        raise click.BadParameter(str(exc)) from None
    if compare_pymavlink:
        raw = pymavlink_parse_rate(tlog)
        res["pymavlink"] = raw
        res["ratio_to_pymavlink"] = (res["msgs_per_s"] / raw["msgs_per_s"]) if raw["msgs_per_s"] and res["msgs_per_s"] else None
    res["kernels"] = "compiled" if compiled else "interpreted"
    out = Report(json_path)
    log = res.pop("_runlog", None)
    att_series = res.pop("_attitude_series", None)
    r = res["reader"]
    if _progress_line.shown and sys.stderr.isatty():
        sys.stderr.write("\n")
    out.echo(f"{tlog}: {res['messages']} messages over {res['log_duration_s']:.1f} s of log, "
             f"replayed in {res['wall_s']:.3f} s ({res['realtime_factor'] or 0:.0f}x real time, "
             f"{res['msgs_per_s'] or 0:,.0f} msg/s; kernels {res['kernels']}, first tick "
             f"{res['first_tick_s'] * 1e3:.0f} ms)")
    out.echo(f"  damage: {res['bad_frames']} bad frames (bad CRC {r['bad_crc']}, resyncs {r['resyncs']}, "
             f"truncated {r['truncated']}, {r['skipped_bytes']} bytes skipped), unknown ids {r['unknown']}")
    # A pause in the recording (a lockstep vehicle waiting for a first-run compile, a link
    # outage) is timing, not damage: nothing in the file is wrong.
    out.echo(f"  timing: gaps {r['gaps']} (max {r['max_gap_s']:.3f} s), "
             f"clock jumps {r['clock_jumps']}, late records {r['late']} (out of order, replayed at the newest stamp)")
    for name, d in res["derived_streams"].items():
        if isinstance(d, dict):
            out.echo(f"  {name} derived from {d['from']} ({d['messages']} messages): the log has no {name}")
    out.echo(f"  ticks ({res['ticks_mode']}): {res['commands']} commands produced, {res['tick_errors']} ticks "
             f"not run" + (f" (first: {res['first_tick_error']})" if res["first_tick_error"] else "")
             + (f", {res['ticks_skipped']} skipped in silences of the vehicle" if res["ticks_skipped"] else ""))
    if res["message_errors"]:
        out.echo(f"  {res['message_errors']} messages the pipeline could not take (first: {res['first_message_error']})")
    if res["ticks_mode"] == "recorded" and res["recorded_commands"] == 0:
        out.echo("  this session sent no commands (a dry run?): replay it with --ticks rate")
    if res["never_ready"]:
        have = ", ".join(sorted(r["by_type"]))
        out.echo(f"  the pipeline never had what it needs to tick: {res['pipeline_needs']} "
                   f"from system {res['config']['target_system']}; this log has: {have}")
    if res.get("attitude_vs_autopilot_deg", {}).get("n"):
        a = res["attitude_vs_autopilot_deg"]
        out.echo(f"  our attitude vs the autopilot's: rms {a['rms']:.3f} deg, max {a['max']:.3f} deg")
    acc = res.get("attitude_accuracy") or {}
    for key, what in (("vs_autopilot", "ours vs the autopilot's"), ("vs_simstate", "ours vs SIMSTATE (truth)"),
                      ("autopilot_vs_simstate", "the autopilot's vs SIMSTATE")):
        a = acc.get(key)
        if a:
            out.echo(f"  attitude, {what}: rms roll {a['roll_rms_deg']:.2f}, pitch {a['pitch_rms_deg']:.2f}, "
                     f"yaw {a['yaw_rms_deg']:.2f} deg (max {a['roll_max_deg']:.2f}, {a['pitch_max_deg']:.2f}, "
                     f"{a['yaw_max_deg']:.2f}) over {a['duration_s']:.1f} s")
    if res["recorded_commands"]:
        out.echo(f"  recorded commands: {res['recorded_commands']}, equal to the replay: {res['commands_equal']}, "
                   f"max |difference| {res['max_abs_command_diff']}")
    else:
        out.echo("  no recorded commands in this log (max_abs_command_diff: null)")
    if compare_pymavlink:
        out.echo(f"  pymavlink raw parse of the same file: {res['pymavlink']['msgs_per_s']:,.0f} msg/s; "
                   f"replay / pymavlink = {res['ratio_to_pymavlink']:.2f}")
    if save_path is not None and log is not None:
        log.save(save_path)
        out.echo(f"  run log: {save_path}")
    if plot_dir is not None and log is not None:
        if len(log) == 0:
            out.echo("  no ticks ran: nothing to plot")
        else:
            from sitl_ctl.plot import plot_run

            paths = plot_run(log.arrays(), log.meta, plot_dir)
            if att_series:
                from sitl_ctl.plot import plot_attitude_accuracy, run_title

                paths += plot_attitude_accuracy(att_series, plot_dir, run_title(log.meta))
            out.echo(f"  {len(paths)} figures in {plot_dir}")
    out.write_json(json.dumps(jsonable(res), indent=2, default=str))
